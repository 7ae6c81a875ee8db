//! The driving corridor: the strip the robot's body sweeps over the next few metres, robot width
//! plus a margin on each side, along the direction of travel and bent by the yaw rate (a circular
//! arc of radius v / w).

/// Where a point lies relative to the path: `along_m` is the arc length from the robot's base
/// origin to the point's foot on the path, `lateral_m` its signed offset (left positive).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PathCoordinates {
    pub along_m: f64,
    pub lateral_m: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Corridor {
    /// Half the robot's width plus the side margin.
    pub half_width_m: f64,
    /// Curvature w / v (1/m, left positive); 0 for straight ahead.
    pub curvature_per_m: f64,
    /// How far ahead the corridor reaches.
    pub length_m: f64,
}

/// Curvatures under this are driven as straight lines (a radius over 1 km).
const STRAIGHT: f64 = 1e-3;

impl Corridor {
    /// The corridor for a robot moving at `linear_mps` and `angular_radps`. Turning on the spot
    /// (no forward speed) and standing still give the straight corridor.
    pub fn new(half_width_m: f64, length_m: f64, linear_mps: f64, angular_radps: f64) -> Self {
        let curvature_per_m = if linear_mps.abs() > 0.05 {
            (angular_radps / linear_mps).clamp(-2.0, 2.0)
        } else {
            0.0
        };
        Self {
            half_width_m,
            curvature_per_m,
            length_m,
        }
    }

    /// The point's coordinates along the path (base frame, x forward, y left).
    pub fn locate(&self, x: f64, y: f64) -> PathCoordinates {
        let k = self.curvature_per_m;
        if k.abs() < STRAIGHT {
            return PathCoordinates {
                along_m: x,
                lateral_m: y,
            };
        }
        // Centre of the turn at (0, 1/k); angle swept from the robot to the point's foot.
        let radius = 1.0 / k;
        let (dx, dy) = (x, y - radius);
        // Not `hypot` (a libm call; no overflow to guard against at these scales).
        let distance = (dx * dx + dy * dy).sqrt();
        let angle = if k > 0.0 { dx.atan2(-dy) } else { dx.atan2(dy) };
        PathCoordinates {
            along_m: angle * radius.abs(),
            lateral_m: (radius.abs() - distance) * k.signum(),
        }
    }

    /// Whether a point is inside the corridor ahead (from `from_m` along the path).
    pub fn contains(&self, c: PathCoordinates, from_m: f64) -> bool {
        c.lateral_m.abs() <= self.half_width_m && c.along_m >= from_m && c.along_m <= self.length_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn straight_corridor_is_the_strip_ahead() {
        let c = Corridor::new(0.35, 5.0, 1.0, 0.0);
        let p = c.locate(1.2, -0.2);
        assert_eq!((p.along_m, p.lateral_m), (1.2, -0.2));
        assert!(c.contains(p, 0.0));
        assert!(!c.contains(c.locate(1.2, 0.5), 0.0));
        assert!(!c.contains(c.locate(-0.5, 0.0), 0.0), "behind");
        assert!(!c.contains(c.locate(6.0, 0.0), 0.0), "beyond its length");
    }

    #[test]
    fn a_turning_corridor_follows_the_arc() {
        // Turning left at radius 2 m: after a quarter turn the path is at (2, 2).
        let c = Corridor::new(0.3, 10.0, 1.0, 0.5);
        let p = c.locate(2.0, 2.0);
        assert!((p.along_m - std::f64::consts::PI).abs() < 1e-9, "{p:?}");
        assert!(p.lateral_m.abs() < 1e-9);
        // Inside the turn is left of the path.
        let inner = c.locate(1.8, 2.0);
        assert!((inner.lateral_m - 0.2).abs() < 1e-9, "{inner:?}");
        // A point straight ahead at 2 m is far outside a tight left turn's corridor.
        assert!(!c.contains(c.locate(2.0, 0.0), 0.0));
        // Turning right mirrors it.
        let right = Corridor::new(0.3, 10.0, 1.0, -0.5);
        let q = right.locate(2.0, -2.0);
        assert!((q.along_m - std::f64::consts::PI).abs() < 1e-9 && q.lateral_m.abs() < 1e-9);
        assert!((right.locate(1.8, -2.0).lateral_m + 0.2).abs() < 1e-9);
    }
}
