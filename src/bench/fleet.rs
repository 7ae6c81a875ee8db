//! `lidarfleet bench fleet`: how many robots one base station keeps up with at full sensor rate.
//!
//! The base station is what `compose.yaml` runs there: a `lidarfleet router` process and a
//! `lidarfleet monitor` process subscribed to `fleet/**` (each as its own process). Each robot is
//! a Zenoh session of this process, connected to the router as a robot is, publishing what one
//! simulated robot of the deployment sends at its rates and sizes: 1081-beam scans at 40 Hz,
//! VLP-16 clouds (28,800 points) at 10 Hz, their labelled voxel clouds (8,000 points) at 10 Hz,
//! floor projections (500 points) at 40 Hz, odometry at 50 Hz, IMU at 100 Hz, safety states at
//! 90 Hz: about 6.5 MB/s and 330 messages a second per robot. Messages are real ones, encoded
//! as the processes encode them, stamped at sending.
//!
//! For each fleet size the monitor's own report gives what arrived, the sequence gaps and the
//! latency percentiles (acquisition to receipt), and the router's and monitor's `/metrics` give
//! their CPU use. A size is kept up with when at least 99 % of the messages arrive and the worst
//! second's p99 latency stays under 100 ms. This machine runs the robots too: the table says how
//! much of its two cores each part took, which is what limits it.

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use lidarfleet_bus::clock::now_ns;
use lidarfleet_bus::{open_session, Metrics, Mode, Publisher, TransportOptions};
use lidarfleet_proto::safety::{InputAge, SafetyDecision, SafetyState};
use lidarfleet_proto::sensors::{Imu, LaserScan, Point, PointCloud, PointLabel, WheelOdometry};
use lidarfleet_proto::{topics, Frame, Header, RobotId};

#[derive(Debug, Args)]
pub struct FleetBenchArgs {
    /// Fleet sizes to measure, in order.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,6,8")]
    pub robots: Vec<u16>,
    /// Seconds measured per size (after 3 s of warm-up).
    #[arg(long, default_value_t = 10.0)]
    pub duration_s: f64,
    /// Print one JSON object per size after the table, and a last line with the result.
    #[arg(long)]
    pub json: bool,
}

/// One size's figures.
#[derive(Debug, Clone, serde::Serialize)]
struct Outcome {
    robots: u16,
    sent: u64,
    received: u64,
    lost: u64,
    delivered: f64,
    mb_per_s: f64,
    p50_ms: f64,
    p99_ms: f64,
    router_cores: f64,
    monitor_cores: f64,
    robots_cores: f64,
    kept_up: bool,
}

/// A child process killed when dropped.
struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

pub async fn run(args: FleetBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(!args.robots.is_empty(), "--robots: no fleet size");
    anyhow::ensure!(args.duration_s > 0.0, "--duration-s must be positive");
    let exe = std::env::current_exe().context("locating the lidarfleet binary")?;
    let port = lidarfleet_bus::ports::free_loopback_port()?;
    let (router_metrics, monitor_metrics) = (
        lidarfleet_bus::ports::free_loopback_port()?,
        lidarfleet_bus::ports::free_loopback_port()?,
    );
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let _router = KillOnDrop(
        Command::new(&exe)
            .args(["router", "--listen", &endpoint])
            .args(["--metrics-addr", &format!("127.0.0.1:{router_metrics}")])
            .env("LIDARFLEET_LOG", "warn")
            .stdout(Stdio::null())
            .spawn()
            .context("starting the router")?,
    );
    let mut monitor = KillOnDrop(
        Command::new(&exe)
            .args(["monitor", "--zenoh-mode", "client", "--connect", &endpoint])
            .args(["--json", "--interval-s", "1", "--window-s", "1"])
            .args(["--metrics-addr", &format!("127.0.0.1:{monitor_metrics}")])
            .env("LIDARFLEET_LOG", "warn")
            .stdout(Stdio::piped())
            .spawn()
            .context("starting the monitor")?,
    );
    let reports = follow_reports(monitor.0.stdout.take().context("monitor output")?);
    wait_until(|| scrape_cpu(monitor_metrics).is_some(), "the monitor").await?;

    let mut outcomes = Vec::new();
    for &robots in &args.robots {
        let outcome = measure(
            robots,
            &endpoint,
            &args,
            &reports,
            [router_metrics, monitor_metrics],
        )
        .await?;
        println!(
            "{:>3} robots: {:>6.1} % delivered, {:>5.1} MB/s, p50 {:>6.2} ms, p99 {:>7.2} ms, \
             router {:.2} / monitor {:.2} / robots {:.2} cores{}",
            outcome.robots,
            outcome.delivered * 100.0,
            outcome.mb_per_s,
            outcome.p50_ms,
            outcome.p99_ms,
            outcome.router_cores,
            outcome.monitor_cores,
            outcome.robots_cores,
            if outcome.kept_up {
                ""
            } else {
                "  (not kept up)"
            }
        );
        outcomes.push(outcome);
    }
    let largest = outcomes
        .iter()
        .filter(|o| o.kept_up)
        .map(|o| o.robots)
        .max();
    match largest {
        Some(n) => println!("largest fleet kept up with: {n} robots"),
        None => println!("no fleet size was kept up with"),
    }
    if args.json {
        for outcome in &outcomes {
            println!("{}", serde_json::to_string(outcome)?);
        }
        println!(
            "{}",
            serde_json::json!({ "largest_fleet_kept_up": largest })
        );
    }
    Ok(())
}

/// The monitor's per-second reports: per stream, the latest (received, lost) and every second's
/// (p50, p99), for streams of the fleet being measured.
#[derive(Debug, Default)]
struct Reports {
    totals: HashMap<String, (u64, u64)>,
    percentiles: Vec<(String, f64, f64)>,
}

fn follow_reports(stdout: std::process::ChildStdout) -> Arc<Mutex<Reports>> {
    let reports = Arc::new(Mutex::new(Reports::default()));
    let filling = reports.clone();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            let Ok(value) = serde_json::from_str::<serde_json::Value>(&line) else {
                continue;
            };
            let Some(stream) = value["stream"].as_str() else {
                continue;
            };
            let mut reports = filling.lock().unwrap_or_else(|e| e.into_inner());
            let count = |name: &str| value[name].as_u64().unwrap_or(0);
            reports
                .totals
                .insert(stream.to_string(), (count("received"), count("lost")));
            if let (Some(p50), Some(p99)) = (value["p50_ms"].as_f64(), value["p99_ms"].as_f64()) {
                reports.percentiles.push((stream.to_string(), p50, p99));
            }
        }
    });
    reports
}

async fn measure(
    robots: u16,
    endpoint: &str,
    args: &FleetBenchArgs,
    reports: &Arc<Mutex<Reports>>,
    [router_metrics, monitor_metrics]: [u16; 2],
) -> anyhow::Result<Outcome> {
    // Each size gets its own robot names, so the monitor's counts start from nothing.
    let names: Vec<RobotId> = (0..robots)
        .map(|k| RobotId::new(format!("n{robots}-b{k}")))
        .collect::<Result<_, _>>()?;
    let sent = Arc::new(AtomicU64::new(0));
    let bytes = Arc::new(AtomicU64::new(0));
    let counting = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut tasks = Vec::new();
    let mut sessions = Vec::new();
    for robot in &names {
        let options = TransportOptions {
            mode: Mode::Client,
            connect: vec![endpoint.to_string()],
            ..Default::default()
        };
        let session = open_session(&options).await?;
        tasks.extend(robot_streams(&session, robot, &sent, &bytes, &counting).await?);
        sessions.push(session);
    }
    tokio::time::sleep(Duration::from_secs(3)).await;
    let prefix = format!("fleet/n{robots}-");
    let totals = |reports: &Reports| -> (u64, u64) {
        reports
            .totals
            .iter()
            .filter(|(k, _)| k.starts_with(&prefix))
            .fold((0, 0), |(r, l), (_, (r2, l2))| (r + r2, l + l2))
    };
    let started_totals = totals(&reports.lock().unwrap_or_else(|e| e.into_inner()));
    let percentiles_from = reports
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .percentiles
        .len();
    let cpu_before = (
        scrape_cpu(router_metrics),
        scrape_cpu(monitor_metrics),
        own_cpu_s(),
    );
    counting.store(true, Ordering::SeqCst);
    let started = Instant::now();
    tokio::time::sleep(Duration::from_secs_f64(args.duration_s)).await;
    counting.store(false, Ordering::SeqCst);
    let elapsed = started.elapsed().as_secs_f64();
    let cpu_after = (
        scrape_cpu(router_metrics),
        scrape_cpu(monitor_metrics),
        own_cpu_s(),
    );
    for task in &tasks {
        task.abort();
    }
    // Let what is in flight arrive and the monitor report it.
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let (ended_totals, mut p50s, p99s) = {
        let reports = reports.lock().unwrap_or_else(|e| e.into_inner());
        let (mut p50s, mut p99s) = (Vec::new(), Vec::new());
        for (stream, p50, p99) in &reports.percentiles[percentiles_from..] {
            if stream.starts_with(&prefix) {
                p50s.push(*p50);
                p99s.push(*p99);
            }
        }
        (totals(&reports), p50s, p99s)
    };
    for session in sessions {
        let _ = session.close().await;
    }
    let sent = sent.load(Ordering::SeqCst);
    // Delivery from the monitor's own counts over the same reports: what arrived, and what the
    // sequence numbers say never did. (Its reports come once a second, so its window is not
    // exactly the one `sent` counts over.)
    let received = ended_totals.0.saturating_sub(started_totals.0);
    let lost = ended_totals.1.saturating_sub(started_totals.1);
    let delivered = if received + lost == 0 {
        0.0
    } else {
        received as f64 / (received + lost) as f64
    };
    p50s.sort_by(f64::total_cmp);
    let p50 = p50s.get(p50s.len() / 2).copied().unwrap_or(f64::NAN);
    let p99 = p99s.iter().copied().fold(f64::NAN, f64::max);
    let cores = |before: Option<f64>, after: Option<f64>| match (before, after) {
        (Some(b), Some(a)) => (a - b) / elapsed,
        _ => f64::NAN,
    };
    let kept_up = delivered >= 0.99 && p99 < 100.0;
    Ok(Outcome {
        robots,
        sent,
        received,
        lost,
        delivered,
        mb_per_s: bytes.load(Ordering::SeqCst) as f64 / elapsed / 1e6,
        p50_ms: p50,
        p99_ms: p99,
        router_cores: cores(cpu_before.0, cpu_after.0),
        monitor_cores: cores(cpu_before.1, cpu_after.1),
        robots_cores: cores(cpu_before.2, cpu_after.2),
        kept_up,
    })
}

/// Starts one robot's publishers, each at its rate; they count messages and bytes while
/// `counting` is set.
async fn robot_streams(
    session: &zenoh::Session,
    robot: &RobotId,
    sent: &Arc<AtomicU64>,
    bytes: &Arc<AtomicU64>,
    counting: &Arc<std::sync::atomic::AtomicBool>,
) -> anyhow::Result<Vec<tokio::task::JoinHandle<()>>> {
    let metrics = Metrics::new("bench", robot.as_str());
    let id = robot.as_str().to_string();
    let counters = (sent.clone(), bytes.clone(), counting.clone());
    let mut tasks = Vec::new();
    macro_rules! stream {
        ($topic:expr, $hz:expr, $make:expr) => {{
            let publisher = Publisher::declare(session, &$topic, &metrics).await?;
            let make = $make;
            let id = id.clone();
            let (sent, bytes, counting) = counters.clone();
            tasks.push(tokio::spawn(async move {
                let mut ticker = tokio::time::interval(Duration::from_secs_f64(1.0 / $hz));
                let mut seq = 0u64;
                loop {
                    ticker.tick().await;
                    let message = make(Header::new(&id, "bench", seq, now_ns()));
                    let Ok(encoded) = lidarfleet_proto::encode(&message) else {
                        return;
                    };
                    let len = encoded.len() as u64;
                    if publisher.put_encoded(encoded).await.is_ok()
                        && counting.load(Ordering::SeqCst)
                    {
                        sent.fetch_add(1, Ordering::Relaxed);
                        bytes.fetch_add(len, Ordering::Relaxed);
                    }
                    seq += 1;
                }
            }));
        }};
    }
    stream!(topics::scan(robot, "front"), 40.0, scan);
    stream!(topics::cloud(robot, "top"), 10.0, |h| cloud(h, 28_800));
    stream!(topics::labelled(robot, "top"), 10.0, |h| cloud(h, 8_000));
    stream!(topics::projected(robot, "front"), 40.0, |h| cloud(h, 500));
    stream!(topics::odometry(robot), 50.0, odometry);
    stream!(topics::imu(robot), 100.0, imu);
    stream!(topics::safety_state(robot), 90.0, safety_state);
    Ok(tasks)
}

fn scan(header: Header) -> LaserScan {
    let beams = 1081;
    LaserScan {
        header,
        angle_min_rad: -135f32.to_radians(),
        angle_increment_rad: 270f32.to_radians() / (beams - 1) as f32,
        time_increment_s: 1.0 / 40.0 / 1440.0,
        range_min_m: 0.02,
        range_max_m: 30.0,
        ranges_m: (0..beams).map(|k| 1.0 + (k % 97) as f32 * 0.031).collect(),
        intensities: (0..beams).map(|k| (k % 251) as f32).collect(),
    }
}

fn cloud(header: Header, points: usize) -> PointCloud {
    PointCloud {
        header,
        frame: Frame::Sensor,
        points: (0..points)
            .map(|k| Point {
                x_m: (k % 211) as f32 * 0.05,
                y_m: (k % 173) as f32 * -0.04,
                z_m: (k % 16) as f32 * 0.1,
                intensity: (k % 255) as f32,
                ring: (k % 16) as u16,
                label: PointLabel::Kept,
            })
            .collect(),
    }
}

fn odometry(header: Header) -> WheelOdometry {
    WheelOdometry {
        header,
        x_m: 1.0,
        y_m: 2.0,
        yaw_rad: 0.3,
        linear_mps: 0.8,
        angular_radps: 0.05,
    }
}

fn imu(header: Header) -> Imu {
    Imu {
        header,
        linear_acceleration_mps2: [0.01, -0.02, 9.81],
        angular_velocity_radps: [0.0, 0.0, 0.05],
    }
}

fn safety_state(header: Header) -> SafetyState {
    SafetyState {
        header,
        decision: SafetyDecision::Go,
        speed_limit_mps: 1.0,
        reason: "Path is clear.".into(),
        nearest_hazard: None,
        input_ages: ["lidar/front/labelled", "lidar/top/labelled", "odom"]
            .into_iter()
            .map(|input| InputAge {
                input: input.into(),
                age_ms: Some(12.0),
            })
            .collect(),
    }
}

/// `lidarfleet_process_cpu_seconds` of the process serving metrics on `port`.
fn scrape_cpu(port: u16) -> Option<f64> {
    lidarfleet_bus::metrics::scrape(port)?
        .lines()
        .find_map(|line| {
            line.strip_prefix("lidarfleet_process_cpu_seconds ")?
                .trim()
                .parse()
                .ok()
        })
}

/// This process's user + system CPU seconds (the simulated robots).
fn own_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let fields: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let ticks: f64 = fields.get(11)?.parse::<f64>().ok()? + fields.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

async fn wait_until(mut ready: impl FnMut() -> bool, what: &str) -> anyhow::Result<()> {
    let started = Instant::now();
    while !ready() {
        anyhow::ensure!(
            started.elapsed() < Duration::from_secs(30),
            "{what} did not start"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Ok(())
}
