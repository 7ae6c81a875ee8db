//! Ray casting against the primitives the world is built of.
//!
//! Rays are `origin + t * direction` with a unit direction, so `t` is the range in metres.
//! Walls come from an occupancy grid extruded from the floor to the ceiling; the grid is walked
//! by sphere tracing on its Euclidean distance field (big steps through open space) and exact
//! cell-by-cell traversal (Amanatides and Woo 1987) near walls.

pub use lidarfleet_formats::rosmap::distance_field;
use lidarfleet_formats::rosmap::{cell_index, Cell, OccupancyMap};
use nalgebra::{Point3, Vector3};

/// Smallest `t` counted as a hit, so a ray never hits the surface it starts on.
pub const T_EPSILON: f64 = 1e-6;

#[derive(Debug, Clone, Copy)]
pub struct Ray {
    pub origin: Point3<f64>,
    /// Unit length.
    pub direction: Vector3<f64>,
}

impl Ray {
    /// A ray from `origin` along `direction` (any length but zero; it is normalised).
    pub fn towards(origin: [f64; 3], direction: [f64; 3]) -> Self {
        Self {
            origin: Point3::from(origin),
            direction: Vector3::from(direction).normalize(),
        }
    }

    pub fn at(&self, t: f64) -> Point3<f64> {
        self.origin + self.direction * t
    }
}

/// A solid box standing with its bottom and top horizontal, turned by `yaw_rad` about z.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolidBox {
    pub center: Point3<f64>,
    pub half_extents: Vector3<f64>,
    pub yaw_rad: f64,
}

impl SolidBox {
    /// The ray in the box's own frame (box centred at the origin, axis-aligned).
    fn local_ray(&self, ray: &Ray) -> ([f64; 3], [f64; 3]) {
        let (sin, cos) = self.yaw_rad.sin_cos();
        let o = ray.origin - self.center;
        let d = ray.direction;
        (
            [cos * o.x + sin * o.y, -sin * o.x + cos * o.y, o.z],
            [cos * d.x + sin * d.y, -sin * d.x + cos * d.y, d.z],
        )
    }

    /// Slab test: the ray's parameter interval inside the box, if any.
    fn slab(&self, ray: &Ray) -> Option<(f64, f64)> {
        let (o, d) = self.local_ray(ray);
        let h = [
            self.half_extents.x,
            self.half_extents.y,
            self.half_extents.z,
        ];
        let (mut t_near, mut t_far) = (f64::NEG_INFINITY, f64::INFINITY);
        for axis in 0..3 {
            if d[axis].abs() < 1e-12 {
                if o[axis].abs() > h[axis] {
                    return None;
                }
                continue;
            }
            let t1 = (-h[axis] - o[axis]) / d[axis];
            let t2 = (h[axis] - o[axis]) / d[axis];
            t_near = t_near.max(t1.min(t2));
            t_far = t_far.min(t1.max(t2));
        }
        (t_near <= t_far).then_some((t_near, t_far))
    }

    /// Whether the ray could meet the box before `t_max`, by its bounding sphere: a few
    /// multiplications, where the slab test needs a sine and cosine. Most of a tilted scan's rays
    /// meet the floor within a metre, before all but the nearest boxes.
    pub fn within_reach(&self, ray: &Ray, t_max: f64) -> bool {
        let reach = t_max + self.half_extents.norm();
        (ray.origin - self.center).norm_squared() <= reach * reach
    }

    /// Where the ray enters the box from outside.
    pub fn hit(&self, ray: &Ray) -> Option<f64> {
        let (t_near, _) = self.slab(ray)?;
        (t_near > T_EPSILON).then_some(t_near)
    }

    /// Where a ray that is inside the box leaves it (the inside of a pit).
    pub fn exit(&self, ray: &Ray) -> Option<f64> {
        let (_, t_far) = self.slab(ray)?;
        (t_far > T_EPSILON).then_some(t_far)
    }

    /// Whether `p` lies inside.
    pub fn contains(&self, p: &Point3<f64>) -> bool {
        let o = p - self.center;
        // Outside the bounding sphere: no need of the rotation's sine and cosine.
        if o.norm_squared() > self.half_extents.norm_squared() {
            return false;
        }
        let (sin, cos) = self.yaw_rad.sin_cos();
        let local = [cos * o.x + sin * o.y, -sin * o.x + cos * o.y, o.z];
        (0..3).all(|a| local[a].abs() <= self.half_extents[a])
    }
}

/// A sphere (a calibration target).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    pub center: Point3<f64>,
    pub radius_m: f64,
}

impl Sphere {
    pub fn hit(&self, ray: &Ray) -> Option<f64> {
        // |o + t d - c| = r with |d| = 1: t^2 + 2 b t + c = 0.
        let o = ray.origin - self.center;
        let b = o.dot(&ray.direction);
        let c = o.norm_squared() - self.radius_m * self.radius_m;
        let discriminant = b * b - c;
        if discriminant < 0.0 {
            return None;
        }
        let root = discriminant.sqrt();
        [-b - root, -b + root].into_iter().find(|&t| t > T_EPSILON)
    }
}

/// An upright cylinder from `z_min_m` to `z_max_m` (a leg, a torso).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cylinder {
    pub x_m: f64,
    pub y_m: f64,
    pub radius_m: f64,
    pub z_min_m: f64,
    pub z_max_m: f64,
}

impl Cylinder {
    /// Whether the ray could meet the cylinder before `t_max`, by its bounding sphere.
    pub fn within_reach(&self, ray: &Ray, t_max: f64) -> bool {
        let half_height = (self.z_max_m - self.z_min_m) / 2.0;
        let reach = t_max + (self.radius_m * self.radius_m + half_height * half_height).sqrt();
        let centre = Point3::new(self.x_m, self.y_m, self.z_min_m + half_height);
        (ray.origin - centre).norm_squared() <= reach * reach
    }

    pub fn hit(&self, ray: &Ray) -> Option<f64> {
        let (ox, oy) = (ray.origin.x - self.x_m, ray.origin.y - self.y_m);
        let (dx, dy, dz) = (ray.direction.x, ray.direction.y, ray.direction.z);
        let r2 = self.radius_m * self.radius_m;
        let mut best: Option<f64> = None;
        let mut consider = |t: f64| {
            if t > T_EPSILON && best.is_none_or(|b| t < b) {
                best = Some(t);
            }
        };
        // Side: |o_xy + t d_xy| = r.
        let a = dx * dx + dy * dy;
        if a > 1e-12 {
            let b = 2.0 * (ox * dx + oy * dy);
            let c = ox * ox + oy * oy - r2;
            let discriminant = b * b - 4.0 * a * c;
            if discriminant >= 0.0 {
                let t = (-b - discriminant.sqrt()) / (2.0 * a);
                let z = ray.origin.z + t * dz;
                if z >= self.z_min_m && z <= self.z_max_m {
                    consider(t);
                }
            }
        }
        // Caps.
        if dz.abs() > 1e-12 {
            for z_cap in [self.z_min_m, self.z_max_m] {
                let t = (z_cap - ray.origin.z) / dz;
                let (x, y) = (ox + t * dx, oy + t * dy);
                if x * x + y * y <= r2 {
                    consider(t);
                }
            }
        }
        best
    }
}

/// Walls: occupied cells of a map, extruded vertically. `distance_m[i]` is the distance from
/// cell `i`'s centre to the nearest occupied cell's centre.
#[derive(Debug, Clone)]
pub struct WallGrid {
    width: usize,
    height: usize,
    resolution_m: f64,
    origin_x_m: f64,
    origin_y_m: f64,
    occupied: Vec<bool>,
    distance_m: Vec<f32>,
}

impl WallGrid {
    /// Occupied cells are walls; free and unknown cells are open.
    pub fn from_map(map: &OccupancyMap) -> Self {
        let occupied: Vec<bool> = map.cells.iter().map(|c| *c == Cell::Occupied).collect();
        let distance_m = distance_field(&occupied, map.width, map.height)
            .into_iter()
            .map(|cells| (cells * map.resolution_m) as f32)
            .collect();
        Self {
            width: map.width,
            height: map.height,
            resolution_m: map.resolution_m,
            origin_x_m: map.origin_x_m,
            origin_y_m: map.origin_y_m,
            occupied,
            distance_m,
        }
    }

    pub fn is_wall(&self, x_m: f64, y_m: f64) -> bool {
        self.cell(x_m, y_m)
            .is_some_and(|(i, j)| self.occupied[j * self.width + i])
    }

    fn cell(&self, x_m: f64, y_m: f64) -> Option<(usize, usize)> {
        cell_index(
            self.origin_x_m,
            self.origin_y_m,
            self.resolution_m,
            self.width,
            self.height,
            x_m,
            y_m,
        )
    }

    /// The first wall the ray's horizontal track enters before `t_max`.
    pub fn march(&self, ray: &Ray, t_max: f64) -> Option<f64> {
        let (dx, dy) = (ray.direction.x, ray.direction.y);
        let speed_xy = (dx * dx + dy * dy).sqrt();
        if speed_xy < 1e-9 {
            return None;
        }
        let (x0, y0) = (self.origin_x_m, self.origin_y_m);
        let (x1, y1) = (
            x0 + self.width as f64 * self.resolution_m,
            y0 + self.height as f64 * self.resolution_m,
        );
        // Clip to the grid's bounds: outside it there are no walls.
        let (mut t, mut t_end) = (0.0f64, t_max);
        for (o, d, lo, hi) in [(ray.origin.x, dx, x0, x1), (ray.origin.y, dy, y0, y1)] {
            if d.abs() < 1e-12 {
                if o < lo || o >= hi {
                    return None;
                }
            } else {
                let (ta, tb) = ((lo - o) / d, (hi - o) / d);
                t = t.max(ta.min(tb));
                t_end = t_end.min(ta.max(tb));
            }
        }
        let step_epsilon = 1e-7;
        t += step_epsilon;
        let res = self.resolution_m;
        let clearance_margin = res * std::f64::consts::SQRT_2;
        while t < t_end {
            let (x, y) = (ray.origin.x + t * dx, ray.origin.y + t * dy);
            let (i, j) = self.cell(x, y)?;
            let index = j * self.width + i;
            if self.occupied[index] {
                return Some(t);
            }
            // No wall lies within `clearance` of any point of this cell.
            let clearance = f64::from(self.distance_m[index]) - clearance_margin;
            if clearance > res {
                t += clearance / speed_xy;
                continue;
            }
            // Exact step to the cell's far boundary.
            let cell_x = x0 + i as f64 * res;
            let cell_y = y0 + j as f64 * res;
            let tx = if dx > 0.0 {
                (cell_x + res - ray.origin.x) / dx
            } else if dx < 0.0 {
                (cell_x - ray.origin.x) / dx
            } else {
                f64::INFINITY
            };
            let ty = if dy > 0.0 {
                (cell_y + res - ray.origin.y) / dy
            } else if dy < 0.0 {
                (cell_y - ray.origin.y) / dy
            } else {
                f64::INFINITY
            };
            t = tx.min(ty).max(t) + step_epsilon;
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ray(o: [f64; 3], d: [f64; 3]) -> Ray {
        Ray::towards(o, d)
    }

    #[test]
    fn box_entry_and_exit() {
        let b = SolidBox {
            center: Point3::new(5.0, 0.0, 0.5),
            half_extents: Vector3::new(1.0, 1.0, 0.5),
            yaw_rad: 0.0,
        };
        let r = ray([0.0, 0.0, 0.5], [1.0, 0.0, 0.0]);
        assert!((b.hit(&r).unwrap() - 4.0).abs() < 1e-9);
        let inside = ray([5.0, 0.0, 0.5], [1.0, 0.0, 0.0]);
        assert!(b.hit(&inside).is_none());
        assert!((b.exit(&inside).unwrap() - 1.0).abs() < 1e-9);
        // Turned 45 degrees: the corner points at the ray, sqrt(2) from the centre.
        let turned = SolidBox {
            yaw_rad: std::f64::consts::FRAC_PI_4,
            ..b
        };
        assert!((turned.hit(&r).unwrap() - (5.0 - 2f64.sqrt())).abs() < 1e-9);
    }

    #[test]
    fn cylinder_side_and_cap() {
        let c = Cylinder {
            x_m: 3.0,
            y_m: 0.0,
            radius_m: 0.5,
            z_min_m: 0.0,
            z_max_m: 1.0,
        };
        assert!((c.hit(&ray([0.0, 0.0, 0.5], [1.0, 0.0, 0.0])).unwrap() - 2.5).abs() < 1e-9);
        assert!((c.hit(&ray([3.0, 0.0, 2.0], [0.0, 0.0, -1.0])).unwrap() - 1.0).abs() < 1e-9);
        assert!(c.hit(&ray([0.0, 0.0, 1.5], [1.0, 0.0, 0.0])).is_none());
    }

    #[test]
    fn distance_field_matches_brute_force() {
        let (w, h) = (23, 17);
        let occupied: Vec<bool> = (0..w * h).map(|i| (i * 7919) % 37 == 0).collect();
        let field = distance_field(&occupied, w, h);
        for j in 0..h {
            for i in 0..w {
                let brute = (0..w * h)
                    .filter(|k| occupied[*k])
                    .map(|k| {
                        (((k % w) as f64 - i as f64).powi(2) + ((k / w) as f64 - j as f64).powi(2))
                            .sqrt()
                    })
                    .fold(f64::INFINITY, f64::min);
                assert!((field[j * w + i] - brute).abs() < 1e-9, "cell {i},{j}");
            }
        }
    }

    #[test]
    fn march_finds_the_wall_at_the_right_range_from_any_angle() {
        // A 20 m square room with 0.05 m cells, walls one cell thick at the border.
        let mut map = OccupancyMap::new_free(400, 400, 0.05, -10.0, -10.0);
        for k in 0..400 {
            for (i, j) in [(k, 0), (k, 399), (0, k), (399, k)] {
                map.set(i, j, Cell::Occupied);
            }
        }
        let grid = WallGrid::from_map(&map);
        for step in 0..360 {
            let angle = (step as f64).to_radians();
            let r = ray([0.3, -0.2, 1.0], [angle.cos(), angle.sin(), 0.0]);
            let t = grid.march(&r, 100.0).expect("a wall");
            // Inner faces at +-9.95 m.
            let expected = [
                (9.95 - 0.3) / angle.cos(),
                (-9.95 - 0.3) / angle.cos(),
                (9.95 + 0.2) / angle.sin(),
                (-9.95 + 0.2) / angle.sin(),
            ]
            .into_iter()
            .filter(|t| *t > 0.0)
            .fold(f64::INFINITY, f64::min);
            assert!(
                (t - expected).abs() < 1e-5,
                "angle {step}: {t} vs {expected}"
            );
        }
        assert!(grid
            .march(&ray([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]), 5.0)
            .is_none());
    }
}
