//! lidarfleet localisation core (issue 6, in progress): matching a scan to a ROS map.
//!
//! - [`field::DistanceField`]: everything the matcher needs from the map, computed once: the
//!   distance from every cell to the nearest occupied cell, read with bilinear interpolation,
//!   with its gradient (which points away from the nearest wall: the wall's normal).
//! - [`icp::align`]: point-to-line ICP (2D point-to-plane) on that field: each scan point's
//!   residual is its distance to the nearest wall, its direction the field's gradient, so no
//!   correspondences are searched; Gauss-Newton over (x, y, yaw) with a Huber kernel, points
//!   further than `max_distance_m` from any wall trimmed as outliers.

pub mod field;
pub mod icp;
pub mod mapping;
