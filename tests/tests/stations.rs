//! Several stations on one bus, and long runs in simulated time.

use device_sim::Scene;
use protocol::{Message, StationSlot};
use rheo_core::harness::station_config_for;
use rheo_core::harness::Harness;
use rheo_core::{OperatorCommand, StationSet};
use rheo_integration_tests::run_cycles;
use std::time::Duration;

#[test]
fn three_staggered_stations_share_a_bus() {
    let scene = Scene::load("oil").unwrap();
    let mut configs: Vec<_> = (0..3).map(|s| station_config_for(&scene, s)).collect();
    StationSet::stagger(&mut configs, 30.0);
    let mut h = Harness::new(&scene, configs).unwrap();
    h.command(OperatorCommand::Start);
    let records = run_cycles(&mut h, 9, 1200);
    for name in ["marsh-1", "marsh-2", "marsh-3"] {
        assert!(
            records.iter().filter(|r| r.station == name).count() >= 2,
            "{name}"
        );
    }
    // First fills 30 s apart: results come more often than one station gives.
    let first = |name: &str| {
        records
            .iter()
            .find(|r| r.station == name)
            .unwrap()
            .fill_started_s
    };
    let (a, b, c) = (first("marsh-1"), first("marsh-2"), first("marsh-3"));
    assert!(
        (b - a - 30.0).abs() < 2.0 && (c - b - 30.0).abs() < 2.0,
        "{a} {b} {c}"
    );
    // Every command went to the sender's own nodes only.
    for (_, f) in h.sent_frames() {
        if let Ok(Message::Command { node, .. }) = Message::try_from(f) {
            assert!(node.slot.get() < 3);
        }
    }
    for r in &records {
        let t = rheo_core::harness::truth(&scene.fluid, r.reference_shear_rate_1_s);
        assert!(
            (r.viscosity_pa_s.unwrap() / t.viscosity_pa_s - 1.0).abs() < 0.01,
            "{}",
            r.station
        );
    }
    assert!(h.faults().is_empty(), "{:?}", h.faults());
    assert_eq!(h.stations.decode_errors(), 0);
}

#[test]
fn two_stations_on_one_slot_are_refused() {
    let scene = Scene::load("oil").unwrap();
    let err = StationSet::new(
        vec![station_config_for(&scene, 1), station_config_for(&scene, 1)],
        Duration::ZERO,
    );
    assert!(err.is_err());
    assert!(StationSlot::new(4).is_none());
}

#[test]
fn an_hour_of_rig_time_cycles_without_faults() {
    let scene = Scene::load("mud-power-law").unwrap();
    let mut h = rheo_integration_tests::started(&scene);
    h.run_until(Duration::from_secs(3600));
    let records = h.records();
    // About 70 s a cycle and 25 s for the 10-s gel of every cycle after
    // the survey: ~38 cycles an hour, all measured, none faulted.
    assert!(records.len() >= 34, "{} cycles", records.len());
    assert!(h.faults().is_empty(), "{:?}", h.faults());
    for (k, r) in records.iter().enumerate() {
        assert_eq!(r.cycle, k as u64 + 1);
        assert!((r.flow_behaviour_n.unwrap() - 0.5).abs() < 0.03);
        assert_eq!(r.lost_frames, 0);
    }
}

#[test]
fn lost_frames_are_counted_and_the_cycle_still_measures() {
    let mut scene = Scene::load("oil").unwrap();
    scene.faults.push(rheo_integration_tests::fault_at(
        device_sim::fault::FaultKind::FrameLoss(0.005),
        0.0,
    ));
    let mut h = rheo_integration_tests::started(&scene);
    let records = run_cycles(&mut h, 2, 600);
    for r in &records {
        assert!(r.lost_frames > 0 && r.flags.contains(&rheo_core::record::Flag::FramesLost));
        let t = rheo_core::harness::truth(&scene.fluid, r.reference_shear_rate_1_s);
        assert!((r.viscosity_pa_s.unwrap() / t.viscosity_pa_s - 1.0).abs() < 0.01);
    }
}

#[test]
fn corrupted_frames_never_panic_the_core() {
    let mut scene = Scene::load("oil").unwrap();
    scene.faults.push(rheo_integration_tests::fault_at(
        device_sim::fault::FaultKind::FrameCorruption(0.01),
        0.0,
    ));
    let mut h = rheo_integration_tests::started(&scene);
    h.run_until(Duration::from_secs(300));
    assert!(
        h.stations.decode_errors() > 0,
        "corruption reached the decoder"
    );
}
