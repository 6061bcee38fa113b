//! Distribution quantiles and tail probabilities for the fits' intervals and
//! nested-model tests: pure functions, no state. Owns nothing else; the fits
//! (`helical_fit`, `tube_fit`) call it, it calls nothing of theirs.

/// Student's t quantile (Cornish–Fisher expansion about the normal; error
/// below 1e-3 for 3 or more degrees of freedom).
pub fn student_t_quantile(p: f64, dof: f64) -> f64 {
    // Exact for one and two degrees of freedom, where the expansion is far off.
    if dof == 1.0 {
        return (std::f64::consts::PI * (p - 0.5)).tan();
    }
    if dof == 2.0 {
        return (2.0 * p - 1.0) / (2.0 * p * (1.0 - p)).sqrt();
    }
    let z = normal_quantile(p);
    let (z3, z5, z7, z9) = (z.powi(3), z.powi(5), z.powi(7), z.powi(9));
    z + (z3 + z) / (4.0 * dof)
        + (5.0 * z5 + 16.0 * z3 + 3.0 * z) / (96.0 * dof * dof)
        + (3.0 * z7 + 19.0 * z5 + 17.0 * z3 - 15.0 * z) / (384.0 * dof.powi(3))
        + (79.0 * z9 + 776.0 * z7 + 1482.0 * z5 - 1920.0 * z3 - 945.0 * z) / (92160.0 * dof.powi(4))
}

/// Standard normal quantile (Acklam's rational approximation, 1e-9).
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.383_577_518_672_69e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996,
        3.754408661907416,
    ];
    let p = p.clamp(1e-300, 1.0 - 1e-16);
    if p < 0.02425 {
        let q = (-2.0 * p.ln()).sqrt();
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    } else if p > 1.0 - 0.02425 {
        -normal_quantile(1.0 - p)
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// Upper tail of the F(1, d) distribution: `P(F > f) = P(|t_d| > √f)`, the
/// root of `t_{1−p/2}(d) = √f` in `p ∈ [1e-12, 1/2]`.
///
/// Regula falsi with the Illinois modification (the function is smooth and
/// decreasing in `p`): 6–12 quantile evaluations to a few ulps, where the
/// bisection it replaces took 60 to the same root (results agree to
/// rounding; a test checks them against each other). The helical fit
/// computes four p-values per interval, so this was a third of its time.
pub fn f1_p_value(f: f64, dof: f64) -> f64 {
    if f.is_nan() || f <= 0.0 {
        return 1.0;
    }
    let t = f.sqrt();
    // h(p) > 0 below the root, ≤ 0 above it.
    let h = |p: f64| student_t_quantile(1.0 - p / 2.0, dof) - t;
    let (mut lo, mut hi) = (1e-12, 0.5);
    let (mut h_lo, mut h_hi) = (h(lo), h(hi));
    // Outside the bracket the bisection ran to its end point.
    if h_lo.is_nan() || h_lo <= 0.0 {
        return lo;
    }
    if h_hi > 0.0 {
        return hi;
    }
    // Which end was replaced last: −1 lo, +1 hi.
    let mut last = 0i8;
    for _ in 0..200 {
        if hi - lo <= (4.0 * f64::EPSILON * hi).max(1e-19) {
            break;
        }
        let mut p = hi - h_hi * (hi - lo) / (h_hi - h_lo);
        if !(p > lo && p < hi) {
            p = 0.5 * (lo + hi);
        }
        let hp = h(p);
        if hp > 0.0 {
            lo = p;
            h_lo = hp;
            if last == -1 {
                h_hi *= 0.5;
            }
            last = -1;
        } else {
            hi = p;
            h_hi = hp;
            if last == 1 {
                h_lo *= 0.5;
            }
            last = 1;
        }
    }
    0.5 * (lo + hi)
}

/// Upper tail of the χ² distribution with 1 or 2 degrees of freedom (the
/// nested tests add one or two parameters): `P(χ²_k > x)`.
pub fn chi2_p_value(x: f64, k: usize) -> f64 {
    if x.is_nan() || x <= 0.0 {
        return 1.0;
    }
    match k {
        1 => erfc((x / 2.0).sqrt()),
        _ => (-x / 2.0).exp(),
    }
}

/// Upper tail of F(2, d): `P(F > f) = (1 + 2f/d)^(−d/2)` (closed form).
pub fn f2_p_value(f: f64, dof: f64) -> f64 {
    if f.is_nan() || f <= 0.0 {
        return 1.0;
    }
    (1.0 + 2.0 * f / dof).powf(-dof / 2.0)
}

/// Complementary error function (Numerical Recipes' Chebyshev fit, relative
/// error below 1.2e-7 everywhere).
pub fn erfc(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.26551223
        + t * (1.00002368
            + t * (0.37409196
                + t * (0.09678418
                    + t * (-0.18628806
                        + t * (0.27886807
                            + t * (-1.13520398
                                + t * (1.48851587 + t * (-0.82215223 + t * 0.17087277))))))));
    let r = t * poly.exp();
    if x >= 0.0 {
        r
    } else {
        2.0 - r
    }
}

/// Goodness of fit: `P(χ²_ν > x)`, the regularised upper incomplete gamma
/// function `Q(ν/2, x/2)` (series below `a + 1`, Lentz's continued fraction
/// above; relative error near 1e-12).
pub fn chi2_gof_p_value(x: f64, dof: usize) -> f64 {
    if x.is_nan() || x <= 0.0 || dof == 0 {
        return 1.0;
    }
    let a = dof as f64 / 2.0;
    let z = x / 2.0;
    let ln_pre = a * z.ln() - z - ln_gamma(a);
    if z < a + 1.0 {
        let (mut sum, mut term, mut ap) = (1.0 / a, 1.0 / a, a);
        for _ in 0..500 {
            ap += 1.0;
            term *= z / ap;
            sum += term;
            if term.abs() < sum.abs() * 1e-15 {
                break;
            }
        }
        (1.0 - sum * ln_pre.exp()).clamp(0.0, 1.0)
    } else {
        let tiny = 1e-300;
        let mut b = z + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..500 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < 1e-15 {
                break;
            }
        }
        (ln_pre.exp() * h).clamp(0.0, 1.0)
    }
}

/// `ln Γ(a)` for `a > 0` (Lanczos, g = 7, 9 terms).
fn ln_gamma(a: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if a < 0.5 {
        let pi = std::f64::consts::PI;
        return (pi / (pi * a).sin()).ln() - ln_gamma(1.0 - a);
    }
    let x = a - 1.0;
    let t = x + 7.5;
    let mut s = C[0];
    for (i, c) in C.iter().enumerate().skip(1) {
        s += c / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + s.ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t_quantiles() {
        assert!((student_t_quantile(0.975, 10.0) - 2.228).abs() < 2e-3);
        assert!((student_t_quantile(0.975, 4.0) - 2.776).abs() < 2e-2);
        assert!((normal_quantile(0.975) - 1.959964).abs() < 1e-6);
        // One and two degrees of freedom are exact (the expansion is not).
        assert!((student_t_quantile(0.975, 1.0) - 12.7062).abs() < 1e-3);
        assert!((student_t_quantile(0.975, 2.0) - 4.3027).abs() < 1e-3);
    }

    /// The bisection `f1_p_value` was until its regula falsi: 60 halvings.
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
    fn f1_p_value_agrees_with_the_bisection() {
        let mut worst: f64 = 0.0;
        for dof in [1.0, 2.0, 3.0, 5.0, 13.0, 14.0, 40.0, 200.0] {
            for k in 0..200 {
                let f = 10f64.powf(-3.0 + 8.0 * k as f64 / 199.0);
                let (new, old) = (f1_p_value(f, dof), f1_p_value_by_bisection(f, dof));
                // The quantile's argument 1 − p/2 is quantised at 2^-53, so
                // `t_{1−p/2} − √f` is a staircase with rounding noise near the
                // root: it changes sign several times within ~1e-14 of p, and
                // either method may stop at any of those crossings.
                let diff = (new - old).abs();
                assert!(
                    diff <= 1e-13 + 1e-12 * old,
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
        assert!((erfc(0.0) - 1.0).abs() < 1e-7 && (erfc(-1.0) - 1.842700793).abs() < 1e-6);
    }
}
