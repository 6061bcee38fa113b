//! The concentric-cylinder station (issue 18) against the simulated rig of
//! Fig. 2.2/2.3: the plant solves the coupled helical flow with its own
//! numerics (rheo-device-sim `concentric`), the station fits the decoupled
//! relations (rheo-core `couette_fit`). Every scene asks the same question:
//! is any value the station states without a flag off its truth by more
//! than its uncertainty says?

use device_sim::fault::FaultKind;
use device_sim::Scene;
use protocol::{Component, StationSlot};
use rheo_core::concentric::ConcentricStation;
use rheo_core::harness::{concentric_config_for, truth, Harness};
use rheo_core::multi::AnyStation;
use rheo_core::record::{ConcentricRecord, Flag, Interlock, PhaseName};
use rheo_core::tube_fit::Model;
use rheo_core::{OperatorCommand, StationSet};
use rheo_integration_tests::fault_at;
use std::time::Duration;

fn harness(scene: &Scene) -> Harness {
    let st = ConcentricStation::new(concentric_config_for(scene, 0), Duration::ZERO).unwrap();
    let set = StationSet::from_stations(vec![AnyStation::Concentric(Box::new(st))]).unwrap();
    let mut h = Harness::with_stations(scene, set).unwrap();
    h.command(OperatorCommand::Start);
    h
}

/// The first `n` intervals (an interval takes 75–95 s of rig time; this
/// fails after 200 s each).
fn intervals(h: &mut Harness, n: usize) -> Vec<ConcentricRecord> {
    let end = h.now() + Duration::from_secs(200 * n as u64 + 60);
    while h.concentric_intervals().len() < n {
        assert!(h.now() < end, "faults: {:?}", h.faults());
        h.step();
    }
    h.concentric_intervals().into_iter().cloned().collect()
}

fn slot0() -> StationSlot {
    StationSlot::new(0).unwrap()
}

/// `(stated, within 2σ)` of `records`, failing on a stated value beyond
/// 4σ of the truth: the combined viscosity, and each side's own value when
/// the record has no combined one but does not flag the two as disagreeing
/// (`methods_unchecked`: the side it has is its value).
fn judge(scene: &Scene, records: &[ConcentricRecord]) -> (usize, usize) {
    let (mut stated, mut close) = (0, 0);
    for r in records {
        let t = truth(&scene.fluid, r.reference_shear_rate_1_s).viscosity_pa_s;
        let mut values = Vec::new();
        if let (Some(v), Some(s)) = (r.viscosity_pa_s, r.viscosity_std_pa_s) {
            values.push(("combined", v, s));
        } else if !r.flags.contains(&Flag::MethodsDisagree) {
            for (side, f) in [("torque", &r.torque_fit), ("axial", &r.axial_fit)] {
                if let Some((v, s)) = f
                    .as_ref()
                    .and_then(|f| f.viscosity_pa_s.zip(f.viscosity_std_pa_s))
                {
                    values.push((side, v, s));
                }
            }
        }
        for (side, v, s) in values {
            let z = (v - t) / s;
            assert!(
                z.abs() <= 4.0,
                "{}: interval {} {side} {v} ± {s} against {t} (z {z:.1}), flags {:?}",
                scene.name,
                r.interval,
                r.flags
            );
            stated += 1;
            close += usize::from(z.abs() <= 2.0);
        }
    }
    (stated, close)
}

/// Oil, a power-law mud and a yield-stress mud, three seeds of three
/// intervals each: the chosen law is the mud's, no stated value is off by
/// more than 4σ, most are within 2σ, and most intervals give a value.
#[test]
fn three_muds_give_their_viscosity_within_its_uncertainty() {
    for (name, model) in [
        ("concentric-oil", Model::Newtonian),
        ("concentric-mud", Model::PowerLaw),
        ("concentric-hb-mud", Model::HerschelBulkley),
    ] {
        let (mut stated, mut close, mut combined, mut total) = (0, 0, 0, 0);
        for seed in 1..=3 {
            let mut scene = Scene::load(name).unwrap();
            scene.seed = seed;
            let mut h = harness(&scene);
            let rs = intervals(&mut h, 3);
            assert!(h.faults().is_empty(), "{name}: {:?}", h.faults());
            for r in &rs {
                assert!(r.error.is_none(), "{name}: {r:?}");
                // The zero read the static head, ρ g L, give or take the
                // gauges' gain errors at line pressure (0.05 % of 300 kPa
                // each), which it takes off every point with the head.
                let head = scene.fluid.density_kg_m3 * 9.81 * 0.1;
                let z = r.head_zero_pa.unwrap();
                assert!((z - head).abs() < 600.0, "{name}: head {z} vs {head}");
                if let Some(f) = &r.combined_fit {
                    assert_eq!(f.model, model, "{name} seed {seed}: {r:?}");
                    combined += 1;
                }
                // No slip in these muds: none is reported, although the
                // sides' gain errors differ (the slip's σ carries them).
                assert!(!r.flags.contains(&Flag::WallSlip), "{name}: {r:?}");
                total += 1;
            }
            let (s, c) = judge(&scene, &rs);
            stated += s;
            close += c;
        }
        eprintln!("{name}: {combined}/{total} combined, {close}/{stated} within 2σ");
        assert!(combined * 3 >= total * 2, "{name}: {combined} of {total}");
        // The transmitters' gain errors are drawn from their classes: with
        // the station's accuracy terms in σ, 60 of 60 such values were within
        // 2σ (10 seeds); without them 47 of 53, |z| up to 3.5.
        assert!(
            close * 10 >= stated * 9,
            "{name}: {close} of {stated} within 2σ"
        );
    }
}

/// The sweep's speeds in any order measure the same, with the zero read at
/// rest (CM1 counts as stopped below the slowest speed's tolerance, not the
/// first's: with a descending list that was 2.5 rad/s).
#[test]
fn speeds_in_descending_order_measure_the_same() {
    let scene = Scene::load("concentric-oil").unwrap();
    let mut cfg = concentric_config_for(&scene, 0);
    cfg.speeds_rad_s.reverse();
    let st = ConcentricStation::new(cfg, Duration::ZERO).unwrap();
    let set = StationSet::from_stations(vec![AnyStation::Concentric(Box::new(st))]).unwrap();
    let mut h = Harness::with_stations(&scene, set).unwrap();
    h.command(OperatorCommand::Start);
    let rs = intervals(&mut h, 2);
    assert!(h.faults().is_empty(), "{:?}", h.faults());
    let (stated, _) = judge(&scene, &rs);
    assert_eq!(stated, 2, "{rs:?}");
    for r in &rs {
        // The zero was read with the rotor at rest.
        assert!(r.torque_zero_n_m.unwrap().abs() < 1e-5, "{r:?}");
    }
}

/// A blocked rotor: CM1 reads nothing while told to turn. The station trips
/// `motor_stall` within the ramp allowance (and a report) of the stall
/// showing, and the rig's drive is told to stop with CCV6 open.
#[test]
fn a_stalled_motor_trips_and_goes_to_the_safe_state() {
    let scene = Scene::load("concentric-motor-stall").unwrap();
    let mut h = harness(&scene);
    let tripped = h.run_until_event(Duration::from_secs(400), |e| {
        matches!(e, rheo_core::harness::Event::Fault(f)
            if matches!(f.interlock, Interlock::MotorStall { .. }))
    });
    assert!(tripped, "faults: {:?}", h.faults());
    let f = h.faults()[0].clone();
    let onset = h.plant.fault_onsets()[0].1.expect("the stall showed");
    let after = f.at_s - onset.as_secs_f64();
    assert!(
        (0.0..=4.0 + 0.5).contains(&after),
        "tripped {after} s after the stall showed"
    );
    h.run_until(h.now() + Duration::from_secs(2));
    let rig = h.plant.concentric(slot0()).unwrap();
    assert_eq!(rig.speed_cmd_rad_s, 0.0);
    assert_eq!(rig.opening_cmd_pct, 100.0);
    assert_eq!(h.stations.stations()[0].phase(), PhaseName::Faulted);
}

/// CT2 reading far above any mud's torque (a body in the gap): over-torque
/// trips, the motor stops.
#[test]
fn over_torque_trips_and_stops_the_motor() {
    let mut scene = Scene::load("concentric-oil").unwrap();
    scene.faults = vec![fault_at(
        FaultKind::SensorOffset(Component::ConcentricTorque2, 0.05),
        30.0,
    )];
    let mut h = harness(&scene);
    h.run_until(Duration::from_secs(35));
    let f = h.faults();
    assert!(
        matches!(
            f.first().map(|f| &f.interlock),
            Some(Interlock::OverTorque { .. })
        ),
        "{f:?}"
    );
    let rig = h.plant.concentric(slot0()).unwrap();
    assert_eq!(rig.speed_cmd_rad_s, 0.0);
    assert_eq!(rig.opening_cmd_pct, 100.0);
}

/// A torque transducer that falls silent trips within its data timeout;
/// a line surge past `pressure_max_pa` at the taps trips too.
#[test]
fn a_silent_transducer_and_an_overpressure_trip() {
    let mut scene = Scene::load("concentric-oil").unwrap();
    scene.faults = vec![fault_at(
        FaultKind::NodeSilent(Component::ConcentricTorque2),
        20.0,
    )];
    let mut h = harness(&scene);
    h.run_until(Duration::from_secs(25));
    let f = h.faults();
    assert!(
        matches!(f.first().map(|f| &f.interlock),
            Some(Interlock::InstrumentSilent { component, .. }) if component == "CT2"),
        "{f:?}"
    );
    assert!(f[0].at_s <= 20.0 + 1.0 + 0.2, "{}", f[0].at_s);
    let mut scene = Scene::load("concentric-oil").unwrap();
    scene.faults = vec![fault_at(FaultKind::LinePressure(700e3), 20.0)];
    let mut h = harness(&scene);
    h.run_until(Duration::from_secs(25));
    let f = h.faults();
    assert!(
        matches!(f.first().map(|f| &f.interlock),
            Some(Interlock::ChannelOverpressure { component, .. })
                if component == "CPG3" || component == "CPG4"),
        "{f:?}"
    );
}

/// Slip at the walls: the flux feels it about three times as much as the
/// rotation. Strong slip (0.4 mm/(Pa·s)): every interval is called
/// `methods_disagree` with `wall_slip` as the reason, and no value is given
/// (before the combined fit had a slip term, 2 of 20 such intervals passed
/// the agreement and stated values 0.9 % low with |z| up to 7.5). Light slip
/// (0.1 mm/(Pa·s)): the values given are the slip-corrected ones, within
/// their σ.
#[test]
fn wall_slip_is_flagged_not_reported() {
    let scene = Scene::load("concentric-wall-slip").unwrap();
    let mut h = harness(&scene);
    let rs = intervals(&mut h, 4);
    for r in &rs {
        assert!(
            r.flags.contains(&Flag::MethodsDisagree) && r.flags.contains(&Flag::WallSlip),
            "{r:?}"
        );
        assert!(r.viscosity_pa_s.is_none(), "{r:?}");
    }
    let mut light = Scene::load("concentric-mud").unwrap();
    light.faults = vec![fault_at(FaultKind::WallSlip(1e-4), 0.0)];
    let mut h = harness(&light);
    let rs = intervals(&mut h, 4);
    let (stated, _) = judge(&light, &rs);
    assert!(
        stated >= 3,
        "{stated} of 4 light-slip intervals gave a value"
    );
}

/// CT2's zero drifting: the zero before the speed sweep and the one read
/// again during the flow sweep (CM1 stopped) give each torque point its
/// zero along the line between them; the move is flagged, and no value is
/// off by more than its σ says. (Without the second zero 5 of 30 such
/// intervals stated values 0.8 % off with a σ of 0.08 %.)
#[test]
fn a_drifting_torque_zero_gives_no_confident_wrong_value() {
    let scene = Scene::load("concentric-torque-drift").unwrap();
    let mut h = harness(&scene);
    let rs = intervals(&mut h, 4);
    // The zero followed the drift: the last interval's zero is the drift
    // so far (0.5 µN·m/s since the start), within 10 %.
    let last = rs.last().unwrap();
    let zero = last.torque_zero_n_m.unwrap();
    let expect = 5e-7 * last.started_s;
    assert!((zero / expect - 1.0).abs() < 0.1, "{zero} vs {expect}");
    assert!(
        rs.iter().all(|r| r.flags.contains(&Flag::TorqueZeroMoved)),
        "{rs:?}"
    );
    let (stated, _) = judge(&scene, &rs);
    assert!(stated >= 3, "{stated} of 4 intervals gave a value");
}

/// `[[concentric]]` in a run file: parsed, built on the free node ids, and
/// `check-config` names every bad key.
#[test]
fn a_concentric_table_is_configured_and_checked() {
    let text = "interface = \"vcan0\"\n[[concentric]]\nname = \"c1\"\nslot = 2\n";
    let cfg = rheo_core::config::file::RunConfig::parse(text).unwrap();
    let set = cfg.stations(Duration::ZERO).unwrap();
    assert!(matches!(set.stations()[0], AnyStation::Concentric(_)));
    let bad = "interface = \"vcan0\"\n[[concentric]]\nname = \"c1\"\nslot = 2\n\
               inner_radius_m = 0.03\nspeeds_rad_s = [1.0, 2.0]\ntorque_max_n_m = -1.0\n\
               step_timeout_s = 1.0\n";
    let problems = rheo_core::config::check::check(bad).unwrap_err();
    let keys: Vec<&str> = problems.iter().map(|p| p.key.as_str()).collect();
    for k in [
        "concentric[0].inner_radius_m",
        "concentric[0].speeds_rad_s",
        "concentric[0].torque_max_n_m",
        "concentric[0].step_timeout_s",
    ] {
        assert!(keys.contains(&k), "{k} not in {keys:?}");
    }
    // The WITS0 feed knows it by name, and that it measures no density.
    let wits = format!(
        "{text}[wits]\nport = \"/dev/ttyS0\"\n[wits.stations.c1]\nsample_location = \"PIT1\"\n"
    );
    rheo_core::config::check::check(&wits).unwrap();
    let density = format!("{wits}density_item = \"0132\"\n");
    let problems = rheo_core::config::check::check(&density).unwrap_err();
    assert!(
        problems
            .iter()
            .any(|p| p.key == "wits.stations.c1.density_item"),
        "{problems:?}"
    );
}
