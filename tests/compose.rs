//! The Compose deployment end to end (issue 7): two robots and a base station from
//! `compose.yaml`, checked through Prometheus's HTTP API and, for a crash and a router restart,
//! through the router (published on the host's loopback). Needs a Docker engine and the images
//! (`bash deploy/build-image.sh`); `.ci/run` builds them and sets `LIDARFLEET_COMPOSE=1` where
//! an engine answers. Without it the test says why and passes.
#![allow(clippy::unwrap_used)]

mod common;

use std::process::Command;
use std::time::{Duration, Instant};

fn compose() -> Option<Command> {
    for (program, first) in [("docker", Some("compose")), ("docker-compose", None)] {
        let mut probe = Command::new(program);
        probe.args(first).arg("version");
        if probe.output().is_ok_and(|o| o.status.success()) {
            let mut command = Command::new(program);
            command.args(first);
            command.current_dir(env!("CARGO_MANIFEST_DIR"));
            command.args(["--project-name", "lidarfleet-test"]);
            return Some(command);
        }
    }
    None
}

/// A Prometheus instant query's result: (labels, value) pairs.
fn query(expression: &str) -> Vec<(serde_json::Value, f64)> {
    let output = Command::new("curl")
        .args([
            "-s",
            "--max-time",
            "5",
            "http://127.0.0.1:9090/api/v1/query",
        ])
        .args(["--data-urlencode", &format!("query={expression}")])
        .output();
    let Ok(output) = output else {
        return Vec::new();
    };
    let Ok(body) = serde_json::from_slice::<serde_json::Value>(&output.stdout) else {
        return Vec::new();
    };
    body["data"]["result"]
        .as_array()
        .map(|results| {
            results
                .iter()
                .map(|r| {
                    let value = r["value"][1].as_str().and_then(|v| v.parse().ok());
                    (r["metric"].clone(), value.unwrap_or(f64::NAN))
                })
                .collect()
        })
        .unwrap_or_default()
}

/// A field of a Compose service's container, by `docker inspect` format (`{{.State.Pid}}`: the
/// host PID of its process; `{{.RestartCount}}`: how often Docker restarted it).
fn inspect(service: &str, format: &str) -> String {
    let mut ps = compose().expect("compose runs");
    let id = ps
        .args(["ps", "-q", service])
        .output()
        .expect("compose ps runs");
    let id = String::from_utf8_lossy(&id.stdout).trim().to_string();
    let field = Command::new("docker")
        .args(["inspect", "-f", format, &id])
        .output()
        .expect("docker inspect runs");
    String::from_utf8_lossy(&field.stdout).trim().to_string()
}

/// Crash: `kill -9` r1's preprocess (its process, as a crash would, not through Docker, whose
/// own kill counts as a deliberate stop). r1's safety must stop within its stale-input limit,
/// Docker must restart the container by its restart policy, and safety must return to driving
/// (no stale shared memory in the way).
fn a_crashed_preprocess_stops_the_robot_until_it_is_restarted() {
    use lidarfleet_bus::{Metrics, Subscriber};
    use lidarfleet_proto::safety::SafetyDecision;
    use lidarfleet_proto::{topics, RobotId};

    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let session = router_client().await;
        let metrics = Metrics::new("test", "compose");
        let robot = RobotId::new("r1").unwrap();
        let mut states = Subscriber::declare(&session, &topics::safety_state(&robot), &metrics)
            .await
            .unwrap();
        // The robot is driving: a state that is not a stop.
        let started = Instant::now();
        loop {
            let state: lidarfleet_proto::safety::SafetyState = next_state(&mut states).await;
            if state.decision != SafetyDecision::Stop {
                break;
            }
            assert!(
                started.elapsed() < Duration::from_secs(120),
                "r1 never drove: {}",
                state.reason
            );
        }
        let restarts = || -> u32 {
            inspect("r1-preprocess", "{{.RestartCount}}")
                .parse()
                .unwrap_or(0)
        };
        let before = restarts();
        let pid = inspect("r1-preprocess", "{{.State.Pid}}");
        assert!(Command::new("kill")
            .args(["-9", &pid])
            .status()
            .unwrap()
            .success());
        let killed = Instant::now();
        // Only states decided after the kill count (the subscriber may hold older ones).
        let killed_ns = lidarfleet_bus::clock::now_ns();
        let stopped = loop {
            let state: lidarfleet_proto::safety::SafetyState = next_state(&mut states).await;
            if state.header.stamp_ns < killed_ns {
                continue;
            }
            if state.decision == SafetyDecision::Stop && state.reason.contains("stale") {
                break killed.elapsed();
            }
            assert!(killed.elapsed() < Duration::from_secs(5), "r1 did not stop");
        };
        println!(
            "r1's safety stopped {:.0} ms after its preprocess was killed",
            stopped.as_secs_f64() * 1e3
        );
        // Stale limit 100 ms for scans, 200 ms for clouds, plus one 20 ms tick and the trip
        // through the router to this test.
        assert!(
            stopped < Duration::from_millis(600),
            "stopped after {stopped:?}"
        );
        let resumed = loop {
            let state: lidarfleet_proto::safety::SafetyState = next_state(&mut states).await;
            if state.decision != SafetyDecision::Stop {
                break killed.elapsed();
            }
            assert!(
                killed.elapsed() < Duration::from_secs(60),
                "r1 still stopped 60 s after the crash: {}",
                state.reason
            );
        };
        println!(
            "r1 drove again {:.1} s after the crash",
            resumed.as_secs_f64()
        );
        assert!(restarts() > before, "Docker did not restart r1-preprocess");
    });
}

/// A client of the router on the host's loopback, as an operator's tool on the base would be:
/// it holds the base station's identity.
async fn router_client() -> zenoh::Session {
    client_of_router(Some("base")).await
}

/// A client of the router holding `identity`, tried again each second for up to 30 s: on a
/// loaded host the TLS handshake can outlast zenoh's time to open a session (a CI run once
/// failed so, with the scans' latency at 0.7 s), and an operator's tool would try again.
async fn client_of_router(identity: Option<&str>) -> zenoh::Session {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        match lidarfleet_bus::open_session(&client_options(identity)).await {
            Ok(session) => return session,
            Err(e) if Instant::now() < deadline => {
                eprintln!("opening a session with the router as {identity:?}, again: {e}");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
            Err(e) => panic!("no session with the router as {identity:?} in 30 s: {e}"),
        }
    }
}

/// Options of a client of the router on the host's loopback holding `identity` (a folder of
/// deploy/certs, as `lidarfleet certs` made it for build-image.sh), or no certificate.
fn client_options(identity: Option<&str>) -> lidarfleet_bus::TransportOptions {
    lidarfleet_bus::TransportOptions {
        mode: lidarfleet_bus::Mode::Client,
        // `localhost` is one of the names on the router's certificate.
        connect: vec!["tls/localhost:7447".into()],
        tls_dir: identity.map(|name| {
            std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("deploy/certs")
                .join(name)
        }),
        ..Default::default()
    }
}

/// Security: the router refuses a client without a certificate, and one with plain TCP; a
/// client holding r2's certificate cannot publish under `fleet/r1/**` (the base station
/// receives nothing from it, though it does receive r2's own keys).
fn the_router_refuses_strangers_and_impersonators() {
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let mut plain = client_options(None);
        plain.connect = vec!["tcp/127.0.0.1:7447".into()];
        assert!(
            lidarfleet_bus::open_session(&plain).await.is_err(),
            "plain TCP reached the router"
        );
        let mut anonymous = client_options(None).to_config().unwrap();
        let ca = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/certs/base/ca.pem");
        anonymous
            .insert_json5(
                "transport/link/tls/root_ca_certificate",
                &format!("{:?}", ca.display().to_string()),
            )
            .unwrap();
        assert!(
            zenoh::open(anonymous).await.is_err(),
            "a client without a certificate reached the router"
        );

        let base = router_client().await;
        let r2 = client_of_router(Some("r2")).await;
        common::assert_r2_cannot_speak_for_r1(&base, &r2).await;
    });
}

async fn next_state(
    states: &mut lidarfleet_bus::Subscriber<lidarfleet_proto::safety::SafetyState>,
) -> lidarfleet_proto::safety::SafetyState {
    tokio::time::timeout(Duration::from_secs(10), states.recv())
        .await
        .expect("no safety state for 10 s")
        .unwrap()
        .message
}

/// Stops the deployment however the test ends; on a failure, first prints the end of every
/// container's log (what a CI run leaves to go on).
struct Down;

impl Drop for Down {
    fn drop(&mut self) {
        if std::thread::panicking() {
            if let Some(mut c) = compose() {
                let _ = c.args(["logs", "--no-color", "--tail", "40"]).status();
            }
        }
        if let Some(mut c) = compose() {
            let _ = c.args(["down", "-v", "--remove-orphans"]).output();
        }
    }
}

#[test]
fn the_fleet_runs_is_scraped_and_recovers_from_a_crash_and_a_router_restart() {
    if std::env::var("LIDARFLEET_COMPOSE").as_deref() != Ok("1") {
        println!("skipped: LIDARFLEET_COMPOSE=1 is not set (.ci/run sets it where Docker runs)");
        return;
    }
    // Compose would bind-mount empty folders in their place, and every robot would restart
    // without its identity: say what is missing instead.
    let certs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/certs");
    assert!(
        certs.join("router/cert.pem").is_file(),
        "no fleet certificates in {}: run `bash deploy/build-image.sh` in this checkout first",
        certs.display()
    );
    let mut up = compose().expect("neither `docker compose` nor `docker-compose` runs");
    let _down = Down;
    let status = up.args(["up", "-d"]).status().unwrap();
    assert!(status.success(), "compose up failed");
    // Every process's /metrics scraped: 2 base processes and 4 per robot.
    let started = Instant::now();
    let mut targets = Vec::new();
    while started.elapsed() < Duration::from_secs(180) {
        targets = query("up == 1");
        if targets.len() == 10 {
            break;
        }
        std::thread::sleep(Duration::from_secs(3));
    }
    assert_eq!(targets.len(), 10, "targets up: {targets:?}");
    // Latency histograms from every process that receives messages (the router only forwards).
    let mut with_latency = Vec::new();
    while started.elapsed() < Duration::from_secs(240) {
        with_latency = query("count by (instance) (lidarfleet_latency_seconds_bucket)");
        if with_latency.len() == 9 {
            break;
        }
        std::thread::sleep(Duration::from_secs(3));
    }
    assert_eq!(with_latency.len(), 9, "{with_latency:?}");
    // Each robot's safety state is made on the robot (its safety process is one of the robot's
    // containers) and reaches the base station's monitor through the router.
    for robot in ["r1", "r2"] {
        let made = query(&format!(
            "lidarfleet_messages_out_total{{host=\"{robot}\", stream=\"fleet/{robot}/safety/state\"}}"
        ));
        assert!(
            made.iter().any(|(_, v)| *v > 0.0),
            "{robot}'s safety state is not published on the robot: {made:?}"
        );
        let mut received = Vec::new();
        while started.elapsed() < Duration::from_secs(240) {
            received = query(&format!(
                "lidarfleet_messages_in_total{{job=\"base\", stream=\"fleet/{robot}/safety/state\"}}"
            ));
            if received.iter().any(|(_, v)| *v > 0.0) {
                break;
            }
            std::thread::sleep(Duration::from_secs(3));
        }
        assert!(
            received.iter().any(|(_, v)| *v > 0.0),
            "the base did not receive {robot}'s safety state: {received:?}"
        );
    }
    end_to_end_latency_from_both_robots_to_the_base();
    the_router_refuses_strangers_and_impersonators();
    // r1 localises itself; r2's localiser runs on the base station (compose.yaml).
    an_operator_on_the_base_tells_a_robot_where_it_is("r1", "r1");
    an_operator_on_the_base_tells_a_robot_where_it_is("r2", "base");
    both_localisers_check_the_wheels_against_the_imu();
    a_crashed_preprocess_stops_the_robot_until_it_is_restarted();
    every_process_reconnects_after_the_router_restarts();
    a_robot_cut_off_for_30_s_stays_safe_and_its_lossless_stream_arrives_complete();
    a_robot_localised_on_the_base_is_tracked_again_after_its_link_is_cut();
    // And after the crash, the router's restart and the cuts.
    both_localisers_check_the_wheels_against_the_imu();
}

/// Figures (docs/BENCHMARKS.md): from acquisition on a robot to receipt by a base-station
/// client, through the robot's TLS link and the router, for each robot's scans (40 Hz, 1081
/// beams) and safety states (50 Hz), over 10 s. The containers share the host's clock.
fn end_to_end_latency_from_both_robots_to_the_base() {
    use lidarfleet_bus::{Metrics, Subscriber};
    use lidarfleet_proto::safety::SafetyState;
    use lidarfleet_proto::sensors::LaserScan;

    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let session = router_client().await;
        let metrics = Metrics::new("test", "compose");
        let mut scans: Subscriber<LaserScan> =
            Subscriber::declare_key(&session, "fleet/*/lidar/front/scan", &metrics)
                .await
                .unwrap();
        let mut states: Subscriber<SafetyState> =
            Subscriber::declare_key(&session, "fleet/*/safety/state", &metrics)
                .await
                .unwrap();
        let mut latencies: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
        let end = tokio::time::Instant::now() + Duration::from_secs(10);
        loop {
            let (key, latency) = tokio::select! {
                r = scans.recv() => { let r = r.unwrap(); (r.key, r.latency_s) }
                r = states.recv() => { let r = r.unwrap(); (r.key, r.latency_s) }
                _ = tokio::time::sleep_until(end) => break,
            };
            latencies.entry(key).or_default().push(latency * 1e3);
        }
        for (key, ms) in &mut latencies {
            ms.sort_by(f64::total_cmp);
            let at = |q: f64| ms[((ms.len() - 1) as f64 * q).round() as usize];
            println!(
                "latency robot -> base, {key}: {} messages, p50 {:.2} ms, p99 {:.2} ms",
                ms.len(),
                at(0.5),
                at(0.99)
            );
        }
        for robot in ["r1", "r2"] {
            for stream in ["lidar/front/scan", "safety/state"] {
                let key = format!("fleet/{robot}/{stream}");
                assert!(
                    latencies.get(&key).is_some_and(|v| v.len() > 100),
                    "too little of {key} at the base in 10 s: {:?}",
                    latencies.get(&key).map(Vec::len)
                );
            }
        }
    });
}

/// An operator's tool on the base station (its identity, through the router) tells `robot`'s
/// localiser, which runs on `host`, where the robot is, as `lidarfleet set-pose` does: the
/// localiser, which may still be searching (the robots start with no pose), tracks from it at
/// once, and counts it. Figures (docs/BENCHMARKS.md): the poses' latency from the scan's
/// acquisition to a router client, which is where the robot's own processes get them too.
fn an_operator_on_the_base_tells_a_robot_where_it_is(robot: &str, host: &str) {
    use lidarfleet_proto::localisation::LocaliserStatus;

    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let session = router_client().await;
        let told_at_ns = tell_where_it_is(&session, robot).await;
        // The poses of scans taken from 0.5 s after.
        let from_ns = told_at_ns + 500_000_000;
        let judged = poses_against_truth(&session, robot, from_ns, Duration::from_secs(10)).await;
        let tracked: Vec<(LocaliserStatus, f64)> =
            judged.iter().map(|p| (p.status, p.off_m)).collect();
        let mut latency_ms: Vec<f64> = judged.iter().map(|p| p.latency_ms).collect();
        latency_ms.sort_by(f64::total_cmp);
        let at = |q: f64| latency_ms[((latency_ms.len() - 1) as f64 * q).round() as usize];
        println!(
            "told {robot} (localised on {host}) where it is: then {} poses, the first {:?}; \
             latency from the scan's acquisition to a router client p50 {:.2} ms, p99 {:.2} ms",
            tracked.len(),
            &tracked[..tracked.len().min(3)],
            at(0.5),
            at(0.99)
        );
        assert!(
            tracked.len() > 50,
            "{} poses from {robot} after telling it",
            tracked.len()
        );
        // Tracking from it (a scan now and then not matched says Degraded), never searching.
        let matched: Vec<f64> = tracked
            .iter()
            .filter(|(s, _)| *s == LocaliserStatus::Tracking)
            .map(|(_, e)| *e)
            .collect();
        assert!(
            10 * matched.len() >= 9 * tracked.len()
                && tracked.iter().all(|(s, _)| matches!(
                    s,
                    LocaliserStatus::Tracking | LocaliserStatus::Degraded
                ))
                && matched.iter().all(|e| *e < 0.3),
            "{tracked:?}"
        );
    });
    // The localiser is where the deployment puts it, and counted the pose (Prometheus's
    // instance is the process; only process_info says which robot it serves).
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let taken = query(&format!(
            "lidarfleet_localise_initial_poses_total and on (instance) \
             lidarfleet_process_info{{process=\"localise\", robot=\"{robot}\", host=\"{host}\"}}"
        ));
        if taken.iter().any(|(_, v)| *v == 1.0) {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "{robot}'s localiser on {host} did not count it: {taken:?}"
        );
        std::thread::sleep(Duration::from_secs(3));
    }
}

/// Each localiser hears its robot's IMU (r2's through the router, on the base), to check the
/// wheels with; the simulated wheels do not slip here, so a slip told is printed.
fn both_localisers_check_the_wheels_against_the_imu() {
    for robot in ["r1", "r2"] {
        let localiser = format!(
            "and on (instance) lidarfleet_process_info{{process=\"localise\", robot=\"{robot}\"}}"
        );
        let heard = query(&format!(
            "lidarfleet_messages_in_total{{stream=\"fleet/{robot}/imu\"}} {localiser}"
        ));
        let slips = query(&format!(
            "lidarfleet_localise_wheel_slips_total {localiser}"
        ));
        let values = |v: &[(serde_json::Value, f64)]| v.iter().map(|(_, v)| *v).collect::<Vec<_>>();
        println!(
            "{robot}'s localiser: IMU readings {:?}, wheel slips told {:?}",
            values(&heard),
            values(&slips)
        );
        assert!(
            heard.iter().any(|(_, v)| *v > 100.0),
            "{robot}'s localiser hears no IMU: {heard:?}"
        );
    }
}

/// Tells `robot`'s localiser, once it subscribes, a pose 0.14 m and 3 deg from the truth
/// (known to 0.2 m and 5 deg), as `lidarfleet set-pose` does; the truth's stamp.
async fn tell_where_it_is(session: &zenoh::Session, robot: &str) -> u64 {
    use lidarfleet_bus::{Metrics, Publisher, Subscriber};
    use lidarfleet_proto::localisation::{InitialPose, Pose2};
    use lidarfleet_proto::sim::GroundTruthPose;
    use lidarfleet_proto::{topics, Frame, Header, RobotId};

    let metrics = Metrics::new("test", "compose");
    let id = RobotId::new(robot).unwrap();
    let tell = Publisher::declare(session, &topics::initial_pose(&id), &metrics)
        .await
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while !tell.has_subscribers().await {
        assert!(
            Instant::now() < deadline,
            "{robot}'s localiser never subscribed"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // Subscribed only now: what queued while waiting would be seconds old (a CI run told r1 a
    // pose 1 m behind it so).
    let mut truths: Subscriber<GroundTruthPose> =
        Subscriber::declare(session, &topics::ground_truth(&id), &metrics)
            .await
            .unwrap();
    let truth = truths.recv().await.unwrap().message;
    tell.put(&InitialPose {
        header: Header::new("base", "compose-test".to_string(), 1, truth.header.stamp_ns),
        frame: Frame::Map,
        pose: Pose2 {
            x_m: truth.pose.x_m + 0.1,
            y_m: truth.pose.y_m - 0.1,
            yaw_rad: truth.pose.yaw_rad + 3f64.to_radians(),
        },
        sigma: [0.2, 0.2, 5f64.to_radians()],
    })
    .await
    .unwrap();
    truth.header.stamp_ns
}

/// `GET /metrics` of a process of the robot whose simulator container is `sim_service`, from
/// inside the robot's network namespace (so it works while the robot is cut off).
fn scrape_on_robot(sim_service: &str, port: u16) -> String {
    let pid = inspect(sim_service, "{{.State.Pid}}");
    let output = Command::new("nsenter")
        .args(["-t", &pid, "-n", "curl", "-s", "--max-time", "5"])
        .arg(format!("http://127.0.0.1:{port}/metrics"))
        .output()
        .expect("nsenter runs");
    String::from_utf8_lossy(&output.stdout).into_owned()
}

/// What r1's safety process has counted so far.
#[derive(Debug, Clone)]
struct SafetyCounts {
    at: Instant,
    states: f64,
    hazard_lists: f64,
    hazard_decisions: f64,
    input_decisions: f64,
    /// Spells of stops for failing inputs that have ended, and those of them over 1 s.
    spells: f64,
    spells_over_1_s: f64,
    /// How long the current spell has lasted (0 while the inputs are healthy).
    failing_for_s: f64,
    /// Stops for failing inputs, by `{input=..,problem=..}`.
    faults: Vec<(String, f64)>,
}

impl SafetyCounts {
    fn of_r1() -> Self {
        let body = scrape_on_robot("r1-sim", 9103);
        let value = |name: &str| common::metric(&body, name).unwrap_or(0.0);
        let decisions = |decision: &str, cause: &str| {
            value(&format!(
                "lidarfleet_safety_decisions_total{{decision=\"{decision}\",cause=\"{cause}\"}}"
            ))
        };
        Self {
            at: Instant::now(),
            states: value("lidarfleet_messages_out_total{stream=\"fleet/r1/safety/state\"}"),
            hazard_lists: value(
                "lidarfleet_messages_out_total{stream=\"fleet/r1/safety/hazards\"}",
            ),
            hazard_decisions: decisions("stop", "hazard") + decisions("slow", "hazard"),
            input_decisions: decisions("stop", "input"),
            spells: value("lidarfleet_safety_input_fault_spell_seconds_count"),
            spells_over_1_s: value("lidarfleet_safety_input_fault_spell_seconds_count")
                - value("lidarfleet_safety_input_fault_spell_seconds_bucket{le=\"1.0\"}"),
            failing_for_s: value("lidarfleet_safety_input_fault_seconds"),
            faults: body
                .lines()
                .filter_map(|line| {
                    let (labels, count) = line
                        .strip_prefix("lidarfleet_safety_input_faults_total")?
                        .rsplit_once(' ')?;
                    Some((labels.to_string(), count.parse().ok()?))
                })
                .collect(),
        }
    }

    /// Stops for failing inputs since `before`, by input and problem, in words.
    fn faults_since(&self, before: &Self) -> String {
        let earlier = |labels: &str| {
            before
                .faults
                .iter()
                .find(|(l, _)| l == labels)
                .map_or(0.0, |(_, n)| *n)
        };
        let mut words: Vec<String> = self
            .faults
            .iter()
            .map(|(labels, n)| (labels, n - earlier(labels)))
            .filter(|(_, n)| *n > 0.0)
            .map(|(labels, n)| format!("{n} {labels}"))
            .collect();
        if words.is_empty() {
            words.push("none".into());
        }
        words.join(", ")
    }
}

/// Samples, every 100 ms, where the threads of the main process of each of `services` sleep in
/// the kernel (`/proc/<pid>/task/*/wchan`), and gives the spells of 0.5 s or more outside the
/// runtimes' own waits (`epoll`, futexes) and timers' sleeps as "service/thread in wchan from a
/// to b s" (from `from`). Before Zenoh's linger was set to 0 (`.cargo/config.toml`), the
/// router's two receiving threads slept in `wait_woken` (a socket's close waiting out its
/// linger) from the end of r1's leases to the end of its cut.
struct ThreadSleeps;

impl ThreadSleeps {
    fn watch(
        services: &[&str],
        from: Instant,
        duration: Duration,
    ) -> std::thread::JoinHandle<String> {
        let pids: Vec<(String, String)> = services
            .iter()
            .map(|service| (service.to_string(), inspect(service, "{{.State.Pid}}")))
            .collect();
        std::thread::spawn(move || {
            // (service, thread, wchan), and when first and last seen so.
            type Sleeping = (String, String, String);
            let mut spells: Vec<(Sleeping, (f64, f64))> = Vec::new();
            while from.elapsed() < duration {
                let at = from.elapsed().as_secs_f64();
                for (service, pid) in &pids {
                    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
                        continue;
                    };
                    for task in tasks.flatten() {
                        let read = |name: &str| {
                            std::fs::read_to_string(task.path().join(name))
                                .unwrap_or_default()
                                .trim()
                                .to_string()
                        };
                        let wchan = read("wchan");
                        if wchan.is_empty()
                            || wchan == "0"
                            || wchan.contains("epoll")
                            || wchan.contains("futex")
                            || wchan.contains("nanosleep")
                        {
                            continue;
                        }
                        let key = (service.clone(), read("comm"), wchan);
                        match spells
                            .iter_mut()
                            .rev()
                            .find(|(k, (_, last))| *k == key && at - *last < 0.35)
                        {
                            Some((_, (_, last))) => *last = at,
                            None => spells.push((key, (at, at))),
                        }
                    }
                }
                std::thread::sleep(Duration::from_millis(100));
            }
            let said: Vec<String> = spells
                .iter()
                .filter(|(_, (first, last))| last - first >= 0.5)
                .map(|((service, thread, wchan), (first, last))| {
                    format!("{service}/{thread} in {wchan} from {first:.1} to {last:.1} s")
                })
                .collect();
            if said.is_empty() {
                "none for 0.5 s or more".into()
            } else {
                said.join(", ")
            }
        })
    }
}

/// Link cut: r1's simulator container (whose network namespace the robot's processes share)
/// leaves its network for 30 s. On the robot, safety goes on at its full rate on local inputs
/// and still decides on hazards; after reconnection the base station hears r1 again within 5 s,
/// and receives every hazard list r1 made meanwhile (lossless: sequence numbers contiguous).
fn a_robot_cut_off_for_30_s_stays_safe_and_its_lossless_stream_arrives_complete() {
    use lidarfleet_bus::{LosslessSubscriber, Metrics, Subscriber};
    use lidarfleet_proto::safety::{HazardList, SafetyState};

    let (id, network) = container_and_network("r1-sim");
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let session = router_client().await;
        let metrics = Metrics::new("test", "compose");
        let mut hazards: LosslessSubscriber<HazardList> = LosslessSubscriber::declare_with_queue(
            &session,
            "fleet/r1/safety/hazards",
            4096,
            &metrics,
        )
        .await
        .unwrap();
        let mut states: Subscriber<SafetyState> =
            Subscriber::declare_key(&session, "fleet/r1/safety/state", &metrics)
                .await
                .unwrap();
        let mut seqs = Vec::new();
        while seqs.len() < 20 {
            seqs.push(next_hazards(&mut hazards).await);
        }

        // r2, on its own network, must not notice r1's cut: when its odometry reaches this
        // client, and where the router's and r2's simulator's threads sleep meanwhile (a
        // runtime thread asleep in the kernel, not in its poll, holds its runtime's other tasks
        // up).
        let r2 = lidarfleet_proto::RobotId::new("r2").unwrap();
        let r2_odometry = common::arrivals(&session, &lidarfleet_proto::keys::odometry(&r2)).await;
        let cut = Instant::now();
        let sleeps = ThreadSleeps::watch(&["router", "r2-sim"], cut, Duration::from_secs(30));
        let before = SafetyCounts::of_r1();
        let cut_at_ns = lidarfleet_bus::clock::now_ns();
        link("r1-sim", &id, &network, false);
        tokio::time::sleep(Duration::from_secs(30)).await;
        let during = SafetyCounts::of_r1();
        link("r1-sim", &id, &network, true);
        let reconnected = Instant::now();
        let gap = common::Gap::in_arrivals(&r2_odometry.lock().unwrap(), cut, reconnected);
        println!(
            "r2's odometry at the base during r1's cut: longest gap {:.2} s, ending {:.1} s \
             into the cut; threads asleep outside their poll: {}",
            gap.longest.as_secs_f64(),
            gap.ending.as_secs_f64(),
            sleeps.join().unwrap()
        );
        // (11 s, before the linger was set to 0: r2's localiser on the base gave up on it.)
        assert!(
            gap.longest < Duration::from_millis(1500),
            "r2's odometry stopped reaching the base for {:.1} s during r1's cut",
            gap.longest.as_secs_f64()
        );

        let seconds = during.at.duration_since(before.at).as_secs_f64();
        let rate = (during.states - before.states) / seconds;
        let lists = during.hazard_lists - before.hazard_lists;
        let hazard_decisions = during.hazard_decisions - before.hazard_decisions;
        println!(
            "cut off {seconds:.1} s (from {:.1} s of Unix time, as the containers' logs are \
             stamped): r1 published {rate:.1} safety states/s, {lists} hazard lists, \
             {hazard_decisions} stop/slow decisions for hazards, {} for inputs",
            cut_at_ns as f64 * 1e-9,
            during.input_decisions - before.input_decisions
        );
        assert!(
            rate > 45.0,
            "safety states at {rate:.1}/s while cut off (50 expected)"
        );
        assert!(
            lists > 10.0 * seconds * 0.8,
            "{lists} hazard lists in {seconds:.0} s"
        );
        // Its inputs are all on the robot: a stale one is a late frame (which the robot answers
        // with a stop, as it should), and a spell of such stops ends with the next frame. An
        // input that came over the cut network would be missing from the cut on: one spell as
        // long as the cut. How many stops late frames make is the machine's, not the network's
        // (1.7 % and 6 % of decisions on two machines here whose hosts freeze a virtual CPU
        // for up to 150 ms at a time), so spells are what is checked, and stops only as far as
        // no input was missing most of the time.
        let input_stops = during.input_decisions - before.input_decisions;
        let decisions = during.states - before.states;
        let spells = during.spells - before.spells;
        let long_spells = during.spells_over_1_s - before.spells_over_1_s;
        println!(
            "while cut off, {input_stops} of {decisions} decisions stopped for a failing input \
             ({}), in {spells} ended spells, {long_spells} of them over 1 s, and one {:.2} s long \
             going on",
            during.faults_since(&before),
            during.failing_for_s
        );
        assert!(
            long_spells == 0.0 && during.failing_for_s <= 1.0,
            "an input was missing for over 1 s while only the network was gone"
        );
        assert!(
            input_stops <= 0.25 * decisions,
            "{input_stops} of {decisions} decisions stopped for a failing input while only the network was gone"
        );
        assert!(hazard_decisions > 0.0, "r1 met no hazard while cut off");

        // The base hears r1 again (states queued from before the cut do not count).
        let first = loop {
            let remaining = Duration::from_secs(5).saturating_sub(reconnected.elapsed());
            match tokio::time::timeout(remaining, states.recv()).await {
                Ok(Ok(state)) if state.message.header.stamp_ns > cut_at_ns => {
                    break reconnected.elapsed()
                }
                Ok(Ok(_)) => {}
                Ok(Err(e)) => panic!("{e}"),
                Err(_) => panic!("no safety state from r1 within 5 s of reconnection"),
            }
        };
        println!(
            "r1's safety state at the base {:.1} s after reconnection",
            first.as_secs_f64()
        );

        // Every hazard list, the cut's included, in order.
        let last_before = *seqs.last().unwrap();
        let wanted = last_before + lists as u64 + 20;
        while *seqs.last().unwrap() < wanted {
            seqs.push(next_hazards(&mut hazards).await);
        }
        let gaps: Vec<_> = seqs.windows(2).filter(|w| w[1] != w[0] + 1).collect();
        assert!(
            gaps.is_empty(),
            "hazard lists missing or repeated: {gaps:?}"
        );
        let text = metrics.render();
        let recovered = common::metric(
            &text,
            "lidarfleet_recovered_total{stream=\"fleet/r1/safety/hazards\"}",
        )
        .unwrap_or(0.0);
        println!(
            "{} hazard lists in sequence, {recovered} of them recovered from r1's history, \
             complete {:.1} s after reconnection",
            seqs.len(),
            reconnected.elapsed().as_secs_f64()
        );
        assert!(
            recovered > 0.0,
            "nothing was recovered: the cut lost nothing?"
        );
    });
}

/// The last 400 lines of `service`'s log that contain `text`.
fn log_lines(service: &str, text: &str) -> Vec<String> {
    let output = compose()
        .unwrap()
        .args(["logs", "--no-color", "--tail", "400", service])
        .output()
        .unwrap();
    String::from_utf8_lossy(&output.stdout)
        .lines()
        .filter(|line| line.contains(text))
        .map(str::to_string)
        .collect()
}

/// The container running `service`, and the one network it is on.
fn container_and_network(service: &str) -> (String, String) {
    let id = String::from_utf8(
        compose()
            .unwrap()
            .args(["ps", "-q", service])
            .output()
            .unwrap()
            .stdout,
    )
    .unwrap()
    .trim()
    .to_string();
    let network = inspect(
        service,
        "{{range $name, $_ := .NetworkSettings.Networks}}{{$name}}{{end}}",
    );
    (id, network)
}

/// Cuts `service`'s container `id` off `network` (`linked` false) or joins it back under its
/// service name, as [`container_and_network`] found them.
fn link(service: &str, id: &str, network: &str, linked: bool) {
    let mut docker = Command::new("docker");
    docker.args(["network", if linked { "connect" } else { "disconnect" }]);
    if linked {
        docker.args(["--alias", service]);
    }
    let status = docker.args([network, id]).status().unwrap();
    assert!(
        status.success(),
        "docker network {} of {service} failed",
        if linked { "connect" } else { "disconnect" }
    );
}

/// Link cut of a robot localised on the base station: r2's link is cut for 10 s, so its
/// localiser on the base hears nothing of it while r2 drives on. Once the link is back the
/// localiser picks r2 up again from its odometry, without a search: its poses are back within
/// 10 s of reconnection, tracking, and none published as tracking is 0.3 m off the truth.
/// (Before the localiser held back the scans that came back before r2's odometry did, it
/// published r2 as tracking 11 m behind it, along the corridor.) Figures
/// (docs/BENCHMARKS.md): when the poses come back.
fn a_robot_localised_on_the_base_is_tracked_again_after_its_link_is_cut() {
    use lidarfleet_proto::localisation::LocaliserStatus;

    let (id, network) = container_and_network("r2-sim");
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let session = router_client().await;
        let now_ns = lidarfleet_bus::clock::now_ns;
        let mut before =
            poses_against_truth(&session, "r2", now_ns(), Duration::from_secs(3)).await;
        println!("r2 before the cut: {}", summary(&before));
        // What is tested is a cut while tracking. The steps before may have left r2 searching:
        // before Zenoh's linger was set to 0, late in r1's 30 s cut, r2's odometry stopped
        // reaching the base for up to 11 s while a few of its scans did, and r2's localiser
        // gave up on it and relocalised (in about half the runs). Should anything else leave it
        // so, it is told where it is again.
        if before.iter().any(|p| p.status != LocaliserStatus::Tracking) {
            // What r2's localiser said of its odometry meanwhile, with the times, to tell
            // when the streams stopped against the steps' own times (printed above).
            for line in log_lines("r2-localise", "odometry") {
                println!("  {line}");
            }
            let told_at_ns = tell_where_it_is(&session, "r2").await;
            before = poses_against_truth(
                &session,
                "r2",
                told_at_ns + 500_000_000,
                Duration::from_secs(3),
            )
            .await;
            println!("r2 told where it is again: {}", summary(&before));
            if before.iter().any(|p| p.status != LocaliserStatus::Tracking) {
                // Everything r2's localiser said since, to tell a pose not taken from one
                // taken and lost again.
                let said = log_lines("r2-localise", "");
                for line in &said[said.len().saturating_sub(30)..] {
                    println!("  {line}");
                }
            }
        }
        assert!(
            before.iter().all(|p| p.status == LocaliserStatus::Tracking),
            "r2 not tracking before the cut: {}",
            summary(&before)
        );
        link("r2-sim", &id, &network, false);
        tokio::time::sleep(Duration::from_secs(10)).await;
        link("r2-sim", &id, &network, true);
        let after = poses_against_truth(&session, "r2", now_ns(), Duration::from_secs(20)).await;
        println!(
            "r2 cut off 10 s, localised on the base, after reconnection: {}",
            summary(&after)
        );
        let first = after.first().map(|p| p.at_s);
        assert!(
            first.is_some_and(|at| at < 10.0),
            "r2's poses not back within 10 s of reconnection: {first:?}"
        );
        let tracking: Vec<&Judged> = after
            .iter()
            .filter(|p| p.status == LocaliserStatus::Tracking)
            .collect();
        assert!(
            tracking.iter().all(|p| p.off_m < 0.3),
            "a pose published as tracking 0.3 m off or more: {after:?}"
        );
        assert!(
            tracking.first().is_some_and(|p| p.at_s < 10.0) && tracking.len() > 200,
            "r2 not tracked again: {after:?}"
        );
    });
}

/// One pose a localiser published, judged against the simulator's truth.
#[derive(Debug)]
struct Judged {
    /// When it arrived, from the start of [`poses_against_truth`].
    at_s: f64,
    status: lidarfleet_proto::localisation::LocaliserStatus,
    /// How far it is from the truth at its stamp (the containers share the host's clock),
    /// interpolated between the truths either side of it.
    off_m: f64,
    /// From the scan's acquisition to its arrival here.
    latency_ms: f64,
}

/// For `duration`, the poses `robot`'s localiser publishes for scans taken from `from_ns` on.
async fn poses_against_truth(
    session: &zenoh::Session,
    robot: &str,
    from_ns: u64,
    duration: Duration,
) -> Vec<Judged> {
    use lidarfleet_bus::{Metrics, Subscriber};
    use lidarfleet_proto::localisation::PoseEstimate;
    use lidarfleet_proto::sim::GroundTruthPose;
    use lidarfleet_proto::{topics, RobotId};

    let metrics = Metrics::new("test", "compose");
    let id = RobotId::new(robot).unwrap();
    let mut truths: Subscriber<GroundTruthPose> =
        Subscriber::declare(session, &topics::ground_truth(&id), &metrics)
            .await
            .unwrap();
    let mut poses: Subscriber<PoseEstimate> =
        Subscriber::declare(session, &topics::pose(&id), &metrics)
            .await
            .unwrap();
    let started = Instant::now();
    let (mut seen, mut published) = (Vec::new(), Vec::new());
    let end = tokio::time::Instant::now() + duration;
    loop {
        tokio::select! {
            t = truths.recv() => seen.push(t.unwrap().message),
            p = poses.recv() => {
                let p = p.unwrap();
                if p.message.header.stamp_ns >= from_ns {
                    published.push((started.elapsed().as_secs_f64(), p.latency_s, p.message));
                }
            }
            _ = tokio::time::sleep_until(end) => break,
        }
    }
    // The truth crosses the same links as the scans, in its own queues: after a cut link the
    // scans queued on the robot can arrive with the truth of their time dropped. A pose is
    // judged only against the truths either side of its stamp, within 50 ms of it (the truth
    // comes at 50 Hz); a truth seconds away would put a robot driving at 1 m/s metres off.
    seen.sort_by_key(|t| t.header.stamp_ns);
    let mut judged = Vec::new();
    let mut unjudged = Vec::new();
    for (at_s, latency_s, p) in &published {
        let stamp_ns = p.header.stamp_ns;
        let Some([x, y]) = truth_at(&seen, stamp_ns, 50_000_000) else {
            unjudged.push(stamp_ns);
            continue;
        };
        judged.push(Judged {
            at_s: *at_s,
            status: p.status,
            off_m: (p.pose.x_m - x).hypot(p.pose.y_m - y),
            latency_ms: latency_s * 1e3,
        });
    }
    if let (Some(first), Some(last)) = (unjudged.first(), unjudged.last()) {
        println!(
            "{robot}: {} of {} poses not judged, no truth within 50 ms either side of their \
             stamps ({:.2} to {:.2} s after the first stamp judged from)",
            unjudged.len(),
            published.len(),
            first.saturating_sub(from_ns) as f64 * 1e-9,
            last.saturating_sub(from_ns) as f64 * 1e-9,
        );
    }
    judged
}

/// The true position at `stamp_ns`, between the truths (sorted by stamp) either side of it,
/// each no further than `within_ns` from it.
fn truth_at(
    truths: &[lidarfleet_proto::sim::GroundTruthPose],
    stamp_ns: u64,
    within_ns: u64,
) -> Option<[f64; 2]> {
    let k = truths.partition_point(|t| t.header.stamp_ns < stamp_ns);
    let after = truths.get(k)?;
    if after.header.stamp_ns == stamp_ns {
        return Some([after.pose.x_m, after.pose.y_m]);
    }
    let before = &truths[k.checked_sub(1)?];
    let (t0, t1) = (before.header.stamp_ns, after.header.stamp_ns);
    if stamp_ns - t0 > within_ns || t1 - stamp_ns > within_ns {
        return None;
    }
    let f = (stamp_ns - t0) as f64 / (t1 - t0) as f64;
    let (a, b) = (before.pose, after.pose);
    Some([a.x_m + f * (b.x_m - a.x_m), a.y_m + f * (b.y_m - a.y_m)])
}

/// [`poses_against_truth`] in words: how many, when each status began, the worst tracking.
fn summary(poses: &[Judged]) -> String {
    use lidarfleet_proto::localisation::LocaliserStatus;

    let mut changes: Vec<String> = Vec::new();
    let mut last = None;
    for p in poses {
        if last != Some(p.status) {
            changes.push(format!(
                "{:?} from {:.2} s ({:.3} m off)",
                p.status, p.at_s, p.off_m
            ));
            last = Some(p.status);
        }
    }
    let tracking: Vec<f64> = poses
        .iter()
        .filter(|p| p.status == LocaliserStatus::Tracking)
        .map(|p| p.off_m)
        .collect();
    format!(
        "{} poses, {} tracking, the worst of them {:.3} m off; {}",
        poses.len(),
        tracking.len(),
        tracking.iter().copied().fold(0.0, f64::max),
        changes.join(", ")
    )
}

async fn next_hazards(
    hazards: &mut lidarfleet_bus::LosslessSubscriber<lidarfleet_proto::safety::HazardList>,
) -> u64 {
    tokio::time::timeout(Duration::from_secs(20), hazards.recv())
        .await
        .expect("no hazard list for 20 s")
        .unwrap()
        .message
        .header
        .seq
}

/// Router restart: within 10 s of the router being back, with nothing restarted by hand, every
/// process holds its liveliness token through it again (the monitor, the seven robot
/// processes and r2's localiser on the base) and every robot process's output reaches a
/// client of it.
fn every_process_reconnects_after_the_router_restarts() {
    use lidarfleet_bus::typed::RawSubscriber;
    use lidarfleet_bus::Metrics;

    let mut restart = compose().unwrap();
    assert!(restart
        .args(["restart", "router"])
        .status()
        .unwrap()
        .success());
    let back = Instant::now();
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let session = router_client().await;
        let metrics = Metrics::new("test", "compose");
        let mut streams = RawSubscriber::declare(&session, "fleet/**", 4096, &metrics)
            .await
            .unwrap();
        let mut wanted: std::collections::BTreeSet<String> = ["r1", "r2"]
            .iter()
            .flat_map(|r| {
                ["sim/truth", "lidar/front/projected", "safety/state", "pose"]
                    .map(|stream| format!("fleet/{r}/{stream}"))
            })
            .collect();
        while !wanted.is_empty() {
            let remaining = Duration::from_secs(10).saturating_sub(back.elapsed());
            let sample = tokio::time::timeout(remaining, streams.recv())
                .await
                .unwrap_or_else(|_| {
                    panic!("10 s after the router restarted, still nothing on {wanted:?}")
                })
                .unwrap();
            wanted.remove(&sample.key);
        }
        let streams_back = back.elapsed();
        let mut alive = Vec::new();
        while alive.len() < 9 {
            assert!(
                back.elapsed() < Duration::from_secs(10),
                "10 s after the router restarted only these processes are alive: {alive:?}"
            );
            tokio::time::sleep(Duration::from_millis(200)).await;
            let replies = session
                .liveliness()
                .get("fleet/*/health/**")
                .timeout(Duration::from_secs(1))
                .await
                .unwrap();
            alive.clear();
            while let Ok(reply) = replies.recv_async().await {
                if let Ok(token) = reply.result() {
                    alive.push(token.key_expr().to_string());
                }
            }
        }
        println!(
            "through the restarted router: every robot process's output after {:.1} s, all nine \
             processes' liveliness after {:.1} s",
            streams_back.as_secs_f64(),
            back.elapsed().as_secs_f64()
        );
    });
}

/// The real-site templates (deploy/site) are valid Compose files once their variables are set,
/// and refuse to start without them.
#[test]
fn the_site_templates_are_valid_compose_files() {
    let Some(_) = compose() else {
        println!("skipped: neither `docker compose` nor `docker-compose` runs here");
        return;
    };
    for (file, vars) in [
        (
            "deploy/site/robot.yaml",
            vec![("ROBOT", "r3"), ("BASE", "base.example")],
        ),
        ("deploy/site/base.yaml", vec![("ROBOTS", "r1,r2,r3")]),
    ] {
        let run = |with_vars: bool| {
            let mut command = compose().unwrap();
            command.args(["-f", file, "config"]);
            for (name, value) in &vars {
                command.env_remove(name);
                if with_vars {
                    command.env(name, value);
                }
            }
            command.output().unwrap()
        };
        let ok = run(true);
        assert!(
            ok.status.success(),
            "{file}: {}",
            String::from_utf8_lossy(&ok.stderr)
        );
        let missing = run(false);
        assert!(
            !missing.status.success(),
            "{file} started without its variables"
        );
        assert!(
            String::from_utf8_lossy(&missing.stderr).contains(vars[0].0),
            "{file}: {}",
            String::from_utf8_lossy(&missing.stderr)
        );
    }
}
