//! Per-instance header: the attributes series assembly needs, read once without the pixel data.
//!
//! Only technical attributes are read (UIDs, modality, geometry, pixel format, rescale); patient
//! identity attributes are never extracted, so they cannot leak into listings, logs or errors.

use std::fmt;
use std::path::PathBuf;
use std::sync::Arc;

use dicom_core::header::HasLength;
use dicom_dictionary_std::tags;
use dicom_object::{DefaultDicomObject, InMemDicomObject};

use super::enhanced;

/// Where an instance's bytes are: a file on disk (re-read on load) or bytes held in memory
/// (uploads, zip entries).
#[derive(Clone)]
pub(crate) enum Source {
    /// A file on disk.
    File(PathBuf),
    /// Bytes in memory (the whole Part 10 file, preamble included if it had one).
    Memory(Arc<[u8]>),
}

impl fmt::Debug for Source {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Source::File(p) => write!(f, "File({})", p.display()),
            Source::Memory(b) => write!(f, "Memory({} bytes)", b.len()),
        }
    }
}

/// RescaleSlope / RescaleIntercept (0028,1053) / (0028,1052): `value = slope · stored + intercept`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rescale {
    /// Multiplier (1 when absent).
    pub slope: f64,
    /// Offset in output units, e.g. HU (0 when absent).
    pub intercept: f64,
}

impl Default for Rescale {
    fn default() -> Self {
        Self { slope: 1.0, intercept: 0.0 }
    }
}

/// Geometry of one frame of an enhanced multi-frame instance, from its Per-frame Functional Groups
/// (falling back to the Shared Functional Groups). Values are as stored; they are validated on load.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameGeometry {
    /// PlanePositionSequence → ImagePositionPatient (LPS mm, 3 values).
    pub image_position: Option<Vec<f64>>,
    /// PlaneOrientationSequence → ImageOrientationPatient (6 direction cosines).
    pub image_orientation: Option<Vec<f64>>,
    /// PixelMeasuresSequence → PixelSpacing (row spacing, column spacing; mm).
    pub pixel_spacing: Option<Vec<f64>>,
    /// PixelMeasuresSequence → SliceThickness (mm).
    pub slice_thickness: Option<f64>,
    /// PixelValueTransformationSequence → RescaleSlope / RescaleIntercept.
    pub rescale: Option<Rescale>,
}

/// The header attributes of one DICOM instance that listing and assembling a series need.
///
/// Multi-valued geometry attributes are kept as stored (`Vec<f64>`); their arity and values are
/// checked when the series is loaded, so listing never fails on a slice with odd geometry.
#[derive(Debug, Clone)]
pub struct InstanceHeader {
    /// The instance's label: its path, `archive.zip/entry` path, or upload name.
    pub file: PathBuf,
    pub(crate) source: Source,
    /// SOPClassUID (0008,0016), or the file meta MediaStorageSOPClassUID.
    pub sop_class_uid: String,
    /// SOPInstanceUID (0008,0018).
    pub sop_instance_uid: String,
    /// SeriesInstanceUID (0020,000E).
    pub series_instance_uid: String,
    /// SeriesNumber (0020,0011).
    pub series_number: Option<i64>,
    /// Modality (0008,0060).
    pub modality: String,
    /// SeriesDescription (0008,103E).
    pub series_description: String,
    /// InstanceNumber (0020,0013).
    pub instance_number: Option<i64>,
    /// TransferSyntaxUID (0002,0010).
    pub transfer_syntax_uid: String,
    /// Rows (0028,0010): pixels along the IOP column direction (j).
    pub rows: u16,
    /// Columns (0028,0011): pixels along the IOP row direction (i).
    pub columns: u16,
    /// SamplesPerPixel (0028,0002).
    pub samples_per_pixel: u16,
    /// BitsAllocated (0028,0100).
    pub bits_allocated: u16,
    /// BitsStored (0028,0101).
    pub bits_stored: u16,
    /// PixelRepresentation (0028,0103): 0 unsigned, 1 two's complement.
    pub pixel_representation: u16,
    /// PhotometricInterpretation (0028,0004).
    pub photometric_interpretation: String,
    /// NumberOfFrames (0028,0008), 1 when absent.
    pub number_of_frames: u32,
    /// ImagePositionPatient (0020,0032), LPS mm, as stored.
    pub image_position: Option<Vec<f64>>,
    /// ImageOrientationPatient (0020,0037), as stored.
    pub image_orientation: Option<Vec<f64>>,
    /// PixelSpacing (0028,0030): row spacing then column spacing (mm), as stored.
    pub pixel_spacing: Option<Vec<f64>>,
    /// SliceThickness (0018,0050), mm.
    pub slice_thickness: Option<f64>,
    /// SpacingBetweenSlices (0018,0088), mm (informative only; spacing comes from positions).
    pub spacing_between_slices: Option<f64>,
    /// RescaleSlope / RescaleIntercept when present at the top level.
    pub rescale: Option<Rescale>,
    /// Per-frame geometry of an enhanced multi-frame instance (None for classic instances).
    pub frames: Option<Vec<FrameGeometry>>,
}

/// Keyword + tag strings for error messages.
pub(crate) mod names {
    pub const ROWS: &str = "Rows (0028,0010)";
    pub const COLUMNS: &str = "Columns (0028,0011)";
    pub const IPP: &str = "ImagePositionPatient (0020,0032)";
    pub const IOP: &str = "ImageOrientationPatient (0020,0037)";
    pub const PIXEL_SPACING: &str = "PixelSpacing (0028,0030)";
    pub const SERIES_UID: &str = "SeriesInstanceUID (0020,000E)";
    pub const BITS_ALLOCATED: &str = "BitsAllocated (0028,0100)";
    pub const NUMBER_OF_FRAMES: &str = "NumberOfFrames (0028,0008)";
    pub const PER_FRAME: &str = "PerFrameFunctionalGroupsSequence (5200,9230)";
}

/// Why a parsed DICOM object is not an image instance of a series (it is skipped, not an error).
pub(crate) enum NotAnImage {
    /// A DICOMDIR (Media Storage Directory) object.
    DicomDir,
    /// No Rows/Columns: a structured report, presentation state, RT structure set, ...
    NoImage(String),
    /// No SeriesInstanceUID.
    NoSeries,
}

impl fmt::Display for NotAnImage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NotAnImage::DicomDir => write!(f, "DICOMDIR (directory, not an image)"),
            NotAnImage::NoImage(sop) => write!(f, "DICOM object without an image (SOP class {sop})"),
            NotAnImage::NoSeries => write!(f, "DICOM image without {}", names::SERIES_UID),
        }
    }
}

/// SOP Class UID of a DICOMDIR.
pub(crate) const MEDIA_STORAGE_DIRECTORY: &str = "1.2.840.10008.1.3.10";

/// Trimmed string value (DICOM pads with spaces and NULs).
pub(crate) fn string(obj: &InMemDicomObject, tag: dicom_core::Tag) -> Option<String> {
    let s = obj.get(tag)?.to_str().ok()?;
    let s = s.trim_matches(|c: char| c == '\0' || c.is_whitespace());
    Some(s.to_string())
}

/// All numeric values (DS/IS/FD/FL/US...) of an attribute; `Some(vec![])` when present but not numeric,
/// so that load can say "invalid" rather than "missing".
pub(crate) fn floats(obj: &InMemDicomObject, tag: dicom_core::Tag) -> Option<Vec<f64>> {
    let e = obj.get(tag)?;
    if e.value().primitive().is_some_and(|p| p.is_empty()) {
        return None;
    }
    Some(e.to_multi_float64().unwrap_or_default())
}

/// First numeric value of an attribute, if it parses.
pub(crate) fn float(obj: &InMemDicomObject, tag: dicom_core::Tag) -> Option<f64> {
    floats(obj, tag).and_then(|v| v.first().copied())
}

/// Integer value of an attribute, if it parses.
pub(crate) fn int(obj: &InMemDicomObject, tag: dicom_core::Tag) -> Option<i64> {
    let e = obj.get(tag)?;
    e.to_int::<i64>().ok().or_else(|| e.to_float64().ok().filter(|v| v.fract() == 0.0).map(|v| v as i64))
}

/// Rescale slope/intercept of a (sub-)data set, if either is present.
pub(crate) fn rescale(obj: &InMemDicomObject) -> Option<Rescale> {
    let slope = float(obj, tags::RESCALE_SLOPE);
    let intercept = float(obj, tags::RESCALE_INTERCEPT);
    if slope.is_none() && intercept.is_none() {
        return None;
    }
    Some(Rescale { slope: slope.unwrap_or(1.0), intercept: intercept.unwrap_or(0.0) })
}

/// The SOP class of an object: SOPClassUID, else the file meta's MediaStorageSOPClassUID.
pub(crate) fn sop_class(obj: &DefaultDicomObject) -> String {
    string(obj, tags::SOP_CLASS_UID).filter(|s| !s.is_empty()).unwrap_or_else(|| {
        obj.meta().media_storage_sop_class_uid().trim_matches(|c: char| c == '\0' || c == ' ').to_string()
    })
}

/// Extract the header of a parsed object, or say why it is not an image of a series.
pub(crate) fn extract(
    obj: &DefaultDicomObject,
    file: PathBuf,
    source: Source,
) -> Result<InstanceHeader, NotAnImage> {
    let sop_class_uid = sop_class(obj);
    if sop_class_uid == MEDIA_STORAGE_DIRECTORY || obj.get(tags::DIRECTORY_RECORD_SEQUENCE).is_some() {
        return Err(NotAnImage::DicomDir);
    }
    let (Some(rows), Some(columns)) = (int(obj, tags::ROWS), int(obj, tags::COLUMNS)) else {
        return Err(NotAnImage::NoImage(sop_class_uid));
    };
    let series_instance_uid =
        string(obj, tags::SERIES_INSTANCE_UID).filter(|s| !s.is_empty()).ok_or(NotAnImage::NoSeries)?;
    let u16_of = |tag, default: u16| int(obj, tag).and_then(|v| u16::try_from(v).ok()).unwrap_or(default);
    let number_of_frames = int(obj, tags::NUMBER_OF_FRAMES).and_then(|v| u32::try_from(v).ok()).unwrap_or(1);
    let frames = enhanced::frame_geometries(obj);
    Ok(InstanceHeader {
        file,
        source,
        sop_class_uid,
        sop_instance_uid: string(obj, tags::SOP_INSTANCE_UID).unwrap_or_default(),
        series_instance_uid,
        series_number: int(obj, tags::SERIES_NUMBER),
        modality: string(obj, tags::MODALITY).unwrap_or_default(),
        series_description: string(obj, tags::SERIES_DESCRIPTION).unwrap_or_default(),
        instance_number: int(obj, tags::INSTANCE_NUMBER),
        transfer_syntax_uid: obj
            .meta()
            .transfer_syntax()
            .trim_matches(|c: char| c == '\0' || c == ' ')
            .to_string(),
        rows: u16::try_from(rows).unwrap_or(0),
        columns: u16::try_from(columns).unwrap_or(0),
        samples_per_pixel: u16_of(tags::SAMPLES_PER_PIXEL, 1),
        bits_allocated: u16_of(tags::BITS_ALLOCATED, 0),
        bits_stored: u16_of(tags::BITS_STORED, 0),
        pixel_representation: u16_of(tags::PIXEL_REPRESENTATION, 0),
        photometric_interpretation: string(obj, tags::PHOTOMETRIC_INTERPRETATION).unwrap_or_default(),
        number_of_frames,
        image_position: floats(obj, tags::IMAGE_POSITION_PATIENT),
        image_orientation: floats(obj, tags::IMAGE_ORIENTATION_PATIENT),
        pixel_spacing: floats(obj, tags::PIXEL_SPACING),
        slice_thickness: float(obj, tags::SLICE_THICKNESS),
        spacing_between_slices: float(obj, tags::SPACING_BETWEEN_SLICES),
        rescale: rescale(obj),
        frames,
    })
}

impl InstanceHeader {
    /// The pixel format as text, e.g. `1 × uint16` (for error messages).
    pub(crate) fn format_text(&self) -> String {
        format!("{} × {}", self.samples_per_pixel, dtype_name(self.bits_allocated, self.pixel_representation))
    }

    /// The label as a string.
    pub(crate) fn label(&self) -> String {
        self.file.display().to_string()
    }

    /// Bytes of native pixel data the header claims (Rows × Columns × frames × samples × bytes per
    /// sample).
    pub fn pixel_data_bytes(&self) -> u64 {
        u64::from(self.rows)
            * u64::from(self.columns)
            * u64::from(self.number_of_frames.max(1))
            * u64::from(self.samples_per_pixel.max(1))
            * u64::from(self.bits_allocated.max(8)).div_ceil(8)
    }

    /// Most bytes a deflated data set of this instance may inflate to when it is decoded: its pixel
    /// data and [`MAX_HEADER_BYTES`](super::preflight::MAX_HEADER_BYTES) of other elements. A deflate
    /// bomb stops there instead of at the generic 4 GiB.
    pub(crate) fn max_inflated_bytes(&self) -> u64 {
        self.pixel_data_bytes().saturating_add(super::preflight::MAX_HEADER_BYTES as u64 * 2)
    }
}

/// numpy spelling of a stored sample type.
pub(crate) fn dtype_name(bits_allocated: u16, pixel_representation: u16) -> String {
    let signed = pixel_representation == 1;
    match (bits_allocated, signed) {
        (1, _) => "uint8".into(),
        (8, false) => "uint8".into(),
        (8, true) => "int8".into(),
        (16, false) => "uint16".into(),
        (16, true) => "int16".into(),
        (32, false) => "uint32".into(),
        (32, true) => "int32".into(),
        (b, s) => format!("{}{b}", if s { "int" } else { "uint" }),
    }
}
