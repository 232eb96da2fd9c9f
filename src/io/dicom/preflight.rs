//! A structural pre-check of in-memory DICOM bytes before dicom-rs parses them.
//!
//! dicom-rs allocates an element's value from its declared length before reading it, so a flipped
//! length byte in an upload (up to 4 GiB) would allocate and zero gigabytes before failing. This walk
//! visits every element header (meta group, data set, sequences, items, encapsulated fragments) and
//! rejects any defined length that runs past the end of its container, and nesting deeper than
//! [`MAX_DEPTH`]. It reads no values except the transfer syntax UID. Deflated data sets are not
//! inflated (at most [`MAX_INFLATED`] bytes) and then walked.

use dicom_core::dictionary::DataDictionary;
use dicom_core::{Tag, VR};
use dicom_dictionary_std::StandardDataDictionary;

/// Largest inflated size of a deflated data set (bytes): 4 GiB of f32 samples plus headers.
pub const MAX_INFLATED: u64 = 1 << 32;

/// Deepest sequence/item nesting accepted.
pub const MAX_DEPTH: usize = 32;

const UNDEFINED: u32 = 0xFFFF_FFFF;
const ITEM: (u16, u16) = (0xFFFE, 0xE000);
const ITEM_END: (u16, u16) = (0xFFFE, 0xE00D);
const SEQ_END: (u16, u16) = (0xFFFE, 0xE0DD);

#[derive(Clone, Copy, PartialEq)]
enum Syntax {
    ExplicitLe,
    ExplicitBe,
    ImplicitLe,
}

struct Walker<'a> {
    b: &'a [u8],
    syntax: Syntax,
    /// Stop at the top-level Pixel Data (a header-only parse never reads it).
    until_pixels: bool,
}

/// Why the walk stopped early: a definite problem, or a structure it does not follow (left to dicom-rs,
/// which parses sequentially and fails there itself).
enum Stop {
    Bad(String),
    GiveUp,
}

type Res<T> = Result<T, Stop>;

/// An element header: tag (group, element), explicit VR if any, value length, header size in bytes.
type Header = ((u16, u16), Option<[u8; 2]>, u32, usize);

impl Walker<'_> {
    fn u16_at(&self, at: usize, big: bool) -> Res<u16> {
        let s = self.b.get(at..at + 2).ok_or(Stop::GiveUp)?;
        Ok(if big { u16::from_be_bytes([s[0], s[1]]) } else { u16::from_le_bytes([s[0], s[1]]) })
    }

    fn u32_at(&self, at: usize, big: bool) -> Res<u32> {
        let s = self.b.get(at..at + 4).ok_or(Stop::GiveUp)?;
        let a = [s[0], s[1], s[2], s[3]];
        Ok(if big { u32::from_be_bytes(a) } else { u32::from_le_bytes(a) })
    }

    /// Element header at `at`: (tag, vr if explicit, value length, header size).
    fn header(&self, at: usize, syntax: Syntax) -> Res<Header> {
        let big = syntax == Syntax::ExplicitBe;
        let tag = (self.u16_at(at, big)?, self.u16_at(at + 2, big)?);
        if tag.0 == 0xFFFE || syntax == Syntax::ImplicitLe {
            return Ok((tag, None, self.u32_at(at + 4, big)?, 8));
        }
        let vr = self.b.get(at + 4..at + 6).ok_or(Stop::GiveUp)?;
        let vr = [vr[0], vr[1]];
        // As dicom-rs reads it: an unknown VR is UN, which has the long (4-byte) length form.
        let short = matches!(
            &vr,
            b"AE"
                | b"AS"
                | b"AT"
                | b"CS"
                | b"DA"
                | b"DS"
                | b"DT"
                | b"FL"
                | b"FD"
                | b"IS"
                | b"LO"
                | b"LT"
                | b"PN"
                | b"SH"
                | b"SL"
                | b"SS"
                | b"ST"
                | b"TM"
                | b"UI"
                | b"UL"
                | b"US"
        );
        let long = !short;
        if long {
            Ok((tag, Some(vr), self.u32_at(at + 8, big)?, 12))
        } else {
            Ok((tag, Some(vr), u32::from(self.u16_at(at + 6, big)?), 8))
        }
    }

    /// Whether the element's value is a sequence of items.
    fn is_sequence(tag: (u16, u16), vr: Option<[u8; 2]>, len: u32) -> bool {
        match vr {
            Some(v) => &v == b"SQ" || (&v == b"UN" && len == UNDEFINED),
            None => {
                len == UNDEFINED
                    || StandardDataDictionary
                        .by_tag(Tag(tag.0, tag.1))
                        .is_some_and(|e| e.vr.relaxed() == VR::SQ)
            }
        }
    }

    /// Walk a data set from `at` up to `end`; with `until_item_end`, stop after an item delimiter.
    /// Returns the offset after the last element consumed.
    fn dataset(
        &self,
        mut at: usize,
        end: usize,
        depth: usize,
        until_item_end: bool,
        meta: bool,
    ) -> Res<usize> {
        if depth > MAX_DEPTH {
            return Err(Stop::Bad(format!("sequences nested deeper than {MAX_DEPTH} at offset {at}")));
        }
        while at < end {
            if meta && self.u16_at(at, false)? != 0x0002 {
                return Ok(at);
            }
            let syntax = if meta { Syntax::ExplicitLe } else { self.syntax };
            let (tag, vr, len, hsize) = self.header(at, syntax)?;
            let value = at + hsize;
            if value > end {
                return Err(Stop::GiveUp);
            }
            if tag == ITEM_END && until_item_end {
                return Ok(value);
            }
            if self.until_pixels && depth == 0 && tag == (0x7FE0, 0x0010) {
                return Ok(at);
            }
            if len == UNDEFINED {
                // UN of undefined length is implicit VR inside an explicit data set: not followed.
                if vr == Some(*b"UN") || !(Self::is_sequence(tag, vr, len) || tag == (0x7FE0, 0x0010)) {
                    return Err(Stop::GiveUp);
                }
                at = self.items(value, end, depth + 1, None)?;
                continue;
            }
            let len = len as usize;
            if len > end - value {
                return Err(Stop::Bad(format!(
                    "element ({:04X},{:04X}) at offset {at} claims {len} bytes but only {} remain",
                    tag.0,
                    tag.1,
                    end - value
                )));
            }
            if Self::is_sequence(tag, vr, len as u32) {
                self.items(value, value + len, depth + 1, Some(value + len))?;
            }
            at = value + len;
        }
        if until_item_end {
            return Err(Stop::GiveUp);
        }
        Ok(at)
    }

    /// Walk items (of a sequence or encapsulated pixel data) from `at`; `defined_end` when the container
    /// has a defined length, else until the sequence delimiter.
    fn items(&self, mut at: usize, end: usize, depth: usize, defined_end: Option<usize>) -> Res<usize> {
        if depth > MAX_DEPTH {
            return Err(Stop::Bad(format!("sequences nested deeper than {MAX_DEPTH} at offset {at}")));
        }
        loop {
            if let Some(e) = defined_end {
                if at >= e {
                    return Ok(at);
                }
            }
            let big = self.syntax == Syntax::ExplicitBe;
            let tag = (self.u16_at(at, big)?, self.u16_at(at + 2, big)?);
            let len = self.u32_at(at + 4, big)?;
            let value = at + 8;
            if value > end {
                return Err(Stop::GiveUp);
            }
            match tag {
                SEQ_END => return Ok(value),
                ITEM if len == UNDEFINED => at = self.dataset(value, end, depth + 1, true, false)?,
                ITEM => {
                    let len = len as usize;
                    if len > end - value {
                        return Err(Stop::Bad(format!(
                            "item at offset {at} claims {len} bytes but only {} remain",
                            end - value
                        )));
                    }
                    at = value + len;
                }
                _ => return Err(Stop::GiveUp),
            }
        }
    }
}

/// Check the structure of a Part 10 file body (`bytes` starts at the `DICM` magic).
/// With `until_pixels`, the walk ends at the top-level Pixel Data element (headers-only parses).
pub(crate) fn check(bytes: &[u8], until_pixels: bool) -> Result<(), String> {
    match walk(bytes, until_pixels) {
        Ok(()) | Err(Stop::GiveUp) => Ok(()),
        Err(Stop::Bad(why)) => Err(why),
    }
}

fn walk(bytes: &[u8], until_pixels: bool) -> Res<()> {
    let body = bytes.get(4..).ok_or(Stop::GiveUp)?;
    let mut w = Walker { b: body, syntax: Syntax::ExplicitLe, until_pixels };
    let meta_end = w.dataset(0, body.len(), 0, false, true)?;
    let ts = transfer_syntax(body, meta_end).unwrap_or_default();
    w.syntax = match ts.as_str() {
        "1.2.840.10008.1.2" => Syntax::ImplicitLe,
        "1.2.840.10008.1.2.2" => Syntax::ExplicitBe,
        "1.2.840.10008.1.2.1.99" => {
            // Walk the inflated data set (raw deflate, explicit VR little endian), inflating at most
            // MAX_INFLATED bytes: a deflate bomb is an error here, before dicom-rs inflates it.
            use std::io::Read;
            let mut inflated = Vec::new();
            let rest = body.get(meta_end..).unwrap_or_default();
            let read =
                flate2::read::DeflateDecoder::new(rest).take(MAX_INFLATED + 1).read_to_end(&mut inflated);
            if read.is_err() {
                return Err(Stop::GiveUp);
            }
            if inflated.len() as u64 > MAX_INFLATED {
                return Err(Stop::Bad(format!(
                    "deflated data set inflates to more than {MAX_INFLATED} bytes"
                )));
            }
            let w = Walker { b: &inflated, syntax: Syntax::ExplicitLe, until_pixels };
            w.dataset(0, inflated.len(), 0, false, false)?;
            return Ok(());
        }
        _ => Syntax::ExplicitLe,
    };
    w.dataset(meta_end, body.len(), 0, false, false)?;
    Ok(())
}

/// The TransferSyntaxUID (0002,0010) value in the meta group `body[..meta_end]`.
fn transfer_syntax(body: &[u8], meta_end: usize) -> Option<String> {
    let w = Walker { b: body, syntax: Syntax::ExplicitLe, until_pixels: false };
    let mut at = 0;
    while at < meta_end {
        let (tag, _, len, h) = w.header(at, Syntax::ExplicitLe).ok()?;
        let v = body.get(at + h..at + h + len as usize)?;
        if tag == (0x0002, 0x0010) {
            return Some(
                String::from_utf8_lossy(v).trim_matches(|c: char| c == '\0' || c == ' ').to_string(),
            );
        }
        at += h + len as usize;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::check;

    /// `DICM` + a meta group with the transfer syntax + one data set element.
    fn file(ts: &str, element: &[u8]) -> Vec<u8> {
        let mut uid = ts.as_bytes().to_vec();
        if uid.len() % 2 == 1 {
            uid.push(0);
        }
        let mut b = b"DICM".to_vec();
        b.extend_from_slice(&[0x02, 0x00, 0x10, 0x00, b'U', b'I']);
        b.extend_from_slice(&(uid.len() as u16).to_le_bytes());
        b.extend_from_slice(&uid);
        b.extend_from_slice(element);
        b
    }

    #[test]
    fn accepts_consistent_lengths_and_rejects_overlong_ones() {
        // (0010,0010) PN "AB" then (0028,0010) US 2 bytes: fine.
        let ok =
            [0x10, 0x00, 0x10, 0x00, b'P', b'N', 2, 0, b'A', b'B', 0x28, 0, 0x10, 0, b'U', b'S', 2, 0, 1, 0];
        assert!(check(&file("1.2.840.10008.1.2.1", &ok), false).is_ok());
        // (7FE0,0010) OW claiming 4 GiB − 2 in a tiny file.
        let bad = [0xE0, 0x7F, 0x10, 0x00, b'O', b'W', 0, 0, 0xFE, 0xFF, 0xFF, 0xFF];
        let err = check(&file("1.2.840.10008.1.2.1", &bad), false).unwrap_err();
        assert!(err.contains("(7FE0,0010)") && err.contains("claims 4294967294 bytes"), "{err}");
        // A header-only walk stops before the Pixel Data.
        assert!(check(&file("1.2.840.10008.1.2.1", &bad), true).is_ok());
        // Implicit VR: tag + 4-byte length.
        let implicit = [0x28, 0x00, 0x10, 0x00, 0x00, 0x00, 0x00, 0x10];
        assert!(check(&file("1.2.840.10008.1.2", &implicit), false).is_err());
    }

    #[test]
    fn rejects_deep_nesting() {
        // Nested undefined-length sequences (0008,1115) SQ, each holding one undefined-length item.
        let mut el = Vec::new();
        for _ in 0..40 {
            el.extend_from_slice(&[0x08, 0x00, 0x15, 0x11, b'S', b'Q', 0, 0, 0xFF, 0xFF, 0xFF, 0xFF]);
            el.extend_from_slice(&[0xFE, 0xFF, 0x00, 0xE0, 0xFF, 0xFF, 0xFF, 0xFF]);
        }
        let err = check(&file("1.2.840.10008.1.2.1", &el), false).unwrap_err();
        assert!(err.contains("nested deeper"), "{err}");
    }
}
