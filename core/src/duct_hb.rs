//! Fully developed laminar flow of a Herschel–Bulkley fluid,
//! `τ = τy + M γ̇ⁿ` (rigid where the stress is at most `τy`), in a
//! rectangular duct `h × b` (`h ≤ b`, `α = h/b`): the yield-stress version of
//! `duct.rs` for the helical-channel station (DEVICES.md §2).
//!
//! With `G = |∂p/∂x|` and the yield number `Y = τy/(G h)`, the flow is
//! `Q = h³ (G h / M)^(1/n) F(n, α, Y)`, where `F` is the flux of the
//! dimensionless problem whose solution `f` minimises the convex, non-smooth
//! energy `J(f) = ∫ |∇f|^(n+1)/(n+1) + Y |∇f| − f` on `[0,1] × [0,1/α]`,
//! `f = 0` on the walls. `F(n, α, 0)` is `duct.rs`'s power-law `F(n, α)`.
//! This module owns `F`, the critical yield number beyond which nothing
//! flows, and a table of `F` over `(n, Y)` for one aspect ratio.
//!
//! - **No flow**: `F = 0` exactly when `Y ≥ Y_c(α)`, the inverse Cheeger
//!   constant of the section (Mosolov & Miasnikov); for a rectangle it is
//!   closed-form ([`critical_yield_number`]; `1/(2 + √π) ≈ 0.26508` for the
//!   square), and [`flux_hb`] answers "no flow" from it without solving.
//! - **Discretisation**: as in `duct.rs`: P1 elements on a wall-clustered
//!   tensor grid of one quarter of the section, each rectangle split both
//!   ways and averaged.
//! - **Regularisation** (method (b), not an augmented Lagrangian):
//!   `|∇f|² → |∇f|² + ε²` in both terms, so the energy is smooth and strictly
//!   convex and Newton's method applies. `ε` runs down by decades from the
//!   shear-rate scale `s₀ = ((1 − Y/Y_c)/2)^(1/n)` to `ε_f = 1e-6 s₀`. On the
//!   discrete problem the flux is linear in `ε` to high accuracy (`F(ε) ≈
//!   F(0) + aε`; measured: the flux changes tenfold less per decade), so each
//!   grid's flux is extrapolated linearly from `10 ε_f` and `ε_f` to `ε = 0`;
//!   the regularisation error is how far that is from the same
//!   extrapolation one decade earlier (typically 1e-7–3e-5 relative, the
//!   largest for small `n` near `Y_c`). The finest grid stops at
//!   `ε_m = 100 ε_f` and takes the `ε` correction of the two coarser grids
//!   extrapolated in the grid; the size of that extrapolation is added.
//! - **Iteration**: Newton on the regularised energy with backtracking (it
//!   cannot diverge on a convex energy), the sparse Hessian factorised by
//!   `faer`'s supernodal Cholesky with its symbolic factorisation reused;
//!   each finer grid starts from the prolonged coarser solutions, stage by
//!   stage.
//! - **Grid error**: three nested grids `c, 2c, 4c` give an observed order
//!   and a Richardson-extrapolated flux, with an estimate (difference of the
//!   two second-order extrapolations / 3, plus the distance of the
//!   observed-order value from the second-order one). The yield surface cuts
//!   the elements differently on every grid, so the grid error is not a
//!   smooth function of the cell size (worst for `n > 1`, where `f` is only
//!   `C^{1,1/n}` across the yield surface) and one family's estimate can be
//!   fooled. So at least two non-nested families (`c` and `c + 4` cells) are
//!   solved and their disagreement enters the estimate: the grid error is
//!   the largest of the two families' estimates and their spread.
//!
//! The error estimate returned is grid + regularisation. A solve that does
//! not converge, or whose estimate exceeds the tolerance (default `1e-4`),
//! is an error, never a number. Near `Y_c` the flux vanishes like a power of
//! `Y_c − Y` and its *relative* error grows without bound: such requests are
//! refused, not answered (at `α = 1`, `n = 1` the default options refuse at
//! `0.97 Y_c`). Measured: at `Y = 0` the estimate is 1e-6–6e-6 against an
//! actual error of 1e-7–5e-7 (exact Newtonian series); for `Y > 0`,
//! against a solve with four times the cells, the single-family estimates
//! were 2–30 times the actual error except for `n ≈ 1.5`, where the scatter
//! between grids (1e-4–2e-4) was missed by some single families: hence the
//! second family.
//!
//! [`HbFluxTable`] holds `L = ln(F/F_slot) − (1 + 1/n) ln(1 − Y/Y_c)` as a
//! 6 × 6 tensor Chebyshev interpolant in `(ln n, Y/Y_c)` over
//! `n ∈ [0.3, 1.2]`, `Y ∈ [0, 0.6 Y_c]`; the `ln(1 − Y/Y_c)` term takes out
//! most of the vanishing of the flux at `Y_c` (it is exact for the slot,
//! where `F ∝ (1/2 − Y)^(1+1/n)` near the critical yield number). The range
//! is what the node solves reach `1e-4` on in seconds: beyond `n ≈ 1.2` or
//! `0.6 Y_c` the grid scatter needs much finer grids. The node solves try
//! families `c = 10, 14, …, 22` and, where no pair meets `1e-4`, retry up to
//! `c = 50` (`retry_max_coarse_cells`); each node starts at the pair its
//! lower-`Y` neighbour needed. The hard corner is `n ≳ 1`, `Y ≳ 0.5 Y_c`
//! of slender sections: at `α = 0.25` the families up to 22 scatter by
//! 2–5e-4 there, those from 26 to 38 agree to 3–5e-5; `α = 0.1` needs
//! families beyond 38. Measured on the
//! 2-core Xeon VM (Debian 12, Rust 1.95; the test profile: opt-level 1,
//! `faer` at 3, two threads):
//!
//! | `α` | node estimates | off-node vs fresh solves | build |
//! |---|---|---|---|
//! | 1 | ≤ 6.5e-5 | — | 3.7 s |
//! | 0.7 | ≤ 5.0e-5 | — | 9 s |
//! | 0.5 | ≤ 8.0e-5 | ≤ 2.2e-5 (8 points) | 11–15 s |
//! | 0.35 | ≤ 9.9e-5 | — | 39 s |
//! | 0.25 (default channel) | ≤ 9.4e-5 | ≤ 6.4e-5 (4 points) | 37 s |
//! | 0.2 | ≤ 7.5e-5 | — | 56 s |
//! | 0.15 | ≤ 9.7e-5 | — | 54 s |
//! | 0.1 | ≤ 8.9e-5 | — | 93 s |
//!
//! Below `α = 0.1` it is not checked.
//!
//! Evaluated with both derivatives in under 0.1 µs.

use crate::duct_grid::{cell_operators, dot4, Grid, Pattern};
use faer::prelude::Solve;
use faer::sparse::linalg::solvers::Llt;
use faer::sparse::SparseColMat;
use faer::Side;
use std::f64::consts::PI;

/// Smallest verified flow behaviour index of [`flux_hb`].
pub const N_MIN: f64 = 0.2;
/// Largest verified flow behaviour index of [`flux_hb`].
pub const N_MAX: f64 = 2.0;
/// Smallest verified aspect ratio `h/b`.
pub const ALPHA_MIN: f64 = 0.05;
/// Largest aspect ratio (square).
pub const ALPHA_MAX: f64 = 1.0;
/// Smallest `n` of [`HbFluxTable`].
pub const TABLE_N_MIN: f64 = 0.3;
/// Largest `n` of [`HbFluxTable`].
pub const TABLE_N_MAX: f64 = 1.2;
/// [`HbFluxTable`] covers `Y ∈ [0, TABLE_YIELD_FRACTION · Y_c(α)]`.
pub const TABLE_YIELD_FRACTION: f64 = 0.6;
/// Chebyshev nodes of [`HbFluxTable`] in `n`.
pub const TABLE_NODES_N: usize = 6;
/// Chebyshev nodes of [`HbFluxTable`] in `Y`.
pub const TABLE_NODES_Y: usize = 6;

/// Why no flux was returned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DuctHbError {
    /// `n`, `α` or `Y` outside the range the solver (or table) is verified on.
    #[error("{what} = {value} outside the verified range {min}..={max}")]
    OutOfRange {
        /// `n`, `alpha` or `yield_number`.
        what: &'static str,
        /// The value asked for.
        value: f64,
        /// Lower limit.
        min: f64,
        /// Upper limit.
        max: f64,
    },
    /// Newton's method did not converge on one grid.
    #[error("duct solve did not converge (n = {n}, α = {alpha}, Y = {yield_number}, {cells} cells across, {iterations} iterations)")]
    NotConverged {
        /// Flow index.
        n: f64,
        /// Aspect ratio.
        alpha: f64,
        /// Yield number.
        yield_number: f64,
        /// Cells across the half height.
        cells: usize,
        /// Iterations spent.
        iterations: usize,
    },
    /// The error estimate exceeds the tolerance.
    #[error("Herschel–Bulkley duct flux not converged: estimated relative error {estimate:.2e} (grid {grid:.1e}, regularisation {regularisation:.1e}) > {tolerance:.1e}")]
    NotAccurate {
        /// Relative error estimate (grid + regularisation).
        estimate: f64,
        /// Grid part.
        grid: f64,
        /// Regularisation part.
        regularisation: f64,
        /// Tolerance.
        tolerance: f64,
    },
    /// The sparse factorisation failed (the Hessian lost definiteness).
    #[error("linear solve failed: {0}")]
    Linear(String),
}

fn check(what: &'static str, value: f64, min: f64, max: f64) -> Result<(), DuctHbError> {
    if value.is_finite() && (min - 1e-12..=max + 1e-12).contains(&value) {
        Ok(())
    } else {
        Err(DuctHbError::OutOfRange {
            what,
            value,
            min,
            max,
        })
    }
}

/// Critical yield number `Y_c(α)` of the section `[0,1] × [0,1/α]`: flow
/// needs `Y < Y_c`. It is `1/h(Ω)`, with `h(Ω) = min |∂A|/|A|` the Cheeger
/// constant, whose minimiser for a rectangle `a × b` is the rectangle with its
/// corners rounded by quarter circles of radius `1/h`; that gives
/// `ab h² − 2(a+b) h + 4 − π = 0`, so
/// `h = (4 − π)/(a + b − sqrt((a − b)² + πab))`
/// (`Y_c = 1/(2 + √π) ≈ 0.26508` for the square, `→ 1/2` for the slot).
pub fn critical_yield_number(alpha: f64) -> f64 {
    let (a, b) = (1.0, 1.0 / alpha);
    (a + b - ((a - b) * (a - b) + PI * a * b).sqrt()) / (4.0 - PI)
}

/// Flux of the power-law slot of height 1 and width `1/α` (no side walls),
/// `(1/α)(2n/(2n+1)) 2^(−(2n+1)/n)`: the table's reference scale.
pub fn slot_flux(n: f64, alpha: f64) -> f64 {
    crate::duct::slot_flux(n, alpha)
}

/// The Herschel–Bulkley solver's grid: [`Grid::new`] with the last
/// near-wall cell width rounded as this solver always has.
fn new_grid(alpha: f64, cells: usize) -> Grid {
    Grid::new(alpha, cells, (0.5 + 0.25 * PI) / 2.0)
}

/// The regularised energy density `φ(S) = S^((n+1)/2)/(n+1) + Y S^(1/2)`,
/// `S = |∇f|² + ε²`.
struct Problem<'a> {
    g: &'a Grid,
    weights: Vec<f64>,
    n: f64,
    yield_number: f64,
}

impl Problem<'_> {
    fn energy(&self, f: &[f64], eps: f64) -> f64 {
        let eps2 = eps * eps;
        let (g, n, y) = (self.g, self.n, self.yield_number);
        let mut e = 0.0;
        for j in 0..g.nz() {
            for i in 0..g.ny() {
                let (dy, dz) = (g.ys[i + 1] - g.ys[i], g.zs[j + 1] - g.zs[j]);
                let w = dy * dz / 4.0;
                let (_, fl) = self.g.corners(f, i, j);
                for (u, v) in cell_operators(dy, dz) {
                    let (gy, gz) = (dot4(&u, &fl), dot4(&v, &fl));
                    let s = gy * gy + gz * gz + eps2;
                    let root = s.sqrt();
                    e += w * (s.powf(0.5 * (n - 1.0)) * s / (n + 1.0) + y * root);
                }
            }
        }
        e - self.weights.iter().zip(f).map(|(w, x)| w * x).sum::<f64>()
    }

    /// Gradient and Hessian values (in the pattern's slots).
    fn derivatives(&self, f: &[f64], eps: f64, pat: &Pattern, grad: &mut [f64], hess: &mut [f64]) {
        let eps2 = eps * eps;
        let (g, n, y) = (self.g, self.n, self.yield_number);
        for (gr, w) in grad.iter_mut().zip(&self.weights) {
            *gr = -w;
        }
        hess.iter_mut().for_each(|h| *h = 0.0);
        for j in 0..g.nz() {
            for i in 0..g.ny() {
                let (dy, dz) = (g.ys[i + 1] - g.ys[i], g.zs[j + 1] - g.zs[j]);
                let w = dy * dz / 4.0;
                let (idx, fl) = self.g.corners(f, i, j);
                let slots = &pat.cell_slots[i + j * g.ny()];
                for (u, v) in cell_operators(dy, dz) {
                    let (gy, gz) = (dot4(&u, &fl), dot4(&v, &fl));
                    let s = gy * gy + gz * gz + eps2;
                    let power = s.powf(0.5 * (n - 1.0));
                    let inv_root = 1.0 / s.sqrt();
                    // ∇_g φ = μ g; ∇²_g φ = μ I + c g gᵀ.
                    let mu = power + y * inv_root;
                    let c = ((n - 1.0) * power - y * inv_root) / s;
                    let q: [f64; 4] = std::array::from_fn(|k| gy * u[k] + gz * v[k]);
                    for a in 0..4 {
                        if let Some(ka) = idx[a] {
                            grad[ka] += w * mu * q[a];
                        }
                        for b in 0..4 {
                            if let Some(slot) = slots[a][b] {
                                hess[slot] +=
                                    w * (mu * (u[a] * u[b] + v[a] * v[b]) + c * q[a] * q[b]);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// A converged solve on one grid: the solution at the last `ε` and the flux
/// at the end of each `ε` stage.
#[derive(Debug, Clone)]
struct GridSolution {
    f: Vec<f64>,
    stage_fluxes: Vec<f64>,
    /// Solutions at the end of the last (up to) three stages.
    stage_f: Vec<Vec<f64>>,
    iterations: usize,
}

impl GridSolution {
    /// Flux at the last `ε`.
    fn flux(&self) -> f64 {
        self.stage_fluxes.last().copied().unwrap_or(f64::NAN)
    }

    /// Fluxes at the last three `ε` (NaN where fewer stages ran).
    fn last3(&self) -> [f64; 3] {
        let k = self.stage_fluxes.len();
        std::array::from_fn(|i| {
            (k + i)
                .checked_sub(3)
                .and_then(|j| self.stage_fluxes.get(j).copied())
                .unwrap_or(f64::NAN)
        })
    }
}

/// What one grid solve is about.
#[derive(Debug, Clone, Copy)]
struct Case {
    n: f64,
    alpha: f64,
    yield_number: f64,
}

const MAX_NEWTON_PER_STAGE: usize = 80;

/// Newton's method through the `ε` stages on one grid. Each stage starts
/// from a predictor: the previous stage's solution moved by the change
/// between the same two stages on the next coarser grid (`hints`, one
/// prolonged coarse solution per stage), or else by the secant through the
/// two previous stages (the solution is nearly linear in `ε`); the predictor
/// is kept only if it lowers the energy.
fn solve_on_grid(
    case: Case,
    g: &Grid,
    init: Vec<f64>,
    eps_stages: &[f64],
    cells: usize,
    hints: Option<&[Vec<f64>]>,
) -> Result<GridSolution, DuctHbError> {
    let hints = hints.filter(|h| h.len() == eps_stages.len());
    let pat = Pattern::new(g).map_err(DuctHbError::Linear)?;
    let prob = Problem {
        g,
        weights: g.weights(),
        n: case.n,
        yield_number: case.yield_number,
    };
    let nu = g.unknowns();
    let mut f = init;
    let mut grad = vec![0.0; nu];
    let mut hess = vec![0.0; pat.symbolic.row_idx().len()];
    let mut step = vec![0.0; nu];
    let mut trial = vec![0.0; nu];
    let mut iterations = 0;
    let mut stage_fluxes = Vec::with_capacity(eps_stages.len());
    let mut stage_f: Vec<Vec<f64>> = Vec::with_capacity(eps_stages.len());
    let not_converged = |iterations| DuctHbError::NotConverged {
        n: case.n,
        alpha: case.alpha,
        yield_number: case.yield_number,
        cells,
        iterations,
    };
    for (k, &eps) in eps_stages.iter().enumerate() {
        let mut e = prob.energy(&f, eps);
        let predictor: Option<Vec<f64>> = match (hints, k) {
            (_, 0) => None,
            (Some(h), _) => Some((0..nu).map(|i| f[i] + h[k][i] - h[k - 1][i]).collect()),
            (None, 1) => None,
            (None, _) => {
                let r = (eps - eps_stages[k - 1]) / (eps_stages[k - 1] - eps_stages[k - 2]);
                let prev = &stage_f[k - 2];
                Some((0..nu).map(|i| f[i] + r * (f[i] - prev[i])).collect())
            }
        };
        if let Some(p) = predictor {
            let ep = prob.energy(&p, eps);
            if ep < e {
                f = p;
                e = ep;
            }
        }
        let mut converged = false;
        for _ in 0..MAX_NEWTON_PER_STAGE {
            iterations += 1;
            prob.derivatives(&f, eps, &pat, &mut grad, &mut hess);
            let mat = SparseColMat::<usize, f64>::new(pat.symbolic.clone(), hess.clone());
            let llt = Llt::try_new_with_symbolic(pat.llt.clone(), mat.as_ref(), Side::Lower)
                .map_err(|e| DuctHbError::Linear(format!("{e:?}")))?;
            for (s, gr) in step.iter_mut().zip(&grad) {
                *s = -gr;
            }
            llt.solve_in_place(faer::ColMut::from_slice_mut(&mut step));
            // Newton decrement −gᵀδ: twice the predicted energy drop.
            let decrement: f64 = -grad.iter().zip(&step).map(|(a, b)| a * b).sum::<f64>();
            if !decrement.is_finite() {
                return Err(not_converged(iterations));
            }
            let scale = e.abs().max(1e-300);
            if decrement <= 1e-20 * scale {
                converged = true;
                break;
            }
            let at_rounding = decrement <= 1e-12 * scale;
            let mut t = 1.0;
            loop {
                for k in 0..nu {
                    trial[k] = f[k] + t * step[k];
                }
                let et = prob.energy(&trial, eps);
                if et <= e - 1e-4 * t * decrement {
                    std::mem::swap(&mut f, &mut trial);
                    converged = at_rounding && (e - et).abs() <= 1e-14 * scale;
                    e = et;
                    break;
                }
                if t < 1e-10 {
                    if at_rounding {
                        converged = true;
                        break;
                    }
                    return Err(not_converged(iterations));
                }
                t *= 0.5;
            }
            if converged {
                break;
            }
        }
        if !converged {
            return Err(not_converged(iterations));
        }
        stage_fluxes.push(4.0 * prob.weights.iter().zip(&f).map(|(w, x)| w * x).sum::<f64>());
        stage_f.push(f.clone());
    }
    // Keep the last three stages' solutions: the next finer grid's hints.
    let keep = stage_f.len().saturating_sub(3);
    stage_f.drain(..keep);
    Ok(GridSolution {
        f,
        stage_fluxes,
        stage_f,
        iterations,
    })
}

/// A flux with its error estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HbFluxEstimate {
    /// `F(n, α, Y)`, extrapolated in `ε` and in the grid; exactly 0 when
    /// `no_flow`.
    pub flux: f64,
    /// Estimated relative error of `flux` (grid + regularisation parts).
    pub rel_error: f64,
    /// Grid part of `rel_error`.
    pub grid_error: f64,
    /// Regularisation (`ε`) part of `rel_error`.
    pub regularisation_error: f64,
    /// Observed order of grid convergence.
    pub observed_order: f64,
    /// `ε`-extrapolated fluxes on the three grids, coarse to fine.
    pub grid_fluxes: [f64; 3],
    /// Newton iterations in all.
    pub iterations: usize,
    /// `Y ≥ Y_c(α)`: the fluid does not move; `flux` is 0 and exact.
    pub no_flow: bool,
}

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HbSolverOptions {
    /// Cells across the half height on the coarsest of the three grids of
    /// the first attempt.
    pub coarse_cells: usize,
    /// Further families at `+4` cells each are tried up to this many while
    /// the combined estimate is above half the tolerance.
    pub max_coarse_cells: usize,
    /// Beyond `max_coarse_cells`, families are tried up to this many only
    /// while no pair has met the tolerance (and no longer once one is within
    /// half of it): the retry for the few cases whose grid scatter needs
    /// finer grids. At most `max_coarse_cells` means no retry.
    pub retry_max_coarse_cells: usize,
    /// Largest relative error estimate accepted.
    pub tolerance: f64,
}

impl Default for HbSolverOptions {
    fn default() -> Self {
        HbSolverOptions {
            coarse_cells: 8,
            max_coarse_cells: 20,
            retry_max_coarse_cells: 20,
            tolerance: 1e-4,
        }
    }
}

/// Final regularisation relative to the shear-rate scale.
const EPS_FINAL_REL: f64 = 1e-6;

/// Shear-rate scale of the flow: the slot wall rate with the yield stress
/// taken off, `((1 − Y/Y_c)/2)^(1/n)` (floored so it stays positive).
fn shear_scale(n: f64, alpha: f64, yield_number: f64) -> f64 {
    let excess = (1.0 - yield_number / critical_yield_number(alpha)).max(1e-3);
    (0.5 * excess).powf(1.0 / n)
}

fn eps_schedule(s0: f64) -> Vec<f64> {
    let mut v = Vec::new();
    let mut e = s0;
    while e > 1.0001 * EPS_FINAL_REL * s0 {
        v.push(e);
        e *= 0.1;
    }
    v.push(EPS_FINAL_REL * s0);
    v
}

/// `F(n, α, Y)` by three nested grid solves, each extrapolated to `ε = 0`,
/// and Richardson extrapolation in the grid; refined once if the estimate
/// is above half the tolerance. Answers "no flow" (exactly 0) for
/// `Y ≥ Y_c(α)`.
pub fn flux_hb(
    n: f64,
    alpha: f64,
    yield_number: f64,
    opts: HbSolverOptions,
) -> Result<HbFluxEstimate, DuctHbError> {
    check("n", n, N_MIN, N_MAX)?;
    check("alpha", alpha, ALPHA_MIN, ALPHA_MAX)?;
    check("yield_number", yield_number, 0.0, f64::MAX)?;
    if yield_number >= critical_yield_number(alpha) {
        return Ok(HbFluxEstimate {
            flux: 0.0,
            rel_error: 0.0,
            grid_error: 0.0,
            regularisation_error: 0.0,
            observed_order: f64::NAN,
            grid_fluxes: [0.0; 3],
            iterations: 0,
            no_flow: true,
        });
    }
    let case = Case {
        n,
        alpha,
        yield_number,
    };
    adaptive_flux(case, opts, None).map(|(e, _, _)| e)
}

/// Nested-grid solves on two or more grid families until two consecutive
/// families agree.
///
/// The yield surface cuts the elements differently on every grid, so the
/// grid error is not a smooth function of the cell size (most visibly for
/// `n > 1`, where `f` is only `C^{1,1/n}` across the yield surface), and one
/// family's Richardson estimate can be fooled by that scatter. A second
/// family (`c + 4` cells, not nested with the first) exposes it: the error
/// estimate is the larger of the two families' own estimates and their
/// disagreement. Families are tried at `c`, `c + 4`, … up to
/// `max_coarse_cells`, then up to `retry_max_coarse_cells` while no pair
/// meets the tolerance. Returns the estimate, and for the first family of
/// the pair it came from its base-grid solution (a warm start for a
/// neighbour) and its coarse cell count.
fn adaptive_flux(
    case: Case,
    opts: HbSolverOptions,
    warm: Option<&[f64]>,
) -> Result<(HbFluxEstimate, Vec<f64>, usize), DuctHbError> {
    let mut cells = opts.coarse_cells.max(2).next_multiple_of(2);
    // A warm start from a neighbour too far away can stall the first Newton
    // stages; the cold start with full continuation cannot.
    let (mut prev, mut base) = match flux_unchecked(case, cells, warm) {
        Err(DuctHbError::NotConverged { .. }) if warm.is_some() => {
            flux_unchecked(case, cells, None)?
        }
        other => other?,
    };
    let mut best: Option<HbFluxEstimate> = None;
    let mut best_cells = cells;
    let mut best_base = Vec::new();
    loop {
        let first_range = cells + 4 <= opts.max_coarse_cells.max(opts.coarse_cells + 4);
        let met = best.is_some_and(|b| b.rel_error <= opts.tolerance);
        let retry = cells + 4 <= opts.retry_max_coarse_cells && !met;
        if !(first_range || retry) {
            break;
        }
        cells += 4;
        let (est, b) = flux_unchecked(case, cells, None)?;
        let prev_base = std::mem::replace(&mut base, b);
        let spread = ((est.flux - prev.flux) / est.flux).abs();
        let rel_error = est.rel_error.max(prev.rel_error).max(spread);
        // `!(a > b)` so that NaN is never taken as better.
        let combined = HbFluxEstimate {
            rel_error,
            // The spread is a grid effect: book it as such.
            grid_error: rel_error - est.regularisation_error.max(prev.regularisation_error),
            regularisation_error: est.regularisation_error.max(prev.regularisation_error),
            ..est
        };
        let better = match best {
            Some(bst) => rel_error < bst.rel_error,
            None => true,
        };
        if better {
            best = Some(combined);
            best_cells = cells - 4;
            best_base = prev_base;
        }
        if rel_error <= 0.5 * opts.tolerance {
            break;
        }
        prev = est;
    }
    match best {
        Some(est) if est.rel_error <= opts.tolerance => Ok((est, best_base, best_cells)),
        Some(est) => Err(DuctHbError::NotAccurate {
            estimate: est.rel_error,
            grid: est.grid_error,
            regularisation: est.regularisation_error,
            tolerance: opts.tolerance,
        }),
        None => Err(DuctHbError::NotAccurate {
            estimate: f64::NAN,
            grid: f64::NAN,
            regularisation: f64::NAN,
            tolerance: opts.tolerance,
        }),
    }
}

/// The three-grid solve without the tolerance check; returns the estimate and
/// the base-grid solution (a warm start for a neighbouring case).
///
/// The `ε` continuation runs on a base grid of at most 8 cells across; each
/// finer level starts from the prolonged coarser solution and runs the last
/// three stages `100 ε_f, 10 ε_f, ε_f` (Newton from a prolonged solution
/// straight at `ε_f` stalls: the yield term is `|∇f|`-like there).
fn flux_unchecked(
    case: Case,
    coarse_cells: usize,
    warm: Option<&[f64]>,
) -> Result<(HbFluxEstimate, Vec<f64>), DuctHbError> {
    let c = coarse_cells.max(2).next_multiple_of(2);
    let mut base = c;
    while base > 8 && base.is_multiple_of(4) {
        base /= 2;
    }
    let s0 = shear_scale(case.n, case.alpha, case.yield_number);
    let eps = eps_schedule(s0);
    // The schedule has at least three stages: s0 down to 1e-6 s0 by decades.
    let last3 = &eps[eps.len() - 3..];
    let last5 = &eps[eps.len().saturating_sub(5)..];
    // ε_m = 100 ε_f, where the finest grid stops.
    let first1 = &eps[eps.len() - 3..eps.len() - 2];
    let first1_long = &eps[eps.len().saturating_sub(5)..eps.len() - 2];
    let base_grid = new_grid(case.alpha, base);
    let (init, stages): (Vec<f64>, &[f64]) = match warm {
        Some(w) if w.len() == base_grid.unknowns() => (w.to_vec(), last3),
        _ => {
            let scale = (1.0 - case.yield_number / critical_yield_number(case.alpha))
                .max(0.0)
                .powf(1.0 + 1.0 / case.n);
            (base_grid.slot_guess(case.n, scale), &eps[..])
        }
    };
    let s_base = solve_on_grid(case, &base_grid, init, stages, base, None)?;
    let base_warm = s_base.f.clone();
    let mut iterations = s_base.iterations;
    let (mut grid, mut sol, mut cells) = (base_grid, s_base, base);
    // F(ε) ≈ F(0) + aε: each level's flux extrapolated linearly from its
    // last two stages (ratio 10); the remainder is bounded by how far that is
    // from the extrapolation of the two stages before.
    // Per Richardson level: the flux extrapolated to ε = 0 and its ε
    // correction from ε_m = 100 ε_f.
    let mut fluxes = Vec::with_capacity(3);
    let mut corrections = Vec::with_capacity(2);
    let mut regularisation_error: f64 = 0.0;
    let mut correction_error = 0.0;
    let mut take = |sol: &GridSolution, fluxes: &mut Vec<f64>, corrections: &mut Vec<f64>| {
        let [f100, f10, f1] = sol.last3();
        let ext_fine = f1 + (f1 - f10) / 9.0;
        let ext_coarse = f10 + (f10 - f100) / 9.0;
        regularisation_error = regularisation_error.max(((ext_fine - ext_coarse) / ext_fine).abs());
        fluxes.push(ext_fine);
        corrections.push(ext_fine - f100);
    };
    if cells == c {
        take(&sol, &mut fluxes, &mut corrections);
    }
    while cells < 4 * c {
        let finer = new_grid(case.alpha, 2 * cells);
        let finest = 2 * cells == 4 * c;
        let hints: Vec<Vec<f64>> = sol
            .stage_f
            .iter()
            .map(|f| finer.prolong(&grid, f))
            .collect();
        let init = hints
            .first()
            .cloned()
            .unwrap_or_else(|| finer.prolong(&grid, &sol.f));
        let (stages, hints) = if finest {
            (first1, None)
        } else {
            (last3, Some(&hints[..]))
        };
        let s = match solve_on_grid(case, &finer, init, stages, 2 * cells, hints) {
            // Rarely the prolonged solution is too far off; from the
            // solution at ε_f and two more decades of ε it converged.
            Err(DuctHbError::NotConverged { .. }) => {
                let init = finer.prolong(&grid, &sol.f);
                let stages = if finest { first1_long } else { last5 };
                solve_on_grid(case, &finer, init, stages, 2 * cells, None)?
            }
            other => other?,
        };
        iterations += s.iterations;
        cells *= 2;
        grid = finer;
        sol = s;
        if finest {
            // The finest grid stops at ε_m; its ε correction is the two
            // coarser levels' corrections extrapolated in the grid (second
            // order), with the size of that extrapolation as its error.
            // Levels c and 2c (both coarser than 4c) have each pushed one.
            let (d0, d1) = (corrections[0], corrections[1]);
            let d2 = d1 + (d1 - d0) / 3.0;
            let f = sol.flux() + d2;
            correction_error = ((d1 - d0) / 3.0 / f).abs();
            fluxes.push(f);
        } else if cells >= c {
            take(&sol, &mut fluxes, &mut corrections);
        }
    }
    let regularisation_error = regularisation_error + correction_error;
    let (f0, f1, f2) = (fluxes[0], fluxes[1], fluxes[2]);
    let ratio = (f0 - f1) / (f1 - f2);
    // Observed order; clamped so a noisy ratio cannot blow up the
    // extrapolation (the estimate then shows the trouble).
    let p = if ratio.is_finite() && ratio > 1.0 {
        ratio.log2().clamp(1.0, 3.0)
    } else {
        1.0
    };
    let extrapolated = f2 + (f2 - f1) / (2f64.powf(p) - 1.0);
    // Grid error of the extrapolated value: the second-order extrapolations
    // of the coarse and the fine pair, e1 and e2, differ by about 3× the
    // error of e2 (next order ≥ 2); add how far the observed-order value is
    // from e2 (the uncertainty in the order).
    let e1 = f1 + (f1 - f0) / 3.0;
    let e2 = f2 + (f2 - f1) / 3.0;
    let grid_error = ((e2 - e1).abs() / 3.0 + (extrapolated - e2).abs()) / extrapolated.abs();
    let est = HbFluxEstimate {
        flux: extrapolated,
        rel_error: grid_error + regularisation_error,
        grid_error,
        regularisation_error,
        observed_order: p,
        grid_fluxes: [f0, f1, f2],
        iterations,
        no_flow: false,
    };
    Ok((est, base_warm))
}

/// Options of the node solves of [`HbFluxTable`] (and of the shipped
/// surface, [`crate::duct_surface`]): the yield numbers up to
/// `0.6 Y_c` need 16–24 cells across the coarse grid for `1e-4`.
pub fn table_solver_options() -> HbSolverOptions {
    HbSolverOptions {
        coarse_cells: 10,
        max_coarse_cells: 22,
        retry_max_coarse_cells: 50,
        tolerance: 1e-4,
    }
}

/// `F(n, α, Y)` for one aspect ratio over `n ∈ [TABLE_N_MIN, TABLE_N_MAX]`,
/// `Y ∈ [0, TABLE_YIELD_FRACTION · Y_c(α)]`: a tensor Chebyshev interpolant of
/// `L = ln(F/F_slot) − (1 + 1/n) ln(1 − Y/Y_c)` in `(ln n, Y/Y_c)`, built
/// once from node solves that each meet `1e-4` and evaluated in well under a
/// microsecond, with the derivatives a Gauss–Newton fit needs.
#[derive(Debug, Clone)]
pub struct HbFluxTable {
    alpha: f64,
    critical: f64,
    /// `coeffs[a * TABLE_NODES_Y + b]` multiplies `T_a(x_n) T_b(x_Y)`
    /// (the `a = 0` and `b = 0` halvings already applied).
    coeffs: Vec<f64>,
    /// Largest relative error estimate of the node solves.
    pub node_error: f64,
    /// Largest magnitude of the coefficients of the highest degree in either
    /// variable (the interpolation error scale of `ln F`).
    pub tail: f64,
}

fn n_to_unit(n: f64) -> f64 {
    let (a, b) = (TABLE_N_MIN.ln(), TABLE_N_MAX.ln());
    (2.0 * n.ln() - (a + b)) / (b - a)
}

fn n_from_unit(x: f64) -> f64 {
    let (a, b) = (TABLE_N_MIN.ln(), TABLE_N_MAX.ln());
    (0.5 * (a + b) + 0.5 * (b - a) * x).exp()
}

/// Chebyshev nodes `cos(π (j + ½)/K)`.
fn cheb_nodes(k: usize) -> Vec<f64> {
    (0..k)
        .map(|j| (PI * (j as f64 + 0.5) / k as f64).cos())
        .collect()
}

/// `T_m(x)` and `T_m'(x)` for `m < K` (K ≤ 16).
fn cheb_values<const K: usize>(x: f64) -> ([f64; K], [f64; K]) {
    let mut t = [0.0; K];
    let mut d = [0.0; K];
    t[0] = 1.0;
    if K > 1 {
        t[1] = x;
        d[1] = 1.0;
    }
    for m in 2..K {
        t[m] = 2.0 * x * t[m - 1] - t[m - 2];
        d[m] = 2.0 * t[m - 1] + 2.0 * x * d[m - 1] - d[m - 2];
    }
    (t, d)
}

/// `(n, Y/Y_c)` at the table's tensor Chebyshev nodes, `[i * Ky + j]` for
/// `n` node `i` (in `ln n`) and `Y` node `j`.
pub fn table_nodes() -> [(f64, f64); TABLE_NODES_N * TABLE_NODES_Y] {
    let (xs, us) = (cheb_nodes(TABLE_NODES_N), cheb_nodes(TABLE_NODES_Y));
    std::array::from_fn(|k| {
        let (i, j) = (k / TABLE_NODES_Y, k % TABLE_NODES_Y);
        (
            n_from_unit(xs[i]),
            0.5 * TABLE_YIELD_FRACTION * (us[j] + 1.0),
        )
    })
}

/// `(L, relative error estimate)` at each of the table's nodes
/// ([`table_nodes`]' order) for aspect ratio `alpha`, by the solver, where
/// `L = ln(F/F_slot) − (1 + 1/n) ln(1 − Y/Y_c)`.
pub fn node_values(alpha: f64, opts: HbSolverOptions) -> Result<Vec<(f64, f64)>, DuctHbError> {
    check("alpha", alpha, ALPHA_MIN, ALPHA_MAX)?;
    let (kn, ky) = (TABLE_NODES_N, TABLE_NODES_Y);
    let critical = critical_yield_number(alpha);
    let nodes = table_nodes();
    // One n per run of Y nodes, from Y = 0 upwards, each warm-starting
    // the next; two threads (the machine has two cores) take alternate n.
    let run = |is: Vec<usize>| -> Result<Vec<(usize, f64, f64)>, DuctHbError> {
        let mut out = Vec::with_capacity(is.len() * ky);
        for i in is {
            let mut warm: Option<Vec<f64>> = None;
            // The grid scatter grows with Y: each node's search for two
            // agreeing families starts at the pair its lower-Y
            // neighbour ended on (the estimate is the same test).
            let mut start = opts.coarse_cells;
            for j in (0..ky).rev() {
                let (n, t) = nodes[i * ky + j];
                let case = Case {
                    n,
                    alpha,
                    yield_number: t * critical,
                };
                let node_opts = HbSolverOptions {
                    coarse_cells: start,
                    ..opts
                };
                let (est, base, cells) = adaptive_flux(case, node_opts, warm.as_deref())?;
                start = cells;
                let value =
                    (est.flux / slot_flux(n, alpha)).ln() - (1.0 + 1.0 / n) * (1.0 - t).ln();
                out.push((i * ky + j, value, est.rel_error));
                warm = Some(base);
            }
        }
        Ok(out)
    };
    // Alternate n between the threads; the small-n nodes (largest
    // plugs, slowest) are then split evenly.
    let (even, odd): (Vec<usize>, Vec<usize>) = (0..kn).partition(|i| i % 2 == 0);
    let results = std::thread::scope(|scope| {
        let h = scope.spawn(|| run(odd));
        let a = run(even);
        let b = h
            .join()
            .unwrap_or_else(|_| Err(DuctHbError::Linear("table worker panicked".into())));
        (a, b)
    });
    let mut values = vec![(0.0, 0.0); kn * ky];
    for (k, v, e) in results.0?.into_iter().chain(results.1?) {
        values[k] = (v, e);
    }
    Ok(values)
}

impl HbFluxTable {
    /// Build the table for aspect ratio `alpha` (`h/b ≤ 1`). Refuses (the
    /// node's error) if any node solve misses `1e-4`.
    pub fn build(alpha: f64) -> Result<HbFluxTable, DuctHbError> {
        Self::build_with(alpha, table_solver_options())
    }

    /// Build with given node-solve options (a looser tolerance makes a
    /// cheap table for tests; the default is [`HbFluxTable::build`]'s).
    pub fn build_with(alpha: f64, opts: HbSolverOptions) -> Result<HbFluxTable, DuctHbError> {
        let nodes = node_values(alpha, opts)?;
        let node_error = nodes.iter().fold(0.0f64, |m, &(_, e)| m.max(e));
        let values: [f64; TABLE_NODES_N * TABLE_NODES_Y] = std::array::from_fn(|k| nodes[k].0);
        Ok(Self::from_node_values(alpha, &values, node_error))
    }

    /// The table from `L` at its tensor Chebyshev nodes (`values[i * Ky + j]`
    /// at `n` node `i` and `Y` node `j`, [`node_values`]'s order), however
    /// they were obtained: solved here, or interpolated across `α` from the
    /// shipped surface ([`crate::duct_surface`]). `node_error` is the largest
    /// relative error of those values.
    pub fn from_node_values(
        alpha: f64,
        values: &[f64; TABLE_NODES_N * TABLE_NODES_Y],
        node_error: f64,
    ) -> HbFluxTable {
        let (kn, ky) = (TABLE_NODES_N, TABLE_NODES_Y);
        let critical = critical_yield_number(alpha);
        // c_ab = (2/Kn)(2/Ky) Σ_ij v_ij T_a(x_i) T_b(u_j), halved at a = 0, b = 0.
        let mut coeffs = vec![0.0; kn * ky];
        for a in 0..kn {
            for b in 0..ky {
                let mut sum = 0.0;
                for i in 0..kn {
                    let ta = (a as f64 * PI * (i as f64 + 0.5) / kn as f64).cos();
                    for j in 0..ky {
                        let tb = (b as f64 * PI * (j as f64 + 0.5) / ky as f64).cos();
                        sum += values[i * ky + j] * ta * tb;
                    }
                }
                let half = if a == 0 { 0.5 } else { 1.0 } * if b == 0 { 0.5 } else { 1.0 };
                coeffs[a * ky + b] = sum * 4.0 / (kn * ky) as f64 * half;
            }
        }
        let mut tail: f64 = 0.0;
        for a in 0..kn {
            tail = tail.max(coeffs[a * ky + ky - 1].abs());
        }
        for b in 0..ky {
            tail = tail.max(coeffs[(kn - 1) * ky + b].abs());
        }
        HbFluxTable {
            alpha,
            critical,
            coeffs,
            node_error,
            tail,
        }
    }

    /// The aspect ratio.
    pub fn alpha(&self) -> f64 {
        self.alpha
    }

    /// Largest yield number covered, `TABLE_YIELD_FRACTION · Y_c(α)`.
    pub fn yield_max(&self) -> f64 {
        TABLE_YIELD_FRACTION * self.critical
    }

    fn check_point(&self, n: f64, yield_number: f64) -> Result<(), DuctHbError> {
        check("n", n, TABLE_N_MIN, TABLE_N_MAX)?;
        check("yield_number", yield_number, 0.0, self.yield_max())
    }

    /// `(ln F, ∂ ln F/∂n, ∂ ln F/∂Y)`, the point already range-checked.
    fn eval(&self, n: f64, yield_number: f64) -> (f64, f64, f64) {
        self.at_n_unchecked(n).eval(yield_number)
    }

    /// The table at one `n`, for many `Y`: the `n`-dependent half of an
    /// evaluation done once (a fit evaluates every point of an interval at
    /// the same `n`). Refuses `n` outside the table.
    pub fn at_n(&self, n: f64) -> Result<HbFluxAtN<'_>, DuctHbError> {
        check("n", n, TABLE_N_MIN, TABLE_N_MAX)?;
        Ok(self.at_n_unchecked(n))
    }

    fn at_n_unchecked(&self, n: f64) -> HbFluxAtN<'_> {
        let x = n_to_unit(n).clamp(-1.0, 1.0);
        let (tn, dtn) = cheb_values::<TABLE_NODES_N>(x);
        let (mut row, mut drow) = ([0.0; TABLE_NODES_Y], [0.0; TABLE_NODES_Y]);
        for a in 0..TABLE_NODES_N {
            let c = &self.coeffs[a * TABLE_NODES_Y..(a + 1) * TABLE_NODES_Y];
            for b in 0..TABLE_NODES_Y {
                row[b] += tn[a] * c[b];
                drow[b] += dtn[a] * c[b];
            }
        }
        // dx/dn = 2/(n (ln n_max − ln n_min)).
        let dx_dn = 2.0 / (n * (TABLE_N_MAX.ln() - TABLE_N_MIN.ln()));
        // d ln F_slot/dn = 1/n − 2/(2n+1) + ln 2/n².
        let dslot = 1.0 / n - 2.0 / (2.0 * n + 1.0) + 2f64.ln() / (n * n);
        HbFluxAtN {
            table: self,
            n,
            row,
            drow,
            ln_slot: slot_flux(n, self.alpha).ln(),
            dslot,
            dx_dn,
        }
    }

    /// `F(n, α, Y)`.
    pub fn flux(&self, n: f64, yield_number: f64) -> Result<f64, DuctHbError> {
        self.check_point(n, yield_number)?;
        Ok(self.eval(n, yield_number).0.exp())
    }

    /// `∂ ln F/∂n` at fixed `Y`.
    pub fn dln_flux_dn(&self, n: f64, yield_number: f64) -> Result<f64, DuctHbError> {
        self.check_point(n, yield_number)?;
        Ok(self.eval(n, yield_number).1)
    }

    /// `∂ ln F/∂Y` at fixed `n`.
    pub fn dln_flux_dy(&self, n: f64, yield_number: f64) -> Result<f64, DuctHbError> {
        self.check_point(n, yield_number)?;
        Ok(self.eval(n, yield_number).2)
    }

    /// `(ln F, ∂ ln F/∂n, ∂ ln F/∂Y)` in one evaluation (what a fit in
    /// logarithms needs, without the `exp` and `ln` in between).
    pub fn ln_flux_and_derivatives(
        &self,
        n: f64,
        yield_number: f64,
    ) -> Result<(f64, f64, f64), DuctHbError> {
        self.check_point(n, yield_number)?;
        Ok(self.eval(n, yield_number))
    }

    /// `F` and both derivatives of `ln F` in one evaluation:
    /// `(F, ∂ ln F/∂n, ∂ ln F/∂Y)`.
    pub fn flux_and_derivatives(
        &self,
        n: f64,
        yield_number: f64,
    ) -> Result<(f64, f64, f64), DuctHbError> {
        self.check_point(n, yield_number)?;
        let (l, dn, dy) = self.eval(n, yield_number);
        Ok((l.exp(), dn, dy))
    }
}

/// The table for `alpha`, from the shipped surface
/// ([`crate::duct_surface::herschel_bulkley`]: no solve, where a build by
/// the solver takes 4–93 s of both cores) on first use and shared
/// afterwards (one per aspect ratio for the life of the process). A second
/// caller for the same `alpha` waits for the first one's instead of making
/// its own, and a failure is remembered (the result is deterministic).
pub fn table(alpha: f64) -> Result<std::sync::Arc<HbFluxTable>, DuctHbError> {
    use std::sync::{Arc, Mutex, OnceLock};
    type Slot = Arc<OnceLock<Result<Arc<HbFluxTable>, DuctHbError>>>;
    static TABLES: OnceLock<Mutex<Vec<(u64, Slot)>>> = OnceLock::new();
    let key = alpha.to_bits();
    let slot: Slot = {
        let tables = TABLES.get_or_init(|| Mutex::new(Vec::new()));
        // A poisoned lock only means another thread panicked while pushing
        // a slot; the vector itself is still whole.
        let mut v = tables.lock().unwrap_or_else(|e| e.into_inner());
        match v.iter().find(|(k, _)| *k == key) {
            Some((_, s)) => s.clone(),
            None => {
                let s: Slot = Arc::new(OnceLock::new());
                v.push((key, s.clone()));
                s
            }
        }
    };
    // Built outside the vector's lock: tables for other aspect ratios are
    // not held up; callers for this one block in `get_or_init`.
    slot.get_or_init(|| crate::duct_surface::herschel_bulkley(alpha).map(Arc::new))
        .clone()
}

/// [`HbFluxTable`] at one `n` ([`HbFluxTable::at_n`]): `F` and its
/// derivatives at any `Y` of the table's range for a fraction of a full
/// evaluation's cost.
#[derive(Debug, Clone, Copy)]
pub struct HbFluxAtN<'a> {
    table: &'a HbFluxTable,
    n: f64,
    /// `Σ_a T_a(x_n) c_ab` and `Σ_a T_a'(x_n) c_ab`.
    row: [f64; TABLE_NODES_Y],
    drow: [f64; TABLE_NODES_Y],
    ln_slot: f64,
    dslot: f64,
    dx_dn: f64,
}

impl HbFluxAtN<'_> {
    /// `(ln F, ∂ ln F/∂n, ∂ ln F/∂Y)` at `yield_number` (range-checked).
    pub fn ln_flux_and_derivatives(
        &self,
        yield_number: f64,
    ) -> Result<(f64, f64, f64), DuctHbError> {
        check("yield_number", yield_number, 0.0, self.table.yield_max())?;
        Ok(self.eval(yield_number))
    }

    fn eval(&self, yield_number: f64) -> (f64, f64, f64) {
        let (n, critical) = (self.n, self.table.critical);
        let t = (yield_number / critical).clamp(0.0, TABLE_YIELD_FRACTION);
        let u = 2.0 * t / TABLE_YIELD_FRACTION - 1.0;
        let (ty, dty) = cheb_values::<TABLE_NODES_Y>(u);
        let (mut l, mut ln_dx, mut ln_du) = (0.0, 0.0, 0.0);
        for b in 0..TABLE_NODES_Y {
            l += self.row[b] * ty[b];
            ln_dx += self.drow[b] * ty[b];
            ln_du += self.row[b] * dty[b];
        }
        let k = 1.0 + 1.0 / n;
        let log_rest = (1.0 - t).ln();
        let ln_f = self.ln_slot + l + k * log_rest;
        // du/dY = 2/(fraction · Y_c); dk/dn = −1/n².
        let du_dy = 2.0 / (TABLE_YIELD_FRACTION * critical);
        let d_dn = self.dslot + ln_dx * self.dx_dn - log_rest / (n * n);
        let d_dy = ln_du * du_dy - k / ((1.0 - t) * critical);
        (ln_f, d_dn, d_dy)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exact Newtonian `F(1, α)` (series, DEVICES.md §2), written out here so
    /// the check does not lean on `duct.rs`.
    fn newtonian_series(alpha: f64) -> f64 {
        let mut sum = 0.0;
        let mut k = 1.0f64;
        while k < 200.0 {
            sum += (k * PI / (2.0 * alpha)).tanh() / k.powi(5);
            k += 2.0;
        }
        (1.0 - 192.0 * alpha / PI.powi(5) * sum) / (12.0 * alpha)
    }

    /// Exact flux of the Herschel–Bulkley slot of height 1 and width `1/α`:
    /// `(1/α) 2 (n/(n+1)) δ^(1+1/n) (Y + δ (n+1)/(2n+1))`, `δ = 1/2 − Y`.
    fn hb_slot_flux(n: f64, alpha: f64, y: f64) -> f64 {
        let d = 0.5 - y;
        (1.0 / alpha) * 2.0 * n / (n + 1.0)
            * d.powf(1.0 + 1.0 / n)
            * (y + d * (n + 1.0) / (2.0 * n + 1.0))
    }

    fn loose() -> HbSolverOptions {
        HbSolverOptions {
            coarse_cells: 8,
            max_coarse_cells: 12,
            retry_max_coarse_cells: 12,
            tolerance: 1e-3,
        }
    }

    #[test]
    fn zero_yield_matches_the_newtonian_series() {
        for alpha in [1.0, 0.5, 0.2] {
            let e = flux_hb(1.0, alpha, 0.0, HbSolverOptions::default()).unwrap();
            let exact = newtonian_series(alpha);
            let err = (e.flux / exact - 1.0).abs();
            eprintln!(
                "α = {alpha}: F = {:.9e}, exact {exact:.9e}, err {err:.1e}, est {:.1e}",
                e.flux, e.rel_error
            );
            assert!(err < 2e-5, "α = {alpha}: {err:e}");
            assert!(
                err <= e.rel_error.max(1e-6),
                "estimate {} vs actual {err}",
                e.rel_error
            );
            assert!(!e.no_flow && e.regularisation_error < 1e-6);
        }
    }

    #[test]
    fn slender_section_approaches_the_slot() {
        // The side walls take a strip about one height wide out of 20.
        let alpha = 0.05;
        let e = flux_hb(0.5, alpha, 0.0, loose()).unwrap();
        let r = e.flux / slot_flux(0.5, alpha);
        assert!(r > 0.9 && r < 1.0, "power law: {r}");
        let y = 0.2;
        let e = flux_hb(0.6, alpha, y, loose()).unwrap();
        let r = e.flux / hb_slot_flux(0.6, alpha, y);
        eprintln!("HB slot ratio {r}");
        assert!(r > 0.9 && r < 1.0, "Herschel–Bulkley: {r}");
        // The slot formula itself: Y = 0 is the power-law slot, Y = 1/2 stops it.
        assert!((hb_slot_flux(0.7, 0.3, 0.0) / slot_flux(0.7, 0.3) - 1.0).abs() < 1e-12);
        assert_eq!(hb_slot_flux(0.7, 0.3, 0.5), 0.0);
    }

    #[test]
    fn critical_yield_number_is_the_inverse_cheeger_constant() {
        // Square: 1/(2 + √π) (Mosolov & Miasnikov).
        let square = critical_yield_number(1.0);
        assert!((square - 1.0 / (2.0 + PI.sqrt())).abs() < 1e-15, "{square}");
        assert!((square - 0.265079).abs() < 1e-6);
        for alpha in [1.0, 0.7, 0.3, 0.05, 1e-6] {
            let (a, b) = (1.0, 1.0 / alpha);
            let h = 1.0 / critical_yield_number(alpha);
            // The rounded rectangle with corner radius r = 1/h: its
            // perimeter/area is h (the Cheeger set), and it fits (r ≤ a/2).
            let r = 1.0 / h;
            let perimeter = 2.0 * (a + b) - (8.0 - 2.0 * PI) * r;
            let area = a * b - (4.0 - PI) * r * r;
            assert!((perimeter / area / h - 1.0).abs() < 1e-9, "α = {alpha}");
            assert!(r <= 0.5 * a + 1e-12, "α = {alpha}: r = {r}");
        }
        // The slot limit: flow stops at Y = 1/2.
        assert!((critical_yield_number(1e-6) - 0.5).abs() < 1e-5);
    }

    #[test]
    fn flow_stops_at_the_critical_yield_number() {
        let (n, alpha) = (1.0, 1.0);
        let yc = critical_yield_number(alpha);
        let case = |y: f64| Case {
            n,
            alpha,
            yield_number: y,
        };
        let f0 = flux_hb(n, alpha, 0.0, HbSolverOptions::default())
            .unwrap()
            .flux;
        let below = flux_unchecked(case(0.95 * yc), 16, None).unwrap().0;
        let above = flux_unchecked(case(1.05 * yc), 16, None).unwrap().0;
        eprintln!(
            "F(0) = {f0:.4e}; at 0.95 Y_c F = {:.4e} (est {:.1e}); at 1.05 Y_c F = {:.3e} (grid fluxes {:?})",
            below.flux, below.rel_error, above.flux, above.grid_fluxes
        );
        assert!(below.flux > 0.0 && below.flux < 1e-2 * f0);
        // Above Y_c the discrete flux is the regularisation's residue only.
        assert!(above.flux.abs() < 1e-6 * f0 && above.flux.abs() < 1e-3 * below.flux);
        let stop = flux_hb(n, alpha, 1.05 * yc, HbSolverOptions::default()).unwrap();
        assert!(stop.no_flow && stop.flux == 0.0);
        let at = flux_hb(n, alpha, yc, HbSolverOptions::default()).unwrap();
        assert!(at.no_flow && at.flux == 0.0);
        // Just below Y_c the relative error cannot be made small: refused.
        assert!(matches!(
            flux_hb(n, alpha, 0.97 * yc, HbSolverOptions::default()),
            Err(DuctHbError::NotAccurate { .. })
        ));
    }

    #[test]
    fn flux_decreases_with_the_yield_number() {
        let (n, alpha) = (0.6, 0.5);
        let yc = critical_yield_number(alpha);
        let mut last = f64::INFINITY;
        for r in [0.0, 0.1, 0.25, 0.4, 0.55] {
            let e = flux_hb(n, alpha, r * yc, loose()).unwrap();
            assert!(e.flux < last, "Y/Y_c = {r}: {} after {last}", e.flux);
            last = e.flux;
        }
    }

    #[test]
    fn refuses_rather_than_returning_an_unconverged_flux() {
        let tight = HbSolverOptions {
            coarse_cells: 4,
            max_coarse_cells: 8,
            retry_max_coarse_cells: 8,
            tolerance: 1e-9,
        };
        assert!(matches!(
            flux_hb(0.7, 0.5, 0.05, tight),
            Err(DuctHbError::NotAccurate { .. })
        ));
        assert!(matches!(
            flux_hb(0.1, 0.5, 0.0, HbSolverOptions::default()),
            Err(DuctHbError::OutOfRange { what: "n", .. })
        ));
        assert!(matches!(
            flux_hb(1.0, 0.01, 0.0, HbSolverOptions::default()),
            Err(DuctHbError::OutOfRange { what: "alpha", .. })
        ));
        assert!(matches!(
            flux_hb(1.0, 0.5, -0.1, HbSolverOptions::default()),
            Err(DuctHbError::OutOfRange {
                what: "yield_number",
                ..
            })
        ));
    }

    #[test]
    fn table_derivatives_and_ranges() {
        // A cheap table (loose node tolerance): the interpolant's machinery,
        // not its accuracy, which `table_matches_fresh_solves` checks.
        let alpha = 0.5;
        let opts = HbSolverOptions {
            coarse_cells: 4,
            max_coarse_cells: 8,
            retry_max_coarse_cells: 8,
            tolerance: 2e-2,
        };
        let table = HbFluxTable::build_with(alpha, opts).unwrap();
        let (n, y) = (0.7, 0.3 * table.yield_max());
        let (f, dn, dy) = table.flux_and_derivatives(n, y).unwrap();
        assert_eq!(f, table.flux(n, y).unwrap());
        let h = 1e-5;
        let qn =
            (table.flux(n + h, y).unwrap().ln() - table.flux(n - h, y).unwrap().ln()) / (2.0 * h);
        let qy =
            (table.flux(n, y + h).unwrap().ln() - table.flux(n, y - h).unwrap().ln()) / (2.0 * h);
        assert!((dn - qn).abs() < 1e-6 * dn.abs().max(1.0), "{dn} vs {qn}");
        assert!((dy - qy).abs() < 1e-6 * dy.abs().max(1.0), "{dy} vs {qy}");
        assert_eq!(dn, table.dln_flux_dn(n, y).unwrap());
        assert_eq!(dy, table.dln_flux_dy(n, y).unwrap());
        assert!(dy < 0.0);
        assert!(table.flux(TABLE_N_MAX + 0.1, y).is_err());
        assert!(table.flux(n, 1.01 * table.yield_max()).is_err());
        assert!(table.flux(n, -0.01).is_err());
        assert!(
            table.flux(TABLE_N_MIN, 0.0).is_ok()
                && table.flux(TABLE_N_MAX, table.yield_max()).is_ok()
        );
    }

    /// The helical station's default channel, 2 × 8 mm (`α = 0.25`): the
    /// table the stations get (from the shipped surface, which the solver
    /// made with every node there within `1e-4`; before the retry with
    /// finer grids a node at `n ≈ 1.17`, `Y = 0.51 Y_c` missed it at
    /// 3.4e-4 and the table was refused) matches fresh solves off the
    /// nodes, among them the hard corner of large `n` and `Y`, within its
    /// stated bound and within 1e-4.
    #[test]
    fn default_aspect_ratio_table_matches_fresh_solves() {
        let alpha = 0.25;
        let table = table(alpha).unwrap();
        let bound = crate::duct_surface::hb_error_bound(&table);
        eprintln!(
            "α = {alpha}: node error {:.2e}, tail {:.1e}, bound {bound:.1e}",
            table.node_error, table.tail
        );
        assert!(table.tail < 1e-4, "{}", table.tail);
        let worst =
            worst_against_solves(&table, &[(0.33, 0.45), (0.6, 0.2), (0.9, 0.4), (1.1, 0.55)]);
        assert!(
            worst < 1e-4 && worst < bound,
            "worst relative difference {worst:.1e}, bound {bound:.1e}"
        );
    }

    /// The table against fresh solves at `(n, Y/Y_c)` points: the largest
    /// relative difference (each printed).
    fn worst_against_solves(table: &HbFluxTable, points: &[(f64, f64)]) -> f64 {
        let alpha = table.alpha();
        let yc = critical_yield_number(alpha);
        let mut worst: f64 = 0.0;
        for &(n, r) in points {
            let y = r * yc;
            let e = flux_hb(n, alpha, y, table_solver_options()).unwrap();
            let got = table.flux(n, y).unwrap();
            let err = (got / e.flux - 1.0).abs();
            worst = worst.max(err);
            eprintln!(
                "n = {n}, Y/Y_c = {r}: table {got:.8e}, solve {:.8e} (est {:.1e}), diff {err:.1e}",
                e.flux, e.rel_error
            );
        }
        worst
    }

    /// The slow one: about 20 s on 2 cores, release or opt-level 1 (the
    /// table build plus eight fresh solves; the time is in `faer`, optimised
    /// in both).
    #[test]
    fn table_matches_fresh_solves() {
        let alpha = 0.5;
        let t0 = std::time::Instant::now();
        let table = HbFluxTable::build(alpha).unwrap();
        eprintln!(
            "table built in {:?}, node error {:.1e}, tail {:.1e}",
            t0.elapsed(),
            table.node_error,
            table.tail
        );
        assert!(table.node_error <= 1e-4);
        // Off the nodes, over the whole range.
        let worst = worst_against_solves(
            &table,
            &[
                (0.35, 0.05),
                (0.45, 0.33),
                (0.8, 0.12),
                (1.1, 0.5),
                (1.15, 0.27),
                (0.65, 0.58),
                (1.0, 0.0),
                (0.3, 0.6),
            ],
        );
        eprintln!("worst relative difference table vs solves: {worst:.1e}");
        assert!(worst < 1e-4);
        let t = std::time::Instant::now();
        let mut acc = 0.0;
        let k = 100_000;
        for i in 0..k {
            let n = 0.3 + 0.9 * (i as f64 / k as f64);
            let (f, dn, dy) = table
                .flux_and_derivatives(n, 0.5 * table.yield_max())
                .unwrap();
            acc += f + dn + dy;
        }
        let per = t.elapsed() / k;
        eprintln!("evaluation with both derivatives: {per:?} ({acc:.3})");
        assert!(per < std::time::Duration::from_micros(1));
    }
}
