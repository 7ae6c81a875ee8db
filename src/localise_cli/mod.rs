//! `lidarfleet map build` and `lidarfleet eval localise[-sim]`: reference maps from scan logs
//! with poses, and the localiser measured on real laser data (CARMEN logs) and in the
//! simulator.
//!
//! - [`each_scan`]: each localised scan on its own, from a perturbed pose or (`--global`) from
//!   none; [`relations`] and [`peer`] add Kuemmerle et al.'s relations and Open3D's figures;
//! - [`track`]: the scans driven in order through the service's own tracking (`--track`);
//! - [`sim`]: the simulated drive against ground truth (`eval localise-sim`), and [`kidnap`]:
//!   the same drive through the service's own localiser, carried off now and then;
//! - [`growing`]: `--extend-map` for all three.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::{Args, Subcommand, ValueEnum};
use lidarfleet_formats::carmen::{self, Record};
use lidarfleet_localise::field::DistanceField;
use lidarfleet_localise::global::Links;
use lidarfleet_localise::icp::{IcpParams, Kernel, COVARIANCE_INFLATION};
use lidarfleet_localise::localiser::LocaliserParams;
use lidarfleet_localise::mapping::{build, MapParams, PosedScan};
use lidarfleet_localise::scan_match::match_scans;
use lidarfleet_proto::localisation::wrap_angle as wrap;
use lidarfleet_proto::localisation::Pose2;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

use crate::nodes::localise::covariance_inflation;

mod each_scan;
mod episodes;
mod growing;
mod kidnap;
mod peer;
mod relations;
mod sim;
mod track;

pub use sim::eval_localise_sim;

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
    /// Also drive the `localise` service's own localiser (its defaults) from no pose, and
    /// carry it off every this many metres after each fix: its pose is put `--kidnap-m` and
    /// `--kidnap-deg` from the truth, and it must say it is lost and find the robot again.
    /// Reports how soon it said so, how far the robot drove before it was found, and whether
    /// any pose it published as tracking was wrong (0: not driven). Its map is the fixed one,
    /// with or without `--extend-map`.
    #[arg(long, default_value_t = 0.0)]
    pub kidnap_every_m: f64,
    /// How far the robot is carried.
    #[arg(long, default_value_t = 2.0)]
    pub kidnap_m: f64,
    /// How far the robot is turned as it is carried (to one side, then the other).
    #[arg(long, default_value_t = 30.0)]
    pub kidnap_deg: f64,
    /// With `--kidnap-every-m`: how many scans a fix is on trial, as the service's
    /// `--relocalise-trial-scans` (0: taken at once).
    #[arg(long, default_value_t = LocaliserParams::default().trial_scans)]
    pub trial_scans: u32,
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
    /// Every this many metres after the last gap, give the tracker neither scans nor odometry for
    /// `--odometry-gap-s` (a cut link: the `localise` service holds such a gap's scans back),
    /// so that the next scan is predicted by odometry's whole motion through the gap; reports
    /// how far off the poses after each gap are (0: no gaps). The tracker alone: the other
    /// drives here hear everything.
    #[arg(long, default_value_t = 0.0)]
    pub odometry_gap_every_m: f64,
    /// How long each gap is (16 s: the Compose test's 10 s cut and the 6 s its link takes to
    /// come back).
    #[arg(long, default_value_t = 16.0)]
    pub odometry_gap_s: f64,
    /// Every this many metres after the last slip, the simulated wheels slip for
    /// `--wheel-slip-s`: odometry goes `--wheel-slip-m` further forward and turns
    /// `--wheel-slip-deg` further than the robot does, while the scans and the IMU go on as
    /// ever; reports how far off the poses from each slip on are, and whether their covariance
    /// says so (0: no slips).
    #[arg(long, default_value_t = 0.0)]
    pub wheel_slip_every_m: f64,
    /// How long each slip lasts.
    #[arg(long, default_value_t = 2.0)]
    pub wheel_slip_s: f64,
    /// How much further forward odometry says the robot went over a slip than it did
    /// (negative: less far, wheels that lose the floor over a bump).
    #[arg(long, default_value_t = 0.5, allow_hyphen_values = true)]
    pub wheel_slip_m: f64,
    /// How much further odometry says the robot turned over a slip (one wheel spinning more
    /// than the other); negative: to the right.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub wheel_slip_deg: f64,
    /// Every this many metres after the last push, someone pushes the simulated robot
    /// `--push-m` further along its heading than its wheels take it, over `--push-s`
    /// (speeding it up, then slowing it down): the wheels do not feel it, the IMU does;
    /// reports the poses from each push on, as for slips (0: no pushes).
    #[arg(long, default_value_t = 0.0)]
    pub push_every_m: f64,
    /// How far each push moves the robot (negative: backwards).
    #[arg(long, default_value_t = 0.4, allow_hyphen_values = true)]
    pub push_m: f64,
    /// How long each push lasts.
    #[arg(long, default_value_t = 1.0)]
    pub push_s: f64,
    /// Drive as robot N of the fleet (the sim service's `--fleet-index`): robots share a route
    /// from different starts, so in the built-in office 1 is the Compose test's r2, which starts
    /// at the corridor's east end heading west.
    #[arg(long, default_value_t = 0)]
    pub fleet_index: usize,
    /// Leave the world's people out: how much of the error they cause (in the built-in office,
    /// one walking past a door beside the robot once dragged the pose 0.5 m).
    #[arg(long)]
    pub no_people: bool,
    /// Predict from the wheels as they are, not checked against the IMU (the `localise`
    /// service's `--no-imu`): what a robot without an IMU gets where its wheels slip.
    #[arg(long)]
    pub no_imu: bool,
    /// The simulated accelerometer's bias, x,y,z in m/s² (none by default; a MEMS part's is
    /// a few hundredths), for the check of the wheels to learn.
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        default_value = "0,0,0"
    )]
    pub imu_accel_bias_mps2: Vec<f64>,
    /// After the table, the figures as one JSON object on the last line.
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
    /// Match without the map's wall directions: where a scan sees walls in the map's unknown
    /// cells, their directions are by default held to those the map's walls run in (if they
    /// keep to a few), which says the heading where nothing in the map can. Per-scan
    /// localisation only (not `--global` or `--track`).
    #[arg(long)]
    pub no_wall_directions: bool,
    /// Match a return to a wall whichever side of it the beam strikes: by default a wall is
    /// matched only from the side the map saw it from (a wall between a corridor the map's
    /// scans drove and a room they never entered is known from the corridor). Per scan and
    /// with `--track`; the search over the whole map matches both sides always.
    #[arg(long)]
    pub two_sided_walls: bool,
    /// Weigh how far a scan's walls turn from the map's wall directions by Huber's kernel
    /// throughout: by default by Huber's only until ICP settles, then by Geman-McClure's, under
    /// which a wall turned a few degrees further than the others hardly pulls. Per scan and
    /// with `--track`; the search over the whole map weighs by Huber's always.
    #[arg(long)]
    pub huber_wall_turns: bool,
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
    /// With `--global`: how many scans are relocalised together at most (the localised one
    /// and those localised just before it; 1: each scan alone), as the localise service's
    /// `--relocalise-window`. Unless told, 20 with `--global`, as suits a level scanner with
    /// matched links (`LEVEL_SCANNER_WINDOW`), and the service's default with `--track`.
    #[arg(long)]
    pub window: Option<usize>,
    /// With `--global`: fewest scans in the window for a fix, as the service's
    /// `--relocalise-min-scans` (its default, or `--window` if that is fewer).
    #[arg(long)]
    pub min_scans: Option<usize>,
    /// How the relocalisation window's scans are placed relative to one another (the localise
    /// service's `--relocalise-links`). With `--global`, `matched` unless told: the CARMEN
    /// logs' scanners are level, and the Intel log's odometry errs by degrees between its
    /// scans. With `--track`, the service's default, `odometry` (matched, one of the three
    /// relocalisations of the Intel log's half split was taken wrong).
    #[arg(long)]
    pub links: Option<Links>,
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
    /// With `--track`: scans the tracker must accept from a confirmed fix before it is taken,
    /// as the service's `--relocalise-trial-scans` (0: taken at once).
    #[arg(long, default_value_t = LocaliserParams::default().trial_scans)]
    pub trial_scans: u32,
    /// Also run Open3D's point-to-point ICP on the same map, scans and starting poses
    /// (`tests/reference/localise_peer.py`; `LIDARFLEET_BENCH_PEERS=1 bash scripts/setup.sh`).
    #[arg(long)]
    pub peer: bool,
    /// The Python with open3d (default: the project's reference environment).
    #[arg(long, env = "LIDARFLEET_PYTHON")]
    pub python: Option<PathBuf>,
}

/// The relocalisation window `--global` uses unless told: for a level scanner whose scans are
/// matched to each other, a window that grows to 20 scans while a fix may come from 6 finds
/// more places (the Intel log's half split: 92.3 % against 84.6 % with 6). The service does the
/// same with `--relocalise-links matched --relocalise-window 20`; its own default, 6, suits the
/// push-broom ([`LocaliserParams::relocalise_min_scans`]).
const LEVEL_SCANNER_WINDOW: usize = 20;

impl EvalLocaliseArgs {
    /// `--links`, or its default for `--global` or `--track`.
    fn links(&self) -> Links {
        self.links.unwrap_or(if self.track {
            LocaliserParams::default().relocalise_links
        } else {
            Links::Matched
        })
    }

    /// `--window`, or its default for `--global` or `--track`.
    fn window(&self) -> usize {
        self.window.unwrap_or(if self.track {
            LocaliserParams::default().relocalise_window
        } else {
            LEVEL_SCANNER_WINDOW
        })
    }

    /// `--min-scans`, or the service's default (at most `--window`).
    fn min_scans(&self) -> usize {
        self.min_scans.unwrap_or(
            LocaliserParams::default()
                .relocalise_min_scans
                .min(self.window()),
        )
    }

    /// `icp` as `--two-sided-walls` and `--huber-wall-turns` say to match.
    fn matching(&self, icp: IcpParams) -> IcpParams {
        IcpParams {
            one_sided_walls: !self.two_sided_walls,
            orientation_kernel: if self.huber_wall_turns {
                Kernel::Huber
            } else {
                icp.orientation_kernel
            },
            ..icp
        }
    }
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
    anyhow::ensure!(args.window() >= 1, "--window must be at least 1");
    anyhow::ensure!(
        (1..=args.window()).contains(&args.min_scans()),
        "--min-scans must be from 1 to --window ({}), got {}",
        args.window(),
        args.min_scans()
    );
    anyhow::ensure!(
        !(args.extend_map && args.global && !args.track),
        "--extend-map grows the map with the scans localised from their starting poses or \
         tracked (--track); with --global, and no --track, each scan is searched for alone"
    );
    let log = Log::split(&args)?;
    let mapping: Vec<PosedScan> = log
        .scans
        .iter()
        .zip(&log.in_map)
        .filter(|(_, m)| **m)
        .map(|(s, _)| s.clone())
        .collect();
    let started = Instant::now();
    let map =
        build(&mapping, &MapParams::default()).context("no usable beams in the map's scans")?;
    let field = DistanceField::new(&map, 1.0);
    if args.track {
        return track::eval_track(&args, &log, &map, &field);
    }
    each_scan::localise_each(&args, &log, &map, &field, started)
}

/// A log's scans with their reference poses and wheel odometry, which of them make the map
/// and which are localised in it.
struct Log {
    scans: Vec<PosedScan>,
    odometry: Vec<Pose2>,
    in_map: Vec<bool>,
    /// The indices of the scans localised, in the log's order.
    test: Vec<usize>,
}

impl Log {
    fn split(args: &EvalLocaliseArgs) -> anyhow::Result<Self> {
        let (scans, odometry) = read_scans(&args.log)?;
        let in_map: Vec<bool> = match args.split {
            Split::Half => {
                let cut = (scans.len() as f64 * args.map_fraction) as usize;
                (0..scans.len()).map(|i| i < cut).collect()
            }
            Split::Interleave => (0..scans.len()).map(|i| i % 2 == 0).collect(),
        };
        let test = (0..scans.len()).filter(|&i| !in_map[i]).collect();
        Ok(Self {
            scans,
            odometry,
            in_map,
            test,
        })
    }
}

/// A pose's error against the reference: (metres, degrees).
fn pose_error(pose: Pose2, truth: Pose2) -> (f64, f64) {
    (
        (pose.x_m - truth.x_m).hypot(pose.y_m - truth.y_m),
        wrap(pose.yaw_rad - truth.yaw_rad).abs().to_degrees(),
    )
}

/// A failure, or a wrong pose: over 0.3 m or 5 deg from the reference (the measure),
/// or an error that is not a number (a pose gone NaN is wrong, as `--track` and the kidnap
/// evaluation counted it before this was shared).
fn failed((m, deg): (f64, f64)) -> bool {
    !(m <= 0.3 && deg <= 5.0)
}

fn sorted(mut values: Vec<f64>) -> Vec<f64> {
    values.sort_by(f64::total_cmp);
    values
}

/// The `q` quantile of `sorted` values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    lidarfleet_monitor::percentile(sorted, q)
}

/// How far the motion between consecutive scans of a relocalisation window is off against the
/// truth's, by odometry and matched ([`match_scans`], as [`Links::Matched`] links them).
#[derive(Default)]
struct LinkErrors {
    /// The latest scan: its odometry, returns and true pose.
    previous: Option<(Pose2, Vec<[f64; 2]>, Pose2)>,
    /// (m, deg) by odometry, then matched; and whether the match was taken.
    errors: Vec<([(f64, f64); 2], bool)>,
}

impl LinkErrors {
    fn add(&mut self, odometry: Pose2, points: &[[f64; 2]], truth: Pose2) {
        let Some((before_odometry, before, before_truth)) =
            self.previous.replace((odometry, points.to_vec(), truth))
        else {
            return;
        };
        let (guess, moved) = (
            before_odometry.between(&odometry),
            before_truth.between(&truth),
        );
        let found = match_scans(&before, points, guess);
        let matched = found.map_or(guess, |a| a.pose);
        self.errors.push((
            [pose_error(guess, moved), pose_error(matched, moved)],
            found.is_some(),
        ));
    }

    /// Prints the medians and 90th percentiles; `link_odometry` and `link_matched` in the
    /// figures as [median m, median deg, p90 deg].
    fn report(&self, figures: &mut serde_json::Value) {
        let quantiles = |k: usize| {
            let m = sorted(self.errors.iter().map(|e| e.0[k].0).collect());
            let deg = sorted(self.errors.iter().map(|e| e.0[k].1).collect());
            [quantile(&m, 0.5), quantile(&deg, 0.5), quantile(&deg, 0.9)]
        };
        let (odometry, matched) = (quantiles(0), quantiles(1));
        let taken = self.errors.iter().filter(|e| e.1).count();
        println!(
            "motion between the window's scans against the truth's ({} pairs, {taken} matched): \
             odometry {:.3} m, {:.2} deg (p90 {:.2} deg); with the matches {:.3} m, {:.2} deg (p90 {:.2} deg)",
            self.errors.len(),
            odometry[0],
            odometry[1],
            odometry[2],
            matched[0],
            matched[1],
            matched[2]
        );
        figures["link_odometry"] = odometry.to_vec().into();
        figures["link_matched"] = matched.to_vec().into();
        figures["links_matched"] = taken.into();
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

#[cfg(test)]
mod tests {
    use super::failed;

    #[test]
    fn a_pose_over_the_limits_or_not_a_number_failed() {
        assert!(!failed((0.3, 5.0)));
        assert!(failed((0.31, 0.0)));
        assert!(failed((0.0, 5.1)));
        assert!(failed((f64::NAN, 0.0)));
        assert!(failed((0.0, f64::NAN)));
    }
}
