//! How likely a scan is at a pose in the map: what ranks the places a relocalisation finds,
//! and the alignments ICP reaches from several starts.

use std::f64::consts::SQRT_2;

use lidarfleet_proto::localisation::Pose2;

use crate::field::DistanceField;

/// A hit's spread about its wall.
const SIGMA_M: f64 = 0.05;
/// The share of returns that are hits on the map's walls; the rest fall anywhere.
const HIT: f64 = 0.9;

/// The likelihood's densities (per metre of distance to the nearest wall).
struct Densities {
    /// A hit's Gaussian at its wall.
    peak: f64,
    /// A return that is no hit: uniform over the field's range.
    outlier: f64,
    /// A return where the map never looked: anything may be there, as likely as anywhere in
    /// the field's range.
    unknown: f64,
}

impl Densities {
    fn of(field: &DistanceField) -> Self {
        Self {
            peak: HIT / (SIGMA_M * (std::f64::consts::TAU).sqrt()),
            outlier: (1.0 - HIT) / field.cap_m(),
            unknown: 1.0 / field.cap_m(),
        }
    }
}

/// How much a return where the map cannot say what is there ([`DistanceField::cannot_say`])
/// is worth against one on a wall, each measured by its log-likelihood over a return on floor
/// the map saw free (an outlier): about half (0.54 with a 1 m field). What the global search's
/// match grid gives such cells, so that it ranks places as [`log_likelihood`] will.
pub fn unknown_share(field: &DistanceField) -> f64 {
    let d = Densities::of(field);
    (d.unknown / d.outlier).ln() / ((d.peak + d.outlier) / d.outlier).ln()
}

/// The scan's log-likelihood at `pose`: each point's distance to the nearest wall under a
/// mixture of a 5 cm Gaussian (a hit) and a uniform outlier over the field's range, and each
/// beam that would have had to pass through a wall before its return counted as an outlier.
/// A point where the map cannot say what is there ([`DistanceField::cannot_say`]) is as likely
/// as anywhere in the field's range: ten times an outlier where the map saw free floor, but a
/// seventh of a hit. Scans of more than 300 points are evenly thinned to about 300, the sum
/// scaled back up.
pub fn log_likelihood(field: &DistanceField, points: &[[f64; 2]], pose: Pose2) -> f64 {
    let Densities {
        peak,
        outlier,
        unknown,
    } = Densities::of(field);
    let (s, c) = pose.yaw_rad.sin_cos();
    let step = 0.5 * field.resolution_m();
    // Every point counts, but at most about 300 are cast (the free-space check walks each beam):
    // the rest are represented by the ones cast.
    let stride = points.len().div_ceil(300).max(1);
    let mut total = 0.0;
    for p in points.iter().step_by(stride) {
        let (x, y) = (
            pose.x_m + c * p[0] - s * p[1],
            pose.y_m + s * p[0] + c * p[1],
        );
        let d = field.sample(x, y).map_or(field.cap_m(), |(d, _)| d);
        let fits = if field.cannot_say(x, y, d) {
            unknown
        } else {
            peak * (-0.5 * (d / SIGMA_M).powi(2)).exp() + outlier
        };
        // Free space: the beam crossed everything before its last 3 cells (half-cell steps).
        let range = p[0].hypot(p[1]);
        let (ux, uy) = ((x - pose.x_m) / range, (y - pose.y_m) / range);
        let mut t = step;
        let mut blocked = false;
        while t < range - 6.0 * step {
            let Some((d, _)) = field.sample(pose.x_m + ux * t, pose.y_m + uy * t) else {
                t += step;
                continue;
            };
            if d < 0.25 * step {
                blocked = true;
                break;
            }
            // The steps that cannot reach a wall are skipped: the field, bilinear between
            // cell centres, falls by at most sqrt(2) m a metre.
            t += step * ((d - 0.25 * step) / (SQRT_2 * step)).floor().max(1.0);
        }
        total += if blocked { outlier.ln() } else { fits.ln() };
    }
    total * stride as f64
}
