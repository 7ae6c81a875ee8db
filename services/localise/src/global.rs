//! Global relocalisation: the robot's pose over the whole map with no prior, by branch-and-bound
//! correlative matching (Hess et al., "Real-time loop closure in 2D LIDAR SLAM", 2016), then
//! refined by ICP, with a confidence that is low wherever the map has another place the scan
//! fits nearly as well.
//!
//! The map becomes a match grid: each cell scores `exp(-d^2 / 2 sigma^2)` for its distance `d`
//! to the nearest wall, pooled (max) to the search resolution. Level `h` of the pyramid holds,
//! at every cell, the best level-0 value over the `2^h x 2^h` window that starts there, so the
//! sum over a scan's points at level `h` bounds every translation in that window from above.
//! For each heading, windows are scored coarsest first and split best-first; a window is
//! dropped as soon as its bound cannot beat the candidates already found. Only windows holding
//! a cell the robot may stand on are searched: floor the map saw free, or cells it never
//! observed within `unknown_reach_m` of such floor (a room the map's scans saw only through its
//! door). Map cells it never observed score as [`unknown_share`] of a wall: a return there
//! is no evidence against a place.
//!
//! Instead of the single best pose the search keeps the best few that are *distinct* (further
//! apart than `distinct_m` or `distinct_deg`); each is refined by ICP and ranked by the scan's
//! likelihood there, counting both how near each point lies to a wall and whether its beam
//! would have had to pass through one. The confidence is the best place's share of the
//! (tempered) likelihood among them: a long corridor, or a room that looks the same turned
//! round, yields several nearly equal places and so a low confidence.

use lidarfleet_formats::rosmap::{distance_field, Cell, OccupancyMap};
use lidarfleet_proto::localisation::wrap_angle as wrap;
use lidarfleet_proto::localisation::Pose2;

use crate::field::DistanceField;
use crate::icp::{align, align_multi_start, align_turned, Alignment, IcpParams, Kernel, Prior};
use crate::likelihood::{log_likelihood, unknown_share};
use crate::scan_match::match_scans;
use crate::tracking::OdometryDrift;

#[derive(Debug, Clone, PartialEq)]
pub struct GlobalParams {
    /// Cell size of the search grid (map cells are pooled up to it).
    pub resolution_m: f64,
    /// Width of the match kernel.
    pub sigma_m: f64,
    /// Heading step of the search.
    pub angular_step_deg: f64,
    /// Pyramid levels: the coarsest window is `2^(levels - 1)` search cells wide.
    pub levels: usize,
    /// Scan points used by the search (evenly thinned); ICP uses them all.
    pub max_points: usize,
    pub max_range_m: f64,
    /// Candidates closer than both of these are the same place.
    pub distinct_m: f64,
    pub distinct_deg: f64,
    /// Distinct places kept for refinement.
    pub candidates: usize,
    /// Least mean match value (0..1) a candidate must reach to be kept.
    pub min_match: f64,
    /// Scan points are not independent (a wall is seen by many beams, the map misses what
    /// moved): their joint log-likelihood is multiplied by this before places are compared.
    pub tempering: f64,
    /// How far from floor the map saw free the robot may stand in cells the map never
    /// observed. A map made from part of a log has seen many rooms only through their doors; 0
    /// searches free cells alone.
    pub unknown_reach_m: f64,
    /// The refined places' covariance, as the tracker's ([`IcpParams::covariance_inflation`]).
    pub covariance_inflation: f64,
    /// How far (x, y in metres, yaw in radians; one deviation) a window's place, walked back
    /// through its scans ([`Walk`]), may be refined at a scan from where the link from the
    /// scan after puts it, before the link's own error: the refinement's play.
    pub link_floor: [f64; 3],
    /// How the links' error grows with the motion they span, as odometry's does.
    pub link_drift: OdometryDrift,
}

impl Default for GlobalParams {
    fn default() -> Self {
        Self {
            resolution_m: 0.1,
            sigma_m: 0.1,
            angular_step_deg: 1.0,
            levels: 7,
            max_points: 100,
            max_range_m: 20.0,
            distinct_m: 1.0,
            distinct_deg: 30.0,
            candidates: 6,
            min_match: 0.2,
            tempering: 0.1,
            unknown_reach_m: 2.0,
            covariance_inflation: crate::icp::COVARIANCE_INFLATION,
            link_floor: [0.05, 0.05, 1f64.to_radians()],
            link_drift: OdometryDrift::default(),
        }
    }
}

impl GlobalParams {
    /// The defaults with the scans' covariance taken as if they held `inflation` times fewer
    /// independent points, as [`crate::tracking::TrackerParams::with_covariance_inflation`].
    pub fn with_covariance_inflation(inflation: f64) -> Self {
        Self {
            covariance_inflation: inflation,
            ..Self::default()
        }
    }
}

/// What a relocalisation found.
#[derive(Debug, Clone, PartialEq)]
pub struct Relocalisation {
    /// The distinct places found, refined by ICP, most likely first.
    pub places: Vec<Place>,
    /// In [0, 1]: the best place's posterior among the places found, times its ICP score.
    pub confidence: f64,
    /// Windows and leaves scored by the search: its cost.
    pub evaluated: usize,
    /// Scans at which a window's places were refined walking back through it ([`Walk`]): the
    /// rest of its cost.
    pub refined: usize,
}

/// One place the scan fits.
#[derive(Debug, Clone, PartialEq)]
pub struct Place {
    /// The refined pose, its ICP score (inlier fraction) and covariance.
    pub alignment: Alignment,
    /// Of the scan at that pose ([`log_likelihood`]); for a window of scans, of the window
    /// ([`ScanWindow::relocalise`]).
    pub log_likelihood: f64,
    /// Among the places found, from the tempered likelihoods.
    pub posterior: f64,
}

impl Relocalisation {
    /// The most likely place; `None` if nothing reached `min_match`.
    pub fn best(&self) -> Option<&Alignment> {
        self.places.first().map(|p| &p.alignment)
    }

    /// The most likely place other than the best.
    pub fn runner_up(&self) -> Option<&Alignment> {
        self.places.get(1).map(|p| &p.alignment)
    }
}

/// The match-grid pyramid of one map, built once.
#[derive(Debug, Clone)]
pub struct GlobalMatcher {
    params: GlobalParams,
    width: i32,
    height: i32,
    /// Every level extends `margin` cells beyond the map on each side: the coarsest window's
    /// width plus the scan's reach (`max_range_m`), so that every cell a scan point can fall
    /// in, from any window the search scores, is in the grid, and scoring needs no bounds
    /// test (cells outside the map match nothing).
    margin: i32,
    /// Cells per row of every level: `width + 2 margin`.
    stride: usize,
    origin: [f64; 2],
    /// Per level, `(width + 2 margin) x (height + 2 margin)` match values, 0..255: at each
    /// cell the best level-0 value of the window that starts there.
    levels: Vec<Vec<u8>>,
    /// Per level, whether the window holds a cell the robot may stand on.
    standable: Vec<Vec<bool>>,
}

#[derive(Debug, Clone, Copy)]
struct Candidate {
    heading: usize,
    i: i32,
    j: i32,
    score: u32,
}

impl GlobalMatcher {
    /// # Panics
    /// If `params` asks for no levels, a non-positive resolution or a range that is not
    /// positive and finite.
    pub fn new(map: &OccupancyMap, field: &DistanceField, params: GlobalParams) -> Self {
        assert!(
            params.levels >= 1 && params.levels <= 12,
            "levels in 1..=12"
        );
        assert!(params.resolution_m > 0.0 && params.sigma_m > 0.0);
        assert!(params.max_range_m > 0.0 && params.max_range_m.is_finite());
        assert!(
            params.unknown_reach_m >= 0.0,
            "unknown_reach_m must not be negative"
        );
        let pool = (params.resolution_m / map.resolution_m).round().max(1.0) as usize;
        let resolution = pool as f64 * map.resolution_m;
        let (width, height) = (map.width.div_ceil(pool), map.height.div_ceil(pool));
        let reach = (params.max_range_m / resolution).ceil() as usize + 1;
        let margin = (1usize << (params.levels - 1)) + reach;
        let (stride, rows) = (width + 2 * margin, height + 2 * margin);
        let mut match0 = vec![0u8; stride * rows];
        let mut standable0 = vec![false; stride * rows];
        let inverse = -0.5 / (params.sigma_m * params.sigma_m);
        let unknown = (255.0 * unknown_share(field)).round() as u8;
        let free_cells: Vec<bool> = map.cells.iter().map(|c| *c == Cell::Free).collect();
        let to_free = distance_field(&free_cells, map.width, map.height);
        let reach_cells = params.unknown_reach_m / map.resolution_m;
        for row in 0..map.height {
            for column in 0..map.width {
                let d = field.at_cell(column, row);
                let (x, y) = map.cell_centre(column, row);
                let value = if field.cannot_say(x, y, d) {
                    unknown
                } else {
                    (255.0 * (d * d * inverse).exp()).round() as u8
                };
                let k = (row / pool + margin) * stride + column / pool + margin;
                match0[k] = match0[k].max(value);
                standable0[k] |= match map.get(column, row) {
                    Cell::Free => true,
                    Cell::Unknown => to_free[row * map.width + column] <= reach_cells,
                    Cell::Occupied => false,
                };
            }
        }
        let mut levels = vec![match0];
        let mut standable = vec![standable0];
        for h in 1..params.levels {
            let half = 1usize << (h - 1);
            let (below, below_standable) = (&levels[h - 1], &standable[h - 1]);
            let mut level = vec![0u8; stride * rows];
            let mut level_standable = vec![false; stride * rows];
            for y in 0..rows {
                for x in 0..stride {
                    let mut best = 0u8;
                    let mut any = false;
                    for (dx, dy) in [(0, 0), (half, 0), (0, half), (half, half)] {
                        if x + dx < stride && y + dy < rows {
                            let k = (y + dy) * stride + x + dx;
                            best = best.max(below[k]);
                            any |= below_standable[k];
                        }
                    }
                    level[y * stride + x] = best;
                    level_standable[y * stride + x] = any;
                }
            }
            levels.push(level);
            standable.push(level_standable);
        }
        Self {
            params: GlobalParams {
                resolution_m: resolution,
                ..params
            },
            width: width as i32,
            height: height as i32,
            margin: margin as i32,
            stride,
            origin: [map.origin_x_m, map.origin_y_m],
            levels,
            standable,
        }
    }

    pub fn params(&self) -> &GlobalParams {
        &self.params
    }

    /// Where cell (i, j) of the map (either may be negative, down to `-margin`) is in a level.
    fn index(&self, i: i32, j: i32) -> usize {
        (j + self.margin) as usize * self.stride + (i + self.margin) as usize
    }

    /// The sum of the level's values over the scan's points (`offsets`: their cells from the
    /// window's, as index steps) for the window starting at map cell (i, j), which lies in the
    /// map.
    fn score(&self, level: usize, offsets: &[isize], i: i32, j: i32) -> u32 {
        let (grid, base) = (&self.levels[level], self.index(i, j));
        offsets
            .iter()
            .map(|&k| u32::from(grid[base.wrapping_add_signed(k)]))
            .sum()
    }

    /// [`Self::score`] of the four windows starting at (i, j), (i + half, j), (i, j + half) and
    /// (i + half, j + half), in one pass over the points (a window's four children). Those
    /// past the map's high edges are scored too (on the margin), for the caller to drop.
    ///
    /// The pass stops once no window can score over `bar` even if every point left matched
    /// fully; the sums are then those bounds, none over `bar`. Most children are dropped: in
    /// a Willow search, 95 % of the 0.4 m windows scored were not split further.
    fn score_quad(
        &self,
        level: usize,
        offsets: &[isize],
        (i, j): (i32, i32),
        half: i32,
        bar: u32,
    ) -> [u32; 4] {
        let grid = &self.levels[level];
        let base = self.index(i, j);
        let (right, up) = (half as usize, half as usize * self.stride);
        let mut sums = [0u32; 4];
        let mut left = offsets.len() as u32 * 255;
        for chunk in offsets.chunks(QUAD_CHUNK) {
            for &k in chunk {
                let at = base.wrapping_add_signed(k);
                sums[0] += u32::from(grid[at]);
                sums[1] += u32::from(grid[at + right]);
                sums[2] += u32::from(grid[at + up]);
                sums[3] += u32::from(grid[at + up + right]);
            }
            left -= chunk.len() as u32 * 255;
            if sums.iter().all(|s| s + left <= bar) {
                return sums.map(|s| s + left);
            }
        }
        sums
    }

    /// Whether the window at (i, j) of `level` holds a cell the robot may stand on.
    fn may_stand(&self, level: usize, i: i32, j: i32) -> bool {
        self.standable[level][self.index(i, j)]
    }

    fn pose_of(&self, c: &Candidate, headings: usize) -> Pose2 {
        let r = self.params.resolution_m;
        Pose2 {
            x_m: self.origin[0] + (f64::from(c.i) + 0.5) * r,
            y_m: self.origin[1] + (f64::from(c.j) + 0.5) * r,
            yaw_rad: wrap(c.heading as f64 * std::f64::consts::TAU / headings as f64),
        }
    }

    /// Searches the whole map for `points` (the scan in the robot frame).
    pub fn relocalise(&self, field: &DistanceField, points: &[[f64; 2]]) -> Relocalisation {
        let p = &self.params;
        let usable: Vec<[f64; 2]> = points
            .iter()
            .filter(|q| q[0].is_finite() && q[1].is_finite() && q[0].hypot(q[1]) <= p.max_range_m)
            .copied()
            .collect();
        let stride = usable.len().div_ceil(p.max_points.max(1)).max(1);
        let thinned: Vec<[f64; 2]> = usable.iter().step_by(stride).copied().collect();
        let headings = (360.0 / p.angular_step_deg).round().max(1.0) as usize;
        // Per heading, each point's cell from the robot's as a step in the levels' index (the
        // points lie within max_range_m, inside the margin).
        let offsets: Vec<Vec<isize>> = (0..headings)
            .map(|h| {
                let (s, c) = (h as f64 * std::f64::consts::TAU / headings as f64).sin_cos();
                thinned
                    .iter()
                    .map(|q| {
                        let di = ((c * q[0] - s * q[1]) / p.resolution_m).round() as isize;
                        let dj = ((s * q[0] + c * q[1]) / p.resolution_m).round() as isize;
                        dj * self.stride as isize + di
                    })
                    .collect::<Vec<isize>>()
            })
            // In the order they lie in memory: the sums are the same, and the reads of one
            // window's points walk the grid's rows in turn. In the Willow map a search took
            // 12 % less time.
            .map(|mut offsets| {
                offsets.sort_unstable();
                offsets
            })
            .collect();
        let top = self.levels.len() - 1;
        let step = 1i32 << top;
        let mut roots = Vec::new();
        for (heading, offsets) in offsets.iter().enumerate() {
            for j in (0..self.height).step_by(step as usize) {
                for i in (0..self.width).step_by(step as usize) {
                    if self.may_stand(top, i, j) {
                        roots.push(Candidate {
                            heading,
                            i,
                            j,
                            score: self.score(top, offsets, i, j),
                        });
                    }
                }
            }
        }
        let mut search = Search {
            matcher: self,
            offsets: &offsets,
            headings,
            floor: (p.min_match * 255.0 * thinned.len() as f64) as u32,
            kept: Vec::new(),
            evaluated: roots.len(),
        };
        roots.sort_unstable_by_key(|c| std::cmp::Reverse(c.score));
        search.branch(top, &roots);
        let evaluated = search.evaluated;
        let kept: Vec<Pose2> = search
            .kept
            .iter()
            .map(|c| self.pose_of(c, headings))
            .collect();
        self.refine(field, points, &kept, evaluated)
    }

    /// ICP from each kept candidate; the distinct places it reaches, most likely first.
    fn refine(
        &self,
        field: &DistanceField,
        points: &[[f64; 2]],
        kept: &[Pose2],
        evaluated: usize,
    ) -> Relocalisation {
        let icp = self.icp();
        let refined: Vec<(Alignment, f64)> = kept
            .iter()
            .map(|start| {
                let a = align(field, points, *start, &icp);
                (a, log_likelihood(field, points, a.pose))
            })
            .collect();
        // One entry per place: ICP may bring two candidates to the same pose.
        rank(self.merge_near(refined), self.params.tempering, evaluated)
    }

    /// How the places found are refined: ICP as the tracker's, but matching a wall whichever
    /// side of it a return strikes ([`IcpParams::one_sided_walls`] off). The places start up
    /// to half a search cell and a heading step off, and the window's walk a few degrees of
    /// odometry off; on the Intel log's half split one-sided walls here found 81.5 % against
    /// 82.9 %, 7 more claimed wrong. For the same reason the scan's walls are held to the
    /// map's directions under Huber's kernel ([`Kernel`]): under Geman-McClure's alone, 82.0 %.
    fn icp(&self) -> IcpParams {
        IcpParams {
            covariance_inflation: self.params.covariance_inflation,
            one_sided_walls: false,
            orientation_kernel: Kernel::Huber,
            ..IcpParams::default()
        }
    }

    /// Of `places`, the most likely of each group nearer than `distinct_m` and
    /// `distinct_deg`, most likely first.
    fn merge_near(&self, mut places: Vec<(Alignment, f64)>) -> Vec<(Alignment, f64)> {
        places.sort_by(|a, b| b.1.total_cmp(&a.1));
        let mut kept: Vec<(Alignment, f64)> = Vec::new();
        for (a, l) in places {
            if kept.iter().all(|(k, _)| self.distinct(&k.pose, &a.pose)) {
                kept.push((a, l));
            }
        }
        kept
    }

    fn distinct(&self, a: &Pose2, b: &Pose2) -> bool {
        (a.x_m - b.x_m).hypot(a.y_m - b.y_m) > self.params.distinct_m
            || wrap(a.yaw_rad - b.yaw_rad).abs() > self.params.distinct_deg.to_radians()
    }
}

/// The last few scans and the places each fits, for relocalising from several scans at once:
/// one scan of a room or corridor often fits several places, a few metres of driving rarely do.
/// Each scan is placed relative to the one before it by odometry, or by matching the two
/// ([`Links`]): odometry alone may err by degrees between them. The scans are not simply
/// joined into one; every place found for any of them, or for the scans joined, is carried to
/// the latest scan, and scored by walking it back through the window, refining at each scan,
/// summing the scans' log-likelihoods ([`ScanWindow::relocalise`]).
/// A turn on the spot this large spaces a window's scans as `spacing_m` of driving does
/// ([`ScanWindow::is_spaced`]).
pub const SPACING_TURN_DEG: f64 = 15.0;

#[derive(Debug, Clone)]
pub struct ScanWindow {
    capacity: usize,
    links: Links,
    scans: std::collections::VecDeque<WindowScan>,
    /// The number the next scan gets: a walk remembered from one search names the scans it
    /// went through, which the next search's window may still hold.
    next_id: u64,
    /// The last search's places walked back through the window ([`Walk`]).
    walks: Vec<Walk>,
    /// The last search's most likely distinct places (as many as one search keeps), and the
    /// scan it was made at.
    found: Option<(u64, Vec<Pose2>)>,
}

/// How a window's scans are placed relative to one another.
///
/// Which suits depends on the sensor. A level scanner sees mostly the same walls from a metre
/// on, and its scans matched to each other are far better than poor wheel odometry: on the
/// Intel log (180-beam level scans, odometry off by a median 2.6 deg and 5.9 deg at the 90th
/// percentile between scans a metre apart), matched links are off by 0.40 and 1.23 deg, and
/// `--global` finds 84.0 % of the scans against 82.9 % (16 scans: 89.9 %). A push-broom scan
/// sees a new strip of floor and wall each metre: in the simulated Willow drive, matched links
/// were off by 0.43 deg (4.9 deg at the 90th percentile) against odometry's 0.04 deg, and 7 of
/// 96 relocalisations were confidently wrong against none.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Links {
    /// By odometry alone.
    #[default]
    Odometry,
    /// Each scan matched to the one before it from odometry's guess
    /// ([`crate::scan_match::match_scans`]), odometry's guess where they share too little.
    Matched,
}

impl std::str::FromStr for Links {
    type Err = String;

    /// `odometry` or `matched`.
    fn from_str(text: &str) -> Result<Self, String> {
        match text {
            "odometry" => Ok(Links::Odometry),
            "matched" => Ok(Links::Matched),
            other => Err(format!("expected odometry or matched, got {other:?}")),
        }
    }
}

#[derive(Debug, Clone)]
struct WindowScan {
    /// In the order the scans came, from 0.
    id: u64,
    odometry: Pose2,
    /// Where the scan was taken in the window's own frame: odometry's, or the scans' matched
    /// motions chained ([`Links`]).
    frame: Pose2,
    /// Whether `frame` was matched to the scan before's ([`Links::Matched`] and they shared
    /// enough).
    matched: bool,
    points: Vec<[f64; 2]>,
    places: Vec<Pose2>,
}

/// A place walked back through a window, latest scan first: at each scan (by its number), the
/// pose refined there, the scan's log-likelihood at it, and how likely the link from the scan
/// after says that pose is. The next search's walks pass
/// through the same scans, and one that reaches a scan at the same pose as this did goes on
/// as this did: it takes the rest from here. Each search then refines its places at the new
/// scan and the one before it, and at each earlier scan only where it goes a new way, not at
/// every scan of the window: with 20 scans a search in the Willow Garage map took 2.7 s, with
/// 6, 0.6 s.
#[derive(Debug, Clone)]
struct Walk {
    steps: Vec<Step>,
    /// Of the steps, how many this walk refined itself (the others it took from a remembered
    /// walk).
    refined: usize,
}

/// About how many of a scan's points a walk refines its pose on ([`IcpParams::most_points`]):
/// as many as its likelihood is cast from ([`log_likelihood`]). A Willow push-broom scan has
/// 370-470 (every second one is used); a level scanner's 180 (the Intel log) are refined on
/// all of them.
const WALK_POINTS: usize = 300;

/// How many of a window's latest scans carry their own places to its search
/// ([`ScanWindow::push_and_relocalise`]).
const CARRIED_SCANS: usize = 6;

/// How near a walk's pose at a scan must be to a remembered walk's there to go on as it did.
/// ICP from nearby starts stops within a millimetre of the same fit; the walks that miss are
/// places no search walked before. With 1 cm and 0.2 deg the Willow searches refined about as
/// many scans (339-518 a search against 313-511).
const SAME_WALK_M: f64 = 0.03;
const SAME_WALK_DEG: f64 = 0.5;

/// A walk's pose at one scan of the window.
#[derive(Debug, Clone, Copy)]
struct Step {
    /// The scan's [`WindowScan::id`].
    id: u64,
    pose: Pose2,
    /// Of the scan at `pose` ([`log_likelihood`]).
    log_likelihood: f64,
    /// The log-density of how far `pose` is from where the link from the later scan's step
    /// puts it ([`Prior::log_density`]); 0 at the walk's first step.
    link: f64,
}

impl Walk {
    /// The steps after scan `id`, if this walk was at `pose` there.
    fn after(&self, id: u64, pose: &Pose2) -> Option<&[Step]> {
        let k = self.steps.iter().position(|s| s.id == id)?;
        let at = &self.steps[k].pose;
        let same = (at.x_m - pose.x_m).hypot(at.y_m - pose.y_m) < SAME_WALK_M
            && wrap(at.yaw_rad - pose.yaw_rad).abs() < SAME_WALK_DEG.to_radians();
        same.then(|| &self.steps[k + 1..])
    }

    /// The scans' summed log-likelihoods, and the links' summed log-densities.
    fn log_likelihood(&self) -> (f64, f64) {
        self.steps
            .iter()
            .fold((0.0, 0.0), |(l, k), s| (l + s.log_likelihood, k + s.link))
    }
}

impl GlobalParams {
    /// How far (one deviation, x, y and yaw) a walk's refined pose at a scan may be from where
    /// the link from the scan after, `link`, puts it. Its x and y are equal unless
    /// `link_floor`'s are, so they hold along the map's axes ([`Prior`]'s) as well as the
    /// link's.
    fn link_sigma(&self, link: Pose2) -> [f64; 3] {
        self.link_drift.widen(self.link_floor, link)
    }
}

impl ScanWindow {
    /// Holds up to `capacity` scans (at least 1), linked by odometry ([`Links::Odometry`]).
    pub fn new(capacity: usize) -> Self {
        Self::with_links(capacity, Links::default())
    }

    pub fn with_links(capacity: usize, links: Links) -> Self {
        Self {
            capacity: capacity.max(1),
            links,
            scans: std::collections::VecDeque::new(),
            next_id: 0,
            walks: Vec::new(),
            found: None,
        }
    }

    /// Adds a scan taken at `odometry`, placed in the window's frame ([`Links`]), dropping the
    /// earliest once full.
    fn append(&mut self, odometry: Pose2, points: Vec<[f64; 2]>, places: Vec<Pose2>) {
        let (frame, matched) = match self.scans.back() {
            None => (odometry, false),
            Some(before) => {
                let guess = before.odometry.between(&odometry);
                let found = match self.links {
                    Links::Odometry => None,
                    Links::Matched => match_scans(&before.points, &points, guess),
                };
                let moved = found.map_or(guess, |f| f.pose);
                (before.frame.compose(&moved), found.is_some())
            }
        };
        if self.scans.len() == self.capacity {
            self.scans.pop_front();
        }
        self.scans.push_back(WindowScan {
            id: self.next_id,
            odometry,
            frame,
            matched,
            points,
            places,
        });
        self.next_id += 1;
    }

    /// Adds a scan taken at `odometry` (any consistent odometry frame), searching the map for
    /// it.
    pub fn push(
        &mut self,
        matcher: &GlobalMatcher,
        field: &DistanceField,
        odometry: Pose2,
        points: Vec<[f64; 2]>,
    ) {
        let found = matcher.relocalise(field, &points);
        let places = found.places.iter().map(|p| p.alignment.pose).collect();
        self.append(odometry, points, places);
    }

    pub fn clear(&mut self) {
        self.scans.clear();
        self.walks.clear();
        self.found = None;
    }

    /// Where odometry was at the latest scan.
    pub fn last_odometry(&self) -> Option<Pose2> {
        self.scans.back().map(|s| s.odometry)
    }

    /// Whether a scan taken at `odometry` adds to the window: the robot drove `spacing_m` or
    /// turned [`SPACING_TURN_DEG`] since its latest scan (or the window is empty). Scans from
    /// one spot see the same walls again, and add nothing to tell places apart.
    pub fn is_spaced(&self, odometry: Pose2, spacing_m: f64) -> bool {
        self.last_odometry().is_none_or(|last| {
            let d = last.between(&odometry);
            d.x_m.hypot(d.y_m) >= spacing_m
                || wrap(d.yaw_rad).abs() >= SPACING_TURN_DEG.to_radians()
        })
    }

    pub fn len(&self) -> usize {
        self.scans.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scans.is_empty()
    }

    /// How far the robot drove (by odometry) from the window's first scan to its last: turns
    /// on the spot add nothing.
    pub fn driven_m(&self) -> f64 {
        self.scans
            .iter()
            .zip(self.scans.iter().skip(1))
            .map(|(a, b)| (b.odometry.x_m - a.odometry.x_m).hypot(b.odometry.y_m - a.odometry.y_m))
            .sum()
    }

    /// The window's scans in the latest scan's frame, as they are linked ([`Links`]).
    pub fn joined(&self) -> Vec<[f64; 2]> {
        let Some(latest) = self.scans.back() else {
            return Vec::new();
        };
        self.scans
            .iter()
            .flat_map(|scan| {
                let to_latest = latest.frame.between(&scan.frame);
                let (s, c) = to_latest.yaw_rad.sin_cos();
                scan.points.iter().map(move |p| {
                    [
                        to_latest.x_m + c * p[0] - s * p[1],
                        to_latest.y_m + s * p[0] + c * p[1],
                    ]
                })
            })
            .collect()
    }

    /// The latest scan's places over the whole window; each place's `log_likelihood` is the
    /// window's sum, with its walk's links ([`Prior::log_density`], untempered). The window's
    /// scans partly see the same walls again, so their evidence is tempered by a further square
    /// root of their number: between one scan's worth (had they all seen the same) and all of
    /// theirs (had none), so that small differences in how well the copies of a place that
    /// repeats are fitted do not add up to confidence in one.
    ///
    /// Where the places come from: each scan's own (carried to the latest by the window's
    /// links and refined there) and the joined window's (the scans joined and searched for as
    /// one: a few metres of driving pick out the places that fit them all, where one scan's
    /// places are spread along whatever it cannot tell apart, such as a corridor). Each is
    /// walked back through the window, refined at each earlier scan from where the links put
    /// it, until it meets a walk of the last search ([`Walk`]). Places are scored before near
    /// ones are merged, so the better of two nearby fits is kept.
    ///
    /// [`Self::push`] then [`Self::relocalise`], with the new scan's own search and the joined
    /// window's (the two map-wide searches) on two threads, remembering the walks for the next
    /// search.
    pub fn push_and_relocalise(
        &mut self,
        matcher: &GlobalMatcher,
        field: &DistanceField,
        odometry: Pose2,
        points: Vec<[f64; 2]>,
    ) -> Relocalisation {
        self.append(odometry, points, Vec::new());
        let joined = (self.scans.len() > 1).then(|| self.joined());
        let latest = self
            .scans
            .back()
            .map(|s| s.points.as_slice())
            .unwrap_or_default();
        let (own, together) = std::thread::scope(|scope| {
            let together = joined
                .as_ref()
                .map(|joined| scope.spawn(|| matcher.relocalise(field, joined)));
            let own = matcher.relocalise(field, latest);
            let together =
                together.map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)));
            (own, together)
        });
        if let Some(scan) = self.scans.back_mut() {
            scan.places = own.places.iter().map(|p| p.alignment.pose).collect();
        }
        let (found, walks) = self.combine(matcher, field, together);
        self.walks = walks;
        self.found = self.scans.back().map(|latest| {
            let kept = found.places.iter().take(matcher.params.candidates);
            (latest.id, kept.map(|p| p.alignment.pose).collect())
        });
        found
    }

    pub fn relocalise(&self, matcher: &GlobalMatcher, field: &DistanceField) -> Relocalisation {
        let together = (self.scans.len() > 1).then(|| matcher.relocalise(field, &self.joined()));
        self.combine(matcher, field, together).0
    }

    /// The window's places from the joined window's search (`together`, for two scans or
    /// more) and the places each scan carries, with their walks back through the window.
    fn combine(
        &self,
        matcher: &GlobalMatcher,
        field: &DistanceField,
        together: Option<Relocalisation>,
    ) -> (Relocalisation, Vec<Walk>) {
        let Some(latest) = self.scans.back() else {
            let nothing = Relocalisation {
                places: Vec::new(),
                confidence: 0.0,
                evaluated: 0,
                refined: 0,
            };
            return (nothing, Vec::new());
        };
        // Starts that ICP brought to the same pose are scored once.
        let same = |a: &Pose2, b: &Pose2| {
            (a.x_m - b.x_m).hypot(a.y_m - b.y_m) < 0.1
                && wrap(a.yaw_rad - b.yaw_rad).abs() < 2f64.to_radians()
        };
        let tempering = matcher.params.tempering / (self.scans.len() as f64).sqrt();
        let mut starts: Vec<Alignment> = Vec::new();
        let mut add = |a: Alignment| {
            if starts.iter().all(|r| !same(&r.pose, &a.pose)) {
                starts.push(a);
            }
        };
        let mut evaluated = 0;
        // Refined on the joined scans: the latest alone may slide along a corridor.
        if let Some(found) = together {
            evaluated = found.evaluated;
            for place in found.places {
                add(place.alignment);
            }
        }
        // The last few scans' own places, and the last search's, carried to the latest scan.
        // Those of the scans before were carried to that search, and are among its places
        // where they fitted the window then.
        let last_found = self.found.as_ref().and_then(|(id, places)| {
            let scan = self.scans.iter().find(|s| s.id == *id)?;
            Some((scan, places.as_slice()))
        });
        let carried: Vec<Pose2> = self
            .scans
            .iter()
            .rev()
            .take(CARRIED_SCANS)
            .map(|scan| (scan, scan.places.as_slice()))
            .chain(last_found)
            .flat_map(|(scan, places)| {
                let carried = scan.frame.between(&latest.frame);
                places.iter().map(move |place| place.compose(&carried))
            })
            .collect();
        let icp = matcher.icp();
        for a in map_in_parallel(&carried, |start| {
            align_multi_start(field, &latest.points, *start, &icp)
        }) {
            add(a);
        }
        let first = self.scans.front().map_or(0, |s| s.id);
        // Only the poses of a walk's steps count, scored on the points its likelihood casts.
        // A Willow relocalisation took 10-15 % less time (up to 35 % while this machine ran
        // slow) with every place the same; the office's 30 % less (docs/BENCHMARKS.md,
        // thirty-seventh session).
        let walk_icp = IcpParams {
            most_points: WALK_POINTS,
            ..icp
        };
        let walks = map_in_parallel(&starts, |a| {
            let mut steps = vec![Step {
                id: latest.id,
                pose: a.pose,
                log_likelihood: log_likelihood(field, &latest.points, a.pose),
                link: 0.0,
            }];
            let mut pose = a.pose;
            let mut refined = 0;
            for pair in (0..self.scans.len() - 1).rev() {
                let (earlier, later) = (&self.scans[pair], &self.scans[pair + 1]);
                if let Some(rest) = self.walks.iter().find_map(|w| w.after(later.id, &pose)) {
                    steps.extend(rest.iter().filter(|s| s.id >= first));
                    break;
                }
                let back = later.frame.between(&earlier.frame);
                let from = pose.compose(&back);
                // A matched link is off by a fraction of a degree (see [`Links`]); the
                // turned starts are for odometry's degrees. Where the scan leaves a direction
                // open (along a corridor), the link holds it: refined freely, each scan of a
                // corridor slid up to 1.8 m from where its link put it, and a window's sum
                // no longer said whether its places fitted the scans together. A matched
                // link is itself a fit of the scans, and is not held to (see
                // [`GlobalParams::link_floor`]).
                //
                // Summed over a walk, with the scans' likelihoods, the links' log-densities
                // score a place as a pose graph of the window would: a place whose walk fits
                // each scan only by bending its links away from where the robot drove is not
                // as likely as the scans alone say.
                let link = Prior {
                    pose: from,
                    sigma: matcher.params.link_sigma(back),
                };
                let b = if later.matched {
                    align(field, &earlier.points, from, &walk_icp)
                } else {
                    align_turned(
                        field,
                        &earlier.points,
                        from,
                        &[0.0, 4.0, -4.0],
                        Some(&link),
                        &walk_icp,
                    )
                };
                steps.push(Step {
                    id: earlier.id,
                    pose: b.pose,
                    log_likelihood: log_likelihood(field, &earlier.points, b.pose),
                    link: link.log_density(b.pose),
                });
                pose = b.pose;
                refined += 1;
            }
            Walk { steps, refined }
        });
        let places = starts
            .iter()
            .zip(&walks)
            .map(|(a, w)| {
                // The scans' evidence is tempered (they are not independent); each link is
                // one measurement of the motion, and is not.
                let (scans, links) = w.log_likelihood();
                (*a, scans + links / tempering)
            })
            .collect();
        let found = Relocalisation {
            refined: walks.iter().map(|w| w.refined).sum(),
            ..rank(matcher.merge_near(places), tempering, evaluated)
        };
        (found, walks)
    }
}

/// `f` over `items`, in order, on as many threads as the machine has cores: the ICP runs of
/// a window's places are independent of each other.
fn map_in_parallel<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let chunk = items.len().div_ceil(threads).max(1);
    std::thread::scope(|scope| {
        let f = &f;
        let mut chunks = items.chunks(chunk);
        let first = chunks.next().unwrap_or_default();
        let others: Vec<_> = chunks
            .map(|c| scope.spawn(move || c.iter().map(f).collect::<Vec<R>>()))
            .collect();
        let mut out: Vec<R> = first.iter().map(f).collect();
        for other in others {
            out.extend(
                other
                    .join()
                    .unwrap_or_else(|e| std::panic::resume_unwind(e)),
            );
        }
        out
    })
}

/// Places ranked by log-likelihood, with posteriors from the tempered likelihoods and the
/// confidence they give.
fn rank(mut places: Vec<(Alignment, f64)>, tempering: f64, evaluated: usize) -> Relocalisation {
    places.sort_by(|a, b| b.1.total_cmp(&a.1));
    let top = places.first().map_or(0.0, |(_, l)| *l);
    let weights: Vec<f64> = places
        .iter()
        .map(|(_, l)| (tempering * (l - top)).exp())
        .collect();
    let total: f64 = weights.iter().sum();
    let places: Vec<Place> = places
        .into_iter()
        .zip(weights)
        .map(|((alignment, log_likelihood), w)| Place {
            alignment,
            log_likelihood,
            posterior: w / total,
        })
        .collect();
    let confidence = places
        .first()
        .map_or(0.0, |p| p.posterior * p.alignment.score);
    Relocalisation {
        places,
        confidence,
        evaluated,
        refined: 0,
    }
}

/// Scan points between [`GlobalMatcher::score_quad`]'s tests of whether its windows can still
/// beat the bar.
const QUAD_CHUNK: usize = 16;

/// The state of one branch-and-bound search.
struct Search<'a> {
    matcher: &'a GlobalMatcher,
    offsets: &'a [Vec<isize>],
    headings: usize,
    /// Scores at or under this cannot be kept.
    floor: u32,
    /// The best distinct leaves so far, best first.
    kept: Vec<Candidate>,
    evaluated: usize,
}

impl Search<'_> {
    /// What a window must beat: the worst kept leaf once the list is full.
    fn bar(&self) -> u32 {
        if self.kept.len() >= self.matcher.params.candidates {
            self.kept.last().map_or(self.floor, |c| c.score)
        } else {
            self.floor
        }
    }

    fn branch(&mut self, level: usize, candidates: &[Candidate]) {
        for c in candidates {
            if c.score <= self.bar() {
                break; // sorted: nothing after this can do better
            }
            if level == 0 {
                self.keep(*c);
                continue;
            }
            let half = 1i32 << (level - 1);
            let m = self.matcher;
            let bar = self.bar();
            let scores = m.score_quad(level - 1, &self.offsets[c.heading], (c.i, c.j), half, bar);
            // The four children, on the stack (a search splits hundreds of thousands of
            // windows), best first.
            let mut children = [*c; 4];
            let mut count = 0;
            for ((di, dj), score) in [(0, 0), (half, 0), (0, half), (half, half)]
                .into_iter()
                .zip(scores)
            {
                let (i, j) = (c.i + di, c.j + dj);
                if i < m.width && j < m.height && m.may_stand(level - 1, i, j) {
                    children[count] = Candidate { i, j, score, ..*c };
                    count += 1;
                }
            }
            let children = &mut children[..count];
            self.evaluated += children.len();
            children.sort_unstable_by_key(|c| std::cmp::Reverse(c.score));
            self.branch(level - 1, children);
        }
    }

    /// Adds a leaf: it replaces the kept candidates of the same place if it beats them all, and
    /// is dropped if one of them beats it.
    fn keep(&mut self, leaf: Candidate) {
        let m = self.matcher;
        let pose = m.pose_of(&leaf, self.headings);
        let same: Vec<usize> = (0..self.kept.len())
            .filter(|&k| !m.distinct(&m.pose_of(&self.kept[k], self.headings), &pose))
            .collect();
        if same.iter().any(|&k| self.kept[k].score >= leaf.score) {
            return;
        }
        for k in same.into_iter().rev() {
            self.kept.remove(k);
        }
        let at = self.kept.partition_point(|c| c.score >= leaf.score);
        self.kept.insert(at, leaf);
        self.kept.truncate(m.params.candidates);
    }
}

/// A relocalisation is taken only once a later one agrees with it: the place found, carried
/// by odometry to the later scan, within `distance_m` and `angle_deg` of the place found
/// there. One window's confident answer can still be wrong where the next one's is not (the
/// right corridor, slid half a metre along it by the newest scan); two in a row that agree
/// rarely are.
#[derive(Debug, Clone)]
pub struct Confirmation {
    pub distance_m: f64,
    pub angle_deg: f64,
    /// The last confident place and the odometry at its scan.
    pending: Option<(Pose2, Pose2)>,
}

impl Confirmation {
    pub fn new(distance_m: f64, angle_deg: f64) -> Self {
        Self {
            distance_m,
            angle_deg,
            pending: None,
        }
    }

    /// Offers a confident place found for the scan taken at `odometry`; true when the previous
    /// confident place agrees with it (it is then forgotten: the next fix needs two again).
    pub fn offer(&mut self, place: Pose2, odometry: Pose2) -> bool {
        let agrees = self.pending.is_some_and(|(before, at)| {
            let carried = before.compose(&at.between(&odometry));
            (carried.x_m - place.x_m).hypot(carried.y_m - place.y_m) <= self.distance_m
                && wrap(carried.yaw_rad - place.yaw_rad).abs() <= self.angle_deg.to_radians()
        });
        self.pending = (!agrees).then_some((place, odometry));
        agrees
    }

    /// Forgets the pending place: the window gave no confident one, or was cleared.
    pub fn reset(&mut self) {
        self.pending = None;
    }
}

#[cfg(test)]
mod tests {
    use lidarfleet_formats::rosmap::{Cell, OccupancyMap};

    use super::*;
    use crate::icp::inliers;
    use crate::icp::tests::scan;

    fn map_with(width_m: f64, height_m: f64, walls: &[(f64, f64, f64, f64)]) -> OccupancyMap {
        let r = 0.05;
        let mut map = OccupancyMap::new_free(
            (width_m / r).round() as usize,
            (height_m / r).round() as usize,
            r,
            0.0,
            0.0,
        );
        for &(x0, y0, x1, y1) in walls {
            map.fill_rect(x0, y0, x1, y1, Cell::Occupied);
        }
        map
    }

    fn boundary(w: f64, h: f64) -> Vec<(f64, f64, f64, f64)> {
        vec![
            (0.0, 0.0, w, 0.1),
            (0.0, h - 0.1, w, h),
            (0.0, 0.0, 0.1, h),
            (w - 0.1, 0.0, w, h),
        ]
    }

    /// An office: rooms off a corridor, a pillar, doors at different places.
    fn office() -> OccupancyMap {
        let mut walls = boundary(24.0, 16.0);
        walls.extend([
            (0.0, 7.0, 5.0, 7.1),
            (6.2, 7.0, 14.0, 7.1),
            (15.0, 7.0, 24.0, 7.1),
            (0.0, 9.0, 9.0, 9.1),
            (10.5, 9.0, 24.0, 9.1),
            (8.0, 0.0, 8.1, 7.0),
            (16.0, 0.0, 16.1, 4.0),
            (16.0, 5.2, 16.1, 7.0),
            (12.0, 9.0, 12.1, 16.0),
            (3.0, 2.5, 3.6, 3.1),
            (19.0, 12.0, 21.0, 12.4),
            (5.0, 12.0, 5.1, 14.5),
        ]);
        map_with(24.0, 16.0, &walls)
    }

    fn relocalise(map: &OccupancyMap, truth: Pose2) -> (Relocalisation, f64, f64) {
        let field = DistanceField::new(map, 1.0);
        let matcher = GlobalMatcher::new(map, &field, GlobalParams::default());
        let points = scan(map, truth, 0.01, 7);
        let found = matcher.relocalise(&field, &points);
        let best = found.best().expect("a place").pose;
        let e_m = (best.x_m - truth.x_m).hypot(best.y_m - truth.y_m);
        let e_deg = wrap(best.yaw_rad - truth.yaw_rad).abs().to_degrees();
        (found, e_m, e_deg)
    }

    #[test]
    fn a_scan_is_found_anywhere_in_an_office_with_confidence() {
        let map = office();
        for truth in [
            (2.0, 4.0, 30.0),
            (14.0, 12.0, -170.0),
            (20.0, 3.0, 95.0),
            (7.0, 13.0, -60.0),
            (18.0, 14.0, 0.0),
        ] {
            let truth = Pose2 {
                x_m: truth.0,
                y_m: truth.1,
                yaw_rad: f64::to_radians(truth.2),
            };
            let (found, e_m, e_deg) = relocalise(&map, truth);
            assert!(e_m < 0.05 && e_deg < 0.5, "{truth:?}: {found:?}");
            assert!(found.confidence > 0.7, "{truth:?}: {found:?}");
        }
    }

    #[test]
    fn a_robot_in_a_room_the_map_saw_only_through_its_door_is_found() {
        // The office's south-west room as a map made from a log that only looked in at its door:
        // it holds the room's walls and pillar, but its floor only within 1.5 m of the door.
        let mut map = office();
        map.fill_rect(0.1, 0.1, 7.9, 5.5, Cell::Unknown);
        map.fill_rect(3.0, 2.5, 3.6, 3.1, Cell::Occupied);
        let truth = Pose2 {
            x_m: 2.0,
            y_m: 4.0,
            yaw_rad: 0.3,
        };
        let (found, e_m, e_deg) = relocalise(&map, truth);
        assert!(e_m < 0.05 && e_deg < 0.5, "{found:?}");
        // Searching only the floor the map saw free, the place is not found.
        let field = DistanceField::new(&map, 1.0);
        let free_only = GlobalParams {
            unknown_reach_m: 0.0,
            ..GlobalParams::default()
        };
        let found = GlobalMatcher::new(&map, &field, free_only)
            .relocalise(&field, &scan(&map, truth, 0.01, 7));
        let best = found.best().expect("a place").pose;
        assert!(
            (best.x_m - truth.x_m).hypot(best.y_m - truth.y_m) > 0.3,
            "{found:?}"
        );
    }

    #[test]
    fn a_window_of_scans_places_the_robot_where_one_scan_cannot() {
        // A 60 m corridor with a doorway near one end; the robot drives 16 m from the doorway
        // and is then somewhere in its featureless middle.
        let mut walls = boundary(60.0, 2.4);
        walls.retain(|w| w.1 > 0.0); // the lower wall is drawn in two parts around the door
        walls.extend([
            (0.0, 0.0, 4.5, 0.1),
            (5.5, 0.0, 60.0, 0.1),
            (4.5, -2.0, 4.6, 0.0),
        ]);
        let map = map_with(60.0, 2.4, &walls);
        let map = {
            // Room below the doorway: grow the map downwards by 2 m.
            let mut grown = OccupancyMap::new_free(map.width, map.height + 40, 0.05, 0.0, -2.0);
            for row in 0..map.height {
                for column in 0..map.width {
                    grown.set(column, row + 40, map.get(column, row));
                }
            }
            grown.fill_rect(0.0, -2.0, 60.0, -1.9, Cell::Occupied);
            grown.fill_rect(0.0, -2.0, 0.1, 0.0, Cell::Occupied);
            grown.fill_rect(4.5, -2.0, 4.6, 0.0, Cell::Occupied);
            grown.fill_rect(5.5, -2.0, 60.0, 0.0, Cell::Occupied);
            grown
        };
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let mut window = ScanWindow::new(9);
        // The same scans, the last pushed with both searches on two threads.
        let mut threaded = ScanWindow::new(9);
        let mut threaded_found = None;
        let mut odometry = Pose2::IDENTITY;
        let mut last = None;
        for step in 0u32..9 {
            let truth = Pose2 {
                x_m: 4.0 + 2.0 * f64::from(step),
                y_m: 1.2,
                yaw_rad: 0.05,
            };
            if let Some(previous) = last {
                // Odometry that errs by 3 cm and 1 deg per 2 m.
                let step_true: Pose2 = Pose2::between(&previous, &truth);
                let step_measured = Pose2 {
                    x_m: step_true.x_m + 0.03,
                    yaw_rad: step_true.yaw_rad + 1f64.to_radians(),
                    ..step_true
                };
                odometry = odometry.compose(&step_measured);
            }
            last = Some(truth);
            let points = scan(&map, truth, 0.01, u64::from(step));
            window.push(&matcher, &field, odometry, points.clone());
            if step < 8 {
                threaded.push(&matcher, &field, odometry, points);
            } else {
                threaded_found =
                    Some(threaded.push_and_relocalise(&matcher, &field, odometry, points));
            }
        }
        let truth = last.unwrap();
        let alone = matcher.relocalise(&field, &scan(&map, truth, 0.01, 8));
        assert!(alone.confidence < 0.55, "one scan: {alone:?}");
        let found = window.relocalise(&matcher, &field);
        let best = found.best().unwrap().pose;
        // Along the corridor the position is only as good as the odometry since the doorway
        // (3 cm per 2 m here); across it, as good as the scan.
        assert!((best.x_m - truth.x_m).abs() < 0.3, "{found:?}");
        assert!((best.y_m - truth.y_m).abs() < 0.02, "{found:?}");
        assert!(found.confidence > 0.7, "{found:?}");
        let threaded = threaded_found.unwrap();
        assert_eq!(threaded.confidence, found.confidence);
        assert_eq!(threaded.best().unwrap().pose, best);
    }

    /// `steps` poses 1.5 m apart along the office corridor, weaving 0.1 rad, each with odometry
    /// that turns `turn_error_deg` too far at every step.
    fn corridor_drive(steps: u32, turn_error_deg: f64) -> Vec<(Pose2, Pose2)> {
        let mut odometry = Pose2::IDENTITY;
        let mut drive: Vec<(Pose2, Pose2)> = Vec::new();
        for step in 0..steps {
            let truth = Pose2 {
                x_m: 2.0 + 1.5 * f64::from(step),
                y_m: 8.0,
                yaw_rad: 0.1 * f64::from(step % 2),
            };
            if let Some((previous, _)) = drive.last() {
                let moved: Pose2 = Pose2::between(previous, &truth);
                odometry = odometry.compose(&Pose2 {
                    yaw_rad: moved.yaw_rad + turn_error_deg.to_radians(),
                    ..moved
                });
            }
            drive.push((truth, odometry));
        }
        drive
    }

    /// Each search takes the rest of a walk from the last search's where it meets one; what
    /// it finds is what walking every place through the whole window finds, also once the
    /// window is full and drops its earliest scans.
    #[test]
    fn a_search_that_goes_on_as_the_last_did_finds_what_walking_the_whole_window_finds() {
        let map = office();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let mut window = ScanWindow::new(8);
        for (step, (truth, odometry)) in (0u64..).zip(corridor_drive(10, 1.0)) {
            let points = scan(&map, truth, 0.01, step);
            let found = window.push_and_relocalise(&matcher, &field, odometry, points);
            let mut afresh = window.clone();
            afresh.walks.clear();
            let together = (afresh.len() > 1).then(|| matcher.relocalise(&field, &afresh.joined()));
            let (whole, walked) = afresh.combine(&matcher, &field, together);
            assert!(!window.walks.is_empty());
            let (a, b) = (found.best().unwrap(), whole.best().unwrap());
            assert!(
                (a.pose.x_m - b.pose.x_m).hypot(a.pose.y_m - b.pose.y_m) < 1e-3
                    && wrap(a.pose.yaw_rad - b.pose.yaw_rad).abs() < 1e-3,
                "scan {step}: {a:?} against {b:?}"
            );
            let (la, lb) = (
                found.places[0].log_likelihood,
                whole.places[0].log_likelihood,
            );
            assert!(
                (la - lb).abs() <= 1e-3 * lb.abs(),
                "scan {step}: {la} against {lb}"
            );
            assert!(
                (found.confidence - whole.confidence).abs() < 0.01,
                "scan {step}: {} against {}",
                found.confidence,
                whole.confidence
            );
            assert!(window.walks.iter().all(|w| w.steps.len() == window.len()));
            // A walk meets the last search's from the scan before the last on: its starts
            // there were fitted to other points. Walked anew, each place is refined at every
            // earlier scan.
            let refined: usize = window.walks.iter().map(|w| w.refined).sum();
            let anew: usize = walked.iter().map(|w| w.refined).sum();
            if step as usize + 1 >= window.capacity {
                assert!(2 * refined <= anew, "scan {step}: {refined} against {anew}");
            }
        }
    }

    /// A corridor closed at its west end, and a window of short-range scans driving east from
    /// it: only the first scan sees the end wall. The latest scan fits anywhere along the
    /// corridor; a place slid 0.45 m east of the truth is refined at each scan as freely, until
    /// the first pulls it onto the end wall. Each scan then fits as well as the truth's walk
    /// does, and only the link into the first, bent 0.45 m, tells them apart.
    #[test]
    fn a_place_that_fits_the_window_only_by_bending_a_link_is_not_as_likely() {
        let map = map_with(
            12.0,
            4.0,
            &[
                (0.0, 0.9, 12.0, 1.0),
                (0.0, 3.0, 12.0, 3.1),
                (0.0, 0.9, 0.1, 3.1),
            ],
        );
        let field = DistanceField::new(&map, 1.0);
        let near = |points: Vec<[f64; 2]>| -> Vec<[f64; 2]> {
            points
                .into_iter()
                .filter(|p| p[0].hypot(p[1]) < 2.5)
                .collect()
        };
        let at = |x_m: f64| Pose2 {
            x_m,
            y_m: 2.0,
            yaw_rad: 0.0,
        };
        let drive = [1.3, 2.9, 3.9, 4.9, 5.9, 6.9];
        let latest = at(6.9);
        let slid = at(7.35);
        let found = |params: GlobalParams| {
            let matcher = GlobalMatcher::new(&map, &field, params);
            let mut window = ScanWindow::new(drive.len());
            for (seed, x) in (0u64..).zip(drive) {
                let places = if x == latest.x_m {
                    vec![latest, slid]
                } else {
                    Vec::new()
                };
                window.append(at(x), near(scan(&map, at(x), 0.01, seed)), places);
            }
            window.combine(&matcher, &field, None).0
        };
        let distinct = GlobalParams {
            distinct_m: 0.3,
            ..GlobalParams::default()
        };
        let held = found(distinct.clone());
        let best = held.best().unwrap().pose;
        assert!((best.x_m - latest.x_m).abs() < 0.05, "{held:?}");
        assert!(held.confidence > 0.85, "{held:?}");
        // Links that may bend as far as they like: both walks fit, neither is likely.
        let free = found(GlobalParams {
            link_floor: [1e3, 1e3, 1e3],
            ..distinct
        });
        assert_eq!(free.places.len(), 2, "{free:?}");
        assert!(free.confidence < 0.6, "{free:?}");
    }

    /// Odometry that turns 3 deg too far at every 1.5 m bends a window's scans 15 deg out of
    /// shape over six of them; matched each to the one before, they keep the building's shape.
    #[test]
    fn a_window_linked_by_matching_keeps_its_shape_where_odometry_errs_by_degrees() {
        let map = office();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let mut windows = [Links::Odometry, Links::Matched].map(|l| ScanWindow::with_links(6, l));
        let drive = corridor_drive(6, 3.0);
        let last = drive.last().map(|(truth, _)| *truth);
        for (step, (truth, odometry)) in (0u64..).zip(drive) {
            let points = scan(&map, truth, 0.01, step);
            for window in &mut windows {
                window.push(&matcher, &field, odometry, points.clone());
            }
        }
        let truth = last.unwrap();
        // The joined scans at the latest one's true pose: the share of them on the map's walls.
        let on_walls = windows.each_ref().map(|w| {
            let joined = w.joined();
            inliers(&field, &joined, truth, 0.05) as f64 / joined.len() as f64
        });
        println!("on the walls, by odometry and matched: {on_walls:?}");
        assert!(on_walls[0] < 0.7, "by odometry: {on_walls:?}");
        assert!(on_walls[1] > 0.95, "matched: {on_walls:?}");
        assert!(windows[1].scans.iter().skip(1).all(|s| s.matched));
    }

    #[test]
    fn a_window_turned_on_the_spot_has_driven_nothing() {
        let (map, field) = (office(), DistanceField::new(&office(), 1.0));
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let mut window = ScanWindow::new(4);
        for k in 0..4 {
            let at = Pose2 {
                x_m: 1.0,
                y_m: 2.0,
                yaw_rad: f64::from(k) * 15f64.to_radians(),
            };
            window.push(&matcher, &field, at, vec![[1.0, 0.0]; 3]);
        }
        assert_eq!(window.driven_m(), 0.0);
        window.push(
            &matcher,
            &field,
            Pose2 {
                x_m: 4.0,
                y_m: 6.0,
                yaw_rad: 0.0,
            },
            Vec::new(),
        );
        assert!((window.driven_m() - 5.0).abs() < 1e-12);
    }

    #[test]
    fn a_relocalisation_is_confirmed_only_by_a_later_one_that_agrees() {
        let pose = |x_m: f64, y_m: f64, yaw_deg: f64| Pose2 {
            x_m,
            y_m,
            yaw_rad: yaw_deg.to_radians(),
        };
        let mut confirm = Confirmation::new(0.3, 5.0);
        // Odometry's frame is turned 90 deg from the map's: 1 m forward is +y in odometry.
        assert!(!confirm.offer(pose(10.0, 5.0, 0.0), pose(0.0, 0.0, 90.0)));
        // 1 m further on: the map place moved 1 m along +x.
        assert!(confirm.offer(pose(11.05, 5.0, 1.0), pose(0.0, 1.0, 90.0)));
        // Used up: the next needs a new pair.
        assert!(!confirm.offer(pose(12.0, 5.0, 0.0), pose(0.0, 2.0, 90.0)));
        // Slid 0.5 m along the corridor: no.
        assert!(!confirm.offer(pose(13.5, 5.0, 0.0), pose(0.0, 3.0, 90.0)));
        // But it is kept as the new candidate, which the next one confirms.
        assert!(confirm.offer(pose(14.5, 5.0, 0.0), pose(0.0, 4.0, 90.0)));
        confirm.offer(pose(20.0, 5.0, 0.0), pose(0.0, 5.0, 90.0));
        confirm.reset();
        assert!(!confirm.offer(pose(21.0, 5.0, 0.0), pose(0.0, 6.0, 90.0)));
    }

    #[test]
    fn four_windows_scored_against_a_bar_are_scored_in_full_or_bounded_under_it() {
        let map = office();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let (i, j, level, half) = (20, 15, 2, 4);
        // A scan's points' cells from the window's, as the search steps them.
        let offsets: Vec<isize> = (0..100)
            .map(|k| {
                let (di, dj) = ((k * 7) % 41 - 20, (k * 13) % 31 - 15);
                dj * matcher.stride as isize + di
            })
            .collect();
        let full = matcher.score_quad(level, &offsets, (i, j), half, 0);
        let by_hand: [u32; 4] = std::array::from_fn(|w| {
            let (di, dj) = [(0, 0), (half, 0), (0, half), (half, half)][w];
            matcher.score(level, &offsets, i + di, j + dj)
        });
        assert_eq!(full, by_hand);
        // Against a bar over the best of them the pass may stop early; whatever it returns
        // bounds the sums from above and does not beat the bar.
        let bar = full.iter().max().copied().unwrap_or(0) + 1;
        let bounded = matcher.score_quad(level, &offsets, (i, j), half, bar);
        for (b, f) in bounded.iter().zip(full) {
            assert!(
                *b >= f && *b <= bar,
                "{bounded:?} against {full:?}, bar {bar}"
            );
        }
        // Against a bar only a perfect match beats it stops at once, the first points
        // falling short by more than the rest could make up.
        let bar = 255 * offsets.len() as u32 - 1;
        let bounded = matcher.score_quad(level, &offsets, (i, j), half, bar);
        assert!(
            bounded.iter().zip(full).all(|(b, f)| *b > f && *b <= bar),
            "{bounded:?}"
        );
        // Against a bar under one of them, it scores all four in full.
        let bar = full.iter().max().copied().unwrap_or(0) - 1;
        assert_eq!(matcher.score_quad(level, &offsets, (i, j), half, bar), full);
    }

    #[test]
    fn a_long_featureless_corridor_gives_low_confidence() {
        // 40 x 2.4 m: every place along it looks the same to a 12 m scan.
        let map = map_with(40.0, 2.4, &boundary(40.0, 2.4));
        let truth = Pose2 {
            x_m: 20.0,
            y_m: 1.2,
            yaw_rad: 0.3,
        };
        let (found, _, _) = relocalise(&map, truth);
        assert!(found.runner_up().is_some(), "{found:?}");
        assert!(found.confidence < 0.55, "{found:?}");
    }

    #[test]
    fn a_room_that_looks_the_same_turned_round_gives_low_confidence() {
        // Two pillars placed point-symmetrically: the pose and its half-turn fit equally well.
        let mut walls = boundary(10.0, 6.0);
        walls.extend([(2.0, 1.5, 2.6, 2.1), (7.4, 3.9, 8.0, 4.5)]);
        let map = map_with(10.0, 6.0, &walls);
        let truth = Pose2 {
            x_m: 3.5,
            y_m: 3.5,
            yaw_rad: 0.2,
        };
        let (found, _, _) = relocalise(&map, truth);
        assert!(found.confidence < 0.55, "{found:?}");
    }

    #[test]
    fn a_scan_of_somewhere_else_is_not_placed_with_confidence() {
        let map = office();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        // A round room of radius 3 m: nothing in the office looks like it.
        let points: Vec<[f64; 2]> = (0..360)
            .map(|k| {
                let a = f64::from(k).to_radians();
                [3.0 * a.cos(), 3.0 * a.sin()]
            })
            .collect();
        let found = matcher.relocalise(&field, &points);
        assert!(found.confidence < 0.4, "{found:?}");
    }

    #[test]
    fn returns_where_the_map_never_looked_weigh_less_against_a_place_than_returns_on_its_free_floor(
    ) {
        // A 10 x 8 m room; the robot at its middle sees the west wall and, 1.5 m to its east,
        // something the map does not hold: on floor the map saw free, or in its unknown east half.
        let seen = map_with(10.0, 8.0, &boundary(10.0, 8.0));
        let mut unseen = seen.clone();
        unseen.fill_rect(6.0, 0.1, 9.9, 7.9, Cell::Unknown);
        let pose = Pose2 {
            x_m: 5.0,
            y_m: 4.0,
            yaw_rad: 0.0,
        };
        let west: Vec<[f64; 2]> = (-10..=10).map(|k| [-4.9, 0.1 * f64::from(k)]).collect();
        let east: Vec<[f64; 2]> = (-10..=10).map(|k| [1.5, 0.1 * f64::from(k)]).collect();
        let points = [west.clone(), east].concat();
        let at = |map: &OccupancyMap, points: &[[f64; 2]]| {
            log_likelihood(&DistanceField::new(map, 1.0), points, pose)
        };
        let (on_free, on_unknown) = (at(&seen, &points), at(&unseen, &points));
        assert!(on_unknown > on_free + 21.0 * 2.0, "{on_unknown} {on_free}");
        // The wall's returns count the same in both.
        assert!((at(&seen, &west) - at(&unseen, &west)).abs() < 1e-9);
    }
}
