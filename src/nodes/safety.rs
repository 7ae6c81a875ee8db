//! `lidarfleet safety`: go / slow / stop for one robot, on the robot, never waiting on the network.
//!
//! Inputs: the labelled clouds of the push-broom LiDARs (`--scan-sensor`, stale after
//! `scan_stale_ms`) and of 3D LiDARs (`--cloud-sensor`, `cloud_stale_ms`), read in place from
//! iceoryx2 on this host, and wheel odometry (`odom`, for speed and yaw rate). Each labelled
//! cloud is turned into hazards on a thread of its own (`lidarfleet_safety::hazards`), against
//! the corridor of the robot's latest velocity; the decision (`lidarfleet_safety::decision`) is
//! made and published as soon as a cloud's hazards are known, and at `rate_hz` in any case, so a
//! silent sensor shows up as a stale input and a stop.
//!
//! Outputs: `safety/state` (every cycle), `safety/hazards` (per processed cloud),
//! `safety/alert` (when its words change, at most four times a second unless more severe, and
//! once a second in any case: [`AlertPacing`]). Metrics: decision latency from a
//! cloud's acquisition to the published state (`lidarfleet_safety_decision_seconds{input}`),
//! decisions by kind, stops for failing inputs by input and problem
//! (`lidarfleet_safety_input_faults_total{input,problem}`) and how long each spell of them lasted
//! (`lidarfleet_safety_input_fault_spell_seconds`, the current one's length in
//! `lidarfleet_safety_input_fault_seconds`), and rejected clouds
//! (`lidarfleet_drops_total{reason}`: `non_finite`, `empty_cloud`).

use std::path::PathBuf;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use lidarfleet_bus::clock::now_ns;
use lidarfleet_bus::shm::{open_node, CloudSubscriber};
use lidarfleet_bus::{Publisher, Subscriber};
use lidarfleet_proto::localisation::Pose2;
use lidarfleet_proto::safety::{
    Alert, Hazard, HazardList, InputAge, SafetyDecision, SafetyState, Severity,
};
use lidarfleet_proto::sensors::Point;
use lidarfleet_proto::{keys, topics, Header, RobotId};
use lidarfleet_safety::alerts::{alert, AlertPacing};
use lidarfleet_safety::corridor::Corridor;
use lidarfleet_safety::decision::{Decider, FaultSpell, SafetyConfig, Situation};
use lidarfleet_safety::hazards::{Detector, HazardParams};
use lidarfleet_safety::memory::TerrainMemory;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use serde::Deserialize;
use tokio::sync::mpsc;

use crate::node::{NodeArgs, NodeContext};

#[derive(Debug, Clone, Args)]
pub struct SafetyArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    /// Push-broom LiDARs whose labelled scans are required (stale after `scan_stale_ms`).
    #[arg(long = "scan-sensor", default_value = "front")]
    pub scan_sensors: Vec<String>,
    /// 3D LiDARs whose labelled clouds are required too (stale after `cloud_stale_ms`).
    #[arg(long = "cloud-sensor")]
    pub cloud_sensors: Vec<String>,
    /// The robot and policy (`[robot]`, `SafetyConfig`) and clustering (`[hazards]`), TOML;
    /// the default robot of DESIGN.md section 1 otherwise.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run without wheel odometry (a robot that cannot report its speed is assumed to drive at
    /// full speed straight ahead).
    #[arg(long)]
    pub no_odometry: bool,
    /// Check odometry against the localiser's pose (`pose`): a sustained disagreement in speed
    /// (slipping wheels, a pushed robot, frozen odometry) is an input fault.
    #[arg(long)]
    pub pose: bool,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct SafetyFile {
    robot: SafetyConfig,
    hazards: HazardParams,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct InputLabel {
    input: String,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct DecisionLabel {
    decision: String,
    /// Why: `hazard` (something in the path), `input` (an input missing, stale or unhealthy),
    /// or `clear`.
    cause: &'static str,
}

/// What a cloud thread reports.
#[derive(Debug)]
struct Frame {
    input: usize,
    stamp_ns: u64,
    /// The odometry pose when the cloud was processed.
    pose: Pose2,
    /// The stair ahead, measured from a 3D LiDAR's cloud.
    stair: Option<lidarfleet_safety::stairs::StairGeometry>,
    /// `Err(reason)` for a frame that was refused (it counts as an unhealthy input).
    hazards: Result<Vec<Hazard>, String>,
}

/// One required input's state.
#[derive(Debug)]
struct Input {
    name: String,
    stale_ms: f64,
    last_stamp_ns: Option<u64>,
    fault: Option<String>,
    hazards: Vec<Hazard>,
}

impl Input {
    fn age_ms(&self, now: u64) -> Option<f64> {
        self.last_stamp_ns
            .map(|s| now.saturating_sub(s) as f64 / 1e6)
    }

    /// Why this input cannot be trusted now, if it cannot.
    fn problem(&self, now: u64) -> Option<InputFault> {
        age_fault(&self.name, self.age_ms(now), self.stale_ms).or_else(|| {
            self.fault.as_ref().map(|f| {
                InputFault::new(
                    &self.name,
                    "unhealthy",
                    format!("unhealthy input {}: {f}", self.name),
                )
            })
        })
    }
}

/// A required input that cannot be trusted now, and why.
#[derive(Debug, Clone)]
struct InputFault {
    label: FaultLabel,
    /// In words, for the safety state's reason.
    text: String,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct FaultLabel {
    input: String,
    /// `missing` (nothing received yet), `stale`, `unhealthy` (its latest frame was refused) or
    /// `inconsistent` (odometry contradicting the localiser's pose).
    problem: &'static str,
}

impl InputFault {
    fn new(input: &str, problem: &'static str, text: String) -> Self {
        Self {
            label: FaultLabel {
                input: input.to_string(),
                problem,
            },
            text,
        }
    }
}

/// The fault of an input last heard `age_ms` ago (`None`: never), if it is missing or stale.
fn age_fault(name: &str, age_ms: Option<f64>, stale_ms: f64) -> Option<InputFault> {
    match age_ms {
        None => Some(InputFault::new(
            name,
            "missing",
            format!("no input yet from {name}"),
        )),
        Some(age) if age > stale_ms => Some(InputFault::new(
            name,
            "stale",
            format!("stale input {name} ({age:.0} ms > {stale_ms:.0} ms)"),
        )),
        Some(_) => None,
    }
}

/// The robot's latest odometry, shared with the cloud threads for their corridors.
#[derive(Debug, Clone, Copy)]
struct Velocity {
    linear_mps: f64,
    angular_radps: f64,
    pose: Pose2,
    stamp_ns: Option<u64>,
}

impl Default for Velocity {
    fn default() -> Self {
        Self {
            linear_mps: 0.0,
            angular_radps: 0.0,
            pose: Pose2 {
                x_m: 0.0,
                y_m: 0.0,
                yaw_rad: 0.0,
            },
            stamp_ns: None,
        }
    }
}

pub async fn run(ctx: NodeContext, args: SafetyArgs) -> anyhow::Result<()> {
    let robot: RobotId = args.node.member("safety").parse().context("--robot")?;
    let file: SafetyFile = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text).with_context(|| path.display().to_string())?
        }
        None => SafetyFile::default(),
    };
    let mut decider = Decider::new(file.robot).context("safety config")?;
    let config = *decider.config();
    if args.scan_sensors.is_empty() && args.cloud_sensors.is_empty() {
        anyhow::bail!("safety needs at least one --scan-sensor or --cloud-sensor");
    }
    let velocity = Arc::new(Mutex::new(Velocity {
        // Without odometry, assume the worst: full speed.
        linear_mps: if args.no_odometry {
            config.max_speed_mps
        } else {
            0.0
        },
        ..Velocity::default()
    }));
    let (frames_tx, mut frames) = mpsc::channel::<Frame>(16);
    let mut inputs = Vec::new();
    let sensors = args
        .scan_sensors
        .iter()
        .map(|s| (s, config.scan_stale_ms))
        .chain(
            args.cloud_sensors
                .iter()
                .map(|s| (s, config.cloud_stale_ms)),
        );
    for (index, (sensor, stale_ms)) in sensors.enumerate() {
        let key = keys::labelled(&robot, sensor);
        inputs.push(Input {
            name: format!("lidar/{sensor}/labelled"),
            stale_ms,
            last_stamp_ns: None,
            fault: None,
            hazards: Vec::new(),
        });
        spawn_cloud_thread(
            &ctx,
            &robot,
            sensor,
            key,
            index,
            Detector::new(file.hazards),
            config,
            velocity.clone(),
            frames_tx.clone(),
            // A 3D cloud (not a push-broom scan): stairs are measured in it.
            index >= args.scan_sensors.len(),
        )?;
    }
    drop(frames_tx);
    let mut odometry = if args.no_odometry {
        None
    } else {
        Some(Subscriber::declare(&ctx.session, &topics::odometry(&robot), &ctx.metrics).await?)
    };
    let mut poses = if args.pose {
        Some(Subscriber::declare(&ctx.session, &topics::pose(&robot), &ctx.metrics).await?)
    } else {
        None
    };
    let mut speed_check = lidarfleet_safety::consistency::SpeedCheck::default();
    let state_out =
        Publisher::declare(&ctx.session, &topics::safety_state(&robot), &ctx.metrics).await?;
    // Lossless: the base station gets every hazard list, also those sent while its link was cut.
    let hazards_out = lidarfleet_bus::LosslessPublisher::declare(
        &ctx.session,
        &topics::hazards(&robot),
        lidarfleet_bus::lossless::DEFAULT_HISTORY,
        &ctx.metrics,
    )
    .await?;
    let alert_out = Publisher::declare(&ctx.session, &topics::alert(&robot), &ctx.metrics).await?;

    let decision_latency: Family<InputLabel, Histogram, fn() -> Histogram> =
        Family::new_with_constructor(|| {
            Histogram::new([0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5])
        });
    ctx.metrics.register(
        "lidarfleet_safety_decision_seconds",
        "From a labelled cloud's acquisition to the safety state published on it",
        decision_latency.clone(),
    );
    let decisions: Family<DecisionLabel, Counter> = Family::default();
    ctx.metrics.register(
        "lidarfleet_safety_decisions",
        "Safety states published, by decision",
        decisions.clone(),
    );
    let input_faults: Family<FaultLabel, Counter> = Family::default();
    ctx.metrics.register(
        "lidarfleet_safety_input_faults",
        "Safety states that stopped for a failing input, by the first such input and its problem",
        input_faults.clone(),
    );
    let spells = Histogram::new([0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0]);
    ctx.metrics.register(
        "lidarfleet_safety_input_fault_spell_seconds",
        "How long each spell of stops for failing inputs lasted, counted when it ends",
        spells.clone(),
    );
    let failing_for: Gauge<f64, AtomicU64> = Gauge::default();
    ctx.metrics.register(
        "lidarfleet_safety_input_fault_seconds",
        "How long the current spell of stops for failing inputs has lasted (0 while healthy)",
        failing_for.clone(),
    );
    let mut spell = FaultSpell::default();

    let started = Instant::now();
    let mut memory = TerrainMemory::default();
    let mut stair = None;
    let period = Duration::from_secs_f64(1.0 / config.rate_hz);
    let mut ticker = tokio::time::interval(period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let (mut seq, mut hazard_seq, mut alert_seq) = (0u64, 0u64, 0u64);
    let mut last_decision = None;
    let mut pacing = AlertPacing::default();
    let odometry_name = "odom".to_string();
    tracing::info!(%robot, stop_mm = config.stop_distance_m() * 1e3, "safety running");
    loop {
        // What woke us: a processed cloud (decide now, for latency), odometry, or the tick.
        let mut trigger: Option<(usize, u64)> = None;
        let mut hazard_list: Option<HazardList> = None;
        tokio::select! {
            frame = frames.recv() => {
                let Some(frame) = frame else { anyhow::bail!("every cloud thread has stopped") };
                let input = &mut inputs[frame.input];
                input.last_stamp_ns = Some(frame.stamp_ns.max(input.last_stamp_ns.unwrap_or(0)));
                match frame.hazards {
                    Ok(hazards) => {
                        input.fault = None;
                        memory.remember(&hazards, &frame.pose, started.elapsed().as_secs_f64());
                        // Published after the state this cloud decides: the state first.
                        hazard_list = Some(HazardList {
                            // Its own sequence (one per list on this key, whichever input it
                            // came from), so that receivers see no gaps; the stamp is the
                            // cloud's.
                            header: Header::new(robot.as_str(), format!("safety/{}", input.name), hazard_seq, frame.stamp_ns),
                            hazards: hazards.clone(),
                        });
                        input.hazards = hazards;
                        hazard_seq += 1;
                    }
                    Err(reason) => input.fault = Some(reason),
                }
                if frame.input >= args.scan_sensors.len() {
                    stair = frame.stair;
                }
                trigger = Some((frame.input, frame.stamp_ns));
            }
            received = async { odometry.as_mut().expect("guarded").recv().await }, if odometry.is_some() => {
                let odom = received?.message;
                let mut v = velocity.lock().unwrap_or_else(|e| e.into_inner());
                *v = Velocity {
                    linear_mps: odom.linear_mps,
                    angular_radps: odom.angular_radps,
                    pose: Pose2 { x_m: odom.x_m, y_m: odom.y_m, yaw_rad: odom.yaw_rad },
                    stamp_ns: Some(odom.header.stamp_ns),
                };
                continue;
            }
            received = async { poses.as_mut().expect("guarded").recv().await }, if poses.is_some() => {
                let estimate = received?.message;
                if estimate.status == lidarfleet_proto::localisation::LocaliserStatus::Tracking {
                    speed_check.pose(started.elapsed().as_secs_f64(), estimate.pose);
                }
                continue;
            }
            _ = ticker.tick() => {}
        }
        let now = now_ns();
        let v = *velocity.lock().unwrap_or_else(|e| e.into_inner());
        let mut fault = inputs.iter().find_map(|i| i.problem(now));
        let mut ages: Vec<InputAge> = inputs
            .iter()
            .map(|i| InputAge {
                input: i.name.clone(),
                age_ms: i.age_ms(now).map(|a| a as f32),
            })
            .collect();
        if !args.no_odometry {
            let age = v.stamp_ns.map(|s| now.saturating_sub(s) as f64 / 1e6);
            ages.push(InputAge {
                input: odometry_name.clone(),
                age_ms: age.map(|a| a as f32),
            });
            fault = fault.or_else(|| age_fault(&odometry_name, age, config.odometry_stale_ms));
        }
        if args.pose {
            // Checked every cycle, whatever else failed: the check keeps time of a disagreement.
            let disagreement = speed_check.check(started.elapsed().as_secs_f64(), v.linear_mps);
            fault = fault
                .or(disagreement.map(|text| InputFault::new(&odometry_name, "inconsistent", text)));
        }
        // The nearest in-path hazard: obstacles of every input, brought forward by the distance
        // driven since their cloud was taken, and the remembered terrain where it is now.
        let corridor = Corridor::new(
            config.corridor_half_width_m(),
            config.corridor_length_m,
            v.linear_mps,
            v.angular_radps,
        );
        let recalled = memory.recall(&v.pose, &corridor, config.front_m);
        let nearest = lidarfleet_safety::memory::nearest_in_path(
            inputs.iter().map(|i| {
                let driven = v.linear_mps.max(0.0) * i.age_ms(now).unwrap_or(0.0) / 1e3;
                (&i.hazards[..], driven)
            }),
            &recalled,
        );
        let input_failed = fault.is_some();
        if let Some(f) = &fault {
            input_faults.get_or_create(&f.label).inc();
        }
        let (failing_s, ended_s) = spell.note(input_failed, now);
        failing_for.set(failing_s);
        if let Some(length) = ended_s {
            spells.observe(length);
        }
        let verdict = decider.decide(
            &Situation {
                nearest_in_path_m: nearest.map(|(_, d)| d),
                speed_mps: v.linear_mps,
                input_fault: fault.map(|f| f.text),
            },
            started.elapsed().as_secs_f64(),
        );
        seq += 1;
        let state = SafetyState {
            header: Header::new(robot.as_str(), "safety".to_string(), seq, now),
            decision: verdict.decision,
            speed_limit_mps: verdict.speed_limit_mps as f32,
            reason: verdict.reason,
            nearest_hazard: nearest.map(|(h, _)| h.clone()),
            input_ages: ages,
        };
        if Some(state.decision) != last_decision {
            tracing::debug!(decision = ?state.decision, limit = state.speed_limit_mps, reason = %state.reason, "safety state");
            last_decision = Some(state.decision);
        }
        state_out.put(&state).await?;
        if let Some(list) = &hazard_list {
            hazards_out.put(list).await?;
        }
        decisions
            .get_or_create(&DecisionLabel {
                decision: format!("{:?}", state.decision).to_lowercase(),
                cause: match state.decision {
                    _ if input_failed => "input",
                    SafetyDecision::Go => "clear",
                    _ => "hazard",
                },
            })
            .inc();
        if let Some((input, stamp)) = trigger {
            decision_latency
                .get_or_create(&InputLabel {
                    input: inputs[input].name.clone(),
                })
                .observe(now_ns().saturating_sub(stamp) as f64 / 1e9);
        }
        let all: Vec<Hazard> = inputs
            .iter()
            .flat_map(|i| i.hazards.iter().cloned())
            .collect();
        let (severity, mut text) = match state.decision {
            SafetyDecision::Stop if nearest.is_none() => {
                (Severity::Critical, format!("Stopped: {}.", state.reason))
            }
            _ => alert(&all, config.stop_distance_m()),
        };
        if let Some(g) = &stair {
            text = format!(
                "{text} {}",
                lidarfleet_safety::stairs::describe(g, config.front_m)
            );
        }
        if pacing.offer(started.elapsed().as_secs_f64(), severity, &text) {
            alert_seq += 1;
            alert_out
                .put(&Alert {
                    header: Header::new(robot.as_str(), "safety".to_string(), alert_seq, now),
                    severity,
                    text: text.clone(),
                })
                .await?;
        }
    }
}

/// Reads one labelled cloud stream in place and turns each cloud into hazards.
#[allow(clippy::too_many_arguments)]
fn spawn_cloud_thread(
    ctx: &NodeContext,
    robot: &RobotId,
    sensor: &str,
    key: String,
    input: usize,
    mut detector: Detector,
    config: SafetyConfig,
    velocity: Arc<Mutex<Velocity>>,
    frames: mpsc::Sender<Frame>,
    is_cloud: bool,
) -> anyhow::Result<()> {
    let node = open_node(&format!("safety_{robot}_{sensor}"))?;
    let metrics = ctx.metrics.clone();
    let stage = format!("hazards_{sensor}");
    std::thread::Builder::new()
        .name(format!("safety-{sensor}"))
        .spawn(move || {
            let subscriber = loop {
                match CloudSubscriber::create(&node, &key) {
                    Ok(s) => break s,
                    Err(_) => std::thread::sleep(Duration::from_millis(100)),
                }
            };
            let mut points: Vec<Point> = Vec::new();
            loop {
                let sample = match subscriber.recv_timeout(Duration::from_millis(200)) {
                    Ok(Some(sample)) => sample,
                    Ok(None) => continue,
                    Err(e) => {
                        tracing::warn!("reading {key}: {e}");
                        std::thread::sleep(Duration::from_millis(100));
                        continue;
                    }
                };
                let cloud = sample.payload();
                let stamp_ns = cloud.header.stamp_ns;
                let started = Instant::now();
                points.clear();
                points.extend(cloud.points().iter().map(Point::from));
                drop(sample);
                let non_finite = points
                    .iter()
                    .filter(|p| !(p.x_m.is_finite() && p.y_m.is_finite() && p.z_m.is_finite()))
                    .count();
                let hazards = if points.is_empty() {
                    metrics.count_drop(&key, "empty_cloud");
                    Err("empty cloud".to_string())
                } else if non_finite > 0 {
                    metrics.count_drop(&key, "non_finite");
                    Err(format!("{non_finite} non-finite points"))
                } else {
                    let v = *velocity.lock().unwrap_or_else(|e| e.into_inner());
                    let corridor = Corridor::new(
                        config.corridor_half_width_m(),
                        config.corridor_length_m,
                        v.linear_mps,
                        v.angular_radps,
                    );
                    Ok(detector.detect(&points, &corridor, config.front_m))
                };
                let pose = velocity.lock().unwrap_or_else(|e| e.into_inner()).pose;
                // Stairs need several lasers' lines: only 3D clouds (rings), not push-broom scans.
                let stair = if is_cloud && hazards.is_ok() {
                    lidarfleet_safety::stairs::measure(
                        &points,
                        config.corridor_half_width_m(),
                        config.corridor_length_m,
                    )
                } else {
                    None
                };
                // Obstacles from a stair going up's first riser on are that stair.
                let hazards = match (hazards, &stair) {
                    (Ok(mut found), Some(g)) if g.going_up => {
                        for h in &mut found {
                            if h.kind == lidarfleet_proto::safety::HazardKind::Obstacle
                                && h.bounding_box.center_m[0] >= g.first_edge_m - 0.1
                                && h.bounding_box.center_m[1].abs()
                                    <= config.corridor_half_width_m()
                            {
                                h.kind = lidarfleet_proto::safety::HazardKind::StairUp;
                            }
                        }
                        Ok(found)
                    }
                    (other, _) => other,
                };
                // The hazards and the stair: this cloud's work on this thread.
                metrics.observe_stage(&stage, started);
                let frame = Frame {
                    input,
                    stamp_ns,
                    pose,
                    stair,
                    hazards,
                };
                if frames.blocking_send(frame).is_err() {
                    return; // the decision loop has ended
                }
            }
        })?;
    Ok(())
}
