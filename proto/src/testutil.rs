//! One valid example of every message, for round-trip and fuzz tests.

use crate::header::{Frame, Header};
use crate::localisation::{InitialPose, LocaliserStatus, Pose2, PoseEstimate};
use crate::safety::{
    Alert, Hazard, HazardKind, HazardList, InputAge, OrientedBox, SafetyDecision, SafetyState,
    Severity,
};
use crate::sensors::{
    CameraDetections, CameraIntrinsics, Detection, ImageBox, Imu, LaserScan, Point, PointCloud,
    PointLabel, Pose3, WheelOdometry,
};
use crate::sensors::{ServoAngle, Vibration};
use crate::sim::GroundTruthPose;

pub fn header() -> Header {
    Header::new("r1", "lidar/front", 12, 1_765_000_000_123_456_789)
}

pub fn scan() -> LaserScan {
    LaserScan {
        header: header(),
        angle_min_rad: -2.356,
        angle_increment_rad: 0.004363,
        time_increment_s: 1.0 / 40.0 / 1440.0,
        range_min_m: 0.1,
        range_max_m: 30.0,
        ranges_m: vec![0.815, 1.5, f32::INFINITY, 0.01, 29.9],
        intensities: vec![100.0, 90.0, 0.0, 5.0, 1.0],
    }
}

pub fn cloud() -> PointCloud {
    let point = |i: u16| Point {
        x_m: f32::from(i) * 0.1,
        y_m: -1.0,
        z_m: 0.25,
        intensity: 12.0,
        ring: i % 16,
        label: if i.is_multiple_of(2) {
            PointLabel::Ground
        } else {
            PointLabel::Obstacle
        },
    };
    PointCloud {
        header: header(),
        frame: Frame::Sensor,
        points: (0..100).map(point).collect(),
    }
}

pub fn imu() -> Imu {
    Imu {
        header: header(),
        linear_acceleration_mps2: [0.01, -0.02, 9.81],
        angular_velocity_radps: [0.0, 0.0, 0.3],
    }
}

pub fn odometry() -> WheelOdometry {
    WheelOdometry {
        header: header(),
        x_m: 1.0,
        y_m: 2.0,
        yaw_rad: 0.5,
        linear_mps: 0.8,
        angular_radps: -0.1,
    }
}

pub fn detections() -> CameraDetections {
    CameraDetections {
        header: header(),
        intrinsics: CameraIntrinsics {
            fx_px: 600.0,
            fy_px: 600.0,
            cx_px: 320.0,
            cy_px: 240.0,
            width_px: 640,
            height_px: 480,
        },
        camera_in_base: Pose3 {
            translation_m: [0.2, 0.0, 1.0],
            rotation_xyzw: [-0.5, 0.5, -0.5, 0.5],
        },
        detections: vec![Detection {
            class: "person".into(),
            score: 0.9,
            image_box: ImageBox {
                u_min_px: 100.0,
                v_min_px: 50.0,
                u_max_px: 180.0,
                v_max_px: 400.0,
            },
        }],
    }
}

pub fn pose() -> PoseEstimate {
    PoseEstimate {
        header: header(),
        frame: Frame::Map,
        pose: Pose2 {
            x_m: 3.0,
            y_m: -1.0,
            yaw_rad: 0.1,
        },
        covariance: [0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.001],
        match_quality: 0.93,
        status: LocaliserStatus::Tracking,
    }
}

pub fn initial_pose() -> InitialPose {
    InitialPose {
        header: header(),
        frame: Frame::Map,
        pose: Pose2 {
            x_m: 3.0,
            y_m: 6.0,
            yaw_rad: 0.1,
        },
        sigma: [0.2, 0.2, 0.09],
    }
}

pub fn hazard() -> Hazard {
    Hazard {
        kind: HazardKind::Obstacle,
        bounding_box: OrientedBox {
            center_m: [1.2, 0.2, 0.15],
            size_m: [0.225, 0.08, 0.3],
            yaw_rad: 0.0,
        },
        distance_m: 1.1,
        in_path: true,
    }
}

pub fn safety_state() -> SafetyState {
    SafetyState {
        header: header(),
        decision: SafetyDecision::Slow,
        speed_limit_mps: 0.4,
        reason: "obstacle 1.1 m ahead in path".into(),
        nearest_hazard: Some(hazard()),
        input_ages: vec![
            InputAge {
                input: "lidar/front/cloud".into(),
                age_ms: Some(12.5),
            },
            InputAge {
                input: "odom".into(),
                age_ms: None,
            },
        ],
    }
}

pub fn hazards() -> HazardList {
    HazardList {
        header: header(),
        hazards: vec![hazard(), hazard()],
    }
}

pub fn alert() -> Alert {
    Alert {
        header: header(),
        severity: Severity::Warning,
        text: "1 object in path. Object 1: 30 cm high.".into(),
    }
}

pub fn truth() -> GroundTruthPose {
    GroundTruthPose {
        header: header(),
        pose: Pose2 {
            x_m: 1.0,
            y_m: 2.0,
            yaw_rad: 3.0,
        },
        linear_mps: 1.0,
        angular_radps: 0.0,
    }
}

pub fn vibration() -> Vibration {
    Vibration {
        header: header(),
        window_s: 2.0,
        samples: 200,
        vertical_accel_mean_mps2: 9.81,
        vertical_accel_std_mps2: 0.31,
    }
}

pub fn servo() -> ServoAngle {
    ServoAngle {
        header: header(),
        tilt_rad: 0.4,
    }
}
