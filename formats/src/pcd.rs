//! Point Cloud Library PCD files (format 0.7), ascii and binary.
//!
//! Written with fields `x y z intensity ring label` (f32 x 4, u16, u8). Read with any fields in
//! any order: `x`, `y`, `z` are required; `intensity` (or `i`), `ring` and `label` are used when
//! present; the rest are skipped. Points with a NaN coordinate (the "no return" of organised
//! clouds) are dropped and counted. `binary_compressed` is refused with a clear error.

use lidarfleet_proto::sensors::{Point, PointLabel};
use thiserror::Error;

/// How to store the points.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PcdEncoding {
    Ascii,
    Binary,
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum PcdError {
    #[error("header line {line}: {reason}")]
    Header { line: usize, reason: String },
    #[error("DATA {0} is not supported (use ascii or binary)")]
    Unsupported(String),
    #[error("point {index}: {reason}")]
    Data { index: usize, reason: String },
    #[error("the file ends after {read} of {expected} points (byte offset {offset})")]
    Truncated {
        read: usize,
        expected: usize,
        offset: usize,
    },
}

/// A cloud read from a PCD file.
#[derive(Debug, Clone, PartialEq)]
pub struct PcdCloud {
    pub points: Vec<Point>,
    /// Points dropped for a NaN coordinate.
    pub dropped_nan: usize,
}

/// The file's bytes for `points`.
pub fn write(points: &[Point], encoding: PcdEncoding) -> Vec<u8> {
    let data = match encoding {
        PcdEncoding::Ascii => "ascii",
        PcdEncoding::Binary => "binary",
    };
    let mut out = format!(
        "# .PCD v0.7 - Point Cloud Data file format (lidarfleet)\nVERSION 0.7\nFIELDS x y z intensity ring label\nSIZE 4 4 4 4 2 1\nTYPE F F F F U U\nCOUNT 1 1 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n",
        n = points.len()
    )
    .into_bytes();
    for p in points {
        match encoding {
            PcdEncoding::Ascii => out.extend(
                format!(
                    "{} {} {} {} {} {}\n",
                    p.x_m, p.y_m, p.z_m, p.intensity, p.ring, p.label as u8
                )
                .bytes(),
            ),
            PcdEncoding::Binary => {
                for v in [p.x_m, p.y_m, p.z_m, p.intensity] {
                    out.extend(v.to_le_bytes());
                }
                out.extend(p.ring.to_le_bytes());
                out.push(p.label as u8);
            }
        }
    }
    out
}

#[derive(Debug, Clone, Copy)]
struct Field {
    size: usize,
    kind: u8,
    count: usize,
}

impl Field {
    fn value(&self, bytes: &[u8]) -> f64 {
        let b = |n: usize| &bytes[..n];
        match (self.kind, self.size) {
            (b'F', 4) => f64::from(f32::from_le_bytes(b(4).try_into().unwrap_or_default())),
            (b'F', 8) => f64::from_le_bytes(b(8).try_into().unwrap_or_default()),
            (b'U', 1) => f64::from(bytes[0]),
            (b'U', 2) => f64::from(u16::from_le_bytes(b(2).try_into().unwrap_or_default())),
            (b'U', 4) => f64::from(u32::from_le_bytes(b(4).try_into().unwrap_or_default())),
            (b'I', 1) => f64::from(bytes[0] as i8),
            (b'I', 2) => f64::from(i16::from_le_bytes(b(2).try_into().unwrap_or_default())),
            (b'I', 4) => f64::from(i32::from_le_bytes(b(4).try_into().unwrap_or_default())),
            _ => f64::NAN,
        }
    }
}

/// Reads a PCD file's bytes.
pub fn read(bytes: &[u8]) -> Result<PcdCloud, PcdError> {
    let mut names: Vec<String> = Vec::new();
    let (mut sizes, mut kinds, mut counts) = (Vec::new(), Vec::new(), Vec::new());
    let mut points_expected = None;
    let mut offset = 0;
    let mut line_number = 0;
    let data = loop {
        let end = bytes[offset..]
            .iter()
            .position(|b| *b == b'\n')
            .map(|i| offset + i + 1)
            .ok_or(PcdError::Header {
                line: line_number + 1,
                reason: "the header has no DATA line".into(),
            })?;
        line_number += 1;
        let line = std::str::from_utf8(&bytes[offset..end])
            .map_err(|_| PcdError::Header {
                line: line_number,
                reason: "not text".into(),
            })?
            .trim();
        offset = end;
        let header_error = |reason: String| PcdError::Header {
            line: line_number,
            reason,
        };
        let mut words = line.split_whitespace();
        let Some(key) = words.next() else { continue };
        let rest: Vec<&str> = words.collect();
        let numbers = |rest: &[&str]| {
            rest.iter()
                .map(|w| {
                    w.parse::<usize>()
                        .map_err(|_| header_error(format!("{w:?} is not a number")))
                })
                .collect::<Result<Vec<_>, _>>()
        };
        match key {
            k if k.starts_with('#') => {}
            "VERSION" | "VIEWPOINT" | "WIDTH" | "HEIGHT" => {}
            "FIELDS" => names = rest.iter().map(|s| s.to_string()).collect(),
            "SIZE" => sizes = numbers(&rest)?,
            "COUNT" => counts = numbers(&rest)?,
            "TYPE" => {
                kinds = rest
                    .iter()
                    .map(|t| t.bytes().next().unwrap_or(b'?'))
                    .collect()
            }
            "POINTS" => {
                points_expected = Some(
                    *numbers(&rest)?
                        .first()
                        .ok_or_else(|| header_error("POINTS without a count".into()))?,
                )
            }
            "DATA" => break rest.first().map(|s| s.to_string()).unwrap_or_default(),
            other => return Err(header_error(format!("unknown header field {other:?}"))),
        }
    };
    if counts.is_empty() {
        counts = vec![1; names.len()];
    }
    if names.is_empty()
        || sizes.len() != names.len()
        || kinds.len() != names.len()
        || counts.len() != names.len()
    {
        return Err(PcdError::Header {
            line: line_number,
            reason: format!(
                "FIELDS, SIZE, TYPE and COUNT disagree ({} fields)",
                names.len()
            ),
        });
    }
    let fields: Vec<Field> = (0..names.len())
        .map(|i| Field {
            size: sizes[i],
            kind: kinds[i],
            count: counts[i],
        })
        .collect();
    if let Some(bad) = fields
        .iter()
        .position(|f| !matches!((f.kind, f.size), (b'F', 4 | 8) | (b'U' | b'I', 1 | 2 | 4)))
    {
        return Err(PcdError::Header {
            line: line_number,
            reason: format!("field {} has unsupported TYPE/SIZE", names[bad]),
        });
    }
    let position = |wanted: &[&str]| names.iter().position(|n| wanted.contains(&n.as_str()));
    let (Some(ix), Some(iy), Some(iz)) = (position(&["x"]), position(&["y"]), position(&["z"]))
    else {
        return Err(PcdError::Header {
            line: line_number,
            reason: "fields x, y and z are required".into(),
        });
    };
    let (ii, ir, il) = (
        position(&["intensity", "i"]),
        position(&["ring"]),
        position(&["label"]),
    );
    let expected = points_expected.ok_or(PcdError::Header {
        line: line_number,
        reason: "POINTS is missing".into(),
    })?;
    let mut cloud = PcdCloud {
        points: Vec::with_capacity(expected.min(1 << 24)),
        dropped_nan: 0,
    };
    let push = |values: &[f64], index: usize, cloud: &mut PcdCloud| -> Result<(), PcdError> {
        let (x, y, z) = (values[ix], values[iy], values[iz]);
        if x.is_nan() || y.is_nan() || z.is_nan() {
            cloud.dropped_nan += 1;
            return Ok(());
        }
        if !(x.is_finite() && y.is_finite() && z.is_finite()) {
            return Err(PcdError::Data {
                index,
                reason: "infinite coordinate".into(),
            });
        }
        let label = il.map_or(Some(PointLabel::Unlabelled), |i| {
            PointLabel::from_u8(values[i] as u8)
        });
        cloud.points.push(Point {
            x_m: x as f32,
            y_m: y as f32,
            z_m: z as f32,
            intensity: ii.map_or(0.0, |i| values[i] as f32),
            ring: ir.map_or(0, |i| values[i] as u16),
            label: label.ok_or(PcdError::Data {
                index,
                reason: "label is not a lidarfleet label".into(),
            })?,
        });
        Ok(())
    };
    let mut values = vec![0.0; fields.len()];
    match data.as_str() {
        "ascii" => {
            let text = std::str::from_utf8(&bytes[offset..]).map_err(|_| PcdError::Data {
                index: 0,
                reason: "ascii data is not text".into(),
            })?;
            let mut read = 0;
            for line in text.lines().filter(|l| !l.trim().is_empty()) {
                if read == expected {
                    break;
                }
                let mut words = line.split_whitespace();
                for (k, field) in fields.iter().enumerate() {
                    let first = words.next().ok_or(PcdError::Data {
                        index: read,
                        reason: format!("missing field {}", names[k]),
                    })?;
                    values[k] = if first.eq_ignore_ascii_case("nan") {
                        f64::NAN
                    } else {
                        first.parse().map_err(|_| PcdError::Data {
                            index: read,
                            reason: format!("{first:?} is not a number"),
                        })?
                    };
                    for _ in 1..field.count {
                        words.next();
                    }
                }
                push(&values, read, &mut cloud)?;
                read += 1;
            }
            if read < expected {
                return Err(PcdError::Truncated {
                    read,
                    expected,
                    offset: bytes.len(),
                });
            }
        }
        "binary" => {
            let stride: usize = fields.iter().map(|f| f.size * f.count).sum();
            for index in 0..expected {
                let start = offset + index * stride;
                let Some(record) = bytes.get(start..start + stride) else {
                    return Err(PcdError::Truncated {
                        read: index,
                        expected,
                        offset: start,
                    });
                };
                let mut at = 0;
                for (k, field) in fields.iter().enumerate() {
                    values[k] = field.value(&record[at..]);
                    at += field.size * field.count;
                }
                push(&values, index, &mut cloud)?;
            }
        }
        other => return Err(PcdError::Unsupported(other.to_string())),
    }
    Ok(cloud)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> Vec<Point> {
        (0..50)
            .map(|i| Point {
                x_m: i as f32 * 0.5,
                y_m: -1.25,
                z_m: 0.125,
                intensity: 7.0,
                ring: (i % 16) as u16,
                label: PointLabel::Ground,
            })
            .collect()
    }

    #[test]
    fn ascii_and_binary_round_trip() {
        for encoding in [PcdEncoding::Ascii, PcdEncoding::Binary] {
            let read_back = read(&write(&cloud(), encoding)).unwrap();
            assert_eq!(read_back.points, cloud(), "{encoding:?}");
        }
    }

    #[test]
    fn other_layouts_read_and_nan_points_are_dropped() {
        let file = b"VERSION .7\nFIELDS z y x rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA ascii\n3 2 1 0\nnan nan nan 0\n6 5 4 0\n";
        let c = read(file).unwrap();
        assert_eq!(c.dropped_nan, 1);
        assert_eq!(
            (c.points[1].x_m, c.points[1].y_m, c.points[1].z_m),
            (4.0, 5.0, 6.0)
        );
    }

    #[test]
    fn cut_and_compressed_files_are_refused_with_a_reason() {
        let bytes = write(&cloud(), PcdEncoding::Binary);
        assert!(matches!(
            read(&bytes[..bytes.len() - 10]),
            Err(PcdError::Truncated {
                read: 49,
                expected: 50,
                ..
            })
        ));
        let compressed = String::from_utf8_lossy(&write(&cloud()[..1], PcdEncoding::Ascii))
            .replace("DATA ascii", "DATA binary_compressed");
        assert_eq!(
            read(compressed.as_bytes()),
            Err(PcdError::Unsupported("binary_compressed".into()))
        );
        assert!(matches!(
            read(b"FIELDS x y\nDATA ascii\n"),
            Err(PcdError::Header { .. })
        ));
    }
}
