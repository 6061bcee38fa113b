//! Fitting one interval of the helical-channel station: points `(Q_i, Δp_i)`
//! → the model the data support (Newtonian, power law `τ = M γ̇ⁿ`, Bingham or
//! Herschel–Bulkley `τ = τy + M γ̇ⁿ`), its `n`, `M` and `τy` with standard
//! errors and 95 % intervals, and flags where the method fails.
//!
//! - **Gradient**: one channel of length `L`: `G = Δp/L` (end losses folded
//!   in). Two channels of lengths `L1 > L2` in series at the same `Q`
//!   (Fig. 2.9): `Δp_k = G L_k + Δp_end`, so `G = (Δp1 − Δp2)/(L1 − L2)` and
//!   the end loss comes out too.
//! - **Model**: `ln G = ln(M/h) + n (ln(Q/h³) − ln F(n, α))`, with `F` from the
//!   [`FluxTable`] — a formula, no PDE per point. Least squares in `ln G`
//!   (relative errors, as the sensors' are) by Levenberg–Marquardt on
//!   `(n, ln M)`; standard errors from `s² (JᵀJ)⁻¹` with the residual scatter
//!   `s² = SSR/(N − 2)`; 95 % intervals from Student's t.
//! - **Weights**: when every point carries the standard errors of its means
//!   ([`PointSems`], as the station's do), each residual is weighted by
//!   `1/u(ln G)`: the drops' errors by the path `G` took (their covariance
//!   included), the flow's through `∂ ln G/∂ ln Q = n`, each at least
//!   `model_accuracy_ln_g`. The weights are scaled to a mean square of 1, so
//!   the scatter `s²` is still estimated from the residuals (a wrong overall
//!   size of the standard errors does not change the stated uncertainty)
//!   and only their shape is taken. It matters on the rig: the gauges' noise
//!   is relative to the line pressure, so the lowest flows' `G` (a small
//!   difference of large pressures) is 5–8× noisier than the highest flows'.
//!   Unweighted, the nested tests took that noise for a curvature (a yield
//!   stress claimed for 3 of 100 power-law runs at the 0.1 % level) and τy
//!   sat 0.6 σ low.
//! - **Yield stress**: with a [`HbFluxTable`] for the channel,
//!   `Q = h³ (G h/M)^(1/n) F(n, α, Y)`, `Y = τy/(G h)`, is fitted too
//!   (Herschel–Bulkley: `(τy, ln M, n)`; Bingham: `n = 1`). `G` is implicit
//!   in `Q` there, so each point's residual is the `ln Q` misfit at its
//!   measured `G` divided by the local slope `∂ ln Q/∂ ln G = 1/n − Y ∂ ln F/∂Y`:
//!   one Newton step towards the `ln G` residual, exact to first order, and
//!   exactly the power-law residual at `τy = 0` (so the nested sums of
//!   squares are comparable). Levenberg–Marquardt with the table's analytic
//!   derivatives, `τy ≥ 0`, `n` inside the table; `τy` is capped where the
//!   lowest-gradient point reaches the table's largest yield number
//!   (`0.6 Y_c`). A fit that ends on that cap (or on the table's `n` limits)
//!   is not extrapolated: no yield stress is claimed and the record is
//!   flagged [`FitFlag::YieldStressOutOfRange`]. Without a table (it is
//!   built in the background at start-up) only Newtonian and power law are
//!   tried, flagged [`FitFlag::YieldStressNotTested`].
//! - **Yield-stress uncertainties**: with the points' standard errors, the
//!   variances of `(τy, ln M, n)` are those errors propagated to first order
//!   through the fit and the end-loss fit together (`ErrorPaths`: the end
//!   loss is fitted from the same drops, so its error is correlated with
//!   each gradient's), 95 % intervals with the normal factor. The classic
//!   interval (`s² (JᵀJ)⁻¹` with Student's factor) is their floor: the wider
//!   of the two is reported, with its σ and factor. Without standard errors,
//!   or where they do not propagate (NaN, a table error): the larger of the
//!   classic and the HC3 sandwich variance, plus the end loss's spread, with
//!   Student's factor.
//! - **Model selection** ("no more than the data needs"), nested F-tests:
//!   a free `n` against Newtonian (power law) at `model_test_level` (5 %);
//!   a yield stress (Bingham against Newtonian, Herschel–Bulkley against
//!   power law) and a free `n` beside a yield stress (Herschel–Bulkley
//!   against Bingham) at the stricter `yield_test_level` (0.1 %).
//!   Herschel–Bulkley needs both its tests; when both two-parameter models
//!   beat Newtonian the one with the smaller sum of squares is reported.
//!   Why 0.1 %: unweighted, on the simulated rig, the tests were
//!   anti-conservative; at 1 % a yield stress was claimed for 4 of 20
//!   Newtonian and 1 of 20 power-law runs, and `n ≠ 1` for 5 of 20 Bingham
//!   runs at 5 %. The cause was the points' unequal noise (see **Weights**;
//!   the two points of one opening are not correlated, −0.03 over 320
//!   pairs). With the weights, 0 of 100 power-law runs claim a yield stress
//!   at 0.1 %; the level stays until its power is charted. The scatter a
//!   test measures against is never taken below `model_accuracy_ln_g`, so
//!   near-exact data cannot resolve a model on rounding or on the flux
//!   tables' own errors.
//! - **Outliers**: points whose residual exceeds 4 robust standard deviations
//!   (1.4826 × median absolute residual) of a first fit are dropped, at most a
//!   fifth of the points, and the fit repeated; the record says how many.
//! - **Failure modes**, each a flag or a typed error: fewer points than
//!   parameters; a flow range too narrow to tell `n` (`n` withheld); `n` or `α`
//!   outside the solver's verified range; Levenberg–Marquardt not converging;
//!   a generalised (Kozicki) Reynolds number above laminar.

use crate::duct::{self, DuctError, FluxTable};
use crate::duct_hb::{self, DuctHbError, HbFluxAtN, HbFluxTable};
use crate::stats::f1_p_value;
pub use crate::stats::{normal_quantile, student_t_quantile};
use serde::Serialize;

/// Geometry of the channel(s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Channel {
    /// Duct height `h` (the short side).
    pub height_m: f64,
    /// Duct width `b`.
    pub width_m: f64,
    /// Effective length of the (first) channel.
    pub length_m: f64,
    /// Length of a second channel in series (Fig. 2.9), if any.
    pub second_length_m: Option<f64>,
}

impl Channel {
    /// Aspect ratio `h/b ≤ 1`.
    pub fn alpha(&self) -> f64 {
        self.height_m.min(self.width_m) / self.height_m.max(self.width_m)
    }

    fn h(&self) -> f64 {
        self.height_m.min(self.width_m)
    }

    /// Hydraulic diameter `2 h b / (h + b)`.
    pub fn hydraulic_diameter_m(&self) -> f64 {
        2.0 * self.height_m * self.width_m / (self.height_m + self.width_m)
    }
}

/// One point of an interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// Flow.
    pub flow_m3_s: f64,
    /// Pressure drop over the (first) channel.
    pub dp_pa: f64,
    /// Pressure drop over the second channel, with two channels.
    pub dp2_pa: Option<f64>,
    /// Standard errors of the point's means, when known: the fit then
    /// weights each point by them (see the module docs).
    pub sems: Option<PointSems>,
}

/// Standard errors of a [`Point`]'s means (from the readings averaged into
/// it). The two drops share gauge 5, so they are anti-correlated: their
/// covariance is needed for the error of the total drop the fit uses.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PointSems {
    /// Standard error of the mean flow.
    pub flow_m3_s: f64,
    /// Standard error of the mean drop over the first channel.
    pub dp_pa: f64,
    /// Standard error of the mean drop over the second channel (0 with one).
    pub dp2_pa: f64,
    /// Covariance of the two mean drops (0 when not known).
    pub dp_dp2_cov_pa2: f64,
}

/// The model reported: the Marsh tube's four (serde names `newtonian`,
/// `power_law`, `bingham`, `herschel_bulkley`).
pub use crate::tube_fit::Model;

/// Flags on a fit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum FitFlag {
    /// The flows span too little to tell `n`; `n` is withheld.
    FlowRangeTooNarrow,
    /// Points were rejected as outliers.
    OutliersRejected,
    /// Generalised Reynolds number above the laminar limit.
    Turbulent,
    /// The second channel's drop is not smaller than the first's: end losses
    /// could not be separated, the first channel alone was used.
    EndLossUnresolved,
    /// No Herschel–Bulkley flux table was available (it is still being
    /// built): only Newtonian and power law were tried.
    YieldStressNotTested,
    /// The yield-stress fits ran out of the flux table's range (a point's
    /// yield number `τy/(G h)` above `0.6 Y_c`, or `n` outside 0.3–1.2): no
    /// yield stress is claimed rather than one extrapolated.
    YieldStressOutOfRange,
}

impl FitFlag {
    /// The flag's name in a record (`flow_range_too_narrow`, …): its serde
    /// name.
    pub fn as_str(self) -> &'static str {
        match self {
            FitFlag::FlowRangeTooNarrow => "flow_range_too_narrow",
            FitFlag::OutliersRejected => "outliers_rejected",
            FitFlag::Turbulent => "turbulent",
            FitFlag::EndLossUnresolved => "end_loss_unresolved",
            FitFlag::YieldStressNotTested => "yield_stress_not_tested",
            FitFlag::YieldStressOutOfRange => "yield_stress_out_of_range",
        }
    }
}

/// Why no fit was made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FitError {
    /// Fewer usable points than the model has parameters.
    #[error("{got} usable points, the fit needs at least {need}")]
    TooFewPoints {
        /// Points needed.
        need: usize,
        /// Points given.
        got: usize,
    },
    /// A point with a non-positive or non-finite flow or gradient.
    #[error("point {index}: flow and pressure gradient must be positive and finite")]
    BadPoint {
        /// Index of the point.
        index: usize,
    },
    /// The duct model cannot be evaluated (range, convergence).
    #[error(transparent)]
    Duct(#[from] DuctError),
    /// Levenberg–Marquardt did not converge.
    #[error("fit did not converge after {iterations} iterations")]
    NotConverged {
        /// Iterations spent.
        iterations: usize,
    },
    /// The channel geometry is not usable.
    #[error("{0}")]
    Geometry(String),
}

/// Options of a fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitOptions {
    /// Fluid density for the Reynolds number (none: not checked).
    pub density_kg_m3: Option<f64>,
    /// Laminar limit of the generalised Reynolds number.
    pub laminar_reynolds_max: f64,
    /// Smallest `ln(Q_max/Q_min)` that can identify `n`.
    pub min_log_flow_range: f64,
    /// Shear rate of the reported apparent viscosity.
    pub reference_shear_rate_1_s: f64,
    /// Significance level of the F-test for the power law.
    pub model_test_level: f64,
    /// Significance level of the F-tests that add a yield stress.
    pub yield_test_level: f64,
    /// Accuracy of the duct law in `ln G` (flux tables, fully developed
    /// flow): the nested tests measure a richer model's gain against at
    /// least this scatter, so data closer to a model than the law itself is
    /// known cannot resolve a richer one.
    pub model_accuracy_ln_g: f64,
    /// Levenberg–Marquardt iteration limit.
    pub max_iterations: usize,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            density_kg_m3: None,
            laminar_reynolds_max: 2100.0,
            min_log_flow_range: 0.15,
            reference_shear_rate_1_s: 511.0,
            model_test_level: 0.05,
            yield_test_level: 0.001,
            model_accuracy_ln_g: 1e-3,
            max_iterations: 100,
        }
    }
}

/// Result of a fit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Fit {
    /// The model the data support.
    pub model: Model,
    /// `n` (1 for Newtonian and Bingham; withheld when the flow range is too
    /// narrow).
    pub n: Option<f64>,
    /// Standard error of the free `n` (also when Newtonian or Bingham is
    /// chosen: it says how far from 1 the data allow `n` to be).
    pub n_std: Option<f64>,
    /// 95 % interval of `n` (models with a free `n`).
    pub n_ci95: Option<(f64, f64)>,
    /// Yield stress `τy` of the model (0 for models without one; none when
    /// no yield-stress model was tested).
    pub yield_stress_pa: Option<f64>,
    /// Its standard error (models with a yield stress).
    pub yield_stress_std_pa: Option<f64>,
    /// 95 % interval of `τy` (Student's t; models with a yield stress).
    pub yield_stress_ci95: Option<(f64, f64)>,
    /// `M` (Pa·sⁿ).
    pub consistency_m_pa_sn: f64,
    /// Standard error of `M`.
    pub consistency_m_std: f64,
    /// 95 % interval of `M`.
    pub m_ci95: (f64, f64),
    /// Apparent viscosity `M γ̇_ref^(n−1)`.
    pub apparent_viscosity_pa_s: f64,
    /// The reference shear rate.
    pub reference_shear_rate_1_s: f64,
    /// End loss per channel at the interval's mean flow (two channels),
    /// from `c Q²` fitted to the point-by-point separation, and its standard error.
    pub end_loss_pa: Option<(f64, f64)>,
    /// Residual standard deviation of `ln G` (of the weighted residuals,
    /// weights scaled to a mean square of 1, when the points carry
    /// standard errors).
    pub residual_std: f64,
    /// p-value of the power law against Newtonian (F-test).
    pub power_law_p_value: Option<f64>,
    /// p-value of the best yield-stress model against the same model without
    /// the yield stress (Herschel–Bulkley against power law when it was
    /// fitted, else Bingham against Newtonian).
    pub yield_stress_p_value: Option<f64>,
    /// Whether Levenberg–Marquardt converged.
    pub converged: bool,
    /// Iterations.
    pub iterations: usize,
    /// Points used.
    pub points_used: usize,
    /// Indices of rejected outliers.
    pub outliers: Vec<usize>,
    /// Largest generalised Reynolds number.
    pub reynolds_max: Option<f64>,
    /// Flags.
    pub flags: Vec<FitFlag>,
}

/// The points in logarithms, `x = ln(Q/h³)`, `y = ln G`, and each point's
/// weight `w = 1/u(ln G)`, scaled to a mean `w²` of 1 (all 1 when the
/// points carry no standard errors).
struct Data {
    x: Vec<f64>,
    y: Vec<f64>,
    w: Vec<f64>,
}

/// Least squares of `y = m + n (x − ln F(n))` (with `m = ln(M/h)`).
fn levenberg_marquardt(
    d: &Data,
    idx: &[usize],
    table: &FluxTable,
    start_n: f64,
    max_iterations: usize,
) -> Result<(f64, f64, f64, usize, bool), FitError> {
    let mut n = start_n.clamp(duct::N_MIN, duct::N_MAX);
    let lnf = |n: f64| table.flux(n).map(f64::ln);
    let resid = |n: f64, m: f64| -> Result<f64, FitError> {
        let lf = lnf(n)?;
        Ok(idx
            .iter()
            .map(|&i| (d.w[i] * (d.y[i] - m - n * (d.x[i] - lf))).powi(2))
            .sum())
    };
    let sw2: f64 = idx.iter().map(|&i| d.w[i] * d.w[i]).sum();
    let best_m = |n: f64| -> Result<f64, FitError> {
        let lf = lnf(n)?;
        Ok(idx
            .iter()
            .map(|&i| d.w[i] * d.w[i] * (d.y[i] - n * (d.x[i] - lf)))
            .sum::<f64>()
            / sw2)
    };
    let mut m = best_m(n)?;
    let mut ssr = resid(n, m)?;
    let mut lambda = 1e-3;
    for it in 1..=max_iterations {
        let lf = lnf(n)?;
        let dlf = table.dln_flux_dn(n)?;
        // J rows: [∂/∂n, ∂/∂m] of the model.
        let (mut a11, mut a12, mut a22, mut g1, mut g2) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for &i in idx {
            let w = d.w[i];
            let jn = w * (d.x[i] - lf - n * dlf);
            let r = w * (d.y[i] - m - n * (d.x[i] - lf));
            a11 += jn * jn;
            a12 += jn * w;
            a22 += w * w;
            g1 += jn * r;
            g2 += w * r;
        }
        let mut accepted = false;
        for _ in 0..30 {
            let (b11, b22) = (a11 * (1.0 + lambda), a22 * (1.0 + lambda));
            let det = b11 * b22 - a12 * a12;
            if det.is_nan() || det == 0.0 {
                lambda *= 10.0;
                continue;
            }
            let dn = (b22 * g1 - a12 * g2) / det;
            let dm = (b11 * g2 - a12 * g1) / det;
            let n_new = (n + dn).clamp(duct::N_MIN, duct::N_MAX);
            let m_new = m + dm;
            let ssr_new = resid(n_new, m_new)?;
            if ssr_new <= ssr {
                let small = (n_new - n).abs() < 1e-10 && (m_new - m).abs() < 1e-10;
                let rel = (ssr - ssr_new) / ssr.max(1e-300);
                n = n_new;
                m = m_new;
                ssr = ssr_new;
                lambda = (lambda * 0.1).max(1e-12);
                accepted = true;
                // On the clamp the fit can only creep along the bound: stop,
                // and let the caller refuse the out-of-range n.
                let on_bound = n_new <= duct::N_MIN || n_new >= duct::N_MAX;
                if small || rel < 1e-12 || (on_bound && rel < 1e-6) {
                    return Ok((n, m, ssr, it, true));
                }
                break;
            }
            lambda *= 10.0;
        }
        if !accepted {
            // No step lowers the sum: at the minimum to rounding.
            return Ok((n, m, ssr, it, true));
        }
    }
    Ok((n, m, ssr, max_iterations, false))
}

/// The points of a yield-stress fit: `x = ln(Q/h³)`, `y = ln G`, `G h`.
struct YieldData<'a> {
    x: Vec<f64>,
    y: Vec<f64>,
    /// Weights, as [`Data::w`].
    w: Vec<f64>,
    gh: Vec<f64>,
    ln_h: f64,
    table: &'a HbFluxTable,
}

/// One point of a [`YieldData`] at some parameters ([`YieldData::row`]).
struct Row {
    misfit: f64,
    slope: f64,
    j: [f64; 3],
}

/// A yield-stress fit: `[τy, ln M, n]` (`n = 1` for Bingham).
#[derive(Debug, Clone, Copy)]
struct YieldFit {
    p: [f64; 3],
    ssr: f64,
    /// `(JᵀJ)⁻¹` of the free parameters (`k × k` upper-left).
    inverse: [[f64; 3]; 3],
    converged: bool,
    /// `τy` on the table's cap, or `n` on its limits: not a usable fit.
    on_bound: bool,
}

impl<'a> YieldData<'a> {
    fn new(x: Vec<f64>, y: Vec<f64>, w: Vec<f64>, h: f64, table: &'a HbFluxTable) -> Self {
        let gh = y.iter().map(|y| y.exp() * h).collect();
        YieldData {
            x,
            y,
            w,
            gh,
            ln_h: h.ln(),
            table,
        }
    }

    /// Largest `τy` the table covers at every point: `Y_max · min(G h)`.
    fn tau_max_pa(&self) -> f64 {
        self.table.yield_max() * self.gh.iter().copied().fold(f64::INFINITY, f64::min)
    }

    /// Point `i` at `p`: its weighted `ln Q` misfit at the measured `G`,
    /// the slope `∂ ln Q/∂ ln G` (> 1/n, as `∂ ln F/∂Y < 0`) that turns the
    /// misfit into the `ln G` residual to first order, and that weighted
    /// residual's derivatives in `[τy, ln M, n]` (slope held).
    fn row(&self, at: &HbFluxAtN<'_>, p: [f64; 3], i: usize) -> Result<Row, DuctHbError> {
        let [tau, ln_m, n] = p;
        let (x, y, gh) = (self.x[i], self.y[i], self.gh[i]);
        let yn = tau / gh;
        let (ln_f, d_n, d_y) = at.ln_flux_and_derivatives(yn)?;
        let u = y + self.ln_h - ln_m;
        let slope = 1.0 / n - yn * d_y;
        let w = self.w[i] / slope;
        Ok(Row {
            misfit: self.w[i] * (u / n + ln_f - x),
            slope,
            j: [d_y / gh * w, -w / n, (d_n - u / (n * n)) * w],
        })
    }

    /// One pass over the points at `p` (the first `k` parameters free).
    ///
    /// Each residual is the `ln Q` misfit divided by its point's slope
    /// `∂ ln Q/∂ ln G`. Returns two sums of squares: with the slopes `held`
    /// (those of the current iterate: the objective a trial step is judged
    /// by, for which the Jacobian is exact), and with the slopes at `p`
    /// itself, which go into `fresh` together with the Gauss–Newton normal
    /// equations `JᵀJ` (`a`) and `Jᵀr` (`g`) on them. One table evaluation
    /// per point serves both, so an accepted trial step needs no second pass
    /// for the next iteration. Without `held` the first sum is the second.
    fn pass(
        &self,
        p: [f64; 3],
        k: usize,
        held: Option<&[f64]>,
        fresh: &mut [f64],
        a: &mut [[f64; 3]; 3],
        g: &mut [f64; 3],
    ) -> Result<(f64, f64), DuctHbError> {
        let at = self.table.at_n(p[2])?;
        *a = [[0.0; 3]; 3];
        *g = [0.0; 3];
        let (mut ssr_held, mut ssr) = (0.0, 0.0);
        for i in 0..self.x.len() {
            let Row { misfit, slope, j } = self.row(&at, p, i)?;
            fresh[i] = slope;
            let r = misfit * (1.0 / slope);
            ssr += r * r;
            if let Some(h) = held {
                let rh = misfit * (1.0 / h[i]);
                ssr_held += rh * rh;
            }
            for (r1, j1) in j.iter().enumerate().take(k) {
                g[r1] += j1 * r;
                for (c1, j2) in j.iter().enumerate().take(k) {
                    a[r1][c1] += j1 * j2;
                }
            }
        }
        Ok((if held.is_some() { ssr_held } else { ssr }, ssr))
    }
}

impl YieldData<'_> {
    /// The parameter variances at `p` by the heteroscedasticity-consistent
    /// sandwich estimator HC3 (MacKinnon & White 1985):
    /// `(JᵀJ)⁻¹ Σ (rᵢ/(1 − hᵢᵢ))² jᵢ jᵢᵀ (JᵀJ)⁻¹`, `hᵢᵢ = jᵢᵀ (JᵀJ)⁻¹ jᵢ`.
    /// The classic `s² (JᵀJ)⁻¹` takes the (weighted) residuals to share one
    /// scatter; where the points' own standard errors are not known, or
    /// misstate how the noise differs between points, the sandwich follows
    /// the residuals instead. Before the points were weighted, the classic
    /// one understated u(τy) by about 1.5× on the yield plan (z RMS 1.5–1.8),
    /// the lowest flows, which carry τy, being the noisiest.
    fn hc3_variances(
        &self,
        p: [f64; 3],
        k: usize,
        inverse: &[[f64; 3]; 3],
    ) -> Result<[f64; 3], DuctHbError> {
        let at = self.table.at_n(p[2])?;
        let mut meat = [[0.0; 3]; 3];
        for i in 0..self.x.len() {
            let Row { misfit, slope, j } = self.row(&at, p, i)?;
            let r = misfit * (1.0 / slope);
            let mut lev = 0.0;
            for (a, ja) in j.iter().enumerate().take(k) {
                for (b, jb) in j.iter().enumerate().take(k) {
                    lev += ja * inverse[a][b] * jb;
                }
            }
            // A point with leverage 1 fixes its own residual: no information
            // on the noise there (held off the division by zero).
            let e = r / (1.0 - lev).max(0.05);
            for a in 0..k {
                for b in 0..k {
                    meat[a][b] += e * e * j[a] * j[b];
                }
            }
        }
        let mut var = [0.0; 3];
        for (i, v) in var.iter_mut().enumerate().take(k) {
            let mut sum = 0.0;
            for a in 0..k {
                for b in 0..k {
                    sum += inverse[i][a] * meat[a][b] * inverse[b][i];
                }
            }
            *v = sum;
        }
        Ok(var)
    }
}

/// How one point's gradient `G` was formed from its drops.
#[derive(Debug, Clone, Copy)]
enum GradientPath {
    /// Both drops less the fitted end losses, over both channels' length.
    BothLessEnds { length_m: f64 },
    /// The difference of the drops, over the channels' difference in length.
    Difference { length_m: f64 },
    /// The first drop alone, over the first channel.
    FirstDrop,
}

/// How each point's measured errors reach the `ln G` a fit sees: the first
/// derivatives for propagating the points' standard errors through the
/// whole estimate, end-loss fit included ([`YieldData::propagated_variances`]).
///
/// With two channels the end loss `c` is fitted from every point's two
/// drops, and each gradient then takes `2 c Q²` off its own drops' sum: an
/// error in a point's drops moves its own `ln G` and, through `c`, every
/// other point's, and the two moves are correlated (the drops share gauge 5).
/// Adding the end loss's spread to the fit's variance as if independent
/// understated `u(τy)` on the yield plan by about a fifth (z RMS 1.22 on
/// synthetic points with exactly known, independent Gaussian errors, 1.12
/// with one channel).
struct ErrorPaths {
    /// Per point: `∂ ln G/∂Δp₁`, `∂ ln G/∂Δp₂` with the end loss held.
    dy_dd: Vec<[f64; 2]>,
    /// Per point: `∂c/∂Δp₁`, `∂c/∂Δp₂`, and `∂ ln G/∂c`; `None` without an
    /// end-loss fit.
    end: Option<Vec<[f64; 3]>>,
    /// Per point: the variances of the mean drops, their covariance, and the
    /// variance of `ln Q`.
    var: Vec<[f64; 4]>,
}

impl YieldData<'_> {
    /// The parameter variances at `p` by first-order propagation of the
    /// points' own standard errors through the fit and the end-loss fit
    /// together: `δp = −Σ gₜ (δyₜ − δxₜ/sₜ)`, `gₜ = (JᵀJ)⁻¹ jₜ wₜ`, with
    /// `δy` each point's own drops' share plus `∂ ln G/∂c · δc`, and `δc`
    /// from every point's drops; each point's terms summed with its drops'
    /// covariance before squaring. `idx[t]` is the point of row `t`. Left
    /// out, as second order: the flow's own path into `c` (through the `Q²`
    /// it is fitted against) and into `G` (through `2 c Q²`), about 0.3 % of
    /// the flow's term on the yield plan. The ends' Birge ratio (see
    /// `ErrorPaths`) scales `c`'s whole share, its covariance with each
    /// point's own drops included: a heuristic for an end loss that is not
    /// `c Q²`, estimated from `N − 1` ends yet given the normal factor.
    ///
    /// The duct law's accuracy floor of the weights is not added: it guards
    /// the weights against points more precise than the law, it is not an
    /// error of each point (the sim's independent duct solver agrees with
    /// the table to 6e-5). With it, on synthetic points with exactly known
    /// errors, u(τy) came out 10 % high (z RMS 0.91); without it 0.99.
    fn propagated_variances(
        &self,
        p: [f64; 3],
        k: usize,
        inverse: &[[f64; 3]; 3],
        idx: &[usize],
        paths: &ErrorPaths,
    ) -> Result<[f64; 3], DuctHbError> {
        let at = self.table.at_n(p[2])?;
        let n_points = paths.dy_dd.len();
        // Per point: g (zero for points left out of the fit) and 1/slope.
        let mut g = vec![[0.0; 3]; n_points];
        let mut inv_slope = vec![0.0; n_points];
        for (t, &i) in idx.iter().enumerate() {
            let Row { slope, j, .. } = self.row(&at, p, t)?;
            for (a, ga) in g[i].iter_mut().enumerate().take(k) {
                *ga = (0..k).map(|b| inverse[a][b] * j[b]).sum::<f64>() * self.w[t];
            }
            inv_slope[i] = 1.0 / slope;
        }
        // ∂p/∂c (negated), the end loss's pull on every fitted gradient.
        let mut vc = [0.0; 3];
        if let Some(end) = &paths.end {
            for (gi, e) in g.iter().zip(end) {
                for a in 0..k {
                    vc[a] += gi[a] * e[2];
                }
            }
        }
        let mut var = [0.0; 3];
        for i in 0..n_points {
            let [a1, a2] = paths.dy_dd[i];
            let [v1, v2, cov, vq] = paths.var[i];
            let (b1, b2) = paths
                .end
                .as_ref()
                .map_or((0.0, 0.0), |e| (e[i][0], e[i][1]));
            for (a, v) in var.iter_mut().enumerate().take(k) {
                let c1 = g[i][a] * a1 + vc[a] * b1;
                let c2 = g[i][a] * a2 + vc[a] * b2;
                let cq = g[i][a] * inv_slope[i];
                *v += c1 * c1 * v1 + c2 * c2 * v2 + 2.0 * c1 * c2 * cov + cq * cq * vq;
            }
        }
        Ok(var)
    }
}

/// Solve `a x = b` (the first `k ≤ 3` rows) by Gaussian elimination with
/// partial pivoting; `None` if singular.
fn solve_small(mut a: [[f64; 3]; 3], mut b: [f64; 3], k: usize) -> Option<[f64; 3]> {
    for c in 0..k {
        let piv = (c..k).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[piv][c] == 0.0 || !a[piv][c].is_finite() {
            return None;
        }
        a.swap(c, piv);
        b.swap(c, piv);
        let pivot_row = a[c];
        for r in c + 1..k {
            let f = a[r][c] / pivot_row[c];
            for (x, p) in a[r].iter_mut().zip(pivot_row).take(k).skip(c) {
                *x -= f * p;
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = [0.0; 3];
    for r in (0..k).rev() {
        let mut sum = b[r];
        for cc in r + 1..k {
            sum -= a[r][cc] * x[cc];
        }
        x[r] = sum / a[r][r];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// `a⁻¹` of the first `k` rows and columns.
fn invert_small(a: [[f64; 3]; 3], k: usize) -> Option<[[f64; 3]; 3]> {
    let mut inv = [[0.0; 3]; 3];
    for c in 0..k {
        let mut e = [0.0; 3];
        e[c] = 1.0;
        let col = solve_small(a, e, k)?;
        for r in 0..k {
            inv[r][c] = col[r];
        }
    }
    Some(inv)
}

/// Levenberg–Marquardt on `[τy, ln M, n]` (`k = 3`, Herschel–Bulkley) or
/// `[τy, ln M]` (`k = 2`, Bingham, `n = 1`), from `start`, `τy` kept in
/// `[0, tau_max_pa]` and `n` inside the table.
fn yield_lm(
    d: &YieldData,
    start: [f64; 3],
    k: usize,
    max_iterations: usize,
) -> Result<YieldFit, DuctHbError> {
    let tau_max = d.tau_max_pa();
    let clamp = |p: [f64; 3]| {
        [
            p[0].clamp(0.0, tau_max),
            p[1],
            if k == 3 {
                p[2].clamp(duct_hb::TABLE_N_MIN, duct_hb::TABLE_N_MAX)
            } else {
                1.0
            },
        ]
    };
    let mut p = clamp(start);
    // Slopes, sum of squares and normal equations at p, always kept for the
    // current iterate; the trial steps are judged with these slopes held
    // (iteratively reweighted least squares).
    let mut slopes = vec![0.0; d.x.len()];
    let mut trial_slopes = vec![0.0; d.x.len()];
    let (mut a, mut g) = ([[0.0; 3]; 3], [0.0; 3]);
    let (_, mut ssr) = d.pass(p, k, None, &mut slopes, &mut a, &mut g)?;
    let (mut trial_a, mut trial_g) = ([[0.0; 3]; 3], [0.0; 3]);
    let mut lambda = 1e-3;
    let mut converged = false;
    for _ in 0..max_iterations {
        let mut accepted = false;
        for _ in 0..12 {
            let mut b = a;
            for (i, row) in b.iter_mut().enumerate().take(k) {
                row[i] += lambda * a[i][i].max(1e-300);
            }
            let Some(mut step) = solve_small(b, [-g[0], -g[1], -g[2]], k) else {
                lambda *= 10.0;
                continue;
            };
            // Active set: a parameter on its bound whose step points out of
            // the box is held there and the rest solved without it (a
            // clipped step alone only creeps along the bound).
            let held: [bool; 3] = std::array::from_fn(|i| {
                i < k
                    && ((i == 0 && p[0] <= 0.0 && step[0] < 0.0)
                        || (i == 0 && p[0] >= tau_max && step[0] > 0.0)
                        || (i == 2 && p[2] <= duct_hb::TABLE_N_MIN && step[2] < 0.0)
                        || (i == 2 && p[2] >= duct_hb::TABLE_N_MAX && step[2] > 0.0))
            });
            if held.iter().any(|&h| h) {
                let mut bh = b;
                let mut rhs = [-g[0], -g[1], -g[2]];
                for i in (0..3).filter(|&i| held[i]) {
                    bh[i] = [0.0; 3];
                    for row in &mut bh {
                        row[i] = 0.0;
                    }
                    bh[i][i] = 1.0;
                    rhs[i] = 0.0;
                }
                match solve_small(bh, rhs, k) {
                    Some(s) => step = s,
                    None => {
                        lambda *= 10.0;
                        continue;
                    }
                }
            }
            let trial = clamp([p[0] + step[0], p[1] + step[1], p[2] + step[2]]);
            let (ssr_new, ssr_fresh) = d.pass(
                trial,
                k,
                Some(&slopes),
                &mut trial_slopes,
                &mut trial_a,
                &mut trial_g,
            )?;
            if ssr_new <= ssr {
                let moved = (0..k)
                    .map(|i| (trial[i] - p[i]).abs() / p[i].abs().max(1e-3))
                    .fold(0.0, f64::max);
                let rel = (ssr - ssr_new) / ssr.max(1e-300);
                p = trial;
                ssr = ssr_fresh;
                a = trial_a;
                g = trial_g;
                std::mem::swap(&mut slopes, &mut trial_slopes);
                lambda = (lambda * 0.1).max(1e-12);
                accepted = true;
                // Parameters to 1e-7 relative, or the sum to 1e-9: far
                // inside any standard error, and the end of the quadratic
                // phase (held slopes make the last steps linear).
                converged = moved < 1e-7 || rel < 1e-9;
                break;
            }
            lambda *= 10.0;
        }
        if !accepted {
            // No step lowers the sum: at the (constrained) minimum to rounding.
            converged = true;
        }
        if converged {
            break;
        }
    }
    let inverse = invert_small(a, k).unwrap_or([[f64::INFINITY; 3]; 3]);
    let on_bound = p[0] >= tau_max * (1.0 - 1e-6)
        || (k == 3 && (p[2] <= duct_hb::TABLE_N_MIN + 1e-9 || p[2] >= duct_hb::TABLE_N_MAX - 1e-9));
    Ok(YieldFit {
        p,
        ssr,
        inverse,
        converged,
        on_bound,
    })
}

/// The best of several starts; an error of the table (a point out of its
/// range) counts as no fit.
fn best_yield_fit(
    d: &YieldData,
    starts: &[[f64; 3]],
    k: usize,
    max_iterations: usize,
) -> Option<YieldFit> {
    starts
        .iter()
        .filter_map(|s| yield_lm(d, *s, k, max_iterations).ok())
        .filter(|f| f.converged && f.ssr.is_finite())
        .min_by(|a, b| a.ssr.total_cmp(&b.ssr))
}

/// Fit one interval with Newtonian and power law only (no yield-stress
/// table): [`fit_with_yield`] without one, flagged
/// [`FitFlag::YieldStressNotTested`].
pub fn fit(
    channel: &Channel,
    points: &[Point],
    table: &FluxTable,
    opts: &FitOptions,
) -> Result<Fit, FitError> {
    fit_with_yield(channel, points, table, None, opts)
}

/// Fit one interval: Newtonian and power law from `table`, Bingham and
/// Herschel–Bulkley too when `hb` (the channel's yield-stress table) is
/// given; the model chosen by the nested tests of the module docs.
pub fn fit_with_yield(
    channel: &Channel,
    points: &[Point],
    table: &FluxTable,
    hb: Option<&HbFluxTable>,
    opts: &FitOptions,
) -> Result<Fit, FitError> {
    let alpha = channel.alpha();
    if let Some(t) = hb.filter(|t| (t.alpha() - alpha).abs() > 1e-9) {
        return Err(FitError::Geometry(format!(
            "yield-stress table is for α = {}, channel has α = {alpha}",
            t.alpha()
        )));
    }
    if !(channel.height_m > 0.0 && channel.width_m > 0.0 && channel.length_m > 0.0) {
        return Err(FitError::Geometry(
            "height, width and length must be positive".into(),
        ));
    }
    if (alpha - table.alpha()).abs() > 1e-9 {
        return Err(FitError::Geometry(format!(
            "table is for α = {}, channel has α = {alpha}",
            table.alpha()
        )));
    }
    let mut flags = Vec::new();
    let h = channel.h();
    // Gradients, and end losses with two channels.
    let mut grads = Vec::with_capacity(points.len());
    let mut ends = Vec::new();
    let two = channel
        .second_length_m
        .filter(|l2| *l2 > 0.0 && (*l2 - channel.length_m).abs() > 1e-9);
    let mut end_unresolved = false;
    // Per point, whether its G is the difference of the two drops (else the
    // first drop over its length).
    let mut by_difference = vec![false; points.len()];
    for (i, p) in points.iter().enumerate() {
        let g = match (two, p.dp2_pa) {
            (Some(l2), Some(dp2)) => {
                let g = (p.dp_pa - dp2) / (channel.length_m - l2);
                if g > 0.0 {
                    ends.push(p.dp_pa - g * channel.length_m);
                    by_difference[i] = true;
                    g
                } else {
                    end_unresolved = true;
                    p.dp_pa / channel.length_m
                }
            }
            _ => p.dp_pa / channel.length_m,
        };
        if !(g > 0.0 && g.is_finite() && p.flow_m3_s > 0.0 && p.flow_m3_s.is_finite()) {
            return Err(FitError::BadPoint { index: i });
        }
        grads.push(g);
    }
    if end_unresolved {
        flags.push(FitFlag::EndLossUnresolved);
    }
    // With the end losses separated point by point, fit them as the entrance
    // loss they are, `c Q²`, across the interval; then take each point's
    // gradient from the total drop over both channels less the fitted end
    // losses. The point-by-point difference alone amplifies the gauges'
    // noise about threefold; this uses both channels' full drops.
    let mut end_fit: Option<(f64, f64, f64)> = None;
    if let (Some(l2), false, true) = (
        two,
        end_unresolved,
        ends.len() == points.len() && points.len() >= 2,
    ) {
        let q2: Vec<f64> = points.iter().map(|p| p.flow_m3_s * p.flow_m3_s).collect();
        let sq4: f64 = q2.iter().map(|x| x * x).sum();
        let c = ends.iter().zip(&q2).map(|(e, x)| e * x).sum::<f64>() / sq4;
        let dof = (points.len() - 1).max(1) as f64;
        let s2 = ends
            .iter()
            .zip(&q2)
            .map(|(e, x)| (e - c * x).powi(2))
            .sum::<f64>()
            / dof;
        let c_std = (s2 / sq4).sqrt();
        let q2_mean = q2.iter().sum::<f64>() / q2.len() as f64;
        end_fit = Some((c, c_std, q2_mean));
        for (i, p) in points.iter().enumerate() {
            if let Some(dp2) = p.dp2_pa {
                let g = (p.dp_pa + dp2 - 2.0 * c * q2[i]) / (channel.length_m + l2);
                if !(g > 0.0 && g.is_finite()) {
                    return Err(FitError::BadPoint { index: i });
                }
                grads[i] = g;
            }
        }
    }
    if points.len() < 3 {
        // Two parameters and a residual scatter need at least three points.
        return Err(FitError::TooFewPoints {
            need: 3,
            got: points.len(),
        });
    }
    // Each point's variance of ln G from its drops (by the path its G took
    // above) and of ln Q; none unless every point has standard errors.
    let g_paths: Vec<GradientPath> = points
        .iter()
        .zip(&by_difference)
        .map(|(p, &by_difference)| match (two, p.dp2_pa, end_fit) {
            (Some(l2), Some(_), Some(_)) => GradientPath::BothLessEnds {
                length_m: channel.length_m + l2,
            },
            (Some(l2), Some(_), None) if by_difference => GradientPath::Difference {
                length_m: channel.length_m - l2,
            },
            _ => GradientPath::FirstDrop,
        })
        .collect();
    let var_ln: Option<Vec<(f64, f64)>> = points
        .iter()
        .zip(&grads)
        .zip(&g_paths)
        .map(|((p, g), path)| {
            let e = p.sems?;
            let (v1, v2, cov) = (e.dp_pa.powi(2), e.dp2_pa.powi(2), e.dp_dp2_cov_pa2);
            let var_drop = match *path {
                GradientPath::BothLessEnds { length_m } => {
                    (v1 + v2 + 2.0 * cov) / (g * length_m).powi(2)
                }
                GradientPath::Difference { length_m } => {
                    (v1 + v2 - 2.0 * cov) / (g * length_m).powi(2)
                }
                GradientPath::FirstDrop => v1 / p.dp_pa.powi(2),
            };
            let var_flow = (e.flow_m3_s / p.flow_m3_s).powi(2);
            (var_drop.is_finite() && var_drop >= 0.0 && var_flow.is_finite())
                .then_some((var_drop, var_flow))
        })
        .collect();
    let floor2 = opts.model_accuracy_ln_g.powi(2).max(1e-12);
    // The same paths as first derivatives, for propagating the points'
    // errors through the yield-stress fits (see `ErrorPaths`).
    let error_paths = (hb.is_some() && var_ln.is_some()).then(|| {
        let l1 = channel.length_m;
        let end = end_fit.zip(two).map(|((c, _, _), l2)| {
            let sq4: f64 = points.iter().map(|p| p.flow_m3_s.powi(4)).sum();
            // The ends' scatter about `c Q²` against what their drops'
            // errors allow (Birge's ratio): an entrance loss that is not
            // `c Q²`, or drops noisier than stated, widens `c`'s share.
            // A point whose end has no stated error (zero standard errors
            // are valid input) says nothing about it and is left out.
            let (chi2, counted) = points
                .iter()
                .zip(&ends)
                .filter_map(|(p, e)| {
                    let s = p.sems.unwrap_or_default();
                    let var_e = (l2 * l2 * s.dp_pa.powi(2) + l1 * l1 * s.dp2_pa.powi(2)
                        - 2.0 * l1 * l2 * s.dp_dp2_cov_pa2)
                        / (l1 - l2).powi(2);
                    let x = (e - c * p.flow_m3_s.powi(2)).powi(2) / var_e;
                    (var_e > 0.0 && x.is_finite()).then_some(x)
                })
                .fold((0.0, 0usize), |(sum, n), x| (sum + x, n + 1));
            let birge = if counted >= 2 {
                (chi2 / (counted - 1) as f64).max(1.0).sqrt()
            } else {
                1.0
            };
            points
                .iter()
                .zip(&grads)
                .map(|(p, g)| {
                    let q2 = p.flow_m3_s * p.flow_m3_s;
                    [
                        -birge * l2 * q2 / ((l1 - l2) * sq4),
                        birge * l1 * q2 / ((l1 - l2) * sq4),
                        -2.0 * q2 / (g * (l1 + l2)),
                    ]
                })
                .collect()
        });
        let dy_dd = points
            .iter()
            .zip(&grads)
            .zip(&g_paths)
            .map(|((p, g), path)| match *path {
                GradientPath::BothLessEnds { length_m } => [1.0 / (g * length_m); 2],
                GradientPath::Difference { length_m } => {
                    let d = 1.0 / (g * length_m);
                    [d, -d]
                }
                GradientPath::FirstDrop => [1.0 / p.dp_pa, 0.0],
            })
            .collect();
        let var = points
            .iter()
            .map(|p| {
                let e = p.sems.unwrap_or_default();
                [
                    e.dp_pa.powi(2),
                    e.dp2_pa.powi(2),
                    e.dp_dp2_cov_pa2,
                    (e.flow_m3_s / p.flow_m3_s).powi(2),
                ]
            })
            .collect();
        ErrorPaths { dy_dd, end, var }
    });
    // Weights `1/u(ln G)`, the flow's share through `∂ ln G/∂ ln Q = n`
    // (n = 1 until a first fit gives it), each at least the duct law's own
    // accuracy; scaled to a mean `w²` of 1, so the sums of squares stay in
    // units of ln G and the scatter is still estimated from the residuals.
    let weights_at = |n: f64| -> Vec<f64> {
        match &var_ln {
            None => vec![1.0; points.len()],
            Some(v) => {
                let w: Vec<f64> = v
                    .iter()
                    .map(|(vd, vq)| 1.0 / (vd + n * n * vq + floor2).sqrt())
                    .collect();
                let scale = (w.iter().map(|w| w * w).sum::<f64>() / w.len() as f64).sqrt();
                w.iter().map(|w| w / scale).collect()
            }
        }
    };
    let mut d = Data {
        x: points
            .iter()
            .map(|p| (p.flow_m3_s / h.powi(3)).ln())
            .collect(),
        y: grads.iter().map(|g| g.ln()).collect(),
        w: weights_at(1.0),
    };
    let mut idx: Vec<usize> = (0..points.len()).collect();
    let range = {
        let (lo, hi) = idx.iter().fold((f64::MAX, f64::MIN), |(lo, hi), &i| {
            (lo.min(d.x[i]), hi.max(d.x[i]))
        });
        hi - lo
    };
    let identifiable = range >= opts.min_log_flow_range;
    let (mut n_fit, mut m_fit, mut ssr, mut iterations, mut converged) = if identifiable {
        levenberg_marquardt(&d, &idx, table, 0.7, opts.max_iterations)?
    } else {
        (1.0, 0.0, 0.0, 0, true)
    };
    // The flow's share of the weights with the fitted n, and the fit again.
    if identifiable && var_ln.is_some() {
        d.w = weights_at(n_fit);
        (n_fit, m_fit, ssr, iterations, converged) =
            levenberg_marquardt(&d, &idx, table, n_fit, opts.max_iterations)?;
    }
    // Robust pass: drop gross outliers of the first fit, then refit.
    let mut outliers = Vec::new();
    if identifiable && idx.len() >= 5 {
        let lf = table.flux(n_fit)?.ln();
        let res: Vec<f64> = idx
            .iter()
            .map(|&i| d.w[i] * (d.y[i] - m_fit - n_fit * (d.x[i] - lf)))
            .collect();
        let mut abs: Vec<f64> = res.iter().map(|r| r.abs()).collect();
        abs.sort_by(f64::total_cmp);
        let scale = 1.4826 * abs[abs.len() / 2];
        let mut worst: Vec<(usize, f64)> = idx
            .iter()
            .zip(&res)
            .map(|(&i, r)| (i, r.abs()))
            .filter(|(_, a)| *a > 4.0 * scale && scale > 0.0)
            .collect();
        worst.sort_by(|a, b| b.1.total_cmp(&a.1));
        worst.truncate(points.len() / 5);
        if !worst.is_empty() {
            outliers = worst.iter().map(|w| w.0).collect();
            outliers.sort_unstable();
            idx.retain(|i| !outliers.contains(i));
            flags.push(FitFlag::OutliersRejected);
            (n_fit, m_fit, ssr, iterations, converged) =
                levenberg_marquardt(&d, &idx, table, n_fit, opts.max_iterations)?;
        }
    }
    if !converged {
        return Err(FitError::NotConverged { iterations });
    }
    // An optimum on the clamp means the data want an n the duct model is
    // not verified for.
    if identifiable && (n_fit <= duct::N_MIN + 1e-9 || n_fit >= duct::N_MAX - 1e-9) {
        return Err(FitError::Duct(DuctError::OutOfRange {
            what: "n",
            value: n_fit,
            min: duct::N_MIN,
            max: duct::N_MAX,
        }));
    }
    let nu = idx.len();
    // Newtonian: closed form.
    let lf1 = table.flux(1.0)?.ln();
    let sw2: f64 = idx.iter().map(|&i| d.w[i] * d.w[i]).sum();
    let m_newt = idx
        .iter()
        .map(|&i| d.w[i] * d.w[i] * (d.y[i] - (d.x[i] - lf1)))
        .sum::<f64>()
        / sw2;
    let ssr_newt: f64 = idx
        .iter()
        .map(|&i| (d.w[i] * (d.y[i] - m_newt - (d.x[i] - lf1))).powi(2))
        .sum();
    let dof = (nu - 2) as f64;
    // ln G of every point with the end loss at `c_alt` instead of the fitted
    // one (two channels): the refits that propagate the end loss's
    // uncertainty, which moves every gradient together and so cannot show
    // in the scatter.
    let ys_at = |c_alt: f64, l2: f64| -> Vec<f64> {
        points
            .iter()
            .zip(&grads)
            .map(|(p, g)| match p.dp2_pa {
                Some(dp2) => ((p.dp_pa + dp2 - 2.0 * c_alt * p.flow_m3_s.powi(2))
                    / (channel.length_m + l2))
                    .max(1e-300)
                    .ln(),
                None => g.ln(),
            })
            .collect()
    };
    let end_spread = end_fit.zip(two).map(|((c, c_std, _), l2)| (c, c_std, l2));
    // The nested F-test of `small` (more residual) against `big` (one
    // parameter more, `dof_big` degrees of freedom left). The scatter it
    // measures against is at least the duct law's own accuracy
    // (`model_accuracy_ln_g`): a richer model that only fits better than
    // the law is known is not resolved by the data (and exact synthetic
    // data do not "prefer" a model on rounding).
    let nested_p = |ssr_small: f64, ssr_big: f64, dof_big: f64| {
        let s2 = (ssr_big / dof_big.max(1.0)).max(floor2);
        f1_p_value(((ssr_small - ssr_big) / s2).max(0.0), dof_big.max(1.0))
    };
    // Power law: covariance s² (JᵀJ)⁻¹ at the solution, plus the end loss.
    let (mut var_n, mut var_m, mut p_power_law) = (0.0, 0.0, None);
    if identifiable {
        let s2 = ssr / dof.max(1.0);
        let lf = table.flux(n_fit)?.ln();
        let dlf = table.dln_flux_dn(n_fit)?;
        let (mut a11, mut a12, mut a22) = (0.0, 0.0, 0.0);
        for &i in &idx {
            let w = d.w[i];
            let jn = w * (d.x[i] - lf - n_fit * dlf);
            a11 += jn * jn;
            a12 += jn * w;
            a22 += w * w;
        }
        let det = a11 * a22 - a12 * a12;
        var_n = s2 * a22 / det;
        var_m = s2 * a11 / det;
        if let Some((c, c_std, l2)) = end_spread {
            let refit = |c_alt: f64| -> Result<(f64, f64), FitError> {
                let dd = Data {
                    x: d.x.clone(),
                    y: ys_at(c_alt, l2),
                    w: d.w.clone(),
                };
                let (n1, m1, _, _, _) =
                    levenberg_marquardt(&dd, &idx, table, n_fit, opts.max_iterations)?;
                Ok((n1, m1))
            };
            let (np, mp) = refit(c + c_std)?;
            let (nm, mm) = refit(c - c_std)?;
            var_n += (0.5 * (np - nm)).powi(2);
            var_m += (0.5 * (mp - mm)).powi(2);
        }
        p_power_law = Some(if ssr > 0.0 {
            nested_p(ssr_newt, ssr, dof)
        } else {
            0.0
        });
    } else {
        flags.push(FitFlag::FlowRangeTooNarrow);
    }
    // Bingham and Herschel–Bulkley, with the yield-stress table.
    let ln_h = h.ln();
    fn yield_data<'t>(
        d: &Data,
        idx: &[usize],
        y: &[f64],
        h: f64,
        t: &'t HbFluxTable,
    ) -> YieldData<'t> {
        let x: Vec<f64> = idx.iter().map(|&i| d.x[i]).collect();
        let y: Vec<f64> = idx.iter().map(|&i| y[i]).collect();
        let w: Vec<f64> = idx.iter().map(|&i| d.w[i]).collect();
        YieldData::new(x, y, w, h, t)
    }
    let (mut bingham, mut herschel) = (None::<YieldFit>, None::<YieldFit>);
    match hb {
        None => flags.push(FitFlag::YieldStressNotTested),
        Some(t) if identifiable && nu >= 3 => {
            let yd = yield_data(&d, &idx, &d.y, h, t);
            let it = opts.max_iterations;
            // Starts: Bingham from Newtonian (τy = 0); Herschel–Bulkley
            // from whichever of the
            // power law and the Bingham fit is closer (one run: the two
            // nested optima bracket the valley between τy and n).
            bingham = best_yield_fit(&yd, &[[0.0, m_newt + ln_h, 1.0]], 2, it);
            if nu >= 4 {
                let n0 = n_fit.clamp(duct_hb::TABLE_N_MIN, duct_hb::TABLE_N_MAX);
                let from_power_law = [0.0, m_fit + ln_h, n0];
                let start = match bingham {
                    Some(b) if b.ssr < ssr => b.p,
                    _ => from_power_law,
                };
                herschel = best_yield_fit(&yd, &[start], 3, it);
            }
            if bingham.is_none() || (nu >= 4 && herschel.is_none()) {
                // A table error at a start inside its range: the fit could
                // not be evaluated there.
                flags.push(FitFlag::YieldStressOutOfRange);
            }
        }
        Some(_) => {}
    }
    let level = opts.model_test_level;
    let ylevel = opts.yield_test_level;
    let p_bingham = bingham.map(|b| nested_p(ssr_newt, b.ssr, (nu - 2) as f64));
    let p_hb_vs_pl = herschel.map(|f| nested_p(ssr, f.ssr, (nu - 3) as f64));
    let p_hb_vs_b = herschel
        .zip(bingham)
        .map(|(f, b)| nested_p(b.ssr, f.ssr, (nu - 3) as f64));
    let power_law_beats_newtonian = p_power_law.is_some_and(|p| p < level);
    // With a yield stress, a free n is held to the yield level too: n and
    // τy trade off along the flow curve, and at 5 % an n ≠ 1 was claimed
    // for a Bingham fluid in a quarter of the simulated runs.
    let hb_n_resolved = p_hb_vs_b.is_some_and(|p| p < ylevel);
    let hb_claim = herschel.is_some_and(|f| !f.on_bound)
        && p_hb_vs_pl.is_some_and(|p| p < ylevel)
        && (bingham.is_none() || hb_n_resolved);
    let bingham_claim = bingham.is_some_and(|b| {
        !b.on_bound && (!power_law_beats_newtonian || b.ssr < ssr) && !hb_n_resolved
    }) && p_bingham.is_some_and(|p| p < ylevel);
    let model = if hb_claim {
        Model::HerschelBulkley
    } else if bingham_claim {
        Model::Bingham
    } else if power_law_beats_newtonian {
        Model::PowerLaw
    } else {
        Model::Newtonian
    };
    // A yield-stress fit held at the table's cap (or n limit) that still
    // fits better than what is reported: the data point to a yield stress
    // the table cannot answer for. Say so instead of extrapolating.
    let chosen_ssr = match model {
        Model::Newtonian => ssr_newt,
        Model::PowerLaw => ssr,
        Model::Bingham => bingham.map_or(ssr_newt, |b| b.ssr),
        Model::HerschelBulkley => herschel.map_or(ssr, |f| f.ssr),
    };
    let capped = |f: Option<YieldFit>, p: Option<f64>| {
        f.is_some_and(|f| f.on_bound && f.ssr < chosen_ssr) && p.is_some_and(|p| p < ylevel)
    };
    if capped(bingham, p_bingham) || capped(herschel, p_hb_vs_pl) {
        flags.push(FitFlag::YieldStressOutOfRange);
    }
    // The chosen model's values: n, u(n), ln(M/h), u(ln M), τy, u(τy), s, dof,
    // and the 95 % coverage factors of [τy, ln M, n] (None: Student's at dof).
    struct Chosen {
        n: Option<f64>,
        n_std: Option<f64>,
        m_ln: f64,
        m_ln_std: f64,
        tau: f64,
        tau_std: Option<f64>,
        s: f64,
        dof: f64,
        factor: Option<[f64; 3]>,
    }
    let newtonian = || {
        let s2n = if nu > 1 {
            ssr_newt / ((nu - 1) as f64)
        } else {
            0.0
        };
        Chosen {
            n: identifiable.then_some(1.0),
            n_std: identifiable.then(|| var_n.sqrt()),
            m_ln: m_newt,
            m_ln_std: (s2n / sw2).sqrt(),
            tau: 0.0,
            tau_std: None,
            s: s2n.sqrt(),
            dof,
            factor: None,
        }
    };
    let chosen = match (model, bingham, herschel) {
        (Model::PowerLaw, _, _) => Chosen {
            n: Some(n_fit),
            n_std: Some(var_n.sqrt()),
            m_ln: m_fit,
            m_ln_std: var_m.sqrt(),
            tau: 0.0,
            tau_std: None,
            s: (ssr / dof.max(1.0)).sqrt(),
            dof,
            factor: None,
        },
        (Model::Bingham, Some(f), _) | (Model::HerschelBulkley, _, Some(f)) => {
            let k = if model == Model::Bingham { 2 } else { 3 };
            let dof_k = (nu - k) as f64;
            let t95_k = student_t_quantile(0.975, dof_k.max(1.0));
            let z95 = normal_quantile(0.975);
            let s2 = f.ssr / dof_k.max(1.0);
            let mut var: [f64; 3] = [0, 1, 2].map(|i| s2 * f.inverse[i][i]);
            // With the points' own errors: what they give through the whole
            // estimate, end-loss fit included (see `ErrorPaths`), a
            // known-errors variance with the normal coverage factor.
            let prop = error_paths.as_ref().zip(hb).and_then(|(paths, t)| {
                let yd = yield_data(&d, &idx, &d.y, h, t);
                yd.propagated_variances(f.p, k, &f.inverse, &idx, paths)
                    .ok()
                    .filter(|v| v.iter().take(k).all(|x| x.is_finite() && *x >= 0.0))
            });
            let mut factor = [t95_k; 3];
            match prop {
                // The classic interval stays as the floor that catches a
                // misfit or errors stated too small: whichever interval is
                // wider is reported, with its σ and factor. (The end loss's
                // spread is not added to that floor: its quadrature sum is
                // what overstated M's share and understated τy's; the ends'
                // own misfit widens `c` inside the propagation instead.)
                Some(prop) => {
                    for i in 0..k {
                        if z95 * z95 * prop[i] >= t95_k * t95_k * var[i] {
                            var[i] = prop[i];
                            factor[i] = z95;
                        }
                    }
                }
                // Without them (or where they do not propagate): the larger
                // of the classic and the sandwich variance (the sandwich
                // allows for noise that differs between the points), plus
                // the end loss's spread, with Student's factor.
                None => {
                    if let Some(t) = hb {
                        let yd = yield_data(&d, &idx, &d.y, h, t);
                        if let Ok(hc3) = yd.hc3_variances(f.p, k, &f.inverse) {
                            for i in 0..k {
                                var[i] = var[i].max(hc3[i]);
                            }
                        }
                    }
                    if let (Some((c, c_std, l2)), Some(t)) = (end_spread, hb) {
                        let refit = |c_alt: f64| {
                            let yd = yield_data(&d, &idx, &ys_at(c_alt, l2), h, t);
                            yield_lm(&yd, f.p, k, opts.max_iterations).map(|g| g.p)
                        };
                        if let (Ok(hi), Ok(lo)) = (refit(c + c_std), refit(c - c_std)) {
                            for i in 0..k {
                                var[i] += (0.5 * (hi[i] - lo[i])).powi(2);
                            }
                        }
                    }
                }
            }
            let n_std = if k == 3 {
                Some(var[2].sqrt())
            } else {
                // Bingham: how far from 1 the Herschel–Bulkley fit lets n go.
                herschel
                    .map(|g| (g.ssr / ((nu - 3) as f64).max(1.0) * g.inverse[2][2]).sqrt())
                    .or(identifiable.then(|| var_n.sqrt()))
            };
            Chosen {
                n: Some(f.p[2]),
                n_std,
                m_ln: f.p[1] - ln_h,
                m_ln_std: var[1].sqrt(),
                tau: f.p[0],
                tau_std: Some(var[0].sqrt()),
                s: s2.sqrt(),
                dof: dof_k,
                factor: Some(factor),
            }
        }
        _ => newtonian(),
    };
    let t95 = student_t_quantile(0.975, chosen.dof.max(1.0));
    let [k_tau, k_m, k_n] = chosen.factor.unwrap_or([t95; 3]);
    let m_ln = chosen.m_ln;
    let m_ln_std = chosen.m_ln_std;
    // M = h e^m.
    let m_val = h * m_ln.exp();
    let m_std = m_val * m_ln_std;
    let n_eff = chosen.n.unwrap_or(1.0);
    let rate = opts.reference_shear_rate_1_s;
    let apparent = chosen.tau / rate + m_val * rate.powf(n_eff - 1.0);
    let tested = hb.is_some() && identifiable;
    let yield_stress_pa = tested.then_some(chosen.tau);
    let yield_stress_ci95 = chosen
        .tau_std
        .map(|sd| (chosen.tau - k_tau * sd, chosen.tau + k_tau * sd));
    let yield_stress_p_value = p_hb_vs_pl.or(p_bingham);
    // End loss per channel at the interval's mean Q², with its standard error.
    let end_loss_pa = end_fit.map(|(c, c_std, q2)| (c * q2, c_std * q2));
    // Kozicki's generalised Reynolds number from the mean velocity (the
    // yield stress left out: it only lowers the Reynolds number).
    let reynolds_max = opts.density_kg_m3.map(|rho| {
        let area = channel.height_m * channel.width_m;
        let dh = channel.hydraulic_diameter_m();
        let (a, b) = kozicki_ab(alpha);
        idx.iter()
            .map(|&i| {
                let v = points[i].flow_m3_s / area;
                rho * v.powf(2.0 - n_eff) * dh.powf(n_eff)
                    / (m_val * 8f64.powf(n_eff - 1.0) * ((a + b * n_eff) / n_eff).powf(n_eff))
            })
            .fold(0.0, f64::max)
    });
    if reynolds_max.is_some_and(|re| re > opts.laminar_reynolds_max) {
        flags.push(FitFlag::Turbulent);
    }
    flags.sort();
    flags.dedup();
    let free_n = matches!(model, Model::PowerLaw | Model::HerschelBulkley);
    Ok(Fit {
        model,
        n: chosen.n,
        n_std: chosen.n_std,
        n_ci95: chosen
            .n_std
            .filter(|_| free_n)
            .map(|sd| (n_eff - k_n * sd, n_eff + k_n * sd)),
        yield_stress_pa,
        yield_stress_std_pa: chosen.tau_std,
        yield_stress_ci95,
        consistency_m_pa_sn: m_val,
        consistency_m_std: m_std,
        m_ci95: (
            h * (m_ln - k_m * m_ln_std).exp(),
            h * (m_ln + k_m * m_ln_std).exp(),
        ),
        apparent_viscosity_pa_s: apparent,
        reference_shear_rate_1_s: opts.reference_shear_rate_1_s,
        end_loss_pa,
        residual_std: chosen.s,
        power_law_p_value: p_power_law,
        yield_stress_p_value,
        converged,
        iterations,
        points_used: nu,
        outliers,
        reynolds_max,
        flags,
    })
}

/// Kozicki's `a`, `b` for the rectangle (see [`duct::kozicki_flux`]).
fn kozicki_ab(alpha: f64) -> (f64, f64) {
    let dh = 2.0 / (1.0 + alpha);
    let a_plus_b = dh * dh / (32.0 * alpha * duct::newtonian_flux(alpha));
    let b = duct::kozicki_b(alpha);
    (a_plus_b - b, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fit_flag_is_named_as_serde_names_it() {
        for f in [
            FitFlag::FlowRangeTooNarrow,
            FitFlag::OutliersRejected,
            FitFlag::Turbulent,
            FitFlag::EndLossUnresolved,
            FitFlag::YieldStressNotTested,
            FitFlag::YieldStressOutOfRange,
        ] {
            assert_eq!(serde_json::to_value(f).unwrap(), f.as_str(), "{f:?}");
        }
    }

    fn channel() -> Channel {
        Channel {
            height_m: 0.004,
            width_m: 0.01,
            length_m: 2.0,
            second_length_m: None,
        }
    }

    fn points(ch: &Channel, n: f64, m: f64, flows: &[f64], table: &FluxTable) -> Vec<Point> {
        let h = ch.h();
        flows
            .iter()
            .map(|&q| {
                let g = (m / h) * (q / (h.powi(3) * table.flux(n).unwrap())).powf(n);
                Point {
                    flow_m3_s: q,
                    dp_pa: g * ch.length_m,
                    dp2_pa: None,
                    sems: None,
                }
            })
            .collect()
    }

    #[test]
    fn exact_power_law_points_are_recovered() {
        let ch = channel();
        let table = duct::table(ch.alpha()).unwrap();
        let flows: Vec<f64> = (0..10).map(|i| 1e-6 * 1.3f64.powi(i)).collect();
        let pts = points(&ch, 0.55, 0.8, &flows, &table);
        let f = fit(&ch, &pts, &table, &FitOptions::default()).unwrap();
        assert_eq!(f.model, Model::PowerLaw);
        assert!((f.n.unwrap() - 0.55).abs() < 1e-6, "{f:?}");
        assert!((f.consistency_m_pa_sn / 0.8 - 1.0).abs() < 1e-5);
        // Without a yield-stress table the record says it was not tested.
        assert!(f.converged && f.flags == vec![FitFlag::YieldStressNotTested]);
        assert_eq!(f.yield_stress_pa, None);
        let t0 = std::time::Instant::now();
        for _ in 0..100 {
            std::hint::black_box(fit(&ch, &pts, &table, &FitOptions::default()).unwrap());
        }
        eprintln!("fit of 10 points: {:?}", t0.elapsed() / 100);
    }

    /// Points with standard errors are weighted by them: a point that says
    /// it is 30× noisier moves the fit 30² times less, and the stated
    /// uncertainty follows the points' own errors, not their mean scatter.
    #[test]
    fn points_are_weighted_by_their_standard_errors() {
        let ch = channel();
        let table = duct::table(ch.alpha()).unwrap();
        let flows: Vec<f64> = (0..10).map(|i| 1e-6 * 1.3f64.powi(i)).collect();
        let mut pts = points(&ch, 0.55, 0.8, &flows, &table);
        // Small alternating errors everywhere, a 5 % one at the lowest flow.
        for (i, p) in pts.iter_mut().enumerate() {
            let e = if i == 0 {
                0.05
            } else {
                1e-3 * [1.0, -1.0][i % 2]
            };
            p.dp_pa *= 1.0 + e;
        }
        let unweighted = fit(&ch, &pts, &table, &FitOptions::default()).unwrap();
        for (i, p) in pts.iter_mut().enumerate() {
            p.sems = Some(PointSems {
                flow_m3_s: 1e-4 * p.flow_m3_s,
                dp_pa: p.dp_pa * if i == 0 { 0.03 } else { 1e-3 },
                dp2_pa: 0.0,
                dp_dp2_cov_pa2: 0.0,
            });
        }
        let weighted = fit(&ch, &pts, &table, &FitOptions::default()).unwrap();
        let err = |f: &Fit| (f.n.unwrap() - 0.55).abs();
        assert!(err(&unweighted) > 5e-3, "{unweighted:?}");
        assert!(err(&weighted) < 0.1 * err(&unweighted), "{weighted:?}");
        assert!(weighted.n_std.unwrap() < 0.5 * unweighted.n_std.unwrap());
        assert!(err(&weighted) < 3.0 * weighted.n_std.unwrap());
        // A point without standard errors turns the weighting off.
        pts[3].sems = None;
        assert_eq!(
            fit(&ch, &pts, &table, &FitOptions::default()).unwrap().n,
            unweighted.n
        );
    }

    #[test]
    fn newtonian_data_choose_the_newtonian_model() {
        let ch = channel();
        let table = duct::table(ch.alpha()).unwrap();
        let flows: Vec<f64> = (0..8).map(|i| 1e-6 * 1.3f64.powi(i)).collect();
        let mut pts = points(&ch, 1.0, 0.05, &flows, &table);
        // A little noise, so the power law has nothing significant to add.
        for (i, p) in pts.iter_mut().enumerate() {
            p.dp_pa *= 1.0 + 1e-3 * [0.3, -0.8, 0.5, 0.1, -0.2, 0.9, -0.6, 0.2][i];
        }
        let f = fit(&ch, &pts, &table, &FitOptions::default()).unwrap();
        assert_eq!(f.model, Model::Newtonian, "{f:?}");
        assert_eq!(f.n, Some(1.0));
        assert!((f.consistency_m_pa_sn / 0.05 - 1.0).abs() < 2e-3);
    }

    #[test]
    fn failure_modes_are_flags_or_errors() {
        let ch = channel();
        let table = duct::table(ch.alpha()).unwrap();
        let flows: Vec<f64> = (0..10).map(|i| 1e-6 * 1.3f64.powi(i)).collect();
        let pts = points(&ch, 0.6, 0.5, &flows, &table);
        // Fewer points than parameters.
        assert!(matches!(
            fit(&ch, &pts[..2], &table, &FitOptions::default()),
            Err(FitError::TooFewPoints { need: 3, got: 2 })
        ));
        // A narrow flow range: n withheld.
        let narrow = points(&ch, 0.6, 0.5, &[1e-6, 1.02e-6, 1.04e-6, 1.05e-6], &table);
        let f = fit(&ch, &narrow, &table, &FitOptions::default()).unwrap();
        assert!(f.flags.contains(&FitFlag::FlowRangeTooNarrow) && f.n.is_none());
        // An outlier is rejected and the fit stays right.
        let mut bad = pts.clone();
        bad[4].dp_pa *= 1.5;
        let f = fit(&ch, &bad, &table, &FitOptions::default()).unwrap();
        assert_eq!(f.outliers, vec![4]);
        assert!(f.flags.contains(&FitFlag::OutliersRejected));
        assert!((f.n.unwrap() - 0.6).abs() < 1e-6);
        // Laminar limit.
        let opts = FitOptions {
            density_kg_m3: Some(1000.0),
            laminar_reynolds_max: 1.0,
            ..FitOptions::default()
        };
        assert!(fit(&ch, &pts, &table, &opts)
            .unwrap()
            .flags
            .contains(&FitFlag::Turbulent));
        // n outside the verified range: data as steep as n = 2.6 pin the fit
        // at the edge of the table, and that is an error, not n = 2.
        let h = ch.h();
        let steep: Vec<Point> = flows
            .iter()
            .map(|&q| Point {
                flow_m3_s: q,
                dp_pa: 2.0 * (1.0 / h) * (q / (h.powi(3) * table.flux(2.0).unwrap())).powf(2.6),
                dp2_pa: None,
                sems: None,
            })
            .collect();
        assert!(matches!(
            fit(&ch, &steep, &table, &FitOptions::default()),
            Err(FitError::Duct(DuctError::OutOfRange { what: "n", .. }))
        ));
        assert!(matches!(
            duct::table(0.01),
            Err(DuctError::OutOfRange { what: "alpha", .. })
        ));
        // Levenberg–Marquardt out of iterations: an error, not a half-fitted n.
        let short = FitOptions {
            max_iterations: 1,
            ..FitOptions::default()
        };
        assert!(matches!(
            fit(&ch, &pts, &table, &short),
            Err(FitError::NotConverged { iterations: 1 })
        ));
        // Bad points.
        let mut neg = pts.clone();
        neg[0].flow_m3_s = -1.0;
        assert!(matches!(
            fit(&ch, &neg, &table, &FitOptions::default()),
            Err(FitError::BadPoint { index: 0 })
        ));
        // The table must be for the channel's aspect ratio.
        let other = Channel {
            width_m: 0.008,
            ..ch
        };
        assert!(matches!(
            fit(&other, &pts, &table, &FitOptions::default()),
            Err(FitError::Geometry(_))
        ));
    }

    #[test]
    fn two_channels_separate_the_end_loss() {
        let ch = Channel {
            second_length_m: Some(1.0),
            ..channel()
        };
        let table = duct::table(ch.alpha()).unwrap();
        let flows: Vec<f64> = (0..8).map(|i| 1e-6 * 1.3f64.powi(i)).collect();
        let h = ch.h();
        // An entrance loss k ρ v̄²/2 ∝ Q², 300 Pa at 3 mL/s.
        let c = 300.0 / 3e-6f64.powi(2);
        let pts: Vec<Point> = flows
            .iter()
            .map(|&q| {
                let g = (0.5 / h) * (q / (h.powi(3) * table.flux(0.6).unwrap())).powf(0.6);
                let end = c * q * q;
                Point {
                    flow_m3_s: q,
                    dp_pa: g * 2.0 + end,
                    dp2_pa: Some(g * 1.0 + end),
                    sems: None,
                }
            })
            .collect();
        let f = fit(&ch, &pts, &table, &FitOptions::default()).unwrap();
        assert!((f.n.unwrap() - 0.6).abs() < 1e-6);
        let q2 = flows.iter().map(|q| q * q).sum::<f64>() / flows.len() as f64;
        let (end, _) = f.end_loss_pa.unwrap();
        assert!((end / (c * q2) - 1.0).abs() < 1e-6, "{end}");
        // One channel alone would have been fooled by the end loss.
        let single = Channel {
            second_length_m: None,
            ..ch
        };
        let f1 = fit(&single, &pts, &table, &FitOptions::default()).unwrap();
        assert!((f1.n.unwrap() - 0.6).abs() > 0.01);
    }

    /// A cheap yield-stress table for α = 0.5 (loose node tolerance: the
    /// fit's machinery, not the table's accuracy; ~1 s).
    fn cheap_hb_table() -> &'static HbFluxTable {
        static T: std::sync::OnceLock<HbFluxTable> = std::sync::OnceLock::new();
        T.get_or_init(|| {
            let opts = duct_hb::HbSolverOptions {
                coarse_cells: 4,
                max_coarse_cells: 8,
                retry_max_coarse_cells: 8,
                tolerance: 2e-2,
            };
            HbFluxTable::build_with(0.5, opts).unwrap()
        })
    }

    fn wide() -> Channel {
        Channel {
            height_m: 0.002,
            width_m: 0.004,
            length_m: 4.0,
            second_length_m: None,
        }
    }

    /// Points of `τ = τy + M γ̇ⁿ` at the gradients `grads`, from `hb` itself.
    fn hb_points(ch: &Channel, tau: f64, n: f64, m: f64, grads: &[f64]) -> Vec<Point> {
        let h = ch.h();
        grads
            .iter()
            .map(|&g| {
                let f = cheap_hb_table().flux(n, tau / (g * h)).unwrap();
                Point {
                    flow_m3_s: h.powi(3) * (g * h / m).powf(1.0 / n) * f,
                    dp_pa: g * ch.length_m,
                    dp2_pa: None,
                    sems: None,
                }
            })
            .collect()
    }

    fn sweep_grads() -> Vec<f64> {
        (0..16).map(|i| 15e3 * 1.08f64.powi(i)).collect()
    }

    #[test]
    fn exact_herschel_bulkley_and_bingham_points_are_recovered() {
        let ch = wide();
        let table = duct::table(ch.alpha()).unwrap();
        let hb = cheap_hb_table();
        let opts = FitOptions::default();
        let pts = hb_points(&ch, 5.0, 0.6, 0.3, &sweep_grads());
        let f = fit_with_yield(&ch, &pts, &table, Some(hb), &opts).unwrap();
        assert_eq!(f.model, Model::HerschelBulkley, "{f:?}");
        assert!((f.yield_stress_pa.unwrap() - 5.0).abs() < 1e-5, "{f:?}");
        assert!((f.n.unwrap() - 0.6).abs() < 1e-6);
        assert!((f.consistency_m_pa_sn / 0.3 - 1.0).abs() < 1e-5);
        // Exact points: an interval around the estimate, of next to no width.
        let (lo, hi) = f.yield_stress_ci95.unwrap();
        let tau = f.yield_stress_pa.unwrap();
        assert!(lo <= tau && tau <= hi && hi - lo < 1e-3 && f.yield_stress_std_pa.is_some());
        assert!(f.n_ci95.is_some() && f.flags.is_empty(), "{f:?}");
        let t0 = std::time::Instant::now();
        for _ in 0..100 {
            std::hint::black_box(fit_with_yield(&ch, &pts, &table, Some(hb), &opts).unwrap());
        }
        eprintln!("HB fit of 16 points: {:?}", t0.elapsed() / 100);
        // Bingham: n = 1 is not beaten, so n is not claimed free.
        let pts = hb_points(&ch, 3.0, 1.0, 0.03, &sweep_grads());
        let f = fit_with_yield(&ch, &pts, &table, Some(hb), &opts).unwrap();
        assert_eq!(f.model, Model::Bingham, "{f:?}");
        assert!((f.yield_stress_pa.unwrap() - 3.0).abs() < 1e-5, "{f:?}");
        assert_eq!(f.n, Some(1.0));
        assert!(f.n_ci95.is_none());
        // A power law tested for a yield stress: none found, τy = 0 reported.
        let pts = hb_points(&ch, 0.0, 0.5, 0.5, &sweep_grads());
        let f = fit_with_yield(&ch, &pts, &table, Some(hb), &opts).unwrap();
        assert_eq!(f.model, Model::PowerLaw, "{f:?}");
        assert_eq!(f.yield_stress_pa, Some(0.0));
        assert!(f.yield_stress_ci95.is_none() && f.flags.is_empty());
        // A table for another aspect ratio is refused.
        assert!(matches!(
            fit_with_yield(
                &channel(),
                &pts,
                &duct::table(channel().alpha()).unwrap(),
                Some(hb),
                &opts
            ),
            Err(FitError::Geometry(_))
        ));
    }

    /// The stated `u(τy)` and `u(M)` of a Bingham fit cover the truth when
    /// the points carry exactly known, independent Gaussian errors, on two
    /// channels in series with an end loss (the yield plan's design and
    /// errors on the simulated rig: six openings at 37–48 kPa/m, one at 27,
    /// one at 9, two points each; τy rests on the lowest). The end loss is fitted from the same drops, so
    /// its error is correlated with each gradient's: propagated separately
    /// and added in quadrature, u(τy) came out a fifth short (z RMS 1.2,
    /// the 95 % interval holding about 91 %).
    #[test]
    fn a_bingham_fits_uncertainty_covers_known_errors_through_the_end_loss() {
        let (tau, m) = (3.0, 0.03);
        let ch = yield_plan_channel();
        let table = duct::table(ch.alpha()).unwrap();
        let hb = cheap_hb_table();
        let mut rng = device_sim::rng::Rng::new(7);
        let (mut z_tau, mut z_m) = (Vec::new(), Vec::new());
        let (mut cover_tau, mut cover_m) = (0, 0);
        let runs = 300;
        for _ in 0..runs {
            let pts = bingham_yield_plan_points(&mut rng);
            let f = fit_with_yield(&ch, &pts, &table, Some(hb), &FitOptions::default()).unwrap();
            assert_eq!(f.model, Model::Bingham, "{f:?}");
            let t = f.yield_stress_pa.unwrap();
            z_tau.push((t - tau) / f.yield_stress_std_pa.unwrap());
            z_m.push((f.consistency_m_pa_sn - m) / f.consistency_m_std);
            let (lo, hi) = f.yield_stress_ci95.unwrap();
            cover_tau += usize::from(lo <= tau && tau <= hi);
            cover_m += usize::from(f.m_ci95.0 <= m && m <= f.m_ci95.1);
        }
        let rms = |z: &[f64]| (z.iter().map(|z| z * z).sum::<f64>() / z.len() as f64).sqrt();
        let (r_tau, r_m) = (rms(&z_tau), rms(&z_m));
        eprintln!("z RMS τy {r_tau:.3}, M {r_m:.3}; 95 % intervals hold τy {cover_tau}, M {cover_m} of {runs}");
        // 300 runs: the RMS is known to about ±4 %, a coverage to ±1.3 %.
        assert!((0.88..=1.12).contains(&r_tau), "τy z RMS {r_tau}");
        assert!((0.88..=1.12).contains(&r_m), "M z RMS {r_m}");
        for (what, c) in [("τy", cover_tau), ("M", cover_m)] {
            let rate = c as f64 / runs as f64;
            assert!((0.92..=0.98).contains(&rate), "{what}: {c} of {runs}");
        }
    }

    /// Stated errors of zero (valid input) on one point, or NaN on one,
    /// neither panic nor give an endless or NaN interval: a zero end error
    /// is left out of the ends' Birge ratio, and errors that do not
    /// propagate fall back to the residual-scatter estimate.
    #[test]
    fn zero_or_nan_stated_errors_keep_the_yield_stress_interval_finite() {
        let ch = yield_plan_channel();
        let table = duct::table(ch.alpha()).unwrap();
        let hb = cheap_hb_table();
        let base = bingham_yield_plan_points(&mut device_sim::rng::Rng::new(3));
        let f0 = fit_with_yield(&ch, &base, &table, Some(hb), &FitOptions::default()).unwrap();
        let u0 = f0.yield_stress_std_pa.unwrap();
        for bad in [0.0, f64::NAN] {
            let mut pts = base.clone();
            pts[3].sems = Some(PointSems {
                flow_m3_s: bad,
                dp_pa: bad,
                dp2_pa: bad,
                dp_dp2_cov_pa2: bad,
            });
            let f = fit_with_yield(&ch, &pts, &table, Some(hb), &FitOptions::default()).unwrap();
            let u = f.yield_stress_std_pa.unwrap();
            let (lo, hi) = f.yield_stress_ci95.unwrap();
            assert!(lo.is_finite() && hi.is_finite() && lo < hi, "{bad}: {f:?}");
            // Within a factor of three of the clean fit's: no blow-up.
            assert!(u > u0 / 3.0 && u < 3.0 * u0, "{bad}: u {u} against {u0}");
        }
    }

    /// The two-channel rig of the yield-stress scenes (2 × 4 mm, 4 m and
    /// 2 m in series).
    fn yield_plan_channel() -> Channel {
        Channel {
            second_length_m: Some(2.0),
            ..wide()
        }
    }

    /// One yield-plan interval of a Bingham mud (τy 3 Pa, 0.03 Pa·s) on
    /// [`yield_plan_channel`], with Gaussian errors exactly as stated.
    /// Per opening, as the simulated rig gives them (its standard errors
    /// averaged over 60 seeds): the gradient, and gauges 2, 5 and 7's
    /// standard errors (the line's noise scales with its pressure; gauge 5,
    /// shared, makes the drops anti-correlated); two points each. End loss
    /// per channel about 240 Pa at the largest flow; the flow meter's
    /// standard error 0.05 %.
    fn bingham_yield_plan_points(rng: &mut device_sim::rng::Rng) -> Vec<Point> {
        let ch = yield_plan_channel();
        let hb = cheap_hb_table();
        let (tau, m) = (3.0, 0.03);
        let h = ch.h();
        let (l1, l2) = (ch.length_m, 2.0);
        let design = [
            (47.8e3, 140.0, 50.5, 12.0),
            (47.1e3, 141.0, 54.6, 12.0),
            (46.1e3, 138.0, 55.6, 15.0),
            (44.5e3, 141.0, 54.8, 23.0),
            (41.7e3, 141.0, 64.4, 20.0),
            (36.8e3, 139.0, 72.8, 33.0),
            (27.3e3, 139.0, 90.3, 64.0),
            (9.1e3, 141.0, 126.0, 115.0),
        ];
        let rows: Vec<(f64, [f64; 3])> = design
            .iter()
            .flat_map(|&(g, s2, s5, s7)| [(g, [s2, s5, s7]); 2])
            .collect();
        let flows: Vec<f64> = rows
            .iter()
            .map(|&(g, _)| h.powi(3) * (g * h / m) * hb.flux(1.0, tau / (g * h)).unwrap())
            .collect();
        let q_max = flows.iter().copied().fold(0.0, f64::max);
        let c = 240.0 / (q_max * q_max);
        let sq = 5e-4;
        rows.iter()
            .zip(&flows)
            .map(|(&(g, [s2, s5, s7]), &q)| {
                let (n2, n5, n7) = (rng.normal() * s2, rng.normal() * s5, rng.normal() * s7);
                Point {
                    flow_m3_s: q * (1.0 + sq * rng.normal()),
                    dp_pa: g * l1 + c * q * q + n2 - n5,
                    dp2_pa: Some(g * l2 + c * q * q + n5 - n7),
                    sems: Some(PointSems {
                        flow_m3_s: sq * q,
                        dp_pa: s2.hypot(s5),
                        dp2_pa: s5.hypot(s7),
                        dp_dp2_cov_pa2: -s5 * s5,
                    }),
                }
            })
            .collect()
    }

    #[test]
    fn a_yield_stress_beyond_the_table_is_flagged_not_extrapolated() {
        // τy so large that the low-gradient points sit at Y = 0.3 > 0.6 Y_c
        // (0.21): the sim's own solver makes the points.
        let ch = wide();
        let table = duct::table(ch.alpha()).unwrap();
        let hb = cheap_hb_table();
        let grads = sweep_grads();
        let tau = 0.3 * grads[0] * ch.h();
        let pts: Vec<Point> = grads
            .iter()
            .map(|&g| Point {
                flow_m3_s: device_sim::duct_hb::flow_m3_s(
                    ch.height_m,
                    ch.width_m,
                    g,
                    tau,
                    0.3,
                    0.6,
                ),
                dp_pa: g * ch.length_m,
                dp2_pa: None,
                sems: None,
            })
            .collect();
        let f = fit_with_yield(&ch, &pts, &table, Some(hb), &FitOptions::default()).unwrap();
        assert!(
            !matches!(f.model, Model::Bingham | Model::HerschelBulkley),
            "{f:?}"
        );
        assert!(f.flags.contains(&FitFlag::YieldStressOutOfRange), "{f:?}");
        assert_eq!(f.yield_stress_pa, Some(0.0));
    }
}
