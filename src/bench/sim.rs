//! Simulator throughput: rays cast per second by each sensor model in the built-in office,
//! single thread, from a robot in the corridor.

use std::time::Instant;

use clap::Args;
use lidarfleet_proto::localisation::Pose2;
use lidarfleet_sim::sensors::{Lidar2dConfig, Lidar3dConfig};
use lidarfleet_sim::world::{World, WorldConfig};
use rand::SeedableRng;

#[derive(Debug, Args)]
pub struct SimBenchArgs {
    #[arg(long)]
    json: bool,
    /// Seconds per sensor.
    #[arg(long, default_value_t = 2.0)]
    seconds: f64,
}

pub fn run(args: SimBenchArgs) -> anyhow::Result<()> {
    let world = World::from_config(&WorldConfig::office())?;
    let scene = world.scene(3.0, Vec::new());
    let pose = Pose2 {
        x_m: 8.0,
        y_m: 6.2,
        yaw_rad: 0.1,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let lidar2d = Lidar2dConfig::default();
    let lidar3d = Lidar3dConfig::default();
    let mut results = Vec::new();
    let time = |f: &mut dyn FnMut() -> usize| {
        let started = Instant::now();
        let mut rays = 0usize;
        let mut frames = 0usize;
        while started.elapsed().as_secs_f64() < args.seconds {
            rays += f();
            frames += 1;
        }
        let elapsed = started.elapsed().as_secs_f64();
        (rays as f64 / elapsed, frames as f64 / elapsed)
    };
    let (rays, frames) = time(&mut || {
        let _ = lidar2d.scan(&scene, &pose, 0, &mut rng);
        lidar2d.beams
    });
    results.push((
        "lidar2d (UTM-30LX, push-broom 25 deg)",
        "lidar2d",
        rays,
        frames,
        lidar2d.rate_hz,
    ));
    let (rays, frames) = time(&mut || {
        let mut n = 0;
        lidar3d.scan_into(&scene, &pose, 0, &mut rng, |_| n += 1);
        lidar3d.rays_per_frame()
    });
    results.push(("lidar3d (VLP-16)", "lidar3d", rays, frames, lidar3d.rate_hz));
    println!("| sensor | rays/s | frames/s | x real time |");
    println!("|---|---:|---:|---:|");
    for (name, _, rays, frames, rate) in &results {
        println!(
            "| {name} | {rays:.0} | {frames:.1} | {:.1} |",
            frames / rate
        );
    }
    if args.json {
        for (_, sensor, rays, frames, rate) in &results {
            println!(
                "{}",
                serde_json::json!({"sensor": sensor, "rays_per_s": rays, "frames_per_s": frames, "real_time_factor": frames / rate})
            );
        }
    }
    Ok(())
}
