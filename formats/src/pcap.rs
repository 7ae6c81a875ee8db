//! UDP payloads from pcap and pcapng captures (Ethernet, Linux cooked or raw IP link layers).

use std::io::Read;

use etherparse::{SlicedPacket, TransportSlice};
use pcap_file::pcap::PcapReader;
use pcap_file::pcapng::{Block, PcapNgReader};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum PcapError {
    #[error("not a pcap or pcapng capture: {0}")]
    Format(String),
    #[error("capture record {record}: {reason}")]
    Record { record: u64, reason: String },
}

/// One UDP datagram of a capture.
#[derive(Debug, Clone, PartialEq)]
pub struct Datagram {
    /// Capture time, nanoseconds since the Unix epoch.
    pub stamp_ns: u64,
    pub destination_port: u16,
    pub payload: Vec<u8>,
}

/// Every UDP datagram sent to `port` in a capture, in order. A record that cannot be read ends
/// the iteration with its error (what came before is kept); records that are not UDP to `port`
/// are passed over.
pub fn udp_datagrams(
    bytes: &[u8],
    port: u16,
) -> Result<Vec<Result<Datagram, PcapError>>, PcapError> {
    let magic: [u8; 4] = bytes
        .get(..4)
        .and_then(|m| m.try_into().ok())
        .ok_or_else(|| PcapError::Format("shorter than a header".into()))?;
    let mut out = Vec::new();
    let mut keep = |stamp_ns: u64, data: &[u8], link: u32| {
        if let Some((destination_port, payload)) = link_payload(data, link) {
            if destination_port == port {
                out.push(Ok(Datagram {
                    stamp_ns,
                    destination_port,
                    payload: payload.to_vec(),
                }));
            }
        }
    };
    if magic == [0x0a, 0x0d, 0x0d, 0x0a] {
        let mut reader = PcapNgReader::new(bytes).map_err(|e| PcapError::Format(e.to_string()))?;
        let mut links = Vec::new();
        let mut record = 0;
        while let Some(block) = reader.next_block() {
            record += 1;
            match block {
                Ok(Block::InterfaceDescription(interface)) => {
                    links.push(u32::from(interface.linktype))
                }
                Ok(Block::EnhancedPacket(packet)) => {
                    let link = links
                        .get(packet.interface_id as usize)
                        .copied()
                        .unwrap_or(1);
                    keep(packet.timestamp.as_nanos() as u64, &packet.data, link);
                }
                Ok(Block::SimplePacket(packet)) => {
                    keep(0, &packet.data, links.first().copied().unwrap_or(1))
                }
                Ok(_) => {}
                Err(e) => {
                    out.push(Err(PcapError::Record {
                        record,
                        reason: e.to_string(),
                    }));
                    break;
                }
            }
        }
    } else {
        let mut reader = PcapReader::new(bytes).map_err(|e| PcapError::Format(e.to_string()))?;
        let link = u32::from(reader.header().datalink);
        let mut record = 0;
        while let Some(packet) = reader.next_packet() {
            record += 1;
            match packet {
                Ok(packet) => keep(packet.timestamp.as_nanos() as u64, &packet.data, link),
                Err(e) => {
                    out.push(Err(PcapError::Record {
                        record,
                        reason: e.to_string(),
                    }));
                    break;
                }
            }
        }
    }
    Ok(out)
}

/// Destination port and payload of a UDP packet captured on link type `link`.
fn link_payload(data: &[u8], link: u32) -> Option<(u16, &[u8])> {
    let sliced = match link {
        1 => SlicedPacket::from_ethernet(data).ok()?,
        // Linux cooked capture (SLL): a 16-byte header, then the network layer.
        113 => SlicedPacket::from_ip(data.get(16..)?).ok()?,
        // Raw IP.
        101 | 228 | 229 => SlicedPacket::from_ip(data).ok()?,
        _ => return None,
    };
    match sliced.transport? {
        TransportSlice::Udp(udp) => Some((udp.destination_port(), udp.payload())),
        _ => None,
    }
}

/// Reads a whole capture file.
pub fn read_file(path: &std::path::Path) -> std::io::Result<Vec<u8>> {
    let mut bytes = Vec::new();
    std::fs::File::open(path)?.read_to_end(&mut bytes)?;
    Ok(bytes)
}

/// A pcap capture of `payloads` as Ethernet/IPv4/UDP frames to `port`, one every `interval_ns`:
/// for tests and for turning raw payload dumps into captures.
pub fn write_udp_capture(
    payloads: &[&[u8]],
    port: u16,
    start_ns: u64,
    interval_ns: u64,
) -> Vec<u8> {
    use pcap_file::pcap::{PcapHeader, PcapPacket, PcapWriter};
    let header = PcapHeader {
        datalink: pcap_file::DataLink::ETHERNET,
        ..PcapHeader::default()
    };
    let mut writer = PcapWriter::with_header(Vec::new(), header).expect("writing to memory");
    for (i, payload) in payloads.iter().enumerate() {
        let builder =
            etherparse::PacketBuilder::ethernet2([0, 1, 2, 3, 4, 5], [6, 7, 8, 9, 10, 11])
                .ipv4([192, 168, 1, 201], [255, 255, 255, 255], 64)
                .udp(port, port);
        let mut frame = Vec::with_capacity(builder.size(payload.len()));
        builder
            .write(&mut frame, payload)
            .expect("writing to memory");
        let stamp = std::time::Duration::from_nanos(start_ns + i as u64 * interval_ns);
        writer
            .write_packet(&PcapPacket::new(stamp, frame.len() as u32, &frame))
            .expect("writing to memory");
    }
    writer.into_writer()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datagrams_to_the_port_come_back_in_order() {
        let a = vec![1u8; 1206];
        let b = vec![2u8; 1206];
        let capture = write_udp_capture(&[&a, &b], 2368, 1_000_000_000, 1_000_000);
        let datagrams: Vec<Datagram> = udp_datagrams(&capture, 2368)
            .unwrap()
            .into_iter()
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(datagrams.len(), 2);
        assert_eq!(datagrams[1].payload, b);
        assert_eq!(datagrams[1].stamp_ns, 1_001_000_000);
        assert!(udp_datagrams(&capture, 8308).unwrap().is_empty());
    }

    #[test]
    fn a_cut_capture_keeps_what_came_before_and_names_the_record() {
        let a = vec![1u8; 1206];
        let capture = write_udp_capture(&[&a, &a, &a], 2368, 0, 1000);
        let cut = &capture[..capture.len() - 100];
        let results = udp_datagrams(cut, 2368).unwrap();
        assert_eq!(results.iter().filter(|r| r.is_ok()).count(), 2);
        assert!(
            matches!(
                results.last(),
                Some(Err(PcapError::Record { record: 3, .. }))
            ),
            "{results:?}"
        );
        assert!(udp_datagrams(b"nope", 2368).is_err());
    }
}
