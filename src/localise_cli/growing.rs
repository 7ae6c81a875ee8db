//! `--extend-map` in the evaluations: the map grown by the scans localised in it.

use std::time::Instant;

use lidarfleet_formats::rosmap::OccupancyMap;
use lidarfleet_localise::field::{DistanceField, Walls};
use lidarfleet_localise::mapping::{GrowthParams, MapExtension, MapParams, PosedScan};
use lidarfleet_proto::localisation::Pose2;

use super::{quantile, sorted};

/// `--extend-map`: the map grown by the scans localised in it, and the distance field matched
/// against rebuilt from it as it grows, as the service's `--extend-map` does. The search over
/// the whole map (`--track`'s relocalisation) keeps to the reference map: with its pyramid
/// rebuilt from the grown map as well, `--track` on the half split took a wrong fix (3 of 351
/// tracking poses wrong, against 1 of 349).
pub(super) struct Growing {
    extension: MapExtension,
    walls: Walls,
    /// What scans are matched against: the map as grown at the last rebuild.
    pub(super) field: DistanceField,
    /// Milliseconds to offer a scan (ray cast when taken), and to rebuild the field.
    offer_ms: Vec<f64>,
    rebuild_ms: Vec<f64>,
}

impl Growing {
    pub(super) fn new(map: &OccupancyMap, walls: Walls) -> Self {
        Self {
            extension: MapExtension::new(
                map.clone(),
                MapParams::default(),
                GrowthParams::default(),
            ),
            walls,
            field: DistanceField::with_walls(map, 1.0, walls),
            offer_ms: Vec::new(),
            rebuild_ms: Vec::new(),
        }
    }

    /// `scan` localised at `pose` with `covariance`: added if that is known well enough, and
    /// the map rebuilt once it is due.
    pub(super) fn offer(&mut self, scan: &PosedScan, pose: Pose2, covariance: &[f64; 9]) {
        let localised = PosedScan {
            pose,
            ..scan.clone()
        };
        let t0 = Instant::now();
        let taken = self.extension.offer(&localised, covariance);
        self.offer_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        if !taken || !self.extension.rebuild_due() {
            return;
        }
        let t0 = Instant::now();
        self.field = DistanceField::with_walls(&self.extension.map(), 1.0, self.walls);
        self.extension.rebuilt();
        self.rebuild_ms.push(t0.elapsed().as_secs_f64() * 1e3);
    }

    pub(super) fn report(&self, figures: &mut serde_json::Value) {
        let median = |v: &[f64]| quantile(&sorted(v.to_vec()), 0.5);
        let (offer, rebuild) = (median(&self.offer_ms), median(&self.rebuild_ms));
        println!(
            "map grown by {} of the localised scans (what they saw where it was unknown), {offer:.3} ms a scan offered, rebuilt {} times, {rebuild:.1} ms a rebuild (medians)",
            self.extension.scans(),
            self.rebuild_ms.len(),
        );
        figures["map_scans_added"] = self.extension.scans().into();
        figures["map_rebuilds"] = self.rebuild_ms.len().into();
        figures["ms_per_map_offer_median"] = offer.into();
        figures["ms_per_map_rebuild_median"] = rebuild.into();
    }
}
