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
//!    sorting packed 64-bit keys, which is cache-friendly and leaves them in a fixed order;
//!    consecutive points of one voxel are summed as they come, so that what is sorted is runs,
//!    about half as many as the points of a spinning sensor's frame).
//! 6. Outliers: a voxel with fewer than `min_neighbours` occupied voxels among its 26 neighbours
//!    is dropped (radius outlier removal at voxel resolution; neighbours by binary search in the
//!    sorted voxels, O(n log n)).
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
/// The first zone of each ring.
const SECTOR_OFFSETS: [usize; 4] = [0, 8, 24, 56];

/// A run of consecutive points of one voxel in the base frame (often several: a spinning
/// sensor's neighbouring returns of one beam share a voxel, so KITTI's 124,668 points make 66,159
/// runs and 60,214 voxels at 0.1 m), with the voxel's packed key, for voxelising by sorting.
#[derive(Debug, Clone, Copy, Default)]
struct Keyed {
    key: u64,
    /// The mean of the run's points.
    position: [f32; 3],
    intensity: f32,
    /// The run's last point's ring.
    ring: u16,
    points: u16,
}

/// The run of points being gathered into the last `Keyed`: their sum in full precision.
#[derive(Debug, Clone, Copy)]
struct Run {
    sum: [f64; 3],
    points: u16,
}

impl Run {
    /// Writes the run's mean into its `Keyed`.
    #[inline]
    fn close(&self, keyed: &mut [Keyed]) {
        if let Some(last) = keyed.last_mut() {
            let n = f64::from(self.points);
            last.position = self.sum.map(|s| (s / n) as f32);
            last.points = self.points;
        }
    }
}

const KEY_OFFSET: i64 = 1 << 20;
const KEY_MASK: u64 = (1 << 21) - 1;

/// The voxel holding `p`: floor of each coordinate over the voxel size. (Floor by truncation and
/// a correction: `f64::floor` is a libm call on baseline x86-64, three per point.)
fn voxel_of(p: &Vector3<f64>, inverse_voxel: f64) -> (i32, i32, i32) {
    let floor = |v: f64| {
        let scaled = v * inverse_voxel;
        let truncated = scaled as i32;
        truncated - i32::from(f64::from(truncated) > scaled)
    };
    (floor(p.x), floor(p.y), floor(p.z))
}

/// A voxel index as one integer whose order is the order of (x, y, z).
#[inline]
fn pack((x, y, z): (i32, i32, i32)) -> u64 {
    let field = |v: i32| (i64::from(v).clamp(-KEY_OFFSET, KEY_OFFSET - 1) + KEY_OFFSET) as u64;
    (field(x) << 42) | (field(y) << 21) | field(z)
}

fn unpack(key: u64) -> (i32, i32, i32) {
    let field = |shift: u32| (((key >> shift) & KEY_MASK) as i64 - KEY_OFFSET) as i32;
    (field(42), field(21), field(0))
}

/// The voxels of one frame as keys of as few bits as its extent needs: each axis relative to the
/// frame's smallest index, x above y above z, so keys sort in (x, y, z) order like `pack`'s.
#[derive(Debug, Clone, Copy, Default)]
struct CompactKeys {
    min: [u64; 3],
    bits: [u32; 3],
}

impl CompactKeys {
    /// From the smallest and largest `pack` fields of the frame's voxels, per axis.
    fn new(min: [u64; 3], max: [u64; 3]) -> Self {
        let bits =
            std::array::from_fn(|a| u64::BITS - (max[a].saturating_sub(min[a])).leading_zeros());
        Self { min, bits }
    }

    fn total_bits(&self) -> u32 {
        self.bits.iter().sum()
    }

    fn compact(&self, packed: u64) -> u64 {
        let field = |shift: u32, axis: usize| ((packed >> shift) & KEY_MASK) - self.min[axis];
        (field(42, 0) << (self.bits[1] + self.bits[2]))
            | (field(21, 1) << self.bits[2])
            | field(0, 2)
    }

    fn voxel(&self, key: u64) -> (i32, i32, i32) {
        let mask = |bits: u32| (1u64 << bits) - 1;
        let x = (key >> (self.bits[1] + self.bits[2])) + self.min[0];
        let y = ((key >> self.bits[2]) & mask(self.bits[1])) + self.min[1];
        let z = (key & mask(self.bits[2])) + self.min[2];
        unpack((x << 42) | (y << 21) | z)
    }
}

/// Stable least-significant-digit radix sort by the low `bits` bits of `key`, 11 bits a pass
/// through `scratch` (three passes for a 100 m frame's voxels at 0.1 m): several times faster
/// than a comparison sort on 10^5 items, and no allocation once both buffers have grown. (Also
/// what safety's DBSCAN sorts its grid cells with.)
pub fn radix_sort_by_key<T: Copy + Default>(
    items: &mut Vec<T>,
    scratch: &mut Vec<T>,
    bits: u32,
    key: impl Fn(&T) -> u64,
) {
    const DIGIT: u32 = 11;
    const BUCKETS: usize = 1 << DIGIT;
    scratch.clear();
    scratch.resize(items.len(), T::default());
    let mut counts = [0usize; BUCKETS];
    for pass in 0..bits.div_ceil(DIGIT) {
        let shift = pass * DIGIT;
        let digit = |k: &T| ((key(k) >> shift) as usize) & (BUCKETS - 1);
        counts.fill(0);
        for k in items.iter() {
            counts[digit(k)] += 1;
        }
        let mut total = 0;
        for count in counts.iter_mut() {
            let n = *count;
            *count = total;
            total += n;
        }
        for k in items.iter() {
            let slot = &mut counts[digit(k)];
            scratch[*slot] = *k;
            *slot += 1;
        }
        std::mem::swap(items, scratch);
    }
}

/// Counts the occupied voxels around each voxel of a frame, the voxels asked about in ascending
/// key order (as the voxel grid walks them). z is the keys' lowest field, so the three voxels of
/// a neighbouring column around a voxel's z are one run of keys, nine runs in all; and shifting
/// every voxel by the same offset keeps their order, so the start of each of the nine runs only
/// ever moves forward: one cursor per run, advanced in place, instead of a binary search per run
/// and voxel (a hash set of the voxels cost 7 of a VLP-16 frame's 9 ms, nine binary searches
/// about a quarter of what was left).
#[derive(Debug, Default)]
struct NeighbourCount {
    cursors: [usize; 9],
}

impl NeighbourCount {
    /// Whether at least `needed` of the 26 voxels around the voxel of compact key `key` are
    /// occupied; `occupied` holds the frame's occupied voxels' compact keys, sorted, this one's
    /// among them. `key` is not below any key asked about before.
    fn at_least(&mut self, occupied: &[u64], compact: &CompactKeys, key: u64, needed: u32) -> bool {
        let [bits_x, bits_y, bits_z] = compact.bits;
        let mask = |bits: u32| (1u64 << bits) - 1;
        let (x, y, z) = (
            (key >> (bits_y + bits_z)) as i64,
            ((key >> bits_z) & mask(bits_y)) as i64,
            key & mask(bits_z),
        );
        let (z_low, z_high) = (z.saturating_sub(1), (z + 1).min(mask(bits_z)));
        let mut found = 0;
        for (cursor, (dx, dy)) in self
            .cursors
            .iter_mut()
            .zip((-1..=1).flat_map(|dx| (-1..=1).map(move |dy| (dx, dy))))
        {
            let (nx, ny) = (x + dx, y + dy);
            if nx < 0 || ny < 0 || nx >= 1 << bits_x || ny >= 1 << bits_y {
                continue;
            }
            let column = ((nx as u64) << (bits_y + bits_z)) | ((ny as u64) << bits_z);
            let (low, high) = (column | z_low, column | z_high);
            while *cursor < occupied.len() && occupied[*cursor] < low {
                *cursor += 1;
            }
            let run = occupied[*cursor..]
                .iter()
                .take_while(|&&k| k <= high)
                .count() as u32;
            // This voxel is in its own column's run.
            found += run - u32::from(dx == 0 && dy == 0);
            if found >= needed {
                return true;
            }
        }
        false
    }
}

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
    sort_scratch: Vec<Keyed>,
    /// The frame's occupied voxels (compact keys, sorted), for the outlier test.
    occupied: Vec<u64>,
    centroids: Vec<Centroid>,
    /// Centroid indices grouped by zone (`zone_start[z]..zone_start[z + 1]`), with their
    /// positions alongside so that each zone's fit reads contiguous memory.
    zone_of: Vec<u16>,
    zone_start: Vec<usize>,
    zone_members: Vec<u32>,
    zone_points: Vec<[f64; 3]>,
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
            sort_scratch: Vec::new(),
            occupied: Vec::new(),
            centroids: Vec::new(),
            zone_of: Vec::new(),
            zone_start: vec![0; zones + 1],
            zone_members: Vec::new(),
            zone_points: Vec::new(),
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
        let (mut voxel_min, mut voxel_max) = ([i32::MAX; 3], [i32::MIN; 3]);
        let mut run = Run {
            sum: [0.0; 3],
            points: 0,
        };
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
            let voxel = voxel_of(&b, inverse_voxel);
            let key = pack(voxel);
            let position = [b.x, b.y, b.z];
            match self.keyed.last_mut() {
                Some(last) if last.key == key && run.points < u16::MAX => {
                    for (total, v) in run.sum.iter_mut().zip(position) {
                        *total += v;
                    }
                    run.points += 1;
                    last.intensity = last.intensity.max(p.intensity);
                    last.ring = p.ring;
                }
                _ => {
                    run.close(&mut self.keyed);
                    run = Run {
                        sum: position,
                        points: 1,
                    };
                    for (axis, v) in [voxel.0, voxel.1, voxel.2].into_iter().enumerate() {
                        voxel_min[axis] = voxel_min[axis].min(v);
                        voxel_max[axis] = voxel_max[axis].max(v);
                    }
                    self.keyed.push(Keyed {
                        key,
                        intensity: p.intensity,
                        ring: p.ring,
                        ..Keyed::default()
                    });
                }
            }
        }
        run.close(&mut self.keyed);
        // Voxels by sorting keys: cache-friendly, and the centroids come out in (x, y, z) order.
        // Keys are first narrowed to the bits this frame's extent needs, so that a radix sort
        // takes three passes instead of six.
        let field = |v: [i32; 3]| {
            let key = pack((v[0], v[1], v[2]));
            [
                (key >> 42) & KEY_MASK,
                (key >> 21) & KEY_MASK,
                key & KEY_MASK,
            ]
        };
        let compact = CompactKeys::new(field(voxel_min), field(voxel_max));
        for k in &mut self.keyed {
            k.key = compact.compact(k.key);
        }
        radix_sort_by_key(
            &mut self.keyed,
            &mut self.sort_scratch,
            compact.total_bits(),
            |k| k.key,
        );
        if c.min_neighbours > 0 {
            self.occupied.clear();
            // The points are sorted by voxel: their keys, once each, are the sorted voxels.
            self.occupied.extend(self.keyed.iter().map(|k| k.key));
            self.occupied.dedup();
        }
        self.centroids.clear();
        let mut neighbours = NeighbourCount::default();
        let mut start = 0;
        while start < self.keyed.len() {
            let key = self.keyed[start].key;
            let end = start
                + self.keyed[start..]
                    .iter()
                    .position(|k| k.key != key)
                    .unwrap_or(self.keyed.len() - start);
            let voxel = compact.voxel(key);
            if c.min_neighbours > 0
                && !neighbours.at_least(&self.occupied, &compact, key, c.min_neighbours)
            {
                out.dropped_outliers += 1;
                start = end;
                continue;
            }
            let (mut sum, mut intensity, mut n) = ([0.0f64; 3], f32::MIN, 0.0);
            for k in &self.keyed[start..end] {
                let weight = f64::from(k.points);
                for (total, coordinate) in sum.iter_mut().zip(k.position) {
                    *total += weight * f64::from(coordinate);
                }
                intensity = intensity.max(k.intensity);
                n += weight;
            }
            self.centroids.push(Centroid {
                position: [sum[0] / n, sum[1] / n, sum[2] / n],
                intensity,
                ring: self.keyed[end - 1].ring,
                voxel,
            });
            start = end;
        }
        // Zones around the sensor, in the levelled base frame, by counting sort so that each
        // zone's points are contiguous.
        let ring_limits: [f64; 4] = std::array::from_fn(|r| RINGS_M[r + 1] * RINGS_M[r + 1]);
        let zone_count = SECTORS.iter().sum::<usize>();
        self.zone_of.clear();
        self.zone_start.iter_mut().for_each(|s| *s = 0);
        for Centroid { position: p, .. } in &self.centroids {
            let (dx, dy) = (p[0] - origin.x, p[1] - origin.y);
            let squared = dx * dx + dy * dy;
            let ring = ring_limits
                .iter()
                .position(|&limit| squared < limit)
                .unwrap_or(SECTORS.len() - 1);
            let sectors = SECTORS[ring];
            // The turn in [0, 2 pi), as `rem_euclid` would give it but without its `fmod` (a
            // libm call), and the sector without an integer division.
            let azimuth = fast_atan2(dy, dx);
            let azimuth = if azimuth < 0.0 {
                azimuth + std::f64::consts::TAU
            } else {
                azimuth
            };
            let sector = (azimuth * (sectors as f64 / std::f64::consts::TAU)) as usize;
            let sector = if sector >= sectors {
                sector - sectors
            } else {
                sector
            };
            let zone = SECTOR_OFFSETS[ring] + sector;
            self.zone_of.push(zone as u16);
            self.zone_start[zone + 1] += 1;
        }
        for z in 0..zone_count {
            self.zone_start[z + 1] += self.zone_start[z];
        }
        self.zone_members.clear();
        self.zone_members.resize(self.centroids.len(), 0);
        self.zone_points.clear();
        self.zone_points.resize(self.centroids.len(), [0.0; 3]);
        {
            // zone_start[z] walks through zone z's slots; restored below.
            let cursor = &mut self.zone_start;
            for (index, &zone) in self.zone_of.iter().enumerate() {
                let slot = &mut cursor[usize::from(zone)];
                self.zone_members[*slot] = index as u32;
                self.zone_points[*slot] = self.centroids[index].position;
                *slot += 1;
            }
            for z in (1..=zone_count).rev() {
                cursor[z] = cursor[z - 1];
            }
            cursor[0] = 0;
        }
        let floor_z = origin.z - c.z_m; // the base frame's floor, levelled
        let min_normal_z = c.max_slope_deg.to_radians().cos();
        let max_rise = c.max_slope_deg.to_radians().tan();
        let labels = &mut self.labels;
        labels.clear();
        labels.resize(self.centroids.len(), PointLabel::Obstacle);
        for z in 0..zone_count {
            let range = self.zone_start[z]..self.zone_start[z + 1];
            if range.is_empty() {
                continue;
            }
            let zone = &self.zone_points[range.clone()];
            let plane = fit_ground(zone, c.ground_band_m, floor_z, &mut self.scratch);
            for (p, &index) in zone.iter().zip(&self.zone_members[range]) {
                // A zone's plane is ground if it is upright enough, no higher or lower than the
                // steepest allowed slope could take the floor this far out, and not the ceiling.
                // (Not `hypot`: a libm call per point, and no overflow to guard against.)
                let (dx, dy) = (p[0] - origin.x, p[1] - origin.y);
                let distance = (dx * dx + dy * dy).sqrt();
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
                labels[index as usize] = if p[2] > c.ceiling_m {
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
        let key = voxel_of(&b, 1.0 / self.config.voxel_m);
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
}

/// A zone's ground plane `(normal, d)` with `normal . p + d = 0` and the normal up: the lowest
/// fifth of the points seed it, then it is refitted twice on the points within `band` of it.
fn fit_ground(
    points: &[[f64; 3]],
    band: f64,
    floor_z: f64,
    scratch: &mut FitScratch,
) -> Option<(Vector3<f64>, f64)> {
    let heights = &mut scratch.heights;
    heights.clear();
    heights.extend(points.iter().map(|p| p[2]));
    let seeds = (heights.len() / 5).max(3).min(heights.len());
    if seeds < heights.len() {
        heights.select_nth_unstable_by(seeds, f64::total_cmp);
    }
    let lowest_mean = heights[..seeds].iter().sum::<f64>() / seeds as f64;
    // Seeds: points near the lowest ones (and not below the floor by much, which are holes).
    let seed_ceiling = lowest_mean.max(floor_z - band) + 2.0 * band;
    let mut plane = plane_through(points.iter().filter(|p| p[2] <= seed_ceiling))?;
    for _ in 0..2 {
        let (normal, d) = plane;
        let near = points
            .iter()
            .filter(|p| (normal.dot(&Vector3::from(**p)) + d).abs() <= band);
        match plane_through(near) {
            Some(refined) => plane = refined,
            None => break,
        }
    }
    Some(plane)
}

/// The least-squares plane through points (PCA on their moments, accumulated in one pass
/// relative to the first point for precision); `None` under three points.
fn plane_through<'a>(points: impl Iterator<Item = &'a [f64; 3]>) -> Option<(Vector3<f64>, f64)> {
    let mut points = points.peekable();
    let origin = Vector3::from(**points.peek()?);
    let (mut n, mut sum, mut outer) = (0usize, Vector3::zeros(), Matrix3::zeros());
    for p in points {
        let d = Vector3::from(*p) - origin;
        n += 1;
        sum += d;
        outer += d * d.transpose();
    }
    if n < 3 {
        return None;
    }
    let mean = sum / n as f64;
    let covariance = outer / n as f64 - mean * mean.transpose();
    let eigen = covariance.symmetric_eigen();
    let mut normal: Vector3<f64> = eigen
        .eigenvectors
        .column(eigen.eigenvalues.imin())
        .into_owned();
    if normal.z < 0.0 {
        normal = -normal;
    }
    Some((normal, -normal.dot(&(mean + origin))))
}

/// atan2 to about 1e-5 rad (a minimax polynomial for atan on [-1, 1] and the octant folded in):
/// plenty to put points into azimuth sectors, at a fraction of libm's cost.
fn fast_atan2(y: f64, x: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, PI};
    let (ax, ay) = (x.abs(), y.abs());
    if ax == 0.0 && ay == 0.0 {
        return 0.0;
    }
    let (z, swapped) = if ay > ax {
        (ax / ay, true)
    } else {
        (ay / ax, false)
    };
    let z2 = z * z;
    let mut a = z
        * (0.999_977_26
            + z2 * (-0.332_623_47
                + z2 * (0.193_543_46
                    + z2 * (-0.116_432_87 + z2 * (0.052_653_32 - z2 * 0.011_721_20)))));
    if swapped {
        a = FRAC_PI_2 - a;
    }
    if x < 0.0 {
        a = PI - a;
    }
    if y < 0.0 {
        -a
    } else {
        a
    }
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

    #[test]
    fn radix_sort_orders_like_a_comparison_sort() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for bits in [1, 11, 12, 28, 33, 63] {
            let mut items: Vec<Keyed> = (0..5000)
                .map(|i| Keyed {
                    key: rand::Rng::random::<u64>(&mut rng) >> (64 - bits),
                    ring: i as u16,
                    ..Keyed::default()
                })
                .collect();
            let mut expected: Vec<(u64, u16)> = items.iter().map(|k| (k.key, k.ring)).collect();
            expected.sort_by_key(|&(key, _)| key); // stable, as LSD radix sort is
            radix_sort_by_key(&mut items, &mut Vec::new(), bits, |k| k.key);
            let got: Vec<(u64, u16)> = items.iter().map(|k| (k.key, k.ring)).collect();
            assert_eq!(got, expected, "{bits} bits");
        }
    }

    #[test]
    fn the_neighbour_test_agrees_with_counting_the_26_voxels() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // Sparse voxels in a small box (so that many have some neighbours), at the box's edges
        // too, where neighbours fall outside the frame's extent.
        let voxels: std::collections::BTreeSet<(i32, i32, i32)> = (0..400)
            .map(|_| {
                (
                    rand::Rng::random_range(&mut rng, -6..6),
                    rand::Rng::random_range(&mut rng, 10..22),
                    rand::Rng::random_range(&mut rng, -3..2),
                )
            })
            .collect();
        let field = |k: u64, shift: u32| (k >> shift) & KEY_MASK;
        let packed: Vec<u64> = voxels.iter().map(|&v| pack(v)).collect();
        let axis = |a: usize| packed.iter().map(move |&k| field(k, [42, 21, 0][a]));
        let compact = CompactKeys::new(
            std::array::from_fn(|a| axis(a).min().unwrap()),
            std::array::from_fn(|a| axis(a).max().unwrap()),
        );
        let mut occupied: Vec<u64> = packed.iter().map(|&k| compact.compact(k)).collect();
        occupied.sort_unstable();
        // One count per `needed`, each asked about every voxel in key order.
        let mut counts: Vec<NeighbourCount> = (1..=4).map(|_| NeighbourCount::default()).collect();
        for &(x, y, z) in &voxels {
            let around = (-1..=1)
                .flat_map(|dx| (-1..=1).flat_map(move |dy| (-1..=1).map(move |dz| (dx, dy, dz))))
                .filter(|&d| d != (0, 0, 0) && voxels.contains(&(x + d.0, y + d.1, z + d.2)))
                .count() as u32;
            let key = compact.compact(pack((x, y, z)));
            for (needed, count) in (1..=4).zip(&mut counts) {
                assert_eq!(
                    count.at_least(&occupied, &compact, key, needed),
                    around >= needed,
                    "voxel ({x}, {y}, {z}), {around} neighbours, needed {needed}"
                );
            }
        }
    }

    #[test]
    fn compact_keys_keep_the_order_and_the_voxel() {
        let voxels = [
            (-800, 3, -2),
            (-800, 3, 40),
            (0, -700, 0),
            (799, 799, -17),
            (5, -1, 1),
        ];
        let packed: Vec<u64> = voxels.iter().map(|&v| pack(v)).collect();
        let field = |k: u64, shift: u32| (k >> shift) & KEY_MASK;
        let min = std::array::from_fn(|a| {
            packed
                .iter()
                .map(|&k| field(k, [42, 21, 0][a]))
                .min()
                .unwrap()
        });
        let max = std::array::from_fn(|a| {
            packed
                .iter()
                .map(|&k| field(k, [42, 21, 0][a]))
                .max()
                .unwrap()
        });
        let compact = CompactKeys::new(min, max);
        assert!(compact.total_bits() <= 11 + 11 + 6);
        for (i, &v) in voxels.iter().enumerate() {
            assert_eq!(compact.voxel(compact.compact(packed[i])), v);
            for (j, &w) in voxels.iter().enumerate() {
                assert_eq!(
                    compact.compact(packed[i]).cmp(&compact.compact(packed[j])),
                    v.cmp(&w)
                );
            }
        }
    }

    #[test]
    fn fast_atan2_is_within_2e5_rad_everywhere() {
        for i in 0..3600 {
            let angle = (f64::from(i) / 10.0 - 180.0).to_radians();
            for r in [1e-3, 1.0, 70.0] {
                let (y, x) = (r * angle.sin(), r * angle.cos());
                let error = (fast_atan2(y, x) - y.atan2(x)).abs();
                assert!(
                    error < 2e-5 || (error - std::f64::consts::TAU).abs() < 2e-5,
                    "{angle}: {error}"
                );
            }
        }
        assert_eq!(fast_atan2(0.0, 0.0), 0.0);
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
    fn voxels_are_the_means_of_their_points_however_the_points_come() {
        // Points in a 1 m cube ahead, in runs of one voxel (as a spinning sensor's returns
        // come) that stop and start again further on, with a NaN and a body point inside runs.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut points = Vec::new();
        for i in 0..3000 {
            let base: [f32; 3] =
                std::array::from_fn(|_| rand::Rng::random_range(&mut rng, 0.0..1.0f32));
            for k in 0..(i % 5 + 1) {
                let jitter = |v: f32| v + 0.003 * k as f32;
                points.push(Point {
                    x_m: 3.0 + jitter(base[0]),
                    y_m: jitter(base[1]),
                    z_m: jitter(base[2]),
                    intensity: (i * 7 + k) as f32 % 13.0,
                    ring: (i + k) as u16,
                    label: PointLabel::Unlabelled,
                });
                if i == 104 && k == 2 {
                    points.push(Point {
                        x_m: f32::NAN,
                        ..points[points.len() - 1]
                    });
                    points.push(Point {
                        x_m: 0.2,
                        y_m: 0.0,
                        z_m: 0.1,
                        ..points[points.len() - 1]
                    });
                }
            }
        }
        let config = Cloud3dConfig {
            z_m: 0.0,
            body_radius_m: 0.5,
            min_neighbours: 0,
            ..Cloud3dConfig::default()
        };
        let mut pipeline = Cloud3d::new(config.clone()).unwrap();
        let out = pipeline.process(points.iter().copied(), None).clone();
        // The brute force: every point's voxel, and per voxel the sum, the count, the largest
        // intensity and the last point's ring.
        struct Voxel {
            sum: [f64; 3],
            points: f64,
            intensity: f32,
            ring: u16,
        }
        let mut voxels = std::collections::BTreeMap::new();
        for p in points.iter().filter(|p| p.x_m.is_finite() && p.x_m > 1.0) {
            let b = Vector3::new(f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m));
            let voxel = voxels
                .entry(voxel_of(&b, 1.0 / config.voxel_m))
                .or_insert(Voxel {
                    sum: [0.0; 3],
                    points: 0.0,
                    intensity: f32::MIN,
                    ring: 0,
                });
            for a in 0..3 {
                voxel.sum[a] += b[a];
            }
            voxel.points += 1.0;
            voxel.intensity = voxel.intensity.max(p.intensity);
            voxel.ring = p.ring;
        }
        let ours: Vec<&Point> = out
            .labelled
            .iter()
            .filter(|p| p.label != PointLabel::Body)
            .collect();
        assert_eq!(out.body, 1);
        assert_eq!(ours.len(), voxels.len());
        // Both in (x, y, z) voxel order.
        for (p, voxel) in ours.iter().zip(voxels.values()) {
            for (ours, sum) in [p.x_m, p.y_m, p.z_m].into_iter().zip(voxel.sum) {
                assert!((f64::from(ours) - sum / voxel.points).abs() < 1e-6, "{p:?}");
            }
            assert_eq!(
                (p.intensity, p.ring),
                (voxel.intensity, voxel.ring),
                "{p:?}"
            );
        }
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
