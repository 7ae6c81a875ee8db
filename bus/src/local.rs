//! Small typed messages between processes on one host through iceoryx2, beside Zenoh.
//!
//! The first hop of the safety path, a scan from its driver (or the simulator) to preprocess, is
//! short and bound by latency. Through Zenoh on loopback it crosses the producer's and the
//! consumer's transport tasks and a TCP socket: tenths of a millisecond, and with every process of
//! a robot on two cores now and then milliseconds. [`HostOutput`] writes each message's encoded
//! bytes (the very bytes Zenoh carries: preamble, schema version, postcard) into a loaned
//! iceoryx2 sample, wakes this host's subscribers, and then puts the same bytes on Zenoh for
//! everyone else (the monitor, recorders, the base station). [`HostSubscriber`] reads them back
//! with the decoding, checks and counters of [`crate::Subscriber`].
//!
//! A consumer that must also take messages from producers elsewhere (a replay on another host, a
//! producer without shared memory) listens on both channels and takes each message once and in
//! order, whichever channel brings it first: [`Newest`].

use std::collections::HashSet;
use std::marker::PhantomData;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as ShmPublisher;
use iceoryx2::port::subscriber::Subscriber as ShmSubscriber;
use iceoryx2::prelude::*;
use lidarfleet_proto::{encode, DecodeError, Header, Message, Topic, DEFAULT_MAX_MESSAGE_BYTES};

use crate::shm::cleanup::{open_past_unfinished, publish_subscribe_hangs};
use crate::shm::{
    open_listener, open_node, open_notifier, service_names, with_stale_publisher_retry, ShmService,
};
use crate::typed::{count_decode_error, decode_counted};
use crate::{BusError, Metrics, Publisher, Received};

/// Messages a subscriber holds before the oldest is overwritten (a scan every 25 ms: 400 ms).
const SUBSCRIBER_BUFFER: usize = 16;
const MAX_SUBSCRIBERS: usize = 8;
/// The first size of a sample; larger messages make the publisher allocate larger ones.
const INITIAL_SAMPLE_BYTES: usize = 16 * 1024;

type BytesPort =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ShmService, [u8], ()>;

fn open_service(node: &Node<ShmService>, key: &str) -> Result<(BytesPort, ServiceName), BusError> {
    let (data, event) = service_names(key)?;
    let port = open_past_unfinished(
        "open message service",
        || {
            node.service_builder(&data)
                .publish_subscribe::<[u8]>()
                .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
                .history_size(0)
                .max_subscribers(MAX_SUBSCRIBERS)
                .max_publishers(1)
                .enable_safe_overflow(true)
                .open_or_create()
        },
        publish_subscribe_hangs,
    )?;
    Ok((port, event))
}

/// Publishes messages of type `M` to this host's processes through shared memory and to every
/// other subscriber through Zenoh. Where the shared memory cannot be had (another process owns
/// the service, or holds it with other settings), it publishes on Zenoh alone, and says so.
pub struct HostOutput<M> {
    shm: Option<LocalPort>,
    zenoh: Publisher<M>,
    metrics: Metrics,
    /// Whether a failed shared-memory send has been logged (later ones are only counted).
    warned: std::sync::atomic::AtomicBool,
}

/// The shared-memory side of a [`HostOutput`].
struct LocalPort {
    publisher: ShmPublisher<ShmService, [u8], ()>,
    notifier: Notifier<ShmService>,
    _node: Node<ShmService>,
}

impl LocalPort {
    fn open(node_name: &str, key: &str) -> Result<Self, BusError> {
        let node = open_node(node_name)?;
        let (port, event) = open_service(&node, key)?;
        let publisher = with_stale_publisher_retry(|| {
            port.publisher_builder()
                .initial_max_slice_len(INITIAL_SAMPLE_BYTES)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create()
        })?;
        Ok(Self {
            publisher,
            notifier: open_notifier(&node, &event)?,
            _node: node,
        })
    }

    /// Returns how many subscribers on this host received `bytes`.
    fn send(&self, bytes: &[u8]) -> Result<usize, BusError> {
        let sample = self
            .publisher
            .loan_slice_uninit(bytes.len())
            .map_err(|e| BusError::shm("loan", e))?;
        let delivered = sample
            .write_from_slice(bytes)
            .send()
            .map_err(|e| BusError::shm("send", e))?;
        if delivered > 0 {
            self.notifier
                .notify()
                .map_err(|e| BusError::shm("notify", e))?;
        }
        Ok(delivered)
    }
}

impl<M: Message> std::fmt::Debug for HostOutput<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HostOutput")
            .field("key", &self.zenoh.key())
            .finish()
    }
}

impl<M: Message> HostOutput<M> {
    /// Opens both channels for `topic`; the iceoryx2 node is named `node_name`. Only Zenoh's
    /// failure is an error.
    pub async fn open(
        session: &zenoh::Session,
        node_name: &str,
        topic: &Topic<M>,
        metrics: &Metrics,
    ) -> Result<Self, BusError> {
        let shm = LocalPort::open(node_name, topic.key())
            .inspect_err(|e| {
                metrics.count_drop(topic.key(), "shm_unavailable");
                tracing::warn!(
                    stream = topic.key(),
                    "no shared memory for this host's subscribers ({e}); publishing on Zenoh only"
                );
            })
            .ok();
        let zenoh = Publisher::declare(session, topic, metrics).await?;
        Ok(Self {
            shm,
            zenoh,
            metrics: metrics.clone(),
            warned: std::sync::atomic::AtomicBool::new(false),
        })
    }

    /// Whether this host's subscribers get the messages through shared memory.
    pub fn has_shared_memory(&self) -> bool {
        self.shm.is_some()
    }

    pub fn key(&self) -> &str {
        self.zenoh.key()
    }

    /// Encodes `message` and sends it on both channels.
    pub async fn put(&self, message: &M) -> Result<(), BusError> {
        self.put_encoded(encode(message)?).await
    }

    /// Sends bytes that [`encode`] produced for this type: first to this host's subscribers,
    /// then on Zenoh. A shared-memory failure is counted (`drops_total{reason="shm_send"}`) and
    /// the message still goes on Zenoh.
    pub async fn put_encoded(&self, bytes: Vec<u8>) -> Result<(), BusError> {
        if let Some(Err(e)) = self.shm.as_ref().map(|shm| shm.send(&bytes)) {
            self.metrics.count_drop(self.zenoh.key(), "shm_send");
            if !self.warned.swap(true, std::sync::atomic::Ordering::Relaxed) {
                tracing::warn!(
                    stream = self.zenoh.key(),
                    "{e} (further failures only counted)"
                );
            }
        }
        self.zenoh.put_encoded(bytes).await
    }
}

/// Receives the messages of type `M` that a [`HostOutput`] on this host sends. Bad payloads are
/// logged once per reason, counted in `lidarfleet_decode_errors_total{stream, reason}` and
/// skipped, as on Zenoh.
pub struct HostSubscriber<M> {
    subscriber: ShmSubscriber<ShmService, [u8], ()>,
    listener: Listener<ShmService>,
    key: String,
    metrics: Metrics,
    logged: HashSet<&'static str>,
    message: PhantomData<fn() -> M>,
}

impl<M> std::fmt::Debug for HostSubscriber<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HostSubscriber")
            .field("key", &self.key)
            .finish()
    }
}

impl<M: Message> HostSubscriber<M> {
    /// Subscribes to `topic`; works whether or not its producer has started yet.
    pub fn create(
        node: &Node<ShmService>,
        topic: &Topic<M>,
        metrics: &Metrics,
    ) -> Result<Self, BusError> {
        let (port, event) = open_service(node, topic.key())?;
        let subscriber = port
            .subscriber_builder()
            .create()
            .map_err(|e| BusError::shm("create subscriber", e))?;
        Ok(Self {
            subscriber,
            listener: open_listener(node, &event)?,
            key: topic.key().to_string(),
            metrics: metrics.clone(),
            logged: HashSet::new(),
            message: PhantomData,
        })
    }

    /// The next valid message, waiting up to `timeout` for one; `None` if none came.
    pub fn recv_timeout(&mut self, timeout: Duration) -> Result<Option<Received<M>>, BusError> {
        let deadline = Instant::now() + timeout;
        loop {
            while let Some(sample) = self
                .subscriber
                .receive()
                .map_err(|e| BusError::shm("receive", e))?
            {
                let bytes = sample.payload();
                let decoded = if bytes.len() > DEFAULT_MAX_MESSAGE_BYTES {
                    Err(DecodeError::TooLarge {
                        len: bytes.len(),
                        limit: DEFAULT_MAX_MESSAGE_BYTES,
                    })
                } else {
                    decode_counted(bytes, &self.key, DEFAULT_MAX_MESSAGE_BYTES, &self.metrics)
                };
                match decoded {
                    Ok(received) => return Ok(Some(received)),
                    Err(error) => {
                        count_decode_error(&mut self.logged, &self.key, &error, &self.metrics)
                    }
                }
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            // Returns at once if a notification came since the last receive.
            self.listener
                .timed_wait(|_| {}, left)
                .map_err(|e| BusError::shm("wait", e))?;
        }
    }
}

/// The newest message of one stream a consumer has taken, for a consumer that listens on both
/// channels: a copy of it from the other channel is not taken again, nor is an older message
/// that a slower channel delivers after a newer one (after a stall, Zenoh's queue still holds
/// messages that shared memory has already brought newer ones of): a stream is taken in order.
#[derive(Debug, Default)]
pub struct Newest {
    stamp_ns: Option<u64>,
}

/// What [`Newest::offer`] says of a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Offered {
    /// Newer than any taken: take it.
    Take,
    /// The one taken last, again (from the other channel).
    Duplicate,
    /// Older than one already taken.
    Superseded,
}

impl Newest {
    /// If the newest taken lies this far ahead of the clock, the clock went back: start afresh.
    const CLOCK_BACK_NS: u64 = 1_000_000_000;

    /// Whether to take the message with `header`, at `now_ns` (remembered if taken).
    pub fn offer(&mut self, header: &Header, now_ns: u64) -> Offered {
        let newest = self
            .stamp_ns
            .filter(|&n| n <= now_ns.saturating_add(Self::CLOCK_BACK_NS));
        let offered = match newest {
            Some(n) if header.stamp_ns == n => Offered::Duplicate,
            Some(n) if header.stamp_ns < n => Offered::Superseded,
            _ => Offered::Take,
        };
        if offered == Offered::Take {
            self.stamp_ns = Some(header.stamp_ns);
        }
        offered
    }
}

#[cfg(test)]
mod tests {
    use lidarfleet_proto::sensors::LaserScan;

    use super::*;

    #[test]
    fn a_stream_is_taken_once_and_in_order_whichever_channel_brings_it() {
        let mut newest = Newest::default();
        let at = |seq, stamp_ns| Header::new("r1", "lidar/front", seq, stamp_ns);
        let now = 10_000_000_000;
        assert_eq!(newest.offer(&at(7, 1_000), now), Offered::Take);
        assert_eq!(newest.offer(&at(7, 1_000), now), Offered::Duplicate);
        assert_eq!(newest.offer(&at(8, 26_000), now), Offered::Take);
        // Zenoh's copy of 7 comes after shared memory brought 8.
        assert_eq!(newest.offer(&at(7, 1_000), now), Offered::Superseded);
        // A restarted producer's sequence numbers start again, its stamps later: taken.
        assert_eq!(newest.offer(&at(0, 90_000), now), Offered::Take);
        // The clock went back by an hour: the next message is taken, and order holds from it.
        let hour = 3_600_000_000_000;
        let mut ahead = Newest::default();
        assert_eq!(ahead.offer(&at(1, now + hour), now + hour), Offered::Take);
        assert_eq!(ahead.offer(&at(2, now), now), Offered::Take);
        assert_eq!(ahead.offer(&at(1, now - 5), now), Offered::Superseded);
    }

    fn scan(seq: u64, ranges: usize) -> LaserScan {
        LaserScan {
            header: Header::new("r1", "lidar/front", seq, 1_000 + seq),
            angle_min_rad: -2.0,
            angle_increment_rad: 4.0 / ranges as f32,
            time_increment_s: 1e-5,
            range_min_m: 0.02,
            range_max_m: 30.0,
            ranges_m: (0..ranges).map(|i| 1.0 + i as f32 * 1e-3).collect(),
            intensities: Vec::new(),
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_second_producer_of_a_key_publishes_on_zenoh_alone() {
        let metrics = Metrics::new("test", "r1");
        let session = zenoh::open(zenoh::Config::default()).await.unwrap();
        let robot =
            lidarfleet_proto::RobotId::new(format!("second{}", std::process::id())).unwrap();
        let topic = lidarfleet_proto::topics::scan(&robot, "front");
        let mut zenoh_scans = crate::Subscriber::declare(&session, &topic, &metrics)
            .await
            .unwrap();
        let name = |n: &str| format!("local_unit_{n}_{}", std::process::id());
        let first = HostOutput::open(&session, &name("first"), &topic, &metrics)
            .await
            .unwrap();
        // The service takes one publisher: the second waits for it to go, then does without.
        let second = HostOutput::open(&session, &name("second"), &topic, &metrics)
            .await
            .unwrap();
        assert!(first.has_shared_memory() && !second.has_shared_memory());
        second.put(&scan(5, 1081)).await.unwrap();
        let received = tokio::time::timeout(Duration::from_secs(5), zenoh_scans.recv())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(received.message, scan(5, 1081));
        let text = metrics.render();
        assert!(text.contains("shm_unavailable"), "{text}");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn messages_cross_shared_memory_and_bad_ones_are_counted_and_skipped() {
        let metrics = Metrics::new("test", "r1");
        let session = zenoh::open(zenoh::Config::default()).await.unwrap();
        let robot = lidarfleet_proto::RobotId::new(format!("local{}", std::process::id())).unwrap();
        let topic = lidarfleet_proto::topics::scan(&robot, "front");
        let node = open_node(&format!("local_unit_sub_{}", std::process::id())).unwrap();
        let mut subscriber = HostSubscriber::create(&node, &topic, &metrics).unwrap();
        let output = HostOutput::open(
            &session,
            &format!("local_unit_pub_{}", std::process::id()),
            &topic,
            &metrics,
        )
        .await
        .unwrap();
        // Larger than the first sample size: the publisher allocates a larger segment.
        let big = scan(1, 16_000);
        output.put(&scan(0, 1081)).await.unwrap();
        output
            .put_encoded(b"LF\x01\x00 not a scan".to_vec())
            .await
            .unwrap();
        output.put(&big).await.unwrap();
        let first = subscriber
            .recv_timeout(Duration::from_secs(1))
            .unwrap()
            .expect("the first scan");
        assert_eq!(first.message, scan(0, 1081));
        let second = subscriber
            .recv_timeout(Duration::from_secs(1))
            .unwrap()
            .expect("the large scan, after the refused payload");
        assert_eq!(second.message, big);
        assert!(subscriber
            .recv_timeout(Duration::from_millis(50))
            .unwrap()
            .is_none());
        let text = metrics.render();
        assert!(
            text.contains("lidarfleet_decode_errors_total{stream=\"") && text.contains(topic.key()),
            "{text}"
        );
    }
}
