//! Where a Marsh cycle's time goes: the median time in each phase over the
//! cycles after the survey, on a built-in scene, with the harness's
//! station config (`station_config_for`). Usage:
//! `cargo run -p rheo-core --release --example cycle_timeline -- [SCENE] [CYCLES]`;
//! `NO_GEL=1` without the 10-s gel, `FAST_FINISH=0` with the finish as
//! before `fill_finish_fast`, `FINISH_PA=P` a configured finish,
//! `REST_MIN_S=S` another minimum rest.

use rheo_core::harness::{station_config_for, Event, Harness};
use rheo_core::record::PhaseName;
use rheo_core::station::OperatorCommand;
use std::collections::BTreeMap;
use std::time::Duration;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let name = args.first().map_or("mud-power-law", String::as_str);
    let cycles: u64 = args.get(1).and_then(|c| c.parse().ok()).unwrap_or(12);
    let scene = match device_sim::Scene::load(name) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("cycle_timeline: {name}: {e}");
            std::process::exit(2);
        }
    };
    let mut cfg = station_config_for(&scene, 0);
    if std::env::var("NO_GEL").is_ok() {
        cfg.gel.short = false;
    }
    if let Some(pa) = std::env::var("FINISH_PA").ok().and_then(|v| v.parse().ok()) {
        cfg.fill_finish_pa = Some(pa);
    }
    if std::env::var("FAST_FINISH").is_ok_and(|v| v == "0") {
        cfg.fill_finish_fast = false;
    }
    if let Some(s) = std::env::var("REST_MIN_S")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        cfg.rest_min_s = s;
    }
    let mut h = match Harness::new(&scene, vec![cfg]) {
        Ok(h) => h,
        Err(e) => {
            eprintln!("cycle_timeline: {e}");
            std::process::exit(2);
        }
    };
    h.command(OperatorCommand::Start);
    let limit = Duration::from_secs(400 * (cycles + 2));
    while h.records().len() < cycles as usize + 2 && h.now() < limit {
        h.step();
    }
    let mut spans: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let mut fills = Vec::new();
    let mut last: Option<(PhaseName, f64, u64)> = None;
    for e in h.events() {
        if let Event::Phase(p) = e {
            if let Some((name, at, cycle)) = last {
                // The survey (cycle 1) and what came before it left out.
                if cycle >= 2 {
                    spans
                        .entry(format!("{name:?}"))
                        .or_default()
                        .push(p.at_s - at);
                }
            }
            if p.to == PhaseName::Fill {
                fills.push(p.at_s);
            }
            last = Some((p.to, p.at_s, p.cycle));
        }
    }
    let mut fill_to_fill: Vec<f64> = fills.windows(2).skip(1).map(|w| w[1] - w[0]).collect();
    println!("scene {name}: {} records", h.records().len());
    for (phase, v) in &mut spans {
        println!("  {phase:<12} median {:6.2} s over {}", median(v), v.len());
    }
    println!(
        "  fill to fill median {:6.2} s over {}",
        median(&mut fill_to_fill),
        fill_to_fill.len()
    );
}
