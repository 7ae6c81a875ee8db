//! Prometheus metrics every lidarfleet process exposes, and the `/metrics` endpoint.
//!
//! Families (prometheus-client adds `_total` to counters):
//!
//! | metric | labels | meaning |
//! |---|---|---|
//! | `lidarfleet_latency_seconds` | `stream` | acquisition time to receipt, per received message |
//! | `lidarfleet_stage_seconds` | `stage` | processing time of one step of a pipeline |
//! | `lidarfleet_messages_in_total` | `stream` | messages received and decoded |
//! | `lidarfleet_messages_out_total` | `stream` | messages published |
//! | `lidarfleet_bytes_in_total`, `lidarfleet_bytes_out_total` | `stream` | payload bytes |
//! | `lidarfleet_decode_errors_total` | `stream`, `reason` | refused payloads, by `DecodeError::reason` |
//! | `lidarfleet_drops_total` | `stream`, `reason` | messages dropped (queue full, no consumer, ...; `unrecovered`: lost by a lossless stream for good) |
//! | `lidarfleet_recovered_total` | `stream` | messages of a lossless stream fetched again from its publisher's history after a gap |
//! | `lidarfleet_shm_stale_nodes_cleaned_total` | | iceoryx2 resources of dead processes removed |
//! | `lidarfleet_shm_unfinished_files_removed_total` | | iceoryx2 files left unfinished by processes killed while creating them, removed |
//! | `lidarfleet_process_resident_memory_bytes` | | resident set size, shared memory included |
//! | `lidarfleet_process_resident_shared_memory_bytes` | | resident shared-memory pages (iceoryx2) |
//! | `lidarfleet_process_cpu_seconds` | | user + system CPU time (a gauge, read at each scrape) |
//! | `lidarfleet_process_info` | `process`, `robot` | always 1 |

use std::sync::{Arc, Mutex};
use std::time::Instant;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::{Metric, Registry};
use std::sync::atomic::AtomicU64;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpListener;

use crate::BusError;

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StreamLabel {
    pub stream: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StageLabel {
    pub stage: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct ReasonLabel {
    pub stream: String,
    pub reason: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ProcessLabel {
    process: String,
    robot: String,
}

fn latency_histogram() -> Histogram {
    // 10 us .. about 42 s, doubling.
    Histogram::new(exponential_buckets(1e-5, 2.0, 23))
}

/// The shared metric families of one process. Cheap to clone; clones share the counters.
#[derive(Clone, Debug)]
pub struct Metrics {
    registry: Arc<Mutex<Registry>>,
    pub latency: Family<StreamLabel, Histogram, fn() -> Histogram>,
    pub stage_time: Family<StageLabel, Histogram, fn() -> Histogram>,
    pub messages_in: Family<StreamLabel, Counter>,
    pub messages_out: Family<StreamLabel, Counter>,
    pub bytes_in: Family<StreamLabel, Counter>,
    pub bytes_out: Family<StreamLabel, Counter>,
    pub decode_errors: Family<ReasonLabel, Counter>,
    pub drops: Family<ReasonLabel, Counter>,
    pub recovered: Family<StreamLabel, Counter>,
    resident_memory: Gauge,
    shared_memory: Gauge,
    cpu_seconds: Gauge<f64, AtomicU64>,
}

impl Metrics {
    /// The families for `process` of `robot` (`base` for base-station processes).
    pub fn new(process: &str, robot: &str) -> Self {
        let mut registry = Registry::default();
        let metrics = Self {
            registry: Arc::new(Mutex::new(Registry::default())),
            latency: Family::new_with_constructor(latency_histogram as fn() -> Histogram),
            stage_time: Family::new_with_constructor(latency_histogram as fn() -> Histogram),
            messages_in: Family::default(),
            messages_out: Family::default(),
            bytes_in: Family::default(),
            bytes_out: Family::default(),
            decode_errors: Family::default(),
            drops: Family::default(),
            recovered: Family::default(),
            resident_memory: Gauge::default(),
            shared_memory: Gauge::default(),
            cpu_seconds: Gauge::default(),
        };
        registry.register(
            "lidarfleet_latency_seconds",
            "End-to-end latency from acquisition to receipt",
            metrics.latency.clone(),
        );
        registry.register(
            "lidarfleet_stage_seconds",
            "Processing time of one pipeline stage",
            metrics.stage_time.clone(),
        );
        registry.register(
            "lidarfleet_messages_in",
            "Messages received and decoded",
            metrics.messages_in.clone(),
        );
        registry.register(
            "lidarfleet_messages_out",
            "Messages published",
            metrics.messages_out.clone(),
        );
        registry.register(
            "lidarfleet_bytes_in",
            "Payload bytes received",
            metrics.bytes_in.clone(),
        );
        registry.register(
            "lidarfleet_bytes_out",
            "Payload bytes published",
            metrics.bytes_out.clone(),
        );
        registry.register(
            "lidarfleet_decode_errors",
            "Payloads refused, by reason",
            metrics.decode_errors.clone(),
        );
        registry.register(
            "lidarfleet_drops",
            "Messages dropped, by reason",
            metrics.drops.clone(),
        );
        registry.register(
            "lidarfleet_recovered",
            "Messages of lossless streams fetched again from the publisher's history after a gap",
            metrics.recovered.clone(),
        );
        registry.register(
            "lidarfleet_shm_stale_nodes_cleaned",
            "Dead processes' iceoryx2 nodes whose resources this process removed",
            crate::shm::cleanup::NODES_CLEANED.clone(),
        );
        registry.register(
            "lidarfleet_shm_unfinished_files_removed",
            "iceoryx2 files that processes killed part way through creating them left, removed by this process",
            crate::shm::cleanup::UNFINISHED_REMOVED.clone(),
        );
        registry.register(
            "lidarfleet_process_resident_memory_bytes",
            "Resident set size, shared memory included",
            metrics.resident_memory.clone(),
        );
        registry.register(
            "lidarfleet_process_resident_shared_memory_bytes",
            "Resident shared-memory pages (iceoryx2 segments), part of the resident set",
            metrics.shared_memory.clone(),
        );
        registry.register(
            "lidarfleet_process_cpu_seconds",
            "User and system CPU time",
            metrics.cpu_seconds.clone(),
        );
        let info: Family<ProcessLabel, Gauge> = Family::default();
        info.get_or_create(&ProcessLabel {
            process: process.into(),
            robot: robot.into(),
        })
        .set(1);
        registry.register("lidarfleet_process_info", "Which process this is", info);
        *metrics.registry.lock().unwrap_or_else(|e| e.into_inner()) = registry;
        metrics
    }

    /// Registers a service's own metric next to the shared ones.
    pub fn register(&self, name: &str, help: &str, metric: impl Metric) {
        self.registry
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .register(name, help, metric);
    }

    /// Records how long `stage` took since `started`.
    pub fn observe_stage(&self, stage: &str, started: Instant) {
        self.stage_time
            .get_or_create(&StageLabel {
                stage: stage.into(),
            })
            .observe(started.elapsed().as_secs_f64());
    }

    /// Counts one dropped message of `stream`.
    pub fn count_drop(&self, stream: &str, reason: &str) {
        self.drops
            .get_or_create(&ReasonLabel {
                stream: stream.into(),
                reason: reason.into(),
            })
            .inc();
    }

    /// The registry in Prometheus text format, with process figures refreshed.
    pub fn render(&self) -> String {
        if let Some(usage) = ProcessUsage::read() {
            self.resident_memory.set(usage.resident_bytes as i64);
            self.shared_memory.set(usage.shared_bytes as i64);
            self.cpu_seconds.set(usage.cpu_seconds);
        }
        let mut text = String::new();
        let registry = self.registry.lock().unwrap_or_else(|e| e.into_inner());
        // Writing into a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut text, &registry);
        text
    }
}

/// Memory and CPU of a process, from `/proc/<pid>/status` and `/proc/<pid>/stat`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProcessUsage {
    /// Resident set size (VmRSS), shared-memory pages included.
    pub resident_bytes: u64,
    /// Resident shared-memory pages (RssShmem): iceoryx2 segments and other shm mappings.
    pub shared_bytes: u64,
    /// User + system CPU time.
    pub cpu_seconds: f64,
}

impl ProcessUsage {
    /// This process's figures; `None` where `/proc` is not there.
    pub fn read() -> Option<Self> {
        Self::read_pid("self")
    }

    /// The figures of process `pid` (`self` for this one).
    pub fn read_pid(pid: &str) -> Option<Self> {
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
        let kib = |field: &str| {
            status.lines().find_map(|line| {
                line.strip_prefix(field)?
                    .trim()
                    .strip_suffix("kB")?
                    .trim()
                    .parse::<u64>()
                    .ok()
            })
        };
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
        // Fields after the parenthesised command name; utime and stime are the 12th and 13th.
        let after_name = stat.rsplit_once(')')?.1;
        let mut times = after_name
            .split_whitespace()
            .skip(11)
            .map(|f| f.parse::<u64>().ok());
        let ticks = times.next()?? + times.next()??;
        // SAFETY: sysconf has no preconditions; it only reads a system constant.
        let ticks_per_second = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
        Some(Self {
            resident_bytes: kib("VmRSS:")? * 1024,
            shared_bytes: kib("RssShmem:").unwrap_or(0) * 1024,
            cpu_seconds: ticks as f64 / ticks_per_second,
        })
    }
}

/// `GET /metrics` from a process serving them on 127.0.0.1:`port` (blocking, 5 s at most): the
/// body, or `None` while nothing answers. For tools and tests that read another process's
/// figures.
pub fn scrape(port: u16) -> Option<String> {
    use std::io::{Read, Write};
    let mut stream = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    stream
        .set_read_timeout(Some(std::time::Duration::from_secs(5)))
        .ok()?;
    stream
        .write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\n\r\n")
        .ok()?;
    let mut response = String::new();
    stream.read_to_string(&mut response).ok()?;
    response
        .split_once("\r\n\r\n")
        .map(|(_, body)| body.to_string())
}

/// Serves `GET /metrics` (Prometheus text) and `GET /healthz` on `addr` until the task is
/// dropped. Returns the bound address (useful with port 0) and the serving future.
pub async fn serve(
    metrics: Metrics,
    addr: &str,
) -> Result<(std::net::SocketAddr, impl std::future::Future<Output = ()>), BusError> {
    let listener = TcpListener::bind(addr)
        .await
        .map_err(|source| BusError::Metrics {
            addr: addr.into(),
            source,
        })?;
    let bound = listener.local_addr().map_err(|source| BusError::Metrics {
        addr: addr.into(),
        source,
    })?;
    let serving = async move {
        loop {
            let Ok((mut stream, _)) = listener.accept().await else {
                continue;
            };
            let metrics = metrics.clone();
            tokio::spawn(async move {
                let mut request = vec![0u8; 2048];
                let mut filled = 0;
                // Read until the end of the request head (or 2 KiB, or 2 s).
                let read_head = async {
                    while filled < request.len() {
                        match stream.read(&mut request[filled..]).await {
                            Ok(0) | Err(_) => break,
                            Ok(n) => filled += n,
                        }
                        if request[..filled].windows(4).any(|w| w == b"\r\n\r\n") {
                            break;
                        }
                    }
                };
                if tokio::time::timeout(std::time::Duration::from_secs(2), read_head)
                    .await
                    .is_err()
                {
                    return;
                }
                let head = String::from_utf8_lossy(&request[..filled]);
                let path = head.split_whitespace().nth(1).unwrap_or("");
                let (status, content_type, body) = match (head.starts_with("GET "), path) {
                    (true, "/metrics") => (
                        "200 OK",
                        "application/openmetrics-text; version=1.0.0; charset=utf-8",
                        metrics.render(),
                    ),
                    (true, "/healthz") => ("200 OK", "text/plain", "ok\n".to_string()),
                    (true, _) => ("404 Not Found", "text/plain", "try /metrics\n".to_string()),
                    (false, _) => (
                        "405 Method Not Allowed",
                        "text/plain",
                        "GET only\n".to_string(),
                    ),
                };
                let response = format!(
                    "HTTP/1.1 {status}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
                    body.len()
                );
                let _ = stream.write_all(response.as_bytes()).await;
                let _ = stream.shutdown().await;
            });
        }
    };
    Ok((bound, serving))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn render_names_every_family_and_the_process() {
        let metrics = Metrics::new("sim", "r1");
        metrics
            .messages_in
            .get_or_create(&StreamLabel {
                stream: "fleet/r1/imu".into(),
            })
            .inc();
        metrics.count_drop("fleet/r1/imu", "queue_full");
        metrics
            .latency
            .get_or_create(&StreamLabel {
                stream: "fleet/r1/imu".into(),
            })
            .observe(0.002);
        let text = metrics.render();
        for needle in [
            "lidarfleet_messages_in_total{stream=\"fleet/r1/imu\"} 1",
            "lidarfleet_drops_total{stream=\"fleet/r1/imu\",reason=\"queue_full\"} 1",
            "lidarfleet_latency_seconds_bucket",
            "lidarfleet_process_info{process=\"sim\",robot=\"r1\"} 1",
            "lidarfleet_process_resident_memory_bytes",
        ] {
            assert!(text.contains(needle), "missing {needle} in\n{text}");
        }
    }

    #[test]
    fn process_usage_is_read_from_proc() {
        let usage = ProcessUsage::read().expect("/proc is mounted");
        assert!(usage.resident_bytes > 1 << 20);
    }

    #[tokio::test]
    async fn the_endpoint_serves_metrics_and_refuses_other_paths() {
        let metrics = Metrics::new("test", "r1");
        let (addr, serving) = serve(metrics, "127.0.0.1:0").await.unwrap();
        let server = tokio::spawn(serving);
        let get = |path: &'static str| async move {
            let mut stream = tokio::net::TcpStream::connect(addr).await.unwrap();
            stream
                .write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes())
                .await
                .unwrap();
            let mut response = String::new();
            stream.read_to_string(&mut response).await.unwrap();
            response
        };
        assert!(get("/metrics").await.contains("lidarfleet_process_info"));
        assert!(get("/nope").await.starts_with("HTTP/1.1 404"));
        server.abort();
    }
}
