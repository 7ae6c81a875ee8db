//! Occupancy grids from scans with poses (for `lidarfleet map build` and the evaluation's
//! reference maps): each beam clears the cells it crosses and marks the cell it ends in, in
//! log-odds, then cells are read as ROS map_server reads them (occupied above p = 0.65, free
//! below 0.196, unknown between).

use lidarfleet_formats::rosmap::{Cell, OccupancyMap};
use lidarfleet_proto::localisation::Pose2;

/// One scan: where the laser was, and its beams as (angle in the laser frame, range).
#[derive(Debug, Clone, PartialEq)]
pub struct PosedScan {
    /// When it was taken (seconds; the log's timestamp), to match relations by.
    pub stamp_s: f64,
    pub pose: Pose2,
    pub beams: Vec<(f64, f64)>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapParams {
    pub resolution_m: f64,
    /// Beams at or beyond this (no return) and under `min_range_m` are skipped.
    pub max_range_m: f64,
    pub min_range_m: f64,
    /// Margin around the scanned area.
    pub margin_m: f64,
}

impl Default for MapParams {
    fn default() -> Self {
        Self {
            resolution_m: 0.05,
            max_range_m: 40.0,
            min_range_m: 0.05,
            margin_m: 1.0,
        }
    }
}

const HIT: f32 = 0.85;
const MISS: f32 = -0.4;
const CLAMP: f32 = 5.0;

/// The grid the scans describe.
pub fn build(scans: &[PosedScan], params: &MapParams) -> Option<OccupancyMap> {
    let usable = |r: f64| r >= params.min_range_m && r < params.max_range_m && r.is_finite();
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for s in scans {
        let (sin, cos) = s.pose.yaw_rad.sin_cos();
        let mut grow = |x: f64, y: f64| {
            lo = [lo[0].min(x), lo[1].min(y)];
            hi = [hi[0].max(x), hi[1].max(y)];
        };
        grow(s.pose.x_m, s.pose.y_m);
        for &(a, r) in s.beams.iter().filter(|b| usable(b.1)) {
            let (bs, bc) = a.sin_cos();
            grow(
                s.pose.x_m + r * (cos * bc - sin * bs),
                s.pose.y_m + r * (sin * bc + cos * bs),
            );
        }
    }
    if !lo[0].is_finite() {
        return None;
    }
    let res = params.resolution_m;
    let origin = [lo[0] - params.margin_m, lo[1] - params.margin_m];
    let width = ((hi[0] - origin[0] + params.margin_m) / res).ceil() as usize;
    let height = ((hi[1] - origin[1] + params.margin_m) / res).ceil() as usize;
    let mut odds = vec![0f32; width * height];
    let cell = |x: f64, y: f64| -> Option<usize> {
        let (i, j) = (
            ((x - origin[0]) / res).floor(),
            ((y - origin[1]) / res).floor(),
        );
        (i >= 0.0 && j >= 0.0 && (i as usize) < width && (j as usize) < height)
            .then(|| j as usize * width + i as usize)
    };
    for s in scans {
        let (sin, cos) = s.pose.yaw_rad.sin_cos();
        for &(a, r) in s.beams.iter().filter(|b| usable(b.1)) {
            let (bs, bc) = a.sin_cos();
            let (dx, dy) = (cos * bc - sin * bs, sin * bc + cos * bs);
            // Free along the beam (half-cell steps), up to a cell short of the end.
            let steps = ((r - res) / (res / 2.0)).max(0.0) as usize;
            let mut last = usize::MAX;
            for k in 0..steps {
                let t = k as f64 * res / 2.0;
                if let Some(c) = cell(s.pose.x_m + dx * t, s.pose.y_m + dy * t) {
                    if c != last {
                        odds[c] = (odds[c] + MISS).max(-CLAMP);
                        last = c;
                    }
                }
            }
            if let Some(c) = cell(s.pose.x_m + dx * r, s.pose.y_m + dy * r) {
                odds[c] = (odds[c] + HIT - MISS).min(CLAMP);
            }
        }
    }
    // p = 1 / (1 + exp(-l)): 0.65 is l = 0.619, 0.196 is l = -1.41.
    let cells = odds
        .into_iter()
        .map(|l| {
            if l > 0.619 {
                Cell::Occupied
            } else if l < -1.41 {
                Cell::Free
            } else {
                Cell::Unknown
            }
        })
        .collect();
    Some(OccupancyMap {
        width,
        height,
        resolution_m: res,
        origin_x_m: origin[0],
        origin_y_m: origin[1],
        origin_yaw_rad: 0.0,
        cells,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scan_of_a_wall_marks_the_wall_and_clears_the_way() {
        // A laser at the origin looking along +x at a wall 3 m away, 20 times.
        let scan = PosedScan {
            stamp_s: 0.0,
            pose: Pose2 {
                x_m: 0.0,
                y_m: 0.0,
                yaw_rad: 0.0,
            },
            beams: (-10..=10)
                .map(|k| {
                    let a = f64::from(k).to_radians();
                    (a, 3.0 / a.cos())
                })
                .collect(),
        };
        let map = build(&vec![scan; 20], &MapParams::default()).unwrap();
        let at = |x: f64, y: f64| {
            let (i, j) = map.cell_of(x, y).unwrap();
            map.get(i, j)
        };
        assert_eq!(at(3.01, 0.0), Cell::Occupied);
        assert_eq!(at(1.5, 0.0), Cell::Free);
        assert_eq!(at(1.5, -0.9), Cell::Unknown, "outside the beams");
    }
}
