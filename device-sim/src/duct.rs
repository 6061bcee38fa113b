//! The sim's own forward model of power-law flow in a rectangular duct, kept
//! independent of the daemon's flux table on purpose: a test of the station's
//! fit against this sim is then not the table checking itself.
//!
//! Same PDE (`∇·(|∇f|^(n−1)∇f) = −1` on the duct section, no slip), different
//! everything else: bilinear (Q1) elements with 2×2 Gauss quadrature on a
//! uniform grid, Newton on the energy with a banded Cholesky written here,
//! two grids and second-order Richardson extrapolation. Results are cached
//! per `(n, α)` so a run of many seeded scenes solves once, and the built-in
//! scenes' `(n, α)` are solved ahead of time ([`crate::duct_seed`]).

use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

/// Dimensionless flux `F(n, α)`; `Q = h³ (G h/M)^(1/n) F`.
pub fn flux(n: f64, alpha: f64) -> f64 {
    static CACHE: OnceLock<Mutex<HashMap<(u64, u64), f64>>> = OnceLock::new();
    let key = (n.to_bits(), alpha.to_bits());
    let cache = CACHE.get_or_init(|| Mutex::new(HashMap::new()));
    if let Some(f) = cache.lock().ok().and_then(|c| c.get(&key).copied()) {
        return f;
    }
    let f = crate::duct_seed::power_law_flux(n, alpha).unwrap_or_else(|| solve_flux(n, alpha));
    if let Ok(mut c) = cache.lock() {
        c.insert(key, f);
    }
    f
}

/// [`flux`] without the cache or the seed: two grids and the extrapolation
/// (0.4–0.5 s). For the seed's generator and its check.
pub fn solve_flux(n: f64, alpha: f64) -> f64 {
    let coarse = solve(n, alpha, 20);
    let fine = solve(n, alpha, 40);
    fine + (fine - coarse) / 3.0
}

fn solve(n: f64, alpha: f64, ny: usize) -> f64 {
    let half_width = 0.5 / alpha;
    let nz = ((ny as f64) * half_width / 0.5).round().max(1.0) as usize;
    let (dy, dz) = (0.5 / ny as f64, half_width / nz as f64);
    // Unknowns: nodes i in 1..=ny (y), j in 1..=nz (z); walls at i = 0, j = 0.
    let nu = ny * nz;
    let idx =
        |i: usize, j: usize| -> Option<usize> { (i > 0 && j > 0).then(|| (i - 1) + (j - 1) * ny) };
    let g = [
        (1.0 - 1.0 / 3f64.sqrt()) / 2.0,
        (1.0 + 1.0 / 3f64.sqrt()) / 2.0,
    ];
    let w = dy * dz / 4.0;
    let mut ops = Vec::with_capacity(4);
    for &xi in &g {
        for &eta in &g {
            let u = [-(1.0 - eta) / dy, (1.0 - eta) / dy, eta / dy, -eta / dy];
            let v = [-(1.0 - xi) / dz, -xi / dz, xi / dz, (1.0 - xi) / dz];
            ops.push((u, v));
        }
    }
    let load = dy * dz / 4.0;
    let corners = |i: usize, j: usize| [idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)];
    let local = |f: &[f64], c: &[Option<usize>; 4]| c.map(|k| k.map_or(0.0, |k| f[k]));
    let energy = |f: &[f64], eps2: f64| {
        let mut e = 0.0;
        for j in 0..nz {
            for i in 0..ny {
                let c = corners(i, j);
                let fl = local(f, &c);
                for (u, v) in &ops {
                    let gy: f64 = (0..4).map(|k| u[k] * fl[k]).sum();
                    let gz: f64 = (0..4).map(|k| v[k] * fl[k]).sum();
                    e += w * (gy * gy + gz * gz + eps2).powf(0.5 * (n + 1.0)) / (n + 1.0);
                }
                e -= load * fl.iter().sum::<f64>();
            }
        }
        e
    };
    // Band storage: lower band of half-width ny + 1.
    let bw = ny + 1;
    let mut f: Vec<f64> = (0..nu)
        .map(|k| {
            let (i, j) = (k % ny + 1, k / ny + 1);
            let y = i as f64 * dy;
            let m = (n + 1.0) / n;
            n / (n + 1.0)
                * (0.5f64.powf(m) - (0.5 - y).abs().powf(m))
                * (4.0 * j as f64 * dz).tanh()
        })
        .collect();
    let wall = 0.5f64.powf(1.0 / n);
    let mut eps = wall;
    loop {
        let eps2 = eps * eps;
        let mut e = energy(&f, eps2);
        for _ in 0..80 {
            let mut grad = vec![0.0; nu];
            let mut band = vec![0.0; nu * (bw + 1)];
            for j in 0..nz {
                for i in 0..ny {
                    let c = corners(i, j);
                    let fl = local(&f, &c);
                    for k in c.iter().flatten() {
                        grad[*k] -= load;
                    }
                    for (u, v) in &ops {
                        let gy: f64 = (0..4).map(|k| u[k] * fl[k]).sum();
                        let gz: f64 = (0..4).map(|k| v[k] * fl[k]).sum();
                        let s = gy * gy + gz * gz + eps2;
                        let mu = s.powf(0.5 * (n - 1.0));
                        let q: [f64; 4] = std::array::from_fn(|k| gy * u[k] + gz * v[k]);
                        for a in 0..4 {
                            let Some(ka) = c[a] else { continue };
                            grad[ka] += w * mu * q[a];
                            for b in 0..4 {
                                let Some(kb) = c[b] else { continue };
                                if kb <= ka {
                                    band[ka * (bw + 1) + (ka - kb)] += w
                                        * mu
                                        * (u[a] * u[b] + v[a] * v[b] + (n - 1.0) / s * q[a] * q[b]);
                                }
                            }
                        }
                    }
                }
            }
            // Banded Cholesky L Lᵀ in place (L[i][i−d] at band[i*(bw+1)+d]).
            for i in 0..nu {
                for d in (0..=bw.min(i)).rev() {
                    let jcol = i - d;
                    let mut sum = band[i * (bw + 1) + d];
                    for k in 1..=(bw - d).min(jcol) {
                        sum -= band[i * (bw + 1) + d + k] * band[jcol * (bw + 1) + k];
                    }
                    if d == 0 {
                        band[i * (bw + 1)] = sum.max(1e-300).sqrt();
                    } else {
                        band[i * (bw + 1) + d] = sum / band[jcol * (bw + 1)];
                    }
                }
            }
            let mut step: Vec<f64> = grad.iter().map(|g| -g).collect();
            for i in 0..nu {
                let mut s = step[i];
                for d in 1..=bw.min(i) {
                    s -= band[i * (bw + 1) + d] * step[i - d];
                }
                step[i] = s / band[i * (bw + 1)];
            }
            for i in (0..nu).rev() {
                let mut s = step[i];
                for d in 1..=bw.min(nu - 1 - i) {
                    s -= band[(i + d) * (bw + 1) + d] * step[i + d];
                }
                step[i] = s / band[i * (bw + 1)];
            }
            let dec: f64 = -grad.iter().zip(&step).map(|(a, b)| a * b).sum::<f64>();
            if dec <= 1e-12 * e.abs() {
                break;
            }
            let mut t = 1.0;
            loop {
                let trial: Vec<f64> = f.iter().zip(&step).map(|(a, b)| a + t * b).collect();
                let et = energy(&trial, eps2);
                if et <= e - 1e-4 * t * dec || t < 1e-8 {
                    f = trial;
                    e = et;
                    break;
                }
                t *= 0.5;
            }
        }
        if eps <= 1e-6 * wall {
            break;
        }
        eps *= 0.1;
    }
    // Quarter section → full section.
    let mut q = 0.0;
    for j in 0..nz {
        for i in 0..ny {
            q += load * local(&f, &corners(i, j)).iter().sum::<f64>();
        }
    }
    4.0 * q
}

#[cfg(test)]
mod tests {
    #[test]
    fn newtonian_square_duct() {
        // F(1, 1) from the series: 0.0351442537.
        let f = super::flux(1.0, 1.0);
        assert!((f / 0.035_144_253_7 - 1.0).abs() < 2e-4, "{f}");
    }
}
