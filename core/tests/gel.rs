//! Gel strength from the tube (issue 15, module `station::gel`), end to end
//! on the deterministic harness against device-sim's rig. A Herschel–Bulkley
//! fluid's static yield stress is its τy, so a breakthrough must give τy
//! within its stated σ; a Newtonian fluid has none. The first cycle (the
//! survey of an adaptive plan) takes no gel: its steps may not move the mud.

use device_sim::Scene;
use rheo_core::config::StationConfig;
use rheo_core::harness::station_config_for;
use rheo_core::harness::{Event, Harness};
use rheo_core::record::{CycleRecord, Flag, Interlock, PhaseName};
use rheo_core::OperatorCommand;
use std::time::Duration;

fn run(scene: &Scene, cfg: StationConfig, records: usize, limit_s: u64) -> Harness {
    let mut h = Harness::new(scene, vec![cfg]).unwrap();
    h.command(OperatorCommand::Start);
    while h.records().len() < records {
        h.step();
        assert!(h.faults().is_empty(), "{:?}", h.faults());
        assert!(
            h.now() < Duration::from_secs(limit_s),
            "{} records",
            h.records().len()
        );
    }
    h
}

fn scene(name: &str) -> Scene {
    Scene::load(name).unwrap()
}

fn yield_stress(s: &Scene) -> f64 {
    match s.fluid.rheology {
        device_sim::fluid::Rheology::HerschelBulkley {
            yield_stress_pa, ..
        } => yield_stress_pa,
        _ => 0.0,
    }
}

fn gel_10s(r: &CycleRecord) -> (f64, f64) {
    (r.gel_10s_pa.unwrap(), r.gel_10s_std_pa.unwrap())
}

/// The median time between the records of cycles 2.. (after the survey).
fn period_s(h: &Harness) -> f64 {
    let r = h.records();
    let mut d: Vec<f64> = r
        .windows(2)
        .skip(1)
        .map(|w| w[1].finished_s - w[0].finished_s)
        .collect();
    d.sort_by(f64::total_cmp);
    d[d.len() / 2]
}

/// Two Herschel–Bulkley muds (τy 2 Pa, n 0.8; τy 8 Pa, n 1) and a third
/// with offsets on the gauges (τy 5 Pa, n 0.6): every cycle's 10-s gel is
/// τy within its stated σ, σ under 15 % of it, and the ramp is the one
/// configured.
#[test]
fn a_herschel_bulkley_mud_breaks_through_at_its_yield_stress() {
    for name in ["mud-hb-light", "mud-bingham", "mud-herschel-bulkley"] {
        let s = scene(name);
        let ty = yield_stress(&s);
        let h = run(&s, station_config_for(&s, 0), 5, 3000);
        assert_eq!(h.records()[0].gel_10s_pa, None, "the survey takes none");
        for r in &h.records()[1..] {
            let (g, sd) = gel_10s(r);
            eprintln!(
                "{name} cycle {}: gel {g:.3} ± {sd:.3} Pa (τy {ty})",
                r.cycle
            );
            assert!(
                (g - ty).abs() <= sd,
                "{name} cycle {}: {g} ± {sd} against {ty}",
                r.cycle
            );
            assert!(sd < 0.15 * ty, "{name}: σ {sd}");
            assert!((r.gel_10s_rest_s.unwrap() - 10.0).abs() < 0.01);
            let ramp = r.gel_10s_ramp_pa_s.unwrap();
            assert!((ramp - 500.0).abs() < 25.0, "{name}: ramp {ramp}");
            // No 10-min gel within the first hour.
            assert!(r.gel_10min_pa.is_none() && r.gel_10min_rest_s.is_none());
            assert!(!r
                .flags
                .iter()
                .any(|f| matches!(f, Flag::Gel10sAboveRange | Flag::GelFlowDidNotStop)));
        }
    }
}

/// A Newtonian fluid (oil, water) has no gel: ≈ 0, with a σ that covers 0.
#[test]
fn a_newtonian_fluid_has_no_gel() {
    for name in ["oil", "water"] {
        let s = scene(name);
        let h = run(&s, station_config_for(&s, 0), 4, 2000);
        for r in &h.records()[1..] {
            let (g, sd) = gel_10s(r);
            assert!(g >= 0.0 && g <= sd && sd < 0.2, "{name}: {g} ± {sd}");
        }
    }
}

/// A gel above the ramp's maximum: no number, a flagged lower bound at
/// the wall stress the ramp reached, and the fill goes on (the record has
/// its viscosity).
#[test]
fn a_gel_above_the_ramp_is_a_flagged_lower_bound() {
    let s = scene("mud-bingham");
    let mut cfg = station_config_for(&s, 0);
    cfg.gel.ramp_max_pa = 10e3; // 5 Pa at the wall; τy is 8
    let h = run(&s, cfg, 4, 3000);
    for r in &h.records()[1..] {
        assert_eq!(r.gel_10s_pa, None);
        assert_eq!(r.gel_10s_std_pa, None);
        let floor = r.gel_10s_floor_pa.unwrap();
        assert!((floor - 5.0).abs() < 0.05, "floor {floor}");
        assert!(r.flags.contains(&Flag::Gel10sAboveRange), "{:?}", r.flags);
        assert!(r.gel_10s_rest_s.is_some());
        assert!(r.viscosity_pa_s.is_some());
    }
}

/// The schedule: a 10-min gel once per `long_period_s` (the first a period
/// after the first fill that takes gels), a 10-s gel every fill; the 10-min
/// rest is used as configured, its gel is τy within σ, and it costs its
/// cycle the rest.
#[test]
fn a_long_gel_is_taken_once_per_period() {
    let s = scene("mud-hb-light");
    let mut cfg = station_config_for(&s, 0);
    cfg.gel.long_period_s = 1200.0;
    let ty = yield_stress(&s);
    let h = run(&s, cfg, 40, 6000);
    let recs = h.records();
    let long: Vec<&CycleRecord> = recs
        .iter()
        .copied()
        .filter(|r| r.gel_10min_rest_s.is_some())
        .collect();
    let first_fill = recs[1].fill_started_s;
    assert!(
        long.len() >= 2,
        "{} long gels in {:.0} s",
        long.len(),
        h.now().as_secs_f64()
    );
    assert!(long[0].fill_started_s >= first_fill + 1200.0);
    // Once a period, and no later than the first fill after it ran out
    // (counted from the end of the last one's test: its 10-min cycle and
    // one cycle more).
    for w in long.windows(2) {
        let gap = w[1].fill_started_s - w[0].fill_started_s;
        assert!((1200.0..1200.0 + 900.0).contains(&gap), "{gap}");
    }
    for l in &long {
        assert!((l.gel_10min_rest_s.unwrap() - 600.0).abs() < 0.01);
        let (g, sd) = (l.gel_10min_pa.unwrap(), l.gel_10min_std_pa.unwrap());
        assert!((g - ty).abs() <= sd, "{g} ± {sd}");
        // The 10-s gel of the same fill, before it.
        assert!(l.gel_10s_pa.is_some());
        assert!(l.finished_s - l.fill_started_s > 600.0);
    }
    assert!(recs[1..].iter().all(|r| r.gel_10s_pa.is_some()));
}

/// The 10-s gel's cost: the period with and without it.
#[test]
fn the_short_gel_adds_half_a_minute_at_most() {
    let s = scene("mud-hb-light");
    let with = period_s(&run(&s, station_config_for(&s, 0), 6, 3000));
    let mut cfg = station_config_for(&s, 0);
    cfg.gel.short = false;
    let without = period_s(&run(&s, cfg, 6, 3000));
    eprintln!("mud-hb-light period: {with:.1} s with the 10-s gel, {without:.1} s without");
    assert!(
        with - without > 15.0 && with - without < 35.0,
        "{with} {without}"
    );
}

/// Interlocks hold during a gel test: gauge 8 reading over the line limit
/// in the test's rest trips at once, in the fill, and the cycle gives no
/// record.
#[test]
fn overpressure_at_gauge_8_trips_during_a_gel_test() {
    let base = scene("mud-hb-light");
    // When the second fill starts (the first to take a gel; the harness is
    // deterministic).
    let mut h = Harness::new(&base, vec![station_config_for(&base, 0)]).unwrap();
    h.command(OperatorCommand::Start);
    let mut fills = 0;
    assert!(h.run_until_event(Duration::from_secs(400), |e| {
        fills += u32::from(matches!(e, Event::Phase(p) if p.to == PhaseName::Fill));
        fills == 2
    }));
    let fill_s = h.now().as_secs_f64();
    // 12 s in: sheared, the flow stopped, resting.
    let at_s = fill_s + 12.0;
    let text = format!(
        "base = \"mud-hb-light\"\nname = \"gel-overpressure\"\n[[faults]]\nkind = \"sensor_offset\"\ncomponent = \"PG8\"\nat_s = {at_s}\nvalue = 300000.0\n"
    );
    let s = Scene::from_toml("gel-overpressure", &text).unwrap();
    let mut h = Harness::new(&s, vec![station_config_for(&s, 0)]).unwrap();
    h.command(OperatorCommand::Start);
    assert!(h.run_until_event(Duration::from_secs(400), |e| matches!(e, Event::Fault(_))));
    let f = h.faults()[0].clone();
    assert_eq!(f.phase, PhaseName::Fill);
    assert!(
        matches!(f.interlock, Interlock::LineOverpressure { .. }),
        "{f:?}"
    );
    assert!(
        f.at_s >= at_s && f.at_s < at_s + 0.5,
        "{} vs {at_s}",
        f.at_s
    );
    h.run_until(h.now() + Duration::from_secs(5));
    assert!(h.records().iter().all(|r| r.cycle == 1));
}

/// check-config names a bad gel key; `[gel]` in a station's table reads.
#[test]
fn bad_gel_keys_are_named() {
    let mut cfg = StationConfig::default();
    cfg.gel.ramp_pa_s = 0.0;
    cfg.gel.ramp_max_pa = 300e3;
    cfg.gel.short_rest_s = -1.0;
    cfg.gel.shear_pa = Some(f64::NAN);
    let fields: Vec<&str> = cfg.problems().iter().map(|e| e.field).collect();
    for k in [
        "gel.ramp_pa_s",
        "gel.ramp_max_pa",
        "gel.short_rest_s",
        "gel.shear_pa",
    ] {
        assert!(fields.contains(&k), "{k}: {fields:?}");
    }
    assert!(StationConfig::default().problems().is_empty());
    let c: StationConfig =
        toml::from_str("name = \"m\"\n[gel]\nramp_pa_s = 250.0\nlong = false\n").unwrap();
    assert_eq!(c.gel.ramp_pa_s, 250.0);
    assert!(!c.gel.long);
    assert!(toml::from_str::<StationConfig>("[gel]\nramp = 1.0\n").is_err());
}
