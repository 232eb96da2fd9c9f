//! `POST /v1/volumes/retrieve`: fetch a series from a configured peer by WADO-RS (PS3.18 10.4,
//! `GET {dicomweb_url}/studies/{study}/series/{series}` as `multipart/related;
//! type="application/dicom"`) or, for a peer without DICOMweb, by C-GET
//! ([`crate::service::pacs::cget`]); each instance spooled to disk under the upload limits, then
//! made into volumes like an upload (201 `{"volumes": […]}`). Only peers of `[[dicom.peers]]` can
//! be named, so a request never chooses where the service connects.

use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::Json;
use futures_util::StreamExt;
use serde::Deserialize;
use utoipa::ToSchema;

use super::volumes::{blocking, check_room, store_volume, VolumeList};
use crate::io::dicom::identity::is_valid_uid;
use crate::service::auth::Tenant;
use crate::service::error::{ApiError, ApiResult, Problem};
use crate::service::ingest;
use crate::service::pacs::cget::{c_get, CGetError};
use crate::service::upload::{spool, Budget, ScratchDir, Spooled};
use crate::service::AppState;

/// How long a retrieval may take, whole.
pub const RETRIEVE_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(600);

/// What to fetch.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RetrieveRequest {
    /// A `[[dicom.peers]]` name.
    #[schema(min_length = 1)]
    pub peer: String,
    /// StudyInstanceUID.
    #[schema(min_length = 1, max_length = 64, pattern = r"^[0-9]+(\.[0-9]+)*$")]
    pub study_instance_uid: String,
    /// SeriesInstanceUID.
    #[schema(min_length = 1, max_length = 64, pattern = r"^[0-9]+(\.[0-9]+)*$")]
    pub series_instance_uid: String,
}

/// Fetch a series from a PACS.
///
/// The series is retrieved from the named peer by WADO-RS (when it has a `dicomweb_url`) or else by
/// C-GET, and stored as volumes (one per series, as an upload).
#[utoipa::path(post, path = "/v1/volumes/retrieve", operation_id = "retrieve_volume", tag = "volumes",
    request_body(content = RetrieveRequest, content_type = "application/json"),
    responses(
        (status = 201, description = "Stored", body = VolumeList),
        (status = 400, description = "Malformed request, or a UID that is not one", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such peer, or the peer has no such series", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "The series is over `max_body_bytes`", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not a JSON body", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Not a valid series (`invalid_dicom`, `too_many_voxels`)", body = Problem, content_type = "application/problem+json"),
        (status = 502, description = "The peer failed or answered something else than DICOM", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn retrieve(
    State(state): State<AppState>,
    tenant: Tenant,
    headers: HeaderMap,
    body: axum::body::Body,
) -> ApiResult<(StatusCode, Json<VolumeList>)> {
    let body = super::jobs::read_json_body(&headers, body).await?;
    let req: RetrieveRequest = serde_json::from_slice(&body)
        .map_err(|e| ApiError::InvalidRequest(format!("retrieve request: {e}")))?;
    for uid in [&req.study_instance_uid, &req.series_instance_uid] {
        if !is_valid_uid(uid) {
            return Err(ApiError::InvalidRequest(format!("'{uid}' is not a DICOM UID")));
        }
    }
    let peer = state
        .intake
        .config
        .peer(&req.peer)
        .ok_or_else(|| ApiError::NotFound { what: "peer", id: req.peer.clone() })?;
    check_room(&state, &tenant).await?;
    let scratch = ScratchDir::new(&state.blobs.scratch())?;
    let limit = state.config.max_body_bytes;
    let upload = match (&peer.dicomweb_url, &peer.ae_title, &peer.host, peer.port) {
        (Some(base), ..) => {
            let url = format!(
                "{}/studies/{}/series/{}",
                base.trim_end_matches('/'),
                req.study_instance_uid,
                req.series_instance_uid
            );
            fetch(&url, &scratch, limit).await?
        }
        (None, Some(ae), Some(host), Some(port)) => {
            let dir = scratch.0.join("parts");
            tokio::fs::create_dir_all(&dir).await.map_err(|e| ApiError::Internal(e.to_string()))?;
            let ours = state.intake.config.ae_title.as_str();
            let (n, bytes) = c_get(
                &peer.name,
                (ours, ae),
                (host, port),
                &req.study_instance_uid,
                &req.series_instance_uid,
                &dir,
                limit,
            )
            .await
            .map_err(|e| match e {
                CGetError::TooLarge { limit } => ApiError::BodyTooLarge { limit },
                other => ApiError::BadGateway(other.to_string()),
            })?;
            if n == 0 {
                return Err(ApiError::NotFound { what: "series", id: req.series_instance_uid.clone() });
            }
            let _ = bytes;
            blocking(move || crate::service::pacs::completion::series_digest(&dir)).await?
        }
        _ => {
            return Err(ApiError::InvalidRequest(format!(
                "peer '{}' has neither DICOMweb nor DIMSE",
                req.peer
            )))
        }
    };
    let (limits, budget, dir, out) =
        (state.limits(), state.ingest_budget.clone(), scratch.0.join("parts"), scratch.0.clone());
    let items = blocking(move || ingest::dicom(&dir, &out, &limits, &budget)).await?;
    let mut volumes = Vec::with_capacity(items.len());
    for item in items {
        volumes.push(store_volume(&state, &tenant, item, &upload).await?);
    }
    tracing::info!(peer = %req.peer, count = volumes.len(), bytes = upload.bytes, "series retrieved");
    Ok((StatusCode::CREATED, Json(VolumeList { volumes })))
}

fn peer_error(url: &str, what: impl std::fmt::Display) -> ApiError {
    ApiError::BadGateway(format!("WADO-RS {url}: {what}"))
}

/// Fetch the multipart answer into `scratch/parts`, one file per part.
async fn fetch(url: &str, scratch: &ScratchDir, limit: u64) -> ApiResult<Spooled> {
    crate::service::jobs::callback_tls::install_crypto_provider();
    let client =
        reqwest::Client::builder().timeout(RETRIEVE_TIMEOUT).build().map_err(|e| peer_error(url, e))?;
    let r = client
        .get(url)
        .header("accept", "multipart/related; type=\"application/dicom\"")
        .send()
        .await
        .map_err(|e| peer_error(url, e))?;
    if r.status() == reqwest::StatusCode::NOT_FOUND {
        return Err(ApiError::NotFound {
            what: "series",
            id: url.rsplit('/').next().unwrap_or("").to_string(),
        });
    }
    if !r.status().is_success() {
        return Err(peer_error(url, format!("HTTP {}", r.status())));
    }
    let content_type =
        r.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
    let m: mime::Mime =
        content_type.parse().map_err(|_| peer_error(url, format!("content type '{content_type}'")))?;
    let boundary = m
        .get_param(mime::BOUNDARY)
        .filter(|_| m.type_() == mime::MULTIPART)
        .ok_or_else(|| peer_error(url, format!("not a multipart answer ('{content_type}')")))?
        .to_string();
    let dir = scratch.0.join("parts");
    tokio::fs::create_dir_all(&dir).await.map_err(|e| ApiError::Internal(e.to_string()))?;
    let mut parts = multer::Multipart::new(r.bytes_stream(), boundary);
    let mut budget = Budget { limit, used: 0 };
    let mut n = 0usize;
    let mut digests = Vec::new();
    while let Some(field) = parts.next_field().await.map_err(|e| peer_error(url, e))? {
        let path = dir.join(format!("part-{n:06}.dcm"));
        let sp = spool(field.map(|c| c.map_err(std::io::Error::other)), &path, &mut budget).await?;
        digests.push(sp.sha256);
        n += 1;
    }
    if n == 0 {
        return Err(ApiError::NotFound {
            what: "series",
            id: url.rsplit('/').next().unwrap_or("").to_string(),
        });
    }
    use sha2::Digest;
    let sha256 = crate::service::auth::hex(&sha2::Sha256::digest(digests.join("").as_bytes()));
    Ok(Spooled { path: dir, bytes: budget.used, sha256 })
}
