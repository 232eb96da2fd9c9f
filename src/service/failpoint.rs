//! Named failure points for tests, honoured only in builds with debug assertions
//! (`ATLASMORPH_FAILPOINT`); release builds ignore the variable.
//!
//! - `panic`: the job panics; `transient_once`: attempt 1 fails with a transient error;
//!   `delay_ms:N`: the job waits N ms (cancellable) before computing; `lose_lease`: attempt 1 sends
//!   no heartbeats and waits 4 s, so another worker takes the job over; `hold_cycle:N`: the first
//!   level's FFD cycle N waits after its progress report (past the pipeline's cancel check for that
//!   cycle) until the job is cancelled, then runs, so a test can cancel at a known cycle.
//! - `stall_at:SUFFIX`: the task that reaches a [`stall_at`] point whose name ends with `SUFFIX`
//!   logs `failpoint reached: NAME` and stops there for good, so that a test can `kill -9` the
//!   process at exactly that step (the steps of storing results are named in
//!   [`super::store::blob`] and [`super::jobs`]).

/// The failure point set for this process, if any (debug builds only).
pub fn active() -> Option<String> {
    if cfg!(debug_assertions) {
        std::env::var("ATLASMORPH_FAILPOINT").ok()
    } else {
        None
    }
}

/// The step `point` of some work: with `stall_at:SUFFIX` set and `point` ending with `SUFFIX`,
/// never returns.
pub async fn stall_at(point: &str) {
    let Some(spec) = active() else { return };
    if let Some(suffix) = spec.strip_prefix("stall_at:") {
        if !suffix.is_empty() && point.ends_with(suffix) {
            tracing::warn!("failpoint reached: {point}");
            std::future::pending::<()>().await;
        }
    }
}
