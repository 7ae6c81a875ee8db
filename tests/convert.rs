//! `lidarfleet convert` on the real data: what it writes reads back with the expected counts.

#![allow(clippy::unwrap_used)]

mod common;

use common::lidarfleet;
use lidarfleet_formats::{csv, pcd, shared_data_dir};

fn temp(name: &str) -> std::path::PathBuf {
    let dir =
        std::env::temp_dir().join(format!("lidarfleet-convert-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn vlp16_raw_becomes_one_pcd_per_revolution() {
    let Some(data) = shared_data_dir() else {
        return;
    };
    let out = temp("vlp16");
    let status = lidarfleet()
        .arg("convert")
        .arg(data.join("vlp16/recording.bin"))
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let mut files: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    // velodyne-decoder splits this recording into 14 revolutions, the first of 15,798 points.
    assert_eq!(files.len(), 14);
    let first = pcd::read(&std::fs::read(&files[0]).unwrap()).unwrap();
    assert_eq!(first.points.len(), 15_798);
    std::fs::remove_dir_all(&out).unwrap();
}

#[test]
fn a_vlp16_capture_converts_like_the_raw_payloads() {
    let Some(data) = shared_data_dir() else {
        return;
    };
    let raw = std::fs::read(data.join("vlp16/recording.bin")).unwrap();
    let payloads: Vec<&[u8]> = raw.chunks(1206).collect();
    let dir = temp("pcap");
    std::fs::create_dir_all(&dir).unwrap();
    let capture = dir.join("recording.pcap");
    std::fs::write(
        &capture,
        lidarfleet_formats::pcap::write_udp_capture(
            &payloads,
            2368,
            1_600_000_000_000_000_000,
            1_327_000,
        ),
    )
    .unwrap();
    let out = dir.join("clouds");
    assert!(lidarfleet()
        .arg("convert")
        .arg(&capture)
        .arg(&out)
        .status()
        .unwrap()
        .success());
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 14);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn kitti_becomes_pcd_and_carmen_becomes_csv() {
    let Some(data) = shared_data_dir() else {
        return;
    };
    let dir = temp("kitti");
    std::fs::create_dir_all(&dir).unwrap();
    let cloud = dir.join("000000.pcd");
    assert!(lidarfleet()
        .arg("convert")
        .arg(data.join("kitti/000000.bin"))
        .arg(&cloud)
        .status()
        .unwrap()
        .success());
    assert_eq!(
        pcd::read(&std::fs::read(&cloud).unwrap())
            .unwrap()
            .points
            .len(),
        124_668
    );
    let scans = dir.join("intel.csv");
    assert!(lidarfleet()
        .arg("convert")
        .arg(data.join("intel-lab/intel.flaser.log"))
        .arg(&scans)
        .status()
        .unwrap()
        .success());
    let text = std::fs::read_to_string(&scans).unwrap();
    let rows: Vec<csv::ScanRow> = csv::read(&text).collect::<Result<_, _>>().unwrap();
    assert_eq!(rows.len(), 910);
    assert!(rows
        .iter()
        .all(|r| r.ranges_m.len() == 180 && r.pose.is_some()));
    // 81.83 m is the SICK's "no return": written as inf.
    assert!(rows
        .iter()
        .flat_map(|r| &r.ranges_m)
        .any(|r| r.is_infinite()));
    std::fs::remove_dir_all(&dir).unwrap();
}
