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

/// Ticks at `start + k * period`, k = 1, 2, ..., to within the operating system's sleep
/// precision (tens of microseconds): tokio's timers round every deadline up to the next
/// millisecond, which a measurement stamped at its tick would carry as up to 1.5 ms of age.
/// A dedicated thread sleeps to each deadline and hands the tick to the async side; a tick the
/// consumer has not taken when the next falls due is skipped (tokio's
/// `MissedTickBehavior::Skip`). The thread ends with the ticker.
#[derive(Debug)]
pub struct PreciseTicker {
    ticks: tokio::sync::mpsc::Receiver<std::time::Instant>,
}

impl PreciseTicker {
    pub fn new(start: std::time::Instant, period: std::time::Duration) -> std::io::Result<Self> {
        assert!(!period.is_zero(), "a ticker needs a period");
        let (sender, ticks) = tokio::sync::mpsc::channel(1);
        std::thread::Builder::new()
            .name("precise-ticker".into())
            .spawn(move || {
                let mut next = start + period;
                loop {
                    let now = std::time::Instant::now();
                    if next > now {
                        std::thread::sleep(next - now);
                    }
                    match sender.try_send(next) {
                        Err(tokio::sync::mpsc::error::TrySendError::Closed(_)) => return,
                        Ok(()) | Err(tokio::sync::mpsc::error::TrySendError::Full(_)) => {}
                    }
                    // The next deadline still ahead (skipping any that passed while asleep late).
                    let behind = std::time::Instant::now().saturating_duration_since(next);
                    let missed = behind.as_nanos() / period.as_nanos();
                    next += period * (missed as u32 + 1);
                }
            })?;
        Ok(Self { ticks })
    }

    /// Waits for the next tick and returns its deadline.
    pub async fn tick(&mut self) -> std::time::Instant {
        self.ticks
            .recv()
            .await
            .expect("the ticker thread runs as long as its receiver")
    }
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, Instant};

    use super::PreciseTicker;

    #[tokio::test]
    async fn ticks_fall_on_their_deadlines_and_missed_ones_are_skipped() {
        let period = Duration::from_millis(20);
        let start = Instant::now();
        let mut ticker = PreciseTicker::new(start, period).expect("a thread");
        let on_the_grid = |deadline: Instant| {
            let since = (deadline - start).as_nanos();
            since > 0 && since.is_multiple_of(period.as_nanos())
        };
        let mut last = start;
        for k in 1..=3 {
            let deadline = ticker.tick().await;
            assert!(
                on_the_grid(deadline) && deadline > last,
                "tick {k}: {deadline:?}"
            );
            assert!(Instant::now() >= deadline, "tick {k} came early");
            last = deadline;
        }
        // Not taken for 8 periods: one tick waits, the ones after it were skipped, not queued.
        std::thread::sleep(period * 8);
        let waiting = ticker.tick().await;
        assert!(on_the_grid(waiting) && waiting <= last + period * 2);
        let next = ticker.tick().await;
        assert!(
            on_the_grid(next) && next >= last + period * 8,
            "missed ticks were not skipped: {:?} after the last taken",
            next - last
        );
    }
}
