//! NIfTI-1 and NIfTI-2 reading and writing, with nibabel's rules for what a header means.
//!
//! Reads `.nii`, `.nii.gz`, `.hdr`/`.img` pairs (and `.hdr.gz`/`.img.gz`), both versions, both byte
//! orders, every integer and float voxel type; gzip is recognised by its 1f 8b magic, not by the
//! name. Geometry follows nibabel's `img.affine` (sform if `sform_code` ≠ 0, else qform if
//! `qform_code` ≠ 0, else a pixdim-only fallback) and values nibabel's scaling (`scl_slope` 0 or
//! non-finite = none). NIfTI transforms are RAS; they come out as [`Geometry`] in the **LPS** frame
//! (x and y negated), millimetres. A 4-D or higher image keeps its full `shape` and yields one
//! [`Volume`] per 3-D frame. Voxels become `f32` (scaling computed in `f64`), so 32- and 64-bit
//! integers and `float64` data keep 24 significant bits.
//!
//! ```no_run
//! use atlasmorph::io::nifti::{read_nifti, write_volume, NiftiDtype};
//! let img = read_nifti("brain.nii.gz".as_ref()).unwrap();
//! println!("{:?} {} voxel size {:?} mm", img.shape, img.dtype, img.volume().geometry.spacing);
//! write_volume("copy.nii.gz".as_ref(), img.volume(), NiftiDtype::Float32).unwrap();
//! ```
//!
//! [`Geometry`]: crate::volume::Geometry
//! [`Volume`]: crate::volume::Volume

mod check;
mod displacement;
mod header;
mod read;
mod write;

use std::io::{self, Read};
use std::path::{Path, PathBuf};

pub use check::{check_nifti_file, NiftiCheck};
pub use displacement::{
    displacement_to_nii_bytes, read_displacement, write_displacement, INTENT_DISPVECT, INTENT_VECTOR,
};
pub use header::{
    datatype_name, AffineSource, Endianness, NiftiDtype, NiftiHeader, NIFTI1_HEADER_SIZE, NIFTI2_HEADER_SIZE,
};
pub use read::{MAX_VOXELS, MAX_VOX_OFFSET};
pub use write::{volume_to_nii_bytes, write_volume};

use super::LoadedImage;
use read::{Input, Layout};

/// Why a NIfTI file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum NiftiError {
    /// An error in a named file.
    #[error("{}: {error}", path.display())]
    File {
        /// The file.
        path: PathBuf,
        /// What went wrong in it.
        error: Box<NiftiError>,
    },
    /// The file system refused.
    #[error("{0}")]
    Io(io::Error),
    /// The gzip stream is corrupt or truncated.
    #[error("gzip stream is corrupt or truncated after {offset} decompressed bytes: {source}")]
    Gzip {
        /// Decompressed bytes read before the failure.
        offset: u64,
        /// The decoder's error.
        source: io::Error,
    },
    /// Fewer bytes than a header needs.
    #[error("only {got} bytes: a NIfTI header needs {need}")]
    ShortHeader {
        /// Bytes present.
        got: usize,
        /// 348 (NIfTI-1) or 540 (NIfTI-2).
        need: usize,
    },
    /// `sizeof_hdr` is neither 348 nor 540 in either byte order.
    #[error(
        "not NIfTI: sizeof_hdr (bytes 0-3) is {le} little-endian / {be} big-endian, \
         expected 348 (NIfTI-1) or 540 (NIfTI-2)"
    )]
    NotNifti {
        /// `sizeof_hdr` read little-endian.
        le: i32,
        /// `sizeof_hdr` read big-endian.
        be: i32,
    },
    /// A 348-byte header without NIfTI magic: Analyze 7.5, whose orientation is undefined.
    #[error(
        "Analyze 7.5 header (no NIfTI magic at byte 344, found {magic:?}): its orientation is undefined; \
         convert it to NIfTI"
    )]
    Analyze {
        /// What is at byte 344.
        magic: String,
    },
    /// A NIfTI-2 header with a wrong magic.
    #[error(
        "NIfTI-{version} magic at byte {offset} is {magic:?}, expected \"n+{version}\" or \"ni{version}\""
    )]
    BadMagic {
        /// Header version from `sizeof_hdr`.
        version: u8,
        /// Byte offset of the magic.
        offset: usize,
        /// What is there.
        magic: String,
    },
    /// An invalid `dim` entry.
    #[error("header field dim[{index}] = {value}: {reason}")]
    BadDim {
        /// Index into `dim`.
        index: usize,
        /// Its value.
        value: i64,
        /// What is wrong.
        reason: &'static str,
    },
    /// More voxels than [`MAX_VOXELS`].
    #[error("header claims an image of {dim:?} voxels, more than the limit of {limit} voxels")]
    TooLarge {
        /// `dim[1..=dim[0]]`.
        dim: Vec<i64>,
        /// The limit.
        limit: u64,
    },
    /// A `datatype` atlasmorph does not decode.
    #[error(
        "unsupported datatype {code} ({name}): atlasmorph reads uint8, int8, int16, uint16, int32, uint32, \
         int64, uint64, float32 and float64"
    )]
    UnsupportedDatatype {
        /// The `datatype` code.
        code: i16,
        /// Its name (`"rgb24"`, `"complex64"`, `"unknown"` ...).
        name: &'static str,
    },
    /// `vox_offset` out of range.
    #[error("header field vox_offset = {value} is invalid: it must be between {min} and {max}")]
    BadVoxOffset {
        /// The stored value.
        value: f64,
        /// The smallest valid value (352 for `n+1`, 544 for `n+2`, 0 for a pair).
        min: f64,
        /// [`MAX_VOX_OFFSET`].
        max: u64,
    },
    /// The data block is shorter than the header claims.
    #[error("data block shorter than the header claims: {need} bytes of voxels from byte {offset}, only {got} present")]
    DataTruncated {
        /// Where the data start (`vox_offset`).
        offset: u64,
        /// Bytes the header's shape and type need.
        need: u64,
        /// Bytes present.
        got: u64,
    },
    /// The decompressed stream is longer than allowed (a gzip bomb, or simply too large).
    #[error("the decompressed file exceeds the limit of {limit} bytes")]
    DecompressedTooLarge {
        /// The limit (bytes).
        limit: u64,
    },
    /// The header of a `.hdr`/`.img` pair, given without its image file.
    #[error("header magic {magic:?} means a .hdr/.img pair whose voxels are in the .img file, which was not given")]
    PairInMemory {
        /// `ni1` or `ni2`.
        magic: String,
    },
    /// The other file of a pair is missing.
    #[error("the other file of the .hdr/.img pair is missing (looked for {})", display_paths(.tried))]
    MissingPairFile {
        /// The names tried.
        tried: Vec<PathBuf>,
    },
    /// No transform in the header describes a grid.
    #[error("no usable voxel-to-world transform: {0}")]
    NoGeometry(String),
    /// The qform quaternion is not a unit quaternion.
    #[error("invalid qform quaternion (quatern_b, c, d) = {0:?}: b² + c² + d² must not exceed 1")]
    BadQuaternion([f64; 3]),
    /// A grid too large for NIfTI-1's 16-bit dimensions.
    #[error("grid {shape:?} cannot be written as NIfTI-1: each dimension must be at most 32767")]
    TooLargeForNifti1 {
        /// The grid.
        shape: [usize; 3],
    },
    /// A displacement field whose length does not match its grid.
    #[error("displacement field has {got} vectors but the grid {shape:?} has {want} voxels")]
    FieldSize {
        /// The grid.
        shape: [usize; 3],
        /// Voxels in the grid.
        want: usize,
        /// Vectors given.
        got: usize,
    },
    /// Not a 3-component vector image.
    #[error("not a displacement field: shape {shape:?}, expected [nx, ny, nz, 1, 3]")]
    NotDisplacement {
        /// The stored shape.
        shape: Vec<usize>,
    },
}

fn display_paths(paths: &[PathBuf]) -> String {
    paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
}

fn in_file(path: &Path) -> impl Fn(NiftiError) -> NiftiError + '_ {
    move |error| NiftiError::File { path: path.to_path_buf(), error: Box::new(error) }
}

/// Lower-cased file name, for extension tests.
fn lower_name(path: &Path) -> String {
    path.file_name().map(|n| n.to_string_lossy().to_ascii_lowercase()).unwrap_or_default()
}

/// `path` with its (case-insensitive) suffix `from` replaced by each of `to`, keeping the case of
/// the original suffix (`.HDR` → `.IMG`).
fn siblings(path: &Path, from: &str, to: &[&str]) -> Vec<PathBuf> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let Some(stem) = name.get(..name.len().saturating_sub(from.len())) else { return Vec::new() };
    let upper = name.get(stem.len()..).is_some_and(|s| s.chars().any(|c| c.is_ascii_uppercase()));
    to.iter()
        .map(|t| {
            path.with_file_name(format!(
                "{stem}{}",
                if upper { t.to_ascii_uppercase() } else { t.to_string() }
            ))
        })
        .collect()
}

/// The first existing file of `candidates`, or the "missing" error naming them all.
fn first_existing(candidates: Vec<PathBuf>) -> Result<PathBuf, NiftiError> {
    match candidates.iter().find(|p| p.is_file()) {
        Some(p) => Ok(p.clone()),
        None => Err(NiftiError::MissingPairFile { tried: candidates }),
    }
}

/// The header file for a path: the path itself, or for `x.img[.gz]` its `x.hdr[.gz]`.
fn header_path(path: &Path) -> Result<PathBuf, NiftiError> {
    let name = lower_name(path);
    if name.ends_with(".img") {
        first_existing(siblings(path, ".img", &[".hdr", ".hdr.gz"]))
    } else if name.ends_with(".img.gz") {
        first_existing(siblings(path, ".img.gz", &[".hdr.gz", ".hdr"]))
    } else {
        Ok(path.to_path_buf())
    }
}

/// The image file of a pair's header `x.hdr[.gz]`: `x.img[.gz]`.
fn image_path(header: &Path) -> Result<PathBuf, NiftiError> {
    let name = lower_name(header);
    let candidates = if name.ends_with(".hdr.gz") {
        siblings(header, ".hdr.gz", &[".img.gz", ".img"])
    } else if name.ends_with(".hdr") {
        siblings(header, ".hdr", &[".img", ".img.gz"])
    } else {
        // A pair header under another name: try the usual image names next to it.
        let mut c = siblings(header, "", &[".img", ".img.gz"]);
        if let Some(stem) = header.file_stem() {
            c.push(header.with_file_name(format!("{}.img", stem.to_string_lossy())));
        }
        c
    };
    first_existing(candidates)
}

/// Whether a file looks like NIfTI: its first bytes (after gunzip, if they start 1f 8b) carry a
/// NIfTI-1 or NIfTI-2 `sizeof_hdr` and magic (`n+1`, `ni1`, `n+2`, `ni2`). A `.nii`, `.nii.gz`,
/// `.hdr` or `.hdr.gz` name, or a `.img[.gz]` with a header next to it, also counts, so that a
/// damaged or Analyze file reaches the NIfTI reader and gets its precise error.
pub fn looks_like_nifti(path: &Path) -> io::Result<bool> {
    let name = lower_name(path);
    let by_name = [".nii", ".nii.gz", ".hdr", ".hdr.gz"].iter().any(|e| name.ends_with(e));
    if by_name {
        return Ok(true);
    }
    if (name.ends_with(".img") || name.ends_with(".img.gz")) && header_path(path).is_ok() {
        return Ok(true);
    }
    let mut file = std::fs::File::open(path)?;
    let mut head = [0u8; NIFTI2_HEADER_SIZE];
    let n = read::read_up_to(&mut file, &mut head)?;
    let head = &head[..n];
    if read::is_gzip(head) {
        let mut file = std::fs::File::open(path)?;
        let mut inner = [0u8; NIFTI2_HEADER_SIZE];
        let mut dec = flate2::read::MultiGzDecoder::new(&mut file);
        // A corrupt stream is simply "not NIfTI" here.
        let n = read::read_up_to(&mut dec, &mut inner).unwrap_or(0);
        return Ok(has_nifti_magic(&inner[..n]));
    }
    Ok(has_nifti_magic(head))
}

/// Whether a header block has a NIfTI `sizeof_hdr` and magic.
fn has_nifti_magic(b: &[u8]) -> bool {
    match header::sniff_version(b) {
        Some((1, _)) => matches!(b.get(344..347), Some(b"n+1") | Some(b"ni1")),
        Some((2, _)) => matches!(b.get(4..7), Some(b"n+2") | Some(b"ni2")),
        _ => false,
    }
}

/// Read a NIfTI image: `.nii`, `.nii.gz`, or either file of a `.hdr`/`.img` pair (`.gz` or not).
/// Frames are `f32` after `scl_slope`/`scl_inter`; geometry is LPS mm (see the module docs).
pub fn read_nifti(path: &Path) -> Result<LoadedImage, NiftiError> {
    let hdr_path = header_path(path).map_err(in_file(path))?;
    let mut input = Input::open(&hdr_path).map_err(in_file(&hdr_path))?;
    let (header, already) = input.header().map_err(in_file(&hdr_path))?;
    let layout = Layout::of(&header).map_err(in_file(&hdr_path))?;
    let (raw, files) = if header.is_single_file() {
        (input.data(&already, &layout).map_err(in_file(&hdr_path))?, vec![hdr_path.clone()])
    } else {
        let img_path = image_path(&hdr_path).map_err(in_file(&hdr_path))?;
        let mut img = Input::open(&img_path).map_err(in_file(&img_path))?;
        (img.data(&[], &layout).map_err(in_file(&img_path))?, vec![hdr_path.clone(), img_path])
    };
    read::build_image(&header, &layout, &raw, files).map_err(in_file(&hdr_path))
}

/// Read a single-file NIfTI (`.nii` or `.nii.gz`) held in memory, e.g. an upload. Never panics
/// on malformed input; a `.hdr`/`.img` pair header is [`NiftiError::PairInMemory`].
pub fn read_nifti_bytes(bytes: &[u8]) -> Result<LoadedImage, NiftiError> {
    read::read_single(Input::from_bytes(bytes), Vec::new())
}

/// Read only the header of a NIfTI file (for `x.img[.gz]`, of its `x.hdr[.gz]`); a gzip file is
/// inflated only as far as the header.
pub fn read_nifti_header(path: &Path) -> Result<NiftiHeader, NiftiError> {
    let hdr_path = header_path(path).map_err(in_file(path))?;
    let mut input = Input::open(&hdr_path).map_err(in_file(&hdr_path))?;
    input.header().map(|(h, _)| h).map_err(in_file(&hdr_path))
}

/// Parse the header at the start of in-memory bytes (gzip-wrapped or not).
pub fn read_nifti_header_bytes(bytes: &[u8]) -> Result<NiftiHeader, NiftiError> {
    let mut head = Vec::with_capacity(NIFTI2_HEADER_SIZE);
    if read::is_gzip(bytes) {
        flate2::read::MultiGzDecoder::new(bytes)
            .take(NIFTI2_HEADER_SIZE as u64)
            .read_to_end(&mut head)
            .map_err(|source| NiftiError::Gzip { offset: head.len() as u64, source })?;
    } else {
        head.extend_from_slice(bytes.get(..NIFTI2_HEADER_SIZE).unwrap_or(bytes));
    }
    NiftiHeader::parse(&head)
}
