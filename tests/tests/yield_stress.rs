//! Issue 13: yield-stress muds on the Marsh station, over many seeds.
//!
//! Every Herschel–Bulkley and Bingham scene runs 300 seeds (600 or more
//! cycles placed from a model: the 93–97 % window is ±1.3 binomial σ at 200,
//! too tight to tell a calibrated interval from a wrong one), each with its
//! instruments' gain errors drawn from the accuracy the station states
//! (`[calibration] random`, the rig's kinetic-energy `k` too), through the
//! survey cycle and the cycles whose
//! steps the plan placed. For every cycle after the survey the test asks
//! what a mud engineer relies on: the model named right, `τy`, `n` and the
//! viscosity at the reported rate near the truth, and the 95 % intervals
//! holding it as often as they say. And for every cycle, the survey and
//! raised ones too: no unflagged value more than four standard
//! uncertainties from its truth.

use device_sim::Scene;
use rheo_core::harness::truth;
use rheo_core::record::CycleRecord;
use rheo_core::step_plan::StepSource;
use rheo_core::tube_fit::Model;
use rheo_integration_tests::{off_truth, run_cycles, started};

#[derive(Default, Debug)]
struct Tally {
    cycles: usize,
    model_right: usize,
    visc_err_max: f64,
    ty_err_max: f64,
    n_err_max: f64,
    ty_covered: usize,
    n_covered: usize,
    ty_ci: usize,
    n_ci: usize,
    visc_z2: f64,
    ty_z2: f64,
    n_z2: f64,
    /// Over every cycle (survey and raised ones too): unflagged values off
    /// their truth by more than `GROSS_Z` of their stated uncertainty.
    all_cycles: usize,
    gross: Vec<String>,
}

/// A value this many standard uncertainties off is wrong, not unlucky
/// (6e-5 of a normal's mass lies beyond).
const GROSS_Z: f64 = 4.0;

/// Whether any unflagged value of `r` is off its truth by more than its
/// uncertainty allows: the question for every cycle, whatever planned its
/// steps.
fn gross(t: &mut Tally, scene: &Scene, r: &CycleRecord, seed: u64) {
    t.all_cycles += 1;
    if !r.flags.is_empty() {
        return;
    }
    let truth = truth(&scene.fluid, r.reference_shear_rate_1_s);
    let checks = [
        (
            "viscosity",
            r.viscosity_pa_s,
            r.viscosity_std_pa_s,
            truth.viscosity_pa_s,
        ),
        (
            "τy",
            r.yield_stress_pa,
            r.yield_stress_std_pa,
            truth.yield_stress_pa,
        ),
        (
            "n",
            r.flow_behaviour_n,
            r.flow_behaviour_n_std,
            truth.flow_behaviour_n,
        ),
    ];
    for off in off_truth(&checks, GROSS_Z) {
        t.gross.push(format!(
            "seed {seed} cycle {} ({:?}): {off}",
            r.cycle, r.step_plan
        ));
    }
}

fn tally(scene_name: &str, seeds: u64, cycles: usize) -> Tally {
    let mut t = Tally::default();
    for seed in 1..=seeds {
        let mut scene = Scene::load(scene_name).unwrap();
        scene.seed = seed;
        scene.calibration.random = true;
        // The station knows its k to ± 0.05 (its config): draw the rig's
        // inlet coefficient with that spread, as the gains are drawn from
        // their accuracy.
        scene.calibration.inlet_loss_k_std =
            rheo_core::StationConfig::default().entrance_loss_k_std;
        let mut h = started(&scene);
        let records = run_cycles(&mut h, cycles, 400 * cycles as u64);
        for r in &records {
            gross(&mut t, &scene, r, seed);
        }
        for r in records
            .iter()
            .filter(|r| matches!(r.step_plan, StepSource::Adapted { .. }))
        {
            add(&mut t, &scene, r, seed);
        }
    }
    t
}

fn add(t: &mut Tally, scene: &Scene, r: &CycleRecord, seed: u64) {
    let truth = truth(&scene.fluid, r.reference_shear_rate_1_s);
    let want = if truth.flow_behaviour_n == 1.0 {
        Model::Bingham
    } else {
        Model::HerschelBulkley
    };
    t.cycles += 1;
    if std::env::var_os("RHEO_VERBOSE").is_some() {
        eprintln!(
            "seed {seed} cycle {}: {:?} τy {:?}±{:?} n {:?}±{:?} η {:?} at {:.0} vs {:.5} steps {:?} flags {:?}",
            r.cycle,
            r.model,
            r.yield_stress_pa,
            r.yield_stress_std_pa,
            r.flow_behaviour_n,
            r.flow_behaviour_n_std,
            r.viscosity_pa_s,
            r.reference_shear_rate_1_s,
            truth.viscosity_pa_s,
            r.steps.iter().map(|s| s.setpoint_pa).collect::<Vec<_>>(),
            r.flags
        );
    }
    if r.model == Some(want) {
        t.model_right += 1;
    }
    let (Some(visc), Some(ty)) = (r.viscosity_pa_s, r.yield_stress_pa) else {
        return;
    };
    let visc_err = visc / truth.viscosity_pa_s - 1.0;
    t.visc_err_max = t.visc_err_max.max(visc_err.abs());
    t.visc_z2 += ((visc - truth.viscosity_pa_s) / r.viscosity_std_pa_s.unwrap()).powi(2);
    let ty_err = (ty - truth.yield_stress_pa).abs();
    // Of the bound: 5 % of τy or 0.3 Pa, whichever is larger.
    t.ty_err_max = t
        .ty_err_max
        .max(ty_err / (0.3f64).max(0.05 * truth.yield_stress_pa));
    if let Some(n) = r.flow_behaviour_n {
        t.n_err_max = t.n_err_max.max((n - truth.flow_behaviour_n).abs());
    }
    if let Some(s) = r.yield_stress_std_pa {
        t.ty_z2 += ((ty - truth.yield_stress_pa) / s).powi(2);
    }
    if let (Some(n), Some(s)) = (r.flow_behaviour_n, r.flow_behaviour_n_std) {
        t.n_z2 += ((n - truth.flow_behaviour_n) / s).powi(2);
    }
    if let Some((lo, hi)) = r.yield_stress_ci95 {
        t.ty_ci += 1;
        t.ty_covered += usize::from((lo..=hi).contains(&truth.yield_stress_pa));
    }
    if let Some((lo, hi)) = r.flow_behaviour_n_ci95 {
        t.n_ci += 1;
        t.n_covered += usize::from((lo..=hi).contains(&truth.flow_behaviour_n));
    }
}

fn check(scene_name: &str) {
    let seeds = std::env::var("RHEO_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(300);
    // Survey, (for a mud the survey hardly flows: raised,) then two or more
    // cycles placed from a model.
    let t = tally(scene_name, seeds, 4);
    let pct = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
    eprintln!(
        "{scene_name}: {} adapted cycles; model right {:.1} %; worst viscosity {:.2} %, τy {:.2} of its bound (5 % or 0.3 Pa), n {:.4}; CI cover τy {:.1} % n {:.1} %; z RMS viscosity {:.2} τy {:.2} n {:.2}",
        t.cycles,
        pct(t.model_right, t.cycles),
        100.0 * t.visc_err_max,
        t.ty_err_max,
        t.n_err_max,
        pct(t.ty_covered, t.ty_ci),
        pct(t.n_covered, t.n_ci),
        (t.visc_z2 / t.cycles as f64).sqrt(),
        (t.ty_z2 / t.ty_ci.max(1) as f64).sqrt(),
        (t.n_z2 / t.n_ci.max(1) as f64).sqrt()
    );
    assert!(
        t.cycles as u64 >= seeds,
        "{scene_name}: the plan adapted in too few cycles: {t:?}"
    );
    assert!(
        t.gross.is_empty(),
        "{scene_name}: {} of {} cycles have an unflagged value off by more than {GROSS_Z} σ: {:?}",
        t.gross.len(),
        t.all_cycles,
        &t.gross[..t.gross.len().min(10)]
    );
    assert!(pct(t.model_right, t.cycles) >= 95.0, "{scene_name}: {t:?}");
    assert!(t.visc_err_max < 0.01, "{scene_name}: {t:?}");
    assert!(t.ty_err_max < 1.0, "{scene_name}: {t:?}");
    assert!(t.n_err_max < 0.03, "{scene_name}: {t:?}");
    // `n` of a Bingham mud has no interval to cover (it is not a parameter
    // of its model); a wrong model choice is counted above.
    let n_free = scene_name != "mud-bingham";
    for (c, n) in [(t.ty_covered, t.ty_ci), (t.n_covered, t.n_ci)]
        .into_iter()
        .take(if n_free { 2 } else { 1 })
    {
        if n > 0 {
            // Against the simulator's own tube physics (issue 15), the
            // station's σ carries a model uncertainty for the developing
            // entrance's viscous loss (`rheology::ENTRANCE_VISCOUS_STD`),
            // which it cannot tell apart per mud: the claim is that the
            // intervals are never over-confident (at least 93 %), and not
            // wider than twice the errors (z RMS at least 0.5, below).
            let p = pct(c, n);
            assert!(
                p >= 93.0,
                "{scene_name}: 95 % intervals cover {p:.1} %: {t:?}"
            );
        }
    }
    for (z2, n) in [(t.ty_z2, t.ty_ci), (t.n_z2, t.n_ci)]
        .into_iter()
        .take(if n_free { 2 } else { 1 })
    {
        if n > 0 {
            let z_rms = (z2 / n as f64).sqrt();
            assert!(
                (0.5..=1.3).contains(&z_rms),
                "{scene_name}: z RMS {z_rms:.2}: {t:?}"
            );
        }
    }
}

#[test]
fn light_mud_tau_y_2_pa() {
    check("mud-hb-light");
}

#[test]
fn bentonite_mud_tau_y_5_pa() {
    check("mud-herschel-bulkley");
}

#[test]
fn weighted_mud_tau_y_12_pa() {
    check("mud-hb-weighted");
}

#[test]
fn heavy_mud_tau_y_20_pa() {
    check("mud-hb-heavy");
}

#[test]
fn bingham_mud() {
    check("mud-bingham");
}
