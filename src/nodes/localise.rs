//! `lidarfleet localise`: the robot's pose in a ROS map from its projected scans.
//!
//! Each projected scan (`lidar/<sensor>/projected`: the push-broom's obstacles on the floor
//! plane, or a level LiDAR's returns) is matched to the map by point-to-line ICP on its distance
//! field (`lidarfleet_localise`), from the pose predicted by wheel odometry since the last scan
//! (without odometry, from the last pose, with a wide prior: enough where the scans fix the
//! position, as in the Willow Garage map, not along a corridor, where the pose stays behind; the
//! localiser warns after a second of it).
//! A match is accepted when at least `--min-score` of the scan's points lie on the map's walls
//! and it moves the pose no further from the prediction than `--max-jump-m` and
//! `--max-turn-deg`; otherwise the prediction stands (the pose never jumps to one the score
//! does not support) and `match_quality` says so; where the scan does not fit the prediction
//! either, the status is `Degraded`. A scan with fewer than `--min-points` valid points is not
//! matched: the status is `Degraded` and the pose is the prediction. The prediction is known to
//! within odometry's drift over the step (`tracking::OdometryDrift`), so scans far apart (a
//! stream that slows or drops) are matched across that, from several headings once it exceeds
//! 2 deg.
//!
//! An `--initial-pose` is known only to `--initial-sigma` (0.2 m, 5 deg unless told): until a
//! scan confirms it, scans are matched from headings across that uncertainty, pulled towards
//! the pose with it, and may move it by up to three deviations (status `Initialising`); then
//! tracking as above. A pose given on `pose/initial` (`lidarfleet set-pose`) is taken the same
//! way, as where the robot was at its stamp: the next scan is predicted from the odometry there.
//!
//! With no `--initial-pose`, and after `--lost-after` poor scans in a row or `--lost-after-m`
//! on odometry alone (`Lost`), the status is `Relocalising`: the scans since, up to the last
//! `--relocalise-window`, taken `--relocalise-spacing-m` apart and linked by odometry (or each
//! matched to the one before it, `--relocalise-links matched`), are searched for over the
//! whole map, each alone and joined (branch and bound, [`lidarfleet_localise::global`]); a
//! result from at least `--relocalise-min-scans` scans spanning `--relocalise-min-driven-m`
//! with at least `--min-confidence`, once the next such window agrees with it (`--confirm-m`,
//! `--confirm-deg`) and the next `--relocalise-trial-scans` scans match from it, becomes the
//! pose and tracking resumes (a scan that does not refuses it). While relocalising,
//! `match_quality` is the search's confidence. The search runs on a blocking thread; scans that
//! arrive meanwhile wait in the subscriber's queue. Published on `pose` at scan rate.
//!
//! Odometry is read by its own task into a short history ([`OdometryHistory`]), and each scan
//! takes the odometry at its own stamp: read in one loop with the scans, a scan handled after a
//! long search would have been linked to whatever odometry had been read by then (once the
//! odometry queue overflowed during the search, seconds old), metres from where it was taken.
//! Where the history does not reach a scan's stamp yet but the stream is alive, the scan waits
//! up to 50 ms for it ([`odometry_at`]). Where the robot's odometry has a gap at a scan's
//! stamp (a cut link, a stalled publisher), the scan is held back, not matched, so that the
//! next scan with odometry is predicted by the whole motion through the gap ([`OdometryGap`]).
//! The same task checks each odometry reading against the robot's IMU (`--no-imu`: not): where
//! the wheels slip, the history holds the IMU's motion instead.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use lidarfleet_bus::{BusError, Publisher, Subscriber};
use lidarfleet_formats::rosmap::OccupancyMap;
use lidarfleet_localise::field::{DistanceField, Walls};
use lidarfleet_localise::global::{GlobalMatcher, GlobalParams, Links, Relocalisation};
use lidarfleet_localise::icp::COVARIANCE_INFLATION;
use lidarfleet_localise::localiser::{Event, Localiser, LocaliserParams, Start, Update};
use lidarfleet_localise::mapping::{GrowthParams, MapExtension, MapParams, PosedScan};
use lidarfleet_localise::odometry::OdometryHistory;
use lidarfleet_localise::tracking::{TrackerParams, Unpinned};
use lidarfleet_localise::wheels::{SlipNews, SlipSummary, WheelCheck, WheelCheckParams};
use lidarfleet_proto::localisation::wrap_angle as wrap;
use lidarfleet_proto::localisation::{InitialPose, LocaliserStatus, Pose2, PoseEstimate};
use lidarfleet_proto::sensors::{Imu, WheelOdometry};
use lidarfleet_proto::{topics, Frame, Header, RobotId};
use prometheus_client::metrics::counter::Counter;

use crate::node::{NodeArgs, NodeContext};

/// `--walls` (see [`Walls`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum WallsArg {
    InCells,
    AtFaces,
}

#[derive(Debug, Clone, Args)]
pub struct LocaliseArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    /// The ROS map_server map (YAML naming a PGM or PNG).
    #[arg(long)]
    pub map: PathBuf,
    /// Where the map's walls lie in its occupied cells: `in-cells` for a map built from laser
    /// hits (SLAM, `lidarfleet map build`), `at-faces` for a drawn map or the simulator's, whose
    /// cells are solid.
    #[arg(long, value_enum, default_value_t = WallsArg::InCells)]
    pub walls: WallsArg,
    /// The LiDAR whose projected scans are matched.
    #[arg(long, default_value = "front")]
    pub sensor: String,
    /// Where the robot starts, in the map frame: x,y,yaw_deg.
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub initial_pose: Vec<f64>,
    /// How well `--initial-pose` is known: xy_m,yaw_deg (one deviation). The first scans are
    /// matched across it (status `Initialising` until one fits); 0,0 takes the pose as exact.
    #[arg(long, value_delimiter = ',', default_value = "0.2,5")]
    pub initial_sigma: Vec<f64>,
    /// Fraction of a scan's points that must lie on walls for a match to be accepted.
    #[arg(long, default_value_t = TrackerParams::default().min_score)]
    pub min_score: f64,
    /// How far a match may move the pose from the odometry's prediction, between two scans.
    #[arg(long, default_value_t = TrackerParams::default().max_jump_m)]
    pub max_jump_m: f64,
    /// How far a match may turn the pose from the odometry's prediction, between two scans.
    #[arg(long, default_value_t = TrackerParams::default().max_turn_deg)]
    pub max_turn_deg: f64,
    /// Scans with fewer points only predict.
    #[arg(long, default_value_t = TrackerParams::default().min_points)]
    pub min_points: usize,
    /// Poor scans in a row (neither matched nor fitting the prediction) before the status is
    /// `Lost` (and relocalisation starts).
    #[arg(long, default_value_t = TrackerParams::default().lost_after)]
    pub lost_after: u32,
    /// Or this far driven on odometry alone (scans far apart reach few in a row).
    #[arg(long, default_value_t = TrackerParams::default().lost_after_m)]
    pub lost_after_m: f64,
    /// Most scans searched for together when relocalising: the window grows to this many
    /// while no fix is taken, the earliest dropped after. With a level scanner and `matched`
    /// links, 20 (and `--relocalise-min-scans 6`) finds more places than 6: on the Intel log's
    /// half split, 92.3 % of the scans against 84.6 % (`eval localise --global`). For the
    /// push-broom, 6: with 20, Willow's searches took twice as long (1.1 s), and on the Intel
    /// log driven in order 8 scans or more took a wrong fix where 6 took none (docs/BENCHMARKS.md,
    /// thirty-third session).
    #[arg(long, default_value_t = LocaliserParams::default().relocalise_window)]
    pub relocalise_window: usize,
    /// Fewest scans in the window for a fix.
    #[arg(long, default_value_t = LocaliserParams::default().relocalise_min_scans)]
    pub relocalise_min_scans: usize,
    /// How the relocalisation window's scans are placed relative to one another: `odometry`, or
    /// `matched` (each scan matched to the one before it, from odometry's guess), for a level
    /// scanner whose odometry errs by degrees. A push-broom scan sees too little of the one a
    /// metre before it to be matched to it.
    #[arg(long, default_value = "odometry")]
    pub relocalise_links: Links,
    /// Driving between two scans of the relocalisation window (or a 15 deg turn).
    #[arg(long, default_value_t = LocaliserParams::default().relocalise_spacing_m)]
    pub relocalise_spacing_m: f64,
    /// A fix needs the window to span at least this much driving. Scans taken while turning on
    /// the spot see the same few metres of floor around one place (a push-broom looks about a
    /// metre ahead), and such a window was confidently placed 12 m from the truth, turned
    /// round, in the office.
    #[arg(long, default_value_t = LocaliserParams::default().relocalise_min_driven_m)]
    pub relocalise_min_driven_m: f64,
    /// Least confidence of a relocalisation for tracking to resume from it.
    #[arg(long, default_value_t = LocaliserParams::default().min_confidence)]
    pub min_confidence: f64,
    /// A confident relocalisation is taken once the next confident one agrees with it (carried
    /// by odometry) within this distance and angle.
    #[arg(long, default_value_t = LocaliserParams::default().confirm_m)]
    pub confirm_m: f64,
    /// The angle within which the next confident relocalisation must agree (see `--confirm-m`).
    #[arg(long, default_value_t = LocaliserParams::default().confirm_deg)]
    pub confirm_deg: f64,
    /// Scans the tracker must accept in a row from a confirmed relocalisation before it is
    /// published as tracking (0: at once); one it does not accept drops the fix. Two windows
    /// that agree share most of their scans; the scans after them are new evidence.
    #[arg(long, default_value_t = LocaliserParams::default().trial_scans)]
    pub relocalise_trial_scans: u32,
    /// How many times fewer independent points a scan is taken to hold than it has, for the
    /// published covariance: neighbouring points share their errors (a stretch of wall, the
    /// floor under the robot). The default is calibrated on the simulated drives (mean NEES 3
    /// against the truth); measure another sensor's with `eval localise-sim` or `eval localise
    /// --track` on its own log, which print the NEES for a value given them.
    #[arg(long, default_value_t = COVARIANCE_INFLATION, value_parser = covariance_inflation)]
    pub covariance_inflation: f64,
    /// Grow the map with what the robot sees where it is unknown (rooms the map's own scans
    /// saw only through their doors, or never): each scan published as tracking, its pose
    /// known to within 5 cm and 1 deg, is ray cast into the map's unknown cells (those the map
    /// observed, free or occupied, never change) once hit for a second (a person walking by is
    /// not drawn) and away from the map's own walls, and the distance field is rebuilt on a
    /// blocking thread every 0.5 m or 15 deg of the scans added; the search when lost keeps to
    /// the reference map. On the Intel log's second half: 0.9-1.3 % of scans localised wrong
    /// instead of 4.4-5.3 % (seeds 1-3, `eval localise --extend-map`).
    #[arg(long)]
    pub extend_map: bool,
    /// With `--extend-map`: write the grown map here (ROS YAML + PGM beside it) with each
    /// rebuild, to start from next time or to look at.
    #[arg(long, requires = "extend_map")]
    pub write_extended_map: Option<PathBuf>,
    /// Take the wheels' odometry as it is, not checked against the robot's IMU
    /// (`fleet/<robot>/imu`). With the check, where the wheels disagree with the IMU by more
    /// than their noise explains (spinning on a wet patch, losing the floor over a bump, a
    /// robot pushed), the motion is taken from the IMU for up to 5 s or 1 m of disagreement,
    /// past which the wheels' account is taken for all of it (`wheels::WheelCheck`;
    /// its axes turned into the robot's by `--imu-mount-deg`; its pitch rate keeps a ramp from
    /// looking like a slip). Without an IMU publishing, the wheels pass through.
    #[arg(long)]
    pub no_imu: bool,
    /// How the IMU is mounted on the robot: roll,pitch,yaw_deg (about x, then y, then z) that
    /// turn its axes into the robot's (x forward, y left, z up). `0,0,90` for an IMU whose x
    /// axis points to the robot's left, `180,0,0` for one mounted upside down.
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        default_value = "0,0,0"
    )]
    pub imu_mount_deg: Vec<f64>,
}

/// `--imu-mount-deg`: three finite angles, in radians.
fn imu_mount(degrees: &[f64]) -> anyhow::Result<[f64; 3]> {
    match degrees {
        [roll, pitch, yaw] if degrees.iter().all(|d| d.is_finite()) => {
            Ok([roll.to_radians(), pitch.to_radians(), yaw.to_radians()])
        }
        other => anyhow::bail!("--imu-mount-deg wants roll,pitch,yaw_deg, got {other:?}"),
    }
}

/// `--covariance-inflation`: at least 1 (every point independent) and finite.
pub fn covariance_inflation(text: &str) -> Result<f64, String> {
    let value: f64 = text.parse().map_err(|e| format!("{e}: {text:?}"))?;
    if !value.is_finite() {
        Err(format!("{value} is not a finite number"))
    } else if value < 1.0 {
        Err(format!(
            "{value} would claim a scan's points know the pose better than independent ones \
             could: want 1 or more"
        ))
    } else {
        Ok(value)
    }
}

pub async fn run(ctx: NodeContext, args: LocaliseArgs) -> anyhow::Result<()> {
    let robot: RobotId = args.node.member("localise").parse().context("--robot")?;
    anyhow::ensure!(
        args.min_score > 0.0 && args.min_score <= 1.0,
        "--min-score must be in (0, 1], got {}",
        args.min_score
    );
    let map = OccupancyMap::load(&args.map)
        .with_context(|| format!("loading the map {}", args.map.display()))?;
    let wheel_check = WheelCheckParams {
        imu_mount_rpy_rad: imu_mount(&args.imu_mount_deg)?,
        ..WheelCheckParams::default()
    };
    anyhow::ensure!(
        args.min_confidence > 0.0 && args.min_confidence <= 1.0,
        "--min-confidence must be in (0, 1], got {}",
        args.min_confidence
    );
    anyhow::ensure!(
        args.confirm_m > 0.0 && args.confirm_deg > 0.0,
        "--confirm-m and --confirm-deg must be positive, got {} and {}",
        args.confirm_m,
        args.confirm_deg
    );
    anyhow::ensure!(
        args.lost_after_m > 0.0,
        "--lost-after-m must be a positive distance, got {}",
        args.lost_after_m
    );
    anyhow::ensure!(
        args.relocalise_window >= 1,
        "--relocalise-window must be at least 1"
    );
    anyhow::ensure!(
        (1..=args.relocalise_window).contains(&args.relocalise_min_scans),
        "--relocalise-min-scans must be from 1 to --relocalise-window ({}), got {}",
        args.relocalise_window,
        args.relocalise_min_scans
    );
    anyhow::ensure!(
        args.relocalise_min_driven_m >= 0.0 && args.relocalise_min_driven_m.is_finite(),
        "--relocalise-min-driven-m must be a distance of zero or more, got {}",
        args.relocalise_min_driven_m
    );
    if let Some(path) = &args.write_extended_map {
        let dir = path
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(std::path::Path::new("."));
        anyhow::ensure!(
            dir.is_dir(),
            "--write-extended-map {}: no directory {} to write it in",
            path.display(),
            dir.display()
        );
    }
    let started = Instant::now();
    let walls = match args.walls {
        WallsArg::InCells => Walls::InCells,
        WallsArg::AtFaces => Walls::AtFaces,
    };
    let mut field = Arc::new(DistanceField::with_walls(&map, 1.0, walls));
    let matcher = Arc::new(GlobalMatcher::new(
        &map,
        &field,
        GlobalParams::with_covariance_inflation(args.covariance_inflation),
    ));
    tracing::info!(
        "map {}: {} x {} cells at {} m, distance field and search pyramid in {:.0} ms",
        args.map.display(),
        map.width,
        map.height,
        map.resolution_m,
        started.elapsed().as_secs_f64() * 1e3
    );
    let params = LocaliserParams {
        tracker: TrackerParams {
            min_score: args.min_score,
            max_jump_m: args.max_jump_m,
            max_turn_deg: args.max_turn_deg,
            min_points: args.min_points,
            lost_after: args.lost_after,
            lost_after_m: args.lost_after_m,
            ..TrackerParams::with_covariance_inflation(args.covariance_inflation)
        },
        relocalise_window: args.relocalise_window,
        relocalise_min_scans: args.relocalise_min_scans,
        relocalise_links: args.relocalise_links,
        relocalise_spacing_m: args.relocalise_spacing_m,
        relocalise_min_driven_m: args.relocalise_min_driven_m,
        min_confidence: args.min_confidence,
        confirm_m: args.confirm_m,
        confirm_deg: args.confirm_deg,
        trial_scans: args.relocalise_trial_scans,
    };
    let start = match args.initial_pose.as_slice() {
        [] => {
            given_sigma(&args.initial_sigma, "--initial-sigma")?;
            Start::Unknown
        }
        pose => {
            let (pose, sigma) = given_pose(
                (pose, "--initial-pose"),
                (&args.initial_sigma, "--initial-sigma"),
            )?;
            Start::At { pose, sigma }
        }
    };
    let mut localiser = Localiser::new(params, start);
    let mut growth = args.extend_map.then(|| {
        Growth::new(
            map.clone(),
            walls,
            args.write_extended_map.clone(),
            &ctx.metrics,
        )
    });
    let mut scans = Subscriber::declare(
        &ctx.session,
        &topics::projected(&robot, &args.sensor),
        &ctx.metrics,
    )
    .await?;
    let odometry =
        Subscriber::declare(&ctx.session, &topics::odometry(&robot), &ctx.metrics).await?;
    let mut told =
        Subscriber::declare(&ctx.session, &topics::initial_pose(&robot), &ctx.metrics).await?;
    let restarts: Counter = Counter::default();
    ctx.metrics.register(
        "lidarfleet_localise_initial_poses",
        "Initial poses taken from `pose/initial`: the localiser started again from each",
        restarts.clone(),
    );
    let restarts_refused: Counter = Counter::default();
    ctx.metrics.register(
        "lidarfleet_localise_initial_poses_refused",
        "Initial poses refused (another frame than the map's, outside the map, or known too \
         poorly to track from); the localiser went on as it was",
        restarts_refused.clone(),
    );
    // Odometry is read as it comes, also while a scan is being matched or searched for, and
    // each scan takes the odometry of its own stamp.
    let history = Arc::new(Mutex::new(OdometryHistory::new(ODOMETRY_SPAN_NS)));
    let reorders: Counter = Counter::default();
    ctx.metrics.register(
        "lidarfleet_localise_odometry_dropped",
        "Odometry readings dropped: older than one already received, or not finite",
        reorders.clone(),
    );
    let unpublishable: Counter = Counter::default();
    ctx.metrics.register(
        "lidarfleet_localise_unpublishable",
        "Pose estimates not published because they broke the message's invariants (a bug: a \
         non-finite pose or covariance, a negative variance); the service goes on with the next \
         scan",
        unpublishable.clone(),
    );
    let without_odometry: Counter = Counter::default();
    ctx.metrics.register(
        "lidarfleet_localise_scans_without_odometry",
        "Scans matched with no odometry at their stamp: none heard yet, or given up on after \
         a gap (see lidarfleet_localise_scans_held_for_odometry)",
        without_odometry.clone(),
    );
    let held: Counter = Counter::default();
    ctx.metrics.register(
        "lidarfleet_localise_scans_held_for_odometry",
        "Scans not matched because the robot's odometry, heard before, had a gap at their stamp \
         (a cut link, a stalled publisher): the next scan with odometry is predicted by the \
         whole motion since (see `OdometryGap`)",
        held.clone(),
    );
    let mut gap = OdometryGap::default();
    let mut silence = ScanSilence::default();
    let imu = if args.no_imu {
        None
    } else {
        Some(Subscriber::declare(&ctx.session, &topics::imu(&robot), &ctx.metrics).await?)
    };
    let wheels = WheelMetrics::register(&ctx);
    let odometry_task = tokio::spawn(follow_odometry(
        odometry,
        imu,
        wheel_check,
        history.clone(),
        reorders,
        wheels,
    ));
    let out = Publisher::declare(&ctx.session, &topics::pose(&robot), &ctx.metrics).await?;
    let poor: Counter = Counter::default();
    ctx.metrics.register(
        "lidarfleet_localise_poor_matches",
        "Scans whose match was not accepted (too few points or too low a score)",
        poor.clone(),
    );
    let relocalised: Counter = Counter::default();
    ctx.metrics.register(
        "lidarfleet_localise_relocalisations",
        "Global relocalisations that resumed tracking",
        relocalised.clone(),
    );
    let unpinned: Counter = Counter::default();
    ctx.metrics.register(
        "lidarfleet_localise_unpinned",
        "Times the tracked pose moved against odometry, or matches fitted the scans far better \
         away from odometry's prediction than at it (a slip of the wheels, or matches holding \
         the pose in a wrong place): the pose was published as degraded until the scans \
         pinned it again",
        unpinned.clone(),
    );
    let refused: Counter = Counter::default();
    ctx.metrics.register(
        "lidarfleet_localise_relocalisations_refused",
        "Confirmed relocalisations dropped because a scan after them did not match from them",
        refused.clone(),
    );
    let mut unpredicted_in_a_row = 0u32;
    let mut seq = 0u64;
    loop {
        if odometry_task.is_finished() {
            return odometry_task.await?.context("odometry");
        }
        let scan = tokio::select! {
            scan = scans.recv() => scan?.message,
            message = told.recv() => {
                let message = message?.message;
                match start_at(&message, &map) {
                    Ok(start) => {
                        restarts.inc();
                        if let Start::At { pose, sigma } = start {
                            tracing::info!(
                                "told the robot is at ({:.2}, {:.2}, {:.1} deg), known to {:.2} m \
                                 and {:.1} deg: starting again from there",
                                pose.x_m,
                                pose.y_m,
                                pose.yaw_rad.to_degrees(),
                                sigma[0].max(sigma[1]),
                                sigma[2].to_degrees()
                            );
                        }
                        // The pose is where the robot was at its stamp: the next scan is
                        // predicted from the odometry there, and a gap's hold starts again.
                        let reading = odometry_at(&history, message.header.stamp_ns).await?;
                        localiser.restart_at(start, reading);
                        gap.told(Instant::now());
                    }
                    Err(why) => {
                        restarts_refused.inc();
                        tracing::warn!("initial pose refused: {why}");
                    }
                }
                continue;
            }
        };
        if let Some(rebuilt) = growth.as_mut().and_then(Growth::finished) {
            field = rebuilt.await?;
        }
        let odom_now = odometry_at(&history, scan.header.stamp_ns).await?;
        let mut gap_told = false;
        if odom_now.is_some() {
            if let Some((held, over)) = gap.closed(Instant::now()) {
                tracing::info!(
                    "odometry back: {held} scans held over {:.1} s, this one predicted by the \
                     motion since the last before them",
                    over.as_secs_f64()
                );
                localiser.after_gap();
                gap_told = true;
            }
        } else {
            let heard = lock(&history)?.newest().is_some();
            match gap.scan_without_odometry(heard, Instant::now()) {
                WithoutOdometry::Hold { first } => {
                    held.inc();
                    if first {
                        tracing::warn!(
                            "no odometry at the scans' stamps (the newest reading is older): \
                             holding the scans back until it returns (or {ODOMETRY_GAP_SCANS} \
                             have come over {} s), so that the next is predicted by all the \
                             motion since",
                            ODOMETRY_GAP_HOLD.as_secs_f64()
                        );
                    }
                    continue;
                }
                WithoutOdometry::GiveUp => {
                    tracing::warn!(
                        "no odometry for {ODOMETRY_GAP_SCANS} scans over {} s: where the \
                         robot went meanwhile is unknown, relocalising",
                        ODOMETRY_GAP_HOLD.as_secs_f64()
                    );
                    localiser.restart(Start::Unknown);
                }
                WithoutOdometry::Unpredicted => {}
            }
        }
        // A gap that held scans is a silence of the scans matched too: told once.
        let silent = silence.matched(scan.header.stamp_ns);
        if let Some(silent) = silent.filter(|_| !gap_told) {
            tracing::info!(
                "scans back after {:.1} s without any: the step of odometry across is driving no \
                 scan saw",
                silent.as_secs_f64()
            );
            localiser.after_gap();
        }
        if odom_now.is_none() {
            without_odometry.inc();
            unpredicted_in_a_row += 1;
            if unpredicted_in_a_row == UNPREDICTED_WARNING {
                tracing::warn!(
                    "{UNPREDICTED_WARNING} scans in a row without odometry: each is matched from \
                     the last pose, and where the scans cannot tell the robot's position (along \
                     a corridor) the pose stays behind (`eval localise-sim --no-odometry`: the \
                     office corridor is lost within 3 s)"
                );
            }
        } else {
            unpredicted_in_a_row = 0;
        }
        let points: Vec<[f64; 2]> = scan
            .points
            .iter()
            .filter(|p| p.x_m.is_finite() && p.y_m.is_finite())
            .map(|p| [f64::from(p.x_m), f64::from(p.y_m)])
            .collect();
        let t0 = Instant::now();
        let relocalising = localiser.is_relocalising();
        // Matching and searching run on a blocking thread; scans that arrive meanwhile wait in
        // the subscriber's queue.
        let (f, m) = (field.clone(), matcher.clone());
        let points_kept = growth.as_ref().map(|_| points.clone()).unwrap_or_default();
        let (back, update) = tokio::task::spawn_blocking(move || {
            let update = localiser.update(&f, &m, points, odom_now);
            (localiser, update)
        })
        .await?;
        localiser = back;
        // A search's time, or a match's; a scan that waits for the robot to move costs nothing.
        // A fix is taken on a search when it has no trial (`--relocalise-trial-scans 0`);
        // otherwise on a match.
        match &update.event {
            Some(Event::Searched(_)) => ctx.metrics.observe_stage("relocalise", t0),
            Some(Event::Relocalised(_)) if relocalising => {
                ctx.metrics.observe_stage("relocalise", t0)
            }
            _ if relocalising => {}
            _ => ctx.metrics.observe_stage("localise", t0),
        }
        if update.poor {
            poor.inc();
        }
        match &update.event {
            Some(Event::Lost {
                poor_scans,
                driven_m,
            }) => {
                tracing::warn!(
                    "{poor_scans} poor scans in a row over {driven_m:.2} m of odometry (lost \
                     after {} scans or {} m): lost, relocalising",
                    args.lost_after,
                    args.lost_after_m
                )
            }
            Some(Event::Searched(found)) => log_places(found),
            Some(Event::Unpinned(why)) => {
                unpinned.inc();
                let (off_m, how) = match why {
                    Unpinned::MovedAgainstOdometry { off_m } => (
                        off_m,
                        "the tracked pose moved that far from odometry's motion",
                    ),
                    Unpinned::FitFarBetter { off_m } => (
                        off_m,
                        "matches that far from odometry's prediction fitted far better",
                    ),
                };
                tracing::warn!(
                    "odometry and the scans disagree by {off_m:.2} m ({how}; the wheels \
                     slipped?): degraded until the scans pin the pose again"
                );
            }
            Some(Event::Relocalised(found)) => {
                relocalised.inc();
                tracing::info!(
                    "relocalised at ({:.2}, {:.2}, {:.1} deg), confidence {:.2}",
                    update.pose.x_m,
                    update.pose.y_m,
                    update.pose.yaw_rad.to_degrees(),
                    found.confidence
                );
            }
            Some(Event::Refused(found)) => {
                refused.inc();
                let best = found.best().map(|b| b.pose).unwrap_or(update.pose);
                tracing::warn!(
                    "relocalisation at ({:.2}, {:.2}, {:.1} deg), confidence {:.2}, refused: \
                     the scan after it did not match from it; searching again",
                    best.x_m,
                    best.y_m,
                    best.yaw_rad.to_degrees(),
                    found.confidence
                );
            }
            None => {}
        }
        // Offered once the pose is out (below): ray casting a 1081-beam scan takes about
        // 0.5 ms, which the pose need not wait for.
        let grow = (update.status == LocaliserStatus::Tracking && !update.poor)
            .then_some((update.pose, update.covariance));
        let Update {
            pose: estimate,
            quality,
            covariance,
            status,
            ..
        } = update;
        seq += 1;
        let published = out
            .put(&PoseEstimate {
                header: Header::new(
                    robot.as_str(),
                    "localise".to_string(),
                    seq,
                    scan.header.stamp_ns,
                ),
                frame: Frame::Map,
                pose: Pose2 {
                    yaw_rad: wrap(estimate.yaw_rad),
                    ..estimate
                },
                covariance,
                match_quality: quality.clamp(0.0, 1.0) as f32,
                status,
            })
            .await;
        match published {
            Ok(()) => {}
            Err(BusError::Encode(e)) => {
                unpublishable.inc();
                tracing::error!("pose estimate {seq} not published: {e}");
            }
            Err(e) => return Err(e.into()),
        }
        if let (Some(growth), Some((pose, covariance))) = (growth.as_mut(), grow) {
            growth.offer(scan.header.stamp_ns, pose, &covariance, &points_kept);
        }
    }
}

/// An initial pose known to more than this is no pose to track from: the whole map is
/// searched instead.
const MAX_SIGMA_M: f64 = 2.0;
const MAX_SIGMA_DEG: f64 = 45.0;

/// Whether a pose known to within `xy_m` and `yaw_rad` (one deviation) can be tracked from.
fn knowable(xy_m: f64, yaw_rad: f64) -> bool {
    (0.0..=MAX_SIGMA_M).contains(&xy_m) && (0.0..=MAX_SIGMA_DEG.to_radians()).contains(&yaw_rad)
}

/// A pose given as x,y,yaw_deg known to `sigma` given as xy_m,yaw_deg, each named by its
/// option.
fn given_pose(
    (pose, pose_option): (&[f64], &str),
    (sigma, sigma_option): (&[f64], &str),
) -> anyhow::Result<(Pose2, [f64; 3])> {
    let sigma = given_sigma(sigma, sigma_option)?;
    match pose {
        [x, y, yaw] if [x, y, yaw].iter().all(|v| v.is_finite()) => Ok((
            Pose2 {
                x_m: *x,
                y_m: *y,
                yaw_rad: wrap(yaw.to_radians()),
            },
            sigma,
        )),
        other => {
            anyhow::bail!("{pose_option} wants x,y,yaw_deg (three finite numbers), got {other:?}")
        }
    }
}

/// A pose's uncertainty given as xy_m,yaw_deg (`option` names it): x, y in metres and yaw in
/// radians. Wider than [`knowable`] is not knowing where the robot is.
fn given_sigma(sigma: &[f64], option: &str) -> anyhow::Result<[f64; 3]> {
    match sigma {
        [xy, yaw] if knowable(*xy, yaw.to_radians()) => Ok([*xy, *xy, yaw.to_radians()]),
        other => anyhow::bail!(
            "{option} wants xy_m,yaw_deg, at most {MAX_SIGMA_M} m and {MAX_SIGMA_DEG} deg \
             (wider: give no pose, and the whole map is searched), got {other:?}"
        ),
    }
}

/// `lidarfleet set-pose`.
#[derive(Debug, Clone, Args)]
pub struct SetPoseArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    /// Where the robot is, in its localiser's map frame: x,y,yaw_deg.
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        required = true
    )]
    pub pose: Vec<f64>,
    /// How well: xy_m,yaw_deg (one deviation); 0,0 takes the pose as exact.
    #[arg(long, value_delimiter = ',', default_value = "0.2,5")]
    pub sigma: Vec<f64>,
    /// How long to wait for the robot's localiser to be reachable, then for its next pose.
    #[arg(long, default_value_t = 10.0)]
    pub timeout_s: f64,
}

/// Tells a robot's localiser where the robot is (as RViz's "2D Pose Estimate" tells AMCL):
/// one [`InitialPose`] on `fleet/<robot>/pose/initial`, once the localiser subscribes to it;
/// then prints the first pose the localiser publishes for a scan taken after it (stamps are
/// the sensors' clocks, which are this host's unless a recording is played back with its
/// own).
pub async fn set_pose(args: SetPoseArgs) -> anyhow::Result<()> {
    use std::time::Duration;

    let robot: RobotId = args.node.member("localise").parse().context("--robot")?;
    let (pose, sigma) = given_pose((&args.pose, "--pose"), (&args.sigma, "--sigma"))?;
    anyhow::ensure!(
        args.timeout_s > 0.0 && args.timeout_s.is_finite(),
        "--timeout-s must be positive, got {}",
        args.timeout_s
    );
    let timeout = Duration::from_secs_f64(args.timeout_s);
    let session = lidarfleet_bus::open_session(&args.node.transport)
        .await
        .context("opening the Zenoh session")?;
    let metrics = lidarfleet_bus::Metrics::new("set-pose", robot.as_str());
    let out = Publisher::declare(&session, &topics::initial_pose(&robot), &metrics).await?;
    let mut poses = Subscriber::declare(&session, &topics::pose(&robot), &metrics).await?;
    let reached = tokio::time::timeout(timeout, async {
        while !out.has_subscribers().await {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await;
    anyhow::ensure!(
        reached.is_ok(),
        "no localiser subscribes to {} within {} s",
        out.key(),
        args.timeout_s
    );
    let now_ns = lidarfleet_bus::clock::now_ns();
    out.put(&InitialPose {
        header: Header::new(robot.as_str(), "set-pose".to_string(), 0, now_ns),
        frame: Frame::Map,
        pose,
        sigma,
    })
    .await?;
    println!(
        "told {robot}'s localiser: ({:.2}, {:.2}, {:.1} deg), known to {} m and {} deg",
        pose.x_m,
        pose.y_m,
        pose.yaw_rad.to_degrees(),
        sigma[0],
        sigma[2].to_degrees()
    );
    let after = async {
        loop {
            let p = poses.recv().await?.message;
            if p.header.stamp_ns >= now_ns {
                return Ok::<_, BusError>(p);
            }
        }
    };
    match tokio::time::timeout(timeout, after).await {
        Ok(received) => {
            let p = received?;
            println!(
                "its next pose: ({:.2}, {:.2}, {:.1} deg), {:?}, match quality {:.2}",
                p.pose.x_m,
                p.pose.y_m,
                p.pose.yaw_rad.to_degrees(),
                p.status,
                p.match_quality
            );
        }
        Err(_) => println!(
            "no pose from it for a scan taken since within {} s (is it receiving scans?)",
            args.timeout_s
        ),
    }
    if let Err(e) = session.close().await {
        tracing::warn!("closing the Zenoh session: {e}");
    }
    Ok(())
}

/// Where an initial pose on `pose/initial` says the localiser starts again, or why it cannot.
fn start_at(told: &InitialPose, map: &OccupancyMap) -> Result<Start, String> {
    let InitialPose {
        frame, pose, sigma, ..
    } = told;
    if *frame != Frame::Map {
        return Err(format!("in the {frame:?} frame, not the map's"));
    }
    if map.cell_of(pose.x_m, pose.y_m).is_none() {
        return Err(format!(
            "({:.2}, {:.2}) is outside the map",
            pose.x_m, pose.y_m
        ));
    }
    if !(knowable(sigma[0], sigma[2]) && knowable(sigma[1], sigma[2])) {
        return Err(format!(
            "known only to {:.2} m, {:.2} m and {:.1} deg: at most {MAX_SIGMA_M} m and \
             {MAX_SIGMA_DEG} deg can be tracked from",
            sigma[0],
            sigma[1],
            sigma[2].to_degrees()
        ));
    }
    Ok(Start::At {
        pose: Pose2 {
            yaw_rad: wrap(pose.yaw_rad),
            ..*pose
        },
        sigma: *sigma,
    })
}

/// `--extend-map`: the map grown by the scans the localiser tracks, its distance field rebuilt
/// on a blocking thread once [`MapExtension::rebuild_due`], at most one rebuild at a time. The
/// search over the whole map keeps to the reference map: a place the robot drew itself could
/// become a copy of another (on the Intel log, a wrong fix with the pyramid rebuilt too).
struct Growth {
    extension: MapExtension,
    walls: Walls,
    write_to: Option<PathBuf>,
    rebuilding: Option<tokio::task::JoinHandle<Arc<DistanceField>>>,
    added: Counter,
    rebuilds: Counter,
    unwritten: Counter,
    metrics: lidarfleet_bus::Metrics,
}

impl Growth {
    fn new(
        map: OccupancyMap,
        walls: Walls,
        write_to: Option<PathBuf>,
        metrics: &lidarfleet_bus::Metrics,
    ) -> Self {
        let counter = |name: &str, help: &str| {
            let c = Counter::default();
            metrics.register(name, help, c.clone());
            c
        };
        Self {
            extension: MapExtension::new(map, MapParams::default(), GrowthParams::default()),
            walls,
            write_to,
            rebuilding: None,
            added: counter(
                "lidarfleet_localise_map_scans_added",
                "Scans tracked to within 5 cm and 1 deg whose returns were added to the map's \
                 unknown cells (--extend-map)",
            ),
            rebuilds: counter(
                "lidarfleet_localise_map_rebuilds",
                "Distance fields rebuilt from the grown map (--extend-map)",
            ),
            unwritten: counter(
                "lidarfleet_localise_map_writes_failed",
                "Grown maps that could not be written to --write-extended-map",
            ),
            metrics: metrics.clone(),
        }
    }

    /// A scan tracked at `pose` with `covariance` (`points` in the robot frame, each a beam
    /// from the robot's origin): added if the pose is known well enough, and a rebuild started
    /// if one is due and none is running.
    fn offer(&mut self, stamp_ns: u64, pose: Pose2, covariance: &[f64; 9], points: &[[f64; 2]]) {
        let scan = PosedScan::from_points(stamp_ns as f64 * 1e-9, pose, points);
        if self.extension.offer(&scan, covariance) {
            self.added.inc();
        }
        if self.rebuilding.is_some() || !self.extension.rebuild_due() {
            return;
        }
        self.extension.rebuilt();
        let map = self.extension.map();
        let (walls, write_to) = (self.walls, self.write_to.clone());
        let (rebuilds, unwritten, metrics) = (
            self.rebuilds.clone(),
            self.unwritten.clone(),
            self.metrics.clone(),
        );
        self.rebuilding = Some(tokio::task::spawn_blocking(move || {
            let started = Instant::now();
            let field = DistanceField::with_walls(&map, 1.0, walls);
            metrics.observe_stage("map_rebuild", started);
            rebuilds.inc();
            if let Some(path) = write_to {
                if let Err(e) = map.save(&path) {
                    unwritten.inc();
                    tracing::warn!("the grown map was not written: {e}");
                }
            }
            Arc::new(field)
        }));
    }

    /// The rebuild that has finished, if one has.
    fn finished(&mut self) -> Option<tokio::task::JoinHandle<Arc<DistanceField>>> {
        self.rebuilding.take_if(|handle| handle.is_finished())
    }
}

/// The places a search found, for debugging.
fn log_places(found: &Relocalisation) {
    tracing::debug!(
        confidence = found.confidence,
        "places: {}",
        found
            .places
            .iter()
            .take(4)
            .map(|p| format!(
                "({:.2}, {:.2}, {:.0} deg) ll {:.1} p {:.2} score {:.2}",
                p.alignment.pose.x_m,
                p.alignment.pose.y_m,
                p.alignment.pose.yaw_rad.to_degrees(),
                p.log_likelihood,
                p.posterior,
                p.alignment.score
            ))
            .collect::<Vec<_>>()
            .join("; ")
    );
}

/// What the check of the wheels against the IMU counts.
struct WheelMetrics {
    slips: Counter,
    imu_dropped: Counter,
}

impl WheelMetrics {
    fn register(ctx: &NodeContext) -> Self {
        let slips = Counter::default();
        ctx.metrics.register(
            "lidarfleet_localise_wheel_slips",
            "Times the wheels' odometry disagreed with the IMU beyond their noise (spinning, \
             losing the floor, the robot pushed): the pose was carried by the IMU meanwhile",
            slips.clone(),
        );
        let imu_dropped = Counter::default();
        ctx.metrics.register(
            "lidarfleet_localise_imu_dropped",
            "IMU readings dropped by the check of the wheels: not newer than one already \
             received",
            imu_dropped.clone(),
        );
        Self { slips, imu_dropped }
    }
}

/// Keeps `history` up to date with the odometry stream, checked against the IMU's where there
/// is one (`wheels::WheelCheck`).
async fn follow_odometry(
    mut odometry: Subscriber<WheelOdometry>,
    mut imu: Option<Subscriber<Imu>>,
    wheel_check: WheelCheckParams,
    history: Arc<Mutex<OdometryHistory>>,
    reorders: Counter,
    metrics: WheelMetrics,
) -> anyhow::Result<()> {
    let mut check = WheelCheck::new(wheel_check);
    loop {
        let o = tokio::select! {
            received = odometry.recv() => received?.message,
            received = async { imu.as_mut().expect("polled only with an IMU").recv().await },
                if imu.is_some() =>
            {
                let i = received?.message;
                if !check.imu(i.header.stamp_ns, i.linear_acceleration_mps2, i.angular_velocity_radps) {
                    metrics.imu_dropped.inc();
                }
                continue;
            }
        };
        let wheels = Pose2 {
            x_m: o.x_m,
            y_m: o.y_m,
            yaw_rad: o.yaw_rad,
        };
        let Some(checked) = check.odometry(o.header.stamp_ns, wheels, o.linear_mps) else {
            reorders.inc();
            continue;
        };
        tell_slip(checked.news, &metrics);
        if !lock(&history)?.push(o.header.stamp_ns, checked.pose) {
            reorders.inc();
        }
    }
}

/// Logs what the check of the wheels found, and counts the slips.
fn tell_slip(news: SlipNews, metrics: &WheelMetrics) {
    let said = |s: &SlipSummary| {
        format!(
            "over {:.1} s the wheels said {:.2} m and {:.1} deg, the IMU {:.2} m and {:.1} deg",
            s.lasted_s,
            s.wheels_m,
            s.wheels_rad.to_degrees(),
            s.taken_m,
            s.taken_rad.to_degrees()
        )
    };
    match news {
        SlipNews::None => {}
        SlipNews::Began => {
            metrics.slips.inc();
            tracing::warn!(
                "the wheels disagree with the IMU (slipping, or the robot pushed): the IMU \
                 carries the pose"
            );
        }
        SlipNews::Ended(s) => {
            tracing::info!("the wheels agree with the IMU again: {}", said(&s));
        }
        SlipNews::GaveUp(s) => tracing::warn!(
            "the wheels still disagree with the IMU after {:.1} s, further or longer than the \
             IMU alone is trusted: the wheels' account is taken for all of it ({})",
            s.lasted_s,
            said(&s)
        ),
    }
}

/// Scans without odometry in a row (a second at 40 Hz) before the localiser warns of it.
const UNPREDICTED_WARNING: u32 = 40;

/// The scans of a robot whose odometry has been heard, but which has none at their stamps: a
/// gap in its stream (a link cut, a stalled publisher), or odometry gone for good.
///
/// Matched without odometry, such a scan is predicted from the last pose, however far the
/// robot drove meanwhile, and the step of the next scan with odometry starts from none: the
/// motion through the gap is lost. A robot localised on the base station, cut off for 10 s
/// while driving along the office corridor, was then published as tracking 11 m behind where
/// it was, the corridor fitting its scans there as well (the Compose test). Held back instead,
/// the gap's scans leave the last scan's odometry reading in place, so the first scan after
/// it is predicted by odometry's whole motion since: a long step, matched across its drift.
/// Odometry is a running total, and loses nothing by readings that never arrived.
///
/// Scans are held until they have kept coming without odometry for [`ODOMETRY_GAP_HOLD`] and
/// [`ODOMETRY_GAP_SCANS`]; then odometry is taken to be gone, where the robot went is unknown,
/// and the localiser relocalises. Both, because scans stop with odometry when the whole link
/// is cut (a CI run held 10 scans over 10.8 s), and come back in a burst of those queued
/// (58 held in 0.1 s).
#[derive(Debug, Default)]
struct OdometryGap {
    /// When the first scan of the gap was held, and how many have been.
    since: Option<(Instant, u64)>,
    given_up: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum WithoutOdometry {
    /// Not matched: the next scan with odometry carries the motion through the gap. `first` of
    /// this gap.
    Hold { first: bool },
    /// [`ODOMETRY_GAP_SCANS`] held over [`ODOMETRY_GAP_HOLD`] already: relocalise, then
    /// match without odometry.
    GiveUp,
    /// Matched from the last pose (a robot without odometry, or one that gave up on it).
    Unpredicted,
}

impl OdometryGap {
    /// A scan at `now` had odometry at its stamp: the scans held before it and for how long,
    /// if any were.
    fn closed(&mut self, now: Instant) -> Option<(u64, std::time::Duration)> {
        let held = self
            .since
            .map(|(since, held)| (held, now.duration_since(since)));
        *self = Self::default();
        held
    }

    /// An operator said where the robot is at `now`: what is known of it starts there, so a
    /// gap being held is held again, from the start, and given up on only
    /// [`ODOMETRY_GAP_HOLD`] and [`ODOMETRY_GAP_SCANS`] later (before, the next scan could
    /// give up at once and relocalise, dropping the pose just given).
    fn told(&mut self, now: Instant) {
        if let Some(since) = self.since.as_mut() {
            *since = (now, 0);
        }
    }

    /// A scan arrived at `now` with no odometry at its stamp; `heard`: whether the robot's
    /// odometry was ever received.
    fn scan_without_odometry(&mut self, heard: bool, now: Instant) -> WithoutOdometry {
        if !heard || self.given_up {
            return WithoutOdometry::Unpredicted;
        }
        let (since, held) = self.since.get_or_insert((now, 0));
        if now.duration_since(*since) < ODOMETRY_GAP_HOLD || *held < ODOMETRY_GAP_SCANS {
            *held += 1;
            WithoutOdometry::Hold { first: *held == 1 }
        } else {
            self.given_up = true;
            WithoutOdometry::GiveUp
        }
    }
}

/// Scans more than this apart (by their stamps) had a silence between them: a cut link, a
/// stalled sensor ([`ScanSilence`]).
const SCAN_SILENCE: std::time::Duration = std::time::Duration::from_secs(1);

/// The stamp of the newest scan matched, to tell a silence in the scans that no gap in odometry
/// showed: when a link is cut, scans and odometry stop together, and where odometry comes back
/// first no scan is held ([`OdometryGap`]). The step across such a silence is driving no scan
/// saw, as a gap's is (`Localiser::after_gap`): in the Compose test, the first scan back after
/// r2's 10 s cut did not match, its 4.1 m step counted as driven on odometry alone, and r2 was
/// said lost at once and searched for, 15 s in the office corridor.
#[derive(Debug, Default)]
struct ScanSilence {
    newest_ns: Option<u64>,
}

impl ScanSilence {
    /// A scan stamped `stamp_ns` is to be matched: how long the scans were silent before it,
    /// if longer than [`SCAN_SILENCE`]. (A scan older than the newest changes nothing.)
    fn matched(&mut self, stamp_ns: u64) -> Option<std::time::Duration> {
        let newest = self.newest_ns.unwrap_or(stamp_ns);
        self.newest_ns = Some(newest.max(stamp_ns));
        let silent = std::time::Duration::from_nanos(stamp_ns.saturating_sub(newest));
        (silent > SCAN_SILENCE).then_some(silent)
    }
}

/// How long scans are held back for odometry that has a gap ([`OdometryGap`]): longer than the
/// robot's link takes to come back through the router (within 5 s, docs/BENCHMARKS.md), as
/// its odometry and scans reconnect separately.
const ODOMETRY_GAP_HOLD: std::time::Duration = std::time::Duration::from_secs(5);

/// And how many scans at least ([`OdometryGap`]): a second and a quarter at 40 Hz.
const ODOMETRY_GAP_SCANS: u64 = 50;

/// How long a scan waits for odometry that is late, not missing.
const ODOMETRY_WAIT: std::time::Duration = std::time::Duration::from_millis(50);

/// The odometry at `stamp_ns`, waiting up to [`ODOMETRY_WAIT`] for it while the stream is alive
/// but not there yet. A step's odometry comes just after its scan; after a stall (the simulator
/// skipping measurements to catch up, a loaded machine) the newest reading can be older than
/// the history extrapolates, and a scan taken without its step loses the motion along a
/// corridor, which the scan cannot see (a CI run here: 0.8 m behind within 50 scans, then lost).
async fn odometry_at(
    history: &Mutex<OdometryHistory>,
    stamp_ns: u64,
) -> anyhow::Result<Option<Pose2>> {
    let started = Instant::now();
    loop {
        let (pose, late) = {
            let history = lock(history)?;
            let pose = history.at(stamp_ns);
            // Late: nothing yet at or after this stamp, and a reading within the last second.
            let late = history.newest().is_some_and(|(newest, _)| {
                newest < stamp_ns
                    && lidarfleet_bus::clock::now_ns().saturating_sub(newest) < 1_000_000_000
            });
            (pose, late)
        };
        if pose.is_some() || !late || started.elapsed() >= ODOMETRY_WAIT {
            return Ok(pose);
        }
        tokio::time::sleep(std::time::Duration::from_millis(1)).await;
    }
}

fn lock(
    history: &Mutex<OdometryHistory>,
) -> anyhow::Result<std::sync::MutexGuard<'_, OdometryHistory>> {
    history
        .lock()
        .map_err(|_| anyhow::anyhow!("the odometry history's lock is poisoned"))
}

/// Odometry kept for matching scans to: longer than any scan waits in its queue. A search
/// can take seconds (a debug build on a loaded machine), and the scans queued meanwhile are
/// handled after it: with 5 s kept, under such load 40 scans in a row found no odometry at
/// their stamps, and each was searched for alone, so no window ever grew. A minute at 50 Hz is
/// 3000 readings.
const ODOMETRY_SPAN_NS: u64 = 60_000_000_000;

#[cfg(test)]
mod tests {
    use super::*;

    fn told(frame: Frame, x_m: f64, sigma: [f64; 3]) -> InitialPose {
        InitialPose {
            header: Header::new("r1", "test".to_string(), 1, 1),
            frame,
            pose: Pose2 {
                x_m,
                y_m: 1.0,
                yaw_rad: 7.0,
            },
            sigma,
        }
    }

    #[test]
    fn an_imu_mount_is_three_finite_angles() {
        let mount = imu_mount(&[180.0, 0.0, -90.0]).unwrap();
        assert_eq!(
            mount,
            [std::f64::consts::PI, 0.0, -std::f64::consts::FRAC_PI_2]
        );
        for bad in [
            &[0.0, 90.0][..],
            &[0.0, 0.0, f64::NAN],
            &[1.0, 2.0, 3.0, 4.0],
        ] {
            let error = imu_mount(bad).unwrap_err().to_string();
            assert!(error.contains("--imu-mount-deg"), "{error}");
        }
    }

    #[test]
    fn a_silence_of_over_a_second_between_scans_is_told_once() {
        let ms = |ms: u64| ms * 1_000_000;
        let mut silence = ScanSilence::default();
        for k in 0..40 {
            assert_eq!(silence.matched(ms(25 * k)), None, "{k}");
        }
        // The scans skipped while a search ran are no silence; a cut link's 10 s are.
        assert_eq!(silence.matched(ms(975 + 900)), None);
        assert_eq!(
            silence.matched(ms(1_875 + 10_000)),
            Some(std::time::Duration::from_secs(10))
        );
        assert_eq!(silence.matched(ms(11_900)), None);
        // One older than the newest (out of order) neither counts nor moves the newest back.
        assert_eq!(silence.matched(ms(5_000)), None);
        assert_eq!(silence.matched(ms(11_925)), None);
    }

    #[test]
    fn scans_in_a_gap_of_odometry_are_held_until_it_returns_or_50_have_come_over_5_s() {
        use std::time::Duration;
        use WithoutOdometry::*;

        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut gap = OdometryGap::default();
        // A robot whose odometry was never heard is matched without it, as before.
        assert_eq!(gap.scan_without_odometry(false, at(0)), Unpredicted);
        assert_eq!(gap.closed(at(0)), None, "nothing held");
        // A gap: held, then closed by a scan with odometry.
        assert_eq!(gap.scan_without_odometry(true, at(0)), Hold { first: true });
        assert_eq!(
            gap.scan_without_odometry(true, at(4_900)),
            Hold { first: false }
        );
        assert_eq!(gap.closed(at(5_000)), Some((2, Duration::from_secs(5))));
        // A link cut: a scan, none for 10 s, then a few; still held.
        for ms in [6_000, 16_000, 16_025, 16_050] {
            let held = gap.scan_without_odometry(true, at(ms));
            assert_eq!(held, Hold { first: ms == 6_000 }, "{ms}");
        }
        assert_eq!(
            gap.closed(at(16_100)),
            Some((4, Duration::from_millis(10_100)))
        );
        // Odometry gone: 50 scans held over 5 s, then given up on, then matched without
        // odometry until it returns.
        for k in 0..50 {
            let held = gap.scan_without_odometry(true, at(20_000 + 100 * k));
            assert_eq!(held, Hold { first: k == 0 }, "{k}");
        }
        // An operator's pose, 50 ms before the gap would be given up on: a hold starts again
        // from there, for 5 s and 50 scans.
        gap.told(at(24_950));
        for k in 0..50 {
            let held = gap.scan_without_odometry(true, at(25_000 + 100 * k));
            assert_eq!(held, Hold { first: k == 0 }, "{k}");
        }
        assert_eq!(gap.scan_without_odometry(true, at(30_000)), GiveUp);
        assert_eq!(gap.scan_without_odometry(true, at(30_025)), Unpredicted);
        assert_eq!(gap.closed(at(30_950)), Some((50, Duration::from_secs(6))));
        assert_eq!(
            gap.scan_without_odometry(true, at(13_000)),
            Hold { first: true },
            "a new gap is held again"
        );
    }

    #[test]
    fn an_initial_pose_is_taken_only_in_the_map_frame_on_the_map_and_known_well_enough() {
        // 4 x 4 m from (0, 0).
        let map = OccupancyMap::new_free(80, 80, 0.05, 0.0, 0.0);
        let sigma = [0.2, 0.2, 5f64.to_radians()];
        let start = start_at(&told(Frame::Map, 2.0, sigma), &map).unwrap();
        let Start::At { pose, sigma: taken } = start else {
            panic!("{start:?}")
        };
        assert_eq!((pose.x_m, pose.y_m, taken), (2.0, 1.0, sigma));
        assert!((pose.yaw_rad - (7.0 - std::f64::consts::TAU)).abs() < 1e-12);
        for (bad, named) in [
            (told(Frame::Odom, 2.0, sigma), "frame"),
            (told(Frame::Map, 5.0, sigma), "outside the map"),
            (told(Frame::Map, 2.0, [3.0, 0.2, 0.1]), "known only to"),
            (told(Frame::Map, 2.0, [0.2, 0.2, 1.0]), "known only to"),
        ] {
            let why = start_at(&bad, &map).unwrap_err();
            assert!(why.contains(named), "{why}");
        }
    }
}
