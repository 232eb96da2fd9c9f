//! Request bodies streamed to disk with a byte limit and a running SHA-256, so an upload never
//! sits in memory and an over-limit body stops as soon as it crosses the limit.

use std::path::{Path, PathBuf};

use axum::body::Body;
use futures_util::StreamExt;
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;

use super::auth::hex;
use super::error::{ApiError, ApiResult};

/// A body written to a file.
#[derive(Debug)]
pub struct Spooled {
    /// Where it is.
    pub path: PathBuf,
    /// Its length.
    pub bytes: u64,
    /// Hex SHA-256.
    pub sha256: String,
}

/// A scratch folder removed when dropped.
pub struct ScratchDir(pub PathBuf);

impl ScratchDir {
    /// A new folder under `root`.
    pub fn new(root: &Path) -> ApiResult<Self> {
        let p = root.join(uuid::Uuid::new_v4().simple().to_string());
        std::fs::create_dir_all(&p).map_err(|e| ApiError::Internal(format!("{}: {e}", p.display())))?;
        Ok(Self(p))
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Running total across the parts of one request.
pub struct Budget {
    /// Bytes allowed in all.
    pub limit: u64,
    /// Bytes taken so far.
    pub used: u64,
}

/// Write a stream of chunks to `path`, counting against `budget`.
pub async fn spool<S, E>(mut stream: S, path: &Path, budget: &mut Budget) -> ApiResult<Spooled>
where
    S: futures_util::Stream<Item = Result<bytes::Bytes, E>> + Unpin,
    E: std::error::Error + 'static,
{
    let mut file = tokio::fs::File::create(path).await.map_err(|e| ApiError::Internal(e.to_string()))?;
    let mut hasher = Sha256::new();
    let mut bytes = 0u64;
    while let Some(chunk) = stream.next().await {
        let chunk = chunk.map_err(|e| body_error(&e, budget.limit))?;
        bytes += chunk.len() as u64;
        budget.used += chunk.len() as u64;
        if budget.used > budget.limit {
            drain(&mut stream).await;
            return Err(ApiError::BodyTooLarge { limit: budget.limit });
        }
        hasher.update(&chunk);
        file.write_all(&chunk).await.map_err(|e| ApiError::Internal(e.to_string()))?;
    }
    file.flush().await.map_err(|e| ApiError::Internal(e.to_string()))?;
    Ok(Spooled { path: path.to_path_buf(), bytes, sha256: hex(&hasher.finalize()) })
}

/// The error for a request body that failed while being read: its deadline or stall timeout
/// (408), the length limit (413), or a broken body (400). The cause is found in the error chain
/// (axum and multer wrap the body's own error).
pub fn body_error(e: &(dyn std::error::Error + 'static), limit: u64) -> ApiError {
    let mut cause = Some(e);
    while let Some(c) = cause {
        if c.is::<tower_http::timeout::TimeoutError>() {
            return ApiError::BodyTimeout;
        }
        if c.is::<http_body_util::LengthLimitError>() {
            return ApiError::BodyTooLarge { limit };
        }
        cause = c.source();
    }
    ApiError::InvalidRequest(format!("the request body could not be read: {e}"))
}

/// Write a whole body to `path` under `limit` bytes.
pub async fn spool_body(body: Body, path: &Path, limit: u64) -> ApiResult<Spooled> {
    let mut budget = Budget { limit, used: 0 };
    spool(body.into_data_stream(), path, &mut budget).await
}

/// Bytes of an over-limit body read and dropped before answering 413.
pub const DRAIN_BYTES: u64 = 32 << 20;

/// Reject early when `Content-Length` exceeds the limit by more than [`DRAIN_BYTES`] (smaller
/// excesses are read, dropped and answered 413 once the client has sent them).
pub fn check_content_length(headers: &axum::http::HeaderMap, limit: u64) -> ApiResult<()> {
    let len = headers
        .get(axum::http::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    match len {
        Some(n) if n > limit.saturating_add(DRAIN_BYTES) => Err(ApiError::BodyTooLarge { limit }),
        _ => Ok(()),
    }
}

/// The media type of a request, lower-cased, without parameters.
pub fn media_type(headers: &axum::http::HeaderMap) -> String {
    headers
        .get(axum::http::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase()
}

/// Read (and drop) up to [`DRAIN_BYTES`] more of an over-limit body, so that a client still
/// sending it gets the 413 instead of a reset connection; a grossly oversized body is cut off.
async fn drain<S, E>(stream: &mut S)
where
    S: futures_util::Stream<Item = Result<bytes::Bytes, E>> + Unpin,
{
    let mut drained = 0u64;
    while drained < DRAIN_BYTES {
        match stream.next().await {
            Some(Ok(c)) => drained += c.len() as u64,
            _ => break,
        }
    }
}

/// Read a small body (JSON) into memory under `limit` bytes; an over-limit body is drained like an
/// upload so the client reads the 413.
pub async fn read_small(body: Body, limit: u64) -> ApiResult<bytes::Bytes> {
    let mut stream = body.into_data_stream();
    let mut out = bytes::BytesMut::new();
    while let Some(chunk) = stream.next().await {
        let chunk = chunk.map_err(|e| body_error(&e, limit))?;
        if out.len() as u64 + chunk.len() as u64 > limit {
            drain(&mut stream).await;
            return Err(ApiError::BodyTooLarge { limit });
        }
        out.extend_from_slice(&chunk);
    }
    Ok(out.freeze())
}
