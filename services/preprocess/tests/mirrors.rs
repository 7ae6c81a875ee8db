//! Mirrors end to end in the simulator (DESIGN.md section 5, issue 4): a VLP-16 at 310 mm with
//! two mirrors behind it, designed by `mirror::design`, mounted slightly off their design (as
//! real mirrors are), calibrated from a sphere seen both directly and in each mirror, and then
//! used to locate a small target at 32 spots on the floor ahead that the LiDAR cannot see
//! directly.

#![allow(clippy::unwrap_used)]

use lidarfleet_preprocess::mirror::{
    calibrate, design, fit_sphere, unfold, DesignSpec, Mirror, MirrorConfig, Plane,
};
use lidarfleet_proto::localisation::Pose2;
use lidarfleet_sim::raycast::{SolidBox, Sphere};
use lidarfleet_sim::sensors::{Lidar3dConfig, MirrorSurface, Mount, Trace};
use lidarfleet_sim::world::{Surface, World};
use nalgebra::{Point3, Rotation3, Vector3};
use rand::SeedableRng;

const HEIGHT_M: f64 = 0.31;
const ORIGIN: Pose2 = Pose2 {
    x_m: 0.0,
    y_m: 0.0,
    yaw_rad: 0.0,
};

fn designs() -> Vec<lidarfleet_preprocess::mirror::Design> {
    [135.0, -135.0]
        .into_iter()
        .map(|azimuth_deg| {
            design(&DesignSpec {
                height_m: HEIGHT_M,
                elevations_deg: Lidar3dConfig::default().elevations_deg,
                rings: Vec::new(),
                azimuth_deg,
                distance_m: 0.25,
                half_span_deg: 25.0,
                target_x_m: None,
            })
            .unwrap()
        })
        .collect()
}

/// The mirrors as mounted: each turned 0.6 deg off its design and shifted a few millimetres,
/// and a little larger than the window it serves.
fn mounted(designs: &[lidarfleet_preprocess::mirror::Design]) -> Vec<MirrorSurface> {
    designs
        .iter()
        .enumerate()
        .map(|(i, d)| {
            let sign = if i == 0 { 1.0 } else { -1.0 };
            let turn = Rotation3::from_axis_angle(
                &nalgebra::Unit::new_normalize(Vector3::new(0.3, sign, 0.5)),
                0.6f64.to_radians(),
            );
            let shift = Vector3::new(0.002, -0.0015 * sign, 0.001);
            MirrorSurface {
                center_m: (d.centre_m + shift).into(),
                normal: (turn * d.plane.normal).into(),
                width_m: d.width_m * 1.1,
                height_m: d.height_m * 1.1,
                azimuth_deg: Some([d.config.azimuth_min_deg, d.config.azimuth_max_deg]),
            }
        })
        .collect()
}

/// The mirrors mounted exactly as designed, cut to their windows.
fn exactly_as_designed(designs: &[lidarfleet_preprocess::mirror::Design]) -> Vec<MirrorSurface> {
    designs
        .iter()
        .map(|d| MirrorSurface {
            center_m: d.centre_m.into(),
            normal: d.plane.normal.into(),
            width_m: d.width_m,
            height_m: d.height_m,
            azimuth_deg: Some([d.config.azimuth_min_deg, d.config.azimuth_max_deg]),
        })
        .collect()
}

fn lidar(mirrors: Vec<MirrorSurface>) -> Lidar3dConfig {
    Lidar3dConfig {
        mount: Mount {
            x_m: 0.0,
            y_m: 0.0,
            z_m: HEIGHT_M,
            roll_deg: 0.0,
            pitch_down_deg: 0.0,
            yaw_deg: 0.0,
        },
        mirrors,
        ..Lidar3dConfig::default()
    }
}

/// `frames` revolutions of the sensor in `world`, each return with its ground truth.
fn observe(lidar: &Lidar3dConfig, world: &World, frames: u64) -> Vec<(u16, Vector3<f64>, Trace)> {
    let scene = world.scene(0.0, Vec::new());
    let mut out = Vec::new();
    for seed in 0..frames {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        lidar.scan_traced(&scene, &ORIGIN, 0, &mut rng, |p, trace| {
            let v = Vector3::new(f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m));
            out.push((p.ring, v, trace));
        });
    }
    out
}

/// The sphere's centre seen directly and in mirror `which`, found as an operator would: the
/// points near where the sphere was put and clear of the floor, sorted by whether the nominal
/// mirror covers them; the mirrored ones are fitted where the sensor placed them.
fn sighting(
    lidar: &Lidar3dConfig,
    nominal: &[Mirror],
    which: usize,
    spot: Vector3<f64>,
    radius: f64,
) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let mut world = World::open_floor(20.0, 2.6);
    world.spheres.push(Sphere {
        center: Point3::from(spot),
        radius_m: radius,
    });
    let sensor = Vector3::new(0.0, 0.0, HEIGHT_M);
    let (mut direct, mut mirrored) = (Vec::new(), Vec::new());
    for (ring, p, _) in observe(lidar, &world, 40) {
        let (q, folded) = unfold(nominal, ring, p);
        let near = (q + sensor - spot).norm() < radius + 0.1 && q.z + HEIGHT_M > 0.06;
        match (near, folded) {
            (true, false) => direct.push(p),
            (true, true) if nominal[which].unfold(ring, &p).is_some() => mirrored.push(p),
            _ => {}
        }
    }
    if direct.len() < 2000 || mirrored.len() < 2000 {
        return None;
    }
    Some((fit_sphere(&direct, radius)?, fit_sphere(&mirrored, radius)?))
}

fn angle_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.angle(b).to_degrees()
}

#[test]
fn a_target_is_located_through_calibrated_mirrors_within_15_mm_and_9_mm() {
    let designs = designs();
    let physical = mounted(&designs);
    let lidar = lidar(physical.clone());
    let nominal: Vec<Mirror> = designs
        .iter()
        .map(|d| Mirror::new(&d.config).unwrap())
        .collect();

    // Calibration: a 150 mm sphere at a few places ahead, seen directly and in each mirror.
    let radius = 0.2;
    let mut calibrated = Vec::new();
    for (which, d) in designs.iter().enumerate() {
        let side = d.centre_m.y.signum();
        let pairs: Vec<_> = [
            (0.9, 0.4),
            (0.95, 0.6),
            (0.8, 0.5),
            (1.0, 0.75),
            (0.85, 0.85),
            (1.1, 0.55),
        ]
        .into_iter()
        .filter_map(|(x, y)| {
            sighting(
                &lidar,
                &nominal,
                which,
                Vector3::new(x, side * y, radius + 0.02),
                radius,
            )
        })
        .collect();
        assert!(
            pairs.len() >= 3,
            "mirror {which}: only {} sightings",
            pairs.len()
        );
        let c = calibrate(&pairs).unwrap();
        let truth = Plane::through(
            Vector3::from(physical[which].center_m),
            Vector3::from(physical[which].normal),
        );
        let error_deg = angle_deg(&c.plane.normal, &truth.normal);
        let offset_mm = (c.plane.offset_m - truth.offset_m).abs() * 1e3;
        let nominal_deg = angle_deg(&d.plane.normal, &truth.normal);
        println!(
            "mirror {which}: {} sightings, rms {:.1} mm; normal off by {error_deg:.3} deg (design: {nominal_deg:.3}), offset by {offset_mm:.1} mm",
            pairs.len(),
            c.rms_m * 1e3
        );
        assert!(
            error_deg < nominal_deg / 2.0,
            "calibration must beat the design"
        );
        assert!(offset_mm < 3.0);
        calibrated.push(
            Mirror::new(&MirrorConfig {
                point_m: (-c.plane.normal * c.plane.offset_m).into(),
                normal: c.plane.normal.into(),
                ..d.config.clone()
            })
            .unwrap(),
        );
    }

    // The 32 spots, a 60 x 60 x 80 mm target on the floor at each.
    let mut worst = (0.0f64, 0.0f64);
    for x in [0.3, 0.5, 0.7, 0.9] {
        for y in [-0.4, -0.3, -0.2, -0.1, 0.1, 0.2, 0.3, 0.4] {
            let mut world = World::open_floor(20.0, 2.6);
            world.boxes.push(SolidBox {
                center: Point3::new(x, y, 0.04),
                half_extents: Vector3::new(0.03, 0.03, 0.04),
                yaw_rad: 0.0,
            });
            let (mut estimate, mut truth, mut n) = (Vector3::zeros(), Vector3::zeros(), 0.0);
            let mut uncalibrated = Vector3::zeros();
            let mut direct = 0;
            for (ring, p, trace) in observe(&lidar, &world, 5) {
                if trace.surface != Surface::Box(0) {
                    continue;
                }
                let (q, folded) = unfold(&calibrated, ring, p);
                if trace.mirror.is_none() {
                    direct += 1;
                    continue;
                }
                assert!(
                    folded,
                    "a return through a mirror outside its configured window"
                );
                estimate += q + Vector3::new(0.0, 0.0, HEIGHT_M);
                uncalibrated += unfold(&nominal, ring, p).0 + Vector3::new(0.0, 0.0, HEIGHT_M);
                truth += trace.world_m.coords;
                n += 1.0;
            }
            assert!(
                n >= 20.0,
                "target at ({x}, {y}): only {n} points through the mirrors"
            );
            let error = (estimate - truth) / n;
            let (plane_mm, height_mm) = (error.xy().norm() * 1e3, error.z.abs() * 1e3);
            let design_error = (uncalibrated - truth) / n;
            println!(
                "target at ({x:.1}, {y:+.1}) m: {n} points via mirrors, {direct} direct; error {plane_mm:.1} mm in the plane, {height_mm:.1} mm in height (with the uncalibrated design: {:.1} and {:.1})",
                design_error.xy().norm() * 1e3,
                design_error.z.abs() * 1e3
            );
            assert!(plane_mm <= 15.0 && height_mm <= 9.0);
            worst = (worst.0.max(plane_mm), worst.1.max(height_mm));
        }
    }
    println!(
        "worst: {:.1} mm in the plane, {:.1} mm in height",
        worst.0, worst.1
    );
}

#[test]
fn the_floor_seen_through_the_mirrors_lies_flat_once_unfolded() {
    let designs = designs();
    // Mounted exactly as designed: unfolding with the design puts the floor at z = 0.
    let exact = exactly_as_designed(&designs);
    let lidar = Lidar3dConfig {
        range_sigma_m: 0.0,
        ..lidar(exact)
    };
    let mirrors: Vec<Mirror> = designs
        .iter()
        .map(|d| Mirror::new(&d.config).unwrap())
        .collect();
    let world = World::open_floor(20.0, 2.6);
    let mut folded_floor = 0;
    for (ring, p, trace) in observe(&lidar, &world, 1) {
        if trace.mirror.is_some() && trace.surface == Surface::Floor {
            let (q, folded) = unfold(&mirrors, ring, p);
            assert!(folded);
            assert!(
                (q.z + HEIGHT_M).abs() < 1e-6,
                "floor point at z {}",
                q.z + HEIGHT_M
            );
            assert!((q + Vector3::new(0.0, 0.0, HEIGHT_M) - trace.world_m.coords).norm() < 1e-6);
            folded_floor += 1;
        }
    }
    assert!(
        folded_floor > 1000,
        "{folded_floor} floor returns through the mirrors"
    );
}

#[test]
fn the_3d_pipeline_puts_the_floor_seen_only_through_the_mirrors_on_the_ground() {
    use lidarfleet_preprocess::cloud3d::{Cloud3d, Cloud3dConfig};
    use lidarfleet_proto::sensors::PointLabel;
    let designs = designs();
    let exact = exactly_as_designed(&designs);
    let lidar = lidar(exact);
    let mut pipeline = Cloud3d::new(Cloud3dConfig {
        z_m: HEIGHT_M,
        body_radius_m: 0.15,
        voxel_m: 0.05,
        mirrors: designs.iter().map(|d| d.config.clone()).collect(),
        ..Cloud3dConfig::default()
    })
    .unwrap();
    let world = World::open_floor(20.0, 2.6);
    let scene = world.scene(0.0, Vec::new());
    let mut points = Vec::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    lidar.scan_into(&scene, &ORIGIN, 0, &mut rng, |p| points.push(p));
    let out = pipeline.process(points, None);
    assert!(out.reflected > 1000, "{} reflected", out.reflected);
    // The floor from 0.3 to 0.9 m ahead is below every direct ray: only the mirrors see it.
    let near: Vec<_> = out
        .labelled
        .iter()
        .filter(|p| (0.3..0.9).contains(&p.x_m) && (0.1..0.4).contains(&p.y_m.abs()))
        .collect();
    assert!(
        near.len() > 50,
        "{} voxels in the mirrored area",
        near.len()
    );
    let ground = near
        .iter()
        .filter(|p| p.label == PointLabel::Ground)
        .count();
    assert!(
        ground * 100 >= near.len() * 98,
        "{ground} of {} ground",
        near.len()
    );
}
