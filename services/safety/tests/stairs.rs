//! Stair geometry from simulated VLP-16 frames (sensor noise on): a stair going up seen by a
//! level sensor, a stair going down by one pitched down 30 deg (a level VLP-16 cannot see treads
//! that fall away more steeply than its lowest laser). Rise 170 mm, run 280 mm (31.3 deg).

#![allow(clippy::unwrap_used)]

use lidarfleet_proto::localisation::Pose2;
use lidarfleet_proto::sensors::Point;
use lidarfleet_safety::stairs::measure;
use lidarfleet_sim::sensors::{Lidar3dConfig, Mount};
use lidarfleet_sim::world::{StairConfig, World};
use nalgebra::Vector3;
use rand::SeedableRng;

fn stair(d: f64, steps: u32) -> StairConfig {
    StairConfig {
        start_m: [d, 0.0],
        yaw_deg: 0.0,
        width_m: 1.2,
        steps,
        rise_m: 0.17,
        run_m: 0.28,
    }
}

/// Three revolutions, in the base frame (the sensor at the base origin, `height` up).
fn frames(world: &World, height: f64, pitch_down_deg: f64) -> Vec<Point> {
    let mount = Mount {
        x_m: 0.0,
        y_m: 0.0,
        z_m: height,
        roll_deg: 0.0,
        pitch_down_deg,
        yaw_deg: 0.0,
    };
    let lidar = Lidar3dConfig {
        mount,
        ..Lidar3dConfig::default()
    };
    let rotation = mount.rotation();
    let scene = world.scene(0.0, Vec::new());
    let origin = Pose2 {
        x_m: 0.0,
        y_m: 0.0,
        yaw_rad: 0.0,
    };
    let mut out = Vec::new();
    for seed in 0..3 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        lidar.scan_into(&scene, &origin, 0, &mut rng, |p| {
            let b = rotation * Vector3::new(f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m))
                + Vector3::new(0.0, 0.0, height);
            out.push(Point {
                x_m: b.x as f32,
                y_m: b.y as f32,
                z_m: b.z as f32,
                ..p
            });
        });
    }
    out
}

#[test]
fn a_stair_going_up_is_measured_by_a_level_vlp16() {
    let mut world = World::open_floor(20.0, 2.6);
    world.add_stair_up(&stair(1.5, 6));
    let g = measure(&frames(&world, 0.5, 0.0), 0.35, 4.0).unwrap();
    println!("{g:?}");
    assert!(g.going_up);
    assert!((g.step_height_m - 0.17).abs() < 0.015, "{g:?}");
    assert!((g.step_depth_m - 0.28).abs() < 0.03, "{g:?}");
    assert!((g.slope_deg - 31.3).abs() < 4.0, "{g:?}");
    assert!((g.first_edge_m - 1.5).abs() < 0.05, "{g:?}");
    assert_eq!(
        lidarfleet_safety::stairs::describe(&g, 0.3),
        "Stair going up 120 cm ahead: steps 17 cm high, 28 cm deep, 31 deg."
    );
}

#[test]
fn a_stair_going_down_is_measured_by_a_vlp16_pitched_down() {
    let mut world = World::open_floor(20.0, 2.6);
    // The treads fall away at 31 deg: seen from 0.5 m up only while the line of sight over the
    // edge is steeper than that, that is with the edge nearer than 0.5 / tan(31 deg) = 0.83 m.
    world.add_stair_down(&stair(0.6, 8));
    let g = measure(&frames(&world, 0.5, 30.0), 0.35, 4.0).unwrap();
    println!("{g:?}");
    assert!(!g.going_up);
    assert!((g.step_height_m - 0.17).abs() < 0.015, "{g:?}");
    assert!((g.step_depth_m - 0.28).abs() < 0.04, "{g:?}");
    assert!((g.first_edge_m - 0.6).abs() < 0.06, "{g:?}");
}

#[test]
fn a_flat_floor_is_no_stair() {
    let world = World::open_floor(20.0, 2.6);
    assert!(measure(&frames(&world, 0.5, 30.0), 0.35, 4.0).is_none());
}
