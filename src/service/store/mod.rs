//! What the service stores, behind two small traits: [`Repo`] (metadata: tokens, volumes, atlases,
//! jobs and their leases) and [`BlobStore`] (bytes: images, meshes, results). The embedded default
//! is SQLite + a local folder; PostgreSQL is the same [`sql::SqlRepo`] with another URL.

pub mod blob;
pub mod records;
pub mod s3;
pub mod series;
pub mod sql;

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::time::SystemTime;

use async_trait::async_trait;
use tokio::io::AsyncRead;

pub use records::*;
pub use series::*;

/// Errors of the stores (all internal to the client: mapped to 500 / 503).
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The database refused or failed.
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),
    /// Migrations failed.
    #[error("database migration: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A blob operation failed.
    #[error("blob {key}: {source}")]
    Blob { key: String, source: std::io::Error },
    /// A stored row does not decode (a bug or a foreign writer).
    #[error("stored record {0} is corrupt: {1}")]
    Corrupt(String, String),
    /// A blob key that names no safe path.
    #[error("invalid blob key '{0}'")]
    BadKey(String),
    /// The blob store's configuration is unusable (`blob_url`).
    #[error("{0}")]
    Config(String),
}

/// What inserting a job did.
#[derive(Debug)]
pub enum Inserted {
    /// The job was recorded.
    Created(JobRecord),
    /// A job with this tenant's idempotency key exists (returned as it is now).
    Existing(JobRecord),
    /// The queue already holds its limit of waiting jobs.
    QueueFull,
    /// The tenant already holds its limit of waiting jobs.
    TenantQuota,
}

/// What inserting a batch did.
#[derive(Debug, Clone, PartialEq)]
pub enum BatchInserted {
    /// The batch and all its jobs were recorded.
    Created,
    /// A batch with this tenant's idempotency key exists (nothing was recorded).
    Existing(BatchRecord),
    /// The queue has no room for all of its jobs (nothing was recorded).
    QueueFull,
    /// The tenant's quota of waiting jobs has no room for all of them (nothing was recorded).
    TenantQuota,
}

/// Bounds on waiting (queued) jobs, checked atomically with the insert.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QueueLimits {
    /// Queued jobs of all tenants together.
    pub max_queued: u64,
    /// Queued jobs of one tenant.
    pub max_queued_per_tenant: u64,
}

impl QueueLimits {
    /// No bound.
    pub const UNBOUNDED: QueueLimits = QueueLimits { max_queued: u64::MAX, max_queued_per_tenant: u64::MAX };
}

/// The memory a claimed job may need: only jobs whose estimate fits `free_bytes` are claimed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryFit {
    /// Bytes free in the claiming process's job budget.
    pub free_bytes: u64,
    /// What a job stored without an estimate (estimate 0) counts as.
    pub unknown_bytes: u64,
}

impl MemoryFit {
    /// Any job fits.
    pub const ANY: MemoryFit = MemoryFit { free_bytes: u64::MAX, unknown_bytes: 0 };

    /// The bytes `job` counts as.
    pub fn need(&self, job: &JobRecord) -> u64 {
        if job.estimate.memory_bytes == 0 {
            self.unknown_bytes
        } else {
            job.estimate.memory_bytes
        }
    }
}

/// What the rows point at in the blob store (for the start-up sweep, [`crate::service::sweep`]).
#[derive(Debug, Clone, Default)]
pub struct BlobReferences {
    /// Every volume's blob key.
    pub volume_keys: HashSet<String>,
    /// Every atlas's blob folder (`atlases/{tenant}/{id}`).
    pub atlas_prefixes: HashSet<String>,
    /// Every job's state and attempts.
    pub jobs: HashMap<String, (JobState, u64)>,
}

/// A stored blob, as a listing shows it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BlobEntry {
    /// Its key.
    pub key: String,
    /// Its length (bytes).
    pub len: u64,
    /// When it was last written (a put stamps the time of the put).
    pub modified: SystemTime,
}

/// What a claim did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Claim {
    /// The job claimed, if any fitted.
    pub job: Option<JobRecord>,
    /// The jobs it ended first ([`Repo::end_expired`]): their callbacks are the caller's to send.
    pub ended: Vec<String>,
}

/// What a heartbeat found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Heartbeat {
    /// The lease was extended.
    Held {
        /// A client asked to cancel.
        cancel_requested: bool,
    },
    /// The lease is no longer this worker's (expired and taken, or the job ended).
    Lost,
}

/// How a worker ends a job it holds.
#[derive(Debug, Clone)]
pub enum Finish {
    /// Results are stored; the summary goes into the job.
    Succeeded(serde_json::Value),
    /// A permanent failure.
    Failed(JobFailure),
    /// Stopped on request.
    Cancelled,
    /// A transient failure: queue it again, not before `not_before_ms`.
    Retry { failure: JobFailure, not_before_ms: i64 },
}

/// Metadata storage.
#[async_trait]
pub trait Repo: Send + Sync {
    /// Whether the store answers.
    async fn ping(&self) -> Result<(), StoreError>;
    /// The token with a hash (hex SHA-256 of the token), revoked and expired ones included.
    async fn token(&self, hash: &str) -> Result<Option<TokenRecord>, StoreError>;
    /// Record a token hash for a tenant, valid until `expires_ms` (Unix ms; `None`: no end).
    async fn add_token(
        &self,
        hash: &str,
        tenant: &str,
        name: &str,
        expires_ms: Option<i64>,
    ) -> Result<(), StoreError>;
    /// Revoke the live (not revoked, not expired) tokens a selector names; how many.
    async fn revoke_tokens(&self, which: &TokenSelector, now_ms: i64) -> Result<u64, StoreError>;
    /// Every token (of one tenant, if given), revoked and expired ones included, by tenant then
    /// age.
    async fn list_tokens(&self, tenant: Option<&str>) -> Result<Vec<TokenEntry>, StoreError>;
    /// Whether any live token exists at `now_ms`.
    async fn has_tokens(&self, now_ms: i64) -> Result<bool, StoreError>;

    /// Bytes a tenant's volumes and atlases hold in the blob store.
    async fn stored_bytes(&self, tenant: &str) -> Result<u64, StoreError>;
    /// Record a volume, unless the tenant's stored bytes plus this one's would pass
    /// `max_tenant_bytes` (checked in the same statement or locked transaction as the insert).
    async fn insert_volume(&self, v: &VolumeRecord, max_tenant_bytes: u64) -> Result<Stored, StoreError>;
    /// A tenant's volume.
    async fn volume(&self, tenant: &str, id: &str) -> Result<Option<VolumeRecord>, StoreError>;
    /// Delete a tenant's volume record; `false` when it did not exist.
    async fn delete_volume(&self, tenant: &str, id: &str) -> Result<bool, StoreError>;
    /// Whether a queued or running job uses the volume.
    async fn volume_in_use(&self, id: &str) -> Result<bool, StoreError>;

    /// Record an atlas (replacing one with the same id and tenant, for the built-in atlas), unless
    /// the tenant's other stored bytes plus this one's would pass `max_tenant_bytes`.
    async fn upsert_atlas(&self, a: &AtlasRecord, max_tenant_bytes: u64) -> Result<Stored, StoreError>;
    /// A tenant's atlas, or a built-in one.
    async fn atlas(&self, tenant: &str, id: &str) -> Result<Option<AtlasRecord>, StoreError>;
    /// A tenant's atlases and the built-in ones.
    async fn atlases(&self, tenant: &str) -> Result<Vec<AtlasRecord>, StoreError>;

    /// Record a queued job, unless its idempotency key exists or the queue is full (no
    /// per-tenant bound).
    async fn insert_job(&self, job: &JobRecord, max_queued: u64) -> Result<Inserted, StoreError> {
        self.insert_job_limited(job, QueueLimits { max_queued, max_queued_per_tenant: u64::MAX }).await
    }
    /// Record a queued job, unless its idempotency key exists, the queue is full or the tenant
    /// holds its quota of queued jobs. The bounds are checked in the same statement (SQLite) or
    /// transaction under one lock (PostgreSQL) as the insert, so concurrent requests cannot
    /// overshoot them.
    async fn insert_job_limited(&self, job: &JobRecord, limits: QueueLimits) -> Result<Inserted, StoreError>;
    /// A tenant's job.
    async fn job(&self, tenant: &str, id: &str) -> Result<Option<JobRecord>, StoreError>;
    /// A job by id alone (workers).
    async fn job_any_tenant(&self, id: &str) -> Result<Option<JobRecord>, StoreError>;
    /// A page of a tenant's jobs, newest first, optionally of one state, after a cursor.
    async fn jobs(
        &self,
        tenant: &str,
        state: Option<JobState>,
        after: Option<&str>,
        limit: u32,
    ) -> Result<Vec<JobRecord>, StoreError>;
    /// Ask to cancel: a queued job is cancelled at once, a running one is flagged.
    async fn request_cancel(
        &self,
        tenant: &str,
        id: &str,
        now_ms: i64,
    ) -> Result<Option<JobRecord>, StoreError>;
    /// Take the next job: queued or running with an expired lease and attempts left; interactive
    /// before batch, and within a priority round-robin across tenants (the tenant whose last claim
    /// is oldest first), then oldest first. Jobs whose lease expired with no attempts left are
    /// failed first.
    async fn claim(&self, worker: &str, now_ms: i64, lease_ms: i64) -> Result<Option<JobRecord>, StoreError> {
        Ok(self.claim_fitting(worker, now_ms, lease_ms, MemoryFit::ANY, true).await?.job)
    }
    /// [`claim`](Self::claim) among the jobs whose estimated memory fits `fit` (others are passed
    /// over and stay queued), and among `interactive` jobs only unless `batch_open` (the
    /// `batch_window` is open). It [ends the expired jobs](Self::end_expired) first and says which.
    async fn claim_fitting(
        &self,
        worker: &str,
        now_ms: i64,
        lease_ms: i64,
        fit: MemoryFit,
        batch_open: bool,
    ) -> Result<Claim, StoreError>;
    /// When the next job becomes claimable by time alone (Unix ms), after `now_ms`: the earliest
    /// `not_before` of a queued job (a retry's back-off, a client's `not_before`) or lease end of a
    /// running one, of `interactive` jobs only unless `batch_open`. `None`: nothing is due without
    /// a new event.
    async fn next_due(&self, now_ms: i64, batch_open: bool) -> Result<Option<i64>, StoreError>;
    /// End the running jobs whose lease expired and that cannot run again: cancelled when a
    /// client asked, failed (`lease_expired`) when out of attempts. Their ids (the caller sends
    /// their callbacks). [`claim_fitting`](Self::claim_fitting) does this first.
    async fn end_expired(&self, now_ms: i64) -> Result<Vec<String>, StoreError>;
    /// Put a held job back in the queue (a draining worker): the attempt is not counted; a job
    /// whose cancellation was asked is cancelled instead. The job's state now, or `None` when the
    /// lease is no longer `worker`'s (nothing changes).
    async fn release(&self, id: &str, worker: &str, now_ms: i64) -> Result<Option<JobState>, StoreError>;
    /// Extend a lease.
    async fn heartbeat(&self, id: &str, worker: &str, until_ms: i64) -> Result<Heartbeat, StoreError>;
    /// Record progress of a held job.
    async fn set_progress(&self, id: &str, worker: &str, p: &Progress) -> Result<(), StoreError>;
    /// End a held job; `false` when the lease was lost (nothing changes).
    async fn finish(&self, id: &str, worker: &str, how: &Finish, now_ms: i64) -> Result<bool, StoreError>;
    /// Count of jobs per state.
    async fn job_counts(&self) -> Result<Vec<(JobState, u64)>, StoreError>;
    /// Queued jobs per priority (claimable now or later).
    async fn queued_by_priority(&self) -> Result<Vec<(Priority, u64)>, StoreError>;

    /// Record a batch and its jobs in one transaction, unless the queue or the tenant's quota of
    /// waiting jobs has no room for all of them (then nothing is recorded).
    async fn insert_batch(
        &self,
        batch: &BatchRecord,
        jobs: &[JobRecord],
        limits: QueueLimits,
    ) -> Result<BatchInserted, StoreError>;
    /// A tenant's batch.
    async fn batch(&self, tenant: &str, id: &str) -> Result<Option<BatchRecord>, StoreError>;
    /// A page of a tenant's batches, newest first, after a cursor (`created_ms:id`).
    async fn batches(
        &self,
        tenant: &str,
        after: Option<&str>,
        limit: u32,
    ) -> Result<Vec<BatchRecord>, StoreError>;
    /// The jobs of a batch, in item order.
    async fn batch_jobs(&self, batch_id: &str) -> Result<Vec<JobRecord>, StoreError>;
    /// Count of a batch's jobs per state.
    async fn batch_counts(&self, batch_id: &str) -> Result<Vec<(JobState, u64)>, StoreError>;
    /// Mark a batch ended, once: `true` for the one call that finds every job of the batch ended
    /// and the batch not yet marked (its callback is then sent by that caller).
    async fn mark_batch_ended(&self, batch_id: &str) -> Result<bool, StoreError>;
    /// Batches (tenant, id) whose jobs have all ended but that are not marked ended: their last
    /// job ended without a worker's end step (a lease that expired with no attempts left, a
    /// process that died between recording the end and marking the batch).
    async fn unmarked_ended_batches(&self) -> Result<Vec<(String, String)>, StoreError>;
    /// Every blob key and folder the rows point at, and every job's state.
    async fn blob_references(&self) -> Result<BlobReferences, StoreError>;

    // DICOM intake ([`series`]).
    /// Record a received instance (its file already in the spool): nothing when the same SOP
    /// Instance UID with the same bytes is recorded; else the instance row (new, or its bytes
    /// replaced) and the series' open revision, opened when none is.
    async fn record_instance(&self, i: &InstanceArrival, now_ms: i64)
        -> Result<InstanceRecorded, StoreError>;
    /// Claim (`closing`) the open revisions of `node` whose last new instance is before
    /// `quiet_before_ms`, and its `closing` ones claimed before `stale_before_ms` (a process that
    /// died while making the volume).
    async fn claim_quiet_series(
        &self,
        node: &str,
        quiet_before_ms: i64,
        stale_before_ms: i64,
        now_ms: i64,
    ) -> Result<Vec<SeriesRecord>, StoreError>;
    /// End a claimed revision.
    async fn end_series(&self, id: &str, end: &SeriesEnd, now_ms: i64) -> Result<(), StoreError>;
    /// One of a tenant's revisions.
    async fn series(&self, tenant: &str, id: &str) -> Result<Option<SeriesRecord>, StoreError>;
    /// A tenant's revisions, newest first.
    async fn list_series(&self, tenant: &str, limit: u32) -> Result<Vec<SeriesRecord>, StoreError>;
    /// The series of `node` with no open or closing revision whose last revision ended before
    /// `before_ms`, each with all its revisions.
    async fn expired_series(&self, node: &str, before_ms: i64) -> Result<Vec<Vec<SeriesRecord>>, StoreError>;
    /// Forget a series: its instance rows and its revisions.
    async fn forget_series(&self, tenant: &str, series_instance_uid: &str) -> Result<(), StoreError>;
    /// Queue the results of a succeeded job for each of `peers` (once per job and peer).
    async fn queue_exports(
        &self,
        job_id: &str,
        tenant: &str,
        peers: &[String],
        now_ms: i64,
    ) -> Result<(), StoreError>;
    /// Claim (`sending`) the pending exports due by `now_ms`, and the sending ones claimed before
    /// `stale_before_ms`.
    async fn claim_due_exports(
        &self,
        now_ms: i64,
        stale_before_ms: i64,
    ) -> Result<Vec<ExportRecord>, StoreError>;
    /// Record an export attempt's end.
    async fn end_export(&self, id: &str, end: &ExportEnd, now_ms: i64) -> Result<(), StoreError>;
    /// A job's exports.
    async fn job_exports(&self, job_id: &str) -> Result<Vec<ExportRecord>, StoreError>;
    /// The earliest `next_at` of the pending exports (for the exporter's sleep).
    async fn next_export_due(&self) -> Result<Option<i64>, StoreError>;
}

/// A readable blob.
pub type BlobReader = Pin<Box<dyn AsyncRead + Send>>;

/// Byte storage by key (`volumes/{id}/image.nii`, `results/{job}/mesh.vtk`, …).
#[async_trait]
pub trait BlobStore: Send + Sync {
    /// Store a local file under `key`, taking it (the file is moved when possible).
    async fn put_file(&self, key: &str, src: &Path) -> Result<(), StoreError>;
    /// A local path holding the blob's bytes (a cached download for remote stores).
    async fn local_path(&self, key: &str) -> Result<Option<PathBuf>, StoreError>;
    /// Open a blob for streaming: its length and a reader; `None` when absent.
    async fn open(&self, key: &str) -> Result<Option<(u64, BlobReader)>, StoreError>;
    /// Delete every blob whose key starts with `prefix/`.
    async fn delete_prefix(&self, prefix: &str) -> Result<(), StoreError>;
    /// Every blob.
    async fn list(&self) -> Result<Vec<BlobEntry>, StoreError>;
    /// Delete one blob (absent: nothing to do).
    async fn delete(&self, key: &str) -> Result<(), StoreError>;
    /// Remove empty folders last changed before `before` (stores without folders: nothing to do);
    /// how many.
    async fn prune_empty_folders(&self, _before: SystemTime) -> Result<u64, StoreError> {
        Ok(0)
    }
    /// A scratch folder on local disk for uploads and job work (same file system as the store when
    /// local, so puts are renames).
    fn scratch(&self) -> PathBuf;
}
