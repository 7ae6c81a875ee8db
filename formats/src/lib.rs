//! File formats.
//!
//! - [`rosmap`]: ROS map_server maps (YAML + PGM/PNG), read as map_server reads them
//!   (`negate`, `occupied_thresh`, `free_thresh`, `mode` trinary / scale / raw) into an
//!   [`rosmap::OccupancyMap`], and written back;
//! - [`velodyne`]: VLP-16 data packets, decoded into points and grouped into revolutions;
//! - [`pcap`]: UDP payloads from pcap and pcapng captures;
//! - [`kitti`]: KITTI `.bin` scans;
//! - [`carmen`]: CARMEN logs (`FLASER`, `ROBOTLASER1`, `ODOM`);
//! - [`pcd`]: PCL's PCD files, ascii and binary;
//! - [`csv`]: 2D scans as CSV rows.
//!
//! Every reader refuses bad input with a typed error that says where (line, point, packet or
//! byte offset) and what; where one bad record does not spoil the rest, readers go on past it.

pub mod carmen;
pub mod csv;
pub mod kitti;
pub mod pcap;
pub mod pcd;
pub mod rosmap;
pub mod velodyne;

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

/// The Python of the project's virtual environment (made by `scripts/setup.sh`), with the
/// reference packages (velodyne-decoder, mcap) that tests compare against: `LIDARFLEET_PYTHON`,
/// or `~/.cache/lidarfleet/venv/bin/python`.
///
/// Returns `None`, after printing why, when it is missing; under CI its absence is a failure.
pub fn reference_python() -> Option<PathBuf> {
    let python = std::env::var_os("LIDARFLEET_PYTHON")
        .map(PathBuf::from)
        .or_else(|| {
            std::env::var_os("HOME")
                .map(|home| PathBuf::from(home).join(".cache/lidarfleet/venv/bin/python"))
        })?;
    if python.is_file() {
        return Some(python);
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!(
            "CI=true but the reference Python is missing at {} (scripts/setup.sh makes it)",
            python.display()
        );
    }
    eprintln!(
        "skipping: no reference Python at {} (run scripts/setup.sh)",
        python.display()
    );
    None
}

#[cfg(test)]
mod velodyne_reference;
