//! Load (issue 6, docs/load.md): a Marsh station on a saturated 1 Mbit/s
//! bus. The `load-saturated-bus` scene is the oil scene with other nodes'
//! traffic filling the bus to about 8,000 frames/s (extended ids and the
//! PDOs of the three unused slots, mixed in at random among the station's
//! own frames) for the whole run.
//!
//! What must hold: the station measures exactly what it measures on a quiet
//! bus (same records, bit for bit: the foreign traffic changes no decision
//! and no deadline), and its memory does not grow from cycle to cycle.
//! Memory is counted by this test binary's allocator, with the harness
//! draining its history, so what is counted is the stations and the plant.
//! The speed figure (how much of a core 8,000 frames/s take) is in the
//! harness bench: `cargo bench -p rheo-core --bench harness`.

use device_sim::Scene;
use rheo_core::harness::station_config_for;
use rheo_core::harness::{Event, Harness};
use rheo_core::record::CycleRecord;
use rheo_core::OperatorCommand;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicIsize, Ordering};
use std::time::Duration;

/// Bytes allocated and not yet freed, by anyone in this binary.
static LIVE_BYTES: AtomicIsize = AtomicIsize::new(0);

struct Counting;

// SAFETY: every call is passed to `System` unchanged; only a counter is
// kept beside it.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LIVE_BYTES.fetch_add(layout.size() as isize, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE_BYTES.fetch_sub(layout.size() as isize, Ordering::Relaxed);
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LIVE_BYTES.fetch_add(
            new_size as isize - layout.size() as isize,
            Ordering::Relaxed,
        );
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Simulated run length: about seven cycles of the oil scene.
const RUN_S: u64 = 1800;

struct Run {
    records: Vec<CycleRecord>,
    faults: usize,
    frames_per_s: f64,
    /// Live bytes just after each cycle record.
    live_after_cycle: Vec<isize>,
}

/// Run `scene` for [`RUN_S`]. Each cycle record is handed to `cycle` and
/// kept only if it returns it: a run that measures memory keeps nothing.
fn run(scene: &str, mut cycle: impl FnMut(CycleRecord) -> Option<CycleRecord>) -> Run {
    let scene = Scene::load(scene).unwrap();
    let mut h = Harness::new(&scene, vec![station_config_for(&scene, 0)]).unwrap();
    h.command(OperatorCommand::Start);
    let (mut records, mut faults) = (Vec::new(), 0);
    // Room for every sample up front: this vector must not grow in the run.
    let mut live_after_cycle = Vec::with_capacity(1024);
    for s in 1..=RUN_S {
        h.run_until(Duration::from_secs(s));
        for e in h.drain_events() {
            match e {
                Event::Record(r) => {
                    records.extend(cycle(*r));
                    live_after_cycle.push(LIVE_BYTES.load(Ordering::Relaxed));
                }
                Event::Fault(_) => faults += 1,
                _ => {}
            }
        }
    }
    Run {
        records,
        faults,
        frames_per_s: h.frames_on_bus() as f64 / RUN_S as f64,
        live_after_cycle,
    }
}

#[test]
fn a_saturated_bus_changes_no_measurement_and_grows_no_memory() {
    let quiet = run("oil", Some);
    // The loaded run checks each record against the quiet run's as it comes
    // and keeps none. Not one decision or deadline may move: the same
    // records, bit for bit.
    let mut n = 0;
    let loaded = run("load-saturated-bus", |r| {
        assert_eq!(Some(&r), quiet.records.get(n), "cycle {}", r.cycle);
        n += 1;
        None
    });
    assert_eq!(n, quiet.records.len());
    assert!(n >= 6, "{n} cycles");
    assert!(
        loaded.frames_per_s > 7_900.0 && loaded.frames_per_s < 8_900.0,
        "{:.0} frames/s: not a saturated 1 Mbit/s bus",
        loaded.frames_per_s
    );
    assert!(quiet.frames_per_s < 500.0, "{:.0}", quiet.frames_per_s);
    assert_eq!(loaded.faults, 0);
    // Memory: after the first two cycles (buffers reach their working
    // size), the live heap is flat.
    let base = loaded.live_after_cycle[1];
    let most = *loaded.live_after_cycle[2..].iter().max().unwrap();
    let growth = most - base;
    println!(
        "load: {:.0} frames/s for {RUN_S} s, {} cycles identical to the quiet bus's; live heap {} B after cycle 2, at most {} B after (growth {growth} B)",
        loaded.frames_per_s,
        n,
        base,
        most
    );
    assert!(
        growth < 4 * 1024,
        "the heap grew {growth} B over {} cycles: {:?}",
        n - 2,
        loaded.live_after_cycle
    );
}
