//! `lidarfleet monitor`: watches every stream under `fleet/**` and every process's liveliness
//! token, and prints once a second each stream's rate, latency percentiles and losses, and,
//! for each robot whose localiser publishes, its status and (where a simulator publishes the
//! ground truth) how far its poses are from the truth.

use std::collections::BTreeSet;
use std::sync::atomic::AtomicU64;
use std::time::{Duration, Instant};

use clap::Args;
use lidarfleet_bus::clock::age_s;
use lidarfleet_bus::metrics::{ReasonLabel, StreamLabel};
use lidarfleet_bus::typed::RawSubscriber;
use lidarfleet_monitor::localisation::{format_localisation, LocalisationCheck};
use lidarfleet_monitor::{format_table, Monitor, MonitorConfig};
use lidarfleet_proto::localisation::PoseEstimate;
use lidarfleet_proto::sim::GroundTruthPose;
use lidarfleet_proto::{decode, keys, peek_header, DecodeError, MessageKind};
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use zenoh::sample::SampleKind;

use crate::node::{NodeArgs, NodeContext};

#[derive(Debug, Clone, Args)]
pub struct MonitorArgs {
    #[command(flatten)]
    pub node: NodeArgs,
    /// Seconds between reports.
    #[arg(long, default_value_t = 1.0)]
    pub interval_s: f64,
    /// Seconds of history behind each rate and percentile.
    #[arg(long, default_value_t = 2.0)]
    pub window_s: f64,
    /// Print JSON lines instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration_s: Option<f64>,
}

pub async fn run(ctx: NodeContext, args: MonitorArgs) -> anyhow::Result<()> {
    if !(args.interval_s > 0.0 && args.window_s > 0.0) {
        anyhow::bail!("--interval-s and --window-s must be positive");
    }
    let mut streams =
        RawSubscriber::declare(&ctx.session, &keys::everything(), 4096, &ctx.metrics).await?;
    let liveliness = ctx
        .session
        .liveliness()
        .declare_subscriber(keys::all_health())
        .history(true)
        .await
        .map_err(|e| anyhow::anyhow!("liveliness subscriber: {e}"))?;
    let mut monitor = Monitor::new(MonitorConfig {
        window_s: args.window_s,
        stale_after_s: args.window_s,
    });
    let mut localisation = LocalisationCheck::new(args.window_s);
    let localisation_rmse: Family<RobotLabel, Gauge<f64, AtomicU64>> = Family::default();
    ctx.metrics.register(
        "lidarfleet_monitor_localisation_rmse_m",
        "Root mean square distance of a robot's tracked poses from the simulator's ground truth, over the last window",
        localisation_rmse.clone(),
    );
    let localisation_nees: Family<RobotLabel, Gauge<f64, AtomicU64>> = Family::default();
    ctx.metrics.register(
        "lidarfleet_monitor_localisation_nees",
        "Mean normalised estimation error squared of a robot's tracked poses against the simulator's ground truth over the last window: 3 where their published covariance says how far off they are, more where it claims too much",
        localisation_nees.clone(),
    );
    let mut alive = BTreeSet::new();
    let started = Instant::now();
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(args.interval_s));
    ticker.tick().await;
    loop {
        tokio::select! {
            raw = streams.recv() => {
                let raw = raw?;
                let now_s = started.elapsed().as_secs_f64();
                let label = StreamLabel { stream: raw.key.clone() };
                let bytes = raw.sample.payload().to_bytes();
                let read = peek_header(&bytes).and_then(|(kind, header)| {
                    compare_with_truth(&mut localisation, kind, &bytes, now_s)?;
                    Ok(header)
                });
                match read {
                    Ok(header) => {
                        let latency = age_s(header.stamp_ns);
                        monitor.record(&raw.key, now_s, latency, header.seq);
                        ctx.metrics.messages_in.get_or_create(&label).inc();
                        ctx.metrics.latency.get_or_create(&label).observe(latency);
                    }
                    Err(error) => {
                        monitor.record_error(&raw.key, now_s);
                        ctx.metrics.decode_errors.get_or_create(&ReasonLabel { stream: raw.key.clone(), reason: error.reason().into() }).inc();
                        tracing::debug!(stream = raw.key, "undecodable payload: {error}");
                    }
                }
            }
            token = liveliness.recv_async() => {
                let Ok(token) = token else { anyhow::bail!("liveliness subscription closed") };
                let key = token.key_expr().as_str().to_string();
                match token.kind() {
                    SampleKind::Put => alive.insert(key),
                    SampleKind::Delete => alive.remove(&key),
                };
            }
            _ = ticker.tick() => {
                let now_s = started.elapsed().as_secs_f64();
                let reports = monitor.report(now_s);
                let localisers = localisation.report(now_s);
                for l in &localisers {
                    let label = RobotLabel { robot: l.robot.clone() };
                    // No figure while nothing was compared (relocalising, no truth): none kept.
                    match l.rmse_m {
                        Some(rmse) => { localisation_rmse.get_or_create(&label).set(rmse); }
                        None => { localisation_rmse.remove(&label); }
                    }
                    match l.nees_mean {
                        Some(nees) => { localisation_nees.get_or_create(&label).set(nees); }
                        None => { localisation_nees.remove(&label); }
                    }
                }
                if args.json {
                    for r in &reports {
                        println!(
                            "{}",
                            serde_json::json!({
                                "stream": r.stream, "rate_hz": r.rate_hz, "p50_ms": r.p50_ms, "p95_ms": r.p95_ms,
                                "p99_ms": r.p99_ms, "received": r.received, "lost": r.lost, "errors": r.errors,
                            })
                        );
                    }
                    for l in &localisers {
                        println!(
                            "{}",
                            serde_json::json!({
                                "localiser": l.robot, "status": l.status_word(), "estimates": l.estimates,
                                "compared": l.compared, "error_m": l.error_m, "rmse_m": l.rmse_m, "worst_m": l.worst_m,
                                "heading_rmse_deg": l.heading_rmse_deg, "nees_mean": l.nees_mean,
                                "nees_within_95": l.nees_within_95,
                            })
                        );
                    }
                    println!("{}", serde_json::json!({ "alive": alive.iter().collect::<Vec<_>>() }));
                } else {
                    println!(
                        "{}{}alive: {}",
                        format_table(&reports),
                        format_localisation(&localisers),
                        alive.iter().map(String::as_str).collect::<Vec<_>>().join(", ")
                    );
                }
                if args.duration_s.is_some_and(|d| started.elapsed().as_secs_f64() >= d) {
                    return Ok(());
                }
            }
        }
    }
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, prometheus_client::encoding::EncodeLabelSet)]
struct RobotLabel {
    robot: String,
}

/// Ground truth and pose estimates go to the localisation check (decoded whole: a payload
/// whose header reads but whose body does not is an undecodable one like any other).
fn compare_with_truth(
    check: &mut LocalisationCheck,
    kind: MessageKind,
    bytes: &[u8],
    now_s: f64,
) -> Result<(), DecodeError> {
    match kind {
        MessageKind::GroundTruthPose => {
            let truth: GroundTruthPose = decode(bytes)?;
            check.record_truth(
                &truth.header.robot,
                now_s,
                truth.header.stamp_ns,
                truth.pose,
            );
        }
        MessageKind::PoseEstimate => {
            let estimate: PoseEstimate = decode(bytes)?;
            check.record_estimate(
                &estimate.header.robot,
                now_s,
                estimate.header.stamp_ns,
                estimate.status,
                estimate.pose,
                estimate.covariance,
            );
        }
        _ => {}
    }
    Ok(())
}
