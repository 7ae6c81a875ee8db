//! `lidarfleet bench preprocess --kitti FILE --json`: our 3D pipeline (crop, 0.1 m voxel grid,
//! ground segmentation) on a KITTI frame, single thread, against Open3D's `voxel_down_sample` and
//! Patchwork++'s ground segmentation on the same frame in the same run
//! (`tests/reference/preprocess_peers.py`), and the agreement of the two ground segmentations:
//! the intersection over union of the original points each calls ground (ours: the points whose
//! voxel is ground).

use std::collections::HashSet;
use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use lidarfleet_proto::sensors::PointLabel;

#[derive(Debug, Args)]
pub struct PreprocessBenchArgs {
    /// A KITTI `.bin` frame (default: the shared data's 000000.bin).
    #[arg(long)]
    kitti: Option<PathBuf>,
    #[arg(long, default_value_t = 30)]
    runs: usize,
    #[arg(long, default_value_t = 0.1)]
    voxel_m: f64,
    /// The Python with open3d and pypatchworkpp (default: the project's reference environment).
    #[arg(long, env = "LIDARFLEET_PYTHON")]
    python: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

pub fn run(args: PreprocessBenchArgs) -> anyhow::Result<()> {
    // The pipeline: crop + voxel grid + ground (no outlier pass).
    let (path, points, mut pipeline) = super::kitti_frame(args.kitti, args.voxel_m)?;
    pipeline.process(points.iter().copied(), None);
    let mut times = Vec::with_capacity(args.runs);
    for _ in 0..args.runs {
        let started = Instant::now();
        std::hint::black_box(pipeline.process(points.iter().copied(), None));
        times.push(started.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    let ours_ms = super::percentile(&times, 0.5);
    let ours: HashSet<usize> = points
        .iter()
        .enumerate()
        .filter(|(_, p)| pipeline.label_of(p) == Some(PointLabel::Ground))
        .map(|(i, _)| i)
        .collect();

    let python = args
        .python
        .or_else(lidarfleet_formats::reference_python)
        .context("no reference Python (run scripts/setup.sh)")?;
    let script =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/reference/preprocess_peers.py");
    let output = Command::new(&python)
        .arg(&script)
        .arg(&path)
        .arg(args.runs.to_string())
        .arg(args.voxel_m.to_string())
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    anyhow::ensure!(output.status.success(), "the peers' benchmark failed (pip install open3d pypatchworkpp into the reference environment): {}", String::from_utf8_lossy(&output.stderr));
    // Patchwork++ prints a line of its own first; the figures are the last line.
    let text = String::from_utf8_lossy(&output.stdout);
    let peers: serde_json::Value = serde_json::from_str(text.lines().last().unwrap_or(""))
        .context("reading the peers' figures")?;
    let open3d_ms = peers["open3d_voxel_ms"]
        .as_f64()
        .context("open3d_voxel_ms")?;
    let patchwork_ms = peers["patchwork_ms"].as_f64().context("patchwork_ms")?;
    let theirs: HashSet<usize> = peers["patchwork_ground"]
        .as_array()
        .context("patchwork_ground")?
        .iter()
        .filter_map(|v| v.as_u64().map(|i| i as usize))
        .collect();
    let intersection = ours.intersection(&theirs).count();
    let union = ours.union(&theirs).count().max(1);
    let iou = intersection as f64 / union as f64;
    println!("| step | ms (median of {}) |\n|---|---:|", args.runs);
    println!(
        "| lidarfleet: crop + {} m voxel grid + ground | {ours_ms:.1} |",
        args.voxel_m
    );
    println!(
        "| Open3D voxel_down_sample ({} m) | {open3d_ms:.1} |",
        args.voxel_m
    );
    println!("| Patchwork++ estimateGround | {patchwork_ms:.1} |");
    println!(
        "ground points: ours {}, Patchwork++ {}, intersection over union {iou:.3}",
        ours.len(),
        theirs.len()
    );
    if args.json {
        println!(
            "{}",
            serde_json::json!({"points": points.len(), "ms_median": ours_ms, "open3d_voxel_ms": open3d_ms, "patchwork_ms": patchwork_ms, "ground_iou_vs_patchwork": iou})
        );
    }
    Ok(())
}
