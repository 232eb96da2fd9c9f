//! The one table that maps every error a client can cause to a stable `code`, an HTTP status and a
//! sentence saying what to fix, sent as `application/problem+json` (RFC 9457). Internal causes are
//! logged, never sent.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use super::job_limits::JobCost;
use crate::io::dicom::DicomError;
use crate::io::nifti::NiftiError;

/// An error body (`application/problem+json`).
#[derive(Debug, Serialize, ToSchema)]
pub struct Problem {
    /// A URI naming the problem type: `/problems/{code}`.
    #[serde(rename = "type")]
    pub kind: String,
    /// A short title (the HTTP reason phrase).
    pub title: String,
    /// The HTTP status.
    pub status: u16,
    /// What went wrong and what to do about it.
    pub detail: String,
    /// The stable machine-readable code (e.g. `body_too_large`).
    pub code: String,
    /// The job's estimated cost, with `job_too_large` only.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(required = false, nullable = false)]
    pub estimate: Option<JobCost>,
}

/// Every error the API returns.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// No such resource for this tenant.
    #[error("no {what} with id '{id}'")]
    NotFound { what: &'static str, id: String },
    /// No such resource for one item of a batch.
    #[error("items[{item}]: no {what} with id '{id}'")]
    ItemNotFound { item: usize, what: &'static str, id: String },
    /// No route.
    #[error("no such route")]
    NoRoute,
    /// Missing or invalid API token.
    #[error("{0}")]
    Unauthorized(String),
    /// The request body is larger than allowed.
    #[error("the request body exceeds the limit of {limit} bytes")]
    BodyTooLarge { limit: u64 },
    /// A compressed input inflates beyond the limit.
    #[error("the upload decompresses to more than the limit of {limit} bytes")]
    DecompressedTooLarge { limit: u64 },
    /// Decoding the upload would need more memory than the whole ingest budget.
    #[error(
        "decoding this upload needs about {need} bytes of memory, more than the server's ingest budget \
         of {limit} bytes"
    )]
    TooLargeToDecode { need: u64, limit: u64 },
    /// An image with more voxels than allowed.
    #[error("the image has {voxels} voxels, more than the limit of {limit}")]
    TooManyVoxels { voxels: u64, limit: u64 },
    /// A mesh with more elements or nodes than allowed.
    #[error("the mesh has {count} {what}, more than the limit of {limit}")]
    MeshTooLarge { what: &'static str, count: u64, limit: u64 },
    /// A content type the route does not take.
    #[error("content type '{got}' is not accepted here; send {expected}")]
    UnsupportedMediaType { got: String, expected: &'static str },
    /// A NIfTI file that does not decode.
    #[error("invalid NIfTI: {0}")]
    InvalidNifti(String),
    /// DICOM input that does not decode or is not one image series.
    #[error("invalid DICOM: {0}")]
    InvalidDicom(String),
    /// A zip archive entry whose name would leave its folder.
    #[error("zip entry '{0}' has an unsafe path (absolute or with '..'); the archive was rejected")]
    UnsafeZipEntry(String),
    /// A mesh file that does not decode.
    #[error("invalid mesh: {0}")]
    InvalidMesh(String),
    /// A malformed request (JSON, multipart, query).
    #[error("{0}")]
    InvalidRequest(String),
    /// Registration parameters that do not validate.
    #[error("invalid parameters: {0}")]
    InvalidParams(String),
    /// A job whose estimated cost exceeds the per-job limits (sent with the estimate).
    #[error("{detail}")]
    JobTooLarge { detail: String, estimate: JobCost },
    /// A job's results asked for before it succeeded.
    #[error("job is {state}: results exist only once it has succeeded")]
    NotFinished { state: String },
    /// A result this job does not have.
    #[error("{0}")]
    NoSuchResult(String),
    /// A state conflict (cancel a finished job, delete a volume in use, reused idempotency key).
    #[error("{0}")]
    Conflict(String),
    /// The request body did not arrive within its deadline or stalled between chunks.
    #[error(
        "the request body did not arrive in time (limits: body_deadline_seconds in all, \
         body_stall_timeout_seconds between chunks); retry on a faster connection"
    )]
    BodyTimeout,
    /// The tenant already holds its limit of open event streams.
    #[error(
        "this tenant already has {limit} open job event streams (max_sse_streams_per_tenant); close \
         one, or poll GET /v1/jobs/{{id}}"
    )]
    TooManyStreams { limit: u64 },
    /// The tenant holds its quota of waiting jobs.
    #[error(
        "this tenant already has {limit} jobs waiting (max_queued_jobs_per_tenant = {limit}); retry once \
         some have started"
    )]
    TenantQuota { limit: u64, retry_after_s: u64 },
    /// Storing an upload would take the tenant past its quota of stored bytes.
    #[error(
        "this tenant stores {used} bytes of volumes and atlases; with this upload ({need} bytes) it would \
         pass max_stored_bytes_per_tenant = {limit}; delete volumes to make room"
    )]
    StorageQuota { used: u64, need: u64, limit: u64 },
    /// The tenant sent requests faster than its rate limit.
    #[error(
        "this tenant is over its request rate (tenant_requests_per_second = {per_second}, \
         tenant_request_burst = {burst}); retry after {retry_after_s} s"
    )]
    RateLimited { per_second: f64, burst: u64, retry_after_s: u64 },
    /// The queue is full.
    #[error("the job queue is full ({limit} jobs waiting); retry later")]
    QueueFull { limit: u64, retry_after_s: u64 },
    /// A batch's jobs do not all fit the bound on waiting jobs (nothing was queued).
    #[error(
        "a batch of {items} jobs does not fit with the jobs already waiting ({key} = {limit}); nothing \
         was queued: retry later or split the batch"
    )]
    BatchNoRoom { items: u64, key: &'static str, limit: u64 },
    /// A `Host` this loopback server does not answer for (DNS rebinding).
    #[error("this server does not answer for host '{0}'; use localhost or 127.0.0.1, or add the name to allowed_hosts")]
    UnknownHost(String),
    /// A browser request from another origin that would change something.
    #[error("requests from origin '{0}' are refused: only same-origin browser requests may change anything")]
    CrossOrigin(String),
    /// Not ready (starting up, store unreachable).
    #[error("{0}")]
    Unavailable(String),
    /// A configured peer (a PACS) failed or answered what it should not.
    #[error("{0}")]
    BadGateway(String),
    /// Anything else: logged, sent as a generic sentence.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ApiError {
    /// The stable code and HTTP status of each error.
    pub fn code_and_status(&self) -> (&'static str, StatusCode) {
        use ApiError::*;
        match self {
            NotFound { .. } | ItemNotFound { .. } => ("not_found", StatusCode::NOT_FOUND),
            NoRoute => ("no_route", StatusCode::NOT_FOUND),
            Unauthorized(_) => ("unauthorized", StatusCode::UNAUTHORIZED),
            BodyTooLarge { .. } => ("body_too_large", StatusCode::PAYLOAD_TOO_LARGE),
            DecompressedTooLarge { .. } => ("decompressed_too_large", StatusCode::PAYLOAD_TOO_LARGE),
            TooLargeToDecode { .. } => ("too_large_to_decode", StatusCode::PAYLOAD_TOO_LARGE),
            TooManyVoxels { .. } => ("too_many_voxels", StatusCode::UNPROCESSABLE_ENTITY),
            MeshTooLarge { .. } => ("mesh_too_large", StatusCode::UNPROCESSABLE_ENTITY),
            UnsupportedMediaType { .. } => ("unsupported_media_type", StatusCode::UNSUPPORTED_MEDIA_TYPE),
            InvalidNifti(_) => ("invalid_nifti", StatusCode::UNPROCESSABLE_ENTITY),
            InvalidDicom(_) => ("invalid_dicom", StatusCode::UNPROCESSABLE_ENTITY),
            UnsafeZipEntry(_) => ("unsafe_zip_entry", StatusCode::UNPROCESSABLE_ENTITY),
            InvalidMesh(_) => ("invalid_mesh", StatusCode::UNPROCESSABLE_ENTITY),
            InvalidRequest(_) => ("invalid_request", StatusCode::BAD_REQUEST),
            InvalidParams(_) => ("invalid_params", StatusCode::UNPROCESSABLE_ENTITY),
            JobTooLarge { .. } => ("job_too_large", StatusCode::UNPROCESSABLE_ENTITY),
            NotFinished { .. } => ("job_not_finished", StatusCode::CONFLICT),
            NoSuchResult(_) => ("no_such_result", StatusCode::NOT_FOUND),
            Conflict(_) => ("conflict", StatusCode::CONFLICT),
            BodyTimeout => ("body_timeout", StatusCode::REQUEST_TIMEOUT),
            TooManyStreams { .. } => ("too_many_streams", StatusCode::TOO_MANY_REQUESTS),
            QueueFull { .. } => ("queue_full", StatusCode::TOO_MANY_REQUESTS),
            BatchNoRoom { key: "max_queued_jobs_per_tenant", .. } => {
                ("tenant_quota", StatusCode::TOO_MANY_REQUESTS)
            }
            BatchNoRoom { .. } => ("queue_full", StatusCode::TOO_MANY_REQUESTS),
            TenantQuota { .. } => ("tenant_quota", StatusCode::TOO_MANY_REQUESTS),
            RateLimited { .. } => ("rate_limited", StatusCode::TOO_MANY_REQUESTS),
            StorageQuota { .. } => ("storage_quota", StatusCode::PAYLOAD_TOO_LARGE),
            UnknownHost(_) => ("unknown_host", StatusCode::MISDIRECTED_REQUEST),
            CrossOrigin(_) => ("cross_origin", StatusCode::FORBIDDEN),
            Unavailable(_) => ("unavailable", StatusCode::SERVICE_UNAVAILABLE),
            BadGateway(_) => ("peer_failed", StatusCode::BAD_GATEWAY),
            Internal(_) => ("internal", StatusCode::INTERNAL_SERVER_ERROR),
        }
    }

    /// The error for a NIfTI reader error on client input.
    pub fn nifti(e: NiftiError) -> Self {
        match e {
            NiftiError::File { error, .. } => Self::nifti(*error),
            NiftiError::DecompressedTooLarge { limit } => ApiError::DecompressedTooLarge { limit },
            NiftiError::TooLarge { dim, limit } => {
                ApiError::TooManyVoxels { voxels: dim.iter().map(|&d| d.max(0) as u64).product(), limit }
            }
            NiftiError::Io(e) => ApiError::Internal(e.to_string()),
            other => ApiError::InvalidNifti(other.to_string()),
        }
    }

    /// The error for a DICOM reader error on client input (file names are upload labels).
    pub fn dicom(e: DicomError) -> Self {
        match e {
            DicomError::ZipTooLarge { limit, .. } => ApiError::DecompressedTooLarge { limit },
            DicomError::TooLarge { voxels, limit, .. } => ApiError::TooManyVoxels { voxels, limit },
            other => ApiError::InvalidDicom(other.to_string()),
        }
    }
}

impl From<super::store::StoreError> for ApiError {
    fn from(e: super::store::StoreError) -> Self {
        ApiError::Internal(e.to_string())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let (code, status) = self.code_and_status();
        let detail = match &self {
            ApiError::Internal(cause) => {
                tracing::error!(%cause, "internal error");
                "an internal error occurred; it has been logged".to_string()
            }
            other => other.to_string(),
        };
        let body = Problem {
            kind: format!("/problems/{code}"),
            title: status.canonical_reason().unwrap_or("Error").to_string(),
            status: status.as_u16(),
            detail,
            code: code.to_string(),
            estimate: match &self {
                ApiError::JobTooLarge { estimate, .. } => Some(*estimate),
                _ => None,
            },
        };
        let mut resp = (status, axum::Json(body)).into_response();
        resp.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static("application/problem+json"));
        match &self {
            ApiError::QueueFull { retry_after_s, .. }
            | ApiError::TenantQuota { retry_after_s, .. }
            | ApiError::RateLimited { retry_after_s, .. } => {
                if let Ok(v) = HeaderValue::from_str(&retry_after_s.to_string()) {
                    resp.headers_mut().insert(header::RETRY_AFTER, v);
                }
            }
            ApiError::TooManyStreams { .. } => {
                resp.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
            }
            ApiError::BatchNoRoom { .. } => {
                resp.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from_static("60"));
            }
            // The rest of the body may still be on its way: the connection is not reused (a
            // client that sent the next request on it would see it closed under that request).
            ApiError::BodyTimeout | ApiError::BodyTooLarge { .. } => {
                resp.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
            }
            ApiError::Unauthorized(_) => {
                resp.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            _ => {}
        }
        resp
    }
}

/// Result of a handler.
pub type ApiResult<T> = Result<T, ApiError>;
