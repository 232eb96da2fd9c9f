//! Per-tenant request rate limit: one token bucket per tenant, refilled at
//! `tenant_requests_per_second` up to `tenant_request_burst`. Every request that acts for a tenant
//! (the [`super::auth::Tenant`] extractor) takes one token; an empty bucket answers 429
//! `rate_limited` with the seconds until the next token in `Retry-After`.
//!
//! The buckets live in this process: with several API processes each enforces the rate on its own
//! share of the traffic. Tenants come from the token table (or `local`), so the map stays small.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::Instant;

/// The limit of one tenant: a sustained rate and a burst.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimit {
    /// Requests per second, sustained; 0 turns the limit off.
    pub per_second: f64,
    /// Requests a tenant may make at once after being idle (the bucket's size).
    pub burst: u64,
}

/// A refused request: when to retry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limited {
    /// Whole seconds until the bucket holds a token again (at least 1).
    pub retry_after_s: u64,
}

#[derive(Debug, Clone, Copy)]
struct Bucket {
    tokens: f64,
    at: Instant,
}

/// The buckets of every tenant seen by this process.
pub struct TenantRateLimiter {
    limit: RateLimit,
    buckets: Mutex<HashMap<String, Bucket>>,
}

impl TenantRateLimiter {
    /// A limiter with one limit for every tenant.
    pub fn new(limit: RateLimit) -> Self {
        Self { limit, buckets: Mutex::default() }
    }

    /// The configured limit.
    pub fn limit(&self) -> RateLimit {
        self.limit
    }

    /// Take one request of `tenant` now.
    pub fn check(&self, tenant: &str) -> Result<(), Limited> {
        self.check_at(tenant, Instant::now())
    }

    /// Take one request of `tenant` at `now` (tests pass their own clock).
    pub fn check_at(&self, tenant: &str, now: Instant) -> Result<(), Limited> {
        let RateLimit { per_second, burst } = self.limit;
        if per_second <= 0.0 {
            return Ok(());
        }
        let capacity = burst.max(1) as f64;
        // A poisoned lock (a panic while holding it) still holds consistent buckets.
        let mut buckets = self.buckets.lock().unwrap_or_else(|e| e.into_inner());
        let b = buckets.entry(tenant.to_string()).or_insert(Bucket { tokens: capacity, at: now });
        let elapsed = now.saturating_duration_since(b.at).as_secs_f64();
        b.tokens = (b.tokens + elapsed * per_second).min(capacity);
        b.at = now;
        if b.tokens >= 1.0 {
            b.tokens -= 1.0;
            Ok(())
        } else {
            let wait = (1.0 - b.tokens) / per_second;
            Err(Limited { retry_after_s: (wait.ceil() as u64).max(1) })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn a_bucket_allows_its_burst_then_refills_at_the_rate() {
        let l = TenantRateLimiter::new(RateLimit { per_second: 2.0, burst: 3 });
        let t0 = Instant::now();
        for _ in 0..3 {
            assert_eq!(l.check_at("a", t0), Ok(()));
        }
        // Empty: the next token comes in 0.5 s, announced as 1 s.
        assert_eq!(l.check_at("a", t0), Err(Limited { retry_after_s: 1 }));
        // Another tenant has its own bucket.
        assert_eq!(l.check_at("b", t0), Ok(()));
        // 0.5 s later one token is back, and only one.
        let t1 = t0 + Duration::from_millis(500);
        assert_eq!(l.check_at("a", t1), Ok(()));
        assert!(l.check_at("a", t1).is_err());
        // After a long pause the bucket holds its burst, not more.
        let t2 = t1 + Duration::from_secs(60);
        for _ in 0..3 {
            assert_eq!(l.check_at("a", t2), Ok(()));
        }
        assert!(l.check_at("a", t2).is_err());
    }

    #[test]
    fn a_slow_rate_announces_the_whole_wait_and_zero_turns_it_off() {
        let l = TenantRateLimiter::new(RateLimit { per_second: 0.1, burst: 1 });
        let t0 = Instant::now();
        assert_eq!(l.check_at("a", t0), Ok(()));
        assert_eq!(l.check_at("a", t0), Err(Limited { retry_after_s: 10 }));
        let off = TenantRateLimiter::new(RateLimit { per_second: 0.0, burst: 0 });
        for _ in 0..10_000 {
            assert_eq!(off.check_at("a", t0), Ok(()));
        }
    }
}
