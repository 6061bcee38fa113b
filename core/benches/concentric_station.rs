//! The concentric-cylinder station on its simulated rig: accuracy and
//! honesty against the interval's period, set by the points per sweep and
//! the averaging time of a point (`point_s`).
//!
//! Each setting runs the station core and the plant in the deterministic
//! harness (simulated time, the plant's own coupled helical flow, its
//! motor and valve dynamics and the instruments' default noise, no gain
//! error) for `STATION_SEEDS` seeds (default 10) of two intervals each, on
//! the scenes `concentric-oil`, `concentric-mud` and `concentric-hb-mud`,
//! and `concentric-wall-slip`, where every value given is a wrong one: its
//! row counts what the agreement test let through.
//! Measured per setting: the intervals that give a combined viscosity,
//! those called `methods_disagree`, over the values given the 95th
//! percentile of |error| at 100 1/s (%), the median stated σ (%), the share
//! within 2 σ, the largest |error|/σ, and the median period of an interval
//! as the records give it (zero, sweeps, settling: all of it). Writes
//! `docs/concentric-station.csv` and `docs/concentric-station.svg`.
//!
//! `cargo bench -p rheo-core --bench concentric_station` (minutes on 2
//! cores); `STATION_SEEDS=3` for a quick look.

mod svg;

use device_sim::Scene;
use rheo_core::concentric::ConcentricStation;
use rheo_core::harness::{concentric_config_for, truth, Harness};
use rheo_core::multi::AnyStation;
use rheo_core::record::Flag;
use rheo_core::{OperatorCommand, StationSet};
use std::fmt::Write as _;
use std::time::{Duration, Instant};

const POINT_S: [f64; 3] = [2.0, 4.0, 8.0];
const POINTS: [usize; 3] = [4, 6, 8];

struct Row {
    scene: String,
    points: usize,
    point_s: f64,
    period_s: f64,
    intervals: usize,
    given: usize,
    disagree: usize,
    err_p95_pct: f64,
    sigma_median_pct: f64,
    within_2_sigma: f64,
    max_z: f64,
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 * q).ceil() as usize).clamp(1, v.len()) - 1]
}

fn log_spaced(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| lo * (hi / lo).powf(i as f64 / (n - 1) as f64))
        .collect()
}

fn main() {
    let seeds: u64 = std::env::var("STATION_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10);
    let started = Instant::now();
    let mut rows = Vec::new();
    for name in [
        "concentric-oil",
        "concentric-mud",
        "concentric-hb-mud",
        "concentric-wall-slip",
    ] {
        for points in POINTS {
            // A yield-stress mud needs five points a side once one is
            // dropped (docs/concentric.md): four is not tried on it.
            let points = if name == "concentric-hb-mud" {
                points.max(5)
            } else {
                points
            };
            for point_s in POINT_S {
                let (mut err, mut sig, mut period) = (Vec::new(), Vec::new(), Vec::new());
                let (mut given, mut disagree, mut within, mut total) = (0, 0, 0, 0);
                let mut max_z = 0.0f64;
                for seed in 1..=seeds {
                    let mut scene = Scene::load(name).expect("built-in scene");
                    scene.seed = 7_000 + seed;
                    let mut cfg = concentric_config_for(&scene, 0);
                    let (w0, w1) = (cfg.speeds_rad_s[0], *cfg.speeds_rad_s.last().unwrap());
                    let (o0, o1) = (
                        cfg.flow_openings_pct[0],
                        *cfg.flow_openings_pct.last().unwrap(),
                    );
                    cfg.speeds_rad_s = log_spaced(w0, w1, points);
                    cfg.flow_openings_pct = log_spaced(o0, o1, points);
                    cfg.point_s = point_s;
                    let st = ConcentricStation::new(cfg, Duration::ZERO).expect("config");
                    let set = StationSet::from_stations(vec![AnyStation::Concentric(Box::new(st))])
                        .expect("one station");
                    let mut h = Harness::with_stations(&scene, set).expect("harness");
                    h.command(OperatorCommand::Start);
                    let end = Duration::from_secs(1200);
                    while h.concentric_intervals().len() < 2 && h.now() < end {
                        h.step();
                    }
                    for r in h.concentric_intervals() {
                        total += 1;
                        period.push(r.finished_s - r.started_s);
                        disagree += usize::from(r.flags.contains(&Flag::MethodsDisagree));
                        let (Some(v), Some(s)) = (r.viscosity_pa_s, r.viscosity_std_pa_s) else {
                            continue;
                        };
                        // The slipping mud's truth is the mud's, not what
                        // either method reads through the slip.
                        let t = truth(&scene.fluid, r.reference_shear_rate_1_s).viscosity_pa_s;
                        given += 1;
                        err.push(100.0 * (v / t - 1.0).abs());
                        sig.push(100.0 * s / v);
                        let z = (v - t).abs() / s;
                        within += usize::from(z <= 2.0);
                        max_z = max_z.max(z);
                    }
                }
                let row = Row {
                    scene: name.to_string(),
                    points,
                    point_s,
                    period_s: percentile(&mut period, 0.5),
                    intervals: total,
                    given,
                    disagree,
                    err_p95_pct: percentile(&mut err, 0.95),
                    sigma_median_pct: percentile(&mut sig, 0.5),
                    within_2_sigma: within as f64 / given.max(1) as f64,
                    max_z,
                };
                println!(
                    "{name:18} {points} points × {point_s:3.0} s ({:4.0} s): value {given}/{total}, disagree {disagree}, p95 |Δη| {:.3} %, median σ {:.3} %, {:.0} % within 2σ, max |z| {:.2}",
                    row.period_s,
                    row.err_p95_pct,
                    row.sigma_median_pct,
                    100.0 * row.within_2_sigma,
                    row.max_z
                );
                rows.push(row);
            }
        }
    }
    let docs = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs");
    let mut csv = String::from(
        "scene,points_per_sweep,point_s,period_s,intervals,value_given,methods_disagree,viscosity_rel_err_p95_pct,stated_sigma_median_pct,within_2_sigma,max_abs_z\n",
    );
    for r in &rows {
        let _ = writeln!(
            csv,
            "\"{}\",{},{:.0},{:.1},{},{},{},{:.4},{:.4},{:.3},{:.2}",
            r.scene,
            r.points,
            r.point_s,
            r.period_s,
            r.intervals,
            r.given,
            r.disagree,
            r.err_p95_pct,
            r.sigma_median_pct,
            r.within_2_sigma,
            r.max_z
        );
    }
    std::fs::write(format!("{docs}/concentric-station.csv"), csv).expect("write the CSV");
    std::fs::write(format!("{docs}/concentric-station.svg"), chart(&rows))
        .expect("write the chart");
    println!(
        "wrote docs/concentric-station.csv and .svg in {:.0} s",
        started.elapsed().as_secs_f64()
    );
}

/// Three panels against the interval's period (log): p95 |Δη| (%), the
/// median stated σ (%) and the largest |error|/σ; a line per scene through
/// its settings in order of period.
fn chart(rows: &[Row]) -> String {
    type Pick = fn(&Row) -> f64;
    let picks: [(&str, Pick); 3] = [
        ("η(100 1/s): p95 |error| (%)", |r| r.err_p95_pct),
        ("η(100 1/s): median stated σ (%)", |r| r.sigma_median_pct),
        ("largest |error| / σ", |r| r.max_z),
    ];
    let mut names: Vec<&str> = rows.iter().map(|r| r.scene.as_str()).collect();
    names.dedup();
    let panels: Vec<svg::LogLogPanel> = picks
        .iter()
        .map(|(title, pick)| svg::LogLogPanel {
            title,
            lines: names
                .iter()
                .enumerate()
                .map(|(k, f)| {
                    let mut pts: Vec<(f64, f64)> = rows
                        .iter()
                        .filter(|r| r.scene == *f)
                        .map(|r| (r.period_s, pick(r)))
                        .collect();
                    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
                    (k, pts)
                })
                .collect(),
        })
        .collect();
    let ticks = [30.0, 60.0, 120.0, 240.0, 480.0];
    svg::log_log_chart(
        "Concentric station: accuracy and honesty against the interval's period",
        &names,
        "harness: station core + simulated rig; points per sweep 4, 6, 8 × point_s 2, 4, 8 s; intervals that give a value",
        "period of an interval (s)",
        &ticks,
        &panels,
    )
}
