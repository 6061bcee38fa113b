//! Rheology of the Marsh-funnel station: pure functions, SI units, no state.
//!
//! Formulas of DEVICES.md §1: Poiseuille (report eq. 2.1), wall shear stress
//! and apparent wall shear rate, the flow curve `τ_w = K' γ̇_aⁿ'` across the
//! pressure steps, Rabinowitsch–Mooney (`γ̇_w = γ̇_a (3n'+1)/(4n')`, and for a
//! power-law fluid `n = n'`, `K = K' (4n/(3n+1))ⁿ`), Reynolds numbers
//! (Newtonian and Metzner–Reed), the kinetic-energy loss `k ρ v̄²/2`, density
//! (eq. 2.2) from differences across the fill, and GUM first-order propagation
//! of standard uncertainties ([`propagate`]).

use crate::tube_fit::{self, Model, TubeFit};
use std::f64::consts::PI;

/// The measuring tube between gauges 8 and 11.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TubeGeometry {
    /// Inner diameter `d`.
    pub diameter_m: f64,
    /// Length `l`.
    pub length_m: f64,
}

impl TubeGeometry {
    /// Cross-section.
    pub fn area_m2(&self) -> f64 {
        PI * self.diameter_m * self.diameter_m / 4.0
    }

    /// Mean velocity `v̄ = 4Q/(π d²)`.
    pub fn mean_velocity_m_s(&self, flow_m3_s: f64) -> f64 {
        flow_m3_s / self.area_m2()
    }

    /// Poiseuille viscosity `η = π d⁴ Δp / (128 Q l)` (eq. 2.1).
    pub fn poiseuille_viscosity_pa_s(&self, flow_m3_s: f64, dp_pa: f64) -> f64 {
        PI * self.diameter_m.powi(4) * dp_pa / (128.0 * flow_m3_s * self.length_m)
    }

    /// Poiseuille flow of a Newtonian fluid `Q = π d⁴ Δp / (128 η l)`.
    pub fn poiseuille_flow_m3_s(&self, viscosity_pa_s: f64, dp_pa: f64) -> f64 {
        PI * self.diameter_m.powi(4) * dp_pa / (128.0 * viscosity_pa_s * self.length_m)
    }

    /// Wall shear stress `τ_w = Δp d / (4 l)`.
    pub fn wall_shear_stress_pa(&self, dp_pa: f64) -> f64 {
        dp_pa * self.diameter_m / (4.0 * self.length_m)
    }

    /// Apparent (Newtonian) wall shear rate `γ̇_a = 32 Q / (π d³)`.
    pub fn apparent_shear_rate_1_s(&self, flow_m3_s: f64) -> f64 {
        32.0 * flow_m3_s / (PI * self.diameter_m.powi(3))
    }

    /// Kinetic-energy (entrance/exit) loss `k ρ v̄² / 2`.
    pub fn kinetic_energy_pa(&self, k: f64, density_kg_m3: f64, flow_m3_s: f64) -> f64 {
        let v = self.mean_velocity_m_s(flow_m3_s);
        k * density_kg_m3 * v * v / 2.0
    }

    /// Newtonian Reynolds number `ρ v̄ d / η`.
    pub fn reynolds(&self, density_kg_m3: f64, flow_m3_s: f64, viscosity_pa_s: f64) -> f64 {
        density_kg_m3 * self.mean_velocity_m_s(flow_m3_s).abs() * self.diameter_m / viscosity_pa_s
    }

    /// Metzner–Reed Reynolds number `ρ v̄^(2−n) dⁿ / (K' 8^(n−1))`.
    pub fn reynolds_metzner_reed(
        &self,
        density_kg_m3: f64,
        flow_m3_s: f64,
        n: f64,
        k_prime: f64,
    ) -> f64 {
        let v = self.mean_velocity_m_s(flow_m3_s).abs();
        density_kg_m3 * v.powf(2.0 - n) * self.diameter_m.powf(n) / (k_prime * 8f64.powf(n - 1.0))
    }
}

/// Power-law consistency `K = K' (4n/(3n+1))ⁿ` from the flow-curve intercept.
pub fn consistency_from_k_prime(k_prime: f64, n: f64) -> f64 {
    k_prime * (4.0 * n / (3.0 * n + 1.0)).powf(n)
}

/// Whether the flow may not be laminar. A Reynolds number built from the
/// measured (apparent) viscosity above `laminar_max` is the first sign; but in
/// turbulent flow the apparent viscosity grows with the flow, so that number
/// stays below about 2000 however fast the flow — turbulence then shows as a
/// flow curve that thickens (`n' > 1`), which drilling muds never do, at a
/// Reynolds number above a quarter of the limit.
pub fn turbulence_suspected(
    reynolds_max: f64,
    n_prime: Option<(f64, f64)>,
    laminar_max: f64,
) -> bool {
    let thickening = n_prime.is_some_and(|(n, n_std)| n > 1.0 + (3.0 * n_std).max(0.1));
    reynolds_max > laminar_max || (thickening && reynolds_max > 0.25 * laminar_max)
}

/// A straight-line fit `y = a + b x`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LineFit {
    /// Intercept `a`.
    pub intercept: f64,
    /// Slope `b`.
    pub slope: f64,
    /// Weighted sum of squared residuals.
    pub chi2: f64,
    /// Degrees of freedom (points − 2).
    pub dof: usize,
}

/// Weighted least squares line; `None` with fewer than two distinct `x`.
pub fn fit_line(x: &[f64], y: &[f64], w: &[f64]) -> Option<LineFit> {
    let sw: f64 = w.iter().sum();
    if x.len() < 2 || x.len() != y.len() || x.len() != w.len() || sw.is_nan() || sw <= 0.0 {
        return None;
    }
    let xm = x.iter().zip(w).map(|(a, b)| a * b).sum::<f64>() / sw;
    let ym = y.iter().zip(w).map(|(a, b)| a * b).sum::<f64>() / sw;
    let mut sxx = 0.0;
    let mut sxy = 0.0;
    for i in 0..x.len() {
        sxx += w[i] * (x[i] - xm).powi(2);
        sxy += w[i] * (x[i] - xm) * (y[i] - ym);
    }
    if sxx.is_nan() || sxx <= 1e-300 {
        return None;
    }
    let slope = sxy / sxx;
    let intercept = ym - slope * xm;
    let chi2 = (0..x.len())
        .map(|i| w[i] * (y[i] - intercept - slope * x[i]).powi(2))
        .sum();
    Some(LineFit {
        intercept,
        slope,
        chi2,
        dof: x.len() - 2,
    })
}

/// First-order (GUM) propagation of independent standard uncertainties `u`
/// through `f`, by central differences of ±u. Returns the outputs at `x` and
/// their standard uncertainties; `None` when `f` fails at `x`.
/// An output that fails at a perturbed point gets an infinite uncertainty.
pub fn propagate(
    f: impl Fn(&[f64]) -> Option<Vec<f64>>,
    x: &[f64],
    u: &[f64],
) -> Option<(Vec<f64>, Vec<f64>)> {
    let y0 = f(x)?;
    let mut var = vec![0.0; y0.len()];
    let mut xp = x.to_vec();
    for j in 0..x.len() {
        if u[j] == 0.0 {
            continue;
        }
        xp[j] = x[j] + u[j];
        let hi = f(&xp);
        xp[j] = x[j] - u[j];
        let lo = f(&xp);
        xp[j] = x[j];
        match (hi, lo) {
            (Some(hi), Some(lo)) => {
                for k in 0..y0.len() {
                    let d = 0.5 * (hi[k] - lo[k]);
                    var[k] += if d.is_finite() { d * d } else { f64::INFINITY };
                }
            }
            _ => var.iter_mut().for_each(|v| *v = f64::INFINITY),
        }
    }
    Some((y0, var.into_iter().map(f64::sqrt).collect()))
}

/// One pressure step, means over its steady window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepMeans {
    /// Mean flow (meter 9), zero-corrected.
    pub flow_m3_s: f64,
    /// Standard error of the mean flow (type A).
    pub flow_sem_m3_s: f64,
    /// Mean `Δp = p8 − p11`, zero-corrected.
    pub dp_pa: f64,
    /// Standard error of the mean Δp (type A).
    pub dp_sem_pa: f64,
}

/// What the flow-curve analysis needs besides the steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlowCurveSetup {
    /// Tube.
    pub tube: TubeGeometry,
    /// Density for the kinetic-energy correction and Reynolds numbers.
    pub density_kg_m3: f64,
    /// Standard uncertainty of the density.
    pub density_std_kg_m3: f64,
    /// Kinetic-energy coefficient `k`, and its standard uncertainty.
    pub entrance_loss_k: f64,
    /// Standard uncertainty of `k`.
    pub entrance_loss_k_std: f64,
    /// Relative standard uncertainty of the tube constant.
    pub tube_constant_rel_std: f64,
    /// Relative gain uncertainty of Δp (type B, common to all steps).
    pub dp_gain_rel_std: f64,
    /// Standard uncertainty of the Δp zero (common to all steps).
    pub dp_zero_std_pa: f64,
    /// Relative gain uncertainty of the flow meter (type B).
    pub flow_gain_rel_std: f64,
    /// Standard uncertainty of the flow zero.
    pub flow_zero_std_m3_s: f64,
    /// Shear rate of the reported apparent viscosity.
    pub reference_shear_rate_1_s: f64,
    /// Largest standard uncertainty of `n` that still counts as resolved.
    pub max_n_std: f64,
    /// Lower bound of the yield stress: the largest wall stress at which the
    /// fluid was seen not to flow (0 when none was).
    pub yield_floor_pa: f64,
    /// Whether the steps' standard errors are known (the station's are);
    /// without them the fit's residual scatter stands in for the noise.
    pub noise_known: bool,
}

/// Per-step derived values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepDerived {
    /// Kinetic-energy correction subtracted from Δp.
    pub kinetic_energy_pa: f64,
    /// Poiseuille viscosity of the step (apparent viscosity at its shear rate).
    pub viscosity_pa_s: f64,
    /// Its standard uncertainty.
    pub viscosity_std_pa_s: f64,
    /// Wall shear stress (after the kinetic-energy correction).
    pub wall_shear_stress_pa: f64,
    /// Apparent wall shear rate.
    pub apparent_shear_rate_1_s: f64,
    /// Rabinowitsch–Mooney true wall shear rate, when `n'` is known.
    pub true_shear_rate_1_s: Option<f64>,
    /// Newtonian Reynolds number with the step's own viscosity.
    pub reynolds: f64,
}

/// Result of the flow-curve analysis.
#[derive(Debug, Clone, PartialEq)]
pub struct FlowCurve {
    /// Per step, in input order.
    pub steps: Vec<StepDerived>,
    /// Reported viscosity: the chosen model's apparent viscosity at
    /// `viscosity_shear_rate_1_s`.
    pub viscosity_pa_s: f64,
    /// Its standard uncertainty.
    pub viscosity_std_pa_s: f64,
    /// The shear rate `viscosity_pa_s` belongs to: the reference rate when
    /// the measured range holds it (or the model is Newtonian), else the
    /// nearest end of the measured range; with no model, the steps'
    /// weighted mean Poiseuille viscosity at their mean apparent rate.
    pub viscosity_shear_rate_1_s: f64,
    /// The model the steps support; `None` when they cannot tell `n`.
    pub model: Option<Model>,
    /// The fit behind `model` (every candidate and the chosen one).
    pub fit: Option<TubeFit>,
    /// Yield stress `τy` of the model (0 for models without one).
    pub yield_stress_pa: Option<f64>,
    /// Its standard uncertainty (when `τy` is a free parameter).
    pub yield_stress_std_pa: Option<f64>,
    /// Its 95 % interval.
    pub yield_stress_ci95: Option<(f64, f64)>,
    /// `n` of the model (1 for Newtonian and Bingham).
    pub flow_behaviour_n: Option<f64>,
    /// Its standard uncertainty (when `n` is a free parameter).
    pub flow_behaviour_n_std: Option<f64>,
    /// Its 95 % interval.
    pub flow_behaviour_n_ci95: Option<(f64, f64)>,
    /// `K` of the model (viscosity for Newtonian, plastic viscosity for Bingham).
    pub consistency_k_pa_sn: Option<f64>,
    /// Standard uncertainty of `K`.
    pub consistency_k_std_pa_sn: Option<f64>,
    /// Its 95 % interval.
    pub consistency_k_ci95: Option<(f64, f64)>,
    /// `K'` of `τ_w = K' γ̇_aⁿ'` through the steps, when resolved.
    pub consistency_k_prime_pa_sn: Option<f64>,
    /// Metzner–Reed Reynolds number of the fastest step, when resolved.
    pub reynolds_metzner_reed_max: Option<f64>,
    /// `χ²/dof` of the chosen model's fit (with one or more degrees of freedom).
    pub fit_chi2_per_dof: Option<f64>,
    /// The chosen model does not fit its steps within their noise; its
    /// uncertainties include the misfit.
    pub model_misfit: bool,
    /// True when `n` could not be told apart (too few or too close steps).
    pub n_unresolved: bool,
    /// The fitted slope `n'` and its standard uncertainty whenever two or more
    /// steps exist, resolved or not (for diagnostics such as turbulence).
    pub n_prime_estimate: Option<(f64, f64)>,
    /// True wall shear rates the steps spanned under the model (smallest, largest).
    pub shear_rate_range_1_s: Option<(f64, f64)>,
    /// The end-loss coefficient subtracted and how it was found.
    pub end_loss: EndLossUsed,
}

const OUT_N: usize = 0;
const OUT_K: usize = 1;
const OUT_MEAN_VISC: usize = 2;
/// First of the per-step viscosities.
const OUT_STEPS: usize = 3;

/// Evaluate the flow curve at perturbable inputs. `x` layout:
/// `[Q_1..Q_m, Δp_1..Δp_m, q_zero, dp_zero, q_gain, dp_gain, k, tube_const, ρ]`.
fn curve_outputs(
    x: &[f64],
    m: usize,
    setup: &FlowCurveSetup,
    fit_w: &[f64],
    mean_w: &[f64],
    per_step: bool,
) -> Option<Vec<f64>> {
    let p = &x[2 * m..];
    let mut ln_g = Vec::with_capacity(m);
    let mut ln_t = Vec::with_capacity(m);
    let mut visc = Vec::with_capacity(m);
    for i in 0..m {
        let t = step_terms(x[i], x[m + i], p, setup)?;
        visc.push(t.visc);
        ln_g.push(t.ln_g);
        ln_t.push(t.ln_t);
    }
    let sw: f64 = mean_w.iter().sum();
    let mean_visc = visc.iter().zip(mean_w).map(|(v, w)| v * w).sum::<f64>() / sw;
    let mut out = vec![f64::NAN; OUT_STEPS];
    out[OUT_MEAN_VISC] = mean_visc;
    if let Some(fit) = fit_line(&ln_g, &ln_t, fit_w) {
        set_line_outputs(&mut out, fit.slope, fit.intercept);
    }
    if per_step {
        out.extend(visc);
    }
    Some(out)
}

/// What one step contributes to [`curve_outputs`].
#[derive(Debug, Clone, Copy)]
struct StepTerms {
    visc: f64,
    ln_g: f64,
    ln_t: f64,
}

/// Step `(flow, dp)`'s terms under the common inputs `p` (`q_zero, dp_zero,
/// q_gain, dp_gain, k, tube_const, ρ`); `None` when it has no positive flow
/// and viscous Δp.
fn step_terms(flow: f64, dp: f64, p: &[f64], setup: &FlowCurveSetup) -> Option<StepTerms> {
    let (q_zero, dp_zero, q_gain, dp_gain, k, tube_const, rho) =
        (p[0], p[1], p[2], p[3], p[4], p[5], p[6]);
    let tube = setup.tube;
    let q = (flow + q_zero) * q_gain;
    let dp = (dp + dp_zero) * dp_gain - tube.kinetic_energy_pa(k, rho, q);
    if !(q > 0.0 && dp > 0.0) {
        return None;
    }
    Some(StepTerms {
        visc: tube_const * tube.poiseuille_viscosity_pa_s(q, dp),
        ln_g: tube.apparent_shear_rate_1_s(q).ln(),
        // The tube constant scales the stress/rate ratio; put it on the stress.
        ln_t: (tube_const * tube.wall_shear_stress_pa(dp)).ln(),
    })
}

/// `n` and `K` from the power-law line's slope and intercept.
fn set_line_outputs(out: &mut [f64], slope: f64, intercept: f64) {
    let n = slope;
    if n > 0.0 {
        let k_prime = intercept.exp();
        out[OUT_N] = n;
        out[OUT_K] = consistency_from_k_prime(k_prime, n);
    }
}

/// Weighted sums of the steps' terms, about fixed centres (so that one
/// step's change is an exact update, and the line is well conditioned).
#[derive(Debug, Clone, Copy)]
struct CurveSums {
    /// Σ mean weights, Σ w·visc.
    mean_w: f64,
    mean_wv: f64,
    /// Σ fit weights, and Σ w·u, w·v, w·u², w·u·v with u = ln_g − cx,
    /// v = ln_t − cy.
    w: f64,
    wu: f64,
    wv: f64,
    wuu: f64,
    wuv: f64,
}

impl CurveSums {
    fn add(&mut self, t: &StepTerms, fit_w: f64, mean_w: f64, c: (f64, f64), sign: f64) {
        let (u, v) = (t.ln_g - c.0, t.ln_t - c.1);
        self.mean_w += sign * mean_w;
        self.mean_wv += sign * mean_w * t.visc;
        self.w += sign * fit_w;
        self.wu += sign * fit_w * u;
        self.wv += sign * fit_w * v;
        self.wuu += sign * fit_w * u * u;
        self.wuv += sign * fit_w * u * v;
    }

    /// The aggregate outputs (`OUT_N`, `OUT_K`, `OUT_MEAN_VISC`), as
    /// [`curve_outputs`] computes them from the steps, for `m` steps.
    fn outputs(&self, m: usize, c: (f64, f64)) -> [f64; OUT_STEPS] {
        let mut out = [f64::NAN; OUT_STEPS];
        out[OUT_MEAN_VISC] = self.mean_wv / self.mean_w;
        // fit_line's conditions: two points, positive weights, a spread.
        if m >= 2 && !self.w.is_nan() && self.w > 0.0 {
            let (um, vm) = (self.wu / self.w, self.wv / self.w);
            let sxx = self.wuu - self.w * um * um;
            let sxy = self.wuv - self.w * um * vm;
            if !(sxx.is_nan() || sxx <= 1e-300) {
                let slope = sxy / sxx;
                let intercept = (vm + c.1) - slope * (um + c.0);
                set_line_outputs(&mut out, slope, intercept);
            }
        }
        out
    }
}

/// [`propagate`] of [`curve_outputs`] in time linear in the steps: the
/// common inputs by evaluating the whole curve, each step's own flow and Δp
/// by updating the weighted sums with that step alone (a step's inputs
/// change its own viscosity and the aggregates, nothing else). The generic
/// propagation evaluates the whole curve for each of `2m` inputs: O(m²),
/// which made `rheod analyze poiseuille` of 30 000 rows take a minute.
fn propagate_curve(
    x: &[f64],
    u: &[f64],
    m: usize,
    setup: &FlowCurveSetup,
    fit_w: &[f64],
    mean_w: &[f64],
) -> Option<(Vec<f64>, Vec<f64>)> {
    let y0 = curve_outputs(x, m, setup, fit_w, mean_w, true)?;
    let mut var = vec![0.0; y0.len()];
    let add = |var: &mut [f64], k: usize, hi: f64, lo: f64| {
        let d = 0.5 * (hi - lo);
        var[k] += if d.is_finite() { d * d } else { f64::INFINITY };
    };
    // The common inputs: every step moves.
    let mut xp = x.to_vec();
    for j in 2 * m..x.len() {
        if u[j] == 0.0 {
            continue;
        }
        xp[j] = x[j] + u[j];
        let hi = curve_outputs(&xp, m, setup, fit_w, mean_w, true);
        xp[j] = x[j] - u[j];
        let lo = curve_outputs(&xp, m, setup, fit_w, mean_w, true);
        xp[j] = x[j];
        match (hi, lo) {
            (Some(hi), Some(lo)) => {
                for k in 0..y0.len() {
                    add(&mut var, k, hi[k], lo[k]);
                }
            }
            _ => var.iter_mut().for_each(|v| *v = f64::INFINITY),
        }
    }
    // Each step's own inputs: one step moves.
    let p = &x[2 * m..];
    let terms: Vec<StepTerms> = (0..m)
        .map(|i| step_terms(x[i], x[m + i], p, setup))
        .collect::<Option<_>>()?;
    let sw: f64 = fit_w.iter().sum();
    let centre = (
        terms
            .iter()
            .zip(fit_w)
            .map(|(t, w)| w * t.ln_g)
            .sum::<f64>()
            / sw,
        terms
            .iter()
            .zip(fit_w)
            .map(|(t, w)| w * t.ln_t)
            .sum::<f64>()
            / sw,
    );
    let mut sums = CurveSums {
        mean_w: 0.0,
        mean_wv: 0.0,
        w: 0.0,
        wu: 0.0,
        wv: 0.0,
        wuu: 0.0,
        wuv: 0.0,
    };
    for ((t, &fw), &mw) in terms.iter().zip(fit_w).zip(mean_w) {
        sums.add(t, fw, mw, centre, 1.0);
    }
    for i in 0..m {
        for j in [i, m + i] {
            if u[j] == 0.0 {
                continue;
            }
            let moved = |dx: f64| {
                let (flow, dp) = if j == i {
                    (x[i] + dx, x[m + i])
                } else {
                    (x[i], x[m + i] + dx)
                };
                let t = step_terms(flow, dp, p, setup)?;
                let mut s = sums;
                s.add(&terms[i], fit_w[i], mean_w[i], centre, -1.0);
                s.add(&t, fit_w[i], mean_w[i], centre, 1.0);
                Some((s.outputs(m, centre), t.visc))
            };
            match (moved(u[j]), moved(-u[j])) {
                (Some((hi, v_hi)), Some((lo, v_lo))) => {
                    for k in 0..OUT_STEPS {
                        add(&mut var, k, hi[k], lo[k]);
                    }
                    add(&mut var, OUT_STEPS + i, v_hi, v_lo);
                }
                _ => var.iter_mut().for_each(|v| *v = f64::INFINITY),
            }
        }
    }
    Some((y0, var.into_iter().map(f64::sqrt).collect()))
}

/// The flow curve of a cycle's steps, with standard uncertainties.
/// `None` when no step has positive flow and viscous Δp.
pub fn flow_curve(steps: &[StepMeans], setup: &FlowCurveSetup) -> Option<FlowCurve> {
    let m = steps.len();
    if m == 0 {
        return None;
    }
    let tube = setup.tube;
    let mut x: Vec<f64> = steps.iter().map(|s| s.flow_m3_s).collect();
    x.extend(steps.iter().map(|s| s.dp_pa));
    x.extend([
        0.0,
        0.0,
        1.0,
        1.0,
        setup.entrance_loss_k,
        1.0,
        setup.density_kg_m3,
    ]);
    let mut u: Vec<f64> = steps.iter().map(|s| s.flow_sem_m3_s).collect();
    u.extend(steps.iter().map(|s| s.dp_sem_pa));
    u.extend([
        setup.flow_zero_std_m3_s,
        setup.dp_zero_std_pa,
        setup.flow_gain_rel_std,
        setup.dp_gain_rel_std,
        setup.entrance_loss_k_std,
        setup.tube_constant_rel_std,
        setup.density_std_kg_m3,
    ]);
    // Weights from the type-A noise of each step (fixed during propagation).
    let rel_var: Vec<(f64, f64)> = steps
        .iter()
        .map(|s| {
            let rq = (s.flow_sem_m3_s / s.flow_m3_s).powi(2);
            let rp = (s.dp_sem_pa / s.dp_pa).powi(2);
            (rq.max(1e-16), rp.max(1e-16))
        })
        .collect();
    let fit_w: Vec<f64> = rel_var.iter().map(|(rq, rp)| 1.0 / (rq + rp)).collect();
    let mean_w = fit_w.clone();
    let (y, uy) = propagate_curve(&x, &u, m, setup, &fit_w, &mean_w)?;
    // The power-law line through the steps: `n'`, `K'` for the
    // Metzner–Reed number and the turbulence check.
    let n_prime = y[OUT_N];
    let n_std = uy[OUT_N];
    let line_ok = m >= 2 && n_prime.is_finite() && n_std.is_finite();
    let line_resolved = line_ok && n_std <= setup.max_n_std;
    let k_prime =
        line_resolved.then(|| y[OUT_K] / (4.0 * n_prime / (3.0 * n_prime + 1.0)).powf(n_prime));
    let q_max = steps.iter().map(|s| s.flow_m3_s).fold(0.0, f64::max);
    // The model: fit, choice, uncertainties.
    let tf = tube_fit::fit(steps, setup);
    let model = tf.as_ref().and_then(|t| t.model);
    let chosen = tf.as_ref().filter(|t| t.model.is_some());
    let mut derived = Vec::with_capacity(m);
    for (i, s) in steps.iter().enumerate() {
        let ke = tube.kinetic_energy_pa(setup.entrance_loss_k, setup.density_kg_m3, s.flow_m3_s);
        let visc = y[OUT_STEPS + i];
        let gamma_a = tube.apparent_shear_rate_1_s(s.flow_m3_s);
        derived.push(StepDerived {
            kinetic_energy_pa: ke,
            viscosity_pa_s: visc,
            viscosity_std_pa_s: uy[OUT_STEPS + i],
            wall_shear_stress_pa: tube.wall_shear_stress_pa(s.dp_pa - ke),
            apparent_shear_rate_1_s: gamma_a,
            true_shear_rate_1_s: chosen.map(|t| t.wall_shear_rates_1_s[i]),
            reynolds: tube.reynolds(setup.density_kg_m3, s.flow_m3_s, visc),
        });
    }
    let range = chosen.map(|t| t.shear_rate_range_1_s());
    let reference = setup.reference_shear_rate_1_s;
    let (viscosity_pa_s, viscosity_std_pa_s, viscosity_shear_rate_1_s) = match (chosen, range) {
        (Some(t), Some((lo, hi))) => {
            // A viscosity is given where it was measured: at the reference
            // rate when the steps span it (a Newtonian fluid spans all).
            let rate = if model == Some(Model::Newtonian) {
                reference
            } else {
                reference.clamp(lo, hi)
            };
            let (v, u) = t.viscosity_at(rate);
            (v, u, rate)
        }
        _ => {
            // No model: the steps' own mean viscosity at their mean
            // apparent shear rate (geometric, with the same weights).
            let sw: f64 = fit_w.iter().sum();
            let ln_rate = derived
                .iter()
                .zip(&fit_w)
                .map(|(d, w)| w * d.apparent_shear_rate_1_s.ln())
                .sum::<f64>()
                / sw;
            (y[OUT_MEAN_VISC], uy[OUT_MEAN_VISC], ln_rate.exp())
        }
    };
    let floor = setup.yield_floor_pa.max(0.0);
    Some(FlowCurve {
        steps: derived,
        viscosity_pa_s,
        viscosity_std_pa_s,
        viscosity_shear_rate_1_s,
        model,
        yield_stress_pa: chosen.map(|t| t.fit.yield_stress_pa()),
        yield_stress_std_pa: chosen.and_then(|t| t.yield_stress_std_pa()),
        yield_stress_ci95: chosen.and_then(|t| t.yield_stress_ci95(floor)),
        flow_behaviour_n: chosen.map(|t| t.fit.flow_behaviour_n()),
        flow_behaviour_n_std: chosen.and_then(|t| t.flow_behaviour_n_std()),
        flow_behaviour_n_ci95: chosen.and_then(|t| t.flow_behaviour_n_ci95()),
        consistency_k_pa_sn: chosen.map(|t| t.fit.consistency_k_pa_sn()),
        consistency_k_std_pa_sn: chosen
            .and_then(|t| t.ln_k_std())
            .zip(chosen)
            .map(|(s, t)| s * t.fit.consistency_k_pa_sn()),
        consistency_k_ci95: chosen.and_then(|t| t.consistency_k_ci95()),
        consistency_k_prime_pa_sn: k_prime,
        reynolds_metzner_reed_max: k_prime
            .map(|kp| tube.reynolds_metzner_reed(setup.density_kg_m3, q_max, n_prime, kp)),
        fit_chi2_per_dof: chosen
            .filter(|t| t.fit.dof > 0 && setup.noise_known)
            .map(|t| t.fit.chi2 / t.fit.dof as f64),
        model_misfit: chosen.is_some_and(|t| t.misfit),
        n_unresolved: model.is_none(),
        n_prime_estimate: line_ok.then_some((n_prime, n_std)),
        shear_rate_range_1_s: range,
        fit: tf,
        end_loss: EndLossUsed {
            k: setup.entrance_loss_k,
            k_std: setup.entrance_loss_k_std,
            alpha: None,
            alpha_n: None,
            iterations: 0,
        },
    })
}

/// How the station's end-loss coefficient `k` of `k ρ v̄²/2` (the total:
/// exit kinetic energy plus the developing entrance) is found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EndLoss {
    /// `k = α(n′) + k_entrance`: the exit kinetic-energy coefficient of the
    /// developed power-law profile at the measured flow curve's slope, plus
    /// the rig's entrance coefficient (nominal or calibrated).
    Developed {
        /// The entrance coefficient `k_entrance`.
        k_entrance: f64,
        /// Its standard uncertainty.
        k_entrance_std: f64,
    },
    /// A fixed total `k` (the `entrance_loss_k` override).
    Total {
        /// The total coefficient.
        k: f64,
        /// Its standard uncertainty.
        k_std: f64,
    },
}

/// The end-loss coefficient a flow curve was evaluated with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EndLossUsed {
    /// Total `k` subtracted as `k ρ v̄²/2`.
    pub k: f64,
    /// Its standard uncertainty (the entrance coefficient's and, through
    /// `n′`, α's, added in quadrature).
    pub k_std: f64,
    /// α of the exit kinetic energy, when `k` was built from the flow curve.
    pub alpha: Option<f64>,
    /// The `n` α was evaluated at (the slope `n′` of the measured flow curve).
    pub alpha_n: Option<f64>,
    /// Evaluations of the flow curve it took `α` to settle (0: fixed `k`).
    pub iterations: usize,
}

/// Kinetic-energy coefficient of the developed laminar profile of a
/// power-law fluid in a round tube, `α = 3(3n+1)²/((2n+1)(5n+3))` (the
/// energy flux `∫ρu³dA/2` over `ρ v̄³A/2` of the profile
/// `u/v̄ = (3n+1)/(n+1) (1 − (r/R)^((n+1)/n))`; 2 at n = 1 as in Bird,
/// Stewart & Lightfoot, Transport Phenomena, §7.5; the power-law form as
/// in Chhabra & Richardson, Non-Newtonian Flow and Applied Rheology, ch. 3,
/// and DEVICES.md §1). Defined for every `n > 0`; a test integrates the
/// profile.
pub fn kinetic_energy_alpha(n: f64) -> f64 {
    3.0 * (3.0 * n + 1.0).powi(2) / ((2.0 * n + 1.0) * (5.0 * n + 3.0))
}

/// Range of `n′` α is evaluated at: a slope outside it is noise or
/// turbulence, not a profile.
const ALPHA_N_RANGE: (f64, f64) = (0.1, 1.5);
/// Evaluations of the flow curve at most while α settles.
const ALPHA_ITERATIONS_MAX: usize = 8;
/// α has settled when it moves less than this between evaluations.
const ALPHA_TOL: f64 = 1e-5;

/// The standard uncertainty of the developing entrance's viscous loss, in
/// wall stresses: the part a Newtonian calibration cannot remove from a
/// mud's (a fifth of Chen's Newtonian 2.4 τ_w); see
/// [`flow_curve_with_end_loss`].
pub const ENTRANCE_VISCOUS_STD: f64 = 0.5;

/// [`flow_curve`] with the end-loss coefficient `end`. For
/// [`EndLoss::Developed`] α depends on the flow curve's slope `n′` (the
/// slope `d ln τ_w / d ln γ̇_a` of the steps, i.e. of the measured curve
/// whatever the model: for a power law it is `n`, for a yield-stress mud the
/// flatter local slope that goes with its blunter profile; 1 with one step),
/// and `n′` on the corrected Δp, so the two are iterated to a fixed point,
/// starting from the Newtonian α = 2. The σ of `k` adds that of
/// `k_entrance` and α's through σ(n′) in quadrature (first order; the
/// slope's own dependence on the steps is neglected there).
pub fn flow_curve_with_end_loss(
    steps: &[StepMeans],
    setup: &FlowCurveSetup,
    end: EndLoss,
) -> Option<FlowCurve> {
    let (k_e, k_e_std) = match end {
        EndLoss::Total { k, k_std } => {
            let mut s = *setup;
            s.entrance_loss_k = k;
            s.entrance_loss_k_std = k_std;
            return flow_curve(steps, &s);
        }
        EndLoss::Developed {
            k_entrance,
            k_entrance_std,
        } => (k_entrance, k_entrance_std),
    };
    let mut s = *setup;
    let (mut n, mut n_std) = (1.0, 0.0);
    let mut iterations = 0;
    loop {
        let alpha = kinetic_energy_alpha(n);
        // dα/dn by central difference (α is smooth in n).
        let slope = (kinetic_energy_alpha(n + 1e-4) - kinetic_energy_alpha(n - 1e-4)) / 2e-4;
        s.entrance_loss_k = alpha + k_e;
        s.entrance_loss_k_std = (k_e_std.powi(2) + (slope * n_std).powi(2)).sqrt();
        // The developing entrance also has a viscous part, linear in the
        // wall stress at low Re (Chen 1973's 38/Re is 2.4 τ_w for a
        // Newtonian fluid; Boger 1982 for power-law and viscoplastic ones).
        // A water calibration folds the Newtonian one into d_eff; a mud's
        // departs from it with its profile, differently at each step, which
        // no constant k follows. Each step's Δp carries a standard
        // uncertainty of ENTRANCE_VISCOUS_STD wall stresses for it: a model
        // uncertainty (a scaling with 2 − α(n′) was tried: it under-covered
        // a Bingham mud and over-covered the heaviest).
        let viscous = ENTRANCE_VISCOUS_STD;
        let inflated: Vec<StepMeans> = steps
            .iter()
            .map(|st| StepMeans {
                dp_sem_pa: st
                    .dp_sem_pa
                    .hypot(viscous * s.tube.wall_shear_stress_pa(st.dp_pa.abs())),
                ..*st
            })
            .collect();
        let mut curve = flow_curve(&inflated, &s)?;
        iterations += 1;
        let (n_next, n_next_std) = curve
            .n_prime_estimate
            .filter(|(n, u)| n.is_finite() && u.is_finite())
            .map_or((1.0, 0.0), |(n, u)| {
                (n.clamp(ALPHA_N_RANGE.0, ALPHA_N_RANGE.1), u)
            });
        let settled = (kinetic_energy_alpha(n_next) - alpha).abs() < ALPHA_TOL
            && (n_next_std - n_std).abs() < 1e-3 * n_std.max(1e-3);
        if settled || iterations >= ALPHA_ITERATIONS_MAX {
            curve.end_loss = EndLossUsed {
                k: s.entrance_loss_k,
                k_std: s.entrance_loss_k_std,
                alpha: Some(alpha),
                alpha_n: Some(n),
                iterations,
            };
            return Some(curve);
        }
        (n, n_std) = (n_next, n_next_std);
    }
}

/// Inputs of the density (eq. 2.2), as differences across the fill.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DensityInputs {
    /// Strain gauge 19 mean before the fill, and its standard error.
    pub mass_start_kg: (f64, f64),
    /// Strain gauge 19 mean after the fill, and its standard error.
    pub mass_end_kg: (f64, f64),
    /// Level transmitter 14 mean before the fill, and its standard error.
    pub level_start_m: (f64, f64),
    /// Level transmitter 14 mean after the fill, and its standard error.
    pub level_end_m: (f64, f64),
    /// Tank cross-section.
    pub tank_area_m2: f64,
    /// Relative standard uncertainty of the area.
    pub tank_area_rel_std: f64,
    /// Relative gain uncertainty of the strain gauge.
    pub mass_gain_rel_std: f64,
    /// Relative gain uncertainty of the level transmitter.
    pub level_gain_rel_std: f64,
}

/// Density from the mass and level differences, and its standard uncertainty;
/// also the level volume. `None` when the level did not rise.
pub fn density(d: &DensityInputs) -> Option<(f64, f64, f64)> {
    let x = [
        d.mass_start_kg.0,
        d.mass_end_kg.0,
        d.level_start_m.0,
        d.level_end_m.0,
        1.0,
        1.0,
        1.0,
    ];
    let u = [
        d.mass_start_kg.1,
        d.mass_end_kg.1,
        d.level_start_m.1,
        d.level_end_m.1,
        d.mass_gain_rel_std,
        d.level_gain_rel_std,
        d.tank_area_rel_std,
    ];
    let area = d.tank_area_m2;
    let f = |x: &[f64]| {
        let volume = x[5] * (x[3] - x[2]) * area * x[6];
        let mass = x[4] * (x[1] - x[0]);
        (volume > 0.0).then(|| vec![mass / volume, volume])
    };
    let (y, uy) = propagate(f, &x, &u)?;
    Some((y[0], uy[0], y[1]))
}

#[cfg(test)]
mod tests {
    use super::*;

    const TUBE: TubeGeometry = TubeGeometry {
        diameter_m: 0.004,
        length_m: 2.0,
    };

    fn setup() -> FlowCurveSetup {
        FlowCurveSetup {
            tube: TUBE,
            density_kg_m3: 1000.0,
            density_std_kg_m3: 0.0,
            entrance_loss_k: 0.0,
            entrance_loss_k_std: 0.0,
            tube_constant_rel_std: 0.0,
            dp_gain_rel_std: 0.0,
            dp_zero_std_pa: 0.0,
            flow_gain_rel_std: 0.0,
            flow_zero_std_m3_s: 0.0,
            reference_shear_rate_1_s: 511.0,
            max_n_std: 0.05,
            yield_floor_pa: 0.0,
            noise_known: true,
        }
    }

    /// α(n) is the energy flux of the power-law profile: integrate
    /// `u³` over the section numerically.
    #[test]
    fn alpha_is_the_kinetic_energy_flux_of_the_profile() {
        for n in [0.2f64, 0.4, 0.6, 0.8, 1.0, 1.3] {
            let m = 200_000;
            let e = (n + 1.0) / n;
            let shape = |r: f64| (3.0 * n + 1.0) / (n + 1.0) * (1.0 - r.powf(e));
            // ∫ (u/v̄)³ 2r dr over r ∈ [0, 1], midpoint rule.
            let flux: f64 = (0..m)
                .map(|i| {
                    let r = (i as f64 + 0.5) / m as f64;
                    shape(r).powi(3) * 2.0 * r / m as f64
                })
                .sum();
            assert!((kinetic_energy_alpha(n) / flux - 1.0).abs() < 1e-6, "{n}");
        }
        assert!((kinetic_energy_alpha(1.0) - 2.0).abs() < 1e-12);
    }

    /// With the developed end loss, the correction is α(n′) + k_entrance
    /// with α at the curve's slope, and the steps of a power-law fluid made
    /// with that loss give back its n and K; the σ of k_entrance reaches k.
    #[test]
    fn the_developed_end_loss_uses_alpha_of_the_measured_slope() {
        let (n, k, rho, ke): (f64, f64, f64, f64) = (0.6, 0.5, 1000.0, 0.3);
        let mut s = setup();
        s.density_kg_m3 = rho;
        let alpha = kinetic_energy_alpha(n);
        let steps: Vec<StepMeans> = [10.0, 20.0, 40.0, 80.0]
            .iter()
            .map(|&tw| {
                // Power-law tube flow at wall stress tw, then its Δp.
                let g_w = (tw / k).powf(1.0 / n);
                let g_a = g_w * 4.0 * n / (3.0 * n + 1.0);
                let q = g_a * PI * TUBE.diameter_m.powi(3) / 32.0;
                let dp = 4.0 * TUBE.length_m * tw / TUBE.diameter_m
                    + TUBE.kinetic_energy_pa(alpha + ke, rho, q);
                step(q, dp)
            })
            .collect();
        let end = EndLoss::Developed {
            k_entrance: ke,
            k_entrance_std: 0.2,
        };
        let c = flow_curve_with_end_loss(&steps, &s, end).unwrap();
        let used = c.end_loss;
        assert!((used.alpha.unwrap() - alpha).abs() < 1e-4, "{used:?}");
        assert!((used.k - (alpha + ke)).abs() < 1e-4, "{used:?}");
        assert!(used.k_std >= 0.2 && used.iterations >= 2, "{used:?}");
        let (n_fit, _) = c.n_prime_estimate.unwrap();
        assert!((n_fit - n).abs() < 1e-4, "{n_fit}");
        // The Newtonian k (α = 2) would have left a bias in n.
        let fixed = flow_curve_with_end_loss(
            &steps,
            &s,
            EndLoss::Total {
                k: 2.0 + ke,
                k_std: 0.0,
            },
        )
        .unwrap();
        assert!((fixed.n_prime_estimate.unwrap().0 - n).abs() > 1e-4);
    }

    fn step(q: f64, dp: f64) -> StepMeans {
        StepMeans {
            flow_m3_s: q,
            flow_sem_m3_s: q * 1e-4,
            dp_pa: dp,
            dp_sem_pa: dp * 1e-4,
        }
    }

    /// The linear-time propagation of the flow curve gives the generic
    /// central-difference propagation's uncertainties (to rounding), with
    /// every common input uncertain, a kinetic-energy term, one to a dozen
    /// steps, and a step that fails when perturbed (infinite uncertainty).
    #[test]
    fn the_linear_curve_propagation_is_the_generic_one() {
        let mut rng = device_sim::rng::Rng::new(7);
        let mut s = setup();
        s.entrance_loss_k = 1.1;
        s.entrance_loss_k_std = 0.05;
        s.tube_constant_rel_std = 1e-3;
        s.dp_gain_rel_std = 5e-4;
        s.dp_zero_std_pa = 20.0;
        s.flow_gain_rel_std = 2e-3;
        s.flow_zero_std_m3_s = 1e-9;
        s.density_std_kg_m3 = 2.0;
        let mut failed_perturbations = 0;
        for case in 0..60 {
            let m = 1 + case % 12;
            let n = 0.5 + 0.5 * rng.uniform();
            let steps: Vec<StepMeans> = (0..m)
                .map(|i| {
                    let dp = 8e3 * (1.0 + i as f64) * (1.0 + 0.1 * rng.uniform());
                    let q = 1e-6 * (dp / 8e3).powf(1.0 / n) * (1.0 + 1e-3 * rng.normal());
                    let mut st = step(q, dp);
                    st.flow_sem_m3_s = q * 1e-3 * rng.uniform();
                    st.dp_sem_pa = dp * 1e-3 * rng.uniform();
                    if case % 10 == 9 && i == 0 {
                        // Perturbed below zero flow: the curve fails there.
                        st.flow_sem_m3_s = 2.0 * q;
                    }
                    st
                })
                .collect();
            let mut x: Vec<f64> = steps.iter().map(|s| s.flow_m3_s).collect();
            x.extend(steps.iter().map(|s| s.dp_pa));
            x.extend([0.0, 0.0, 1.0, 1.0, s.entrance_loss_k, 1.0, s.density_kg_m3]);
            let mut u: Vec<f64> = steps.iter().map(|s| s.flow_sem_m3_s).collect();
            u.extend(steps.iter().map(|s| s.dp_sem_pa));
            u.extend([
                s.flow_zero_std_m3_s,
                s.dp_zero_std_pa,
                s.flow_gain_rel_std,
                s.dp_gain_rel_std,
                s.entrance_loss_k_std,
                s.tube_constant_rel_std,
                s.density_std_kg_m3,
            ]);
            let w: Vec<f64> = (0..m).map(|_| 0.5 + rng.uniform()).collect();
            let eval = |xx: &[f64]| curve_outputs(xx, m, &s, &w, &w, true);
            let (y_old, u_old) = propagate(eval, &x, &u).unwrap();
            let (y_new, u_new) = propagate_curve(&x, &u, m, &s, &w, &w).unwrap();
            assert_eq!(y_old.len(), y_new.len());
            failed_perturbations += usize::from(u_new[OUT_MEAN_VISC].is_infinite());
            for k in 0..y_old.len() {
                assert!(
                    y_old[k].to_bits() == y_new[k].to_bits(),
                    "case {case} value {k}"
                );
                let (a, b) = (u_old[k], u_new[k]);
                let same = (a.is_infinite() && b.is_infinite())
                    || (a.is_nan() && b.is_nan())
                    || (a - b).abs() <= 1e-6 * a.abs().max(1e-300);
                assert!(same, "case {case} m {m} uncertainty {k}: {a} vs {b}");
            }
        }
        assert_eq!(failed_perturbations, 6, "the failing cases were tried");
    }

    #[test]
    fn poiseuille_inverts() {
        let q = TUBE.poiseuille_flow_m3_s(0.02, 20e3);
        assert!((TUBE.poiseuille_viscosity_pa_s(q, 20e3) - 0.02).abs() < 1e-15);
        // τ_w / γ̇_a = η for a Newtonian fluid.
        let ratio = TUBE.wall_shear_stress_pa(20e3) / TUBE.apparent_shear_rate_1_s(q);
        assert!((ratio - 0.02).abs() < 1e-12);
    }

    #[test]
    fn power_law_flow_curve_recovers_n_and_k() {
        let (k, n) = (0.5, 0.5);
        let r: f64 = TUBE.diameter_m / 2.0;
        let steps: Vec<StepMeans> = [15e3, 30e3, 60e3]
            .iter()
            .map(|&dp| {
                let tw = TUBE.wall_shear_stress_pa(dp);
                let q = PI * n / (3.0 * n + 1.0) * (tw / k).powf(1.0 / n) * r.powi(3);
                step(q, dp)
            })
            .collect();
        let c = flow_curve(&steps, &setup()).unwrap();
        assert!((c.flow_behaviour_n.unwrap() - n).abs() < 1e-9);
        assert!((c.consistency_k_pa_sn.unwrap() / k - 1.0).abs() < 1e-9);
        let expect = k * 511f64.powf(n - 1.0);
        assert!((c.viscosity_pa_s / expect - 1.0).abs() < 1e-9);
        assert!(c.fit_chi2_per_dof.unwrap() < 1e-6);
        assert!(!c.n_unresolved);
        // Rabinowitsch–Mooney: true shear rate gives back the stress through the law.
        let s = c.steps[1];
        let tau = k * s.true_shear_rate_1_s.unwrap().powf(n);
        assert!((tau / s.wall_shear_stress_pa - 1.0).abs() < 1e-9);
    }

    #[test]
    fn kinetic_energy_is_subtracted() {
        let mut st = setup();
        st.entrance_loss_k = 1.1;
        let q = 2e-6;
        let visc_dp = 128.0 * 1e-3 * 2.0 * q / (PI * TUBE.diameter_m.powi(4));
        let ke = TUBE.kinetic_energy_pa(1.1, 1000.0, q);
        let c = flow_curve(
            &[
                step(q, visc_dp + ke),
                step(
                    2.0 * q,
                    2.0 * visc_dp + TUBE.kinetic_energy_pa(1.1, 1000.0, 2.0 * q),
                ),
            ],
            &st,
        )
        .unwrap();
        assert!((c.steps[0].viscosity_pa_s - 1e-3).abs() < 1e-12);
        assert!((c.flow_behaviour_n.unwrap() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn close_steps_leave_n_unresolved() {
        let mut st = setup();
        st.flow_gain_rel_std = 2e-3;
        let s: Vec<StepMeans> = [20e3, 20.2e3]
            .iter()
            .map(|&dp| StepMeans {
                flow_m3_s: TUBE.poiseuille_flow_m3_s(0.02, dp),
                flow_sem_m3_s: 1e-9,
                dp_pa: dp,
                dp_sem_pa: 5.0,
            })
            .collect();
        let c = flow_curve(&s, &st).unwrap();
        assert!(c.n_unresolved);
        assert!(c.flow_behaviour_n.is_none() && c.consistency_k_pa_sn.is_none());
        assert!(
            (c.viscosity_pa_s / 0.02 - 1.0).abs() < 1e-6,
            "falls back to the mean Poiseuille viscosity"
        );
        let one = flow_curve(&s[..1], &st).unwrap();
        assert!(one.n_unresolved && one.flow_behaviour_n_std.is_none());
    }

    #[test]
    fn uncertainty_propagates_like_the_closed_form() {
        // η = C Δp / Q: relative variances add.
        let mut st = setup();
        st.flow_gain_rel_std = 2e-3;
        st.dp_gain_rel_std = 1e-3;
        let q = TUBE.poiseuille_flow_m3_s(0.02, 20e3);
        let s = [StepMeans {
            flow_m3_s: q,
            flow_sem_m3_s: 0.0,
            dp_pa: 20e3,
            dp_sem_pa: 0.0,
        }];
        let c = flow_curve(&s, &st).unwrap();
        let expect = 0.02 * (2e-3f64.powi(2) + 1e-3f64.powi(2)).sqrt();
        assert!(
            (c.viscosity_std_pa_s / expect - 1.0).abs() < 1e-3,
            "{} vs {expect}",
            c.viscosity_std_pa_s
        );
    }

    #[test]
    fn turbulence_shows_as_high_re_or_thickening_at_moderate_re() {
        assert!(turbulence_suspected(2500.0, None, 2100.0));
        assert!(!turbulence_suspected(1500.0, Some((1.0, 0.01)), 2100.0));
        assert!(turbulence_suspected(1500.0, Some((1.7, 0.01)), 2100.0));
        // A thickening fluid at low Re is not turbulent.
        assert!(!turbulence_suspected(100.0, Some((1.7, 0.01)), 2100.0));
    }

    #[test]
    fn density_from_differences() {
        let d = DensityInputs {
            mass_start_kg: (0.15, 1e-5),
            mass_end_kg: (0.15 + 900.0 * 0.0045, 1e-5),
            level_start_m: (0.03, 1e-5),
            level_end_m: (0.12, 1e-5),
            tank_area_m2: 0.05,
            tank_area_rel_std: 0.0,
            mass_gain_rel_std: 5e-4,
            level_gain_rel_std: 1e-3,
        };
        let (rho, u, v) = density(&d).unwrap();
        assert!((v - 0.0045).abs() < 1e-12);
        assert!((rho - 900.0).abs() < 1e-9, "{rho}");
        assert!(u > 900.0 * 1.1e-3 && u < 900.0 * 1.3e-3, "{u}");
        let flat = DensityInputs {
            level_end_m: (0.03, 0.0),
            ..d
        };
        assert!(density(&flat).is_none());
    }
}
