//! lidarfleet preprocessing core.
//!
//! [`pushbroom::PushBroom`] turns one scan of a tilted 2D LiDAR (DESIGN.md section 1) into 3D
//! points in the robot's base frame, labels them (ground, obstacle, hole, ceiling), marks beams
//! whose floor return is missing (the floor is not where it should be: a stair going down), and
//! projects what is neither ground nor ceiling onto the floor plane for localisation.
//! [`cloud3d::Cloud3d`] labels a multi-beam LiDAR's frame, and [`mirror`] unfolds the returns that
//! came through flat mirrors, solves mirror orientations and calibrates mirror planes.

pub mod cloud3d;
pub mod mirror;
pub mod pushbroom;

/// A configuration value that makes no physical sense.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("invalid {field}: {reason}")]
pub struct ConfigError {
    pub field: &'static str,
    pub reason: String,
}
