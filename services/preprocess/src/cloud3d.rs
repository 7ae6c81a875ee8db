//! The 3D pipeline (DESIGN.md section 2): a multi-beam LiDAR's frame into labelled points in the
//! robot's base frame.
//!
//! 1. Mount alignment: `p = R_mount p_sensor + t` (`upside_down` adds half a turn about x), then
//!    optional levelling by the IMU's gravity vector (the rotation taking the measured up onto +z).
//! 2. Non-finite points are counted and dropped; range limits from the sensor.
//! 3. Mirrors: returns that came through a configured mirror are reflected back across its plane
//!    to their true positions (`crate::mirror`), before anything else looks at where they are.
//! 4. Robot-body removal: other points within `body_radius_m` of the sensor are labelled `Body`.
//! 5. Voxel grid: one point per occupied voxel, the centroid of its points (voxels found by
//!    sorting packed 64-bit keys, which is cache-friendly and leaves them in a fixed order).
//! 6. Outliers: a voxel with fewer than `min_neighbours` occupied voxels among its 26 neighbours
//!    is dropped (radius outlier removal at voxel resolution, O(n)).
//! 7. Ground: the plane is fitted per zone, not once for the frame, so that slopes and uneven
//!    floors are followed: zones are rings of range x sectors of azimuth around the sensor (the
//!    concentric zone model of Patchwork, Lim et al. 2021). In each zone the lowest points seed a
//!    least-squares plane (PCA), refined twice on the points within `ground_band_m` of it; a zone's
//!    plane counts as ground if its normal is within `max_slope_deg` of vertical, it lies within
//!    `max_ground_offset_m` plus what that slope allows at its distance of the mount's floor height,
//!    and it is not the ceiling. Points within the band of their zone's
//!    plane are ground, above it obstacles (ceiling above `ceiling_m`), below it holes.
//!
//! Buffers (voxel map, zone bins, outputs) are reused: no allocation per frame in steady state once
//! they have grown to the largest frame.

use lidarfleet_proto::sensors::{Point, PointLabel};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::Deserialize;

use crate::mirror::{Mirror, MirrorConfig};
use crate::ConfigError;

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Cloud3dConfig {
    /// The sensor's origin in the base frame and its orientation (roll, pitch down, yaw).
    pub x_m: f64,
    pub y_m: f64,
    pub z_m: f64,
    pub roll_deg: f64,
    pub pitch_down_deg: f64,
    pub yaw_deg: f64,
    /// Mounted upside down (its z axis pointing at the floor).
    pub upside_down: bool,
    pub min_range_m: f64,
    pub max_range_m: f64,
    /// Points closer than this to the sensor are the robot's own body.
    pub body_radius_m: f64,
    pub voxel_m: f64,
    /// Occupied neighbours (of 26) a voxel needs to be kept; 0 keeps all.
    pub min_neighbours: u32,
    pub ground_band_m: f64,
    pub ceiling_m: f64,
    pub max_slope_deg: f64,
    pub max_ground_offset_m: f64,
    /// Flat mirrors in front of some of the sensor's rays (`[[mirrors]]` tables; see
    /// `lidarfleet mirror-design` for how to make them).
    pub mirrors: Vec<MirrorConfig>,
}

impl Default for Cloud3dConfig {
    fn default() -> Self {
        Self {
            x_m: 0.0,
            y_m: 0.0,
            z_m: 0.5,
            roll_deg: 0.0,
            pitch_down_deg: 0.0,
            yaw_deg: 0.0,
            upside_down: false,
            min_range_m: 0.1,
            max_range_m: 100.0,
            body_radius_m: 1.0,
            voxel_m: 0.1,
            min_neighbours: 1,
            ground_band_m: 0.08,
            ceiling_m: 2.43,
            max_slope_deg: 20.0,
            max_ground_offset_m: 0.4,
            mirrors: Vec::new(),
        }
    }
}

impl Cloud3dConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |field, reason: String| Err(ConfigError { field, reason });
        if !(self.z_m.is_finite() && self.x_m.is_finite() && self.y_m.is_finite()) {
            return bad("z_m", "the mount position must be finite".into());
        }
        for (field, angle) in [
            ("roll_deg", self.roll_deg),
            ("pitch_down_deg", self.pitch_down_deg),
        ] {
            if angle.is_nan() || angle.abs() > 90.0 {
                return bad(
                    field,
                    format!(
                        "{angle} is not within +-90 deg (use upside_down for a flipped sensor)"
                    ),
                );
            }
        }
        if !(self.min_range_m >= 0.0 && self.max_range_m > self.min_range_m) {
            return bad(
                "max_range_m",
                format!(
                    "need 0 <= min_range_m < max_range_m, got {} and {}",
                    self.min_range_m, self.max_range_m
                ),
            );
        }
        if !(self.voxel_m > 0.005 && self.voxel_m.is_finite()) {
            return bad("voxel_m", format!("{} must be above 5 mm", self.voxel_m));
        }
        if !(self.body_radius_m >= 0.0
            && self.ground_band_m > 0.0
            && self.ceiling_m > self.ground_band_m)
        {
            return bad(
                "ground_band_m",
                "need body_radius_m >= 0, ground_band_m > 0, ceiling_m above it".into(),
            );
        }
        if !(self.max_slope_deg > 0.0 && self.max_slope_deg < 90.0) {
            return bad(
                "max_slope_deg",
                format!("{} is not in (0, 90)", self.max_slope_deg),
            );
        }
        if self.min_neighbours > 26 {
            return bad(
                "min_neighbours",
                format!(
                    "{} is more than the 26 neighbours a voxel has",
                    self.min_neighbours
                ),
            );
        }
        Ok(())
    }
}

/// One frame, processed.
#[derive(Debug, Default, Clone)]
pub struct Cloud3dOutput {
    /// Voxel centroids labelled ground, obstacle, hole or ceiling, and the body points.
    pub labelled: Vec<Point>,
    pub dropped_non_finite: usize,
    pub dropped_range: usize,
    pub dropped_outliers: usize,
    pub body: usize,
    /// Returns that came through a mirror and were reflected to their true positions.
    pub reflected: usize,
}

const RINGS_M: [f64; 5] = [0.0, 4.0, 10.0, 25.0, 1e9];
const SECTORS: [usize; 4] = [8, 16, 32, 32];

/// A point in the base frame with its voxel's packed key, for voxelising by sorting.
#[derive(Debug, Clone, Copy)]
struct Keyed {
    key: u64,
    position: [f32; 3],
    intensity: f32,
    ring: u16,
}

const KEY_OFFSET: i64 = 1 << 20;
const KEY_MASK: u64 = (1 << 21) - 1;

/// A voxel index as one integer whose order is the order of (x, y, z).
fn pack((x, y, z): (i32, i32, i32)) -> u64 {
    let field = |v: i32| (i64::from(v).clamp(-KEY_OFFSET, KEY_OFFSET - 1) + KEY_OFFSET) as u64;
    (field(x) << 42) | (field(y) << 21) | field(z)
}

fn unpack(key: u64) -> (i32, i32, i32) {
    let field = |shift: u32| (((key >> shift) & KEY_MASK) as i64 - KEY_OFFSET) as i32;
    (field(42), field(21), field(0))
}

/// Whether at least `needed` of the 26 voxels around `voxel` are occupied.
fn has_neighbours(occupied: &VoxelSet, (x, y, z): (i32, i32, i32), needed: u32) -> bool {
    let mut found = 0;
    for dx in -1..=1 {
        for dy in -1..=1 {
            for dz in -1..=1 {
                if (dx, dy, dz) != (0, 0, 0) && occupied.contains(&pack((x + dx, y + dy, z + dz))) {
                    found += 1;
                    if found >= needed {
                        return true;
                    }
                }
            }
        }
    }
    false
}

/// A fast hash for integer voxel keys (multiply-rotate, as rustc's FxHash): the default SipHash
/// protects against adversarial keys, which voxel indices are not, at several times the cost.
#[derive(Debug, Default, Clone, Copy)]
struct VoxelHasher(u64);

impl std::hash::Hasher for VoxelHasher {
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.write_u64(u64::from(*b));
        }
    }
    fn write_i32(&mut self, value: i32) {
        self.write_u64(u64::from(value as u32));
    }
    fn write_u64(&mut self, value: u64) {
        self.0 = (self.0.rotate_left(5) ^ value).wrapping_mul(0x517c_c1b7_2722_0a95);
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

type VoxelSet = std::collections::HashSet<u64, std::hash::BuildHasherDefault<VoxelHasher>>;

/// One occupied voxel's centroid and what is kept of its points.
#[derive(Debug, Clone, Copy)]
struct Centroid {
    position: [f64; 3],
    intensity: f32,
    ring: u16,
    voxel: (i32, i32, i32),
}

/// The pipeline.
#[derive(Debug, Clone)]
pub struct Cloud3d {
    config: Cloud3dConfig,
    mirrors: Vec<Mirror>,
    mount: UnitQuaternion<f64>,
    origin: Vector3<f64>,
    keyed: Vec<Keyed>,
    occupied: VoxelSet,
    centroids: Vec<Centroid>,
    zones: Vec<Vec<usize>>,
    /// Labels of `centroids`, in the same order.
    labels: Vec<PointLabel>,
    scratch: FitScratch,
    /// The last frame's sensor-to-base transform.
    last_transform: (UnitQuaternion<f64>, Vector3<f64>),
    output: Cloud3dOutput,
}

impl Cloud3d {
    pub fn new(config: Cloud3dConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        let mirrors = config
            .mirrors
            .iter()
            .map(Mirror::new)
            .collect::<Result<Vec<_>, _>>()?;
        let mut rotation = Rotation3::from_euler_angles(
            config.roll_deg.to_radians(),
            config.pitch_down_deg.to_radians(),
            config.yaw_deg.to_radians(),
        );
        if config.upside_down {
            // Half a turn about x, exactly (an axis-angle leaves 1e-16 residues that move points
            // across voxel boundaries).
            rotation *= Rotation3::from_matrix_unchecked(Matrix3::new(
                1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0,
            ));
        }
        let zones = SECTORS.iter().sum::<usize>();
        let origin = Vector3::new(config.x_m, config.y_m, config.z_m);
        Ok(Self {
            config,
            mirrors,
            mount: UnitQuaternion::from_rotation_matrix(&rotation),
            origin,
            keyed: Vec::new(),
            occupied: VoxelSet::default(),
            centroids: Vec::new(),
            zones: vec![Vec::new(); zones],
            labels: Vec::new(),
            scratch: FitScratch::default(),
            last_transform: (UnitQuaternion::identity(), Vector3::zeros()),
            output: Cloud3dOutput::default(),
        })
    }

    /// Processes a frame in the sensor frame; `gravity_up` is the accelerometer's specific force
    /// (any length), if the robot is to be levelled by it.
    pub fn process(
        &mut self,
        points: impl IntoIterator<Item = Point>,
        gravity_up: Option<[f64; 3]>,
    ) -> &Cloud3dOutput {
        let c = &self.config;
        let level = gravity_up
            .map(Vector3::from)
            .filter(|g| g.iter().all(|v| v.is_finite()) && g.norm() > 1e-6)
            .and_then(|g| UnitQuaternion::rotation_between(&g, &Vector3::z()))
            .unwrap_or_else(UnitQuaternion::identity);
        let to_base = level * self.mount;
        let origin = level * self.origin;
        self.last_transform = (to_base, origin);
        let out = &mut self.output;
        out.labelled.clear();
        (
            out.dropped_non_finite,
            out.dropped_range,
            out.dropped_outliers,
            out.body,
            out.reflected,
        ) = (0, 0, 0, 0, 0);
        self.keyed.clear();
        let inverse_voxel = 1.0 / c.voxel_m;
        let rotation = to_base.to_rotation_matrix();
        let (min_range_squared, max_range_squared) = (c.min_range_m.powi(2), c.max_range_m.powi(2));
        let body_squared = c.body_radius_m.powi(2);
        for p in points {
            let local = Vector3::new(f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m));
            if !local.iter().all(|v| v.is_finite()) {
                out.dropped_non_finite += 1;
                continue;
            }
            let range_squared = local.norm_squared();
            if range_squared < min_range_squared || range_squared > max_range_squared {
                out.dropped_range += 1;
                continue;
            }
            let (local, reflected) = if self.mirrors.is_empty() {
                (local, false)
            } else {
                crate::mirror::unfold(&self.mirrors, p.ring, local)
            };
            out.reflected += usize::from(reflected);
            let b = rotation * local + origin;
            if !reflected && range_squared < body_squared {
                out.body += 1;
                out.labelled.push(Point {
                    x_m: b.x as f32,
                    y_m: b.y as f32,
                    z_m: b.z as f32,
                    intensity: p.intensity,
                    ring: p.ring,
                    label: PointLabel::Body,
                });
                continue;
            }
            let voxel = (
                (b.x * inverse_voxel).floor() as i32,
                (b.y * inverse_voxel).floor() as i32,
                (b.z * inverse_voxel).floor() as i32,
            );
            self.keyed.push(Keyed {
                key: pack(voxel),
                position: [b.x as f32, b.y as f32, b.z as f32],
                intensity: p.intensity,
                ring: p.ring,
            });
        }
        // Voxels by sorting packed keys: cache-friendly, and the centroids come out in key order.
        self.keyed.sort_unstable_by_key(|k| k.key);
        if c.min_neighbours > 0 {
            self.occupied.clear();
            self.occupied.extend(self.keyed.iter().map(|k| k.key));
        }
        self.centroids.clear();
        let mut start = 0;
        while start < self.keyed.len() {
            let key = self.keyed[start].key;
            let end = start
                + self.keyed[start..]
                    .iter()
                    .position(|k| k.key != key)
                    .unwrap_or(self.keyed.len() - start);
            let voxel = unpack(key);
            if c.min_neighbours > 0 && !has_neighbours(&self.occupied, voxel, c.min_neighbours) {
                out.dropped_outliers += 1;
                start = end;
                continue;
            }
            let (mut sum, mut intensity) = ([0.0f64; 3], f32::MIN);
            for k in &self.keyed[start..end] {
                for (total, coordinate) in sum.iter_mut().zip(k.position) {
                    *total += f64::from(coordinate);
                }
                intensity = intensity.max(k.intensity);
            }
            let n = (end - start) as f64;
            self.centroids.push(Centroid {
                position: [sum[0] / n, sum[1] / n, sum[2] / n],
                intensity,
                ring: self.keyed[end - 1].ring,
                voxel,
            });
            start = end;
        }
        // Zones around the sensor, in the levelled base frame.
        for zone in &mut self.zones {
            zone.clear();
        }
        for (index, Centroid { position: p, .. }) in self.centroids.iter().enumerate() {
            let (dx, dy) = (p[0] - origin.x, p[1] - origin.y);
            let distance = dx.hypot(dy);
            let ring = RINGS_M
                .windows(2)
                .position(|w| distance >= w[0] && distance < w[1])
                .unwrap_or(SECTORS.len() - 1);
            let sectors = SECTORS[ring];
            let azimuth = dy.atan2(dx).rem_euclid(std::f64::consts::TAU);
            let sector = ((azimuth / std::f64::consts::TAU) * sectors as f64) as usize % sectors;
            let zone = SECTORS[..ring].iter().sum::<usize>() + sector;
            self.zones[zone].push(index);
        }
        let floor_z = origin.z - c.z_m; // the base frame's floor, levelled
        let min_normal_z = c.max_slope_deg.to_radians().cos();
        let max_rise = c.max_slope_deg.to_radians().tan();
        let labels = &mut self.labels;
        labels.clear();
        labels.resize(self.centroids.len(), PointLabel::Obstacle);
        for zone in &self.zones {
            if zone.is_empty() {
                continue;
            }
            let plane = fit_ground(
                &self.centroids,
                zone,
                c.ground_band_m,
                floor_z,
                &mut self.scratch,
            );
            for &i in zone {
                let p = self.centroids[i].position;
                // A zone's plane is ground if it is upright enough, no higher or lower than the
                // steepest allowed slope could take the floor this far out, and not the ceiling.
                let distance = (p[0] - origin.x).hypot(p[1] - origin.y);
                let height = match plane {
                    Some((normal, d))
                        if normal.z >= min_normal_z && {
                            let plane_z = -(d + normal.x * p[0] + normal.y * p[1]) / normal.z;
                            (plane_z - floor_z).abs() <= c.max_ground_offset_m + max_rise * distance
                                && plane_z < c.ceiling_m - 1.0
                        } =>
                    {
                        normal.x * p[0] + normal.y * p[1] + normal.z * p[2] + d
                    }
                    // No acceptable plane here: heights from the floor the mount implies.
                    _ => p[2] - floor_z,
                };
                labels[i] = if p[2] > c.ceiling_m {
                    PointLabel::Ceiling
                } else if height.abs() <= c.ground_band_m {
                    PointLabel::Ground
                } else if height > 0.0 {
                    PointLabel::Obstacle
                } else {
                    PointLabel::Hole
                };
            }
        }
        for (centroid, &label) in self.centroids.iter().zip(labels.iter()) {
            let p = centroid.position;
            out.labelled.push(Point {
                x_m: p[0] as f32,
                y_m: p[1] as f32,
                z_m: p[2] as f32,
                intensity: centroid.intensity,
                ring: centroid.ring,
                label,
            });
        }
        &self.output
    }
}

impl Cloud3d {
    /// The label the last frame gave to the voxel of `point` (sensor frame): what a per-point
    /// comparison with another segmentation needs. `None` for points that were dropped (range,
    /// body, outliers).
    pub fn label_of(&self, point: &Point) -> Option<PointLabel> {
        let (to_base, origin) = self.last_transform;
        let b = to_base
            * Vector3::new(
                f64::from(point.x_m),
                f64::from(point.y_m),
                f64::from(point.z_m),
            )
            + origin;
        let inverse = 1.0 / self.config.voxel_m;
        let key = (
            (b.x * inverse).floor() as i32,
            (b.y * inverse).floor() as i32,
            (b.z * inverse).floor() as i32,
        );
        let index = self
            .centroids
            .binary_search_by_key(&key, |c| c.voxel)
            .ok()?;
        self.labels.get(index).copied()
    }
}

/// The plane `n . p + d = 0` (n upward, unit) through a zone's ground: seeded by its lowest
/// points, refined on those within `band` of it. `None` when too few points.
/// Reused between zones and frames, so that fitting allocates nothing in steady state.
#[derive(Debug, Default, Clone)]
struct FitScratch {
    heights: Vec<f64>,
    members: Vec<usize>,
}

fn fit_ground(
    points: &[Centroid],
    zone: &[usize],
    band: f64,
    floor_z: f64,
    scratch: &mut FitScratch,
) -> Option<(Vector3<f64>, f64)> {
    let FitScratch { heights, members } = scratch;
    heights.clear();
    heights.extend(zone.iter().map(|&i| points[i].position[2]));
    // Unstable: the stable sort allocates a scratch buffer.
    heights.sort_unstable_by(f64::total_cmp);
    let seeds = (heights.len() / 5).max(3).min(heights.len());
    let lowest_mean = heights[..seeds].iter().sum::<f64>() / seeds as f64;
    // Seeds: points near the lowest ones (and not below the floor by much, which are holes).
    let seed_ceiling = lowest_mean.max(floor_z - band) + 2.0 * band;
    members.clear();
    members.extend(
        zone.iter()
            .copied()
            .filter(|&i| points[i].position[2] <= seed_ceiling),
    );
    let mut plane = None;
    for _ in 0..3 {
        if members.len() < 3 {
            return plane;
        }
        let n = members.len() as f64;
        let mean = members.iter().fold(Vector3::zeros(), |acc, &i| {
            acc + Vector3::from(points[i].position)
        }) / n;
        let covariance = members.iter().fold(Matrix3::zeros(), |acc, &i| {
            let d = Vector3::from(points[i].position) - mean;
            acc + d * d.transpose()
        }) / n;
        let eigen = covariance.symmetric_eigen();
        let smallest = eigen.eigenvalues.imin();
        let mut normal: Vector3<f64> = eigen.eigenvectors.column(smallest).into_owned();
        if normal.z < 0.0 {
            normal = -normal;
        }
        let d = -normal.dot(&mean);
        plane = Some((normal, d));
        members.clear();
        members.extend(
            zone.iter()
                .copied()
                .filter(|&i| (normal.dot(&Vector3::from(points[i].position)) + d).abs() <= band),
        );
    }
    plane
}

#[cfg(test)]
mod tests {
    use lidarfleet_proto::localisation::Pose2;
    use lidarfleet_sim::raycast::SolidBox;
    use lidarfleet_sim::sensors::Lidar3dConfig;
    use lidarfleet_sim::world::World;
    use nalgebra::Point3;
    use rand::SeedableRng;

    use super::*;

    fn frame(world: &World, sigma: f64) -> Vec<Point> {
        let lidar = Lidar3dConfig {
            range_sigma_m: sigma,
            ..Lidar3dConfig::default()
        };
        let mut points = Vec::new();
        lidar.scan_into(
            &world.scene(0.0, Vec::new()),
            &Pose2 {
                x_m: 0.0,
                y_m: 0.0,
                yaw_rad: 0.0,
            },
            0,
            &mut rand_chacha::ChaCha8Rng::seed_from_u64(5),
            |p| points.push(p),
        );
        points
    }

    fn office_with_box() -> World {
        let mut world = World::open_floor(40.0, 2.6);
        world.boxes.push(SolidBox {
            center: Point3::new(3.0, 1.0, 0.3),
            half_extents: Vector3::new(0.3, 0.3, 0.3),
            yaw_rad: 0.0,
        });
        world
    }

    #[test]
    fn floor_is_ground_and_a_box_is_an_obstacle_where_it_stands() {
        let mut pipeline = Cloud3d::new(Cloud3dConfig::default()).unwrap();
        let out = pipeline
            .process(frame(&office_with_box(), 0.03), None)
            .clone();
        let ground: Vec<_> = out
            .labelled
            .iter()
            .filter(|p| p.label == PointLabel::Ground)
            .collect();
        let obstacles: Vec<_> = out
            .labelled
            .iter()
            .filter(|p| p.label == PointLabel::Obstacle)
            .collect();
        assert!(ground.len() > 1000, "{} ground voxels", ground.len());
        // Within the band of a fitted plane, itself within a few cm of the true floor.
        assert!(
            ground.iter().all(|p| p.z_m.abs() < 0.12),
            "ground lies on the floor"
        );
        assert!(!obstacles.is_empty());
        for p in &obstacles {
            assert!(
                p.x_m > 2.6 && p.x_m < 3.35 && p.y_m > 0.6 && p.y_m < 1.35 && p.z_m > 0.05,
                "obstacle away from the box: {p:?}"
            );
        }
        // The ceiling is labelled ceiling, nothing is a hole on a flat floor.
        assert!(out
            .labelled
            .iter()
            .filter(|p| p.label == PointLabel::Ceiling)
            .all(|p| p.z_m > 2.43));
        assert!(!out.labelled.iter().any(|p| p.label == PointLabel::Hole));
    }

    #[test]
    fn an_upside_down_sensor_gives_the_same_cloud() {
        let points = frame(&office_with_box(), 0.0);
        let flipped: Vec<Point> = points
            .iter()
            .map(|p| Point {
                y_m: -p.y_m,
                z_m: -p.z_m,
                ..*p
            })
            .collect();
        let mut upright = Cloud3d::new(Cloud3dConfig::default()).unwrap();
        let mut flipped_pipeline = Cloud3d::new(Cloud3dConfig {
            upside_down: true,
            ..Cloud3dConfig::default()
        })
        .unwrap();
        let a = upright.process(points, None).labelled.clone();
        let b = flipped_pipeline.process(flipped, None).labelled.clone();
        assert_eq!(a.len(), b.len());
        for (p, q) in a.iter().zip(&b) {
            assert!(
                (p.x_m - q.x_m).abs() < 1e-4
                    && (p.y_m - q.y_m).abs() < 1e-4
                    && (p.z_m - q.z_m).abs() < 1e-4
                    && p.label == q.label
            );
        }
    }

    #[test]
    fn a_slope_is_ground_zone_by_zone_and_a_step_on_it_is_not() {
        // A ramp rising 1 in 8 (7 deg) from 3 m to 11 m ahead of the robot, then a landing 1 m up,
        // sampled on a grid, with a 15 cm kerb on the landing at 12 m.
        let mut points = Vec::new();
        for i in 0..400 {
            for j in -40..=40 {
                let (x, y) = (1.0 + f64::from(i) * 0.05, f64::from(j) * 0.1);
                let ground = ((x - 3.0) / 8.0).clamp(0.0, 1.0);
                let kerb = if (12.0..12.3).contains(&x) && y.abs() < 1.0 {
                    0.15
                } else {
                    0.0
                };
                let z = ground + kerb - 0.5; // sensor frame: the sensor is 0.5 m up
                points.push(Point {
                    x_m: x as f32,
                    y_m: y as f32,
                    z_m: z as f32,
                    intensity: 1.0,
                    ring: 0,
                    label: PointLabel::Unlabelled,
                });
            }
        }
        let mut pipeline = Cloud3d::new(Cloud3dConfig {
            body_radius_m: 0.5,
            ..Cloud3dConfig::default()
        })
        .unwrap();
        let out = pipeline.process(points, None);
        let ramp_obstacles = out
            .labelled
            .iter()
            .filter(|p| p.label == PointLabel::Obstacle && !(11.9..12.4).contains(&p.x_m))
            .count();
        let ramp_ground = out
            .labelled
            .iter()
            .filter(|p| p.label == PointLabel::Ground)
            .count();
        assert!(ramp_ground > 1000);
        assert!(
            ramp_obstacles * 50 < ramp_ground,
            "{ramp_obstacles} ramp voxels called obstacles, {ramp_ground} ground"
        );
        let kerb = out
            .labelled
            .iter()
            .filter(|p| (12.0..12.3).contains(&p.x_m) && p.y_m.abs() < 0.9)
            .collect::<Vec<_>>();
        assert!(
            !kerb.is_empty()
                && kerb
                    .iter()
                    .filter(|p| p.label == PointLabel::Obstacle)
                    .count()
                    * 2
                    > kerb.len(),
            "the kerb stands out"
        );
    }

    #[test]
    fn body_points_bad_points_and_lonely_voxels_are_handled() {
        let mut points = frame(&office_with_box(), 0.0);
        points.push(Point {
            x_m: 0.3,
            y_m: 0.0,
            z_m: -0.2,
            intensity: 0.0,
            ring: 0,
            label: PointLabel::Unlabelled,
        });
        points.push(Point {
            x_m: f32::NAN,
            y_m: 0.0,
            z_m: 0.0,
            intensity: 0.0,
            ring: 0,
            label: PointLabel::Unlabelled,
        });
        points.push(Point {
            x_m: 9.0,
            y_m: -9.0,
            z_m: 1.5,
            intensity: 0.0,
            ring: 0,
            label: PointLabel::Unlabelled,
        });
        let mut pipeline = Cloud3d::new(Cloud3dConfig::default()).unwrap();
        let out = pipeline.process(points, None);
        assert_eq!(out.dropped_non_finite, 1);
        assert!(out.body >= 1);
        assert!(
            out.dropped_outliers >= 1,
            "the lone point in mid-air is an outlier"
        );
        assert!(!out
            .labelled
            .iter()
            .any(|p| (p.x_m - 9.0).abs() < 0.1 && (p.y_m + 9.0).abs() < 0.1));
    }

    #[test]
    fn levelling_by_gravity_undoes_a_tilted_robot() {
        let points = frame(&office_with_box(), 0.0);
        // The same frame seen from a robot pitched 5 deg nose-up: the sensor frame turns.
        let pitch = Rotation3::from_euler_angles(0.0, -5f64.to_radians(), 0.0);
        let tilted: Vec<Point> = points
            .iter()
            .map(|p| {
                let v = pitch.inverse()
                    * Vector3::new(f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m));
                Point {
                    x_m: v.x as f32,
                    y_m: v.y as f32,
                    z_m: v.z as f32,
                    ..*p
                }
            })
            .collect();
        let up = pitch.inverse() * Vector3::z();
        let mut pipeline = Cloud3d::new(Cloud3dConfig::default()).unwrap();
        let out = pipeline.process(tilted, Some(up.into()));
        let ground: Vec<_> = out
            .labelled
            .iter()
            .filter(|p| p.label == PointLabel::Ground)
            .collect();
        assert!(ground.len() > 1000);
        assert!(ground.iter().all(|p| p.z_m.abs() < 0.12));
    }

    #[test]
    fn impossible_configurations_name_their_field() {
        let bad = |c: Cloud3dConfig| Cloud3d::new(c).unwrap_err().field;
        assert_eq!(
            bad(Cloud3dConfig {
                voxel_m: 0.0,
                ..Default::default()
            }),
            "voxel_m"
        );
        assert_eq!(
            bad(Cloud3dConfig {
                pitch_down_deg: 120.0,
                ..Default::default()
            }),
            "pitch_down_deg"
        );
        assert_eq!(
            bad(Cloud3dConfig {
                min_neighbours: 27,
                ..Default::default()
            }),
            "min_neighbours"
        );
    }
}
