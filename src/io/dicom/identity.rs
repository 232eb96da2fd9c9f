//! What a received instance is and where it belongs, read from its header alone (up to the Pixel
//! Data, after the structural pre-check): its SOP class and instance, its study and series, and the
//! attributes that routing rules match on. A PACS sends instances one at a time; this is what the
//! intake needs to file each one before any pixel is decoded.
//!
//! The patient and study attributes that a result sent back into the PACS must carry
//! ([`PatientStudy`]) are read here too, into a type whose `Debug` prints no value and which has no
//! `Display`, so that they cannot reach a log line or an error message by accident.

use std::fmt;
use std::path::Path;

use dicom_dictionary_std::tags;
use serde::{Deserialize, Serialize};

use super::error::DicomError;
use super::header::{sop_class, string, Source};
use super::preflight::MAX_INFLATED;
use super::scan::parse_source;

/// The identity of one instance and the series and study it belongs to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InstanceIdentity {
    /// SOPClassUID (0008,0016), else the file meta's MediaStorageSOPClassUID.
    pub sop_class_uid: String,
    /// SOPInstanceUID (0008,0018).
    pub sop_instance_uid: String,
    /// StudyInstanceUID (0020,000D).
    pub study_instance_uid: String,
    /// SeriesInstanceUID (0020,000E).
    pub series_instance_uid: String,
    /// The file's transfer syntax.
    pub transfer_syntax_uid: String,
    /// What routing rules match on.
    pub series: SeriesAttributes,
    /// What a result sent back into the study copies.
    pub patient_study: PatientStudy,
}

/// The series attributes routing rules match on (none of them identifies a patient).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SeriesAttributes {
    /// Modality (0008,0060).
    pub modality: String,
    /// BodyPartExamined (0018,0015).
    pub body_part: String,
    /// SeriesDescription (0008,103E).
    pub series_description: String,
    /// ProtocolName (0018,1030).
    pub protocol_name: String,
    /// SeriesNumber (0020,0011), as written.
    pub series_number: String,
    /// FrameOfReferenceUID (0020,0052).
    pub frame_of_reference_uid: String,
}

/// The patient and study attributes a derived series copies from its source (PS3.3 Patient and
/// General Study modules), passed through as they came. `Debug` shows which are present, never
/// their values.
#[derive(Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PatientStudy {
    /// (tag as `GGGGEEEE`, VR, value) of each attribute present.
    pub attributes: Vec<(String, String, String)>,
}

impl fmt::Debug for PatientStudy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let tags: Vec<&str> = self.attributes.iter().map(|(t, _, _)| t.as_str()).collect();
        write!(f, "PatientStudy {{ present: {tags:?}, values: <withheld> }}")
    }
}

/// The attributes of [`PatientStudy`], with their VRs.
pub const PASS_THROUGH: [(dicom_core::Tag, &str); 11] = [
    (tags::PATIENT_NAME, "PN"),
    (tags::PATIENT_ID, "LO"),
    (tags::PATIENT_BIRTH_DATE, "DA"),
    (tags::PATIENT_SEX, "CS"),
    (tags::STUDY_INSTANCE_UID, "UI"),
    (tags::STUDY_DATE, "DA"),
    (tags::STUDY_TIME, "TM"),
    (tags::STUDY_ID, "SH"),
    (tags::ACCESSION_NUMBER, "SH"),
    (tags::REFERRING_PHYSICIAN_NAME, "PN"),
    (tags::STUDY_DESCRIPTION, "LO"),
];

/// Read the identity of the Part 10 file at `path` (headers only).
pub fn read_identity(path: &Path) -> Result<InstanceIdentity, DicomError> {
    let obj =
        parse_source(path, &Source::File(path.to_path_buf()), true, MAX_INFLATED)?.ok_or_else(|| {
            DicomError::NotDicom { path: path.to_path_buf(), reason: "no DICM magic at byte 0 or 128".into() }
        })?;
    let text = |tag| string(&obj, tag).unwrap_or_default();
    let required = |tag, name: &str| {
        string(&obj, tag)
            .filter(|s| !s.is_empty())
            .ok_or_else(|| DicomError::Parse { file: path.to_path_buf(), message: format!("missing {name}") })
    };
    let patient_study = PatientStudy {
        attributes: PASS_THROUGH
            .iter()
            .filter_map(|(tag, vr)| {
                string(&obj, *tag)
                    .map(|v| (format!("{:04X}{:04X}", tag.group(), tag.element()), vr.to_string(), v))
            })
            .collect(),
    };
    Ok(InstanceIdentity {
        sop_class_uid: sop_class(&obj),
        sop_instance_uid: required(tags::SOP_INSTANCE_UID, "SOPInstanceUID (0008,0018)")?,
        study_instance_uid: required(tags::STUDY_INSTANCE_UID, "StudyInstanceUID (0020,000D)")?,
        series_instance_uid: required(tags::SERIES_INSTANCE_UID, "SeriesInstanceUID (0020,000E)")?,
        transfer_syntax_uid: obj
            .meta()
            .transfer_syntax()
            .trim_matches(|c: char| c == '\0' || c == ' ')
            .to_string(),
        series: SeriesAttributes {
            modality: text(tags::MODALITY),
            body_part: text(tags::BODY_PART_EXAMINED),
            series_description: text(tags::SERIES_DESCRIPTION),
            protocol_name: text(tags::PROTOCOL_NAME),
            series_number: text(tags::SERIES_NUMBER),
            frame_of_reference_uid: text(tags::FRAME_OF_REFERENCE_UID),
        },
        patient_study,
    })
}

/// Whether `uid` has the form of a DICOM UID (PS3.5 9.1: 1–64 characters, digits and dots, no
/// empty component). A leading zero in a component, which PS3.5 forbids but some devices write, is
/// accepted. Spooled files are named by UIDs, so this is also what keeps a name inside its folder.
pub fn is_valid_uid(uid: &str) -> bool {
    !uid.is_empty()
        && uid.len() <= 64
        && uid.split('.').all(|c| !c.is_empty() && c.bytes().all(|b| b.is_ascii_digit()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uids_follow_ps3_5() {
        for ok in ["1.2.840.10008.1.1", "0", "1.0.3", "2.25.1234567890", "1.02"] {
            assert!(is_valid_uid(ok), "{ok}");
        }
        for bad in ["", "1..2", ".1", "1.", "1.2a", "../1", &"1".repeat(65)] {
            assert!(!is_valid_uid(bad), "{bad}");
        }
    }

    #[test]
    fn patient_attributes_never_print() {
        let p = PatientStudy { attributes: vec![("00100010".into(), "PN".into(), "Doe^Jane".into())] };
        let shown = format!("{p:?}");
        assert!(shown.contains("00100010") && !shown.contains("Doe"), "{shown}");
    }
}
