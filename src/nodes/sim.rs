//! `lidarfleet sim`: one simulated robot, publishing what its sensors measure in real time.
//!
//! Streams (see docs/ARCHITECTURE.md): the 2D scan, the 3D cloud (iceoryx2 on this host, Zenoh
//! for remote subscribers), IMU, wheel odometry, camera detections and, on its own key, the
//! ground-truth pose.

use std::path::PathBuf;
use std::sync::mpsc::{sync_channel, SyncSender, TrySendError};
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use lidarfleet_bus::clock::now_ns;
use lidarfleet_bus::local::HostOutput;
use lidarfleet_bus::metrics::{ReasonLabel, StreamLabel};
use lidarfleet_bus::shm::CloudOutput;
use lidarfleet_bus::Publisher;
use lidarfleet_proto::sensors::{CameraDetections, Imu, LaserScan, PointCloud, WheelOdometry};
use lidarfleet_proto::shm::{ShmCloud, ShmPoint};
use lidarfleet_proto::sim::GroundTruthPose;
use lidarfleet_proto::{topics, Frame, RobotId};
use lidarfleet_sim::simulator::{Assembled, CloudAssembler, CloudDue, CloudRenderer};
use lidarfleet_sim::world::WorldConfig;
use lidarfleet_sim::{Event, SimConfig, Simulator};
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;

use crate::node::{NodeArgs, NodeContext};

#[derive(Debug, Clone, Args)]
pub struct SimArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    /// This robot's place in the fleet (0, 1, ...): where on the routes it starts.
    #[arg(long, default_value_t = 0)]
    pub fleet_index: usize,
    /// Simulation settings (TOML: seed, sensors, drive limits, world); defaults otherwise.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// A world file (TOML) replacing the config's world; the built-in office otherwise.
    #[arg(long)]
    pub world: Option<PathBuf>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Leave out the 3D LiDAR.
    #[arg(long)]
    pub no_lidar3d: bool,
    /// Leave out the camera.
    #[arg(long)]
    pub no_camera: bool,
    /// Drive only as fast as this robot's safety process allows (`safety/state`), and stand
    /// still while its last state is older than 200 ms or none has arrived: the robot's drive
    /// controller failing safe.
    #[arg(long)]
    pub obey_safety: bool,
    /// Compute each physics step this long before its time and hold its measurements until
    /// their stamps, so that a measurement leaves when it is taken, not after the simulator's
    /// ray casting (work a real sensor does not wait for). 0 publishes as soon as cast.
    #[arg(long, default_value_t = 2.0, value_parser = lead_ms)]
    pub lead_ms: f64,
    /// Write the world's walls as a ROS map (YAML + PGM) and exit: the reference map for
    /// `lidarfleet localise` in the simulated world.
    #[arg(long)]
    pub write_map: Option<PathBuf>,
}

fn lead_ms(text: &str) -> Result<f64, String> {
    let ms: f64 = text.parse().map_err(|e| format!("{e}"))?;
    if (0.0..=MAX_LEAD_MS).contains(&ms) {
        Ok(ms)
    } else {
        Err(format!(
            "--lead-ms must be 0 to {MAX_LEAD_MS} ms, not {text}"
        ))
    }
}

/// More lead than this would apply the safety's speed limits noticeably late.
const MAX_LEAD_MS: f64 = 20.0;

impl SimArgs {
    fn sim_config(&self) -> anyhow::Result<SimConfig> {
        let mut config = match &self.config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("reading {}", path.display()))?;
                toml::from_str(&text).with_context(|| format!("{}", path.display()))?
            }
            None => SimConfig::default(),
        };
        if let Some(path) = &self.world {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            config.world =
                WorldConfig::from_toml(&text).with_context(|| format!("{}", path.display()))?;
        }
        if let Some(seed) = self.seed {
            config.seed = seed;
        }
        if self.no_lidar3d {
            config.lidar3d = None;
        }
        if self.no_camera {
            config.camera = None;
        }
        config.first_robot_index = self.fleet_index;
        Ok(config)
    }
}

/// The robot's publishers; 3D clouds have their own thread ([`spawn_cloud_thread`]).
struct Ports {
    /// Shared memory for preprocess on this host, Zenoh for the rest.
    scan: HostOutput<LaserScan>,
    imu: Publisher<Imu>,
    odometry: Publisher<WheelOdometry>,
    detections: Publisher<CameraDetections>,
    truth: Publisher<GroundTruthPose>,
}

/// How far behind real time the simulation may fall before it skips ahead.
const MAX_LAG: Duration = Duration::from_millis(100);

pub async fn run(ctx: NodeContext, args: SimArgs) -> anyhow::Result<()> {
    let config = args.sim_config()?;
    let robot: RobotId = args.node.member("sim").parse().context("--robot")?;
    if let Some(path) = &args.write_map {
        let world = lidarfleet_sim::world::World::from_config(&config.world)?;
        world.map.save(path)?;
        println!(
            "{}: {} x {} cells",
            path.display(),
            world.map.width,
            world.map.height
        );
        return Ok(());
    }
    let (epoch, started) = (now_ns(), tokio::time::Instant::now());
    let mut sim = Simulator::new(config.clone(), std::slice::from_ref(&robot), epoch)?;
    let metrics = &ctx.metrics;
    let rays: Family<StreamLabel, Counter> = Family::default();
    metrics.register(
        "lidarfleet_sim_rays",
        "Rays cast, per sensor stream",
        rays.clone(),
    );
    let clouds = match (sim.cloud_renderer(), &config.lidar3d) {
        (Some(renderer), Some(lidar)) => {
            let topic = topics::cloud(&robot, &lidar.name);
            let cloud_rays = rays
                .get_or_create(&StreamLabel {
                    stream: topic.key().to_string(),
                })
                .clone();
            let key = topic.key().to_string();
            Some((
                spawn_cloud_thread(&ctx, &robot, renderer, topic, cloud_rays).await?,
                key,
            ))
        }
        _ => None,
    };
    let ports = Ports {
        scan: HostOutput::open(
            &ctx.session,
            &format!("sim_{robot}_scan"),
            &topics::scan(&robot, config.lidar2d.as_ref().map_or("front", |c| &c.name)),
            metrics,
        )
        .await?,
        imu: Publisher::declare(&ctx.session, &topics::imu(&robot), metrics).await?,
        odometry: Publisher::declare(&ctx.session, &topics::odometry(&robot), metrics).await?,
        detections: Publisher::declare(
            &ctx.session,
            &topics::camera_detections(&robot, config.camera.as_ref().map_or("front", |c| &c.name)),
            metrics,
        )
        .await?,
        truth: Publisher::declare(&ctx.session, &topics::ground_truth(&robot), metrics).await?,
    };
    let scan_rays = rays
        .get_or_create(&StreamLabel {
            stream: ports.scan.key().to_string(),
        })
        .clone();
    tracing::info!(%robot, "simulating; world {}", args.world.as_ref().map_or("built-in office".into(), |p| p.display().to_string()));

    // Wake at each physics step's wall-clock time, so that a measurement leaves as soon as the
    // step that took it is done.
    let limit = if args.obey_safety {
        Some(spawn_safety_listener(&ctx, &robot).await?)
    } else {
        None
    };
    let step = Duration::from_nanos((1e9 / config.physics_hz) as u64);
    let lead = Duration::from_secs_f64(args.lead_ms / 1e3);
    // To the tens of microseconds, not tokio's millisecond: a scan is stamped at its step. Each
    // tick comes `lead` before its step's time.
    let first = started
        .into_std()
        .checked_sub(lead)
        .unwrap_or(started.into_std());
    let mut ticker = lidarfleet_bus::clock::PreciseTicker::new(first, step)?;
    let mut applied_limit = f64::NAN;
    loop {
        ticker.tick().await;
        let target = (now_ns() + lead.as_nanos() as u64).saturating_sub(epoch);
        if target > sim.time_ns() + MAX_LAG.as_nanos() as u64 {
            let skipped = sim.skip(target - step.as_nanos() as u64);
            metrics
                .drops
                .get_or_create(&ReasonLabel {
                    stream: "sim".into(),
                    reason: "behind_real_time".into(),
                })
                .inc_by(skipped);
            tracing::warn!(
                skipped,
                "simulation fell behind real time; skipped measurements"
            );
        }
        if let Some(limit) = &limit {
            let latest = *limit.lock().unwrap_or_else(|e| e.into_inner());
            let allowed = match latest {
                Some((mps, at)) if at.elapsed() <= SAFETY_STATE_MAX_AGE => mps,
                _ => 0.0,
            };
            if allowed != applied_limit {
                tracing::debug!(allowed, "speed limit from safety");
                applied_limit = allowed;
            }
            sim.set_speed_limit(0, allowed);
        }
        let events = sim.advance(target);
        // 3D slices go to their caster at once (it holds the frame until its stamp); the rest
        // wait here for the step's time.
        let (clouds_due, events): (Vec<_>, Vec<_>) = events
            .into_iter()
            .partition(|e| matches!(e, Event::Cloud(_)));
        for event in clouds_due {
            if let (Event::Cloud(due), Some((clouds, key))) = (event, &clouds) {
                if let Err(TrySendError::Full(_)) = clouds.try_send(due) {
                    // The caster is more than a frame behind: this slice is lost, and with it
                    // its frame (counted when the frame ends), as a real driver drops a
                    // revolution nobody read.
                    metrics.count_drop(key, "renderer_busy");
                }
            }
        }
        let wait = (epoch + sim.time_ns()).saturating_sub(now_ns());
        if wait > 0 {
            tokio::task::block_in_place(|| std::thread::sleep(Duration::from_nanos(wait)));
        }
        for event in events {
            match event {
                Event::Scan(scan) => {
                    scan_rays.inc_by(scan.ranges_m.len() as u64);
                    ports.scan.put(&scan).await?;
                }
                Event::Cloud(_) => unreachable!("sent to the caster above"),
                Event::Imu(imu) => ports.imu.put(&imu).await?,
                Event::Odometry(odometry) => ports.odometry.put(&odometry).await?,
                Event::Detections(detections) => ports.detections.put(&detections).await?,
                Event::Truth(truth) => ports.truth.put(&truth).await?,
            }
        }
    }
}

/// How old the last safety state may be before the simulated drive stops on its own.
const SAFETY_STATE_MAX_AGE: Duration = Duration::from_millis(200);

/// The latest speed limit from `safety/state` and when it arrived.
type SharedLimit = std::sync::Arc<std::sync::Mutex<Option<(f64, Instant)>>>;

async fn spawn_safety_listener(ctx: &NodeContext, robot: &RobotId) -> anyhow::Result<SharedLimit> {
    let mut states = lidarfleet_bus::Subscriber::declare(
        &ctx.session,
        &topics::safety_state(robot),
        &ctx.metrics,
    )
    .await?;
    let shared: SharedLimit = Default::default();
    let writer = shared.clone();
    tokio::spawn(async move {
        while let Ok(received) = states.recv().await {
            let limit = f64::from(received.message.speed_limit_mps);
            *writer.lock().unwrap_or_else(|e| e.into_inner()) = Some((limit, Instant::now()));
        }
    });
    Ok(shared)
}

/// Starts the thread that casts 3D frames slice by slice as the sensor turns (each slice as soon
/// as its physics step is done), and when a revolution is complete publishes it into a loaned
/// shared-memory sample, serialising a copy for Zenoh only while a subscriber elsewhere wants
/// one. Casting never delays the other sensors.
async fn spawn_cloud_thread(
    ctx: &NodeContext,
    robot: &RobotId,
    renderer: CloudRenderer,
    topic: lidarfleet_proto::Topic<PointCloud>,
    rays: Counter,
) -> anyhow::Result<SyncSender<CloudDue>> {
    let output =
        CloudOutput::open(&ctx.session, &format!("sim_{robot}"), &topic, &ctx.metrics).await?;
    let metrics = ctx.metrics.clone();
    let runtime = tokio::runtime::Handle::current();
    // Two revolutions' slices at the default 200 Hz physics and 10 Hz sensor.
    let (sender, receiver) = sync_channel::<CloudDue>(40);
    std::thread::Builder::new()
        .name("cloud".into())
        .spawn(move || {
            // Casting takes a fifth of a core, work a real sensor does in its own hardware: it
            // must not delay the robot's processes on a small machine.
            lidarfleet_bus::lifecycle::lower_thread_priority(10);
            let mut assembler = CloudAssembler::new(renderer);
            while let Ok(due) = receiver.recv() {
                let started = Instant::now();
                let rays_cast = due.columns.len() * assembler.renderer().lasers();
                match assembler.add(&due) {
                    Assembled::Pending => {}
                    Assembled::Incomplete => metrics.count_drop(output.key(), "incomplete"),
                    Assembled::Frame(frame) => {
                        let fill = |cloud: &mut ShmCloud| {
                            frame.for_each(|p| {
                                // The capacity holds any configured sensor (validated), so a
                                // push cannot fail.
                                let _ = cloud.push(ShmPoint::from(&p));
                            });
                            // Sent not before the frame's stamp (its last slice may be cast
                            // ahead), and written before it: at the stamp a real sensor's
                            // last packet is out, not its points still being motion-compensated.
                            let early = due.header.stamp_ns.saturating_sub(now_ns());
                            if early > 0 {
                                std::thread::sleep(Duration::from_nanos(early));
                            }
                        };
                        let published = output.publish(&due.header, Frame::Sensor, fill);
                        if let Err(e) = runtime.block_on(published) {
                            tracing::warn!("cloud not published: {e}");
                            metrics.count_drop(output.key(), "publish_error");
                        }
                    }
                }
                rays.inc_by(rays_cast as u64);
                metrics.observe_stage("sim_cloud_slice", started);
            }
        })?;
    Ok(sender)
}
