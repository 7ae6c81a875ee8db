//! lidarfleet monitor core: per-stream rate, latency percentiles and lost messages.
//!
//! [`Monitor::record`] takes one arrival (stream key, arrival time, latency, sequence number);
//! [`Monitor::report`] summarises the last `window_s` of every stream as [`StreamReport`]s.
//! Times are plain seconds from any fixed origin, so the core is tested without a clock.
//! [`localisation::LocalisationCheck`] compares each robot's pose estimates with a simulator's
//! ground truth.

pub mod localisation;

use std::collections::{BTreeMap, VecDeque};

/// Settings of the statistics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MonitorConfig {
    /// Rates and percentiles cover this much recent time.
    pub window_s: f64,
    /// A stream silent for this long is reported with rate 0 and then forgotten after 10x.
    pub stale_after_s: f64,
}

impl Default for MonitorConfig {
    fn default() -> Self {
        Self {
            window_s: 2.0,
            stale_after_s: 2.0,
        }
    }
}

#[derive(Debug, Default)]
struct StreamStats {
    /// (arrival time, latency) within the window, oldest first.
    arrivals: VecDeque<(f64, f64)>,
    first_seen_s: f64,
    last_seen_s: f64,
    last_seq: Option<u64>,
    lost: u64,
    received: u64,
    errors: u64,
}

/// One stream's summary.
#[derive(Debug, Clone, PartialEq)]
pub struct StreamReport {
    pub stream: String,
    pub rate_hz: f64,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub p99_ms: f64,
    /// Messages received since the monitor started.
    pub received: u64,
    /// Messages missing from the sequence numbers since the monitor started.
    pub lost: u64,
    /// Payloads on this key that could not be decoded.
    pub errors: u64,
}

/// Statistics of every stream seen.
#[derive(Debug, Default)]
pub struct Monitor {
    config: MonitorConfig,
    streams: BTreeMap<String, StreamStats>,
}

impl Monitor {
    pub fn new(config: MonitorConfig) -> Self {
        Self {
            config,
            streams: BTreeMap::new(),
        }
    }

    fn stream(&mut self, key: &str, now_s: f64) -> &mut StreamStats {
        self.streams
            .entry(key.to_string())
            .or_insert_with(|| StreamStats {
                first_seen_s: now_s,
                last_seen_s: now_s,
                ..StreamStats::default()
            })
    }

    /// One message arrived on `key` at `now_s`, `latency_s` after it was acquired.
    pub fn record(&mut self, key: &str, now_s: f64, latency_s: f64, seq: u64) {
        let stats = self.stream(key, now_s);
        stats.arrivals.push_back((now_s, latency_s.max(0.0)));
        stats.last_seen_s = now_s;
        stats.received += 1;
        match stats.last_seq {
            // A restarted producer starts again from 0: not a loss.
            Some(last) if seq > last => stats.lost += seq - last - 1,
            _ => {}
        }
        stats.last_seq = Some(seq);
    }

    /// A payload on `key` could not be decoded.
    pub fn record_error(&mut self, key: &str, now_s: f64) {
        self.stream(key, now_s).errors += 1;
    }

    /// Every stream's figures over the last window, in key order.
    pub fn report(&mut self, now_s: f64) -> Vec<StreamReport> {
        let window = self.config.window_s;
        let forget_after = self.config.stale_after_s * 10.0;
        self.streams
            .retain(|_, s| now_s - s.last_seen_s < forget_after);
        self.streams
            .iter_mut()
            .map(|(key, stats)| {
                while stats
                    .arrivals
                    .front()
                    .is_some_and(|(t, _)| now_s - t > window)
                {
                    stats.arrivals.pop_front();
                }
                let span = window.min(now_s - stats.first_seen_s).max(1e-3);
                let mut latencies: Vec<f64> = stats.arrivals.iter().map(|(_, l)| *l).collect();
                latencies.sort_by(f64::total_cmp);
                StreamReport {
                    stream: key.clone(),
                    rate_hz: if now_s - stats.last_seen_s > self.config.stale_after_s {
                        0.0
                    } else {
                        latencies.len() as f64 / span
                    },
                    p50_ms: percentile(&latencies, 0.50) * 1e3,
                    p95_ms: percentile(&latencies, 0.95) * 1e3,
                    p99_ms: percentile(&latencies, 0.99) * 1e3,
                    received: stats.received,
                    lost: stats.lost,
                    errors: stats.errors,
                }
            })
            .collect()
    }
}

/// Nearest-rank percentile of sorted values; 0 for none.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// The report as an aligned text table.
pub fn format_table(reports: &[StreamReport]) -> String {
    let width = reports
        .iter()
        .map(|r| r.stream.len())
        .max()
        .unwrap_or(6)
        .max(6);
    let mut text = format!(
        "{:<width$}  {:>8}  {:>8}  {:>8}  {:>8}  {:>9}  {:>6}  {:>6}\n",
        "stream", "rate_hz", "p50_ms", "p95_ms", "p99_ms", "received", "lost", "errors"
    );
    for r in reports {
        text.push_str(&format!(
            "{:<width$}  {:>8.1}  {:>8.2}  {:>8.2}  {:>8.2}  {:>9}  {:>6}  {:>6}\n",
            r.stream, r.rate_hz, r.p50_ms, r.p95_ms, r.p99_ms, r.received, r.lost, r.errors
        ));
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_and_percentiles_of_a_steady_stream() {
        let mut monitor = Monitor::new(MonitorConfig {
            window_s: 2.0,
            stale_after_s: 1.0,
        });
        // 40 Hz for 3 s, latency 1 ms except every tenth message at 10 ms.
        for i in 0..120u64 {
            let latency = if i % 10 == 9 { 0.010 } else { 0.001 };
            monitor.record("fleet/r1/lidar/front/scan", i as f64 / 40.0, latency, i);
        }
        let report = &monitor.report(119.0 / 40.0)[0];
        assert!((report.rate_hz - 40.0).abs() < 1.0, "{report:?}");
        assert!((report.p50_ms - 1.0).abs() < 1e-9);
        assert!((report.p95_ms - 10.0).abs() < 1e-9);
        assert_eq!(report.lost, 0);
        assert_eq!(report.received, 120);
    }

    #[test]
    fn gaps_in_sequence_numbers_count_as_lost_and_restarts_do_not() {
        let mut monitor = Monitor::new(MonitorConfig::default());
        for (t, seq) in [(0.0, 0), (0.1, 1), (0.2, 4), (0.3, 5), (0.4, 0), (0.5, 1)] {
            monitor.record("k", t, 0.0, seq);
        }
        assert_eq!(monitor.report(0.5)[0].lost, 2);
    }

    #[test]
    fn a_silent_stream_reads_zero_and_is_forgotten() {
        let mut monitor = Monitor::new(MonitorConfig {
            window_s: 1.0,
            stale_after_s: 1.0,
        });
        monitor.record("k", 0.0, 0.0, 0);
        monitor.record_error("k", 0.1);
        assert_eq!(monitor.report(1.5)[0].rate_hz, 0.0);
        assert_eq!(monitor.report(1.5)[0].errors, 1);
        assert!(monitor.report(20.0).is_empty());
    }

    #[test]
    fn percentile_uses_nearest_rank() {
        let values: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(percentile(&values, 0.5), 50.0);
        assert_eq!(percentile(&values, 0.99), 99.0);
        assert_eq!(percentile(&[], 0.5), 0.0);
    }
}
