//! The Compose deployment end to end (issue 7): two robots and a base station from
//! `compose.yaml`, checked through Prometheus's HTTP API. Needs a Docker engine and the images
//! (`bash deploy/build-image.sh`); `.ci/run` builds them and sets `LIDARFLEET_COMPOSE=1` where
//! an engine answers. Without it the test says why and passes.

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
        .args(["-s", "--max-time", "5", "http://127.0.0.1:9090/api/v1/query"])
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
fn both_robots_run_on_their_own_and_prometheus_scrapes_every_process() {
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
}
