//! A sensor that stops sending is stale after `stale_after`.

use std::time::Duration;

/// What changed at a check.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Change {
    None,
    BecameStale,
    BecameFresh,
}

/// Tracks the last time a sensor was heard from; times are since any fixed origin.
#[derive(Debug, Clone)]
pub struct Watchdog {
    stale_after: Duration,
    last_heard: Option<Duration>,
    stale: bool,
}

impl Watchdog {
    /// A sensor not heard from yet counts as stale.
    pub fn new(stale_after: Duration) -> Self {
        Self {
            stale_after,
            last_heard: None,
            stale: true,
        }
    }

    /// The sensor sent something at `now`.
    pub fn feed(&mut self, now: Duration) -> Change {
        self.last_heard = Some(now);
        if self.stale {
            self.stale = false;
            Change::BecameFresh
        } else {
            Change::None
        }
    }

    /// Whether the sensor went stale by `now`.
    pub fn check(&mut self, now: Duration) -> Change {
        let silent = self
            .last_heard
            .is_none_or(|t| now.saturating_sub(t) > self.stale_after);
        if silent && !self.stale {
            self.stale = true;
            Change::BecameStale
        } else {
            Change::None
        }
    }

    pub fn is_stale(&self) -> bool {
        self.stale
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn silence_longer_than_the_limit_is_stale_and_a_packet_makes_it_fresh() {
        let ms = Duration::from_millis;
        let mut dog = Watchdog::new(ms(500));
        assert!(dog.is_stale());
        assert_eq!(dog.feed(ms(0)), Change::BecameFresh);
        assert_eq!(dog.check(ms(400)), Change::None);
        assert_eq!(dog.check(ms(501)), Change::BecameStale);
        assert_eq!(dog.check(ms(900)), Change::None);
        assert_eq!(dog.feed(ms(1000)), Change::BecameFresh);
    }
}
