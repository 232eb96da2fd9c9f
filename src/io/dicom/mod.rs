//! DICOM input: find instances, group them into series, assemble a series into an f32 volume in the
//! LPS world frame (mm).
//!
//! - `scan`: a single file, a folder (recursive), a DICOMDIR (its referenced files), a `.zip` (entries
//!   read in memory or spooled to a folder, with entry-count and decompressed-size limits), or uploaded
//!   bytes. Every instance is pre-checked (`preflight`) before dicom-rs reads it, so a length field
//!   claiming gigabytes fails without allocating them. Files that are not
//!   DICOM are skipped and listed ([`SeriesCandidate::skipped`]), unless nothing is DICOM.
//! - [`series`]: grouping by SeriesInstanceUID, sorting along the slice normal, spacing from
//!   ImagePositionPatient, and the checks that reject a series which is not one even stack.
//! - [`pixels`]: decoding the stored values of an instance (every transfer syntax this build of
//!   dicom-rs decodes; JPEG-LS is not among them, see [`pixels`]).
//! - `enhanced`: enhanced multi-frame instances, one frame per slice, from the functional groups.
//!
//! Listing is cheap: [`read_series`] parses headers only (up to the Pixel Data); pixels are decoded by
//! [`SeriesCandidate::load`].
//!
//! ```no_run
//! use atlasmorph::io::dicom::read_series;
//! let series = read_series(std::path::Path::new("ct_folder"))?;
//! for s in &series {
//!     println!("{} {} {} files", s.series_instance_uid, s.modality, s.files.len());
//! }
//! let image = series.into_iter().next().unwrap().load()?;
//! println!("{:?} voxels, spacing {:?} mm", image.shape, image.volume().geometry.spacing);
//! # Ok::<(), atlasmorph::io::dicom::DicomError>(())
//! ```
//!
//! Patient identity attributes (names, IDs, birth dates) are never read by the series assembly, so
//! they can never reach a listing, a log line or an error message. [`identity`] reads the few that a
//! result sent back into a PACS must copy, into a type that never prints them.

mod codecs;
pub mod derived;
mod enhanced;
mod error;
mod header;
pub mod identity;
mod jpeg12;
pub mod pixels;
pub(crate) mod preflight;
mod scan;
pub mod series;
pub mod syntaxes;

use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use error::DicomError;
pub use header::{FrameGeometry, InstanceHeader, Rescale};
pub use pixels::{read_stored_values, stored_values_from_memory, StoredPixels, StoredValues};
pub use preflight::{MAX_HEADER_BYTES, MAX_INFLATED};
pub use scan::{ScanLimits, SkippedFile};

use super::LoadedImage;

/// One series found by a scan, with its instances' headers parsed (no pixels decoded yet).
#[derive(Debug, Clone)]
pub struct SeriesCandidate {
    /// SeriesInstanceUID (0020,000E).
    pub series_instance_uid: String,
    /// Modality (0008,0060) of the first instance, e.g. `CT`, `MR`.
    pub modality: String,
    /// SeriesDescription (0008,103E) of the first instance (may be empty).
    pub series_description: String,
    /// SeriesNumber (0020,0011) of the first instance.
    pub series_number: Option<i64>,
    /// The instance files in scan order (not yet sorted along the normal; [`LoadedImage`]'s source
    /// lists them sorted).
    pub files: Vec<PathBuf>,
    /// The per-instance headers, in the same order as `files`.
    pub instances: Vec<InstanceHeader>,
    /// Files of the same scan that were skipped (not DICOM, not an image, ...), with the reason; the
    /// same list on every candidate of one scan.
    pub skipped: Arc<[SkippedFile]>,
}

impl SeriesCandidate {
    /// Decode and assemble the series into a volume: slices sorted along the normal, LPS geometry,
    /// RescaleSlope/Intercept applied (f32). See [`series`] for the conventions and checks.
    pub fn load(self) -> Result<LoadedImage, DicomError> {
        series::assemble(&self)
    }
}

/// Scan a path (file, folder, DICOMDIR, zip) and group its instances by series, with default limits.
pub fn read_series(path: &Path) -> Result<Vec<SeriesCandidate>, DicomError> {
    read_series_with(path, &ScanLimits::default())
}

/// [`read_series`] with explicit zip limits.
pub fn read_series_with(path: &Path, limits: &ScanLimits) -> Result<Vec<SeriesCandidate>, DicomError> {
    let (inputs, skipped) = scan::collect_path(path, limits)?;
    let (headers, skipped) = scan::parse_all(inputs, skipped, limits.max_parallel_parses)?;
    group(path, headers, skipped)
}

/// Group uploaded files (`(name, bytes)`, e.g. multipart or STOW-RS parts) by series. A zip among them
/// is expanded in memory under the default [`ScanLimits`]. Names only label the files in listings and
/// errors; nothing is written to disk.
pub fn read_series_from_memory(files: Vec<(String, Vec<u8>)>) -> Result<Vec<SeriesCandidate>, DicomError> {
    read_series_from_memory_with(files, &ScanLimits::default())
}

/// [`read_series_from_memory`] with explicit zip limits.
pub fn read_series_from_memory_with(
    files: Vec<(String, Vec<u8>)>,
    limits: &ScanLimits,
) -> Result<Vec<SeriesCandidate>, DicomError> {
    let (inputs, skipped) = scan::collect_memory(files, limits)?;
    let (headers, skipped) = scan::parse_all(inputs, skipped, limits.max_parallel_parses)?;
    group(Path::new("upload"), headers, skipped)
}

/// Group headers by SeriesInstanceUID; series ordered by (SeriesNumber, UID).
fn group(
    what: &Path,
    headers: Vec<InstanceHeader>,
    skipped: Vec<SkippedFile>,
) -> Result<Vec<SeriesCandidate>, DicomError> {
    if headers.is_empty() {
        return Err(DicomError::NoDicomFiles { path: what.to_path_buf(), skipped: skipped.len() });
    }
    let skipped: Arc<[SkippedFile]> = skipped.into();
    let mut out: Vec<SeriesCandidate> = Vec::new();
    let mut index = std::collections::HashMap::new();
    for h in headers {
        let i = *index.entry(h.series_instance_uid.clone()).or_insert_with(|| {
            out.push(SeriesCandidate {
                series_instance_uid: h.series_instance_uid.clone(),
                modality: h.modality.clone(),
                series_description: h.series_description.clone(),
                series_number: h.series_number,
                files: Vec::new(),
                instances: Vec::new(),
                skipped: skipped.clone(),
            });
            out.len() - 1
        });
        out[i].files.push(h.file.clone());
        out[i].instances.push(h);
    }
    out.sort_by(|a, b| {
        (a.series_number.unwrap_or(i64::MAX), &a.series_instance_uid)
            .cmp(&(b.series_number.unwrap_or(i64::MAX), &b.series_instance_uid))
    });
    Ok(out)
}

/// Run a third-party pixel codec (the dicom-rs adapters over jpeg-decoder and OpenJPEG) behind a panic
/// boundary. Last resort: the panics found by the malformed-input tests (dicom-rs's RLE adapter, and its
/// JPEG 2000 adapter on a codestream larger than Rows × Columns) are prevented by our own RLE decoder
/// and a SIZ check, but these codecs are not ours to audit, so a panic still left in them becomes
/// [`DicomError::LibraryPanic`] instead of taking the process down. (Under `cargo fuzz` the panic hook
/// aborts first, so the fuzzer still reports such panics.)
pub(crate) fn guard<T>(
    file: &str,
    stage: &'static str,
    f: impl FnOnce() -> Result<T, DicomError>,
) -> Result<T, DicomError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f))
        .unwrap_or_else(|_| Err(DicomError::LibraryPanic { file: file.to_string(), stage }))
}
