//! `/v1/volumes`: upload (NIfTI, a zip of DICOM, or multipart parts), read, delete.

use axum::extract::{Multipart, Path, State};
use axum::http::StatusCode;
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use crate::service::auth::Tenant;
use crate::service::error::{ApiError, ApiResult, Problem};
use crate::service::ingest::{self, Ingested};
use crate::service::openapi::Binary;
use crate::service::store::{now_ms, rfc3339, Stored, VolumeInfo, VolumeRecord};
use crate::service::upload::{
    check_content_length, media_type, spool, spool_body, Budget, ScratchDir, Spooled,
};
use crate::service::AppState;
use crate::volume::matrix4_rows;

/// The volumes one upload made (one per DICOM series found; one for a NIfTI).
#[derive(Debug, Serialize, ToSchema)]
pub struct VolumeList {
    /// The stored volumes.
    pub volumes: Vec<VolumeInfo>,
}

/// A multipart upload: one or more `file` parts (DICOM instances, or one NIfTI).
#[derive(ToSchema, serde::Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
pub struct VolumeForm {
    /// A DICOM instance or a NIfTI file (repeat the part for each DICOM file).
    #[schema(value_type = String, format = Binary, content_media_type = "application/octet-stream")]
    file: Vec<u8>,
}

const ACCEPTED: &str =
    "application/octet-stream or application/gzip (NIfTI), application/zip (DICOM files), \
     or multipart/form-data with 'file' parts";

/// Upload a volume.
///
/// The body is a NIfTI file (`.nii`, `.nii.gz`), a zip of DICOM files, or `multipart/form-data`
/// with one or more `file` parts. The body is streamed to disk, then checked and decoded; one
/// volume is stored per DICOM series found.
#[utoipa::path(post, path = "/v1/volumes", operation_id = "upload_volume", tag = "volumes",
    request_body(description = "A NIfTI file (`application/octet-stream` or `application/gzip`), one DICOM file \
        (`application/dicom`), a zip of DICOM files (`application/zip`), or `multipart/form-data` with `file` parts; \
        at most `max_body_bytes` (default 4 GiB)",
        content(
            (inline(Binary) = "application/octet-stream"), (inline(Binary) = "application/gzip"),
            (inline(Binary) = "application/dicom"), (inline(Binary) = "application/zip"),
            (inline(VolumeForm) = "multipart/form-data"))),
    responses(
        (status = 201, description = "Stored", body = VolumeList),
        (status = 400, description = "Malformed request", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Body or decompressed size over the limit (`body_too_large`, `decompressed_too_large`), or the tenant's stored bytes would pass `max_stored_bytes_per_tenant` (`storage_quota`)", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Unsupported content type", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "Not a valid image (`invalid_nifti`, `invalid_dicom`, `too_many_voxels`, `unsafe_zip_entry`)", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn upload(
    State(state): State<AppState>,
    tenant: Tenant,
    request: axum::extract::Request,
) -> ApiResult<(StatusCode, Json<VolumeList>)> {
    let headers = request.headers().clone();
    let limit = state.config.max_body_bytes;
    check_content_length(&headers, limit)?;
    check_room(&state, &tenant).await?;
    let scratch = ScratchDir::new(&state.blobs.scratch())?;
    let mt = media_type(&headers);
    let limits = state.limits();
    let budget = state.ingest_budget.clone();
    let (ingested, upload) = match mt.as_str() {
        "application/octet-stream" | "application/gzip" | "application/x-gzip" | "application/dicom" => {
            let up = spool_body(request.into_body(), &scratch.0.join("upload"), limit).await?;
            let path = up.path.clone();
            let out = scratch.0.clone();
            let items = blocking(move || {
                if ingest::sniff_nifti(&path) {
                    Ok(vec![ingest::nifti(&path, &limits)?])
                } else if ingest::sniff_zip(&path) {
                    Err(ApiError::UnsupportedMediaType {
                        got: "a zip archive".into(),
                        expected: "application/zip for a zip",
                    })
                } else {
                    let dir = out.join("dicom");
                    std::fs::create_dir_all(&dir).map_err(|e| ApiError::Internal(e.to_string()))?;
                    std::fs::rename(&path, dir.join("file.dcm"))
                        .map_err(|e| ApiError::Internal(e.to_string()))?;
                    ingest::dicom(&dir, &out, &limits, &budget)
                }
            })
            .await?;
            (items, up)
        }
        "application/zip" | "application/x-zip-compressed" => {
            let up = spool_body(request.into_body(), &scratch.0.join("upload.zip"), limit).await?;
            let (path, out) = (up.path.clone(), scratch.0.clone());
            let items = blocking(move || {
                ingest::check_zip(&path, &limits)?;
                ingest::dicom(&path, &out, &limits, &budget)
            })
            .await?;
            (items, up)
        }
        "multipart/form-data" => {
            let mp = multipart(request).await?;
            multipart_upload(mp, &scratch, limit, limits, budget).await?
        }
        other => {
            return Err(ApiError::UnsupportedMediaType {
                got: if other.is_empty() { "(none)".into() } else { other.to_string() },
                expected: ACCEPTED,
            })
        }
    };
    let mut volumes: Vec<VolumeInfo> = Vec::with_capacity(ingested.len());
    for item in ingested {
        match store_volume(&state, &tenant, item, &upload).await {
            Ok(v) => volumes.push(v),
            Err(e) => {
                // One upload is stored whole or not at all: the series stored before this one go too.
                for v in &volumes {
                    state.repo.delete_volume(&tenant.0, &v.id).await?;
                    state.blobs.delete_prefix(&format!("volumes/{}", v.id)).await?;
                }
                return Err(e);
            }
        }
    }
    tracing::info!(count = volumes.len(), bytes = upload.bytes, "volumes stored");
    Ok((StatusCode::CREATED, Json(VolumeList { volumes })))
}

/// The multipart reader of a request (the route disables axum's default body limit; ours counts).
pub async fn multipart(request: axum::extract::Request) -> ApiResult<Multipart> {
    use axum::extract::FromRequest;
    Multipart::from_request(request, &()).await.map_err(|e| ApiError::InvalidRequest(e.body_text()))
}

async fn multipart_upload(
    mut mp: Multipart,
    scratch: &ScratchDir,
    limit: u64,
    limits: ingest::Limits,
    memory: crate::service::budget::MemoryBudget,
) -> ApiResult<(Vec<Ingested>, Spooled)> {
    let dir = scratch.0.join("parts");
    tokio::fs::create_dir_all(&dir).await.map_err(|e| ApiError::Internal(e.to_string()))?;
    let mut budget = Budget { limit, used: 0 };
    let mut parts = Vec::new();
    let mut hasher_input = Vec::new();
    while let Some(field) = mp.next_field().await.map_err(multipart_error(limit))? {
        if field.name() != Some("file") {
            return Err(ApiError::InvalidRequest(format!(
                "unexpected multipart part '{}': send the images as 'file' parts",
                field.name().unwrap_or("")
            )));
        }
        let path = dir.join(format!("part-{:06}", parts.len()));
        let sp = spool(field, &path, &mut budget).await?;
        hasher_input.push(sp.sha256.clone());
        parts.push(sp);
    }
    if parts.is_empty() {
        return Err(ApiError::InvalidRequest("the multipart body has no 'file' part".into()));
    }
    // One digest for the whole upload: SHA-256 of the parts' digests in order (one part: its own).
    let sha256 = if parts.len() == 1 {
        parts[0].sha256.clone()
    } else {
        use sha2::Digest;
        crate::service::auth::hex(&sha2::Sha256::digest(hasher_input.join("").as_bytes()))
    };
    let upload = Spooled { path: dir.clone(), bytes: budget.used, sha256 };
    let first = parts[0].path.clone();
    let single = parts.len() == 1;
    let out = scratch.0.clone();
    let items = blocking(move || {
        if single && ingest::sniff_nifti(&first) {
            Ok(vec![ingest::nifti(&first, &limits)?])
        } else if single && ingest::sniff_zip(&first) {
            ingest::check_zip(&first, &limits)?;
            ingest::dicom(&first, &out, &limits, &memory)
        } else {
            ingest::dicom(&dir, &out, &limits, &memory)
        }
    })
    .await?;
    Ok((items, upload))
}

pub(crate) fn multipart_error(limit: u64) -> impl Fn(axum::extract::multipart::MultipartError) -> ApiError {
    move |e| {
        let text = e.body_text();
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE || text.contains("length limit") {
            return ApiError::BodyTooLarge { limit };
        }
        match crate::service::upload::body_error(&e, limit) {
            ApiError::InvalidRequest(_) => {
                ApiError::InvalidRequest(format!("malformed multipart body: {text}"))
            }
            other => other,
        }
    }
}

/// Run blocking work (decoding) on the blocking pool.
pub async fn blocking<T: Send + 'static>(f: impl FnOnce() -> ApiResult<T> + Send + 'static) -> ApiResult<T> {
    tokio::task::spawn_blocking(move || std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)))
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))?
        .map_err(|_| ApiError::Internal("decoder panicked".into()))?
}

pub(crate) async fn store_volume(
    state: &AppState,
    tenant: &Tenant,
    item: Ingested,
    upload: &Spooled,
) -> ApiResult<VolumeInfo> {
    let id = format!("vol_{}", uuid::Uuid::new_v4().simple());
    let key = format!("volumes/{id}/image.nii{}", if item.gzip { ".gz" } else { "" });
    let stored_bytes = tokio::fs::metadata(&item.file).await.map(|m| m.len()).unwrap_or(0);
    state.blobs.put_file(&key, &item.file).await?;
    let g = &item.geometry;
    let info = VolumeInfo {
        id: id.clone(),
        shape: item.shape,
        spacing: g.spacing,
        affine_lps: matrix4_rows(&g.affine_lps()),
        modality: item.modality,
        series_instance_uid: item.series_instance_uid,
        format: item.format.into(),
        sha256: upload.sha256.clone(),
        bytes: upload.bytes,
        created_at: rfc3339(now_ms()),
    };
    let record = VolumeRecord { info: info.clone(), tenant: tenant.0.clone(), blob_key: key, stored_bytes };
    let quota = state.config.max_stored_bytes_per_tenant;
    if let Stored::OverQuota { used } = state.repo.insert_volume(&record, quota).await? {
        state.blobs.delete_prefix(&format!("volumes/{id}")).await?;
        return Err(ApiError::StorageQuota { used, need: stored_bytes, limit: quota });
    }
    Ok(info)
}

/// Refuse an upload before reading it when the tenant already stores its whole quota (the exact
/// check, with the upload's size, is made atomically with the row's insert).
pub async fn check_room(state: &AppState, tenant: &Tenant) -> ApiResult<()> {
    let quota = state.config.max_stored_bytes_per_tenant;
    let used = state.repo.stored_bytes(&tenant.0).await?;
    if used >= quota {
        return Err(ApiError::StorageQuota { used, need: 0, limit: quota });
    }
    Ok(())
}

/// Describe a volume.
#[utoipa::path(get, path = "/v1/volumes/{id}", operation_id = "get_volume", tag = "volumes",
    params(("id" = String, Path, description = "Volume id")),
    responses(
        (status = 200, description = "The volume", body = VolumeInfo),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such volume for this tenant", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn get(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> ApiResult<Json<VolumeInfo>> {
    let v = state.repo.volume(&tenant.0, &id).await?.ok_or(ApiError::NotFound { what: "volume", id })?;
    Ok(Json(v.info))
}

/// Delete a volume.
///
/// Refused (409) while a queued or running job uses it.
#[utoipa::path(delete, path = "/v1/volumes/{id}", operation_id = "delete_volume", tag = "volumes",
    params(("id" = String, Path, description = "Volume id")),
    responses(
        (status = 204, description = "Deleted"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such volume for this tenant", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "A job uses the volume", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn delete(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    let v = state
        .repo
        .volume(&tenant.0, &id)
        .await?
        .ok_or_else(|| ApiError::NotFound { what: "volume", id: id.clone() })?;
    if state.repo.volume_in_use(&id).await? {
        return Err(ApiError::Conflict(format!("volume '{id}' is used by a queued or running job")));
    }
    state.repo.delete_volume(&tenant.0, &id).await?;
    state.blobs.delete_prefix(&format!("volumes/{}", v.info.id)).await?;
    Ok(StatusCode::NO_CONTENT)
}
