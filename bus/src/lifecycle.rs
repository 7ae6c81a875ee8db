//! Process lifecycle: shutdown on SIGINT / SIGTERM, and health as a Zenoh liveliness token.

use zenoh::Session;

use crate::BusError;

/// Resolves when the process is asked to stop (SIGINT or SIGTERM).
pub async fn shutdown_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    let (Ok(mut interrupt), Ok(mut terminate)) = (signal(SignalKind::interrupt()), signal(SignalKind::terminate()))
    else {
        // Without signal handlers there is nothing to wait for but Ctrl-C through tokio.
        let _ = tokio::signal::ctrl_c().await;
        return;
    };
    tokio::select! {
        _ = interrupt.recv() => tracing::info!("SIGINT: shutting down"),
        _ = terminate.recv() => tracing::info!("SIGTERM: shutting down"),
    }
}

/// Declares `key` (from `keys::health`) as alive while the returned token is held. Other
/// processes see it disappear when this one exits or loses its link.
pub async fn declare_alive(session: &Session, key: &str) -> Result<zenoh::liveliness::LivelinessToken, BusError> {
    session
        .liveliness()
        .declare_token(key.to_string())
        .await
        .map_err(|e| BusError::zenoh("declare liveliness token", e))
}
