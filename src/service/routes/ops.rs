//! Operations: liveness, readiness, Prometheus metrics, the OpenAPI document.

use std::sync::atomic::Ordering;

use axum::extract::State;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use crate::service::auth::Tenant;
use crate::service::error::{ApiError, ApiResult, Problem};
use crate::service::AppState;

/// A health answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct Health {
    /// `ok`.
    pub status: String,
    /// Software version.
    pub version: String,
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", operation_id = "healthz", tag = "operations", security(()),
    responses((status = 200, description = "Alive", body = Health),
              (status = 500, description = "Never sent by a live process", body = Problem, content_type = "application/problem+json")))]
pub async fn healthz() -> Json<Health> {
    Json(Health { status: "ok".into(), version: env!("CARGO_PKG_VERSION").into() })
}

/// Readiness: the job store answers and the built-in atlas is in place.
#[utoipa::path(get, path = "/readyz", operation_id = "readyz", tag = "operations", security(()),
    responses((status = 200, description = "Ready", body = Health),
              (status = 503, description = "Not ready yet, or the store is unreachable", body = Problem, content_type = "application/problem+json")))]
pub async fn readyz(State(state): State<AppState>) -> ApiResult<Json<Health>> {
    if let Err(e) = state.repo.ping().await {
        // The cause (addresses, driver text) goes to the log only.
        tracing::warn!(error = %e, "readiness: job store unreachable");
        return Err(ApiError::Unavailable("the job store is unreachable".into()));
    }
    if !state.ready.load(Ordering::Relaxed) {
        return Err(ApiError::Unavailable("the built-in atlas is still being prepared".into()));
    }
    Ok(Json(Health { status: "ok".into(), version: env!("CARGO_PKG_VERSION").into() }))
}

/// Prometheus metrics: queue depth (in all and by priority), whether the batch window is open, jobs by state, job and stage durations, HTTP latency, resident
/// memory and the allocator's in-use and free bytes. A server with `metrics_listen` serves them
/// there (without a token) and answers 404 here.
#[utoipa::path(get, path = "/metrics", operation_id = "metrics", tag = "operations",
    responses((status = 200, description = "Prometheus text format", content_type = "text/plain", body = String),
              (status = 401, description = "With `require_auth` (or a non-loopback listen): missing or unknown token", body = Problem, content_type = "application/problem+json"),
              (status = 404, description = "The server serves `/metrics` on its separate `metrics_listen` address instead", body = Problem, content_type = "application/problem+json"),
              (status = 503, description = "The job store is unreachable", body = Problem, content_type = "application/problem+json")))]
pub async fn metrics(State(state): State<AppState>, _tenant: Tenant) -> ApiResult<Response> {
    render_metrics(&state).await
}

/// `/metrics` on the separate `metrics_listen` address: no token (the address is the boundary).
pub async fn metrics_open(State(state): State<AppState>) -> ApiResult<Response> {
    render_metrics(&state).await
}

async fn render_metrics(state: &AppState) -> ApiResult<Response> {
    let counts = state.repo.job_counts().await.map_err(|e| {
        tracing::warn!(error = %e, "metrics: job store unreachable");
        ApiError::Unavailable("the job store is unreachable".into())
    })?;
    for (s, n) in counts {
        metrics::gauge!("atlasmorph_jobs", "state" => s.as_str()).set(n as f64);
        if s == crate::service::store::JobState::Queued {
            metrics::gauge!("atlasmorph_queue_depth").set(n as f64);
        }
    }
    let by_priority = state.repo.queued_by_priority().await.map_err(|e| {
        tracing::warn!(error = %e, "metrics: job store unreachable");
        ApiError::Unavailable("the job store is unreachable".into())
    })?;
    for (p, n) in by_priority {
        let name = match p {
            crate::service::store::Priority::Interactive => "interactive",
            crate::service::store::Priority::Batch => "batch",
        };
        metrics::gauge!("atlasmorph_queue_depth_by_priority", "priority" => name).set(n as f64);
    }
    let window_open = state.config.batch_window.is_open(crate::service::store::now_ms());
    metrics::gauge!("atlasmorph_batch_window_open").set(if window_open { 1.0 } else { 0.0 });
    if let Some(rss) = crate::service::process_memory::resident_bytes() {
        metrics::gauge!("atlasmorph_process_resident_bytes").set(rss as f64);
    }
    if let Some(heap) = crate::service::process_memory::heap_figures() {
        metrics::gauge!("atlasmorph_heap_in_use_bytes").set(heap.in_use as f64);
        metrics::gauge!("atlasmorph_heap_free_bytes").set(heap.free as f64);
    }
    let mut resp = (StatusCode::OK, state.metrics.render()).into_response();
    resp.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"));
    Ok(resp)
}

/// This document.
#[utoipa::path(get, path = "/openapi.json", operation_id = "openapi", tag = "operations", security(()),
    responses((status = 200, description = "OpenAPI 3.1 document", body = Object),
              (status = 500, description = "Never sent", body = Problem, content_type = "application/problem+json")))]
pub async fn openapi() -> Response {
    let mut resp = crate::service::openapi::document_json().into_response();
    resp.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("application/json"));
    resp
}
