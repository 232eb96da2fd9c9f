//! Pixel decoding: the STORED sample values of one instance (no rescale, no LUT), for every transfer
//! syntax the dicom-rs registry of this build can decode (native little/big endian, deflate, RLE,
//! JPEG baseline/extended/lossless, JPEG 2000 via OpenJPEG).
//!
//! Values come out as pydicom's `Dataset.pixel_array` gives them: C order `(frames, rows, columns,
//! samples)` with the singleton frame and sample axes dropped; colour interleaved (planar
//! configuration 1 is re-interleaved); JPEG YCbCr converted to RGB by the decoder; signed samples
//! sign-extended from BitsStored and unsigned samples masked to BitsStored; 1-bit samples as 0/1.
//! Siemens mosaics are returned as stored (one 2-D frame of tiles); they are not de-mosaiced.
//!
//! Codecs: native and deflated data sets are dicom-rs's; RLE Lossless and 12-bit JPEG are ours
//! (`codecs`, `jpeg12`); 8-bit JPEG (baseline, lossless) goes through jpeg-decoder and
//! JPEG 2000 through OpenJPEG (after a SIZ check against Rows/Columns). OpenJPEG is the reference C
//! library from the `openjpeg-sys` crate, compiled from its bundled source (no system library); the
//! `openjp2` Rust port is not used: its 0.6.1 trips a std UB check (null pointer to
//! `NonNull::new_unchecked` in `opj_tcd_code_block_dec_deallocate`) on pydicom's `JPEG2000.dcm`.
//! JPEG-LS (…4.80 / …4.81) would need dicom-rs's `charls` feature (CharLS, a C++ library built with
//! cmake); it is not enabled, so those files give [`DicomError::UnsupportedTransferSyntax`] naming the
//! UID and "JPEG-LS".

use std::path::Path;
use std::sync::Arc;

use dicom_dictionary_std::tags;
use dicom_object::DefaultDicomObject;
use dicom_pixeldata::{PixelDecoder, PlanarConfiguration};
use dicom_transfer_syntax_registry::TransferSyntaxIndex;
use dicom_transfer_syntax_registry::TransferSyntaxRegistry;

use super::header::{dtype_name, int, names, Source};
use super::preflight::MAX_INFLATED;
use super::scan::{error_chain, parse_source};
use super::{codecs, jpeg12};
use super::{guard, DicomError};

/// Most samples (rows × columns × frames × samples per pixel) one instance or series may hold:
/// 2^30, i.e. 4 GiB as f32. Checked before anything is allocated.
pub const MAX_SAMPLES: u64 = 1 << 30;

/// Stored sample values in their stored type.
#[derive(Debug, Clone, PartialEq)]
pub enum StoredValues {
    /// `uint8` (8-bit unsigned, and 1-bit samples as 0/1).
    U8(Vec<u8>),
    /// `int8`.
    I8(Vec<i8>),
    /// `uint16`.
    U16(Vec<u16>),
    /// `int16`.
    I16(Vec<i16>),
    /// `uint32`.
    U32(Vec<u32>),
    /// `int32`.
    I32(Vec<i32>),
}

impl StoredValues {
    /// Number of samples.
    pub fn len(&self) -> usize {
        match self {
            StoredValues::U8(v) => v.len(),
            StoredValues::I8(v) => v.len(),
            StoredValues::U16(v) => v.len(),
            StoredValues::I16(v) => v.len(),
            StoredValues::U32(v) => v.len(),
            StoredValues::I32(v) => v.len(),
        }
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Sample `n` as f64 (None past the end).
    #[inline]
    pub fn get(&self, n: usize) -> Option<f64> {
        Some(match self {
            StoredValues::U8(v) => *v.get(n)? as f64,
            StoredValues::I8(v) => *v.get(n)? as f64,
            StoredValues::U16(v) => *v.get(n)? as f64,
            StoredValues::I16(v) => *v.get(n)? as f64,
            StoredValues::U32(v) => *v.get(n)? as f64,
            StoredValues::I32(v) => *v.get(n)? as f64,
        })
    }

    /// All samples as little-endian bytes of their type (what `numpy.ndarray.tobytes()` gives on x86).
    pub fn to_le_bytes(&self) -> Vec<u8> {
        match self {
            StoredValues::U8(v) => v.clone(),
            StoredValues::I8(v) => v.iter().map(|x| *x as u8).collect(),
            StoredValues::U16(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            StoredValues::I16(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            StoredValues::U32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            StoredValues::I32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }
}

/// The decoded stored values of one instance.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredPixels {
    /// C-order shape as pydicom reports it: `[rows, columns]`, `[frames, rows, columns]`, with a
    /// trailing samples axis when SamplesPerPixel > 1.
    pub shape: Vec<usize>,
    /// Stored type in numpy spelling (`uint16`, `int16`, `uint8` ...).
    pub dtype: String,
    /// Rows (0028,0010).
    pub rows: usize,
    /// Columns (0028,0011).
    pub columns: usize,
    /// Frames decoded.
    pub frames: usize,
    /// Samples per pixel.
    pub samples_per_pixel: usize,
    /// Photometric interpretation of the decoded values (`RGB` after a colour JPEG decode).
    pub photometric_interpretation: String,
    /// Transfer syntax of the file.
    pub transfer_syntax_uid: String,
    /// Values, frame by frame, row by row, pixel by pixel, sample by sample.
    pub values: StoredValues,
}

impl StoredPixels {
    /// Samples in one frame.
    pub fn frame_len(&self) -> usize {
        self.rows * self.columns * self.samples_per_pixel
    }

    /// Min, max and mean of all samples (mean accumulated in f64).
    pub fn stats(&self) -> (f64, f64, f64) {
        let (mut lo, mut hi, mut sum) = (f64::INFINITY, f64::NEG_INFINITY, 0.0);
        let n = self.values.len();
        for i in 0..n {
            let v = self.values.get(i).unwrap_or(0.0);
            lo = lo.min(v);
            hi = hi.max(v);
            sum += v;
        }
        (lo, hi, sum / n.max(1) as f64)
    }
}

/// Decode the stored values of one DICOM file on disk.
pub fn read_stored_values(path: &Path) -> Result<StoredPixels, DicomError> {
    let source = Source::File(path.to_path_buf());
    let obj = parse_source(path, &source, false, MAX_INFLATED)?.ok_or_else(|| DicomError::NotDicom {
        path: path.to_path_buf(),
        reason: "no DICM magic at offset 128 or 0".into(),
    })?;
    decode_object(&obj, &path.display().to_string())
}

/// Decode the stored values of one DICOM file held in memory (`name` labels errors).
pub fn stored_values_from_memory(name: &str, bytes: Vec<u8>) -> Result<StoredPixels, DicomError> {
    let label = Path::new(name);
    let obj =
        parse_source(label, &Source::Memory(Arc::from(bytes)), false, MAX_INFLATED)?.ok_or_else(|| {
            DicomError::NotDicom {
                path: label.to_path_buf(),
                reason: "no DICM magic at offset 128 or 0".into(),
            }
        })?;
    decode_object(&obj, name)
}

/// Human name of a transfer syntax, with the family the brief's users know it by.
fn ts_name(uid: &str) -> String {
    let name = TransferSyntaxRegistry.get(uid).map(|ts| ts.name().to_string());
    let family = match uid {
        "1.2.840.10008.1.2.4.80" | "1.2.840.10008.1.2.4.81" => Some("JPEG-LS"),
        "1.2.840.10008.1.2.4.110" | "1.2.840.10008.1.2.4.111" | "1.2.840.10008.1.2.4.112" => Some("JPEG XL"),
        _ => None,
    };
    match (family, name) {
        (Some(f), Some(n)) => format!("{f}: {n}; no decoder in this build"),
        (Some(f), None) => format!("{f}; no decoder in this build"),
        (None, Some(n)) => format!("{n}; no decoder in this build"),
        (None, None) => "not a transfer syntax this reader knows".into(),
    }
}

/// JPEG Baseline / Extended (the lossy DCT processes).
fn is_lossy_jpeg(uid: &str) -> bool {
    matches!(uid, "1.2.840.10008.1.2.4.50" | "1.2.840.10008.1.2.4.51")
}

/// Decode the stored values of a fully parsed object.
pub(crate) fn decode_object(obj: &DefaultDicomObject, file: &str) -> Result<StoredPixels, DicomError> {
    let file_s = || file.to_string();
    if obj.get(tags::PIXEL_DATA).is_none() {
        if obj.get(tags::FLOAT_PIXEL_DATA).is_some() || obj.get(tags::DOUBLE_FLOAT_PIXEL_DATA).is_some() {
            return Err(DicomError::UnsupportedPixelFormat {
                file: file_s(),
                what: "Float / Double Float Pixel Data (parametric maps)".into(),
            });
        }
        return Err(DicomError::NoPixelData { file: file_s() });
    }
    let dim = |tag, name: &'static str| -> Result<usize, DicomError> {
        let v = int(obj, tag).ok_or(DicomError::MissingTag { file: file_s(), tag: name })?;
        usize::try_from(v).ok().filter(|v| (1..=65535).contains(v)).ok_or_else(|| DicomError::InvalidTag {
            file: file_s(),
            tag: name,
            problem: format!("{v} is not in 1..=65535"),
        })
    };
    let rows = dim(tags::ROWS, names::ROWS)?;
    let columns = dim(tags::COLUMNS, names::COLUMNS)?;
    let spp = int(obj, tags::SAMPLES_PER_PIXEL).unwrap_or(1);
    if !(1..=4).contains(&spp) {
        return Err(DicomError::UnsupportedPixelFormat {
            file: file_s(),
            what: format!("SamplesPerPixel {spp}"),
        });
    }
    let spp = spp as usize;
    let bits_allocated = int(obj, tags::BITS_ALLOCATED)
        .ok_or(DicomError::MissingTag { file: file_s(), tag: names::BITS_ALLOCATED })?;
    if ![1, 8, 16, 32].contains(&bits_allocated) {
        return Err(DicomError::UnsupportedPixelFormat {
            file: file_s(),
            what: format!("BitsAllocated {bits_allocated}"),
        });
    }
    let bits_allocated = bits_allocated as u16;
    let bits_stored = int(obj, tags::BITS_STORED)
        .and_then(|b| u16::try_from(b).ok())
        .filter(|b| (1..=bits_allocated).contains(b))
        .unwrap_or(bits_allocated);
    let pixel_representation = int(obj, tags::PIXEL_REPRESENTATION).unwrap_or(0);
    let signed = pixel_representation == 1;
    let frames = match int(obj, tags::NUMBER_OF_FRAMES) {
        None => 1,
        Some(n) if n >= 1 => n as u64,
        Some(n) => {
            return Err(DicomError::InvalidTag {
                file: file_s(),
                tag: names::NUMBER_OF_FRAMES,
                problem: format!("{n} frames"),
            })
        }
    };
    let samples = (rows * columns * spp) as u64 * frames;
    if samples > MAX_SAMPLES {
        return Err(DicomError::TooLarge { what: file_s(), voxels: samples, limit: MAX_SAMPLES });
    }
    let frames = frames as usize;
    let samples = samples as usize;

    let ts_uid = obj.meta().transfer_syntax().trim_matches(|c: char| c == '\0' || c == ' ').to_string();
    match TransferSyntaxRegistry.get(&ts_uid) {
        Some(ts) if ts.can_decode_all() => {}
        _ => {
            return Err(DicomError::UnsupportedTransferSyntax {
                file: file_s(),
                name: ts_name(&ts_uid),
                uid: ts_uid,
            })
        }
    }

    let bytes_per_sample = (bits_allocated as usize).div_ceil(8);
    let decode_err = |message: String| DicomError::Decode { file: file_s(), message };
    let plane = rows * columns;
    // Our own codecs first (RLE always; JPEG when 12-bit), else the dicom-rs adapters.
    let own: Option<Vec<u8>> = if ts_uid == codecs::RLE_LOSSLESS && bits_allocated >= 8 {
        Some(codecs::decode_rle(obj, frames, plane, spp, bytes_per_sample).map_err(decode_err)?)
    } else if is_lossy_jpeg(&ts_uid) && bits_allocated == 16 {
        let fragments = codecs::frame_fragments(obj, frames).map_err(decode_err)?;
        if fragments.first().and_then(|f| jpeg12::sof_precision(f)) == Some(12) {
            let mut out = Vec::with_capacity(samples * 2);
            for (n, f) in fragments.iter().enumerate() {
                let img = jpeg12::decode(f, rows, columns)
                    .map_err(|e| decode_err(format!("frame {}: {e}", n + 1)))?;
                if img.components != spp {
                    return Err(decode_err(format!(
                        "JPEG has {} components, header says {spp}",
                        img.components
                    )));
                }
                out.extend(img.samples.iter().flat_map(|v| v.to_ne_bytes()));
            }
            Some(out)
        } else {
            None
        }
    } else {
        None
    };
    // The dicom-rs JPEG and JPEG 2000 adapters trust the codestream's size: check it first.
    if own.is_none() && (codecs::is_jpeg2000(&ts_uid) || codecs::is_jpeg(&ts_uid)) {
        let check = if codecs::is_jpeg(&ts_uid) { codecs::check_jpeg_frame } else { codecs::check_j2k_frame };
        for (n, f) in codecs::frame_fragments(obj, frames).map_err(decode_err)?.iter().enumerate() {
            check(f, rows, columns, spp).map_err(|e| decode_err(format!("frame {}: {e}", n + 1)))?;
        }
    }
    let decoded = match own {
        Some(_) => None,
        None => Some(guard(file, "decoding pixel data", || {
            obj.decode_pixel_data()
                .map_err(|e| DicomError::Decode { file: file_s(), message: error_chain(&e) })
        })?),
    };
    let data: &[u8] = match (&own, &decoded) {
        (Some(d), _) => d,
        (None, Some(d)) => d.data(),
        (None, None) => &[],
    };
    let expected = samples * bytes_per_sample;
    if data.len() < expected {
        return Err(DicomError::PixelDataSize {
            file: file_s(),
            expected: expected as u64,
            got: data.len() as u64,
        });
    }
    let data = &data[..expected];
    let planar = spp > 1
        && decoded.as_ref().is_some_and(|d| d.planar_configuration() == PlanarConfiguration::PixelFirst);
    let values = convert(data, bits_allocated, bits_stored, signed, planar, rows * columns, spp);
    let mut shape = if frames > 1 { vec![frames, rows, columns] } else { vec![rows, columns] };
    if spp > 1 {
        shape.push(spp);
    }
    Ok(StoredPixels {
        shape,
        dtype: dtype_name(bits_allocated, pixel_representation as u16),
        rows,
        columns,
        frames,
        samples_per_pixel: spp,
        photometric_interpretation: match &decoded {
            Some(d) => d.photometric_interpretation().to_string(),
            None => super::header::string(obj, tags::PHOTOMETRIC_INTERPRETATION).unwrap_or_default(),
        },
        transfer_syntax_uid: ts_uid,
        values,
    })
}

/// Native-endian decoded bytes → typed stored values (masked / sign-extended to `bits_stored`,
/// planar colour re-interleaved).
fn convert(
    data: &[u8],
    bits_allocated: u16,
    bits_stored: u16,
    signed: bool,
    planar: bool,
    plane: usize,
    spp: usize,
) -> StoredValues {
    // Index in the stored buffer of the n-th sample in interleaved order.
    let src = |n: usize| -> usize {
        if planar {
            let frame = n / (plane * spp);
            let within = n % (plane * spp);
            let (pixel, sample) = (within / spp, within % spp);
            frame * plane * spp + sample * plane + pixel
        } else {
            n
        }
    };
    let n = data.len() / (bits_allocated as usize).div_ceil(8);
    let shift = u32::from(bits_allocated.max(8) - bits_stored.min(bits_allocated.max(8)));
    match (bits_allocated, signed) {
        (1, _) => StoredValues::U8((0..n).map(|i| u8::from(data[src(i)] != 0)).collect()),
        (8, false) => StoredValues::U8((0..n).map(|i| data[src(i)] & (0xFFu8 >> shift)).collect()),
        (8, true) => StoredValues::I8((0..n).map(|i| ((data[src(i)] << shift) as i8) >> shift).collect()),
        (16, s) => {
            let get = |i: usize| {
                let k = src(i) * 2;
                u16::from_ne_bytes([data[k], data[k + 1]])
            };
            if s {
                StoredValues::I16((0..n).map(|i| ((get(i) << shift) as i16) >> shift).collect())
            } else {
                StoredValues::U16((0..n).map(|i| get(i) & (0xFFFFu16 >> shift)).collect())
            }
        }
        (_, s) => {
            let get = |i: usize| {
                let k = src(i) * 4;
                u32::from_ne_bytes([data[k], data[k + 1], data[k + 2], data[k + 3]])
            };
            if s {
                StoredValues::I32((0..n).map(|i| ((get(i) << shift) as i32) >> shift).collect())
            } else {
                StoredValues::U32((0..n).map(|i| get(i) & (u32::MAX >> shift)).collect())
            }
        }
    }
}
