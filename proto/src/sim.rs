//! Simulator ground truth. Published on its own key ([`crate::keys::ground_truth`]) so that no
//! perception process can read it by accident; only evaluation does.

use serde::{Deserialize, Serialize};

use crate::codec::{finite, Message, MessageKind};
use crate::header::Header;
use crate::localisation::Pose2;

/// Where the simulated robot really is, in the map frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundTruthPose {
    pub header: Header,
    pub pose: Pose2,
    pub linear_mps: f64,
    pub angular_radps: f64,
}

impl Message for GroundTruthPose {
    const KIND: MessageKind = MessageKind::GroundTruthPose;
    fn header(&self) -> &Header {
        &self.header
    }
    fn validate(&self) -> Result<(), String> {
        self.header.validate()?;
        finite(
            "ground truth",
            &[
                self.pose.x_m,
                self.pose.y_m,
                self.pose.yaw_rad,
                self.linear_mps,
                self.angular_radps,
            ],
        )
    }
}
