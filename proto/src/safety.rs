//! Safety outputs: the go / slow / stop decision, the hazards behind it, and plain-word alerts.

use serde::{Deserialize, Serialize};

use crate::codec::{finite, finite32, Message, MessageKind};
use crate::header::Header;

/// What the robot may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SafetyDecision {
    Go,
    /// Drive no faster than the state's `speed_limit_mps`.
    Slow,
    Stop,
}

/// How old one input of the safety process is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InputAge {
    /// The input's stream, for example `lidar/front/cloud`.
    pub input: String,
    /// Time since its last message was acquired, or `None` if none has arrived yet.
    pub age_ms: Option<f32>,
}

/// The safety process's verdict, published at a fixed rate whether or not input arrived.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafetyState {
    pub header: Header,
    pub decision: SafetyDecision,
    /// Highest speed the robot can stop from before the nearest in-path hazard.
    pub speed_limit_mps: f32,
    /// Why, in words: `stale input lidar/front/cloud (180 ms > 100 ms)`.
    pub reason: String,
    pub nearest_hazard: Option<Hazard>,
    pub input_ages: Vec<InputAge>,
}

impl Message for SafetyState {
    const KIND: MessageKind = MessageKind::SafetyState;
    fn header(&self) -> &Header {
        &self.header
    }
    fn validate(&self) -> Result<(), String> {
        self.header.validate()?;
        finite32("speed_limit_mps", self.speed_limit_mps)?;
        if self.speed_limit_mps < 0.0 {
            return Err(format!(
                "speed_limit_mps {} is negative",
                self.speed_limit_mps
            ));
        }
        if self.decision == SafetyDecision::Stop && self.speed_limit_mps != 0.0 {
            return Err("a stop must carry a speed limit of 0".into());
        }
        if let Some(hazard) = &self.nearest_hazard {
            hazard.validate()?;
        }
        Ok(())
    }
}

/// What kind of hazard.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum HazardKind {
    /// Something standing above the ground band.
    Obstacle,
    /// A dip below the ground band.
    Hole,
    /// Missing floor along the floor line: a stair or drop going down.
    StairDown,
    StairUp,
    /// A step of a few centimetres: curb, doorstep.
    Curb,
}

/// A box with a heading, in the robot's base frame: `size_m` is (length along `yaw_rad`, width,
/// height), centred on `center_m`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OrientedBox {
    pub center_m: [f64; 3],
    pub size_m: [f64; 3],
    pub yaw_rad: f64,
}

/// One hazard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hazard {
    pub kind: HazardKind,
    pub bounding_box: OrientedBox,
    /// Distance from the robot's front to the nearest point of the hazard along the path.
    pub distance_m: f64,
    /// Whether it lies inside the driving corridor.
    pub in_path: bool,
}

impl Hazard {
    fn validate(&self) -> Result<(), String> {
        finite("hazard.bounding_box.center_m", &self.bounding_box.center_m)?;
        finite("hazard.bounding_box.size_m", &self.bounding_box.size_m)?;
        finite(
            "hazard.distance_m",
            &[self.distance_m, self.bounding_box.yaw_rad],
        )?;
        if self.bounding_box.size_m.iter().any(|s| *s < 0.0) {
            return Err("hazard.bounding_box.size_m has a negative side".into());
        }
        Ok(())
    }
}

/// Every hazard seen in one labelled cloud.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HazardList {
    pub header: Header,
    pub hazards: Vec<Hazard>,
}

impl Message for HazardList {
    const KIND: MessageKind = MessageKind::HazardList;
    fn header(&self) -> &Header {
        &self.header
    }
    fn validate(&self) -> Result<(), String> {
        self.header.validate()?;
        self.hazards.iter().try_for_each(Hazard::validate)
    }
}

/// How urgent an alert is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Severity {
    Info,
    Warning,
    Critical,
}

/// A sentence for a person: "2 objects in path. Object 1: 30 cm high, 120 cm ahead, ...".
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alert {
    pub header: Header,
    pub severity: Severity,
    pub text: String,
}

impl Message for Alert {
    const KIND: MessageKind = MessageKind::Alert;
    fn header(&self) -> &Header {
        &self.header
    }
    fn validate(&self) -> Result<(), String> {
        self.header.validate()?;
        if self.text.len() > 4096 {
            return Err(format!(
                "alert text of {} bytes exceeds 4096",
                self.text.len()
            ));
        }
        Ok(())
    }
}
