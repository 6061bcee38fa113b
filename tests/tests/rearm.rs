//! Fault classes (issue 14): a transient fault (an instrument silent, then
//! heard again) re-arms on its own once every instrument has been healthy for
//! `rearm_after_s`, at most `rearm_max_per_hour` times an hour; a hazard
//! latches until the operator's start. And the operator's start and stop:
//! a start from `faulted` with a start delay is a phase change like any
//! other, and a start during a cycle takes back an earlier stop.

use device_sim::fault::{Fault, FaultKind};
use device_sim::Scene;
use protocol::Component;
use rheo_core::harness::station_config_for;
use rheo_core::harness::{Event, Harness};
use rheo_core::record::{Interlock, PhaseChange, PhaseName};
use rheo_core::OperatorCommand;
use rheo_integration_tests::{fault_at, run_cycles, run_to_fault, slot0, started, started_with};
use std::time::Duration;

fn oil() -> Scene {
    Scene::load("oil").unwrap()
}

/// `component` silent from `at_s` for `for_s`.
fn blip(component: Component, at_s: f64, for_s: f64) -> Fault {
    Fault {
        kind: FaultKind::NodeSilent(component),
        slot: slot0(),
        at: Duration::from_secs_f64(at_s),
        until: Some(Duration::from_secs_f64(at_s + for_s)),
    }
}

fn phases(h: &Harness) -> Vec<PhaseChange> {
    h.events()
        .iter()
        .filter_map(|e| match e {
            Event::Phase(p) => Some(p.clone()),
            _ => None,
        })
        .collect()
}

fn rearms(h: &Harness) -> Vec<PhaseChange> {
    phases(h)
        .into_iter()
        .filter(|p| p.rearmed.is_some())
        .collect()
}

#[test]
fn a_silent_blip_rearms_after_the_healthy_span_and_the_station_cycles_on() {
    let mut scene = oil();
    scene.faults.push(blip(Component::Gauge8, 20.0, 2.0));
    let mut h = started(&scene);
    let f = run_to_fault(&mut h, 60);
    assert!(
        matches!(&f.interlock, Interlock::InstrumentSilent { component, .. } if component == "PG8"),
        "{f:?}"
    );
    // Not before the healthy span (30 s by default) has passed.
    let tripped_s = f.at_s;
    h.run_until(Duration::from_secs_f64(tripped_s + 25.0));
    assert_eq!(h.stations.stations()[0].phase(), PhaseName::Faulted);
    assert!(rearms(&h).is_empty());
    // Then on its own, and it measures again.
    let records_before = h.records().len();
    run_cycles(&mut h, records_before + 1, 900);
    let r = rearms(&h);
    assert_eq!(r.len(), 1, "{r:?}");
    let rearmed = r[0].rearmed.as_ref().unwrap();
    assert_eq!(r[0].from, PhaseName::Faulted);
    assert_eq!(rearmed.causes, ["PG8 data"]);
    assert!(rearmed.healthy_s >= 30.0, "{rearmed:?}");
    assert_eq!(rearmed.in_last_hour, 1);
    assert!(
        r[0].at_s >= tripped_s + 30.0,
        "re-armed at {} after a trip at {tripped_s}",
        r[0].at_s
    );
}

#[test]
fn blips_past_the_cap_latch_until_the_operator_starts() {
    let mut scene = oil();
    // Four blips, each long after the last re-arm, within the hour.
    for i in 0..4 {
        scene.faults.push(blip(
            Component::LevelTransmitter14,
            20.0 + 300.0 * i as f64,
            2.0,
        ));
    }
    let mut h = started(&scene);
    h.run_until(Duration::from_secs(1500));
    let faults = h.faults().len();
    assert!(faults >= 4, "{faults} faults");
    assert_eq!(rearms(&h).len(), 3, "three re-arms an hour");
    assert_eq!(
        h.stations.stations()[0].phase(),
        PhaseName::Faulted,
        "the fourth latches"
    );
    h.run_until(Duration::from_secs(3000));
    assert_eq!(h.stations.stations()[0].phase(), PhaseName::Faulted);
    // The operator's start clears it.
    h.command(OperatorCommand::Start);
    let n = h.records().len();
    run_cycles(&mut h, n + 1, 900);
}

#[test]
fn a_hazard_latches_though_every_instrument_is_heard() {
    let mut scene = oil();
    scene.faults.push(fault_at(
        FaultKind::ValveStuck {
            valve: Component::ValveEv21,
            open: false,
        },
        0.0,
    ));
    let mut h = started(&scene);
    let f = run_to_fault(&mut h, 900);
    assert!(
        matches!(
            f.interlock,
            Interlock::ActuatorMismatch { .. } | Interlock::PhaseTimeout { .. }
        ),
        "{f:?}"
    );
    h.run_until(h.now() + Duration::from_secs(3600));
    assert_eq!(h.stations.stations()[0].phase(), PhaseName::Faulted);
    assert!(rearms(&h).is_empty());
}

#[test]
fn a_start_from_faulted_with_a_start_delay_is_a_phase_change() {
    let mut scene = oil();
    scene.faults.push(blip(Component::Gauge8, 20.0, 2.0));
    let cfg = rheo_core::StationConfig {
        start_delay_s: 10.0,
        rearm_max_per_hour: 0,
        ..station_config_for(&scene, 0)
    };
    let mut h = started_with(&scene, cfg);
    run_to_fault(&mut h, 120);
    h.run_until(h.now() + Duration::from_secs(5));
    let n = phases(&h).len();
    h.command(OperatorCommand::Start);
    let p = phases(&h);
    assert_eq!(p.len(), n + 1, "no phase change for the start: {p:?}");
    assert_eq!((p[n].from, p[n].to), (PhaseName::Faulted, PhaseName::Idle));
    assert_eq!(h.stations.stations()[0].phase(), PhaseName::Idle);
    let records = h.records().len();
    run_cycles(&mut h, records + 1, 900);
}

#[test]
fn a_start_after_a_stop_during_a_fill_keeps_the_station_cycling() {
    let scene = oil();
    let mut h = started(&scene);
    assert!(h.run_until_event(Duration::from_secs(120), |e| {
        matches!(e, Event::Phase(p) if p.to == PhaseName::Fill)
    }));
    h.command(OperatorCommand::Stop);
    h.command(OperatorCommand::Start);
    run_cycles(&mut h, 2, 900);
    assert!(
        !phases(&h).iter().any(|p| p.to == PhaseName::Idle),
        "went idle after the start"
    );
}

/// Issue 14: a stall of the loop excuses the silence in it, not the
/// silence after it: a node that really went silent still trips within its
/// bound (`data_timeout_s`, 1 s) of listening resuming.
#[test]
fn a_node_silent_after_a_stall_still_trips_within_its_bound() {
    let mut scene = oil();
    scene
        .faults
        .push(fault_at(FaultKind::NodeSilent(Component::Gauge8), 20.0));
    let mut h = started(&scene);
    h.run_until(Duration::from_secs_f64(20.5));
    assert!(h.faults().is_empty(), "{:?}", h.faults());
    // The loop was away for 4 s up to 20.5 s (it saw PG8 last at ~20 s).
    let now = h.now();
    h.stations.handle_stall(now, Duration::from_secs(4));
    let f = run_to_fault(&mut h, 10);
    assert!(
        matches!(&f.interlock, Interlock::InstrumentSilent { component, .. } if component == "PG8"),
        "{f:?}"
    );
    let bound_s = now.as_secs_f64() + 1.0;
    assert!(
        f.at_s <= bound_s + 0.05,
        "tripped at {} s, bound {bound_s} s",
        f.at_s
    );
    assert!(f.at_s >= now.as_secs_f64() + 0.95, "excused: {}", f.at_s);
}
