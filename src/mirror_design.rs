//! `lidarfleet mirror-design`: solves the orientation of flat mirrors that fold a 3D LiDAR's
//! rays onto the floor ahead (DESIGN.md section 5), and prints the mirror size and floor area
//! each gives, with the `[[mirrors]]` configuration the preprocess service reads.

use anyhow::Context;
use clap::Args;
use lidarfleet_preprocess::mirror::{design, Design, DesignSpec};

#[derive(Debug, Args)]
pub struct MirrorDesignArgs {
    /// The LiDAR's optical centre above the floor.
    #[arg(long, default_value_t = 310.0)]
    pub height_mm: f64,
    /// Laser elevations, ring 0 first (default: Velodyne VLP-16, -15 to +15 deg in 2 deg steps).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub elevations_deg: Vec<f64>,
    /// Lasers meant to use the mirrors (default: all).
    #[arg(long, value_delimiter = ',')]
    pub rings: Vec<u16>,
    /// Azimuth of each mirror, one design per value (default: two mirrors behind, at +-135).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    pub azimuth_deg: Vec<f64>,
    /// Distance at which the highest laser meets the mirror.
    #[arg(long, default_value_t = 250.0)]
    pub distance_mm: f64,
    /// Half the azimuth window each mirror covers.
    #[arg(long, default_value_t = 25.0)]
    pub half_span_deg: f64,
    /// Where the highest laser's folded ray lands ahead of the sensor (default: the nearest
    /// floor point the LiDAR sees directly).
    #[arg(long)]
    pub target_x_mm: Option<f64>,
    /// One JSON object per mirror instead of the table and TOML.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: MirrorDesignArgs) -> anyhow::Result<()> {
    let elevations_deg = if args.elevations_deg.is_empty() {
        (0..16).map(|i| -15.0 + 2.0 * f64::from(i)).collect()
    } else {
        args.elevations_deg.clone()
    };
    let azimuths = if args.azimuth_deg.is_empty() {
        vec![135.0, -135.0]
    } else {
        args.azimuth_deg.clone()
    };
    for azimuth_deg in azimuths {
        let spec = DesignSpec {
            height_m: args.height_mm / 1e3,
            elevations_deg: elevations_deg.clone(),
            rings: args.rings.clone(),
            azimuth_deg,
            distance_m: args.distance_mm / 1e3,
            half_span_deg: args.half_span_deg,
            target_x_m: args.target_x_mm.map(|x| x / 1e3),
        };
        let solved = design(&spec).with_context(|| format!("mirror at {azimuth_deg} deg"))?;
        if args.json {
            println!("{}", json(&solved));
        } else {
            print!("{}", report(azimuth_deg, &solved));
        }
    }
    Ok(())
}

fn mm(v: f64) -> f64 {
    (v * 1e4).round() / 10.0
}

fn json(d: &Design) -> serde_json::Value {
    let floor = d.floor.map(|f| {
        serde_json::json!({
            "x_min_mm": mm(f.x_min_m), "x_max_mm": mm(f.x_max_m),
            "y_min_mm": mm(f.y_min_m), "y_max_mm": mm(f.y_max_m),
            "area_m2": (f.area_m2 * 1e4).round() / 1e4,
        })
    });
    serde_json::json!({
        "name": d.config.name,
        "pitch_deg": (d.pitch_deg * 100.0).round() / 100.0,
        "yaw_deg": (d.yaw_deg * 100.0).round() / 100.0,
        "normal": d.plane.normal.as_slice(),
        "offset_mm": mm(d.plane.offset_m),
        "centre_mm": d.centre_m.iter().map(|v| mm(*v)).collect::<Vec<_>>(),
        "width_mm": mm(d.width_m),
        "height_mm": mm(d.height_m),
        "reflective_area_cm2": (d.reflective_area_m2 * 1e5).round() / 10.0,
        "nearest_direct_floor_mm": mm(d.nearest_direct_floor_m),
        "rings_on_floor": d.rings_on_floor,
        "floor": floor,
    })
}

fn report(azimuth_deg: f64, d: &Design) -> String {
    let mut out = format!("## Mirror at {azimuth_deg} deg\n\n");
    let c = &d.centre_m;
    out += &format!(
        "normal: pitch {:.2} deg, yaw {:.2} deg; plane {:.1} mm from the sensor\n",
        d.pitch_deg,
        d.yaw_deg,
        d.plane.offset_m * 1e3
    );
    out += &format!(
        "mirror: centre ({:.1}, {:.1}, {:.1}) mm, {:.1} x {:.1} mm, reflective area {:.1} cm2\n",
        c.x * 1e3,
        c.y * 1e3,
        c.z * 1e3,
        d.width_m * 1e3,
        d.height_m * 1e3,
        d.reflective_area_m2 * 1e4
    );
    out += &format!(
        "nearest floor seen directly: {:.1} mm ahead; the highest laser's folded ray lands at ({:.1}, {:.1}) mm\n",
        d.nearest_direct_floor_m * 1e3,
        d.target_m.x * 1e3,
        d.target_m.y * 1e3
    );
    match d.floor {
        Some(f) => {
            out += &format!(
                "floor through the mirror: x {:.0} to {:.0} mm, y {:.0} to {:.0} mm, {:.3} m2, lasers {:?}\n",
                f.x_min_m * 1e3,
                f.x_max_m * 1e3,
                f.y_min_m * 1e3,
                f.y_max_m * 1e3,
                f.area_m2,
                d.rings_on_floor
            );
        }
        None => out += "no folded ray reaches the floor: lower the target or move the mirror\n",
    }
    let cfg = &d.config;
    out += &format!(
        "\n```toml\n[[mirrors]]\nname = {:?}\npoint_m = [{:.5}, {:.5}, {:.5}]\nnormal = [{:.6}, {:.6}, {:.6}]\nrings = {:?}\nazimuth_min_deg = {:.2}\nazimuth_max_deg = {:.2}\n```\n\n",
        cfg.name,
        cfg.point_m[0],
        cfg.point_m[1],
        cfg.point_m[2],
        cfg.normal[0],
        cfg.normal[1],
        cfg.normal[2],
        cfg.rings,
        cfg.azimuth_min_deg,
        cfg.azimuth_max_deg
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use lidarfleet_preprocess::cloud3d::{Cloud3d, Cloud3dConfig};

    #[test]
    fn the_printed_toml_is_a_preprocess_config_with_the_same_mirror() {
        let spec = DesignSpec {
            height_m: 0.31,
            elevations_deg: (0..16).map(|i| -15.0 + 2.0 * f64::from(i)).collect(),
            rings: vec![0, 1, 2, 3],
            azimuth_deg: -135.0,
            distance_m: 0.25,
            half_span_deg: 25.0,
            target_x_m: None,
        };
        let solved = design(&spec).unwrap();
        let text = report(-135.0, &solved);
        let toml_block = text
            .split("```toml\n")
            .nth(1)
            .unwrap()
            .split("```")
            .next()
            .unwrap();
        let config: Cloud3dConfig = toml::from_str(&format!("z_m = 0.31\n{toml_block}")).unwrap();
        assert_eq!(config.mirrors.len(), 1);
        let parsed = &config.mirrors[0];
        assert_eq!(parsed.rings, vec![0, 1, 2, 3]);
        for (a, b) in parsed.normal.iter().zip(solved.plane.normal.iter()) {
            assert!((a - b).abs() < 1e-5);
        }
        Cloud3d::new(config).unwrap();
        let line = json(&solved);
        assert!(line["reflective_area_cm2"].as_f64().unwrap() > 0.0);
    }
}
