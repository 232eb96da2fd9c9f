//! From a client's job request to a [`JobRecord`]: the fields with rules parsed into their types
//! ([`JobLabel`], [`IdempotencyKey`], [`NotBefore`]), the atlas and volumes looked up, the
//! parameters resolved and the cost estimated. `POST /v1/jobs`, `POST /v1/batches` (once per item)
//! and `POST /v1/jobs/{id}/retry` all go through here.

use axum::http::HeaderMap;

use crate::registration::params::{apply_override, Preset, RegistrationParams};
use crate::service::error::{ApiError, ApiResult};
use crate::service::job_limits::{JobCost, JobLimitError, JobSize};
use crate::service::jobs::callback_url::CallbackUrl;
use crate::service::store::{
    now_ms, parse_rfc3339, AtlasRecord, JobRecord, JobSpec, Lineage, Priority, VolumeRecord,
};
use crate::service::AppState;

/// Most characters of a job's or batch's label.
pub const MAX_LABEL_CHARS: usize = 200;

/// Most bytes of an `Idempotency-Key` header.
pub const MAX_IDEMPOTENCY_KEY_BYTES: usize = 200;

/// A client's free label: at most [`MAX_LABEL_CHARS`] characters.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct JobLabel(String);

impl JobLabel {
    /// Parse an optional label.
    pub fn parse(label: Option<String>, field: &str) -> ApiResult<Option<Self>> {
        match label {
            Some(l) if l.chars().count() > MAX_LABEL_CHARS => {
                Err(ApiError::InvalidParams(format!("{field} must be at most {MAX_LABEL_CHARS} characters")))
            }
            other => Ok(other.map(Self)),
        }
    }

    /// The text.
    pub fn into_inner(self) -> String {
        self.0
    }
}

/// The `Idempotency-Key` header: 1–[`MAX_IDEMPOTENCY_KEY_BYTES`] visible ASCII characters.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IdempotencyKey(String);

impl IdempotencyKey {
    /// The request's key, if it has one.
    pub fn from_headers(headers: &HeaderMap) -> ApiResult<Option<Self>> {
        let Some(v) = headers.get("idempotency-key") else { return Ok(None) };
        match v.to_str() {
            Ok(k)
                if !k.is_empty()
                    && k.len() <= MAX_IDEMPOTENCY_KEY_BYTES
                    && k.bytes().all(|b| b.is_ascii_graphic()) =>
            {
                Ok(Some(Self(k.to_string())))
            }
            _ => Err(ApiError::InvalidRequest(format!(
                "Idempotency-Key must be 1–{MAX_IDEMPOTENCY_KEY_BYTES} visible ASCII characters"
            ))),
        }
    }

    /// The text.
    pub fn into_inner(self) -> String {
        self.0
    }

    /// The key of a job the service queues itself for `what` (e.g. a received series revision),
    /// so that doing it again (after a crash) finds the job instead of queueing a second.
    pub fn internal(what: &str) -> Self {
        Self(format!("atlasmorph:{what}"))
    }
}

/// A `not_before` field: an RFC 3339 date-time, as Unix ms (0 when absent: at once).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NotBefore(pub i64);

impl NotBefore {
    /// Parse an optional field.
    pub fn parse(text: Option<&str>) -> ApiResult<Self> {
        match text {
            None => Ok(Self(0)),
            Some(t) => parse_rfc3339(t).map(|ms| Self(ms.max(0))).ok_or_else(|| {
                ApiError::InvalidParams(format!(
                    "not_before '{t}' is not an RFC 3339 date-time such as 2026-12-18T20:00:00Z"
                ))
            }),
        }
    }
}

/// The tenant's (or a built-in) atlas.
pub async fn find_atlas(state: &AppState, tenant: &str, id: &str) -> ApiResult<AtlasRecord> {
    state
        .repo
        .atlas(tenant, id)
        .await?
        .ok_or_else(|| ApiError::NotFound { what: "atlas", id: id.to_string() })
}

/// The tenant's subject volume, after checking that its mask (if any) exists too.
pub async fn find_subject(
    state: &AppState,
    tenant: &str,
    subject_id: &str,
    mask_id: Option<&str>,
) -> ApiResult<VolumeRecord> {
    let subject = state
        .repo
        .volume(tenant, subject_id)
        .await?
        .ok_or_else(|| ApiError::NotFound { what: "volume", id: subject_id.to_string() })?;
    if let Some(mask) = mask_id {
        if state.repo.volume(tenant, mask).await?.is_none() {
            return Err(ApiError::NotFound { what: "volume", id: mask.to_string() });
        }
    }
    Ok(subject)
}

/// The preset and full parameters of a job: the preset's, then the atlas's defaults (when the
/// request gives no override), then the request's override; validated.
pub fn resolve_params(
    atlas: &AtlasRecord,
    preset: Option<Preset>,
    params: Option<&serde_json::Value>,
) -> ApiResult<(Preset, RegistrationParams)> {
    let preset = preset.unwrap_or(atlas.info.default_preset);
    let mut resolved = RegistrationParams::preset(preset);
    let atlas_default = atlas.info.default_params.as_ref().filter(|_| params.is_none());
    for patch in [atlas_default, params].into_iter().flatten() {
        resolved = apply_override(&resolved, patch).map_err(ApiError::InvalidParams)?;
    }
    resolved.validate().map_err(ApiError::InvalidParams)?;
    Ok((preset, resolved))
}

/// The job's estimated cost, checked against the server's job limits.
pub fn estimate(
    state: &AppState,
    params: &RegistrationParams,
    subject: &VolumeRecord,
    atlas: &AtlasRecord,
) -> ApiResult<JobCost> {
    let shape = &subject.info.shape;
    let size = JobSize {
        subject_shape: [0, 1, 2].map(|a| shape.get(a).copied().unwrap_or(1).max(1)),
        subject_spacing: subject.info.spacing,
        atlas_shape: atlas.info.image_shape.map(|d| d.max(1)),
        atlas_spacing: atlas.info.image_spacing,
        mesh_nodes: atlas.info.nodes as u64,
        mesh_elements: atlas.info.elements as u64,
    };
    let checked = state.job_limits().check(params, &size).map_err(|e| {
        let detail = e.to_string();
        match e {
            JobLimitError::Param(m) => ApiError::InvalidParams(m),
            JobLimitError::TooLarge { estimate, .. } => {
                ApiError::JobTooLarge { detail, estimate: estimate.cost }
            }
        }
    })?;
    Ok(checked.cost)
}

/// A callback URL checked against the server's policy.
pub fn callback_url(state: &AppState, url: Option<&str>) -> ApiResult<Option<String>> {
    url.map(|u| {
        CallbackUrl::parse(u, &state.callback_policy())
            .map(|c| c.as_str().to_string())
            .map_err(|e| ApiError::InvalidParams(e.to_string()))
    })
    .transpose()
}

/// What a new job is made of besides its spec.
pub struct NewJob {
    /// Owner.
    pub tenant: String,
    /// Priority.
    pub priority: Priority,
    /// Estimated cost.
    pub estimate: JobCost,
    /// Client idempotency key.
    pub idempotency_key: Option<IdempotencyKey>,
    /// SHA-256 of the request body.
    pub request_hash: String,
    /// Not to be started before.
    pub not_before: NotBefore,
    /// Its batch, the job it retries.
    pub lineage: Lineage,
}

impl NewJob {
    /// The queued job record.
    pub fn record(self, spec: JobSpec, max_attempts: u64) -> JobRecord {
        let id = format!("job_{}", uuid::Uuid::new_v4().simple());
        JobRecord {
            idempotency_key: self.idempotency_key.map(IdempotencyKey::into_inner),
            request_hash: self.request_hash,
            estimate: self.estimate,
            not_before_ms: self.not_before.0,
            lineage: self.lineage,
            ..JobRecord::queued(id, self.tenant, self.priority, spec, now_ms(), max_attempts)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_keys_and_dates_are_parsed_with_their_limits() {
        let at_limit = "é".repeat(MAX_LABEL_CHARS);
        assert_eq!(JobLabel::parse(Some(at_limit.clone()), "label").unwrap().unwrap().into_inner(), at_limit);
        assert!(JobLabel::parse(Some("é".repeat(MAX_LABEL_CHARS + 1)), "label").is_err());
        assert_eq!(JobLabel::parse(None, "label").unwrap(), None);

        let mut h = HeaderMap::new();
        assert_eq!(IdempotencyKey::from_headers(&h).unwrap(), None);
        for (key, ok) in [
            ("k-1", true),
            ("", false),
            ("a b", false),
            (&*"x".repeat(201), false),
            (&*"x".repeat(200), true),
        ] {
            h.insert("idempotency-key", key.parse().unwrap());
            assert_eq!(IdempotencyKey::from_headers(&h).is_ok(), ok, "{key:?}");
        }

        assert_eq!(NotBefore::parse(None).unwrap(), NotBefore(0));
        assert_eq!(NotBefore::parse(Some("1970-01-01T00:00:01Z")).unwrap(), NotBefore(1000));
        assert_eq!(NotBefore::parse(Some("1960-01-01T00:00:00Z")).unwrap(), NotBefore(0));
        assert!(matches!(NotBefore::parse(Some("tomorrow")), Err(ApiError::InvalidParams(_))));
    }
}
