//! `lidarfleet bench safety --json`: decision latency through the real bus, from a scan's (or a
//! VLP-16 frame's) acquisition to the safety state published on it. A simulated robot, its
//! preprocess and its safety process run as separate processes on this host (labelled clouds
//! over iceoryx2, scans over iceoryx2 and Zenoh, states over Zenoh); this process subscribes to
//! the states. Each state carries
//! the age of every input when it was published, so the first state after a new frame of an
//! input carries that frame's decision latency.

use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use lidarfleet_bus::{open_session, Metrics, Subscriber, TransportOptions};
use lidarfleet_proto::{topics, RobotId};

use crate::demo::Children;

#[derive(Debug, Args)]
pub struct SafetyBenchArgs {
    /// How long to measure, after a few seconds of start-up.
    #[arg(long, default_value_t = 20.0)]
    duration_s: f64,
    /// Leave out the VLP-16 (push-broom scans only).
    #[arg(long)]
    no_lidar3d: bool,
    /// The simulator's `--lead-ms`: how far ahead of its stamp it casts a measurement (and holds
    /// it until then); 0 publishes after casting, the ray caster's time counted as latency.
    #[arg(long, default_value_t = 2.0)]
    sim_lead_ms: f64,
    #[arg(long)]
    json: bool,
}

pub async fn run(args: SafetyBenchArgs) -> anyhow::Result<()> {
    let endpoint = format!(
        "tcp/127.0.0.1:{}",
        lidarfleet_bus::ports::free_loopback_port()?
    );
    let session = open_session(&TransportOptions::peer(&[&endpoint], &[])).await?;
    let robot = format!("bench{}", std::process::id());
    let id = RobotId::new(&robot).context("robot id")?;
    let metrics = Metrics::new("bench", "base");
    let mut states = Subscriber::declare(&session, &topics::safety_state(&id), &metrics).await?;
    // Scans as they reach this host's shared-memory subscribers (as they reach preprocess), by
    // stamp: what the simulator itself adds before publishing (waking, and casting the rays where
    // it has not cast them ahead) and the transport are then told apart from the pipeline's share.
    let arrivals = std::sync::Arc::new(std::sync::Mutex::new(
        std::collections::HashMap::<u64, u64>::new(),
    ));
    let stop_scans = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let scan_thread = {
        let (writer, stop) = (arrivals.clone(), stop_scans.clone());
        let topic = topics::scan(&id, "front");
        let metrics = metrics.clone();
        std::thread::spawn(move || -> anyhow::Result<()> {
            let node =
                lidarfleet_bus::shm::open_node(&format!("bench_scans_{}", std::process::id()))?;
            let mut scans = lidarfleet_bus::local::HostSubscriber::create(&node, &topic, &metrics)?;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                if let Some(received) = scans.recv_timeout(Duration::from_millis(100))? {
                    let now = lidarfleet_bus::clock::now_ns();
                    writer
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .insert(received.message.header.stamp_ns, now);
                }
            }
            Ok(())
        })
    };
    let mut pipeline_ms: Vec<f64> = Vec::new();
    // VLP-16 frames as they reach this host's shared-memory subscribers (as they reach
    // preprocess).
    let cloud_arrivals = std::sync::Arc::new(std::sync::Mutex::new(std::collections::HashMap::<
        u64,
        u64,
    >::new()));
    let stop_clouds = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let cloud_thread = (!args.no_lidar3d).then(|| {
        let (writer, stop) = (cloud_arrivals.clone(), stop_clouds.clone());
        let key = topics::cloud(&id, "top").key().to_string();
        std::thread::spawn(move || -> anyhow::Result<()> {
            let node =
                lidarfleet_bus::shm::open_node(&format!("bench_clouds_{}", std::process::id()))?;
            let clouds = lidarfleet_bus::shm::CloudSubscriber::create(&node, &key)?;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                if let Some(sample) = clouds.recv_timeout(Duration::from_millis(100))? {
                    let now = lidarfleet_bus::clock::now_ns();
                    writer
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .insert(sample.header.stamp_ns, now);
                }
            }
            Ok(())
        })
    });
    let mut cloud_pipeline_ms: Vec<f64> = Vec::new();
    // From the stamp to the frame's arrival beside preprocess: the simulator's share and the
    // transport.
    let (mut delivery_ms, mut cloud_delivery_ms): (Vec<f64>, Vec<f64>) = (Vec::new(), Vec::new());
    let node = |process: &str| -> Vec<String> {
        [process, "--robot", &robot, "--connect", &endpoint]
            .iter()
            .map(|s| s.to_string())
            .collect()
    };
    let mut children = Children(Vec::new());
    let mut sim = node("sim");
    sim.extend([
        "--no-camera".to_string(),
        "--obey-safety".to_string(),
        "--lead-ms".to_string(),
        args.sim_lead_ms.to_string(),
    ]);
    let (mut preprocess, mut safety) = (node("preprocess"), node("safety"));
    if args.no_lidar3d {
        sim.push("--no-lidar3d".into());
    } else {
        preprocess.extend(["--cloud-sensor".to_string(), "top".to_string()]);
        safety.extend(["--cloud-sensor".to_string(), "top".to_string()]);
    }
    children.spawn("sim".into(), &sim)?;
    children.spawn("preprocess".into(), &preprocess)?;
    children.spawn("safety".into(), &safety)?;

    let (mut latencies, mut last_age): (Vec<Vec<f64>>, Vec<Option<f32>>) = (Vec::new(), Vec::new());
    // Per input, each measured frame's (acquisition, state published), ns.
    let mut spans: Vec<Vec<(u64, u64)>> = Vec::new();
    let mut names: Vec<String> = Vec::new();
    let warm_up = Duration::from_secs(4);
    let started = Instant::now();
    let mut probe = None;
    let mut counted = 0usize;
    let deadline = warm_up + Duration::from_secs_f64(args.duration_s);
    while started.elapsed() < deadline {
        let Ok(received) = tokio::time::timeout(Duration::from_secs(5), states.recv()).await else {
            anyhow::bail!("no safety state for 5 s");
        };
        let state = received?.message;
        if names.is_empty() {
            names = state.input_ages.iter().map(|a| a.input.clone()).collect();
            latencies = vec![Vec::new(); names.len()];
            spans = vec![Vec::new(); names.len()];
            last_age = vec![None; names.len()];
        }
        let measuring = started.elapsed() >= warm_up;
        if measuring && probe.is_none() {
            probe = Some(super::StallProbe::start());
        }
        counted += usize::from(measuring);
        for (i, age) in state.input_ages.iter().enumerate().take(names.len()) {
            // A younger input than in the previous state: a new frame triggered this state.
            if let (Some(now), Some(before)) = (age.age_ms, last_age[i]) {
                if now < before && measuring {
                    latencies[i].push(f64::from(now));
                    let frame_stamp = state
                        .header
                        .stamp_ns
                        .saturating_sub((f64::from(now) * 1e6) as u64);
                    spans[i].push((frame_stamp, state.header.stamp_ns));
                    let (table, into, delivery) = match names[i].as_str() {
                        "lidar/front/labelled" => (&arrivals, &mut pipeline_ms, &mut delivery_ms),
                        "lidar/top/labelled" => (
                            &cloud_arrivals,
                            &mut cloud_pipeline_ms,
                            &mut cloud_delivery_ms,
                        ),
                        _ => {
                            last_age[i] = age.age_ms;
                            continue;
                        }
                    };
                    let table = table.lock().unwrap_or_else(|e| e.into_inner());
                    // The age is rounded to f32 milliseconds: match within 20 us per 10 ms.
                    let tolerance = 20_000 + (f64::from(now) * 2e3) as u64;
                    if let Some((stamp, arrived)) = table
                        .iter()
                        .find(|(s, _)| s.abs_diff(frame_stamp) < tolerance)
                    {
                        into.push(state.header.stamp_ns.saturating_sub(*arrived) as f64 / 1e6);
                        delivery.push(arrived.saturating_sub(*stamp) as f64 / 1e6);
                    }
                }
            }
            last_age[i] = age.age_ms;
        }
    }
    let stalls = probe.map(super::StallProbe::finish);
    children.stop().await;
    stop_clouds.store(true, std::sync::atomic::Ordering::Relaxed);
    stop_scans.store(true, std::sync::atomic::Ordering::Relaxed);
    for (what, thread) in [("cloud", cloud_thread), ("scan", Some(scan_thread))] {
        match thread.map(|t| t.join()) {
            Some(Ok(Err(e))) => tracing::warn!("the {what} subscriber stopped: {e:#}"),
            Some(Err(_)) => tracing::warn!("the {what} subscriber panicked"),
            _ => {}
        }
    }
    let rate = counted as f64 / args.duration_s;
    println!("| input | frames | p50 (ms) | p99 (ms) | max (ms) |\n|---|---:|---:|---:|---:|");
    let mut figures = serde_json::Map::new();
    for (name, values) in names.iter().zip(&mut latencies) {
        if name == "odom" || values.is_empty() {
            continue;
        }
        values.sort_by(f64::total_cmp);
        let (p50, p99) = (
            super::percentile(values, 0.5),
            super::percentile(values, 0.99),
        );
        let max = values.last().copied().unwrap_or(0.0);
        println!(
            "| {name} | {} | {p50:.2} | {p99:.2} | {max:.2} |",
            values.len()
        );
        let short = name
            .trim_start_matches("lidar/")
            .trim_end_matches("/labelled");
        figures.insert(format!("{short}_p50_ms"), p50.into());
        figures.insert(
            format!("{short}_p90_ms"),
            super::percentile(values, 0.9).into(),
        );
        figures.insert(format!("{short}_p99_ms"), p99.into());
    }
    for (what, short, values) in [
        (
            "scan stamped -> received (simulator, shared memory)",
            "front_delivery",
            &mut delivery_ms,
        ),
        (
            "scan received -> state published (preprocess, iceoryx2, safety)",
            "front_pipeline",
            &mut pipeline_ms,
        ),
        (
            "VLP-16 frame stamped -> received (simulator, iceoryx2)",
            "top_delivery",
            &mut cloud_delivery_ms,
        ),
        (
            "VLP-16 frame received -> state published (preprocess, iceoryx2, safety)",
            "top_pipeline",
            &mut cloud_pipeline_ms,
        ),
    ] {
        if values.is_empty() {
            continue;
        }
        values.sort_by(f64::total_cmp);
        let (p50, p99) = (
            super::percentile(values, 0.5),
            super::percentile(values, 0.99),
        );
        println!(
            "| of it, {what} | {} | {p50:.2} | {p99:.2} | {:.2} |",
            values.len(),
            values.last().copied().unwrap_or(0.0)
        );
        figures.insert(format!("{short}_p50_ms"), p50.into());
        figures.insert(format!("{short}_p99_ms"), p99.into());
    }
    if let Some(stalls) = stalls.filter(|s| !s.late_ms.is_empty()) {
        let late = &stalls.late_ms;
        let (p50, p99) = (super::percentile(late, 0.5), super::percentile(late, 0.99));
        let max = late.last().copied().unwrap_or(0.0);
        let share = stalls.share_over(2.0);
        println!(
            "| the machine: a 1 ms sleep's lateness, beside the above | {} | {p50:.2} | {p99:.2} | {max:.2} |",
            late.len()
        );
        println!(
            "the machine froze its probes (one per CPU) {:.2} % of the time in stalls over 2 ms (p99 <= 2 ms needs well under 1 %)",
            share * 100.0
        );
        figures.insert("sleep_late_p99_ms".into(), p99.into());
        figures.insert("sleep_late_max_ms".into(), max.into());
        figures.insert("stalled_over_2ms_share".into(), share.into());
        if let Some(steal) = stalls.steal_share {
            println!(
                "the host took {:.1} % of the CPUs' time meanwhile (steal time, /proc/stat)",
                steal * 100.0
            );
            figures.insert("cpu_steal_share".into(), steal.into());
        }
        // A diagnostic, not the figure: the frames during which no CPU stalled, which tell the
        // code's own tail from the machine's. A frame's span starts when the simulator starts
        // on its last part: `--sim-lead-ms` (and a margin) before a scan's stamp, and for a
        // VLP-16 frame, whose slices are cast as the sensor turns (a late one caught up with the
        // next), 10 ms more: the last slices.
        for (name, frames) in names.iter().zip(&spans) {
            let before_ms = args.sim_lead_ms
                + if name == "lidar/front/labelled" {
                    3.0
                } else {
                    13.0
                };
            let before_ns = (before_ms * 1e6) as u64;
            let mut clear: Vec<f64> = frames
                .iter()
                .filter(|(start, end)| !stalls.overlaps(start.saturating_sub(before_ns), *end))
                .map(|(start, end)| end.saturating_sub(*start) as f64 / 1e6)
                .collect();
            if name == "odom" || clear.is_empty() {
                continue;
            }
            clear.sort_by(f64::total_cmp);
            let (p50, p99) = (
                super::percentile(&clear, 0.5),
                super::percentile(&clear, 0.99),
            );
            println!(
                "| {name}, the frames no CPU stalled during (diagnostic) | {} of {} | {p50:.2} | {p99:.2} | {:.2} |",
                clear.len(),
                frames.len(),
                clear.last().copied().unwrap_or(0.0)
            );
            let short = name
                .trim_start_matches("lidar/")
                .trim_end_matches("/labelled");
            figures.insert(format!("{short}_unstalled_frames"), clear.len().into());
            figures.insert(format!("{short}_unstalled_p99_ms"), p99.into());
        }
    }
    println!("safety states: {rate:.1} per second");
    figures.insert("states_per_s".into(), rate.into());
    if args.json {
        println!("{}", serde_json::Value::Object(figures));
    }
    Ok(())
}
