//! `/v1/dicom/series`: the series revisions received by C-STORE or STOW-RS, what each became.

use axum::extract::{Query, State};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use crate::service::auth::Tenant;
use crate::service::error::{ApiError, ApiResult, Problem};
use crate::service::store::{rfc3339, SeriesRecord, SeriesState, Via};
use crate::service::AppState;

/// Most revisions one listing returns.
pub const MAX_SERIES_LISTED: u32 = 500;

/// One received series revision (no patient attribute is shown).
#[derive(Debug, Serialize, ToSchema)]
pub struct SeriesView {
    /// `ser_…`.
    pub id: String,
    /// SeriesInstanceUID.
    pub series_instance_uid: String,
    /// StudyInstanceUID.
    pub study_instance_uid: String,
    /// 1, then one more each time instances arrive after the series was closed.
    pub revision: u64,
    /// State.
    pub state: SeriesState,
    /// How it arrived.
    pub via: Via,
    /// The sender's calling AE title (DIMSE).
    pub calling_ae: Option<String>,
    /// Modality.
    pub modality: String,
    /// SeriesDescription.
    pub series_description: String,
    /// Instances received into this revision.
    pub instances: u64,
    /// Opened (RFC 3339).
    pub opened_at: String,
    /// Closed (RFC 3339).
    pub closed_at: Option<String>,
    /// The volume it became.
    pub volume_id: Option<String>,
    /// The job a routing rule queued.
    pub job_id: Option<String>,
    /// The routing rule that matched.
    pub route: Option<String>,
    /// Why it failed, or why its rule queued no job.
    pub error: Option<String>,
}

impl SeriesView {
    fn of(s: &SeriesRecord) -> Self {
        SeriesView {
            id: s.id.clone(),
            series_instance_uid: s.series_instance_uid.clone(),
            study_instance_uid: s.arrival.study_instance_uid.clone(),
            revision: s.revision,
            state: s.state,
            via: s.arrival.via,
            calling_ae: s.arrival.calling_ae.clone(),
            modality: s.arrival.attributes.modality.clone(),
            series_description: s.arrival.attributes.series_description.clone(),
            instances: s.instances,
            opened_at: rfc3339(s.opened_ms),
            closed_at: s.closed_ms.map(rfc3339),
            volume_id: s.volume_id.clone(),
            job_id: s.job_id.clone(),
            route: s.route.clone(),
            error: s.error.clone(),
        }
    }
}

/// The listing.
#[derive(Debug, Serialize, ToSchema)]
pub struct SeriesList {
    /// Newest first.
    pub series: Vec<SeriesView>,
}

/// Listing parameters.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct SeriesQuery {
    /// Most revisions (1–500, default 100).
    #[param(minimum = 1, maximum = 500)]
    pub limit: Option<u32>,
}

/// Received series.
///
/// The tenant's series revisions received by DICOM (C-STORE: the `[dicom] tenant`; STOW-RS: the
/// request's), newest first.
#[utoipa::path(get, path = "/v1/dicom/series", operation_id = "list_series", tag = "dicomweb",
    params(SeriesQuery),
    responses(
        (status = 200, description = "The revisions", body = SeriesList),
        (status = 400, description = "Bad parameter", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn list(
    State(state): State<AppState>,
    tenant: Tenant,
    query: Result<Query<SeriesQuery>, axum::extract::rejection::QueryRejection>,
) -> ApiResult<Json<SeriesList>> {
    let Query(q) = query.map_err(|e| ApiError::InvalidRequest(e.body_text()))?;
    let limit = q.limit.unwrap_or(100);
    if !(1..=MAX_SERIES_LISTED).contains(&limit) {
        return Err(ApiError::InvalidRequest(format!("limit must be 1 to {MAX_SERIES_LISTED}")));
    }
    let rows = state.repo.list_series(&tenant.0, limit).await?;
    Ok(Json(SeriesList { series: rows.iter().map(SeriesView::of).collect() }))
}
