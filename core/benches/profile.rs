//! Velocity-profile rheometry (`profile_fit::analyse`): accuracy and time
//! against the number of points in the profile.
//!
//! Data: `tests/profile_truth` (the momentum balance integrated
//! numerically, not the fit's closed form) for three fluids, as a
//! profiler gives them: 1 % noise (σ known to the fit), the band within
//! 8 % of each wall reading 10 % of the centre velocity too high, an origin
//! 0.3 mm off the centre and every 16th point an outlier; `SEEDS` seeds per
//! fluid and point count.
//!
//! Measured: the share of runs that told the fluid's law; over those, the
//! 95th percentile of |error| of `n`, of `K` (%) and of `τy` (% of the
//! wall stress); the share of the stated values (n, K, τy and the wall
//! shear rate) within 2 σ of their truth; and the median time of one
//! analysis. Writes `docs/profile-accuracy.csv` and the chart
//! `docs/profile-accuracy.svg`.
//!
//! `cargo bench -p rheo-core --bench profile` (about a minute on 2 cores);
//! `PROFILE_SEEDS=10` for a quick look.

#[path = "../tests/profile_truth/mod.rs"]
mod profile_truth;
mod svg;

use profile_truth::{
    bingham_slot, herschel_bulkley_pipe, measure, power_law_pipe, setup_for, Profiler, Truth,
};
use rheo_core::profile_fit::analyse;
use rheo_core::tube_fit::Model;
use std::fmt::Write as _;
use std::time::Instant;

const POINTS: [usize; 8] = [16, 24, 32, 48, 64, 128, 256, 512];

struct Row {
    fluid: &'static str,
    points: usize,
    runs: usize,
    told: usize,
    n_p95: f64,
    k_p95_pct: f64,
    ty_p95_pct: f64,
    within_2_sigma: f64,
    time_us: f64,
}

fn p95(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 * 0.95).ceil() as usize).clamp(1, v.len()) - 1]
}

fn fluids() -> [(&'static str, Truth, Model); 3] {
    [
        (
            "power law, pipe (n 0.55)",
            power_law_pipe(),
            Model::PowerLaw,
        ),
        (
            "Bingham, slot (τy 24 % of τw)",
            bingham_slot(),
            Model::Bingham,
        ),
        (
            "Herschel–Bulkley, pipe (τy 30 %, n 0.6)",
            herschel_bulkley_pipe(),
            Model::HerschelBulkley,
        ),
    ]
}

fn main() {
    let seeds: u64 = std::env::var("PROFILE_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(40);
    let started = Instant::now();
    let mut rows = Vec::new();
    for (fluid, t, law) in fluids() {
        let setup = setup_for(&t);
        for points in POINTS {
            let (mut en, mut ek, mut ety) = (Vec::new(), Vec::new(), Vec::new());
            let (mut told, mut within, mut stated) = (0, 0, 0);
            let mut times = Vec::new();
            for seed in 0..seeds {
                let p = Profiler {
                    points,
                    centre_m: 3e-4,
                    wall_bias: (0.08, 0.1),
                    outlier_every: 16,
                    ..Profiler::default()
                };
                let pts = measure(&t, &p, 1000 + seed);
                let t0 = Instant::now();
                let a = analyse(&pts, &setup);
                times.push(t0.elapsed().as_secs_f64() * 1e6);
                let Ok(a) = a else { continue };
                if a.model != Some(law) {
                    continue;
                }
                told += 1;
                let (n, k) = (
                    a.flow_behaviour_n.unwrap_or(f64::NAN),
                    a.consistency_k_pa_sn.unwrap_or(f64::NAN),
                );
                en.push((n - t.n).abs());
                ek.push(100.0 * (k / t.k_pa_sn - 1.0).abs());
                ety.push(
                    100.0 * (a.yield_stress_pa - t.yield_stress_pa).abs() / t.wall_stress_pa(),
                );
                for (est, sd, truth) in [
                    (Some(n), a.flow_behaviour_n_std, t.n),
                    (Some(k), a.consistency_k_std_pa_sn, t.k_pa_sn),
                    (
                        Some(a.yield_stress_pa),
                        a.yield_stress_std_pa,
                        t.yield_stress_pa,
                    ),
                    (
                        Some(a.wall_shear_rate_1_s),
                        a.wall_shear_rate_std_1_s,
                        t.wall_rate_1_s(),
                    ),
                ] {
                    if let (Some(e), Some(s)) = (est, sd) {
                        stated += 1;
                        within += usize::from((e - truth).abs() <= 2.0 * s);
                    }
                }
            }
            times.sort_by(f64::total_cmp);
            let row = Row {
                fluid,
                points,
                runs: seeds as usize,
                told,
                n_p95: p95(&mut en),
                k_p95_pct: p95(&mut ek),
                ty_p95_pct: p95(&mut ety),
                within_2_sigma: within as f64 / stated.max(1) as f64,
                time_us: times[times.len() / 2],
            };
            println!(
                "{fluid:42} {points:4} points: law told {told}/{seeds}, p95 |Δn| {:.4}, |ΔK| {:.2} %, |Δτy| {:.2} % τw, {:.1} % within 2σ, {:.0} µs",
                row.n_p95,
                row.k_p95_pct,
                row.ty_p95_pct,
                100.0 * row.within_2_sigma,
                row.time_us
            );
            rows.push(row);
        }
    }
    let docs = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs");
    let mut csv = String::from(
        "fluid,points,runs,law_told,n_abs_err_p95,k_rel_err_p95_pct,yield_err_p95_pct_of_wall_stress,within_2_sigma,median_time_us\n",
    );
    for r in &rows {
        let _ = writeln!(
            csv,
            "\"{}\",{},{},{},{:.5},{:.3},{:.3},{:.3},{:.1}",
            r.fluid,
            r.points,
            r.runs,
            r.told,
            r.n_p95,
            r.k_p95_pct,
            r.ty_p95_pct,
            r.within_2_sigma,
            r.time_us
        );
    }
    std::fs::write(format!("{docs}/profile-accuracy.csv"), csv).expect("write the CSV");
    std::fs::write(format!("{docs}/profile-accuracy.svg"), chart(&rows)).expect("write the chart");
    println!(
        "wrote docs/profile-accuracy.csv and .svg in {:.0} s",
        started.elapsed().as_secs_f64()
    );
}

/// Four panels against the number of points (log): p95 |Δn|, p95 |ΔK| (%),
/// p95 |Δτy| (% of τw) and the median time per analysis; a line per fluid.
fn chart(rows: &[Row]) -> String {
    type Pick = fn(&Row) -> f64;
    let picks: [(&str, Pick); 4] = [
        ("n: p95 |error|", |r| r.n_p95),
        ("K: p95 |error| (%)", |r| r.k_p95_pct),
        ("τy: p95 |error| (% of τw)", |r| r.ty_p95_pct),
        ("median time per analysis (µs)", |r| r.time_us),
    ];
    let mut fluids: Vec<&str> = rows.iter().map(|r| r.fluid).collect();
    fluids.dedup();
    let panels: Vec<svg::LogLogPanel> = picks
        .iter()
        .map(|(title, pick)| svg::LogLogPanel {
            title,
            lines: fluids
                .iter()
                .enumerate()
                .map(|(k, f)| {
                    let pts = rows
                        .iter()
                        .filter(|r| r.fluid == *f)
                        .map(|r| (r.points as f64, pick(r)))
                        .collect();
                    (k, pts)
                })
                .collect(),
        })
        .collect();
    let ticks: Vec<f64> = POINTS.iter().map(|&p| p as f64).collect();
    svg::log_log_chart(
        "Velocity-profile fit: accuracy and time against the number of profile points",
        &fluids,
        "1 % noise (σ known), wall bands biased, origin 0.3 mm off centre, every 16th point an outlier; runs that told the law",
        "points in the profile",
        &ticks,
        &panels,
    )
}
