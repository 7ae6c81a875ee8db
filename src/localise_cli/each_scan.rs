//! `eval localise` without `--track`: each localised scan on its own, from its reference pose
//! perturbed (as the service starts from `--initial-pose` with `--initial-sigma`), or with
//! `--global` from no pose at all (as the service relocalises), and the figures over them.

use std::time::Instant;

use lidarfleet_formats::rosmap::OccupancyMap;
use lidarfleet_localise::field::{DistanceField, Walls};
use lidarfleet_localise::global::{
    Confirmation, GlobalMatcher, GlobalParams, ScanWindow, SPACING_TURN_DEG,
};
use lidarfleet_localise::icp::{align_turned, inliers, turns_across, Alignment, IcpParams, Prior};
use lidarfleet_proto::localisation::Pose2;

use super::growing::Growing;
use super::{
    failed, peer, pose_error, quantile, relations, robot_points, sorted, EvalLocaliseArgs,
    LinkErrors, Log, StartNoise,
};

/// Bins of `eval localise --global`'s calibration table (0.2 wide).
const CONFIDENCE_BINS: usize = 5;

/// The log's scans to localise, one by one, in `map` (made of its other scans, `started` when
/// the map was begun); prints the figures, and with `--json` a last line of JSON.
pub(super) fn localise_each(
    args: &EvalLocaliseArgs,
    log: &Log,
    map: &OccupancyMap,
    field: &DistanceField,
    started: Instant,
) -> anyhow::Result<()> {
    let Log {
        scans,
        odometry,
        in_map,
        test,
    } = log;
    anyhow::ensure!(
        !(args.global && args.peer),
        "--peer compares tracking from perturbed poses; it does not apply with --global"
    );
    let mut growing = args.extend_map.then(|| Growing::new(map, Walls::InCells));
    let mut search = args.global.then(|| Search::new(map, field, args));
    let build_s = started.elapsed().as_secs_f64();
    let mut noise = StartNoise::new(args)?;
    let prior_sigma = [
        args.noise_xy_m.max(1e-3),
        args.noise_xy_m.max(1e-3),
        args.noise_deg.max(0.05).to_radians(),
    ];
    let icp = IcpParams {
        orientation_lever_m: if args.no_wall_directions {
            0.0
        } else {
            IcpParams::default().orientation_lever_m
        },
        ..args.matching(IcpParams::default())
    };
    let mut tally = Tally::default();
    let mut problems = Vec::new();
    let mut estimates: Vec<(f64, Pose2)> = Vec::new();
    for &index in test.iter() {
        let scan = &scans[index];
        let truth = scan.pose;
        let points = robot_points(scan);
        let t0 = Instant::now();
        let (result, confidence, searched) = match search.as_mut() {
            Some(search) => search.place(field, odometry[index], &points, truth),
            None => {
                let initial = noise.perturb(truth);
                if args.peer {
                    problems.push(serde_json::json!({
                        "points": points, "initial": [initial.x_m, initial.y_m, initial.yaw_rad],
                        "truth": [truth.x_m, truth.y_m, truth.yaw_rad],
                    }));
                }
                // As the localise service starts from `--initial-pose` with `--initial-sigma`:
                // headings every 4 deg across two deviations, pulled towards the start.
                let field = growing.as_ref().map_or(field, |g| &g.field);
                let result = if args.no_prior {
                    // As `align_multi_start`, with these parameters.
                    align_turned(field, &points, initial, &[0.0, 4.0, -4.0], None, &icp)
                } else {
                    let prior = Prior {
                        pose: initial,
                        sigma: prior_sigma,
                    };
                    align_turned(
                        field,
                        &points,
                        initial,
                        &turns_across(prior.sigma[2]),
                        Some(&prior),
                        &icp,
                    )
                };
                (result, 1.0, true)
            }
        };
        // With --global, the time of a search (a scan not searched for costs nothing).
        if searched {
            tally.times_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        estimates.push((scan.stamp_s, result.pose));
        let matched_on = growing.as_ref().map_or(field, |g| &g.field);
        let at_reference_matched = inliers(matched_on, &points, truth, 0.05);
        if let Some(growing) = growing.as_mut() {
            growing.offer(scan, result.pose, &result.covariance);
        }
        // Scans the map explains at their reference pose: at least half their points within
        // 5 cm of it there (the others look at what the map's scans did not see, or saw
        // elsewhere). The map as built, not as grown, so that the figure compares.
        let explained = 2 * inliers(field, &points, truth, 0.05) >= points.len();
        tally.record(
            pose_error(result.pose, truth),
            confidence >= args.confidence,
            confidence,
            // A failure the map itself would prefer: the scan fits it (as grown so far, with
            // --extend-map) at least as well where we put it as at the reference pose (the
            // map, made from other scans, or the reference disagrees with this scan there).
            result.inliers >= at_reference_matched,
            explained,
        );
    }
    let start = if args.global {
        "no initial pose (global relocalisation)".to_string()
    } else {
        format!("N(0, {} m) x N(0, {} deg)", args.noise_xy_m, args.noise_deg)
    };
    println!(
        "map: {} scans, {} x {} cells, {:.1} s; localised: {} scans from {start}",
        in_map.iter().filter(|m| **m).count(),
        map.width,
        map.height,
        build_s,
        test.len(),
    );
    let mut figures = tally.report();
    if let Some(growing) = &growing {
        growing.report(&mut figures);
    }
    if let Some(search) = &search {
        search.report(&tally, args, &mut figures);
    }
    relations::report(&args.log, scans, in_map, &estimates, &mut figures)?;
    if args.peer {
        peer::run(args.python.clone(), map, &problems, &mut figures)?;
    }
    if args.json {
        println!("{figures}");
    }
    Ok(())
}

/// The figures over the localised scans.
#[derive(Default)]
struct Tally {
    errors_m: Vec<f64>,
    errors_deg: Vec<f64>,
    times_ms: Vec<f64>,
    failures: usize,
    /// Failures that fit the map at least as well as the reference pose does.
    map_prefers: usize,
    /// The scans the map explains at their reference pose: their errors, and how many failed.
    explained: Vec<(f64, f64)>,
    explained_failures: usize,
    /// With `--global`: placed at `--confidence` or more, and how many of them failed.
    claimed: usize,
    claimed_wrong: usize,
    /// Per confidence bin: (relocalisations, right).
    calibration: [(usize, usize); CONFIDENCE_BINS],
}

impl Tally {
    fn record(
        &mut self,
        error: (f64, f64),
        claimed: bool,
        confidence: f64,
        map_prefers: bool,
        explained: bool,
    ) {
        let failed = failed(error);
        self.failures += usize::from(failed);
        self.map_prefers += usize::from(failed && map_prefers);
        if explained {
            self.explained.push(error);
            self.explained_failures += usize::from(failed);
        }
        if claimed {
            self.claimed += 1;
            self.claimed_wrong += usize::from(failed);
        }
        // Calibration: how often a relocalisation of each confidence is right.
        let bin = ((confidence * CONFIDENCE_BINS as f64) as usize).min(CONFIDENCE_BINS - 1);
        self.calibration[bin].0 += 1;
        self.calibration[bin].1 += usize::from(!failed);
        self.errors_m.push(error.0);
        self.errors_deg.push(error.1);
    }

    fn scans(&self) -> usize {
        self.errors_m.len()
    }

    fn fail_rate(&self) -> f64 {
        self.failures as f64 / self.scans().max(1) as f64
    }

    /// Prints the errors, times and failures, and returns them as the JSON figures.
    fn report(&self) -> serde_json::Value {
        let errors_m = sorted(self.errors_m.clone());
        let errors_deg = sorted(self.errors_deg.clone());
        let times_ms = sorted(self.times_ms.clone());
        let q = quantile;
        let n = self.scans();
        println!("| | median | p95 |\n|---|---:|---:|");
        println!(
            "| position error (m) | {:.4} | {:.4} |",
            q(&errors_m, 0.5),
            q(&errors_m, 0.95)
        );
        println!(
            "| heading error (deg) | {:.3} | {:.3} |",
            q(&errors_deg, 0.5),
            q(&errors_deg, 0.95)
        );
        println!(
            "| time per scan (ms) | {:.3} | {:.3} |",
            q(&times_ms, 0.5),
            q(&times_ms, 0.95)
        );
        println!(
            "failures (over 0.3 m or 5 deg): {} of {n} ({:.2} %); {} of them fit the map at least as well as the reference pose does",
            self.failures,
            self.fail_rate() * 100.0,
            self.map_prefers,
        );
        let explained_fail_rate =
            self.explained_failures as f64 / self.explained.len().max(1) as f64;
        let explained_m = sorted(self.explained.iter().map(|e| e.0).collect());
        let explained_deg = sorted(self.explained.iter().map(|e| e.1).collect());
        println!(
            "scans the map explains at their reference pose (half their points within 5 cm): {} of {n}, {} of them failed ({:.2} %), median {:.4} m, {:.3} deg",
            self.explained.len(),
            self.explained_failures,
            explained_fail_rate * 100.0,
            q(&explained_m, 0.5),
            q(&explained_deg, 0.5),
        );
        serde_json::json!({
            "scans": n,
            "median_m": q(&errors_m, 0.5),
            "p95_m": q(&errors_m, 0.95),
            "median_deg": q(&errors_deg, 0.5),
            "fail_rate": self.fail_rate(),
            "ms_per_scan_median": q(&times_ms, 0.5),
            "covered_scans": self.explained.len(),
            "covered_fail_rate": explained_fail_rate,
            "covered_median_m": q(&explained_m, 0.5),
            "covered_median_deg": q(&explained_deg, 0.5),
        })
    }
}

/// `--global`: each scan searched for over the whole map with those localised before it, as
/// the localise service relocalises, and what it would have taken as a fix.
struct Search {
    matcher: GlobalMatcher,
    window: ScanWindow,
    spacing_m: f64,
    /// As the service takes a fix: a window of `--min-scans` or more at confidence 0.6 or
    /// more, confirmed by the next such window (its place carried there by odometry within
    /// 0.3 m and 5 deg).
    confirm: Confirmation,
    min_scans: usize,
    confirmed: usize,
    confirmed_wrong: usize,
    /// The last search's place and confidence, and the odometry there.
    last: Option<(Alignment, f64, Pose2)>,
    searches: usize,
    /// Searches that found the true place but ranked another first.
    truth_not_first: usize,
    /// How far the motion between consecutive searched scans is off, by odometry and matched.
    links: LinkErrors,
}

impl Search {
    fn new(map: &OccupancyMap, field: &DistanceField, args: &EvalLocaliseArgs) -> Self {
        Self {
            matcher: GlobalMatcher::new(map, field, GlobalParams::default()),
            window: ScanWindow::with_links(args.window(), args.links()),
            spacing_m: args.spacing_m,
            confirm: Confirmation::new(0.3, 5.0),
            min_scans: args.min_scans(),
            confirmed: 0,
            confirmed_wrong: 0,
            last: None,
            searches: 0,
            truth_not_first: 0,
            links: LinkErrors::default(),
        }
    }

    /// The scan of `points` at odometry `at` (its reference pose `truth`) placed, with the
    /// confidence, and whether it was searched for: as the service does until the robot has
    /// moved enough to search again, a scan near the window's latest gets the last search's
    /// place carried by odometry.
    fn place(
        &mut self,
        field: &DistanceField,
        at: Pose2,
        points: &[[f64; 2]],
        truth: Pose2,
    ) -> (Alignment, f64, bool) {
        if let Some((last, confidence, then)) = self.last {
            if !self.window.is_spaced(at, self.spacing_m) {
                let pose = last.pose.compose(&then.between(&at));
                return (Alignment { pose, ..last }, confidence, false);
            }
        }
        self.searches += 1;
        self.links.add(at, points, truth);
        // This scan and the localised ones before it, linked as `--odometry-links` says.
        let found = self
            .window
            .push_and_relocalise(&self.matcher, field, at, points.to_vec());
        let near = |a: &Alignment| !failed(pose_error(a.pose, truth));
        if found.places.iter().skip(1).any(|p| near(&p.alignment)) {
            self.truth_not_first += 1;
        }
        match found.best() {
            Some(best) if found.confidence >= 0.6 && self.window.len() >= self.min_scans => {
                if self.confirm.offer(best.pose, at) {
                    self.confirmed += 1;
                    self.confirmed_wrong += usize::from(!near(best));
                }
            }
            _ => self.confirm.reset(),
        }
        let (result, confidence) = match found.best() {
            Some(best) => (*best, found.confidence),
            // Nothing in the map fits: a failure, said as one.
            None => (
                Alignment {
                    pose: Pose2 {
                        x_m: f64::INFINITY,
                        y_m: f64::INFINITY,
                        yaw_rad: 0.0,
                    },
                    score: 0.0,
                    inliers: 0,
                    iterations: 0,
                    covariance: [f64::INFINITY; 9],
                },
                0.0,
            ),
        };
        self.last = Some((result, confidence, at));
        (result, confidence, true)
    }

    fn report(&self, tally: &Tally, args: &EvalLocaliseArgs, figures: &mut serde_json::Value) {
        let n = tally.scans();
        let success = 1.0 - tally.fail_rate();
        println!(
            "global: success {:.1} %; {} claimed at confidence >= {}, {} of them wrong; {} found the true place but ranked another first",
            success * 100.0,
            tally.claimed,
            args.confidence,
            tally.claimed_wrong,
            self.truth_not_first,
        );
        println!(
            "searched for: {} of {n} scans (the others within {} m and {} deg of the window's latest, placed by odometry from it)",
            self.searches, self.spacing_m, SPACING_TURN_DEG
        );
        println!(
            "confirmed by the next window at confidence >= 0.6 (as the service takes a fix): {}, {} of them wrong",
            self.confirmed, self.confirmed_wrong
        );
        self.links.report(figures);
        println!("| confidence | relocalisations | right |\n|---|---:|---:|");
        let width = 1.0 / CONFIDENCE_BINS as f64;
        for (k, (count, right)) in tally.calibration.iter().enumerate() {
            println!(
                "| {:.1}-{:.1} | {count} | {} |",
                k as f64 * width,
                (k + 1) as f64 * width,
                if *count == 0 {
                    "-".to_string()
                } else {
                    format!("{:.0} %", 100.0 * *right as f64 / *count as f64)
                }
            );
        }
        figures["calibration"] = tally
            .calibration
            .iter()
            .map(|(count, right)| serde_json::json!([count, right]))
            .collect::<Vec<_>>()
            .into();
        figures["success_rate"] = success.into();
        figures["claimed_rate"] = (tally.claimed as f64 / n.max(1) as f64).into();
        figures["confident_wrong"] = tally.claimed_wrong.into();
        figures["confirmed"] = self.confirmed.into();
        figures["confirmed_wrong"] = self.confirmed_wrong.into();
    }
}
