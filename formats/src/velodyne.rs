//! Velodyne VLP-16 data packets (VLP-16 User Manual, 63-9243 Rev E, chapter 9).
//!
//! A data packet is the 1206-byte UDP payload sent to port 2368: 12 data blocks of 100 bytes
//! (flag `0xFFEE`, azimuth in hundredths of a degree, 32 returns of distance in 2 mm units and
//! calibrated reflectivity), a 4-byte timestamp (microseconds past the hour), the return mode
//! (0x37 strongest, 0x38 last, 0x39 dual) and the product id (0x22 for the VLP-16).
//!
//! Each block holds two firing sequences of the 16 lasers. A laser fires every 2.304 us and a
//! sequence lasts 55.296 us; the azimuth of each firing is the block's azimuth advanced by the
//! packet's mean rotation rate over the firing's delay, rounded to 0.01 deg as the ROS driver
//! does. Points use the ROS axes: x forward (azimuth 0), y left, z up; each laser's vertical
//! offset from the optical centre (manual table 9-1) is added to z.
//!
//! [`RevolutionAssembler`] groups whole packets into revolutions: a revolution ends with the
//! packet whose last azimuth wraps past the azimuth where the revolution began, once it has
//! covered more than half a turn. This is the rule of the `velodyne-decoder` package, against
//! which the decoder is tested point for point on the real recording in `../shared/data`.

use lidarfleet_proto::sensors::{Point, PointLabel};
use thiserror::Error;

/// Bytes in a data packet's UDP payload.
pub const PACKET_BYTES: usize = 1206;
/// The UDP port VLP-16s send data packets to.
pub const DATA_PORT: u16 = 2368;
const BLOCKS: usize = 12;
const BLOCK_BYTES: usize = 100;
const RETURNS_PER_BLOCK: usize = 32;
const LASERS: usize = 16;
const BLOCK_FLAG: u16 = 0xEEFF;
const FIRING_US: f64 = 2.304;
const SEQUENCE_US: f64 = 55.296;
/// Elevation of laser `i` in degrees, as fired (VLP-16 manual table 9-1).
pub const ELEVATIONS_DEG: [f64; LASERS] = [
    -15.0, 1.0, -13.0, 3.0, -11.0, 5.0, -9.0, 7.0, -7.0, 9.0, -5.0, 11.0, -3.0, 13.0, -1.0, 15.0,
];

/// Vertical offset of each laser's origin from the sensor's optical centre, in millimetres (VLP-16
/// manual table 9-1): `z = range * sin(elevation) + offset`.
pub const VERTICAL_CORRECTION_MM: [f32; LASERS] = [
    11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1, 5.1, -6.6, 3.7, -8.1, 2.2, -9.7, 0.7, -11.2,
];

/// Which returns a packet carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReturnMode {
    Strongest,
    Last,
    /// Blocks come in pairs at the same azimuth: even blocks the last return, odd the strongest
    /// (or the second strongest, when the strongest is also the last).
    Dual,
}

/// Why a payload is not a VLP-16 data packet. Every variant names the packet's position in its
/// stream (`packet`) so that a user can find it in the capture.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum PacketError {
    #[error("packet {packet}: {len} bytes, a VLP-16 data packet has {PACKET_BYTES}")]
    WrongSize { packet: u64, len: usize },
    #[error("packet {packet}: block {block} starts with {flag:#06x}, not the 0xffee block flag")]
    BadBlockFlag {
        packet: u64,
        block: usize,
        flag: u16,
    },
    #[error("packet {packet}: block {block} azimuth {azimuth} is not below 36000")]
    BadAzimuth {
        packet: u64,
        block: usize,
        azimuth: u16,
    },
    #[error("packet {packet}: product id {id:#04x} is not a VLP-16 (0x22)")]
    WrongProduct { packet: u64, id: u8 },
    #[error("packet {packet}: return mode {mode:#04x} is none of 0x37, 0x38, 0x39")]
    BadReturnMode { packet: u64, mode: u8 },
}

impl PacketError {
    /// A short, stable name, for metric labels.
    pub fn reason(&self) -> &'static str {
        match self {
            PacketError::WrongSize { .. } => "wrong_size",
            PacketError::BadBlockFlag { .. } => "bad_block_flag",
            PacketError::BadAzimuth { .. } => "bad_azimuth",
            PacketError::WrongProduct { .. } => "wrong_product",
            PacketError::BadReturnMode { .. } => "bad_return_mode",
        }
    }
}

/// A checked data packet.
#[derive(Debug, Clone, Copy)]
pub struct Packet<'a> {
    bytes: &'a [u8; PACKET_BYTES],
    pub return_mode: ReturnMode,
    /// Microseconds past the top of the hour, from the sensor's clock.
    pub timestamp_us: u32,
}

fn u16_at(bytes: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([bytes[at], bytes[at + 1]])
}

impl<'a> Packet<'a> {
    /// Checks size, block flags, azimuths, product id and return mode. `packet` is the
    /// payload's index in its stream, for the error.
    pub fn parse(bytes: &'a [u8], packet: u64) -> Result<Self, PacketError> {
        let bytes: &[u8; PACKET_BYTES] = bytes.try_into().map_err(|_| PacketError::WrongSize {
            packet,
            len: bytes.len(),
        })?;
        for block in 0..BLOCKS {
            let at = block * BLOCK_BYTES;
            let flag = u16_at(bytes, at);
            if flag != BLOCK_FLAG {
                return Err(PacketError::BadBlockFlag {
                    packet,
                    block,
                    flag,
                });
            }
            let azimuth = u16_at(bytes, at + 2);
            if azimuth >= 36_000 {
                return Err(PacketError::BadAzimuth {
                    packet,
                    block,
                    azimuth,
                });
            }
        }
        let tail = BLOCKS * BLOCK_BYTES;
        let timestamp_us = u32::from_le_bytes([
            bytes[tail],
            bytes[tail + 1],
            bytes[tail + 2],
            bytes[tail + 3],
        ]);
        let return_mode = match bytes[tail + 4] {
            0x37 => ReturnMode::Strongest,
            0x38 => ReturnMode::Last,
            0x39 => ReturnMode::Dual,
            mode => return Err(PacketError::BadReturnMode { packet, mode }),
        };
        if bytes[tail + 5] != 0x22 {
            return Err(PacketError::WrongProduct {
                packet,
                id: bytes[tail + 5],
            });
        }
        Ok(Self {
            bytes,
            return_mode,
            timestamp_us,
        })
    }

    /// Azimuth of block `block` in hundredths of a degree.
    pub fn azimuth(&self, block: usize) -> u16 {
        u16_at(self.bytes, block * BLOCK_BYTES + 2)
    }

    fn distance_and_reflectivity(&self, block: usize, index: usize) -> (u16, u8) {
        let at = block * BLOCK_BYTES + 4 + 3 * index;
        (u16_at(self.bytes, at), self.bytes[at + 2])
    }
}

/// Decodes packets into points.
#[derive(Debug, Clone)]
pub struct Decoder {
    pub min_range_m: f32,
    pub max_range_m: f32,
    sin_cos: Vec<(f32, f32)>,
    elevation_sin_cos: [(f32, f32); LASERS],
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new(0.1, 200.0)
    }
}

/// Ring (0 = lowest elevation) of laser `laser` as fired.
pub fn ring_of(laser: usize) -> u16 {
    (if laser.is_multiple_of(2) {
        laser / 2
    } else {
        LASERS / 2 + laser / 2
    }) as u16
}

impl Decoder {
    /// Keeps returns with `min_range_m <= range <= max_range_m`.
    pub fn new(min_range_m: f32, max_range_m: f32) -> Self {
        let sin_cos = (0..36_000)
            .map(|hundredths| (f64::from(hundredths) / 100.0).to_radians().sin_cos())
            .map(|(s, c)| (s as f32, c as f32))
            .collect();
        let elevation_sin_cos = ELEVATIONS_DEG.map(|e| {
            let (s, c) = e.to_radians().sin_cos();
            (s as f32, c as f32)
        });
        Self {
            min_range_m,
            max_range_m,
            sin_cos,
            elevation_sin_cos,
        }
    }

    /// Microseconds from a packet's first firing to firing `index` (0..32) of block `block`.
    fn firing_offset_us(block: usize, index: usize, dual: bool) -> f64 {
        let column = if dual { block / 2 } else { block };
        SEQUENCE_US * (2 * column + index / LASERS) as f64 + FIRING_US * (index % LASERS) as f64
    }

    /// Every return in `packet` with a range in limits, in firing order.
    pub fn decode(&self, packet: &Packet<'_>, mut sink: impl FnMut(Point)) {
        let dual = packet.return_mode == ReturnMode::Dual;
        // Mean rotation rate over the packet, hundredths of a degree per microsecond.
        let swept = (i32::from(packet.azimuth(BLOCKS - 1)) - i32::from(packet.azimuth(0)))
            .rem_euclid(36_000);
        let span_us = Self::firing_offset_us(BLOCKS - 1, 0, dual);
        let rate = f64::from(swept) / span_us;
        for block in 0..BLOCKS {
            let block_azimuth = f64::from(packet.azimuth(block));
            let block_start_us = Self::firing_offset_us(block, 0, dual);
            for index in 0..RETURNS_PER_BLOCK {
                let (distance, reflectivity) = packet.distance_and_reflectivity(block, index);
                if distance == 0 {
                    continue;
                }
                let range = f32::from(distance) * 0.002;
                if range < self.min_range_m || range > self.max_range_m {
                    continue;
                }
                let delay = Self::firing_offset_us(block, index, dual) - block_start_us;
                let azimuth =
                    ((block_azimuth + rate * delay).round() as i64).rem_euclid(36_000) as usize;
                let (sin_az, cos_az) = self.sin_cos[azimuth];
                let laser = index % LASERS;
                let (sin_el, cos_el) = self.elevation_sin_cos[laser];
                let horizontal = range * cos_el;
                sink(Point {
                    x_m: horizontal * cos_az,
                    y_m: -horizontal * sin_az,
                    z_m: range * sin_el + VERTICAL_CORRECTION_MM[laser] * 1e-3,
                    intensity: f32::from(reflectivity),
                    ring: ring_of(laser),
                    label: PointLabel::Unlabelled,
                });
            }
        }
    }
}

/// Groups packets into revolutions (see the module's documentation for the rule).
#[derive(Debug, Default)]
pub struct RevolutionAssembler {
    packets: Vec<[u8; PACKET_BYTES]>,
    start_azimuth: Option<i32>,
    coverage: i32,
}

impl RevolutionAssembler {
    /// Adds a checked packet; returns the finished revolution's packets when this one ends it.
    pub fn push(&mut self, packet: &Packet<'_>) -> Option<Vec<[u8; PACKET_BYTES]>> {
        let azimuth = i32::from(packet.azimuth(BLOCKS - 1));
        let start = *self.start_azimuth.get_or_insert(azimuth);
        self.packets.push(*packet.bytes);
        let coverage = (azimuth - start).rem_euclid(36_000);
        let complete = self.coverage > 18_000 && self.coverage > coverage;
        self.coverage = coverage;
        if complete {
            self.start_azimuth = Some(azimuth);
            self.coverage = 0;
            Some(std::mem::take(&mut self.packets))
        } else {
            None
        }
    }

    /// The packets of the unfinished revolution (at the end of a file).
    pub fn finish(&mut self) -> Option<Vec<[u8; PACKET_BYTES]>> {
        self.start_azimuth = None;
        self.coverage = 0;
        (!self.packets.is_empty()).then(|| std::mem::take(&mut self.packets))
    }

    /// Packets gathered so far in the current revolution.
    pub fn pending(&self) -> usize {
        self.packets.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A synthetic packet: every return at `range_m`, azimuths from `start` in steps of `step`.
    pub(crate) fn synthetic(start: u16, step: u16, range_m: f32, mode: u8) -> Vec<u8> {
        let mut bytes = vec![0u8; PACKET_BYTES];
        for block in 0..BLOCKS {
            let at = block * BLOCK_BYTES;
            bytes[at..at + 2].copy_from_slice(&BLOCK_FLAG.to_le_bytes());
            let column = if mode == 0x39 { block / 2 } else { block } as u16;
            let azimuth = (start + step * column) % 36_000;
            bytes[at + 2..at + 4].copy_from_slice(&azimuth.to_le_bytes());
            for index in 0..RETURNS_PER_BLOCK {
                let r = at + 4 + 3 * index;
                let distance = (range_m / 0.002).round() as u16
                    + if mode == 0x39 && block % 2 == 1 {
                        500
                    } else {
                        0
                    };
                bytes[r..r + 2].copy_from_slice(&distance.to_le_bytes());
                bytes[r + 2] = index as u8;
            }
        }
        bytes[1200..1204].copy_from_slice(&123_456u32.to_le_bytes());
        bytes[1204] = mode;
        bytes[1205] = 0x22;
        bytes
    }

    #[test]
    fn a_synthetic_packet_decodes_to_the_known_geometry() {
        let bytes = synthetic(9_000, 20, 10.0, 0x37);
        let packet = Packet::parse(&bytes, 0).unwrap();
        assert_eq!(packet.timestamp_us, 123_456);
        let mut points = Vec::new();
        Decoder::default().decode(&packet, |p| points.push(p));
        assert_eq!(points.len(), 384);
        // Block 0, laser 0: azimuth 90 deg (pointing right: -y), elevation -15 deg.
        let p = points[0];
        assert!((p.x_m).abs() < 1e-4 && (p.y_m + 10.0 * 15f32.to_radians().cos()).abs() < 1e-4);
        assert!((p.z_m + 10.0 * 15f32.to_radians().sin() - 0.0112).abs() < 1e-4);
        assert_eq!(p.ring, 0);
        assert_eq!(points[1].ring, 8);
        for (i, p) in points.iter().enumerate() {
            let z = p.z_m - VERTICAL_CORRECTION_MM[i % 16] * 1e-3;
            let range = (p.x_m * p.x_m + p.y_m * p.y_m + z * z).sqrt();
            assert!((range - 10.0).abs() < 1e-3);
        }
    }

    #[test]
    fn dual_return_packets_keep_both_returns() {
        let bytes = synthetic(0, 40, 5.0, 0x39);
        let packet = Packet::parse(&bytes, 0).unwrap();
        assert_eq!(packet.return_mode, ReturnMode::Dual);
        let mut ranges = Vec::new();
        // Range from the horizontal distance and the ring's elevation (-15 + 2 * ring degrees).
        let elevation = |ring: u16| (-15.0 + 2.0 * f32::from(ring)).to_radians();
        Decoder::default().decode(&packet, |p| {
            ranges.push((p.x_m * p.x_m + p.y_m * p.y_m).sqrt() / elevation(p.ring).cos())
        });
        assert_eq!(ranges.len(), 384);
        assert!(ranges.iter().filter(|r| (**r - 5.0).abs() < 1e-3).count() == 192);
        assert!(ranges.iter().filter(|r| (**r - 6.0).abs() < 1e-3).count() == 192);
    }

    #[test]
    fn bad_packets_are_named() {
        let good = synthetic(0, 20, 1.0, 0x37);
        assert_eq!(
            Packet::parse(&good[..1000], 7).unwrap_err(),
            PacketError::WrongSize {
                packet: 7,
                len: 1000
            }
        );
        let mut flag = good.clone();
        flag[300] = 0;
        assert!(matches!(
            Packet::parse(&flag, 3),
            Err(PacketError::BadBlockFlag {
                packet: 3,
                block: 3,
                ..
            })
        ));
        let mut product = good.clone();
        product[1205] = 0x28;
        assert_eq!(
            Packet::parse(&product, 1).unwrap_err().reason(),
            "wrong_product"
        );
        let mut azimuth = good;
        azimuth[2..4].copy_from_slice(&40_000u16.to_le_bytes());
        assert_eq!(
            Packet::parse(&azimuth, 1).unwrap_err().reason(),
            "bad_azimuth"
        );
    }

    #[test]
    fn revolutions_end_where_the_azimuth_wraps_past_the_start() {
        let mut assembler = RevolutionAssembler::default();
        let mut sizes = Vec::new();
        // 76 packets per turn at 10 Hz: about 474 hundredths of a degree per packet.
        for k in 0..300u32 {
            let start = ((k * 474) % 36_000) as u16;
            let bytes = synthetic(start, 40, 3.0, 0x37);
            if let Some(revolution) = assembler.push(&Packet::parse(&bytes, u64::from(k)).unwrap())
            {
                sizes.push(revolution.len());
            }
        }
        assert!(sizes.len() >= 3, "{sizes:?}");
        assert!(
            sizes[1..].iter().all(|n| (75..=77).contains(n)),
            "{sizes:?}"
        );
    }
}
