//! The helical-channel station against the simulated Fig. 2.9 rig.

use device_sim::fault::FaultKind;
use device_sim::Scene;
use rheo_core::harness::helical_config_for;
use rheo_core::harness::{Event, Harness};
use rheo_core::helical::{HelicalConfig, HelicalStation};
use rheo_core::helical_fit::Model;
use rheo_core::multi::AnyStation;
use rheo_core::record::{Interlock, IntervalRecord, PhaseName, SweepPlan};
use rheo_core::{OperatorCommand, StationSet};
use rheo_integration_tests::fault_at;
use std::time::Duration;

fn harness(scene: &Scene) -> Harness {
    harness_with(scene, helical_config_for(scene, 0), false)
}

/// A started station with `cfg` on `scene`, its yield-stress table handed in
/// first when `with_yield`.
fn harness_with(scene: &Scene, cfg: HelicalConfig, with_yield: bool) -> Harness {
    let st = HelicalStation::new(cfg, Duration::ZERO).unwrap();
    let set = StationSet::from_stations(vec![AnyStation::Helical(Box::new(st))]).unwrap();
    let mut h = Harness::with_stations(scene, set).unwrap();
    if with_yield {
        h.build_hb_tables().expect("yield-stress table");
    }
    h.command(OperatorCommand::Start);
    h
}

/// The first `n` intervals (failing after 420 s of rig time per interval:
/// the yield-stress sweep takes about 215 s).
fn intervals(h: &mut Harness, n: usize) -> Vec<IntervalRecord> {
    let end = h.now() + Duration::from_secs(420 * n as u64 + 60);
    while h.intervals().len() < n {
        assert!(h.now() < end, "faults: {:?}", h.faults());
        h.step();
    }
    h.intervals().into_iter().cloned().collect()
}

#[test]
fn two_hundred_seeded_runs_meet_accuracy_and_coverage() {
    let (mut n_cover, mut m_cover, runs) = (0, 0, 200);
    let (mut worst_n, mut worst_m) = (0.0f64, 0.0f64);
    for seed in 1..=runs {
        let mut scene = Scene::load("helical-mud").unwrap();
        scene.seed = seed;
        let mut h = harness(&scene);
        let r = intervals(&mut h, 1).remove(0);
        assert_eq!(r.model, Some(Model::PowerLaw), "seed {seed}: {r:?}");
        let n = r.flow_behaviour_n.unwrap();
        let m = r.consistency_m_pa_sn.unwrap();
        worst_n = worst_n.max((n - 0.5).abs());
        worst_m = worst_m.max((m / 0.5 - 1.0).abs());
        let (lo, hi) = r.flow_behaviour_n_ci95.unwrap();
        n_cover += usize::from(lo <= 0.5 && 0.5 <= hi);
        let (lo, hi) = r.consistency_m_ci95.unwrap();
        m_cover += usize::from(lo <= 0.5 && 0.5 <= hi);
    }
    let (nc, mc) = (n_cover as f64 / runs as f64, m_cover as f64 / runs as f64);
    eprintln!("worst |n − n_true| {worst_n:.4}, worst |M/M_true − 1| {worst_m:.4}; coverage n {nc:.3}, M {mc:.3}");
    assert!(worst_n < 0.02, "n within 0.02: {worst_n}");
    // The default sweep is the sweep bench's recommendation (four openings,
    // 2-s points, a 33-s interval): its M target is 5 % at the 95th
    // percentile; the worst of 200 runs stays inside it.
    assert!(worst_m < 0.05, "M within 5 %: {worst_m}");
    assert!((0.90..=0.98).contains(&nc), "n 95 % interval covers {nc}");
    assert!((0.90..=0.98).contains(&mc), "M 95 % interval covers {mc}");
}

#[test]
fn a_newtonian_oil_is_reported_as_newtonian() {
    let scene = Scene::load("helical-oil").unwrap();
    let mut h = harness(&scene);
    let rs = intervals(&mut h, 3);
    let newtonian = rs
        .iter()
        .filter(|r| r.model == Some(Model::Newtonian))
        .count();
    assert!(
        newtonian >= 2,
        "{:?}",
        rs.iter().map(|r| r.model).collect::<Vec<_>>()
    );
    for r in &rs {
        assert!((r.consistency_m_pa_sn.unwrap() / 0.05 - 1.0).abs() < 0.03);
    }
}

#[test]
fn end_losses_are_separated_by_the_two_channels() {
    let scene = Scene::load("helical-mud").unwrap();
    let mut h = harness(&scene);
    let rs = intervals(&mut h, 4);
    // True entrance loss at the mean flow: 1.5 ρ v̄²/2, tens of Pa.
    for r in &rs {
        let q2: f64 =
            r.points.iter().map(|p| p.flow_m3_s.powi(2)).sum::<f64>() / r.points.len() as f64;
        let truth = 1.5 * 1200.0 * q2 / (0.002f64 * 0.008).powi(2) / 2.0;
        let (e, sd) = r.end_loss_pa.unwrap();
        assert!(
            (e - truth).abs() < 4.0 * sd + 5.0,
            "end loss {e} ± {sd} vs {truth}"
        );
    }
}

#[test]
fn overpressure_opens_valve_8_and_latches() {
    let mut scene = Scene::load("helical-mud").unwrap();
    scene
        .faults
        .push(fault_at(FaultKind::LinePressure(600e3), 20.0));
    let mut h = harness(&scene);
    assert!(h.run_until_event(Duration::from_secs(60), |e| matches!(e, Event::Fault(_))));
    let f = h.faults()[0].clone();
    assert!(
        matches!(&f.interlock, Interlock::ChannelOverpressure { component, pressure_pa } if component == "HPG2" && *pressure_pa > 500e3),
        "{f:?}"
    );
    let t = h.now() + Duration::from_secs(6);
    h.run_until(t);
    assert_eq!(h.stations.stations()[0].phase(), PhaseName::Faulted);
    let rig = h.plant.helical(rheo_integration_tests::slot0()).unwrap();
    assert!(
        (rig.opening_pct - 100.0).abs() < 1e-9,
        "valve 8 fully open: {}",
        rig.opening_pct
    );
}

#[test]
fn a_silent_flow_meter_trips_the_station() {
    let mut scene = Scene::load("helical-mud").unwrap();
    scene.faults.push(fault_at(
        FaultKind::NodeSilent(protocol::Component::HelicalFlowMeter3),
        15.0,
    ));
    let mut h = harness(&scene);
    assert!(h.run_until_event(Duration::from_secs(60), |e| matches!(e, Event::Fault(_))));
    let f = h.faults()[0].clone();
    assert!(
        matches!(&f.interlock, Interlock::InstrumentSilent { component, channel: "data", .. } if component == "HFM3"),
        "{f:?}"
    );
}

/// A harness whose helical station has its yield-stress table (built once
/// per test binary: `duct_hb::table` is shared, and parallel tests wait for
/// the one build).
fn harness_with_yield(scene: &Scene) -> Harness {
    let mut h = harness(scene);
    h.build_hb_tables().expect("yield-stress table for α = 0.5");
    h
}

fn covers(ci: Option<(f64, f64)>, truth: f64) -> bool {
    ci.is_some_and(|(lo, hi)| lo <= truth && truth <= hi)
}

/// Mean and RMS of z-scores.
fn z_mean_rms(z: &[f64]) -> (f64, f64) {
    let n = z.len() as f64;
    let mean = z.iter().sum::<f64>() / n;
    (mean, (z.iter().map(|z| z * z).sum::<f64>() / n).sqrt())
}

/// Each named 95 % interval held the truth in 93–97 % of `runs` (the
/// yield-stress issue's window).
fn assert_coverage_window(names: &[&str], held: &[usize], runs: usize) {
    for (what, &c) in names.iter().zip(held) {
        let rate = c as f64 / runs as f64;
        assert!(
            (0.93..=0.97).contains(&rate),
            "{what}: 95 % interval held {c} of {runs}"
        );
    }
}

#[test]
fn a_herschel_bulkley_mud_is_fitted_with_its_yield_stress() {
    let runs = 40;
    let (mut tau_cover, mut n_cover, mut m_cover) = (0, 0, 0);
    let (mut worst_tau, mut worst_n, mut worst_m) = (0.0f64, 0.0f64, 0.0f64);
    for seed in 1..=runs {
        let mut scene = Scene::load("helical-hb-mud").unwrap();
        scene.seed = seed;
        let mut h = harness_with_yield(&scene);
        let r = intervals(&mut h, 1).remove(0);
        assert_eq!(r.model, Some(Model::HerschelBulkley), "seed {seed}: {r:?}");
        assert!(
            !r.flags.iter().any(|f| f.starts_with("yield_stress")),
            "seed {seed}: {:?}",
            r.flags
        );
        let tau = r.yield_stress_pa.unwrap();
        let n = r.flow_behaviour_n.unwrap();
        let m = r.consistency_m_pa_sn.unwrap();
        worst_tau = worst_tau.max((tau - 5.0).abs());
        worst_n = worst_n.max((n - 0.6).abs());
        worst_m = worst_m.max((m / 0.3 - 1.0).abs());
        assert!(r.yield_stress_std_pa.is_some_and(|s| s > 0.0));
        tau_cover += usize::from(covers(r.yield_stress_ci95, 5.0));
        n_cover += usize::from(covers(r.flow_behaviour_n_ci95, 0.6));
        m_cover += usize::from(covers(r.consistency_m_ci95, 0.3));
    }
    let rate = |c: usize| c as f64 / runs as f64;
    eprintln!(
        "{runs} seeds: worst |τy − 5| {worst_tau:.3} Pa, |n − 0.6| {worst_n:.4}, |M/0.3 − 1| {worst_m:.3}; \
         95 % coverage τy {:.3}, n {:.3}, M {:.3}",
        rate(tau_cover),
        rate(n_cover),
        rate(m_cover)
    );
    // τy within 5 % or 0.3 Pa, n within 0.03.
    assert!(worst_tau <= 0.3, "τy: {worst_tau}");
    assert!(worst_n <= 0.03, "n: {worst_n}");
    // The intervals cover the truth about as often as they say (40 runs: a
    // binomial 95 % range of about 0.875–1; 0.975 each measured).
    for (what, c) in [("τy", tau_cover), ("n", n_cover), ("M", m_cover)] {
        assert!(rate(c) >= 0.875, "{what} 95 % interval covers {}", rate(c));
    }
}

/// The default channel, 2 × 8 mm (α = 0.25), whose yield-stress table was
/// refused before the node solves retried finer grids: the table builds,
/// and the station's intervals then test for a yield stress and find the
/// mud's (a few seeds; the α = 0.5 scene above carries the statistics).
#[test]
fn a_default_channel_station_tests_the_yield_stress() {
    for seed in 1..=4 {
        let mut scene = Scene::load("helical-hb-default").unwrap();
        scene.seed = seed;
        let mut h = harness(&scene);
        h.build_hb_tables()
            .expect("yield-stress table for α = 0.25");
        let r = intervals(&mut h, 1).remove(0);
        eprintln!(
            "seed {seed}: {:?} τy {:?} ± {:?}, n {:?}, M {:?}, flags {:?}",
            r.model,
            r.yield_stress_pa,
            r.yield_stress_std_pa,
            r.flow_behaviour_n,
            r.consistency_m_pa_sn,
            r.flags
        );
        assert!(
            !r.flags.iter().any(|f| f.starts_with("yield_stress")),
            "seed {seed}: {:?}",
            r.flags
        );
        assert_eq!(r.model, Some(Model::HerschelBulkley), "seed {seed}: {r:?}");
        let tau = r.yield_stress_pa.unwrap();
        assert!((tau - 5.0).abs() < 0.5, "seed {seed}: τy {tau}");
        assert!((r.flow_behaviour_n.unwrap() - 0.6).abs() < 0.05);
    }
}

#[test]
fn a_bingham_fluid_is_reported_as_bingham() {
    let (runs, mut bingham) = (12u64, 0u64);
    for seed in 1..=runs {
        let mut scene = Scene::load("helical-bingham").unwrap();
        scene.seed = seed;
        let mut h = harness_with_yield(&scene);
        let r = intervals(&mut h, 1).remove(0);
        bingham += u64::from(r.model == Some(Model::Bingham));
        assert!(
            matches!(r.model, Some(Model::Bingham | Model::HerschelBulkley)),
            "seed {seed}: {r:?}"
        );
        // Within 5 % or 0.3 Pa: when n is freed (one seed in twelve) τy
        // trades off against it.
        let tau = r.yield_stress_pa.unwrap();
        assert!((tau - 3.0).abs() < 0.3, "seed {seed}: τy {tau}");
        if r.model == Some(Model::Bingham) {
            assert!((tau / 3.0 - 1.0).abs() < 0.05, "seed {seed}: τy {tau}");
        }
        assert!((r.flow_behaviour_n.unwrap() - 1.0).abs() < 0.03);
    }
    // n = 1 is claimed unless the data resolve n ≠ 1 at the yield level.
    assert!(bingham >= runs - 2, "Bingham in {bingham} of {runs}");
}

#[test]
fn a_power_law_mud_shows_no_spurious_yield_stress() {
    use device_sim::fluid::Rheology;
    for seed in 1..=20 {
        // The rig of the yield-stress scenes, with a power-law mud.
        let mut scene = Scene::load("helical-hb-mud").unwrap();
        scene.seed = seed;
        scene.fluid.rheology = Rheology::PowerLaw {
            consistency_k_pa_sn: 0.5,
            flow_behaviour_n: 0.5,
        };
        let mut h = harness_with_yield(&scene);
        let r = intervals(&mut h, 1).remove(0);
        assert_eq!(r.model, Some(Model::PowerLaw), "seed {seed}: {r:?}");
        assert_eq!(r.yield_stress_pa, Some(0.0), "tested, none found");
        assert!(r.yield_stress_ci95.is_none());
        assert!((r.flow_behaviour_n.unwrap() - 0.5).abs() < 0.02);
        assert!(
            !r.flags.iter().any(|f| f.starts_with("yield_stress")),
            "seed {seed}: {:?}",
            r.flags
        );
    }
}

#[test]
fn until_the_table_is_handed_in_the_yield_stress_is_not_tested() {
    let scene = Scene::load("helical-hb-mud").unwrap();
    let mut h = harness(&scene);
    let first = intervals(&mut h, 1).remove(0);
    assert!(
        first.flags.iter().any(|f| f == "yield_stress_not_tested"),
        "{:?}",
        first.flags
    );
    assert_eq!(first.yield_stress_pa, None);
    assert!(matches!(
        first.model,
        Some(Model::PowerLaw | Model::Newtonian)
    ));
    // The table arrives while the second interval runs: that interval's fit
    // already has it.
    h.build_hb_tables().unwrap();
    let rs = intervals(&mut h, 2);
    let second = &rs[1];
    assert_eq!(second.model, Some(Model::HerschelBulkley), "{second:?}");
    assert!(!second.flags.iter().any(|f| f == "yield_stress_not_tested"));
}

/// The sweep adapts to a yield-stress mud: the first interval sweeps the
/// default plan and finds the yield stress; the next ones sweep the yield
/// plan (its openings, down to 2 %, with its longer points) and measure the
/// mud as well as the targets ask. A power-law mud, and a station whose yield
/// plan is empty, stay on the default plan.
#[test]
fn after_a_yield_stress_interval_the_sweep_goes_lower_and_longer() {
    let defaults = HelicalConfig::default();
    let yield_openings = defaults.yield_sweep_openings_pct.clone();
    let (mut worst_tau, mut worst_n) = (0.0f64, 0.0f64);
    let (mut cover, mut runs) = ([0usize; 3], 0);
    let mut tau_z = Vec::new();
    // 200 seeds, as the issue asks of every yield-stress scene (about 90 s
    // at opt-level 1).
    for seed in 1..=200 {
        let mut scene = Scene::load("helical-hb-mud").unwrap();
        scene.seed = seed;
        let mut h = harness_with_yield(&scene);
        let rs = intervals(&mut h, 3);
        assert_eq!(rs[0].sweep_plan, SweepPlan::Default, "seed {seed}");
        assert_eq!(rs[0].model, Some(Model::HerschelBulkley), "seed {seed}");
        for r in &rs[1..] {
            assert_eq!(r.sweep_plan, SweepPlan::YieldStress, "seed {seed}: {r:?}");
            assert_eq!(r.model, Some(Model::HerschelBulkley), "seed {seed}");
            let swept: Vec<f64> = r.points.iter().map(|p| p.opening_pct).collect();
            assert!(
                swept.iter().all(|o| yield_openings.contains(o)) && swept.contains(&2.0),
                "seed {seed}: openings {swept:?}"
            );
            // 12-s points: at least 8 × 2 × 12 s of averaging.
            assert!(r.finished_s - r.started_s >= 192.0, "seed {seed}: {r:?}");
            worst_tau = worst_tau.max((r.yield_stress_pa.unwrap() - 5.0).abs());
            worst_n = worst_n.max((r.flow_behaviour_n.unwrap() - 0.6).abs());
            tau_z.push((r.yield_stress_pa.unwrap() - 5.0) / r.yield_stress_std_pa.unwrap());
            cover[0] += usize::from(covers(r.yield_stress_ci95, 5.0));
            cover[1] += usize::from(covers(r.flow_behaviour_n_ci95, 0.6));
            cover[2] += usize::from(covers(r.consistency_m_ci95, 0.3));
            runs += 1;
        }
    }
    let (z_mean, z_rms) = z_mean_rms(&tau_z);
    eprintln!(
        "yield plan, {runs} intervals: worst |τy − 5| {worst_tau:.3} Pa, |n − 0.6| {worst_n:.4}; \
         95 % intervals hold τy {}, n {}, M {}; τy z mean {z_mean:+.2}, RMS {z_rms:.2}",
        cover[0], cover[1], cover[2]
    );
    // The targets (τy within 5 %, n within 0.02 at p95) hold for the worst of
    // these; the default plan's worst over 40 seeds is 0.3 Pa and 0.03.
    assert!(worst_tau <= 0.25, "τy: {worst_tau}");
    assert!(worst_n <= 0.02, "n: {worst_n}");
    // The stated 95 % intervals hold the truth in 93–97 % of the 400
    // intervals (the window; measured τy 378, n 383, M 382), and τy
    // is not biased against its σ. Before the points were weighted by their
    // standard errors and the flow count was refined (10⁻⁸ → 10⁻¹⁰ m³/s),
    // τy sat 0.6 σ low here and its interval held 82 of the first 96.
    assert_coverage_window(&["τy", "n", "M"], &cover, runs);
    assert!(z_mean.abs() <= 0.25, "τy z mean {z_mean}");
    assert!((0.7..=1.3).contains(&z_rms), "τy z RMS {z_rms}");

    // A power-law mud on the same rig: the default plan throughout.
    use device_sim::fluid::Rheology;
    let mut scene = Scene::load("helical-hb-mud").unwrap();
    scene.fluid.rheology = Rheology::PowerLaw {
        consistency_k_pa_sn: 0.5,
        flow_behaviour_n: 0.5,
    };
    let mut h = harness_with_yield(&scene);
    for r in intervals(&mut h, 3) {
        assert_eq!(r.sweep_plan, SweepPlan::Default, "{r:?}");
    }

    // No yield plan configured: the yield-stress mud keeps the default plan.
    let scene = Scene::load("helical-hb-mud").unwrap();
    let mut cfg = helical_config_for(&scene, 0);
    cfg.yield_sweep_openings_pct.clear();
    let mut h = harness_with(&scene, cfg, true);
    for r in intervals(&mut h, 3) {
        assert_eq!(r.sweep_plan, SweepPlan::Default, "{r:?}");
        assert_eq!(r.model, Some(Model::HerschelBulkley));
    }
}

/// The Bingham mud on the yield plan, 200 seeds (400 intervals after each
/// learning one): Bingham every time, τy within 5 %, and the stated 95 %
/// intervals of τy and M holding the truth in 93–97 % of them. Before the
/// points' errors were propagated through the end-loss fit with the
/// gradients (the end loss's spread had been added in quadrature), τy's
/// interval held 367 of 400 (z RMS 1.22).
#[test]
fn a_bingham_mud_on_the_yield_plan_is_covered_by_its_intervals() {
    let (mut cover, mut runs, mut worst_tau) = ([0usize; 2], 0, 0.0f64);
    let mut tau_z = Vec::new();
    for seed in 1..=200 {
        let mut scene = Scene::load("helical-bingham").unwrap();
        scene.seed = seed;
        let mut h = harness_with_yield(&scene);
        for r in &intervals(&mut h, 3)[1..] {
            assert_eq!(r.sweep_plan, SweepPlan::YieldStress, "seed {seed}: {r:?}");
            assert_eq!(r.model, Some(Model::Bingham), "seed {seed}: {r:?}");
            let tau = r.yield_stress_pa.unwrap();
            worst_tau = worst_tau.max((tau - 3.0).abs());
            tau_z.push((tau - 3.0) / r.yield_stress_std_pa.unwrap());
            cover[0] += usize::from(covers(r.yield_stress_ci95, 3.0));
            cover[1] += usize::from(covers(r.consistency_m_ci95, 0.03));
            runs += 1;
        }
    }
    let (z_mean, z_rms) = z_mean_rms(&tau_z);
    eprintln!(
        "Bingham yield plan, {runs} intervals: worst |τy − 3| {worst_tau:.3} Pa; 95 % intervals \
         hold τy {}, M {}; τy z mean {z_mean:+.2}, RMS {z_rms:.2}",
        cover[0], cover[1]
    );
    assert!(worst_tau <= 0.15, "τy: {worst_tau}");
    assert_coverage_window(&["τy", "M"], &cover, runs);
    assert!(z_mean.abs() <= 0.25, "τy z mean {z_mean}");
    assert!((0.85..=1.15).contains(&z_rms), "τy z RMS {z_rms}");
}

/// A point's standard errors keep the rounding of the transmitters, not
/// only the wire's much finer count: a meter without noise, rounding to
/// 1 µL/s, reads one value throughout a point, and its mean is still only
/// known to about `1e-9/√12` m³/s.
#[test]
fn a_quiet_meter_keeps_its_transmitter_rounding_in_the_points_errors() {
    let mut scene = Scene::load("helical-mud").unwrap();
    for (c, p) in scene.instruments.iter_mut() {
        if matches!(c, protocol::Component::HelicalFlowMeter3) {
            (p.noise_rel, p.noise_std, p.resolution) = (0.0, 0.0, 1e-9);
        }
    }
    let sems = |flow_resolution_m3_s: f64| {
        let cfg = HelicalConfig {
            flow_resolution_m3_s,
            ..helical_config_for(&scene, 0)
        };
        let mut h = harness_with(&scene, cfg, false);
        let r = intervals(&mut h, 1).remove(0);
        r.points
            .iter()
            .map(|p| p.flow_sem_m3_s)
            .collect::<Vec<f64>>()
    };
    let rounding = 1e-9 / 12f64.sqrt();
    for s in sems(1e-9) {
        assert!((0.95 * rounding..1.2 * rounding).contains(&s), "{s:e}");
    }
    // Told the transmitter does not round, only the wire's 1e-10 is left.
    for s in sems(0.0) {
        assert!(s < 0.15 * rounding, "{s:e}");
    }
}

#[test]
fn the_transmitter_resolutions_are_checked_by_name() {
    let ok = HelicalConfig {
        pressure_resolution_pa: 0.0,
        ..HelicalConfig::default()
    };
    assert!(ok.problems().is_empty(), "{:?}", ok.problems());
    let bad = HelicalConfig {
        flow_resolution_m3_s: -1e-9,
        ..HelicalConfig::default()
    };
    let problems = bad.problems();
    assert!(
        problems
            .iter()
            .any(|e| e.to_string().contains("flow_resolution_m3_s")),
        "{problems:?}"
    );
}

/// Valve 8 is judged on a report from after its travel allowance: its node
/// silent (under the data timeout) from half a second before the allowance
/// ends to 0.2 s after, while the valve arrives 0.1 s after the allowance,
/// is no mismatch, though the last report before the silence disagreed.
/// The same silence on a valve too slow to arrive trips, at its first
/// report after the allowance.
#[test]
fn valve_8_is_judged_on_a_report_from_after_its_allowance() {
    use device_sim::fault::Fault;
    let allowance = Duration::from_secs_f64(HelicalConfig::default().valve_travel_allowance_s);
    // When HCV8 starts to move to the sweep's second opening (the same in
    // every run of the seeded scene up to the silence, whatever the valve's
    // speed): the station's command went at most a plant step before, so
    // the allowance ends at most a step before `due`.
    let mut probe = harness(&Scene::load("helical-mud").unwrap());
    let start = loop {
        probe.step();
        let rig = probe
            .plant
            .helical(rheo_integration_tests::slot0())
            .unwrap();
        if rig.opening_pct < 100.0 - 1e-9 {
            break probe.now();
        }
        assert!(probe.now() < Duration::from_secs(200), "HCV8 never moved");
    };
    let due = start + allowance;
    let silence = Fault {
        kind: FaultKind::NodeSilent(protocol::Component::HelicalValve8),
        slot: rheo_integration_tests::slot0(),
        at: due - Duration::from_millis(500),
        until: Some(due + Duration::from_millis(200)),
    };
    // helical-mud's sweep: 100 %, then 45 %.
    let target_pct = 45.0;
    for (arrive_after_s, trips) in [(0.1, false), (5.0, true)] {
        let mut scene = Scene::load("helical-mud").unwrap();
        if let Some(hx) = scene.helical.as_mut() {
            hx.valve_speed_pct_s =
                (100.0 - target_pct) / (allowance.as_secs_f64() + arrive_after_s);
        }
        scene.faults.push(silence);
        let mut h = harness(&scene);
        h.run_until(due + Duration::from_secs(3));
        let mismatch: Vec<_> = h
            .faults()
            .into_iter()
            .filter(|f| matches!(f.interlock, Interlock::ActuatorMismatch { .. }))
            .cloned()
            .collect();
        assert_eq!(
            !mismatch.is_empty(),
            trips,
            "valve arriving {arrive_after_s} s after the allowance: {:?}",
            h.faults()
        );
        assert!(
            h.faults()
                .iter()
                .all(|f| matches!(f.interlock, Interlock::ActuatorMismatch { .. })),
            "the silence is under the data timeout: {:?}",
            h.faults()
        );
        if let Some(f) = mismatch.first() {
            assert!(
                f.at_s >= (due + Duration::from_millis(200)).as_secs_f64() - 0.02,
                "tripped at {} s on a report from before the silence (allowance over at {} s)",
                f.at_s,
                due.as_secs_f64()
            );
        }
    }
}
