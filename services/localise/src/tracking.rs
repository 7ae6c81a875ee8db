//! Tracking: each scan matched near the pose odometry predicts, and accepted only where the
//! match supports it.

use lidarfleet_proto::localisation::wrap_angle as wrap;
use lidarfleet_proto::localisation::{LocaliserStatus, Pose2};
use nalgebra::{Matrix3, Vector3};

use crate::covariance;
use crate::field::DistanceField;
use crate::global::GlobalParams;
use crate::icp::{
    align_turned, align_with_prior, inliers, turns_across, Alignment, IcpParams, Prior,
};
use crate::likelihood::log_likelihood;

#[derive(Debug, Clone, PartialEq)]
pub struct TrackerParams {
    /// Fraction of a scan's points that must lie on walls for a match to be accepted.
    pub min_score: f64,
    /// How far a match may move the pose from the prediction, between two scans: further is a
    /// wrong minimum (an obstacle the map lacks, a corridor alike along its length), not a
    /// correction odometry could need.
    pub max_jump_m: f64,
    pub max_turn_deg: f64,
    /// Scans with fewer points are not matched (status `Degraded`, as for a scan that neither
    /// matches nor fits the prediction).
    pub min_points: usize,
    /// Scans in a row that support neither the match nor the prediction (fewer than
    /// `min_score` of their points on walls at either) before the status is `Lost`.
    pub lost_after: u32,
    /// Or this far driven on odometry alone: scans far apart (a log recorded as the robot
    /// moved, a stream that slows) reach few scans in a row while odometry's drift grows.
    pub lost_after_m: f64,
    /// How far odometry's prediction may be off at a scan (x, y in metres, yaw in radians):
    /// the match is pulled towards the prediction with these, so directions the scan leaves
    /// open (along a corridor) keep the prediction instead of drifting, and each scan's noise
    /// is averaged with what the scans before it said. Wheel odometry errs by well under a
    /// millimetre over one 25 ms scan; these also carry the uncertainty of the pose it starts
    /// from.
    pub prediction_sigma: [f64; 3],
    /// How much more odometry's prediction may be off for the motion it measured: what a
    /// scan every few centimetres never notices, but scans a metre apart (a log recorded only
    /// as the robot moved, a slow or dropped scan stream) do.
    pub odometry_drift: OdometryDrift,
    /// The same with no odometry (the pose is predicted to stay where it was): as far as the
    /// robot can move between two scans.
    pub unpredicted_sigma: [f64; 3],
    /// The matcher's settings; points further than `max_distance_m` from the map's walls at
    /// the prediction are clutter (people, furniture), not walls.
    pub icp: IcpParams,
}

impl Default for TrackerParams {
    fn default() -> Self {
        Self {
            min_score: 0.5,
            max_jump_m: 0.3,
            max_turn_deg: 10.0,
            min_points: 20,
            lost_after: 40,
            lost_after_m: 3.0,
            prediction_sigma: [0.02, 0.02, 0.5f64.to_radians()],
            odometry_drift: OdometryDrift::default(),
            unpredicted_sigma: [0.5, 0.5, 10f64.to_radians()],
            icp: IcpParams {
                max_distance_m: 0.2,
                ..IcpParams::default()
            },
        }
    }
}

impl TrackerParams {
    /// The defaults with the scan's covariance taken as if it held `inflation` times fewer
    /// independent points ([`IcpParams::covariance_inflation`]).
    pub fn with_covariance_inflation(inflation: f64) -> Self {
        let defaults = Self::default();
        Self {
            icp: IcpParams {
                covariance_inflation: inflation,
                ..defaults.icp
            },
            ..defaults
        }
    }
}

/// How odometry's error grows with the motion it measures (after the motion model of Thrun,
/// Burgard and Fox's "Probabilistic Robotics", 5.4, that AMCL's `odom_alpha` parameters set):
/// each deviation grows in proportion to the distance driven and the angle turned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryDrift {
    /// Position error per metre driven (m/m).
    pub xy_per_m: f64,
    /// Position error per radian turned (m/rad): wheels slip as the robot turns, even on
    /// the spot.
    pub xy_per_rad: f64,
    /// Heading error per radian turned (rad/rad).
    pub yaw_per_rad: f64,
    /// Heading error per metre driven (rad/m): wheels of unequal size, slip.
    pub yaw_per_m: f64,
}

impl Default for OdometryDrift {
    /// 10 % of the distance, 10 % of the turn and 5.7 deg a metre: wide enough for the Intel
    /// lab log's raw odometry, whose heading disagrees with the corrected poses' by 4-5 deg a
    /// metre. At 40 scans a second it adds under 0.1 deg and 2 mm.
    fn default() -> Self {
        Self {
            xy_per_m: 0.1,
            xy_per_rad: 0.1,
            yaw_per_rad: 0.1,
            yaw_per_m: 0.1,
        }
    }
}

impl OdometryDrift {
    /// `sigma` (x, y in metres, yaw in radians) widened for a step of odometry.
    pub fn widen(&self, sigma: [f64; 3], step: Pose2) -> [f64; 3] {
        let driven = step.x_m.hypot(step.y_m);
        let turned = wrap(step.yaw_rad).abs();
        let xy = self.xy_per_m * driven + self.xy_per_rad * turned;
        let yaw = self.yaw_per_rad * turned + self.yaw_per_m * driven;
        [sigma[0].hypot(xy), sigma[1].hypot(xy), sigma[2].hypot(yaw)]
    }
}

/// A prediction whose heading is known to less than this (one deviation) is matched from
/// several headings ([`turns_across`]), as a pose given with its uncertainty is.
const TURNED_FROM_RAD: f64 = 2.0 * std::f64::consts::PI / 180.0;

/// The outcome of one scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Track {
    pub pose: Pose2,
    /// The match's score (0 when the scan was not matched).
    pub score: f64,
    /// Row-major (x, y, yaw): the match's where one was accepted; otherwise the last one
    /// carried through odometry's motion since, growing with its drift.
    pub covariance: [f64; 9],
    pub status: LocaliserStatus,
    /// Whether the match was accepted (otherwise the pose is the prediction).
    pub accepted: bool,
    /// The pose was unpinned with this scan because odometry and the scans disagreed.
    pub unpinned: Option<Unpinned>,
}

/// Why odometry and the scans were found to disagree (a slip of the wheels, or matches
/// holding the pose in a wrong place), and by how far, in metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Unpinned {
    /// The tracked poses moved this far from odometry's motion over [`DISAGREEMENT_OVER_M`].
    MovedAgainstOdometry { off_m: f64 },
    /// [`FAR_BETTER_SCANS`] matches in a row this far from the prediction fitted the scans
    /// far better than it, each refused for the jump.
    FitFarBetter { off_m: f64 },
}

#[derive(Debug, Clone)]
pub struct Tracker {
    params: TrackerParams,
    pose: Pose2,
    /// The pose's covariance (row-major x, y, yaw).
    covariance: [f64; 9],
    poor_in_a_row: u32,
    /// Driven (by odometry) since the last scan that supported the pose.
    unsupported_m: f64,
    /// Until a first match is accepted, how uncertain the pose it was given is (x, y in
    /// metres, yaw in radians); `None` once tracking.
    settling: Option<[f64; 3]>,
    /// After a step of odometry whose prediction may be 0.3 m off (a gap in odometry: a cut
    /// link, a restarted router), or where odometry and the matches disagree (a slip of the
    /// wheels; [`DISAGREEING_M`], [`FAR_BETTER_SCANS`]), the pose is not pinned until the scans
    /// since have pinned it ([`PINNED_SIGMA_M`]); meanwhile its covariance is what they have
    /// told, and it is not published as tracking.
    unpinned: bool,
    /// Driven (by odometry) since the pose was given, fixed or last pinned: a match's move is
    /// refused as unexplained only past [`UNEXPLAINED_AFTER_M`].
    pinned_m: f64,
    /// The next step spans a gap in the scans ([`Self::spans_gap`]).
    spans_gap: bool,
    /// How far the accepted poses have moved against odometry since the last check
    /// ([`DISAGREEING_M`]).
    disagreement: Disagreement,
    /// Matches in a row refused only for how far they moved the pose, each fitting many more
    /// points than the prediction ([`FAR_BETTER_SCANS`]).
    far_better_in_a_row: u32,
}

/// How far the tracked poses have moved from odometry's predictions, added up over steps
/// (x, y in the map frame), and the metres odometry drove over those steps.
#[derive(Debug, Clone, Copy, Default)]
struct Disagreement {
    driven_m: f64,
    off: [f64; 2],
}

/// Over each [`DISAGREEMENT_OVER_M`] odometry drives, the tracked poses moving this much
/// further from odometry's motion (three deviations of odometry's 10 % error) say that
/// either odometry slipped or the matches hold the pose in a wrong place: the pose is not
/// pinned along the disagreement until the scans pin it again.
const DISAGREEING_M: f64 = 0.3;
const DISAGREEMENT_OVER_M: f64 = 1.0;

/// This many matches in a row that moved the pose further than it may move between two scans
/// (up to [`FAR_BETTER_MOST_M`]) and fitted a tenth of the scan's points more than the
/// prediction did say the prediction is off along the move: the pose is not pinned along it
/// until the scans pin it again.
const FAR_BETTER_SCANS: u32 = 5;
const FAR_BETTER_MOST_M: f64 = 1.0;

/// `covariance` (row-major x, y, yaw) widened by a deviation of `(dx, dy)` along that move.
fn widened_along(covariance: &mut [f64; 9], dx: f64, dy: f64) {
    covariance[0] += dx * dx;
    covariance[1] += dx * dy;
    covariance[3] += dx * dy;
    covariance[4] += dy * dy;
}

/// The largest deviation of heading a prediction is matched across (see `Tracker::update`).
const MOST_TRACKED_TURN_DEG: f64 = 10.0;

/// A pose is pinned when it is known to within this (the larger deviation in the plane):
/// three deviations are the 0.3 m at which a pose counts as wrong. A prediction known less
/// well is not published as tracking until the scans pin it. After a gap in odometry in a
/// corridor, the first scan pins the pose across the corridor and leaves it along it, where
/// odometry's error through the gap stays until the scans see a doorway.
pub const PINNED_SIGMA_M: f64 = 0.1;

/// The larger deviation in the plane of a covariance (row-major x, y, yaw).
fn plane_sigma_m(covariance: &[f64; 9]) -> f64 {
    let (a, b, c) = (covariance[0], covariance[1], covariance[4]);
    ((a + c) / 2.0 + ((a - c) / 2.0).hypot(b)).max(0.0).sqrt()
}

/// The information a match's scan alone holds: that of its solve, `matched` (its covariance),
/// less the pull towards the prediction with deviations `pulled`. `None` if `matched` does not
/// invert.
fn scan_information(matched: &[f64; 9], pulled: [f64; 3]) -> Option<Matrix3<f64>> {
    let mut scan = covariance::to_matrix(matched).try_inverse()?;
    for (i, s) in pulled.iter().enumerate() {
        scan[(i, i)] -= s.max(1e-9).powi(-2);
    }
    Some((scan + scan.transpose()) * 0.5)
}

/// Whether a covariance and a gain are usable: finite, with positive variances.
fn usable(known: &Matrix3<f64>, gain: &Matrix3<f64>) -> bool {
    known.iter().chain(gain.iter()).all(|v| v.is_finite()) && (0..3).all(|i| known[(i, i)] > 0.0)
}

/// What is known after a match whose scan alone holds the information `scan`
/// ([`scan_information`]): it added to the prediction's own, `predicted` (a Kalman filter's
/// update of the covariance), and how much of the match's move from the prediction that
/// information carries (the filter's gain, `(P^-1 + I)^-1 I`). `None` if either does not
/// invert.
fn updated(scan: &Matrix3<f64>, predicted: &[f64; 9]) -> Option<([f64; 9], Matrix3<f64>)> {
    let known = (scan + covariance::to_matrix(predicted).try_inverse()?).try_inverse()?;
    let known = (known + known.transpose()) * 0.5;
    let gain = known * scan;
    usable(&known, &gain).then(|| (covariance::from_matrix(&known), gain))
}

/// [`updated`]'s gain where the pull is all the prediction knows: the match's covariance
/// times the scan's information.
fn gain(matched: &[f64; 9], pulled: [f64; 3]) -> Option<Matrix3<f64>> {
    let known = covariance::to_matrix(matched);
    let gain = known * scan_information(matched, pulled)?;
    usable(&known, &gain).then_some(gain)
}

/// A match's move from the prediction whose normalised square (against the prediction's
/// covariance and the match's together, over x, y and yaw) is beyond this is one neither
/// explains: the chi-squared distribution's 99.9th percentile for 3 degrees of freedom.
const UNEXPLAINED_MOVE: f64 = 16.27;

/// Where the gain along a match's move in the plane is under this, the scan knows less about
/// the move than the prediction does.
const WEAK_GAIN: f64 = 0.5;

/// A pose just given, fixed or pinned after a gap may be wrong with a covariance that says
/// otherwise (one scan's match at a doorway can pin it 0.3 m off along a corridor): for this
/// far the scans may still move it as before, unrefused. In the Compose test, with the
/// refusal from the moment of pinning, such a pose after r2's cut stayed 0.29-0.33 m off for
/// 1.9 s, where before the scans after had pulled it back within 0.1 s.
const UNEXPLAINED_AFTER_M: f64 = 2.0;

/// Whether `matched`'s move from `predicted` is one its scan knows little about (the gain along
/// it under [`WEAK_GAIN`], with the solve pulled by `pulled`) and neither the prediction's
/// covariance (`carried`) nor the match's own explains ([`UNEXPLAINED_MOVE`]).
fn unexplained_move(
    predicted: Pose2,
    matched: &Alignment,
    carried: &[f64; 9],
    pulled: [f64; 3],
) -> bool {
    let d = difference(predicted, matched.pose);
    let Some(gain) = gain(&matched.covariance, pulled) else {
        return false;
    };
    let moved = d.x.hypot(d.y);
    if moved < 1e-9 {
        return false;
    }
    let along = Vector3::new(d.x / moved, d.y / moved, 0.0);
    if (along.transpose() * gain * along)[(0, 0)] >= WEAK_GAIN {
        return false;
    }
    let both = covariance::to_matrix(carried) + covariance::to_matrix(&matched.covariance);
    both.try_inverse()
        .is_some_and(|inverse| (d.transpose() * inverse * d)[(0, 0)] > UNEXPLAINED_MOVE)
}

/// After a gap in odometry the scan is also matched from starts this far apart along the
/// direction in the plane its information knows least (along a corridor): from 0.3 m along
/// a corridor, a doorway can hold ICP in a wrong minimum whose information claims to pin the
/// pose.
const ALONG_STEP_M: f64 = 0.2;

/// Those starts reach this many deviations of the carried covariance in the plane either side
/// of the prediction, and no further than [`MOST_ALONG_M`].
const ALONG_REACH: f64 = 2.5;
const MOST_ALONG_M: f64 = 1.2;

/// Two matches further apart than this in the plane are different places: half the 0.3 m at
/// which a pose counts as wrong.
const RIVAL_APART_M: f64 = 0.15;

/// Where the most likely match's share of the tempered likelihood (the global search's,
/// [`GlobalParams::tempering`]) against its best rival is under this, the scan cannot tell the
/// two places apart.
const TELLS_APART: f64 = 0.95;

/// How far either side of a match its scan's likelihood is looked at to say what the scan
/// knows along its weakest direction ([`likelihood_information`]).
const PROFILE_M: [f64; 3] = [0.1, 0.2, 0.3];

/// The unit direction in the plane (x, y, 0) of the major axis of the symmetric block
/// `[[a, b], [b, c]]`, and its two eigenvalues, the larger first.
fn major_axis(a: f64, b: f64, c: f64) -> (Vector3<f64>, f64, f64) {
    let mean = 0.5 * (a + c);
    let spread = (0.5 * (a - c)).hypot(b);
    // The major axis is at half the angle of (a - c, 2b).
    let (sin, cos) = (0.5 * (2.0 * b).atan2(a - c)).sin_cos();
    (Vector3::new(cos, sin, 0.0), mean + spread, mean - spread)
}

/// The unit direction in the plane (x, y, 0) that the information `scan` knows least: square
/// to its block's major axis.
fn weakest(scan: &Matrix3<f64>) -> Vector3<f64> {
    let (major, _, _) = major_axis(scan[(0, 0)], scan[(0, 1)], scan[(1, 1)]);
    Vector3::new(-major.y, major.x, 0.0)
}

/// The unit direction in the plane (x, y, 0) that `covariance` (row-major x, y, yaw) knows
/// least, where it knows it at least twice less well (in deviation) than the direction square
/// to it; `None` where it knows the plane about alike (just after a gap).
///
/// Once a scan after a gap has pinned the pose across a corridor, its weakest direction is
/// the one each later scan's is capped along: a scan's own weakest direction turns by a degree
/// or so from scan to scan with clutter, and the information across the corridor, 10^5 times
/// more, then constrains a line turned by as much each time; a few such lines cross, and pinned
/// the pose 1 m off along a corridor of pillars alike (unit test below).
fn least_known(covariance: &[f64; 9]) -> Option<Vector3<f64>> {
    let (major, most, least) = major_axis(covariance[0], covariance[1], covariance[4]);
    (most > 4.0 * least.max(0.0)).then_some(major)
}

/// While the pose is unpinned after a gap, the direction in the plane the scans are matched
/// from starts along and their information capped along: the one `carried` (the prediction's
/// covariance) knows least ([`least_known`]), or, where it knows the plane about alike, the one
/// the scan `scan` (its information) knows least.
fn unpinned_along(carried: &[f64; 9], scan: Option<&Matrix3<f64>>) -> Option<Vector3<f64>> {
    least_known(carried).or_else(|| scan.map(weakest))
}

/// `pose` moved by `t` along the unit direction `along` in the plane.
fn shifted(pose: Pose2, along: &Vector3<f64>, t: f64) -> Pose2 {
    Pose2 {
        x_m: pose.x_m + t * along.x,
        y_m: pose.y_m + t * along.y,
        ..pose
    }
}

/// The starts [`ALONG_STEP_M`] apart along `along` (a unit direction in the plane) either side
/// of `predicted` (which is not among them), out to [`ALONG_REACH`] of the larger deviation
/// of `carried` (row-major x, y, yaw), turned to `yaw_rad`.
fn starts_along(
    predicted: Pose2,
    yaw_rad: f64,
    along: &Vector3<f64>,
    carried: &[f64; 9],
) -> Vec<Pose2> {
    let reach = (ALONG_REACH * plane_sigma_m(carried)).min(MOST_ALONG_M);
    let most = (reach / ALONG_STEP_M).floor() as i32;
    (-most..=most)
        .filter(|k| *k != 0)
        .map(|k| Pose2 {
            yaw_rad,
            ..shifted(predicted, along, f64::from(k) * ALONG_STEP_M)
        })
        .collect()
}

/// Of `first` and ICP's matches (with `params`, pulled by `prior`) from `starts`, the most
/// likely (the scan's [`log_likelihood`] and the prior's density there), and, if the scan
/// cannot tell it from the most likely match over [`RIVAL_APART_M`] away ([`TELLS_APART`]),
/// that rival.
fn most_likely_along(
    field: &DistanceField,
    points: &[[f64; 2]],
    first: Alignment,
    starts: &[Pose2],
    prior: &Prior,
    params: &IcpParams,
) -> (Alignment, Option<Alignment>) {
    let likely = |a: &Alignment| log_likelihood(field, points, a.pose) + prior.log_density(a.pose);
    let mut matches = vec![(first, likely(&first))];
    for start in starts {
        let a = align_with_prior(field, points, *start, params, Some(prior));
        let apart = |b: &(Alignment, f64)| {
            (a.pose.x_m - b.0.pose.x_m).hypot(a.pose.y_m - b.0.pose.y_m) >= 0.01
        };
        if matches.iter().all(apart) {
            matches.push((a, likely(&a)));
        }
    }
    let (best, most) = matches
        .iter()
        .copied()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap_or((first, 0.0));
    let tempering = GlobalParams::default().tempering;
    let rival = matches
        .iter()
        .filter(|(a, _)| {
            (a.pose.x_m - best.pose.x_m).hypot(a.pose.y_m - best.pose.y_m) > RIVAL_APART_M
        })
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .filter(|(_, l)| 1.0 / (1.0 + (tempering * (l - most)).exp()) < TELLS_APART)
        .map(|(a, _)| *a);
    (best, rival)
}

/// What the scan's likelihood says it knows along `along` (a unit direction in the plane)
/// about `at`: for each of [`PROFILE_M`], the information of a Gaussian whose log falls as far
/// as the tempered log-likelihood falls on the side it falls less (0 where it does not fall),
/// the most of them. ICP's own information counts every point the solve weighs, clutter in a
/// doorway included, whose pull may hold the pose 0.3 m from where the walls put it; the
/// likelihood counts only points that fit the map where they land. And a scan that only
/// bounds the pose knows nothing Gaussian about it: heading down a corridor, beams that would
/// pass through a wall ahead rule out every place further on, and leave every place behind
/// alike (the simulated office's likelihood falls by 1,400 nats within 0.5 m ahead of such a
/// match and by none over 1.5 m behind it).
fn likelihood_information(
    field: &DistanceField,
    points: &[[f64; 2]],
    at: Pose2,
    along: &Vector3<f64>,
) -> f64 {
    let tempering = GlobalParams::default().tempering;
    let here = log_likelihood(field, points, at);
    PROFILE_M
        .iter()
        .map(|t| {
            let ahead = log_likelihood(field, points, shifted(at, along, *t));
            let behind = log_likelihood(field, points, shifted(at, along, -t));
            (2.0 * tempering * (here - ahead.max(behind)) / (t * t)).max(0.0)
        })
        .fold(0.0, f64::max)
}

/// After a gap in odometry, what the scan of the match `a` (pulled by `pulled`) knows: its
/// information ([`scan_information`]), along `along` ([`unpinned_along`]; where that is
/// `None`, the direction in the plane the scan knows least) no more than its likelihood says
/// ([`likelihood_information`]), or nothing if it fits a `rival` place along it as well as
/// `a`. Each scan after the gap adds it to what the scans before told, until the pose is
/// pinned. `None` if the match's covariance does not invert.
fn told(
    field: &DistanceField,
    points: &[[f64; 2]],
    a: &Alignment,
    along: Option<Vector3<f64>>,
    rival: bool,
    pulled: [f64; 3],
) -> Option<Matrix3<f64>> {
    let scan = scan_information(&a.covariance, pulled)?;
    let along = along.unwrap_or_else(|| weakest(&scan));
    // A rival lies along that direction (the starts it was found from do): capped along the
    // line between the two instead, the scan's information across the corridor, hundreds of
    // times more, leaks onto the corridor's axis wherever the line is turned from it at all
    // (0.166 m apart and 3 mm across, it pinned the pose 0.3 m off in the simulated office).
    let most = if rival {
        0.0
    } else {
        likelihood_information(field, points, a.pose, &along)
    };
    Some(capped(&scan, &along, most))
}

/// The frame of `along` (a unit vector in the plane), the direction square to it in the plane
/// and the heading, as columns.
fn frame_of(along: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::from_columns(&[*along, Vector3::new(-along.y, along.x, 0.0), Vector3::z()])
}

/// `scan` (an information matrix, x, y, yaw) holding no more than `most` along `along` (a
/// unit vector in the plane): in the frame of `along`, the square to it in the plane and the
/// heading, its row and column for `along` scaled down, which keeps it positive semi-definite
/// and leaves what it holds square to `along` as it was.
fn capped(scan: &Matrix3<f64>, along: &Vector3<f64>, most: f64) -> Matrix3<f64> {
    let frame = frame_of(along);
    let mut local = frame.transpose() * scan * frame;
    let held = local[(0, 0)];
    if held > 0.0 && held <= most {
        return *scan;
    }
    // (Nothing held, or less: what the solve's pull took away was all there was.)
    let scale = if held > 0.0 {
        (most.max(0.0) / held).sqrt()
    } else {
        0.0
    };
    for i in 0..3 {
        local[(0, i)] *= scale;
        local[(i, 0)] *= scale;
    }
    frame * local * frame.transpose()
}

/// The move from `from` to `to` (x, y, yaw in the map frame).
fn difference(from: Pose2, to: Pose2) -> Vector3<f64> {
    Vector3::new(
        to.x_m - from.x_m,
        to.y_m - from.y_m,
        wrap(to.yaw_rad - from.yaw_rad),
    )
}

/// `from` moved by `gain` times the move from it to `to` (x, y, yaw in the map frame).
fn moved_by(from: Pose2, to: Pose2, gain: &Matrix3<f64>) -> Pose2 {
    let d = gain * difference(from, to);
    Pose2 {
        x_m: from.x_m + d.x,
        y_m: from.y_m + d.y,
        yaw_rad: wrap(from.yaw_rad + d.z),
    }
}

impl Tracker {
    /// Tracking from `pose`, known as well as one scan's match would know it (a fix).
    pub fn new(params: TrackerParams, pose: Pose2) -> Self {
        Self {
            covariance: covariance::diagonal(params.prediction_sigma),
            params,
            pose,
            poor_in_a_row: 0,
            unsupported_m: 0.0,
            settling: None,
            unpinned: false,
            pinned_m: 0.0,
            spans_gap: false,
            disagreement: Disagreement::default(),
            far_better_in_a_row: 0,
        }
    }

    /// Tracking from a fix: `pose` known to within `covariance` (row-major x, y, yaw), which
    /// the scans after it carry until one matches. A covariance that is not finite is taken as
    /// one scan's match's.
    pub fn fixed(params: TrackerParams, pose: Pose2, covariance: [f64; 9]) -> Self {
        let tracker = Self::new(params, pose);
        if covariance.iter().all(|v| v.is_finite()) {
            Self {
                covariance,
                ..tracker
            }
        } else {
            tracker
        }
    }

    /// Tracking from `pose` known only to within `sigma` (x, y in metres, yaw in radians): a
    /// pose measured by hand or picked on the map. The first scans are matched from several
    /// headings across that uncertainty, pulled towards `pose` with it, and a match may move
    /// the pose by up to three deviations; the status is `Initialising` until one is accepted.
    pub fn with_uncertainty(params: TrackerParams, pose: Pose2, sigma: [f64; 3]) -> Self {
        Self {
            settling: Some(sigma),
            covariance: covariance::diagonal(sigma),
            ..Self::new(params, pose)
        }
    }

    /// The scans in a row that neither matched nor fitted the prediction, and the metres
    /// odometry drove over them (what [`TrackerParams::lost_after`] and
    /// [`TrackerParams::lost_after_m`] are compared with).
    pub fn unsupported(&self) -> (u32, f64) {
        (self.poor_in_a_row, self.unsupported_m)
    }

    pub fn pose(&self) -> Pose2 {
        self.pose
    }

    /// The next scan's step of odometry spans a gap in the scans (the service held a cut
    /// link's scans back for want of odometry): the driving through it, which no scan saw,
    /// does not count towards `lost_after_m` should that scan not support the pose.
    pub fn spans_gap(&mut self) {
        self.spans_gap = true;
    }

    /// Moves the pose by `odometry_step` (the motion since the last scan, in the robot frame;
    /// `None` without odometry) and matches `points` (the scan in the robot frame) from there.
    pub fn update(
        &mut self,
        field: &DistanceField,
        points: &[[f64; 2]],
        odometry_step: Option<Pose2>,
    ) -> Track {
        let p = &self.params;
        let step = odometry_step.unwrap_or(Pose2::IDENTITY);
        let predicted = self.pose.compose(&step);
        // Odometry's own error over the step; with none, as far as the robot may have moved.
        let step_sigma = odometry_step.map_or(p.unpredicted_sigma, |step| {
            p.odometry_drift.widen([0.0; 3], step)
        });
        let mut track = Track {
            pose: predicted,
            score: 0.0,
            covariance: covariance::propagate(&self.covariance, self.pose, step, step_sigma),
            status: LocaliserStatus::Degraded,
            accepted: false,
            unpinned: None,
        };
        let spans_gap = std::mem::take(&mut self.spans_gap);
        let long_step = self.settling.is_none()
            && odometry_step.is_some_and(|step| {
                let sigma = p.odometry_drift.widen(p.prediction_sigma, step);
                sigma[0].max(sigma[1]) > PINNED_SIGMA_M
            });
        if long_step {
            self.unpinned = true;
            self.pinned_m = 0.0;
        }
        // Whether this scan supports the pose (matched, or fitting the prediction as it is).
        let mut supported = false;
        // How far off the prediction is, where matches far from it have fitted the scans much
        // better ([`FAR_BETTER_SCANS`]).
        let mut far_off = None;
        if points.len() >= p.min_points {
            // How far the prediction may be off, and whether that bounds how far a match may
            // move it (without odometry the wide guess does not: `max_jump_m` does).
            let (sigma, gated_by_sigma) = match (self.settling, odometry_step) {
                (Some(sigma), _) => (sigma, true),
                (None, Some(step)) => (p.odometry_drift.widen(p.prediction_sigma, step), true),
                (None, None) => (p.unpredicted_sigma, false),
            };
            // After scans that did not support the pose, odometry's drift has added up over
            // several steps, not one: the carried covariance says by how much.
            let sigma = if (self.poor_in_a_row > 0 || self.unpinned) && gated_by_sigma {
                std::array::from_fn(|i| sigma[i].max(track.covariance[4 * i].sqrt()))
            } else {
                sigma
            };
            // Odometry's drift model grows the heading's deviation with every metre driven:
            // over a gap of 15 m, 86 deg, and the match would start from headings all round
            // the circle, where a corridor fits turned about as well as straight. Matched
            // from no more than this, a heading further off fails to match and the pose is
            // lost and searched for. (A pose given by hand keeps the deviation it was given.)
            let sigma = match self.settling {
                Some(_) => sigma,
                None => [
                    sigma[0],
                    sigma[1],
                    sigma[2].min(MOST_TRACKED_TURN_DEG.to_radians()),
                ],
            };
            let prior = Prior {
                pose: predicted,
                sigma,
            };
            // From starts degrees or decimetres off, walls lie further from their returns
            // than the clutter trimming at scan rate allows: ICP's default trimming there.
            let wide = IcpParams {
                max_distance_m: IcpParams::default().max_distance_m,
                ..p.icp
            };
            let a = if self.settling.is_some() || (gated_by_sigma && sigma[2] >= TURNED_FROM_RAD) {
                // From a pose given with its uncertainty, or after a long step of odometry:
                // starts every 4 deg across two deviations of heading (a start several
                // degrees off is what most often leaves ICP in a wrong minimum).
                align_turned(
                    field,
                    points,
                    predicted,
                    &turns_across(sigma[2]),
                    Some(&prior),
                    &wide,
                )
            } else {
                // From odometry's prediction at scan rate one start suffices; extra starts
                // turned a few degrees only let clutter the map lacks (boxes by the walls)
                // pick a wrong one.
                align_with_prior(field, points, predicted, &p.icp, Some(&prior))
            };
            // After a gap in odometry, until the scans pin the pose: also from starts along
            // the direction the pose is known least, the most likely match kept, and a
            // rival the scan cannot tell from it noted ([`ALONG_STEP_M`]).
            let along = self
                .unpinned
                .then(|| {
                    let scan = scan_information(&a.covariance, sigma);
                    unpinned_along(&track.covariance, scan.as_ref())
                })
                .flatten();
            let (a, rival) = match along {
                Some(along) if self.settling.is_none() && gated_by_sigma => {
                    let starts = starts_along(predicted, a.pose.yaw_rad, &along, &track.covariance);
                    most_likely_along(field, points, a, &starts, &prior, &wide)
                }
                _ => (a, None),
            };
            let (max_jump_m, max_turn_rad) = if gated_by_sigma {
                (
                    (3.0 * sigma[0].hypot(sigma[1])).max(p.max_jump_m),
                    (3.0 * sigma[2]).max(p.max_turn_deg.to_radians()),
                )
            } else {
                (p.max_jump_m, p.max_turn_deg.to_radians())
            };
            let at_prediction = inliers(field, points, predicted, p.icp.inlier_m);
            let jump = (a.pose.x_m - predicted.x_m).hypot(a.pose.y_m - predicted.y_m);
            let turn = wrap(a.pose.yaw_rad - predicted.yaw_rad);
            track.score = a.score;
            track.status = LocaliserStatus::Tracking;
            // ICP minimises a robust cost, not the inlier count: clutter the map lacks can pull
            // it to a pose that fits fewer points than the prediction did. Such a match is
            // refused. So is one whose move neither the prediction's uncertainty nor the
            // match's own explains, made where the scan knows less than the prediction, while
            // the scan still fits the prediction: a person walking beside the robot past a
            // door drags ICP along the corridor, scan after scan, onto where the person's
            // returns lie beside the wall (`unexplained_move`).
            let fits_prediction = at_prediction as f64 >= p.min_score * points.len() as f64;
            let unexplained = self.settling.is_none()
                && !self.unpinned
                && self.pinned_m >= UNEXPLAINED_AFTER_M
                && gated_by_sigma
                && fits_prediction
                && unexplained_move(predicted, &a, &track.covariance, sigma);
            if a.score >= p.min_score
                && !unexplained
                && a.inliers + points.len() / 50 >= at_prediction
                && jump <= max_jump_m
                && turn.abs() <= max_turn_rad
                && a.covariance.iter().all(|v| v.is_finite())
            {
                track.pose = a.pose;
                track.accepted = true;
                if self.unpinned {
                    // What is known: the prediction's covariance narrowed by the scan's
                    // information (a Kalman filter's update), not the solve's pull (which has
                    // only its diagonal, and no part in the scan-rate pull's case). And the
                    // pose moves from the prediction only as far as that information
                    // carries it: along a corridor a solve pulled by a prior a metre wide
                    // slides where trimmed points dragged it while iterating, and ends
                    // there with no information along it at all. After a gap in the
                    // simulated office such a slide of 0.17 m in one scan, then a doorway
                    // matched from there, left a tracking pose 0.2-0.5 m off for 4 s.
                    // The scan's information is also no more than its likelihood tells
                    // ([`told`]): robot r2's drive with a gap every 13 m (`eval localise-sim
                    // --fleet-index 1 --odometry-gap-every-m 13`) had its first pose after one
                    // gap pinned 0.47 m off by ICP's information alone, and 39 tracking poses
                    // 0.3 m off, as r2 in the Compose test had; with it, none.
                    let known = told(field, points, &a, along, rival.is_some(), sigma)
                        .and_then(|scan| updated(&scan, &track.covariance));
                    match known {
                        Some((known, gain)) => {
                            track.pose = moved_by(predicted, a.pose, &gain);
                            track.covariance = known;
                        }
                        None => track.covariance = a.covariance,
                    }
                    self.unpinned = plane_sigma_m(&track.covariance) > PINNED_SIGMA_M;
                } else {
                    // The same at scan rate, where the pull is the prediction's whole
                    // uncertainty: the match keeps its covariance, and moves the pose only
                    // where the scan has information. In the simulated office, where the
                    // robot overtook a person by a door, ICP slid the pose 1-2.4 cm a scan
                    // along the corridor for 25 scans, each ending with no information along
                    // it, and left it 0.5 m off (`eval localise-sim --distance-m 300`, at
                    // 246 s); with the gain, 0.36 m, and the 100 m drive's worst pose went
                    // from 17.5 to 4.6 cm (docs/BENCHMARKS.md, "Forty-second session").
                    if let Some(gain) = gain(&a.covariance, sigma) {
                        track.pose = moved_by(predicted, a.pose, &gain);
                    }
                    track.covariance = a.covariance;
                }
                self.settling = None;
            } else if self.settling.is_some() {
                track.status = LocaliserStatus::Initialising;
            }
            // A match refused for its jump alone that fits far more points, scan after scan:
            // after the wheels went 0.5 m less far than the robot along the simulated office's
            // corridor, each doorway's scans were matched 0.35 m on with 580 points on walls
            // against the prediction's 380, refused, and the pose stayed 0.47 m behind.
            let far_better = !track.accepted
                && self.settling.is_none()
                && !self.unpinned
                && gated_by_sigma
                && a.score >= p.min_score
                && (max_jump_m..=FAR_BETTER_MOST_M).contains(&jump)
                && turn.abs() <= max_turn_rad
                && a.inliers >= at_prediction + points.len() / 10;
            self.far_better_in_a_row = if far_better {
                self.far_better_in_a_row + 1
            } else {
                0
            };
            if self.far_better_in_a_row >= FAR_BETTER_SCANS {
                far_off = Some(difference(predicted, a.pose));
            }
            supported = track.accepted || fits_prediction;
            // Neither matched nor fitting the prediction: the pose is odometry's alone, and
            // says so. On the Intel log's half split, driven in order, such poses published
            // as tracking were 104 of the 107 wrong ones.
            if (!supported || self.unpinned) && track.status == LocaliserStatus::Tracking {
                track.status = LocaliserStatus::Degraded;
            }
            if !track.accepted {
                track.score = at_prediction as f64 / points.len() as f64;
            }
        }
        // Lost is many scans in a row that fit neither the match nor the prediction: a refused
        // match whose prediction the scan agrees with is no sign of being lost.
        if supported {
            self.poor_in_a_row = 0;
            self.unsupported_m = 0.0;
        } else {
            self.poor_in_a_row += 1;
            // A gap's step is driving no scan saw, not driving the scans did not support:
            // the scans after it have `lost_after` of them to pin the pose.
            if !spans_gap {
                self.unsupported_m += odometry_step.map_or(0.0, |s| s.x_m.hypot(s.y_m));
            }
            if self.poor_in_a_row >= p.lost_after || self.unsupported_m >= p.lost_after_m {
                track.status = LocaliserStatus::Lost;
            }
        }
        // (A gap's own step is not driving since the pose was pinned, even when its first scan
        // pins it.)
        if !self.unpinned && !long_step {
            self.pinned_m += odometry_step.map_or(0.0, |s| s.x_m.hypot(s.y_m));
        }
        track.pose.yaw_rad = wrap(track.pose.yaw_rad);
        if let Some(d) = far_off {
            widened_along(&mut track.covariance, d.x, d.y);
            let off_m = d.x.hypot(d.y);
            self.unpin(&mut track, Unpinned::FitFarBetter { off_m });
        }
        match odometry_step {
            Some(step) if !self.unpinned && !long_step && self.settling.is_none() => {
                self.disagree(step, predicted, &mut track);
            }
            _ => self.disagreement = Disagreement::default(),
        }
        self.pose = track.pose;
        self.covariance = track.covariance;
        track
    }

    /// Adds the step's disagreement between odometry (`step`, which predicted `predicted`)
    /// and the tracked pose (`track`'s); over each [`DISAGREEMENT_OVER_M`] of odometry, a
    /// disagreement beyond [`DISAGREEING_M`] unpins the pose, its covariance widened along
    /// the disagreement by as much. At the simulated office's east end, after the wheels went
    /// 0.5 m less far than the robot (`eval localise-sim --wheel-slip-every-m 20
    /// --wheel-slip-m -0.5`), matches held the pose still for 1 m while the robot drove on,
    /// and for 4 m more on its way back: tracking 2.3 m off; with this, 0.82 m at worst, and
    /// found again 0.3 s later.
    fn disagree(&mut self, step: Pose2, predicted: Pose2, track: &mut Track) {
        let d = &mut self.disagreement;
        d.driven_m += step.x_m.hypot(step.y_m);
        d.off[0] += track.pose.x_m - predicted.x_m;
        d.off[1] += track.pose.y_m - predicted.y_m;
        if d.driven_m < DISAGREEMENT_OVER_M {
            return;
        }
        let [dx, dy] = d.off;
        let off = dx.hypot(dy);
        self.disagreement = Disagreement::default();
        if off <= DISAGREEING_M {
            return;
        }
        widened_along(&mut track.covariance, dx, dy);
        self.unpin(track, Unpinned::MovedAgainstOdometry { off_m: off });
    }

    /// The pose no longer pinned (as after a gap): not published as tracking, and matched as
    /// after a gap, until the scans pin it.
    fn unpin(&mut self, track: &mut Track, why: Unpinned) {
        track.unpinned = Some(why);
        self.unpinned = true;
        self.pinned_m = 0.0;
        self.disagreement = Disagreement::default();
        self.far_better_in_a_row = 0;
        if track.status == LocaliserStatus::Tracking {
            track.status = LocaliserStatus::Degraded;
        }
    }
}

#[cfg(test)]
mod tests {
    use lidarfleet_formats::rosmap::Cell;

    use super::*;
    use crate::icp::tests::{corridor, room, scan};

    /// After a gap in odometry: a step of 8 m whose odometry fell 0.15 m short along a corridor
    /// (its walls fix y and yaw, not x), then scans 2.5 cm apart; and a step of 3 m in a room.
    #[test]
    fn a_pose_after_a_long_step_of_odometry_is_tracking_once_the_scans_pin_it_and_not_before() {
        let map = corridor();
        let field = DistanceField::new(&map, 1.0);
        let pose = |x_m: f64, y_m: f64| Pose2 {
            x_m,
            y_m,
            yaw_rad: 0.0,
        };
        let mut tracker = Tracker::new(TrackerParams::default(), pose(10.0, 1.0));
        let mut truth = pose(18.15, 1.0);
        let track = tracker.update(&field, &scan(&map, truth, 0.005, 1), Some(pose(8.0, 0.0)));
        assert!(track.accepted, "{track:?}");
        assert_eq!(track.status, LocaliserStatus::Degraded, "{track:?}");
        // Across the corridor the scan tells; along it odometry's drift over 8 m is all there
        // is, and the covariance says so.
        assert!((track.pose.y_m - truth.y_m).abs() < 0.01, "{track:?}");
        assert!(track.covariance[4].sqrt() < 0.01, "{track:?}");
        assert!(track.covariance[0].sqrt() > 0.3, "{track:?}");
        let nees = covariance::nees(track.pose, truth, &track.covariance).unwrap();
        assert!(nees < 3.0, "{nees} {track:?}");
        // The corridor never pins it: not tracking however many scans come.
        for k in 0..40 {
            truth.x_m += 0.025;
            let points = scan(&map, truth, 0.005, 2 + k);
            let track = tracker.update(&field, &points, Some(pose(0.025, 0.0)));
            assert_eq!(track.status, LocaliserStatus::Degraded, "{k}: {track:?}");
            assert!(track.covariance[0].sqrt() > 0.3, "{k}: {track:?}");
        }

        // In a room with no symmetry the first scan pins a pose as far off.
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let mut tracker = Tracker::new(TrackerParams::default(), pose(2.0, 2.0));
        let truth = pose(5.1, 2.05);
        let track = tracker.update(&field, &scan(&map, truth, 0.005, 3), Some(pose(3.0, 0.0)));
        assert_eq!(track.status, LocaliserStatus::Tracking, "{track:?}");
        let off = (track.pose.x_m - truth.x_m).hypot(track.pose.y_m - truth.y_m);
        assert!(off < 0.02, "{track:?}");
        assert!(
            plane_sigma_m(&track.covariance) < PINNED_SIGMA_M,
            "{track:?}"
        );
    }

    /// After a gap in odometry in a corridor with a pillar every metre along one wall (as
    /// alike as the doorways of a long row of offices): a scan fits every pillar's place
    /// alike, so whichever place ICP reaches, the pose is not pinned, and its covariance
    /// covers the truth along the corridor.
    #[test]
    fn after_a_gap_a_place_the_scan_cannot_tell_from_one_a_metre_along_is_not_pinned() {
        let mut map = corridor();
        for k in 2..38 {
            let x = f64::from(k);
            map.fill_rect(x, 0.1, x + 0.2, 0.4, Cell::Occupied);
        }
        let field = DistanceField::new(&map, 1.0);
        let pose = |x_m: f64| Pose2 {
            x_m,
            y_m: 1.0,
            yaw_rad: 0.0,
        };
        let mut tracker = Tracker::new(TrackerParams::default(), pose(10.0));
        // Odometry falls 0.6 m short over the gap: the pillars' places 0.4 m behind the
        // prediction and 0.6 m ahead of it fit alike.
        let mut truth = pose(18.6);
        let mut step = Pose2 {
            x_m: 8.0,
            ..Pose2::IDENTITY
        };
        for k in 0..40 {
            let track = tracker.update(&field, &scan(&map, truth, 0.005, 10 + k), Some(step));
            assert_ne!(track.status, LocaliserStatus::Tracking, "{k}: {track:?}");
            assert!(track.accepted, "{k}: {track:?}");
            // Along the corridor the covariance covers the truth; across it the pose is held
            // (to the centimetre a match at the wrong pillars leaves it).
            let along = (track.pose.x_m - truth.x_m).abs();
            assert!(along < 3.0 * track.covariance[0].sqrt(), "{k}: {track:?}");
            assert!((track.pose.y_m - truth.y_m).abs() < 0.02, "{k}: {track:?}");
            truth.x_m += 0.025;
            step.x_m = 0.025;
        }
    }

    #[test]
    fn a_scan_with_too_few_points_predicts_and_says_degraded() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let start = Pose2 {
            x_m: 2.0,
            y_m: 3.0,
            yaw_rad: 0.0,
        };
        let mut tracker = Tracker::new(TrackerParams::default(), start);
        let step = Pose2 {
            x_m: 0.1,
            ..Pose2::IDENTITY
        };
        let track = tracker.update(&field, &[[1.0, 0.0]; 5], Some(step));
        assert_eq!(track.status, LocaliserStatus::Degraded);
        assert!(!track.accepted);
        assert!((track.pose.x_m - 2.1).abs() < 1e-9);
        // A full scan from the true pose afterwards is matched again.
        let truth = Pose2 {
            x_m: 2.12,
            y_m: 3.02,
            yaw_rad: 0.01,
        };
        let track = tracker.update(&field, &scan(&map, truth, 0.01, 2), None);
        assert!(track.accepted && track.status == LocaliserStatus::Tracking);
        assert!((track.pose.x_m - truth.x_m).hypot(track.pose.y_m - truth.y_m) < 0.02);
    }

    #[test]
    fn a_match_far_from_the_prediction_is_refused_and_enough_of_them_is_lost() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let params = TrackerParams {
            lost_after: 3,
            ..TrackerParams::default()
        };
        // The tracker believes (2, 3, 0); the scans come from (2.6, 3.4, 9 deg): 0.7 m away,
        // beyond the 0.3 m a match may move the pose, and few points fit the belief.
        let mut tracker = Tracker::new(
            params,
            Pose2 {
                x_m: 2.0,
                y_m: 3.0,
                yaw_rad: 0.0,
            },
        );
        let truth = Pose2 {
            x_m: 2.6,
            y_m: 3.4,
            yaw_rad: 9f64.to_radians(),
        };
        let statuses: Vec<_> = (0..3)
            .map(|k| {
                tracker
                    .update(&field, &scan(&map, truth, 0.01, k), None)
                    .status
            })
            .collect();
        // Neither the refused match nor the prediction fits the scan: the pose is odometry's
        // alone (degraded), until lost.
        assert_eq!(
            statuses,
            [
                LocaliserStatus::Degraded,
                LocaliserStatus::Degraded,
                LocaliserStatus::Lost
            ]
        );
        assert!(
            (tracker.pose().x_m - 2.0).abs() < 1e-9,
            "the pose never jumped"
        );
    }

    #[test]
    fn a_pose_given_with_its_uncertainty_is_found_where_a_fix_would_refuse_it() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let truth = Pose2 {
            x_m: 2.3,
            y_m: 3.1,
            yaw_rad: 0.4,
        };
        // Given 0.42 m and 8 deg off: beyond what one scan may move a tracked pose.
        let given = Pose2 {
            x_m: 2.6,
            y_m: 2.8,
            yaw_rad: 0.4 + 8f64.to_radians(),
        };
        let sigma = [0.3, 0.3, 10f64.to_radians()];
        let points = scan(&map, truth, 0.01, 5);
        let mut fix = Tracker::new(TrackerParams::default(), given);
        let refused = fix.update(&field, &points, None);
        assert!(!refused.accepted, "{refused:?}");
        let mut tracker = Tracker::with_uncertainty(TrackerParams::default(), given, sigma);
        let track = tracker.update(&field, &points, None);
        assert!(track.accepted, "{track:?}");
        assert_eq!(track.status, LocaliserStatus::Tracking);
        let error = (track.pose.x_m - truth.x_m).hypot(track.pose.y_m - truth.y_m);
        assert!(error < 0.02, "{error} m: {track:?}");
        assert!(wrap(track.pose.yaw_rad - truth.yaw_rad).abs() < 0.5f64.to_radians());
        // Tracking from then on, with a fix's limits: a scan from 0.7 m away is refused.
        let far = Pose2 {
            x_m: truth.x_m + 0.7,
            ..truth
        };
        let after = tracker.update(&field, &scan(&map, far, 0.01, 6), None);
        assert!(!after.accepted, "{after:?}");
    }

    #[test]
    fn on_odometry_alone_the_pose_grows_uncertain_with_the_driving_and_turning() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let start = Pose2 {
            x_m: 2.0,
            y_m: 3.0,
            yaw_rad: 0.0,
        };
        let truth = Pose2 {
            x_m: 2.02,
            y_m: 3.01,
            yaw_rad: 0.01,
        };
        let mut tracker = Tracker::new(TrackerParams::default(), start);
        let matched = tracker.update(&field, &scan(&map, truth, 0.01, 1), None);
        assert!(matched.accepted, "{matched:?}");
        let sigma = |t: &Track| [0, 4, 8].map(|k| t.covariance[k].sqrt());
        let known = sigma(&matched);
        assert!(known[0] < 0.02 && known[2] < 1f64.to_radians(), "{known:?}");
        // Too few points to match: half a metre ahead, then a quarter turn on the spot.
        let ahead = Pose2 {
            x_m: 0.5,
            ..Pose2::IDENTITY
        };
        let turn = Pose2 {
            yaw_rad: std::f64::consts::FRAC_PI_2,
            ..Pose2::IDENTITY
        };
        let driven = tracker.update(&field, &[[1.0, 0.0]; 5], Some(ahead));
        let turned = tracker.update(&field, &[[1.0, 0.0]; 5], Some(turn));
        assert_eq!(turned.status, LocaliserStatus::Degraded);
        let (driven, turned) = (sigma(&driven), sigma(&turned));
        // 10 % of the half metre in position, 0.05 rad of heading; the turn adds 10 % of its
        // angle to each.
        assert!(
            (driven[0] - known[0].hypot(0.05)).abs() < 1e-3,
            "{driven:?}"
        );
        assert!(
            driven[2] > 0.05 && turned[2] > driven[2] + 0.05,
            "{turned:?}"
        );
        assert!(turned[0] > driven[0] + 0.1, "{turned:?}");
        // The next matched scan knows the pose as a match does again.
        let home = tracker.pose().between(&truth);
        let back = tracker.update(&field, &scan(&map, truth, 0.01, 2), Some(home));
        assert!(back.accepted, "{back:?}");
        assert!(sigma(&back)[0] < 0.02, "{back:?}");
    }

    #[test]
    fn after_metres_on_odometry_alone_a_match_may_move_the_pose_as_far_as_the_drift_added_up() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let start = Pose2 {
            x_m: 1.0,
            y_m: 6.5,
            yaw_rad: 0.0,
        };
        let mut tracker = Tracker::new(TrackerParams::default(), start);
        // The robot drives three metres along the room; odometry says 0.8 m a metre. The
        // first two scans have too few points to match.
        let odometry = Pose2 {
            x_m: 0.8,
            ..Pose2::IDENTITY
        };
        for _ in 0..2 {
            let track = tracker.update(&field, &[[1.0, 0.0]; 5], Some(odometry));
            assert_eq!(track.status, LocaliserStatus::Degraded);
        }
        let truth = Pose2 { x_m: 4.0, ..start };
        let track = tracker.update(&field, &scan(&map, truth, 0.01, 3), Some(odometry));
        // 0.6 m from the prediction: beyond three of one step's deviations, within three of
        // the three steps'.
        let one_step = TrackerParams::default()
            .odometry_drift
            .widen(TrackerParams::default().prediction_sigma, odometry);
        assert!(0.6 > 3.0 * one_step[0].hypot(one_step[1]));
        let error = (track.pose.x_m - truth.x_m).hypot(track.pose.y_m - truth.y_m);
        assert!(track.accepted && error < 0.02, "{error} m: {track:?}");
    }

    #[test]
    fn a_fix_is_carried_with_its_own_covariance_until_a_scan_matches() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let at = Pose2 {
            x_m: 2.0,
            y_m: 3.0,
            yaw_rad: 0.0,
        };
        let fix = covariance::diagonal([0.1, 0.05, 0.02]);
        let still = Some(Pose2::IDENTITY);
        let mut tracker = Tracker::fixed(TrackerParams::default(), at, fix);
        let track = tracker.update(&field, &[[1.0, 0.0]; 5], still);
        assert_eq!(track.status, LocaliserStatus::Degraded);
        assert_eq!(track.covariance, fix);
        // A fix whose match gave no covariance is known as a match would know it.
        let mut tracker = Tracker::fixed(TrackerParams::default(), at, [f64::INFINITY; 9]);
        let track = tracker.update(&field, &[[1.0, 0.0]; 5], still);
        assert_eq!(
            track.covariance,
            covariance::diagonal(TrackerParams::default().prediction_sigma)
        );
    }

    /// A scan of somewhere [`room`] does not have: a circle of 3 m.
    fn unmapped_circle() -> Vec<[f64; 2]> {
        (0..360)
            .map(|k| {
                let a = f64::from(k).to_radians();
                [3.0 * a.cos(), 3.0 * a.sin()]
            })
            .collect()
    }

    #[test]
    fn a_gap_s_step_that_no_scan_saw_is_not_driving_on_odometry_alone() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let start = Pose2 {
            x_m: 2.0,
            y_m: 3.0,
            yaw_rad: 0.0,
        };
        // The first scan after 5 m of a gap fits nowhere.
        let circle = unmapped_circle();
        let step = Pose2 {
            x_m: 5.0,
            ..Pose2::IDENTITY
        };
        let mut told = Tracker::new(TrackerParams::default(), start);
        told.spans_gap();
        assert_eq!(
            told.update(&field, &circle, Some(step)).status,
            LocaliserStatus::Degraded
        );
        // Told once: the next long step counts again.
        assert_eq!(
            told.update(&field, &circle, Some(step)).status,
            LocaliserStatus::Lost
        );
        let mut not_told = Tracker::new(TrackerParams::default(), start);
        assert_eq!(
            not_told.update(&field, &circle, Some(step)).status,
            LocaliserStatus::Lost
        );
    }

    #[test]
    fn three_metres_on_odometry_alone_are_lost_however_few_the_scans() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let mut tracker = Tracker::new(
            TrackerParams::default(),
            Pose2 {
                x_m: 2.0,
                y_m: 3.0,
                yaw_rad: 0.0,
            },
        );
        // Scans a metre apart of somewhere the map does not have.
        let circle = unmapped_circle();
        let step = Pose2 {
            x_m: 1.0,
            ..Pose2::IDENTITY
        };
        let statuses: Vec<_> = (0..3)
            .map(|_| tracker.update(&field, &circle, Some(step)).status)
            .collect();
        assert_eq!(
            statuses,
            [
                LocaliserStatus::Degraded,
                LocaliserStatus::Degraded,
                LocaliserStatus::Lost
            ]
        );
    }

    #[test]
    fn scans_a_metre_apart_are_tracked_through_odometry_that_drifts_with_the_distance() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        // Along the room's lower half and back up, a metre a scan; odometry turns 12 deg less
        // than the robot each step (more than the 10 deg a match may turn a prediction at scan
        // rate) and drives 8 cm short.
        let route = [
            (1.5, 1.5, 0.0),
            (2.5, 1.6, 5.0),
            (3.5, 1.8, 10.0),
            (3.6, 2.8, 60.0),
            (3.0, 3.6, 120.0),
            (2.0, 3.9, 170.0),
            (1.0, 3.5, 200.0),
        ]
        .map(|(x_m, y_m, yaw_deg): (f64, f64, f64)| Pose2 {
            x_m,
            y_m,
            yaw_rad: yaw_deg.to_radians(),
        });
        let drive = |params: TrackerParams| {
            let mut tracker = Tracker::new(params, route[0]);
            route
                .windows(2)
                .enumerate()
                .map(|(k, w)| {
                    let step = w[0].between(&w[1]);
                    let odometry = Pose2 {
                        x_m: step.x_m - 0.08,
                        yaw_rad: step.yaw_rad - 12f64.to_radians(),
                        ..step
                    };
                    let track =
                        tracker.update(&field, &scan(&map, w[1], 0.01, k as u64), Some(odometry));
                    let error = (track.pose.x_m - w[1].x_m).hypot(track.pose.y_m - w[1].y_m);
                    (track, error)
                })
                .collect::<Vec<_>>()
        };
        for (track, error) in drive(TrackerParams::default()) {
            assert!(track.accepted && error < 0.02, "{error} m: {track:?}");
        }
        // With the prediction held as tightly as at 40 scans a second, the drift is refused
        // or followed.
        let tight = drive(TrackerParams {
            odometry_drift: OdometryDrift {
                xy_per_m: 0.0,
                xy_per_rad: 0.0,
                yaw_per_rad: 0.0,
                yaw_per_m: 0.0,
            },
            ..TrackerParams::default()
        });
        assert!(
            tight.iter().any(|(t, e)| !t.accepted || *e > 0.1),
            "{tight:?}"
        );
    }

    #[test]
    fn until_a_given_pose_is_confirmed_by_a_scan_the_status_is_initialising() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let given = Pose2 {
            x_m: 5.0,
            y_m: 4.0,
            yaw_rad: 0.0,
        };
        let mut tracker =
            Tracker::with_uncertainty(TrackerParams::default(), given, [0.2, 0.2, 0.1]);
        // Nothing like the room, anywhere near the given pose.
        let circle = unmapped_circle();
        let track = tracker.update(&field, &circle, None);
        assert_eq!(track.status, LocaliserStatus::Initialising);
        assert!(!track.accepted && track.pose == given, "{track:?}");
    }

    #[test]
    fn a_match_moves_the_pose_only_where_its_scan_has_information() {
        // A corridor along x: the scan pins y and the heading, and holds nothing along x, where
        // the match's deviation is the pull's own 2 cm.
        let pulled = [0.02, 0.02, 0.5f64.to_radians()];
        let matched = covariance::diagonal([0.02, 0.003, 0.1f64.to_radians()]);
        let pose = |x_m, y_m, yaw_deg: f64| Pose2 {
            x_m,
            y_m,
            yaw_rad: yaw_deg.to_radians(),
        };
        let predicted = pose(10.0, 6.0, 0.0);
        let slid = pose(10.03, 6.01, 0.3);
        let moved = moved_by(predicted, slid, &gain_of(&matched, pulled));
        assert!((moved.x_m - predicted.x_m).abs() < 1e-6, "{moved:?}");
        // Across and in heading the scan knows far more than the pull: nearly all of it.
        assert!((moved.y_m - slid.y_m).abs() < 0.001, "{moved:?}");
        assert!(
            (moved.yaw_rad - slid.yaw_rad).abs() < 0.1f64.to_radians(),
            "{moved:?}"
        );

        // Where the scan does see along x (a doorway), as much of the move is kept as it knows.
        let matched = covariance::diagonal([0.01, 0.003, 0.1f64.to_radians()]);
        let moved = moved_by(predicted, slid, &gain_of(&matched, pulled));
        let kept = (moved.x_m - predicted.x_m) / (slid.x_m - predicted.x_m);
        assert!((kept - 0.75).abs() < 1e-6, "kept {kept}");
    }

    fn gain_of(matched: &[f64; 9], pulled: [f64; 3]) -> Matrix3<f64> {
        gain(matched, pulled).expect("a usable gain")
    }

    #[test]
    fn a_big_move_on_little_information_is_unexplained_and_one_the_scan_knows_is_not() {
        let pulled = [0.02, 0.02, 0.5f64.to_radians()];
        let carried = covariance::diagonal([0.02, 0.004, 0.4f64.to_radians()]);
        let predicted = Pose2 {
            x_m: 22.0,
            y_m: 6.9,
            yaw_rad: std::f64::consts::PI,
        };
        let matched = |dx: f64, sigma_x: f64| Alignment {
            pose: Pose2 {
                x_m: predicted.x_m + dx,
                ..predicted
            },
            score: 0.8,
            inliers: 400,
            iterations: 10,
            covariance: covariance::diagonal([sigma_x, 0.004, 0.4f64.to_radians()]),
        };
        // 12 cm along the corridor on a scan that knows little along it (1.7 cm against the
        // pull's 2): the person's drag.
        assert!(unexplained_move(
            predicted,
            &matched(0.12, 0.017),
            &carried,
            pulled
        ));
        // 2 cm on the same: within what the prediction allows.
        assert!(!unexplained_move(
            predicted,
            &matched(0.02, 0.017),
            &carried,
            pulled
        ));
        // 12 cm where a doorway pins the pose along the corridor (5 mm): the scan knows.
        assert!(!unexplained_move(
            predicted,
            &matched(0.12, 0.005),
            &carried,
            pulled
        ));
    }

    /// Matches that hold the pose still while odometry drives a metre (a wrong minimum the
    /// pose was put near by a slip of the wheels) unpin it along the disagreement; matches
    /// that follow odometry to within its error do not.
    #[test]
    fn matches_that_move_the_pose_a_metre_against_odometry_unpin_it() {
        let start = Pose2 {
            x_m: 5.0,
            y_m: 1.0,
            yaw_rad: 0.0,
        };
        let step = Pose2 {
            x_m: 0.025,
            y_m: 0.0,
            yaw_rad: 0.0,
        };
        // Each scan's match at `tracked(pose, prediction)`; 45 steps: 1.1 m of odometry.
        let drive = |tracked: &dyn Fn(Pose2, Pose2) -> Pose2| {
            let mut tracker = Tracker::new(TrackerParams::default(), start);
            let mut last = None;
            for _ in 0..45 {
                if tracker.unpinned {
                    break;
                }
                let predicted = tracker.pose.compose(&step);
                let mut track = Track {
                    pose: tracked(tracker.pose, predicted),
                    score: 1.0,
                    covariance: covariance::diagonal([0.02, 0.003, 0.002]),
                    status: LocaliserStatus::Tracking,
                    accepted: true,
                    unpinned: None,
                };
                tracker.disagree(step, predicted, &mut track);
                tracker.pose = track.pose;
                last = Some(track);
            }
            (tracker.unpinned, last.unwrap())
        };
        let (unpinned, track) = drive(&|_, _| start);
        assert!(unpinned);
        assert_eq!(track.status, LocaliserStatus::Degraded);
        assert!(
            matches!(track.unpinned, Some(Unpinned::MovedAgainstOdometry { off_m }) if off_m > 0.9),
            "{track:?}"
        );
        // Along the disagreement (x) as uncertain as its size; across it as it was.
        assert!(track.covariance[0].sqrt() > 0.9, "{track:?}");
        assert!(track.covariance[4].sqrt() < 0.01, "{track:?}");
        // Odometry 10 % long (its drift model's one deviation): the matches correct it.
        let (unpinned, track) = drive(&|pose, predicted| Pose2 {
            x_m: pose.x_m + (predicted.x_m - pose.x_m) * 0.9,
            ..predicted
        });
        assert!(!unpinned, "{track:?}");
        assert_eq!(track.status, LocaliserStatus::Tracking);
    }

    /// The prediction 0.25 m off in a room (odometry slipped), with the pose allowed to move
    /// no more than 0.15 m between two scans: each scan's match moves it further, and fits many
    /// more points there. After a few such scans the pose is unpinned along the move, and found
    /// where the scans put it; never published as tracking while 0.15 m off.
    #[test]
    fn matches_refused_for_their_jump_that_fit_far_better_unpin_the_pose() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let truth = Pose2 {
            x_m: 5.5,
            y_m: 2.5,
            yaw_rad: 0.1,
        };
        let off = Pose2 {
            x_m: truth.x_m - 0.25,
            ..truth
        };
        let params = TrackerParams {
            max_jump_m: 0.15,
            ..TrackerParams::default()
        };
        let mut tracker = Tracker::new(params, off);
        let mut unpinned_at = None;
        for k in 0..30 {
            let track = tracker.update(&field, &scan(&map, truth, 0.005, k), Some(Pose2::IDENTITY));
            let error = (track.pose.x_m - truth.x_m).hypot(track.pose.y_m - truth.y_m);
            if track.status == LocaliserStatus::Tracking {
                assert!(error < 0.15, "{k}: {track:?}");
            }
            if tracker.unpinned && unpinned_at.is_none() {
                unpinned_at = Some(k);
            }
        }
        assert!(unpinned_at.is_some_and(|k| k < 10), "{unpinned_at:?}");
        let error = (tracker.pose.x_m - truth.x_m).hypot(tracker.pose.y_m - truth.y_m);
        assert!(error < 0.03, "{:?}", tracker.pose);
        assert!(!tracker.unpinned);
    }
}
