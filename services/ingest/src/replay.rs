//! Replay pacing.

use std::time::Duration;

/// How fast a file is replayed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rate {
    /// `1.0` is real time (by the records' timestamps), `2.0` twice as fast.
    Multiple(f64),
    /// No waiting: as fast as the transport takes the records.
    AsFastAsPossible,
}

impl std::str::FromStr for Rate {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if s == "max" {
            return Ok(Rate::AsFastAsPossible);
        }
        match s.parse::<f64>() {
            Ok(m) if m > 0.0 && m.is_finite() => Ok(Rate::Multiple(m)),
            _ => Err(format!(
                "{s:?} is neither a positive multiple of real time nor \"max\""
            )),
        }
    }
}

/// Decides when each record goes out. Record times are the file's, in nanoseconds; elapsed
/// times are since the replay started.
#[derive(Debug, Clone)]
pub struct Pacer {
    rate: Rate,
    first_record_ns: Option<u64>,
    last_record_ns: u64,
    /// Records whose time went backwards (they go out at once, after the previous one).
    pub backwards: u64,
}

impl Pacer {
    pub fn new(rate: Rate) -> Self {
        Self {
            rate,
            first_record_ns: None,
            last_record_ns: 0,
            backwards: 0,
        }
    }

    /// Starts over, for looping: the next record is again the first.
    pub fn restart(&mut self) {
        self.first_record_ns = None;
        self.last_record_ns = 0;
    }

    /// How long after the replay's start the record stamped `record_ns` is due.
    pub fn due_after_start(&mut self, record_ns: u64) -> Duration {
        let first = *self.first_record_ns.get_or_insert(record_ns);
        let record_ns = if record_ns < self.last_record_ns.max(first) {
            self.backwards += 1;
            self.last_record_ns.max(first)
        } else {
            record_ns
        };
        self.last_record_ns = record_ns;
        match self.rate {
            Rate::AsFastAsPossible => Duration::ZERO,
            Rate::Multiple(m) => Duration::from_secs_f64((record_ns - first) as f64 * 1e-9 / m),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_are_due_at_their_offsets_divided_by_the_rate() {
        let mut pacer = Pacer::new(Rate::Multiple(2.0));
        assert_eq!(pacer.due_after_start(5_000_000_000), Duration::ZERO);
        assert_eq!(
            pacer.due_after_start(6_000_000_000),
            Duration::from_millis(500)
        );
        let mut max = Pacer::new("max".parse().unwrap());
        assert_eq!(max.due_after_start(1), Duration::ZERO);
        assert_eq!(max.due_after_start(9_000_000_000), Duration::ZERO);
    }

    #[test]
    fn a_timestamp_going_backwards_is_held_and_counted() {
        let mut pacer = Pacer::new(Rate::Multiple(1.0));
        pacer.due_after_start(1_000_000_000);
        pacer.due_after_start(2_000_000_000);
        assert_eq!(pacer.due_after_start(500_000_000), Duration::from_secs(1));
        assert_eq!(pacer.backwards, 1);
        assert_eq!(pacer.due_after_start(3_000_000_000), Duration::from_secs(2));
    }

    #[test]
    fn bad_rates_are_refused_by_name() {
        assert!("0".parse::<Rate>().is_err());
        assert!("fast".parse::<Rate>().unwrap_err().contains("fast"));
    }
}
