//! Speed against accuracy of the duct flux `F(n, α)`, and the time of a whole
//! helical-interval fit. Writes `docs/duct-bench.csv` and the chart
//! `docs/duct-speed-accuracy.svg`.
//!
//! `cargo bench -p rheo-core --bench duct`

mod common;
mod svg;

use rheo_core::duct::{self, FluxTable, SolverOptions};
use rheo_core::helical_fit::{fit, FitOptions};
use std::fmt::Write as _;
use std::time::{Duration, Instant};

struct Row {
    method: &'static str,
    n: f64,
    alpha: f64,
    detail: String,
    rel_error: f64,
    time_s: f64,
}

fn time<T>(reps: usize, mut f: impl FnMut() -> T) -> (T, f64) {
    let t0 = Instant::now();
    let mut last = None;
    for _ in 0..reps {
        last = Some(std::hint::black_box(f()));
    }
    let dt = t0.elapsed().as_secs_f64() / reps as f64;
    (last.expect("reps >= 1"), dt)
}

fn main() {
    let cases = [(0.3, 1.0), (0.5, 0.25), (1.0, 0.5), (1.6, 0.1), (0.5, 0.05)];
    let mut rows = Vec::new();
    let mut builds = Vec::new();
    for &(n, alpha) in &cases {
        // Converged reference: grids three times as fine as the default, extrapolated.
        let reference = if n == 1.0 {
            duct::newtonian_flux(alpha)
        } else {
            duct::flux(
                n,
                alpha,
                SolverOptions {
                    coarse_cells: 24,
                    tolerance: 1e-4,
                },
            )
            .expect("reference")
            .flux
        };
        let err = |f: f64| (f / reference - 1.0).abs().max(1e-16);
        if n == 1.0 {
            let (f, t) = time(10_000, || duct::newtonian_flux(alpha));
            rows.push(Row {
                method: "exact series",
                n,
                alpha,
                detail: "100 terms".into(),
                rel_error: err(f),
                time_s: t,
            });
        }
        let (f, t) = time(100_000, || duct::kozicki_flux(n, alpha));
        rows.push(Row {
            method: "Kozicki",
            n,
            alpha,
            detail: String::new(),
            rel_error: err(f),
            time_s: t,
        });
        for cells in [4usize, 8, 16] {
            let (f, t) = time(1, || {
                duct::flux(
                    n,
                    alpha,
                    SolverOptions {
                        coarse_cells: cells,
                        tolerance: f64::INFINITY,
                    },
                )
                .expect("solve")
                .flux
            });
            rows.push(Row {
                method: "direct solve",
                n,
                alpha,
                detail: format!("{cells}/{}/{} cells", 2 * cells, 4 * cells),
                rel_error: err(f),
                time_s: t,
            });
        }
        let t0 = Instant::now();
        let table = FluxTable::build(alpha).expect("table");
        let build_s = t0.elapsed().as_secs_f64();
        builds.push((alpha, build_s, table.node_error, table.tail));
        let (f, t) = time(1_000_000, || table.flux(n).expect("in range"));
        rows.push(Row {
            method: "table",
            n,
            alpha,
            detail: format!("built in {build_s:.2} s"),
            rel_error: err(f),
            time_s: t,
        });
        let t0 = Instant::now();
        let s = device_sim::duct::flux(n, alpha);
        rows.push(Row {
            method: "sim solver",
            n,
            alpha,
            detail: "Q1, 20/40 cells".into(),
            rel_error: err(s),
            time_s: t0.elapsed().as_secs_f64(),
        });
    }
    // A whole interval fit: 16 points, table in hand.
    let alpha = 0.25;
    let table = duct::table(alpha).expect("table");
    let (ch, pts) = common::sixteen_point_interval(&table);
    let opts = FitOptions::default();
    let (f, fit_s) = time(2000, || fit(&ch, &pts, &table, &opts).expect("fit"));
    // The report's way: a PDE solve per residual evaluation. LM evaluates F
    // at each trial n; count the trials of this fit and cost each as one
    // direct solve on the default grids.
    let direct_one = rows
        .iter()
        .find(|r| r.method == "direct solve" && r.alpha == 0.25 && r.detail.starts_with("8/"))
        .map_or(0.0, |r| r.time_s);
    let evaluations = 2 * (f.iterations + 2) + 4;
    let direct_fit_s = evaluations as f64 * direct_one;

    let mut csv = String::from("method,n,alpha,detail,rel_error,time_s\n");
    for r in &rows {
        let _ = writeln!(
            csv,
            "{},{},{},{},{:.3e},{:.3e}",
            r.method, r.n, r.alpha, r.detail, r.rel_error, r.time_s
        );
    }
    let _ = writeln!(csv, "interval fit (table),0.5,0.25,16 points,,{fit_s:.3e}");
    let _ = writeln!(csv, "interval fit (direct solve per evaluation; estimated),0.5,0.25,{evaluations} solves,,{direct_fit_s:.3e}");
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs");
    std::fs::create_dir_all(root).expect("docs/");
    std::fs::write(format!("{root}/duct-bench.csv"), &csv).expect("write csv");
    std::fs::write(format!("{root}/duct-speed-accuracy.svg"), chart(&rows)).expect("write svg");
    println!("{csv}");
    for (alpha, s, e, tail) in builds {
        println!("table α = {alpha}: built in {s:.2} s, node error estimate {e:.1e}, Chebyshev tail {tail:.1e}");
    }
    println!(
        "interval fit, 16 points: {:.1} µs ({} LM iterations)",
        fit_s * 1e6,
        f.iterations
    );
    let _ = Duration::ZERO;
}

/// Error against time on log axes, one colour per method.
fn chart(rows: &[Row]) -> String {
    let (w, h, m) = (760.0, 480.0, 70.0);
    let (tx0, tx1) = (-9.0f64, 1.0f64); // log10 seconds
    let (ey0, ey1) = (-16.0f64, 0.0f64); // log10 relative error
    let x = |t: f64| m + (t.log10().clamp(tx0, tx1) - tx0) / (tx1 - tx0) * (w - 2.0 * m);
    let y = |e: f64| h - m - (e.log10().clamp(ey0, ey1) - ey0) / (ey1 - ey0) * (h - 2.0 * m);
    let colour = |method: &str| match method {
        "exact series" => "#1b9e77",
        "Kozicki" => "#d95f02",
        "direct solve" => "#7570b3",
        "table" => "#e7298a",
        _ => "#66a61e",
    };
    let mut s = String::new();
    svg::page(
        &mut s,
        w,
        h,
        12.0,
        "Duct flux F(n, α): relative error against time per evaluation",
    );
    for k in (tx0 as i32)..=(tx1 as i32) {
        let px = x(10f64.powi(k));
        let _ = writeln!(
            s,
            r##"<line x1="{px}" y1="{}" x2="{px}" y2="{}" stroke="#ddd"/><text x="{px}" y="{}" text-anchor="middle">1e{k}</text>"##,
            m,
            h - m,
            h - m + 16.0
        );
    }
    for k in ((ey0 as i32)..=(ey1 as i32)).step_by(2) {
        let py = y(10f64.powi(k));
        let _ = writeln!(
            s,
            r##"<line x1="{m}" y1="{py}" x2="{}" y2="{py}" stroke="#ddd"/><text x="{}" y="{}" text-anchor="end">1e{k}</text>"##,
            w - m,
            m - 6.0,
            py + 4.0
        );
    }
    let _ = writeln!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">time per evaluation (s)</text>"#,
        w / 2.0,
        h - 24.0
    );
    let _ = writeln!(
        s,
        r#"<text x="18" y="{}" transform="rotate(-90 18 {})" text-anchor="middle">relative error against converged reference</text>"#,
        h / 2.0,
        h / 2.0
    );
    let target = y(1e-4);
    let _ = writeln!(
        s,
        r##"<line x1="{m}" y1="{target}" x2="{}" y2="{target}" stroke="#999" stroke-dasharray="4 3"/><text x="{}" y="{}" fill="#666">1e-4 target</text>"##,
        w - m,
        m + 6.0,
        target - 4.0
    );
    for r in rows {
        let _ = writeln!(
            s,
            r#"<circle cx="{:.1}" cy="{:.1}" r="5" fill="{}" fill-opacity="0.8"><title>{} n={} α={} {}: err {:.1e}, {:.1e} s</title></circle>"#,
            x(r.time_s),
            y(r.rel_error),
            colour(r.method),
            r.method,
            r.n,
            r.alpha,
            r.detail,
            r.rel_error,
            r.time_s
        );
    }
    for (i, method) in [
        "exact series",
        "table",
        "Kozicki",
        "direct solve",
        "sim solver",
    ]
    .iter()
    .enumerate()
    {
        let ly = m + 14.0 + 18.0 * i as f64;
        let _ = writeln!(
            s,
            r#"<circle cx="{}" cy="{ly}" r="5" fill="{}"/><text x="{}" y="{}">{method}</text>"#,
            w - m - 130.0,
            colour(method),
            w - m - 120.0,
            ly + 4.0
        );
    }
    s.push_str("</svg>\n");
    s
}
