//! `lidarfleet bench ...`: measurements that go into docs/BENCHMARKS.md. Timings are printed,
//! never asserted.

use clap::Subcommand;

mod fleet;
mod handoff;
mod hazards;
mod preprocess;
mod pushbroom;
mod safety;
mod sim;
mod transport;
mod vlp16;

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// How many robots at full sensor rate one base station (router + monitor) keeps up with.
    Fleet(fleet::FleetBenchArgs),
    /// Latency and throughput of iceoryx2, Zenoh peer-to-peer and Zenoh through a router.
    Transport(transport::TransportBenchArgs),
    /// Rays per second of each simulated sensor, single thread.
    Sim(sim::SimBenchArgs),
    /// Latency of handing a 124,668-point cloud to a consumer on this host: iceoryx2 and Zenoh.
    Handoff(handoff::HandoffBenchArgs),
    /// The 3D pipeline on a KITTI frame against Open3D and Patchwork++, with ground agreement.
    Preprocess(preprocess::PreprocessBenchArgs),
    /// Ground + DBSCAN + minimum-area boxes on a KITTI frame, against Open3D.
    Hazards(hazards::HazardsBenchArgs),
    /// Safety decision latency through the bus, scan (and VLP-16 frame) to published state.
    Safety(safety::SafetyBenchArgs),
    /// Push-broom pipeline time per 1081-beam scan.
    Pushbroom(pushbroom::PushBroomBenchArgs),
    /// VLP-16 decoding throughput, ours against velodyne-decoder on the same recording.
    Vlp16(vlp16::Vlp16BenchArgs),
}

pub async fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Transport(args) => transport::run(args).await,
        BenchCommand::Fleet(args) => fleet::run(args).await,
        BenchCommand::Sim(args) => sim::run(args),
        BenchCommand::Vlp16(args) => vlp16::run(args),
        BenchCommand::Handoff(args) => handoff::run(args).await,
        BenchCommand::Pushbroom(args) => pushbroom::run(args),
        BenchCommand::Preprocess(args) => preprocess::run(args),
        BenchCommand::Hazards(args) => hazards::run(args),
        BenchCommand::Safety(args) => safety::run(args).await,
    }
}

/// A KITTI frame (`--kitti`, or the shared data's `kitti/000000.bin`) and the 3D pipeline both
/// KITTI benches run on it: the Velodyne 1.73 m above the road, the car's own returns within
/// 2.7 m (Patchwork++'s minimum range), an 80 m crop, `voxel_m` voxels, no outlier pass.
fn kitti_frame(
    kitti: Option<std::path::PathBuf>,
    voxel_m: f64,
) -> anyhow::Result<(
    std::path::PathBuf,
    Vec<lidarfleet_proto::sensors::Point>,
    lidarfleet_preprocess::cloud3d::Cloud3d,
)> {
    use anyhow::Context;
    let path = match kitti {
        Some(p) => p,
        None => lidarfleet_formats::shared_data_dir()
            .context("no shared data; pass --kitti")?
            .join("kitti/000000.bin"),
    };
    let points = lidarfleet_formats::kitti::parse(
        &std::fs::read(&path).with_context(|| path.display().to_string())?,
    )?;
    let pipeline = lidarfleet_preprocess::cloud3d::Cloud3d::new(
        lidarfleet_preprocess::cloud3d::Cloud3dConfig {
            z_m: 1.73,
            body_radius_m: 2.7,
            max_range_m: 80.0,
            voxel_m,
            min_neighbours: 0,
            ..Default::default()
        },
    )?;
    Ok((path, points, pipeline))
}

/// Nearest-rank percentile of sorted values.
fn percentile(sorted: &[f64], q: f64) -> f64 {
    lidarfleet_monitor::percentile(sorted, q)
}

/// How late this machine wakes a thread that asks to sleep 1 ms, sampled by one thread pinned
/// to each CPU for as long as the probe lives: the floor under any latency measured in the same
/// run. A virtual machine whose virtual CPUs the host deschedules (seen here: tens of
/// milliseconds, whatever the guest runs) shows it in the probe's tail and its frozen spans.
struct StallProbe {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    threads: Vec<std::thread::JoinHandle<Vec<(u64, u64)>>>,
    cpu_times: Option<CpuTimes>,
}

/// The machine's CPU time by kind since boot, from the first line of `/proc/stat` (Linux), in
/// clock ticks: what a virtual machine's host took away ("steal") beside what ran.
#[derive(Debug, Clone, Copy)]
struct CpuTimes {
    steal: u64,
    total: u64,
}

impl CpuTimes {
    fn read() -> Option<Self> {
        let stat = std::fs::read_to_string("/proc/stat").ok()?;
        let fields: Vec<u64> = stat
            .lines()
            .next()?
            .strip_prefix("cpu ")?
            .split_whitespace()
            .map(|f| f.parse().ok())
            .collect::<Option<_>>()?;
        // user nice system idle iowait irq softirq steal (guest times are within user's).
        Some(Self {
            steal: *fields.get(7)?,
            total: fields.iter().take(8).sum(),
        })
    }

    /// The share of all CPUs' time from `self` to `later` that the host took.
    fn steal_share_until(&self, later: &Self) -> Option<f64> {
        let total = later.total.checked_sub(self.total)?;
        (total > 0).then(|| later.steal.saturating_sub(self.steal) as f64 / total as f64)
    }
}

/// A wake-up later than this counts as a stall (its span is kept).
const STALL_NS: u64 = 1_000_000;

impl StallProbe {
    fn start() -> Self {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let threads = (0..cpus)
            .map(|cpu| {
                let flag = stop.clone();
                std::thread::spawn(move || {
                    pin_to_cpu(cpu);
                    // (when the wake-up was due, when it came), ns on the bus clock.
                    let mut wakes = Vec::new();
                    let asked = std::time::Duration::from_millis(1);
                    while !flag.load(std::sync::atomic::Ordering::Relaxed) {
                        let due = lidarfleet_bus::clock::now_ns() + asked.as_nanos() as u64;
                        std::thread::sleep(asked);
                        wakes.push((due, lidarfleet_bus::clock::now_ns()));
                    }
                    wakes
                })
            })
            .collect();
        Self {
            stop,
            threads,
            cpu_times: CpuTimes::read(),
        }
    }

    /// Stops the probe.
    fn finish(self) -> Stalls {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let wakes: Vec<(u64, u64)> = self
            .threads
            .into_iter()
            .flat_map(|t| t.join().unwrap_or_default())
            .collect();
        let mut late_ms: Vec<f64> = wakes
            .iter()
            .map(|(due, woke)| woke.saturating_sub(*due) as f64 / 1e6)
            .collect();
        late_ms.sort_by(f64::total_cmp);
        let frozen = wakes
            .into_iter()
            .filter(|(due, woke)| woke.saturating_sub(*due) > STALL_NS)
            .collect();
        let steal_share = self
            .cpu_times
            .zip(CpuTimes::read())
            .and_then(|(before, after)| before.steal_share_until(&after));
        Stalls {
            late_ms,
            frozen,
            steal_share,
        }
    }
}

/// Keeps the calling thread on `cpu` (Linux); elsewhere, or if refused, it runs where it is put.
fn pin_to_cpu(cpu: usize) {
    #[cfg(target_os = "linux")]
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET writes inside it, and
    // sched_setaffinity(0, ...) only reads it, for the calling thread.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        let _ = libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
    }
    #[cfg(not(target_os = "linux"))]
    let _ = cpu;
}

/// What a [`StallProbe`] saw.
struct Stalls {
    /// Each wake-up's lateness in ms, sorted.
    late_ms: Vec<f64>,
    /// The spans (from due to woken, ns) of the wake-ups later than [`STALL_NS`].
    frozen: Vec<(u64, u64)>,
    /// The share of the CPUs' time the host took meanwhile, where the system tells.
    steal_share: Option<f64>,
}

impl Stalls {
    /// The share of the probes' time spent in wake-ups later than `over_ms`: a latency of at
    /// most `over_ms` at the 99th percentile needs this well under 1 %.
    fn share_over(&self, over_ms: f64) -> f64 {
        let total: f64 = self.late_ms.iter().map(|l| l + 1.0).sum();
        let stalled: f64 = self.late_ms.iter().filter(|&&l| l > over_ms).sum();
        if total > 0.0 {
            // (An empty sum is -0.0.)
            (stalled / total).max(0.0)
        } else {
            0.0
        }
    }

    /// Whether a probe on any CPU was stalled at some time in `start..end` (ns).
    fn overlaps(&self, start: u64, end: u64) -> bool {
        self.frozen
            .iter()
            .any(|(due, woke)| *woke > start && *due < end)
    }
}
