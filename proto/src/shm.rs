//! The point cloud as it lies in iceoryx2 shared memory.
//!
//! [`ShmCloud`] is a `#[repr(C)]`, fixed-capacity, pointer-free type. The producer loans an
//! uninitialised sample, calls [`ShmCloud::init_in_place`] to write the small header, then
//! [`ShmCloud::push`]es points straight into shared memory; consumers on the same host read
//! [`ShmCloud::points`] from the same pages. No cloud-sized buffer is built or copied anywhere.
//!
//! A consumer cannot trust another process's memory, so every reader-side accessor clamps and
//! checks: a length over capacity reads as capacity, strings that are not UTF-8 read as errors,
//! unknown labels read as [`PointLabel::Unlabelled`].

use std::mem::MaybeUninit;
use std::ptr::addr_of_mut;

use iceoryx2::prelude::ZeroCopySend;

use crate::header::{Frame, Header};
use crate::sensors::{Point, PointCloud, PointLabel};

/// Points per shared-memory cloud: a full 64-beam frame (HDL-64E: about 124k points) fits.
pub const CLOUD_CAPACITY: usize = 131_072;
/// Bytes kept for the robot id and the source name in the header.
pub const NAME_CAPACITY: usize = 64;

/// One point in shared memory. Every bit pattern of every field is a valid value.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct ShmPoint {
    pub x_m: f32,
    pub y_m: f32,
    pub z_m: f32,
    pub intensity: f32,
    pub ring: u16,
    /// A [`PointLabel`] as its byte value.
    pub label: u8,
    pub reserved: u8,
}

impl From<&Point> for ShmPoint {
    fn from(p: &Point) -> Self {
        Self {
            x_m: p.x_m,
            y_m: p.y_m,
            z_m: p.z_m,
            intensity: p.intensity,
            ring: p.ring,
            label: p.label as u8,
            reserved: 0,
        }
    }
}

impl From<&ShmPoint> for Point {
    fn from(p: &ShmPoint) -> Self {
        Self {
            x_m: p.x_m,
            y_m: p.y_m,
            z_m: p.z_m,
            intensity: p.intensity,
            ring: p.ring,
            label: PointLabel::from_u8(p.label).unwrap_or(PointLabel::Unlabelled),
        }
    }
}

/// A name stored inline: length and bytes.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct ShmName {
    len: u8,
    bytes: [u8; NAME_CAPACITY],
}

impl ShmName {
    /// `name`, cut at [`NAME_CAPACITY`] bytes on a character boundary.
    pub fn new(name: &str) -> Self {
        let mut end = name.len().min(NAME_CAPACITY);
        while !name.is_char_boundary(end) {
            end -= 1;
        }
        let mut bytes = [0; NAME_CAPACITY];
        bytes[..end].copy_from_slice(&name.as_bytes()[..end]);
        Self {
            len: end as u8,
            bytes,
        }
    }

    /// The stored name, or `None` if another process wrote bytes that are not UTF-8.
    pub fn as_str(&self) -> Option<&str> {
        let len = usize::from(self.len).min(NAME_CAPACITY);
        std::str::from_utf8(&self.bytes[..len]).ok()
    }
}

/// The fixed part of a shared-memory cloud: the message [`Header`] in fixed-size form.
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[repr(C)]
pub struct ShmCloudHeader {
    pub robot: ShmName,
    pub source: ShmName,
    pub seq: u64,
    pub stamp_ns: u64,
    /// [`Frame`] as its index in [`FRAMES`].
    pub frame: u8,
}

const FRAMES: [Frame; 5] = [
    Frame::Sensor,
    Frame::Base,
    Frame::Odom,
    Frame::Map,
    Frame::Image,
];

impl ShmCloudHeader {
    pub fn new(header: &Header, frame: Frame) -> Self {
        Self {
            robot: ShmName::new(&header.robot),
            source: ShmName::new(&header.source),
            seq: header.seq,
            stamp_ns: header.stamp_ns,
            frame: FRAMES.iter().position(|f| *f == frame).unwrap_or(0) as u8,
        }
    }

    /// The message header, if the names are valid UTF-8.
    pub fn to_header(&self) -> Option<Header> {
        Some(Header::new(
            self.robot.as_str()?,
            self.source.as_str()?,
            self.seq,
            self.stamp_ns,
        ))
    }

    pub fn frame(&self) -> Frame {
        FRAMES
            .get(usize::from(self.frame))
            .copied()
            .unwrap_or(Frame::Sensor)
    }
}

/// A point cloud of up to [`CLOUD_CAPACITY`] points, laid out for shared memory.
///
/// Invariant (kept by the only mutators, [`ShmCloud::init_in_place`] and [`ShmCloud::push`]):
/// `points[..len]` are initialised and `len <= CLOUD_CAPACITY`.
#[derive(Debug, ZeroCopySend)]
#[repr(C)]
pub struct ShmCloud {
    pub header: ShmCloudHeader,
    len: u32,
    points: [MaybeUninit<ShmPoint>; CLOUD_CAPACITY],
}

/// The cloud is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("shared-memory cloud is full ({CLOUD_CAPACITY} points)")]
pub struct CloudFull;

impl ShmCloud {
    /// Size of one sample in bytes.
    pub const SIZE_BYTES: usize = std::mem::size_of::<ShmCloud>();

    /// Writes the header and an empty point list into `slot` (a loaned, uninitialised sample)
    /// without touching the point storage, and returns the now valid cloud.
    pub fn init_in_place(
        slot: &mut MaybeUninit<ShmCloud>,
        header: ShmCloudHeader,
    ) -> &mut ShmCloud {
        let cloud = slot.as_mut_ptr();
        // SAFETY: `cloud` points to writable memory for one ShmCloud. We write the two fields
        // that need initialising; `points` is an array of MaybeUninit, which needs none. After
        // these writes every field holds a valid value, so the reference is sound.
        unsafe {
            addr_of_mut!((*cloud).header).write(header);
            addr_of_mut!((*cloud).len).write(0);
            &mut *cloud
        }
    }

    /// Appends a point.
    pub fn push(&mut self, point: ShmPoint) -> Result<(), CloudFull> {
        let len = self.len as usize;
        let slot = self.points.get_mut(len).ok_or(CloudFull)?;
        slot.write(point);
        self.len += 1;
        Ok(())
    }

    /// Number of points, clamped to capacity whatever another process wrote.
    pub fn len(&self) -> usize {
        (self.len as usize).min(CLOUD_CAPACITY)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The points, read in place.
    pub fn points(&self) -> &[ShmPoint] {
        let initialised = &self.points[..self.len()];
        // SAFETY: the first `len` points were written by `push` (the type's invariant), and
        // MaybeUninit<ShmPoint> has the layout of ShmPoint. A foreign writer that broke the
        // invariant can only have left other bit patterns, all valid for ShmPoint's POD fields,
        // in memory that iceoryx2 mapped and the OS zero-filled.
        unsafe { &*(initialised as *const [MaybeUninit<ShmPoint>] as *const [ShmPoint]) }
    }

    /// Copies the cloud into a message, for consumers on other hosts. This is the one copy a
    /// cloud takes, and only when it leaves the host.
    pub fn to_message(&self) -> Option<PointCloud> {
        Some(PointCloud {
            header: self.header.to_header()?,
            frame: self.header.frame(),
            points: self.points().iter().map(Point::from).collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cloud_is_written_in_place_and_read_back() {
        let mut slot: Box<MaybeUninit<ShmCloud>> = Box::new_uninit();
        let header = Header::new("r1", "lidar/top", 7, 42);
        let cloud = ShmCloud::init_in_place(&mut slot, ShmCloudHeader::new(&header, Frame::Sensor));
        for i in 0..1000 {
            let p = Point {
                x_m: i as f32,
                y_m: 1.0,
                z_m: -0.5,
                intensity: 3.0,
                ring: 4,
                label: PointLabel::Ground,
            };
            cloud.push(ShmPoint::from(&p)).unwrap();
        }
        assert_eq!(cloud.len(), 1000);
        assert_eq!(cloud.points()[999].x_m, 999.0);
        let message = cloud.to_message().unwrap();
        assert_eq!(message.header, header);
        assert_eq!(message.points[10].label, PointLabel::Ground);
    }

    #[test]
    fn a_full_cloud_refuses_more_points() {
        let mut slot: Box<MaybeUninit<ShmCloud>> = Box::new_uninit();
        let header = ShmCloudHeader::new(&Header::new("r1", "l", 0, 0), Frame::Base);
        let cloud = ShmCloud::init_in_place(&mut slot, header);
        let p = ShmPoint {
            x_m: 0.0,
            y_m: 0.0,
            z_m: 0.0,
            intensity: 0.0,
            ring: 0,
            label: 0,
            reserved: 0,
        };
        for _ in 0..CLOUD_CAPACITY {
            cloud.push(p).unwrap();
        }
        assert_eq!(cloud.push(p), Err(CloudFull));
        assert_eq!(cloud.len(), CLOUD_CAPACITY);
    }

    #[test]
    fn names_are_cut_on_character_boundaries() {
        let long = "é".repeat(40);
        let name = ShmName::new(&long);
        assert_eq!(name.as_str().unwrap().len(), 64);
    }
}
