//! DICOM objects made from a result, to go back into the source study: an **Encapsulated STL**
//! (PS3.3 A.85, SOP class 1.2.840.10008.5.1.4.1.1.104.3, Modality M3D, millimetres) of a surface,
//! and a **Secondary Capture** (PS3.3 A.8) of an RGB picture. The patient and study attributes are
//! the source's pass-through ([`PatientStudy`]); the series is new; the frame of reference is the
//! source's, so that viewers place the surface on the images.

use dicom_core::value::DataSetSequence;
use dicom_core::{dicom_value, DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::tags;
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};

use super::identity::PatientStudy;

/// Encapsulated STL Storage.
pub const ENCAPSULATED_STL: &str = "1.2.840.10008.5.1.4.1.1.104.3";
/// Secondary Capture Image Storage.
pub const SECONDARY_CAPTURE: &str = "1.2.840.10008.5.1.4.1.1.7";
/// Explicit VR Little Endian, the syntax these objects are written in.
pub const EXPLICIT_VR_LE: &str = "1.2.840.10008.1.2.1";

/// A new UID under the UUID root (PS3.5 B.2: `2.25.` and the UUID as one integer).
pub fn new_uid() -> String {
    format!("2.25.{}", uuid::Uuid::new_v4().as_u128())
}

/// A UID under the same root that is the same for the same `seed` (128 bits of its SHA-256), so
/// that an object sent again after a failed attempt replaces, not duplicates, what arrived.
pub fn uid_for(seed: &str) -> String {
    use sha2::Digest;
    let d = sha2::Sha256::digest(seed.as_bytes());
    let mut b = [0u8; 16];
    b.copy_from_slice(&d[..16]);
    format!("2.25.{}", u128::from_be_bytes(b))
}

/// What every derived object of one result shares.
#[derive(Debug, Clone)]
pub struct DerivedSeries<'a> {
    /// The source's patient and study attributes.
    pub patient_study: &'a PatientStudy,
    /// The source's FrameOfReferenceUID (a new one when the source had none).
    pub frame_of_reference_uid: String,
    /// The new series.
    pub series_instance_uid: String,
    /// Its number.
    pub series_number: u32,
    /// Its description.
    pub series_description: String,
    /// `YYYYMMDD`.
    pub content_date: String,
    /// `HHMMSS`.
    pub content_time: String,
}

/// Why an object could not be made.
#[derive(Debug, thiserror::Error)]
#[error("making a DICOM object: {0}")]
pub struct DerivedError(String);

fn text(tag: dicom_core::Tag, vr: VR, value: &str) -> DataElement<InMemDicomObject> {
    DataElement::new(tag, vr, PrimitiveValue::from(value))
}

fn common(
    s: &DerivedSeries,
    sop_class: &str,
    sop_instance: &str,
    modality: &str,
    instance_number: u32,
) -> InMemDicomObject {
    let mut obj = InMemDicomObject::new_empty();
    for (tag, vr, value) in &s.patient_study.attributes {
        let (Ok(g), Ok(e)) = (
            u16::from_str_radix(&tag[..4.min(tag.len())], 16),
            u16::from_str_radix(tag.get(4..).unwrap_or(""), 16),
        ) else {
            continue;
        };
        let vr = vr.parse::<VR>().unwrap_or(VR::LO);
        obj.put(text(dicom_core::Tag(g, e), vr, value));
    }
    for (tag, vr, value) in [
        (tags::SOP_CLASS_UID, VR::UI, sop_class),
        (tags::SOP_INSTANCE_UID, VR::UI, sop_instance),
        (tags::MODALITY, VR::CS, modality),
        (tags::SERIES_INSTANCE_UID, VR::UI, s.series_instance_uid.as_str()),
        (tags::SERIES_DESCRIPTION, VR::LO, s.series_description.as_str()),
        (tags::FRAME_OF_REFERENCE_UID, VR::UI, s.frame_of_reference_uid.as_str()),
        (tags::CONTENT_DATE, VR::DA, s.content_date.as_str()),
        (tags::CONTENT_TIME, VR::TM, s.content_time.as_str()),
        (tags::MANUFACTURER, VR::LO, "atlasmorph"),
        (tags::MANUFACTURER_MODEL_NAME, VR::LO, "atlasmorph"),
        (tags::DEVICE_SERIAL_NUMBER, VR::LO, "0"),
        (tags::SOFTWARE_VERSIONS, VR::LO, env!("CARGO_PKG_VERSION")),
        (tags::SPECIFIC_CHARACTER_SET, VR::CS, "ISO_IR 192"),
    ] {
        obj.put(text(tag, vr, value));
    }
    obj.put(DataElement::new(tags::SERIES_NUMBER, VR::IS, PrimitiveValue::from(s.series_number.to_string())));
    obj.put(DataElement::new(
        tags::INSTANCE_NUMBER,
        VR::IS,
        PrimitiveValue::from(instance_number.to_string()),
    ));
    // Type 2 attributes of the patient and study modules the source may not have had.
    for (tag, vr) in [
        (tags::PATIENT_NAME, VR::PN),
        (tags::PATIENT_ID, VR::LO),
        (tags::PATIENT_BIRTH_DATE, VR::DA),
        (tags::PATIENT_SEX, VR::CS),
        (tags::STUDY_DATE, VR::DA),
        (tags::STUDY_TIME, VR::TM),
        (tags::STUDY_ID, VR::SH),
        (tags::ACCESSION_NUMBER, VR::SH),
        (tags::REFERRING_PHYSICIAN_NAME, VR::PN),
    ] {
        if obj.get(tag).is_none() {
            obj.put(DataElement::new(tag, vr, PrimitiveValue::Empty));
        }
    }
    obj
}

fn part10(obj: InMemDicomObject) -> Result<Vec<u8>, DerivedError> {
    let file = obj
        .with_meta(FileMetaTableBuilder::new().transfer_syntax(EXPLICIT_VR_LE))
        .map_err(|e| DerivedError(e.to_string()))?;
    let mut out = Vec::new();
    file.write_all(&mut out).map_err(|e| DerivedError(e.to_string()))?;
    Ok(out)
}

/// An Encapsulated STL instance `uid` of `stl` (binary STL bytes, coordinates in mm in the frame
/// of reference), as Part 10 bytes.
pub fn encapsulated_stl(
    s: &DerivedSeries,
    stl: &[u8],
    title: &str,
    uid: &str,
) -> Result<Vec<u8>, DerivedError> {
    if s.patient_study.attributes.iter().all(|(t, _, _)| t != "0020000D") {
        return Err(DerivedError("the source has no StudyInstanceUID".into()));
    }
    let mut obj = common(s, ENCAPSULATED_STL, uid, "M3D", 1);
    let mm = InMemDicomObject::from_element_iter([
        text(tags::CODE_VALUE, VR::SH, "mm"),
        text(tags::CODING_SCHEME_DESIGNATOR, VR::SH, "UCUM"),
        text(tags::CODE_MEANING, VR::LO, "millimeter"),
    ]);
    obj.put(DataElement::new(tags::MEASUREMENT_UNITS_CODE_SEQUENCE, VR::SQ, DataSetSequence::from(vec![mm])));
    obj.put(DataElement::new(
        tags::CONCEPT_NAME_CODE_SEQUENCE,
        VR::SQ,
        DataSetSequence::<InMemDicomObject>::empty(),
    ));
    for (tag, vr, value) in [
        (tags::DOCUMENT_TITLE, VR::ST, title),
        (tags::MIME_TYPE_OF_ENCAPSULATED_DOCUMENT, VR::LO, "model/stl"),
        (tags::BURNED_IN_ANNOTATION, VR::CS, "NO"),
        (tags::ACQUISITION_DATE_TIME, VR::DT, &format!("{}{}", s.content_date, s.content_time)),
    ] {
        obj.put(text(tag, vr, value));
    }
    // An even length (PS3.5 7.1.1): STL bytes are padded with one zero when odd, the length kept.
    let mut doc = stl.to_vec();
    let len = u32::try_from(doc.len()).map_err(|_| DerivedError("STL over 4 GiB".into()))?;
    if doc.len() % 2 == 1 {
        doc.push(0);
    }
    obj.put(DataElement::new(tags::ENCAPSULATED_DOCUMENT_LENGTH, VR::UL, dicom_value!(U32, [len])));
    obj.put(DataElement::new(tags::ENCAPSULATED_DOCUMENT, VR::OB, PrimitiveValue::from(doc)));
    part10(obj)
}

/// A Secondary Capture instance `uid` of an 8-bit RGB picture (`rgb` row by row, `width` ×
/// `height`), as Part 10 bytes.
pub fn secondary_capture(
    s: &DerivedSeries,
    rgb: &[u8],
    (width, height): (u16, u16),
    instance_number: u32,
    uid: &str,
) -> Result<Vec<u8>, DerivedError> {
    if rgb.len() != usize::from(width) * usize::from(height) * 3 {
        return Err(DerivedError(format!("{} bytes for a {width} × {height} RGB picture", rgb.len())));
    }
    let mut obj = common(s, SECONDARY_CAPTURE, uid, "OT", instance_number);
    obj.put(text(tags::CONVERSION_TYPE, VR::CS, "WSD"));
    obj.put(text(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "RGB"));
    obj.put(text(tags::BURNED_IN_ANNOTATION, VR::CS, "NO"));
    for (tag, v) in [
        (tags::SAMPLES_PER_PIXEL, 3u16),
        (tags::PLANAR_CONFIGURATION, 0),
        (tags::ROWS, height),
        (tags::COLUMNS, width),
        (tags::BITS_ALLOCATED, 8),
        (tags::BITS_STORED, 8),
        (tags::HIGH_BIT, 7),
        (tags::PIXEL_REPRESENTATION, 0),
    ] {
        obj.put(DataElement::new(tag, VR::US, dicom_value!(U16, [v])));
    }
    let mut pixels = rgb.to_vec();
    if pixels.len() % 2 == 1 {
        pixels.push(0);
    }
    obj.put(DataElement::new(tags::PIXEL_DATA, VR::OB, PrimitiveValue::from(pixels)));
    part10(obj)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn series(ps: &PatientStudy) -> DerivedSeries<'_> {
        DerivedSeries {
            patient_study: ps,
            frame_of_reference_uid: "1.2.3.4".into(),
            series_instance_uid: new_uid(),
            series_number: 9001,
            series_description: "atlasmorph mesh".into(),
            content_date: "20261218".into(),
            content_time: "120000".into(),
        }
    }

    #[test]
    fn the_stl_object_reads_back_with_its_bytes_and_the_source_study() {
        let ps = PatientStudy {
            attributes: vec![
                ("0020000D".into(), "UI".into(), "1.2.826.0.1.5".into()),
                ("00100020".into(), "LO".into(), "crlab".into()),
            ],
        };
        let stl = vec![7u8; 135];
        let uid = uid_for("export-1/stl");
        assert_eq!(uid, uid_for("export-1/stl"));
        assert_ne!(uid, uid_for("export-2/stl"));
        assert!(crate::io::dicom::identity::is_valid_uid(&uid), "{uid}");
        let bytes = encapsulated_stl(&series(&ps), &stl, "surface", &uid).unwrap();
        let obj = dicom_object::from_reader(&bytes[128..]).unwrap();
        let s = |t| obj.element(t).unwrap().to_str().unwrap().trim_end_matches(['\0', ' ']).to_string();
        assert_eq!(s(tags::SOP_CLASS_UID), ENCAPSULATED_STL);
        assert_eq!(s(tags::SOP_INSTANCE_UID), uid);
        assert_eq!(s(tags::STUDY_INSTANCE_UID), "1.2.826.0.1.5");
        assert_eq!(s(tags::PATIENT_ID), "crlab");
        assert_eq!(s(tags::MODALITY), "M3D");
        assert_eq!(s(tags::FRAME_OF_REFERENCE_UID), "1.2.3.4");
        assert_eq!(obj.element(tags::ENCAPSULATED_DOCUMENT_LENGTH).unwrap().to_int::<u32>().unwrap(), 135);
        let doc = obj.element(tags::ENCAPSULATED_DOCUMENT).unwrap().to_bytes().unwrap();
        assert_eq!(&doc[..135], &stl[..]);
        let units = obj.element(tags::MEASUREMENT_UNITS_CODE_SEQUENCE).unwrap().items().unwrap();
        assert_eq!(units[0].element(tags::CODE_VALUE).unwrap().to_str().unwrap().trim(), "mm");
        assert!(
            encapsulated_stl(&series(&PatientStudy::default()), &stl, "x", &uid).is_err(),
            "no study to go into"
        );
    }

    #[test]
    fn the_secondary_capture_holds_the_picture() {
        let ps = PatientStudy { attributes: vec![("0020000D".into(), "UI".into(), "1.2.5".into())] };
        let rgb: Vec<u8> = (0..3 * 4 * 3).map(|i| i as u8).collect();
        let bytes = secondary_capture(&series(&ps), &rgb, (4, 3), 2, &new_uid()).unwrap();
        let obj = dicom_object::from_reader(&bytes[128..]).unwrap();
        assert_eq!(obj.element(tags::ROWS).unwrap().to_int::<u16>().unwrap(), 3);
        assert_eq!(obj.element(tags::COLUMNS).unwrap().to_int::<u16>().unwrap(), 4);
        assert_eq!(&*obj.element(tags::PIXEL_DATA).unwrap().to_bytes().unwrap(), &rgb[..]);
        assert!(secondary_capture(&series(&ps), &rgb[1..], (4, 3), 2, &new_uid()).is_err());
    }
}
