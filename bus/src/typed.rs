//! Typed publishers and subscribers over the proto messages.
//!
//! The delivery class of a [`Topic`] decides the Zenoh QoS:
//!
//! | class | reliability | congestion | priority | express |
//! |---|---|---|---|---|
//! | `SensorData` | best effort | drop | data high | no |
//! | `SafetyCritical` | reliable | drop | real time | yes |
//! | `Lossless` | reliable | drop | interactive high | no |
//! | `Status` | reliable | drop | data | no |
//!
//! No class blocks: a slow or absent remote subscriber can never stall the producer (a safety
//! loop on the robot must not wait on the network). What a congested link drops is counted by
//! the subscriber's sequence-gap check and by Zenoh; lossless streams recover what they missed
//! from the publisher's history ([`crate::lossless`]).

use std::collections::HashSet;
use std::marker::PhantomData;

use lidarfleet_proto::{
    decode_with_limit, encode, DecodeError, DeliveryClass, Message, Topic,
    DEFAULT_MAX_MESSAGE_BYTES,
};
use prometheus_client::metrics::counter::Counter;
use tokio::sync::mpsc;
use zenoh::qos::{CongestionControl, Priority, Reliability};
use zenoh::sample::Sample;
use zenoh::Session;

use crate::clock::age_s;
use crate::metrics::{ReasonLabel, StreamLabel};
use crate::{BusError, Metrics};

/// Messages a subscriber queues before it drops (and counts) new ones.
pub const DEFAULT_QUEUE: usize = 64;

struct Qos {
    reliability: Reliability,
    congestion: CongestionControl,
    priority: Priority,
    express: bool,
}

fn qos(class: DeliveryClass) -> Qos {
    let (reliability, priority, express) = match class {
        DeliveryClass::SensorData => (Reliability::BestEffort, Priority::DataHigh, false),
        DeliveryClass::SafetyCritical => (Reliability::Reliable, Priority::RealTime, true),
        DeliveryClass::Lossless => (Reliability::Reliable, Priority::InteractiveHigh, false),
        DeliveryClass::Status => (Reliability::Reliable, Priority::Data, false),
    };
    Qos {
        reliability,
        congestion: CongestionControl::Drop,
        priority,
        express,
    }
}

/// Publishes messages of type `M` on one topic.
pub struct Publisher<M> {
    inner: zenoh::pubsub::Publisher<'static>,
    key: String,
    messages_out: Counter,
    bytes_out: Counter,
    message: PhantomData<fn(M)>,
}

impl<M> std::fmt::Debug for Publisher<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Publisher").field("key", &self.key).finish()
    }
}

impl<M: Message> Publisher<M> {
    /// Declares a publisher for `topic` with the QoS of its delivery class.
    pub async fn declare(
        session: &Session,
        topic: &Topic<M>,
        metrics: &Metrics,
    ) -> Result<Self, BusError> {
        let qos = qos(topic.class());
        let inner = session
            .declare_publisher(topic.key().to_string())
            .reliability(qos.reliability)
            .congestion_control(qos.congestion)
            .priority(qos.priority)
            .express(qos.express)
            .await
            .map_err(|e| BusError::zenoh("declare publisher", e))?;
        let label = StreamLabel {
            stream: topic.key().to_string(),
        };
        Ok(Self {
            inner,
            key: topic.key().to_string(),
            messages_out: metrics.messages_out.get_or_create(&label).clone(),
            bytes_out: metrics.bytes_out.get_or_create(&label).clone(),
            message: PhantomData,
        })
    }

    /// Encodes and sends `message`. Never blocks on the network.
    pub async fn put(&self, message: &M) -> Result<(), BusError> {
        let bytes = encode(message)?;
        self.put_encoded(bytes).await
    }

    /// Sends bytes that [`encode`] produced for this type.
    pub async fn put_encoded(&self, bytes: Vec<u8>) -> Result<(), BusError> {
        let len = bytes.len() as u64;
        self.inner
            .put(bytes)
            .await
            .map_err(|e| BusError::zenoh("put", e))?;
        self.messages_out.inc();
        self.bytes_out.inc_by(len);
        Ok(())
    }

    /// Whether any Zenoh subscriber (in another process, on any host) matches this key. Producers
    /// of large data skip encoding while this is false.
    pub async fn has_subscribers(&self) -> bool {
        self.inner
            .matching_status()
            .await
            .map(|s| s.matching())
            .unwrap_or(true)
    }

    pub fn key(&self) -> &str {
        &self.key
    }
}

/// A payload as it arrived, before decoding.
#[derive(Debug)]
pub struct RawSample {
    pub key: String,
    pub sample: Sample,
}

/// Receives raw payloads on a key expression (wildcards allowed) through a bounded queue; when
/// the queue is full, new samples are dropped and counted as `queue_full`.
pub struct RawSubscriber {
    _inner: zenoh::pubsub::Subscriber<()>,
    receiver: mpsc::Receiver<Sample>,
    key_expr: String,
}

impl std::fmt::Debug for RawSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RawSubscriber")
            .field("key_expr", &self.key_expr)
            .finish()
    }
}

impl RawSubscriber {
    pub async fn declare(
        session: &Session,
        key_expr: &str,
        queue: usize,
        metrics: &Metrics,
    ) -> Result<Self, BusError> {
        let (sender, receiver) = mpsc::channel(queue.max(1));
        let metrics = metrics.clone();
        let inner = session
            .declare_subscriber(key_expr.to_string())
            .callback(move |sample: Sample| {
                if let Err(mpsc::error::TrySendError::Full(sample)) = sender.try_send(sample) {
                    metrics.count_drop(sample.key_expr().as_str(), "queue_full");
                }
            })
            .await
            .map_err(|e| BusError::zenoh("declare subscriber", e))?;
        Ok(Self {
            _inner: inner,
            receiver,
            key_expr: key_expr.to_string(),
        })
    }

    /// The next sample, or an error once the session is closed.
    pub async fn recv(&mut self) -> Result<RawSample, BusError> {
        let sample = self
            .receiver
            .recv()
            .await
            .ok_or_else(|| BusError::Closed(self.key_expr.clone()))?;
        Ok(RawSample {
            key: sample.key_expr().as_str().to_string(),
            sample,
        })
    }
}

/// A decoded message and where it came from.
#[derive(Debug)]
pub struct Received<M> {
    pub message: M,
    pub key: String,
    /// Acquisition to receipt.
    pub latency_s: f64,
}

/// Receives messages of type `M`. Bad payloads are logged once per reason, counted in
/// `lidarfleet_decode_errors_total{stream, reason}` and skipped.
pub struct Subscriber<M> {
    raw: RawSubscriber,
    metrics: Metrics,
    max_bytes: usize,
    logged: HashSet<&'static str>,
    message: PhantomData<fn() -> M>,
}

impl<M> std::fmt::Debug for Subscriber<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Subscriber")
            .field("raw", &self.raw)
            .finish()
    }
}

impl<M: Message> Subscriber<M> {
    /// Subscribes to `topic` with the default queue.
    pub async fn declare(
        session: &Session,
        topic: &Topic<M>,
        metrics: &Metrics,
    ) -> Result<Self, BusError> {
        Self::declare_key(session, topic.key(), metrics).await
    }

    /// Subscribes to any key expression that carries `M` (for example `fleet/*/safety/state`).
    pub async fn declare_key(
        session: &Session,
        key_expr: &str,
        metrics: &Metrics,
    ) -> Result<Self, BusError> {
        Self::declare_key_with_queue(session, key_expr, DEFAULT_QUEUE, metrics).await
    }

    /// The same, queueing up to `queue` messages before it drops (and counts) new ones.
    pub async fn declare_key_with_queue(
        session: &Session,
        key_expr: &str,
        queue: usize,
        metrics: &Metrics,
    ) -> Result<Self, BusError> {
        let raw = RawSubscriber::declare(session, key_expr, queue, metrics).await?;
        Ok(Self {
            raw,
            metrics: metrics.clone(),
            max_bytes: DEFAULT_MAX_MESSAGE_BYTES,
            logged: HashSet::new(),
            message: PhantomData,
        })
    }

    /// Refuses payloads over `max_bytes` (default [`DEFAULT_MAX_MESSAGE_BYTES`]).
    pub fn with_max_bytes(mut self, max_bytes: usize) -> Self {
        self.max_bytes = max_bytes;
        self
    }

    /// The next valid message; bad ones are counted and skipped.
    pub async fn recv(&mut self) -> Result<Received<M>, BusError> {
        loop {
            let raw = self.raw.recv().await?;
            match self.decode(&raw) {
                Ok(received) => return Ok(received),
                Err(error) => self.count_error(&raw.key, &error),
            }
        }
    }

    fn decode(&self, raw: &RawSample) -> Result<Received<M>, DecodeError> {
        let payload = raw.sample.payload();
        if payload.len() > self.max_bytes {
            return Err(DecodeError::TooLarge {
                len: payload.len(),
                limit: self.max_bytes,
            });
        }
        decode_counted(&payload.to_bytes(), &raw.key, self.max_bytes, &self.metrics)
    }

    fn count_error(&mut self, key: &str, error: &DecodeError) {
        count_decode_error(&mut self.logged, key, error, &self.metrics);
    }
}

/// Decodes a payload received on `key` and counts it (messages and bytes in, latency).
pub(crate) fn decode_counted<M: Message>(
    bytes: &[u8],
    key: &str,
    max_bytes: usize,
    metrics: &Metrics,
) -> Result<Received<M>, DecodeError> {
    let message: M = decode_with_limit(bytes, max_bytes)?;
    let latency_s = age_s(message.header().stamp_ns);
    let label = StreamLabel {
        stream: key.to_string(),
    };
    metrics.messages_in.get_or_create(&label).inc();
    metrics
        .bytes_in
        .get_or_create(&label)
        .inc_by(bytes.len() as u64);
    metrics.latency.get_or_create(&label).observe(latency_s);
    Ok(Received {
        message,
        key: key.to_string(),
        latency_s,
    })
}

/// Counts a refused payload and logs the first one of each reason (`logged` remembers which).
pub(crate) fn count_decode_error(
    logged: &mut HashSet<&'static str>,
    key: &str,
    error: &DecodeError,
    metrics: &Metrics,
) {
    let reason = error.reason();
    metrics
        .decode_errors
        .get_or_create(&ReasonLabel {
            stream: key.to_string(),
            reason: reason.to_string(),
        })
        .inc();
    if logged.insert(reason) {
        tracing::warn!(
            stream = key,
            reason,
            "refused a payload: {error} (further ones with this reason are only counted)"
        );
    } else {
        tracing::debug!(stream = key, reason, "refused a payload: {error}");
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use lidarfleet_proto::sensors::Imu;
    use lidarfleet_proto::{topics, Header, RobotId};

    use super::*;
    use crate::{open_session, TransportOptions};

    fn imu(seq: u64) -> Imu {
        Imu {
            header: Header::new("u1", "imu", seq, crate::clock::now_ns()),
            linear_acceleration_mps2: [0.0, 0.0, 9.81],
            angular_velocity_radps: [0.0; 3],
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_subscriber_fed_garbage_counts_it_and_keeps_receiving() {
        let port = crate::ports::free_loopback_port().unwrap();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let a = open_session(&TransportOptions::peer(&[&endpoint], &[]))
            .await
            .unwrap();
        let b = open_session(&TransportOptions::peer(&["tcp/127.0.0.1:0"], &[&endpoint]))
            .await
            .unwrap();
        let metrics = Metrics::new("test", "u1");
        let topic = topics::imu(&RobotId::new("u1").unwrap());
        let mut subscriber = Subscriber::declare(&b, &topic, &metrics).await.unwrap();
        let publisher = Publisher::declare(&a, &topic, &metrics).await.unwrap();
        // Same priority as the typed publisher, so both share one queue and arrive in order.
        let raw = a
            .declare_publisher(topic.key().to_string())
            .priority(Priority::DataHigh)
            .await
            .unwrap();
        while !publisher.has_subscribers().await {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let mut nan = encode(&imu(0)).unwrap();
        // The last 8 bytes are the z angular rate (f64 little-endian): make it NaN.
        let at = nan.len() - 8;
        nan[at..].copy_from_slice(&f64::NAN.to_le_bytes());
        for seq in 0..5 {
            raw.put(vec![1, 2, 3]).await.unwrap();
            raw.put(nan.clone()).await.unwrap();
            publisher.put(&imu(seq)).await.unwrap();
        }
        for seq in 0..5 {
            let received = tokio::time::timeout(Duration::from_secs(10), subscriber.recv())
                .await
                .unwrap()
                .unwrap();
            assert_eq!(received.message.header.seq, seq);
            assert_eq!(received.key, topic.key());
        }
        let text = metrics.render();
        let key = topic.key();
        assert!(
            text.contains(&format!(
                "lidarfleet_decode_errors_total{{stream=\"{key}\",reason=\"too_short\"}} 5"
            )),
            "{text}"
        );
        assert!(
            text.contains(&format!(
                "lidarfleet_decode_errors_total{{stream=\"{key}\",reason=\"invalid\"}} 5"
            )),
            "{text}"
        );
        assert!(
            text.contains(&format!(
                "lidarfleet_messages_in_total{{stream=\"{key}\"}} 5"
            )),
            "{text}"
        );
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn two_clients_exchange_messages_through_a_router() {
        let port = crate::ports::free_loopback_port().unwrap();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let router = TransportOptions {
            mode: crate::Mode::Router,
            ..TransportOptions::peer(&[&endpoint], &[])
        };
        let client = TransportOptions {
            mode: crate::Mode::Client,
            ..TransportOptions::peer(&[], &[&endpoint])
        };
        let _router = open_session(&router).await.unwrap();
        let (a, b) = (
            open_session(&client).await.unwrap(),
            open_session(&client).await.unwrap(),
        );
        let metrics = Metrics::new("test", "u2");
        let topic = topics::imu(&RobotId::new("u2").unwrap());
        let mut subscriber = Subscriber::declare(&b, &topic, &metrics).await.unwrap();
        let publisher = Publisher::declare(&a, &topic, &metrics).await.unwrap();
        while !publisher.has_subscribers().await {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        publisher.put(&imu(7)).await.unwrap();
        let received = tokio::time::timeout(Duration::from_secs(10), subscriber.recv())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(received.message.header.seq, 7);
    }
}
