//! The stored side of DICOM intake: received instances and the series revisions they form
//! (migration `0007_dicom_intake.sql`; the intake itself is [`crate::service::pacs`]).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::io::dicom::identity::{PatientStudy, SeriesAttributes};

/// How instances reached the service.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Via {
    /// DIMSE C-STORE on the DICOM listener.
    Dimse,
    /// DICOMweb STOW-RS (`POST /dicomweb/studies`).
    Stow,
}

/// A series revision's state, one table: stored text ↔ variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SeriesState {
    /// Instances are arriving.
    Open,
    /// Quiet: being made into a volume.
    Closing,
    /// Made into a volume (and routed).
    Closed,
    /// Could not be made into a volume (see its `error`).
    Failed,
}

impl SeriesState {
    const TABLE: [(SeriesState, &'static str); 4] = [
        (SeriesState::Open, "open"),
        (SeriesState::Closing, "closing"),
        (SeriesState::Closed, "closed"),
        (SeriesState::Failed, "failed"),
    ];

    /// The stored text.
    pub fn as_str(self) -> &'static str {
        Self::TABLE.iter().find(|(s, _)| *s == self).map(|(_, t)| *t).unwrap_or("failed")
    }

    /// From the stored text.
    pub fn parse(text: &str) -> Option<Self> {
        Self::TABLE.iter().find(|(_, t)| *t == text).map(|(s, _)| *s)
    }
}

/// What came with a series' instances: recorded with the revision the first of them opened.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeriesArrival {
    /// How.
    pub via: Via,
    /// The sender's calling AE title (DIMSE).
    pub calling_ae: Option<String>,
    /// StudyInstanceUID.
    pub study_instance_uid: String,
    /// What routing rules match on.
    pub attributes: SeriesAttributes,
    /// What a result sent back copies (never logged).
    pub patient_study: PatientStudy,
}

/// One received instance, as the intake records it.
#[derive(Debug, Clone)]
pub struct InstanceArrival {
    /// Owner.
    pub tenant: String,
    /// The process whose spool holds the file.
    pub node: String,
    /// SeriesInstanceUID.
    pub series_instance_uid: String,
    /// SOPInstanceUID.
    pub sop_instance_uid: String,
    /// Hex SHA-256 of the spooled file.
    pub sha256: String,
    /// Its length.
    pub bytes: u64,
    /// The series' arrival (kept when this instance opens a revision).
    pub arrival: SeriesArrival,
}

/// What recording an instance did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum InstanceRecorded {
    /// The same SOP Instance UID with the same bytes was already recorded: nothing changed.
    Duplicate,
    /// Recorded into the open revision `series_id` (opened by it, or already open).
    Stored {
        /// The revision's id.
        series_id: String,
    },
}

/// One series revision.
#[derive(Debug, Clone, PartialEq)]
pub struct SeriesRecord {
    /// `ser_…`.
    pub id: String,
    /// Owner.
    pub tenant: String,
    /// SeriesInstanceUID.
    pub series_instance_uid: String,
    /// 1 for the first, then one more per reopening.
    pub revision: u64,
    /// State.
    pub state: SeriesState,
    /// The process whose spool holds its files.
    pub node: String,
    /// What came with it.
    pub arrival: SeriesArrival,
    /// Instances received into this revision.
    pub instances: u64,
    /// Opened (Unix ms).
    pub opened_ms: i64,
    /// Last new instance (Unix ms).
    pub last_instance_ms: i64,
    /// Closed or failed (Unix ms).
    pub closed_ms: Option<i64>,
    /// The volume it became.
    pub volume_id: Option<String>,
    /// The job a routing rule queued.
    pub job_id: Option<String>,
    /// The rule that matched.
    pub route: Option<String>,
    /// Why it failed (or why no job was queued).
    pub error: Option<String>,
}

/// How a claimed revision ended.
#[derive(Debug, Clone, PartialEq)]
pub struct SeriesEnd {
    /// `Closed` or `Failed`.
    pub state: SeriesState,
    /// The volume made.
    pub volume_id: Option<String>,
    /// The job queued.
    pub job_id: Option<String>,
    /// The rule that matched.
    pub route: Option<String>,
    /// What went wrong.
    pub error: Option<String>,
}

/// Where a job's subject came from when it arrived as DICOM: shown as `source` on the job.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct JobSource {
    /// How the series arrived.
    pub via: Via,
    /// The sender's calling AE title (DIMSE only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calling_ae: Option<String>,
    /// StudyInstanceUID of the source study.
    pub study_instance_uid: String,
    /// SeriesInstanceUID of the source series.
    pub series_instance_uid: String,
    /// The series revision the volume was made of (`GET /v1/dicom/series`).
    pub series_id: String,
    /// The routing rule that queued the job.
    pub route: String,
}

/// An export's state, one table: stored text ↔ variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ExportState {
    /// Waiting for its next attempt.
    Pending,
    /// Being sent.
    Sending,
    /// Delivered.
    Sent,
}

impl ExportState {
    const TABLE: [(ExportState, &'static str); 3] =
        [(ExportState::Pending, "pending"), (ExportState::Sending, "sending"), (ExportState::Sent, "sent")];

    /// The stored text.
    pub fn as_str(self) -> &'static str {
        Self::TABLE.iter().find(|(s, _)| *s == self).map(|(_, t)| *t).unwrap_or("pending")
    }

    /// From the stored text.
    pub fn parse(text: &str) -> Option<Self> {
        Self::TABLE.iter().find(|(_, t)| *t == text).map(|(s, _)| *s)
    }
}

/// Results of one job for one peer.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportRecord {
    /// `exp_…`.
    pub id: String,
    /// The job.
    pub job_id: String,
    /// Its tenant.
    pub tenant: String,
    /// The peer (`[[dicom.peers]]` name).
    pub peer: String,
    /// State.
    pub state: ExportState,
    /// Attempts so far.
    pub attempts: u64,
    /// Next attempt (Unix ms).
    pub next_ms: i64,
    /// Delivered (Unix ms).
    pub sent_ms: Option<i64>,
    /// Instances delivered.
    pub instances: u64,
    /// The last attempt's error.
    pub error: Option<String>,
}

/// How an export attempt ended.
#[derive(Debug, Clone, PartialEq)]
pub enum ExportEnd {
    /// Delivered: this many instances.
    Sent(u64),
    /// Not delivered: tried again at `next_ms`.
    Retry {
        /// When.
        next_ms: i64,
        /// Why it failed.
        error: String,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_state_has_one_text() {
        for (state, text) in SeriesState::TABLE {
            assert_eq!(state.as_str(), text);
            assert_eq!(SeriesState::parse(text), Some(state));
            assert_eq!(serde_json::to_value(state).unwrap(), serde_json::json!(text));
        }
        assert_eq!(SeriesState::parse("gone"), None);
        for (state, text) in ExportState::TABLE {
            assert_eq!(ExportState::parse(state.as_str()), Some(state));
            assert_eq!(serde_json::to_value(state).unwrap(), serde_json::json!(text));
        }
    }
}
