//! Point-to-line ICP on a distance field.

use lidarfleet_proto::localisation::Pose2;
use nalgebra::{Matrix3, Vector3};

use crate::field::DistanceField;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpParams {
    pub iterations: usize,
    /// Points further than this from any wall are outliers (trimmed).
    pub max_distance_m: f64,
    /// Residuals beyond this are down-weighted (Huber).
    pub huber_m: f64,
    /// A point within this of a wall counts as matching, for the score.
    pub inlier_m: f64,
}

impl Default for IcpParams {
    fn default() -> Self {
        Self {
            iterations: 30,
            max_distance_m: 0.5,
            huber_m: 0.05,
            inlier_m: 0.05,
        }
    }
}

/// The result of one alignment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    pub pose: Pose2,
    /// Fraction of the scan's points within `inlier_m` of a wall at the final pose.
    pub score: f64,
    pub inliers: usize,
    pub iterations: usize,
    /// Approximate covariance of (x, y, yaw): inverse of the final normal matrix times the
    /// residual variance.
    pub covariance: [f64; 9],
}

/// Aligns `points` (the scan in the robot frame) to the map from `initial`.
pub fn align(
    field: &DistanceField,
    points: &[[f64; 2]],
    initial: Pose2,
    params: &IcpParams,
) -> Alignment {
    let mut pose = initial;
    let mut iterations = 0;
    let mut normal = Matrix3::zeros();
    let mut sum_squares = 0.0;
    let mut used = 0usize;
    for _ in 0..params.iterations {
        iterations += 1;
        let (s, c) = pose.yaw_rad.sin_cos();
        let (mut h, mut g) = (Matrix3::zeros(), Vector3::zeros());
        (sum_squares, used) = (0.0, 0);
        for p in points {
            let (wx, wy) = (
                pose.x_m + c * p[0] - s * p[1],
                pose.y_m + s * p[0] + c * p[1],
            );
            let Some((d, grad)) = field.sample(wx, wy) else {
                continue;
            };
            if d > params.max_distance_m {
                continue;
            }
            // d/d(yaw) of the world point: (-s px - c py, c px - s py).
            let j = Vector3::new(
                grad[0],
                grad[1],
                grad[0] * (-s * p[0] - c * p[1]) + grad[1] * (c * p[0] - s * p[1]),
            );
            let weight = if d <= params.huber_m {
                1.0
            } else {
                params.huber_m / d
            };
            h += j * j.transpose() * weight;
            g += j * (d * weight);
            sum_squares += d * d;
            used += 1;
        }
        if used < 3 {
            break;
        }
        let Some(step) = (h + Matrix3::identity() * 1e-9).lu().solve(&(-g)) else {
            break;
        };
        pose.x_m += step.x;
        pose.y_m += step.y;
        pose.yaw_rad = (pose.yaw_rad + step.z + std::f64::consts::PI)
            .rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        normal = h;
        if step.xy().norm() < 1e-5 && step.z.abs() < 1e-5 {
            break;
        }
    }
    let (s, c) = pose.yaw_rad.sin_cos();
    let inliers = points
        .iter()
        .filter(|p| {
            field
                .sample(
                    pose.x_m + c * p[0] - s * p[1],
                    pose.y_m + s * p[0] + c * p[1],
                )
                .is_some_and(|(d, _)| d <= params.inlier_m)
        })
        .count();
    let variance = if used > 3 {
        sum_squares / (used - 3) as f64
    } else {
        f64::INFINITY
    };
    let covariance = normal
        .try_inverse()
        .map(|m| m * variance)
        .map_or([f64::INFINITY; 9], |m| {
            let mut out = [0.0; 9];
            for (k, v) in m.iter().enumerate() {
                out[(k % 3) * 3 + k / 3] = *v; // nalgebra is column-major; row-major out
            }
            out
        });
    Alignment {
        pose,
        score: inliers as f64 / points.len().max(1) as f64,
        inliers,
        iterations,
        covariance,
    }
}

/// ICP from `initial` and from `initial` turned by +-4 deg, keeping the alignment that fits
/// the most points: a heading error of several degrees is what most often leaves a single ICP
/// run in a wrong minimum.
pub fn align_multi_start(field: &DistanceField, points: &[[f64; 2]], initial: Pose2) -> Alignment {
    let params = IcpParams::default();
    [0.0f64, 4.0, -4.0]
        .into_iter()
        .map(|turn| {
            let start = Pose2 {
                yaw_rad: initial.yaw_rad + turn.to_radians(),
                ..initial
            };
            align(field, points, start, &params)
        })
        .max_by(|a, b| a.score.total_cmp(&b.score))
        .unwrap_or_else(|| align(field, points, initial, &params))
}

#[cfg(test)]
pub(crate) mod tests {
    use lidarfleet_formats::rosmap::{Cell, OccupancyMap};
    use rand::{Rng, SeedableRng};

    use super::*;

    /// A 10 x 8 m room with an inner wall and a pillar: no symmetry to slide along.
    fn room() -> OccupancyMap {
        let mut map = OccupancyMap::new_free(200, 160, 0.05, 0.0, 0.0);
        for (x0, y0, x1, y1) in [
            (0.0, 0.0, 10.0, 0.1),
            (0.0, 7.9, 10.0, 8.0),
            (0.0, 0.0, 0.1, 8.0),
            (9.9, 0.0, 10.0, 8.0),
            (4.0, 0.0, 4.1, 4.5),
            (7.0, 5.5, 7.6, 6.1),
        ] {
            map.fill_rect(x0, y0, x1, y1, Cell::Occupied);
        }
        map
    }

    /// A 360-beam scan from `pose` by marching rays through the map, with range noise.
    pub(crate) fn scan(map: &OccupancyMap, pose: Pose2, sigma: f64, seed: u64) -> Vec<[f64; 2]> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut out = Vec::new();
        for k in 0..360 {
            let angle = f64::from(k).to_radians();
            let (s, c) = (pose.yaw_rad + angle).sin_cos();
            let mut t = 0.0;
            while t < 12.0 {
                t += 0.005;
                let (x, y) = (pose.x_m + c * t, pose.y_m + s * t);
                if let Some((i, j)) = map.cell_of(x, y) {
                    if map.get(i, j) == Cell::Occupied {
                        let r = t + rng.random_range(-sigma..=sigma);
                        out.push([r * angle.cos(), r * angle.sin()]);
                        break;
                    }
                } else {
                    break;
                }
            }
        }
        out
    }

    #[test]
    fn a_scan_is_pulled_onto_the_walls_from_an_offset_start() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let truth = Pose2 {
            x_m: 2.3,
            y_m: 3.1,
            yaw_rad: 0.4,
        };
        let points = scan(&map, truth, 0.01, 1);
        let start = Pose2 {
            x_m: 2.5,
            y_m: 2.95,
            yaw_rad: 0.4 + 5f64.to_radians(),
        };
        let a = align(&field, &points, start, &IcpParams::default());
        let error = (a.pose.x_m - truth.x_m).hypot(a.pose.y_m - truth.y_m);
        assert!(error < 0.02, "{a:?}");
        assert!(
            (a.pose.yaw_rad - truth.yaw_rad).abs() < 0.3f64.to_radians(),
            "{a:?}"
        );
        assert!(a.score > 0.9, "{a:?}");
        assert!(a.covariance[0] > 0.0 && a.covariance[0] < 1e-3);
    }

    #[test]
    fn a_scan_that_matches_nothing_scores_low() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        // A scan of a circle of radius 3 m: nothing like the room.
        let points: Vec<[f64; 2]> = (0..360)
            .map(|k| {
                let a = f64::from(k).to_radians();
                [3.0 * a.cos(), 3.0 * a.sin()]
            })
            .collect();
        let a = align(
            &field,
            &points,
            Pose2 {
                x_m: 5.0,
                y_m: 4.0,
                yaw_rad: 0.0,
            },
            &IcpParams::default(),
        );
        assert!(a.score < 0.3, "{a:?}");
    }

    #[test]
    fn the_field_gradient_points_away_from_the_nearest_wall() {
        let field = DistanceField::new(&room(), 1.0);
        // 0.5 m right of the left wall (whose inner face is at x = 0.1).
        let (d, g) = field.sample(0.6, 4.0).unwrap();
        assert!((d - 0.5).abs() < 0.06, "{d}");
        assert!(g[0] > 0.9 && g[1].abs() < 0.1, "{g:?}");
        assert!(field.sample(-1.0, 4.0).is_none());
    }
}
