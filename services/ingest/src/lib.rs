//! lidarfleet ingest core: everything between raw sensor bytes and proto messages that is not
//! a file format (those live in `lidarfleet-formats`), and that needs no socket or clock.
//!
//! - [`replay::Pacer`]: when each record of a file goes out, in real time, at a multiple, or
//!   as fast as possible; timestamps that go backwards are held, not obeyed.
//! - [`servo::SweepAssembler`]: a servo-swept 2D LiDAR's (tilt, scan) pairs into one 3D cloud,
//!   corrected for the LiDAR's offset from the servo axis and levelled by gravity.
//! - [`vibration::VibrationMonitor`]: standard deviation of vertical acceleration over a sliding
//!   window.
//! - [`watchdog::Watchdog`]: a sensor that stops sending turns stale after a set time.
//! - [`scip`]: the Hokuyo SCIP 2.0 protocol (encoding, checksums, responses, scans).

pub mod replay;
pub mod scip;
pub mod servo;
pub mod vibration;
pub mod watchdog;
