//! Robots driving waypoint routes: a unicycle with speed and acceleration limits, steering at
//! the next waypoint.

use lidarfleet_proto::localisation::Pose2;

/// Limits of a differential-drive robot.
#[derive(Debug, Clone, Copy, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriveLimits {
    pub max_linear_mps: f64,
    pub max_angular_radps: f64,
    pub max_linear_accel_mps2: f64,
    pub max_angular_accel_radps2: f64,
    /// Braking when a speed limit (from safety) is below the current speed.
    pub max_brake_mps2: f64,
    /// A waypoint closer than this counts as reached.
    pub waypoint_tolerance_m: f64,
    /// Held at a standstill by a speed limit of zero this long, the robot gives up on its
    /// current waypoint and heads for the next (a stand-in for replanning).
    pub detour_after_s: f64,
}

impl Default for DriveLimits {
    fn default() -> Self {
        Self {
            max_linear_mps: 1.0,
            max_angular_radps: 1.2,
            max_linear_accel_mps2: 0.8,
            max_angular_accel_radps2: 3.0,
            max_brake_mps2: 1.5,
            waypoint_tolerance_m: 0.3,
            detour_after_s: 3.0,
        }
    }
}

/// One robot's true motion.
#[derive(Debug, Clone, PartialEq)]
pub struct RouteFollower {
    pub pose: Pose2,
    pub linear_mps: f64,
    pub angular_radps: f64,
    /// Forward acceleration over the last step.
    pub forward_accel_mps2: f64,
    waypoints: Vec<[f64; 2]>,
    next: usize,
    limits: DriveLimits,
    /// The highest speed allowed from outside (safety); infinite when none.
    pub speed_limit_mps: f64,
    held_s: f64,
}

fn wrap_angle(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

impl RouteFollower {
    /// Starts at waypoint `start` (modulo the route's length), facing the one after it.
    pub fn new(waypoints: Vec<[f64; 2]>, start: usize, limits: DriveLimits) -> Self {
        let n = waypoints.len();
        let here = waypoints[start % n];
        let next = (start + 1) % n;
        let there = waypoints[next];
        let yaw = (there[1] - here[1]).atan2(there[0] - here[0]);
        Self {
            pose: Pose2 {
                x_m: here[0],
                y_m: here[1],
                yaw_rad: yaw,
            },
            linear_mps: 0.0,
            angular_radps: 0.0,
            forward_accel_mps2: 0.0,
            waypoints,
            next,
            limits,
            speed_limit_mps: f64::INFINITY,
            held_s: 0.0,
        }
    }

    /// Advances by `dt_s`.
    pub fn step(&mut self, dt_s: f64) {
        let target = self.waypoints[self.next];
        let (dx, dy) = (target[0] - self.pose.x_m, target[1] - self.pose.y_m);
        if (dx * dx + dy * dy).sqrt() < self.limits.waypoint_tolerance_m {
            self.next = (self.next + 1) % self.waypoints.len();
        }
        let heading_error = wrap_angle(dy.atan2(dx) - self.pose.yaw_rad);
        let l = &self.limits;
        let wanted_angular = (2.0 * heading_error).clamp(-l.max_angular_radps, l.max_angular_radps);
        // Turn on the spot when facing away, slow down in curves.
        let wanted_linear = (l.max_linear_mps * heading_error.cos().max(0.0).powi(4))
            .min(self.speed_limit_mps.max(0.0));
        let previous = self.linear_mps;
        let brake = if wanted_linear < self.linear_mps {
            l.max_brake_mps2.max(l.max_linear_accel_mps2)
        } else {
            l.max_linear_accel_mps2
        };
        self.linear_mps +=
            (wanted_linear - self.linear_mps).clamp(-brake * dt_s, l.max_linear_accel_mps2 * dt_s);
        if self.speed_limit_mps <= 0.0 && self.linear_mps.abs() < 1e-3 {
            self.held_s += dt_s;
            if self.held_s >= l.detour_after_s {
                self.next = (self.next + 1) % self.waypoints.len();
                self.held_s = 0.0;
            }
        } else {
            self.held_s = 0.0;
        }
        self.angular_radps += (wanted_angular - self.angular_radps).clamp(
            -l.max_angular_accel_radps2 * dt_s,
            l.max_angular_accel_radps2 * dt_s,
        );
        self.forward_accel_mps2 = (self.linear_mps - previous) / dt_s;
        integrate(&mut self.pose, self.linear_mps, self.angular_radps, dt_s);
    }
}

/// Moves `pose` by a unicycle at the given speeds for `dt_s` (exact arc when turning).
pub fn integrate(pose: &mut Pose2, linear_mps: f64, angular_radps: f64, dt_s: f64) {
    let theta = pose.yaw_rad;
    if angular_radps.abs() < 1e-9 {
        pose.x_m += linear_mps * dt_s * theta.cos();
        pose.y_m += linear_mps * dt_s * theta.sin();
    } else {
        let r = linear_mps / angular_radps;
        let new_theta = theta + angular_radps * dt_s;
        pose.x_m += r * (new_theta.sin() - theta.sin());
        pose.y_m -= r * (new_theta.cos() - theta.cos());
    }
    pose.yaw_rad = wrap_angle(theta + angular_radps * dt_s);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_robot_drives_its_route_and_comes_back() {
        let route = vec![[0.0, 0.0], [10.0, 0.0], [10.0, 1.0], [0.0, 1.0]];
        let mut robot = RouteFollower::new(route, 0, DriveLimits::default());
        let mut max_x: f64 = 0.0;
        for _ in 0..(60.0 / 0.005) as usize {
            robot.step(0.005);
            max_x = max_x.max(robot.pose.x_m);
            assert!(robot.linear_mps <= 1.0 + 1e-9);
        }
        assert!(max_x > 9.5, "reached {max_x}");
        assert!(robot.pose.y_m.abs() < 2.0);
    }

    #[test]
    fn integration_of_a_full_circle_returns_home() {
        let mut pose = Pose2 {
            x_m: 1.0,
            y_m: 2.0,
            yaw_rad: 0.3,
        };
        for _ in 0..1000 {
            integrate(&mut pose, 0.5, std::f64::consts::TAU / 10.0, 0.01);
        }
        assert!((pose.x_m - 1.0).abs() < 1e-9 && (pose.y_m - 2.0).abs() < 1e-9);
    }
}
