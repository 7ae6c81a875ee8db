//! Convex hull (Andrew's monotone chain) and the minimum-area enclosing rectangle by rotating
//! calipers (Toussaint 1983): one side of the optimal rectangle lies on a hull edge (Freeman and
//! Shapira 1975), and four calipers advance monotonically around the hull as the edge turns, so
//! all edges are tried in O(h) after the O(n log n) hull. Axis-aligned and PCA boxes
//! overestimate the area of a rotated object badly (DESIGN.md section 3).

/// The convex hull, counter-clockwise, without repeated or collinear points. Fewer than three
/// distinct points come back as they are (deduplicated).
pub fn convex_hull(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let finite = |p: &&[f64; 2]| p[0].is_finite() && p[1].is_finite();
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    // Akl and Toussaint's filter: the points furthest along eight directions 45 deg apart are on
    // the hull, counter-clockwise; a point strictly inside their octagon is not, and most of a
    // cluster's points are, so only the rest are sorted.
    const DIRECTIONS: [[f64; 2]; 8] = [
        [1., 0.],
        [1., 1.],
        [0., 1.],
        [-1., 1.],
        [-1., 0.],
        [-1., -1.],
        [0., -1.],
        [1., -1.],
    ];
    let mut furthest: [Option<(f64, [f64; 2])>; 8] = [None; 8];
    for p in points.iter().filter(finite) {
        for (best, d) in furthest.iter_mut().zip(DIRECTIONS) {
            let along = p[0] * d[0] + p[1] * d[1];
            if best.is_none_or(|(b, _)| along > b) {
                *best = Some((along, *p));
            }
        }
    }
    let mut octagon: Vec<[f64; 2]> = Vec::with_capacity(8);
    for (_, p) in furthest.into_iter().flatten() {
        if octagon.last() != Some(&p) && octagon.first() != Some(&p) {
            octagon.push(p);
        }
    }
    // Its edges, each from a vertex to the next (no modulo in the per-point test below).
    let mut edges = [([0.0; 2], [0.0; 2]); 8];
    for (k, edge) in edges.iter_mut().enumerate().take(octagon.len()) {
        *edge = (octagon[k], octagon[(k + 1) % octagon.len()]);
    }
    let edges = &edges[..octagon.len()];
    let inside =
        |p: &[f64; 2]| edges.len() >= 3 && edges.iter().all(|&(o, a)| cross(o, a, *p) > 0.0);
    let mut sorted: Vec<[f64; 2]> = points
        .iter()
        .filter(finite)
        .filter(|p| !inside(p))
        .copied()
        .collect();
    sorted.sort_unstable_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    sorted.dedup();
    if sorted.len() < 3 {
        return sorted;
    }
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * sorted.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 {
            Box::new(sorted.iter())
        } else {
            Box::new(sorted.iter().rev())
        };
        for &p in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop(); // the last point starts the other chain
    }
    hull
}

/// A rectangle: centre, side lengths (along `yaw_rad`, across it) and heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    pub center: [f64; 2],
    pub length_m: f64,
    pub width_m: f64,
    /// Heading of the `length_m` side, in (-pi/2, pi/2].
    pub yaw_rad: f64,
}

impl Rect {
    pub fn area(&self) -> f64 {
        self.length_m * self.width_m
    }

    /// The corners, counter-clockwise.
    pub fn corners(&self) -> [[f64; 2]; 4] {
        let (s, c) = self.yaw_rad.sin_cos();
        let (l, w) = (self.length_m / 2.0, self.width_m / 2.0);
        [(-l, -w), (l, -w), (l, w), (-l, w)].map(|(a, b)| {
            [
                self.center[0] + a * c - b * s,
                self.center[1] + a * s + b * c,
            ]
        })
    }
}

/// The minimum-area rectangle around `points`. Degenerate inputs give degenerate rectangles: a
/// single point has zero size, collinear points a zero width.
pub fn min_area_rect(points: &[[f64; 2]]) -> Option<Rect> {
    let hull = convex_hull(points);
    match hull.len() {
        0 => return None,
        1 => {
            return Some(Rect {
                center: hull[0],
                length_m: 0.0,
                width_m: 0.0,
                yaw_rad: 0.0,
            })
        }
        2 => {
            let (a, b) = (hull[0], hull[1]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            return Some(normalised(Rect {
                center: [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0],
                length_m: dx.hypot(dy),
                width_m: 0.0,
                yaw_rad: dy.atan2(dx),
            }));
        }
        _ => {}
    }
    let h = hull.len();
    let dot = |a: [f64; 2], b: [f64; 2]| a[0] * b[0] + a[1] * b[1];
    let at = |i: usize| hull[i % h];
    // Calipers: furthest along the edge (right), furthest from it (top), least along it (left).
    let (mut right, mut top, mut left) = (1usize, 1usize, 1usize);
    let mut best: Option<(f64, Rect)> = None;
    for i in 0..h {
        let (p, q) = (at(i), at(i + 1));
        let length = (q[0] - p[0]).hypot(q[1] - p[1]);
        if length == 0.0 {
            continue;
        }
        let u = [(q[0] - p[0]) / length, (q[1] - p[1]) / length];
        let v = [-u[1], u[0]]; // inward normal for a counter-clockwise hull
        let along = |k: usize| dot([at(k)[0] - p[0], at(k)[1] - p[1]], u);
        let height = |k: usize| dot([at(k)[0] - p[0], at(k)[1] - p[1]], v);
        if i == 0 {
            right = i + 1;
        }
        right = right.max(i + 1);
        while along(right + 1) >= along(right) && right < i + h {
            right += 1;
        }
        top = top.max(right);
        while height(top + 1) >= height(top) && top < i + h {
            top += 1;
        }
        left = left.max(top);
        while along(left + 1) <= along(left) && left < i + h {
            left += 1;
        }
        let (min_u, max_u, max_v) = (along(left).min(0.0), along(right), height(top));
        let area = (max_u - min_u) * max_v;
        if best.as_ref().is_none_or(|(a, _)| area < *a) {
            let (cu, cv) = ((min_u + max_u) / 2.0, max_v / 2.0);
            best = Some((
                area,
                Rect {
                    center: [p[0] + u[0] * cu + v[0] * cv, p[1] + u[1] * cu + v[1] * cv],
                    length_m: max_u - min_u,
                    width_m: max_v,
                    yaw_rad: u[1].atan2(u[0]),
                },
            ));
        }
    }
    best.map(|(_, r)| normalised(r))
}

/// The longer side as the length, and the heading folded into (-pi/2, pi/2].
fn normalised(mut r: Rect) -> Rect {
    use std::f64::consts::{FRAC_PI_2, PI};
    if r.width_m > r.length_m {
        std::mem::swap(&mut r.width_m, &mut r.length_m);
        r.yaw_rad += FRAC_PI_2;
    }
    r.yaw_rad = (r.yaw_rad + FRAC_PI_2).rem_euclid(PI) - FRAC_PI_2;
    if r.yaw_rad <= -FRAC_PI_2 + 1e-15 {
        r.yaw_rad += PI;
    }
    r
}

/// The minimum-area rectangle by brute force: every hull edge, every point projected. O(n h);
/// the reference for tests.
pub fn min_area_rect_brute_force(points: &[[f64; 2]]) -> Option<f64> {
    let hull = convex_hull(points);
    if hull.len() < 3 {
        return Some(0.0).filter(|_| !hull.is_empty());
    }
    (0..hull.len())
        .filter_map(|i| {
            let (p, q) = (hull[i], hull[(i + 1) % hull.len()]);
            let length = (q[0] - p[0]).hypot(q[1] - p[1]);
            (length > 0.0).then(|| {
                let u = [(q[0] - p[0]) / length, (q[1] - p[1]) / length];
                let (mut lo_u, mut hi_u, mut lo_v, mut hi_v) = (
                    f64::INFINITY,
                    f64::NEG_INFINITY,
                    f64::INFINITY,
                    f64::NEG_INFINITY,
                );
                for s in points {
                    let (a, b) = (
                        (s[0] - p[0]) * u[0] + (s[1] - p[1]) * u[1],
                        -(s[0] - p[0]) * u[1] + (s[1] - p[1]) * u[0],
                    );
                    (lo_u, hi_u, lo_v, hi_v) = (lo_u.min(a), hi_u.max(a), lo_v.min(b), hi_v.max(b));
                }
                (hi_u - lo_u) * (hi_v - lo_v)
            })
        })
        .min_by(f64::total_cmp)
}
