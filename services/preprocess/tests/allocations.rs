//! Steady-state frames allocate nothing: a counting global allocator around the pipelines.
//! (A separate test binary, because the allocator is global to it.)

#![allow(clippy::unwrap_used)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use lidarfleet_preprocess::cloud3d::{Cloud3d, Cloud3dConfig};
use lidarfleet_preprocess::pushbroom::{PushBroom, PushBroomConfig};
use lidarfleet_proto::localisation::Pose2;
use lidarfleet_proto::sensors::Point;
use lidarfleet_proto::Header;
use lidarfleet_sim::sensors::{Lidar2dConfig, Lidar3dConfig};
use lidarfleet_sim::world::{World, WorldConfig};
use rand::SeedableRng;

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards every call to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: the caller's contract is passed on as it is.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations_during(f: impl FnOnce()) -> usize {
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    f();
    ALLOCATIONS.load(Ordering::Relaxed) - before
}

#[test]
fn neither_pipeline_allocates_once_warm() {
    let world = World::from_config(&WorldConfig::office()).unwrap();
    let scene = world.scene(0.0, Vec::new());
    let pose = Pose2 {
        x_m: 8.0,
        y_m: 6.2,
        yaw_rad: 0.0,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);

    let lidar3d = Lidar3dConfig::default();
    let frames: Vec<Vec<Point>> = (0..3)
        .map(|_| {
            let mut points = Vec::new();
            lidar3d.scan_into(&scene, &pose, 0, &mut rng, |p| points.push(p));
            points
        })
        .collect();
    let mut cloud = Cloud3d::new(Cloud3dConfig::default()).unwrap();
    // Warm up: the buffers grow to the largest frame seen.
    for frame in &frames {
        cloud.process(frame.iter().copied(), None);
    }
    let steady = allocations_during(|| {
        for frame in &frames {
            cloud.process(frame.iter().copied(), Some([0.0, 0.0, 9.81]));
        }
    });
    assert_eq!(steady, 0, "the 3D pipeline allocated in steady state");

    let lidar2d = Lidar2dConfig::default();
    let scan = lidar2d.message(
        Header::new("r1", "lidar/front", 0, 0),
        lidar2d.scan(&scene, &pose, 0, &mut rng),
    );
    let mut pushbroom = PushBroom::new(PushBroomConfig::default()).unwrap();
    pushbroom.process(&scan);
    let steady = allocations_during(|| {
        pushbroom.process(&scan);
    });
    assert_eq!(
        steady, 0,
        "the push-broom pipeline allocated in steady state"
    );
}
