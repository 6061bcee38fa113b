//! The concentric-cylinder fits (`couette_fit::analyse`): accuracy,
//! honesty and time against the number of points per sweep, which sets the
//! interval's period.
//!
//! Data: `tests/concentric_truth` (the simulator's coupled helical-flow
//! solver, not the fit's decoupled relations) for four scenes: an oil, a
//! power-law mud and a yield-stress mud with the station's default sweeps
//! (valve shut for the speed sweep, motor stopped for the flow sweep), and
//! the power-law mud with helical points (each sweep with the other flow
//! on, weak); `CONCENTRIC_SEEDS` seeds (default 30) per scene and count.
//!
//! Measured: the share of intervals that give a viscosity (the rest
//! flagged `methods_disagree` or without a fit), and of those how many
//! from one method alone (`methods_unchecked`); over those, the 95th
//! percentile of |error| of the viscosity at 100 1/s (%), the median
//! stated σ (%), and the share within 2 σ of the truth; the median time of
//! one analysis. The period is the sweeps' dwell, `points × (SPEED_STEP_S +
//! FLOW_STEP_S)`: a speed step settles in a few seconds, a flow step needs
//! the gap's volume (~45 mL) replaced a few times at the slowest flow. Writes
//! `docs/concentric-accuracy.csv` and `docs/concentric-accuracy.svg`.
//!
//! `cargo bench -p rheo-core --bench concentric` (a few minutes on 2
//! cores); `CONCENTRIC_SEEDS=5` for a quick look.

#[path = "../tests/concentric_truth/mod.rs"]
mod concentric_truth;
mod svg;

use concentric_truth::{measure, scenes, setup};
use rheo_core::couette_fit::analyse;
use rheo_core::record::Flag;
use std::fmt::Write as _;
use std::time::Instant;

const POINTS: [usize; 5] = [4, 5, 6, 8, 12];
/// Dwell of one speed step, s.
const SPEED_STEP_S: f64 = 10.0;
/// Dwell of one flow step, s.
const FLOW_STEP_S: f64 = 20.0;

struct Row {
    scene: &'static str,
    points: usize,
    period_s: f64,
    runs: usize,
    combined: usize,
    unchecked: usize,
    err_p95_pct: f64,
    sigma_median_pct: f64,
    within_2_sigma: f64,
    time_ms: f64,
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 * q).ceil() as usize).clamp(1, v.len()) - 1]
}

fn main() {
    let seeds: u64 = std::env::var("CONCENTRIC_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(30);
    let started = Instant::now();
    let mut rows = Vec::new();
    for (k, base) in scenes().into_iter().enumerate() {
        for points in POINTS {
            let scene = Scene::with_points(base.clone(), points);
            let truth = scene.truth_viscosity_pa_s();
            let (mut err, mut sig, mut times) = (Vec::new(), Vec::new(), Vec::new());
            let (mut combined, mut unchecked, mut within) = (0, 0, 0);
            for seed in 0..seeds {
                let (tp, ap) = measure(&scene, 50_000 + 1000 * k as u64 + seed);
                let t0 = Instant::now();
                let a = analyse(&tp, &ap, &setup(1300.0));
                times.push(t0.elapsed().as_secs_f64() * 1e3);
                let Some((eta, std)) = a.viscosity_pa_s else {
                    continue;
                };
                combined += 1;
                unchecked += usize::from(a.flags.contains(&Flag::MethodsUnchecked));
                err.push(100.0 * (eta / truth - 1.0).abs());
                sig.push(100.0 * std / eta);
                within += usize::from((eta - truth).abs() <= 2.0 * std);
            }
            let row = Row {
                scene: scene.name,
                points,
                period_s: points as f64 * (SPEED_STEP_S + FLOW_STEP_S),
                runs: seeds as usize,
                combined,
                unchecked,
                err_p95_pct: percentile(&mut err, 0.95),
                sigma_median_pct: percentile(&mut sig, 0.5),
                within_2_sigma: within as f64 / combined.max(1) as f64,
                time_ms: percentile(&mut times, 0.5),
            };
            println!(
                "{:32} {points:3} points ({:4.0} s): value {combined}/{seeds} ({unchecked} unchecked), p95 |Δη| {:.2} %, median σ {:.2} %, {:.0} % within 2σ, {:.0} ms",
                row.scene,
                row.period_s,
                row.err_p95_pct,
                row.sigma_median_pct,
                100.0 * row.within_2_sigma,
                row.time_ms
            );
            rows.push(row);
        }
    }
    let docs = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs");
    let mut csv = String::from(
        "scene,points_per_sweep,period_s,runs,value_given,unchecked,viscosity_rel_err_p95_pct,stated_sigma_median_pct,within_2_sigma,median_time_ms\n",
    );
    for r in &rows {
        let _ = writeln!(
            csv,
            "\"{}\",{},{:.0},{},{},{},{:.3},{:.3},{:.3},{:.1}",
            r.scene,
            r.points,
            r.period_s,
            r.runs,
            r.combined,
            r.unchecked,
            r.err_p95_pct,
            r.sigma_median_pct,
            r.within_2_sigma,
            r.time_ms
        );
    }
    std::fs::write(format!("{docs}/concentric-accuracy.csv"), csv).expect("write the CSV");
    std::fs::write(format!("{docs}/concentric-accuracy.svg"), chart(&rows))
        .expect("write the chart");
    println!(
        "wrote docs/concentric-accuracy.csv and .svg in {:.0} s",
        started.elapsed().as_secs_f64()
    );
}

use concentric_truth::Scene;

/// Three panels against the interval's period (log): p95 |Δη| (%), the
/// median stated σ (%) and the median time per analysis; a line per scene.
fn chart(rows: &[Row]) -> String {
    type Pick = fn(&Row) -> f64;
    let picks: [(&str, Pick); 3] = [
        ("η(100 1/s): p95 |error| (%)", |r| r.err_p95_pct),
        ("η(100 1/s): median stated σ (%)", |r| r.sigma_median_pct),
        ("median time per analysis (ms)", |r| r.time_ms),
    ];
    let mut names: Vec<&str> = rows.iter().map(|r| r.scene).collect();
    names.dedup();
    let panels: Vec<svg::LogLogPanel> = picks
        .iter()
        .map(|(title, pick)| svg::LogLogPanel {
            title,
            lines: names
                .iter()
                .enumerate()
                .map(|(k, f)| {
                    let pts = rows
                        .iter()
                        .filter(|r| r.scene == *f)
                        .map(|r| (r.period_s, pick(r)))
                        .collect();
                    (k, pts)
                })
                .collect(),
        })
        .collect();
    let ticks: Vec<f64> = POINTS
        .iter()
        .map(|&p| p as f64 * (SPEED_STEP_S + FLOW_STEP_S))
        .collect();
    svg::log_log_chart(
        "Concentric cylinders: accuracy and time against the interval's period",
        &names,
        "sim's coupled helical flow; 0.5 % torque, 1 % flow noise; intervals that give a value",
        "period of the sweeps (s)",
        &ticks,
        &panels,
    )
}
