//! The map's distance field, precomputed once per map.

use lidarfleet_formats::rosmap::{distance_field, Cell, OccupancyMap};

use crate::orientation::WallOrientations;

/// Where a map's walls are, within its occupied cells.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Walls {
    /// Inside them: a map built from laser hits (`lidarfleet map build`, SLAM), where a cell is
    /// occupied because returns fell in it, on average at its centre. Zero at the centre of a
    /// wall's outermost occupied cell, half a cell's slope to the next free cell's centre.
    #[default]
    InCells,
    /// At their faces: a map whose occupied cells are solid (drawn plans, and the simulator,
    /// which casts its rays against the cells' faces). Zero at the faces and rising on both
    /// sides, so that returns are not pulled half a cell into their walls: a pull that does not
    /// cancel where the robot sees its walls unevenly, and biased the office's heading by
    /// 0.5 deg.
    AtFaces,
}

#[derive(Debug, Clone)]
pub struct DistanceField {
    walls: Walls,
    width: usize,
    height: usize,
    resolution_m: f64,
    inverse_resolution: f64,
    origin: [f64; 2],
    /// Metres from each cell centre to the nearest occupied cell's face, capped; occupied
    /// cells hold minus half a cell, so that between cell centres the field crosses zero at the
    /// faces (see [`Self::sample_surface`]).
    distance_m: Vec<f32>,
    cap_m: f32,
    /// The cells the map never observed (unknown: neither free nor occupied).
    unobserved: Vec<bool>,
    /// How far from a wall a point in an unobserved cell may still be matched to it.
    unobserved_margin_m: f64,
    /// The directions the map's walls run in, if they keep to a few.
    orientations: Option<WallOrientations>,
    /// Per cell on or beside a wall: which way the wall's side the map saw faces
    /// ([`facing`]); zero elsewhere.
    facing: Vec<[i8; 2]>,
}

/// What the map says of a point: how far the nearest wall's surface is and its gradient, or
/// that it cannot say (a cell it never observed, beyond the margin from its walls), or that
/// the point is outside it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Surface {
    At(f64, [f64; 2]),
    CannotSay,
    Outside,
}

/// A point in a cell the map never observed, further than this from a wall, is not matched:
/// the map does not know what is there. Two cells at the usual 0.05 m, which keeps returns
/// from a wall's far side (range noise, a pose a little off) pulling towards it.
const UNOBSERVED_MARGIN_M: f64 = 0.1;

/// A wall's free cells must lie this much to one side of it ([`facing`]'s length) for it to
/// count as seen from that side only.
const FACING_STRENGTH: f64 = 0.5;

/// A beam strikes a wall's unseen side where it runs within 73 deg of the way the seen side
/// faces (the cosine); at grazing angles the side is left undecided.
const FACING_COSINE: f64 = 0.3;

impl DistanceField {
    /// From a map built from laser hits ([`Walls::InCells`]); distances are capped at `cap_m`
    /// (nothing further is a match anyway). Unknown cells count as free in the distances; see
    /// [`Self::sample_surface`] for how they are matched.
    pub fn new(map: &OccupancyMap, cap_m: f64) -> Self {
        Self::with_walls(map, cap_m, Walls::InCells)
    }

    pub fn with_walls(map: &OccupancyMap, cap_m: f64, walls: Walls) -> Self {
        let occupied: Vec<bool> = map.cells.iter().map(|c| *c == Cell::Occupied).collect();
        let cells = distance_field(&occupied, map.width, map.height);
        Self {
            walls,
            width: map.width,
            height: map.height,
            resolution_m: map.resolution_m,
            inverse_resolution: 1.0 / map.resolution_m,
            origin: [map.origin_x_m, map.origin_y_m],
            // From a cell centre to the nearest occupied cell's near face, not its centre: a scan
            // hits a wall's face, so this removes a half-cell bias along every wall's normal.
            distance_m: cells
                .into_iter()
                .map(|d| ((d - 0.5) * map.resolution_m).min(cap_m) as f32)
                .collect(),
            cap_m: cap_m as f32,
            unobserved: map.cells.iter().map(|c| *c == Cell::Unknown).collect(),
            unobserved_margin_m: UNOBSERVED_MARGIN_M.max(map.resolution_m),
            orientations: WallOrientations::of_map(map),
            facing: facing(map),
        }
    }

    /// Whether a return at (x, y), `distance_m` from the nearest wall's surface (whose field
    /// has `gradient` there), reached by a beam running along the unit vector `beam`, would
    /// have struck that wall on a side the map never saw: the side it saw faces the way the
    /// beam runs. A wall between a corridor the map's scans drove and a room they never
    /// entered is known from the corridor only; a return from its room side, a wall's width
    /// away, matched to it pulls the pose that width towards the corridor.
    pub fn strikes_unseen_side(
        &self,
        x_m: f64,
        y_m: f64,
        distance_m: f64,
        gradient: [f64; 2],
        beam: [f64; 2],
    ) -> bool {
        let norm = (gradient[0] * gradient[0] + gradient[1] * gradient[1]).sqrt();
        if norm < 1e-6 {
            return false;
        }
        // Half a cell into the wall from its surface, where its occupied cells are.
        let depth = (distance_m + 0.5 * self.resolution_m) / norm;
        let (u, v) = (
            (x_m - gradient[0] * depth - self.origin[0]) * self.inverse_resolution,
            (y_m - gradient[1] * depth - self.origin[1]) * self.inverse_resolution,
        );
        if !(u >= 0.0 && v >= 0.0) || u as usize >= self.width || v as usize >= self.height {
            return false;
        }
        let [fx, fy] = self.facing[v as usize * self.width + u as usize].map(f64::from);
        let (fx, fy) = (fx / 127.0, fy / 127.0);
        let strength = (fx * fx + fy * fy).sqrt();
        strength > FACING_STRENGTH && fx * beam[0] + fy * beam[1] > FACING_COSINE * strength
    }

    /// The distance to the nearest wall at (x, y) and its gradient, bilinear between cell
    /// centres, zero from an occupied cell's centre on; `None` outside the map. What the
    /// global search scores a place by.
    pub fn sample(&self, x_m: f64, y_m: f64) -> Option<(f64, [f64; 2])> {
        self.bilinear(x_m, y_m, |d| d.max(0.0))
    }

    /// The distance to the nearest wall's surface at (x, y) and its gradient, as the map's
    /// [`Walls`] place it: what ICP matches against. `None` outside the map, and where the map
    /// cannot say: in a cell it never observed, beyond a margin from its walls. A scan sees
    /// much the map's own scans did not (rooms they never entered, what lay behind a door then
    /// shut); pulled to the nearest mapped wall, those returns bias the fit, and on the Intel
    /// log's half split they were a quarter of its failures.
    pub fn sample_surface(&self, x_m: f64, y_m: f64) -> Option<(f64, [f64; 2])> {
        match self.surface(x_m, y_m) {
            Surface::At(d, g) => Some((d, g)),
            Surface::CannotSay | Surface::Outside => None,
        }
    }

    /// [`Self::sample_surface`], saying why there is no distance where there is none.
    pub fn surface(&self, x_m: f64, y_m: f64) -> Surface {
        let sampled = match self.walls {
            Walls::InCells => self.sample(x_m, y_m),
            Walls::AtFaces => self.bilinear(x_m, y_m, |d| d).map(|(d, g)| {
                if d < 0.0 {
                    (-d, [-g[0], -g[1]])
                } else {
                    (d, g)
                }
            }),
        };
        match sampled {
            None => Surface::Outside,
            Some((d, _)) if self.cannot_say(x_m, y_m, d) => Surface::CannotSay,
            Some((d, g)) => Surface::At(d, g),
        }
    }

    /// Whether a point at (x, y), `distance_m` from the nearest wall, lies where the map cannot
    /// say what is there: in a cell it never observed, beyond the margin from its walls.
    pub fn cannot_say(&self, x_m: f64, y_m: f64, distance_m: f64) -> bool {
        distance_m > self.unobserved_margin_m && self.is_unobserved(x_m, y_m)
    }

    /// Whether (x, y) lies in a cell the map never observed (or outside it).
    pub fn is_unobserved(&self, x_m: f64, y_m: f64) -> bool {
        let (u, v) = (
            (x_m - self.origin[0]) * self.inverse_resolution,
            (y_m - self.origin[1]) * self.inverse_resolution,
        );
        if !(u >= 0.0 && v >= 0.0) {
            return true;
        }
        let (i, j) = (u as usize, v as usize);
        i >= self.width || j >= self.height || self.unobserved[j * self.width + i]
    }

    fn bilinear(&self, x_m: f64, y_m: f64, value: impl Fn(f64) -> f64) -> Option<(f64, [f64; 2])> {
        let inverse = self.inverse_resolution;
        let (u, v) = (
            (x_m - self.origin[0]) * inverse - 0.5,
            (y_m - self.origin[1]) * inverse - 0.5,
        );
        if !(u >= 0.0 && v >= 0.0) {
            return None;
        }
        // Truncation is the floor here (u, v >= 0), without `f64::floor`'s libm call.
        let (i, j) = (u as usize, v as usize);
        if i >= self.width.saturating_sub(1) || j >= self.height.saturating_sub(1) {
            return None;
        }
        let (fu, fv) = (u - i as f64, v - j as f64);
        let at = |i: usize, j: usize| value(f64::from(self.distance_m[j * self.width + i]));
        let (d00, d10, d01, d11) = (at(i, j), at(i + 1, j), at(i, j + 1), at(i + 1, j + 1));
        let d = d00 * (1.0 - fu) * (1.0 - fv)
            + d10 * fu * (1.0 - fv)
            + d01 * (1.0 - fu) * fv
            + d11 * fu * fv;
        let gx = ((d10 - d00) * (1.0 - fv) + (d11 - d01) * fv) * inverse;
        let gy = ((d01 - d00) * (1.0 - fu) + (d11 - d10) * fu) * inverse;
        Some((d, [gx, gy]))
    }

    /// The distance at cell (column, row)'s centre (0 in occupied cells).
    pub fn at_cell(&self, column: usize, row: usize) -> f64 {
        f64::from(self.distance_m[row * self.width + column]).max(0.0)
    }

    /// The directions the map's walls run in, if they keep to a few.
    pub fn orientations(&self) -> Option<&WallOrientations> {
        self.orientations.as_ref()
    }

    pub fn resolution_m(&self) -> f64 {
        self.resolution_m
    }

    pub fn cap_m(&self) -> f64 {
        f64::from(self.cap_m)
    }
}

/// Which way each wall faces in `map`: for an occupied cell, the mean of the unit directions
/// from it to the free cells within 3 cells (zero where none is free; short where they lie on
/// both sides, a wall seen from both), spread to the cells around it (the strongest of their
/// 3 x 3), so that a point near a wall's surface finds it in one lookup; in 127ths, two bytes a
/// cell.
fn facing(map: &OccupancyMap) -> Vec<[i8; 2]> {
    let (width, height) = (map.width, map.height);
    let at = |i: isize, j: isize| -> Option<Cell> {
        (i >= 0 && j >= 0 && (i as usize) < width && (j as usize) < height)
            .then(|| map.get(i as usize, j as usize))
    };
    let mut own = Vec::new();
    const REACH: isize = 3;
    for j in 0..height as isize {
        for i in 0..width as isize {
            if at(i, j) != Some(Cell::Occupied) {
                continue;
            }
            let (mut sx, mut sy, mut free) = (0.0f64, 0.0f64, 0usize);
            for dj in -REACH..=REACH {
                for di in -REACH..=REACH {
                    if at(i + di, j + dj) == Some(Cell::Free) {
                        let r = ((di * di + dj * dj) as f64).sqrt();
                        sx += di as f64 / r;
                        sy += dj as f64 / r;
                        free += 1;
                    }
                }
            }
            if free > 0 {
                let scaled = |v: f64| (127.0 * v / free as f64).round() as i8;
                own.push((i, j, [scaled(sx), scaled(sy)]));
            }
        }
    }
    let mut out = vec![[0i8; 2]; width * height];
    let strength = |f: [i8; 2]| i32::from(f[0]).pow(2) + i32::from(f[1]).pow(2);
    for (i, j, f) in own {
        for dj in -1..=1 {
            for di in -1..=1 {
                if at(i + di, j + dj).is_some() {
                    let k = (j + dj) as usize * width + (i + di) as usize;
                    if strength(f) > strength(out[k]) {
                        out[k] = f;
                    }
                }
            }
        }
    }
    out
}
