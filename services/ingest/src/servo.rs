//! A 2D LiDAR on a servo as a 3D scanner (DESIGN.md section 3).
//!
//! The servo turns the LiDAR about an axis parallel to the LiDAR's y axis (pitch). The LiDAR's
//! optical centre sits `lidar_offset_m` from the axis, in the servo's turning frame. For a scan
//! taken at tilt `theta` (positive: looking down), a beam at angle `a` with range `r` is
//!
//! ```text
//! p_lidar = (r cos a, r sin a, 0)                   spherical to Cartesian in the scan plane
//! p_base  = axis_m + R_y(theta) (p_lidar + offset)  the offset turns with the LiDAR
//! p_level = R_level p_base                          R_level turns the measured up onto +z
//! ```
//!
//! `R_level` is the shortest rotation taking the accelerometer's specific force (gravity's
//! reaction, "up", when still) onto +z: levelling uses the gravity vector, so a scanner standing
//! on a slope still reports a level floor as level.

use lidarfleet_proto::sensors::{LaserScan, Point, PointLabel};
use nalgebra::{Rotation3, UnitQuaternion, Vector3};
use serde::Deserialize;
use thiserror::Error;

/// The rig's geometry.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepGeometry {
    /// The servo axis's position in the base frame.
    pub axis_m: [f64; 3],
    /// The LiDAR's optical centre relative to the axis, in the turning frame at tilt 0.
    pub lidar_offset_m: [f64; 3],
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum SweepError {
    #[error("scan {index}: tilt {tilt_rad} rad is not finite")]
    BadTilt { index: usize, tilt_rad: f64 },
    #[error("the gravity vector {0:?} is zero or not finite")]
    BadGravity([f64; 3]),
}

/// Gathers the scans of one sweep.
#[derive(Debug, Clone)]
pub struct SweepAssembler {
    geometry: SweepGeometry,
    points: Vec<Point>,
    scans: usize,
}

impl SweepAssembler {
    pub fn new(geometry: SweepGeometry) -> Self {
        Self {
            geometry,
            points: Vec::new(),
            scans: 0,
        }
    }

    /// Adds a scan taken at `tilt_rad`. Ranges that are not finite, or outside the scan's
    /// limits, are no returns and are skipped.
    pub fn add(&mut self, tilt_rad: f64, scan: &LaserScan) -> Result<(), SweepError> {
        if !tilt_rad.is_finite() {
            return Err(SweepError::BadTilt {
                index: self.scans,
                tilt_rad,
            });
        }
        let turn = Rotation3::from_euler_angles(0.0, tilt_rad, 0.0);
        let axis = Vector3::from(self.geometry.axis_m);
        let offset = Vector3::from(self.geometry.lidar_offset_m);
        for (i, range) in scan.ranges_m.iter().enumerate() {
            let r = f64::from(*range);
            if !r.is_finite() || r < f64::from(scan.range_min_m) || r > f64::from(scan.range_max_m)
            {
                continue;
            }
            let a = f64::from(scan.beam_angle_rad(i));
            let p = axis + turn * (Vector3::new(r * a.cos(), r * a.sin(), 0.0) + offset);
            let intensity = scan.intensities.get(i).copied().unwrap_or(0.0);
            self.points.push(Point {
                x_m: p.x as f32,
                y_m: p.y as f32,
                z_m: p.z as f32,
                intensity,
                ring: self.scans.min(usize::from(u16::MAX)) as u16,
                label: PointLabel::Unlabelled,
            });
        }
        self.scans += 1;
        Ok(())
    }

    /// The sweep's cloud, levelled by `gravity_up` (the accelerometer's specific force when
    /// still, any length) if given. The assembler is empty afterwards.
    pub fn finish(&mut self, gravity_up: Option<[f64; 3]>) -> Result<Vec<Point>, SweepError> {
        let mut points = std::mem::take(&mut self.points);
        self.scans = 0;
        if let Some(up) = gravity_up {
            let level = levelling(up)?;
            for p in &mut points {
                let v = level * Vector3::new(f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m));
                (p.x_m, p.y_m, p.z_m) = (v.x as f32, v.y as f32, v.z as f32);
            }
        }
        Ok(points)
    }
}

/// The shortest rotation taking `up` onto +z.
pub fn levelling(up: [f64; 3]) -> Result<UnitQuaternion<f64>, SweepError> {
    let v = Vector3::from(up);
    if !(v.iter().all(|c| c.is_finite()) && v.norm() > 1e-9) {
        return Err(SweepError::BadGravity(up));
    }
    Ok(
        UnitQuaternion::rotation_between(&v, &Vector3::z()).unwrap_or_else(|| {
            // Exactly upside down: half a turn about x.
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
        }),
    )
}

#[cfg(test)]
mod tests {
    use lidarfleet_proto::Header;

    use super::*;

    /// The scan a rig on tilted ground sees of a flat floor `height` below the axis: each beam's
    /// range where its ray meets the floor (ground truth by ray casting in the world frame).
    fn floor_scan(
        geometry: &SweepGeometry,
        tilt: f64,
        ground_tilt: &Rotation3<f64>,
        height: f64,
    ) -> LaserScan {
        let beams = 181;
        let turn = Rotation3::from_euler_angles(0.0, tilt, 0.0);
        let mut ranges = Vec::with_capacity(beams);
        for i in 0..beams {
            let a = (-90.0 + i as f64).to_radians();
            // World = ground_tilt * base; the floor is z = -height in the world.
            let origin = ground_tilt
                * (Vector3::from(geometry.axis_m) + turn * Vector3::from(geometry.lidar_offset_m));
            let direction = ground_tilt * (turn * Vector3::new(a.cos(), a.sin(), 0.0));
            let t = if direction.z < -1e-6 {
                (-height - origin.z) / direction.z
            } else {
                f64::INFINITY
            };
            ranges.push(if t > 0.0 && t < 30.0 {
                t as f32
            } else {
                f32::INFINITY
            });
        }
        LaserScan {
            header: Header::new("r1", "lidar/servo", 0, 0),
            angle_min_rad: (-90f32).to_radians(),
            angle_increment_rad: 1f32.to_radians(),
            time_increment_s: 0.0,
            range_min_m: 0.02,
            range_max_m: 30.0,
            ranges_m: ranges,
            intensities: Vec::new(),
        }
    }

    #[test]
    fn a_sweep_on_a_slope_levelled_by_gravity_puts_the_floor_flat_at_its_height() {
        let geometry = SweepGeometry {
            axis_m: [0.1, 0.0, 0.5],
            lidar_offset_m: [0.03, 0.0, 0.06],
        };
        // The rig stands on a 7 deg slope (rolled 4 deg too): gravity is not along its z.
        let ground_tilt = Rotation3::from_euler_angles(4f64.to_radians(), -7f64.to_radians(), 0.0);
        let up_in_base = ground_tilt.inverse() * Vector3::z();
        let mut assembler = SweepAssembler::new(geometry);
        for step in 0..30 {
            let tilt = (10.0 + 2.0 * step as f64).to_radians();
            assembler
                .add(tilt, &floor_scan(&geometry, tilt, &ground_tilt, 0.6))
                .unwrap();
        }
        let points = assembler.finish(Some(up_in_base.into())).unwrap();
        assert!(points.len() > 3000, "{} points", points.len());
        // Levelled, every floor point is at the floor's height below the base origin: the
        // levelling rotation and the slope differ only by a turn about the vertical.
        for p in &points {
            assert!((f64::from(p.z_m) + 0.6).abs() < 1e-4, "{p:?}");
        }
    }

    #[test]
    fn ignoring_the_offset_would_bend_the_floor() {
        // The same rig assembled as if the LiDAR sat on the axis: the floor is no longer flat,
        // which is what the offset correction is for.
        let geometry = SweepGeometry {
            axis_m: [0.0, 0.0, 0.5],
            lidar_offset_m: [0.0, 0.0, 0.08],
        };
        let level = Rotation3::identity();
        let mut right = SweepAssembler::new(geometry);
        let mut wrong = SweepAssembler::new(SweepGeometry {
            lidar_offset_m: [0.0; 3],
            ..geometry
        });
        for step in 0..20 {
            let tilt = (15.0 + 3.0 * step as f64).to_radians();
            let scan = floor_scan(&geometry, tilt, &level, 0.5);
            right.add(tilt, &scan).unwrap();
            wrong.add(tilt, &scan).unwrap();
        }
        let spread = |points: Vec<Point>| {
            let z: Vec<f32> = points.iter().map(|p| p.z_m).collect();
            z.iter().cloned().fold(f32::NEG_INFINITY, f32::max)
                - z.iter().cloned().fold(f32::INFINITY, f32::min)
        };
        assert!(spread(right.finish(None).unwrap()) < 1e-4);
        assert!(spread(wrong.finish(None).unwrap()) > 0.02);
    }

    #[test]
    fn bad_tilt_and_gravity_are_refused() {
        let geometry = SweepGeometry {
            axis_m: [0.0; 3],
            lidar_offset_m: [0.0; 3],
        };
        let mut assembler = SweepAssembler::new(geometry);
        let scan = floor_scan(&geometry, 0.3, &Rotation3::identity(), 0.5);
        assert!(matches!(
            assembler.add(f64::NAN, &scan),
            Err(SweepError::BadTilt { index: 0, .. })
        ));
        assert!(assembler.finish(Some([0.0, 0.0, 0.0])).is_err());
        assert!(levelling([0.0, 0.0, -9.8]).is_ok());
    }
}

/// The servo's recent tilts, to find the tilt at which a scan was taken (linear interpolation
/// between the controller's reports), and where a sweep ends (the tilt turns back).
#[derive(Debug, Clone, Default)]
pub struct TiltTrack {
    samples: std::collections::VecDeque<(u64, f64)>,
    direction: f64,
}

/// How far outside the reported tilts a scan may lie and still be given one.
const TILT_SLACK_NS: u64 = 50_000_000;

impl TiltTrack {
    /// Adds a report; returns true when it turns the sweep around (the previous sweep ended).
    /// Reports older than the newest are ignored.
    pub fn push(&mut self, stamp_ns: u64, tilt_rad: f64) -> bool {
        if self.samples.back().is_some_and(|(t, _)| stamp_ns <= *t) || !tilt_rad.is_finite() {
            return false;
        }
        let mut turned = false;
        if let Some((_, last)) = self.samples.back() {
            let delta = tilt_rad - last;
            if delta.abs() > 1e-6 {
                turned = self.direction != 0.0 && delta.signum() != self.direction;
                self.direction = delta.signum();
            }
        }
        self.samples.push_back((stamp_ns, tilt_rad));
        while self.samples.len() > 1024 {
            self.samples.pop_front();
        }
        turned
    }

    /// The tilt at `stamp_ns`, if the reports cover it.
    pub fn at(&self, stamp_ns: u64) -> Option<f64> {
        let after = self.samples.iter().position(|(t, _)| *t >= stamp_ns);
        match after {
            Some(0) => {
                let (t, tilt) = self.samples[0];
                (t - stamp_ns <= TILT_SLACK_NS).then_some(tilt)
            }
            Some(i) => {
                let ((t0, a0), (t1, a1)) = (self.samples[i - 1], self.samples[i]);
                let f = (stamp_ns - t0) as f64 / (t1 - t0) as f64;
                Some(a0 + f * (a1 - a0))
            }
            None => {
                let (t, tilt) = *self.samples.back()?;
                (stamp_ns - t <= TILT_SLACK_NS).then_some(tilt)
            }
        }
    }
}

#[cfg(test)]
mod track_tests {
    use super::*;

    #[test]
    fn tilts_interpolate_and_a_reversal_ends_the_sweep() {
        let mut track = TiltTrack::default();
        let mut turns = Vec::new();
        for (i, tilt) in [0.1, 0.2, 0.3, 0.4, 0.3, 0.2, 0.1, 0.2].iter().enumerate() {
            turns.push(track.push(i as u64 * 100_000_000, *tilt));
        }
        assert_eq!(
            turns,
            [false, false, false, false, true, false, false, true]
        );
        assert!((track.at(650_000_000).unwrap() - 0.15).abs() < 1e-12);
        assert!(track.at(900_000_000).is_none());
        assert!(!track.push(100, 0.5), "an old report is ignored");
    }
}
