//! Whether the robot's odometry agrees with its localised pose: wheels that spin on a slippery
//! floor, a robot being pushed or carried, or an odometry stream that froze all make the speed
//! safety plans with wrong, so a sustained disagreement is an input fault (and a stop).

use std::collections::VecDeque;

use lidarfleet_proto::localisation::Pose2;

#[derive(Debug, Clone)]
pub struct SpeedCheck {
    /// Poses over this long give the localised speed.
    pub window_s: f64,
    /// Disagreement tolerated, and for how long before it is a fault.
    pub tolerance_mps: f64,
    pub hold_s: f64,
    poses: VecDeque<(f64, Pose2)>,
    disagreeing_since: Option<f64>,
}

impl Default for SpeedCheck {
    fn default() -> Self {
        Self {
            window_s: 0.5,
            tolerance_mps: 0.3,
            hold_s: 0.5,
            poses: VecDeque::new(),
            disagreeing_since: None,
        }
    }
}

impl SpeedCheck {
    /// A localised pose at time `t_s` (only poses the localiser is tracking with).
    pub fn pose(&mut self, t_s: f64, pose: Pose2) {
        self.poses.push_back((t_s, pose));
        while self
            .poses
            .front()
            .is_some_and(|(t, _)| t_s - t > 2.0 * self.window_s)
        {
            self.poses.pop_front();
        }
    }

    /// The speed the poses show over the last window, if they span most of it and are recent.
    pub fn pose_speed_mps(&self, now_s: f64) -> Option<f64> {
        let &(t1, p1) = self.poses.back()?;
        if now_s - t1 > self.window_s {
            return None; // no recent pose: nothing to compare with
        }
        let &(t0, p0) = self.poses.iter().find(|(t, _)| t1 - t <= self.window_s)?;
        (t1 - t0 >= 0.8 * self.window_s)
            .then(|| (p1.x_m - p0.x_m).hypot(p1.y_m - p0.y_m) / (t1 - t0))
    }

    /// A fault, in words, once odometry's speed has disagreed with the poses' for `hold_s`.
    pub fn check(&mut self, now_s: f64, odometry_mps: f64) -> Option<String> {
        let Some(localised) = self.pose_speed_mps(now_s) else {
            self.disagreeing_since = None;
            return None;
        };
        if (localised - odometry_mps.abs()).abs() <= self.tolerance_mps {
            self.disagreeing_since = None;
            return None;
        }
        let since = *self.disagreeing_since.get_or_insert(now_s);
        (now_s - since >= self.hold_s).then(|| {
            format!(
                "odometry ({:.2} m/s) contradicts the pose ({localised:.2} m/s over {:.1} s)",
                odometry_mps.abs(),
                self.window_s
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drive(
        check: &mut SpeedCheck,
        from_s: f64,
        to_s: f64,
        pose_mps: f64,
        odom_mps: f64,
    ) -> Option<String> {
        let mut fault = None;
        let mut t = from_s;
        while t < to_s {
            check.pose(
                t,
                Pose2 {
                    x_m: pose_mps * t,
                    y_m: 0.0,
                    yaw_rad: 0.0,
                },
            );
            fault = check.check(t, odom_mps);
            t += 0.05;
        }
        fault
    }

    #[test]
    fn agreeing_speeds_pass_and_a_sustained_disagreement_is_a_fault() {
        let mut check = SpeedCheck::default();
        assert_eq!(drive(&mut check, 0.0, 3.0, 1.0, 0.95), None);
        // The wheels report standing still while the robot moves at 1 m/s (pushed, slipping).
        let fault = drive(&mut check, 3.0, 4.5, 1.0, 0.0).unwrap();
        assert!(fault.contains("contradicts the pose"), "{fault}");
        // A short disagreement (under hold_s) is not.
        let mut brief = SpeedCheck::default();
        drive(&mut brief, 0.0, 2.0, 1.0, 1.0);
        assert_eq!(drive(&mut brief, 2.0, 2.3, 1.0, 0.0), None);
    }

    #[test]
    fn without_recent_poses_there_is_nothing_to_compare() {
        let mut check = SpeedCheck::default();
        assert_eq!(check.check(0.0, 1.0), None);
        check.pose(
            0.0,
            Pose2 {
                x_m: 0.0,
                y_m: 0.0,
                yaw_rad: 0.0,
            },
        );
        check.pose(
            0.5,
            Pose2 {
                x_m: 0.0,
                y_m: 0.0,
                yaw_rad: 0.0,
            },
        );
        // Poses stopped arriving a second ago: localisation may be lost; not odometry's fault.
        assert_eq!(check.check(1.6, 1.0), None);
    }
}
