//! `lidarfleet record` and `lidarfleet replay`: every stream under `fleet/**` to and from MCAP.
//!
//! Each stream is written twice:
//!
//! - on its own key, the exact bytes that crossed the bus (schema `lidarfleet.<kind>`, message
//!   encoding `lidarfleet-postcard`, schema version in the channel's metadata): `replay` plays
//!   these back, so a replay is what was recorded, to the byte (restamped on the wall clock);
//! - where a Foxglove well-known schema fits, a view on `foxglove/<key>` in JSON
//!   (`foxglove.LaserScan`, `foxglove.PointCloud`, `foxglove.PoseInFrame`), so that the file opens
//!   in Foxglove with no plugin. In the LaserScan view a range with no return is written as 0
//!   (JSON has no infinity); the exact channel keeps `+inf`.
//!
//! Log time is when the recorder received the message; publish time its acquisition stamp.
//! Chunks are zstd-compressed. The file is completed (summary, footer) when the recorder stops,
//! by `--duration-s`, SIGINT or SIGTERM.

use std::collections::HashMap;
use std::io::BufWriter;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use base64::Engine;
use clap::Args;
use lidarfleet_bus::clock::now_ns;
use lidarfleet_bus::metrics::ReasonLabel;
use lidarfleet_bus::shm::CloudOutput;
use lidarfleet_bus::typed::RawSubscriber;
use lidarfleet_ingest::replay::{Pacer, Rate};
use lidarfleet_proto::localisation::{Pose2, PoseEstimate};
use lidarfleet_proto::sensors::{LaserScan, PointCloud};
use lidarfleet_proto::sim::GroundTruthPose;
use lidarfleet_proto::{
    decode, keys, peek_header, restamp, DeliveryClass, MessageKind, Topic, SCHEMA_VERSION,
};
use serde_json::json;

use crate::node::NodeContext;

/// Message encoding of the exact channels.
pub const NATIVE_ENCODING: &str = "lidarfleet-postcard";

#[derive(Debug, Clone, Args)]
pub struct RecordArgs {
    #[command(flatten)]
    pub node: crate::node::NodeArgs,
    /// The MCAP file to write.
    pub output: PathBuf,
    /// Key expression to record.
    #[arg(long, default_value = "fleet/**")]
    pub keys: String,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Leave out the Foxglove views.
    #[arg(long)]
    pub no_foxglove: bool,
}

#[derive(Debug, Clone, Args)]
pub struct ReplayArgs {
    #[command(flatten)]
    pub node: crate::node::NodeArgs,
    /// The MCAP file recorded by `lidarfleet record`.
    pub input: PathBuf,
    /// A multiple of real time, or `max`.
    #[arg(long, default_value = "1")]
    pub rate: Rate,
    #[arg(long = "loop")]
    pub looping: bool,
    /// Before starting, wait up to this long for a subscriber of any recorded key to appear, so
    /// that the first messages are not sent to nobody.
    #[arg(long, default_value_t = 3.0)]
    pub wait_s: f64,
}

fn stamp_json(stamp_ns: u64) -> serde_json::Value {
    json!({"sec": stamp_ns / 1_000_000_000, "nsec": stamp_ns % 1_000_000_000})
}

fn pose_json(pose: &Pose2) -> serde_json::Value {
    let (s, c) = (pose.yaw_rad / 2.0).sin_cos();
    json!({"position": {"x": pose.x_m, "y": pose.y_m, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": s, "w": c}})
}

const IDENTITY_POSE: &str =
    r#"{"position":{"x":0,"y":0,"z":0},"orientation":{"x":0,"y":0,"z":0,"w":1}}"#;

/// A Foxglove view of a message, if a well-known schema fits: (schema name, JSON).
fn foxglove_view(kind: MessageKind, bytes: &[u8]) -> Option<(&'static str, serde_json::Value)> {
    let identity: serde_json::Value = serde_json::from_str(IDENTITY_POSE).ok()?;
    match kind {
        MessageKind::LaserScan => {
            let scan: LaserScan = decode(bytes).ok()?;
            let end = scan.angle_min_rad
                + scan.angle_increment_rad * scan.ranges_m.len().saturating_sub(1) as f32;
            Some((
                "foxglove.LaserScan",
                json!({
                    "timestamp": stamp_json(scan.header.stamp_ns),
                    "frame_id": format!("{}/{}", scan.header.robot, scan.header.source),
                    "pose": identity,
                    "start_angle": scan.angle_min_rad,
                    "end_angle": end,
                    "ranges": scan.ranges_m.iter().map(|r| if r.is_finite() { *r } else { 0.0 }).collect::<Vec<f32>>(),
                    "intensities": scan.intensities,
                }),
            ))
        }
        MessageKind::PointCloud => {
            let cloud: PointCloud = decode(bytes).ok()?;
            let mut data = Vec::with_capacity(cloud.points.len() * 20);
            for p in &cloud.points {
                for v in [p.x_m, p.y_m, p.z_m, p.intensity] {
                    data.extend(v.to_le_bytes());
                }
                data.extend(p.ring.to_le_bytes());
                data.push(p.label as u8);
                data.push(0);
            }
            // foxglove.PackedElementField numeric types: UINT8 1, UINT16 3, FLOAT32 7.
            let field = |name: &str, offset: u32, kind: u32| json!({"name": name, "offset": offset, "type": kind});
            Some((
                "foxglove.PointCloud",
                json!({
                    "timestamp": stamp_json(cloud.header.stamp_ns),
                    "frame_id": format!("{}/{}", cloud.header.robot, cloud.header.source),
                    "pose": identity,
                    "point_stride": 20,
                    "fields": [field("x", 0, 7), field("y", 4, 7), field("z", 8, 7), field("intensity", 12, 7), field("ring", 16, 3), field("label", 18, 1)],
                    "data": base64::engine::general_purpose::STANDARD.encode(&data),
                }),
            ))
        }
        MessageKind::PoseEstimate => {
            let pose: PoseEstimate = decode(bytes).ok()?;
            Some((
                "foxglove.PoseInFrame",
                json!({"timestamp": stamp_json(pose.header.stamp_ns), "frame_id": "map", "pose": pose_json(&pose.pose)}),
            ))
        }
        MessageKind::GroundTruthPose => {
            let truth: GroundTruthPose = decode(bytes).ok()?;
            Some((
                "foxglove.PoseInFrame",
                json!({"timestamp": stamp_json(truth.header.stamp_ns), "frame_id": "map", "pose": pose_json(&truth.pose)}),
            ))
        }
        _ => None,
    }
}

/// JSON Schemas of the Foxglove views (the fields this recorder writes).
fn foxglove_schema(name: &str) -> String {
    let time = json!({"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}});
    let vector = json!({"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}});
    let quaternion = json!({"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}}});
    let pose =
        json!({"type": "object", "properties": {"position": vector, "orientation": quaternion}});
    let numbers = json!({"type": "array", "items": {"type": "number"}});
    let properties = match name {
        "foxglove.LaserScan" => {
            json!({"timestamp": time, "frame_id": {"type": "string"}, "pose": pose, "start_angle": {"type": "number"}, "end_angle": {"type": "number"}, "ranges": numbers, "intensities": numbers})
        }
        "foxglove.PointCloud" => {
            json!({"timestamp": time, "frame_id": {"type": "string"}, "pose": pose, "point_stride": {"type": "integer"},
            "fields": {"type": "array", "items": {"type": "object", "properties": {"name": {"type": "string"}, "offset": {"type": "integer"}, "type": {"type": "integer"}}}},
            "data": {"type": "string", "contentEncoding": "base64"}})
        }
        _ => json!({"timestamp": time, "frame_id": {"type": "string"}, "pose": pose}),
    };
    json!({"title": name, "type": "object", "properties": properties}).to_string()
}

pub async fn record(ctx: NodeContext, args: RecordArgs) -> anyhow::Result<()> {
    let file = std::fs::File::create(&args.output)
        .with_context(|| format!("creating {}", args.output.display()))?;
    let options = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .profile("lidarfleet");
    let mut writer = options
        .create(BufWriter::new(file))
        .context("starting the MCAP file")?;
    let mut subscriber =
        RawSubscriber::declare(&ctx.session, &args.keys, 4096, &ctx.metrics).await?;
    let mut channels: HashMap<String, u16> = HashMap::new();
    let mut schemas: HashMap<String, u16> = HashMap::new();
    let mut sequences: HashMap<u16, u32> = HashMap::new();
    let mut written = 0u64;
    let deadline = tokio::time::sleep(
        args.duration_s
            .map_or(Duration::MAX, Duration::from_secs_f64),
    );
    tokio::pin!(deadline);
    tracing::info!(file = %args.output.display(), keys = args.keys, "recording");
    loop {
        let raw = tokio::select! {
            raw = subscriber.recv() => raw?,
            _ = &mut deadline => break,
        };
        let received_ns = now_ns();
        let bytes = raw.sample.payload().to_bytes();
        let (kind, header) = match peek_header(&bytes) {
            Ok(peeked) => peeked,
            Err(e) => {
                ctx.metrics
                    .decode_errors
                    .get_or_create(&ReasonLabel {
                        stream: raw.key.clone(),
                        reason: e.reason().into(),
                    })
                    .inc();
                continue;
            }
        };
        let mut write = |topic: String,
                         schema: String,
                         schema_encoding: &str,
                         schema_data: &dyn Fn() -> Vec<u8>,
                         encoding: &str,
                         data: &[u8]|
         -> anyhow::Result<()> {
            let channel = match channels.get(&topic) {
                Some(id) => *id,
                None => {
                    let schema_id = match schemas.get(&schema) {
                        Some(id) => *id,
                        None => {
                            let id = writer.add_schema(&schema, schema_encoding, &schema_data())?;
                            schemas.insert(schema.clone(), id);
                            id
                        }
                    };
                    let metadata = [(
                        "lidarfleet_schema_version".to_string(),
                        SCHEMA_VERSION.to_string(),
                    )]
                    .into_iter()
                    .collect();
                    let id = writer.add_channel(schema_id, &topic, encoding, &metadata)?;
                    channels.insert(topic, id);
                    id
                }
            };
            let sequence = sequences.entry(channel).or_insert(0);
            *sequence += 1;
            writer.write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: *sequence,
                    log_time: received_ns,
                    publish_time: header.stamp_ns,
                },
                data,
            )?;
            Ok(())
        };
        let native_schema = format!("lidarfleet.{}", kind.name());
        let description = || {
            format!("lidarfleet {} message, postcard after a 5-byte preamble (schema version {SCHEMA_VERSION}); see proto/src", kind.name()).into_bytes()
        };
        write(
            raw.key.clone(),
            native_schema,
            "",
            &description,
            NATIVE_ENCODING,
            &bytes,
        )?;
        if !args.no_foxglove {
            if let Some((schema, view)) = foxglove_view(kind, &bytes) {
                let text = view.to_string();
                write(
                    format!("foxglove/{}", raw.key),
                    schema.to_string(),
                    "jsonschema",
                    &|| foxglove_schema(schema).into_bytes(),
                    "json",
                    text.as_bytes(),
                )?;
            }
        }
        written += 1;
    }
    writer.finish().context("completing the MCAP file")?;
    println!(
        "recorded {written} messages on {} streams to {}",
        channels
            .keys()
            .filter(|k| !k.starts_with("foxglove/"))
            .count(),
        args.output.display()
    );
    Ok(())
}

pub async fn replay(ctx: NodeContext, args: ReplayArgs) -> anyhow::Result<()> {
    let bytes =
        std::fs::read(&args.input).with_context(|| format!("reading {}", args.input.display()))?;
    let mut messages = Vec::new();
    for message in mcap::MessageStream::new(&bytes).context("reading the MCAP file")? {
        let message = match message {
            Ok(m) => m,
            Err(e) => {
                tracing::warn!(
                    "the recording is damaged from here on ({e}); replaying what came before"
                );
                break;
            }
        };
        if message.channel.message_encoding != NATIVE_ENCODING {
            continue;
        }
        messages.push((
            message.log_time,
            message.channel.topic.clone(),
            message.data.into_owned(),
        ));
    }
    anyhow::ensure!(
        !messages.is_empty(),
        "{} holds no lidarfleet channels",
        args.input.display()
    );
    // Every publisher first, so that subscribers can match before anything is sent.
    let mut publishers: HashMap<String, zenoh::pubsub::Publisher<'static>> = HashMap::new();
    let mut clouds: HashMap<String, CloudOutput> = HashMap::new();
    for (_, key, data) in &messages {
        if publishers.contains_key(key) || clouds.contains_key(key) {
            continue;
        }
        if let (Ok((MessageKind::PointCloud, _)), Some((robot, _))) =
            (peek_header(data), keys::split(key))
        {
            let topic: Topic<PointCloud> = Topic::new(key.clone(), DeliveryClass::SensorData);
            let name = format!("replay_{robot}_{}", clouds.len());
            match CloudOutput::open(&ctx.session, &name, &topic, &ctx.metrics).await {
                Ok(output) => {
                    clouds.insert(key.clone(), output);
                    continue;
                }
                // Only one producer may own a cloud's shared memory on a host.
                Err(e) => tracing::warn!(
                    "{key}: shared memory is taken ({e}); replaying this cloud over Zenoh only"
                ),
            }
        }
        {
            // A replay is a tool, not a robot's process: it waits for a congested link rather
            // than drop (Zenoh's default drops a message whose queue stays full for 1 ms, which
            // a virtual CPU frozen by its host for tens of milliseconds does).
            let publisher = ctx
                .session
                .declare_publisher(key.clone())
                .reliability(zenoh::qos::Reliability::Reliable)
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .await
                .map_err(|e| anyhow::anyhow!("declaring {key}: {e}"))?;
            publishers.insert(key.clone(), publisher);
        }
    }
    let waiting = tokio::time::Instant::now();
    'wait: while waiting.elapsed().as_secs_f64() < args.wait_s {
        for publisher in publishers.values() {
            if publisher
                .matching_status()
                .await
                .map(|s| s.matching())
                .unwrap_or(false)
            {
                break 'wait;
            }
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let mut pacer = Pacer::new(args.rate);
    tracing::info!(messages = messages.len(), file = %args.input.display(), "replaying");
    loop {
        pacer.restart();
        let started = tokio::time::Instant::now();
        for (log_time, key, data) in &messages {
            tokio::time::sleep_until(started + pacer.due_after_start(*log_time)).await;
            let data = match restamp(data, now_ns()) {
                Ok(d) => d,
                Err(e) => {
                    ctx.metrics
                        .decode_errors
                        .get_or_create(&ReasonLabel {
                            stream: key.clone(),
                            reason: e.reason().into(),
                        })
                        .inc();
                    continue;
                }
            };
            if clouds.contains_key(key) {
                // Clouds go to this host's shared memory too (and to Zenoh only for remote subscribers).
                let cloud: PointCloud = match decode(&data) {
                    Ok(c) => c,
                    Err(_) => continue,
                };
                if let Some(output) = clouds.get(key) {
                    output
                        .publish(&cloud.header, cloud.frame, |shm| {
                            for p in &cloud.points {
                                let _ = shm.push(lidarfleet_proto::shm::ShmPoint::from(p));
                            }
                        })
                        .await?;
                }
                continue;
            }
            if let Some(publisher) = publishers.get(key) {
                publisher
                    .put(data)
                    .await
                    .map_err(|e| anyhow::anyhow!("publishing {key}: {e}"))?;
            }
        }
        if !args.looping {
            break;
        }
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    Ok(())
}
