//! `/v1/batches`: many subjects against one atlas in one request (one job per item, all recorded in
//! one transaction), followed as one thing (counts per state, progress, ETA), cancelled as one, and
//! read back as a report (one row per item: CSV or JSON).

use std::sync::atomic::Ordering;

use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use utoipa::{IntoParams, ToSchema};

use super::batch_report::{BatchReport, ReportFormat};
use super::job_request::{
    callback_url, estimate, find_atlas, find_subject, resolve_params, IdempotencyKey, JobLabel, NewJob,
    NotBefore,
};
use super::jobs::{no_body_or_json, read_json_body, FeModelOption};
use super::paging::{page, page_limit};
use crate::registration::params::Preset;
use crate::service::auth::{hex, Tenant};
use crate::service::error::{ApiError, ApiResult, Problem};
use crate::service::openapi::PresetName;
use crate::service::store::{
    now_ms, rfc3339, BatchInserted, BatchRecord, BatchSpec, JobRecord, JobSpec, JobState, Lineage, Priority,
    QueueLimits, StoreError,
};
use crate::service::AppState;

/// One subject of a batch.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BatchItem {
    /// The subject image (a volume id).
    pub subject_volume_id: String,
    /// A subject mask (a volume id on the subject grid): Dice and Hausdorff in the report.
    pub subject_mask_volume_id: Option<String>,
    /// A free label for this item's job (at most 200 characters).
    #[schema(max_length = 200)]
    pub label: Option<String>,
}

/// A batch request: the fields of a job request shared by every item, and the items.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateBatch {
    /// The atlas of every item.
    pub atlas_id: String,
    /// Parameter preset (default: the atlas's).
    #[schema(value_type = Option<PresetName>, example = "tongue")]
    pub preset: Option<Preset>,
    /// Partial parameter override for every item.
    #[schema(value_type = Option<Object>)]
    pub params: Option<serde_json::Value>,
    /// `batch` (default: started only inside the server's `batch_window`, after every
    /// `interactive` job) or `interactive`.
    pub priority: Option<Priority>,
    /// No item starts before this time (RFC 3339).
    #[schema(format = DateTime)]
    pub not_before: Option<String>,
    /// A free label of the batch (at most 200 characters).
    #[schema(max_length = 200)]
    pub label: Option<String>,
    /// Receives the batch (POST, JSON, the `GET /v1/batches/{id}` view) once, when every item has
    /// ended; the same rules as a job's `callback_url`. Items have no callback of their own.
    pub callback_url: Option<String>,
    /// An FE model made with every item's mesh (as a job's `fe_model`).
    pub fe_model: Option<FeModelOption>,
    /// The subjects, 1 to `max_batch_items` (default 1000); each becomes a job.
    pub items: Vec<BatchItem>,
}

/// Jobs of a batch per state.
#[derive(Debug, Clone, Copy, Default, Serialize, ToSchema, PartialEq, Eq)]
pub struct BatchCounts {
    /// Waiting.
    pub queued: u64,
    /// Running.
    pub running: u64,
    /// Succeeded.
    pub succeeded: u64,
    /// Failed.
    pub failed: u64,
    /// Cancelled.
    pub cancelled: u64,
}

impl BatchCounts {
    fn of(counts: &[(JobState, u64)]) -> Self {
        let mut c = Self::default();
        for &(s, n) in counts {
            c.add(s, n);
        }
        c
    }

    fn add(&mut self, state: JobState, n: u64) {
        *match state {
            JobState::Queued => &mut self.queued,
            JobState::Running => &mut self.running,
            JobState::Succeeded => &mut self.succeeded,
            JobState::Failed => &mut self.failed,
            JobState::Cancelled => &mut self.cancelled,
        } += n;
    }

    /// Jobs that have ended.
    pub fn ended(&self) -> u64 {
        self.succeeded + self.failed + self.cancelled
    }
}

/// Links of a batch.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct BatchLinks {
    /// This batch.
    #[serde(rename = "self")]
    pub self_: String,
    /// Cancel every item not yet ended.
    pub cancel: String,
    /// The report (CSV; `?format=json` for JSON with a summary).
    pub report: String,
}

/// A batch as the API shows it.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct BatchView {
    /// Batch id.
    pub id: String,
    /// Client label.
    pub label: Option<String>,
    /// Atlas of every item.
    pub atlas_id: String,
    /// Priority of every item.
    pub priority: Priority,
    /// No item started before (RFC 3339).
    pub not_before: Option<String>,
    /// The batch's callback URL.
    pub callback_url: Option<String>,
    /// Number of items.
    pub items: u64,
    /// Items per state.
    pub counts: BatchCounts,
    /// Every item has ended.
    pub ended: bool,
    /// Share of the work done, 0–1: ended items and the progress of running ones.
    pub progress: f64,
    /// Mean run time of the batch's succeeded items (seconds), or, before any has succeeded, of
    /// their estimates.
    pub mean_job_seconds: Option<f64>,
    /// Seconds until every item has ended, estimated: the items left × `mean_job_seconds` ÷ the
    /// items running now (at least 1). It does not foresee a closed `batch_window`.
    pub eta_seconds: Option<f64>,
    /// The item jobs in item order (absent in lists).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub job_ids: Option<Vec<String>>,
    /// Created (RFC 3339).
    pub created_at: String,
    /// Where to go next.
    pub links: BatchLinks,
}

impl BatchView {
    /// The view of a batch from its jobs (in item order).
    pub fn of(b: &BatchRecord, jobs: &[JobRecord]) -> Self {
        let mut counts = BatchCounts::default();
        let mut done = 0.0;
        for j in jobs {
            counts.add(j.state, 1);
            done += match j.state {
                JobState::Running => j.progress.fraction.clamp(0.0, 1.0),
                s if s.is_terminal() => 1.0,
                _ => 0.0,
            };
        }
        let run_seconds: Vec<f64> = jobs
            .iter()
            .filter(|j| j.state == JobState::Succeeded)
            .filter_map(|j| Some((j.finished_ms? - j.started_ms?).max(0) as f64 / 1000.0))
            .collect();
        let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
        let estimated: Vec<f64> =
            jobs.iter().map(|j| j.estimate.seconds as f64).filter(|&s| s > 0.0).collect();
        let mean_job_seconds = mean(&run_seconds).or_else(|| mean(&estimated));
        let left = (counts.queued + counts.running) as f64;
        let eta_seconds = mean_job_seconds.map(|m| left * m / counts.running.max(1) as f64);
        let mut view = Self::head(b, counts);
        view.progress = if b.items == 0 { 1.0 } else { done / b.items as f64 };
        view.mean_job_seconds = mean_job_seconds;
        view.eta_seconds = eta_seconds;
        view.job_ids = Some(jobs.iter().map(|j| j.id.clone()).collect());
        view
    }

    /// The view of a batch from its counts alone (lists): no times, no job ids.
    fn head(b: &BatchRecord, counts: BatchCounts) -> Self {
        let base = format!("/v1/batches/{}", b.id);
        BatchView {
            id: b.id.clone(),
            label: b.spec.label.clone(),
            atlas_id: b.spec.atlas_id.clone(),
            priority: b.spec.priority,
            not_before: (b.spec.not_before_ms > 0).then(|| rfc3339(b.spec.not_before_ms)),
            callback_url: b.spec.callback_url.clone(),
            items: b.items,
            counts,
            ended: counts.ended() == b.items,
            progress: if b.items == 0 { 1.0 } else { counts.ended() as f64 / b.items as f64 },
            mean_job_seconds: None,
            eta_seconds: None,
            job_ids: None,
            created_at: rfc3339(b.created_ms),
            links: BatchLinks {
                cancel: format!("{base}/cancel"),
                report: format!("{base}/report?format=csv"),
                self_: base,
            },
        }
    }

    /// A tenant's batch, read from the store.
    pub async fn load(state: &AppState, tenant: &str, id: &str) -> Result<Option<Self>, StoreError> {
        let Some(b) = state.repo.batch(tenant, id).await? else { return Ok(None) };
        let jobs = state.repo.batch_jobs(&b.id).await?;
        Ok(Some(Self::of(&b, &jobs)))
    }
}

/// A page of batches.
#[derive(Debug, Serialize, ToSchema)]
pub struct BatchList {
    /// Newest first.
    pub batches: Vec<BatchView>,
    /// Pass as `cursor` for the next page; absent on the last page.
    pub next_cursor: Option<String>,
}

/// Paging of `GET /v1/batches`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct BatchQuery {
    /// Page size, 1–200 (default 50).
    #[param(minimum = 1, maximum = 200)]
    pub limit: Option<u32>,
    /// The `next_cursor` of the previous page.
    pub cursor: Option<String>,
}

/// The format of `GET /v1/batches/{id}/report`.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ReportQuery {
    /// `csv` (default) or `json`.
    #[param(value_type = Option<String>, pattern = "^(csv|json)$")]
    pub format: Option<ReportFormat>,
}

/// Create a batch.
///
/// Every item is checked (atlas, volumes, parameters, cost) before anything is recorded; then the
/// batch and one job per item are recorded in one transaction, so a batch exists whole or not at
/// all. With an `Idempotency-Key` header, a repeated request returns the batch the first one made.
#[utoipa::path(post, path = "/v1/batches", operation_id = "create_batch", tag = "batches",
    request_body = CreateBatch,
    params(("Idempotency-Key" = Option<String>, Header, description = "Makes retries of this request safe: 1–200 visible ASCII characters", min_length = 1, max_length = 200, pattern = "^[!-~]{1,200}$")),
    responses(
        (status = 202, description = "Queued (or the batch an earlier request with this key made)", body = BatchView,
         headers(("Location" = String, description = "The batch's URL"))),
        (status = 400, description = "Malformed JSON", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "Unknown atlas or volume (the detail names the item)", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "Idempotency key reused with another body", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Request body over 2 MiB", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "The body is not `application/json`", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "No items, more than `max_batch_items`, or an item's job is invalid (as for `POST /v1/jobs`; the detail names the item)", body = Problem, content_type = "application/problem+json"),
        (status = 429, description = "The batch's jobs do not fit the queue's bound (`queue_full`) or the tenant's quota of waiting jobs (`tenant_quota`); nothing was queued; see Retry-After", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn create(
    State(state): State<AppState>,
    tenant: Tenant,
    headers: HeaderMap,
    body: axum::body::Body,
) -> ApiResult<Response> {
    let body = read_json_body(&headers, body).await?;
    let req: CreateBatch =
        serde_json::from_slice(&body).map_err(|e| ApiError::InvalidRequest(format!("batch request: {e}")))?;
    let request_hash = hex(&Sha256::digest(&body));
    let key = IdempotencyKey::from_headers(&headers)?;
    let max_items = state.config.max_batch_items;
    if req.items.is_empty() || req.items.len() as u64 > max_items {
        return Err(ApiError::InvalidParams(format!(
            "a batch has 1 to {max_items} items (max_batch_items); this one has {}",
            req.items.len()
        )));
    }
    let not_before = NotBefore::parse(req.not_before.as_deref())?;
    let priority = req.priority.unwrap_or(Priority::Batch);
    let atlas = find_atlas(&state, &tenant.0, &req.atlas_id).await?;
    let (preset, params) = resolve_params(&atlas, req.preset, req.params.as_ref())?;
    let batch_callback = callback_url(&state, req.callback_url.as_deref())?;
    let label = JobLabel::parse(req.label, "label")?.map(JobLabel::into_inner);
    let fe_model = req.fe_model.as_ref().map(|o| o.resolve(&atlas.info)).transpose()?;
    let batch = BatchRecord {
        id: format!("batch_{}", uuid::Uuid::new_v4().simple()),
        tenant: tenant.0.clone(),
        spec: BatchSpec {
            atlas_id: req.atlas_id.clone(),
            priority,
            not_before_ms: not_before.0,
            label,
            callback_url: batch_callback,
        },
        items: req.items.len() as u64,
        idempotency_key: key.map(IdempotencyKey::into_inner),
        request_hash: request_hash.clone(),
        created_ms: now_ms(),
    };
    let mut jobs = Vec::with_capacity(req.items.len());
    for (i, item) in req.items.into_iter().enumerate() {
        let in_item = |e: ApiError| item_error(i, e);
        let subject =
            find_subject(&state, &tenant.0, &item.subject_volume_id, item.subject_mask_volume_id.as_deref())
                .await
                .map_err(in_item)?;
        let estimate = estimate(&state, &params, &subject, &atlas).map_err(in_item)?;
        let label = JobLabel::parse(item.label, "label").map_err(in_item)?.map(JobLabel::into_inner);
        let spec = JobSpec {
            atlas_id: req.atlas_id.clone(),
            subject_volume_id: item.subject_volume_id,
            subject_mask_volume_id: item.subject_mask_volume_id,
            preset,
            params: params.clone(),
            callback_url: None,
            label,
            fe_model: fe_model.clone(),
            source: None,
            send_results_to: Vec::new(),
        };
        let new = NewJob {
            tenant: tenant.0.clone(),
            priority,
            estimate,
            idempotency_key: None,
            request_hash: request_hash.clone(),
            not_before,
            lineage: Lineage { batch: Some((batch.id.clone(), i as u64)), retry_of: None },
        };
        jobs.push(new.record(spec, state.config.max_attempts));
    }
    let view = insert(&state, batch, &jobs).await?;
    let mut resp = (StatusCode::ACCEPTED, Json(&view)).into_response();
    if let Ok(v) = HeaderValue::from_str(&view.links.self_) {
        resp.headers_mut().insert(header::LOCATION, v);
    }
    Ok(resp)
}

/// The tenant's batch.
async fn find_batch(state: &AppState, tenant: &str, id: &str) -> ApiResult<BatchRecord> {
    state
        .repo
        .batch(tenant, id)
        .await?
        .ok_or_else(|| ApiError::NotFound { what: "batch", id: id.to_string() })
}

/// An item's error, naming the item.
fn item_error(i: usize, e: ApiError) -> ApiError {
    match e {
        ApiError::NotFound { what, id } => ApiError::ItemNotFound { item: i, what, id },
        ApiError::InvalidParams(m) => ApiError::InvalidParams(format!("items[{i}]: {m}")),
        ApiError::JobTooLarge { detail, estimate } => {
            ApiError::JobTooLarge { detail: format!("items[{i}]: {detail}"), estimate }
        }
        other => other,
    }
}

/// Record the batch and its jobs under the queue bounds (or find the one its key made).
/// The view of the new batch is made from what was recorded; the one of an existing batch is read.
async fn insert(state: &AppState, batch: BatchRecord, jobs: &[JobRecord]) -> ApiResult<BatchView> {
    let limits = QueueLimits {
        max_queued: state.config.max_queued_jobs,
        max_queued_per_tenant: state.config.max_queued_jobs_per_tenant,
    };
    let items = batch.items;
    match state.repo.insert_batch(&batch, jobs, limits).await? {
        BatchInserted::Created => {
            tracing::info!(batch = %batch.id, items, "batch queued");
            state.job_notify.notify_waiters();
            state.job_notify.notify_one();
            Ok(BatchView::of(&batch, jobs))
        }
        BatchInserted::Existing(b) if b.request_hash == batch.request_hash => {
            BatchView::load(state, &b.tenant, &b.id)
                .await?
                .ok_or_else(|| ApiError::Internal("a recorded batch is not found".into()))
        }
        BatchInserted::Existing(_) => {
            Err(ApiError::Conflict("this Idempotency-Key was used with another request body".into()))
        }
        BatchInserted::QueueFull => {
            Err(ApiError::BatchNoRoom { items, key: "max_queued_jobs", limit: state.config.max_queued_jobs })
        }
        BatchInserted::TenantQuota => Err(ApiError::BatchNoRoom {
            items,
            key: "max_queued_jobs_per_tenant",
            limit: state.config.max_queued_jobs_per_tenant,
        }),
    }
}

/// List batches.
#[utoipa::path(get, path = "/v1/batches", operation_id = "list_batches", tag = "batches", params(BatchQuery),
    responses(
        (status = 200, description = "A page of the tenant's batches, newest first (counts per state; no times or job ids)", body = BatchList),
        (status = 400, description = "Bad paging", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn list(
    State(state): State<AppState>,
    tenant: Tenant,
    query: Result<Query<BatchQuery>, axum::extract::rejection::QueryRejection>,
) -> ApiResult<Json<BatchList>> {
    let Query(q) = query.map_err(|e| ApiError::InvalidRequest(e.body_text()))?;
    let limit = page_limit(q.limit)?;
    let found = state.repo.batches(&tenant.0, q.cursor.as_deref(), limit + 1).await?;
    let (page, next_cursor) = page(found, limit, |b| (b.created_ms, b.id.as_str()));
    let mut batches = Vec::with_capacity(page.len());
    for b in &page {
        let counts = BatchCounts::of(&state.repo.batch_counts(&b.id).await?);
        batches.push(BatchView::head(b, counts));
    }
    Ok(Json(BatchList { batches, next_cursor }))
}

/// Read a batch.
#[utoipa::path(get, path = "/v1/batches/{id}", operation_id = "get_batch", tag = "batches",
    params(("id" = String, Path, description = "Batch id")),
    responses(
        (status = 200, description = "The batch: counts per state, progress, ETA, its jobs", body = BatchView),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such batch for this tenant", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn get(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> ApiResult<Json<BatchView>> {
    BatchView::load(&state, &tenant.0, &id).await?.map(Json).ok_or(ApiError::NotFound { what: "batch", id })
}

/// Cancel a batch.
///
/// Every item not yet ended is cancelled: queued ones at once, running ones within one MRF cycle.
/// Ended items keep their results.
#[utoipa::path(post, path = "/v1/batches/{id}/cancel", operation_id = "cancel_batch", tag = "batches",
    params(("id" = String, Path, description = "Batch id")),
    responses(
        (status = 202, description = "Cancelled, or cancellation requested", body = BatchView),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such batch for this tenant", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "Every item has already ended", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "A body that is not `application/json`", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn cancel(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
    headers: HeaderMap,
) -> ApiResult<(StatusCode, Json<BatchView>)> {
    no_body_or_json(&headers)?;
    let batch = find_batch(&state, &tenant.0, &id).await?;
    let jobs = state.repo.batch_jobs(&batch.id).await?;
    if jobs.iter().all(|j| j.state.is_terminal()) {
        return Err(ApiError::Conflict(format!("every item of batch '{id}' has already ended")));
    }
    for j in jobs.iter().filter(|j| !j.state.is_terminal()) {
        state.repo.request_cancel(&tenant.0, &j.id, now_ms()).await?;
        state.job_cache.invalidate(&j.id);
        if let Ok(m) = state.cancels.lock() {
            if let Some(flag) = m.get(&j.id) {
                flag.store(true, Ordering::Relaxed);
            }
        }
    }
    // Only queued items: the batch may have ended now (running ones end through their workers).
    crate::service::jobs::callback::after_batch_job_end(&state, &tenant.0, &batch.id).await;
    let jobs = state.repo.batch_jobs(&batch.id).await?;
    Ok((StatusCode::ACCEPTED, Json(BatchView::of(&batch, &jobs))))
}

/// A batch's report.
///
/// One row per item: job id, label, state, error code, node count, irregular elements before and
/// after repair, Jacobian ratio min and mean, scaled Jacobian min, Dice and Hausdorff distance when
/// the item had a mask, run seconds. CSV (default; empty cells for what an item does not have) or
/// JSON, which adds a summary: means over the succeeded items and the worst item of each figure.
#[utoipa::path(get, path = "/v1/batches/{id}/report", operation_id = "batch_report", tag = "batches",
    params(("id" = String, Path, description = "Batch id"), ReportQuery),
    responses(
        (status = 200, description = "The report: `text/csv` (the default), or `application/json` with `?format=json`",
         content((String = "text/csv"), (BatchReport = "application/json"))),
        (status = 400, description = "Unknown format", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such batch for this tenant", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn report(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
    query: Result<Query<ReportQuery>, axum::extract::rejection::QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = query.map_err(|e| ApiError::InvalidRequest(e.body_text()))?;
    let batch = find_batch(&state, &tenant.0, &id).await?;
    let jobs = state.repo.batch_jobs(&batch.id).await?;
    let nodes = state.repo.atlas(&tenant.0, &batch.spec.atlas_id).await?.map(|a| a.info.nodes as u64);
    let report = BatchReport::of(BatchView::of(&batch, &jobs), &jobs, nodes);
    Ok(match q.format.unwrap_or(ReportFormat::Csv) {
        ReportFormat::Json => Json(report).into_response(),
        ReportFormat::Csv => {
            let mut resp = report.to_csv().into_response();
            resp.headers_mut()
                .insert(header::CONTENT_TYPE, HeaderValue::from_static("text/csv; charset=utf-8"));
            let name = format!("attachment; filename=\"{}.csv\"", batch.id);
            if let Ok(v) = HeaderValue::from_str(&name) {
                resp.headers_mut().insert(header::CONTENT_DISPOSITION, v);
            }
            resp
        }
    })
}
