//! The NIfTI-1 / NIfTI-2 header: raw fields as stored, and the transforms nibabel derives from them.
//!
//! One parser for both versions: the version and byte order come from `sizeof_hdr` (348 or 540,
//! read little- or big-endian). Fields keep their on-disk values (widened to `f64` / `i64`); the
//! corrections nibabel applies when it loads a header (zero spatial `pixdim` → 1, negative → its
//! absolute value, `qfac` not ±1 → 1, unknown xform codes → 0, non-finite `scl_inter` → 0) are
//! applied by the methods that use those fields, never to the stored values.
//!
//! All affines here are NIfTI's: voxel index → **RAS** millimetres. The reader converts them to
//! the LPS frame of [`crate::volume::Geometry`].

use nalgebra::{Matrix3, Matrix4};
use serde::Serialize;

use super::NiftiError;

/// `sizeof_hdr` of a NIfTI-1 header (bytes).
pub const NIFTI1_HEADER_SIZE: usize = 348;
/// `sizeof_hdr` of a NIfTI-2 header (bytes).
pub const NIFTI2_HEADER_SIZE: usize = 540;

/// Byte order of a header and its voxel data.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Endianness {
    /// Least significant byte first.
    Little,
    /// Most significant byte first.
    Big,
}

impl Endianness {
    /// `"little"` or `"big"`, as nibabel spells it.
    pub fn as_str(self) -> &'static str {
        match self {
            Endianness::Little => "little",
            Endianness::Big => "big",
        }
    }
}

/// The voxel data types atlasmorph reads and writes (NIfTI `datatype` codes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum NiftiDtype {
    /// `DT_UINT8` (2).
    UInt8,
    /// `DT_INT8` (256).
    Int8,
    /// `DT_INT16` (4).
    Int16,
    /// `DT_UINT16` (512).
    UInt16,
    /// `DT_INT32` (8).
    Int32,
    /// `DT_UINT32` (768).
    UInt32,
    /// `DT_INT64` (1024).
    Int64,
    /// `DT_UINT64` (1280).
    UInt64,
    /// `DT_FLOAT32` (16).
    Float32,
    /// `DT_FLOAT64` (64).
    Float64,
}

impl NiftiDtype {
    /// The type of a `datatype` code; codes NIfTI defines but atlasmorph does not decode (binary,
    /// complex, RGB, float128) and unknown codes are [`NiftiError::UnsupportedDatatype`].
    pub fn from_code(code: i16) -> Result<Self, NiftiError> {
        Ok(match code {
            2 => Self::UInt8,
            256 => Self::Int8,
            4 => Self::Int16,
            512 => Self::UInt16,
            8 => Self::Int32,
            768 => Self::UInt32,
            1024 => Self::Int64,
            1280 => Self::UInt64,
            16 => Self::Float32,
            64 => Self::Float64,
            _ => return Err(NiftiError::UnsupportedDatatype { code, name: datatype_name(code) }),
        })
    }

    /// The NIfTI `datatype` code.
    pub fn code(self) -> i16 {
        match self {
            Self::UInt8 => 2,
            Self::Int8 => 256,
            Self::Int16 => 4,
            Self::UInt16 => 512,
            Self::Int32 => 8,
            Self::UInt32 => 768,
            Self::Int64 => 1024,
            Self::UInt64 => 1280,
            Self::Float32 => 16,
            Self::Float64 => 64,
        }
    }

    /// Bytes per voxel.
    pub fn size(self) -> usize {
        match self {
            Self::UInt8 | Self::Int8 => 1,
            Self::Int16 | Self::UInt16 => 2,
            Self::Int32 | Self::UInt32 | Self::Float32 => 4,
            Self::Int64 | Self::UInt64 | Self::Float64 => 8,
        }
    }

    /// The numpy name of the type (`"int16"`, `"float32"` ...), without byte order.
    pub fn numpy_name(self) -> &'static str {
        datatype_name(self.code())
    }
}

/// numpy-style name of any NIfTI `datatype` code (`"unknown"` for codes NIfTI does not define).
pub fn datatype_name(code: i16) -> &'static str {
    match code {
        0 => "unknown",
        1 => "binary",
        2 => "uint8",
        4 => "int16",
        8 => "int32",
        16 => "float32",
        32 => "complex64",
        64 => "float64",
        128 => "rgb24",
        256 => "int8",
        512 => "uint16",
        768 => "uint32",
        1024 => "int64",
        1280 => "uint64",
        1536 => "float128",
        1792 => "complex128",
        2048 => "complex256",
        2304 => "rgba32",
        _ => "unknown",
    }
}

/// Which header transform gave an image its geometry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AffineSource {
    /// `srow_x/y/z` (`sform_code` ≠ 0).
    Sform,
    /// The quaternion, `qoffset` and `pixdim` (`qform_code` ≠ 0).
    Qform,
    /// No usable code: `pixdim` only, centred, x flipped (nibabel's `get_base_affine`).
    Fallback,
}

/// A NIfTI-1 or NIfTI-2 header with its raw on-disk field values.
///
/// NIfTI-1 stores 16-bit integers and 32-bit floats, NIfTI-2 64-bit ones; both are widened here
/// (exactly) so one type serves both. Lengths are in the units `xyzt_units` names (normally mm).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NiftiHeader {
    /// 1 or 2.
    pub version: u8,
    /// Byte order of the header and the voxel data.
    pub endianness: Endianness,
    /// 348 (NIfTI-1) or 540 (NIfTI-2).
    pub sizeof_hdr: i32,
    /// The magic string up to its first NUL: `n+1`, `ni1`, `n+2` or `ni2`.
    pub magic: String,
    /// MRI slice ordering bits (`dim_info`).
    pub dim_info: u8,
    /// `dim[0]` = number of dimensions, `dim[1..=dim[0]]` = their lengths.
    pub dim: [i64; 8],
    /// `intent_p1`, `intent_p2`, `intent_p3`.
    pub intent_p: [f64; 3],
    /// `intent_code` (e.g. 1007 = vector, 1006 = displacement vector).
    pub intent_code: i32,
    /// `intent_name`, trailing NULs removed.
    pub intent_name: String,
    /// `datatype` code.
    pub datatype: i16,
    /// Bits per voxel as stored (nibabel ignores a mismatch with `datatype`; so does atlasmorph).
    pub bitpix: i16,
    /// `slice_start`.
    pub slice_start: i64,
    /// `slice_end`.
    pub slice_end: i64,
    /// `slice_code`.
    pub slice_code: i32,
    /// `pixdim[0]` = qfac, `pixdim[1..=3]` = voxel size, `pixdim[4]` = time step, as stored.
    pub pixdim: [f64; 8],
    /// Byte offset of the voxel data (in the `.img` file for a pair).
    pub vox_offset: f64,
    /// `scl_slope`, as stored (0 or non-finite means no scaling).
    pub scl_slope: f64,
    /// `scl_inter`, as stored.
    pub scl_inter: f64,
    /// `cal_max`.
    pub cal_max: f64,
    /// `cal_min`.
    pub cal_min: f64,
    /// `slice_duration`.
    pub slice_duration: f64,
    /// `toffset`.
    pub toffset: f64,
    /// `xyzt_units`: spatial unit in bits 0–2 (2 = mm), time unit in bits 3–5.
    pub xyzt_units: i32,
    /// `descrip`, trailing NULs removed (embedded NULs kept, as nibabel does).
    pub descrip: String,
    /// `aux_file`, trailing NULs removed.
    pub aux_file: String,
    /// `qform_code` as stored.
    pub qform_code: i32,
    /// `sform_code` as stored.
    pub sform_code: i32,
    /// `quatern_b`, `quatern_c`, `quatern_d`.
    pub quatern: [f64; 3],
    /// `qoffset_x`, `qoffset_y`, `qoffset_z` (RAS mm).
    pub qoffset: [f64; 3],
    /// `srow_x` (RAS mm).
    pub srow_x: [f64; 4],
    /// `srow_y` (RAS mm).
    pub srow_y: [f64; 4],
    /// `srow_z` (RAS mm).
    pub srow_z: [f64; 4],
}

/// Little helper reading fixed-offset fields of a header block in its byte order.
/// Out-of-range reads yield zeros; callers check the block length first.
struct Fields<'a> {
    b: &'a [u8],
    big: bool,
}

impl Fields<'_> {
    fn arr<const N: usize>(&self, off: usize) -> [u8; N] {
        let mut out = [0u8; N];
        if let Some(s) = self.b.get(off..off + N) {
            out.copy_from_slice(s);
        }
        if self.big {
            out.reverse();
        }
        out
    }
    fn u8(&self, off: usize) -> u8 {
        self.b.get(off).copied().unwrap_or(0)
    }
    fn i16(&self, off: usize) -> i16 {
        i16::from_le_bytes(self.arr(off))
    }
    fn i32(&self, off: usize) -> i32 {
        i32::from_le_bytes(self.arr(off))
    }
    fn i64(&self, off: usize) -> i64 {
        i64::from_le_bytes(self.arr(off))
    }
    fn f32(&self, off: usize) -> f64 {
        f32::from_le_bytes(self.arr(off)) as f64
    }
    fn f64(&self, off: usize) -> f64 {
        f64::from_le_bytes(self.arr(off))
    }
    fn text(&self, off: usize, len: usize) -> String {
        let s = self.b.get(off..off + len).unwrap_or(&[]);
        let end = s.iter().rposition(|&c| c != 0).map_or(0, |p| p + 1);
        String::from_utf8_lossy(&s[..end]).into_owned()
    }
    fn magic(&self, off: usize, len: usize) -> String {
        let s = self.b.get(off..off + len).unwrap_or(&[]);
        let end = s.iter().position(|&c| c == 0).unwrap_or(s.len());
        String::from_utf8_lossy(&s[..end]).into_owned()
    }
}

/// Version and byte order from `sizeof_hdr` (the first 4 bytes), if they say NIfTI-1 or NIfTI-2.
pub(crate) fn sniff_version(bytes: &[u8]) -> Option<(u8, Endianness)> {
    let first: [u8; 4] = bytes.get(..4)?.try_into().ok()?;
    let (le, be) = (i32::from_le_bytes(first), i32::from_be_bytes(first));
    match (le, be) {
        (348, _) => Some((1, Endianness::Little)),
        (_, 348) => Some((1, Endianness::Big)),
        (540, _) => Some((2, Endianness::Little)),
        (_, 540) => Some((2, Endianness::Big)),
        _ => None,
    }
}

impl NiftiHeader {
    /// Parse a header from the start of a file (at least 348 bytes for NIfTI-1, 540 for NIfTI-2).
    pub fn parse(bytes: &[u8]) -> Result<Self, NiftiError> {
        let Some((version, endianness)) = sniff_version(bytes) else {
            if bytes.len() < 4 {
                return Err(NiftiError::ShortHeader { got: bytes.len(), need: NIFTI1_HEADER_SIZE });
            }
            let first = [bytes[0], bytes[1], bytes[2], bytes[3]];
            return Err(NiftiError::NotNifti {
                le: i32::from_le_bytes(first),
                be: i32::from_be_bytes(first),
            });
        };
        let need = if version == 1 { NIFTI1_HEADER_SIZE } else { NIFTI2_HEADER_SIZE };
        if bytes.len() < need {
            return Err(NiftiError::ShortHeader { got: bytes.len(), need });
        }
        let f = Fields { b: &bytes[..need], big: endianness == Endianness::Big };
        let header =
            if version == 1 { Self::parse_v1(&f, endianness) } else { Self::parse_v2(&f, endianness) };
        let (ok, offset) = match version {
            1 => (matches!(header.magic.as_str(), "n+1" | "ni1"), 344),
            _ => (matches!(header.magic.as_str(), "n+2" | "ni2"), 4),
        };
        if !ok {
            if version == 1 {
                return Err(NiftiError::Analyze { magic: header.magic });
            }
            return Err(NiftiError::BadMagic { version, offset, magic: header.magic });
        }
        Ok(header)
    }

    fn parse_v1(f: &Fields, endianness: Endianness) -> Self {
        let f32s = |off: usize, n: usize| -> Vec<f64> { (0..n).map(|i| f.f32(off + 4 * i)).collect() };
        let mut dim = [0i64; 8];
        for (i, d) in dim.iter_mut().enumerate() {
            *d = f.i16(40 + 2 * i) as i64;
        }
        let mut pixdim = [0f64; 8];
        pixdim.copy_from_slice(&f32s(76, 8));
        Self {
            version: 1,
            endianness,
            sizeof_hdr: f.i32(0),
            magic: f.magic(344, 4),
            dim_info: f.u8(39),
            dim,
            intent_p: [f.f32(56), f.f32(60), f.f32(64)],
            intent_code: f.i16(68) as i32,
            intent_name: f.text(328, 16),
            datatype: f.i16(70),
            bitpix: f.i16(72),
            slice_start: f.i16(74) as i64,
            slice_end: f.i16(120) as i64,
            slice_code: f.u8(122) as i32,
            pixdim,
            vox_offset: f.f32(108),
            scl_slope: f.f32(112),
            scl_inter: f.f32(116),
            cal_max: f.f32(124),
            cal_min: f.f32(128),
            slice_duration: f.f32(132),
            toffset: f.f32(136),
            xyzt_units: f.u8(123) as i32,
            descrip: f.text(148, 80),
            aux_file: f.text(228, 24),
            qform_code: f.i16(252) as i32,
            sform_code: f.i16(254) as i32,
            quatern: [f.f32(256), f.f32(260), f.f32(264)],
            qoffset: [f.f32(268), f.f32(272), f.f32(276)],
            srow_x: [f.f32(280), f.f32(284), f.f32(288), f.f32(292)],
            srow_y: [f.f32(296), f.f32(300), f.f32(304), f.f32(308)],
            srow_z: [f.f32(312), f.f32(316), f.f32(320), f.f32(324)],
        }
    }

    fn parse_v2(f: &Fields, endianness: Endianness) -> Self {
        let mut dim = [0i64; 8];
        for (i, d) in dim.iter_mut().enumerate() {
            *d = f.i64(16 + 8 * i);
        }
        let mut pixdim = [0f64; 8];
        for (i, p) in pixdim.iter_mut().enumerate() {
            *p = f.f64(104 + 8 * i);
        }
        let row = |off: usize| [f.f64(off), f.f64(off + 8), f.f64(off + 16), f.f64(off + 24)];
        Self {
            version: 2,
            endianness,
            sizeof_hdr: f.i32(0),
            magic: f.magic(4, 8),
            dim_info: f.u8(524),
            dim,
            intent_p: [f.f64(80), f.f64(88), f.f64(96)],
            intent_code: f.i32(504),
            intent_name: f.text(508, 16),
            datatype: f.i16(12),
            bitpix: f.i16(14),
            slice_start: f.i64(224),
            slice_end: f.i64(232),
            slice_code: f.i32(496),
            pixdim,
            // i64 → f64 is exact for every offset the reader accepts (< 2^53).
            vox_offset: f.i64(168) as f64,
            scl_slope: f.f64(176),
            scl_inter: f.f64(184),
            cal_max: f.f64(192),
            cal_min: f.f64(200),
            slice_duration: f.f64(208),
            toffset: f.f64(216),
            xyzt_units: f.i32(500),
            descrip: f.text(240, 80),
            aux_file: f.text(320, 24),
            qform_code: f.i32(344),
            sform_code: f.i32(348),
            quatern: [f.f64(352), f.f64(360), f.f64(368)],
            qoffset: [f.f64(376), f.f64(384), f.f64(392)],
            srow_x: row(400),
            srow_y: row(432),
            srow_z: row(464),
        }
    }

    /// Whether header and data share one file (`n+1`, `n+2`) rather than a `.hdr`/`.img` pair.
    pub fn is_single_file(&self) -> bool {
        self.magic.starts_with("n+")
    }

    /// The voxel data type.
    pub fn dtype(&self) -> Result<NiftiDtype, NiftiError> {
        NiftiDtype::from_code(self.datatype)
    }

    /// `qfac` as nibabel uses it: `pixdim[0]` if it is ±1, else 1.
    pub fn qfac(&self) -> f64 {
        if self.pixdim[0] == -1.0 {
            -1.0
        } else {
            1.0
        }
    }

    /// `pixdim[1..=3]` after nibabel's load-time fix: 0 → 1, negative → absolute value.
    pub fn spatial_pixdim(&self) -> [f64; 3] {
        let fix = |p: f64| if p == 0.0 { 1.0 } else { p.abs() };
        [fix(self.pixdim[1]), fix(self.pixdim[2]), fix(self.pixdim[3])]
    }

    /// The `(slope, intercept)` to apply to stored values, as nibabel does: `None` when the slope
    /// is 0 or not finite, or when the pair is the identity (1, 0); a non-finite intercept is 0.
    pub fn scaling(&self) -> Option<(f64, f64)> {
        let (slope, inter) = (self.scl_slope, self.scl_inter);
        if slope == 0.0 || !slope.is_finite() {
            return None;
        }
        let inter = if inter.is_finite() { inter } else { 0.0 };
        if slope == 1.0 && inter == 0.0 {
            None
        } else {
            Some((slope, inter))
        }
    }

    /// `qform_code` as nibabel uses it (codes outside 0–5 become 0).
    pub fn effective_qform_code(&self) -> i32 {
        valid_xform_code(self.qform_code)
    }

    /// `sform_code` as nibabel uses it (codes outside 0–5 become 0).
    pub fn effective_sform_code(&self) -> i32 {
        valid_xform_code(self.sform_code)
    }

    /// The sform affine (voxel → RAS mm) from `srow_x/y/z`, whatever `sform_code` says
    /// (nibabel's `get_sform()`).
    pub fn sform_affine(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        for (r, row) in [self.srow_x, self.srow_y, self.srow_z].iter().enumerate() {
            for (c, v) in row.iter().enumerate() {
                m[(r, c)] = *v;
            }
        }
        m
    }

    /// The qform affine (voxel → RAS mm) from the quaternion, `qoffset`, `pixdim` and `qfac`,
    /// whatever `qform_code` says (nibabel's `get_qform()`, with its load-time `pixdim` fixes).
    ///
    /// Fails when b² + c² + d² exceeds 1 by more than 3 float32 epsilons (nibabel's threshold) or
    /// a field is not finite.
    pub fn qform_affine(&self) -> Result<Matrix4<f64>, NiftiError> {
        let [b, c, d] = self.quatern;
        if !(b.is_finite() && c.is_finite() && d.is_finite()) || !self.qoffset.iter().all(|v| v.is_finite()) {
            return Err(NiftiError::BadQuaternion(self.quatern));
        }
        let w2 = 1.0 - (b * b + c * c + d * d);
        let a = if w2 < 0.0 {
            if w2 < -3.0 * f32::EPSILON as f64 {
                return Err(NiftiError::BadQuaternion(self.quatern));
            }
            0.0
        } else {
            w2.sqrt()
        };
        let r = quaternion_to_rotation(a, b, c, d);
        let mut vox = self.spatial_pixdim();
        vox[2] *= self.qfac();
        let mut m = Matrix4::identity();
        for row in 0..3 {
            for col in 0..3 {
                m[(row, col)] = r[(row, col)] * vox[col];
            }
            m[(row, 3)] = self.qoffset[row];
        }
        Ok(m)
    }

    /// nibabel's fallback affine when neither code is set (`get_base_affine`): diagonal
    /// `(-pixdim[1], pixdim[2], pixdim[3])` (raw `pixdim`, x flipped as for radiological storage),
    /// origin at the grid centre. Dimensions beyond the image's count as length 1, size 1 mm.
    pub fn base_affine(&self) -> Matrix4<f64> {
        let ndim = self.dim[0].clamp(0, 7) as usize;
        let mut shape = [1.0f64; 3];
        let mut zooms = [1.0f64; 3];
        for i in 0..ndim.min(3) {
            shape[i] = self.dim[i + 1] as f64;
            zooms[i] = self.spatial_pixdim()[i];
        }
        zooms[0] = -zooms[0];
        let mut m = Matrix4::identity();
        for i in 0..3 {
            m[(i, i)] = zooms[i];
            m[(i, 3)] = -(shape[i] - 1.0) / 2.0 * zooms[i];
        }
        m
    }

    /// The transform nibabel reports as `img.affine`: the sform if `sform_code` ≠ 0, else the
    /// qform if `qform_code` ≠ 0, else [`Self::base_affine`].
    pub fn best_affine(&self) -> Result<(Matrix4<f64>, AffineSource), NiftiError> {
        if self.effective_sform_code() != 0 {
            Ok((self.sform_affine(), AffineSource::Sform))
        } else if self.effective_qform_code() != 0 {
            Ok((self.qform_affine()?, AffineSource::Qform))
        } else {
            Ok((self.base_affine(), AffineSource::Fallback))
        }
    }
}

/// NIfTI xform codes 0–4 plus 5 (template, NIfTI 2019); nibabel resets others to 0.
fn valid_xform_code(code: i32) -> i32 {
    if (0..=5).contains(&code) {
        code
    } else {
        0
    }
}

/// Rotation matrix of a quaternion (a, b, c, d), normalised first (nibabel's `quat2mat`).
pub(crate) fn quaternion_to_rotation(a: f64, b: f64, c: f64, d: f64) -> Matrix3<f64> {
    let n = a * a + b * b + c * c + d * d;
    if n < f64::EPSILON {
        return Matrix3::identity();
    }
    let s = 2.0 / n;
    let (x, y, z) = (b * s, c * s, d * s);
    let (wx, wy, wz) = (a * x, a * y, a * z);
    let (xx, xy, xz) = (b * x, b * y, b * z);
    let (yy, yz, zz) = (c * y, c * z, d * z);
    Matrix3::new(
        1.0 - (yy + zz),
        xy - wz,
        xz + wy,
        xy + wz,
        1.0 - (xx + zz),
        yz - wx,
        xz - wy,
        yz + wx,
        1.0 - (xx + yy),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternion_of_180_about_y_flips_x_and_z() {
        // anatomical.nii: (b, c, d) = (0, 1, 0) → a = 0, rotation diag(-1, 1, -1).
        let r = quaternion_to_rotation(0.0, 0.0, 1.0, 0.0);
        assert!((r - Matrix3::from_diagonal(&nalgebra::Vector3::new(-1.0, 1.0, -1.0))).abs().max() < 1e-15);
    }

    #[test]
    fn dtype_codes_round_trip() {
        for code in [2, 256, 4, 512, 8, 768, 1024, 1280, 16, 64] {
            let t = NiftiDtype::from_code(code).unwrap();
            assert_eq!(t.code(), code);
            assert_eq!(t.size() * 8, [8, 8, 16, 16, 32, 32, 64, 64, 32, 64][t as usize]);
        }
        for code in [0, 1, 32, 128, 1536, 1792, 2048, 2304, 7] {
            assert!(matches!(NiftiDtype::from_code(code), Err(NiftiError::UnsupportedDatatype { .. })));
        }
    }

    #[test]
    fn sniff_both_versions_and_byte_orders() {
        assert_eq!(sniff_version(&348i32.to_le_bytes()), Some((1, Endianness::Little)));
        assert_eq!(sniff_version(&348i32.to_be_bytes()), Some((1, Endianness::Big)));
        assert_eq!(sniff_version(&540i32.to_le_bytes()), Some((2, Endianness::Little)));
        assert_eq!(sniff_version(&540i32.to_be_bytes()), Some((2, Endianness::Big)));
        assert_eq!(sniff_version(&[1, 2, 3]), None);
        assert_eq!(sniff_version(&349i32.to_le_bytes()), None);
    }
}
