//! lidarfleet simulator core: deterministic for a given seed, no I/O beyond reading a map.
//!
//! - [`world`]: a [`world::World`] of walls extruded from a map, a floor with holes for stairs
//!   going down, a ceiling, boxes, stairs, walking people; [`world::WorldConfig::office`] is the
//!   built-in office used by the demo.
//! - [`raycast`]: ray-primitive intersection and a distance-field walk of the wall grid.
//! - [`sensors`]: the 2D LiDAR, the 3D multi-beam LiDAR, wheel odometry, IMU and camera, each
//!   with the geometry and noise of a real sensor.
//! - [`simulator`]: [`Simulator`] drives robots along routes and says when each sensor
//!   measures ([`simulator::Event`]); 3D frames are rendered on demand into a caller's sink so
//!   that the process can cast them straight into shared memory.

pub mod motion;
pub mod raycast;
pub mod sensors;
pub mod simulator;
pub mod world;

pub use simulator::{Event, SimConfig, Simulator};

/// What can be wrong with a simulation's configuration.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SimError {
    /// A configuration value is unusable; `field` names it as in the config file.
    #[error("invalid {field}: {reason}")]
    Config { field: &'static str, reason: String },
}

#[cfg(test)]
mod tests;
