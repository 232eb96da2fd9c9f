//! A decoded image as the readers hand it over: one or more 3-D frames plus what the file said.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::volume::Volume;

/// Where an image came from, with the fields `inspect` reports.
#[derive(Debug, Clone, Serialize)]
#[serde(tag = "source", rename_all = "snake_case")]
pub enum ImageSource {
    /// A NIfTI-1 or NIfTI-2 file (`.nii`, `.nii.gz`, `.hdr`/`.img`).
    Nifti {
        /// 1 or 2.
        version: u8,
        /// The files read (header first).
        files: Vec<PathBuf>,
    },
    /// A DICOM series.
    Dicom {
        /// SeriesInstanceUID (0020,000E).
        series_instance_uid: String,
        /// Modality (0008,0060), e.g. `CT`, `MR`.
        modality: String,
        /// The instance files sorted along the slice normal (or the one multi-frame file).
        files: Vec<PathBuf>,
    },
}

/// A decoded image: its frames as volumes (rescaled values, LPS geometry) and how it was stored.
#[derive(Debug, Clone)]
pub struct LoadedImage {
    /// 3-D frames in file order; a 3-D image has one, a 4-D image one per time point / component.
    /// All frames share one geometry. Registration uses frame 0 unless told otherwise.
    pub frames: Vec<Volume>,
    /// The stored shape, all dimensions, as nibabel reports it (e.g. `[64, 64, 10, 5]`).
    pub shape: Vec<usize>,
    /// The stored data type name in numpy spelling (`int16`, `uint8`, `float32`, `rgb24` ...).
    pub dtype: String,
    /// Where it came from.
    pub source: ImageSource,
}

impl LoadedImage {
    /// Min, max and mean over every voxel of every frame (mean accumulated in f64).
    pub fn stats(&self) -> (f64, f64, f64) {
        let (mut lo, mut hi, mut sum, mut n) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64, 0usize);
        for f in &self.frames {
            for &v in f.as_slice() {
                let v = v as f64;
                lo = lo.min(v);
                hi = hi.max(v);
                sum += v;
            }
            n += f.as_slice().len();
        }
        (lo, hi, sum / n.max(1) as f64)
    }

    /// The frame used for registration.
    pub fn volume(&self) -> &Volume {
        &self.frames[0]
    }

    /// Take the first frame.
    pub fn into_volume(mut self) -> Volume {
        self.frames.swap_remove(0)
    }
}

/// Why an image path could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// NIfTI decoding failed.
    #[error(transparent)]
    Nifti(#[from] super::nifti::NiftiError),
    /// DICOM decoding or series assembly failed.
    #[error(transparent)]
    Dicom(#[from] super::dicom::DicomError),
    /// The path holds several DICOM series and none was chosen.
    #[error("{path} holds {} DICOM series; choose one: {}", .series.len(), .series.join(", "))]
    SeveralSeries { path: String, series: Vec<String> },
    /// The path is neither NIfTI nor DICOM.
    #[error("{0}: not a NIfTI file, DICOM file, folder of DICOM files, DICOMDIR or zip")]
    Unrecognised(String),
    /// The file system refused.
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
}

/// Open any image path `inspect` accepts: a NIfTI file (`.nii`, `.nii.gz`, `.hdr`/`.img`), a DICOM
/// file, a folder of DICOM files, a DICOMDIR or a `.zip` of DICOM files. A path with several DICOM
/// series is an error listing them unless `series_uid` picks one.
pub fn open_image(path: &Path, series_uid: Option<&str>) -> Result<LoadedImage, OpenError> {
    let io = |source| OpenError::Io { path: path.display().to_string(), source };
    let meta = std::fs::metadata(path).map_err(io)?;
    if meta.is_file() && super::nifti::looks_like_nifti(path).map_err(io)? {
        return Ok(super::nifti::read_nifti(path)?);
    }
    let mut series = super::dicom::read_series(path)?;
    if series.is_empty() {
        return Err(OpenError::Unrecognised(path.display().to_string()));
    }
    let chosen = match series_uid {
        Some(uid) => series.iter().position(|s| s.series_instance_uid == uid),
        None if series.len() == 1 => Some(0),
        None => None,
    };
    match chosen {
        Some(i) => Ok(series.swap_remove(i).load()?),
        None => Err(OpenError::SeveralSeries {
            path: path.display().to_string(),
            series: series.iter().map(|s| s.series_instance_uid.clone()).collect(),
        }),
    }
}
