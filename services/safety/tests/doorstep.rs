//! A 30 mm doorstep, inside the push-broom pipeline's +-50 mm ground band, is still found: the
//! simulated UTM-30LX (380 mm, 25 deg, range noise sigma 30 mm) sees the floor line rise onto it.

#![allow(clippy::unwrap_used)]

use lidarfleet_preprocess::pushbroom::{PushBroom, PushBroomConfig};
use lidarfleet_proto::localisation::Pose2;
use lidarfleet_proto::safety::HazardKind;
use lidarfleet_proto::Header;
use lidarfleet_safety::corridor::Corridor;
use lidarfleet_safety::hazards::{Detector, HazardParams};
use lidarfleet_sim::raycast::SolidBox;
use lidarfleet_sim::sensors::Lidar2dConfig;
use lidarfleet_sim::world::World;
use nalgebra::{Point3, Vector3};
use rand::SeedableRng;

fn curbs(doorstep_at_m: Option<f64>) -> Vec<lidarfleet_proto::safety::Hazard> {
    let mut world = World::open_floor(20.0, 2.6);
    if let Some(x) = doorstep_at_m {
        world.boxes.push(SolidBox {
            center: Point3::new(x + 0.15, 0.0, 0.015),
            half_extents: Vector3::new(0.15, 1.0, 0.015),
            yaw_rad: 0.0,
        });
    }
    let lidar = Lidar2dConfig::default(); // 380 mm, 25 deg, 0.25 m ahead of the base origin
    let origin = Pose2 {
        x_m: 0.0,
        y_m: 0.0,
        yaw_rad: 0.0,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    let ranges = lidar.scan(&world.scene(0.0, Vec::new()), &origin, usize::MAX, &mut rng);
    let scan = lidar.message(Header::new("r1", "lidar/front", 0, 0), ranges);
    let mut pushbroom = PushBroom::new(PushBroomConfig::default()).unwrap();
    let labelled = pushbroom.process(&scan).labelled.clone();
    let corridor = Corridor::new(0.35, 4.0, 1.0, 0.0);
    Detector::new(HazardParams::default())
        .detect(&labelled, &corridor, 0.3)
        .into_iter()
        .filter(|h| h.kind == HazardKind::Curb)
        .collect()
}

#[test]
fn a_30_mm_doorstep_under_the_floor_line_is_a_step_in_the_path() {
    // The floor line is 0.25 + 0.815 = 1.065 m ahead of the base origin; the beam meets the
    // doorstep's top (30 mm up) at 0.25 + 0.35 / tan 25 deg = 1.0 m, just behind its front
    // face at 0.95 m.
    let found = curbs(Some(0.95));
    assert_eq!(found.len(), 1, "{found:?}");
    let step = &found[0];
    assert!(step.in_path);
    assert!(
        (step.bounding_box.size_m[2] - 0.03).abs() < 0.01,
        "{step:?}"
    );
    assert!((step.distance_m - (0.95 - 0.3)).abs() < 0.1, "{step:?}");
    assert!(curbs(None).is_empty(), "a flat floor has no step");
    assert!(
        curbs(Some(2.0)).is_empty(),
        "beyond the floor line it is not seen yet"
    );
}
