//! Occupancy grids from scans with poses (for `lidarfleet map build` and the evaluation's
//! reference maps): each beam clears the cells it crosses and marks the cell it ends in, in
//! log-odds, then cells are read as ROS map_server reads them (occupied above p = 0.65, free
//! below 0.196, unknown between).

use lidarfleet_formats::rosmap::{Cell, OccupancyMap};
use lidarfleet_proto::localisation::Pose2;

/// One scan: where the laser was, and its beams as (angle in the laser frame, range).
#[derive(Debug, Clone, PartialEq)]
pub struct PosedScan {
    /// When it was taken (seconds; the log's timestamp), to match relations by.
    pub stamp_s: f64,
    pub pose: Pose2,
    pub beams: Vec<(f64, f64)>,
}

impl PosedScan {
    /// A scan from `points` (x, y in the robot frame at `pose`), each taken as a beam from the
    /// robot's origin: a projected push-broom scan or a level LiDAR's returns.
    pub fn from_points(stamp_s: f64, pose: Pose2, points: &[[f64; 2]]) -> Self {
        Self {
            stamp_s,
            pose,
            beams: points
                .iter()
                .map(|p| (p[1].atan2(p[0]), p[0].hypot(p[1])))
                .collect(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MapParams {
    pub resolution_m: f64,
    /// Beams at or beyond this (no return) and under `min_range_m` are skipped.
    pub max_range_m: f64,
    pub min_range_m: f64,
    /// Margin around the scanned area.
    pub margin_m: f64,
}

impl Default for MapParams {
    fn default() -> Self {
        Self {
            resolution_m: 0.05,
            max_range_m: 40.0,
            min_range_m: 0.05,
            margin_m: 1.0,
        }
    }
}

const HIT: f32 = 0.85;
const MISS: f32 = -0.4;
const CLAMP: f32 = 5.0;

/// A grid's cells in log-odds, as the beams cast into it left them.
#[derive(Debug, Clone)]
struct LogOdds {
    width: usize,
    height: usize,
    resolution_m: f64,
    origin: [f64; 2],
    odds: Vec<f32>,
}

impl LogOdds {
    fn cell(&self, x: f64, y: f64) -> Option<usize> {
        let (i, j) = (
            ((x - self.origin[0]) / self.resolution_m).floor(),
            ((y - self.origin[1]) / self.resolution_m).floor(),
        );
        (i >= 0.0 && j >= 0.0 && (i as usize) < self.width && (j as usize) < self.height)
            .then(|| j as usize * self.width + i as usize)
    }

    /// Each usable beam clears the cells it crosses and marks the cell it ends in; beams are
    /// cut where they leave the grid.
    fn cast(&mut self, scan: &PosedScan, params: &MapParams) {
        self.cast_watched(scan, params, |_, _, _| {});
    }

    /// [`Self::cast`], telling `changed` each cell a beam changed, whether the beam ended there,
    /// and the cell's log-odds now.
    fn cast_watched(
        &mut self,
        scan: &PosedScan,
        params: &MapParams,
        mut changed: impl FnMut(usize, bool, f32),
    ) {
        let res = self.resolution_m;
        let (sin, cos) = scan.pose.yaw_rad.sin_cos();
        for &(a, r) in scan.beams.iter().filter(|b| params.usable(b.1)) {
            let (bs, bc) = a.sin_cos();
            let (dx, dy) = (cos * bc - sin * bs, sin * bc + cos * bs);
            // Free along the beam (half-cell steps), up to a cell short of the end.
            let steps = ((r - res) / (res / 2.0)).max(0.0) as usize;
            let mut last = usize::MAX;
            for k in 0..steps {
                let t = k as f64 * res / 2.0;
                if let Some(c) = self.cell(scan.pose.x_m + dx * t, scan.pose.y_m + dy * t) {
                    if c != last {
                        self.odds[c] = (self.odds[c] + MISS).max(-CLAMP);
                        changed(c, false, self.odds[c]);
                        last = c;
                    }
                }
            }
            if let Some(c) = self.cell(scan.pose.x_m + dx * r, scan.pose.y_m + dy * r) {
                self.odds[c] = (self.odds[c] + HIT - MISS).min(CLAMP);
                changed(c, true, self.odds[c]);
            }
        }
    }

    /// A cell's log-odds read as map_server reads a cell's probability.
    fn read(l: f32) -> Cell {
        // p = 1 / (1 + exp(-l)): 0.65 is l = 0.619, 0.196 is l = -1.41.
        if l > 0.619 {
            Cell::Occupied
        } else if l < -1.41 {
            Cell::Free
        } else {
            Cell::Unknown
        }
    }
}

impl MapParams {
    fn usable(&self, r: f64) -> bool {
        r >= self.min_range_m && r < self.max_range_m && r.is_finite()
    }
}

/// The grid the scans describe.
pub fn build(scans: &[PosedScan], params: &MapParams) -> Option<OccupancyMap> {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for s in scans {
        let (sin, cos) = s.pose.yaw_rad.sin_cos();
        let mut grow = |x: f64, y: f64| {
            lo = [lo[0].min(x), lo[1].min(y)];
            hi = [hi[0].max(x), hi[1].max(y)];
        };
        grow(s.pose.x_m, s.pose.y_m);
        for &(a, r) in s.beams.iter().filter(|b| params.usable(b.1)) {
            let (bs, bc) = a.sin_cos();
            grow(
                s.pose.x_m + r * (cos * bc - sin * bs),
                s.pose.y_m + r * (sin * bc + cos * bs),
            );
        }
    }
    if !lo[0].is_finite() {
        return None;
    }
    let res = params.resolution_m;
    let origin = [lo[0] - params.margin_m, lo[1] - params.margin_m];
    let width = ((hi[0] - origin[0] + params.margin_m) / res).ceil() as usize;
    let height = ((hi[1] - origin[1] + params.margin_m) / res).ceil() as usize;
    let mut grid = LogOdds {
        width,
        height,
        resolution_m: res,
        origin,
        odds: vec![0.0; width * height],
    };
    for s in scans {
        grid.cast(s, params);
    }
    Some(OccupancyMap {
        width,
        height,
        resolution_m: res,
        origin_x_m: origin[0],
        origin_y_m: origin[1],
        origin_yaw_rad: 0.0,
        cells: grid.odds.into_iter().map(LogOdds::read).collect(),
    })
}

/// A reference map grown by scans localised in it: what they see where the map is unknown
/// (rooms its own scans saw only through their doors, or never) is added, by ray casting as
/// [`build`] does. What the map observed, free or occupied, is never changed: it stays the
/// reference, so a scan placed wrong can add to the unknown but not move a wall, and the
/// cells the scans observe outvote one placed wrong.
///
/// A scan is taken only from a pose known to within [`GrowthParams`]' deviations (a pose the
/// scan was matched at, not one predicted without it), and the distance field is worth
/// rebuilding once the scans added have driven `rebuild_every_m` or turned 15 deg since the
/// last rebuild ([`Self::rebuild_due`]).
#[derive(Debug, Clone)]
pub struct MapExtension {
    base: OccupancyMap,
    grid: LogOdds,
    params: MapParams,
    growth: GrowthParams,
    scans: usize,
    /// When each cell was first and last hit since it was last seen empty (seconds after
    /// `first_stamp_s`; NaN: not since).
    hit_span: Vec<[f32; 2]>,
    first_stamp_s: Option<f64>,
    /// Cells within [`WALL_CLEARANCE`] cells of one the map has occupied: not drawn occupied.
    by_a_wall: Vec<bool>,
    /// The pose of the last scan added, and of the last one added before a rebuild.
    latest: Option<Pose2>,
    at_rebuild: Option<Pose2>,
}

/// Which scans a [`MapExtension`] takes, and how often its map is worth rebuilding.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GrowthParams {
    /// The largest position deviation (m, the larger of x's and y's) and heading deviation
    /// (deg) of a pose whose scan is added: about a cell, so that what is added is drawn
    /// where it is.
    pub max_sigma_m: f64,
    pub max_sigma_deg: f64,
    /// A cell the scans hit is drawn occupied only once it has been hit over at least this
    /// long without being seen empty between: a wall stays where it is while the robot drives
    /// past it, a person walking by does not. Drawn from one scan, a person walking along the
    /// simulated corridor beside the robot became a wall that moved with it, and the robot's
    /// pose was carried along with them, 12 m in 25 s.
    pub min_seen_s: f64,
    pub rebuild_every_m: f64,
}

impl Default for GrowthParams {
    fn default() -> Self {
        Self {
            max_sigma_m: 0.05,
            max_sigma_deg: 1.0,
            min_seen_s: 1.0,
            rebuild_every_m: 0.5,
        }
    }
}

/// Cells of the map's unknown next to a wall it has (this many cells or fewer) are not drawn
/// occupied: returns from that wall fall there as often as in it (range noise, and a return at
/// a cell's face lands in the cell in front of it half the time), and drawn, they thickened
/// the wall towards the robot by a cell. In the simulated Willow Garage map, whose walls often
/// stand next to cells the map never observed, that doubled the tracking RMSE (6.8 to 10.8 mm).
const WALL_CLEARANCE: usize = 2;

/// A turn since the last rebuild that makes one due, whatever the driving.
const REBUILD_TURN_DEG: f64 = 15.0;

impl MapExtension {
    /// Grows `base`, on its own grid (whose origin's yaw is ignored, as the distance field and
    /// ROS's amcl ignore it).
    pub fn new(base: OccupancyMap, params: MapParams, growth: GrowthParams) -> Self {
        let grid = LogOdds {
            width: base.width,
            height: base.height,
            resolution_m: base.resolution_m,
            origin: [base.origin_x_m, base.origin_y_m],
            odds: vec![0.0; base.width * base.height],
        };
        let cells = base.width * base.height;
        let mut by_a_wall = vec![false; cells];
        let reach = WALL_CLEARANCE as isize;
        for (k, _) in base
            .cells
            .iter()
            .enumerate()
            .filter(|(_, c)| **c == Cell::Occupied)
        {
            let (i, j) = ((k % base.width) as isize, (k / base.width) as isize);
            for b in (j - reach).max(0)..=(j + reach).min(base.height as isize - 1) {
                for a in (i - reach).max(0)..=(i + reach).min(base.width as isize - 1) {
                    by_a_wall[b as usize * base.width + a as usize] = true;
                }
            }
        }
        Self {
            by_a_wall,
            base,
            grid,
            params,
            growth,
            scans: 0,
            hit_span: vec![[f32::NAN; 2]; cells],
            first_stamp_s: None,
            latest: None,
            at_rebuild: None,
        }
    }

    /// Adds `scan` (its pose the one it was localised at) if that pose is known well enough:
    /// `covariance` (row-major x, y, yaw) within the [`GrowthParams`]' deviations. Whether it
    /// was added.
    pub fn offer(&mut self, scan: &PosedScan, covariance: &[f64; 9]) -> bool {
        let sigma_m = covariance[0].max(covariance[4]).sqrt();
        let sigma_deg = covariance[8].sqrt().to_degrees();
        // Also refuses a NaN deviation.
        let known = sigma_m <= self.growth.max_sigma_m && sigma_deg <= self.growth.max_sigma_deg;
        if known {
            self.add(scan);
        }
        known
    }

    /// Whether the scans added since the last [`Self::rebuilt`] have driven far enough, or
    /// turned enough, for the map to be worth rebuilding.
    pub fn rebuild_due(&self) -> bool {
        match (self.latest, self.at_rebuild) {
            (None, _) => false,
            (Some(_), None) => true,
            (Some(now), Some(then)) => {
                (now.x_m - then.x_m).hypot(now.y_m - then.y_m) >= self.growth.rebuild_every_m
                    || lidarfleet_proto::localisation::wrap_angle(now.yaw_rad - then.yaw_rad).abs()
                        >= REBUILD_TURN_DEG.to_radians()
            }
        }
    }

    /// The map has been rebuilt with every scan added so far.
    pub fn rebuilt(&mut self) {
        self.at_rebuild = self.latest;
    }

    /// Adds a scan at the pose it was localised at.
    pub fn add(&mut self, scan: &PosedScan) {
        let t = (scan.stamp_s - *self.first_stamp_s.get_or_insert(scan.stamp_s)) as f32;
        let Self { grid, hit_span, .. } = self;
        grid.cast_watched(scan, &self.params, |c, hit, odds| {
            let span = &mut hit_span[c];
            if hit {
                if span[0].is_nan() {
                    span[0] = t;
                }
                span[1] = t;
            } else if odds < 0.0 {
                // Seen empty: a hit from now on starts again.
                *span = [f32::NAN; 2];
            }
        });
        self.scans += 1;
        self.latest = Some(scan.pose);
    }

    /// How many scans have been added.
    pub fn scans(&self) -> usize {
        self.scans
    }

    /// The reference map where it observed a cell, the added scans where it did not.
    pub fn map(&self) -> OccupancyMap {
        let cells = self
            .base
            .cells
            .iter()
            .zip(self.grid.odds.iter().zip(&self.hit_span))
            .zip(&self.by_a_wall)
            .map(
                |((&cell, (&l, span)), &by_a_wall)| match (cell, LogOdds::read(l)) {
                    // The map's own walls are not thickened.
                    (Cell::Unknown, Cell::Occupied) if by_a_wall => Cell::Unknown,
                    // A span not yet long enough, or none (NaN), is not drawn.
                    (Cell::Unknown, Cell::Occupied)
                        if f64::from(span[1] - span[0])
                            .partial_cmp(&self.growth.min_seen_s)
                            .is_none_or(|o| o.is_lt()) =>
                    {
                        Cell::Unknown
                    }
                    (Cell::Unknown, seen) => seen,
                    (observed, _) => observed,
                },
            )
            .collect();
        OccupancyMap {
            width: self.base.width,
            height: self.base.height,
            resolution_m: self.base.resolution_m,
            origin_x_m: self.base.origin_x_m,
            origin_y_m: self.base.origin_y_m,
            origin_yaw_rad: self.base.origin_yaw_rad,
            cells,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scan_of_a_wall_marks_the_wall_and_clears_the_way() {
        // A laser at the origin looking along +x at a wall 3 m away, 20 times.
        let scan = PosedScan {
            stamp_s: 0.0,
            pose: Pose2 {
                x_m: 0.0,
                y_m: 0.0,
                yaw_rad: 0.0,
            },
            beams: (-10..=10)
                .map(|k| {
                    let a = f64::from(k).to_radians();
                    (a, 3.0 / a.cos())
                })
                .collect(),
        };
        let map = build(&vec![scan; 20], &MapParams::default()).unwrap();
        let at = |x: f64, y: f64| {
            let (i, j) = map.cell_of(x, y).unwrap();
            map.get(i, j)
        };
        assert_eq!(at(3.01, 0.0), Cell::Occupied);
        assert_eq!(at(1.5, 0.0), Cell::Free);
        assert_eq!(at(1.5, -0.9), Cell::Unknown, "outside the beams");
    }

    #[test]
    fn an_extension_maps_what_the_map_never_saw_and_keeps_what_it_did() {
        let looking = |x_m: f64, yaw_deg: f64, range_m: f64| PosedScan {
            stamp_s: 0.0,
            pose: Pose2 {
                x_m,
                y_m: 0.0,
                yaw_rad: yaw_deg.to_radians(),
            },
            beams: (-10..=10)
                .map(|k| {
                    let a = f64::from(k).to_radians();
                    (a, range_m / a.cos())
                })
                .collect(),
        };
        // The reference map: a wall 3 m ahead of a laser at the origin looking along +x, and
        // behind the laser, where it never looked, nothing known.
        let mut base = build(&vec![looking(0.0, 0.0, 3.0); 20], &MapParams::default()).unwrap();
        // Room behind it to map into: the same grid, grown to the left by hand.
        let grown = 80;
        base = OccupancyMap {
            width: base.width + grown,
            origin_x_m: base.origin_x_m - grown as f64 * base.resolution_m,
            cells: (0..base.height)
                .flat_map(|j| {
                    let row = &base.cells[j * base.width..(j + 1) * base.width];
                    std::iter::repeat_n(Cell::Unknown, grown).chain(row.iter().copied())
                })
                .collect(),
            ..base
        };
        let at = |map: &OccupancyMap, x: f64, y: f64| {
            let (i, j) = map.cell_of(x, y).unwrap();
            map.get(i, j)
        };
        assert_eq!(at(&base, -3.0, 0.0), Cell::Unknown);
        let mut extension =
            MapExtension::new(base.clone(), MapParams::default(), GrowthParams::default());
        // Looking back (along -x) at a wall 3.02 m behind, and (wrongly placed) at a "wall" 1.5 m
        // ahead, in the middle of the reference's free floor.
        for k in 0..20 {
            let at = |scan: PosedScan| PosedScan {
                stamp_s: f64::from(k) * 0.1,
                ..scan
            };
            extension.add(&at(looking(0.0, 180.0, 3.02)));
            extension.add(&at(looking(0.0, 0.0, 1.5)));
        }
        assert_eq!(extension.scans(), 40);
        let map = extension.map();
        assert_eq!(at(&map, -3.02, 0.0), Cell::Occupied, "the wall it saw");
        assert_eq!(at(&map, -1.5, 0.0), Cell::Free, "the floor on the way");
        assert_eq!(
            at(&map, 1.51, 0.0),
            Cell::Free,
            "the reference's floor is kept"
        );
        assert_eq!(at(&map, 3.01, 0.0), Cell::Occupied, "and its wall");
        assert_eq!(at(&map, -1.5, -0.9), Cell::Unknown, "outside every beam");
        let known = |m: &OccupancyMap| m.cells.iter().filter(|c| **c != Cell::Unknown).count();
        assert!(known(&map) > known(&base));
    }

    #[test]
    fn an_extension_takes_only_scans_placed_well_and_is_rebuilt_as_they_drive() {
        let empty = OccupancyMap::new_free(40, 40, 0.05, -1.0, -1.0);
        let mut extension = MapExtension::new(empty, MapParams::default(), GrowthParams::default());
        let scan = |x_m: f64, yaw_deg: f64| PosedScan {
            stamp_s: 0.0,
            pose: Pose2 {
                x_m,
                y_m: 0.0,
                yaw_rad: yaw_deg.to_radians(),
            },
            beams: vec![(0.0, 0.5)],
        };
        let known = |sigma_m: f64, sigma_deg: f64| {
            crate::covariance::diagonal([sigma_m, sigma_m, sigma_deg.to_radians()])
        };
        assert!(!extension.rebuild_due(), "nothing added yet");
        assert!(
            !extension.offer(&scan(0.0, 0.0), &known(0.06, 0.5)),
            "6 cm off"
        );
        assert!(
            !extension.offer(&scan(0.0, 0.0), &known(0.02, 1.5)),
            "1.5 deg off"
        );
        assert!(
            !extension.offer(&scan(0.0, 0.0), &known(f64::NAN, 0.5)),
            "NaN"
        );
        assert_eq!(extension.scans(), 0);
        assert!(extension.offer(&scan(0.0, 0.0), &known(0.02, 0.5)));
        assert!(extension.rebuild_due(), "the first scan added");
        extension.rebuilt();
        assert!(!extension.rebuild_due());
        assert!(extension.offer(&scan(0.3, 10.0), &known(0.02, 0.5)));
        assert!(!extension.rebuild_due(), "0.3 m and 10 deg since");
        assert!(extension.offer(&scan(0.6, 0.0), &known(0.02, 0.5)));
        assert!(extension.rebuild_due(), "0.6 m since");
        extension.rebuilt();
        assert!(extension.offer(&scan(0.6, 20.0), &known(0.02, 0.5)));
        assert!(extension.rebuild_due(), "turned 20 deg since");
        assert_eq!(extension.scans(), 4);
    }

    #[test]
    fn a_person_walking_past_is_not_drawn_and_a_wall_seen_for_a_second_is() {
        // A laser at the origin looking along +x at a wall 1.52 m away, a beam every 0.1 s for
        // `scans`; a person crosses the beam at 0.62 m for the scans in `person`.
        let drawn = |scans: i32, person: std::ops::Range<i32>| {
            let unknown = OccupancyMap {
                cells: vec![Cell::Unknown; 80 * 80],
                ..OccupancyMap::new_free(80, 80, 0.05, -2.0, -2.0)
            };
            let mut extension =
                MapExtension::new(unknown, MapParams::default(), GrowthParams::default());
            for k in 0..scans {
                let range = if person.contains(&k) { 0.62 } else { 1.52 };
                extension.add(&PosedScan {
                    stamp_s: f64::from(k) * 0.1,
                    pose: Pose2::IDENTITY,
                    beams: vec![(0.0, range)],
                });
            }
            let map = extension.map();
            let at = |x: f64| {
                let (i, j) = map.cell_of(x, 0.01).unwrap();
                map.get(i, j) == Cell::Occupied
            };
            (at(1.52), at(0.62))
        };
        assert_eq!(
            drawn(16, 3..6),
            (true, false),
            "the wall over 1.5 s, the person 0.3 s"
        );
        assert_eq!(
            drawn(9, 0..0),
            (false, false),
            "the wall seen for 0.8 s only"
        );
        assert_eq!(
            drawn(16, 3..15),
            (true, true),
            "someone standing there for 1.1 s"
        );
    }

    #[test]
    fn the_maps_own_walls_are_not_thickened_by_returns_falling_just_in_front_of_them() {
        // A wall of the map at x in [1.5, 1.55), everything else unknown; returns from it, range
        // noise and all, fall in the unknown cell in front of it for two seconds.
        let mut map = OccupancyMap {
            cells: vec![Cell::Unknown; 80 * 80],
            ..OccupancyMap::new_free(80, 80, 0.05, -2.0, -2.0)
        };
        map.fill_rect(1.5, -2.0, 1.55, 2.0, Cell::Occupied);
        let mut extension = MapExtension::new(map, MapParams::default(), GrowthParams::default());
        for k in 0..20 {
            extension.add(&PosedScan {
                stamp_s: f64::from(k) * 0.1,
                pose: Pose2::IDENTITY,
                beams: vec![(0.0, 1.48), (0.3, 1.48 / 0.3f64.cos())],
            });
        }
        let grown = extension.map();
        let at = |x: f64, y: f64| {
            let (i, j) = grown.cell_of(x, y).unwrap();
            grown.get(i, j)
        };
        assert_eq!(
            at(1.47, 0.01),
            Cell::Unknown,
            "not drawn in front of the wall"
        );
        assert_eq!(at(1.52, 0.01), Cell::Occupied, "the wall");
        assert_eq!(at(0.7, 0.01), Cell::Free, "the floor on the way");
    }
}
