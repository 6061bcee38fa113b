//! Levenberg–Marquardt for the small bounded least-squares problems of the
//! fits that have no closed form (the velocity profile's, the concentric
//! cylinders'): at most [`P`] parameters, some held fixed by the law, a
//! central-difference Jacobian, bounds by projection.
//!
//! Owns the iteration and the numeric normal equations; the problem owns
//! its residuals, steps and bounds. Pure; no state between calls.

use crate::tube_fit::{self, P};

/// A weighted least-squares problem over `P` parameters.
pub(crate) trait LeastSquares {
    /// How many residuals.
    fn points(&self) -> usize;
    /// Weighted residual of point `i` under `th` (data minus model over σ).
    fn residual(&self, th: &[f64; P], i: usize) -> f64;
    /// Steps of the central differences, per parameter.
    fn steps(&self, th: &[f64; P]) -> [f64; P];
    /// Bring `th` into the bounds (a parameter that is not free to its
    /// fixed value).
    fn project(&self, th: &mut [f64; P], free: &[bool; P]);

    /// Stop when an accepted step lowers χ² by less than this fraction.
    fn tolerance(&self) -> f64 {
        1e-12
    }

    /// Σ residual².
    fn chi2(&self, th: &[f64; P]) -> f64 {
        (0..self.points())
            .map(|i| self.residual(th, i).powi(2))
            .sum()
    }

    /// `JᵀJ` and `−Jᵀr` over the free parameters `idx` (compact order), `J`
    /// the residuals' derivatives by central differences.
    fn normal_equations(&self, th: &[f64; P], idx: &[usize]) -> ([[f64; P]; P], [f64; P]) {
        let hstep = self.steps(th);
        let mut a = [[0.0; P]; P];
        let mut g = [0.0; P];
        for i in 0..self.points() {
            let mut row = [0.0; P];
            for (p, &j) in idx.iter().enumerate() {
                let (mut hi, mut lo) = (*th, *th);
                hi[j] += hstep[j];
                lo[j] -= hstep[j];
                row[p] = (self.residual(&hi, i) - self.residual(&lo, i)) / (2.0 * hstep[j]);
            }
            let r = self.residual(th, i);
            for p in 0..idx.len() {
                g[p] -= row[p] * r;
                for q in 0..idx.len() {
                    a[p][q] += row[p] * row[q];
                }
            }
        }
        (a, g)
    }
}

/// The free parameters' indices.
pub(crate) fn free_index(free: &[bool; P]) -> Vec<usize> {
    (0..P).filter(|&j| free[j]).collect()
}

/// Minimise from `start` over the free parameters: the parameters and χ²
/// at the optimum, `None` with no more points than free parameters or a
/// χ² that is not finite at the start.
pub(crate) fn minimise<D: LeastSquares>(
    d: &D,
    start: [f64; P],
    free: &[bool; P],
) -> Option<([f64; P], f64)> {
    let idx = free_index(free);
    let np = idx.len();
    if d.points() <= np {
        return None;
    }
    let mut th = start;
    d.project(&mut th, free);
    let mut c = d.chi2(&th);
    if !c.is_finite() {
        return None;
    }
    let mut lambda = 1e-3;
    for _ in 0..200 {
        let (a, g) = d.normal_equations(&th, &idx);
        let mut accepted = None;
        for _ in 0..40 {
            let Some(next) = bounded_step(d, &th, &a, &g, &idx, lambda, free) else {
                lambda *= 4.0;
                continue;
            };
            let cn = d.chi2(&next);
            if cn.is_finite() && cn < c {
                accepted = Some((next, cn));
                lambda = (lambda / 3.0).max(1e-12);
                break;
            }
            lambda *= 4.0;
        }
        let Some((next, cn)) = accepted else { break };
        let gain = c - cn;
        th = next;
        c = cn;
        if gain <= d.tolerance() * c + 1e-300 {
            break;
        }
    }
    Some((th, c))
}

/// The damped step from `th`, projected into the bounds. A parameter the
/// step would push through its bound is held there and the step solved
/// again over the others: projecting the full step instead lets the held
/// parameter's pull bend the rest, and the fit crawls along the bound.
fn bounded_step<D: LeastSquares>(
    d: &D,
    th: &[f64; P],
    a: &[[f64; P]; P],
    g: &[f64; P],
    idx: &[usize],
    lambda: f64,
    free: &[bool; P],
) -> Option<[f64; P]> {
    let solve_over = |keep: &[usize]| -> Option<[f64; P]> {
        // `keep` holds positions in `idx` (the compact order of `a`, `g`).
        let k = keep.len();
        let mut sub = [[0.0; P]; P];
        let mut rhs = [0.0; P];
        for (p, &ip) in keep.iter().enumerate() {
            rhs[p] = g[ip];
            for (q, &iq) in keep.iter().enumerate() {
                sub[p][q] = a[ip][iq];
            }
            sub[p][p] += lambda * a[ip][ip].max(1e-300);
        }
        let step = tube_fit::solve_spd(sub, rhs, k)?;
        let mut next = *th;
        for (p, &ip) in keep.iter().enumerate() {
            next[idx[ip]] += step[p];
        }
        Some(next)
    };
    let all: Vec<usize> = (0..idx.len()).collect();
    let raw = solve_over(&all)?;
    let mut projected = raw;
    d.project(&mut projected, free);
    let held: Vec<usize> = all
        .iter()
        .copied()
        .filter(|&p| projected[idx[p]] != raw[idx[p]] && projected[idx[p]] == th[idx[p]])
        .collect();
    if held.is_empty() {
        return Some(projected);
    }
    let keep: Vec<usize> = all.into_iter().filter(|p| !held.contains(p)).collect();
    if keep.is_empty() {
        return Some(projected);
    }
    let mut next = solve_over(&keep)?;
    d.project(&mut next, free);
    Some(next)
}

/// `gᵀ C g` over the free parameters (compact order of `cov`); a zero
/// gradient component leaves out its row and column (which may be
/// infinite: a parameter the data cannot tell).
pub(crate) fn quad(cov: &[[f64; P]; P], idx: &[usize], g: &[f64; P]) -> f64 {
    let mut v = 0.0;
    for (p, &jp) in idx.iter().enumerate() {
        for (q, &jq) in idx.iter().enumerate() {
            if g[jp] != 0.0 && g[jq] != 0.0 {
                v += g[jp] * cov[p][q] * g[jq];
            }
        }
    }
    v
}
