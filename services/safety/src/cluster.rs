//! DBSCAN (Ester et al. 1996) on a uniform grid (Gunawan 2013).
//!
//! Points are bucketed into cubic cells of side `eps / sqrt(3)` (by sorting their cell keys), so
//! any two points of one cell are within `eps` of each other, and a point's neighbours lie in the
//! 5 x 5 x 5 cells around its own. That gives three shortcuts over point-by-point DBSCAN:
//! - a cell holding at least `min_points` points is all core points, with no distance computed;
//! - all core points of a cell are in one cluster, so clusters are a union-find over cells, and
//!   two neighbouring cells are joined as soon as one pair of their core points is within `eps`
//!   (or at once, when the bounding boxes of their core points are within `eps` at their
//!   farthest; never, with no distance computed, when the boxes are more than `eps` apart);
//! - each cell's neighbour cells are found once, and each column's (a column: the cells of one
//!   (x, y)) neighbour columns once for all its cells, from a bitmap of the occupied columns
//!   (or, for clouds too wide for one, a sweep over the sorted columns).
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
    /// Per cell, its z index, read apart from the keys by the neighbour sweep.
    cell_z: Vec<u32>,
    /// Per occupied (x, y) column: its key (z bits zero), and its cells as a range of `cells`.
    columns: Vec<(u64, u32, u32)>,
    /// Per column, its neighbour columns (itself included) as a range of `around`.
    around_ranges: Vec<(u32, u32)>,
    around: Vec<u32>,
    /// The occupied columns as bits, and the set bits before each word.
    bitmap: Vec<u64>,
    ranks: Vec<u32>,
    near: Vec<(u32, u32)>,
    /// The points in cell order, and each point's slot in it.
    sorted: Vec<[f64; 3]>,
    slot_of: Vec<u32>,
    /// Per slot: a core point?
    core: Vec<bool>,
    cell_has_core: Vec<bool>,
    core_box: Vec<([f64; 3], [f64; 3])>,
    parent: Vec<u32>,
    /// Per slot: its cell.
    cell_of: Vec<u32>,
    root_id: Vec<u32>,
    labels: Labels,
}

const OFFSET: i64 = 1 << 20;
/// Clouds whose columns' extent needs more bits than this (2 MiB) find neighbour columns by
/// sweeping instead.
const MAX_BITMAP_BITS: usize = 1 << 24;
/// The 5 x 5 column offsets, as 5 * (dx + 2) + (dy + 2), nearest first (so that counting
/// neighbours stops early in dense places).
const NEAREST_FIRST: [u32; 25] = [
    12, 7, 11, 13, 17, 6, 8, 16, 18, 2, 10, 14, 22, 1, 3, 5, 9, 15, 19, 21, 23, 0, 4, 20, 24,
];
const MASK: u64 = (1 << 21) - 1;

/// Per row `dx + 2` of the 5 x 5 columns and its five occupied bits (bit `dy + 2`), those
/// columns as bits of their rank in `NEAREST_FIRST`: OR-ing the five rows' entries gives the
/// occupied columns nearest first, to be read lowest bit first without a branch per column.
const NEAREST_FIRST_BITS: [[u32; 32]; 5] = {
    let mut table = [[0u32; 32]; 5];
    let mut rank = 0;
    while rank < 25 {
        let (row, column) = (NEAREST_FIRST[rank] / 5, NEAREST_FIRST[rank] % 5);
        let mut pattern = 0;
        while pattern < 32 {
            if pattern >> column & 1 == 1 {
                table[row as usize][pattern] |= 1 << rank;
            }
            pattern += 1;
        }
        rank += 1;
    }
    table
};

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
        // two away can still hold a point within eps, three away cannot). Cells of one (x, y)
        // column are consecutive in key order, z ascending, and share their neighbour columns,
        // so those are found once a column.
        self.columns.clear();
        for (c, &(key, _, _)) in self.cells.iter().enumerate() {
            let xy = key & !MASK;
            match self.columns.last_mut() {
                Some(last) if last.0 == xy => last.2 = c as u32 + 1,
                _ => self.columns.push((xy, c as u32, c as u32 + 1)),
            }
        }
        // (No points: low is above high.)
        let rows = high[0].saturating_sub(low[0]) as usize + 5;
        let width = high[1].saturating_sub(low[1]) as usize + 5;
        if rows.saturating_mul(width) <= MAX_BITMAP_BITS {
            self.columns_around_by_bitmap([low[0], low[1]], rows, width);
        } else {
            self.columns_around_by_cursors();
        }
        self.neighbours.clear();
        self.neighbour_ranges.clear();
        self.cell_z.clear();
        self.cell_z
            .extend(self.cells.iter().map(|&(key, _, _)| (key & MASK) as u32));
        let cell_z = &self.cell_z;
        for (column, &(_, first, last)) in self.columns.iter().enumerate() {
            // Per neighbour column: the first of its cells not below the current cell's z - 2
            // (cells come z ascending), and its end.
            let (s, e) = self.around_ranges[column];
            self.near.clear();
            self.near.extend(
                self.around[s as usize..e as usize]
                    .iter()
                    .map(|&c| (self.columns[c as usize].1, self.columns[c as usize].2)),
            );
            for c in first..last {
                let start = self.neighbours.len() as u32;
                let z = cell_z[c as usize];
                for (lo, end) in self.near.iter_mut() {
                    while *lo < *end && cell_z[*lo as usize] + 2 < z {
                        *lo += 1;
                    }
                    for k in *lo..*end {
                        if cell_z[k as usize] > z + 2 {
                            break;
                        }
                        self.neighbours.push(k);
                    }
                }
                self.neighbour_ranges
                    .push((start, self.neighbours.len() as u32));
            }
        }
        // From here on points are addressed by their slot in cell order, copied so that a
        // cell's points are contiguous (the distance tests read them cell by cell).
        self.sorted.clear();
        self.sorted
            .extend(self.order.iter().map(|&(_, i)| points[i as usize]));
        self.slot_of.clear();
        self.slot_of.resize(n, 0);
        for (slot, &(_, i)) in self.order.iter().enumerate() {
            self.slot_of[i as usize] = slot as u32;
        }
        let (sorted, cells) = (&self.sorted, &self.cells);
        let slots = |cell: u32| {
            let (_, s, e) = cells[cell as usize];
            s as usize..e as usize
        };
        let within = |p: &[f64; 3], cell: u32| {
            sorted[slots(cell)]
                .iter()
                .filter(|q| squared(p, q) <= eps_squared)
                .count()
        };
        // Core points.
        self.core.clear();
        self.core.resize(n, false);
        for (c, &(_, s, e)) in cells.iter().enumerate() {
            if (e - s) as usize >= params.min_points {
                self.core[slots(c as u32)].fill(true);
                continue;
            }
            let (ns, ne) = self.neighbour_ranges[c];
            for i in slots(c as u32) {
                // Every point of its own cell is within eps.
                let mut count = (e - s) as usize;
                for &other in &self.neighbours[ns as usize..ne as usize] {
                    if other as usize != c {
                        count += within(&sorted[i], other);
                        if count >= params.min_points {
                            break;
                        }
                    }
                }
                self.core[i] = count >= params.min_points;
            }
        }
        // Clusters: union-find over cells with core points.
        let core = &self.core;
        let has_core_within = |p: &[f64; 3], cell: u32| {
            slots(cell).any(|j| core[j] && squared(p, &sorted[j]) <= eps_squared)
        };
        // Per cell, the bounding box of its core points: two cells whose boxes are more than eps
        // apart have no core pair within eps, whatever their points (most of the neighbouring
        // cells that end up unjoined), and two whose boxes are within eps at their farthest
        // have every pair within it.
        self.core_box.clear();
        self.core_box.extend((0..cells.len() as u32).map(|c| {
            let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            for j in slots(c).filter(|&j| core[j]) {
                for a in 0..3 {
                    (lo[a], hi[a]) = (lo[a].min(sorted[j][a]), hi[a].max(sorted[j][a]));
                }
            }
            (lo, hi)
        }));
        self.cell_has_core.clear();
        self.cell_has_core
            .extend(self.core_box.iter().map(|(lo, hi)| lo[0] <= hi[0]));
        let boxes = &self.core_box;
        let (box_gap, box_span) = (
            |a: u32, b: u32| {
                let ((la, ha), (lb, hb)) = (boxes[a as usize], boxes[b as usize]);
                (0..3)
                    .map(|k| (lb[k] - ha[k]).max(la[k] - hb[k]).max(0.0).powi(2))
                    .sum::<f64>()
            },
            |a: u32, b: u32| {
                let ((la, ha), (lb, hb)) = (boxes[a as usize], boxes[b as usize]);
                (0..3)
                    .map(|k| (hb[k] - la[k]).max(ha[k] - lb[k]).powi(2))
                    .sum::<f64>()
            },
        );
        self.parent.clear();
        self.parent.extend(0..cells.len() as u32);
        for a in 0..cells.len() {
            if !self.cell_has_core[a] {
                continue;
            }
            let (ns, ne) = self.neighbour_ranges[a];
            // a's root, kept as it merges (only this loop merges it meanwhile).
            let mut ra = find(&mut self.parent, a as u32);
            for &b in &self.neighbours[ns as usize..ne as usize] {
                if b as usize <= a || !self.cell_has_core[b as usize] {
                    continue;
                }
                let rb = find(&mut self.parent, b);
                if ra == rb {
                    continue;
                }
                if box_gap(a as u32, b) > eps_squared {
                    continue;
                }
                if box_span(a as u32, b) <= eps_squared
                    || slots(a as u32).any(|i| core[i] && has_core_within(&sorted[i], b))
                {
                    self.parent[ra.max(rb) as usize] = ra.min(rb);
                    ra = ra.min(rb);
                }
            }
        }
        // Labels, numbered by first appearance; border points take a core neighbour's cluster.
        self.cell_of.clear();
        self.cell_of.resize(n, 0);
        for (c, &(_, s, e)) in cells.iter().enumerate() {
            self.cell_of[s as usize..e as usize].fill(c as u32);
        }
        self.root_id.clear();
        self.root_id.resize(cells.len(), u32::MAX);
        self.labels.clear();
        self.labels.resize(n, None);
        let mut next = 0u32;
        for i in 0..n {
            let slot = self.slot_of[i] as usize;
            let own = self.cell_of[slot];
            let cell = if core[slot] {
                Some(own)
            } else {
                let (ns, ne) = self.neighbour_ranges[own as usize];
                self.neighbours[ns as usize..ne as usize]
                    .iter()
                    .copied()
                    .filter(|&other| self.cell_has_core[other as usize])
                    .find(|&other| has_core_within(&sorted[slot], other))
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

    /// Each column's neighbour columns (itself included, nearest first) into `around`, from a
    /// bitmap of the occupied columns over the cloud's extent (rows x, bit y, with a margin of
    /// two each side): which of the 5 x 5 columns around one are occupied is read from five
    /// rows of bits, and an occupied column's index in `columns` is its rank (the set bits
    /// before it, from a count per word).
    fn columns_around_by_bitmap(&mut self, low: [u64; 2], rows: usize, width: usize) {
        let words = (rows * width).div_ceil(64) + 1;
        self.bitmap.clear();
        self.bitmap.resize(words, 0);
        let bit = |xy: u64| {
            let (x, y) = (((xy >> 42) & MASK) - low[0], ((xy >> 21) & MASK) - low[1]);
            (x as usize + 2) * width + y as usize + 2
        };
        for &(xy, _, _) in &self.columns {
            let b = bit(xy);
            self.bitmap[b / 64] |= 1 << (b % 64);
        }
        self.ranks.clear();
        let mut before = 0u32;
        for &word in &self.bitmap {
            self.ranks.push(before);
            before += word.count_ones();
        }
        let (bitmap, ranks) = (&self.bitmap, &self.ranks);
        // Five bits from `start` on.
        let five = |start: usize| {
            let (w, o) = (start / 64, start % 64);
            let mut v = bitmap[w] >> o;
            if o > 59 {
                v |= bitmap[w + 1] << (64 - o);
            }
            (v & 31) as u32
        };
        let rank =
            |b: usize| ranks[b / 64] + (bitmap[b / 64] & ((1u64 << (b % 64)) - 1)).count_ones();
        self.around.clear();
        self.around_ranges.clear();
        for &(xy, _, _) in &self.columns {
            let b = bit(xy);
            // Bit r: is the column at NEAREST_FIRST[r] occupied?
            let mut occupied = 0u32;
            for (dx, row) in NEAREST_FIRST_BITS.iter().enumerate() {
                occupied |= row[five(b + dx * width - 2 * width - 2) as usize];
            }
            let start = self.around.len() as u32;
            while occupied != 0 {
                let k = NEAREST_FIRST[occupied.trailing_zeros() as usize];
                occupied &= occupied - 1;
                let (dx, dy) = (k / 5, k % 5);
                self.around
                    .push(rank(b + dx as usize * width + dy as usize - 2 * width - 2));
            }
            self.around_ranges.push((start, self.around.len() as u32));
        }
    }

    /// `columns_around_by_bitmap` for clouds too wide for a bitmap: the columns come in key
    /// order, so for each (dx, dy) offset the neighbour column only moves forward, and one
    /// cursor per offset sweeps the columns once.
    fn columns_around_by_cursors(&mut self) {
        self.around.clear();
        self.around_ranges.clear();
        let mut cursors = [0usize; 25];
        for &(xy, _, _) in &self.columns {
            let (x, y) = ((xy >> 42) & MASK, (xy >> 21) & MASK);
            let start = self.around.len() as u32;
            for (&k, cursor) in NEAREST_FIRST.iter().zip(cursors.iter_mut()) {
                let (cx, cy) = (x as i64 + k as i64 / 5 - 2, y as i64 + k as i64 % 5 - 2);
                if !(0..=MASK as i64).contains(&cx) || !(0..=MASK as i64).contains(&cy) {
                    continue;
                }
                let column = ((cx as u64) << 42) | ((cy as u64) << 21);
                while *cursor < self.columns.len() && self.columns[*cursor].0 < column {
                    *cursor += 1;
                }
                if self.columns.get(*cursor).is_some_and(|c| c.0 == column) {
                    self.around.push(*cursor as u32);
                }
            }
            self.around_ranges.push((start, self.around.len() as u32));
        }
    }

    /// Whether point `i` of the last run was a core point.
    pub fn is_core(&self, i: usize) -> bool {
        self.slot_of
            .get(i)
            .is_some_and(|&slot| self.core[slot as usize])
    }
}
