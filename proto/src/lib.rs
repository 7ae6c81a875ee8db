//! lidarfleet message contracts.
//!
//! Every message that crosses a process boundary is defined here, one module per family:
//!
//! - [`sensors`]: raw sensor data ([`sensors::LaserScan`], [`sensors::PointCloud`],
//!   [`sensors::Imu`], [`sensors::WheelOdometry`], [`sensors::CameraDetections`]);
//! - [`localisation`]: [`localisation::PoseEstimate`] (pose, covariance, quality, status) and
//!   [`localisation::InitialPose`] (where the localiser starts again);
//! - [`safety`]: [`safety::SafetyState`], [`safety::HazardList`], [`safety::Alert`];
//! - [`sim`]: [`sim::GroundTruthPose`], published by the simulator on its own key and read only
//!   by evaluation code.
//!
//! Each message starts with a [`Header`] (robot, frame, sequence number, acquisition time). Bytes
//! go on the wire only through [`encode`] and come off it only through [`decode`], which carry a
//! [`SCHEMA_VERSION`] and reject anything that is not exactly one well-formed, valid message
//! ([`DecodeError`]). Key expressions are built by the functions in [`keys`], never by hand, and
//! [`topics`] pairs each key with its message type and delivery class.
//!
//! [`shm`] holds the `#[repr(C)]` fixed-capacity point cloud that travels through iceoryx2 shared
//! memory on one host, written in place by the producer.

pub mod codec;
pub mod header;
pub mod keys;
pub mod localisation;
pub mod safety;
pub mod sensors;
pub mod shm;
pub mod sim;
pub mod topics;

pub use codec::{
    decode, decode_with_limit, encode, peek_header, restamp, DecodeError, EncodeError, Message,
    MessageKind, DEFAULT_MAX_MESSAGE_BYTES, SCHEMA_VERSION,
};
pub use header::{Frame, Header};
pub use keys::{RobotId, RobotIdError};
pub use topics::{DeliveryClass, Topic};

#[cfg(test)]
mod testutil;
