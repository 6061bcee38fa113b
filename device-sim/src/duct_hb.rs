//! The sim's own forward model of Herschel–Bulkley flow in a rectangular
//! duct, `τ = τy + M γ̇ⁿ` (rigid where the stress is at most `τy`), kept
//! independent of the daemon's solver on purpose: a fit that is checked
//! against this sim is then not checked against itself.
//!
//! # Problem
//!
//! With `G = |∂p/∂x|`, `h ≤ b`, `α = h/b` and the yield number
//! `Y = τy/(G h)`, `Q = h³ (G h/M)^(1/n) F(n, α, Y)`, where `F = ∫ f` and `f`
//! minimises `J(f) = ∫ |∇f|^(n+1)/(n+1) + Y |∇f| − f` on `[0,1] × [0,1/α]`
//! with `f = 0` on the walls. Nothing flows for `Y ≥ Y_c(α)`, the inverse
//! Cheeger constant of the section (force balance on the largest plug, a
//! rectangle with corners rounded to radius `Y_c`):
//! `Y_c = (1 + 1/α − √((1/α − 1)² + π/α)) / (4 − π)`, independent of `n`;
//! `1/(2+√π) ≈ 0.2650` for the square, `→ ½` for a slot. The solver does not
//! use `Y_c` (it stops flowing by itself, see the tests); the table does.
//!
//! # Method (differs from a P1-triangle / faer solver in every part)
//!
//! * Quarter section by symmetry; tensor-product bilinear (Q1) elements with
//!   2×2 Gauss quadrature. Across the height the nodes follow
//!   `x = ½ φ(w(u))`, `u` uniform, `φ(s) = s − ½ sin(πs)/π` (half-size cells
//!   at the wall, where the sheared layer sits as `Y → Y_c`) and `w`
//!   piecewise linear so that a coarse node lies on the slot's plug edge
//!   `½ − Y` (otherwise the error jumps by ~10⁻³ whenever the edge crosses a
//!   cell). The short side gets the same cells for one half-height from the
//!   short wall; further along, cells grow by 1.3 per cell up to 16 times
//!   the base cell (refining there changes `F` by < 2·10⁻⁵).
//! * Papanastasiou regularisation of the yield term,
//!   `Y |∇f| → Y (|∇f| − (1 − e^(−m|∇f|))/m)` (a convex C² energy), and
//!   `(|∇f|² + ε²)^((n+1)/2)` for the power term. Newton on the energy with a
//!   hand-written banded Cholesky and Armijo backtracking, continuation
//!   `m = 10, 10², …, 10⁶` in units of the inverse largest shear rate, `ε`
//!   from `γ̇_max` down to `10⁻⁴ γ̇_max`. Regularisation error of the final
//!   `m = 10⁶`: ≲ 3·10⁻⁵ relative (each decade of `m` changes `F` ~10× less
//!   than the previous one; at `Y = 0.9 Y_c` the step `10⁵ → 10⁶` moves `F`
//!   by 2.7·10⁻⁴). Above `Y_c` the regularised creep leaves `F ≈ 10⁻⁶ F₀`.
//! * Two nested grids, 10 and 20 cells across the half-height, and
//!   Richardson extrapolation `F₂₀ + (F₂₀ − F₁₀)/3`.
//!
//! # Accuracy (measured; `t = Y/Y_c`)
//!
//! * `Y = 0`, `n = 1`, against the exact series: ≤ 2·10⁻⁶ for α = 1 … 0.1.
//! * Against a 20/40-cell extrapolation, over n = 0.3 … 1.5, α = 1 … 0.1
//!   (table look-up included): ≤ 2·10⁻⁴ for `t ≤ 0.45` (9·10⁻⁴ for α = 0.25),
//!   ≤ 1.2·10⁻³ for `t ≤ 0.65`, ≤ 5·10⁻³ for `0.8 ≤ t ≤ 0.9` (8·10⁻³ for
//!   n = 0.3, where `F` is already 10⁻⁴ `F₀`), ~1.5·10⁻² at `t = 0.92` and
//!   5–30 % at `t = 0.97`: there the sheared layer is one or two cells thick
//!   and every discrete problem stops flowing a little before `Y_c`, so `F`
//!   is underestimated. Relative to `F₀` the error is ≤ 3·10⁻⁴ `F₀`
//!   everywhere. For long ducts (α ≤ 0.25) the grid sequence converges
//!   faster than h² (ratios 6–13), so the h² extrapolation overshoots by up
//!   to 5·10⁻³ at `t = 0.8`.
//!
//! # Table in `Y`
//!
//! A scene evaluates `Q` at many `G`, hence many `Y`, for one fluid and
//! duct. Per `(n, α)` the solver runs once at `t ∈ {0, 0.1, …, 0.8, 0.85,
//! 0.9, 0.925, 0.95, 0.975}` and [`flux_hb`] interpolates
//! `g = (F/F₀)^(n/(n+1))` in `t`, with `g(1) = 0` (in a slot
//! `F ∝ (Y_c − Y)^((n+1)/n)`, so `g` ends linearly), by a monotone cubic
//! Hermite interpolant (three-point slopes limited to the Fritsch–Carlson
//! region), so `F` falls monotonically in `Y`. Interpolation error against
//! direct solves between the nodes: ≤ 10⁻⁴ for `t ≤ 0.45` (10⁻³ for long
//! ducts), ≤ 7·10⁻⁴ at `t = 0.75`, ≤ 3·10⁻³ at `t = 0.875`, the size of the
//! solves' own noise there. Tables are cached per `(n, α)` behind a
//! `OnceLock<Mutex<HashMap>>`, and the built-in scenes' node fluxes are
//! solved ahead of time ([`crate::duct_seed`]). Otherwise a first call per
//! `(n, α)` costs 0.3–0.7 s
//! (α ≥ 0.5) to ~1.1 s (α = 0.1–0.25) at opt-level 1 on a shared 2-core
//! machine, hardly less in release (the time goes into `powf`/`exp`); later
//! calls ~0.1 µs.
//!
//! # A finding worth knowing
//!
//! With a yield stress a long duct is not "a slot plus two ends": the
//! central plug is one rigid body along the whole length, so the end drag
//! slows it everywhere. At α = 0.1 the mid-plane velocity is 10–12 % below
//! the plane-Poiseuille value at `Y = 0.2–0.25` (1.5 % for n = 1 and 0.8 %
//! for n = 1.5 at `Y = 0.1`; at `Y = 0.25` the deficit is 25 %, 11 %, 5 %
//! for α = 0.2, 0.1, 0.05), whereas for `Y = 0` it is exact to 10⁻⁵. What does converge to the slot flux is the flux per
//! unit of *extra* width: `(F(α=0.1) − F(α=0.2))/5` is within 0.03–1.2 % of
//! the slot value.

use std::collections::HashMap;
use std::f64::consts::PI;
use std::sync::{Arc, Mutex, OnceLock};

/// Critical yield number `Y_c(α) = τy/(G h)` of the duct `h × b`, `α = h/b`:
/// the fluid is rigid for `Y ≥ Y_c`. Exact (inverse Cheeger constant of the
/// rectangle), the same for every `n`.
pub fn critical_yield_number(alpha: f64) -> f64 {
    let (a, b) = (1.0, 1.0 / alpha);
    (a + b - ((a - b) * (a - b) + PI * a * b).sqrt()) / (4.0 - PI)
}

/// Dimensionless Herschel–Bulkley flux `F(n, α, Y)`, with
/// `Q = h³ (G h/M)^(1/n) F` and `Y = τy/(G h)`; `0.0` for
/// `Y ≥ Y_c(α)` (no flow), `NaN` for `n ≤ 0`, `α ≤ 0`, `Y < 0` or non-finite
/// input. Meant for `α = h/b ≤ 1`; `α > 1` is folded onto `1/α`. The first
/// call per `(n, α)` builds a table in `Y` (0.3–1 s at opt-level 1), later
/// calls interpolate it (~0.1 µs). Accuracy: see the module docs.
pub fn flux_hb(n: f64, alpha: f64, yield_number: f64) -> f64 {
    let valid = [n, alpha, yield_number].iter().all(|x| x.is_finite())
        && n > 0.0
        && alpha > 0.0
        && yield_number >= 0.0;
    if !valid {
        return f64::NAN;
    }
    if alpha > 1.0 {
        // The same duct seen with the other side as `h`.
        return alpha.powf(-3.0 - 1.0 / n) * flux_hb(n, 1.0 / alpha, alpha * yield_number);
    }
    table(n, alpha).eval(yield_number)
}

/// Volumetric flow (m³/s) of a Herschel–Bulkley fluid through a duct of
/// sides `h_m × b_m` (either order) under the fully developed gradient
/// `gradient_pa_m` (its magnitude is used), yield stress `yield_stress_pa`,
/// consistency `consistency_m_pa_sn` (`M`, Pa·sⁿ) and flow index `n`.
/// Zero below the critical gradient `τy/(h Y_c)`.
pub fn flow_m3_s(
    h_m: f64,
    b_m: f64,
    gradient_pa_m: f64,
    yield_stress_pa: f64,
    consistency_m_pa_sn: f64,
    n: f64,
) -> f64 {
    let (h, b) = (h_m.min(b_m), h_m.max(b_m));
    let g = gradient_pa_m.abs();
    if g == 0.0 {
        return 0.0;
    }
    let y = yield_stress_pa.max(0.0) / (g * h);
    h.powi(3) * (g * h / consistency_m_pa_sn).powf(1.0 / n) * flux_hb(n, h / b, y)
}

/// Inverse of [`flow_m3_s`]: the fully developed gradient (Pa/m) that drives
/// `flow_m3_s` (its magnitude) through the duct. For zero flow this is the
/// critical gradient `τy/(h Y_c)` (the largest gradient that still moves
/// nothing). Bisection in `Y`, about 60 table look-ups.
pub fn gradient_pa_m(
    h_m: f64,
    b_m: f64,
    flow_m3_s: f64,
    yield_stress_pa: f64,
    consistency_m_pa_sn: f64,
    n: f64,
) -> f64 {
    let (h, b) = (h_m.min(b_m), h_m.max(b_m));
    let (q, tau_y, m) = (
        flow_m3_s.abs(),
        yield_stress_pa.max(0.0),
        consistency_m_pa_sn,
    );
    let alpha = h / b;
    if tau_y == 0.0 {
        // Power law: G = (M/h) (Q/(h³ F₀))ⁿ.
        return (m / h) * (q / (h.powi(3) * flux_hb(n, alpha, 0.0))).powf(n);
    }
    let yc = critical_yield_number(alpha);
    if q == 0.0 {
        return tau_y / (h * yc);
    }
    // Q(Y) = h³ (τy/(M Y))^(1/n) F(Y) falls monotonically from ∞ to 0 on
    // (0, Y_c): bisect for the Y that gives q, then G = τy/(h Y).
    let flow_at = |y: f64| h.powi(3) * (tau_y / (m * y)).powf(1.0 / n) * flux_hb(n, alpha, y);
    let (mut lo, mut hi) = (0.0, yc);
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if mid == 0.0 || flow_at(mid) > q {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let y = 0.5 * (lo + hi);
    if y <= 0.0 {
        // Flow so large that the yield stress is negligible.
        return (m / h) * (q / (h.powi(3) * flux_hb(n, alpha, 0.0))).powf(n);
    }
    tau_y / (h * y)
}

/// Nodes of the table in `t = Y/Y_c` (plus `t = 1`, where `F = 0`).
const T_NODES: [f64; 14] = [
    0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.925, 0.95, 0.975,
];

/// `F` for one `(n, α)` as a monotone cubic in `t = Y/Y_c`.
struct Table {
    n: f64,
    yc: f64,
    f0: f64,
    t: Vec<f64>,
    g: Vec<f64>,
    slope: Vec<f64>,
}

fn table(n: f64, alpha: f64) -> Arc<Table> {
    type Cache = Mutex<HashMap<(u64, u64), Arc<Table>>>;
    static CACHE: OnceLock<Cache> = OnceLock::new();
    let key = (n.to_bits(), alpha.to_bits());
    let cache = CACHE.get_or_init(|| Mutex::new(HashMap::new()));
    if let Some(t) = cache.lock().ok().and_then(|c| c.get(&key).cloned()) {
        return t;
    }
    // Built outside the lock: another thread may build the same table at
    // the same time; both results are identical.
    let t = Arc::new(build_table(n, alpha));
    if let Ok(mut c) = cache.lock() {
        c.insert(key, Arc::clone(&t));
    }
    t
}

/// The extrapolated fluxes at the table's nodes `t = Y/Y_c` (without
/// `t = 1`), solved: what [`flux_hb`] builds its table from on a first call
/// per `(n, α)`. For the seed's generator and its check
/// ([`crate::duct_seed`]).
pub fn node_fluxes(n: f64, alpha: f64) -> Vec<f64> {
    let yc = critical_yield_number(alpha);
    fluxes_extrapolated(n, alpha, &T_NODES.map(|t| t * yc))
}

fn build_table(n: f64, alpha: f64) -> Table {
    let yc = critical_yield_number(alpha);
    let ts: Vec<f64> = T_NODES.to_vec();
    let fs = match crate::duct_seed::yield_stress_fluxes(n, alpha) {
        Some(fs) => fs.to_vec(),
        None => node_fluxes(n, alpha),
    };
    let f0 = fs[0];
    let e = n / (n + 1.0);
    let mut t = ts;
    let mut g: Vec<f64> = fs.iter().map(|f| (f.max(0.0) / f0).powf(e)).collect();
    t.push(1.0);
    g.push(0.0);
    // Monotone data for a monotone interpolant (a guard: the solves are).
    for k in 1..g.len() {
        g[k] = g[k].min(g[k - 1]);
    }
    let slope = pchip_slopes(&t, &g);
    Table {
        n,
        yc,
        f0,
        t,
        g,
        slope,
    }
}

impl Table {
    fn eval(&self, y: f64) -> f64 {
        let t = y / self.yc;
        if t >= 1.0 {
            return 0.0;
        }
        // The last interval with t[k] ≤ t; t ≥ 0 = t[0].
        let k = self.t.partition_point(|&x| x <= t).saturating_sub(1);
        let k = k.min(self.t.len() - 2);
        let h = self.t[k + 1] - self.t[k];
        let s = (t - self.t[k]) / h;
        let (h00, h10) = (
            (1.0 + 2.0 * s) * (1.0 - s) * (1.0 - s),
            s * (1.0 - s) * (1.0 - s),
        );
        let (h01, h11) = (s * s * (3.0 - 2.0 * s), s * s * (s - 1.0));
        let g = h00 * self.g[k]
            + h10 * h * self.slope[k]
            + h01 * self.g[k + 1]
            + h11 * h * self.slope[k + 1];
        self.f0 * g.max(0.0).powf((self.n + 1.0) / self.n)
    }
}

/// Monotone Hermite slopes: three-point (parabola) estimates limited to the
/// Fritsch–Carlson monotonicity region.
fn pchip_slopes(t: &[f64], g: &[f64]) -> Vec<f64> {
    let k = t.len();
    let h: Vec<f64> = (0..k - 1).map(|i| t[i + 1] - t[i]).collect();
    let d: Vec<f64> = (0..k - 1).map(|i| (g[i + 1] - g[i]) / h[i]).collect();
    let mut s = vec![0.0; k];
    for i in 1..k - 1 {
        if d[i - 1] * d[i] > 0.0 {
            // Slope of the parabola through three nodes, clipped to the
            // monotonicity region |s| ≤ 3 min(|δ|) (Hyman's filter).
            let p = (h[i] * d[i - 1] + h[i - 1] * d[i]) / (h[i - 1] + h[i]);
            let cap = 3.0 * d[i - 1].abs().min(d[i].abs());
            s[i] = p.signum() * p.abs().min(cap);
        }
    }
    let end = |h0: f64, h1: f64, d0: f64, d1: f64| {
        let v = ((2.0 * h0 + h1) * d0 - h0 * d1) / (h0 + h1);
        if v * d0 <= 0.0 {
            0.0
        } else if d0 * d1 <= 0.0 && v.abs() > 3.0 * d0.abs() {
            3.0 * d0
        } else {
            v
        }
    };
    s[0] = end(h[0], h[1], d[0], d[1]);
    s[k - 1] = end(h[k - 2], h[k - 3], d[k - 2], d[k - 3]);
    s
}

/// Cells across the half-height on the coarse grid (the fine one has twice).
const BASE_CELLS: usize = 10;
/// Grading of the 1-D node spacing (`0` = uniform).
const GRADING: f64 = 0.5;
/// Growth of the cells along the long side beyond one half-height.
const GROWTH: f64 = 1.3;
/// Largest cell along the long side, in coarse cells across the half-height.
const MAX_CELL: f64 = 16.0;
/// Final Papanastasiou parameter times the largest shear rate.
const M_FINAL: f64 = 1e6;

/// Richardson-extrapolated fluxes at increasing yield numbers `ys`.
fn fluxes_extrapolated(n: f64, alpha: f64, ys: &[f64]) -> Vec<f64> {
    let (mut fc, mut ff) = (Vec::new(), Vec::new());
    ys.iter()
        .map(|&y| {
            let coarse = Mesh::new(alpha, BASE_CELLS, GRADING, 0, y);
            let fine = Mesh::new(alpha, BASE_CELLS, GRADING, 1, y);
            let qc = solve(&coarse, n, y, &mut fc);
            let qf = solve(&fine, n, y, &mut ff);
            // Out of the asymptotic range (the coarse grid has all but
            // stopped): keep the fine value rather than extrapolate.
            if qc < 0.5 * qf {
                qf
            } else {
                qf + (qf - qc) / 3.0
            }
        })
        .collect()
}

/// Tensor-product Q1 mesh of the quarter section `[0, ½] × [0, 1/(2α)]`;
/// walls at `y = 0` and `z = 0`, symmetry planes at the far sides.
struct Mesh {
    dy: Vec<f64>,
    dz: Vec<f64>,
}

/// Spacings of `coarse · split` cells on `[0, len]` from the wall at
/// `x = len φ(w(u))`, `u` uniform, `φ(s) = s − β sin(πs)/π` (finer at the
/// wall), `w` piecewise linear so that a coarse node falls on `edge` (the
/// slot's plug edge: without it the error jumps as the edge crosses cells).
fn mapped(len: f64, coarse: usize, split: usize, beta: f64, edge: f64) -> Vec<f64> {
    let phi = |s: f64| s - beta * (PI * s).sin() / PI;
    let target = edge / len;
    let mut knot = None;
    if target > 0.0 && target < 1.0 {
        let (mut lo, mut hi) = (0.0, 1.0);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if phi(mid) < target {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let s0 = 0.5 * (lo + hi);
        let k0 = (s0 * coarse as f64).round();
        if k0 >= 1.0 && k0 < coarse as f64 {
            knot = Some((k0 / coarse as f64, s0));
        }
    }
    let warp = |u: f64| match knot {
        Some((u0, s0)) if u <= u0 => u * s0 / u0,
        Some((u0, s0)) => s0 + (u - u0) * (1.0 - s0) / (1.0 - u0),
        None => u,
    };
    let cells = coarse * split;
    let x = |k: usize| len * phi(warp(k as f64 / cells as f64));
    (0..cells).map(|k| x(k + 1) - x(k)).collect()
}

impl Mesh {
    /// Base mesh with `cells` across the half-height, refined `level` times
    /// (each refinement halves every cell in computational space, so the
    /// meshes are nested and Richardson extrapolation applies).
    fn new(alpha: f64, cells: usize, beta: f64, level: u32, y: f64) -> Mesh {
        let split = 1usize << level;
        let edge = 0.5 - y;
        let dy = mapped(0.5, cells, split, beta, edge);
        let zmax = 0.5 / alpha;
        let dz = if zmax <= 0.625 {
            let nz = ((cells as f64) * zmax / 0.5).round().max(1.0) as usize;
            mapped(zmax, nz, split, beta, edge)
        } else {
            let mut dz = mapped(0.5, cells, split, beta, edge);
            let h0 = 0.5 / cells as f64;
            let rest = zmax - 0.5;
            let mut graded = Vec::new();
            let mut w = (1.0 + beta) * h0;
            let mut sum = 0.0;
            while sum < rest {
                w = (w * GROWTH).min(MAX_CELL * h0);
                graded.push(w);
                sum += w;
            }
            let scale = rest / sum / split as f64;
            for w in graded {
                dz.extend(std::iter::repeat_n(w * scale, split));
            }
            dz
        };
        Mesh { dy, dz }
    }

    fn ny(&self) -> usize {
        self.dy.len()
    }

    fn unknowns(&self) -> usize {
        self.dy.len() * self.dz.len()
    }

    /// Marks a wall node (value 0, not an unknown).
    const WALL: usize = usize::MAX;

    /// Unknown number of node `(i, j)`; `i` runs fastest, so the Hessian's
    /// half-bandwidth is `ny + 1`.
    fn node(&self, i: usize, j: usize) -> usize {
        if i == 0 || j == 0 {
            Self::WALL
        } else {
            (i - 1) + (j - 1) * self.ny()
        }
    }

    /// Corners of cell `(i, j)` counter-clockwise from `(y_i, z_j)`.
    fn corners(&self, i: usize, j: usize) -> [usize; 4] {
        [
            self.node(i, j),
            self.node(i + 1, j),
            self.node(i + 1, j + 1),
            self.node(i, j + 1),
        ]
    }
}

/// Reference derivatives `(∂ξ N_a, ∂η N_a)` of the bilinear shape functions
/// at the 2×2 Gauss points.
fn gauss_derivatives() -> [([f64; 4], [f64; 4]); 4] {
    let p = [0.5 - 0.5 / 3f64.sqrt(), 0.5 + 0.5 / 3f64.sqrt()];
    std::array::from_fn(|q| {
        let (xi, eta) = (p[q / 2], p[q % 2]);
        (
            [-(1.0 - eta), 1.0 - eta, eta, -eta],
            [-(1.0 - xi), -xi, xi, 1.0 - xi],
        )
    })
}

/// The regularised energy density and its derivatives in `s² = |∇f|²`.
struct Law {
    n: f64,
    y: f64,
    m: f64,
    eps2: f64,
}

impl Law {
    fn density(&self, s2: f64) -> f64 {
        let mut e = (s2 + self.eps2).powf(0.5 * (self.n + 1.0)) / (self.n + 1.0);
        if self.y > 0.0 {
            let ms = self.m * s2.sqrt();
            e += self.y * (ms + (-ms).exp_m1()) / self.m;
        }
        e
    }

    /// `(κ, β)` with energy gradient `κ ∇f` and Hessian `κ I + β ∇f ∇fᵀ`.
    fn tangent(&self, s2: f64) -> (f64, f64) {
        let se2 = s2 + self.eps2;
        let c = se2.powf(0.5 * (self.n - 1.0));
        let mut kappa = c;
        let mut beta = if se2 > 0.0 {
            c * (self.n - 1.0) / se2
        } else {
            0.0
        };
        if self.y > 0.0 {
            let s = s2.sqrt();
            let ms = self.m * s;
            if ms > 1e-6 {
                let em1 = (-ms).exp_m1();
                let a = -self.y * em1 / s;
                let b = self.y * self.m * (1.0 + em1);
                kappa += a;
                beta += (b - a) / s2;
            } else {
                // Series near s = 0: a ≈ Y m (1 − ms/2), b − a ≈ −Y m² s/2.
                kappa += self.y * self.m * (1.0 - 0.5 * ms);
                if s > 0.0 {
                    beta -= 0.5 * self.y * self.m * self.m / s;
                }
            }
        }
        (kappa, beta)
    }
}

struct Discrete<'a> {
    mesh: &'a Mesh,
    ops: [([f64; 4], [f64; 4]); 4],
}

impl Discrete<'_> {
    fn local(f: &[f64], c: &[usize; 4]) -> [f64; 4] {
        c.map(|k| if k == Mesh::WALL { 0.0 } else { f[k] })
    }

    fn gradient_at(u: &[f64; 4], v: &[f64; 4], fl: &[f64; 4], dy: f64, dz: f64) -> (f64, f64) {
        let gy = (u[0] * fl[0] + u[1] * fl[1] + u[2] * fl[2] + u[3] * fl[3]) / dy;
        let gz = (v[0] * fl[0] + v[1] * fl[1] + v[2] * fl[2] + v[3] * fl[3]) / dz;
        (gy, gz)
    }

    fn energy(&self, f: &[f64], law: &Law) -> f64 {
        let mut e = 0.0;
        for (j, &dz) in self.mesh.dz.iter().enumerate() {
            for (i, &dy) in self.mesh.dy.iter().enumerate() {
                let fl = Self::local(f, &self.mesh.corners(i, j));
                let mut cell = 0.0;
                for (u, v) in &self.ops {
                    let (gy, gz) = Self::gradient_at(u, v, &fl, dy, dz);
                    cell += law.density(gy * gy + gz * gz);
                }
                e += dy * dz / 4.0 * (cell - fl.iter().sum::<f64>());
            }
        }
        e
    }

    /// Flux of the whole section (four quarters).
    fn flux(&self, f: &[f64]) -> f64 {
        let mut q = 0.0;
        for (j, &dz) in self.mesh.dz.iter().enumerate() {
            for (i, &dy) in self.mesh.dy.iter().enumerate() {
                q += dy * dz / 4.0 * Self::local(f, &self.mesh.corners(i, j)).iter().sum::<f64>();
            }
        }
        4.0 * q
    }

    /// Energy gradient into `grad`, lower band of the Hessian into `band`
    /// (row `r` holds `H[r][r − d]` at `r (w + 1) + d`, `w = ny + 1`);
    /// returns the largest shear rate at a Gauss point.
    fn assemble(&self, f: &[f64], law: &Law, grad: &mut [f64], band: &mut [f64]) -> f64 {
        let row = self.mesh.ny() + 2;
        grad.fill(0.0);
        band.fill(0.0);
        let mut s2max: f64 = 0.0;
        for (j, &dz) in self.mesh.dz.iter().enumerate() {
            for (i, &dy) in self.mesh.dy.iter().enumerate() {
                let c = self.mesh.corners(i, j);
                let fl = Self::local(f, &c);
                let w = dy * dz / 4.0;
                let mut ge = [-w; 4];
                let mut he = [[0.0; 4]; 4];
                for (u, v) in &self.ops {
                    let (gy, gz) = Self::gradient_at(u, v, &fl, dy, dz);
                    let s2 = gy * gy + gz * gz;
                    s2max = s2max.max(s2);
                    let (kappa, beta) = law.tangent(s2);
                    let du = u.map(|x| x / dy);
                    let dv = v.map(|x| x / dz);
                    let q: [f64; 4] = std::array::from_fn(|a| gy * du[a] + gz * dv[a]);
                    for a in 0..4 {
                        ge[a] += w * kappa * q[a];
                        for b in 0..=a {
                            he[a][b] +=
                                w * (kappa * (du[a] * du[b] + dv[a] * dv[b]) + beta * q[a] * q[b]);
                        }
                    }
                }
                for a in 0..4 {
                    if c[a] == Mesh::WALL {
                        continue;
                    }
                    grad[c[a]] += ge[a];
                    for b in 0..4 {
                        if c[b] == Mesh::WALL || c[b] > c[a] {
                            continue;
                        }
                        let h = if b <= a { he[a][b] } else { he[b][a] };
                        band[c[a] * row + (c[a] - c[b])] += h;
                    }
                }
            }
        }
        s2max.sqrt()
    }
}

/// In-place banded Cholesky `A = L Lᵀ` of the band layout of
/// [`Discrete::assemble`] with half-bandwidth `w`.
fn cholesky(band: &mut [f64], size: usize, w: usize) {
    let row = w + 1;
    for r in 0..size {
        let lo = r.saturating_sub(w);
        for c in lo..=r {
            // L[r][k] L[c][k] for k in max(lo, c − w)..c, both stored
            // contiguously (k descending) after the (r, c) and (c, c) slots.
            let len = c - lo.max(c.saturating_sub(w));
            let (ar, ac) = (r * row + (r - c), c * row);
            let dot: f64 = band[ar + 1..ar + 1 + len]
                .iter()
                .zip(&band[ac + 1..ac + 1 + len])
                .map(|(x, y)| x * y)
                .sum();
            let s = band[ar] - dot;
            if c == r {
                band[ar] = s.max(1e-300).sqrt();
            } else {
                band[ar] = s / band[ac];
            }
        }
    }
}

/// Solve `L Lᵀ x = b` in place after [`cholesky`].
fn cholesky_solve(band: &[f64], size: usize, w: usize, x: &mut [f64]) {
    let row = w + 1;
    for r in 0..size {
        let mut s = x[r];
        for k in r.saturating_sub(w)..r {
            s -= band[r * row + (r - k)] * x[k];
        }
        x[r] = s / band[r * row];
    }
    for r in (0..size).rev() {
        let mut s = x[r];
        for k in (r + 1)..size.min(r + w + 1) {
            s -= band[k * row + (k - r)] * x[k];
        }
        x[r] = s / band[r * row];
    }
}

/// Minimise the discrete energy at yield number `y`, starting from `f`
/// (resized to zeros if it does not fit the mesh); returns the flux and
/// leaves the solution in `f`.
fn solve(mesh: &Mesh, n: f64, y: f64, f: &mut Vec<f64>) -> f64 {
    let disc = Discrete {
        mesh,
        ops: gauss_derivatives(),
    };
    let size = mesh.unknowns();
    let w = mesh.ny() + 1;
    if f.len() != size {
        *f = vec![0.0; size];
    }
    let mut grad = vec![0.0; size];
    let mut band = vec![0.0; size * (w + 1)];
    let mut trial = vec![0.0; size];
    // Shear-rate scale: the slot's wall shear rate at Y = 0 until measured.
    let mut gref = 0.5f64.powf(1.0 / n);
    // Continuation (m γ̇_ref, ε/γ̇_ref).
    let stages: Vec<(f64, f64)> = if y == 0.0 {
        if n == 1.0 {
            vec![(0.0, 0.0)]
        } else {
            (0..7).map(|k| (0.0, 10f64.powi(-k))).collect()
        }
    } else {
        let mut v = Vec::new();
        let mut m = 10.0;
        while m < M_FINAL {
            v.push((m, (10.0 / m).max(1e-4)));
            m *= 10.0;
        }
        v.push((M_FINAL, (10.0 / M_FINAL).max(1e-4)));
        v
    };
    let last = stages.len() - 1;
    for (k, &(m, e)) in stages.iter().enumerate() {
        let law = Law {
            n,
            y,
            m: m / gref,
            eps2: (e * gref).powi(2),
        };
        let tol = if k == last { 1e-13 } else { 1e-7 };
        let mut en = disc.energy(f, &law);
        for _ in 0..100 {
            let smax = disc.assemble(f, &law, &mut grad, &mut band);
            if k == 0 && y > 0.0 {
                gref = smax.max(1e-6 * 0.5f64.powf(1.0 / n));
            }
            cholesky(&mut band, size, w);
            let mut step: Vec<f64> = grad.iter().map(|g| -g).collect();
            cholesky_solve(&band, size, w, &mut step);
            let dec: f64 = -grad.iter().zip(&step).map(|(a, b)| a * b).sum::<f64>();
            if dec <= tol * en.abs().max(1e-12) {
                break;
            }
            let mut t = 1.0;
            loop {
                for ((x, a), b) in trial.iter_mut().zip(f.iter()).zip(&step) {
                    *x = a + t * b;
                }
                let et = disc.energy(&trial, &law);
                if et <= en - 1e-4 * t * dec || t < 1e-10 {
                    std::mem::swap(f, &mut trial);
                    en = et;
                    break;
                }
                t *= 0.5;
            }
        }
    }
    disc.flux(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn newtonian_series(alpha: f64) -> f64 {
        let mut s = 0.0;
        let mut k = 1.0;
        while k < 400.0 {
            s += (k * PI / (2.0 * alpha)).tanh() / k.powi(5);
            k += 2.0;
        }
        (1.0 - 192.0 * alpha / PI.powi(5) * s) / (12.0 * alpha)
    }

    /// Plane-Poiseuille Herschel–Bulkley flux per unit width of a slot of
    /// unit height: `q = (2n/(n+1)) a^((n+1)/n) (Y + a (n+1)/(2n+1))`,
    /// `a = ½ − Y` the sheared thickness on each side of the plug.
    pub(super) fn slot_flux(n: f64, y: f64) -> f64 {
        let a = (0.5 - y).max(0.0);
        2.0 * n / (n + 1.0) * a.powf((n + 1.0) / n) * (y + a * (n + 1.0) / (2.0 * n + 1.0))
    }

    #[test]
    fn newtonian_limit_matches_series() {
        // Through the table for two ducts, the solver alone (cheaper) for
        // the long ones.
        for alpha in [1.0, 0.5, 0.25, 0.1] {
            let f = if alpha >= 0.5 {
                flux_hb(1.0, alpha, 0.0)
            } else {
                fluxes_extrapolated(1.0, alpha, &[0.0])[0]
            };
            let ex = newtonian_series(alpha);
            println!(
                "α={alpha}: F(1, α, 0) = {f:.8}, series {ex:.8}, {:+.1e}",
                f / ex - 1.0
            );
            assert!((f / ex - 1.0).abs() < 1e-4, "α = {alpha}: {f} vs {ex}");
        }
    }

    #[test]
    fn critical_yield_number_of_the_square_and_the_slot() {
        let yc = critical_yield_number(1.0);
        assert!((yc - 1.0 / (2.0 + PI.sqrt())).abs() < 1e-14, "{yc}");
        assert!((critical_yield_number(1e-6) - 0.5).abs() < 1e-3);
        // F is exactly 0 at and above Y_c.
        assert_eq!(flux_hb(1.0, 1.0, yc), 0.0);
        assert_eq!(flux_hb(0.5, 0.3, 1.02 * critical_yield_number(0.3)), 0.0);
    }

    /// The solver knows nothing of `Y_c`: it has to stop flowing by itself.
    #[test]
    fn solver_stops_flowing_at_the_critical_yield_number() {
        for (n, alpha) in [(1.0, 1.0), (0.5, 0.5)] {
            let yc = critical_yield_number(alpha);
            let ys = [0.0, 0.9 * yc, 0.97 * yc, 1.02 * yc];
            let f = fluxes_extrapolated(n, alpha, &ys);
            let r: Vec<f64> = f.iter().map(|x| x / f[0]).collect();
            println!("n={n} α={alpha} Y_c={yc:.5}: F₀={:.6e}, F/F₀ at t = 0.9, 0.97, 1.02: {:.2e} {:.2e} {:.2e}", f[0], r[1], r[2], r[3]);
            assert!(r[1] > 1e-3 && r[2] > 1e-5 && r[2] < r[1], "{r:?}");
            assert!(r[3].abs() < 1e-5 && r[3] < 0.1 * r[2], "{r:?}");
        }
    }

    #[test]
    fn flux_decreases_monotonically_in_yield_number() {
        for (n, alpha) in [(1.0, 1.0), (0.3, 0.5), (1.5, 0.1)] {
            let yc = critical_yield_number(alpha);
            let mut prev = f64::INFINITY;
            for k in 0..=210 {
                let t = k as f64 * 0.005;
                let f = flux_hb(n, alpha, t * yc);
                if t < 1.0 {
                    assert!(
                        f > 0.0 && f < prev,
                        "n={n} α={alpha} t={t}: {f} after {prev}"
                    );
                } else {
                    assert_eq!(f, 0.0);
                }
                prev = f;
            }
        }
    }

    /// A slot-like duct carries the plane-Poiseuille flux per unit width in
    /// its middle: the flux difference of two ducts of different widths (the
    /// end corrections cancel), and the solution's trace on the mid-plane.
    #[test]
    fn slot_like_duct_carries_the_plane_poiseuille_flux_in_its_middle() {
        for (n, y) in [(0.5, 0.2), (1.0, 0.25), (1.5, 0.1)] {
            let q = slot_flux(n, y);
            let (f1, f2) = (
                fluxes_extrapolated(n, 0.1, &[y])[0],
                fluxes_extrapolated(n, 0.2, &[y])[0],
            );
            let middle = (f1 - f2) / 5.0;
            let total = 0.1 * f1;
            let mesh = Mesh::new(0.1, BASE_CELLS, GRADING, 1, y);
            let mut f = Vec::new();
            solve(&mesh, n, y, &mut f);
            let ny = mesh.ny();
            let last = (mesh.dz.len() - 1) * ny;
            // Trapezoid rule on the nodal trace = its exact integral.
            let mut trace = 0.0;
            let mut prev = 0.0;
            for (i, dy) in mesh.dy.iter().enumerate() {
                trace += 0.5 * dy * (prev + f[last + i]);
                prev = f[last + i];
            }
            trace *= 2.0;
            println!(
                "n={n} Y={y}: slot {q:.6e}, middle {:+.1e}, trace {:+.1e}, total/width {:+.1e}",
                middle / q - 1.0,
                trace / q - 1.0,
                total / q - 1.0
            );
            assert!((middle / q - 1.0).abs() < 2e-2, "{middle} vs {q}");
            assert!(trace < q && trace > 0.8 * q, "{trace} vs {q}");
            assert!(total < trace && total > 0.75 * q, "{total} vs {q}");
        }
    }

    /// The table against direct solves between its nodes: within 1e-3 up to
    /// `t = 0.75`, 5e-3 at `t = 0.875` (measured 3e-3; the solves themselves
    /// carry discretisation noise of that size there).
    #[test]
    fn interpolation_matches_direct_solves() {
        for (n, alpha) in [(1.0, 1.0), (0.5, 0.5), (1.5, 0.25)] {
            let yc = critical_yield_number(alpha);
            let ts = [0.05, 0.45, 0.75, 0.875];
            let ys: Vec<f64> = ts.iter().map(|t| t * yc).collect();
            let direct = fluxes_extrapolated(n, alpha, &ys);
            for k in 0..ts.len() {
                let e = flux_hb(n, alpha, ys[k]) / direct[k] - 1.0;
                println!("n={n} α={alpha} t={}: interpolation error {e:+.1e}", ts[k]);
                let tol = if ts[k] < 0.8 { 1e-3 } else { 5e-3 };
                assert!(e.abs() < tol, "n={n} α={alpha} t={}: {e}", ts[k]);
            }
        }
    }

    #[test]
    fn si_flow_scales_and_inverts() {
        let (h, b, m, n) = (0.01, 0.04, 0.5, 0.6);
        // No yield stress: homogeneous of degree 1/n in G.
        let q1 = flow_m3_s(h, b, 2000.0, 0.0, m, n);
        let q2 = flow_m3_s(b, h, -4000.0, 0.0, m, n);
        assert!((q2 / q1 - 2f64.powf(1.0 / n)).abs() < 1e-12, "{q1} {q2}");
        // Yield stress: nothing below the critical gradient, flow above it.
        let tau_y = 5.0;
        let gc = tau_y / (h * critical_yield_number(h / b));
        assert_eq!(flow_m3_s(h, b, 0.999 * gc, tau_y, m, n), 0.0);
        let g = 3.0 * gc;
        let q = flow_m3_s(h, b, g, tau_y, m, n);
        assert!(q > 0.0 && q < flow_m3_s(h, b, g, 0.0, m, n));
        let back = gradient_pa_m(h, b, q, tau_y, m, n);
        assert!((back / g - 1.0).abs() < 1e-9, "{back} vs {g}");
        assert!((gradient_pa_m(h, b, 0.0, tau_y, m, n) / gc - 1.0).abs() < 1e-12);
        assert!((gradient_pa_m(h, b, q1, 0.0, m, n) / 2000.0 - 1.0).abs() < 1e-12);
    }

    #[test]
    fn aspect_ratio_above_one_is_folded_and_bad_input_is_nan() {
        let (n, y) = (0.6, 0.05);
        let direct = flux_hb(n, 0.5, 2.0 * y) * 2f64.powf(-3.0 - 1.0 / n);
        assert!((flux_hb(n, 2.0, y) / direct - 1.0).abs() < 1e-12);
        assert!(flux_hb(0.0, 1.0, 0.1).is_nan());
        assert!(flux_hb(1.0, -1.0, 0.1).is_nan());
        assert!(flux_hb(1.0, 1.0, -0.1).is_nan());
        assert!(flux_hb(f64::NAN, 1.0, 0.1).is_nan());
    }
}

#[cfg(test)]
mod reference {
    use super::*;

    /// 20/40 extrapolation at the given yield numbers.
    fn fine_ref(n: f64, alpha: f64, ys: &[f64]) -> Vec<f64> {
        let (mut fc, mut ff) = (Vec::new(), Vec::new());
        ys.iter()
            .map(|&y| {
                let coarse = Mesh::new(alpha, BASE_CELLS, GRADING, 1, y);
                let fine = Mesh::new(alpha, BASE_CELLS, GRADING, 2, y);
                let qc = solve(&coarse, n, y, &mut fc);
                let qf = solve(&fine, n, y, &mut ff);
                qf + (qf - qc) / 3.0
            })
            .collect()
    }

    #[test]
    #[ignore]
    fn compare_with_finer() {
        let ts = [0.0, 0.05, 0.25, 0.45, 0.65, 0.8, 0.85, 0.9, 0.92, 0.97];
        for &(n, a) in &[
            (1.0, 1.0),
            (0.3, 1.0),
            (1.5, 1.0),
            (0.5, 0.5),
            (1.0, 0.25),
            (0.7, 0.1),
        ] {
            let yc = critical_yield_number(a);
            let ys: Vec<f64> = ts.iter().map(|t| t * yc).collect();
            let r = fine_ref(n, a, &ys);
            let direct = fluxes_extrapolated(n, a, &ys);
            let mut line = String::new();
            for k in 0..ts.len() {
                let f = flux_hb(n, a, ys[k]);
                line += &format!(
                    " t={}: tab {:+.1e} dir {:+.1e} (F/F0={:.2e});",
                    ts[k],
                    f / r[k] - 1.0,
                    direct[k] / r[k] - 1.0,
                    r[k] / r[0]
                );
            }
            println!("n={n} a={a}{line}");
        }
    }
}
