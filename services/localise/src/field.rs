//! The map's distance field, precomputed once per map.

use lidarfleet_formats::rosmap::{distance_field, Cell, OccupancyMap};

#[derive(Debug, Clone)]
pub struct DistanceField {
    width: usize,
    height: usize,
    resolution_m: f64,
    origin: [f64; 2],
    /// Metres from each cell centre to the nearest occupied cell's face, capped.
    distance_m: Vec<f32>,
    cap_m: f32,
}

impl DistanceField {
    /// From a map; distances are capped at `cap_m` (nothing further is a match anyway).
    /// Unknown cells count as free.
    pub fn new(map: &OccupancyMap, cap_m: f64) -> Self {
        let occupied: Vec<bool> = map.cells.iter().map(|c| *c == Cell::Occupied).collect();
        let cells = distance_field(&occupied, map.width, map.height);
        Self {
            width: map.width,
            height: map.height,
            resolution_m: map.resolution_m,
            origin: [map.origin_x_m, map.origin_y_m],
            // From a cell centre to the nearest occupied cell's near face, not its centre: a scan
            // hits a wall's face, so this removes a half-cell bias along every wall's normal.
            distance_m: cells
                .into_iter()
                .map(|d| ((d - 0.5).max(0.0) * map.resolution_m).min(cap_m) as f32)
                .collect(),
            cap_m: cap_m as f32,
        }
    }

    /// The distance to the nearest wall at (x, y) and its gradient, bilinear between cell
    /// centres; `None` outside the map.
    pub fn sample(&self, x_m: f64, y_m: f64) -> Option<(f64, [f64; 2])> {
        let r = self.resolution_m;
        let (u, v) = (
            (x_m - self.origin[0]) / r - 0.5,
            (y_m - self.origin[1]) / r - 0.5,
        );
        if !(u >= 0.0 && v >= 0.0) {
            return None;
        }
        let (i, j) = (u.floor() as usize, v.floor() as usize);
        if i + 1 >= self.width || j + 1 >= self.height {
            return None;
        }
        let (fu, fv) = (u - i as f64, v - j as f64);
        let at = |i: usize, j: usize| f64::from(self.distance_m[j * self.width + i]);
        let (d00, d10, d01, d11) = (at(i, j), at(i + 1, j), at(i, j + 1), at(i + 1, j + 1));
        let d = d00 * (1.0 - fu) * (1.0 - fv)
            + d10 * fu * (1.0 - fv)
            + d01 * (1.0 - fu) * fv
            + d11 * fu * fv;
        let gx = ((d10 - d00) * (1.0 - fv) + (d11 - d01) * fv) / r;
        let gy = ((d01 - d00) * (1.0 - fu) + (d11 - d10) * fu) / r;
        Some((d, [gx, gy]))
    }

    /// The distance at cell (column, row)'s centre.
    pub fn at_cell(&self, column: usize, row: usize) -> f64 {
        f64::from(self.distance_m[row * self.width + column])
    }

    pub fn resolution_m(&self) -> f64 {
        self.resolution_m
    }

    pub fn cap_m(&self) -> f64 {
        f64::from(self.cap_m)
    }
}
