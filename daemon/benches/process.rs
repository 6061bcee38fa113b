//! The whole `rheod` process on this host (no CAN here: `rheod demo --http`,
//! the service loop, store and endpoints of `rheod run` against simulated rigs
//! on an in-process bus): start-up time from exec to the ready line and to
//! the first `/readyz` 200, and peak RSS once each station has measured, for
//! the plain `rheod demo --http` (one Marsh, one helical station) and for
//! four stations (two of each).
//! The simulated rigs run in the same process, so the RSS is an upper bound
//! of `rheod run`'s; the VM test `four_stations_start_up_time_and_peak_rss`
//! measures `rheod run` itself over vcan.
//!
//! `cargo bench -p rheod --bench process`

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

const RHEOD: &str = env!("CARGO_BIN_EXE_rheod");

/// deploy/rheod-sim.toml with its two stations, and each again in slots 2, 3.
fn four_station_config(dir: &Path) -> std::path::PathBuf {
    let text = include_str!("../../deploy/rheod-sim.toml");
    let marsh = text
        .split("[[marsh]]")
        .nth(1)
        .and_then(|b| b.split("[[helical]]").next())
        .expect("a [[marsh]] block before [[helical]]");
    let helical = text
        .split("[[helical]]")
        .nth(1)
        .expect("a [[helical]] block");
    let four = format!(
        "{text}\n[[marsh]]{}\n[[helical]]{}",
        marsh
            .replace("\"marsh-1\"", "\"marsh-2\"")
            .replace("slot = 0", "slot = 2"),
        helical
            .replace("\"helical-1\"", "\"helical-2\"")
            .replace("slot = 1", "slot = 3")
    );
    let path = dir.join("rheod-four.toml");
    std::fs::write(&path, four).expect("write the config");
    path
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// Start rheod; returns the child and a channel of its stdout lines.
fn spawn(config: Option<&Path>, data: &Path) -> (Child, mpsc::Receiver<String>, Instant, u16) {
    let port = free_port();
    let mut cmd = Command::new(RHEOD);
    cmd.args(["demo", "--http", &format!("127.0.0.1:{port}")]);
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    let t0 = Instant::now();
    let mut child = cmd
        .arg("--data-dir")
        .arg(data)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn rheod");
    let out = child.stdout.take().expect("piped stdout");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(out).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    (child, rx, t0, port)
}

/// Poll `GET /readyz` until it answers 200; the time since `t0`.
fn readyz(port: u16, t0: Instant, limit: Duration) -> Duration {
    use std::io::{Read, Write};
    loop {
        if let Ok(mut s) = std::net::TcpStream::connect(("127.0.0.1", port)) {
            let _ = s.set_read_timeout(Some(Duration::from_secs(5)));
            let req = format!(
                "GET /readyz HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nConnection: close\r\n\r\n"
            );
            let mut head = [0u8; 12];
            if s.write_all(req.as_bytes()).is_ok()
                && s.read_exact(&mut head).is_ok()
                && head.ends_with(b"200")
            {
                return t0.elapsed();
            }
        }
        assert!(t0.elapsed() < limit, "/readyz never answered 200");
        std::thread::sleep(Duration::from_millis(2));
    }
}

fn wait_line(
    rx: &mpsc::Receiver<String>,
    limit: Duration,
    pred: impl Fn(&serde_json::Value) -> bool,
) -> serde_json::Value {
    let end = Instant::now() + limit;
    loop {
        let left = end.saturating_duration_since(Instant::now());
        let line = rx
            .recv_timeout(left)
            .expect("rheod printed the line in time");
        if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line) {
            if pred(&v) {
                return v;
            }
        }
    }
}

fn stop(mut child: Child) {
    let _ = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let _ = child.wait();
}

fn median_ms(mut v: Vec<f64>) -> (f64, f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2] * 1e3, v[0] * 1e3, v[v.len() - 1] * 1e3)
}

fn measure(what: &str, config: Option<&Path>, dir: &Path, stations: usize) {
    let (mut lines, mut ready) = (Vec::new(), Vec::new());
    for i in 0..7 {
        let data = dir.join(format!("start-{what}-{i}"));
        let (child, rx, t0, port) = spawn(config, &data);
        wait_line(&rx, Duration::from_secs(60), |v| v["event"] == "ready");
        lines.push(t0.elapsed().as_secs_f64());
        ready.push(readyz(port, t0, Duration::from_secs(60)).as_secs_f64());
        stop(child);
    }
    let (l, l0, l1) = median_ms(lines);
    let (r, r0, r1) = median_ms(ready);
    println!(
        "start-up, {what}: exec to ready line median {l:.1} ms (min {l0:.1}, max {l1:.1}); \
         to /readyz 200 median {r:.1} ms (min {r0:.1}, max {r1:.1}); 7 runs"
    );

    let (child, rx, t0, _) = spawn(config, &dir.join(format!("rss-{what}")));
    wait_line(&rx, Duration::from_secs(60), |v| v["event"] == "ready");
    let mut measured = std::collections::BTreeSet::new();
    while measured.len() < stations {
        let v = wait_line(&rx, Duration::from_secs(300), |v| {
            v["record"] == "cycle" || v["record"] == "interval"
        });
        measured.insert(v["station"].as_str().unwrap_or("?").to_string());
    }
    // Two more minutes of cycling: the store, the ring buffers and the HTTP
    // side have had their fill.
    std::thread::sleep(Duration::from_secs(120));
    let status =
        std::fs::read_to_string(format!("/proc/{}/status", child.id())).expect("/proc status");
    let kib = |key: &str| -> f64 {
        status
            .lines()
            .find_map(|l| l.strip_prefix(key))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse::<f64>().ok())
            .expect("a VmHWM/VmRSS line")
    };
    println!(
        "{what} ({}), after {:.0} s: peak RSS (VmHWM) {:.1} MiB, RSS {:.1} MiB",
        measured.into_iter().collect::<Vec<_>>().join(", "),
        t0.elapsed().as_secs_f64(),
        kib("VmHWM:") / 1024.0,
        kib("VmRSS:") / 1024.0
    );
    stop(child);
}

fn main() {
    let dir = std::env::temp_dir().join(format!("rheod-process-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let config = four_station_config(&dir);
    measure("rheod demo --http (2 stations)", None, &dir, 2);
    measure("4 stations", Some(&config), &dir, 4);
    let _ = std::fs::remove_dir_all(&dir);
}
