//! The HTTP endpoints of the running service, from outside: `rheod demo
//! --http 127.0.0.1:0` (the same service as `rheod run`, against the
//! simulated rig), asked with plain HTTP/1.1 over a socket, the metrics
//! checked by Prometheus's own `promtool`, and the status page rendered by
//! headless Chromium (a screenshot goes to the artefacts).
//!
//! `promtool` (Debian `prometheus`) and `chromium` are external tools: a
//! test without them says `SKIPPED` and passes, unless
//! `RHEO_REQUIRE_TOOLS=1` (set by `.ci/run`), where a missing tool fails.
//! `RHEO_ARTEFACTS` is where the screenshot goes (default: the temp dir).

mod common;

use common::{bin, report, Proc};
use serde_json::Value;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// The control token of `deploy/rheod-sim.toml`, which the demo runs.
const TOKEN: &str = "sim-rig-control-token";

struct Demo {
    proc: Proc,
    addr: SocketAddr,
    dir: PathBuf,
}

impl Drop for Demo {
    fn drop(&mut self) {
        let _ = self.proc.child.kill();
        let _ = self.proc.child.wait();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn demo(tag: &str) -> Demo {
    demo_with(tag, None, |_| {})
}

/// The demo with `config` (default: the demo's own), on a data directory
/// that `prepare` fills first.
fn demo_with(tag: &str, config: Option<&str>, prepare: impl FnOnce(&std::path::Path)) -> Demo {
    let dir = std::env::temp_dir().join(format!("rheod-http-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    prepare(&dir);
    let mut cmd = Command::new(bin("rheod"));
    cmd.args(["demo", "--http", "127.0.0.1:0", "--data-dir"])
        .arg(&dir);
    if let Some(text) = config {
        let path = dir.join("rheod.toml");
        std::fs::write(&path, text).unwrap();
        cmd.arg("--config").arg(path);
    }
    let mut proc = Proc::spawn("rheod demo", &mut cmd);
    proc.wait_for("ready", Duration::from_secs(120), |v| v["event"] == "ready");
    let t0 = Instant::now();
    let addr = loop {
        let err = proc.stderr.lock().unwrap().clone();
        if let Some(a) = err
            .split("http://")
            .nth(1)
            .and_then(|r| r.split('/').next())
            .and_then(|a| a.parse().ok())
        {
            break a;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "no address: {err}");
        std::thread::sleep(Duration::from_millis(50));
    };
    Demo { proc, addr, dir }
}

struct Response {
    code: u16,
    headers: String,
    body: String,
}

impl Response {
    fn header(&self, name: &str) -> Option<String> {
        self.headers.lines().find_map(|l| {
            let (k, v) = l.split_once(':')?;
            k.trim()
                .eq_ignore_ascii_case(name)
                .then(|| v.trim().to_string())
        })
    }

    fn json(&self) -> Value {
        serde_json::from_str(&self.body).unwrap_or_else(|e| panic!("not JSON ({e}): {}", self.body))
    }
}

/// One HTTP/1.1 request with `Connection: close`; the body de-chunked.
fn request(addr: SocketAddr, method: &str, path: &str, headers: &[(&str, &str)]) -> Response {
    request_to(addr, &addr.to_string(), method, path, headers)
}

/// [`request`] with `Host: host`.
fn request_to(
    addr: SocketAddr,
    host: &str,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
) -> Response {
    let mut s = TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\nContent-Length: 0\r\n"
    );
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    s.write_all(req.as_bytes()).unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).unwrap();
    let text = String::from_utf8(raw).expect("UTF-8 response");
    let (head, body) = text.split_once("\r\n\r\n").expect("a header block");
    let (status, headers) = head.split_once("\r\n").unwrap_or((head, ""));
    let code = status
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .expect("status");
    let mut r = Response {
        code,
        headers: headers.to_string(),
        body: body.to_string(),
    };
    if r.header("transfer-encoding")
        .is_some_and(|t| t.contains("chunked"))
    {
        let mut out = String::new();
        let mut rest = r.body.as_str();
        while let Some((size, tail)) = rest.split_once("\r\n") {
            let n = usize::from_str_radix(size.trim(), 16).expect("chunk size");
            if n == 0 {
                break;
            }
            out.push_str(&tail[..n]);
            rest = &tail[n + 2..];
        }
        r.body = out;
    }
    r
}

fn get(addr: SocketAddr, path: &str) -> Response {
    request(addr, "GET", path, &[])
}

/// Whether the external `tool` can run; `None` (after saying so) to skip.
fn tool(name: &str, version_arg: &str) -> Option<()> {
    let ok = Command::new(name)
        .arg(version_arg)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if ok {
        return Some(());
    }
    if std::env::var("RHEO_REQUIRE_TOOLS").is_ok_and(|v| v == "1") {
        panic!("{name} is required (RHEO_REQUIRE_TOOLS=1) but does not run");
    }
    report(&format!("http: {name} not installed: that check SKIPPED"));
    None
}

fn station<'a>(status: &'a Value, name: &str) -> &'a Value {
    status["stations"]
        .as_array()
        .and_then(|a| a.iter().find(|s| s["name"] == name))
        .unwrap_or_else(|| panic!("no {name} in {status}"))
}

/// Poll `/status` until `pred` holds.
fn wait_status(
    addr: SocketAddr,
    what: &str,
    limit: Duration,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    let t0 = Instant::now();
    loop {
        let st = get(addr, "/status").json();
        if pred(&st) {
            return st;
        }
        assert!(t0.elapsed() < limit, "no {what} within {limit:?}: {st}");
        std::thread::sleep(Duration::from_millis(300));
    }
}

/// Collect `/events` (server-sent events) on a thread: `(event, id, data)`.
/// `/status` once both stations of the demo have measured at least once.
fn wait_each_station_measured(addr: SocketAddr) -> Value {
    wait_status(
        addr,
        "a measurement of each station",
        Duration::from_secs(120),
        |st| {
            ["marsh-1", "helical-1"]
                .iter()
                .all(|n| station(st, n)["measurements"].as_u64() >= Some(1))
        },
    )
}

fn subscribe(addr: SocketAddr) -> std::sync::mpsc::Receiver<(String, i64, String)> {
    let (tx, rx) = std::sync::mpsc::channel();
    let mut s = TcpStream::connect(addr).expect("connect");
    s.write_all(
        format!("GET /events HTTP/1.1\r\nHost: {addr}\r\nAccept: text/event-stream\r\n\r\n")
            .as_bytes(),
    )
    .unwrap();
    std::thread::spawn(move || {
        let (mut event, mut id) = (String::new(), 0);
        for line in BufReader::new(s).lines().map_while(Result::ok) {
            // Chunk-size lines and blank lines carry no field.
            if let Some(e) = line.strip_prefix("event: ").or(line.strip_prefix("event:")) {
                event = e.to_string();
            } else if let Some(i) = line.strip_prefix("id: ").or(line.strip_prefix("id:")) {
                id = i.trim().parse().unwrap_or(0);
            } else if let Some(d) = line.strip_prefix("data: ").or(line.strip_prefix("data:")) {
                if tx.send((event.clone(), id, d.to_string())).is_err() {
                    return;
                }
            }
        }
    });
    rx
}

#[test]
fn the_endpoints_of_a_cycling_station() {
    let d = demo("endpoints");
    let addr = d.addr;
    let events = subscribe(addr);

    assert_eq!(get(addr, "/healthz").code, 200);
    assert_eq!(get(addr, "/readyz").code, 200);

    // Both stations measure; /status has what the issue lists.
    let st = wait_each_station_measured(addr);
    for name in ["marsh-1", "helical-1"] {
        let s = station(&st, name);
        assert!(s["phase"].is_string(), "{s}");
        assert!(
            s["time_in_phase_s"].as_f64().is_some_and(|t| t >= 0.0),
            "{s}"
        );
        assert!(
            s["active_faults"].as_array().is_some_and(Vec::is_empty),
            "{s}"
        );
        assert!(s["last_measurement"].is_object(), "{s}");
        assert!(s["last_measurement_age_s"].as_f64().is_some(), "{s}");
        let readings = s["readings"].as_object().expect("readings");
        assert!(!readings.is_empty(), "{s}");
        for (tag, r) in readings {
            assert!(r["age_s"].as_f64().is_some_and(|a| a < 30.0), "{tag}: {r}");
        }
        assert!(
            s["last_mud_report"]["apparent_viscosity_cp"]
                .as_f64()
                .is_some(),
            "{s}"
        );
    }
    // The Marsh station's instruments by their Fig. 2.1 numbers.
    let marsh = station(&st, "marsh-1");
    for tag in ["PG11", "FM9", "LT14", "EV6", "CP12"] {
        assert!(marsh["readings"].get(tag).is_some(), "{tag} in {marsh}");
    }
    let phase_before = marsh["phase"].clone();
    let t_before = marsh["time_in_phase_s"].as_f64().unwrap();
    std::thread::sleep(Duration::from_secs(3));
    let marsh_now = station(&get(addr, "/status").json(), "marsh-1").clone();
    assert!(
        marsh_now["phase"] != phase_before
            || marsh_now["time_in_phase_s"].as_f64().unwrap() > t_before + 2.0,
        "the station cycles: {phase_before} {t_before} → {marsh_now}"
    );

    // Measurements as JSON, filtered, and as CSV two ways.
    let m = get(addr, "/measurements?station=marsh-1&limit=5");
    assert_eq!(m.code, 200);
    let arr = m.json();
    let arr = arr.as_array().expect("an array");
    assert!(!arr.is_empty());
    for r in arr {
        assert_eq!(r["station"], "marsh-1");
        assert_eq!(r["record"], "cycle");
        assert!(
            r["viscosity_pa_s"]
                .as_f64()
                .is_some_and(|v| (v - 0.02).abs() < 0.002),
            "{r}"
        );
    }
    let future = get(addr, "/measurements?since=4102444800");
    assert_eq!(future.json(), serde_json::json!([]));
    let csv = request(
        addr,
        "GET",
        "/measurements?limit=50",
        &[("Accept", "text/csv")],
    );
    assert_eq!(csv.code, 200);
    assert!(csv
        .header("content-type")
        .is_some_and(|c| c.starts_with("text/csv")));
    let csv2 = get(addr, "/measurements.csv?limit=50");
    let header = "id,time_utc,unix_s,station,kind,viscosity_pa_s";
    assert!(
        csv.body.starts_with(header) && csv2.body.starts_with(header),
        "{}",
        csv.body
    );
    let rows = csv.body.lines().count() - 1;
    assert!(rows >= 2, "{}", csv.body);
    for bad in [
        "/measurements?limit=0",
        "/measurements?since=soon",
        "/measurements?format=xml",
        "/measurements?colour=red",
    ] {
        let r = get(addr, bad);
        assert_eq!(r.code, 400, "{bad}: {} {}", r.code, r.body);
    }

    // Metrics, checked by Prometheus's own linter.
    let metrics = get(addr, "/metrics");
    assert_eq!(metrics.code, 200);
    assert!(metrics
        .header("content-type")
        .is_some_and(|c| c.starts_with("text/plain")));
    for family in [
        "rheod_measurements_total",
        "rheod_faults_total",
        "rheod_compute_seconds",
        "rheod_reading",
        "rheod_bus_",
    ] {
        assert!(metrics.body.contains(family), "{family} in /metrics");
    }
    assert!(
        metrics.body.lines().any(
            |l| l.starts_with("rheod_measurements_total{station=\"marsh-1\"") && !l.ends_with(" 0")
        ),
        "{}",
        metrics.body
    );
    if tool("promtool", "--version").is_some() {
        let mut p = Command::new("promtool")
            .args(["check", "metrics"])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        p.stdin
            .take()
            .unwrap()
            .write_all(metrics.body.as_bytes())
            .unwrap();
        let out = p.wait_with_output().unwrap();
        let said = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            out.status.success() && said.trim().is_empty(),
            "promtool check metrics: {said}"
        );
        println!(
            "http: promtool check metrics: clean ({} lines)",
            metrics.body.lines().count()
        );
    }

    // Control: refused without the token, applied and stored with it.
    let path = "/stations/marsh-1/abort";
    assert_eq!(request(addr, "POST", path, &[]).code, 401);
    let wrong = request(
        addr,
        "POST",
        path,
        &[("Authorization", "Bearer not-the-token-at-all")],
    );
    assert_eq!(wrong.code, 401);
    assert!(wrong.header("www-authenticate").is_some());
    let bearer = format!("Bearer {TOKEN}");
    let auth = [("Authorization", bearer.as_str())];
    assert_eq!(
        request(addr, "POST", "/stations/nope/abort", &auth).code,
        404
    );
    assert_eq!(
        request(addr, "POST", "/stations/marsh-1/explode", &auth).code,
        404
    );
    let ok = request(addr, "POST", path, &auth);
    assert_eq!(ok.code, 200, "{}", ok.body);
    wait_status(
        addr,
        "marsh-1 idle after abort",
        Duration::from_secs(10),
        |st| station(st, "marsh-1")["phase"] == "idle",
    );
    let ok = request(addr, "POST", "/stations/marsh-1/start", &auth);
    assert_eq!(ok.code, 200, "{}", ok.body);
    wait_status(
        addr,
        "marsh-1 cycling again",
        Duration::from_secs(10),
        |st| station(st, "marsh-1")["phase"] != "idle",
    );

    // The events stream saw phases, measurements and the two control actions.
    let t0 = Instant::now();
    let mut seen: Vec<(String, i64, String)> = Vec::new();
    while t0.elapsed() < Duration::from_secs(10) {
        match events.recv_timeout(Duration::from_millis(200)) {
            Ok(e) => seen.push(e),
            Err(_) if seen.iter().filter(|e| e.0 == "control").count() >= 2 => break,
            Err(_) => {}
        }
    }
    let kinds = |k: &str| seen.iter().filter(|e| e.0 == k).count();
    assert!(
        kinds("phase") >= 3 && kinds("cycle") >= 1 && kinds("interval") >= 1,
        "{seen:?}"
    );
    let controls: Vec<Value> = seen
        .iter()
        .filter(|e| e.0 == "control")
        .map(|e| serde_json::from_str(&e.2).unwrap())
        .collect();
    assert_eq!(controls.len(), 2, "{seen:?}");
    assert_eq!(controls[0]["action"], "abort");
    assert_eq!(controls[0]["by"], "http");
    assert_eq!(controls[1]["action"], "start");
    assert!(
        seen.windows(2).all(|w| w[0].1 < w[1].1),
        "event ids increase"
    );
    // The control actions are in the store, under the ids the stream gave.
    let conn = rheod::service::store::open_reader(&d.dir).unwrap();
    let stored = rheod::service::store::query(
        &conn,
        &rheod::service::store::Query {
            kinds: &["control"],
            limit: 10,
            ..Default::default()
        },
    )
    .unwrap();
    let ids: Vec<i64> = seen
        .iter()
        .filter(|e| e.0 == "control")
        .map(|e| e.1)
        .collect();
    assert_eq!(stored.iter().map(|e| e.id).collect::<Vec<_>>(), ids);
    println!(
        "http: {} events over SSE ({} phase, {} cycle, {} interval, 2 control), {rows} CSV rows",
        seen.len(),
        kinds("phase"),
        kinds("cycle"),
        kinds("interval")
    );
}

#[test]
fn the_status_page_renders_in_headless_chromium() {
    if tool("chromium", "--version").is_none() {
        return;
    }
    let d = demo("page");
    let addr = d.addr;
    wait_each_station_measured(addr);
    let page = get(addr, "/");
    assert_eq!(page.code, 200);
    assert!(page
        .header("content-type")
        .is_some_and(|c| c.starts_with("text/html")));
    let artefacts = std::env::var("RHEO_ARTEFACTS")
        .map(PathBuf::from)
        .unwrap_or_else(|_| std::env::temp_dir().join("rheo-artefacts"));
    std::fs::create_dir_all(&artefacts).unwrap();
    let shot = artefacts.join("status-page.png");
    let _ = std::fs::remove_file(&shot);
    let url = format!("http://{addr}/");
    let chromium = |extra: &[&str]| headless(&url, extra);
    let dom = chromium(&["--dump-dom"]);
    // What the scripts filled in, not the template: the station cards with
    // their phase, and values in the mud engineer's units.
    let status = get(addr, "/status").json();
    for name in ["marsh-1", "helical-1"] {
        assert!(
            dom.contains(&format!("data-station=\"{name}\"")),
            "card of {name}"
        );
        assert!(
            dom.contains(&format!("id=\"phase-{name}\"")),
            "phase of {name}"
        );
    }
    let ppg = station(&status, "marsh-1")["last_mud_report"]["density_ppg"]
        .as_f64()
        .expect("marsh density");
    assert!(
        dom.contains(&format!("{ppg:.2} ppg")),
        "mud weight {ppg:.2} ppg on the page"
    );
    for unit in ["cP", "lbf/100 ft²", "s/qt", "θ600 / θ300", "PV", "YP"] {
        assert!(dom.contains(unit), "{unit} on the page");
    }
    assert!(dom.contains("<path d=\"M"), "the plot has a line");
    chromium(&[&format!("--screenshot={}", shot.display())]);
    let png = std::fs::read(&shot).expect("a screenshot");
    assert!(
        png.starts_with(b"\x89PNG") && png.len() > 10_000,
        "{} bytes",
        png.len()
    );
    println!(
        "http: status page rendered by {}; screenshot {}",
        {
            let v = Command::new("chromium").arg("--version").output().unwrap();
            String::from_utf8_lossy(&v.stdout).trim().to_string()
        },
        shot.display()
    );
}

/// Headless Chromium on `url` with `extra` options; its stdout. The page
/// keeps an event stream open, so "loaded" never comes: `--timeout` gives
/// its scripts 5 s to fetch /status and /measurements.
fn headless(url: &str, extra: &[&str]) -> String {
    let out = Command::new("chromium")
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--no-first-run",
            "--disable-background-networking",
            "--hide-scrollbars",
            "--window-size=1280,760",
            "--timeout=5000",
        ])
        .args(extra)
        .arg(url)
        .output()
        .expect("chromium runs");
    assert!(
        out.status.success(),
        "chromium: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Open an `/events` stream and read its status line; the socket stays open.
fn open_stream(addr: SocketAddr) -> (u16, TcpStream) {
    let mut s = TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    s.write_all(format!("GET /events HTTP/1.1\r\nHost: {addr}\r\n\r\n").as_bytes())
        .unwrap();
    let mut line = String::new();
    BufReader::new(s.try_clone().unwrap())
        .read_line(&mut line)
        .unwrap();
    let code = line
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    (code, s)
}

#[test]
fn requests_are_bounded_in_size_rate_and_number() {
    let d = demo("bounds");
    let addr = d.addr;

    // Size: a long request target, a body nobody asked for.
    let long = format!("/status?x={}", "a".repeat(3000));
    assert_eq!(get(addr, &long).code, 414);
    assert_eq!(get(addr, "/status").code, 200);
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    s.write_all(
        format!(
            "POST /stations/marsh-1/abort HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\
             Authorization: Bearer {TOKEN}\r\nContent-Length: 100000\r\n\r\n{}",
            "x".repeat(2000)
        )
        .as_bytes(),
    )
    .unwrap();
    let mut said = String::new();
    let _ = s.read_to_string(&mut said);
    assert!(said.starts_with("HTTP/1.1 413"), "{said}");
    let st = get(addr, "/status").json();
    assert_ne!(
        station(&st, "marsh-1")["phase"],
        "idle",
        "the oversized abort was not applied"
    );

    // Number: /events streams beyond the bound are refused, and a closed
    // one frees its place.
    let mut open: Vec<TcpStream> = (0..16)
        .map(|i| {
            let (code, s) = open_stream(addr);
            assert_eq!(code, 200, "stream {i}");
            s
        })
        .collect();
    assert_eq!(open_stream(addr).0, 503, "a 17th stream");
    drop(open.pop());
    let t0 = Instant::now();
    loop {
        let (code, s) = open_stream(addr);
        if code == 200 {
            open.push(s);
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the place is not freed"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    drop(open);

    // Rate: guessing at the token is throttled, and so is a flood of control.
    let codes: Vec<u16> = (0..30)
        .map(|_| {
            request(
                addr,
                "POST",
                "/stations/marsh-1/abort",
                &[("Authorization", "Bearer guess-guess-guess-guess")],
            )
            .code
        })
        .collect();
    let refused = codes.iter().filter(|c| **c == 429).count();
    assert!(codes.iter().all(|c| *c == 401 || *c == 429), "{codes:?}");
    assert!(refused >= 15, "{refused} of 30 throttled: {codes:?}");
    // The guesses cost only the guesser's bucket: the right token, at once
    // and from the same address, is heard and its abort applied (issue 14:
    // after 12 wrong guesses the right abort got 429).
    let bearer = format!("Bearer {TOKEN}");
    let auth = [("Authorization", bearer.as_str())];
    let r = request(addr, "POST", "/stations/nope/start", &auth);
    assert_eq!(r.code, 404, "the right token is heard: {}", r.body);
    let r = request(addr, "POST", "/stations/marsh-1/abort", &auth);
    assert_eq!(r.code, 200, "the right abort is applied: {}", r.body);
    assert_eq!(r.json()["applied"], true, "{}", r.body);
    wait_status(
        addr,
        "marsh-1 idle after the abort",
        Duration::from_secs(30),
        |st| station(st, "marsh-1")["phase"] == "idle",
    );
    // A flood of right aborts is never refused either.
    for i in 0..15 {
        let r = request(addr, "POST", "/stations/marsh-1/abort", &auth);
        assert_eq!(r.code, 200, "abort {i}: {}", r.body);
    }
    report(&format!(
        "http bounds: 414 at 3000 B, 413 at 100000 B, 17th stream 503, {refused}/30 guesses throttled (429), the right abort applied after them"
    ));
}

/// Resident memory of process `pid`, in KiB (Linux `/proc`).
fn rss_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("/proc status");
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS")
}

/// The first bytes the server sends on `s` before it closes, or `None`
/// when it says nothing within `limit` (the connection still held).
fn said_before_close(s: &mut TcpStream, limit: Duration) -> Option<String> {
    s.set_read_timeout(Some(limit)).unwrap();
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        match s.read(&mut buf) {
            Ok(0) => return Some(String::from_utf8_lossy(&got).into_owned()),
            Ok(n) => got.extend_from_slice(&buf[..n]),
            // Reset: the server closed with our bytes unread.
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => {
                return Some(String::from_utf8_lossy(&got).into_owned())
            }
            Err(_) => return None,
        }
    }
}

/// Issue 14: 20,000 half-sent requests took every descriptor (`/healthz`
/// silent for 80 s) and 2,000 connections holding 400 KB of headers took
/// the RSS from 14 to 827 MB. Now a request's headers must come within
/// the header-read timeout and fit the header bound, and connections beyond
/// the cap are answered 503 and closed at once. Nothing here depends on
/// being scheduled in time: each wait is for something to happen, with a
/// limit far beyond when it should.
#[test]
fn slow_and_oversized_requests_cannot_take_the_service() {
    let d = demo("slowloris");
    let addr = d.addr;
    let pid = d.proc.child.id();
    assert_eq!(get(addr, "/healthz").code, 200);

    // Memory: 200 connections each sending 256 KiB of one header and never
    // ending it. The old server buffered up to 400 KiB of each (50 MB here);
    // now each is answered 431 after 16 KiB.
    let rss_before = rss_kib(pid);
    let pad = "a".repeat(256 * 1024);
    let mut fat: Vec<TcpStream> = (0..200)
        .map(|_| {
            let mut s = TcpStream::connect(addr).expect("connect");
            s.set_write_timeout(Some(Duration::from_secs(30))).unwrap();
            // The write fails once the server has closed: that is the point.
            let _ = s.write_all(
                format!("GET /status HTTP/1.1\r\nHost: {addr}\r\nX-Pad: {pad}").as_bytes(),
            );
            s
        })
        .collect();
    let rss_grew_kib = rss_kib(pid).saturating_sub(rss_before);
    assert!(
        rss_grew_kib < 25 * 1024,
        "200 connections with 256 KiB of headers each grew the RSS by {rss_grew_kib} KiB"
    );
    let answered_431 = fat
        .iter_mut()
        .filter_map(|s| said_before_close(s, Duration::from_secs(60)))
        .filter(|said| said.starts_with("HTTP/1.1 431"))
        .count();
    drop(fat);
    // A complete request with 20 KiB of headers: refused, never answered.
    let mut s = TcpStream::connect(addr).unwrap();
    let _ = s.write_all(
        format!(
            "GET /status HTTP/1.1\r\nHost: {addr}\r\nX-Pad: {}\r\n\r\n",
            "b".repeat(20 * 1024)
        )
        .as_bytes(),
    );
    let said = said_before_close(&mut s, Duration::from_secs(60)).expect("closed");
    assert!(
        said.is_empty() || said.starts_with("HTTP/1.1 431"),
        "an oversized header: {said}"
    );
    assert_eq!(get(addr, "/healthz").code, 200);

    // Slowloris below the cap: 240 connections, half silent, half with a
    // request line and part of a header; /healthz is answered meanwhile.
    let partial = |i: usize| {
        let mut s = TcpStream::connect(addr).expect("connect");
        if i % 2 == 1 {
            s.write_all(format!("GET /healthz HTTP/1.1\r\nHost: {addr}\r\nX-Slow: ").as_bytes())
                .unwrap();
        }
        s
    };
    let mut slow: Vec<TcpStream> = (0..240).map(partial).collect();
    // Let the server accept them all before it counts: once /healthz is
    // answered after them, they are all open on its side.
    let t0 = Instant::now();
    let r = get(addr, "/healthz");
    assert_eq!(
        r.code, 200,
        "/healthz beside 240 half-sent requests: {}",
        r.body
    );
    let healthz_beside_s = t0.elapsed().as_secs_f64();
    // Beyond the cap (256): 64 more; those past it are answered 503 and
    // closed at once, not queued.
    slow.extend((240..304).map(partial));
    let mut over_cap = TcpStream::connect(addr).unwrap();
    over_cap
        .write_all(format!("GET /healthz HTTP/1.1\r\nHost: {addr}\r\n\r\n").as_bytes())
        .unwrap();
    let said = said_before_close(&mut over_cap, Duration::from_secs(60))
        .expect("a connection beyond the cap is closed, not held");
    assert!(
        said.starts_with("HTTP/1.1 503") && said.contains("too many connections"),
        "a connection beyond the cap is refused: {said}"
    );
    // Every held connection is closed by the server (the header-read
    // timeout): none waits for its client to give up.
    let mut refused = 0;
    for (i, s) in slow.iter_mut().enumerate() {
        let said = said_before_close(s, Duration::from_secs(120))
            .unwrap_or_else(|| panic!("half-sent connection {i} still open after 120 s"));
        if said.starts_with("HTTP/1.1 503") {
            refused += 1;
        } else {
            assert!(said.is_empty(), "connection {i}: {said}");
        }
    }
    assert!(
        refused >= 40,
        "{refused} of the 64 beyond the cap answered 503"
    );
    drop(slow);
    // And once they are gone, /healthz is answered again.
    let t0 = Instant::now();
    loop {
        let r = get(addr, "/healthz");
        if r.code == 200 {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "/healthz after the slow connections timed out: {} {}",
            r.code,
            r.body
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    report(&format!(
        "http slowloris: 200 × 256 KiB headers grew RSS by {rss_grew_kib} KiB ({answered_431} answered 431); \
         /healthz beside 240 half-sent requests in {healthz_beside_s:.3} s; {refused}/64 beyond the cap answered 503; \
         every half-sent connection closed by the header-read timeout"
    ));
}

/// Issue 14: the `Host` header was not checked (DNS rebinding), and some
/// errors were text while others were JSON.
#[test]
fn the_host_header_is_checked_and_every_error_is_json() {
    let config = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../deploy/rheod-sim.toml"
    ))
    .unwrap()
    .replacen(
        "[http]\n",
        "[http]\nallowed_hosts = [\"rig-pc.example\", \"proxy.example:9000\"]\n",
        1,
    );
    assert!(
        config.contains("allowed_hosts"),
        "the sim config has an [http] table"
    );
    let d = demo_with("hosts", Some(&config), |_| {});
    let addr = d.addr;
    let port = addr.port();
    for host in [
        format!("127.0.0.1:{port}"),
        format!("localhost:{port}"),
        "localhost".to_string(),
        format!("[::1]:{port}"),
        format!("rig-pc.example:{port}"),
        "RIG-PC.example".to_string(),
        "proxy.example:9000".to_string(),
    ] {
        let r = request_to(addr, &host, "GET", "/status", &[]);
        assert_eq!(r.code, 200, "Host: {host}: {}", r.body);
    }
    for host in [
        format!("evil.example:{port}"),
        format!("rig-pc.example.evil.example:{port}"),
        "proxy.example:9001".to_string(),
        format!("127.0.0.2:{port}"),
    ] {
        let r = request_to(addr, &host, "GET", "/status", &[]);
        assert_eq!(r.code, 421, "Host: {host}: {}", r.body);
        assert!(
            r.json()["error"]
                .as_str()
                .is_some_and(|e| e.contains("http.allowed_hosts")),
            "{}",
            r.body
        );
    }
    // A rebinding page cannot move a valve even with the token.
    let bearer = format!("Bearer {TOKEN}");
    let r = request_to(
        addr,
        &format!("evil.example:{port}"),
        "POST",
        "/stations/marsh-1/abort",
        &[("Authorization", bearer.as_str())],
    );
    assert_eq!(r.code, 421, "{}", r.body);

    // Every error is {"error": "..."}: the router's own (unknown path,
    // method, query) as well as the handlers'.
    let long = format!("/status?x={}", "a".repeat(3000));
    let cases: Vec<(&str, &str, u16)> = vec![
        ("GET", "/no/such/endpoint", 404),
        ("DELETE", "/status", 405),
        ("GET", "/stations/marsh-1/abort", 405),
        ("GET", "/measurements?colour=red", 400),
        ("GET", "/measurements?limit=0", 400),
        ("GET", "/measurements?after_id=soon", 400),
        ("GET", "/measurements?after_id=9&before_id=3", 400),
        ("GET", "/measurements.csv?since=soon", 400),
        ("GET", "/measurements?format=xml", 400),
        ("POST", "/stations/marsh-1/abort", 401),
        ("POST", "/stations/marsh-1/explode", 401),
        ("GET", long.as_str(), 414),
    ];
    for (method, path, code) in cases {
        let r = request(addr, method, path, &[]);
        let shown: String = path.chars().take(60).collect();
        assert_eq!(r.code, code, "{method} {shown}: {}", r.body);
        assert!(
            r.header("content-type")
                .is_some_and(|c| c.starts_with("application/json")),
            "{method} {shown}: {:?}",
            r.headers
        );
        let e = r.json();
        assert!(
            e["error"].as_str().is_some_and(|m| !m.is_empty()),
            "{method} {shown}: {}",
            r.body
        );
    }
    report("http hosts: loopback names, the configured hosts and ports answered; others 421; 12 kinds of error all JSON");
}

/// One `/measurements` page: its body, its items' ids and its `next` link.
fn measurements_page(addr: SocketAddr, path: &str) -> (String, Vec<i64>, Option<String>) {
    let r = get(addr, path);
    assert_eq!(r.code, 200, "{path}: {}", r.body);
    let ids: Vec<i64> = r
        .json()
        .as_array()
        .expect("an array")
        .iter()
        .map(|v| v["id"].as_i64().unwrap_or_else(|| panic!("no id in {v}")))
        .collect();
    assert!(ids.windows(2).all(|w| w[0] < w[1]), "{path}: {ids:?}");
    let next = r.header("link").map(|l| {
        assert!(l.ends_with("; rel=\"next\""), "{l}");
        l.trim_start_matches('<')
            .split('>')
            .next()
            .unwrap()
            .to_string()
    });
    (r.body, ids, next)
}

/// Issue 14: `/measurements` changed stored numbers in the last digit
/// (67 of 788), carried no `id`, and could not page past the newest 10,000
/// rows (`since=…&limit=2` gave the newest two). The store is filled
/// beforehand with 300 measurements whose numbers need all 17 digits.
#[test]
fn measurements_are_the_stored_lines_with_ids_and_page_through_the_store() {
    use rheod::service::store;
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    let t_first = now - 3600.0;
    let value = |i: u32| 3.0579999999999998e-6 * (1.0 + f64::from(i) * 1.0000000000000002e-3);
    let d = demo_with("paging", None, |dir| {
        let mut s = store::Store::open(dir, &Default::default()).unwrap();
        for i in 0..300u32 {
            let body = serde_json::json!({
                "record": "cycle", "station": "archive-1", "cycle": i,
                "viscosity_pa_s": value(i), "density_kg_m3": 870.0 + f64::from(i) / 3.0,
                "flags": [],
            });
            s.append(
                t_first + f64::from(i),
                "archive-1",
                "cycle",
                &body.to_string(),
            )
            .unwrap();
        }
    });
    let addr = d.addr;
    // One measurement of the demo's own, so its stdout line can be compared.
    let stdout = d.proc.lines.clone();
    let t0 = Instant::now();
    while !stdout
        .lock()
        .unwrap()
        .iter()
        .any(|l| l.contains("\"record\":\"cycle\""))
    {
        assert!(
            t0.elapsed() < Duration::from_secs(180),
            "no cycle on stdout"
        );
        std::thread::sleep(Duration::from_millis(300));
    }

    // Forward from the start, 37 a page, following `next`.
    let (mut walked, mut bodies) = (Vec::new(), String::new());
    let mut path = Some("/measurements?after_id=0&limit=37".to_string());
    while let Some(p) = path {
        let (body, ids, next) = measurements_page(addr, &p);
        walked.extend(ids);
        bodies.push_str(&body);
        path = next;
    }
    let conn = store::open_reader(&d.dir).unwrap();
    let stored = store::query(
        &conn,
        &store::Query {
            kinds: &["cycle", "interval"],
            limit: 100_000,
            ..Default::default()
        },
    )
    .unwrap();
    let last = *walked.last().expect("something walked");
    let stored: Vec<&store::Entry> = stored.iter().filter(|e| e.id <= last).collect();
    assert_eq!(
        walked,
        stored.iter().map(|e| e.id).collect::<Vec<_>>(),
        "the walk is the store: no gap, no double"
    );
    assert!(walked.len() > 300, "{} walked", walked.len());
    // Each item is `{"id":N,"unix_s":T,` and the stored line, byte for byte.
    let item_rest = |id: i64| -> &str {
        let key = format!("{{\"id\":{id},\"unix_s\":");
        let at = bodies.find(&key).unwrap_or_else(|| panic!("no item {id}")) + key.len();
        let rest = &bodies[at..];
        &rest[rest.find(',').expect("fields after unix_s") + 1..]
    };
    for e in &stored {
        assert!(
            item_rest(e.id).starts_with(&e.body[1..]),
            "item {} differs from the stored line {}",
            e.id,
            e.body
        );
    }
    // And the stdout line of the same id (`{"id":N,` + the stored line).
    let lines = stdout.lock().unwrap().clone();
    let mut compared = 0;
    for l in lines.iter().filter(|l| l.contains("\"record\":\"cycle\"")) {
        let v: Value = serde_json::from_str(l).unwrap();
        let id = v["id"].as_i64().unwrap();
        if id <= last {
            let prefix = format!("{{\"id\":{id},");
            assert!(item_rest(id).starts_with(&l[prefix.len()..]), "{l}");
            compared += 1;
        }
    }
    assert!(compared >= 1, "a demo cycle compared with its stdout line");
    // The numbers are the doubles stored.
    let items: Vec<Value> = {
        let (body, _, _) =
            measurements_page(addr, "/measurements?station=archive-1&after_id=0&limit=300");
        serde_json::from_str(&body).unwrap()
    };
    assert_eq!(items.len(), 300);
    for (i, it) in (0u32..).zip(&items) {
        assert_eq!(
            it["viscosity_pa_s"].as_f64().map(f64::to_bits),
            Some(value(i).to_bits()),
            "{it}"
        );
    }

    // Back from the newest, following `next`.
    let mut pages: Vec<Vec<i64>> = Vec::new();
    let mut path = Some("/measurements?limit=41".to_string());
    while let Some(p) = path {
        let (_, ids, next) = measurements_page(addr, &p);
        pages.push(ids);
        path = next;
    }
    let newest = *pages[0].last().unwrap();
    let back: Vec<i64> = pages.iter().rev().flatten().copied().collect();
    let stored_all = store::query(
        &conn,
        &store::Query {
            kinds: &["cycle", "interval"],
            limit: 100_000,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(
        back,
        stored_all
            .iter()
            .map(|e| e.id)
            .filter(|id| *id <= newest)
            .collect::<Vec<_>>(),
        "walking back covers the store"
    );

    // `since` with a cursor pages from a time: the oldest two at or after it.
    let since = t_first + 100.0;
    let (_, ids, next) = measurements_page(
        addr,
        &format!("/measurements?station=archive-1&since={since}&after_id=0&limit=2"),
    );
    let want: Vec<i64> = stored_all
        .iter()
        .filter(|e| e.station == "archive-1" && e.unix_s >= since)
        .take(2)
        .map(|e| e.id)
        .collect();
    assert_eq!(ids, want);
    let next = next.expect("a next page");
    assert!(
        next.contains("station=archive-1") && next.contains(&format!("after_id={}", ids[1])),
        "{next}"
    );
    // The CSV pages the same way.
    let csv = get(addr, "/measurements.csv?after_id=0&limit=5");
    assert_eq!(csv.code, 200);
    let csv_ids: Vec<i64> = csv
        .body
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(
        csv_ids,
        stored_all.iter().take(5).map(|e| e.id).collect::<Vec<_>>()
    );
    assert!(csv
        .header("link")
        .is_some_and(|l| l.contains(&format!("after_id={}", csv_ids[4]))));
    report(&format!(
        "http measurements: {} items walked forward (37 a page) and back (41 a page), each the stored line byte for byte with its id; {compared} compared with stdout",
        walked.len()
    ));
}

/// `POST /stations/{name}/calibrate` starts a calibration: `/status` shows
/// it in progress, its cycles are stored as `calibration` (not as
/// measurements), and at its end the station uses the result (cited on
/// `/status`) and the service writes `<data_dir>/calibration/<name>.json`.
/// A request the station cannot do is refused with a JSON error.
#[test]
fn post_calibrate_runs_a_calibration_and_stores_it() {
    let d = demo("calibrate");
    let addr = d.addr;
    let bearer = format!("Bearer {TOKEN}");
    let auth = [("Authorization", bearer.as_str())];
    let before = get(addr, "/status").json();
    assert_eq!(
        station(&before, "marsh-1")["calibration"]["source"],
        "nominal",
        "{before}"
    );
    // Without the token: refused as every control request is.
    assert_eq!(
        request(addr, "POST", "/stations/marsh-1/calibrate", &[]).code,
        401
    );
    for (path, code) in [
        ("/stations/marsh-1/calibrate?fluid=honey", 400),
        ("/stations/marsh-1/calibrate?cycles=0", 400),
        ("/stations/marsh-1/calibrate?colour=red", 400),
        // Oil needs its certified viscosity in the config.
        ("/stations/marsh-1/calibrate?fluid=oil", 409),
        ("/stations/helical-1/calibrate", 409),
        ("/stations/nope/calibrate", 404),
    ] {
        let r = request(addr, "POST", path, &auth);
        assert_eq!(r.code, code, "{path}: {}", r.body);
        assert!(r.json()["error"].is_string(), "{path}: {}", r.body);
    }
    let ok = request(
        addr,
        "POST",
        "/stations/marsh-1/calibrate?fluid=water&cycles=1",
        &auth,
    );
    assert_eq!(ok.code, 200, "{}", ok.body);
    assert_eq!(ok.json()["action"], "calibrate");
    let st = wait_status(addr, "marsh-1 calibrated", Duration::from_secs(180), |st| {
        station(st, "marsh-1")["calibration"]["source"] == "calibrated"
    });
    let cal = &station(&st, "marsh-1")["calibration"];
    assert_eq!(cal["fluid"], "water");
    assert!(station(&st, "marsh-1")["calibrating"].is_null(), "{st}");
    let file = d.dir.join("calibration").join("marsh-1.json");
    let t0 = Instant::now();
    while !file.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "no {}",
            file.display()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let stored: Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    assert_eq!(stored["d_eff_m"], cal["d_eff_m"]);
    assert_eq!(stored["station"], "marsh-1");
    // The calibration cycle is not a measurement.
    let m = get(addr, "/measurements?station=marsh-1&limit=50").json();
    assert!(
        m.to_string().matches("\"calibration_cycle\":true").count() == 0,
        "a calibration cycle listed as a measurement: {m}"
    );
}

/// Issue 17: one daemon on two interfaces. The sim config's stations on
/// vcan0 and a second Marsh station in slot 0 of vcan1 (the same node ids,
/// another bus), each bus with its own simulated rig: both Marsh stations
/// measure, `/status` lists both buses and says which each station is on,
/// and each has live readings of its own (they are kept by the station a
/// frame went to, not by its slot, which the two share).
#[test]
fn status_lists_each_bus_and_a_station_on_each_measures() {
    let sim = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../deploy/rheod-sim.toml"
    ))
    .unwrap();
    let marsh = sim
        .split("[[marsh]]")
        .nth(1)
        .and_then(|m| m.split("[[helical]]").next())
        .expect("a [[marsh]] table before [[helical]]");
    let config = format!(
        "{sim}\n[[marsh]]\ninterface = \"vcan1\"{}",
        marsh.replace("name = \"marsh-1\"", "name = \"marsh-b\"")
    );
    let d = demo_with("two-buses", Some(&config), |_| {});
    let st = wait_status(
        d.addr,
        "a measurement on each bus",
        Duration::from_secs(240),
        |st| {
            ["marsh-1", "marsh-b"]
                .iter()
                .all(|n| station(st, n)["measurements"].as_u64() >= Some(1))
        },
    );
    let buses: Vec<(&Value, &Value)> = st["buses"]
        .as_array()
        .unwrap_or_else(|| panic!("no buses: {st}"))
        .iter()
        .map(|b| (&b["interface"], &b["state"]))
        .collect();
    assert_eq!(
        buses,
        [
            (&Value::from("vcan0"), &Value::from("up")),
            (&Value::from("vcan1"), &Value::from("up"))
        ],
        "{st}"
    );
    for b in st["buses"].as_array().unwrap() {
        assert!(b["rx_frames"].as_u64() > Some(0), "{b}");
    }
    for (name, interface) in [
        ("marsh-1", "vcan0"),
        ("helical-1", "vcan0"),
        ("marsh-b", "vcan1"),
    ] {
        let s = station(&st, name);
        assert_eq!(s["interface"], interface, "{s}");
        assert!(
            s["readings"]["PG8"].is_object() || s["kind"] == "helical",
            "{name} has its own readings: {s}"
        );
        assert!(
            s["active_faults"].as_array().is_some_and(|f| f.is_empty()),
            "{s}"
        );
    }
}

/// Issue 18: a concentric-cylinder station in the service: `/status` names
/// its kind and carries its last record (both methods, their agreement),
/// the mud report has its combined viscosity and no mud weight, and the
/// page shows the two methods, their agreement and that it measures no
/// density (headless Chromium, when there is one).
#[test]
fn a_concentric_station_on_status_and_the_page() {
    let config = "interface = \"vcan0\"\n[[concentric]]\nname = \"concentric-1\"\nslot = 2\n\
                  density_kg_m3 = 870.0\n";
    let d = demo_with("concentric", Some(config), |_| {});
    let addr = d.addr;
    // An interval takes 75 s of rig time at the demo's real-time pace.
    let st = wait_status(
        addr,
        "a concentric interval",
        Duration::from_secs(240),
        |st| station(st, "concentric-1")["measurements"].as_u64() >= Some(1),
    );
    let s = station(&st, "concentric-1");
    assert_eq!(s["kind"], "concentric", "{s}");
    let lm = &s["last_measurement"];
    assert_eq!(lm["record"], "concentric", "{lm}");
    for side in ["torque_fit", "axial_fit"] {
        let v = lm[side]["viscosity_pa_s"].as_f64().unwrap_or(f64::NAN);
        assert!((v / 0.05 - 1.0).abs() < 0.02, "{side}: {lm}");
    }
    let m = &s["last_mud_report"];
    let cp = m["apparent_viscosity_cp"].as_f64().unwrap_or(f64::NAN);
    assert!((cp / 50.0 - 1.0).abs() < 0.02, "{m}");
    assert!(m["density_ppg"].is_null(), "no mud weight measured: {m}");
    let kinds: Vec<String> = get(addr, "/measurements?limit=10")
        .json()
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v["record"].as_str().unwrap_or("").to_string())
        .collect();
    assert!(kinds.iter().any(|k| k == "concentric"), "{kinds:?}");
    if tool("chromium", "--version").is_none() {
        return;
    }
    let dom = headless(&format!("http://{addr}/"), &["--dump-dom"]);
    for text in [
        "data-station=\"concentric-1\"",
        "from the torque (eq 2.9)",
        "from the axial flux (eq 2.10)",
        "Methods agree",
        "not measured by this station",
    ] {
        assert!(dom.contains(text), "{text:?} not on the page");
    }
    let combined = lm["viscosity_pa_s"]
        .as_f64()
        .map(|v| format!("{:.2} ± ", v * 1e3));
    if let Some(c) = combined {
        assert!(
            dom.contains(&c),
            "{c:?} (the combined value) not on the page"
        );
    }
}
