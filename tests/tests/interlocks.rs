//! One end-to-end test per interlock: inject the fault in the sim, check the
//! fault record and that the rig really went to the safe state.

use device_sim::fault::FaultKind;
use device_sim::Scene;
use protocol::Component;
use rheo_core::harness::station_config_for;
use rheo_core::harness::Event;
use rheo_core::record::{Interlock, PhaseName};
use rheo_integration_tests::{
    assert_safe, fault_at, run_cycles, run_to_fault, started, started_with,
};
use std::time::Duration;

fn oil() -> Scene {
    Scene::load("oil").unwrap()
}

/// After the trip: Faulted, and a few seconds later the valves are safe.
fn settle_and_check(h: &mut rheo_core::harness::Harness, stuck: Option<Component>) {
    assert_eq!(h.stations.stations()[0].phase(), PhaseName::Faulted);
    let t = h.now() + Duration::from_secs(3);
    h.run_until(t);
    assert_eq!(
        h.stations.stations()[0].phase(),
        PhaseName::Faulted,
        "fault is latched"
    );
    assert_safe(h, stuck);
}

#[test]
fn overfill_by_level_high_high() {
    let mut scene = oil();
    scene.faults.push(fault_at(
        FaultKind::LevelSwitchStuck(Component::LevelSensorHigh17, false),
        0.0,
    ));
    let mut h = started(&scene);
    let f = run_to_fault(&mut h, 600);
    assert!(
        matches!(f.interlock, Interlock::OverfillLevel { level_m } if level_m > 0.165),
        "{f:?}"
    );
    assert_eq!(f.phase, PhaseName::Fill);
    settle_and_check(&mut h, None);
}

#[test]
fn overfill_by_fill_timeout() {
    let mut scene = oil();
    scene.faults.push(fault_at(
        FaultKind::LevelSwitchStuck(Component::LevelSensorHigh17, false),
        0.0,
    ));
    scene.faults.push(fault_at(
        FaultKind::SensorStuck(Component::LevelTransmitter14),
        0.0,
    ));
    let cfg = rheo_core::StationConfig {
        fill_timeout_s: 100.0,
        ..station_config_for(&scene, 0)
    };
    let mut h = started_with(&scene, cfg);
    let f = run_to_fault(&mut h, 600);
    assert!(
        matches!(f.interlock, Interlock::OverfillTimeout { after_s } if (100.0..101.0).contains(&after_s)),
        "{f:?}"
    );
    settle_and_check(&mut h, None);
}

#[test]
fn tank_overpressure() {
    // A surge on the main line while the tank is pressurising: the station
    // keeps pressurising to beat the line, and gauge 20 crosses its limit.
    let scene = oil();
    let mut h = started(&scene);
    assert!(h.run_until_event(
        Duration::from_secs(300),
        |e| matches!(e, Event::Phase(p) if p.to == PhaseName::Pressurise)
    ));
    let at = h.now().as_secs_f64();
    h.plant.inject(fault_at(FaultKind::LinePressure(700e3), at));
    let f = run_to_fault(&mut h, 120);
    assert!(
        matches!(f.interlock, Interlock::TankOverpressure { pressure_pa } if pressure_pa > 600e3),
        "{f:?}"
    );
    assert_eq!(f.phase, PhaseName::Pressurise);
    settle_and_check(&mut h, None);
    // The vent brings the tank down once 16 is open.
    let t = h.now() + Duration::from_secs(15);
    h.run_until(t);
    assert!(
        h.plant
            .snapshot(rheo_integration_tests::slot0())
            .unwrap()
            .tank_pressure_pa
            < 5e3
    );
}

#[test]
fn line_overpressure() {
    let mut scene = oil();
    scene
        .faults
        .push(fault_at(FaultKind::ControlValveFailOpen, 0.0));
    let mut h = started(&scene);
    let f = run_to_fault(&mut h, 120);
    assert!(
        matches!(f.interlock, Interlock::LineOverpressure { pressure_pa } if pressure_pa > 250e3),
        "{f:?}"
    );
    assert_eq!(f.phase, PhaseName::Fill);
    settle_and_check(&mut h, None);
}

#[test]
fn valve_not_following_its_command() {
    let mut scene = oil();
    scene.faults.push(fault_at(
        FaultKind::ValveStuck {
            valve: Component::ValveEv21,
            open: false,
        },
        0.0,
    ));
    let mut h = started(&scene);
    let f = run_to_fault(&mut h, 400);
    match &f.interlock {
        Interlock::ActuatorMismatch {
            component,
            commanded,
            reported,
        } => {
            assert_eq!(
                (component.as_str(), commanded.as_str(), reported.as_str()),
                ("EV21", "open", "closed")
            );
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(f.phase, PhaseName::Return);
    // The first cycle's measurement was made before the return failed.
    assert_eq!(h.records().len(), 1);
    settle_and_check(&mut h, Some(Component::ValveEv21));
}

#[test]
fn valve_stuck_open_in_the_safe_state_is_caught_too() {
    let mut scene = oil();
    scene.faults.push(fault_at(
        FaultKind::ValveStuck {
            valve: Component::ValveEv6,
            open: true,
        },
        0.0,
    ));
    let mut h = started(&scene);
    let f = run_to_fault(&mut h, 60);
    assert!(
        matches!(&f.interlock, Interlock::ActuatorMismatch { component, .. } if component == "EV6"),
        "{f:?}"
    );
    assert!(
        f.at_s < 5.0,
        "caught within the travel allowance of start-up, at {}",
        f.at_s
    );
    settle_and_check(&mut h, Some(Component::ValveEv6));
}

#[test]
fn flow_meter_silent() {
    let mut scene = oil();
    scene
        .faults
        .push(fault_at(FaultKind::NodeSilent(Component::FlowMeter9), 20.0));
    let mut h = started(&scene);
    let f = run_to_fault(&mut h, 120);
    match &f.interlock {
        Interlock::InstrumentSilent {
            component,
            channel,
            silent_s,
        } => {
            assert_eq!((component.as_str(), *channel), ("FM9", "data"));
            assert!((1.0..1.2).contains(silent_s), "{silent_s}");
        }
        other => panic!("{other:?}"),
    }
    assert!((20.9..21.2).contains(&f.at_s), "{}", f.at_s);
    settle_and_check(&mut h, None);
}

#[test]
fn strain_gauge_heartbeat_lost() {
    let mut scene = oil();
    scene.faults.push(fault_at(
        FaultKind::HeartbeatLost(Component::StrainGauge19),
        20.0,
    ));
    let mut h = started(&scene);
    let f = run_to_fault(&mut h, 120);
    assert!(
        matches!(&f.interlock, Interlock::InstrumentSilent { component, channel: "heartbeat", .. } if component == "SG19"),
        "{f:?}"
    );
    settle_and_check(&mut h, None);
}

#[test]
fn sensor_reporting_its_own_fault() {
    let mut scene = oil();
    scene
        .faults
        .push(fault_at(FaultKind::SensorFlagged(Component::Gauge8), 30.0));
    let mut h = started(&scene);
    let f = run_to_fault(&mut h, 120);
    assert!(
        matches!(&f.interlock, Interlock::SensorFault { component } if component == "PG8"),
        "{f:?}"
    );
    settle_and_check(&mut h, None);
}

#[test]
fn pressurise_timeout_with_a_weak_compressor() {
    let mut scene = oil();
    scene
        .faults
        .push(fault_at(FaultKind::CompressorWeak(0.02), 0.0));
    let mut h = started(&scene);
    let f = run_to_fault(&mut h, 400);
    assert!(
        matches!(f.interlock, Interlock::PhaseTimeout { phase: PhaseName::Pressurise, after_s } if after_s >= 60.0),
        "{f:?}"
    );
    settle_and_check(&mut h, None);
}

#[test]
fn vent_timeout_with_a_blocked_vent() {
    let mut scene = oil();
    scene.faults.push(fault_at(FaultKind::VentBlocked, 0.0));
    let mut h = started(&scene);
    let f = run_to_fault(&mut h, 600);
    assert!(
        matches!(
            f.interlock,
            Interlock::PhaseTimeout {
                phase: PhaseName::Vent,
                ..
            }
        ),
        "{f:?}"
    );
    settle_and_check(&mut h, None);
}

#[test]
fn operator_start_clears_a_latched_fault_and_cycling_resumes() {
    let mut scene = oil();
    let mut silent = fault_at(FaultKind::NodeSilent(Component::FlowMeter9), 20.0);
    silent.until = Some(Duration::from_secs(30));
    scene.faults.push(silent);
    let mut h = started(&scene);
    run_to_fault(&mut h, 60);
    h.run_until(Duration::from_secs(40));
    assert_eq!(h.stations.stations()[0].phase(), PhaseName::Faulted);
    h.command(rheo_core::OperatorCommand::Start);
    let records = run_cycles(&mut h, 1, 300);
    assert!(records[0].fill_started_s > 40.0);
}

#[test]
fn stop_finishes_the_cycle_and_abort_is_immediate() {
    let scene = oil();
    let mut h = started(&scene);
    assert!(h.run_until_event(
        Duration::from_secs(60),
        |e| matches!(e, Event::Phase(p) if p.to == PhaseName::Fill)
    ));
    h.command(rheo_core::OperatorCommand::Stop);
    assert!(h.run_until_event(
        Duration::from_secs(300),
        |e| matches!(e, Event::Phase(p) if p.to == PhaseName::Idle)
    ));
    // The measurement was finished and the tank emptied and vented first.
    assert_eq!(h.records().len(), 1);
    let s = h.plant.snapshot(rheo_integration_tests::slot0()).unwrap();
    assert!(s.level_m < 0.035 && s.tank_pressure_pa < 1e3, "{s:?}");
    h.command(rheo_core::OperatorCommand::Start);
    assert!(h.run_until_event(
        Duration::from_secs(60),
        |e| matches!(e, Event::Phase(p) if p.to == PhaseName::Fill)
    ));
    h.command(rheo_core::OperatorCommand::Abort);
    assert_eq!(h.stations.stations()[0].phase(), PhaseName::Idle);
    let t = h.now() + Duration::from_secs(3);
    h.run_until(t);
    assert_safe(&h, None);
    assert!(
        h.faults().is_empty(),
        "abort is not a fault: {:?}",
        h.faults()
    );
}

/// A start after a crash mid-pressurise (the vcan SIGKILL test, on a busy
/// machine): the tank still holds more than the line's limit and valve 6
/// is shut, as the killed run left it, but has not reported yet. Gauge 8's
/// 259 kPa is then the tank's, not the line's: no `line_overpressure`
/// latch in the first tenth of a second, which left the station faulted
/// until an operator came. Above the tank's own limit it still trips at
/// once, and once valve 6 reports open the line's limit holds again.
#[test]
fn gauge_8_before_valve_6_has_reported_is_held_to_the_tank_limit() {
    use protocol::{Message, Node, Reading, StationSlot, ValvePosition};
    use rheo_core::shared::Output;
    let cfg = station_config_for(&oil(), 0);
    let slot = StationSlot::new(cfg.slot).unwrap();
    let mut st = rheo_core::Station::new(cfg, Duration::ZERO).unwrap();
    st.handle_command(Duration::ZERO, rheo_core::OperatorCommand::Start);
    let mut seq = 0u8;
    let mut send = |st: &mut rheo_core::Station, ms: u64, c: Component, reading: Reading| {
        seq = seq.wrapping_add(1);
        let msg = Message::Measurement {
            node: Node::new(slot, c),
            seq,
            reading,
        };
        st.handle_message(Duration::from_millis(ms), &msg);
    };
    let pg8 = |p: f64| Reading::Pressure {
        pressure_pa: p,
        sensor_fault: false,
    };
    let faults = |st: &mut rheo_core::Station| {
        let mut n = Vec::new();
        while let Some(o) = st.poll_output() {
            if let Output::Fault(f) = o {
                n.push(f);
            }
        }
        n
    };
    send(&mut st, 100, Component::Gauge8, pg8(259e3));
    assert!(
        faults(&mut st).is_empty(),
        "tripped before valve 6 reported"
    );
    assert_ne!(st.phase(), PhaseName::Faulted);
    // Above the tank's own limit it trips whatever valve 6 says.
    let mut st2 = rheo_core::Station::new(station_config_for(&oil(), 0), Duration::ZERO).unwrap();
    st2.handle_command(Duration::ZERO, rheo_core::OperatorCommand::Start);
    send(&mut st2, 100, Component::Gauge8, pg8(700e3));
    let f = faults(&mut st2);
    assert!(
        matches!(
            f.first().map(|f| &f.interlock),
            Some(Interlock::LineOverpressure { .. })
        ),
        "{f:?}"
    );
    // Valve 6 reports open: gauge 8 sees the line, whose limit applies.
    send(
        &mut st,
        150,
        Component::ValveEv6,
        Reading::ValvePosition(ValvePosition::Open),
    );
    send(&mut st, 200, Component::Gauge8, pg8(259e3));
    let f = faults(&mut st);
    assert!(
        matches!(f.first().map(|f| &f.interlock), Some(Interlock::LineOverpressure { pressure_pa }) if *pressure_pa > 250e3),
        "{f:?}"
    );
}
