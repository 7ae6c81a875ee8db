//! The directions a map's walls run in, and those of a scan's own walls.
//!
//! A building's walls mostly run in a few directions (two, at right angles, in most), and the
//! walls of its rooms a map never saw run in them too. So where a scan sees walls the map
//! cannot match (in its unknown cells), their directions still say the scan's heading: turned
//! by a few degrees, they no longer run along the map's.

use lidarfleet_formats::rosmap::{Cell, OccupancyMap};

/// Histogram bins over 180 deg.
const BINS: usize = 180;

/// The directions (modulo 180 deg) a map's walls run in: the peaks of a histogram of the
/// directions of its occupied cells' neighbourhoods.
#[derive(Debug, Clone, PartialEq)]
pub struct WallOrientations {
    /// Radians in [0, pi).
    pub peaks_rad: Vec<f64>,
}

impl WallOrientations {
    /// The map's wall directions, or `None` if its walls do not keep to a few: no peak holding
    /// 15 % of the straight walls' cells within 3 deg of it (spread evenly, 4 % would be).
    pub fn of_map(map: &OccupancyMap) -> Option<Self> {
        let occupied = |i: isize, j: isize| {
            i >= 0
                && j >= 0
                && (i as usize) < map.width
                && (j as usize) < map.height
                && map.get(i as usize, j as usize) == Cell::Occupied
        };
        // Per degree: how many cells' walls run that way, and the sum of their directions.
        let (mut histogram, mut sums) = ([0.0f64; BINS], [0.0f64; BINS]);
        let reach = 3isize;
        for j in 0..map.height as isize {
            for i in 0..map.width as isize {
                if !occupied(i, j) {
                    continue;
                }
                // The occupied cells around this one: a stretch of wall if they lie on a line.
                let mut spread = Spread::default();
                for dj in -reach..=reach {
                    for di in -reach..=reach {
                        if occupied(i + di, j + dj) {
                            spread.add(di as f64, dj as f64);
                        }
                    }
                }
                // A wall through the neighbourhood holds at least its width in cells.
                if spread.n < (2 * reach + 1) as f64 {
                    continue;
                }
                if let Some(direction) = spread.line_direction(0.1) {
                    let degrees = direction.rem_euclid(std::f64::consts::PI).to_degrees();
                    let k = (degrees as usize).min(BINS - 1);
                    histogram[k] += 1.0;
                    sums[k] += degrees;
                }
            }
        }
        let total: f64 = histogram.iter().sum();
        if total < 50.0 {
            return None;
        }
        // Within 3 deg of each bin, as a peak holds it.
        let near = |k: usize| -> f64 { (0..7).map(|d| histogram[(k + BINS + d - 3) % BINS]).sum() };
        let around: Vec<f64> = (0..BINS).map(near).collect();
        let mut peaks_rad = Vec::new();
        for k in 0..BINS {
            let here = around[k];
            let is_max = (1..=10)
                .all(|d| here >= around[(k + d) % BINS] && here > around[(k + BINS - d) % BINS]);
            if is_max && here >= 0.15 * total {
                // The mean direction of the cells within 3 deg (across 0 deg, as one side of
                // it): a fraction of a degree.
                let sum: f64 = (0..7)
                    .map(|d| {
                        let (i, wrapped) = (k + BINS + d - 3, k + d < 3);
                        let unwrap = if wrapped {
                            -180.0
                        } else if i >= 2 * BINS {
                            180.0
                        } else {
                            0.0
                        };
                        sums[i % BINS] + unwrap * histogram[i % BINS]
                    })
                    .sum();
                peaks_rad.push((sum / here).rem_euclid(180.0).to_radians());
            }
        }
        (!peaks_rad.is_empty()).then_some(Self { peaks_rad })
    }

    /// How far `direction_rad` (a wall's, in the map's frame) is turned from the nearest of the
    /// map's directions, in (-pi/2, pi/2].
    pub fn offset(&self, direction_rad: f64) -> f64 {
        self.peaks_rad
            .iter()
            .map(|p| half_turn(direction_rad - p))
            .min_by(|a, b| a.abs().total_cmp(&b.abs()))
            .unwrap_or(0.0)
    }
}

/// An angle modulo 180 deg, in (-pi/2, pi/2].
fn half_turn(a: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let r = a.rem_euclid(pi);
    if r > pi / 2.0 {
        r - pi
    } else {
        r
    }
}

/// The sums over some points that say how they spread: whether along a line, and which way.
#[derive(Debug, Default)]
struct Spread {
    n: f64,
    sx: f64,
    sy: f64,
    sxx: f64,
    syy: f64,
    sxy: f64,
}

impl Spread {
    fn add(&mut self, x: f64, y: f64) {
        self.n += 1.0;
        self.sx += x;
        self.sy += y;
        self.sxx += x * x;
        self.syy += y * y;
        self.sxy += x * y;
    }

    /// The variances about the points' mean, along x, along y, and across.
    fn covariance(&self) -> (f64, f64, f64) {
        let (mx, my) = (self.sx / self.n, self.sy / self.n);
        (
            self.sxx / self.n - mx * mx,
            self.syy / self.n - my * my,
            self.sxy / self.n - mx * my,
        )
    }

    /// The direction of the line through the points, if they lie along one: the variance
    /// across it at most `flatness` of that along it.
    fn line_direction(&self, flatness: f64) -> Option<f64> {
        let (cxx, cyy, cxy) = self.covariance();
        let mean = 0.5 * (cxx + cyy);
        let spread = (0.25 * (cxx - cyy).powi(2) + cxy * cxy).sqrt();
        let (major, minor) = (mean + spread, mean - spread);
        (major > 0.0 && minor <= flatness * major).then(|| 0.5 * (2.0 * cxy).atan2(cxx - cyy))
    }
}

/// The direction (robot frame, radians) of the wall each of a scan's points lies on, where
/// its neighbours in the scan (three either side, all within 0.3 m of it) lie along a line to
/// within a few millimetres: `None` for points on corners, clutter and edges.
pub fn scan_directions(points: &[[f64; 2]]) -> Vec<Option<f64>> {
    const SIDE: usize = 3;
    const REACH_M: f64 = 0.3;
    (0..points.len())
        .map(|k| {
            if k < SIDE || k + SIDE >= points.len() {
                return None;
            }
            let p = points[k];
            let around = &points[k - SIDE..=k + SIDE];
            if around.iter().any(|q| {
                let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
                dx * dx + dy * dy > REACH_M * REACH_M
            }) {
                return None;
            }
            let mut spread = Spread::default();
            for q in around {
                spread.add(q[0] - p[0], q[1] - p[1]);
            }
            // Long enough to have a direction (a few centimetres), and flat.
            let (cxx, cyy, _) = spread.covariance();
            if cxx + cyy < 0.03f64.powi(2) {
                return None;
            }
            spread.line_direction(0.01)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A map holding the outline of a 6 x 4 m rectangle turned by `turn_deg`, drawn cell by
    /// cell.
    fn turned_rectangle(turn_deg: f64) -> OccupancyMap {
        let mut map = OccupancyMap::new_free(240, 240, 0.05, 0.0, 0.0);
        let (s, c) = turn_deg.to_radians().sin_cos();
        let corners = [[-3.0, -2.0], [3.0, -2.0], [3.0, 2.0], [-3.0, 2.0]];
        for k in 0..4 {
            let (a, b) = (corners[k], corners[(k + 1) % 4]);
            for step in 0..=600 {
                let t = f64::from(step) / 600.0;
                let (x, y) = (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]));
                let (x, y) = (6.0 + c * x - s * y, 6.0 + s * x + c * y);
                if let Some((i, j)) = map.cell_of(x, y) {
                    map.set(i, j, Cell::Occupied);
                }
            }
        }
        map
    }

    #[test]
    fn a_map_s_walls_run_in_the_directions_it_was_drawn_in() {
        for turn in [0.0, 17.0, 30.0, 62.5] {
            let found = WallOrientations::of_map(&turned_rectangle(turn)).expect("straight walls");
            assert_eq!(found.peaks_rad.len(), 2, "{turn} deg: {found:?}");
            for expected in [turn, turn + 90.0] {
                let off = found.offset(f64::to_radians(expected)).abs().to_degrees();
                assert!(
                    off < 1.5,
                    "{turn} deg: {expected} deg is {off} deg from a peak"
                );
            }
            // Halfway between the two, a wall is as far as can be from both.
            let between = found.offset((turn + 45.0).to_radians()).abs().to_degrees();
            assert!((between - 45.0).abs() < 1.5, "{turn} deg: {between}");
        }
    }

    #[test]
    fn clutter_keeps_to_no_direction() {
        let mut map = OccupancyMap::new_free(200, 200, 0.05, 0.0, 0.0);
        // Cells scattered at random: no run of them is a wall.
        let mut state = 12345u64;
        for _ in 0..3000 {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let (i, j) = ((state >> 33) as usize % 200, (state >> 13) as usize % 200);
            map.set(i, j, Cell::Occupied);
        }
        assert_eq!(WallOrientations::of_map(&map), None);
        assert_eq!(
            WallOrientations::of_map(&OccupancyMap::new_free(50, 50, 0.05, 0.0, 0.0)),
            None
        );
    }

    #[test]
    fn a_scan_s_points_on_a_wall_take_its_direction_and_its_corner_points_none() {
        // An L: 2 m along 20 deg, then 2 m along 110 deg, a point every 2 cm.
        let (d1, d2) = (20f64.to_radians(), 110f64.to_radians());
        let mut points: Vec<[f64; 2]> = (0..100)
            .map(|k| {
                let t = f64::from(k) * 0.02;
                [1.0 + t * d1.cos(), t * d1.sin()]
            })
            .collect();
        let corner = *points.last().unwrap();
        points.extend((1..100).map(|k| {
            let t = f64::from(k) * 0.02;
            [corner[0] + t * d2.cos(), corner[1] + t * d2.sin()]
        }));
        let directions = scan_directions(&points);
        let turn_from = |k: usize, d: f64| half_turn(directions[k].unwrap() - d).abs();
        assert!(turn_from(50, d1) < 1e-6, "on the first wall");
        assert!(turn_from(150, d2) < 1e-6, "on the second wall");
        assert_eq!(directions[99], None, "the corner");
        assert_eq!(
            directions[0], None,
            "the scan's first point has no neighbours before it"
        );
        // A gap wider than the reach between neighbours: an edge, not a wall.
        let mut gapped = points.clone();
        for p in gapped.iter_mut().skip(52) {
            p[0] += 0.5;
        }
        assert_eq!(scan_directions(&gapped)[51], None);
    }
}
