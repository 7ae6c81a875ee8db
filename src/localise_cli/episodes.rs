//! `eval localise-sim`'s episodes: every so many metres after the last one ends, for a while,
//! the tracker hears less than it should, or wrong; the poses during and after each episode
//! are judged against the truth, with whether the covariance given with them says how far off
//! they are.
//!
//! - A gap (`--odometry-gap-every-m`): the tracker is given neither scans nor odometry for
//!   `--odometry-gap-s` (a cut link, a router restart: the `localise` service holds the scans
//!   of such a gap back), and the first scan after it is predicted by odometry's whole motion
//!   through the gap, as the service's is.
//! - A slip (`--wheel-slip-every-m`): for `--wheel-slip-s` the wheels spin on a wet or dusty
//!   floor, and odometry says the robot went `--wheel-slip-m` further forward and turned
//!   `--wheel-slip-deg` further than it did (one wheel spinning more than the other); the scans
//!   go on as ever, and the IMU feels the robot alone. The simulator makes the slips
//!   ([`WheelSlipConfig`]); they are followed here to judge the poses.

use anyhow::Context;
use lidarfleet_localise::covariance::{self, Consistency};
use lidarfleet_proto::localisation::{LocaliserStatus, Pose2};
use lidarfleet_sim::sensors::{PushConfig, WheelSlipConfig};

use super::track::print_consistency;
use super::{pose_error, quantile, sorted, EvalSimArgs};

/// How long after an episode its poses are judged.
const JUDGED_NS: u64 = 5_000_000_000;

/// What goes wrong in an episode.
#[derive(Clone, Copy)]
enum Kind {
    Gap,
    /// Odometry's speeds over the truth's while the wheels slip.
    Slip {
        extra_mps: f64,
        extra_radps: f64,
    },
    /// The robot pushed so far further than its wheels take it.
    Push {
        distance_m: f64,
    },
}

pub(super) struct Episodes {
    kind: Kind,
    every_m: f64,
    length_ns: u64,
    next_m: f64,
    /// The episode going on: when it ends.
    until_ns: Option<u64>,
    done: Vec<Episode>,
}

/// One episode and the poses from its start to [`JUDGED_NS`] after it.
struct Episode {
    ended_ns: u64,
    /// Metres driven through it (by the truth).
    driven_m: f64,
    started_at: Pose2,
    /// (stamp, error in metres, error in degrees, status, NEES).
    poses: Vec<(u64, f64, f64, LocaliserStatus, Option<f64>)>,
}

/// `every_m` and `length_s` as an episode's, or an error naming their options.
fn schedule(every_m: f64, length_s: f64, every: &str, length: &str) -> anyhow::Result<(f64, u64)> {
    anyhow::ensure!(
        every_m.is_finite() && every_m > 0.0,
        "{every} must be a positive distance, not {every_m}"
    );
    anyhow::ensure!(
        length_s.is_finite() && length_s > 0.0,
        "{length} must be a positive time, not {length_s}"
    );
    Ok((every_m, (length_s * 1e9) as u64))
}

/// The simulator's slips of the wheels from `--wheel-slip-*`, or an error naming the option
/// (`None` without `--wheel-slip-every-m`).
pub(super) fn wheel_slip(args: &EvalSimArgs) -> anyhow::Result<Option<WheelSlipConfig>> {
    if args.wheel_slip_every_m == 0.0 {
        return Ok(None);
    }
    let (every_m, _) = schedule(
        args.wheel_slip_every_m,
        args.wheel_slip_s,
        "--wheel-slip-every-m",
        "--wheel-slip-s",
    )?;
    anyhow::ensure!(
        args.wheel_slip_m.is_finite() && args.wheel_slip_deg.is_finite(),
        "--wheel-slip-m and --wheel-slip-deg must be numbers, not {} and {}",
        args.wheel_slip_m,
        args.wheel_slip_deg
    );
    Ok(Some(WheelSlipConfig {
        every_m,
        length_s: args.wheel_slip_s,
        extra_m: args.wheel_slip_m,
        extra_deg: args.wheel_slip_deg,
    }))
}

/// The simulator's pushes from `--push-*`, or an error naming the option (`None` without
/// `--push-every-m`).
pub(super) fn push(args: &EvalSimArgs) -> anyhow::Result<Option<PushConfig>> {
    if args.push_every_m == 0.0 {
        return Ok(None);
    }
    let (every_m, _) = schedule(args.push_every_m, args.push_s, "--push-every-m", "--push-s")?;
    anyhow::ensure!(
        args.push_m.is_finite(),
        "--push-m must be a number, not {}",
        args.push_m
    );
    Ok(Some(PushConfig {
        every_m,
        length_s: args.push_s,
        distance_m: args.push_m,
    }))
}

impl Episodes {
    pub(super) fn gaps(args: &EvalSimArgs) -> anyhow::Result<Self> {
        let (every_m, length_ns) = schedule(
            args.odometry_gap_every_m,
            args.odometry_gap_s,
            "--odometry-gap-every-m",
            "--odometry-gap-s",
        )?;
        Ok(Self::new(Kind::Gap, every_m, length_ns))
    }

    /// The slips the simulator makes, as `wheel_slip` gives them.
    pub(super) fn slips(args: &EvalSimArgs) -> anyhow::Result<Self> {
        let slip = wheel_slip(args)?.context("no slips asked for")?;
        let (extra_mps, extra_radps) = slip.extra_speeds();
        let kind = Kind::Slip {
            extra_mps,
            extra_radps,
        };
        Ok(Self::new(kind, slip.every_m, (slip.length_s * 1e9) as u64))
    }

    /// The pushes the simulator makes, as `push` gives them.
    pub(super) fn pushes(args: &EvalSimArgs) -> anyhow::Result<Self> {
        let push = push(args)?.context("no pushes asked for")?;
        let kind = Kind::Push {
            distance_m: push.distance_m,
        };
        Ok(Self::new(kind, push.every_m, (push.length_s * 1e9) as u64))
    }

    fn new(kind: Kind, every_m: f64, length_ns: u64) -> Self {
        Self {
            kind,
            every_m,
            length_ns,
            next_m: every_m,
            until_ns: None,
            done: Vec::new(),
        }
    }

    /// The name of one episode, as the figures begin.
    fn name(&self) -> &'static str {
        match self.kind {
            Kind::Gap => "gap",
            Kind::Slip { .. } => "slip",
            Kind::Push { .. } => "push",
        }
    }

    /// Whether the scan at `stamp_ns`, `travelled` metres into the drive with the robot truly
    /// at `truth`, falls in a gap (not given to the tracker): one begins `every_m` after the
    /// last one ends.
    pub(super) fn in_progress(&mut self, stamp_ns: u64, travelled: f64, truth: Pose2) -> bool {
        let on = match self.until_ns {
            Some(until) => stamp_ns < until,
            None => travelled >= self.next_m,
        };
        self.follow(on, stamp_ns, travelled, truth);
        on
    }

    /// Follows episodes that something else schedules (the simulator's slips of the wheels):
    /// whether one goes on at the scan at `stamp_ns`.
    pub(super) fn follow(&mut self, on: bool, stamp_ns: u64, travelled: f64, truth: Pose2) {
        match (self.until_ns, on) {
            (Some(_), false) => {
                self.until_ns = None;
                self.next_m = travelled + self.every_m;
                let episode = self.done.last_mut().expect("an episode that began");
                episode.driven_m = travelled - episode.driven_m;
            }
            (None, true) => {
                self.until_ns = Some(stamp_ns + self.length_ns);
                self.done.push(Episode {
                    ended_ns: stamp_ns + self.length_ns,
                    driven_m: travelled,
                    started_at: truth,
                    poses: Vec::new(),
                });
            }
            _ => {}
        }
    }

    /// The tracker's pose for the scan at `stamp_ns`, against the truth there: judged from an
    /// episode's start (a gap's scans never reach the tracker) to [`JUDGED_NS`] after its end.
    pub(super) fn judge(
        &mut self,
        stamp_ns: u64,
        pose: Pose2,
        covariance: &[f64; 9],
        status: LocaliserStatus,
        truth: Pose2,
    ) {
        let Some(episode) = self
            .done
            .last_mut()
            .filter(|e| stamp_ns < e.ended_ns + JUDGED_NS)
        else {
            return;
        };
        let (m, deg) = pose_error(pose, truth);
        let nees = covariance::nees(pose, truth, covariance);
        episode.poses.push((stamp_ns, m, deg, status, nees));
    }

    /// What each episode is, for the report's heading.
    fn described(&self) -> String {
        let seconds = self.length_ns as f64 * 1e-9;
        match self.kind {
            Kind::Gap => format!("gaps of {seconds:.1} s in scans and odometry"),
            Kind::Slip {
                extra_mps,
                extra_radps,
            } => format!(
                "wheel slips of {seconds:.1} s, odometry {:.2} m further and {:.1} deg more turned than the robot",
                extra_mps * seconds,
                (extra_radps * seconds).to_degrees()
            ),
            Kind::Push { distance_m } => format!(
                "pushes of {seconds:.1} s, the robot {distance_m:.2} m further than its wheels"
            ),
        }
    }

    pub(super) fn report(&self, figures: &mut serde_json::Value) {
        let name = self.name();
        let plural = match self.kind {
            Kind::Push { .. } => "pushes".to_string(),
            _ => format!("{name}s"),
        };
        let judged: Vec<&Episode> = self.done.iter().filter(|e| !e.poses.is_empty()).collect();
        if judged.is_empty() {
            println!("no {name} was driven through");
            return;
        }
        println!(
            "\n{} {}, every {} m; the poses from each one's start to {} s after its end:",
            judged.len(),
            self.described(),
            self.every_m,
            JUDGED_NS / 1_000_000_000
        );
        println!(
            "| {name} began at | driven through (m) | first pose after it off (m, deg) | its status | its NEES | tracking from (s after it, m off) | worst tracking (m) | tracking 0.3 m off or more |"
        );
        println!("|---|---:|---:|---|---:|---|---:|---:|");
        let tracking = |e: &Episode| {
            e.poses
                .iter()
                .filter(|p| p.3 == LocaliserStatus::Tracking)
                .map(|p| p.1)
                .collect::<Vec<f64>>()
        };
        // The first pose at or after the episode's end (a gap's first).
        let first = |e: &Episode| {
            let after = e.poses.iter().find(|p| p.0 >= e.ended_ns);
            *after.unwrap_or(e.poses.last().expect("judged poses"))
        };
        for e in &judged {
            let first = first(e);
            let tracked = tracking(e);
            let from = e
                .poses
                .iter()
                .find(|p| p.0 >= e.ended_ns && p.3 == LocaliserStatus::Tracking)
                .map_or("-".into(), |p| {
                    format!("{:.2}, {:.3}", (p.0 - e.ended_ns) as f64 * 1e-9, p.1)
                });
            println!(
                "| ({:.1}, {:.1}, {:.0} deg) | {:.1} | {:.3}, {:.2} | {:?} | {} | {from} | {:.3} | {} |",
                e.started_at.x_m,
                e.started_at.y_m,
                e.started_at.yaw_rad.to_degrees(),
                e.driven_m,
                first.1,
                first.2,
                first.3,
                first.4.map_or("-".into(), |n| format!("{n:.1}")),
                tracked.iter().copied().fold(0.0, f64::max),
                tracked.iter().filter(|m| **m >= 0.3).count(),
            );
        }
        let firsts = sorted(judged.iter().map(|e| first(e).1).collect());
        let worst = judged.iter().flat_map(|e| tracking(e)).fold(0.0, f64::max);
        let wrong = judged
            .iter()
            .map(|e| tracking(e).iter().filter(|m| **m >= 0.3).count())
            .sum::<usize>();
        println!(
            "first pose after a {name}: median {:.3} m, worst {:.3} m; worst tracking pose judged: {worst:.3} m; {wrong} tracking poses 0.3 m off or more",
            quantile(&firsts, 0.5),
            firsts.last().copied().unwrap_or(0.0),
        );
        let nees: Vec<f64> = judged
            .iter()
            .flat_map(|e| e.poses.iter().filter_map(|p| p.4))
            .collect();
        let consistency = Consistency::of(&nees);
        print_consistency(
            &format!("the covariance published from each {name} on against the truth"),
            consistency.as_ref(),
        );
        let lost = judged
            .iter()
            .filter(|e| e.poses.iter().any(|p| p.3 == LocaliserStatus::Lost))
            .count();
        println!("{plural} in or after which the tracker said it was lost: {lost}");
        let mut figure = |key: &str, value: serde_json::Value| {
            figures[format!("{name}_{key}")] = value;
        };
        figure("nees_mean", consistency.map(|c| c.mean).into());
        figure("nees_within_95", consistency.map(|c| c.within_95).into());
        figure(
            "tracking_share",
            (judged.iter().map(|e| tracking(e).len()).sum::<usize>() as f64
                / judged.iter().map(|e| e.poses.len()).sum::<usize>() as f64)
                .into(),
        );
        figure("lost", lost.into());
        figure("first_median_m", quantile(&firsts, 0.5).into());
        figure(
            "first_worst_m",
            firsts.last().copied().unwrap_or(0.0).into(),
        );
        figure("tracking_worst_m", worst.into());
        figure("tracking_wrong", wrong.into());
        figures[plural] = judged.len().into();
    }
}
