//! `lidarfleet router`: a Zenoh router on the zenoh crate every process links, so its version
//! always matches theirs and no separate `zenohd` build is needed.

use anyhow::Context;
use clap::Args;
use lidarfleet_bus::{access, lifecycle, metrics, Metrics, Mode, TransportOptions};
use lidarfleet_proto::RobotId;

#[derive(Debug, Args)]
pub struct RouterArgs {
    #[command(flatten)]
    pub transport: TransportOptions,
    #[arg(long, env = "LIDARFLEET_METRICS_ADDR", default_value = "127.0.0.1:0")]
    pub metrics_addr: String,
    /// Turns on access control: each robot named here (its certificate's common name) may use
    /// only `fleet/<robot>/**`; any other client is refused everything unless `--acl-base` names
    /// it. Needs `--tls-dir`.
    #[arg(long, env = "LIDARFLEET_ACL_ROBOTS", value_delimiter = ',')]
    pub acl_robots: Vec<RobotId>,
    /// Certificate names of the base-station services, which may read and write the whole fleet.
    #[arg(long, env = "LIDARFLEET_ACL_BASE", value_delimiter = ',')]
    pub acl_base: Vec<String>,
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
    let config = router_config(&args)?;
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("starting the router: {e}"))?;
    tracing::info!(
        listen = ?args.transport.listen,
        metrics = %addr,
        zid = %session.zid(),
        access_control = !args.acl_robots.is_empty() || !args.acl_base.is_empty(),
        "router up"
    );
    shutdown.wait().await;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
    metrics_task.abort();
    Ok(())
}

/// The router's Zenoh configuration: the transport options, and access control if asked for.
fn router_config(args: &RouterArgs) -> anyhow::Result<zenoh::Config> {
    let mut config = args.transport.to_config()?;
    if args.acl_robots.is_empty() && args.acl_base.is_empty() {
        return Ok(config);
    }
    anyhow::ensure!(
        args.transport.tls_dir.is_some(),
        "--acl-robots/--acl-base need --tls-dir: access control knows clients by their certificates"
    );
    let acl = access::fleet_access_control(&args.acl_robots, &args.acl_base);
    config
        .insert_json5("access_control", &acl.to_string())
        .map_err(|e| anyhow::anyhow!("access control: {e}"))?;
    Ok(config)
}
