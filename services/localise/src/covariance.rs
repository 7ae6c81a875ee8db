//! A pose's covariance: carried through odometry's motion, and checked against the truth.
//!
//! Covariances are row-major 3x3 over (x, y, yaw) in the map frame, as
//! [`lidarfleet_proto::localisation::PoseEstimate`] carries them.

use lidarfleet_proto::localisation::wrap_angle as wrap;
use lidarfleet_proto::localisation::Pose2;
use nalgebra::Matrix3;

pub fn to_matrix(covariance: &[f64; 9]) -> Matrix3<f64> {
    Matrix3::from_row_slice(covariance)
}

pub fn from_matrix(m: &Matrix3<f64>) -> [f64; 9] {
    let mut out = [0.0; 9];
    for (r, row) in out.chunks_exact_mut(3).enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    out
}

/// `covariance` (of `pose`) carried through a step of odometry (`step`, in the robot frame)
/// whose own error has deviations `step_sigma` (x and y in metres along and across the robot,
/// yaw in radians): the covariance of `pose.compose(step)`, to first order. A heading error
/// swings the step sideways, so position uncertainty grows with the heading's.
pub fn propagate(
    covariance: &[f64; 9],
    pose: Pose2,
    step: Pose2,
    step_sigma: [f64; 3],
) -> [f64; 9] {
    let (s, c) = pose.yaw_rad.sin_cos();
    // d(pose . step) / d(pose), and / d(step).
    let f = Matrix3::new(
        1.0,
        0.0,
        -(s * step.x_m + c * step.y_m),
        0.0,
        1.0,
        c * step.x_m - s * step.y_m,
        0.0,
        0.0,
        1.0,
    );
    let g = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
    let q = Matrix3::from_diagonal(&step_sigma.map(|v| v * v).into());
    from_matrix(&(f * to_matrix(covariance) * f.transpose() + g * q * g.transpose()))
}

/// A diagonal covariance with deviations `sigma` (x, y in metres, yaw in radians).
pub fn diagonal(sigma: [f64; 3]) -> [f64; 9] {
    from_matrix(&Matrix3::from_diagonal(&sigma.map(|v| v * v).into()))
}

/// The normalised estimation error squared of `estimate` against `truth`: e' P^-1 e. Where the
/// covariance says how far off the pose is, it averages 3 (the degrees of freedom) and exceeds
/// [`NEES_95`] one time in twenty; `None` if the covariance cannot be inverted or is not
/// positive along the error (a malformed one).
pub fn nees(estimate: Pose2, truth: Pose2, covariance: &[f64; 9]) -> Option<f64> {
    let e = nalgebra::Vector3::new(
        estimate.x_m - truth.x_m,
        estimate.y_m - truth.y_m,
        wrap(estimate.yaw_rad - truth.yaw_rad),
    );
    let inverse = to_matrix(covariance).try_inverse()?;
    let v = (e.transpose() * inverse * e)[(0, 0)];
    (v.is_finite() && v >= 0.0).then_some(v)
}

/// The 95th percentile of the chi-squared distribution with 3 degrees of freedom.
pub const NEES_95: f64 = 7.815;

/// What a run of [`nees`] values says of the covariances they came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Consistency {
    pub poses: usize,
    /// Mean NEES: 3 where the covariance is right, more where it claims too much.
    pub mean: f64,
    pub median: f64,
    /// Fraction within [`NEES_95`]: 0.95 where the covariance is right.
    pub within_95: f64,
}

impl Consistency {
    pub fn of(values: &[f64]) -> Option<Self> {
        if values.is_empty() {
            return None;
        }
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        let n = sorted.len();
        Some(Self {
            poses: n,
            mean: sorted.iter().sum::<f64>() / n as f64,
            median: sorted[n / 2],
            within_95: sorted.partition_point(|v| *v <= NEES_95) as f64 / n as f64,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn errors_drawn_from_the_covariance_average_three() {
        let sigma = [0.05, 0.02, 0.01];
        let unit = Normal::new(0.0, 1.0).unwrap();
        // The NEES, against `claimed`, of 20 000 errors drawn with `sigma`.
        let drawn_against = |claimed: &[f64; 9]| -> Vec<f64> {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
            (0..20_000)
                .map(|_| {
                    let estimate = Pose2 {
                        x_m: sigma[0] * unit.sample(&mut rng),
                        y_m: sigma[1] * unit.sample(&mut rng),
                        yaw_rad: sigma[2] * unit.sample(&mut rng),
                    };
                    nees(estimate, Pose2::IDENTITY, claimed).unwrap()
                })
                .collect()
        };
        let c = Consistency::of(&drawn_against(&diagonal(sigma))).unwrap();
        assert!((c.mean - 3.0).abs() < 0.1, "{c:?}");
        assert!((c.within_95 - 0.95).abs() < 0.01, "{c:?}");
        // Claiming half the deviation quadruples it.
        let halved = Consistency::of(&drawn_against(&diagonal(sigma.map(|s| s / 2.0)))).unwrap();
        let mean = halved.mean;
        assert!((mean - 12.0).abs() < 0.4, "{mean}");
    }

    #[test]
    fn a_covariance_that_is_not_positive_gives_no_nees() {
        let off = Pose2 {
            x_m: 0.1,
            ..Pose2::IDENTITY
        };
        let mut negative = diagonal([0.1, 0.1, 0.1]);
        negative[0] = -0.01;
        assert_eq!(nees(off, Pose2::IDENTITY, &negative), None);
        assert_eq!(nees(off, Pose2::IDENTITY, &[0.0; 9]), None, "singular");
        assert_eq!(
            nees(off, Pose2::IDENTITY, &diagonal([0.1, 0.1, 0.1])),
            Some(1.0)
        );
    }

    #[test]
    fn propagation_matches_poses_drawn_and_moved() {
        // A pose uncertain mostly in heading, then driven 2 m ahead: the heading's error
        // becomes a sideways one of 2 m times it.
        let pose = Pose2 {
            x_m: 1.0,
            y_m: -2.0,
            yaw_rad: 0.7,
        };
        let step = Pose2 {
            x_m: 2.0,
            y_m: 0.0,
            yaw_rad: 0.1,
        };
        let start = diagonal([0.01, 0.01, 0.05]);
        let step_sigma = [0.03, 0.01, 0.02];
        let predicted = to_matrix(&propagate(&start, pose, step, step_sigma));
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let unit = Normal::new(0.0, 1.0).unwrap();
        let n = 50_000;
        let end = pose.compose(&step);
        let mut sampled = Matrix3::zeros();
        for _ in 0..n {
            let p = Pose2 {
                x_m: pose.x_m + 0.01 * unit.sample(&mut rng),
                y_m: pose.y_m + 0.01 * unit.sample(&mut rng),
                yaw_rad: pose.yaw_rad + 0.05 * unit.sample(&mut rng),
            };
            let s = Pose2 {
                x_m: step.x_m + step_sigma[0] * unit.sample(&mut rng),
                y_m: step.y_m + step_sigma[1] * unit.sample(&mut rng),
                yaw_rad: step.yaw_rad + step_sigma[2] * unit.sample(&mut rng),
            };
            let q = p.compose(&s);
            let e =
                nalgebra::Vector3::new(q.x_m - end.x_m, q.y_m - end.y_m, q.yaw_rad - end.yaw_rad);
            sampled += e * e.transpose() / n as f64;
        }
        for (a, b) in predicted.iter().zip(sampled.iter()) {
            assert!(
                (a - b).abs() < 0.05 * predicted.max(),
                "{predicted} against {sampled}"
            );
        }
        // Across the robot's heading the deviation is about 2 m x 0.05 rad.
        let across = nalgebra::Vector3::new(-pose.yaw_rad.sin(), pose.yaw_rad.cos(), 0.0);
        let var = (across.transpose() * predicted * across)[(0, 0)];
        assert!((var.sqrt() - 0.1).abs() < 0.01, "{}", var.sqrt());
    }
}
