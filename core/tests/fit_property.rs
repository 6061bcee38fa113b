//! Property test of the helical fit: a sweep over n, α, noise and point
//! count, where every result is an error, flagged, or within its own stated
//! uncertainty of the truth.

use device_sim::rng::Rng;
use rheo_core::duct;
use rheo_core::helical_fit::{
    fit, student_t_quantile, Channel, FitError, FitFlag, FitOptions, Model, Point,
};

#[test]
fn every_result_is_within_its_uncertainty_or_flagged() {
    let mut rng = Rng::new(2024);
    let (mut checked, mut flagged, mut errors, mut misses) = (0, 0, 0, 0);
    for alpha in [0.1, 0.4, 1.0] {
        let table = duct::table(alpha).unwrap();
        let ch = Channel {
            height_m: 0.004,
            width_m: 0.004 / alpha,
            length_m: 2.0,
            second_length_m: None,
        };
        let h: f64 = 0.004;
        for n in [0.2, 0.45, 0.7, 1.0, 1.4, 1.9] {
            let m_true = 0.3;
            for noise in [0.002, 0.01, 0.03] {
                for count in [2usize, 3, 6, 12, 20] {
                    for span in [1.05f64, 4.0] {
                        let pts: Vec<Point> = (0..count)
                            .map(|i| {
                                let q = 1e-6 * span.powf(i as f64 / (count.max(2) - 1) as f64);
                                let g = (m_true / h)
                                    * (q / (h.powi(3) * table.flux(n).unwrap())).powf(n);
                                Point {
                                    flow_m3_s: q * (1.0 + noise * rng.normal()),
                                    dp_pa: g * ch.length_m * (1.0 + noise * rng.normal()),
                                    dp2_pa: None,
                                    sems: None,
                                }
                            })
                            .collect();
                        match fit(&ch, &pts, &table, &FitOptions::default()) {
                            Err(FitError::TooFewPoints { .. }) => errors += 1,
                            Err(FitError::Duct(_) | FitError::NotConverged { .. }) => errors += 1,
                            Err(e) => panic!("unexpected error {e}"),
                            // `fit` has no yield-stress table and says so:
                            // that flag says nothing about n and M.
                            Ok(f)
                                if f.flags
                                    .iter()
                                    .any(|fl| *fl != FitFlag::YieldStressNotTested) =>
                            {
                                flagged += 1
                            }
                            Ok(f) => {
                                checked += 1;
                                // 99.9 % interval from the stated standard error.
                                let k =
                                    student_t_quantile(0.9995, (f.points_used - 2).max(1) as f64);
                                let n_std = f.n_std.unwrap_or_else(|| panic!("{f:?}"));
                                let n_hat = f.n.unwrap();
                                let n_ok = (n_hat - n).abs() <= k * n_std
                                    || (f.model == Model::Newtonian
                                        && (n - 1.0).abs() <= k * n_std);
                                let m_ok = f.model == Model::Newtonian
                                    || (f.consistency_m_pa_sn / m_true).ln().abs()
                                        <= k * f.consistency_m_std / f.consistency_m_pa_sn;
                                if !(n_ok && m_ok) {
                                    misses += 1;
                                    eprintln!("miss: α {alpha} n {n} noise {noise} count {count} span {span}: {f:?}");
                                }
                            }
                        }
                    }
                }
            }
        }
    }
    eprintln!("checked {checked}, flagged {flagged}, errors {errors}, misses {misses}");
    assert!(
        checked > 150,
        "the sweep must mostly produce checkable fits"
    );
    assert!(
        flagged > 20 && errors > 20,
        "narrow ranges and too few points must show"
    );
    // 99.9 % intervals: a miss or two in a few hundred is chance, more is a bug.
    assert!(
        misses <= 2,
        "{misses} results outside their 99.9 % interval"
    );
}
