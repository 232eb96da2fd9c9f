//! The HTTP routes, one file per resource, and the router that wires them with their layers.

pub mod atlases;
pub mod batch_report;
pub mod batches;
pub mod dicomweb;
pub mod edge;
pub mod job_request;
pub mod jobs;
pub mod ops;
pub mod paging;
pub mod results;
pub mod retrieve;
pub mod series;
pub mod volumes;

use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, MatchedPath, Request};
use axum::middleware::Next;
use axum::response::Response;
use axum::routing::{get, post};
use axum::Router;
use tower_http::catch_panic::CatchPanicLayer;
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::trace::TraceLayer;

use super::error::ApiError;
use super::AppState;

/// The application router.
pub fn router(state: AppState) -> Router {
    let body_stall = Duration::from_secs(state.config.body_stall_timeout_seconds);
    let body_deadline = Duration::from_secs(state.config.body_deadline_seconds);
    let uploads = Router::new()
        .route("/v1/volumes", post(volumes::upload))
        .route("/v1/atlases", post(atlases::upload).get(atlases::list))
        .route("/dicomweb/studies", post(dicomweb::store))
        .route("/dicomweb/studies/{study}", post(dicomweb::store_study))
        .layer(DefaultBodyLimit::disable());
    let api = Router::new()
        .route("/v1/volumes/{id}", get(volumes::get).delete(volumes::delete))
        .route("/v1/atlases/{id}", get(atlases::get))
        .route("/v1/jobs", post(jobs::create).get(jobs::list))
        .route("/v1/jobs/{id}", get(jobs::get))
        .route("/v1/jobs/{id}/cancel", post(jobs::cancel))
        .route("/v1/jobs/{id}/retry", post(jobs::retry))
        .route("/v1/batches", post(batches::create).get(batches::list))
        .route("/v1/batches/{id}", get(batches::get))
        .route("/v1/batches/{id}/cancel", post(batches::cancel))
        .route("/v1/batches/{id}/report", get(batches::report))
        .route("/v1/dicom/series", get(series::list))
        .route("/v1/volumes/retrieve", post(retrieve::retrieve))
        .route("/v1/jobs/{id}/events", get(jobs::events))
        .route("/v1/jobs/{id}/mesh", get(results::mesh))
        .route("/v1/jobs/{id}/quality", get(results::quality))
        .route("/v1/jobs/{id}/registration", get(results::registration))
        .route("/v1/jobs/{id}/overlap", get(results::overlap))
        .route("/v1/jobs/{id}/displacement", get(results::displacement))
        .route("/v1/jobs/{id}/warped-atlas", get(results::warped_atlas))
        .route("/v1/jobs/{id}/preview.png", get(results::preview))
        .route("/v1/jobs/{id}/fe-model", get(results::fe_model))
        .route("/v1/jobs/{id}/simulation", get(results::simulation))
        .route("/healthz", get(ops::healthz))
        .route("/readyz", get(ops::readyz))
        .route("/openapi.json", get(ops::openapi));
    // With `metrics_listen`, /metrics is served there alone ([`metrics_router`]), not here.
    let api =
        if state.config.metrics_listen.is_empty() { api.route("/metrics", get(ops::metrics)) } else { api };
    let docs =
        utoipa_swagger_ui::SwaggerUi::new("/docs").url("/docs/openapi.json", super::openapi::document());
    Router::new()
        .merge(uploads)
        .merge(api)
        .merge(docs)
        .fallback(|| async { ApiError::NoRoute })
        .layer(axum::middleware::from_fn_with_state(state.clone(), edge::guard))
        .with_state(state)
        .layer(axum::middleware::from_fn(record_latency))
        .layer(CatchPanicLayer::custom(|_| {
            axum::response::IntoResponse::into_response(ApiError::Internal("handler panicked".into()))
        }))
        .layer(TraceLayer::new_for_http().make_span_with(|req: &Request| {
            // Method and path only: query strings and headers may carry identifiers.
            tracing::info_span!("http", method = %req.method(), path = %req.uri().path())
        }))
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
        .layer(tower_http::timeout::RequestBodyTimeoutLayer::new(body_stall))
        .layer(tower_http::timeout::RequestBodyDeadlineLayer::new(body_deadline))
}

/// The router of the separate `metrics_listen` address: `/metrics` without a token, nothing else
/// (404). On a loopback address the `Host` must name this machine, as on the API's.
pub fn metrics_router(state: AppState) -> Router {
    Router::new()
        .route("/metrics", get(ops::metrics_open))
        .fallback(|| async { ApiError::NoRoute })
        .layer(axum::middleware::from_fn_with_state(state.clone(), edge::metrics_guard))
        .with_state(state)
        .layer(CatchPanicLayer::custom(|_| {
            axum::response::IntoResponse::into_response(ApiError::Internal("handler panicked".into()))
        }))
}

/// HTTP latency per route template and status.
async fn record_latency(req: Request, next: Next) -> Response {
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|p| p.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let method = req.method().to_string();
    let t = Instant::now();
    let resp = next.run(req).await;
    metrics::histogram!("atlasmorph_http_request_duration_seconds",
        "method" => method, "route" => route, "status" => resp.status().as_u16().to_string())
    .record(t.elapsed().as_secs_f64());
    resp
}
