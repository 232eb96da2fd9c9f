//! Checking a single-file NIfTI (`.nii`, `.nii.gz`) without decoding its voxels: header, geometry,
//! and that the data block is all there. Memory stays constant whatever the file's size, so an
//! upload can be validated as it is accepted and decoded later by the job that uses it.

use std::io::{self, Read};
use std::path::Path;

use super::read::{geometry, Input, Layout};
use super::{in_file, NiftiError};
use crate::volume::Geometry;

/// What a check of a NIfTI file found.
#[derive(Debug, Clone)]
pub struct NiftiCheck {
    /// 1 or 2.
    pub version: u8,
    /// The stored shape, all dimensions.
    pub shape: Vec<usize>,
    /// The 3-D grid in the LPS world frame (mm).
    pub geometry: Geometry,
    /// The stored type in numpy spelling (`int16`, `float32`, …).
    pub dtype: String,
    /// Decompressed length of the file (bytes).
    pub decompressed_bytes: u64,
}

/// Check a single-file NIfTI: parse the header, build the LPS geometry and read (and count) the
/// whole decompressed stream, so that a truncated file or corrupt gzip stream is an error.
/// `max_decompressed` bounds the decompressed length ([`NiftiError::DecompressedTooLarge`]), so a
/// gzip bomb stops after that many bytes.
pub fn check_nifti_file(path: &Path, max_decompressed: u64) -> Result<NiftiCheck, NiftiError> {
    let mut input = Input::open(path).map_err(in_file(path))?;
    let (header, already) = input.header().map_err(in_file(path))?;
    if !header.is_single_file() {
        return Err(in_file(path)(NiftiError::PairInMemory { magic: header.magic.clone() }));
    }
    let layout = Layout::of(&header).map_err(in_file(path))?;
    let (geometry, _) = geometry(&header, layout.grid).map_err(in_file(path))?;
    let total = input.count_rest(max_decompressed).map_err(in_file(path))? + already.len() as u64;
    let end = layout.vox_offset.saturating_add(layout.data_bytes);
    if total < end {
        return Err(in_file(path)(NiftiError::DataTruncated {
            offset: layout.vox_offset,
            need: layout.data_bytes,
            got: total.saturating_sub(layout.vox_offset),
        }));
    }
    Ok(NiftiCheck {
        version: if header.magic.contains('2') { 2 } else { 1 },
        shape: layout.shape,
        geometry,
        dtype: layout.dtype.numpy_name().to_string(),
        decompressed_bytes: total,
    })
}

impl Input<'_> {
    /// Read the rest of the stream, counting bytes, up to `limit` in all (header included).
    pub(crate) fn count_rest(&mut self, limit: u64) -> Result<u64, NiftiError> {
        let budget = limit.saturating_sub(self.position()).saturating_add(1);
        let n = io::copy(&mut self.reader_mut().take(budget), &mut io::sink())
            .map_err(|e| self.stream_error_at(e))?;
        if self.position() + n > limit {
            return Err(NiftiError::DecompressedTooLarge { limit });
        }
        Ok(n)
    }
}
