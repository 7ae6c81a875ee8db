//! Localisation results.

use serde::{Deserialize, Serialize};

use crate::codec::{finite, Message, MessageKind};
use crate::header::{Frame, Header};

/// A planar pose: position and heading (counter-clockwise from the frame's x axis).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose2 {
    pub x_m: f64,
    pub y_m: f64,
    pub yaw_rad: f64,
}

/// An angle brought into [-pi, pi).
pub fn wrap_angle(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

impl Pose2 {
    pub const IDENTITY: Self = Self {
        x_m: 0.0,
        y_m: 0.0,
        yaw_rad: 0.0,
    };

    /// `other` (given in this pose's frame) in this pose's parent frame: `self * other`.
    pub fn compose(&self, other: &Self) -> Self {
        let (s, c) = self.yaw_rad.sin_cos();
        Self {
            x_m: self.x_m + c * other.x_m - s * other.y_m,
            y_m: self.y_m + s * other.x_m + c * other.y_m,
            yaw_rad: self.yaw_rad + other.yaw_rad,
        }
    }

    pub fn inverse(&self) -> Self {
        let (s, c) = self.yaw_rad.sin_cos();
        Self {
            x_m: -(c * self.x_m + s * self.y_m),
            y_m: s * self.x_m - c * self.y_m,
            yaw_rad: -self.yaw_rad,
        }
    }

    /// `other` in this pose's frame: `self^-1 * other`.
    pub fn between(&self, other: &Self) -> Self {
        let (s, c) = self.yaw_rad.sin_cos();
        let (dx, dy) = (other.x_m - self.x_m, other.y_m - self.y_m);
        Self {
            x_m: c * dx + s * dy,
            y_m: -s * dx + c * dy,
            yaw_rad: other.yaw_rad - self.yaw_rad,
        }
    }
}

/// What the localiser is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum LocaliserStatus {
    /// Waiting for a map, a first scan or an initial pose.
    Initialising,
    /// Matching scans to the map near the predicted pose.
    Tracking,
    /// Searching the whole map for the pose.
    Relocalising,
    /// Matches have been poor for too long; the pose is not to be trusted.
    Lost,
    /// The last scan was not matched (too few valid points, or a match refused where the scan
    /// does not fit the prediction either): the pose is odometry's prediction. Or, after a long
    /// step of odometry (a gap in it), the scans since have not pinned the pose in every
    /// direction (along a corridor): the covariance says how far off it may be.
    Degraded,
}

/// The robot's pose in `frame` with its uncertainty.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseEstimate {
    pub header: Header,
    pub frame: Frame,
    pub pose: Pose2,
    /// Row-major 3x3 covariance of (x_m, y_m, yaw_rad).
    pub covariance: [f64; 9],
    /// Match quality in [0, 1]: the fraction of scan points that fit the map within tolerance.
    pub match_quality: f32,
    pub status: LocaliserStatus,
}

/// Where an operator (or a fleet manager) says a robot is: the localiser starts again from
/// it, as ROS's `initialpose` restarts AMCL. The localiser matches its next scans across
/// `sigma` before it tracks, and refuses a pose outside its map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InitialPose {
    pub header: Header,
    /// The localiser's map frame ([`Frame::Map`]); another frame is refused.
    pub frame: Frame,
    pub pose: Pose2,
    /// How well it is known, one deviation: x and y in metres, yaw in radians (all zero:
    /// exactly).
    pub sigma: [f64; 3],
}

impl Message for InitialPose {
    const KIND: MessageKind = MessageKind::InitialPose;
    fn header(&self) -> &Header {
        &self.header
    }
    fn validate(&self) -> Result<(), String> {
        self.header.validate()?;
        finite("pose", &[self.pose.x_m, self.pose.y_m, self.pose.yaw_rad])?;
        finite("sigma", &self.sigma)?;
        if let Some((k, s)) = self.sigma.iter().enumerate().find(|(_, s)| **s < 0.0) {
            return Err(format!("sigma[{k}] is negative: {s}"));
        }
        Ok(())
    }
}

impl Message for PoseEstimate {
    const KIND: MessageKind = MessageKind::PoseEstimate;
    fn header(&self) -> &Header {
        &self.header
    }
    fn validate(&self) -> Result<(), String> {
        self.header.validate()?;
        finite("pose", &[self.pose.x_m, self.pose.y_m, self.pose.yaw_rad])?;
        finite("covariance", &self.covariance)?;
        for (k, axis) in [(0, "x"), (4, "y"), (8, "yaw")] {
            if self.covariance[k] < 0.0 {
                return Err(format!(
                    "covariance[{k}] ({axis}'s variance) is negative: {}",
                    self.covariance[k]
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.match_quality) {
            return Err(format!(
                "match_quality {} is outside [0, 1]",
                self.match_quality
            ));
        }
        Ok(())
    }
}
