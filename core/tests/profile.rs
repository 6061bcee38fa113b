//! `profile_fit` against profiles of known fluids (`profile_truth`: the
//! momentum balance integrated numerically, not the fit's closed form),
//! clean and as a profiler gives them: noise, a biased band at each wall,
//! an origin off the centre, outliers, a lopsided or undeveloped flow.
//!
//! The question each scene asks: is any unflagged value off its truth by
//! more than its stated uncertainty allows?

#[path = "profile_truth/mod.rs"]
mod profile_truth;

use profile_truth::{
    bingham_slot, herschel_bulkley_pipe, measure, newtonian_slot, power_law_pipe, setup_for,
    Profiler, Truth,
};
use rheo_core::profile_fit::{analyse, Geometry, ProfileAnalysis, ProfilePoint, ProfileSetup};
use rheo_core::record::Flag;
use rheo_core::tube_fit::Model;

fn scenes() -> [(&'static str, Truth, Model); 4] {
    [
        ("newtonian slot", newtonian_slot(), Model::Newtonian),
        ("power-law pipe", power_law_pipe(), Model::PowerLaw),
        ("bingham slot", bingham_slot(), Model::Bingham),
        (
            "herschel-bulkley pipe",
            herschel_bulkley_pipe(),
            Model::HerschelBulkley,
        ),
    ]
}

/// Each value the analysis states with a σ, against its truth: `(name,
/// error / σ)`; a value without a σ is not stated as measured and not
/// checked. The law's parameters only under the truth's law (under
/// another, `n` or `τy` is that law's, not the fluid's).
fn z_scores(a: &ProfileAnalysis, t: &Truth, law: Model, centre_m: f64) -> Vec<(&'static str, f64)> {
    let mut z = Vec::new();
    let mut push = |name, est: Option<f64>, sd: Option<f64>, truth: f64| {
        if let (Some(e), Some(s)) = (est, sd) {
            z.push((name, (e - truth) / s));
        }
    };
    push(
        "wall_shear_rate_1_s",
        Some(a.wall_shear_rate_1_s),
        a.wall_shear_rate_std_1_s,
        t.wall_rate_1_s(),
    );
    push("centre_m", Some(a.centre_m), a.centre_std_m, centre_m);
    if a.model == Some(law) {
        push(
            "flow_behaviour_n",
            a.flow_behaviour_n,
            a.flow_behaviour_n_std,
            t.n,
        );
        push(
            "consistency_k_pa_sn",
            a.consistency_k_pa_sn,
            a.consistency_k_std_pa_sn,
            t.k_pa_sn,
        );
        push(
            "yield_stress_pa",
            Some(a.yield_stress_pa),
            a.yield_stress_std_pa,
            t.yield_stress_pa,
        );
    }
    z
}

/// Clean profiles (0.1 % noise, σ known): each law is told, and its values
/// are within a few σ, those σ small.
#[test]
fn clean_profiles_give_their_laws() {
    for (name, t, law) in scenes() {
        let p = Profiler {
            noise_rel: 0.001,
            ..Profiler::default()
        };
        let a = analyse(&measure(&t, &p, 7), &setup_for(&t)).unwrap();
        assert_eq!(a.model, Some(law), "{name}: {a:#?}");
        assert!(a.flags.is_empty(), "{name}: {:?}", a.flags);
        for (what, z) in z_scores(&a, &t, law, 0.0) {
            assert!(z.abs() < 4.0, "{name}: {what} off by {z:.1} σ: {a:#?}");
        }
        let n = a.flow_behaviour_n.unwrap();
        assert!((n - t.n).abs() < 0.01, "{name}: n {n}");
        let k_rel_std = a.consistency_k_std_pa_sn.unwrap() / a.consistency_k_pa_sn.unwrap();
        assert!(k_rel_std < 0.05, "{name}: u(K)/K {k_rel_std}");
        assert!((a.yield_stress_pa - t.yield_stress_pa).abs() < 0.02 * t.wall_stress_pa());
        assert_eq!(a.points.used + a.points.wall_band, a.points.given);
    }
}

/// Profiles as a profiler gives them: 128 points with 1 % noise, the band within 8 % of
/// each wall reading 10 % of the centre velocity too high, an origin
/// 0.3 mm off the centre and every 16th point an outlier. The wall bands
/// and the outliers go; the centre is found; the law is told in most
/// runs, and no stated value is off its truth by more than 4 σ; about 95 %
/// are within 2 σ.
#[test]
fn messy_profiles_cover_their_truth() {
    for report_std in [true, false] {
        let (mut within_2, mut total, mut told, mut runs) = (0, 0, 0, 0);
        for (name, t, law) in scenes() {
            for seed in 0..20 {
                let p = Profiler {
                    points: 128,
                    centre_m: 3e-4,
                    wall_bias: (0.08, 0.1),
                    outlier_every: 16,
                    report_std,
                    ..Profiler::default()
                };
                let a = analyse(&measure(&t, &p, 100 + seed), &setup_for(&t)).unwrap();
                runs += 1;
                assert!(
                    !a.flags.contains(&Flag::ProfileAsymmetric)
                        && !a.flags.contains(&Flag::ProfileNotDeveloped),
                    "{name} seed {seed}: a symmetric, developed profile flagged {:?}",
                    a.flags
                );
                assert!(
                    a.points.outliers >= 3,
                    "{name} seed {seed}: outliers {:?}",
                    a.points
                );
                if a.model == Some(law) {
                    told += 1;
                } else {
                    println!(
                        "{name} seed {seed} (σ known {report_std}): {:?} {:?}",
                        a.model, a.flags
                    );
                }
                if a.flags.contains(&Flag::ModelMisfit) {
                    continue;
                }
                for (what, z) in z_scores(&a, &t, law, 3e-4) {
                    assert!(
                        z.abs() < 4.0,
                        "{name} seed {seed} (σ known {report_std}): {what} off by {z:.1} σ: {a:#?}"
                    );
                    total += 1;
                    within_2 += usize::from(z.abs() <= 2.0);
                }
            }
        }
        let coverage = within_2 as f64 / total as f64;
        println!(
            "σ known {report_std}: law told in {told} of {runs} runs; {within_2} of {total} values within 2 σ ({:.1} %)",
            100.0 * coverage
        );
        assert!(
            told as f64 >= 0.85 * runs as f64,
            "law told in {told} of {runs}"
        );
        assert!(
            (0.88..=0.995).contains(&coverage),
            "2-σ coverage {coverage:.3} (σ known {report_std})"
        );
    }
}

/// One half 6 % faster than the other (a beam off the axis, a bend
/// upstream): flagged.
#[test]
fn a_lopsided_profile_is_flagged_asymmetric() {
    let t = herschel_bulkley_pipe();
    let mut flagged = 0;
    for seed in 0..10 {
        let p = Profiler {
            left_scale: 1.06,
            ..Profiler::default()
        };
        let a = analyse(&measure(&t, &p, seed), &setup_for(&t)).unwrap();
        flagged += usize::from(a.flags.contains(&Flag::ProfileAsymmetric));
        assert!(
            a.asymmetry_z.is_some_and(|z| z > 0.0),
            "{:?}",
            a.asymmetry_z
        );
    }
    assert!(flagged >= 9, "flagged in {flagged} of 10");
}

/// An entrance-flow profile, its maximum about 3 % above the centre's
/// halfway to the wall: flagged not developed.
#[test]
fn a_profile_with_its_maximum_off_the_centre_is_flagged_not_developed() {
    let h = 0.005;
    let mut rng = device_sim::rng::Rng::new(3);
    let pts: Vec<ProfilePoint> = (0..64)
        .map(|i| {
            let y = -h + (i as f64 + 0.5) * 2.0 * h / 64.0;
            let u = y.abs() / h;
            let v = 0.2 * (1.0 - u.powi(6)) * (1.0 + 0.25 * u * u - 0.25 * u.powi(4));
            ProfilePoint {
                position_m: y,
                velocity_m_s: v + 0.001 * rng.normal(),
                velocity_std_m_s: Some(0.001),
            }
        })
        .collect();
    let setup = ProfileSetup::new(Geometry::Slot { width_m: 2.0 * h }, 1000.0);
    let a = analyse(&pts, &setup).unwrap();
    assert!(
        a.flags.contains(&Flag::ProfileNotDeveloped),
        "{:?}",
        a.flags
    );
}

/// Eq 3.8 beside the fit: exact for a power law, far off under a yield
/// stress (the plug flattens the profile as a low `n` would).
#[test]
fn eq_3_8_is_right_for_a_power_law_and_biased_by_a_plug() {
    let p = Profiler {
        points: 201,
        noise_rel: 1e-4,
        ..Profiler::default()
    };
    let t = power_law_pipe();
    let mut setup = setup_for(&t);
    setup.wall_band_fraction = 0.0;
    let a = analyse(&measure(&t, &p, 1), &setup).unwrap();
    let n38 = a.eq_3_8.flow_behaviour_n.unwrap();
    assert!((n38 - t.n).abs() < 0.02, "eq 3.8 n {n38}");
    let k38 = a.eq_3_8.consistency_k_pa_sn.unwrap();
    assert!((k38 / t.k_pa_sn - 1.0).abs() < 0.05, "eq 3.8 K {k38}");

    let t = bingham_slot();
    let a = analyse(&measure(&t, &p, 1), &setup_for(&t)).unwrap();
    let n38 = a.eq_3_8.flow_behaviour_n.unwrap();
    assert!(
        (n38 - 1.0).abs() > 0.2,
        "eq 3.8 n {n38} for a Bingham fluid"
    );
    assert_eq!(a.model, Some(Model::Bingham));
    assert!(
        (a.plug_width_m - 2.0 * t.yield_stress_pa / t.g_pa_m).abs()
            < 4.0 * a.plug_width_std_m.unwrap()
    );
}
