//! The records the service keeps, as the API shows them (JSON) and as the store holds them.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// A job's state. Transitions (the only ones [`JobState::can_become`] allows):
/// `queued → running → succeeded | failed | cancelled`, `running → queued` (retry after a
/// transient failure or an expired lease), `queued → cancelled`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    /// Waiting for a worker.
    Queued,
    /// A worker holds it.
    Running,
    /// Results are stored.
    Succeeded,
    /// Ended with an error.
    Failed,
    /// Stopped on request.
    Cancelled,
}

impl JobState {
    /// Every state.
    pub const ALL: [JobState; 5] =
        [JobState::Queued, JobState::Running, JobState::Succeeded, JobState::Failed, JobState::Cancelled];

    /// The stored name.
    pub fn as_str(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    /// Parse a stored name.
    pub fn parse(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.as_str() == s)
    }

    /// Whether the job has ended.
    pub fn is_terminal(self) -> bool {
        matches!(self, JobState::Succeeded | JobState::Failed | JobState::Cancelled)
    }

    /// The state machine.
    pub fn can_become(self, next: JobState) -> bool {
        use JobState::*;
        matches!(
            (self, next),
            (Queued, Running)
                | (Queued, Cancelled)
                | (Running, Succeeded)
                | (Running, Failed)
                | (Running, Cancelled)
                | (Running, Queued)
                | (Running, Running)
        )
    }
}

/// Which jobs go first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema, Default)]
#[serde(rename_all = "snake_case")]
pub enum Priority {
    /// A user is waiting (surgical planning): ahead of every batch job.
    #[default]
    Interactive,
    /// Overnight batches.
    Batch,
}

impl Priority {
    /// Sort key: lower runs first.
    pub fn rank(self) -> i64 {
        match self {
            Priority::Interactive => 0,
            Priority::Batch => 1,
        }
    }

    /// From the sort key.
    pub fn from_rank(r: i64) -> Self {
        if r == 0 {
            Priority::Interactive
        } else {
            Priority::Batch
        }
    }
}

/// Where a running job is.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Progress {
    /// Named step: `loading`, `affine`, `ffd`, `morph`, `storing`, `done`.
    pub stage: String,
    /// FFD level (0-based) within its stage, when in `ffd`.
    pub level: usize,
    /// Cycle within the level, when in `ffd`.
    pub cycle: usize,
    /// Fraction of the whole job done, 0–1.
    pub fraction: f64,
}

/// Why a job failed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct JobFailure {
    /// Stable code (`invalid_input`, `registration_failed`, `internal_panic`, `lease_expired`, …).
    pub code: String,
    /// What happened.
    pub message: String,
}

/// A volume as the API shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct VolumeInfo {
    /// Volume id.
    pub id: String,
    /// Stored shape (all dimensions; the first three are i, j, k).
    pub shape: Vec<usize>,
    /// Voxel spacing along i, j, k (mm).
    pub spacing: [f64; 3],
    /// Voxel index → LPS world (mm), row-major 4×4.
    pub affine_lps: [[f64; 4]; 4],
    /// DICOM Modality (absent for NIfTI).
    pub modality: Option<String>,
    /// DICOM SeriesInstanceUID (absent for NIfTI).
    pub series_instance_uid: Option<String>,
    /// `nifti` or `dicom`.
    pub format: String,
    /// SHA-256 (hex) of the uploaded bytes (for DICOM, of the whole upload).
    pub sha256: String,
    /// Bytes uploaded.
    pub bytes: u64,
    /// When it was stored (RFC 3339, UTC).
    pub created_at: String,
}

/// A stored volume.
#[derive(Debug, Clone, PartialEq)]
pub struct VolumeRecord {
    /// The API view.
    pub info: VolumeInfo,
    /// Owner.
    pub tenant: String,
    /// Blob key of the image (a NIfTI file).
    pub blob_key: String,
    /// Bytes the image holds in the blob store (counted against the tenant's quota).
    pub stored_bytes: u64,
}

/// An atlas as the API shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AtlasInfo {
    /// Atlas id (`demo-tongue` for the built-in one).
    pub id: String,
    /// Name.
    pub name: String,
    /// Free text.
    pub description: String,
    /// Mesh nodes.
    pub nodes: usize,
    /// Mesh elements.
    pub elements: usize,
    /// Elements per kind (`hexahedron`: 946, …).
    pub element_kinds: std::collections::BTreeMap<String, usize>,
    /// Element sets (muscles) carried by the mesh.
    pub element_sets: Vec<String>,
    /// Whether a mask is stored with the atlas.
    pub has_mask: bool,
    /// The atlas image's grid.
    pub image_shape: [usize; 3],
    /// The atlas image's spacing (mm).
    pub image_spacing: [f64; 3],
    /// Preset used when a job names none (`tongue` or `lung`).
    #[schema(value_type = crate::service::openapi::PresetName)]
    pub default_preset: crate::registration::params::Preset,
    /// Parameter override applied when a job gives none.
    #[schema(value_type = Option<Object>)]
    pub default_params: Option<serde_json::Value>,
    /// Built into the service (visible to every tenant, read-only).
    pub builtin: bool,
    /// When it was stored (RFC 3339, UTC).
    pub created_at: String,
    /// Whether it has a muscle file (element sets and fibres, `muscles` part): FE models of its
    /// jobs can activate muscles.
    #[serde(default)]
    pub has_fibres: bool,
    /// The passive tissue of its FE models (`metadata.fe_material`; default the paper's
    /// Mooney–Rivlin).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<crate::service::openapi::FeMaterial>)]
    pub fe_material: Option<crate::fe::MooneyRivlin>,
}

/// A stored atlas.
#[derive(Debug, Clone, PartialEq)]
pub struct AtlasRecord {
    /// The API view.
    pub info: AtlasInfo,
    /// Owner (`*` for built-in atlases).
    pub tenant: String,
    /// Bytes the atlas's files hold in the blob store (counted against the tenant's quota).
    pub stored_bytes: u64,
}

impl AtlasRecord {
    /// Blob key of the atlas image (NIfTI float32).
    pub fn image_key(&self) -> String {
        format!("atlases/{}/{}/image.nii", self.tenant_dir(), self.info.id)
    }
    /// Blob key of the mesh (atlasmorph JSON, LPS mm).
    pub fn mesh_key(&self) -> String {
        format!("atlases/{}/{}/mesh.json", self.tenant_dir(), self.info.id)
    }
    /// Blob key of the mask (NIfTI).
    pub fn mask_key(&self) -> String {
        format!("atlases/{}/{}/mask.nii", self.tenant_dir(), self.info.id)
    }
    /// Blob key of the muscle file (`tongue_muscles.json` layout).
    pub fn muscles_key(&self) -> String {
        format!("atlases/{}/{}/muscles.json", self.tenant_dir(), self.info.id)
    }
    /// The folder of the atlas's blobs (`atlases/{tenant}/{id}`).
    pub fn prefix(&self) -> String {
        format!("atlases/{}/{}", self.tenant_dir(), self.info.id)
    }
    fn tenant_dir(&self) -> String {
        if self.tenant == "*" {
            "builtin".into()
        } else {
            super::blob::key_safe(&self.tenant)
        }
    }
}

/// An API token as stored (its SHA-256, never the token).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenRecord {
    /// The tenant it acts for.
    pub tenant: String,
    /// The name it was created with.
    pub name: String,
    /// When it stops working (Unix ms); `None`: never.
    pub expires_ms: Option<i64>,
    /// When it was revoked (Unix ms); `None`: not revoked.
    pub revoked_ms: Option<i64>,
}

/// A token as `atlasmorph token list` shows it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenEntry {
    /// Its SHA-256 (hex); the token itself is never stored.
    pub hash: String,
    /// The tenant it acts for.
    pub tenant: String,
    /// The name it was created with.
    pub name: String,
    /// When it was created (Unix ms).
    pub created_ms: i64,
    /// When it stops working (Unix ms); `None`: never.
    pub expires_ms: Option<i64>,
    /// When it was revoked (Unix ms); `None`: not revoked.
    pub revoked_ms: Option<i64>,
}

impl TokenEntry {
    /// `live`, `expired` or `revoked` at `now_ms`.
    pub fn state(&self, now_ms: i64) -> &'static str {
        if self.revoked_ms.is_some() {
            "revoked"
        } else if self.expires_ms.is_some_and(|e| e <= now_ms) {
            "expired"
        } else {
            "live"
        }
    }
}

/// Which tokens `atlasmorph token revoke` ends.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum TokenSelector {
    /// The one token with this hash.
    Hash(String),
    /// Every token of a tenant, or only those with a name.
    Tenant {
        /// The tenant.
        tenant: String,
        /// Only tokens created with this name.
        name: Option<String>,
    },
}

/// What storing a volume or atlas row under the tenant's byte quota did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stored {
    /// The row was recorded.
    Recorded,
    /// The tenant's stored bytes plus this one's would pass the quota (nothing changed).
    OverQuota {
        /// Bytes the tenant stores already.
        used: u64,
    },
}

/// What a client asked for, resolved and validated (stored with the job).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JobSpec {
    /// Atlas id.
    pub atlas_id: String,
    /// Subject volume id.
    pub subject_volume_id: String,
    /// Subject mask volume id.
    pub subject_mask_volume_id: Option<String>,
    /// Preset named (or the atlas default).
    pub preset: crate::registration::params::Preset,
    /// The full parameters the job runs with.
    pub params: crate::registration::params::RegistrationParams,
    /// Callback URL.
    pub callback_url: Option<String>,
    /// Client label.
    pub label: Option<String>,
    /// The FE model to make (and solve) with the job's mesh.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fe_model: Option<crate::fe::package::FeModelJob>,
    /// Where the subject came from when it arrived as DICOM and a routing rule queued the job.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<super::JobSource>,
    /// Peers (`[[dicom.peers]]`) the results are sent to once the job succeeded.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub send_results_to: Vec<String>,
}

/// A stored job.
#[derive(Debug, Clone, PartialEq)]
pub struct JobRecord {
    /// Job id.
    pub id: String,
    /// Owner.
    pub tenant: String,
    /// State.
    pub state: JobState,
    /// Priority.
    pub priority: Priority,
    /// The resolved request.
    pub spec: JobSpec,
    /// Client idempotency key.
    pub idempotency_key: Option<String>,
    /// SHA-256 of the request body (to tell a reused key with another body).
    pub request_hash: String,
    /// Estimated peak memory and run time (zero for jobs stored before the estimate was kept).
    pub estimate: crate::service::job_limits::JobCost,
    /// Times started.
    pub attempts: u64,
    /// Most starts.
    pub max_attempts: u64,
    /// Worker holding the lease.
    pub lease_owner: Option<String>,
    /// Lease end (Unix ms).
    pub lease_until_ms: Option<i64>,
    /// Not to be started before (Unix ms; retry back-off).
    pub not_before_ms: i64,
    /// A client asked to cancel.
    pub cancel_requested: bool,
    /// Progress.
    pub progress: Progress,
    /// The summary of a succeeded job (`registration.json` without the per-cycle list).
    pub summary: Option<serde_json::Value>,
    /// Why it failed (or the last transient failure).
    pub error: Option<JobFailure>,
    /// Created (Unix ms).
    pub created_ms: i64,
    /// Last started (Unix ms).
    pub started_ms: Option<i64>,
    /// Ended (Unix ms).
    pub finished_ms: Option<i64>,
    /// The batch it belongs to and the job it retries.
    pub lineage: Lineage,
}

impl JobSpec {
    /// A job of `atlas_id` on `subject_volume_id` with `params`: no mask, callback, label or FE model.
    pub fn new(
        atlas_id: &str,
        subject_volume_id: &str,
        preset: crate::registration::params::Preset,
        params: crate::registration::params::RegistrationParams,
    ) -> Self {
        JobSpec {
            atlas_id: atlas_id.into(),
            subject_volume_id: subject_volume_id.into(),
            subject_mask_volume_id: None,
            preset,
            params,
            callback_url: None,
            label: None,
            fe_model: None,
            source: None,
            send_results_to: Vec::new(),
        }
    }
}

impl JobRecord {
    /// A job just queued: no attempt, lease, progress, result or lineage yet; at most
    /// `max_attempts` starts; no estimate (set [`JobRecord::estimate`] when there is one).
    pub fn queued(
        id: String,
        tenant: String,
        priority: Priority,
        spec: JobSpec,
        created_ms: i64,
        max_attempts: u64,
    ) -> Self {
        JobRecord {
            id,
            tenant,
            state: JobState::Queued,
            priority,
            spec,
            idempotency_key: None,
            request_hash: String::new(),
            estimate: Default::default(),
            attempts: 0,
            max_attempts,
            lease_owner: None,
            lease_until_ms: None,
            not_before_ms: 0,
            cancel_requested: false,
            progress: Progress { stage: "queued".into(), ..Progress::default() },
            summary: None,
            error: None,
            created_ms,
            started_ms: None,
            finished_ms: None,
            lineage: Lineage::default(),
        }
    }
}

/// Where a job came from besides its request: its batch (and item), the job it is a retry of.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Lineage {
    /// The batch's id and the job's place in it (0-based), for a job of a batch.
    pub batch: Option<(String, u64)>,
    /// The failed or cancelled job that `POST /v1/jobs/{id}/retry` made this one from.
    pub retry_of: Option<String>,
}

/// What a batch was asked for, resolved (stored with the batch; each item is also a job).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BatchSpec {
    /// Atlas id of every item.
    pub atlas_id: String,
    /// Priority of every item.
    pub priority: Priority,
    /// Not to be started before (Unix ms; 0: at once).
    pub not_before_ms: i64,
    /// Client label.
    pub label: Option<String>,
    /// Receives the batch (POST, JSON) once, when every item has ended.
    pub callback_url: Option<String>,
}

/// A stored batch.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchRecord {
    /// Batch id.
    pub id: String,
    /// Owner.
    pub tenant: String,
    /// The resolved request.
    pub spec: BatchSpec,
    /// Number of items (jobs).
    pub items: u64,
    /// Client idempotency key.
    pub idempotency_key: Option<String>,
    /// SHA-256 of the request body (to tell a reused key with another body).
    pub request_hash: String,
    /// Created (Unix ms).
    pub created_ms: i64,
}

/// Unix time in milliseconds.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// RFC 3339 (UTC, milliseconds) of a Unix time in ms.
pub fn rfc3339(ms: i64) -> String {
    let secs = ms.div_euclid(1000);
    let milli = ms.rem_euclid(1000);
    let days = secs.div_euclid(86_400);
    let tod = secs.rem_euclid(86_400);
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + if m <= 2 { 1 } else { 0 };
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{milli:03}Z", tod / 3600, (tod % 3600) / 60, tod % 60)
}

/// Unix ms of an RFC 3339 date-time (`2026-12-18T20:00:00Z`, `…T20:00:00.250+01:00`; `t` and `z`
/// in lower case too). `None` for anything else, including out-of-range fields.
pub fn parse_rfc3339(s: &str) -> Option<i64> {
    let b = s.as_bytes();
    let num = |r: std::ops::Range<usize>| -> Option<i64> {
        let part = b.get(r)?;
        part.iter().all(u8::is_ascii_digit).then(|| part.iter().fold(0i64, |n, d| n * 10 + (d - b'0') as i64))
    };
    let sep = |i: usize, c: &[u8]| b.get(i).is_some_and(|x| c.contains(x));
    if !(sep(4, b"-") && sep(7, b"-") && sep(10, b"Tt") && sep(13, b":") && sep(16, b":")) {
        return None;
    }
    let (y, mo, d) = (num(0..4)?, num(5..7)?, num(8..10)?);
    let (h, mi, sec) = (num(11..13)?, num(14..16)?, num(17..19)?);
    let mut i = 19;
    let mut milli = 0;
    if sep(i, b".") {
        let start = i + 1;
        let end = (start..b.len()).find(|&k| !b[k].is_ascii_digit()).unwrap_or(b.len());
        if end == start {
            return None;
        }
        // Milliseconds: the first three digits, the rest dropped.
        let digits = &s[start..end.min(start + 3)];
        milli = digits.parse::<i64>().ok()? * 10i64.pow(3 - digits.len() as u32);
        i = end;
    }
    let offset_min = match b.get(i)? {
        b'Z' | b'z' if i + 1 == b.len() => 0,
        c @ (b'+' | b'-') if i + 6 == b.len() && sep(i + 3, b":") => {
            let m = num(i + 1..i + 3)? * 60 + num(i + 4..i + 6)?;
            if *c == b'-' {
                -m
            } else {
                m
            }
        }
        _ => return None,
    };
    let leap = (y % 4 == 0 && y % 100 != 0) || y % 400 == 0;
    let month_days = [31, if leap { 29 } else { 28 }, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31];
    if !(1..=12).contains(&mo) || d < 1 || d > month_days[(mo - 1) as usize] || h > 23 || mi > 59 || sec > 60
    {
        return None;
    }
    // Days since 1970-01-01 of a civil date (H. Hinnant's algorithm, the inverse of `rfc3339`'s).
    let (yy, mm) = if mo <= 2 { (y - 1, mo + 9) } else { (y, mo - 3) };
    let era = yy.div_euclid(400);
    let yoe = yy - era * 400;
    let doy = (153 * mm + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    let secs = days * 86_400 + h * 3600 + mi * 60 + sec.min(59) - offset_min * 60;
    Some(secs * 1000 + milli)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_rfc3339_inverts_rfc3339_and_reads_offsets() {
        for ms in [0, 951_782_400_123, 1_796_774_400_000, 1_797_624_000_250] {
            assert_eq!(parse_rfc3339(&rfc3339(ms)), Some(ms));
        }
        // 2026-12-18T20:00:00+01:00 is 19:00 UTC.
        assert_eq!(parse_rfc3339("2026-12-18T20:00:00+01:00"), parse_rfc3339("2026-12-18T19:00:00Z"));
        assert_eq!(
            parse_rfc3339("2026-12-18t19:00:00.5z"),
            Some(parse_rfc3339("2026-12-18T19:00:00Z").unwrap() + 500)
        );
        assert_eq!(parse_rfc3339("1969-12-31T23:59:59Z"), Some(-1000));
        for bad in [
            "",
            "2026-12-18",
            "2026-12-18T19:00:00",
            "2026-02-29T00:00:00Z",
            "2026-13-01T00:00:00Z",
            "2026-12-18T24:00:00Z",
            "2026-12-18T19:00:00+0100",
            "2026-12-18T19:00:00.Z",
            "2026-12-18 19:00:00Z",
            "+2026-12-18T19:00:00Z",
            "2026-12-18T19:00:00Zjunk",
        ] {
            assert_eq!(parse_rfc3339(bad), None, "{bad}");
        }
    }

    #[test]
    fn rfc3339_of_known_instants() {
        assert_eq!(rfc3339(0), "1970-01-01T00:00:00.000Z");
        assert_eq!(rfc3339(951_782_400_123), "2000-02-29T00:00:00.123Z");
        assert_eq!(rfc3339(1_796_774_400_000), "2026-12-09T00:00:00.000Z");
    }

    #[test]
    fn state_machine_allows_only_the_documented_moves() {
        use JobState::*;
        assert!(Queued.can_become(Running));
        assert!(Running.can_become(Queued));
        assert!(!Succeeded.can_become(Running));
        assert!(!Cancelled.can_become(Queued));
        assert!(!Queued.can_become(Succeeded));
        for s in JobState::ALL {
            assert_eq!(JobState::parse(s.as_str()), Some(s));
        }
    }
}
