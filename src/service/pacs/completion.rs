//! Series completion: a series revision is closed `series_quiet_seconds` after its last new
//! instance (the end of an association is not the end of a series), made into a volume by the
//! same series assembly as an upload, and routed: the first `[[dicom.routes]]` rule that matches
//! queues a job. Series whose last revision closed `series_retention_hours` ago are forgotten (their
//! spool folder, and their volumes that no job used).
//!
//! Runs in every `serve` process, on the series its own spool holds (the store's `node`), so a
//! restart picks up where the last process stopped: an open revision is closed once quiet, a
//! revision left `closing` by a process that died is claimed again after [`STALE_CLAIM_MS`].

use std::time::Duration;

use sha2::{Digest, Sha256};
use tokio::sync::watch;

use super::config::CompiledRoute;
use crate::service::auth::Tenant;
use crate::service::error::{ApiError, ApiResult};
use crate::service::ingest;
use crate::service::routes::job_request::{
    estimate, find_atlas, find_subject, resolve_params, IdempotencyKey, NewJob, NotBefore,
};
use crate::service::routes::jobs::queue;
use crate::service::routes::volumes::{blocking, store_volume};
use crate::service::store::{
    now_ms, JobRecord, JobSource, JobSpec, Lineage, Priority, SeriesEnd, SeriesRecord, SeriesState,
    VolumeInfo,
};
use crate::service::upload::{ScratchDir, Spooled};
use crate::service::AppState;

/// How often quiet series are looked for.
pub const POLL: Duration = Duration::from_millis(500);
/// A claim older than this (ms) is taken again: the process making the volume died.
pub const STALE_CLAIM_MS: i64 = 10 * 60 * 1000;
/// How often expired series are looked for.
pub const EXPIRY_EVERY: Duration = Duration::from_secs(60);

/// Close, route and expire series until `stop` turns true.
pub fn spawn(state: AppState, mut stop: watch::Receiver<bool>) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut last_expiry = std::time::Instant::now() - EXPIRY_EVERY;
        loop {
            if let Err(e) = close_quiet(&state).await {
                tracing::warn!(error = %e, "closing quiet series failed");
            }
            if last_expiry.elapsed() >= EXPIRY_EVERY {
                last_expiry = std::time::Instant::now();
                if let Err(e) = expire(&state).await {
                    tracing::warn!(error = %e, "expiring received series failed");
                }
            }
            tokio::select! {
                _ = tokio::time::sleep(POLL) => {}
                _ = stop.wait_for(|s| *s) => return,
            }
        }
    })
}

/// Close every quiet revision of this node now; what each became.
pub async fn close_quiet(state: &AppState) -> ApiResult<Vec<(SeriesRecord, SeriesEnd)>> {
    let intake = &state.intake;
    let now = now_ms();
    let quiet_ms = i64::try_from(intake.config.series_quiet_seconds.saturating_mul(1000)).unwrap_or(i64::MAX);
    let claimed =
        state.repo.claim_quiet_series(&intake.node, now - quiet_ms, now - STALE_CLAIM_MS, now).await?;
    let mut out = Vec::with_capacity(claimed.len());
    for s in claimed {
        let end = close(state, &s).await;
        state.repo.end_series(&s.id, &end, now_ms()).await?;
        tracing::info!(
            series = %s.id, revision = s.revision, instances = s.instances, state = end.state.as_str(),
            volume = end.volume_id.as_deref().unwrap_or(""), job = end.job_id.as_deref().unwrap_or(""),
            route = end.route.as_deref().unwrap_or(""), "received series closed"
        );
        out.push((s, end));
    }
    Ok(out)
}

async fn close(state: &AppState, s: &SeriesRecord) -> SeriesEnd {
    let failed = |e: ApiError| SeriesEnd {
        state: SeriesState::Failed,
        volume_id: None,
        job_id: None,
        route: None,
        error: Some(e.to_string()),
    };
    let volume = match make_volume(state, s).await {
        Ok(v) => v,
        Err(e) => return failed(e),
    };
    let mut end = SeriesEnd {
        state: SeriesState::Closed,
        volume_id: Some(volume.id.clone()),
        job_id: None,
        route: None,
        error: None,
    };
    if let Some(route) = state.intake.routes.iter().find(|r| r.matches(&s.arrival)) {
        end.route = Some(route.rule.name.clone());
        match route_job(state, s, &volume, route).await {
            Ok(job) => end.job_id = Some(job.id),
            Err(e) => end.error = Some(format!("route '{}' queued no job: {e}", route.rule.name)),
        }
    }
    end
}

/// The revision's instances (every instance received for its series) as one stored volume.
async fn make_volume(state: &AppState, s: &SeriesRecord) -> ApiResult<VolumeInfo> {
    let dir = state
        .intake
        .spool
        .series_dir(&s.tenant, &s.series_instance_uid)
        .map_err(|e| ApiError::Internal(e.to_string()))?;
    let scratch = ScratchDir::new(&state.blobs.scratch())?;
    let (limits, budget, out) = (state.limits(), state.ingest_budget.clone(), scratch.0.clone());
    let digest_dir = dir.clone();
    let (mut items, upload) = blocking(move || {
        let items = ingest::dicom(&dir, &out, &limits, &budget)?;
        Ok((items, series_digest(&digest_dir)?))
    })
    .await?;
    if items.len() != 1 {
        return Err(ApiError::InvalidDicom(format!("the series made {} volumes, not one", items.len())));
    }
    let item = items.remove(0);
    store_volume(state, &Tenant(s.tenant.clone()), item, &upload).await
}

/// One digest for a series folder: SHA-256 of its files' digests in name order, and their bytes.
pub(crate) fn series_digest(dir: &std::path::Path) -> ApiResult<Spooled> {
    let mut names: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| ApiError::Internal(e.to_string()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    names.sort();
    let mut outer = Sha256::new();
    let mut bytes = 0u64;
    for f in &names {
        let (digest, n) = super::spool::sha256_file(f).map_err(|e| ApiError::Internal(e.to_string()))?;
        outer.update(digest.as_bytes());
        bytes += n;
    }
    Ok(Spooled { path: dir.to_path_buf(), bytes, sha256: crate::service::auth::hex(&outer.finalize()) })
}

/// Queue the job of `route` for a series' volume (once per revision: its idempotency key is the
/// revision's id).
async fn route_job(
    state: &AppState,
    s: &SeriesRecord,
    volume: &VolumeInfo,
    route: &CompiledRoute,
) -> ApiResult<JobRecord> {
    let rule = &route.rule;
    let atlas = find_atlas(state, &s.tenant, &rule.atlas_id).await?;
    let subject = find_subject(state, &s.tenant, &volume.id, None).await?;
    let (preset, params) = resolve_params(&atlas, rule.preset, None)?;
    let estimate = estimate(state, &params, &subject, &atlas)?;
    let mut spec = JobSpec::new(&rule.atlas_id, &volume.id, preset, params);
    spec.source = Some(JobSource {
        via: s.arrival.via,
        calling_ae: s.arrival.calling_ae.clone(),
        study_instance_uid: s.arrival.study_instance_uid.clone(),
        series_instance_uid: s.series_instance_uid.clone(),
        series_id: s.id.clone(),
        route: rule.name.clone(),
    });
    spec.send_results_to = rule.send_results_to.clone();
    let request_hash = crate::service::auth::hex(&Sha256::digest(s.id.as_bytes()));
    let new = NewJob {
        tenant: s.tenant.clone(),
        priority: rule.priority.unwrap_or(Priority::Batch),
        estimate,
        idempotency_key: Some(IdempotencyKey::internal(&s.id)),
        request_hash: request_hash.clone(),
        not_before: NotBefore::default(),
        lineage: Lineage::default(),
    };
    queue(state, new.record(spec, state.config.max_attempts), Some(&request_hash)).await
}

/// Forget the series of this node whose last revision closed `series_retention_hours` ago: the
/// volumes no job used, the spool folder, the rows.
pub async fn expire(state: &AppState) -> ApiResult<u64> {
    let intake = &state.intake;
    let keep_ms =
        i64::try_from(intake.config.series_retention_hours.saturating_mul(3_600_000)).unwrap_or(i64::MAX);
    let expired = state.repo.expired_series(&intake.node, now_ms().saturating_sub(keep_ms)).await?;
    let mut n = 0;
    for revisions in expired {
        let Some(first) = revisions.first() else { continue };
        let (tenant, uid) = (first.tenant.clone(), first.series_instance_uid.clone());
        for r in &revisions {
            if let (Some(v), None) = (&r.volume_id, &r.job_id) {
                if !state.repo.volume_in_use(v).await? {
                    state.repo.delete_volume(&tenant, v).await?;
                    state.blobs.delete_prefix(&format!("volumes/{v}")).await?;
                }
            }
        }
        intake.spool.remove_series(&tenant, &uid).map_err(|e| ApiError::Internal(e.to_string()))?;
        state.repo.forget_series(&tenant, &uid).await?;
        n += 1;
    }
    Ok(n)
}
