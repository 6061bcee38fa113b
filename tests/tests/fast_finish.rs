//! Issue 17, point 3: the fast finish. Once a fill's steps are measured,
//! the rest of the fill only brings tank 15 up to level sensor 17 for the
//! density; control valve 7 then goes to the highest setpoint whose flow
//! the inlet valves can still stop short of high-high
//! (`fill_finish_fast`). The cycle is shorter, and what it measures is
//! as good: every unflagged value within its stated uncertainty of the
//! sim's truth, with and without it.

use device_sim::fault::{Fault, FaultKind};
use device_sim::Scene;
use protocol::{Command, Component, Message, StationSlot};
use rheo_core::harness::{station_config_for, truth, Event, Harness};
use rheo_core::record::{CycleRecord, PhaseName};
use rheo_core::OperatorCommand;
use rheo_integration_tests::off_truth;
use std::time::Duration;

/// Control valve 7's setpoints the station sent, with their times (s).
fn cv7_setpoints(h: &Harness) -> Vec<(f64, f64)> {
    h.sent_frames()
        .iter()
        .filter_map(|(t, f)| match Message::try_from(f) {
            Ok(Message::Command {
                node,
                command: Command::ControlValveSetpoint { pressure_pa },
            }) if node.component == Component::ControlValve7 => {
                Some((t.as_secs_f64(), pressure_pa))
            }
            _ => None,
        })
        .collect()
}

/// Each fill's span (start, end at level sensor 17) and cycle number.
fn fills(h: &Harness) -> Vec<(u64, f64, f64)> {
    let mut out = Vec::new();
    let mut open: Option<(u64, f64)> = None;
    for e in h.events() {
        if let Event::Phase(p) = e {
            if p.to == PhaseName::Fill {
                open = Some((p.cycle, p.at_s));
            } else if p.from == PhaseName::Fill {
                if let Some((c, t0)) = open.take() {
                    out.push((c, t0, p.at_s));
                }
            }
        }
    }
    out
}

struct Run {
    records: Vec<CycleRecord>,
    fills: Vec<(u64, f64, f64)>,
    cv7: Vec<(f64, f64)>,
}

fn run(scene: &Scene, fast: bool, cycles: usize) -> Run {
    let mut cfg = station_config_for(scene, 0);
    cfg.fill_finish_fast = fast;
    // The 10-s gel off: the fill is the steps and the finish.
    cfg.gel.short = false;
    let mut h = Harness::new(scene, vec![cfg]).unwrap();
    h.command(OperatorCommand::Start);
    let records = rheo_integration_tests::run_cycles(&mut h, cycles, 400 * cycles as u64);
    assert!(h.faults().is_empty(), "{:?}", h.faults());
    Run {
        records,
        fills: fills(&h),
        cv7: cv7_setpoints(&h),
    }
}

/// The highest control-valve-7 setpoint `r` sent from `t0_s` to `t1_s`.
fn cv7_max(r: &Run, t0_s: f64, t1_s: f64) -> f64 {
    r.cv7
        .iter()
        .filter(|(t, _)| (t0_s..=t1_s).contains(t))
        .map(|&(_, p)| p)
        .fold(0.0, f64::max)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Every value of the records after the survey, flagged or not, against
/// the truth: off by at most three of its own standard uncertainties.
fn assert_within_uncertainty(scene: &Scene, records: &[CycleRecord], label: &str) {
    for r in records.iter().filter(|r| r.cycle >= 2) {
        let t = truth(&scene.fluid, r.reference_shear_rate_1_s);
        let checks = [
            (
                "viscosity",
                r.viscosity_pa_s,
                r.viscosity_std_pa_s,
                t.viscosity_pa_s,
            ),
            (
                "density",
                r.density_kg_m3,
                r.density_std_kg_m3,
                scene.fluid.density_kg_m3,
            ),
        ];
        let off = off_truth(&checks, 3.0);
        assert!(
            off.is_empty(),
            "{label}, cycle {}: {off:?}, flags {:?}",
            r.cycle,
            r.flags
        );
    }
}

#[test]
fn the_fast_finish_shortens_the_fill_and_measures_as_well() {
    for (name, saved_s) in [("mud-power-law", 6.0), ("quick-oil", 3.0)] {
        let scene = Scene::load(name).unwrap();
        let slow = run(&scene, false, 7);
        let fast = run(&scene, true, 7);
        let span = |r: &Run| {
            median(
                r.fills
                    .iter()
                    .filter(|f| f.0 >= 2)
                    .map(|f| f.2 - f.1)
                    .collect(),
            )
        };
        let (slow_s, fast_s) = (span(&slow), span(&fast));
        println!("{name}: median fill {slow_s:.1} s, fast finish {fast_s:.1} s");
        assert!(
            fast_s <= slow_s - saved_s,
            "{name}: fill {fast_s:.1} s with the fast finish, {slow_s:.1} s without"
        );
        // The first fill (level sensor 17 never tripped yet) finishes as
        // before; later ones higher than any step of the plan.
        let (_, t0, t1) = fast.fills[0];
        let (_, s0, s1) = slow.fills[0];
        let (first_max, first_max_slow) = (cv7_max(&fast, t0, t1), cv7_max(&slow, s0, s1));
        assert_eq!(first_max, first_max_slow, "{name}: the first fill");
        for (cycle, t0, t1) in fast.fills.iter().filter(|f| f.0 >= 2) {
            let r = fast.records.iter().find(|r| r.cycle == *cycle);
            let Some(r) = r else { continue };
            let top = r.steps.iter().map(|s| s.setpoint_pa).fold(0.0, f64::max);
            let max = cv7_max(&fast, *t0, *t1);
            assert!(
                max > top,
                "{name}, cycle {cycle}: finish {max} Pa, top step {top} Pa"
            );
        }
        assert_within_uncertainty(&scene, &slow.records, &format!("{name} as before"));
        assert_within_uncertainty(&scene, &fast.records, &format!("{name} fast finish"));
    }
}

/// Flow meter 9 reads far more than the fast finish may flow (here an
/// offset injected as the finish begins, as a mud much thinner than its
/// steps would): control valve 7 goes back to the finish without it, at
/// once, and the fill ends without an overfill.
#[test]
fn a_finish_flowing_above_its_limit_falls_back() {
    let scene = Scene::load("mud-power-law").unwrap();
    let mut cfg = station_config_for(&scene, 0);
    cfg.gel.short = false;
    let fallback_pa = cfg.fill_finish_pa.unwrap();
    let mut h = Harness::new(&scene, vec![cfg]).unwrap();
    h.command(OperatorCommand::Start);
    // The second fill's fast finish: the first setpoint above the plan's.
    let limit = Duration::from_secs(600);
    let raised_at = loop {
        assert!(h.now() < limit, "no fast finish");
        h.step();
        let in_second = fills(&h).len() == 1;
        if in_second {
            if let Some(&(t, p)) = cv7_setpoints(&h).last() {
                if p > fallback_pa && t > fills(&h)[0].2 {
                    break t;
                }
            }
        }
    };
    h.plant.inject(Fault {
        kind: FaultKind::SensorOffset(Component::FlowMeter9, 2e-4),
        slot: StationSlot::new(0).unwrap(),
        at: h.now(),
        until: None,
    });
    h.run_until(h.now() + Duration::from_secs(3));
    let back = cv7_setpoints(&h)
        .into_iter()
        .find(|&(t, p)| t > raised_at && p <= fallback_pa);
    let Some((t, p)) = back else {
        panic!("control valve 7 stayed up: {:?}", cv7_setpoints(&h));
    };
    assert_eq!(p, fallback_pa);
    assert!(t - raised_at < 3.0, "back after {:.2} s", t - raised_at);
    assert!(
        h.faults()
            .iter()
            .all(|f| !format!("{:?}", f.interlock).contains("overfill")),
        "{:?}",
        h.faults()
    );
}
