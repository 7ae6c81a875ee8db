//! `lidarfleet bench hazards` keeps the contract its issue gives for its last line, on the real
//! KITTI frame. The peer (Open3D) is stood in for by a script printing its line, so that the test
//! needs no Open3D; the figures themselves belong in docs/BENCHMARKS.md, not in a test.

#![allow(clippy::unwrap_used)]

mod common;

use common::{last_json, lidarfleet, stdout_of};
use lidarfleet_formats::shared_data_dir;

#[test]
fn the_hazards_bench_ends_with_one_json_line_of_its_figures() {
    let Some(data) = shared_data_dir() else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("lidarfleet-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let peer = dir.join("peer");
    std::fs::write(
        &peer,
        "#!/bin/sh\necho '{\"open3d_ms\": 100.0, \"open3d_clusters\": 7}'\n",
    )
    .unwrap();
    std::fs::set_permissions(&peer, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    let stdout = stdout_of(
        lidarfleet()
            .args(["bench", "hazards", "--json", "--runs", "2", "--kitti"])
            .arg(data.join("kitti/000000.bin"))
            .arg("--python")
            .arg(&peer),
    );
    std::fs::remove_dir_all(&dir).unwrap();
    let last = last_json(&stdout);
    // The frame's points (KITTI's 000000.bin: 124,668), the peer's figure passed through, and a
    // ratio that is the two medians'.
    assert_eq!(last["points"], 124_668, "{stdout}");
    assert_eq!(last["open3d_ms"], 100.0);
    let ours = last["ms_median"].as_f64().unwrap();
    let ratio = last["ratio"].as_f64().unwrap();
    assert!((ratio - 100.0 / ours).abs() < 1e-9 * ratio, "{last}");
    assert!(last["hazards"].as_u64().unwrap() > 0, "{last}");
    // The two stages' medians: both measured, neither beyond what the whole could hold (the
    // medians of the parts of two runs need not add up to the whole's).
    for stage in ["preprocess_ms_median", "hazards_ms_median"] {
        let ms = last[stage].as_f64().unwrap();
        assert!(ms > 0.0 && ms <= 2.0 * ours, "{last}");
    }
}
