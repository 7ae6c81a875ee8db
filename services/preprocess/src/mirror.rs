//! Flat mirrors that extend a 3D LiDAR's view (DESIGN.md section 5).
//!
//! Rays that would hit the robot's own body are folded by a mirror onto the floor just ahead. The
//! sensor does not know: it reports each such return along the laser's own direction at the
//! length of the folded path, which puts the point behind the mirror, where its mirror image
//! would be. Reflecting that point back across the mirror plane gives its true position.
//!
//! Three things live here:
//! - [`Mirror`]: a configured mirror (a plane, and which lasers and azimuths come through it)
//!   that unfolds returns;
//! - [`design`]: the mirror's orientation from the LiDAR's height, its beam geometry and where the
//!   folded rays should land, with the mirror size and floor area that gives;
//! - [`calibrate`]: the mirror plane from a target seen both directly and in the mirror
//!   (with [`fit_sphere`] for a spherical target, whose centre does not depend on the view).
//!
//! Everything is in the sensor frame (x forward, z up, origin at the optical centre).

use nalgebra::{Matrix3, Vector3};
use serde::Deserialize;

use crate::ConfigError;

/// A plane `normal . x + offset_m = 0`, with a unit normal oriented so that the sensor (the
/// origin) is on its positive side: `offset_m` is the sensor's distance from the plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub offset_m: f64,
}

impl Plane {
    /// The plane through `point` with `normal` (any length), turned to face the sensor.
    pub fn through(point: Vector3<f64>, normal: Vector3<f64>) -> Self {
        let n = normal.normalize();
        let offset_m = -n.dot(&point);
        if offset_m < 0.0 {
            Self {
                normal: -n,
                offset_m: -offset_m,
            }
        } else {
            Self {
                normal: n,
                offset_m,
            }
        }
    }

    /// From the normal's elevation (`pitch_deg`, positive up) and azimuth (`yaw_deg`).
    pub fn from_pitch_yaw(pitch_deg: f64, yaw_deg: f64, offset_m: f64) -> Self {
        let (p, y) = (pitch_deg.to_radians(), yaw_deg.to_radians());
        Self {
            normal: Vector3::new(p.cos() * y.cos(), p.cos() * y.sin(), p.sin()),
            offset_m,
        }
    }

    /// The normal's elevation and azimuth in degrees.
    pub fn pitch_yaw_deg(&self) -> (f64, f64) {
        let n = self.normal;
        (
            n.z.clamp(-1.0, 1.0).asin().to_degrees(),
            n.y.atan2(n.x).to_degrees(),
        )
    }

    pub fn signed_distance(&self, p: &Vector3<f64>) -> f64 {
        self.normal.dot(p) + self.offset_m
    }

    /// The mirror image of a point.
    pub fn reflect(&self, p: &Vector3<f64>) -> Vector3<f64> {
        p - self.normal * (2.0 * self.signed_distance(p))
    }

    /// The mirror image of a direction.
    pub fn reflect_direction(&self, d: &Vector3<f64>) -> Vector3<f64> {
        d - self.normal * (2.0 * self.normal.dot(d))
    }

    /// Where the ray from the sensor along `direction` meets the plane, if ahead of it.
    pub fn intersect(&self, direction: &Vector3<f64>) -> Option<Vector3<f64>> {
        let facing = self.normal.dot(direction);
        (facing < -1e-12).then(|| direction * (-self.offset_m / facing))
    }
}

/// A mirror as configured: its plane and the returns that come through it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MirrorConfig {
    pub name: String,
    /// A point on the mirror and its normal (any length), in the sensor frame.
    pub point_m: [f64; 3],
    pub normal: [f64; 3],
    /// Lasers (ring numbers, 0 the lowest) whose returns can come through the mirror; empty
    /// means every laser.
    #[serde(default)]
    pub rings: Vec<u16>,
    /// The azimuth window it covers, counter-clockwise from the sensor's x axis; it may wrap
    /// through 180 deg (min 170, max -170 is 20 deg wide).
    pub azimuth_min_deg: f64,
    pub azimuth_max_deg: f64,
}

/// Mirrors closer to the sensor than this are a configuration error (a plane through the sensor
/// would fold every ray onto itself).
pub const MIN_MIRROR_DISTANCE_M: f64 = 0.005;

/// A configured mirror, ready to unfold returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Mirror {
    pub name: String,
    pub plane: Plane,
    rings: u128,
    azimuth_start_rad: f64,
    azimuth_span_rad: f64,
}

impl Mirror {
    pub fn new(config: &MirrorConfig) -> Result<Self, ConfigError> {
        let bad = |field, reason: String| Err(ConfigError { field, reason });
        let normal = Vector3::from(config.normal);
        if !(normal.iter().all(|v| v.is_finite()) && normal.norm() > 1e-9) {
            return bad(
                "mirrors.normal",
                format!("{:?} is not a finite non-zero vector", config.normal),
            );
        }
        if !config.point_m.iter().all(|v| v.is_finite()) {
            return bad("mirrors.point_m", "must be finite".into());
        }
        let plane = Plane::through(Vector3::from(config.point_m), normal);
        if plane.offset_m < MIN_MIRROR_DISTANCE_M {
            return bad(
                "mirrors.point_m",
                format!(
                    "the plane of mirror {:?} passes {:.1} mm from the sensor (at least {} mm)",
                    config.name,
                    plane.offset_m * 1e3,
                    MIN_MIRROR_DISTANCE_M * 1e3
                ),
            );
        }
        let mut rings = 0u128;
        for &ring in &config.rings {
            if ring >= 128 {
                return bad("mirrors.rings", format!("{ring} is not a laser (0..128)"));
            }
            rings |= 1 << ring;
        }
        if config.rings.is_empty() {
            rings = u128::MAX;
        }
        let (min, max) = (config.azimuth_min_deg, config.azimuth_max_deg);
        if !(min.is_finite() && max.is_finite() && min.abs() <= 360.0 && max.abs() <= 360.0) {
            return bad(
                "mirrors.azimuth_min_deg",
                format!("{min} and {max} must be within +-360 deg"),
            );
        }
        let span = (max - min).rem_euclid(360.0);
        if span < 1e-6 {
            return bad(
                "mirrors.azimuth_max_deg",
                format!("the window from {min} to {max} deg is empty"),
            );
        }
        Ok(Self {
            name: config.name.clone(),
            plane,
            rings,
            azimuth_start_rad: min.to_radians(),
            azimuth_span_rad: span.to_radians(),
        })
    }

    /// Whether a return of laser `ring` at this azimuth (radians) looks into the mirror. The
    /// window's edges are included, with a margin for points stored in single precision.
    pub fn covers(&self, ring: u16, azimuth_rad: f64) -> bool {
        const EDGE_RAD: f64 = 1e-6;
        ring < 128
            && self.rings & (1 << ring) != 0
            && (azimuth_rad - self.azimuth_start_rad + EDGE_RAD).rem_euclid(std::f64::consts::TAU)
                <= self.azimuth_span_rad + 2.0 * EDGE_RAD
    }

    /// The true position of a return measured through this mirror; `None` if it does not come
    /// through it (another laser or azimuth, or a return from in front of the mirror, such as
    /// dirt on it or something between it and the sensor).
    pub fn unfold(&self, ring: u16, p: &Vector3<f64>) -> Option<Vector3<f64>> {
        (self.covers(ring, p.y.atan2(p.x)) && self.plane.signed_distance(p) < 0.0)
            .then(|| self.plane.reflect(p))
    }
}

/// Unfolds a return through the first mirror that covers it; the flag says whether one did.
pub fn unfold(mirrors: &[Mirror], ring: u16, p: Vector3<f64>) -> (Vector3<f64>, bool) {
    mirrors
        .iter()
        .find_map(|m| m.unfold(ring, &p))
        .map_or((p, false), |q| (q, true))
}

/// What a mirror has to do: see [`design`].
#[derive(Debug, Clone, PartialEq)]
pub struct DesignSpec {
    /// The LiDAR's optical centre above the floor (level sensor).
    pub height_m: f64,
    /// Each laser's elevation, ring 0 first.
    pub elevations_deg: Vec<f64>,
    /// The lasers meant to use the mirror; empty means all.
    pub rings: Vec<u16>,
    /// The mirror's direction from the sensor (the middle of its azimuth window) and the
    /// distance at which the highest of those lasers meets it.
    pub azimuth_deg: f64,
    pub distance_m: f64,
    /// Half the azimuth window.
    pub half_span_deg: f64,
    /// Where the highest laser's folded ray should land, ahead of the sensor; by default the
    /// nearest floor point the LiDAR sees directly, so the folded and direct views meet.
    pub target_x_m: Option<f64>,
}

/// The floor area the folded rays reach.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footprint {
    pub x_min_m: f64,
    pub x_max_m: f64,
    pub y_min_m: f64,
    pub y_max_m: f64,
    pub area_m2: f64,
}

/// A solved mirror.
#[derive(Debug, Clone, PartialEq)]
pub struct Design {
    pub plane: Plane,
    /// Elevation and azimuth of the mirror's normal.
    pub pitch_deg: f64,
    pub yaw_deg: f64,
    /// The nearest floor point seen directly, ahead of the sensor.
    pub nearest_direct_floor_m: f64,
    /// Where the design ray meets the mirror and where its reflection lands.
    pub design_point_m: Vector3<f64>,
    pub target_m: Vector3<f64>,
    /// The mirror rectangle the window's rays need: its centre, size and reflective area.
    pub centre_m: Vector3<f64>,
    pub width_m: f64,
    pub height_m: f64,
    pub reflective_area_m2: f64,
    /// The lasers whose folded rays reach the floor, and the floor area they cover.
    pub rings_on_floor: Vec<u16>,
    pub floor: Option<Footprint>,
    pub config: MirrorConfig,
}

fn beam(elevation_deg: f64, azimuth_deg: f64) -> Vector3<f64> {
    let (e, a) = (elevation_deg.to_radians(), azimuth_deg.to_radians());
    Vector3::new(e.cos() * a.cos(), e.cos() * a.sin(), e.sin())
}

/// In-plane axes of a plane: horizontal across it, and up along it.
fn plane_axes(normal: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let across = if normal.z.abs() < 0.99 {
        Vector3::z().cross(normal).normalize()
    } else {
        Vector3::x().cross(normal).normalize()
    };
    (across, normal.cross(&across))
}

/// Solves a mirror's orientation (DESIGN.md section 5): the highest of the chosen lasers, at the
/// middle of the window, meets the mirror at `distance_m`; its reflection must travel parallel to
/// the x-z plane (straight ahead) and land on the floor at `target_x_m`. The mirror normal is
/// the bisector of the reversed incoming ray and the outgoing ray. Then every ray of the window
/// is traced to size the mirror and map the floor it reaches.
pub fn design(spec: &DesignSpec) -> Result<Design, ConfigError> {
    let bad = |field, reason: String| Err(ConfigError { field, reason });
    if !(spec.height_m > 0.0 && spec.height_m.is_finite()) {
        return bad("height_m", format!("{} must be positive", spec.height_m));
    }
    if !(spec.distance_m > MIN_MIRROR_DISTANCE_M && spec.distance_m.is_finite()) {
        return bad(
            "distance_m",
            format!(
                "{} must be at least {MIN_MIRROR_DISTANCE_M} m",
                spec.distance_m
            ),
        );
    }
    if !(spec.half_span_deg > 0.0 && spec.half_span_deg < 90.0) {
        return bad(
            "half_span_deg",
            format!("{} is not in (0, 90)", spec.half_span_deg),
        );
    }
    if !spec.azimuth_deg.is_finite() {
        return bad("azimuth_deg", "must be finite".into());
    }
    let rings: Vec<u16> = if spec.rings.is_empty() {
        (0..spec.elevations_deg.len() as u16).collect()
    } else {
        spec.rings.clone()
    };
    let elevation = |ring: u16| spec.elevations_deg.get(usize::from(ring)).copied();
    if let Some(ring) = rings.iter().find(|&&r| elevation(r).is_none()) {
        return bad(
            "rings",
            format!(
                "laser {ring} does not exist ({} lasers)",
                spec.elevations_deg.len()
            ),
        );
    }
    let lowest = spec
        .elevations_deg
        .iter()
        .copied()
        .fold(f64::INFINITY, f64::min);
    if lowest.is_nan() || lowest >= 0.0 {
        return bad(
            "elevations_deg",
            "no laser points below the horizon, so none sees the floor directly".into(),
        );
    }
    let nearest_direct_floor_m = spec.height_m / (-lowest).to_radians().tan();
    let target_x = spec.target_x_m.unwrap_or(nearest_direct_floor_m);
    let top = rings
        .iter()
        .filter_map(|&r| elevation(r))
        .fold(f64::NEG_INFINITY, f64::max);
    let incoming = beam(top, spec.azimuth_deg);
    let design_point = incoming * spec.distance_m;
    let target = Vector3::new(target_x, design_point.y, -spec.height_m);
    let outgoing = (target - design_point).normalize();
    if outgoing.x <= 0.0 {
        return bad(
            "target_x_m",
            format!(
                "{target_x} m is behind the mirror (at x = {:.3} m)",
                design_point.x
            ),
        );
    }
    let plane = Plane::through(design_point, outgoing - incoming);
    if plane.offset_m < MIN_MIRROR_DISTANCE_M {
        return bad(
            "distance_m",
            "the solved plane passes through the sensor".into(),
        );
    }
    let (pitch_deg, yaw_deg) = plane.pitch_yaw_deg();

    // Trace the window: size of the mirror, and the floor the folded rays reach.
    let (across, up) = plane_axes(&plane.normal);
    let steps = 64;
    let azimuths: Vec<f64> = (0..=steps)
        .map(|i| {
            spec.azimuth_deg - spec.half_span_deg
                + 2.0 * spec.half_span_deg * i as f64 / steps as f64
        })
        .collect();
    let (mut u_range, mut v_range) = (
        (f64::INFINITY, f64::NEG_INFINITY),
        (f64::INFINITY, f64::NEG_INFINITY),
    );
    let mut lines: Vec<(f64, Vec<Vector3<f64>>)> = Vec::new();
    let mut rings_on_floor = Vec::new();
    for &ring in &rings {
        let e = elevation(ring).unwrap_or_default();
        let mut line = Vec::with_capacity(azimuths.len());
        let mut all_on_floor = true;
        for &a in &azimuths {
            let d = beam(e, a);
            let Some(at) = plane.intersect(&d) else {
                return bad(
                    "half_span_deg",
                    format!("laser {ring} at {a:.1} deg runs parallel to or away from the mirror"),
                );
            };
            let offset = at - design_point;
            let (u, v) = (offset.dot(&across), offset.dot(&up));
            u_range = (u_range.0.min(u), u_range.1.max(u));
            v_range = (v_range.0.min(v), v_range.1.max(v));
            let r = plane.reflect_direction(&d);
            if r.z < -1e-9 && r.x > 0.0 {
                line.push(at + r * ((-spec.height_m - at.z) / r.z));
            } else {
                all_on_floor = false;
            }
        }
        if all_on_floor {
            rings_on_floor.push(ring);
            lines.push((e, line));
        }
    }
    lines.sort_by(|a, b| a.0.total_cmp(&b.0));
    let floor = match (lines.first(), lines.last()) {
        (Some((_, near)), Some((_, far))) => {
            let boundary: Vec<&Vector3<f64>> = near.iter().chain(far.iter().rev()).collect();
            let area = boundary
                .iter()
                .zip(boundary.iter().cycle().skip(1))
                .map(|(p, q)| p.x * q.y - q.x * p.y)
                .sum::<f64>()
                .abs()
                / 2.0;
            let points = || lines.iter().flat_map(|(_, l)| l.iter());
            let extent = |f: fn(&Vector3<f64>) -> f64| {
                points()
                    .map(f)
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                        (lo.min(v), hi.max(v))
                    })
            };
            let ((x_min_m, x_max_m), (y_min_m, y_max_m)) = (extent(|p| p.x), extent(|p| p.y));
            Some(Footprint {
                x_min_m,
                x_max_m,
                y_min_m,
                y_max_m,
                area_m2: area,
            })
        }
        _ => None,
    };
    let centre = design_point
        + across * ((u_range.0 + u_range.1) / 2.0)
        + up * ((v_range.0 + v_range.1) / 2.0);
    let (width_m, height_m) = (u_range.1 - u_range.0, v_range.1 - v_range.0);
    let wrap = |a: f64| (a + 180.0).rem_euclid(360.0) - 180.0;
    Ok(Design {
        plane,
        pitch_deg,
        yaw_deg,
        nearest_direct_floor_m,
        design_point_m: design_point,
        target_m: target,
        centre_m: centre,
        width_m,
        height_m,
        reflective_area_m2: width_m * height_m,
        rings_on_floor,
        floor,
        config: MirrorConfig {
            name: format!("mirror_{:.0}", wrap(spec.azimuth_deg)),
            point_m: centre.into(),
            normal: plane.normal.into(),
            rings: spec.rings.clone(),
            azimuth_min_deg: wrap(spec.azimuth_deg - spec.half_span_deg),
            azimuth_max_deg: wrap(spec.azimuth_deg + spec.half_span_deg),
        },
    })
}

/// Why a calibration could not be made.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CalibrationError {
    #[error("need at least one target position, got none")]
    NoObservations,
    #[error("observation {0}: the direct and mirrored target are {1:.1} mm apart; a target must be seen at two distinct places")]
    Degenerate(usize, f64),
    #[error("observation {0} is not finite")]
    NotFinite(usize),
    #[error("the solved plane passes through the sensor")]
    ThroughSensor,
}

/// A calibrated mirror plane and how well it explains the observations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    pub plane: Plane,
    /// Root mean square distance between each target reflected back and where it was seen
    /// directly.
    pub rms_m: f64,
}

/// Estimates a mirror plane from a target seen both directly (`direct`, its true position) and
/// through the mirror (`mirrored`, where the sensor places its image), at one or more positions.
/// Each pair alone fixes a plane, the perpendicular bisector of the two; with several the plane
/// minimising the distance between each reflected image and its direct sighting is found by
/// Gauss-Newton over the normal's elevation and azimuth and the offset.
pub fn calibrate(pairs: &[(Vector3<f64>, Vector3<f64>)]) -> Result<Calibration, CalibrationError> {
    if pairs.is_empty() {
        return Err(CalibrationError::NoObservations);
    }
    let mut sum = Vector3::zeros();
    for (i, (direct, mirrored)) in pairs.iter().enumerate() {
        if !(direct.iter().chain(mirrored.iter()).all(|v| v.is_finite())) {
            return Err(CalibrationError::NotFinite(i));
        }
        let apart = (direct - mirrored).norm();
        if apart < 0.01 {
            return Err(CalibrationError::Degenerate(i, apart * 1e3));
        }
        sum += direct - mirrored;
    }
    let normal = sum.normalize();
    let offset = -pairs
        .iter()
        .map(|(p, q)| normal.dot(&((p + q) / 2.0)))
        .sum::<f64>()
        / pairs.len() as f64;
    let start = Plane {
        normal,
        offset_m: offset,
    };
    let (pitch, yaw) = start.pitch_yaw_deg();
    let mut params = Vector3::new(pitch.to_radians(), yaw.to_radians(), offset);
    let plane_of =
        |x: &Vector3<f64>| Plane::from_pitch_yaw(x[0].to_degrees(), x[1].to_degrees(), x[2]);
    let residuals = |x: &Vector3<f64>| -> Vec<f64> {
        let plane = plane_of(x);
        pairs
            .iter()
            .flat_map(|(p, q)| {
                let r = plane.reflect(q) - p;
                [r.x, r.y, r.z]
            })
            .collect()
    };
    for _ in 0..20 {
        let r = residuals(&params);
        let mut jt_j = Matrix3::zeros();
        let mut jt_r = Vector3::zeros();
        let h = 1e-7;
        let columns: Vec<Vec<f64>> = (0..3)
            .map(|k| {
                let mut up = params;
                let mut down = params;
                up[k] += h;
                down[k] -= h;
                residuals(&up)
                    .iter()
                    .zip(residuals(&down))
                    .map(|(a, b)| (a - b) / (2.0 * h))
                    .collect()
            })
            .collect();
        for i in 0..r.len() {
            let row = Vector3::new(columns[0][i], columns[1][i], columns[2][i]);
            jt_j += row * row.transpose();
            jt_r += row * r[i];
        }
        // A touch of damping keeps one observation (a rank-deficient problem in pitch/yaw for
        // directions along the normal) well posed.
        let damped = jt_j + Matrix3::identity() * 1e-12;
        let Some(step) = damped.lu().solve(&(-jt_r)) else {
            break;
        };
        params += step;
        if step.norm() < 1e-12 {
            break;
        }
    }
    let plane = Plane::through(
        -plane_of(&params).normal * plane_of(&params).offset_m,
        plane_of(&params).normal,
    );
    if plane.offset_m < MIN_MIRROR_DISTANCE_M {
        return Err(CalibrationError::ThroughSensor);
    }
    let r = residuals(&params);
    let rms_m = (r.iter().map(|v| v * v).sum::<f64>() / pairs.len() as f64).sqrt();
    Ok(Calibration { plane, rms_m })
}

/// The centre of a sphere of known radius from a range sensor's returns on it (points in the
/// sensor's frame, each measured along the ray from the origin).
///
/// A plain fit of the distance to the surface is biased under range noise: on a cap seen at a
/// grazing angle, noise along the rays pushes points outwards more than inwards and the centre is
/// pulled towards the sensor by millimetres, which a mirror calibration would inherit. So that
/// fit only starts a second one on what the sensor measures: the range along each ray, against
/// where that ray meets the sphere (or, for a ray that misses it, how far it passes outside).
pub fn fit_sphere(points: &[Vector3<f64>], radius_m: f64) -> Option<Vector3<f64>> {
    if points.len() < 4 || radius_m.is_nan() || radius_m <= 0.0 {
        return None;
    }
    let centroid = points.iter().sum::<Vector3<f64>>() / points.len() as f64;
    // The sensor sees the near cap; the centre lies further along the view.
    let mut centre = centroid + centroid.normalize() * (radius_m / 2.0);
    gauss_newton(&mut centre, 50, |c| {
        points.iter().filter_map(move |p| {
            let offset = p - c;
            let distance = offset.norm();
            (distance > 1e-9).then(|| (-offset / distance, distance - radius_m))
        })
    })?;
    let range_residual = |p: &Vector3<f64>, c: &Vector3<f64>| -> f64 {
        let range = p.norm();
        let d = p / range;
        let along = d.dot(c);
        let miss_squared = c.norm_squared() - along * along;
        let discriminant = radius_m * radius_m - miss_squared;
        if discriminant >= 0.0 {
            range - (along - discriminant.sqrt())
        } else {
            miss_squared.sqrt() - radius_m
        }
    };
    gauss_newton(&mut centre, 30, |c| {
        let h = 1e-7;
        points.iter().map(move |p| {
            let r = range_residual(p, &c);
            let gradient = Vector3::from_fn(|k, _| {
                let mut moved = c;
                moved[k] += h;
                (range_residual(p, &moved) - r) / h
            });
            (gradient, r)
        })
    })?;
    centre.iter().all(|v| v.is_finite()).then_some(centre)
}

/// Minimises the sum of squared residuals over a 3-vector, given each residual with its
/// gradient; stops when a step is under a nanometre. `None` if the problem is singular.
fn gauss_newton<I>(
    x: &mut Vector3<f64>,
    iterations: usize,
    terms: impl Fn(Vector3<f64>) -> I,
) -> Option<()>
where
    I: Iterator<Item = (Vector3<f64>, f64)>,
{
    for _ in 0..iterations {
        let (mut jt_j, mut jt_r) = (Matrix3::zeros(), Vector3::zeros());
        for (j, r) in terms(*x) {
            jt_j += j * j.transpose();
            jt_r += j * r;
        }
        let step = jt_j.lu().solve(&(-jt_r))?;
        *x += step;
        if step.norm() < 1e-9 {
            break;
        }
    }
    Some(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vlp16() -> Vec<f64> {
        (0..16).map(|i| -15.0 + 2.0 * f64::from(i)).collect()
    }

    fn spec(azimuth_deg: f64) -> DesignSpec {
        DesignSpec {
            height_m: 0.31,
            elevations_deg: vlp16(),
            rings: Vec::new(),
            azimuth_deg,
            distance_m: 0.25,
            half_span_deg: 25.0,
            target_x_m: None,
        }
    }

    #[test]
    fn reflection_is_an_involution_and_keeps_the_plane() {
        let plane = Plane::through(Vector3::new(-0.2, 0.1, 0.0), Vector3::new(1.0, -0.3, -0.4));
        assert!(plane.offset_m > 0.0);
        let p = Vector3::new(0.3, -0.7, 0.2);
        assert!((plane.reflect(&plane.reflect(&p)) - p).norm() < 1e-12);
        let on = Vector3::new(-0.2, 0.1, 0.0);
        assert!((plane.reflect(&on) - on).norm() < 1e-12);
        let (pitch, yaw) = plane.pitch_yaw_deg();
        let again = Plane::from_pitch_yaw(pitch, yaw, plane.offset_m);
        assert!((again.normal - plane.normal).norm() < 1e-12);
    }

    #[test]
    fn the_design_ray_goes_straight_ahead_and_lands_where_the_direct_view_begins() {
        let d = design(&spec(135.0)).unwrap();
        let nearest = 0.31 / 15f64.to_radians().tan();
        assert!((d.nearest_direct_floor_m - nearest).abs() < 1e-12);
        let top = beam(15.0, 135.0);
        let at = d.plane.intersect(&top).unwrap();
        assert!((at - d.design_point_m).norm() < 1e-9);
        let out = d.plane.reflect_direction(&top);
        assert!(out.y.abs() < 1e-12, "parallel to the x-z plane: {out:?}");
        let landing = at + out * ((-0.31 - at.z) / out.z);
        assert!((landing.x - nearest).abs() < 1e-9 && (landing.y - at.y).abs() < 1e-9);
        // Every laser's folded rays reach the floor here, over an area that holds the landing.
        let floor = d.floor.unwrap();
        assert_eq!(d.rings_on_floor.len(), 16);
        assert!(floor.x_min_m < landing.x && landing.x < floor.x_max_m);
        assert!(floor.y_min_m < landing.y && landing.y < floor.y_max_m);
        assert!(floor.area_m2 > 0.05);
        assert!(d.width_m > 0.0 && d.height_m > 0.0);
        // The mirror built from the design unfolds exactly what it folds.
        let mirror = Mirror::new(&d.config).unwrap();
        let measured = top * ((at.norm()) + (landing - at).norm());
        let (true_point, folded) = unfold(&[mirror], 15, measured);
        assert!(folded);
        assert!(
            (true_point - landing).norm() < 1e-9,
            "{true_point:?} vs {landing:?}"
        );
    }

    #[test]
    fn a_mirror_covers_only_its_lasers_and_window_and_what_lies_beyond_it() {
        let mut config = design(&spec(-135.0)).unwrap().config;
        config.rings = vec![0, 1, 2];
        let mirror = Mirror::new(&config).unwrap();
        let behind = beam(-15.0, -135.0) * 2.0;
        assert!(mirror.unfold(0, &behind).is_some());
        assert!(
            mirror.unfold(5, &behind).is_none(),
            "ring 5 is not configured"
        );
        assert!(
            mirror.unfold(0, &(beam(-15.0, 135.0) * 2.0)).is_none(),
            "other side"
        );
        assert!(
            mirror.unfold(0, &(beam(-15.0, -135.0) * 0.05)).is_none(),
            "in front of it"
        );
        // A window through 180 deg wraps.
        config.azimuth_min_deg = 170.0;
        config.azimuth_max_deg = -170.0;
        let wrapped = Mirror::new(&config).unwrap();
        assert!(
            wrapped.covers(0, 179f64.to_radians()) && wrapped.covers(0, (-175f64).to_radians())
        );
        assert!(!wrapped.covers(0, 0.0));
    }

    #[test]
    fn impossible_mirrors_are_rejected_naming_the_field() {
        let config = design(&spec(135.0)).unwrap().config;
        let through_sensor = MirrorConfig {
            point_m: [0.001, 0.0, 0.0],
            ..config.clone()
        };
        assert_eq!(
            Mirror::new(&through_sensor).unwrap_err().field,
            "mirrors.point_m"
        );
        let flat = MirrorConfig {
            normal: [0.0, 0.0, 0.0],
            ..config.clone()
        };
        assert_eq!(Mirror::new(&flat).unwrap_err().field, "mirrors.normal");
        let nan = MirrorConfig {
            normal: [f64::NAN, 0.0, 1.0],
            ..config.clone()
        };
        assert_eq!(Mirror::new(&nan).unwrap_err().field, "mirrors.normal");
        let ring = MirrorConfig {
            rings: vec![200],
            ..config.clone()
        };
        assert_eq!(Mirror::new(&ring).unwrap_err().field, "mirrors.rings");
        let empty = MirrorConfig {
            azimuth_max_deg: config.azimuth_min_deg,
            ..config
        };
        assert_eq!(
            Mirror::new(&empty).unwrap_err().field,
            "mirrors.azimuth_max_deg"
        );
        assert_eq!(
            design(&DesignSpec {
                height_m: -0.3,
                ..spec(135.0)
            })
            .unwrap_err()
            .field,
            "height_m"
        );
        assert_eq!(
            design(&DesignSpec {
                distance_m: 0.0,
                ..spec(135.0)
            })
            .unwrap_err()
            .field,
            "distance_m"
        );
        assert_eq!(
            design(&DesignSpec {
                rings: vec![16],
                ..spec(135.0)
            })
            .unwrap_err()
            .field,
            "rings"
        );
    }

    #[test]
    fn calibration_recovers_a_plane_from_direct_and_mirrored_sightings() {
        let truth = Plane::through(
            Vector3::new(-0.15, 0.2, 0.02),
            Vector3::new(0.8, -0.2, -0.5),
        );
        let targets = [
            Vector3::new(0.9, 0.3, -0.2),
            Vector3::new(1.1, 0.1, -0.25),
            Vector3::new(0.8, 0.45, -0.22),
        ];
        let pairs: Vec<_> = targets.iter().map(|p| (*p, truth.reflect(p))).collect();
        let c = calibrate(&pairs).unwrap();
        assert!((c.plane.normal - truth.normal).norm() < 1e-9);
        assert!((c.plane.offset_m - truth.offset_m).abs() < 1e-9 && c.rms_m < 1e-9);
        // One sighting alone fixes the plane (the perpendicular bisector).
        let one = calibrate(&pairs[..1]).unwrap();
        assert!((one.plane.normal - truth.normal).norm() < 1e-9);
        assert_eq!(calibrate(&[]), Err(CalibrationError::NoObservations));
        assert!(matches!(
            calibrate(&[(targets[0], targets[0])]),
            Err(CalibrationError::Degenerate(0, _))
        ));
    }

    #[test]
    fn a_sphere_centre_comes_back_from_its_near_cap() {
        let centre = Vector3::new(1.0, 0.2, -0.2);
        let radius = 0.12;
        // The cap facing the sensor: points whose normals face the origin.
        let mut points = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                let (theta, phi) = (f64::from(i) * 0.157, f64::from(j) * 0.314);
                let n = Vector3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                );
                let p = centre + n * radius;
                if n.dot(&(-p)) > 0.0 {
                    points.push(p);
                }
            }
        }
        let fitted = fit_sphere(&points, radius).unwrap();
        assert!((fitted - centre).norm() < 1e-6, "{fitted:?}");
        assert_eq!(fit_sphere(&points[..3], radius), None);
    }
}
