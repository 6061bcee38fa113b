//! Issue 15: gel strength on a thixotropic mud, against a truth the station
//! does not share.
//!
//! device-sim's `mud-thixotropic` carries a structure parameter λ by
//! Moore's kinetics (`dλ/dt = a(1 − λ) − b γ̇ λ`, device-sim's `fluid`
//! module): the mud in the tube rebuilds its yield stress while it rests and
//! loses it while it flows. The station knows nothing of that law; it shears,
//! rests, ramps control valve 7 and reads the breakthrough. The truth of a
//! gel is the sim's own: the static yield stress `τy0 + λ Δτy` of the tube's
//! mud at the instant it starts to flow after a rest, read off the plant.
//! The gel the station reports must be that within the σ it states, and the
//! 10-min gel must stand clearly above the 10-s one.

use device_sim::fluid::Rheology;
use device_sim::Scene;
use rheo_core::harness::station_config_for;
use rheo_core::harness::Harness;
use rheo_core::record::CycleRecord;
use rheo_core::OperatorCommand;
use rheo_integration_tests::slot0;
use std::time::Duration;

/// A breakthrough in the sim: the tube's mud, at rest for at least this
/// long, starts to flow.
const REST_MIN_S: f64 = 5.0;

#[test]
fn a_thixotropic_muds_gels_grow_with_rest_as_its_structure_does() {
    let scene = Scene::load("mud-thixotropic").unwrap();
    let mut cfg = station_config_for(&scene, 0);
    // A 10-min gel every 20 minutes, so that two fit in the run.
    cfg.gel.long_period_s = 1200.0;
    let mut h = Harness::new(&scene, vec![cfg]).unwrap();
    h.command(OperatorCommand::Start);
    let (ty0, dty) = match (scene.fluid.rheology, scene.fluid.thixotropy) {
        (
            Rheology::HerschelBulkley {
                yield_stress_pa, ..
            },
            Some(th),
        ) => (yield_stress_pa, th.delta_yield_stress_pa),
        _ => panic!("mud-thixotropic is a thixotropic Herschel–Bulkley mud"),
    };
    // The sim's breakthroughs: (time, static yield stress the instant before).
    let mut breakthroughs: Vec<(f64, f64)> = Vec::new();
    let (mut at_rest_since, mut last_lambda) = (None::<f64>, 0.0);
    let mut long = 0;
    while long < 2 {
        h.step();
        assert!(h.faults().is_empty(), "{:?}", h.faults());
        assert!(h.now() < Duration::from_secs(5400), "{long} long gels");
        let t = h.now().as_secs_f64();
        let flow = h.plant.snapshot(slot0()).unwrap().fill_flow_m3_s;
        let lambda = h.plant.tube_structure(slot0()).unwrap();
        if flow <= 1e-12 {
            at_rest_since.get_or_insert(t);
        } else if let Some(t0) = at_rest_since.take() {
            if t - t0 >= REST_MIN_S {
                breakthroughs.push((t, ty0 + last_lambda * dty));
            }
        }
        last_lambda = lambda;
        long = h
            .records()
            .iter()
            .filter(|r| r.gel_10min_pa.is_some())
            .count();
    }
    let records: Vec<CycleRecord> = h.records().into_iter().cloned().collect();
    let mut short = Vec::new();
    let mut long = Vec::new();
    for r in &records {
        // This fill's breakthroughs: the first is the fill's own start (the
        // tube rested since the last fill), then one per gel, short first.
        let mut truths = breakthroughs
            .iter()
            .filter(|(t, _)| *t >= r.fill_started_s && *t <= r.finished_s)
            .skip(1)
            .map(|b| b.1);
        for (g, sd, rest, into) in [
            (r.gel_10s_pa, r.gel_10s_std_pa, r.gel_10s_rest_s, &mut short),
            (
                r.gel_10min_pa,
                r.gel_10min_std_pa,
                r.gel_10min_rest_s,
                &mut long,
            ),
        ] {
            let Some(g) = g else { continue };
            let (sd, rest) = (sd.unwrap(), rest.unwrap());
            let want = truths
                .next()
                .expect("a breakthrough in the sim for each gel");
            eprintln!(
                "cycle {}: gel {g:.3} ± {sd:.3} Pa after {rest:.1} s; the sim's {want:.3}",
                r.cycle
            );
            assert!(
                (g - want).abs() <= 3.0 * sd,
                "cycle {}: {g} ± {sd} Pa after {rest} s, the sim's tube broke at {want}",
                r.cycle
            );
            into.push(g);
        }
    }
    assert!(short.len() >= 3 && long.len() >= 2, "{short:?} {long:?}");
    // The 10-s gel is the structure of seconds, the 10-min one of minutes.
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(
        mean(&long) > 2.0 * mean(&short),
        "10 s {short:?}, 10 min {long:?}"
    );
    // And the flow curve the steps measure is the broken-down mud's: τy
    // near the base 3.5 Pa, not the rested 12 Pa.
    let ty: Vec<f64> = records.iter().filter_map(|r| r.yield_stress_pa).collect();
    assert!(
        ty.iter().all(|t| *t < 6.0),
        "the steps see the broken-down mud: {ty:?}"
    );
}
