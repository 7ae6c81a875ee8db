//! Point clouds between processes on one host, through iceoryx2 shared memory, without copies.
//!
//! The producer loans a sample of [`ShmCloud`] from its shared-memory segment, writes the header
//! and points into it in place ([`CloudPublisher::publish`]) and sends it; iceoryx2 hands each
//! subscriber a pointer to the same sample. [`CloudSubscriber::recv_timeout`] returns a
//! [`CloudSample`] that dereferences into the producer's pages. An event service next to each
//! cloud service wakes subscribers, so they sleep instead of polling.
//!
//! Who uses this channel and who uses Zenoh is decided by where the consumer runs: a consumer
//! started on the same host (same IPC namespace; in Compose, the same robot's container group)
//! opens the iceoryx2 service for the cloud's key; a consumer elsewhere subscribes to the Zenoh
//! key. The producer always writes to shared memory, and serialises a copy for Zenoh only while
//! Zenoh reports a matching subscriber.
//!
//! A process that crashes leaves its ports and segments behind, and, killed part way through
//! creating something, files iceoryx2 would wait on forever; [`open_node`] removes both before
//! creating its node, and an opener that finds a service hanging in creation removes them and
//! tries again ([`cleanup`]), so a restarted process starts clean.

use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as ShmPublisher;
use iceoryx2::port::subscriber::Subscriber as ShmSubscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use lidarfleet_proto::keys;
use lidarfleet_proto::shm::{ShmCloud, ShmCloudHeader};
use lidarfleet_proto::{Frame, Header};

use crate::{BusError, Metrics};

pub mod cleanup;

pub(crate) use cleanup::with_stale_publisher_retry;
pub use cleanup::{cleanup_dead_nodes, dead_node_names, Cleaned};
use cleanup::{event_hangs, open_past_unfinished, publish_subscribe_hangs};

/// The iceoryx2 service flavour: inter-process, ports usable from any thread.
pub type ShmService = ipc_threadsafe::Service;

/// Samples a subscriber holds before the oldest is overwritten; clouds are superseded, not queued.
const SUBSCRIBER_BUFFER: usize = 2;
const MAX_SUBSCRIBERS: usize = 4;

/// Creates this process's iceoryx2 node named `name`, after removing what dead processes left.
pub fn open_node(name: &str) -> Result<Node<ShmService>, BusError> {
    let cleaned = cleanup_dead_nodes();
    if cleaned.nodes > 0 {
        tracing::info!(
            cleaned = cleaned.nodes,
            "removed shared-memory resources of dead processes"
        );
    }
    let node_name = NodeName::new(name).map_err(|e| BusError::shm("node name", e))?;
    NodeBuilder::new()
        .name(&node_name)
        .config(&node_config())
        // tokio owns SIGINT and SIGTERM.
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ShmService>()
        .map_err(|e| BusError::shm("create node", e))
}

/// iceoryx2's settings for lidarfleet's nodes: dead nodes are removed by [`open_node`] alone,
/// not by iceoryx2 whenever any node is created or dropped. iceoryx2 0.10's own clean-up panics
/// when the node it took for dead is one that another process is creating at that instant
/// (upstream issue 1880), which took down whichever process happened to start beside another.
fn node_config() -> Config {
    let mut config = Config::global_config().clone();
    config.global.node.cleanup_dead_nodes_on_creation = false;
    config.global.node.cleanup_dead_nodes_on_destruction = false;
    config
}

pub(crate) fn service_names(key: &str) -> Result<(ServiceName, ServiceName), BusError> {
    let data = keys::shm_service(key);
    let event = format!("{data}/ready");
    Ok((
        ServiceName::new(&data).map_err(|e| BusError::shm("service name", e))?,
        ServiceName::new(&event).map_err(|e| BusError::shm("service name", e))?,
    ))
}

type CloudPort =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ShmService, ShmCloud, ()>;

fn open_service(node: &Node<ShmService>, name: &ServiceName) -> Result<CloudPort, BusError> {
    open_past_unfinished(
        "open cloud service",
        || {
            node.service_builder(name)
                .publish_subscribe::<ShmCloud>()
                .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
                .history_size(0)
                .max_subscribers(MAX_SUBSCRIBERS)
                .max_publishers(1)
                .enable_safe_overflow(true)
                .open_or_create()
        },
        publish_subscribe_hangs,
    )
}

/// The event service named `event` with which a data service's producer wakes its subscribers.
fn open_event_service(
    node: &Node<ShmService>,
    event: &ServiceName,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ShmService>, BusError> {
    open_past_unfinished(
        "open event service",
        || node.service_builder(event).event().open_or_create(),
        event_hangs,
    )
}

/// The notifier with which a producer wakes the subscribers of a data service (its event service
/// is named `event`).
pub(crate) fn open_notifier(
    node: &Node<ShmService>,
    event: &ServiceName,
) -> Result<Notifier<ShmService>, BusError> {
    open_event_service(node, event)?
        .notifier_builder()
        .create()
        .map_err(|e| BusError::shm("create notifier", e))
}

/// The listener on which a subscriber of a data service sleeps until its producer notifies.
pub(crate) fn open_listener(
    node: &Node<ShmService>,
    event: &ServiceName,
) -> Result<Listener<ShmService>, BusError> {
    open_event_service(node, event)?
        .listener_builder()
        .create()
        .map_err(|e| BusError::shm("create listener", e))
}

/// Writes clouds into shared memory for subscribers on this host.
#[derive(Debug)]
pub struct CloudPublisher {
    publisher: ShmPublisher<ShmService, ShmCloud, ()>,
    notifier: Notifier<ShmService>,
}

impl CloudPublisher {
    /// A publisher for the cloud on Zenoh key `key` (the service is named after it).
    pub fn create(node: &Node<ShmService>, key: &str) -> Result<Self, BusError> {
        let (data, event) = service_names(key)?;
        let service = open_service(node, &data)?;
        let publisher = with_stale_publisher_retry(|| {
            service.publisher_builder().max_loaned_samples(2).create()
        })?;
        Ok(Self {
            publisher,
            notifier: open_notifier(node, &event)?,
        })
    }

    /// Loans a sample, writes the header, lets `fill` push points into it in place, sends it
    /// and wakes the subscribers. Returns how many subscribers received it.
    pub fn publish(
        &self,
        header: &Header,
        frame: Frame,
        fill: impl FnOnce(&mut ShmCloud),
    ) -> Result<usize, BusError> {
        let mut sample = self
            .publisher
            .loan_uninit()
            .map_err(|e| BusError::shm("loan", e))?;
        fill(ShmCloud::init_in_place(
            sample.payload_mut(),
            ShmCloudHeader::new(header, frame),
        ));
        // SAFETY: init_in_place wrote every field that needs initialising (the point storage
        // is MaybeUninit), so the payload is a valid ShmCloud.
        let sample = unsafe { sample.assume_init() };
        let delivered = sample.send().map_err(|e| BusError::shm("send", e))?;
        if delivered > 0 {
            self.notifier
                .notify()
                .map_err(|e| BusError::shm("notify", e))?;
        }
        Ok(delivered)
    }
}

/// Where a producer's clouds go: iceoryx2 on this host, always; Zenoh, serialised from the
/// shared-memory sample, only while a subscriber elsewhere matches.
#[derive(Debug)]
pub struct CloudOutput {
    shm: CloudPublisher,
    zenoh: crate::Publisher<lidarfleet_proto::sensors::PointCloud>,
    _node: Node<ShmService>,
}

impl CloudOutput {
    /// Opens both channels for `topic` (the node is named `node_name`).
    pub async fn open(
        session: &zenoh::Session,
        node_name: &str,
        topic: &lidarfleet_proto::Topic<lidarfleet_proto::sensors::PointCloud>,
        metrics: &Metrics,
    ) -> Result<Self, BusError> {
        let node = open_node(node_name)?;
        let shm = CloudPublisher::create(&node, topic.key())?;
        let zenoh = crate::Publisher::declare(session, topic, metrics).await?;
        Ok(Self {
            shm,
            zenoh,
            _node: node,
        })
    }

    pub fn key(&self) -> &str {
        self.zenoh.key()
    }

    /// Lets `fill` write the cloud into a loaned sample, sends it to local subscribers, then to
    /// remote ones if any. Returns the number of points.
    pub async fn publish(
        &self,
        header: &Header,
        frame: Frame,
        fill: impl FnOnce(&mut ShmCloud),
    ) -> Result<usize, BusError> {
        let remote = self.zenoh.has_subscribers().await;
        let mut message = None;
        let mut points = 0;
        self.shm.publish(header, frame, |cloud| {
            fill(cloud);
            points = cloud.len();
            if remote {
                message = cloud.to_message();
            }
        })?;
        if let Some(message) = message {
            self.zenoh.put(&message).await?;
        }
        Ok(points)
    }
}

/// A received cloud, still in the producer's shared memory.
pub type CloudSample = Sample<ShmService, ShmCloud, ()>;

/// Reads clouds that a process on this host wrote.
#[derive(Debug)]
pub struct CloudSubscriber {
    subscriber: ShmSubscriber<ShmService, ShmCloud, ()>,
    listener: Listener<ShmService>,
}

impl CloudSubscriber {
    pub fn create(node: &Node<ShmService>, key: &str) -> Result<Self, BusError> {
        let (data, event) = service_names(key)?;
        let subscriber = open_service(node, &data)?
            .subscriber_builder()
            .create()
            .map_err(|e| BusError::shm("create subscriber", e))?;
        Ok(Self {
            subscriber,
            listener: open_listener(node, &event)?,
        })
    }

    /// The next cloud, waiting up to `timeout` for one; `None` if none came.
    pub fn recv_timeout(&self, timeout: Duration) -> Result<Option<CloudSample>, BusError> {
        if let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| BusError::shm("receive", e))?
        {
            return Ok(Some(sample));
        }
        self.listener
            .timed_wait(|_| {}, timeout)
            .map_err(|e| BusError::shm("wait", e))?;
        self.subscriber
            .receive()
            .map_err(|e| BusError::shm("receive", e))
    }
}

#[cfg(test)]
mod tests {
    use lidarfleet_proto::shm::ShmPoint;

    use super::*;

    #[test]
    fn a_cloud_written_in_place_is_read_in_place() {
        let node = open_node("shm_unit_test").unwrap();
        let key = format!("fleet/test{}/lidar/top/cloud", std::process::id());
        let publisher = CloudPublisher::create(&node, &key).unwrap();
        let subscriber = CloudSubscriber::create(&node, &key).unwrap();
        let header = Header::new("r1", "lidar/top", 3, 99);
        let delivered = publisher
            .publish(&header, Frame::Sensor, |cloud| {
                for i in 0..50_000 {
                    let p = ShmPoint {
                        x_m: i as f32,
                        y_m: 0.0,
                        z_m: 1.0,
                        intensity: 0.0,
                        ring: 1,
                        label: 0,
                        reserved: 0,
                    };
                    cloud.push(p).unwrap();
                }
            })
            .unwrap();
        assert_eq!(delivered, 1);
        let sample = subscriber
            .recv_timeout(Duration::from_secs(1))
            .unwrap()
            .expect("a cloud");
        let cloud = sample.payload();
        assert_eq!(cloud.len(), 50_000);
        assert_eq!(cloud.points()[49_999].x_m, 49_999.0);
        assert_eq!(cloud.header.to_header().unwrap(), header);
    }
}
