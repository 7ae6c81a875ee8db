//! What the `localise` service does with each scan, without its I/O: track near odometry's
//! prediction; when lost (or never told where it is), search the whole map with a window of
//! scans spaced by driving, and resume tracking once two confident windows agree and the
//! scans after them match from the place they agree on.
//!
//! The service feeds it scans from the bus; `lidarfleet eval localise --track` feeds it a
//! recorded log, so the service's behaviour is what the real data measures.

use lidarfleet_proto::localisation::{LocaliserStatus, Pose2};

use crate::field::DistanceField;
use crate::global::{Confirmation, GlobalMatcher, Links, Relocalisation, ScanWindow};
use crate::tracking::{Tracker, TrackerParams, Unpinned};

/// The covariance given with a pose the localiser does not know.
pub const UNKNOWN_COVARIANCE: [f64; 9] = [1e6, 0.0, 0.0, 0.0, 1e6, 0.0, 0.0, 0.0, 1e3];

#[derive(Debug, Clone, PartialEq)]
pub struct LocaliserParams {
    pub tracker: TrackerParams,
    /// Most scans searched for together when relocalising: the window grows to this many
    /// while no fix is taken, the earliest dropped after.
    pub relocalise_window: usize,
    /// Fewest scans in the window for a fix (one scan of a corridor fits too many places).
    ///
    /// A window that goes on growing past it may tell more places apart. For a level scanner
    /// with matched links it does: on the Intel log 92.3 % of the scans are found with 20
    /// scans against 84.6 % with 6, and 20 scans a metre apart are 19 m of driving, too far to
    /// wait before any fix. Since a window's walk is held to its links, it does for the
    /// push-broom in the simulated office corridor too (62 of 63 windows of 20 right and no
    /// wrong fix, against 47 of 105 windows of 6). But driven through this localiser's own
    /// tracking and relocalisation on the Intel log, a window growing to 20 took 2 wrong fixes
    /// of 3, against none of 2 with 6 (taken at once; with [`Self::trial_scans`], none with
    /// either), and in the Willow map a search of 20 scans takes twice as long (1.1 s against
    /// 0.57 s). So both are 6 unless told (docs/BENCHMARKS.md, "Thirty-third session" and
    /// "Thirty-fourth session").
    pub relocalise_min_scans: usize,
    /// How the window's scans are placed relative to one another.
    pub relocalise_links: Links,
    /// Driving between two scans of the window (or a turn of
    /// [`crate::global::SPACING_TURN_DEG`]).
    pub relocalise_spacing_m: f64,
    /// A fix needs the window to span at least this much driving: scans taken while turning
    /// on the spot see the same few metres around one place.
    pub relocalise_min_driven_m: f64,
    /// Least confidence of a relocalisation for tracking to resume from it.
    pub min_confidence: f64,
    /// A confident relocalisation is taken once the next confident one agrees with it (carried
    /// by odometry) within this distance (m) and angle (deg).
    pub confirm_m: f64,
    pub confirm_deg: f64,
    /// A confirmed fix is published as tracking only once the tracker has accepted this many
    /// scans in a row from it (0: at once). Until then the status stays `Relocalising`; a scan
    /// it does not accept drops the fix, and the search starts again.
    ///
    /// Two windows that agree share all their scans but one, so a place that fits those scans
    /// well but is not where the robot is can confirm itself. The scans after it are new
    /// evidence. On the Intel log with matched links (`eval localise --track --links
    /// matched`), a 6-scan window was confidently placed 1.9 m and 88 deg from the truth, in a
    /// room the map holds poorly; the tracker accepted the first scan after it with a score
    /// of 0.62, as poor, and none after that, and the wrong pose had been published as
    /// tracking for 2 scans. After the right fixes the tracker accepted every scan.
    pub trial_scans: u32,
}

impl Default for LocaliserParams {
    fn default() -> Self {
        Self {
            tracker: TrackerParams::default(),
            relocalise_window: 6,
            relocalise_min_scans: 6,
            relocalise_links: Links::Odometry,
            relocalise_spacing_m: 1.0,
            relocalise_min_driven_m: 3.0,
            min_confidence: 0.6,
            confirm_m: 0.3,
            confirm_deg: 5.0,
            trial_scans: 2,
        }
    }
}

/// Where the localiser starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Start {
    /// Nowhere: the whole map is searched.
    Unknown,
    /// At a pose known to within `sigma` (x and y in metres, yaw in radians; all zero: exactly).
    At { pose: Pose2, sigma: [f64; 3] },
}

/// What one scan did.
#[derive(Debug, Clone, PartialEq)]
pub struct Update {
    pub pose: Pose2,
    /// The match's score while tracking; the search's confidence while relocalising.
    pub quality: f64,
    pub covariance: [f64; 9],
    pub status: LocaliserStatus,
    /// The scan was not used: too few points, or a match that was not accepted.
    pub poor: bool,
    pub event: Option<Event>,
}

/// What changed with a scan, for the service's log and metrics.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// Poor scans in a row: relocalising from the next scan. `poor_scans` neither matched nor
    /// fitted the prediction, over `driven_m` of odometry (the one that reached its limit says
    /// why).
    Lost { poor_scans: u32, driven_m: f64 },
    /// The map was searched; no fix taken.
    Searched(Relocalisation),
    /// A fix has been on trial for [`LocaliserParams::trial_scans`] scans, all accepted:
    /// tracking resumes (the search that found it is given).
    Relocalised(Relocalisation),
    /// A fix on trial whose next scan the tracker did not accept from it: dropped, and the
    /// search starts again (the search that found it is given).
    Refused(Relocalisation),
    /// While tracking, odometry and the scans disagreed: the pose is not published as tracking
    /// until the scans pin it again (see [`Unpinned`]).
    Unpinned(Unpinned),
}

#[derive(Debug, Clone)]
enum Mode {
    Tracking(Box<Tracker>),
    Relocalising,
    /// A confirmed fix, tracked from, not yet published as tracking.
    Trial {
        tracker: Box<Tracker>,
        accepted: u32,
        found: Box<Relocalisation>,
    },
}

#[derive(Debug, Clone)]
pub struct Localiser {
    params: LocaliserParams,
    mode: Mode,
    window: ScanWindow,
    confirm: Confirmation,
    /// The last search's best pose and confidence, and odometry there.
    last_search: (Pose2, f64, Pose2),
    odometry_at_last_scan: Option<Pose2>,
}

impl Localiser {
    pub fn new(params: LocaliserParams, start: Start) -> Self {
        let mode = match start {
            Start::Unknown => Mode::Relocalising,
            Start::At { pose, sigma } if sigma.iter().all(|s| *s == 0.0) => {
                Mode::Tracking(Box::new(Tracker::new(params.tracker.clone(), pose)))
            }
            Start::At { pose, sigma } => Mode::Tracking(Box::new(Tracker::with_uncertainty(
                params.tracker.clone(),
                pose,
                sigma,
            ))),
        };
        Self {
            window: ScanWindow::with_links(params.relocalise_window, params.relocalise_links),
            confirm: Confirmation::new(params.confirm_m, params.confirm_deg),
            last_search: (Pose2::IDENTITY, 0.0, Pose2::IDENTITY),
            odometry_at_last_scan: None,
            mode,
            params,
        }
    }

    /// The odometry reading at the pose it starts from: the first scan is then predicted by
    /// odometry's motion since, as every later one is, not by how far the robot could have
    /// moved. (A localiser carried on from another, as `eval localise-sim --kidnap-every-m`
    /// does to a robot carried off while tracking.)
    pub fn with_odometry(mut self, odometry: Option<Pose2>) -> Self {
        self.odometry_at_last_scan = odometry;
        self
    }

    /// Starts again from `start` (where an operator says the robot is), as [`Self::new`]
    /// would: whatever it was doing (tracking, searching, a fix on trial) is dropped. The
    /// odometry reading at the last scan is kept, so the next scan is predicted by the motion
    /// since, as [`Self::with_odometry`] does.
    pub fn restart(&mut self, start: Start) {
        let odometry = self.odometry_at_last_scan;
        self.restart_at(start, odometry);
    }

    /// Starts again from `start` as it was when the robot's odometry read `odometry` (the
    /// reading at the stamp of an operator's pose): the next scan is predicted by the motion
    /// since that reading, not since the last scan, which may be seconds older (scans held
    /// through a gap in odometry). `None`: the reading is not known, and the next scan is
    /// matched from `start` itself, across its uncertainty.
    pub fn restart_at(&mut self, start: Start, odometry: Option<Pose2>) {
        *self = Self::new(self.params.clone(), start).with_odometry(odometry);
    }

    /// The next scan's odometry step spans a gap in the scans ([`Tracker::spans_gap`]).
    pub fn after_gap(&mut self) {
        match &mut self.mode {
            Mode::Tracking(tracker) | Mode::Trial { tracker, .. } => tracker.spans_gap(),
            Mode::Relocalising => {}
        }
    }

    pub fn is_relocalising(&self) -> bool {
        matches!(self.mode, Mode::Relocalising)
    }

    /// Whether a confirmed fix is on trial ([`LocaliserParams::trial_scans`]).
    pub fn is_on_trial(&self) -> bool {
        matches!(self.mode, Mode::Trial { .. })
    }

    /// Scans in the relocalisation window.
    pub fn window_len(&self) -> usize {
        self.window.len()
    }

    /// Takes the next scan (`points` in the robot frame, finite), with odometry at its stamp
    /// if there is any.
    pub fn update(
        &mut self,
        field: &DistanceField,
        matcher: &GlobalMatcher,
        points: Vec<[f64; 2]>,
        odometry: Option<Pose2>,
    ) -> Update {
        let step = self
            .odometry_at_last_scan
            .zip(odometry)
            .map(|(before, now)| before.between(&now));
        self.odometry_at_last_scan = odometry;
        match &mut self.mode {
            Mode::Tracking(tracker) => {
                let track = tracker.update(field, &points, step);
                let (poor_scans, driven_m) = tracker.unsupported();
                let lost = track.status == LocaliserStatus::Lost;
                if lost {
                    self.mode = Mode::Relocalising;
                    self.window.clear();
                    self.confirm.reset();
                }
                Update {
                    pose: track.pose,
                    quality: track.score,
                    covariance: track.covariance,
                    status: track.status,
                    poor: !track.accepted,
                    event: if lost {
                        Some(Event::Lost {
                            poor_scans,
                            driven_m,
                        })
                    } else {
                        track.unpinned.map(Event::Unpinned)
                    },
                }
            }
            Mode::Relocalising => self.relocalise(field, matcher, points, odometry),
            Mode::Trial { .. } => self.try_fix(field, &points, step),
        }
    }

    /// The next scan after a fix on trial, tracked from it.
    fn try_fix(
        &mut self,
        field: &DistanceField,
        points: &[[f64; 2]],
        step: Option<Pose2>,
    ) -> Update {
        let Mode::Trial {
            mut tracker,
            accepted,
            found,
        } = std::mem::replace(&mut self.mode, Mode::Relocalising)
        else {
            unreachable!("only called on trial");
        };
        let track = tracker.update(field, points, step);
        let confidence = found.confidence;
        let on_trial = |event| Update {
            pose: track.pose,
            quality: confidence,
            covariance: UNKNOWN_COVARIANCE,
            status: LocaliserStatus::Relocalising,
            poor: !track.accepted,
            event,
        };
        if !track.accepted {
            self.window.clear();
            self.confirm.reset();
            return on_trial(Some(Event::Refused(*found)));
        }
        let accepted = accepted + 1;
        if accepted < self.params.trial_scans {
            let update = on_trial(None);
            self.mode = Mode::Trial {
                tracker,
                accepted,
                found,
            };
            return update;
        }
        self.mode = Mode::Tracking(tracker);
        Update {
            pose: track.pose,
            quality: track.score,
            covariance: track.covariance,
            status: track.status,
            poor: false,
            event: Some(Event::Relocalised(*found)),
        }
    }

    fn relocalise(
        &mut self,
        field: &DistanceField,
        matcher: &GlobalMatcher,
        points: Vec<[f64; 2]>,
        odometry: Option<Pose2>,
    ) -> Update {
        // Without odometry the scans cannot be linked: each is searched for alone, and leaves
        // the window empty. Kept, a scan placed at no odometry would be linked to the next
        // scan's reading as if the robot had driven there from the odometry frame's origin:
        // a bogus link, and a window that had "driven" far enough for a fix.
        let Some(at) = odometry else {
            self.window.clear();
            self.confirm.reset();
            let update = self.relocalise_at(field, matcher, points, Pose2::IDENTITY);
            self.window.clear();
            return update;
        };
        self.relocalise_at(field, matcher, points, at)
    }

    /// [`Self::relocalise`] with the scan taken at odometry `at`.
    fn relocalise_at(
        &mut self,
        field: &DistanceField,
        matcher: &GlobalMatcher,
        points: Vec<[f64; 2]>,
        at: Pose2,
    ) -> Update {
        let p = &self.params;
        let unknown = |pose, quality, poor, event| Update {
            pose,
            quality,
            covariance: UNKNOWN_COVARIANCE,
            status: LocaliserStatus::Relocalising,
            poor,
            event,
        };
        if points.len() < p.tracker.min_points {
            return unknown(Pose2::IDENTITY, 0.0, true, None);
        }
        // The window's scans are spaced by driving: scans from one spot add nothing. Until the
        // robot has moved enough, the last search's guess, carried by odometry.
        if !self.window.is_spaced(at, p.relocalise_spacing_m) {
            let (pose, confidence, then) = self.last_search;
            return unknown(pose.compose(&then.between(&at)), confidence, false, None);
        }
        let found = self.window.push_and_relocalise(matcher, field, at, points);
        let Some(best) = found.best().copied() else {
            self.confirm.reset();
            self.last_search = (Pose2::IDENTITY, 0.0, at);
            return unknown(Pose2::IDENTITY, 0.0, false, Some(Event::Searched(found)));
        };
        // A fix needs enough scans (one scan of a corridor fits too many places), enough
        // driving across them, the next confident window to agree with it, and then the
        // scans after it to match from it (`trial_scans`).
        let fit_for_a_fix = found.confidence >= p.min_confidence
            && self.window.len() >= p.relocalise_min_scans
            && self.window.driven_m() >= p.relocalise_min_driven_m;
        if fit_for_a_fix && self.confirm.offer(best.pose, at) {
            self.window.clear();
            self.confirm.reset();
            let tracker = Box::new(Tracker::fixed(
                p.tracker.clone(),
                best.pose,
                best.covariance,
            ));
            if p.trial_scans > 0 {
                let update = unknown(best.pose, found.confidence, false, None);
                self.mode = Mode::Trial {
                    tracker,
                    accepted: 0,
                    found: Box::new(found.clone()),
                };
                return Update {
                    event: Some(Event::Searched(found)),
                    ..update
                };
            }
            self.mode = Mode::Tracking(tracker);
            return Update {
                pose: best.pose,
                quality: best.score,
                covariance: best.covariance,
                status: LocaliserStatus::Tracking,
                poor: false,
                event: Some(Event::Relocalised(found)),
            };
        }
        if !fit_for_a_fix {
            self.confirm.reset();
        }
        self.last_search = (best.pose, found.confidence, at);
        unknown(
            best.pose,
            found.confidence,
            false,
            Some(Event::Searched(found)),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::global::GlobalParams;
    use crate::icp::tests::{corridor, room, scan};
    use lidarfleet_formats::rosmap::OccupancyMap;

    fn pose(x_m: f64, y_m: f64, yaw_deg: f64) -> Pose2 {
        Pose2 {
            x_m,
            y_m,
            yaw_rad: yaw_deg.to_radians(),
        }
    }

    fn error(a: Pose2, b: Pose2) -> f64 {
        (a.x_m - b.x_m).hypot(a.y_m - b.y_m)
    }

    /// Windows of up to 4 room scans `spacing_m` apart, a fix from 2 spanning 0.5 m.
    fn small_windows(spacing_m: f64) -> LocaliserParams {
        LocaliserParams {
            relocalise_window: 4,
            relocalise_min_scans: 2,
            relocalise_min_driven_m: 0.5,
            relocalise_spacing_m: spacing_m,
            ..LocaliserParams::default()
        }
    }

    /// Scan `k` of a drive along +x through the room's lower half, 0.5 m apart: the true pose
    /// and the odometry there (in its own frame, exact).
    fn drive(k: u32) -> (Pose2, Pose2) {
        let truth = pose(1.0 + 0.5 * f64::from(k), 2.0, 0.0);
        (truth, pose(-3.0, 1.0, 30.0).compose(&truth))
    }

    /// `localiser` given scan `k` of [`drive`], seen from `seen_from` (the truth unless the
    /// robot was carried).
    fn drive_on(
        localiser: &mut Localiser,
        (map, field, matcher): (&OccupancyMap, &DistanceField, &GlobalMatcher),
        k: u32,
        seen_from: Option<Pose2>,
    ) -> Update {
        let (truth, odometry) = drive(k);
        let points = match seen_from {
            Some(at) => scan(map, at, 0.01, 99),
            None => scan(map, truth, 0.01, u64::from(k)),
        };
        localiser.update(field, matcher, points, Some(odometry))
    }

    #[test]
    fn a_localiser_started_from_an_odometry_reading_predicts_its_first_scan_by_it() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let world = (&map, &field, &matcher);
        let (start, odometry) = drive(0);
        let exactly = Start::At {
            pose: start,
            sigma: [0.0; 3],
        };
        // Scan 1 is 0.5 m on: further than a match may move an unpredicted pose (0.3 m).
        let mut told =
            Localiser::new(LocaliserParams::default(), exactly).with_odometry(Some(odometry));
        let update = drive_on(&mut told, world, 1, None);
        assert!(
            !update.poor && update.status == LocaliserStatus::Tracking,
            "{update:?}"
        );
        assert!(error(update.pose, drive(1).0) < 0.02, "{update:?}");
        // Not told, it has no motion for the first scan, and refuses the match.
        let mut not_told = Localiser::new(LocaliserParams::default(), exactly);
        let update = drive_on(&mut not_told, world, 1, None);
        assert!(update.poor, "{update:?}");
    }

    /// Odometry slipped 0.25 m (the robot stands still, with matches allowed 0.15 m a scan):
    /// the tracker's finding that the scans fit far better away from the prediction reaches
    /// the service as an event (its log line and `lidarfleet_localise_unpinned`), and the pose
    /// is found again.
    #[test]
    fn a_disagreement_between_odometry_and_the_scans_is_told() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let truth = Pose2 {
            x_m: 5.5,
            y_m: 2.5,
            yaw_rad: 0.1,
        };
        let start = Start::At {
            pose: Pose2 { x_m: 5.25, ..truth },
            sigma: [0.0; 3],
        };
        let params = LocaliserParams {
            tracker: TrackerParams {
                max_jump_m: 0.15,
                ..TrackerParams::default()
            },
            ..LocaliserParams::default()
        };
        let mut localiser = Localiser::new(params, start).with_odometry(Some(Pose2::IDENTITY));
        let updates: Vec<Update> = (0..12)
            .map(|k| {
                let points = scan(&map, truth, 0.005, k);
                localiser.update(&field, &matcher, points, Some(Pose2::IDENTITY))
            })
            .collect();
        let told: Vec<&Unpinned> = updates
            .iter()
            .filter_map(|u| match &u.event {
                Some(Event::Unpinned(why)) => Some(why),
                _ => None,
            })
            .collect();
        assert!(
            matches!(told[..], [Unpinned::FitFarBetter { off_m }] if (off_m - 0.25).abs() < 0.03),
            "{told:?}"
        );
        let last = updates.last().unwrap();
        assert_eq!(last.status, LocaliserStatus::Tracking, "{last:?}");
        assert!(error(last.pose, truth) < 0.03, "{last:?}");
    }

    /// Why the service holds back the scans of a gap in odometry (a cut link) rather than
    /// matching them without it (`OdometryGap` in `lidarfleet localise`).
    #[test]
    fn scans_left_out_of_a_gap_in_odometry_lose_no_motion_and_one_matched_without_it_does() {
        let map = corridor();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let at = |x_m: f64| pose(x_m, 1.0, 0.0);
        let odometry_origin = pose(-3.0, 1.0, 30.0);
        let start = Start::At {
            pose: at(5.0),
            sigma: [0.0; 3],
        };
        let [mut held, mut unpredicted] = [0, 1].map(|_| {
            Localiser::new(LocaliserParams::default(), start)
                .with_odometry(Some(odometry_origin.compose(&at(5.0))))
        });
        let mut seed = 0;
        let mut next = |localiser: &mut Localiser, x_m: f64, odometry: bool| {
            seed += 1;
            let points = scan(&map, at(x_m), 0.005, seed);
            let reading = odometry.then(|| odometry_origin.compose(&at(x_m)));
            localiser.update(&field, &matcher, points, reading)
        };
        for k in 1..=10 {
            for localiser in [&mut held, &mut unpredicted] {
                let update = next(localiser, 5.0 + 0.1 * f64::from(k), true);
                assert_eq!(update.status, LocaliserStatus::Tracking, "{update:?}");
            }
        }
        // The robot drives 8 m with no odometry heard (nor scans); the first scan back, at
        // 14 m, comes before its odometry does. Matched without it, from the last pose, it
        // fits the corridor there, 8 m behind, and is taken.
        let update = next(&mut unpredicted, 14.0, false);
        assert_eq!(update.status, LocaliserStatus::Tracking, "{update:?}");
        assert!(error(update.pose, at(14.0)) > 7.5, "{update:?}");
        // The next scans have odometry again: the one that held the gap's scan back is
        // predicted by the whole 8 m and follows the robot, `Degraded` (the plain corridor's
        // walls never pin the pose along it after such a step, and its covariance says so);
        // the other goes on 8 m behind, tracking.
        for k in 1..=5 {
            let x_m = 14.0 + 0.1 * f64::from(k);
            let update = next(&mut held, x_m, true);
            assert_eq!(update.status, LocaliserStatus::Degraded, "{update:?}");
            assert!(error(update.pose, at(x_m)) < 0.05, "{update:?}");
            assert!(update.covariance[0].sqrt() > 0.5, "{update:?}");
            let update = next(&mut unpredicted, x_m, true);
            assert_eq!(update.status, LocaliserStatus::Tracking, "{update:?}");
            assert!(error(update.pose, at(x_m)) > 7.5, "{update:?}");
        }
    }

    #[test]
    fn a_searching_localiser_told_where_the_robot_is_tracks_it_from_there() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let world = (&map, &field, &matcher);
        let mut localiser = Localiser::new(LocaliserParams::default(), Start::Unknown);
        for k in 0..2 {
            let update = drive_on(&mut localiser, world, k, None);
            assert_eq!(update.status, LocaliserStatus::Relocalising, "scan {k}");
        }
        // Told, between scans 1 and 2, a pose 0.14 m and 4 deg off scan 1's, known to 0.2 m and
        // 5 deg: the next scan is predicted from it by odometry's motion since scan 1, matched
        // across that uncertainty, and tracked.
        let told = Pose2 {
            x_m: drive(1).0.x_m + 0.1,
            y_m: drive(1).0.y_m - 0.1,
            yaw_rad: 4f64.to_radians(),
        };
        localiser.restart(Start::At {
            pose: told,
            sigma: [0.2, 0.2, 5f64.to_radians()],
        });
        assert!(!localiser.is_relocalising());
        let update = drive_on(&mut localiser, world, 2, None);
        assert_eq!(update.status, LocaliserStatus::Tracking, "{update:?}");
        assert!(error(update.pose, drive(2).0) < 0.02, "{update:?}");
        // Told again, with no pose: it searches the whole map.
        localiser.restart(Start::Unknown);
        let update = drive_on(&mut localiser, world, 3, None);
        assert_eq!(update.status, LocaliserStatus::Relocalising, "{update:?}");
    }

    /// An operator's pose given while the robot's scans are held for its odometry (a gap in
    /// it): it is where the robot was at the pose's stamp, and the next scan is predicted from
    /// it by the motion since then, not by the whole gap's since the last scan matched.
    #[test]
    fn a_pose_told_in_a_gap_is_predicted_on_from_the_odometry_at_its_own_stamp() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let world = (&map, &field, &matcher);
        let (start, odometry) = drive(0);
        let exactly = Start::At {
            pose: start,
            sigma: [0.0; 3],
        };
        let [mut at_its_stamp, mut at_the_last_scan] = [0, 1].map(|_| {
            Localiser::new(LocaliserParams::default(), exactly).with_odometry(Some(odometry))
        });
        for localiser in [&mut at_its_stamp, &mut at_the_last_scan] {
            let update = drive_on(localiser, world, 1, None);
            assert_eq!(update.status, LocaliserStatus::Tracking, "{update:?}");
        }
        // Scans 2 and 3 are held (no odometry yet at their stamps); the operator says where
        // the robot was at scan 3, 0.14 m and 3 deg off, known to 0.2 m and 5 deg.
        let (truth, reading) = drive(3);
        let told = Start::At {
            pose: Pose2 {
                x_m: truth.x_m + 0.1,
                y_m: truth.y_m - 0.1,
                yaw_rad: truth.yaw_rad + 3f64.to_radians(),
            },
            sigma: [0.2, 0.2, 5f64.to_radians()],
        };
        at_its_stamp.restart_at(told, Some(reading));
        at_the_last_scan.restart(told);
        let update = drive_on(&mut at_its_stamp, world, 4, None);
        assert_eq!(update.status, LocaliserStatus::Tracking, "{update:?}");
        assert!(error(update.pose, drive(4).0) < 0.02, "{update:?}");
        // Predicted on by the 1.5 m since scan 1, the other starts 1 m past the robot.
        let update = drive_on(&mut at_the_last_scan, world, 4, None);
        assert!(error(update.pose, drive(4).0) > 0.5, "{update:?}");
    }

    #[test]
    fn with_no_start_the_robot_is_found_once_two_windows_agree_and_then_tracked() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let mut localiser = Localiser::new(small_windows(0.5), Start::Unknown);
        let (mut found_at, mut statuses) = (None, Vec::new());
        for k in 0u32..12 {
            let truth = drive(k).0;
            let update = drive_on(&mut localiser, (&map, &field, &matcher), k, None);
            statuses.push(update.status);
            if matches!(update.event, Some(Event::Relocalised(_))) {
                found_at.get_or_insert(k as usize);
            }
            if update.status == LocaliserStatus::Tracking {
                assert!(error(update.pose, truth) < 0.05, "scan {k}: {update:?}");
            }
        }
        // Not before two scans, the next confident window to confirm it (scan 4 here), and
        // two scans after it that match from it (scan 6).
        let k = found_at.unwrap_or_else(|| panic!("never found: {statuses:?}"));
        assert!((4..=8).contains(&k), "found at scan {k}: {statuses:?}");
        assert!(statuses[..k]
            .iter()
            .all(|s| *s == LocaliserStatus::Relocalising));
        assert!(statuses[k..]
            .iter()
            .all(|s| *s == LocaliserStatus::Tracking));
    }

    #[test]
    fn a_fix_whose_next_scan_does_not_match_from_it_is_refused_and_the_search_starts_again() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let mut localiser = Localiser::new(small_windows(0.5), Start::Unknown);
        let world = (&map, &field, &matcher);
        let mut k = 0u32;
        while !localiser.is_on_trial() {
            assert!(k < 12, "no fix was confirmed");
            let update = drive_on(&mut localiser, world, k, None);
            assert_eq!(update.status, LocaliserStatus::Relocalising, "scan {k}");
            k += 1;
        }
        // On trial, the robot is carried 2 m and turned (odometry does not see it): the next
        // scan is seen from where the fix does not put it.
        let carried = pose(drive(k).0.x_m - 2.0, 5.5, 90.0);
        let update = drive_on(&mut localiser, world, k, Some(carried));
        assert!(
            matches!(update.event, Some(Event::Refused(_))),
            "{update:?}"
        );
        assert_eq!(update.status, LocaliserStatus::Relocalising);
        assert_eq!(update.covariance, UNKNOWN_COVARIANCE);
        assert!(localiser.is_relocalising());
        assert_eq!(localiser.window_len(), 0);

        // With no trial, the same fix is published as tracking at once, and the carried
        // robot's scan does not make it relocalise.
        let mut at_once = Localiser::new(
            LocaliserParams {
                trial_scans: 0,
                ..small_windows(0.5)
            },
            Start::Unknown,
        );
        for j in 0..k {
            drive_on(&mut at_once, world, j, None);
        }
        assert!(!at_once.is_relocalising() && !at_once.is_on_trial());
        let update = drive_on(&mut at_once, world, k, Some(carried));
        assert_ne!(update.status, LocaliserStatus::Relocalising, "{update:?}");
    }

    #[test]
    fn a_scan_without_odometry_is_searched_alone_and_links_to_nothing() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let mut localiser = Localiser::new(small_windows(0.4), Start::Unknown);
        // Odometry's frame starts 30 m from the origin: a scan kept at no odometry and linked
        // to the next reading would have "driven" 30 m, past any fix's least driving.
        let odometry_origin = pose(-30.0, 10.0, 30.0);
        let mut windows = Vec::new();
        for k in 0u32..8 {
            let truth = pose(1.0 + 0.5 * f64::from(k), 2.0, 0.0);
            // The second scan's odometry was lost (a stalled stream, a scan that waited longer
            // than the history reaches).
            let odometry = (k != 1).then(|| odometry_origin.compose(&truth));
            let update = localiser.update(
                &field,
                &matcher,
                scan(&map, truth, 0.01, u64::from(k)),
                odometry,
            );
            windows.push(localiser.window_len());
            if update.status == LocaliserStatus::Tracking {
                assert!(error(update.pose, truth) < 0.05, "scan {k}: {update:?}");
            }
        }
        // The scan without odometry left the window empty; the next started it again.
        assert_eq!(&windows[..4], &[1, 0, 1, 2], "{windows:?}");
    }

    #[test]
    fn until_the_robot_has_moved_the_last_search_is_carried_by_odometry_not_repeated() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let mut localiser = Localiser::new(LocaliserParams::default(), Start::Unknown);
        let truth = pose(2.0, 2.0, 10.0);
        let first = localiser.update(
            &field,
            &matcher,
            scan(&map, truth, 0.01, 1),
            Some(Pose2::IDENTITY),
        );
        assert!(matches!(first.event, Some(Event::Searched(_))), "{first:?}");
        assert!(error(first.pose, truth) < 0.05, "{first:?}");
        // 20 cm on (less than the 1 m the next search waits for): the same place, moved.
        let step = pose(0.2, 0.0, 0.0);
        let moved = truth.compose(&step);
        let next = localiser.update(&field, &matcher, scan(&map, moved, 0.01, 2), Some(step));
        assert_eq!(next.event, None);
        assert_eq!(next.status, LocaliserStatus::Relocalising);
        assert!(error(next.pose, moved) < 0.05, "{next:?}");
        assert_eq!(next.quality, first.quality);
        // Too few points to search with: said as poor, still relocalising.
        let few = localiser.update(&field, &matcher, vec![[1.0, 0.0]; 5], Some(step));
        assert!(
            few.poor && few.status == LocaliserStatus::Relocalising,
            "{few:?}"
        );
    }

    #[test]
    fn scans_that_fit_nothing_lose_the_track_and_start_a_search() {
        let map = room();
        let field = DistanceField::new(&map, 1.0);
        let matcher = GlobalMatcher::new(&map, &field, GlobalParams::default());
        let params = LocaliserParams {
            tracker: TrackerParams {
                lost_after: 3,
                ..TrackerParams::default()
            },
            ..LocaliserParams::default()
        };
        let start = pose(2.0, 2.0, 0.0);
        let mut localiser = Localiser::new(
            params,
            Start::At {
                pose: start,
                sigma: [0.0; 3],
            },
        );
        // The robot is really 3 m away, turned: nothing it sees fits where it is believed.
        let truth = pose(6.0, 6.0, 120.0);
        let mut events = Vec::new();
        for k in 0..4 {
            let update = localiser.update(
                &field,
                &matcher,
                scan(&map, truth, 0.01, k),
                Some(Pose2::IDENTITY),
            );
            events.push((update.status, update.event.is_some()));
        }
        assert_eq!(
            events,
            vec![
                (LocaliserStatus::Degraded, false),
                (LocaliserStatus::Degraded, false),
                (LocaliserStatus::Lost, true),
                (LocaliserStatus::Relocalising, true),
            ]
        );
        assert!(localiser.is_relocalising());
    }
}
