//! `lidarfleet bench ...`: measurements that go into docs/BENCHMARKS.md. Timings are printed,
//! never asserted.

use clap::Subcommand;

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
        BenchCommand::Sim(args) => sim::run(args),
        BenchCommand::Vlp16(args) => vlp16::run(args),
        BenchCommand::Handoff(args) => handoff::run(args).await,
        BenchCommand::Pushbroom(args) => pushbroom::run(args),
        BenchCommand::Preprocess(args) => preprocess::run(args),
        BenchCommand::Hazards(args) => hazards::run(args),
        BenchCommand::Safety(args) => safety::run(args).await,
    }
}

/// Nearest-rank percentile of sorted values.
fn percentile(sorted: &[f64], q: f64) -> f64 {
    lidarfleet_monitor::percentile(sorted, q)
}
