//! Sensor models with the geometry and noise of real sensors.

use lidarfleet_proto::localisation::Pose2;
use lidarfleet_proto::sensors::{CameraIntrinsics, Detection, ImageBox, Point, PointLabel, Pose3};
use nalgebra::{Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};
use serde::Deserialize;

use crate::raycast::Ray;
use crate::world::{Scene, Surface};
use crate::SimError;

/// Where a sensor sits on the robot, in the base frame. `pitch_down_deg` tilts the sensor's x
/// axis towards the floor.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct Mount {
    pub x_m: f64,
    pub y_m: f64,
    pub z_m: f64,
    #[serde(default)]
    pub roll_deg: f64,
    #[serde(default)]
    pub pitch_down_deg: f64,
    #[serde(default)]
    pub yaw_deg: f64,
}

impl Mount {
    /// Sensor-to-base rotation.
    pub fn rotation(&self) -> Rotation3<f64> {
        Rotation3::from_euler_angles(
            self.roll_deg.to_radians(),
            self.pitch_down_deg.to_radians(),
            self.yaw_deg.to_radians(),
        )
    }

    /// The sensor's origin and sensor-to-world rotation for a robot at `pose`.
    pub fn in_world(&self, pose: &Pose2) -> (Point3<f64>, Rotation3<f64>) {
        let robot = Rotation3::from_euler_angles(0.0, 0.0, pose.yaw_rad);
        let origin = Point3::new(pose.x_m, pose.y_m, 0.0)
            + robot * Vector3::new(self.x_m, self.y_m, self.z_m);
        (origin, robot * self.rotation())
    }
}

fn normal(sigma: f64) -> Normal<f64> {
    // Sigma is validated non-negative and finite by every config's validate().
    Normal::new(0.0, sigma.max(0.0)).unwrap_or_else(|_| Normal::new(0.0, 0.0).expect("zero sigma"))
}

fn positive(field: &'static str, value: f64) -> Result<(), SimError> {
    if value > 0.0 && value.is_finite() {
        Ok(())
    } else {
        Err(SimError::Config {
            field,
            reason: format!("{value} must be positive"),
        })
    }
}

fn non_negative(field: &'static str, value: f64) -> Result<(), SimError> {
    if value >= 0.0 && value.is_finite() {
        Ok(())
    } else {
        Err(SimError::Config {
            field,
            reason: format!("{value} must be zero or positive"),
        })
    }
}

fn finite(field: &'static str, value: f64) -> Result<(), SimError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(SimError::Config {
            field,
            reason: format!("{value} must be a number"),
        })
    }
}

fn probability(field: &'static str, value: f64) -> Result<(), SimError> {
    if (0.0..=1.0).contains(&value) {
        Ok(())
    } else {
        Err(SimError::Config {
            field,
            reason: format!("{value} is not a probability"),
        })
    }
}

/// A 2D scanning LiDAR. Defaults: Hokuyo UTM-30LX (1081 beams over 270 deg, 40 Hz, 0.1-30 m,
/// sigma 30 mm) at 380 mm, tilted down 25 deg (the push-broom mount of DESIGN.md section 1).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Lidar2dConfig {
    pub name: String,
    pub beams: usize,
    pub field_of_view_deg: f64,
    pub rate_hz: f64,
    pub range_min_m: f64,
    pub range_max_m: f64,
    pub range_sigma_m: f64,
    /// Chance that a beam returns a spurious very short range (dust, the cover), as real
    /// scanners do; preprocessing drops ranges under 20 mm.
    pub artefact_probability: f64,
    /// Chance that a beam returns nothing.
    pub dropout_probability: f64,
    pub mount: Mount,
}

impl Default for Lidar2dConfig {
    fn default() -> Self {
        Self {
            name: "front".into(),
            beams: 1081,
            field_of_view_deg: 270.0,
            rate_hz: 40.0,
            range_min_m: 0.1,
            range_max_m: 30.0,
            range_sigma_m: 0.03,
            artefact_probability: 0.0005,
            dropout_probability: 0.001,
            mount: Mount {
                x_m: 0.25,
                y_m: 0.0,
                z_m: 0.38,
                roll_deg: 0.0,
                pitch_down_deg: 25.0,
                yaw_deg: 0.0,
            },
        }
    }
}

impl Lidar2dConfig {
    pub fn validate(&self) -> Result<(), SimError> {
        if !(2..=lidarfleet_proto::sensors::MAX_SCAN_BEAMS).contains(&self.beams) {
            return Err(SimError::Config {
                field: "lidar2d.beams",
                reason: format!("{} is not in 2..=16384", self.beams),
            });
        }
        positive("lidar2d.field_of_view_deg", self.field_of_view_deg)?;
        positive("lidar2d.rate_hz", self.rate_hz)?;
        non_negative("lidar2d.range_min_m", self.range_min_m)?;
        positive("lidar2d.range_max_m", self.range_max_m - self.range_min_m)?;
        non_negative("lidar2d.range_sigma_m", self.range_sigma_m)?;
        probability("lidar2d.artefact_probability", self.artefact_probability)?;
        probability("lidar2d.dropout_probability", self.dropout_probability)
    }

    pub fn angle_min_rad(&self) -> f64 {
        -self.field_of_view_deg.to_radians() / 2.0
    }

    pub fn angle_increment_rad(&self) -> f64 {
        self.field_of_view_deg.to_radians() / (self.beams - 1) as f64
    }

    /// The message for one sweep of this sensor (`ranges` and intensities from [`Self::scan`]).
    pub fn message(
        &self,
        header: lidarfleet_proto::Header,
        (ranges_m, intensities): (Vec<f32>, Vec<f32>),
    ) -> lidarfleet_proto::sensors::LaserScan {
        lidarfleet_proto::sensors::LaserScan {
            header,
            angle_min_rad: self.angle_min_rad() as f32,
            angle_increment_rad: self.angle_increment_rad() as f32,
            time_increment_s: (self.field_of_view_deg / 360.0 / self.rate_hz / self.beams as f64)
                as f32,
            range_min_m: self.range_min_m as f32,
            range_max_m: self.range_max_m as f32,
            ranges_m,
            intensities,
        }
    }

    /// One sweep: a range per beam (`+inf` for no return) and an intensity per beam.
    pub fn scan(
        &self,
        scene: &Scene<'_>,
        pose: &Pose2,
        robot: usize,
        rng: &mut impl Rng,
    ) -> (Vec<f32>, Vec<f32>) {
        let (origin, rotation) = self.mount.in_world(pose);
        let noise = normal(self.range_sigma_m);
        let (angle_min, increment) = (self.angle_min_rad(), self.angle_increment_rad());
        let mut ranges = Vec::with_capacity(self.beams);
        let mut intensities = Vec::with_capacity(self.beams);
        // Beam directions by rotating the first by the increment, beam after beam: a complex
        // multiplication instead of a sine and cosine each (drift over 1081 beams: 1e-13 rad).
        let (mut sin, mut cos) = angle_min.sin_cos();
        let (step_sin, step_cos) = increment.sin_cos();
        for _ in 0..self.beams {
            let direction = rotation * Vector3::new(cos, sin, 0.0);
            (cos, sin) = (
                cos * step_cos - sin * step_sin,
                sin * step_cos + cos * step_sin,
            );
            let ray = Ray { origin, direction };
            let roll: f64 = rng.random();
            let (range, intensity) = if roll < self.dropout_probability {
                (f32::INFINITY, 0.0)
            } else if roll < self.dropout_probability + self.artefact_probability {
                (rng.random_range(0.002..0.02), 10.0)
            } else {
                match scene.cast(&ray, self.range_max_m, Some(robot)) {
                    Some(hit) => {
                        let measured = (hit.range_m + noise.sample(rng)).max(0.0);
                        (measured as f32, intensity(hit.surface, hit.range_m))
                    }
                    None => (f32::INFINITY, 0.0),
                }
            };
            ranges.push(range);
            intensities.push(intensity);
        }
        (ranges, intensities)
    }
}

fn intensity(surface: Surface, range_m: f64) -> f32 {
    (surface.reflectivity() * 255.0 / (1.0 + 0.05 * range_m)) as f32
}

/// A multi-beam 3D LiDAR. Defaults: Velodyne VLP-16 (16 lasers from -15 to +15 deg in 2 deg
/// steps, 0.2 deg azimuth at 10 Hz, 100 m, sigma 30 mm) on top of the robot at 0.5 m.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Lidar3dConfig {
    pub name: String,
    /// Elevation of each laser, lowest first (ring 0 is the lowest).
    pub elevations_deg: Vec<f64>,
    pub azimuth_step_deg: f64,
    pub rate_hz: f64,
    pub range_min_m: f64,
    pub range_max_m: f64,
    pub range_sigma_m: f64,
    pub mount: Mount,
    /// Mirrors fixed to the sensor that fold some of its rays (none by default).
    pub mirrors: Vec<MirrorSurface>,
}

impl Default for Lidar3dConfig {
    fn default() -> Self {
        Self {
            name: "top".into(),
            elevations_deg: (0..16).map(|i| -15.0 + 2.0 * i as f64).collect(),
            azimuth_step_deg: 0.2,
            rate_hz: 10.0,
            range_min_m: 0.1,
            range_max_m: 100.0,
            range_sigma_m: 0.03,
            mount: Mount {
                x_m: 0.0,
                y_m: 0.0,
                z_m: 0.5,
                roll_deg: 0.0,
                pitch_down_deg: 0.0,
                yaw_deg: 0.0,
            },
            mirrors: Vec::new(),
        }
    }
}

impl Lidar3dConfig {
    pub fn validate(&self) -> Result<(), SimError> {
        if self.elevations_deg.is_empty() || self.elevations_deg.len() > 128 {
            return Err(SimError::Config {
                field: "lidar3d.elevations_deg",
                reason: "needs 1 to 128 lasers".into(),
            });
        }
        positive("lidar3d.azimuth_step_deg", self.azimuth_step_deg)?;
        positive("lidar3d.rate_hz", self.rate_hz)?;
        non_negative("lidar3d.range_min_m", self.range_min_m)?;
        positive("lidar3d.range_max_m", self.range_max_m - self.range_min_m)?;
        non_negative("lidar3d.range_sigma_m", self.range_sigma_m)?;
        for mirror in &self.mirrors {
            mirror.validate()?;
        }
        if self.rays_per_frame() > lidarfleet_proto::shm::CLOUD_CAPACITY {
            return Err(SimError::Config {
                field: "lidar3d.azimuth_step_deg",
                reason: format!(
                    "{} rays per frame exceed the cloud capacity",
                    self.rays_per_frame()
                ),
            });
        }
        Ok(())
    }

    pub fn columns(&self) -> usize {
        (360.0 / self.azimuth_step_deg).round() as usize
    }

    pub fn rays_per_frame(&self) -> usize {
        self.columns() * self.elevations_deg.len()
    }

    /// One revolution; every return goes to `sink` as a point in the sensor frame.
    pub fn scan_into(
        &self,
        scene: &Scene<'_>,
        pose: &Pose2,
        robot: usize,
        rng: &mut impl Rng,
        mut sink: impl FnMut(Point),
    ) {
        self.scan_traced(scene, pose, robot, rng, |p, _| sink(p));
    }

    /// One revolution, with each return's ground truth: what it hit, where (noise-free, world
    /// frame) and through which mirror. A return through a mirror is reported as a real sensor
    /// reports it: along the laser's own direction, at the length of the folded path.
    pub fn scan_traced(
        &self,
        scene: &Scene<'_>,
        pose: &Pose2,
        robot: usize,
        rng: &mut impl Rng,
        sink: impl FnMut(Point, Trace),
    ) {
        self.scan_columns(scene, pose, robot, rng, 0..self.columns(), sink);
    }

    /// Part of a revolution: the azimuth columns `columns` (column `k` at `k * azimuth_step_deg`),
    /// each return with its ground truth as in [`Self::scan_traced`].
    pub fn scan_columns(
        &self,
        scene: &Scene<'_>,
        pose: &Pose2,
        robot: usize,
        rng: &mut impl Rng,
        columns: std::ops::Range<usize>,
        mut sink: impl FnMut(Point, Trace),
    ) {
        let (origin, rotation) = self.mount.in_world(pose);
        let noise = normal(self.range_sigma_m);
        let lasers: Vec<(f64, f64)> = self
            .elevations_deg
            .iter()
            .map(|e| e.to_radians().sin_cos())
            .collect();
        for column in columns.start..columns.end.min(self.columns()) {
            let (sin_az, cos_az) = (column as f64 * self.azimuth_step_deg)
                .to_radians()
                .sin_cos();
            for (ring, (sin_el, cos_el)) in lasers.iter().enumerate() {
                let local = Vector3::new(cos_el * cos_az, cos_el * sin_az, *sin_el);
                let folded = self
                    .mirrors
                    .iter()
                    .enumerate()
                    .find_map(|(i, m)| m.fold(&local).map(|fold| (i, fold)));
                let (ray, travelled, mirror) = match folded {
                    Some((i, (t, at, reflected))) => (
                        Ray {
                            origin: origin + rotation * at,
                            direction: rotation * reflected,
                        },
                        t,
                        Some(i),
                    ),
                    None => (
                        Ray {
                            origin,
                            direction: rotation * local,
                        },
                        0.0,
                        None,
                    ),
                };
                let Some(hit) = scene.cast(&ray, self.range_max_m - travelled, Some(robot)) else {
                    continue;
                };
                let true_range = travelled + hit.range_m;
                let range = true_range + noise.sample(rng);
                if range < self.range_min_m {
                    continue;
                }
                let p = local * range;
                sink(
                    Point {
                        x_m: p.x as f32,
                        y_m: p.y as f32,
                        z_m: p.z as f32,
                        intensity: intensity(hit.surface, true_range),
                        ring: ring as u16,
                        label: PointLabel::Unlabelled,
                    },
                    Trace {
                        surface: hit.surface,
                        world_m: ray.at(hit.range_m),
                        mirror,
                    },
                );
            }
        }
    }
}

/// The ground truth of one simulated return.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trace {
    pub surface: Surface,
    /// Where the ray really ended, noise-free, in the world frame.
    pub world_m: Point3<f64>,
    /// The index of the mirror it came through, if any.
    pub mirror: Option<usize>,
}

/// A flat rectangular mirror fixed to a 3D LiDAR, in the sensor's frame (DESIGN.md section 5).
/// Rays that meet its reflective face inside the rectangle are folded; its back is opaque to
/// nothing (mirrors are placed where the rays would hit the robot anyway).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MirrorSurface {
    pub center_m: [f64; 3],
    /// Normal of the reflective face (any length), pointing towards the sensor.
    pub normal: [f64; 3],
    /// Horizontal and in-plane vertical extent.
    pub width_m: f64,
    pub height_m: f64,
    /// The azimuth window (counter-clockwise from the sensor's x axis, min then max) outside
    /// which the mirror is masked: a mirror cut to the wedge its rays need.
    #[serde(default)]
    pub azimuth_deg: Option<[f64; 2]>,
}

impl MirrorSurface {
    fn validate(&self) -> Result<(), SimError> {
        let n = Vector3::from(self.normal);
        if !(n.iter().all(|v| v.is_finite()) && n.norm() > 1e-9) {
            return Err(SimError::Config {
                field: "lidar3d.mirrors.normal",
                reason: "must be a finite, non-zero vector".into(),
            });
        }
        positive("lidar3d.mirrors.width_m", self.width_m)?;
        positive("lidar3d.mirrors.height_m", self.height_m)?;
        if n.normalize().dot(&Vector3::from(self.center_m)) > -1e-3 {
            return Err(SimError::Config {
                field: "lidar3d.mirrors.center_m",
                reason: "the reflective face must face the sensor, at least 1 mm from it".into(),
            });
        }
        Ok(())
    }

    /// Where a ray from the sensor along unit `direction` meets the mirror: the distance, the
    /// point and the reflected direction, all in the sensor frame.
    pub fn fold(&self, direction: &Vector3<f64>) -> Option<(f64, Vector3<f64>, Vector3<f64>)> {
        let n = Vector3::from(self.normal).normalize();
        let c = Vector3::from(self.center_m);
        let facing = n.dot(direction);
        if facing > -1e-9 {
            return None;
        }
        if let Some([min, max]) = self.azimuth_deg {
            let azimuth = direction.y.atan2(direction.x).to_degrees();
            if (azimuth - min).rem_euclid(360.0) > (max - min).rem_euclid(360.0) {
                return None;
            }
        }
        let t = n.dot(&c) / facing;
        let at = direction * t;
        let across = if n.z.abs() < 0.99 {
            Vector3::z().cross(&n).normalize()
        } else {
            Vector3::x().cross(&n).normalize()
        };
        let up = n.cross(&across);
        let offset = at - c;
        let inside = offset.dot(&across).abs() <= self.width_m / 2.0
            && offset.dot(&up).abs() <= self.height_m / 2.0;
        inside.then(|| (t, at, direction - n * (2.0 * facing)))
    }
}

/// Wheel odometry with the errors real wheels have: a scale error on each speed (tyre radius,
/// track width) and white noise, integrated into a drifting pose.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct OdometryConfig {
    pub rate_hz: f64,
    pub linear_scale_error: f64,
    pub angular_scale_error: f64,
    pub linear_sigma_mps: f64,
    pub angular_sigma_radps: f64,
    /// Patches of floor where the wheels slip (none by default).
    pub slip: Option<WheelSlipConfig>,
}

impl Default for OdometryConfig {
    fn default() -> Self {
        Self {
            rate_hz: 50.0,
            linear_scale_error: 0.01,
            angular_scale_error: 0.02,
            linear_sigma_mps: 0.01,
            angular_sigma_radps: 0.01,
            slip: None,
        }
    }
}

/// Every `every_m` driven after the last slip ends, for `length_s`, the wheels spin on a wet
/// or dusty patch: they report `extra_m` more forward travel (negative: less, wheels that lose
/// the floor over a bump) and `extra_deg` more turning (one wheel spinning more than the
/// other) than the robot made, spread evenly over the slip. The IMU feels only the robot.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct WheelSlipConfig {
    pub every_m: f64,
    #[serde(default = "WheelSlipConfig::default_length_s")]
    pub length_s: f64,
    #[serde(default)]
    pub extra_m: f64,
    #[serde(default)]
    pub extra_deg: f64,
}

impl WheelSlipConfig {
    fn default_length_s() -> f64 {
        2.0
    }

    pub fn validate(&self) -> Result<(), SimError> {
        positive("odometry.slip.every_m", self.every_m)?;
        positive("odometry.slip.length_s", self.length_s)?;
        finite("odometry.slip.extra_m", self.extra_m)?;
        finite("odometry.slip.extra_deg", self.extra_deg)
    }

    /// What a slip adds to the wheels' linear and angular speeds while it lasts.
    pub fn extra_speeds(&self) -> (f64, f64) {
        (
            self.extra_m / self.length_s,
            self.extra_deg.to_radians() / self.length_s,
        )
    }
}

/// Every `every_m` driven after the last push ends, someone pushes the robot (or carries it
/// a short way) `distance_m` further along its heading than its wheels take it, over
/// `length_s`, speeding it up evenly for half of it and slowing it down for the rest. The
/// IMU feels it; the wheels do not.
#[derive(Debug, Clone, Copy, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PushConfig {
    pub every_m: f64,
    #[serde(default = "PushConfig::default_length_s")]
    pub length_s: f64,
    pub distance_m: f64,
}

impl PushConfig {
    fn default_length_s() -> f64 {
        1.0
    }

    pub fn validate(&self) -> Result<(), SimError> {
        positive("push.every_m", self.every_m)?;
        positive("push.length_s", self.length_s)?;
        finite("push.distance_m", self.distance_m)
    }

    /// The push's speed and acceleration along the robot's heading `since_s` into it.
    pub fn at(&self, since_s: f64) -> (f64, f64) {
        let half = 0.5 * self.length_s;
        let accel = self.distance_m / (half * half);
        if since_s < half {
            (accel * since_s, accel)
        } else {
            (accel * (self.length_s - since_s).max(0.0), -accel)
        }
    }
}

impl OdometryConfig {
    pub fn validate(&self) -> Result<(), SimError> {
        positive("odometry.rate_hz", self.rate_hz)?;
        non_negative("odometry.linear_sigma_mps", self.linear_sigma_mps)?;
        non_negative("odometry.angular_sigma_radps", self.angular_sigma_radps)?;
        self.slip.as_ref().map_or(Ok(()), WheelSlipConfig::validate)
    }

    /// The speeds the wheels report for true speeds `linear`, `angular`.
    pub fn measure(&self, linear_mps: f64, angular_radps: f64, rng: &mut impl Rng) -> (f64, f64) {
        (
            linear_mps * (1.0 + self.linear_scale_error)
                + normal(self.linear_sigma_mps).sample(rng),
            angular_radps * (1.0 + self.angular_scale_error)
                + normal(self.angular_sigma_radps).sample(rng),
        )
    }
}

/// An IMU on a robot driving over a floor: gravity, the robot's accelerations, and vertical
/// vibration that grows with speed and with the roughness of the surface.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ImuConfig {
    pub rate_hz: f64,
    /// Standard deviation of vertical acceleration at 1 m/s (surface and wheels).
    pub vibration_sigma_mps2_at_1mps: f64,
    pub accelerometer_sigma_mps2: f64,
    /// The accelerometer's bias on each axis (m/s²): none by default, so that a swept
    /// LiDAR's levelling from gravity is exact; a MEMS part's is a few hundredths.
    pub accelerometer_bias_mps2: [f64; 3],
    pub gyro_sigma_radps: f64,
    pub gyro_bias_radps: f64,
}

impl Default for ImuConfig {
    fn default() -> Self {
        Self {
            rate_hz: 100.0,
            vibration_sigma_mps2_at_1mps: 0.4,
            accelerometer_sigma_mps2: 0.02,
            accelerometer_bias_mps2: [0.0; 3],
            gyro_sigma_radps: 0.003,
            gyro_bias_radps: 0.001,
        }
    }
}

/// Standard gravity.
pub const GRAVITY_MPS2: f64 = 9.80665;

impl ImuConfig {
    pub fn validate(&self) -> Result<(), SimError> {
        positive("imu.rate_hz", self.rate_hz)?;
        non_negative(
            "imu.vibration_sigma_mps2_at_1mps",
            self.vibration_sigma_mps2_at_1mps,
        )?;
        non_negative(
            "imu.accelerometer_sigma_mps2",
            self.accelerometer_sigma_mps2,
        )?;
        for bias in self.accelerometer_bias_mps2 {
            finite("imu.accelerometer_bias_mps2", bias)?;
        }
        finite("imu.gyro_bias_radps", self.gyro_bias_radps)?;
        non_negative("imu.gyro_sigma_radps", self.gyro_sigma_radps)
    }

    /// Specific force and angular rate for a robot accelerating forward at `forward_mps2`,
    /// moving at `linear_mps` and turning at `angular_radps`.
    pub fn measure(
        &self,
        forward_mps2: f64,
        linear_mps: f64,
        angular_radps: f64,
        rng: &mut impl Rng,
    ) -> ([f64; 3], [f64; 3]) {
        let accel = normal(self.accelerometer_sigma_mps2);
        let vibration = normal(self.vibration_sigma_mps2_at_1mps * linear_mps.abs());
        let gyro = normal(self.gyro_sigma_radps);
        let [bias_x, bias_y, bias_z] = self.accelerometer_bias_mps2;
        (
            [
                forward_mps2 + bias_x + accel.sample(rng),
                linear_mps * angular_radps + bias_y + accel.sample(rng),
                GRAVITY_MPS2 + bias_z + vibration.sample(rng) + accel.sample(rng),
            ],
            [
                gyro.sample(rng),
                gyro.sample(rng),
                angular_radps + self.gyro_bias_radps + gyro.sample(rng),
            ],
        )
    }
}

/// A pinhole camera with a person detector that misses some people and jitters its boxes.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub name: String,
    pub rate_hz: f64,
    pub width_px: u32,
    pub height_px: u32,
    pub focal_px: f64,
    /// Camera position in the base frame; it looks along the robot's x axis.
    pub position_m: [f64; 3],
    pub miss_probability: f64,
    pub box_sigma_px: f64,
    pub max_range_m: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            name: "front".into(),
            rate_hz: 15.0,
            width_px: 640,
            height_px: 480,
            focal_px: 525.0,
            position_m: [0.2, 0.0, 1.0],
            miss_probability: 0.1,
            box_sigma_px: 3.0,
            max_range_m: 10.0,
        }
    }
}

impl CameraConfig {
    pub fn validate(&self) -> Result<(), SimError> {
        positive("camera.rate_hz", self.rate_hz)?;
        positive("camera.focal_px", self.focal_px)?;
        positive("camera.width_px", f64::from(self.width_px))?;
        positive("camera.height_px", f64::from(self.height_px))?;
        probability("camera.miss_probability", self.miss_probability)?;
        non_negative("camera.box_sigma_px", self.box_sigma_px)
    }

    pub fn intrinsics(&self) -> CameraIntrinsics {
        CameraIntrinsics {
            fx_px: self.focal_px,
            fy_px: self.focal_px,
            cx_px: f64::from(self.width_px) / 2.0,
            cy_px: f64::from(self.height_px) / 2.0,
            width_px: self.width_px,
            height_px: self.height_px,
        }
    }

    /// Optical frame (z forward, x right, y down) to base frame.
    fn optical_to_base() -> Rotation3<f64> {
        Rotation3::from_matrix_unchecked(Matrix3::new(
            0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0,
        ))
    }

    pub fn pose_in_base(&self) -> Pose3 {
        let q = UnitQuaternion::from_rotation_matrix(&Self::optical_to_base());
        Pose3 {
            translation_m: self.position_m,
            rotation_xyzw: [q.i, q.j, q.k, q.w],
        }
    }

    /// Boxes around the people the camera sees from a robot at `pose`.
    pub fn detect(
        &self,
        scene: &Scene<'_>,
        people: &[[crate::raycast::Cylinder; 4]],
        pose: &Pose2,
        robot: usize,
        rng: &mut impl Rng,
    ) -> Vec<Detection> {
        let robot_rotation = Rotation3::from_euler_angles(0.0, 0.0, pose.yaw_rad);
        let [px, py, pz] = self.position_m;
        let camera =
            Point3::new(pose.x_m, pose.y_m, 0.0) + robot_rotation * Vector3::new(px, py, pz);
        let world_to_optical = (robot_rotation * Self::optical_to_base()).inverse();
        let k = self.intrinsics();
        let jitter = normal(self.box_sigma_px);
        let mut detections = Vec::new();
        for (index, body) in people.iter().enumerate() {
            let torso = &body[2];
            let centre = Point3::new(torso.x_m, torso.y_m, 1.0);
            let to_person = centre - camera;
            let range = to_person.norm();
            if range > self.max_range_m || range < 0.3 {
                continue;
            }
            // Occluded if the line of sight meets anything before the person.
            let sight = Ray {
                origin: camera,
                direction: to_person / range,
            };
            match scene.cast(&sight, range + 0.5, Some(robot)) {
                Some(hit) if hit.surface == Surface::Person(index) => {}
                _ => continue,
            }
            let radius = 0.3;
            let mut corners = Vec::with_capacity(8);
            for (dx, dy) in [
                (-radius, -radius),
                (-radius, radius),
                (radius, -radius),
                (radius, radius),
            ] {
                for z in [0.0, 1.75] {
                    let p = world_to_optical
                        * (Point3::new(torso.x_m + dx, torso.y_m + dy, z) - camera);
                    if p.z > 0.1 {
                        corners
                            .push((k.fx_px * p.x / p.z + k.cx_px, k.fy_px * p.y / p.z + k.cy_px));
                    }
                }
            }
            if corners.len() < 8 {
                continue;
            }
            let (w, h) = (f64::from(k.width_px), f64::from(k.height_px));
            let fold = |pick: fn(&(f64, f64)) -> f64, init: f64, f: fn(f64, f64) -> f64| {
                corners.iter().map(pick).fold(init, f)
            };
            let u_min = fold(|c| c.0, f64::INFINITY, f64::min).max(0.0);
            let u_max = fold(|c| c.0, f64::NEG_INFINITY, f64::max).min(w);
            let v_min = fold(|c| c.1, f64::INFINITY, f64::min).max(0.0);
            let v_max = fold(|c| c.1, f64::NEG_INFINITY, f64::max).min(h);
            if u_max - u_min < 4.0
                || v_max - v_min < 4.0
                || rng.random::<f64>() < self.miss_probability
            {
                continue;
            }
            let mut noisy = |v: f64, limit: f64| (v + jitter.sample(rng)).clamp(0.0, limit);
            let (u0, u1, v0, v1) = (
                noisy(u_min, w),
                noisy(u_max, w),
                noisy(v_min, h),
                noisy(v_max, h),
            );
            detections.push(Detection {
                class: "person".into(),
                score: rng.random_range(0.6..0.99),
                image_box: ImageBox {
                    u_min_px: u0.min(u1),
                    v_min_px: v0.min(v1),
                    u_max_px: u0.max(u1),
                    v_max_px: v0.max(v1),
                },
            });
        }
        detections
    }
}
