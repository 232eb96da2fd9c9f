//! `batch_window`: the hours of the day in which `batch` jobs may start (`interactive` jobs always
//! may). Written `HH:MM-HH:MM`, optionally followed by a zone: nothing (the server's local time,
//! daylight saving included, from the process's `TZ` or `/etc/localtime`, so an IANA zone is chosen
//! with `TZ=Europe/Paris`), `UTC`, or a fixed offset `+01:00` / `-05:00`. A window whose end is
//! before its start spans midnight (`20:00-06:00`); the end minute is outside it. Empty: always open.
//! A batch job that is running when the window closes runs to its end.

use std::fmt;

/// Minutes in a day.
const DAY_MINUTES: i64 = 24 * 60;

/// The zone a window's clock times are read in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WindowZone {
    /// The server's local time (with its daylight saving).
    Local,
    /// A fixed offset from UTC, in minutes east.
    Fixed(i64),
}

/// When `batch` jobs may start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct BatchWindow {
    /// `None`: always open. Otherwise start and end minute of the day and the zone.
    hours: Option<(i64, i64, WindowZone)>,
}

/// Why a window does not parse.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("batch_window '{0}' is not HH:MM-HH:MM with an optional zone (UTC or ±HH:MM), e.g. \"20:00-06:00\"")]
pub struct BadWindow(String);

impl BatchWindow {
    /// Always open.
    pub const ALWAYS: BatchWindow = BatchWindow { hours: None };

    /// Parse the configuration's text.
    pub fn parse(text: &str) -> Result<Self, BadWindow> {
        let bad = || BadWindow(text.to_string());
        let t = text.trim();
        if t.is_empty() {
            return Ok(Self::ALWAYS);
        }
        let (span, zone) = match t.split_once(char::is_whitespace) {
            Some((span, zone)) => (span, parse_zone(zone.trim()).ok_or_else(bad)?),
            None => (t, WindowZone::Local),
        };
        let (a, b) = span.split_once('-').ok_or_else(bad)?;
        let (start, end) = (clock_minutes(a).ok_or_else(bad)?, clock_minutes(b).ok_or_else(bad)?);
        if start == end {
            return Err(bad());
        }
        Ok(Self { hours: Some((start, end, zone)) })
    }

    /// Whether `batch` jobs may start at `now_ms` (Unix ms).
    pub fn is_open(&self, now_ms: i64) -> bool {
        let Some((start, end, zone)) = self.hours else { return true };
        let m = minute_of_day(now_ms, zone);
        if start < end {
            (start..end).contains(&m)
        } else {
            m >= start || m < end
        }
    }

    /// When the window next opens after `now_ms` (Unix ms, at a whole minute), if it is closed now.
    pub fn next_open(&self, now_ms: i64) -> Option<i64> {
        let (start, _, zone) = self.hours?;
        if self.is_open(now_ms) {
            return None;
        }
        let m = minute_of_day(now_ms, zone);
        let wait_min = (start - m).rem_euclid(DAY_MINUTES);
        let minute_start = now_ms - now_ms.rem_euclid(60_000);
        // A daylight-saving change in between moves local opening by its shift: look again then.
        Some(minute_start + wait_min.max(1) * 60_000)
    }
}

impl fmt::Display for BatchWindow {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let Some((start, end, zone)) = self.hours else { return Ok(()) };
        let hm = |m: i64| format!("{:02}:{:02}", m / 60, m % 60);
        write!(f, "{}-{}", hm(start), hm(end))?;
        match zone {
            WindowZone::Local => Ok(()),
            WindowZone::Fixed(0) => write!(f, " UTC"),
            WindowZone::Fixed(o) => write!(f, " {}{}", if o < 0 { '-' } else { '+' }, hm(o.abs())),
        }
    }
}

impl TryFrom<String> for BatchWindow {
    type Error = BadWindow;
    fn try_from(s: String) -> Result<Self, BadWindow> {
        Self::parse(&s)
    }
}

impl From<BatchWindow> for String {
    fn from(w: BatchWindow) -> String {
        w.to_string()
    }
}

impl serde::Serialize for BatchWindow {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> serde::Deserialize<'de> for BatchWindow {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        Self::parse(&s).map_err(serde::de::Error::custom)
    }
}

/// `HH:MM` (00:00–23:59) as minutes of the day.
fn clock_minutes(s: &str) -> Option<i64> {
    let (h, m) = s.split_once(':')?;
    if h.len() != 2 || m.len() != 2 || !(h.bytes().chain(m.bytes())).all(|c| c.is_ascii_digit()) {
        return None;
    }
    let (h, m): (i64, i64) = (h.parse().ok()?, m.parse().ok()?);
    (h < 24 && m < 60).then_some(h * 60 + m)
}

fn parse_zone(s: &str) -> Option<WindowZone> {
    if s.eq_ignore_ascii_case("utc") || s == "Z" {
        return Some(WindowZone::Fixed(0));
    }
    let sign = match s.as_bytes().first()? {
        b'+' => 1,
        b'-' => -1,
        _ => return None,
    };
    let m = clock_minutes(&s[1..])?;
    (m <= 14 * 60).then_some(WindowZone::Fixed(sign * m))
}

/// The minute of the day at `now_ms` in `zone`.
fn minute_of_day(now_ms: i64, zone: WindowZone) -> i64 {
    let offset_min = match zone {
        WindowZone::Fixed(o) => o,
        WindowZone::Local => local_offset_seconds(now_ms.div_euclid(1000)) / 60,
    };
    (now_ms.div_euclid(60_000) + offset_min).rem_euclid(DAY_MINUTES)
}

/// The local zone's offset from UTC at a Unix time (seconds east), by `localtime_r`.
fn local_offset_seconds(unix_s: i64) -> i64 {
    let t = unix_s as libc::time_t;
    // SAFETY: `localtime_r` writes only into the `tm` we own; a null return leaves it unused.
    unsafe {
        let mut tm: libc::tm = std::mem::zeroed();
        if libc::localtime_r(&t, &mut tm).is_null() {
            0
        } else {
            tm.tm_gmtoff
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 2026-12-18T00:00:00Z.
    const MIDNIGHT_UTC: i64 = 1_797_552_000_000;
    const HOUR: i64 = 3_600_000;

    #[test]
    fn a_window_over_midnight_is_open_from_its_start_to_before_its_end() {
        let w = BatchWindow::parse("20:00-06:00 UTC").unwrap();
        for (h, open) in [(0, true), (5, true), (6, false), (12, false), (19, false), (20, true), (23, true)]
        {
            assert_eq!(w.is_open(MIDNIGHT_UTC + h * HOUR), open, "{h}:00");
        }
        assert!(w.is_open(MIDNIGHT_UTC + 6 * HOUR - 1));
        // Closed at 12:00:30: opens at 20:00, 7 h 59 min 30 s later.
        let noon = MIDNIGHT_UTC + 12 * HOUR + 30_000;
        assert_eq!(w.next_open(noon), Some(MIDNIGHT_UTC + 20 * HOUR));
        assert_eq!(w.next_open(MIDNIGHT_UTC + 21 * HOUR), None);
    }

    #[test]
    fn a_window_within_a_day_and_fixed_offsets() {
        // 09:00–17:00 at +02:00 is 07:00–15:00 UTC.
        let w = BatchWindow::parse("09:00-17:00 +02:00").unwrap();
        assert!(!w.is_open(MIDNIGHT_UTC + 6 * HOUR + 59 * 60_000));
        assert!(w.is_open(MIDNIGHT_UTC + 7 * HOUR));
        assert!(w.is_open(MIDNIGHT_UTC + 15 * HOUR - 1));
        assert!(!w.is_open(MIDNIGHT_UTC + 15 * HOUR));
        assert_eq!(w.next_open(MIDNIGHT_UTC + 16 * HOUR), Some(MIDNIGHT_UTC + 31 * HOUR));
        let west = BatchWindow::parse("22:30-05:15 -05:00").unwrap();
        // 22:30 at −05:00 is 03:30 UTC.
        assert!(!west.is_open(MIDNIGHT_UTC + 3 * HOUR + 29 * 60_000));
        assert!(west.is_open(MIDNIGHT_UTC + 3 * HOUR + 30 * 60_000));
    }

    #[test]
    fn text_round_trips_and_bad_text_is_refused() {
        for text in ["", "20:00-06:00", "20:00-06:00 UTC", "09:00-17:00 +02:00", "22:30-05:15 -05:00"] {
            assert_eq!(BatchWindow::parse(text).unwrap().to_string(), text);
        }
        assert_eq!(BatchWindow::parse("  ").unwrap(), BatchWindow::ALWAYS);
        assert!(BatchWindow::ALWAYS.is_open(0) && BatchWindow::ALWAYS.next_open(0).is_none());
        for bad in [
            "20-06",
            "20:00",
            "20:00-06:00 Mars",
            "24:00-06:00",
            "20:00-06:60",
            "8:00-16:00",
            "20:00-20:00",
            "20:00-06:00 +15:00",
            "20:00–06:00",
        ] {
            assert!(BatchWindow::parse(bad).is_err(), "{bad}");
        }
    }
}
