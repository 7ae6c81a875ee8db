//! `eval localise-sim --odometry-gap-every-m`: every so many metres after the last, the tracker is given
//! neither scans nor odometry for `--odometry-gap-s` (a cut link, a router restart: the
//! `localise` service holds the scans of such a gap back), and the first scan after it is
//! predicted by odometry's whole motion through the gap, as the service's is. How far off the
//! poses after each gap are, and whether the covariance given with them says so.

use lidarfleet_localise::covariance::{self, Consistency};
use lidarfleet_proto::localisation::{LocaliserStatus, Pose2};

use super::track::print_consistency;
use super::{pose_error, quantile, sorted, EvalSimArgs};

/// How long after a gap its poses are judged.
const JUDGED_NS: u64 = 5_000_000_000;

pub(super) struct Gaps {
    every_m: f64,
    length_ns: u64,
    next_m: f64,
    /// The gap going on: when it ends.
    until_ns: Option<u64>,
    done: Vec<Gap>,
}

/// One gap and the poses in the [`JUDGED_NS`] after it.
struct Gap {
    ended_ns: u64,
    /// Metres driven through it (by the truth).
    driven_m: f64,
    started_at: Pose2,
    /// (stamp, error in metres, error in degrees, status, NEES).
    poses: Vec<(u64, f64, f64, LocaliserStatus, Option<f64>)>,
}

impl Gaps {
    pub(super) fn new(args: &EvalSimArgs) -> anyhow::Result<Self> {
        anyhow::ensure!(
            args.odometry_gap_every_m.is_finite() && args.odometry_gap_every_m > 0.0,
            "--odometry-gap-every-m must be a positive distance, not {}",
            args.odometry_gap_every_m
        );
        anyhow::ensure!(
            args.odometry_gap_s.is_finite() && args.odometry_gap_s > 0.0,
            "--odometry-gap-s must be a positive time, not {}",
            args.odometry_gap_s
        );
        Ok(Self {
            every_m: args.odometry_gap_every_m,
            length_ns: (args.odometry_gap_s * 1e9) as u64,
            next_m: args.odometry_gap_every_m,
            until_ns: None,
            done: Vec::new(),
        })
    }

    /// Whether the scan at `stamp_ns`, `travelled` metres into the drive with the robot truly
    /// at `truth`, falls in a gap (and is not given to the tracker).
    pub(super) fn in_gap(&mut self, stamp_ns: u64, travelled: f64, truth: Pose2) -> bool {
        match self.until_ns {
            Some(until) if stamp_ns < until => return true,
            Some(_) => {
                // The next gap comes `every_m` after this one ends.
                self.until_ns = None;
                self.next_m = travelled + self.every_m;
                let gap = self.done.last_mut().expect("a gap that began");
                gap.driven_m = travelled - gap.driven_m;
            }
            None if travelled >= self.next_m => {
                self.until_ns = Some(stamp_ns + self.length_ns);
                self.done.push(Gap {
                    ended_ns: stamp_ns + self.length_ns,
                    driven_m: travelled,
                    started_at: truth,
                    poses: Vec::new(),
                });
                return true;
            }
            None => {}
        }
        false
    }

    /// The tracker's pose for the scan at `stamp_ns`, against the truth there.
    pub(super) fn judge(
        &mut self,
        stamp_ns: u64,
        pose: Pose2,
        covariance: &[f64; 9],
        status: LocaliserStatus,
        truth: Pose2,
    ) {
        let Some(gap) = self
            .done
            .last_mut()
            .filter(|g| self.until_ns.is_none() && stamp_ns < g.ended_ns + JUDGED_NS)
        else {
            return;
        };
        let (m, deg) = pose_error(pose, truth);
        let nees = covariance::nees(pose, truth, covariance);
        gap.poses.push((stamp_ns, m, deg, status, nees));
    }

    pub(super) fn report(&self, figures: &mut serde_json::Value) {
        let judged: Vec<&Gap> = self.done.iter().filter(|g| !g.poses.is_empty()).collect();
        if judged.is_empty() {
            println!("no odometry gap was driven through");
            return;
        }
        println!(
            "\n{} gaps of {:.1} s in scans and odometry, every {} m; the poses of the {} s after each:",
            judged.len(),
            self.length_ns as f64 * 1e-9,
            self.every_m,
            JUDGED_NS / 1_000_000_000
        );
        println!(
            "| gap began at | driven through (m) | first pose off (m, deg) | its status | its NEES | tracking from (s, m off) | worst tracking (m) | tracking 0.3 m off or more |"
        );
        println!("|---|---:|---:|---|---:|---|---:|---:|");
        let tracking = |g: &Gap| {
            g.poses
                .iter()
                .filter(|p| p.3 == LocaliserStatus::Tracking)
                .map(|p| p.1)
                .collect::<Vec<f64>>()
        };
        for g in &judged {
            let first = g.poses[0];
            let tracked = tracking(g);
            let from = g
                .poses
                .iter()
                .find(|p| p.3 == LocaliserStatus::Tracking)
                .map_or("-".into(), |p| {
                    format!("{:.2}, {:.3}", (p.0 - g.ended_ns) as f64 * 1e-9, p.1)
                });
            println!(
                "| ({:.1}, {:.1}, {:.0} deg) | {:.1} | {:.3}, {:.2} | {:?} | {} | {from} | {:.3} | {} |",
                g.started_at.x_m,
                g.started_at.y_m,
                g.started_at.yaw_rad.to_degrees(),
                g.driven_m,
                first.1,
                first.2,
                first.3,
                first.4.map_or("-".into(), |n| format!("{n:.1}")),
                tracked.iter().copied().fold(0.0, f64::max),
                tracked.iter().filter(|m| **m >= 0.3).count(),
            );
        }
        let firsts = sorted(judged.iter().map(|g| g.poses[0].1).collect());
        let worst = judged.iter().flat_map(|g| tracking(g)).fold(0.0, f64::max);
        let wrong = judged
            .iter()
            .map(|g| tracking(g).iter().filter(|m| **m >= 0.3).count())
            .sum::<usize>();
        println!(
            "first pose after a gap: median {:.3} m, worst {:.3} m; worst tracking pose within {} s: {worst:.3} m; {wrong} tracking poses 0.3 m off or more",
            quantile(&firsts, 0.5),
            firsts.last().copied().unwrap_or(0.0),
            JUDGED_NS / 1_000_000_000
        );
        let nees: Vec<f64> = judged
            .iter()
            .flat_map(|g| g.poses.iter().filter_map(|p| p.4))
            .collect();
        let consistency = Consistency::of(&nees);
        print_consistency(
            "the covariance published after the gaps against the truth",
            consistency.as_ref(),
        );
        figures["gap_nees_mean"] = consistency.map(|c| c.mean).into();
        figures["gap_nees_within_95"] = consistency.map(|c| c.within_95).into();
        figures["gap_tracking_share"] = (judged.iter().map(|g| tracking(g).len()).sum::<usize>()
            as f64
            / judged.iter().map(|g| g.poses.len()).sum::<usize>() as f64)
            .into();
        let lost = judged
            .iter()
            .filter(|g| g.poses.iter().any(|p| p.3 == LocaliserStatus::Lost))
            .count();
        println!("gaps after which the tracker said it was lost: {lost}");
        figures["gap_lost"] = lost.into();
        figures["gaps"] = judged.len().into();
        figures["gap_first_median_m"] = quantile(&firsts, 0.5).into();
        figures["gap_first_worst_m"] = firsts.last().copied().unwrap_or(0.0).into();
        figures["gap_tracking_worst_m"] = worst.into();
        figures["gap_tracking_wrong"] = wrong.into();
    }
}
