//! Real processes over the real transports: typed Zenoh messages between processes, a cloud
//! read from another process's shared memory in place, a monitor that survives garbage, and
//! restarts after crashes that left shared memory behind, some of it half made.

#![allow(clippy::unwrap_used)]

mod common;

use std::time::Duration;

use common::{free_port, lidarfleet, metric, scrape, wait_for, Process};
use lidarfleet_bus::shm::{open_node, CloudSubscriber};
use lidarfleet_bus::{open_session, Metrics, Publisher, Subscriber, TransportOptions};
use lidarfleet_proto::sensors::{Imu, LaserScan};
use lidarfleet_proto::{encode, keys, topics, Header, RobotId};

/// A simulator for `robot`; `zenoh` are its transport options (`--connect E` or `--listen E`).
fn sim(robot: &str, zenoh: [&str; 2], metrics_port: u16, extra: &[&str]) -> Process {
    Process::start(
        lidarfleet()
            .args([
                "sim",
                "--robot",
                robot,
                "--metrics-addr",
                &format!("127.0.0.1:{metrics_port}"),
            ])
            .args(zenoh)
            .args(extra),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scans_from_the_simulator_process_arrive_typed_and_see_the_floor() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let session = open_session(&TransportOptions::peer(&[&endpoint], &[]))
        .await
        .unwrap();
    let metrics = Metrics::new("test", "base");
    let robot = RobotId::new("t1").unwrap();
    let mut scans = Subscriber::declare(&session, &topics::scan(&robot, "front"), &metrics)
        .await
        .unwrap();
    let _sim = sim(
        "t1",
        ["--connect", &endpoint],
        free_port(),
        &["--no-lidar3d", "--no-camera"],
    );
    let mut centre_ranges = Vec::new();
    let mut last_seq = None;
    while centre_ranges.len() < 40 {
        let received = tokio::time::timeout(Duration::from_secs(30), scans.recv())
            .await
            .expect("a scan within 30 s")
            .unwrap();
        let scan: LaserScan = received.message;
        assert_eq!(scan.header.robot, "t1");
        assert_eq!(scan.ranges_m.len(), 1081);
        if let Some(last) = last_seq {
            assert!(scan.header.seq > last, "sequence numbers increase");
        }
        last_seq = Some(scan.header.seq);
        centre_ranges.push(scan.ranges_m[540]);
    }
    // The push-broom centre beam meets the corridor floor 0.38 / sin(25 deg) = 0.899 m away.
    centre_ranges.sort_by(f32::total_cmp);
    let median = centre_ranges[centre_ranges.len() / 2];
    assert!(
        (median - 0.899).abs() < 0.03,
        "median centre range {median}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cloud_is_read_in_place_from_the_simulators_shared_memory() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let _sim = sim("t2", ["--listen", &endpoint], free_port(), &["--no-camera"]);
    let node = open_node("e2e_cloud_reader").unwrap();
    let key = keys::cloud(&RobotId::new("t2").unwrap(), "top");
    let subscriber = wait_for("the cloud service", Duration::from_secs(30), || {
        CloudSubscriber::create(&node, &key).ok()
    });
    let sample = wait_for("a cloud", Duration::from_secs(30), || {
        subscriber.recv_timeout(Duration::from_millis(200)).unwrap()
    });
    let cloud = sample.payload();
    assert!(
        cloud.len() > 20_000 && cloud.len() <= 28_800,
        "{} points",
        cloud.len()
    );
    assert_eq!(cloud.header.to_header().unwrap().robot, "t2");
    assert!(cloud.points().iter().all(|p| p.ring < 16));
    // Zero copy: the points lie in a shared-memory mapping, not in this process's heap.
    let address = cloud.points().as_ptr() as usize;
    let maps = std::fs::read_to_string("/proc/self/maps").unwrap();
    let mapping = maps
        .lines()
        .find(|line| {
            let range = line.split_whitespace().next().unwrap();
            let (start, end) = range.split_once('-').unwrap();
            let (start, end) = (
                usize::from_str_radix(start, 16).unwrap(),
                usize::from_str_radix(end, 16).unwrap(),
            );
            (start..end).contains(&address)
        })
        .expect("the sample's address is mapped");
    assert!(mapping.contains("/dev/shm/"), "the cloud lies in {mapping}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_monitor_counts_garbage_and_keeps_receiving_good_messages() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let metrics_port = free_port();
    let mut monitor = Process::start(
        lidarfleet()
            .args([
                "monitor",
                "--listen",
                &endpoint,
                "--metrics-addr",
                &format!("127.0.0.1:{metrics_port}"),
                "--json",
            ])
            .stdout(std::process::Stdio::null()),
    );
    wait_for("the monitor's metrics", Duration::from_secs(30), || {
        scrape(metrics_port)
    });
    let session = open_session(&TransportOptions::peer(&["tcp/127.0.0.1:0"], &[&endpoint]))
        .await
        .unwrap();
    let metrics = Metrics::new("test", "t3");
    let robot = RobotId::new("t3").unwrap();
    let imu = Publisher::declare(&session, &topics::imu(&robot), &metrics)
        .await
        .unwrap();
    let junk = session
        .declare_publisher(keys::stream(&robot, "junk"))
        .await
        .unwrap();
    let good = |seq| Imu {
        header: Header::new("t3", "imu", seq, lidarfleet_bus::clock::now_ns()),
        linear_acceleration_mps2: [0.0, 0.0, 9.8],
        angular_velocity_radps: [0.0; 3],
    };
    let mut wrong_version = encode(&good(0)).unwrap();
    wrong_version[2] = 9;
    let mut trailing = encode(&good(0)).unwrap();
    trailing.push(0);
    wait_for("the monitor to match", Duration::from_secs(30), || {
        futures_block(imu.has_subscribers()).then_some(())
    });
    for seq in 0..20u64 {
        junk.put(b"not a lidarfleet message".to_vec())
            .await
            .unwrap();
        junk.put(wrong_version.clone()).await.unwrap();
        junk.put(trailing.clone()).await.unwrap();
        imu.put(&good(seq)).await.unwrap();
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let body = wait_for("the counts", Duration::from_secs(30), || {
        scrape(metrics_port).filter(|b| {
            metric(b, "lidarfleet_messages_in_total{stream=\"fleet/t3/imu\"}") == Some(20.0)
        })
    });
    assert_eq!(
        metric(
            &body,
            "lidarfleet_decode_errors_total{stream=\"fleet/t3/junk\",reason=\"bad_magic\"}"
        ),
        Some(20.0)
    );
    assert_eq!(
        metric(
            &body,
            "lidarfleet_decode_errors_total{stream=\"fleet/t3/junk\",reason=\"wrong_version\"}"
        ),
        Some(20.0)
    );
    // The monitor reads only headers, so trailing bytes after a good header pass as a message.
    assert!(monitor.is_running(), "the monitor survived");
}

fn futures_block<F: std::future::Future>(future: F) -> F::Output {
    tokio::task::block_in_place(|| tokio::runtime::Handle::current().block_on(future))
}

#[test]
fn a_simulator_killed_with_sigkill_restarts_over_its_stale_shared_memory() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let first_port = free_port();
    let mut first = sim("t4", ["--listen", &endpoint], first_port, &["--no-camera"]);
    wait_for("the first simulator", Duration::from_secs(30), || {
        scrape(first_port).filter(|b| {
            b.contains("lidarfleet_sim_rays_total{stream=\"fleet/t4/lidar/top/cloud\"}")
        })
    });
    first.kill_hard();
    let second_port = free_port();
    let _second = sim("t4", ["--listen", &endpoint], second_port, &["--no-camera"]);
    let body = wait_for(
        "the restarted simulator's clouds",
        Duration::from_secs(30),
        || {
            scrape(second_port).filter(|b| {
                metric(
                    b,
                    "lidarfleet_sim_rays_total{stream=\"fleet/t4/lidar/top/cloud\"}",
                )
                .unwrap_or(0.0)
                    > 0.0
            })
        },
    );
    // Whoever started first after the crash (this simulator, or any other lidarfleet process on
    // the host) removed the dead node: none is left.
    assert!(metric(&body, "lidarfleet_shm_stale_nodes_cleaned_total").is_some());
    let dead = lidarfleet_bus::shm::dead_node_names();
    assert!(
        !dead.iter().any(|n| n == "sim_t4"),
        "dead nodes left: {dead:?}"
    );
}

/// Simulators killed with SIGKILL at every moment of their start, some while they create their
/// iceoryx2 node, services or ports: what they leave does not stop the next one from serving
/// clouds through shared memory (before `bus::shm::cleanup`, a service whose creator died part
/// way hung in creation forever).
#[test]
fn simulators_killed_while_they_start_leave_nothing_that_stops_the_next() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    for delay_ms in (0..=600).step_by(15) {
        let mut killed = sim("t5", ["--listen", &endpoint], free_port(), &["--no-camera"]);
        std::thread::sleep(Duration::from_millis(delay_ms));
        killed.kill_hard();
    }
    let _sim = sim("t5", ["--listen", &endpoint], free_port(), &["--no-camera"]);
    let node = open_node(&format!("e2e_after_kills_{}", std::process::id())).unwrap();
    let key = keys::cloud(&RobotId::new("t5").unwrap(), "top");
    let subscriber = wait_for("the cloud service", Duration::from_secs(30), || {
        CloudSubscriber::create(&node, &key).ok()
    });
    let sample = wait_for("a cloud", Duration::from_secs(30), || {
        subscriber.recv_timeout(Duration::from_millis(200)).unwrap()
    });
    assert!(sample.payload().len() > 20_000);
}
