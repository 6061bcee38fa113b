//! The Marsh tube's flow curve as a model: Newtonian, power law, Bingham or
//! Herschel–Bulkley, fitted to a cycle's steps with the exact laminar tube
//! law (DEVICES.md §1), one chosen by nested tests, with GUM uncertainties.
//!
//! Owns the fit and the model choice; takes steps already reduced to means
//! ([`StepMeans`]) and a [`FlowCurveSetup`]; does no I/O, keeps no state, and
//! knows nothing of stations or records (the station and `analyze` call it).
//!
//! - **Law**: with `x = τy/τ_w` and `m = 1/n`, the apparent wall shear rate
//!   of `τ = τy + K γ̇ⁿ` is
//!   `γ̇_a = 32Q/(πd³) = 4 (τ_w/K)^m (1−x)^(1+m) [(1−x)²/(3+m) + 2x(1−x)/(2+m) + x²/(1+m)]`,
//!   no flow while `τ_w ≤ τy`. Newtonian (`τy = 0, n = 1`), power law
//!   (`τy = 0`) and Bingham (`n = 1`) are the nested cases.
//! - **Scaled variables**: residuals are in `ln γ̇_a` at the measured wall
//!   stress, divided by each step's type-A standard error (flow noise plus
//!   the stress noise times the local slope `d ln γ̇_a/d ln τ_w`, the
//!   effective-variance method). The unknowns are `(τy, ln K, n)` and the
//!   kinetic-energy coefficient `k`, a nuisance parameter with its
//!   calibration (`k ± u(k)`, `u(ρ)` folded in) as a prior: the correction is
//!   common to all steps but grows with `Q²`, so a wrong `k` bends the flow
//!   curve like a yield stress would, and the fit must know how far `k` may
//!   move before it calls a curve a yield stress.
//! - **Fit**: Levenberg–Marquardt (Nielsen's damping update) on the free
//!   parameters, `τy` kept in `[floor, τ_w,min)` (`floor`: the largest wall
//!   stress of a step that did not flow), `n` in `[0.05, 3]` and `k ≥ 0`; a
//!   parameter on a bound that the step would push further out is held
//!   there (an active set), so a fit that ends on a bound gets there in a
//!   few steps instead of crawling along it. Analytic Jacobian of the law;
//!   `k`'s column by the chain rule through `τ_w`. Several starts in `τy`,
//!   the best (by χ²) first; the two-parameter laws stop after one unless
//!   it ended on a bound of `τy`, Herschel–Bulkley once a fit is as good as
//!   the noise allows. It stops when the linear model promises less than
//!   `1e-6 χ²` (well under a hundredth of a standard uncertainty in any
//!   parameter).
//! - **Model choice**: the simplest model no richer one beats at 1 %: a
//!   likelihood-ratio (Δχ²) test when the steps' standard errors are known,
//!   an F-test on the residual scatter when they are not. A model is only a
//!   candidate with at least one degree of freedom left (power law from two
//!   steps, Bingham from three, Herschel–Bulkley from four). Four steps
//!   leave a Herschel–Bulkley fit one degree of freedom: enough to test its
//!   curvature against the two-parameter models when the noise is known
//!   (the test has its nominal size), but its misfit test then rests on one
//!   residual, and with unknown noise the F(1, 1) test has almost no power:
//!   a yield stress is then only claimed when the curvature is gross.
//!   A simpler model is only claimed when the richer one could have been
//!   told from it: `n = 1` (Newtonian, Bingham) needs the power law's or
//!   Herschel–Bulkley's `u(n)` within `max_n_std`; otherwise no model.
//! - **Uncertainty**: type A from the fit's covariance `(JᵀJ)⁻¹` (times the
//!   Birge ratio² `χ²/ν` when the chosen model misfits at 0.1 %, or always
//!   with unknown noise); type B (gains, zeros, tube constant) to first
//!   order, `dθ/ds = −(JᵀJ)⁻¹ Jᵀ ∂r/∂s` with `∂r/∂s` from the residuals at
//!   ±u of each input (a refit only where ±u leaves the law's domain),
//!   added in quadrature.
//! - **Time** (release, 2-core VM): 8.7–11.5 µs a fit and model choice
//!   with 0.1 % noise, 4–8 steps, 2.2–4.0 µs more with five systematic
//!   inputs (`cargo bench -p rheo-core --bench hb_peer`; 89–128 µs before the
//!   active set, Nielsen's update and the single starts).

use crate::rheology::{FlowCurveSetup, StepMeans};
use crate::stats;
use serde::{Deserialize, Serialize};

/// The rheological model a flow curve supports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum Model {
    /// `τ = η γ̇`.
    Newtonian,
    /// `τ = K γ̇ⁿ`.
    PowerLaw,
    /// `τ = τy + η_p γ̇` above the yield stress.
    Bingham,
    /// `τ = τy + K γ̇ⁿ` above the yield stress.
    HerschelBulkley,
}

impl Model {
    /// All four, simplest first.
    pub const ALL: [Model; 4] = [
        Model::Newtonian,
        Model::PowerLaw,
        Model::Bingham,
        Model::HerschelBulkley,
    ];

    /// Whether the law has a yield stress (Bingham, Herschel–Bulkley).
    pub fn has_yield(self) -> bool {
        matches!(self, Model::Bingham | Model::HerschelBulkley)
    }

    /// Whether the law has a free flow behaviour index (power law,
    /// Herschel–Bulkley).
    pub fn has_n(self) -> bool {
        matches!(self, Model::PowerLaw | Model::HerschelBulkley)
    }

    /// Rheological parameters (`τy`, `K`, `n` that are free).
    pub fn parameters(self) -> usize {
        1 + usize::from(self.has_yield()) + usize::from(self.has_n())
    }

    /// Steps needed for a candidate fit.
    fn min_steps(self) -> usize {
        match self {
            Model::Newtonian => 1,
            Model::PowerLaw => 2,
            Model::Bingham => 3,
            Model::HerschelBulkley => 4,
        }
    }
}

/// Significance of the nested tests that add a parameter.
pub const NESTED_TEST_LEVEL: f64 = 0.01;
/// Significance below which the chosen model is said to misfit.
pub const MISFIT_LEVEL: f64 = 0.001;
/// With unknown noise: relative residual scatter of the rate above which the
/// chosen model is said to misfit (the scatter of good laminar steps is well
/// under 0.5 %).
pub const MISFIT_REL_RMS: f64 = 0.01;

/// Where `τy`, `ln K` and `n` sit in the small fits' parameter arrays
/// (this one's and the concentric cylinders', [`crate::couette_fit`]).
pub(crate) const I_TY: usize = 0;
pub(crate) const I_LNK: usize = 1;
pub(crate) const I_N: usize = 2;
const I_K: usize = 3;
/// The parameter count of the small fits' arrays (this one's `[τy, ln K, n, k]`).
pub(crate) const P: usize = 4;

/// `ln γ̇_a` of the law at wall stress `tw` and its partial derivatives.
#[derive(Debug, Clone, Copy)]
struct LawPoint {
    ln_rate: f64,
    d_ty: f64,
    d_lnk: f64,
    d_n: f64,
    /// `d ln γ̇_a / d ln τ_w` at fixed parameters.
    slope: f64,
}

/// What [`law`] needs of `n` alone, formed once per parameter set rather
/// than once per step: `m = 1/n` and the reciprocals of `3 + m`, `2 + m`,
/// `1 + m`.
#[derive(Debug, Clone, Copy)]
struct LawIndex {
    n: f64,
    m: f64,
    r3: f64,
    r2: f64,
    r1: f64,
}

impl LawIndex {
    fn new(n: f64) -> LawIndex {
        let m = 1.0 / n;
        LawIndex {
            n,
            m,
            r3: 1.0 / (3.0 + m),
            r2: 1.0 / (2.0 + m),
            r1: 1.0 / (1.0 + m),
        }
    }
}

fn law(tw: f64, ty: f64, lnk: f64, n: f64) -> Option<LawPoint> {
    law_at(tw, ty, lnk, &LawIndex::new(n))
}

fn law_at(tw: f64, ty: f64, lnk: f64, ix: &LawIndex) -> Option<LawPoint> {
    let LawIndex { n, m, r3, r2, r1 } = *ix;
    let x = ty / tw;
    let u = 1.0 - x;
    if !(tw > 0.0 && u > 0.0 && n > 0.0) {
        return None;
    }
    let b = u * u * r3 + 2.0 * x * u * r2 + x * x * r1;
    let b_x = -2.0 * u * r3 + 2.0 * (1.0 - 2.0 * x) * r2 + 2.0 * x * r1;
    let b_m = -u * u * r3 * r3 - 2.0 * x * u * r2 * r2 - x * x * r1 * r1;
    let ln_u = u.ln();
    let l = tw.ln() - lnk;
    let ln_rate = std::f64::consts::LN_2 * 2.0 + m * l + (1.0 + m) * ln_u + b.ln();
    let inv_b = 1.0 / b;
    let inv_u = 1.0 / u;
    let d_m = l + ln_u + b_m * inv_b;
    Some(LawPoint {
        ln_rate,
        d_ty: (-(1.0 + m) * inv_u + b_x * inv_b) / tw,
        d_lnk: -m,
        d_n: -d_m * m * m,
        slope: m + x * ((1.0 + m) * inv_u - b_x * inv_b),
    })
}

/// The apparent wall shear rate `32Q/(πd³)` of a Herschel–Bulkley fluid at
/// wall stress `tw` (0 at or below the yield stress).
pub fn apparent_rate_1_s(tw_pa: f64, yield_stress_pa: f64, k_pa_sn: f64, n: f64) -> f64 {
    law(tw_pa, yield_stress_pa, k_pa_sn.ln(), n).map_or(0.0, |p| p.ln_rate.exp())
}

/// The data of one fit: per step the flow, the Δp and its kinetic-energy
/// factor, and the type-A variances.
#[derive(Debug, Clone)]
struct Data {
    /// `ln γ̇_a` measured.
    ln_rate: Vec<f64>,
    /// Δp (zero- and gain-corrected, KE not subtracted).
    dp_pa: Vec<f64>,
    /// `ρ v̄²/2` per step (KE per unit `k`).
    ke_per_k_pa: Vec<f64>,
    /// Relative variance of the flow (type A).
    rq: Vec<f64>,
    /// Variance of Δp (type A), Pa².
    var_dp: Vec<f64>,
    /// Stress per Δp: `d/(4l)` times the tube constant.
    stress_per_dp: f64,
    /// Prior of `k`: value and standard uncertainty (0: fixed).
    k_prior: (f64, f64),
    /// Lower bound of `τy`.
    floor_pa: f64,
    /// Whether residuals are scaled by known standard errors.
    noise_known: bool,
}

impl Data {
    fn tw(&self, i: usize, k: f64) -> f64 {
        self.stress_per_dp * (self.dp_pa[i] - k * self.ke_per_k_pa[i])
    }

    fn tw_min(&self, k: f64) -> f64 {
        (0..self.dp_pa.len())
            .map(|i| self.tw(i, k))
            .fold(f64::INFINITY, f64::min)
    }

    fn m(&self) -> usize {
        self.dp_pa.len()
    }
}

/// Residuals and their Jacobian rows at `th`, written into `r` and `rows`
/// (cleared first, so one pair of buffers serves a whole fit without
/// allocating); `false` outside the law's domain.
fn residuals(
    d: &Data,
    th: &[f64; P],
    free: &[bool; P],
    r: &mut Vec<f64>,
    rows: &mut Vec<[f64; P]>,
) -> bool {
    r.clear();
    rows.clear();
    let ix = LawIndex::new(th[I_N]);
    for i in 0..d.m() {
        let tw = d.tw(i, th[I_K]);
        let Some(lp) = law_at(tw, th[I_TY], th[I_LNK], &ix) else {
            return false;
        };
        let sigma = if d.noise_known {
            let rp = d.var_dp[i] / (tw / d.stress_per_dp).powi(2);
            (d.rq[i] + lp.slope * lp.slope * rp).sqrt().max(1e-9)
        } else {
            1.0
        };
        r.push((d.ln_rate[i] - lp.ln_rate) / sigma);
        // d ln γ̇/dk = (slope/τ_w) dτ_w/dk, dτ_w/dk = −(d/4l) ρv̄²/2.
        let d_k = lp.slope / tw * (-d.stress_per_dp * d.ke_per_k_pa[i]);
        let row = [lp.d_ty, lp.d_lnk, lp.d_n, d_k];
        let mut jr = [0.0; P];
        for j in 0..P {
            if free[j] {
                jr[j] = -row[j] / sigma;
            }
        }
        rows.push(jr);
    }
    if free[I_K] && d.k_prior.1 > 0.0 {
        r.push((th[I_K] - d.k_prior.0) / d.k_prior.1);
        let mut jr = [0.0; P];
        jr[I_K] = 1.0 / d.k_prior.1;
        rows.push(jr);
    }
    true
}

fn chi2(r: &[f64]) -> f64 {
    r.iter().map(|v| v * v).sum()
}

/// Solve the small dense system `a x = b` (Gauss with partial pivoting);
/// `None` when singular.
fn solve(mut a: [[f64; P]; P], mut b: [f64; P], n: usize) -> Option<[f64; P]> {
    for c in 0..n {
        let piv = (c..n).max_by(|&i, &j| a[i][c].abs().total_cmp(&a[j][c].abs()))?;
        if a[piv][c].abs() < 1e-300 || !a[piv][c].is_finite() {
            return None;
        }
        a.swap(c, piv);
        b.swap(c, piv);
        let pivot_row = a[c];
        for r in c + 1..n {
            let f = a[r][c] / pivot_row[c];
            for (x, p) in a[r][c..n].iter_mut().zip(&pivot_row[c..n]) {
                *x -= f * p;
            }
            b[r] -= f * b[c];
        }
    }
    let mut x = [0.0; P];
    for c in (0..n).rev() {
        let s: f64 = (c + 1..n).map(|k| a[c][k] * x[k]).sum();
        x[c] = (b[c] - s) / a[c][c];
    }
    Some(x)
}

/// Solve `a x = b` for a symmetric positive-definite `a` (the damped normal
/// matrix) by Cholesky; `None` when `a` is not positive definite.
pub(crate) fn solve_spd(mut a: [[f64; P]; P], mut b: [f64; P], n: usize) -> Option<[f64; P]> {
    // Lower factor L in place: a = L Lᵀ.
    for c in 0..n {
        let row_c = a[c];
        let diag = row_c[c] - row_c[..c].iter().map(|v| v * v).sum::<f64>();
        if diag.is_nan() || diag <= 1e-300 || diag.is_infinite() {
            return None;
        }
        let l = diag.sqrt();
        a[c][c] = l;
        for row in &mut a[c + 1..n] {
            let dot: f64 = row[..c].iter().zip(&row_c[..c]).map(|(x, y)| x * y).sum();
            row[c] = (row[c] - dot) / l;
        }
    }
    // L y = b, then Lᵀ x = y.
    for c in 0..n {
        let dot: f64 = a[c][..c].iter().zip(&b[..c]).map(|(x, y)| x * y).sum();
        b[c] = (b[c] - dot) / a[c][c];
    }
    for c in (0..n).rev() {
        let dot: f64 = (c + 1..n).map(|k| a[k][c] * b[k]).sum();
        b[c] = (b[c] - dot) / a[c][c];
    }
    Some(b)
}

/// The inverse of the leading `np × np` block of a normal matrix `JᵀJ`
/// (symmetric, positive semi-definite), formed on its diagonally scaled
/// form (the columns' magnitudes differ by orders: Pa, ln K, n, m);
/// infinite entries where it is singular. The profile fit
/// ([`crate::profile_fit`]) shares it.
pub(crate) fn invert_normal(a: &[[f64; P]; P], np: usize) -> [[f64; P]; P] {
    let mut cov = [[f64::INFINITY; P]; P];
    let mut scale = [1.0; P];
    for p in 0..np {
        scale[p] = a[p][p].sqrt().max(1e-300);
    }
    let mut sa = [[0.0; P]; P];
    for p in 0..np {
        for q in 0..np {
            sa[p][q] = a[p][q] / (scale[p] * scale[q]);
        }
    }
    for q in 0..np {
        let mut e = [0.0; P];
        e[q] = 1.0;
        if let Some(col) = solve_spd(sa, e, np).or_else(|| solve(sa, e, np)) {
            for p in 0..np {
                cov[p][q] = col[p] / (scale[p] * scale[q]);
            }
        }
    }
    cov
}

fn free_index(free: &[bool; P]) -> Vec<usize> {
    (0..P).filter(|&j| free[j]).collect()
}

/// `JᵀJ` and `Jᵀr` over the free parameters, in their compact order.
fn normal_equations(rows: &[[f64; P]], r: &[f64], idx: &[usize]) -> ([[f64; P]; P], [f64; P]) {
    let mut a = [[0.0; P]; P];
    let mut g = [0.0; P];
    for (row, ri) in rows.iter().zip(r) {
        for (p, &jp) in idx.iter().enumerate() {
            g[p] += row[jp] * ri;
            for (q, &jq) in idx.iter().enumerate() {
                a[p][q] += row[jp] * row[jq];
            }
        }
    }
    (a, g)
}

/// Bring `th` into the bounds; `τy` stays 0 for a model without one (a
/// floor on `τy` does not give a Newtonian fluid an offset).
fn project(d: &Data, th: &mut [f64; P], yield_free: bool) {
    th[I_K] = th[I_K].max(0.0);
    th[I_N] = th[I_N].clamp(N_RANGE.0, N_RANGE.1);
    th[I_TY] = if yield_free {
        th[I_TY].min(yield_ceiling(d, th[I_K])).max(d.floor_pa)
    } else {
        0.0
    };
}

/// The bounds of `n` in a fit (the profile fit's too).
pub(crate) const N_RANGE: (f64, f64) = (0.05, 3.0);
/// How far below the lowest wall stress `τy` is kept (at `τy = τ_w` the
/// step would not flow, and the law has no logarithm).
const YIELD_CEILING_MARGIN: f64 = 1e-9;

/// The largest `τy` at kinetic-energy coefficient `k`.
fn yield_ceiling(d: &Data, k: f64) -> f64 {
    d.tw_min(k) * (1.0 - YIELD_CEILING_MARGIN)
}

/// One model's fit.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelFit {
    /// Which model.
    pub model: Model,
    /// `[τy, ln K, n, k]` at the optimum.
    params: [f64; P],
    /// Which of them were fitted.
    free: [bool; P],
    /// `JᵀJ` of the free parameters (compact order) at the optimum; its
    /// inverse, the unscaled covariance, is formed only when asked for
    /// ([`ModelFit::cov`]), since most candidates never are.
    normal: [[f64; P]; P],
    /// χ² (with unit weights when the noise is unknown).
    pub chi2: f64,
    /// Degrees of freedom: steps − rheological parameters.
    pub dof: usize,
}

impl ModelFit {
    /// Yield stress (0 for models without one).
    pub fn yield_stress_pa(&self) -> f64 {
        self.params[I_TY]
    }
    /// Consistency `K` (the viscosity for Newtonian, the plastic viscosity for Bingham).
    pub fn consistency_k_pa_sn(&self) -> f64 {
        self.params[I_LNK].exp()
    }
    /// Flow behaviour index (1 for Newtonian and Bingham).
    pub fn flow_behaviour_n(&self) -> f64 {
        self.params[I_N]
    }
    /// Kinetic-energy coefficient the fit settled on.
    pub fn entrance_loss_k(&self) -> f64 {
        self.params[I_K]
    }
    /// Shear stress of the fitted law at a shear rate.
    pub fn shear_stress_pa(&self, rate_1_s: f64) -> f64 {
        self.yield_stress_pa() + self.consistency_k_pa_sn() * rate_1_s.powf(self.flow_behaviour_n())
    }
    /// Apparent viscosity `τ/γ̇` of the fitted law.
    pub fn viscosity_pa_s(&self, rate_1_s: f64) -> f64 {
        self.shear_stress_pa(rate_1_s) / rate_1_s
    }
    /// True wall shear rate at wall stress `tw` (the law inverted).
    pub fn wall_shear_rate_1_s(&self, tw_pa: f64) -> f64 {
        ((tw_pa - self.yield_stress_pa()).max(0.0) / self.consistency_k_pa_sn())
            .powf(1.0 / self.flow_behaviour_n())
    }

    /// The unscaled covariance `(JᵀJ)⁻¹` of the free parameters (compact
    /// order); infinite entries where `JᵀJ` is singular.
    fn cov(&self) -> [[f64; P]; P] {
        let np = self.free.iter().filter(|&&f| f).count();
        invert_normal(&self.normal, np)
    }

    /// Standard deviation of a parameter from the (unscaled) covariance.
    fn std_of(&self, j: usize) -> Option<f64> {
        self.std_in(&self.cov(), j)
    }

    /// [`ModelFit::std_of`] from its covariance already formed.
    fn std_in(&self, cov: &[[f64; P]; P], j: usize) -> Option<f64> {
        let idx = free_index(&self.free);
        let p = idx.iter().position(|&i| i == j)?;
        let v = cov[p][p];
        (v.is_finite() && v >= 0.0).then(|| v.sqrt())
    }
}

/// Which free parameters (compact order) sit on a bound of [`project`]:
/// `(at lower, at upper)`.
fn at_bounds(d: &Data, th: &[f64; P], idx: &[usize]) -> ([bool; P], [bool; P]) {
    let mut lower = [false; P];
    let mut upper = [false; P];
    // On the ceiling within one more margin: `k` may have moved it since
    // `τy` was projected onto it.
    let top = yield_ceiling(d, th[I_K]) * (1.0 - YIELD_CEILING_MARGIN);
    for (p, &j) in idx.iter().enumerate() {
        (lower[p], upper[p]) = match j {
            I_K => (th[I_K] <= 0.0, false),
            I_N => (th[I_N] <= N_RANGE.0, th[I_N] >= N_RANGE.1),
            I_TY => (th[I_TY] <= d.floor_pa, th[I_TY] >= top),
            _ => (false, false),
        };
    }
    (lower, upper)
}

/// The damped Gauss–Newton step on the free parameters (compact order),
/// with those on a bound that the step would push further out held there
/// (an active set: the step is then the exact one on that face, where a
/// projected unconstrained step would crawl along it).
fn constrained_step(
    a: &[[f64; P]; P],
    g: &[f64; P],
    np: usize,
    lambda: f64,
    lower: &[bool; P],
    upper: &[bool; P],
) -> Option<[f64; P]> {
    let mut held = [false; P];
    loop {
        let mut act_buf = [0usize; P];
        let mut na = 0;
        for p in (0..np).filter(|&p| !held[p]) {
            act_buf[na] = p;
            na += 1;
        }
        let act = &act_buf[..na];
        let mut step = [0.0; P];
        if act.is_empty() {
            return Some(step);
        }
        let mut al = [[0.0; P]; P];
        let mut rhs = [0.0; P];
        for (u, &pu) in act.iter().enumerate() {
            for (v, &pv) in act.iter().enumerate() {
                al[u][v] = a[pu][pv];
            }
            al[u][u] += lambda * a[pu][pu].max(1e-300);
            rhs[u] = -g[pu];
        }
        let x = solve_spd(al, rhs, act.len())?;
        let mut changed = false;
        for (u, &pu) in act.iter().enumerate() {
            if (lower[pu] && x[u] < 0.0) || (upper[pu] && x[u] > 0.0) {
                held[pu] = true;
                changed = true;
            }
            step[pu] = x[u];
        }
        if !changed {
            return Some(step);
        }
    }
}

/// A model's free parameters, and a start with its fixed ones set (`τy`
/// 0, `n` 1) and projected into the bounds.
fn model_start(d: &Data, model: Model, mut th: [f64; P]) -> ([bool; P], [f64; P]) {
    let free = [model.has_yield(), true, model.has_n(), d.k_prior.1 > 0.0];
    if !model.has_yield() {
        th[I_TY] = 0.0;
    }
    if !model.has_n() {
        th[I_N] = 1.0;
    }
    project(d, &mut th, model.has_yield());
    (free, th)
}

/// A model's start, projected ([`model_start`]), with its residuals and
/// Jacobian rows evaluated: what ranking the starts needs, and what the fit
/// from it begins with (so that first evaluation is not repeated).
struct Start {
    free: [bool; P],
    th: [f64; P],
    r: Vec<f64>,
    rows: Vec<[f64; P]>,
    chi2: f64,
}

impl Start {
    /// `None` outside the law's domain.
    fn new(d: &Data, model: Model, start: [f64; P]) -> Option<Start> {
        let (free, th) = model_start(d, model, start);
        let cap = d.m() + 1;
        let (mut r, mut rows) = (Vec::with_capacity(cap), Vec::with_capacity(cap));
        residuals(d, &th, &free, &mut r, &mut rows).then(|| Start {
            free,
            th,
            chi2: chi2(&r),
            r,
            rows,
        })
    }
}

fn fit_from(d: &Data, model: Model, start: [f64; P], max_iter: usize) -> Option<ModelFit> {
    fit_from_start(d, model, Start::new(d, model, start)?, max_iter)
}

fn fit_from_start(d: &Data, model: Model, start: Start, max_iter: usize) -> Option<ModelFit> {
    let Start {
        free,
        mut th,
        mut r,
        mut rows,
        chi2: mut c2,
    } = start;
    let idx = free_index(&free);
    let np = idx.len();
    let cap = d.m() + 1;
    let (mut tr, mut trows) = (Vec::with_capacity(cap), Vec::with_capacity(cap));
    // Levenberg–Marquardt with Nielsen's damping update (the gain ratio
    // of actual to predicted decrease sets λ, so a large-residual fit that
    // overshoots is damped in a step or two rather than by decades).
    let mut lambda = 1e-3;
    let mut nu = 2.0;
    'outer: for _ in 0..max_iter {
        let (a, g) = normal_equations(&rows, &r, &idx);
        let (lower, upper) = at_bounds(d, &th, &idx);
        let tol = 1e-10 + 1e-6 * c2;
        for _ in 0..30 {
            let Some(step) = constrained_step(&a, &g, np, lambda, &lower, &upper) else {
                lambda *= nu;
                nu *= 2.0;
                continue;
            };
            let mut trial = th;
            for (p, &j) in idx.iter().enumerate() {
                trial[j] += step[p];
            }
            project(d, &mut trial, free[I_TY]);
            // The step actually taken, and the decrease the linear model
            // predicts for it: −(2gᵀδ + δᵀAδ).
            let mut delta = [0.0; P];
            for (p, &j) in idx.iter().enumerate() {
                delta[p] = trial[j] - th[j];
            }
            let mut pred = 0.0;
            for p in 0..np {
                let ad: f64 = (0..np).map(|q| a[p][q] * delta[q]).sum();
                pred -= 2.0 * g[p] * delta[p] + delta[p] * ad;
            }
            if trial == th || pred <= tol {
                // The model promises nothing more: converged (or every
                // free parameter is held on a bound).
                break 'outer;
            }
            if residuals(d, &trial, &free, &mut tr, &mut trows) {
                let tc = chi2(&tr);
                if tc.is_finite() && tc <= c2 {
                    let done = c2 - tc <= tol;
                    let rho = (c2 - tc) / pred;
                    th = trial;
                    std::mem::swap(&mut r, &mut tr);
                    std::mem::swap(&mut rows, &mut trows);
                    c2 = tc;
                    lambda = (lambda * (1.0 - (2.0 * rho - 1.0).powi(3)).max(1.0 / 3.0)).max(1e-12);
                    nu = 2.0;
                    if done {
                        break 'outer;
                    }
                    continue 'outer;
                }
            }
            lambda *= nu;
            nu *= 2.0;
        }
        break;
    }
    let (normal, _) = normal_equations(&rows, &r, &idx);
    Some(ModelFit {
        model,
        params: th,
        free,
        normal,
        chi2: c2,
        dof: d.m().saturating_sub(model.parameters()),
    })
}

/// `ln K` that puts the law through step `i` at given `τy`, `n`, `k`.
fn lnk_through(d: &Data, i: usize, ty: f64, n: f64, k: f64) -> Option<f64> {
    let tw = d.tw(i, k);
    let at_k1 = law(tw, ty, 0.0, n)?;
    // ln γ̇ = at_k1 − m ln K.
    Some((at_k1.ln_rate - d.ln_rate[i]) * n)
}

/// The best of a few starts for a model: fractions of the way from the
/// floor to the lowest wall stress for `τy`, and the simpler fits' optima
/// (`warm`) where there are some.
fn fit_model(d: &Data, model: Model, n0: f64, warm: &[&ModelFit]) -> Option<ModelFit> {
    let k = d.k_prior.0;
    let mid = d.m() / 2;
    let tw_min = d.tw_min(k);
    let n_start = if model.has_n() {
        n0.clamp(0.1, 2.0)
    } else {
        1.0
    };
    let mut starts: Vec<(f64, f64)> = if model.has_yield() {
        [0.15, 0.6]
            .iter()
            .map(|fy| ((d.floor_pa + fy * (tw_min - d.floor_pa)).max(0.0), n_start))
            .collect()
    } else {
        vec![(0.0, n_start), (0.0, 0.5 * (n_start + 1.0))]
    };
    for w in warm {
        let ty = if w.model.has_yield() {
            w.yield_stress_pa()
        } else {
            0.5 * (d.floor_pa + tw_min)
        };
        let n = if w.model.has_n() {
            w.flow_behaviour_n()
        } else {
            n_start
        };
        starts.push((ty, n));
    }
    // Starts that coincide for this model (`n` fixed, or the same warm
    // optimum twice) are fitted once.
    for st in &mut starts {
        if !model.has_n() {
            st.1 = 1.0;
        }
        if !model.has_yield() {
            st.0 = 0.0;
        }
    }
    starts.dedup();
    // Best start first (by its χ²), and no further starts once a fit is as
    // good as the noise allows: another start could only find a minimum
    // the data cannot tell from this one.
    let mut ranked: Vec<Start> = starts
        .into_iter()
        .filter_map(|(ty, n)| {
            let th = [ty, lnk_through(d, mid, ty, n, k)?, n, k];
            Start::new(d, model, th)
        })
        .collect();
    ranked.sort_by(|a, b| a.chi2.total_cmp(&b.chi2));
    let mut best: Option<ModelFit> = None;
    for st in ranked {
        if let Some(f) = fit_from_start(d, model, st, 60) {
            // The two-parameter laws are close to linear in ln γ̇ (the power
            // law is linear at fixed k): one minimum, found from any start
            // unless the fit ended on a bound of τy.
            let single = model != Model::HerschelBulkley && !on_yield_bound(d, &f);
            let good = single || adequate(d, &f);
            if best.as_ref().is_none_or(|b| f.chi2 < b.chi2) {
                best = Some(f);
            }
            if good {
                break;
            }
        }
    }
    best
}

/// Whether a fit's yield stress sits on its floor or its ceiling.
fn on_yield_bound(d: &Data, f: &ModelFit) -> bool {
    if !f.model.has_yield() {
        return false;
    }
    let (lower, upper) = at_bounds(d, &f.params, &[I_TY]);
    lower[0] || upper[0]
}

/// Whether a fit is as good as the noise allows: χ² within its 5 % tail
/// with known noise, a relative scatter of the rate under 1e-4 (far below
/// any meter's) without.
fn adequate(d: &Data, f: &ModelFit) -> bool {
    if d.noise_known {
        if f.dof == 0 {
            f.chi2 <= 1.0
        } else {
            stats::chi2_gof_p_value(f.chi2, f.dof) >= 0.05
        }
    } else {
        f.chi2 / d.m() as f64 <= 1e-8
    }
}

/// What the nested tests need of a candidate fit: its law, its χ² (with
/// unit weights when the noise is unknown) and its degrees of freedom.
/// The tube's fits and the velocity profile's ([`crate::profile_fit`])
/// choose their model by the same rule through it.
pub(crate) trait Candidate {
    /// Which law.
    fn law(&self) -> Model;
    /// χ² at the optimum.
    fn chi2(&self) -> f64;
    /// Points minus fitted parameters.
    fn dof(&self) -> usize;
}

impl Candidate for ModelFit {
    fn law(&self) -> Model {
        self.model
    }
    fn chi2(&self) -> f64 {
        self.chi2
    }
    fn dof(&self) -> usize {
        self.dof
    }
}

/// p-value of "the richer model fits no better" between nested fits.
fn nested_p<C: Candidate>(simple: &C, rich: &C, noise_known: bool) -> f64 {
    let extra = rich.law().parameters() - simple.law().parameters();
    let delta = (simple.chi2() - rich.chi2()).max(0.0);
    if noise_known {
        return stats::chi2_p_value(delta, extra);
    }
    if rich.dof() == 0 {
        return 1.0;
    }
    let nu = rich.dof() as f64;
    let f = (delta / extra as f64) / (rich.chi2() / nu).max(1e-300);
    if extra == 1 {
        stats::f1_p_value(f, nu)
    } else {
        stats::f2_p_value(f, nu)
    }
}

/// Whether `rich` (a superset of `simple`'s parameters) beats `simple`.
fn beats<C: Candidate>(rich: Option<&C>, simple: &C, noise_known: bool) -> bool {
    rich.is_some_and(|r| nested_p(simple, r, noise_known) < NESTED_TEST_LEVEL)
}

/// The simplest candidate no richer one beats at [`NESTED_TEST_LEVEL`]:
/// from the Newtonian fit (else the Bingham one, when only laws with a
/// yield stress were fitted), the power law or Bingham if one beats it
/// (the better of the two if both do), then Herschel–Bulkley if it beats
/// that. `None` with neither a Newtonian nor a Bingham candidate.
pub(crate) fn choose<C: Candidate>(candidates: &[C], noise_known: bool) -> Option<&C> {
    let get = |md: Model| candidates.iter().find(|f| f.law() == md);
    let nk = noise_known;
    let base = get(Model::Newtonian).or_else(|| get(Model::Bingham))?;
    let pl = get(Model::PowerLaw);
    let bi = get(Model::Bingham);
    let hb = get(Model::HerschelBulkley);
    let pl_wins = pl.is_some_and(|p| p.law() != base.law() && beats(Some(p), base, nk));
    let bi_wins = bi.is_some_and(|b| b.law() != base.law() && beats(Some(b), base, nk));
    let level2 = match (pl, bi, pl_wins, bi_wins) {
        // Both beat the Newtonian fit: the better of the two.
        (Some(p), Some(b), true, true) => {
            if p.chi2() <= b.chi2() {
                p
            } else {
                b
            }
        }
        (Some(p), _, true, false) => p,
        (_, Some(b), false, true) => b,
        _ => base,
    };
    Some(if beats(hb, level2, nk) {
        hb.unwrap_or(level2)
    } else {
        level2
    })
}

/// A fitted and chosen model with the outputs' uncertainties.
#[derive(Debug, Clone, PartialEq)]
pub struct TubeFit {
    /// The chosen model; `None` when the steps cannot tell `n` (the
    /// simplest model would be claimed without a test that could refute it).
    pub model: Option<Model>,
    /// The chosen (or, with `model` none, the Newtonian) fit.
    pub fit: ModelFit,
    /// Every candidate fitted, simplest first.
    pub candidates: Vec<ModelFit>,
    /// `u(n)` of the richest candidate with a free `n` (how well `n` could
    /// be told at all).
    pub n_std_resolvable: Option<f64>,
    /// The chosen model misfits its steps beyond their noise.
    pub misfit: bool,
    /// Birge ratio² applied to the type-A covariance (≥ 1).
    pub birge2: f64,
    /// Covariance of `[τy, ln K, n, k]`, type A (scaled) plus type B.
    cov: [[f64; P]; P],
    /// Coverage factor for 95 % intervals (normal with known noise, else
    /// Student's t on the fit's degrees of freedom).
    pub coverage_95: f64,
    /// True wall shear rates of the steps under the chosen law.
    pub wall_shear_rates_1_s: Vec<f64>,
}

/// Systematic inputs perturbed for the type-B part: flow zero, Δp zero,
/// flow gain, Δp gain, tube constant.
#[derive(Clone, Copy)]
struct Systematic {
    q_zero: f64,
    dp_zero: f64,
    q_gain: f64,
    dp_gain: f64,
    tube_const: f64,
}

/// Sets one systematic input to a perturbed value.
type SetSystematic = fn(&mut Systematic, f64);

const NOMINAL: Systematic = Systematic {
    q_zero: 0.0,
    dp_zero: 0.0,
    q_gain: 1.0,
    dp_gain: 1.0,
    tube_const: 1.0,
};

fn build_data(steps: &[StepMeans], setup: &FlowCurveSetup, s: Systematic) -> Option<Data> {
    let mut d = Data {
        ln_rate: Vec::with_capacity(steps.len()),
        dp_pa: Vec::with_capacity(steps.len()),
        ke_per_k_pa: Vec::with_capacity(steps.len()),
        rq: Vec::with_capacity(steps.len()),
        var_dp: Vec::with_capacity(steps.len()),
        stress_per_dp: 0.0,
        k_prior: (0.0, 0.0),
        floor_pa: 0.0,
        noise_known: setup.noise_known,
    };
    build_data_into(steps, setup, s, &mut d).then_some(d)
}

/// [`build_data`] into `d`, reusing its buffers (the type-B evaluations
/// rebuild the data ten times); `false` where `build_data` gives `None`.
fn build_data_into(
    steps: &[StepMeans],
    setup: &FlowCurveSetup,
    s: Systematic,
    d: &mut Data,
) -> bool {
    let tube = setup.tube;
    d.ln_rate.clear();
    d.dp_pa.clear();
    d.ke_per_k_pa.clear();
    d.rq.clear();
    d.var_dp.clear();
    d.stress_per_dp = s.tube_const * tube.diameter_m / (4.0 * tube.length_m);
    d.k_prior = (
        setup.entrance_loss_k,
        if setup.density_kg_m3 > 0.0 {
            (setup.entrance_loss_k_std.powi(2)
                + (setup.entrance_loss_k * setup.density_std_kg_m3 / setup.density_kg_m3).powi(2))
            .sqrt()
        } else {
            0.0
        },
    );
    d.floor_pa = setup.yield_floor_pa.max(0.0);
    d.noise_known = setup.noise_known;
    for st in steps {
        let q = (st.flow_m3_s + s.q_zero) * s.q_gain;
        let dp = (st.dp_pa + s.dp_zero) * s.dp_gain;
        if !(q > 0.0 && dp > 0.0 && q.is_finite() && dp.is_finite()) {
            return false;
        }
        let v = tube.mean_velocity_m_s(q);
        d.ln_rate.push(tube.apparent_shear_rate_1_s(q).ln());
        d.dp_pa.push(dp);
        d.ke_per_k_pa
            .push(setup.density_kg_m3.max(0.0) * v * v / 2.0);
        d.rq.push((st.flow_sem_m3_s / st.flow_m3_s).powi(2).max(1e-16));
        d.var_dp.push(st.dp_sem_pa.powi(2).max((1e-8 * dp).powi(2)));
    }
    // The viscous part of every step must be positive at the prior `k`.
    d.tw_min(d.k_prior.0) > 0.0
}

/// Fit every candidate model to the steps and choose one. `None` with no
/// step, a step without positive flow and viscous Δp, or a floor on `τy`
/// above a flowing step's wall stress.
pub fn fit(steps: &[StepMeans], setup: &FlowCurveSetup) -> Option<TubeFit> {
    let d = build_data(steps, setup, NOMINAL)?;
    let m = d.m();
    if m == 0 || d.floor_pa >= d.tw_min(d.k_prior.0) {
        return None;
    }
    // A power-law start from the log–log line through the steps.
    let n0 = if m >= 2 {
        let x: Vec<f64> = (0..m).map(|i| d.tw(i, d.k_prior.0).ln()).collect();
        crate::rheology::fit_line(&x, &d.ln_rate, &vec![1.0; m])
            .map_or(1.0, |l| 1.0 / l.slope.max(0.05))
    } else {
        1.0
    };
    let yield_known = d.floor_pa > 0.0;
    // Simplest first; Herschel–Bulkley starts from the two-parameter optima.
    let mut candidates: Vec<ModelFit> = Vec::with_capacity(4);
    for md in Model::ALL {
        // A step that did not flow rules out the models without a yield
        // stress, however few steps flowed.
        if m < md.min_steps() || (yield_known && !md.has_yield()) {
            continue;
        }
        let warm: Vec<&ModelFit> = if md == Model::HerschelBulkley {
            candidates
                .iter()
                .filter(|c| matches!(c.model, Model::PowerLaw | Model::Bingham))
                .collect()
        } else {
            Vec::new()
        };
        if let Some(f) = fit_model(&d, md, n0, &warm) {
            candidates.push(f);
        }
    }
    let get = |md: Model| candidates.iter().find(|f| f.model == md);
    let nk = setup.noise_known;
    let chosen = choose(&candidates, nk)?;
    let (pl, hb) = (get(Model::PowerLaw), get(Model::HerschelBulkley));
    // Could `n` have been told? The richest fit with a free n says.
    // (With unknown noise its covariance is scaled by its own scatter.)
    let richest_n = hb.or(pl);
    let n_std_resolvable = richest_n.and_then(|f| {
        let scale = if nk {
            1.0
        } else {
            (f.chi2 / f.dof.max(1) as f64).sqrt()
        };
        f.std_of(I_N).map(|s| s * scale)
    });
    // The chosen fit's covariance, formed once: for `n` here and the type-A
    // part below.
    let chosen_cov = chosen.cov();
    let n_resolved = chosen.model.has_n() && chosen.std_in(&chosen_cov, I_N).is_some()
        || n_std_resolvable.is_some_and(|s| s <= setup.max_n_std);
    let model = (n_resolved && m >= 2).then_some(chosen.model);
    let chosen = chosen.clone();

    // Misfit and the type-A scale.
    let (misfit, birge2) = if nk {
        let p = if chosen.dof > 0 {
            stats::chi2_gof_p_value(chosen.chi2, chosen.dof)
        } else {
            1.0
        };
        let mis = p < MISFIT_LEVEL;
        (
            mis,
            if mis {
                (chosen.chi2 / chosen.dof as f64).max(1.0)
            } else {
                1.0
            },
        )
    } else if chosen.dof > 0 {
        let s2 = chosen.chi2 / chosen.dof as f64;
        (s2.sqrt() > MISFIT_REL_RMS, s2)
    } else {
        (false, f64::NAN)
    };

    // Type A: the fit's covariance (scaled), in the full parameter space.
    let idx = free_index(&chosen.free);
    let scale_a = if birge2.is_finite() {
        birge2
    } else {
        f64::INFINITY
    };
    let mut cov = [[0.0f64; P]; P];
    for (p, &jp) in idx.iter().enumerate() {
        for (q, &jq) in idx.iter().enumerate() {
            cov[jp][jq] = chosen_cov[p][q] * scale_a;
        }
    }
    // Type B, to first order (GUM): the optimum moves with a systematic
    // input s by dθ/ds = −(JᵀJ)⁻¹ Jᵀ ∂r/∂s (the normal equations
    // differentiated), with ∂r/∂s the central difference of the residuals
    // at ±u, the parameters held at the optimum: two residual evaluations
    // per input instead of two refits. Where ±u takes the optimum out of
    // the law's domain, it refits.
    let perturb: [(f64, SetSystematic); 5] = [
        (setup.flow_zero_std_m3_s, |s, v| s.q_zero = v),
        (setup.dp_zero_std_pa, |s, v| s.dp_zero = v),
        (setup.flow_gain_rel_std, |s, v| s.q_gain = 1.0 + v),
        (setup.dp_gain_rel_std, |s, v| s.dp_gain = 1.0 + v),
        (setup.tube_constant_rel_std, |s, v| s.tube_const = 1.0 + v),
    ];
    let np = idx.len();
    let cap = m + 1;
    let (mut r0, mut jac) = (Vec::with_capacity(cap), Vec::with_capacity(cap));
    let (mut r_hi, mut r_lo) = (Vec::with_capacity(cap), Vec::with_capacity(cap));
    let mut scratch = Vec::with_capacity(cap);
    let have_jac = residuals(&d, &chosen.params, &chosen.free, &mut r0, &mut jac);
    let mut perturbed = d.clone();
    let mut residuals_at =
        |sign: f64, u: f64, set: SetSystematic, r: &mut Vec<f64>, rows: &mut Vec<[f64; P]>| {
            let mut s = NOMINAL;
            set(&mut s, sign * u);
            build_data_into(steps, setup, s, &mut perturbed)
                && residuals(&perturbed, &chosen.params, &chosen.free, r, rows)
        };
    let refit = |sign: f64, u: f64, set: SetSystematic| {
        let mut s = NOMINAL;
        set(&mut s, sign * u);
        build_data(steps, setup, s)
            .and_then(|dd| fit_from(&dd, chosen.model, chosen.params, 20))
            .map(|f| f.params)
    };
    for (u, set) in perturb {
        if u == 0.0 {
            continue;
        }
        let linear = have_jac
            && residuals_at(1.0, u, set, &mut r_hi, &mut scratch)
            && residuals_at(-1.0, u, set, &mut r_lo, &mut scratch)
            && r_hi.len() == jac.len()
            && r_lo.len() == jac.len();
        let dl: Option<[f64; P]> = if linear {
            let dr: Vec<f64> = r_hi.iter().zip(&r_lo).map(|(h, l)| 0.5 * (h - l)).collect();
            let (_, jt_dr) = normal_equations(&jac, &dr, &idx);
            let mut full = [0.0; P];
            for (p, &jp) in idx.iter().enumerate() {
                full[jp] = -(0..np).map(|q| chosen_cov[p][q] * jt_dr[q]).sum::<f64>();
            }
            Some(full)
        } else {
            match (refit(1.0, u, set), refit(-1.0, u, set)) {
                (Some(hi), Some(lo)) => Some(std::array::from_fn(|j| 0.5 * (hi[j] - lo[j]))),
                _ => None,
            }
        };
        match dl {
            Some(dl) => {
                for a in 0..P {
                    for b in 0..P {
                        cov[a][b] += dl[a] * dl[b];
                    }
                }
            }
            None => cov = [[f64::INFINITY; P]; P],
        }
    }
    let coverage_95 = if nk {
        stats::normal_quantile(0.975)
    } else {
        stats::student_t_quantile(0.975, chosen.dof.max(1) as f64)
    };
    let wall_shear_rates_1_s = (0..m)
        .map(|i| chosen.wall_shear_rate_1_s(d.tw(i, chosen.entrance_loss_k())))
        .collect();
    Some(TubeFit {
        model,
        cov,
        coverage_95,
        wall_shear_rates_1_s,
        n_std_resolvable,
        misfit,
        birge2,
        fit: chosen,
        candidates,
    })
}

impl TubeFit {
    fn var_of(&self, g: &[f64; P]) -> f64 {
        let mut v = 0.0;
        for a in 0..P {
            for b in 0..P {
                if g[a] != 0.0 && g[b] != 0.0 {
                    v += g[a] * self.cov[a][b] * g[b];
                }
            }
        }
        v
    }

    fn std_free(&self, j: usize) -> Option<f64> {
        let mut g = [0.0; P];
        g[j] = 1.0;
        let s = self.var_of(&g).sqrt();
        (self.fit.free[j] && !s.is_nan()).then_some(s)
    }

    /// Standard uncertainty of `τy` (a free parameter only).
    pub fn yield_stress_std_pa(&self) -> Option<f64> {
        self.std_free(I_TY)
    }

    /// Standard uncertainty of `ln K` (relative uncertainty of `K`).
    pub fn ln_k_std(&self) -> Option<f64> {
        self.std_free(I_LNK)
    }

    /// Standard uncertainty of `n` (a free parameter only).
    pub fn flow_behaviour_n_std(&self) -> Option<f64> {
        self.std_free(I_N)
    }

    /// Apparent viscosity of the chosen law at a shear rate, with its
    /// standard uncertainty.
    pub fn viscosity_at(&self, rate_1_s: f64) -> (f64, f64) {
        let f = &self.fit;
        let (k, n, g) = (f.consistency_k_pa_sn(), f.flow_behaviour_n(), rate_1_s);
        let mut grad = [0.0; P];
        grad[I_TY] = 1.0 / g;
        grad[I_LNK] = k * g.powf(n - 1.0);
        grad[I_N] = k * g.powf(n - 1.0) * g.ln();
        (f.viscosity_pa_s(g), self.var_of(&grad).sqrt())
    }

    /// Shear stress of the chosen law at a shear rate, with its standard
    /// uncertainty.
    pub fn shear_stress_at(&self, rate_1_s: f64) -> (f64, f64) {
        let (v, s) = self.viscosity_at(rate_1_s);
        (v * rate_1_s, s * rate_1_s)
    }

    /// 95 % interval of `τy` (not below the floor the steps set).
    pub fn yield_stress_ci95(&self, floor_pa: f64) -> Option<(f64, f64)> {
        let (t, s) = (self.fit.yield_stress_pa(), self.yield_stress_std_pa()?);
        Some((
            (t - self.coverage_95 * s).max(floor_pa),
            t + self.coverage_95 * s,
        ))
    }

    /// 95 % interval of `n`.
    pub fn flow_behaviour_n_ci95(&self) -> Option<(f64, f64)> {
        let (n, s) = (self.fit.flow_behaviour_n(), self.flow_behaviour_n_std()?);
        Some((n - self.coverage_95 * s, n + self.coverage_95 * s))
    }

    /// 95 % interval of `K` (log-normal: `K` is fitted as `ln K`).
    pub fn consistency_k_ci95(&self) -> Option<(f64, f64)> {
        let (lk, s) = (self.fit.params[I_LNK], self.ln_k_std()?);
        Some((
            (lk - self.coverage_95 * s).exp(),
            (lk + self.coverage_95 * s).exp(),
        ))
    }

    /// The measured range of true wall shear rates (smallest, largest).
    pub fn shear_rate_range_1_s(&self) -> (f64, f64) {
        let r = &self.wall_shear_rates_1_s;
        (
            r.iter().copied().fold(f64::INFINITY, f64::min),
            r.iter().copied().fold(0.0, f64::max),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rheology::TubeGeometry;
    use std::f64::consts::PI;

    const TUBE: TubeGeometry = TubeGeometry {
        diameter_m: 0.004,
        length_m: 2.0,
    };

    fn setup() -> FlowCurveSetup {
        FlowCurveSetup {
            tube: TUBE,
            density_kg_m3: 1200.0,
            density_std_kg_m3: 1.0,
            entrance_loss_k: 1.1,
            entrance_loss_k_std: 0.05,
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

    /// Exact HB tube steps (the closed form of DEVICES.md, written out here
    /// independently of `law`) plus the KE loss, at the wall stresses given.
    fn exact_steps(ty: f64, k: f64, n: f64, tws: &[f64], rel_sem: f64) -> Vec<StepMeans> {
        let r = TUBE.diameter_m / 2.0;
        let s = setup();
        tws.iter()
            .map(|&tw| {
                let mi = 1.0 / n;
                let dd = tw - ty;
                let q = PI * r.powi(3) * dd.powf(1.0 + mi) / (k.powf(mi) * tw.powi(3))
                    * (dd * dd / (3.0 + mi) + 2.0 * ty * dd / (2.0 + mi) + ty * ty / (1.0 + mi));
                let dp = 4.0 * TUBE.length_m * tw / TUBE.diameter_m
                    + TUBE.kinetic_energy_pa(s.entrance_loss_k, s.density_kg_m3, q);
                StepMeans {
                    flow_m3_s: q,
                    flow_sem_m3_s: q * rel_sem,
                    dp_pa: dp,
                    dp_sem_pa: dp * rel_sem,
                }
            })
            .collect()
    }

    #[test]
    fn law_derivatives_match_differences() {
        let (tw, ty, lnk, n) = (20.0, 6.0, 0.3f64.ln(), 0.6);
        let p = law(tw, ty, lnk, n).unwrap();
        let h = 1e-6;
        let num = |f: &dyn Fn(f64) -> f64, x: f64| (f(x + h) - f(x - h)) / (2.0 * h);
        let d_ty = num(&|v| law(tw, v, lnk, n).unwrap().ln_rate, ty);
        let d_n = num(&|v| law(tw, ty, lnk, v).unwrap().ln_rate, n);
        let slope = num(&|v| law(v.exp(), ty, lnk, n).unwrap().ln_rate, tw.ln());
        assert!(
            (p.d_ty - d_ty).abs() < 1e-6 * d_ty.abs().max(1.0),
            "{} {d_ty}",
            p.d_ty
        );
        assert!((p.d_n - d_n).abs() < 1e-6 * d_n.abs().max(1.0));
        assert!((p.slope - slope).abs() < 1e-6 * slope.abs());
        // x = 0 is the power law: γ̇_a = 4n/(3n+1) (τ/K)^(1/n).
        let pl = law(tw, 0.0, lnk, n).unwrap().ln_rate.exp();
        let expect = 4.0 * n / (3.0 * n + 1.0) * (tw / 0.3f64).powf(1.0 / n);
        assert!((pl / expect - 1.0).abs() < 1e-12);
    }

    /// The first-order type B (one residual evaluation at ±u per input)
    /// against the definition it approximates: refit the steps with each
    /// systematic input moved by ±u and take the half-differences.
    #[test]
    fn first_order_type_b_matches_refits() {
        let steps = exact_steps(5.0, 0.3, 0.6, &[6.5, 9.0, 12.5, 17.0, 24.0], 1e-3);
        let mut with_b = setup();
        with_b.flow_gain_rel_std = 2e-3;
        with_b.dp_gain_rel_std = 1e-3;
        with_b.dp_zero_std_pa = 5.0;
        with_b.flow_zero_std_m3_s = 1e-9;
        with_b.tube_constant_rel_std = 2e-3;
        let a_only = fit(&steps, &setup()).unwrap();
        let both = fit(&steps, &with_b).unwrap();
        assert_eq!(both.model, Some(Model::HerschelBulkley));
        let chosen = &a_only.fit;
        let sets: [(f64, SetSystematic); 5] = [
            (1e-9, |s, v| s.q_zero = v),
            (5.0, |s, v| s.dp_zero = v),
            (2e-3, |s, v| s.q_gain = 1.0 + v),
            (1e-3, |s, v| s.dp_gain = 1.0 + v),
            (2e-3, |s, v| s.tube_const = 1.0 + v),
        ];
        let mut var_b = [0.0; 3];
        for (u, set) in sets {
            let at = |sign: f64| {
                let mut sy = NOMINAL;
                set(&mut sy, sign * u);
                let d = build_data(&steps, &with_b, sy).unwrap();
                fit_from(&d, chosen.model, chosen.params, 200)
                    .unwrap()
                    .params
            };
            let (hi, lo) = (at(1.0), at(-1.0));
            for (v, j) in var_b.iter_mut().zip([I_TY, I_LNK, I_N]) {
                *v += (0.5 * (hi[j] - lo[j])).powi(2);
            }
        }
        let type_b = |tot: Option<f64>, a: Option<f64>| {
            (tot.unwrap().powi(2) - a.unwrap().powi(2)).max(0.0).sqrt()
        };
        let got = [
            type_b(both.yield_stress_std_pa(), a_only.yield_stress_std_pa()),
            type_b(both.ln_k_std(), a_only.ln_k_std()),
            type_b(both.flow_behaviour_n_std(), a_only.flow_behaviour_n_std()),
        ];
        for (g, v) in got.iter().zip(var_b) {
            let want = v.sqrt();
            assert!(
                want > 0.0 && (g / want - 1.0).abs() < 0.02,
                "{got:?} vs {var_b:?}"
            );
        }
    }

    #[test]
    fn exact_herschel_bulkley_steps_give_the_fluid_back() {
        for &(ty, k, n) in &[
            (5.0, 0.3, 0.6),
            (15.0, 0.1, 0.8),
            (10.0, 0.05, 1.0),
            (2.0, 1.0, 0.4),
        ] {
            let tws: Vec<f64> = [1.25, 1.8, 2.6, 3.7, 5.0].iter().map(|f| f * ty).collect();
            let steps = exact_steps(ty, k, n, &tws, 1e-4);
            let f = fit(&steps, &setup()).unwrap();
            let want = if n == 1.0 {
                Model::Bingham
            } else {
                Model::HerschelBulkley
            };
            assert_eq!(f.model, Some(want), "τy {ty} n {n}: {:?}", f.candidates);
            assert!(
                (f.fit.yield_stress_pa() / ty - 1.0).abs() < 1e-4,
                "{}",
                f.fit.yield_stress_pa()
            );
            assert!((f.fit.flow_behaviour_n() - n).abs() < 1e-5);
            let eta = (ty + k * 511f64.powf(n)) / 511.0;
            assert!((f.viscosity_at(511.0).0 / eta - 1.0).abs() < 1e-5);
            assert!(!f.misfit);
        }
    }

    #[test]
    fn power_law_and_newtonian_steps_are_not_given_a_yield_stress() {
        let pl = exact_steps(0.0, 0.5, 0.5, &[5.0, 8.0, 12.5, 20.0], 1e-4);
        let f = fit(&pl, &setup()).unwrap();
        assert_eq!(f.model, Some(Model::PowerLaw), "{:?}", f.candidates);
        let nw = exact_steps(0.0, 0.02, 1.0, &[5.0, 8.0, 12.5, 20.0], 1e-4);
        let f = fit(&nw, &setup()).unwrap();
        assert_eq!(f.model, Some(Model::Newtonian), "{:?}", f.candidates);
        assert!((f.viscosity_at(511.0).0 / 0.02 - 1.0).abs() < 1e-6);
    }

    #[test]
    fn unknown_noise_uses_the_scatter_and_flags_a_misfit() {
        let mut s = setup();
        s.noise_known = false;
        let steps = exact_steps(
            5.0,
            0.3,
            0.6,
            &[6.25, 9.0, 13.0, 18.5, 25.0, 30.0, 35.0, 40.0],
            0.0,
        );
        let f = fit(&steps, &s).unwrap();
        assert_eq!(f.model, Some(Model::HerschelBulkley));
        assert!(!f.misfit);
        assert!((f.fit.yield_stress_pa() / 5.0 - 1.0).abs() < 1e-4);
        // A curve no model of the family follows (a Casson fluid's square
        // roots, bent further): flagged, and its σ widened by the scatter.
        let mut bent = steps.clone();
        for (i, st) in bent.iter_mut().enumerate() {
            st.flow_m3_s *= 1.0 + 0.05 * if i % 2 == 0 { 1.0 } else { -1.0 };
        }
        let g = fit(&bent, &s).unwrap();
        assert!(g.misfit, "{:?}", g.candidates);
    }

    #[test]
    fn a_yield_floor_excludes_models_without_yield() {
        let mut s = setup();
        s.yield_floor_pa = 4.0;
        let steps = exact_steps(5.0, 0.3, 0.6, &[6.25, 9.0, 13.0, 18.5, 25.0], 1e-4);
        let f = fit(&steps, &s).unwrap();
        assert!(f.candidates.iter().all(|c| c.model.has_yield()));
        assert!(f.fit.yield_stress_pa() >= 4.0);
        s.yield_floor_pa = 7.0; // above the first flowing step: inconsistent
        assert!(fit(&steps, &s).is_none());
        // Two flowing steps above a floor: too few for a yield-stress model,
        // and no model without one may be claimed (nor given an offset).
        s.yield_floor_pa = 4.0;
        assert!(fit(&steps[..2], &s).is_none());
    }
}
