//! Distribution quantiles and tail probabilities for the fits' intervals and
//! nested-model tests: pure functions, no state. Owns nothing else; the fits
//! (`helical_fit`, `tube_fit`) call it, it calls nothing of theirs.
//!
//! The distributions are statrs's (a maintained, tested implementation of
//! the incomplete beta and gamma functions): exact at the small degrees of
//! freedom a 4-step cycle leaves, where the Cornish–Fisher expansion this
//! module used to carry was off by up to 2 % (t at 4 degrees of freedom).

use statrs::distribution::{ChiSquared, ContinuousCDF, FisherSnedecor, Normal, StudentsT};

/// Student's t quantile `t_p(dof)`: the closed forms at one and two degrees
/// of freedom, else statrs (the inverse of the regularised incomplete beta
/// function, to ~1e-11 relative at every degree of freedom, fractional ones
/// included). `NaN` for `p` outside (0, 1) or `dof` ≤ 0.
pub fn student_t_quantile(p: f64, dof: f64) -> f64 {
    // One and two degrees of freedom have closed forms, exact to rounding
    // (statrs's inverse is ~1e-11 off there).
    if p > 0.0 && p < 1.0 {
        if dof == 1.0 {
            return (std::f64::consts::PI * (p - 0.5)).tan();
        }
        if dof == 2.0 {
            return (2.0 * p - 1.0) / (2.0 * p * (1.0 - p)).sqrt();
        }
    }
    match StudentsT::new(0.0, 1.0, dof) {
        Ok(t) if p > 0.0 && p < 1.0 => t.inverse_cdf(p),
        _ => f64::NAN,
    }
}

/// Standard normal quantile (statrs: through the inverse complementary
/// error function).
pub fn normal_quantile(p: f64) -> f64 {
    let p = p.clamp(1e-300, 1.0 - 1e-16);
    // The standard normal: mean 0, σ 1 are valid parameters.
    match Normal::new(0.0, 1.0) {
        Ok(n) => n.inverse_cdf(p),
        Err(_) => f64::NAN,
    }
}

/// Upper tail of the F(1, d) distribution, `P(F > f)` (statrs: the
/// regularised incomplete beta function, exact, no root finding).
///
/// Until statrs this was the root of `t_{1−p/2}(d) = √f` over the
/// Cornish–Fisher t quantile, bracketed in `p ∈ [1e-12, 1/2]`; it still
/// answers within that bracket, so that what decides and reports a model
/// is the same quantity, now exact: an F under `t_{0.75}(d)²` is "1/2 or
/// more" (reported as 1/2), a p-value under 1e-12 is 1e-12.
pub fn f1_p_value(f: f64, dof: f64) -> f64 {
    if f.is_nan() || f <= 0.0 {
        return 1.0;
    }
    f_upper_tail(f, 1.0, dof).clamp(1e-12, 0.5)
}

/// Upper tail of the χ² distribution with 1 or 2 degrees of freedom (the
/// nested tests add one or two parameters): `P(χ²_k > x)`.
pub fn chi2_p_value(x: f64, k: usize) -> f64 {
    chi2_gof_p_value(x, k.clamp(1, 2))
}

/// Upper tail of F(2, d): `P(F > f)` (closed form `(1 + 2f/d)^(−d/2)`;
/// statrs's beta function gives the same to rounding).
pub fn f2_p_value(f: f64, dof: f64) -> f64 {
    if f.is_nan() || f <= 0.0 {
        return 1.0;
    }
    f_upper_tail(f, 2.0, dof)
}

/// `P(F(d1, d2) > f)`; `NaN` for degrees of freedom that are not positive.
fn f_upper_tail(f: f64, d1: f64, d2: f64) -> f64 {
    match FisherSnedecor::new(d1, d2) {
        Ok(dist) => dist.sf(f),
        Err(_) => f64::NAN,
    }
}

/// Goodness of fit: `P(χ²_ν > x)` (statrs: the regularised upper incomplete
/// gamma function `Q(ν/2, x/2)`).
pub fn chi2_gof_p_value(x: f64, dof: usize) -> f64 {
    if x.is_nan() || x <= 0.0 || dof == 0 {
        return 1.0;
    }
    match ChiSquared::new(dof as f64) {
        Ok(dist) => dist.sf(x).clamp(0.0, 1.0),
        Err(_) => f64::NAN,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t_quantiles() {
        assert!((student_t_quantile(0.975, 10.0) - 2.228).abs() < 2e-3);
        assert!((normal_quantile(0.975) - 1.959964).abs() < 1e-6);
        assert!(student_t_quantile(0.5, 3.0).abs() < 1e-12);
        assert!(student_t_quantile(1.0, 3.0).is_nan() && student_t_quantile(0.9, 0.0).is_nan());
    }

    /// Published t_{0.975} (two-sided 95 %) values at the small degrees of
    /// freedom a 3- to 7-step fit leaves, to the tables' 3 decimals; the
    /// Cornish–Fisher expansion was 1.6e-2 off at 4 degrees of freedom.
    #[test]
    fn t_quantiles_at_small_degrees_of_freedom_match_the_tables() {
        for (dof, table) in [
            (1.0, 12.706),
            (2.0, 4.303),
            (3.0, 3.182),
            (4.0, 2.776),
            (5.0, 2.571),
            (6.0, 2.447),
            (30.0, 2.042),
        ] {
            let t = student_t_quantile(0.975, dof);
            assert!(
                (t - table).abs() < 6e-4,
                "t(0.975, {dof}) = {t}, table {table}"
            );
        }
        // t_{0.995} (two-sided 99 %).
        for (dof, table) in [(1.0, 63.657), (2.0, 9.925), (3.0, 5.841), (5.0, 4.032)] {
            let t = student_t_quantile(0.995, dof);
            assert!(
                (t - table).abs() < 6e-4,
                "t(0.995, {dof}) = {t}, table {table}"
            );
        }
    }

    /// `P(F > F_{0.95}(d1, d2)) = 0.05` at the published 5 % points.
    #[test]
    fn f_tails_at_small_degrees_of_freedom_match_the_tables() {
        for (dof, table) in [
            (1.0, 161.45),
            (2.0, 18.513),
            (3.0, 10.128),
            (5.0, 6.608),
            (10.0, 4.965),
        ] {
            let p = f1_p_value(table, dof);
            assert!((p - 0.05).abs() < 2e-5, "F(1, {dof}) at {table}: p {p}");
        }
        for (dof, table) in [(1.0, 199.5), (2.0, 19.0), (3.0, 9.552), (5.0, 5.786)] {
            let p = f2_p_value(table, dof);
            assert!((p - 0.05).abs() < 2e-5, "F(2, {dof}) at {table}: p {p}");
        }
        // The bracket of the root finder this replaced: 1/2 and 1e-12.
        assert_eq!(f1_p_value(1e-6, 3.0), 0.5);
        assert_eq!(f1_p_value(1e30, 3.0), 1e-12);
    }

    /// `f1_p_value` as the root of `t_{1−p/2}(d) = √f` by bisection (what
    /// it was computed as before statrs): an independent check of the tail.
    fn f1_p_value_by_bisection(f: f64, dof: f64) -> f64 {
        let t = f.sqrt();
        let (mut lo, mut hi) = (1e-12, 0.5);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if student_t_quantile(1.0 - mid / 2.0, dof) > t {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        0.5 * (lo + hi)
    }

    #[test]
    fn f1_p_value_agrees_with_the_t_quantile_by_bisection() {
        let mut worst: f64 = 0.0;
        for dof in [1.0, 2.0, 3.0, 5.0, 13.0, 14.0, 40.0, 200.0] {
            for k in 0..200 {
                let f = 10f64.powf(-3.0 + 8.0 * k as f64 / 199.0);
                let (new, old) = (f1_p_value(f, dof), f1_p_value_by_bisection(f, dof));
                // The t quantile and the F tail are two statrs routines
                // (the inverse and the forward incomplete beta function).
                let diff = (new - old).abs();
                assert!(
                    diff <= 1e-12 + 1e-8 * old,
                    "dof {dof}, f {f}: {new:e} vs {old:e}"
                );
                worst = worst.max(diff);
            }
        }
        eprintln!("worst absolute difference {worst:.1e}");
        assert!(f1_p_value(0.0, 5.0) == 1.0 && f1_p_value(f64::NAN, 5.0) == 1.0);
    }

    #[test]
    fn tails() {
        assert!((chi2_p_value(3.841, 1) - 0.05).abs() < 1e-4);
        assert!((chi2_p_value(5.991, 2) - 0.05).abs() < 1e-4);
        assert!((f2_p_value(19.0, 2.0) - 0.05).abs() < 1e-9);
        assert!((f1_p_value(161.45, 1.0) - 0.05).abs() < 1e-3);
        assert!((chi2_gof_p_value(3.841, 1) - 0.05).abs() < 1e-4);
        assert!((chi2_gof_p_value(18.307, 10) - 0.05).abs() < 1e-4);
        assert!((chi2_gof_p_value(2.0, 40) - 1.0).abs() < 1e-9);
        assert!((chi2_gof_p_value(124.342, 100) - 0.05).abs() < 1e-4);
        assert!((chi2_p_value(6.635, 1) - 0.01).abs() < 1e-5);
    }
}
