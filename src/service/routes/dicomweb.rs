//! DICOMweb STOW-RS (PS3.18 10.5): `POST /dicomweb/studies[/{study}]` with a
//! `multipart/related; type="application/dicom"` body, parsed as a stream (`multer`), each part
//! spooled to disk under the upload limits and taken in like a C-STORE instance
//! ([`crate::service::pacs::receive`]).
//!
//! Answers (`application/dicom+json`): 200 when every instance was stored (ReferencedSOPSequence
//! (0008,1199), one item per stored instance), 202 when some failed (their FailedSOPSequence
//! (0008,1198) items carry a FailureReason (0008,1197)), 409 when none was stored (an instance
//! of another study than `{study}`, a SOP class not taken in, ...). A body that is not multipart
//! (or not of `application/dicom` parts) is 415, a malformed one 400, one over `max_body_bytes` 413.

use axum::extract::{Path, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use futures_util::StreamExt;
use serde_json::{json, Value};

use crate::io::dicom::identity::is_valid_uid;
use crate::service::auth::Tenant;
use crate::service::error::{ApiError, ApiResult, Problem};
use crate::service::openapi::Binary;
use crate::service::pacs::receive::{receive, Expected, Refusal, Sender};
use crate::service::store::Via;
use crate::service::upload::{body_error, check_content_length, spool, Budget};
use crate::service::AppState;

/// The media type STOW-RS answers with.
pub const DICOM_JSON: &str = "application/dicom+json";

/// Store instances (STOW-RS).
///
/// Each part of the `multipart/related; type="application/dicom"` body is one DICOM instance
/// (Part 10). Instances are grouped by series; a series becomes a volume `series_quiet_seconds`
/// after its last instance, and a job when a `[[dicom.routes]]` rule matches
/// (`docs/dicom-conformance.md`).
#[utoipa::path(post, path = "/dicomweb/studies", operation_id = "stow_rs", tag = "dicomweb",
    request_body(description = "`multipart/related; type=\"application/dicom\"`, one Part 10 instance per part",
        content((inline(Binary) = "multipart/related"))),
    responses(
        (status = 200, description = "Every instance stored (`00081199`)", content_type = "application/dicom+json", body = Object),
        (status = 202, description = "Some stored, some failed (`00081198`)", content_type = "application/dicom+json", body = Object),
        (status = 400, description = "Malformed multipart body", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "No instance stored (`00081198`)", content_type = "application/dicom+json", body = Object),
        (status = 413, description = "Body over `max_body_bytes`", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not `multipart/related` of `application/dicom`", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn store(
    State(state): State<AppState>,
    tenant: Tenant,
    request: axum::extract::Request,
) -> ApiResult<Response> {
    store_into(state, tenant, None, request).await
}

/// Store instances of one study (STOW-RS).
///
/// As `POST /dicomweb/studies`; an instance of another study fails (FailureReason 0xA900).
#[utoipa::path(post, path = "/dicomweb/studies/{study}", operation_id = "stow_rs_study", tag = "dicomweb",
    params(("study" = String, Path, description = "StudyInstanceUID every instance must have")),
    request_body(description = "`multipart/related; type=\"application/dicom\"`, one Part 10 instance per part",
        content((inline(Binary) = "multipart/related"))),
    responses(
        (status = 200, description = "Every instance stored (`00081199`)", content_type = "application/dicom+json", body = Object),
        (status = 202, description = "Some stored, some failed (`00081198`)", content_type = "application/dicom+json", body = Object),
        (status = 400, description = "Malformed multipart body, or `{study}` is not a UID", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "No instance stored, e.g. all of another study (`00081198`)", content_type = "application/dicom+json", body = Object),
        (status = 413, description = "Body over `max_body_bytes`", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not `multipart/related` of `application/dicom`", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn store_study(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(study): Path<String>,
    request: axum::extract::Request,
) -> ApiResult<Response> {
    if !is_valid_uid(&study) {
        return Err(ApiError::InvalidRequest(format!("'{study}' is not a StudyInstanceUID")));
    }
    store_into(state, tenant, Some(study), request).await
}

/// The boundary of a `multipart/related` body of `application/dicom` parts.
fn boundary(headers: &HeaderMap) -> ApiResult<String> {
    let text = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("");
    let unsupported = || ApiError::UnsupportedMediaType {
        got: if text.is_empty() { "(none)".into() } else { text.chars().take(100).collect() },
        expected: "multipart/related; type=\"application/dicom\"",
    };
    let m: mime::Mime = text.parse().map_err(|_| unsupported())?;
    if m.type_() != mime::MULTIPART || m.subtype().as_str() != "related" {
        return Err(unsupported());
    }
    if let Some(t) = m.get_param("type") {
        if !t.as_str().eq_ignore_ascii_case("application/dicom") {
            return Err(unsupported());
        }
    }
    m.get_param(mime::BOUNDARY)
        .map(|b| b.to_string())
        .ok_or_else(|| ApiError::InvalidRequest("multipart/related without a boundary".into()))
}

/// One part's outcome.
enum Outcome {
    Stored { class: String, instance: String },
    Failed { class: Option<String>, instance: Option<String>, reason: u16 },
}

async fn store_into(
    state: AppState,
    tenant: Tenant,
    study: Option<String>,
    request: axum::extract::Request,
) -> ApiResult<Response> {
    let headers = request.headers().clone();
    let boundary = boundary(&headers)?;
    let limit = state.config.max_body_bytes;
    check_content_length(&headers, limit)?;
    crate::service::routes::volumes::check_room(&state, &tenant).await?;
    let sender = Sender { tenant: tenant.0.clone(), via: Via::Stow, calling_ae: None };
    let expected = Expected { sop_instance_uid: None, study_instance_uid: study };
    let stream = request.into_body().into_data_stream();
    let mut parts = multer::Multipart::new(stream, boundary);
    let mut budget = Budget { limit, used: 0 };
    let mut outcomes = Vec::new();
    while let Some(field) = parts.next_field().await.map_err(multipart_error(limit))? {
        let part_type = field.content_type().map(|m| m.essence_str().to_ascii_lowercase());
        if part_type.as_deref().is_some_and(|t| t != "application/dicom") {
            // Drain the part; it fails without UIDs (PS3.18: each part is application/dicom).
            let mut field = field;
            while let Some(chunk) = field.next().await {
                let chunk = chunk.map_err(multipart_error(limit))?;
                budget.used += chunk.len() as u64;
                if budget.used > limit {
                    return Err(ApiError::BodyTooLarge { limit });
                }
            }
            outcomes.push(Outcome::Failed {
                class: None,
                instance: None,
                reason: crate::service::pacs::receive::STATUS_CANNOT_UNDERSTAND,
            });
            continue;
        }
        let path = state.intake.spool.incoming();
        if let Err(e) = spool(field, &path, &mut budget).await {
            let _ = tokio::fs::remove_file(&path).await;
            return Err(e);
        }
        outcomes.push(match receive(&state.intake, state.repo.as_ref(), &sender, &path, &expected).await {
            Ok((r, _)) => Outcome::Stored { class: r.sop_class_uid, instance: r.sop_instance_uid },
            Err(e) => {
                tracing::info!(error = %e, reason = format!("{:#06X}", e.stow_reason()), "STOW-RS instance refused");
                failed(&path, e)
            }
        });
    }
    if outcomes.is_empty() {
        return Err(ApiError::InvalidRequest("the multipart body has no part".into()));
    }
    Ok(answer(&outcomes))
}

fn failed(_path: &std::path::Path, e: Refusal) -> Outcome {
    let (class, instance) = match &e {
        Refusal::SopClassNotSupported(c) => (Some(c.clone()), None),
        _ => (None, None),
    };
    Outcome::Failed { class, instance, reason: e.stow_reason() }
}

fn multipart_error(limit: u64) -> impl Fn(multer::Error) -> ApiError {
    move |e| match e {
        multer::Error::StreamReadFailed(inner) => body_error(inner.as_ref(), limit),
        other => ApiError::InvalidRequest(format!("malformed multipart/related body: {other}")),
    }
}

/// The dicom+json answer and its status.
fn answer(outcomes: &[Outcome]) -> Response {
    let uid = |u: &str| json!({"vr": "UI", "Value": [u]});
    let mut referenced = Vec::new();
    let mut failed = Vec::new();
    for o in outcomes {
        match o {
            Outcome::Stored { class, instance } => {
                referenced.push(json!({"00081150": uid(class), "00081155": uid(instance)}));
            }
            Outcome::Failed { class, instance, reason } => {
                let mut item = serde_json::Map::new();
                if let Some(c) = class {
                    item.insert("00081150".into(), uid(c));
                }
                if let Some(i) = instance {
                    item.insert("00081155".into(), uid(i));
                }
                item.insert("00081197".into(), json!({"vr": "US", "Value": [reason]}));
                failed.push(Value::Object(item));
            }
        }
    }
    let status = match (referenced.is_empty(), failed.is_empty()) {
        (false, true) => StatusCode::OK,
        (false, false) => StatusCode::ACCEPTED,
        _ => StatusCode::CONFLICT,
    };
    let mut body = serde_json::Map::new();
    if !referenced.is_empty() {
        body.insert("00081199".into(), json!({"vr": "SQ", "Value": referenced}));
    }
    if !failed.is_empty() {
        body.insert("00081198".into(), json!({"vr": "SQ", "Value": failed}));
    }
    (status, [(header::CONTENT_TYPE, DICOM_JSON)], Value::Object(body).to_string()).into_response()
}
