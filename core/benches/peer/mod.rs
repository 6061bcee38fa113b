//! Peer method for the flow-curve benchmarks: the classic two-stage
//! practitioner's reduction of Marsh-funnel tube steps to Herschel–Bulkley
//! parameters, written only so that our exact-tube-law fitter can be charted
//! against it (accuracy against time per fit) on the same data. Included by
//! a bench with `mod peer;`; std only.
//!
//! Stage 1, Rabinowitsch–Mooney (docs/DEVICES.md §1): from the steps'
//! wall shear stress `τ_w = Δp d/(4 l)` and apparent wall shear rate
//! `γ̇_a = 32 Q/(π d³)`, a least-squares quadratic of `ln τ_w` in `ln γ̇_a`
//! across all steps gives the local slope `n' = d ln τ_w / d ln γ̇_a`,
//! evaluated (analytically, from the quadratic) at each step's `ln γ̇_a`;
//! then `γ̇_w = γ̇_a (3n'+1)/(4n')`. A quadratic is the usual choice: a
//! straight line would make `n'` constant, which a yield-stress fluid's
//! tube curve is not, and higher orders chase noise on 4–8 steps.
//!
//! Stage 2, Herschel–Bulkley `τ = τ_y + K γ̇ⁿ` on the `(γ̇_w, τ_w)` pairs by
//! the reduced least-squares method of Mullineux, G. (2008), "Non-linear
//! least squares fitting of coefficients in the Herschel–Bulkley model",
//! *Applied Mathematical Modelling* 32, 2538–2551: for a fixed `n` the sum
//! of squared stress residuals is linear least squares in `τ_y` and `K`,
//! solved in closed form; the three-parameter problem is thereby reduced to
//! one equation in `n` alone, the stationarity condition
//! `Σ rᵢ γ̇ᵢⁿ ln γ̇ᵢ = 0` (`rᵢ` the residuals with `τ_y(n)`, `K(n)`), which is
//! solved by a 1-D root-find. Here the root is bracketed by scanning the
//! reduced sum of squares on a grid of `n` in [`N_MIN`, `N_MAX`] (log
//! spaced), taking the grid minimum, and refining with Illinois regula
//! falsi on the derivative (golden section if the derivative's signs do not
//! bracket). The fit is unconstrained, as in the paper: `τ_y` may come out
//! negative on data that ask for it (Kelessidis et al. 2006 point this out
//! for non-linear regression in general); `K ≤ 0` or a minimum on the edge
//! of the `n` range is a failed fit.
//!
//! The Bingham special case (`n = 1`, straight-line least squares) is
//! [`fit_bingham`].
//!
//! Inputs: pairs with a non-finite or non-positive member are skipped (a
//! step that did not flow has no logarithm); mismatched slice lengths,
//! fewer than three usable pairs, or fewer than three distinct rates give
//! `None`. Nothing here panics, whatever the floats.

#![allow(dead_code)]

/// Lower end of the flow-behaviour-index range searched by stage 2.
pub const N_MIN: f64 = 0.05;
/// Upper end of the flow-behaviour-index range searched by stage 2.
pub const N_MAX: f64 = 4.0;
/// Grid points of the bracketing scan of the reduced sum of squares in `n`.
const N_GRID: usize = 64;

/// Herschel–Bulkley parameters `τ = τ_y + K γ̇ⁿ` from the peer method.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PeerFit {
    /// Yield stress `τ_y`, Pa (unconstrained: may be negative, see the module doc).
    pub yield_stress_pa: f64,
    /// Consistency `K`, Pa·sⁿ (positive).
    pub consistency_k_pa_sn: f64,
    /// Flow-behaviour index `n`, dimensionless, in [`N_MIN`, `N_MAX`].
    pub flow_behaviour_n: f64,
}

impl PeerFit {
    /// Model shear stress `τ_y + K γ̇ⁿ` at `rate_1_s`, Pa.
    pub fn stress_pa(&self, rate_1_s: f64) -> f64 {
        self.yield_stress_pa + self.consistency_k_pa_sn * rate_1_s.powf(self.flow_behaviour_n)
    }

    /// Apparent viscosity `(τ_y + K γ̇ⁿ)/γ̇` at `rate_1_s`, Pa·s (e.g. 511 s⁻¹,
    /// the 300-rpm reading of a Fann 35).
    pub fn viscosity_pa_s(&self, rate_1_s: f64) -> f64 {
        self.stress_pa(rate_1_s) / rate_1_s
    }

    fn is_finite(&self) -> bool {
        self.yield_stress_pa.is_finite()
            && self.consistency_k_pa_sn.is_finite()
            && self.flow_behaviour_n.is_finite()
    }
}

/// Both stages on Marsh-funnel tube steps: `tau_w_pa[i]` the wall shear
/// stress `Δp d/(4 l)` and `apparent_rate_1_s[i]` the apparent wall shear
/// rate `32 Q/(π d³)` of step `i`. Rabinowitsch–Mooney wall rates from a
/// quadratic of `ln τ_w` in `ln γ̇_a`, then Mullineux's reduced least
/// squares (module doc). `None` on fewer than three usable steps, fewer
/// than three distinct rates, a non-positive slope `n'`, or a failed fit.
pub fn fit_pipe_steps(tau_w_pa: &[f64], apparent_rate_1_s: &[f64]) -> Option<PeerFit> {
    let (rates, taus) = rabinowitsch_wall_rates(tau_w_pa, apparent_rate_1_s)?;
    fit_rheogram(&rates, &taus)
}

/// Stage 1 alone: the usable steps' true wall shear rates
/// `γ̇_w = γ̇_a (3n'+1)/(4n')`, with `n'` the slope of the least-squares
/// quadratic of `ln τ_w` in `ln γ̇_a` at each step. Returns
/// `(wall_rates_1_s, tau_w_pa)` for the usable pairs, in input order;
/// `None` as for [`fit_pipe_steps`].
pub fn rabinowitsch_wall_rates(
    tau_w_pa: &[f64],
    apparent_rate_1_s: &[f64],
) -> Option<(Vec<f64>, Vec<f64>)> {
    let (rates_a, taus) = usable_pairs(apparent_rate_1_s, tau_w_pa)?;
    let lx: Vec<f64> = rates_a.iter().map(|r| r.ln()).collect();
    let ly: Vec<f64> = taus.iter().map(|t| t.ln()).collect();
    // Centre and scale ln γ̇_a to [-1, 1] for a well-conditioned quadratic.
    let (lo, hi) = lx
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    let mid = 0.5 * (lo + hi);
    let half = 0.5 * (hi - lo);
    if !(half.is_finite() && half > 0.0) {
        return None;
    }
    let s: Vec<f64> = lx.iter().map(|v| (v - mid) / half).collect();
    let [_, c1, c2] = quadratic_least_squares(&s, &ly)?;
    let mut wall = Vec::with_capacity(s.len());
    for (si, ra) in s.iter().zip(&rates_a) {
        let n_prime = (c1 + 2.0 * c2 * si) / half;
        if !(n_prime.is_finite() && n_prime > 0.0) {
            return None;
        }
        let rw = ra * (3.0 * n_prime + 1.0) / (4.0 * n_prime);
        if !(rw.is_finite() && rw > 0.0) {
            return None;
        }
        wall.push(rw);
    }
    Some((wall, taus))
}

/// Stage 2 alone: Herschel–Bulkley `τ = τ_y + K γ̇ⁿ` least-squares fit (in
/// stress) to a rheogram `(rate_1_s[i], tau_pa[i])` by Mullineux's (2008)
/// reduction to one equation in `n` (module doc). `None` on fewer than
/// three usable points, fewer than three distinct rates, or a failed fit
/// (`K ≤ 0`, `n` at the edge of [`N_MIN`, `N_MAX`], non-finite result).
pub fn fit_rheogram(rate_1_s: &[f64], tau_pa: &[f64]) -> Option<PeerFit> {
    let (rates, taus) = usable_pairs(rate_1_s, tau_pa)?;
    let x_ref = rates.iter().fold(0.0f64, |m, &v| m.max(v));
    // ln(γ̇/γ̇_max) ≤ 0: the powers (γ̇/γ̇_max)ⁿ stay in (0, 1] for any n.
    let lx: Vec<f64> = rates.iter().map(|r| (r / x_ref).ln()).collect();
    if lx.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let profile = Profile { lx: &lx, y: &taus };

    // Bracket: the grid minimum of the reduced sum of squares S*(n).
    let ln_lo = N_MIN.ln();
    let step = (N_MAX.ln() - ln_lo) / (N_GRID - 1) as f64;
    let grid: Vec<f64> = (0..N_GRID)
        .map(|i| (ln_lo + step * i as f64).exp())
        .collect();
    let mut best: Option<(usize, f64)> = None;
    for (i, &n) in grid.iter().enumerate() {
        if let Some(e) = profile.eval(n) {
            let better = match best {
                Some((_, s)) => e.sse < s,
                None => true,
            };
            if better {
                best = Some((i, e.sse));
            }
        }
    }
    let (k, _) = best?;
    if k == 0 || k == N_GRID - 1 {
        return None;
    }
    let n = profile.refine(grid[k - 1], grid[k], grid[k + 1])?;
    if !(n > N_MIN && n < N_MAX) {
        return None;
    }
    let e = profile.eval(n)?;
    if e.b <= 0.0 || !e.b.is_finite() {
        return None;
    }
    let fit = PeerFit {
        yield_stress_pa: e.a,
        consistency_k_pa_sn: e.b / x_ref.powf(n),
        flow_behaviour_n: n,
    };
    (fit.is_finite() && fit.consistency_k_pa_sn > 0.0).then_some(fit)
}

/// Bingham special case (`n = 1`): straight-line least squares of stress on
/// rate, `τ = τ_y + μ_p γ̇`. Same input rules as [`fit_rheogram`]; `None` if
/// the slope (plastic viscosity, returned as `K`) is not positive.
pub fn fit_bingham(rate_1_s: &[f64], tau_pa: &[f64]) -> Option<PeerFit> {
    let (rates, taus) = usable_pairs(rate_1_s, tau_pa)?;
    let (a, b) = line_least_squares(&rates, &taus)?;
    let fit = PeerFit {
        yield_stress_pa: a,
        consistency_k_pa_sn: b,
        flow_behaviour_n: 1.0,
    };
    (fit.is_finite() && b > 0.0).then_some(fit)
}

/// The pairs whose members are both finite and positive, if the slices match
/// in length and at least three such pairs with three distinct `x` remain.
fn usable_pairs(x: &[f64], y: &[f64]) -> Option<(Vec<f64>, Vec<f64>)> {
    if x.len() != y.len() {
        return None;
    }
    let ok = |v: f64| v.is_finite() && v > 0.0;
    let (xs, ys): (Vec<f64>, Vec<f64>) = x
        .iter()
        .zip(y)
        .filter(|(&a, &b)| ok(a) && ok(b))
        .map(|(&a, &b)| (a, b))
        .unzip();
    let mut sorted = xs.clone();
    sorted.sort_by(f64::total_cmp);
    sorted.dedup();
    (sorted.len() >= 3).then_some((xs, ys))
}

/// `(a, b)` of the least-squares line `y = a + b x` (centred sums).
fn line_least_squares(x: &[f64], y: &[f64]) -> Option<(f64, f64)> {
    let m = x.len() as f64;
    let xm = x.iter().sum::<f64>() / m;
    let ym = y.iter().sum::<f64>() / m;
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for (xi, yi) in x.iter().zip(y) {
        sxx += (xi - xm) * (xi - xm);
        sxy += (xi - xm) * (yi - ym);
    }
    if !(sxx.is_finite() && sxx > 0.0 && sxy.is_finite()) {
        return None;
    }
    let b = sxy / sxx;
    Some((ym - b * xm, b))
}

/// `[c0, c1, c2]` of the least-squares quadratic `y = c0 + c1 s + c2 s²`
/// (normal equations, Gaussian elimination with partial pivoting; `s`
/// already centred and scaled).
fn quadratic_least_squares(s: &[f64], y: &[f64]) -> Option<[f64; 3]> {
    let mut p = [0.0f64; 5]; // Σ s^k, k = 0..4
    let mut q = [0.0f64; 3]; // Σ y s^k, k = 0..2
    for (&si, &yi) in s.iter().zip(y) {
        let mut pk = 1.0;
        for (k, pp) in p.iter_mut().enumerate() {
            *pp += pk;
            if k < 3 {
                q[k] += yi * pk;
            }
            pk *= si;
        }
    }
    let mut m = [
        [p[0], p[1], p[2], q[0]],
        [p[1], p[2], p[3], q[1]],
        [p[2], p[3], p[4], q[2]],
    ];
    for col in 0..3 {
        let piv = (col..3).max_by(|&i, &j| m[i][col].abs().total_cmp(&m[j][col].abs()))?;
        m.swap(col, piv);
        let d = m[col][col];
        if !(d.is_finite() && d.abs() > 1e-12 * p[0]) {
            return None;
        }
        let (top, bottom) = m.split_at_mut(col + 1);
        let pivot_row = &top[col];
        for row in bottom.iter_mut() {
            let f = row[col] / d;
            for (x, p) in row.iter_mut().zip(pivot_row).skip(col) {
                *x -= f * p;
            }
        }
    }
    let mut c = [0.0f64; 3];
    for row in (0..3).rev() {
        let mut acc = m[row][3];
        for k in row + 1..3 {
            acc -= m[row][k] * c[k];
        }
        c[row] = acc / m[row][row];
    }
    c.iter().all(|v| v.is_finite()).then_some(c)
}

/// Mullineux's reduced problem on one rheogram: for each `n`, the closed-form
/// `τ_y(n)`, scaled `K(n)` and the sum of squares and its derivative in `n`.
struct Profile<'a> {
    /// `ln(γ̇ᵢ/γ̇_max)`.
    lx: &'a [f64],
    /// `τᵢ`, Pa.
    y: &'a [f64],
}

/// One evaluation of the reduced problem at a given `n`.
#[derive(Clone, Copy)]
struct ProfileEval {
    /// `τ_y(n)`, Pa.
    a: f64,
    /// `K(n) γ̇_maxⁿ`, Pa.
    b: f64,
    /// `S*(n) = Σ rᵢ²`, Pa².
    sse: f64,
    /// `dS*/dn = 2 b Σ rᵢ uᵢ ln(γ̇ᵢ/γ̇_max)` (envelope theorem: `a`, `b` optimal).
    dsse: f64,
}

impl Profile<'_> {
    fn eval(&self, n: f64) -> Option<ProfileEval> {
        let m = self.lx.len() as f64;
        let u: Vec<f64> = self.lx.iter().map(|l| (n * l).exp()).collect();
        let um = u.iter().sum::<f64>() / m;
        let ym = self.y.iter().sum::<f64>() / m;
        let (mut suu, mut suy) = (0.0, 0.0);
        for (ui, yi) in u.iter().zip(self.y) {
            suu += (ui - um) * (ui - um);
            suy += (ui - um) * (yi - ym);
        }
        if !(suu > 0.0 && suu.is_finite() && suy.is_finite()) {
            return None;
        }
        let b = suy / suu;
        let a = ym - b * um;
        let (mut sse, mut g) = (0.0, 0.0);
        for ((ui, yi), li) in u.iter().zip(self.y).zip(self.lx) {
            let r = a + b * ui - yi;
            sse += r * r;
            g += r * ui * li;
        }
        let e = ProfileEval {
            a,
            b,
            sse,
            dsse: 2.0 * b * g,
        };
        (e.sse.is_finite() && e.dsse.is_finite() && e.a.is_finite()).then_some(e)
    }

    /// The minimiser of `S*` in `[lo, hi]` around the grid minimum `mid`:
    /// the root of `dS*/dn` by Illinois regula falsi when its signs bracket
    /// one, else golden-section search on `S*` itself.
    fn refine(&self, lo: f64, mid: f64, hi: f64) -> Option<f64> {
        let d = |n: f64| self.eval(n).map(|e| e.dsse);
        let (dl, dm, dh) = (d(lo)?, d(mid)?, d(hi)?);
        if dm == 0.0 {
            return Some(mid);
        }
        let bracket = if dm > 0.0 && dl < 0.0 {
            Some((lo, mid, dl, dm))
        } else if dm < 0.0 && dh > 0.0 {
            Some((mid, hi, dm, dh))
        } else {
            None
        };
        match bracket {
            Some((a, b, fa, fb)) => self.illinois(a, b, fa, fb),
            None => self.golden(lo, hi),
        }
    }

    fn illinois(&self, mut a: f64, mut b: f64, mut fa: f64, mut fb: f64) -> Option<f64> {
        let mut side = 0i8;
        for _ in 0..200 {
            let c = (a * fb - b * fa) / (fb - fa);
            let c = if c.is_finite() && c > a && c < b {
                c
            } else {
                0.5 * (a + b)
            };
            let fc = self.eval(c)?.dsse;
            if fc == 0.0 || (b - a) <= 4.0 * f64::EPSILON * b {
                return Some(c);
            }
            if (fc > 0.0) == (fb > 0.0) {
                b = c;
                fb = fc;
                if side == -1 {
                    fa *= 0.5;
                }
                side = -1;
            } else {
                a = c;
                fa = fc;
                if side == 1 {
                    fb *= 0.5;
                }
                side = 1;
            }
            if (b - a) <= 1e-15 * b {
                return Some(0.5 * (a + b));
            }
        }
        Some(0.5 * (a + b))
    }

    fn golden(&self, mut a: f64, mut b: f64) -> Option<f64> {
        let r = 0.5 * (5f64.sqrt() - 1.0);
        let f = |n: f64| self.eval(n).map(|e| e.sse);
        let mut c = b - r * (b - a);
        let mut d = a + r * (b - a);
        let (mut fc, mut fd) = (f(c)?, f(d)?);
        for _ in 0..200 {
            if (b - a) <= 1e-13 * b {
                break;
            }
            if fc < fd {
                b = d;
                d = c;
                fd = fc;
                c = b - r * (b - a);
                fc = f(c)?;
            } else {
                a = c;
                c = d;
                fc = fd;
                d = a + r * (b - a);
                fd = f(d)?;
            }
        }
        Some(0.5 * (a + b))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Measuring-tube geometry of the tube-data tests: d = 4 mm, l = 2 m.
    const D_M: f64 = 0.004;
    const L_M: f64 = 2.0;

    /// Exact Herschel–Bulkley tube law (docs/DEVICES.md §1): flow `Q`, m³/s,
    /// at wall shear stress `tau_w`, zero while `τ_w ≤ τ_y`.
    fn tube_flow_m3_s(tau_w: f64, ty: f64, k: f64, n: f64) -> f64 {
        if tau_w <= ty {
            return 0.0;
        }
        let r = 0.5 * D_M;
        let m = 1.0 / n;
        let e = tau_w - ty;
        std::f64::consts::PI * r.powi(3) * e.powf(1.0 + m) / (k.powf(m) * tau_w.powi(3))
            * (e * e / (3.0 + m) + 2.0 * ty * e / (2.0 + m) + ty * ty / (1.0 + m))
    }

    /// `(τ_w, γ̇_a)` of `steps` pressure steps with `τ_w` over 1.25–5 τ_y,
    /// geometrically (`geometric`) or evenly spaced, through `Δp` and `Q` as a
    /// station measures them.
    fn tube_steps(ty: f64, k: f64, n: f64, steps: usize, geometric: bool) -> (Vec<f64>, Vec<f64>) {
        let (t0, t1) = (1.25 * ty, 5.0 * ty);
        let mut taus = Vec::new();
        let mut rates = Vec::new();
        for i in 0..steps {
            let f = i as f64 / (steps - 1) as f64;
            let tau_w = if geometric {
                t0 * (t1 / t0).powf(f)
            } else {
                t0 + (t1 - t0) * f
            };
            let dp = 4.0 * L_M * tau_w / D_M;
            let q = tube_flow_m3_s(dp * D_M / (4.0 * L_M), ty, k, n);
            taus.push(dp * D_M / (4.0 * L_M));
            rates.push(32.0 * q / (std::f64::consts::PI * D_M.powi(3)));
        }
        (taus, rates)
    }

    fn hb(ty: f64, k: f64, n: f64, rate: f64) -> f64 {
        ty + k * rate.powf(n)
    }

    #[test]
    fn stage2_recovers_exact_rheogram() {
        let (ty, k, n) = (5.0, 0.3, 0.6);
        for pts in [3usize, 6, 12] {
            let rates: Vec<f64> = (0..pts)
                .map(|i| 5.0 * 200f64.powf(i as f64 / (pts - 1) as f64))
                .collect();
            let taus: Vec<f64> = rates.iter().map(|&g| hb(ty, k, n, g)).collect();
            let f = fit_rheogram(&rates, &taus).expect("fit");
            assert!((f.yield_stress_pa - ty).abs() < 1e-6, "{pts}: {f:?}");
            assert!((f.consistency_k_pa_sn - k).abs() < 1e-6, "{pts}: {f:?}");
            assert!((f.flow_behaviour_n - n).abs() < 1e-6, "{pts}: {f:?}");
        }
    }

    #[test]
    fn stage2_recovers_other_exact_fluids() {
        for (ty, k, n) in [(0.0, 0.5, 0.45), (12.0, 0.02, 1.0), (3.0, 0.001, 1.6)] {
            let rates: Vec<f64> = (0..8).map(|i| 5.0 * 2.1f64.powi(i)).collect();
            let taus: Vec<f64> = rates.iter().map(|&g| hb(ty, k, n, g)).collect();
            let f = fit_rheogram(&rates, &taus).expect("fit");
            assert!((f.yield_stress_pa - ty).abs() < 1e-6, "{f:?}");
            assert!((f.consistency_k_pa_sn / k - 1.0).abs() < 1e-6, "{f:?}");
            assert!((f.flow_behaviour_n - n).abs() < 1e-6, "{f:?}");
        }
    }

    #[test]
    fn bingham_recovers_exact_line() {
        let rates = [5.0, 10.0, 170.0, 340.0, 511.0, 1022.0];
        let taus: Vec<f64> = rates.iter().map(|g| 7.0 + 0.025 * g).collect();
        let f = fit_bingham(&rates, &taus).expect("fit");
        assert!((f.yield_stress_pa - 7.0).abs() < 1e-9);
        assert!((f.consistency_k_pa_sn - 0.025).abs() < 1e-12);
        assert_eq!(f.flow_behaviour_n, 1.0);
    }

    /// The peer's real accuracy on exact tube data: the errors come from the
    /// quadratic `n'` of stage 1 (the HB tube curve is not a parabola in
    /// log–log) and are reported, not tuned away. Asserted bounds are loose.
    #[test]
    fn pipe_steps_accuracy_on_exact_tube_data() {
        let fluids = [
            (5.0, 0.3, 0.6),
            (5.0, 0.08, 0.8),
            (5.0, 0.025, 1.0),
            (10.0, 0.3, 0.6),
            (10.0, 0.08, 0.8),
            (10.0, 0.025, 1.0),
            (15.0, 0.3, 0.6),
            (15.0, 0.08, 0.8),
            (15.0, 0.025, 1.0),
        ];
        eprintln!(
            "spacing steps  τy/Pa  K/Pa·sⁿ  n    | γ̇w max|rel err| | τy fit/Pa  τy rel err | n fit   n err  | μ511 rel err"
        );
        let mut worst = [0.0f64; 3];
        let mut failures = Vec::new();
        for geometric in [true, false] {
            for steps in [4usize, 8] {
                for &(ty, k, n) in &fluids {
                    let (taus, rates_a) = tube_steps(ty, k, n, steps, geometric);
                    let (wall, _) = rabinowitsch_wall_rates(&taus, &rates_a).expect("stage 1");
                    let wall_err = wall
                        .iter()
                        .zip(&taus)
                        .map(|(w, t)| (w / ((t - ty) / k).powf(1.0 / n) - 1.0).abs())
                        .fold(0.0f64, f64::max);
                    let Some(f) = fit_pipe_steps(&taus, &rates_a) else {
                        eprintln!(
                            "{:<7} {steps:>5}  {ty:>5.1}  {k:>6.3}  {n:>4.2} | {wall_err:>17.3} | no fit (stage-2 optimum outside n ∈ [{N_MIN}, {N_MAX}])",
                            if geometric { "geom" } else { "even" },
                        );
                        failures.push((geometric, steps, ty, n));
                        continue;
                    };
                    let ty_err = f.yield_stress_pa / ty - 1.0;
                    let n_err = f.flow_behaviour_n - n;
                    let mu_true = hb(ty, k, n, 511.0) / 511.0;
                    let mu_err = f.viscosity_pa_s(511.0) / mu_true - 1.0;
                    eprintln!(
                        "{:<7} {steps:>5}  {ty:>5.1}  {k:>6.3}  {n:>4.2} | {wall_err:>17.3} | {:>9.3}  {ty_err:>+10.3} | {:>6.3} {n_err:>+6.3} | {mu_err:>+12.4}",
                        if geometric { "geom" } else { "even" },
                        f.yield_stress_pa,
                        f.flow_behaviour_n
                    );
                    for (w, e) in worst.iter_mut().zip([ty_err, n_err, mu_err]) {
                        *w = w.max(e.abs());
                    }
                }
            }
        }
        eprintln!(
            "worst |τy rel err| {:.3}, |n err| {:.3}, |μ511 rel err| {:.4}; no fit: {failures:?}",
            worst[0], worst[1], worst[2]
        );
        // Generous bounds on what is measured above (worst 1.60, 0.41, 0.125),
        // not targets: the quadratic n' is poor at the step nearest the yield
        // stress, where the wall-rate correction (3n'+1)/(4n') is largest.
        assert!(
            worst[0] < 2.0 && worst[1] < 0.5 && worst[2] < 0.2,
            "{worst:?}"
        );
        // Eight steps always give a fit; with four evenly spaced steps a
        // Bingham fluid's corrected rheogram asks for n below the range.
        assert!(failures
            .iter()
            .all(|&(_, steps, _, n)| steps == 4 && n == 1.0));
    }

    /// Without a yield stress the tube curve is a straight line in log–log,
    /// the quadratic's `n'` is exact and the peer recovers the fluid.
    #[test]
    fn pipe_steps_exact_for_power_law() {
        let (k, n) = (0.3, 0.6);
        let taus: Vec<f64> = (0..5).map(|i| 2.0 * 1.5f64.powi(i)).collect();
        let rates_a: Vec<f64> = taus
            .iter()
            .map(|&t| 32.0 * tube_flow_m3_s(t, 0.0, k, n) / (std::f64::consts::PI * D_M.powi(3)))
            .collect();
        let f = fit_pipe_steps(&taus, &rates_a).expect("fit");
        assert!(f.yield_stress_pa.abs() < 1e-6, "{f:?}");
        assert!((f.consistency_k_pa_sn - k).abs() < 1e-6, "{f:?}");
        assert!((f.flow_behaviour_n - n).abs() < 1e-6, "{f:?}");
    }

    #[test]
    fn garbage_never_panics() {
        let nan = f64::NAN;
        let inf = f64::INFINITY;
        let cases: Vec<(Vec<f64>, Vec<f64>)> = vec![
            (vec![], vec![]),
            (vec![1.0], vec![2.0]),
            (vec![1.0, 2.0], vec![1.0, 2.0, 3.0]),
            (vec![nan; 5], vec![nan; 5]),
            (vec![1.0, nan, 3.0, 4.0], vec![2.0, 3.0, inf, 5.0]),
            (vec![-1.0, -2.0, -3.0], vec![1.0, 2.0, 3.0]),
            (vec![0.0, 0.0, 0.0, 0.0], vec![1.0, 2.0, 3.0, 4.0]),
            (
                vec![10.0, 10.0, 10.0, 20.0, 20.0],
                vec![5.0, 6.0, 7.0, 8.0, 9.0],
            ),
            (vec![10.0; 6], vec![5.0; 6]),
            (vec![1.0, 2.0, 3.0, 4.0], vec![5.0, 5.0, 5.0, 5.0]),
            (vec![1.0, 2.0, 3.0, 4.0], vec![9.0, 7.0, 5.0, 3.0]),
            (
                vec![1e-300, 1e-200, 1e300, 1e308],
                vec![1e308, 1e-300, 1e300, 1.0],
            ),
            (
                vec![f64::MIN_POSITIVE, 1.0, f64::MAX],
                vec![1.0, f64::MAX, 2.0],
            ),
            (vec![1.0, 1.0 + 1e-15, 1.0 + 2e-15], vec![1.0, 2.0, 3.0]),
            (
                vec![3.0, 1.0, 2.0, 2.0, 3.0, 1.0],
                vec![4.0, 9.0, 1.0, 7.0, 2.0, 8.0],
            ),
            (
                vec![-inf, inf, nan, 1.0, 2.0],
                vec![1.0, 2.0, 3.0, -4.0, 5.0],
            ),
        ];
        for (a, b) in &cases {
            for f in [
                fit_rheogram(a, b),
                fit_rheogram(b, a),
                fit_pipe_steps(a, b),
                fit_pipe_steps(b, a),
                fit_bingham(a, b),
            ]
            .into_iter()
            .flatten()
            {
                assert!(f.is_finite(), "{a:?} {b:?}: {f:?}");
                assert!(f.consistency_k_pa_sn > 0.0, "{a:?} {b:?}: {f:?}");
            }
        }
        // Pseudo-random mixtures of ordinary, extreme and non-finite values.
        let pool = [
            nan,
            inf,
            -inf,
            0.0,
            -0.0,
            -1.0,
            1e-310,
            1e-30,
            0.5,
            1.0,
            3.0,
            17.0,
            511.0,
            1e6,
            1e154,
            1e300,
            f64::MAX,
        ];
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for _ in 0..3000 {
            let len = (next() % 9) as usize;
            let mut draw = || {
                let r = next();
                if r % 3 == 0 {
                    pool[(r >> 8) as usize % pool.len()]
                } else {
                    ((r >> 11) as f64 / (1u64 << 53) as f64) * 100.0
                }
            };
            let a: Vec<f64> = (0..len).map(|_| draw()).collect();
            let b: Vec<f64> = (0..len).map(|_| draw()).collect();
            for f in [
                fit_rheogram(&a, &b),
                fit_pipe_steps(&a, &b),
                fit_bingham(&a, &b),
            ]
            .into_iter()
            .flatten()
            {
                assert!(f.is_finite() && f.consistency_k_pa_sn > 0.0, "{a:?} {b:?}");
            }
        }
        // Too few usable points or distinct rates: None.
        assert!(fit_rheogram(&[1.0, 2.0], &[3.0, 4.0]).is_none());
        assert!(fit_rheogram(&[10.0, 10.0, 20.0, 20.0], &[5.0, 6.0, 7.0, 8.0]).is_none());
        assert!(fit_pipe_steps(&[nan, 1.0, 2.0], &[1.0, 2.0, 3.0]).is_none());
    }

    #[test]
    fn skips_unusable_steps() {
        let (ty, k, n) = (5.0, 0.3, 0.6);
        let mut rates: Vec<f64> = (0..6).map(|i| 5.0 * 2.5f64.powi(i)).collect();
        let mut taus: Vec<f64> = rates.iter().map(|&g| hb(ty, k, n, g)).collect();
        rates.extend([f64::NAN, -3.0, 0.0]);
        taus.extend([10.0, 10.0, 4.0]);
        let f = fit_rheogram(&rates, &taus).expect("fit");
        assert!((f.flow_behaviour_n - n).abs() < 1e-6, "{f:?}");
    }
}
