//! A structural pre-check of in-memory DICOM bytes before dicom-rs parses them.
//!
//! dicom-rs allocates an element's value from its declared length before reading it, so a flipped
//! length byte in an upload (up to 4 GiB) would allocate and zero gigabytes before failing. This walk
//! visits every element header (meta group, data set, sequences, items, encapsulated fragments) the way
//! dicom-rs 0.10 reads them, and rejects any defined length that runs past the end of its container,
//! nesting deeper than [`MAX_DEPTH`], and a fixed-size value (AT, US, UL, FD, ...) whose length is not a
//! multiple of its size: dicom-rs reads only the whole values of such an element but moves its position
//! by the full length, so everything after it is read out of step, as garbage lengths. It reads no values
//! except the group length and transfer syntax UID of the meta group. Deflated data sets are inflated (at
//! most the caller's limit) and then walked.
//!
//! A file on disk is checked from a prefix ([`check_file`]): a header-only walk reads only as much as
//! the elements before the Pixel Data span (at most [`MAX_HEADER_BYTES`]), the same bytes dicom-rs then
//! reads, so checking a 4 GiB instance's header costs kilobytes, and a length checked against the file's
//! size never needs the bytes it claims.
//!
//! The rules follow dicom-rs: the meta group ends where its (0002,0000) group length says; any element
//! of undefined length is a sequence (the Pixel Data one a sequence of fragments); the content of every
//! item, of defined length or not, is a data set; a header-only parse stops at the first top-level tag
//! at or after (7FE0,0010).

use dicom_core::dictionary::DataDictionary;
use dicom_core::{Tag, VR};
use dicom_dictionary_std::StandardDataDictionary;

/// Largest inflated size of a deflated data set (bytes) when the caller has no tighter bound: 4 GiB of
/// f32 samples plus headers.
pub const MAX_INFLATED: u64 = 1 << 32;

/// Most bytes (raw, or inflated for a deflated data set) that the elements before the top-level Pixel
/// Data may take: a header-only check reads at most this much of a file. Real headers are kilobytes;
/// the functional groups of an enhanced multi-frame instance of 10 000 frames are a few MiB.
pub const MAX_HEADER_BYTES: usize = 16 << 20;

/// First prefix read by [`check_file`]; doubled while the walk needs more.
const FIRST_PREFIX: usize = 64 << 10;

/// Deepest sequence/item nesting accepted.
pub const MAX_DEPTH: usize = 32;

const UNDEFINED: u32 = 0xFFFF_FFFF;
const ITEM: (u16, u16) = (0xFFFE, 0xE000);
const ITEM_END: (u16, u16) = (0xFFFE, 0xE00D);
const SEQ_END: (u16, u16) = (0xFFFE, 0xE0DD);
const PIXEL_DATA: (u16, u16) = (0x7FE0, 0x0010);

/// Transfer syntaxes whose data set is deflated (dicom-rs inflates all three).
const DEFLATED: [&str; 3] = ["1.2.840.10008.1.2.1.99", "1.2.840.10008.1.2.4.95", "1.2.840.10008.1.2.4.205"];

#[derive(Clone, Copy, PartialEq)]
enum Syntax {
    ExplicitLe,
    ExplicitBe,
    ImplicitLe,
}

struct Walker<'a> {
    /// The bytes at hand: the whole body, or a prefix of it ([`check_file`]).
    b: &'a [u8],
    /// The length of the whole body (`usize::MAX` when unknown: a prefix of an inflated stream).
    total: usize,
    syntax: Syntax,
    /// Stop at the top-level Pixel Data (a header-only parse never reads it).
    until_pixels: bool,
}

/// Why the walk stopped early: a definite problem, or a structure it does not follow (left to dicom-rs,
/// which parses sequentially and fails there itself).
enum Stop {
    Bad(String),
    GiveUp,
    /// The walk needs bytes past the prefix at hand.
    NeedMore,
}

type Res<T> = Result<T, Stop>;

/// An element header: tag (group, element), VR (explicit, or from the dictionary for implicit VR; None
/// for item and delimiter tags), value length, header size in bytes.
type Header = ((u16, u16), Option<VR>, u32, usize);

/// Size of one value of a VR whose values all have the same size (None for the others).
fn value_size(vr: VR) -> Option<usize> {
    match vr {
        VR::US | VR::SS | VR::OW => Some(2),
        VR::AT | VR::UL | VR::SL | VR::FL | VR::OF | VR::OL => Some(4),
        VR::FD | VR::OD | VR::SV | VR::UV | VR::OV => Some(8),
        _ => None,
    }
}

impl Walker<'_> {
    /// `n` bytes at `at`: past the prefix but inside the body the walk needs more; past the body it
    /// gives up (dicom-rs stops at the end of the file).
    fn bytes(&self, at: usize, n: usize) -> Res<&[u8]> {
        match self.b.get(at..at + n) {
            Some(s) => Ok(s),
            None if at + n <= self.total => Err(Stop::NeedMore),
            None => Err(Stop::GiveUp),
        }
    }

    fn u16_at(&self, at: usize, big: bool) -> Res<u16> {
        let s = self.bytes(at, 2)?;
        Ok(if big { u16::from_be_bytes([s[0], s[1]]) } else { u16::from_le_bytes([s[0], s[1]]) })
    }

    fn u32_at(&self, at: usize, big: bool) -> Res<u32> {
        let s = self.bytes(at, 4)?;
        let a = [s[0], s[1], s[2], s[3]];
        Ok(if big { u32::from_be_bytes(a) } else { u32::from_le_bytes(a) })
    }

    /// Element header at `at`, as dicom-rs decodes it.
    fn header(&self, at: usize, syntax: Syntax) -> Res<Header> {
        let big = syntax == Syntax::ExplicitBe;
        let tag = (self.u16_at(at, big)?, self.u16_at(at + 2, big)?);
        if tag.0 == 0xFFFE {
            return Ok((tag, None, self.u32_at(at + 4, big)?, 8));
        }
        if syntax == Syntax::ImplicitLe {
            let vr = if tag == PIXEL_DATA || (tag.0 >> 8 == 0x60 && tag.1 == 0x3000) {
                VR::OW
            } else {
                StandardDataDictionary.by_tag(Tag(tag.0, tag.1)).map(|e| e.vr.relaxed()).unwrap_or(VR::UN)
            };
            return Ok((tag, Some(vr), self.u32_at(at + 4, big)?, 8));
        }
        let vr = self.bytes(at + 4, 2)?;
        // As dicom-rs reads it: an unknown VR is UN, which has the long (4-byte) length form.
        let vr = VR::from_binary([vr[0], vr[1]]).unwrap_or(VR::UN);
        let short = matches!(
            vr,
            VR::AE
                | VR::AS
                | VR::AT
                | VR::CS
                | VR::DA
                | VR::DS
                | VR::DT
                | VR::FL
                | VR::FD
                | VR::IS
                | VR::LO
                | VR::LT
                | VR::PN
                | VR::SH
                | VR::SL
                | VR::SS
                | VR::ST
                | VR::TM
                | VR::UI
                | VR::UL
                | VR::US
        );
        if short {
            Ok((tag, Some(vr), u32::from(self.u16_at(at + 6, big)?), 8))
        } else {
            Ok((tag, Some(vr), self.u32_at(at + 8, big)?, 12))
        }
    }

    /// A header at `at` that runs past `end`: at the end of the file dicom-rs stops there, but inside an
    /// item or sequence it reads the header (and the value it claims) regardless.
    fn past_end(&self, at: usize, end: usize) -> Stop {
        if end >= self.total {
            return Stop::GiveUp;
        }
        Stop::Bad(format!("header at offset {at} runs past the end of its item or sequence at {end}"))
    }

    /// The end of the file meta group (explicit VR little endian) as dicom-rs reads it: the
    /// (0002,0000) group length first, then whole elements until that many bytes are consumed.
    fn meta(&self) -> Res<usize> {
        let (tag, _, len, hsize) = self.header(0, Syntax::ExplicitLe)?;
        if tag != (0x0002, 0x0000) || len != 4 {
            return Err(Stop::GiveUp);
        }
        let group_length = self.u32_at(hsize, false)? as usize;
        let start = hsize + 4;
        let mut at = start;
        while at - start < group_length {
            let (tag, _, len, hsize) = self.header(at, Syntax::ExplicitLe)?;
            let value = at + hsize;
            if len == UNDEFINED || value > self.total {
                return Err(Stop::GiveUp);
            }
            let len = len as usize;
            if len > self.total - value {
                return Err(Stop::Bad(format!(
                    "meta element ({:04X},{:04X}) at offset {at} claims {len} bytes but only {} remain",
                    tag.0,
                    tag.1,
                    self.total - value
                )));
            }
            at = value + len;
        }
        if at > self.b.len() {
            return Err(Stop::NeedMore);
        }
        Ok(at)
    }

    /// Walk a data set from `at` up to `end` (or, in an item, up to an item delimiter); `in_item` when it
    /// is the content of an item of undefined length, which must end at a delimiter. Returns the offset
    /// after the last element (or the delimiter) consumed.
    fn dataset(&self, mut at: usize, end: usize, depth: usize, in_item: bool) -> Res<usize> {
        if depth > MAX_DEPTH {
            return Err(Stop::Bad(format!("sequences nested deeper than {MAX_DEPTH} at offset {at}")));
        }
        while at < end {
            let (tag, vr, len, hsize) = self.header(at, self.syntax)?;
            let value = at + hsize;
            if value > end {
                return Err(self.past_end(at, end));
            }
            if tag == ITEM_END {
                // Ends the item (of defined length or not); outside any item dicom-rs skips it.
                if depth > 0 {
                    return Ok(value);
                }
                at = value;
                continue;
            }
            if self.until_pixels && depth == 0 && tag >= PIXEL_DATA {
                return Ok(at);
            }
            if len == UNDEFINED {
                // Any element of undefined length is a sequence to dicom-rs, whatever its VR.
                at = self.items(value, end, depth + 1, None, tag == PIXEL_DATA)?;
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
            if vr == Some(VR::SQ) {
                self.items(value, value + len, depth + 1, Some(value + len), false)?;
            } else if let Some(size) = vr.and_then(value_size) {
                // Out of step only matters if something follows (the file's last element is harmless).
                if len % size != 0 && value + len < self.total {
                    return Err(Stop::Bad(format!(
                        "element ({:04X},{:04X}) at offset {at} has VR {} and {len} bytes, not a multiple of \
                         {size}",
                        tag.0,
                        tag.1,
                        vr.map(|v| v.to_string()).unwrap_or_default()
                    )));
                }
            }
            at = value + len;
        }
        if in_item {
            return Err(Stop::GiveUp);
        }
        Ok(at)
    }

    /// Walk the items of a sequence (`fragments`: of encapsulated Pixel Data) from `at`; `defined_end`
    /// when the sequence has a defined length, else until the sequence delimiter. The content of a
    /// sequence item is a data set; a fragment is bytes.
    fn items(
        &self,
        mut at: usize,
        end: usize,
        depth: usize,
        defined_end: Option<usize>,
        fragments: bool,
    ) -> Res<usize> {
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
                return Err(self.past_end(at, end));
            }
            match tag {
                SEQ_END => return Ok(value),
                ITEM if len == UNDEFINED && !fragments => at = self.dataset(value, end, depth + 1, true)?,
                ITEM if len != UNDEFINED => {
                    let len = len as usize;
                    if len > end - value {
                        return Err(Stop::Bad(format!(
                            "item at offset {at} claims {len} bytes but only {} remain",
                            end - value
                        )));
                    }
                    // dicom-rs goes on after an item delimiter inside the item, if there is one.
                    at = if fragments {
                        value + len
                    } else {
                        self.dataset(value, value + len, depth + 1, false)?
                    };
                }
                _ => return Err(Stop::GiveUp),
            }
        }
    }
}

/// Check the structure of a Part 10 file body held in memory (`bytes` starts at the `DICM` magic).
/// With `until_pixels`, the walk ends at the top-level Pixel Data element (headers-only parses), and
/// the elements before it may take at most [`MAX_HEADER_BYTES`]. A deflated data set may inflate to at
/// most `max_inflated` bytes.
pub(crate) fn check(bytes: &[u8], until_pixels: bool, max_inflated: u64) -> Result<(), String> {
    match walk(bytes, bytes.len(), until_pixels, max_inflated) {
        Ok(()) | Err(Stop::GiveUp) => Ok(()),
        Err(Stop::Bad(why)) => Err(why),
        // The whole body was at hand: only a header-only walk of a deflated data set asks for more,
        // when the bytes before its Pixel Data inflate past the header limit.
        Err(Stop::NeedMore) => Err(header_too_large()),
    }
}

/// Check the structure of the Part 10 file at `path` whose `DICM` magic is at `offset`, reading a
/// growing prefix of it: only the bytes the walk visits are read (for `until_pixels`, those before
/// the top-level Pixel Data, at most [`MAX_HEADER_BYTES`]); lengths are checked against the file's
/// size, so an element claiming 4 GiB in a tiny file is rejected without reading or allocating it.
pub(crate) fn check_file(
    path: &std::path::Path,
    offset: usize,
    until_pixels: bool,
    max_inflated: u64,
) -> Result<(), CheckFileError> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::File::open(path)?;
    let len = f.metadata()?.len();
    let total = usize::try_from(len.saturating_sub(offset as u64)).unwrap_or(usize::MAX);
    f.seek(SeekFrom::Start(offset as u64))?;
    let mut prefix = Vec::new();
    let mut want = FIRST_PREFIX.min(total);
    loop {
        let have = prefix.len();
        (&mut f).take((want - have) as u64).read_to_end(&mut prefix)?;
        let complete = prefix.len() >= total || prefix.len() < want;
        let at_hand = if complete { prefix.len() } else { total };
        match walk(&prefix, at_hand, until_pixels, max_inflated) {
            Ok(()) | Err(Stop::GiveUp) => return Ok(()),
            Err(Stop::Bad(why)) => return Err(CheckFileError::Bad(why)),
            Err(Stop::NeedMore) if complete || (until_pixels && want >= MAX_HEADER_BYTES) => {
                return Err(CheckFileError::Bad(header_too_large()))
            }
            Err(Stop::NeedMore) => {
                want = want.saturating_mul(2).min(total);
                if until_pixels {
                    want = want.min(MAX_HEADER_BYTES);
                }
            }
        }
    }
}

/// Why [`check_file`] failed: the structure is bad, or the file could not be read.
#[derive(Debug)]
pub(crate) enum CheckFileError {
    Bad(String),
    Io(std::io::Error),
}

impl From<std::io::Error> for CheckFileError {
    fn from(e: std::io::Error) -> Self {
        CheckFileError::Io(e)
    }
}

fn header_too_large() -> String {
    format!("the elements before the Pixel Data take more than {MAX_HEADER_BYTES} bytes")
}

/// Walk a body of which `bytes` is a prefix and `total` the whole length.
fn walk(bytes: &[u8], total: usize, until_pixels: bool, max_inflated: u64) -> Res<()> {
    let body = bytes.get(4..).ok_or(Stop::GiveUp)?;
    let total = total.saturating_sub(4);
    let mut w = Walker { b: body, total, syntax: Syntax::ExplicitLe, until_pixels };
    let meta_end = w.meta()?;
    let ts = transfer_syntax(body, meta_end).unwrap_or_default();
    w.syntax = match ts.as_str() {
        "1.2.840.10008.1.2" => Syntax::ImplicitLe,
        "1.2.840.10008.1.2.2" => Syntax::ExplicitBe,
        ts if DEFLATED.contains(&ts) => {
            return walk_deflated(body, total, meta_end, until_pixels, max_inflated)
        }
        _ => Syntax::ExplicitLe,
    };
    w.dataset(meta_end, total, 0, false)?;
    Ok(())
}

/// Walk a deflated data set (raw deflate, explicit VR little endian) after the meta group ending at
/// `meta_end`, inflating at most `max_inflated` bytes (a header-only walk: at most
/// [`MAX_HEADER_BYTES`]): a deflate bomb is an error here, before dicom-rs inflates it.
fn walk_deflated(
    body: &[u8],
    total: usize,
    meta_end: usize,
    until_pixels: bool,
    max_inflated: u64,
) -> Res<()> {
    let whole_input = body.len() >= total;
    let limit = if until_pixels { max_inflated.min(MAX_HEADER_BYTES as u64) } else { max_inflated };
    let (inflated, broken) = inflate(body.get(meta_end..).unwrap_or_default(), limit);
    let over = inflated.len() as u64 > limit;
    // The inflated length is known only when the whole stream was inflated.
    let known = whole_input && !over;
    let w = Walker {
        b: &inflated,
        total: if known { inflated.len() } else { usize::MAX },
        syntax: Syntax::ExplicitLe,
        until_pixels,
    };
    match w.dataset(0, w.total, 0, false) {
        // A broken deflate stream still gives dicom-rs the part before the break: walk that part, in
        // which an element running past the break is as bad as one running past the end.
        Err(Stop::Bad(why)) if broken && known => Err(Stop::Bad(format!(
            "{why} (in the {} bytes the deflated data set inflates to before its stream breaks)",
            inflated.len()
        ))),
        // Past the limit before the walk was done (a header-only walk that reached the Pixel Data
        // within the limit is fine).
        Err(Stop::NeedMore) if over => {
            Err(Stop::Bad(format!("the deflated data set inflates to more than {limit} bytes")))
        }
        Err(Stop::NeedMore) if !whole_input => Err(Stop::NeedMore),
        r => r.map(|_| ()),
    }
}

/// Inflate a raw deflate stream, stopping once more than `limit` bytes came out. Returns the bytes and
/// whether the stream broke (is corrupt) before its end. dicom-rs reads the stream a few bytes at a time,
/// so it gets every byte before a break; a read that fails here may hold back up to one chunk of them,
/// so after a break those last bytes are inflated again one at a time.
fn inflate(data: &[u8], limit: u64) -> (Vec<u8>, bool) {
    use std::io::Read;
    let mut out = Vec::new();
    let mut chunk = vec![0u8; 1 << 16];
    let mut stream = flate2::read::DeflateDecoder::new(data);
    loop {
        match stream.read(&mut chunk) {
            Ok(0) => return (out, false),
            Ok(n) => out.extend_from_slice(&chunk[..n]),
            Err(_) => break,
        }
        if out.len() as u64 > limit {
            return (out, false);
        }
    }
    let mut stream = flate2::read::DeflateDecoder::new(data);
    if std::io::copy(&mut (&mut stream).take(out.len() as u64), &mut std::io::sink()).is_err() {
        return (out, true);
    }
    let mut byte = [0u8];
    for _ in 0..chunk.len() {
        match stream.read(&mut byte) {
            Ok(1) => out.push(byte[0]),
            _ => break,
        }
    }
    (out, true)
}

/// The TransferSyntaxUID (0002,0010) value in the meta group `body[..meta_end]`.
fn transfer_syntax(body: &[u8], meta_end: usize) -> Option<String> {
    let w = Walker { b: body, total: body.len(), syntax: Syntax::ExplicitLe, until_pixels: false };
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
    use super::{check, MAX_INFLATED};

    fn check_all(bytes: &[u8], until_pixels: bool) -> Result<(), String> {
        check(bytes, until_pixels, MAX_INFLATED)
    }

    /// `DICM` + a meta group (group length, transfer syntax) + data set bytes.
    fn file(ts: &str, element: &[u8]) -> Vec<u8> {
        let mut uid = ts.as_bytes().to_vec();
        if uid.len() % 2 == 1 {
            uid.push(0);
        }
        let mut b = b"DICM".to_vec();
        b.extend_from_slice(&[0x02, 0x00, 0x00, 0x00, b'U', b'L', 4, 0]);
        b.extend_from_slice(&(8 + uid.len() as u32).to_le_bytes());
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
        assert!(check_all(&file("1.2.840.10008.1.2.1", &ok), false).is_ok());
        // (7FE0,0010) OW claiming 4 GiB − 2 in a tiny file.
        let bad = [0xE0, 0x7F, 0x10, 0x00, b'O', b'W', 0, 0, 0xFE, 0xFF, 0xFF, 0xFF];
        let err = check_all(&file("1.2.840.10008.1.2.1", &bad), false).unwrap_err();
        assert!(err.contains("(7FE0,0010)") && err.contains("claims 4294967294 bytes"), "{err}");
        // A header-only walk stops before the Pixel Data.
        assert!(check_all(&file("1.2.840.10008.1.2.1", &bad), true).is_ok());
        // Implicit VR: tag + 4-byte length.
        let implicit = [0x28, 0x00, 0x10, 0x00, 0x00, 0x00, 0x00, 0x10];
        assert!(check_all(&file("1.2.840.10008.1.2", &implicit), false).is_err());
    }

    #[test]
    fn rejects_deep_nesting() {
        // Nested undefined-length sequences (0008,1115) SQ, each holding one undefined-length item.
        let mut el = Vec::new();
        for _ in 0..40 {
            el.extend_from_slice(&[0x08, 0x00, 0x15, 0x11, b'S', b'Q', 0, 0, 0xFF, 0xFF, 0xFF, 0xFF]);
            el.extend_from_slice(&[0xFE, 0xFF, 0x00, 0xE0, 0xFF, 0xFF, 0xFF, 0xFF]);
        }
        let err = check_all(&file("1.2.840.10008.1.2.1", &el), false).unwrap_err();
        assert!(err.contains("nested deeper"), "{err}");
    }

    /// An AT value of 6 bytes: dicom-rs reads one tag (4 bytes) and goes on 2 bytes out of step.
    #[test]
    fn rejects_fixed_size_values_of_a_wrong_length() {
        let at6 = [0x18, 0x00, 0x83, 0x00, b'A', b'T', 6, 0, 1, 0, 2, 0, 3, 0];
        let next = [0x28, 0x00, 0x10, 0x00, b'U', b'S', 2, 0, 1, 0];
        let err = check_all(&file("1.2.840.10008.1.2.1", &[&at6[..], &next].concat()), true).unwrap_err();
        assert!(
            err.contains("(0018,0083)") && err.contains("VR AT") && err.contains("multiple of 4"),
            "{err}"
        );
        // The last element of the file cannot put anything out of step.
        assert!(check_all(&file("1.2.840.10008.1.2.1", &at6), false).is_ok());
        // Implicit VR: the VR comes from the dictionary (Rows is US).
        let rows3 = [0x28, 0x00, 0x10, 0x00, 3, 0, 0, 0, 1, 2, 3, 0x28, 0x00, 0x11, 0x00, 2, 0, 0, 0, 1, 0];
        let err = check_all(&file("1.2.840.10008.1.2", &rows3), true).unwrap_err();
        assert!(err.contains("(0028,0010)") && err.contains("VR US"), "{err}");
    }

    /// dicom-rs reads any undefined-length element as a sequence, and the content of defined-length
    /// items as a data set: overlong lengths in there are found too.
    #[test]
    fn walks_undefined_length_elements_and_defined_length_items() {
        // (0009,0010) with an unknown VR (read as UN) of undefined length, one undefined-length item
        // holding (0010,0010) OB that claims 1 GiB.
        let mut el = vec![0x09, 0x00, 0x10, 0x00, 0xFF, 0xFF, 0, 0, 0xFF, 0xFF, 0xFF, 0xFF];
        el.extend_from_slice(&[0xFE, 0xFF, 0x00, 0xE0, 0xFF, 0xFF, 0xFF, 0xFF]);
        el.extend_from_slice(&[0x10, 0x00, 0x10, 0x00, b'O', b'B', 0, 0, 0, 0, 0, 0x40]);
        let err = check_all(&file("1.2.840.10008.1.2.1", &el), true).unwrap_err();
        assert!(err.contains("(0010,0010)") && err.contains("claims 1073741824 bytes"), "{err}");
        // (0008,1115) SQ of 28 bytes: one 20-byte item whose (0008,1150) UI claims 100 bytes.
        let mut sq = vec![0x08, 0x00, 0x15, 0x11, b'S', b'Q', 0, 0, 28, 0, 0, 0];
        sq.extend_from_slice(&[0xFE, 0xFF, 0x00, 0xE0, 20, 0, 0, 0]);
        sq.extend_from_slice(&[0x08, 0x00, 0x50, 0x11, b'U', b'I', 100, 0]);
        sq.extend_from_slice(&[b'1'; 12]);
        sq.extend_from_slice(&[0x28, 0x00, 0x10, 0x00, b'U', b'S', 2, 0, 1, 0]);
        let err = check_all(&file("1.2.840.10008.1.2.1", &sq), true).unwrap_err();
        assert!(err.contains("(0008,1150)") && err.contains("claims 100 bytes but only 12 remain"), "{err}");
        // (7F3A,0010) OB of undefined length holding fragments: dicom-rs reads the 4-byte item as a data
        // set, i.e. an element header that runs past the item.
        let mut frag = vec![0x3A, 0x7F, 0x10, 0x00, b'O', b'B', 0, 0, 0xFF, 0xFF, 0xFF, 0xFF];
        frag.extend_from_slice(&[0xFE, 0xFF, 0x00, 0xE0, 4, 0, 0, 0, 0, 0, 0, 0]);
        frag.extend_from_slice(&[0xFE, 0xFF, 0xDD, 0xE0, 0, 0, 0, 0]);
        let err = check_all(&file("1.2.840.10008.1.2.1", &frag), true).unwrap_err();
        assert!(err.contains("runs past the end of its item"), "{err}");
    }

    /// A deflate stream that breaks after an element header claiming 1 GiB: dicom-rs would read that
    /// header (and allocate) before it reaches the break.
    #[test]
    fn walks_the_part_of_a_broken_deflate_stream_before_the_break() {
        let el = [0x10, 0x00, 0x10, 0x00, b'O', b'B', 0, 0, 0, 0, 0, 0x40, 1, 2, 3, 4];
        // One stored (uncompressed) deflate block with the element, then a block of the reserved type.
        let mut deflated = vec![0x00, el.len() as u8, 0, !(el.len() as u8), 0xFF];
        deflated.extend_from_slice(&el);
        deflated.push(0x07);
        let err = check_all(&file("1.2.840.10008.1.2.1.99", &deflated), true).unwrap_err();
        assert!(err.contains("claims 1073741824 bytes") && err.contains("stream breaks"), "{err}");
    }
}
