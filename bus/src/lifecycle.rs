//! Process lifecycle: shutdown on SIGINT / SIGTERM ([`Shutdown`]), and health as a Zenoh
//! liveliness token ([`declare_alive`]).

use tokio::signal::unix::{signal, Signal, SignalKind};
use zenoh::Session;

use crate::BusError;

/// SIGINT and SIGTERM handlers. Install them first thing, so that a signal arriving while the
/// process is still starting is not fatal.
#[derive(Debug)]
pub struct Shutdown {
    interrupt: Signal,
    terminate: Signal,
}

impl Shutdown {
    pub fn install() -> std::io::Result<Self> {
        Ok(Self {
            interrupt: signal(SignalKind::interrupt())?,
            terminate: signal(SignalKind::terminate())?,
        })
    }

    /// Resolves when the process is asked to stop.
    pub async fn wait(&mut self) {
        tokio::select! {
            _ = self.interrupt.recv() => tracing::info!("SIGINT: shutting down"),
            _ = self.terminate.recv() => tracing::info!("SIGTERM: shutting down"),
        }
    }
}

/// Declares `key` (from `keys::health`) as alive while the returned token is held. Other
/// processes see it disappear when this one exits or loses its link.
pub async fn declare_alive(
    session: &Session,
    key: &str,
) -> Result<zenoh::liveliness::LivelinessToken, BusError> {
    session
        .liveliness()
        .declare_token(key.to_string())
        .await
        .map_err(|e| BusError::zenoh("declare liveliness token", e))
}

/// Lowers the calling thread's scheduling priority to `nice` (0 normal, 19 lowest), so that
/// under contention other threads run first. A thread that cannot be lowered runs on at normal
/// priority (logged).
pub fn lower_thread_priority(nice: i32) {
    // SAFETY: two system calls about the calling thread; no memory is handed over.
    let result =
        unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, nice) };
    if result != 0 {
        tracing::debug!(
            nice,
            "could not lower this thread's priority: {}",
            std::io::Error::last_os_error()
        );
    }
}
