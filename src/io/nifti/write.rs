//! Writing NIfTI-1 single files (`.nii`, or `.nii.gz` when the name ends in `.gz`).
//!
//! Every file gets both transforms, code 1 (scanner anatomical) as ITK writes them: the sform is
//! the grid's full voxel → RAS affine (shear kept), the qform its closest rotation (polar
//! decomposition) as a quaternion with `qfac` = -1 for a left-handed grid. `pixdim[1..=3]` = voxel
//! size (mm), `xyzt_units` = mm, `scl_slope` = 1, `scl_inter` = 0, little-endian, `vox_offset`
//! 352 (no extensions). NIfTI-1 stores the affine as `f32`: a position survives to ~1e-7 relative
//! (≈1e-5 mm at 100 mm from the origin).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};

use flate2::write::GzEncoder;
use flate2::Compression;
use nalgebra::{Matrix3, Matrix4};

use super::header::{NiftiDtype, NIFTI1_HEADER_SIZE};
use super::NiftiError;
use crate::volume::{Geometry, Volume};

/// `vox_offset` of the files written: header (348) + 4 extension bytes.
const VOX_OFFSET: usize = 352;
/// `NIFTI_XFORM_SCANNER_ANAT`.
const XFORM_SCANNER: i16 = 1;
/// `NIFTI_UNITS_MM`.
const UNITS_MM: u8 = 2;
/// gzip level: 1 writes a 226 MB float field ~1.7× faster than 3 for ~25 % larger files (results are
/// written once and read rarely; level 6 would cost ~2× the time of 3 for a few %).
const GZIP_LEVEL: u32 = 1;
/// A member that deflate shrinks by less than this fraction is not worth compressing: the rest of the
/// stream is written as stored deflate blocks (still gzip, CRC-checked, read by every reader). A
/// float displacement field is such data: at level 1 its 226 MB became 238 MB (level 1 is a quick
/// strategy with fixed Huffman codes, which expands data it cannot match).
const GZIP_MIN_SAVING: f64 = 0.1;

/// What goes into a header besides the geometry.
pub(crate) struct HeaderSpec {
    /// `dim[0..8]`.
    pub dim: [i64; 8],
    /// Voxel type.
    pub dtype: NiftiDtype,
    /// `intent_code`.
    pub intent_code: i16,
}

/// Write one volume as a NIfTI-1 file, values converted to `dtype`.
///
/// Integer types round to nearest and clamp to the type's range (NaN → 0), so an `f32` mask of
/// 0/1 written as [`NiftiDtype::UInt8`] stays exact; `Float32` is exact, `Float64` widens.
/// The file is gzip-compressed when `path` ends in `.gz` (e.g. `out.nii.gz`), plain otherwise;
/// it is written to a temporary name next to `path` and renamed, so a reader never sees half a file.
pub fn write_volume(path: &Path, volume: &Volume, dtype: NiftiDtype) -> Result<(), NiftiError> {
    write_file(path, &volume_stream(volume, dtype)?)
}

/// The bytes of an uncompressed `.nii` holding one volume (see [`write_volume`]).
pub fn volume_to_nii_bytes(volume: &Volume, dtype: NiftiDtype) -> Result<Vec<u8>, NiftiError> {
    Ok(volume_stream(volume, dtype)?.to_vec())
}

fn volume_stream(volume: &Volume, dtype: NiftiDtype) -> Result<NiiStream<'_>, NiftiError> {
    let g = &volume.geometry;
    let [nx, ny, nz] = g.shape;
    let spec = HeaderSpec { dim: [3, nx as i64, ny as i64, nz as i64, 1, 1, 1, 1], dtype, intent_code: 0 };
    let values = volume.as_slice();
    Ok(NiiStream {
        header: header_bytes(g, &spec)?,
        element_bytes: dtype.size(),
        elements: values.len(),
        encode: Box::new(move |r, out| encode_values(&values[r], dtype, out)),
    })
}

/// Encodes a range of a file's payload elements, appending their bytes.
type EncodeElements<'a> = Box<dyn Fn(Range<usize>, &mut Vec<u8>) + Sync + 'a>;

/// A NIfTI file as a header and a payload encoded on demand, a range of elements at a time: writing
/// an image never holds a second, encoded copy of it (the 512×512×72 validation subject's
/// displacement field is 226 MB as floats).
pub(crate) struct NiiStream<'a> {
    /// Header and extension bytes (`vox_offset` of them).
    pub header: Vec<u8>,
    /// Bytes per payload element.
    pub element_bytes: usize,
    /// Payload elements.
    pub elements: usize,
    /// Appends the encoding of payload elements `range`.
    pub encode: EncodeElements<'a>,
}

impl NiiStream<'_> {
    fn len(&self) -> usize {
        self.header.len() + self.element_bytes * self.elements
    }

    /// Appends the file's bytes `range` to `out`.
    fn fill(&self, range: Range<usize>, out: &mut Vec<u8>) {
        let h = self.header.len();
        if range.start < h {
            out.extend_from_slice(&self.header[range.start..range.end.min(h)]);
        }
        let (p0, p1) = (range.start.max(h) - h, range.end.max(h) - h);
        if p1 <= p0 {
            return;
        }
        let e = self.element_bytes;
        let (e0, e1) = (p0 / e, p1.div_ceil(e));
        if p0 % e == 0 && p1 % e == 0 {
            (self.encode)(e0..e1, out);
        } else {
            let mut whole = Vec::with_capacity((e1 - e0) * e);
            (self.encode)(e0..e1, &mut whole);
            out.extend_from_slice(&whole[p0 - e0 * e..p1 - e0 * e]);
        }
    }

    /// The whole file's bytes.
    pub(crate) fn to_vec(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.len());
        self.fill(0..self.len(), &mut out);
        out
    }
}

/// Write `file` to `path` (gzip when the name ends in `.gz`) via a temporary file and a rename.
pub(crate) fn write_file(path: &Path, file: &NiiStream) -> Result<(), NiftiError> {
    let io = |e| NiftiError::File { path: path.to_path_buf(), error: Box::new(NiftiError::Io(e)) };
    let tmp = temp_name(path);
    let result = (|| {
        let mut out = BufWriter::new(File::create(&tmp)?);
        if path.to_string_lossy().to_ascii_lowercase().ends_with(".gz") {
            write_gzip_members(&mut out, file)?;
        } else {
            let mut chunk = Vec::with_capacity(GZIP_MEMBER_BYTES);
            for start in (0..file.len()).step_by(GZIP_MEMBER_BYTES) {
                chunk.clear();
                file.fill(start..(start + GZIP_MEMBER_BYTES).min(file.len()), &mut chunk);
                out.write_all(&chunk)?;
            }
        }
        out.into_inner().map_err(|e| e.into_error())?.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)
}

/// Bytes per gzip member of [`write_gzip_members`] (and per write of an uncompressed file).
const GZIP_MEMBER_BYTES: usize = 4 << 20;

/// `file` as a multi-member gzip stream (RFC 1952 §2.2: members concatenated), the members
/// encoded and compressed in parallel, a batch of two per thread at a time (so at most that many
/// members, encoded and compressed, are held). Every gzip reader (zlib's `gzread`, Python's `gzip`,
/// nibabel, ITK) reads the concatenation as one stream, and so does ours (`MultiGzDecoder`).
fn write_gzip_members(out: &mut impl Write, file: &NiiStream) -> std::io::Result<()> {
    use rayon::prelude::*;
    let len = file.len();
    let ranges: Vec<Range<usize>> =
        (0..len).step_by(GZIP_MEMBER_BYTES).map(|s| s..(s + GZIP_MEMBER_BYTES).min(len)).collect();
    let member = |r: &Range<usize>, level: Compression| {
        let mut bytes = Vec::with_capacity(r.len());
        file.fill(r.clone(), &mut bytes);
        let mut enc = GzEncoder::new(Vec::with_capacity(r.len() / 2), level);
        enc.write_all(&bytes)?;
        enc.finish()
    };
    // The first member decides whether the data compresses at all.
    let mut level = Compression::new(GZIP_LEVEL);
    let mut rest = &ranges[..];
    if let Some((first, others)) = ranges.split_first() {
        let mut m = member(first, level)?;
        if (m.len() as f64) > (1.0 - GZIP_MIN_SAVING) * first.len() as f64 {
            level = Compression::none();
            m = member(first, level)?;
        }
        out.write_all(&m)?;
        rest = others;
    }
    let batch = 2 * rayon::current_num_threads().max(1);
    for group in rest.chunks(batch) {
        let members: Vec<std::io::Result<Vec<u8>>> = group.par_iter().map(|r| member(r, level)).collect();
        for m in members {
            out.write_all(&m?)?;
        }
    }
    if len == 0 {
        out.write_all(&GzEncoder::new(Vec::new(), Compression::new(GZIP_LEVEL)).finish()?)?;
    }
    Ok(())
}

fn temp_name(path: &Path) -> PathBuf {
    let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(format!(".partial-{}", std::process::id()));
    path.with_file_name(name)
}

/// Append `values` converted to `dtype` (little-endian).
pub(crate) fn encode_values(values: &[f32], dtype: NiftiDtype, out: &mut Vec<u8>) {
    // Rounded, clamped integer (NaN → 0; `as` saturates at the type's bounds).
    macro_rules! int {
        ($t:ty) => {
            for &v in values {
                let r = if v.is_nan() { 0 as $t } else { (v as f64).round() as $t };
                out.extend_from_slice(&r.to_le_bytes());
            }
        };
    }
    match dtype {
        NiftiDtype::UInt8 => int!(u8),
        NiftiDtype::Int8 => int!(i8),
        NiftiDtype::Int16 => int!(i16),
        NiftiDtype::UInt16 => int!(u16),
        NiftiDtype::Int32 => int!(i32),
        NiftiDtype::UInt32 => int!(u32),
        NiftiDtype::Int64 => int!(i64),
        NiftiDtype::UInt64 => int!(u64),
        NiftiDtype::Float32 => values.iter().for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
        NiftiDtype::Float64 => values.iter().for_each(|&v| out.extend_from_slice(&(v as f64).to_le_bytes())),
    }
}

/// The 352 header + extension bytes for a grid.
pub(crate) fn header_bytes(g: &Geometry, spec: &HeaderSpec) -> Result<Vec<u8>, NiftiError> {
    if g.shape.iter().any(|&n| n > i16::MAX as usize) {
        return Err(NiftiError::TooLargeForNifti1 { shape: g.shape });
    }
    let ras = g.affine_ras();
    let q = Qform::of(&ras);
    let mut h = vec![0u8; VOX_OFFSET];
    let mut put = |off: usize, b: &[u8]| h[off..off + b.len()].copy_from_slice(b);
    put(0, &(NIFTI1_HEADER_SIZE as i32).to_le_bytes());
    for (i, d) in spec.dim.iter().enumerate() {
        put(40 + 2 * i, &(*d as i16).to_le_bytes());
    }
    put(68, &spec.intent_code.to_le_bytes());
    put(70, &spec.dtype.code().to_le_bytes());
    put(72, &((spec.dtype.size() * 8) as i16).to_le_bytes());
    let pixdim = [q.qfac, g.spacing[0], g.spacing[1], g.spacing[2], 1.0, 1.0, 1.0, 1.0];
    for (i, p) in pixdim.iter().enumerate() {
        put(76 + 4 * i, &(*p as f32).to_le_bytes());
    }
    put(108, &(VOX_OFFSET as f32).to_le_bytes());
    put(112, &1f32.to_le_bytes());
    put(116, &0f32.to_le_bytes());
    put(123, &[UNITS_MM]);
    let descrip = b"atlasmorph";
    put(148, descrip);
    put(252, &XFORM_SCANNER.to_le_bytes());
    put(254, &XFORM_SCANNER.to_le_bytes());
    for (i, v) in q.bcd.iter().chain(&q.offset).enumerate() {
        put(256 + 4 * i, &(*v as f32).to_le_bytes());
    }
    for r in 0..3 {
        for c in 0..4 {
            put(280 + 16 * r + 4 * c, &(ras[(r, c)] as f32).to_le_bytes());
        }
    }
    put(344, b"n+1\0");
    // Bytes 348..352: extension flag 0 (none).
    Ok(h)
}

/// qform parameters of an affine: quaternion (b, c, d), offset, qfac.
pub(crate) struct Qform {
    /// `quatern_b/c/d`.
    pub bcd: [f64; 3],
    /// `qoffset_x/y/z` (RAS mm).
    pub offset: [f64; 3],
    /// `pixdim[0]`: 1 for a right-handed grid, -1 for a left-handed one.
    pub qfac: f64,
}

impl Qform {
    /// The qform closest to a voxel → RAS affine: its columns normalised, the third negated when
    /// the determinant is negative (qfac = -1), shear removed by polar decomposition (as nibabel's
    /// `set_qform`), then the quaternion of that rotation with a ≥ 0.
    pub(crate) fn of(ras: &Matrix4<f64>) -> Self {
        let m: Matrix3<f64> = ras.fixed_view::<3, 3>(0, 0).into_owned();
        let mut r = m;
        for c in 0..3 {
            let n = m.column(c).norm();
            if n > 0.0 {
                r.set_column(c, &(m.column(c) / n));
            }
        }
        let qfac = if r.determinant() < 0.0 {
            let c2 = -r.column(2);
            r.set_column(2, &c2);
            -1.0
        } else {
            1.0
        };
        let svd = r.svd(true, true);
        if let (Some(u), Some(v_t)) = (svd.u, svd.v_t) {
            r = u * v_t;
        }
        Self { bcd: rotation_to_quaternion(&r), offset: [ras[(0, 3)], ras[(1, 3)], ras[(2, 3)]], qfac }
    }
}

/// (b, c, d) of the unit quaternion (a ≥ 0) of a proper rotation matrix.
pub(crate) fn rotation_to_quaternion(r: &Matrix3<f64>) -> [f64; 3] {
    let (r11, r12, r13) = (r[(0, 0)], r[(0, 1)], r[(0, 2)]);
    let (r21, r22, r23) = (r[(1, 0)], r[(1, 1)], r[(1, 2)]);
    let (r31, r32, r33) = (r[(2, 0)], r[(2, 1)], r[(2, 2)]);
    let trace = r11 + r22 + r33;
    // Pick the largest of 4a², 4b², 4c², 4d² as the pivot for numerical stability.
    let (a, b, c, d) = if trace > r11.max(r22).max(r33) {
        let a = 0.5 * (1.0 + trace).sqrt();
        (a, (r32 - r23) / (4.0 * a), (r13 - r31) / (4.0 * a), (r21 - r12) / (4.0 * a))
    } else if r11 >= r22 && r11 >= r33 {
        let b = 0.5 * (1.0 + r11 - r22 - r33).sqrt();
        ((r32 - r23) / (4.0 * b), b, (r12 + r21) / (4.0 * b), (r13 + r31) / (4.0 * b))
    } else if r22 >= r33 {
        let c = 0.5 * (1.0 + r22 - r11 - r33).sqrt();
        ((r13 - r31) / (4.0 * c), (r12 + r21) / (4.0 * c), c, (r23 + r32) / (4.0 * c))
    } else {
        let d = 0.5 * (1.0 + r33 - r11 - r22).sqrt();
        ((r21 - r12) / (4.0 * d), (r13 + r31) / (4.0 * d), (r23 + r32) / (4.0 * d), d)
    };
    if a < 0.0 {
        [-b, -c, -d]
    } else {
        [b, c, d]
    }
}

#[cfg(test)]
mod tests {
    use super::super::header::quaternion_to_rotation;
    use super::*;

    /// `bytes` as a stream with no header, one byte per element.
    fn raw(bytes: &[u8]) -> NiiStream<'_> {
        NiiStream {
            header: Vec::new(),
            element_bytes: 1,
            elements: bytes.len(),
            encode: Box::new(move |r, out| out.extend_from_slice(&bytes[r])),
        }
    }

    #[test]
    fn any_byte_range_of_a_stream_is_the_same_range_of_the_whole_file() {
        // A 10-byte header and 4-byte elements: ranges that start and end inside the header, inside
        // an element, and across both.
        let values: Vec<f32> = (0..50).map(|v| v as f32 * 1.5 - 7.0).collect();
        let values = &values;
        let file = NiiStream {
            header: (100..110).collect(),
            element_bytes: 4,
            elements: values.len(),
            encode: Box::new(move |r, out| encode_values(&values[r], NiftiDtype::Float32, out)),
        };
        let whole = file.to_vec();
        let mut expected = file.header.clone();
        values.iter().for_each(|v| expected.extend_from_slice(&v.to_le_bytes()));
        assert_eq!(whole, expected);
        for (a, b) in
            [(0, 3), (3, 10), (7, 13), (10, 14), (11, 17), (13, 210), (0, 210), (209, 210), (50, 50)]
        {
            let mut part = vec![0xAB];
            file.fill(a..b, &mut part);
            assert_eq!(&part[1..], &whole[a..b], "{a}..{b}");
        }
    }

    #[test]
    fn parallel_gzip_members_read_back_as_one_stream() {
        use std::io::Read;
        // 2.5 members' worth of bytes with structure, and the empty input.
        let bytes: Vec<u8> =
            (0..GZIP_MEMBER_BYTES * 5 / 2).map(|i| (i % 251) as u8 ^ (i >> 13) as u8).collect();
        for input in [&bytes[..], &[][..]] {
            let mut gz = Vec::new();
            write_gzip_members(&mut gz, &raw(input)).unwrap();
            let mut back = Vec::new();
            flate2::read::MultiGzDecoder::new(&gz[..]).read_to_end(&mut back).unwrap();
            assert_eq!(back, input);
        }
        let mut gz = Vec::new();
        write_gzip_members(&mut gz, &raw(&bytes)).unwrap();
        // Three members: the gzip magic at the start of each.
        let starts = gz.windows(3).filter(|w| w == &[0x1f, 0x8b, 0x08]).count();
        assert!(starts >= 3, "{starts} members");
    }

    #[test]
    fn data_that_does_not_compress_is_stored_not_inflated() {
        use std::io::Read;
        // Pseudo-random bytes (a float field's mantissas look like this), 2.5 members.
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let bytes: Vec<u8> = (0..GZIP_MEMBER_BYTES * 5 / 2)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 32) as u8
            })
            .collect();
        let mut gz = Vec::new();
        write_gzip_members(&mut gz, &raw(&bytes)).unwrap();
        let mut back = Vec::new();
        flate2::read::MultiGzDecoder::new(&gz[..]).read_to_end(&mut back).unwrap();
        assert_eq!(back, bytes);
        // Stored blocks: a few bytes per 64 KiB block and 18 per member over the data (level 1's
        // quick strategy emits fixed-Huffman blocks, which expand such data).
        let overhead = gz.len() as f64 / bytes.len() as f64 - 1.0;
        assert!(overhead < 0.005, "{overhead}");
    }

    #[test]
    fn quaternion_round_trips_through_rotation() {
        let axes = [
            (0.3f64, [1.0, 2.0, 3.0]),
            (3.1, [0.0, 1.0, 0.0]),
            (2.9, [1.0, -1.0, 0.2]),
            (0.0, [1.0, 0.0, 0.0]),
        ];
        for (angle, axis) in axes {
            let r = nalgebra::Rotation3::from_axis_angle(
                &nalgebra::Unit::new_normalize(nalgebra::Vector3::from(axis)),
                angle,
            );
            let [b, c, d] = rotation_to_quaternion(r.matrix());
            let a = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
            let back = quaternion_to_rotation(a, b, c, d);
            assert!((back - r.matrix()).abs().max() < 1e-12, "angle {angle}");
        }
    }

    #[test]
    fn integers_round_and_clamp() {
        let mut out = Vec::new();
        encode_values(&[-3.0, 0.4, 0.6, 254.5, 300.0, f32::NAN], NiftiDtype::UInt8, &mut out);
        assert_eq!(out, [0, 0, 1, 255, 255, 0]);
        out.clear();
        encode_values(&[-40000.0, -1.5, 40000.0], NiftiDtype::Int16, &mut out);
        assert_eq!(out, [(-32768i16).to_le_bytes(), (-2i16).to_le_bytes(), 32767i16.to_le_bytes()].concat());
    }
}
