//! `lidarfleet ingest` against a VLP-16 emulator on loopback UDP replaying the real recording,
//! and replaying a real CARMEN log.

#![allow(clippy::unwrap_used)]

mod common;

use std::net::UdpSocket;
use std::time::Duration;

use common::{free_port, lidarfleet, metric, scrape, wait_for, Process};
use lidarfleet_bus::shm::{open_node, CloudSubscriber};
use lidarfleet_bus::{open_session, Metrics, Subscriber, TransportOptions};
use lidarfleet_formats::shared_data_dir;
use lidarfleet_proto::{keys, topics, RobotId};

#[test]
fn the_vlp16_driver_assembles_the_emulators_revolutions_and_reports_silence() {
    let Some(data) = shared_data_dir() else {
        return;
    };
    let recording = std::fs::read(data.join("vlp16/recording.bin")).unwrap();
    let (udp_port, metrics_port) = (free_port(), free_port());
    let _ingest = Process::start(lidarfleet().args([
        "ingest",
        "--robot",
        "i1",
        "--source",
        &format!("vlp16-udp:127.0.0.1:{udp_port}"),
        "--sensor",
        "top",
        "--stale-after-ms",
        "300",
        "--metrics-addr",
        &format!("127.0.0.1:{metrics_port}"),
    ]));
    wait_for("the ingest process", Duration::from_secs(30), || {
        scrape(metrics_port)
    });
    let metrics = Metrics::new("test", "i1");
    let node = open_node("e2e_vlp16_reader", &metrics).unwrap();
    let key = keys::cloud(&RobotId::new("i1").unwrap(), "top");
    let clouds = wait_for("the cloud service", Duration::from_secs(30), || {
        CloudSubscriber::create(&node, &key).ok()
    });
    let reader = std::thread::spawn(move || {
        let mut sizes = Vec::new();
        while let Ok(Some(sample)) = clouds.recv_timeout(Duration::from_secs(3)) {
            sizes.push(sample.payload().len());
        }
        sizes
    });
    // The emulator: the recording's packets at about the sensor's rate, with bad ones mixed in.
    let emulator = UdpSocket::bind("127.0.0.1:0").unwrap();
    let target = ("127.0.0.1", udp_port);
    for (i, packet) in recording.chunks(1206).enumerate() {
        emulator.send_to(packet, target).unwrap();
        if i % 100 == 50 {
            emulator.send_to(&packet[..600], target).unwrap();
            let mut wrong = packet.to_vec();
            wrong[1205] = 0x28;
            emulator.send_to(&wrong, target).unwrap();
        }
        std::thread::sleep(Duration::from_micros(600));
    }
    // Then silence: the sensor must be reported stale.
    let body = wait_for("the sensor to go stale", Duration::from_secs(10), || {
        scrape(metrics_port)
            .filter(|b| metric(b, "lidarfleet_sensor_stale{sensor=\"i1/lidar/top\"}") == Some(1.0))
    });
    assert_eq!(metric(&body, "lidarfleet_decode_errors_total{stream=\"fleet/i1/lidar/top/cloud\",reason=\"wrong_size\"}"), Some(10.0));
    assert_eq!(metric(&body, "lidarfleet_decode_errors_total{stream=\"fleet/i1/lidar/top/cloud\",reason=\"wrong_product\"}"), Some(10.0));
    let sizes = reader.join().unwrap();
    // The live driver emits finished revolutions only: velodyne-decoder's first 13 of 14.
    let expected = [
        15_798, 15_547, 15_528, 15_455, 15_478, 15_492, 15_510, 15_482, 15_486, 15_472, 15_525,
        15_532, 15_507,
    ];
    assert_eq!(sizes, expected);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_carmen_log_replays_every_scan_with_its_ranges() {
    let Some(data) = shared_data_dir() else {
        return;
    };
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let session = open_session(&TransportOptions::peer(&[&endpoint], &[]))
        .await
        .unwrap();
    let metrics = Metrics::new("test", "base");
    let robot = RobotId::new("i2").unwrap();
    let mut scans = Subscriber::declare(&session, &topics::scan(&robot, "front"), &metrics)
        .await
        .unwrap();
    let mut ingest = Process::start(lidarfleet().args([
        "ingest",
        "--robot",
        "i2",
        "--connect",
        &endpoint,
        "--rate",
        "1000",
        "--source",
        &format!("file:{}", data.join("intel-lab/intel.flaser.log").display()),
    ]));
    let mut received = Vec::new();
    while let Ok(Ok(scan)) = tokio::time::timeout(Duration::from_secs(10), scans.recv()).await {
        received.push(scan.message);
        if received.len() == 910 {
            break;
        }
    }
    assert_eq!(received.len(), 910, "every scan of the log");
    assert!(received
        .iter()
        .enumerate()
        .all(|(i, s)| s.header.seq == i as u64 && s.ranges_m.len() == 180));
    // The first scan's first range, and the SICK's 81.83 m "no return" turned into +inf.
    assert_eq!(received[0].ranges_m[0], 1.09);
    assert!(received
        .iter()
        .flat_map(|s| &s.ranges_m)
        .any(|r| r.is_infinite()));
    let status = tokio::task::spawn_blocking(move || ingest.0.wait().unwrap())
        .await
        .unwrap();
    assert!(status.success(), "the replay ends by itself");
}
