//! `lidarfleet localise`: the robot's pose in a ROS map from its projected scans (issue 6, first
//! version: tracking from a given initial pose; global relocalisation is still to come).
//!
//! Each projected scan (`lidar/<sensor>/projected`: the push-broom's obstacles on the floor
//! plane, or a level LiDAR's returns) is matched to the map by point-to-line ICP on its distance
//! field (`lidarfleet_localise`), from the pose predicted by wheel odometry since the last scan.
//! A match is accepted when at least `--min-score` of the scan's points lie on the map's walls
//! and it moves the pose no further from the prediction than `--max-jump-m` and
//! `--max-turn-deg`; otherwise, and for scans with too few points, the prediction stands (the pose never jumps to
//! one the score does not support) and `match_quality` says so; after `--lost-after` poor scans
//! in a row the status is `Lost`. Published on `pose` at scan rate.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use lidarfleet_bus::{Publisher, Subscriber};
use lidarfleet_formats::rosmap::OccupancyMap;
use lidarfleet_localise::field::DistanceField;
use lidarfleet_proto::localisation::{LocaliserStatus, Pose2, PoseEstimate};
use lidarfleet_proto::{topics, Frame, Header, RobotId};
use prometheus_client::metrics::counter::Counter;

use crate::node::{NodeArgs, NodeContext};

#[derive(Debug, Clone, Args)]
pub struct LocaliseArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    /// The ROS map_server map (YAML naming a PGM or PNG).
    #[arg(long)]
    pub map: PathBuf,
    /// The LiDAR whose projected scans are matched.
    #[arg(long, default_value = "front")]
    pub sensor: String,
    /// Where the robot starts, in the map frame: x,y,yaw_deg.
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub initial_pose: Vec<f64>,
    /// Fraction of a scan's points that must lie on walls for a match to be accepted.
    #[arg(long, default_value_t = 0.5)]
    pub min_score: f64,
    /// How far a match may move the pose from the odometry's prediction, between two scans.
    #[arg(long, default_value_t = 0.3)]
    pub max_jump_m: f64,
    #[arg(long, default_value_t = 10.0)]
    pub max_turn_deg: f64,
    /// Scans with fewer points only predict.
    #[arg(long, default_value_t = 20)]
    pub min_points: usize,
    /// Poor scans in a row before the status is `Lost`.
    #[arg(long, default_value_t = 40)]
    pub lost_after: u32,
}

fn compose(a: Pose2, b: Pose2) -> Pose2 {
    let (s, c) = a.yaw_rad.sin_cos();
    Pose2 {
        x_m: a.x_m + c * b.x_m - s * b.y_m,
        y_m: a.y_m + s * b.x_m + c * b.y_m,
        yaw_rad: a.yaw_rad + b.yaw_rad,
    }
}

/// `b` in `a`'s frame.
fn between(a: Pose2, b: Pose2) -> Pose2 {
    let (s, c) = a.yaw_rad.sin_cos();
    let (dx, dy) = (b.x_m - a.x_m, b.y_m - a.y_m);
    Pose2 {
        x_m: c * dx + s * dy,
        y_m: -s * dx + c * dy,
        yaw_rad: b.yaw_rad - a.yaw_rad,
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
    let started = Instant::now();
    let field = DistanceField::new(&map, 1.0);
    tracing::info!(
        "map {}: {} x {} cells at {} m, distance field in {:.0} ms",
        args.map.display(),
        map.width,
        map.height,
        map.resolution_m,
        started.elapsed().as_secs_f64() * 1e3
    );
    let mut pose = match args.initial_pose.as_slice() {
        [] => None,
        [x, y, yaw] if [x, y, yaw].iter().all(|v| v.is_finite()) => Some(Pose2 {
            x_m: *x,
            y_m: *y,
            yaw_rad: yaw.to_radians(),
        }),
        other => {
            anyhow::bail!("--initial-pose wants x,y,yaw_deg (three finite numbers), got {other:?}")
        }
    };
    let mut scans = Subscriber::declare(
        &ctx.session,
        &topics::projected(&robot, &args.sensor),
        &ctx.metrics,
    )
    .await?;
    let mut odometry =
        Subscriber::declare(&ctx.session, &topics::odometry(&robot), &ctx.metrics).await?;
    let out = Publisher::declare(&ctx.session, &topics::pose(&robot), &ctx.metrics).await?;
    let poor: Counter = Counter::default();
    ctx.metrics.register(
        "lidarfleet_localise_poor_matches",
        "Scans whose match was not accepted (too few points or too low a score)",
        poor.clone(),
    );
    let (mut odom_now, mut odom_at_last_scan): (Option<Pose2>, Option<Pose2>) = (None, None);
    let (mut poor_in_a_row, mut seq) = (0u32, 0u64);
    loop {
        tokio::select! {
            received = odometry.recv() => {
                let o = received?.message;
                odom_now = Some(Pose2 { x_m: o.x_m, y_m: o.y_m, yaw_rad: o.yaw_rad });
            }
            received = scans.recv() => {
                let scan = received?.message;
                let Some(current) = pose else {
                    // No initial pose and no global relocalisation yet: say so.
                    seq += 1;
                    out.put(&PoseEstimate {
                        header: Header::new(robot.as_str(), "localise".to_string(), seq, scan.header.stamp_ns),
                        frame: Frame::Map,
                        pose: Pose2 { x_m: 0.0, y_m: 0.0, yaw_rad: 0.0 },
                        covariance: [1e6, 0.0, 0.0, 0.0, 1e6, 0.0, 0.0, 0.0, 1e3],
                        match_quality: 0.0,
                        status: LocaliserStatus::Initialising,
                    }).await?;
                    continue;
                };
                // Predict by the odometry since the last scan.
                let predicted = match (odom_at_last_scan, odom_now) {
                    (Some(before), Some(now)) => compose(current, between(before, now)),
                    _ => current,
                };
                odom_at_last_scan = odom_now;
                let points: Vec<[f64; 2]> = scan
                    .points
                    .iter()
                    .filter(|p| p.x_m.is_finite() && p.y_m.is_finite())
                    .map(|p| [f64::from(p.x_m), f64::from(p.y_m)])
                    .collect();
                let t0 = Instant::now();
                let (estimate, quality, covariance) = if points.len() >= args.min_points {
                    let a = crate::localise_cli::align_coarse_to_fine(&field, &points, predicted);
                    ctx.metrics.observe_stage("localise", t0);
                    // Tracking: a match that lands far from the prediction is a wrong minimum
                    // (an obstacle the map does not have, a corridor that looks alike along its
                    // length), not a correction odometry could need between two scans.
                    let jump = (a.pose.x_m - predicted.x_m).hypot(a.pose.y_m - predicted.y_m);
                    let turn = (a.pose.yaw_rad - predicted.yaw_rad + std::f64::consts::PI)
                        .rem_euclid(std::f64::consts::TAU)
                        - std::f64::consts::PI;
                    if a.score >= args.min_score
                        && jump <= args.max_jump_m
                        && turn.abs() <= args.max_turn_deg.to_radians()
                        && a.covariance.iter().all(|v| v.is_finite())
                    {
                        (a.pose, a.score, a.covariance)
                    } else {
                        (predicted, a.score, [0.05, 0.0, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 0.01])
                    }
                } else {
                    (predicted, 0.0, [0.05, 0.0, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 0.01])
                };
                if quality < args.min_score {
                    poor.inc();
                    poor_in_a_row += 1;
                } else {
                    poor_in_a_row = 0;
                }
                pose = Some(estimate);
                seq += 1;
                out.put(&PoseEstimate {
                    header: Header::new(robot.as_str(), "localise".to_string(), seq, scan.header.stamp_ns),
                    frame: Frame::Map,
                    pose: Pose2 {
                        yaw_rad: (estimate.yaw_rad + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI,
                        ..estimate
                    },
                    covariance,
                    match_quality: quality.clamp(0.0, 1.0) as f32,
                    status: if poor_in_a_row >= args.lost_after { LocaliserStatus::Lost } else { LocaliserStatus::Tracking },
                }).await?;
            }
        }
    }
}
