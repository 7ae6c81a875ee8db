//! `eval localise --track`: the localised scans driven in the log's order through what the
//! `localise` service does with each, with the log's wheel odometry.

use std::time::Instant;

use lidarfleet_formats::rosmap::OccupancyMap;
use lidarfleet_localise::covariance::{self, Consistency};
use lidarfleet_localise::field::{DistanceField, Walls};
use lidarfleet_localise::global::{GlobalMatcher, GlobalParams};
use lidarfleet_localise::localiser::{Event, Localiser, LocaliserParams, Start};
use lidarfleet_localise::tracking::TrackerParams;
use lidarfleet_proto::localisation::LocaliserStatus;

use super::growing::Growing;
use super::{
    failed, pose_error, quantile, robot_points, sorted, EvalLocaliseArgs, Log, StartNoise,
};

/// `eval localise --track`: the localised scans, in the log's order, through the service's
/// [`Localiser`] with the log's wheel odometry.
pub(super) fn eval_track(
    args: &EvalLocaliseArgs,
    log: &Log,
    map: &OccupancyMap,
    field: &DistanceField,
) -> anyhow::Result<()> {
    let Log {
        scans,
        odometry,
        test,
        ..
    } = log;
    anyhow::ensure!(!args.peer, "--peer does not apply with --track");
    let [xy, yaw] = args.reference_sigma;
    let reference = covariance::diagonal([xy, xy, yaw.to_radians()]);
    let matcher = GlobalMatcher::new(
        map,
        field,
        GlobalParams::with_covariance_inflation(args.covariance_inflation),
    );
    let mut growing = args.extend_map.then(|| Growing::new(map, Walls::InCells));
    let start = match test.first() {
        Some(_) if args.global => Start::Unknown,
        Some(&first) => Start::At {
            pose: StartNoise::new(args)?.perturb(scans[first].pose),
            sigma: [
                args.noise_xy_m,
                args.noise_xy_m,
                args.noise_deg.to_radians(),
            ],
        },
        None => anyhow::bail!("no scans to localise"),
    };
    let tracker = TrackerParams::with_covariance_inflation(args.covariance_inflation);
    let params = LocaliserParams {
        tracker: TrackerParams {
            icp: args.matching(tracker.icp),
            ..tracker
        },
        relocalise_window: args.window(),
        relocalise_min_scans: args.min_scans(),
        relocalise_links: args.links(),
        relocalise_spacing_m: args.spacing_m,
        trial_scans: args.trial_scans,
        ..LocaliserParams::default()
    };
    let mut localiser = Localiser::new(params, start);
    // Per status: (scans, wrong: over 0.3 m or 5 deg).
    let mut by_status: std::collections::BTreeMap<String, (usize, usize)> = Default::default();
    let (mut tracked_m, mut tracked_deg) = (Vec::new(), Vec::new());
    let (mut match_ms, mut search_ms) = (Vec::new(), Vec::new());
    let (mut fixes, mut fixes_wrong, mut lost, mut refused) = (0usize, 0usize, 0usize, 0usize);
    let mut unpinned = 0usize;
    let mut first_tracked = None;
    // NEES against the reference, for tracked and for degraded poses.
    let (mut nees_tracked, mut nees_degraded) = (Vec::new(), Vec::new());
    let n_test = test.len();
    for (k, &index) in test.iter().enumerate() {
        let scan = &scans[index];
        let points = robot_points(scan);
        let t0 = Instant::now();
        let field = growing.as_ref().map_or(field, |g| &g.field);
        let relocalising = localiser.is_relocalising();
        let update = localiser.update(field, &matcher, points, Some(odometry[index]));
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        if let Some(growing) = growing.as_mut() {
            if update.status == LocaliserStatus::Tracking && !update.poor {
                growing.offer(scan, update.pose, &update.covariance);
            }
        }
        let truth = scan.pose;
        let (e_m, e_deg) = pose_error(update.pose, truth);
        let wrong = failed((e_m, e_deg));
        match &update.event {
            Some(Event::Searched(_)) => search_ms.push(ms),
            Some(Event::Refused(found)) => {
                refused += 1;
                let best = found.best().map_or(update.pose, |b| b.pose);
                let (e_m, e_deg) = pose_error(best, truth);
                println!(
                    "fix refused at scan {k} of {n_test}: ({:.2}, {:.2}, {:.1} deg), confidence \
                     {:.2}, {e_m:.2} m and {e_deg:.1} deg from the reference: the scan did not \
                     match from it",
                    best.x_m,
                    best.y_m,
                    best.yaw_rad.to_degrees(),
                    found.confidence
                );
            }
            Some(Event::Relocalised(found)) => {
                if relocalising {
                    search_ms.push(ms);
                } else {
                    match_ms.push(ms);
                }
                fixes += 1;
                fixes_wrong += usize::from(wrong);
                println!(
                    "fix at scan {k} of {n_test}: ({:.2}, {:.2}, {:.1} deg), confidence {:.2}; \
                     {e_m:.2} m and {e_deg:.1} deg from the reference{}",
                    update.pose.x_m,
                    update.pose.y_m,
                    update.pose.yaw_rad.to_degrees(),
                    found.confidence,
                    if wrong { ": wrong" } else { "" }
                );
                // The places it chose among, and the one nearest the reference: the truth's
                // found but with a poor fit tells a map that holds the place poorly from a
                // search that missed it.
                let nearest = (0..found.places.len()).min_by(|&i, &j| {
                    let error = |k: usize| pose_error(found.places[k].alignment.pose, truth).0;
                    error(i).total_cmp(&error(j))
                });
                let shown = (0..found.places.len().min(3)).chain(nearest.filter(|&i| i >= 3));
                for (rank, place) in shown.map(|i| (i + 1, &found.places[i])) {
                    let (a, (e_m, e_deg)) =
                        (&place.alignment, pose_error(place.alignment.pose, truth));
                    println!(
                        "  place {rank} ({:.2}, {:.2}, {:.1} deg): {e_m:.2} m and {e_deg:.1} deg from \
                         the reference, log-likelihood {:.0}, posterior {:.3}, fit {:.2}",
                        a.pose.x_m,
                        a.pose.y_m,
                        a.pose.yaw_rad.to_degrees(),
                        place.log_likelihood,
                        place.posterior,
                        a.score
                    );
                }
            }
            Some(Event::Lost { .. }) => {
                lost += 1;
                println!("lost at scan {k} of {n_test}");
            }
            Some(Event::Unpinned(why)) => {
                match_ms.push(ms);
                unpinned += 1;
                println!(
                    "unpinned at scan {k} of {n_test}, {e_m:.2} m from the reference: {why:?}"
                );
            }
            None if !localiser.is_relocalising() => match_ms.push(ms),
            None => {}
        }
        let entry = by_status.entry(format!("{:?}", update.status)).or_default();
        entry.0 += 1;
        entry.1 += usize::from(wrong);
        let with_reference: [f64; 9] = std::array::from_fn(|i| update.covariance[i] + reference[i]);
        let nees = covariance::nees(update.pose, truth, &with_reference);
        match update.status {
            LocaliserStatus::Tracking => nees_tracked.extend(nees),
            LocaliserStatus::Degraded => nees_degraded.extend(nees),
            _ => {}
        }
        if update.status == LocaliserStatus::Tracking {
            first_tracked.get_or_insert(k);
            tracked_m.push(e_m);
            tracked_deg.push(e_deg);
        }
    }
    let (tracked_m, tracked_deg) = (sorted(tracked_m), sorted(tracked_deg));
    let (match_ms, search_ms) = (sorted(match_ms), sorted(search_ms));
    let q = quantile;
    let n = test.len();
    let (tracking, tracking_wrong) = by_status.get("Tracking").copied().unwrap_or_default();
    println!(
        "{n} scans in the log's order from {}, with its wheel odometry, through the localise service's tracking and relocalisation",
        if args.global {
            "no initial pose".to_string()
        } else {
            format!(
                "the first one's pose perturbed by N(0, {} m) x N(0, {} deg)",
                args.noise_xy_m, args.noise_deg
            )
        }
    );
    println!("| status | scans | wrong (over 0.3 m or 5 deg) |\n|---|---:|---:|");
    for (status, (count, wrong)) in &by_status {
        println!("| {status} | {count} | {wrong} |");
    }
    println!(
        "tracking: {tracking} of {n} scans ({:.1} %), {tracking_wrong} of them wrong; median {:.4} m, {:.3} deg, p95 {:.4} m",
        100.0 * tracking as f64 / n.max(1) as f64,
        q(&tracked_m, 0.5),
        q(&tracked_deg, 0.5),
        q(&tracked_m, 0.95),
    );
    println!(
        "lost {lost} times, unpinned {unpinned} times (odometry and the scans disagreed); {fixes} relocalisations taken, {fixes_wrong} of them wrong, {refused} refused on trial; first tracked at scan {}",
        first_tracked.map_or("-".to_string(), |k| k.to_string())
    );
    println!(
        "time: {:.3} ms a tracked scan (median), {:.1} ms a search ({} searches)",
        q(&match_ms, 0.5),
        q(&search_ms, 0.5),
        search_ms.len()
    );
    let (tracked, degraded) = (
        Consistency::of(&nees_tracked),
        Consistency::of(&nees_degraded),
    );
    let against = if xy > 0.0 || yaw > 0.0 {
        format!("against the reference (its own {xy} m, {yaw} deg added)")
    } else {
        "against the reference".to_string()
    };
    print_consistency(
        &format!("tracking poses' covariance {against}"),
        tracked.as_ref(),
    );
    print_consistency(
        &format!("degraded poses' covariance {against}"),
        degraded.as_ref(),
    );
    let mut figures = serde_json::json!({
            "nees_tracking_mean": tracked.map(|c| c.mean),
            "nees_tracking_within_95": tracked.map(|c| c.within_95),
            "nees_degraded_mean": degraded.map(|c| c.mean),
            "nees_degraded_within_95": degraded.map(|c| c.within_95),
            "scans": n,
            "tracking_rate": tracking as f64 / n.max(1) as f64,
            "tracking_wrong": tracking_wrong,
            "median_m": q(&tracked_m, 0.5),
            "p95_m": q(&tracked_m, 0.95),
            "median_deg": q(&tracked_deg, 0.5),
            "lost": lost,
            "unpinned": unpinned,
            "relocalisations": fixes,
            "relocalisations_wrong": fixes_wrong,
            "relocalisations_refused": refused,
            "ms_per_scan_median": q(&match_ms, 0.5),
            "ms_per_search_median": q(&search_ms, 0.5),
    });
    if let Some(growing) = &growing {
        growing.report(&mut figures);
    }
    if args.json {
        println!("{figures}");
    }
    Ok(())
}

/// A line saying how well covariances matched the errors (normalised estimation error
/// squared: 3 on average, within 7.8 for 95 % of poses, where they are right).
pub(super) fn print_consistency(what: &str, consistency: Option<&Consistency>) {
    if let Some(c) = consistency {
        println!(
            "{what}: NEES mean {:.1}, median {:.1}, {:.1} % within the 95 % bound ({} poses; a \
             right covariance: 3.0, 2.4, 95 %)",
            c.mean,
            c.median,
            100.0 * c.within_95,
            c.poses
        );
    }
}
