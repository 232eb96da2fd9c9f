//! The one error type of the DICOM reader.
//!
//! Every variant names the problem and the file(s) involved (by the label the scan gave them: a path,
//! a `zip/entry` path, or an upload's name). Header values that identify the patient (name, ID, birth
//! date) are never read, so they can never appear here.

use std::path::PathBuf;

/// Why DICOM input could not be scanned or assembled into a volume.
#[derive(Debug, thiserror::Error)]
pub enum DicomError {
    /// The file system refused.
    #[error("{path}: {source}")]
    Io {
        /// The path that failed.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A single file was given and it is not a DICOM Part 10 file.
    #[error("{path}: not a DICOM file ({reason})")]
    NotDicom {
        /// The file.
        path: PathBuf,
        /// Why it was not recognised.
        reason: String,
    },
    /// A folder, zip, DICOMDIR or upload held no DICOM image at all.
    #[error("{path}: no DICOM image found ({skipped} file(s) skipped as not DICOM or not an image)")]
    NoDicomFiles {
        /// What was scanned.
        path: PathBuf,
        /// How many files were looked at and skipped.
        skipped: usize,
    },
    /// A file starts like DICOM (`DICM` magic) but its data set cannot be parsed.
    #[error("{file}: malformed DICOM: {message}")]
    Parse {
        /// The file.
        file: PathBuf,
        /// The parser's complaint (tags and offsets only).
        message: String,
    },
    /// The zip archive itself cannot be read.
    #[error("{path}: unreadable zip archive: {message}")]
    Zip {
        /// The archive.
        path: PathBuf,
        /// What the zip reader said.
        message: String,
    },
    /// The zip archive has more entries than allowed.
    #[error("{path}: zip archive has {entries} entries, more than the limit of {limit}")]
    ZipTooManyEntries {
        /// The archive.
        path: PathBuf,
        /// Entries in its central directory.
        entries: usize,
        /// The configured limit ([`super::ScanLimits::max_zip_entries`]).
        limit: usize,
    },
    /// Decompressing the zip archive would exceed the byte budget (zip bomb guard).
    #[error(
        "{path}: zip archive decompresses to more than the limit of {limit} bytes (stopped at entry {entry})"
    )]
    ZipTooLarge {
        /// The archive.
        path: PathBuf,
        /// The entry being read when the budget ran out.
        entry: String,
        /// The configured limit ([`super::ScanLimits::max_zip_total_bytes`]).
        limit: u64,
    },
    /// A DICOMDIR cannot be interpreted.
    #[error("{path}: invalid DICOMDIR: {message}")]
    DicomDir {
        /// The DICOMDIR file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A required attribute is absent.
    #[error("{file}: missing required attribute {tag}")]
    MissingTag {
        /// The file.
        file: String,
        /// Keyword and tag, e.g. `Rows (0028,0010)`.
        tag: &'static str,
    },
    /// An attribute has a value that cannot be used.
    #[error("{file}: invalid {tag}: {problem}")]
    InvalidTag {
        /// The file (and frame, for multi-frame files).
        file: String,
        /// Keyword and tag.
        tag: &'static str,
        /// What is wrong with it.
        problem: String,
    },
    /// The attributes needed to place the slice in space are absent.
    #[error("{file}: missing geometry attribute(s) {}: cannot place the image in patient space", .tags.join(", "))]
    MissingGeometry {
        /// The file (and frame).
        file: String,
        /// The missing attributes.
        tags: Vec<&'static str>,
    },
    /// Two instances of the series have different Rows × Columns.
    #[error(
        "mixed image sizes in one series: {first} is {first_size:?} (columns × rows) but {other} is {other_size:?}"
    )]
    MixedSize {
        /// The first instance.
        first: String,
        /// Its size `[columns, rows]`.
        first_size: [u16; 2],
        /// An instance that differs.
        other: String,
        /// Its size.
        other_size: [u16; 2],
    },
    /// Two instances of the series have different samples per pixel, bit depth or signedness.
    #[error(
        "mixed pixel formats in one series: {first} stores {first_format} but {other} stores {other_format}"
    )]
    MixedPixelFormat {
        /// The first instance.
        first: String,
        /// Its format, e.g. `1 × uint16`.
        first_format: String,
        /// An instance that differs.
        other: String,
        /// Its format.
        other_format: String,
    },
    /// Two slices of the series have different ImageOrientationPatient.
    #[error(
        "mixed slice orientations in one series (not one stack): {first} has ImageOrientationPatient \
         {first_iop:?} but {other} has {other_iop:?}"
    )]
    MixedOrientation {
        /// The first slice.
        first: String,
        /// Its orientation (row then column direction cosines).
        first_iop: Vec<f64>,
        /// A slice that differs by more than the tolerance (1e-3 per cosine).
        other: String,
        /// Its orientation.
        other_iop: Vec<f64>,
    },
    /// Two slices of the series have different PixelSpacing.
    #[error("mixed pixel spacing in one series: {first} has {first_spacing:?} mm but {other} has {other_spacing:?} mm")]
    MixedPixelSpacing {
        /// The first slice.
        first: String,
        /// Its PixelSpacing (row spacing, column spacing) in mm.
        first_spacing: [f64; 2],
        /// A slice that differs by more than 1e-3 relative.
        other: String,
        /// Its PixelSpacing.
        other_spacing: [f64; 2],
    },
    /// Two slices lie at the same position along the slice normal.
    #[error(
        "duplicate slice position: {first} and {second} are both at {position_mm:.4} mm along the slice normal \
         (the same image twice, or several images per position such as echoes or time points)"
    )]
    DuplicatePosition {
        /// One slice.
        first: String,
        /// The other slice.
        second: String,
        /// Their common projection on the slice normal (mm).
        position_mm: f64,
    },
    /// The series has a gap: one or more slices are missing between two neighbours.
    #[error(
        "missing slice(s): between {before} and {after} the step along the normal is {step_mm:.4} mm, about \
         {missing} slice(s) of the series' {spacing_mm:.4} mm spacing are missing"
    )]
    MissingSlices {
        /// The slice before the gap (sorted along the normal).
        before: String,
        /// The slice after the gap.
        after: String,
        /// The step across the gap (mm).
        step_mm: f64,
        /// The series' usual (median) slice spacing (mm).
        spacing_mm: f64,
        /// Estimated number of missing slices.
        missing: usize,
    },
    /// The steps between slices are not all equal within tolerance.
    #[error(
        "uneven slice spacing: between {before} and {after} the step along the normal is {step_mm:.4} mm but the \
         series' spacing is {spacing_mm:.4} mm; the tolerance is {tolerance_mm:.4} mm ({rule})"
    )]
    UnevenSpacing {
        /// The slice before the odd step.
        before: String,
        /// The slice after it.
        after: String,
        /// The odd step (mm).
        step_mm: f64,
        /// The series' usual (median) spacing (mm).
        spacing_mm: f64,
        /// The allowed deviation (mm).
        tolerance_mm: f64,
        /// Which tolerance applied: `relative 1e-3 of the spacing` or `absolute 0.01 mm`.
        rule: &'static str,
    },
    /// The slice origins do not lie on one straight line (a sheared stack whose shear varies).
    #[error(
        "slice origins are not on one line: between {before} and {after} the in-plane shift is {shift_mm:.4} mm \
         while the series' mean shift is {mean_shift_mm:.4} mm (tolerance {tolerance_mm:.4} mm)"
    )]
    MisalignedSlices {
        /// The slice before the odd step.
        before: String,
        /// The slice after it.
        after: String,
        /// In-plane shift of that step (mm).
        shift_mm: f64,
        /// Mean in-plane shift per step (mm).
        mean_shift_mm: f64,
        /// Allowed deviation (mm).
        tolerance_mm: f64,
    },
    /// The instance has no Pixel Data element.
    #[error("{file}: no pixel data (no (7FE0,0010) Pixel Data element; a header-only or non-image object)")]
    NoPixelData {
        /// The file.
        file: String,
    },
    /// The pixel data is compressed in a transfer syntax this build cannot decode.
    #[error("{file}: unsupported transfer syntax {uid} ({name})")]
    UnsupportedTransferSyntax {
        /// The file.
        file: String,
        /// Transfer syntax UID.
        uid: String,
        /// Its name.
        name: String,
    },
    /// The pixel format is not one this reader handles.
    #[error("{file}: unsupported pixel format: {what}")]
    UnsupportedPixelFormat {
        /// The file.
        file: String,
        /// What is unsupported.
        what: String,
    },
    /// The codec failed on the pixel data.
    #[error("{file}: cannot decode pixel data: {message}")]
    Decode {
        /// The file.
        file: String,
        /// The decoder's complaint.
        message: String,
    },
    /// The decoded pixel data is shorter than Rows × Columns × frames × samples says.
    #[error("{file}: pixel data holds {got} bytes but the header needs {expected}")]
    PixelDataSize {
        /// The file.
        file: String,
        /// Bytes needed.
        expected: u64,
        /// Bytes present.
        got: u64,
    },
    /// The volume would be larger than the reader allows.
    #[error("{what}: {voxels} voxel samples exceed the limit of {limit}")]
    TooLarge {
        /// Series or file.
        what: String,
        /// Samples requested.
        voxels: u64,
        /// Limit.
        limit: u64,
    },
    /// The third-party decoder panicked on this input (caught; the input is malformed).
    #[error("{file}: the DICOM library failed on malformed input ({stage})")]
    LibraryPanic {
        /// The file.
        file: String,
        /// Parsing headers or decoding pixels.
        stage: &'static str,
    },
    /// The series has no instances (an empty candidate).
    #[error("series {0} has no instances")]
    EmptySeries(String),
    /// The assembled grid is not a valid geometry.
    #[error("series {series}: {source}")]
    Geometry {
        /// SeriesInstanceUID.
        series: String,
        /// The geometry check that failed.
        source: crate::volume::GeometryError,
    },
}
