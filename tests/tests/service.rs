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
use rheod::config::RunConfigExt as _;
use rheod::service::store::{open_reader, query, Entry, Query};
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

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

/// A bus endpoint that stamps frames: the plant's side notes when each
/// frame went on the bus, the station's side how long it waited there
/// before the loop took it (the loop's input latency: a frame-triggered
/// valve command leaves in the same turn), and when each valve command left.
struct Stamped {
    inner: transport::MemoryEndpoint,
    plant: bool,
    stamps: Arc<Mutex<Stamps>>,
}

#[derive(Default)]
struct Stamps {
    on_bus: std::collections::VecDeque<Instant>,
    waits: Vec<Duration>,
    valve_commands: usize,
    unmatched: usize,
}

impl transport::Transport for Stamped {
    async fn recv(&mut self) -> Result<transport::BusEvent, transport::TransportError> {
        let ev = self.inner.recv().await?;
        if !self.plant {
            if let transport::BusEvent::Frame(..) = ev {
                let mut s = self.stamps.lock().unwrap();
                match s.on_bus.pop_front() {
                    Some(t) => s.waits.push(t.elapsed()),
                    None => s.unmatched += 1,
                }
            }
        }
        Ok(ev)
    }

    async fn send(&mut self, frame: &protocol::CanFrame) -> Result<(), transport::TransportError> {
        {
            let mut s = self.stamps.lock().unwrap();
            if self.plant {
                s.on_bus.push_back(Instant::now());
            } else if matches!(
                protocol::Message::decode(frame),
                Ok(protocol::Message::Command {
                    command: protocol::Command::Valve(_),
                    ..
                })
            ) {
                s.valve_commands += 1;
            }
        }
        self.inner.send(frame).await
    }

    fn stats(&self) -> transport::TransportStats {
        self.inner.stats()
    }
}

/// A `Write` the test reads while the store writer writes.
#[derive(Clone, Default)]
struct Out(Arc<Mutex<Vec<u8>>>);

impl std::io::Write for Out {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Out {
    fn lines(&self) -> Vec<Value> {
        String::from_utf8_lossy(&self.0.lock().unwrap())
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    }
}

fn http_get(addr: std::net::SocketAddr, path: &str) -> String {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut text = String::new();
    let _ = s.read_to_string(&mut text);
    text
}

/// What one run of the service against the in-process rig gave.
struct PipelineRun {
    waits: Vec<Duration>,
    valve_commands: usize,
    timer_late_max_s: f64,
    lines: Vec<Value>,
    phases_before_stop: usize,
}

/// The service (`run_service` with its store writer, HTTP on) driving the
/// quick-oil Marsh station against the simulated plant, the plant on a
/// thread of its own as real instruments are; every commit takes
/// `commit_delay` longer. Runs until the first cycle is published, then
/// shuts down as on SIGTERM.
fn run_pipeline(name: &str, commit_delay: Duration) -> PipelineRun {
    let dir = std::env::temp_dir().join(format!("rheod-pipeline-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/rheod-sim.toml");
    let mut cfg = rheod::run::RunConfig::load(Path::new(path)).unwrap();
    cfg.helical.clear();
    cfg.http.bind = Some("127.0.0.1:0".parse().unwrap());
    cfg.data_dir = Some(dir.clone());
    let scene = device_sim::Scene::load("quick-oil").unwrap();
    let set = cfg.stations(Duration::ZERO).unwrap();
    let slot = set.stations()[0].slot();
    let bus = transport::MemoryBus::new();
    let stamps = Arc::new(Mutex::new(Stamps::default()));
    let plant_ep = Stamped {
        inner: bus.endpoint(&[transport::Filter::slot(slot), transport::Filter::NMT]),
        plant: true,
        stamps: stamps.clone(),
    };
    let station_ep = Stamped {
        inner: bus.endpoint(&rheod::run::receive_filters(&set)),
        plant: false,
        stamps: stamps.clone(),
    };
    let (stop_tx, stop_rx) = std::sync::mpsc::channel::<()>();
    let plant = device_sim::Plant::new(&scene, &[slot]);
    let plant_thread = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(device_sim::live::run_plant(
            plant,
            plant_ep,
            async move {
                while stop_rx.try_recv().is_err() {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            },
            || {},
        ))
        .map(|_| ())
    });
    let mut store = rheod::service::store::Store::open(&dir, &cfg.store).unwrap();
    store.set_commit_delay(commit_delay);
    let out = Out::default();
    let watch = out.clone();
    let addr = Arc::new(Mutex::new(None));
    let addr_w = addr.clone();
    let timer_late_max_s = Arc::new(Mutex::new(f64::NAN));
    let late_w = timer_late_max_s.clone();
    let phases_before_stop = Arc::new(Mutex::new(0));
    let phases_w = phases_before_stop.clone();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let t0 = Instant::now();
    let summary = rt
        .block_on(rheod::service::run_service_with_store(
            &cfg,
            store,
            set,
            rheod::run::Buses::one("vcan0", station_ep),
            rheod::run::RunOptions {
                start: true,
                ..Default::default()
            },
            async move {
                loop {
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    let lines = watch.lines();
                    if lines.iter().any(|v| v["record"] == "cycle") {
                        break;
                    }
                    assert!(
                        t0.elapsed() < Duration::from_secs(180),
                        "no cycle published in 180 s: {lines:?}"
                    );
                }
                // The loop's own account of its timers, just before the stop.
                tokio::time::sleep(Duration::from_millis(1100)).await;
                let a = addr_w.lock().unwrap().unwrap();
                let metrics = tokio::task::spawn_blocking(move || http_get(a, "/metrics"))
                    .await
                    .unwrap();
                let max = metrics
                    .lines()
                    .find_map(|l| l.strip_prefix("rheod_timer_lateness_max_seconds "))
                    .and_then(|v| v.trim().parse().ok())
                    .unwrap_or_else(|| panic!("no timer lateness in {metrics}"));
                *late_w.lock().unwrap() = max;
                *phases_w.lock().unwrap() = watch
                    .lines()
                    .iter()
                    .filter(|v| v["event"] == "phase")
                    .count();
            },
            out.clone(),
            move |a| *addr.lock().unwrap() = Some(a),
        ))
        .unwrap();
    let _ = stop_tx.send(());
    plant_thread.join().unwrap().unwrap();
    assert!(summary.records >= 1, "{summary:?}");
    let s = stamps.lock().unwrap();
    assert_eq!(s.unmatched, 0, "every frame the loop took was stamped");
    let lines = out.lines();
    let _ = std::fs::remove_dir_all(&dir);
    let late = *timer_late_max_s.lock().unwrap();
    let phases = *phases_before_stop.lock().unwrap();
    PipelineRun {
        waits: s.waits.clone(),
        valve_commands: s.valve_commands,
        timer_late_max_s: late,
        lines,
        phases_before_stop: phases,
    }
}

fn quantile(v: &[Duration], q: f64) -> Duration {
    let mut v = v.to_vec();
    v.sort();
    v[((v.len() - 1) as f64 * q) as usize]
}

/// Issue 14: the loop hands its reports to the store writer and never waits
/// for a commit. With every commit taking 2 s longer (a slow disk), the
/// cycle runs as on a fast disk: frames are taken and valve commands leave
/// within the usual latency (far under the commit time), the first cycle is
/// measured, and every report is committed, published after its commit,
/// in order, by shutdown.
#[test]
fn a_slow_store_holds_up_no_frame_and_no_valve_command() {
    let fast = run_pipeline("fast", Duration::ZERO);
    let slow = run_pipeline("slow", Duration::from_secs(2));
    for (what, r) in [("fast", &fast), ("slow", &slow)] {
        println!(
            "service: {what} store: {} frames taken, wait p50 {:.2} ms, p99 {:.2} ms, max {:.1} ms; \
             timer lateness max {:.1} ms; {} valve commands; {} phase lines published before the stop",
            r.waits.len(),
            quantile(&r.waits, 0.5).as_secs_f64() * 1e3,
            quantile(&r.waits, 0.99).as_secs_f64() * 1e3,
            quantile(&r.waits, 1.0).as_secs_f64() * 1e3,
            r.timer_late_max_s * 1e3,
            r.valve_commands,
            r.phases_before_stop,
        );
        assert!(r.valve_commands >= 4, "{what}: the cycle moved its valves");
        // Published: every line has its id, ids increase, nothing twice.
        let ids: Vec<i64> = r.lines.iter().filter_map(|v| v["id"].as_i64()).collect();
        assert!(ids.windows(2).all(|w| w[0] < w[1]), "{what}: {ids:?}");
        assert!(
            !r.lines.iter().any(|v| v["event"] == "unstored"),
            "{what}: everything committed"
        );
        let last = r.lines.iter().rev().find(|v| v["event"] == "phase");
        assert_eq!(
            last.map(|v| v["to"].clone()),
            Some(Value::from("idle")),
            "{what}: the stop's safe state is committed and published too"
        );
    }
    // Far under the 2 s a commit takes: the loop did not wait for one.
    let max_wait = quantile(&slow.waits, 1.0);
    assert!(
        max_wait < Duration::from_millis(1000),
        "a frame waited {max_wait:?} for the loop behind a 2 s commit"
    );
    assert!(
        slow.timer_late_max_s < 1.0,
        "a timer ran {} s late behind a 2 s commit",
        slow.timer_late_max_s
    );
}

/// `rheod demo --http` on `dir` with the shipped sim config plus `store`
/// lines in its `[store]` table; returns it with its HTTP address.
fn demo_with_store(dir: &Path, store: &str) -> (Proc, std::net::SocketAddr) {
    std::fs::create_dir_all(dir).unwrap();
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/rheod-sim.toml");
    let text = std::fs::read_to_string(path).unwrap().replacen(
        "[store]\n",
        &format!("[store]\n{store}\n"),
        1,
    );
    let cfg = dir.join("rheod.toml");
    std::fs::write(&cfg, text).unwrap();
    let p = Proc::spawn(
        "rheod demo",
        Command::new(bin("rheod"))
            .args(["demo", "--http", "127.0.0.1:0", "--config"])
            .arg(&cfg)
            .arg("--data-dir")
            .arg(dir.join("data"))
            .env("RUST_LOG", "info"),
    );
    let addr = p.http_addr();
    (p, addr)
}

fn status_code(response: &str) -> u16 {
    response
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("no status: {response}"))
}

/// Issue 14: SIGTERM while the store cannot write (the disk full) dropped
/// the reports waiting in memory. Now each one is written to stdout as an
/// `unstored` line, in order, and counted on stderr; none is lost.
#[test]
fn sigterm_with_the_store_full_writes_out_every_waiting_report() {
    let dir = std::env::temp_dir().join(format!("rheod-full-term-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (mut p, _addr) = demo_with_store(&dir, "min_free_bytes = 9000000000000000000");
    p.wait_for("the store fault", Duration::from_secs(120), |v| {
        v["event"] == "store" && v["full"] == true
    });
    // Let the stations report a few more phases into the wait queue.
    std::thread::sleep(Duration::from_secs(3));
    assert!(p.stop("-TERM").success(), "SIGTERM ends cleanly");
    drain(&p);
    let lines = p.json();
    assert!(p.reported().is_empty(), "nothing could be committed");
    let unstored: Vec<&Value> = lines.iter().filter(|v| v["event"] == "unstored").collect();
    assert!(unstored.len() >= 4, "{lines:?}");
    assert_eq!(
        unstored[0]["record"]["event"], "ready",
        "in order, from the first"
    );
    assert!(unstored.iter().all(|v| v["reason"]
        .as_str()
        .is_some_and(|r| r.contains("store full"))));
    for station in ["marsh-1", "helical-1"] {
        let last = unstored
            .iter()
            .rev()
            .find(|v| v["record"]["event"] == "phase" && v["record"]["station"] == station);
        assert_eq!(
            last.map(|v| v["record"]["to"].clone()),
            Some(Value::from("idle")),
            "the stop's own reports are among them: {station}"
        );
    }
    let err = p.stderr.lock().unwrap().clone();
    let said = format!("rheod: {} report(s) could not be stored", unstored.len());
    assert!(err.contains(&said), "{said:?} in {err}");
    println!(
        "service: SIGTERM on a full store: {} waiting reports written out as unstored lines, none lost",
        unstored.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Issue 14: 8 KB of garbage in the middle of the database. The service
/// used to start on it, say ready, and append to the damaged file. Now the
/// damage is found at open: the file is kept aside untouched, a fresh
/// database takes the records, and the service says store fault
/// (`/readyz` 503, `rheod_store_fault 1`) until it is restarted.
#[test]
fn a_damaged_database_is_kept_aside_and_the_service_says_store_fault() {
    use rheod::service::store::{NewEntry, Store, FILE_NAME, MAX_BATCH};
    let dir = std::env::temp_dir().join(format!("rheod-corrupt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let data = dir.join("data");
    let mut s = Store::open(&data, &Default::default()).unwrap();
    let body = format!("{{\"pad\":\"{}\"}}", "y".repeat(300));
    let rows: Vec<NewEntry<'_>> = (0..3000)
        .map(|i| NewEntry {
            unix_s: 1e9 + i as f64,
            station: "marsh-1",
            kind: "cycle",
            body: &body,
        })
        .collect();
    for chunk in rows.chunks(MAX_BATCH) {
        s.append_batch(chunk).unwrap();
    }
    drop(s);
    let db = data.join(FILE_NAME);
    let mut bytes = std::fs::read(&db).unwrap();
    let mid = bytes.len() / 2 / 4096 * 4096;
    for (i, b) in bytes[mid..mid + 8192].iter_mut().enumerate() {
        *b = (i as u8).wrapping_mul(91) ^ 0x3C;
    }
    std::fs::write(&db, &bytes).unwrap();

    let (mut p, addr) = demo_with_store(&dir, "");
    p.wait_for("ready", Duration::from_secs(120), |v| v["event"] == "ready");
    p.wait_for("a phase committed", Duration::from_secs(60), |v| {
        v["event"] == "phase" && v["id"].is_i64()
    });
    let ready = http_get(addr, "/readyz");
    assert_eq!(status_code(&ready), 503, "{ready}");
    assert!(ready.contains("kept as"), "{ready}");
    let metrics = http_get(addr, "/metrics");
    assert!(
        metrics.lines().any(|l| l == "rheod_store_fault 1"),
        "{metrics}"
    );
    let m = http_get(addr, "/measurements");
    assert_eq!(status_code(&m), 200, "the fresh database answers: {m}");
    let aside: Vec<std::path::PathBuf> = std::fs::read_dir(&data)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy().into_owned();
            n.starts_with("rheod.sqlite.corrupt-") && !n.ends_with("-wal") && !n.ends_with("-shm")
        })
        .collect();
    assert_eq!(aside.len(), 1, "{aside:?}");
    assert_eq!(std::fs::read(&aside[0]).unwrap(), bytes, "kept untouched");
    let fault = p
        .json()
        .into_iter()
        .find(|v| v["event"] == "store" && v["corrupt"] == true)
        .expect("the move is reported on stdout");
    assert!(
        fault["message"]
            .as_str()
            .is_some_and(|m| m.contains(&aside[0].display().to_string())),
        "{fault}"
    );
    assert!(p.stop("-TERM").success());
    assert_eq!(std::fs::read(&aside[0]).unwrap(), bytes, "still untouched");
    let conn = open_reader(&data).unwrap();
    let fresh = query(
        &conn,
        &Query {
            limit: 100_000,
            ..Query::default()
        },
    )
    .unwrap();
    assert!(
        !fresh.is_empty() && fresh.len() < 3000,
        "{} in the fresh file",
        fresh.len()
    );
    println!(
        "service: a damaged database ({} bytes, 8 KB of garbage at {mid}): kept as {}, {} new entries in a fresh one, /readyz 503",
        bytes.len(),
        aside[0].display(),
        fresh.len()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
