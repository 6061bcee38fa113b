//! The discretisation shared by the duct solvers [`crate::duct`] (power law)
//! and [`crate::duct_hb`] (Herschel–Bulkley): the wall-clustered tensor
//! [`Grid`] on a quarter of the section, the sparse Hessian [`Pattern`] of
//! its 9-point stencil with its symbolic Cholesky factorisation, and the P1
//! gradient operators of the four triangles of a cell. The energies, the
//! `ε` schedules and the Newton loops stay with each solver.

use faer::sparse::linalg::solvers::SymbolicLlt;
use faer::sparse::SymbolicSparseColMat;
use faer::Side;
use std::f64::consts::PI;

/// A tensor grid on the quarter section `[0, 1/2] × [0, 1/(2α)]`; walls at
/// `y = 0` and `z = 0`, symmetry lines at `y = 1/2` and `z = 1/(2α)`.
#[derive(Debug, Clone)]
pub(crate) struct Grid {
    pub(crate) ys: Vec<f64>,
    pub(crate) zs: Vec<f64>,
}

/// Node map clustered towards the wall at `t = 0`: half uniform, half cosine.
fn clustered(extent: f64, cells: usize) -> Vec<f64> {
    (0..=cells)
        .map(|k| {
            let t = k as f64 / cells as f64;
            extent * (0.5 * t + 0.5 * (1.0 - (0.5 * PI * t).cos()))
        })
        .collect()
}

impl Grid {
    /// The grid with `cells` across the half height.
    ///
    /// `last_near` is the last near-wall cell width times `cells`, which the
    /// first far cell of a slender section is matched to: `(1/2 + π/4)/2`.
    /// The solvers round it differently (for some `cells` the last bit
    /// differs), so each passes its own value and keeps its own grids.
    pub(crate) fn new(alpha: f64, cells: usize, last_near: f64) -> Grid {
        let half_width = 0.5 / alpha;
        if half_width <= 1.0 {
            // Square-ish: the long side as finely as the short one per unit.
            let factor = (half_width / 0.5).ceil() as usize;
            return Grid {
                ys: clustered(0.5, cells),
                zs: clustered(half_width, cells * factor),
            };
        }
        // Slender: the end-wall region (one channel height) as finely as the
        // short side; beyond it the flow is a slot, and cells grow
        // geometrically towards the symmetry line. The map is a fixed function
        // of k/N, so refinements nest and stay similar (Richardson needs both).
        let mut zs = clustered(1.0, 2 * cells);
        let far = cells.div_ceil(2);
        let rest = half_width - 1.0;
        // Growth λ such that the first far cell matches the last near one.
        let (mut lo, mut hi) = (1e-6, 50.0);
        for _ in 0..100 {
            let mid = 0.5 * (lo + hi);
            let first = rest * mid / (mid.exp() - 1.0) / far as f64 * cells as f64;
            if first > last_near {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let lambda = 0.5 * (lo + hi);
        for k in 1..=far {
            let t = k as f64 / far as f64;
            zs.push(1.0 + rest * ((lambda * t).exp() - 1.0) / (lambda.exp() - 1.0));
        }
        Grid {
            ys: clustered(0.5, cells),
            zs,
        }
    }

    pub(crate) fn ny(&self) -> usize {
        self.ys.len() - 1
    }

    pub(crate) fn nz(&self) -> usize {
        self.zs.len() - 1
    }

    pub(crate) fn unknowns(&self) -> usize {
        self.ny() * self.nz()
    }

    /// Unknown index of node `(i, j)`, `None` on a wall.
    pub(crate) fn idx(&self, i: usize, j: usize) -> Option<usize> {
        (i > 0 && j > 0).then(|| (i - 1) + (j - 1) * self.ny())
    }

    /// Unknown indices and values of `f` at the corners of cell `(i, j)`,
    /// `(i,j), (i+1,j), (i+1,j+1), (i,j+1)` (0 on a wall).
    pub(crate) fn corners(&self, f: &[f64], i: usize, j: usize) -> ([Option<usize>; 4], [f64; 4]) {
        let idx = [
            self.idx(i, j),
            self.idx(i + 1, j),
            self.idx(i + 1, j + 1),
            self.idx(i, j + 1),
        ];
        (idx, idx.map(|k| k.map_or(0.0, |k| f[k])))
    }

    /// Quadrature weight of each unknown (`∫ f` = Σ w f): a quarter of each
    /// adjacent cell's area.
    pub(crate) fn weights(&self) -> Vec<f64> {
        let mut w = vec![0.0; self.unknowns()];
        for j in 0..self.nz() {
            for i in 0..self.ny() {
                let q = (self.ys[i + 1] - self.ys[i]) * (self.zs[j + 1] - self.zs[j]) / 4.0;
                for (ci, cj) in [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)] {
                    if let Some(k) = self.idx(ci, cj) {
                        w[k] += q;
                    }
                }
            }
        }
        w
    }

    /// Initial guess: the power-law slot profile, tapered to the side wall
    /// and multiplied by `scale` (1 for the power law; smaller as the yield
    /// number approaches the critical one).
    pub(crate) fn slot_guess(&self, n: f64, scale: f64) -> Vec<f64> {
        let m = (n + 1.0) / n;
        let mut f = vec![0.0; self.unknowns()];
        for j in 1..=self.nz() {
            for i in 1..=self.ny() {
                let y = self.ys[i];
                let slot = n / (n + 1.0) * (0.5f64.powf(m) - (0.5 - y).abs().powf(m));
                let taper = (4.0 * self.zs[j]).tanh();
                f[(i - 1) + (j - 1) * self.ny()] = scale * slot * taper;
            }
        }
        f
    }

    /// Prolong a solution from the grid with half the cells (nested nodes).
    pub(crate) fn prolong(&self, coarse: &Grid, fc: &[f64]) -> Vec<f64> {
        let get = |i: usize, j: usize| {
            coarse
                .idx(i, j)
                .and_then(|k| fc.get(k).copied())
                .unwrap_or(0.0)
        };
        let mut f = vec![0.0; self.unknowns()];
        for j in 1..=self.nz() {
            for i in 1..=self.ny() {
                let (ic, jc) = (i / 2, j / 2);
                let v = match (i % 2, j % 2) {
                    (0, 0) => get(ic, jc),
                    (1, 0) => 0.5 * (get(ic, jc) + get(ic + 1, jc)),
                    (0, 1) => 0.5 * (get(ic, jc) + get(ic, jc + 1)),
                    _ => {
                        0.25 * (get(ic, jc)
                            + get(ic + 1, jc)
                            + get(ic, jc + 1)
                            + get(ic + 1, jc + 1))
                    }
                };
                f[(i - 1) + (j - 1) * self.ny()] = v;
            }
        }
        f
    }
}

/// The Hessian's sparsity pattern (lower triangle, CSC) with, per cell, the
/// value slots its 4×4 local matrix adds into.
pub(crate) struct Pattern {
    pub(crate) symbolic: SymbolicSparseColMat<usize>,
    pub(crate) cell_slots: Vec<[[Option<usize>; 4]; 4]>,
    pub(crate) llt: SymbolicLlt<usize>,
}

impl Pattern {
    /// The pattern of `g`; the error is the symbolic factorisation's
    /// failure, as text (each solver wraps it in its `Linear` error).
    pub(crate) fn new(g: &Grid) -> Result<Pattern, String> {
        let n = g.unknowns();
        let (ny, nz) = (g.ny(), g.nz());
        // Column k holds rows ≥ k among its 9-point neighbours.
        let mut col_ptr = Vec::with_capacity(n + 1);
        let mut row_idx = Vec::with_capacity(5 * n);
        col_ptr.push(0);
        for j in 1..=nz {
            for i in 1..=ny {
                let k = (i - 1) + (j - 1) * ny;
                // At most 2 × 3 candidate rows (dj ∈ {0, 1}, di ∈ {−1, 0, 1}).
                let mut rows = Vec::with_capacity(6);
                for dj in [0isize, 1] {
                    for di in [-1isize, 0, 1] {
                        let (ii, jj) = (i as isize + di, j as isize + dj);
                        if ii < 1 || jj < 1 || ii > ny as isize || jj > nz as isize {
                            continue;
                        }
                        let r = (ii as usize - 1) + (jj as usize - 1) * ny;
                        if r >= k {
                            rows.push(r);
                        }
                    }
                }
                rows.sort_unstable();
                row_idx.extend(rows);
                col_ptr.push(row_idx.len());
            }
        }
        let find = |r: usize, c: usize| -> Option<usize> {
            let (r, c) = if r >= c { (r, c) } else { (c, r) };
            let s = &row_idx[col_ptr[c]..col_ptr[c + 1]];
            s.binary_search(&r).ok().map(|p| col_ptr[c] + p)
        };
        let mut cell_slots = Vec::with_capacity(ny * nz);
        for j in 0..nz {
            for i in 0..ny {
                let corners = [
                    g.idx(i, j),
                    g.idx(i + 1, j),
                    g.idx(i + 1, j + 1),
                    g.idx(i, j + 1),
                ];
                let mut slots = [[None; 4]; 4];
                for a in 0..4 {
                    for b in 0..4 {
                        if let (Some(r), Some(c)) = (corners[a], corners[b]) {
                            // Only the lower triangle is stored; count each pair once.
                            if r >= c {
                                slots[a][b] = find(r, c);
                            }
                        }
                    }
                }
                cell_slots.push(slots);
            }
        }
        let symbolic = SymbolicSparseColMat::new_checked(n, n, col_ptr, None, row_idx);
        let llt =
            SymbolicLlt::try_new(symbolic.as_ref(), Side::Lower).map_err(|e| format!("{e:?}"))?;
        Ok(Pattern {
            symbolic,
            cell_slots,
            llt,
        })
    }
}

/// The local gradient operators of the four triangles of a cell, over corner
/// values `(a, b, c, d)` = `(i,j), (i+1,j), (i+1,j+1), (i,j+1)`.
pub(crate) fn cell_operators(dy: f64, dz: f64) -> [([f64; 4], [f64; 4]); 4] {
    let u1 = [-1.0 / dy, 1.0 / dy, 0.0, 0.0];
    let u2 = [0.0, 0.0, 1.0 / dy, -1.0 / dy];
    let v1 = [-1.0 / dz, 0.0, 0.0, 1.0 / dz];
    let v2 = [0.0, -1.0 / dz, 1.0 / dz, 0.0];
    [(u1, v2), (u2, v1), (u1, v1), (u2, v2)]
}

pub(crate) fn dot4(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
}
