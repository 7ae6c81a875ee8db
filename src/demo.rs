//! `lidarfleet demo`: a simulated fleet on this machine: per robot a simulator, an ingest
//! process (IMU vibration), a preprocess process (push-broom and 3D pipelines), a safety
//! process whose speed limit the simulated robot obeys and a localiser tracking the robot in
//! the world's map from where it starts, plus a monitor (which also says how far each
//! localiser is from the simulator's ground truth).
//!
//! The monitor listens on a loopback port; every simulator connects to it (Zenoh peers; no
//! router, no multicast). Ctrl-C reaches every child (same process group) and each shuts down
//! cleanly; with `--duration-s` the demo sends SIGTERM itself. A child that dies ends the demo
//! with an error. At the end it prints each child's CPU use and peak resident memory (shared
//! memory counted apart), sampled once a second after the first second.

use std::process::Stdio;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use lidarfleet_bus::metrics::ProcessUsage;
use tokio::process::{Child, Command};

#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Robots to simulate (r1, r2, ...).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=32))]
    pub robots: u16,
    /// Stop after this many seconds (run until Ctrl-C otherwise).
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// The monitor prints JSON lines instead of tables.
    #[arg(long)]
    pub json: bool,
    /// Metrics ports: the monitor on this one, robot i's processes above it.
    #[arg(long, default_value_t = 9100)]
    pub metrics_base_port: u16,
    /// Loopback port the monitor's Zenoh peer listens on (0 picks a free one).
    #[arg(long, default_value_t = 0)]
    pub zenoh_port: u16,
    /// Leave out the 3D LiDAR (lighter on small machines).
    #[arg(long)]
    pub no_lidar3d: bool,
}

pub(crate) struct Children(pub(crate) Vec<(String, Child)>);

/// A directory of its own holding the world's map while the demo runs, removed after.
struct MapDir {
    dir: std::path::PathBuf,
    map: std::path::PathBuf,
}

impl MapDir {
    fn new(world: &lidarfleet_sim::world::World) -> anyhow::Result<Self> {
        let dir = std::env::temp_dir().join(format!("lidarfleet-demo-{}", std::process::id()));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let map = dir.join("office.yaml");
        world
            .map
            .save(&map)
            .with_context(|| format!("writing {}", map.display()))?;
        Ok(Self { dir, map })
    }
}

impl Drop for MapDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// What a child used while the demo ran.
#[derive(Debug, Default, Clone)]
struct Usage {
    first: Option<(Instant, ProcessUsage)>,
    last: Option<(Instant, ProcessUsage)>,
    peak_resident_bytes: u64,
    peak_private_bytes: u64,
    peak_shared_bytes: u64,
}

impl Usage {
    fn sample(&mut self, pid: u32) {
        let Some(now) = ProcessUsage::read_pid(&pid.to_string()) else {
            return;
        };
        let at = Instant::now();
        self.first.get_or_insert((at, now));
        self.last = Some((at, now));
        self.peak_resident_bytes = self.peak_resident_bytes.max(now.resident_bytes);
        self.peak_shared_bytes = self.peak_shared_bytes.max(now.shared_bytes);
        self.peak_private_bytes = self
            .peak_private_bytes
            .max(now.resident_bytes.saturating_sub(now.shared_bytes));
    }

    /// CPU use between the first and last sample, in percent of one core.
    fn cpu_percent(&self) -> f64 {
        match (self.first, self.last) {
            (Some((t0, u0)), Some((t1, u1))) if t1 > t0 => {
                100.0 * (u1.cpu_seconds - u0.cpu_seconds) / (t1 - t0).as_secs_f64()
            }
            _ => 0.0,
        }
    }
}

fn print_usage(names: &[String], usage: &[Usage], json: bool) {
    let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
    eprintln!("| process | CPU (% of a core) | peak resident (MiB) | of it shared memory (MiB) | peak private (MiB) |");
    eprintln!("|---|---:|---:|---:|---:|");
    for (name, u) in names.iter().zip(usage) {
        eprintln!(
            "| {name} | {:.1} | {:.1} | {:.1} | {:.1} |",
            u.cpu_percent(),
            mib(u.peak_resident_bytes),
            mib(u.peak_shared_bytes),
            mib(u.peak_private_bytes)
        );
        if json {
            println!(
                "{}",
                serde_json::json!({"process": name, "cpu_percent": u.cpu_percent(), "resident_mib": mib(u.peak_resident_bytes),
                    "shared_memory_mib": mib(u.peak_shared_bytes), "private_mib": mib(u.peak_private_bytes)})
            );
        }
    }
}

impl Children {
    pub(crate) fn spawn(&mut self, name: String, args: &[String]) -> anyhow::Result<()> {
        let exe = std::env::current_exe().context("locating the lidarfleet binary")?;
        let mut command = Command::new(exe);
        command.args(args).stdin(Stdio::null()).kill_on_drop(true);
        // SAFETY: prctl(PR_SET_PDEATHSIG) is async-signal-safe and touches no memory of the
        // parent; it makes the kernel send SIGTERM to the child when the demo dies, however it
        // dies (even SIGKILL), so no child outlives it.
        unsafe {
            command.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
        let child = command
            .spawn()
            .with_context(|| format!("starting {name}"))?;
        tracing::info!(name, pid = child.id(), "started");
        self.0.push((name, child));
        Ok(())
    }

    /// SIGTERM to every child still running, then wait up to 5 s each before killing it.
    pub(crate) async fn stop(&mut self) {
        for (_, child) in &self.0 {
            if let Some(pid) = child.id() {
                // SAFETY: kill(2) on a pid we own, with a valid signal number; no memory involved.
                unsafe {
                    libc::kill(pid as libc::pid_t, libc::SIGTERM);
                }
            }
        }
        for (name, child) in &mut self.0 {
            match tokio::time::timeout(Duration::from_secs(5), child.wait()).await {
                Ok(Ok(status)) => tracing::info!(name = name.as_str(), %status, "stopped"),
                _ => {
                    tracing::warn!(name = name.as_str(), "did not stop within 5 s; killing it");
                    let _ = child.kill().await;
                }
            }
        }
    }

    /// Resolves with the name of the first child that exits.
    async fn first_exit(&mut self) -> (String, std::io::Result<std::process::ExitStatus>) {
        let waits = self.0.iter_mut().map(|(name, child)| {
            let name = name.clone();
            Box::pin(async move { (name, child.wait().await) })
        });
        futures_select_all(waits).await
    }
}

async fn futures_select_all<F: std::future::Future + Unpin>(
    futures: impl Iterator<Item = F>,
) -> F::Output {
    let mut futures: Vec<F> = futures.collect();
    std::future::poll_fn(move |cx| {
        for future in &mut futures {
            if let std::task::Poll::Ready(output) = std::pin::Pin::new(future).poll(cx) {
                return std::task::Poll::Ready(output);
            }
        }
        std::task::Poll::Pending
    })
    .await
}

pub async fn run(args: DemoArgs) -> anyhow::Result<()> {
    let mut shutdown =
        lidarfleet_bus::lifecycle::Shutdown::install().context("installing signal handlers")?;
    let port = if args.zenoh_port == 0 {
        lidarfleet_bus::ports::free_loopback_port()?
    } else {
        args.zenoh_port
    };
    let rendezvous = format!("tcp/127.0.0.1:{port}");
    // The simulated world's walls as a ROS map, for the localisers.
    let world =
        lidarfleet_sim::world::World::from_config(&lidarfleet_sim::SimConfig::default().world)
            .context("building the simulated world")?;
    let maps = MapDir::new(&world)?;
    let mut children = Children(Vec::new());
    let mut monitor = vec![
        "monitor".to_string(),
        "--listen".into(),
        rendezvous.clone(),
        "--metrics-addr".into(),
        format!("127.0.0.1:{}", args.metrics_base_port),
    ];
    if args.json {
        monitor.push("--json".into());
    }
    children.spawn("monitor".into(), &monitor)?;
    for index in 0..args.robots {
        let robot = format!("r{}", index + 1);
        // Robot i's k-th process (sim, ingest, preprocess, safety, localise) serves its metrics
        // on base + 1 + k * robots + i.
        let process = |k: u16, name: &str, extra: &[&str]| -> Vec<String> {
            let port = args.metrics_base_port + 1 + k * args.robots + index;
            [name, "--robot", &robot, "--connect", &rendezvous]
                .into_iter()
                .chain(["--metrics-addr", &format!("127.0.0.1:{port}")])
                .chain(extra.iter().copied())
                .map(String::from)
                .collect()
        };
        let fleet_index = index.to_string();
        let mut sim = vec!["--fleet-index", &fleet_index, "--obey-safety"];
        if args.no_lidar3d {
            sim.push("--no-lidar3d");
        }
        children.spawn(format!("sim {robot}"), &process(0, "sim", &sim))?;
        let ingest = ["--vibration-window-s", "2"];
        children.spawn(format!("ingest {robot}"), &process(1, "ingest", &ingest))?;
        let preprocess: &[&str] = if args.no_lidar3d {
            &[]
        } else {
            &["--cloud-sensor", "top"]
        };
        children.spawn(
            format!("preprocess {robot}"),
            &process(2, "preprocess", preprocess),
        )?;
        children.spawn(format!("safety {robot}"), &process(3, "safety", &[]))?;
        let start = world.start_pose(usize::from(index));
        let initial_pose = format!(
            "--initial-pose={},{},{}",
            start.x_m,
            start.y_m,
            start.yaw_rad.to_degrees()
        );
        let map = maps.map.display().to_string();
        // The simulator's walls are solid cells, hit at their faces.
        let localise = ["--map", &map, "--walls", "at-faces", &initial_pose];
        children.spawn(
            format!("localise {robot}"),
            &process(4, "localise", &localise),
        )?;
    }
    eprintln!(
        "lidarfleet demo: {n} robot(s); metrics on http://127.0.0.1:PORT/metrics: monitor {b}, robot i's simulator {b} + 1 + i, ingest {b} + 1 + {n} + i, preprocess {b} + 1 + {two_n} + i, safety {b} + 1 + {three_n} + i, localise {b} + 1 + {four_n} + i; Ctrl-C stops",
        n = args.robots, b = args.metrics_base_port, two_n = 2 * args.robots, three_n = 3 * args.robots, four_n = 4 * args.robots
    );
    let duration = args
        .duration_s
        .map(Duration::from_secs_f64)
        .unwrap_or(Duration::MAX);
    let deadline = tokio::time::sleep(duration);
    tokio::pin!(deadline);
    let names: Vec<String> = children.0.iter().map(|(name, _)| name.clone()).collect();
    let pids: Vec<Option<u32>> = children.0.iter().map(|(_, child)| child.id()).collect();
    let mut usage = vec![Usage::default(); names.len()];
    let mut sampler = tokio::time::interval(Duration::from_secs(1));
    // The first second is start-up (session, shared memory); measure steady state after it.
    sampler.tick().await;
    sampler.tick().await;
    let outcome = loop {
        tokio::select! {
            _ = &mut deadline => break Ok(()),
            _ = shutdown.wait() => break Ok(()),
            (name, status) = children.first_exit() => break Err(anyhow::anyhow!("{name} exited early: {status:?}")),
            _ = sampler.tick() => {
                for (u, pid) in usage.iter_mut().zip(&pids) {
                    if let Some(pid) = pid {
                        u.sample(*pid);
                    }
                }
            }
        }
    };
    children.stop().await;
    print_usage(&names, &usage, args.json);
    outcome
}
