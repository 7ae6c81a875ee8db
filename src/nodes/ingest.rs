//! `lidarfleet ingest`: real sensors and recorded files onto the bus.
//!
//! Sources (`--source`):
//!
//! - `vlp16-udp:ADDR` — a live Velodyne VLP-16 (default `0.0.0.0:2368`): packets are checked,
//!   grouped into revolutions, and each revolution decoded straight into a loaned shared-memory
//!   cloud; stamped with the host's receive time of its first packet.
//! - `hokuyo:HOST:PORT` — a live Hokuyo on Ethernet speaking SCIP 2.0 (UST-10LX, UTM-30LX-EW;
//!   default address 192.168.0.10:10940): `SCIP2.0`, `PP` for the geometry, `BM`, then `MD`
//!   continuous scans over every step. Each scan is stamped with the sensor's clock mapped onto
//!   the host's (the offset is the smallest seen host-minus-sensor difference, so transport jitter
//!   does not move the stamps; the first few scans, before that minimum is reached, are stamped
//!   up to one transport delay late); ranges under `DMIN` (the sensor's error codes) or over `DMAX` are
//!   no return (`+inf`). A dropped connection is retried every second.
//! - `file:PATH` — a recording, replayed by its timestamps (`--rate 1` real time, `--rate 4`
//!   four times faster, `--rate max` as fast as the transport takes it), `--loop`ed if asked:
//!   VLP-16 raw payloads or pcap/pcapng captures (clouds), KITTI `.bin` and PCD (one cloud,
//!   repeated every `--period-s`), CARMEN logs (scans and odometry), scan CSV (scans).
//!   Replayed messages are stamped with the wall-clock time they go out, keeping their spacing.
//!
//! With `--servo-sweep SERVO`, the scans of `--sensor` are paired with the servo's reported
//! tilts (interpolated at each scan's stamp), turned into 3D with the rig's geometry
//! (`--servo-axis-m`, `--servo-offset-m`), levelled by the mean accelerometer reading over the
//! sweep when the robot's IMU publishes, and sent as one cloud per sweep (a sweep ends where the
//! servo turns back) on `lidar/<sensor>-sweep/cloud`. Scans with no tilt to pair are counted.
//!
//! With `--vibration-window-s`, the process also follows the robot's IMU stream and publishes
//! the standard deviation of vertical acceleration over that window, once a second, as a
//! message (`fleet/<robot>/imu/vibration`) and a gauge.
//!
//! Bad records (a cut packet, a wrong product id, a garbled line, a NaN range) are logged once
//! per reason with their position, counted in `lidarfleet_decode_errors_total{stream, reason}`
//! and skipped. A live sensor silent for `--stale-after-ms` loses its liveliness token
//! (`fleet/<robot>/health/ingest/<sensor>`) and `lidarfleet_sensor_stale{sensor}` goes to 1,
//! until it sends again.

use std::collections::HashSet;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use clap::Args;
use lidarfleet_bus::clock::now_ns;
use lidarfleet_bus::local::HostOutput;
use lidarfleet_bus::metrics::ReasonLabel;
use lidarfleet_bus::shm::CloudOutput;
use lidarfleet_bus::{lifecycle, Metrics, Publisher, Subscriber};
use lidarfleet_formats::velodyne::{Decoder, Packet, RevolutionAssembler, PACKET_BYTES};
use lidarfleet_formats::{carmen, csv, kitti, pcap, pcd};
use lidarfleet_ingest::replay::{Pacer, Rate};
use lidarfleet_ingest::servo::{SweepAssembler, SweepGeometry, TiltTrack};
use lidarfleet_ingest::vibration::VibrationMonitor;
use lidarfleet_ingest::watchdog::{Change, Watchdog};
use lidarfleet_proto::sensors::{LaserScan, Point, Vibration, WheelOdometry};
use lidarfleet_proto::shm::ShmPoint;
use lidarfleet_proto::{keys, topics, Frame, Header, RobotId};
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;

use crate::convert::{guess_format, InputFormat};
use crate::node::{NodeArgs, NodeContext};

#[derive(Debug, Clone, Args)]
pub struct IngestArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    /// `vlp16-udp:ADDR` or `file:PATH` (see `lidarfleet ingest --help`).
    #[arg(long)]
    pub source: Option<String>,
    /// The file's format, when its name does not say.
    #[arg(long)]
    pub from: Option<InputFormat>,
    /// The sensor's name in keys: `fleet/<robot>/lidar/<sensor>/...`.
    #[arg(long, default_value = "front")]
    pub sensor: String,
    /// Replay speed: a multiple of real time, or `max`.
    #[arg(long, default_value = "1")]
    pub rate: Rate,
    /// Replay the file again and again.
    #[arg(long = "loop")]
    pub looping: bool,
    /// Period of a single-cloud file (KITTI, PCD) when looped.
    #[arg(long, default_value_t = 0.1)]
    pub period_s: f64,
    /// A live sensor silent this long is reported stale.
    #[arg(long, default_value_t = 500)]
    pub stale_after_ms: u64,
    /// CARMEN `FLASER` ranges at or above this are no return.
    #[arg(long, default_value_t = 81.83)]
    pub flaser_max_range_m: f64,
    /// Follow the robot's IMU and publish its vertical vibration over this window.
    #[arg(long)]
    pub vibration_window_s: Option<f64>,
    /// Assemble the scans of `--sensor` into one 3D cloud per sweep of this servo (its angles on
    /// `fleet/<robot>/servo/<servo>/angle`), published as `lidar/<sensor>-sweep/cloud`.
    #[arg(long)]
    pub servo_sweep: Option<String>,
    /// The servo axis in the base frame, metres: x,y,z.
    #[arg(long, value_delimiter = ',', default_value = "0,0,0.5")]
    pub servo_axis_m: Vec<f64>,
    /// The LiDAR's optical centre relative to the servo axis at tilt 0, metres: x,y,z.
    #[arg(long, value_delimiter = ',', default_value = "0,0,0")]
    pub servo_offset_m: Vec<f64>,
}

/// Logs why a background task ended: quietly when its session closed (shutdown), loudly else.
fn task_ended(task: &str, error: &anyhow::Error) {
    if matches!(
        error.downcast_ref::<lidarfleet_bus::BusError>(),
        Some(lidarfleet_bus::BusError::Closed(_))
    ) {
        tracing::debug!("{task}: {error:#}");
    } else {
        tracing::error!("{task} stopped: {error:#}");
    }
}

/// Counts and logs (once per reason) the bad records of one stream.
struct BadInput {
    metrics: Metrics,
    stream: String,
    logged: HashSet<&'static str>,
}

impl BadInput {
    fn new(metrics: &Metrics, stream: String) -> Self {
        Self {
            metrics: metrics.clone(),
            stream,
            logged: HashSet::new(),
        }
    }

    fn record(&mut self, reason: &'static str, error: &dyn std::fmt::Display) {
        self.metrics
            .decode_errors
            .get_or_create(&ReasonLabel {
                stream: self.stream.clone(),
                reason: reason.into(),
            })
            .inc();
        if self.logged.insert(reason) {
            tracing::warn!(
                stream = self.stream,
                reason,
                "skipped: {error} (further ones are only counted)"
            );
        }
    }
}

pub async fn run(ctx: NodeContext, args: IngestArgs) -> anyhow::Result<()> {
    let robot: RobotId = args.node.member("ingest").parse().context("--robot")?;
    if let Some(window) = args.vibration_window_s {
        if !(window > 0.0 && window.is_finite()) {
            bail!("--vibration-window-s must be positive, not {window}");
        }
        let ctx = ctx.clone();
        let robot = robot.clone();
        tokio::spawn(async move {
            if let Err(e) = vibration(ctx, robot, window).await {
                task_ended("vibration", &e);
            }
        });
    }
    if let Some(servo) = args.servo_sweep.clone() {
        let [ax, ay, az] = args.servo_axis_m[..] else {
            bail!("--servo-axis-m takes x,y,z")
        };
        let [ox, oy, oz] = args.servo_offset_m[..] else {
            bail!("--servo-offset-m takes x,y,z")
        };
        let geometry = SweepGeometry {
            axis_m: [ax, ay, az],
            lidar_offset_m: [ox, oy, oz],
        };
        let (ctx, robot, sensor) = (ctx.clone(), robot.clone(), args.sensor.clone());
        tokio::spawn(async move {
            if let Err(e) = servo_sweep(ctx, robot, sensor, servo, geometry).await {
                task_ended("servo sweep", &e);
            }
        });
    }
    match args.source.as_deref() {
        None => std::future::pending().await,
        Some(source) => match source.split_once(':') {
            Some(("vlp16-udp", addr)) => vlp16_udp(&ctx, &robot, &args, addr).await,
            Some(("hokuyo", addr)) => hokuyo(&ctx, &robot, &args, addr).await,
            Some(("file", path)) => replay(&ctx, &robot, &args, PathBuf::from(path)).await,
            _ => {
                bail!("--source {source:?}: expected vlp16-udp:ADDR, hokuyo:HOST:PORT or file:PATH")
            }
        },
    }
}

/// Publishes the revolution's packets as one cloud, decoded in place into shared memory.
async fn publish_revolution(
    output: &CloudOutput,
    decoder: &Decoder,
    header: &Header,
    packets: &[[u8; PACKET_BYTES]],
) -> anyhow::Result<usize> {
    Ok(output
        .publish(header, Frame::Sensor, |cloud| {
            for (i, bytes) in packets.iter().enumerate() {
                // Packets were checked when they arrived.
                if let Ok(packet) = Packet::parse(bytes, i as u64) {
                    decoder.decode(&packet, |p| {
                        let _ = cloud.push(ShmPoint::from(&p));
                    });
                }
            }
        })
        .await?)
}

async fn vlp16_udp(
    ctx: &NodeContext,
    robot: &RobotId,
    args: &IngestArgs,
    addr: &str,
) -> anyhow::Result<()> {
    let socket = tokio::net::UdpSocket::bind(addr)
        .await
        .with_context(|| format!("binding {addr}"))?;
    tracing::info!(addr = %socket.local_addr()?, "listening for VLP-16 packets");
    let topic = topics::cloud(robot, &args.sensor);
    let output = CloudOutput::open(
        &ctx.session,
        &format!("ingest_{robot}_{}", args.sensor),
        &topic,
        &ctx.metrics,
    )
    .await?;
    let mut bad = BadInput::new(&ctx.metrics, topic.key().to_string());
    let mut health = Health::new(ctx, robot, &args.sensor, args.stale_after_ms);
    let decoder = Decoder::default();
    let mut assembler = RevolutionAssembler::default();
    let (mut seq, mut packet_index, mut first_stamp) = (0u64, 0u64, None);
    let mut buffer = vec![0u8; 65_536];
    let mut check = tokio::time::interval(Duration::from_millis((args.stale_after_ms / 4).max(10)));
    loop {
        tokio::select! {
            received = socket.recv(&mut buffer) => {
                let len = received.context("receiving from the VLP-16 socket")?;
                let index = packet_index;
                packet_index += 1;
                let packet = match Packet::parse(&buffer[..len], index) {
                    Ok(packet) => packet,
                    Err(e) => {
                        bad.record(e.reason(), &e);
                        continue;
                    }
                };
                health.heard(&ctx.session).await?;
                first_stamp.get_or_insert_with(now_ns);
                if let Some(revolution) = assembler.push(&packet) {
                    let header = Header::new(robot.as_str(), format!("lidar/{}", args.sensor), seq, first_stamp.take().unwrap_or_else(now_ns));
                    seq += 1;
                    let decode_started = Instant::now();
                    publish_revolution(&output, &decoder, &header, &revolution).await?;
                    ctx.metrics.observe_stage("vlp16_revolution", decode_started);
                }
            }
            _ = check.tick() => health.check(),
        }
    }
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, prometheus_client::encoding::EncodeLabelSet)]
struct StreamSensor {
    sensor: String,
}

type SensorGauge = Gauge<f64, std::sync::atomic::AtomicU64>;

/// Registers the gauge family `name` and returns its member for `sensor`.
fn sensor_gauge(ctx: &NodeContext, name: &str, help: &str, sensor: String) -> SensorGauge {
    let family: Family<StreamSensor, SensorGauge> = Family::default();
    ctx.metrics.register(name, help, family.clone());
    let gauge = family.get_or_create(&StreamSensor { sensor }).clone();
    gauge
}

/// One thing to publish from a file, at its file time.
enum Item {
    Revolution(Vec<[u8; PACKET_BYTES]>),
    Cloud(Vec<Point>),
    Scan(LaserScan),
    Odometry(WheelOdometry),
}

/// Everything a file holds, with file times in ns, and the bad records' errors.
fn load(
    args: &IngestArgs,
    robot: &RobotId,
    path: &PathBuf,
    bad: &mut BadInput,
) -> anyhow::Result<Vec<(u64, Item)>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let format = match args.from {
        Some(format) => format,
        None => guess_format(path, &bytes)?,
    };
    let source = format!("lidar/{}", args.sensor);
    let mut items = Vec::new();
    let mut packets = |payloads: Vec<(u64, Vec<u8>)>, bad: &mut BadInput| {
        let mut assembler = RevolutionAssembler::default();
        let mut revolution_start = None;
        for (index, (stamp, payload)) in payloads.into_iter().enumerate() {
            match Packet::parse(&payload, index as u64) {
                Ok(packet) => {
                    let start = *revolution_start.get_or_insert(stamp);
                    if let Some(revolution) = assembler.push(&packet) {
                        items.push((start, Item::Revolution(revolution)));
                        revolution_start = None;
                    }
                }
                Err(e) => bad.record(e.reason(), &e),
            }
        }
        if let Some(revolution) = assembler.finish() {
            items.push((revolution_start.unwrap_or(0), Item::Revolution(revolution)));
        }
    };
    match format {
        InputFormat::Vlp16Raw => {
            if bytes.len() % PACKET_BYTES != 0 {
                bad.record(
                    "cut_packet",
                    &format!(
                        "the file ends {} bytes into a packet",
                        bytes.len() % PACKET_BYTES
                    ),
                );
            }
            // No host times in a raw dump: the sensor's microseconds past the hour, unwrapped.
            let mut hour = 0u64;
            let mut last = None;
            let payloads = bytes
                .chunks_exact(PACKET_BYTES)
                .map(|chunk| {
                    let micros = u64::from(u32::from_le_bytes([
                        chunk[1200],
                        chunk[1201],
                        chunk[1202],
                        chunk[1203],
                    ]));
                    if last.is_some_and(|l| micros + 1_800_000_000 < l) {
                        hour += 3_600_000_000;
                    }
                    last = Some(micros);
                    ((hour + micros) * 1000, chunk.to_vec())
                })
                .collect();
            packets(payloads, bad);
        }
        InputFormat::Vlp16Pcap => {
            let mut payloads = Vec::new();
            for datagram in pcap::udp_datagrams(&bytes, lidarfleet_formats::velodyne::DATA_PORT)? {
                match datagram {
                    Ok(d) => payloads.push((d.stamp_ns, d.payload)),
                    Err(e) => bad.record("cut_capture", &e),
                }
            }
            packets(payloads, bad);
        }
        InputFormat::Kitti => items.push((
            0,
            Item::Cloud(kitti::parse(&bytes).with_context(|| path.display().to_string())?),
        )),
        InputFormat::Pcd => items.push((
            0,
            Item::Cloud(
                pcd::read(&bytes)
                    .with_context(|| path.display().to_string())?
                    .points,
            ),
        )),
        InputFormat::Csv => {
            for row in csv::read(&String::from_utf8_lossy(&bytes)) {
                match row {
                    Ok(row) => items.push((
                        row.stamp_ns,
                        Item::Scan(LaserScan {
                            header: Header::new(robot.as_str(), source.clone(), 0, 0),
                            angle_min_rad: row.angle_min_rad as f32,
                            angle_increment_rad: row.angle_increment_rad as f32,
                            time_increment_s: 0.0,
                            range_min_m: row.range_min_m as f32,
                            range_max_m: row.range_max_m as f32,
                            ranges_m: row.ranges_m.iter().map(|r| *r as f32).collect(),
                            intensities: Vec::new(),
                        }),
                    )),
                    Err(e) => bad.record("bad_csv_row", &e),
                }
            }
        }
        InputFormat::Carmen => {
            let text = String::from_utf8_lossy(&bytes);
            for record in carmen::read(text.as_bytes()) {
                match record {
                    Ok(carmen::Record::Laser(scan)) => {
                        let stamp = (scan.timestamp_s * 1e9) as u64;
                        let max = scan.max_range_m.unwrap_or(args.flaser_max_range_m);
                        items.push((
                            stamp,
                            Item::Scan(LaserScan {
                                header: Header::new(robot.as_str(), source.clone(), 0, 0),
                                angle_min_rad: scan.angle_min_rad as f32,
                                angle_increment_rad: scan.angle_increment_rad as f32,
                                time_increment_s: 0.0,
                                range_min_m: 0.0,
                                range_max_m: max as f32,
                                ranges_m: scan
                                    .ranges_m
                                    .iter()
                                    .map(|r| if *r >= max { f32::INFINITY } else { *r as f32 })
                                    .collect(),
                                intensities: Vec::new(),
                            }),
                        ));
                        let o = scan.odometry;
                        items.push((
                            stamp,
                            Item::Odometry(WheelOdometry {
                                header: Header::new(robot.as_str(), "odom", 0, 0),
                                x_m: o.x_m,
                                y_m: o.y_m,
                                yaw_rad: o.theta_rad,
                                linear_mps: 0.0,
                                angular_radps: 0.0,
                            }),
                        ));
                    }
                    Ok(carmen::Record::Odometry(odometry)) => {
                        let o = odometry.pose;
                        items.push((
                            (odometry.timestamp_s * 1e9) as u64,
                            Item::Odometry(WheelOdometry {
                                header: Header::new(robot.as_str(), "odom", 0, 0),
                                x_m: o.x_m,
                                y_m: o.y_m,
                                yaw_rad: o.theta_rad,
                                linear_mps: odometry.linear_mps,
                                angular_radps: odometry.angular_radps,
                            }),
                        ));
                    }
                    Err(e) => bad.record(e.reason(), &e),
                }
            }
        }
    }
    Ok(items)
}

async fn replay(
    ctx: &NodeContext,
    robot: &RobotId,
    args: &IngestArgs,
    path: PathBuf,
) -> anyhow::Result<()> {
    let cloud_topic = topics::cloud(robot, &args.sensor);
    let mut bad = BadInput::new(&ctx.metrics, format!("file:{}", path.display()));
    let items = load(args, robot, &path, &mut bad)?;
    if items.is_empty() {
        bail!("{} holds nothing to publish", path.display());
    }
    let single_cloud = items.len() == 1 && matches!(items[0].1, Item::Cloud(_));
    let output = CloudOutput::open(
        &ctx.session,
        &format!("ingest_{robot}_{}", args.sensor),
        &cloud_topic,
        &ctx.metrics,
    )
    .await?;
    let scans = HostOutput::open(
        &ctx.session,
        &format!("ingest_{robot}_{}_scan", args.sensor),
        &topics::scan(robot, &args.sensor),
        &ctx.metrics,
    )
    .await?;
    let odometry = Publisher::declare(&ctx.session, &topics::odometry(robot), &ctx.metrics).await?;
    let decoder = Decoder::default();
    let mut pacer = Pacer::new(args.rate);
    let (mut cloud_seq, mut scan_seq, mut odom_seq) = (0u64, 0u64, 0u64);
    let progress = (std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .then(|| indicatif::ProgressBar::new(items.len() as u64));
    tracing::info!(file = %path.display(), records = items.len(), "replaying");
    loop {
        let started = tokio::time::Instant::now();
        pacer.restart();
        for (k, (file_ns, item)) in items.iter().enumerate() {
            let due = if single_cloud {
                Duration::ZERO
            } else {
                pacer.due_after_start(*file_ns)
            };
            tokio::time::sleep_until(started + due).await;
            let stamp = now_ns();
            match item {
                Item::Revolution(packets) => {
                    let header = Header::new(
                        robot.as_str(),
                        format!("lidar/{}", args.sensor),
                        cloud_seq,
                        stamp,
                    );
                    publish_revolution(&output, &decoder, &header, packets).await?;
                    cloud_seq += 1;
                }
                Item::Cloud(points) => {
                    let header = Header::new(
                        robot.as_str(),
                        format!("lidar/{}", args.sensor),
                        cloud_seq,
                        stamp,
                    );
                    output
                        .publish(&header, Frame::Sensor, |cloud| {
                            for p in points.iter().take(lidarfleet_proto::shm::CLOUD_CAPACITY) {
                                let _ = cloud.push(ShmPoint::from(p));
                            }
                        })
                        .await?;
                    cloud_seq += 1;
                }
                Item::Scan(scan) => {
                    let mut scan = scan.clone();
                    scan.header.seq = scan_seq;
                    scan.header.stamp_ns = stamp;
                    scan_seq += 1;
                    match lidarfleet_proto::encode(&scan) {
                        Ok(bytes) => scans.put_encoded(bytes).await?,
                        Err(e) => bad.record("invalid_scan", &e),
                    }
                }
                Item::Odometry(o) => {
                    let mut o = o.clone();
                    o.header.seq = odom_seq;
                    o.header.stamp_ns = stamp;
                    odom_seq += 1;
                    odometry.put(&o).await?;
                }
            }
            if let Some(bar) = &progress {
                bar.set_position(k as u64 + 1);
            }
        }
        if pacer.backwards > 0 {
            bad.record(
                "timestamp_backwards",
                &format!(
                    "{} records stamped before their predecessor",
                    pacer.backwards
                ),
            );
            pacer.backwards = 0;
        }
        if !args.looping {
            break;
        }
        if single_cloud {
            tokio::time::sleep(Duration::from_secs_f64(args.period_s.max(0.001))).await;
        }
    }
    if let Some(bar) = progress {
        bar.finish();
    }
    tracing::info!(
        clouds = cloud_seq,
        scans = scan_seq,
        odometry = odom_seq,
        "replay done"
    );
    // Let subscribers drain before the session closes.
    tokio::time::sleep(Duration::from_millis(200)).await;
    Ok(())
}

async fn vibration(ctx: NodeContext, robot: RobotId, window_s: f64) -> anyhow::Result<()> {
    let mut imu = Subscriber::declare(&ctx.session, &topics::imu(&robot), &ctx.metrics).await?;
    let publisher =
        Publisher::declare(&ctx.session, &topics::vibration(&robot), &ctx.metrics).await?;
    let gauge = sensor_gauge(
        &ctx,
        "lidarfleet_imu_vertical_accel_std_mps2",
        "Standard deviation of vertical acceleration over the window",
        format!("{robot}/imu"),
    );
    let mut monitor = VibrationMonitor::new(window_s);
    let mut latest = None;
    let mut seq = 0;
    let mut every_second = tokio::time::interval(Duration::from_secs(1));
    loop {
        tokio::select! {
            received = imu.recv() => {
                let m = received?.message;
                if let Some(v) = monitor.push(m.header.stamp_ns, m.linear_acceleration_mps2[2]) {
                    latest = Some(v);
                }
            }
            _ = every_second.tick() => {
                let Some(v) = latest else { continue };
                gauge.set(v.std_mps2);
                publisher.put(&Vibration {
                    header: Header::new(robot.as_str(), "imu/vibration", seq, now_ns()),
                    window_s: window_s as f32,
                    samples: v.samples as u32,
                    vertical_accel_mean_mps2: v.mean_mps2,
                    vertical_accel_std_mps2: v.std_mps2,
                }).await?;
                seq += 1;
            }
        }
    }
}

/// One live sensor's health: its watchdog, its `lidarfleet_sensor_stale` gauge and its
/// liveliness token, held only while it sends.
struct Health {
    watchdog: Watchdog,
    stale: SensorGauge,
    key: String,
    token: Option<zenoh::liveliness::LivelinessToken>,
    started: Instant,
}

impl Health {
    fn new(ctx: &NodeContext, robot: &RobotId, sensor: &str, stale_after_ms: u64) -> Self {
        let stale = sensor_gauge(
            ctx,
            "lidarfleet_sensor_stale",
            "1 while a live sensor has been silent longer than its limit",
            format!("{robot}/lidar/{sensor}"),
        );
        stale.set(1.0);
        Self {
            watchdog: Watchdog::new(Duration::from_millis(stale_after_ms)),
            stale,
            key: keys::health(robot, &format!("ingest/lidar/{sensor}")),
            token: None,
            started: Instant::now(),
        }
    }

    async fn heard(&mut self, session: &zenoh::Session) -> anyhow::Result<()> {
        if self.watchdog.feed(self.started.elapsed()) == Change::BecameFresh {
            self.stale.set(0.0);
            self.token = Some(lifecycle::declare_alive(session, &self.key).await?);
            tracing::info!(key = self.key, "sensor is sending");
        }
        Ok(())
    }

    fn check(&mut self) {
        if self.watchdog.check(self.started.elapsed()) == Change::BecameStale {
            self.stale.set(1.0);
            self.token = None;
            tracing::warn!(key = self.key, "sensor silent: stale");
        }
    }
}

/// A SCIP connection: sends commands, splits what comes back into response blocks.
struct Scip {
    stream: tokio::net::TcpStream,
    splitter: lidarfleet_ingest::scip::BlockSplitter,
    buffer: Vec<u8>,
}

impl Scip {
    /// Sends `command` and returns its response (the scanner answers in order).
    async fn exchange(
        &mut self,
        command: &str,
    ) -> anyhow::Result<lidarfleet_ingest::scip::Response> {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        self.stream.write_all(command.as_bytes()).await?;
        loop {
            if let Some(block) = self.splitter.next_block() {
                let lines: Vec<&[u8]> = block.iter().map(Vec::as_slice).collect();
                return Ok(lidarfleet_ingest::scip::Response::parse(&lines)?);
            }
            let n =
                tokio::time::timeout(Duration::from_secs(2), self.stream.read(&mut self.buffer))
                    .await
                    .context("the Hokuyo did not answer")??;
            anyhow::ensure!(n > 0, "the Hokuyo closed the connection");
            self.splitter.push(&self.buffer[..n]);
        }
    }

    /// Switches to SCIP 2.0, reads the geometry, turns the laser on and starts continuous scans.
    async fn start(&mut self) -> anyhow::Result<lidarfleet_ingest::scip::Parameters> {
        use lidarfleet_ingest::scip::{md_command, Parameters};
        // A scanner already in SCIP 2.0 refuses the switch; either way it is in 2.0 afterwards.
        let _ = self.exchange("SCIP2.0\n").await;
        let parameters =
            Parameters::from_response(self.exchange("PP\n").await?.expect_status(&["00"])?)?;
        self.exchange("BM\n").await?.expect_status(&["00", "02"])?;
        self.exchange(&md_command(parameters.first_step, parameters.last_step, 0))
            .await?
            .expect_status(&["00"])?;
        Ok(parameters)
    }
}

/// The sensor's 24-bit millisecond clock, unwrapped and mapped onto the host's: the offset is the
/// smallest host-minus-sensor difference seen, so transport delays do not move the stamps.
#[derive(Debug, Default)]
struct SensorClock {
    wraps: u64,
    last_ms: Option<u32>,
    offset_ns: Option<i128>,
    last_stamp_ns: u64,
}

impl SensorClock {
    fn stamp_ns(&mut self, sensor_ms: u32, host_ns: u64) -> u64 {
        if self
            .last_ms
            .is_some_and(|last| sensor_ms < last && last - sensor_ms > 1 << 23)
        {
            self.wraps += 1;
        }
        self.last_ms = Some(sensor_ms);
        let sensor_ns = i128::from((self.wraps << 24) + u64::from(sensor_ms)) * 1_000_000;
        let offset = self.offset_ns.map_or(i128::from(host_ns) - sensor_ns, |o| {
            o.min(i128::from(host_ns) - sensor_ns)
        });
        self.offset_ns = Some(offset);
        // A shrinking offset must not make a stamp earlier than the one before it.
        let stamp = ((sensor_ns + offset).max(0) as u64).max(self.last_stamp_ns);
        self.last_stamp_ns = stamp;
        stamp
    }
}

async fn hokuyo(
    ctx: &NodeContext,
    robot: &RobotId,
    args: &IngestArgs,
    addr: &str,
) -> anyhow::Result<()> {
    use lidarfleet_ingest::scip::{BlockSplitter, Response, Scan};
    use tokio::io::AsyncReadExt;

    let topic = topics::scan(robot, &args.sensor);
    let scans = HostOutput::open(
        &ctx.session,
        &format!("ingest_{robot}_{}_scan", args.sensor),
        &topic,
        &ctx.metrics,
    )
    .await?;
    let mut bad = BadInput::new(&ctx.metrics, topic.key().to_string());
    let mut health = Health::new(ctx, robot, &args.sensor, args.stale_after_ms);
    let mut seq = 0u64;
    let mut check = tokio::time::interval(Duration::from_millis((args.stale_after_ms / 4).max(10)));
    loop {
        let stream = match tokio::net::TcpStream::connect(addr).await {
            Ok(stream) => stream,
            Err(e) => {
                tracing::warn!("connecting to the Hokuyo at {addr}: {e}; retrying in 1 s");
                health.check();
                tokio::time::sleep(Duration::from_secs(1)).await;
                continue;
            }
        };
        let mut scip = Scip {
            stream,
            splitter: BlockSplitter::default(),
            buffer: vec![0u8; 16_384],
        };
        let parameters = match scip.start().await {
            Ok(p) => p,
            Err(e) => {
                tracing::warn!("setting up the Hokuyo at {addr}: {e:#}; retrying in 1 s");
                tokio::time::sleep(Duration::from_secs(1)).await;
                continue;
            }
        };
        tracing::info!(?parameters, "Hokuyo streaming");
        let increment = std::f64::consts::TAU / f64::from(parameters.steps_per_turn);
        let scan_period_s = 60.0 / f64::from(parameters.scans_per_minute.max(1));
        let beams = (parameters.last_step - parameters.first_step + 1) as usize;
        let mut clock = SensorClock::default();
        loop {
            while let Some(block) = scip.splitter.next_block() {
                let lines: Vec<&[u8]> = block.iter().map(Vec::as_slice).collect();
                let scan = Response::parse(&lines).and_then(|r| {
                    r.expect_status(&["99"])?;
                    Scan::from_response(&r)
                });
                let scan = match scan {
                    Ok(scan) if scan.ranges_mm.len() == beams => scan,
                    Ok(scan) => {
                        bad.record(
                            "beam_count",
                            &format!("{} ranges, {beams} expected", scan.ranges_mm.len()),
                        );
                        continue;
                    }
                    Err(e) => {
                        bad.record(e.reason(), &e);
                        continue;
                    }
                };
                let stamp_ns = clock.stamp_ns(scan.timestamp_ms, now_ns());
                let in_limits =
                    |mm: u32| mm >= parameters.min_range_mm && mm <= parameters.max_range_mm;
                let message = LaserScan {
                    header: Header::new(
                        robot.as_str(),
                        format!("lidar/{}", args.sensor),
                        seq,
                        stamp_ns,
                    ),
                    angle_min_rad: parameters.angle_rad(parameters.first_step) as f32,
                    angle_increment_rad: increment as f32,
                    time_increment_s: (scan_period_s / f64::from(parameters.steps_per_turn)) as f32,
                    range_min_m: parameters.min_range_mm as f32 / 1000.0,
                    range_max_m: parameters.max_range_mm as f32 / 1000.0,
                    ranges_m: scan
                        .ranges_mm
                        .iter()
                        .map(|mm| {
                            if in_limits(*mm) {
                                *mm as f32 / 1000.0
                            } else {
                                f32::INFINITY
                            }
                        })
                        .collect(),
                    intensities: Vec::new(),
                };
                seq += 1;
                health.heard(&ctx.session).await?;
                scans.put(&message).await?;
            }
            if scip.splitter.pending() > 1 << 20 {
                bad.record(
                    "unterminated",
                    &"over 1 MiB without the end of a response; resynchronising",
                );
                scip.splitter = BlockSplitter::default();
            }
            tokio::select! {
                read = scip.stream.read(&mut scip.buffer) => match read {
                    Ok(n) if n > 0 => scip.splitter.push(&scip.buffer[..n]),
                    other => {
                        tracing::warn!("the Hokuyo connection ended ({other:?}); reconnecting");
                        break;
                    }
                },
                _ = check.tick() => health.check(),
            }
        }
    }
}

async fn servo_sweep(
    ctx: NodeContext,
    robot: RobotId,
    sensor: String,
    servo: String,
    geometry: SweepGeometry,
) -> anyhow::Result<()> {
    let mut scans =
        Subscriber::declare(&ctx.session, &topics::scan(&robot, &sensor), &ctx.metrics).await?;
    let mut angles = Subscriber::declare(
        &ctx.session,
        &topics::servo_angle(&robot, &servo),
        &ctx.metrics,
    )
    .await?;
    let mut imu = Subscriber::declare(&ctx.session, &topics::imu(&robot), &ctx.metrics).await?;
    let topic = topics::cloud(&robot, &format!("{sensor}-sweep"));
    let output = CloudOutput::open(
        &ctx.session,
        &format!("ingest_{robot}_{sensor}_sweep"),
        &topic,
        &ctx.metrics,
    )
    .await?;
    let mut bad = BadInput::new(&ctx.metrics, topic.key().to_string());
    let mut track = TiltTrack::default();
    let mut assembler = SweepAssembler::new(geometry);
    // Scans wait until the servo has reported past their stamp, so that their tilt interpolates.
    let mut waiting: std::collections::VecDeque<LaserScan> = std::collections::VecDeque::new();
    let (mut gravity_sum, mut gravity_samples) = ([0.0f64; 3], 0u32);
    let (mut seq, mut sweep_start) = (0u64, None);
    loop {
        tokio::select! {
            scan = scans.recv() => waiting.push_back(scan?.message),
            accel = imu.recv() => {
                let a = accel?.message.linear_acceleration_mps2;
                for k in 0..3 {
                    gravity_sum[k] += a[k];
                }
                gravity_samples += 1;
            }
            angle = angles.recv() => {
                let angle = angle?.message;
                let turned = track.push(angle.header.stamp_ns, angle.tilt_rad);
                while waiting.front().is_some_and(|s| s.header.stamp_ns <= angle.header.stamp_ns) {
                    let Some(scan) = waiting.pop_front() else { break };
                    match track.at(scan.header.stamp_ns) {
                        Some(tilt) => {
                            sweep_start.get_or_insert(scan.header.stamp_ns);
                            if let Err(e) = assembler.add(tilt, &scan) {
                                bad.record("bad_tilt", &e);
                            }
                        }
                        None => bad.record("no_tilt", &format!("scan {} has no servo angle near its stamp", scan.header.seq)),
                    }
                }
                if waiting.len() > 256 {
                    bad.record("no_tilt", &"scans arrive but the servo reports nothing; dropping the oldest");
                    waiting.pop_front();
                }
                if turned {
                    let gravity = (gravity_samples > 0).then(|| gravity_sum.map(|g| g / f64::from(gravity_samples)));
                    let points = match assembler.finish(gravity) {
                        Ok(points) => points,
                        Err(e) => {
                            bad.record("bad_gravity", &e);
                            continue;
                        }
                    };
                    (gravity_sum, gravity_samples) = ([0.0; 3], 0);
                    if points.is_empty() {
                        continue;
                    }
                    let header = Header::new(robot.as_str(), format!("lidar/{sensor}-sweep"), seq, sweep_start.take().unwrap_or_else(now_ns));
                    seq += 1;
                    output
                        .publish(&header, Frame::Base, |cloud| {
                            for p in points.iter().take(lidarfleet_proto::shm::CLOUD_CAPACITY) {
                                let _ = cloud.push(ShmPoint::from(p));
                            }
                        })
                        .await?;
                }
            }
        }
    }
}
