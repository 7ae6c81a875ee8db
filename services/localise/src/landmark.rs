//! Map-free odometry from a wall corner (DESIGN.md section 2): in a 3D cloud, fit two vertical
//! walls, take the corner where they meet the floor as a landmark, and measure the robot's
//! motion against it.
//!
//! Walls are vertical, so a wall is a line in the floor plane through the points that rise above
//! the floor: lines are found by RANSAC on those points, kept only if their points stand at least
//! `min_wall_height_m` tall (a box is not a wall), and refined by total least squares. The
//! second wall must meet the first at `min_angle_deg` or more. The landmark's pose in the
//! robot frame is the corner's position with the heading of the two walls' inward normals'
//! bisector; the walls are ordered by the sign of their normals' cross product, which turning
//! the robot does not change, so the same corner gives the same landmark frame from anywhere.
//!
//! With the landmark `L_k` seen from pose `k`, the motion from pose 0 is `L_0 * L_k^-1`.

use lidarfleet_proto::localisation::Pose2;
use rand::{Rng, SeedableRng};

#[derive(Debug, Clone, PartialEq)]
pub struct CornerParams {
    /// Points this close above the floor (or below it) are floor, not wall.
    pub floor_band_m: f64,
    /// Points higher than this above the floor (ceilings, lamps) are ignored.
    pub max_height_m: f64,
    /// A wall's points must span this height.
    pub min_wall_height_m: f64,
    /// RANSAC inlier distance from the line.
    pub inlier_m: f64,
    pub iterations: usize,
    pub min_inliers: usize,
    /// The two walls must meet at least this steeply.
    pub min_angle_deg: f64,
    /// The corner must lie within this of each wall's points (walls that would meet only if
    /// extended are no corner).
    pub max_gap_m: f64,
    pub seed: u64,
}

impl Default for CornerParams {
    fn default() -> Self {
        Self {
            floor_band_m: 0.1,
            max_height_m: 2.0,
            min_wall_height_m: 0.4,
            inlier_m: 0.05,
            iterations: 300,
            min_inliers: 60,
            min_angle_deg: 45.0,
            max_gap_m: 0.5,
            seed: 1,
        }
    }
}

/// A vertical wall: the points `p` (in the floor plane) with `normal . p = offset`, the normal
/// pointing towards the robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wall {
    pub normal: [f64; 2],
    pub offset_m: f64,
    pub inliers: usize,
    /// Height of its points above the floor, lowest to highest.
    pub height_m: f64,
}

/// Two walls meeting the floor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Corner {
    /// The landmark in the robot frame: the corner on the floor, heading along the bisector of
    /// the walls' inward normals.
    pub pose: Pose2,
    pub floor_z_m: f64,
    pub walls: [Wall; 2],
    /// The angle between the walls.
    pub angle_deg: f64,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CornerError {
    #[error("{0} points stand above the floor band: too few to fit a wall")]
    TooFewPoints(usize),
    #[error("no wall found (no line of {min} points standing {height_m} m tall)")]
    NoWall { min: usize, height_m: f64 },
    #[error("only one wall found: nothing meets it at {0} deg or more")]
    OneWall(f64),
    #[error("the walls would meet {0:.2} m beyond their ends: not a corner")]
    NoCorner(f64),
    #[error("points must be finite; point {0} is not")]
    NotFinite(usize),
}

/// Finds the corner in `points` (the robot frame, metres, z up) above a floor at `floor_z_m`.
pub fn find_corner(
    points: &[[f64; 3]],
    floor_z_m: f64,
    params: &CornerParams,
) -> Result<Corner, CornerError> {
    if let Some(k) = points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(CornerError::NotFinite(k));
    }
    let mut rising: Vec<[f64; 3]> = points
        .iter()
        .filter(|p| {
            let h = p[2] - floor_z_m;
            h > params.floor_band_m && h < params.max_height_m
        })
        .copied()
        .collect();
    if rising.len() < 2 * params.min_inliers {
        return Err(CornerError::TooFewPoints(rising.len()));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(params.seed);
    let first =
        fit_wall(&rising, floor_z_m, None, params, &mut rng).ok_or(CornerError::NoWall {
            min: params.min_inliers,
            height_m: params.min_wall_height_m,
        })?;
    rising.retain(|p| distance(&first.0, p) > 2.0 * params.inlier_m);
    let second = fit_wall(&rising, floor_z_m, Some(&first), params, &mut rng)
        .ok_or(CornerError::OneWall(params.min_angle_deg))?;
    let walls = [first, second].map(|(w, _)| w);
    let [a, b] = if cross(walls[0].normal, walls[1].normal) > 0.0 {
        walls
    } else {
        [walls[1], walls[0]]
    };
    // n_a . p = o_a and n_b . p = o_b.
    let det = a.normal[0] * b.normal[1] - a.normal[1] * b.normal[0];
    let corner = [
        (a.offset_m * b.normal[1] - b.offset_m * a.normal[1]) / det,
        (a.normal[0] * b.offset_m - b.normal[0] * a.offset_m) / det,
    ];
    let gap = [first.1, second.1]
        .iter()
        .map(|ends| gap_to(ends, corner))
        .fold(0.0, f64::max);
    if gap > params.max_gap_m {
        return Err(CornerError::NoCorner(gap));
    }
    let bisector = [a.normal[0] + b.normal[0], a.normal[1] + b.normal[1]];
    Ok(Corner {
        pose: Pose2 {
            x_m: corner[0],
            y_m: corner[1],
            yaw_rad: bisector[1].atan2(bisector[0]),
        },
        floor_z_m,
        walls: [a, b],
        angle_deg: (a.normal[0] * b.normal[0] + a.normal[1] * b.normal[1])
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees(),
    })
}

fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

fn distance(wall: &Wall, p: &[f64; 3]) -> f64 {
    (wall.normal[0] * p[0] + wall.normal[1] * p[1] - wall.offset_m).abs()
}

/// Distance from `corner` to the span of a wall's points along it (0 inside the span).
fn gap_to(ends: &[[f64; 2]; 2], corner: [f64; 2]) -> f64 {
    let along = [ends[1][0] - ends[0][0], ends[1][1] - ends[0][1]];
    let length = along[0].hypot(along[1]).max(1e-9);
    let t = ((corner[0] - ends[0][0]) * along[0] + (corner[1] - ends[0][1]) * along[1]) / length;
    (-t).max(t - length).max(0.0)
}

/// The best-supported wall, at `min_angle_deg` or more to `other` if given, refined; with the
/// two extreme points of its inliers along it.
fn fit_wall(
    points: &[[f64; 3]],
    floor_z_m: f64,
    other: Option<&(Wall, [[f64; 2]; 2])>,
    params: &CornerParams,
    rng: &mut impl Rng,
) -> Option<(Wall, [[f64; 2]; 2])> {
    let n = points.len();
    if n < params.min_inliers {
        return None;
    }
    let steep = params.min_angle_deg.to_radians().sin();
    let mut best: Option<(usize, Wall)> = None;
    for _ in 0..params.iterations {
        let (p, q) = (
            points[rng.random_range(0..n)],
            points[rng.random_range(0..n)],
        );
        let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
        let length = dx.hypot(dy);
        if length < 0.2 {
            continue;
        }
        let normal = [-dy / length, dx / length];
        if other.is_some_and(|(o, _)| cross(o.normal, normal).abs() < steep) {
            continue;
        }
        let wall = Wall {
            normal,
            offset_m: normal[0] * p[0] + normal[1] * p[1],
            inliers: 0,
            height_m: 0.0,
        };
        let count = points
            .iter()
            .filter(|p| distance(&wall, p) <= params.inlier_m)
            .count();
        if best.as_ref().is_none_or(|(c, _)| count > *c) {
            best = Some((count, wall));
        }
    }
    let (_, guess) = best?;
    // Total least squares over the inliers, twice (the second with the refined line's inliers).
    let mut wall = guess;
    let mut inliers: Vec<[f64; 3]> = Vec::new();
    for _ in 0..2 {
        inliers = points
            .iter()
            .filter(|p| distance(&wall, p) <= params.inlier_m)
            .copied()
            .collect();
        if inliers.len() < params.min_inliers {
            return None;
        }
        let count = inliers.len() as f64;
        let (mx, my) = (
            inliers.iter().map(|p| p[0]).sum::<f64>() / count,
            inliers.iter().map(|p| p[1]).sum::<f64>() / count,
        );
        let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
        for p in &inliers {
            let (u, v) = (p[0] - mx, p[1] - my);
            sxx += u * u;
            sxy += u * v;
            syy += v * v;
        }
        // The line's direction is the covariance's major axis; the normal is perpendicular.
        let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
        let mut normal = [-angle.sin(), angle.cos()];
        let mut offset = normal[0] * mx + normal[1] * my;
        if offset > 0.0 {
            // Point the normal towards the robot (the origin): n . 0 - offset > 0.
            normal = [-normal[0], -normal[1]];
            offset = -offset;
        }
        wall = Wall {
            normal,
            offset_m: offset,
            inliers: inliers.len(),
            height_m: 0.0,
        };
    }
    let (low, high) = inliers
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| {
            (l.min(p[2]), h.max(p[2]))
        });
    wall.height_m = high.max(floor_z_m) - low.max(floor_z_m);
    if wall.height_m < params.min_wall_height_m {
        return None;
    }
    let along = [-wall.normal[1], wall.normal[0]];
    let t = |p: &[f64; 3]| p[0] * along[0] + p[1] * along[1];
    let (first, last) = inliers.iter().fold((inliers[0], inliers[0]), |(a, b), p| {
        (
            if t(p) < t(&a) { *p } else { a },
            if t(p) > t(&b) { *p } else { b },
        )
    });
    Some((wall, [[first[0], first[1]], [last[0], last[1]]]))
}

/// The robot's motion since the first corner it saw, from each new sighting of that corner.
#[derive(Debug, Clone, Default)]
pub struct CornerOdometry {
    first: Option<Pose2>,
}

impl CornerOdometry {
    /// The motion from the first sighting's robot pose to this one's, in the first's frame.
    pub fn update(&mut self, corner: &Corner) -> Pose2 {
        let first = *self.first.get_or_insert(corner.pose);
        first.compose(&corner.pose.inverse())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two walls meeting at (4, 2) at right angles, seen from the origin, 2 m tall.
    fn corner_points(noise: f64) -> Vec<[f64; 3]> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut out = Vec::new();
        for k in 0..1000 {
            let z = f64::from(k % 20) * 0.1;
            let s = f64::from(k / 20) * 0.1;
            let e = rng.random_range(-noise..=noise);
            out.push([4.0 + e, 2.0 - s, z]); // the wall x = 4
            out.push([4.0 - s, 2.0 + e, z]); // the wall y = 2
        }
        // Floor and a low box: neither is a wall.
        out.extend((0..300).map(|k| [f64::from(k) * 0.01, 0.0, 0.02]));
        out.extend((0..100).map(|k| [1.0 + f64::from(k) * 0.005, -1.0, 0.25]));
        out
    }

    #[test]
    fn two_walls_give_their_corner_and_bisector() {
        let c = find_corner(&corner_points(0.01), 0.0, &CornerParams::default()).unwrap();
        assert!(
            (c.pose.x_m - 4.0).abs() < 0.02 && (c.pose.y_m - 2.0).abs() < 0.02,
            "{c:?}"
        );
        // Inward normals (-1, 0) and (0, -1): bisector at -135 deg.
        assert!((c.pose.yaw_rad.to_degrees() + 135.0).abs() < 1.0, "{c:?}");
        assert!((c.angle_deg - 90.0).abs() < 1.0);
    }

    #[test]
    fn the_landmark_frame_does_not_depend_on_the_robot_s_heading() {
        let points = corner_points(0.0);
        let turn = 0.7f64;
        let (s, c) = turn.sin_cos();
        // The same world seen from a robot turned by `turn`: points rotate by -turn.
        let turned: Vec<[f64; 3]> = points
            .iter()
            .map(|p| [c * p[0] + s * p[1], -s * p[0] + c * p[1], p[2]])
            .collect();
        let params = CornerParams::default();
        let (a, b) = (
            find_corner(&points, 0.0, &params).unwrap(),
            find_corner(&turned, 0.0, &params).unwrap(),
        );
        let mut odometry = CornerOdometry::default();
        odometry.update(&a);
        let motion = odometry.update(&b);
        assert!(motion.x_m.hypot(motion.y_m) < 0.01, "{motion:?}");
        assert!((motion.yaw_rad - turn).abs() < 0.01, "{motion:?}");
    }

    #[test]
    fn one_wall_or_none_is_an_error_that_says_so() {
        let params = CornerParams::default();
        let one: Vec<[f64; 3]> = (0..400)
            .map(|k| {
                [
                    3.0,
                    f64::from(k % 40) * 0.1 - 2.0,
                    f64::from(k / 40) * 0.15 + 0.2,
                ]
            })
            .collect();
        assert!(matches!(
            find_corner(&one, 0.0, &params),
            Err(CornerError::OneWall(_))
        ));
        let floor: Vec<[f64; 3]> = (0..400).map(|k| [f64::from(k) * 0.01, 0.0, 0.0]).collect();
        assert!(matches!(
            find_corner(&floor, 0.0, &params),
            Err(CornerError::TooFewPoints(0))
        ));
        let mut bad = corner_points(0.0);
        bad[5][2] = f64::NAN;
        assert_eq!(
            find_corner(&bad, 0.0, &params),
            Err(CornerError::NotFinite(5))
        );
    }
}
