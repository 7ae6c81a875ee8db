//! `eval localise --peer`: Open3D's point-to-point ICP on the same map, scans and starting
//! poses, run by `tests/reference/localise_peer.py` in the project's reference Python.

use std::path::PathBuf;

use anyhow::Context;
use lidarfleet_formats::rosmap::{Cell, OccupancyMap};

/// Runs the peer on `map`'s occupied cells and `problems` (each scan's points, start and
/// reference pose), prints its figures and adds them to `figures`.
pub(super) fn run(
    python: Option<PathBuf>,
    map: &OccupancyMap,
    problems: &[serde_json::Value],
    figures: &mut serde_json::Value,
) -> anyhow::Result<()> {
    let map_points: Vec<[f64; 2]> = (0..map.height)
        .flat_map(|j| (0..map.width).map(move |i| (i, j)))
        .filter(|&(i, j)| map.get(i, j) == Cell::Occupied)
        .map(|(i, j)| {
            let (x, y) = map.cell_centre(i, j);
            [x, y]
        })
        .collect();
    let file =
        std::env::temp_dir().join(format!("lidarfleet-localise-{}.json", std::process::id()));
    std::fs::write(
        &file,
        serde_json::json!({"map_points": map_points, "scans": problems}).to_string(),
    )?;
    let python = python
        .or_else(lidarfleet_formats::reference_python)
        .context("no reference Python (run scripts/setup.sh)")?;
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/reference/localise_peer.py");
    let output = std::process::Command::new(&python)
        .env("OMP_NUM_THREADS", "1")
        .arg(&script)
        .arg(&file)
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    let _ = std::fs::remove_file(&file);
    anyhow::ensure!(
        output.status.success(),
        "Open3D's run failed (LIDARFLEET_BENCH_PEERS=1 bash scripts/setup.sh installs it): {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let text = String::from_utf8_lossy(&output.stdout);
    let peer: serde_json::Value =
        serde_json::from_str(text.lines().last().unwrap_or("")).context("Open3D's figures")?;
    let f = |k: &str| peer[k].as_f64().unwrap_or(f64::NAN);
    println!(
        "| Open3D point-to-point ICP | median {:.4} m, p95 {:.4} m, {:.3} deg, failures {:.2} %, {:.3} ms per scan |",
        f("open3d_median_m"),
        f("open3d_p95_m"),
        f("open3d_median_deg"),
        f("open3d_fail_rate") * 100.0,
        f("open3d_ms_per_scan_median")
    );
    if let (Some(ours), Some(theirs)) = (figures.as_object_mut(), peer.as_object()) {
        ours.extend(theirs.clone());
    }
    Ok(())
}
