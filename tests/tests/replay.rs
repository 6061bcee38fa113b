//! Replay: the bus traffic of one simulated cycle, recorded as a candump log
//! in `tests/data/`, fed back into a fresh station core. The core must send
//! the same commands at the same times and make the same measurement.
//!
//! `BLESS=1 cargo test --test replay` re-records the log and the expected
//! record (after a deliberate change to the core or the sim).

use protocol::candump::{format_log, parse_log};
use protocol::{CanFrame, CanId, FUNCTION_RPDO1};
use rheo_core::harness::station_config_for;
use rheo_core::harness::{Harness, LOG_EPOCH};
use rheo_core::record::CycleRecord;
use rheo_core::{OperatorCommand, Output, Station};
use rheod::config::RunConfigExt as _;
use std::path::PathBuf;
use std::time::Duration;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("data")
        .join(name)
}

/// Frames the station sends: NMT (0x000) and RPDO1 (0x200 + node).
fn from_station(f: &CanFrame) -> bool {
    match f.id() {
        CanId::Standard(id) => id == 0 || (id & 0x780) == FUNCTION_RPDO1,
        CanId::Extended(_) => false,
    }
}

fn record_cycle() -> (String, String) {
    let scene = device_sim::Scene::load("oil").unwrap();
    let mut h = Harness::new(&scene, vec![station_config_for(&scene, 0)]).unwrap();
    h.record_bus();
    h.command(OperatorCommand::Start);
    while h.records().is_empty() {
        h.step();
    }
    // Record through the return and vent, up to the next fill.
    let fills = |h: &Harness| {
        h.events().iter().filter(|e| matches!(e, rheo_core::harness::Event::Phase(p) if p.to == rheo_core::record::PhaseName::Fill)).count()
    };
    while fills(&h) < 2 {
        h.step();
    }
    let record = serde_json::to_string_pretty(h.records()[0]).unwrap();
    (format_log(&h.take_log()), record)
}

/// Feed the plant's frames of a recording (times from the station's clock
/// zero) into a fresh station, firing its own deadlines between them exactly
/// as the harness does. Returns what it sent, with times, and its records.
fn replay(
    cfg: rheo_core::StationConfig,
    frames: &[(Duration, CanFrame)],
    shut_down: bool,
) -> (Vec<(Duration, CanFrame)>, Vec<CycleRecord>) {
    let mut station = Station::new(cfg, Duration::ZERO).unwrap();
    station.handle_command(Duration::ZERO, OperatorCommand::Start);
    let mut sent: Vec<(Duration, CanFrame)> = Vec::new();
    let mut records = Vec::new();
    let mut drain = |st: &mut Station, t: Duration, sent: &mut Vec<(Duration, CanFrame)>| {
        while let Some(o) = st.poll_output() {
            match o {
                Output::Transmit(f) => sent.push((t, f)),
                Output::Record(r) => records.push(*r),
                _ => {}
            }
        }
    };
    drain(&mut station, Duration::ZERO, &mut sent);
    let mut last = Duration::ZERO;
    let mut i = 0;
    while i < frames.len() {
        let t = frames[i].0;
        while let Some(d) = station.poll_timeout().filter(|&d| d > last && d < t) {
            station.handle_timeout(d);
            drain(&mut station, d, &mut sent);
            last = d;
        }
        while i < frames.len() && frames[i].0 == t {
            if !from_station(&frames[i].1) {
                station.handle_frame(t, &frames[i].1).unwrap();
                drain(&mut station, t, &mut sent);
            }
            i += 1;
        }
        station.handle_timeout(t);
        drain(&mut station, t, &mut sent);
        last = t;
    }
    if shut_down {
        // The end of the recording, as a replay's shutdown: a record still
        // waiting for its next rest goes out (flagged density_unconfirmed).
        station.handle_command(last, OperatorCommand::Abort);
        drain(&mut station, last, &mut sent);
    }
    (sent, records)
}

#[test]
fn replayed_log_gives_the_same_commands_and_measurement() {
    let (log_path, rec_path) = (data("oil-cycle.log"), data("oil-cycle.record.json"));
    if std::env::var_os("BLESS").is_some() || !log_path.exists() {
        let (log, record) = record_cycle();
        std::fs::create_dir_all(log_path.parent().unwrap()).unwrap();
        std::fs::write(&log_path, log).unwrap();
        std::fs::write(&rec_path, record + "\n").unwrap();
    }
    let log = parse_log(&std::fs::read_to_string(&log_path).unwrap()).unwrap();
    let expected_record = std::fs::read_to_string(&rec_path).unwrap();
    assert!(log.len() > 10_000, "a whole cycle: {} frames", log.len());

    let scene = device_sim::Scene::load("oil").unwrap();
    let frames: Vec<(Duration, CanFrame)> = log
        .iter()
        .map(|r| (r.timestamp - LOG_EPOCH, r.frame))
        .collect();
    let (sent, records) = replay(station_config_for(&scene, 0), &frames, false);
    let recorded: Vec<(Duration, CanFrame)> = log
        .iter()
        .filter(|r| from_station(&r.frame))
        .map(|r| (r.timestamp - LOG_EPOCH, r.frame))
        .collect();
    let end = recorded.last().unwrap().0;
    let replayed: Vec<_> = sent.into_iter().filter(|(t, _)| *t <= end).collect();
    assert!(
        recorded.len() > 100,
        "commands and refreshes: {}",
        recorded.len()
    );
    assert_eq!(replayed.len(), recorded.len(), "number of commands");
    for (k, (a, b)) in replayed.iter().zip(&recorded).enumerate() {
        assert_eq!(a, b, "command {k} differs");
    }
    assert_eq!(records.len(), 1);
    assert_eq!(
        serde_json::to_string_pretty(&records[0]).unwrap() + "\n",
        expected_record
    );
}

#[test]
fn a_recording_is_reproducible() {
    // Same scene and seed: the same bytes on the bus.
    let (a, ra) = record_cycle();
    let (b, rb) = record_cycle();
    assert_eq!(a, b);
    assert_eq!(ra, rb);
}

/// What `canplayer` does to a recording: every frame leaves up to 3 ms late
/// (its sleeps and the scheduler), in order. A station replaying it must make
/// the original's measurement, within the original's own uncertainty and with
/// the same steps, even when a step's close sat right on a sample's edge.
#[test]
fn a_replay_with_canplayer_jitter_measures_the_same() {
    let p = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/rheod-sim.toml");
    let cfg = rheod::run::RunConfig::load(std::path::Path::new(p)).unwrap();
    let scene = device_sim::Scene::load("quick-oil").unwrap();
    let mut h = Harness::new(&scene, vec![cfg.marsh[0].clone()]).unwrap();
    h.record_bus();
    h.command(OperatorCommand::Start);
    // Up to the end of the weigh, where the measurement is made (a replay
    // that lags the original by a sample would see the recorded plant
    // pressurise under it after that).
    let weighed = |h: &Harness| {
        h.events().iter().any(
            |e| matches!(e, rheo_core::harness::Event::Phase(p) if p.from == rheo_core::record::PhaseName::Weigh),
        )
    };
    while !weighed(&h) {
        h.step();
        assert!(h.now() < Duration::from_secs(120), "{:?}", h.faults());
    }
    // The weigh ends on a span of sample times, so a replay whose frames
    // are late by up to 3 ms can need one sample more than the original
    // (with the log cut at the original's weigh end, 5–6 of 96 jitter draws
    // gave no record; issue 15's extra node moved this test's 24 onto one).
    // So the sensors go on for 0.5 s, as in the vcan replay; the actuators'
    // feedback stops at the weigh end, since from there it answers the
    // original's next command, which a replay still weighing would take for
    // a disobedient valve.
    let weigh_end = h.now();
    while h.now() < weigh_end + Duration::from_millis(500) {
        h.step();
    }
    let is_actuator_feedback = |f: &CanFrame| {
        matches!(
            protocol::Message::decode(f),
            Ok(protocol::Message::Measurement {
                reading: protocol::Reading::ValvePosition(_)
                    | protocol::Reading::Compressor { .. }
                    | protocol::Reading::ControlValve { .. },
                ..
            })
        )
    };
    let frames: Vec<(Duration, CanFrame)> = h
        .take_log()
        .iter()
        .map(|r| (r.timestamp - LOG_EPOCH, r.frame))
        .filter(|(t, f)| *t <= weigh_end || !is_actuator_feedback(f))
        .collect();
    // The original's record, once its next rest confirms the zero.
    while h.records().is_empty() {
        h.step();
        assert!(h.now() < Duration::from_secs(240), "{:?}", h.faults());
    }
    let original = h.records()[0].clone();
    let mu = original.viscosity_pa_s.unwrap();
    let sigma = original.viscosity_std_pa_s.unwrap();
    let mut worst = 0.0f64;
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    for seed in 0..24 {
        let mut prev = Duration::ZERO;
        let jittered: Vec<(Duration, CanFrame)> = frames
            .iter()
            .map(|&(t, f)| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let late_us = (state >> 33) % 3000;
                let t = (t + Duration::from_micros(late_us)).max(prev);
                prev = t;
                (t, f)
            })
            .collect();
        let (_, records) = replay(cfg.marsh[0].clone(), &jittered, true);
        assert!(!records.is_empty(), "seed {seed}: no record");
        let r = &records[0];
        assert_eq!(r.steps.len(), original.steps.len(), "seed {seed}: steps");
        let d = (r.viscosity_pa_s.unwrap() - mu).abs() / sigma;
        worst = worst.max(d);
        assert!(
            d <= 1.0,
            "seed {seed}: viscosity {} against {mu} (σ {sigma}): {d:.2} σ",
            r.viscosity_pa_s.unwrap()
        );
        for (a, b) in r.steps.iter().zip(&original.steps) {
            assert!(
                (a.dp_pa - b.dp_pa).abs() <= b.dp_sem_pa.max(a.dp_sem_pa) * 3.0,
                "seed {seed}: step at {} Pa: Δp {} against {}",
                b.setpoint_pa,
                a.dp_pa,
                b.dp_pa
            );
        }
    }
    println!("jittered replays: worst viscosity {worst:.2} σ from the original");
}
