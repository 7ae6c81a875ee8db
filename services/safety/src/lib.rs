//! lidarfleet obstacle safety core (DESIGN.md sections 1 and 3): the reason a robot carries a
//! tilted LiDAR at all.
//!
//! - [`hazards::Detector`]: labelled points into hazards (obstacles, holes, missing floor,
//!   steps), clustered by [`cluster::Dbscan`] and boxed by [`hull::min_area_rect`];
//! - [`corridor::Corridor`]: the strip the robot will sweep, bent by its yaw rate;
//! - [`decision::Decider`]: go / slow / stop with a speed limit the robot can always stop from,
//!   hysteresis, and stop on any missing, stale or unhealthy input;
//! - [`alerts::alert`]: the hazards in plain words.
//!
//! Pure and synchronous: the `lidarfleet safety` process wires it to the bus.

pub mod alerts;
pub mod cluster;
pub mod consistency;
pub mod corridor;
pub mod decision;
pub mod hazards;
pub mod hull;
pub mod memory;
pub mod stairs;
