//! Shared helpers of the cross-crate integration tests.

use device_sim::fault::{Fault, FaultKind};
use device_sim::Scene;
use protocol::{Component, StationSlot};
use rheo_core::harness::station_config_for;
use rheo_core::harness::{Event, Harness};
use rheo_core::record::{CycleRecord, FaultRecord};
use rheo_core::{OperatorCommand, StationConfig};
use std::time::Duration;

/// Slot 0.
pub fn slot0() -> StationSlot {
    StationSlot::new(0).expect("slot 0 exists")
}

/// A started harness with one station in slot 0 configured for the scene.
pub fn started(scene: &Scene) -> Harness {
    started_with(scene, station_config_for(scene, 0))
}

/// A started harness with one station and a given config.
pub fn started_with(scene: &Scene, cfg: StationConfig) -> Harness {
    let mut h = Harness::new(scene, vec![cfg]).expect("valid config");
    h.command(OperatorCommand::Start);
    h
}

/// Run until `n` cycle records exist (panics after `limit_s` of simulated time).
pub fn run_cycles(h: &mut Harness, n: usize, limit_s: u64) -> Vec<CycleRecord> {
    let end = h.now() + Duration::from_secs(limit_s);
    while h.records().len() < n {
        assert!(
            h.now() < end,
            "only {} of {n} cycles in {limit_s} s; faults: {:?}",
            h.records().len(),
            h.faults()
        );
        h.step();
    }
    h.records().into_iter().cloned().collect()
}

/// Run until the first fault record (panics after `limit_s`).
pub fn run_to_fault(h: &mut Harness, limit_s: u64) -> FaultRecord {
    let hit = h.run_until_event(Duration::from_secs(limit_s), |e| {
        matches!(e, Event::Fault(_))
    });
    assert!(
        hit,
        "no fault within {limit_s} s; records: {}",
        h.records().len()
    );
    h.faults()
        .last()
        .map(|f| (*f).clone())
        .expect("a fault was seen")
}

/// A fault in force from `at_s` on, for slot 0.
pub fn fault_at(kind: FaultKind, at_s: f64) -> Fault {
    Fault {
        kind,
        slot: slot0(),
        at: Duration::from_secs_f64(at_s),
        until: None,
    }
}

/// Assert the rig is physically in the safe state (6, 10, 13, 21 closed, 12
/// off, 16 open), except for `stuck`, which the fault holds where it is.
pub fn assert_safe(h: &Harness, stuck: Option<Component>) {
    let s = h.plant.snapshot(slot0()).expect("rig 0");
    for (c, opening) in s.valve_opening {
        if Some(c) == stuck {
            continue;
        }
        let want = if c == Component::DeflationValve16 {
            1.0
        } else {
            0.0
        };
        assert_eq!(opening, want, "{c} opening {opening} in the safe state");
    }
    assert!(!s.compressor_running, "compressor 12 still running");
}

/// The values among `checks` (name, value, its standard uncertainty, the
/// truth) that are off their truth by more than `z` of their uncertainty,
/// each described. A value stated without an uncertainty must be exact (n = 1
/// of a Newtonian or Bingham model, τy = 0 of one without a yield stress); a
/// value not given is not checked.
pub fn off_truth(checks: &[(&str, Option<f64>, Option<f64>, f64)], z: f64) -> Vec<String> {
    checks
        .iter()
        .filter(|&&(_, v, s, want)| match (v, s) {
            (Some(v), Some(s)) => (v - want).abs() > z * s,
            (Some(v), None) => (v - want).abs() > 1e-9 * want.abs().max(1.0),
            (None, _) => false,
        })
        .map(|(what, v, s, want)| format!("{what} {v:?} ± {s:?} against {want}"))
        .collect()
}
