//! The simulation loop: robots drive, sensors measure on their own schedules.
//!
//! [`Simulator::advance`] steps physics at `physics_hz` up to a simulated time and returns every
//! measurement that fell due, stamped with its acquisition time (`epoch_ns` + simulated time).
//! 3D LiDAR frames come back as [`CloudDue`] slices, one per physics step, each the part of the
//! revolution the sensor swept during it, and are cast only when the caller asks
//! ([`CloudRenderer`]), straight into the caller's storage; a [`CloudAssembler`] puts a frame
//! together from its slices, in the sensor's frame at the end of the revolution, and the frame is
//! stamped then, as a real driver stamps a frame when its last packet arrives. Every measurement
//! draws its
//! noise from a generator seeded by (seed, robot, sensor, sequence number), so a run is the same
//! for the same seed whatever the caller does in between.

use std::sync::Arc;

use lidarfleet_proto::localisation::Pose2;
use lidarfleet_proto::sensors::{CameraDetections, Imu, LaserScan, Point, WheelOdometry};
use lidarfleet_proto::sim::GroundTruthPose;
use lidarfleet_proto::{Header, RobotId};
use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

use crate::motion::{integrate, DriveLimits, RouteFollower};
use crate::raycast::SolidBox;
use crate::sensors::{
    CameraConfig, ImuConfig, Lidar2dConfig, Lidar3dConfig, OdometryConfig, PushConfig,
};
use crate::world::{World, WorldConfig};
use crate::SimError;

/// Everything a simulation needs besides the robots' names.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    pub seed: u64,
    pub physics_hz: f64,
    pub world: WorldConfig,
    pub drive: DriveLimits,
    /// Length, width, height of each robot's body (seen by the other robots' sensors).
    pub body_size_m: [f64; 3],
    pub lidar2d: Option<Lidar2dConfig>,
    pub lidar3d: Option<Lidar3dConfig>,
    pub odometry: OdometryConfig,
    pub imu: ImuConfig,
    /// Pushes that move the robot further than its wheels turn (none by default).
    pub push: Option<PushConfig>,
    pub camera: Option<CameraConfig>,
    /// Ground truth rate.
    pub truth_hz: f64,
    /// Fleet index of the first robot of this simulation: robots simulated by separate
    /// processes (one per robot, as on real robots) start at different places on the routes.
    pub first_robot_index: usize,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            physics_hz: 200.0,
            world: WorldConfig::office(),
            drive: DriveLimits::default(),
            body_size_m: [0.6, 0.45, 0.45],
            lidar2d: Some(Lidar2dConfig::default()),
            lidar3d: Some(Lidar3dConfig::default()),
            odometry: OdometryConfig::default(),
            imu: ImuConfig::default(),
            push: None,
            camera: Some(CameraConfig::default()),
            truth_hz: 50.0,
            first_robot_index: 0,
        }
    }
}

impl SimConfig {
    pub fn validate(&self) -> Result<(), SimError> {
        if !(self.physics_hz >= 10.0 && self.physics_hz <= 10_000.0) {
            return Err(SimError::Config {
                field: "physics_hz",
                reason: format!("{} is not in 10..=10000", self.physics_hz),
            });
        }
        if !(self.truth_hz > 0.0 && self.truth_hz <= self.physics_hz) {
            return Err(SimError::Config {
                field: "truth_hz",
                reason: format!("{} must be in (0, physics_hz]", self.truth_hz),
            });
        }
        if self.body_size_m.iter().any(|s| s.is_nan() || *s <= 0.0) {
            return Err(SimError::Config {
                field: "body_size_m",
                reason: format!("{:?} must be positive", self.body_size_m),
            });
        }
        self.world.validate()?;
        if let Some(c) = &self.push {
            c.validate()?;
        }
        if let Some(c) = &self.lidar2d {
            c.validate()?;
        }
        if let Some(c) = &self.lidar3d {
            c.validate()?;
        }
        if let Some(c) = &self.camera {
            c.validate()?;
        }
        self.odometry.validate()?;
        self.imu.validate()
    }
}

/// A measurement that fell due.
#[derive(Debug, Clone)]
pub enum Event {
    Scan(LaserScan),
    Cloud(CloudDue),
    Imu(Imu),
    Odometry(WheelOdometry),
    Detections(CameraDetections),
    Truth(GroundTruthPose),
}

/// A slice of a 3D frame, to be cast with a [`CloudRenderer`]: the azimuth columns the sensor
/// swept during one physics step, from the robot's pose and the world's state at that step.
#[derive(Debug, Clone)]
pub struct CloudDue {
    pub robot: usize,
    /// The frame's header (`seq` the frame's; the stamp the end of this slice).
    pub header: Header,
    pub columns: std::ops::Range<usize>,
    /// The revolution's last slice: the frame is complete.
    pub last: bool,
    pose: Pose2,
    time_s: f64,
    bodies: Vec<(usize, SolidBox)>,
}

#[derive(Debug, Clone, Copy)]
enum Sensor {
    Lidar2d = 0,
    Lidar3d = 1,
    Imu = 2,
    Odometry = 3,
    Camera = 4,
    Truth = 5,
    OdometryStep = 6,
}

#[derive(Debug, Clone)]
struct Schedule {
    period_ns: u64,
    next_ns: u64,
    seq: u64,
}

impl Schedule {
    fn every(rate_hz: f64) -> Self {
        let period_ns = (1e9 / rate_hz).round() as u64;
        Self {
            period_ns,
            next_ns: period_ns,
            seq: 0,
        }
    }
}

#[derive(Debug, Clone)]
struct SimRobot {
    id: RobotId,
    motion: RouteFollower,
    odometry_pose: Pose2,
    measured_linear_mps: f64,
    measured_angular_radps: f64,
    schedules: Vec<(Sensor, Schedule)>,
    /// Metres driven, and where the wheels slip next or till when they slip now
    /// ([`crate::sensors::WheelSlipConfig`]).
    driven_m: f64,
    slip: Episode,
    /// The same for pushes ([`PushConfig`]), and the push's acceleration now (which the IMU
    /// feels on top of the drive's).
    push: Episode,
    push_accel_mps2: f64,
}

/// A slip of the wheels or a push: due when the drive reaches so many metres, or going on
/// until a time.
#[derive(Debug, Clone, Copy)]
enum Episode {
    NextAtM(f64),
    UntilNs(u64),
}

/// An episode's state after a step to `now_ns`, `driven_m` into the drive: one begins when
/// the drive reaches where it is due, lasts `length_s`, and the next is due `every_m` after.
fn next_episode(
    state: Episode,
    driven_m: f64,
    now_ns: u64,
    every_m: f64,
    length_s: f64,
) -> Episode {
    match state {
        Episode::NextAtM(at) if driven_m >= at => {
            Episode::UntilNs(now_ns + (length_s * 1e9) as u64)
        }
        Episode::UntilNs(until) if now_ns >= until => Episode::NextAtM(driven_m + every_m),
        state => state,
    }
}

/// The simulation of a fleet in one world.
#[derive(Debug)]
pub struct Simulator {
    config: SimConfig,
    world: Arc<World>,
    robots: Vec<SimRobot>,
    time_ns: u64,
    epoch_ns: u64,
    step_ns: u64,
    steps: u64,
}

/// A well-mixed 64-bit seed from several numbers (SplitMix64 finaliser).
fn mix(values: &[u64]) -> u64 {
    let mut z = 0x9E37_79B9_7F4A_7C15u64;
    for v in values {
        z = (z ^ v).wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
    }
    z
}

impl Simulator {
    /// A simulation of `robots` whose time 0 is wall-clock `epoch_ns`.
    pub fn new(config: SimConfig, robots: &[RobotId], epoch_ns: u64) -> Result<Self, SimError> {
        config.validate()?;
        let step_ns = (1e9 / config.physics_hz).round() as u64;
        if robots.is_empty() {
            return Err(SimError::Config {
                field: "robots",
                reason: "at least one robot is needed".into(),
            });
        }
        let world = Arc::new(World::from_config(&config.world)?);
        let robots = robots
            .iter()
            .enumerate()
            .map(|(local, id)| {
                let (route, start) = world.route_start(local + config.first_robot_index);
                let motion = RouteFollower::new(route.to_vec(), start, config.drive);
                // The scan first: events of a step are sent in this order, and the scan is
                // the one a stop decision waits for.
                let mut schedules = Vec::new();
                if let Some(c) = &config.lidar2d {
                    schedules.push((Sensor::Lidar2d, Schedule::every(c.rate_hz)));
                }
                schedules.extend([
                    (Sensor::Imu, Schedule::every(config.imu.rate_hz)),
                    (Sensor::Odometry, Schedule::every(config.odometry.rate_hz)),
                    (Sensor::Truth, Schedule::every(config.truth_hz)),
                ]);
                if let Some(c) = &config.lidar3d {
                    // Real sensors are not synchronised: the revolution ends two physics steps
                    // after a scan would, not on it (locked together, every frame's last slice
                    // waited for the scan cast in the same step).
                    let mut schedule = Schedule::every(c.rate_hz);
                    schedule.next_ns += 2 * step_ns;
                    schedules.push((Sensor::Lidar3d, schedule));
                }
                if let Some(c) = &config.camera {
                    schedules.push((Sensor::Camera, Schedule::every(c.rate_hz)));
                }
                SimRobot {
                    id: id.clone(),
                    odometry_pose: Pose2 {
                        x_m: 0.0,
                        y_m: 0.0,
                        yaw_rad: 0.0,
                    },
                    motion,
                    measured_linear_mps: 0.0,
                    measured_angular_radps: 0.0,
                    schedules,
                    driven_m: 0.0,
                    slip: Episode::NextAtM(
                        config
                            .odometry
                            .slip
                            .as_ref()
                            .map_or(f64::INFINITY, |s| s.every_m),
                    ),
                    push: Episode::NextAtM(
                        config.push.as_ref().map_or(f64::INFINITY, |p| p.every_m),
                    ),
                    push_accel_mps2: 0.0,
                }
            })
            .collect();
        Ok(Self {
            config,
            world,
            robots,
            time_ns: 0,
            epoch_ns,
            step_ns,
            steps: 0,
        })
    }

    pub fn world(&self) -> &World {
        &self.world
    }

    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// Simulated time since the start.
    pub fn time_ns(&self) -> u64 {
        self.time_ns
    }

    /// The true pose of robot `index`.
    pub fn true_pose(&self, index: usize) -> Pose2 {
        self.robots[index].motion.pose
    }

    /// Caps robot `index`'s speed (a safety process's limit); `f64::INFINITY` lifts the cap.
    pub fn set_speed_limit(&mut self, index: usize, limit_mps: f64) {
        self.robots[index].motion.speed_limit_mps = limit_mps;
    }

    /// Places robot `index` at `pose` (for tests and experiments).
    pub fn place_robot(&mut self, index: usize, pose: Pose2) {
        self.robots[index].motion.pose = pose;
    }

    fn rng(&self, robot: usize, sensor: Sensor, seq: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(mix(&[self.config.seed, robot as u64, sensor as u64, seq]))
    }

    fn bodies(&self) -> Vec<(usize, SolidBox)> {
        let [length, width, height] = self.config.body_size_m;
        self.robots
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let p = r.motion.pose;
                (
                    i,
                    SolidBox {
                        center: Point3::new(p.x_m, p.y_m, height / 2.0),
                        half_extents: Vector3::new(length / 2.0, width / 2.0, height / 2.0),
                        yaw_rad: p.yaw_rad,
                    },
                )
            })
            .collect()
    }

    /// Steps to simulated time `until_ns` and returns what the sensors measured on the way.
    pub fn advance(&mut self, until_ns: u64) -> Vec<Event> {
        let mut events = Vec::new();
        while self.time_ns + self.step_ns <= until_ns {
            self.time_ns += self.step_ns;
            self.steps += 1;
            let dt = self.step_ns as f64 * 1e-9;
            for index in 0..self.robots.len() {
                let mut rng = self.rng(index, Sensor::OdometryStep, self.steps);
                let robot = &mut self.robots[index];
                robot.motion.step(dt);
                robot.push_accel_mps2 = 0.0;
                if let Some(push) = &self.config.push {
                    robot.push = next_episode(
                        robot.push,
                        robot.driven_m,
                        self.time_ns,
                        push.every_m,
                        push.length_s,
                    );
                    if let Episode::UntilNs(until) = robot.push {
                        // Mid-step, so that the speed is the acceleration's integral.
                        let since_s = push.length_s - (until - self.time_ns) as f64 * 1e-9;
                        let (speed, accel) = push.at((since_s - 0.5 * dt).max(0.0));
                        let pose = &mut robot.motion.pose;
                        pose.x_m += speed * dt * pose.yaw_rad.cos();
                        pose.y_m += speed * dt * pose.yaw_rad.sin();
                        robot.push_accel_mps2 = accel;
                    }
                }
                let (mut v, mut w) = self.config.odometry.measure(
                    robot.motion.linear_mps,
                    robot.motion.angular_radps,
                    &mut rng,
                );
                robot.driven_m += robot.motion.linear_mps.abs() * dt;
                if let Some(slip) = &self.config.odometry.slip {
                    robot.slip = next_episode(
                        robot.slip,
                        robot.driven_m,
                        self.time_ns,
                        slip.every_m,
                        slip.length_s,
                    );
                    if matches!(robot.slip, Episode::UntilNs(_)) {
                        let (extra_mps, extra_radps) = slip.extra_speeds();
                        v += extra_mps;
                        w += extra_radps;
                    }
                }
                robot.measured_linear_mps = v;
                robot.measured_angular_radps = w;
                integrate(&mut robot.odometry_pose, v, w, dt);
            }
            self.emit_due(&mut events);
        }
        events
    }

    /// Steps to `until_ns` without measuring anything: for a caller that fell behind real
    /// time and must not publish a burst of stale measurements. Returns how many measurements
    /// were skipped.
    pub fn skip(&mut self, until_ns: u64) -> u64 {
        let mut skipped = 0;
        while self.time_ns + self.step_ns <= until_ns {
            self.time_ns += self.step_ns;
            self.steps += 1;
            let dt = self.step_ns as f64 * 1e-9;
            for robot in &mut self.robots {
                robot.motion.step(dt);
                robot.driven_m += robot.motion.linear_mps.abs() * dt;
                integrate(
                    &mut robot.odometry_pose,
                    robot.motion.linear_mps,
                    robot.motion.angular_radps,
                    dt,
                );
                for (_, schedule) in &mut robot.schedules {
                    while schedule.next_ns <= self.time_ns {
                        schedule.next_ns += schedule.period_ns;
                        schedule.seq += 1;
                        skipped += 1;
                    }
                }
            }
        }
        skipped
    }

    /// Whether robot `index`'s wheels slip now ([`crate::sensors::WheelSlipConfig`]).
    pub fn slipping(&self, index: usize) -> bool {
        matches!(self.robots[index].slip, Episode::UntilNs(_))
    }

    /// Whether robot `index` is being pushed now ([`PushConfig`]).
    pub fn pushed(&self, index: usize) -> bool {
        matches!(self.robots[index].push, Episode::UntilNs(_))
    }

    /// Wall-clock time of the next physics step.
    pub fn next_step_wall_ns(&self) -> u64 {
        self.epoch_ns + self.time_ns + self.step_ns
    }

    fn emit_due(&mut self, events: &mut Vec<Event>) {
        let now = self.time_ns;
        let time_s = now as f64 * 1e-9;
        let mut bodies = None;
        for index in 0..self.robots.len() {
            for k in 0..self.robots[index].schedules.len() {
                let (sensor, schedule) = &mut self.robots[index].schedules[k];
                if let Sensor::Lidar3d = sensor {
                    let (period, next, seq) = (schedule.period_ns, schedule.next_ns, schedule.seq);
                    let last = next <= now;
                    if last {
                        schedule.seq += 1;
                        while schedule.next_ns <= now {
                            schedule.next_ns += period;
                        }
                    }
                    let columns = self.config.lidar3d.as_ref().map_or(0, |c| c.columns());
                    // The columns swept by time t of the revolution that ends at `next`.
                    let swept = |t: u64| {
                        let into = (t + period).saturating_sub(next).min(period);
                        (u128::from(into) * columns as u128 / u128::from(period)) as usize
                    };
                    let from = swept(now.saturating_sub(self.step_ns));
                    let to = if last { columns } else { swept(now) };
                    if from < to || last {
                        let bodies = bodies.get_or_insert_with(|| self.bodies()).clone();
                        events.push(self.cloud_slice(
                            index,
                            seq,
                            self.epoch_ns + now,
                            time_s,
                            bodies,
                            (from..to, last),
                        ));
                    }
                    continue;
                }
                if schedule.next_ns > now {
                    continue;
                }
                let sensor = *sensor;
                let seq = schedule.seq;
                // Measured now, at this physics step, from this step's state: the stamp is the
                // step's time (a rate that is not a multiple of the step jitters by one step, as
                // real sensors' clocks do against the host's).
                let stamp_ns = self.epoch_ns + now;
                schedule.seq += 1;
                // Catch up without a burst if the caller skipped time.
                while schedule.next_ns <= now {
                    schedule.next_ns += schedule.period_ns;
                }
                let bodies = bodies.get_or_insert_with(|| self.bodies()).clone();
                events.push(self.measure(index, sensor, seq, stamp_ns, time_s, bodies));
            }
        }
    }

    fn measure(
        &self,
        index: usize,
        sensor: Sensor,
        seq: u64,
        stamp_ns: u64,
        time_s: f64,
        bodies: Vec<(usize, SolidBox)>,
    ) -> Event {
        let robot = &self.robots[index];
        let id = robot.id.as_str();
        let pose = robot.motion.pose;
        let mut rng = self.rng(index, sensor, seq);
        match sensor {
            Sensor::Lidar2d => {
                let config = self
                    .config
                    .lidar2d
                    .as_ref()
                    .expect("scheduled only when configured");
                let scene = self.world.scene(time_s, bodies);
                let (ranges_m, intensities) = config.scan(&scene, &pose, index, &mut rng);
                Event::Scan(config.message(
                    Header::new(id, format!("lidar/{}", config.name), seq, stamp_ns),
                    (ranges_m, intensities),
                ))
            }
            Sensor::Lidar3d => unreachable!("3D frames are cut into slices by emit_due"),
            Sensor::Imu => {
                let m = &robot.motion;
                let (linear_acceleration_mps2, angular_velocity_radps) = self.config.imu.measure(
                    m.forward_accel_mps2 + robot.push_accel_mps2,
                    m.linear_mps,
                    m.angular_radps,
                    &mut rng,
                );
                Event::Imu(Imu {
                    header: Header::new(id, "imu", seq, stamp_ns),
                    linear_acceleration_mps2,
                    angular_velocity_radps,
                })
            }
            Sensor::Odometry | Sensor::OdometryStep => Event::Odometry(WheelOdometry {
                header: Header::new(id, "odom", seq, stamp_ns),
                x_m: robot.odometry_pose.x_m,
                y_m: robot.odometry_pose.y_m,
                yaw_rad: robot.odometry_pose.yaw_rad,
                linear_mps: robot.measured_linear_mps,
                angular_radps: robot.measured_angular_radps,
            }),
            Sensor::Camera => {
                let config = self
                    .config
                    .camera
                    .as_ref()
                    .expect("scheduled only when configured");
                let people: Vec<_> = self
                    .world
                    .people
                    .iter()
                    .map(|p| p.body_at(time_s))
                    .collect();
                let scene = self.world.scene(time_s, bodies);
                Event::Detections(CameraDetections {
                    header: Header::new(id, format!("camera/{}", config.name), seq, stamp_ns),
                    intrinsics: config.intrinsics(),
                    camera_in_base: config.pose_in_base(),
                    detections: config.detect(&scene, &people, &pose, index, &mut rng),
                })
            }
            Sensor::Truth => Event::Truth(GroundTruthPose {
                header: Header::new(id, "sim/truth", seq, stamp_ns),
                pose,
                linear_mps: robot.motion.linear_mps,
                angular_radps: robot.motion.angular_radps,
            }),
        }
    }

    fn cloud_slice(
        &self,
        index: usize,
        seq: u64,
        stamp_ns: u64,
        time_s: f64,
        bodies: Vec<(usize, SolidBox)>,
        (columns, last): (std::ops::Range<usize>, bool),
    ) -> Event {
        let robot = &self.robots[index];
        let name = self.config.lidar3d.as_ref().map_or("", |c| c.name.as_str());
        Event::Cloud(CloudDue {
            robot: index,
            header: Header::new(robot.id.as_str(), format!("lidar/{name}"), seq, stamp_ns),
            columns,
            last,
            pose: robot.motion.pose,
            time_s,
            bodies,
        })
    }

    /// What it takes to cast 3D frames on another thread, while the simulation goes on.
    pub fn cloud_renderer(&self) -> Option<CloudRenderer> {
        Some(CloudRenderer {
            world: Arc::clone(&self.world),
            lidar: self.config.lidar3d.clone()?,
            seed: self.config.seed,
        })
    }
}

/// Casts [`CloudDue`] frames; independent of the [`Simulator`] that scheduled them.
#[derive(Debug, Clone)]
pub struct CloudRenderer {
    world: Arc<World>,
    lidar: Lidar3dConfig,
    seed: u64,
}

impl CloudRenderer {
    /// Casts the slice `due` and hands each return to `sink`, in the sensor's frame at the
    /// slice's time.
    pub fn render(&self, due: &CloudDue, mut sink: impl FnMut(Point)) {
        let scene = self.world.scene(due.time_s, due.bodies.clone());
        let seed = mix(&[
            self.seed,
            due.robot as u64,
            Sensor::Lidar3d as u64,
            due.header.seq,
            1,
            due.columns.start as u64,
        ]);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.lidar.scan_columns(
            &scene,
            &due.pose,
            due.robot,
            &mut rng,
            due.columns.clone(),
            |p, _| sink(p),
        );
    }

    pub fn rays_per_frame(&self) -> usize {
        self.lidar.rays_per_frame()
    }

    /// Rays per azimuth column.
    pub fn lasers(&self) -> usize {
        self.lidar.elevations_deg.len()
    }

    /// The sensor's pose in the world at robot pose `pose`.
    fn sensor_pose(&self, pose: &Pose2) -> Isometry3<f64> {
        let (origin, rotation) = self.lidar.mount.in_world(pose);
        Isometry3::from_parts(
            Translation3::from(origin.coords),
            UnitQuaternion::from_rotation_matrix(&rotation),
        )
    }
}

/// Puts 3D frames together from their slices: casts each as it comes, and when the last one
/// has, moves every slice's returns into the sensor's frame at the end of the revolution (the
/// motion compensation a driver does with the robot's odometry; here with its true pose), so
/// the frame is exact for a still world whatever the robot did meanwhile.
#[derive(Debug)]
pub struct CloudAssembler {
    renderer: CloudRenderer,
    /// The frame being put together: its sequence number, and the column its next slice starts.
    frame: Option<(u64, usize)>,
    points: Vec<Point>,
    /// Per slice cast so far: where its points end in `points`, and the sensor's pose then.
    slices: Vec<(usize, Isometry3<f64>)>,
}

/// What a slice made of its frame.
#[derive(Debug, PartialEq)]
pub enum Assembled<'a> {
    /// The frame is not complete yet.
    Pending,
    /// The frame, complete.
    Frame(AssembledFrame<'a>),
    /// The frame's last slice came but an earlier one never did (the caster fell behind): the
    /// frame is dropped.
    Incomplete,
}

impl CloudAssembler {
    pub fn new(renderer: CloudRenderer) -> Self {
        Self {
            renderer,
            frame: None,
            points: Vec::new(),
            slices: Vec::new(),
        }
    }

    pub fn renderer(&self) -> &CloudRenderer {
        &self.renderer
    }

    /// Casts `due` into its frame.
    pub fn add(&mut self, due: &CloudDue) -> Assembled<'_> {
        let continues = self.frame == Some((due.header.seq, due.columns.start));
        if !continues {
            self.points.clear();
            self.slices.clear();
        }
        let whole = continues || due.columns.start == 0;
        self.frame = whole.then_some((due.header.seq, due.columns.end));
        if whole {
            let points = &mut self.points;
            self.renderer.render(due, |p| points.push(p));
            self.slices
                .push((self.points.len(), self.renderer.sensor_pose(&due.pose)));
        }
        if !due.last {
            return Assembled::Pending;
        }
        self.frame = None;
        if !whole {
            return Assembled::Incomplete;
        }
        Assembled::Frame(AssembledFrame {
            points: &self.points,
            slices: &self.slices,
            end: self.renderer.sensor_pose(&due.pose).inverse(),
        })
    }
}

/// A complete frame, its slices still each in the sensor frame they were cast in: moved into
/// the frame at the end of the revolution as they are read, so that publishing takes one pass.
#[derive(Debug, PartialEq)]
pub struct AssembledFrame<'a> {
    points: &'a [Point],
    slices: &'a [(usize, Isometry3<f64>)],
    /// World to the sensor at the end of the revolution.
    end: Isometry3<f64>,
}

impl AssembledFrame<'_> {
    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Every return, in the sensor frame at the end of the revolution.
    pub fn for_each(&self, mut sink: impl FnMut(Point)) {
        let mut start = 0;
        for &(stop, pose) in self.slices {
            let to_end = self.end * pose;
            let rotation: Matrix3<f32> = to_end.rotation.to_rotation_matrix().matrix().cast();
            let translation: Vector3<f32> = to_end.translation.vector.cast();
            for p in &self.points[start..stop] {
                let moved = rotation * Vector3::new(p.x_m, p.y_m, p.z_m) + translation;
                sink(Point {
                    x_m: moved.x,
                    y_m: moved.y,
                    z_m: moved.z,
                    ..*p
                });
            }
            start = stop;
        }
    }
}
