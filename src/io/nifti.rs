//! NIfTI-1 and NIfTI-2 reading and writing. TODO: filled by the foundation issue (#2).
use std::path::Path;

use super::LoadedImage;

/// NIfTI errors.
#[derive(Debug, thiserror::Error)]
pub enum NiftiError {
    /// Placeholder.
    #[error("NIfTI reading is not implemented yet")]
    NotImplemented,
}

/// Whether a path looks like a NIfTI file (by magic, not only by name).
pub fn looks_like_nifti(_path: &Path) -> std::io::Result<bool> {
    Ok(false)
}

/// Read a NIfTI image.
pub fn read_nifti(_path: &Path) -> Result<LoadedImage, NiftiError> {
    Err(NiftiError::NotImplemented)
}
