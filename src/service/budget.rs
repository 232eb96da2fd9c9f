//! The ingest memory budget (`max_ingest_memory_bytes`): decoding an upload reserves an estimate of
//! the memory it will hold before it allocates, so that concurrent uploads wait for each other
//! instead of together exhausting the machine, and an upload that could never fit is refused (413)
//! before anything is decoded.
//!
//! The budget is a semaphore of MiB permits. Reservations are estimates (see the callers in
//! [`super::ingest`]): they bound what this process decodes at once, not what the allocator reports.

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

    /// [`reserve`](Self::reserve) from blocking code (a decoder on the blocking pool).
    pub fn reserve_blocking(&self, bytes: u64) -> ApiResult<Reservation> {
        let handle = tokio::runtime::Handle::try_current()
            .map_err(|_| ApiError::Internal("no runtime for the ingest memory budget".into()))?;
        handle.block_on(self.reserve(bytes))
    }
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
}
