//! The shipped sim config (`deploy/rheod-sim.toml`) against its quick scenes,
//! in the deterministic harness: what the vcan tests rely on — a Marsh cycle
//! and a helical interval each finish within seconds, and still measure.

use device_sim::Scene;
use rheo_core::harness::Harness;
use rheo_core::multi::{AnyStation, StationSet};
use rheod::config::RunConfigExt as _;
use rheod::run::RunConfig;
use std::path::Path;
use std::time::Duration;

fn config() -> RunConfig {
    let p = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/rheod-sim.toml");
    RunConfig::load(Path::new(p)).unwrap()
}

#[test]
fn a_quick_marsh_cycle_takes_seconds_and_measures() {
    let cfg = config();
    let scene = Scene::load("quick-oil").unwrap();
    let mut h = Harness::new(&scene, vec![cfg.marsh[0].clone()]).unwrap();
    h.command(rheo_core::OperatorCommand::Start);
    let recs = rheo_integration_tests::run_cycles(&mut h, 2, 120);
    let period_s = recs[1].finished_s - recs[0].finished_s;
    println!(
        "quick-oil: first record at {:.1} s, period {period_s:.1} s",
        recs[0].finished_s
    );
    assert!(recs[0].finished_s < 30.0, "{}", recs[0].finished_s);
    assert!(period_s < 30.0, "{period_s}");
    for r in &recs {
        let mu = r.viscosity_pa_s.unwrap();
        assert!((mu / 0.02 - 1.0).abs() < 0.02, "{mu}");
        assert!((r.density_kg_m3.unwrap() / 870.0 - 1.0).abs() < 0.01);
    }
    assert!(h.faults().is_empty(), "{:?}", h.faults());
}

#[test]
fn a_quick_helical_interval_takes_seconds_and_fits() {
    let cfg = config();
    let mut hc = cfg.helical[0].clone();
    hc.slot = 0;
    let scene = Scene::load("quick-helical").unwrap();
    let st = rheo_core::helical::HelicalStation::new(hc, Duration::ZERO).unwrap();
    let set = StationSet::from_stations(vec![AnyStation::Helical(Box::new(st))]).unwrap();
    let mut h = Harness::with_stations(&scene, set).unwrap();
    h.command(rheo_core::OperatorCommand::Start);
    let ok = h.run_until_event(Duration::from_secs(60), |e| {
        matches!(e, rheo_core::harness::Event::Interval(_))
    });
    assert!(ok, "no interval in 60 s: {:?}", h.faults());
    let iv = h.intervals()[0];
    println!(
        "quick-helical: interval of {:.1} s, n = {:?}",
        iv.finished_s - iv.started_s,
        iv.flow_behaviour_n
    );
    assert!(iv.finished_s - iv.started_s < 30.0);
    let n = iv.flow_behaviour_n.unwrap();
    assert!((n - 0.5).abs() < 0.03, "{n}");
    assert!(h.faults().is_empty(), "{:?}", h.faults());
}
