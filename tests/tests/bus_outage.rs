//! The CAN bus going away mid-cycle and coming back, in the deterministic
//! harness (the same story runs over a real `vcan0` in `vcan.rs`): the station
//! trips to its safe state and says why, the rig's actuator nodes fall back to
//! their safe state on their own because the station's commands stop, and
//! when the bus returns the station starts a clean cycle by itself.

use device_sim::Scene;
use rheo_core::harness::{Event, Harness};
use rheo_core::record::{Interlock, PhaseName};
use rheo_integration_tests::{assert_safe, run_cycles, slot0, started};
use std::time::Duration;

fn run_to_phase(h: &mut Harness, phase: PhaseName, limit_s: u64) {
    let ok = h.run_until_event(
        Duration::from_secs(limit_s),
        |e| matches!(e, Event::Phase(p) if p.to == phase),
    );
    assert!(ok, "never reached {phase:?}");
}

#[test]
fn bus_lost_mid_fill_goes_safe_then_cycles_cleanly_when_it_returns() {
    let scene = Scene::load("oil").unwrap();
    let mut h = started(&scene);
    run_to_phase(&mut h, PhaseName::Fill, 60);
    h.run_until(h.now() + Duration::from_secs(3));
    let fill_valves_open = h.plant.snapshot(slot0()).unwrap().fill_flow_m3_s > 0.0;
    assert!(fill_valves_open, "mud flows in the fill before the outage");

    let down_at = h.now();
    h.set_bus_down(true);
    let faults = h.faults();
    assert_eq!(faults.len(), 1, "{faults:?}");
    assert!(
        matches!(faults[0].interlock, Interlock::BusLost { state: "down" }),
        "{:?}",
        faults[0]
    );
    assert_eq!(faults[0].phase, PhaseName::Fill);
    assert_eq!(h.stations.stations()[0].phase(), PhaseName::Faulted);

    // Ten seconds without a bus: no further trip (silent instruments are the
    // known cause), and the rig's own watchdog (3 s) has made it safe.
    h.run_until(down_at + Duration::from_secs(10));
    assert_eq!(h.faults().len(), 1, "{:?}", h.faults());
    let snap = h.plant.snapshot(slot0()).unwrap();
    assert!(
        snap.fail_safe,
        "actuator nodes fell back to their safe state"
    );
    assert_safe(&h, None);
    assert_eq!(snap.fill_flow_m3_s, 0.0);
    assert!(h.frames_lost_to_outage() > 100);

    // The bus returns: the station restarts its nodes, waits bus_resume_s and
    // runs a whole clean cycle.
    h.set_bus_down(false);
    let back = h.now();
    assert_eq!(h.stations.stations()[0].phase(), PhaseName::Idle);
    let records = run_cycles(&mut h, 1, 400);
    let r = &records[0];
    assert!(r.flags.is_empty(), "{:?}", r.flags);
    assert!(r.fill_started_s >= (back + Duration::from_secs(5)).as_secs_f64());
    let mu = r.viscosity_pa_s.expect("a viscosity");
    assert!((mu / 0.02 - 1.0).abs() < 0.01, "{mu}");
    assert_eq!(h.faults().len(), 1, "no new fault after the bus returned");
    assert!(!h.plant.snapshot(slot0()).unwrap().fail_safe);
}

#[test]
fn a_station_not_cycling_does_not_start_by_itself_after_an_outage() {
    let scene = Scene::load("oil").unwrap();
    let mut h = Harness::new(
        &scene,
        vec![rheo_core::harness::station_config_for(&scene, 0)],
    )
    .unwrap();
    h.run_until(Duration::from_secs(5));
    h.set_bus_down(true);
    h.run_until(Duration::from_secs(10));
    h.set_bus_down(false);
    h.run_until(Duration::from_secs(30));
    assert_eq!(h.stations.stations()[0].phase(), PhaseName::Faulted);
    assert!(h.records().is_empty());
}

#[test]
fn helical_station_abandons_its_interval_and_resumes() {
    let scene = Scene::load("helical-oil").unwrap();
    let cfg = rheo_core::harness::helical_config_for(&scene, 0);
    let st = rheo_core::helical::HelicalStation::new(cfg, Duration::ZERO).unwrap();
    let set =
        rheo_core::multi::StationSet::from_stations(vec![rheo_core::multi::AnyStation::Helical(
            Box::new(st),
        )])
        .unwrap();
    let mut h = Harness::with_stations(&scene, set).unwrap();
    h.command(rheo_core::station::OperatorCommand::Start);
    h.run_until(Duration::from_secs(20));
    h.set_bus_down(true);
    h.run_until(Duration::from_secs(30));
    assert_eq!(h.faults().len(), 1);
    assert!(matches!(h.faults()[0].interlock, Interlock::BusLost { .. }));
    assert!(h.plant.snapshot(slot0()).unwrap().fail_safe);
    h.set_bus_down(false);
    let ok = h.run_until_event(Duration::from_secs(400), |e| {
        matches!(e, Event::Interval(_))
    });
    assert!(ok, "an interval after the bus returned");
    let iv = h.intervals()[0];
    assert!(iv.started_s >= 35.0, "{}", iv.started_s);
    assert_eq!(h.faults().len(), 1);
}
