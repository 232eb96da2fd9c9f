//! [`Repo`] on SQL through sqlx's `Any` driver: SQLite (the embedded default, WAL) or PostgreSQL
//! (many API and worker processes; jobs are claimed with `FOR UPDATE SKIP LOCKED`). One schema and
//! one set of statements serve both; only the claim's row lock differs.

use async_trait::async_trait;
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::{AnyPool, Executor, Row};

use super::*;
use crate::service::job_limits::JobCost;
use crate::service::jobs::failure::JobFailureCode;
use crate::service::wakeup;

mod series;

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("./migrations");

/// The SQL job store.
pub struct SqlRepo {
    pool: AnyPool,
    postgres: bool,
}

const JOB_COLUMNS: &str = "id, tenant, state, priority, spec, idempotency_key, request_hash, attempts, \
    max_attempts, lease_owner, lease_until, not_before, cancel_requested, progress, summary, error, \
    created_at, started_at, finished_at, estimated_memory_bytes, estimated_seconds, batch_id, batch_item, \
    retry_of";

/// Insert one job row, if the queue bounds `$14` (all tenants) and `$15` (this tenant) leave room;
/// with `$21 = 0` unchecked (a batch's rows, checked once for all of them: counting the queue per
/// row would make a batch quadratic in its size).
const INSERT_JOB: &str =
    "INSERT INTO jobs (id, tenant, state, priority, spec, idempotency_key, request_hash, \
    attempts, max_attempts, not_before, cancel_requested, progress, created_at, subject_volume_id, \
    subject_mask_volume_id, estimated_memory_bytes, estimated_seconds, batch_id, batch_item, retry_of) \
    SELECT $1, $2, $3, $4, $5, $6, $7, 0, $8, $9, 0, $10, $11, $12, $13, $16, $17, $18, $19, $20 \
    WHERE $21 = 0 OR ((SELECT COUNT(*) FROM jobs WHERE state = 'queued') < $14 \
    AND (SELECT COUNT(*) FROM jobs WHERE state = 'queued' AND tenant = $2) < $15)";

/// The batch columns, in [`SqlRepo::batch_from_row`]'s order.
const BATCH_COLUMNS: &str = "id, tenant, spec, items, idempotency_key, request_hash, created_at";

impl SqlRepo {
    /// Connect (creating a SQLite file if missing) and run the migrations.
    pub async fn connect(url: &str) -> Result<Self, StoreError> {
        sqlx::any::install_default_drivers();
        let postgres = wakeup::is_postgres(url);
        let pool = AnyPoolOptions::new()
            .max_connections(if postgres { 16 } else { 8 })
            .after_connect(move |conn, _| {
                Box::pin(async move {
                    if !postgres {
                        conn.execute("PRAGMA journal_mode = WAL").await?;
                        conn.execute("PRAGMA busy_timeout = 10000").await?;
                        // FULL: a commit (a 202'd job, a `succeeded` row) survives a power loss;
                        // NORMAL in WAL mode may lose the last commits.
                        conn.execute("PRAGMA synchronous = FULL").await?;
                    }
                    Ok(())
                })
            })
            .connect(url)
            .await?;
        MIGRATOR.run(&pool).await?;
        Ok(Self { pool, postgres })
    }

    /// `NOTIFY` the queued-jobs channel (PostgreSQL), outside a transaction: delivered at once.
    async fn notify_jobs(&self) -> Result<(), StoreError> {
        sqlx::query(NOTIFY).bind(wakeup::JOBS_CHANNEL).bind("").execute(&self.pool).await?;
        Ok(())
    }

    /// Announce that job `id` changed to every process (PostgreSQL; other stores: nothing), for
    /// their job caches and event streams.
    async fn notify_change(&self, id: &str) -> Result<(), StoreError> {
        if self.postgres {
            sqlx::query(NOTIFY).bind(wakeup::CHANGES_CHANNEL).bind(id).execute(&self.pool).await?;
        }
        Ok(())
    }

    fn job_from_row(row: &AnyRow) -> Result<JobRecord, StoreError> {
        let id: String = row.try_get("id")?;
        let corrupt = |what: &str| StoreError::Corrupt(format!("job {id}"), what.to_string());
        let json =
            |col: &str| -> Result<Option<String>, StoreError> { Ok(row.try_get::<Option<String>, _>(col)?) };
        let state: String = row.try_get("state")?;
        Ok(JobRecord {
            tenant: row.try_get("tenant")?,
            state: JobState::parse(&state).ok_or_else(|| corrupt("state"))?,
            priority: Priority::from_rank(row.try_get("priority")?),
            spec: serde_json::from_str(&row.try_get::<String, _>("spec")?)
                .map_err(|e| corrupt(&e.to_string()))?,
            idempotency_key: row.try_get("idempotency_key")?,
            request_hash: row.try_get("request_hash")?,
            estimate: JobCost {
                memory_bytes: row.try_get::<i64, _>("estimated_memory_bytes")?.max(0) as u64,
                seconds: row.try_get::<i64, _>("estimated_seconds")?.max(0) as u64,
            },
            attempts: row.try_get::<i64, _>("attempts")? as u64,
            max_attempts: row.try_get::<i64, _>("max_attempts")? as u64,
            lease_owner: row.try_get("lease_owner")?,
            lease_until_ms: row.try_get("lease_until")?,
            not_before_ms: row.try_get("not_before")?,
            cancel_requested: row.try_get::<i64, _>("cancel_requested")? != 0,
            progress: serde_json::from_str(&row.try_get::<String, _>("progress")?).unwrap_or_default(),
            summary: json("summary")?.and_then(|s| serde_json::from_str(&s).ok()),
            error: json("error")?.and_then(|s| serde_json::from_str(&s).ok()),
            created_ms: row.try_get("created_at")?,
            started_ms: row.try_get("started_at")?,
            finished_ms: row.try_get("finished_at")?,
            lineage: Lineage {
                batch: match row.try_get::<Option<String>, _>("batch_id")? {
                    Some(b) => {
                        Some((b, row.try_get::<Option<i64>, _>("batch_item")?.unwrap_or(0).max(0) as u64))
                    }
                    None => None,
                },
                retry_of: row.try_get("retry_of")?,
            },
            id,
        })
    }

    fn batch_from_row(row: &AnyRow) -> Result<BatchRecord, StoreError> {
        let id: String = row.try_get("id")?;
        Ok(BatchRecord {
            tenant: row.try_get("tenant")?,
            spec: serde_json::from_str(&row.try_get::<String, _>("spec")?)
                .map_err(|e| StoreError::Corrupt(format!("batch {id}"), e.to_string()))?,
            items: row.try_get::<i64, _>("items")?.max(0) as u64,
            idempotency_key: row.try_get("idempotency_key")?,
            request_hash: row.try_get("request_hash")?,
            created_ms: row.try_get("created_at")?,
            id,
        })
    }

    /// Insert `job` within `tx` under the queue bounds `limits`; whether it was inserted.
    async fn insert_job_row(
        tx: &mut sqlx::Transaction<'_, sqlx::Any>,
        job: &JobRecord,
        limits: QueueLimits,
    ) -> Result<bool, sqlx::Error> {
        let (batch_id, batch_item) = match &job.lineage.batch {
            Some((b, i)) => (Some(b.clone()), Some(clamp_i64(*i))),
            None => (None, None),
        };
        let r = sqlx::query(INSERT_JOB)
            .bind(&job.id)
            .bind(&job.tenant)
            .bind(job.state.as_str())
            .bind(job.priority.rank())
            .bind(to_json(&job.spec))
            .bind(&job.idempotency_key)
            .bind(&job.request_hash)
            .bind(job.max_attempts as i64)
            .bind(job.not_before_ms)
            .bind(to_json(&job.progress))
            .bind(job.created_ms)
            .bind(&job.spec.subject_volume_id)
            .bind(&job.spec.subject_mask_volume_id)
            .bind(clamp_i64(limits.max_queued))
            .bind(clamp_i64(limits.max_queued_per_tenant))
            .bind(clamp_i64(job.estimate.memory_bytes))
            .bind(clamp_i64(job.estimate.seconds))
            .bind(batch_id)
            .bind(batch_item)
            .bind(&job.lineage.retry_of)
            .bind(i64::from(limits != QueueLimits::UNBOUNDED))
            .execute(&mut **tx)
            .await?;
        Ok(r.rows_affected() == 1)
    }

    /// Take the queue lock (PostgreSQL; SQLite's writer lock serialises writes anyway).
    async fn lock_queue(&self, tx: &mut sqlx::Transaction<'_, sqlx::Any>) -> Result<(), sqlx::Error> {
        if self.postgres {
            // READ COMMITTED gives each statement its own snapshot: without one lock, two inserts
            // could both see room for one more. Held until commit.
            sqlx::query("SELECT 1 AS locked FROM (SELECT pg_advisory_xact_lock($1)) AS l")
                .bind(QUEUE_LOCK_KEY)
                .execute(&mut **tx)
                .await?;
        }
        Ok(())
    }

    /// Queued jobs of all tenants and of `tenant`.
    async fn queued_counts(
        tx: &mut sqlx::Transaction<'_, sqlx::Any>,
        tenant: &str,
    ) -> Result<(u64, u64), sqlx::Error> {
        let row = sqlx::query(
            "SELECT (SELECT COUNT(*) FROM jobs WHERE state = 'queued') AS total, \
             (SELECT COUNT(*) FROM jobs WHERE state = 'queued' AND tenant = $1) AS mine",
        )
        .bind(tenant)
        .fetch_one(&mut **tx)
        .await?;
        Ok((row.try_get::<i64, _>("total")? as u64, row.try_get::<i64, _>("mine")? as u64))
    }
}

/// `NOTIFY channel $1, payload $2` as a statement the `Any` driver can run (`pg_notify` returns
/// `void`, which it cannot decode).
const NOTIFY: &str = "SELECT 1 AS sent FROM (SELECT pg_notify($1, $2)) AS n";

/// The PostgreSQL advisory lock that serialises inserts into the queue ("atlasmor").
const QUEUE_LOCK_KEY: i64 = 0x6174_6c61_736d_6f72;

/// The PostgreSQL advisory lock that serialises volume and atlas inserts under the byte quota
/// ("atlasbyt").
const STORED_BYTES_LOCK_KEY: i64 = 0x6174_6c61_7362_7974;

/// The bytes tenant `$1` stores (volumes and atlases), as one BIGINT expression.
const STORED_BY_TENANT: &str =
    "(CAST((SELECT COALESCE(SUM(stored_bytes), 0) FROM volumes WHERE tenant = $1) \
    AS BIGINT) + CAST((SELECT COALESCE(SUM(stored_bytes), 0) FROM atlases WHERE tenant = $1) AS BIGINT))";

/// The largest priority rank a claim may take: every job while the batch window is open,
/// `interactive` ones only otherwise.
fn lowest_priority(batch_open: bool) -> i64 {
    if batch_open {
        Priority::Batch.rank()
    } else {
        Priority::Interactive.rank()
    }
}

/// A count bound as an SQL integer (`u64::MAX`: no bound).
fn clamp_i64(n: u64) -> i64 {
    i64::try_from(n).unwrap_or(i64::MAX)
}

fn to_json<T: serde::Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_else(|_| "null".into())
}

#[async_trait]
impl Repo for SqlRepo {
    async fn ping(&self) -> Result<(), StoreError> {
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    async fn token(&self, hash: &str) -> Result<Option<TokenRecord>, StoreError> {
        let row = sqlx::query("SELECT tenant, name, expires_at, revoked_at FROM tokens WHERE hash = $1")
            .bind(hash)
            .fetch_optional(&self.pool)
            .await?;
        row.map(|r| {
            Ok(TokenRecord {
                tenant: r.try_get("tenant")?,
                name: r.try_get("name")?,
                expires_ms: r.try_get("expires_at")?,
                revoked_ms: r.try_get("revoked_at")?,
            })
        })
        .transpose()
    }

    async fn add_token(
        &self,
        hash: &str,
        tenant: &str,
        name: &str,
        expires_ms: Option<i64>,
    ) -> Result<(), StoreError> {
        sqlx::query(
            "INSERT INTO tokens (hash, tenant, name, created_at, expires_at) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(hash)
        .bind(tenant)
        .bind(name)
        .bind(now_ms())
        .bind(expires_ms)
        .execute(&self.pool)
        .await?;
        Ok(())
    }

    async fn revoke_tokens(&self, which: &TokenSelector, now: i64) -> Result<u64, StoreError> {
        const LIVE: &str = "revoked_at IS NULL AND (expires_at IS NULL OR expires_at > $1)";
        let r = match which {
            TokenSelector::Hash(hash) => {
                let q = format!("UPDATE tokens SET revoked_at = $1 WHERE {LIVE} AND hash = $2");
                sqlx::query(sqlx::AssertSqlSafe(q)).bind(now).bind(hash).execute(&self.pool).await?
            }
            TokenSelector::Tenant { tenant, name } => {
                let q = format!(
                    "UPDATE tokens SET revoked_at = $1 WHERE {LIVE} AND tenant = $2 AND ($3 = '' OR name = $3)"
                );
                sqlx::query(sqlx::AssertSqlSafe(q))
                    .bind(now)
                    .bind(tenant)
                    .bind(name.as_deref().unwrap_or(""))
                    .execute(&self.pool)
                    .await?
            }
        };
        Ok(r.rows_affected())
    }

    async fn list_tokens(&self, tenant: Option<&str>) -> Result<Vec<TokenEntry>, StoreError> {
        let rows = sqlx::query(
            "SELECT hash, tenant, name, created_at, expires_at, revoked_at FROM tokens \
             WHERE ($1 = '' OR tenant = $1) ORDER BY tenant, created_at, hash",
        )
        .bind(tenant.unwrap_or(""))
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(TokenEntry {
                    hash: r.try_get("hash")?,
                    tenant: r.try_get("tenant")?,
                    name: r.try_get("name")?,
                    created_ms: r.try_get("created_at")?,
                    expires_ms: r.try_get("expires_at")?,
                    revoked_ms: r.try_get("revoked_at")?,
                })
            })
            .collect()
    }

    async fn has_tokens(&self, now: i64) -> Result<bool, StoreError> {
        let row = sqlx::query(
            "SELECT COUNT(*) AS n FROM tokens WHERE revoked_at IS NULL AND (expires_at IS NULL OR expires_at > $1)",
        )
        .bind(now)
        .fetch_one(&self.pool)
        .await?;
        Ok(row.try_get::<i64, _>("n")? > 0)
    }

    async fn stored_bytes(&self, tenant: &str) -> Result<u64, StoreError> {
        let q = format!("SELECT {STORED_BY_TENANT} AS n");
        let row = sqlx::query(sqlx::AssertSqlSafe(q)).bind(tenant).fetch_one(&self.pool).await?;
        Ok(row.try_get::<i64, _>("n")?.max(0) as u64)
    }

    async fn insert_volume(&self, v: &VolumeRecord, max_tenant_bytes: u64) -> Result<Stored, StoreError> {
        let mut tx = self.begin_quota_insert().await?;
        let q = format!(
            "INSERT INTO volumes (id, tenant, info, blob_key, created_at, stored_bytes) \
             SELECT $3, $1, $4, $5, $6, $7 WHERE {STORED_BY_TENANT} + $7 <= $2"
        );
        let r = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(&v.tenant)
            .bind(clamp_i64(max_tenant_bytes))
            .bind(&v.info.id)
            .bind(to_json(&v.info))
            .bind(&v.blob_key)
            .bind(now_ms())
            .bind(clamp_i64(v.stored_bytes))
            .execute(&mut *tx)
            .await?;
        self.end_quota_insert(tx, &v.tenant, r.rows_affected()).await
    }

    async fn volume(&self, tenant: &str, id: &str) -> Result<Option<VolumeRecord>, StoreError> {
        let row = sqlx::query(
            "SELECT tenant, info, blob_key, stored_bytes FROM volumes WHERE id = $1 AND tenant = $2",
        )
        .bind(id)
        .bind(tenant)
        .fetch_optional(&self.pool)
        .await?;
        row.map(|r| {
            Ok(VolumeRecord {
                info: serde_json::from_str(&r.try_get::<String, _>("info")?)
                    .map_err(|e| StoreError::Corrupt(format!("volume {id}"), e.to_string()))?,
                tenant: r.try_get("tenant")?,
                blob_key: r.try_get("blob_key")?,
                stored_bytes: r.try_get::<i64, _>("stored_bytes")?.max(0) as u64,
            })
        })
        .transpose()
    }

    async fn delete_volume(&self, tenant: &str, id: &str) -> Result<bool, StoreError> {
        let r = sqlx::query("DELETE FROM volumes WHERE id = $1 AND tenant = $2")
            .bind(id)
            .bind(tenant)
            .execute(&self.pool)
            .await?;
        Ok(r.rows_affected() > 0)
    }

    async fn volume_in_use(&self, id: &str) -> Result<bool, StoreError> {
        let row = sqlx::query(
            "SELECT COUNT(*) AS n FROM jobs WHERE state IN ('queued', 'running') \
             AND (subject_volume_id = $1 OR subject_mask_volume_id = $1)",
        )
        .bind(id)
        .fetch_one(&self.pool)
        .await?;
        Ok(row.try_get::<i64, _>("n")? > 0)
    }

    async fn upsert_atlas(&self, a: &AtlasRecord, max_tenant_bytes: u64) -> Result<Stored, StoreError> {
        let mut tx = self.begin_quota_insert().await?;
        // The row it replaces no longer counts; a refusal rolls the delete back.
        sqlx::query("DELETE FROM atlases WHERE id = $1 AND tenant = $2")
            .bind(&a.info.id)
            .bind(&a.tenant)
            .execute(&mut *tx)
            .await?;
        let q = format!(
            "INSERT INTO atlases (id, tenant, info, created_at, stored_bytes) \
             SELECT $3, $1, $4, $5, $6 WHERE {STORED_BY_TENANT} + $6 <= $2"
        );
        let r = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(&a.tenant)
            .bind(clamp_i64(max_tenant_bytes))
            .bind(&a.info.id)
            .bind(to_json(&a.info))
            .bind(now_ms())
            .bind(clamp_i64(a.stored_bytes))
            .execute(&mut *tx)
            .await?;
        self.end_quota_insert(tx, &a.tenant, r.rows_affected()).await
    }

    async fn atlas(&self, tenant: &str, id: &str) -> Result<Option<AtlasRecord>, StoreError> {
        let rows = sqlx::query(
            "SELECT tenant, info, stored_bytes FROM atlases WHERE id = $1 AND (tenant = $2 OR tenant = '*')",
        )
        .bind(id)
        .bind(tenant)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(atlas_from_row).next().transpose()
    }

    async fn atlases(&self, tenant: &str) -> Result<Vec<AtlasRecord>, StoreError> {
        let rows = sqlx::query(
            "SELECT tenant, info, stored_bytes FROM atlases WHERE tenant = $1 OR tenant = '*' \
             ORDER BY created_at, id",
        )
        .bind(tenant)
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(atlas_from_row).collect()
    }

    async fn insert_job_limited(&self, job: &JobRecord, limits: QueueLimits) -> Result<Inserted, StoreError> {
        if let Some(key) = &job.idempotency_key {
            if let Some(existing) = self.job_by_key(&job.tenant, key).await? {
                return Ok(Inserted::Existing(existing));
            }
        }
        let mut tx = self.pool.begin().await?;
        self.lock_queue(&mut tx).await?;
        // SQLite: one writer at a time, and a write statement takes the write lock before it reads,
        // so the counts and the insert are one atomic step.
        let result = Self::insert_job_row(&mut tx, job, limits).await;
        match result {
            Ok(true) => {
                if self.postgres {
                    // Delivered at commit to every listening process (service::wakeup).
                    sqlx::query(NOTIFY).bind(wakeup::JOBS_CHANNEL).bind("").execute(&mut *tx).await?;
                }
                tx.commit().await?;
                Ok(Inserted::Created(job.clone()))
            }
            Ok(false) => {
                // Which bound: read under the same lock, for the answer only.
                let row =
                    sqlx::query("SELECT COUNT(*) AS n FROM jobs WHERE state = 'queued' AND tenant = $1")
                        .bind(&job.tenant)
                        .fetch_one(&mut *tx)
                        .await?;
                let tenant_queued = row.try_get::<i64, _>("n")? as u64;
                tx.rollback().await?;
                Ok(if tenant_queued >= limits.max_queued_per_tenant {
                    Inserted::TenantQuota
                } else {
                    Inserted::QueueFull
                })
            }
            // Two requests with one key at once: the other one won.
            Err(sqlx::Error::Database(e)) if e.is_unique_violation() => {
                drop(tx);
                match self.job_by_key(&job.tenant, job.idempotency_key.as_deref().unwrap_or("")).await? {
                    Some(existing) => Ok(Inserted::Existing(existing)),
                    None => Err(StoreError::Corrupt(format!("job {}", job.id), "duplicate id".into())),
                }
            }
            Err(e) => Err(e.into()),
        }
    }

    async fn job(&self, tenant: &str, id: &str) -> Result<Option<JobRecord>, StoreError> {
        let q = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1 AND tenant = $2");
        let row =
            sqlx::query(sqlx::AssertSqlSafe(q)).bind(id).bind(tenant).fetch_optional(&self.pool).await?;
        row.as_ref().map(Self::job_from_row).transpose()
    }

    async fn job_any_tenant(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        let q = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1");
        let row = sqlx::query(sqlx::AssertSqlSafe(q)).bind(id).fetch_optional(&self.pool).await?;
        row.as_ref().map(Self::job_from_row).transpose()
    }

    async fn jobs(
        &self,
        tenant: &str,
        state: Option<JobState>,
        after: Option<&str>,
        limit: u32,
    ) -> Result<Vec<JobRecord>, StoreError> {
        // Cursor: "created_ms:id" of the last job of the previous page.
        let (c_ms, c_id) = match after.and_then(|c| c.split_once(':')) {
            Some((ms, id)) => (ms.parse::<i64>().unwrap_or(i64::MAX), id.to_string()),
            None => (i64::MAX, String::new()),
        };
        let q = format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE tenant = $1 AND ($2 = '' OR state = $2) \
             AND (created_at < $3 OR (created_at = $3 AND id < $4) OR $4 = '') \
             ORDER BY created_at DESC, id DESC LIMIT $5"
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(tenant)
            .bind(state.map(|s| s.as_str()).unwrap_or(""))
            .bind(c_ms)
            .bind(c_id)
            .bind(limit as i64)
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(Self::job_from_row).collect()
    }

    async fn request_cancel(
        &self,
        tenant: &str,
        id: &str,
        now: i64,
    ) -> Result<Option<JobRecord>, StoreError> {
        sqlx::query(
            "UPDATE jobs SET state = 'cancelled', finished_at = $3, cancel_requested = 1 \
             WHERE id = $1 AND tenant = $2 AND state = 'queued'",
        )
        .bind(id)
        .bind(tenant)
        .bind(now)
        .execute(&self.pool)
        .await?;
        sqlx::query(
            "UPDATE jobs SET cancel_requested = 1 WHERE id = $1 AND tenant = $2 AND state = 'running'",
        )
        .bind(id)
        .bind(tenant)
        .execute(&self.pool)
        .await?;
        self.notify_change(id).await?;
        self.job(tenant, id).await
    }

    async fn claim_fitting(
        &self,
        worker: &str,
        now: i64,
        lease_ms: i64,
        fit: MemoryFit,
        batch_open: bool,
    ) -> Result<Claim, StoreError> {
        // Expired leases first: cancelled on request, failed when out of attempts.
        let ended = self.end_expired(now).await?;
        // Within a priority, the tenant whose last claim is oldest (or who never had one) goes
        // first, so one tenant's backlog cannot starve another's job; then oldest first.
        let lock = if self.postgres { "FOR UPDATE OF j SKIP LOCKED" } else { "" };
        let q = format!(
            "UPDATE jobs SET state = 'running', lease_owner = $1, lease_until = $2, attempts = attempts + 1, \
             started_at = $3 WHERE id = (SELECT j.id FROM jobs j LEFT JOIN tenant_turns t ON t.tenant = j.tenant \
             WHERE j.cancel_requested = 0 AND ((j.state = 'queued' AND j.not_before <= $3) OR \
             (j.state = 'running' AND j.lease_until < $3 AND j.attempts < j.max_attempts)) \
             AND (CASE WHEN j.estimated_memory_bytes > 0 THEN j.estimated_memory_bytes ELSE $5 END) <= $4 \
             AND j.priority <= $6 \
             ORDER BY j.priority, COALESCE(t.last_claim, 0), j.created_at, j.id LIMIT 1 {lock}) \
             RETURNING {JOB_COLUMNS}"
        );
        let row = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(worker)
            .bind(now + lease_ms)
            .bind(now)
            .bind(clamp_i64(fit.free_bytes))
            .bind(clamp_i64(fit.unknown_bytes))
            .bind(lowest_priority(batch_open))
            .fetch_optional(&self.pool)
            .await?;
        let job = row.as_ref().map(Self::job_from_row).transpose()?;
        if let Some(j) = &job {
            // The tenant's turn. Not in the claim's transaction: a crash between the two costs one
            // turn of fairness, never a job.
            sqlx::query(
                "INSERT INTO tenant_turns (tenant, last_claim) VALUES ($1, $2) \
                 ON CONFLICT (tenant) DO UPDATE SET last_claim = excluded.last_claim",
            )
            .bind(&j.tenant)
            .bind(now)
            .execute(&self.pool)
            .await?;
            if self.postgres {
                // A new lease is a new due time: an idle worker elsewhere wakes to note it
                // (service::wakeup), so a lease that runs out is taken without waiting for a poll.
                self.notify_jobs().await?;
                self.notify_change(&j.id).await?;
            }
        }
        Ok(Claim { job, ended })
    }

    async fn next_due(&self, now: i64, batch_open: bool) -> Result<Option<i64>, StoreError> {
        // A lease is claimable once `lease_until < now`: one millisecond after it.
        let row = sqlx::query(
            "SELECT MIN(due) AS due FROM (\
             SELECT not_before AS due FROM jobs WHERE state = 'queued' AND cancel_requested = 0 \
             AND not_before > $1 AND priority <= $2 \
             UNION ALL SELECT lease_until + 1 AS due FROM jobs WHERE state = 'running' AND lease_until >= $1 \
             AND priority <= $2\
             ) AS d",
        )
        .bind(now)
        .bind(lowest_priority(batch_open))
        .fetch_one(&self.pool)
        .await?;
        Ok(row.try_get::<Option<i64>, _>("due")?)
    }

    async fn heartbeat(&self, id: &str, worker: &str, until: i64) -> Result<Heartbeat, StoreError> {
        let row = sqlx::query(
            "UPDATE jobs SET lease_until = $3 WHERE id = $1 AND lease_owner = $2 AND state = 'running' \
             RETURNING cancel_requested",
        )
        .bind(id)
        .bind(worker)
        .bind(until)
        .fetch_optional(&self.pool)
        .await?;
        Ok(match row {
            Some(r) => Heartbeat::Held { cancel_requested: r.try_get::<i64, _>("cancel_requested")? != 0 },
            None => Heartbeat::Lost,
        })
    }

    async fn set_progress(&self, id: &str, worker: &str, p: &Progress) -> Result<(), StoreError> {
        let r = sqlx::query(
            "UPDATE jobs SET progress = $3 WHERE id = $1 AND lease_owner = $2 AND state = 'running'",
        )
        .bind(id)
        .bind(worker)
        .bind(to_json(p))
        .execute(&self.pool)
        .await?;
        if r.rows_affected() == 1 {
            self.notify_change(id).await?;
        }
        Ok(())
    }

    async fn finish(&self, id: &str, worker: &str, how: &Finish, now: i64) -> Result<bool, StoreError> {
        let (state, summary, error, not_before) = match how {
            Finish::Succeeded(s) => ("succeeded", Some(to_json(s)), None, None),
            Finish::Failed(f) => ("failed", None, Some(to_json(f)), None),
            Finish::Cancelled => ("cancelled", None, None, None),
            Finish::Retry { failure, not_before_ms } => {
                ("queued", None, Some(to_json(failure)), Some(*not_before_ms))
            }
        };
        let finished = if not_before.is_some() { None } else { Some(now) };
        let progress = if state == "succeeded" {
            Some(to_json(&Progress { stage: "done".into(), level: 0, cycle: 0, fraction: 1.0 }))
        } else {
            None
        };
        let r = sqlx::query(
            "UPDATE jobs SET state = $3, summary = COALESCE($4, summary), error = $5, \
             not_before = COALESCE($6, not_before), finished_at = $7, lease_owner = NULL, lease_until = NULL, \
             progress = COALESCE($8, progress) WHERE id = $1 AND lease_owner = $2 AND state = 'running'",
        )
        .bind(id)
        .bind(worker)
        .bind(state)
        .bind(summary)
        .bind(error)
        .bind(not_before)
        .bind(finished)
        .bind(progress)
        .execute(&self.pool)
        .await?;
        if r.rows_affected() == 1 {
            self.notify_change(id).await?;
        }
        Ok(r.rows_affected() == 1)
    }

    async fn blob_references(&self) -> Result<BlobReferences, StoreError> {
        let mut refs = BlobReferences::default();
        for r in sqlx::query("SELECT blob_key FROM volumes").fetch_all(&self.pool).await? {
            refs.volume_keys.insert(r.try_get("blob_key")?);
        }
        for r in sqlx::query("SELECT tenant, info, stored_bytes FROM atlases").fetch_all(&self.pool).await? {
            refs.atlas_prefixes.insert(atlas_from_row(&r)?.prefix());
        }
        for r in sqlx::query("SELECT id, state, attempts FROM jobs").fetch_all(&self.pool).await? {
            let id: String = r.try_get("id")?;
            let state: String = r.try_get("state")?;
            let state = JobState::parse(&state)
                .ok_or_else(|| StoreError::Corrupt(format!("job {id}"), "state".into()))?;
            refs.jobs.insert(id, (state, r.try_get::<i64, _>("attempts")?.max(0) as u64));
        }
        Ok(refs)
    }

    async fn job_counts(&self) -> Result<Vec<(JobState, u64)>, StoreError> {
        let rows =
            sqlx::query("SELECT state, COUNT(*) AS n FROM jobs GROUP BY state").fetch_all(&self.pool).await?;
        let mut out: Vec<(JobState, u64)> = JobState::ALL.iter().map(|&s| (s, 0)).collect();
        for r in rows {
            let s: String = r.try_get("state")?;
            if let (Some(k), Ok(n)) = (JobState::parse(&s), r.try_get::<i64, _>("n")) {
                if let Some(e) = out.iter_mut().find(|(st, _)| *st == k) {
                    e.1 = n as u64;
                }
            }
        }
        Ok(out)
    }

    async fn queued_by_priority(&self) -> Result<Vec<(Priority, u64)>, StoreError> {
        let rows =
            sqlx::query("SELECT priority, COUNT(*) AS n FROM jobs WHERE state = 'queued' GROUP BY priority")
                .fetch_all(&self.pool)
                .await?;
        let mut out = vec![(Priority::Interactive, 0), (Priority::Batch, 0)];
        for r in rows {
            let p = Priority::from_rank(r.try_get("priority")?);
            let n = r.try_get::<i64, _>("n")?.max(0) as u64;
            if let Some(e) = out.iter_mut().find(|(q, _)| *q == p) {
                e.1 += n;
            }
        }
        Ok(out)
    }

    async fn release(&self, id: &str, worker: &str, now: i64) -> Result<Option<JobState>, StoreError> {
        let row = sqlx::query(
            "UPDATE jobs SET state = CASE WHEN cancel_requested = 1 THEN 'cancelled' ELSE 'queued' END, \
             finished_at = CASE WHEN cancel_requested = 1 THEN $4 ELSE finished_at END, \
             lease_owner = NULL, lease_until = NULL, \
             attempts = CASE WHEN attempts > 0 THEN attempts - 1 ELSE 0 END, progress = $3 \
             WHERE id = $1 AND lease_owner = $2 AND state = 'running' RETURNING state",
        )
        .bind(id)
        .bind(worker)
        .bind(to_json(&Progress { stage: "queued".into(), ..Progress::default() }))
        .bind(now)
        .fetch_optional(&self.pool)
        .await?;
        let Some(row) = row else { return Ok(None) };
        let state: String = row.try_get("state")?;
        let state = JobState::parse(&state).ok_or_else(|| StoreError::Corrupt(format!("job {id}"), state))?;
        if self.postgres {
            self.notify_jobs().await?;
            self.notify_change(id).await?;
        }
        Ok(Some(state))
    }

    async fn insert_batch(
        &self,
        batch: &BatchRecord,
        jobs: &[JobRecord],
        limits: QueueLimits,
    ) -> Result<BatchInserted, StoreError> {
        if let Some(existing) = self.batch_by_key(batch).await? {
            return Ok(BatchInserted::Existing(existing));
        }
        let mut tx = self.pool.begin().await?;
        self.lock_queue(&mut tx).await?;
        // Under the lock: a request with the same key that got here first has committed.
        if let Some(existing) = self.batch_by_key(batch).await? {
            tx.rollback().await?;
            return Ok(BatchInserted::Existing(existing));
        }
        let n = jobs.len() as u64;
        let (total, mine) = Self::queued_counts(&mut tx, &batch.tenant).await?;
        if mine.saturating_add(n) > limits.max_queued_per_tenant {
            tx.rollback().await?;
            return Ok(BatchInserted::TenantQuota);
        }
        if total.saturating_add(n) > limits.max_queued {
            tx.rollback().await?;
            return Ok(BatchInserted::QueueFull);
        }
        let inserted = sqlx::query(
            "INSERT INTO batches (id, tenant, spec, items, idempotency_key, request_hash, created_at) \
             VALUES ($1, $2, $3, $4, $5, $6, $7)",
        )
        .bind(&batch.id)
        .bind(&batch.tenant)
        .bind(to_json(&batch.spec))
        .bind(clamp_i64(batch.items))
        .bind(&batch.idempotency_key)
        .bind(&batch.request_hash)
        .bind(batch.created_ms)
        .execute(&mut *tx)
        .await;
        match inserted {
            Ok(_) => {}
            // SQLite: two requests with one key at once, the other one committed first.
            Err(sqlx::Error::Database(e)) if e.is_unique_violation() => {
                drop(tx);
                return match self.batch_by_key(batch).await? {
                    Some(existing) => Ok(BatchInserted::Existing(existing)),
                    None => Err(StoreError::Corrupt(format!("batch {}", batch.id), "duplicate id".into())),
                };
            }
            Err(e) => return Err(e.into()),
        }
        for job in jobs {
            // Checked above for all of them under the same lock.
            if !Self::insert_job_row(&mut tx, job, QueueLimits::UNBOUNDED).await? {
                return Err(StoreError::Corrupt(format!("job {}", job.id), "not inserted".into()));
            }
        }
        if self.postgres {
            sqlx::query(NOTIFY).bind(wakeup::JOBS_CHANNEL).bind("").execute(&mut *tx).await?;
        }
        tx.commit().await?;
        Ok(BatchInserted::Created)
    }

    async fn batch(&self, tenant: &str, id: &str) -> Result<Option<BatchRecord>, StoreError> {
        let q = format!("SELECT {BATCH_COLUMNS} FROM batches WHERE id = $1 AND tenant = $2");
        let row =
            sqlx::query(sqlx::AssertSqlSafe(q)).bind(id).bind(tenant).fetch_optional(&self.pool).await?;
        row.as_ref().map(Self::batch_from_row).transpose()
    }

    async fn batches(
        &self,
        tenant: &str,
        after: Option<&str>,
        limit: u32,
    ) -> Result<Vec<BatchRecord>, StoreError> {
        let (c_ms, c_id) = match after.and_then(|c| c.split_once(':')) {
            Some((ms, id)) => (ms.parse::<i64>().unwrap_or(i64::MAX), id.to_string()),
            None => (i64::MAX, String::new()),
        };
        let q = format!(
            "SELECT {BATCH_COLUMNS} FROM batches WHERE tenant = $1 \
             AND (created_at < $2 OR (created_at = $2 AND id < $3) OR $3 = '') \
             ORDER BY created_at DESC, id DESC LIMIT $4"
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(tenant)
            .bind(c_ms)
            .bind(c_id)
            .bind(limit as i64)
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(Self::batch_from_row).collect()
    }

    async fn batch_jobs(&self, batch_id: &str) -> Result<Vec<JobRecord>, StoreError> {
        let q = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE batch_id = $1 ORDER BY batch_item");
        let rows = sqlx::query(sqlx::AssertSqlSafe(q)).bind(batch_id).fetch_all(&self.pool).await?;
        rows.iter().map(Self::job_from_row).collect()
    }

    async fn batch_counts(&self, batch_id: &str) -> Result<Vec<(JobState, u64)>, StoreError> {
        let rows = sqlx::query("SELECT state, COUNT(*) AS n FROM jobs WHERE batch_id = $1 GROUP BY state")
            .bind(batch_id)
            .fetch_all(&self.pool)
            .await?;
        let mut out: Vec<(JobState, u64)> = JobState::ALL.iter().map(|&s| (s, 0)).collect();
        for r in rows {
            let s: String = r.try_get("state")?;
            let k = JobState::parse(&s).ok_or_else(|| StoreError::Corrupt(format!("batch {batch_id}"), s))?;
            if let Some(e) = out.iter_mut().find(|(st, _)| *st == k) {
                e.1 = r.try_get::<i64, _>("n")?.max(0) as u64;
            }
        }
        Ok(out)
    }

    async fn end_expired(&self, now: i64) -> Result<Vec<String>, StoreError> {
        let cancelled = sqlx::query(
            "UPDATE jobs SET state = 'cancelled', finished_at = $1, lease_owner = NULL \
             WHERE state = 'running' AND lease_until < $1 AND cancel_requested = 1 RETURNING id",
        )
        .bind(now)
        .fetch_all(&self.pool)
        .await?;
        let abandoned = JobFailureCode::LeaseExpired
            .failure("the worker running this job stopped answering and no attempts are left");
        let failed = sqlx::query(
            "UPDATE jobs SET state = 'failed', finished_at = $1, lease_owner = NULL, error = $2 \
             WHERE state = 'running' AND lease_until < $1 AND attempts >= max_attempts RETURNING id",
        )
        .bind(now)
        .bind(to_json(&abandoned))
        .fetch_all(&self.pool)
        .await?;
        let ids: Vec<String> =
            cancelled.iter().chain(&failed).map(|r| r.try_get("id")).collect::<Result<_, _>>()?;
        for id in &ids {
            self.notify_change(id).await?;
        }
        Ok(ids)
    }

    async fn unmarked_ended_batches(&self) -> Result<Vec<(String, String)>, StoreError> {
        let rows = sqlx::query(
            "SELECT b.tenant AS tenant, b.id AS id FROM batches b WHERE b.callback_sent = 0 AND NOT EXISTS \
             (SELECT 1 FROM jobs j WHERE j.batch_id = b.id AND j.state IN ('queued', 'running'))",
        )
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(|r| Ok((r.try_get("tenant")?, r.try_get("id")?))).collect()
    }

    async fn mark_batch_ended(&self, batch_id: &str) -> Result<bool, StoreError> {
        let r = sqlx::query(
            "UPDATE batches SET callback_sent = 1 WHERE id = $1 AND callback_sent = 0 AND NOT EXISTS \
             (SELECT 1 FROM jobs WHERE batch_id = $1 AND state IN ('queued', 'running'))",
        )
        .bind(batch_id)
        .execute(&self.pool)
        .await?;
        Ok(r.rows_affected() == 1)
    }

    async fn record_instance(
        &self,
        i: &InstanceArrival,
        now_ms: i64,
    ) -> Result<InstanceRecorded, StoreError> {
        series::record_instance(&self.pool, i, now_ms).await
    }

    async fn claim_quiet_series(
        &self,
        node: &str,
        quiet_before_ms: i64,
        stale_before_ms: i64,
        now_ms: i64,
    ) -> Result<Vec<SeriesRecord>, StoreError> {
        series::claim_quiet_series(&self.pool, node, quiet_before_ms, stale_before_ms, now_ms).await
    }

    async fn end_series(&self, id: &str, end: &SeriesEnd, now_ms: i64) -> Result<(), StoreError> {
        series::end_series(&self.pool, id, end, now_ms).await
    }

    async fn series(&self, tenant: &str, id: &str) -> Result<Option<SeriesRecord>, StoreError> {
        series::series(&self.pool, tenant, id).await
    }

    async fn list_series(&self, tenant: &str, limit: u32) -> Result<Vec<SeriesRecord>, StoreError> {
        series::list_series(&self.pool, tenant, limit).await
    }

    async fn expired_series(&self, node: &str, before_ms: i64) -> Result<Vec<Vec<SeriesRecord>>, StoreError> {
        series::expired_series(&self.pool, node, before_ms).await
    }

    async fn forget_series(&self, tenant: &str, series_instance_uid: &str) -> Result<(), StoreError> {
        series::forget_series(&self.pool, tenant, series_instance_uid).await
    }

    async fn queue_exports(
        &self,
        job_id: &str,
        tenant: &str,
        peers: &[String],
        now_ms: i64,
    ) -> Result<(), StoreError> {
        series::queue_exports(&self.pool, job_id, tenant, peers, now_ms).await
    }

    async fn claim_due_exports(
        &self,
        now_ms: i64,
        stale_before_ms: i64,
    ) -> Result<Vec<ExportRecord>, StoreError> {
        series::claim_due_exports(&self.pool, now_ms, stale_before_ms).await
    }

    async fn end_export(&self, id: &str, end: &ExportEnd, now_ms: i64) -> Result<(), StoreError> {
        series::end_export(&self.pool, id, end, now_ms).await
    }

    async fn job_exports(&self, job_id: &str) -> Result<Vec<ExportRecord>, StoreError> {
        series::job_exports(&self.pool, job_id).await
    }

    async fn next_export_due(&self) -> Result<Option<i64>, StoreError> {
        series::next_export_due(&self.pool).await
    }
}

impl SqlRepo {
    /// Begin a quota-checked insert. On PostgreSQL it holds the stored-bytes lock (as for the queue
    /// bound: one lock, so two uploads cannot both see room for one more); SQLite serialises writes.
    async fn begin_quota_insert(&self) -> Result<sqlx::Transaction<'static, sqlx::Any>, StoreError> {
        let mut tx = self.pool.begin().await?;
        if self.postgres {
            sqlx::query("SELECT 1 AS locked FROM (SELECT pg_advisory_xact_lock($1)) AS l")
                .bind(STORED_BYTES_LOCK_KEY)
                .execute(&mut *tx)
                .await?;
        }
        Ok(tx)
    }

    /// Commit a quota-checked insert that wrote `inserted` rows, or roll it back and say how much the
    /// tenant stores.
    async fn end_quota_insert(
        &self,
        mut tx: sqlx::Transaction<'static, sqlx::Any>,
        tenant: &str,
        inserted: u64,
    ) -> Result<Stored, StoreError> {
        if inserted == 1 {
            tx.commit().await?;
            return Ok(Stored::Recorded);
        }
        let q = format!("SELECT {STORED_BY_TENANT} AS n");
        let row = sqlx::query(sqlx::AssertSqlSafe(q)).bind(tenant).fetch_one(&mut *tx).await?;
        let used = row.try_get::<i64, _>("n")?.max(0) as u64;
        tx.rollback().await?;
        Ok(Stored::OverQuota { used })
    }

    /// The tenant's batch with `batch`'s idempotency key (none without a key).
    async fn batch_by_key(&self, batch: &BatchRecord) -> Result<Option<BatchRecord>, StoreError> {
        let Some(key) = &batch.idempotency_key else { return Ok(None) };
        let q = format!("SELECT {BATCH_COLUMNS} FROM batches WHERE tenant = $1 AND idempotency_key = $2");
        let row = sqlx::query(sqlx::AssertSqlSafe(q))
            .bind(&batch.tenant)
            .bind(key)
            .fetch_optional(&self.pool)
            .await?;
        row.as_ref().map(Self::batch_from_row).transpose()
    }

    async fn job_by_key(&self, tenant: &str, key: &str) -> Result<Option<JobRecord>, StoreError> {
        let q = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE tenant = $1 AND idempotency_key = $2");
        let row =
            sqlx::query(sqlx::AssertSqlSafe(q)).bind(tenant).bind(key).fetch_optional(&self.pool).await?;
        row.as_ref().map(Self::job_from_row).transpose()
    }
}

fn atlas_from_row(r: &AnyRow) -> Result<AtlasRecord, StoreError> {
    Ok(AtlasRecord {
        tenant: r.try_get("tenant")?,
        info: serde_json::from_str(&r.try_get::<String, _>("info")?)
            .map_err(|e| StoreError::Corrupt("atlas".into(), e.to_string()))?,
        stored_bytes: r.try_get::<i64, _>("stored_bytes")?.max(0) as u64,
    })
}
