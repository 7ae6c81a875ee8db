//! `lidarfleet preprocess`: a robot's raw scans into what localisation and safety consume.
//!
//! Now: the push-broom 2D pipeline (`lidarfleet_preprocess::pushbroom`). Each scan of
//! `lidar/<sensor>/scan` (through shared memory from a producer on this host, through Zenoh
//! from any; each scan once and in order, from the channel that brings it first) becomes the
//! labelled 3D points on `lidar/<sensor>/labelled` (iceoryx2 on this host, Zenoh for remote
//! subscribers) and the points kept for localisation, on the floor plane, on
//! `lidar/<sensor>/projected`. Beams whose floor is missing are counted in
//! `lidarfleet_missing_floor_beams_total{sensor}`, artefacts (ranges under 20 mm) in
//! `lidarfleet_drops_total{reason="artefact"}`.
//!
//! With `--cloud-sensor`, the 3D pipeline (`lidarfleet_preprocess::cloud3d`, mirrors included)
//! labels that sensor's clouds, read in place from iceoryx2. Empty clouds are counted
//! (`reason="empty_cloud"`) and skipped, non-finite points and outliers counted and dropped,
//! returns through mirrors counted in `lidarfleet_reflected_points_total`.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use lidarfleet_bus::local::{HostSubscriber, Newest, Offered};
use lidarfleet_bus::shm::CloudOutput;
use lidarfleet_bus::shm::{open_node, CloudSubscriber};
use lidarfleet_bus::{Publisher, Subscriber};
use lidarfleet_preprocess::cloud3d::{Cloud3d, Cloud3dConfig};
use lidarfleet_preprocess::pushbroom::{PushBroom, PushBroomConfig};
use lidarfleet_proto::sensors::{LaserScan, PointCloud};
use lidarfleet_proto::shm::ShmPoint;
use lidarfleet_proto::{topics, Frame, Header, RobotId};
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;

use crate::node::{NodeArgs, NodeContext};

#[derive(Debug, Clone, Args)]
pub struct PreprocessArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    /// The push-broom LiDAR's name in keys.
    #[arg(long, default_value = "front")]
    pub sensor: String,
    /// The mount and thresholds (TOML: height_m, tilt_down_deg, roll_deg, yaw_deg, x_m, y_m,
    /// min_range_m, ground_band_m, ceiling_m); the 380 mm, 25 deg mount by default.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// A 3D LiDAR on this host whose clouds (read in place from iceoryx2) are labelled too.
    #[arg(long)]
    pub cloud_sensor: Option<String>,
    /// The 3D pipeline's settings (TOML, `Cloud3dConfig`, with `[[mirrors]]` tables as
    /// `lidarfleet mirror-design` prints them); a VLP-16 0.5 m up by default.
    #[arg(long)]
    pub cloud_config: Option<PathBuf>,
}

pub async fn run(ctx: NodeContext, args: PreprocessArgs) -> anyhow::Result<()> {
    let robot: RobotId = args.node.member("preprocess").parse().context("--robot")?;
    let config = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text).with_context(|| path.display().to_string())?
        }
        None => PushBroomConfig::default(),
    };
    let pipeline = PushBroom::new(config)?;
    if let Some(sensor) = args.cloud_sensor.clone() {
        let config = match &args.cloud_config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .with_context(|| format!("reading {}", path.display()))?;
                toml::from_str(&text).with_context(|| path.display().to_string())?
            }
            None => Cloud3dConfig::default(),
        };
        spawn_cloud_pipeline(&ctx, &robot, &sensor, Cloud3d::new(config)?).await?;
    }
    let scan_topic = topics::scan(&robot, &args.sensor);
    // Shared memory first: from then on, a producer on this host reaches us through it. Without
    // it (refused by iceoryx2), scans still come through Zenoh.
    let host_scans = open_node(&format!("preprocess_{robot}_{}_scan", args.sensor))
        .and_then(|node| {
            let subscriber = HostSubscriber::create(&node, &scan_topic, &ctx.metrics)?;
            Ok((node, subscriber))
        })
        .inspect_err(|e| {
            ctx.metrics.count_drop(scan_topic.key(), "shm_unavailable");
            tracing::warn!("no shared memory for scans ({e}); taking them through Zenoh only");
        })
        .ok();
    let mut scans = Subscriber::declare(&ctx.session, &scan_topic, &ctx.metrics).await?;
    let labelled = CloudOutput::open(
        &ctx.session,
        &format!("preprocess_{robot}_{}", args.sensor),
        &topics::labelled(&robot, &args.sensor),
        &ctx.metrics,
    )
    .await?;
    let projected = Publisher::declare(
        &ctx.session,
        &topics::projected(&robot, &args.sensor),
        &ctx.metrics,
    )
    .await?;
    let missing: Counter = Counter::default();
    ctx.metrics.register(
        "lidarfleet_missing_floor_beams",
        "Beams whose floor return was missing",
        missing.clone(),
    );
    let taken: Family<ChannelLabel, Counter> = Family::default();
    ctx.metrics.register(
        "lidarfleet_scans_taken",
        "Scans processed, by the channel that brought them first (shm: this host's shared memory)",
        taken.clone(),
    );
    let stage = Arc::new(tokio::sync::Mutex::new(ScanStage {
        pipeline,
        newest: Newest::default(),
        labelled,
        projected,
        missing,
        taken,
        metrics: ctx.metrics.clone(),
        source: format!("lidar/{}", args.sensor),
        scan_key: scan_topic.key().to_string(),
        robot: robot.clone(),
    }));
    if let Some((node, subscriber)) = host_scans {
        spawn_host_scans(node, subscriber, stage.clone())?;
    }
    loop {
        let scan = scans.recv().await?.message;
        stage.lock().await.offer(scan, Channel::Zenoh).await?;
    }
}

#[derive(Debug, Clone, Copy)]
enum Channel {
    Shm,
    Zenoh,
}

#[derive(Debug, Clone, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ChannelLabel {
    channel: &'static str,
}

/// The push-broom stage. Scans come through shared memory from a producer on this host and
/// through Zenoh from any producer; each is processed once and in order, from whichever channel
/// brings it first (on one host, shared memory, by tenths of a millisecond); one older than a
/// scan already processed is dropped and counted (`reason="superseded"`).
struct ScanStage {
    pipeline: PushBroom,
    newest: Newest,
    labelled: CloudOutput,
    projected: Publisher<PointCloud>,
    missing: Counter,
    taken: Family<ChannelLabel, Counter>,
    metrics: lidarfleet_bus::Metrics,
    source: String,
    scan_key: String,
    robot: RobotId,
}

impl ScanStage {
    async fn offer(&mut self, scan: LaserScan, channel: Channel) -> anyhow::Result<()> {
        match self
            .newest
            .offer(&scan.header, lidarfleet_bus::clock::now_ns())
        {
            Offered::Take => {}
            Offered::Duplicate => return Ok(()),
            // Its hazards would replace a newer scan's in safety's view.
            Offered::Superseded => {
                self.metrics.count_drop(&self.scan_key, "superseded");
                return Ok(());
            }
        }
        let channel = match channel {
            Channel::Shm => "shm",
            Channel::Zenoh => "zenoh",
        };
        self.taken.get_or_create(&ChannelLabel { channel }).inc();
        let started = Instant::now();
        let out = self.pipeline.process(&scan);
        self.metrics.observe_stage("pushbroom", started);
        self.missing.inc_by(out.missing_floor as u64);
        if out.artefacts > 0 {
            self.metrics
                .drops
                .get_or_create(&lidarfleet_bus::metrics::ReasonLabel {
                    stream: self.scan_key.clone(),
                    reason: "artefact".into(),
                })
                .inc_by(out.artefacts as u64);
        }
        // The outputs keep the scan's acquisition time and sequence number.
        let header = Header::new(
            self.robot.as_str(),
            self.source.clone(),
            scan.header.seq,
            scan.header.stamp_ns,
        );
        self.labelled
            .publish(&header, Frame::Base, |cloud| {
                for p in &out.labelled {
                    let _ = cloud.push(ShmPoint::from(p));
                }
            })
            .await?;
        self.projected
            .put(&PointCloud {
                header,
                frame: Frame::Base,
                points: out.projected.clone(),
            })
            .await?;
        Ok(())
    }
}

/// Takes the scans a producer on this host writes into shared memory, on a thread of its own
/// (it sleeps on the iceoryx2 listener, woken by each scan).
fn spawn_host_scans(
    node: iceoryx2::node::Node<lidarfleet_bus::shm::ShmService>,
    mut subscriber: HostSubscriber<LaserScan>,
    stage: Arc<tokio::sync::Mutex<ScanStage>>,
) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Handle::current();
    std::thread::Builder::new()
        .name("scans".into())
        .spawn(move || {
            let _node = node;
            loop {
                match subscriber.recv_timeout(std::time::Duration::from_millis(500)) {
                    Ok(Some(received)) => {
                        let offered = runtime.block_on(async {
                            stage
                                .lock()
                                .await
                                .offer(received.message, Channel::Shm)
                                .await
                        });
                        if let Err(e) = offered {
                            tracing::warn!("scan not processed: {e:#}");
                        }
                    }
                    Ok(None) => {}
                    Err(e) => {
                        tracing::warn!("reading scans from shared memory: {e}");
                        std::thread::sleep(std::time::Duration::from_millis(200));
                    }
                }
            }
        })?;
    Ok(())
}

/// Labels the clouds of `sensor` on a thread of its own: each cloud is read in place from the
/// producer's shared memory, processed, and the labelled cloud written into a loaned sample of
/// `lidar/<sensor>/labelled` (Zenoh too, for remote subscribers).
async fn spawn_cloud_pipeline(
    ctx: &NodeContext,
    robot: &RobotId,
    sensor: &str,
    mut pipeline: Cloud3d,
) -> anyhow::Result<()> {
    let input_key = lidarfleet_proto::keys::cloud(robot, sensor);
    let node = open_node(&format!("preprocess_{robot}_{sensor}_in"))?;
    let output = CloudOutput::open(
        &ctx.session,
        &format!("preprocess_{robot}_{sensor}_out"),
        &topics::labelled(robot, sensor),
        &ctx.metrics,
    )
    .await?;
    let reflected: Counter = Counter::default();
    ctx.metrics.register(
        "lidarfleet_reflected_points",
        "Returns measured through a mirror and reflected to their true positions",
        reflected.clone(),
    );
    let metrics = ctx.metrics.clone();
    let runtime = tokio::runtime::Handle::current();
    let source = format!("lidar/{sensor}");
    let robot = robot.clone();
    std::thread::Builder::new()
        .name("cloud3d".into())
        .spawn(move || {
            // The producer may start after us: retry until its service exists.
            let subscriber = loop {
                match CloudSubscriber::create(&node, &input_key) {
                    Ok(s) => break s,
                    Err(_) => std::thread::sleep(std::time::Duration::from_millis(200)),
                }
            };
            loop {
                let sample = match subscriber.recv_timeout(std::time::Duration::from_millis(500)) {
                    Ok(Some(sample)) => sample,
                    Ok(None) => continue,
                    Err(e) => {
                        tracing::warn!("reading {input_key}: {e}");
                        std::thread::sleep(std::time::Duration::from_millis(200));
                        continue;
                    }
                };
                let cloud = sample.payload();
                if cloud.points().is_empty() {
                    // Nothing to label: counted, and no empty labelled cloud is published that
                    // safety could take for "nothing in the way".
                    metrics
                        .drops
                        .get_or_create(&lidarfleet_bus::metrics::ReasonLabel {
                            stream: input_key.clone(),
                            reason: "empty_cloud".into(),
                        })
                        .inc();
                    continue;
                }
                let started = Instant::now();
                let out = pipeline.process(
                    cloud
                        .points()
                        .iter()
                        .map(lidarfleet_proto::sensors::Point::from),
                    None,
                );
                metrics.observe_stage("cloud3d", started);
                reflected.inc_by(out.reflected as u64);
                for (reason, count) in [
                    ("non_finite", out.dropped_non_finite),
                    ("outlier", out.dropped_outliers),
                ] {
                    if count > 0 {
                        metrics
                            .drops
                            .get_or_create(&lidarfleet_bus::metrics::ReasonLabel {
                                stream: input_key.clone(),
                                reason: reason.into(),
                            })
                            .inc_by(count as u64);
                    }
                }
                let header = Header::new(
                    robot.as_str(),
                    source.clone(),
                    cloud.header.seq,
                    cloud.header.stamp_ns,
                );
                let published = runtime.block_on(output.publish(&header, Frame::Base, |shm| {
                    for p in &out.labelled {
                        let _ = shm.push(ShmPoint::from(p));
                    }
                }));
                if let Err(e) = published {
                    tracing::warn!("labelled cloud not published: {e}");
                }
            }
        })?;
    Ok(())
}
