//! Typed streams: a key expression, the message type on it, and how it must be delivered.

use std::marker::PhantomData;

use crate::keys::{self, RobotId};
use crate::localisation::{InitialPose, PoseEstimate};
use crate::safety::{Alert, HazardList, SafetyState};
use crate::sensors::{
    CameraDetections, Imu, LaserScan, PointCloud, ServoAngle, Vibration, WheelOdometry,
};
use crate::sim::GroundTruthPose;

/// How a stream must be delivered. The bus maps each class to Zenoh reliability, congestion
/// control and priority; the choice lives here, next to the stream, so that every producer of a
/// stream delivers it the same way.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeliveryClass {
    /// High-rate sensor data: the next sample supersedes a lost one. Best effort, dropped rather
    /// than queued under congestion.
    SensorData,
    /// What keeps a robot safe (safety state, odometry it acts on): reliable on the link, highest
    /// priority, sent at once, but dropped rather than blocking the producer when a remote peer
    /// is slow or gone. The robot never waits on the network.
    SafetyCritical,
    /// Events that must all arrive (hazard events, keyframes): reliable, and the producer keeps
    /// a history so that a subscriber that reconnects can recover what it missed.
    Lossless,
    /// Everything else: reliable, dropped under congestion.
    Status,
}

/// A stream of messages of type `M` on one key.
#[derive(Debug)]
pub struct Topic<M> {
    key: String,
    class: DeliveryClass,
    message: PhantomData<fn() -> M>,
}

impl<M> Clone for Topic<M> {
    fn clone(&self) -> Self {
        Self {
            key: self.key.clone(),
            class: self.class,
            message: PhantomData,
        }
    }
}

impl<M> Topic<M> {
    /// A topic on an arbitrary key; prefer the constructors below.
    pub fn new(key: String, class: DeliveryClass) -> Self {
        Self {
            key,
            class,
            message: PhantomData,
        }
    }
    pub fn key(&self) -> &str {
        &self.key
    }
    pub fn class(&self) -> DeliveryClass {
        self.class
    }
}

pub fn scan(robot: &RobotId, sensor: &str) -> Topic<LaserScan> {
    Topic::new(keys::scan(robot, sensor), DeliveryClass::SensorData)
}
pub fn cloud(robot: &RobotId, sensor: &str) -> Topic<PointCloud> {
    Topic::new(keys::cloud(robot, sensor), DeliveryClass::SensorData)
}
pub fn labelled(robot: &RobotId, sensor: &str) -> Topic<PointCloud> {
    Topic::new(keys::labelled(robot, sensor), DeliveryClass::SensorData)
}
pub fn projected(robot: &RobotId, sensor: &str) -> Topic<PointCloud> {
    Topic::new(keys::projected(robot, sensor), DeliveryClass::SensorData)
}
pub fn imu(robot: &RobotId) -> Topic<Imu> {
    Topic::new(keys::imu(robot), DeliveryClass::SensorData)
}
pub fn vibration(robot: &RobotId) -> Topic<Vibration> {
    Topic::new(keys::vibration(robot), DeliveryClass::Status)
}
pub fn servo_angle(robot: &RobotId, servo: &str) -> Topic<ServoAngle> {
    Topic::new(keys::servo_angle(robot, servo), DeliveryClass::SensorData)
}
pub fn odometry(robot: &RobotId) -> Topic<WheelOdometry> {
    Topic::new(keys::odometry(robot), DeliveryClass::SafetyCritical)
}
pub fn camera_detections(robot: &RobotId, camera: &str) -> Topic<CameraDetections> {
    Topic::new(
        keys::camera_detections(robot, camera),
        DeliveryClass::SensorData,
    )
}
pub fn pose(robot: &RobotId) -> Topic<PoseEstimate> {
    Topic::new(keys::pose(robot), DeliveryClass::Status)
}
/// To the localiser: reliable, and rare.
pub fn initial_pose(robot: &RobotId) -> Topic<InitialPose> {
    Topic::new(keys::initial_pose(robot), DeliveryClass::Status)
}
pub fn safety_state(robot: &RobotId) -> Topic<SafetyState> {
    Topic::new(keys::safety_state(robot), DeliveryClass::SafetyCritical)
}
pub fn hazards(robot: &RobotId) -> Topic<HazardList> {
    Topic::new(keys::hazards(robot), DeliveryClass::Lossless)
}
pub fn alert(robot: &RobotId) -> Topic<Alert> {
    Topic::new(keys::alert(robot), DeliveryClass::Status)
}
pub fn ground_truth(robot: &RobotId) -> Topic<GroundTruthPose> {
    Topic::new(keys::ground_truth(robot), DeliveryClass::Status)
}
