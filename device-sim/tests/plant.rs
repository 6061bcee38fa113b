//! The plant's physics, open loop: commands in, frames out, against closed forms.

use protocol::{
    CanFrame, Command, Component, Message, Node, Reading, StationSlot, ValveCommand, ValvePosition,
};
use rheo_device_sim::{Plant, Scene};
use std::time::Duration;

fn slot0() -> StationSlot {
    StationSlot::new(0).unwrap()
}

fn send(p: &mut Plant, c: Component, command: Command) {
    let f = Message::Command {
        node: Node::new(slot0(), c),
        command,
    }
    .encode()
    .unwrap();
    p.handle_frame(p.now(), &f);
}

fn valve(p: &mut Plant, c: Component, open: bool) {
    send(
        p,
        c,
        Command::Valve(if open {
            ValveCommand::Open
        } else {
            ValveCommand::Close
        }),
    );
}

/// Run to `t_s`, returning the frames sent.
fn run(p: &mut Plant, t_s: f64) -> Vec<CanFrame> {
    let end = Duration::from_secs_f64(t_s);
    let mut out = Vec::new();
    while p.poll_timeout() <= end {
        let t = p.poll_timeout();
        p.handle_timeout(t);
        while let Some(f) = p.poll_transmit() {
            out.push(f);
        }
    }
    out
}

/// Oil without noise or calibration errors, and without the command watchdog:
/// these tests command once and watch the physics, with no station refreshing.
fn quiet_oil() -> Scene {
    let mut s = Scene::load("oil").unwrap();
    s.rig.command_watchdog_s = 0.0;
    for p in s.instruments.values_mut() {
        p.noise_std = 0.0;
        p.noise_rel = 0.0;
        p.offset = 0.0;
        p.gain_error = 0.0;
    }
    s
}

#[test]
fn fill_flow_is_poiseuille_and_the_tank_fills() {
    let scene = quiet_oil();
    let mut p = Plant::new(&scene, &[slot0()]);
    valve(&mut p, Component::ValveEv6, true);
    valve(&mut p, Component::ValveEv10, true);
    send(
        &mut p,
        Component::ControlValve7,
        Command::ControlValveSetpoint { pressure_pa: 20e3 },
    );
    run(&mut p, 10.0);
    let s = p.snapshot(slot0()).unwrap();
    let dp = s.p8_pa - s.tank_pressure_pa;
    let d: f64 = scene.rig.tube_diameter_m;
    let a = std::f64::consts::PI * d * d / 4.0;
    // Δp = viscous + (α + 0.20 + 38/Re + K_inlet) ρ v̄²/2 with α = 2 and a
    // rounded inlet (K_inlet = 0): the sim's own end losses (fluid.rs).
    let v = s.fill_flow_m3_s / a;
    let visc = 128.0 * 0.02 * scene.rig.tube_length_m * s.fill_flow_m3_s
        / (std::f64::consts::PI * d.powi(4));
    let re = 870.0 * v * d / 0.02;
    assert_eq!(scene.rig.inlet_loss_k, 0.0);
    assert!(
        (visc + (2.2 + 38.0 / re) * 870.0 * v * v / 2.0 - dp).abs() < 1e-6 * dp,
        "{s:?}"
    );
    assert!(
        (s.p8_pa - 20e3).abs() < 150.0,
        "CV7 regulates gauge 8: {}",
        s.p8_pa
    );
    let l0 = s.level_m;
    run(&mut p, 20.0);
    let l1 = p.snapshot(slot0()).unwrap().level_m;
    assert!((l1 - l0 - 10.0 * s.fill_flow_m3_s / scene.rig.tank_area_m2).abs() < 1e-4);
}

#[test]
fn return_runs_backwards_below_line_pressure_and_forwards_above() {
    let scene = quiet_oil();
    let mut p = Plant::new(&scene, &[slot0()]);
    // Tank vented (16 open) and 21 opened: the line pushes fluid into the tank.
    valve(&mut p, Component::ValveEv21, true);
    run(&mut p, 3.0);
    let s = p.snapshot(slot0()).unwrap();
    assert!(s.return_flow_m3_s < 0.0, "backflow into the tank: {s:?}");
    // Close 21, pressurise above the line, open 21: flow goes out.
    valve(&mut p, Component::ValveEv21, false);
    valve(&mut p, Component::DeflationValve16, false);
    valve(&mut p, Component::ValveEv13, true);
    send(
        &mut p,
        Component::Compressor12,
        Command::Compressor { run: true },
    );
    let mut t = 3.0;
    while p.snapshot(slot0()).unwrap().tank_pressure_pa < scene.line.pressure_pa + 50e3 {
        t += 0.5;
        run(&mut p, t);
        assert!(t < 60.0, "compressor builds pressure");
    }
    valve(&mut p, Component::ValveEv21, true);
    run(&mut p, t + 2.0);
    assert!(p.snapshot(slot0()).unwrap().return_flow_m3_s > 0.0);
    // Venting brings the tank back to atmospheric.
    send(
        &mut p,
        Component::Compressor12,
        Command::Compressor { run: false },
    );
    valve(&mut p, Component::ValveEv21, false);
    valve(&mut p, Component::DeflationValve16, true);
    run(&mut p, t + 20.0);
    assert!(p.snapshot(slot0()).unwrap().tank_pressure_pa.abs() < 100.0);
}

#[test]
fn instruments_publish_at_their_rates_with_sequence_counters() {
    let scene = Scene::load("oil").unwrap();
    let mut p = Plant::new(&scene, &[slot0()]);
    let frames = run(&mut p, 9.99);
    let mut pg8 = Vec::new();
    let mut heartbeats = 0;
    for f in &frames {
        match Message::try_from(f).unwrap() {
            Message::Measurement {
                node,
                seq,
                reading: Reading::Pressure { .. },
            } if node.component == Component::Gauge8 => pg8.push(seq),
            Message::Heartbeat { .. } => heartbeats += 1,
            Message::Measurement {
                node,
                reading: Reading::ValvePosition(pos),
                ..
            } if node.component == Component::DeflationValve16 => {
                assert_eq!(pos, ValvePosition::Open)
            }
            _ => {}
        }
    }
    assert_eq!(pg8.len(), 100, "gauge 8 at 10 Hz");
    assert!(pg8.windows(2).all(|w| w[1] == w[0].wrapping_add(1)));
    // Eighteen nodes of Fig. 2.1 and temperature transmitter 26 (issue 15).
    assert_eq!(heartbeats, 19 * 10, "every node's heartbeat at 1 Hz");
    let tt26 = frames
        .iter()
        .filter(|f| {
            matches!(
                Message::try_from(*f),
                Ok(Message::Measurement {
                    node,
                    reading: Reading::Temperature { .. },
                    ..
                }) if node.component == Component::TemperatureTransmitter26
            )
        })
        .count();
    assert_eq!(tt26, 20, "temperature transmitter 26 at 2 Hz");
}

#[test]
fn valves_travel_and_report_moving() {
    let scene = quiet_oil();
    let mut p = Plant::new(&scene, &[slot0()]);
    valve(&mut p, Component::ValveEv21, true);
    let frames = run(&mut p, 2.0);
    let positions: Vec<ValvePosition> = frames
        .iter()
        .filter_map(|f| match Message::try_from(f).ok()? {
            Message::Measurement {
                node,
                reading: Reading::ValvePosition(p),
                ..
            } if node.component == Component::ValveEv21 => Some(p),
            _ => None,
        })
        .collect();
    assert!(positions.contains(&ValvePosition::Moving));
    assert_eq!(positions.last(), Some(&ValvePosition::Open));
}

#[test]
fn scene_errors_are_clear() {
    let bad = [
        ("name = \"x\"\n[fluid]\nmodel = \"power_law\"\ndensity_kg_m3 = 1000.0\n", "consistency_k_pa_sn"),
        ("name = \"x\"\n[fluid]\nmodel = \"newtonian\"\nviscosity_pa_s = 0.01\ndensity_kg_m3 = 1000.0\n[instruments.XX9]\n", "no such component"),
        ("name = \"x\"\n[fluid]\nmodel = \"newtonian\"\nviscosity_pa_s = 0.01\ndensity_kg_m3 = 1000.0\nbogus = 1\n", "unknown field"),
        ("name = \"x\"\n[fluid]\nmodel = \"newtonian\"\nviscosity_pa_s = 0.01\ndensity_kg_m3 = 1000.0\n[[faults]]\nkind = \"valve_stuck\"\ncomponent = \"PG8\"\n", "not an on/off valve"),
        ("name = \"x\"\n[fluid]\nmodel = \"newtonian\"\nviscosity_pa_s = 0.01\ndensity_kg_m3 = 1000.0\n[rig]\nhigh_level_m = 0.01\n", "low_level_m < high_level_m"),
        ("base = \"no-such\"\nname = \"x\"\n", "not a built-in scene"),
        ("base = 3\nname = \"x\"\n", "base must name a built-in scene"),
        ("name = \"x\"\n[fluid]\nmodel = \"newtonian\"\nviscosity_pa_s = 0.01\ndensity_kg_m3 = 1000.0\n[rig]\nentrance_loss_k = 1.1\n", "unknown field `entrance_loss_k`"),
        ("name = \"x\"\n[fluid]\nmodel = \"newtonian\"\nviscosity_pa_s = 0.01\ndensity_kg_m3 = 1000.0\n[rig]\ninlet_loss_k = -0.1\n", "[rig] inlet_loss_k must be finite and >= 0"),
        ("name = \"x\"\n[fluid]\nmodel = \"power_law\"\nconsistency_k_pa_sn = 0.3\nflow_behaviour_n = 0.6\ndensity_kg_m3 = 1000.0\n[fluid.thixotropy]\nbuildup_time_s = 60.0\nbreakdown_coefficient = 0.5\ndelta_yield_stress_pa = 5.0\n", "[fluid.thixotropy] needs model = \"herschel_bulkley\""),
        ("base = \"mud-thixotropic\"\nname = \"x\"\n[fluid.thixotropy]\nbuildup_time_s = 0.0\n", "[fluid.thixotropy] buildup_time_s must be > 0"),
        ("base = \"mud-thixotropic\"\nname = \"x\"\n[fluid.thixotropy]\nbuild_up_s = 3.0\n", "unknown field `build_up_s`"),
    ];
    for (text, needle) in bad {
        let e = Scene::from_toml("t", text).unwrap_err().to_string();
        assert!(e.contains(needle), "{e:?} should mention {needle:?}");
    }
    let e = Scene::load("no-such-scene").unwrap_err().to_string();
    assert!(e.contains("water, oil"), "{e}");
    for (name, _) in rheo_device_sim::scene::BUILTIN {
        Scene::load(name).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    // A scene on a base: the base's tables with its own laid over them.
    let s = Scene::from_toml(
        "t",
        "base = \"oil\"\nname = \"x\"\n[fluid]\nviscosity_pa_s = 0.05\n",
    )
    .unwrap();
    let oil = Scene::load("oil").unwrap();
    assert_eq!(s.name, "x");
    assert_eq!(s.fluid.density_kg_m3, oil.fluid.density_kg_m3);
    assert_ne!(
        format!("{:?}", s.fluid.rheology),
        format!("{:?}", oil.fluid.rheology)
    );
    assert_eq!(s.instruments, oil.instruments);
}

#[test]
fn without_commands_the_actuator_nodes_fall_back_to_safe() {
    let mut scene = quiet_oil();
    scene.rig.command_watchdog_s = 3.0;
    let mut p = Plant::new(&scene, &[slot0()]);
    valve(&mut p, Component::ValveEv6, true);
    valve(&mut p, Component::ValveEv10, true);
    valve(&mut p, Component::DeflationValve16, false);
    run(&mut p, 2.5);
    let s = p.snapshot(slot0()).unwrap();
    assert!(!s.fail_safe);
    assert_eq!(s.valve_opening[0], (Component::ValveEv6, 1.0));
    run(&mut p, 4.5);
    let s = p.snapshot(slot0()).unwrap();
    assert!(s.fail_safe, "no command for 4.5 s");
    for (c, opening) in s.valve_opening {
        let want = if c == Component::DeflationValve16 {
            1.0
        } else {
            0.0
        };
        assert_eq!(opening, want, "{c}");
    }
    // A command brings the node back under the station's control.
    valve(&mut p, Component::ValveEv6, true);
    run(&mut p, 4.6);
    assert!(!p.snapshot(slot0()).unwrap().fail_safe);
}

/// The wire never throws away what a transmitter resolves: each measured
/// reading's count on the bus is no coarser than its default transmitter's
/// resolution. (The flow count was 10⁻⁸ m³/s against the
/// meter's 10⁻⁹; the helical channel's 0.2 mL/s points were then 20 counts,
/// too few for the meter's noise to dither, and the fitted yield stress
/// carried their quantisation bias.)
#[test]
fn the_wire_count_is_finer_than_every_transmitter_resolution() {
    use protocol::ComponentKind;
    use rheo_device_sim::scene::InstrumentParams;
    for c in Component::ALL {
        let measured = matches!(
            c.kind(),
            ComponentKind::PressureGauge
                | ComponentKind::FlowMeter
                | ComponentKind::GasMeter
                | ComponentKind::LevelTransmitter
                | ComponentKind::StrainGauge
                | ComponentKind::TemperatureTransmitter
        );
        let resolution = InstrumentParams::default_for(c).resolution;
        if !measured || resolution == 0.0 {
            continue;
        }
        let count = protocol::signal::tpdo_layout(c.kind()).signals[0].factor;
        assert!(
            count <= resolution * (1.0 + 1e-12),
            "{c:?}: wire count {count:e} against the transmitter's {resolution:e}"
        );
    }
}

/// Issue 14: a Marsh station given a helical scene (`rheod demo --scene
/// helical-mud`) commands components the helical rig lacks; the plant
/// ignores them, as a bus with no such node does, and goes on.
#[test]
fn a_command_to_a_component_the_rig_lacks_is_ignored() {
    let mut p = Plant::new(&Scene::load("helical-mud").unwrap(), &[slot0()]);
    run(&mut p, 1.0);
    valve(&mut p, Component::ValveEv6, true);
    send(
        &mut p,
        Component::ControlValve7,
        Command::ControlValveSetpoint { pressure_pa: 2e4 },
    );
    assert!(
        !run(&mut p, 2.0).is_empty(),
        "the helical rig goes on reporting"
    );
    // And a helical command to a Marsh rig.
    let mut p = Plant::new(&quiet_oil(), &[slot0()]);
    run(&mut p, 1.0);
    send(
        &mut p,
        Component::HelicalValve8,
        Command::ThrottleSetpoint { opening_pct: 50.0 },
    );
    assert!(!run(&mut p, 2.0).is_empty());
}

/// The thixotropic mud, quiet and without the watchdog.
fn quiet_thixotropic() -> Scene {
    let mut s = Scene::load("mud-thixotropic").unwrap();
    s.rig.command_watchdog_s = 0.0;
    for p in s.instruments.values_mut() {
        p.noise_std = 0.0;
        p.noise_rel = 0.0;
        p.offset = 0.0;
        p.gain_error = 0.0;
    }
    s
}

fn cv7(p: &mut Plant, pressure_pa: f64) {
    send(
        p,
        Component::ControlValve7,
        Command::ControlValveSetpoint { pressure_pa },
    );
}

/// Shear the tube's mud at a fill step, stop the flow, rest `rest_s`, then
/// ramp control valve 7 from zero at `ramp_pa_s`: the Δp at the first step
/// that flows, the rest behind it (from the step the flow stopped), and the
/// structure when the flow stopped.
fn gel_breakthrough(rest_s: f64, ramp_pa_s: f64) -> (f64, f64, f64) {
    let scene = quiet_thixotropic();
    let th = scene.fluid.thixotropy.unwrap();
    let mut p = Plant::new(&scene, &[slot0()]);
    valve(&mut p, Component::ValveEv6, true);
    valve(&mut p, Component::ValveEv10, true);
    cv7(&mut p, 30e3);
    run(&mut p, 8.0);
    let s = p.snapshot(slot0()).unwrap();
    let lambda = p.tube_structure(slot0()).unwrap();
    assert!(s.fill_flow_m3_s > 1e-6, "the fill step flows: {s:?}");
    // Under the fill's wall shear rate the structure is broken down, to
    // within 1e-3 of the gel truth's pre-shear state.
    assert!(
        (lambda - th.broken_down_structure()).abs() < 1e-3,
        "λ {lambda} while flowing"
    );
    // Stop the flow: close valves 6 and 10, note when the flow is zero.
    valve(&mut p, Component::ValveEv6, false);
    valve(&mut p, Component::ValveEv10, false);
    cv7(&mut p, 0.0);
    let mut t = 8.0;
    let (t_stop, lambda_stop) = loop {
        t += 0.02;
        run(&mut p, t);
        if p.snapshot(slot0()).unwrap().fill_flow_m3_s == 0.0 {
            break (t, p.tube_structure(slot0()).unwrap());
        }
        assert!(t < 20.0, "the flow never stopped");
    };
    // At rest the structure builds by the law, 1 − (1 − λ0) e^(−t/t_b).
    run(&mut p, t_stop + rest_s);
    let built = p.tube_structure(slot0()).unwrap();
    let want = th.evolve(lambda_stop, 0.0, rest_s);
    assert!((built - want).abs() < 1e-9, "λ {built} vs the law's {want}");
    // Reopen with CV7 at zero (no drive), then ramp.
    valve(&mut p, Component::ValveEv6, true);
    valve(&mut p, Component::ValveEv10, true);
    t = t_stop + rest_s + 1.5;
    run(&mut p, t);
    assert_eq!(p.snapshot(slot0()).unwrap().fill_flow_m3_s, 0.0);
    let t0 = t;
    loop {
        t += 0.02;
        cv7(&mut p, ramp_pa_s * (t - t0));
        run(&mut p, t);
        let s = p.snapshot(slot0()).unwrap();
        if s.fill_flow_m3_s > 0.0 {
            return (s.p8_pa - s.tank_pressure_pa, t - t_stop, lambda_stop);
        }
        assert!(t - t0 < 200.0, "no breakthrough: {s:?}");
    }
}

#[test]
fn a_thixotropic_mud_breaks_through_at_its_gel_strength() {
    let scene = quiet_thixotropic();
    let mud = scene.fluid;
    let (d, l) = (scene.rig.tube_diameter_m, scene.rig.tube_length_m);
    let g10s = mud.gel_strength_pa(10.0).unwrap();
    let g10m = mud.gel_strength_pa(600.0).unwrap();
    eprintln!(
        "gel truth: 10 s {g10s:.2} Pa ({:.1} lbf/100 ft²), 10 min {g10m:.2} Pa ({:.1} lbf/100 ft²)",
        g10s / 0.4788,
        g10m / 0.4788
    );
    assert!((3.0..5.0).contains(&g10s) && (8.0..15.0).contains(&g10m));
    let ramp_pa_s = 1000.0;
    // One physics step of the ramp, as a wall stress: the resolution.
    let resolution_pa = ramp_pa_s * 0.02 * d / (4.0 * l);
    let mut onsets = Vec::new();
    for rest_s in [10.0, 600.0] {
        let (dp, rest_at_onset_s, lambda_stop) = gel_breakthrough(rest_s, ramp_pa_s);
        let tau = dp * d / (4.0 * l);
        let truth = mud.gel_strength_pa(rest_at_onset_s).unwrap();
        eprintln!(
            "rest {rest_s} s (+{:.2} s of ramp): breakthrough Δp {dp:.0} Pa, τ {tau:.3} Pa, \
             gel truth {truth:.3} Pa, λ at the stop {lambda_stop:.2e}",
            rest_at_onset_s - rest_s
        );
        let th = mud.thixotropy.unwrap();
        // Against the structure the tube really had: the yield stress of
        // λ(rest) grown from λ at the stop, within one step of the ramp.
        let exact = mud
            .at_structure(th.evolve(lambda_stop, 0.0, rest_at_onset_s))
            .gel_strength_pa(0.0)
            .unwrap();
        assert!(
            tau >= exact && tau <= exact + resolution_pa,
            "breakthrough τ {tau} vs the tube's static yield stress {exact} (+ {resolution_pa})"
        );
        // Against the gel truth (rest from the API pre-shear state): the
        // closing valves leave the structure a little less broken down,
        // worth (λ_stop − λ0) Δτy at most.
        assert!(lambda_stop < 5e-3, "λ {lambda_stop} at the stop");
        let slack_pa = (lambda_stop - th.broken_down_structure()) * th.delta_yield_stress_pa;
        assert!(
            tau >= truth && tau <= truth + resolution_pa + slack_pa,
            "breakthrough τ {tau} vs gel truth {truth} (+ {resolution_pa} + {slack_pa})"
        );
        onsets.push(tau);
    }
    assert!(onsets[1] > 2.0 * onsets[0], "{onsets:?}");
}

/// A plant stepped late (its process not scheduled for 1.5 s) sends each
/// node's present state once, not a burst of its past: after the stall EV6
/// reports open once (it arrived during the stall), every measuring node
/// sends one frame with its sequence number one past its last, and the
/// physics ran through the stall (the same level as a plant stepped on time).
#[test]
fn a_late_plant_sends_each_node_once_with_its_present_state() {
    let scene = quiet_oil();
    let (mut late, mut on_time) = (
        Plant::new(&scene, &[slot0()]),
        Plant::new(&scene, &[slot0()]),
    );
    let seq_of = |frames: &[CanFrame]| {
        let mut last = std::collections::BTreeMap::new();
        for f in frames {
            if let Ok(Message::Measurement { node, seq, .. }) = Message::try_from(f) {
                last.insert(node.id(), seq);
            }
        }
        last
    };
    let last_seq = seq_of(&run(&mut late, 1.0));
    run(&mut on_time, 1.0);
    for p in [&mut late, &mut on_time] {
        valve(p, Component::ValveEv6, true);
        valve(p, Component::ValveEv10, true);
    }
    let before = run(&mut late, 1.0);
    assert!(before.is_empty());
    run(&mut on_time, 2.5);
    late.handle_timeout(Duration::from_millis(2500));
    let mut burst = Vec::new();
    while let Some(f) = late.poll_transmit() {
        burst.push(f);
    }
    let msgs: Vec<Message> = burst
        .iter()
        .filter_map(|f| Message::try_from(f).ok())
        .collect();
    let ev6: Vec<ValvePosition> = msgs
        .iter()
        .filter_map(|m| match m {
            Message::Measurement {
                node,
                reading: Reading::ValvePosition(position),
                ..
            } if node.component == Component::ValveEv6 => Some(*position),
            _ => None,
        })
        .collect();
    assert_eq!(ev6, vec![ValvePosition::Open], "EV6 once, arrived");
    let mut ids: Vec<_> = burst.iter().map(|f| f.id()).collect();
    let n = ids.len();
    ids.sort();
    ids.dedup();
    assert_eq!(ids.len(), n, "each frame id once after the stall");
    for (node, seq) in seq_of(&burst) {
        assert_eq!(
            Some(seq),
            last_seq.get(&node).map(|s| s.wrapping_add(1)),
            "node {node}: no sequence gap for frames never sent"
        );
    }
    let level = |p: &Plant| p.snapshot(slot0()).unwrap().level_m;
    assert_eq!(
        level(&late),
        level(&on_time),
        "the physics ran through the stall"
    );
}
