//! lidarfleet transport, used by every process.
//!
//! - [`TransportOptions`] is the one set of Zenoh options (mode, endpoints, config file) that every
//!   binary flattens into its command line; [`open_session`] turns it into a session.
//! - [`Publisher`] and [`Subscriber`] are typed over the [`lidarfleet_proto`] messages and a
//!   [`Topic`](lidarfleet_proto::Topic): they encode and decode through the proto codec, apply the
//!   topic's delivery class, and count everything in [`Metrics`]. A subscriber that meets a bad
//!   payload logs its reason once, counts it, and goes on receiving.
//! - [`shm`] moves point clouds between processes on one host through iceoryx2 shared memory,
//!   written and read in place; [`local`] carries small typed messages (scans) the same way,
//!   beside Zenoh, for the consumers on the producer's host.
//! - [`Metrics`] is a Prometheus registry with the families every process shares (latency per
//!   stream, time per stage, messages in and out, decode errors, drops, memory and CPU) and
//!   [`metrics::serve`] the `/metrics` endpoint.
//! - [`lifecycle`] has the shutdown signal (SIGINT, SIGTERM) and the liveliness token.

pub mod access;
pub mod clock;
pub mod lifecycle;
pub mod local;
pub mod lossless;
pub mod metrics;
pub mod options;
pub mod ports;
pub mod shm;
pub mod typed;

pub use lossless::{LosslessPublisher, LosslessSubscriber};
pub use metrics::Metrics;
pub use options::{open_session, Mode, TransportOptions};
pub use typed::{Publisher, Received, Subscriber};

use thiserror::Error;

/// What can go wrong on the bus.
#[derive(Debug, Error)]
pub enum BusError {
    /// The transport options do not make a valid Zenoh configuration.
    #[error("invalid transport option {option}: {reason}")]
    Config {
        option: &'static str,
        reason: String,
    },
    /// Zenoh refused an operation.
    #[error("zenoh {operation} failed: {reason}")]
    Zenoh {
        operation: &'static str,
        reason: String,
    },
    /// An outgoing message broke its own invariants (a producer bug).
    #[error(transparent)]
    Encode(#[from] lidarfleet_proto::EncodeError),
    /// The subscriber's session was closed.
    #[error("subscription to {0} was closed")]
    Closed(String),
    /// iceoryx2 refused an operation.
    #[error("shared memory {operation} failed: {reason}")]
    Shm {
        operation: &'static str,
        reason: String,
    },
    /// The metrics endpoint could not be served.
    #[error("metrics endpoint on {addr}: {source}")]
    Metrics {
        addr: String,
        source: std::io::Error,
    },
}

impl BusError {
    pub(crate) fn zenoh(operation: &'static str, error: impl std::fmt::Display) -> Self {
        BusError::Zenoh {
            operation,
            reason: error.to_string(),
        }
    }
    pub(crate) fn shm(operation: &'static str, error: impl std::fmt::Debug) -> Self {
        BusError::Shm {
            operation,
            reason: format!("{error:?}"),
        }
    }
}
