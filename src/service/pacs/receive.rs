//! One arrived instance, by C-STORE or STOW-RS, taken in: its header read, its SOP class and UIDs
//! checked, its file moved into the spool and recorded. What it did, or why not, as a value both
//! protocols answer with.

use std::path::Path;

use super::spool::{sha256_file, SpoolError};
use super::Intake;
use crate::io::dicom::identity::{read_identity, InstanceIdentity};
use crate::io::dicom::syntaxes::{is_decoded, is_image_storage};
use crate::io::dicom::DicomError;
use crate::service::store::{
    now_ms, InstanceArrival, InstanceRecorded, Repo, SeriesArrival, StoreError, Via,
};

/// Who sent an instance, and how.
#[derive(Debug, Clone)]
pub struct Sender {
    /// Owner of what it sends.
    pub tenant: String,
    /// How.
    pub via: Via,
    /// The calling AE title (DIMSE).
    pub calling_ae: Option<String>,
}

/// An instance taken in.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Received {
    /// SOPClassUID.
    pub sop_class_uid: String,
    /// SOPInstanceUID.
    pub sop_instance_uid: String,
    /// StudyInstanceUID.
    pub study_instance_uid: String,
    /// Whether the same instance with the same bytes was already here (nothing changed).
    pub duplicate: bool,
}

/// Why an instance was not taken in. Each maps to a DIMSE C-STORE status ([`Refusal::dimse_status`])
/// and a STOW-RS failure reason ([`Refusal::stow_reason`]).
#[derive(Debug, thiserror::Error)]
pub enum Refusal {
    /// The bytes are not a readable DICOM instance with the UIDs it needs.
    #[error("not a readable DICOM instance: {0}")]
    CannotUnderstand(#[source] DicomError),
    /// A SOP class that does not make volumes.
    #[error("SOP class {0} is not taken in (MR, Enhanced MR, CT and Enhanced CT images are)")]
    SopClassNotSupported(String),
    /// A transfer syntax without a decoder here.
    #[error("transfer syntax {0} cannot be decoded here")]
    TransferSyntaxNotSupported(String),
    /// A UID that is not one (it would name a spool file).
    #[error(transparent)]
    BadUid(SpoolError),
    /// The data set is not the instance the request named.
    #[error("the data set's {what} is {got}, not {want} as the request said")]
    Mismatch {
        /// Which attribute.
        what: &'static str,
        /// In the data set.
        got: String,
        /// In the request.
        want: String,
    },
    /// Over the size limit of one instance.
    #[error("the instance is larger than {limit} bytes")]
    TooLarge {
        /// Bytes.
        limit: u64,
    },
    /// The spool failed (disk).
    #[error(transparent)]
    Spool(SpoolError),
    /// The store failed.
    #[error(transparent)]
    Store(#[from] StoreError),
}

impl From<SpoolError> for Refusal {
    fn from(e: SpoolError) -> Self {
        match e {
            SpoolError::BadUid(_) => Refusal::BadUid(e),
            other => Refusal::Spool(other),
        }
    }
}

/// C-STORE status: refused, out of resources (PS3.4 B.2.3).
pub const STATUS_OUT_OF_RESOURCES: u16 = 0xA700;
/// C-STORE status: error, data set does not match SOP class.
pub const STATUS_DATA_SET_MISMATCH: u16 = 0xA900;
/// C-STORE status: error, cannot understand.
pub const STATUS_CANNOT_UNDERSTAND: u16 = 0xC000;
/// C-STORE status: refused, SOP class not supported (PS3.7 C.5.3).
pub const STATUS_SOP_CLASS_NOT_SUPPORTED: u16 = 0x0122;
/// STOW-RS failure reason: processing failure (PS3.18 / PS3.7 C.4).
pub const REASON_PROCESSING_FAILURE: u16 = 0x0110;
/// STOW-RS failure reason: referenced transfer syntax not supported.
pub const REASON_TRANSFER_SYNTAX: u16 = 0xC122;
/// STOW-RS failure reason for an instance of another study than the request's.
pub const REASON_STUDY_MISMATCH: u16 = 0xA900;

impl Refusal {
    /// The C-STORE-RSP status.
    pub fn dimse_status(&self) -> u16 {
        match self {
            Refusal::CannotUnderstand(_) | Refusal::BadUid(_) | Refusal::TransferSyntaxNotSupported(_) => {
                STATUS_CANNOT_UNDERSTAND
            }
            Refusal::SopClassNotSupported(_) => STATUS_SOP_CLASS_NOT_SUPPORTED,
            Refusal::Mismatch { .. } => STATUS_DATA_SET_MISMATCH,
            Refusal::TooLarge { .. } | Refusal::Spool(_) | Refusal::Store(_) => STATUS_OUT_OF_RESOURCES,
        }
    }

    /// The STOW-RS FailureReason (0008,1197).
    pub fn stow_reason(&self) -> u16 {
        match self {
            Refusal::CannotUnderstand(_) | Refusal::BadUid(_) => STATUS_CANNOT_UNDERSTAND,
            Refusal::TransferSyntaxNotSupported(_) => REASON_TRANSFER_SYNTAX,
            Refusal::SopClassNotSupported(_) => STATUS_SOP_CLASS_NOT_SUPPORTED,
            Refusal::Mismatch { .. } => REASON_STUDY_MISMATCH,
            Refusal::TooLarge { .. } | Refusal::Spool(_) => STATUS_OUT_OF_RESOURCES,
            Refusal::Store(_) => REASON_PROCESSING_FAILURE,
        }
    }
}

/// What the request said the instance is (checked against its data set).
#[derive(Debug, Clone, Default)]
pub struct Expected {
    /// C-STORE's Affected SOP Instance UID.
    pub sop_instance_uid: Option<String>,
    /// STOW-RS's `{study}`.
    pub study_instance_uid: Option<String>,
}

/// Take in the Part 10 file at `file` (in the spool's `tmp/`; moved, or removed when refused).
pub async fn receive(
    intake: &Intake,
    repo: &dyn Repo,
    sender: &Sender,
    file: &Path,
    expected: &Expected,
) -> Result<(Received, InstanceIdentity), Refusal> {
    let result = take_in(intake, repo, sender, file, expected).await;
    if result.is_err() {
        let _ = tokio::fs::remove_file(file).await;
    }
    result
}

async fn take_in(
    intake: &Intake,
    repo: &dyn Repo,
    sender: &Sender,
    file: &Path,
    expected: &Expected,
) -> Result<(Received, InstanceIdentity), Refusal> {
    let path = file.to_path_buf();
    let (identity, (sha256, bytes)) = tokio::task::spawn_blocking(move || {
        let identity = read_identity(&path).map_err(Refusal::CannotUnderstand)?;
        let digest = sha256_file(&path)?;
        Ok::<_, Refusal>((identity, digest))
    })
    .await
    .map_err(|e| {
        Refusal::Spool(SpoolError::Io {
            path: file.to_path_buf(),
            source: std::io::Error::other(e.to_string()),
        })
    })??;
    check(&identity, expected)?;
    intake.spool.file_into(
        file,
        &sender.tenant,
        &identity.series_instance_uid,
        &identity.sop_instance_uid,
    )?;
    let arrival = InstanceArrival {
        tenant: sender.tenant.clone(),
        node: intake.node.clone(),
        series_instance_uid: identity.series_instance_uid.clone(),
        sop_instance_uid: identity.sop_instance_uid.clone(),
        sha256,
        bytes,
        arrival: SeriesArrival {
            via: sender.via,
            calling_ae: sender.calling_ae.clone(),
            study_instance_uid: identity.study_instance_uid.clone(),
            attributes: identity.series.clone(),
            patient_study: identity.patient_study.clone(),
        },
    };
    let recorded = repo.record_instance(&arrival, now_ms()).await?;
    let received = Received {
        sop_class_uid: identity.sop_class_uid.clone(),
        sop_instance_uid: identity.sop_instance_uid.clone(),
        study_instance_uid: identity.study_instance_uid.clone(),
        duplicate: recorded == InstanceRecorded::Duplicate,
    };
    Ok((received, identity))
}

fn check(identity: &InstanceIdentity, expected: &Expected) -> Result<(), Refusal> {
    if !is_image_storage(&identity.sop_class_uid) {
        return Err(Refusal::SopClassNotSupported(identity.sop_class_uid.clone()));
    }
    if !is_decoded(&identity.transfer_syntax_uid) {
        return Err(Refusal::TransferSyntaxNotSupported(identity.transfer_syntax_uid.clone()));
    }
    for (what, want, got) in [
        ("SOPInstanceUID", &expected.sop_instance_uid, &identity.sop_instance_uid),
        ("StudyInstanceUID", &expected.study_instance_uid, &identity.study_instance_uid),
    ] {
        if let Some(want) = want {
            if want != got {
                return Err(Refusal::Mismatch { what, got: got.clone(), want: want.clone() });
            }
        }
    }
    Ok(())
}
