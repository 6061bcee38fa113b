//! Records per hour and the spread of the intervals between records, for
//! 1–4 Marsh stations on one rig (issue 17, point 2): deterministic harness
//! runs, so the figures are exact for the seed, not timings.
//!
//! `cargo bench -p rheo-core --bench rhythm`

use device_sim::Scene;
use rheo_core::harness::{station_config_for, Harness};
use rheo_core::{OperatorCommand, StationSet};
use std::time::Duration;

const HOURS: u64 = 4;

#[derive(Clone)]
struct Row {
    records_per_hour: f64,
    mean_s: f64,
    min_s: f64,
    max_s: f64,
    std_s: f64,
    /// Median time from one fill start to the station's next.
    median_fill_to_fill_s: f64,
}

/// `period_s`: the rhythm's period, or free running with starts spread by
/// `spread_s / N` (what `--stagger` does).
fn run(scene: &Scene, stations: u8, period_s: Option<f64>, spread_s: f64) -> Row {
    let mut configs: Vec<_> = (0..stations)
        .map(|s| station_config_for(scene, s))
        .collect();
    match period_s {
        Some(p) => StationSet::keep_rhythm(&mut configs, p),
        None => StationSet::stagger(&mut configs, spread_s / f64::from(stations)),
    }
    let mut h = Harness::new(scene, configs).unwrap();
    h.command(OperatorCommand::Start);
    h.run_until(Duration::from_secs(HOURS * 3600));
    let records = h.records();
    // The first hour settles (the survey cycle, the first offsets).
    let mut done: Vec<f64> = records
        .iter()
        .map(|r| r.finished_s)
        .filter(|&t| t >= 3600.0)
        .collect();
    done.sort_by(f64::total_cmp);
    let gaps: Vec<f64> = done.windows(2).map(|w| w[1] - w[0]).collect();
    let n = gaps.len().max(1) as f64;
    let mean = gaps.iter().sum::<f64>() / n;
    let std = (gaps.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / n).sqrt();
    let mut fill_to_fill: Vec<f64> = records
        .iter()
        .filter(|r| r.fill_started_s >= 3600.0)
        .filter_map(|a| {
            records
                .iter()
                .find(|b| b.station == a.station && b.cycle == a.cycle + 1)
                .map(|b| b.fill_started_s - a.fill_started_s)
        })
        .collect();
    fill_to_fill.sort_by(f64::total_cmp);
    Row {
        records_per_hour: done.len() as f64 / (HOURS - 1) as f64,
        mean_s: mean,
        min_s: gaps.iter().copied().fold(f64::INFINITY, f64::min),
        max_s: gaps.iter().copied().fold(0.0, f64::max),
        std_s: std,
        median_fill_to_fill_s: fill_to_fill
            .get(fill_to_fill.len() / 2)
            .copied()
            .unwrap_or(0.0),
    }
}

fn print(scene: &str, n: u8, sched: &str, r: &Row) {
    println!(
        "| {scene} | {n} | {sched} | {:.1} | {:.1} s | {:.1} s | {:.1} s | {:.1} s |",
        r.records_per_hour, r.mean_s, r.min_s, r.max_s, r.std_s
    );
}

fn main() {
    println!(
        "{HOURS} h of rig time per row, the first hour left out; intervals between \
         consecutive records of all stations (finished_s)"
    );
    println!("| scene | stations | schedule | records/h | interval mean | min | max | std |");
    println!("|---|---|---|---|---|---|---|---|");
    for scene in ["mud-power-law", "mud-herschel-bulkley"] {
        let s = Scene::load(scene).unwrap();
        // The period: one free-running station's usual fill-to-fill time
        // (the median: a cycle with the 10-minute gel overruns its slot and
        // takes the next), 5 % over, rounded up to 5 s.
        let alone = run(&s, 1, None, 0.0);
        let period_s = (alone.median_fill_to_fill_s * 1.05 / 5.0).ceil() * 5.0;
        for n in 1..=4u8 {
            let free = if n == 1 {
                alone.clone()
            } else {
                run(&s, n, None, period_s)
            };
            print(
                scene,
                n,
                &format!("free, starts {:.0} s apart", period_s / f64::from(n)),
                &free,
            );
            let kept = run(&s, n, Some(period_s), 0.0);
            print(scene, n, &format!("period {period_s:.0} s"), &kept);
        }
    }
}
