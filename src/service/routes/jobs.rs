//! `/v1/jobs`: create (202, durable before the answer), list, read, cancel, follow (SSE).

use std::convert::Infallible;
use std::sync::atomic::Ordering;

use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use utoipa::{IntoParams, ToSchema};

use super::job_request::{
    callback_url, estimate, find_atlas, find_subject, resolve_params, IdempotencyKey, JobLabel, NewJob,
    NotBefore,
};
use crate::fe::folder::Solver;
use crate::fe::package::FeModelJob;
use crate::registration::params::Preset;
use crate::service::auth::{hex, Tenant};
use crate::service::error::{ApiError, ApiResult, Problem};
use crate::service::job_limits::JobCost;
use crate::service::openapi::PresetName;
use crate::service::store::{
    now_ms, rfc3339, ExportRecord, ExportState, Inserted, JobFailure, JobRecord, JobSource, JobSpec,
    JobState, Lineage, Priority, Progress, QueueLimits,
};
use crate::service::AppState;

/// Largest `POST /v1/jobs` body (bytes).
pub const JSON_BODY_LIMIT: u64 = 2 << 20;

/// A job request.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateJob {
    /// The atlas (e.g. `demo-tongue`).
    pub atlas_id: String,
    /// The subject image (a volume id).
    pub subject_volume_id: String,
    /// A subject mask (a volume id on the subject grid); with an atlas mask gives `/overlap`.
    pub subject_mask_volume_id: Option<String>,
    /// Parameter preset, `tongue` or `lung` (default: the atlas's).
    #[schema(value_type = Option<PresetName>, example = "tongue")]
    pub preset: Option<Preset>,
    /// Partial parameter override (only the fields given change; default: the atlas's).
    #[schema(value_type = Option<Object>)]
    pub params: Option<serde_json::Value>,
    /// `interactive` (default) runs before every `batch` job.
    pub priority: Option<Priority>,
    /// An `http://` or `https://` URL that receives the job (POST, JSON) when it ends. Its host
    /// must be in the server's `callback_allowed_hosts` (empty: callbacks are refused with 422)
    /// and must not resolve to a loopback, link-local or private address unless the server allows
    /// it; an https receiver's certificate must chain to the system's roots or to the server's
    /// `callback_ca_file`; redirects are not followed; with `callback_secret` set the request
    /// carries `X-Atlasmorph-Signature: t=<unix seconds>,v1=<hex HMAC-SHA256(secret,
    /// "<t>.<body>")>`.
    pub callback_url: Option<String>,
    /// A free label (at most 200 characters).
    #[schema(max_length = 200)]
    pub label: Option<String>,
    /// Make an FE model of the morphed mesh with the job (and solve it): `GET /v1/jobs/{id}/fe-model`.
    pub fe_model: Option<FeModelOption>,
    /// Not to be started before this time (RFC 3339, e.g. `2026-12-18T20:00:00Z`).
    #[schema(format = DateTime)]
    pub not_before: Option<String>,
}

/// Most `activate` or `passive` entries of an FE model option.
pub const MAX_FE_SELECTORS: usize = 64;

/// The `fe_model` option of a job: the model `atlasmorph fe-model` writes, made by the worker.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FeModelOption {
    /// `calculix` (default) or `febio`.
    #[schema(value_type = Option<String>, pattern = "^(calculix|febio)$")]
    pub solver: Option<Solver>,
    /// Activated muscles, `MUSCLE[:left|right]=LEVEL`, LEVEL the contraction along the fibres in
    /// (0, 0.5] (0.1 = 10 %); MUSCLE an element set (`GGP_L`) or a bilateral group (`GGP`). Needs an
    /// atlas with fibres (`has_fibres`: the built-in `demo-tongue`, or one uploaded with a `muscles`
    /// part). At most 64.
    #[serde(default)]
    #[schema(max_items = 64)]
    pub activate: Vec<String>,
    /// Regions kept passive, `MUSCLE[:left|right]` (e.g. `GGP:right` after a hemiglossectomy). At most 64.
    #[serde(default)]
    #[schema(max_items = 64)]
    pub passive: Vec<String>,
    /// Gravity along the atlas' downwards axis.
    #[serde(default)]
    pub gravity: bool,
    /// Solve the model with CalculiX on the worker (`solver` must be `calculix`; the server must have
    /// `ccx`); the summary is at `GET /v1/jobs/{id}/simulation` and the results are in the zip.
    #[serde(default)]
    pub simulate: bool,
}

impl FeModelOption {
    /// The job's model, checked against the atlas (its element sets, whether it has fibres) and this
    /// server (whether it can solve).
    pub(crate) fn resolve(&self, atlas: &crate::service::store::AtlasInfo) -> ApiResult<FeModelJob> {
        if self.activate.len() > MAX_FE_SELECTORS || self.passive.len() > MAX_FE_SELECTORS {
            return Err(ApiError::InvalidParams(format!(
                "fe_model: at most {MAX_FE_SELECTORS} activate and {MAX_FE_SELECTORS} passive entries"
            )));
        }
        if !self.activate.is_empty() && !atlas.has_fibres {
            return Err(ApiError::InvalidParams(format!(
                "fe_model.activate: atlas '{}' has no muscle fibres (upload it with a 'muscles' part)",
                atlas.id
            )));
        }
        let solver = self.solver.unwrap_or(Solver::Calculix);
        let mut model = FeModelJob::parse(
            solver,
            &self.activate,
            &self.passive,
            self.gravity,
            self.simulate,
            &atlas.element_sets,
        )
        .map_err(|e| ApiError::InvalidParams(format!("fe_model: {e}")))?;
        if let Some(m) = atlas.fe_material {
            model.spec.material = m;
        }
        if model.simulate && crate::fe::run::find_ccx().is_none() {
            return Err(ApiError::InvalidParams(
                "fe_model.simulate: CalculiX (ccx) is not installed on this server".into(),
            ));
        }
        Ok(model)
    }
}

/// Seconds spent.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobTimings {
    /// From creation to the last start (or to now while queued).
    pub queued_seconds: Option<f64>,
    /// From the last start to the end (or to now while running).
    pub run_seconds: Option<f64>,
    /// Per pipeline step, once succeeded (`affine`, `ffd`, `morph`, `write`, …).
    #[schema(value_type = Option<Object>)]
    pub steps: Option<serde_json::Value>,
}

/// Links of a job.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobLinks {
    /// This job.
    #[serde(rename = "self")]
    pub self_: String,
    /// Server-sent events.
    pub events: String,
    /// Cancel.
    pub cancel: String,
    /// Retry (once failed or cancelled).
    pub retry: String,
    /// Results (exist once `succeeded`).
    pub mesh: String,
    /// Quality (paper Tables 1–2).
    pub quality: String,
    /// Registration report.
    pub registration: String,
    /// Overlap (when both masks were given).
    pub overlap: String,
    /// Dense displacement (NIfTI).
    pub displacement: String,
    /// Warped atlas (NIfTI).
    pub warped_atlas: String,
    /// Preview PNG.
    pub preview: String,
    /// FE model (a zip).
    pub fe_model: String,
}

/// The results of a job on their way to one peer.
#[derive(Debug, Serialize, ToSchema)]
pub struct ExportView {
    /// The peer (`[[dicom.peers]]` name).
    pub peer: String,
    /// `pending` (the job has not succeeded yet, or the next attempt is due at `next_attempt_at`),
    /// `sending` or `sent`.
    pub state: ExportState,
    /// Attempts so far.
    pub attempts: u64,
    /// Instances delivered.
    pub instances: u64,
    /// Delivered (RFC 3339).
    pub sent_at: Option<String>,
    /// The next attempt (RFC 3339), while pending.
    pub next_attempt_at: Option<String>,
    /// Why the last attempt failed.
    pub error: Option<String>,
}

impl ExportView {
    fn of(e: &ExportRecord) -> Self {
        ExportView {
            peer: e.peer.clone(),
            state: e.state,
            attempts: e.attempts,
            instances: e.instances,
            sent_at: e.sent_ms.map(rfc3339),
            next_attempt_at: (e.state == ExportState::Pending).then(|| rfc3339(e.next_ms)),
            error: e.error.clone(),
        }
    }
}

/// A job as the API shows it.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobView {
    /// Job id.
    pub id: String,
    /// State.
    pub state: JobState,
    /// Priority.
    pub priority: Priority,
    /// Client label.
    pub label: Option<String>,
    /// Atlas.
    pub atlas_id: String,
    /// Subject volume.
    pub subject_volume_id: String,
    /// Subject mask volume.
    pub subject_mask_volume_id: Option<String>,
    /// Preset (`tongue` or `lung`).
    #[schema(value_type = PresetName)]
    pub preset: Preset,
    /// Times started (a crashed worker's job is started again).
    pub attempts: u64,
    /// Where it is.
    pub progress: Progress,
    /// Why it failed.
    pub error: Option<JobFailure>,
    /// A client asked to cancel.
    pub cancel_requested: bool,
    /// Seconds spent.
    pub timings: JobTimings,
    /// The estimated peak memory and run time, checked at creation against `max_job_memory_bytes`
    /// and `job_timeout_seconds`; a worker reserves the memory before it starts the job.
    pub estimate: JobCost,
    /// Key figures once succeeded (Jacobian, quality, repair, overlap, the simulation's).
    #[schema(value_type = Option<Object>)]
    pub summary: Option<serde_json::Value>,
    /// The FE model the job makes (`fe_model` option, resolved: solver, material, activations,
    /// passive regions, fixed sets, simulate).
    #[schema(value_type = Option<Object>)]
    pub fe_model: Option<FeModelJob>,
    /// Created (RFC 3339).
    pub created_at: String,
    /// Last started.
    pub started_at: Option<String>,
    /// Ended.
    pub finished_at: Option<String>,
    /// Not started before (a client's `not_before`, or a retry's back-off after a transient
    /// failure); absent when it may start at once.
    pub not_before: Option<String>,
    /// The batch this job is an item of.
    pub batch_id: Option<String>,
    /// Its place in the batch (0-based).
    pub batch_item: Option<u64>,
    /// The job this one retries (`POST /v1/jobs/{id}/retry`).
    pub retry_of: Option<String>,
    /// Where the subject came from when it arrived as DICOM (a routing rule queued the job).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source: Option<JobSource>,
    /// The peers the results go to (`send_results_to` of the routing rule) and how far each is.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub exports: Option<Vec<ExportView>>,
    /// Where to go next.
    pub links: JobLinks,
}

impl JobView {
    /// The view of a record.
    pub fn of(j: &JobRecord) -> Self {
        let base = format!("/v1/jobs/{}", j.id);
        let now = now_ms();
        let secs = |a: i64, b: i64| Some((b - a).max(0) as f64 / 1000.0);
        let queued_seconds = match (j.state, j.started_ms) {
            (JobState::Queued, None) => secs(j.created_ms, now),
            (_, Some(s)) => secs(j.created_ms, s),
            _ => None,
        };
        let run_seconds = match (j.started_ms, j.finished_ms, j.state) {
            (Some(s), Some(f), _) => secs(s, f),
            (Some(s), None, JobState::Running) => secs(s, now),
            _ => None,
        };
        let steps = j.summary.as_ref().and_then(|s| s.get("timings")).map(|t| {
            let mut m = serde_json::Map::new();
            for pair in t.as_array().into_iter().flatten() {
                if let (Some(k), Some(v)) = (pair.get(0).and_then(|k| k.as_str()), pair.get(1)) {
                    m.insert(k.to_string(), v.clone());
                }
            }
            serde_json::Value::Object(m)
        });
        JobView {
            id: j.id.clone(),
            state: j.state,
            priority: j.priority,
            label: j.spec.label.clone(),
            atlas_id: j.spec.atlas_id.clone(),
            subject_volume_id: j.spec.subject_volume_id.clone(),
            subject_mask_volume_id: j.spec.subject_mask_volume_id.clone(),
            preset: j.spec.preset,
            attempts: j.attempts,
            progress: j.progress.clone(),
            error: j.error.clone(),
            cancel_requested: j.cancel_requested,
            timings: JobTimings { queued_seconds, run_seconds, steps },
            estimate: j.estimate,
            summary: j.summary.clone(),
            fe_model: j.spec.fe_model.clone(),
            created_at: rfc3339(j.created_ms),
            started_at: j.started_ms.map(rfc3339),
            finished_at: j.finished_ms.map(rfc3339),
            not_before: (j.not_before_ms > j.created_ms).then(|| rfc3339(j.not_before_ms)),
            batch_id: j.lineage.batch.as_ref().map(|(b, _)| b.clone()),
            batch_item: j.lineage.batch.as_ref().map(|(_, i)| *i),
            retry_of: j.lineage.retry_of.clone(),
            source: j.spec.source.clone(),
            exports: None,
            links: JobLinks {
                events: format!("{base}/events"),
                cancel: format!("{base}/cancel"),
                retry: format!("{base}/retry"),
                mesh: format!("{base}/mesh?format=vtk"),
                quality: format!("{base}/quality"),
                registration: format!("{base}/registration"),
                overlap: format!("{base}/overlap"),
                displacement: format!("{base}/displacement"),
                warped_atlas: format!("{base}/warped-atlas"),
                preview: format!("{base}/preview.png?plane=sagittal"),
                fe_model: format!("{base}/fe-model"),
                self_: base,
            },
        }
    }
}

/// A page of jobs.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobList {
    /// Newest first.
    pub jobs: Vec<JobView>,
    /// Pass as `cursor` for the next page; absent on the last page.
    pub next_cursor: Option<String>,
}

/// Filters of `GET /v1/jobs`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct JobQuery {
    /// Only jobs in this state.
    pub state: Option<JobState>,
    /// Page size, 1–200 (default 50).
    #[param(minimum = 1, maximum = 200)]
    pub limit: Option<u32>,
    /// The `next_cursor` of the previous page.
    pub cursor: Option<String>,
}

/// Create a job.
///
/// The job is recorded before the answer, so it survives a crash from the moment the 202 is sent.
/// With an `Idempotency-Key` header, a repeated request returns the job the first one made.
#[utoipa::path(post, path = "/v1/jobs", operation_id = "create_job", tag = "jobs",
    request_body = CreateJob,
    params(("Idempotency-Key" = Option<String>, Header, description = "Makes retries of this request safe: 1–200 visible ASCII characters", min_length = 1, max_length = 200, pattern = "^[!-~]{1,200}$")),
    responses(
        (status = 202, description = "Queued (or the job an earlier request with this key made)", body = JobView,
         headers(("Location" = String, description = "The job's URL"))),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown atlas or volume", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "Idempotency key reused with another body", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Request body over 2 MiB", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "The body is not `application/json`", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Invalid parameters or callback URL (`invalid_params`: limits are stages ≤ 4, levels ≤ 6, cycles ≤ 20, finest control-point spacing ≥ 2 mm and ≥ the subject's smallest voxel edge, control points ≤ `max_control_points`, solver sweeps ≤ 100), or a job whose estimated peak memory exceeds `max_job_memory_bytes` or whose estimated run time exceeds `job_timeout_seconds` (`job_too_large`, with the estimate in `estimate`)", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "Queue full (`queue_full`, `max_queued_jobs`) or the tenant's quota of waiting jobs reached (`tenant_quota`, `max_queued_jobs_per_tenant`); see Retry-After", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn create(
    State(state): State<AppState>,
    tenant: Tenant,
    headers: HeaderMap,
    body: axum::body::Body,
) -> ApiResult<Response> {
    let body = read_json_body(&headers, body).await?;
    let req: CreateJob =
        serde_json::from_slice(&body).map_err(|e| ApiError::InvalidRequest(format!("job request: {e}")))?;
    let request_hash = hex(&Sha256::digest(&body));
    let key = IdempotencyKey::from_headers(&headers)?;
    let not_before = NotBefore::parse(req.not_before.as_deref())?;
    let atlas = find_atlas(&state, &tenant.0, &req.atlas_id).await?;
    let subject =
        find_subject(&state, &tenant.0, &req.subject_volume_id, req.subject_mask_volume_id.as_deref())
            .await?;
    let (preset, params) = resolve_params(&atlas, req.preset, req.params.as_ref())?;
    let estimate = estimate(&state, &params, &subject, &atlas)?;
    let callback_url = callback_url(&state, req.callback_url.as_deref())?;
    let label = JobLabel::parse(req.label, "label")?.map(JobLabel::into_inner);
    let fe_model = req.fe_model.as_ref().map(|o| o.resolve(&atlas.info)).transpose()?;
    let spec = JobSpec {
        atlas_id: req.atlas_id,
        subject_volume_id: req.subject_volume_id,
        subject_mask_volume_id: req.subject_mask_volume_id,
        preset,
        params,
        callback_url,
        label,
        fe_model,
        source: None,
        send_results_to: Vec::new(),
    };
    let new = NewJob {
        tenant: tenant.0.clone(),
        priority: req.priority.unwrap_or_default(),
        estimate,
        idempotency_key: key,
        request_hash: request_hash.clone(),
        not_before,
        lineage: Lineage::default(),
    };
    let job = queue(&state, new.record(spec, state.config.max_attempts), Some(&request_hash)).await?;
    Ok(accepted(&job))
}

/// An action's body: none, or JSON (ignored). A form or text/plain post is refused (415), so a
/// page cannot send one without a CORS preflight.
pub(crate) fn no_body_or_json(headers: &HeaderMap) -> ApiResult<()> {
    let mt = crate::service::upload::media_type(headers);
    if !mt.is_empty() && mt != "application/json" {
        return Err(ApiError::UnsupportedMediaType { got: mt, expected: "no body, or application/json" });
    }
    Ok(())
}

/// A small JSON request body (`application/json`, at most [`JSON_BODY_LIMIT`]).
pub(crate) async fn read_json_body(headers: &HeaderMap, body: axum::body::Body) -> ApiResult<bytes::Bytes> {
    // A JSON body only: a browser cannot send application/json cross-origin without a preflight.
    let mt = crate::service::upload::media_type(headers);
    if mt != "application/json" {
        return Err(ApiError::UnsupportedMediaType {
            got: if mt.is_empty() { "(none)".into() } else { mt },
            expected: "application/json",
        });
    }
    crate::service::upload::read_small(body, JSON_BODY_LIMIT).await
}

/// Insert a new job under the queue bounds; with an idempotency key already used, the job it made
/// (when `request_hash` matches the earlier request's) or 409.
pub(crate) async fn queue(
    state: &AppState,
    job: JobRecord,
    request_hash: Option<&str>,
) -> ApiResult<JobRecord> {
    let limits = QueueLimits {
        max_queued: state.config.max_queued_jobs,
        max_queued_per_tenant: state.config.max_queued_jobs_per_tenant,
    };
    match state.repo.insert_job_limited(&job, limits).await? {
        Inserted::Created(j) => {
            tracing::info!(job = %j.id, "job queued");
            state.job_notify.notify_one();
            Ok(j)
        }
        Inserted::Existing(j) if Some(j.request_hash.as_str()) == request_hash => Ok(j),
        Inserted::Existing(_) => {
            Err(ApiError::Conflict("this Idempotency-Key was used with another request body".into()))
        }
        Inserted::QueueFull => {
            Err(ApiError::QueueFull { limit: state.config.max_queued_jobs, retry_after_s: 30 })
        }
        Inserted::TenantQuota => {
            Err(ApiError::TenantQuota { limit: state.config.max_queued_jobs_per_tenant, retry_after_s: 30 })
        }
    }
}

/// 202 with the job and its `Location`.
fn accepted(job: &JobRecord) -> Response {
    let view = JobView::of(job);
    let mut resp = (StatusCode::ACCEPTED, Json(&view)).into_response();
    if let Ok(v) = HeaderValue::from_str(&view.links.self_) {
        resp.headers_mut().insert(header::LOCATION, v);
    }
    resp
}

/// Retry a job.
///
/// A failed or cancelled job is queued again as a new job with the same request (atlas, volumes,
/// parameters, priority, callback, label); the new job's `retry_of` names the old one. The new
/// job is not part of the old one's batch.
#[utoipa::path(post, path = "/v1/jobs/{id}/retry", operation_id = "retry_job", tag = "jobs",
    params(("id" = String, Path, description = "Job id of a failed or cancelled job")),
    responses(
        (status = 202, description = "The new job", body = JobView,
         headers(("Location" = String, description = "The new job's URL"))),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such job for this tenant, or its atlas or volumes are gone", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The job has not failed and was not cancelled", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "A body that is not `application/json`", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "Queue full or the tenant's quota of waiting jobs reached; see Retry-After", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn retry(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    no_body_or_json(&headers)?;
    let old = state
        .repo
        .job(&tenant.0, &id)
        .await?
        .ok_or_else(|| ApiError::NotFound { what: "job", id: id.clone() })?;
    if !matches!(old.state, JobState::Failed | JobState::Cancelled) {
        return Err(ApiError::Conflict(format!(
            "job '{id}' is {}: only a failed or cancelled job can be retried",
            old.state.as_str()
        )));
    }
    // Its inputs may have been deleted since it ended.
    find_atlas(&state, &tenant.0, &old.spec.atlas_id).await?;
    find_subject(&state, &tenant.0, &old.spec.subject_volume_id, old.spec.subject_mask_volume_id.as_deref())
        .await?;
    let new = NewJob {
        tenant: tenant.0.clone(),
        priority: old.priority,
        estimate: old.estimate,
        idempotency_key: None,
        request_hash: old.request_hash.clone(),
        not_before: NotBefore::default(),
        lineage: Lineage { batch: None, retry_of: Some(old.id.clone()) },
    };
    let job = queue(&state, new.record(old.spec.clone(), state.config.max_attempts), None).await?;
    Ok(accepted(&job))
}

/// List jobs.
#[utoipa::path(get, path = "/v1/jobs", operation_id = "list_jobs", tag = "jobs", params(JobQuery),
    responses(
        (status = 200, description = "A page of the tenant's jobs, newest first", body = JobList),
        (status = 400, description = "Bad filter", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn list(
    State(state): State<AppState>,
    tenant: Tenant,
    query: Result<Query<JobQuery>, axum::extract::rejection::QueryRejection>,
) -> ApiResult<Json<JobList>> {
    let Query(q) = query.map_err(|e| ApiError::InvalidRequest(e.body_text()))?;
    let limit = super::paging::page_limit(q.limit)?;
    let found = state.repo.jobs(&tenant.0, q.state, q.cursor.as_deref(), limit + 1).await?;
    let (jobs, next_cursor) = super::paging::page(found, limit, |j| (j.created_ms, j.id.as_str()));
    Ok(Json(JobList { jobs: jobs.iter().map(JobView::of).collect(), next_cursor }))
}

/// Read a job.
#[utoipa::path(get, path = "/v1/jobs/{id}", operation_id = "get_job", tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 200, description = "The job", body = JobView),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such job for this tenant", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn get(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> ApiResult<Response> {
    let respond = |bytes: bytes::Bytes| {
        let mut resp = bytes.into_response();
        resp.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("application/json"));
        resp
    };
    if let Some(bytes) = state.job_cache.get(&tenant.0, &id) {
        return Ok(respond(bytes));
    }
    let _flight = state.job_cache.refresh_lock(&id).await;
    if let Some(bytes) = state.job_cache.get(&tenant.0, &id) {
        return Ok(respond(bytes));
    }
    let j = state
        .repo
        .job(&tenant.0, &id)
        .await?
        .ok_or_else(|| ApiError::NotFound { what: "job", id: id.clone() })?;
    let mut view = JobView::of(&j);
    if !j.spec.send_results_to.is_empty() {
        let exports = state.repo.job_exports(&j.id).await?;
        // Before the job succeeds, each peer shows as pending.
        view.exports = Some(if exports.is_empty() {
            j.spec
                .send_results_to
                .iter()
                .map(|p| ExportView {
                    peer: p.clone(),
                    state: ExportState::Pending,
                    attempts: 0,
                    instances: 0,
                    sent_at: None,
                    next_attempt_at: None,
                    error: None,
                })
                .collect()
        } else {
            exports.iter().map(ExportView::of).collect()
        });
    }
    let bytes = bytes::Bytes::from(serde_json::to_vec(&view).map_err(|e| ApiError::Internal(e.to_string()))?);
    state.job_cache.put(&tenant.0, &id, bytes.clone());
    Ok(respond(bytes))
}

/// Cancel a job.
///
/// A queued job is cancelled at once; a running one stops within one MRF cycle.
#[utoipa::path(post, path = "/v1/jobs/{id}/cancel", operation_id = "cancel_job", tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 202, description = "Cancelled, or cancellation requested", body = JobView),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such job for this tenant", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The job has already ended", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "A body that is not `application/json`", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn cancel(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<(StatusCode, Json<JobView>)> {
    no_body_or_json(&headers)?;
    let j = state
        .repo
        .job(&tenant.0, &id)
        .await?
        .ok_or_else(|| ApiError::NotFound { what: "job", id: id.clone() })?;
    if j.state.is_terminal() {
        return Err(ApiError::Conflict(format!("job '{id}' has already {}", j.state.as_str())));
    }
    let j = state
        .repo
        .request_cancel(&tenant.0, &id, now_ms())
        .await?
        .ok_or(ApiError::NotFound { what: "job", id: id.clone() })?;
    state.job_cache.invalidate(&id);
    if let Ok(m) = state.cancels.lock() {
        if let Some(flag) = m.get(&id) {
            flag.store(true, Ordering::Relaxed);
        }
    }
    if j.state == JobState::Cancelled {
        crate::service::jobs::callback::after_end(&state, &id).await;
    }
    Ok((StatusCode::ACCEPTED, Json(JobView::of(&j))))
}

/// Follow a job (server-sent events).
///
/// An event `job` with the job's JSON each time its state or progress changes; the stream ends
/// after the event of the final state. A stream also ends, with an event `end` whose data is
/// `{"reason": "max_lifetime"}` or `{"reason": "not_running"}`, after `sse_max_seconds`, or after
/// `sse_not_running_seconds` while the job waits in the queue; reconnect to follow on. A tenant may
/// hold `max_sse_streams_per_tenant` streams at once.
#[utoipa::path(get, path = "/v1/jobs/{id}/events", operation_id = "job_events", tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses(
        (status = 200, description = "`text/event-stream` of `job` events (and a last `end` event when the stream is cut short)", content_type = "text/event-stream", body = String),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such job for this tenant", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "The tenant already holds `max_sse_streams_per_tenant` streams (`too_many_streams`)", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn events(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> ApiResult<Sse<impl futures_util::Stream<Item = Result<Event, Infallible>>>> {
    state
        .repo
        .job(&tenant.0, &id)
        .await?
        .ok_or_else(|| ApiError::NotFound { what: "job", id: id.clone() })?;
    let slot = state
        .sse_slots
        .try_acquire(&tenant.0)
        .ok_or(ApiError::TooManyStreams { limit: state.config.max_sse_streams_per_tenant })?;
    let stream = crate::service::events::follow(state, tenant.0, id, slot);
    Ok(Sse::new(stream).keep_alive(KeepAlive::default()))
}
