//! The concentric-cylinder fits (rheo-core `couette_fit`) against the
//! simulator's coupled helical flow (rheo-device-sim `concentric`): sweeps
//! taken as the station will take them, with the instruments' noise, and
//! the question every scene must answer: is any unflagged value off its
//! truth by more than its uncertainty says?

mod concentric_truth;

use concentric_truth::{annulus, gap, measure, scenes, setup, REFERENCE_RATE_1_S};
use device_sim::concentric::helical_flow;
use device_sim::fluid::{Fluid, Rheology};
use rheo_core::couette::{self, Law};
use rheo_core::couette_fit;
use rheo_core::record::Flag;

#[test]
fn the_decoupled_relations_match_the_sims_coupled_flow_with_one_flow_absent() {
    let a = annulus();
    for (law, rheology) in [
        (
            Law {
                yield_stress_pa: 0.0,
                consistency_k_pa_sn: 0.5,
                flow_behaviour_n: 0.55,
            },
            Rheology::PowerLaw {
                consistency_k_pa_sn: 0.5,
                flow_behaviour_n: 0.55,
            },
        ),
        (
            Law {
                yield_stress_pa: 6.0,
                consistency_k_pa_sn: 0.3,
                flow_behaviour_n: 0.7,
            },
            Rheology::HerschelBulkley {
                yield_stress_pa: 6.0,
                consistency_k_pa_sn: 0.3,
                flow_behaviour_n: 0.7,
            },
        ),
    ] {
        let fluid = Fluid::new(rheology, 1300.0, None);
        let spin = helical_flow(&fluid, &gap(0.0), 20.0, 0.0).unwrap();
        let omega = couette::omega_rad_s(&a, &law, spin.torque_n_m);
        assert!((omega / 20.0 - 1.0).abs() < 1e-4, "{law:?}: ω {omega}");
        let push = helical_flow(&fluid, &gap(0.0), 0.0, 1.0e4).unwrap();
        let q = couette::axial_flow_m3_s(&a, &law, 1.0e4);
        assert!(
            (q / push.flow_m3_s - 1.0).abs() < 1e-4,
            "{law:?}: Q {q} {}",
            push.flow_m3_s
        );
    }
}

#[test]
fn every_unflagged_value_covers_its_truth() {
    let mut report = Vec::new();
    let (mut within, mut total, mut false_alarms) = (0, 0, 0);
    for (k, scene) in scenes().into_iter().enumerate() {
        let truth_eta = scene.truth_viscosity_pa_s();
        for seed in 0..6 {
            let (tp, ap) = measure(&scene, 1000 + 100 * k as u64 + seed);
            let a = couette_fit::analyse(&tp, &ap, &setup(1300.0));
            let ag = a.agreement.as_ref().map(|g| g.p_value);
            for (side, fit) in [
                ("torque", &a.torque),
                ("axial", &a.axial),
                ("combined", &a.combined),
            ] {
                let Some(f) = fit else { continue };
                let (eta, std) = f.viscosity_at(REFERENCE_RATE_1_S);
                let z = (eta - truth_eta) / std;
                report.push(format!(
                    "{} seed {seed} {side}: {:?} η {eta:.5} ± {std:.5} (truth {truth_eta:.5}, z {z:.2}) dropped {} agreement p {ag:?}",
                    scene.name, f.model, f.points_dropped
                ));
                total += 1;
                if z.abs() <= 2.0 {
                    within += 1;
                }
                assert!(z.abs() < 4.0, "{}", report.join("\n"));
            }
            // At a 1 % level an honest mud may be called inconsistent about
            // once in a hundred intervals.
            if a.flags.contains(&Flag::MethodsDisagree) {
                false_alarms += 1;
                continue;
            }
            let (eta, std) = a.viscosity_pa_s.expect("a combined viscosity");
            assert!(std / eta < 0.05, "{}: σ {std} of {eta}", scene.name);
        }
    }
    println!("{}", report.join("\n"));
    assert!(
        false_alarms <= 1,
        "{false_alarms} honest intervals flagged methods_disagree"
    );
    assert!(
        within as f64 >= 0.85 * total as f64,
        "{within}/{total} within 2σ\n{}",
        report.join("\n")
    );
}

#[test]
fn wall_slip_makes_the_two_methods_disagree() {
    let mut scene = scenes().remove(1);
    scene.name = "power-law mud, slipping";
    scene.slip = 4e-4;
    let truth_eta = scene.truth_viscosity_pa_s();
    let mut caught = 0;
    for seed in 0..4 {
        let (tp, ap) = measure(&scene, 2000 + seed);
        let a = couette_fit::analyse(&tp, &ap, &setup(1300.0));
        if a.flags.contains(&Flag::MethodsDisagree) {
            caught += 1;
            assert!(a.viscosity_pa_s.is_none() && a.combined.is_none());
        } else if let Some((eta, std)) = a.viscosity_pa_s {
            assert!(
                (eta - truth_eta).abs() < 3.0 * std,
                "slip passed unflagged: {eta} ± {std}, truth {truth_eta}"
            );
        }
    }
    assert!(caught >= 3, "slip caught {caught}/4");
}

#[test]
fn bad_points_are_left_out_not_fitted() {
    let scene = scenes().remove(0);
    let (mut tp, ap) = measure(&scene, 7);
    tp[2].torque_n_m = f64::NAN;
    tp[3].omega_rad_s = -1.0;
    let a = couette_fit::analyse(&tp, &ap, &setup(870.0));
    let t = a.torque.expect("the torque side still fits");
    assert_eq!(t.points_used, tp.len() - 2);
    assert_eq!(t.points_dropped, 2);
    // Nothing to fit: no flow curve, no panic.
    let none = couette_fit::analyse(&[], &[], &setup(870.0));
    assert!(none.viscosity_pa_s.is_none() && none.flags.contains(&Flag::NoFlowCurve));
}

#[test]
fn sweeps_over_different_rates_are_compared_not_called_inconsistent() {
    // Oil: the torque sweep at low rates only, the flow sweep at high
    // rates only; the two ranges do not meet. A Newtonian oil is one law
    // at every rate, so the two must not be called inconsistent.
    let mut scene = scenes().remove(0);
    scene.speeds_rad_s = concentric_truth::log_spaced(0.5, 2.0, 6);
    scene.gradients_pa_m = concentric_truth::log_spaced(2.0e4, 6.0e4, 6);
    let truth_eta = scene.truth_viscosity_pa_s();
    let mut agreed = 0;
    for seed in 0..4 {
        let (tp, ap) = measure(&scene, 3000 + seed);
        let a = couette_fit::analyse(&tp, &ap, &setup(870.0));
        let t = a.torque.as_ref().expect("a torque fit");
        let x = a.axial.as_ref().expect("an axial fit");
        assert!(
            t.rate_range_1_s.1 < x.rate_range_1_s.0,
            "{:?} {:?}",
            t.rate_range_1_s,
            x.rate_range_1_s
        );
        let ag = a.agreement.as_ref().expect("an agreement statistic");
        assert_eq!(ag.dof, 1, "one rate between the ranges");
        if ag.agree() {
            agreed += 1;
            let (eta, std) = a.viscosity_pa_s.unwrap();
            assert!((eta - truth_eta).abs() < 3.0 * std, "{eta} ± {std}");
        }
    }
    assert!(agreed >= 3, "agreed {agreed}/4");
}
