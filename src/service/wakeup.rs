//! Waking idle workers without polling the store. A worker that finds no job waits for the first
//! of:
//!
//! - an announcement that a job was queued: `POST /v1/jobs` in this process notifies
//!   [`AppState::job_notify`](super::AppState) directly; on PostgreSQL the insert also sends
//!   `NOTIFY atlasmorph_jobs` in its transaction (delivered at commit), and [`listen`] passes each
//!   one on to the same `Notify` in every other process (`PgListener`);
//! - the moment the next job becomes claimable by time alone ([`super::store::Repo::next_due`]): a
//!   retry's back-off ending, or a lease running out (a worker that died). Each claim wakes one
//!   idle worker (in this process directly, in others by a `NOTIFY`) to read the new lease's end;
//! - the fallback poll, `worker_poll_ms`, for what neither covers: notifications lost while the
//!   listener reconnects, and separate processes sharing one SQLite file (SQLite has no
//!   notifications across processes).

use std::sync::Arc;
use std::time::Duration;

use sqlx::postgres::PgListener;
use tokio::sync::Notify;

use super::store::StoreError;

/// The PostgreSQL notification channel of queued jobs.
pub const JOBS_CHANNEL: &str = "atlasmorph_jobs";

/// Shortest wait before a time-due claim (a due time already past is not a busy loop).
pub const MIN_DUE_WAIT: Duration = Duration::from_millis(20);

/// Pause before listening again after the listener failed without reconnecting.
const LISTEN_RETRY_PAUSE: Duration = Duration::from_secs(1);

/// Whether a job store URL is PostgreSQL's.
pub fn is_postgres(url: &str) -> bool {
    url.starts_with("postgres:") || url.starts_with("postgresql:")
}

/// On PostgreSQL: LISTEN on [`JOBS_CHANNEL`] (returning once listening, so no job queued after
/// this returns is missed) and notify `notify` once per notification, and once after each
/// reconnection (notifications sent meanwhile are lost; a claim catches up). Other stores: `None`.
pub async fn listen(
    database_url: &str,
    notify: Arc<Notify>,
) -> Result<Option<tokio::task::JoinHandle<()>>, StoreError> {
    if !is_postgres(database_url) {
        return Ok(None);
    }
    let mut listener = PgListener::connect(database_url).await?;
    listener.listen(JOBS_CHANNEL).await?;
    tracing::info!(channel = JOBS_CHANNEL, "listening for queued jobs (PostgreSQL LISTEN)");
    Ok(Some(tokio::spawn(async move {
        loop {
            match listener.try_recv().await {
                Ok(Some(_)) => notify.notify_one(),
                Ok(None) => {
                    tracing::warn!("job notifications: the connection was lost and is re-established");
                    notify.notify_one();
                }
                Err(e) => {
                    tracing::warn!(error = %e, "job notifications failed; workers fall back to polling until they return");
                    notify.notify_one();
                    tokio::time::sleep(LISTEN_RETRY_PAUSE).await;
                }
            }
        }
    })))
}

/// How long an idle worker waits before claiming again if nothing is announced: until `due_ms`
/// (the next time-due job, Unix ms), at least [`MIN_DUE_WAIT`], at most `poll`.
pub fn idle_wait(now_ms: i64, due_ms: Option<i64>, poll: Duration) -> Duration {
    match due_ms {
        Some(due) => {
            let ms = u64::try_from(due.saturating_sub(now_ms)).unwrap_or(0);
            Duration::from_millis(ms).clamp(MIN_DUE_WAIT, poll.max(MIN_DUE_WAIT))
        }
        None => poll,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idle_waits_end_at_the_next_due_job_within_bounds() {
        let poll = Duration::from_secs(60);
        assert_eq!(idle_wait(1_000, None, poll), poll);
        assert_eq!(idle_wait(1_000, Some(3_500), poll), Duration::from_millis(2_500));
        assert_eq!(idle_wait(1_000, Some(900), poll), MIN_DUE_WAIT, "a past due time");
        assert_eq!(idle_wait(1_000, Some(i64::MAX), poll), poll);
        assert!(is_postgres("postgres://h/db") && is_postgres("postgresql://h/db"));
        assert!(!is_postgres("sqlite://x.db"));
    }
}
