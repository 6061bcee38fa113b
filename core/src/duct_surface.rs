//! The duct surfaces shipped with the crate: `F(n, α)` and `F(n, α, Y)`
//! over the whole supported range, computed offline by the solvers of
//! [`crate::duct`] and [`crate::duct_hb`] and interpolated here, so that a
//! station (and the process that runs it) starts without a single solve.
//!
//! What it owns: the generated node values (`duct_surface_data.rs`, written
//! by `cargo run -p rheo-core --release --example duct_surface -- write`),
//! their interpolation across `α`, the error bound that comes with them and
//! the fingerprint of the sources they were generated from. What it must not
//! do: solve a duct (the solvers stay for `rheod model helical`, the
//! generator and the tests that check this surface against them).
//!
//! **Layout.** For each shipped aspect ratio `α_k` the file holds the values
//! a [`FluxTable`] (or [`HbFluxTable`]) interpolates between, at the same
//! Chebyshev nodes in `ln n` (and `Y/Y_c`), with the solver's relative error
//! estimate of each. The `α_k` are Chebyshev nodes of `[ALPHA_MIN,
//! ALPHA_MAX]`, so the surface is a tensor Chebyshev interpolant: across `α`
//! each node value is interpolated as the tables interpolate across `n`, and
//! the result builds an ordinary table for the asked `α`
//! ([`FluxTable::from_node_values`]).
//!
//! **Error.** Three parts, each stated in the file or the table:
//! the node solves' own estimate (`*_NODE_ERRORS`, at most the solvers'
//! tolerance of 1e-4), the interpolation across `α` (`*_ALPHA_ERROR`: the
//! largest difference between the interpolant and fresh solves at the check
//! ratios between the shipped ones, found when the file was generated), and
//! the interpolation across `n` (and `Y`), the table's `tail`.
//! [`power_law_error_bound`] and [`hb_error_bound`] add them (the node
//! errors carried through the interpolation weights, the `α` part doubled,
//! as it is a largest seen, not a proven bound); the tests check the bound
//! against the solvers at seeded random points. Where the yield-stress
//! solver cannot meet 1e-4 (the most slender sections, a few nodes), the
//! generator relaxes that ratio's tolerance and the surface carries the
//! larger estimate: the bound says so, rather than the station being left
//! without a table.

use crate::duct::{self, DuctError, FluxTable, TABLE_NODES};
use crate::duct_hb::{self, DuctHbError, HbFluxTable, TABLE_NODES_N, TABLE_NODES_Y};
use std::f64::consts::PI;

#[allow(clippy::all, clippy::pedantic)]
#[rustfmt::skip]
mod data {
    include!("duct_surface_data.rs");
}

pub use data::{HB_ALPHA_NODES, PL_ALPHA_NODES, SOURCE_HASH};

/// Values per aspect ratio of the Herschel–Bulkley surface.
pub const HB_NODES: usize = TABLE_NODES_N * TABLE_NODES_Y;

/// The files the surface depends on, relative to the crate's root: the
/// solvers, their grid (and the tables beside them), and the generator.
/// This file is not among them: its interpolation uses the node values but
/// does not make them. A change to any of them, without
/// a regenerated surface, fails the test `the_surface_is_from_these_sources`.
pub const SOURCE_FILES: [&str; 4] = [
    "src/duct.rs",
    "src/duct_grid.rs",
    "src/duct_hb.rs",
    "examples/duct_surface.rs",
];

/// FNV-1a (64 bit) over the files' code, each followed by a zero byte: the
/// fingerprint the generated file records in [`SOURCE_HASH`]. A file's code
/// is its text up to its first test module (a line `#[cfg(test)]` at the
/// margin), without whitespace: tests don't make the surface and neither
/// does layout, so editing the one or running `cargo fmt` needs no new file.
pub fn fingerprint<'a>(texts: impl IntoIterator<Item = &'a str>) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |b: u8| {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    };
    for text in texts {
        let text = text.replace("\r\n", "\n");
        let code = match text.find("\n#[cfg(test)]\n") {
            Some(i) => &text[..i],
            None => &text[..],
        };
        for b in code.bytes().filter(|b| !b.is_ascii_whitespace()) {
            eat(b);
        }
        eat(0);
    }
    h
}

/// The `K` shipped aspect ratios: Chebyshev nodes `cos(π (k + ½)/K)` of
/// `[ALPHA_MIN, ALPHA_MAX]`, the largest first.
pub fn alpha_nodes(k: usize) -> Vec<f64> {
    (0..k)
        .map(|i| from_unit((PI * (i as f64 + 0.5) / k as f64).cos()))
        .collect()
}

/// The ratios between the shipped ones (the midpoints of the Chebyshev
/// variable) at which the generator measures the interpolation's error.
pub fn alpha_check_points(k: usize) -> Vec<f64> {
    (1..k)
        .map(|i| from_unit((PI * i as f64 / k as f64).cos()))
        .collect()
}

fn to_unit(alpha: f64) -> f64 {
    (2.0 * alpha - (duct::ALPHA_MIN + duct::ALPHA_MAX)) / (duct::ALPHA_MAX - duct::ALPHA_MIN)
}

fn from_unit(x: f64) -> f64 {
    0.5 * (duct::ALPHA_MIN + duct::ALPHA_MAX) + 0.5 * (duct::ALPHA_MAX - duct::ALPHA_MIN) * x
}

/// The weights that interpolate values at the `k` Chebyshev nodes to the
/// point `x ∈ [−1, 1]`: `Σ_i w_i v_i` is the degree `k − 1` interpolant
/// (the coefficients `c_m = (2/K) Σ_i v_i T_m(x_i)`, summed at `x`).
fn weights(k: usize, x: f64) -> Vec<f64> {
    let x = x.clamp(-1.0, 1.0);
    let theta: Vec<f64> = (0..k).map(|i| PI * (i as f64 + 0.5) / k as f64).collect();
    // T_m(x) by the recurrence.
    let mut t = vec![0.0; k];
    t[0] = 1.0;
    if k > 1 {
        t[1] = x;
    }
    for m in 2..k {
        t[m] = 2.0 * x * t[m - 1] - t[m - 2];
    }
    theta
        .iter()
        .map(|&th| {
            let s: f64 = (1..k).map(|m| (m as f64 * th).cos() * t[m]).sum();
            (1.0 + 2.0 * s) / k as f64
        })
        .collect()
}

/// Each column of `rows` (one row per shipped ratio, [`alpha_nodes`]'
/// order) interpolated to `alpha`.
pub fn interpolate<const N: usize>(rows: &[[f64; N]], alpha: f64) -> [f64; N] {
    let w = weights(rows.len(), to_unit(alpha));
    std::array::from_fn(|j| rows.iter().zip(&w).map(|(r, w)| r[j] * w).sum())
}

fn largest<const N: usize>(rows: &[[f64; N]]) -> f64 {
    rows.iter().flatten().fold(0.0f64, |m, &e| m.max(e))
}

/// The node errors carried to `alpha`: each node's `Σ_k |w_k| e_k` (the
/// interpolant of values off by at most `e_k` is off by at most that), the
/// largest over the nodes.
fn carried_error<const N: usize>(errors: &[[f64; N]], alpha: f64) -> f64 {
    let w = weights(errors.len(), to_unit(alpha));
    (0..N)
        .map(|j| {
            errors
                .iter()
                .zip(&w)
                .map(|(e, w)| e[j] * w.abs())
                .sum::<f64>()
        })
        .fold(0.0f64, f64::max)
}

/// The power-law table for aspect ratio `alpha`, from the shipped surface:
/// no solve, microseconds. Its `node_error` is the surface's node and
/// `α` error together ([`power_law_error_bound`] adds its tail).
pub fn power_law(alpha: f64) -> Result<FluxTable, DuctError> {
    if !(duct::ALPHA_MIN - 1e-12..=duct::ALPHA_MAX + 1e-12).contains(&alpha) || !alpha.is_finite() {
        return Err(DuctError::OutOfRange {
            what: "alpha",
            value: alpha,
            min: duct::ALPHA_MIN,
            max: duct::ALPHA_MAX,
        });
    }
    let values = interpolate::<TABLE_NODES>(&data::PL_VALUES, alpha);
    let error = carried_error(&data::PL_NODE_ERRORS, alpha) + 2.0 * data::PL_ALPHA_ERROR;
    Ok(FluxTable::from_node_values(alpha, &values, error))
}

/// The Herschel–Bulkley table for aspect ratio `alpha`, from the shipped
/// surface: no solve (a build by the solver takes 4–93 s of two cores).
pub fn herschel_bulkley(alpha: f64) -> Result<HbFluxTable, DuctHbError> {
    if !(duct_hb::ALPHA_MIN - 1e-12..=duct_hb::ALPHA_MAX + 1e-12).contains(&alpha)
        || !alpha.is_finite()
    {
        return Err(DuctHbError::OutOfRange {
            what: "alpha",
            value: alpha,
            min: duct_hb::ALPHA_MIN,
            max: duct_hb::ALPHA_MAX,
        });
    }
    let values = interpolate::<HB_NODES>(&data::HB_VALUES, alpha);
    let error = carried_error(&data::HB_NODE_ERRORS, alpha) + 2.0 * data::HB_ALPHA_ERROR;
    Ok(HbFluxTable::from_node_values(alpha, &values, error))
}

/// The stated bound on `|ln F_surface − ln F|` of [`power_law`]'s table at
/// any `n` for its `α`: the node errors carried to `α` (each row's weighted
/// by its interpolation weight's size) + twice the largest `α` error seen +
/// the table's own `n` tail.
pub fn power_law_error_bound(table: &FluxTable) -> f64 {
    table.node_error + table.tail
}

/// The same for [`herschel_bulkley`]'s table, over `(n, α, Y)`.
pub fn hb_error_bound(table: &HbFluxTable) -> f64 {
    table.node_error + table.tail
}

/// What the shipped file says of itself, for `rheod model helical` and the
/// docs: the solver's version (the sources' fingerprint), the ratios, and the
/// three error parts.
#[derive(Debug, Clone, PartialEq)]
pub struct SurfaceInfo {
    /// [`SOURCE_HASH`].
    pub source_hash: u64,
    /// Shipped aspect ratios of the power-law surface.
    pub power_law_alphas: usize,
    /// Largest node error of the power-law surface.
    pub power_law_node_error: f64,
    /// Largest `α` interpolation error seen, power law.
    pub power_law_alpha_error: f64,
    /// Shipped aspect ratios of the Herschel–Bulkley surface.
    pub hb_alphas: usize,
    /// Largest node error of the Herschel–Bulkley surface.
    pub hb_node_error: f64,
    /// Largest `α` interpolation error seen, Herschel–Bulkley.
    pub hb_alpha_error: f64,
}

/// The shipped file's own figures.
pub fn info() -> SurfaceInfo {
    SurfaceInfo {
        source_hash: SOURCE_HASH,
        power_law_alphas: PL_ALPHA_NODES,
        power_law_node_error: largest(&data::PL_NODE_ERRORS),
        power_law_alpha_error: data::PL_ALPHA_ERROR,
        hb_alphas: HB_ALPHA_NODES,
        hb_node_error: largest(&data::HB_NODE_ERRORS),
        hb_alpha_error: data::HB_ALPHA_ERROR,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use device_sim::rng::Rng;

    #[test]
    fn the_surface_is_from_these_sources() {
        let texts = SOURCE_FILES.map(|f| {
            let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(f);
            std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        });
        let now = fingerprint(texts.iter().map(String::as_str));
        assert_eq!(
            now, SOURCE_HASH,
            "the duct solver or the surface generator changed since \
             src/duct_surface_data.rs was generated (fingerprint {now:#018x}, \
             file {SOURCE_HASH:#018x}): run \
             `cargo run -p rheo-core --release --example duct_surface -- write`"
        );
    }

    #[test]
    fn the_fingerprint_leaves_out_tests_and_layout() {
        let with_tests = "fn a() {}\n\n#[cfg(test)]\nmod tests {}\n";
        assert_eq!(fingerprint(["fn a() {}\n"]), fingerprint([with_tests]));
        assert_ne!(
            fingerprint(["fn a() {}\n"]),
            fingerprint(["fn a() {}\n\nfn b() {}\n"])
        );
        assert_eq!(fingerprint(["x\r\ny"]), fingerprint(["x\ny"]));
        assert_eq!(
            fingerprint(["fn a(x: u8) {\n    x\n}\n"]),
            fingerprint(["fn a(x: u8) { x }"])
        );
        assert_ne!(fingerprint(["fn a() {}"]), fingerprint(["fn b() {}"]));
        // Files are kept apart: moving text between them changes it.
        assert_ne!(fingerprint(["ab", "c"]), fingerprint(["a", "bc"]));
    }

    #[test]
    fn the_weights_reproduce_a_polynomial_and_the_nodes() {
        let k = 7;
        let nodes: Vec<f64> = (0..k)
            .map(|i| (PI * (i as f64 + 0.5) / k as f64).cos())
            .collect();
        let p = |x: f64| 1.0 - 2.0 * x + 0.5 * x.powi(3) - 0.25 * x.powi(6);
        for x in [-1.0, -0.3, 0.0, 0.41, 1.0] {
            let w = weights(k, x);
            let v: f64 = nodes.iter().zip(&w).map(|(xi, w)| p(*xi) * w).sum();
            assert!((v - p(x)).abs() < 1e-12, "{x}: {v} vs {}", p(x));
        }
        let w = weights(k, nodes[2]);
        for (i, w) in w.iter().enumerate() {
            assert!((w - if i == 2 { 1.0 } else { 0.0 }).abs() < 1e-12);
        }
    }

    #[test]
    fn at_a_shipped_ratio_the_surface_is_its_nodes() {
        let alphas = alpha_nodes(PL_ALPHA_NODES);
        let ns = duct::table_node_n();
        let t = power_law(alphas[3]).unwrap();
        for (j, n) in ns.iter().enumerate() {
            let want = duct::slot_flux(*n, alphas[3]) * data::PL_VALUES[3][j].exp();
            let got = t.flux(*n).unwrap();
            assert!((got / want - 1.0).abs() < 1e-12, "n = {n}: {got} vs {want}");
        }
    }

    #[test]
    fn out_of_range_is_an_error_not_a_number() {
        for a in [0.0, 0.049, 1.01, f64::NAN, f64::INFINITY] {
            assert!(power_law(a).is_err(), "{a}");
            assert!(herschel_bulkley(a).is_err(), "{a}");
        }
    }

    #[test]
    fn the_stated_bound_is_small_enough_to_fit_with() {
        let i = info();
        // The tables the stations fit with are good to 1e-4 or better.
        assert!(i.power_law_node_error <= 1e-4, "{i:?}");
        assert!(i.hb_node_error <= 1e-3, "{i:?}");
        assert!(i.power_law_alpha_error < 1e-4, "{i:?}");
        assert!(i.hb_alpha_error < 1e-3, "{i:?}");
        // At the default channel (α = 0.25): the power-law table as good as
        // a solve's own 1e-4, the yield-stress one within 5e-4 (the
        // measured flux's own noise is 0.2–3 %).
        assert!(power_law_error_bound(&power_law(0.25).unwrap()) < 1e-4);
        assert!(hb_error_bound(&herschel_bulkley(0.25).unwrap()) < 5e-4);
    }

    /// The newtonian flux is known exactly at every α: the surface meets it
    /// within its bound at random ratios (no solve: quick at every build).
    #[test]
    fn the_power_law_surface_meets_the_exact_newtonian_flux() {
        let mut rng = Rng::new(17);
        for _ in 0..200 {
            let alpha = duct::ALPHA_MIN + (duct::ALPHA_MAX - duct::ALPHA_MIN) * rng.uniform();
            let t = power_law(alpha).unwrap();
            let got = t.flux(1.0).unwrap();
            let want = duct::newtonian_flux(alpha);
            let bound = power_law_error_bound(&t);
            assert!(
                (got / want).ln().abs() <= bound,
                "α = {alpha}: {got} vs {want}, bound {bound:.2e}"
            );
        }
    }

    /// CI's check of the shipped surface against the solver, at a few
    /// seeded random points of the whole range (each a fresh solve).
    #[test]
    fn the_power_law_surface_meets_fresh_solves_at_random_points() {
        let mut rng = Rng::new(1701);
        for _ in 0..3 {
            let alpha = duct::ALPHA_MIN + (duct::ALPHA_MAX - duct::ALPHA_MIN) * rng.uniform();
            let n =
                (duct::N_MIN.ln() + (duct::N_MAX.ln() - duct::N_MIN.ln()) * rng.uniform()).exp();
            let t = power_law(alpha).unwrap();
            let solve = duct::flux(n, alpha, duct::SolverOptions::default()).unwrap();
            let got = t.flux(n).unwrap();
            let bound = power_law_error_bound(&t) + solve.rel_error;
            eprintln!(
                "power law n = {n:.3}, α = {alpha:.3}: off by {:.1e}, bound {bound:.1e}",
                (got / solve.flux).ln().abs()
            );
            assert!(
                (got / solve.flux).ln().abs() <= bound,
                "n = {n}, α = {alpha}: surface {got}, solve {} ± {:.1e}, bound {bound:.2e}",
                solve.flux,
                solve.rel_error
            );
        }
    }

    #[test]
    fn the_hb_surface_meets_fresh_solves_at_random_points() {
        let mut rng = Rng::new(1702);
        for _ in 0..2 {
            let alpha =
                duct_hb::ALPHA_MIN + (duct_hb::ALPHA_MAX - duct_hb::ALPHA_MIN) * rng.uniform();
            let n = (duct_hb::TABLE_N_MIN.ln()
                + (duct_hb::TABLE_N_MAX.ln() - duct_hb::TABLE_N_MIN.ln()) * rng.uniform())
            .exp();
            let t = herschel_bulkley(alpha).unwrap();
            let y = t.yield_max() * rng.uniform();
            let solve = duct_hb::flux_hb(n, alpha, y, duct_hb::table_solver_options()).unwrap();
            let got = t.flux(n, y).unwrap();
            let bound = hb_error_bound(&t) + solve.rel_error;
            eprintln!(
                "yield stress n = {n:.3}, α = {alpha:.3}, Y/Y_c = {:.3}: off by {:.1e}, bound {bound:.1e}",
                y / t.yield_max() * duct_hb::TABLE_YIELD_FRACTION,
                (got / solve.flux).ln().abs()
            );
            assert!(
                (got / solve.flux).ln().abs() <= bound,
                "n = {n}, α = {alpha}, Y = {y}: surface {got}, solve {} ± {:.1e}, bound {bound:.2e}",
                solve.flux,
                solve.rel_error
            );
        }
    }
}
