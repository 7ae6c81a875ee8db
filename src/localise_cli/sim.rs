//! `eval localise-sim`: the simulated default robot tracked along its route in the map its
//! world is made of, against ground truth, and relocalised from no pose along the way.

use std::time::Instant;

use anyhow::Context;
use lidarfleet_formats::rosmap::{Cell, OccupancyMap};
use lidarfleet_localise::covariance::{self, Consistency};
use lidarfleet_localise::field::{DistanceField, Walls};
use lidarfleet_localise::global::{Confirmation, GlobalMatcher, GlobalParams, ScanWindow};
use lidarfleet_localise::mapping::PosedScan;
use lidarfleet_localise::tracking::{Tracker, TrackerParams};
use lidarfleet_localise::wheels::{WheelCheck, WheelCheckParams};
use lidarfleet_preprocess::pushbroom::{PushBroom, PushBroomConfig};
use lidarfleet_proto::localisation::Pose2;
use lidarfleet_sim::{Event, SimConfig, Simulator};

use super::episodes::Episodes;
use super::growing::Growing;
use super::kidnap::Kidnapping;
use super::track::print_consistency;
use super::{pose_error, quantile, sorted, EvalSimArgs, LinkErrors};

/// The simulated drive: every push-broom scan projected as preprocess does, tracked from the
/// true start pose with odometry's prediction, and compared with the true pose at its stamp.
pub fn eval_localise_sim(args: EvalSimArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.distance_m > 0.0 && args.distance_m.is_finite(),
        "--distance-m must be positive"
    );
    let robot: lidarfleet_proto::RobotId = "e1".parse()?;
    let mut sim = Simulator::new(sim_config(&args)?, &[robot], 0)?;
    let mut map = sim.world().map.clone();
    for &[x0, y0, x1, y1] in &args.unmapped {
        map.fill_rect(x0, y0, x1, y1, Cell::Unknown);
    }
    // The simulator casts its rays against the occupied cells' faces.
    let field = DistanceField::with_walls(&map, 1.0, Walls::AtFaces);
    let mut growing = args.extend_map.then(|| Growing::new(&map, Walls::AtFaces));
    let mut pushbroom = PushBroom::new(PushBroomConfig::default())?;
    let mut tracker = Tracker::new(
        TrackerParams::with_covariance_inflation(args.covariance_inflation),
        sim.true_pose(0),
    );
    let mut relocalising =
        (args.relocalise_every_m > 0.0).then(|| Relocalising::new(&map, &field, &args));
    let mut kidnapping = (args.kidnap_every_m != 0.0)
        .then(|| Kidnapping::new(&map, &field, &args))
        .transpose()?;
    let mut gaps = (args.odometry_gap_every_m != 0.0)
        .then(|| Episodes::gaps(&args))
        .transpose()?;
    let mut slips = (args.wheel_slip_every_m != 0.0)
        .then(|| Episodes::slips(&args))
        .transpose()?;
    let mut pushes = (args.push_every_m != 0.0)
        .then(|| Episodes::pushes(&args))
        .transpose()?;
    // The wheels checked against the IMU, as the service does.
    let mut wheels = (!args.no_imu).then(|| WheelCheck::new(WheelCheckParams::default()));
    let (mut odom_now, mut odom_at_scan) = (None::<Pose2>, None::<Pose2>);
    let mut gap_before = false;
    let mut truths: Vec<(u64, Pose2)> = Vec::new();
    let mut estimates: Vec<Estimate> = Vec::new();
    let mut times_ms = Vec::new();
    let (mut travelled, mut last_truth) = (0.0, sim.true_pose(0));
    let step_ns = 25_000_000;
    // A robot that stops making progress (blocked) ends the run rather than hanging it.
    let limit_ns = ((args.distance_m / 0.2 + 60.0) * 1e9) as u64;
    while travelled < args.distance_m && sim.time_ns() < limit_ns {
        let until = sim.time_ns() + step_ns;
        for event in sim.advance(until) {
            match event {
                Event::Imu(i) => {
                    if let Some(wheels) = wheels.as_mut() {
                        let stamp_ns = i.header.stamp_ns;
                        wheels.imu(
                            stamp_ns,
                            i.linear_acceleration_mps2,
                            i.angular_velocity_radps,
                        );
                    }
                }
                Event::Odometry(o) => {
                    let pose = Pose2 {
                        x_m: o.x_m,
                        y_m: o.y_m,
                        yaw_rad: o.yaw_rad,
                    };
                    odom_now = match wheels.as_mut() {
                        Some(w) => w
                            .odometry(o.header.stamp_ns, pose, o.linear_mps)
                            .map(|c| c.pose),
                        None => Some(pose),
                    }
                    .or(odom_now);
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
                    let truth = sim.true_pose(0);
                    let stamp_ns = scan.header.stamp_ns;
                    // In a gap the tracker hears nothing; the next scan's step spans it.
                    let in_gap = gaps
                        .as_mut()
                        .is_some_and(|g| g.in_progress(stamp_ns, travelled, truth));
                    let step = match (odom_at_scan, odom_now) {
                        (Some(before), Some(now)) if !args.no_odometry => {
                            Some(before.between(&now))
                        }
                        _ => None,
                    };
                    if let Some(slips) = slips.as_mut() {
                        slips.follow(sim.slipping(0), stamp_ns, travelled, truth);
                    }
                    if let Some(pushes) = pushes.as_mut() {
                        pushes.follow(sim.pushed(0), stamp_ns, travelled, truth);
                    }
                    if in_gap {
                        gap_before = true;
                        continue;
                    }
                    if std::mem::take(&mut gap_before) {
                        tracker.spans_gap();
                    }
                    odom_at_scan = odom_now;
                    if let Some(relocalising) = relocalising.as_mut() {
                        let odometry = odom_now.unwrap_or(Pose2::IDENTITY);
                        relocalising.at(travelled, &field, odometry, &points, sim.true_pose(0));
                    }
                    if let Some(kidnapping) = kidnapping.as_mut() {
                        let odometry = odom_now.filter(|_| !args.no_odometry);
                        kidnapping.at(travelled, &field, odometry, &points, sim.true_pose(0));
                    }
                    let t0 = Instant::now();
                    let field = growing.as_ref().map_or(&field, |g| &g.field);
                    let track = tracker.update(field, &points, step);
                    times_ms.push(t0.elapsed().as_secs_f64() * 1e3);
                    for episodes in gaps
                        .iter_mut()
                        .chain(slips.iter_mut())
                        .chain(pushes.iter_mut())
                    {
                        episodes.judge(
                            stamp_ns,
                            track.pose,
                            &track.covariance,
                            track.status,
                            truth,
                        );
                    }
                    if let Some(growing) = growing.as_mut().filter(|_| track.accepted) {
                        let stamp_s = scan.header.stamp_ns as f64 * 1e-9;
                        let scan = PosedScan::from_points(stamp_s, track.pose, &points);
                        growing.offer(&scan, track.pose, &track.covariance);
                    }
                    estimates.push(Estimate {
                        stamp_ns: scan.header.stamp_ns,
                        pose: track.pose,
                        accepted: track.accepted,
                        covariance: track.covariance,
                    });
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
    let errors = Errors::against(&estimates, &truths);
    let rms = |v: &[f64]| (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let accepted = estimates.iter().filter(|e| e.accepted).count();
    let worst = errors.m.iter().copied().fold(0.0, f64::max);
    let times_ms = sorted(times_ms);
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
    println!("| position (m) | {:.4} | {worst:.4} |", rms(&errors.m));
    println!(
        "| heading (deg) | {:.3} | {:.3} |",
        rms(&errors.deg),
        errors.deg.iter().copied().fold(0.0, f64::max)
    );
    if let Some((error, stamp, at)) = errors.worst_at {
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
        quantile(&times_ms, 0.5),
        quantile(&times_ms, 0.95)
    );
    let consistency = Consistency::of(&errors.nees);
    print_consistency(
        "the published covariance against the truth",
        consistency.as_ref(),
    );
    let mut figures = serde_json::json!({
        "nees_mean": consistency.map(|c| c.mean),
        "nees_within_95": consistency.map(|c| c.within_95),
        "distance_m": travelled,
        "scans": estimates.len(),
        "rmse_m": rms(&errors.m),
        "worst_m": worst,
        "rmse_deg": rms(&errors.deg),
        "diverged": worst > 0.3,
        "accepted_rate": accepted as f64 / estimates.len().max(1) as f64,
        "ms_per_scan_median": quantile(&times_ms, 0.5),
    });
    if let Some(relocalising) = &relocalising {
        relocalising.report(&mut figures);
    }
    if let Some(growing) = &growing {
        growing.report(&mut figures);
    }
    if let Some(kidnapping) = &kidnapping {
        kidnapping.report(&mut figures);
    }
    for episodes in gaps.iter().chain(slips.iter()).chain(pushes.iter()) {
        episodes.report(&mut figures);
    }
    if let Some(wheels) = &wheels {
        println!("wheel slips the IMU told: {}", wheels.slips());
        figures["wheel_slips_told"] = wheels.slips().into();
    }
    if args.json {
        println!("{figures}");
    }
    Ok(())
}

/// The simulator's configuration for the drive: `--world` and `--map`, the default robot and
/// its push-broom LiDAR alone, truth at 200 Hz to compare against.
fn sim_config(args: &EvalSimArgs) -> anyhow::Result<SimConfig> {
    let mut config = SimConfig {
        seed: args.seed,
        lidar3d: None,
        camera: None,
        truth_hz: 200.0,
        first_robot_index: args.fleet_index,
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
    if args.no_people {
        config.world.people.clear();
    }
    config.odometry.slip = super::episodes::wheel_slip(args)?;
    config.push = super::episodes::push(args)?;
    config.imu.accelerometer_bias_mps2 = match args.imu_accel_bias_mps2[..] {
        [x, y, z] => [x, y, z],
        ref other => anyhow::bail!("--imu-accel-bias-mps2 wants x,y,z, got {other:?}"),
    };
    // Nothing stops the robot here (no safety), so boxes standing on its route (the built-in
    // office puts one there for the safety demo) would be driven through: they are left out.
    let routes = &config.world.routes;
    anyhow::ensure!(!routes.is_empty(), "the world has no route to drive");
    let route = routes[args.fleet_index % routes.len()].waypoints_m.clone();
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
    Ok(config)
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

/// What the tracker gave for one scan.
struct Estimate {
    stamp_ns: u64,
    pose: Pose2,
    accepted: bool,
    covariance: [f64; 9],
}

/// The estimates' errors against the truth nearest their stamps, and their NEES.
struct Errors {
    m: Vec<f64>,
    deg: Vec<f64>,
    nees: Vec<f64>,
    /// Where the worst moment was: (error, stamp, true pose).
    worst_at: Option<(f64, u64, Pose2)>,
}

impl Errors {
    fn against(estimates: &[Estimate], truths: &[(u64, Pose2)]) -> Self {
        let mut errors = Self {
            m: Vec::new(),
            deg: Vec::new(),
            nees: Vec::new(),
            worst_at: None,
        };
        for estimate in estimates {
            let stamp = estimate.stamp_ns;
            let k = truths.partition_point(|(s, _)| *s < stamp);
            let Some((_, truth)) = [k.checked_sub(1), Some(k)]
                .into_iter()
                .flatten()
                .filter_map(|i| truths.get(i))
                .min_by_key(|(s, _)| s.abs_diff(stamp))
            else {
                continue;
            };
            let (error, error_deg) = pose_error(estimate.pose, *truth);
            if errors.worst_at.is_none_or(|(e, _, _)| error > e) {
                errors.worst_at = Some((error, stamp, *truth));
            }
            errors.m.push(error);
            errors.deg.push(error_deg);
            errors.nees.extend(covariance::nees(
                estimate.pose,
                *truth,
                &estimate.covariance,
            ));
        }
        errors
    }
}

/// `--relocalise-every-m`: a search of the whole map every so many metres, from the last
/// `--relocalise-window` scans taken there, checked against the truth.
struct Relocalising {
    matcher: GlobalMatcher,
    pyramid_ms: f64,
    window: ScanWindow,
    window_size: usize,
    every_m: f64,
    next_m: f64,
    confirm: Confirmation,
    /// Per relocalisation: (milliseconds, found the true pose, confidence, confirmed).
    done: Vec<(f64, bool, f64, bool)>,
    /// How far the motion between the window's scans is off, by odometry and matched.
    links: LinkErrors,
}

impl Relocalising {
    fn new(map: &OccupancyMap, field: &DistanceField, args: &EvalSimArgs) -> Self {
        let started = Instant::now();
        let matcher = GlobalMatcher::new(map, field, GlobalParams::default());
        let window_size = args.relocalise_window.max(1);
        Self {
            matcher,
            pyramid_ms: started.elapsed().as_secs_f64() * 1e3,
            window: ScanWindow::new(window_size),
            window_size,
            every_m: args.relocalise_every_m,
            next_m: 0.0,
            confirm: Confirmation::new(0.3, 5.0),
            done: Vec::new(),
            links: LinkErrors::default(),
        }
    }

    /// A scan `travelled` metres into the drive, at `odometry`, taken by the truth at `truth`:
    /// added to the window once the robot has driven `every_m` since the last, and the window
    /// searched for once it is full.
    fn at(
        &mut self,
        travelled: f64,
        field: &DistanceField,
        odometry: Pose2,
        points: &[[f64; 2]],
        truth: Pose2,
    ) {
        if travelled < self.next_m {
            return;
        }
        self.next_m += self.every_m;
        self.links.add(odometry, points, truth);
        let t0 = Instant::now();
        if self.window.len() + 1 < self.window_size {
            self.window
                .push(&self.matcher, field, odometry, points.to_vec());
            return;
        }
        let found =
            self.window
                .push_and_relocalise(&self.matcher, field, odometry, points.to_vec());
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        let right = found.best().is_some_and(|b| {
            let (m, deg) = pose_error(b.pose, truth);
            m < 0.3 && deg < 5.0
        });
        // As the service takes a fix: confident, and confirmed by the next confident window.
        let confirmed = match found.best() {
            Some(best) if found.confidence >= 0.6 => self.confirm.offer(best.pose, odometry),
            _ => {
                self.confirm.reset();
                false
            }
        };
        self.done.push((ms, right, found.confidence, confirmed));
    }

    fn report(&self, figures: &mut serde_json::Value) {
        let done = &self.done;
        if done.is_empty() {
            return;
        }
        let n = done.len();
        let found = done.iter().filter(|r| r.1).count();
        let confident_wrong = done.iter().filter(|r| !r.1 && r.2 >= 0.6).count();
        let confident = done.iter().filter(|r| r.2 >= 0.6).count();
        let confirmed = done.iter().filter(|r| r.3).count();
        let confirmed_wrong = done.iter().filter(|r| r.3 && !r.1).count();
        let ms = sorted(done.iter().map(|r| r.0).collect());
        println!(
            "relocalisation from {} scan(s) {} m apart: {found} of {n} found the true \
             pose; {confident} at confidence >= 0.6, {confident_wrong} of them wrong; median {:.0} ms, worst {:.0} ms \
             (search pyramid built in {:.0} ms)",
            self.window_size,
            self.every_m,
            quantile(&ms, 0.5),
            ms.last().copied().unwrap_or(0.0),
            self.pyramid_ms,
        );
        if self.window_size > 1 {
            self.links.report(figures);
            println!(
                "confirmed by the next confident window (as the service takes a fix): \
                 {confirmed}, {confirmed_wrong} of them wrong"
            );
        }
        figures["relocalisations"] = n.into();
        figures["relocalised_rate"] = (found as f64 / n as f64).into();
        figures["relocalise_confident"] = confident.into();
        figures["relocalise_confident_wrong"] = confident_wrong.into();
        figures["relocalise_confirmed"] = confirmed.into();
        figures["relocalise_confirmed_wrong"] = confirmed_wrong.into();
        figures["ms_per_relocalisation_median"] = quantile(&ms, 0.5).into();
    }
}
