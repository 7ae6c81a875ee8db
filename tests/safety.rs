//! Safety in the closed loop: `lidarfleet demo` drives the simulated robot up the office
//! corridor towards the stair going down and back past a box on its route, with the robot's
//! speed capped by its safety process. Against the simulator's ground truth, the robot never
//! enters a hazard, yet it does drive up to them (it is stopped, not parked).

#![allow(clippy::unwrap_used)]

mod common;

use std::time::{Duration, Instant};

use common::{free_port, free_port_range, lidarfleet, metric, scrape, wait_for, Process};
use lidarfleet_bus::{open_session, Metrics, Subscriber, TransportOptions};
use lidarfleet_monitor::localisation::LocalisationCheck;
use lidarfleet_proto::localisation::{LocaliserStatus, Pose2};
use lidarfleet_proto::{topics, RobotId};
use lidarfleet_sim::world::{World, WorldConfig};

/// What the bad-input tests play for a safety process: its robot's preprocess (labelled clouds
/// in shared memory) and odometry, and a subscriber to its states.
struct StandIn {
    endpoint: String,
    session: zenoh::Session,
    metrics: Metrics,
    robot: RobotId,
    states: Subscriber<lidarfleet_proto::safety::SafetyState>,
    node: iceoryx2::prelude::Node<lidarfleet_bus::shm::ShmService>,
    clouds: lidarfleet_bus::shm::CloudPublisher,
    odometry: lidarfleet_bus::Publisher<lidarfleet_proto::sensors::WheelOdometry>,
}

async fn stand_in(robot: &str, node_name: &str) -> StandIn {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let session = open_session(&TransportOptions::peer(&[&endpoint], &[]))
        .await
        .unwrap();
    let metrics = Metrics::new("test", robot);
    let robot = RobotId::new(robot).unwrap();
    let states = Subscriber::declare(&session, &topics::safety_state(&robot), &metrics)
        .await
        .unwrap();
    let node = lidarfleet_bus::shm::open_node(node_name).unwrap();
    let clouds = lidarfleet_bus::shm::CloudPublisher::create(
        &node,
        &lidarfleet_proto::keys::labelled(&robot, "front"),
    )
    .unwrap();
    let odometry =
        lidarfleet_bus::Publisher::declare(&session, &topics::odometry(&robot), &metrics)
            .await
            .unwrap();
    StandIn {
        endpoint,
        session,
        metrics,
        robot,
        states,
        node,
        clouds,
        odometry,
    }
}

/// Point `i` of a push-broom floor line 1.1 m ahead (labelled ground), `z` high.
fn floor_point(i: u16, z: f32) -> lidarfleet_proto::shm::ShmPoint {
    lidarfleet_proto::shm::ShmPoint {
        x_m: 1.1,
        y_m: -0.5 + f32::from(i) * 0.005,
        z_m: z,
        intensity: 50.0,
        ring: 0,
        label: lidarfleet_proto::sensors::PointLabel::Ground as u8,
        reserved: 0,
    }
}

/// How far east the robot got on its first drive up to the stair, and how far west it drove
/// after reaching x = 26 (the route turns back there; a later visit to the stair is not the
/// first approach's furthest point).
fn stair_approach(poses: &[Pose2]) -> (f64, f64) {
    let most_east = |p: &[Pose2]| p.iter().map(|p| p.x_m).fold(f64::MIN, f64::max);
    let Some(arrived) = poses.iter().position(|p| p.x_m > 26.0) else {
        return (most_east(poses), f64::NAN);
    };
    let after = &poses[arrived..];
    let left = after
        .iter()
        .position(|p| p.x_m < 23.0)
        .unwrap_or(after.len());
    let back = after.iter().map(|p| p.x_m).fold(f64::MAX, f64::min);
    (most_east(&poses[..arrived + left]), back)
}

/// Where the robot's footprint at `pose` is over a hazard of `world`, in words.
fn hazard_under(world: &World, pose: &Pose2) -> Option<String> {
    footprint(pose).into_iter().find_map(|p| {
        if !world.has_floor(p[0], p[1]) {
            return Some(format!("over the stair going down at {p:?}"));
        }
        let inside = |b: &lidarfleet_sim::raycast::SolidBox| {
            b.contains(&nalgebra::Point3::new(p[0], p[1], 0.05))
        };
        let index = world.boxes.iter().position(inside)?;
        Some(format!("inside box {index} at {p:?}"))
    })
}

/// The robot's footprint (0.6 x 0.45 m) at `pose`, sampled on a grid.
fn footprint(pose: &Pose2) -> Vec<[f64; 2]> {
    let (s, c) = pose.yaw_rad.sin_cos();
    let mut out = Vec::new();
    for i in 0..=6 {
        for j in 0..=4 {
            let (u, v) = (-0.3 + 0.1 * f64::from(i), -0.225 + 0.1125 * f64::from(j));
            out.push([pose.x_m + c * u - s * v, pose.y_m + s * u + c * v]);
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
// The guard only keeps other process-spawning tests (other threads) out; nothing here awaits it.
#[allow(clippy::await_holding_lock)]
async fn the_robot_stops_before_the_stair_and_the_box_and_never_enters_a_hazard() {
    let _serial = common::serial();
    let port = free_port();
    let base = free_port_range(8);
    let mut demo = Process::start(lidarfleet().args([
        "demo",
        "--robots",
        "1",
        "--no-lidar3d",
        "--duration-s",
        "75",
        "--zenoh-port",
        &port.to_string(),
        "--metrics-base-port",
        &base.to_string(),
    ]));
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let session = loop {
        if let Ok(s) = open_session(&TransportOptions::peer(&[], &[&endpoint])).await {
            break s;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    let metrics = Metrics::new("test", "base");
    let robot = RobotId::new("r1").unwrap();
    let mut truth = Subscriber::declare(&session, &topics::ground_truth(&robot), &metrics)
        .await
        .unwrap();
    let mut states = Subscriber::declare(&session, &topics::safety_state(&robot), &metrics)
        .await
        .unwrap();
    // The decisions as they change, with the first reason of each: what to read when this
    // test fails (one line per change, so that the failure's message stays in view).
    let opened = Instant::now();
    tokio::spawn(async move {
        let mut last = None;
        while let Ok(received) = states.recv().await {
            let s = received.message;
            if last != Some(s.decision) {
                let hazard = s.nearest_hazard.as_ref().map(|h| {
                    (
                        h.kind,
                        h.bounding_box.center_m.map(|c| (c * 100.0).round() / 100.0),
                    )
                });
                println!(
                    "{:.1} s: safety {:?} {:.2} m/s: {} {hazard:?}",
                    opened.elapsed().as_secs_f64(),
                    s.decision,
                    s.speed_limit_mps,
                    s.reason,
                );
                last = Some(s.decision);
            }
        }
    });
    let mut estimates = Subscriber::declare(&session, &topics::pose(&robot), &metrics)
        .await
        .unwrap();
    // The demo's localiser, against the truth, over the whole drive (its stops and detours).
    let mut localisation = LocalisationCheck::new(100.0);
    let world = World::from_config(&WorldConfig::office()).unwrap();
    let (mut poses, started) = (Vec::new(), Instant::now());
    while started.elapsed() < Duration::from_secs(70) && demo.is_running() {
        let now_s = started.elapsed().as_secs_f64();
        let received = tokio::select! {
            received = truth.recv() => received.unwrap().message,
            estimate = estimates.recv() => {
                let e = estimate.unwrap().message;
                localisation.record_estimate(
                    "r1",
                    now_s,
                    e.header.stamp_ns,
                    e.status,
                    e.pose,
                    e.covariance,
                );
                continue;
            }
            _ = tokio::time::sleep(Duration::from_secs(5)) => continue,
        };
        localisation.record_truth("r1", now_s, received.header.stamp_ns, received.pose);
        let pose = received.pose;
        if let Some(why) = hazard_under(&world, &pose) {
            panic!("the robot at {pose:?} is {why}");
        }
        if poses.len() % 250 == 0 {
            println!(
                "t {:.0} s: robot at ({:.2}, {:.2}) heading {:.0} deg",
                started.elapsed().as_secs_f64(),
                pose.x_m,
                pose.y_m,
                pose.yaw_rad.to_degrees()
            );
        }
        poses.push(pose);
    }
    let safety = scrape(base + 4).unwrap_or_default();
    let stops = metric(
        &safety,
        "lidarfleet_safety_decisions_total{decision=\"stop\",cause=\"hazard\"}",
    )
    .unwrap_or(0.0);
    let gos = metric(
        &safety,
        "lidarfleet_safety_decisions_total{decision=\"go\",cause=\"clear\"}",
    )
    .unwrap_or(0.0);
    drop(demo);
    assert!(poses.len() > 1000, "{} ground-truth poses", poses.len());
    // The stair's edge is at x = 27.5 and the route's turn beyond it: the robot came within
    // 1.5 m of it (its base; its front is 0.3 m further) and then turned back.
    let (furthest, back) = stair_approach(&poses);
    assert!(furthest > 26.0, "the robot only got to x = {furthest}");
    assert!(
        back < 23.0,
        "it turned back from the stair (x {furthest} -> {back})"
    );
    // Near the box on the way back (x = 14, y = 6.5), or still on its way there.
    assert!(stops > 0.0 && gos > 0.0, "stops {stops}, gos {gos}");
    println!("furthest x {furthest:.2}, then back to {back:.2}; {stops} stop and {gos} go states");
    let tracked = localisation
        .report(started.elapsed().as_secs_f64())
        .pop()
        .expect("the localiser published");
    println!("localisation: {tracked:?}");
    assert_eq!(tracked.status, LocaliserStatus::Tracking, "{tracked:?}");
    assert!(tracked.compared > 1500, "{tracked:?}");
    let (rmse, worst) = (tracked.rmse_m.unwrap(), tracked.worst_m.unwrap());
    assert!(rmse < 0.05 && worst < 0.3, "{tracked:?}");
    // Its published covariance says about how far off the poses are (measured: a mean NEES of
    // 4.2, 89 % within the 95 % bound, where 3 and 95 % are right; `eval localise-sim` in
    // the same office gave 28 before the covariance was checked against the truth).
    let (nees, within) = (tracked.nees_mean.unwrap(), tracked.nees_within_95.unwrap());
    assert!(nees > 1.0 && nees < 10.0 && within > 0.75, "{tracked:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::await_holding_lock)]
async fn when_the_scans_stop_mid_drive_safety_stops_within_the_stale_limit_plus_one_scan() {
    let _serial = common::serial();
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let session = open_session(&TransportOptions::peer(&[&endpoint], &[]))
        .await
        .unwrap();
    let metrics = Metrics::new("test", "base");
    let robot = RobotId::new("s7").unwrap();
    let mut states = Subscriber::declare(&session, &topics::safety_state(&robot), &metrics)
        .await
        .unwrap();
    let node = |process: &str, extra: &[&str]| {
        let mut command = lidarfleet();
        command
            .args([process, "--robot", "s7", "--connect", &endpoint])
            .args(extra);
        Process::start(&mut command)
    };
    let _sim = node("sim", &["--no-lidar3d", "--no-camera", "--obey-safety"]);
    let preprocess_metrics = free_port();
    let preprocess = node(
        "preprocess",
        &["--metrics-addr", &format!("127.0.0.1:{preprocess_metrics}")],
    );
    let safety_metrics = free_port();
    let _safety = node(
        "safety",
        &["--metrics-addr", &format!("127.0.0.1:{safety_metrics}")],
    );
    // Driving: the path has been clear for 50 states in a row.
    let (started, mut clear) = (Instant::now(), 0);
    while clear < 50 {
        let state = tokio::time::timeout(Duration::from_secs(30), states.recv())
            .await
            .unwrap()
            .unwrap()
            .message;
        clear = if state.decision == lidarfleet_proto::safety::SafetyDecision::Go {
            clear + 1
        } else {
            0
        };
        assert!(
            started.elapsed() < Duration::from_secs(40),
            "never went: {}",
            state.reason
        );
    }
    // The simulator and preprocess share this host: the scans come through shared memory, and
    // each is taken once although Zenoh brings it too. Counted over a second of driving (the
    // first scans can come before the shared-memory subscriber is connected).
    let taken = || {
        let body = scrape(preprocess_metrics).expect("preprocess metrics");
        let count = |channel: &str| {
            metric(
                &body,
                &format!("lidarfleet_scans_taken_total{{channel=\"{channel}\"}}"),
            )
            .unwrap_or(0.0)
        };
        (count("shm"), count("zenoh"))
    };
    let before = taken();
    tokio::time::sleep(Duration::from_secs(1)).await;
    let after = taken();
    let (by_shm, by_zenoh) = (after.0 - before.0, after.1 - before.1);
    // Seen: 36-39 of 40 on a quiet machine, 32 of 40 on one whose host took a fifth of the CPU
    // time (this debug build's shared-memory thread then loses some races to Zenoh's); without
    // shared memory all 40 would come through Zenoh.
    assert!(
        by_shm >= 20.0 && by_shm > 2.0 * by_zenoh,
        "scans taken in a second: {by_shm} through shared memory, {by_zenoh} through Zenoh"
    );
    println!("scans taken in a second: {by_shm} from shared memory, {by_zenoh} from Zenoh");
    // The scan stream stops (preprocess frozen): the state must turn to stop.
    // SAFETY: kill(2) with SIGSTOP on a child we started; no memory involved.
    unsafe { libc::kill(preprocess.pid() as libc::pid_t, libc::SIGSTOP) };
    let frozen = Instant::now();
    let stop = loop {
        let state = tokio::time::timeout(Duration::from_secs(2), states.recv())
            .await
            .unwrap()
            .unwrap()
            .message;
        if state.decision == lidarfleet_proto::safety::SafetyDecision::Stop {
            break state;
        }
        assert!(
            frozen.elapsed() < Duration::from_secs(1),
            "still {:?} after 1 s",
            state.decision
        );
    };
    assert!(
        stop.reason.contains("stale input lidar/front/labelled"),
        "{}",
        stop.reason
    );
    let age = stop
        .input_ages
        .iter()
        .find(|a| a.input == "lidar/front/labelled")
        .unwrap()
        .age_ms
        .unwrap();
    // 100 ms stale limit + one scan period (25 ms at 40 Hz), + one 20 ms output period for the
    // check itself to come round.
    assert!(age <= 145.0, "stopped with the last scan {age} ms old");
    println!(
        "stopped {:?} after the freeze, the last scan {age:.1} ms old",
        frozen.elapsed()
    );
    // The stops are counted against the scans, and the spell of them grows while they last.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let safety_metric =
        |name: &str| metric(&scrape(safety_metrics).expect("safety metrics"), name).unwrap_or(0.0);
    let stale = safety_metric(
        "lidarfleet_safety_input_faults_total{input=\"lidar/front/labelled\",problem=\"stale\"}",
    );
    assert!(stale > 0.0, "no stop counted against the stale scans");
    let failing_for = safety_metric("lidarfleet_safety_input_fault_seconds");
    assert!(
        failing_for >= 1.4,
        "the spell of stops has lasted {failing_for} s, 1.5 s after the stop"
    );
    let long_spells = || {
        safety_metric("lidarfleet_safety_input_fault_spell_seconds_count")
            - safety_metric("lidarfleet_safety_input_fault_spell_seconds_bucket{le=\"1.0\"}")
    };
    let long_before = long_spells();
    // SAFETY: as above, SIGCONT.
    unsafe { libc::kill(preprocess.pid() as libc::pid_t, libc::SIGCONT) };
    let resumed = Instant::now();
    loop {
        let state = tokio::time::timeout(Duration::from_secs(2), states.recv())
            .await
            .unwrap()
            .unwrap()
            .message;
        if state.decision != lidarfleet_proto::safety::SafetyDecision::Stop {
            break;
        }
        assert!(
            resumed.elapsed() < Duration::from_secs(3),
            "did not resume: {}",
            state.reason
        );
    }
    // The spell ended with the first healthy decision, over 1 s long.
    wait_for("the spell of stops to end", Duration::from_secs(2), || {
        (long_spells() == long_before + 1.0).then_some(())
    });
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::await_holding_lock)]
async fn nan_and_empty_clouds_stop_the_robot_are_counted_and_good_clouds_resume() {
    use lidarfleet_proto::safety::SafetyDecision;
    use lidarfleet_proto::sensors::WheelOdometry;
    use lidarfleet_proto::{Frame, Header};

    let _serial = common::serial();
    // This test is the robot's preprocess (labelled clouds in shared memory) and its odometry.
    let StandIn {
        endpoint,
        session: _session,
        metrics: _,
        robot: _,
        mut states,
        node: _node,
        clouds,
        odometry,
    } = stand_in("s8", "safety_bad_input_test").await;
    tokio::spawn(async move {
        let mut seq = 0;
        loop {
            seq += 1;
            let odom = WheelOdometry {
                header: Header::new("s8", "odom", seq, lidarfleet_bus::clock::now_ns()),
                x_m: 0.0,
                y_m: 0.0,
                yaw_rad: 0.0,
                linear_mps: 0.3,
                angular_radps: 0.0,
            };
            if odometry.put(&odom).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    });
    let metrics_port = free_port();
    let _safety = Process::start(lidarfleet().args([
        "safety",
        "--robot",
        "s8",
        "--connect",
        &endpoint,
        "--metrics-addr",
        &format!("127.0.0.1:{metrics_port}"),
    ]));
    #[derive(Clone, Copy)]
    enum Cloud {
        Floor,
        Nan,
        Empty,
    }
    let mut seq = 0u64;
    let mut publish = |kind: Cloud| {
        seq += 1;
        let header = Header::new("s8", "lidar/front", seq, lidarfleet_bus::clock::now_ns());
        clouds
            .publish(&header, Frame::Base, |cloud| {
                let count = match kind {
                    Cloud::Empty => 0,
                    _ => 200,
                };
                for i in 0..count {
                    let z = if matches!(kind, Cloud::Nan) && i == 100 {
                        f32::NAN
                    } else {
                        0.0
                    };
                    let _ = cloud.push(floor_point(i, z));
                }
            })
            .unwrap();
    };
    // Feeds good floor clouds at 40 Hz (with `bad` once at the start) until a state of `want`
    // whose reason contains `reason` arrives; returns it.
    async fn until(
        states: &mut Subscriber<lidarfleet_proto::safety::SafetyState>,
        publish: &mut impl FnMut(Cloud),
        bad: Option<Cloud>,
        want: SafetyDecision,
        reason: &str,
    ) -> lidarfleet_proto::safety::SafetyState {
        if let Some(kind) = bad {
            publish(kind);
        }
        let started = Instant::now();
        loop {
            assert!(
                started.elapsed() < Duration::from_secs(20),
                "no {want:?} ({reason}) state"
            );
            if bad.is_none() || started.elapsed() > Duration::from_millis(150) {
                publish(Cloud::Floor);
            }
            let deadline = tokio::time::sleep(Duration::from_millis(25));
            tokio::pin!(deadline);
            loop {
                tokio::select! {
                    _ = &mut deadline => break,
                    received = states.recv() => {
                        let state = received.unwrap().message;
                        if state.decision == want && state.reason.contains(reason) {
                            return state;
                        }
                    }
                }
            }
        }
    }
    until(&mut states, &mut publish, None, SafetyDecision::Go, "clear").await;
    let stopped = until(
        &mut states,
        &mut publish,
        Some(Cloud::Nan),
        SafetyDecision::Stop,
        "non-finite",
    )
    .await;
    assert!(
        stopped
            .reason
            .contains("unhealthy input lidar/front/labelled"),
        "{}",
        stopped.reason
    );
    until(&mut states, &mut publish, None, SafetyDecision::Go, "clear").await;
    until(
        &mut states,
        &mut publish,
        Some(Cloud::Empty),
        SafetyDecision::Stop,
        "empty cloud",
    )
    .await;
    until(&mut states, &mut publish, None, SafetyDecision::Go, "clear").await;
    let body = scrape(metrics_port).unwrap();
    for reason in ["non_finite", "empty_cloud"] {
        let name = format!("lidarfleet_drops_total{{stream=\"fleet/s8/lidar/front/labelled\",reason=\"{reason}\"}}");
        assert_eq!(metric(&body, &name), Some(1.0), "{name} in\n{body}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::await_holding_lock)]
async fn odometry_that_contradicts_the_localised_pose_stops_the_robot() {
    use lidarfleet_bus::Publisher;
    use lidarfleet_proto::localisation::{LocaliserStatus, PoseEstimate};
    use lidarfleet_proto::safety::SafetyDecision;
    use lidarfleet_proto::sensors::WheelOdometry;
    use lidarfleet_proto::{Frame, Header};

    let _serial = common::serial();
    let StandIn {
        endpoint,
        session,
        metrics,
        robot,
        mut states,
        node: _node,
        clouds,
        odometry,
    } = stand_in("s9", "safety_pose_test").await;
    let poses = Publisher::declare(&session, &topics::pose(&robot), &metrics)
        .await
        .unwrap();
    let _safety = Process::start(lidarfleet().args([
        "safety",
        "--robot",
        "s9",
        "--pose",
        "--connect",
        &endpoint,
    ]));
    // The wheels say 0.5 m/s throughout; the localiser agrees for 3 s, then sees the robot
    // standing still (wheels spinning on the spot).
    let started = Instant::now();
    let (mut seq, mut x, mut stop_reason) = (0u64, 0.0f64, None);
    while started.elapsed() < Duration::from_secs(15) {
        seq += 1;
        let now = lidarfleet_bus::clock::now_ns();
        let moving = started.elapsed() < Duration::from_secs(3);
        if moving {
            x += 0.5 * 0.025;
        }
        clouds
            .publish(
                &Header::new("s9", "lidar/front", seq, now),
                Frame::Base,
                |cloud| {
                    for i in 0..200 {
                        let _ = cloud.push(floor_point(i, 0.0));
                    }
                },
            )
            .unwrap();
        let odom = WheelOdometry {
            header: Header::new("s9", "odom", seq, now),
            x_m: 0.0,
            y_m: 0.0,
            yaw_rad: 0.0,
            linear_mps: 0.5,
            angular_radps: 0.0,
        };
        odometry.put(&odom).await.unwrap();
        let estimate = PoseEstimate {
            header: Header::new("s9", "pose", seq, now),
            frame: Frame::Map,
            pose: Pose2 {
                x_m: x,
                y_m: 0.0,
                yaw_rad: 0.0,
            },
            covariance: [0.0; 9],
            match_quality: 0.9,
            status: LocaliserStatus::Tracking,
        };
        poses.put(&estimate).await.unwrap();
        let deadline = tokio::time::sleep(Duration::from_millis(25));
        tokio::pin!(deadline);
        loop {
            tokio::select! {
                _ = &mut deadline => break,
                received = states.recv() => {
                    let state = received.unwrap().message;
                    assert!(
                        !(moving && started.elapsed() > Duration::from_secs(2) && state.reason.contains("contradicts")),
                        "agreeing speeds flagged: {}", state.reason
                    );
                    if state.decision == SafetyDecision::Stop && state.reason.contains("contradicts the pose") {
                        stop_reason = Some((started.elapsed(), state.reason));
                    }
                }
            }
        }
        if stop_reason.is_some() {
            break;
        }
    }
    let (at, reason) = stop_reason.expect("a stop for odometry contradicting the pose");
    assert!(
        at > Duration::from_secs(3) && at < Duration::from_secs(5),
        "stopped at {at:?}: {reason}"
    );
    println!("stopped {at:?} in: {reason}");
}

/// How one closed-loop drive of the demo's route went.
#[derive(Debug, Default)]
struct Drive {
    poses: Vec<Pose2>,
    /// Each change of decision: (simulated time, decision, reason).
    changes: Vec<(f64, lidarfleet_proto::safety::SafetyDecision, String)>,
    /// The first ground-truth pose that put the robot's footprint over a hazard, and why.
    entered: Option<String>,
}

/// The demo's robot and its safety in one process, in simulated time: the office world with
/// its people `shift_s` further along their walks, the push-broom scans labelled by the
/// preprocessing pipeline, their hazards found, remembered and decided on by the safety core,
/// and the decision's speed limit applied to the drive at once. The same cores as the
/// processes, without the bus: every run is the same, and the people's timing can be chosen.
fn drive_the_office(shift_s: f64, duration_s: f64) -> Drive {
    use lidarfleet_preprocess::pushbroom::{PushBroom, PushBroomConfig};
    use lidarfleet_safety::corridor::Corridor;
    use lidarfleet_safety::decision::{Decider, SafetyConfig, Situation};
    use lidarfleet_safety::hazards::{Detector, HazardParams};
    use lidarfleet_safety::memory::{nearest_in_path, TerrainMemory};
    use lidarfleet_sim::simulator::{Event, SimConfig, Simulator};

    let mut world = WorldConfig::office();
    for person in &mut world.people {
        person.start_m = shift_s * person.speed_mps;
    }
    let config = SimConfig {
        world: world.clone(),
        lidar3d: None,
        camera: None,
        ..SimConfig::default()
    };
    let truth_world = World::from_config(&world).unwrap();
    let mut sim = Simulator::new(config, &[RobotId::new("r1").unwrap()], 0).unwrap();
    let mut pushbroom = PushBroom::new(PushBroomConfig::default()).unwrap();
    let mut detector = Detector::new(HazardParams::default());
    let mut decider = Decider::new(SafetyConfig::default()).unwrap();
    let robot = *decider.config();
    let mut memory = TerrainMemory::default();
    let (mut velocity, mut odometry_pose) = ((0.0, 0.0), None);
    let mut drive = Drive::default();
    let step_ns = 5_000_000;
    while sim.time_ns() < (duration_s * 1e9) as u64 {
        let now_s = sim.time_ns() as f64 / 1e9;
        for event in sim.advance(sim.time_ns() + step_ns) {
            match event {
                Event::Odometry(o) => {
                    velocity = (o.linear_mps, o.angular_radps);
                    odometry_pose = Some(Pose2 {
                        x_m: o.x_m,
                        y_m: o.y_m,
                        yaw_rad: o.yaw_rad,
                    });
                }
                Event::Scan(scan) => {
                    let Some(pose) = odometry_pose else { continue };
                    let corridor = Corridor::new(
                        robot.corridor_half_width_m(),
                        robot.corridor_length_m,
                        velocity.0,
                        velocity.1,
                    );
                    let points = &pushbroom.process(&scan).labelled;
                    let hazards = detector.detect(points, &corridor, robot.front_m);
                    memory.remember(&hazards, &pose, now_s);
                    let recalled = memory.recall(&pose, &corridor, robot.front_m);
                    let nearest = nearest_in_path([(&hazards[..], 0.0)], &recalled);
                    let verdict = decider.decide(
                        &Situation {
                            nearest_in_path_m: nearest.map(|(_, d)| d),
                            speed_mps: velocity.0,
                            input_fault: None,
                        },
                        now_s,
                    );
                    if drive.changes.last().map(|c| c.1) != Some(verdict.decision) {
                        drive
                            .changes
                            .push((now_s, verdict.decision, verdict.reason));
                    }
                    sim.set_speed_limit(0, verdict.speed_limit_mps);
                }
                Event::Truth(truth) => {
                    let pose = truth.pose;
                    let over = hazard_under(&truth_world, &pose);
                    if let (None, Some(why)) = (&drive.entered, over) {
                        drive.entered = Some(format!("at {now_s:.2} s, {pose:?}: {why}"));
                    }
                    drive.poses.push(pose);
                }
                _ => {}
            }
        }
    }
    drive
}

/// Wherever the people are when the robot comes by, it never enters a hazard, it drives up
/// to the stair and turns back from it, and it is stopped on its way (it drives up to the
/// hazards rather than keeping clear of them). The
/// real-time demo test above meets the people at one moment, chosen by how fast the processes
/// start; this one meets them at eight, every run the same.
#[test]
fn in_simulated_time_whenever_the_people_pass_the_robot_never_enters_a_hazard() {
    // Not timed, but two cores busy with it would slow the real-time tests' processes.
    let _serial = common::serial();
    for k in 0..8 {
        let shift_s = 2.5 * f64::from(k);
        let drive = drive_the_office(shift_s, 75.0);
        let story = drive
            .changes
            .iter()
            .map(|(t, d, why)| format!("{t:.2} s {d:?}: {why}"))
            .collect::<Vec<_>>()
            .join("\n");
        assert!(
            drive.entered.is_none(),
            "people {shift_s} s along: {}\n{story}",
            drive.entered.as_deref().unwrap_or_default()
        );
        let (furthest, back) = stair_approach(&drive.poses);
        println!(
            "people {shift_s} s along: furthest x {furthest:.2}, back to {back:.2}, {} changes",
            drive.changes.len()
        );
        assert!(
            furthest > 26.0 && back < 23.0,
            "people {shift_s} s along: furthest x {furthest:.2}, back to {back:.2}\n{story}"
        );
        let stopped = drive
            .changes
            .iter()
            .any(|c| c.1 == lidarfleet_proto::safety::SafetyDecision::Stop);
        assert!(stopped, "people {shift_s} s along: never stopped\n{story}");
    }
}

#[test]
fn the_first_approach_to_the_stair_is_measured_not_a_later_one() {
    let at = |x_m| Pose2 {
        x_m,
        y_m: 6.0,
        yaw_rad: 0.0,
    };
    // Up to the stair, back to the box, and up to the stair again a little further.
    let poses: Vec<Pose2> = [20.0, 26.5, 26.88, 24.0, 17.5, 22.0, 26.9].map(at).to_vec();
    assert_eq!(stair_approach(&poses), (26.88, 17.5));
    let (furthest, back) = stair_approach(&[20.0, 25.0].map(at));
    assert_eq!(furthest, 25.0);
    assert!(back.is_nan());
}
