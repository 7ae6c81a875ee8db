//! Go / slow / stop from the nearest hazard in the corridor, the robot's speed and the age of
//! every input, failing safe.
//!
//! Stopping distance from speed `v`: `d(v) = v t_react + v^2 / (2 a) + margin`. The default
//! robot (DESIGN.md section 1) drives at 1 m/s, needs 450 mm to stop (0.1 s reaction and
//! 1.43 m/s^2) and keeps a 250 mm margin: `d(1 m/s) = 700 mm`.
//!
//! - **Stop** when an in-path hazard is within `d(max speed)`, or within `d(v)` of the robot's
//!   measured speed if that is higher (it is already going too fast to stop in time), or when any
//!   required input is missing, stale or unhealthy.
//! - **Slow** when the nearest hazard is within `slow_distance_m`: the limit ramps from
//!   `creep_mps` at the stop distance to the maximum at the slow distance.
//! - The speed limit is never above the speed the robot can stop from before the hazard, the
//!   inverse of `d`.
//! - **Hysteresis**: a stop for a hazard is released only once the hazard is `hysteresis_m`
//!   beyond the stop distance (or gone) for `release_s` without interruption, so noise at the
//!   boundary does not make the state chatter.

use lidarfleet_proto::safety::SafetyDecision;
use serde::Deserialize;

/// The robot and its safety policy.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    pub max_speed_mps: f64,
    pub reaction_s: f64,
    pub decel_mps2: f64,
    pub margin_m: f64,
    /// The robot's width and how far its front is ahead of the base origin.
    pub width_m: f64,
    pub front_m: f64,
    /// Added to each side of the robot's width for the corridor.
    pub side_margin_m: f64,
    pub corridor_length_m: f64,
    pub slow_distance_m: f64,
    pub creep_mps: f64,
    pub hysteresis_m: f64,
    pub release_s: f64,
    /// Age limits: push-broom scans 100 ms by default (four scans at 40 Hz), 3D clouds and
    /// odometry their own.
    pub scan_stale_ms: f64,
    pub cloud_stale_ms: f64,
    pub odometry_stale_ms: f64,
    /// Output rate when no input arrives.
    pub rate_hz: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            max_speed_mps: 1.0,
            reaction_s: 0.1,
            decel_mps2: 1.0 / 0.7,
            margin_m: 0.25,
            width_m: 0.5,
            front_m: 0.3,
            side_margin_m: 0.1,
            corridor_length_m: 4.0,
            slow_distance_m: 1.5,
            creep_mps: 0.2,
            hysteresis_m: 0.1,
            release_s: 0.5,
            scan_stale_ms: 100.0,
            cloud_stale_ms: 300.0,
            odometry_stale_ms: 200.0,
            rate_hz: 50.0,
        }
    }
}

/// A configuration value that makes no sense, named.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("invalid {field}: {reason}")]
pub struct ConfigError {
    pub field: &'static str,
    pub reason: String,
}

impl SafetyConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        let positive = [
            ("max_speed_mps", self.max_speed_mps),
            ("decel_mps2", self.decel_mps2),
            ("width_m", self.width_m),
            ("corridor_length_m", self.corridor_length_m),
            ("scan_stale_ms", self.scan_stale_ms),
            ("cloud_stale_ms", self.cloud_stale_ms),
            ("odometry_stale_ms", self.odometry_stale_ms),
            ("rate_hz", self.rate_hz),
        ];
        let non_negative = [
            ("reaction_s", self.reaction_s),
            ("margin_m", self.margin_m),
            ("front_m", self.front_m),
            ("side_margin_m", self.side_margin_m),
            ("creep_mps", self.creep_mps),
            ("hysteresis_m", self.hysteresis_m),
            ("release_s", self.release_s),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ConfigError {
                    field,
                    reason: format!("{value} must be positive"),
                });
            }
        }
        for (field, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ConfigError {
                    field,
                    reason: format!("{value} must not be negative"),
                });
            }
        }
        if self.slow_distance_m < self.stop_distance_m() {
            return Err(ConfigError {
                field: "slow_distance_m",
                reason: format!(
                    "{} m is inside the stop distance {:.3} m",
                    self.slow_distance_m,
                    self.stop_distance_m()
                ),
            });
        }
        if self.creep_mps > self.max_speed_mps {
            return Err(ConfigError {
                field: "creep_mps",
                reason: "is above max_speed_mps".into(),
            });
        }
        Ok(())
    }

    /// `d(v) = v t + v^2 / 2a + margin`.
    pub fn stopping_distance_m(&self, speed_mps: f64) -> f64 {
        let v = speed_mps.abs();
        v * self.reaction_s + v * v / (2.0 * self.decel_mps2) + self.margin_m
    }

    /// Hazards this close mean stop: the stopping distance at full speed.
    pub fn stop_distance_m(&self) -> f64 {
        self.stopping_distance_m(self.max_speed_mps)
    }

    /// The highest speed with `d(v) <= distance`: the inverse of the stopping distance.
    pub fn stoppable_speed_mps(&self, distance_m: f64) -> f64 {
        let room = distance_m - self.margin_m;
        if room <= 0.0 {
            return 0.0;
        }
        let (a, t) = (self.decel_mps2, self.reaction_s);
        a * (-t + (t * t + 2.0 * room / a).sqrt())
    }

    /// Half the corridor's width.
    pub fn corridor_half_width_m(&self) -> f64 {
        self.width_m / 2.0 + self.side_margin_m
    }
}

/// What the decision needs from one cycle.
#[derive(Debug, Clone, PartialEq)]
pub struct Situation {
    /// Distance from the robot's front to the nearest in-path hazard along the path.
    pub nearest_in_path_m: Option<f64>,
    /// Measured forward speed.
    pub speed_mps: f64,
    /// A failed input, in words (`stale input lidar/front/labelled (180 ms > 100 ms)`).
    pub input_fault: Option<String>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    pub decision: SafetyDecision,
    pub speed_limit_mps: f64,
    pub reason: String,
}

/// The decision with its memory (hysteresis).
#[derive(Debug, Clone)]
pub struct Decider {
    config: SafetyConfig,
    /// Since when the stop for a hazard has been clear to release, in seconds of `now_s`.
    clear_since_s: Option<f64>,
    stopped_for_hazard: bool,
}

impl Decider {
    pub fn new(config: SafetyConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self {
            config,
            clear_since_s: None,
            stopped_for_hazard: false,
        })
    }

    pub fn config(&self) -> &SafetyConfig {
        &self.config
    }

    /// Decides for the situation at time `now_s` (any monotonic clock, in seconds).
    pub fn decide(&mut self, s: &Situation, now_s: f64) -> Verdict {
        let c = &self.config;
        let stop = |reason: String| Verdict {
            decision: SafetyDecision::Stop,
            speed_limit_mps: 0.0,
            reason,
        };
        if let Some(fault) = &s.input_fault {
            // Inputs failing is not a hazard clearing: keep the hazard memory as it is.
            return stop(fault.clone());
        }
        let stop_distance = c.stop_distance_m().max(c.stopping_distance_m(s.speed_mps));
        let hazard_stop = s.nearest_in_path_m.is_some_and(|d| d <= stop_distance);
        if hazard_stop {
            self.stopped_for_hazard = true;
            self.clear_since_s = None;
        } else if self.stopped_for_hazard {
            let released = s
                .nearest_in_path_m
                .is_none_or(|d| d > stop_distance + c.hysteresis_m);
            if !released {
                self.clear_since_s = None;
            } else {
                let since = *self.clear_since_s.get_or_insert(now_s);
                if now_s - since >= c.release_s {
                    self.stopped_for_hazard = false;
                    self.clear_since_s = None;
                }
            }
        }
        if self.stopped_for_hazard {
            return stop(match s.nearest_in_path_m {
                Some(d) if hazard_stop => format!(
                    "hazard in path {:.0} mm ahead, within the stopping distance {:.0} mm",
                    d * 1e3,
                    stop_distance * 1e3
                ),
                _ => "holding stop until the path has been clear".into(),
            });
        }
        match s.nearest_in_path_m {
            Some(d) if d <= c.slow_distance_m => {
                let fraction =
                    (d - c.stop_distance_m()) / (c.slow_distance_m - c.stop_distance_m()).max(1e-9);
                let ramp = c.creep_mps + (c.max_speed_mps - c.creep_mps) * fraction.clamp(0.0, 1.0);
                Verdict {
                    decision: SafetyDecision::Slow,
                    speed_limit_mps: ramp.min(c.stoppable_speed_mps(d)).min(c.max_speed_mps),
                    reason: format!("hazard in path {:.0} mm ahead", d * 1e3),
                }
            }
            nearest => Verdict {
                decision: SafetyDecision::Go,
                speed_limit_mps: nearest.map_or(c.max_speed_mps, |d| {
                    c.stoppable_speed_mps(d).min(c.max_speed_mps)
                }),
                reason: "path is clear".into(),
            },
        }
    }
}

/// A spell of stops for failing inputs: from the first decision with an input fault to the first
/// without one. A sensor that drops a frame under load makes spells of a frame period or two; an
/// input that has gone (a dead driver, or one that came over a cut network) makes one spell
/// that lasts as long as the outage, so spells, not stops, tell the two apart.
#[derive(Debug, Clone, Copy, Default)]
pub struct FaultSpell {
    since_ns: Option<u64>,
}

impl FaultSpell {
    /// Notes one decision at `now_ns`. Returns how long the current spell has lasted so far
    /// (0 while the inputs are healthy), and the length of the spell this decision ended.
    pub fn note(&mut self, input_failed: bool, now_ns: u64) -> (f64, Option<f64>) {
        let seconds = |since: u64| now_ns.saturating_sub(since) as f64 / 1e9;
        match (input_failed, self.since_ns) {
            (true, None) => {
                self.since_ns = Some(now_ns);
                (0.0, None)
            }
            (true, Some(since)) => (seconds(since), None),
            (false, Some(since)) => {
                self.since_ns = None;
                (0.0, Some(seconds(since)))
            }
            (false, None) => (0.0, None),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn situation(d: Option<f64>) -> Situation {
        Situation {
            nearest_in_path_m: d,
            speed_mps: 1.0,
            input_fault: None,
        }
    }

    #[test]
    fn the_default_robot_stops_within_700_mm() {
        let c = SafetyConfig::default();
        assert!((c.stopping_distance_m(1.0) - 0.7).abs() < 1e-12);
        assert!(
            (c.stopping_distance_m(1.0) - c.margin_m - 0.45).abs() < 1e-12,
            "450 mm to stop"
        );
        assert!((c.stoppable_speed_mps(0.7) - 1.0).abs() < 1e-9);
        assert_eq!(c.stoppable_speed_mps(0.2), 0.0);
        let mut d = Decider::new(c).unwrap();
        assert_eq!(
            d.decide(&situation(Some(0.69)), 0.0).decision,
            SafetyDecision::Stop
        );
        let mut d = Decider::new(c).unwrap();
        assert_eq!(
            d.decide(&situation(Some(0.72)), 0.0).decision,
            SafetyDecision::Slow
        );
        assert_eq!(
            d.decide(&situation(Some(3.0)), 0.0).decision,
            SafetyDecision::Go
        );
        assert_eq!(d.decide(&situation(None), 0.0).speed_limit_mps, 1.0);
    }

    #[test]
    fn the_limit_is_always_one_the_robot_can_stop_from() {
        let c = SafetyConfig::default();
        let mut d = Decider::new(c).unwrap();
        for mm in (0..5000).step_by(7) {
            let distance = f64::from(mm) / 1e3;
            let v = d.decide(&situation(Some(distance)), f64::from(mm));
            assert!(
                c.stopping_distance_m(v.speed_limit_mps) <= distance + 1e-9
                    || v.speed_limit_mps == 0.0,
                "{distance} m: limit {} needs {} m",
                v.speed_limit_mps,
                c.stopping_distance_m(v.speed_limit_mps)
            );
        }
    }

    #[test]
    fn hysteresis_holds_a_stop_through_noise_at_the_boundary() {
        let c = SafetyConfig::default();
        let mut d = Decider::new(c).unwrap();
        // Noise of +-30 mm around the stop distance, 50 Hz for 4 s: once stopped, it stays.
        let mut stopped = false;
        for i in 0..200 {
            let noise = if i % 2 == 0 { 0.03 } else { -0.03 };
            let v = d.decide(&situation(Some(0.7 + noise)), f64::from(i) * 0.02);
            if stopped {
                assert_eq!(v.decision, SafetyDecision::Stop, "chattered at cycle {i}");
            }
            stopped |= v.decision == SafetyDecision::Stop;
        }
        assert!(stopped);
        // Clear by more than the hysteresis for the release time: go on.
        let mut t = 4.0;
        let mut released_at = None;
        while t < 6.0 {
            if d.decide(&situation(Some(1.0)), t).decision != SafetyDecision::Stop {
                released_at.get_or_insert(t);
            }
            t += 0.02;
        }
        let released = released_at.unwrap();
        assert!(
            (released - 4.5).abs() < 0.03,
            "released after release_s: {released}"
        );
    }

    #[test]
    fn faults_stop_and_a_fast_robot_stops_earlier() {
        let c = SafetyConfig::default();
        let mut d = Decider::new(c).unwrap();
        let v = d.decide(
            &Situation {
                input_fault: Some("stale input lidar/front/labelled (180 ms > 100 ms)".into()),
                ..situation(None)
            },
            0.0,
        );
        assert_eq!((v.decision, v.speed_limit_mps), (SafetyDecision::Stop, 0.0));
        assert!(v.reason.contains("stale"));
        // At 1.5 m/s the robot needs d(1.5) = 1.18 m: a hazard at 1 m means stop.
        let fast = d.decide(
            &Situation {
                speed_mps: 1.5,
                ..situation(Some(1.0))
            },
            1.0,
        );
        assert_eq!(fast.decision, SafetyDecision::Stop);
    }

    #[test]
    fn nonsense_configs_are_refused_by_name() {
        let bad = |c: SafetyConfig| Decider::new(c).unwrap_err().field;
        let d = SafetyConfig::default();
        assert_eq!(
            bad(SafetyConfig {
                margin_m: -0.1,
                ..d
            }),
            "margin_m"
        );
        assert_eq!(
            bad(SafetyConfig {
                decel_mps2: 0.0,
                ..d
            }),
            "decel_mps2"
        );
        assert_eq!(
            bad(SafetyConfig {
                scan_stale_ms: f64::NAN,
                ..d
            }),
            "scan_stale_ms"
        );
        assert_eq!(
            bad(SafetyConfig {
                slow_distance_m: 0.3,
                ..d
            }),
            "slow_distance_m"
        );
    }

    #[test]
    fn a_spell_lasts_from_the_first_failing_decision_to_the_first_healthy_one() {
        let mut spell = FaultSpell::default();
        let ms = |t: u64| t * 1_000_000;
        assert_eq!(spell.note(false, ms(0)), (0.0, None));
        assert_eq!(spell.note(true, ms(20)), (0.0, None));
        let (current, ended) = spell.note(true, ms(40));
        assert!((current - 0.02).abs() < 1e-12 && ended.is_none());
        let (current, ended) = spell.note(false, ms(140));
        assert_eq!(current, 0.0);
        assert!((ended.unwrap() - 0.12).abs() < 1e-12, "{ended:?}");
        assert_eq!(spell.note(false, ms(160)), (0.0, None));
        // A new spell counts from its own start.
        spell.note(true, ms(1000));
        let (current, _) = spell.note(true, ms(3500));
        assert!((current - 2.5).abs() < 1e-12);
    }
}
