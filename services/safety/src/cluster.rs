//! DBSCAN (Ester et al. 1996) on a uniform grid (Gunawan 2013).
//!
//! Points are bucketed into cubic cells of side `eps / sqrt(3)` (by sorting their cell keys), so
//! any two points of one cell are within `eps` of each other, and a point's neighbours lie in the
//! 5 x 5 x 5 cells around its own. That gives three shortcuts over point-by-point DBSCAN:
//! - a cell holding at least `min_points` points is all core points, with no distance computed;
//! - all core points of a cell are in one cluster, so clusters are a union-find over cells, and
//!   two neighbouring cells are joined as soon as one pair of their core points is within `eps`;
//! - each cell's neighbour cells are found once, in one sweep over the sorted cell keys with a
//!   cursor per (dx, dy) column offset (the z neighbours follow in key order).
//!
//! The result is exactly DBSCAN's: core points (at least `min_points` neighbours within `eps`,
//! themselves included), clusters as connected components of core points, border points joined
//! to the cluster of a core point within `eps` (the first found, as in the original algorithm
//! where border points are order-dependent), the rest noise. Buffers are reused across calls.

/// Cluster id per point, or `None` for noise.
pub type Labels = Vec<Option<u32>>;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DbscanParams {
    pub eps_m: f64,
    pub min_points: usize,
}

#[derive(Debug, Default, Clone)]
pub struct Dbscan {
    /// (cell key, point index), sorted by key.
    order: Vec<(u64, u32)>,
    order_scratch: Vec<(u64, u32)>,
    /// Per occupied cell: its key, and its points as a range of `order`.
    cells: Vec<(u64, u32, u32)>,
    /// Per cell, its neighbour cells (itself included) as a range of `neighbours`.
    neighbour_ranges: Vec<(u32, u32)>,
    neighbours: Vec<u32>,
    core: Vec<bool>,
    cell_has_core: Vec<bool>,
    parent: Vec<u32>,
    cell_of: Vec<u32>,
    root_id: Vec<u32>,
    labels: Labels,
}

const OFFSET: i64 = 1 << 20;
const MASK: u64 = (1 << 21) - 1;

fn cell_key(c: [i64; 3]) -> u64 {
    let f = |v: i64| (v.clamp(-OFFSET, OFFSET - 1) + OFFSET) as u64;
    (f(c[0]) << 42) | (f(c[1]) << 21) | f(c[2])
}

fn find(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        let grand = parent[parent[i as usize] as usize];
        parent[i as usize] = grand;
        i = grand;
    }
    i
}

fn squared(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

impl Dbscan {
    /// Clusters `points`; the returned labels are numbered 0.. in order of each cluster's first
    /// point.
    pub fn run(&mut self, points: &[[f64; 3]], params: DbscanParams) -> &Labels {
        let n = points.len();
        let eps_squared = params.eps_m * params.eps_m;
        let inverse_side = 3f64.sqrt() / params.eps_m;
        // Floor by truncation and a correction: `f64::floor` is a libm call on baseline x86-64.
        let floor = |v: f64| {
            let scaled = v * inverse_side;
            let truncated = scaled as i64;
            truncated - i64::from((truncated as f64) > scaled)
        };
        self.order.clear();
        let (mut low, mut high) = ([MASK; 3], [0u64; 3]);
        for (i, p) in points.iter().enumerate() {
            let key = cell_key([floor(p[0]), floor(p[1]), floor(p[2])]);
            for (a, shift) in [42, 21, 0].into_iter().enumerate() {
                let field = (key >> shift) & MASK;
                (low[a], high[a]) = (low[a].min(field), high[a].max(field));
            }
            self.order.push((key, i as u32));
        }
        // Sorted by the keys narrowed to the bits the cloud's extent needs (the same order):
        // a radix sort of three passes instead of a comparison sort.
        let bits: [u32; 3] =
            std::array::from_fn(|a| u64::BITS - high[a].saturating_sub(low[a]).leading_zeros());
        let narrow = |key: u64| {
            [42, 21, 0]
                .into_iter()
                .enumerate()
                .fold(0u64, |narrowed, (a, shift)| {
                    (narrowed << bits[a]) | (((key >> shift) & MASK) - low[a])
                })
        };
        lidarfleet_preprocess::cloud3d::radix_sort_by_key(
            &mut self.order,
            &mut self.order_scratch,
            bits.iter().sum(),
            |&(key, _)| narrow(key),
        );
        self.cells.clear();
        for (slot, &(key, _)) in self.order.iter().enumerate() {
            match self.cells.last_mut() {
                Some(last) if last.0 == key => last.2 = slot as u32 + 1,
                _ => self.cells.push((key, slot as u32, slot as u32 + 1)),
            }
        }
        // Neighbour cells: offsets of up to two cells per axis (side * sqrt(3) = eps; a cell
        // two away can still hold a point within eps, three away cannot).
        self.neighbours.clear();
        self.neighbour_ranges.clear();
        // Cells come in key order, so for each (dx, dy) column offset the place where the
        // neighbour column starts only moves forward: one cursor per offset sweeps the cells
        // once, instead of a binary search per cell and offset.
        // Nearest columns first, so that counting neighbours stops early in dense places.
        let mut columns: [(i64, i64); 25] =
            std::array::from_fn(|k| (k as i64 / 5 - 2, k as i64 % 5 - 2));
        columns.sort_by_key(|&(dx, dy)| dx * dx + dy * dy);
        let mut cursors = [0usize; 25];
        for &(key, _, _) in &self.cells {
            let start = self.neighbours.len() as u32;
            let (x, y, z) = ((key >> 42) & MASK, (key >> 21) & MASK, key & MASK);
            for (&(dx, dy), cursor) in columns.iter().zip(cursors.iter_mut()) {
                let (cx, cy) = (x as i64 + dx, y as i64 + dy);
                if !(0..=MASK as i64).contains(&cx) || !(0..=MASK as i64).contains(&cy) {
                    continue;
                }
                let column = ((cx as u64) << 42) | ((cy as u64) << 21);
                let low = column | z.saturating_sub(2);
                let high = column | (z + 2).min(MASK);
                while *cursor < self.cells.len() && self.cells[*cursor].0 < low {
                    *cursor += 1;
                }
                for (j, c) in self.cells[*cursor..].iter().enumerate() {
                    if c.0 > high {
                        break;
                    }
                    self.neighbours.push((*cursor + j) as u32);
                }
            }
            self.neighbour_ranges
                .push((start, self.neighbours.len() as u32));
        }
        let (order, cells) = (&self.order, &self.cells);
        let members = |cell: u32| {
            let (_, s, e) = cells[cell as usize];
            order[s as usize..e as usize]
                .iter()
                .map(|&(_, i)| i as usize)
        };
        // Core points.
        self.core.clear();
        self.core.resize(n, false);
        for (c, &(_, s, e)) in cells.iter().enumerate() {
            if (e - s) as usize >= params.min_points {
                for i in members(c as u32) {
                    self.core[i] = true;
                }
                continue;
            }
            let (ns, ne) = self.neighbour_ranges[c];
            for i in members(c as u32) {
                // Every point of its own cell is within eps.
                let mut count = (e - s) as usize;
                'count: for &other in &self.neighbours[ns as usize..ne as usize] {
                    if other as usize == c {
                        continue;
                    }
                    for j in members(other) {
                        if squared(&points[i], &points[j]) <= eps_squared {
                            count += 1;
                            if count >= params.min_points {
                                break 'count;
                            }
                        }
                    }
                }
                self.core[i] = count >= params.min_points;
            }
        }
        // Clusters: union-find over cells with core points.
        let core = &self.core;
        self.cell_has_core.clear();
        self.cell_has_core
            .extend((0..cells.len() as u32).map(|c| members(c).any(|i| core[i])));
        self.parent.clear();
        self.parent.extend(0..cells.len() as u32);
        for a in 0..cells.len() {
            if !self.cell_has_core[a] {
                continue;
            }
            let (ns, ne) = self.neighbour_ranges[a];
            for &b in &self.neighbours[ns as usize..ne as usize] {
                let b = b as usize;
                if b <= a || !self.cell_has_core[b] {
                    continue;
                }
                let (ra, rb) = (
                    find(&mut self.parent, a as u32),
                    find(&mut self.parent, b as u32),
                );
                if ra == rb {
                    continue;
                }
                let close = members(a as u32).filter(|&i| core[i]).any(|i| {
                    members(b as u32)
                        .any(|j| core[j] && squared(&points[i], &points[j]) <= eps_squared)
                });
                if close {
                    self.parent[ra.max(rb) as usize] = ra.min(rb);
                }
            }
        }
        // Labels, numbered by first appearance; border points take a core neighbour's cluster.
        let cell_of = &mut self.cell_of;
        cell_of.clear();
        cell_of.resize(n, 0);
        for (c, _) in cells.iter().enumerate() {
            for i in members(c as u32) {
                cell_of[i] = c as u32;
            }
        }
        let cell_of = &self.cell_of;
        self.root_id.clear();
        self.root_id.resize(cells.len(), u32::MAX);
        self.labels.clear();
        self.labels.resize(n, None);
        let mut next = 0u32;
        for i in 0..n {
            let cell = if core[i] {
                Some(cell_of[i])
            } else {
                let c = cell_of[i] as usize;
                let (ns, ne) = self.neighbour_ranges[c];
                self.neighbours[ns as usize..ne as usize]
                    .iter()
                    .copied()
                    .filter(|&other| self.cell_has_core[other as usize])
                    .find(|&other| {
                        members(other)
                            .any(|j| core[j] && squared(&points[i], &points[j]) <= eps_squared)
                    })
            };
            if let Some(cell) = cell {
                let root = find(&mut self.parent, cell) as usize;
                if self.root_id[root] == u32::MAX {
                    self.root_id[root] = next;
                    next += 1;
                }
                self.labels[i] = Some(self.root_id[root]);
            }
        }
        &self.labels
    }

    /// Whether point `i` of the last run was a core point.
    pub fn is_core(&self, i: usize) -> bool {
        self.core.get(i).copied().unwrap_or(false)
    }
}
