//! DBSCAN (Ester et al. 1996) on a uniform grid.
//!
//! Points are bucketed into cubic cells of side `eps` (by sorting their cell keys), so a point's
//! neighbours within `eps` lie in its own cell and the 26 around it. Clusters are the connected
//! components of core points (points with at least `min_points` neighbours, themselves
//! included) under the `eps` relation, found with a union-find; each border point joins the
//! cluster of a core point within `eps` of it (the first found, as in the original algorithm
//! where border points are order-dependent); the rest is noise. O(n k) for k points per
//! neighbourhood. Buffers are reused across calls.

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
    cells: Vec<(u64, u32)>,
    /// Unique cell keys and the start of each in `cells`.
    starts: Vec<(u64, u32)>,
    core: Vec<bool>,
    parent: Vec<u32>,
    root_id: Vec<u32>,
    labels: Labels,
}

const OFFSET: i64 = 1 << 20;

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

impl Dbscan {
    /// Clusters `points`; the returned labels are numbered 0.. in order of each cluster's first
    /// point.
    pub fn run(&mut self, points: &[[f64; 3]], params: DbscanParams) -> &Labels {
        let n = points.len();
        let eps = params.eps_m;
        let eps_squared = eps * eps;
        let cell_of =
            |p: &[f64; 3]| -> [i64; 3] { std::array::from_fn(|a| (p[a] / eps).floor() as i64) };
        self.cells.clear();
        self.cells.extend(
            points
                .iter()
                .enumerate()
                .map(|(i, p)| (cell_key(cell_of(p)), i as u32)),
        );
        self.cells.sort_unstable();
        self.starts.clear();
        for (slot, &(key, _)) in self.cells.iter().enumerate() {
            if self.starts.last().is_none_or(|&(k, _)| k != key) {
                self.starts.push((key, slot as u32));
            }
        }
        let cells = &self.cells;
        let starts = &self.starts;
        let members = |key: u64| -> &[(u64, u32)] {
            match starts.binary_search_by_key(&key, |&(k, _)| k) {
                Ok(i) => {
                    let start = starts[i].1 as usize;
                    let end = starts.get(i + 1).map_or(cells.len(), |&(_, s)| s as usize);
                    &cells[start..end]
                }
                Err(_) => &[],
            }
        };
        // Calls `f` with every neighbour of point `i` within eps (itself included).
        let for_neighbours = |i: usize, f: &mut dyn FnMut(usize)| {
            let p = &points[i];
            let c = cell_of(p);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        for &(_, j) in members(cell_key([c[0] + dx, c[1] + dy, c[2] + dz])) {
                            let q = &points[j as usize];
                            let d = (p[0] - q[0]).powi(2)
                                + (p[1] - q[1]).powi(2)
                                + (p[2] - q[2]).powi(2);
                            if d <= eps_squared {
                                f(j as usize);
                            }
                        }
                    }
                }
            }
        };
        self.core.clear();
        self.core.extend((0..n).map(|i| {
            let mut count = 0;
            for_neighbours(i, &mut |_| count += 1);
            count >= params.min_points
        }));
        self.parent.clear();
        self.parent.extend(0..n as u32);
        for i in 0..n {
            if !self.core[i] {
                continue;
            }
            let (core, parent) = (&self.core, &mut self.parent);
            for_neighbours(i, &mut |j| {
                if core[j] {
                    let (a, b) = (find(parent, i as u32), find(parent, j as u32));
                    if a != b {
                        parent[a.max(b) as usize] = a.min(b);
                    }
                }
            });
        }
        // Number clusters by first appearance; border points take a neighbouring core's cluster.
        self.labels.clear();
        self.labels.resize(n, None);
        self.root_id.clear();
        self.root_id.resize(n, u32::MAX);
        let mut next = 0u32;
        for i in 0..n {
            if self.core[i] {
                let root = find(&mut self.parent, i as u32) as usize;
                if self.root_id[root] == u32::MAX {
                    self.root_id[root] = next;
                    next += 1;
                }
                self.labels[i] = Some(self.root_id[root]);
            }
        }
        for i in 0..n {
            if self.core[i] {
                continue;
            }
            let mut joined = None;
            let (core, labels) = (&self.core, &self.labels);
            for_neighbours(i, &mut |j| {
                if joined.is_none() && core[j] {
                    joined = labels[j];
                }
            });
            self.labels[i] = joined;
        }
        &self.labels
    }

    /// Whether point `i` of the last run was a core point.
    pub fn is_core(&self, i: usize) -> bool {
        self.core.get(i).copied().unwrap_or(false)
    }
}
