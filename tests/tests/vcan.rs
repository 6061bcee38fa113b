//! End to end over a real SocketCAN interface: `rheod run`, `device-sim run`,
//! `candump`, `canplayer` and `ip`, as separate processes on `vcan0`.
//!
//! These need a kernel with vcan and the interface up (and root, for the
//! down/up test). CI boots a Debian kernel in qemu to get one
//! (`deploy/vm/run-vcan-tests.sh`); on a host with vcan they run directly:
//!
//! ```sh
//! sudo ip link add dev vcan0 type vcan && sudo ip link set vcan0 up
//! cargo test -p rheo-integration-tests --test vcan -- --test-threads=1 --nocapture
//! ```
//!
//! Every test prints whether it ran on a real interface. Without one it says
//! `SKIPPED` and passes, unless `RHEO_REQUIRE_VCAN=1` (set in the VM), where
//! a missing interface fails the test. Environment:
//! `RHEO_VCAN` (interface, default vcan0), `RHEO_BIN_DIR` (where `rheod` and
//! `device-sim` are; default next to this test binary), `RHEO_CONFIG` (default
//! `deploy/rheod-sim.toml`), `RHEO_ARTEFACTS` (recordings are kept there).

mod common;

use common::{bin, report, Proc};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime};

/// The vcan tests share one interface: one at a time.
static BUS: Mutex<()> = Mutex::new(());

fn iface() -> String {
    std::env::var("RHEO_VCAN").unwrap_or_else(|_| "vcan0".into())
}

/// `Some(interface)` when the tests can run; `None` (after saying so) when
/// they must be skipped. Panics when vcan is required and missing.
fn vcan_or_skip(test: &str) -> Option<String> {
    let ifname = iface();
    let up = transport::interface_is_up(&ifname);
    let required = std::env::var("RHEO_REQUIRE_VCAN").is_ok_and(|v| v == "1");
    match up {
        Some(true) => {
            let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease").unwrap_or_default();
            report(&format!(
                "vcan: {test}: RUNNING on real SocketCAN interface {ifname} (kernel {})",
                kernel.trim()
            ));
            Some(ifname)
        }
        _ if required => panic!(
            "vcan: {test}: RHEO_REQUIRE_VCAN=1 but {ifname} is {}",
            if up.is_some() { "down" } else { "missing" }
        ),
        _ => {
            report(&format!(
                "vcan: {test}: SKIPPED — no {ifname} on this host (CI runs it in a VM: deploy/vm/run-vcan-tests.sh)"
            ));
            None
        }
    }
}

fn config_text() -> String {
    let path = std::env::var("RHEO_CONFIG").unwrap_or_else(|_| {
        concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/rheod-sim.toml").into()
    });
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
}

fn artefacts() -> PathBuf {
    let dir = std::env::var("RHEO_ARTEFACTS")
        .map(PathBuf::from)
        .unwrap_or_else(|_| std::env::temp_dir().join("rheo-vcan-artefacts"));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A config file with the shipped stations, or only the Marsh one.
fn write_config(dir: &Path, name: &str, marsh_only: bool, ifname: &str) -> PathBuf {
    let mut text = config_text();
    if marsh_only {
        text = text.split("[[helical]]").next().unwrap().to_string();
    }
    // Each config gets its own store and no HTTP listener: the tests run
    // in parallel and would otherwise share a database and a port.
    let data_dir = dir.join(format!("{name}.data"));
    let text = text
        .replace(
            "interface = \"vcan0\"",
            &format!("interface = \"{ifname}\""),
        )
        .replace(
            "data_dir = \"/tmp/rheod-sim\"",
            &format!("data_dir = \"{}\"", data_dir.display()),
        )
        .replace("bind = \"127.0.0.1:8080\"", "bind = \"off\"");
    assert!(
        text.contains("bind = \"off\"") && !text.contains("/tmp/rheod-sim"),
        "deploy/rheod-sim.toml no longer has the data_dir/bind lines this test rewrites"
    );
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    path
}

fn device_sim(scene: &str, slot: u8, ifname: &str) -> Proc {
    let mut p = Proc::spawn(
        &format!("device-sim {scene}"),
        Command::new(bin("device-sim")).args([
            "run",
            "--scene",
            scene,
            "--interface",
            ifname,
            "--slot",
            &slot.to_string(),
        ]),
    );
    p.wait_for("ready", Duration::from_secs(300), |v| v["event"] == "ready");
    p
}

fn rheod(config: &Path) -> Proc {
    let mut p = Proc::spawn(
        "rheod",
        Command::new(bin("rheod"))
            .arg("run")
            .arg("--config")
            .arg(config),
    );
    p.wait_for("ready", Duration::from_secs(300), |v| v["event"] == "ready");
    p
}

fn is_record(kind: &'static str) -> impl Fn(&Value) -> bool {
    move |v| v["record"] == kind
}

/// Start candump -l in `dir`; returns it and the time it started.
fn candump(dir: &Path, ifname: &str) -> Proc {
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        if e.file_name().to_string_lossy().starts_with("candump-") {
            let _ = std::fs::remove_file(e.path());
        }
    }
    let p = Proc::spawn(
        "candump",
        Command::new("candump")
            .args(["-l", ifname])
            .current_dir(dir),
    );
    std::thread::sleep(Duration::from_millis(300));
    p
}

fn candump_file(dir: &Path) -> PathBuf {
    std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("candump-"))
        })
        .expect("candump -l wrote its log")
}

fn unix_s(t: SystemTime) -> f64 {
    t.duration_since(SystemTime::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
}

/// A Marsh cycle and a helical interval over vcan0, recorded by candump -l;
/// the recording parses with our log reader and is kept for the replay and
/// the cantools check. Then the canplayer replay of the plant's frames makes
/// a fresh rheod measure the same.
#[test]
fn full_cycle_and_interval_over_vcan_recorded_and_replayed() {
    let _bus = BUS.lock().unwrap_or_else(|p| p.into_inner());
    let Some(ifname) = vcan_or_skip("full_cycle_and_interval_over_vcan_recorded_and_replayed")
    else {
        return;
    };
    let dir = artefacts();
    let config = write_config(&dir, "rheod-sim.toml", false, &ifname);
    let mut dump = candump(&dir, &ifname);
    let mut marsh_rig = device_sim("quick-oil", 0, &ifname);
    let mut helical_rig = device_sim("quick-helical", 1, &ifname);
    let t0 = Instant::now();
    let mut daemon = rheod(&config);
    let ready = daemon
        .json()
        .into_iter()
        .find(|v| v["event"] == "ready")
        .unwrap();
    let epoch_unix_s = ready["epoch_unix_s"]
        .as_f64()
        .expect("epoch in the ready line");
    let ready_at = unix_s(SystemTime::now());
    let cycle = daemon.wait_for(
        "a Marsh cycle record",
        Duration::from_secs(240),
        is_record("cycle"),
    );
    println!("vcan: full Marsh cycle over {ifname} in {:.1} s: viscosity {} Pa·s, density {} kg/m³, flags {}",
        t0.elapsed().as_secs_f64(), cycle["viscosity_pa_s"], cycle["density_kg_m3"], cycle["flags"]);
    let interval = daemon.wait_for(
        "a helical interval record",
        Duration::from_secs(240),
        is_record("interval"),
    );
    println!(
        "vcan: helical interval over {ifname} after {:.1} s: n = {}, M = {} Pa·sⁿ, model {}",
        t0.elapsed().as_secs_f64(),
        interval["flow_behaviour_n"],
        interval["consistency_m_pa_sn"],
        interval["model"]
    );
    let status = daemon.stop("-TERM");
    assert!(status.success(), "rheod exits cleanly on SIGTERM: {status}");
    let after: Vec<Value> = daemon.json();
    let last_phase = after.iter().rev().find(|v| v["event"] == "phase").unwrap();
    assert_eq!(last_phase["to"], "idle", "SIGTERM left the stations safe");
    dump.stop("-INT");
    // The rigs must be gone before the replay: the recording plays their part.
    assert!(marsh_rig.stop("-TERM").success());
    assert!(helical_rig.stop("-TERM").success());

    let mu = cycle["viscosity_pa_s"].as_f64().unwrap();
    assert!((mu / 0.02 - 1.0).abs() < 0.03, "viscosity {mu}");
    let rho = cycle["density_kg_m3"].as_f64().unwrap();
    assert!((rho / 870.0 - 1.0).abs() < 0.01, "density {rho}");
    let n = interval["flow_behaviour_n"].as_f64().unwrap();
    assert!((n - 0.5).abs() < 0.05, "n {n}");
    assert!(
        after.iter().all(|v| v["event"] != "fault"),
        "no fault: {after:?}"
    );

    // candump -l's file, read by our log reader.
    let log_path = candump_file(&dir);
    let text = std::fs::read_to_string(&log_path).unwrap();
    let records = protocol::candump::parse_log(&text).expect("our reader parses candump -l");
    let decoded = records
        .iter()
        .filter(|r| protocol::Message::try_from(&r.frame).is_ok())
        .count();
    let commands = records
        .iter()
        .filter(|r| (r.frame.id().raw() & 0x780) == 0x200)
        .count();
    println!(
        "vcan: candump -l recorded {} frames ({} decoded, {} station commands) in {}",
        records.len(),
        decoded,
        commands,
        log_path.display()
    );
    assert!(records.len() > 1000);
    assert!(decoded as f64 > 0.99 * records.len() as f64);
    assert!(commands > 10);
    let latencies = ls17_trip_to_ev6_close_s(&records, 0);
    let worst = latencies.iter().copied().fold(0.0, f64::max);
    println!(
        "vcan: LS17 trip frame to EV6 close command over {ifname}: {} in {} trips, worst {:.3} ms (kernel timestamps of candump -l)",
        latencies.iter().map(|l| format!("{:.3} ms", l * 1e3)).collect::<Vec<_>>().join(", "),
        latencies.len(),
        worst * 1e3
    );
    assert!(
        !latencies.is_empty(),
        "the recorded cycle has an LS17 trip answered by EV6"
    );
    // The fill must end within one LS17 period (100 ms) of the trip.
    assert!(
        worst < 0.1,
        "EV6 closed {:.1} ms after LS17 tripped",
        worst * 1e3
    );
    std::fs::copy(&log_path, dir.join("cycle.log")).unwrap();
    std::fs::write(dir.join("cycle.record.json"), cycle.to_string()).unwrap();

    // The plant's side of the Marsh cycle, from the original rheod's first
    // frame (its NMT start, at its clock's zero) on, for canplayer: the
    // station's commands and the helical slot are left out.
    let t0_s = records
        .iter()
        .find(|r| r.frame.id().raw() == 0 && r.timestamp.as_secs_f64() >= ready_at - 1.0)
        .map(|r| r.timestamp.as_secs_f64())
        .expect("rheod's NMT start in the recording");
    let finished_s = cycle["finished_s"].as_f64().unwrap();
    let lead_s = t0_s - epoch_unix_s;
    println!(
        "vcan: the original's first frame left {:.1} ms after its clock zero",
        lead_s * 1e3
    );
    // The original's first command after its record (the start of its
    // next phase): the actuators' feedback from then on answers that
    // command, which a replayed station a sample or two behind — still
    // weighing — would take for a disobedient valve or compressor. So the
    // feedback stops there; the sensors go on for 2 s, so that a replay
    // that lags can still finish its weighing.
    let is_command = |r: &protocol::candump::LogRecord| {
        let id = r.frame.id().raw();
        id & 0x780 == 0x200 && (id & 0x7F) < 32
    };
    let next_command_s = records
        .iter()
        .filter(|r| is_command(r) && r.timestamp.as_secs_f64() >= t0_s + finished_s - 1e-3)
        .map(|r| r.timestamp.as_secs_f64())
        .next()
        .unwrap_or(f64::INFINITY);
    let is_actuator_feedback = |r: &protocol::candump::LogRecord| {
        matches!(
            protocol::Message::decode(&r.frame),
            Ok(protocol::Message::Measurement {
                reading: protocol::Reading::ValvePosition(_)
                    | protocol::Reading::Compressor { .. }
                    | protocol::Reading::ControlValve { .. }
                    | protocol::Reading::ThrottlePosition { .. },
                ..
            })
        )
    };
    let plant_only: Vec<&protocol::candump::LogRecord> = records
        .iter()
        .filter(|r| {
            let id = r.frame.id().raw();
            let node = id & 0x7F;
            let t = r.timestamp.as_secs_f64();
            t >= t0_s
                && t <= t0_s + finished_s + 2.0
                && !(t >= next_command_s && is_actuator_feedback(r))
                && (id == 0 || (!is_command(r) && node < 32))
        })
        .collect();
    println!(
        "vcan: replay log: the plant's frames to {:.2} s after the record, actuator feedback to the original's next command {:.1} ms after it",
        2.0,
        (next_command_s - t0_s - finished_s) * 1e3
    );
    std::fs::write(
        dir.join("replay.log"),
        protocol::candump::format_log(plant_only.iter().copied()),
    )
    .unwrap();
    replay_gives_the_same_measurement(&dir, &ifname, &cycle, lead_s);
    cantools_check(&dir);
}

/// For each trip of `slot`'s level sensor 17 (its first wet frame after a dry
/// one), the time to the first close command to valve EV6 after it.
fn ls17_trip_to_ev6_close_s(records: &[protocol::candump::LogRecord], slot: u8) -> Vec<f64> {
    use protocol::{Command, Component, Message, Reading, ValveCommand};
    let mut out = Vec::new();
    let mut wet = true;
    let mut trip: Option<f64> = None;
    for r in records {
        let t = r.timestamp.as_secs_f64();
        match Message::decode(&r.frame) {
            Ok(Message::Measurement {
                node,
                reading: Reading::LevelSwitch { wet: now_wet, .. },
                ..
            }) if node.slot.get() == slot && node.component == Component::LevelSensorHigh17 => {
                if now_wet && !wet && trip.is_none() {
                    trip = Some(t);
                }
                wet = now_wet;
            }
            Ok(Message::Command {
                node,
                command: Command::Valve(ValveCommand::Close),
            }) if node.slot.get() == slot && node.component == Component::ValveEv6 => {
                if let Some(t0) = trip.take() {
                    out.push(t - t0);
                }
            }
            _ => {}
        }
    }
    out
}

fn replay_gives_the_same_measurement(dir: &Path, ifname: &str, original: &Value, lead_s: f64) {
    let config = write_config(dir, "rheod-marsh.toml", true, ifname);
    // The recording's actuator feedback answers the original station's
    // commands. A replayed station that lags it at a phase change (seen under
    // the VM's emulated CPU: EV10 still "moving" 300 ms into the replay's
    // longer rest) trips on it, which says nothing about the measurement.
    // Such an attempt ends at its first fault; three attempts are allowed and
    // each is reported. A replay that never measures still fails. The
    // record waits for the next rest's zero, which the cut recording never
    // reaches: its end trips the replay on silence, and the record goes out
    // just before that fault, flagged `density_unconfirmed`.
    const ATTEMPTS: usize = 3;
    let mut replayed = None;
    for attempt in 1..=ATTEMPTS {
        let mut daemon = Proc::spawn(
            "rheod --replay",
            Command::new(bin("rheod"))
                .args([
                    "run",
                    "--replay",
                    "--replay-lead",
                    &format!("{lead_s:.6}"),
                    "--config",
                ])
                .arg(&config),
        );
        daemon.wait_for(
            "waiting for the first frame",
            Duration::from_secs(60),
            |v| v["event"] == "waiting",
        );
        let mut player = Proc::spawn(
            "canplayer",
            Command::new("canplayer")
                .arg("-I")
                .arg(dir.join("replay.log")),
        );
        let outcome = daemon.wait_for(
            "a cycle (or a fault) from the replay",
            Duration::from_secs(240),
            |v| v["record"] == "cycle" || v["event"] == "fault",
        );
        daemon.stop("-TERM");
        player.stop("-TERM");
        if outcome["record"] == "cycle" {
            println!("vcan: canplayer replay: measured on attempt {attempt} of {ATTEMPTS}");
            replayed = Some(outcome);
            break;
        }
        println!(
            "vcan: canplayer replay: attempt {attempt} of {ATTEMPTS} tripped on the recording's timing: {}",
            outcome["message"]
        );
    }
    let replayed = replayed.unwrap_or_else(|| panic!("no replay of {ATTEMPTS} measured"));
    std::fs::write(dir.join("replay.record.json"), replayed.to_string()).unwrap();
    println!("vcan: canplayer replay record: {replayed}");
    let field = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
    for (k, sd) in [
        ("viscosity_pa_s", "viscosity_std_pa_s"),
        ("density_kg_m3", "density_std_kg_m3"),
    ] {
        let (a, b, s) = (field(original, k), field(&replayed, k), field(original, sd));
        println!(
            "vcan: canplayer replay: {k} original {a} replayed {b} (σ {s}, Δ {:.2} σ)",
            (b - a) / s
        );
        // The same frames at the same times: the same measurement. canplayer
        // sends each frame within a few ms of its recorded time, which can move
        // one sample across a window's edge; seen: 0, 0.003 and 0.27 σ.
        assert!(
            (b - a).abs() <= s,
            "{k}: replay {b} against original {a} (σ {s})"
        );
    }
    assert_eq!(
        replayed["steps"].as_array().map(Vec::len),
        original["steps"].as_array().map(Vec::len)
    );
}

/// The cantools cross-check of the recording, here when Python and cantools
/// are present (on the VM's host CI runs it after the VM, on the same file).
fn cantools_check(dir: &Path) {
    let ours = Command::new(bin("rheod"))
        .args(["decode", "--input"])
        .arg(dir.join("cycle.log"))
        .output()
        .expect("rheod decode");
    assert!(
        ours.status.success(),
        "{}",
        String::from_utf8_lossy(&ours.stderr)
    );
    std::fs::write(dir.join("cycle.decoded.jsonl"), &ours.stdout).unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/vcan/cantools_check.py");
    let dbc = concat!(env!("CARGO_MANIFEST_DIR"), "/../protocol/rheo.dbc");
    let has_cantools = Command::new("python3")
        .args(["-c", "import cantools"])
        .status()
        .is_ok_and(|s| s.success());
    if !has_cantools || !Path::new(script).exists() {
        println!("vcan: cantools check deferred to the host (no python3 with cantools here); inputs kept in {}", dir.display());
        return;
    }
    let st = Command::new("python3")
        .arg(script)
        .args(["--dbc", dbc, "--log"])
        .arg(dir.join("cycle.log"))
        .arg("--ours")
        .arg(dir.join("cycle.decoded.jsonl"))
        // Issue 15: the Marsh rig's temperature transmitter (slot 0).
        .args(["--require", "TT26_Temperature"])
        .status()
        .unwrap();
    assert!(st.success(), "cantools disagrees with our decoder");
}

/// `rheod run` with four stations (the shipped two, and each again in slots
/// 2 and 3) against four device-sim processes: the time from exec to its
/// ready line, and its peak RSS (VmHWM) once every station has measured.
#[test]
fn four_stations_start_up_time_and_peak_rss() {
    let _bus = BUS.lock().unwrap_or_else(|p| p.into_inner());
    let Some(ifname) = vcan_or_skip("four_stations_start_up_time_and_peak_rss") else {
        return;
    };
    let dir = artefacts();
    let two = write_config(&dir, "rheod-four.toml", false, &ifname);
    let text = std::fs::read_to_string(&two).unwrap();
    let marsh = text
        .split("[[marsh]]")
        .nth(1)
        .and_then(|b| b.split("[[helical]]").next())
        .expect("the shipped config has a [[marsh]] block before [[helical]]")
        .to_string();
    let helical = text
        .split("[[helical]]")
        .nth(1)
        .expect("a [[helical]] block")
        .to_string();
    let again = |block: &str, kind: &str, old: (&str, &str), new: (&str, &str)| {
        assert!(
            block.contains(old.0) && block.contains(old.1),
            "{kind} block: {old:?}"
        );
        format!(
            "\n[[{kind}]]{}",
            block.replace(old.0, new.0).replace(old.1, new.1)
        )
    };
    let four =
        text + &again(
            &marsh,
            "marsh",
            ("\"marsh-1\"", "slot = 0"),
            ("\"marsh-2\"", "slot = 2"),
        ) + &again(
            &helical,
            "helical",
            ("\"helical-1\"", "slot = 1"),
            ("\"helical-2\"", "slot = 3"),
        );
    std::fs::write(&two, four).unwrap();
    let mut dump = candump(&dir, &ifname);
    let mut rigs: Vec<Proc> = [
        ("quick-oil", 0),
        ("quick-helical", 1),
        ("quick-oil", 2),
        ("quick-helical", 3),
    ]
    .iter()
    .map(|&(scene, slot)| device_sim(scene, slot, &ifname))
    .collect();
    let t0 = Instant::now();
    let mut daemon = rheod(&two);
    let start_up_s = t0.elapsed().as_secs_f64();
    let mut measured = std::collections::BTreeSet::new();
    let end = Instant::now() + Duration::from_secs(300);
    while measured.len() < 4 {
        assert!(Instant::now() < end, "only {measured:?} measured in 300 s");
        let v = daemon.wait_for(
            "a record of a station not yet measured",
            Duration::from_secs(240),
            |v| {
                (v["record"] == "cycle" || v["record"] == "interval")
                    && v["station"].as_str().is_some_and(|s| !measured.contains(s))
            },
        );
        measured.insert(v["station"].as_str().unwrap_or("?").to_string());
    }
    let status = std::fs::read_to_string(format!("/proc/{}/status", daemon.child.id())).unwrap();
    let kib = |key: &str| -> u64 {
        status
            .lines()
            .find_map(|l| l.strip_prefix(key))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("{key} in /proc/PID/status"))
    };
    let (hwm, rss) = (kib("VmHWM:"), kib("VmRSS:"));
    println!(
        "vcan: rheod run, 4 stations ({}): ready {:.0} ms after exec; after every station measured, peak RSS {:.1} MiB, RSS {:.1} MiB",
        measured.iter().cloned().collect::<Vec<_>>().join(", "),
        start_up_s * 1e3,
        hwm as f64 / 1024.0,
        rss as f64 / 1024.0
    );
    // A few more cycles of both Marsh stations for the reaction times.
    std::thread::sleep(Duration::from_secs(45));
    assert!(daemon.stop("-TERM").success());
    let faults: Vec<String> = daemon
        .json()
        .iter()
        .filter(|v| v["event"] == "fault")
        .map(Value::to_string)
        .collect();
    assert!(
        faults.is_empty(),
        "no fault with four stations: {faults:#?}"
    );
    dump.stop("-INT");
    let text = std::fs::read_to_string(candump_file(&dir)).unwrap();
    let records = protocol::candump::parse_log(&text).expect("candump -l log");
    let mut latencies: Vec<f64> = [0u8, 2]
        .iter()
        .flat_map(|&slot| ls17_trip_to_ev6_close_s(&records, slot))
        .collect();
    latencies.sort_by(f64::total_cmp);
    assert!(
        latencies.len() >= 2,
        "both Marsh stations ended a fill: {latencies:?}"
    );
    println!(
        "vcan: LS17 trip frame to EV6 close command, 4 stations on {ifname} ({} frames): {} trips, median {:.3} ms, worst {:.3} ms",
        records.len(),
        latencies.len(),
        latencies[latencies.len() / 2] * 1e3,
        latencies[latencies.len() - 1] * 1e3
    );
    assert!(
        latencies[latencies.len() - 1] < 0.1,
        "EV6 within one LS17 period: {latencies:?}"
    );
    for r in &mut rigs {
        assert!(r.stop("-TERM").success());
    }
}

/// `ip link set vcan0 down` mid-fill: rheod says the bus is gone and trips
/// to the safe state, device-sim's nodes fall back to safe on their own;
/// `ip link set vcan0 up`: a clean next cycle, without restarting anything.
/// `ip link set IF up|down` (needs root).
fn ip_link_set(ifname: &str, state: &str) {
    let st = Command::new("ip")
        .args(["link", "set", ifname, state])
        .status()
        .expect("ip");
    assert!(st.success(), "ip link set {ifname} {state} (needs root)");
}

/// Sets the interface up again when dropped, so that a test that fails
/// while it is down does not fail every test after it.
struct UpOnDrop(String);

impl Drop for UpOnDrop {
    fn drop(&mut self) {
        let _ = Command::new("ip")
            .args(["link", "set", &self.0, "up"])
            .status();
    }
}

/// A receiver that sends nothing hears the interface go down, and come back,
/// without waiting for a send of its own. (The kernel reports a downed
/// interface to a CAN socket as `EPOLLERR` alone; a wait for readable data
/// never woke on it, so a station heard the loss only at its next command
/// refresh, up to 1 s later, and could first trip on silent instruments.)
/// The 30 s bound is generous: without the error wait `recv` never returns.
#[test]
fn a_receiver_that_sends_nothing_hears_the_interface_go_down_and_up() {
    use transport::{BusEvent, SocketCan, Transport};
    let _bus = BUS.lock().unwrap_or_else(|p| p.into_inner());
    let Some(ifname) =
        vcan_or_skip("a_receiver_that_sends_nothing_hears_the_interface_go_down_and_up")
    else {
        return;
    };
    let _up = UpOnDrop(ifname.clone());
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async {
        let mut bus = SocketCan::open(&ifname, &[]).expect("open");
        async fn next(bus: &mut SocketCan) -> BusEvent {
            tokio::time::timeout(Duration::from_secs(30), bus.recv())
                .await
                .expect("no bus event within 30 s")
                .expect("recv")
        }
        ip_link_set(&ifname, "down");
        let t0 = Instant::now();
        let ev = next(&mut bus).await;
        assert!(
            matches!(ev, BusEvent::State(s) if s.is_lost()),
            "the first event after ip link set down: {ev:?}"
        );
        println!(
            "vcan: a silent receiver heard {ifname} go down after {:?}",
            t0.elapsed()
        );
        ip_link_set(&ifname, "up");
        let ev = next(&mut bus).await;
        assert!(
            matches!(ev, BusEvent::State(s) if s.is_restored()),
            "the first event after ip link set up: {ev:?}"
        );
    });
}

#[test]
fn interface_down_mid_cycle_then_up_ends_safe_then_cycles_cleanly() {
    let _bus = BUS.lock().unwrap_or_else(|p| p.into_inner());
    let Some(ifname) =
        vcan_or_skip("interface_down_mid_cycle_then_up_ends_safe_then_cycles_cleanly")
    else {
        return;
    };
    let dir = artefacts();
    let config = write_config(&dir, "rheod-marsh.toml", true, &ifname);
    let rig = device_sim("quick-oil", 0, &ifname);
    let mut daemon = rheod(&config);
    daemon.wait_for("fill", Duration::from_secs(120), |v| {
        v["event"] == "phase" && v["to"] == "fill"
    });
    std::thread::sleep(Duration::from_secs(2));
    let ip = |state: &str| ip_link_set(&ifname, state);
    let _up = UpOnDrop(ifname.clone());
    ip("down");
    println!("vcan: ip link set {ifname} down mid-fill");
    let fault = daemon.wait_for("the bus-lost fault", Duration::from_secs(30), |v| {
        v["event"] == "fault"
    });
    assert_eq!(fault["interlock"], "bus_lost", "{fault}");
    assert_eq!(fault["phase"], "fill");
    daemon.wait_for("bus down", Duration::from_secs(5), |v| {
        v["event"] == "bus" && v["state"] == "down"
    });
    // Longer than the nodes' 3 s command watchdog.
    std::thread::sleep(Duration::from_secs(5));
    let sim_err = rig.stderr.lock().unwrap().clone();
    assert!(
        sim_err.contains("command watchdog"),
        "device-sim went safe by itself: {sim_err}"
    );
    ip("up");
    println!("vcan: ip link set {ifname} up");
    daemon.wait_for("bus up", Duration::from_secs(30), |v| {
        v["event"] == "bus" && v["state"] == "up"
    });
    let cycle = daemon.wait_for(
        "a cycle after the outage",
        Duration::from_secs(240),
        is_record("cycle"),
    );
    println!(
        "vcan: clean cycle after the outage: viscosity {} Pa·s, flags {}",
        cycle["viscosity_pa_s"], cycle["flags"]
    );
    assert_eq!(cycle["flags"], serde_json::json!([]), "{cycle}");
    let faults: Vec<Value> = daemon
        .json()
        .into_iter()
        .filter(|v| v["event"] == "fault")
        .collect();
    assert_eq!(faults.len(), 1, "only the bus loss: {faults:?}");
    let phases: Vec<String> = daemon
        .json()
        .into_iter()
        .filter(|v| v["event"] == "phase")
        .map(|v| v["to"].as_str().unwrap_or("").to_string())
        .collect();
    let i = phases
        .iter()
        .position(|p| p == "faulted")
        .expect("went faulted");
    assert_eq!(phases[i + 1], "idle", "{phases:?}");
    assert_eq!(phases[i + 2], "rest", "{phases:?}");
    assert!(daemon.stop("-TERM").success());
}

/// SIGKILL rheod while the tank is pressurised (compressor CP12 on, EV13
/// open) with device-sim still running, and start it again at once, within
/// the nodes' 3 s command watchdog: the restarted rheod's first command to
/// every actuator (candump's record) is its safe state, before any cycle
/// command; the restarted run drains the tank the killed one left full and
/// then measures a clean cycle; and the store holds every entry the killed
/// process reported.
#[test]
fn sigkill_while_pressurised_then_restart_commands_safe_first() {
    use protocol::{CanFrame, Command as Cmd, Component, Message, ValveCommand};
    let _bus = BUS.lock().unwrap_or_else(|p| p.into_inner());
    let Some(ifname) = vcan_or_skip("sigkill_while_pressurised_then_restart_commands_safe_first")
    else {
        return;
    };
    let dir = artefacts();
    let config = write_config(&dir, "rheod-kill.toml", true, &ifname);
    let data_dir = dir.join("rheod-kill.toml.data");
    let _ = std::fs::remove_dir_all(&data_dir);
    let _rig = device_sim("quick-oil", 0, &ifname);
    let mut dump = candump(&dir, &ifname);
    let mut first = rheod(&config);
    first.wait_for("pressurise", Duration::from_secs(120), |v| {
        v["event"] == "phase" && v["to"] == "pressurise"
    });
    std::thread::sleep(Duration::from_millis(500));
    first.child.kill().expect("SIGKILL");
    let _ = first.child.wait();
    let restarted_at = unix_s(SystemTime::now());
    std::thread::sleep(Duration::from_millis(300));
    let reported_before = first.reported();
    println!("vcan: SIGKILL rheod while pressurised; restarting");
    let mut second = rheod(&config);
    let phase = second.wait_for("the first phase", Duration::from_secs(30), |v| {
        v["event"] == "phase"
    });
    assert_eq!(phase["from"], "idle", "{phase}");
    assert_eq!(phase["to"], "rest", "{phase}");
    // The killed run left mud in the tank (level sensor 17 wet): the
    // restarted station drains it first (pressurise, return, nothing
    // measured), then measures a clean cycle — no operator needed.
    let fill = second.wait_for("fill after the restart", Duration::from_secs(90), |v| {
        v["event"] == "phase" && v["to"] == "fill"
    });
    let phases: Vec<String> = second
        .json()
        .into_iter()
        .filter(|v| v["event"] == "phase")
        .map(|v| v["to"].as_str().unwrap_or("?").to_string())
        .collect();
    println!(
        "vcan: phases after the restart: {phases:?} (fill at {})",
        fill["t_s"]
    );
    assert!(
        phases
            .iter()
            .take_while(|p| *p != "fill")
            .any(|p| p == "drain"),
        "a drain before the first fill: {phases:?}"
    );
    let outcome = second.wait_for("the first cycle's end", Duration::from_secs(90), |v| {
        v["record"] == "cycle" || v["event"] == "fault"
    });
    assert_eq!(outcome["record"], "cycle", "not a fault: {outcome}");
    assert_eq!(outcome["flags"], serde_json::json!([]), "{outcome}");
    println!(
        "vcan: first cycle after the restart and drain: viscosity {} Pa·s, flags []",
        outcome["viscosity_pa_s"]
    );
    assert!(second.stop("-TERM").success());
    dump.stop("-INT");

    // Every command the restarted process sent, in order.
    let text = std::fs::read_to_string(candump_file(&dir)).unwrap();
    let log = protocol::candump::parse_log(&text).expect("candump log");
    let commands: Vec<(Component, Cmd)> = log
        .iter()
        .filter(|r| r.timestamp.as_secs_f64() > restarted_at)
        .filter_map(|r| match Message::decode(&r.frame as &CanFrame) {
            Ok(Message::Command { node, command }) => Some((node.component, command)),
            _ => None,
        })
        .collect();
    let safe = |c: Component| -> Cmd {
        match c {
            Component::Compressor12 => Cmd::Compressor { run: false },
            Component::DeflationValve16 => Cmd::Valve(ValveCommand::Open),
            _ => Cmd::Valve(ValveCommand::Close),
        }
    };
    for c in [
        Component::ValveEv6,
        Component::ValveEv10,
        Component::ValveEv13,
        Component::DeflationValve16,
        Component::ValveEv21,
        Component::Compressor12,
    ] {
        let first_cmd = commands
            .iter()
            .find(|(k, _)| *k == c)
            .unwrap_or_else(|| panic!("no command to {c:?} after the restart: {commands:?}"));
        assert_eq!(
            first_cmd.1,
            safe(c),
            "the restarted rheod's first command to {c:?}"
        );
    }
    // The killed process's reports are in the store as it reported them.
    let conn = rheod::service::store::open_reader(&data_dir).unwrap();
    let stored = rheod::service::store::query(
        &conn,
        &rheod::service::store::Query {
            limit: 100_000,
            ..Default::default()
        },
    )
    .unwrap();
    for (id, line) in &reported_before {
        let e = stored
            .iter()
            .find(|e| e.id == *id)
            .unwrap_or_else(|| panic!("reported id {id} not stored"));
        assert_eq!(&format!("{{\"id\":{id},{}", &e.body[1..]), line);
    }
    println!(
        "vcan: restart after SIGKILL: first commands to EV6 EV10 EV13 DV16 EV21 CP12 all safe ({} commands seen); {} reported entries of the killed run all stored",
        commands.len(),
        reported_before.len()
    );
}

/// Issue 14: rheod stopped (SIGSTOP) for 1.5 s and then 4 s while
/// device-sim goes on sending: the frames queue in the socket with their
/// kernel timestamps, and when rheod runs again it blames no instrument.
/// Each stall is stored as a `loop_stalled` event, the station cycles on,
/// and every id it printed follows the last. Each stall starts at a rest
/// (the rig's valves already where its command watchdog would put them).
#[test]
fn a_stopped_rheod_blames_no_instrument_and_cycles_on() {
    let _bus = BUS.lock().unwrap_or_else(|p| p.into_inner());
    let Some(ifname) = vcan_or_skip("a_stopped_rheod_blames_no_instrument_and_cycles_on") else {
        return;
    };
    let dir = artefacts();
    let config = write_config(&dir, "rheod-stall.toml", true, &ifname);
    let _ = std::fs::remove_dir_all(dir.join("rheod-stall.toml.data"));
    let _rig = device_sim("quick-oil", 0, &ifname);
    let mut daemon = rheod(&config);
    let count =
        |p: &Proc, pred: &dyn Fn(&Value) -> bool| p.json().iter().filter(|v| pred(v)).count();
    let is_rest = |v: &Value| v["event"] == "phase" && v["to"] == "rest";
    let is_stall = |v: &Value| v["event"] == "loop_stalled";
    for (i, length) in [Duration::from_millis(1500), Duration::from_secs(4)]
        .into_iter()
        .enumerate()
    {
        // In a rest: the first one (rheod starts in it) or the next.
        let rests = if i == 0 { 0 } else { count(&daemon, &is_rest) };
        let t0 = std::time::Instant::now();
        let in_rest = |p: &Proc| {
            let phases: Vec<Value> = p
                .json()
                .into_iter()
                .filter(|v| v["event"] == "phase")
                .collect();
            count(p, &is_rest) > rests && phases.last().is_some_and(is_rest)
        };
        while !in_rest(&daemon) {
            assert!(t0.elapsed() < Duration::from_secs(240), "no rest");
            std::thread::sleep(Duration::from_millis(20));
        }
        let unix_s = || {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0.0, |d| d.as_secs_f64())
        };
        let before_stop = unix_s();
        daemon.signal("-STOP");
        let stopped = unix_s();
        std::thread::sleep(length);
        let before_cont = unix_s();
        daemon.signal("-CONT");
        let continued = unix_s();
        println!("vcan: rheod stopped for {length:?} at a rest");
        let t0 = std::time::Instant::now();
        while count(&daemon, &is_stall) <= i {
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "no loop_stalled event after the {length:?} stop (unix s: kill -STOP \
                 {before_stop:.3}–{stopped:.3}, kill -CONT {before_cont:.3}–{continued:.3}); {}",
                daemon.context(30)
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    // A whole cycle after the second stall, with no fault anywhere.
    let cycles = count(&daemon, &is_record("cycle"));
    let t0 = std::time::Instant::now();
    while count(&daemon, &is_record("cycle")) <= cycles {
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "no cycle after the stalls"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let faults: Vec<Value> = daemon
        .json()
        .into_iter()
        .filter(|v| v["event"] == "fault")
        .collect();
    assert!(faults.is_empty(), "the stalls were blamed: {faults:?}");
    for v in daemon.json().into_iter().filter(|v| is_stall(v)) {
        println!("vcan: stored {v}");
        assert!(v["id"].as_i64().is_some(), "{v}");
    }
    assert!(daemon.stop("-TERM").success());
    let ids: Vec<i64> = daemon.reported().into_iter().map(|(id, _)| id).collect();
    for w in ids.windows(2) {
        assert_eq!(w[1], w[0] + 1, "ids not consecutive: {ids:?}");
    }
}

/// One rheod on two interfaces (issue 17: a bus addresses four slots, so a
/// rig of more stations is several buses): a Marsh station in slot 0 of
/// vcan0 and another in slot 0 of vcan1, each with its own device-sim. Both
/// measure; `ip link set vcan1 down` stops the second station only, the
/// first measures on through the outage, and the second measures again once
/// vcan1 is back.
#[test]
fn one_rheod_on_two_interfaces_measures_on_both_and_an_outage_stops_one() {
    let _bus = BUS.lock().unwrap_or_else(|p| p.into_inner());
    let Some(first) =
        vcan_or_skip("one_rheod_on_two_interfaces_measures_on_both_and_an_outage_stops_one")
    else {
        return;
    };
    let second = std::env::var("RHEO_VCAN_SECOND").unwrap_or_else(|_| "vcan1".into());
    if transport::interface_is_up(&second) != Some(true) {
        let required = std::env::var("RHEO_REQUIRE_VCAN").is_ok_and(|v| v == "1");
        assert!(
            !required,
            "vcan: RHEO_REQUIRE_VCAN=1 but {second} is not up"
        );
        report(&format!("vcan: two interfaces: SKIPPED — no {second} up"));
        return;
    }
    let dir = artefacts();
    let config = write_config(&dir, "rheod-two-buses.toml", true, &first);
    let mut text = std::fs::read_to_string(&config).unwrap();
    let marsh = text
        .split("[[marsh]]")
        .nth(1)
        .expect("a [[marsh]] table")
        .to_string();
    assert!(marsh.contains("name = \"marsh-1\"") && marsh.contains("slot = 0"));
    text += &format!(
        "\n[[marsh]]\ninterface = \"{second}\"{}",
        marsh.replace("name = \"marsh-1\"", "name = \"marsh-b\"")
    );
    std::fs::write(&config, text).unwrap();
    let _rig_a = device_sim("quick-oil", 0, &first);
    let _rig_b = device_sim("quick-oil", 0, &second);
    let mut daemon = rheod(&config);
    let cycle_of =
        |name: &'static str| move |v: &Value| v["record"] == "cycle" && v["station"] == name;
    // Each measures its own rig's oil (quick-oil, 0.02 Pa·s). A flag such as
    // `gas_suspected` may come on a first cycle in this slow VM; the value
    // must be right regardless, and no frame lost.
    for name in ["marsh-1", "marsh-b"] {
        let c = daemon.wait_for(name, Duration::from_secs(240), cycle_of(name));
        let mu = c["viscosity_pa_s"].as_f64().unwrap_or(f64::NAN);
        assert!((mu / 0.02 - 1.0).abs() < 0.03, "{name}: {mu} Pa·s: {c}");
        assert_eq!(c["lost_frames"], 0, "{c}");
        println!(
            "vcan: {name}: first cycle, viscosity {mu} Pa·s, flags {}",
            c["flags"]
        );
    }
    let cycles = |p: &Proc, name: &str| {
        p.json()
            .iter()
            .filter(|v| v["record"] == "cycle" && v["station"] == name)
            .count()
    };
    let _up = UpOnDrop(second.clone());
    ip_link_set(&second, "down");
    println!("vcan: ip link set {second} down");
    let fault = daemon.wait_for("the bus-lost fault", Duration::from_secs(30), |v| {
        v["event"] == "fault"
    });
    assert_eq!(fault["station"], "marsh-b", "{fault}");
    assert_eq!(fault["interlock"], "bus_lost", "{fault}");
    let down = daemon.wait_for("bus down", Duration::from_secs(5), |v| v["event"] == "bus");
    assert_eq!(down["interface"], second.as_str(), "{down}");
    let a_before = cycles(&daemon, "marsh-1");
    let t0 = Instant::now();
    while cycles(&daemon, "marsh-1") <= a_before {
        assert!(
            t0.elapsed() < Duration::from_secs(240),
            "marsh-1 measured nothing while {second} was down"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    println!("vcan: marsh-1 measured while {second} was down");
    let b_before = cycles(&daemon, "marsh-b");
    ip_link_set(&second, "up");
    let t0 = Instant::now();
    while cycles(&daemon, "marsh-b") <= b_before {
        assert!(
            t0.elapsed() < Duration::from_secs(240),
            "marsh-b measured nothing after {second} came back"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let faults: Vec<Value> = daemon
        .json()
        .into_iter()
        .filter(|v| v["event"] == "fault")
        .collect();
    assert_eq!(faults.len(), 1, "only marsh-b's bus loss: {faults:?}");
    let bus_events: Vec<(String, String)> = daemon
        .json()
        .into_iter()
        .filter(|v| v["event"] == "bus")
        .map(|v| (v["interface"].to_string(), v["state"].to_string()))
        .collect();
    assert!(
        bus_events
            .iter()
            .all(|(i, _)| i.trim_matches('"') == second),
        "{bus_events:?}"
    );
    assert!(daemon.stop("-TERM").success());
}

/// Issue 18: a concentric-cylinder station over vcan against the simulated
/// rig of `concentric-oil` in slot 2 (nodes 65, 66, 79, 88, 93, 95): one
/// whole interval (zero, speed sweep, flow sweep) gives the oil's viscosity,
/// both methods agreeing, and SIGTERM leaves the motor stopped.
#[test]
fn a_concentric_interval_over_vcan() {
    let _bus = BUS.lock().unwrap_or_else(|p| p.into_inner());
    let Some(ifname) = vcan_or_skip("a_concentric_interval_over_vcan") else {
        return;
    };
    let dir = artefacts();
    let data_dir = dir.join("rheod-concentric.data");
    let config = dir.join("rheod-concentric.toml");
    std::fs::write(
        &config,
        format!(
            "interface = \"{ifname}\"\ndata_dir = \"{}\"\n[http]\nbind = \"off\"\n\
             [[concentric]]\nname = \"concentric-1\"\nslot = 2\ndensity_kg_m3 = 870.0\n",
            data_dir.display()
        ),
    )
    .unwrap();
    let mut rig = device_sim("concentric-oil", 2, &ifname);
    let t0 = Instant::now();
    let mut daemon = rheod(&config);
    let r = daemon.wait_for(
        "a concentric interval record",
        Duration::from_secs(400),
        is_record("concentric"),
    );
    println!(
        "vcan: concentric interval over {ifname} after {:.1} s: viscosity {} ± {} Pa·s, agreement p {}, flags {}",
        t0.elapsed().as_secs_f64(),
        r["viscosity_pa_s"],
        r["viscosity_std_pa_s"],
        r["agreement_p_value"],
        r["flags"]
    );
    let status = daemon.stop("-TERM");
    assert!(status.success(), "rheod exits cleanly on SIGTERM: {status}");
    let after: Vec<Value> = daemon.json();
    assert!(rig.stop("-TERM").success());
    assert!(
        after.iter().all(|v| v["event"] != "fault"),
        "no fault: {after:?}"
    );
    let last_phase = after.iter().rev().find(|v| v["event"] == "phase").unwrap();
    assert_eq!(last_phase["to"], "idle", "SIGTERM left the station safe");
    // Both methods measured the oil; the combined value is within 2 % of
    // 0.05 Pa·s (the rig's transmitters keep their default accuracy).
    for side in ["torque_fit", "axial_fit"] {
        let v = r[side]["viscosity_pa_s"].as_f64().unwrap_or(f64::NAN);
        assert!((v / 0.05 - 1.0).abs() < 0.02, "{side} {v}: {r}");
    }
    let mu = r["viscosity_pa_s"].as_f64().unwrap_or(f64::NAN);
    assert!((mu / 0.05 - 1.0).abs() < 0.02, "viscosity {mu}: {r}");
    assert_eq!(r["torque_points"].as_array().map(Vec::len), Some(4), "{r}");
    assert_eq!(r["axial_points"].as_array().map(Vec::len), Some(4), "{r}");
}
