//! Removing what crashed processes left in iceoryx2's files and shared memory.
//!
//! iceoryx2 removes a dead node's ports, segments and services itself
//! ([`iceoryx2::node::DeadNodeView::try_remove_stale_resources`]), but only what the node had
//! finished creating. A process killed part way through creating something (iceoryx2 0.10; upstream
//! issue 1584) leaves a file in its first, writable state, and iceoryx2 then waits for it forever:
//!
//! - a service's static config (`services/iox2_<hash>.service`, mode 0600 until written, then
//!   0400): every process opening the service gets `HangsInCreation`;
//! - a node's service or port tag (`nodes/<id>/iox2_*.service_tag`, same modes): the dead node's
//!   clean-up fails with `InternalError` at every try, so its ports are never freed;
//! - a dynamic config or segment in `/dev/shm` (mode 0200 until initialised, then 0600): openers
//!   wait for an initialisation that will not come;
//! - a node directory without its monitor token (the process died between the two): never
//!   listed as a node at all.
//!
//! [`cleanup_dead_nodes`] removes such leftovers once they are older than [`UNFINISHED_AGE`]
//! (a live creator finishes each in microseconds), then lets iceoryx2 clean every dead node.
//! [`open_past_unfinished`] makes an opener that meets `HangsInCreation` clean up and try again.

use std::fs;
use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::sync::LazyLock;
use std::time::{Duration, Instant, SystemTime};

use iceoryx2::node::{NodeCleanupFailure, NodeView};
use iceoryx2::port::publisher::PublisherCreateError;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::event::{EventCreateError, EventOpenError, EventOpenOrCreateError};
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeCreateError, PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use prometheus_client::metrics::counter::Counter;

use super::ShmService;
use crate::BusError;

/// How old a file in its unfinished state must be before it counts as a crashed creator's.
pub const UNFINISHED_AGE: Duration = Duration::from_secs(2);
/// How long an opener keeps cleaning up and retrying a service that hangs in creation: longer
/// than [`UNFINISHED_AGE`] plus iceoryx2's own creation timeout (1 s).
const UNFINISHED_WAIT: Duration = Duration::from_secs(6);
/// How long a restarted producer waits for its dead predecessor's publisher port to go.
const STALE_PUBLISHER_WAIT: Duration = Duration::from_secs(5);

/// Where POSIX shared memory lives on Linux (iceoryx2's dynamic configs and data segments).
const SHM_DIR: &str = "/dev/shm";
/// The prefix of every iceoryx2 file (iceoryx2's default `global.prefix`).
const PREFIX: &str = "iox2_";
/// A static storage (static config, node details, tags) before it is written: owner read-write.
const STATIC_UNFINISHED_MODE: u32 = 0o600;
/// A dynamic storage in `/dev/shm` before it is initialised: owner write only.
const DYNAMIC_UNFINISHED_MODE: u32 = 0o200;

/// Process-wide counts, whoever cleaned; each process's [`crate::Metrics`] exports them.
pub(crate) static NODES_CLEANED: LazyLock<Counter> = LazyLock::new(Counter::default);
pub(crate) static UNFINISHED_REMOVED: LazyLock<Counter> = LazyLock::new(Counter::default);

/// What one [`cleanup_dead_nodes`] removed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Cleaned {
    /// Dead nodes whose resources iceoryx2 removed.
    pub nodes: u64,
    /// Files and directories that crashed creators left unfinished.
    pub unfinished_files: u64,
}

/// Removes what dead processes left: unfinished files first (they would make iceoryx2's clean-up
/// fail), then every dead node's resources.
///
/// A node another process is creating can look dead for an instant, and iceoryx2 0.10 then
/// panics in the clean-up instead of returning an error: that panic is caught here, and the
/// node, alive after all, is left alone.
pub fn cleanup_dead_nodes() -> Cleaned {
    let config = Config::global_config();
    let mut dead = Vec::new();
    let _ = Node::<ShmService>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    });

    let node_dir = config.global.node_dir().to_string();
    let mut cleaned = Cleaned {
        nodes: 0,
        unfinished_files: remove_unfinished(
            Path::new(&config.global.service_dir().to_string()),
            STATIC_UNFINISHED_MODE,
        ) + remove_unfinished(Path::new(SHM_DIR), DYNAMIC_UNFINISHED_MODE)
            + remove_abandoned_node_directories(Path::new(&node_dir)),
    };
    for view in &dead {
        let directory = Path::new(&node_dir).join(view.id().value().to_string());
        cleaned.unfinished_files += remove_unfinished(&directory, STATIC_UNFINISHED_MODE);
    }

    for view in dead {
        let id = view.id().to_string();
        let removal = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            view.try_remove_stale_resources()
        }));
        match removal {
            Ok(Ok(())) => cleaned.nodes += 1,
            // Another thread or process is at it; what it leaves, the next clean-up takes.
            Ok(Err(NodeCleanupFailure::AnotherInstanceIsCleaningUpTheNode)) => {
                tracing::debug!(node = id, "another process is removing this dead node")
            }
            // Another process finished first (processes starting together, as the demo's do).
            Ok(Err(NodeCleanupFailure::ResourcesAlreadyCleanedUp)) => {
                tracing::debug!(node = id, "another process removed this dead node")
            }
            Ok(Err(e)) => {
                tracing::warn!(
                    node = id,
                    "could not remove stale shared-memory resources: {e:?}"
                )
            }
            Err(_) => tracing::warn!(
                node = id,
                "a node that looked dead was starting; left alone"
            ),
        }
    }
    NODES_CLEANED.inc_by(cleaned.nodes);
    UNFINISHED_REMOVED.inc_by(cleaned.unfinished_files);
    if cleaned.unfinished_files > 0 {
        tracing::info!(
            files = cleaned.unfinished_files,
            "removed iceoryx2 files that crashed processes left unfinished"
        );
    }
    cleaned
}

/// Names of the iceoryx2 nodes on this host whose processes are dead and whose resources nobody
/// has removed yet.
pub fn dead_node_names() -> Vec<String> {
    let mut names = Vec::new();
    let _ = Node::<ShmService>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            let name = view
                .details()
                .as_ref()
                .map(|d| d.name().to_string())
                .unwrap_or_default();
            names.push(name);
        }
        CallbackProgression::Continue
    });
    names
}

fn older_than(metadata: &fs::Metadata, age: Duration) -> bool {
    metadata
        .modified()
        .ok()
        .and_then(|modified| SystemTime::now().duration_since(modified).ok())
        .is_some_and(|elapsed| elapsed >= age)
}

/// Removes the iceoryx2 files in `directory` still in the unfinished `mode` after
/// [`UNFINISHED_AGE`]; returns how many.
fn remove_unfinished(directory: &Path, mode: u32) -> u64 {
    let Ok(entries) = fs::read_dir(directory) else {
        return 0;
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        if !entry.file_name().to_string_lossy().starts_with(PREFIX) {
            continue;
        }
        let Ok(metadata) = entry.metadata() else {
            continue;
        };
        if metadata.is_file()
            && metadata.permissions().mode() & 0o777 == mode
            && older_than(&metadata, UNFINISHED_AGE)
        {
            match fs::remove_file(entry.path()) {
                Ok(()) => {
                    tracing::debug!(file = %entry.path().display(), "removed an unfinished iceoryx2 file");
                    removed += 1;
                }
                Err(e) => tracing::warn!(
                    file = %entry.path().display(),
                    "could not remove an unfinished iceoryx2 file: {e}"
                ),
            }
        }
    }
    removed
}

/// Removes the node directories (`nodes/<id>/`) that have no monitor token
/// (`nodes/iox2_<id>.node_monitor`) and nothing newer than [`UNFINISHED_AGE`]: their processes
/// died after writing their details and before creating the token, so iceoryx2 never lists them.
fn remove_abandoned_node_directories(node_dir: &Path) -> u64 {
    let Ok(entries) = fs::read_dir(node_dir) else {
        return 0;
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.parse::<u128>().is_err() || !entry.path().is_dir() {
            continue;
        }
        if node_dir
            .join(format!("{PREFIX}{name}.node_monitor"))
            .exists()
        {
            continue;
        }
        let Ok(files) = fs::read_dir(entry.path()) else {
            continue;
        };
        let all_old = files
            .flatten()
            .all(|f| f.metadata().is_ok_and(|m| older_than(&m, UNFINISHED_AGE)));
        let directory_old = entry
            .metadata()
            .is_ok_and(|m| older_than(&m, UNFINISHED_AGE));
        if all_old && directory_old {
            match fs::remove_dir_all(entry.path()) {
                Ok(()) => removed += 1,
                Err(e) => tracing::warn!(
                    directory = %entry.path().display(),
                    "could not remove an abandoned iceoryx2 node directory: {e}"
                ),
            }
        }
    }
    removed
}

/// Runs `open` (an open-or-create of an iceoryx2 service) until it succeeds or fails for a
/// reason other than `hangs`, cleaning up dead processes' leftovers between tries, for at most
/// [`UNFINISHED_WAIT`]. A service whose creator crashed part way hangs in creation until then.
pub(crate) fn open_past_unfinished<T, E: std::fmt::Debug>(
    operation: &'static str,
    open: impl Fn() -> Result<T, E>,
    hangs: impl Fn(&E) -> bool,
) -> Result<T, BusError> {
    let started = Instant::now();
    loop {
        match open() {
            Err(e) if hangs(&e) && started.elapsed() < UNFINISHED_WAIT => {
                tracing::debug!("{operation}: {e:?}; removing what dead processes left");
                cleanup_dead_nodes();
                std::thread::sleep(Duration::from_millis(100));
            }
            result => return result.map_err(|e| BusError::shm(operation, e)),
        }
    }
}

/// Whether a publish-subscribe service is stuck on a creator that died (or is still at it).
pub(crate) fn publish_subscribe_hangs(error: &PublishSubscribeOpenOrCreateError) -> bool {
    use PublishSubscribeOpenOrCreateError as E;
    matches!(
        error,
        E::PublishSubscribeOpenError(
            PublishSubscribeOpenError::HangsInCreation
                | PublishSubscribeOpenError::ServiceInCorruptedState
        ) | E::PublishSubscribeCreateError(
            PublishSubscribeCreateError::HangsInCreation
                | PublishSubscribeCreateError::ServiceInCorruptedState
                | PublishSubscribeCreateError::IsBeingCreatedByAnotherInstance
        ) | E::SystemInFlux
    )
}

/// Whether an event service is stuck on a creator that died (or is still at it).
pub(crate) fn event_hangs(error: &EventOpenOrCreateError) -> bool {
    use EventOpenOrCreateError as E;
    matches!(
        error,
        E::EventOpenError(
            EventOpenError::HangsInCreation | EventOpenError::ServiceInCorruptedState
        ) | E::EventCreateError(
            EventCreateError::ServiceInCorruptedState
                | EventCreateError::IsBeingCreatedByAnotherInstance
        ) | E::SystemInFlux
    )
}

/// Creates a service's one publisher with `create`. A producer restarted after a crash can find
/// its predecessor's port still registered while another process on the host is part way
/// through removing the dead node's resources (iceoryx2 lets one cleaner at a time do it, and
/// the others give up): it removes what it can itself and tries again until the port is gone.
pub(crate) fn with_stale_publisher_retry<P>(
    create: impl Fn() -> Result<P, PublisherCreateError>,
) -> Result<P, BusError> {
    let started = Instant::now();
    loop {
        match create() {
            Err(PublisherCreateError::ExceedsMaxSupportedPublishers)
                if started.elapsed() < STALE_PUBLISHER_WAIT =>
            {
                tracing::debug!("the service still has a publisher; removing dead nodes");
                cleanup_dead_nodes();
                std::thread::sleep(Duration::from_millis(50));
            }
            result => return result.map_err(|e| BusError::shm("create publisher", e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use std::fs::File;
    use std::io::{BufRead, BufReader};
    use std::path::PathBuf;
    use std::process::{Command, Stdio};

    use super::*;
    use iceoryx2::service::port_factory::PortFactory;

    use crate::shm::{open_event_service, open_node, open_service, service_names, CloudPublisher};

    fn services_dir() -> PathBuf {
        PathBuf::from(Config::global_config().global.service_dir().to_string())
    }

    /// Leaves `path` as a creator killed part way leaves it: in its unfinished `mode`, written
    /// long enough ago.
    fn plant_unfinished(path: &Path, mode: u32) {
        let file = File::create(path).unwrap();
        file.set_modified(SystemTime::now() - 2 * UNFINISHED_AGE)
            .unwrap();
        fs::set_permissions(path, fs::Permissions::from_mode(mode)).unwrap();
    }

    #[test]
    fn a_service_whose_creator_died_part_way_is_created_again() {
        let node = open_node(&format!("cleanup_unit_{}", std::process::id())).unwrap();
        let key = format!("fleet/cleanup{}/lidar/top/cloud", std::process::id());
        // The cloud's data and event services, whose static configs are named by their hashes.
        let (data, event) = service_names(&key).unwrap();
        let created = {
            let data = open_service(&node, &data).unwrap();
            let event = open_event_service(&node, &event).unwrap();
            [data.service_hash(), event.service_hash()]
                .map(|hash| services_dir().join(format!("{PREFIX}{}.service", hash.as_str())))
        };
        assert!(
            created.iter().all(|f| !f.exists()),
            "services removed with their last port"
        );

        // A creator killed after it made the static configs and before it wrote them.
        for file in &created {
            plant_unfinished(file, STATIC_UNFINISHED_MODE);
        }
        let started = Instant::now();
        let _publisher = CloudPublisher::create(&node, &key).expect("the service is created again");
        assert!(started.elapsed() < UNFINISHED_WAIT);
        for file in &created {
            let mode = fs::metadata(file).unwrap().permissions().mode() & 0o777;
            assert_ne!(
                mode,
                STATIC_UNFINISHED_MODE,
                "{} is written",
                file.display()
            );
        }
    }

    #[test]
    fn a_file_in_its_unfinished_state_is_left_to_its_creator_for_a_while() {
        let directory = std::env::temp_dir().join(format!("lf_unfinished_{}", std::process::id()));
        fs::create_dir_all(&directory).unwrap();
        let old = directory.join("iox2_old.service");
        plant_unfinished(&old, STATIC_UNFINISHED_MODE);
        let young = directory.join("iox2_young.service");
        File::create(&young).unwrap();
        fs::set_permissions(&young, fs::Permissions::from_mode(STATIC_UNFINISHED_MODE)).unwrap();
        let finished = directory.join("iox2_finished.service");
        plant_unfinished(&finished, 0o400);
        let foreign = directory.join("other.service");
        plant_unfinished(&foreign, STATIC_UNFINISHED_MODE);

        assert_eq!(remove_unfinished(&directory, STATIC_UNFINISHED_MODE), 1);
        assert!(!old.exists());
        assert!(young.exists() && finished.exists() && foreign.exists());
        fs::set_permissions(&finished, fs::Permissions::from_mode(0o600)).unwrap();
        fs::remove_dir_all(&directory).unwrap();
    }

    /// Run as a child by the next test: holds a node with a publisher until it is killed.
    #[test]
    #[ignore = "a helper process of a_node_killed_while_it_created_a_tag_is_cleaned_up"]
    fn child_holding_a_publisher() {
        let Ok(key) = std::env::var("LIDARFLEET_CLEANUP_CHILD_KEY") else {
            return;
        };
        let node = open_node("cleanup_unit_child").unwrap();
        let _publisher = CloudPublisher::create(&node, &key).unwrap();
        println!("ready {}", node.id().value());
        std::thread::sleep(Duration::from_secs(60));
    }

    #[test]
    fn a_node_killed_while_it_created_a_tag_is_cleaned_up() {
        let key = format!("fleet/cleanupkill{}/lidar/top/cloud", std::process::id());
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args([
                "shm::cleanup::tests::child_holding_a_publisher",
                "--exact",
                "--ignored",
                "--nocapture",
                "--test-threads=1",
            ])
            .env("LIDARFLEET_CLEANUP_CHILD_KEY", &key)
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let id = BufReader::new(child.stdout.take().unwrap())
            .lines()
            .map_while(Result::ok)
            .find_map(|line| {
                line.split_once("ready ")
                    .map(|(_, id)| id.trim().to_string())
            })
            .expect("the child holds a publisher");
        child.kill().unwrap();
        child.wait().unwrap();

        // It died while it created a service tag: one unfinished, which iceoryx2 does not list
        // and so leaves in the node's directory, whose removal then fails.
        let directory =
            PathBuf::from(Config::global_config().global.node_dir().to_string()).join(&id);
        let tag = directory.join("iox2_0123456789abcdef0123456789abcdef01234567.service_tag");
        plant_unfinished(&tag, STATIC_UNFINISHED_MODE);

        let started = Instant::now();
        while directory.exists() && started.elapsed() < Duration::from_secs(5) {
            cleanup_dead_nodes();
            std::thread::sleep(Duration::from_millis(50));
        }
        assert!(!directory.exists(), "the dead node's directory is gone");
        let node = open_node(&format!("cleanup_unit_{}", std::process::id())).unwrap();
        CloudPublisher::create(&node, &key).expect("the dead node's publisher is gone");
    }
}
