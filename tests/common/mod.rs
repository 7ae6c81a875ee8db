//! Helpers of the end-to-end tests: start `lidarfleet` processes, scrape their metrics.

#![allow(dead_code, clippy::unwrap_used)]

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The binary under test.
pub fn lidarfleet() -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_lidarfleet"));
    command.env("LIDARFLEET_LOG", "warn").stdin(Stdio::null());
    command
}

/// Runs `command` to its end and returns what it printed, failing the test with its standard
/// error (and output) if it did not succeed.
pub fn stdout_of(command: &mut Command) -> String {
    let output = command.output().expect("run the command");
    let text = String::from_utf8_lossy(&output.stdout).into_owned();
    assert!(
        output.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&output.stderr)
    );
    text
}

/// The JSON object a `--json` command prints as its last line.
pub fn last_json(text: &str) -> serde_json::Value {
    serde_json::from_str(text.lines().last().unwrap_or_default()).expect("a JSON last line")
}

/// A free loopback port outside the ephemeral range (see `lidarfleet_bus::ports`).
pub fn free_port() -> u16 {
    lidarfleet_bus::ports::free_loopback_port().unwrap()
}

/// A port `p` such that `p..p + n` are all free now (for the demo's consecutive metrics ports).
pub fn free_port_range(n: u16) -> u16 {
    lidarfleet_bus::ports::free_loopback_ports(n).unwrap()
}

/// A child process killed when the test ends, pass or fail.
pub struct Process(pub Child);

impl Process {
    pub fn start(command: &mut Command) -> Self {
        Self(command.spawn().expect("start lidarfleet"))
    }

    pub fn pid(&self) -> u32 {
        self.0.id()
    }

    pub fn is_running(&mut self) -> bool {
        matches!(self.0.try_wait(), Ok(None))
    }

    /// SIGKILL, as a crash would.
    pub fn kill_hard(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        self.kill_hard();
    }
}

/// `GET /metrics` on 127.0.0.1:`port`, or `None` while nothing answers.
pub fn scrape(port: u16) -> Option<String> {
    lidarfleet_bus::metrics::scrape(port)
}

/// The value of the sample `name{labels}` in a Prometheus text body (labels as written).
pub fn metric(body: &str, name_and_labels: &str) -> Option<f64> {
    body.lines().find_map(|line| {
        line.strip_prefix(name_and_labels)?
            .trim()
            .split(' ')
            .next()?
            .parse()
            .ok()
    })
}

/// Polls `check` until it returns `Some`, or panics with `what` after `timeout`.
pub fn wait_for<T>(what: &str, timeout: Duration, mut check: impl FnMut() -> Option<T>) -> T {
    let started = Instant::now();
    loop {
        if let Some(value) = check() {
            return value;
        }
        assert!(
            started.elapsed() < timeout,
            "timed out after {timeout:?} waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Held by tests that start several processes and time them, so that they do not compete for
/// the machine's two cores with each other.
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Waits for a sample on `subscriber`, up to `within`.
pub async fn received(
    subscriber: &zenoh::pubsub::Subscriber<
        zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>,
    >,
    within: Duration,
) -> Option<String> {
    let sample = tokio::time::timeout(within, subscriber.recv_async())
        .await
        .ok()?
        .ok()?;
    Some(sample.key_expr().to_string())
}

/// Puts `key` once every 100 ms for `duration`: Zenoh drops puts until it knows a subscriber.
pub async fn keep_putting(session: &zenoh::Session, key: &str, duration: Duration) {
    let end = tokio::time::Instant::now() + duration;
    while tokio::time::Instant::now() < end {
        let _ = session.put(key, "probe").await;
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Security: a client holding r2's identity (`r2`) puts under `fleet/r1/**` and under its own
/// keys; the base station (`base`) must hear only the latter, so r2 was connected and routed
/// and only the access control stopped the former.
pub async fn assert_r2_cannot_speak_for_r1(base: &zenoh::Session, r2: &zenoh::Session) {
    let forged = base.declare_subscriber("fleet/r1/intruder").await.unwrap();
    let own = base.declare_subscriber("fleet/r2/intruder").await.unwrap();
    tokio::join!(
        keep_putting(r2, "fleet/r1/intruder", Duration::from_secs(3)),
        keep_putting(r2, "fleet/r2/intruder", Duration::from_secs(3)),
    );
    assert_eq!(
        received(&own, Duration::from_secs(2)).await.as_deref(),
        Some("fleet/r2/intruder"),
        "r2's identity did not reach the base at all"
    );
    assert_eq!(
        received(&forged, Duration::from_millis(500)).await,
        None,
        "r2's identity published under fleet/r1/**"
    );
}

/// When each sample on `key` arrived at `session`.
pub async fn arrivals(
    session: &zenoh::Session,
    key: &str,
) -> std::sync::Arc<std::sync::Mutex<Vec<Instant>>> {
    let times = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let sink = times.clone();
    session
        .declare_subscriber(key)
        .callback(move |_| sink.lock().unwrap().push(Instant::now()))
        .background()
        .await
        .unwrap();
    times
}

/// The longest silence of a stream over a time span.
pub struct Gap {
    /// The longest time between arrivals, counting from the span's start and to its end.
    pub longest: Duration,
    /// When, after the span's start, that longest time ended.
    pub ending: Duration,
    /// Arrivals within the span.
    pub count: usize,
}

impl Gap {
    /// Of the arrivals `times` within `from..to`.
    pub fn in_arrivals(times: &[Instant], from: Instant, to: Instant) -> Self {
        let mut edges = vec![from];
        edges.extend(times.iter().filter(|t| (from..to).contains(*t)));
        let count = edges.len() - 1;
        edges.push(to);
        let (longest, ending) = edges
            .windows(2)
            .map(|w| (w[1].duration_since(w[0]), w[1].duration_since(from)))
            .max()
            .unwrap_or_default();
        Self {
            longest,
            ending,
            count,
        }
    }
}
