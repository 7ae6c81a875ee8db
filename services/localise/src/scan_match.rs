//! One scan matched to another: where the robot moved between them, from odometry's guess.
//!
//! Wheel odometry errs most in heading: on the Intel Research Lab log, between scans 0.7 m
//! apart, by a median 2.6 deg and up to 10 deg (against the log's corrected poses). Chained
//! over a relocalisation window's five metres, that bends the window's scans out of shape by
//! decimetres. Consecutive scans see mostly the same walls, so matching each to the one before
//! it recovers the motion to a fraction of that: on that log, to 0.40 deg (median) and 1.23
//! deg (90th percentile), against odometry's 2.6 and 5.9 deg.
//!
//! That needs scans that see the same walls again a metre on, as a level scanner's do. A
//! push-broom scan sees a strip of floor and wall a metre ahead, a new one each metre: in the
//! simulated Willow drive such matches were off by 0.43 deg (4.9 deg at the 90th percentile),
//! where its odometry was off by 0.04 deg ([`crate::global::Links`]).
//!
//! The earlier scan becomes a small grid, as a map is made (its returns occupied, the cells its
//! beams crossed free, the rest unknown), and the later scan is aligned to its distance field by
//! the same point-to-line ICP as the map's, from the guess and from it turned, pulled towards
//! the guess by odometry's uncertainty.

use lidarfleet_formats::rosmap::{Cell, OccupancyMap};
use lidarfleet_proto::localisation::Pose2;

use crate::field::DistanceField;
use crate::icp::{align_turned, turns_across, Alignment, IcpParams, Prior};

/// The grid's cell size: the maps' usual resolution.
const RESOLUTION_M: f64 = 0.05;

/// Returns further than this from the earlier scan's robot are left out of its grid (and the
/// grid's size bounded): indoors the walls that say most are near.
const REACH_M: f64 = 20.0;

/// How far odometry's guess may be off, per axis (metres, metres, radians), between scans about
/// a metre apart: it sets the prior and the headings ICP starts from.
const GUESS_SIGMA: [f64; 3] = [0.1, 0.1, 0.087];

/// A match is taken only where at least this share of the later scan's points, and this many,
/// lie on the earlier scan's walls; otherwise the guess stands.
const MIN_SCORE: f64 = 0.3;
const MIN_INLIERS: usize = 20;

/// Where the robot was at `later` (its returns, in its own frame) relative to where it was at
/// `earlier`, matched from `guess` (odometry's motion between them). `None` where the two scans
/// share too little to say.
pub fn match_scans(earlier: &[[f64; 2]], later: &[[f64; 2]], guess: Pose2) -> Option<Alignment> {
    let grid = grid_of(earlier)?;
    let field = DistanceField::new(&grid, 1.0);
    let params = IcpParams {
        // What one scan did not see is left alone, not held to its few walls' directions;
        // and its walls are matched from either side, as the robot may have moved past them.
        orientation_lever_m: 0.0,
        one_sided_walls: false,
        ..IcpParams::default()
    };
    let prior = Prior {
        pose: guess,
        sigma: GUESS_SIGMA,
    };
    let found = align_turned(
        &field,
        later,
        guess,
        &turns_across(GUESS_SIGMA[2]),
        Some(&prior),
        &params,
    );
    (found.score >= MIN_SCORE && found.inliers >= MIN_INLIERS).then_some(found)
}

/// The scan's returns within [`REACH_M`] as occupied cells, the cells their beams crossed free,
/// and the rest unknown: so that where the later scan sees what the earlier did not (past the
/// end of its beams, round a corner) it is not matched, as ICP leaves the map's unknown cells
/// alone. A corridor's walls are seen only as far as the beams reach; matched there, the ends
/// of the later scan's walls would be pulled back onto the earlier's, as if the robot had not
/// moved along it.
fn grid_of(points: &[[f64; 2]]) -> Option<OccupancyMap> {
    let near: Vec<[f64; 2]> = points
        .iter()
        .copied()
        .filter(|p| p[0].hypot(p[1]) <= REACH_M && p[0].is_finite() && p[1].is_finite())
        .collect();
    if near.len() < MIN_INLIERS {
        return None;
    }
    // Margin enough for the later scan's points to be matched however it moved.
    let margin = 1.0;
    let (mut lo, mut hi) = ([0.0f64; 2], [0.0f64; 2]);
    for p in &near {
        lo = [lo[0].min(p[0]), lo[1].min(p[1])];
        hi = [hi[0].max(p[0]), hi[1].max(p[1])];
    }
    let origin = [lo[0] - margin, lo[1] - margin];
    let width = ((hi[0] - origin[0] + margin) / RESOLUTION_M).ceil() as usize;
    let height = ((hi[1] - origin[1] + margin) / RESOLUTION_M).ceil() as usize;
    let mut grid = OccupancyMap::new_free(width, height, RESOLUTION_M, origin[0], origin[1]);
    grid.cells.fill(Cell::Unknown);
    let step = RESOLUTION_M / 2.0;
    for p in &near {
        let range = p[0].hypot(p[1]);
        let steps = ((range - RESOLUTION_M) / step).max(0.0) as usize;
        for k in 0..steps {
            let t = k as f64 * step / range;
            if let Some((column, row)) = grid.cell_of(p[0] * t, p[1] * t) {
                grid.set(column, row, Cell::Free);
            }
        }
    }
    for p in &near {
        if let Some((column, row)) = grid.cell_of(p[0], p[1]) {
            grid.set(column, row, Cell::Occupied);
        }
    }
    Some(grid)
}

#[cfg(test)]
mod tests {
    use lidarfleet_proto::localisation::wrap_angle as wrap;

    use super::*;
    use crate::icp::tests::{room, scan};

    #[test]
    fn the_motion_between_two_scans_is_found_though_odometry_is_degrees_off() {
        let map = room();
        let first = Pose2 {
            x_m: 3.0,
            y_m: 3.0,
            yaw_rad: 0.3,
        };
        let second = Pose2 {
            x_m: 3.8,
            y_m: 3.4,
            yaw_rad: 0.45,
        };
        let (a, b) = (scan(&map, first, 0.01, 1), scan(&map, second, 0.01, 2));
        let truth = first.between(&second);
        // Odometry 6 deg and 12 cm off.
        let guess = Pose2 {
            x_m: truth.x_m + 0.1,
            y_m: truth.y_m - 0.07,
            yaw_rad: truth.yaw_rad + 6f64.to_radians(),
        };
        let found = match_scans(&a, &b, guess).expect("the scans share most of the room");
        let moved = found.pose;
        assert!(
            (moved.x_m - truth.x_m).hypot(moved.y_m - truth.y_m) < 0.02,
            "{moved:?} against {truth:?}"
        );
        assert!(wrap(moved.yaw_rad - truth.yaw_rad).abs() < 0.3f64.to_radians());
    }

    #[test]
    fn scans_that_share_nothing_are_not_matched() {
        let a = scan(
            &room(),
            Pose2 {
                x_m: 2.0,
                y_m: 2.0,
                yaw_rad: 0.0,
            },
            0.01,
            1,
        );
        // Somewhere else entirely: the same points moved 30 m.
        let far: Vec<[f64; 2]> = a.iter().map(|p| [p[0] + 30.0, p[1]]).collect();
        assert!(match_scans(&a, &far, Pose2::IDENTITY).is_none());
        assert!(match_scans(&[], &a, Pose2::IDENTITY).is_none());
    }
}
