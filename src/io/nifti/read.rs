//! Reading voxel data: single files and `.hdr`/`.img` pairs, plain or gzip-wrapped, into
//! [`LoadedImage`] frames with LPS geometry.
//!
//! Sizes are checked before anything is allocated: the header's voxel count is bounded by
//! [`MAX_VOXELS`], a plain file's length is compared with what the header needs before its data
//! is read, and a gzip stream is never inflated past `vox_offset` + the voxel bytes the header
//! claims (buffers grow only with bytes that really arrive, so a lying header cannot make the
//! reader allocate more than the stream holds).

use std::fs::File;
use std::io::{self, BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use flate2::read::MultiGzDecoder;
use rayon::prelude::*;

use super::header::{sniff_version, AffineSource, NiftiDtype, NiftiHeader, NIFTI2_HEADER_SIZE};
use super::NiftiError;
use crate::io::{ImageSource, LoadedImage};
use crate::volume::{Geometry, Volume};

/// The largest image accepted, in voxels over all frames (2^31).
pub const MAX_VOXELS: u64 = 1 << 31;
/// The largest accepted `vox_offset` (1 GiB): room for any real extension block.
pub const MAX_VOX_OFFSET: u64 = 1 << 30;
/// Initial buffer reservation when the stream length is unknown (gzip): 64 MiB.
const GZIP_RESERVE: u64 = 1 << 26;

/// What the header says the data block looks like, validated.
#[derive(Debug, Clone)]
pub(crate) struct Layout {
    /// Stored shape, `dim[1..=dim[0]]`.
    pub shape: Vec<usize>,
    /// The 3-D grid of one frame (missing dimensions are 1).
    pub grid: [usize; 3],
    /// Number of 3-D frames (product of dimensions 4 and up).
    pub n_frames: usize,
    /// Voxel type.
    pub dtype: NiftiDtype,
    /// Byte offset of the data.
    pub vox_offset: u64,
    /// Bytes of voxel data.
    pub data_bytes: u64,
}

impl Layout {
    /// Validate shape, type and offset of a parsed header.
    pub(crate) fn of(h: &NiftiHeader) -> Result<Self, NiftiError> {
        let ndim = h.dim[0];
        if !(1..=7).contains(&ndim) {
            return Err(NiftiError::BadDim {
                index: 0,
                value: ndim,
                reason: "the number of dimensions must be 1 to 7",
            });
        }
        let mut shape = Vec::with_capacity(ndim as usize);
        let mut voxels: u128 = 1;
        for (i, &d) in h.dim.iter().enumerate().take(ndim as usize + 1).skip(1) {
            if d < 1 {
                return Err(NiftiError::BadDim {
                    index: i,
                    value: d,
                    reason: "a dimension length must be at least 1",
                });
            }
            voxels = voxels.saturating_mul(d as u128);
            if voxels > MAX_VOXELS as u128 {
                return Err(NiftiError::TooLarge {
                    dim: h.dim[1..=ndim as usize].to_vec(),
                    limit: MAX_VOXELS,
                });
            }
            shape.push(d as usize);
        }
        let dtype = h.dtype()?;
        let mut grid = [1usize; 3];
        for (g, s) in grid.iter_mut().zip(&shape) {
            *g = *s;
        }
        let n_frames = shape.iter().skip(3).product::<usize>();
        let data_bytes = voxels as u64 * dtype.size() as u64;
        let v = h.vox_offset;
        let min = match h.magic.as_str() {
            "n+1" => 352.0,
            "n+2" => (NIFTI2_HEADER_SIZE + 4) as f64,
            _ => 0.0,
        };
        if !v.is_finite() || v < min || v > MAX_VOX_OFFSET as f64 {
            return Err(NiftiError::BadVoxOffset { value: v, min, max: MAX_VOX_OFFSET });
        }
        // nibabel truncates a fractional offset.
        Ok(Self { shape, grid, n_frames, dtype, vox_offset: v as u64, data_bytes })
    }
}

/// A byte stream positioned at the start of a file, with its (decompressed) length when known.
pub(crate) struct Input<'a> {
    reader: Box<dyn Read + 'a>,
    /// Total length for plain (not gzip) input.
    known_len: Option<u64>,
    /// Bytes consumed so far (decompressed).
    pos: u64,
}

impl<'a> Input<'a> {
    /// In-memory bytes, gzip-wrapped if they start with 1f 8b.
    pub(crate) fn from_bytes(bytes: &'a [u8]) -> Self {
        if is_gzip(bytes) {
            Self { reader: Box::new(MultiGzDecoder::new(bytes)), known_len: None, pos: 0 }
        } else {
            Self { reader: Box::new(bytes), known_len: Some(bytes.len() as u64), pos: 0 }
        }
    }

    /// A file, gzip-wrapped if it starts with 1f 8b (whatever its name).
    pub(crate) fn open(path: &Path) -> Result<Input<'static>, NiftiError> {
        let mut f = File::open(path).map_err(NiftiError::Io)?;
        let len = f.metadata().map_err(NiftiError::Io)?.len();
        let mut magic = [0u8; 2];
        let n = read_up_to(&mut f, &mut magic).map_err(NiftiError::Io)?;
        f.seek(SeekFrom::Start(0)).map_err(NiftiError::Io)?;
        if is_gzip(&magic[..n]) {
            Ok(Input { reader: Box::new(MultiGzDecoder::new(f)), known_len: None, pos: 0 })
        } else {
            Ok(Input { reader: Box::new(BufReader::new(f)), known_len: Some(len), pos: 0 })
        }
    }

    fn is_gzip(&self) -> bool {
        self.known_len.is_none()
    }

    /// Bytes consumed so far (decompressed).
    pub(crate) fn position(&self) -> u64 {
        self.pos
    }

    /// The underlying (decompressed) stream.
    pub(crate) fn reader_mut(&mut self) -> &mut (dyn Read + 'a) {
        &mut *self.reader
    }

    /// The error for a failed read at the current position.
    pub(crate) fn stream_error_at(&self, e: io::Error) -> NiftiError {
        self.stream_error(e)
    }

    /// Read up to `buf.len()` bytes (fewer only at the end of the stream).
    fn fill(&mut self, buf: &mut [u8]) -> Result<usize, NiftiError> {
        let n = read_up_to(&mut self.reader, buf).map_err(|e| self.stream_error(e))?;
        self.pos += n as u64;
        Ok(n)
    }

    fn stream_error(&self, e: io::Error) -> NiftiError {
        if self.is_gzip() {
            NiftiError::Gzip { offset: self.pos, source: e }
        } else {
            NiftiError::Io(e)
        }
    }

    /// Read the header block (up to 540 bytes) and parse it; returns the header and the bytes read.
    pub(crate) fn header(&mut self) -> Result<(NiftiHeader, Vec<u8>), NiftiError> {
        let mut buf = vec![0u8; NIFTI2_HEADER_SIZE];
        let mut n = self.fill(&mut buf[..4])?;
        let want = match sniff_version(&buf[..n]) {
            Some((1, _)) => super::header::NIFTI1_HEADER_SIZE,
            _ => NIFTI2_HEADER_SIZE,
        };
        n += self.fill(&mut buf[n..want])?;
        buf.truncate(n);
        Ok((NiftiHeader::parse(&buf)?, buf))
    }

    /// Read the voxel block described by `layout`, given the bytes of this stream already read
    /// (`already`, starting at offset 0).
    pub(crate) fn data(&mut self, already: &[u8], layout: &Layout) -> Result<Vec<u8>, NiftiError> {
        let (start, need) = (layout.vox_offset, layout.data_bytes);
        let truncated = |got: u64| NiftiError::DataTruncated { offset: start, need, got };
        if let Some(len) = self.known_len {
            // Plain input: check the length before reading or allocating anything.
            if len < start.saturating_add(need) {
                return Err(truncated(len.saturating_sub(start)));
            }
        }
        let mut out = Vec::with_capacity(match self.known_len {
            Some(_) => need,
            None => need.min(GZIP_RESERVE),
        } as usize);
        let have = already.len() as u64;
        if start < have {
            let end = have.min(start.saturating_add(need));
            out.extend_from_slice(already.get(start as usize..end as usize).unwrap_or(&[]));
        } else {
            let skip = start.saturating_sub(self.pos);
            let skipped = io::copy(&mut (&mut self.reader).take(skip), &mut io::sink())
                .map_err(|e| self.stream_error(e))?;
            self.pos += skipped;
            if skipped < skip {
                return Err(truncated(0));
            }
        }
        let rest = need - out.len() as u64;
        let got = (&mut self.reader).take(rest).read_to_end(&mut out).map_err(|e| self.stream_error(e))?;
        self.pos += got as u64;
        if (out.len() as u64) < need {
            return Err(truncated(out.len() as u64));
        }
        Ok(out)
    }
}

/// Whether bytes start with the gzip magic 1f 8b.
pub(crate) fn is_gzip(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0x1f, 0x8b])
}

/// `read` until `buf` is full or the stream ends; returns the count.
pub(crate) fn read_up_to<R: Read + ?Sized>(r: &mut R, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

/// The grid geometry (LPS) of a header: nibabel's choice (sform, then qform, then pixdim), except
/// that a transform that cannot describe a grid (singular, not finite, an invalid quaternion) is
/// skipped with a warning in favour of the next one, where nibabel would return it as it is.
pub(crate) fn geometry(h: &NiftiHeader, grid: [usize; 3]) -> Result<(Geometry, AffineSource), NiftiError> {
    let mut problems = Vec::new();
    let mut candidates = Vec::with_capacity(3);
    if h.effective_sform_code() != 0 {
        candidates.push((AffineSource::Sform, Ok(h.sform_affine())));
    }
    if h.effective_qform_code() != 0 {
        candidates.push((AffineSource::Qform, h.qform_affine()));
    }
    candidates.push((AffineSource::Fallback, Ok(h.base_affine())));
    for (source, affine) in candidates {
        match affine.map(|a| Geometry::from_affine_ras(grid, &a)) {
            Ok(Ok(g)) => {
                if !problems.is_empty() {
                    tracing::warn!(?source, problems = %problems.join("; "), "NIfTI transform skipped");
                }
                return Ok((g, source));
            }
            Ok(Err(e)) => problems.push(format!("{source:?}: {e}")),
            Err(e) => problems.push(format!("{source:?}: {e}")),
        }
    }
    Err(NiftiError::NoGeometry(problems.join("; ")))
}

/// Decode the voxel block into one `f32` volume per 3-D frame, applying `scl_slope`/`scl_inter`
/// (in f64) as nibabel does.
pub(crate) fn build_image(
    h: &NiftiHeader,
    layout: &Layout,
    raw: &[u8],
    files: Vec<PathBuf>,
) -> Result<LoadedImage, NiftiError> {
    let (geometry, _) = geometry(h, layout.grid)?;
    let frame_len = geometry.len();
    let frame_bytes = frame_len * layout.dtype.size();
    let big = h.endianness == super::Endianness::Big;
    let scaling = h.scaling();
    let mut frames = Vec::with_capacity(layout.n_frames);
    for t in 0..layout.n_frames {
        let bytes = raw.get(t * frame_bytes..(t + 1) * frame_bytes).ok_or(NiftiError::DataTruncated {
            offset: layout.vox_offset,
            need: layout.data_bytes,
            got: raw.len() as u64,
        })?;
        let mut values = vec![0f32; frame_len];
        decode(layout.dtype, big, bytes, &mut values, scaling);
        frames.push(
            Volume::from_vec(geometry.clone(), values).map_err(|e| NiftiError::NoGeometry(e.to_string()))?,
        );
    }
    Ok(LoadedImage {
        frames,
        shape: layout.shape.clone(),
        dtype: layout.dtype.numpy_name().to_string(),
        source: ImageSource::Nifti { version: h.version, files },
    })
}

/// Values of `bytes` (stored type `dtype`, byte order `big`) into `out`, scaled.
fn decode(dtype: NiftiDtype, big: bool, bytes: &[u8], out: &mut [f32], scaling: Option<(f64, f64)>) {
    macro_rules! conv {
        ($t:ty) => {
            convert::<{ std::mem::size_of::<$t>() }>(bytes, out, scaling, |a| {
                (if big { <$t>::from_be_bytes(a) } else { <$t>::from_le_bytes(a) }) as f64
            })
        };
    }
    match dtype {
        NiftiDtype::UInt8 => conv!(u8),
        NiftiDtype::Int8 => conv!(i8),
        NiftiDtype::Int16 => conv!(i16),
        NiftiDtype::UInt16 => conv!(u16),
        NiftiDtype::Int32 => conv!(i32),
        NiftiDtype::UInt32 => conv!(u32),
        NiftiDtype::Int64 => conv!(i64),
        NiftiDtype::UInt64 => conv!(u64),
        NiftiDtype::Float32 => conv!(f32),
        NiftiDtype::Float64 => conv!(f64),
    }
}

fn convert<const N: usize>(
    bytes: &[u8],
    out: &mut [f32],
    scaling: Option<(f64, f64)>,
    value: impl Fn([u8; N]) -> f64 + Sync,
) {
    const CHUNK: usize = 1 << 16;
    out.par_chunks_mut(CHUNK).zip(bytes.par_chunks(CHUNK * N)).for_each(|(o, b)| {
        for (v, c) in o.iter_mut().zip(b.chunks_exact(N)) {
            let mut a = [0u8; N];
            a.copy_from_slice(c);
            let x = value(a);
            *v = match scaling {
                Some((slope, inter)) => (x * slope + inter) as f32,
                None => x as f32,
            };
        }
    });
}

/// Read a whole single-file NIfTI from an input stream.
pub(crate) fn read_single(mut input: Input, files: Vec<PathBuf>) -> Result<LoadedImage, NiftiError> {
    let (header, already) = input.header()?;
    if !header.is_single_file() {
        return Err(NiftiError::PairInMemory { magic: header.magic });
    }
    let layout = Layout::of(&header)?;
    let raw = input.data(&already, &layout)?;
    build_image(&header, &layout, &raw, files)
}

#[cfg(test)]
mod tests {
    use std::io::Write;

    use super::*;

    /// A minimal NIfTI-1 single file: 2×2×2 uint8, sform = identity (code 1).
    fn tiny(dim: [i16; 8], data: &[u8]) -> Vec<u8> {
        let mut h = vec![0u8; 352];
        h[0..4].copy_from_slice(&348i32.to_le_bytes());
        for (i, d) in dim.iter().enumerate() {
            h[40 + 2 * i..42 + 2 * i].copy_from_slice(&d.to_le_bytes());
        }
        h[70..72].copy_from_slice(&2i16.to_le_bytes());
        h[72..74].copy_from_slice(&8i16.to_le_bytes());
        for i in 0..8 {
            h[76 + 4 * i..80 + 4 * i].copy_from_slice(&1f32.to_le_bytes());
        }
        h[108..112].copy_from_slice(&352f32.to_le_bytes());
        h[254..256].copy_from_slice(&1i16.to_le_bytes());
        for (r, off) in [280usize, 296, 312].iter().enumerate() {
            h[off + 4 * r..off + 4 * r + 4].copy_from_slice(&1f32.to_le_bytes());
        }
        h[344..348].copy_from_slice(b"n+1\0");
        h.extend_from_slice(data);
        h
    }

    /// Counts the compressed bytes a decoder pulls.
    struct Counting<'a> {
        inner: &'a [u8],
        read: std::rc::Rc<std::cell::Cell<usize>>,
    }
    impl Read for Counting<'_> {
        fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
            let n = self.inner.read(buf)?;
            self.read.set(self.read.get() + n);
            Ok(n)
        }
    }

    #[test]
    fn gzip_is_inflated_only_as_far_as_the_header_needs() {
        // Header claims 8 voxels; 64 MiB of zeros follow (a ~64 KiB gzip "bomb").
        let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
        enc.write_all(&tiny([3, 2, 2, 2, 1, 1, 1, 1], &[1, 2, 3, 4, 5, 6, 7, 8])).unwrap();
        let zeros = vec![0u8; 1 << 20];
        for _ in 0..64 {
            enc.write_all(&zeros).unwrap();
        }
        let gz = enc.finish().unwrap();
        let read = std::rc::Rc::new(std::cell::Cell::new(0));
        let counting = BufReader::with_capacity(1024, Counting { inner: &gz, read: read.clone() });
        let input = Input {
            reader: Box::new(flate2::bufread::MultiGzDecoder::new(counting)),
            known_len: None,
            pos: 0,
        };
        let img = read_single(input, vec![]).unwrap();
        assert_eq!(img.frames[0].as_slice(), &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
        // The decoder reads ahead 1 KiB at a time: it stops right after the 8 voxels.
        assert!(gz.len() > 50_000);
        assert!(read.get() < 4096, "pulled {} of {} compressed bytes", read.get(), gz.len());
    }

    #[test]
    fn plain_data_shorter_than_claimed_is_rejected_before_reading() {
        let bytes = tiny([3, 100, 100, 100, 1, 1, 1, 1], &[0; 16]);
        match read_single(Input::from_bytes(&bytes), vec![]) {
            Err(NiftiError::DataTruncated { offset: 352, need: 1_000_000, got: 16 }) => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn absurd_voxel_counts_are_rejected() {
        let bytes = tiny([4, 32767, 32767, 32767, 32767, 1, 1, 1], &[]);
        assert!(matches!(read_single(Input::from_bytes(&bytes), vec![]), Err(NiftiError::TooLarge { .. })));
    }

    #[test]
    fn decode_handles_both_byte_orders_and_scaling() {
        let mut out = [0f32; 2];
        decode(NiftiDtype::Int16, true, &[0x01, 0x00, 0xff, 0xfe], &mut out, None);
        assert_eq!(out, [256.0, -2.0]);
        decode(NiftiDtype::Int16, false, &[0x01, 0x00, 0xff, 0xfe], &mut out, Some((0.5, 10.0)));
        assert_eq!(out, [10.5, (-257.0 * 0.5 + 10.0) as f32]);
        decode(
            NiftiDtype::Float64,
            false,
            &[1.5f64.to_le_bytes(), (-3.25f64).to_le_bytes()].concat(),
            &mut out,
            None,
        );
        assert_eq!(out, [1.5, -3.25]);
    }
}
