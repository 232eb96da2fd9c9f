//! Memory budgets of one process, semaphores of MiB permits:
//!
//! - the ingest budget (`max_ingest_memory_bytes`): decoding an upload reserves an estimate of the
//!   memory it will hold before it allocates, so that concurrent uploads wait for each other
//!   instead of together exhausting the machine, and an upload that could never fit is refused
//!   (413) before anything is decoded;
//! - the job budget (`job_memory_budget_bytes`, [`job_budget_bytes`]): a worker reserves a job's
//!   estimated peak memory before it computes it and gives it back at the end; a job that does
//!   not fit is not claimed (see [`super::jobs`]).
//!
//! Reservations are estimates (see the callers in [`super::ingest`] and
//! [`super::job_limits::cost_model`]): they bound what this process holds at once only as far as
//! the estimates bound the real allocations.

use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::error::{ApiError, ApiResult};

/// One permit of the semaphore.
const UNIT: u64 = 1 << 20;

/// How long an upload waits for memory held by other uploads before it is answered 503.
pub const WAIT: Duration = Duration::from_secs(60);

/// A budget of bytes shared by every upload of this process.
#[derive(Clone)]
pub struct MemoryBudget {
    sem: Arc<Semaphore>,
    units: u32,
}

/// Memory reserved from a [`MemoryBudget`], given back when dropped.
pub struct Reservation {
    _permit: Option<OwnedSemaphorePermit>,
}

impl MemoryBudget {
    /// A budget of `bytes` (rounded down to MiB, at least 1 MiB).
    pub fn new(bytes: u64) -> Self {
        let units = (bytes / UNIT).clamp(1, u64::from(u32::MAX >> 3)) as u32;
        Self { sem: Arc::new(Semaphore::new(units as usize)), units }
    }

    /// The whole budget (bytes).
    pub fn limit(&self) -> u64 {
        u64::from(self.units) * UNIT
    }

    /// Reserve `bytes` (rounded up to MiB), waiting up to [`WAIT`] for other uploads to give memory
    /// back. More than the whole budget is [`ApiError::TooLargeToDecode`]; a wait that times out is
    /// [`ApiError::Unavailable`].
    pub async fn reserve(&self, bytes: u64) -> ApiResult<Reservation> {
        let need = bytes.div_ceil(UNIT);
        if need > u64::from(self.units) {
            return Err(ApiError::TooLargeToDecode { need: bytes, limit: self.limit() });
        }
        if need == 0 {
            return Ok(Reservation { _permit: None });
        }
        match tokio::time::timeout(WAIT, self.sem.clone().acquire_many_owned(need as u32)).await {
            Ok(Ok(p)) => Ok(Reservation { _permit: Some(p) }),
            Ok(Err(_)) => Err(ApiError::Internal("the ingest memory budget is closed".into())),
            Err(_) => Err(ApiError::Unavailable(
                "the server is decoding other uploads and has no memory free for this one; retry later"
                    .into(),
            )),
        }
    }

    /// Bytes not reserved now.
    pub fn available(&self) -> u64 {
        self.sem.available_permits() as u64 * UNIT
    }

    /// Whether nothing is reserved.
    pub fn is_idle(&self) -> bool {
        self.sem.available_permits() as u64 == u64::from(self.units)
    }

    /// Reserve `bytes` (rounded up to MiB) if they are free now, without waiting.
    pub fn try_reserve(&self, bytes: u64) -> Option<Reservation> {
        let need = bytes.div_ceil(UNIT);
        if need == 0 {
            return Some(Reservation { _permit: None });
        }
        let need = u32::try_from(need).ok().filter(|&n| n <= self.units)?;
        self.sem.clone().try_acquire_many_owned(need).ok().map(|p| Reservation { _permit: Some(p) })
    }

    /// [`reserve`](Self::reserve) from blocking code (a decoder on the blocking pool).
    pub fn reserve_blocking(&self, bytes: u64) -> ApiResult<Reservation> {
        let handle = tokio::runtime::Handle::try_current()
            .map_err(|_| ApiError::Internal("no runtime for the ingest memory budget".into()))?;
        handle.block_on(self.reserve(bytes))
    }
}

/// Memory kept outside the job budget by default, for the process itself (runtime, HTTP, store
/// pool, allocator slack).
pub const PROCESS_RESERVE_BYTES: u64 = 1 << 30;
/// The smallest default job budget.
pub const MIN_JOB_BUDGET_BYTES: u64 = 256 << 20;

/// The job budget of a process: `configured` when not 0; otherwise the machine's memory (or the
/// cgroup's limit, when lower) minus [`PROCESS_RESERVE_BYTES`] and `ingest_bytes` (the ingest
/// budget, when uploads decode in the same process), at least [`MIN_JOB_BUDGET_BYTES`].
pub fn job_budget_bytes(configured: u64, ingest_bytes: u64) -> u64 {
    if configured > 0 {
        return configured;
    }
    let machine = memory_limit_bytes().unwrap_or(4 << 30);
    machine.saturating_sub(PROCESS_RESERVE_BYTES).saturating_sub(ingest_bytes).max(MIN_JOB_BUDGET_BYTES)
}

/// The memory this process may use: the lowest of `MemTotal` and the cgroup (v2 `memory.max`, v1
/// `memory.limit_in_bytes`) limits that are set.
pub fn memory_limit_bytes() -> Option<u64> {
    let read = |p: &str| std::fs::read_to_string(p).ok();
    let mem_total = read("/proc/meminfo").and_then(|s| {
        let line = s.lines().find(|l| l.starts_with("MemTotal:"))?.to_string();
        line.split_whitespace().nth(1)?.parse::<u64>().ok().map(|kib| kib * 1024)
    });
    let cgroup = ["/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"]
        .iter()
        .filter_map(|p| read(p)?.trim().parse::<u64>().ok())
        .min();
    [mem_total, cgroup].into_iter().flatten().min()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn reservations_wait_for_each_other_and_oversized_ones_fail_at_once() {
        let b = MemoryBudget::new(10 * UNIT);
        let first = b.reserve(6 * UNIT).await.unwrap();
        // 6 + 6 > 10: the second waits until the first is dropped.
        let b2 = b.clone();
        let second = tokio::spawn(async move { b2.reserve(6 * UNIT).await.map(|_| ()) });
        tokio::time::sleep(Duration::from_millis(50)).await;
        assert!(!second.is_finished());
        drop(first);
        second.await.unwrap().unwrap();
        match b.reserve(11 * UNIT).await {
            Err(ApiError::TooLargeToDecode { need, limit }) => {
                assert_eq!((need, limit), (11 * UNIT, 10 * UNIT));
            }
            other => panic!("{:?}", other.map(|_| ())),
        }
    }

    #[test]
    fn try_reserve_takes_only_what_is_free() {
        let b = MemoryBudget::new(10 * UNIT);
        assert!(b.is_idle());
        let first = b.try_reserve(6 * UNIT).unwrap();
        assert_eq!(b.available(), 4 * UNIT);
        assert!(b.try_reserve(5 * UNIT).is_none());
        assert!(b.try_reserve(11 * UNIT).is_none());
        drop(first);
        assert!(b.is_idle() && b.try_reserve(10 * UNIT).is_some());
        assert_eq!(job_budget_bytes(123, 0), 123);
        assert!(job_budget_bytes(0, 0) >= MIN_JOB_BUDGET_BYTES);
    }
}
