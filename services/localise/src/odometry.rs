//! Wheel odometry at a scan's time.
//!
//! Scans and odometry arrive on separate streams, and a localiser busy with a map-wide search
//! reads neither for a while: taking "the latest odometry received" for a scan then links it
//! to a pose from another moment, by as much as the robot drove meanwhile. [`OdometryHistory`]
//! keeps the last few seconds of odometry by stamp and gives the pose at any stamp within them,
//! interpolated between the two readings around it.

use std::collections::VecDeque;

use lidarfleet_proto::localisation::wrap_angle as wrap;
use lidarfleet_proto::localisation::Pose2;

/// How far past the newest reading a pose may be extrapolated (at its last speed).
pub const MAX_EXTRAPOLATION_NS: u64 = 100_000_000;

/// Readings further apart than this have a gap between them (a cut link, a stalled
/// publisher): the robot's path through it is not known to be straight, and the stamps in it
/// have no pose.
pub const MAX_GAP_NS: u64 = 500_000_000;

/// The readings of the last `span_ns`, oldest first.
#[derive(Debug, Clone)]
pub struct OdometryHistory {
    span_ns: u64,
    readings: VecDeque<(u64, Pose2)>,
}

impl OdometryHistory {
    /// Keeps readings up to `span_ns` older than the newest.
    pub fn new(span_ns: u64) -> Self {
        Self {
            span_ns,
            readings: VecDeque::new(),
        }
    }

    /// Adds a reading. One older than the newest (reordered in transit) is dropped: odometry
    /// is a running total, so nothing is lost by it; so is one that is not finite. Returns
    /// whether it was kept.
    pub fn push(&mut self, stamp_ns: u64, pose: Pose2) -> bool {
        let finite = [pose.x_m, pose.y_m, pose.yaw_rad]
            .iter()
            .all(|v| v.is_finite());
        if !finite || self.readings.back().is_some_and(|(s, _)| *s >= stamp_ns) {
            return false;
        }
        self.readings.push_back((stamp_ns, pose));
        while self
            .readings
            .front()
            .is_some_and(|(s, _)| stamp_ns - s > self.span_ns)
        {
            self.readings.pop_front();
        }
        true
    }

    pub fn newest(&self) -> Option<(u64, Pose2)> {
        self.readings.back().copied()
    }

    /// The pose at `stamp_ns`: interpolated between the readings around it; past the newest by
    /// at most [`MAX_EXTRAPOLATION_NS`], extrapolated from the last two; `None` before the
    /// oldest kept, further past the newest, or where the readings it lies between (or, past
    /// the newest, the last two) are more than [`MAX_GAP_NS`] apart.
    pub fn at(&self, stamp_ns: u64) -> Option<Pose2> {
        let k = self.readings.partition_point(|(s, _)| *s <= stamp_ns);
        let (before, after) = match k {
            0 => return None,
            k if k < self.readings.len() => (self.readings[k - 1], self.readings[k]),
            _ => {
                let newest = *self.readings.back()?;
                if stamp_ns - newest.0 > MAX_EXTRAPOLATION_NS {
                    return None;
                }
                if stamp_ns == newest.0 || self.readings.len() < 2 {
                    return Some(newest.1);
                }
                (self.readings[self.readings.len() - 2], newest)
            }
        };
        if stamp_ns == before.0 {
            return Some(before.1);
        }
        if after.0 - before.0 > MAX_GAP_NS {
            return None;
        }
        let t = (stamp_ns as f64 - before.0 as f64) / (after.0 as f64 - before.0 as f64);
        let (a, b) = (before.1, after.1);
        Some(Pose2 {
            x_m: a.x_m + t * (b.x_m - a.x_m),
            y_m: a.y_m + t * (b.y_m - a.y_m),
            yaw_rad: wrap(a.yaw_rad + t * wrap(b.yaw_rad - a.yaw_rad)),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(x_m: f64, yaw_deg: f64) -> Pose2 {
        Pose2 {
            x_m,
            y_m: 0.0,
            yaw_rad: yaw_deg.to_radians(),
        }
    }

    #[test]
    fn a_pose_between_readings_is_interpolated_and_past_them_extrapolated_a_little() {
        let mut history = OdometryHistory::new(1_000_000_000);
        // 1 m/s, turning from 170 deg through 180 to -170.
        for k in 0..3u64 {
            assert!(history.push(
                k * 20_000_000,
                pose(0.02 * k as f64, 170.0 + 10.0 * k as f64)
            ));
        }
        let mid = history.at(30_000_000).unwrap();
        assert!((mid.x_m - 0.03).abs() < 1e-9, "{mid:?}");
        assert!(
            (wrap(mid.yaw_rad - 185f64.to_radians())).abs() < 1e-9,
            "{mid:?}"
        );
        let ahead = history.at(60_000_000).unwrap();
        assert!((ahead.x_m - 0.06).abs() < 1e-9, "{ahead:?}");
        assert!(history.at(40_000_000 + MAX_EXTRAPOLATION_NS + 1).is_none());
        assert_eq!(history.at(0).unwrap(), pose(0.0, 170.0));
    }

    #[test]
    fn a_stamp_in_a_gap_of_the_readings_has_no_pose() {
        let mut history = OdometryHistory::new(60_000_000_000);
        // 1 m/s, then nothing for 10 s (a cut link) while the robot turns a corner.
        for k in 0..10u64 {
            history.push(k * 20_000_000, pose(0.02 * k as f64, 0.0));
        }
        let resumed = 180_000_000 + 10_000_000_000;
        history.push(resumed, pose(5.0, 90.0));
        assert!(history.at(5_000_000_000).is_none(), "in the gap");
        assert!(
            history.at(resumed + 20_000_000).is_none(),
            "extrapolated across it"
        );
        assert_eq!(history.at(resumed).unwrap(), pose(5.0, 90.0));
        history.push(resumed + 20_000_000, pose(5.0, 91.0));
        let ahead = history.at(resumed + 30_000_000).unwrap();
        assert!(
            (ahead.yaw_rad - 91.5f64.to_radians()).abs() < 1e-9,
            "{ahead:?}"
        );
        assert_eq!(history.at(100_000_000).unwrap().x_m, 0.1);
        assert_eq!(
            history.at(180_000_000).unwrap().x_m,
            0.18,
            "the last before"
        );
    }

    #[test]
    fn old_readings_go_and_late_or_broken_ones_are_dropped() {
        let mut history = OdometryHistory::new(100_000_000);
        for k in 0..20u64 {
            history.push(k * 20_000_000, pose(k as f64, 0.0));
        }
        assert!(
            !history.push(100_000_000, pose(-1.0, 0.0)),
            "older than the newest"
        );
        assert!(
            !history.push(390_000_000, pose(f64::NAN, 0.0)),
            "not finite"
        );
        // Kept: 280..380 ms.
        assert!(history.at(270_000_000).is_none());
        assert_eq!(history.at(280_000_000).unwrap().x_m, 14.0);
        assert_eq!(history.newest().unwrap().0, 380_000_000);
    }
}
