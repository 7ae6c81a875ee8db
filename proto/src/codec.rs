//! The one way onto and off the wire: a 5-byte preamble (`b"LF"`, schema version as u16
//! little-endian, message kind) followed by the message in postcard.
//!
//! [`decode`] never panics, whatever the bytes: it checks size, preamble, version and kind,
//! decodes, rejects trailing bytes, then runs the message's own semantic checks
//! ([`Message::validate`]), so that a NaN range or an empty robot id is refused here, at the edge,
//! and not deep inside an algorithm.

use serde::de::DeserializeOwned;
use serde::Serialize;
use thiserror::Error;

use crate::header::Header;

/// Version of every message layout in this crate. Bump it on any change to a message type that
/// postcard would decode differently; peers on another version are refused, not misread.
pub const SCHEMA_VERSION: u16 = 1;

/// Largest message [`decode`] accepts: 16 MiB, above a full 131,072-point cloud in postcard.
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 16 * 1024 * 1024;

const MAGIC: [u8; 2] = *b"LF";
const PREAMBLE_LEN: usize = 5;

/// Which message type a payload holds; the fifth preamble byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum MessageKind {
    LaserScan = 1,
    PointCloud = 2,
    Imu = 3,
    WheelOdometry = 4,
    CameraDetections = 5,
    PoseEstimate = 6,
    SafetyState = 7,
    HazardList = 8,
    Alert = 9,
    GroundTruthPose = 10,
    Vibration = 11,
    ServoAngle = 12,
    InitialPose = 13,
}

impl MessageKind {
    const ALL: [MessageKind; 13] = [
        MessageKind::LaserScan,
        MessageKind::PointCloud,
        MessageKind::Imu,
        MessageKind::WheelOdometry,
        MessageKind::CameraDetections,
        MessageKind::PoseEstimate,
        MessageKind::SafetyState,
        MessageKind::HazardList,
        MessageKind::Alert,
        MessageKind::GroundTruthPose,
        MessageKind::Vibration,
        MessageKind::ServoAngle,
        MessageKind::InitialPose,
    ];

    /// The kind whose tag is `tag`, if any.
    pub fn from_tag(tag: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|kind| *kind as u8 == tag)
    }

    /// A short lowercase name, for logs and metric labels.
    pub fn name(self) -> &'static str {
        match self {
            MessageKind::LaserScan => "laser_scan",
            MessageKind::PointCloud => "point_cloud",
            MessageKind::Imu => "imu",
            MessageKind::WheelOdometry => "wheel_odometry",
            MessageKind::CameraDetections => "camera_detections",
            MessageKind::PoseEstimate => "pose_estimate",
            MessageKind::SafetyState => "safety_state",
            MessageKind::HazardList => "hazard_list",
            MessageKind::Alert => "alert",
            MessageKind::GroundTruthPose => "ground_truth_pose",
            MessageKind::Vibration => "vibration",
            MessageKind::ServoAngle => "servo_angle",
            MessageKind::InitialPose => "initial_pose",
        }
    }
}

/// A type that can go on the wire.
pub trait Message: Serialize + DeserializeOwned {
    /// The preamble tag of this type.
    const KIND: MessageKind;

    /// The message's header.
    fn header(&self) -> &Header;

    /// Semantic checks beyond the layout (finite numbers, consistent lengths, ...). Called by
    /// [`encode`] and [`decode`]; the error says which field is wrong and why.
    fn validate(&self) -> Result<(), String>;
}

/// Why a message could not be encoded.
#[derive(Debug, Error)]
pub enum EncodeError {
    /// The message breaks one of its own invariants; the text names the field.
    #[error("invalid {kind} message: {reason}")]
    Invalid { kind: &'static str, reason: String },
    /// postcard could not serialise it (cannot happen for the types in this crate).
    #[error("postcard serialisation failed: {0}")]
    Serialise(#[from] postcard::Error),
}

/// Why bytes were refused. Each variant has a stable [`DecodeError::reason`] used as a metric
/// label.
#[derive(Debug, Error, PartialEq)]
pub enum DecodeError {
    /// The payload is larger than the limit.
    #[error("payload of {len} bytes exceeds the {limit}-byte limit")]
    TooLarge { len: usize, limit: usize },
    /// Shorter than the 5-byte preamble.
    #[error("payload of {len} bytes is shorter than the 5-byte preamble")]
    TooShort { len: usize },
    /// Does not start with `LF`: not a lidarfleet message.
    #[error("payload does not start with the lidarfleet magic bytes")]
    BadMagic,
    /// Written with another schema version.
    #[error("schema version {found} is not the supported version {expected}")]
    WrongVersion { found: u16, expected: u16 },
    /// A message of another type (or an unknown tag) where this type was expected.
    #[error("message kind tag {found} where {expected} was expected")]
    WrongKind { found: u8, expected: &'static str },
    /// The body is not a valid postcard encoding of the type.
    #[error("malformed {kind} body: {source}")]
    Malformed {
        kind: &'static str,
        source: postcard::Error,
    },
    /// A well-formed message followed by more bytes.
    #[error("{count} trailing bytes after a complete {kind} message")]
    TrailingBytes { kind: &'static str, count: usize },
    /// Well-formed but semantically invalid (NaN, negative range, length mismatch, ...).
    #[error("invalid {kind} message: {reason}")]
    Invalid { kind: &'static str, reason: String },
}

impl DecodeError {
    /// A short, stable, lowercase name for this failure, for metric labels.
    pub fn reason(&self) -> &'static str {
        match self {
            DecodeError::TooLarge { .. } => "too_large",
            DecodeError::TooShort { .. } => "too_short",
            DecodeError::BadMagic => "bad_magic",
            DecodeError::WrongVersion { .. } => "wrong_version",
            DecodeError::WrongKind { .. } => "wrong_kind",
            DecodeError::Malformed { .. } => "malformed",
            DecodeError::TrailingBytes { .. } => "trailing_bytes",
            DecodeError::Invalid { .. } => "invalid",
        }
    }
}

/// Encodes `message` with the preamble. Refuses a message that fails its own validation, so a
/// bug in a producer shows up at the producer.
pub fn encode<M: Message>(message: &M) -> Result<Vec<u8>, EncodeError> {
    message.validate().map_err(|reason| EncodeError::Invalid {
        kind: M::KIND.name(),
        reason,
    })?;
    let mut bytes = Vec::with_capacity(64);
    bytes.extend_from_slice(&MAGIC);
    bytes.extend_from_slice(&SCHEMA_VERSION.to_le_bytes());
    bytes.push(M::KIND as u8);
    postcard::to_io(message, &mut bytes)?;
    Ok(bytes)
}

/// Decodes one `M` with the default size limit.
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, DecodeError> {
    decode_with_limit(bytes, DEFAULT_MAX_MESSAGE_BYTES)
}

/// Decodes one `M`, refusing payloads over `max_bytes`.
pub fn decode_with_limit<M: Message>(bytes: &[u8], max_bytes: usize) -> Result<M, DecodeError> {
    let kind = M::KIND.name();
    let body = check_preamble(bytes, max_bytes, Some(M::KIND))?.1;
    let (message, rest) = postcard::take_from_bytes::<M>(body)
        .map_err(|source| DecodeError::Malformed { kind, source })?;
    if !rest.is_empty() {
        return Err(DecodeError::TrailingBytes {
            kind,
            count: rest.len(),
        });
    }
    message
        .validate()
        .map_err(|reason| DecodeError::Invalid { kind, reason })?;
    Ok(message)
}

/// Reads only the kind and the header of any message, for tools (the monitor) that watch every
/// stream without knowing its type. The rest of the body is not checked.
pub fn peek_header(bytes: &[u8]) -> Result<(MessageKind, Header), DecodeError> {
    let (kind, body) = check_preamble(bytes, DEFAULT_MAX_MESSAGE_BYTES, None)?;
    let (header, _) =
        postcard::take_from_bytes::<Header>(body).map_err(|source| DecodeError::Malformed {
            kind: kind.name(),
            source,
        })?;
    header.validate().map_err(|reason| DecodeError::Invalid {
        kind: kind.name(),
        reason,
    })?;
    Ok((kind, header))
}

/// The same message with its header's acquisition time replaced, without knowing its type (the
/// header is the first field of every message): for replaying recordings on the wall clock.
pub fn restamp(bytes: &[u8], stamp_ns: u64) -> Result<Vec<u8>, DecodeError> {
    let (kind, body) = check_preamble(bytes, DEFAULT_MAX_MESSAGE_BYTES, None)?;
    let (mut header, rest) =
        postcard::take_from_bytes::<Header>(body).map_err(|source| DecodeError::Malformed {
            kind: kind.name(),
            source,
        })?;
    header.stamp_ns = stamp_ns;
    let mut out = bytes[..PREAMBLE_LEN].to_vec();
    postcard::to_io(&header, &mut out).map_err(|source| DecodeError::Malformed {
        kind: kind.name(),
        source,
    })?;
    out.extend_from_slice(rest);
    Ok(out)
}

fn check_preamble(
    bytes: &[u8],
    max_bytes: usize,
    expected: Option<MessageKind>,
) -> Result<(MessageKind, &[u8]), DecodeError> {
    if bytes.len() > max_bytes {
        return Err(DecodeError::TooLarge {
            len: bytes.len(),
            limit: max_bytes,
        });
    }
    if bytes.len() < PREAMBLE_LEN {
        return Err(DecodeError::TooShort { len: bytes.len() });
    }
    if bytes[..2] != MAGIC {
        return Err(DecodeError::BadMagic);
    }
    let version = u16::from_le_bytes([bytes[2], bytes[3]]);
    if version != SCHEMA_VERSION {
        return Err(DecodeError::WrongVersion {
            found: version,
            expected: SCHEMA_VERSION,
        });
    }
    let tag = bytes[4];
    let kind = match (MessageKind::from_tag(tag), expected) {
        (Some(found), Some(expected)) if found == expected => found,
        (Some(found), None) => found,
        (_, expected) => {
            return Err(DecodeError::WrongKind {
                found: tag,
                expected: expected.map_or("a known kind", MessageKind::name),
            })
        }
    };
    Ok((kind, &bytes[PREAMBLE_LEN..]))
}

/// Checks that every value is finite, naming the field if not.
pub(crate) fn finite(field: &str, values: &[f64]) -> Result<(), String> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(format!("{field}[{i}] is not finite ({})", values[i])),
    }
}

/// Like [`finite`], for one f32 value.
pub(crate) fn finite32(field: &str, value: f32) -> Result<(), String> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(format!("{field} is not finite ({value})"))
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;
    use crate::sensors::LaserScan;
    use crate::testutil;

    fn round_trip<M: Message + PartialEq + std::fmt::Debug>(message: M) {
        let bytes = encode(&message).expect("encode");
        assert_eq!(decode::<M>(&bytes).expect("decode"), message);
        let (kind, header) = peek_header(&bytes).expect("peek");
        assert_eq!(kind, M::KIND);
        assert_eq!(&header, message.header());
    }

    #[test]
    fn every_type_round_trips() {
        round_trip(testutil::scan());
        round_trip(testutil::cloud());
        round_trip(testutil::imu());
        round_trip(testutil::odometry());
        round_trip(testutil::detections());
        round_trip(testutil::pose());
        round_trip(testutil::safety_state());
        round_trip(testutil::hazards());
        round_trip(testutil::alert());
        round_trip(testutil::truth());
        round_trip(testutil::vibration());
        round_trip(testutil::servo());
        round_trip(testutil::initial_pose());
    }

    #[test]
    fn restamping_changes_only_the_stamp() {
        let cloud = testutil::cloud();
        let bytes = restamp(&encode(&cloud).unwrap(), 42).unwrap();
        let back: crate::sensors::PointCloud = decode(&bytes).unwrap();
        assert_eq!(back.header.stamp_ns, 42);
        assert_eq!(back.points, cloud.points);
        assert_eq!(back.header.seq, cloud.header.seq);
    }

    #[test]
    fn wrong_version_is_refused() {
        let mut bytes = encode(&testutil::scan()).unwrap();
        bytes[2..4].copy_from_slice(&(SCHEMA_VERSION + 1).to_le_bytes());
        assert_eq!(
            decode::<LaserScan>(&bytes),
            Err(DecodeError::WrongVersion {
                found: SCHEMA_VERSION + 1,
                expected: SCHEMA_VERSION
            })
        );
    }

    #[test]
    fn trailing_bytes_are_refused() {
        let mut bytes = encode(&testutil::scan()).unwrap();
        bytes.extend_from_slice(&[0, 1, 2]);
        assert_eq!(
            decode::<LaserScan>(&bytes),
            Err(DecodeError::TrailingBytes {
                kind: "laser_scan",
                count: 3
            })
        );
    }

    #[test]
    fn another_kind_is_refused() {
        let bytes = encode(&testutil::imu()).unwrap();
        let error = decode::<LaserScan>(&bytes).unwrap_err();
        assert_eq!(error.reason(), "wrong_kind");
    }

    #[test]
    fn oversized_and_short_payloads_are_refused() {
        let bytes = encode(&testutil::cloud()).unwrap();
        let error = decode_with_limit::<crate::sensors::PointCloud>(&bytes, 100).unwrap_err();
        assert_eq!(
            error,
            DecodeError::TooLarge {
                len: bytes.len(),
                limit: 100
            }
        );
        assert_eq!(
            decode::<LaserScan>(b"LF"),
            Err(DecodeError::TooShort { len: 2 })
        );
        assert_eq!(decode::<LaserScan>(b"XXXXXXXX"), Err(DecodeError::BadMagic));
    }

    #[test]
    fn nan_and_negative_ranges_are_refused_with_the_beam_named() {
        let mut scan = testutil::scan();
        scan.ranges_m[3] = -0.5;
        let error = encode(&scan).unwrap_err();
        assert!(error.to_string().contains("ranges_m[3]"), "{error}");
        // A peer that skips validation: build the bytes by hand.
        let mut bytes = vec![b'L', b'F', 1, 0, MessageKind::LaserScan as u8];
        scan.ranges_m[3] = f32::NAN;
        bytes.extend(postcard::to_allocvec(&scan).unwrap());
        let error = decode::<LaserScan>(&bytes).unwrap_err();
        assert_eq!(error.reason(), "invalid");
        assert!(error.to_string().contains("ranges_m[3]"), "{error}");
    }

    #[test]
    fn a_pose_with_a_negative_variance_is_refused_naming_it() {
        let mut estimate = testutil::pose();
        estimate.covariance[4] = -0.01;
        let error = encode(&estimate).unwrap_err();
        assert!(error.to_string().contains("covariance[4]"), "{error}");
        estimate.covariance[4] = 0.0;
        assert!(
            encode(&estimate).is_ok(),
            "a variance of zero is a pose taken as exact"
        );
    }

    #[test]
    fn a_stop_with_a_speed_limit_is_refused() {
        let mut state = testutil::safety_state();
        state.decision = crate::safety::SafetyDecision::Stop;
        assert!(encode(&state).is_err());
    }

    fn decode_all(bytes: &[u8]) {
        let _ = decode::<LaserScan>(bytes);
        let _ = decode::<crate::sensors::PointCloud>(bytes);
        let _ = decode::<crate::sensors::CameraDetections>(bytes);
        let _ = decode::<crate::safety::SafetyState>(bytes);
        let _ = decode::<crate::safety::HazardList>(bytes);
        let _ = decode::<crate::localisation::PoseEstimate>(bytes);
        let _ = decode::<crate::localisation::InitialPose>(bytes);
        let _ = peek_header(bytes);
    }

    proptest! {
        #[test]
        fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
            decode_all(&bytes);
        }

        #[test]
        fn random_bodies_after_a_valid_preamble_never_panic(
            tag in 0u8..12,
            body in proptest::collection::vec(any::<u8>(), 0..512),
        ) {
            let mut bytes = vec![b'L', b'F', 1, 0, tag];
            bytes.extend(body);
            decode_all(&bytes);
        }

        #[test]
        fn mutated_messages_never_panic(
            which in 0usize..4,
            flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8),
            cut in any::<usize>(),
        ) {
            let mut bytes = match which {
                0 => encode(&testutil::scan()).unwrap(),
                1 => encode(&testutil::cloud()).unwrap(),
                2 => encode(&testutil::safety_state()).unwrap(),
                _ => encode(&testutil::detections()).unwrap(),
            };
            for (at, value) in flips {
                let i = at % bytes.len();
                bytes[i] ^= value;
            }
            bytes.truncate(cut % (bytes.len() + 1));
            decode_all(&bytes);
        }
    }
}
