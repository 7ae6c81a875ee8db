//! `eval localise-sim --kidnap-every-m`: the simulated drive through the `localise` service's
//! own [`Localiser`], started with no pose, and carried off every so many metres after each
//! fix (the kidnapped robot): how soon it says it is lost, how far it drives before it is
//! found again, and whether any pose it publishes as tracking is wrong (and if so, whether its
//! scan could have told: as likely there as at the truth, it could not).

use std::time::Instant;

use lidarfleet_formats::rosmap::OccupancyMap;
use lidarfleet_localise::field::DistanceField;
use lidarfleet_localise::global::{GlobalMatcher, GlobalParams};
use lidarfleet_localise::likelihood::log_likelihood;
use lidarfleet_localise::localiser::{Event, Localiser, LocaliserParams, Start};
use lidarfleet_localise::tracking::TrackerParams;
use lidarfleet_proto::localisation::{LocaliserStatus, Pose2};

use super::{failed, pose_error, quantile, sorted, EvalSimArgs};

/// The service's localiser driven alongside the evaluation's own tracker.
pub(super) struct Kidnapping {
    params: LocaliserParams,
    matcher: GlobalMatcher,
    localiser: Localiser,
    every_m: f64,
    carry_m: f64,
    carry_deg: f64,
    /// Where the next carrying happens (metres driven): set once a fix is published.
    next_m: Option<f64>,
    /// The localiser has been carried and has neither said it is lost nor tracked the robot
    /// right again.
    carried: bool,
    /// Odometry at the last scan, where a carried localiser's odometry goes on from.
    odometry: Option<Pose2>,
    kidnaps: Vec<Kidnap>,
    /// Metres driven from the start, with no pose, to the first fix.
    first_fix_m: Option<f64>,
    fixes: usize,
    fixes_wrong: usize,
    refused: usize,
    /// Said lost while not carried.
    lost_uncarried: usize,
    /// Errors of the poses published as tracking, other than while carried.
    tracked_m: Vec<f64>,
    tracked_wrong: usize,
    search_ms: Vec<f64>,
}

/// One carrying off.
struct Kidnap {
    at_m: f64,
    /// Wrong poses published as tracking after it, before the localiser said it was lost or
    /// tracked the robot right again.
    tracked_wrong: usize,
    /// Of them, those at which the scan is at least as likely as at the true pose
    /// ([`log_likelihood`]): what no test of the scans against the map could have told apart
    /// from the truth.
    tracked_wrong_as_likely: usize,
    /// Metres driven before the localiser said it was lost.
    lost_after_m: Option<f64>,
    /// Or before its tracking found the robot again by itself (a small carrying): within
    /// 5 cm and 1 deg.
    tracked_back_after_m: Option<f64>,
    /// Metres driven before a fix was published, and whether it was right.
    found_after_m: Option<(f64, bool)>,
}

impl Kidnapping {
    pub(super) fn new(
        map: &OccupancyMap,
        field: &DistanceField,
        args: &EvalSimArgs,
    ) -> anyhow::Result<Self> {
        let finite = |v: f64| v.is_finite() && v >= 0.0;
        anyhow::ensure!(
            finite(args.kidnap_every_m),
            "--kidnap-every-m must be a distance, not {}",
            args.kidnap_every_m
        );
        anyhow::ensure!(
            finite(args.kidnap_m)
                && finite(args.kidnap_deg)
                && args.kidnap_m + args.kidnap_deg > 0.0,
            "--kidnap-m and --kidnap-deg must be at least 0, not both 0 (got {} m, {} deg)",
            args.kidnap_m,
            args.kidnap_deg
        );
        let matcher = GlobalMatcher::new(
            map,
            field,
            GlobalParams::with_covariance_inflation(args.covariance_inflation),
        );
        let params = LocaliserParams {
            tracker: TrackerParams::with_covariance_inflation(args.covariance_inflation),
            trial_scans: args.trial_scans,
            ..LocaliserParams::default()
        };
        Ok(Self {
            localiser: Localiser::new(params.clone(), Start::Unknown),
            params,
            matcher,
            every_m: args.kidnap_every_m,
            carry_m: args.kidnap_m,
            carry_deg: args.kidnap_deg,
            next_m: None,
            carried: false,
            odometry: None,
            kidnaps: Vec::new(),
            first_fix_m: None,
            fixes: 0,
            fixes_wrong: 0,
            refused: 0,
            lost_uncarried: 0,
            tracked_m: Vec::new(),
            tracked_wrong: 0,
            search_ms: Vec::new(),
        })
    }

    /// A scan `travelled` metres into the drive (`points` in the robot frame), with odometry
    /// at its stamp if the drive has any, taken by the truth at `truth`.
    pub(super) fn at(
        &mut self,
        travelled: f64,
        field: &DistanceField,
        odometry: Option<Pose2>,
        points: &[[f64; 2]],
        truth: Pose2,
    ) {
        if self.next_m.is_some_and(|m| travelled >= m) {
            self.carry_off(travelled, truth);
        }
        self.odometry = odometry;
        let t0 = Instant::now();
        let update = self
            .localiser
            .update(field, &self.matcher, points.to_vec(), odometry);
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let (e_m, e_deg) = pose_error(update.pose, truth);
        let wrong = failed((e_m, e_deg));
        match update.event {
            Some(Event::Lost { .. }) if self.carried => {
                self.carried = false;
                if let Some(kidnap) = self.kidnaps.last_mut() {
                    kidnap.lost_after_m = Some(travelled - kidnap.at_m);
                }
            }
            Some(Event::Lost { .. }) => self.lost_uncarried += 1,
            Some(Event::Searched(_)) => self.search_ms.push(ms),
            Some(Event::Refused(_)) => self.refused += 1,
            Some(Event::Relocalised(_)) => {
                self.fixes += 1;
                self.fixes_wrong += usize::from(wrong);
                match self.kidnaps.last_mut() {
                    Some(kidnap) if kidnap.found_after_m.is_none() => {
                        kidnap.found_after_m = Some((travelled - kidnap.at_m, !wrong));
                    }
                    Some(_) => {}
                    None => self.first_fix_m = self.first_fix_m.or(Some(travelled)),
                }
                self.next_m = Some(travelled + self.every_m);
            }
            Some(Event::Unpinned(_)) | None => {}
        }
        if update.status != LocaliserStatus::Tracking {
            return;
        }
        if let Some(kidnap) = self.kidnaps.last_mut().filter(|_| self.carried) {
            kidnap.tracked_wrong += usize::from(wrong);
            if wrong
                && log_likelihood(field, points, update.pose)
                    >= log_likelihood(field, points, truth)
            {
                kidnap.tracked_wrong_as_likely += 1;
            }
            // Back where the robot is, as near as tracking keeps it (not merely under the
            // 0.3 m that counts as wrong: along a corridor the error can stay just under it).
            if !(e_m <= 0.05 && e_deg <= 1.0) {
                return;
            }
            self.carried = false;
            kidnap.tracked_back_after_m = Some(travelled - kidnap.at_m);
            self.next_m = Some(travelled + self.every_m);
        }
        self.tracked_m.push(e_m);
        self.tracked_wrong += usize::from(wrong);
    }

    /// The robot carried off: the localiser goes on from a pose `carry_m` and `carry_deg` from
    /// the truth, as if it had been tracking there, and with odometry going on from its last
    /// reading (the wheels do not see the robot carried). The direction turns a quarter and
    /// the turn changes side with each carrying.
    fn carry_off(&mut self, travelled: f64, truth: Pose2) {
        let k = self.kidnaps.len();
        let direction = truth.yaw_rad + std::f64::consts::FRAC_PI_4 * (1 + 2 * k) as f64;
        let side = if k.is_multiple_of(2) { 1.0 } else { -1.0 };
        let believed = Pose2 {
            x_m: truth.x_m + self.carry_m * direction.cos(),
            y_m: truth.y_m + self.carry_m * direction.sin(),
            yaw_rad: truth.yaw_rad + side * self.carry_deg.to_radians(),
        };
        self.localiser = Localiser::new(
            self.params.clone(),
            Start::At {
                pose: believed,
                sigma: [0.0; 3],
            },
        )
        .with_odometry(self.odometry);
        self.next_m = None;
        self.carried = true;
        self.kidnaps.push(Kidnap {
            at_m: travelled,
            tracked_wrong: 0,
            tracked_wrong_as_likely: 0,
            lost_after_m: None,
            tracked_back_after_m: None,
            found_after_m: None,
        });
    }

    pub(super) fn report(&self, figures: &mut serde_json::Value) {
        let n = self.kidnaps.len();
        let noticed: Vec<f64> = self.kidnaps.iter().filter_map(|k| k.lost_after_m).collect();
        let found: Vec<(f64, bool)> = self
            .kidnaps
            .iter()
            .filter_map(|k| k.found_after_m)
            .collect();
        let found_right = sorted(found.iter().filter(|f| f.1).map(|f| f.0).collect());
        let tracked_back: Vec<f64> = self
            .kidnaps
            .iter()
            .filter_map(|k| k.tracked_back_after_m)
            .collect();
        let wrong_while_carried: usize = self.kidnaps.iter().map(|k| k.tracked_wrong).sum();
        let most_wrong = self.kidnaps.iter().map(|k| k.tracked_wrong).max();
        let wrong_as_likely: usize = self.kidnaps.iter().map(|k| k.tracked_wrong_as_likely).sum();
        let search_ms = sorted(self.search_ms.clone());
        // (A fold from +0: an empty f64 sum is -0, printed as such.)
        let rms = (self.tracked_m.iter().fold(0.0, |sum, e| sum + e * e)
            / self.tracked_m.len().max(1) as f64)
            .sqrt();
        println!(
            "the service's localiser, from no pose: first fix after {} m; carried {:.1} m and \
             {:.0} deg {n} times, every {} m after a fix",
            self.first_fix_m
                .map_or("(none)".to_string(), |m| format!("{m:.1}")),
            self.carry_m,
            self.carry_deg,
            self.every_m
        );
        println!(
            "| carried | said lost | metres to say so (worst) | tracked right again by itself \
             (metres, worst) | wrong poses tracked while carried (most of one) | of them, the \
             scan as likely as at the truth | found again by a fix | right | metres to find \
             (median, worst) |\n\
             |---:|---:|---:|---|---:|---:|---:|---:|---|"
        );
        println!(
            "| {n} | {} | {:.2} | {} ({:.1}) | {wrong_while_carried} ({}) | {wrong_as_likely} | {} \
             | {} | {:.1}, {:.1} |",
            noticed.len(),
            noticed.iter().copied().fold(0.0, f64::max),
            tracked_back.len(),
            tracked_back.iter().copied().fold(0.0, f64::max),
            most_wrong.unwrap_or(0),
            found.len(),
            found_right.len(),
            quantile(&found_right, 0.5),
            found_right.last().copied().unwrap_or(0.0),
        );
        println!(
            "{} fixes published, {} of them wrong, {} refused on trial; {} poses tracked \
             otherwise, {} of them wrong, RMSE {rms:.4} m; said lost {} times uncarried; search \
             median {:.0} ms",
            self.fixes,
            self.fixes_wrong,
            self.refused,
            self.tracked_m.len(),
            self.tracked_wrong,
            self.lost_uncarried,
            quantile(&search_ms, 0.5)
        );
        figures["kidnaps"] = n.into();
        figures["kidnaps_noticed"] = noticed.len().into();
        figures["kidnaps_found"] = found_right.len().into();
        figures["kidnaps_tracked_back"] = tracked_back.len().into();
        figures["kidnap_tracked_wrong_while_carried"] = wrong_while_carried.into();
        figures["kidnap_tracked_wrong_as_likely"] = wrong_as_likely.into();
        figures["kidnap_noticed_after_m_worst"] =
            noticed.iter().copied().fold(0.0, f64::max).into();
        figures["kidnap_found_after_m_median"] = quantile(&found_right, 0.5).into();
        figures["kidnap_found_after_m_worst"] = found_right.last().copied().unwrap_or(0.0).into();
        figures["first_fix_m"] = self.first_fix_m.into();
        figures["service_fixes"] = self.fixes.into();
        figures["service_fixes_wrong"] = self.fixes_wrong.into();
        figures["service_fixes_refused"] = self.refused.into();
        figures["service_tracked"] = self.tracked_m.len().into();
        figures["service_tracked_wrong"] = self.tracked_wrong.into();
        figures["service_tracked_rmse_m"] = rms.into();
        figures["service_lost_uncarried"] = self.lost_uncarried.into();
        figures["service_search_ms_median"] = quantile(&search_ms, 0.5).into();
    }
}
