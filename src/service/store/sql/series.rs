//! The DICOM intake's statements ([`Repo`]'s series methods): one set for SQLite and PostgreSQL.

use sqlx::any::AnyRow;
use sqlx::{AnyPool, Row};

use super::super::*;

const SERIES_COLUMNS: &str = "id, tenant, series_instance_uid, revision, state, node, arrival, instances, \
    opened_at, last_instance_at, closed_at, volume_id, job_id, route, error";

/// Record the instance; its file is already in place (see [`Repo::record_instance`]).
pub(super) async fn record_instance(
    pool: &AnyPool,
    i: &InstanceArrival,
    now_ms: i64,
) -> Result<InstanceRecorded, StoreError> {
    let arrival = serde_json::to_string(&i.arrival)
        .map_err(|e| StoreError::Corrupt(format!("series {}", i.series_instance_uid), e.to_string()))?;
    // Written first (the instance row), so that SQLite takes its write lock before any read.
    let mut tx = pool.begin().await?;
    let changed = sqlx::query(
        "INSERT INTO dicom_instances (tenant, series_instance_uid, sop_instance_uid, sha256, bytes, received_at) \
         VALUES ($1, $2, $3, $4, $5, $6) \
         ON CONFLICT (tenant, series_instance_uid, sop_instance_uid) DO UPDATE \
         SET sha256 = excluded.sha256, bytes = excluded.bytes, received_at = excluded.received_at \
         WHERE dicom_instances.sha256 <> excluded.sha256",
    )
    .bind(&i.tenant)
    .bind(&i.series_instance_uid)
    .bind(&i.sop_instance_uid)
    .bind(&i.sha256)
    .bind(i64::try_from(i.bytes).unwrap_or(i64::MAX))
    .bind(now_ms)
    .execute(&mut *tx)
    .await?
    .rows_affected();
    if changed == 0 {
        tx.commit().await?;
        return Ok(InstanceRecorded::Duplicate);
    }
    // The open revision: opened here when there is none (the partial unique index keeps it one).
    // A revision claimed between the two statements (PostgreSQL) leaves none open: open the next.
    for _ in 0..3 {
        let id = format!("ser_{}", uuid::Uuid::new_v4().simple());
        sqlx::query(
            "INSERT INTO dicom_series (id, tenant, series_instance_uid, revision, state, node, arrival, \
             instances, opened_at, last_instance_at) \
             SELECT $1, $2, $3, COALESCE(MAX(revision), 0) + 1, 'open', $4, $5, 0, $6, $6 \
             FROM dicom_series WHERE tenant = $2 AND series_instance_uid = $3 \
             ON CONFLICT DO NOTHING",
        )
        .bind(&id)
        .bind(&i.tenant)
        .bind(&i.series_instance_uid)
        .bind(&i.node)
        .bind(&arrival)
        .bind(now_ms)
        .execute(&mut *tx)
        .await?;
        let row = sqlx::query(
            "UPDATE dicom_series SET instances = instances + 1, last_instance_at = $3 \
             WHERE tenant = $1 AND series_instance_uid = $2 AND state = 'open' RETURNING id",
        )
        .bind(&i.tenant)
        .bind(&i.series_instance_uid)
        .bind(now_ms)
        .fetch_optional(&mut *tx)
        .await?;
        if let Some(row) = row {
            let series_id: String = row.try_get("id")?;
            tx.commit().await?;
            return Ok(InstanceRecorded::Stored { series_id });
        }
    }
    Err(StoreError::Corrupt(
        format!("series {}", i.series_instance_uid),
        "no open revision after three attempts".into(),
    ))
}

pub(super) async fn claim_quiet_series(
    pool: &AnyPool,
    node: &str,
    quiet_before_ms: i64,
    stale_before_ms: i64,
    now_ms: i64,
) -> Result<Vec<SeriesRecord>, StoreError> {
    let q = format!(
        "UPDATE dicom_series SET state = 'closing', claimed_at = $4 WHERE node = $1 AND \
         ((state = 'open' AND last_instance_at < $2) OR (state = 'closing' AND claimed_at < $3)) \
         RETURNING {SERIES_COLUMNS}"
    );
    let rows = sqlx::query(sqlx::AssertSqlSafe(q))
        .bind(node)
        .bind(quiet_before_ms)
        .bind(stale_before_ms)
        .bind(now_ms)
        .fetch_all(pool)
        .await?;
    rows.iter().map(series_from_row).collect()
}

pub(super) async fn end_series(
    pool: &AnyPool,
    id: &str,
    end: &SeriesEnd,
    now_ms: i64,
) -> Result<(), StoreError> {
    sqlx::query(
        "UPDATE dicom_series SET state = $2, closed_at = $3, volume_id = $4, job_id = $5, route = $6, error = $7 \
         WHERE id = $1 AND state = 'closing'",
    )
    .bind(id)
    .bind(end.state.as_str())
    .bind(now_ms)
    .bind(&end.volume_id)
    .bind(&end.job_id)
    .bind(&end.route)
    .bind(&end.error)
    .execute(pool)
    .await?;
    Ok(())
}

pub(super) async fn series(
    pool: &AnyPool,
    tenant: &str,
    id: &str,
) -> Result<Option<SeriesRecord>, StoreError> {
    let q = format!("SELECT {SERIES_COLUMNS} FROM dicom_series WHERE id = $1 AND tenant = $2");
    let row = sqlx::query(sqlx::AssertSqlSafe(q)).bind(id).bind(tenant).fetch_optional(pool).await?;
    row.as_ref().map(series_from_row).transpose()
}

pub(super) async fn list_series(
    pool: &AnyPool,
    tenant: &str,
    limit: u32,
) -> Result<Vec<SeriesRecord>, StoreError> {
    let q = format!(
        "SELECT {SERIES_COLUMNS} FROM dicom_series WHERE tenant = $1 ORDER BY opened_at DESC, id DESC LIMIT $2"
    );
    let rows =
        sqlx::query(sqlx::AssertSqlSafe(q)).bind(tenant).bind(i64::from(limit)).fetch_all(pool).await?;
    rows.iter().map(series_from_row).collect()
}

pub(super) async fn expired_series(
    pool: &AnyPool,
    node: &str,
    before_ms: i64,
) -> Result<Vec<Vec<SeriesRecord>>, StoreError> {
    let q = format!(
        "SELECT {SERIES_COLUMNS} FROM dicom_series s WHERE s.node = $1 AND NOT EXISTS \
         (SELECT 1 FROM dicom_series o WHERE o.tenant = s.tenant AND o.series_instance_uid = s.series_instance_uid \
          AND (o.state IN ('open', 'closing') OR o.closed_at IS NULL OR o.closed_at >= $2)) \
         ORDER BY s.tenant, s.series_instance_uid, s.revision"
    );
    let rows = sqlx::query(sqlx::AssertSqlSafe(q)).bind(node).bind(before_ms).fetch_all(pool).await?;
    let mut out: Vec<Vec<SeriesRecord>> = Vec::new();
    for r in &rows {
        let s = series_from_row(r)?;
        match out.last_mut() {
            Some(last)
                if last[0].tenant == s.tenant && last[0].series_instance_uid == s.series_instance_uid =>
            {
                last.push(s)
            }
            _ => out.push(vec![s]),
        }
    }
    Ok(out)
}

pub(super) async fn forget_series(pool: &AnyPool, tenant: &str, series_uid: &str) -> Result<(), StoreError> {
    let mut tx = pool.begin().await?;
    for q in [
        "DELETE FROM dicom_instances WHERE tenant = $1 AND series_instance_uid = $2",
        "DELETE FROM dicom_series WHERE tenant = $1 AND series_instance_uid = $2",
    ] {
        sqlx::query(q).bind(tenant).bind(series_uid).execute(&mut *tx).await?;
    }
    tx.commit().await?;
    Ok(())
}

fn series_from_row(r: &AnyRow) -> Result<SeriesRecord, StoreError> {
    let id: String = r.try_get("id")?;
    let corrupt = |what: String| StoreError::Corrupt(format!("series {id}"), what);
    let state: String = r.try_get("state")?;
    Ok(SeriesRecord {
        tenant: r.try_get("tenant")?,
        series_instance_uid: r.try_get("series_instance_uid")?,
        revision: r.try_get::<i64, _>("revision")?.max(0) as u64,
        state: SeriesState::parse(&state).ok_or_else(|| corrupt(format!("state '{state}'")))?,
        node: r.try_get("node")?,
        arrival: serde_json::from_str(&r.try_get::<String, _>("arrival")?)
            .map_err(|e| corrupt(e.to_string()))?,
        instances: r.try_get::<i64, _>("instances")?.max(0) as u64,
        opened_ms: r.try_get("opened_at")?,
        last_instance_ms: r.try_get("last_instance_at")?,
        closed_ms: r.try_get("closed_at")?,
        volume_id: r.try_get("volume_id")?,
        job_id: r.try_get("job_id")?,
        route: r.try_get("route")?,
        error: r.try_get("error")?,
        id,
    })
}

const EXPORT_COLUMNS: &str = "id, job_id, tenant, peer, state, attempts, next_at, sent_at, instances, error";

pub(super) async fn queue_exports(
    pool: &AnyPool,
    job_id: &str,
    tenant: &str,
    peers: &[String],
    now_ms: i64,
) -> Result<(), StoreError> {
    let mut tx = pool.begin().await?;
    for peer in peers {
        sqlx::query(
            "INSERT INTO dicom_exports (id, job_id, tenant, peer, state, attempts, next_at, instances, created_at) \
             VALUES ($1, $2, $3, $4, 'pending', 0, $5, 0, $5) ON CONFLICT DO NOTHING",
        )
        .bind(format!("exp_{}", uuid::Uuid::new_v4().simple()))
        .bind(job_id)
        .bind(tenant)
        .bind(peer)
        .bind(now_ms)
        .execute(&mut *tx)
        .await?;
    }
    tx.commit().await?;
    Ok(())
}

pub(super) async fn claim_due_exports(
    pool: &AnyPool,
    now_ms: i64,
    stale_before_ms: i64,
) -> Result<Vec<ExportRecord>, StoreError> {
    let q = format!(
        "UPDATE dicom_exports SET state = 'sending', claimed_at = $1, attempts = attempts + 1 WHERE \
         (state = 'pending' AND next_at <= $1) OR (state = 'sending' AND claimed_at < $2) RETURNING {EXPORT_COLUMNS}"
    );
    let rows = sqlx::query(sqlx::AssertSqlSafe(q)).bind(now_ms).bind(stale_before_ms).fetch_all(pool).await?;
    rows.iter().map(export_from_row).collect()
}

pub(super) async fn end_export(
    pool: &AnyPool,
    id: &str,
    end: &ExportEnd,
    now_ms: i64,
) -> Result<(), StoreError> {
    let q = match end {
        ExportEnd::Sent(n) => sqlx::query(
            "UPDATE dicom_exports SET state = 'sent', sent_at = $2, instances = $3, error = NULL WHERE id = $1",
        )
        .bind(id)
        .bind(now_ms)
        .bind(i64::try_from(*n).unwrap_or(i64::MAX)),
        ExportEnd::Retry { next_ms, error } => {
            sqlx::query("UPDATE dicom_exports SET state = 'pending', next_at = $2, error = $3 WHERE id = $1")
                .bind(id)
                .bind(*next_ms)
                .bind(error.clone())
        }
    };
    q.execute(pool).await?;
    Ok(())
}

pub(super) async fn job_exports(pool: &AnyPool, job_id: &str) -> Result<Vec<ExportRecord>, StoreError> {
    let q = format!("SELECT {EXPORT_COLUMNS} FROM dicom_exports WHERE job_id = $1 ORDER BY peer");
    let rows = sqlx::query(sqlx::AssertSqlSafe(q)).bind(job_id).fetch_all(pool).await?;
    rows.iter().map(export_from_row).collect()
}

pub(super) async fn next_export_due(pool: &AnyPool) -> Result<Option<i64>, StoreError> {
    let row = sqlx::query("SELECT MIN(next_at) AS due FROM dicom_exports WHERE state = 'pending'")
        .fetch_one(pool)
        .await?;
    Ok(row.try_get::<Option<i64>, _>("due")?)
}

fn export_from_row(r: &AnyRow) -> Result<ExportRecord, StoreError> {
    let id: String = r.try_get("id")?;
    let state: String = r.try_get("state")?;
    Ok(ExportRecord {
        job_id: r.try_get("job_id")?,
        tenant: r.try_get("tenant")?,
        peer: r.try_get("peer")?,
        state: ExportState::parse(&state)
            .ok_or_else(|| StoreError::Corrupt(format!("export {id}"), format!("state '{state}'")))?,
        attempts: r.try_get::<i64, _>("attempts")?.max(0) as u64,
        next_ms: r.try_get("next_at")?,
        sent_ms: r.try_get("sent_at")?,
        instances: r.try_get::<i64, _>("instances")?.max(0) as u64,
        error: r.try_get("error")?,
        id,
    })
}
