//! How far each robot's localiser is from where the robot really is, where a simulator says
//! so (`sim/truth`).
//!
//! A pose estimate is stamped with its scan's acquisition time, and it arrives after the
//! truth of that moment has begun to arrive (the truth is published at its stamp, the
//! estimate a match later). Each estimate is therefore compared with the truth *at its stamp*,
//! interpolated between the two truth readings around it; one that arrives before the truth
//! has passed its stamp waits for it. Only poses the localiser claims (tracking, or degraded:
//! odometry's prediction) are scored; a relocalising pose is only the search's current guess
//! and says so. A robot with no truth (a real one) is reported with its status alone.
//!
//! Each compared pose's covariance is checked against its error too (NEES: 3 on average where
//! the covariance says how far off the pose is), since navigation fuses or gates on it.

use std::collections::{BTreeMap, VecDeque};

use lidarfleet_localise::covariance::{self, Consistency};
use lidarfleet_localise::odometry::OdometryHistory;
use lidarfleet_proto::localisation::{wrap_angle, LocaliserStatus, Pose2};

/// Truth kept for comparing estimates with: longer than any estimate's delay.
const TRUTH_SPAN_NS: u64 = 5_000_000_000;
/// Estimates waiting for the truth to pass their stamp, at most (about a second of scans).
const MAX_PENDING: usize = 64;

/// One robot's localisation over the last window.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalisationReport {
    pub robot: String,
    /// The status of the newest estimate.
    pub status: LocaliserStatus,
    /// Estimates received in the window.
    pub estimates: usize,
    /// Of them, the claimed poses compared with the truth, and their position error: the
    /// newest, the root mean square and the worst; and the root mean square heading error.
    pub compared: usize,
    pub error_m: Option<f64>,
    pub rmse_m: Option<f64>,
    pub worst_m: Option<f64>,
    pub heading_rmse_deg: Option<f64>,
    /// The compared poses' NEES against the truth (their published covariance's): the mean
    /// and the share within the 95 % bound (3 and 95 % where the covariance is right).
    pub nees_mean: Option<f64>,
    pub nees_within_95: Option<f64>,
}

/// A claimed estimate compared with the truth at its stamp.
#[derive(Debug, Clone, Copy)]
struct Compared {
    arrival_s: f64,
    error_m: f64,
    heading_deg: f64,
    /// `None` where the covariance cannot be inverted or is not positive along the error.
    nees: Option<f64>,
}

#[derive(Debug)]
struct Robot {
    truth: OdometryHistory,
    /// (stamp, pose, covariance) of claimed estimates the truth has not reached yet, oldest
    /// first.
    pending: VecDeque<(u64, Pose2, [f64; 9])>,
    status: LocaliserStatus,
    /// Arrival times of every estimate in the window.
    arrivals: VecDeque<f64>,
    errors: VecDeque<Compared>,
    last_seen_s: f64,
}

/// Every robot's localisation against its truth.
#[derive(Debug)]
pub struct LocalisationCheck {
    window_s: f64,
    robots: BTreeMap<String, Robot>,
}

impl LocalisationCheck {
    /// Rates and errors cover the last `window_s`; a robot silent for ten windows is forgotten.
    pub fn new(window_s: f64) -> Self {
        Self {
            window_s,
            robots: BTreeMap::new(),
        }
    }

    fn robot(&mut self, robot: &str, now_s: f64) -> &mut Robot {
        self.robots
            .entry(robot.to_string())
            .or_insert_with(|| Robot {
                truth: OdometryHistory::new(TRUTH_SPAN_NS),
                pending: VecDeque::new(),
                status: LocaliserStatus::Initialising,
                arrivals: VecDeque::new(),
                errors: VecDeque::new(),
                last_seen_s: now_s,
            })
    }

    /// Where `robot` really was at `stamp_ns`.
    pub fn record_truth(&mut self, robot: &str, now_s: f64, stamp_ns: u64, pose: Pose2) {
        let r = self.robot(robot, now_s);
        r.last_seen_s = now_s;
        r.truth.push(stamp_ns, pose);
        r.compare_pending(now_s);
    }

    /// What `robot`'s localiser said of `stamp_ns`: `pose`, known to within `covariance`
    /// (row-major x, y, yaw).
    pub fn record_estimate(
        &mut self,
        robot: &str,
        now_s: f64,
        stamp_ns: u64,
        status: LocaliserStatus,
        pose: Pose2,
        covariance: [f64; 9],
    ) {
        let r = self.robot(robot, now_s);
        r.status = status;
        r.last_seen_s = now_s;
        r.arrivals.push_back(now_s);
        if matches!(
            status,
            LocaliserStatus::Tracking | LocaliserStatus::Degraded
        ) {
            if r.pending.len() == MAX_PENDING {
                // No truth is coming (a real robot), or it is far behind: give up the oldest.
                r.pending.pop_front();
            }
            r.pending.push_back((stamp_ns, pose, covariance));
            r.compare_pending(now_s);
        }
    }

    /// Every robot that has published an estimate, in name order.
    pub fn report(&mut self, now_s: f64) -> Vec<LocalisationReport> {
        let window = self.window_s;
        self.robots
            .retain(|_, r| now_s - r.last_seen_s < 10.0 * window);
        self.robots
            .iter_mut()
            .filter(|(_, r)| !r.arrivals.is_empty() || !r.errors.is_empty())
            .map(|(name, r)| {
                while r.arrivals.front().is_some_and(|t| now_s - t > window) {
                    r.arrivals.pop_front();
                }
                while r
                    .errors
                    .front()
                    .is_some_and(|c| now_s - c.arrival_s > window)
                {
                    r.errors.pop_front();
                }
                let n = r.errors.len();
                let rms = |of: fn(&Compared) -> f64| {
                    (n > 0).then(|| {
                        (r.errors.iter().map(|e| of(e).powi(2)).sum::<f64>() / n as f64).sqrt()
                    })
                };
                let nees: Vec<f64> = r.errors.iter().filter_map(|c| c.nees).collect();
                let consistency = Consistency::of(&nees);
                LocalisationReport {
                    robot: name.clone(),
                    status: r.status,
                    estimates: r.arrivals.len(),
                    compared: n,
                    error_m: r.errors.back().map(|e| e.error_m),
                    rmse_m: rms(|e| e.error_m),
                    worst_m: r.errors.iter().map(|e| e.error_m).reduce(f64::max),
                    heading_rmse_deg: rms(|e| e.heading_deg),
                    nees_mean: consistency.as_ref().map(|c| c.mean),
                    nees_within_95: consistency.as_ref().map(|c| c.within_95),
                }
            })
            .collect()
    }
}

impl Robot {
    /// Compares the pending estimates the truth has passed.
    fn compare_pending(&mut self, now_s: f64) {
        let Some((newest, _)) = self.truth.newest() else {
            return;
        };
        while let Some(&(stamp_ns, pose, covariance)) = self.pending.front() {
            if stamp_ns > newest {
                break;
            }
            self.pending.pop_front();
            // None: older than the truth kept (or than the first truth seen).
            if let Some(truth) = self.truth.at(stamp_ns) {
                self.errors.push_back(Compared {
                    arrival_s: now_s,
                    error_m: (pose.x_m - truth.x_m).hypot(pose.y_m - truth.y_m),
                    heading_deg: wrap_angle(pose.yaw_rad - truth.yaw_rad).to_degrees(),
                    nees: covariance::nees(pose, truth, &covariance),
                });
            }
        }
    }
}

impl LocalisationReport {
    /// The status as one lowercase word ("tracking").
    pub fn status_word(&self) -> String {
        format!("{:?}", self.status).to_lowercase()
    }
}

/// The reports as an aligned text table (empty when there are none).
pub fn format_localisation(reports: &[LocalisationReport]) -> String {
    if reports.is_empty() {
        return String::new();
    }
    let cm = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.1}", v * 100.0));
    let mut text = format!(
        "{:<10}  {:<12}  {:>9}  {:>8}  {:>8}  {:>8}  {:>11}  {:>5}\n",
        "localiser",
        "status",
        "estimates",
        "error_cm",
        "rmse_cm",
        "worst_cm",
        "heading_deg",
        "nees"
    );
    for r in reports {
        text.push_str(&format!(
            "{:<10}  {:<12}  {:>9}  {:>8}  {:>8}  {:>8}  {:>11}  {:>5}\n",
            r.robot,
            r.status_word(),
            r.estimates,
            cm(r.error_m),
            cm(r.rmse_m),
            cm(r.worst_m),
            r.heading_rmse_deg
                .map_or("-".to_string(), |v| format!("{v:.2}")),
            r.nees_mean.map_or("-".to_string(), |v| format!("{v:.1}"))
        ));
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(x_m: f64, yaw_deg: f64) -> Pose2 {
        Pose2 {
            x_m,
            y_m: 0.0,
            yaw_rad: yaw_deg.to_radians(),
        }
    }

    /// A pose known to 2 cm and 1 deg.
    fn known() -> [f64; 9] {
        covariance::diagonal([0.02, 0.02, 1f64.to_radians()])
    }

    /// Truth of a robot driving along x at 1 m/s, every 20 ms from 0 to 2 s.
    fn drive(check: &mut LocalisationCheck, until_ms: u64) {
        for ms in (0..=until_ms).step_by(20) {
            let t = ms as f64 / 1e3;
            check.record_truth("r1", t, ms * 1_000_000, at(t, 0.0));
        }
    }

    #[test]
    fn an_estimate_is_compared_with_the_truth_at_its_own_stamp() {
        let mut check = LocalisationCheck::new(2.0);
        drive(&mut check, 1000);
        // Stamped 0.51 s (between two truth readings), 2 cm ahead of the truth then, 1 deg off,
        // and arriving at 1 s, when the robot is 49 cm further on.
        check.record_estimate(
            "r1",
            1.0,
            510_000_000,
            LocaliserStatus::Tracking,
            at(0.53, 1.0),
            known(),
        );
        let report = &check.report(1.0)[0];
        assert_eq!(report.compared, 1);
        assert!((report.error_m.unwrap() - 0.02).abs() < 1e-9, "{report:?}");
        assert!((report.heading_rmse_deg.unwrap() - 1.0).abs() < 1e-9);
        // One deviation off in x and one in heading: e' P^-1 e = 1 + 1.
        assert!((report.nees_mean.unwrap() - 2.0).abs() < 1e-9, "{report:?}");
        assert_eq!(report.nees_within_95, Some(1.0));
    }

    #[test]
    fn an_estimate_ahead_of_the_truth_waits_for_it() {
        let mut check = LocalisationCheck::new(2.0);
        drive(&mut check, 500);
        check.record_estimate(
            "r1",
            0.5,
            550_000_000,
            LocaliserStatus::Tracking,
            at(0.55, 0.0),
            known(),
        );
        assert_eq!(check.report(0.5)[0].compared, 0, "no truth at 0.55 s yet");
        drive(&mut check, 600);
        let report = &check.report(0.6)[0];
        assert_eq!(report.compared, 1);
        assert!(report.error_m.unwrap() < 1e-9, "{report:?}");
    }

    #[test]
    fn guesses_are_not_scored_and_the_window_forgets() {
        let mut check = LocalisationCheck::new(1.0);
        drive(&mut check, 2000);
        check.record_estimate(
            "r1",
            0.5,
            400_000_000,
            LocaliserStatus::Relocalising,
            at(9.0, 90.0),
            known(),
        );
        check.record_estimate(
            "r1",
            0.6,
            500_000_000,
            LocaliserStatus::Tracking,
            at(0.6, 0.0),
            known(),
        );
        check.record_estimate(
            "r1",
            1.8,
            1_700_000_000,
            LocaliserStatus::Tracking,
            at(1.7, 0.0),
            known(),
        );
        let report = &check.report(1.8)[0];
        assert_eq!(report.status, LocaliserStatus::Tracking);
        assert_eq!((report.estimates, report.compared), (1, 1), "{report:?}");
        assert!(
            report.worst_m.unwrap() < 1e-9,
            "the 10 cm error fell out of the window"
        );
        assert!(check.report(30.0).is_empty(), "a silent robot is forgotten");
    }

    #[test]
    fn a_robot_without_truth_reports_its_status_alone() {
        let mut check = LocalisationCheck::new(2.0);
        for k in 0..100u64 {
            check.record_estimate(
                "real",
                k as f64 * 0.025,
                k * 25_000_000,
                LocaliserStatus::Tracking,
                at(0.0, 0.0),
                known(),
            );
        }
        let report = &check.report(2.5)[0];
        assert_eq!(report.compared, 0);
        assert_eq!(report.rmse_m, None);
        assert!(format_localisation(std::slice::from_ref(report)).contains("tracking"));
    }
}
