//! A short-lived cache of job JSON for `GET /v1/jobs/{id}`, the endpoint clients poll. Changes
//! made by this process (progress, end, cancel) remove the entry at once; changes made by other
//! processes (separate workers) show within `job_cache_ms`. Each local change is also announced
//! to [`JobCache::subscribe`]rs (the job event streams), so they need not poll the store.

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use bytes::Bytes;

/// Job id → (when stored, tenant, JSON).
pub struct JobCache {
    ttl: Duration,
    map: Mutex<HashMap<String, (Instant, String, Bytes)>>,
    /// Single flight: one store read per job at a time refreshes an entry while the other
    /// requests for it wait, instead of all of them reading the store at once.
    stripes: Vec<tokio::sync::Mutex<()>>,
    /// Ids of jobs changed by this process.
    changes: tokio::sync::broadcast::Sender<std::sync::Arc<str>>,
}

/// Announcements kept for a slow event stream before it misses some (it then reads the store).
const CHANGE_BACKLOG: usize = 1024;

impl JobCache {
    /// A cache keeping entries for `ttl_ms` (0: never keeps anything).
    pub fn new(ttl_ms: u64) -> Self {
        Self {
            ttl: Duration::from_millis(ttl_ms),
            map: Mutex::new(HashMap::new()),
            stripes: (0..16).map(|_| tokio::sync::Mutex::new(())).collect(),
            changes: tokio::sync::broadcast::channel(CHANGE_BACKLOG).0,
        }
    }

    /// The lock to hold while refreshing a job's entry.
    pub async fn refresh_lock(&self, id: &str) -> tokio::sync::MutexGuard<'_, ()> {
        use std::hash::{Hash, Hasher};
        let mut h = std::collections::hash_map::DefaultHasher::new();
        id.hash(&mut h);
        self.stripes[(h.finish() % self.stripes.len() as u64) as usize].lock().await
    }

    /// The fresh JSON of a tenant's job.
    pub fn get(&self, tenant: &str, id: &str) -> Option<Bytes> {
        let map = self.map.lock().ok()?;
        let (at, t, bytes) = map.get(id)?;
        (t == tenant && at.elapsed() < self.ttl).then(|| bytes.clone())
    }

    /// Keep a job's JSON.
    pub fn put(&self, tenant: &str, id: &str, json: Bytes) {
        if self.ttl.is_zero() {
            return;
        }
        if let Ok(mut map) = self.map.lock() {
            if map.len() > 10_000 {
                let ttl = self.ttl;
                map.retain(|_, (at, _, _)| at.elapsed() < ttl);
            }
            map.insert(id.to_string(), (Instant::now(), tenant.to_string(), json));
        }
    }

    /// Forget a job (it changed) and announce the change.
    pub fn invalidate(&self, id: &str) {
        if let Ok(mut map) = self.map.lock() {
            map.remove(id);
        }
        // No receivers is not an error: nobody follows the job.
        let _ = self.changes.send(id.into());
    }

    /// The ids of jobs this process changes from now on.
    pub fn subscribe(&self) -> tokio::sync::broadcast::Receiver<std::sync::Arc<str>> {
        self.changes.subscribe()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_are_per_tenant_expire_and_invalidate() {
        let c = JobCache::new(60_000);
        c.put("a", "j1", Bytes::from_static(b"{}"));
        assert!(c.get("a", "j1").is_some());
        assert!(c.get("b", "j1").is_none(), "another tenant read a cached job");
        c.invalidate("j1");
        assert!(c.get("a", "j1").is_none());
        let off = JobCache::new(0);
        off.put("a", "j1", Bytes::from_static(b"{}"));
        assert!(off.get("a", "j1").is_none());
    }
}
