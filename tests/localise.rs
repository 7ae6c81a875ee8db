//! `lidarfleet map build` and `lidarfleet eval localise` on the real Intel Research Lab log
//! (`../shared/data/intel-lab`): a map made by ray casting, and scans localised in it by
//! point-to-line ICP from poses perturbed by N(0, 0.2 m) and N(0, 5 deg).

#![allow(clippy::unwrap_used)]

mod common;

use common::{last_json, lidarfleet, stdout_of};
use lidarfleet_formats::rosmap::{Cell, OccupancyMap};
use lidarfleet_formats::shared_data_dir;

#[test]
fn scans_of_mapped_places_are_localised_within_3_cm_from_20_cm_and_5_deg_off() {
    // Interleaved: every place localised is in the map.
    let Some(figures) = intel_interleaved(&[]) else {
        return;
    };
    assert!(figures["scans"].as_u64().unwrap() > 400);
    assert!(figures["median_m"].as_f64().unwrap() < 0.03, "{figures}");
    assert!(figures["median_deg"].as_f64().unwrap() < 0.5, "{figures}");
    assert!(figures["fail_rate"].as_f64().unwrap() < 0.02, "{figures}");
    // Against Kuemmerle et al.'s ground-truth relations from mapping scans to localised ones,
    // our poses are as good as the log's own SLAM poses are (3.7 and 3.6 cm measured).
    assert!(figures["map_relations"].as_u64().unwrap() > 50, "{figures}");
    let (ours, reference) = (
        figures["map_relation_trans_m"].as_f64().unwrap(),
        figures["reference_map_relation_trans_m"].as_f64().unwrap(),
    );
    assert!(ours < 1.1 * reference, "{figures}");
}

/// With no initial pose, where every place localised is in the map (interleaved): every scan
/// is found, and no fix the localise service would take (confidence 0.6, confirmed by the
/// next window) is wrong.
#[test]
fn with_no_pose_every_mapped_place_is_found_and_no_fix_taken_is_wrong() {
    let Some(figures) = intel_interleaved(&["--global"]) else {
        return;
    };
    // Measured with windows of up to 20 scans (the default): 99.1 % and 135 fixes, one wrong;
    // with 6 (before the window's links were scored): 99.6 %, 138 fixes, none wrong. On the
    // half split, 92.3 % with one wrong against 84.6 % with two.
    assert!(
        figures["success_rate"].as_f64().unwrap() >= 0.95,
        "{figures}"
    );
    assert!(figures["confirmed"].as_u64().unwrap() >= 100, "{figures}");
    assert!(
        figures["confirmed_wrong"].as_u64().unwrap() <= 1,
        "{figures}"
    );
}

/// The split: the first half of the log makes the map, the second is localised, and
/// it sees much the first half never did. Those returns, in cells the map never observed, are
/// left unmatched; pulled to the nearest mapped wall, as they were, the median was 4.4 cm and
/// 0.53 deg with 14.5 % failures (seed 1; now 3.1 cm, 0.39 deg, 5.1 %). Told how uncertain
/// its start is, the matcher holds it where the scan says little and starts from headings
/// across that uncertainty, keeping the most likely fit: 9.7 % failures without; 8.1 % when
/// it kept the best-fitting of three headings.
#[test]
fn what_the_map_never_saw_does_not_pull_the_second_half_of_the_log_off() {
    let Some(figures) = intel(&["--split", "half", "--seed", "1"]) else {
        return;
    };
    let unheld = intel(&["--split", "half", "--seed", "1", "--no-prior"]).unwrap();
    let failures = |f: &serde_json::Value| f["fail_rate"].as_f64().unwrap();
    assert!(failures(&figures) < failures(&unheld), "{figures} {unheld}");
    // The walls it sees where the map never looked, held to the directions the map's walls
    // run in: 5.1 % failures, 6.6 % without.
    let undirected = intel(&["--split", "half", "--seed", "1", "--no-wall-directions"]).unwrap();
    assert!(
        failures(&figures) + 0.008 < failures(&undirected),
        "{figures} {undirected}"
    );
    // Walls matched only from the side the map saw them from: 3.09 cm, against 3.33 cm with
    // a wall's unseen side matched too (a room's side of a wall known from the corridor).
    let two_sided = intel(&["--split", "half", "--seed", "1", "--two-sided-walls"]).unwrap();
    let median = |f: &serde_json::Value| f["median_m"].as_f64().unwrap();
    assert!(
        median(&figures) + 0.001 < median(&two_sided),
        "{figures} {two_sided}"
    );
    assert!(median(&figures) < 0.032, "{figures}");
    assert!(figures["median_deg"].as_f64().unwrap() < 0.47, "{figures}");
    assert!(figures["fail_rate"].as_f64().unwrap() < 0.062, "{figures}");
    // The scans the map does explain at their reference pose: 2.6 cm, 1.2 % failures.
    assert!(
        figures["covered_median_m"].as_f64().unwrap() < 0.03,
        "{figures}"
    );
    assert!(
        figures["covered_fail_rate"].as_f64().unwrap() < 0.025,
        "{figures}"
    );
}

/// Where a scan's walls turn from the map's wall directions unevenly (a room's cubicles not
/// square, a shelf set askew), those turned a few degrees further than the rest hardly pull
/// once ICP has settled: Huber's kernel brings the heading near, then Geman-McClure's weighs
/// the turns. Seed 3: 24 failures and 2.96 cm, against 28 and 3.23 cm with Huber's throughout
/// (seeds 1-3: 67 failures against 74).
#[test]
fn walls_turned_further_than_the_rest_hardly_pull_the_heading() {
    let Some(figures) = intel(&["--split", "half", "--seed", "3"]) else {
        return;
    };
    let huber = intel(&["--split", "half", "--seed", "3", "--huber-wall-turns"]).unwrap();
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap();
    // At least two scans of the 455 fewer.
    assert!(
        f(&figures, "fail_rate") + 0.004 < f(&huber, "fail_rate"),
        "{figures} {huber}"
    );
    assert!(
        f(&figures, "median_m") + 0.001 < f(&huber, "median_m"),
        "{figures} {huber}"
    );
}

/// The same split, the map grown as the localise service's `--extend-map` grows it: what each
/// scan localised to within 5 cm and 1 deg saw where the map was unknown is added (the first
/// half's observed cells never change) and the map rebuilt, so that the third and fourth laps
/// find the rooms the first two saw only through their doors once a scan of theirs has looked
/// in. Seed 1: 1.1 % failures, 2.79 cm and 0.35 deg (0.9 %, 2.85 cm and 0.37 deg before a match
/// moved the pose only where its scan had information; 5.1 %, 3.09 cm, 0.39 deg not grown;
/// 2.9 % grown, before the walls seen where the map never looked were held to its wall
/// directions; 3.02 cm with walls matched from either side).
#[test]
fn a_map_grown_by_the_scans_localised_in_it_holds_the_rooms_its_own_scans_never_saw() {
    let Some(figures) = intel(&["--split", "half", "--seed", "1", "--extend-map"]) else {
        return;
    };
    let f = |k: &str| figures[k].as_f64().unwrap();
    assert!(f("fail_rate") < 0.02, "{figures}");
    assert!(f("median_m") < 0.030, "{figures}");
    assert!(f("median_deg") < 0.38, "{figures}");
    assert!(f("covered_fail_rate") < 0.01, "{figures}");
    assert!(f("map_scans_added") > 400.0, "{figures}");
    assert!(f("map_rebuilds") > 400.0, "{figures}");
    // Driven in order through the service's tracking, growing the map from what it tracks:
    // 322 of the 455 poses published as tracking, none wrong (305, none wrong, not grown).
    // Before the scans after a long step of odometry told the pose along their weakest
    // direction only as far as their likelihood did, 336 and 308, none wrong; before a match
    // moved the pose only where its scan had information, 349 and 312.
    let Some(tracked) = intel(&["--split", "half", "--track", "--extend-map"]) else {
        return;
    };
    let t = |k: &str| tracked[k].as_f64().unwrap();
    // (291 scans added to the map, 328 before: fewer are tracked.)
    assert!(t("tracking_rate") > 0.69, "{tracked}");
    assert!(t("tracking_wrong") <= 2.0, "{tracked}");
    assert!(t("map_scans_added") > 250.0, "{tracked}");
}

/// With no initial pose, on the split. The second half of the log often stands in
/// rooms its first half saw only through their doors, and much of what it sees is where the
/// map never looked: the search covers the floor the map did not observe within 2 m of floor
/// it saw free, and counts returns where it never looked as the likelihood does, about half a
/// return on a wall. Searching only free floor with such returns counted as nothing, 68.6 % of
/// the scans were found, and 7 of the 115 fixes the localise service would take were wrong;
/// then 80.9 %, 3 of 113; with the walls seen where the map never looked held to its wall
/// directions, 82.9 %, 2 of 112 (the goal is 90 %).
///
/// The window's scans are each matched to the one before it: the log's odometry turns a
/// median 2.6 deg too far or too little between them, the matches 0.4 deg. Linked by odometry,
/// 82.9 % and 112 fixes (2 wrong); matched, 84.0 % and 127 (2 wrong).
#[test]
fn with_no_pose_the_robot_is_found_in_rooms_the_map_saw_only_through_their_doors() {
    let Some(figures) = intel(&["--split", "half", "--global"]) else {
        return;
    };
    // Measured: 92.3 %, 127 fixes, one wrong (3 cm off, but 5.5 deg in heading), with windows
    // of up to 20 scans; 84.6 % with 6.
    assert!(
        figures["success_rate"].as_f64().unwrap() >= 0.9,
        "{figures}"
    );
    assert!(figures["confirmed"].as_u64().unwrap() >= 115, "{figures}");
    let (odometry, matched) = (&figures["link_odometry"], &figures["link_matched"]);
    assert!(odometry[1].as_f64().unwrap() > 2.0, "{figures}");
    assert!(matched[1].as_f64().unwrap() < 0.6, "{figures}");
    assert!(matched[2].as_f64().unwrap() < 2.0, "{figures}");
    assert!(
        figures["confirmed_wrong"].as_u64().unwrap() <= 2,
        "{figures}"
    );
}

/// The second half of the log driven in order through what the localise service does with
/// each scan, from the first one's perturbed pose, with the log's raw wheel odometry between
/// scans half a metre apart. That odometry's heading disagrees with the corrected poses' by
/// 4-5 deg a metre; with the prediction held to the 0.5 deg a scan at 40 Hz needs, 241 of the
/// 338 poses published as tracking were wrong (over 0.3 m or 5 deg). Known to within the
/// odometry's drift over each step, a pose neither matched nor fitting the scan published as
/// degraded, not tracking, and lost after 3 m on odometry alone: 2 of 320 (2.52 cm median), and
/// none of the 455 when every place is in the map.
#[test]
fn driven_in_order_the_second_half_of_the_log_is_rarely_tracked_wrong() {
    // The log's reference poses are themselves off, by about 2.5 cm and 0.2 deg (on Kuemmerle
    // et al.'s relations): an error measured against them holds theirs too.
    let reference = ["--reference-sigma", "0.025,0.2"];
    let Some(figures) = intel(&[&["--split", "half", "--track"], &reference[..]].concat()) else {
        return;
    };
    let rate = figures["tracking_rate"].as_f64().unwrap();
    let wrong = figures["tracking_wrong"].as_u64().unwrap();
    assert!(rate > 0.5, "{figures}");
    assert!((wrong as f64) < 0.02 * rate * 455.0, "{figures}");
    assert!(figures["median_m"].as_f64().unwrap() < 0.03, "{figures}");
    assert!(
        figures["relocalisations_wrong"].as_u64().unwrap() == 0,
        "{figures}"
    );
    // The covariance of a pose on odometry alone grows with its drift over the steps
    // (measured: a mean NEES of 2.3, 100 % within the 95 % bound; carried from the match's
    // covariance as it was, 457 and 38 %). Tracked poses, with the reference's own error
    // allowed for: 4.8 and 84 % (110 and 9 % before the covariance was checked; 15.7 and 54 %
    // without the reference's error).
    let f = |k: &str| figures[k].as_f64().unwrap();
    assert!(
        f("nees_degraded_mean") < 6.0 && f("nees_degraded_within_95") > 0.8,
        "{figures}"
    );
    assert!(
        f("nees_tracking_mean") > 1.5
            && f("nees_tracking_mean") < 6.5
            && f("nees_tracking_within_95") > 0.8,
        "{figures}"
    );
    let every_place = intel_interleaved(&[&["--track"], &reference[..]].concat()).unwrap();
    assert!(
        every_place["tracking_rate"].as_f64().unwrap() > 0.95,
        "{every_place}"
    );
    assert!(
        every_place["tracking_wrong"].as_u64().unwrap() <= 2,
        "{every_place}"
    );
    // Measured: 3.6 and 89 %.
    let g = |k: &str| every_place[k].as_f64().unwrap();
    assert!(
        g("nees_tracking_mean") > 1.5
            && g("nees_tracking_mean") < 6.0
            && g("nees_tracking_within_95") > 0.85,
        "{every_place}"
    );
}

/// A confirmed fix is taken only once the scans after it match from it. On the Intel log with
/// matched links, a window of 6 is confidently placed 1.9 m and 88 deg from the truth at scan
/// 328, in a room the first half's map holds poorly (the window before it agrees, as it shares
/// all its scans but one). Taken at once, it was published as tracking for 2 scans; on trial,
/// the tracker does not accept the next scan from it, and the fix is refused.
#[test]
fn a_fix_that_the_scans_after_it_do_not_match_from_is_refused() {
    let track = ["--split", "half", "--track", "--links", "matched"];
    let Some(on_trial) = intel(&track) else {
        return;
    };
    let at_once = intel(&[&track[..], &["--trial-scans", "0"]].concat()).unwrap();
    let n = |figures: &serde_json::Value, k: &str| figures[k].as_u64().unwrap();
    assert!(n(&at_once, "tracking_wrong") >= 1, "{at_once}");
    assert!(n(&at_once, "relocalisations_wrong") >= 1, "{at_once}");
    assert_eq!(n(&on_trial, "tracking_wrong"), 0, "{on_trial}");
    assert_eq!(n(&on_trial, "relocalisations_wrong"), 0, "{on_trial}");
    assert!(n(&on_trial, "relocalisations_refused") >= 1, "{on_trial}");
    assert!(n(&on_trial, "relocalisations") >= 1, "{on_trial}");
}

/// `eval localise`'s JSON figures on the Intel log, interleaved (even scans make the map, odd
/// ones are localised), with `extra` arguments; `None` without the shared data.
fn intel_interleaved(extra: &[&str]) -> Option<serde_json::Value> {
    intel(&[&["--split", "interleave"], extra].concat())
}

/// `eval localise`'s JSON figures on the Intel log with `args`; `None` without the shared data.
fn intel(args: &[&str]) -> Option<serde_json::Value> {
    let data = shared_data_dir()?;
    let text = stdout_of(
        lidarfleet()
            .args(["eval", "localise", "--json"])
            .args(args)
            .arg("--log")
            .arg(data.join("intel-lab/intel.flaser.log")),
    );
    println!("{text}");
    Some(last_json(&text))
}

/// The simulator's office written as a ROS map into a new directory named after `prefix` and
/// this process: (the directory, the map's YAML).
fn office_map(prefix: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let dir = std::env::temp_dir().join(format!("{prefix}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let map = dir.join("office.yaml");
    assert!(lidarfleet()
        .args(["sim", "--write-map"])
        .arg(&map)
        .status()
        .unwrap()
        .success());
    (dir, map)
}

#[test]
fn the_localiser_refuses_bad_options_naming_them() {
    let (dir, map) = office_map("lidarfleet-options");
    let pose = ["--initial-pose", "3,6,0"];
    let cases: [(&[&str], &str); 11] = [
        (&["--initial-pose", "3,6"], "--initial-pose"),
        (&["--relocalise-links", "sideways"], "--relocalise-links"),
        (
            &["--relocalise-window", "4", "--relocalise-min-scans", "6"],
            "--relocalise-min-scans",
        ),
        (&["--write-extended-map", "grown.yaml"], "--extend-map"),
        (
            &[
                "--extend-map",
                "--write-extended-map",
                "/nonexistent/grown.yaml",
            ],
            "--write-extended-map",
        ),
        (
            &[&pose[..], &["--initial-sigma", "0.2,90"]].concat(),
            "--initial-sigma",
        ),
        (
            &[&pose[..], &["--initial-sigma", "nan,5"]].concat(),
            "--initial-sigma",
        ),
        (
            &[&pose[..], &["--initial-sigma", "0.2"]].concat(),
            "--initial-sigma",
        ),
        (&["--min-confidence", "2"], "--min-confidence"),
        (&["--covariance-inflation", "0.5"], "--covariance-inflation"),
        (&["--covariance-inflation", "inf"], "--covariance-inflation"),
    ];
    refused_naming(&["localise", "--map", map.to_str().unwrap()], &cases);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `lidarfleet <command> <options>` fails, naming `named` on stderr, for each case.
fn refused_naming(command: &[&str], cases: &[(&[&str], &str)]) {
    for (options, named) in cases {
        let output = lidarfleet().args(command).args(*options).output().unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{options:?} was accepted");
        assert!(stderr.contains(named), "{options:?}: {stderr}");
    }
}

#[test]
fn set_pose_refuses_bad_options_naming_them() {
    let cases: [(&[&str], &str); 5] = [
        (&["--pose", "3,6"], "--pose"),
        (&["--pose", "3,nan,0"], "--pose"),
        (&["--pose", "3,6,0", "--sigma", "3,5"], "--sigma"),
        (&["--pose", "3,6,0", "--sigma", "0.2"], "--sigma"),
        (&["--pose", "3,6,0", "--timeout-s", "0"], "--timeout-s"),
    ];
    refused_naming(&["set-pose", "--robot", "r1"], &cases);
}

#[test]
fn the_evaluations_refuse_bad_options_naming_them() {
    let cases: [(&[&str], &str); 15] = [
        (
            &["localise", "--log", "x", "--global", "--extend-map"],
            "--extend-map",
        ),
        (&["localise", "--log", "x", "--links", "wheels"], "--links"),
        (&["localise-sim", "--unmapped", "1,2,3"], "--unmapped"),
        (&["localise-sim", "--unmapped", "5,0,1,4"], "--unmapped"),
        (
            &["localise", "--log", "x", "--reference-sigma", "-0.1,0"],
            "--reference-sigma",
        ),
        (
            &["localise", "--log", "x", "--reference-sigma", "0.1"],
            "--reference-sigma",
        ),
        (
            &["localise", "--log", "x", "--covariance-inflation", "nan"],
            "--covariance-inflation",
        ),
        (
            &["localise-sim", "--covariance-inflation", "0"],
            "--covariance-inflation",
        ),
        (&["localise-sim", "--kidnap-every-m=-1"], "--kidnap-every-m"),
        (
            &["localise-sim", "--kidnap-every-m", "5", "--kidnap-m", "nan"],
            "--kidnap-m",
        ),
        (
            &["localise-sim", "--odometry-gap-every-m=-20"],
            "--odometry-gap-every-m",
        ),
        (
            &[
                "localise-sim",
                "--odometry-gap-every-m",
                "20",
                "--odometry-gap-s",
                "0",
            ],
            "--odometry-gap-s",
        ),
        (
            &["localise-sim", "--wheel-slip-every-m=-20"],
            "--wheel-slip-every-m",
        ),
        (
            &[
                "localise-sim",
                "--wheel-slip-every-m",
                "20",
                "--wheel-slip-s",
                "0",
            ],
            "--wheel-slip-s",
        ),
        (
            &[
                "localise-sim",
                "--wheel-slip-every-m",
                "20",
                "--wheel-slip-m",
                "nan",
            ],
            "--wheel-slip-m",
        ),
    ];
    refused_naming(&["eval"], &cases);
}

#[test]
fn a_map_built_from_the_log_reads_back_as_a_ros_map() {
    let Some(data) = shared_data_dir() else {
        return;
    };
    let dir = std::env::temp_dir().join(format!("lidarfleet-map-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let yaml = dir.join("intel.yaml");
    let status = lidarfleet()
        .args(["map", "build", "--log"])
        .arg(data.join("intel-lab/intel.flaser.log"))
        .arg("--output")
        .arg(&yaml)
        .status()
        .unwrap();
    assert!(status.success());
    let map = lidarfleet_formats::rosmap::OccupancyMap::load(&yaml).unwrap();
    let occupied = map
        .cells
        .iter()
        .filter(|c| **c == lidarfleet_formats::rosmap::Cell::Occupied)
        .count();
    let free = map
        .cells
        .iter()
        .filter(|c| **c == lidarfleet_formats::rosmap::Cell::Free)
        .count();
    // The lab is about 30 x 30 m: walls are a small part, the corridors and rooms a larger one.
    assert!(
        map.width > 400 && map.height > 400,
        "{} x {}",
        map.width,
        map.height
    );
    assert!(
        occupied > 5_000 && free > 5 * occupied,
        "{occupied} occupied, {free} free"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// How [`office_run`] sets the robot up.
#[derive(Default)]
struct Setup {
    /// The robot's place in the fleet (1: the second robot's start, by the stair).
    fleet_index: usize,
    /// With a safety process whose speed limit the robot obeys (it stops at the box, waits and
    /// turns round).
    obey_safety: bool,
    /// The localiser starts this long after the others.
    localise_after_s: u64,
    /// Rectangles of the map (x0, y0, x1, y1 in metres) made unknown, as if the map's own scans
    /// had never looked there.
    unmapped: Vec<[f64; 4]>,
    /// So many seconds after the localiser starts, `lidarfleet set-pose` tells it where the
    /// robot is.
    tell: Vec<(u64, Tell)>,
    /// The simulator's settings (TOML, `sim --config`), if not its defaults.
    sim_config: &'static str,
}

/// What [`Setup::tell`] tells the localiser.
#[derive(Clone, Copy)]
enum Tell {
    /// The true pose then, moved by x and y (m) and turned (deg).
    FromTruth([f64; 3]),
    /// This pose: x, y (m), yaw (deg).
    At([f64; 3]),
}

/// Runs the simulated robot l1 through the office with preprocess and `localise <args>` for
/// `seconds`; every published pose's status and its distance from the ground truth nearest in
/// time.
async fn office_run(
    localise_args: &[&str],
    seconds: u64,
) -> Vec<(lidarfleet_proto::localisation::LocaliserStatus, f64)> {
    office_run_with(localise_args, seconds, Setup::default()).await
}

async fn office_run_with(
    localise_args: &[&str],
    seconds: u64,
    setup: Setup,
) -> Vec<(lidarfleet_proto::localisation::LocaliserStatus, f64)> {
    office_run_scraped(localise_args, seconds, setup).await.0
}

/// [`office_run_with`], and the localiser's metrics at the end.
async fn office_run_scraped(
    localise_args: &[&str],
    seconds: u64,
    setup: Setup,
) -> (
    Vec<(lidarfleet_proto::localisation::LocaliserStatus, f64)>,
    String,
) {
    use std::time::{Duration, Instant};

    use common::{free_port, scrape, Process};
    use lidarfleet_bus::{open_session, Metrics, Subscriber, TransportOptions};
    use lidarfleet_proto::{topics, RobotId};

    let (dir, map) = office_map("lidarfleet-office");
    if !setup.unmapped.is_empty() {
        let mut office = OccupancyMap::load(&map).unwrap();
        for &[x0, y0, x1, y1] in &setup.unmapped {
            office.fill_rect(x0, y0, x1, y1, Cell::Unknown);
        }
        office.save(&map).unwrap();
    }
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let session = open_session(&TransportOptions::peer(&[&endpoint], &[]))
        .await
        .unwrap();
    let metrics = Metrics::new("test", "l1");
    let robot = RobotId::new("l1").unwrap();
    let mut poses = Subscriber::declare(&session, &topics::pose(&robot), &metrics)
        .await
        .unwrap();
    let mut truth = Subscriber::declare(&session, &topics::ground_truth(&robot), &metrics)
        .await
        .unwrap();
    // The localiser's relocalisations are printed: which fix a run took says why it went
    // wrong. (The filter names the localiser alone; the other processes log warnings.)
    let node = |process: &str, extra: &[&str]| {
        let mut command = lidarfleet();
        command
            .args([process, "--robot", "l1", "--connect", &endpoint])
            .args(extra)
            .env("LIDARFLEET_LOG", "warn,lidarfleet::nodes::localise=info");
        Process::start(&mut command)
    };
    let fleet_index = setup.fleet_index.to_string();
    let mut sim_args = vec!["--no-lidar3d", "--no-camera", "--fleet-index", &fleet_index];
    let sim_config = dir.join("sim.toml");
    let sim_config = sim_config.to_string_lossy().to_string();
    if !setup.sim_config.is_empty() {
        std::fs::write(&sim_config, setup.sim_config).unwrap();
        sim_args.extend(["--config", &sim_config]);
    }
    if setup.obey_safety {
        sim_args.push("--obey-safety");
    }
    let _sim = node("sim", &sim_args);
    let _preprocess = node("preprocess", &[]);
    let _safety = setup.obey_safety.then(|| node("safety", &[]));
    tokio::time::sleep(Duration::from_secs(setup.localise_after_s)).await;
    let map_arg = map.to_string_lossy().to_string();
    let metrics_port = free_port();
    let metrics_addr = format!("--metrics-addr=127.0.0.1:{metrics_port}");
    // The simulator's walls are its map's occupied cells, hit at their faces.
    let mut args = vec![
        "--map",
        map_arg.as_str(),
        "--walls",
        "at-faces",
        &metrics_addr,
    ];
    args.extend_from_slice(localise_args);
    let _localise = node("localise", &args);
    let mut truths: Vec<(u64, f64, f64)> = Vec::new();
    let mut out = Vec::new();
    let started = Instant::now();
    let mut tell = setup.tell.iter().peekable();
    let mut last_truth = None;
    let mut told = Vec::new();
    while started.elapsed() < Duration::from_secs(seconds) {
        let next_tell = tell.peek().map_or(Duration::from_secs(seconds), |(s, _)| {
            Duration::from_secs(*s)
        });
        tokio::select! {
            _ = tokio::time::sleep_until((started + next_tell).into()), if tell.peek().is_some() => {
                let Some((_, what)) = tell.next() else { continue };
                let [x, y, deg] = match (*what, last_truth) {
                    (Tell::At(pose), _) => pose,
                    (Tell::FromTruth([dx, dy, ddeg]), Some((x, y, yaw))) => {
                        [x + dx, y + dy, f64::to_degrees(yaw) + ddeg]
                    }
                    (Tell::FromTruth(_), None) => panic!("no truth to tell from"),
                };
                let pose = format!("--pose={x},{y},{deg}");
                let mut command = lidarfleet();
                command.args(["set-pose", "--robot", "l1", "--connect", &endpoint, &pose]);
                told.push(Process::start(&mut command));
            }
            received = truth.recv() => {
                let t = received.unwrap().message;
                truths.push((t.header.stamp_ns, t.pose.x_m, t.pose.y_m));
                last_truth = Some((t.pose.x_m, t.pose.y_m, t.pose.yaw_rad));
            }
            received = poses.recv() => {
                let p = received.unwrap().message;
                if let Some(&(_, x, y)) = truths.iter().min_by_key(|(s, _, _)| s.abs_diff(p.header.stamp_ns)) {
                    out.push((p.status, (p.pose.x_m - x).hypot(p.pose.y_m - y)));
                }
            }
        }
    }
    let metrics = scrape(metrics_port).unwrap_or_default();
    let _ = std::fs::remove_dir_all(&dir);
    (out, metrics)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::await_holding_lock)]
async fn the_localiser_tracks_the_simulated_robot_along_the_office_corridor() {
    use lidarfleet_proto::localisation::LocaliserStatus;

    let _serial = common::serial();
    // The route starts at (3.0, 6.0) heading along +x; the localiser is told (3.0, 6.4, 8 deg),
    // known to 0.2 m and 5 deg: across the corridor, and further than a tracked pose may move
    // in one scan (0.3 m), so that taken as exact it would be refused until lost.
    let run = office_run(
        &["--initial-pose", "3.0,6.4,8", "--initial-sigma", "0.2,5"],
        25,
    )
    .await;
    let first = run
        .iter()
        .position(|(s, _)| *s == LocaliserStatus::Tracking)
        .expect("never tracking");
    assert!(
        first < 5
            && run[..first]
                .iter()
                .all(|(s, _)| *s == LocaliserStatus::Initialising),
        "{:?}",
        &run[..first + 1]
    );
    let errors: Vec<f64> = run[first..].iter().map(|(_, e)| *e).collect();
    assert!(errors.len() > 200, "{} poses", errors.len());
    let rmse = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
    let worst = errors.iter().copied().fold(0.0, f64::max);
    println!(
        "{} poses, RMSE {rmse:.3} m, worst {worst:.3} m",
        errors.len()
    );
    // Measured (nineteenth session, debug build, four runs): RMSE 3.2 cm, worst 16 cm, the worst
    // along the corridor, whose walls say nothing of the position along it until a doorway.
    // Each pose is compared with the truth nearest in time (50 Hz: up to 1 cm of it at 1 m/s).
    // The goal is an RMSE of at most 5 cm.
    assert!(rmse < 0.05 && worst < 0.3, "RMSE {rmse} m, worst {worst} m");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::await_holding_lock)]
async fn with_no_initial_pose_the_localiser_finds_the_robot_and_tracks_it() {
    use lidarfleet_proto::localisation::LocaliserStatus;

    let _serial = common::serial();
    // Found at about 25 s, near the stair at the corridor's east end (the corridor alone fits
    // too many places); stopped before the robot, which no safety stops here, drives back
    // through the box on its route at about 38 s.
    let run = office_run(&[], 34).await;
    let first = run
        .iter()
        .position(|(s, _)| *s == LocaliserStatus::Tracking)
        .unwrap_or_else(|| {
            panic!(
                "never relocalised: {:?}",
                &run[run.len().saturating_sub(5)..]
            )
        });
    assert!(
        run[..first]
            .iter()
            .all(|(s, _)| *s == LocaliserStatus::Relocalising),
        "before the first fix the status is Relocalising"
    );
    // Each change of status, with the error then.
    let changes: Vec<String> = run
        .windows(2)
        .enumerate()
        .filter(|(_, w)| w[0].0 != w[1].0)
        .map(|(k, w)| format!("{k}: {:?} {:.2} m", w[1].0, w[1].1))
        .collect();
    println!("status changes: {changes:?}");
    // What the localiser claims: poses published as tracking (a relocalising pose is only the
    // search's current guess, and says so).
    let (after, _, worst) = tracking_errors(&run[first..]);
    println!(
        "relocalised after {first} scans; then {} tracking poses, worst error {worst:.3} m",
        after.len()
    );
    assert!(
        after.len() > 100,
        "{} poses after relocalising",
        after.len()
    );
    assert!(worst < 0.5, "worst error after relocalising {worst} m");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::await_holding_lock)]
async fn a_localiser_told_where_the_robot_is_tracks_it_from_there_and_refuses_a_pose_off_its_map() {
    use lidarfleet_proto::localisation::LocaliserStatus;

    let _serial = common::serial();
    // With no pose the corridor keeps the localiser searching for about 25 s (above). At 4 s
    // it is told a pose outside the map, which it refuses; at 7 s one 0.18 m and 4 deg from
    // the truth, known to 0.2 m and 5 deg (`set-pose`'s default).
    let setup = Setup {
        tell: vec![
            (4, Tell::At([100.0, 100.0, 0.0])),
            (7, Tell::FromTruth([0.15, -0.1, 4.0])),
        ],
        ..Setup::default()
    };
    let (run, metrics) = office_run_scraped(&[], 13, setup).await;
    let first = run
        .iter()
        .position(|(s, _)| *s != LocaliserStatus::Relocalising)
        .unwrap_or_else(|| panic!("never told: {:?}", &run[run.len().saturating_sub(5)..]));
    // Searching until told (the pose off the map changed nothing), then tracking from the
    // pose told, matched across its uncertainty first.
    let tracking = run[first..]
        .iter()
        .position(|(s, _)| *s == LocaliserStatus::Tracking)
        .expect("never tracking after being told");
    assert!(
        tracking < 5
            && run[first..first + tracking]
                .iter()
                .all(|(s, _)| *s == LocaliserStatus::Initialising),
        "{:?}",
        &run[first..first + tracking + 1]
    );
    let (after, rmse, worst) = tracking_errors(&run[first..]);
    println!(
        "told after {first} poses; then {} tracked, RMSE {rmse:.3} m, worst {worst:.3} m",
        after.len()
    );
    assert!(after.len() > 100, "{} poses tracked", after.len());
    assert!(worst < 0.3 && rmse < 0.05, "RMSE {rmse} m, worst {worst} m");
    let count = |name: &str| common::metric(&metrics, name).unwrap_or(0.0);
    assert_eq!(
        count("lidarfleet_localise_initial_poses_total"),
        1.0,
        "{metrics}"
    );
    assert_eq!(
        count("lidarfleet_localise_initial_poses_refused_total"),
        1.0,
        "{metrics}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::await_holding_lock)]
async fn where_the_wheels_slip_the_service_takes_the_imu_and_stays_with_the_robot() {
    let _serial = common::serial();
    // Every 8 m the wheels spin for 2 s and say the robot went 0.5 m further than it did,
    // first heading east along the corridor, where no scan can tell: predicted from the
    // wheels, the pose went 0.5 m ahead there (with `--no-imu` here: worst 0.53 m, RMSE
    // 11 cm; with the IMU 4 cm and 1.4 cm).
    let setup = Setup {
        sim_config: "[odometry.slip]\nevery_m = 8.0\nlength_s = 2.0\nextra_m = 0.5\n",
        ..Setup::default()
    };
    let (run, metrics) = office_run_scraped(
        &["--initial-pose", "3.0,6.0,0", "--initial-sigma", "0.05,1"],
        40,
        setup,
    )
    .await;
    let (tracked, rmse, worst) = tracking_errors(&run);
    let slips = common::metric(&metrics, "lidarfleet_localise_wheel_slips_total").unwrap_or(0.0);
    println!(
        "{} poses tracked, RMSE {rmse:.3} m, worst {worst:.3} m; {slips} slips told",
        tracked.len()
    );
    assert!(tracked.len() > 500, "{} poses tracked", tracked.len());
    assert!(slips >= 2.0, "{metrics}");
    assert!(worst < 0.2 && rmse < 0.05, "RMSE {rmse} m, worst {worst} m");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::await_holding_lock)]
async fn a_robot_turning_on_the_spot_is_not_placed_where_it_is_not() {
    let _serial = common::serial();
    // The second robot's start, by the stair: it drives west, stops at the box (safety), waits,
    // gives up and turns round. With the localiser started 8 s late, its first window of scans
    // is taken during that turn, 15 deg apart on one spot, and was placed with confidence 0.85
    // at (29.27, 5.74), 11.8 m away and turned round, until a fix needed the window to span
    // 3 m of driving. Now it is found once the robot has driven back (at about 35 s).
    let run = office_run_with(
        &[],
        45,
        Setup {
            fleet_index: 1,
            obey_safety: true,
            localise_after_s: 8,
            ..Setup::default()
        },
    )
    .await;
    let (tracked, _, worst) = tracking_errors(&run);
    println!(
        "{} poses, {} tracking, worst {worst:.3} m",
        run.len(),
        tracked.len()
    );
    assert!(worst < 0.5, "a tracked pose {worst} m from the truth");
}

/// Two rooms of the office, one each side of the corridor, left out of the map (as the Intel
/// log's first laps left out rooms they saw only through their doors): with `--extend-map` the
/// robot driving the corridor past their doors draws what it sees of them through the doors,
/// and nothing the map observed changes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[allow(clippy::await_holding_lock)]
async fn rooms_the_map_never_saw_are_drawn_from_what_the_robot_sees_through_their_doors() {
    let _serial = common::serial();
    // The second rooms along the corridor, north and south, with their outer walls (not their
    // corridor walls, nor the walls they share with their neighbours).
    let unmapped = vec![[6.15, 7.65, 11.85, 12.0], [6.15, 0.0, 11.85, 4.85]];
    let out = std::env::temp_dir().join(format!("lidarfleet-grown-{}", std::process::id()));
    std::fs::create_dir_all(&out).unwrap();
    let grown = out.join("grown.yaml");
    let grown_arg = grown.to_string_lossy().to_string();
    let run = office_run_with(
        &[
            "--initial-pose",
            "3.0,6.0,0",
            "--initial-sigma",
            "0,0",
            "--extend-map",
            "--write-extended-map",
            &grown_arg,
        ],
        20,
        Setup {
            unmapped: unmapped.clone(),
            ..Setup::default()
        },
    )
    .await;
    let (tracked, rmse, worst) = tracking_errors(&run);
    let map = OccupancyMap::load(&grown).unwrap();
    let office = lidarfleet_sim::world::office_map();
    let inside = |i: usize, j: usize| {
        let (x, y) = office.cell_centre(i, j);
        unmapped
            .iter()
            .any(|r| x > r[0] && x < r[2] && y > r[1] && y < r[3])
    };
    let cells = || (0..office.height).flat_map(|j| (0..office.width).map(move |i| (i, j)));
    let changed = cells()
        .filter(|&(i, j)| !inside(i, j) && map.get(i, j) != office.get(i, j))
        .count();
    // Within two cells (0.1 m) of an occupied cell of `m`.
    let near = |m: &OccupancyMap, i: usize, j: usize| {
        (i.saturating_sub(2)..=(i + 2).min(m.width - 1)).any(|a| {
            (j.saturating_sub(2)..=(j + 2).min(m.height - 1)).any(|b| m.get(a, b) == Cell::Occupied)
        })
    };
    let drawn: Vec<(usize, usize)> = cells()
        .filter(|&(i, j)| inside(i, j) && map.get(i, j) == Cell::Occupied)
        .collect();
    let astray = drawn.iter().filter(|&&(i, j)| !near(&office, i, j)).count();
    let observed = cells()
        .filter(|&(i, j)| inside(i, j) && map.get(i, j) != Cell::Unknown)
        .count();
    println!(
        "{} poses tracking, RMSE {rmse:.3} m, worst {worst:.3} m; in the rooms, {observed} cells \
         observed, {} drawn occupied, {astray} of them over 0.1 m from a wall; {changed} cells \
         changed outside them",
        tracked.len(),
        drawn.len(),
    );
    let _ = std::fs::remove_dir_all(&out);
    assert!(tracked.len() > 200 && rmse < 0.05 && worst < 0.3);
    assert_eq!(
        changed, 0,
        "the reference map changed where it had observed"
    );
    assert!(
        observed > 1000 && drawn.len() > 50,
        "{observed} observed, {} drawn",
        drawn.len()
    );
    assert!(
        astray * 10 < drawn.len(),
        "{astray} of {} astray",
        drawn.len()
    );
}

/// Of an [`office_run`], the errors of the poses published as tracking (what the localiser
/// claims; a relocalising pose is only the search's current guess, and says so), their root
/// mean square and the worst.
fn tracking_errors(
    run: &[(lidarfleet_proto::localisation::LocaliserStatus, f64)],
) -> (Vec<f64>, f64, f64) {
    let tracked: Vec<f64> = run
        .iter()
        .filter(|(s, _)| *s == lidarfleet_proto::localisation::LocaliserStatus::Tracking)
        .map(|(_, e)| *e)
        .collect();
    let rmse = (tracked.iter().map(|e| e * e).sum::<f64>() / tracked.len().max(1) as f64).sqrt();
    let worst = tracked.iter().copied().fold(0.0, f64::max);
    (tracked, rmse, worst)
}

/// `eval localise-sim`'s JSON figures for a drive of `distance` metres.
fn simulated_drive(extra: &[&str], distance: &str) -> serde_json::Value {
    let text = stdout_of(
        lidarfleet()
            .args(["eval", "localise-sim", "--json", "--distance-m", distance])
            .args(extra),
    );
    println!("{text}");
    last_json(&text)
}

/// [`simulated_drive`] in the Willow Garage world and map; `None` without the shared data.
fn willow_drive(extra: &[&str], distance: &str) -> Option<serde_json::Value> {
    let map = shared_data_dir()?.join("maps/willow-full-0.05.yaml");
    let world = concat!(env!("CARGO_MANIFEST_DIR"), "/worlds/willow.toml");
    let args = [&["--world", world, "--map", map.to_str().unwrap()], extra].concat();
    Some(simulated_drive(&args, distance))
}

#[test]
fn the_default_robot_is_tracked_over_100_m_of_the_willow_garage_map() {
    let Some(figures) = willow_drive(&["--relocalise-every-m", "10"], "100") else {
        return;
    };
    let f = |k: &str| figures[k].as_f64().unwrap();
    // Measured: RMSE 1.0 cm, worst 4.1 cm over 100 m; one scan relocalised with no pose every
    // 10 m, 11 of 11 found, none confidently wrong (the goals: RMSE 5 cm, no
    // divergence, 1 s per relocalisation; the time is a benchmark, not asserted here).
    assert!(f("distance_m") >= 99.0);
    assert!(f("rmse_m") <= 0.05, "RMSE {} m", f("rmse_m"));
    assert!(f("worst_m") < 0.15, "worst {} m", f("worst_m"));
    assert!(f("relocalised_rate") >= 0.8, "{figures}");
    assert_eq!(figures["relocalise_confident_wrong"], 0, "{figures}");
    assert_covariance_says_how_far_off(&figures);
}

/// Grown from its scans, a map that already holds every wall the robot sees tracks as well as
/// before: the unknown cells next to the Willow map's walls once took returns from them and
/// thickened them by a cell (RMSE 10.8 mm and NEES 5.7 over 100 m, against 6.8 mm and 2.6).
/// Measured over 40 m: 6.2 mm, NEES 2.0, grown or not.
#[test]
fn growing_the_willow_map_from_its_own_walls_leaves_the_tracking_as_it_was() {
    let Some(figures) = willow_drive(&["--extend-map"], "40") else {
        return;
    };
    let f = |k: &str| figures[k].as_f64().unwrap();
    assert!(f("map_scans_added") > 1000.0, "{figures}");
    assert!(f("rmse_m") < 0.008, "{figures}");
    assert!(f("nees_mean") < 3.0, "{figures}");
}

/// The published covariance against the simulator's truth: a mean NEES near 3 and most poses
/// within the 95 % bound (measured: Willow 2.8 and 93.8 %, the office 4.1 and 93.5 %; before
/// the scan's points were counted as the fewer independent ones they are, 21.8 and 28.0, with
/// 27.5 % within).
fn assert_covariance_says_how_far_off(figures: &serde_json::Value) {
    let f = |k: &str| figures[k].as_f64().unwrap();
    assert!(
        (1.5..6.0).contains(&f("nees_mean")) && f("nees_within_95") > 0.88,
        "{figures}"
    );
}

/// 260 m: 246 s in, the robot overtakes a person walking beside it past the north door at
/// x = 21 m, who once dragged the pose 0.5 m along the corridor.
#[test]
fn the_default_robot_is_tracked_over_260_m_of_the_built_in_office() {
    let figures = simulated_drive(&[], "260");
    let f = |k: &str| figures[k].as_f64().unwrap();
    // Measured (forty-second session, seed 1): RMSE 1.36 cm, worst 7.5 cm, 99.96 % accepted;
    // the goal is 5 cm. Before a match moved the pose only where its scan had
    // information and a move it could not explain was refused: RMSE 4.5 cm, worst 0.51 m.
    assert!(f("rmse_m") < 0.03, "RMSE {} m", f("rmse_m"));
    assert!(f("worst_m") < 0.15, "worst {} m", f("worst_m"));
    assert!(f("accepted_rate") > 0.9);
    assert_covariance_says_how_far_off(&figures);
}

/// 20 m after each gap the tracker hears neither scans nor odometry for 16 s (a cut link; the
/// service holds such a gap's scans back), and the next scan is predicted by odometry's motion
/// through it: 14-16 m along the office corridor, which its walls leave open.
#[test]
fn after_gaps_in_odometry_the_office_is_tracked_again_once_the_scans_pin_it() {
    let figures = simulated_drive(&["--odometry-gap-every-m", "20"], "200");
    let f = |k: &str| figures[k].as_f64().unwrap();
    // Measured (forty-third session, seeds 1-3): the worst tracking pose of the 5 s after a
    // gap 7.7-17.3 cm off (21-28 cm before the scans after a gap told the pose along a
    // corridor only as far as their likelihood did); published as tracking once the scans pin
    // it, 68 % of those poses (81-93 % before); none 0.3 m off, none lost; NEES 7.3-8.4,
    // 91-92 % within the 95 % bound. (Thirty-ninth session: before that, every pose after a gap
    // was tracking, and their covariance said less: NEES 13-15, 76-79 % within the bound.)
    assert!(f("gaps") >= 4.0, "{figures}");
    assert_eq!(figures["gap_tracking_wrong"], 0, "{figures}");
    assert_eq!(figures["gap_lost"], 0, "{figures}");
    assert!((0.5..0.97).contains(&f("gap_tracking_share")), "{figures}");
    assert!(f("gap_nees_within_95") > 0.8, "{figures}");
}

/// Every 20 m the wheels slip for 2 s. Spinning on one side, odometry turns 15 deg more than
/// the robot: the walls hold the heading. Losing the floor, odometry goes 0.5 m less far than
/// the robot: along the corridor no scan can tell until a doorway or the corridor's end, but
/// then the pose must be found again, not held in a wrong place.
#[test]
fn after_the_wheels_slip_the_scans_put_the_pose_back_where_they_can_tell() {
    let turned = simulated_drive(
        &[
            "--wheel-slip-every-m",
            "20",
            "--wheel-slip-m",
            "0",
            "--wheel-slip-deg",
            "15",
        ],
        "100",
    );
    let f = |figures: &serde_json::Value, k: &str| figures[k].as_f64().unwrap();
    // Measured (forty-fourth session, seeds 1-3): 4 slips, none of the tracking poses from
    // each slip to 5 s after it 0.3 m off, the worst 3.3-3.7 cm, NEES 3.9-4.0 (94 % within
    // the 95 % bound).
    assert!(f(&turned, "slips") >= 4.0, "{turned}");
    assert_eq!(turned["slip_tracking_wrong"], 0, "{turned}");
    assert!(f(&turned, "slip_tracking_worst_m") < 0.1, "{turned}");
    assert!(f(&turned, "slip_nees_within_95") > 0.85, "{turned}");
    let short = simulated_drive(
        &["--wheel-slip-every-m", "20", "--wheel-slip-m", "-0.5"],
        "100",
    );
    // Measured (the same): the worst tracking pose 0.82 m off, where matches had held the pose
    // still at the corridor's east end while the robot drove on, until they had moved it 0.8 m
    // against odometry's metre; before the tracker unpinned the pose on such a disagreement,
    // 2.3 m, found again only as the robot drove back past the place it was held at. Never
    // lost.
    assert!(f(&short, "slip_tracking_worst_m") < 1.2, "{short}");
    assert_eq!(short["slip_lost"], 0, "{short}");
}

/// The Compose test's r2 (robot 1 of the fleet, starting at the corridor's east end) with a
/// gap every 13 m: one gap spans the turn at the east end, and the first scan after it sees a
/// doorway from 0.47 m along the corridor. ICP's solve there stops at the edge of what the
/// beams rule out and claims to know the pose to centimetres; that scan alone pinned the pose
/// 0.47 m off as tracking (NEES 47), as in the Compose runs where r2 was published as tracking
/// 0.29-0.33 m off after its cut. The scans after a gap now tell the pose along their weakest
/// direction only as far as their likelihood does.
#[test]
fn after_a_gap_across_the_turn_r2_is_not_pinned_where_its_scans_only_bound_it() {
    let figures = simulated_drive(
        &["--fleet-index", "1", "--odometry-gap-every-m", "13"],
        "200",
    );
    let f = |k: &str| figures[k].as_f64().unwrap();
    // Measured (forty-third session, seeds 1-3): none of the tracking poses of the 5 s after
    // each of the 7 gaps 0.3 m off, the worst 6.8-15.3 cm, 69 % of those poses tracking,
    // their NEES 2.7 (95-96 % within the 95 % bound). Before: 39 poses 0.3 m off, the
    // worst 0.48 m, NEES 21.1 (seed 1).
    assert!(f("gaps") >= 6.0, "{figures}");
    assert_eq!(figures["gap_tracking_wrong"], 0, "{figures}");
    assert!(f("gap_tracking_worst_m") < 0.2, "{figures}");
    assert_eq!(figures["gap_lost"], 0, "{figures}");
    assert!(f("gap_tracking_share") > 0.5, "{figures}");
    assert!(f("gap_nees_mean") < 4.0, "{figures}");
}

#[test]
fn without_odometry_the_willow_map_is_tracked_and_the_office_corridor_is_not() {
    let Some(willow) = willow_drive(&["--no-odometry"], "30") else {
        return;
    };
    // Measured over 100 m: RMSE 7.0 mm, worst 3.9 cm (with odometry 6.8 mm).
    let rmse = willow["rmse_m"].as_f64().unwrap();
    assert!(rmse < 0.05 && willow["diverged"] == false, "{willow}");
    // The office corridor's walls say nothing of the position along it: without odometry the
    // pose falls behind within seconds (what the service warns of). With odometry the same
    // drive is tracked within 5 cm (the test above), so this also shows the flag takes it away.
    let office = simulated_drive(&["--no-odometry"], "10");
    assert!(office["rmse_m"].as_f64().unwrap() > 0.3, "{office}");
}

#[test]
fn windows_of_scans_in_the_office_corridor_are_never_confidently_placed_at_another_doorway() {
    // The office corridor repeats every 6 m (a door each side per room): a few metres of
    // push-broom scans fit every copy alike, and only its ends tell them apart. Relocalised
    // from the last 6 scans, 1 m apart, every metre of a 40 m drive up the corridor and back.
    let figures = simulated_drive(
        &["--relocalise-every-m", "1", "--relocalise-window", "6"],
        "40",
    );
    // Measured (seed 1): 35 windows, 8 at confidence >= 0.6 (near the corridor's east end),
    // none of them wrong; before the windows were also searched for joined, 2 of 35 were for
    // seed 2 (0.85 and 3 m away along the corridor), and CI's run of the service test above
    // once fixed on a copy 12 m away.
    assert!(
        figures["relocalisations"].as_u64().unwrap() >= 30,
        "{figures}"
    );
    assert!(
        figures["relocalise_confident"].as_u64().unwrap() >= 4,
        "{figures}"
    );
    assert_eq!(figures["relocalise_confident_wrong"], 0, "{figures}");
    // And what the service takes: a confident window confirmed by the next.
    assert!(
        figures["relocalise_confirmed"].as_u64().unwrap() >= 2,
        "{figures}"
    );
    assert_eq!(figures["relocalise_confirmed_wrong"], 0, "{figures}");
}

#[test]
fn a_robot_carried_off_in_the_office_is_said_lost_at_once_and_found_again_where_it_is() {
    // The service's localiser, from no pose, along the office corridor and back; 8 m after its
    // fix its pose is put 2 m and 30 deg from the truth (the robot carried off while tracking,
    // its wheels not turning), with odometry going on as before.
    let figures = simulated_drive(&["--kidnap-every-m", "8"], "60");
    // Measured (thirty-fifth session, seed 1): first fix after 24 m; carried at 32 m, said
    // lost 1.0 m (40 scans) later with no pose published as tracking meanwhile, and found
    // again, right, 22 m after (the corridor repeats every 6 m: windows of it fit every copy).
    // Before the carried localiser's odometry went on from its last reading, its first scan
    // was matched as if the robot could have gone anywhere, and it tracked a place 3 m along
    // the corridor for 4 m (157 poses).
    assert!(figures["kidnaps"].as_u64().unwrap() >= 1, "{figures}");
    assert_eq!(figures["kidnaps_noticed"], figures["kidnaps"], "{figures}");
    assert_eq!(
        figures["kidnap_tracked_wrong_while_carried"], 0,
        "{figures}"
    );
    assert!(
        figures["kidnap_noticed_after_m_worst"].as_f64().unwrap() < 1.5,
        "{figures}"
    );
    assert!(figures["kidnaps_found"].as_u64().unwrap() >= 1, "{figures}");
    // No pose it publishes as tracking is wrong, carried apart, nor any fix it takes.
    assert!(figures["service_fixes"].as_u64().unwrap() >= 2, "{figures}");
    assert_eq!(figures["service_fixes_wrong"], 0, "{figures}");
    assert!(
        figures["service_tracked"].as_u64().unwrap() > 200,
        "{figures}"
    );
    assert_eq!(figures["service_tracked_wrong"], 0, "{figures}");
}

#[test]
fn a_robot_carried_a_little_along_the_corridor_is_tracked_off_only_where_no_scan_can_tell() {
    // The same, carried 0.4 m at 45 deg to the corridor, not turned: tracking pulls the pose
    // back across the corridor at once, but along it the walls say nothing until the next
    // doorway. Measured (thirty-seventh session, seed 1): 3 carryings, each tracked back
    // within 3.4 m; 113 poses 0.30-0.33 m off published as tracking meanwhile, 106 of them at
    // poses where the scan is at least as likely as at the truth. The other 7 are the first
    // scans after the carrying, as tracking pulls the pose back across the corridor.
    let figures = simulated_drive(
        &[
            "--kidnap-every-m",
            "8",
            "--kidnap-m",
            "0.4",
            "--kidnap-deg",
            "0",
        ],
        "60",
    );
    let count = |k: &str| figures[k].as_u64().unwrap();
    assert!(count("kidnaps") >= 2, "{figures}");
    assert_eq!(count("kidnaps_tracked_back"), count("kidnaps"), "{figures}");
    // A pose the scans say is worse than the truth is not held: at most the first few scans
    // after each carrying.
    assert!(
        count("kidnap_tracked_wrong_while_carried")
            <= count("kidnap_tracked_wrong_as_likely") + 4 * count("kidnaps"),
        "{figures}"
    );
    assert_eq!(count("service_fixes_wrong"), 0, "{figures}");
    assert_eq!(count("service_tracked_wrong"), 0, "{figures}");
}

/// The localise service refuses a map it cannot use before doing anything else: it exits with an
/// error naming the file and, where one is to blame, the field.
#[test]
fn the_localiser_refuses_a_bad_map_naming_the_file_and_field() {
    let dir = std::env::temp_dir().join(format!("lidarfleet-badmap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let write = |name: &str, text: &[u8]| {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        path
    };
    let good_header = "resolution: 0.05\norigin: [0.0, 0.0, 0.0]\n";
    // A 4 x 4 PGM cut short after 5 of its 16 pixels.
    let truncated = write("short.pgm", b"P5\n4 4\n255\n\xfe\xfe\xfe\xfe\xfe");
    let cases = [
        (dir.join("absent.yaml"), vec!["absent.yaml"]),
        (
            write(
                "no-image.yaml",
                format!("image: missing.pgm\n{good_header}").as_bytes(),
            ),
            vec!["missing.pgm"],
        ),
        (
            write(
                "mode.yaml",
                format!("image: short.pgm\n{good_header}mode: fancy\n").as_bytes(),
            ),
            vec!["mode.yaml", "mode"],
        ),
        (
            write(
                "field.yaml",
                format!("image: short.pgm\n{good_header}colour: blue\n").as_bytes(),
            ),
            vec!["field.yaml", "colour"],
        ),
        (
            write(
                "truncated.yaml",
                format!("image: short.pgm\n{good_header}").as_bytes(),
            ),
            vec![truncated.file_name().unwrap().to_str().unwrap()],
        ),
    ];
    for (map, expected) in cases {
        let output = lidarfleet()
            .args([
                "localise",
                "--map",
                map.to_str().unwrap(),
                "--initial-pose",
                "0,0,0",
            ])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{} was accepted", map.display());
        for word in expected {
            assert!(
                stderr.contains(word),
                "{}: the error does not name {word:?}: {stderr}",
                map.display()
            );
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
