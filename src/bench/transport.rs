//! Transport benchmark: for each payload size, one-way latency (p50, p99, lock-step: the next
//! message leaves when the last arrived) and throughput (back to back, reliable and blocking, for
//! a fixed time) of
//!
//! - `iceoryx2`: a loaned shared-memory slice written in place, subscriber woken by an event;
//! - `zenoh-peer`: two Zenoh sessions, peer to peer over loopback TCP;
//! - `zenoh-router`: two client sessions through a router session, loopback TCP.
//!
//! Both ends live in this process (so one clock serves both), on separate threads or sessions:
//! every byte still crosses shared memory or the TCP stack. Each message is filled in full by
//! the sender; the receiver reads the timestamp in its first 8 bytes.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use iceoryx2::prelude::*;
use lidarfleet_bus::{open_session, Mode, TransportOptions};
use zenoh::qos::{CongestionControl, Reliability};

use super::percentile;

#[derive(Debug, Args)]
pub struct TransportBenchArgs {
    /// Print one JSON object per line after the table.
    #[arg(long)]
    json: bool,
    /// Payload sizes in bytes.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "1024,16384,65536,262144,1048576,4194304"
    )]
    sizes: Vec<usize>,
    /// Messages timed for latency per size and transport.
    #[arg(long, default_value_t = 300)]
    samples: usize,
    /// Seconds of back-to-back sending for throughput.
    #[arg(long, default_value_t = 1.0)]
    throughput_s: f64,
}

#[derive(Debug, Clone)]
struct Row {
    transport: &'static str,
    payload_bytes: usize,
    p50_us: f64,
    p99_us: f64,
    msgs_per_s: f64,
}

fn stamp(payload: &mut [u8], origin: Instant, seq: u8) {
    payload.fill(seq);
    let now = origin.elapsed().as_nanos() as u64;
    payload[..8].copy_from_slice(&now.to_le_bytes());
}

fn latency_us(payload: &[u8], origin: Instant) -> f64 {
    let mut sent = [0u8; 8];
    sent.copy_from_slice(&payload[..8]);
    (origin.elapsed().as_nanos() as u64).saturating_sub(u64::from_le_bytes(sent)) as f64 / 1e3
}

pub async fn run(args: TransportBenchArgs) -> anyhow::Result<()> {
    if args.sizes.iter().any(|s| *s < 8) {
        anyhow::bail!("--sizes: every payload must hold the 8-byte timestamp");
    }
    let mut rows = Vec::new();
    for &size in &args.sizes {
        let args_copy = (args.samples, args.throughput_s);
        rows.push(
            tokio::task::spawn_blocking(move || iceoryx2_row(size, args_copy.0, args_copy.1))
                .await??,
        );
        rows.push(zenoh_row("zenoh-peer", size, &args).await?);
        rows.push(zenoh_row("zenoh-router", size, &args).await?);
    }
    println!("| transport | payload | p50 (us) | p99 (us) | msgs/s | MB/s |");
    println!("|---|---:|---:|---:|---:|---:|");
    for r in &rows {
        println!(
            "| {} | {} | {:.1} | {:.1} | {:.0} | {:.0} |",
            r.transport,
            human_bytes(r.payload_bytes),
            r.p50_us,
            r.p99_us,
            r.msgs_per_s,
            r.msgs_per_s * r.payload_bytes as f64 / 1e6
        );
    }
    if args.json {
        for r in &rows {
            println!(
                "{}",
                serde_json::json!({"transport": r.transport, "payload_bytes": r.payload_bytes, "p50_us": r.p50_us, "p99_us": r.p99_us, "msgs_per_s": r.msgs_per_s})
            );
        }
    }
    Ok(())
}

fn human_bytes(n: usize) -> String {
    if n >= 1 << 20 {
        format!("{} MiB", n >> 20)
    } else if n >= 1 << 10 {
        format!("{} KiB", n >> 10)
    } else {
        format!("{n} B")
    }
}

fn iceoryx2_row(size: usize, samples: usize, throughput_s: f64) -> anyhow::Result<Row> {
    let err = |what: &'static str| {
        move |e: &dyn std::fmt::Debug| anyhow::anyhow!("iceoryx2 {what}: {e:?}")
    };
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc_threadsafe::Service>()
        .map_err(|e| err("node")(&e))?;
    let name = format!("lidarfleet/bench/{}/{size}", std::process::id());
    let service = node
        .service_builder(&ServiceName::new(&name).map_err(|e| err("name")(&e))?)
        .publish_subscribe::<[u8]>()
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(16)
        .open_or_create()
        .map_err(|e| err("service")(&e))?;
    let event = node
        .service_builder(&ServiceName::new(&format!("{name}/ready")).map_err(|e| err("name")(&e))?)
        .event()
        .open_or_create()
        .map_err(|e| err("event service")(&e))?;
    let publisher = service
        .publisher_builder()
        .initial_max_slice_len(size)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .map_err(|e| err("publisher")(&e))?;
    let notifier = event
        .notifier_builder()
        .create()
        .map_err(|e| err("notifier")(&e))?;
    let origin = Instant::now();
    let (to_sender, from_receiver) = mpsc::channel::<Option<f64>>();
    let (stop_tx, stop_rx) = mpsc::channel::<()>();
    let subscriber = service
        .subscriber_builder()
        .create()
        .map_err(|e| err("subscriber")(&e))?;
    let listener = event
        .listener_builder()
        .create()
        .map_err(|e| err("listener")(&e))?;
    let receiver = std::thread::spawn(move || -> anyhow::Result<u64> {
        let mut received = 0u64;
        loop {
            while let Some(sample) = subscriber
                .receive()
                .map_err(|e| anyhow::anyhow!("receive: {e:?}"))?
            {
                received += 1;
                let _ = to_sender.send(Some(latency_us(sample.payload(), origin)));
            }
            if stop_rx.try_recv().is_ok() {
                return Ok(received);
            }
            let _ = listener.timed_wait(|_| {}, Duration::from_millis(10));
        }
    });
    let send = |seq: u8| -> anyhow::Result<()> {
        let mut sample = publisher
            .loan_slice_uninit(size)
            .map_err(|e| anyhow::anyhow!("loan: {e:?}"))?;
        for byte in sample.payload_mut() {
            byte.write(0);
        }
        // SAFETY: every byte of the slice was written just above.
        let mut sample = unsafe { sample.assume_init() };
        stamp(sample.payload_mut(), origin, seq);
        sample.send().map_err(|e| anyhow::anyhow!("send: {e:?}"))?;
        notifier
            .notify()
            .map_err(|e| anyhow::anyhow!("notify: {e:?}"))?;
        Ok(())
    };
    let mut latencies = Vec::with_capacity(samples);
    for i in 0..samples + 10 {
        send(i as u8)?;
        let latency = from_receiver
            .recv_timeout(Duration::from_secs(2))
            .context("iceoryx2 message lost")?;
        if i >= 10 {
            latencies.extend(latency);
        }
    }
    let started = Instant::now();
    let mut sent = 0u64;
    while started.elapsed().as_secs_f64() < throughput_s {
        send(sent as u8)?;
        sent += 1;
        while from_receiver.try_recv().is_ok() {}
    }
    let _ = stop_tx.send(());
    let received = receiver
        .join()
        .map_err(|_| anyhow::anyhow!("receiver thread panicked"))??
        - (samples as u64 + 10);
    let elapsed = started.elapsed().as_secs_f64();
    latencies.sort_by(f64::total_cmp);
    Ok(Row {
        transport: "iceoryx2",
        payload_bytes: size,
        p50_us: percentile(&latencies, 0.5),
        p99_us: percentile(&latencies, 0.99),
        msgs_per_s: received as f64 / elapsed,
    })
}

async fn zenoh_row(
    transport: &'static str,
    size: usize,
    args: &TransportBenchArgs,
) -> anyhow::Result<Row> {
    let endpoint = format!(
        "tcp/127.0.0.1:{}",
        lidarfleet_bus::ports::free_loopback_port()?
    );
    let mut keep_alive = Vec::new();
    let (publisher_options, subscriber_options) = if transport == "zenoh-router" {
        let router = TransportOptions {
            mode: Mode::Router,
            ..TransportOptions::peer(&[&endpoint], &[])
        };
        keep_alive.push(open_session(&router).await?);
        let client = TransportOptions {
            mode: Mode::Client,
            ..TransportOptions::peer(&[], &[&endpoint])
        };
        (client.clone(), client)
    } else {
        (
            TransportOptions::peer(&[&endpoint], &[]),
            TransportOptions::peer(&["tcp/127.0.0.1:0"], &[&endpoint]),
        )
    };
    let sender = open_session(&publisher_options).await?;
    let receiver = open_session(&subscriber_options).await?;
    let key = format!("bench/{}/{transport}/{size}", std::process::id());
    let origin = Instant::now();
    let (to_sender, from_receiver) = mpsc::channel::<f64>();
    let _subscriber = receiver
        .declare_subscriber(key.clone())
        .callback(move |sample| {
            let _ = to_sender.send(latency_us(&sample.payload().to_bytes(), origin));
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscriber: {e}"))?;
    let publisher = sender
        .declare_publisher(key)
        .reliability(Reliability::Reliable)
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(|e| anyhow::anyhow!("publisher: {e}"))?;
    let connected = Instant::now();
    while !publisher
        .matching_status()
        .await
        .map(|s| s.matching())
        .unwrap_or(false)
    {
        if connected.elapsed() > Duration::from_secs(10) {
            anyhow::bail!("{transport}: the subscriber never matched");
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut latencies = Vec::with_capacity(args.samples);
    for i in 0..args.samples + 10 {
        let mut payload = vec![0u8; size];
        stamp(&mut payload, origin, i as u8);
        publisher
            .put(payload)
            .await
            .map_err(|e| anyhow::anyhow!("put: {e}"))?;
        let latency =
            tokio::task::block_in_place(|| from_receiver.recv_timeout(Duration::from_secs(5)))
                .with_context(|| format!("{transport}: message lost"))?;
        if i >= 10 {
            latencies.push(latency);
        }
    }
    let started = Instant::now();
    let mut sent = 0u64;
    while started.elapsed().as_secs_f64() < args.throughput_s {
        let mut payload = vec![0u8; size];
        stamp(&mut payload, origin, sent as u8);
        publisher
            .put(payload)
            .await
            .map_err(|e| anyhow::anyhow!("put: {e}"))?;
        sent += 1;
    }
    // Count what arrived, waiting for the tail.
    let mut received = 0u64;
    let deadline = Instant::now() + Duration::from_secs(5);
    while received < sent && Instant::now() < deadline {
        if tokio::task::block_in_place(|| from_receiver.recv_timeout(Duration::from_millis(200)))
            .is_ok()
        {
            received += 1;
        }
    }
    let elapsed = started.elapsed().as_secs_f64();
    latencies.sort_by(f64::total_cmp);
    drop(publisher);
    for session in [sender, receiver].into_iter().chain(keep_alive) {
        let _ = session.close().await;
    }
    Ok(Row {
        transport,
        payload_bytes: size,
        p50_us: percentile(&latencies, 0.5),
        p99_us: percentile(&latencies, 0.99),
        msgs_per_s: received as f64 / elapsed,
    })
}
