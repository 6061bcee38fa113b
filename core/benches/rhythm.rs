//! Records per hour and the spread of the intervals between records, for
//! 1–4 Marsh stations on one rig (issue 17, point 2), and two sharing the
//! rig's gels: deterministic harness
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
///
/// `gels`: each station's 10-s gel at most once in `.0` seconds
/// (`gel.short_period_s`) and its 10-min gel every `.1` seconds
/// (`gel.long_period_s`); `None` keeps the scene's (a 10-s gel every fill,
/// a 10-min gel an hour).
fn run(
    scene: &Scene,
    stations: u8,
    period_s: Option<f64>,
    spread_s: f64,
    gels: Option<(f64, f64)>,
) -> Row {
    let mut configs: Vec<_> = (0..stations)
        .map(|s| station_config_for(scene, s))
        .collect();
    if let Some((short_s, long_s)) = gels {
        for c in &mut configs {
            c.gel.short_period_s = short_s;
            c.gel.long_period_s = long_s;
        }
    }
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
        let alone = run(&s, 1, None, 0.0, None);
        let period_s = (alone.median_fill_to_fill_s * 1.05 / 5.0).ceil() * 5.0;
        for n in 1..=4u8 {
            let free = if n == 1 {
                alone.clone()
            } else {
                run(&s, n, None, period_s, None)
            };
            print(
                scene,
                n,
                &format!("free, starts {:.0} s apart", period_s / f64::from(n)),
                &free,
            );
            let kept = run(&s, n, Some(period_s), 0.0, None);
            print(scene, n, &format!("period {period_s:.0} s"), &kept);
        }
    }
    // Two stations sharing the rig's gels: each takes its 10-s gel every
    // 20 min and its 10-min gel every 2 h (`gel.short_period_s`,
    // `gel.long_period_s`), so the rig still has one of each every 10 min and
    // every hour; the period is one station's fill-to-fill time without a
    // gel, to the nearest 5 s.
    println!();
    println!(
        "two stations sharing the gels (each: 10-s gel every 1200 s, 10-min gel every 7200 s)"
    );
    println!("| scene | stations | schedule | records/h | interval mean | min | max | std |");
    println!("|---|---|---|---|---|---|---|---|");
    for scene in ["mud-power-law", "mud-herschel-bulkley"] {
        let s = Scene::load(scene).unwrap();
        let bare = run(&s, 1, None, 0.0, Some((86_400.0, 86_400.0)));
        let period_s = (bare.median_fill_to_fill_s / 5.0).round() * 5.0;
        let shared = run(&s, 2, Some(period_s), 0.0, Some((1200.0, 7200.0)));
        print(
            scene,
            2,
            &format!(
                "period {period_s:.0} s (no-gel fill to fill {:.1} s), gels shared",
                bare.median_fill_to_fill_s
            ),
            &shared,
        );
    }
}
