//! `lidarfleet record` writes MCAP that the standard Python reader reads, with Foxglove views;
//! `lidarfleet replay` plays the exact messages back.

#![allow(clippy::unwrap_used)]

mod common;

use std::collections::HashMap;
use std::time::Duration;

use common::{free_port, last_json, lidarfleet, stdout_of, Process};
use lidarfleet_bus::{open_session, Metrics, Subscriber, TransportOptions};
use lidarfleet_proto::sensors::LaserScan;
use lidarfleet_proto::{decode, topics, RobotId};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_recording_reads_with_the_mcap_package_and_replays_exactly() {
    let Some(python) = lidarfleet_formats::reference_python() else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("lidarfleet-record-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("run.mcap");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let mut sim = Process::start(lidarfleet().args([
        "sim",
        "--robot",
        "m1",
        "--no-camera",
        "--listen",
        &endpoint,
        "--metrics-addr",
        "127.0.0.1:0",
    ]));
    let mut record = Process::start(lidarfleet().arg("record").arg(&file).args([
        "--connect",
        &endpoint,
        "--duration-s",
        "4",
        "--keys",
        "fleet/m1/**",
    ]));
    let status = tokio::task::spawn_blocking(move || record.0.wait().unwrap())
        .await
        .unwrap();
    assert!(status.success());
    sim.kill_hard();

    // The standard reader.
    let summary = last_json(&stdout_of(
        std::process::Command::new(&python)
            .arg(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/tests/reference/mcap_summary.py"
            ))
            .arg(&file),
    ));
    let topics_seen = summary["topics"].as_object().unwrap();
    let count = |topic: &str| {
        topics_seen
            .get(topic)
            .and_then(|t| t["messages"].as_u64())
            .unwrap_or(0)
    };
    let schema = |topic: &str| {
        topics_seen
            .get(topic)
            .and_then(|t| t["schema"].as_str().map(String::from))
            .unwrap_or_default()
    };
    for (topic, rate) in [
        ("fleet/m1/lidar/front/scan", 40u64),
        ("fleet/m1/imu", 100),
        ("fleet/m1/odom", 50),
        ("fleet/m1/sim/truth", 50),
        ("fleet/m1/lidar/top/cloud", 10),
    ] {
        let n = count(topic);
        // Up to 4 s of each stream: at most that, and at least a quarter of a second's worth.
        // How much more depends on how fast the simulator runs beside the recorder (a debug
        // build on 2 busy cores fell behind and cast 9 clouds in the 4 s), which is not what
        // this test checks: the exact replay below is.
        assert!(
            n >= rate.div_ceil(4) && n <= rate * 4 + 2,
            "{topic}: {n} messages"
        );
        assert_eq!(
            schema(topic),
            format!(
                "lidarfleet.{}",
                match topic.rsplit('/').next().unwrap() {
                    "scan" => "laser_scan",
                    "imu" => "imu",
                    "odom" => "wheel_odometry",
                    "truth" => "ground_truth_pose",
                    _ => "point_cloud",
                }
            )
        );
    }
    assert_eq!(
        schema("foxglove/fleet/m1/lidar/front/scan"),
        "foxglove.LaserScan"
    );
    assert_eq!(
        schema("foxglove/fleet/m1/lidar/top/cloud"),
        "foxglove.PointCloud"
    );
    assert_eq!(
        schema("foxglove/fleet/m1/sim/truth"),
        "foxglove.PoseInFrame"
    );
    assert_eq!(
        count("foxglove/fleet/m1/lidar/front/scan"),
        count("fleet/m1/lidar/front/scan")
    );

    // The same counts through the Rust reader, and the recorded scans to compare the replay with.
    let bytes = std::fs::read(&file).unwrap();
    let mut recorded_scans = Vec::new();
    let mut rust_counts: HashMap<String, u64> = HashMap::new();
    for message in mcap::MessageStream::new(&bytes).unwrap() {
        let message = message.unwrap();
        *rust_counts
            .entry(message.channel.topic.clone())
            .or_default() += 1;
        if message.channel.topic == "fleet/m1/lidar/front/scan" {
            recorded_scans.push(decode::<LaserScan>(&message.data).unwrap());
        }
    }
    for (topic, entry) in topics_seen {
        assert_eq!(
            rust_counts[topic],
            entry["messages"].as_u64().unwrap(),
            "{topic}"
        );
    }

    // Replay: every scan comes back, ranges intact, restamped.
    let replay_endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let session = open_session(&TransportOptions::peer(&[&replay_endpoint], &[]))
        .await
        .unwrap();
    let metrics = Metrics::new("test", "base");
    let mut scans = Subscriber::declare(
        &session,
        &topics::scan(&RobotId::new("m1").unwrap(), "front"),
        &metrics,
    )
    .await
    .unwrap();
    let _replay = Process::start(lidarfleet().arg("replay").arg(&file).args([
        "--connect",
        &replay_endpoint,
        "--rate",
        "4",
    ]));
    let mut replayed = Vec::new();
    while let Ok(Ok(scan)) = tokio::time::timeout(Duration::from_secs(10), scans.recv()).await {
        replayed.push(scan.message);
        if replayed.len() == recorded_scans.len() {
            break;
        }
    }
    assert_eq!(replayed.len(), recorded_scans.len());
    for (a, b) in replayed.iter().zip(&recorded_scans) {
        assert_eq!(a.ranges_m, b.ranges_m);
        assert_eq!(a.header.seq, b.header.seq);
        assert!(a.header.stamp_ns > b.header.stamp_ns, "restamped on replay");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
