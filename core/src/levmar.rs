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
            let mut damped = a;
            for p in 0..np {
                damped[p][p] += lambda * a[p][p].max(1e-300);
            }
            let Some(step) = tube_fit::solve_spd(damped, g, np) else {
                lambda *= 4.0;
                continue;
            };
            let mut next = th;
            for (p, &j) in idx.iter().enumerate() {
                next[j] += step[p];
            }
            d.project(&mut next, free);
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
        if gain <= 1e-12 * c + 1e-300 {
            break;
        }
    }
    Some((th, c))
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
