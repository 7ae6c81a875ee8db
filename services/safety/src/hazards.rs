//! Hazards from a labelled cloud in the robot's base frame (z up from the floor): obstacles
//! above the ground band, holes below it, missing floor along the floor line (a stair or drop
//! going down), and steps of a few centimetres (curbs, doorsteps). Each kind is clustered by
//! DBSCAN; each cluster gets a minimum-area oriented box, its height from its points, its
//! distance along the path and whether it lies in the corridor.

use lidarfleet_proto::safety::{Hazard, HazardKind, OrientedBox};
use lidarfleet_proto::sensors::{Point, PointLabel};
use serde::Deserialize;

use crate::cluster::{Dbscan, DbscanParams};
use crate::corridor::Corridor;
use crate::hull::min_area_rect;

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HazardParams {
    pub eps_m: f64,
    pub min_points: usize,
    /// Obstacles entirely above this (the robot's height plus clearance) are not in its way.
    pub max_height_m: f64,
    /// Obstacles no taller than this are steps (curbs, doorsteps).
    pub curb_max_m: f64,
    /// Steps lower than the ground band: the floor in the corridor ahead (within
    /// `curb_look_m` of the front) lying this much above or below the floor as a whole, over
    /// at least `curb_min_points` returns.
    pub curb_min_m: f64,
    pub curb_min_points: usize,
    pub curb_look_m: f64,
}

impl Default for HazardParams {
    fn default() -> Self {
        Self {
            eps_m: 0.15,
            min_points: 3,
            max_height_m: 1.5,
            curb_max_m: 0.1,
            curb_min_m: 0.02,
            curb_min_points: 20,
            curb_look_m: 1.5,
        }
    }
}

/// Reused between frames.
#[derive(Debug, Default)]
pub struct Detector {
    params: HazardParams,
    dbscan: Dbscan,
    /// The points of each kind in `KINDS`, gathered in one pass over the cloud.
    positions: [Vec<[f64; 3]>; 3],
    members: Vec<Vec<usize>>,
    footprint: Vec<[f64; 2]>,
}

/// The kinds clustered, in the order they are reported.
const KINDS: [HazardKind; 3] = [
    HazardKind::Obstacle,
    HazardKind::Hole,
    HazardKind::StairDown,
];

/// Which group a labelled point belongs to, if any, as its kind's index in `KINDS`.
/// Missing-floor marks are the `Hole` points the push-broom pipeline puts exactly on the floor
/// (z = 0) where a beam's floor return was missing.
fn group_of(p: &Point, params: &HazardParams) -> Option<usize> {
    match p.label {
        PointLabel::Obstacle if f64::from(p.z_m) <= params.max_height_m => Some(0),
        PointLabel::Hole if p.z_m == 0.0 => Some(2),
        PointLabel::Hole => Some(1),
        _ => None,
    }
}

impl Detector {
    pub fn new(params: HazardParams) -> Self {
        Self {
            params,
            ..Self::default()
        }
    }

    /// Every hazard in `points`, nearest first. `front_m` is how far the robot's front is ahead
    /// of the base origin; distances are measured from it.
    pub fn detect(&mut self, points: &[Point], corridor: &Corridor, front_m: f64) -> Vec<Hazard> {
        let mut hazards = Vec::new();
        self.positions.iter_mut().for_each(Vec::clear);
        for p in points {
            if let Some(slot) = group_of(p, &self.params) {
                self.positions[slot].push([f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m)]);
            }
        }
        for (slot, kind) in KINDS.into_iter().enumerate() {
            let positions = std::mem::take(&mut self.positions[slot]);
            if positions.len() < self.params.min_points {
                self.positions[slot] = positions;
                continue;
            }
            let labels = self.dbscan.run(
                &positions,
                DbscanParams {
                    eps_m: self.params.eps_m,
                    min_points: self.params.min_points,
                },
            );
            let clusters = labels.iter().flatten().max().map_or(0, |m| *m as usize + 1);
            self.members.iter_mut().for_each(Vec::clear);
            if self.members.len() < clusters {
                self.members.resize(clusters, Vec::new());
            }
            for (i, label) in labels.iter().enumerate() {
                if let Some(l) = label {
                    self.members[*l as usize].push(i);
                }
            }
            let groups = std::mem::take(&mut self.members);
            for members in &groups[..clusters] {
                if let Some(h) = self.hazard(kind, &positions, members, corridor, front_m) {
                    hazards.push(h);
                }
            }
            self.members = groups;
            self.positions[slot] = positions;
        }
        if let Some(step) = self.floor_step(points, corridor, front_m) {
            // The same step's noisiest returns may poke above the band as a low obstacle
            // cluster: one step, measured by the floor's mean.
            let c = step.bounding_box.center_m;
            let reach = step.bounding_box.size_m[0].max(step.bounding_box.size_m[1]) / 2.0 + 0.1;
            hazards.retain(|h| {
                h.kind != HazardKind::Curb
                    || (h.bounding_box.center_m[0] - c[0]).hypot(h.bounding_box.center_m[1] - c[1])
                        > reach
            });
            hazards.push(step);
        }
        hazards.sort_by(|a, b| {
            b.in_path
                .cmp(&a.in_path)
                .then(a.distance_m.total_cmp(&b.distance_m))
        });
        hazards
    }

    /// A step of a few centimetres, inside the ground band: the ground returns in the corridor
    /// just ahead sit, on average, `curb_min_m` or more above or below the floor. Range noise
    /// moves single returns by more than that; the mean of dozens of returns is millimetres
    /// steady. (A ramp shifts that mean too; a ramp of more than a few per cent ahead is
    /// reported as a step.)
    fn floor_step(
        &mut self,
        points: &[Point],
        corridor: &Corridor,
        front_m: f64,
    ) -> Option<Hazard> {
        let p = &self.params;
        self.footprint.clear();
        let (mut sum, mut z_min, mut z_max, mut nearest) =
            (0.0, f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY);
        for point in points.iter().filter(|q| q.label == PointLabel::Ground) {
            let (x, y, z) = (
                f64::from(point.x_m),
                f64::from(point.y_m),
                f64::from(point.z_m),
            );
            let c = corridor.locate(x, y);
            if corridor.contains(c, front_m) && c.along_m <= front_m + p.curb_look_m {
                self.footprint.push([x, y]);
                sum += z;
                (z_min, z_max) = (z_min.min(z), z_max.max(z));
                nearest = nearest.min(c.along_m - front_m);
            }
        }
        let n = self.footprint.len();
        if n < p.curb_min_points || (sum / n as f64).abs() < p.curb_min_m {
            return None;
        }
        let rect = min_area_rect(&self.footprint)?;
        let level = sum / n as f64;
        Some(Hazard {
            kind: HazardKind::Curb,
            bounding_box: OrientedBox {
                // From the floor to the step's level.
                center_m: [rect.center[0], rect.center[1], level / 2.0],
                size_m: [rect.length_m, rect.width_m, level.abs()],
                yaw_rad: rect.yaw_rad,
            },
            distance_m: nearest.max(0.0),
            in_path: true,
        })
    }

    fn hazard(
        &mut self,
        kind: HazardKind,
        positions: &[[f64; 3]],
        members: &[usize],
        corridor: &Corridor,
        front_m: f64,
    ) -> Option<Hazard> {
        self.footprint.clear();
        let (mut z_min, mut z_max) = (f64::INFINITY, f64::NEG_INFINITY);
        let (mut in_path, mut nearest_in, mut nearest_any) = (false, f64::INFINITY, f64::INFINITY);
        for &i in members {
            let p = positions[i];
            self.footprint.push([p[0], p[1]]);
            z_min = z_min.min(p[2]);
            z_max = z_max.max(p[2]);
            let c = corridor.locate(p[0], p[1]);
            let ahead = (c.along_m - front_m).max(0.0);
            // Squared until the end (`hypot` is a slow libm call, once per point).
            let aside = (c.lateral_m.abs() - corridor.half_width_m).max(0.0);
            nearest_any = nearest_any.min(ahead * ahead + aside * aside);
            if corridor.contains(c, front_m) {
                in_path = true;
                nearest_in = nearest_in.min(ahead);
            }
        }
        // A low cluster of a few returns is the floor's noise poking above the band (range
        // noise of 30 mm puts a few returns a second 50 mm up); a real step is long and gives
        // many returns.
        if kind == HazardKind::Obstacle
            && z_max <= self.params.curb_max_m
            && members.len() < self.params.curb_min_points
        {
            return None;
        }
        let rect = min_area_rect(&self.footprint)?;
        let kind = match kind {
            HazardKind::Obstacle if z_max <= self.params.curb_max_m => HazardKind::Curb,
            other => other,
        };
        Some(Hazard {
            kind,
            bounding_box: OrientedBox {
                center_m: [rect.center[0], rect.center[1], (z_min + z_max) / 2.0],
                size_m: [rect.length_m, rect.width_m, z_max - z_min],
                yaw_rad: rect.yaw_rad,
            },
            distance_m: if in_path {
                nearest_in
            } else {
                nearest_any.sqrt()
            },
            in_path,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(x: f64, y: f64, z: f64, label: PointLabel) -> Point {
        Point {
            x_m: x as f32,
            y_m: y as f32,
            z_m: z as f32,
            intensity: 0.0,
            ring: 0,
            label,
        }
    }

    /// The faces of a box seen from the robot: a grid of points over its front and top.
    fn boxed(x: f64, y: f64, size: [f64; 3]) -> Vec<Point> {
        let mut out = Vec::new();
        for i in 0..=10 {
            for j in 0..=10 {
                let (a, b) = (f64::from(i) / 10.0, f64::from(j) / 10.0);
                let w = y - size[1] / 2.0 + a * size[1];
                out.push(point(x, w, b * size[2], PointLabel::Obstacle));
                out.push(point(x + b * size[0], w, size[2], PointLabel::Obstacle));
            }
        }
        out
    }

    #[test]
    fn a_box_ahead_is_one_obstacle_in_path_with_its_size() {
        let mut points = boxed(1.5, 0.1, [0.225, 0.08, 0.155]);
        points.extend(
            (0..100).map(|i| point(0.5 + f64::from(i) * 0.02, 0.0, 0.0, PointLabel::Ground)),
        );
        let corridor = Corridor::new(0.35, 4.0, 1.0, 0.0);
        let hazards = Detector::new(HazardParams::default()).detect(&points, &corridor, 0.3);
        assert_eq!(hazards.len(), 1, "{hazards:?}");
        let h = &hazards[0];
        assert_eq!(h.kind, HazardKind::Obstacle);
        assert!(h.in_path);
        assert!((h.distance_m - 1.2).abs() < 1e-6, "{}", h.distance_m);
        let s = h.bounding_box.size_m;
        assert!(
            (s[0] - 0.225).abs() < 1e-6
                && (s[1] - 0.08).abs() < 1e-6
                && (s[2] - 0.155).abs() < 1e-6,
            "{s:?}"
        );
    }

    #[test]
    fn a_doorstep_inside_the_ground_band_is_found_from_the_mean_floor_height() {
        let corridor = Corridor::new(0.35, 4.0, 1.0, 0.0);
        let mut rng = 12345u64;
        let mut noise = || {
            // +-25 mm of uniform noise: each return alone says nothing about a 30 mm step.
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((rng >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 0.05
        };
        let line = |z: f64, noise: &mut dyn FnMut() -> f64| -> Vec<Point> {
            (0..60)
                .map(|i| {
                    point(
                        1.1,
                        -0.3 + f64::from(i) * 0.01,
                        z + noise(),
                        PointLabel::Ground,
                    )
                })
                .collect()
        };
        let mut detector = Detector::new(HazardParams::default());
        let flat = detector.detect(&line(0.0, &mut noise), &corridor, 0.3);
        assert!(flat.is_empty(), "{flat:?}");
        let step = detector.detect(&line(0.03, &mut noise), &corridor, 0.3);
        assert_eq!(step.len(), 1, "{step:?}");
        assert_eq!((step[0].kind, step[0].in_path), (HazardKind::Curb, true));
        assert!((step[0].distance_m - 0.8).abs() < 1e-6);
        assert!((step[0].bounding_box.size_m[2] - 0.03).abs() < 0.01);
        let down = detector.detect(&line(-0.03, &mut noise), &corridor, 0.3);
        assert!(down[0].bounding_box.center_m[2] < 0.0);
    }

    #[test]
    fn kinds_come_from_labels_and_height() {
        let mut points = Vec::new();
        // A doorstep 4 cm high across the path, a hole to the side, missing floor ahead.
        points.extend(
            (0..40).map(|i| point(1.0, -0.4 + f64::from(i) * 0.02, 0.06, PointLabel::Obstacle)),
        );
        points
            .extend((0..10).map(|i| point(0.9 + f64::from(i) * 0.01, 1.2, -0.2, PointLabel::Hole)));
        points.extend(
            (0..50).map(|i| point(0.8, -0.3 + f64::from(i) * 0.012, 0.0, PointLabel::Hole)),
        );
        // Far overhead: not a hazard; a lone point: noise.
        points.push(point(1.0, 0.0, 2.0, PointLabel::Obstacle));
        points.push(point(2.5, 0.0, 0.5, PointLabel::Obstacle));
        let corridor = Corridor::new(0.35, 4.0, 1.0, 0.0);
        let hazards = Detector::new(HazardParams::default()).detect(&points, &corridor, 0.3);
        let kinds: Vec<_> = hazards.iter().map(|h| (h.kind, h.in_path)).collect();
        assert_eq!(
            kinds,
            vec![
                (HazardKind::StairDown, true),
                (HazardKind::Curb, true),
                (HazardKind::Hole, false)
            ]
        );
        assert!((hazards[0].distance_m - 0.5).abs() < 1e-6);
    }
}
