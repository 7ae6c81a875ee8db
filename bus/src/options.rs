//! The one set of Zenoh options every lidarfleet binary takes.
//!
//! Precedence: a Zenoh config file (`--zenoh-config`, or `LIDARFLEET_ZENOH_CONFIG`) is read
//! first; then the mode, endpoints and scouting options given on the command line or in the
//! environment replace what it says.
//!
//! The default is a peer that listens on an ephemeral loopback port and connects to nothing:
//! no router and no multicast are needed, and nothing leaves the host. Processes find each other
//! through `--connect` (the demo connects every process to the monitor, and Zenoh's gossip
//! spreads the other peers' addresses over that link).

use std::path::PathBuf;

use clap::{Args, ValueEnum};
use serde::Deserialize;

use crate::BusError;

/// Zenoh's three roles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Talks directly to other peers; the default.
    #[default]
    Peer,
    /// Talks only through a router (small robots, or across networks).
    Client,
    /// Routes for clients and other routers (the base station).
    Router,
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
            Mode::Router => "router",
        }
    }
}

/// Zenoh session options, shared by every binary (`#[command(flatten)]`).
#[derive(Debug, Clone, Args, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TransportOptions {
    /// Zenoh role of this process.
    #[arg(long = "zenoh-mode", env = "LIDARFLEET_ZENOH_MODE", value_enum, default_value_t = Mode::Peer)]
    pub mode: Mode,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447` (repeatable).
    #[arg(long = "listen", env = "LIDARFLEET_LISTEN", value_delimiter = ',')]
    pub listen: Vec<String>,
    /// Endpoints to connect to, e.g. `tcp/127.0.0.1:7447` (repeatable).
    #[arg(long = "connect", env = "LIDARFLEET_CONNECT", value_delimiter = ',')]
    pub connect: Vec<String>,
    /// A Zenoh JSON5 config file (TLS, access control, ...); the options above override it.
    #[arg(long = "zenoh-config", env = "LIDARFLEET_ZENOH_CONFIG")]
    pub config_file: Option<PathBuf>,
    /// Discover peers by UDP multicast on the LAN (off by default: nothing leaves the host).
    #[arg(long = "multicast", env = "LIDARFLEET_MULTICAST")]
    pub multicast: bool,
    /// A folder holding this process's identity, as `lidarfleet certs` writes it: `ca.pem` (the
    /// fleet's authority), `cert.pem` and `key.pem`. Every `tls/` link, listening or connecting,
    /// then uses it, and both ends must prove who they are (mutual TLS).
    #[arg(long = "tls-dir", env = "LIDARFLEET_TLS_DIR")]
    pub tls_dir: Option<PathBuf>,
}

impl Default for TransportOptions {
    fn default() -> Self {
        Self {
            mode: Mode::Peer,
            listen: Vec::new(),
            connect: Vec::new(),
            config_file: None,
            multicast: false,
            tls_dir: None,
        }
    }
}

impl TransportOptions {
    /// Options for a peer that listens on `listen` and connects to `connect`; used by tests and
    /// the demo.
    pub fn peer(listen: &[&str], connect: &[&str]) -> Self {
        Self {
            listen: listen.iter().map(|s| s.to_string()).collect(),
            connect: connect.iter().map(|s| s.to_string()).collect(),
            ..Self::default()
        }
    }

    /// The Zenoh configuration these options describe.
    pub fn to_config(&self) -> Result<zenoh::Config, BusError> {
        let mut config = match &self.config_file {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| BusError::Config {
                option: "zenoh-config",
                reason: format!("{}: {e}", path.display()),
            })?,
            None => zenoh::Config::default(),
        };
        let set = |config: &mut zenoh::Config, option: &'static str, key: &str, value: String| {
            config
                .insert_json5(key, &value)
                .map_err(|e| BusError::Config {
                    option,
                    reason: format!("{value}: {e}"),
                })
        };
        set(
            &mut config,
            "zenoh-mode",
            "mode",
            format!("{:?}", self.mode.as_str()),
        )?;
        let listen = if self.listen.is_empty() && self.config_file.is_none() {
            vec!["tcp/127.0.0.1:0".to_string()]
        } else {
            self.listen.clone()
        };
        if !listen.is_empty() {
            set(
                &mut config,
                "listen",
                "listen/endpoints",
                json_list(&listen),
            )?;
        }
        if !self.connect.is_empty() {
            set(
                &mut config,
                "connect",
                "connect/endpoints",
                json_list(&self.connect),
            )?;
        }
        if self.config_file.is_none() {
            // A robot whose link comes back (a cut cable, a router restart) reconnects within a
            // second or two, rather than Zenoh's default back-off of up to 4 s after an attempt
            // that may hang for 10 s while the network is down: attempts retry every second at
            // most, and one that has not opened in 2.5 s is given up (a TLS handshake on a LAN
            // takes milliseconds).
            set(
                &mut config,
                "connect",
                "transport/unicast/open_timeout",
                "2500".into(),
            )?;
            set(
                &mut config,
                "connect",
                "connect/retry",
                r#"{"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}"#
                    .into(),
            )?;
        }
        if self.config_file.is_none() || self.multicast {
            set(
                &mut config,
                "multicast",
                "scouting/multicast/enabled",
                self.multicast.to_string(),
            )?;
        }
        if let Some(dir) = &self.tls_dir {
            for (key, file) in tls_files(dir)? {
                set(
                    &mut config,
                    "tls-dir",
                    key,
                    format!("{:?}", file.display().to_string()),
                )?;
            }
            set(
                &mut config,
                "tls-dir",
                "transport/link/tls/enable_mtls",
                "true".into(),
            )?;
        }
        Ok(config)
    }
}

/// Zenoh's TLS settings and the files in `dir` that fill them; a missing file is named.
fn tls_files(dir: &std::path::Path) -> Result<Vec<(&'static str, PathBuf)>, BusError> {
    let wanted = [
        ("transport/link/tls/root_ca_certificate", "ca.pem"),
        ("transport/link/tls/listen_certificate", "cert.pem"),
        ("transport/link/tls/listen_private_key", "key.pem"),
        ("transport/link/tls/connect_certificate", "cert.pem"),
        ("transport/link/tls/connect_private_key", "key.pem"),
    ];
    wanted
        .into_iter()
        .map(|(key, name)| {
            let file = dir.join(name);
            if file.is_file() {
                Ok((key, file))
            } else {
                Err(BusError::Config {
                    option: "tls-dir",
                    reason: format!(
                        "{} is missing (make the fleet's certificates with `lidarfleet certs`)",
                        file.display()
                    ),
                })
            }
        })
        .collect()
}

fn json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items.iter().map(|s| format!("{s:?}")).collect();
    format!("[{}]", quoted.join(","))
}

/// Opens a Zenoh session from `options`.
pub async fn open_session(options: &TransportOptions) -> Result<zenoh::Session, BusError> {
    let config = options.to_config()?;
    zenoh::open(config)
        .await
        .map_err(|e| BusError::zenoh("open session", e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_endpoints_are_refused_with_the_option_named() {
        let options = TransportOptions::peer(&["not-an-endpoint"], &[]);
        match options.to_config() {
            Err(BusError::Config { option, .. }) => assert_eq!(option, "listen"),
            other => panic!("expected a config error, got {other:?}"),
        }
    }

    #[test]
    fn a_missing_config_file_is_named() {
        let options = TransportOptions {
            config_file: Some("/nonexistent/z.json5".into()),
            ..Default::default()
        };
        let error = options.to_config().unwrap_err().to_string();
        assert!(error.contains("/nonexistent/z.json5"), "{error}");
    }

    #[test]
    fn a_tls_dir_without_its_key_is_named() {
        let dir = std::env::temp_dir().join(format!("lidarfleet-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("ca.pem"), "x").unwrap();
        std::fs::write(dir.join("cert.pem"), "x").unwrap();
        let options = TransportOptions {
            tls_dir: Some(dir.clone()),
            ..Default::default()
        };
        let error = options.to_config().unwrap_err().to_string();
        assert!(
            error.contains("tls-dir") && error.contains("key.pem"),
            "{error}"
        );
        std::fs::write(dir.join("key.pem"), "x").unwrap();
        let text = format!("{}", options.to_config().unwrap());
        assert!(
            text.contains("cert.pem") && text.contains("enable_mtls"),
            "{text}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn defaults_make_a_loopback_peer_without_multicast() {
        let config = TransportOptions::default().to_config().unwrap();
        let text = format!("{config}");
        assert!(text.contains("127.0.0.1:0"), "{text}");
        assert!(text.contains("\"period_max_ms\":1000"), "{text}");
    }
}
