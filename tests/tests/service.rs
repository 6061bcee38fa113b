//! The service as a process: `rheod demo --http` (the same loop, store and
//! endpoints as `rheod run`, against the simulated rig in-process) killed
//! with SIGKILL at random moments and restarted on the same data directory.
//!
//! What must hold (issue 5): every entry the process reported (a stdout line
//! with its store id) is in the store, byte for byte; no entry is there
//! twice; ids keep increasing across restarts; and each restarted station
//! begins from its safe state (idle), not from wherever the killed one was.

mod common;

use common::{bin, Proc};
use rheod::service::store::{open_reader, query, Entry, Query};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;
use std::time::Duration;

/// xorshift64*: the kill moments, reproducible from the seed.
struct Rng(u64);

impl Rng {
    fn next_f64(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn demo(dir: &Path) -> Proc {
    let mut p = Proc::spawn(
        "rheod demo",
        Command::new(bin("rheod"))
            .args(["demo", "--http", "127.0.0.1:0", "--data-dir"])
            .arg(dir)
            .env("RUST_LOG", "info"),
    );
    p.wait_for("ready", Duration::from_secs(120), |v| v["event"] == "ready");
    p
}

/// Wait until the reader thread has seen the end of a dead child's stdout.
fn drain(p: &Proc) {
    let mut n = usize::MAX;
    for _ in 0..50 {
        std::thread::sleep(Duration::from_millis(100));
        let now = p.lines.lock().unwrap().len();
        if now == n {
            return;
        }
        n = now;
    }
}

#[test]
fn sigkill_at_random_moments_loses_nothing_duplicates_nothing_restarts_safe() {
    let seed: u64 = std::env::var("RHEO_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20_261_214);
    let mut rng = Rng(seed.max(1));
    let dir = std::env::temp_dir().join(format!("rheod-sigkill-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    const KILLS: usize = 5;
    let mut runs: Vec<Vec<(i64, String)>> = Vec::new();
    for round in 0..=KILLS {
        let mut p = demo(&dir);
        if round < KILLS {
            // Anywhere in the first ~1½ quick-oil cycles (one is ~20 s).
            let after_s = 0.2 + 24.0 * rng.next_f64();
            std::thread::sleep(Duration::from_secs_f64(after_s));
            p.child.kill().expect("SIGKILL");
            let _ = p.child.wait();
            drain(&p);
            let last_phase = p
                .json()
                .into_iter()
                .rev()
                .find(|v| v["event"] == "phase" && v["station"] == "marsh-1")
                .map(|v| v["to"].as_str().unwrap_or("?").to_string());
            println!(
                "service: SIGKILL {round} at {after_s:.2} s after ready, marsh-1 in {}, {} lines reported",
                last_phase.as_deref().unwrap_or("-"),
                p.reported().len()
            );
        } else {
            p.wait_for(
                "a cycle after the restarts",
                Duration::from_secs(120),
                |v| v["record"] == "cycle",
            );
            assert!(p.stop("-TERM").success(), "SIGTERM ends cleanly");
            drain(&p);
            let phases: Vec<Value> = p
                .json()
                .into_iter()
                .filter(|v| v["event"] == "phase")
                .collect();
            for station in ["marsh-1", "helical-1"] {
                let last = phases.iter().rev().find(|v| v["station"] == station);
                assert_eq!(
                    last.map(|v| v["to"].clone()),
                    Some(Value::from("idle")),
                    "SIGTERM left {station} in its safe state"
                );
            }
        }
        runs.push(p.reported());
    }

    let conn = open_reader(&dir).expect("the store is there");
    let stored: Vec<Entry> = query(
        &conn,
        &Query {
            limit: 1_000_000,
            ..Query::default()
        },
    )
    .unwrap();
    let by_id: BTreeMap<i64, &Entry> = stored.iter().map(|e| (e.id, e)).collect();

    // Every reported line is in the store, as it was reported.
    let mut last_id = 0;
    let mut seen = BTreeSet::new();
    let mut n_reported = 0;
    for (run, lines) in runs.iter().enumerate() {
        for (id, line) in lines {
            n_reported += 1;
            assert!(seen.insert(*id), "id {id} reported twice");
            assert!(
                *id > last_id,
                "ids increase across restarts: {id} after {last_id}"
            );
            last_id = *id;
            let e = by_id.get(id).unwrap_or_else(|| {
                panic!("run {run}: reported id {id} is not in the store: {line}")
            });
            let expected = format!("{{\"id\":{id},{}", &e.body[1..]);
            assert_eq!(&expected, line, "run {run}: id {id} stored as reported");
        }
    }
    // No entry twice.
    let bodies: BTreeSet<&str> = stored.iter().map(|e| e.body.as_str()).collect();
    assert_eq!(bodies.len(), stored.len(), "an entry is in the store twice");

    // Each run (the restarted ones too) begins every station from idle.
    let mut cycles = 0;
    for (run, lines) in runs.iter().enumerate() {
        let values: Vec<Value> = lines
            .iter()
            .map(|(_, l)| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(values[0]["event"], "ready", "run {run} starts with ready");
        for station in ["marsh-1", "helical-1"] {
            let first = values
                .iter()
                .find(|v| v["event"] == "phase" && v["station"] == station)
                .unwrap_or_else(|| panic!("run {run}: no phase of {station}"));
            assert_eq!(
                first["from"], "idle",
                "run {run}: {station} begins safe: {first}"
            );
            assert!(
                first["at_s"].as_f64().unwrap() < 1.0,
                "run {run}: {station} starts fresh at once: {first}"
            );
        }
        cycles += values.iter().filter(|v| v["record"] == "cycle").count();
    }
    assert!(cycles >= 1, "at least the last run measured a cycle");
    println!(
        "service: seed {seed}: {KILLS} SIGKILLs, {n_reported} reported entries all in the store \
         ({} stored, {} committed but not yet reported when killed), {cycles} cycles, none twice",
        stored.len(),
        stored.len() - n_reported
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// systemd's side of `Type=notify`, played by the test: a datagram socket
/// as `$NOTIFY_SOCKET` and a watchdog period in `$WATCHDOG_USEC`. The
/// service must say `READY=1` once up, `WATCHDOG=1` at least every half
/// period, `STATUS=` with the stations' phases, and `STOPPING=1` on SIGTERM;
/// its logs (`RUST_LOG=info`) are one plain line per event.
#[test]
fn systemd_hears_ready_watchdog_status_and_stopping() {
    use std::os::unix::net::UnixDatagram;
    use std::time::Instant;
    let dir = std::env::temp_dir().join(format!("rheod-notify-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let sock_path = dir.join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(200)))
        .unwrap();
    let watchdog_s = 4.0;
    let mut p = Proc::spawn(
        "rheod demo",
        Command::new(bin("rheod"))
            .args(["demo", "--http", "127.0.0.1:0", "--data-dir"])
            .arg(dir.join("data"))
            .env("NOTIFY_SOCKET", &sock_path)
            .env("WATCHDOG_USEC", format!("{}", (watchdog_s * 1e6) as u64))
            .env("RUST_LOG", "info"),
    );
    let t0 = Instant::now();
    let mut got: Vec<(f64, String)> = Vec::new();
    let mut buf = [0u8; 4096];
    let mut stopped_at = None;
    while t0.elapsed() < Duration::from_secs(60) {
        if let Ok(n) = sock.recv(&mut buf) {
            got.push((
                t0.elapsed().as_secs_f64(),
                String::from_utf8_lossy(&buf[..n]).into_owned(),
            ));
        }
        let pings = got.iter().filter(|g| g.1 == "WATCHDOG=1").count();
        if stopped_at.is_none() && pings >= 5 {
            p.signal("-TERM");
            stopped_at = Some(t0.elapsed().as_secs_f64());
        }
        if got.iter().any(|g| g.1.contains("STOPPING=1")) {
            break;
        }
    }
    let status = p.stop("-TERM");
    assert!(status.success(), "{status}");
    let ready = got
        .iter()
        .position(|g| g.1.starts_with("READY=1"))
        .unwrap_or_else(|| panic!("no READY=1: {got:?}"));
    assert_eq!(ready, 0, "READY=1 comes first: {got:?}");
    assert!(
        got[ready].1.contains("STATUS=marsh-1: "),
        "{}",
        got[ready].1
    );
    let pings: Vec<f64> = got
        .iter()
        .filter(|g| g.1 == "WATCHDOG=1")
        .map(|g| g.0)
        .collect();
    assert!(pings.len() >= 5, "{got:?}");
    for w in pings.windows(2) {
        let gap = w[1] - w[0];
        assert!(
            gap <= watchdog_s / 2.0 + 0.25 && gap >= 0.5,
            "watchdog pings {gap:.2} s apart (half the period is {} s): {pings:?}",
            watchdog_s / 2.0
        );
    }
    let statuses: Vec<&str> = got
        .iter()
        .filter_map(|g| g.1.strip_prefix("STATUS="))
        .collect();
    assert!(
        statuses
            .iter()
            .any(|s| s.contains("marsh-1: fill") && s.contains("helical-1: ")),
        "STATUS follows the phases: {statuses:?}"
    );
    assert!(
        got.iter().any(|g| g.1.contains("STOPPING=1")),
        "STOPPING=1 after SIGTERM at {stopped_at:?}: {got:?}"
    );
    // The logs: one line per event, a level on each, no colour codes.
    let err = p.stderr.lock().unwrap().clone();
    let log_lines: Vec<&str> = err.lines().filter(|l| l.contains(" INFO ")).collect();
    assert!(log_lines.len() >= 2, "{err}");
    assert!(
        !err.contains('\u{1b}'),
        "no ANSI codes for journald: {err:?}"
    );
    println!(
        "service: sd_notify: READY=1, {} watchdog pings (period {watchdog_s} s, max gap {:.2} s), {} STATUS updates, STOPPING=1; {} INFO log lines",
        pings.len(),
        pings.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max),
        statuses.len(),
        log_lines.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
