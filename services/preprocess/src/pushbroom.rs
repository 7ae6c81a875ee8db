//! The push-broom 2D LiDAR pipeline (DESIGN.md section 1, steps 1 to 6).
//!
//! For beam `i` at angle `a_i` the sensor-frame direction `(cos a_i, sin a_i, 0)` is turned into
//! the base frame by the mount (`R = Rz(yaw) Ry(tilt) Rx(roll)`, tilt positive looking down) from
//! the sensor's origin `o` (height and offset). A return at range `r` is `p = o + r R d_i`:
//!
//! 1. ranges under `min_range_m` (20 mm) are artefacts and dropped;
//! 2. `|p.z| <= ground_band_m` (50 mm) is ground, `p.z > ceiling_m` (2430 mm) ceiling, above the
//!    band obstacle, below it hole;
//! 3. the beam's expected floor range `t_i = -o.z / (R d_i).z` (for beams pointing down) is known
//!    in advance: no return, or a return beyond `t_i` by more than the band allows, means the
//!    floor is missing where this beam should have met it: a [`PointLabel::Hole`] point is placed
//!    at the expected floor point, for safety to see;
//! 4. what is neither ground nor ceiling is projected onto the floor plane (`z = 0`), labelled
//!    [`PointLabel::Kept`], for localisation against a 2D map.
//!
//! Everything that depends only on the mount and the beam angles (directions, expected floor
//! ranges) is computed once, when the first scan of a given geometry arrives; steady-state frames
//! reuse the output buffers and allocate nothing.

use lidarfleet_proto::sensors::{LaserScan, Point, PointLabel};
use nalgebra::{Rotation3, Vector3};
use serde::Deserialize;

use crate::ConfigError;

/// The mount and the thresholds. Defaults: the 380 mm, 25 deg mount of DESIGN.md section 1.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PushBroomConfig {
    /// The sensor's origin in the base frame.
    pub x_m: f64,
    pub y_m: f64,
    pub height_m: f64,
    pub tilt_down_deg: f64,
    pub roll_deg: f64,
    pub yaw_deg: f64,
    pub min_range_m: f64,
    pub ground_band_m: f64,
    pub ceiling_m: f64,
}

impl Default for PushBroomConfig {
    fn default() -> Self {
        Self {
            x_m: 0.25,
            y_m: 0.0,
            height_m: 0.38,
            tilt_down_deg: 25.0,
            roll_deg: 0.0,
            yaw_deg: 0.0,
            min_range_m: 0.02,
            ground_band_m: 0.05,
            ceiling_m: 2.43,
        }
    }
}

impl PushBroomConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field, reason: String| Err(ConfigError { field, reason });
        if !(self.height_m > 0.0 && self.height_m.is_finite()) {
            return bad(
                "height_m",
                format!("{} must be above the floor", self.height_m),
            );
        }
        if self.tilt_down_deg.is_nan() || self.tilt_down_deg.abs() >= 90.0 {
            return bad(
                "tilt_down_deg",
                format!("{} is not within +-90 deg", self.tilt_down_deg),
            );
        }
        if self.roll_deg.is_nan() || self.roll_deg.abs() >= 90.0 {
            return bad(
                "roll_deg",
                format!("{} is not within +-90 deg", self.roll_deg),
            );
        }
        if !(self.min_range_m >= 0.0
            && self.ground_band_m > 0.0
            && self.ceiling_m > self.ground_band_m)
        {
            return bad(
                "ground_band_m",
                "need min_range_m >= 0, ground_band_m > 0 and ceiling_m above the band".into(),
            );
        }
        if ![self.x_m, self.y_m, self.yaw_deg]
            .iter()
            .all(|v| v.is_finite())
        {
            return bad("x_m", "mount offsets and yaw must be finite".into());
        }
        Ok(())
    }
}

/// One scan, processed. The vectors are reused from frame to frame.
#[derive(Debug, Default, Clone)]
pub struct PushBroomOutput {
    /// Every return and every missing-floor mark, in the base frame, labelled.
    pub labelled: Vec<Point>,
    /// Obstacles and holes projected onto the floor plane (z = 0), labelled `Kept`.
    pub projected: Vec<Point>,
    /// Beams whose floor return is missing.
    pub missing_floor: usize,
    /// Ranges dropped as artefacts (under `min_range_m`).
    pub artefacts: usize,
}

#[derive(Debug, Clone, PartialEq)]
struct Geometry {
    angle_min_rad: f32,
    angle_increment_rad: f32,
    beams: usize,
}

/// The pipeline.
#[derive(Debug, Clone)]
pub struct PushBroom {
    config: PushBroomConfig,
    origin: Vector3<f64>,
    rotation: Rotation3<f64>,
    geometry: Option<Geometry>,
    /// Per beam: base-frame direction and expected floor range (infinite when pointing up).
    beams: Vec<(Vector3<f64>, f64)>,
    output: PushBroomOutput,
}

impl PushBroom {
    pub fn new(config: PushBroomConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        let rotation = Rotation3::from_euler_angles(
            config.roll_deg.to_radians(),
            config.tilt_down_deg.to_radians(),
            config.yaw_deg.to_radians(),
        );
        Ok(Self {
            config,
            origin: Vector3::new(config.x_m, config.y_m, config.height_m),
            rotation,
            geometry: None,
            beams: Vec::new(),
            output: PushBroomOutput::default(),
        })
    }

    /// The expected floor range of each beam of the last geometry seen.
    pub fn expected_floor_ranges(&self) -> impl Iterator<Item = f64> + '_ {
        self.beams.iter().map(|(_, t)| *t)
    }

    fn prepare(&mut self, scan: &LaserScan) {
        let geometry = Geometry {
            angle_min_rad: scan.angle_min_rad,
            angle_increment_rad: scan.angle_increment_rad,
            beams: scan.ranges_m.len(),
        };
        if self.geometry.as_ref() == Some(&geometry) {
            return;
        }
        self.beams.clear();
        for i in 0..geometry.beams {
            let a = f64::from(scan.beam_angle_rad(i));
            let direction = self.rotation * Vector3::new(a.cos(), a.sin(), 0.0);
            let floor = if direction.z < -1e-9 {
                -self.origin.z / direction.z
            } else {
                f64::INFINITY
            };
            self.beams.push((direction, floor));
        }
        self.geometry = Some(geometry);
    }

    /// Processes one scan (already validated by the codec: no NaN or negative ranges).
    pub fn process(&mut self, scan: &LaserScan) -> &PushBroomOutput {
        self.prepare(scan);
        let c = self.config;
        let out = &mut self.output;
        out.labelled.clear();
        out.projected.clear();
        out.missing_floor = 0;
        out.artefacts = 0;
        let max_range = f64::from(scan.range_max_m);
        for (i, (direction, floor)) in self.beams.iter().enumerate() {
            let r = f64::from(scan.ranges_m[i]);
            let intensity = scan.intensities.get(i).copied().unwrap_or(0.0);
            if r < c.min_range_m {
                out.artefacts += 1;
                continue;
            }
            // Beyond the floor line by more than the band allows: the floor is not there.
            let beyond_floor = floor.is_finite()
                && (!r.is_finite()
                    || r > max_range
                    || (r - floor) * -direction.z > c.ground_band_m);
            if beyond_floor && *floor <= max_range {
                out.missing_floor += 1;
                let p = self.origin + direction * *floor;
                out.labelled
                    .push(point(p.x, p.y, 0.0, intensity, PointLabel::Hole));
            }
            if !r.is_finite() || r > max_range {
                continue;
            }
            let p = self.origin + direction * r;
            let label = if p.z > c.ceiling_m {
                PointLabel::Ceiling
            } else if p.z.abs() <= c.ground_band_m {
                PointLabel::Ground
            } else if p.z > 0.0 {
                PointLabel::Obstacle
            } else {
                PointLabel::Hole
            };
            out.labelled.push(point(p.x, p.y, p.z, intensity, label));
            if matches!(label, PointLabel::Obstacle | PointLabel::Hole) {
                out.projected
                    .push(point(p.x, p.y, 0.0, intensity, PointLabel::Kept));
            }
        }
        &self.output
    }
}

fn point(x: f64, y: f64, z: f64, intensity: f32, label: PointLabel) -> Point {
    Point {
        x_m: x as f32,
        y_m: y as f32,
        z_m: z as f32,
        intensity,
        ring: 0,
        label,
    }
}

#[cfg(test)]
mod tests {
    use lidarfleet_proto::localisation::Pose2;
    use lidarfleet_proto::{Header, RobotId};
    use lidarfleet_sim::raycast::SolidBox;
    use lidarfleet_sim::sensors::Lidar2dConfig;
    use lidarfleet_sim::world::World;
    use lidarfleet_sim::{SimConfig, Simulator};
    use nalgebra::Point3;
    use rand::SeedableRng;

    use super::*;

    fn scan_of(world: &World, pose: Pose2, sigma: f64) -> LaserScan {
        let lidar = Lidar2dConfig {
            range_sigma_m: sigma,
            artefact_probability: 0.0,
            dropout_probability: 0.0,
            ..Lidar2dConfig::default()
        };
        let sweep = lidar.scan(
            &world.scene(0.0, Vec::new()),
            &pose,
            0,
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(3),
        );
        lidar.message(Header::new("r1", "lidar/front", 0, 0), sweep)
    }

    const ORIGIN: Pose2 = Pose2 {
        x_m: 0.0,
        y_m: 0.0,
        yaw_rad: 0.0,
    };

    #[test]
    fn an_open_floor_is_all_ground_at_its_expected_ranges() {
        let world = World::open_floor(20.0, 2.6);
        let mut pipeline = PushBroom::new(PushBroomConfig::default()).unwrap();
        let out = pipeline.process(&scan_of(&world, ORIGIN, 0.0)).clone();
        assert_eq!(out.missing_floor, 0);
        assert!(out.projected.is_empty());
        // Beams ahead meet the floor; those behind the sensor point up (the tilt lifts them) and
        // meet the 2.6 m ceiling.
        assert!(out
            .labelled
            .iter()
            .all(|p| (p.label == PointLabel::Ground && p.z_m.abs() < 1e-4)
                || (p.label == PointLabel::Ceiling && (p.z_m - 2.6).abs() < 1e-4)));
        assert!(
            out.labelled
                .iter()
                .filter(|p| p.label == PointLabel::Ground)
                .count()
                > 600
        );
        // The centre beam meets the floor 0.815 m ahead of the sensor.
        let centre = out
            .labelled
            .iter()
            .filter(|p| p.label == PointLabel::Ground)
            .min_by(|a, b| a.y_m.abs().total_cmp(&b.y_m.abs()))
            .unwrap();
        assert!((centre.x_m - (0.25 + 0.815)).abs() < 1e-3, "{centre:?}");
    }

    #[test]
    fn a_box_is_an_obstacle_and_projects_onto_the_floor() {
        let mut world = World::open_floor(20.0, 2.6);
        // 225 x 80 x 155 mm box 0.9 m ahead of the robot, across the centre beam.
        world.boxes.push(SolidBox {
            center: Point3::new(0.9, 0.0, 0.0775),
            half_extents: Vector3::new(0.04, 0.1125, 0.0775),
            yaw_rad: 0.0,
        });
        let mut pipeline = PushBroom::new(PushBroomConfig::default()).unwrap();
        let out = pipeline.process(&scan_of(&world, ORIGIN, 0.0));
        let obstacles: Vec<_> = out
            .labelled
            .iter()
            .filter(|p| p.label == PointLabel::Obstacle)
            .collect();
        assert!(!obstacles.is_empty());
        for p in &obstacles {
            assert!(
                (p.x_m - 0.86).abs() < 0.01
                    && p.y_m.abs() <= 0.1125 + 1e-3
                    && p.z_m > 0.05
                    && p.z_m <= 0.155 + 1e-3,
                "{p:?}"
            );
        }
        assert_eq!(out.projected.len(), obstacles.len());
        assert!(out
            .projected
            .iter()
            .all(|p| p.z_m == 0.0 && p.label == PointLabel::Kept));
    }

    #[test]
    fn the_stair_well_shows_as_missing_floor_where_the_floor_should_be() {
        let sim = Simulator::new(SimConfig::default(), &[RobotId::new("r1").unwrap()], 0).unwrap();
        let mut pipeline = PushBroom::new(PushBroomConfig::default()).unwrap();
        // The front of the robot at the well's edge (x = 27.5): the floor line falls into it.
        let out = pipeline.process(&scan_of(
            sim.world(),
            Pose2 {
                x_m: 26.6,
                y_m: 6.25,
                yaw_rad: 0.0,
            },
            0.0,
        ));
        assert!(
            out.missing_floor > 50,
            "{} beams miss the floor",
            out.missing_floor
        );
        let marks: Vec<_> = out
            .labelled
            .iter()
            .filter(|p| p.label == PointLabel::Hole && p.z_m == 0.0)
            .collect();
        assert_eq!(marks.len(), out.missing_floor);
        // Every mark lies on the floor line, where the robot would have driven onto the well.
        assert!(marks.iter().all(|p| p.x_m > 0.25 && p.x_m < 1.2));
        // Away from the well, nothing is missing.
        let out = pipeline.process(&scan_of(
            sim.world(),
            Pose2 {
                x_m: 20.0,
                y_m: 6.25,
                yaw_rad: 0.0,
            },
            0.0,
        ));
        assert_eq!(out.missing_floor, 0);
    }

    #[test]
    fn with_sensor_noise_the_floor_stays_mostly_ground() {
        let world = World::open_floor(20.0, 2.6);
        let mut pipeline = PushBroom::new(PushBroomConfig::default()).unwrap();
        let out = pipeline.process(&scan_of(&world, ORIGIN, 0.03));
        let ground = out
            .labelled
            .iter()
            .filter(|p| p.label == PointLabel::Ground)
            .count();
        let floor_beams = out
            .labelled
            .iter()
            .filter(|p| p.label != PointLabel::Ceiling)
            .count();
        // A 30 mm range error moves a floor point's z by at most 30 mm x sin(25 deg) = 13 mm: a
        // return leaves the 50 mm band only beyond 3.9 sigma (none does with this seed).
        assert_eq!(ground, floor_beams);
    }

    #[test]
    fn impossible_mounts_are_refused_by_field() {
        let bad = |c: PushBroomConfig| PushBroom::new(c).unwrap_err().field;
        assert_eq!(
            bad(PushBroomConfig {
                height_m: 0.0,
                ..Default::default()
            }),
            "height_m"
        );
        assert_eq!(
            bad(PushBroomConfig {
                tilt_down_deg: 95.0,
                ..Default::default()
            }),
            "tilt_down_deg"
        );
        assert_eq!(
            bad(PushBroomConfig {
                roll_deg: f64::NAN,
                ..Default::default()
            }),
            "roll_deg"
        );
    }

    #[test]
    fn steady_state_frames_reuse_their_buffers() {
        let world = World::open_floor(20.0, 2.6);
        let scan = scan_of(&world, ORIGIN, 0.03);
        let mut pipeline = PushBroom::new(PushBroomConfig::default()).unwrap();
        let first = pipeline.process(&scan).labelled.as_ptr();
        for _ in 0..10 {
            assert_eq!(
                pipeline.process(&scan).labelled.as_ptr(),
                first,
                "no reallocation"
            );
        }
    }
}
