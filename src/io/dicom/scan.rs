//! Finding DICOM instances: a single file, a folder (recursive), a DICOMDIR (its referenced files), a
//! `.zip` archive (its entries read in memory, or spooled one by one to [`ScanLimits::spool_dir`]), or
//! uploaded bytes.
//!
//! Each input is sniffed for the Part 10 `DICM` magic (at offset 128 after the preamble, or at 0); what
//! is not DICOM is skipped and listed, not an error. A file that has the magic but cannot be parsed is
//! an error: dropping it silently could shorten a series without anyone noticing.

use std::io::{Read, Seek};
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

use dicom_dictionary_std::tags;
use dicom_object::file::ReadPreamble;
use dicom_object::{DefaultDicomObject, OpenFileOptions};
use rayon::prelude::*;

use super::header::{self, InstanceHeader, Source};
use super::{preflight, DicomError};

/// Limits on what a scan will read into memory (zip-bomb guards).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ScanLimits {
    /// Most entries a zip archive may list in its central directory.
    pub max_zip_entries: usize,
    /// Most bytes all zip entries of one scan may decompress to, in total.
    pub max_zip_total_bytes: u64,
    /// Where zip entries are written (one file each, named `entry-NNNNNN`) instead of being held in
    /// memory; the folder must exist and outlive the candidates of the scan (they are decoded from
    /// there). None: entries are held in memory.
    pub spool_dir: Option<PathBuf>,
    /// Most instances whose headers are parsed at the same time (each may hold up to
    /// [`MAX_HEADER_BYTES`](super::preflight::MAX_HEADER_BYTES) twice: the bytes and dicom-rs's
    /// object of them).
    pub max_parallel_parses: usize,
}

impl Default for ScanLimits {
    /// 100 000 entries, 2 GiB decompressed, entries in memory, 4 parses at a time.
    fn default() -> Self {
        Self {
            max_zip_entries: 100_000,
            max_zip_total_bytes: 2 << 30,
            spool_dir: None,
            max_parallel_parses: 4,
        }
    }
}

/// A file the scan looked at and left out, with the reason (not DICOM, not an image, ...).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SkippedFile {
    /// The file's label (path, `archive.zip/entry`, or upload name).
    pub file: PathBuf,
    /// Why it was skipped.
    pub reason: String,
}

/// One input to parse: its label and where its bytes are.
pub(crate) struct Input {
    pub(crate) label: PathBuf,
    pub(crate) source: Source,
}

/// Where the `DICM` magic is: Some(128) after a preamble, Some(0) without one, None if absent.
pub(crate) fn dicm_offset(head: &[u8]) -> Option<usize> {
    if head.len() >= 132 && &head[128..132] == b"DICM" {
        Some(128)
    } else if head.len() >= 4 && &head[0..4] == b"DICM" {
        Some(0)
    } else {
        None
    }
}

/// Whether bytes start like a zip archive (local file header or empty-archive end record).
fn is_zip(head: &[u8]) -> bool {
    head.len() >= 4 && (head[0..4] == *b"PK\x03\x04" || head[0..4] == *b"PK\x05\x06")
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DicomError + '_ {
    move |source| DicomError::Io { path: path.to_path_buf(), source }
}

/// The first `n` bytes of a file (fewer if it is shorter).
fn read_head(path: &Path, n: u64) -> Result<Vec<u8>, DicomError> {
    let f = std::fs::File::open(path).map_err(io_err(path))?;
    let mut head = Vec::with_capacity(n as usize);
    f.take(n).read_to_end(&mut head).map_err(io_err(path))?;
    Ok(head)
}

/// Parse a source as a Part 10 object. `until_pixels` stops before the Pixel Data (headers only).
/// Returns None when the bytes have no `DICM` magic.
///
/// Every parse is pre-checked by [`preflight`] before dicom-rs sees the bytes; a deflated data set may
/// inflate to at most `max_inflated` bytes (a header-only parse: at most
/// [`MAX_HEADER_BYTES`](preflight::MAX_HEADER_BYTES) before the Pixel Data).
pub(crate) fn parse_source(
    label: &Path,
    source: &Source,
    until_pixels: bool,
    max_inflated: u64,
) -> Result<Option<DefaultDicomObject>, DicomError> {
    let parse_err = |e: dicom_object::ReadError| DicomError::Parse {
        file: label.to_path_buf(),
        message: error_chain(&e),
    };
    let mut options = OpenFileOptions::new();
    if until_pixels {
        options = options.read_until(tags::PIXEL_DATA);
    }
    match source {
        // Headers of files on disk are streamed (only the bytes before the Pixel Data are read),
        // after a pre-check that reads the same prefix.
        Source::File(path) if until_pixels => {
            let Some(offset) = dicm_offset(&read_head(path, 132)?) else { return Ok(None) };
            preflight::check_file(path, offset, true, max_inflated).map_err(|e| match e {
                preflight::CheckFileError::Bad(message) => {
                    DicomError::Parse { file: label.to_path_buf(), message }
                }
                preflight::CheckFileError::Io(source) => DicomError::Io { path: path.to_path_buf(), source },
            })?;
            let preamble = if offset == 128 { ReadPreamble::Always } else { ReadPreamble::Never };
            let options = options.read_preamble(preamble);
            options.open_file(path).map_err(parse_err).map(Some)
        }
        // A full parse reads every byte anyway: read them first so the structure can be pre-checked.
        Source::File(path) => {
            let bytes = std::fs::read(path).map_err(io_err(path))?;
            parse_bytes(label, &bytes, options, false, max_inflated)
        }
        Source::Memory(bytes) => parse_bytes(label, bytes, options, until_pixels, max_inflated),
    }
}

/// Parse in-memory Part 10 bytes after the structural pre-check ([`preflight`]).
fn parse_bytes(
    label: &Path,
    bytes: &[u8],
    options: OpenFileOptions,
    until_pixels: bool,
    max_inflated: u64,
) -> Result<Option<DefaultDicomObject>, DicomError> {
    let Some(offset) = dicm_offset(bytes) else { return Ok(None) };
    let body = bytes.get(offset..).unwrap_or_default();
    preflight::check(body, until_pixels, max_inflated)
        .map_err(|message| DicomError::Parse { file: label.to_path_buf(), message })?;
    let options = options.read_preamble(ReadPreamble::Never);
    let parse_err = |e: dicom_object::ReadError| DicomError::Parse {
        file: label.to_path_buf(),
        message: error_chain(&e),
    };
    options.from_reader(body).map_err(parse_err).map(Some)
}

/// An error and its sources as one line (dicom-rs errors nest their causes).
pub(crate) fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        let t = c.to_string();
        if !s.contains(&t) {
            s.push_str(": ");
            s.push_str(&t);
        }
        cur = c.source();
    }
    s
}

/// What parsing one input gave.
enum Parsed {
    Instance(Box<InstanceHeader>),
    Skipped(SkippedFile),
}

fn parse_input(input: Input) -> Result<Parsed, DicomError> {
    let skip = |label: PathBuf, reason: String| Ok(Parsed::Skipped(SkippedFile { file: label, reason }));
    let Some(obj) = parse_source(&input.label, &input.source, true, preflight::MAX_HEADER_BYTES as u64)?
    else {
        return skip(input.label, "not DICOM (no DICM magic)".into());
    };
    match header::extract(&obj, input.label.clone(), input.source) {
        Ok(h) => Ok(Parsed::Instance(Box::new(h))),
        Err(why) => skip(input.label, why.to_string()),
    }
}

/// Parse the headers of all inputs, at most `max_parallel` at a time (each parse may hold a header of
/// up to [`MAX_HEADER_BYTES`](preflight::MAX_HEADER_BYTES)); the first error in input order wins.
pub(crate) fn parse_all(
    inputs: Vec<Input>,
    mut skipped: Vec<SkippedFile>,
    max_parallel: usize,
) -> Result<(Vec<InstanceHeader>, Vec<SkippedFile>), DicomError> {
    let mut headers = Vec::new();
    let mut inputs = inputs.into_iter().peekable();
    while inputs.peek().is_some() {
        let batch: Vec<Input> = inputs.by_ref().take(max_parallel.max(1)).collect();
        let parsed: Vec<Result<Parsed, DicomError>> = batch.into_par_iter().map(parse_input).collect();
        for p in parsed {
            match p? {
                Parsed::Instance(h) => headers.push(*h),
                Parsed::Skipped(s) => skipped.push(s),
            }
        }
    }
    Ok((headers, skipped))
}

/// The inputs under a path, plus what was skipped while finding them.
pub(crate) fn collect_path(
    path: &Path,
    limits: &ScanLimits,
) -> Result<(Vec<Input>, Vec<SkippedFile>), DicomError> {
    let meta = std::fs::metadata(path).map_err(io_err(path))?;
    if meta.is_dir() {
        return collect_folder(path);
    }
    let head = read_head(path, 132)?;
    if is_zip(&head) {
        let f = std::fs::File::open(path).map_err(io_err(path))?;
        let mut budget = limits.max_zip_total_bytes;
        return zip_entries(path, std::io::BufReader::new(f), limits, &mut budget);
    }
    if dicm_offset(&head).is_none() {
        return Err(DicomError::NotDicom {
            path: path.to_path_buf(),
            reason: "no DICM magic at offset 128 or 0, and not a zip archive".into(),
        });
    }
    let source = Source::File(path.to_path_buf());
    let obj = parse_source(path, &source, true, preflight::MAX_HEADER_BYTES as u64)?;
    if let Some(obj) = obj.filter(is_dicomdir) {
        return dicomdir_inputs(path, &obj);
    }
    Ok((vec![Input { label: path.to_path_buf(), source }], Vec::new()))
}

fn is_dicomdir(obj: &DefaultDicomObject) -> bool {
    header::sop_class(obj) == header::MEDIA_STORAGE_DIRECTORY
        || obj.get(tags::DIRECTORY_RECORD_SEQUENCE).is_some()
}

/// Every regular file under a folder, recursively, in name order. Symbolic links to folders are not
/// followed (no loops); `.zip` files inside a folder are listed as skipped, not expanded.
fn collect_folder(root: &Path) -> Result<(Vec<Input>, Vec<SkippedFile>), DicomError> {
    let mut inputs = Vec::new();
    let mut skipped = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        let mut entries: Vec<PathBuf> = std::fs::read_dir(&dir)
            .map_err(io_err(&dir))?
            .map(|e| e.map(|e| e.path()))
            .collect::<Result<_, _>>()
            .map_err(io_err(&dir))?;
        entries.sort();
        let mut subdirs = Vec::new();
        for p in entries {
            let lmeta = std::fs::symlink_metadata(&p).map_err(io_err(&p))?;
            if lmeta.is_dir() {
                subdirs.push(p);
            } else if lmeta.file_type().is_symlink() {
                match std::fs::metadata(&p) {
                    Ok(m) if m.is_file() => inputs.push(p),
                    Ok(_) => {
                        skipped.push(SkippedFile { file: p, reason: "symbolic link to a folder".into() })
                    }
                    Err(_) => skipped.push(SkippedFile { file: p, reason: "broken symbolic link".into() }),
                }
            } else if lmeta.is_file() {
                inputs.push(p);
            }
        }
        // Depth-first in name order.
        stack.extend(subdirs.into_iter().rev());
    }
    let mut out = Vec::with_capacity(inputs.len());
    for p in inputs {
        if is_zip(&read_head(&p, 4)?) {
            skipped
                .push(SkippedFile { file: p, reason: "zip archive inside a folder (not expanded)".into() });
        } else {
            out.push(Input { label: p.clone(), source: Source::File(p) });
        }
    }
    Ok((out, skipped))
}

/// The files a DICOMDIR references (ReferencedFileID of its directory records), resolved against the
/// DICOMDIR's folder. A reference that would leave that folder is an error; a missing file is skipped.
fn dicomdir_inputs(
    dicomdir: &Path,
    obj: &DefaultDicomObject,
) -> Result<(Vec<Input>, Vec<SkippedFile>), DicomError> {
    let base = dicomdir.parent().unwrap_or(Path::new("."));
    let records = obj.get(tags::DIRECTORY_RECORD_SEQUENCE).and_then(|e| e.items()).unwrap_or_default();
    let mut inputs = Vec::new();
    let mut skipped = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for rec in records {
        let Some(elem) = rec.get(tags::REFERENCED_FILE_ID) else { continue };
        let parts = elem.to_multi_str().map_err(|e| DicomError::DicomDir {
            path: dicomdir.to_path_buf(),
            message: format!("ReferencedFileID (0004,1500) is not text: {e}"),
        })?;
        let mut path = base.to_path_buf();
        for part in parts.iter().flat_map(|p| p.split(['\\', '/'])) {
            let part = part.trim_matches(|c: char| c == '\0' || c == ' ');
            if part.is_empty() {
                continue;
            }
            let mut comps = Path::new(part).components();
            match (comps.next(), comps.next()) {
                (Some(Component::Normal(c)), None) => path.push(c),
                _ => {
                    return Err(DicomError::DicomDir {
                        path: dicomdir.to_path_buf(),
                        message: format!("ReferencedFileID component {part:?} leaves the DICOMDIR's folder"),
                    })
                }
            }
        }
        if path == base || !seen.insert(path.clone()) {
            continue;
        }
        if path.is_file() {
            inputs.push(Input { label: path.clone(), source: Source::File(path) });
        } else {
            skipped.push(SkippedFile { file: path, reason: "referenced by the DICOMDIR but missing".into() });
        }
    }
    Ok((inputs, skipped))
}

/// A zip entry's name made into a relative label: only normal components kept (the label is never
/// used to write anything, but it is shown to people and must not pretend to be elsewhere).
fn entry_label(archive: &Path, name: &str) -> PathBuf {
    let mut p = archive.to_path_buf();
    for c in Path::new(name).components() {
        if let Component::Normal(c) = c {
            p.push(c);
        }
    }
    p
}

/// The entries of a zip archive as inputs: in memory, or files in [`ScanLimits::spool_dir`]. `budget`
/// is the number of decompressed bytes still allowed for this scan; it is decreased by what is read.
pub(crate) fn zip_entries<R: Read + Seek>(
    label: &Path,
    reader: R,
    limits: &ScanLimits,
    budget: &mut u64,
) -> Result<(Vec<Input>, Vec<SkippedFile>), DicomError> {
    let zip_err =
        |e: zip::result::ZipError| DicomError::Zip { path: label.to_path_buf(), message: e.to_string() };
    let mut archive = zip::ZipArchive::new(reader).map_err(zip_err)?;
    if archive.len() > limits.max_zip_entries {
        return Err(DicomError::ZipTooManyEntries {
            path: label.to_path_buf(),
            entries: archive.len(),
            limit: limits.max_zip_entries,
        });
    }
    let mut inputs = Vec::new();
    let mut skipped = Vec::new();
    for i in 0..archive.len() {
        let mut entry = match archive.by_index(i) {
            Ok(e) => e,
            Err(zip::result::ZipError::UnsupportedArchive(msg)) => {
                skipped
                    .push(SkippedFile { file: label.join(format!("entry #{i}")), reason: msg.to_string() });
                continue;
            }
            Err(e) => return Err(zip_err(e)),
        };
        let name = entry.name().map(|n| n.into_owned()).unwrap_or_else(|_| format!("entry #{i}"));
        if entry.is_dir() {
            continue;
        }
        let file = entry_label(label, &name);
        if entry.encrypted() {
            skipped.push(SkippedFile { file, reason: "encrypted zip entry".into() });
            continue;
        }
        let too_large = || DicomError::ZipTooLarge {
            path: label.to_path_buf(),
            entry: name.clone(),
            limit: limits.max_zip_total_bytes,
        };
        if entry.size() > *budget {
            return Err(too_large());
        }
        // Sniff the head first so junk entries are not decompressed in full.
        let mut bytes = Vec::new();
        (&mut entry).take(132).read_to_end(&mut bytes).map_err(|e| DicomError::Zip {
            path: label.to_path_buf(),
            message: format!("entry {name}: {e}"),
        })?;
        if is_zip(&bytes) {
            skipped.push(SkippedFile { file, reason: "nested zip archive (not expanded)".into() });
        } else if dicm_offset(&bytes).is_none() {
            skipped.push(SkippedFile { file, reason: "not DICOM (no DICM magic)".into() });
        } else if let Some(dir) = &limits.spool_dir {
            // Never trust the declared size: write at most the remaining budget + 1 byte.
            let path = dir.join(format!("entry-{i:06}"));
            let entry_err = |e: std::io::Error| DicomError::Zip {
                path: label.to_path_buf(),
                message: format!("entry {name}: {e}"),
            };
            let mut out = std::fs::File::create(&path).map_err(io_err(&path))?;
            std::io::Write::write_all(&mut out, &bytes).map_err(io_err(&path))?;
            let remaining = budget.saturating_sub(bytes.len() as u64);
            let copied = std::io::copy(&mut (&mut entry).take(remaining.saturating_add(1)), &mut out)
                .map_err(entry_err)?;
            let written = bytes.len() as u64 + copied;
            if written > *budget {
                return Err(too_large());
            }
            *budget -= written;
            inputs.push(Input { label: file, source: Source::File(path) });
            continue;
        } else {
            // Never trust the declared size: read at most the remaining budget + 1 byte.
            let remaining = budget.saturating_sub(bytes.len() as u64);
            bytes.reserve(entry.size().min(remaining).min(64 << 20) as usize);
            (&mut entry).take(remaining.saturating_add(1)).read_to_end(&mut bytes).map_err(|e| {
                DicomError::Zip { path: label.to_path_buf(), message: format!("entry {name}: {e}") }
            })?;
            if bytes.len() as u64 > *budget {
                return Err(too_large());
            }
            *budget -= bytes.len() as u64;
            inputs.push(Input { label: file, source: Source::Memory(Arc::from(bytes)) });
            continue;
        }
        *budget = budget.saturating_sub(bytes.len() as u64);
    }
    Ok((inputs, skipped))
}

/// Inputs from uploaded `(name, bytes)` pairs; a zip among them is expanded in memory.
pub(crate) fn collect_memory(
    files: Vec<(String, Vec<u8>)>,
    limits: &ScanLimits,
) -> Result<(Vec<Input>, Vec<SkippedFile>), DicomError> {
    let mut inputs = Vec::new();
    let mut skipped = Vec::new();
    let mut budget = limits.max_zip_total_bytes;
    for (name, bytes) in files {
        let label = PathBuf::from(&name);
        if is_zip(&bytes) {
            let (i, s) = zip_entries(&label, std::io::Cursor::new(bytes), limits, &mut budget)?;
            inputs.extend(i);
            skipped.extend(s);
        } else if dicm_offset(&bytes).is_some() {
            inputs.push(Input { label, source: Source::Memory(Arc::from(bytes)) });
        } else {
            skipped.push(SkippedFile { file: label, reason: "not DICOM (no DICM magic)".into() });
        }
    }
    Ok((inputs, skipped))
}
