//! Dense displacement fields in the ITK / ANTs NIfTI layout.
//!
//! What ITK's `NiftiImageIO` writes for a vector image (checked against ITK's sources and
//! changelog: ITK PR #3884, merged January 2023 for ITK 5.4, and Slicer PR #6799 that backported it):
//!
//! * `dim = [5, nx, ny, nz, 1, 3, 1, 1]`: the three components in the 5th dimension, a singleton
//!   4th (time) dimension, so the data are three whole component volumes one after the other.
//! * `intent_code = 1007` (`NIFTI_INTENT_VECTOR`) by default, components **unchanged from ITK's
//!   LPS physical space** (only the sform/qform are converted to RAS). ANTs writes its
//!   `*Warp.nii.gz` through this path, so its warps are LPS vectors with intent 1007.
//! * Only when the image's metadata asks for `intent_code = 1006` (`NIFTI_INTENT_DISPVECT`) does
//!   ITK ≥ 5.4 write RAS components (x and y negated) and, on reading a 1006 file, negate them back
//!   (`ConvertRASDisplacementVectors`, on by default).
//!
//! So atlasmorph writes intent 1007 with LPS components — the file ANTs itself would produce,
//! read correctly by `antsApplyTransforms`, ITK (any version), SimpleITK and nitransforms — and
//! reads 1007 as LPS and 1006 as RAS.

use std::path::Path;

use super::header::NiftiDtype;
use super::write::{header_bytes, write_file, HeaderSpec, NiiStream};
use super::NiftiError;
use crate::volume::Geometry;

/// `NIFTI_INTENT_DISPVECT`: displacement vectors (ITK ≥ 5.4: RAS components on disk).
pub const INTENT_DISPVECT: i32 = 1006;
/// `NIFTI_INTENT_VECTOR`: generic vectors (ITK: LPS components on disk).
pub const INTENT_VECTOR: i32 = 1007;

/// Write a displacement field on `geometry` as ITK / ANTs do (see the module docs).
///
/// `field[i + nx * (j + ny * k)]` is the displacement (LPS, mm) of voxel (i, j, k): i-fastest
/// order, one `[dx, dy, dz]` per voxel. Stored as float32, intent 1007, LPS components; gzip when
/// `path` ends in `.gz`.
pub fn write_displacement(path: &Path, geometry: &Geometry, field: &[[f32; 3]]) -> Result<(), NiftiError> {
    write_file(path, &displacement_stream(geometry, field)?)
}

/// The bytes of an uncompressed `.nii` holding a displacement field (see [`write_displacement`]).
pub fn displacement_to_nii_bytes(geometry: &Geometry, field: &[[f32; 3]]) -> Result<Vec<u8>, NiftiError> {
    Ok(displacement_stream(geometry, field)?.to_vec())
}

/// The file of [`write_displacement`], encoded on demand: element `c·n + v` is component `c` of voxel
/// `v` (three whole component volumes one after the other).
fn displacement_stream<'a>(geometry: &Geometry, field: &'a [[f32; 3]]) -> Result<NiiStream<'a>, NiftiError> {
    let n = geometry.len();
    if field.len() != n {
        return Err(NiftiError::FieldSize { shape: geometry.shape, want: n, got: field.len() });
    }
    let [nx, ny, nz] = geometry.shape;
    let spec = HeaderSpec {
        dim: [5, nx as i64, ny as i64, nz as i64, 1, 3, 1, 1],
        dtype: NiftiDtype::Float32,
        intent_code: INTENT_VECTOR as i16,
    };
    let encode = move |r: std::ops::Range<usize>, out: &mut Vec<u8>| {
        out.reserve(4 * r.len());
        for e in r {
            let v = if n == 0 { 0.0 } else { field[e % n][e / n] };
            out.extend_from_slice(&v.to_le_bytes());
        }
    };
    Ok(NiiStream {
        header: header_bytes(geometry, &spec)?,
        element_bytes: 4,
        elements: 3 * n,
        encode: Box::new(encode),
    })
}

/// Read a displacement field: a NIfTI vector image with 3 components in the 5th dimension
/// (`[nx, ny, nz, 1, 3]`). Returns its grid and one LPS-mm vector per voxel (i-fastest).
///
/// Components are taken as LPS for intent 1007 (and any other intent, as ITK does) and as RAS —
/// x and y negated — for intent 1006, as ITK ≥ 5.4 reads them.
pub fn read_displacement(path: &Path) -> Result<(Geometry, Vec<[f32; 3]>), NiftiError> {
    let header = super::read_nifti_header(path)?;
    let img = super::read_nifti(path)?;
    let in_file = |error| NiftiError::File { path: path.to_path_buf(), error: Box::new(error) };
    let s = &img.shape;
    let is_field = s.len() == 5 && s[3] == 1 && s[4] == 3 && img.frames.len() == 3;
    if !is_field {
        return Err(in_file(NiftiError::NotDisplacement { shape: s.clone() }));
    }
    let ras = header.intent_code == INTENT_DISPVECT;
    let sign = if ras { -1.0 } else { 1.0 };
    let (x, y, z) = (img.frames[0].as_slice(), img.frames[1].as_slice(), img.frames[2].as_slice());
    let field = x.iter().zip(y).zip(z).map(|((&x, &y), &z)| [sign * x, sign * y, z]).collect();
    Ok((img.frames[0].geometry.clone(), field))
}
