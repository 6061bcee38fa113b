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

#[test]
fn two_stations_in_one_rhythm_keep_their_slots_through_an_overrun() {
    // Issue 17: a mud cycle takes about 94 s (a 10-s gel each fill), the
    // 10-min gel an hour in overruns its slot. With a period of 100 s the
    // stations' fills stay on their grids, 50 s apart, for two hours.
    let scene = Scene::load("mud-power-law").unwrap();
    let period_s = 100.0;
    let mut configs: Vec<_> = (0..2).map(|s| station_config_for(&scene, s)).collect();
    StationSet::keep_rhythm(&mut configs, period_s);
    assert_eq!(configs[1].start_delay_s, 50.0);
    let mut h = Harness::new(&scene, configs).unwrap();
    h.command(OperatorCommand::Start);
    h.run_until(Duration::from_secs(2 * 3600));
    assert!(h.faults().is_empty(), "{:?}", h.faults());
    let records = h.records();
    for (k, name) in ["marsh-1", "marsh-2"].into_iter().enumerate() {
        let fills: Vec<f64> = records
            .iter()
            .filter(|r| r.station == name)
            .map(|r| r.fill_started_s)
            .collect();
        // 72 slots in two hours; the overrun costs some, no more.
        assert!(fills.len() >= 60, "{name}: {} cycles", fills.len());
        for f in &fills {
            let into_slot_s = (f - k as f64 * 50.0).rem_euclid(period_s);
            // Open for a quarter period, plus one sample of strain gauge 19.
            assert!(
                into_slot_s <= 25.0 + 0.2,
                "{name}: fill at {f} s is {into_slot_s} s into its slot"
            );
        }
        // Consecutive fills a whole number of periods apart: no drift.
        let overruns = fills
            .windows(2)
            .filter(|w| w[1] - w[0] > 1.5 * period_s)
            .count();
        assert!((1..=4).contains(&overruns), "{name}: {overruns} overruns");
    }
    // The records (weighed 60–70 s into a slot) of the two interleave.
    let mut done: Vec<(f64, &str)> = records
        .iter()
        .map(|r| (r.finished_s, r.station.as_str()))
        .collect();
    done.sort_by(|a, b| a.0.total_cmp(&b.0));
    let gaps: Vec<f64> = done.windows(2).map(|w| w[1].0 - w[0].0).collect();
    let min_gap = gaps.iter().copied().fold(f64::INFINITY, f64::min);
    assert!(min_gap > 20.0, "two records {min_gap} s apart");
    // Their ten-minute gels come at different times (gel.long_first_s), so
    // while one rests the other still measures.
    let max_gap = gaps.iter().copied().fold(0.0, f64::max);
    assert!(max_gap < 200.0, "no record for {max_gap} s");
    // marsh-2 fills half a period after marsh-1, to a sample, except while
    // one waits out the other's overrun (a lag of 150, 250, … s).
    let lags = lags_s(&records);
    let mut usual: Vec<f64> = lags.iter().copied().filter(|l| *l < 75.0).collect();
    assert!(usual.len() >= 50, "{lags:?}");
    assert!(usual.iter().all(|l| *l > 25.0), "{lags:?}");
    usual.sort_by(f64::total_cmp);
    let within_1s = usual.iter().filter(|l| (*l - 50.0).abs() <= 1.0).count();
    assert!(within_1s * 10 >= usual.len() * 9, "{lags:?}");
}

/// For each fill of marsh-2, how long after marsh-1's latest fill it came.
fn lags_s(records: &[&rheo_core::record::CycleRecord]) -> Vec<f64> {
    let fills = |name: &str| -> Vec<f64> {
        records
            .iter()
            .filter(|r| r.station == name)
            .map(|r| r.fill_started_s)
            .collect()
    };
    let (one, two) = (fills("marsh-1"), fills("marsh-2"));
    two.iter()
        .filter_map(|t| one.iter().rev().find(|o| *o <= t).map(|o| t - o))
        .collect()
}

#[test]
fn without_a_period_the_same_stations_drift() {
    // The contrast, so the test above tests the rhythm and not the mud: the
    // same two stations started 50 s apart and left free lose their offset
    // (the gels and the survey make cycles of different lengths).
    let scene = Scene::load("mud-power-law").unwrap();
    let mut configs: Vec<_> = (0..2).map(|s| station_config_for(&scene, s)).collect();
    StationSet::stagger(&mut configs, 50.0);
    let mut h = Harness::new(&scene, configs).unwrap();
    h.command(OperatorCommand::Start);
    h.run_until(Duration::from_secs(2 * 3600));
    let lags = lags_s(&h.records());
    let spread_s = lags.iter().copied().fold(f64::MIN, f64::max)
        - lags.iter().copied().fold(f64::MAX, f64::min);
    // Kept in a rhythm the same lags stay within a second of 50 s (above);
    // free, they wander by more than 8 s in two hours.
    assert!(spread_s > 8.0, "lags {lags:?}");
}
