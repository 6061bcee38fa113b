//! The generator of the shipped duct surfaces (`src/duct_surface_data.rs`,
//! read by `rheo_core::duct_surface`): the power-law flux `F(n, α)` and the
//! Herschel–Bulkley flux `F(n, α, Y)` solved at the tables' nodes for each
//! of a set of Chebyshev aspect ratios over the whole supported range, each
//! value with the solver's error estimate, and the interpolation across `α`
//! checked against fresh solves at the ratios between them.
//!
//! `cargo run -p rheo-core --release --example duct_surface -- write`
//! rewrites the file (about 15 minutes on two cores, most of it the
//! yield-stress solves); without `write` it prints what it would write.
//! Run it after any change to the solvers (the test
//! `duct_surface::tests::the_surface_is_from_these_sources` says when).

use rheo_core::duct::{self, SolverOptions, TABLE_NODES};
use rheo_core::duct_hb;
use rheo_core::duct_surface::{self, HB_NODES};
use std::fmt::Write as _;
use std::time::Instant;

/// Shipped aspect ratios of the power-law surface.
const PL_ALPHAS: usize = 12;
/// Shipped aspect ratios of the Herschel–Bulkley surface.
const HB_ALPHAS: usize = 9;
/// The yield-stress node solves' tolerances, tried in turn.
const HB_TOLERANCES: [f64; 4] = [1e-4, 2e-4, 5e-4, 1e-3];

type Rows<const N: usize> = Vec<[f64; N]>;

fn solve<const N: usize, E: std::fmt::Display>(
    what: &str,
    alphas: &[f64],
    nodes: impl Fn(f64) -> Result<Vec<(f64, f64)>, E>,
) -> (Rows<N>, Rows<N>) {
    let (mut values, mut errors) = (Vec::new(), Vec::new());
    for &alpha in alphas {
        let t0 = Instant::now();
        let v = nodes(alpha).unwrap_or_else(|e| {
            eprintln!("duct_surface: {what} at α = {alpha}: {e}");
            std::process::exit(1)
        });
        assert_eq!(v.len(), N, "node count");
        values.push(std::array::from_fn(|j| v[j].0));
        errors.push(std::array::from_fn(|j| v[j].1));
        eprintln!(
            "duct_surface: {what} α = {alpha:.5}: {:.1} s, largest node error {:.2e}",
            t0.elapsed().as_secs_f64(),
            v.iter().fold(0.0f64, |m, e| m.max(e.1))
        );
    }
    (values, errors)
}

/// The largest difference between the interpolant and fresh solves at the
/// check ratios.
fn alpha_error<const N: usize, E: std::fmt::Display>(
    what: &str,
    k: usize,
    rows: &[[f64; N]],
    nodes: impl Fn(f64) -> Result<Vec<(f64, f64)>, E>,
) -> f64 {
    let mut worst: f64 = 0.0;
    for alpha in duct_surface::alpha_check_points(k) {
        let (fresh, _) = solve::<N, E>(&format!("{what} check"), &[alpha], &nodes);
        let interp = duct_surface::interpolate(rows, alpha);
        let d = fresh[0]
            .iter()
            .zip(&interp)
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        eprintln!("duct_surface: {what} check α = {alpha:.5}: interpolation off by {d:.2e}");
        worst = worst.max(d);
    }
    worst
}

fn rows<const N: usize>(out: &mut String, name: &str, len: &str, rows: &[[f64; N]]) {
    let _ = writeln!(out, "pub const {name}: [[f64; {len}]; {}] = [", rows.len());
    for r in rows {
        let cells: Vec<String> = r.iter().map(|v| format!("{v:?}")).collect();
        let _ = writeln!(out, "    [{}],", cells.join(", "));
    }
    let _ = writeln!(out, "];");
}

fn main() {
    let write = std::env::args().nth(1).as_deref() == Some("write");
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let texts: Vec<String> = duct_surface::SOURCE_FILES
        .iter()
        .map(|f| {
            std::fs::read_to_string(root.join(f)).unwrap_or_else(|e| {
                eprintln!("duct_surface: {}: {e}", root.join(f).display());
                std::process::exit(1)
            })
        })
        .collect();
    let hash = duct_surface::fingerprint(texts.iter().map(String::as_str));
    let t0 = Instant::now();

    let pl = |alpha: f64| duct::node_values(alpha, SolverOptions::default());
    let pl_alphas = duct_surface::alpha_nodes(PL_ALPHAS);
    let (pl_values, pl_errors) = solve::<TABLE_NODES, _>("power law", &pl_alphas, pl);
    let pl_alpha_error = alpha_error::<TABLE_NODES, _>("power law", PL_ALPHAS, &pl_values, pl);

    // The yield-stress solves meet the tables' 1e-4 at most ratios; on the
    // most slender sections some nodes' grid families scatter a little more
    // (docs/helical.md, "Grid retry"). There the tolerance is relaxed in
    // steps and every node keeps its own estimate: the surface states it.
    let hb = |alpha: f64| {
        let mut last = None;
        for tolerance in HB_TOLERANCES {
            let opts = duct_hb::HbSolverOptions {
                tolerance,
                ..duct_hb::table_solver_options()
            };
            match duct_hb::node_values(alpha, opts) {
                Ok(v) => return Ok(v),
                Err(e @ duct_hb::DuctHbError::NotAccurate { .. }) => {
                    eprintln!(
                        "duct_surface: α = {alpha:.5} at tolerance {tolerance:.0e}: {e}; relaxing"
                    );
                    last = Some(e);
                }
                Err(e) => return Err(e),
            }
        }
        Err(last.unwrap_or(duct_hb::DuctHbError::Linear("no tolerance tried".into())))
    };
    let hb_alphas = duct_surface::alpha_nodes(HB_ALPHAS);
    let (hb_values, hb_errors) = solve::<HB_NODES, _>("yield stress", &hb_alphas, hb);
    let hb_alpha_error = alpha_error::<HB_NODES, _>("yield stress", HB_ALPHAS, &hb_values, hb);

    let mut out = String::new();
    let _ = writeln!(
        out,
        "// @generated by `cargo run -p rheo-core --release --example duct_surface -- write`\n\
         // ({:.0} s); do not edit. The rows are the aspect ratios\n\
         // `duct_surface::alpha_nodes(K)`, the columns the tables' nodes\n\
         // (`duct::table_node_n()`, `duct_hb::table_nodes()`); values are\n\
         // ln(F/F_slot) (power law) and L (yield stress), errors the solver's\n\
         // relative estimate.\n",
        t0.elapsed().as_secs_f64()
    );
    let _ = writeln!(
        out,
        "/// Fingerprint of `duct_surface::SOURCE_FILES` when this was generated."
    );
    let _ = writeln!(out, "pub const SOURCE_HASH: u64 = {hash:#018x};");
    let _ = writeln!(out, "pub const PL_ALPHA_NODES: usize = {PL_ALPHAS};");
    rows(
        &mut out,
        "PL_VALUES",
        "crate::duct::TABLE_NODES",
        &pl_values,
    );
    rows(
        &mut out,
        "PL_NODE_ERRORS",
        "crate::duct::TABLE_NODES",
        &pl_errors,
    );
    let _ = writeln!(out, "pub const PL_ALPHA_ERROR: f64 = {pl_alpha_error:?};");
    let _ = writeln!(out, "pub const HB_ALPHA_NODES: usize = {HB_ALPHAS};");
    rows(&mut out, "HB_VALUES", "super::HB_NODES", &hb_values);
    rows(&mut out, "HB_NODE_ERRORS", "super::HB_NODES", &hb_errors);
    let _ = writeln!(out, "pub const HB_ALPHA_ERROR: f64 = {hb_alpha_error:?};");
    eprintln!(
        "duct_surface: power law {PL_ALPHAS} ratios, α error {pl_alpha_error:.2e}; \
         yield stress {HB_ALPHAS} ratios, α error {hb_alpha_error:.2e}; {:.0} s",
        t0.elapsed().as_secs_f64()
    );
    if write {
        let path = root.join("src/duct_surface_data.rs");
        if let Err(e) = std::fs::write(&path, out) {
            eprintln!("duct_surface: {}: {e}", path.display());
            std::process::exit(1);
        }
        eprintln!("duct_surface: wrote {}", path.display());
    } else {
        print!("{out}");
    }
}
