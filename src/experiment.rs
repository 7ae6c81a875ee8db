//! `lidarfleet experiment tilt-sweep`: the push-broom detection experiment (DESIGN.md section 1)
//! in the simulator. A 2D LiDAR (UTM-30LX geometry and noise) at `--height-mm`, tilted down 0 to
//! 45 deg in 5 deg steps, looks at one object at a time straight ahead of it, at distances
//! measured from the sensor along the floor:
//!
//! - `box`: 225 x 80 x 155 mm (across the path x depth x height), its near face at the distance;
//! - `shoe`: a shoe (280 x 100 x 80 mm, toe towards the sensor) with a leg standing on its heel;
//! - `stair_down`: the first edge of a stair going down (a wall 3 m beyond it);
//! - `stair_up`: the first riser of a stair going up.
//!
//! Each cell is one scan through the push-broom pipeline, classified by what fell on the
//! object's footprint (at least three returns of a kind, as safety's clustering needs): `detected` / `none` for the box and the shoe; for the stairs `hole`
//! (missing or sunken floor on the stair), `obstacle` (something above the floor band, with its
//! distance: the riser, or for a level beam the wall beyond the stair), `ground` (the floor was
//! seen where it should be, before the stair) or `none`.
//!
//! The optimal tilt is the steepest one, of the sweep's steps, at which the robot still sees the
//! small box and the stair going down at least its stopping distance plus margin ahead: steeper
//! tilts see low obstacles sooner and more finely, but the floor line comes too close.

use clap::{Args, Subcommand};
use lidarfleet_preprocess::pushbroom::{PushBroom, PushBroomConfig};
use lidarfleet_proto::localisation::Pose2;
use lidarfleet_proto::sensors::{Point, PointLabel};
use lidarfleet_proto::Header;
use lidarfleet_sim::raycast::SolidBox;
use lidarfleet_sim::sensors::{Lidar2dConfig, Mount};
use lidarfleet_sim::world::{StairConfig, World};
use nalgebra::{Point3, Vector3};
use rand::SeedableRng;

#[derive(Debug, Subcommand)]
pub enum ExperimentCommand {
    /// Which objects a tilted 2D LiDAR detects at which distance, for tilts 0 to 45 deg.
    TiltSweep(TiltSweepArgs),
}

#[derive(Debug, Args)]
pub struct TiltSweepArgs {
    /// The LiDAR's height above the floor.
    #[arg(long, default_value_t = 380.0)]
    pub height_mm: f64,
    /// The robot's speed, for the stopping distance.
    #[arg(long, default_value_t = 1.0)]
    pub speed_mps: f64,
    /// Distance the robot needs to stop from that speed (default: 450 mm at 1 m/s, scaled
    /// with the square of the speed, unless `--decel-mps2` is given).
    #[arg(long, conflicts_with = "decel_mps2")]
    pub stop_distance_mm: Option<f64>,
    /// Braking deceleration, instead of a stopping distance.
    #[arg(long)]
    pub decel_mps2: Option<f64>,
    /// Added to the stopping distance.
    #[arg(long, default_value_t = 250.0)]
    pub margin_mm: f64,
    /// One JSON object per cell, then the optimal tilt.
    #[arg(long)]
    pub json: bool,
}

pub fn run(command: ExperimentCommand) -> anyhow::Result<()> {
    match command {
        ExperimentCommand::TiltSweep(args) => tilt_sweep(&args),
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Object {
    Box,
    Shoe,
    StairDown,
    StairUp,
}

impl Object {
    fn name(self) -> &'static str {
        match self {
            Object::Box => "box",
            Object::Shoe => "shoe",
            Object::StairDown => "stair_down",
            Object::StairUp => "stair_up",
        }
    }

    fn distances_mm(self) -> Vec<u32> {
        let last = match self {
            Object::Box | Object::Shoe => 4000,
            Object::StairDown | Object::StairUp => 1500,
        };
        (1..=last / 250).map(|k| k * 250).collect()
    }
}

/// One cell of the tables.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Cell {
    result: &'static str,
    obstacle_distance_mm: Option<f64>,
}

fn solid(x: [f64; 2], y: [f64; 2], z: [f64; 2]) -> SolidBox {
    SolidBox {
        center: Point3::new(
            (x[0] + x[1]) / 2.0,
            (y[0] + y[1]) / 2.0,
            (z[0] + z[1]) / 2.0,
        ),
        half_extents: Vector3::new(
            (x[1] - x[0]) / 2.0,
            (y[1] - y[0]) / 2.0,
            (z[1] - z[0]) / 2.0,
        ),
        yaw_rad: 0.0,
    }
}

fn stair(d: f64, steps: u32) -> StairConfig {
    StairConfig {
        start_m: [d, 0.0],
        yaw_deg: 0.0,
        width_m: 1.2,
        steps,
        rise_m: 0.17,
        run_m: 0.28,
    }
}

/// The scene for `object` at `d` metres, and the footprint (x range, half width) that counts.
fn scene(object: Object, d: f64) -> (World, [f64; 2], f64) {
    let mut world = World::open_floor(40.0, 2.6);
    match object {
        Object::Box => {
            world
                .boxes
                .push(solid([d, d + 0.08], [-0.1125, 0.1125], [0.0, 0.155]));
            (world, [d - 0.05, d + 0.13], 0.16)
        }
        Object::Shoe => {
            world
                .boxes
                .push(solid([d, d + 0.28], [-0.05, 0.05], [0.0, 0.08]));
            world
                .boxes
                .push(solid([d + 0.18, d + 0.28], [-0.05, 0.05], [0.08, 0.85]));
            (world, [d - 0.05, d + 0.33], 0.1)
        }
        Object::StairDown => {
            world.add_stair_down(&stair(d, 8));
            world
                .boxes
                .push(solid([d + 3.0, d + 3.2], [-2.0, 2.0], [-1.5, 2.6]));
            (world, [d - 0.02, d + 3.0], 0.6)
        }
        Object::StairUp => {
            world.add_stair_up(&stair(d, 6));
            (world, [d - 0.05, d + 3.0], 0.6)
        }
    }
}

fn classify(object: Object, points: &[Point], region: [f64; 2], half_width: f64) -> Cell {
    let inside = |p: &&Point| {
        let (x, y) = (f64::from(p.x_m), f64::from(p.y_m));
        x >= region[0] && x <= region[1] && y.abs() <= half_width
    };
    // At least three returns, as safety's clustering asks: one stray return is noise.
    let nearest = |label: PointLabel| {
        let xs: Vec<f64> = points
            .iter()
            .filter(inside)
            .filter(|p| p.label == label)
            .map(|p| f64::from(p.x_m) * 1e3)
            .collect();
        (xs.len() >= 3).then(|| xs.into_iter().fold(f64::INFINITY, f64::min))
    };
    let ahead = |label: PointLabel| {
        points
            .iter()
            .any(|p| p.label == label && p.x_m > 0.0 && f64::from(p.y_m).abs() <= half_width)
    };
    let cell = |result, obstacle_distance_mm| Cell {
        result,
        obstacle_distance_mm,
    };
    match object {
        Object::Box | Object::Shoe => match nearest(PointLabel::Obstacle) {
            Some(mm) => cell("detected", Some(mm)),
            None => cell("none", None),
        },
        Object::StairDown | Object::StairUp => {
            if object == Object::StairDown && nearest(PointLabel::Hole).is_some() {
                cell("hole", None)
            } else if let Some(mm) = nearest(PointLabel::Obstacle) {
                cell("obstacle", Some(mm))
            } else if ahead(PointLabel::Ground) {
                cell("ground", None)
            } else {
                cell("none", None)
            }
        }
    }
}

/// One scan of `object` at `d_m` by a LiDAR at `height_m` tilted `tilt_deg`, classified.
fn measure(
    object: Object,
    d_m: f64,
    height_m: f64,
    tilt_deg: u32,
    seed: u64,
) -> anyhow::Result<Cell> {
    let lidar = Lidar2dConfig {
        artefact_probability: 0.0,
        dropout_probability: 0.0,
        mount: Mount {
            x_m: 0.0,
            y_m: 0.0,
            z_m: height_m,
            roll_deg: 0.0,
            pitch_down_deg: f64::from(tilt_deg),
            yaw_deg: 0.0,
        },
        ..Lidar2dConfig::default()
    };
    let mut pipeline = PushBroom::new(PushBroomConfig {
        x_m: 0.0,
        height_m,
        tilt_down_deg: f64::from(tilt_deg),
        ..PushBroomConfig::default()
    })?;
    let (world, region, half_width) = scene(object, d_m);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let origin = Pose2 {
        x_m: 0.0,
        y_m: 0.0,
        yaw_rad: 0.0,
    };
    let ranges = lidar.scan(&world.scene(0.0, Vec::new()), &origin, usize::MAX, &mut rng);
    let scan = lidar.message(Header::new("sim", "lidar/front", 0, 0), ranges);
    let out = pipeline.process(&scan);
    Ok(classify(object, &out.labelled, region, half_width))
}

/// How far ahead (mm, to 10 mm) `object` still gives `wanted` at this tilt: bisection between
/// the farthest grid distance that gives it and the next one.
fn reach_mm(
    table: &[(Object, u32, u32, Cell)],
    object: Object,
    wanted: &str,
    height_m: f64,
    tilt: u32,
) -> anyhow::Result<Option<f64>> {
    let Some(farthest) = table
        .iter()
        .filter(|(o, _, t, c)| *o == object && *t == tilt && c.result == wanted)
        .map(|(_, d, _, _)| *d)
        .max()
    else {
        return Ok(None);
    };
    let (mut good, mut bad) = (f64::from(farthest), f64::from(farthest) + 250.0);
    while bad - good > 10.0 {
        let middle = (good + bad) / 2.0;
        if measure(object, middle / 1e3, height_m, tilt, middle as u64)?.result == wanted {
            good = middle;
        } else {
            bad = middle;
        }
    }
    Ok(Some(good))
}

fn tilt_sweep(args: &TiltSweepArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.height_mm > 0.0 && args.height_mm.is_finite(),
        "--height-mm must be positive, got {}",
        args.height_mm
    );
    anyhow::ensure!(
        args.speed_mps > 0.0 && args.speed_mps.is_finite(),
        "--speed-mps must be positive"
    );
    anyhow::ensure!(args.margin_mm >= 0.0, "--margin-mm must not be negative");
    let stop_mm = match (args.stop_distance_mm, args.decel_mps2) {
        (Some(s), _) => s,
        (None, Some(a)) => {
            anyhow::ensure!(a > 0.0, "--decel-mps2 must be positive");
            args.speed_mps.powi(2) / (2.0 * a) * 1e3
        }
        (None, None) => 450.0 * args.speed_mps.powi(2),
    };
    anyhow::ensure!(stop_mm >= 0.0, "the stopping distance must not be negative");
    let needed_mm = stop_mm + args.margin_mm;
    let height = args.height_mm / 1e3;
    let tilts: Vec<u32> = (0..=45).step_by(5).collect();
    let objects = [
        Object::Box,
        Object::Shoe,
        Object::StairDown,
        Object::StairUp,
    ];
    let mut table: Vec<(Object, u32, u32, Cell)> = Vec::new();
    for &object in &objects {
        for &tilt in &tilts {
            for d in object.distances_mm() {
                let seed = u64::from(d) * 100 + u64::from(tilt);
                table.push((
                    object,
                    d,
                    tilt,
                    measure(object, f64::from(d) / 1e3, height, tilt, seed)?,
                ));
            }
        }
    }
    if args.json {
        for (object, d, tilt, cell) in &table {
            println!(
                "{}",
                serde_json::json!({"object": object.name(), "distance_mm": d, "tilt_deg": tilt, "result": cell.result,
                    "obstacle_distance_mm": cell.obstacle_distance_mm.map(|v| v.round())})
            );
        }
    } else {
        print!("{}", markdown(&table, &objects, &tilts));
    }
    // Per tilt: how far ahead the small box and the stair going down are still seen.
    let mut reaches = Vec::new();
    for &tilt in &tilts {
        let box_mm = reach_mm(&table, Object::Box, "detected", height, tilt)?;
        let stair_mm = reach_mm(&table, Object::StairDown, "hole", height, tilt)?;
        reaches.push((tilt, box_mm, stair_mm));
    }
    let optimal = reaches
        .iter()
        .filter(|(_, b, s)| b.is_some_and(|b| b >= needed_mm) && s.is_some_and(|s| s >= needed_mm))
        .map(|(t, _, _)| *t)
        .max();
    if !args.json {
        println!("\n### reach\n\n| tilt | floor line (mm) | box seen up to (mm) | stair down seen up to (mm) |\n|---:|---:|---:|---:|");
        for (tilt, b, s) in &reaches {
            let floor = if *tilt == 0 {
                "-".to_string()
            } else {
                format!("{:.0}", height * 1e3 / f64::from(*tilt).to_radians().tan())
            };
            let show = |v: &Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.0}"));
            println!("| {tilt} | {floor} | {} | {} |", show(b), show(s));
        }
    }
    if !args.json {
        println!(
            "\nStopping distance {stop_mm:.0} mm + margin {:.0} mm: hazards must be seen at least {needed_mm:.0} mm ahead.",
            args.margin_mm
        );
        match optimal {
            Some(t) => println!("Optimal tilt: {t} deg (the steepest at which the small box and the stair going down are both seen that far ahead)."),
            None => println!("No tilt of the sweep sees the small box and the stair going down {needed_mm:.0} mm ahead."),
        }
    }
    println!("{}", serde_json::json!({ "optimal_tilt_deg": optimal }));
    Ok(())
}

fn markdown(table: &[(Object, u32, u32, Cell)], objects: &[Object], tilts: &[u32]) -> String {
    let mut out = String::new();
    for &object in objects {
        out += &format!("\n### {}\n\n| distance (mm) |", object.name());
        for t in tilts {
            out += &format!(" {t} deg |");
        }
        out += "\n|---:|";
        out += &"---|".repeat(tilts.len());
        out += "\n";
        for d in object.distances_mm() {
            out += &format!("| {d} |");
            for &t in tilts {
                let cell = table
                    .iter()
                    .find(|(o, dd, tt, _)| *o == object && *dd == d && *tt == t)
                    .map(|(_, _, _, c)| *c);
                let text = match cell {
                    Some(Cell {
                        result: "detected",
                        obstacle_distance_mm: Some(mm),
                    }) => format!("yes {mm:.0}"),
                    Some(Cell {
                        result: "obstacle",
                        obstacle_distance_mm: Some(mm),
                    }) => format!("obstacle {mm:.0}"),
                    Some(Cell { result: "none", .. }) => "-".into(),
                    Some(c) => c.result.to_string(),
                    None => "?".into(),
                };
                out += &format!(" {text} |");
            }
            out += "\n";
        }
    }
    out
}
