//! The can-utils log format, as `candump -l` writes and `canplayer` reads:
//!
//! ```text
//! (1436509052.249713) can0 123#DEADBEEF
//! ```
//!
//! Standard ids have three hex digits, extended ids eight; `123#R` (optionally
//! `123#R4`) is a remote frame. CAN FD (`##`) lines are refused with an error.
//! Reading reports the 1-based line number of the first bad line.

use crate::frame::{CanFrame, CanId};
use std::fmt::Write as _;
use std::time::Duration;

/// One line of a log: when, on which interface, what frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogRecord {
    /// Time since the Unix epoch (or any fixed epoch), microsecond resolution.
    pub timestamp: Duration,
    /// Interface name, `can0`, `vcan0`.
    pub interface: String,
    /// The frame.
    pub frame: CanFrame,
}

/// A log line that is not in the can-utils format.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("line {line}: {kind}")]
pub struct ParseError {
    /// 1-based line number.
    pub line: usize,
    /// What is wrong with it.
    pub kind: ParseErrorKind,
}

/// What is wrong with a log line.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseErrorKind {
    /// Not three whitespace-separated fields `(time) iface frame`.
    #[error("expected `(seconds.micros) interface ID#DATA`")]
    Shape,
    /// The timestamp is not `(seconds.fraction)`.
    #[error("bad timestamp {0:?}")]
    Timestamp(String),
    /// The id is not 3 (standard) or 8 (extended) hex digits in range.
    #[error("bad CAN id {0:?}")]
    Id(String),
    /// The data is not an even number of hex digits, at most 8 bytes.
    #[error("bad data {0:?}")]
    Data(String),
    /// CAN FD frames (`##`) are not part of this protocol.
    #[error("CAN FD frames are not supported")]
    CanFd,
}

/// Parse one line (without its line break).
pub fn parse_line(text: &str) -> Result<LogRecord, ParseErrorKind> {
    let mut fields = text.split_whitespace();
    let (Some(ts), Some(iface), Some(frame), None) =
        (fields.next(), fields.next(), fields.next(), fields.next())
    else {
        return Err(ParseErrorKind::Shape);
    };
    let timestamp = parse_timestamp(ts).ok_or_else(|| ParseErrorKind::Timestamp(ts.to_string()))?;
    let frame = parse_frame(frame)?;
    Ok(LogRecord {
        timestamp,
        interface: iface.to_string(),
        frame,
    })
}

fn parse_timestamp(ts: &str) -> Option<Duration> {
    let inner = ts.strip_prefix('(')?.strip_suffix(')')?;
    let (secs, frac) = inner.split_once('.')?;
    // Microseconds at most, as candump writes them: more digits would be
    // dropped when the log is written again (found by the fuzzer).
    if secs.is_empty() || frac.is_empty() || frac.len() > 6 {
        return None;
    }
    if !secs.bytes().all(|b| b.is_ascii_digit()) || !frac.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let secs: u64 = secs.parse().ok()?;
    let micros: u32 = format!("{frac:0<6}").parse().ok()?;
    Some(Duration::new(secs, micros * 1000))
}

/// Parse `ID#DATA` (the third field of a log line, also `cansend` syntax).
pub fn parse_frame(text: &str) -> Result<CanFrame, ParseErrorKind> {
    let (id, data) = text
        .split_once('#')
        .ok_or_else(|| ParseErrorKind::Id(text.to_string()))?;
    if data.starts_with('#') {
        return Err(ParseErrorKind::CanFd);
    }
    let bad_id = || ParseErrorKind::Id(id.to_string());
    if !id.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(bad_id());
    }
    let id = match id.len() {
        3 => CanId::standard(u16::from_str_radix(id, 16).map_err(|_| bad_id())?)
            .map_err(|_| bad_id())?,
        8 => CanId::extended(u32::from_str_radix(id, 16).map_err(|_| bad_id())?)
            .map_err(|_| bad_id())?,
        _ => return Err(bad_id()),
    };
    let bad_data = || ParseErrorKind::Data(data.to_string());
    if let Some(rest) = data.strip_prefix(['R', 'r']) {
        let len = match rest {
            "" => 0,
            d if d.len() == 1 => d.parse::<u8>().map_err(|_| bad_data())?,
            _ => return Err(bad_data()),
        };
        return CanFrame::remote(id, len).map_err(|_| bad_data());
    }
    let hex: String = data.chars().filter(|&c| c != '.').collect();
    if !hex.len().is_multiple_of(2) || hex.len() > 16 || !hex.bytes().all(|b| b.is_ascii_hexdigit())
    {
        return Err(bad_data());
    }
    let bytes: Vec<u8> = (0..hex.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&hex[i..i + 2], 16))
        .collect::<Result<_, _>>()
        .map_err(|_| bad_data())?;
    CanFrame::new(id, &bytes).map_err(|_| bad_data())
}

/// Parse a whole log. Blank lines are skipped; the first bad line is an error.
pub fn parse_log(text: &str) -> Result<Vec<LogRecord>, ParseError> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| parse_line(l).map_err(|kind| ParseError { line: i + 1, kind }))
        .collect()
}

/// Format one record as a log line (no line break).
pub fn format_line(record: &LogRecord) -> String {
    let mut s = String::with_capacity(40);
    // Writing into a String cannot fail.
    let _ = write!(
        s,
        "({}.{:06}) {} {}",
        record.timestamp.as_secs(),
        record.timestamp.subsec_micros(),
        record.interface,
        record.frame
    );
    s
}

/// Format records as a log, one line each, each ending in `\n`.
pub fn format_log<'a>(records: impl IntoIterator<Item = &'a LogRecord>) -> String {
    let mut out = String::new();
    for r in records {
        out.push_str(&format_line(r));
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_can_utils_example() {
        let r = parse_line("(1436509052.249713) can0 123#DEADBEEF").unwrap();
        assert_eq!(r.timestamp, Duration::new(1436509052, 249_713_000));
        assert_eq!(r.interface, "can0");
        assert_eq!(r.frame.id(), CanId::Standard(0x123));
        assert_eq!(r.frame.data(), &[0xDE, 0xAD, 0xBE, 0xEF]);
        assert_eq!(format_line(&r), "(1436509052.249713) can0 123#DEADBEEF");
    }

    #[test]
    fn extended_remote_and_empty_frames() {
        let r = parse_line("(1.000001) vcan0 12345678#").unwrap();
        assert_eq!(r.frame.id(), CanId::Extended(0x1234_5678));
        assert!(r.frame.is_empty());
        let r = parse_line("(1.5) can1 7FF#R").unwrap();
        assert!(r.frame.is_remote());
        assert_eq!(format_line(&r), "(1.500000) can1 7FF#R");
    }

    #[test]
    fn a_timestamp_finer_than_microseconds_is_refused() {
        // Found by the `candump_log` fuzz target: a seventh digit was read,
        // then lost when the log was written again.
        assert!(matches!(
            parse_line("(1765497697.6800004) vcan0 184#20"),
            Err(ParseErrorKind::Timestamp(_))
        ));
        let r = parse_line("(1.68) vcan0 184#20").unwrap();
        assert_eq!(parse_line(&format_line(&r)).unwrap(), r);
    }

    #[test]
    fn bad_lines_name_their_line_number() {
        let log = "(1.000000) can0 123#00\n\n(2.000000) can0 123#0\n";
        let err = parse_log(log).unwrap_err();
        assert_eq!(err.line, 3);
        assert!(matches!(err.kind, ParseErrorKind::Data(_)));
        for bad in [
            "can0 123#00",
            "(x.1) can0 123#00",
            "(1.0) can0 800#00",
            "(1.0) can0 1234#00",
            "(1.0) can0 123#001122334455667788",
            "(1.0) can0 123##100",
            "(1.0) can0 123#00 extra",
            "(1) can0 123#00",
        ] {
            assert!(parse_line(bad).is_err(), "{bad} should not parse");
        }
    }
}
