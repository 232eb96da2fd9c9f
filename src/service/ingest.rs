//! Turning a spooled upload into stored volumes (blocking work, run off the async runtime):
//! a NIfTI is checked without decoding and kept as it came; DICOM (a zip, or files) is grouped into
//! series, each decoded once and kept as a float32 NIfTI in the LPS frame.
//!
//! Memory: every DICOM instance is pre-checked before dicom-rs allocates anything from its lengths
//! (`io::dicom`'s preflight), zip entries are spooled to the scratch folder one at a time, headers are
//! parsed [`MAX_PARALLEL_PARSES`] at a time, and each step reserves its estimate from the
//! [`MemoryBudget`] before it allocates: [`SCAN_RESERVE`] for the headers, then
//! [`decode_estimate`] per series.

use std::io::Read;
use std::path::{Path, PathBuf};

use super::budget::MemoryBudget;
use super::error::{ApiError, ApiResult};
use crate::io::dicom::{read_series_with, ScanLimits, SeriesCandidate, MAX_HEADER_BYTES};
use crate::io::nifti::{check_nifti_file, write_volume, NiftiDtype};
use crate::volume::Geometry;

/// Upload limits (from the configuration).
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Largest decompressed size (bytes).
    pub max_decompressed_bytes: u64,
    /// Most voxels per image.
    pub max_voxels: u64,
    /// Most zip entries.
    pub max_zip_entries: u64,
}

/// One image ready to store.
#[derive(Debug)]
pub struct Ingested {
    /// The NIfTI file to store.
    pub file: PathBuf,
    /// Whether it is gzip-compressed.
    pub gzip: bool,
    /// Stored shape.
    pub shape: Vec<usize>,
    /// Grid (LPS mm).
    pub geometry: Geometry,
    /// `nifti` or `dicom`.
    pub format: &'static str,
    /// DICOM Modality.
    pub modality: Option<String>,
    /// DICOM SeriesInstanceUID.
    pub series_instance_uid: Option<String>,
}

/// Whether a file starts like NIfTI (plain or gzip) rather than DICOM or zip.
pub fn sniff_nifti(path: &Path) -> bool {
    let mut head = [0u8; 4];
    let n = std::fs::File::open(path).and_then(|mut f| f.read(&mut head)).unwrap_or(0);
    let h = &head[..n];
    if h.starts_with(&[0x1f, 0x8b]) {
        return true;
    }
    // sizeof_hdr 348 (NIfTI-1) or 540 (NIfTI-2), either byte order.
    matches!(h, [0x5c, 0x01, 0, 0] | [0, 0, 0x01, 0x5c] | [0x1c, 0x02, 0, 0] | [0, 0, 0x02, 0x1c])
}

/// Whether a file starts like a zip archive.
pub fn sniff_zip(path: &Path) -> bool {
    let mut head = [0u8; 4];
    let n = std::fs::File::open(path).and_then(|mut f| f.read(&mut head)).unwrap_or(0);
    head[..n].starts_with(b"PK\x03\x04") || head[..n].starts_with(b"PK\x05\x06")
}

/// Check an uploaded NIfTI file.
pub fn nifti(path: &Path, limits: &Limits) -> ApiResult<Ingested> {
    let check = check_nifti_file(path, limits.max_decompressed_bytes).map_err(ApiError::nifti)?;
    let voxels: u64 = check.shape.iter().map(|&d| d as u64).product();
    if voxels > limits.max_voxels {
        return Err(ApiError::TooManyVoxels { voxels, limit: limits.max_voxels });
    }
    let mut head = [0u8; 2];
    let n = std::fs::File::open(path).and_then(|mut f| f.read(&mut head)).unwrap_or(0);
    Ok(Ingested {
        file: path.to_path_buf(),
        gzip: head[..n] == [0x1f, 0x8b],
        shape: check.shape,
        geometry: check.geometry,
        format: "nifti",
        modality: None,
        series_instance_uid: None,
    })
}

/// Check a zip archive before anything reads it: entry count, declared sizes, and entry names
/// that stay inside their folder.
pub fn check_zip(path: &Path, limits: &Limits) -> ApiResult<()> {
    let file = std::fs::File::open(path).map_err(|e| ApiError::Internal(e.to_string()))?;
    let mut archive = zip::ZipArchive::new(file)
        .map_err(|e| ApiError::InvalidDicom(format!("unreadable zip archive: {e}")))?;
    if archive.len() as u64 > limits.max_zip_entries {
        return Err(ApiError::InvalidRequest(format!(
            "the zip archive has {} entries, more than the limit of {}",
            archive.len(),
            limits.max_zip_entries
        )));
    }
    let mut declared = 0u64;
    for i in 0..archive.len() {
        let entry = archive
            .by_index_raw(i)
            .map_err(|e| ApiError::InvalidDicom(format!("unreadable zip entry {i}: {e}")))?;
        let raw = entry.name_raw();
        let text = String::from_utf8_lossy(raw);
        let escapes = text.starts_with('/')
            || text.starts_with('\\')
            || text.split(['/', '\\']).any(|c| c == "..")
            || text.split(['/', '\\']).next().is_some_and(|c| c.contains(':'));
        if escapes || entry.enclosed_name().is_none() {
            return Err(ApiError::UnsafeZipEntry(text.chars().take(200).collect()));
        }
        declared = declared.saturating_add(entry.size());
        if declared > limits.max_decompressed_bytes {
            return Err(ApiError::DecompressedTooLarge { limit: limits.max_decompressed_bytes });
        }
    }
    Ok(())
}

/// DICOM instances whose headers are parsed at the same time.
pub const MAX_PARALLEL_PARSES: usize = 4;

/// Memory reserved while DICOM headers are parsed: each parse holds at most [`MAX_HEADER_BYTES`]
/// of bytes and about as much again of dicom-rs's object.
pub const SCAN_RESERVE: u64 = (MAX_PARALLEL_PARSES * 2 * MAX_HEADER_BYTES) as u64;

/// An estimate of the peak memory of decoding one series (bytes): the f32 volume (and a second copy
/// per component of colour images), plus, for each instance decoded at once (one per rayon thread),
/// its file, dicom-rs's copy of its pixel data and the decoded stored values (at most 8 bytes each).
pub fn decode_estimate(s: &SeriesCandidate) -> u64 {
    let samples: u64 = s.instances.iter().map(pixel_samples).sum();
    let spp = s.instances.first().map_or(1, |h| u64::from(h.samples_per_pixel.max(1)));
    let volume = samples.saturating_mul(4).saturating_mul(if spp > 1 { 2 } else { 1 });
    let per_instance = s
        .files
        .iter()
        .zip(&s.instances)
        .map(|(f, h)| {
            let file = std::fs::metadata(f).map(|m| m.len()).unwrap_or(0);
            file.saturating_add(h.pixel_data_bytes()).saturating_add(pixel_samples(h).saturating_mul(8))
        })
        .max()
        .unwrap_or(0);
    let at_once = rayon::current_num_threads().min(s.instances.len()).max(1) as u64;
    volume.saturating_add(per_instance.saturating_mul(at_once))
}

fn pixel_samples(h: &crate::io::dicom::InstanceHeader) -> u64 {
    u64::from(h.rows)
        * u64::from(h.columns)
        * u64::from(h.number_of_frames.max(1))
        * u64::from(h.samples_per_pixel.max(1))
}

/// The error with the server's scratch folders taken out of its text (file labels become relative
/// to them, e.g. `parts/part-000003`): no detail sent to a client names a server path.
fn without_paths(e: ApiError, roots: &[&Path]) -> ApiError {
    let strip = |mut text: String| {
        for root in roots {
            let root = root.display().to_string();
            if root.is_empty() {
                continue;
            }
            text = text.replace(&format!("{root}/"), "").replace(&root, "upload");
        }
        text
    };
    match e {
        ApiError::InvalidDicom(text) => ApiError::InvalidDicom(strip(text)),
        other => other,
    }
}

/// Group DICOM input (a zip, a folder of files or one file) into series and decode each into a
/// float32 NIfTI under `out` (zip entries are spooled to `out/entries`). Runs on the blocking pool:
/// it waits there for its share of `budget`.
pub fn dicom(input: &Path, out: &Path, limits: &Limits, budget: &MemoryBudget) -> ApiResult<Vec<Ingested>> {
    let spool = out.join("entries");
    std::fs::create_dir_all(&spool).map_err(|e| ApiError::Internal(format!("{}: {e}", spool.display())))?;
    let scan = ScanLimits {
        max_zip_entries: limits.max_zip_entries as usize,
        max_zip_total_bytes: limits.max_decompressed_bytes,
        spool_dir: Some(spool),
        max_parallel_parses: MAX_PARALLEL_PARSES,
    };
    let reserved = budget.reserve_blocking(SCAN_RESERVE)?;
    // Labels of instances are scratch paths: the client sees them relative to the scratch folder.
    let roots: Vec<&Path> = [Some(out), input.parent()].into_iter().flatten().collect();
    let series = read_series_with(input, &scan).map_err(|e| without_paths(ApiError::dicom(e), &roots))?;
    drop(reserved);
    let mut result = Vec::with_capacity(series.len());
    for (n, s) in series.into_iter().enumerate() {
        let uid = s.series_instance_uid.clone();
        let modality = s.modality.clone();
        let voxels: u64 = s
            .instances
            .iter()
            .map(|h| (h.rows as u64) * (h.columns as u64) * (h.number_of_frames.max(1) as u64))
            .sum();
        if voxels > limits.max_voxels {
            return Err(ApiError::TooManyVoxels { voxels, limit: limits.max_voxels });
        }
        let pixel_bytes: u64 = s.instances.iter().map(|h| h.pixel_data_bytes()).sum();
        if pixel_bytes > limits.max_decompressed_bytes {
            return Err(ApiError::DecompressedTooLarge { limit: limits.max_decompressed_bytes });
        }
        let reserved = budget.reserve_blocking(decode_estimate(&s))?;
        let image = s.load().map_err(|e| without_paths(ApiError::dicom(e), &roots))?;
        let file = out.join(format!("series-{n}.nii"));
        let shape = image.shape.clone();
        let volume = image.into_volume();
        write_volume(&file, &volume, NiftiDtype::Float32).map_err(|e| ApiError::Internal(e.to_string()))?;
        result.push(Ingested {
            file,
            gzip: false,
            shape,
            geometry: volume.geometry.clone(),
            format: "dicom",
            modality: Some(modality),
            series_instance_uid: Some(uid),
        });
        drop(reserved);
    }
    Ok(result)
}
