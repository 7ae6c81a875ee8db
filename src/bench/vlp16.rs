//! VLP-16 decoding throughput: our decoder against the `velodyne-decoder` package, on the same
//! recording, in the same run.
//!
//! Ours: every packet checked ([`Packet::parse`]), grouped into revolutions, and each revolution
//! decoded into one reused point buffer, single thread. The peer is timed by
//! `tests/reference/vlp16_bench.py` in the reference Python environment, in its two modes: packet
//! by packet (`StreamDecoder`) and a revolution at a time (`ScanDecoder`).

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use lidarfleet_formats::velodyne::{Decoder, Packet, RevolutionAssembler, PACKET_BYTES};

#[derive(Debug, Args)]
pub struct Vlp16BenchArgs {
    /// Concatenated 1206-byte payloads; `../shared/data/vlp16/recording.bin` by default.
    #[arg(long)]
    recording: Option<PathBuf>,
    /// Seconds per measurement.
    #[arg(long, default_value_t = 3.0)]
    seconds: f64,
    /// The Python with velodyne-decoder (default: the project's reference environment).
    #[arg(long, env = "LIDARFLEET_PYTHON")]
    python: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

pub fn run(args: Vlp16BenchArgs) -> anyhow::Result<()> {
    let recording = match args.recording {
        Some(path) => path,
        None => lidarfleet_formats::shared_data_dir()
            .context("no shared data; pass --recording")?
            .join("vlp16/recording.bin"),
    };
    let bytes =
        std::fs::read(&recording).with_context(|| format!("reading {}", recording.display()))?;
    let packets = bytes.len() / PACKET_BYTES;
    let decoder = Decoder::default();
    let mut points = Vec::with_capacity(32_000);
    let mut decode_all = || -> anyhow::Result<usize> {
        let mut assembler = RevolutionAssembler::default();
        let mut total = 0;
        let mut flush =
            |revolution: Vec<[u8; PACKET_BYTES]>, points: &mut Vec<_>| -> anyhow::Result<()> {
                points.clear();
                for (i, p) in revolution.iter().enumerate() {
                    decoder.decode(&Packet::parse(p, i as u64)?, |point| points.push(point));
                }
                total += points.len();
                Ok(())
            };
        for (index, chunk) in bytes.chunks_exact(PACKET_BYTES).enumerate() {
            let packet = Packet::parse(chunk, index as u64)?;
            if let Some(revolution) = assembler.push(&packet) {
                flush(revolution, &mut points)?;
            }
        }
        if let Some(revolution) = assembler.finish() {
            flush(revolution, &mut points)?;
        }
        Ok(total)
    };
    let points_per_pass = decode_all()?;
    let started = Instant::now();
    let mut passes = 0usize;
    while started.elapsed().as_secs_f64() < args.seconds {
        std::hint::black_box(decode_all()?);
        passes += 1;
    }
    let ours = (passes * packets) as f64 / started.elapsed().as_secs_f64();

    let python = args
        .python
        .or_else(lidarfleet_formats::reference_python)
        .context("no reference Python (run scripts/setup.sh)")?;
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/reference/vlp16_bench.py");
    let output = Command::new(&python)
        .arg(&script)
        .arg(&recording)
        .arg(args.seconds.to_string())
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    anyhow::ensure!(
        output.status.success(),
        "velodyne-decoder benchmark failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    let peer: serde_json::Value =
        serde_json::from_slice(&output.stdout).context("reading the peer's figures")?;
    let stream = peer["stream_packets_per_s"]
        .as_f64()
        .context("stream_packets_per_s")?;
    let scan = peer["scan_packets_per_s"]
        .as_f64()
        .context("scan_packets_per_s")?;
    println!("| decoder | packets/s | points/s | ours / it |");
    println!("|---|---:|---:|---:|");
    let per_packet = points_per_pass as f64 / packets as f64;
    println!(
        "| lidarfleet (parse, assemble, decode) | {ours:.0} | {:.0} | 1.0 |",
        ours * per_packet
    );
    println!(
        "| velodyne-decoder StreamDecoder (per packet) | {stream:.0} | {:.0} | {:.1} |",
        stream * per_packet,
        ours / stream
    );
    println!(
        "| velodyne-decoder ScanDecoder (per revolution) | {scan:.0} | {:.0} | {:.1} |",
        scan * per_packet,
        ours / scan
    );
    if args.json {
        println!(
            "{}",
            serde_json::json!({"packets": packets, "points": points_per_pass, "ours_packets_per_s": ours, "velodyne_decoder_stream_packets_per_s": stream,
                "velodyne_decoder_scan_packets_per_s": scan, "speedup_vs_best": ours / stream.max(scan)})
        );
    }
    Ok(())
}
