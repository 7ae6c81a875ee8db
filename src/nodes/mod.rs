//! The processes. Each is thin: options, wiring of a core from `services/` to the bus.

pub mod ingest;
pub mod localise;
pub mod monitor;
pub mod preprocess;
pub mod router;
pub mod safety;
pub mod sim;
