//! `lidarfleet convert INPUT OUTPUT`: between the file formats lidarfleet reads.
//!
//! | input | output |
//! |---|---|
//! | VLP-16 raw payloads (`.bin` of 1206-byte packets) or a pcap/pcapng capture (UDP 2368) | a folder with one PCD per revolution |
//! | KITTI `.bin` | `.pcd` |
//! | PCD | `.pcd` (re-encoded) or KITTI `.bin` |
//! | CARMEN log | `.csv` scans (see `formats::csv`) |
//!
//! Bad records (packets, lines) are reported with their position, counted, and skipped; the
//! conversion goes on and says how many it skipped.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::{Args, ValueEnum};
use lidarfleet_formats::velodyne::{Decoder, Packet, RevolutionAssembler, DATA_PORT, PACKET_BYTES};
use lidarfleet_formats::{carmen, csv, kitti, pcap, pcd};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum InputFormat {
    Vlp16Raw,
    Vlp16Pcap,
    Kitti,
    Pcd,
    Carmen,
    /// 2D scans as CSV rows (`formats::csv`).
    Csv,
}

#[derive(Debug, Args)]
pub struct ConvertArgs {
    pub input: PathBuf,
    pub output: PathBuf,
    /// The input's format; guessed from its name and first bytes otherwise.
    #[arg(long)]
    pub from: Option<InputFormat>,
    /// Write PCD as ascii instead of binary.
    #[arg(long)]
    pub ascii: bool,
    /// CARMEN `FLASER` has no maximum range field: ranges at or above this mean no return.
    #[arg(long, default_value_t = 81.83)]
    pub flaser_max_range_m: f64,
}

/// Guesses the format of `path` whose first bytes are `head`.
pub fn guess_format(path: &Path, bytes: &[u8]) -> anyhow::Result<InputFormat> {
    let extension = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    Ok(match extension.as_str() {
        "pcap" | "pcapng" => InputFormat::Vlp16Pcap,
        "pcd" => InputFormat::Pcd,
        "log" | "clf" | "carmen" => InputFormat::Carmen,
        "csv" => InputFormat::Csv,
        "bin" if bytes.len().is_multiple_of(PACKET_BYTES) && bytes.starts_with(&[0xff, 0xee]) => {
            InputFormat::Vlp16Raw
        }
        "bin" => InputFormat::Kitti,
        _ => bail!(
            "cannot tell the format of {} from its name; say it with --from",
            path.display()
        ),
    })
}

pub fn run(args: ConvertArgs) -> anyhow::Result<()> {
    let bytes =
        std::fs::read(&args.input).with_context(|| format!("reading {}", args.input.display()))?;
    let format = match args.from {
        Some(format) => format,
        None => guess_format(&args.input, &bytes)?,
    };
    let encoding = if args.ascii {
        pcd::PcdEncoding::Ascii
    } else {
        pcd::PcdEncoding::Binary
    };
    let write = |path: &Path, data: &[u8]| {
        std::fs::write(path, data).with_context(|| format!("writing {}", path.display()))
    };
    match format {
        InputFormat::Vlp16Raw | InputFormat::Vlp16Pcap => {
            let payloads: Vec<Vec<u8>> = if format == InputFormat::Vlp16Raw {
                if bytes.len() % PACKET_BYTES != 0 {
                    eprintln!(
                        "warning: {} ends with a cut packet ({} bytes); it is skipped",
                        args.input.display(),
                        bytes.len() % PACKET_BYTES
                    );
                }
                bytes
                    .chunks_exact(PACKET_BYTES)
                    .map(<[u8]>::to_vec)
                    .collect()
            } else {
                let mut payloads = Vec::new();
                for datagram in pcap::udp_datagrams(&bytes, DATA_PORT)? {
                    match datagram {
                        Ok(d) => payloads.push(d.payload),
                        Err(e) => eprintln!("warning: {e}; the capture is read up to there"),
                    }
                }
                payloads
            };
            std::fs::create_dir_all(&args.output)
                .with_context(|| format!("creating {}", args.output.display()))?;
            let decoder = Decoder::default();
            let mut assembler = RevolutionAssembler::default();
            let (mut revolutions, mut points_total, mut bad) = (0usize, 0usize, 0usize);
            let mut flush = |packets: Vec<[u8; PACKET_BYTES]>| -> anyhow::Result<()> {
                let mut points = Vec::new();
                for (i, p) in packets.iter().enumerate() {
                    decoder.decode(&Packet::parse(p, i as u64)?, |point| points.push(point));
                }
                write(
                    &args.output.join(format!("revolution_{revolutions:05}.pcd")),
                    &pcd::write(&points, encoding),
                )?;
                revolutions += 1;
                points_total += points.len();
                Ok(())
            };
            for (index, payload) in payloads.iter().enumerate() {
                match Packet::parse(payload, index as u64) {
                    Ok(packet) => {
                        if let Some(revolution) = assembler.push(&packet) {
                            flush(revolution)?;
                        }
                    }
                    Err(e) => {
                        bad += 1;
                        eprintln!("warning: {e}; skipped");
                    }
                }
            }
            if let Some(revolution) = assembler.finish() {
                flush(revolution)?;
            }
            println!("{} packets: {revolutions} revolutions, {points_total} points in {}; {bad} bad packets skipped", payloads.len(), args.output.display());
        }
        InputFormat::Kitti => {
            let points = kitti::parse(&bytes).with_context(|| args.input.display().to_string())?;
            write(&args.output, &pcd::write(&points, encoding))?;
            println!("{} points to {}", points.len(), args.output.display());
        }
        InputFormat::Pcd => {
            let cloud = pcd::read(&bytes).with_context(|| args.input.display().to_string())?;
            let out = if args.output.extension().is_some_and(|e| e == "bin") {
                kitti::write(&cloud.points)
            } else {
                pcd::write(&cloud.points, encoding)
            };
            write(&args.output, &out)?;
            println!(
                "{} points to {} ({} NaN points dropped)",
                cloud.points.len(),
                args.output.display(),
                cloud.dropped_nan
            );
        }
        InputFormat::Csv => bail!("CSV scans are an output of convert; replay them with `lidarfleet ingest --source file:PATH`"),
        InputFormat::Carmen => {
            let text = String::from_utf8_lossy(&bytes);
            let mut lines = vec![csv::HEADER.to_string()];
            let mut bad = 0;
            for record in carmen::read(text.as_bytes()) {
                match record {
                    Ok(carmen::Record::Laser(scan)) => {
                        let max = scan.max_range_m.unwrap_or(args.flaser_max_range_m);
                        let pose = |p: carmen::Pose| Some([p.x_m, p.y_m, p.theta_rad]);
                        lines.push(
                            csv::ScanRow {
                                stamp_ns: (scan.timestamp_s * 1e9).round() as u64,
                                angle_min_rad: scan.angle_min_rad,
                                angle_increment_rad: scan.angle_increment_rad,
                                range_min_m: 0.0,
                                range_max_m: max,
                                pose: pose(scan.pose),
                                odometry: pose(scan.odometry),
                                ranges_m: scan
                                    .ranges_m
                                    .iter()
                                    .map(|r| if *r >= max { f64::INFINITY } else { *r })
                                    .collect(),
                            }
                            .to_line(),
                        );
                    }
                    Ok(carmen::Record::Odometry(_)) => {}
                    Err(e) => {
                        bad += 1;
                        eprintln!("warning: {e}; skipped");
                    }
                }
            }
            write(&args.output, (lines.join("\n") + "\n").as_bytes())?;
            println!(
                "{} scans to {}; {bad} bad lines skipped",
                lines.len() - 1,
                args.output.display()
            );
        }
    }
    Ok(())
}
