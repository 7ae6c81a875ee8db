//! Plain-word alerts (DESIGN.md section 3): "2 objects in path. Object 1: 30 cm high, 120 cm
//! ahead, 20 cm left of centre. ..." or "Path is clear."; and [`AlertPacing`], how often they
//! are worth saying.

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

fn rank(severity: Severity) -> u8 {
    match severity {
        Severity::Info => 0,
        Severity::Warning => 1,
        Severity::Critical => 2,
    }
}

/// When an alert is said again. Its words are for people (read, or spoken), and an approach
/// changes them every scan (a centimetre nearer): said whenever they changed, the demo's alerts
/// came at 20 Hz, faster than anyone reads. So new words wait until `min_interval_s` after the
/// last alert, unless they are more severe (a hazard now within the stopping distance is said at
/// once); and the current words are repeated every `repeat_s` whether or not they changed, so
/// that a listener joining late, or one that lost a message, hears the state.
#[derive(Debug, Clone)]
pub struct AlertPacing {
    min_interval_s: f64,
    repeat_s: f64,
    /// When the last alert was said, its severity and its words.
    last: Option<(f64, Severity, String)>,
}

impl AlertPacing {
    pub fn new(min_interval_s: f64, repeat_s: f64) -> Self {
        Self {
            min_interval_s,
            repeat_s,
            last: None,
        }
    }

    /// Whether `text` of `severity` is to be said at `now_s` (seconds from any origin); if so it
    /// becomes the last alert.
    pub fn offer(&mut self, now_s: f64, severity: Severity, text: &str) -> bool {
        let say = match &self.last {
            None => true,
            Some((at, last_severity, last_text)) => {
                let since = now_s - at;
                rank(severity) > rank(*last_severity)
                    || (text != last_text && since >= self.min_interval_s)
                    || since >= self.repeat_s
            }
        };
        if say {
            self.last = Some((now_s, severity, text.to_string()));
        }
        say
    }
}

impl Default for AlertPacing {
    /// At most four new alerts a second, and the state repeated once a second.
    fn default() -> Self {
        Self::new(0.25, 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use lidarfleet_proto::safety::OrientedBox;

    #[test]
    fn an_approach_is_said_four_times_a_second_and_danger_at_once() {
        let mut pacing = AlertPacing::default();
        // 50 decisions a second for 2 s, the obstacle 2 cm nearer at each.
        let mut said = Vec::new();
        for k in 0..100 {
            let t = f64::from(k) / 50.0;
            let ahead = 200 - 2 * k;
            let severity = if k >= 65 {
                Severity::Critical
            } else {
                Severity::Warning
            };
            let text = format!("1 object in path. Object 1: 30 cm high, {ahead} cm ahead.");
            if pacing.offer(t, severity, &text) {
                said.push((t, severity));
            }
        }
        let times: Vec<f64> = said
            .iter()
            .map(|(t, _)| (t * 100.0).round() / 100.0)
            .collect();
        // Every 0.25 s, and the first critical alert at its moment (1.3 s), not at 1.5 s.
        assert_eq!(
            times,
            [0.0, 0.26, 0.52, 0.78, 1.04, 1.3, 1.56, 1.82],
            "{said:?}"
        );
        assert_eq!(said[5].1, Severity::Critical);
    }

    #[test]
    fn unchanged_words_are_repeated_once_a_second() {
        let mut pacing = AlertPacing::default();
        let said: Vec<u32> = (0..150)
            .filter(|&k| pacing.offer(f64::from(k) / 50.0, Severity::Info, "Path is clear."))
            .collect();
        assert_eq!(said, [0, 50, 100]);
    }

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
