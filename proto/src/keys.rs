//! Zenoh key expressions. Every key in lidarfleet is built here.
//!
//! ```text
//! fleet/<robot>/lidar/<sensor>/scan      2D scans            (LaserScan)
//! fleet/<robot>/lidar/<sensor>/cloud     3D clouds           (PointCloud; iceoryx2 on the host)
//! fleet/<robot>/lidar/<sensor>/labelled  labelled 3D points  (PointCloud, base frame; iceoryx2 on the host)
//! fleet/<robot>/lidar/<sensor>/projected kept points on the floor plane (PointCloud, base frame)
//! fleet/<robot>/imu                      IMU                 (Imu)
//! fleet/<robot>/imu/vibration            vertical vibration  (Vibration)
//! fleet/<robot>/odom                     wheel odometry      (WheelOdometry)
//! fleet/<robot>/servo/<servo>/angle      servo tilt          (ServoAngle)
//! fleet/<robot>/camera/<camera>/detections                   (CameraDetections)
//! fleet/<robot>/pose                     localisation        (PoseEstimate)
//! fleet/<robot>/pose/initial             where to start again (InitialPose; to localise)
//! fleet/<robot>/safety/state             go / slow / stop    (SafetyState)
//! fleet/<robot>/safety/hazards           hazards             (HazardList; lossless)
//! fleet/<robot>/safety/hazards/history   queryable: the hazard lists sent last, for recovery
//! fleet/<robot>/safety/alert             plain words         (Alert)
//! fleet/<robot>/sim/truth                simulator truth     (GroundTruthPose)
//! fleet/<robot>/health/<process>         liveliness token of each process
//! fleet/base/...                         fleet-wide results of the base station
//! ```

use std::fmt;

use thiserror::Error;

/// Root of every key.
pub const ROOT: &str = "fleet";
/// The reserved robot segment under which base-station results live.
pub const BASE: &str = "base";
/// Longest robot id.
pub const MAX_ROBOT_ID_LEN: usize = 32;

/// A robot's name as it appears in keys: 1 to 32 characters of `a-z`, `0-9`, `-` and `_`, not
/// `base`.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct RobotId(String);

/// Why a string is not a robot id.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum RobotIdError {
    #[error("robot id is empty")]
    Empty,
    #[error("robot id {0:?} is longer than {MAX_ROBOT_ID_LEN} characters")]
    TooLong(String),
    #[error("robot id {0:?} may only hold a-z, 0-9, '-' and '_'")]
    BadCharacter(String),
    #[error("robot id \"base\" is reserved for base-station results")]
    Reserved,
}

impl RobotId {
    /// Checks and wraps `id`.
    pub fn new(id: impl Into<String>) -> Result<Self, RobotIdError> {
        let id = id.into();
        if id.is_empty() {
            return Err(RobotIdError::Empty);
        }
        if id.len() > MAX_ROBOT_ID_LEN {
            return Err(RobotIdError::TooLong(id));
        }
        if !id
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_')
        {
            return Err(RobotIdError::BadCharacter(id));
        }
        if id == BASE {
            return Err(RobotIdError::Reserved);
        }
        Ok(Self(id))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for RobotId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for RobotId {
    type Err = RobotIdError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::new(s)
    }
}

/// `fleet/**`: everything.
pub fn everything() -> String {
    format!("{ROOT}/**")
}

/// `fleet/<robot>/**`: everything of one robot.
pub fn robot_streams(robot: &RobotId) -> String {
    format!("{ROOT}/{robot}/**")
}

/// The stream name of a 2D scan, relative to the robot: `lidar/<sensor>/scan`.
pub fn scan_stream(sensor: &str) -> String {
    format!("lidar/{sensor}/scan")
}

/// The stream name of a 3D cloud, relative to the robot: `lidar/<sensor>/cloud`.
pub fn cloud_stream(sensor: &str) -> String {
    format!("lidar/{sensor}/cloud")
}

/// `fleet/<robot>/<stream>`.
pub fn stream(robot: &RobotId, stream: &str) -> String {
    format!("{ROOT}/{robot}/{stream}")
}

pub fn scan(robot: &RobotId, sensor: &str) -> String {
    stream(robot, &scan_stream(sensor))
}

pub fn cloud(robot: &RobotId, sensor: &str) -> String {
    stream(robot, &cloud_stream(sensor))
}

/// Labelled 3D points of a sensor, in the base frame (preprocess output).
pub fn labelled(robot: &RobotId, sensor: &str) -> String {
    stream(robot, &format!("lidar/{sensor}/labelled"))
}

/// A sensor's points kept for localisation, projected onto the floor plane (preprocess output).
pub fn projected(robot: &RobotId, sensor: &str) -> String {
    stream(robot, &format!("lidar/{sensor}/projected"))
}

pub fn imu(robot: &RobotId) -> String {
    stream(robot, "imu")
}

pub fn vibration(robot: &RobotId) -> String {
    stream(robot, "imu/vibration")
}

pub fn servo_angle(robot: &RobotId, servo: &str) -> String {
    stream(robot, &format!("servo/{servo}/angle"))
}

pub fn odometry(robot: &RobotId) -> String {
    stream(robot, "odom")
}

pub fn camera_detections(robot: &RobotId, camera: &str) -> String {
    stream(robot, &format!("camera/{camera}/detections"))
}

pub fn pose(robot: &RobotId) -> String {
    stream(robot, "pose")
}

pub fn initial_pose(robot: &RobotId) -> String {
    stream(robot, "pose/initial")
}

pub fn safety_state(robot: &RobotId) -> String {
    stream(robot, "safety/state")
}

pub fn hazards(robot: &RobotId) -> String {
    stream(robot, "safety/hazards")
}

pub fn alert(robot: &RobotId) -> String {
    stream(robot, "safety/alert")
}

pub fn ground_truth(robot: &RobotId) -> String {
    stream(robot, "sim/truth")
}

/// Liveliness token of `process` running for `robot`.
pub fn health(robot: &RobotId, process: &str) -> String {
    stream(robot, &format!("health/{process}"))
}

/// Liveliness tokens of every process of the fleet.
pub fn all_health() -> String {
    format!("{ROOT}/*/health/**")
}

/// Liveliness token of a base-station process.
pub fn base_health(process: &str) -> String {
    format!("{ROOT}/{BASE}/health/{process}")
}

/// A base-station result stream: `fleet/base/<stream>`.
pub fn base(stream: &str) -> String {
    format!("{ROOT}/{BASE}/{stream}")
}

/// Splits `fleet/<robot>/<stream>` into robot and stream; `None` for keys outside the fleet.
pub fn split(key: &str) -> Option<(&str, &str)> {
    let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
    let (robot, stream) = rest.split_once('/')?;
    (!robot.is_empty() && !stream.is_empty()).then_some((robot, stream))
}

/// The iceoryx2 service name of a key: the same hierarchy under `lidarfleet/`.
/// `<key>/history`: where the publisher of a lossless stream on `key` answers queries for the
/// messages it sent last (`?from=<seq>;to=<seq>`, inclusive).
pub fn history(key: &str) -> String {
    format!("{key}/history")
}

pub fn shm_service(key: &str) -> String {
    format!("lidarfleet/{key}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robot_ids_are_checked() {
        assert!(RobotId::new("r1").is_ok());
        assert!(RobotId::new("robot_2-b").is_ok());
        assert_eq!(RobotId::new(""), Err(RobotIdError::Empty));
        assert_eq!(RobotId::new("base"), Err(RobotIdError::Reserved));
        assert!(matches!(
            RobotId::new("R1"),
            Err(RobotIdError::BadCharacter(_))
        ));
        assert!(matches!(
            RobotId::new("r/1"),
            Err(RobotIdError::BadCharacter(_))
        ));
        assert!(matches!(
            RobotId::new("a".repeat(33)),
            Err(RobotIdError::TooLong(_))
        ));
    }

    #[test]
    fn keys_follow_the_hierarchy() {
        let r1 = RobotId::new("r1").unwrap();
        assert_eq!(scan(&r1, "front"), "fleet/r1/lidar/front/scan");
        assert_eq!(cloud(&r1, "top"), "fleet/r1/lidar/top/cloud");
        assert_eq!(safety_state(&r1), "fleet/r1/safety/state");
        assert_eq!(health(&r1, "sim"), "fleet/r1/health/sim");
        assert_eq!(base("tracks"), "fleet/base/tracks");
        assert_eq!(
            split("fleet/r1/lidar/front/scan"),
            Some(("r1", "lidar/front/scan"))
        );
        assert_eq!(split("other/r1/x"), None);
        assert_eq!(split("fleet/r1"), None);
    }
}
