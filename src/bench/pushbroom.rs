//! Push-broom pipeline time per scan: a 1081-beam UTM-30LX scan of the simulated office, taken
//! from the corridor, through `PushBroom::process`, single thread.

use std::time::Instant;

use clap::Args;
use lidarfleet_preprocess::pushbroom::{PushBroom, PushBroomConfig};
use lidarfleet_proto::localisation::Pose2;
use lidarfleet_proto::Header;
use lidarfleet_sim::sensors::Lidar2dConfig;
use lidarfleet_sim::world::{World, WorldConfig};
use rand::SeedableRng;

use super::percentile;

#[derive(Debug, Args)]
pub struct PushBroomBenchArgs {
    #[arg(long, default_value_t = 20_000)]
    scans: usize,
    #[arg(long)]
    json: bool,
}

pub fn run(args: PushBroomBenchArgs) -> anyhow::Result<()> {
    let world = World::from_config(&WorldConfig::office())?;
    let lidar = Lidar2dConfig::default();
    let pose = Pose2 {
        x_m: 8.0,
        y_m: 6.2,
        yaw_rad: 0.0,
    };
    let sweep = lidar.scan(
        &world.scene(0.0, Vec::new()),
        &pose,
        0,
        &mut rand_chacha::ChaCha8Rng::seed_from_u64(1),
    );
    let scan = lidar.message(Header::new("r1", "lidar/front", 0, 0), sweep);
    let mut pipeline = PushBroom::new(PushBroomConfig::default())?;
    pipeline.process(&scan);
    let mut times = Vec::with_capacity(args.scans);
    for _ in 0..args.scans {
        let started = Instant::now();
        std::hint::black_box(pipeline.process(std::hint::black_box(&scan)));
        times.push(started.elapsed().as_secs_f64() * 1e6);
    }
    times.sort_by(f64::total_cmp);
    let (p50, p99) = (percentile(&times, 0.5), percentile(&times, 0.99));
    println!("| pipeline | beams | p50 (us) | p99 (us) |\n|---|---:|---:|---:|\n| push-broom | {} | {p50:.1} | {p99:.1} |", scan.ranges_m.len());
    if args.json {
        println!(
            "{}",
            serde_json::json!({"beams": scan.ranges_m.len(), "p50_us": p50, "p99_us": p99})
        );
    }
    Ok(())
}
