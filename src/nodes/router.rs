//! `lidarfleet router`: a Zenoh router on the zenoh crate every process links, so its version
//! always matches theirs and no separate `zenohd` build is needed.

use anyhow::Context;
use clap::Args;
use lidarfleet_bus::{lifecycle, metrics, open_session, Metrics, Mode, TransportOptions};

#[derive(Debug, Args)]
pub struct RouterArgs {
    #[command(flatten)]
    pub transport: TransportOptions,
    #[arg(long, env = "LIDARFLEET_METRICS_ADDR", default_value = "127.0.0.1:0")]
    pub metrics_addr: String,
}

pub async fn run(mut args: RouterArgs) -> anyhow::Result<()> {
    let mut shutdown = lifecycle::Shutdown::install().context("installing signal handlers")?;
    args.transport.mode = Mode::Router;
    if args.transport.listen.is_empty() && args.transport.config_file.is_none() {
        args.transport.listen = vec!["tcp/127.0.0.1:7447".into()];
    }
    let metrics = Metrics::new("router", "base");
    let (addr, serving) = metrics::serve(metrics, &args.metrics_addr).await?;
    let metrics_task = tokio::spawn(serving);
    let session = open_session(&args.transport)
        .await
        .context("starting the router")?;
    tracing::info!(listen = ?args.transport.listen, metrics = %addr, zid = %session.zid(), "router up");
    shutdown.wait().await;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
    metrics_task.abort();
    Ok(())
}
