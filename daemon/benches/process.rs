//! The whole `rheod` process on this host (no CAN here: `rheod demo --http`,
//! the service loop, store and endpoints of `rheod run` against simulated rigs
//! on an in-process bus): start-up time from exec to the ready line and to
//! the first `/readyz` 200, and peak RSS once each station has measured, for
//! the plain `rheod demo --http` (one Marsh, one helical station), for
//! four stations (two of each) on one bus, and for sixteen on four buses
//! (four interfaces of one `rheod`, and four `rheod` of one bus each).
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

const SIM_CONFIG: &str = include_str!("../../deploy/rheod-sim.toml");

/// deploy/rheod-sim.toml as it is: its Marsh and its helical station.
fn two_station_config(dir: &Path) -> std::path::PathBuf {
    let path = dir.join("rheod-two.toml");
    std::fs::write(&path, SIM_CONFIG).expect("write the config");
    path
}

/// deploy/rheod-sim.toml's Marsh station alone.
fn one_station_config(dir: &Path) -> std::path::PathBuf {
    let one = SIM_CONFIG
        .split("[[helical]]")
        .next()
        .expect("a [[marsh]] block before [[helical]]");
    let path = dir.join("rheod-one.toml");
    std::fs::write(&path, one).expect("write the config");
    path
}

/// deploy/rheod-sim.toml with its two stations, and each again in slots 2, 3.
fn four_station_config(dir: &Path) -> std::path::PathBuf {
    let text = SIM_CONFIG;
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

/// The four stations of [`four_station_config`] on each of four
/// interfaces (vcan0–vcan3: a bus addresses four slots), one `rheod`.
fn sixteen_station_config(dir: &Path) -> std::path::PathBuf {
    let four = std::fs::read_to_string(four_station_config(dir)).expect("read the config");
    let (head, first) = four
        .split_once("[[marsh]]")
        .expect("a [[marsh]] table after the file's keys");
    let stations = format!("[[marsh]]{first}");
    let mut text = head.to_string();
    for bus in 0..4 {
        // Each table gets its interface as its first key; each station a
        // name of its own.
        let mut block = stations
            .replace(
                "[[marsh]]",
                &format!("[[marsh]]\ninterface = \"vcan{bus}\""),
            )
            .replace(
                "[[helical]]",
                &format!("[[helical]]\ninterface = \"vcan{bus}\""),
            );
        for n in ["marsh-1", "marsh-2", "helical-1", "helical-2"] {
            block = block.replace(&format!("\"{n}\""), &format!("\"{n}-bus{bus}\""));
        }
        text.push_str(&block);
        text.push('\n');
    }
    let path = dir.join("rheod-sixteen.toml");
    std::fs::write(&path, text).expect("write the config");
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

fn measure(what: &str, config: Option<&Path>, dir: &Path, stations: usize) -> Cost {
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

    let mut cost = cycling(what, config, dir, stations, 1);
    cost.ready_ms = r;
    cost
}

/// [`measure`] for a config whose stations span `buses` interfaces.
fn measure_on(what: &str, config: &Path, dir: &Path, stations: usize, buses: usize) -> Cost {
    Cost {
        buses,
        ..measure(what, Some(config), dir, stations)
    }
}

/// `copies` processes of `config` at once (each its own bus, port and data
/// directory), once every station of each has measured and two more
/// minutes of cycling: their peak and resident RSS summed, and the CPU
/// they used in those two minutes (user + system, every thread) over the
/// wall time.
fn cycling(what: &str, config: Option<&Path>, dir: &Path, stations: usize, copies: usize) -> Cost {
    let procs: Vec<_> = (0..copies)
        .map(|i| {
            let (child, rx, _, _) = spawn(config, &dir.join(format!("rss-{what}-{i}")));
            wait_line(&rx, Duration::from_secs(60), |v| v["event"] == "ready");
            (child, rx)
        })
        .collect();
    // Since every process was ready.
    let t0 = Instant::now();
    for (_, rx) in &procs {
        let mut measured = std::collections::BTreeSet::new();
        while measured.len() < stations {
            let v = wait_line(rx, Duration::from_secs(300), |v| {
                v["record"] == "cycle" || v["record"] == "interval"
            });
            measured.insert(v["station"].as_str().unwrap_or("?").to_string());
        }
    }
    // Two more minutes of cycling: the store, the ring buffers and the HTTP
    // side have had their fill. (The line channels fill meanwhile: a few
    // hundred lines.)
    let cpu = |procs: &[(Child, mpsc::Receiver<String>)]| -> f64 {
        procs.iter().map(|(c, _)| cpu_s(c.id())).sum()
    };
    let (cpu0, wall0) = (cpu(&procs), Instant::now());
    std::thread::sleep(Duration::from_secs(120));
    let cpu_share = (cpu(&procs) - cpu0) / wall0.elapsed().as_secs_f64();
    let (mut peak_mib, mut rss_mib) = (0.0, 0.0);
    for (child, _) in &procs {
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
        peak_mib += kib("VmHWM:") / 1024.0;
        rss_mib += kib("VmRSS:") / 1024.0;
    }
    println!(
        "{what} ({copies} process{}, {} stations), after {:.0} s: peak RSS (VmHWM) \
         {peak_mib:.1} MiB, RSS {rss_mib:.1} MiB, CPU {:.2} % of one core over the last 120 s",
        if copies == 1 { "" } else { "es" },
        stations * copies,
        t0.elapsed().as_secs_f64(),
        cpu_share * 100.0
    );
    for (child, _) in procs {
        stop(child);
    }
    Cost {
        stations: stations * copies,
        buses: copies,
        processes: copies,
        ready_ms: f64::NAN,
        peak_mib,
        rss_mib,
        cpu_percent: cpu_share * 100.0,
    }
}

/// What one configuration cost.
struct Cost {
    stations: usize,
    /// CAN buses (interfaces).
    buses: usize,
    /// `rheod` processes.
    processes: usize,
    ready_ms: f64,
    peak_mib: f64,
    rss_mib: f64,
    cpu_percent: f64,
}

/// CPU seconds (user + system, all threads) process `pid` has used: fields
/// 14 and 15 of `/proc/PID/stat`, in clock ticks.
fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).expect("/proc stat");
    // The command name (field 2) is in parentheses and may hold spaces.
    let after = stat
        .rsplit_once(')')
        .map(|(_, r)| r)
        .expect("a (comm) field");
    let fields: Vec<&str> = after.split_whitespace().collect();
    // `after` starts at field 3 (state): utime is field 14, stime 15.
    let ticks = |i: usize| -> f64 { fields[i - 3].parse().expect("a tick count") };
    let hz = rustix::param::clock_ticks_per_second() as f64;
    (ticks(14) + ticks(15)) / hz
}

fn main() {
    let dir = std::env::temp_dir().join(format!("rheod-process-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    measure("rheod demo --http (2 stations)", None, &dir, 2);
    let costs = [
        measure("1 station", Some(&one_station_config(&dir)), &dir, 1),
        measure("2 stations", Some(&two_station_config(&dir)), &dir, 2),
        measure("4 stations", Some(&four_station_config(&dir)), &dir, 4),
        // Sixteen stations are four buses (a bus addresses four slots):
        // one `rheod` on the four interfaces, and then four `rheod`, one
        // per bus, all at once.
        measure_on(
            "16 stations, 4 buses, 1 rheod",
            &sixteen_station_config(&dir),
            &dir,
            16,
            4,
        ),
        cycling("16 stations", Some(&four_station_config(&dir)), &dir, 4, 4),
    ];
    let mut csv = String::from(
        "stations,buses,processes,ready_ms,peak_rss_mib,rss_mib,cpu_percent_of_one_core\n",
    );
    for c in &costs {
        csv.push_str(&format!(
            "{},{},{},{},{:.2},{:.2},{:.3}\n",
            c.stations,
            c.buses,
            c.processes,
            // Start-up is timed for one process only.
            if c.ready_ms.is_nan() {
                String::new()
            } else {
                format!("{:.1}", c.ready_ms)
            },
            c.peak_mib,
            c.rss_mib,
            c.cpu_percent
        ));
    }
    let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs");
    std::fs::write(docs.join("cost-stations.csv"), csv).expect("write docs/cost-stations.csv");
    std::fs::write(docs.join("cost-stations.svg"), chart(&costs))
        .expect("write docs/cost-stations.svg");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Two bar panels against the number of stations: CPU (% of one core) and
/// peak RSS (MiB), each bar labelled with its value.
fn chart(costs: &[Cost]) -> String {
    use std::fmt::Write;
    let (w, h) = (900.0, 320.0);
    let mut s = String::new();
    let _ = write!(
        s,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" \
         viewBox=\"0 0 {w} {h}\" font-family=\"sans-serif\" font-size=\"12\">\n\
         <rect width=\"{w}\" height=\"{h}\" fill=\"white\"/>\n\
         <text x=\"{}\" y=\"20\" text-anchor=\"middle\" font-size=\"14\">rheod demo --http \
         cost against stations (simulated rigs in-process, 120 s cycling)</text>\n",
        w / 2.0
    );
    /// A panel: its title, the value it draws and the value's unit.
    type Panel = (&'static str, fn(&Cost) -> f64, &'static str);
    let panels: [Panel; 2] = [
        ("CPU, % of one core", |c| c.cpu_percent, "%"),
        ("peak RSS, MiB", |c| c.peak_mib, " MiB"),
    ];
    for (p, (title, value, unit)) in panels.iter().enumerate() {
        let (ox, oy, pw, ph) = (50.0 + p as f64 * 430.0, 50.0, 380.0, 200.0);
        let top = costs.iter().map(value).fold(0.0, f64::max).max(1e-9) * 1.25;
        let _ = write!(
            s,
            "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{title}</text>\n\
             <line x1=\"{ox}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"black\"/>\n\
             <line x1=\"{ox}\" y1=\"{oy}\" x2=\"{ox}\" y2=\"{}\" stroke=\"black\"/>\n",
            ox + pw / 2.0,
            oy - 8.0,
            oy + ph,
            ox + pw,
            oy + ph,
            oy + ph
        );
        let bw = pw / costs.len() as f64;
        for (i, c) in costs.iter().enumerate() {
            let v = value(c);
            let bh = ph * v / top;
            let x = ox + bw * (i as f64 + 0.2);
            let _ = write!(
                s,
                "<rect x=\"{x:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{bh:.1}\" fill=\"#4a7ab5\"/>\n\
                 <text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{v:.2}{unit}</text>\n\
                 <text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{} station{}</text>\n\
                 <text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"10\">{}</text>\n\
                 <text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"10\">{}</text>\n",
                oy + ph - bh,
                bw * 0.6,
                x + bw * 0.3,
                oy + ph - bh - 4.0,
                x + bw * 0.3,
                oy + ph + 16.0,
                c.stations,
                if c.stations == 1 { "" } else { "s" },
                x + bw * 0.3,
                oy + ph + 30.0,
                if c.buses == 1 {
                    "one bus".to_string()
                } else {
                    format!("{} buses", c.buses)
                },
                x + bw * 0.3,
                oy + ph + 42.0,
                if c.processes == 1 {
                    "one rheod".to_string()
                } else {
                    format!("{} rheod", c.processes)
                }
            );
        }
    }
    s.push_str("</svg>\n");
    s
}
