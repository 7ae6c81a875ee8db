//! Point-to-line ICP on a distance field.

use lidarfleet_proto::localisation::wrap_angle as wrap;
use lidarfleet_proto::localisation::Pose2;
use nalgebra::{Matrix3, Vector3};

use crate::covariance;
use crate::field::{DistanceField, Surface};
use crate::likelihood::log_likelihood;
use crate::orientation::{scan_directions, WallOrientations};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IcpParams {
    pub iterations: usize,
    /// Points further than this from any wall are outliers (trimmed).
    pub max_distance_m: f64,
    /// Residuals beyond this are down-weighted (Huber).
    pub huber_m: f64,
    /// A point within this of a wall counts as matching, for the score.
    pub inlier_m: f64,
    /// How many times fewer independent points a scan is taken to hold than it has, for its
    /// covariance ([`COVARIANCE_INFLATION`] unless told; 1: every point independent).
    pub covariance_inflation: f64,
    /// Where a scan sees a wall the map cannot match (in its unknown cells), the wall's
    /// direction against the map's wall directions ([`crate::orientation`]) pulls the heading:
    /// a degree off weighs as a point this many metres times a degree off its wall would
    /// (0: not used). On the Intel log's half split (seeds 1-3) 1 m took the failures from
    /// 6.8, 6.6 and 6.8 % to 5.5, 4.8 and 6.4 % (76 failures over the three seeds, 92
    /// without; 0.7 m: 82, 1.5 m: 74, in an earlier build). The pose's covariance does not
    /// count what this term says: it is an assumption about the building, not a measurement
    /// of the map.
    pub orientation_lever_m: f64,
    /// A scan wall turned further than this from every map direction is not pulled (it runs
    /// its own way: furniture, a slanted wall).
    pub orientation_trim_rad: f64,
    /// How a scan wall's turn from the map's nearest direction is weighed, at `huber_m`,
    /// once Huber's kernel has brought the heading near ([`Kernel::GemanMcClure`]).
    pub orientation_kernel: Kernel,
    /// A return is matched to a wall only if its beam strikes the side the map saw the wall
    /// from ([`DistanceField::strikes_unseen_side`]); otherwise it is treated as where the map
    /// cannot say. On the Intel log's half split (seeds 1-3) this took the medians from
    /// 3.32, 3.31 and 3.29 cm to 3.09, 3.25 and 3.23 cm (76 failures to 74); with the map
    /// grown (`--extend-map`) from 2.93-3.02 cm to 2.83-2.93 cm. The search over the whole
    /// map refines its places with both sides matched ([`crate::global`]).
    pub one_sided_walls: bool,
    /// Iterate on about this many of the scan's points, evenly thinned (0: all of them); the
    /// score and covariance are of all of them, at the pose the thinned ones reach. A search's
    /// walk back through its window ([`crate::global`]) refines each of its places at each
    /// scan, from three headings: its likelihood is cast from about 300 points, and so are
    /// its fits.
    pub most_points: usize,
}

impl Default for IcpParams {
    fn default() -> Self {
        Self {
            iterations: 30,
            max_distance_m: 0.5,
            huber_m: 0.05,
            inlier_m: 0.05,
            covariance_inflation: COVARIANCE_INFLATION,
            orientation_lever_m: 1.0,
            orientation_trim_rad: 10f64.to_radians(),
            orientation_kernel: Kernel::GemanMcClure,
            one_sided_walls: true,
            most_points: 0,
        }
    }
}

/// A robust kernel: how a residual's weight falls as it grows past the kernel's width.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// The weight falls as 1/r past the width: every outlier still pulls, as hard as a
    /// residual at the width does.
    Huber,
    /// The weight falls as 1/r^4: a residual a few widths out hardly pulls at all, so that where
    /// residuals disagree those that agree decide. For the scan's walls against the map's
    /// directions: a room whose cubicles are not square, or whose furniture is set a few
    /// degrees askew, has walls 5-10 deg off the building's beside walls that run with it,
    /// and under Huber both pulled alike. Used after Huber's has brought the heading near
    /// ([`HUBER_TURNS_AT_MOST`]): on the Intel log's half split (seeds 1-3) the failures went
    /// from 74 to 67, the medians from 3.09, 3.25 and 3.23 cm to 3.09, 3.21 and 2.96 cm; with
    /// the map grown (`--extend-map`), from 16 failures to 14.
    GemanMcClure,
}

impl Kernel {
    /// The weight of a residual of `r` (its magnitude) for a kernel `width` wide.
    fn weight(self, r: f64, width: f64) -> f64 {
        match self {
            Kernel::Huber => huber_weight(r, width),
            Kernel::GemanMcClure => 1.0 / (1.0 + (r / width).powi(2)).powi(2),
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
    /// Approximate covariance of (x, y, yaw), row-major: the inverse of the scan's information
    /// (its final normal matrix over the residuals' variance) plus the prior's.
    pub covariance: [f64; 9],
}

/// A pose the alignment is pulled towards, with standard deviations (x and y in metres along
/// the map's axes, yaw in radians): odometry's prediction. Where the scan constrains the pose
/// (hundreds of points on walls) the prior hardly matters; where it does not (along a
/// corridor, whose two walls say nothing about the position along it), the prior holds the
/// pose instead of leaving it free.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prior {
    pub pose: Pose2,
    pub sigma: [f64; 3],
}

impl Prior {
    /// The log of the prior's density at `pose`, up to a constant.
    pub fn log_density(&self, pose: Pose2) -> f64 {
        let error = [
            pose.x_m - self.pose.x_m,
            pose.y_m - self.pose.y_m,
            wrap(pose.yaw_rad - self.pose.yaw_rad),
        ];
        -0.5 * error
            .iter()
            .zip(self.sigma)
            .map(|(e, s)| (e / s.max(1e-9)).powi(2))
            .sum::<f64>()
    }
}

/// Aligns `points` (the scan in the robot frame) to the map from `initial`.
pub fn align(
    field: &DistanceField,
    points: &[[f64; 2]],
    initial: Pose2,
    params: &IcpParams,
) -> Alignment {
    align_with_prior(field, points, initial, params, None)
}

/// [`align`], pulled towards `prior` if given: each prior axis weighs as much as a scan point
/// whose residual is `huber_m` would at that axis's sigma.
pub fn align_with_prior(
    field: &DistanceField,
    points: &[[f64; 2]],
    initial: Pose2,
    params: &IcpParams,
    prior: Option<&Prior>,
) -> Alignment {
    let stride = match params.most_points {
        0 => 1,
        most => points.len().div_ceil(most).max(1),
    };
    // Each point iterated on stands for `stride` of the scan's: the prior weighs as much
    // against them as against the whole scan.
    let prior_weight = prior.map(|p| {
        (
            p.pose,
            Vector3::from_fn(|i, _| {
                (params.huber_m / p.sigma[i].max(1e-9)).powi(2) / stride as f64
            }),
        )
    });
    let mut pose = initial;
    let mut iterations = 0;
    // The directions of the walls the scan's points lie on, worked out the first time a point
    // falls where the map cannot say (never, in a map that looked everywhere the robot does).
    let orientations = field
        .orientations()
        .filter(|_| params.orientation_lever_m > 0.0);
    let mut directions: Option<Vec<Option<f64>>> = None;
    // Per point, whether its beam strikes a wall's unseen side: worked out when first matched
    // and again every few iterations, as the pose moves.
    let mut unseen: Vec<Option<bool>> = vec![None; points.len()];
    // The scan's walls' turns are weighed by Huber's kernel until the steps settle, then by
    // `orientation_kernel` ([`Kernel::GemanMcClure`]'s basin is a few degrees wide).
    let mut huber_until = if params.orientation_kernel == Kernel::Huber {
        0
    } else {
        HUBER_TURNS_AT_MOST
    };
    let mut swing = Swing::default();
    for iteration in 0..params.iterations {
        let kernel = if iteration < huber_until {
            Kernel::Huber
        } else {
            params.orientation_kernel
        };
        let mut turned = false;
        iterations += 1;
        if iteration > 0 && iteration % UNSEEN_SIDES_EVERY == 0 {
            unseen.fill(None);
        }
        let (mut h, mut g) = (Matrix3::zeros(), Vector3::zeros());
        let mut used = 0usize;
        let (s, c) = pose.yaw_rad.sin_cos();
        for (k, p) in points.iter().enumerate().step_by(stride) {
            let (x, y) = (
                pose.x_m + c * p[0] - s * p[1],
                pose.y_m + s * p[0] + c * p[1],
            );
            let surface = match field.surface(x, y) {
                Surface::At(d, grad)
                    if params.one_sided_walls
                        && d <= params.max_distance_m
                        && *unseen[k].get_or_insert_with(|| {
                            strikes_unseen_side(field, pose, x, y, d, grad)
                        }) =>
                {
                    Surface::CannotSay
                }
                other => other,
            };
            let (j, d, weight) = match surface {
                Surface::At(d, grad) if d <= params.max_distance_m => {
                    used += 1;
                    (jacobian(grad, p, s, c), d, huber_weight(d, params.huber_m))
                }
                Surface::CannotSay => {
                    let Some(orientations) = orientations else {
                        continue;
                    };
                    let directions = directions.get_or_insert_with(|| scan_directions(points));
                    let Some(term) = directions[k].and_then(|direction| {
                        orientation_residual(orientations, direction + pose.yaw_rad, kernel, params)
                    }) else {
                        continue;
                    };
                    turned = true;
                    term
                }
                _ => continue,
            };
            h += j * j.transpose() * weight;
            g += j * (d * weight);
        }
        if let Some((at, weight)) = &prior_weight {
            let error = Vector3::new(
                pose.x_m - at.x_m,
                pose.y_m - at.y_m,
                wrap(pose.yaw_rad - at.yaw_rad),
            );
            for i in 0..3 {
                h[(i, i)] += weight[i];
                g[i] += weight[i] * error[i];
            }
        } else if used < 3 {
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
        let swings = swing.settled(step);
        if let Some(middle) = swings {
            pose.x_m -= middle.x;
            pose.y_m -= middle.y;
            pose.yaw_rad = wrap(pose.yaw_rad - middle.z);
        }
        if swings.is_some() || (step.xy().norm() < 1e-5 && step.z.abs() < 1e-5) {
            if turned && iteration + 1 < huber_until {
                // Settled under Huber's kernel: now under the final one.
                huber_until = iteration + 1;
                swing = Swing::default();
                continue;
            }
            break;
        }
    }
    let inliers = inliers(field, points, pose, params.inlier_m);
    // What the scan says, and the prior at its deviations: the prior's weight in the solve
    // above is how hard it pulls, not how much it knows.
    let mut information =
        scan_information(field, points, pose, params).unwrap_or_else(Matrix3::zeros);
    if let Some(prior) = prior {
        for (i, s) in prior.sigma.iter().enumerate() {
            information[(i, i)] += s.max(1e-9).powi(-2);
        }
    }
    let covariance = information
        .try_inverse()
        .filter(|m| m.iter().all(|v| v.is_finite()))
        .map_or([f64::INFINITY; 9], |m| covariance::from_matrix(&m));
    Alignment {
        pose,
        score: inliers as f64 / points.len().max(1) as f64,
        inliers,
        iterations,
        covariance,
    }
}

/// Each of `points` (robot frame) within `max_distance_m` of a wall at `pose` (the rest are
/// clutter, trimmed): its residual's derivative, the residual (its distance to the wall) and
/// its Huber weight.
fn residuals<'a>(
    field: &'a DistanceField,
    points: &'a [[f64; 2]],
    pose: Pose2,
    params: &'a IcpParams,
) -> impl Iterator<Item = (Vector3<f64>, f64, f64)> + 'a {
    let (s, c) = pose.yaw_rad.sin_cos();
    points.iter().filter_map(move |p| {
        let (d, grad) = field.sample_surface(
            pose.x_m + c * p[0] - s * p[1],
            pose.y_m + s * p[0] + c * p[1],
        )?;
        (d <= params.max_distance_m)
            .then(|| (jacobian(grad, p, s, c), d, huber_weight(d, params.huber_m)))
    })
}

/// A scan's wall seen where the map cannot say (running `direction_rad` in the map's frame):
/// its turn from the nearest of the map's wall directions as a residual of
/// `orientation_lever_m` per radian on the heading alone, and its weight by
/// `orientation_kernel`; `None` for a wall turned beyond `orientation_trim_rad`, which runs its
/// own way.
fn orientation_residual(
    orientations: &WallOrientations,
    direction_rad: f64,
    kernel: Kernel,
    params: &IcpParams,
) -> Option<(Vector3<f64>, f64, f64)> {
    let turn = orientations.offset(direction_rad);
    (turn.abs() <= params.orientation_trim_rad).then(|| {
        let lever = params.orientation_lever_m;
        let r = lever * turn;
        (
            Vector3::new(0.0, 0.0, lever),
            r,
            kernel.weight(r.abs(), params.huber_m),
        )
    })
}

/// At most this many of ICP's iterations weigh the scan's walls' turns by Huber's kernel
/// before [`IcpParams::orientation_kernel`] takes over: Geman-McClure's alone hardly pulls a
/// heading 8 deg off, and the Intel log driven through the tracker (`eval localise --track`)
/// published one pose as tracking 8.8 deg off (none with Huber's, or with Huber's first).
const HUBER_TURNS_AT_MOST: usize = 10;

/// How many iterations apart ICP works out again which returns strike a wall's unseen side.
const UNSEEN_SIDES_EVERY: usize = 5;

/// ICP's last few steps, to tell when the pose jitters in place instead of settling.
///
/// Gauss-Newton on the distance field often does not settle: where a return lies on the edge
/// of one of the field's cells (its gradient is constant within a cell) or on the trimming's
/// bound, each step changes which side it falls, and the pose goes back and forth by a
/// fraction of a millimetre until the iterations run out. In the Willow map four runs in five
/// did, all 30 of their iterations.
#[derive(Debug, Default)]
struct Swing {
    /// The latest steps, newest last.
    steps: Vec<Vector3<f64>>,
}

/// How many of the latest steps [`Swing`] looks at.
const SWING_STEPS: usize = 4;

/// Each of those steps at most this large (a millimetre and 0.06 deg), and together going
/// back and forth: their sum at most half their lengths' sum, in position and in heading.
/// Steps as small that keep going one way (a pose sliding slowly along a corridor) are
/// progress. With 2 mm and 0.11 deg, 2 more windows of the Intel log's `--global` were
/// confidently wrong (8 against 6), and 2 fewer scans tracked with `--track --extend-map`.
const SWING_M: f64 = 1e-3;
const SWING_RAD: f64 = 1e-3;

impl Swing {
    /// After `step`: if the pose is jittering in place, its move from the mean of the poses
    /// its latest steps went through (to subtract from the pose).
    fn settled(&mut self, step: Vector3<f64>) -> Option<Vector3<f64>> {
        if self.steps.len() == SWING_STEPS {
            self.steps.remove(0);
        }
        self.steps.push(step);
        if self.steps.len() < SWING_STEPS {
            return None;
        }
        let small = |s: &Vector3<f64>| s.xy().norm() < SWING_M && s.z.abs() < SWING_RAD;
        let sum: Vector3<f64> = self.steps.iter().sum();
        let lengths: f64 = self.steps.iter().map(|s| s.xy().norm()).sum();
        let turns: f64 = self.steps.iter().map(|s| s.z.abs()).sum();
        let back_and_forth =
            sum.xy().norm() <= 0.5 * lengths + 1e-9 && sum.z.abs() <= 0.5 * turns + 1e-12;
        if !(self.steps.iter().all(small) && back_and_forth) {
            return None;
        }
        // The poses the steps went through, from the latest back: the latest less 0, less
        // the newest step, less the two newest, ...
        let (mut behind, mut total) = (Vector3::zeros(), Vector3::zeros());
        for s in self.steps.iter().rev() {
            total += behind;
            behind += s;
        }
        Some(total / SWING_STEPS as f64)
    }
}

/// Whether the return at (x, y) in the map, seen from `pose`, `d` from a wall whose field has
/// gradient `grad` there, strikes a side of that wall the map never saw.
fn strikes_unseen_side(
    field: &DistanceField,
    pose: Pose2,
    x: f64,
    y: f64,
    d: f64,
    grad: [f64; 2],
) -> bool {
    let (bx, by) = (x - pose.x_m, y - pose.y_m);
    let range = (bx * bx + by * by).sqrt();
    range > 0.0 && field.strikes_unseen_side(x, y, d, grad, [bx / range, by / range])
}

/// d(residual) / d(x, y, yaw) of a point `p` (robot frame) whose world position's distance
/// field has gradient `grad`, at a heading whose sine and cosine are `s` and `c`.
fn jacobian(grad: [f64; 2], p: &[f64; 2], s: f64, c: f64) -> Vector3<f64> {
    // d/d(yaw) of the world point: (-s px - c py, c px - s py).
    Vector3::new(
        grad[0],
        grad[1],
        grad[0] * (-s * p[0] - c * p[1]) + grad[1] * (c * p[0] - s * p[1]),
    )
}

fn huber_weight(d: f64, huber_m: f64) -> f64 {
    if d <= huber_m {
        1.0
    } else {
        huber_m / d
    }
}

/// Neighbouring points of a scan share their errors (the same stretch of wall, placed in the
/// map to about a cell; the same interpolation of the distance field; in a push-broom scan the
/// same floor under the robot), so a thousand of them know the pose far less well than a
/// thousand independent ones would: in the simulated drives, whose truth is known, the pose
/// was 4-5 times further off than the normal matrix said (a mean NEES of 21-25 where 3 is
/// right). Summing the residuals' pull over runs of neighbouring points (a cluster-robust
/// sandwich) did not find it: the shared error barely shows in the residuals (Willow 18.7,
/// the office 27.3). So the scan's covariance is taken as if it held this many times fewer
/// points: 9 brings Willow to a mean NEES of 2.6 and the office to 3.5, with 96 and 94 % of
/// poses within the 95 % bound (`eval localise-sim`). A sensor or map that errs otherwise wants
/// its own: the `localise` service's `--covariance-inflation`, measured with `eval localise-sim
/// --covariance-inflation` or on a log with `eval localise --track --covariance-inflation`,
/// whose NEES should average 3.
pub const COVARIANCE_INFLATION: f64 = 9.0;

/// What the scan alone tells of the pose at `pose` (x, y, yaw), the inverse of its covariance:
/// the Gauss-Newton normal matrix over the residuals' variance, over
/// `params.covariance_inflation`. `None` if fewer than four points reach a wall. Singular
/// where the scan leaves a direction open (along a corridor): it still tells the others,
/// which the prior's information added to it completes.
fn scan_information(
    field: &DistanceField,
    points: &[[f64; 2]],
    pose: Pose2,
    params: &IcpParams,
) -> Option<Matrix3<f64>> {
    let mut h = Matrix3::zeros();
    let (mut sum_squares, mut used) = (0.0, 0usize);
    for (j, d, weight) in residuals(field, points, pose, params) {
        h += j * j.transpose() * weight;
        sum_squares += weight * d * d;
        used += 1;
    }
    if used < 4 {
        return None;
    }
    let variance = (sum_squares / (used - 3) as f64).max(1e-12);
    Some(h / (variance * params.covariance_inflation))
}

/// How many of `points` lie within `inlier_m` of a wall at `pose`.
pub fn inliers(field: &DistanceField, points: &[[f64; 2]], pose: Pose2, inlier_m: f64) -> usize {
    let (s, c) = pose.yaw_rad.sin_cos();
    points
        .iter()
        .filter(|p| {
            field
                .sample_surface(
                    pose.x_m + c * p[0] - s * p[1],
                    pose.y_m + s * p[0] + c * p[1],
                )
                .is_some_and(|(d, _)| d <= inlier_m)
        })
        .count()
}

/// ICP from `initial` and from `initial` turned by +-4 deg, keeping the alignment that fits the
/// most points ([`align_turned`]): a heading error of several degrees is what most often
/// leaves a single ICP run in a wrong minimum.
pub fn align_multi_start(
    field: &DistanceField,
    points: &[[f64; 2]],
    initial: Pose2,
    params: &IcpParams,
) -> Alignment {
    align_turned(field, points, initial, &[0.0, 4.0, -4.0], None, params)
}

/// The turns (degrees) to start ICP from for a heading known to within `sigma_yaw_rad`: every
/// 4 deg across two deviations, and at least +-4 deg.
pub fn turns_across(sigma_yaw_rad: f64) -> Vec<f64> {
    let reach = (2.0 * sigma_yaw_rad.to_degrees() / 4.0)
        .floor()
        .clamp(1.0, 45.0) as i32;
    (-reach..=reach).map(|k| 4.0 * f64::from(k)).collect()
}

/// ICP (with `params`) from `initial` turned by each of `turns_deg` (none: `initial` alone),
/// pulled towards `prior` if given.
///
/// With a prior, of the poses the runs reach the most likely is kept: the scan's
/// [`log_likelihood`] there plus the prior's [`Prior::log_density`] (when every run reaches
/// the same pose, nothing is scored). Not the one that fits the most points, which ignores
/// beams that would pass through a wall and how far the prior says the pose can be: on the
/// Intel log's half split, from five headings, the most likely failed 6.8-7.3 % of scans
/// (seeds 1-3), the best-fitting 7.5-8.4 %.
///
/// Without a prior, the one that fits the most points is kept. The global search ranks each
/// place by the likelihood of its window of scans, refitting the place at each scan; choosing
/// those fits by the same likelihood lets wrong copies of a place score as well as the true
/// one (in the simulated office corridor, 2 wrong of 17 confident relocalisations, against
/// none).
pub fn align_turned(
    field: &DistanceField,
    points: &[[f64; 2]],
    initial: Pose2,
    turns_deg: &[f64],
    prior: Option<&Prior>,
    params: &IcpParams,
) -> Alignment {
    let runs: Vec<Alignment> = turns_deg
        .iter()
        .map(|turn| {
            let start = Pose2 {
                yaw_rad: initial.yaw_rad + turn.to_radians(),
                ..initial
            };
            align_with_prior(field, points, start, params, prior)
        })
        .collect();
    let Some(&first) = runs.first() else {
        return align_with_prior(field, points, initial, params, prior);
    };
    let Some(prior) = prior else {
        return runs
            .into_iter()
            .max_by(|a, b| a.score.total_cmp(&b.score))
            .unwrap_or(first);
    };
    let same = |a: &Alignment, b: &Alignment| {
        (a.pose.x_m - b.pose.x_m).hypot(a.pose.y_m - b.pose.y_m) < 0.01
            && wrap(a.pose.yaw_rad - b.pose.yaw_rad).abs() < 0.2f64.to_radians()
    };
    let mut distinct: Vec<Alignment> = Vec::with_capacity(runs.len());
    for a in runs {
        if distinct.iter().all(|b| !same(&a, b)) {
            distinct.push(a);
        }
    }
    if distinct.len() == 1 {
        return first;
    }
    let likely = |a: &Alignment| log_likelihood(field, points, a.pose) + prior.log_density(a.pose);
    distinct
        .into_iter()
        .map(|a| (a, likely(&a)))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(first, |(a, _)| a)
}

#[cfg(test)]
pub(crate) mod tests {
    use lidarfleet_formats::rosmap::{Cell, OccupancyMap};
    use rand::{Rng, SeedableRng};

    use super::*;

    /// A 10 x 8 m room with an inner wall and a pillar: no symmetry to slide along.
    pub(crate) fn room() -> OccupancyMap {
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

    /// A map of `width` x `height` free 5 cm cells with these rectangles (x0, y0, x1, y1)
    /// occupied.
    fn walled(width: usize, height: usize, walls: &[(f64, f64, f64, f64)]) -> OccupancyMap {
        let mut map = OccupancyMap::new_free(width, height, 0.05, 0.0, 0.0);
        for &(x0, y0, x1, y1) in walls {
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
    fn steps_that_go_back_and_forth_settle_midway_and_steps_that_go_on_do_not() {
        let v = Vector3::new;
        // Two fits 0.2 mm apart, the pose swinging between them: at the fourth step it is at
        // the first again, and settles midway.
        let mut swing = Swing::default();
        let (there, back) = (v(2e-4, 0.0, 1e-4), v(-2e-4, 0.0, -1e-4));
        for step in [there, back, there] {
            assert_eq!(swing.settled(step), None);
        }
        let middle = swing.settled(back).expect("back and forth");
        assert!((middle - v(-1e-4, 0.0, -5e-5)).norm() < 1e-12, "{middle}");
        // Steps as small that keep going the same way are progress.
        let mut swing = Swing::default();
        for _ in 0..8 {
            assert_eq!(swing.settled(v(1e-4, 1e-5, 1e-5)), None);
        }
        // Nor is swinging by centimetres settling.
        let mut swing = Swing::default();
        for k in 0..8 {
            let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
            assert_eq!(swing.settled(v(0.02 * sign, 0.0, 0.0)), None);
        }
    }

    #[test]
    fn the_covariance_widens_with_its_inflation_and_the_pose_does_not_move() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let truth = Pose2 {
            x_m: 2.3,
            y_m: 3.1,
            yaw_rad: 0.4,
        };
        let points = scan(&map, truth, 0.01, 1);
        let at = |inflation| {
            let params = IcpParams {
                covariance_inflation: inflation,
                ..IcpParams::default()
            };
            align(&field, &points, truth, &params)
        };
        let (independent, default) = (at(1.0), at(COVARIANCE_INFLATION));
        assert_eq!(independent.pose, default.pose);
        // With no prior the scan's covariance is all there is: it scales with the inflation.
        for (a, b) in independent.covariance.iter().zip(default.covariance) {
            assert!(
                (b - a * COVARIANCE_INFLATION).abs() <= 1e-9 * b.abs(),
                "{independent:?} {default:?}"
            );
        }
    }

    #[test]
    fn a_scan_thinned_for_its_iterations_settles_where_the_whole_scan_does_and_is_scored_whole() {
        // A corridor with a stub of wall along it, the prediction 0.1 m across it and held
        // there at 1 cm: the match is the scan's pull across the corridor against the prior's.
        let mut map = corridor();
        map.fill_rect(19.0, 0.1, 19.1, 0.6, Cell::Occupied);
        let (field, truth) = (DistanceField::new(&map, 1.0), in_the_corridor());
        let points = scan(&map, truth, 0.005, 3);
        let predicted = Pose2 { y_m: 1.1, ..truth };
        let prior = Prior {
            pose: predicted,
            sigma: [0.01, 0.01, 1f64.to_radians()],
        };
        let whole = align_with_prior(
            &field,
            &points,
            predicted,
            &IcpParams::default(),
            Some(&prior),
        );
        let thinned = IcpParams {
            most_points: points.len() / 4,
            ..IcpParams::default()
        };
        let a = align_with_prior(&field, &points, predicted, &thinned, Some(&prior));
        // The prior pulls the whole scan 2 cm its way; a quarter of the points, each standing
        // for four, is pulled as far.
        assert!(whole.pose.y_m - truth.y_m > 0.01, "{whole:?}");
        assert!(
            (a.pose.y_m - whole.pose.y_m).abs() < 0.002,
            "{a:?} against {whole:?}"
        );
        assert!(
            (a.pose.x_m - whole.pose.x_m).abs() < 0.005,
            "{a:?} against {whole:?}"
        );
        // Scored on every point, not the quarter.
        assert!(a.inliers > points.len() / 2, "{a:?}");
        assert_eq!(a.inliers, whole.inliers);
    }

    /// A corridor 1.6 m wide and 40 m long: its walls fix y and yaw, not x.
    pub(crate) fn corridor() -> OccupancyMap {
        let mut map = OccupancyMap::new_free(800, 40, 0.05, 0.0, 0.0);
        map.fill_rect(0.0, 0.0, 40.0, 0.1, Cell::Occupied);
        map.fill_rect(0.0, 1.9, 40.0, 2.0, Cell::Occupied);
        map
    }

    /// Midway along [`corridor`], turned a little.
    fn in_the_corridor() -> Pose2 {
        Pose2 {
            x_m: 20.0,
            y_m: 1.0,
            yaw_rad: 0.02,
        }
    }

    #[test]
    fn a_prior_holds_only_the_directions_the_scan_leaves_open() {
        let map = corridor();
        let (field, truth) = (DistanceField::new(&map, 1.0), in_the_corridor());
        let points = scan(&map, truth, 0.005, 3);
        let predicted = Pose2 {
            x_m: 20.3,
            y_m: 1.1,
            yaw_rad: 0.02 + 3f64.to_radians(),
        };
        let prior = Prior {
            pose: predicted,
            sigma: [0.1, 0.1, 2f64.to_radians()],
        };
        let a = align_with_prior(
            &field,
            &points,
            predicted,
            &IcpParams::default(),
            Some(&prior),
        );
        assert!((a.pose.y_m - truth.y_m).abs() < 0.01, "{a:?}");
        assert!(
            (a.pose.yaw_rad - truth.yaw_rad).abs() < 0.3f64.to_radians(),
            "{a:?}"
        );
        assert!(
            (a.pose.x_m - predicted.x_m).abs() < 0.01,
            "x stays predicted: {a:?}"
        );
        assert!(a.covariance.iter().all(|v| v.is_finite()));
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

    #[test]
    fn with_walls_at_faces_the_field_is_zero_on_the_face_and_rises_on_both_sides() {
        use crate::field::Walls;
        let (hits, solid) = (
            DistanceField::new(&room(), 1.0),
            DistanceField::with_walls(&room(), 1.0, Walls::AtFaces),
        );
        // The left wall's inner face is at x = 0.1.
        let (on_face, _) = solid.sample_surface(0.1, 4.0).unwrap();
        assert!(on_face.abs() < 1e-6, "{on_face}");
        let (outside, g_out) = solid.sample_surface(0.12, 4.0).unwrap();
        let (inside, g_in) = solid.sample_surface(0.08, 4.0).unwrap();
        assert!((outside - 0.02).abs() < 1e-6 && (inside - 0.02).abs() < 1e-6);
        assert!(g_out[0] > 0.99 && g_in[0] < -0.99, "{g_out:?} {g_in:?}");
        // A map built from hits has its wall at the occupied cells' centres, on average where
        // the hits in them fell: the wall's last cell is centred at x = 0.075.
        let (at_centre, _) = hits.sample_surface(0.075, 4.0).unwrap();
        let (at_face, _) = hits.sample_surface(0.1, 4.0).unwrap();
        assert!(
            at_centre.abs() < 1e-6 && at_face > 0.01,
            "{at_centre} {at_face}"
        );
    }

    #[test]
    fn what_the_map_never_observed_is_not_matched_to_its_walls() {
        // A shelf along the room's right wall, 0.3 m in front of it, in a part of the room the
        // map's scans never saw (unknown cells, though its walls are mapped from elsewhere).
        let mut world = room();
        world.fill_rect(9.5, 0.5, 9.6, 3.5, Cell::Occupied);
        let truth = Pose2 {
            x_m: 6.0,
            y_m: 3.0,
            yaw_rad: 0.1,
        };
        let points = scan(&world, truth, 0.005, 4);
        let align_in = |unseen: Cell| {
            let mut map = room();
            map.fill_rect(8.0, 0.1, 9.9, 3.9, unseen);
            // The scan is marched to the cells' faces, as the simulator's is.
            let field = DistanceField::with_walls(&map, 1.0, crate::field::Walls::AtFaces);
            if unseen == Cell::Unknown {
                assert!(
                    field.sample_surface(9.55, 2.0).is_none(),
                    "the shelf's place"
                );
                assert!(field.sample_surface(9.85, 2.0).is_some(), "by the wall");
                assert!(field.sample_surface(7.0, 2.0).is_some(), "observed, free");
            }
            let start = Pose2 {
                x_m: 6.1,
                y_m: 2.9,
                yaw_rad: 0.1 + 2f64.to_radians(),
            };
            let a = align(&field, &points, start, &IcpParams::default());
            (a.pose.x_m - truth.x_m).hypot(a.pose.y_m - truth.y_m)
        };
        let (masked, matched) = (align_in(Cell::Unknown), align_in(Cell::Free));
        assert!(masked < 0.005, "unobserved: {masked} m off");
        assert!(
            matched > 4.0 * masked,
            "had the shelf's returns been matched to the wall behind it: {matched} m against {masked} m"
        );
    }

    #[test]
    fn a_wall_known_only_from_the_corridor_is_not_matched_from_the_room_behind_it() {
        // A room (y from 0 to 3 m) below a corridor (y from 3 to 5 m), the wall between them
        // 0.13 m thick. The map's scans drove the corridor and looked into the room's south
        // end: they saw the wall between only from the corridor, and the room's floor only
        // below y = 1 m.
        let world = walled(
            200,
            102,
            &[
                (0.0, 0.0, 10.0, 0.1),
                (0.0, 2.87, 10.0, 3.0),
                (0.0, 5.0, 10.0, 5.1),
                (0.0, 0.0, 0.1, 5.1),
                (9.9, 0.0, 10.0, 5.1),
            ],
        );
        let mut map = world.clone();
        map.fill_rect(0.0, 1.0, 10.0, 2.95, Cell::Unknown);
        map.fill_rect(0.0, 2.95, 10.0, 3.0, Cell::Occupied);
        let field = DistanceField::with_walls(&map, 1.0, crate::field::Walls::AtFaces);
        assert!(
            field.surface(5.0, 2.88) != Surface::CannotSay,
            "the room's side of the wall, within the margin of its corridor side"
        );
        let truth = Pose2 {
            x_m: 5.0,
            y_m: 0.6,
            yaw_rad: 0.3,
        };
        let points = scan(&world, truth, 0.005, 9);
        let error = |one_sided_walls: bool| {
            let params = IcpParams {
                one_sided_walls,
                ..IcpParams::default()
            };
            let a = align(&field, &points, truth, &params);
            (a.pose.x_m - truth.x_m).hypot(a.pose.y_m - truth.y_m)
        };
        let (one_sided, two_sided) = (error(true), error(false));
        // The room's face of the wall, matched to the corridor's face 8 cm beyond it, pulls
        // the pose towards the corridor; the south wall holds it back.
        assert!(two_sided > 0.02, "both sides matched: {two_sided} m off");
        assert!(one_sided < 0.005, "one side: {one_sided} m off");
    }

    /// A map of a room of the building on the left, its walls along x and y, and from x =
    /// 4.5 m on nothing seen (unknown).
    fn map_with_an_unseen_half() -> DistanceField {
        let mut map = walled(
            200,
            160,
            &[
                (0.0, 0.0, 4.0, 0.1),
                (0.0, 7.9, 4.0, 8.0),
                (0.0, 0.0, 0.1, 8.0),
                (3.9, 0.0, 4.0, 8.0),
            ],
        );
        map.fill_rect(4.5, 0.0, 10.0, 8.0, Cell::Unknown);
        DistanceField::with_walls(&map, 1.0, crate::field::Walls::AtFaces)
    }

    /// The world of [`map_with_an_unseen_half`]: in its unseen half a 4 x 4 m room about (7.2,
    /// 4) turned by `turn_deg`, and the segments of `furniture` ((x0, y0), (x1, y1)), drawn in
    /// 5 mm cells (so that a turned wall is flat to a few millimetres, as a real one is), two
    /// cells thick (so that no ray slips between two touching corners).
    fn unseen_room(turn_deg: f64, furniture: &[[[f64; 2]; 2]]) -> OccupancyMap {
        let mut world = OccupancyMap::new_free(2000, 1600, 0.005, 0.0, 0.0);
        let (s, c) = turn_deg.to_radians().sin_cos();
        let turned = |[x, y]: [f64; 2]| [7.2 + c * x - s * y, 4.0 + s * x + c * y];
        let corners = [[-2.0, -2.0], [2.0, -2.0], [2.0, 2.0], [-2.0, 2.0]].map(turned);
        let sides = (0..4).map(|k| [corners[k], corners[(k + 1) % 4]]);
        for [a, b] in sides.chain(furniture.iter().copied()) {
            for step in 0..=4000 {
                let t = f64::from(step) / 4000.0;
                let (x, y) = (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]));
                if let Some((i, j)) = world.cell_of(x, y) {
                    for (di, dj) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                        world.set(i + di, j + dj, Cell::Occupied);
                    }
                }
            }
        }
        world
    }

    /// The robot in the unseen room of [`unseen_room`], started `start_deg` off and pulled
    /// towards that start: how far off its heading ends (degrees) under `params`.
    fn heading_error_in_unseen_room(
        world: &OccupancyMap,
        start_deg: f64,
        params: &IcpParams,
    ) -> f64 {
        let field = map_with_an_unseen_half();
        let truth = Pose2 {
            x_m: 7.0,
            y_m: 4.2,
            yaw_rad: 0.3,
        };
        let start = Pose2 {
            yaw_rad: truth.yaw_rad + start_deg.to_radians(),
            ..truth
        };
        let prior = Prior {
            pose: start,
            sigma: [0.2, 0.2, 5f64.to_radians()],
        };
        let points = scan(world, truth, 0.005, 9);
        let a = align_with_prior(&field, &points, start, params, Some(&prior));
        assert!(
            (a.pose.x_m - truth.x_m).hypot(a.pose.y_m - truth.y_m) < 1e-6,
            "nothing says where along them: the position stays the start's"
        );
        wrap(a.pose.yaw_rad - truth.yaw_rad).to_degrees()
    }

    #[test]
    fn walls_the_map_never_saw_still_say_the_heading_by_their_directions() {
        // The robot stands in a room the map never saw, and sees nothing else.
        let heading_error = |world: &OccupancyMap, lever: f64| {
            let params = IcpParams {
                orientation_lever_m: lever,
                ..IcpParams::default()
            };
            heading_error_in_unseen_room(world, 6.0, &params)
        };
        let square = unseen_room(0.0, &[]);
        let (with, without) = (heading_error(&square, 1.0), heading_error(&square, 0.0));
        assert!(
            with.abs() < 0.3,
            "its walls turned to the map's: {with} deg off"
        );
        assert!(
            (without - 6.0).abs() < 0.01,
            "without them: {without} deg off"
        );
        // A room that runs its own way (20 deg from the building's) says nothing.
        let askew = heading_error(&unseen_room(20.0, &[]), 1.0);
        assert!((askew - 6.0).abs() < 0.01, "a room askew: {askew} deg off");
    }

    #[test]
    fn a_shelf_set_askew_in_a_room_the_map_never_saw_hardly_turns_it() {
        // The room runs with the building; a 2.5 m shelf in it is turned 7 deg.
        let shelf = {
            let (s, c) = 7f64.to_radians().sin_cos();
            [[6.0, 5.3], [6.0 + 2.5 * c, 5.3 + 2.5 * s]]
        };
        let world = unseen_room(0.0, &[shelf]);
        let heading_error = |orientation_kernel: Kernel| {
            let params = IcpParams {
                orientation_kernel,
                ..IcpParams::default()
            };
            heading_error_in_unseen_room(&world, 1.0, &params).abs()
        };
        let (huber, geman_mcclure) = (
            heading_error(Kernel::Huber),
            heading_error(Kernel::GemanMcClure),
        );
        // Under Huber's kernel the shelf pulls as hard as a wall a few degrees off does.
        assert!(huber > 0.5, "Huber: {huber} deg off");
        assert!(
            geman_mcclure < 0.15,
            "Geman-McClure: {geman_mcclure} deg off"
        );
    }
}
