//! Wheel odometry checked against the IMU.
//!
//! Wheels measure how far they turned, not how far the robot went. On a wet, dusty or polished
//! patch they spin, and odometry runs ahead of the robot; over a bump they lose the floor, and
//! it falls behind. Along a featureless corridor no scan can tell: the tracked pose slides
//! with odometry until a doorway (the simulated office: 0.5 m off for 20 m). An IMU feels only
//! the robot.
//!
//! [`WheelCheck`] keeps the robot's forward speed from the accelerometer, corrected by the
//! wheels wherever they agree with it: a Kalman filter over the speed and the accelerometer's
//! offset (its bias and the share of gravity a slope puts along the robot), learnt from the
//! wheels while they are right. The offset follows the pitch gyro as the robot drives onto a
//! ramp or off it: a 3 degree ramp puts 0.5 m/s² along the robot, which integrated alone would
//! be taken for a slip within half a second. The pitch gyro's bias is its mean rate while it
//! reads no pitching (a robot does not keep pitching one way). The yaw gyro's rate, less a
//! bias learnt from the wheels while they drive straight, is compared with the wheels' turn
//! over each odometry interval.
//!
//! Where the wheels disagree by more than their noise and the IMU's explain, they are
//! slipping: the motion is taken from the IMU instead, and what the wheels said is not learnt
//! from. A disagreement longer than [`WheelCheckParams::max_bridge_s`] or further than
//! [`WheelCheckParams::max_bridge_m`] is given up on, and the wheels' account taken for the
//! whole of it: the check is never worse than none.
//!
//! The IMU's readings are turned into the robot's axes (x forward, y left, z up) by its
//! mounting ([`WheelCheckParams::imu_mount_rpy_rad`]; none by default, as the simulator's).
//! Without an IMU, or while it is silent, the wheels' motion passes through unchanged.

use lidarfleet_proto::localisation::{wrap_angle, Pose2};
use nalgebra::{Matrix2, Rotation3, Vector2, Vector3};

/// Standard gravity (m/s²).
const GRAVITY_MPS2: f64 = 9.80665;

/// How far the wheels may be believed from how well they and the IMU agree.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WheelCheckParams {
    /// The accelerometer's white noise along the robot's x axis (m/s² per √Hz), with what
    /// pitching and vibration add to it (the simulator's is 0.002; a MEMS part's about 0.002,
    /// a robot's body about five times that).
    pub accel_noise: f64,
    /// How fast the accelerometer's bias wanders (m/s² per √s).
    pub accel_bias_walk: f64,
    /// The accelerometer's offset before the wheels have told it (m/s², one deviation): a
    /// part's bias and a mount tilted a degree or two. Also how far it may have moved when a
    /// slip is given up on.
    pub accel_bias_sigma: f64,
    /// The pitch gyro's white noise (rad/s per √Hz).
    pub pitch_rate_noise: f64,
    /// The pitch gyro's bias is its mean rate over this long (s) ...
    pub pitch_bias_time_s: f64,
    /// ... taken from readings within this of it (rad/s): faster ones are the robot
    /// pitching, onto a ramp or over a bump, and are not averaged (a ramp's pitch averaged
    /// away would come back as an offset the wheels must teach again).
    pub pitch_bias_within_radps: f64,
    /// The wheels' speed noise: a part at any speed and a share of the speed.
    pub wheel_sigma_mps: f64,
    pub wheel_scale_sigma: f64,
    /// The difference of the gyro's and the wheels' mean turn rates over one odometry
    /// interval: a part at any rate and a share of the rate.
    pub turn_sigma_radps: f64,
    pub turn_scale_sigma: f64,
    /// Squared deviations beyond which the wheels disagree (chi-squared with one degree of
    /// freedom: 10.8 is exceeded by noise once in a thousand readings).
    pub gate: f64,
    /// How long the gyro's bias is averaged over, from the wheels (s).
    pub gyro_bias_time_s: f64,
    /// The gyro's bias is learnt only while the wheels turn slower than this (rad/s): their
    /// error in turning grows with the turn (a scale error of a few per cent, from the
    /// wheels' wear and the floor), the gyro's does not, and a bias learnt in a turn would
    /// take the wheels' error for the gyro's.
    pub gyro_bias_below_radps: f64,
    /// The longest the IMU alone is trusted, and the furthest its account of a slip may go
    /// from the wheels' (m): a slip past either is given up on, and the wheels' account
    /// taken for the whole of it. An IMU integrated for long drifts as far as slipping
    /// wheels, and one whose offset is not yet learnt (a tilted mount, a biased part) looks
    /// like wheels that slip ever further: where the two disagree that long or far, the wheels
    /// are the likelier right, and the check is never worse than none.
    pub max_bridge_s: f64,
    pub max_bridge_m: f64,
    /// Readings the wheels must disagree in before a slip is told (each one disagreeing is
    /// taken from the IMU all the same: a lone one is the noise the gate lets through).
    pub disagreeing_to_tell: u32,
    /// Readings in a row the wheels must agree in before a slip is over.
    pub agreeing_to_end: u32,
    /// An IMU unheard for longer than this (ns) checks nothing until it speaks again.
    pub imu_timeout_ns: u64,
    /// How the IMU is mounted on the robot: the roll, pitch and yaw (rad, applied about x,
    /// then y, then z) that turn its axes into the robot's. An IMU whose x axis points to the
    /// robot's left is (0, 0, π/2); one mounted upside down, x still forward, (π, 0, 0).
    pub imu_mount_rpy_rad: [f64; 3],
}

impl Default for WheelCheckParams {
    fn default() -> Self {
        Self {
            accel_noise: 0.01,
            accel_bias_walk: 0.001,
            accel_bias_sigma: 0.3,
            pitch_rate_noise: 0.001,
            pitch_bias_time_s: 20.0,
            pitch_bias_within_radps: 0.02,
            wheel_sigma_mps: 0.02,
            wheel_scale_sigma: 0.02,
            turn_sigma_radps: 0.015,
            turn_scale_sigma: 0.03,
            gate: 10.8,
            gyro_bias_time_s: 20.0,
            gyro_bias_below_radps: 0.05,
            max_bridge_s: 5.0,
            max_bridge_m: 1.0,
            disagreeing_to_tell: 3,
            agreeing_to_end: 5,
            imu_timeout_ns: 100_000_000,
            imu_mount_rpy_rad: [0.0; 3],
        }
    }
}

/// What the check found at one odometry reading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SlipNews {
    None,
    /// The wheels began to disagree with the IMU here.
    Began,
    /// They agree again: over `lasted_s`, the wheels said `wheels_m` forward and turned
    /// `wheels_rad`; the motion taken instead went `taken_m` and turned `taken_rad`.
    Ended(SlipSummary),
    /// The slip lasted longer, or went further from the wheels, than the IMU alone is
    /// trusted: the wheels' account is taken for the whole of it.
    GaveUp(SlipSummary),
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SlipSummary {
    pub lasted_s: f64,
    pub wheels_m: f64,
    pub taken_m: f64,
    pub wheels_rad: f64,
    pub taken_rad: f64,
}

/// The odometry reading after the check: `pose` is where the robot is in the odometry frame,
/// the wheels' motion where they agree with the IMU and the IMU's where they do not.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Checked {
    pub pose: Pose2,
    pub news: SlipNews,
}

/// The forward speed and the accelerometer's offset along the robot, at `stamp_ns`.
#[derive(Debug, Clone, Copy)]
struct SpeedFilter {
    stamp_ns: u64,
    /// (speed m/s, offset m/s²).
    x: Vector2<f64>,
    p: Matrix2<f64>,
}

impl SpeedFilter {
    /// Moves the estimate on to `stamp_ns` with the IMU's reading `imu`, the robot pitching
    /// at `pitch_radps` meanwhile (`None`: not pitching); returns how far the robot went.
    fn predict(
        &mut self,
        stamp_ns: u64,
        imu: &ImuReading,
        pitch_radps: Option<f64>,
        params: &WheelCheckParams,
    ) -> f64 {
        let Some(dt) = stamp_ns.checked_sub(self.stamp_ns).map(|d| d as f64 * 1e-9) else {
            return 0.0;
        };
        let before = self.x[0];
        self.x[0] += (imu.forward_mps2 - self.x[1]) * dt;
        // Pitching nose up (about the y axis, to the left: a negative rate) turns gravity
        // towards the robot's front: the offset grows by g per radian.
        // The pitch gyro's noise enters only where its rate was taken.
        let pitch_noise = pitch_radps.map_or(0.0, |rate| {
            self.x[1] -= GRAVITY_MPS2 * rate * dt;
            GRAVITY_MPS2 * params.pitch_rate_noise
        });
        let f = Matrix2::new(1.0, -dt, 0.0, 1.0);
        let q = Matrix2::new(
            params.accel_noise.powi(2) * dt,
            0.0,
            0.0,
            (params.accel_bias_walk.powi(2) + pitch_noise.powi(2)) * dt,
        );
        self.p = f * self.p * f.transpose() + q;
        self.stamp_ns = stamp_ns;
        0.5 * (before + self.x[0]) * dt
    }

    /// The squared deviations of a wheel speed from the estimate, given its variance.
    fn deviations(&self, speed_mps: f64, variance: f64) -> f64 {
        (speed_mps - self.x[0]).powi(2) / (self.p[(0, 0)] + variance)
    }

    fn update(&mut self, speed_mps: f64, variance: f64) {
        let s = self.p[(0, 0)] + variance;
        let k = self.p.column(0) / s;
        self.x += k * (speed_mps - self.x[0]);
        let known = k * self.p.row(0);
        self.p -= known;
        // Kept symmetric against rounding.
        self.p = 0.5 * (self.p + self.p.transpose());
    }
}

/// The newest IMU reading.
#[derive(Debug, Clone, Copy)]
struct ImuReading {
    stamp_ns: u64,
    forward_mps2: f64,
    pitch_radps: f64,
    yaw_radps: f64,
}

/// A slip going on.
#[derive(Debug, Clone, Copy)]
struct Slip {
    began_ns: u64,
    /// The checked pose before the slip, moved on by the wheels since.
    wheels: Pose2,
    disagreeing: u32,
    agreeing: u32,
    told: bool,
    summary: SlipSummary,
}

/// Checks each wheel odometry reading against the IMU readings before it (see the module's
/// documentation).
#[derive(Debug, Clone)]
pub struct WheelCheck {
    params: WheelCheckParams,
    /// From the IMU's axes to the robot's.
    mount: Rotation3<f64>,
    imu: Option<ImuReading>,
    filter: Option<SpeedFilter>,
    gyro_bias_radps: f64,
    /// The pitch gyro's bias, and how long it has been averaged over (s).
    pitch_bias_radps: f64,
    pitch_bias_s: f64,
    /// Since the last odometry reading: the gyro's turn and the time it covers, and the
    /// filter's distance.
    gyro_rad: f64,
    gyro_s: f64,
    imu_m: f64,
    last: Option<(u64, Pose2)>,
    pose: Pose2,
    slip: Option<Slip>,
    slips: u64,
}

impl WheelCheck {
    pub fn new(params: WheelCheckParams) -> Self {
        let [roll, pitch, yaw] = params.imu_mount_rpy_rad;
        Self {
            params,
            mount: Rotation3::from_euler_angles(roll, pitch, yaw),
            imu: None,
            filter: None,
            gyro_bias_radps: 0.0,
            pitch_bias_radps: 0.0,
            pitch_bias_s: 0.0,
            gyro_rad: 0.0,
            gyro_s: 0.0,
            imu_m: 0.0,
            last: None,
            pose: Pose2::IDENTITY,
            slip: None,
            slips: 0,
        }
    }

    /// Slips told so far.
    pub fn slips(&self) -> u64 {
        self.slips
    }

    /// Whether the wheels slip now.
    pub fn slipping(&self) -> bool {
        self.slip.is_some()
    }

    /// Takes an IMU reading: the specific force and the angular rate about the IMU's axes.
    /// One not newer than the last (reordered in transit) or not finite is dropped; returns
    /// whether it was kept.
    pub fn imu(
        &mut self,
        stamp_ns: u64,
        specific_force_mps2: [f64; 3],
        angular_velocity_radps: [f64; 3],
    ) -> bool {
        let on_robot = |v: [f64; 3]| self.mount * Vector3::from(v);
        let (force, rate) = (
            on_robot(specific_force_mps2),
            on_robot(angular_velocity_radps),
        );
        let (forward_mps2, pitch_radps, yaw_radps) = (force.x, rate.y, rate.z);
        if ![forward_mps2, pitch_radps, yaw_radps]
            .iter()
            .all(|v| v.is_finite())
            || self.imu.is_some_and(|i| i.stamp_ns >= stamp_ns)
        {
            return false;
        }
        let reading = ImuReading {
            stamp_ns,
            forward_mps2,
            pitch_radps,
            yaw_radps,
        };
        if let Some(before) = self.imu.filter(|i| self.fresh(i, stamp_ns)) {
            let from = self.filter.map_or(before.stamp_ns, |f| f.stamp_ns);
            let dt = stamp_ns.saturating_sub(from.max(before.stamp_ns)) as f64 * 1e-9;
            self.gyro_rad += yaw_radps * dt;
            self.gyro_s += dt;
            let pitch_radps = self.pitch_rate(&reading, dt);
            if let Some(filter) = self.filter.as_mut() {
                self.imu_m += filter.predict(stamp_ns, &reading, pitch_radps, &self.params);
            }
        } else {
            // Silent too long: what the filter knew of the speed is stale.
            self.filter = None;
        }
        self.imu = Some(reading);
        true
    }

    /// The robot's pitch rate from the gyro's reading over the `dt_s` before it, less its
    /// bias, which is learnt here from readings with no pitching in them (`None`).
    fn pitch_rate(&mut self, imu: &ImuReading, dt_s: f64) -> Option<f64> {
        let p = self.params;
        let rate = imu.pitch_radps - self.pitch_bias_radps;
        if rate.abs() < p.pitch_bias_within_radps {
            // A running mean until the time is full, then an exponential one.
            self.pitch_bias_s = (self.pitch_bias_s + dt_s).min(p.pitch_bias_time_s);
            if self.pitch_bias_s > 0.0 {
                self.pitch_bias_radps += dt_s / self.pitch_bias_s * rate;
            }
            return None;
        }
        Some(rate)
    }

    fn fresh(&self, imu: &ImuReading, stamp_ns: u64) -> bool {
        stamp_ns.saturating_sub(imu.stamp_ns) <= self.params.imu_timeout_ns
    }

    /// Checks an odometry reading: the wheels' pose in their frame and their forward speed.
    /// One not newer than the last, or not finite, is not a reading (`None`).
    pub fn odometry(&mut self, stamp_ns: u64, wheels: Pose2, speed_mps: f64) -> Option<Checked> {
        let finite = [wheels.x_m, wheels.y_m, wheels.yaw_rad, speed_mps]
            .iter()
            .all(|v| v.is_finite());
        if !finite || self.last.is_some_and(|(s, _)| s >= stamp_ns) {
            return None;
        }
        let Some((last_ns, last_pose)) = self.last.replace((stamp_ns, wheels)) else {
            self.pose = wheels;
            self.start_filter(stamp_ns, speed_mps);
            return Some(Checked {
                pose: self.pose,
                news: SlipNews::None,
            });
        };
        let step = last_pose.between(&wheels);
        let dt = (stamp_ns - last_ns) as f64 * 1e-9;
        let imu = self.imu.filter(|i| self.fresh(i, stamp_ns));
        let (Some(imu), Some(mut filter)) = (imu, self.filter) else {
            // No IMU to check against: the wheels as they are.
            self.pose = self.pose.compose(&step);
            self.start_filter(stamp_ns, speed_mps);
            let news = self.end_slip(SlipNews::GaveUp);
            return Some(Checked {
                pose: self.pose,
                news,
            });
        };
        // Up to this reading, with the IMU's last: the turn from whichever came later, the
        // last IMU reading or the filter's last step.
        let rest = stamp_ns.saturating_sub(filter.stamp_ns.max(imu.stamp_ns)) as f64 * 1e-9;
        // The pitch was taken with the IMU's reading, over the interval before it.
        self.imu_m += filter.predict(stamp_ns, &imu, None, &self.params);
        self.gyro_rad += imu.yaw_radps * rest;
        self.gyro_s += rest;
        let (imu_m, gyro_rad, gyro_s) = (
            std::mem::take(&mut self.imu_m),
            std::mem::take(&mut self.gyro_rad),
            std::mem::take(&mut self.gyro_s),
        );
        let p = self.params;
        let speed_variance = p.wheel_sigma_mps.powi(2) + (p.wheel_scale_sigma * speed_mps).powi(2);
        let forward_agrees = filter.deviations(speed_mps, speed_variance) <= p.gate;
        let wheel_rate = step.yaw_rad / dt;
        let gyro_rate = (gyro_s > 0.0).then(|| gyro_rad / gyro_s - self.gyro_bias_radps);
        let turn_agrees = gyro_rate.is_none_or(|g| {
            let sigma = p.turn_sigma_radps.hypot(p.turn_scale_sigma * wheel_rate);
            (wheel_rate - g).powi(2) <= p.gate * sigma * sigma
        });
        let news = if forward_agrees && turn_agrees {
            filter.update(speed_mps, speed_variance);
            if let Some(g) = gyro_rate.filter(|_| wheel_rate.abs() < p.gyro_bias_below_radps) {
                let share = (dt / p.gyro_bias_time_s).min(1.0);
                self.gyro_bias_radps += share * (g - wheel_rate);
            }
            self.filter = Some(filter);
            self.pose = self.pose.compose(&step);
            match self.slip.as_mut() {
                Some(slip) => {
                    slip.agreeing += 1;
                    slip.wheels = slip.wheels.compose(&step);
                    Self::add(&mut slip.summary, dt, step, step);
                    if slip.agreeing >= p.agreeing_to_end {
                        self.end_slip(SlipNews::Ended)
                    } else {
                        SlipNews::None
                    }
                }
                None => SlipNews::None,
            }
        } else {
            let forward_m = if forward_agrees { step.x_m } else { imu_m };
            let turn_rad = match gyro_rate {
                Some(g) if !turn_agrees => g * gyro_s,
                _ => step.yaw_rad,
            };
            let taken = Pose2 {
                x_m: forward_m * (0.5 * turn_rad).cos(),
                y_m: forward_m * (0.5 * turn_rad).sin(),
                yaw_rad: turn_rad,
            };
            let before = self.pose;
            self.pose = self.pose.compose(&taken);
            self.filter = Some(filter);
            let slip = self.slip.get_or_insert(Slip {
                began_ns: last_ns,
                wheels: before,
                disagreeing: 0,
                agreeing: 0,
                told: false,
                summary: SlipSummary::default(),
            });
            slip.agreeing = 0;
            slip.disagreeing += 1;
            slip.wheels = slip.wheels.compose(&step);
            Self::add(&mut slip.summary, dt, step, taken);
            let too_long = (stamp_ns - slip.began_ns) as f64 * 1e-9 > p.max_bridge_s;
            let too_far = (slip.summary.taken_m - slip.summary.wheels_m).abs() > p.max_bridge_m;
            if !slip.told && slip.disagreeing >= p.disagreeing_to_tell {
                slip.told = true;
                self.slips += 1;
                SlipNews::Began
            } else if too_long || too_far {
                // The wheels' account for the whole of it, and the offset learnt afresh.
                self.pose = slip.wheels;
                self.start_filter(stamp_ns, speed_mps);
                if let Some(filter) = self.filter.as_mut() {
                    filter.p[(1, 1)] = filter.p[(1, 1)].max(p.accel_bias_sigma.powi(2));
                }
                self.end_slip(SlipNews::GaveUp)
            } else {
                SlipNews::None
            }
        };
        self.pose.yaw_rad = wrap_angle(self.pose.yaw_rad);
        Some(Checked {
            pose: self.pose,
            news,
        })
    }

    fn add(summary: &mut SlipSummary, dt: f64, wheels: Pose2, taken: Pose2) {
        summary.lasted_s += dt;
        summary.wheels_m += wheels.x_m.hypot(wheels.y_m);
        summary.taken_m += taken.x_m.hypot(taken.y_m);
        summary.wheels_rad += wheels.yaw_rad;
        summary.taken_rad += taken.yaw_rad;
    }

    /// The slip going on is over; told as `news` if it was told to begin.
    fn end_slip(&mut self, news: fn(SlipSummary) -> SlipNews) -> SlipNews {
        match self.slip.take() {
            Some(slip) if slip.told => news(slip.summary),
            _ => SlipNews::None,
        }
    }

    /// The speed filter started from the wheels (the offset it had learnt kept).
    fn start_filter(&mut self, stamp_ns: u64, speed_mps: f64) {
        let p = self.params;
        let (offset, offset_variance) = self
            .filter
            .map_or((0.0, p.accel_bias_sigma.powi(2)), |f| (f.x[1], f.p[(1, 1)]));
        let speed_variance = p.wheel_sigma_mps.powi(2) + (p.wheel_scale_sigma * speed_mps).powi(2);
        self.filter = self
            .imu
            .filter(|i| self.fresh(i, stamp_ns))
            .map(|_| SpeedFilter {
                stamp_ns,
                x: Vector2::new(speed_mps, offset),
                p: Matrix2::new(speed_variance, 0.0, 0.0, offset_variance),
            });
        self.imu_m = 0.0;
        self.gyro_rad = 0.0;
        self.gyro_s = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use lidarfleet_proto::RobotId;
    use lidarfleet_sim::sensors::{ImuConfig, OdometryConfig, WheelSlipConfig};
    use lidarfleet_sim::{Event, SimConfig, Simulator};

    use super::*;

    /// What a drive of the simulated office told.
    #[derive(Debug, Default)]
    struct Drive {
        /// Slips the simulator made, and the check told.
        made: usize,
        told: u64,
        /// Path lengths (m) and turns (rad): the truth's, the wheels', the checked poses'.
        truth: (f64, f64),
        wheels: (f64, f64),
        checked: (f64, f64),
        /// The most the checked pose moved from the wheels' while they agreed (m).
        apart_m: f64,
        ended: Vec<SlipSummary>,
        /// Whether a slip was still going on at the end.
        slipping: bool,
    }

    fn drive(slip: Option<WheelSlipConfig>, seconds: u64, imu: bool) -> Drive {
        drive_with(slip, ImuConfig::default(), seconds, imu)
    }

    fn drive_with(
        slip: Option<WheelSlipConfig>,
        imu_config: ImuConfig,
        seconds: u64,
        imu: bool,
    ) -> Drive {
        let config = SimConfig {
            lidar2d: None,
            lidar3d: None,
            camera: None,
            odometry: OdometryConfig {
                slip,
                ..OdometryConfig::default()
            },
            imu: imu_config,
            ..SimConfig::default()
        };
        let mut sim = Simulator::new(config, &[RobotId::new("w1").unwrap()], 0).unwrap();
        let mut check = WheelCheck::new(WheelCheckParams::default());
        let mut out = Drive::default();
        let (mut truth, mut wheels, mut checked) = (None::<Pose2>, None::<Pose2>, None::<Pose2>);
        let add = |length: &mut (f64, f64), before: &mut Option<Pose2>, now: Pose2| {
            if let Some(b) = before.replace(now) {
                let step = b.between(&now);
                length.0 += step.x_m.hypot(step.y_m);
                length.1 += step.yaw_rad;
            }
        };
        let mut slipping = false;
        for k in 1..=seconds * 50 {
            for event in sim.advance(k * 20_000_000) {
                match event {
                    Event::Imu(i) if imu => {
                        assert!(check.imu(
                            i.header.stamp_ns,
                            i.linear_acceleration_mps2,
                            i.angular_velocity_radps
                        ));
                    }
                    Event::Odometry(o) => {
                        let pose = Pose2 {
                            x_m: o.x_m,
                            y_m: o.y_m,
                            yaw_rad: o.yaw_rad,
                        };
                        let c = check
                            .odometry(o.header.stamp_ns, pose, o.linear_mps)
                            .unwrap();
                        if let SlipNews::Ended(summary) = c.news {
                            out.ended.push(summary);
                        }
                        if !check.slipping() && out.made == 0 {
                            let apart = c.pose.between(&pose);
                            out.apart_m = out.apart_m.max(apart.x_m.hypot(apart.y_m));
                        }
                        add(&mut out.wheels, &mut wheels, pose);
                        add(&mut out.checked, &mut checked, c.pose);
                    }
                    Event::Truth(t) => add(&mut out.truth, &mut truth, t.pose),
                    _ => {}
                }
            }
            if sim.slipping(0) && !slipping {
                out.made += 1;
            }
            slipping = sim.slipping(0);
        }
        out.told = check.slips();
        out.slipping = check.slipping();
        out
    }

    #[test]
    fn wheels_that_agree_with_the_imu_pass_through_and_no_slip_is_told() {
        let d = drive(None, 120, true);
        assert!(d.truth.0 > 80.0, "{d:?}");
        assert_eq!(d.told, 0, "{d:?}");
        // Each reading the gate lets through (one in a thousand) is taken from the IMU.
        assert!(d.apart_m < 0.01, "{d:?}");
    }

    #[test]
    fn slipping_wheels_are_told_and_the_imu_carries_the_robot_through() {
        let slip = WheelSlipConfig {
            every_m: 10.0,
            length_s: 2.0,
            extra_m: 0.5,
            extra_deg: 0.0,
        };
        let d = drive(Some(slip), 100, true);
        assert!(d.made >= 5, "{d:?}");
        assert_eq!(d.told as usize, d.made, "{d:?}");
        assert_eq!(d.ended.len() + usize::from(d.slipping), d.made, "{d:?}");
        // The wheels' ordinary error is 1 % of the way, and 0.5 m a slip on top.
        let scale = d.truth.0 * 1.01;
        assert!(
            d.wheels.0 - scale > 0.45 * d.ended.len() as f64,
            "the wheels went {} m, the robot {} m: {d:?}",
            d.wheels.0,
            d.truth.0
        );
        assert!(
            (d.checked.0 - scale).abs() < 0.05 * d.made as f64,
            "checked {} m, the robot {} m: {d:?}",
            d.checked.0,
            d.truth.0
        );
        for s in &d.ended {
            assert!(s.wheels_m - s.taken_m > 0.4, "{s:?}");
        }
        // An accelerometer biased as a MEMS part is: learnt from the wheels, the same. And
        // one mounted tilted by 6 degrees (1 m/s² along the robot): learnt as fast.
        let biased = ImuConfig {
            accelerometer_bias_mps2: [0.08, -0.05, 0.1],
            ..ImuConfig::default()
        };
        for bias in [0.08, 1.0] {
            let config = ImuConfig {
                accelerometer_bias_mps2: [bias, 0.0, 0.0],
                ..ImuConfig::default()
            };
            let d = drive_with(None, config, 100, true);
            assert_eq!(d.told, 0, "{d:?}");
            assert!(d.apart_m < 0.01, "{d:?}");
        }
        let d = drive_with(Some(slip), biased, 100, true);
        assert_eq!(d.told as usize, d.made, "{d:?}");
        assert!(
            (d.checked.0 - d.truth.0 * 1.01).abs() < 0.05 * d.made as f64,
            "checked {} m, the robot {} m: {d:?}",
            d.checked.0,
            d.truth.0
        );
        // Short of the robot: wheels that lose the floor.
        let d = drive(
            Some(WheelSlipConfig {
                extra_m: -0.5,
                ..slip
            }),
            100,
            true,
        );
        assert_eq!(d.told as usize, d.made, "{d:?}");
        assert!(
            (d.checked.0 - d.truth.0 * 1.01).abs() < 0.05 * d.made as f64,
            "{d:?}"
        );
    }

    #[test]
    fn a_wheel_spinning_more_than_the_other_is_told_by_the_gyro() {
        let slip = WheelSlipConfig {
            every_m: 10.0,
            length_s: 2.0,
            extra_m: 0.0,
            extra_deg: 15.0,
        };
        let d = drive(Some(slip), 100, true);
        assert!(d.made >= 5, "{d:?}");
        assert_eq!(d.told as usize, d.made, "{d:?}");
        let extra = 15f64.to_radians() * d.made as f64;
        assert!(d.wheels.1 - d.truth.1 > 0.8 * extra, "{d:?}");
        // The wheels' own 2 % of the turn, and a degree a slip.
        assert!(
            (d.checked.1 - d.truth.1).abs()
                < 0.02 * d.truth.1.abs() + 1f64.to_radians() * d.made as f64,
            "{d:?}"
        );
    }

    #[test]
    fn without_an_imu_the_wheels_pass_through() {
        let slip = WheelSlipConfig {
            every_m: 10.0,
            length_s: 2.0,
            extra_m: 0.5,
            extra_deg: 0.0,
        };
        let d = drive(Some(slip), 60, false);
        assert_eq!(d.told, 0, "{d:?}");
        assert!((d.checked.0 - d.wheels.0).abs() < 1e-6, "{d:?}");
    }

    #[test]
    fn late_or_broken_readings_are_dropped() {
        let mut check = WheelCheck::new(WheelCheckParams::default());
        assert!(check.imu(10_000_000, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]));
        assert!(
            !check.imu(10_000_000, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
            "not newer"
        );
        assert!(
            !check.imu(20_000_000, [f64::NAN, 0.0, 0.0], [0.0, 0.0, 0.0]),
            "not finite"
        );
        assert!(check.imu(20_000_000, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]));
        let at = |x_m| Pose2 {
            x_m,
            ..Pose2::IDENTITY
        };
        assert!(check.odometry(20_000_000, at(0.0), 0.0).is_some());
        assert!(
            check.odometry(20_000_000, at(0.0), 0.0).is_none(),
            "not newer"
        );
        assert!(check.odometry(40_000_000, at(f64::INFINITY), 0.0).is_none());
        assert!(check.imu(30_000_000, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]));
        assert!(check.imu(40_000_000, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]));
        let c = check.odometry(40_000_000, at(0.0), 0.0).unwrap();
        assert_eq!((c.pose, c.news), (at(0.0), SlipNews::None));
    }

    #[test]
    fn a_robot_pushed_with_its_wheels_still_is_moved_by_the_imu() {
        // Standing; pushed forward at 1 m/s² for half a second and stopped as fast: 0.25 m
        // on, while the wheels say nothing.
        let mut check = WheelCheck::new(WheelCheckParams::default());
        let mut news = Vec::new();
        let mut last = None;
        for k in 0..=300u64 {
            let stamp = k * 10_000_000;
            let accel = match k {
                101..=150 => 1.0,
                151..=200 => -1.0,
                _ => 0.0,
            };
            check.imu(stamp, [accel, 0.0, 0.0], [0.0, 0.0, 0.0]);
            if k % 2 == 0 {
                let c = check.odometry(stamp, Pose2::IDENTITY, 0.0).unwrap();
                if c.news != SlipNews::None {
                    news.push(c.news);
                }
                last = Some(c.pose);
            }
        }
        assert_eq!(news.first(), Some(&SlipNews::Began), "{news:?}");
        assert!(
            news.iter()
                .any(|n| matches!(n, SlipNews::Ended(s) if s.taken_m > 0.2)),
            "{news:?}"
        );
        // Until the push is faster than the wheels' noise explains (a few hundredths of a
        // metre a second), the wheels are believed: a gradual push is taken from its second
        // or third reading on, and a few centimetres are lost.
        let moved = last.unwrap().x_m;
        assert!((0.2..0.27).contains(&moved), "{moved} {news:?}");
    }

    /// What a drive at 1 m/s over a ramp told: slips told, the checked and the wheels'
    /// distances.
    fn over_a_ramp(pitch_gyro: bool, slip: bool) -> (u64, f64, f64) {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let noise = |sigma: f64| Normal::new(0.0, sigma).unwrap();
        let (accel, gyro, wheel) = (noise(0.02), noise(0.003), noise(0.01));
        // Level for 20 s, up 2.9 degrees over a second, on the ramp for 19 s, down as fast,
        // level again: an accelerometer 0.05 m/s² off and a pitch gyro 0.003 rad/s off.
        let pitch = |t: f64| 0.05 * ((t - 20.0).clamp(0.0, 1.0) - (t - 40.0).clamp(0.0, 1.0));
        let pitch_rate = |t: f64| {
            0.05 * (f64::from(u8::from((20.0..21.0).contains(&t)))
                - f64::from(u8::from((40.0..41.0).contains(&t))))
        };
        let mut check = WheelCheck::new(WheelCheckParams::default());
        let (mut wheels_m, mut checked) = (0.0, Pose2::IDENTITY);
        for k in 0..=6000u64 {
            let t = k as f64 * 0.01;
            let stamp = k * 10_000_000;
            let forward = GRAVITY_MPS2 * pitch(t).sin() + 0.05 + accel.sample(&mut rng);
            let rate = if pitch_gyro {
                -pitch_rate(t) + 0.003 + gyro.sample(&mut rng)
            } else {
                0.0
            };
            assert!(check.imu(stamp, [forward, 0.0, GRAVITY_MPS2], [0.0, rate, 0.0]));
            if k % 2 == 0 {
                // The wheels spin 0.25 m/s faster than the robot for 2 s on the ramp.
                let speed = 1.0
                    + if slip && (30.0..32.0).contains(&t) {
                        0.25
                    } else {
                        0.0
                    };
                let measured = speed + wheel.sample(&mut rng);
                if k > 0 {
                    wheels_m += measured * 0.02;
                }
                let at = Pose2 {
                    x_m: wheels_m,
                    ..Pose2::IDENTITY
                };
                checked = check.odometry(stamp, at, measured).unwrap().pose;
            }
        }
        (check.slips(), checked.x_m, wheels_m)
    }

    #[test]
    fn a_ramp_is_not_taken_for_a_slip_and_a_slip_on_it_is() {
        // The robot drove 60 m.
        let (told, checked_m, wheels_m) = over_a_ramp(true, false);
        assert_eq!(told, 0, "checked {checked_m} m, wheels {wheels_m} m");
        assert!(
            (checked_m - wheels_m).abs() < 0.02,
            "{checked_m} against {wheels_m}"
        );
        let (told, checked_m, wheels_m) = over_a_ramp(true, true);
        println!(
            "a slip on the ramp: {told} told, checked {checked_m:.3} m, wheels {wheels_m:.3} m"
        );
        assert_eq!(told, 1, "checked {checked_m} m, wheels {wheels_m} m");
        assert!((wheels_m - 60.5).abs() < 0.05, "{wheels_m}");
        assert!((checked_m - 60.0).abs() < 0.1, "{checked_m}");
        // Without the pitch gyro, the ramp's share of gravity is taken for the wheels
        // slipping.
        let (told, checked_m, wheels_m) = over_a_ramp(false, false);
        println!("without the pitch gyro: {told} slips told, checked {checked_m:.2} m");
        assert!(told > 0, "checked {checked_m} m, wheels {wheels_m} m");
    }

    /// Slips told over 20 s of driving (speeding up to 1 m/s, on, slowing down, turning)
    /// with the IMU mounted `mount` (roll, pitch, yaw) on the robot and the check told
    /// `told_mount`.
    fn mounted(mount: [f64; 3], told_mount: [f64; 3]) -> u64 {
        let [roll, pitch, yaw] = mount;
        let to_imu = Rotation3::from_euler_angles(roll, pitch, yaw).inverse();
        let mut check = WheelCheck::new(WheelCheckParams {
            imu_mount_rpy_rad: told_mount,
            ..WheelCheckParams::default()
        });
        let (mut speed, mut pose) = (0.0_f64, Pose2::IDENTITY);
        for k in 0..=2000u64 {
            let t = k as f64 * 0.01;
            let accel = match t {
                t if (2.0..4.0).contains(&t) => 0.5,
                t if (14.0..16.0).contains(&t) => -0.5,
                _ => 0.0,
            };
            let turn = if (8.0..10.0).contains(&t) { 0.5 } else { 0.0 };
            let force = to_imu * Vector3::new(accel, speed * turn, GRAVITY_MPS2);
            let rate = to_imu * Vector3::new(0.0, 0.0, turn);
            check.imu(k * 10_000_000, force.into(), rate.into());
            if k % 2 == 0 {
                check.odometry(k * 10_000_000, pose, speed).unwrap();
            }
            // The wheels' pose and speed for the next 10 ms.
            pose = pose.compose(&Pose2 {
                x_m: speed * 0.01,
                y_m: 0.0,
                yaw_rad: turn * 0.01,
            });
            speed += accel * 0.01;
        }
        check.slips()
    }

    #[test]
    fn an_imu_mounted_turned_is_read_in_the_robots_axes() {
        // x to the robot's left, upside down: as it is told, nothing disagrees.
        let mount = [std::f64::consts::PI, 0.0, std::f64::consts::FRAC_PI_2];
        assert_eq!(mounted([0.0; 3], [0.0; 3]), 0);
        assert_eq!(mounted(mount, mount), 0);
        // Read as if aligned, the robot's speeding up is not felt, and its turns are felt
        // backwards: slips are told.
        assert!(mounted(mount, [0.0; 3]) > 0);
    }

    #[test]
    fn an_imu_that_disagrees_too_far_is_given_up_on_for_the_wheels() {
        // 40 s at 1 m/s; 20 s in, the accelerometer's offset jumps by 0.8 m/s² (knocked on
        // its mount), which looks like the wheels falling behind ever faster.
        let mut check = WheelCheck::new(WheelCheckParams::default());
        let mut news = Vec::new();
        let (mut wheels_m, mut checked) = (0.0, Pose2::IDENTITY);
        for k in 0..=4000u64 {
            let stamp = k * 10_000_000;
            let offset = if k >= 2000 { 0.8 } else { 0.0 };
            assert!(check.imu(stamp, [offset, 0.0, GRAVITY_MPS2], [0.0; 3]));
            if k % 2 == 0 {
                if k > 0 {
                    wheels_m += 0.02;
                }
                let at = Pose2 {
                    x_m: wheels_m,
                    ..Pose2::IDENTITY
                };
                let c = check.odometry(stamp, at, 1.0).unwrap();
                if c.news != SlipNews::None {
                    news.push(c.news);
                }
                checked = c.pose;
            }
        }
        assert!(
            matches!(news[..], [SlipNews::Began, SlipNews::GaveUp(s)] if s.lasted_s < 2.0),
            "{news:?}"
        );
        // The wheels' account for the whole of it, and the new offset learnt after.
        assert!(
            (checked.x_m - wheels_m).abs() < 1e-9,
            "{checked:?} against {wheels_m} m"
        );
        assert!(!check.slipping());
    }

    #[test]
    fn an_accelerometer_shaken_by_the_robots_body_still_tells_slips_and_only_slips() {
        // 0.3 m/s² of noise a reading, fifteen times the simulator's: a robot's body shaking
        // the IMU on a rough floor (at 0.5 one slip in 100 s is told falsely, 4 cm).
        let shaken = ImuConfig {
            accelerometer_sigma_mps2: 0.3,
            ..ImuConfig::default()
        };
        let d = drive_with(None, shaken.clone(), 100, true);
        assert_eq!(d.told, 0, "{d:?}");
        assert!(d.apart_m < 0.01, "{d:?}");
        let slip = WheelSlipConfig {
            every_m: 10.0,
            length_s: 2.0,
            extra_m: 0.5,
            extra_deg: 0.0,
        };
        let d = drive_with(Some(slip), shaken, 100, true);
        assert_eq!(d.told as usize, d.made, "{d:?}");
        assert!(
            (d.checked.0 - d.truth.0 * 1.01).abs() < 0.05 * d.made as f64,
            "{d:?}"
        );
    }
}
