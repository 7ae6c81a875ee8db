//! `lidarfleet demo` runs a simulated robot and a monitor as separate processes, and the
//! monitor sees every simulator stream at a nonzero rate and the robot localised.

#![allow(clippy::unwrap_used)]

mod common;

use std::collections::HashMap;
use std::time::Duration;

use common::{lidarfleet, scrape, wait_for, Process};

#[test]
fn the_demo_monitor_reports_every_simulator_stream() {
    let _serial = common::serial();
    let base = common::free_port_range(8);
    let mut demo = Process::start(
        lidarfleet()
            .args([
                "demo",
                "--duration-s",
                "20",
                "--json",
                "--metrics-base-port",
                &base.to_string(),
            ])
            .stdout(std::process::Stdio::piped()),
    );
    // While it runs, the simulator's endpoint serves its metrics.
    let sim_metrics = wait_for("the simulator's metrics", Duration::from_secs(30), || {
        scrape(base + 1)
            .filter(|body| body.contains("lidarfleet_messages_out_total{stream=\"fleet/r1/imu\"}"))
    });
    assert!(sim_metrics.contains("lidarfleet_process_info{process=\"sim\",robot=\"r1\"} 1"));
    // The monitor exports each localiser's error against the truth for Prometheus, and how
    // consistent its covariance is with that error.
    wait_for(
        "the monitor's localisation figure",
        Duration::from_secs(30),
        || {
            scrape(base).filter(|body| {
                body.contains("lidarfleet_monitor_localisation_rmse_m{robot=\"r1\"}")
                    && body.contains("lidarfleet_monitor_localisation_nees{robot=\"r1\"}")
            })
        },
    );
    let output = demo.0.wait_with_output_ref();
    let mut last: HashMap<String, f64> = HashMap::new();
    let mut alive = Vec::new();
    let mut usage = HashMap::new();
    let mut localiser = serde_json::Value::Null;
    for line in output.lines() {
        let value: serde_json::Value =
            serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line}"));
        if let Some(process) = value["process"].as_str() {
            usage.insert(process.to_string(), value["resident_mib"].as_f64().unwrap());
        } else if value["localiser"] == "r1" {
            localiser = value;
        } else if let Some(stream) = value["stream"].as_str() {
            last.insert(stream.to_string(), value["rate_hz"].as_f64().unwrap());
        } else if let Some(list) = value["alive"].as_array() {
            alive = list
                .iter()
                .filter_map(|v| v.as_str().map(String::from))
                .collect();
        }
    }
    for (stream, expected_hz) in [
        ("fleet/r1/lidar/front/scan", 40.0),
        ("fleet/r1/lidar/top/cloud", 10.0),
        ("fleet/r1/imu", 100.0),
        ("fleet/r1/odom", 50.0),
        ("fleet/r1/camera/front/detections", 15.0),
        ("fleet/r1/sim/truth", 50.0),
        ("fleet/r1/imu/vibration", 1.0),
        ("fleet/r1/lidar/front/labelled", 40.0),
        ("fleet/r1/lidar/front/projected", 40.0),
        ("fleet/r1/lidar/top/labelled", 10.0),
        ("fleet/r1/pose", 40.0),
    ] {
        let rate = last
            .get(stream)
            .copied()
            .unwrap_or_else(|| panic!("{stream} never reported: {last:?}"));
        // Nonzero, and not above the sensor's rate (debug builds on 2 cores may run slower).
        assert!(
            rate > 0.0 && rate <= expected_hz * 1.2 + 0.5,
            "{stream}: {rate} Hz"
        );
    }
    assert!(
        alive.iter().any(|k| k == "fleet/r1/health/sim"),
        "{alive:?}"
    );
    assert!(
        alive.iter().any(|k| k == "fleet/base/health/monitor"),
        "{alive:?}"
    );
    // The localiser tracks the robot from its start, and the monitor, comparing its poses with
    // the simulator's truth at their stamps, finds them within the 5 cm (root mean
    // square over the last two seconds).
    assert_eq!(localiser["status"], "tracking", "{localiser}");
    assert!(localiser["compared"].as_u64().unwrap() > 10, "{localiser}");
    let rmse = localiser["rmse_m"].as_f64().unwrap();
    assert!(rmse < 0.05, "{localiser}");
    // And its published covariance says about how far off they are: a mean NEES of 3 where
    // it is right (measured over 2 s windows of a release demo: 0.5 to 4.6); one claiming a
    // third of the deviation it should (as before it was checked) gives about 27.
    let nees = localiser["nees_mean"].as_f64().unwrap();
    assert!(nees > 0.0 && nees < 20.0, "{localiser}");
    // The closing usage report names every child with a plausible resident size.
    for process in [
        "monitor",
        "sim r1",
        "ingest r1",
        "preprocess r1",
        "safety r1",
        "localise r1",
    ] {
        let resident = usage
            .get(process)
            .copied()
            .unwrap_or_else(|| panic!("no usage for {process}: {usage:?}"));
        assert!(resident > 1.0, "{process}: {resident} MiB");
    }
}

trait WaitOutput {
    fn wait_with_output_ref(&mut self) -> String;
}

impl WaitOutput for std::process::Child {
    fn wait_with_output_ref(&mut self) -> String {
        use std::io::Read;
        let mut text = String::new();
        if let Some(mut stdout) = self.stdout.take() {
            stdout.read_to_string(&mut text).unwrap();
        }
        let status = self.wait().unwrap();
        assert!(status.success(), "demo exited with {status}");
        text
    }
}

/// A demo without 3D LiDAR and without output, once its simulator serves metrics; and its
/// metrics base port.
fn quiet_demo_running() -> (Process, u16) {
    let base = common::free_port_range(8);
    let demo = Process::start(
        lidarfleet()
            .args([
                "demo",
                "--no-lidar3d",
                "--metrics-base-port",
                &base.to_string(),
            ])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null()),
    );
    wait_for("the simulator", Duration::from_secs(30), || {
        scrape(base + 1)
    });
    (demo, base)
}

#[test]
fn sigint_stops_the_demo_and_every_child_cleanly() {
    let _serial = common::serial();
    let (mut demo, base) = quiet_demo_running();
    // SAFETY: kill(2) on our own child with a valid signal.
    unsafe {
        libc::kill(demo.pid() as libc::pid_t, libc::SIGINT);
    }
    let status = wait_for("the demo to exit", Duration::from_secs(20), || {
        demo.0.try_wait().unwrap()
    });
    assert!(status.success(), "demo exited with {status}");
    // Its children are gone with it: nothing serves their metrics any more.
    assert!(scrape(base).is_none() && scrape(base + 1).is_none());
}

#[test]
fn a_demo_killed_with_sigkill_takes_its_children_with_it() {
    let _serial = common::serial();
    let (mut demo, base) = quiet_demo_running();
    demo.kill_hard();
    // Within a few seconds no child serves its metrics any more.
    wait_for("the children to stop", Duration::from_secs(10), || {
        (scrape(base).is_none()
            && scrape(base + 1).is_none()
            && scrape(base + 2).is_none()
            && scrape(base + 3).is_none())
        .then_some(())
    });
}
