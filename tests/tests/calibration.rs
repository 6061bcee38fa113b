//! Issue 15, point 2: a tube 0.5 % off its nominal diameter whose entrance
//! loss the station does not know. Before calibration the station's water
//! and oil viscosities carry the tube's error (η ∝ d⁴: 2 %); after one
//! calibration on water both are within 0.3 % of the truth, and every
//! record cites the calibration.

use device_sim::Scene;
use rheo_core::calibration::{CalibrationSource, ReferenceFluid};
use rheo_core::harness::Harness;
use rheo_core::harness::{station_config_for, truth};
use rheo_core::multi::{AnyStation, StationSet};
use rheo_core::{OperatorCommand, Station};
use rheo_integration_tests::run_cycles;
use std::time::Duration;

/// True tube diameter of the rig, 0.5 % over the nominal 4 mm the operator
/// configures.
const TRUE_DIAMETER_M: f64 = 0.00402;
const NOMINAL_DIAMETER_M: f64 = 0.004;

/// `name`'s built-in scene on the off-nominal rig with a sharp inlet, the
/// station told the nominal diameter and nothing of the entrance (its
/// default k_entrance).
fn off_nominal(name: &str) -> Scene {
    let mut s = Scene::load(name).unwrap();
    s.rig.tube_diameter_m = TRUE_DIAMETER_M;
    // A square-edged inlet (Idelchik: about 0.5; the sim's default is a
    // rounded 0): an entrance loss the station's default 0.3 ± 0.2 does not
    // know.
    s.rig.inlet_loss_k = 0.45;
    s.station.tube_diameter_m = Some(NOMINAL_DIAMETER_M);
    s
}

/// Mean relative viscosity error of `n` cycles of `scene` run by `station`,
/// and the records.
fn viscosity_error(
    scene: &Scene,
    station: Station,
    n: usize,
) -> (f64, Vec<rheo_core::record::CycleRecord>) {
    let set = StationSet::from_stations(vec![AnyStation::Marsh(Box::new(station))]).unwrap();
    let mut h = Harness::with_stations(scene, set).unwrap();
    h.command(OperatorCommand::Start);
    let records = run_cycles(&mut h, n, 900 * n as u64);
    let t = truth(&scene.fluid, records[0].reference_shear_rate_1_s);
    let err = records
        .iter()
        .map(|r| r.viscosity_pa_s.unwrap() / t.viscosity_pa_s - 1.0)
        .sum::<f64>()
        / n as f64;
    (err, records)
}

#[test]
fn after_calibration_on_water_water_and_oil_are_within_0_3_percent() {
    let water = off_nominal("water");
    let mut oil = off_nominal("oil");
    oil.seed = 99;
    let cfg = station_config_for(&water, 0);
    assert_eq!(cfg.tube_diameter_m, NOMINAL_DIAMETER_M);
    // Before: the nominal tube gives the d⁴ error.
    let (before, recs) = viscosity_error(
        &oil,
        Station::new(station_config_for(&oil, 0), Duration::ZERO).unwrap(),
        2,
    );
    assert!(
        before.abs() > 0.015,
        "oil before calibration: {:.3} %",
        before * 100.0
    );
    assert_eq!(recs[0].calibration.source, CalibrationSource::Nominal);
    // Calibrate on water.
    let cal = rheod::calibrate::run_calibration(
        &water,
        cfg.clone(),
        ReferenceFluid::Water,
        5,
        "2026-12-17T00:00:00Z".into(),
    )
    .unwrap();
    let d_err = cal.d_eff_m / TRUE_DIAMETER_M - 1.0;
    assert!(
        d_err.abs() < 3.0 * cal.d_eff_std_m / cal.d_eff_m && d_err.abs() < 1e-3,
        "d_eff {} ± {} vs {TRUE_DIAMETER_M}",
        cal.d_eff_m,
        cal.d_eff_std_m
    );
    // After: both fluids on the calibrated station.
    for (scene, name) in [(&water, "water"), (&oil, "oil")] {
        let mut st = Station::new(station_config_for(scene, 0), Duration::ZERO).unwrap();
        st.set_calibration(Some(&cal));
        let (err, recs) = viscosity_error(scene, st, 3);
        assert!(
            err.abs() < 3e-3,
            "{name} after calibration: {:.3} %",
            err * 100.0
        );
        for r in &recs {
            assert_eq!(r.calibration.source, CalibrationSource::Calibrated);
            assert_eq!(r.calibration.at.as_deref(), Some("2026-12-17T00:00:00Z"));
            assert_eq!(r.calibration.d_eff_m, cal.d_eff_m);
            assert!(!r.calibration_cycle);
        }
        eprintln!(
            "{name}: {:.3} % after calibration (d_eff {:.6} mm, k_entrance {:.3} ± {:.3})",
            err * 100.0,
            cal.d_eff_m * 1e3,
            cal.k_entrance,
            cal.k_entrance_std
        );
    }
}

/// The calibration cycles are flagged as such, the last carries the
/// result, and the station's next cycles use it without a restart.
#[test]
fn a_calibration_takes_effect_on_the_next_cycle_without_a_restart() {
    let water = off_nominal("water");
    let cfg = station_config_for(&water, 0);
    let run =
        rheo_core::calibration::CalibrationRun::new(&cfg, ReferenceFluid::Water, 2, "t0".into());
    let mut st = Station::new(cfg, Duration::ZERO).unwrap();
    st.start_calibration(run);
    let set = StationSet::from_stations(vec![AnyStation::Marsh(Box::new(st))]).unwrap();
    let mut h = Harness::with_stations(&water, set).unwrap();
    h.command(OperatorCommand::Start);
    let recs = run_cycles(&mut h, 3, 2700);
    assert!(
        recs[0].calibration_cycle && recs[1].calibration_cycle,
        "{recs:?}"
    );
    assert!(recs[0].calibration_result.is_none());
    let Some(rheo_core::record::CalibrationOutcome::Calibrated(cal)) = &recs[1].calibration_result
    else {
        panic!(
            "no calibration on the second cycle: {:?}",
            recs[1].calibration_result
        );
    };
    assert!(!recs[2].calibration_cycle);
    assert_eq!(recs[2].calibration.source, CalibrationSource::Calibrated);
    assert_eq!(recs[2].calibration.d_eff_m, cal.d_eff_m);
    assert_eq!(recs[0].calibration.source, CalibrationSource::Nominal);
}
