//! Job event streams (`GET /v1/jobs/{id}/events`) with bounds: at most
//! `max_sse_streams_per_tenant` open per tenant ([`StreamSlots`]), each ending after the event of
//! its job's final state, after `sse_max_seconds`, or after `sse_not_running_seconds` while its job
//! waits in the queue. A stream reads the store when this process announces a change of its job
//! ([`super::cache::JobCache::subscribe`]) and otherwise every `sse_poll_ms` (changes made by
//! separate workers); each read borrows a pool connection for one query, none is held between.

use std::collections::HashMap;
use std::convert::Infallible;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::response::sse::Event;
use tokio::sync::broadcast::{self, error::RecvError};
use tokio::time::Instant;

use super::routes::jobs::JobView;
use super::store::JobState;
use super::AppState;

/// Open streams per tenant, under a limit.
pub struct StreamSlots {
    limit: u64,
    open: Arc<Mutex<HashMap<String, u64>>>,
}

/// One open stream; dropping it frees the slot.
pub struct StreamSlot {
    tenant: String,
    open: Arc<Mutex<HashMap<String, u64>>>,
}

impl StreamSlots {
    /// Slots for `limit` streams per tenant.
    pub fn new(limit: u64) -> Self {
        Self { limit, open: Arc::default() }
    }

    /// A slot for one more stream of `tenant`, unless it holds the limit already.
    pub fn try_acquire(&self, tenant: &str) -> Option<StreamSlot> {
        let mut open = self.open.lock().ok()?;
        let n = open.entry(tenant.to_string()).or_insert(0);
        if *n >= self.limit {
            return None;
        }
        *n += 1;
        Some(StreamSlot { tenant: tenant.to_string(), open: self.open.clone() })
    }

    /// Streams a tenant holds open.
    pub fn open(&self, tenant: &str) -> u64 {
        self.open.lock().ok().and_then(|m| m.get(tenant).copied()).unwrap_or(0)
    }
}

impl Drop for StreamSlot {
    fn drop(&mut self) {
        if let Ok(mut open) = self.open.lock() {
            if let Some(n) = open.get_mut(&self.tenant) {
                *n = n.saturating_sub(1);
                if *n == 0 {
                    open.remove(&self.tenant);
                }
            }
        }
    }
}

/// Why a stream ended before its job did (the data of the `end` event).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum EndReason {
    MaxLifetime,
    NotRunning,
}

impl EndReason {
    fn event(self) -> Event {
        let reason = match self {
            EndReason::MaxLifetime => "max_lifetime",
            EndReason::NotRunning => "not_running",
        };
        Event::default().event("end").data(format!("{{\"reason\":\"{reason}\"}}"))
    }
}

/// One stream's state between events.
struct Follow {
    state: AppState,
    tenant: String,
    id: String,
    /// State, progress and attempt of the last event sent.
    last: String,
    done: bool,
    ends_at: Instant,
    /// Since when the job has been seen waiting (queued), if it is.
    waiting_since: Option<Instant>,
    changes: broadcast::Receiver<Arc<str>>,
    _slot: StreamSlot,
}

/// The events of a tenant's job, holding `slot` while the stream lives.
pub fn follow(
    state: AppState,
    tenant: String,
    id: String,
    slot: StreamSlot,
) -> impl futures_util::Stream<Item = Result<Event, Infallible>> {
    let changes = state.job_cache.subscribe();
    let ends_at = Instant::now() + Duration::from_secs(state.config.sse_max_seconds);
    let f = Follow {
        state,
        tenant,
        id,
        last: String::new(),
        done: false,
        ends_at,
        waiting_since: None,
        changes,
        _slot: slot,
    };
    futures_util::stream::unfold(f, |mut f| async move {
        if f.done {
            return None;
        }
        let ev = f.next_event().await?;
        Some((Ok(ev), f))
    })
}

impl Follow {
    /// The next event to send; `None` ends the stream silently (the job is gone or the store
    /// failed).
    async fn next_event(&mut self) -> Option<Event> {
        let not_running = Duration::from_secs(self.state.config.sse_not_running_seconds);
        let poll = Duration::from_millis(self.state.config.sse_poll_ms);
        loop {
            let job = self.state.repo.job(&self.tenant, &self.id).await.ok()??;
            let now = Instant::now();
            self.waiting_since = match job.state {
                JobState::Queued => Some(self.waiting_since.unwrap_or(now)),
                _ => None,
            };
            let key = format!("{:?}{:?}{}", job.state, job.progress, job.attempts);
            if key != self.last {
                self.last = key;
                self.done = job.state.is_terminal();
                let data = serde_json::to_string(&JobView::of(&job)).unwrap_or_default();
                return Some(Event::default().event("job").data(data));
            }
            let give_up = self.waiting_since.map(|t| t + not_running);
            if now >= self.ends_at {
                self.done = true;
                return Some(EndReason::MaxLifetime.event());
            }
            if give_up.is_some_and(|t| now >= t) {
                self.done = true;
                return Some(EndReason::NotRunning.event());
            }
            let wake = [Some(now + poll), Some(self.ends_at), give_up].into_iter().flatten().min();
            let wake = wake.unwrap_or(now + poll);
            tokio::select! {
                _ = own_change(&mut self.changes, &self.id) => {}
                _ = tokio::time::sleep_until(wake) => {}
            }
        }
    }
}

/// Wait until this process announces a change of job `id` (or announcements were missed).
async fn own_change(changes: &mut broadcast::Receiver<Arc<str>>, id: &str) {
    loop {
        match changes.recv().await {
            Ok(changed) if &*changed == id => return,
            Ok(_) => continue,
            Err(RecvError::Lagged(_)) => return,
            Err(RecvError::Closed) => std::future::pending().await,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_are_per_tenant_and_freed_on_drop() {
        let slots = StreamSlots::new(2);
        let a1 = slots.try_acquire("a").unwrap();
        let _a2 = slots.try_acquire("a").unwrap();
        assert!(slots.try_acquire("a").is_none(), "a third stream of tenant a was allowed");
        let _b1 = slots.try_acquire("b").expect("another tenant is not limited by a");
        assert_eq!(slots.open("a"), 2);
        drop(a1);
        assert_eq!(slots.open("a"), 1);
        assert!(slots.try_acquire("a").is_some());
    }
}
