//! Cloud hand-off: the latency a consumer on the same host sees for a 124,668-point cloud (the
//! KITTI frame), from the moment the producer's cloud is complete to the moment the consumer can
//! read it, over iceoryx2 (our `CloudPublisher` / `CloudSubscriber`) and over Zenoh (our typed
//! `Publisher` / `Subscriber`, peer to peer on loopback TCP: encode, send, receive, decode).
//!
//! The iceoryx2 producer writes the points into the loaned sample before the clock starts (that
//! is producing, not handing over); the Zenoh producer's clock starts before encoding.

use std::time::Duration;

use anyhow::Context;
use clap::Args;
use lidarfleet_bus::clock::now_ns;
use lidarfleet_bus::shm::{open_node, CloudPublisher, CloudSubscriber};
use lidarfleet_bus::{open_session, Metrics, Publisher, Subscriber, TransportOptions};
use lidarfleet_proto::sensors::PointCloud;
use lidarfleet_proto::shm::ShmPoint;
use lidarfleet_proto::{topics, Frame, Header, RobotId};

use super::percentile;

#[derive(Debug, Args)]
pub struct HandoffBenchArgs {
    /// Clouds handed over per transport.
    #[arg(long, default_value_t = 200)]
    samples: usize,
    #[arg(long)]
    json: bool,
}

pub async fn run(args: HandoffBenchArgs) -> anyhow::Result<()> {
    let data = lidarfleet_formats::shared_data_dir()
        .context("the KITTI frame is read from the shared data")?;
    let points = lidarfleet_formats::kitti::parse(&std::fs::read(data.join("kitti/000000.bin"))?)?;
    let robot = RobotId::new(format!("bench{}", std::process::id() % 10_000))?;
    let metrics = Metrics::new("bench", robot.as_str());

    // iceoryx2.
    let key = lidarfleet_proto::keys::cloud(&robot, "kitti");
    let node = open_node("bench_handoff")?;
    let publisher = CloudPublisher::create(&node, &key)?;
    let subscriber = CloudSubscriber::create(&node, &key)?;
    let (to_main, from_reader) = std::sync::mpsc::channel::<f64>();
    let (stop, stopped) = std::sync::mpsc::channel::<()>();
    let reader = std::thread::spawn(move || {
        while stopped.try_recv().is_err() {
            if let Ok(Some(sample)) = subscriber.recv_timeout(Duration::from_millis(50)) {
                let cloud = sample.payload();
                let latency_us = now_ns().saturating_sub(cloud.header.stamp_ns) as f64 / 1e3;
                std::hint::black_box(cloud.points().len());
                let _ = to_main.send(latency_us);
            }
        }
    });
    let mut shm_latencies = Vec::with_capacity(args.samples);
    for seq in 0..args.samples + 5 {
        let header = Header::new(robot.as_str(), "lidar/kitti", seq as u64, 0);
        publisher.publish(&header, Frame::Sensor, |cloud| {
            for p in &points {
                let _ = cloud.push(ShmPoint::from(p));
            }
            cloud.header.stamp_ns = now_ns();
        })?;
        let latency = from_reader
            .recv_timeout(Duration::from_secs(2))
            .context("iceoryx2 cloud lost")?;
        if seq >= 5 {
            shm_latencies.push(latency);
        }
    }
    let _ = stop.send(());
    let _ = reader.join();

    // Zenoh, peer to peer.
    let endpoint = format!(
        "tcp/127.0.0.1:{}",
        lidarfleet_bus::ports::free_loopback_port()?
    );
    let a = open_session(&TransportOptions::peer(&[&endpoint], &[])).await?;
    let b = open_session(&TransportOptions::peer(&["tcp/127.0.0.1:0"], &[&endpoint])).await?;
    let topic = topics::cloud(&robot, "kitti");
    let mut zenoh_subscriber = Subscriber::<PointCloud>::declare(&b, &topic, &metrics).await?;
    let zenoh_publisher = Publisher::declare(&a, &topic, &metrics).await?;
    while !zenoh_publisher.has_subscribers().await {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut message = PointCloud {
        header: Header::new(robot.as_str(), "lidar/kitti", 0, 0),
        frame: Frame::Sensor,
        points: points.clone(),
    };
    let mut zenoh_latencies = Vec::with_capacity(args.samples);
    for seq in 0..args.samples + 5 {
        message.header.seq = seq as u64;
        message.header.stamp_ns = now_ns();
        zenoh_publisher.put(&message).await?;
        let received = tokio::time::timeout(Duration::from_secs(5), zenoh_subscriber.recv())
            .await
            .context("Zenoh cloud lost")??;
        if seq >= 5 {
            zenoh_latencies.push(received.latency_s * 1e6);
        }
    }
    for l in [&mut shm_latencies, &mut zenoh_latencies] {
        l.sort_by(f64::total_cmp);
    }
    let row = |name: &str, l: &[f64]| (name.to_string(), percentile(l, 0.5), percentile(l, 0.99));
    let rows = [
        row("iceoryx2", &shm_latencies),
        row("zenoh-peer", &zenoh_latencies),
    ];
    println!("| transport | points | p50 (us) | p99 (us) |");
    println!("|---|---:|---:|---:|");
    for (name, p50, p99) in &rows {
        println!("| {name} | {} | {p50:.1} | {p99:.1} |", points.len());
    }
    if args.json {
        for (name, p50, p99) in &rows {
            println!(
                "{}",
                serde_json::json!({"transport": name, "points": points.len(), "p50_us": p50, "p99_us": p99})
            );
        }
    }
    let _ = (a.close().await, b.close().await);
    Ok(())
}
