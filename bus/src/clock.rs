//! Wall-clock time in the units the messages use.

use std::time::{SystemTime, UNIX_EPOCH};

/// Now, in nanoseconds since the Unix epoch (the unit of `Header::stamp_ns`).
pub fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}

/// Seconds from `stamp_ns` to now; 0 if the stamp lies in the future (clock skew between hosts).
pub fn age_s(stamp_ns: u64) -> f64 {
    now_ns().saturating_sub(stamp_ns) as f64 * 1e-9
}
