//! Raw sensor messages: what ingest and the simulator publish.

use serde::{Deserialize, Serialize};

use crate::codec::{finite, finite32, Message, MessageKind};
use crate::header::{Frame, Header};

/// Most beams a [`LaserScan`] may carry (a 0.125 deg, 360 deg scanner has 2,880).
pub const MAX_SCAN_BEAMS: usize = 16_384;
/// Most points a [`PointCloud`] may carry; the same as the shared-memory sample's capacity.
pub const MAX_CLOUD_POINTS: usize = crate::shm::CLOUD_CAPACITY;

/// One sweep of a 2D LiDAR, in the sensor frame: beam `i` points at
/// `angle_min_rad + i * angle_increment_rad` from the sensor's x axis, counter-clockwise about z.
///
/// Ranges follow ROS REP 117: `+inf` means no return within `range_max_m`; a return closer than
/// `range_min_m` is kept as measured (preprocessing drops artefacts). NaN and negative values
/// are invalid and are refused by [`crate::decode`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LaserScan {
    pub header: Header,
    pub angle_min_rad: f32,
    pub angle_increment_rad: f32,
    /// Time between two consecutive beams, for motion compensation.
    pub time_increment_s: f32,
    pub range_min_m: f32,
    pub range_max_m: f32,
    pub ranges_m: Vec<f32>,
    /// Empty, or one value per range (sensor units).
    pub intensities: Vec<f32>,
}

impl LaserScan {
    /// Angle of beam `index` in the sensor frame.
    pub fn beam_angle_rad(&self, index: usize) -> f32 {
        self.angle_min_rad + index as f32 * self.angle_increment_rad
    }
}

impl Message for LaserScan {
    const KIND: MessageKind = MessageKind::LaserScan;
    fn header(&self) -> &Header {
        &self.header
    }
    fn validate(&self) -> Result<(), String> {
        self.header.validate()?;
        finite32("angle_min_rad", self.angle_min_rad)?;
        finite32("angle_increment_rad", self.angle_increment_rad)?;
        finite32("time_increment_s", self.time_increment_s)?;
        finite32("range_min_m", self.range_min_m)?;
        finite32("range_max_m", self.range_max_m)?;
        if !(0.0 <= self.range_min_m && self.range_min_m < self.range_max_m) {
            return Err(format!(
                "range limits must satisfy 0 <= range_min_m < range_max_m, got {} and {}",
                self.range_min_m, self.range_max_m
            ));
        }
        if self.ranges_m.len() > MAX_SCAN_BEAMS {
            return Err(format!(
                "{} beams exceed the limit of {MAX_SCAN_BEAMS}",
                self.ranges_m.len()
            ));
        }
        if let Some(i) = self.ranges_m.iter().position(|r| r.is_nan() || *r < 0.0) {
            return Err(format!(
                "ranges_m[{i}] is {} (NaN or negative)",
                self.ranges_m[i]
            ));
        }
        if !self.intensities.is_empty() && self.intensities.len() != self.ranges_m.len() {
            return Err(format!(
                "{} intensities for {} ranges",
                self.intensities.len(),
                self.ranges_m.len()
            ));
        }
        Ok(())
    }
}

/// What preprocessing decided a point is. Raw clouds carry [`PointLabel::Unlabelled`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[repr(u8)]
pub enum PointLabel {
    Unlabelled = 0,
    Ground = 1,
    Obstacle = 2,
    Hole = 3,
    Ceiling = 4,
    /// A return from the robot's own body.
    Body = 5,
    /// Measured through a mirror and reflected back to its true position.
    Reflected = 6,
    /// Kept for localisation and mapping.
    Kept = 7,
}

impl PointLabel {
    const ALL: [PointLabel; 8] = [
        PointLabel::Unlabelled,
        PointLabel::Ground,
        PointLabel::Obstacle,
        PointLabel::Hole,
        PointLabel::Ceiling,
        PointLabel::Body,
        PointLabel::Reflected,
        PointLabel::Kept,
    ];

    /// The label with byte value `value`, if any.
    pub fn from_u8(value: u8) -> Option<Self> {
        Self::ALL.get(usize::from(value)).copied()
    }
}

/// One LiDAR return.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Point {
    pub x_m: f32,
    pub y_m: f32,
    pub z_m: f32,
    /// Sensor units (0-255 for Velodyne).
    pub intensity: f32,
    /// Laser index (0 = lowest elevation), or 0 for single-beam sensors.
    pub ring: u16,
    pub label: PointLabel,
}

/// A 3D point cloud, in the frame `frame`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointCloud {
    pub header: Header,
    pub frame: Frame,
    pub points: Vec<Point>,
}

impl Message for PointCloud {
    const KIND: MessageKind = MessageKind::PointCloud;
    fn header(&self) -> &Header {
        &self.header
    }
    fn validate(&self) -> Result<(), String> {
        self.header.validate()?;
        if self.points.len() > MAX_CLOUD_POINTS {
            return Err(format!(
                "{} points exceed the limit of {MAX_CLOUD_POINTS}",
                self.points.len()
            ));
        }
        match self
            .points
            .iter()
            .position(|p| !(p.x_m.is_finite() && p.y_m.is_finite() && p.z_m.is_finite()))
        {
            Some(i) => Err(format!("points[{i}] has a non-finite coordinate")),
            None => Ok(()),
        }
    }
}

/// An inertial measurement, in the IMU's frame (`header.source`), z up when level.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Imu {
    pub header: Header,
    /// Specific force, including gravity (about +9.81 on z when level and still).
    pub linear_acceleration_mps2: [f64; 3],
    pub angular_velocity_radps: [f64; 3],
}

impl Message for Imu {
    const KIND: MessageKind = MessageKind::Imu;
    fn header(&self) -> &Header {
        &self.header
    }
    fn validate(&self) -> Result<(), String> {
        self.header.validate()?;
        finite("linear_acceleration_mps2", &self.linear_acceleration_mps2)?;
        finite("angular_velocity_radps", &self.angular_velocity_radps)
    }
}

/// Wheel odometry: the pose integrated from the wheels in the [`Frame::Odom`] frame, and the
/// body velocity in [`Frame::Base`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WheelOdometry {
    pub header: Header,
    pub x_m: f64,
    pub y_m: f64,
    pub yaw_rad: f64,
    /// Forward speed.
    pub linear_mps: f64,
    /// Yaw rate, counter-clockwise positive.
    pub angular_radps: f64,
}

impl Message for WheelOdometry {
    const KIND: MessageKind = MessageKind::WheelOdometry;
    fn header(&self) -> &Header {
        &self.header
    }
    fn validate(&self) -> Result<(), String> {
        self.header.validate()?;
        finite(
            "odometry",
            &[
                self.x_m,
                self.y_m,
                self.yaw_rad,
                self.linear_mps,
                self.angular_radps,
            ],
        )
    }
}

/// Pinhole intrinsics of a camera, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraIntrinsics {
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub width_px: u32,
    pub height_px: u32,
}

/// A rigid transform: a point `p` in the child frame is `rotation * p + translation_m` in the
/// parent frame. `rotation_xyzw` is a unit quaternion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose3 {
    pub translation_m: [f64; 3],
    pub rotation_xyzw: [f64; 4],
}

/// An axis-aligned box in the image, in pixels ([`Frame::Image`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImageBox {
    pub u_min_px: f64,
    pub v_min_px: f64,
    pub u_max_px: f64,
    pub v_max_px: f64,
}

/// One object found by a camera detector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    /// Detector class name, for example `person`.
    pub class: String,
    /// Detector confidence in [0, 1].
    pub score: f32,
    pub image_box: ImageBox,
}

/// The detections in one camera image, with what is needed to put them in 3D: the camera's
/// intrinsics and its pose in the robot's [`Frame::Base`] (camera optical frame: z forward, x
/// right, y down).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraDetections {
    pub header: Header,
    pub intrinsics: CameraIntrinsics,
    pub camera_in_base: Pose3,
    pub detections: Vec<Detection>,
}

impl Message for CameraDetections {
    const KIND: MessageKind = MessageKind::CameraDetections;
    fn header(&self) -> &Header {
        &self.header
    }
    fn validate(&self) -> Result<(), String> {
        self.header.validate()?;
        let k = &self.intrinsics;
        finite("intrinsics", &[k.fx_px, k.fy_px, k.cx_px, k.cy_px])?;
        if k.fx_px <= 0.0 || k.fy_px <= 0.0 {
            return Err("intrinsics focal lengths must be positive".into());
        }
        finite(
            "camera_in_base.translation_m",
            &self.camera_in_base.translation_m,
        )?;
        finite(
            "camera_in_base.rotation_xyzw",
            &self.camera_in_base.rotation_xyzw,
        )?;
        let norm: f64 = self
            .camera_in_base
            .rotation_xyzw
            .iter()
            .map(|q| q * q)
            .sum::<f64>()
            .sqrt();
        if (norm - 1.0).abs() > 1e-3 {
            return Err(format!(
                "camera_in_base.rotation_xyzw is not a unit quaternion (norm {norm})"
            ));
        }
        for (i, d) in self.detections.iter().enumerate() {
            let b = &d.image_box;
            finite(
                &format!("detections[{i}].image_box"),
                &[b.u_min_px, b.v_min_px, b.u_max_px, b.v_max_px],
            )?;
            if b.u_min_px > b.u_max_px || b.v_min_px > b.v_max_px {
                return Err(format!(
                    "detections[{i}].image_box has min greater than max"
                ));
            }
            if !(0.0..=1.0).contains(&d.score) {
                return Err(format!(
                    "detections[{i}].score {} is outside [0, 1]",
                    d.score
                ));
            }
        }
        Ok(())
    }
}

/// Vertical vibration of a robot: the standard deviation of the IMU's vertical acceleration over
/// a sliding window (DESIGN.md section 2: to compare wheel configurations and surfaces).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Vibration {
    pub header: Header,
    pub window_s: f32,
    pub samples: u32,
    pub vertical_accel_mean_mps2: f64,
    pub vertical_accel_std_mps2: f64,
}

impl Message for Vibration {
    const KIND: MessageKind = MessageKind::Vibration;
    fn header(&self) -> &Header {
        &self.header
    }
    fn validate(&self) -> Result<(), String> {
        self.header.validate()?;
        finite32("window_s", self.window_s)?;
        finite(
            "vibration",
            &[self.vertical_accel_mean_mps2, self.vertical_accel_std_mps2],
        )?;
        if self.vertical_accel_std_mps2 < 0.0 {
            return Err("vertical_accel_std_mps2 is negative".into());
        }
        Ok(())
    }
}

/// The tilt of a servo that sweeps a 2D LiDAR (DESIGN.md section 3), as its controller reports
/// it: positive tilts the LiDAR's x axis towards the floor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServoAngle {
    pub header: Header,
    pub tilt_rad: f64,
}

impl Message for ServoAngle {
    const KIND: MessageKind = MessageKind::ServoAngle;
    fn header(&self) -> &Header {
        &self.header
    }
    fn validate(&self) -> Result<(), String> {
        self.header.validate()?;
        finite("tilt_rad", &[self.tilt_rad])
    }
}
