//! Lossless streams across cut links and full queues.
//!
//! Zenoh's reliable delivery holds only while the link lives: what a robot publishes while its
//! link to the base station is cut is gone. So the publisher of a lossless stream keeps the
//! last messages it sent, and answers queries for them on `<key>/history`
//! ([`keys::history`]); the subscriber watches each key's sequence numbers (every message's
//! header carries one) and, at a gap, asks for the missing ones and hands them over in order
//! before the message that revealed the gap. What the history no longer holds is counted as
//! `lidarfleet_drops_total{reason="unrecovered"}`, what it gave back as
//! `lidarfleet_recovered_total`.
//!
//! A gap shows itself with the next message, so a continuous stream (hazard lists come with
//! every frame) recovers as soon as the link is back. A sequence number lower than expected
//! means the publisher restarted: the count starts again from it.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use lidarfleet_proto::{
    decode_with_limit, encode, keys, Message, Topic, DEFAULT_MAX_MESSAGE_BYTES,
};
use zenoh::query::{ConsolidationMode, Query};
use zenoh::{Session, Wait};

use crate::metrics::{ReasonLabel, StreamLabel};
use crate::typed::{Publisher, Received, Subscriber, DEFAULT_QUEUE};
use crate::{BusError, Metrics};

/// Messages a lossless publisher keeps by default: hazard lists at 50 a second for 160 s.
pub const DEFAULT_HISTORY: usize = 8192;

/// How long a subscriber waits for the history's answer.
const RECOVERY_TIMEOUT: Duration = Duration::from_secs(3);

type History = Arc<Mutex<VecDeque<(u64, Vec<u8>)>>>;

/// Publishes `M` on a topic and keeps the last `capacity` messages for subscribers that missed
/// them.
pub struct LosslessPublisher<M> {
    publisher: Publisher<M>,
    history: History,
    capacity: usize,
    _queryable: zenoh::query::Queryable<()>,
}

impl<M> std::fmt::Debug for LosslessPublisher<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LosslessPublisher")
            .field("publisher", &self.publisher)
            .field("capacity", &self.capacity)
            .finish()
    }
}

impl<M: Message> LosslessPublisher<M> {
    /// Declares the publisher and its history's queryable.
    pub async fn declare(
        session: &Session,
        topic: &Topic<M>,
        capacity: usize,
        metrics: &Metrics,
    ) -> Result<Self, BusError> {
        let publisher = Publisher::declare(session, topic, metrics).await?;
        let history: History = Arc::new(Mutex::new(VecDeque::with_capacity(capacity.min(1024))));
        let answering = history.clone();
        let queryable = session
            .declare_queryable(keys::history(topic.key()))
            .callback(move |query| answer(&answering, &query))
            .await
            .map_err(|e| BusError::zenoh("declare history queryable", e))?;
        Ok(Self {
            publisher,
            history,
            capacity: capacity.max(1),
            _queryable: queryable,
        })
    }

    /// Keeps `message` in the history, then sends it. Never blocks on the network.
    pub async fn put(&self, message: &M) -> Result<(), BusError> {
        let bytes = encode(message)?;
        {
            let mut history = self.history.lock().unwrap_or_else(|e| e.into_inner());
            if history.len() == self.capacity {
                history.pop_front();
            }
            history.push_back((message.header().seq, bytes.clone()));
        }
        self.publisher.put_encoded(bytes).await
    }

    pub fn key(&self) -> &str {
        self.publisher.key()
    }
}

/// Replies to `?from=A;to=B` with every kept message whose sequence number is in `A..=B`, one
/// reply each, oldest first.
fn answer(history: &History, query: &Query) {
    let parameters = query.parameters();
    let bound = |name: &str| parameters.get(name).and_then(|v| v.parse::<u64>().ok());
    let (Some(from), Some(to)) = (bound("from"), bound("to")) else {
        let _ = query
            .reply_err("expected ?from=<seq>;to=<seq>".to_string())
            .wait();
        return;
    };
    let wanted: Vec<Vec<u8>> = history
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .iter()
        .filter(|(seq, _)| (from..=to).contains(seq))
        .map(|(_, bytes)| bytes.clone())
        .collect();
    for bytes in wanted {
        if let Err(e) = query.reply(query.key_expr().clone(), bytes).wait() {
            tracing::debug!("history reply failed: {e}");
            return;
        }
    }
}

/// Receives `M` from one or more lossless publishers (a key expression may match several
/// robots), filling gaps from their histories.
pub struct LosslessSubscriber<M> {
    subscriber: Subscriber<M>,
    session: Session,
    metrics: Metrics,
    /// Per key: the sequence number expected next.
    expected: HashMap<String, u64>,
    ready: VecDeque<Received<M>>,
}

impl<M> std::fmt::Debug for LosslessSubscriber<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LosslessSubscriber")
            .field("subscriber", &self.subscriber)
            .finish()
    }
}

impl<M: Message> LosslessSubscriber<M> {
    /// Subscribes to `key_expr` (for example `fleet/*/safety/hazards`).
    pub async fn declare(
        session: &Session,
        key_expr: &str,
        metrics: &Metrics,
    ) -> Result<Self, BusError> {
        Self::declare_with_queue(session, key_expr, DEFAULT_QUEUE, metrics).await
    }

    /// The same, with a receive queue of `queue` messages (what overflows it is recovered too).
    pub async fn declare_with_queue(
        session: &Session,
        key_expr: &str,
        queue: usize,
        metrics: &Metrics,
    ) -> Result<Self, BusError> {
        Ok(Self {
            subscriber: Subscriber::declare_key_with_queue(session, key_expr, queue, metrics)
                .await?,
            session: session.clone(),
            metrics: metrics.clone(),
            expected: HashMap::new(),
            ready: VecDeque::new(),
        })
    }

    /// The next message in sequence order: recovered ones first, then the one that showed the
    /// gap.
    pub async fn recv(&mut self) -> Result<Received<M>, BusError> {
        loop {
            if let Some(next) = self.ready.pop_front() {
                return Ok(next);
            }
            let received = self.subscriber.recv().await?;
            let seq = received.message.header().seq;
            match self.expected.get(&received.key).copied() {
                Some(expected) if seq > expected => {
                    let recovered = self.recover(&received.key, expected, seq - 1).await;
                    self.ready.extend(recovered);
                }
                Some(expected) if seq < expected => {
                    tracing::info!(key = received.key, seq, expected, "publisher restarted");
                }
                _ => {}
            }
            self.expected.insert(received.key.clone(), seq + 1);
            self.ready.push_back(received);
        }
    }

    /// Asks `key`'s history for `from..=to`; counts what came back and what did not.
    async fn recover(&mut self, key: &str, from: u64, to: u64) -> Vec<Received<M>> {
        let missing = to - from + 1;
        let mut found: Vec<Received<M>> = Vec::new();
        match self
            .session
            .get(format!("{}?from={from};to={to}", keys::history(key)))
            .consolidation(ConsolidationMode::None)
            .timeout(RECOVERY_TIMEOUT)
            .await
        {
            Ok(replies) => {
                while let Ok(reply) = replies.recv_async().await {
                    let Ok(sample) = reply.result() else { continue };
                    let bytes = sample.payload().to_bytes();
                    match decode_with_limit::<M>(&bytes, DEFAULT_MAX_MESSAGE_BYTES) {
                        Ok(message) if (from..=to).contains(&message.header().seq) => {
                            let latency_s = crate::clock::age_s(message.header().stamp_ns);
                            found.push(Received {
                                message,
                                key: key.to_string(),
                                latency_s,
                            });
                        }
                        Ok(_) => {}
                        Err(e) => tracing::warn!(key, "a history reply did not decode: {e}"),
                    }
                }
            }
            Err(e) => tracing::warn!(key, "could not query the history: {e}"),
        }
        found.sort_by_key(|r| r.message.header().seq);
        found.dedup_by_key(|r| r.message.header().seq);
        let recovered = found.len() as u64;
        let label = StreamLabel {
            stream: key.to_string(),
        };
        self.metrics
            .recovered
            .get_or_create(&label)
            .inc_by(recovered);
        if recovered < missing {
            self.metrics
                .drops
                .get_or_create(&ReasonLabel {
                    stream: key.to_string(),
                    reason: "unrecovered".into(),
                })
                .inc_by(missing - recovered);
            tracing::warn!(key, missing, recovered, "a gap the history could not fill");
        } else {
            tracing::info!(key, recovered, "filled a gap from the history");
        }
        found
    }
}

#[cfg(test)]
mod tests {
    use lidarfleet_proto::sensors::Imu;
    use lidarfleet_proto::{topics, Header, RobotId};

    use super::*;
    use crate::{open_session, TransportOptions};

    fn imu(seq: u64) -> Imu {
        Imu {
            header: Header::new("l1", "imu", seq, crate::clock::now_ns()),
            linear_acceleration_mps2: [0.0, 0.0, 9.81],
            angular_velocity_radps: [0.0; 3],
        }
    }

    async fn pair() -> (Session, Session) {
        let port = crate::ports::free_loopback_port().unwrap();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let a = open_session(&TransportOptions::peer(&[&endpoint], &[]))
            .await
            .unwrap();
        let b = open_session(&TransportOptions::peer(&["tcp/127.0.0.1:0"], &[&endpoint]))
            .await
            .unwrap();
        (a, b)
    }

    /// The subscriber's queue holds 2 messages and it reads none while 30 are sent: the 28 that
    /// overflowed come back from the history, in order. With a history of 10, the 18 it no
    /// longer holds are counted as lost.
    async fn overflow_then_read(history: usize) -> (Vec<u64>, String) {
        let (a, b) = pair().await;
        let metrics = Metrics::new("test", "l1");
        let topic = topics::imu(&RobotId::new("l1").unwrap());
        let publisher = LosslessPublisher::declare(&a, &topic, history, &metrics)
            .await
            .unwrap();
        let mut subscriber: LosslessSubscriber<Imu> =
            LosslessSubscriber::declare_with_queue(&b, topic.key(), 2, &metrics)
                .await
                .unwrap();
        while !publisher.publisher.has_subscribers().await {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        for seq in 0..30 {
            publisher.put(&imu(seq)).await.unwrap();
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        let mut seen = Vec::new();
        for _ in 0..2 {
            seen.push(next(&mut subscriber).await);
        }
        // The next message shows the gap.
        publisher.put(&imu(30)).await.unwrap();
        loop {
            let seq = next(&mut subscriber).await;
            seen.push(seq);
            if seq == 30 {
                break;
            }
        }
        (seen, metrics.render())
    }

    async fn next(subscriber: &mut LosslessSubscriber<Imu>) -> u64 {
        tokio::time::timeout(Duration::from_secs(10), subscriber.recv())
            .await
            .unwrap()
            .unwrap()
            .message
            .header
            .seq
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn what_a_full_queue_dropped_comes_back_from_the_history_in_order() {
        let (seen, text) = overflow_then_read(DEFAULT_HISTORY).await;
        assert_eq!(seen, (0..=30).collect::<Vec<_>>());
        assert!(
            text.contains("lidarfleet_recovered_total{stream=\"fleet/l1/imu\"} 28"),
            "{text}"
        );
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn what_the_history_no_longer_holds_is_counted_as_lost() {
        let (seen, text) = overflow_then_read(10).await;
        // Kept: 21..=30 at the time of the query (31 sent, history of 10).
        let mut expected: Vec<u64> = vec![0, 1];
        expected.extend(21..=30);
        assert_eq!(seen, expected);
        assert!(
            text.contains(
                "lidarfleet_drops_total{stream=\"fleet/l1/imu\",reason=\"unrecovered\"} 19"
            ),
            "{text}"
        );
    }
}
