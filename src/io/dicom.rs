//! DICOM series assembly. TODO: filled by the foundation issue (#2).
use std::path::Path;

use super::LoadedImage;

/// DICOM errors.
#[derive(Debug, thiserror::Error)]
pub enum DicomError {
    /// Placeholder.
    #[error("DICOM reading is not implemented yet")]
    NotImplemented,
}

/// One series found under a path, not yet decoded.
#[derive(Debug, Clone)]
pub struct SeriesCandidate {
    /// SeriesInstanceUID.
    pub series_instance_uid: String,
}

impl SeriesCandidate {
    /// Decode and assemble the series.
    pub fn load(self) -> Result<LoadedImage, DicomError> {
        Err(DicomError::NotImplemented)
    }
}

/// Scan a path (file, folder, DICOMDIR, zip) and group its instances by series.
pub fn read_series(_path: &Path) -> Result<Vec<SeriesCandidate>, DicomError> {
    Ok(Vec::new())
}
