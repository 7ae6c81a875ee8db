//! 2D scans as CSV, one scan per line, for spreadsheets and scripts.
//!
//! ```text
//! stamp_ns,angle_min_rad,angle_increment_rad,range_min_m,range_max_m,x_m,y_m,yaw_rad,odom_x_m,odom_y_m,odom_yaw_rad,beams,range_0,...,range_{beams-1}
//! ```
//!
//! `x_m, y_m, yaw_rad` is the scan's reference pose (a corrected log's laser pose; empty when
//! unknown), `odom_*` the raw odometry (empty when unknown). Ranges are metres; `inf` means no
//! return. A header line naming the first columns comes first.

use thiserror::Error;

/// The first line of a scan CSV file.
pub const HEADER: &str = "stamp_ns,angle_min_rad,angle_increment_rad,range_min_m,range_max_m,x_m,y_m,yaw_rad,odom_x_m,odom_y_m,odom_yaw_rad,beams,ranges_m...";

/// One row.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanRow {
    pub stamp_ns: u64,
    pub angle_min_rad: f64,
    pub angle_increment_rad: f64,
    pub range_min_m: f64,
    pub range_max_m: f64,
    pub pose: Option<[f64; 3]>,
    pub odometry: Option<[f64; 3]>,
    pub ranges_m: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum CsvError {
    #[error("line {line}: column {column} ({name}) is {problem}")]
    Column {
        line: usize,
        column: usize,
        name: &'static str,
        problem: String,
    },
    #[error("line {line}: {beams} beams declared, {found} ranges found")]
    BeamCount {
        line: usize,
        beams: usize,
        found: usize,
    },
}

fn optional(values: Option<[f64; 3]>) -> String {
    values.map_or(",,".into(), |[a, b, c]| format!("{a},{b},{c}"))
}

impl ScanRow {
    /// The row as a CSV line (no newline).
    pub fn to_line(&self) -> String {
        let ranges: Vec<String> = self
            .ranges_m
            .iter()
            .map(|r| {
                if r.is_infinite() {
                    "inf".into()
                } else {
                    r.to_string()
                }
            })
            .collect();
        format!(
            "{},{},{},{},{},{},{},{},{}",
            self.stamp_ns,
            self.angle_min_rad,
            self.angle_increment_rad,
            self.range_min_m,
            self.range_max_m,
            optional(self.pose),
            optional(self.odometry),
            self.ranges_m.len(),
            ranges.join(",")
        )
    }

    /// Parses a data line (`line` is its 1-based number, for errors).
    pub fn parse(text: &str, line: usize) -> Result<Self, CsvError> {
        let columns: Vec<&str> = text.trim_end().split(',').collect();
        let get = |column: usize, name: &'static str| {
            columns.get(column).copied().ok_or(CsvError::Column {
                line,
                column: column + 1,
                name,
                problem: "missing".into(),
            })
        };
        let number = |column: usize, name: &'static str| -> Result<f64, CsvError> {
            let text = get(column, name)?;
            text.trim().parse::<f64>().map_err(|_| CsvError::Column {
                line,
                column: column + 1,
                name,
                problem: format!("{text:?}, not a number"),
            })
        };
        let triple =
            |first: usize, names: [&'static str; 3]| -> Result<Option<[f64; 3]>, CsvError> {
                if get(first, names[0])?.is_empty()
                    && get(first + 1, names[1])?.is_empty()
                    && get(first + 2, names[2])?.is_empty()
                {
                    return Ok(None);
                }
                Ok(Some([
                    number(first, names[0])?,
                    number(first + 1, names[1])?,
                    number(first + 2, names[2])?,
                ]))
            };
        let stamp = get(0, "stamp_ns")?;
        let stamp_ns = stamp.trim().parse::<u64>().map_err(|_| CsvError::Column {
            line,
            column: 1,
            name: "stamp_ns",
            problem: format!("{stamp:?}, not nanoseconds"),
        })?;
        let beams = number(11, "beams")?;
        if beams < 0.0 || beams.fract() != 0.0 || beams > 16_384.0 {
            return Err(CsvError::Column {
                line,
                column: 12,
                name: "beams",
                problem: format!("{beams}, not a count up to 16384"),
            });
        }
        let beams = beams as usize;
        let found = columns.len().saturating_sub(12);
        if found != beams {
            return Err(CsvError::BeamCount { line, beams, found });
        }
        let ranges_m = (0..beams)
            .map(|i| {
                let r = number(12 + i, "range")?;
                if r.is_nan() || r < 0.0 {
                    return Err(CsvError::Column {
                        line,
                        column: 13 + i,
                        name: "range",
                        problem: format!("{r}, NaN or negative"),
                    });
                }
                Ok(r)
            })
            .collect::<Result<_, _>>()?;
        Ok(Self {
            stamp_ns,
            angle_min_rad: number(1, "angle_min_rad")?,
            angle_increment_rad: number(2, "angle_increment_rad")?,
            range_min_m: number(3, "range_min_m")?,
            range_max_m: number(4, "range_max_m")?,
            pose: triple(5, ["x_m", "y_m", "yaw_rad"])?,
            odometry: triple(8, ["odom_x_m", "odom_y_m", "odom_yaw_rad"])?,
            ranges_m,
        })
    }
}

/// Every data row of a CSV file (the header line is skipped), or each bad line's error.
pub fn read(text: &str) -> impl Iterator<Item = Result<ScanRow, CsvError>> + '_ {
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.starts_with("stamp_ns"))
        .map(|(i, l)| ScanRow::parse(l, i + 1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_round_trip_with_and_without_poses() {
        let row = ScanRow {
            stamp_ns: 976052890244111000,
            angle_min_rad: -std::f64::consts::FRAC_PI_2,
            angle_increment_rad: 1f64.to_radians(),
            range_min_m: 0.0,
            range_max_m: 81.83,
            pose: Some([0.6, -0.03, -0.35]),
            odometry: None,
            ranges_m: vec![1.09, f64::INFINITY, 2.5],
        };
        let text = format!("{HEADER}\n{}\n", row.to_line());
        let rows: Vec<ScanRow> = read(&text).collect::<Result<_, _>>().unwrap();
        assert_eq!(rows, vec![row]);
    }

    #[test]
    fn bad_rows_name_line_and_column() {
        let error = ScanRow::parse("1,0,0.1,0,30,,,,,,,2,1.0,-1", 4).unwrap_err();
        assert!(
            error.to_string().contains("line 4") && error.to_string().contains("column 14"),
            "{error}"
        );
        assert_eq!(
            ScanRow::parse("1,0,0.1,0,30,,,,,,,3,1.0,1.0", 2).unwrap_err(),
            CsvError::BeamCount {
                line: 2,
                beams: 3,
                found: 2
            }
        );
    }
}
