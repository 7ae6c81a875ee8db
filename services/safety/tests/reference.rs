//! Our geometry against reference implementations: DBSCAN against petal-clustering and a brute
//! force, the minimum-area rectangle against geo's `MinimumRotatedRect` and a brute force.

#![allow(clippy::unwrap_used)]

use std::collections::{BTreeSet, HashMap};

use geo::{Area, MinimumRotatedRect, MultiPoint, Point};
use lidarfleet_safety::cluster::{Dbscan, DbscanParams};
use lidarfleet_safety::hull::{convex_hull, min_area_rect, min_area_rect_brute_force};
use ndarray::Array2;
use petal_clustering::Fit;
use rand::{Rng, SeedableRng};

/// Blobs of points (clusters of different density) with uniform noise around them.
fn scene(seed: u64) -> Vec<[f64; 3]> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut points = Vec::new();
    for _ in 0..8 {
        let centre: [f64; 3] = std::array::from_fn(|_| rng.random_range(-5.0..5.0));
        let spread = rng.random_range(0.05..0.4);
        for _ in 0..rng.random_range(20..150) {
            points.push(std::array::from_fn(|a| {
                centre[a] + rng.random_range(-spread..spread)
            }));
        }
    }
    for _ in 0..200 {
        points.push(std::array::from_fn(|_| rng.random_range(-6.0..6.0)));
    }
    points
}

/// The clusters as sets of core points, and the noise, from per-point labels and core flags.
fn partition(
    labels: &[Option<u32>],
    core: &[bool],
) -> (BTreeSet<BTreeSet<usize>>, BTreeSet<usize>) {
    let mut clusters: HashMap<u32, BTreeSet<usize>> = HashMap::new();
    for (i, label) in labels.iter().enumerate() {
        if let (Some(l), true) = (label, core[i]) {
            clusters.entry(*l).or_default().insert(i);
        }
    }
    let noise = labels
        .iter()
        .enumerate()
        .filter(|(_, l)| l.is_none())
        .map(|(i, _)| i)
        .collect();
    (clusters.into_values().collect(), noise)
}

fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[test]
fn dbscan_matches_petal_clustering_and_a_brute_force() {
    for seed in 0..5 {
        let points = scene(seed);
        let params = DbscanParams {
            eps_m: 0.25,
            min_points: 5,
        };
        let mut ours = Dbscan::default();
        let labels = ours.run(&points, params).clone();
        let core: Vec<bool> = (0..points.len()).map(|i| ours.is_core(i)).collect();

        // Brute force: core by counting, clusters by flood fill over core points.
        let n = points.len();
        let near = |i: usize, j: usize| distance(&points[i], &points[j]) <= params.eps_m;
        let brute_core: Vec<bool> = (0..n)
            .map(|i| (0..n).filter(|&j| near(i, j)).count() >= params.min_points)
            .collect();
        assert_eq!(core, brute_core, "seed {seed}: core points");
        let mut brute: Vec<Option<u32>> = vec![None; n];
        let mut next = 0;
        for start in 0..n {
            if !brute_core[start] || brute[start].is_some() {
                continue;
            }
            let mut stack = vec![start];
            brute[start] = Some(next);
            while let Some(i) = stack.pop() {
                for j in 0..n {
                    if brute_core[j] && brute[j].is_none() && near(i, j) {
                        brute[j] = Some(next);
                        stack.push(j);
                    }
                }
            }
            next += 1;
        }
        for i in 0..n {
            if !brute_core[i] {
                brute[i] = (0..n)
                    .find(|&j| brute_core[j] && near(i, j))
                    .and_then(|j| brute[j]);
            }
        }
        assert_eq!(
            partition(&labels, &core),
            partition(&brute, &brute_core),
            "seed {seed}"
        );
        // A border point's cluster holds a core point within eps of it.
        for i in (0..n).filter(|&i| !core[i]) {
            if let Some(l) = labels[i] {
                assert!((0..n).any(|j| core[j] && labels[j] == Some(l) && near(i, j)));
            }
        }

        // petal-clustering: same clusters of core points and the same noise.
        let array =
            Array2::from_shape_vec((n, 3), points.iter().flatten().copied().collect()).unwrap();
        let (clusters, outliers) = petal_clustering::Dbscan::new(
            params.eps_m,
            params.min_samples(),
            petal_neighbors::distance::Euclidean::default(),
        )
        .fit(&array, None);
        let mut petal: Vec<Option<u32>> = vec![None; n];
        for (id, members) in &clusters {
            for &i in members {
                petal[i] = Some(*id as u32);
            }
        }
        let petal_noise: BTreeSet<usize> = outliers.into_iter().collect();
        let (our_clusters, our_noise) = partition(&labels, &core);
        // petal-clustering leaves a cluster with a single core point as noise (its border points
        // were reached from that core, but it never starts a cluster there); classic DBSCAN, the
        // brute force above and ours keep it. Everything else must agree exactly.
        let single_core: BTreeSet<usize> = our_clusters
            .iter()
            .filter(|c| c.len() == 1)
            .flat_map(|c| {
                let id = labels[*c.iter().next().unwrap()];
                let labels = &labels;
                (0..n).filter(move |&i| labels[i] == id)
            })
            .collect();
        assert!(our_noise.is_subset(&petal_noise), "seed {seed}: noise");
        assert!(
            petal_noise
                .difference(&our_noise)
                .all(|i| single_core.contains(i)),
            "seed {seed}: noise"
        );
        let multi: BTreeSet<BTreeSet<usize>> = our_clusters
            .iter()
            .filter(|c| c.len() > 1)
            .cloned()
            .collect();
        let petal_clusters = partition(&petal, &core).0;
        assert_eq!(multi, petal_clusters, "seed {seed}: clusters");
        println!(
            "seed {seed}: {} points, {} clusters, {} noise",
            n,
            our_clusters.len(),
            our_noise.len()
        );
    }
}

/// A cloud too wide for the neighbour-column bitmap (two copies of a scene 2 km apart) takes
/// the other way of finding neighbour columns; each copy must cluster exactly as the scene
/// alone does through the bitmap (checked against the brute force above).
#[test]
fn dbscan_on_a_cloud_kilometres_wide_clusters_each_part_as_alone() {
    let params = DbscanParams {
        eps_m: 0.25,
        min_points: 5,
    };
    assert!(Dbscan::default().run(&[], params).is_empty());
    for seed in 0..3 {
        let points = scene(seed);
        let n = points.len();
        let mut alone = Dbscan::default();
        let labels = alone.run(&points, params).clone();
        let core: Vec<bool> = (0..n).map(|i| alone.is_core(i)).collect();
        let expected = partition(&labels, &core);

        let mut wide = points.clone();
        wide.extend(points.iter().map(|p| [p[0] + 2000.0, p[1] - 2000.0, p[2]]));
        let mut ours = Dbscan::default();
        let wide_labels = ours.run(&wide, params).clone();
        let wide_core: Vec<bool> = (0..2 * n).map(|i| ours.is_core(i)).collect();
        assert_eq!(
            partition(&wide_labels[..n], &wide_core[..n]),
            expected,
            "seed {seed}: the scene"
        );
        assert_eq!(
            partition(&wide_labels[n..], &wide_core[n..]),
            expected,
            "seed {seed}: its copy 2 km away"
        );
    }
}

trait MinSamples {
    fn min_samples(&self) -> usize;
}

impl MinSamples for DbscanParams {
    fn min_samples(&self) -> usize {
        self.min_points
    }
}

#[test]
fn minimum_rectangle_matches_geo_and_a_brute_force() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for case in 0..300 {
        let n = rng.random_range(3..60);
        let (yaw, a, b): (f64, f64, f64) = (
            rng.random_range(-3.2..3.2),
            rng.random_range(0.05..2.0),
            rng.random_range(0.05..2.0),
        );
        let (s, c) = yaw.sin_cos();
        let points: Vec<[f64; 2]> = (0..n)
            .map(|_| {
                let (u, v) = (rng.random_range(-a..a), rng.random_range(-b..b));
                [1.0 + u * c - v * s, -2.0 + u * s + v * c]
            })
            .collect();
        let rect = min_area_rect(&points).unwrap();
        let brute = min_area_rect_brute_force(&points).unwrap();
        let multipoint: MultiPoint<f64> = points.iter().map(|p| Point::new(p[0], p[1])).collect();
        let geo_area = multipoint.minimum_rotated_rect().unwrap().unsigned_area();
        assert!(
            (rect.area() - brute).abs() <= 1e-9 * brute.max(1.0),
            "case {case}: {} vs brute {brute}",
            rect.area()
        );
        assert!(
            (rect.area() - geo_area).abs() <= 1e-9 * geo_area.max(1.0),
            "case {case}: {} vs geo {geo_area}",
            rect.area()
        );
        // Every point inside the rectangle.
        let (s, c) = rect.yaw_rad.sin_cos();
        for p in &points {
            let (dx, dy) = (p[0] - rect.center[0], p[1] - rect.center[1]);
            assert!((dx * c + dy * s).abs() <= rect.length_m / 2.0 + 1e-9);
            assert!((-dx * s + dy * c).abs() <= rect.width_m / 2.0 + 1e-9);
        }
        assert!(rect.length_m >= rect.width_m);
    }
    // Degenerate: one point, collinear points, duplicates.
    assert_eq!(min_area_rect(&[[1.0, 1.0]; 4]).unwrap().area(), 0.0);
    let line = min_area_rect(&[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]).unwrap();
    assert!((line.length_m - 8f64.sqrt()).abs() < 1e-12 && line.width_m == 0.0);
    assert_eq!(
        convex_hull(&[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.5, 0.5]]).len(),
        4
    );
    assert!(min_area_rect(&[]).is_none());
}
