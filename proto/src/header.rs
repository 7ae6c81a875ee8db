//! The header every message starts with.

use serde::{Deserialize, Serialize};

/// A coordinate frame. Geometry in a message is expressed in the frame its `frame` field names.
///
/// All frames are right-handed, metres and radians.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Frame {
    /// The sensor's own frame as the driver reports it (x forward along the sensor's zero
    /// azimuth, z up through the sensor's top cover). Mount alignment happens in preprocessing.
    Sensor,
    /// The robot body: origin on the floor under the robot's centre of rotation, x forward,
    /// y left, z up.
    Base,
    /// The odometry frame: where the robot started, drifting with wheel slip.
    Odom,
    /// The map frame of the reference map (ROS map_server convention, z up).
    Map,
    /// A camera's image plane, in pixels: u right, v down, origin at the top-left corner.
    Image,
}

/// Who measured a message, when, and in which order.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Header {
    /// The robot that produced the data, as in its key expression (`fleet/<robot>/...`).
    pub robot: String,
    /// The sensor or producer, for example `lidar/front` or `imu`.
    pub source: String,
    /// Per (robot, source) counter, starting at 0 and increasing by one per message; a gap means
    /// messages were lost.
    pub seq: u64,
    /// Acquisition time: when the sensor measured the data (not when it was sent), in
    /// nanoseconds since the Unix epoch. End-to-end latency is receipt time minus this.
    pub stamp_ns: u64,
}

impl Header {
    /// A header for `robot`'s `source`.
    pub fn new(
        robot: impl Into<String>,
        source: impl Into<String>,
        seq: u64,
        stamp_ns: u64,
    ) -> Self {
        Self {
            robot: robot.into(),
            source: source.into(),
            seq,
            stamp_ns,
        }
    }

    /// Checks the invariants that every message relies on.
    pub(crate) fn validate(&self) -> Result<(), String> {
        if self.robot.is_empty() {
            return Err("header.robot is empty".into());
        }
        if self.robot.len() > crate::keys::MAX_ROBOT_ID_LEN || self.source.len() > 128 {
            return Err("header.robot or header.source is too long".into());
        }
        Ok(())
    }
}
