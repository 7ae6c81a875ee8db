//! Scenario tests of the simulator against geometry whose answer is known.

use lidarfleet_proto::localisation::Pose2;
use lidarfleet_proto::RobotId;
use nalgebra::{Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::raycast::{Ray, SolidBox};
use crate::sensors::{
    CameraConfig, ImuConfig, Lidar2dConfig, Lidar3dConfig, Mount, OdometryConfig, PushConfig,
    WheelSlipConfig, GRAVITY_MPS2,
};
use crate::simulator::{Assembled, CloudAssembler};
use crate::world::{Person, Surface, World};
use crate::{Event, SimConfig, Simulator};

const ORIGIN: Pose2 = Pose2 {
    x_m: 0.0,
    y_m: 0.0,
    yaw_rad: 0.0,
};

#[test]
fn the_push_broom_lidar_sees_the_floor_815_mm_ahead() {
    let world = World::open_floor(20.0, 2.6);
    let scene = world.scene(0.0, Vec::new());
    let lidar = Lidar2dConfig {
        artefact_probability: 0.0,
        dropout_probability: 0.0,
        ..Lidar2dConfig::default()
    };
    let centre = lidar.beams / 2;
    let mut sum = 0.0;
    let scans = 200;
    for seed in 0..scans {
        let (ranges, _) = lidar.scan(&scene, &ORIGIN, 0, &mut ChaCha8Rng::seed_from_u64(seed));
        let horizontal = f64::from(ranges[centre]) * 25f64.to_radians().cos();
        assert!(
            (horizontal - 0.815).abs() < 0.12,
            "one beam {horizontal} is beyond 4 sigma"
        );
        sum += horizontal;
    }
    let mean = sum / scans as f64;
    // 0.38 / tan(25 deg) = 0.8149 m; the mean of 200 beams with sigma 30 mm is within 7 mm.
    assert!(
        (mean - 0.38 / 25f64.to_radians().tan()).abs() < 0.007,
        "mean {mean}"
    );
}

#[test]
fn a_box_appears_where_it_stands() {
    let mut world = World::open_floor(20.0, 2.6);
    world.boxes.push(SolidBox {
        center: Point3::new(3.0, 1.0, 0.25),
        half_extents: Vector3::new(0.2, 0.2, 0.25),
        yaw_rad: 0.0,
    });
    let scene = world.scene(0.0, Vec::new());
    // A VLP-16 at 0.5 m: the returns above the floor band are the box's.
    let lidar = Lidar3dConfig::default();
    let (origin, rotation) = lidar.mount.in_world(&ORIGIN);
    let mut on_box = Vec::new();
    lidar.scan_into(&scene, &ORIGIN, 0, &mut ChaCha8Rng::seed_from_u64(3), |p| {
        let world_point =
            origin + rotation * Vector3::new(f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m));
        if world_point.z > 0.1 && world_point.z < 2.5 {
            on_box.push(world_point);
        }
    });
    assert!(on_box.len() > 50, "{} points on the box", on_box.len());
    for p in &on_box {
        // The faces the sensor sees: x = 2.8 and y = 0.8, within 4 sigma of range noise.
        assert!(
            p.x > 2.8 - 0.13 && p.x < 3.2 && p.y > 0.8 - 0.13 && p.y < 1.2,
            "{p}"
        );
    }
    let mean_x = on_box.iter().map(|p| p.x).sum::<f64>() / on_box.len() as f64;
    assert!(mean_x > 2.78 && mean_x < 3.0, "mean x {mean_x}");
}

#[test]
fn a_level_lidar_ranges_a_box_exactly() {
    let mut world = World::open_floor(20.0, 2.6);
    world.boxes.push(SolidBox {
        center: Point3::new(3.0, 0.0, 0.25),
        half_extents: Vector3::new(0.2, 0.5, 0.25),
        yaw_rad: 0.0,
    });
    let scene = world.scene(0.0, Vec::new());
    let lidar = Lidar2dConfig {
        range_sigma_m: 0.0,
        artefact_probability: 0.0,
        dropout_probability: 0.0,
        mount: Mount {
            x_m: 0.25,
            y_m: 0.0,
            z_m: 0.2,
            roll_deg: 0.0,
            pitch_down_deg: 0.0,
            yaw_deg: 0.0,
        },
        ..Lidar2dConfig::default()
    };
    let (ranges, _) = lidar.scan(&scene, &ORIGIN, 0, &mut ChaCha8Rng::seed_from_u64(1));
    assert!((f64::from(ranges[lidar.beams / 2]) - 2.55).abs() < 1e-5);
    // Turned 90 degrees the box is behind-left: beam at +90 deg sees nothing on open floor.
    assert!(ranges[lidar.beams / 2 + 360].is_infinite());
}

#[test]
fn the_floor_line_goes_missing_over_the_stair_well() {
    let sim = Simulator::new(SimConfig::default(), &[RobotId::new("r1").unwrap()], 0).unwrap();
    let world = sim.world();
    let scene = world.scene(0.0, Vec::new());
    let lidar = Lidar2dConfig {
        range_sigma_m: 0.0,
        artefact_probability: 0.0,
        dropout_probability: 0.0,
        ..Lidar2dConfig::default()
    };
    let expected_floor = 0.38 / 25f64.to_radians().sin();
    let centre = lidar.beams / 2;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let before = Pose2 {
        x_m: 26.0,
        y_m: 6.25,
        yaw_rad: 0.0,
    };
    let (ranges, _) = lidar.scan(&scene, &before, 0, &mut rng);
    assert!((f64::from(ranges[centre]) - expected_floor).abs() < 1e-6);
    // Front of the robot at the edge: the beam falls into the well and lands on a tread.
    let at_edge = Pose2 {
        x_m: 26.6,
        y_m: 6.25,
        yaw_rad: 0.0,
    };
    let (ranges, _) = lidar.scan(&scene, &at_edge, 0, &mut rng);
    assert!(
        f64::from(ranges[centre]) > expected_floor + 0.2,
        "{}",
        ranges[centre]
    );
}

#[test]
fn the_camera_boxes_a_person_standing_ahead() {
    let mut world = World::open_floor(20.0, 2.6);
    world.people.push(Person {
        path_m: vec![[4.0, 0.0]],
        speed_mps: 0.0,
        start_m: 0.0,
    });
    let scene = world.scene(0.0, Vec::new());
    let people: Vec<_> = world.people.iter().map(|p| p.body_at(0.0)).collect();
    let camera = CameraConfig {
        miss_probability: 0.0,
        ..CameraConfig::default()
    };
    let detections = camera.detect(
        &scene,
        &people,
        &ORIGIN,
        0,
        &mut ChaCha8Rng::seed_from_u64(2),
    );
    assert_eq!(detections.len(), 1);
    let b = detections[0].image_box;
    // The person stands on the optical axis: the box straddles the image centre.
    assert!(b.u_min_px < 320.0 && b.u_max_px > 320.0, "{b:?}");
    // Feet 1 m below a camera 3.8 m away: v = 240 + 525 * 1 / 3.8 = 378 (box corners are nearer).
    assert!((b.v_max_px - 240.0 - 525.0 / 3.5).abs() < 25.0, "{b:?}");
    // Hidden behind a wall of boxes, the person is not reported.
    world.boxes.push(SolidBox {
        center: Point3::new(2.0, 0.0, 1.0),
        half_extents: Vector3::new(0.1, 1.0, 1.0),
        yaw_rad: 0.0,
    });
    let scene = world.scene(0.0, Vec::new());
    assert!(camera
        .detect(
            &scene,
            &people,
            &ORIGIN,
            0,
            &mut ChaCha8Rng::seed_from_u64(2)
        )
        .is_empty());
}

#[test]
fn a_run_is_the_same_for_the_same_seed() {
    let robots = [RobotId::new("r1").unwrap(), RobotId::new("r2").unwrap()];
    let config = SimConfig {
        lidar3d: None,
        ..SimConfig::default()
    };
    let run = |seed| {
        let mut sim = Simulator::new(
            SimConfig {
                seed,
                ..config.clone()
            },
            &robots,
            1_000,
        )
        .unwrap();
        let events = sim.advance(500_000_000);
        events
            .iter()
            .filter_map(|e| match e {
                Event::Scan(s) => Some(s.ranges_m.iter().fold(0u64, |h, r| {
                    h.wrapping_mul(31).wrapping_add(u64::from(r.to_bits()))
                })),
                _ => None,
            })
            .collect::<Vec<_>>()
    };
    let a = run(7);
    assert_eq!(a.len(), 2 * 20, "40 Hz for 0.5 s for two robots");
    assert_eq!(a, run(7));
    assert_ne!(a, run(8));
}

#[test]
fn sensors_keep_their_rates_and_stamps() {
    let mut sim = Simulator::new(
        SimConfig::default(),
        &[RobotId::new("r1").unwrap()],
        5_000_000_000,
    )
    .unwrap();
    // Just past 1 s: the 15th camera frame is due at 1.000000005 s.
    let events = sim.advance(1_005_000_000);
    let count = |f: fn(&Event) -> bool| events.iter().filter(|e| f(e)).count();
    assert_eq!(count(|e| matches!(e, Event::Scan(_))), 40);
    // 3D frames: one slice per physics step (200 Hz) from 15 ms on, the last of each revolution
    // marked. Revolutions end 10 ms after the 100 ms marks (the sensors are not synchronised):
    // nine by 1.005 s.
    assert_eq!(count(|e| matches!(e, Event::Cloud(c) if c.last)), 9);
    assert_eq!(count(|e| matches!(e, Event::Cloud(_))), 199);
    assert_eq!(count(|e| matches!(e, Event::Imu(_))), 100);
    assert_eq!(count(|e| matches!(e, Event::Odometry(_))), 50);
    assert_eq!(count(|e| matches!(e, Event::Detections(_))), 15);
    let scan_stamps: Vec<u64> = events
        .iter()
        .filter_map(|e| {
            if let Event::Scan(s) = e {
                Some(s.header.stamp_ns)
            } else {
                None
            }
        })
        .collect();
    assert_eq!(scan_stamps[0], 5_000_000_000 + 25_000_000);
    assert!(scan_stamps.windows(2).all(|w| w[1] - w[0] == 25_000_000));
    // A frame assembled from its slices covers the revolution once, with about one return per
    // ray indoors, and is stamped at its end.
    let mut assembler = CloudAssembler::new(sim.cloud_renderer().unwrap());
    let mut frames = Vec::new();
    let mut next_column = 0;
    for e in &events {
        if let Event::Cloud(c) = e {
            assert_eq!(c.columns.start, next_column, "slices follow each other");
            next_column = if c.last { 0 } else { c.columns.end };
            if let Assembled::Frame(frame) = assembler.add(c) {
                frames.push((c.header.clone(), frame.len()));
            }
        }
    }
    assert_eq!(frames.len(), 9);
    for (k, (header, points)) in frames.iter().enumerate() {
        assert_eq!(header.seq, k as u64);
        assert_eq!(
            header.stamp_ns,
            5_010_000_000 + (k as u64 + 1) * 100_000_000
        );
        assert!(*points > 20_000 && *points <= 28_800, "{points}");
    }
}

#[test]
fn the_robot_drives_the_corridor_and_odometry_drifts() {
    let mut sim = Simulator::new(
        SimConfig {
            lidar3d: None,
            camera: None,
            ..SimConfig::default()
        },
        &[RobotId::new("r1").unwrap()],
        0,
    )
    .unwrap();
    let start = sim.true_pose(0);
    let events = sim.advance(10_000_000_000);
    let end = sim.true_pose(0);
    let driven = ((end.x_m - start.x_m).powi(2) + (end.y_m - start.y_m).powi(2)).sqrt();
    assert!(driven > 7.0, "drove {driven} m in 10 s");
    let last_odom = events
        .iter()
        .rev()
        .find_map(|e| {
            if let Event::Odometry(o) = e {
                Some(o.clone())
            } else {
                None
            }
        })
        .unwrap();
    let odom_driven = (last_odom.x_m.powi(2) + last_odom.y_m.powi(2)).sqrt();
    let drift = (odom_driven - driven).abs();
    assert!(
        drift > 1e-3 && drift < 0.3,
        "odometry drift {drift} m over {driven} m"
    );
}

#[test]
fn where_the_wheels_slip_odometry_goes_further_than_the_robot() {
    let slip = WheelSlipConfig {
        every_m: 3.0,
        length_s: 2.0,
        extra_m: 0.5,
        extra_deg: 10.0,
    };
    let config = SimConfig {
        lidar3d: None,
        camera: None,
        odometry: OdometryConfig {
            slip: Some(slip),
            ..OdometryConfig::default()
        },
        ..SimConfig::default()
    };
    let mut sim = Simulator::new(config, &[RobotId::new("r1").unwrap()], 0).unwrap();
    let (start, mut odometry) = (sim.true_pose(0), None);
    let mut slipping = Vec::new();
    for k in 1..=350u64 {
        for event in sim.advance(k * 20_000_000) {
            if let Event::Odometry(o) = event {
                odometry = Some(o);
            }
        }
        slipping.push(sim.slipping(0));
    }
    // Once, from 3 m driven (about 4 s in) for 2 s; the next comes 3 m after it ends.
    let began = slipping.iter().position(|s| *s).expect("a slip");
    let ended = began + slipping[began..].iter().position(|s| !*s).unwrap();
    assert!((150..300).contains(&began), "began at step {began}");
    assert_eq!(ended - began, 100, "2 s of 20 ms steps");
    assert!(!slipping[ended..].iter().any(|s| *s), "only one in 7 s");
    let end = sim.true_pose(0);
    let driven = (end.x_m - start.x_m).hypot(end.y_m - start.y_m);
    let o = odometry.unwrap();
    let odom_driven = o.x_m.hypot(o.y_m);
    assert!(
        (odom_driven - driven - 0.5).abs() < 0.15,
        "odometry {odom_driven} m against {driven} m driven"
    );
    let turned = o.yaw_rad.to_degrees() - (end.yaw_rad - start.yaw_rad).to_degrees();
    assert!(
        (turned - 10.0).abs() < 2.0,
        "odometry turned {turned} deg more"
    );

    let broken = SimConfig {
        odometry: OdometryConfig {
            slip: Some(WheelSlipConfig {
                every_m: 0.0,
                ..slip
            }),
            ..OdometryConfig::default()
        },
        ..SimConfig::default()
    };
    let error = Simulator::new(broken, &[RobotId::new("r1").unwrap()], 0).unwrap_err();
    assert!(
        error.to_string().contains("odometry.slip.every_m"),
        "{error}"
    );
}

#[test]
fn a_pushed_robot_goes_further_than_its_wheels_and_its_imu_feels_it() {
    let push = PushConfig {
        every_m: 3.0,
        length_s: 1.0,
        distance_m: 0.4,
    };
    let config = SimConfig {
        lidar2d: None,
        lidar3d: None,
        camera: None,
        push: Some(push),
        ..SimConfig::default()
    };
    let mut sim = Simulator::new(config, &[RobotId::new("r1").unwrap()], 0).unwrap();
    let (start, mut odometry) = (sim.true_pose(0), None);
    let (mut pushed, mut felt_mps, mut felt_peak) = (Vec::new(), 0.0_f64, 0.0_f64);
    let mut imu_before = None::<u64>;
    for k in 1..=300u64 {
        for event in sim.advance(k * 20_000_000) {
            match event {
                Event::Odometry(o) => odometry = Some(o),
                // The IMU's forward acceleration integrated while pushed (the drive's own is
                // nothing at its cruising speed).
                Event::Imu(i) if sim.pushed(0) => {
                    let dt = imu_before.map_or(0.0, |b| (i.header.stamp_ns - b) as f64 * 1e-9);
                    felt_mps += i.linear_acceleration_mps2[0] * dt;
                    felt_peak = felt_peak.max(felt_mps);
                    imu_before = Some(i.header.stamp_ns);
                }
                _ => {}
            }
        }
        pushed.push(sim.pushed(0));
    }
    let began = pushed.iter().position(|p| *p).expect("a push");
    let ended = began + pushed[began..].iter().position(|p| !*p).unwrap();
    assert_eq!(ended - began, 50, "1 s of 20 ms steps");
    let end = sim.true_pose(0);
    let driven = (end.x_m - start.x_m).hypot(end.y_m - start.y_m);
    let o = odometry.unwrap();
    let odom_driven = o.x_m.hypot(o.y_m);
    assert!(
        (driven - odom_driven - 0.4).abs() < 0.1,
        "driven {driven} m against odometry's {odom_driven} m"
    );
    // Sped up by 0.8 m/s at the push's middle and slowed down again.
    assert!((felt_peak - 0.8).abs() < 0.1, "{felt_peak} m/s");
    assert!(felt_mps.abs() < 0.1, "{felt_mps} m/s");

    let broken = SimConfig {
        push: Some(PushConfig {
            distance_m: f64::NAN,
            ..push
        }),
        ..SimConfig::default()
    };
    let error = Simulator::new(broken, &[RobotId::new("r1").unwrap()], 0).unwrap_err();
    assert!(error.to_string().contains("push.distance_m"), "{error}");
}

#[test]
fn an_accelerometer_bias_is_added_on_each_axis_and_must_be_a_number() {
    let imu = ImuConfig {
        vibration_sigma_mps2_at_1mps: 0.0,
        accelerometer_sigma_mps2: 0.0,
        accelerometer_bias_mps2: [0.1, -0.2, 0.3],
        gyro_sigma_radps: 0.0,
        ..ImuConfig::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (force, _) = imu.measure(0.5, 1.0, 0.2, &mut rng);
    let expected = [0.6, 0.0, GRAVITY_MPS2 + 0.3];
    for (got, want) in force.iter().zip(expected) {
        assert!((got - want).abs() < 1e-12, "{force:?}");
    }
    let broken = ImuConfig {
        accelerometer_bias_mps2: [0.0, f64::NAN, 0.0],
        ..ImuConfig::default()
    };
    let error = broken.validate().unwrap_err().to_string();
    assert!(error.contains("imu.accelerometer_bias_mps2"), "{error}");
}

#[test]
fn walls_of_the_office_bound_every_ray() {
    let sim = Simulator::new(SimConfig::default(), &[RobotId::new("r1").unwrap()], 0).unwrap();
    let scene = sim.world().scene(0.0, Vec::new());
    for step in 0..72 {
        let a = (step as f64 * 5.0).to_radians();
        let ray = Ray {
            origin: Point3::new(5.0, 6.25, 1.0),
            direction: Vector3::new(a.cos(), a.sin(), 0.0),
        };
        let hit = scene.cast(&ray, 100.0, None).expect("closed building");
        assert!(hit.range_m < 32.0);
        assert_ne!(hit.surface, Surface::Floor);
    }
}

#[test]
fn a_speed_limit_of_zero_brakes_the_robot_to_a_standstill_and_then_it_detours() {
    let robots = [RobotId::new("r1").unwrap()];
    let mut sim = Simulator::new(SimConfig::default(), &robots, 0).unwrap();
    sim.advance(3_000_000_000);
    let moving = sim.true_pose(0);
    assert!(moving.x_m > 4.0, "{moving:?}");
    sim.set_speed_limit(0, 0.0);
    // From about 1 m/s at 1.5 m/s^2: stopped within 0.7 s and 0.4 m.
    sim.advance(4_000_000_000);
    let stopped = sim.true_pose(0);
    assert!(stopped.x_m - moving.x_m < 0.45, "{moving:?} -> {stopped:?}");
    sim.advance(5_000_000_000);
    let still = sim.true_pose(0);
    assert!((still.x_m - stopped.x_m).abs() < 1e-9 && (still.y_m - stopped.y_m).abs() < 1e-9);
    sim.set_speed_limit(0, f64::INFINITY);
    sim.advance(8_000_000_000);
    assert!(
        sim.true_pose(0).x_m > still.x_m + 1.0,
        "drives on once the limit is lifted"
    );
}

#[test]
fn an_assembled_frame_is_motion_compensated_to_the_end_of_its_revolution() {
    // Noise-free returns in the office with nothing that moves but the robot, driving east
    // along the corridor towards the end wall.
    let mut world = crate::world::WorldConfig::office();
    world.people.clear();
    world.boxes.clear();
    let lidar = Lidar3dConfig {
        range_sigma_m: 0.0,
        ..Lidar3dConfig::default()
    };
    let config = SimConfig {
        world,
        lidar2d: None,
        camera: None,
        lidar3d: Some(lidar.clone()),
        ..SimConfig::default()
    };
    let mut sim = Simulator::new(config, &[RobotId::new("r1").unwrap()], 0).unwrap();
    sim.advance(4_000_000_000);
    let mut assembler = CloudAssembler::new(sim.cloud_renderer().unwrap());
    let mut start = None;
    let frame = 'frame: loop {
        for e in sim.advance(sim.time_ns() + 5_000_000) {
            if let Event::Cloud(c) = e {
                if c.columns.start == 0 {
                    start = Some(sim.true_pose(0));
                }
                if let Assembled::Frame(frame) = assembler.add(&c) {
                    let mut points = Vec::new();
                    frame.for_each(|p| points.push(p));
                    break 'frame points;
                }
            }
        }
    };
    let (start, end) = (start.unwrap(), sim.true_pose(0));
    let moved = (end.x_m - start.x_m).hypot(end.y_m - start.y_m);
    assert!(
        moved > 0.05,
        "the robot moved only {moved} m during the revolution"
    );
    // The same revolution cast at once from where it ended, for the wall's true place.
    let mut at_once = Vec::new();
    let scene = sim.world().scene(sim.time_ns() as f64 * 1e-9, Vec::new());
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    lidar.scan_into(&scene, &end, 0, &mut rng, |p| at_once.push(p));
    let (origin, rotation) = lidar.mount.in_world(&end);
    let on_end_wall = |points: &[lidarfleet_proto::sensors::Point]| -> Vec<f64> {
        points
            .iter()
            .map(|p| origin + rotation * Vector3::new(p.x_m.into(), p.y_m.into(), p.z_m.into()))
            .filter(|w| w.x > 29.0 && (5.2..7.3).contains(&w.y) && (0.2..2.2).contains(&w.z))
            .map(|w| w.x)
            .collect()
    };
    let truth = on_end_wall(&at_once);
    let assembled = on_end_wall(&frame);
    assert!(
        truth.len() >= 20 && assembled.len() >= 20,
        "{} {}",
        truth.len(),
        assembled.len()
    );
    let wall_x = truth.iter().sum::<f64>() / truth.len() as f64;
    // Cast at the start of the revolution, uncompensated, the wall would be `moved` further.
    let worst = assembled
        .iter()
        .map(|x| (x - wall_x).abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 0.005,
        "a return is {worst} m off the wall (moved {moved} m)"
    );
}
