//! File formats.
//!
//! - [`rosmap`]: ROS map_server maps (YAML + PGM/PNG), read as map_server reads them
//!   (`negate`, `occupied_thresh`, `free_thresh`, `mode` trinary / scale / raw) into an
//!   [`rosmap::OccupancyMap`], and written back.

pub mod rosmap;

use std::path::PathBuf;

/// The real recorded data of `../shared/data` (or `LIDARFLEET_DATA`), for tests and benchmarks.
///
/// Returns `None`, after printing why, when it is absent; under CI (`CI=true`) its absence is a
/// failure, because tests that read real data must run there.
pub fn shared_data_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("LIDARFLEET_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data"));
    if dir.is_dir() {
        return Some(dir);
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!(
            "CI=true but the shared data is missing at {} (set LIDARFLEET_DATA)",
            dir.display()
        );
    }
    eprintln!(
        "skipping: no shared data at {} (set LIDARFLEET_DATA)",
        dir.display()
    );
    None
}
