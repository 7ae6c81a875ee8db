//! Robots that drop off the network silently (out of Wi-Fi range: no FIN, no reset) must not
//! stall the router for the rest of the fleet.
//!
//! r1 and r3 run in their own network namespace, joined to the host by a veth pair; the router
//! and r2 run on the host, all over mutual TLS as deployed. The link is taken down on the
//! namespace's side, so the router's packets to r1 and r3 vanish and its keep-alives stay
//! unacknowledged in the sockets' send queues. Their leases run out 10 s into the cut and the
//! router closes both links; r2's odometry, through the same router, must keep arriving, and
//! r1's and r3's must come back once the link does.
//!
//! Kept as a check of the router alone. The stall the Compose test showed (docs/BENCHMARKS.md:
//! r2's streams stopped at the base for up to 11 s late in r1's cut, with both of the router's
//! receiving threads asleep in closes waiting out Zenoh's 10 s linger; the build now sets it
//! to 0, `.cargo/config.toml`) did not show here before that change, over plain TCP or TLS,
//! with clients or peers, even where both threads were seen asleep so for 10 s. Needs root and
//! `ip netns`; skipped, saying so, without them.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::{free_port, lidarfleet, Gap, Process};
use lidarfleet_proto::{keys, RobotId};

/// A network namespace with a veth pair to the host, deleted (with the pair) when dropped.
struct Namespace {
    name: String,
    /// The end inside the namespace.
    inner: String,
    host_ip: String,
}

impl Namespace {
    fn create() -> Result<Self, String> {
        let id = std::process::id() % 100_000;
        let name = format!("lfdl{id}");
        let (outer, inner) = (format!("lfdl{id}h"), format!("lfdl{id}n"));
        let subnet = format!("10.213.{}", id % 250);
        let host_ip = format!("{subnet}.1");
        let namespace = Self {
            name: name.clone(),
            inner: inner.clone(),
            host_ip: host_ip.clone(),
        };
        ip(&["netns", "add", &name])?;
        let steps: [&[&str]; 6] = [
            &[
                "link", "add", &outer, "type", "veth", "peer", "name", &inner,
            ],
            &["link", "set", &inner, "netns", &name],
            &["addr", "add", &format!("{host_ip}/30"), "dev", &outer],
            &["link", "set", &outer, "up"],
            &[
                "-n",
                &name,
                "addr",
                "add",
                &format!("{subnet}.2/30"),
                "dev",
                &inner,
            ],
            &["-n", &name, "link", "set", &inner, "up"],
        ];
        for step in steps {
            ip(step)?;
        }
        ip(&["-n", &name, "link", "set", "lo", "up"])?;
        Ok(namespace)
    }

    /// Takes the link up or down on the namespace's side.
    fn link(&self, up: bool) {
        let state = if up { "up" } else { "down" };
        ip(&["-n", &self.name, "link", "set", &self.inner, state]).unwrap();
    }

    /// `lidarfleet` run inside the namespace.
    fn lidarfleet(&self) -> Command {
        let mut command = Command::new("ip");
        command
            .args([
                "netns",
                "exec",
                &self.name,
                env!("CARGO_BIN_EXE_lidarfleet"),
            ])
            .env("LIDARFLEET_LOG", "warn")
            .stdin(std::process::Stdio::null());
        command
    }
}

impl Drop for Namespace {
    fn drop(&mut self) {
        let _ = ip(&["netns", "del", &self.name]);
    }
}

fn ip(args: &[&str]) -> Result<(), String> {
    let output = Command::new("ip")
        .args(args)
        .output()
        .map_err(|e| format!("ip: {e}"))?;
    if output.status.success() {
        Ok(())
    } else {
        Err(format!(
            "ip {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&output.stderr).trim()
        ))
    }
}

/// The fleet's identities (`lidarfleet certs`) in a temporary folder, removed when dropped.
struct Certificates(PathBuf);

impl Certificates {
    fn make(router_address: &str) -> Self {
        let folder =
            std::env::temp_dir().join(format!("lidarfleet-dead-link-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&folder);
        let status = lidarfleet()
            .arg("certs")
            .arg("--out")
            .arg(&folder)
            .args(["--robots", "r1,r2,r3", "--router-names", router_address])
            .stdout(std::process::Stdio::null())
            .status()
            .unwrap();
        assert!(status.success(), "lidarfleet certs failed");
        Self(folder)
    }
}

impl Drop for Certificates {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A simulator for `robot`, a client of the router at `router`, without the 3D LiDAR and the
/// camera (odometry and the 2D scans are what is watched).
fn sim(mut command: Command, robot: &str, router: &str, certs: &Path) -> Process {
    command.args([
        "sim",
        "--robot",
        robot,
        "--zenoh-mode",
        "client",
        "--connect",
        router,
        "--no-lidar3d",
        "--no-camera",
        "--tls-dir",
    ]);
    Process::start(command.arg(certs.join(robot)))
}

/// The robots behind the link that is cut.
const GONE: [&str; 2] = ["r1", "r3"];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_gone_silently_does_not_stall_the_router_for_the_others() {
    let namespace = match Namespace::create() {
        Ok(namespace) => namespace,
        Err(why) => {
            println!(
                "skipped: no network namespace to put {GONE:?} in ({why}); needs root and `ip`"
            );
            return;
        }
    };
    // As deployed: mutual TLS, the router's certificate naming the address robots reach it at.
    let certs = Certificates::make(&namespace.host_ip);
    let address = format!("{}:{}", namespace.host_ip, free_port());
    let router = format!("tls/{address}");
    let _router = Process::start(
        lidarfleet()
            .args(["router", "--listen", &router, "--tls-dir"])
            .arg(certs.0.join("router")),
    );
    common::wait_for("the router to listen", Duration::from_secs(30), || {
        std::net::TcpStream::connect(&address).ok()
    });
    // Two robots behind the cut (several links die at once, as with a robot's several
    // processes; each close blocked one of the router's two receiving threads) and one on the
    // host.
    let _gone: Vec<Process> = GONE
        .iter()
        .map(|robot| sim(namespace.lidarfleet(), robot, &router, &certs.0))
        .collect();
    // And, behind the cut too, a process that the router sends a stream to (r2's): Zenoh's
    // queue to it holds data when the link dies, as the router's to a robot's processes do.
    let _listener = Process::start(
        namespace
            .lidarfleet()
            .args([
                "monitor",
                "--robot",
                "r2",
                "--zenoh-mode",
                "client",
                "--connect",
                &router,
            ])
            .arg("--tls-dir")
            .arg(certs.0.join("base"))
            .stdout(std::process::Stdio::null()),
    );
    let _r2 = sim(lidarfleet(), "r2", &router, &certs.0);
    let options = lidarfleet_bus::TransportOptions {
        mode: lidarfleet_bus::Mode::Client,
        connect: vec![router.clone()],
        tls_dir: Some(certs.0.join("base")),
        ..Default::default()
    };
    let session = lidarfleet_bus::open_session(&options).await.unwrap();
    let mut heard = Vec::new();
    for robot in GONE.iter().chain(["r2"].iter()) {
        heard.push(
            common::arrivals(&session, &keys::odometry(&RobotId::new(*robot).unwrap())).await,
        );
    }
    let r2 = heard.pop().unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    while heard
        .iter()
        .chain([&r2])
        .any(|times| times.lock().unwrap().len() < 100)
    {
        assert!(
            Instant::now() < deadline,
            "the robots' odometry not through the router in 60 s: {:?}",
            heard
                .iter()
                .chain([&r2])
                .map(|times| times.lock().unwrap().len())
                .collect::<Vec<_>>()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let before = Instant::now();
    tokio::time::sleep(Duration::from_secs(3)).await;
    let cut = Instant::now();
    namespace.link(false);
    // The router's leases on the robots behind the cut end 10 s in; a 10 s linger stalled it
    // until 20 s.
    tokio::time::sleep(Duration::from_secs(24)).await;
    let back = Instant::now();
    namespace.link(true);
    let normal = Gap::in_arrivals(&r2.lock().unwrap(), before, cut).longest;
    let Gap {
        longest: stalled,
        count,
        ..
    } = Gap::in_arrivals(&r2.lock().unwrap(), cut, back);
    let while_cut: Vec<usize> = heard
        .iter()
        .map(|times| {
            Gap::in_arrivals(&times.lock().unwrap(), cut + Duration::from_secs(1), back).count
        })
        .collect();
    println!(
        "r2's odometry at the router's client: longest gap {:.3} s in the 3 s before {GONE:?} \
         were cut off silently, {:.3} s in the 24 s of it ({count} readings); theirs meanwhile: \
         {while_cut:?}",
        normal.as_secs_f64(),
        stalled.as_secs_f64()
    );
    assert!(
        while_cut.iter().all(|n| *n == 0),
        "{GONE:?} were not cut off"
    );
    assert!(
        stalled < Duration::from_secs(1),
        "r2's odometry stopped for {:.1} s while {GONE:?} were cut off",
        stalled.as_secs_f64()
    );
    // And they come back once their link does.
    let deadline = back + Duration::from_secs(20);
    for (robot, times) in GONE.iter().zip(&heard) {
        while times.lock().unwrap().iter().filter(|t| **t > back).count() < 10 {
            assert!(
                Instant::now() < deadline,
                "{robot} not back within 20 s of its link"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        println!(
            "{robot}'s odometry back {:.1} s after its link",
            back.elapsed().as_secs_f64()
        );
    }
}
