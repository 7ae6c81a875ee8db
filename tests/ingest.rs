//! `lidarfleet ingest` against emulators that speak the real protocols over loopback (a VLP-16
//! replaying the real recording over UDP, a Hokuyo over SCIP 2.0 on TCP), replaying a real CARMEN
//! log, and assembling a servo sweep.

#![allow(clippy::unwrap_used)]
// The serial lock is held across awaits on purpose: each test owns its runtime, and the lock only
// keeps tests that start processes from running at the same time.
#![allow(clippy::await_holding_lock)]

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
    let _serial = common::serial();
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
    let node = open_node("e2e_vlp16_reader").unwrap();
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
    let _serial = common::serial();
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
        "500",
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

/// A Hokuyo UTM-30LX on Ethernet, as far as SCIP 2.0 goes: answers the set-up commands, then
/// streams `scans` scans 25 ms apart, the fifth with a corrupted byte, then falls silent.
fn hokuyo_emulator(scans: u32) -> (u16, std::thread::JoinHandle<()>) {
    use lidarfleet_ingest::scip::{scan_lines, write_response};
    use std::io::{BufRead, BufReader, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let handle = std::thread::spawn(move || {
        let (stream, _) = listener.accept().unwrap();
        let mut reader = BufReader::new(stream.try_clone().unwrap());
        let mut writer = stream;
        let mut line = String::new();
        loop {
            line.clear();
            if reader.read_line(&mut line).unwrap() == 0 {
                return;
            }
            let command = line.trim_end().to_string();
            match &command[..2.min(command.len())] {
                "SC" | "BM" => writer
                    .write_all(&write_response(&command, "00", &[]))
                    .unwrap(),
                "PP" => {
                    let lines: Vec<Vec<u8>> = [
                        "MODL:UTM-30LX(Hokuyo Automatic Co.,Ltd.)",
                        "DMIN:23",
                        "DMAX:60000",
                        "ARES:1440",
                        "AMIN:0",
                        "AMAX:1080",
                        "AFRT:540",
                        "SCAN:2400",
                    ]
                    .iter()
                    .map(|l| format!("{l};").into_bytes())
                    .collect();
                    writer
                        .write_all(&write_response(&command, "00", &lines))
                        .unwrap();
                }
                "MD" => {
                    writer
                        .write_all(&write_response(&command, "00", &[]))
                        .unwrap();
                    for k in 0..scans {
                        let ranges: Vec<u32> = (0..1081)
                            .map(|i| if i < 5 { 5 } else { 1000 + i + 10 * k })
                            .collect();
                        let mut bytes =
                            write_response(&command, "99", &scan_lines(1_000 + 25 * k, &ranges));
                        if k == 4 {
                            bytes[200] ^= 0x02;
                        }
                        writer.write_all(&bytes).unwrap();
                        std::thread::sleep(Duration::from_millis(25));
                    }
                    // Silent from here on, connection open.
                    std::thread::sleep(Duration::from_secs(4));
                    return;
                }
                _ => writer
                    .write_all(&write_response(&command, "0E", &[]))
                    .unwrap(),
            }
        }
    });
    (port, handle)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_hokuyo_driver_reads_scip_scans_skips_a_corrupt_one_and_reports_silence() {
    let _serial = common::serial();
    let (sensor_port, emulator) = hokuyo_emulator(12);
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let session = open_session(&TransportOptions::peer(&[&endpoint], &[]))
        .await
        .unwrap();
    let metrics = Metrics::new("test", "base");
    let mut scans = Subscriber::declare(
        &session,
        &topics::scan(&RobotId::new("i3").unwrap(), "front"),
        &metrics,
    )
    .await
    .unwrap();
    let metrics_port = free_port();
    let _ingest = Process::start(lidarfleet().args([
        "ingest",
        "--robot",
        "i3",
        "--connect",
        &endpoint,
        "--source",
        &format!("hokuyo:127.0.0.1:{sensor_port}"),
        "--stale-after-ms",
        "300",
        "--metrics-addr",
        &format!("127.0.0.1:{metrics_port}"),
    ]));
    let mut received = Vec::new();
    while let Ok(Ok(scan)) = tokio::time::timeout(Duration::from_secs(10), scans.recv()).await {
        received.push(scan.message);
        if received.len() == 11 {
            break;
        }
    }
    assert_eq!(received.len(), 11, "12 scans sent, the corrupt one skipped");
    for (n, scan) in received.iter().enumerate() {
        let k = if n < 4 { n } else { n + 1 } as f32;
        assert_eq!(scan.ranges_m.len(), 1081);
        assert!(
            scan.ranges_m[..5].iter().all(|r| r.is_infinite()),
            "error codes are no return"
        );
        assert!((scan.ranges_m[100] - (1100.0 + 10.0 * k) / 1000.0).abs() < 1e-6);
        assert!((scan.angle_min_rad + 135f32.to_radians()).abs() < 1e-6);
    }
    // The sensor's clock, not the arrival time, sets the stamps: no gap exceeds the sensor's
    // spacing (25 ms, 50 ms across the skipped scan; the offset only shrinks, towards the least
    // delayed scan), none is negative, and once the offset has settled the gaps are the sensor's
    // to the nanosecond, which arrival times on a loaded machine never are.
    let gaps: Vec<i64> = received
        .windows(2)
        .map(|w| w[1].header.stamp_ns as i64 - w[0].header.stamp_ns as i64)
        .collect();
    let spacing = |i: usize| if i == 3 { 50_000_000 } else { 25_000_000 };
    assert!(
        gaps.iter()
            .enumerate()
            .all(|(i, g)| *g >= 0 && *g <= spacing(i)),
        "{gaps:?}"
    );
    let exact = gaps
        .iter()
        .enumerate()
        .filter(|(i, g)| **g == spacing(*i))
        .count();
    assert!(exact >= gaps.len() / 2, "{gaps:?}");
    let body = wait_for("the sensor to go stale", Duration::from_secs(10), || {
        scrape(metrics_port).filter(|b| {
            metric(b, "lidarfleet_sensor_stale{sensor=\"i3/lidar/front\"}") == Some(1.0)
        })
    });
    assert_eq!(metric(&body, "lidarfleet_decode_errors_total{stream=\"fleet/i3/lidar/front/scan\",reason=\"checksum\"}"), Some(1.0));
    emulator.join().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_servo_sweep_becomes_one_cloud_with_the_floor_flat_at_zero() {
    let _serial = common::serial();
    use lidarfleet_bus::Publisher;
    use lidarfleet_proto::localisation::Pose2;
    use lidarfleet_proto::sensors::{Imu, ServoAngle};
    use lidarfleet_proto::Header;
    use lidarfleet_sim::sensors::{Lidar2dConfig, Mount};
    use lidarfleet_sim::world::World;
    use rand::SeedableRng;

    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let session = open_session(&TransportOptions::peer(&[&endpoint], &[]))
        .await
        .unwrap();
    let metrics = Metrics::new("test", "i4");
    let robot = RobotId::new("i4").unwrap();
    let _ingest = Process::start(lidarfleet().args([
        "ingest",
        "--robot",
        "i4",
        "--connect",
        &endpoint,
        "--servo-sweep",
        "tilt",
        "--sensor",
        "servo",
        "--servo-axis-m",
        "0,0,0.5",
        "--servo-offset-m",
        "0,0,0",
    ]));
    let scans = Publisher::declare(&session, &topics::scan(&robot, "servo"), &metrics)
        .await
        .unwrap();
    let angles = Publisher::declare(&session, &topics::servo_angle(&robot, "tilt"), &metrics)
        .await
        .unwrap();
    let imu = Publisher::declare(&session, &topics::imu(&robot), &metrics)
        .await
        .unwrap();
    for _ in 0..300 {
        if scans.has_subscribers().await
            && angles.has_subscribers().await
            && imu.has_subscribers().await
        {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let node = open_node("e2e_sweep_reader").unwrap();
    let key = keys::cloud(&robot, "servo-sweep");
    let clouds = wait_for("the sweep's cloud service", Duration::from_secs(30), || {
        CloudSubscriber::create(&node, &key).ok()
    });

    // The rig: a 2D LiDAR on the servo axis 0.5 m above an open floor, swept from 10 to 60 deg
    // down and back. Scans are cast by the simulator's sensor model, without noise.
    let world = World::open_floor(20.0, 2.6);
    let scene = world.scene(0.0, Vec::new());
    let tilts: Vec<f64> = (0..=25)
        .chain((0..25).rev())
        .map(|k| (10.0 + 2.0 * f64::from(k)).to_radians())
        .collect();
    let start = lidarfleet_bus::clock::now_ns();
    for (k, tilt) in tilts.iter().enumerate() {
        let stamp = start + k as u64 * 25_000_000;
        let lidar = Lidar2dConfig {
            range_sigma_m: 0.0,
            artefact_probability: 0.0,
            dropout_probability: 0.0,
            mount: Mount {
                x_m: 0.0,
                y_m: 0.0,
                z_m: 0.5,
                roll_deg: 0.0,
                pitch_down_deg: tilt.to_degrees(),
                yaw_deg: 0.0,
            },
            ..Lidar2dConfig::default()
        };
        let sweep = lidar.scan(
            &scene,
            &Pose2 {
                x_m: 0.0,
                y_m: 0.0,
                yaw_rad: 0.0,
            },
            0,
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(1),
        );
        angles
            .put(&ServoAngle {
                header: Header::new("i4", "servo/tilt", k as u64, stamp),
                tilt_rad: *tilt,
            })
            .await
            .unwrap();
        imu.put(&Imu {
            header: Header::new("i4", "imu", k as u64, stamp),
            linear_acceleration_mps2: [0.0, 0.0, 9.81],
            angular_velocity_radps: [0.0; 3],
        })
        .await
        .unwrap();
        scans
            .put(&lidar.message(Header::new("i4", "lidar/servo", k as u64, stamp), sweep))
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let sample = wait_for("the sweep's cloud", Duration::from_secs(20), || {
        clouds.recv_timeout(Duration::from_millis(200)).unwrap()
    });
    let cloud = sample.payload();
    // The first sweep holds the 26 scans down (10 to 60 deg). Beams reaching forward and down meet
    // the floor, those turned back over the LiDAR meet the 2.6 m ceiling: every point lies on one
    // of the two planes, in the base frame.
    let on = |p: &lidarfleet_proto::shm::ShmPoint, z: f32| (p.z_m - z).abs() < 2e-3;
    let floor = cloud.points().iter().filter(|p| on(p, 0.0)).count();
    let off_planes: Vec<_> = cloud
        .points()
        .iter()
        .filter(|p| !on(p, 0.0) && !on(p, 2.6))
        .take(3)
        .collect();
    assert!(
        off_planes.is_empty(),
        "points off the floor and ceiling: {off_planes:?}"
    );
    assert!(floor > 26 * 300, "{floor} floor points of {}", cloud.len());
    assert_eq!(cloud.header.frame(), lidarfleet_proto::Frame::Base);
}
