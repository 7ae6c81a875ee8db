//! Map-free landmark odometry in the simulator: a VLP-16 robot drives 5 m straight past a
//! corner; its motion measured from the corner alone is checked against ground truth.

use lidarfleet_formats::rosmap::Cell;
use lidarfleet_localise::landmark::{find_corner, CornerOdometry, CornerParams};
use lidarfleet_proto::localisation::Pose2;
use lidarfleet_sim::raycast::WallGrid;
use lidarfleet_sim::sensors::Lidar3dConfig;
use lidarfleet_sim::world::World;
use rand::SeedableRng;

#[test]
fn a_five_metre_drive_is_measured_from_a_corner_within_5_cm() {
    let mut world = World::open_floor(30.0, 2.6);
    // A wall along the route 2.5 m to its left, and one across it at x = 9: they meet at (9, 2.5).
    world.map.fill_rect(-4.0, 2.5, 9.1, 2.6, Cell::Occupied);
    world.map.fill_rect(9.0, -5.0, 9.1, 2.6, Cell::Occupied);
    world.walls = WallGrid::from_map(&world.map);
    let lidar = Lidar3dConfig::default(); // VLP-16 at 0.5 m, 30 mm range noise
    let mount_z = lidar.mount.z_m;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut odometry = CornerOdometry::default();
    let start = Pose2 {
        x_m: 0.0,
        y_m: 0.0,
        yaw_rad: 0.02,
    };
    let mut worst = (0.0f64, 0.0f64);
    for step in 0..=20 {
        let travelled = 0.25 * f64::from(step);
        // Drift a little sideways and turn slowly as a real robot does.
        let truth = Pose2 {
            x_m: start.x_m + travelled * start.yaw_rad.cos(),
            y_m: start.y_m + travelled * start.yaw_rad.sin() + 0.02 * travelled,
            yaw_rad: start.yaw_rad + 0.01 * travelled,
        };
        let scene = world.scene(0.0, Vec::new());
        let mut points = Vec::new();
        lidar.scan_into(&scene, &truth, 0, &mut rng, |p| {
            points.push([
                f64::from(p.x_m),
                f64::from(p.y_m),
                f64::from(p.z_m) + mount_z,
            ]);
        });
        let corner = find_corner(&points, 0.0, &CornerParams::default())
            .unwrap_or_else(|e| panic!("at {travelled} m: {e}"));
        let motion = odometry.update(&corner);
        // The true motion in the first pose's frame.
        let (s, c) = start.yaw_rad.sin_cos();
        let (dx, dy) = (truth.x_m - start.x_m, truth.y_m - start.y_m);
        let expected = Pose2 {
            x_m: c * dx + s * dy,
            y_m: -s * dx + c * dy,
            yaw_rad: truth.yaw_rad - start.yaw_rad,
        };
        let error_m = (motion.x_m - expected.x_m).hypot(motion.y_m - expected.y_m);
        let error_deg = (motion.yaw_rad - expected.yaw_rad).abs().to_degrees();
        worst = (worst.0.max(error_m), worst.1.max(error_deg));
        assert!(
            error_m <= 0.05 && error_deg < 1.0,
            "at {travelled} m: measured {motion:?}, true {expected:?} (corner {corner:?})"
        );
    }
    println!(
        "corner odometry over 5 m: worst error {:.1} mm, {:.2} deg",
        worst.0 * 1e3,
        worst.1
    );
}
