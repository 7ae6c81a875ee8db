//! Kuemmerle et al.'s ground-truth relations (a `.relations` file beside a CARMEN log): the
//! mean error of the relative pose between two scans, for ours and for the log's own
//! reference poses on the same relations.

use std::path::{Path, PathBuf};

use anyhow::Context;
use lidarfleet_localise::mapping::PosedScan;
use lidarfleet_proto::localisation::wrap_angle as wrap;
use lidarfleet_proto::localisation::Pose2;

/// One of Kuemmerle et al.'s ground-truth relations: scan `to_s`'s pose in scan `from_s`'s frame.
struct Relation {
    from_s: f64,
    to_s: f64,
    dx_m: f64,
    dy_m: f64,
    dyaw_rad: f64,
}

impl Relation {
    /// The error of two estimated poses against this relation: (translation m, rotation deg).
    fn error(&self, a: Pose2, b: Pose2) -> (f64, f64) {
        let (s, c) = a.yaw_rad.sin_cos();
        let (dx, dy) = (b.x_m - a.x_m, b.y_m - a.y_m);
        let (ex, ey) = (c * dx + s * dy, -s * dx + c * dy);
        let eyaw = wrap(b.yaw_rad - a.yaw_rad);
        (
            (ex - self.dx_m).hypot(ey - self.dy_m),
            wrap(eyaw - self.dyaw_rad).abs().to_degrees(),
        )
    }
}

/// A `.relations` file: `t1 t2 dx dy dz droll dpitch dyaw` per line; other lines are named on
/// stderr and skipped.
fn read_relations(path: &Path, text: &str) -> Vec<Relation> {
    let mut relations = Vec::new();
    for (number, line) in text.lines().enumerate() {
        let v: Vec<f64> = line
            .split_whitespace()
            .filter_map(|w| w.parse().ok())
            .collect();
        if v.len() != 8 {
            if !line.trim().is_empty() {
                eprintln!(
                    "{}:{}: not a relation (8 numbers), skipped",
                    path.display(),
                    number + 1
                );
            }
            continue;
        }
        relations.push(Relation {
            from_s: v[0],
            to_s: v[1],
            dx_m: v[2],
            dy_m: v[3],
            dyaw_rad: v[7],
        });
    }
    relations
}

/// The relations file beside `log`: `intel.relations` for `intel.flaser.log` or `intel.log`.
fn beside(log: &Path) -> Option<PathBuf> {
    let same_stem = log.with_extension("relations");
    if same_stem.exists() {
        return Some(same_stem);
    }
    let first_word = log
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("")
        .split('.')
        .next()
        .unwrap_or("");
    let sibling = log.with_file_name(format!("{first_word}.relations"));
    sibling.exists().then_some(sibling)
}

/// Where a relations file sits beside `log`, prints the mean errors over the relations with at
/// least one localised scan (`estimates`, by stamp), ours against the reference poses', and
/// over those from a mapping scan to a localised one, and adds them to `figures`. A mapping
/// scan's pose is its reference pose: the map's frame is made of them.
pub(super) fn report(
    log: &Path,
    scans: &[PosedScan],
    in_map: &[bool],
    estimates: &[(f64, Pose2)],
    figures: &mut serde_json::Value,
) -> anyhow::Result<()> {
    let Some(path) = beside(log) else {
        return Ok(());
    };
    let text = std::fs::read_to_string(&path).with_context(|| path.display().to_string())?;
    let relations = read_relations(&path, &text);
    let at = |poses: &[(f64, Pose2)], t: f64| {
        poses
            .iter()
            .find(|(s, _)| (s - t).abs() < 1e-4)
            .map(|(_, p)| *p)
    };
    let references: Vec<(f64, Pose2)> = scans.iter().map(|s| (s.stamp_s, s.pose)).collect();
    let mapped: Vec<(f64, Pose2)> = scans
        .iter()
        .zip(in_map)
        .filter(|(_, m)| **m)
        .map(|(s, _)| (s.stamp_s, s.pose))
        .collect();
    // Ours, and the reference poses of the same scans on the same relations: how far the
    // reference itself is from the truth.
    let (mut ours, mut theirs) = (Vec::new(), Vec::new());
    // The same for the relations from a mapping scan to a localised one: they say how well a
    // scan is placed in the map's frame, and how consistent the reference poses of the map's
    // scans and the localised ones are (across laps, on the half split).
    let (mut ours_to_map, mut theirs_to_map) = (Vec::new(), Vec::new());
    for relation in &relations {
        let (a, b) = (relation.from_s, relation.to_s);
        let localised = |t| at(estimates, t);
        let either = |t| localised(t).or_else(|| at(&mapped, t));
        if localised(a).is_none() && localised(b).is_none() {
            continue;
        }
        let (Some(pa), Some(pb)) = (either(a), either(b)) else {
            continue;
        };
        let (Some(ra), Some(rb)) = (at(&references, a), at(&references, b)) else {
            continue;
        };
        ours.push(relation.error(pa, pb));
        theirs.push(relation.error(ra, rb));
        if localised(a).is_none() || localised(b).is_none() {
            ours_to_map.push(relation.error(pa, pb));
            theirs_to_map.push(relation.error(ra, rb));
        }
    }
    if ours.is_empty() {
        return Ok(());
    }
    let trans = |v: &[(f64, f64)]| v.iter().map(|e| e.0).sum::<f64>() / v.len() as f64;
    let rot = |v: &[(f64, f64)]| v.iter().map(|e| e.1).sum::<f64>() / v.len() as f64;
    println!(
        "relations ({}): {} with a localised scan, mean error {:.4} m, {:.3} deg (the reference poses on the same relations: {:.4} m, {:.3} deg)",
        path.display(),
        ours.len(),
        trans(&ours),
        rot(&ours),
        trans(&theirs),
        rot(&theirs),
    );
    if !ours_to_map.is_empty() {
        println!(
            "  of them {} from a mapping scan: {:.4} m, {:.3} deg (the reference poses: {:.4} m, {:.3} deg)",
            ours_to_map.len(),
            trans(&ours_to_map),
            rot(&ours_to_map),
            trans(&theirs_to_map),
            rot(&theirs_to_map),
        );
    }
    figures["map_relations"] = ours_to_map.len().into();
    if !ours_to_map.is_empty() {
        figures["map_relation_trans_m"] = trans(&ours_to_map).into();
        figures["reference_map_relation_trans_m"] = trans(&theirs_to_map).into();
    }
    figures["relations"] = ours.len().into();
    figures["relation_trans_m"] = trans(&ours).into();
    figures["relation_rot_deg"] = rot(&ours).into();
    figures["reference_relation_trans_m"] = trans(&theirs).into();
    figures["reference_relation_rot_deg"] = rot(&theirs).into();
    Ok(())
}
