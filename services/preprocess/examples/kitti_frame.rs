//! Times the 3D pipeline on one KITTI frame (`cargo run --release -p lidarfleet-preprocess
//! --example kitti_frame -- FILE`): a quick loop for working on the pipeline itself. The
//! comparison with Open3D and Patchwork++ is `lidarfleet bench preprocess`.

#![allow(clippy::unwrap_used)]

use lidarfleet_preprocess::cloud3d::{Cloud3d, Cloud3dConfig};
use lidarfleet_proto::sensors::Point;

fn main() {
    let path = std::env::args()
        .nth(1)
        .expect("usage: kitti_frame FILE.bin");
    let bytes = std::fs::read(&path).unwrap();
    let points: Vec<Point> = bytes
        .chunks_exact(16)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes(c[i * 4..i * 4 + 4].try_into().unwrap());
            Point {
                x_m: f(0),
                y_m: f(1),
                z_m: f(2),
                intensity: f(3),
                ring: 0,
                label: lidarfleet_proto::sensors::PointLabel::Unlabelled,
            }
        })
        .collect();
    let mut pipeline = Cloud3d::new(Cloud3dConfig {
        z_m: 1.73,
        body_radius_m: 2.7,
        max_range_m: 80.0,
        voxel_m: 0.1,
        min_neighbours: 0,
        ..Cloud3dConfig::default()
    })
    .unwrap();
    let mut times: Vec<f64> = (0..60)
        .map(|_| {
            let started = std::time::Instant::now();
            std::hint::black_box(pipeline.process(points.iter().copied(), None));
            started.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    times.sort_by(f64::total_cmp);
    println!(
        "{} points: median {:.2} ms, min {:.2} ms",
        points.len(),
        times[30],
        times[0]
    );
}
