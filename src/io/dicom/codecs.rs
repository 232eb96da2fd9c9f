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
    let mut out = vec![0u8; frames * plane * nseg];
    let mut seg_buf = vec![0u8; plane];
    for (f, data) in frame_fragments(obj, frames)?.iter().enumerate() {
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
