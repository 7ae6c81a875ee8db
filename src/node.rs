//! What every process does around its work: metrics endpoint, Zenoh session, liveliness token,
//! clean shutdown on SIGINT / SIGTERM.

use std::future::Future;

use anyhow::Context;
use clap::Args;
use lidarfleet_bus::{lifecycle, metrics, open_session, Metrics, TransportOptions};
use lidarfleet_proto::keys;

/// Options every process takes.
#[derive(Debug, Clone, Args)]
pub struct NodeArgs {
    #[command(flatten)]
    pub transport: TransportOptions,
    /// Where to serve Prometheus metrics (`/metrics`); port 0 picks a free one.
    #[arg(long, env = "LIDARFLEET_METRICS_ADDR", default_value = "127.0.0.1:0")]
    pub metrics_addr: String,
    /// The robot this process serves (`r1`, ...), or `base` for a base-station process.
    /// Defaults to `r1` for robot processes and `base` for base-station ones.
    #[arg(long = "robot", env = "LIDARFLEET_ROBOT")]
    pub robot: Option<String>,
}

/// Processes that run on the base station by default.
const BASE_PROCESSES: [&str; 3] = ["monitor", "record", "replay"];

impl NodeArgs {
    /// `--robot`, or the process's default.
    pub fn member(&self, process: &str) -> String {
        self.robot.clone().unwrap_or_else(|| {
            if BASE_PROCESSES.contains(&process) {
                keys::BASE.to_string()
            } else {
                "r1".to_string()
            }
        })
    }
}

/// What a process's `run` gets.
#[derive(Debug, Clone)]
pub struct NodeContext {
    pub session: zenoh::Session,
    pub metrics: Metrics,
}

/// Sets up the process, runs `run` until it ends or a signal arrives, then closes the session.
pub async fn serve<F, Fut>(process: &str, args: NodeArgs, run: F) -> anyhow::Result<()>
where
    F: FnOnce(NodeContext) -> Fut,
    Fut: Future<Output = anyhow::Result<()>>,
{
    let mut shutdown = lifecycle::Shutdown::install().context("installing signal handlers")?;
    let member = args.member(process);
    let metrics = Metrics::new(process, &member);
    let (addr, serving) = metrics::serve(metrics.clone(), &args.metrics_addr).await?;
    tracing::info!(process, metrics = %format!("http://{addr}/metrics"), "serving metrics");
    let metrics_task = tokio::spawn(serving);
    let session = open_session(&args.transport)
        .await
        .context("opening the Zenoh session")?;
    let health_key = if member == keys::BASE {
        keys::base_health(process)
    } else {
        keys::health(&member.parse().context("--robot")?, process)
    };
    let token = lifecycle::declare_alive(&session, &health_key).await?;
    let ctx = NodeContext {
        session: session.clone(),
        metrics,
    };
    let result = tokio::select! {
        result = run(ctx) => result,
        _ = shutdown.wait() => Ok(()),
    };
    drop(token);
    if let Err(e) = session.close().await {
        tracing::warn!("closing the Zenoh session: {e}");
    }
    metrics_task.abort();
    tracing::info!(process, "stopped");
    result
}
