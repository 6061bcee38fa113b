//! Fully developed laminar flow of a power-law fluid in a rectangular duct
//! (the unwrapped helical channel, DEVICES.md §2, report eqs. 2.11–2.14).
//!
//! The duct `h × b` (`h ≤ b`, aspect ratio `α = h/b`) carries
//! `Q = h³ (G h / M)^(1/n) F(n, α)`, where `F` is the flux of the dimensionless
//! problem `∇·(|∇f|^(n−1) ∇f) = −1` on `[0,1] × [0,1/α]`, `f = 0` on the walls.
//! This module computes `F`:
//!
//! - **Discretisation**: `f` minimises the convex energy
//!   `∫ |∇f|^(n+1)/(n+1) − f` (the PDE is its Euler–Lagrange equation). P1
//!   finite elements on a tensor grid of one quarter of the section (the
//!   other three by symmetry), each rectangle split both ways and averaged, with
//!   nodes clustered towards the walls; a slender section gets a fine
//!   end-wall region one height long and geometrically growing cells over
//!   the slot beyond.
//! - **Regularisation**: `|∇f|² → |∇f|² + ε²`, with `ε` a millionth of the slot
//!   wall shear rate `(1/2)^(1/n)` — small against the real shear-rate scale
//!   and large enough to keep the Hessian positive definite where `∇f = 0`
//!   (infinite viscosity for `n < 1`, zero for `n > 1`).
//! - **Iteration**: Newton's method on the energy with a backtracking line
//!   search (it cannot diverge on a convex energy), continuation in `ε` from
//!   the slot wall shear rate down, and warm starts from the next coarser grid.
//!   The sparse Hessian is factorised by `faer`'s supernodal Cholesky, its
//!   symbolic factorisation reused across iterations.
//! - **Error estimate**: three nested grids give the observed order of
//!   convergence and a Richardson-extrapolated flux; the size of the
//!   extrapolation is the error estimate. A solve that does not converge, or
//!   whose estimate exceeds the tolerance, is an error, never a number.
//!
//! [`FluxTable`] then holds `ln(F/F_slot)` as a Chebyshev interpolant in `n`
//! for one `α`, so a fit evaluates `Q(G; n, M)` as a formula and never solves
//! the PDE per data point.

use crate::duct_grid::{cell_operators, dot4, Grid, Pattern};
use faer::prelude::*;
use faer::sparse::linalg::solvers::Llt;
use faer::sparse::SparseColMat;
use faer::Side;
use std::f64::consts::PI;

/// Smallest verified flow behaviour index.
pub const N_MIN: f64 = 0.1;
/// Largest verified flow behaviour index.
pub const N_MAX: f64 = 2.0;
/// Smallest verified aspect ratio `h/b`.
pub const ALPHA_MIN: f64 = 0.05;
/// Largest aspect ratio (square).
pub const ALPHA_MAX: f64 = 1.0;

/// Why no flux was returned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DuctError {
    /// `n` or `α` outside the range the solver is verified on.
    #[error("{what} = {value} outside the verified range {min}..={max}")]
    OutOfRange {
        /// `n` or `alpha`.
        what: &'static str,
        /// The value asked for.
        value: f64,
        /// Lower limit.
        min: f64,
        /// Upper limit.
        max: f64,
    },
    /// Newton's method did not converge.
    #[error("duct solve did not converge (n = {n}, α = {alpha}, {cells} cells across, {iterations} iterations)")]
    NotConverged {
        /// Flow index.
        n: f64,
        /// Aspect ratio.
        alpha: f64,
        /// Cells across the half height.
        cells: usize,
        /// Iterations spent.
        iterations: usize,
    },
    /// The grids disagree by more than the tolerance.
    #[error(
        "duct flux not grid-converged: estimated relative error {estimate:.2e} > {tolerance:.1e}"
    )]
    GridNotConverged {
        /// Relative error estimate.
        estimate: f64,
        /// Tolerance.
        tolerance: f64,
    },
    /// The sparse factorisation failed (the Hessian lost definiteness).
    #[error("linear solve failed: {0}")]
    Linear(String),
}

fn check_range(n: f64, alpha: f64) -> Result<(), DuctError> {
    if !(N_MIN - 1e-12..=N_MAX + 1e-12).contains(&n) || !n.is_finite() {
        return Err(DuctError::OutOfRange {
            what: "n",
            value: n,
            min: N_MIN,
            max: N_MAX,
        });
    }
    if !(ALPHA_MIN - 1e-12..=ALPHA_MAX + 1e-12).contains(&alpha) || !alpha.is_finite() {
        return Err(DuctError::OutOfRange {
            what: "alpha",
            value: alpha,
            min: ALPHA_MIN,
            max: ALPHA_MAX,
        });
    }
    Ok(())
}

/// Exact Newtonian flux `F(1, α)` (series, DEVICES.md §2).
pub fn newtonian_flux(alpha: f64) -> f64 {
    let mut sum = 0.0;
    let mut k = 1.0f64;
    while k < 200.0 {
        sum += (k * PI / (2.0 * alpha)).tanh() / k.powi(5);
        k += 2.0;
    }
    (1.0 - 192.0 * alpha / PI.powi(5) * sum) / (12.0 * alpha)
}

/// Flux of the slot of the same height and width `1/α` with no side walls:
/// `(1/α)(2n/(2n+1)) 2^(−(2n+1)/n)`, the `α → 0` limit of `F`.
pub fn slot_flux(n: f64, alpha: f64) -> f64 {
    (1.0 / alpha) * (2.0 * n / (2.0 * n + 1.0)) * 2f64.powf(-(2.0 * n + 1.0) / n)
}

/// Kozicki's geometric parameter `b` for rectangles (Kozicki, Chou & Tiu,
/// 1966), interpolated linearly in `α`; `a` is then fixed by the exact
/// Newtonian flux, so the approximation is exact at `n = 1`.
pub(crate) fn kozicki_b(alpha: f64) -> f64 {
    const T: [(f64, f64); 5] = [
        (0.0, 1.0),
        (0.25, 0.8182),
        (0.5, 0.7276),
        (0.75, 0.6866),
        (1.0, 0.6771),
    ];
    for w in T.windows(2) {
        let ((a0, b0), (a1, b1)) = (w[0], w[1]);
        if alpha <= a1 {
            return b0 + (b1 - b0) * (alpha - a0) / (a1 - a0);
        }
    }
    T[4].1
}

/// Kozicki's analytical approximation of `F(n, α)`: the cheap peer of the
/// numerical flux (a few per cent off away from `n = 1`).
pub fn kozicki_flux(n: f64, alpha: f64) -> f64 {
    // Dimensionless: h = 1, b = 1/α, G = M = 1; D_h = 2/(1+α); V = α F.
    let dh = 2.0 / (1.0 + alpha);
    let v_newtonian = alpha * newtonian_flux(alpha);
    let a_plus_b = dh * dh / (32.0 * v_newtonian);
    let b = kozicki_b(alpha);
    let a = a_plus_b - b;
    let v = dh / 8.0 * n / (a + b * n) * (dh / 4.0).powf(1.0 / n);
    v / alpha
}

/// The power-law solver's grid: [`Grid::new`] with the last near-wall
/// cell width rounded as this solver always has.
fn new_grid(alpha: f64, cells: usize) -> Grid {
    let last_near = 1.0 * (0.5 + 0.25 * PI) / (2 * cells) as f64 * cells as f64;
    Grid::new(alpha, cells, last_near)
}

struct Problem<'a> {
    g: &'a Grid,
    weights: Vec<f64>,
    n: f64,
    /// Right-hand side: `−∇·(|∇f|^(n−1)∇f) = load` (1 for `F`; a test
    /// doubles it to check the `2^(1/n)` homogeneity on the discrete problem).
    load: f64,
}

impl Problem<'_> {
    fn energy(&self, f: &[f64], eps2: f64) -> f64 {
        let (g, n) = (self.g, self.n);
        let mut e = 0.0;
        for j in 0..g.nz() {
            for i in 0..g.ny() {
                let (dy, dz) = (g.ys[i + 1] - g.ys[i], g.zs[j + 1] - g.zs[j]);
                let w = dy * dz / 4.0;
                let (_, fl) = self.g.corners(f, i, j);
                for (u, v) in cell_operators(dy, dz) {
                    let (gy, gz) = (dot4(&u, &fl), dot4(&v, &fl));
                    e += w * (gy * gy + gz * gz + eps2).powf(0.5 * (n + 1.0)) / (n + 1.0);
                }
            }
        }
        e - self.load * self.weights.iter().zip(f).map(|(w, x)| w * x).sum::<f64>()
    }

    /// Gradient and Hessian values (in the pattern's slots).
    fn derivatives(&self, f: &[f64], eps2: f64, pat: &Pattern, grad: &mut [f64], hess: &mut [f64]) {
        let (g, n) = (self.g, self.n);
        for (gr, w) in grad.iter_mut().zip(&self.weights) {
            *gr = -self.load * w;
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
                    let mu = s.powf(0.5 * (n - 1.0));
                    let c = (n - 1.0) / s;
                    let q: [f64; 4] = std::array::from_fn(|k| gy * u[k] + gz * v[k]);
                    for a in 0..4 {
                        if let Some(ka) = idx[a] {
                            grad[ka] += w * mu * q[a];
                        }
                        for b in 0..4 {
                            if let Some(slot) = slots[a][b] {
                                hess[slot] +=
                                    w * mu * (u[a] * u[b] + v[a] * v[b] + c * q[a] * q[b]);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// A converged solve on one grid.
#[derive(Debug, Clone)]
struct GridSolution {
    f: Vec<f64>,
    flux: f64,
    iterations: usize,
}

fn solve_on_grid(
    n: f64,
    alpha: f64,
    g: &Grid,
    init: Vec<f64>,
    eps_stages: &[f64],
    cells: usize,
) -> Result<GridSolution, DuctError> {
    solve_loaded(n, alpha, g, init, eps_stages, cells, 1.0)
}

fn solve_loaded(
    n: f64,
    alpha: f64,
    g: &Grid,
    init: Vec<f64>,
    eps_stages: &[f64],
    cells: usize,
    load: f64,
) -> Result<GridSolution, DuctError> {
    let pat = Pattern::new(g).map_err(DuctError::Linear)?;
    let prob = Problem {
        g,
        weights: g.weights(),
        n,
        load,
    };
    let nu = g.unknowns();
    let mut f = init;
    let mut grad = vec![0.0; nu];
    let mut hess = vec![0.0; pat.symbolic.row_idx().len()];
    let mut step = vec![0.0; nu];
    let mut trial = vec![0.0; nu];
    let mut iterations = 0;
    let not_converged = |iterations| DuctError::NotConverged {
        n,
        alpha,
        cells,
        iterations,
    };
    for &eps in eps_stages {
        let eps2 = eps * eps;
        let mut e = prob.energy(&f, eps2);
        let mut converged = false;
        for _ in 0..60 {
            iterations += 1;
            prob.derivatives(&f, eps2, &pat, &mut grad, &mut hess);
            let mat = SparseColMat::<usize, f64>::new(pat.symbolic.clone(), hess.clone());
            let llt = Llt::try_new_with_symbolic(pat.llt.clone(), mat.as_ref(), Side::Lower)
                .map_err(|e| DuctError::Linear(format!("{e:?}")))?;
            for (s, gr) in step.iter_mut().zip(&grad) {
                *s = -gr;
            }
            llt.solve_in_place(faer::ColMut::from_slice_mut(&mut step));
            // Newton decrement: −gᵀδ, twice the predicted energy drop.
            let decrement: f64 = -grad.iter().zip(&step).map(|(a, b)| a * b).sum::<f64>();
            if !decrement.is_finite() {
                return Err(not_converged(iterations));
            }
            if decrement <= 1e-20 * e.abs() {
                converged = true;
                break;
            }
            // Backtracking on the energy. Near the solution the energy stops
            // changing at rounding level; a decrement that small is converged.
            let at_rounding = decrement <= 1e-12 * e.abs();
            let mut t = 1.0;
            loop {
                for k in 0..nu {
                    trial[k] = f[k] + t * step[k];
                }
                let et = prob.energy(&trial, eps2);
                if et <= e - 1e-4 * t * decrement {
                    std::mem::swap(&mut f, &mut trial);
                    converged = at_rounding && (e - et).abs() <= 1e-14 * e.abs();
                    e = et;
                    break;
                }
                if t < 1e-8 {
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
    }
    let flux = 4.0 * prob.weights.iter().zip(&f).map(|(w, x)| w * x).sum::<f64>();
    Ok(GridSolution {
        f,
        flux,
        iterations,
    })
}

/// A flux with its error estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FluxEstimate {
    /// Richardson-extrapolated `F(n, α)`.
    pub flux: f64,
    /// Estimated relative error of `flux`.
    pub rel_error: f64,
    /// Observed order of grid convergence.
    pub observed_order: f64,
    /// Fluxes on the three grids, coarse to fine.
    pub grid_fluxes: [f64; 3],
    /// Newton iterations in all.
    pub iterations: usize,
}

/// Solver settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverOptions {
    /// Cells across the half height on the coarsest of the three grids.
    pub coarse_cells: usize,
    /// Largest relative error estimate accepted.
    pub tolerance: f64,
}

impl Default for SolverOptions {
    fn default() -> Self {
        SolverOptions {
            coarse_cells: 8,
            tolerance: 1e-4,
        }
    }
}

/// `F(n, α)` by three nested grid solves and Richardson extrapolation,
/// refined until the estimate is within the tolerance (small `n` starts on
/// finer grids).
pub fn flux(n: f64, alpha: f64, opts: SolverOptions) -> Result<FluxEstimate, DuctError> {
    check_range(n, alpha)?;
    adaptive_flux(n, alpha, opts, None).map(|(e, _)| e)
}

/// Cells across the half height where the estimate usually meets half the
/// tolerance: thin wall layers and a flat core at small `n` need finer grids.
fn starting_cells(n: f64, coarse_cells: usize) -> usize {
    if n >= 0.3 {
        coarse_cells
    } else if n >= 0.2 {
        coarse_cells * 3 / 2
    } else if n >= 0.13 {
        coarse_cells * 2
    } else {
        coarse_cells * 3
    }
}

/// One refinement step if the first estimate is above half the tolerance;
/// an error if the result is still above the tolerance.
fn adaptive_flux(
    n: f64,
    alpha: f64,
    opts: SolverOptions,
    warm: Option<&[f64]>,
) -> Result<(FluxEstimate, Vec<f64>), DuctError> {
    let start = starting_cells(n, opts.coarse_cells);
    let o = SolverOptions {
        coarse_cells: start,
        tolerance: f64::INFINITY,
    };
    // A warm start from a neighbour too far away can stall the first Newton
    // stages; the cold start with full continuation cannot.
    let (mut est, mut base) = match flux_unchecked(n, alpha, o, warm) {
        Err(DuctError::NotConverged { .. }) if warm.is_some() => flux_unchecked(n, alpha, o, None)?,
        other => other?,
    };
    if est.rel_error > 0.5 * opts.tolerance {
        let o = SolverOptions {
            coarse_cells: 2 * start,
            tolerance: f64::INFINITY,
        };
        (est, base) = flux_unchecked(n, alpha, o, None)?;
    }
    if est.rel_error.is_nan() || est.rel_error > opts.tolerance {
        return Err(DuctError::GridNotConverged {
            estimate: est.rel_error,
            tolerance: opts.tolerance,
        });
    }
    Ok((est, base))
}

fn eps_schedule(n: f64) -> Vec<f64> {
    let wall = 0.5f64.powf(1.0 / n);
    let mut v = Vec::new();
    let mut e = wall;
    while e > 1e-6 * wall {
        v.push(e);
        e *= 0.1;
    }
    v.push(1e-6 * wall);
    v
}

/// Solve with an optional warm start (from a neighbouring `n`, same base
/// grid); returns the estimate and the base-grid solution.
///
/// The ε continuation runs on a base grid of at most 8 cells across; the
/// solution is then carried up by doubling (each level one Newton solve at
/// the final ε) to the three Richardson levels `c, 2c, 4c`.
fn flux_unchecked(
    n: f64,
    alpha: f64,
    opts: SolverOptions,
    warm: Option<&[f64]>,
) -> Result<(FluxEstimate, Vec<f64>), DuctError> {
    // Even, so every level of the family halves and doubles exactly.
    let c = opts.coarse_cells.max(2).next_multiple_of(2);
    let mut base = c;
    // Halve while the result stays even: the slender grid gives the far
    // region half the cells, and every level of a family must nest.
    while base > 8 && base.is_multiple_of(4) {
        base /= 2;
    }
    let eps = eps_schedule(n);
    let final_eps = [*eps.last().unwrap_or(&1e-9)];
    let base_grid = new_grid(alpha, base);
    let (init, stages): (Vec<f64>, &[f64]) = match warm {
        Some(w) if w.len() == base_grid.unknowns() => {
            (w.to_vec(), &eps[eps.len().saturating_sub(2)..])
        }
        _ => (base_grid.slot_guess(n, 1.0), &eps[..]),
    };
    let s_base = solve_on_grid(n, alpha, &base_grid, init, stages, base)?;
    let base_warm = s_base.f.clone();
    let mut iterations = s_base.iterations;
    let (mut grid, mut sol, mut cells) = (base_grid, s_base, base);
    let mut fluxes = Vec::with_capacity(3);
    if cells == c {
        fluxes.push(sol.flux);
    }
    while cells < 4 * c {
        let finer = new_grid(alpha, 2 * cells);
        let init = finer.prolong(&grid, &sol.f);
        let s = solve_on_grid(n, alpha, &finer, init, &final_eps, 2 * cells)?;
        iterations += s.iterations;
        cells *= 2;
        grid = finer;
        sol = s;
        if cells >= c {
            fluxes.push(sol.flux);
        }
    }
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
    // Error of the extrapolated value: how far two second-order Richardson
    // extrapolations (coarse pair, fine pair) disagree, plus how far the
    // observed-order value is from the fine pair's.
    let e1 = f1 + (f1 - f0) / 3.0;
    let e2 = f2 + (f2 - f1) / 3.0;
    let rel_error = ((e2 - e1).abs() + (extrapolated - e2).abs()) / extrapolated.abs();
    let est = FluxEstimate {
        flux: extrapolated,
        rel_error,
        observed_order: p,
        grid_fluxes: [f0, f1, f2],
        iterations,
    };
    if rel_error.is_nan() || rel_error > opts.tolerance {
        return Err(DuctError::GridNotConverged {
            estimate: rel_error,
            tolerance: opts.tolerance,
        });
    }
    Ok((est, base_warm))
}

/// Number of Chebyshev nodes of the table.
pub const TABLE_NODES: usize = 10;

/// `F(n, α)` for one aspect ratio as a Chebyshev interpolant of `ln(F/F_slot)`
/// in `ln n` over `n ∈ [0.1, 2]`, built once (under 2 s) and evaluated in nanoseconds.
#[derive(Debug, Clone)]
pub struct FluxTable {
    alpha: f64,
    coeffs: Vec<f64>,
    /// Largest relative error estimate of the node solves.
    pub node_error: f64,
    /// Magnitude of the last Chebyshev coefficients (interpolation error scale).
    pub tail: f64,
}

/// The table's variable: `ln n` mapped onto `[−1, 1]`. In `ln n` the flux
/// ratio is analytic enough that 10 Chebyshev nodes reach 1e-7; in `n` itself
/// (the `2^(−1/n)`-like behaviour near `n → 0`) 16 nodes only reach 1e-3.
fn to_unit(n: f64) -> f64 {
    let (a, b) = (N_MIN.ln(), N_MAX.ln());
    (2.0 * n.ln() - (a + b)) / (b - a)
}

fn from_unit(x: f64) -> f64 {
    let (a, b) = (N_MIN.ln(), N_MAX.ln());
    (0.5 * (a + b) + 0.5 * (b - a) * x).exp()
}

/// `n` at the table's Chebyshev nodes `x_j = cos(π (j + ½)/K)` in `ln n`
/// (largest `n` first).
pub fn table_node_n() -> [f64; TABLE_NODES] {
    std::array::from_fn(|j| from_unit((PI * (j as f64 + 0.5) / TABLE_NODES as f64).cos()))
}

/// `(ln(F/F_slot), relative error estimate)` at each of the table's nodes
/// ([`table_node_n`]) for aspect ratio `alpha`, by the solver.
pub fn node_values(alpha: f64, opts: SolverOptions) -> Result<Vec<(f64, f64)>, DuctError> {
    check_range(1.0, alpha)?;
    let k = TABLE_NODES;
    let ns = table_node_n();
    // The nodes are independent but for warm starts: two threads (the
    // machine has two cores) each take a run of neighbouring nodes, the
    // slow small-n nodes split between them.
    let node = |n: f64, warm: Option<&[f64]>| -> Result<(f64, f64, Vec<f64>), DuctError> {
        let (est, base) = adaptive_flux(n, alpha, opts, warm)?;
        Ok(((est.flux / slot_flux(n, alpha)).ln(), est.rel_error, base))
    };
    let run = |js: Vec<usize>| -> Result<Vec<(usize, f64, f64)>, DuctError> {
        let mut warm: Option<Vec<f64>> = None;
        let mut out = Vec::with_capacity(js.len());
        for j in js {
            let (v, e, base) = node(ns[j], warm.as_deref())?;
            out.push((j, v, e));
            warm = Some(base);
        }
        Ok(out)
    };
    // Interleave the lowest nodes between the threads; each runs from
    // large n down so its warm starts follow.
    let (even, odd): (Vec<usize>, Vec<usize>) = (0..k).partition(|j| j % 2 == 0);
    let results = std::thread::scope(|scope| {
        let h = scope.spawn(|| run(odd));
        let a = run(even);
        let b = h
            .join()
            .unwrap_or_else(|_| Err(DuctError::Linear("table worker panicked".into())));
        (a, b)
    });
    let mut values = vec![(0.0, 0.0); k];
    for (j, v, e) in results.0?.into_iter().chain(results.1?) {
        values[j] = (v, e);
    }
    Ok(values)
}

impl FluxTable {
    /// Build the table for aspect ratio `alpha` (`h/b ≤ 1`).
    pub fn build(alpha: f64) -> Result<FluxTable, DuctError> {
        Self::build_with(alpha, SolverOptions::default())
    }

    /// Build with given solver options.
    pub fn build_with(alpha: f64, opts: SolverOptions) -> Result<FluxTable, DuctError> {
        let nodes = node_values(alpha, opts)?;
        let node_error = nodes.iter().fold(0.0f64, |m, &(_, e)| m.max(e));
        let values: [f64; TABLE_NODES] = std::array::from_fn(|j| nodes[j].0);
        Ok(Self::from_node_values(alpha, &values, node_error))
    }

    /// The table from `ln(F/F_slot)` at its Chebyshev nodes in `ln n`
    /// ([`node_values`]'s order), however they were obtained: solved here,
    /// or interpolated across `α` from the shipped surface
    /// ([`crate::duct_surface`]). `node_error` is the largest relative error
    /// of those values.
    pub fn from_node_values(alpha: f64, values: &[f64; TABLE_NODES], node_error: f64) -> FluxTable {
        let k = TABLE_NODES;
        // Chebyshev coefficients c_m = (2/K) Σ_j v_j T_m(x_j).
        let coeffs: Vec<f64> = (0..k)
            .map(|m| {
                let s: f64 = (0..k)
                    .map(|j| values[j] * (m as f64 * PI * (j as f64 + 0.5) / k as f64).cos())
                    .sum();
                s * 2.0 / k as f64
            })
            .collect();
        let tail = coeffs[k - 2].abs().max(coeffs[k - 1].abs());
        FluxTable {
            alpha,
            coeffs,
            node_error,
            tail,
        }
    }

    /// The aspect ratio.
    pub fn alpha(&self) -> f64 {
        self.alpha
    }

    /// `ln(F/F_slot)` and its derivative in `n`.
    fn log_ratio(&self, n: f64) -> (f64, f64) {
        let x = to_unit(n);
        // Clenshaw for the value and the derivative of Σ' c_m T_m(x).
        let (mut b1, mut b2) = (0.0, 0.0);
        let (mut d1, mut d2) = (0.0, 0.0);
        for m in (1..self.coeffs.len()).rev() {
            let b0 = 2.0 * x * b1 - b2 + self.coeffs[m];
            let d0 = 2.0 * x * d1 - d2 + 2.0 * b1;
            b2 = b1;
            b1 = b0;
            d2 = d1;
            d1 = d0;
        }
        let value = x * b1 - b2 + 0.5 * self.coeffs[0];
        let dvalue = x * d1 - d2 + b1;
        // dx/dn = 2 / (n (ln b − ln a)).
        (value, dvalue * 2.0 / (n * (N_MAX.ln() - N_MIN.ln())))
    }

    /// `F(n, α)`.
    pub fn flux(&self, n: f64) -> Result<f64, DuctError> {
        check_range(n, self.alpha)?;
        Ok(slot_flux(n, self.alpha) * self.log_ratio(n).0.exp())
    }

    /// `d ln F / dn`.
    pub fn dln_flux_dn(&self, n: f64) -> Result<f64, DuctError> {
        check_range(n, self.alpha)?;
        // d ln F_slot/dn = 1/n − 2/(2n+1) + ln 2 / n².
        let dslot = 1.0 / n - 2.0 / (2.0 * n + 1.0) + 2f64.ln() / (n * n);
        Ok(dslot + self.log_ratio(n).1)
    }
}

/// The table for `alpha`, from the shipped surface
/// ([`crate::duct_surface::power_law`]: no solve) on first use and shared
/// afterwards (one per aspect ratio for the life of the process).
pub fn table(alpha: f64) -> Result<std::sync::Arc<FluxTable>, DuctError> {
    use std::sync::{Arc, Mutex, OnceLock};
    static TABLES: OnceLock<Mutex<Vec<Arc<FluxTable>>>> = OnceLock::new();
    let tables = TABLES.get_or_init(|| Mutex::new(Vec::new()));
    if let Some(t) = tables
        .lock()
        .ok()
        .and_then(|v| v.iter().find(|t| t.alpha == alpha).cloned())
    {
        return Ok(t);
    }
    // Built outside the lock: two threads may build the same table once each.
    let t = Arc::new(crate::duct_surface::power_law(alpha)?);
    if let Ok(mut v) = tables.lock() {
        v.push(t.clone());
    }
    Ok(t)
}

/// `Q = h³ (G h / M)^(1/n) F(n, α)` for a duct `height × width`.
pub fn flow_m3_s(
    height_m: f64,
    width_m: f64,
    n: f64,
    consistency_m_pa_sn: f64,
    gradient_pa_m: f64,
    table: &FluxTable,
) -> Result<f64, DuctError> {
    let (h, b) = if height_m <= width_m {
        (height_m, width_m)
    } else {
        (width_m, height_m)
    };
    debug_assert!(
        (h / b - table.alpha()).abs() < 1e-9,
        "table built for another aspect ratio"
    );
    Ok(h.powi(3) * (gradient_pa_m * h / consistency_m_pa_sn).powf(1.0 / n) * table.flux(n)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn newtonian_matches_the_exact_series() {
        for alpha in [1.0, 0.5, 0.2, 0.05] {
            let e = flux(1.0, alpha, SolverOptions::default()).unwrap();
            let exact = newtonian_flux(alpha);
            let err = (e.flux / exact - 1.0).abs();
            assert!(err < 2e-5, "α = {alpha}: {err:e}");
            assert!(
                e.rel_error < 1e-4 && err < 10.0 * e.rel_error.max(1e-6),
                "estimate {} vs actual {err}",
                e.rel_error
            );
            // P1 elements converge at second order for a smooth solution.
            assert!(
                (e.observed_order - 2.0).abs() < 0.3,
                "order {}",
                e.observed_order
            );
        }
    }

    #[test]
    fn doubling_the_gradient_multiplies_the_flux_by_2_to_the_1_over_n() {
        // On the discrete problem itself, not just the formula.
        for n in [0.3, 1.0, 1.7] {
            let g = new_grid(0.5, 8);
            let eps = eps_schedule(n);
            let one = solve_loaded(n, 0.5, &g, g.slot_guess(n, 1.0), &eps, 8, 1.0).unwrap();
            let eps2: Vec<f64> = eps.iter().map(|e| e * 2f64.powf(1.0 / n)).collect();
            let two = solve_loaded(n, 0.5, &g, g.slot_guess(n, 1.0), &eps2, 8, 2.0).unwrap();
            let ratio = two.flux / one.flux;
            assert!(
                (ratio / 2f64.powf(1.0 / n) - 1.0).abs() < 1e-9,
                "n = {n}: {ratio}"
            );
        }
    }

    #[test]
    fn second_order_convergence_for_shear_thinning_and_thickening() {
        for n in [0.5, 1.5] {
            let e = flux(n, 0.5, SolverOptions::default()).unwrap();
            assert!(
                (e.observed_order - 2.0).abs() < 0.1,
                "n = {n}: order {}",
                e.observed_order
            );
        }
    }

    #[test]
    fn slot_limit_and_range_checks() {
        // At α = 0.05 the side walls remove a thin strip: F is just below the slot's.
        for n in [0.3, 1.0, 1.8] {
            let e = flux(n, 0.05, SolverOptions::default()).unwrap();
            let r = e.flux / slot_flux(n, 0.05);
            assert!(r < 1.0 && r > 0.85, "n = {n}: {r}");
        }
        // Any grid size is taken, odd ones too, on a slender section.
        assert!(flux(
            0.7,
            0.1,
            SolverOptions {
                coarse_cells: 5,
                tolerance: 1.0
            }
        )
        .is_ok());
        assert!(matches!(
            flux(0.05, 0.5, SolverOptions::default()),
            Err(DuctError::OutOfRange { what: "n", .. })
        ));
        assert!(matches!(
            flux(1.0, 0.01, SolverOptions::default()),
            Err(DuctError::OutOfRange { what: "alpha", .. })
        ));
        assert!(matches!(
            flux(1.0, 1.5, SolverOptions::default()),
            Err(DuctError::OutOfRange { .. })
        ));
    }

    #[test]
    fn refuses_rather_than_returning_an_unconverged_flux() {
        let tight = SolverOptions {
            coarse_cells: 2,
            tolerance: 1e-12,
        };
        assert!(matches!(
            flux(0.4, 0.3, tight),
            Err(DuctError::GridNotConverged { .. })
        ));
    }

    #[test]
    fn kozicki_is_exact_for_newtonian_and_close_otherwise() {
        for alpha in [1.0, 0.25, 0.05] {
            assert!((kozicki_flux(1.0, alpha) / newtonian_flux(alpha) - 1.0).abs() < 1e-12);
        }
        // Off by a few per cent in the pressure drop at a given flow, which is
        // (1/n) times more in the flow at a given pressure drop.
        // Kozicki's parameters were fitted to shear-thinning fluids; beyond
        // n = 1 the approximation drifts further.
        for (n, alpha, tol) in [
            (0.5, 0.5, 0.05),
            (0.3, 1.0, 0.05),
            (0.5, 0.05, 0.05),
            (2.0, 1.0, 0.10),
        ] {
            let e = flux(n, alpha, SolverOptions::default()).unwrap();
            let rel = ((kozicki_flux(n, alpha) / e.flux).powf(n) - 1.0).abs();
            assert!(rel < tol, "n = {n}, α = {alpha}: {rel}");
        }
    }
}

#[cfg(test)]
mod table_tests {
    use super::*;

    #[test]
    fn table_matches_a_finer_direct_solve_to_1e_4() {
        let alpha = 0.4;
        let t0 = std::time::Instant::now();
        let table = FluxTable::build(alpha).unwrap();
        eprintln!(
            "table built in {:?}, node error {:.1e}, tail {:.1e}",
            t0.elapsed(),
            table.node_error,
            table.tail
        );
        // The reference: grids half as fine again as the table's own.
        let fine = SolverOptions {
            coarse_cells: 12,
            tolerance: 1e-4,
        };
        for n in [0.1, 0.17, 0.33, 0.61, 1.0, 1.37, 2.0] {
            let reference = flux(n, alpha, fine).unwrap();
            let got = table.flux(n).unwrap();
            let err = (got / reference.flux - 1.0).abs();
            assert!(
                err < 1e-4,
                "n = {n}: table {got} vs {} ({err:.1e})",
                reference.flux
            );
        }
        // The derivative of ln F agrees with a difference quotient.
        let d = (table.flux(0.701).unwrap().ln() - table.flux(0.699).unwrap().ln()) / 0.002;
        assert!((table.dln_flux_dn(0.7).unwrap() - d).abs() < 1e-5);
        assert!(table.flux(2.5).is_err());
        // Q(G; n, M) is a formula of the table: doubling G scales Q by 2^(1/n).
        let q1 = flow_m3_s(0.002, 0.005, 0.6, 0.4, 1e4, &table).unwrap();
        let q2 = flow_m3_s(0.005, 0.002, 0.6, 0.4, 2e4, &table).unwrap();
        assert!((q2 / q1 / 2f64.powf(1.0 / 0.6) - 1.0).abs() < 1e-12);
    }
}
