//! Hokuyo SCIP 2.0, the protocol of URG / UTM / UST scanners (over TCP on Ethernet models).
//!
//! Every command is one line ending in LF. A response echoes the command line, then a status line
//! (two characters and a checksum), then data lines, then an empty line. Each data line carries up
//! to 64 characters and a checksum character: the sum of the line's bytes, its low 6 bits, plus
//! 0x30. Numbers are written 6 bits per character (character minus 0x30), most significant first:
//! two characters for small values, three for ranges (mm), four for timestamps (ms, 24 bits).
//!
//! Commands used: `SCIP2.0` (switch protocol), `PP` (parameters: `DMIN`, `DMAX`, `ARES`, `AMIN`,
//! `AMAX`, `AFRT`, `SCAN`), `BM` (laser on), `QT` (laser off), `GD` (one scan) and `MD`
//! (continuous scans: status `00` accepts, then each scan comes with status `99`).

use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum ScipError {
    #[error("line {line}: checksum {found:?} where {expected:?} was computed")]
    Checksum {
        line: usize,
        found: char,
        expected: char,
    },
    #[error("line {line}: character {byte:#04x} is outside the SCIP encoding (0x30-0x6f)")]
    BadCharacter { line: usize, byte: u8 },
    #[error("response to {command:?} has status {status:?}")]
    Status { command: String, status: String },
    #[error("response is missing its {0}")]
    Missing(&'static str),
    #[error("parameter {0} is missing or not a number")]
    Parameter(&'static str),
    #[error("scan data holds {found} characters, not a whole number of {width}-character values")]
    Length { found: usize, width: usize },
}

impl ScipError {
    pub fn reason(&self) -> &'static str {
        match self {
            ScipError::Checksum { .. } => "checksum",
            ScipError::BadCharacter { .. } => "bad_character",
            ScipError::Status { .. } => "status",
            ScipError::Missing(_) => "incomplete",
            ScipError::Parameter(_) => "parameter",
            ScipError::Length { .. } => "length",
        }
    }
}

/// The checksum character of a line's bytes.
pub fn checksum(bytes: &[u8]) -> u8 {
    (bytes.iter().fold(0u32, |sum, b| sum + u32::from(*b)) & 0x3f) as u8 + 0x30
}

/// A number written in SCIP's 6-bit characters.
pub fn decode(chars: &[u8], line: usize) -> Result<u32, ScipError> {
    chars.iter().try_fold(0u32, |value, byte| {
        if (0x30..=0x6f).contains(byte) {
            Ok((value << 6) | u32::from(byte - 0x30))
        } else {
            Err(ScipError::BadCharacter { line, byte: *byte })
        }
    })
}

/// `value` in `width` SCIP characters.
pub fn encode(value: u32, width: usize) -> Vec<u8> {
    (0..width)
        .rev()
        .map(|k| ((value >> (6 * k)) & 0x3f) as u8 + 0x30)
        .collect()
}

/// One response, split into its parts, every checksum checked.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Response {
    pub echo: String,
    pub status: String,
    /// Data lines without their checksum characters.
    pub lines: Vec<Vec<u8>>,
}

impl Response {
    /// Parses a response block: its lines without LF, the final empty line excluded.
    pub fn parse(block: &[&[u8]]) -> Result<Self, ScipError> {
        let echo = block.first().ok_or(ScipError::Missing("echo"))?;
        let status_line = block.get(1).ok_or(ScipError::Missing("status"))?;
        let status = match status_line.len() {
            // SCIP 1.1 replies to "SCIP2.0" with a bare status.
            0..=1 => return Err(ScipError::Missing("status")),
            2 => status_line.to_vec(),
            _ => checked(status_line, 2)?,
        };
        let lines = block[2..]
            .iter()
            .enumerate()
            .map(|(i, l)| checked(l, i + 3))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            echo: String::from_utf8_lossy(echo).into_owned(),
            status: String::from_utf8_lossy(&status).into_owned(),
            lines,
        })
    }

    /// Fails unless the status is one of `accepted`.
    pub fn expect_status(&self, accepted: &[&str]) -> Result<&Self, ScipError> {
        if accepted.contains(&self.status.as_str()) {
            Ok(self)
        } else {
            Err(ScipError::Status {
                command: self.echo.clone(),
                status: self.status.clone(),
            })
        }
    }
}

fn checked(line: &[u8], number: usize) -> Result<Vec<u8>, ScipError> {
    let (data, sum) = line.split_at(line.len() - 1);
    let expected = checksum(data);
    if sum[0] != expected {
        return Err(ScipError::Checksum {
            line: number,
            found: char::from(sum[0]),
            expected: char::from(expected),
        });
    }
    Ok(data.to_vec())
}

/// The scanner's geometry, from `PP`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Parameters {
    pub min_range_mm: u32,
    pub max_range_mm: u32,
    /// Steps in a full turn.
    pub steps_per_turn: u32,
    pub first_step: u32,
    pub last_step: u32,
    /// The step pointing forward.
    pub front_step: u32,
    pub scans_per_minute: u32,
}

impl Parameters {
    pub fn from_response(response: &Response) -> Result<Self, ScipError> {
        let get = |name: &'static str| {
            response
                .lines
                .iter()
                .filter_map(|l| std::str::from_utf8(l).ok())
                .find_map(|l| {
                    l.strip_prefix(name)?
                        .strip_prefix(':')?
                        .trim_end_matches(';')
                        .parse::<u32>()
                        .ok()
                })
                .ok_or(ScipError::Parameter(name))
        };
        Ok(Self {
            min_range_mm: get("DMIN")?,
            max_range_mm: get("DMAX")?,
            steps_per_turn: get("ARES")?,
            first_step: get("AMIN")?,
            last_step: get("AMAX")?,
            front_step: get("AFRT")?,
            scans_per_minute: get("SCAN")?,
        })
    }

    /// Angle of step `step` from the front, counter-clockwise, radians.
    pub fn angle_rad(&self, step: u32) -> f64 {
        (f64::from(step) - f64::from(self.front_step)) * std::f64::consts::TAU
            / f64::from(self.steps_per_turn)
    }
}

/// `MD` for steps `first..=last`, every scan (`scans` 0: until stopped).
pub fn md_command(first: u32, last: u32, scans: u32) -> String {
    format!("MD{first:04}{last:04}00{}{scans:02}\n", 0)
}

/// `GD` for steps `first..=last`.
pub fn gd_command(first: u32, last: u32) -> String {
    format!("GD{first:04}{last:04}00\n")
}

/// One scan from a `GD` or `MD` response.
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    /// The sensor's clock, milliseconds, 24 bits (wraps every 4.66 hours).
    pub timestamp_ms: u32,
    /// One range per step; values under `DMIN` are the sensor's error codes.
    pub ranges_mm: Vec<u32>,
}

impl Scan {
    /// The timestamp line, then the ranges in 3-character values across the data lines.
    pub fn from_response(response: &Response) -> Result<Self, ScipError> {
        let stamp = response
            .lines
            .first()
            .ok_or(ScipError::Missing("timestamp"))?;
        let timestamp_ms = decode(stamp, 3)?;
        let data: Vec<u8> = response.lines[1..].concat();
        if !data.len().is_multiple_of(3) {
            return Err(ScipError::Length {
                found: data.len(),
                width: 3,
            });
        }
        let ranges_mm = data
            .chunks(3)
            .map(|c| decode(c, 4))
            .collect::<Result<_, _>>()?;
        Ok(Self {
            timestamp_ms,
            ranges_mm,
        })
    }
}

/// Writes a response block as a scanner would (for emulators and tests): echo, status with
/// checksum, `payload` cut into 64-character lines each with its checksum, empty line.
pub fn write_response(echo: &str, status: &str, payload_lines: &[Vec<u8>]) -> Vec<u8> {
    let mut out = Vec::new();
    out.extend(echo.trim_end_matches('\n').as_bytes());
    out.push(b'\n');
    out.extend(status.as_bytes());
    out.push(checksum(status.as_bytes()));
    out.push(b'\n');
    for line in payload_lines {
        out.extend(line);
        out.push(checksum(line));
        out.push(b'\n');
    }
    out.push(b'\n');
    out
}

/// The data lines of a scan: the timestamp line, then the ranges cut into 64-character lines.
pub fn scan_lines(timestamp_ms: u32, ranges_mm: &[u32]) -> Vec<Vec<u8>> {
    let data: Vec<u8> = ranges_mm.iter().flat_map(|r| encode(*r, 3)).collect();
    std::iter::once(encode(timestamp_ms, 4))
        .chain(data.chunks(64).map(<[u8]>::to_vec))
        .collect()
}

/// Splits a byte stream into response blocks (each block's lines, without LFs).
#[derive(Debug, Default)]
pub struct BlockSplitter {
    buffer: Vec<u8>,
}

impl BlockSplitter {
    pub fn push(&mut self, bytes: &[u8]) {
        self.buffer.extend_from_slice(bytes);
    }

    /// The next complete block, if one has arrived.
    pub fn next_block(&mut self) -> Option<Vec<Vec<u8>>> {
        let end = self.buffer.windows(2).position(|w| w == b"\n\n")?;
        let block: Vec<Vec<u8>> = self.buffer[..end]
            .split(|b| *b == b'\n')
            .map(<[u8]>::to_vec)
            .collect();
        self.buffer.drain(..end + 2);
        Some(block)
    }

    /// Bytes waiting for the end of their block.
    pub fn pending(&self) -> usize {
        self.buffer.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_manuals_examples_encode_and_decode() {
        // SCIP 2.0 specification: "CB" is 1234, "1Dh" is 5432, "m2@0" is 16000000.
        assert_eq!(decode(b"CB", 1).unwrap(), 1234);
        assert_eq!(decode(b"1Dh", 1).unwrap(), 5432);
        assert_eq!(decode(b"m2@0", 1).unwrap(), 16_000_000);
        assert_eq!(encode(5432, 3), b"1Dh");
        assert_eq!(checksum(b"00"), b'P');
        assert!(matches!(
            decode(b"1~h", 7),
            Err(ScipError::BadCharacter {
                line: 7,
                byte: b'~'
            })
        ));
    }

    #[test]
    fn a_written_scan_parses_back_and_a_flipped_byte_is_caught() {
        let ranges: Vec<u32> = (0..1081).map(|i| 500 + 37 * i).collect();
        let bytes = write_response(&md_command(0, 1080, 0), "99", &scan_lines(123_456, &ranges));
        let mut splitter = BlockSplitter::default();
        splitter.push(&bytes[..100]);
        assert!(splitter.next_block().is_none());
        splitter.push(&bytes[100..]);
        let block = splitter.next_block().unwrap();
        let lines: Vec<&[u8]> = block.iter().map(Vec::as_slice).collect();
        let response = Response::parse(&lines).unwrap();
        response.expect_status(&["99"]).unwrap();
        let scan = Scan::from_response(&response).unwrap();
        assert_eq!(scan.timestamp_ms, 123_456);
        assert_eq!(scan.ranges_mm, ranges);
        let mut corrupt = bytes.clone();
        corrupt[40] ^= 0x01;
        let mut splitter = BlockSplitter::default();
        splitter.push(&corrupt);
        let block = splitter.next_block().unwrap();
        let lines: Vec<&[u8]> = block.iter().map(Vec::as_slice).collect();
        assert_eq!(Response::parse(&lines).unwrap_err().reason(), "checksum");
    }

    #[test]
    fn parameters_give_the_utm30lx_geometry() {
        let lines: Vec<Vec<u8>> = [
            "MODL:UTM-30LX",
            "DMIN:23",
            "DMAX:60000",
            "ARES:1440",
            "AMIN:0",
            "AMAX:1080",
            "AFRT:540",
            "SCAN:2400",
        ]
        .iter()
        .map(|l| format!("{l};").into_bytes())
        .collect();
        let bytes = write_response("PP", "00", &lines);
        let mut splitter = BlockSplitter::default();
        splitter.push(&bytes);
        let block = splitter.next_block().unwrap();
        let lines: Vec<&[u8]> = block.iter().map(Vec::as_slice).collect();
        let p = Parameters::from_response(&Response::parse(&lines).unwrap()).unwrap();
        assert_eq!(p.last_step, 1080);
        assert!((p.angle_rad(0) + 135f64.to_radians()).abs() < 1e-12);
        assert!((p.angle_rad(1080) - 135f64.to_radians()).abs() < 1e-12);
    }
}
