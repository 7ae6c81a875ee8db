//! `lidarfleet experiment tilt-sweep` reproduces the push-broom detection experiment and picks
//! the design's 25 deg tilt for the default robot (380 mm, 1 m/s, 450 mm to stop, 250 mm margin).

#![allow(clippy::unwrap_used)]

mod common;

use common::{last_json, lidarfleet, stdout_of};

#[test]
fn the_tilt_sweep_prints_every_cell_and_picks_25_deg_for_the_default_robot() {
    let text = stdout_of(lidarfleet().args(["experiment", "tilt-sweep", "--json"]));
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let (last, cells) = lines.split_last().unwrap();
    assert_eq!(last["optimal_tilt_deg"], 25);
    // Box and shoe at 250..4000 mm, the stairs at 250..1500 mm, ten tilts each.
    assert_eq!(cells.len(), (16 + 16 + 6 + 6) * 10);
    let cell = |object: &str, d: u64, tilt: u64| {
        cells
            .iter()
            .find(|c| c["object"] == object && c["distance_mm"] == d && c["tilt_deg"] == tilt)
            .unwrap()["result"]
            .as_str()
            .unwrap()
            .to_string()
    };
    // Geometry: at 25 deg the beam meets the floor 815 mm ahead; the box is seen before that,
    // not beyond it; a stair going down at 750 mm is a hole, at 1000 mm the floor is seen first.
    assert_eq!(cell("box", 500, 25), "detected");
    assert_eq!(cell("box", 1000, 25), "none");
    assert_eq!(cell("stair_down", 750, 25), "hole");
    assert_eq!(cell("stair_down", 1000, 25), "ground");
    assert_eq!(cell("stair_up", 500, 25), "obstacle");
    // A level beam at 380 mm passes over the 155 mm box.
    assert_eq!(cell("box", 1000, 0), "none");
    // A faster robot needs to look further: a shallower tilt.
    let fast =
        stdout_of(lidarfleet().args(["experiment", "tilt-sweep", "--json", "--speed-mps", "1.5"]));
    let tilt = last_json(&fast)["optimal_tilt_deg"].as_u64().unwrap();
    assert!(tilt < 25, "{tilt}");
}
