//! The fleet's security on one host: a router started as the base station's is (`lidarfleet
//! router` over mutual TLS, access control by certificate name), certificates from `lidarfleet
//! certs`, and clients holding different identities, or none.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::{free_port, keep_putting, lidarfleet, received, Process};
use lidarfleet_bus::{Mode, TransportOptions};

/// Certificates for r1, r2 and the base station, and a router enforcing the fleet's rules.
struct Fleet {
    certs: PathBuf,
    endpoint: String,
    _router: Process,
}

impl Fleet {
    /// With `acl` false, the router checks certificates but lets everyone use every key.
    ///
    /// Ready means a session with the base station's certificate has opened, not that the port
    /// accepts TCP: a port taken between choosing it and the router binding it (by another test's
    /// router or client) would otherwise pass for this router, and a router that has bound its port
    /// may not yet have TLS ready.
    async fn start(name: &str, acl: bool) -> Self {
        let certs = std::env::temp_dir().join(format!("lidarfleet-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&certs);
        make_certs(&certs, &["--robots", "r1,r2"]);
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let port = free_port();
            let mut router = lidarfleet();
            router.args([
                "router",
                "--listen",
                &format!("tls/127.0.0.1:{port}"),
                "--tls-dir",
                certs.join("router").to_str().unwrap(),
            ]);
            if acl {
                router.args(["--acl-robots", "r1,r2", "--acl-base", "base"]);
            }
            // The name the router's certificate carries, as a robot's endpoint names it.
            let endpoint = format!("tls/localhost:{port}");
            let mut router = Process::start(&mut router);
            while router.is_running() {
                let base = client_at(&endpoint, Some(certs.join("base")));
                if let Ok(session) = lidarfleet_bus::open_session(&base).await {
                    session.close().await.unwrap();
                    return Self {
                        certs,
                        endpoint,
                        _router: router,
                    };
                }
                assert!(
                    Instant::now() < deadline,
                    "the {name} router never took a session"
                );
                tokio::time::sleep(Duration::from_millis(200)).await;
            }
            // It exited, most likely because the port was taken meanwhile: another port. (No
            // `Fleet` was made for it, whose drop would remove the certificates.)
            assert!(Instant::now() < deadline, "the {name} router keeps exiting");
        }
    }

    fn client(&self, identity: Option<&str>) -> TransportOptions {
        client_at(&self.endpoint, identity.map(|name| self.certs.join(name)))
    }

    async fn open(&self, identity: &str) -> zenoh::Session {
        lidarfleet_bus::open_session(&self.client(Some(identity)))
            .await
            .unwrap()
    }
}

/// A client of the router at `endpoint` holding the identity in `tls_dir`, if any.
fn client_at(endpoint: &str, tls_dir: Option<PathBuf>) -> TransportOptions {
    TransportOptions {
        mode: Mode::Client,
        connect: vec![endpoint.to_string()],
        tls_dir,
        ..Default::default()
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.certs);
    }
}

fn make_certs(out: &Path, extra: &[&str]) {
    let status = lidarfleet()
        .args(["certs", "--out", out.to_str().unwrap()])
        .args(extra)
        .stdout(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success(), "lidarfleet certs failed");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_without_the_fleets_certificate_cannot_connect() {
    let fleet = Fleet::start("no-cert", true).await;
    // TLS that trusts the router, but offers no certificate of its own.
    let mut config = fleet.client(None).to_config().unwrap();
    let ca = fleet.certs.join("base/ca.pem");
    config
        .insert_json5(
            "transport/link/tls/root_ca_certificate",
            &format!("{:?}", ca.display().to_string()),
        )
        .unwrap();
    let refused = zenoh::open(config).await;
    assert!(refused.is_err(), "a client without a certificate connected");

    // Plain TCP to the TLS port.
    let mut plain = fleet.client(None);
    plain.connect = vec![fleet.endpoint.replace("tls/", "tcp/")];
    assert!(lidarfleet_bus::open_session(&plain).await.is_err());

    // A certificate that another authority signed.
    let stranger = fleet.certs.join("stranger");
    make_certs(&stranger, &["--robots", "r1"]);
    let mut forged = fleet.client(None);
    forged.tls_dir = Some(stranger.join("r1"));
    assert!(
        lidarfleet_bus::open_session(&forged).await.is_err(),
        "a certificate of another authority was accepted"
    );

    // The fleet's own certificate does connect.
    fleet.open("r1").await.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_can_neither_publish_nor_read_under_another_robots_keys() {
    // Without access control, r2 could speak for r1: what the test below checks is the rules.
    {
        let open = Fleet::start("no-acl", false).await;
        let base = open.open("base").await;
        let r2 = open.open("r2").await;
        let forged = base.declare_subscriber("fleet/r1/intruder").await.unwrap();
        keep_putting(&r2, "fleet/r1/intruder", Duration::from_secs(2)).await;
        assert!(received(&forged, Duration::from_secs(2)).await.is_some());
    }
    let fleet = Fleet::start("acl", true).await;
    let base = fleet.open("base").await;
    let r1 = fleet.open("r1").await;
    let r2 = fleet.open("r2").await;

    // r2 impersonating r1: the base station hears nothing of it, but does hear r2's own key,
    // so r2 was connected and its puts were routed.
    common::assert_r2_cannot_speak_for_r1(&base, &r2).await;

    // r2 listening to r1: r1's puts reach the base station, not r2.
    let spy = r2.declare_subscriber("fleet/r1/**").await.unwrap();
    let base_r1 = base.declare_subscriber("fleet/r1/**").await.unwrap();
    keep_putting(&r1, "fleet/r1/safety/state", Duration::from_secs(3)).await;
    assert_eq!(
        received(&base_r1, Duration::from_secs(2)).await.as_deref(),
        Some("fleet/r1/safety/state")
    );
    assert_eq!(received(&spy, Duration::from_millis(500)).await, None);

    // And r1 may not publish outside the fleet's keys at all.
    let outside = base.declare_subscriber("elsewhere/**").await.unwrap();
    keep_putting(&r1, "elsewhere/r1", Duration::from_secs(2)).await;
    assert_eq!(received(&outside, Duration::from_millis(500)).await, None);
}

#[test]
fn certs_keeps_the_authority_and_existing_identities() {
    let out = std::env::temp_dir().join(format!("lidarfleet-certs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    make_certs(&out, &["--robots", "r1"]);
    let ca = std::fs::read_to_string(out.join("ca/ca.pem")).unwrap();
    let r1 = std::fs::read_to_string(out.join("r1/cert.pem")).unwrap();
    // Adding a robot later: same authority, r1 untouched.
    make_certs(&out, &["--robots", "r1,r3"]);
    assert_eq!(std::fs::read_to_string(out.join("ca/ca.pem")).unwrap(), ca);
    assert_eq!(
        std::fs::read_to_string(out.join("r1/cert.pem")).unwrap(),
        r1
    );
    assert_eq!(std::fs::read_to_string(out.join("r3/ca.pem")).unwrap(), ca);
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(out.join("r3/key.pem"))
        .unwrap()
        .permissions()
        .mode();
    assert_eq!(mode & 0o077, 0, "a private key others can read");
    // A robot id that is not one is refused by name.
    let bad = lidarfleet()
        .args(["certs", "--out", out.to_str().unwrap(), "--robots", "R 1"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("R 1"));
    // Nor may an identity take the authority's folder.
    let clash = lidarfleet()
        .args(["certs", "--out", out.to_str().unwrap(), "--robots", "ca"])
        .output()
        .unwrap();
    assert!(
        !clash.status.success(),
        "a robot called ca replaced the authority"
    );
    assert_eq!(std::fs::read_to_string(out.join("ca/ca.pem")).unwrap(), ca);
    std::fs::remove_dir_all(&out).unwrap();
}
