//! The Compose deployment end to end (issue 7): two robots and a base station from
//! `compose.yaml`, checked through Prometheus's HTTP API and, for a crash and a router restart,
//! through the router (published on the host's loopback). Needs a Docker engine and the images
//! (`bash deploy/build-image.sh`); `.ci/run` builds them and sets `LIDARFLEET_COMPOSE=1` where
//! an engine answers. Without it the test says why and passes.
#![allow(clippy::unwrap_used)]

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
        let stopped = loop {
            let state: lidarfleet_proto::safety::SafetyState = next_state(&mut states).await;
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

/// A client of the router on the host's loopback, as an operator's tool on the base would be.
async fn router_client() -> zenoh::Session {
    use lidarfleet_bus::{open_session, Mode, TransportOptions};

    open_session(&TransportOptions {
        mode: Mode::Client,
        connect: vec!["tcp/127.0.0.1:7447".into()],
        ..TransportOptions::default()
    })
    .await
    .unwrap()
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

/// Stops the deployment however the test ends.
struct Down;

impl Drop for Down {
    fn drop(&mut self) {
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
    a_crashed_preprocess_stops_the_robot_until_it_is_restarted();
    every_process_reconnects_after_the_router_restarts();
}

/// Router restart: both robots' safety states reach a client of the router again within 10 s
/// of the router being back, with nothing restarted by hand.
fn every_process_reconnects_after_the_router_restarts() {
    use lidarfleet_bus::{Metrics, Subscriber};
    use lidarfleet_proto::safety::SafetyState;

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
        let mut states: Subscriber<SafetyState> =
            Subscriber::declare_key(&session, "fleet/*/safety/state", &metrics)
                .await
                .unwrap();
        let mut seen = std::collections::HashSet::new();
        while seen.len() < 2 {
            let remaining = Duration::from_secs(10).saturating_sub(back.elapsed());
            let received = tokio::time::timeout(remaining, states.recv())
                .await
                .unwrap_or_else(|_| {
                    panic!("10 s after the router restarted only {seen:?} came back")
                })
                .unwrap();
            seen.insert(received.message.header.robot.clone());
        }
        println!(
            "both robots' safety states through the restarted router after {:.1} s",
            back.elapsed().as_secs_f64()
        );
    });
}
