//! `lidarfleet map build` and `lidarfleet eval localise` on the real Intel Research Lab log
//! (`../shared/data/intel-lab`): a map made by ray casting, and scans localised in it by
//! point-to-line ICP from poses perturbed by N(0, 0.2 m) and N(0, 5 deg).

#![allow(clippy::unwrap_used)]

mod common;

use common::lidarfleet;
use lidarfleet_formats::shared_data_dir;

#[test]
fn scans_of_mapped_places_are_localised_within_3_cm_from_20_cm_and_5_deg_off() {
    let Some(data) = shared_data_dir() else {
        return;
    };
    let log = data.join("intel-lab/intel.flaser.log");
    // Interleaved: every place localised is in the map.
    let output = lidarfleet()
        .args([
            "eval",
            "localise",
            "--split",
            "interleave",
            "--json",
            "--log",
        ])
        .arg(&log)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let text = String::from_utf8(output.stdout).unwrap();
    let figures: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    println!("{text}");
    assert!(figures["scans"].as_u64().unwrap() > 400);
    assert!(figures["median_m"].as_f64().unwrap() < 0.03, "{figures}");
    assert!(figures["median_deg"].as_f64().unwrap() < 0.5, "{figures}");
    assert!(figures["fail_rate"].as_f64().unwrap() < 0.02, "{figures}");
}

#[test]
fn a_map_built_from_the_log_reads_back_as_a_ros_map() {
    let Some(data) = shared_data_dir() else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("lidarfleet-map-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let yaml = dir.join("intel.yaml");
    let status = lidarfleet()
        .args(["map", "build", "--log"])
        .arg(data.join("intel-lab/intel.flaser.log"))
        .arg("--output")
        .arg(&yaml)
        .status()
        .unwrap();
    assert!(status.success());
    let map = lidarfleet_formats::rosmap::OccupancyMap::load(&yaml).unwrap();
    let occupied = map
        .cells
        .iter()
        .filter(|c| **c == lidarfleet_formats::rosmap::Cell::Occupied)
        .count();
    let free = map
        .cells
        .iter()
        .filter(|c| **c == lidarfleet_formats::rosmap::Cell::Free)
        .count();
    // The lab is about 30 x 30 m: walls are a small part, the corridors and rooms a larger one.
    assert!(
        map.width > 400 && map.height > 400,
        "{} x {}",
        map.width,
        map.height
    );
    assert!(
        occupied > 5_000 && free > 5 * occupied,
        "{occupied} occupied, {free} free"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
