//! The helical-channel station against the simulated Fig. 2.9 rig.

use device_sim::fault::FaultKind;
use device_sim::Scene;
use rheo_integration_tests::fault_at;
use rheod::demo::helical_config_for;
use rheod::harness::{Event, Harness};
use rheod::helical::HelicalStation;
use rheod::helical_fit::Model;
use rheod::multi::AnyStation;
use rheod::record::{Interlock, IntervalRecord, PhaseName};
use rheod::{OperatorCommand, StationSet};
use std::time::Duration;

fn harness(scene: &Scene) -> Harness {
    let st = HelicalStation::new(helical_config_for(scene, 0), Duration::ZERO).unwrap();
    let set = StationSet::from_stations(vec![AnyStation::Helical(Box::new(st))]).unwrap();
    let mut h = Harness::with_stations(scene, set).unwrap();
    h.command(OperatorCommand::Start);
    h
}

fn intervals(h: &mut Harness, n: usize) -> Vec<IntervalRecord> {
    let end = h.now() + Duration::from_secs(120 * n as u64 + 60);
    while h.intervals().len() < n {
        assert!(h.now() < end, "faults: {:?}", h.faults());
        h.step();
    }
    h.intervals().into_iter().cloned().collect()
}

#[test]
fn two_hundred_seeded_runs_meet_accuracy_and_coverage() {
    let (mut n_cover, mut m_cover, runs) = (0, 0, 200);
    let (mut worst_n, mut worst_m) = (0.0f64, 0.0f64);
    for seed in 1..=runs {
        let mut scene = Scene::load("helical-mud").unwrap();
        scene.seed = seed;
        let mut h = harness(&scene);
        let r = intervals(&mut h, 1).remove(0);
        assert_eq!(r.model, Some(Model::PowerLaw), "seed {seed}: {r:?}");
        let n = r.flow_behaviour_n.unwrap();
        let m = r.consistency_m_pa_sn.unwrap();
        worst_n = worst_n.max((n - 0.5).abs());
        worst_m = worst_m.max((m / 0.5 - 1.0).abs());
        let (lo, hi) = r.flow_behaviour_n_ci95.unwrap();
        n_cover += usize::from(lo <= 0.5 && 0.5 <= hi);
        let (lo, hi) = r.consistency_m_ci95.unwrap();
        m_cover += usize::from(lo <= 0.5 && 0.5 <= hi);
    }
    let (nc, mc) = (n_cover as f64 / runs as f64, m_cover as f64 / runs as f64);
    eprintln!("worst |n − n_true| {worst_n:.4}, worst |M/M_true − 1| {worst_m:.4}; coverage n {nc:.3}, M {mc:.3}");
    assert!(worst_n < 0.02, "n within 0.02: {worst_n}");
    // The default sweep is the sweep bench's recommendation (four openings,
    // 2-s points, a 33-s interval): its M target is 5 % at the 95th
    // percentile; the worst of 200 runs stays inside it.
    assert!(worst_m < 0.05, "M within 5 %: {worst_m}");
    assert!((0.90..=0.98).contains(&nc), "n 95 % interval covers {nc}");
    assert!((0.90..=0.98).contains(&mc), "M 95 % interval covers {mc}");
}

#[test]
fn a_newtonian_oil_is_reported_as_newtonian() {
    let scene = Scene::load("helical-oil").unwrap();
    let mut h = harness(&scene);
    let rs = intervals(&mut h, 3);
    let newtonian = rs
        .iter()
        .filter(|r| r.model == Some(Model::Newtonian))
        .count();
    assert!(
        newtonian >= 2,
        "{:?}",
        rs.iter().map(|r| r.model).collect::<Vec<_>>()
    );
    for r in &rs {
        assert!((r.consistency_m_pa_sn.unwrap() / 0.05 - 1.0).abs() < 0.03);
    }
}

#[test]
fn end_losses_are_separated_by_the_two_channels() {
    let scene = Scene::load("helical-mud").unwrap();
    let mut h = harness(&scene);
    let rs = intervals(&mut h, 4);
    // True entrance loss at the mean flow: 1.5 ρ v̄²/2, tens of Pa.
    for r in &rs {
        let q2: f64 =
            r.points.iter().map(|p| p.flow_m3_s.powi(2)).sum::<f64>() / r.points.len() as f64;
        let truth = 1.5 * 1200.0 * q2 / (0.002f64 * 0.008).powi(2) / 2.0;
        let (e, sd) = r.end_loss_pa.unwrap();
        assert!(
            (e - truth).abs() < 4.0 * sd + 5.0,
            "end loss {e} ± {sd} vs {truth}"
        );
    }
}

#[test]
fn overpressure_opens_valve_8_and_latches() {
    let mut scene = Scene::load("helical-mud").unwrap();
    scene
        .faults
        .push(fault_at(FaultKind::LinePressure(600e3), 20.0));
    let mut h = harness(&scene);
    assert!(h.run_until_event(Duration::from_secs(60), |e| matches!(e, Event::Fault(_))));
    let f = h.faults()[0].clone();
    assert!(
        matches!(&f.interlock, Interlock::ChannelOverpressure { component, pressure_pa } if component == "HPG2" && *pressure_pa > 500e3),
        "{f:?}"
    );
    let t = h.now() + Duration::from_secs(6);
    h.run_until(t);
    assert_eq!(h.stations.stations()[0].phase(), PhaseName::Faulted);
    let rig = h.plant.helical(rheo_integration_tests::slot0()).unwrap();
    assert!(
        (rig.opening_pct - 100.0).abs() < 1e-9,
        "valve 8 fully open: {}",
        rig.opening_pct
    );
}

#[test]
fn a_silent_flow_meter_trips_the_station() {
    let mut scene = Scene::load("helical-mud").unwrap();
    scene.faults.push(fault_at(
        FaultKind::NodeSilent(protocol::Component::HelicalFlowMeter3),
        15.0,
    ));
    let mut h = harness(&scene);
    assert!(h.run_until_event(Duration::from_secs(60), |e| matches!(e, Event::Fault(_))));
    let f = h.faults()[0].clone();
    assert!(
        matches!(&f.interlock, Interlock::InstrumentSilent { component, channel: "data", .. } if component == "HFM3"),
        "{f:?}"
    );
}
