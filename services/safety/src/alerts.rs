//! Plain-word alerts (DESIGN.md section 3): "2 objects in path. Object 1: 30 cm high, 120 cm
//! ahead, 20 cm left of centre. ..." or "Path is clear."

use lidarfleet_proto::safety::{Hazard, HazardKind, Severity};

fn cm(m: f64) -> i64 {
    (m * 100.0).round() as i64
}

/// One hazard in words, without its number.
pub fn describe(h: &Hazard) -> String {
    let b = &h.bounding_box;
    let top = b.center_m[2] + b.size_m[2] / 2.0;
    let bottom = b.center_m[2] - b.size_m[2] / 2.0;
    let what = match h.kind {
        HazardKind::Obstacle => format!("{} cm high", cm(top)),
        HazardKind::Curb if b.center_m[2] < 0.0 => format!("a step {} cm down", cm(-bottom)),
        HazardKind::Curb => format!("a step {} cm high", cm(top)),
        HazardKind::Hole => format!("a hole {} cm deep", cm(-bottom)),
        HazardKind::StairDown => "a stair or drop going down".to_string(),
        HazardKind::StairUp => format!("a stair going up, {} cm high", cm(top)),
    };
    let side = cm(b.center_m[1]);
    let lateral = match side {
        0 => "on the centre line".to_string(),
        s if s > 0 => format!("{s} cm left of centre"),
        s => format!("{} cm right of centre", -s),
    };
    format!("{what}, {} cm ahead, {lateral}", cm(h.distance_m))
}

/// The alert for a frame's hazards: those in the path, nearest first, numbered; `Critical` when
/// one is within `stop_distance_m`, `Warning` when any is in the path.
pub fn alert(hazards: &[Hazard], stop_distance_m: f64) -> (Severity, String) {
    let mut in_path: Vec<&Hazard> = hazards.iter().filter(|h| h.in_path).collect();
    if in_path.is_empty() {
        return (Severity::Info, "Path is clear.".into());
    }
    in_path.sort_by(|a, b| a.distance_m.total_cmp(&b.distance_m));
    let n = in_path.len();
    let mut text = format!("{n} object{} in path.", if n == 1 { "" } else { "s" });
    for (i, h) in in_path.iter().enumerate() {
        text += &format!(" Object {}: {}.", i + 1, describe(h));
    }
    let severity = if in_path[0].distance_m <= stop_distance_m {
        Severity::Critical
    } else {
        Severity::Warning
    };
    (severity, text)
}

#[cfg(test)]
mod tests {
    use super::*;
    use lidarfleet_proto::safety::OrientedBox;

    fn hazard(kind: HazardKind, y: f64, height: f64, distance: f64, in_path: bool) -> Hazard {
        Hazard {
            kind,
            bounding_box: OrientedBox {
                center_m: [distance + 0.3, y, height / 2.0],
                size_m: [0.2, 0.2, height],
                yaw_rad: 0.0,
            },
            distance_m: distance,
            in_path,
        }
    }

    #[test]
    fn the_design_sentence() {
        let hazards = [
            hazard(HazardKind::Obstacle, -0.1, 0.12, 2.0, true),
            hazard(HazardKind::Obstacle, 0.2, 0.3, 1.2, true),
            hazard(HazardKind::Obstacle, 2.0, 1.0, 0.5, false),
        ];
        let (severity, text) = alert(&hazards, 0.7);
        assert_eq!(
            text,
            "2 objects in path. Object 1: 30 cm high, 120 cm ahead, 20 cm left of centre. \
             Object 2: 12 cm high, 200 cm ahead, 10 cm right of centre."
        );
        assert_eq!(severity, Severity::Warning);
        assert_eq!(
            alert(&hazards[2..], 0.7),
            (Severity::Info, "Path is clear.".into())
        );
        let close = [hazard(HazardKind::StairDown, 0.0, 0.0, 0.5, true)];
        let (severity, text) = alert(&close, 0.7);
        assert_eq!(severity, Severity::Critical);
        assert_eq!(text, "1 object in path. Object 1: a stair or drop going down, 50 cm ahead, on the centre line.");
    }
}
