//! The simulated world: walls from a map, a floor at z = 0 with holes where stairs go down, a
//! ceiling, boxes, stairs, people walking and other robots.

use std::path::PathBuf;

use lidarfleet_formats::rosmap::{Cell, OccupancyMap};
use nalgebra::{Point3, Vector3};
use serde::Deserialize;

use crate::raycast::{Cylinder, Ray, SolidBox, Sphere, WallGrid, T_EPSILON};
use crate::SimError;

/// What a ray hit; ground truth for tests and for intensities.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Surface {
    Floor,
    Ceiling,
    Wall,
    /// `boxes[i]` of the world (boxes and stair steps).
    Box(usize),
    /// The walls or bottom of a hole in the floor.
    Pit,
    /// `people[i]`.
    Person(usize),
    /// Another robot's body.
    Robot(usize),
    /// `spheres[i]` of the world (calibration targets).
    Sphere(usize),
}

impl Surface {
    /// A plausible reflectivity in [0, 1], for intensities.
    pub fn reflectivity(self) -> f64 {
        match self {
            Surface::Floor | Surface::Pit => 0.35,
            Surface::Ceiling => 0.7,
            Surface::Wall => 0.6,
            Surface::Box(_) | Surface::Sphere(_) => 0.5,
            Surface::Person(_) => 0.3,
            Surface::Robot(_) => 0.8,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub range_m: f64,
    pub surface: Surface,
}

/// A hole in the floor (where a stair goes down): an open box below z = 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pit {
    pub volume: SolidBox,
}

/// A person walking back and forth along a path.
#[derive(Debug, Clone, PartialEq)]
pub struct Person {
    pub path_m: Vec<[f64; 2]>,
    pub speed_mps: f64,
    /// How far along its walk (there and back) the person is at time zero.
    pub start_m: f64,
}

impl Person {
    /// Position, heading and gait phase at time `t_s`: walks the path to its end and back.
    pub fn state_at(&self, t_s: f64) -> ([f64; 2], f64, f64) {
        let lengths: Vec<f64> = self.path_m.windows(2).map(|w| dist(w[0], w[1])).collect();
        let total: f64 = lengths.iter().sum();
        if self.path_m.len() < 2 || total <= 0.0 {
            return (self.path_m.first().copied().unwrap_or([0.0, 0.0]), 0.0, 0.0);
        }
        let walked = self.start_m + t_s * self.speed_mps;
        let lap = walked.rem_euclid(2.0 * total);
        let (mut along, backwards) = if lap <= total {
            (lap, false)
        } else {
            (2.0 * total - lap, true)
        };
        let last = lengths.len() - 1;
        for (index, (segment, length)) in self.path_m.windows(2).zip(&lengths).enumerate() {
            if along <= *length || index == last {
                let f = if *length > 0.0 {
                    (along / length).min(1.0)
                } else {
                    0.0
                };
                let (a, b) = (segment[0], segment[1]);
                let p = [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])];
                let mut heading = (b[1] - a[1]).atan2(b[0] - a[0]);
                if backwards {
                    heading += std::f64::consts::PI;
                }
                // One stride (two steps) every 1.4 m.
                return (p, heading, walked / 1.4 * std::f64::consts::TAU);
            }
            along -= length;
        }
        (self.path_m[0], 0.0, 0.0)
    }

    /// Two legs swinging with the gait, a torso and a head.
    pub fn body_at(&self, t_s: f64) -> [Cylinder; 4] {
        let ([x, y], heading, phase) = self.state_at(t_s);
        let (sin, cos) = heading.sin_cos();
        let swing = 0.15 * phase.sin();
        let leg = |side: f64, forward: f64| Cylinder {
            x_m: x + cos * forward - sin * side,
            y_m: y + sin * forward + cos * side,
            radius_m: 0.065,
            z_min_m: 0.0,
            z_max_m: 0.85,
        };
        [
            leg(0.1, swing),
            leg(-0.1, -swing),
            Cylinder {
                x_m: x,
                y_m: y,
                radius_m: 0.18,
                z_min_m: 0.85,
                z_max_m: 1.5,
            },
            Cylinder {
                x_m: x,
                y_m: y,
                radius_m: 0.1,
                z_min_m: 1.5,
                z_max_m: 1.75,
            },
        ]
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// The static world.
#[derive(Debug, Clone)]
pub struct World {
    pub walls: WallGrid,
    pub map: OccupancyMap,
    pub ceiling_m: f64,
    pub boxes: Vec<SolidBox>,
    /// Calibration targets (none in the built-in worlds; tests place them).
    pub spheres: Vec<Sphere>,
    pub pits: Vec<Pit>,
    pub people: Vec<Person>,
    /// Routes robots drive (robot `i` drives `routes[i % len]`).
    pub routes: Vec<Vec<[f64; 2]>>,
}

/// The world at one instant, with moving things placed: what a sensor frame is cast against.
#[derive(Debug)]
pub struct Scene<'w> {
    world: &'w World,
    people: Vec<[Cylinder; 4]>,
    robots: Vec<(usize, SolidBox)>,
}

impl World {
    /// The route robot `fleet_index` drives, and the waypoint it starts from: robots take the
    /// routes in turn, and those sharing a route start two waypoints apart.
    pub fn route_start(&self, fleet_index: usize) -> (&[[f64; 2]], usize) {
        let n = self.routes.len();
        (&self.routes[fleet_index % n], fleet_index / n * 2)
    }

    /// Where robot `fleet_index` starts: on its first waypoint, facing the next (for a
    /// localiser told where the robot begins, as a robot leaving its dock is).
    pub fn start_pose(&self, fleet_index: usize) -> lidarfleet_proto::localisation::Pose2 {
        let (route, start) = self.route_start(fleet_index);
        crate::motion::RouteFollower::new(route.to_vec(), start, Default::default()).pose
    }

    /// Places people at time `t_s` and the given robot bodies (index, body).
    pub fn scene(&self, t_s: f64, robots: Vec<(usize, SolidBox)>) -> Scene<'_> {
        Scene {
            world: self,
            people: self.people.iter().map(|p| p.body_at(t_s)).collect(),
            robots,
        }
    }

    /// Builds the world a config describes.
    pub fn from_config(config: &WorldConfig) -> Result<Self, SimError> {
        config.validate()?;
        let map = match &config.map {
            Some(path) => OccupancyMap::load(path).map_err(|e| SimError::Config {
                field: "world.map",
                reason: e.to_string(),
            })?,
            None => office_map(),
        };
        let mut boxes: Vec<SolidBox> = config
            .boxes
            .iter()
            .map(|b| SolidBox {
                center: Point3::new(b.center_m[0], b.center_m[1], b.size_m[2] / 2.0),
                half_extents: Vector3::new(b.size_m[0] / 2.0, b.size_m[1] / 2.0, b.size_m[2] / 2.0),
                yaw_rad: b.yaw_deg.to_radians(),
            })
            .collect();
        for stair in &config.stairs_up {
            boxes.extend(stair_up_steps(stair));
        }
        let mut pits = Vec::new();
        for stair in &config.stairs_down {
            let (pit, steps) = stair_down(stair);
            pits.push(pit);
            boxes.extend(steps);
        }
        Ok(Self {
            walls: WallGrid::from_map(&map),
            map,
            ceiling_m: config.ceiling_m,
            boxes,
            spheres: Vec::new(),
            pits,
            people: config
                .people
                .iter()
                .map(|p| Person {
                    path_m: p.path_m.clone(),
                    speed_mps: p.speed_mps,
                    start_m: p.start_m,
                })
                .collect(),
            routes: config
                .routes
                .iter()
                .map(|r| r.waypoints_m.clone())
                .collect(),
        })
    }

    /// Whether floor exists under (x, y) (not inside a hole).
    pub fn has_floor(&self, x_m: f64, y_m: f64) -> bool {
        let p = Point3::new(x_m, y_m, -1e-3);
        !self.pits.iter().any(|pit| pit.volume.contains(&p))
    }
}

impl Scene<'_> {
    /// The nearest surface along `ray` closer than `max_range_m`. `exclude_robot` is the robot
    /// carrying the sensor (it does not see its own body here; preprocessing's body filter is
    /// tested on real mounts).
    pub fn cast(&self, ray: &Ray, max_range_m: f64, exclude_robot: Option<usize>) -> Option<Hit> {
        let world = self.world;
        let mut best: Option<Hit> = None;
        let limit = |best: &Option<Hit>| best.map_or(max_range_m, |h| h.range_m);
        let keep = |best: &mut Option<Hit>, t: Option<f64>, surface: Surface| {
            if let Some(t) = t {
                if t < limit(best) {
                    *best = Some(Hit {
                        range_m: t,
                        surface,
                    });
                }
            }
        };
        let (oz, dz) = (ray.origin.z, ray.direction.z);
        if dz < -1e-12 && oz > 0.0 {
            let t = -oz / dz;
            let p = ray.at(t);
            let hole = world
                .pits
                .iter()
                .find(|pit| pit.volume.contains(&Point3::new(p.x, p.y, -1e-4)));
            match hole {
                None => keep(&mut best, Some(t), Surface::Floor),
                Some(pit) => {
                    let inside = Ray {
                        origin: ray.at(t + T_EPSILON),
                        direction: ray.direction,
                    };
                    keep(
                        &mut best,
                        pit.volume.exit(&inside).map(|s| s + t),
                        Surface::Pit,
                    );
                }
            }
        }
        if dz > 1e-12 && oz < world.ceiling_m {
            keep(
                &mut best,
                Some((world.ceiling_m - oz) / dz),
                Surface::Ceiling,
            );
        }
        // The floor or ceiling usually bounds the range first; objects beyond it are skipped.
        for (i, b) in world.boxes.iter().enumerate() {
            if b.within_reach(ray, limit(&best)) {
                keep(&mut best, b.hit(ray), Surface::Box(i));
            }
        }
        for (i, sphere) in world.spheres.iter().enumerate() {
            keep(&mut best, sphere.hit(ray), Surface::Sphere(i));
        }
        for (i, body) in self.people.iter().enumerate() {
            for part in body {
                if part.within_reach(ray, limit(&best)) {
                    keep(&mut best, part.hit(ray), Surface::Person(i));
                }
            }
        }
        for (i, body) in &self.robots {
            if Some(*i) != exclude_robot && body.within_reach(ray, limit(&best)) {
                keep(&mut best, body.hit(ray), Surface::Robot(*i));
            }
        }
        let wall = world.walls.march(ray, limit(&best));
        keep(&mut best, wall, Surface::Wall);
        best
    }
}

/// A box standing on the floor.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BoxConfig {
    /// Centre of its footprint.
    pub center_m: [f64; 2],
    /// Length (along yaw), width, height.
    pub size_m: [f64; 3],
    #[serde(default)]
    pub yaw_deg: f64,
}

/// A straight stair; `start_m` is the middle of its first edge, `yaw_deg` the direction of
/// travel up (or down) the stair.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct StairConfig {
    pub start_m: [f64; 2],
    pub yaw_deg: f64,
    pub width_m: f64,
    pub steps: u32,
    pub rise_m: f64,
    pub run_m: f64,
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PersonConfig {
    pub path_m: Vec<[f64; 2]>,
    #[serde(default = "default_walking_speed")]
    pub speed_mps: f64,
    /// How far along its walk (there and back) the person is at time zero, metres.
    #[serde(default)]
    pub start_m: f64,
}

fn default_walking_speed() -> f64 {
    1.0
}

#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RouteConfig {
    /// Driven in order, then from the last back to the first.
    pub waypoints_m: Vec<[f64; 2]>,
}

/// A world file (TOML). Without `map`, the built-in office floor is used.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct WorldConfig {
    /// A ROS map_server YAML file whose occupied cells become walls.
    pub map: Option<PathBuf>,
    #[serde(default = "default_ceiling")]
    pub ceiling_m: f64,
    #[serde(default)]
    pub boxes: Vec<BoxConfig>,
    #[serde(default)]
    pub stairs_up: Vec<StairConfig>,
    #[serde(default)]
    pub stairs_down: Vec<StairConfig>,
    #[serde(default)]
    pub people: Vec<PersonConfig>,
    pub routes: Vec<RouteConfig>,
}

fn default_ceiling() -> f64 {
    2.6
}

impl WorldConfig {
    /// Reads a world file.
    pub fn from_toml(text: &str) -> Result<Self, SimError> {
        toml::from_str(text).map_err(|e| SimError::Config {
            field: "world",
            reason: e.to_string(),
        })
    }

    /// Fails on the first value that makes no physical sense, naming it.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |field: &'static str, reason: String| Err(SimError::Config { field, reason });
        if !(self.ceiling_m > 0.5 && self.ceiling_m.is_finite()) {
            return bad(
                "world.ceiling_m",
                format!("{} must be above 0.5 m", self.ceiling_m),
            );
        }
        if let Some(b) = self
            .boxes
            .iter()
            .find(|b| b.size_m.iter().any(|s| !(*s > 0.0 && s.is_finite())))
        {
            return bad(
                "world.boxes.size_m",
                format!("{:?} must be positive", b.size_m),
            );
        }
        for stair in self.stairs_up.iter().chain(&self.stairs_down) {
            if stair.steps == 0 || !(stair.rise_m > 0.0 && stair.run_m > 0.0 && stair.width_m > 0.0)
            {
                return bad(
                    "world.stairs",
                    format!("{stair:?}: steps, rise, run and width must be positive"),
                );
            }
        }
        if let Some(p) = self.people.iter().find(|p| {
            p.path_m.is_empty()
                || p.speed_mps.is_nan()
                || p.speed_mps < 0.0
                || !p.start_m.is_finite()
        }) {
            return bad(
                "world.people",
                format!("{p:?}: needs a path, a non-negative speed and a finite start"),
            );
        }
        if self.routes.is_empty() || self.routes.iter().any(|r| r.waypoints_m.len() < 2) {
            return bad(
                "world.routes",
                "at least one route of two or more waypoints is needed".into(),
            );
        }
        Ok(())
    }

    /// The built-in office: a corridor with rooms on both sides, a stair going down at the east
    /// end of the corridor, a stair going up in the first north room, boxes along the corridor
    /// walls and one on the route, three people walking, and a route up the corridor to the
    /// stair and back.
    pub fn office() -> Self {
        let stair = |start_m, yaw_deg, width_m, steps| StairConfig {
            start_m,
            yaw_deg,
            width_m,
            steps,
            rise_m: 0.17,
            run_m: 0.28,
        };
        let boxed = |center_m, size_m| BoxConfig {
            center_m,
            size_m,
            yaw_deg: 0.0,
        };
        Self {
            map: None,
            ceiling_m: 2.6,
            boxes: vec![
                boxed([9.0, 5.35], [0.6, 0.4, 0.5]),
                boxed([16.5, 7.15], [0.8, 0.5, 0.9]),
                // The detection experiment's small box: 225 x 80 x 155 mm.
                boxed([20.0, 5.3], [0.225, 0.08, 0.155]),
                // On the route's way back: robots must stop before it.
                boxed([14.0, 6.8], [0.4, 0.3, 0.4]),
            ],
            stairs_up: vec![stair([2.0, 9.0], 90.0, 1.2, 6)],
            stairs_down: vec![stair([27.5, 6.25], 0.0, 2.4, 8)],
            people: vec![
                PersonConfig {
                    path_m: vec![[4.0, 7.35], [22.0, 7.35]],
                    speed_mps: 1.1,
                    start_m: 0.0,
                },
                PersonConfig {
                    path_m: vec![[7.5, 2.0], [11.0, 3.5]],
                    speed_mps: 0.8,
                    start_m: 0.0,
                },
                PersonConfig {
                    path_m: vec![[15.0, 2.5], [15.0, 10.0]],
                    speed_mps: 0.9,
                    start_m: 0.0,
                },
            ],
            // Up the corridor towards the stair going down (its edge at x = 27.5), back along
            // the other side past a box: safety must stop the robot before both.
            routes: vec![RouteConfig {
                waypoints_m: vec![[3.0, 6.0], [27.3, 6.0], [26.9, 6.75], [3.0, 6.75]],
            }],
        }
    }
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self::office()
    }
}

/// The built-in office floor plan: 30 x 12 m at 0.05 m; corridor y in [5, 7.5]; rooms 6 m wide
/// on both sides with 1 m doors in the middle of each room's corridor wall.
pub fn office_map() -> OccupancyMap {
    let mut map = OccupancyMap::new_free(600, 240, 0.05, 0.0, 0.0);
    let wall = 0.1;
    let mut rect =
        |x0: f64, y0: f64, x1: f64, y1: f64| map.fill_rect(x0, y0, x1, y1, Cell::Occupied);
    // Outer walls.
    rect(0.0, 0.0, 30.0, wall);
    rect(0.0, 12.0 - wall, 30.0, 12.0);
    rect(0.0, 0.0, wall, 12.0);
    rect(30.0 - wall, 0.0, 30.0, 12.0);
    // Corridor walls with a door per room; no wall along the stair well at the east end.
    for (y0, y1) in [(5.0 - wall, 5.0), (7.5, 7.5 + wall)] {
        let mut x = 0.0;
        for room in 0..5 {
            let door = room as f64 * 6.0 + 3.0;
            rect(x, y0, door - 0.5, y1);
            x = door + 0.5;
        }
        rect(x, y0, 27.0, y1);
    }
    // Walls between rooms.
    for k in 1..5 {
        let x = k as f64 * 6.0;
        rect(x - wall / 2.0, 0.0, x + wall / 2.0, 5.0);
        rect(x - wall / 2.0, 7.5, x + wall / 2.0, 12.0);
    }
    // The stair well at the east end: closed on the north and south.
    rect(27.0, 5.0 - wall, 30.0, 5.0);
    rect(27.0, 7.5, 30.0, 7.5 + wall);
    map
}

/// Steps of a stair going up: step `k` is a block from the stair's start line to its top,
/// `(k + 1) * rise` high, beginning `k * run` along; a landing of 1 m follows.
fn stair_up_steps(stair: &StairConfig) -> Vec<SolidBox> {
    let yaw = stair.yaw_deg.to_radians();
    let (sin, cos) = yaw.sin_cos();
    let total_run = stair.steps as f64 * stair.run_m + 1.0;
    (0..stair.steps)
        .map(|k| {
            let begin = k as f64 * stair.run_m;
            let along = (begin + total_run) / 2.0;
            let height = (k + 1) as f64 * stair.rise_m;
            SolidBox {
                center: Point3::new(
                    stair.start_m[0] + cos * along,
                    stair.start_m[1] + sin * along,
                    height / 2.0,
                ),
                half_extents: Vector3::new(
                    (total_run - begin) / 2.0,
                    stair.width_m / 2.0,
                    height / 2.0,
                ),
                yaw_rad: yaw,
            }
        })
        .collect()
}

/// A stair going down: a hole in the floor the width of the stair and as long as its steps
/// plus a 1 m landing, with step `k`'s tread at `-(k + 1) * rise` from `k * run` to `(k + 1) * run`.
fn stair_down(stair: &StairConfig) -> (Pit, Vec<SolidBox>) {
    let yaw = stair.yaw_deg.to_radians();
    let (sin, cos) = yaw.sin_cos();
    let length = stair.steps as f64 * stair.run_m + 1.0;
    let depth = stair.steps as f64 * stair.rise_m + 0.05;
    let at = |along: f64| {
        (
            stair.start_m[0] + cos * along,
            stair.start_m[1] + sin * along,
        )
    };
    let (cx, cy) = at(length / 2.0);
    let pit = Pit {
        volume: SolidBox {
            center: Point3::new(cx, cy, -depth / 2.0),
            half_extents: Vector3::new(length / 2.0, stair.width_m / 2.0, depth / 2.0),
            yaw_rad: yaw,
        },
    };
    let steps = (0..stair.steps)
        .map(|k| {
            // Each tread is one run deep, the last one runs on as the landing.
            let begin = k as f64 * stair.run_m;
            let end = if k + 1 == stair.steps {
                length
            } else {
                begin + stair.run_m
            };
            let top = -((k + 1) as f64) * stair.rise_m;
            let (x, y) = at((begin + end) / 2.0);
            SolidBox {
                center: Point3::new(x, y, (top - depth) / 2.0),
                half_extents: Vector3::new(
                    (end - begin) / 2.0,
                    stair.width_m / 2.0,
                    (top + depth) / 2.0,
                ),
                yaw_rad: yaw,
            }
        })
        .collect();
    (pit, steps)
}

impl World {
    /// Adds a stair going up (its steps as boxes).
    pub fn add_stair_up(&mut self, stair: &StairConfig) {
        self.boxes.extend(stair_up_steps(stair));
    }

    /// Adds a stair going down (a pit with its steps inside).
    pub fn add_stair_down(&mut self, stair: &StairConfig) {
        let (pit, steps) = stair_down(stair);
        self.pits.push(pit);
        self.boxes.extend(steps);
    }

    /// A square of open floor `size_m` wide centred on the origin, with nothing on it: the
    /// known geometry of tests.
    pub fn open_floor(size_m: f64, ceiling_m: f64) -> Self {
        let cells = (size_m / 0.05).round() as usize;
        let map = OccupancyMap::new_free(cells, cells, 0.05, -size_m / 2.0, -size_m / 2.0);
        Self {
            walls: WallGrid::from_map(&map),
            map,
            ceiling_m,
            boxes: Vec::new(),
            spheres: Vec::new(),
            pits: Vec::new(),
            people: Vec::new(),
            routes: vec![vec![[0.0, 0.0], [1.0, 0.0]]],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ray(o: [f64; 3], d: [f64; 3]) -> Ray {
        Ray::towards(o, d)
    }

    #[test]
    fn the_office_has_walls_where_drawn() {
        let world = World::from_config(&WorldConfig::office()).unwrap();
        assert!(world.walls.is_wall(10.0, 4.97));
        assert!(!world.walls.is_wall(9.0, 4.97), "door of room 2");
        assert!(!world.walls.is_wall(10.0, 6.25), "corridor");
        assert!(!world.has_floor(28.0, 6.25), "stair well");
        assert!(world.has_floor(20.0, 6.25));
    }

    #[test]
    fn a_ray_down_the_corridor_meets_the_box_face() {
        let world = World::from_config(&WorldConfig::office()).unwrap();
        let scene = world.scene(0.0, Vec::new());
        // Box 1 spans x 8.7..9.3, y 5.15..5.55, z 0..0.5.
        let hit = scene
            .cast(&ray([5.0, 5.35, 0.25], [1.0, 0.0, 0.0]), 30.0, None)
            .unwrap();
        assert_eq!(hit.surface, Surface::Box(0));
        assert!((hit.range_m - 3.7).abs() < 1e-9);
    }

    #[test]
    fn a_ray_into_the_stair_well_lands_on_a_tread() {
        let world = World::from_config(&WorldConfig::office()).unwrap();
        let scene = world.scene(0.0, Vec::new());
        // Straight down at 0.1 m past the start of step 2 (x 28.06..): tread at -0.51 m.
        let hit = scene
            .cast(
                &ray([27.5 + 0.56 + 0.1, 6.25, 1.0], [0.0, 0.0, -1.0]),
                30.0,
                None,
            )
            .unwrap();
        assert!((hit.range_m - 1.51).abs() < 1e-6, "{hit:?}");
        assert!(matches!(hit.surface, Surface::Box(_)));
    }

    #[test]
    fn people_walk_back_and_forth() {
        let person = Person {
            path_m: vec![[0.0, 0.0], [10.0, 0.0]],
            speed_mps: 1.0,
            start_m: 0.0,
        };
        assert!((person.state_at(4.0).0[0] - 4.0).abs() < 1e-9);
        assert!((person.state_at(14.0).0[0] - 6.0).abs() < 1e-9);
        assert!((person.state_at(14.0).1 - std::f64::consts::PI).abs() < 1e-9);
        // Starting 3 m along the walk: 3 s ahead of the first.
        let ahead = Person {
            start_m: 3.0,
            ..person.clone()
        };
        assert!((ahead.state_at(1.0).0[0] - person.state_at(4.0).0[0]).abs() < 1e-9);
        assert!((ahead.state_at(11.0).0[0] - person.state_at(14.0).0[0]).abs() < 1e-9);
    }

    #[test]
    fn a_bad_world_file_names_the_field() {
        let error = WorldConfig::from_toml("ceiling_m = 2.6\nroutes = []\n")
            .unwrap()
            .validate()
            .unwrap_err();
        assert!(error.to_string().contains("world.routes"), "{error}");
        let error = WorldConfig::from_toml("ceilling_m = 2.6\nroutes = []\n").unwrap_err();
        assert!(error.to_string().contains("ceilling_m"), "{error}");
    }
}
