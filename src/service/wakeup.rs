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
//!
//! On PostgreSQL every change of a job (claim, progress, end, cancel request) is also announced
//! on [`CHANGES_CHANNEL`], so job event streams and the job cache of an API process see a separate
//! worker's changes at once; `sse_poll_ms` is their fallback.

use std::sync::Arc;
use std::time::Duration;

use sqlx::postgres::PgListener;
use tokio::sync::Notify;

use super::cache::JobCache;
use super::store::StoreError;

/// The PostgreSQL notification channel of queued jobs (and of claims: a new lease's end).
pub const JOBS_CHANNEL: &str = "atlasmorph_jobs";
/// The PostgreSQL notification channel of job changes (payload: the job id), so that a process's
/// job cache and event streams see changes made by other processes at once.
pub const CHANGES_CHANNEL: &str = "atlasmorph_job_changes";

/// Shortest wait before a time-due claim (a due time already past is not a busy loop).
pub const MIN_DUE_WAIT: Duration = Duration::from_millis(20);

/// Pause before listening again after the listener failed without reconnecting.
const LISTEN_RETRY_PAUSE: Duration = Duration::from_secs(1);

/// Whether a job store URL is PostgreSQL's.
pub fn is_postgres(url: &str) -> bool {
    url.starts_with("postgres:") || url.starts_with("postgresql:")
}

/// On PostgreSQL: LISTEN on [`JOBS_CHANNEL`] and [`CHANGES_CHANNEL`] (returning once listening,
/// so nothing sent after this returns is missed). Each queued-job notification wakes one worker
/// through `jobs`; each change invalidates the job in `cache`, which wakes its event streams. After
/// a reconnection (notifications sent meanwhile are lost) a worker is woken to claim what it
/// missed. Other stores: `None`.
pub async fn listen(
    database_url: &str,
    jobs: Arc<Notify>,
    cache: Arc<JobCache>,
) -> Result<Option<tokio::task::JoinHandle<()>>, StoreError> {
    if !is_postgres(database_url) {
        return Ok(None);
    }
    let mut listener = PgListener::connect(database_url).await?;
    listener.listen_all([JOBS_CHANNEL, CHANGES_CHANNEL]).await?;
    tracing::info!("listening for queued jobs and job changes (PostgreSQL LISTEN)");
    Ok(Some(tokio::spawn(async move {
        loop {
            match listener.try_recv().await {
                Ok(Some(n)) if n.channel() == CHANGES_CHANNEL => cache.invalidate(n.payload()),
                Ok(Some(_)) => jobs.notify_one(),
                Ok(None) => {
                    tracing::warn!("job notifications: the connection was lost and is re-established");
                    jobs.notify_one();
                }
                Err(e) => {
                    tracing::warn!(error = %e, "job notifications failed; workers and event streams poll until they return");
                    jobs.notify_one();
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
