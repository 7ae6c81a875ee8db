//! `lidarfleet bench hazards --kitti FILE --json`: the safety pipeline's heavy part on a KITTI
//! frame, single thread: our 3D preprocessing (crop, 0.1 m voxel grid, ground), DBSCAN on what is
//! not ground and a minimum-area box per cluster, against Open3D's voxel grid + `segment_plane` +
//! `cluster_dbscan` on the same frame in the same run (`tests/reference/hazards_peer.py`, one
//! OpenMP thread), with the same DBSCAN radius and minimum.

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use lidarfleet_safety::corridor::Corridor;
use lidarfleet_safety::hazards::{Detector, HazardParams};

#[derive(Debug, Args)]
pub struct HazardsBenchArgs {
    /// A KITTI `.bin` frame (default: the shared data's 000000.bin).
    #[arg(long)]
    kitti: Option<PathBuf>,
    #[arg(long, default_value_t = 20)]
    runs: usize,
    #[arg(long, default_value_t = 0.1)]
    voxel_m: f64,
    /// DBSCAN radius and minimum points (ours and Open3D's).
    #[arg(long, default_value_t = 0.5)]
    eps_m: f64,
    #[arg(long, default_value_t = 10)]
    min_points: usize,
    /// The Python with open3d (default: the project's reference environment).
    #[arg(long, env = "LIDARFLEET_PYTHON")]
    python: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

pub fn run(args: HazardsBenchArgs) -> anyhow::Result<()> {
    let (path, points, mut pipeline) = super::kitti_frame(args.kitti, args.voxel_m)?;
    let mut detector = Detector::new(HazardParams {
        eps_m: args.eps_m,
        min_points: args.min_points,
        // Everything that is not ground, as Open3D clusters it.
        max_height_m: f64::INFINITY,
        ..HazardParams::default()
    });
    let corridor = Corridor::new(1.0, 30.0, 5.0, 0.0);
    let mut hazards = 0;
    // Per run: the whole (ms), and of it the preprocessing (the rest is the hazards: DBSCAN,
    // boxes, the floor step), so that a machine's figure says where its time went.
    let mut times: Vec<(f64, f64)> = Vec::with_capacity(args.runs);
    // Half the runs before Open3D's and half after, so that a slow spell of a shared machine
    // weighs on both sides alike rather than on ours alone.
    let mut measure = |runs: usize, times: &mut Vec<(f64, f64)>| {
        for _ in 0..runs {
            let started = Instant::now();
            let out = pipeline.process(points.iter().copied(), None);
            let preprocessed = started.elapsed();
            hazards = std::hint::black_box(detector.detect(&out.labelled, &corridor, 2.0)).len();
            times.push((
                started.elapsed().as_secs_f64() * 1e3,
                preprocessed.as_secs_f64() * 1e3,
            ));
        }
    };
    measure(1, &mut Vec::new()); // the first run grows the buffers
    measure(args.runs.div_ceil(2), &mut times);

    let python = args
        .python
        .or_else(lidarfleet_formats::reference_python)
        .context("no reference Python (run scripts/setup.sh)")?;
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/reference/hazards_peer.py");
    let output = Command::new(&python)
        .env("OMP_NUM_THREADS", "1")
        .arg(&script)
        .arg(&path)
        .arg(args.runs.to_string())
        .arg(args.voxel_m.to_string())
        .arg(args.eps_m.to_string())
        .arg(args.min_points.to_string())
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    anyhow::ensure!(
        output.status.success(),
        "Open3D's benchmark failed (LIDARFLEET_BENCH_PEERS=1 bash scripts/setup.sh installs it): {}",
        String::from_utf8_lossy(&output.stderr)
    );
    measure(args.runs / 2, &mut times);
    let sorted = |stage: fn(&(f64, f64)) -> f64| {
        let mut v: Vec<f64> = times.iter().map(stage).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let (totals, preprocessing) = (sorted(|t| t.0), sorted(|t| t.1));
    let hazards_only = sorted(|t| t.0 - t.1);
    let ours_ms = super::percentile(&totals, 0.5);
    let ours_min_ms = totals.first().copied().unwrap_or(f64::NAN);
    let (preprocess_ms, hazards_ms) = (
        super::percentile(&preprocessing, 0.5),
        super::percentile(&hazards_only, 0.5),
    );
    let text = String::from_utf8_lossy(&output.stdout);
    let peer: serde_json::Value = serde_json::from_str(text.lines().last().unwrap_or(""))
        .context("reading Open3D's figures")?;
    let open3d_ms = peer["open3d_ms"].as_f64().context("open3d_ms")?;
    let open3d_clusters = peer["open3d_clusters"].as_u64().unwrap_or(0);
    let ratio = open3d_ms / ours_ms;
    println!(
        "| pipeline ({} points, one thread) | ms (median of {}) | clusters |\n|---|---:|---:|",
        points.len(),
        args.runs
    );
    println!(
        "| lidarfleet: crop + {} m voxels + zone ground + DBSCAN ({} m, {}) + min-area boxes | {ours_ms:.1} | {hazards} |",
        args.voxel_m, args.eps_m, args.min_points
    );
    println!(
        "| Open3D: voxel_down_sample + segment_plane + cluster_dbscan | {open3d_ms:.1} | {open3d_clusters} |"
    );
    println!(
        "Open3D / lidarfleet: {ratio:.1}x (our fastest run: {ours_min_ms:.1} ms; medians: preprocessing {preprocess_ms:.1} ms, hazards {hazards_ms:.1} ms)"
    );
    if args.json {
        println!(
            "{}",
            serde_json::json!({"points": points.len(), "ms_median": ours_ms, "ms_min": ours_min_ms, "preprocess_ms_median": preprocess_ms, "hazards_ms_median": hazards_ms, "open3d_ms": open3d_ms, "ratio": ratio, "hazards": hazards})
        );
    }
    Ok(())
}
