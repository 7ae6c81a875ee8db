//! `lidarfleet`: every lidarfleet process, and the tools around them.
//!
//! One binary, one subcommand per process (`sim`, `monitor`, `router`, and each service as it
//! lands), so a robot or a container image carries a single executable. Each process module
//! under [`nodes`] is thin: it parses its options, wires a pure core from `services/` to the
//! bus, and does nothing else. `main` only sets up logging and calls the subcommand.

mod bench;
mod certs;
mod convert;
mod demo;
mod experiment;
mod localise_cli;
mod mirror_design;
mod node;
mod nodes;
mod recording;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "lidarfleet",
    version,
    about = "LiDAR perception for fleets of mobile robots"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run a simulated fleet on this machine: per robot a simulator, ingest and preprocess, plus a
    /// monitor, as separate processes.
    Demo(demo::DemoArgs),
    /// Put real sensors (VLP-16 over UDP, Hokuyo over SCIP 2.0) and recorded files on the bus;
    /// servo sweeps and IMU vibration.
    Ingest(nodes::ingest::IngestArgs),
    /// Turn raw scans and clouds into labelled points and floor-plane projections.
    Preprocess(nodes::preprocess::PreprocessArgs),
    /// Go / slow / stop for one robot from its labelled clouds and odometry; stops on any
    /// missing or stale input.
    Safety(nodes::safety::SafetyArgs),
    /// The robot's pose in a ROS map from its projected scans and odometry (tracking from an
    /// initial pose).
    Localise(nodes::localise::LocaliseArgs),
    /// Tell a robot's localiser where the robot is (as RViz's 2D Pose Estimate): it starts
    /// again from there.
    SetPose(nodes::localise::SetPoseArgs),
    /// Simulate robots, their sensors and their world, and publish what the sensors measure.
    Sim(nodes::sim::SimArgs),
    /// Print every stream's rate, latency percentiles and losses once a second.
    Monitor(nodes::monitor::MonitorArgs),
    /// A Zenoh router (the base station's), built on the same zenoh as every process.
    Router(nodes::router::RouterArgs),
    /// Make the fleet's certificates: an authority, and one identity each for the router, every
    /// robot and every base-station service (mutual TLS, access control by name).
    Certs(certs::CertsArgs),
    /// Record every stream under `fleet/**` to an MCAP file (opens in Foxglove).
    Record(recording::RecordArgs),
    /// Play an MCAP recording back onto the bus.
    Replay(recording::ReplayArgs),
    /// Convert between file formats (VLP-16 raw or pcap to PCD per revolution, KITTI to PCD,
    /// CARMEN to CSV, ...).
    Convert(convert::ConvertArgs),
    /// Maps: build a ROS map from a scan log with poses.
    #[command(subcommand)]
    Map(localise_cli::MapCommand),
    /// Evaluations on real data (localisation on CARMEN logs).
    #[command(subcommand)]
    Eval(localise_cli::EvalCommand),
    /// Experiments in the simulator (the push-broom tilt sweep).
    #[command(subcommand)]
    Experiment(experiment::ExperimentCommand),
    /// Solve the orientation of mirrors that fold a 3D LiDAR's rays onto the floor ahead, and
    /// print the mirror size and floor area each gives.
    MirrorDesign(mirror_design::MirrorDesignArgs),
    /// Measure against named peers: transport, simulator, VLP-16 decoding, cloud hand-off,
    /// preprocessing.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
}

fn init_logging() {
    let filter =
        tracing_subscriber::EnvFilter::try_from_env("LIDARFLEET_LOG").unwrap_or_else(|_| {
            tracing_subscriber::EnvFilter::new("info,zenoh=warn,zenoh_transport=warn")
        });
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    init_logging();
    // iceoryx2 logs to stderr on its own; keep it to errors unless IOX2_LOG_LEVEL says otherwise.
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Error);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    runtime.block_on(async move {
        match cli.command {
            Command::Demo(args) => demo::run(args).await,
            Command::Ingest(args) => {
                node::serve("ingest", args.node.clone(), |ctx| {
                    nodes::ingest::run(ctx, args)
                })
                .await
            }
            Command::Preprocess(args) => {
                node::serve("preprocess", args.node.clone(), |ctx| {
                    nodes::preprocess::run(ctx, args)
                })
                .await
            }
            Command::Safety(args) => {
                node::serve("safety", args.node.clone(), |ctx| {
                    nodes::safety::run(ctx, args)
                })
                .await
            }
            Command::Localise(args) => {
                node::serve("localise", args.node.clone(), |ctx| {
                    nodes::localise::run(ctx, args)
                })
                .await
            }
            Command::SetPose(args) => nodes::localise::set_pose(args).await,
            Command::Sim(args) => {
                node::serve("sim", args.node.clone(), |ctx| nodes::sim::run(ctx, args)).await
            }
            Command::Monitor(args) => {
                node::serve("monitor", args.node.clone(), |ctx| {
                    nodes::monitor::run(ctx, args)
                })
                .await
            }
            Command::Router(args) => nodes::router::run(args).await,
            Command::Bench(command) => bench::run(command).await,
            Command::Convert(args) => convert::run(args),
            Command::Certs(args) => certs::run(args),
            Command::MirrorDesign(args) => mirror_design::run(args),
            Command::Experiment(command) => experiment::run(command),
            Command::Map(localise_cli::MapCommand::Build(args)) => localise_cli::map_build(args),
            Command::Eval(localise_cli::EvalCommand::Localise(args)) => {
                localise_cli::eval_localise(args)
            }
            Command::Eval(localise_cli::EvalCommand::LocaliseSim(args)) => {
                localise_cli::eval_localise_sim(args)
            }
            Command::Record(args) => {
                node::serve("record", args.node.clone(), |ctx| {
                    recording::record(ctx, args)
                })
                .await
            }
            Command::Replay(args) => {
                node::serve("replay", args.node.clone(), |ctx| {
                    recording::replay(ctx, args)
                })
                .await
            }
        }
    })
}
