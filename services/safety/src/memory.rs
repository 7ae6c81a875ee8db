//! Terrain hazards remembered in the odometry frame.
//!
//! A tilted 2D LiDAR sees the floor along one line ahead of the robot. A drop-off is found when
//! that line crosses its edge, but from then on the line lies beyond the edge, and the missing
//! floor it reports stays at the same distance ahead however close the edge comes. So holes,
//! drops and steps are remembered where they were seen, in the odometry frame, and brought back
//! into the robot's frame every cycle: their distance shrinks as the robot drives towards them.
//! A hazard seen again keeps its first place: for a drop-off that is where the edge is, later
//! sightings lie beyond it. Obstacles and raised steps are not remembered (people move; they
//! are seen directly until they are close).
//! Entries are forgotten after `max_age_s` or once more than `max_distance_m` away.

use lidarfleet_proto::localisation::Pose2;
use lidarfleet_proto::safety::{Hazard, HazardKind, OrientedBox};

use crate::corridor::Corridor;
use crate::hull::min_area_rect;

#[derive(Debug, Clone, PartialEq)]
struct Remembered {
    kind: HazardKind,
    /// Footprint corners in the odometry frame.
    corners: [[f64; 2]; 4],
    z: (f64, f64),
    seen_s: f64,
}

#[derive(Debug, Clone)]
pub struct TerrainMemory {
    entries: Vec<Remembered>,
    pub max_age_s: f64,
    pub max_distance_m: f64,
}

impl Default for TerrainMemory {
    fn default() -> Self {
        Self {
            entries: Vec::new(),
            max_age_s: 30.0,
            max_distance_m: 6.0,
        }
    }
}

fn to_odom(pose: &Pose2, p: [f64; 2]) -> [f64; 2] {
    let (s, c) = pose.yaw_rad.sin_cos();
    [
        pose.x_m + c * p[0] - s * p[1],
        pose.y_m + s * p[0] + c * p[1],
    ]
}

fn to_robot(pose: &Pose2, p: [f64; 2]) -> [f64; 2] {
    let (s, c) = pose.yaw_rad.sin_cos();
    let (dx, dy) = (p[0] - pose.x_m, p[1] - pose.y_m);
    [c * dx + s * dy, -s * dx + c * dy]
}

fn corners(b: &OrientedBox) -> [[f64; 2]; 4] {
    crate::hull::Rect {
        center: [b.center_m[0], b.center_m[1]],
        length_m: b.size_m[0],
        width_m: b.size_m[1],
        yaw_rad: b.yaw_rad,
    }
    .corners()
}

impl TerrainMemory {
    /// Drops and holes, and steps inside the ground band (found from the floor's mean height).
    /// Raised steps and everything else are seen directly as they come close: a cluster of low
    /// returns may be a person's feet, which must not stay behind as a ghost.
    pub fn is_remembered(hazard: &Hazard) -> bool {
        match hazard.kind {
            HazardKind::Hole | HazardKind::StairDown => true,
            // A step found from the floor's mean reaches the floor (its box runs from the floor
            // to the step's level); a cluster of low returns floats above it.
            HazardKind::Curb => {
                let (centre, size) = (
                    hazard.bounding_box.center_m[2],
                    hazard.bounding_box.size_m[2],
                );
                size <= 0.05
                    && ((centre - size / 2.0).abs() < 0.005 || (centre + size / 2.0).abs() < 0.005)
            }
            _ => false,
        }
    }

    /// Remembers the terrain hazards of a frame taken at odometry pose `pose`.
    pub fn remember(&mut self, hazards: &[Hazard], pose: &Pose2, now_s: f64) {
        for h in hazards.iter().filter(|h| Self::is_remembered(h)) {
            let b = &h.bounding_box;
            let entry = Remembered {
                kind: h.kind,
                corners: corners(b).map(|c| to_odom(pose, c)),
                z: (b.center_m[2], b.size_m[2]),
                seen_s: now_s,
            };
            let centre = |r: &Remembered| {
                let sum = r
                    .corners
                    .iter()
                    .fold([0.0, 0.0], |a, c| [a[0] + c[0], a[1] + c[1]]);
                [sum[0] / 4.0, sum[1] / 4.0]
            };
            let here = centre(&entry);
            // Seen again: keep the first sighting's place (for a drop-off it is where the floor
            // line first crossed the edge; later sightings lie beyond the edge), refresh its age.
            let known = self.entries.iter_mut().find(|r| {
                let c = centre(r);
                r.kind == entry.kind && (c[0] - here[0]).hypot(c[1] - here[1]) <= 0.3
            });
            match known {
                Some(r) => r.seen_s = now_s,
                None => self.entries.push(entry),
            }
        }
        let (max_age, max_distance) = (self.max_age_s, self.max_distance_m);
        self.entries.retain(|r| {
            let c = to_robot(pose, r.corners[0]);
            now_s - r.seen_s <= max_age && c[0].hypot(c[1]) <= max_distance
        });
    }

    /// The remembered hazards in the robot's frame at odometry pose `pose`, with distance and
    /// corridor membership for the current corridor.
    pub fn recall(&self, pose: &Pose2, corridor: &Corridor, front_m: f64) -> Vec<Hazard> {
        self.entries
            .iter()
            .filter_map(|r| {
                let local = r.corners.map(|c| to_robot(pose, c));
                // Corners, edge midpoints and the centre stand for the footprint.
                let mut samples: Vec<[f64; 2]> = local.to_vec();
                for i in 0..4 {
                    let (a, b) = (local[i], local[(i + 1) % 4]);
                    samples.push([(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0]);
                }
                let rect = min_area_rect(&samples)?;
                samples.push(rect.center);
                let (mut in_path, mut nearest_in, mut nearest_any) =
                    (false, f64::INFINITY, f64::INFINITY);
                for s in &samples {
                    let c = corridor.locate(s[0], s[1]);
                    let ahead = (c.along_m - front_m).max(0.0);
                    nearest_any = nearest_any
                        .min(ahead.hypot((c.lateral_m.abs() - corridor.half_width_m).max(0.0)));
                    if corridor.contains(c, front_m) {
                        in_path = true;
                        nearest_in = nearest_in.min(ahead);
                    }
                }
                Some(Hazard {
                    kind: r.kind,
                    bounding_box: OrientedBox {
                        center_m: [rect.center[0], rect.center[1], r.z.0],
                        size_m: [rect.length_m, rect.width_m, r.z.1],
                        yaw_rad: rect.yaw_rad,
                    },
                    distance_m: if in_path { nearest_in } else { nearest_any },
                    in_path,
                })
            })
            .collect()
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

/// The nearest in-path hazard and its distance: each input's live hazards (those kinds the
/// memory does not keep), brought forward by the distance the robot has driven since their
/// frame (`driven_m`), and the remembered terrain where it is now (`recalled`).
pub fn nearest_in_path<'a>(
    live: impl IntoIterator<Item = (&'a [Hazard], f64)>,
    recalled: &'a [Hazard],
) -> Option<(&'a Hazard, f64)> {
    live.into_iter()
        .flat_map(|(hazards, driven_m)| {
            hazards
                .iter()
                .filter(|h| h.in_path && !TerrainMemory::is_remembered(h))
                .map(move |h| (h, (h.distance_m - driven_m).max(0.0)))
        })
        .chain(
            recalled
                .iter()
                .filter(|h| h.in_path)
                .map(|h| (h, h.distance_m)),
        )
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_nearest_hazard_in_path_counts_the_distance_driven_and_remembered_terrain_once() {
        let obstacle = |distance, in_path| Hazard {
            kind: HazardKind::Obstacle,
            in_path,
            ..drop_ahead(distance)
        };
        let (near, beside, far) = (
            obstacle(1.0, true),
            obstacle(0.2, false),
            obstacle(2.0, true),
        );
        let seen = [near.clone(), beside];
        // A drop in a live list is the memory's to report (from where it was first seen).
        let live_drop = [drop_ahead(0.1), far];
        let recalled = [drop_ahead(0.9)];
        let (hazard, distance) =
            nearest_in_path([(&seen[..], 0.25), (&live_drop[..], 0.0)], &recalled).unwrap();
        assert_eq!(hazard, &near);
        assert!((distance - 0.75).abs() < 1e-12, "{distance}");
        // Driven further than it was: at the front, never behind it.
        let (hazard, distance) = nearest_in_path([(&seen[..], 1.5)], &recalled).unwrap();
        assert_eq!(hazard, &near);
        assert_eq!(distance, 0.0);
        let closer = [drop_ahead(0.5)];
        let (hazard, _) = nearest_in_path([(&seen[..], 0.0)], &closer).unwrap();
        assert_eq!(hazard.kind, HazardKind::StairDown);
        assert!(nearest_in_path([(&[][..], 0.0)], &[]).is_none());
    }

    fn drop_ahead(distance: f64) -> Hazard {
        Hazard {
            kind: HazardKind::StairDown,
            bounding_box: OrientedBox {
                center_m: [0.3 + distance, 0.0, 0.0],
                size_m: [0.02, 0.6, 0.0],
                yaw_rad: 0.0,
            },
            distance_m: distance,
            in_path: true,
        }
    }

    #[test]
    fn a_remembered_drop_comes_closer_as_the_robot_drives_to_it() {
        let mut memory = TerrainMemory::default();
        let corridor = Corridor::new(0.35, 4.0, 1.0, 0.0);
        let start = Pose2 {
            x_m: 2.0,
            y_m: 1.0,
            yaw_rad: 0.5,
        };
        memory.remember(&[drop_ahead(0.8)], &start, 0.0);
        // 0.3 m further along the heading.
        let (s, c) = start.yaw_rad.sin_cos();
        let later = Pose2 {
            x_m: 2.0 + 0.3 * c,
            y_m: 1.0 + 0.3 * s,
            yaw_rad: 0.5,
        };
        let recalled = memory.recall(&later, &corridor, 0.3);
        assert_eq!(recalled.len(), 1);
        assert!(recalled[0].in_path);
        assert!(
            (recalled[0].distance_m - 0.49).abs() < 1e-9,
            "{}",
            recalled[0].distance_m
        );
        // Seen again from the new place: one entry, not two.
        memory.remember(&[drop_ahead(0.5)], &later, 0.1);
        assert_eq!(memory.len(), 1);
        // Turned around, it is behind: not in the path.
        let turned = Pose2 {
            yaw_rad: 0.5 + std::f64::consts::PI,
            ..later
        };
        assert!(!memory.recall(&turned, &corridor, 0.3)[0].in_path);
        // Forgotten with age.
        memory.remember(&[], &later, 100.0);
        assert!(memory.is_empty());
    }

    #[test]
    fn obstacles_are_not_remembered() {
        let mut memory = TerrainMemory::default();
        let obstacle = Hazard {
            kind: HazardKind::Obstacle,
            ..drop_ahead(1.0)
        };
        memory.remember(
            &[obstacle],
            &Pose2 {
                x_m: 0.0,
                y_m: 0.0,
                yaw_rad: 0.0,
            },
            0.0,
        );
        assert!(memory.is_empty());
    }
}
