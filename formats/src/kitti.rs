//! KITTI Velodyne scans (`.bin`): little-endian f32 `x y z reflectance` per point, metres, in the
//! sensor frame (x forward, y left, z up), no header.

use lidarfleet_proto::sensors::{Point, PointLabel};
use thiserror::Error;

const POINT_BYTES: usize = 16;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum KittiError {
    #[error("{len} bytes is not a whole number of 16-byte points: {trailing} bytes left over at offset {offset}")]
    Truncated {
        len: usize,
        trailing: usize,
        offset: usize,
    },
    #[error("point {index} (offset {offset}) has a non-finite coordinate")]
    NotFinite { index: usize, offset: usize },
}

/// The points of one scan; ring 0, unlabelled.
pub fn parse(bytes: &[u8]) -> Result<Vec<Point>, KittiError> {
    let trailing = bytes.len() % POINT_BYTES;
    if trailing != 0 {
        return Err(KittiError::Truncated {
            len: bytes.len(),
            trailing,
            offset: bytes.len() - trailing,
        });
    }
    bytes
        .chunks_exact(POINT_BYTES)
        .enumerate()
        .map(|(index, chunk)| {
            let f = |k: usize| {
                f32::from_le_bytes([
                    chunk[4 * k],
                    chunk[4 * k + 1],
                    chunk[4 * k + 2],
                    chunk[4 * k + 3],
                ])
            };
            let (x, y, z) = (f(0), f(1), f(2));
            if !(x.is_finite() && y.is_finite() && z.is_finite()) {
                return Err(KittiError::NotFinite {
                    index,
                    offset: index * POINT_BYTES,
                });
            }
            Ok(Point {
                x_m: x,
                y_m: y,
                z_m: z,
                intensity: f(3),
                ring: 0,
                label: PointLabel::Unlabelled,
            })
        })
        .collect()
}

/// The bytes of a scan, as KITTI writes them.
pub fn write(points: &[Point]) -> Vec<u8> {
    points
        .iter()
        .flat_map(|p| [p.x_m, p.y_m, p.z_m, p.intensity])
        .flat_map(f32::to_le_bytes)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_real_scan_reads_exactly() {
        let Some(dir) = crate::shared_data_dir() else {
            return;
        };
        let points = parse(&std::fs::read(dir.join("kitti/000000.bin")).unwrap()).unwrap();
        assert_eq!(points.len(), 124_668);
        let (first, last) = (points[0], points[points.len() - 1]);
        assert_eq!(
            [first.x_m, first.y_m, first.z_m, first.intensity],
            [52.897_94, 0.022_989_739, 1.997_994_5, 0.08]
        );
        assert_eq!(
            [last.x_m, last.y_m, last.z_m, last.intensity],
            [4.092_375_3, -1.507_196_2, -1.895_561_1, 0.0]
        );
    }

    #[test]
    fn a_cut_file_and_nan_are_named() {
        let bytes = write(
            &[Point {
                x_m: 1.0,
                y_m: 2.0,
                z_m: 3.0,
                intensity: 0.5,
                ring: 0,
                label: PointLabel::Unlabelled,
            }; 3],
        );
        assert_eq!(parse(&bytes).unwrap().len(), 3);
        assert_eq!(
            parse(&bytes[..40]),
            Err(KittiError::Truncated {
                len: 40,
                trailing: 8,
                offset: 32
            })
        );
        let mut nan = bytes.clone();
        nan[20..24].copy_from_slice(&f32::NAN.to_le_bytes());
        assert_eq!(
            parse(&nan),
            Err(KittiError::NotFinite {
                index: 1,
                offset: 16
            })
        );
    }
}
