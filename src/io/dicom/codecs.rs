//! Codecs of our own where the dicom-rs adapters fall short:
//! - RLE Lossless (PS3.5 Annex G): the dicom-rs adapter indexes past its buffers (panics) on malformed
//!   segments, so RLE is decoded here with every offset checked.
//! - 12-bit JPEG (Extended, process 2 & 4, SOF1): jpeg-decoder only handles 8-bit lossy JPEG; see
//!   [`super::jpeg12`].
//!
//! Both return native-endian sample bytes, pixel-interleaved, frame after frame — the layout dicom-rs
//! gives for the other codecs — so [`super::pixels`] converts them the same way.

use dicom_dictionary_std::tags;
use dicom_object::DefaultDicomObject;

/// RLE Lossless transfer syntax UID.
pub(crate) const RLE_LOSSLESS: &str = "1.2.840.10008.1.2.5";

/// The compressed bytes of every frame of an encapsulated Pixel Data element: one fragment per frame,
/// all fragments for a single frame, or frames delimited by the Basic Offset Table.
pub(crate) fn frame_fragments(obj: &DefaultDicomObject, frames: usize) -> Result<Vec<Vec<u8>>, String> {
    let value = obj.get(tags::PIXEL_DATA).ok_or("no Pixel Data")?.value();
    let fragments = value.fragments().ok_or("Pixel Data is not encapsulated")?;
    if fragments.len() == frames {
        return Ok(fragments.to_vec());
    }
    if frames == 1 {
        return Ok(vec![fragments.concat()]);
    }
    let table = value.offset_table().unwrap_or_default();
    if table.len() != frames {
        return Err(format!(
            "{} fragments for {frames} frames and a Basic Offset Table of {} entries",
            fragments.len(),
            table.len()
        ));
    }
    // Offsets are from the first byte of the first fragment's item header (8 bytes per item header).
    let mut starts = Vec::with_capacity(fragments.len());
    let mut pos = 0u64;
    for f in fragments {
        starts.push(pos);
        pos += 8 + f.len() as u64;
    }
    let mut out = Vec::with_capacity(frames);
    for (n, &off) in table.iter().enumerate() {
        let end = table.get(n + 1).map(|&e| u64::from(e)).unwrap_or(u64::MAX);
        let frame: Vec<u8> = fragments
            .iter()
            .zip(&starts)
            .filter(|(_, &s)| s >= u64::from(off) && s < end)
            .flat_map(|(f, _)| f.iter().copied())
            .collect();
        out.push(frame);
    }
    Ok(out)
}

/// Decode one PackBits segment into exactly `out.len()` bytes.
fn packbits(seg: &[u8], out: &mut [u8]) -> Result<(), String> {
    let (mut i, mut o) = (0usize, 0usize);
    while o < out.len() {
        let Some(&h) = seg.get(i) else {
            return Err(format!("segment ends after {o} of {} bytes", out.len()));
        };
        i += 1;
        let n = h as i8;
        if n >= 0 {
            let len = n as usize + 1;
            let src = seg.get(i..i + len).ok_or("literal run past the end of the segment")?;
            let dst = out.get_mut(o..o + len).ok_or("literal run past the end of the frame")?;
            dst.copy_from_slice(src);
            i += len;
            o += len;
        } else if n != -128 {
            let len = 1 - n as isize;
            let v = *seg.get(i).ok_or("replicate run past the end of the segment")?;
            let dst = out.get_mut(o..o + len as usize).ok_or("replicate run past the end of the frame")?;
            dst.fill(v);
            i += 1;
            o += len as usize;
        }
    }
    Ok(())
}

/// Decode RLE Lossless frames into native-endian interleaved samples.
pub(crate) fn decode_rle(
    obj: &DefaultDicomObject,
    frames: usize,
    plane: usize,
    spp: usize,
    bytes_per_sample: usize,
) -> Result<Vec<u8>, String> {
    let nseg = spp * bytes_per_sample;
    if nseg > 15 {
        return Err(format!("{nseg} RLE segments needed, at most 15 allowed"));
    }
    let fragments = frame_fragments(obj, frames)?;
    // PackBits expands 2 bytes to at most 128, and the segments of a frame do not overlap: a frame
    // shorter than this cannot hold the image its header claims, so nothing is allocated for it.
    let least = nseg * 2 * plane.div_ceil(128);
    if let Some((f, data)) = fragments.iter().enumerate().find(|(_, d)| d.len() < least) {
        return Err(format!(
            "frame {}: {} bytes of RLE data cannot hold {nseg} segment(s) of {plane} bytes (at least {least} \
             needed)",
            f + 1,
            data.len()
        ));
    }
    let mut out = vec![0u8; frames * plane * nseg];
    let mut seg_buf = vec![0u8; plane];
    for (f, data) in fragments.iter().enumerate() {
        let word = |k: usize| -> Result<usize, String> {
            let b = data.get(4 * k..4 * k + 4).ok_or("RLE header truncated")?;
            Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
        };
        let count = word(0)?;
        if count != nseg {
            return Err(format!("frame {}: {count} RLE segments, expected {nseg}", f + 1));
        }
        let frame_out = &mut out[f * plane * nseg..(f + 1) * plane * nseg];
        for s in 0..nseg {
            let start = word(s + 1)?;
            let end = if s + 1 < nseg { word(s + 2)? } else { data.len() };
            let seg = data
                .get(start..end.max(start))
                .ok_or_else(|| format!("frame {}: segment {s} out of range", f + 1))?;
            packbits(seg, &mut seg_buf).map_err(|e| format!("frame {}: segment {s}: {e}", f + 1))?;
            // Segment s holds byte (bps - 1 - s % bps) (most significant first) of sample s / bps.
            let (sample, byte_from_msb) = (s / bytes_per_sample, s % bytes_per_sample);
            let byte = if cfg!(target_endian = "little") {
                bytes_per_sample - 1 - byte_from_msb
            } else {
                byte_from_msb
            };
            for (p, &v) in seg_buf.iter().enumerate() {
                frame_out[(p * spp + sample) * bytes_per_sample + byte] = v;
            }
        }
    }
    Ok(out)
}

/// JPEG (ISO 10918) transfer syntaxes: baseline, extended, lossless.
pub(crate) fn is_jpeg(uid: &str) -> bool {
    matches!(
        uid,
        "1.2.840.10008.1.2.4.50"
            | "1.2.840.10008.1.2.4.51"
            | "1.2.840.10008.1.2.4.57"
            | "1.2.840.10008.1.2.4.70"
    )
}

/// Check a JPEG frame's SOF marker against the DICOM header before the dicom-rs adapter sees it: the
/// adapter copies the decoded image into a buffer sized from Rows × Columns without checking (panics)
/// when the stream's image is larger.
pub(crate) fn check_jpeg_frame(data: &[u8], rows: usize, columns: usize, spp: usize) -> Result<(), String> {
    let (_, _, h, w, c) = super::jpeg12::sof_info(data).ok_or("no JPEG SOF marker found")?;
    if (w, h) != (columns, rows) {
        return Err(format!("JPEG image is {w} × {h} but the header says {columns} × {rows}"));
    }
    if c != spp {
        return Err(format!("JPEG image has {c} components but SamplesPerPixel is {spp}"));
    }
    Ok(())
}

/// JPEG 2000 transfer syntaxes (Part 1 and High-Throughput).
pub(crate) fn is_jpeg2000(uid: &str) -> bool {
    matches!(
        uid,
        "1.2.840.10008.1.2.4.90"
            | "1.2.840.10008.1.2.4.91"
            | "1.2.840.10008.1.2.4.201"
            | "1.2.840.10008.1.2.4.202"
            | "1.2.840.10008.1.2.4.203"
    )
}

/// Check a JPEG 2000 frame's SIZ marker against the DICOM header before the dicom-rs adapter sees it:
/// the adapter writes the decoded image into a buffer sized from Rows × Columns and indexes past its
/// end (panics) when the codestream's image is larger or has more components.
pub(crate) fn check_j2k_frame(data: &[u8], rows: usize, columns: usize, spp: usize) -> Result<(), String> {
    let head = &data[..data.len().min(4096)];
    let at = head
        .windows(4)
        .position(|w| w == [0xFF, 0x4F, 0xFF, 0x51])
        .ok_or("no JPEG 2000 codestream (SOC + SIZ markers) found")?;
    let siz = data.get(at + 4..).ok_or("truncated SIZ marker")?;
    let be32 = |o: usize| -> Result<usize, String> {
        let b = siz.get(o..o + 4).ok_or("truncated SIZ marker")?;
        Ok(u32::from_be_bytes([b[0], b[1], b[2], b[3]]) as usize)
    };
    // Lsiz(2) Rsiz(2) Xsiz Ysiz XOsiz YOsiz XTsiz YTsiz XTOsiz YTOsiz (4 each) Csiz(2) ...
    let (x, y, x0, y0) = (be32(4)?, be32(8)?, be32(12)?, be32(16)?);
    let c =
        siz.get(36..38).map(|b| u16::from_be_bytes([b[0], b[1]]) as usize).ok_or("truncated SIZ marker")?;
    let (w, h) = (x.saturating_sub(x0), y.saturating_sub(y0));
    if (w, h) != (columns, rows) {
        return Err(format!("JPEG 2000 image is {w} × {h} but the header says {columns} × {rows}"));
    }
    if c != spp {
        return Err(format!("JPEG 2000 image has {c} components but SamplesPerPixel is {spp}"));
    }
    for k in 0..c {
        let b = siz.get(38 + 3 * k..41 + 3 * k).ok_or("truncated SIZ marker")?;
        if b[1] != 1 || b[2] != 1 {
            return Err(format!("JPEG 2000 component {k} is subsampled ({} × {})", b[1], b[2]));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use dicom_core::value::{PixelFragmentSequence, Value};
    use dicom_core::{DataElement, VR};
    use dicom_dictionary_std::tags;
    use dicom_object::{DefaultDicomObject, FileMetaTableBuilder, InMemDicomObject};

    use super::{decode_rle, packbits, RLE_LOSSLESS};

    /// An RLE Lossless object whose Pixel Data is one fragment.
    fn rle_object(frame: Vec<u8>) -> DefaultDicomObject {
        let fragments = PixelFragmentSequence::new(Vec::<u32>::new(), vec![frame]);
        let px = DataElement::new(tags::PIXEL_DATA, VR::OB, Value::from(fragments));
        let meta = FileMetaTableBuilder::new()
            .transfer_syntax(RLE_LOSSLESS)
            .media_storage_sop_class_uid("1.2.840.10008.5.1.4.1.1.7")
            .media_storage_sop_instance_uid("1.2.3");
        InMemDicomObject::from_element_iter([px]).with_meta(meta).unwrap()
    }

    /// One segment: the 64-byte RLE header (1 segment at offset 64), then the PackBits bytes.
    fn rle_frame(segment: &[u8]) -> Vec<u8> {
        let mut frame = vec![0u8; 64];
        frame[0] = 1;
        frame[4] = 64;
        frame.extend_from_slice(segment);
        frame
    }

    #[test]
    fn rle_decodes_a_small_frame() {
        // Replicate run of 4 × 7.
        let obj = rle_object(rle_frame(&[0xFD, 7]));
        assert_eq!(decode_rle(&obj, 1, 4, 1, 1).unwrap(), vec![7, 7, 7, 7]);
    }

    /// A header claiming 32768 × 32768 8-bit pixels over 2 bytes of PackBits is rejected from the frame
    /// size, before the 1 GiB output would be allocated.
    #[test]
    fn rle_rejects_a_frame_too_short_for_the_claimed_image() {
        let obj = rle_object(rle_frame(&[0x81, 7]));
        let err = decode_rle(&obj, 1, 32768 * 32768, 1, 1).unwrap_err();
        assert!(err.contains("66 bytes of RLE data cannot hold 1 segment(s) of 1073741824 bytes"), "{err}");
    }

    /// The PackBits example of PS3.5 G.3.1 style: literal run, replicate run, no-op byte.
    #[test]
    fn packbits_decodes_literal_and_replicate_runs() {
        let seg = [2u8, 10, 11, 12, 0xFD, 7, 0x80, 0, 9];
        let mut out = [0u8; 8];
        packbits(&seg, &mut out).unwrap();
        assert_eq!(out, [10, 11, 12, 7, 7, 7, 7, 9]);
    }

    #[test]
    fn packbits_rejects_runs_past_either_end() {
        let mut out = [0u8; 4];
        assert!(packbits(&[5u8, 1, 2], &mut out).is_err(), "literal past the segment");
        assert!(packbits(&[0xF0u8, 1], &mut out).is_err(), "replicate past the frame");
        assert!(packbits(&[0u8, 1], &mut out).is_err(), "segment too short for the frame");
    }
}
