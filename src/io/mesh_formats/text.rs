//! A byte cursor for text mesh formats (VTK legacy, ANSYS, Gmsh, Abaqus): whitespace-separated tokens
//! with their line number, whole lines, and raw byte blocks for binary sections.

use super::{Location, MeshFormatError};

/// A position in the input: 1-based line and 0-based byte offset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Pos {
    pub line: usize,
    pub byte: usize,
}

/// Cursor over the bytes of one file.
pub(crate) struct Cursor<'a> {
    pub file: &'a str,
    buf: &'a [u8],
    pos: usize,
    line: usize,
    /// Report byte offsets instead of lines (binary files).
    pub report_bytes: bool,
}

impl<'a> Cursor<'a> {
    /// A cursor at the start of `buf`; `file` names it in errors.
    pub fn new(file: &'a str, buf: &'a [u8]) -> Self {
        Self { file, buf, pos: 0, line: 1, report_bytes: false }
    }

    /// Current position.
    pub fn pos(&self) -> Pos {
        Pos { line: self.line, byte: self.pos }
    }

    /// Bytes left.
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    /// The location of `p` as errors report it.
    pub fn loc(&self, p: Pos) -> Location {
        if self.report_bytes {
            Location::Byte(p.byte as u64)
        } else {
            Location::Line(p.line)
        }
    }

    /// A malformed-input error at `p`.
    pub fn err_at(&self, p: Pos, msg: impl Into<String>) -> MeshFormatError {
        MeshFormatError::malformed(self.file, self.loc(p), msg)
    }

    /// A malformed-input error at the current position.
    pub fn err(&self, msg: impl Into<String>) -> MeshFormatError {
        self.err_at(self.pos(), msg)
    }

    /// An unsupported-feature error at `p`.
    pub fn unsupported_at(&self, p: Pos, msg: impl Into<String>) -> MeshFormatError {
        MeshFormatError::unsupported(self.file, self.loc(p), msg)
    }

    fn skip_ws(&mut self) {
        while let Some(&b) = self.buf.get(self.pos) {
            if b == b'\n' {
                self.line += 1;
            } else if !b.is_ascii_whitespace() {
                break;
            }
            self.pos += 1;
        }
    }

    /// The next whitespace-separated token and where it starts, or `None` at the end.
    pub fn token(&mut self) -> Option<(&'a str, Pos)> {
        self.skip_ws();
        let start = self.pos();
        while let Some(&b) = self.buf.get(self.pos) {
            if b.is_ascii_whitespace() {
                break;
            }
            self.pos += 1;
        }
        if self.pos == start.byte {
            return None;
        }
        // Non-UTF-8 tokens come out as an unparsable marker so the caller names the position.
        Some((std::str::from_utf8(&self.buf[start.byte..self.pos]).unwrap_or("\u{fffd}"), start))
    }

    /// The next token; its absence is an error saying what was expected.
    pub fn expect_token(&mut self, what: &str) -> Result<(&'a str, Pos), MeshFormatError> {
        match self.token() {
            Some(t) => Ok(t),
            None => Err(self.err(format!("file ends where {what} was expected"))),
        }
    }

    /// The next token without consuming it.
    pub fn peek_token(&mut self) -> Option<&'a str> {
        let (pos, line) = (self.pos, self.line);
        let t = self.token().map(|(t, _)| t);
        self.pos = pos;
        self.line = line;
        t
    }

    /// The next token parsed as an integer.
    pub fn int(&mut self, what: &str) -> Result<(i64, Pos), MeshFormatError> {
        let (t, p) = self.expect_token(what)?;
        match t.parse::<i64>() {
            Ok(v) => Ok((v, p)),
            Err(_) => Err(self.err_at(p, format!("{what}: '{}' is not an integer", clip(t)))),
        }
    }

    /// The next token parsed as a count (non-negative integer no larger than `max`).
    pub fn count(&mut self, what: &str, max: usize) -> Result<usize, MeshFormatError> {
        let (v, p) = self.int(what)?;
        if v < 0 || v as u64 > max as u64 {
            return Err(self.err_at(p, format!("{what} {v} is impossible here (0 ..= {max})")));
        }
        Ok(v as usize)
    }

    /// The next token parsed as a real number.
    pub fn real(&mut self, what: &str) -> Result<(f64, Pos), MeshFormatError> {
        let (t, p) = self.expect_token(what)?;
        match parse_real(t) {
            Some(v) => Ok((v, p)),
            None => Err(self.err_at(p, format!("{what}: '{}' is not a number", clip(t)))),
        }
    }

    /// A double-quoted string (Gmsh names, which may hold blanks); the quotes are not included.
    pub fn quoted(&mut self, what: &str) -> Result<(String, Pos), MeshFormatError> {
        self.skip_ws();
        let start = self.pos();
        if self.buf.get(self.pos) != Some(&b'"') {
            return Err(self.err(format!("{what}: expected a quoted string")));
        }
        let rest = &self.buf[self.pos + 1..];
        let Some(end) = rest.iter().position(|&b| b == b'"' || b == b'\n') else {
            return Err(self.err_at(start, format!("{what}: unterminated string")));
        };
        if rest[end] != b'"' {
            return Err(self.err_at(start, format!("{what}: string runs past the end of the line")));
        }
        let s = String::from_utf8_lossy(&rest[..end]).into_owned();
        self.pos += end + 2;
        Ok((s, start))
    }

    /// The rest of the current line (without its newline), consuming the newline.
    pub fn line_rest(&mut self) -> &'a [u8] {
        let start = self.pos;
        while let Some(&b) = self.buf.get(self.pos) {
            if b == b'\n' {
                break;
            }
            self.pos += 1;
        }
        let mut end = self.pos;
        if self.pos < self.buf.len() {
            self.pos += 1;
            self.line += 1;
        }
        if end > start && self.buf[end - 1] == b'\r' {
            end -= 1;
        }
        &self.buf[start..end]
    }

    /// `n` raw bytes (a binary block), without line counting.
    pub fn bytes(&mut self, n: usize, what: &str) -> Result<&'a [u8], MeshFormatError> {
        if n > self.remaining() {
            return Err(
                self.err(format!("file ends inside {what}: {n} bytes needed, {} left", self.remaining()))
            );
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
}

/// A real number as text formats write it (also Fortran `1.0D+03`); `None` if it is not one.
pub(crate) fn parse_real(t: &str) -> Option<f64> {
    if let Ok(v) = t.parse::<f64>() {
        return Some(v);
    }
    if t.contains(['d', 'D']) {
        return t.replace(['d', 'D'], "e").parse().ok();
    }
    None
}

/// A token cut to a printable length for error messages.
pub(crate) fn clip(t: &str) -> String {
    if t.chars().count() > 40 {
        format!("{}...", t.chars().take(40).collect::<String>())
    } else {
        t.to_string()
    }
}

/// Shortest text that reads back as exactly `v` (f64).
pub(crate) fn fmt_f64(v: f64) -> String {
    format!("{v:?}")
}

/// Shortest text that reads back as exactly `v as f32`.
pub(crate) fn fmt_f32(v: f64) -> String {
    format!("{:?}", v as f32)
}
