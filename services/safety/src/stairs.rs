//! Stair geometry ahead (DESIGN.md section 5): step height, step depth, slope and the distance
//! to the first edge, from a multi-beam LiDAR's points in the base frame (seen directly or
//! through mirrors, once unfolded).
//!
//! See [`measure`] for the method, and [`describe`] for the words.

use lidarfleet_proto::sensors::Point;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StairGeometry {
    pub going_up: bool,
    pub step_height_m: f64,
    pub step_depth_m: f64,
    /// Rise over run, in degrees.
    pub slope_deg: f64,
    /// Along x from the base origin to the first edge (the first riser going up, the end of the
    /// floor going down).
    pub first_edge_m: f64,
    /// Levels (treads, the floor included) that were measured.
    pub levels_seen: usize,
}

fn mean(values: impl Iterator<Item = f64> + Clone) -> f64 {
    let n = values.clone().count().max(1) as f64;
    values.sum::<f64>() / n
}

fn median(mut values: Vec<f64>) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    values.sort_by(f64::total_cmp);
    Some(values[values.len() / 2])
}

/// Merges sorted values closer than `gap` into their means.
fn merge(mut values: Vec<f64>, gap: f64) -> Vec<f64> {
    values.sort_by(f64::total_cmp);
    let mut groups: Vec<Vec<f64>> = Vec::new();
    for v in values {
        match groups.last_mut() {
            Some(g) if v - g[g.len() - 1] < gap => g.push(v),
            _ => groups.push(vec![v]),
        }
    }
    groups
        .into_iter()
        .map(|g| mean(g.iter().copied()))
        .collect()
}

/// Consecutive differences.
fn steps(sorted: &[f64]) -> Vec<f64> {
    sorted.windows(2).map(|w| (w[1] - w[0]).abs()).collect()
}

/// The profile (sorted by x) cut into runs of points less than 4 cm apart in x, each with
/// whether it is vertical: several lasers' points at one x spanning more than 3 cm in height
/// (a riser, or a wall facing the sensor).
fn vertical_runs(profile: &[(f64, f64)]) -> impl Iterator<Item = (&[(f64, f64)], bool)> {
    let mut start = 0;
    std::iter::from_fn(move || {
        if start >= profile.len() {
            return None;
        }
        let mut end = start + 1;
        while end < profile.len() && profile[end].0 - profile[end - 1].0 < 0.04 {
            end += 1;
        }
        let run = &profile[start..end];
        start = end;
        let (lo, hi) = run
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p.1), hi.max(p.1))
            });
        Some((run, run.len() >= 2 && hi - lo > 0.03))
    })
}

/// Least-squares slope of `y` on `x`.
fn slope(samples: &[(f64, f64)]) -> Option<f64> {
    let mx = mean(samples.iter().map(|s| s.0));
    let my = mean(samples.iter().map(|s| s.1));
    let var: f64 = samples.iter().map(|s| (s.0 - mx).powi(2)).sum();
    (samples.len() >= 2 && var > 1e-9)
        .then(|| samples.iter().map(|s| (s.0 - mx) * (s.1 - my)).sum::<f64>() / var)
}

/// The stair ahead within `half_width_m` of the path and `max_ahead_m`, if the points show one.
///
/// Each laser's points in the corridor are reduced to one profile point, the median `x` and
/// `z` of its dominant surface (range noise moves single points by centimetres; a median of a
/// few hundred, by millimetres). Going up, the sensor sees the risers: profile points of
/// different lasers at the same `x` (within 4 cm) but different heights are one riser; the
/// depth is the spacing of the risers, the first riser the first edge, and the height the depth
/// times the slope of the profile (a line through all profile points, which lie along the
/// stair's pitch). Going down, it sees only treads, at heights that are multiples of the step:
/// the height is their spacing, and the depth the slope of the farthest profile point of each
/// tread against its index; the first edge is where the floor's profile ends.
pub fn measure(points: &[Point], half_width_m: f64, max_ahead_m: f64) -> Option<StairGeometry> {
    let mut rings: Vec<Vec<[f64; 3]>> = Vec::new();
    for p in points {
        let (x, y, z) = (f64::from(p.x_m), f64::from(p.y_m), f64::from(p.z_m));
        if x > 0.0 && x <= max_ahead_m && y.abs() <= half_width_m && z.abs() < 3.0 {
            let ring = usize::from(p.ring);
            if rings.len() <= ring {
                rings.resize(ring + 1, Vec::new());
            }
            rings[ring].push([x, y, z]);
        }
    }
    let mut profile: Vec<(f64, f64)> = Vec::new();
    for line in rings.iter().filter(|l| l.len() >= 8) {
        let z_mid = median(line.iter().map(|p| p[2]).collect())?;
        let surface: Vec<&[f64; 3]> = line
            .iter()
            .filter(|p| (p[2] - z_mid).abs() <= 0.03)
            .collect();
        if surface.len() >= 8 {
            profile.push((
                median(surface.iter().map(|p| p[0]).collect())?,
                median(surface.iter().map(|p| p[2]).collect())?,
            ));
        }
    }
    profile.sort_by(|a, b| a.0.total_cmp(&b.0));
    let going_down = profile.iter().any(|p| p.1 < -0.05);
    let going_up = !going_down && profile.iter().any(|p| p.1 > 0.05);
    if going_up {
        // Risers: profile points of several lasers at one x.
        let risers: Vec<f64> = vertical_runs(&profile)
            .filter(|(_, vertical)| *vertical)
            .map(|(run, _)| mean(run.iter().map(|p| p.0)))
            .collect();
        let depth = median(steps(&risers))?;
        let rise_per_m = slope(
            &profile
                .iter()
                .copied()
                .filter(|p| p.1 > 0.02)
                .collect::<Vec<_>>(),
        )?;
        let height = rise_per_m * depth;
        Some(StairGeometry {
            going_up: true,
            step_height_m: height,
            step_depth_m: depth,
            slope_deg: rise_per_m.atan().to_degrees(),
            first_edge_m: *risers.first()?,
            levels_seen: risers.len(),
        })
    } else if going_down {
        // Walls facing the sensor (the far side of a stairwell) are vertical runs: not treads.
        let treads: Vec<(f64, f64)> = vertical_runs(&profile)
            .filter(|(_, vertical)| !*vertical)
            .flat_map(|(run, _)| run.iter().copied())
            .collect();
        let levels = merge(
            treads.iter().map(|p| -p.1).filter(|d| *d > 0.05).collect(),
            0.04,
        );
        // The step: the smallest spacing between levels (the floor is level 0), refined over
        // every level by its whole number of steps down.
        let mut with_floor = levels.clone();
        with_floor.insert(0, 0.0);
        let first = steps(&with_floor)
            .into_iter()
            .filter(|d| *d > 0.05)
            .fold(f64::INFINITY, f64::min);
        if !first.is_finite() {
            return None;
        }
        let counts: Vec<f64> = levels
            .iter()
            .map(|l| (l / first).round().max(1.0))
            .collect();
        let height = levels.iter().sum::<f64>() / counts.iter().sum::<f64>();
        let first_below = treads
            .iter()
            .filter(|p| p.1 < -0.05)
            .map(|p| p.0)
            .fold(f64::INFINITY, f64::min);
        let floor_end = treads
            .iter()
            .filter(|p| p.1.abs() <= 0.03 && p.0 < first_below)
            .map(|p| p.0)
            .fold(f64::NEG_INFINITY, f64::max);
        // Farthest profile point per tread; the deepest level is the bottom's floor, which has
        // no far edge, when more than two levels were seen.
        let mut farthest: Vec<(f64, f64)> = Vec::new();
        for p in treads.iter().filter(|p| p.1 < -0.05) {
            let k = (-p.1 / height).round();
            match farthest.iter_mut().find(|f| f.0 == k) {
                Some(f) => f.1 = f.1.max(p.0),
                None => farthest.push((k, p.0)),
            }
        }
        farthest.sort_by(|a, b| a.0.total_cmp(&b.0));
        if farthest.len() > 2 {
            farthest.pop();
        }
        if floor_end.is_finite() && farthest.len() < 2 {
            farthest.insert(0, (0.0, floor_end));
        }
        let depth = slope(&farthest)?;
        let first_edge = if floor_end.is_finite() {
            floor_end
        } else {
            farthest[0].1 - farthest[0].0 * depth
        };
        Some(StairGeometry {
            going_up: false,
            step_height_m: height,
            step_depth_m: depth,
            slope_deg: height.atan2(depth).to_degrees(),
            first_edge_m: first_edge,
            levels_seen: levels.len() + 1,
        })
    } else {
        None
    }
}

/// The stair in words, for alerts: "Stair going up 150 cm ahead: steps 17 cm high, 28 cm deep,
/// 31 deg."
pub fn describe(g: &StairGeometry, front_m: f64) -> String {
    format!(
        "Stair going {} {} cm ahead: steps {} cm high, {} cm deep, {:.0} deg.",
        if g.going_up { "up" } else { "down" },
        ((g.first_edge_m - front_m).max(0.0) * 100.0).round(),
        (g.step_height_m * 100.0).round(),
        (g.step_depth_m * 100.0).round(),
        g.slope_deg
    )
}
