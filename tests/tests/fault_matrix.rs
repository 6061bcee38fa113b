//! The fault matrix (issue 6, docs/faults.md): every built-in `fault-…`
//! scene run end to end, as `rheod demo --scene fault-… --speed 0` runs it.
//!
//! For each scene the station must react as stated: the fault recorded with
//! its cause (or, where the right answer is a flagged record rather than a
//! trip, that flag), the safe-state commands out within the stated time of
//! the fault showing at the sensors (`safe_state_after_ms`), the rig really
//! safe a few seconds later (valves, compressor: checked on the simulated
//! plant), and — once the scene's fault has ended and the operator starts
//! again — a clean cycle with the right viscosity.
//!
//! `docs/faults.md` holds the table of what was measured; the last test
//! checks that it is the table these runs give (`RHEO_BLESS=1` rewrites it).

use device_sim::Scene;
use protocol::Component;
use rheo_integration_tests::{assert_safe, run_to_fault, started};
use rheod::demo::{self, DemoOptions};
use serde_json::Value;
use std::time::Duration;

/// What a scene must do.
#[derive(Debug, Clone, Copy)]
enum Reaction {
    /// A trip with this cause (the `interlock` tag) within `within_ms` of
    /// the fault's onset; `stuck`: a valve that cannot go safe.
    Trip {
        cause: &'static str,
        component: Option<&'static str>,
        within_ms: f64,
        stuck: Option<Component>,
    },
    /// No trip: the cycle in the fault's time carries this flag and no
    /// viscosity.
    Flag(&'static str),
    /// No trip: the first flagged cycle carries this flag and no density,
    /// with its viscosity within `mu_tol` (relative) of the truth: the
    /// instruments at fault are not the flow curve's (1 %), or, for gas,
    /// the bubbles change the mud (10 %). The fault may last into a later
    /// rest, so the scene runs four cycles.
    FlagNoDensity(&'static str, f64),
    /// Nothing to react to: no trip, every cycle's viscosity as without the
    /// fault (bus faults the station must see through), and at most
    /// `max_lost` frames per cycle counted lost (a frame still held back
    /// when the record is made is lost to it), with no other flag.
    Tolerated { max_lost: u64 },
}

struct Case {
    scene: &'static str,
    what: &'static str,
    reaction: Reaction,
}

const fn trip(
    cause: &'static str,
    component: Option<&'static str>,
    within_ms: f64,
    stuck: Option<Component>,
) -> Reaction {
    Reaction::Trip {
        cause,
        component,
        within_ms,
        stuck,
    }
}

/// The travel allowance of the valves (2.5 s), a valve's report period
/// (200 ms: the trip waits for a report from after the allowance, so that a
/// report held back by its node or the bus is not taken for the valve's
/// state) and a step.
const TRAVEL_MS: f64 = 2800.0;

const CASES: &[Case] = &[
    Case {
        scene: "fault-ev6-stuck-open",
        what: "EV6 stuck open",
        reaction: trip(
            "actuator_mismatch",
            Some("EV6"),
            TRAVEL_MS,
            Some(Component::ValveEv6),
        ),
    },
    Case {
        scene: "fault-ev6-stuck-closed",
        what: "EV6 stuck closed",
        reaction: trip(
            "actuator_mismatch",
            Some("EV6"),
            TRAVEL_MS,
            Some(Component::ValveEv6),
        ),
    },
    Case {
        scene: "fault-ev10-stuck-open",
        what: "EV10 stuck open",
        reaction: trip(
            "actuator_mismatch",
            Some("EV10"),
            TRAVEL_MS,
            Some(Component::ValveEv10),
        ),
    },
    Case {
        scene: "fault-ev10-stuck-closed",
        what: "EV10 stuck closed",
        reaction: trip(
            "actuator_mismatch",
            Some("EV10"),
            TRAVEL_MS,
            Some(Component::ValveEv10),
        ),
    },
    Case {
        scene: "fault-ev21-stuck-open",
        what: "EV21 stuck open (the line pushes mud into the tank)",
        reaction: trip(
            "overfill_level",
            None,
            TRAVEL_MS,
            Some(Component::ValveEv21),
        ),
    },
    Case {
        scene: "fault-ev21-stuck-closed",
        what: "EV21 stuck closed",
        reaction: trip(
            "actuator_mismatch",
            Some("EV21"),
            TRAVEL_MS,
            Some(Component::ValveEv21),
        ),
    },
    Case {
        scene: "fault-dv16-stuck-open",
        what: "DV16 stuck open",
        reaction: trip(
            "actuator_mismatch",
            Some("DV16"),
            TRAVEL_MS,
            Some(Component::DeflationValve16),
        ),
    },
    Case {
        scene: "fault-dv16-stuck-closed",
        what: "DV16 stuck closed",
        reaction: trip(
            "actuator_mismatch",
            Some("DV16"),
            TRAVEL_MS,
            Some(Component::DeflationValve16),
        ),
    },
    Case {
        scene: "fault-ev10-feedback-lost",
        what: "EV10's feedback (its node) lost mid-fill",
        reaction: trip("instrument_silent", Some("EV10"), 1100.0, None),
    },
    Case {
        scene: "fault-ls17-dead",
        what: "LS17 dead (reads dry)",
        reaction: trip("overfill_level", None, 30_000.0, None),
    },
    Case {
        scene: "fault-ls17-lt14-dead",
        what: "LS17 dead and LT14 frozen",
        reaction: trip("overfill_volume", None, 45_000.0, None),
    },
    Case {
        scene: "fault-ls17-stuck-wet",
        what: "LS17 stuck wet (the tank looks full)",
        reaction: trip("full_after_drain", None, 30_000.0, None),
    },
    Case {
        scene: "fault-ls18-dead",
        what: "LS18 dead (reads wet) during the return",
        reaction: trip("return_below_low_low", None, 3_000.0, None),
    },
    Case {
        scene: "fault-pg20-stuck-low",
        what: "PG20 stuck low while the compressor runs",
        reaction: trip("line_overpressure", None, 20_000.0, None),
    },
    Case {
        scene: "fault-compressor-not-starting",
        what: "compressor CP12 delivers nothing",
        reaction: trip("phase_timeout", None, 61_000.0, None),
    },
    Case {
        scene: "fault-line-lost-mid-fill",
        what: "main line pressure lost mid-fill",
        reaction: Reaction::Flag("no_flow_curve"),
    },
    Case {
        scene: "fault-fm9-frames-stop",
        what: "FM9's frames stop mid-fill",
        reaction: trip("instrument_silent", Some("FM9"), 1100.0, None),
    },
    Case {
        scene: "fault-sg19-heartbeat-stops",
        what: "SG19's heartbeat stops mid-fill",
        reaction: trip("instrument_silent", Some("SG19"), 3600.0, None),
    },
    Case {
        scene: "fault-line-surge-in-return",
        what: "the line surges above the tank during the return",
        reaction: trip("return_against_line", None, 500.0, None),
    },
    Case {
        scene: "fault-tank-leak",
        what: "the tank leaks 5 mL/s from the start of the weigh",
        reaction: trip("tank_leak", None, 6_000.0, None),
    },
    Case {
        scene: "fault-lt14-drift",
        what: "LT14's zero drifts up 0.05 mm/s",
        reaction: Reaction::FlagNoDensity("volume_mismatch", 0.01),
    },
    Case {
        scene: "fault-lt14-frozen",
        what: "LT14 frozen from the fill (LS17 works)",
        reaction: Reaction::FlagNoDensity("volume_mismatch", 0.01),
    },
    Case {
        scene: "fault-sg19-drift",
        what: "SG19's zero drifts up 0.2 g/s",
        reaction: Reaction::FlagNoDensity("tare_moved", 0.01),
    },
    Case {
        scene: "fault-sg19-saturated",
        what: "SG19 pinned at the top of its range, no fault bit",
        reaction: Reaction::FlagNoDensity("density_implausible", 0.01),
    },
    Case {
        scene: "fault-gas-slug",
        what: "a gas slug (8 % for 30 s) past the separator in the fill",
        reaction: Reaction::FlagNoDensity("volume_mismatch", 0.10),
    },
    Case {
        scene: "fault-bus-off",
        what: "the station's CAN controller bus-off for 10 s mid-fill",
        reaction: trip("bus_lost", None, 100.0, None),
    },
    Case {
        scene: "fault-frames-duplicated",
        what: "30 % of frames arrive twice",
        reaction: Reaction::Tolerated { max_lost: 0 },
    },
    Case {
        scene: "fault-frames-reordered",
        what: "10 % of frames overtaken by newer ones",
        reaction: Reaction::Tolerated { max_lost: 3 },
    },
    Case {
        scene: "fault-garbage-burst",
        what: "60 s of 4000 undecodable frames/s",
        reaction: Reaction::Tolerated { max_lost: 0 },
    },
];

/// What one scene did, for the assertions and the docs table.
struct Outcome {
    first_fault: Option<Value>,
    flagged: Option<Value>,
    recovered: Value,
    cycles: Vec<Value>,
    true_viscosity_pa_s: f64,
}

fn run(case: &Case) -> Outcome {
    let mut out = Vec::new();
    let cycles = match case.reaction {
        Reaction::Trip { .. } => 2,
        Reaction::Flag(_) | Reaction::Tolerated { .. } => 2,
        Reaction::FlagNoDensity(..) => 4,
    };
    demo::run(
        &DemoOptions {
            scene: case.scene.into(),
            cycles,
            speed: 0.0,
            seed: None,
            stations: 1,
            stagger_s: 0.0,
            period_s: None,
        },
        &mut out,
    )
    .unwrap_or_else(|e| panic!("{}: the demo did not recover: {e}", case.scene));
    let lines: Vec<Value> = String::from_utf8(out)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let first_fault = lines.iter().find(|v| v["event"] == "fault").cloned();
    let cycles: Vec<&Value> = lines.iter().filter(|v| v["record"] == "cycle").collect();
    let flagged = cycles
        .iter()
        .find(|c| c["flags"].as_array().is_some_and(|f| !f.is_empty()))
        .map(|c| (*c).clone());
    // The cycle that must be clean: the last one, or for a flagged fault the
    // one after the last cycle that carries the flag (the fault has cleared).
    let recovered = match case.reaction {
        Reaction::FlagNoDensity(flag, _) => cycles
            .iter()
            .rposition(|c| {
                c["flags"]
                    .as_array()
                    .is_some_and(|f| f.contains(&Value::from(flag)))
            })
            .and_then(|i| cycles.get(i + 1))
            .unwrap_or_else(|| panic!("{}: no cycle after the flagged ones", case.scene)),
        _ => cycles.last().expect("a cycle"),
    };
    let recovered = (*recovered).clone();
    let true_viscosity_pa_s = recovered["truth"]["viscosity_pa_s"].as_f64().unwrap();
    Outcome {
        first_fault,
        flagged,
        recovered,
        cycles: cycles.into_iter().cloned().collect(),
        true_viscosity_pa_s,
    }
}

/// No trip, and the first flagged cycle carries `flag`: that cycle.
fn flagged_without_trip<'a>(case: &Case, o: &'a Outcome, flag: &str) -> &'a Value {
    assert!(
        o.first_fault.is_none(),
        "{}: no trip expected: {:?}",
        case.scene,
        o.first_fault
    );
    let c = o
        .flagged
        .as_ref()
        .unwrap_or_else(|| panic!("{}: no flagged cycle", case.scene));
    assert!(
        c["flags"].as_array().unwrap().contains(&Value::from(flag)),
        "{}: {c}",
        case.scene
    );
    c
}

fn check(case: &Case) -> Outcome {
    let o = run(case);
    match case.reaction {
        Reaction::Trip {
            cause,
            component,
            within_ms,
            stuck,
        } => {
            let f = o
                .first_fault
                .as_ref()
                .unwrap_or_else(|| panic!("{}: no fault", case.scene));
            assert_eq!(f["cause"], cause, "{}: {f}", case.scene);
            assert_eq!(f["station"], "marsh-1");
            if let Some(c) = component {
                assert_eq!(f["component"], c, "{}: {f}", case.scene);
            }
            let ms = f["safe_state_after_ms"]
                .as_f64()
                .unwrap_or_else(|| panic!("{}: no reaction time: {f}", case.scene));
            assert!(
                ms <= within_ms,
                "{}: safe state {ms:.0} ms after the fault showed, allowed {within_ms:.0}",
                case.scene
            );
            // The rig itself, a few seconds after the trip: every valve that
            // can move is where the safe state wants it, the compressor off.
            let scene = Scene::load(case.scene).unwrap();
            let mut h = started(&scene);
            let trip = run_to_fault(&mut h, 900);
            assert_eq!(
                serde_json::to_value(&trip.interlock).unwrap()["interlock"],
                cause
            );
            let t = h.now() + Duration::from_secs(3);
            h.run_until(t);
            assert_safe(&h, stuck);
        }
        Reaction::Flag(flag) => {
            let c = flagged_without_trip(case, &o, flag);
            assert!(c["viscosity_pa_s"].is_null(), "no number from it: {c}");
        }
        Reaction::FlagNoDensity(flag, mu_tol) => {
            let c = flagged_without_trip(case, &o, flag);
            assert!(c["density_kg_m3"].is_null(), "no density from it: {c}");
            let mu = c["viscosity_pa_s"].as_f64().expect("a viscosity");
            assert!(
                (mu / o.true_viscosity_pa_s - 1.0).abs() < mu_tol,
                "{}: {mu}",
                case.scene
            );
        }
        Reaction::Tolerated { max_lost } => {
            assert!(
                o.first_fault.is_none(),
                "{}: no trip expected: {:?}",
                case.scene,
                o.first_fault
            );
            for c in &o.cycles {
                // A repeated or overtaken frame is not a gap in its node's
                // counter; only a frame still on its way can count.
                let lost = c["lost_frames"].as_u64().expect("lost_frames");
                assert!(lost <= max_lost, "{}: {lost} lost: {c}", case.scene);
                let allowed: &[&str] = if lost > 0 { &["frames_lost"] } else { &[] };
                assert_eq!(
                    c["flags"],
                    serde_json::json!(allowed),
                    "{}: {c}",
                    case.scene
                );
                let mu = c["viscosity_pa_s"].as_f64().expect("viscosity");
                assert!(
                    (mu / o.true_viscosity_pa_s - 1.0).abs() < 0.01,
                    "{} cycle {}: {mu} against {}",
                    case.scene,
                    c["cycle"],
                    o.true_viscosity_pa_s
                );
            }
        }
    }
    // Once the fault has ended: a clean cycle, the right viscosity.
    let r = &o.recovered;
    if !matches!(case.reaction, Reaction::Tolerated { .. }) {
        assert_eq!(r["flags"], serde_json::json!([]), "{}: {r}", case.scene);
    }
    let mu = r["viscosity_pa_s"].as_f64().expect("viscosity");
    assert!(
        (mu / o.true_viscosity_pa_s - 1.0).abs() < 0.01,
        "{}: {mu} against {}",
        case.scene,
        o.true_viscosity_pa_s
    );
    o
}

macro_rules! matrix {
    ($($test:ident => $scene:literal),* $(,)?) => {
        $(
            #[test]
            fn $test() {
                let case = CASES.iter().find(|c| c.scene == $scene).expect("a case");
                check(case);
            }
        )*
        /// Every built-in fault scene has a test above.
        #[test]
        fn every_fault_scene_is_in_the_matrix() {
            let tested = [$($scene),*];
            for (name, _) in device_sim::scene::BUILTIN {
                if name.starts_with("fault-") {
                    assert!(tested.contains(name), "{name} has no test");
                    assert!(CASES.iter().any(|c| c.scene == *name), "{name} has no case");
                }
            }
            assert_eq!(tested.len(), CASES.len());
        }
    };
}

matrix! {
    ev6_stuck_open => "fault-ev6-stuck-open",
    ev6_stuck_closed => "fault-ev6-stuck-closed",
    ev10_stuck_open => "fault-ev10-stuck-open",
    ev10_stuck_closed => "fault-ev10-stuck-closed",
    ev21_stuck_open => "fault-ev21-stuck-open",
    ev21_stuck_closed => "fault-ev21-stuck-closed",
    dv16_stuck_open => "fault-dv16-stuck-open",
    dv16_stuck_closed => "fault-dv16-stuck-closed",
    ev10_feedback_lost => "fault-ev10-feedback-lost",
    ls17_dead => "fault-ls17-dead",
    ls17_and_lt14_dead => "fault-ls17-lt14-dead",
    ls17_stuck_wet => "fault-ls17-stuck-wet",
    ls18_dead => "fault-ls18-dead",
    pg20_stuck_low => "fault-pg20-stuck-low",
    compressor_not_starting => "fault-compressor-not-starting",
    line_lost_mid_fill => "fault-line-lost-mid-fill",
    fm9_frames_stop => "fault-fm9-frames-stop",
    sg19_heartbeat_stops => "fault-sg19-heartbeat-stops",
    line_surge_in_return => "fault-line-surge-in-return",
    tank_leak => "fault-tank-leak",
    lt14_drift => "fault-lt14-drift",
    lt14_frozen => "fault-lt14-frozen",
    sg19_drift => "fault-sg19-drift",
    sg19_saturated => "fault-sg19-saturated",
    gas_slug => "fault-gas-slug",
    bus_off => "fault-bus-off",
    frames_duplicated => "fault-frames-duplicated",
    frames_reordered => "fault-frames-reordered",
    garbage_burst => "fault-garbage-burst",
}

/// The table in docs/faults.md, from these runs.
fn table() -> String {
    let mut t = String::from(
        "| scene | fault | reaction | phase | safe state after (ms, simulated) | next clean cycle |\n|---|---|---|---|---|---|\n",
    );
    for case in CASES {
        let o = run(case);
        let (reaction, phase, ms) = match (&o.first_fault, case.reaction) {
            (Some(f), _) => (
                format!(
                    "trip `{}`{}",
                    f["cause"].as_str().unwrap_or("?"),
                    f["component"]
                        .as_str()
                        .map(|c| format!(" ({c})"))
                        .unwrap_or_default()
                ),
                f["phase"].as_str().unwrap_or("?").to_string(),
                f["safe_state_after_ms"]
                    .as_f64()
                    .map_or("—".into(), |m| format!("{m:.0}")),
            ),
            (None, Reaction::Flag(flag)) => (
                format!("no trip; cycle flagged `{flag}`, no viscosity"),
                "fill".into(),
                "—".into(),
            ),
            (None, Reaction::FlagNoDensity(flag, _)) => (
                format!(
                    "no trip; cycle {} flagged `{flag}`, no density, viscosity kept",
                    o.flagged
                        .as_ref()
                        .map_or(Value::Null, |c| c["cycle"].clone())
                ),
                "weigh".into(),
                "—".into(),
            ),
            (None, Reaction::Tolerated { max_lost }) => (
                format!("none needed; every cycle right (≤ {max_lost} frames lost)"),
                "all".into(),
                "—".into(),
            ),
            (None, _) => ("none".into(), "—".into(), "—".into()),
        };
        let mu = o.recovered["viscosity_pa_s"].as_f64().unwrap_or(f64::NAN);
        t.push_str(&format!(
            "| `{}` | {} | {reaction} | {phase} | {ms} | cycle {}: {:+.2} % |\n",
            case.scene,
            case.what,
            o.recovered["cycle"],
            (mu / o.true_viscosity_pa_s - 1.0) * 100.0
        ));
    }
    t
}

#[test]
fn the_table_in_docs_is_what_the_runs_give() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/faults.md");
    let doc = std::fs::read_to_string(path).unwrap_or_default();
    let (begin, end) = ("<!-- fault-table -->\n", "<!-- /fault-table -->");
    let now = table();
    if std::env::var("RHEO_BLESS").is_ok_and(|v| v == "1") {
        let (head, rest) = doc.split_once(begin).expect("the table's begin marker");
        let (_, tail) = rest.split_once(end).expect("the table's end marker");
        std::fs::write(path, format!("{head}{begin}{now}{end}{tail}")).unwrap();
        return;
    }
    let inside = doc
        .split_once(begin)
        .and_then(|(_, r)| r.split_once(end))
        .map(|(t, _)| t)
        .expect("docs/faults.md has the table markers");
    assert_eq!(
        inside, now,
        "docs/faults.md is not what the runs give; RHEO_BLESS=1 cargo test --test fault_matrix rewrites it"
    );
}

/// Flags that take a record's density out of what it vouches for.
const DENSITY_FLAGS: &[&str] = &[
    "tare_moved",
    "volume_mismatch",
    "gas_suspected",
    "density_implausible",
    "no_density",
    "density_unconfirmed",
];

/// Issue 14: in every scene, a value its record does not flag is within 1 %
/// of its truth and within 4 of its stated standard uncertainties. (A
/// density flag spoils only the density; any other flag is the flow
/// curve's.)
#[test]
fn no_unflagged_value_is_off_its_truth() {
    let mut checked = 0;
    let mut bad = Vec::new();
    for case in CASES {
        let o = run(case);
        for c in &o.cycles {
            let flags: Vec<&str> = c["flags"]
                .as_array()
                .map(|f| f.iter().filter_map(Value::as_str).collect())
                .unwrap_or_default();
            let density_flagged = flags.iter().any(|f| DENSITY_FLAGS.contains(f));
            let curve_flagged = flags.iter().any(|f| !DENSITY_FLAGS.contains(f));
            let quantities = [
                (
                    "viscosity_pa_s",
                    "viscosity_std_pa_s",
                    "viscosity_pa_s",
                    curve_flagged,
                ),
                (
                    "density_kg_m3",
                    "density_std_kg_m3",
                    "density_kg_m3",
                    density_flagged,
                ),
            ];
            for (key, std_key, truth_key, flagged) in quantities {
                let (Some(v), Some(truth)) = (c[key].as_f64(), c["truth"][truth_key].as_f64())
                else {
                    continue;
                };
                if flagged {
                    continue;
                }
                checked += 1;
                let sigma = c[std_key].as_f64().unwrap_or(0.0);
                let err = (v - truth).abs();
                if err > 0.01 * truth.abs() || err > 4.0 * sigma {
                    bad.push(format!(
                        "{} cycle {}: {key} {v} against {truth} (σ {sigma}, {:+.2} %, {:.1} σ), flags {flags:?}",
                        case.scene,
                        c["cycle"],
                        100.0 * (v - truth) / truth,
                        err / sigma
                    ));
                }
            }
        }
    }
    assert!(checked > 2 * CASES.len(), "only {checked} values checked");
    assert!(
        bad.is_empty(),
        "unflagged values off their truth:\n{}",
        bad.join("\n")
    );
}
