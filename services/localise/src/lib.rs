//! lidarfleet localisation core: matching a scan to a ROS map, near a predicted pose or
//! anywhere in it.
//!
//! - [`field::DistanceField`]: everything the matcher needs from the map, computed once: the
//!   distance from every cell to the nearest occupied cell, read with bilinear interpolation,
//!   with its gradient (which points away from the nearest wall: the wall's normal).
//! - [`icp::align`]: point-to-line ICP (2D point-to-plane) on that field: each scan point's
//!   residual is its distance to the nearest wall, its direction the field's gradient, so no
//!   correspondences are searched; Gauss-Newton over (x, y, yaw) with a Huber kernel, points
//!   further than `max_distance_m` from any wall trimmed as outliers.

//! - [`likelihood::log_likelihood`]: how likely a scan is at a pose: each return's distance to
//!   the nearest wall, whether its beam would have passed through one, and nothing held
//!   against a return where the map never looked.
//! - [`global::GlobalMatcher`]: the pose with no prior, by branch-and-bound correlative
//!   matching over a max-pooled pyramid of the map, refined by ICP, with a confidence that
//!   falls where another place fits the scan nearly as well.
//! - [`landmark::find_corner`]: map-free odometry from where two walls meet the floor.
//! - [`tracking::Tracker`]: each scan matched near odometry's prediction, accepted only
//!   where the match supports it; `Degraded` and `Lost` when it cannot.
//! - [`localiser::Localiser`]: what the `localise` service does with each scan: tracking,
//!   and when lost a search of the whole map, until two confident windows agree.
//! - [`mapping::build`]: occupancy grids from scans with poses, by ray casting.
//! - [`odometry::OdometryHistory`]: wheel odometry at a scan's stamp, not at its arrival.
//! - [`scan_match::match_scans`]: the motion between two scans, from odometry's guess.
//! - [`wheels::WheelCheck`]: wheel odometry checked against the IMU; where the wheels slip,
//!   the IMU's motion instead.

pub mod covariance;
pub mod field;
pub mod global;
pub mod icp;
pub mod landmark;
pub mod likelihood;
pub mod localiser;
pub mod mapping;
pub mod odometry;
pub mod orientation;
pub mod scan_match;
pub mod tracking;
pub mod wheels;
