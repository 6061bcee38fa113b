//! Issue 15: a flowline whose temperature drifts 20 °C over an hour.
//!
//! The simulator's fluids follow their own temperature laws (device-sim's
//! `thermal`: Arrhenius for η and K, an exponential for τy, from the
//! literature named there); the station knows none of them. It only reads
//! temperature transmitter TT26 (HTT10 on the helical station) and states
//! each record's temperature with its uncertainty. So the questions are the
//! record's own: does its temperature hold the flowline's over the fill,
//! and does every unflagged value hold the truth *at the temperature it
//! states*, within its uncertainty, while the mud thins by a third?

use device_sim::Scene;
use rheo_core::harness::Harness;
use rheo_core::harness::{helical_config_for, truth};
use rheo_core::helical::HelicalStation;
use rheo_core::multi::AnyStation;
use rheo_core::record::CycleRecord;
use rheo_core::{OperatorCommand, StationSet};
use rheo_integration_tests::{run_cycles, started};
use std::time::Duration;

/// A value this many standard uncertainties off is wrong, not unlucky.
const GROSS_Z: f64 = 4.0;

/// The true flowline temperature over the record's fill (sampled each
/// second): its lowest and highest.
fn true_range_c(scene: &Scene, r: &CycleRecord) -> (f64, f64) {
    let (t0, t1) = (r.fill_started_s, r.finished_s);
    let n = ((t1 - t0).ceil() as usize).max(1);
    (0..=n)
        .map(|i| scene.temperature_c(t0 + (t1 - t0) * i as f64 / n as f64))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
            (lo.min(t), hi.max(t))
        })
}

/// An hour and a quarter of a warming flowline: every record's temperature
/// within its fill's true range widened by 4 σ; every unflagged value within
/// 4 σ of the truth at its stated temperature. Returns the records.
fn warming(scene_name: &str) -> Vec<CycleRecord> {
    let scene = Scene::load(scene_name).unwrap();
    let mut h = started(&scene);
    let end = Duration::from_secs(4500);
    while h.now() < end {
        h.step();
    }
    let records: Vec<CycleRecord> = h.records().into_iter().cloned().collect();
    assert!(records.len() >= 30, "{} cycles in 75 min", records.len());
    eprintln!("{scene_name}: {} cycles in 75 min", records.len());
    assert!(h.faults().is_empty(), "{:?}", h.faults());
    let mut gross = Vec::new();
    for r in &records {
        let (t, s) = (
            r.temperature_c
                .expect("every record states its temperature"),
            r.temperature_std_c.expect("and its uncertainty"),
        );
        assert!(!r.flags.contains(&rheo_core::record::Flag::NoTemperature));
        let (lo, hi) = true_range_c(&scene, r);
        assert!(
            t >= lo - GROSS_Z * s && t <= hi + GROSS_Z * s,
            "cycle {}: {t:.3} ± {s:.3} °C, the flowline was {lo:.3}–{hi:.3} °C",
            r.cycle
        );
        if !r.flags.is_empty() {
            continue;
        }
        let want = truth(&scene.fluid_at_temperature(t), r.reference_shear_rate_1_s);
        for (what, v, sd, w) in [
            (
                "viscosity",
                r.viscosity_pa_s,
                r.viscosity_std_pa_s,
                want.viscosity_pa_s,
            ),
            (
                "τy",
                r.yield_stress_pa,
                r.yield_stress_std_pa,
                want.yield_stress_pa,
            ),
            (
                "density",
                r.density_kg_m3,
                r.density_std_kg_m3,
                want.density_kg_m3,
            ),
        ] {
            if let (Some(v), Some(sd)) = (v, sd) {
                if (v - w).abs() > GROSS_Z * sd {
                    gross.push(format!(
                        "cycle {} at {t:.2} °C: {what} {v} ± {sd} against {w}",
                        r.cycle
                    ));
                }
            }
        }
    }
    assert!(gross.is_empty(), "{gross:#?}");
    records
}

#[test]
fn an_oil_warming_20_c_in_an_hour_is_followed_at_its_stated_temperature() {
    let rs = warming("oil-warming");
    // The trend is the fluid's, not the station's: the first record near
    // 30 °C, the last near 50 °C, and the viscosity falls as the truth does
    // (by half: Arrhenius with E = 30 kJ/mol), within 2 %.
    let (first, last) = (&rs[0], rs.last().unwrap());
    let (t0, t1) = (first.temperature_c.unwrap(), last.temperature_c.unwrap());
    assert!(
        (t0 - 30.0).abs() < 1.0 && (t1 - 50.0).abs() < 0.5,
        "{t0} → {t1} °C"
    );
    let scene = Scene::load("oil-warming").unwrap();
    let ratio = last.viscosity_pa_s.unwrap() / first.viscosity_pa_s.unwrap();
    let want = scene
        .fluid_at_temperature(t1)
        .apparent_viscosity_pa_s(511.0)
        / scene
            .fluid_at_temperature(t0)
            .apparent_viscosity_pa_s(511.0);
    assert!(want < 0.6, "the oil thins: {want}");
    assert!((ratio / want - 1.0).abs() < 0.02, "{ratio} against {want}");
}

#[test]
fn a_yield_stress_mud_warming_20_c_keeps_every_value_within_its_uncertainty() {
    let rs = warming("mud-warming");
    // Its yield stress and K move with the temperature (τy 5 → 4.1 Pa);
    // the last third of the records, at 50 °C, say so.
    let scene = Scene::load("mud-warming").unwrap();
    let hot: Vec<&CycleRecord> = rs
        .iter()
        .filter(|r| r.temperature_c.unwrap() > 49.5 && r.yield_stress_pa.is_some())
        .collect();
    assert!(hot.len() >= 3, "{} records at 50 °C", hot.len());
    let ty_hot = truth(&scene.fluid_at_temperature(50.0), 511.0).yield_stress_pa;
    let mean_ty = hot.iter().map(|r| r.yield_stress_pa.unwrap()).sum::<f64>() / hot.len() as f64;
    assert!(
        (mean_ty / ty_hot - 1.0).abs() < 0.1 && (ty_hot - 5.0).abs() > 0.5,
        "τy at 50 °C: {mean_ty} against {ty_hot}"
    );
}

#[test]
fn the_helical_station_states_its_temperature_too() {
    let scene = Scene::load("helical-oil").unwrap();
    let st = HelicalStation::new(helical_config_for(&scene, 0), Duration::ZERO).unwrap();
    let set = StationSet::from_stations(vec![AnyStation::Helical(Box::new(st))]).unwrap();
    let mut h = Harness::with_stations(&scene, set).unwrap();
    h.command(OperatorCommand::Start);
    let end = Duration::from_secs(400);
    while h.intervals().len() < 2 {
        assert!(h.now() < end, "faults: {:?}", h.faults());
        h.step();
    }
    for r in h.intervals() {
        let (t, s) = (r.temperature_c.unwrap(), r.temperature_std_c.unwrap());
        let want = scene.temperature_c(r.finished_s);
        assert!(
            (t - want).abs() <= GROSS_Z * s && s < 0.5,
            "{t} ± {s} against {want}"
        );
        assert!(!r.flags.iter().any(|f| f == "no_temperature"));
    }
}

#[test]
fn a_silent_tt26_costs_the_temperature_not_the_cycle() {
    // TT26 is no safety instrument: with it silent the cycle runs, its
    // record says it has no temperature, and nothing trips.
    let scene = Scene::load("quick-oil").unwrap();
    let mut h = started(&scene);
    h.plant.inject(rheo_integration_tests::fault_at(
        device_sim::fault::FaultKind::NodeSilent(protocol::Component::TemperatureTransmitter26),
        0.0,
    ));
    let rs = run_cycles(&mut h, 1, 600);
    assert!(h.faults().is_empty(), "{:?}", h.faults());
    assert_eq!((rs[0].temperature_c, rs[0].temperature_std_c), (None, None));
    assert!(rs[0]
        .flags
        .contains(&rheo_core::record::Flag::NoTemperature));
    assert!(rs[0].viscosity_pa_s.is_some());
}
