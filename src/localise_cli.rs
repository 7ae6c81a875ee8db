//! `lidarfleet map build` and `lidarfleet eval localise`: reference maps from scan logs with
//! poses, and the localiser measured on real laser data (CARMEN logs).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use lidarfleet_formats::carmen::{self, Record};
use lidarfleet_localise::covariance::{self, Consistency};
use lidarfleet_localise::field::{DistanceField, Walls};
use lidarfleet_localise::global::{
    Confirmation, GlobalMatcher, GlobalParams, ScanWindow, SPACING_TURN_DEG,
};
use lidarfleet_localise::icp::{
    align_multi_start, align_turned, turns_across, Alignment, IcpParams, Prior,
    COVARIANCE_INFLATION,
};
use lidarfleet_localise::localiser::{Event, Localiser, LocaliserParams, Start};
use lidarfleet_localise::mapping::{build, GrowthParams, MapExtension, MapParams, PosedScan};
use lidarfleet_localise::tracking::TrackerParams;
use lidarfleet_proto::localisation::wrap_angle as wrap;
use lidarfleet_proto::localisation::{LocaliserStatus, Pose2};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

use crate::nodes::localise::covariance_inflation;

#[derive(Debug, Subcommand)]
pub enum MapCommand {
    /// An occupancy grid (ROS map_server YAML + PGM) from a scan log with poses, by ray casting.
    Build(MapBuildArgs),
}

#[derive(Debug, Args)]
pub struct MapBuildArgs {
    /// A CARMEN log (FLASER or ROBOTLASER1 lines; their poses are used).
    #[arg(long)]
    pub log: PathBuf,
    /// The map's YAML (the PGM is written beside it).
    #[arg(long)]
    pub output: PathBuf,
    #[arg(long, default_value_t = 0.05)]
    pub resolution_m: f64,
}

#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// Localise every other scan of a log in a map made from the rest, from perturbed poses.
    Localise(EvalLocaliseArgs),
    /// Track the simulated default robot (push-broom LiDAR, wheel odometry) along its route in
    /// the map its world is made of, against ground truth.
    LocaliseSim(EvalSimArgs),
}

#[derive(Debug, Args)]
pub struct EvalSimArgs {
    /// A world file (TOML; `worlds/willow.toml`); the built-in office otherwise.
    #[arg(long)]
    pub world: Option<PathBuf>,
    /// A ROS map whose occupied cells are the world's walls (replaces the world file's `map`).
    #[arg(long)]
    pub map: Option<PathBuf>,
    /// How far the robot drives.
    #[arg(long, default_value_t = 100.0)]
    pub distance_m: f64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Also relocalise one scan from scratch (no pose, one scan) every this many metres, and
    /// report how often and how fast the whole map search finds the true pose (0: never).
    #[arg(long, default_value_t = 0.0)]
    pub relocalise_every_m: f64,
    /// Relocalise from the last this many scans, taken `--relocalise-every-m` apart and linked
    /// by odometry, as the `localise` service does (1: each scan alone).
    #[arg(long, default_value_t = 1)]
    pub relocalise_window: usize,
    /// Track without wheel odometry (each scan predicted by the tracker's motion model).
    #[arg(long)]
    pub no_odometry: bool,
    /// The tracker's `--covariance-inflation` (as the `localise` service's): the NEES printed
    /// says how well the covariance it gives matches the errors.
    #[arg(long, default_value_t = COVARIANCE_INFLATION, value_parser = covariance_inflation)]
    pub covariance_inflation: f64,
    /// A rectangle of the localiser's map, x0,y0,x1,y1 in metres, made unknown (as if its
    /// scans had never looked there; the simulated world keeps it); may be given again.
    #[arg(long, value_parser = rectangle, allow_hyphen_values = true)]
    pub unmapped: Vec<[f64; 4]>,
    /// Grow the localiser's map from the scans it tracks, as the `localise` service's
    /// `--extend-map` does.
    #[arg(long)]
    pub extend_map: bool,
    #[arg(long)]
    pub json: bool,
}

/// The numbers of an option's comma-separated value.
fn comma_separated(text: &str) -> Result<Vec<f64>, String> {
    text.split(',')
        .map(|v| v.trim().parse::<f64>().map_err(|e| format!("{e}: {v:?}")))
        .collect()
}

/// `--unmapped`: x0,y0,x1,y1, four finite numbers, x0 < x1 and y0 < y1.
fn rectangle(text: &str) -> Result<[f64; 4], String> {
    let values = comma_separated(text)?;
    match values[..] {
        [x0, y0, x1, y1] if values.iter().all(|v| v.is_finite()) && x0 < x1 && y0 < y1 => {
            Ok([x0, y0, x1, y1])
        }
        _ => Err(format!(
            "want x0,y0,x1,y1 in metres, four finite numbers with x0 < x1 and y0 < y1, got {text:?}"
        )),
    }
}

/// Bins of `eval localise --global`'s calibration table (0.2 wide).
const CONFIDENCE_BINS: usize = 5;

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Split {
    /// The map from the first `--map-fraction` of the scans, the rest localised.
    Half,
    /// Even scans make the map, odd scans are localised.
    Interleave,
}

#[derive(Debug, Args)]
pub struct EvalLocaliseArgs {
    #[arg(long)]
    pub log: PathBuf,
    #[arg(long, value_enum, default_value_t = Split::Half)]
    pub split: Split,
    #[arg(long, default_value_t = 0.5)]
    pub map_fraction: f64,
    #[arg(long, default_value_t = 0.2)]
    pub noise_xy_m: f64,
    #[arg(long, default_value_t = 5.0)]
    pub noise_deg: f64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Start from the perturbed pose without its uncertainty (ICP from it and turned +-4 deg).
    /// By default the matcher is told it, as the localise service is by `--initial-sigma`
    /// (N(0, S) per axis and N(0, D)): it starts from headings every 4 deg across two
    /// deviations and is pulled towards the start only in what the scan leaves open.
    #[arg(long)]
    pub no_prior: bool,
    /// Grow the map with the scans localised in it, in the log's order, as the localise
    /// service's `--extend-map` does: what a scan localised to within 5 cm and 1 deg sees
    /// where the map is unknown is added (drawn occupied once hit over a second; what the map
    /// observed is never changed), and the map matched against is rebuilt every 0.5 m or
    /// 15 deg of the scans added. The figures say how much the log's later scans gain from
    /// what its earlier ones saw where the map could not say.
    #[arg(long)]
    pub extend_map: bool,
    #[arg(long)]
    pub json: bool,
    /// No initial pose: every scan is relocalised over the whole map (branch and bound).
    #[arg(long)]
    pub global: bool,
    /// With `--global`: how many scans are relocalised together (the localised one and those
    /// localised just before it, linked by the log's wheel odometry; 1: each scan alone). The
    /// default is the localise service's `--relocalise-window`.
    #[arg(long, default_value_t = 6)]
    pub window: usize,
    /// With `--global`: driving between two scans of the window (or a 15 deg turn), as the
    /// service's `--relocalise-spacing-m`. A scan nearer the window's latest is not searched
    /// for; as in the service, the last search's place carried by odometry is its pose (0:
    /// every scan searched for, the window its consecutive scans).
    #[arg(long, default_value_t = 1.0)]
    pub spacing_m: f64,
    /// With `--global`: a relocalisation at or above this confidence counts as claimed; the
    /// figures say how many claimed poses were wrong.
    #[arg(long, default_value_t = 0.5)]
    pub confidence: f64,
    /// Drive the localised scans in order through what the `localise` service does with each
    /// (tracking with the log's odometry, and when lost a search of the whole map until two
    /// confident windows agree), from the first one's perturbed pose (with `--global`: from
    /// nowhere). The figures say how often the pose it gives as tracked is wrong.
    #[arg(long)]
    pub track: bool,
    /// With `--track`: the tracker's `--covariance-inflation` (as the `localise` service's), so
    /// that the NEES printed says whether another value suits this log's sensor.
    #[arg(long, default_value_t = COVARIANCE_INFLATION, value_parser = covariance_inflation)]
    pub covariance_inflation: f64,
    /// With `--track`: how far the log's reference poses are themselves off, xy_m,yaw_deg (one
    /// deviation), added to each pose's covariance for the NEES: an error measured against
    /// them holds theirs too. The Intel log's are about 0.025,0.2 (on Kuemmerle et al.'s
    /// relations).
    #[arg(long, default_value = "0,0", value_parser = reference_sigma, allow_hyphen_values = true)]
    pub reference_sigma: [f64; 2],
    /// Also run Open3D's point-to-point ICP on the same map, scans and starting poses
    /// (`tests/reference/localise_peer.py`; `LIDARFLEET_BENCH_PEERS=1 bash scripts/setup.sh`).
    #[arg(long)]
    pub peer: bool,
    /// The Python with open3d (default: the project's reference environment).
    #[arg(long, env = "LIDARFLEET_PYTHON")]
    pub python: Option<PathBuf>,
}

/// `--reference-sigma`: xy_m,yaw_deg, two finite numbers, zero or more.
fn reference_sigma(text: &str) -> Result<[f64; 2], String> {
    match comma_separated(text)?[..] {
        [xy, yaw] if [xy, yaw].iter().all(|v| v.is_finite() && *v >= 0.0) => Ok([xy, yaw]),
        _ => Err(format!(
            "want xy_m,yaw_deg: two finite numbers, zero or more, got {text:?}"
        )),
    }
}

/// No-return ranges in CARMEN logs are the sensor's maximum (81.83 m in the Intel lab log).
const NO_RETURN_M: f64 = 80.0;

/// The log's laser scans with their reference poses, and the raw wheel odometry of each.
fn read_scans(path: &Path) -> anyhow::Result<(Vec<PosedScan>, Vec<Pose2>)> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let (mut scans, mut odometry) = (Vec::new(), Vec::new());
    let mut bad = 0;
    for record in carmen::read(std::io::BufReader::new(file)) {
        match record {
            Ok(Record::Laser(l)) => {
                odometry.push(Pose2 {
                    x_m: l.odometry.x_m,
                    y_m: l.odometry.y_m,
                    yaw_rad: l.odometry.theta_rad,
                });
                scans.push(PosedScan {
                    stamp_s: l.timestamp_s,
                    pose: Pose2 {
                        x_m: l.pose.x_m,
                        y_m: l.pose.y_m,
                        yaw_rad: l.pose.theta_rad,
                    },
                    beams: l
                        .ranges_m
                        .iter()
                        .enumerate()
                        .map(|(k, r)| (l.angle_min_rad + k as f64 * l.angle_increment_rad, *r))
                        .filter(|(_, r)| *r < l.max_range_m.unwrap_or(NO_RETURN_M))
                        .collect(),
                });
            }
            Ok(_) => {}
            Err(e) => {
                bad += 1;
                tracing::warn!("{}: {e}", path.display());
            }
        }
    }
    if bad > 0 {
        eprintln!("{}: {bad} malformed lines skipped", path.display());
    }
    anyhow::ensure!(!scans.is_empty(), "{} holds no laser scans", path.display());
    Ok((scans, odometry))
}

pub fn map_build(args: MapBuildArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.resolution_m > 0.001 && args.resolution_m.is_finite(),
        "--resolution-m must be above 1 mm"
    );
    let (scans, _) = read_scans(&args.log)?;
    let map = build(
        &scans,
        &MapParams {
            resolution_m: args.resolution_m,
            ..MapParams::default()
        },
    )
    .context("no usable beams")?;
    map.save(&args.output)?;
    println!(
        "{}: {} x {} cells at {} m from {} scans",
        args.output.display(),
        map.width,
        map.height,
        map.resolution_m,
        scans.len()
    );
    Ok(())
}

pub fn eval_localise(args: EvalLocaliseArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.map_fraction > 0.0 && args.map_fraction < 1.0,
        "--map-fraction must be in (0, 1)"
    );
    anyhow::ensure!(
        args.noise_xy_m >= 0.0 && args.noise_deg >= 0.0,
        "noise must not be negative"
    );
    anyhow::ensure!(args.window >= 1, "--window must be at least 1");
    anyhow::ensure!(
        !(args.extend_map && args.global && !args.track),
        "--extend-map grows the map with the scans localised from their starting poses or \
         tracked (--track); with --global, and no --track, each scan is searched for alone"
    );
    let (scans, odometry) = read_scans(&args.log)?;
    // Which scans make the map; the others are localised.
    let in_map: Vec<bool> = match args.split {
        Split::Half => {
            let cut = (scans.len() as f64 * args.map_fraction) as usize;
            (0..scans.len()).map(|i| i < cut).collect()
        }
        Split::Interleave => (0..scans.len()).map(|i| i % 2 == 0).collect(),
    };
    let mapping: Vec<PosedScan> = scans
        .iter()
        .zip(&in_map)
        .filter(|(_, m)| **m)
        .map(|(s, _)| s.clone())
        .collect();
    let test: Vec<usize> = (0..scans.len()).filter(|&i| !in_map[i]).collect();
    let started = Instant::now();
    let map =
        build(&mapping, &MapParams::default()).context("no usable beams in the map's scans")?;
    let field = DistanceField::new(&map, 1.0);
    if args.track {
        return eval_track(&args, &scans, &odometry, &test, &map, &field);
    }
    let mut growing = args.extend_map.then(|| Growing::new(&map, Walls::InCells));
    let global = args
        .global
        .then(|| GlobalMatcher::new(&map, &field, GlobalParams::default()));
    let build_s = started.elapsed().as_secs_f64();
    anyhow::ensure!(
        !(args.global && args.peer),
        "--peer compares tracking from perturbed poses; it does not apply with --global"
    );
    let (mut claimed, mut confident_wrong, mut truth_not_first) = (0usize, 0usize, 0usize);
    // As the localise service takes a fix: a window at confidence 0.6 or more, confirmed by
    // the next such window (its place carried there by odometry within 0.3 m and 5 deg).
    let (mut confirm, mut confirmed, mut confirmed_wrong) =
        (Confirmation::new(0.3, 5.0), 0usize, 0usize);
    let mut window = ScanWindow::new(args.window);
    // The last search's place and confidence, and the odometry there.
    let mut last_search: Option<(Alignment, f64, Pose2)> = None;
    let mut searches = 0usize;
    let mut noise = StartNoise::new(&args)?;
    let mut map_prefers = 0usize;
    // (scans the map explains at their reference pose, failures among them)
    let mut covered = (0usize, 0usize);
    let mut covered_errors = Vec::new();
    // Per confidence bin: (relocalisations, right).
    let mut calibration = [(0usize, 0usize); CONFIDENCE_BINS];
    let (mut errors_m, mut errors_deg, mut times_ms, mut failures) =
        (Vec::new(), Vec::new(), Vec::new(), 0usize);
    let mut problem_scans = Vec::new();
    let mut estimates: Vec<(f64, Pose2)> = Vec::new();
    for &index in &test {
        let scan = &scans[index];
        let truth = scan.pose;
        let initial = noise.perturb(truth);
        let points = robot_points(scan);
        if args.peer {
            problem_scans.push(serde_json::json!({
                "points": points, "initial": [initial.x_m, initial.y_m, initial.yaw_rad],
                "truth": [truth.x_m, truth.y_m, truth.yaw_rad],
            }));
        }
        let t0 = Instant::now();
        let at = odometry[index];
        // As the service does until the robot has moved enough to search again: the last
        // search's place, carried by odometry.
        let carried = last_search
            .filter(|_| !window.is_spaced(at, args.spacing_m))
            .map(|(last, confidence, then)| {
                let pose = last.pose.compose(&then.between(&at));
                (Alignment { pose, ..last }, confidence)
            });
        let searched = carried.is_none();
        let (result, confidence) = match (&global, carried) {
            (Some(_), Some(carried)) => carried,
            (Some(matcher), None) => {
                searches += 1;
                // This scan and the localised ones before it, linked by the log's odometry.
                let found = window.push_and_relocalise(matcher, &field, at, points.clone());
                let near = |a: &Alignment| {
                    (a.pose.x_m - truth.x_m).hypot(a.pose.y_m - truth.y_m) < 0.3
                        && wrap(a.pose.yaw_rad - truth.yaw_rad).abs() < 5f64.to_radians()
                };
                if found.places.iter().skip(1).any(|p| near(&p.alignment)) {
                    truth_not_first += 1;
                }
                match found.best() {
                    Some(best) if found.confidence >= 0.6 => {
                        if confirm.offer(best.pose, at) {
                            confirmed += 1;
                            confirmed_wrong += usize::from(!near(best));
                        }
                    }
                    _ => confirm.reset(),
                }
                let result = match found.best() {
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
                last_search = Some((result.0, result.1, at));
                result
            }
            (None, _) => {
                let prior = Prior {
                    pose: initial,
                    sigma: [
                        args.noise_xy_m.max(1e-3),
                        args.noise_xy_m.max(1e-3),
                        args.noise_deg.max(0.05).to_radians(),
                    ],
                };
                // As the localise service starts from `--initial-pose` with `--initial-sigma`:
                // headings every 4 deg across two deviations, pulled towards the start.
                let field = growing.as_ref().map_or(&field, |g| &g.field);
                let result = if args.no_prior {
                    align_multi_start(field, &points, initial)
                } else {
                    align_turned(
                        field,
                        &points,
                        initial,
                        &turns_across(prior.sigma[2]),
                        Some(&prior),
                        &IcpParams::default(),
                    )
                };
                (result, 1.0)
            }
        };
        // With --global, the time of a search (a scan not searched for costs nothing).
        if searched {
            times_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        estimates.push((scan.stamp_s, result.pose));
        let matched_on = growing.as_ref().map_or(&field, |g| &g.field);
        let at_reference_matched =
            lidarfleet_localise::icp::inliers(matched_on, &points, truth, 0.05);
        if let Some(growing) = growing.as_mut() {
            growing.offer(scan, result.pose, &result.covariance);
        }
        let e_m = (result.pose.x_m - truth.x_m).hypot(result.pose.y_m - truth.y_m);
        let e_deg = wrap(result.pose.yaw_rad - truth.yaw_rad).abs().to_degrees();
        let failed = e_m > 0.3 || e_deg > 5.0;
        failures += usize::from(failed);
        // A failure the map itself prefers: the scan fits it (as grown so far, with
        // --extend-map) at least as well where we put it as at the reference pose (the map,
        // made from other scans, or the reference disagrees with this scan there).
        if failed {
            map_prefers += usize::from(result.inliers >= at_reference_matched);
        }
        // Scans the map explains at their reference pose: at least half their points within
        // 5 cm of it there (the others look at what the map's scans did not see, or saw
        // elsewhere). The map as built, not as grown, so that the figure compares.
        let at_reference = lidarfleet_localise::icp::inliers(&field, &points, truth, 0.05);
        if 2 * at_reference >= points.len() {
            covered.0 += 1;
            covered.1 += usize::from(failed);
            covered_errors.push((e_m, e_deg));
        }
        if confidence >= args.confidence {
            claimed += 1;
            confident_wrong += usize::from(failed);
        }
        // Calibration: how often a relocalisation of each confidence is right.
        let bin = ((confidence * CONFIDENCE_BINS as f64) as usize).min(CONFIDENCE_BINS - 1);
        calibration[bin].0 += 1;
        calibration[bin].1 += usize::from(!failed);
        errors_m.push(e_m);
        errors_deg.push(e_deg);
    }
    let sorted = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v
    };
    let (errors_m, errors_deg, times_ms) = (sorted(errors_m), sorted(errors_deg), sorted(times_ms));
    let q = |v: &[f64], p: f64| lidarfleet_monitor::percentile(v, p);
    let fail_rate = failures as f64 / test.len().max(1) as f64;
    let start = if args.global {
        "no initial pose (global relocalisation)".to_string()
    } else {
        format!("N(0, {} m) x N(0, {} deg)", args.noise_xy_m, args.noise_deg)
    };
    println!(
        "map: {} scans, {} x {} cells, {:.1} s; localised: {} scans from {start}",
        mapping.len(),
        map.width,
        map.height,
        build_s,
        test.len(),
    );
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
        "failures (over 0.3 m or 5 deg): {failures} of {} ({:.2} %); {map_prefers} of them fit the map at least as well as the reference pose does",
        test.len(),
        fail_rate * 100.0
    );
    let covered_fail_rate = covered.1 as f64 / covered.0.max(1) as f64;
    let covered_m = sorted(covered_errors.iter().map(|e| e.0).collect());
    let covered_deg = sorted(covered_errors.iter().map(|e| e.1).collect());
    println!(
        "scans the map explains at their reference pose (half their points within 5 cm): {} of {}, {} of them failed ({:.2} %), median {:.4} m, {:.3} deg",
        covered.0,
        test.len(),
        covered.1,
        covered_fail_rate * 100.0,
        q(&covered_m, 0.5),
        q(&covered_deg, 0.5),
    );
    let mut figures = serde_json::json!({
        "scans": test.len(),
        "median_m": q(&errors_m, 0.5),
        "p95_m": q(&errors_m, 0.95),
        "median_deg": q(&errors_deg, 0.5),
        "fail_rate": fail_rate,
        "ms_per_scan_median": q(&times_ms, 0.5),
        "covered_scans": covered.0,
        "covered_fail_rate": covered_fail_rate,
        "covered_median_m": q(&covered_m, 0.5),
        "covered_median_deg": q(&covered_deg, 0.5),
    });
    if let Some(growing) = &growing {
        growing.report(&mut figures);
    }
    if args.global {
        let n = test.len().max(1) as f64;
        println!(
            "global: success {:.1} %; {claimed} claimed at confidence >= {}, {confident_wrong} of them wrong; {truth_not_first} found the true place but ranked another first",
            (1.0 - fail_rate) * 100.0,
            args.confidence
        );
        println!(
            "searched for: {searches} of {} scans (the others within {} m and {} deg of the window's latest, placed by odometry from it)",
            test.len(),
            args.spacing_m,
            SPACING_TURN_DEG
        );
        println!(
            "confirmed by the next window at confidence >= 0.6 (as the service takes a fix): {confirmed}, {confirmed_wrong} of them wrong"
        );
        println!("| confidence | relocalisations | right |\n|---|---:|---:|");
        for (k, (count, right)) in calibration.iter().enumerate() {
            let width = 1.0 / CONFIDENCE_BINS as f64;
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
        if let Some(object) = figures.as_object_mut() {
            object.insert(
                "calibration".into(),
                calibration
                    .iter()
                    .map(|(count, right)| serde_json::json!([count, right]))
                    .collect::<Vec<_>>()
                    .into(),
            );
            object.insert("success_rate".into(), (1.0 - fail_rate).into());
            object.insert("claimed_rate".into(), (claimed as f64 / n).into());
            object.insert("confident_wrong".into(), confident_wrong.into());
            object.insert("confirmed".into(), confirmed.into());
            object.insert("confirmed_wrong".into(), confirmed_wrong.into());
        }
    }
    // Kuemmerle et al.'s relations, where a `.relations` file sits beside the log: the mean
    // error of each relative pose between two localised scans.
    let relations_path = args.log.with_extension("relations");
    let relations_path = if relations_path.exists() {
        Some(relations_path)
    } else {
        let sibling = args.log.with_file_name(format!(
            "{}.relations",
            args.log
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("")
                .split('.')
                .next()
                .unwrap_or("")
        ));
        sibling.exists().then_some(sibling)
    };
    if let Some(path) = relations_path {
        let text = std::fs::read_to_string(&path).with_context(|| path.display().to_string())?;
        let relations = read_relations(&path, &text);
        let at = |poses: &[(f64, Pose2)], t: f64| {
            poses
                .iter()
                .find(|(s, _)| (s - t).abs() < 1e-4)
                .map(|(_, p)| *p)
        };
        let references: Vec<(f64, Pose2)> = scans.iter().map(|s| (s.stamp_s, s.pose)).collect();
        let mapped: Vec<(f64, Pose2)> = scans
            .iter()
            .zip(&in_map)
            .filter(|(_, m)| **m)
            .map(|(s, _)| (s.stamp_s, s.pose))
            .collect();
        // Ours: the relations with at least one localised scan; a mapping scan's pose is its
        // reference pose (the map's frame is made of them). The reference poses of the same
        // scans, on the same relations, say how far the reference itself is from the truth.
        let (mut ours, mut theirs) = (Vec::new(), Vec::new());
        // The same for the relations from a mapping scan to a localised one: they say how
        // well a scan is placed in the map's frame, and how consistent the reference poses of
        // the map's scans and the localised ones are (across laps, on the half split).
        let (mut ours_to_map, mut theirs_to_map) = (Vec::new(), Vec::new());
        for relation in &relations {
            let (a, b) = (relation.from_s, relation.to_s);
            let localised = |t| at(&estimates, t);
            let either = |t| localised(t).or_else(|| at(&mapped, t));
            if localised(a).is_none() && localised(b).is_none() {
                continue;
            }
            let (Some(pa), Some(pb)) = (either(a), either(b)) else {
                continue;
            };
            let (Some(ra), Some(rb)) = (at(&references, a), at(&references, b)) else {
                continue;
            };
            ours.push(relation.error(pa, pb));
            theirs.push(relation.error(ra, rb));
            if localised(a).is_none() || localised(b).is_none() {
                ours_to_map.push(relation.error(pa, pb));
                theirs_to_map.push(relation.error(ra, rb));
            }
        }
        if !ours.is_empty() {
            let mean = |v: &[(f64, f64)], k: usize| {
                v.iter()
                    .map(|e| if k == 0 { e.0 } else { e.1 })
                    .sum::<f64>()
                    / v.len() as f64
            };
            println!(
                "relations ({}): {} with a localised scan, mean error {:.4} m, {:.3} deg (the reference poses on the same relations: {:.4} m, {:.3} deg)",
                path.display(),
                ours.len(),
                mean(&ours, 0),
                mean(&ours, 1),
                mean(&theirs, 0),
                mean(&theirs, 1),
            );
            if !ours_to_map.is_empty() {
                println!(
                    "  of them {} from a mapping scan: {:.4} m, {:.3} deg (the reference poses: {:.4} m, {:.3} deg)",
                    ours_to_map.len(),
                    mean(&ours_to_map, 0),
                    mean(&ours_to_map, 1),
                    mean(&theirs_to_map, 0),
                    mean(&theirs_to_map, 1),
                );
            }
            if let Some(object) = figures.as_object_mut() {
                object.insert("map_relations".into(), ours_to_map.len().into());
                if !ours_to_map.is_empty() {
                    object.insert("map_relation_trans_m".into(), mean(&ours_to_map, 0).into());
                    object.insert(
                        "reference_map_relation_trans_m".into(),
                        mean(&theirs_to_map, 0).into(),
                    );
                }
                object.insert("relations".into(), ours.len().into());
                object.insert("relation_trans_m".into(), mean(&ours, 0).into());
                object.insert("relation_rot_deg".into(), mean(&ours, 1).into());
                object.insert("reference_relation_trans_m".into(), mean(&theirs, 0).into());
                object.insert("reference_relation_rot_deg".into(), mean(&theirs, 1).into());
            }
        }
    }
    if args.peer {
        let map_points: Vec<[f64; 2]> = (0..map.height)
            .flat_map(|j| (0..map.width).map(move |i| (i, j)))
            .filter(|&(i, j)| map.get(i, j) == lidarfleet_formats::rosmap::Cell::Occupied)
            .map(|(i, j)| {
                let (x, y) = map.cell_centre(i, j);
                [x, y]
            })
            .collect();
        let file =
            std::env::temp_dir().join(format!("lidarfleet-localise-{}.json", std::process::id()));
        std::fs::write(
            &file,
            serde_json::json!({"map_points": map_points, "scans": problem_scans}).to_string(),
        )?;
        let python = args
            .python
            .clone()
            .or_else(lidarfleet_formats::reference_python)
            .context("no reference Python (run scripts/setup.sh)")?;
        let script =
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/reference/localise_peer.py");
        let output = std::process::Command::new(&python)
            .env("OMP_NUM_THREADS", "1")
            .arg(&script)
            .arg(&file)
            .output()
            .with_context(|| format!("running {}", python.display()))?;
        let _ = std::fs::remove_file(&file);
        anyhow::ensure!(
            output.status.success(),
            "Open3D's run failed (LIDARFLEET_BENCH_PEERS=1 bash scripts/setup.sh installs it): {}",
            String::from_utf8_lossy(&output.stderr)
        );
        let text = String::from_utf8_lossy(&output.stdout);
        let peer: serde_json::Value =
            serde_json::from_str(text.lines().last().unwrap_or("")).context("Open3D's figures")?;
        let f = |k: &str| peer[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "| Open3D point-to-point ICP | median {:.4} m, p95 {:.4} m, {:.3} deg, failures {:.2} %, {:.3} ms per scan |",
            f("open3d_median_m"),
            f("open3d_p95_m"),
            f("open3d_median_deg"),
            f("open3d_fail_rate") * 100.0,
            f("open3d_ms_per_scan_median")
        );
        if let (Some(ours), Some(theirs)) = (figures.as_object_mut(), peer.as_object()) {
            ours.extend(theirs.clone());
        }
    }
    println!("{figures}");
    Ok(())
}

/// `--extend-map`: the map grown by the scans localised in it, and the distance field matched
/// against rebuilt from it as it grows, as the service's `--extend-map` does. The search over
/// the whole map (`--track`'s relocalisation) keeps to the reference map: with its pyramid
/// rebuilt from the grown map as well, `--track` on the half split took a wrong fix (3 of 351
/// tracking poses wrong, against 1 of 349).
struct Growing {
    extension: MapExtension,
    walls: Walls,
    field: DistanceField,
    /// Milliseconds to offer a scan (ray cast when taken), and to rebuild the field.
    offer_ms: Vec<f64>,
    rebuild_ms: Vec<f64>,
}

impl Growing {
    fn new(map: &lidarfleet_formats::rosmap::OccupancyMap, walls: Walls) -> Self {
        Self {
            extension: MapExtension::new(
                map.clone(),
                MapParams::default(),
                GrowthParams::default(),
            ),
            walls,
            field: DistanceField::with_walls(map, 1.0, walls),
            offer_ms: Vec::new(),
            rebuild_ms: Vec::new(),
        }
    }

    /// `scan` localised at `pose` with `covariance`: added if that is known well enough, and
    /// the map rebuilt once it is due.
    fn offer(&mut self, scan: &PosedScan, pose: Pose2, covariance: &[f64; 9]) {
        let localised = PosedScan {
            pose,
            ..scan.clone()
        };
        let t0 = Instant::now();
        let taken = self.extension.offer(&localised, covariance);
        self.offer_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        if !taken || !self.extension.rebuild_due() {
            return;
        }
        let t0 = Instant::now();
        self.field = DistanceField::with_walls(&self.extension.map(), 1.0, self.walls);
        self.extension.rebuilt();
        self.rebuild_ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }

    fn report(&self, figures: &mut serde_json::Value) {
        let median = |v: &[f64]| {
            let mut v = v.to_vec();
            v.sort_by(f64::total_cmp);
            lidarfleet_monitor::percentile(&v, 0.5)
        };
        let (offer, rebuild) = (median(&self.offer_ms), median(&self.rebuild_ms));
        println!(
            "map grown by {} of the localised scans (what they saw where it was unknown), {offer:.3} ms a scan offered, rebuilt {} times, {rebuild:.1} ms a rebuild (medians)",
            self.extension.scans(),
            self.rebuild_ms.len(),
        );
        figures["map_scans_added"] = self.extension.scans().into();
        figures["map_rebuilds"] = self.rebuild_ms.len().into();
        figures["ms_per_map_offer_median"] = offer.into();
        figures["ms_per_map_rebuild_median"] = rebuild.into();
    }
}

/// A scan's returns in the robot frame, as the eval localises them.
fn robot_points(scan: &PosedScan) -> Vec<[f64; 2]> {
    scan.beams
        .iter()
        .filter(|(_, r)| *r > 0.05 && *r < 40.0)
        .map(|(a, r)| [r * a.cos(), r * a.sin()])
        .collect()
}

/// `--noise-xy-m` and `--noise-deg` drawn from `--seed`: where a scan's localisation starts.
struct StartNoise {
    rng: rand_chacha::ChaCha8Rng,
    xy: Normal<f64>,
    yaw: Normal<f64>,
}

impl StartNoise {
    fn new(args: &EvalLocaliseArgs) -> anyhow::Result<Self> {
        Ok(Self {
            rng: rand_chacha::ChaCha8Rng::seed_from_u64(args.seed),
            xy: Normal::new(0.0, args.noise_xy_m.max(1e-12))?,
            yaw: Normal::new(0.0, args.noise_deg.to_radians().max(1e-12))?,
        })
    }

    /// `truth` moved by N(0, S) per axis and turned by N(0, D).
    fn perturb(&mut self, truth: Pose2) -> Pose2 {
        Pose2 {
            x_m: truth.x_m + self.xy.sample(&mut self.rng),
            y_m: truth.y_m + self.xy.sample(&mut self.rng),
            yaw_rad: truth.yaw_rad + self.yaw.sample(&mut self.rng),
        }
    }
}

/// `eval localise --track`: the localised scans, in the log's order, through the service's
/// [`Localiser`] with the log's wheel odometry.
fn eval_track(
    args: &EvalLocaliseArgs,
    scans: &[PosedScan],
    odometry: &[Pose2],
    test: &[usize],
    map: &lidarfleet_formats::rosmap::OccupancyMap,
    field: &DistanceField,
) -> anyhow::Result<()> {
    anyhow::ensure!(!args.peer, "--peer does not apply with --track");
    let [xy, yaw] = args.reference_sigma;
    let reference = covariance::diagonal([xy, xy, yaw.to_radians()]);
    let matcher = GlobalMatcher::new(
        map,
        field,
        GlobalParams {
            covariance_inflation: args.covariance_inflation,
            ..GlobalParams::default()
        },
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
    let params = LocaliserParams {
        tracker: TrackerParams::with_covariance_inflation(args.covariance_inflation),
        relocalise_window: args.window,
        relocalise_spacing_m: args.spacing_m,
        ..LocaliserParams::default()
    };
    let mut localiser = Localiser::new(params, start);
    // Per status: (scans, wrong: over 0.3 m or 5 deg).
    let mut by_status: std::collections::BTreeMap<String, (usize, usize)> = Default::default();
    let (mut tracked_m, mut tracked_deg) = (Vec::new(), Vec::new());
    let (mut match_ms, mut search_ms) = (Vec::new(), Vec::new());
    let (mut fixes, mut fixes_wrong, mut lost) = (0usize, 0usize, 0usize);
    let mut first_tracked = None;
    // NEES against the reference, for tracked and for degraded poses.
    let (mut nees_tracked, mut nees_degraded) = (Vec::new(), Vec::new());
    for (k, &index) in test.iter().enumerate() {
        let scan = &scans[index];
        let points = robot_points(scan);
        let t0 = Instant::now();
        let field = growing.as_ref().map_or(field, |g| &g.field);
        let update = localiser.update(field, &matcher, points, Some(odometry[index]));
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        if let Some(growing) = growing.as_mut() {
            if update.status == LocaliserStatus::Tracking && !update.poor {
                growing.offer(scan, update.pose, &update.covariance);
            }
        }
        let truth = scan.pose;
        let e_m = (update.pose.x_m - truth.x_m).hypot(update.pose.y_m - truth.y_m);
        let e_deg = wrap(update.pose.yaw_rad - truth.yaw_rad).abs().to_degrees();
        let wrong = !(e_m <= 0.3 && e_deg <= 5.0);
        match &update.event {
            Some(Event::Searched(_)) => search_ms.push(ms),
            Some(Event::Relocalised(_)) => {
                search_ms.push(ms);
                fixes += 1;
                fixes_wrong += usize::from(wrong);
            }
            Some(Event::Lost) => lost += 1,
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
    let sorted = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v
    };
    let (tracked_m, tracked_deg) = (sorted(tracked_m), sorted(tracked_deg));
    let (match_ms, search_ms) = (sorted(match_ms), sorted(search_ms));
    let q = |v: &[f64], p: f64| lidarfleet_monitor::percentile(v, p);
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
        "lost {lost} times; {fixes} relocalisations taken, {fixes_wrong} of them wrong; first tracked at scan {}",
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
            "relocalisations": fixes,
            "relocalisations_wrong": fixes_wrong,
            "ms_per_scan_median": q(&match_ms, 0.5),
            "ms_per_search_median": q(&search_ms, 0.5),
    });
    if let Some(growing) = &growing {
        growing.report(&mut figures);
    }
    println!("{figures}");
    Ok(())
}

/// A line saying how well covariances matched the errors (normalised estimation error
/// squared: 3 on average, within 7.8 for 95 % of poses, where they are right).
fn print_consistency(what: &str, consistency: Option<&Consistency>) {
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

/// Distance from `p` to the segment from `a` to `b`.
fn segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let length2 = dx * dx + dy * dy;
    let t = if length2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / length2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (p[0] - a[0] - t * dx).hypot(p[1] - a[1] - t * dy)
}

/// The simulated drive: every push-broom scan projected as preprocess does, tracked from the
/// true start pose with odometry's prediction, and compared with the true pose at its stamp.
pub fn eval_localise_sim(args: EvalSimArgs) -> anyhow::Result<()> {
    use lidarfleet_localise::tracking::Tracker;
    use lidarfleet_preprocess::pushbroom::{PushBroom, PushBroomConfig};
    use lidarfleet_sim::{Event, SimConfig, Simulator};

    anyhow::ensure!(
        args.distance_m > 0.0 && args.distance_m.is_finite(),
        "--distance-m must be positive"
    );
    let mut config = SimConfig {
        seed: args.seed,
        lidar3d: None,
        camera: None,
        truth_hz: 200.0,
        ..SimConfig::default()
    };
    if let Some(path) = &args.world {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        config.world = lidarfleet_sim::world::WorldConfig::from_toml(&text)
            .with_context(|| path.display().to_string())?;
    }
    if let Some(map) = &args.map {
        config.world.map = Some(map.clone());
    }
    // Nothing stops the robot here (no safety), so boxes standing on its route (the built-in
    // office puts one there for the safety demo) would be driven through: they are left out.
    let route = config.world.routes[0].waypoints_m.clone();
    let removed = config.world.boxes.len();
    config.world.boxes.retain(|b| {
        let reach = 0.5 * b.size_m[0].hypot(b.size_m[1]) + 0.4;
        !route
            .iter()
            .zip(route.iter().cycle().skip(1))
            .any(|(a, c)| segment_distance(b.center_m, *a, *c) < reach)
    });
    let removed = removed - config.world.boxes.len();
    if removed > 0 {
        println!("{removed} box(es) on the route left out (this evaluation has no safety stop)");
    }
    let robot: lidarfleet_proto::RobotId = "e1".parse()?;
    let mut sim = Simulator::new(config, &[robot], 0)?;
    let mut map = sim.world().map.clone();
    for &[x0, y0, x1, y1] in &args.unmapped {
        map.fill_rect(x0, y0, x1, y1, lidarfleet_formats::rosmap::Cell::Unknown);
    }
    // The simulator casts its rays against the occupied cells' faces.
    let field = DistanceField::with_walls(&map, 1.0, Walls::AtFaces);
    let mut growing = args.extend_map.then(|| Growing::new(&map, Walls::AtFaces));
    let mut pushbroom = PushBroom::new(PushBroomConfig::default())?;
    let mut tracker = Tracker::new(
        TrackerParams::with_covariance_inflation(args.covariance_inflation),
        sim.true_pose(0),
    );
    let started = Instant::now();
    let matcher = (args.relocalise_every_m > 0.0)
        .then(|| GlobalMatcher::new(&map, &field, GlobalParams::default()));
    let pyramid_ms = started.elapsed().as_secs_f64() * 1e3;
    // (milliseconds, found the true pose, confidence, confirmed) per relocalisation.
    let mut relocalisations: Vec<(f64, bool, f64, bool)> = Vec::new();
    let mut confirm = Confirmation::new(0.3, 5.0);
    let window_size = args.relocalise_window.max(1);
    let mut window = ScanWindow::new(window_size);
    let mut next_relocalisation_m = 0.0;
    let (mut odom_now, mut odom_at_scan) = (None::<Pose2>, None::<Pose2>);
    let mut truths: Vec<(u64, Pose2)> = Vec::new();
    // (stamp, pose, accepted, covariance) per scan.
    let mut estimates: Vec<(u64, Pose2, bool, [f64; 9])> = Vec::new();
    let mut times_ms = Vec::new();
    let (mut travelled, mut last_truth) = (0.0, sim.true_pose(0));
    let step_ns = 25_000_000;
    // A robot that stops making progress (blocked) ends the run rather than hanging it.
    let limit_ns = ((args.distance_m / 0.2 + 60.0) * 1e9) as u64;
    while travelled < args.distance_m && sim.time_ns() < limit_ns {
        let until = sim.time_ns() + step_ns;
        for event in sim.advance(until) {
            match event {
                Event::Odometry(o) => {
                    odom_now = Some(Pose2 {
                        x_m: o.x_m,
                        y_m: o.y_m,
                        yaw_rad: o.yaw_rad,
                    });
                }
                Event::Truth(t) => {
                    travelled += (t.pose.x_m - last_truth.x_m).hypot(t.pose.y_m - last_truth.y_m);
                    last_truth = t.pose;
                    truths.push((t.header.stamp_ns, t.pose));
                }
                Event::Scan(scan) => {
                    let points: Vec<[f64; 2]> = pushbroom
                        .process(&scan)
                        .projected
                        .iter()
                        .map(|p| [f64::from(p.x_m), f64::from(p.y_m)])
                        .collect();
                    let step = match (odom_at_scan, odom_now) {
                        (Some(before), Some(now)) if !args.no_odometry => {
                            Some(before.between(&now))
                        }
                        _ => None,
                    };
                    odom_at_scan = odom_now;
                    if let Some(matcher) = matcher
                        .as_ref()
                        .filter(|_| travelled >= next_relocalisation_m)
                    {
                        next_relocalisation_m += args.relocalise_every_m;
                        let t0 = Instant::now();
                        let odometry = odom_now.unwrap_or(Pose2::IDENTITY);
                        if window.len() + 1 < window_size {
                            window.push(matcher, &field, odometry, points.clone());
                        } else {
                            let found = window.push_and_relocalise(
                                matcher,
                                &field,
                                odometry,
                                points.clone(),
                            );
                            let ms = t0.elapsed().as_secs_f64() * 1e3;
                            let truth = sim.true_pose(0);
                            let right = found.best().is_some_and(|b| {
                                (b.pose.x_m - truth.x_m).hypot(b.pose.y_m - truth.y_m) < 0.3
                                    && wrap(b.pose.yaw_rad - truth.yaw_rad).abs()
                                        < 5f64.to_radians()
                            });
                            // As the service takes a fix: confident, and confirmed by the
                            // next confident window.
                            let confirmed = match found.best() {
                                Some(best) if found.confidence >= 0.6 => {
                                    confirm.offer(best.pose, odom_now.unwrap_or(Pose2::IDENTITY))
                                }
                                _ => {
                                    confirm.reset();
                                    false
                                }
                            };
                            relocalisations.push((ms, right, found.confidence, confirmed));
                        }
                    }
                    let t0 = Instant::now();
                    let field = growing.as_ref().map_or(&field, |g| &g.field);
                    let track = tracker.update(field, &points, step);
                    times_ms.push(t0.elapsed().as_secs_f64() * 1e3);
                    if let Some(growing) = growing.as_mut().filter(|_| track.accepted) {
                        let stamp_s = scan.header.stamp_ns as f64 * 1e-9;
                        let scan = PosedScan::from_points(stamp_s, track.pose, &points);
                        growing.offer(&scan, track.pose, &track.covariance);
                    }
                    estimates.push((
                        scan.header.stamp_ns,
                        track.pose,
                        track.accepted,
                        track.covariance,
                    ));
                }
                _ => {}
            }
        }
    }
    anyhow::ensure!(
        travelled >= 0.9 * args.distance_m,
        "the robot drove only {travelled:.1} m of {} m (blocked on its route?)",
        args.distance_m
    );
    let (mut errors_m, mut errors_deg) = (Vec::new(), Vec::new());
    // Where the worst moment was: (error, stamp, true pose).
    let mut worst_at: Option<(f64, u64, Pose2)> = None;
    let mut nees = Vec::new();
    for (stamp, pose, _, covariance) in &estimates {
        let k = truths.partition_point(|(s, _)| s < stamp);
        let Some((_, truth)) = [k.checked_sub(1), Some(k)]
            .into_iter()
            .flatten()
            .filter_map(|i| truths.get(i))
            .min_by_key(|(s, _)| s.abs_diff(*stamp))
        else {
            continue;
        };
        let error = (pose.x_m - truth.x_m).hypot(pose.y_m - truth.y_m);
        if worst_at.is_none_or(|(e, _, _)| error > e) {
            worst_at = Some((error, *stamp, *truth));
        }
        errors_m.push(error);
        errors_deg.push(wrap(pose.yaw_rad - truth.yaw_rad).abs().to_degrees());
        nees.extend(covariance::nees(*pose, *truth, covariance));
    }
    let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let accepted = estimates.iter().filter(|(_, _, a, _)| *a).count();
    let worst = errors_m.iter().copied().fold(0.0, f64::max);
    times_ms.sort_by(f64::total_cmp);
    let q = |v: &[f64], p: f64| lidarfleet_monitor::percentile(v, p);
    println!(
        "{}: {travelled:.1} m driven, {} push-broom scans, {:.1} % of matches accepted",
        if args.map.is_some() || args.world.is_some() {
            "world from file"
        } else {
            "built-in office"
        },
        estimates.len(),
        100.0 * accepted as f64 / estimates.len().max(1) as f64
    );
    println!("| | RMSE | worst |\n|---|---:|---:|");
    println!("| position (m) | {:.4} | {worst:.4} |", rms(&errors_m));
    println!(
        "| heading (deg) | {:.3} | {:.3} |",
        rms(&errors_deg),
        errors_deg.iter().copied().fold(0.0, f64::max)
    );
    if let Some((error, stamp, at)) = worst_at {
        println!(
            "worst: {error:.3} m at {:.2} s, robot at ({:.2}, {:.2}, {:.0} deg)",
            stamp as f64 * 1e-9,
            at.x_m,
            at.y_m,
            at.yaw_rad.to_degrees()
        );
    }
    println!(
        "tracking time per scan: median {:.3} ms, p95 {:.3} ms",
        q(&times_ms, 0.5),
        q(&times_ms, 0.95)
    );
    let consistency = Consistency::of(&nees);
    print_consistency(
        "the published covariance against the truth",
        consistency.as_ref(),
    );
    let mut figures = serde_json::json!({
        "nees_mean": consistency.map(|c| c.mean),
        "nees_within_95": consistency.map(|c| c.within_95),
        "distance_m": travelled,
        "scans": estimates.len(),
        "rmse_m": rms(&errors_m),
        "worst_m": worst,
        "rmse_deg": rms(&errors_deg),
        "diverged": worst > 0.3,
        "accepted_rate": accepted as f64 / estimates.len().max(1) as f64,
        "ms_per_scan_median": q(&times_ms, 0.5),
    });
    if !relocalisations.is_empty() {
        let n = relocalisations.len();
        let found = relocalisations.iter().filter(|r| r.1).count();
        let confident_wrong = relocalisations
            .iter()
            .filter(|r| !r.1 && r.2 >= 0.6)
            .count();
        let confident = relocalisations.iter().filter(|r| r.2 >= 0.6).count();
        let confirmed = relocalisations.iter().filter(|r| r.3).count();
        let confirmed_wrong = relocalisations.iter().filter(|r| r.3 && !r.1).count();
        let mut ms: Vec<f64> = relocalisations.iter().map(|r| r.0).collect();
        ms.sort_by(f64::total_cmp);
        println!(
            "relocalisation from {window_size} scan(s) {} m apart: {found} of {n} found the true \
             pose; {confident} at confidence >= 0.6, {confident_wrong} of them wrong; median {:.0} ms, worst {:.0} ms \
             (search pyramid built in {pyramid_ms:.0} ms)",
            args.relocalise_every_m,
            q(&ms, 0.5),
            ms.last().copied().unwrap_or(0.0)
        );
        if window_size > 1 {
            println!(
                "confirmed by the next confident window (as the service takes a fix): \
                 {confirmed}, {confirmed_wrong} of them wrong"
            );
        }
        if let Some(object) = figures.as_object_mut() {
            object.insert("relocalisations".into(), n.into());
            object.insert("relocalised_rate".into(), (found as f64 / n as f64).into());
            object.insert("relocalise_confident".into(), confident.into());
            object.insert("relocalise_confident_wrong".into(), confident_wrong.into());
            object.insert("relocalise_confirmed".into(), confirmed.into());
            object.insert("relocalise_confirmed_wrong".into(), confirmed_wrong.into());
            object.insert("ms_per_relocalisation_median".into(), q(&ms, 0.5).into());
        }
    }
    if let Some(growing) = &growing {
        growing.report(&mut figures);
    }
    if args.json {
        println!("{figures}");
    }
    Ok(())
}

/// One of Kuemmerle et al.'s ground-truth relations: scan `to_s`'s pose in scan `from_s`'s frame.
struct Relation {
    from_s: f64,
    to_s: f64,
    dx_m: f64,
    dy_m: f64,
    dyaw_rad: f64,
}

impl Relation {
    /// The error of two estimated poses against this relation: (translation m, rotation deg).
    fn error(&self, a: Pose2, b: Pose2) -> (f64, f64) {
        let (s, c) = a.yaw_rad.sin_cos();
        let (dx, dy) = (b.x_m - a.x_m, b.y_m - a.y_m);
        let (ex, ey) = (c * dx + s * dy, -s * dx + c * dy);
        let eyaw = wrap(b.yaw_rad - a.yaw_rad);
        (
            (ex - self.dx_m).hypot(ey - self.dy_m),
            wrap(eyaw - self.dyaw_rad).abs().to_degrees(),
        )
    }
}

/// A `.relations` file: `t1 t2 dx dy dz droll dpitch dyaw` per line; other lines are named on
/// stderr and skipped.
fn read_relations(path: &Path, text: &str) -> Vec<Relation> {
    let mut relations = Vec::new();
    for (number, line) in text.lines().enumerate() {
        let v: Vec<f64> = line
            .split_whitespace()
            .filter_map(|w| w.parse().ok())
            .collect();
        if v.len() != 8 {
            if !line.trim().is_empty() {
                eprintln!(
                    "{}:{}: not a relation (8 numbers), skipped",
                    path.display(),
                    number + 1
                );
            }
            continue;
        }
        relations.push(Relation {
            from_s: v[0],
            to_s: v[1],
            dx_m: v[2],
            dy_m: v[3],
            dyaw_rad: v[7],
        });
    }
    relations
}
