//! The VLP-16 decoder against the `velodyne-decoder` package on the real recording.

use std::path::Path;
use std::process::Command;

use crate::velodyne::{Decoder, Packet, RevolutionAssembler, PACKET_BYTES};

fn read_reference(path: &Path) -> Vec<Vec<[f32; 5]>> {
    let bytes = std::fs::read(path).unwrap();
    let u32_at = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
    let mut at = 4;
    (0..u32_at(0))
        .map(|_| {
            let n = u32_at(at);
            at += 4;
            let scan = (0..n)
                .map(|k| {
                    let base = at + k * 20;
                    std::array::from_fn(|f| {
                        f32::from_le_bytes(
                            bytes[base + 4 * f..base + 4 * f + 4].try_into().unwrap(),
                        )
                    })
                })
                .collect();
            at += n * 20;
            scan
        })
        .collect()
}

#[test]
fn the_recording_decodes_as_velodyne_decoder_decodes_it() {
    let (Some(data), Some(python)) = (crate::shared_data_dir(), crate::reference_python()) else {
        return;
    };
    let recording = data.join("vlp16/recording.bin");
    let output = std::env::temp_dir().join(format!("vlp16-reference-{}.bin", std::process::id()));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/reference/vlp16_decode.py");
    let status = Command::new(&python)
        .arg(&script)
        .arg(&recording)
        .arg(&output)
        .status()
        .unwrap();
    assert!(
        status.success(),
        "{} {} failed",
        python.display(),
        script.display()
    );
    let reference = read_reference(&output);
    let _ = std::fs::remove_file(&output);

    let bytes = std::fs::read(&recording).unwrap();
    let decoder = Decoder::default();
    let mut assembler = RevolutionAssembler::default();
    let mut revolutions = Vec::new();
    for (index, chunk) in bytes.chunks(PACKET_BYTES).enumerate() {
        let packet = Packet::parse(chunk, index as u64).unwrap();
        revolutions.extend(assembler.push(&packet));
    }
    revolutions.extend(assembler.finish());
    assert_eq!(revolutions.len(), reference.len(), "revolutions");
    let mut worst = 0.0f32;
    for (k, (packets, expected)) in revolutions.iter().zip(&reference).enumerate() {
        let mut points = Vec::new();
        for (i, p) in packets.iter().enumerate() {
            decoder.decode(&Packet::parse(p, i as u64).unwrap(), |point| {
                points.push(point)
            });
        }
        assert_eq!(points.len(), expected.len(), "points in revolution {k}");
        for (i, (ours, theirs)) in points.iter().zip(expected).enumerate() {
            let d = ((ours.x_m - theirs[0]).powi(2)
                + (ours.y_m - theirs[1]).powi(2)
                + (ours.z_m - theirs[2]).powi(2))
            .sqrt();
            worst = worst.max(d);
            assert!(
                d <= 1e-3,
                "revolution {k} point {i}: {ours:?} vs {theirs:?} ({d} m)"
            );
            assert_eq!(
                ours.intensity, theirs[3],
                "revolution {k} point {i} intensity"
            );
            assert_eq!(
                f32::from(ours.ring),
                theirs[4],
                "revolution {k} point {i} ring"
            );
        }
    }
    eprintln!(
        "{} revolutions match; largest difference {:.6} mm",
        reference.len(),
        worst * 1e3
    );
}
