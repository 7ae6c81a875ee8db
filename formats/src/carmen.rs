//! CARMEN logs: one message per line, fields separated by spaces.
//!
//! ```text
//! FLASER n r1..rn x y theta odom_x odom_y odom_theta ipc_timestamp hostname logger_timestamp
//! ROBOTLASER1 type start_angle fov resolution max_range accuracy remission_mode n r1..rn
//!     m e1..em laser_x laser_y laser_theta robot_x robot_y robot_theta tv rv
//!     forward_safety side_safety turn_axis ipc_timestamp hostname logger_timestamp
//! ODOM x y theta tv rv accel ipc_timestamp hostname logger_timestamp
//! ```
//!
//! `FLASER` beams span 180 deg from -90 deg, one beam every 180 / n deg; its poses are the
//! (corrected) laser pose and the raw odometry pose. Lines starting with `#`, empty lines and other
//! message types (`PARAM`, `SYNC`, ...) are skipped; a known message with missing or bad fields is
//! an error naming the line and the field.

use std::f64::consts::PI;
use std::io::BufRead;

use thiserror::Error;

/// A planar pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub x_m: f64,
    pub y_m: f64,
    pub theta_rad: f64,
}

/// One laser scan with its poses.
#[derive(Debug, Clone, PartialEq)]
pub struct LaserRecord {
    pub angle_min_rad: f64,
    pub angle_increment_rad: f64,
    /// Maximum range, when the log says (ROBOTLASER1); FLASER does not.
    pub max_range_m: Option<f64>,
    pub ranges_m: Vec<f64>,
    pub remissions: Vec<f64>,
    /// FLASER: the laser's pose (in a corrected log, the reference pose); ROBOTLASER1: the laser pose.
    pub pose: Pose,
    /// FLASER: raw odometry; ROBOTLASER1: the robot pose.
    pub odometry: Pose,
    /// `ipc_timestamp`, seconds since the Unix epoch.
    pub timestamp_s: f64,
}

/// Wheel odometry.
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryRecord {
    pub pose: Pose,
    pub linear_mps: f64,
    pub angular_radps: f64,
    pub timestamp_s: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    Laser(LaserRecord),
    Odometry(OdometryRecord),
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum CarmenError {
    #[error("line {line}: {message} field {field} ({name}) is {problem}")]
    Field {
        line: usize,
        message: &'static str,
        field: usize,
        name: &'static str,
        problem: String,
    },
    #[error("line {line}: {message} has {extra} fields after its last one")]
    Trailing {
        line: usize,
        message: &'static str,
        extra: usize,
    },
    #[error("line {line}: {message} has {count} readings, more than the limit of 16384")]
    TooMany {
        line: usize,
        message: &'static str,
        count: usize,
    },
    #[error("reading the log: {0}")]
    Io(String),
}

impl CarmenError {
    pub fn reason(&self) -> &'static str {
        match self {
            CarmenError::Field { .. } => "bad_field",
            CarmenError::Trailing { .. } => "trailing_fields",
            CarmenError::TooMany { .. } => "too_many_readings",
            CarmenError::Io(_) => "io",
        }
    }
}

struct Fields<'a> {
    parts: std::str::SplitWhitespace<'a>,
    index: usize,
    line: usize,
    message: &'static str,
}

impl<'a> Fields<'a> {
    fn text(&mut self, name: &'static str) -> Result<&'a str, CarmenError> {
        self.index += 1;
        let (line, message, field) = (self.line, self.message, self.index);
        self.parts.next().ok_or(CarmenError::Field {
            line,
            message,
            field,
            name,
            problem: "missing".into(),
        })
    }

    fn number(&mut self, name: &'static str) -> Result<f64, CarmenError> {
        let text = self.text(name)?;
        match text.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(CarmenError::Field {
                line: self.line,
                message: self.message,
                field: self.index,
                name,
                problem: format!("{text:?}, not a finite number"),
            }),
        }
    }

    fn count(&mut self, name: &'static str) -> Result<usize, CarmenError> {
        let text = self.text(name)?;
        let count = text.parse::<usize>().map_err(|_| CarmenError::Field {
            line: self.line,
            message: self.message,
            field: self.index,
            name,
            problem: format!("{text:?}, not a count"),
        })?;
        if count > 16_384 {
            return Err(CarmenError::TooMany {
                line: self.line,
                message: self.message,
                count,
            });
        }
        Ok(count)
    }

    fn ranges(&mut self, count: usize, name: &'static str) -> Result<Vec<f64>, CarmenError> {
        (0..count)
            .map(|_| {
                let v = self.number(name)?;
                if v < 0.0 {
                    return Err(CarmenError::Field {
                        line: self.line,
                        message: self.message,
                        field: self.index,
                        name,
                        problem: format!("{v}, negative"),
                    });
                }
                Ok(v)
            })
            .collect()
    }

    fn pose(&mut self) -> Result<Pose, CarmenError> {
        Ok(Pose {
            x_m: self.number("x")?,
            y_m: self.number("y")?,
            theta_rad: self.number("theta")?,
        })
    }

    /// `ipc_timestamp hostname logger_timestamp`, and nothing after.
    fn stamps(mut self) -> Result<f64, CarmenError> {
        let stamp = self.number("ipc_timestamp")?;
        self.text("hostname")?;
        self.number("logger_timestamp")?;
        let extra = self.parts.count();
        if extra > 0 {
            return Err(CarmenError::Trailing {
                line: self.line,
                message: self.message,
                extra,
            });
        }
        Ok(stamp)
    }
}

/// Parses one line (`line` is its 1-based number, for errors); `Ok(None)` for lines to skip.
pub fn parse_line(text: &str, line: usize) -> Result<Option<Record>, CarmenError> {
    let mut parts = text.split_whitespace();
    let Some(kind) = parts.next() else {
        return Ok(None);
    };
    let message: &'static str = match kind {
        "FLASER" => "FLASER",
        "ROBOTLASER1" => "ROBOTLASER1",
        "ODOM" => "ODOM",
        _ => return Ok(None),
    };
    let mut f = Fields {
        parts,
        index: 0,
        line,
        message,
    };
    let record = match message {
        "FLASER" => {
            let n = f.count("num_readings")?;
            let ranges_m = f.ranges(n, "range")?;
            let pose = f.pose()?;
            let odometry = f.pose()?;
            let timestamp_s = f.stamps()?;
            let increment = if n > 0 { PI / n as f64 } else { 0.0 };
            Record::Laser(LaserRecord {
                angle_min_rad: -PI / 2.0,
                angle_increment_rad: increment,
                max_range_m: None,
                ranges_m,
                remissions: Vec::new(),
                pose,
                odometry,
                timestamp_s,
            })
        }
        "ROBOTLASER1" => {
            f.number("laser_type")?;
            let start = f.number("start_angle")?;
            f.number("field_of_view")?;
            let resolution = f.number("angular_resolution")?;
            let max_range = f.number("maximum_range")?;
            f.number("accuracy")?;
            f.number("remission_mode")?;
            let n = f.count("num_readings")?;
            let ranges_m = f.ranges(n, "range")?;
            let m = f.count("num_remissions")?;
            let remissions = (0..m)
                .map(|_| f.number("remission"))
                .collect::<Result<_, _>>()?;
            let pose = f.pose()?;
            let odometry = f.pose()?;
            for name in [
                "tv",
                "rv",
                "forward_safety_dist",
                "side_safety_dist",
                "turn_axis",
            ] {
                f.number(name)?;
            }
            let timestamp_s = f.stamps()?;
            Record::Laser(LaserRecord {
                angle_min_rad: start,
                angle_increment_rad: resolution,
                max_range_m: Some(max_range),
                ranges_m,
                remissions,
                pose,
                odometry,
                timestamp_s,
            })
        }
        _ => {
            let pose = f.pose()?;
            let linear_mps = f.number("tv")?;
            let angular_radps = f.number("rv")?;
            f.number("accel")?;
            let timestamp_s = f.stamps()?;
            Record::Odometry(OdometryRecord {
                pose,
                linear_mps,
                angular_radps,
                timestamp_s,
            })
        }
    };
    Ok(Some(record))
}

/// Every record of a log, or the errors of its bad lines, in order; a bad line does not stop
/// the rest.
pub fn read(reader: impl BufRead) -> impl Iterator<Item = Result<Record, CarmenError>> {
    reader
        .lines()
        .enumerate()
        .filter_map(|(index, line)| match line {
            Ok(text) => parse_line(&text, index + 1).transpose(),
            Err(e) => Some(Err(CarmenError::Io(e.to_string()))),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_910_scans_of_the_intel_lab_log_read_with_their_poses() {
        let Some(dir) = crate::shared_data_dir() else {
            return;
        };
        let file = std::fs::File::open(dir.join("intel-lab/intel.flaser.log")).unwrap();
        let records: Vec<Record> = read(std::io::BufReader::new(file))
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(records.len(), 910);
        let Record::Laser(first) = &records[0] else {
            panic!("a laser record")
        };
        assert_eq!(first.ranges_m.len(), 180);
        assert_eq!(first.ranges_m[0], 1.09);
        assert!((first.angle_increment_rad - 1f64.to_radians()).abs() < 1e-12);
        let Record::Laser(last) = records.last().unwrap() else {
            panic!("a laser record")
        };
        assert!(last.timestamp_s > first.timestamp_s);
        assert!(records
            .iter()
            .all(|r| matches!(r, Record::Laser(l) if l.ranges_m.len() == 180)));
    }

    #[test]
    fn the_third_line_of_the_log_parses_field_by_field() {
        let line = "FLASER 3 1.0 2.0 81.83 0.600266 -0.032033 -0.354665 0.698000 -0.015000 -0.463373 976052890.244111 intel 976052890.244111";
        let Some(Record::Laser(r)) = parse_line(line, 3).unwrap() else {
            panic!()
        };
        assert_eq!(r.ranges_m, vec![1.0, 2.0, 81.83]);
        assert_eq!(
            r.pose,
            Pose {
                x_m: 0.600266,
                y_m: -0.032033,
                theta_rad: -0.354665
            }
        );
        assert_eq!(
            r.odometry,
            Pose {
                x_m: 0.698,
                y_m: -0.015,
                theta_rad: -0.463373
            }
        );
        assert_eq!(r.timestamp_s, 976052890.244111);
    }

    #[test]
    fn bad_lines_name_the_line_and_field_and_the_rest_goes_on() {
        let log = "# comment\nFLASER 2 1.0 nan 0 0 0 0 0 0 1 h 1\nFLASER 2 1.0 -2 0 0 0 0 0 0 1 h 1\nFLASER 2 1.0 2.0 0 0 0\nODOM 1 2 3 0.5 0.1 0 10 h 10\nPARAM x y\nODOM 1 2 3 0.5 0.1 0 10 h 10 extra\n";
        let results: Vec<_> = read(log.as_bytes()).collect();
        assert_eq!(results.len(), 5);
        let error = results[0].clone().unwrap_err().to_string();
        assert!(
            error.contains("line 2") && error.contains("range"),
            "{error}"
        );
        assert!(results[1]
            .clone()
            .unwrap_err()
            .to_string()
            .contains("negative"));
        assert!(results[2]
            .clone()
            .unwrap_err()
            .to_string()
            .contains("missing"));
        assert!(matches!(results[3], Ok(Record::Odometry(_))));
        assert_eq!(results[4].clone().unwrap_err().reason(), "trailing_fields");
    }
}
