//! The fleet publisher against a real broker (issue 19): Mosquitto (Debian's
//! `mosquitto`, installed by `.ci/run`) started on a free port, a Sparkplug
//! primary host application in the test (an MQTT client that publishes its
//! STATE and records every message), and `rheod demo --http` cycling with
//! `[mqtt]`. What arrives is decoded with the types generated from
//! `daemon/proto/sparkplug_b.proto`, and one measurement also with `protoc
//! --decode` and the `.proto` itself, which shares no code with rheod.
//!
//! The question each test asks: does every stored entry reach the host, in
//! order, with nothing missing, through a broker outage, a SIGKILL of rheod
//! while the broker is down, a refusal of the credentials, and over TLS?
//!
//! `mosquitto`, `protoc` (Debian's protobuf-compiler) and `openssl` are
//! external tools: without them a test says `SKIPPED` and passes, unless
//! `RHEO_REQUIRE_TOOLS=1` (set by `.ci/run`), where a missing tool fails.

mod common;

use common::{bin, report, Proc};
use prost::Message as _;
use rheod::service::sparkplug_b::payload::{metric, Metric};
use rheod::service::sparkplug_b::Payload;
use rumqttc::{AsyncClient, Event, LastWill, MqttOptions, Packet, QoS};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

const HOST_ID: &str = "scada-test";

/// Whether the broker and the tools run here; `false` (the test skips)
/// only without `RHEO_REQUIRE_TOOLS=1`.
fn tools(test: &str) -> bool {
    let runs = |cmd: &str, arg: &str| {
        Command::new(cmd)
            .arg(arg)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok()
    };
    let missing: Vec<&str> = [
        ("mosquitto", "-h"),
        ("mosquitto_passwd", "-h"),
        ("protoc", "--version"),
        ("openssl", "version"),
    ]
    .into_iter()
    .filter(|(c, a)| !runs(c, a))
    .map(|(c, _)| c)
    .collect();
    if missing.is_empty() {
        return true;
    }
    if std::env::var("RHEO_REQUIRE_TOOLS").is_ok_and(|v| v == "1") {
        panic!("{missing:?} required (RHEO_REQUIRE_TOOLS=1) but not installed");
    }
    report(&format!("fleet: {missing:?} not installed: {test} SKIPPED"));
    false
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("rheo-fleet-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A Mosquitto broker on a port of its own, killed and started again by
/// the test.
struct Broker {
    port: u16,
    conf: PathBuf,
    child: Option<Child>,
}

impl Broker {
    /// A broker in `dir`; with `auth`, only that user and password get in.
    fn start(dir: &Path, auth: Option<(&str, &str)>) -> Broker {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let mut conf = format!("listener {port} 127.0.0.1\npersistence false\n");
        match auth {
            Some((user, pass)) => {
                let file = dir.join("mosquitto.passwd");
                let ok = Command::new("mosquitto_passwd")
                    .args(["-b", "-c"])
                    .arg(&file)
                    .args([user, pass])
                    .status()
                    .expect("mosquitto_passwd (Debian's mosquitto; .ci/run installs it)");
                assert!(ok.success(), "mosquitto_passwd failed");
                conf += &format!("allow_anonymous false\npassword_file {}\n", file.display());
            }
            None => conf += "allow_anonymous true\n",
        }
        let path = dir.join("mosquitto.conf");
        std::fs::write(&path, conf).unwrap();
        let mut b = Broker {
            port,
            conf: path,
            child: None,
        };
        b.spawn();
        b
    }

    /// Start (again) on the same port; returns once it accepts connections.
    fn spawn(&mut self) {
        let child = Command::new("mosquitto")
            .arg("-c")
            .arg(&self.conf)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("starting mosquitto (Debian's mosquitto; .ci/run installs it)");
        self.child = Some(child);
        let t0 = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", self.port)).is_err() {
            assert!(
                t0.elapsed() < Duration::from_secs(30),
                "mosquitto is not listening on {}",
                self.port
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Send `sig` (`-STOP`, `-CONT`) to the broker.
    fn signal(&self, sig: &str) {
        if let Some(c) = &self.child {
            let _ = Command::new("kill")
                .args([sig, &c.id().to_string()])
                .status();
        }
    }

    /// SIGKILL: every connection is cut, nothing is said.
    fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Broker {
    fn drop(&mut self) {
        self.kill();
    }
}

/// The Sparkplug primary host application: subscribes to everything under
/// `spBv1.0/`, then says it is online (retained STATE, its will saying
/// offline), reconnecting and saying so again after each outage. Records
/// every message but its own STATE.
/// What the host received: (topic, payload), in arrival order.
type Received = Arc<Mutex<Vec<(String, Vec<u8>)>>>;

struct Host {
    got: Received,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Host {
    fn start(port: u16) -> Host {
        let got = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let (g, s) = (got.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(host_loop(port, g, s));
        });
        Host {
            got,
            stop,
            thread: Some(thread),
        }
    }

    fn messages(&self) -> Vec<Msg> {
        self.got
            .lock()
            .unwrap()
            .iter()
            .map(|(topic, bytes)| Msg {
                topic: topic.clone(),
                payload: Payload::decode(&bytes[..])
                    .unwrap_or_else(|e| panic!("{topic}: not a Sparkplug B payload: {e}")),
                bytes: bytes.clone(),
            })
            .collect()
    }

    /// The `Entry/id`s received (with repeats), in arrival order.
    fn entry_ids(&self) -> Vec<i64> {
        self.messages().iter().filter_map(Msg::entry_id).collect()
    }
}

impl Drop for Host {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A STATE payload stamped `ms`.
fn state(online: bool, ms: u128) -> Vec<u8> {
    format!("{{\"online\":{online},\"timestamp\":{ms}}}").into_bytes()
}

fn now_ms() -> u128 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis()
}

async fn host_loop(port: u16, got: Received, stop: Arc<AtomicBool>) {
    let state_topic = format!("spBv1.0/STATE/{HOST_ID}");
    while !stop.load(Ordering::SeqCst) {
        // Sparkplug: the will and the online STATE carry one timestamp.
        let stamp = now_ms();
        let mut o = MqttOptions::new("fleet-test-host", "127.0.0.1", port);
        o.set_keep_alive(Duration::from_secs(5))
            .set_clean_session(true)
            .set_max_packet_size(1 << 20, 1 << 20)
            .set_last_will(LastWill::new(
                &state_topic,
                state(false, stamp),
                QoS::AtLeastOnce,
                true,
            ));
        let (client, mut events) = AsyncClient::new(o, 64);
        let _ = client.try_subscribe("spBv1.0/#", QoS::AtLeastOnce);
        loop {
            if stop.load(Ordering::SeqCst) {
                return;
            }
            let ev = tokio::time::timeout(Duration::from_millis(200), events.poll()).await;
            match ev {
                Err(_) => {}
                Ok(Ok(Event::Incoming(Packet::SubAck(_)))) => {
                    // Subscribed first: nothing the edge sends once it sees
                    // us online can be missed.
                    let _ = client.try_publish(
                        &state_topic,
                        QoS::AtLeastOnce,
                        true,
                        state(true, stamp),
                    );
                }
                Ok(Ok(Event::Incoming(Packet::Publish(p)))) => {
                    // The edge's messages only: not STATE, not commands.
                    if !p.topic.starts_with("spBv1.0/STATE/") && !p.topic.contains("/NCMD/") {
                        got.lock()
                            .unwrap()
                            .push((p.topic.clone(), p.payload.to_vec()));
                    }
                }
                Ok(Ok(_)) => {}
                Ok(Err(_)) => {
                    tokio::time::sleep(Duration::from_millis(200)).await;
                    break;
                }
            }
        }
    }
}

/// One message the host received.
struct Msg {
    topic: String,
    payload: Payload,
    bytes: Vec<u8>,
}

impl Msg {
    fn metric(&self, name: &str) -> Option<&Metric> {
        self.payload
            .metrics
            .iter()
            .find(|m| m.name.as_deref() == Some(name))
    }

    fn entry_id(&self) -> Option<i64> {
        match self.metric("Entry/id")?.value {
            Some(metric::Value::LongValue(v)) => i64::try_from(v).ok(),
            _ => None,
        }
    }

    fn text(&self, name: &str) -> Option<&str> {
        match &self.metric(name)?.value {
            Some(metric::Value::StringValue(s)) => Some(s),
            _ => None,
        }
    }

    fn double(&self, name: &str) -> Option<f64> {
        match self.metric(name)?.value {
            Some(metric::Value::DoubleValue(v)) => Some(v),
            _ => None,
        }
    }

    fn historical(&self) -> bool {
        self.metric("Entry/id")
            .and_then(|m| m.is_historical)
            .unwrap_or(false)
    }

    fn kind(&self) -> &str {
        self.topic.split('/').nth(2).unwrap_or("")
    }
}

/// The shipped sim config with `[mqtt]` to `port` (plus `extra` lines).
fn config(dir: &Path, port: u16, extra: &str) -> PathBuf {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/rheod-sim.toml");
    let mut text = std::fs::read_to_string(path).unwrap();
    text += &format!(
        "\n[mqtt]\nurl = \"mqtt://127.0.0.1:{port}\"\ngroup_id = \"fleet-test\"\n\
         edge_node_id = \"rig-1\"\nreconnect_s = 0.5\nkeep_alive_s = 5\n{extra}\n"
    );
    let cfg = dir.join("rheod.toml");
    std::fs::write(&cfg, text).unwrap();
    cfg
}

/// `rheod demo --http` on `cfg` and `data`, at 20× real time; with its
/// HTTP address.
fn demo(cfg: &Path, data: &Path) -> (Proc, std::net::SocketAddr) {
    let p = Proc::spawn(
        "rheod demo",
        Command::new(bin("rheod"))
            .args(["demo", "--http", "127.0.0.1:0", "--speed", "20", "--config"])
            .arg(cfg)
            .arg("--data-dir")
            .arg(data)
            .env("RUST_LOG", "warn,rheod=info"),
    );
    let addr = p.http_addr();
    (p, addr)
}

fn http_get(addr: std::net::SocketAddr, path: &str) -> String {
    use std::io::{Read, Write};
    let Ok(mut s) = std::net::TcpStream::connect(addr) else {
        return String::new();
    };
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    let _ = write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n"
    );
    let mut text = String::new();
    let _ = s.read_to_string(&mut text);
    text
}

/// `/status`'s `mqtt` object.
fn mqtt_status(addr: std::net::SocketAddr) -> Value {
    let r = http_get(addr, "/status");
    let body = r.split("\r\n\r\n").nth(1).unwrap_or("");
    serde_json::from_str::<Value>(body).map_or(Value::Null, |v| v["mqtt"].clone())
}

fn wait(what: &str, limit: Duration, mut ok: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !ok() {
        assert!(t0.elapsed() < limit, "no {what} after {limit:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Measurements rheod reported (committed) on stdout.
fn measurements(p: &Proc) -> usize {
    p.json()
        .iter()
        .filter(|v| v["id"].is_i64() && (v["record"] == "cycle" || v["record"] == "interval"))
        .count()
}

/// Every entry of the store: (id, body).
fn stored(data: &Path) -> Vec<(i64, String)> {
    let conn = rusqlite::Connection::open_with_flags(
        data.join("rheod.sqlite"),
        rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY,
    )
    .unwrap();
    let mut st = conn
        .prepare("SELECT id, body FROM entries ORDER BY id")
        .unwrap();
    let rows = st
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))
        .unwrap()
        .collect::<Result<Vec<(i64, String)>, _>>()
        .unwrap();
    rows
}

/// The value of `name`'s metric in `protoc --decode`'s text of `bytes`:
/// the first `double_value`/`long_value` after `name: "NAME"`.
fn protoc_value(text: &str, name: &str) -> Option<String> {
    let at = text.find(&format!("name: \"{name}\""))?;
    let block = &text[at..];
    let end = block.find("\n}").unwrap_or(block.len());
    block[..end].lines().find_map(|l| {
        let l = l.trim();
        l.strip_prefix("double_value: ")
            .or_else(|| l.strip_prefix("long_value: "))
            .map(str::to_string)
    })
}

fn protoc_decode(bytes: &[u8]) -> String {
    use std::io::Write;
    let proto_dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../daemon/proto");
    let mut child = Command::new("protoc")
        .arg(format!("--proto_path={proto_dir}"))
        .arg("--decode=org.eclipse.tahu.protobuf.Payload")
        .arg("sparkplug_b.proto")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("protoc (Debian's protobuf-compiler; .ci/run installs it)");
    child.stdin.take().unwrap().write_all(bytes).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "protoc --decode: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Issue 19's store-and-forward, end to end: a cycling demo publishes to
/// the broker; the broker is killed and started again; it is killed again
/// and rheod SIGKILLed while it is down, rheod started again, then the
/// broker. Every stored entry reaches the host, in id order, none missing;
/// what was stored during an outage comes first in its session, marked
/// historical; a repeat (a PUBACK lost with a connection) is the same entry
/// again, historical. The Sparkplug rules hold on the way: seq counts from
/// the NBIRTH's 0, each session has a new bdSeq, the clean stop's NDEATH
/// carries its session's bdSeq.
#[test]
fn every_record_reaches_the_host_in_order_through_broker_outages_and_a_sigkill() {
    if !tools("the outage test") {
        return;
    }
    let dir = tmp("outage");
    let data = dir.join("data");
    let mut broker = Broker::start(&dir, None);
    let host = Host::start(broker.port);
    let cfg = config(
        &dir,
        broker.port,
        &format!("primary_host_id = \"{HOST_ID}\""),
    );
    let (mut rheod, addr) = demo(&cfg, &data);
    let live = |host: &Host| {
        host.messages()
            .iter()
            .filter(|m| m.kind() == "DDATA" && m.metric("Measured/viscosity_pa_s").is_some())
            .count()
    };
    wait("measurements at the host", Duration::from_secs(180), || {
        live(&host) >= 2
    });

    // Outage 1: the broker is killed while rheod measures on.
    broker.kill();
    let before = measurements(&rheod);
    wait("disconnected on /status", Duration::from_secs(60), || {
        mqtt_status(addr)["state"] == "disconnected"
    });
    wait(
        "measurements during the outage",
        Duration::from_secs(120),
        || measurements(&rheod) >= before + 5,
    );
    let down = mqtt_status(addr);
    assert!(
        down["backlog"].as_i64().unwrap_or(0) > 0,
        "nothing waits while the broker is down: {down}"
    );
    assert!(
        down["error"].as_str().is_some_and(|e| !e.is_empty()),
        "/status says why it is not connected: {down}"
    );
    broker.spawn();
    wait("the backlog drained", Duration::from_secs(120), || {
        let s = mqtt_status(addr);
        s["state"] == "connected" && s["backlog"] == 0
    });
    report(&format!(
        "fleet: outage 1 drained; {} messages at the host",
        host.messages().len()
    ));
    let seen = host.messages().len();
    wait("live data after outage 1", Duration::from_secs(120), || {
        host.messages()[seen..]
            .iter()
            .any(|m| m.kind() == "DDATA" && !m.historical())
    });

    // A hung broker (SIGSTOP): entries go into its socket and are never
    // acknowledged; then it is killed. They must go out again: a cursor
    // moved on sending, not on the PUBACK, would lose them.
    broker.signal("-STOP");
    // PUBACKs already on their way land first; then nothing moves.
    std::thread::sleep(Duration::from_millis(300));
    let hung = mqtt_status(addr);
    wait(
        "entries in flight to a hung broker",
        Duration::from_secs(120),
        || {
            let s = mqtt_status(addr);
            s["published_total"].as_u64() >= hung["published_total"].as_u64().map(|p| p + 5)
        },
    );
    let in_flight = mqtt_status(addr);
    assert_eq!(
        in_flight["acknowledged_total"], hung["acknowledged_total"],
        "a stopped broker acknowledged: {in_flight}"
    );
    broker.kill();
    broker.spawn();
    wait(
        "the backlog after the hung broker",
        Duration::from_secs(120),
        || {
            let s = mqtt_status(addr);
            s["state"] == "connected" && s["backlog"] == 0
        },
    );
    let seen = host.messages().len();
    wait(
        "live data after the hung broker",
        Duration::from_secs(120),
        || {
            host.messages()[seen..]
                .iter()
                .any(|m| m.kind() == "DDATA" && !m.historical())
        },
    );

    // Outage 2: the broker down, and rheod SIGKILLed while it is.
    broker.kill();
    let before = measurements(&rheod);
    wait(
        "measurements during outage 2",
        Duration::from_secs(120),
        || measurements(&rheod) >= before + 2,
    );
    rheod.signal("-KILL");
    let _ = rheod.child.wait();
    let killed_at = stored(&data).last().map(|(id, _)| *id).unwrap();
    let (mut rheod, addr) = demo(&cfg, &data);
    wait(
        "a measurement after the restart",
        Duration::from_secs(120),
        || measurements(&rheod) >= 1,
    );
    broker.spawn();
    wait(
        "the backlog after the SIGKILL",
        Duration::from_secs(120),
        || host.entry_ids().contains(&killed_at),
    );
    wait(
        "caught up after the restart",
        Duration::from_secs(120),
        || {
            let s = mqtt_status(addr);
            s["state"] == "connected" && s["backlog"] == 0
        },
    );
    // A clean stop: what is left goes out, then NDEATH.
    let status = rheod.stop("-TERM");
    assert!(status.success(), "rheod: {status}\n{}", rheod.context(10));
    let store = stored(&data);
    let last = store.last().unwrap().0;
    wait("every entry at the host", Duration::from_secs(30), || {
        host.entry_ids().contains(&last)
    });
    wait("the NDEATH", Duration::from_secs(30), || {
        host.messages().last().is_some_and(|m| m.kind() == "NDEATH")
    });
    let msgs = host.messages();
    drop(host);

    // Every entry, in order, none missing; repeats only as the same entry
    // again, historical.
    let mut seen: Vec<i64> = Vec::new();
    let mut repeats = 0;
    for m in msgs.iter().filter(|m| m.entry_id().is_some()) {
        let id = m.entry_id().unwrap();
        let body = store
            .iter()
            .find(|(i, _)| *i == id)
            .map(|(_, b)| b.as_str())
            .unwrap_or_else(|| panic!("entry {id} at the host is not in the store"));
        assert_eq!(m.text("Entry/record"), Some(body), "entry {id}'s record");
        if seen.contains(&id) {
            repeats += 1;
            assert!(m.historical(), "a repeat of {id} is not marked historical");
        } else {
            seen.push(id);
        }
    }
    // At least once: only what was in flight when a connection was cut
    // can come again, a few entries at most; a cursor that was not kept
    // would send the whole store again.
    assert!(repeats <= 8, "{repeats} entries repeated");
    let ids: Vec<i64> = store.iter().map(|(i, _)| *i).collect();
    assert_eq!(
        seen, ids,
        "the host's entries (first copies) are not the store's, in order"
    );

    // Sessions: seq from the NBIRTH's 0 up by one; the backlog first in a
    // session and historical, the live entries after it.
    let mut sessions = 0;
    let mut seq = None;
    let mut live_started = false;
    let mut first_of_session = Vec::new();
    let mut live_in: Vec<bool> = Vec::new();
    let mut bd_seqs = Vec::new();
    for m in &msgs {
        if m.kind() == "NDEATH" {
            assert_eq!(m.payload.seq, None, "NDEATH has no seq");
            continue;
        }
        let s = m
            .payload
            .seq
            .unwrap_or_else(|| panic!("{} has no seq", m.topic));
        if m.kind() == "NBIRTH" {
            assert_eq!(s, 0, "NBIRTH's seq");
            sessions += 1;
            live_started = false;
            first_of_session.push(None);
            live_in.push(false);
            bd_seqs.push(m.metric("bdSeq").and_then(|b| b.value.clone()));
        } else {
            let prev = seq.expect("a message before any NBIRTH");
            assert_eq!(s, (prev + 1) % 256, "seq after {prev} on {}", m.topic);
        }
        seq = Some(s);
        if m.entry_id().is_some() {
            if let Some(first @ None) = first_of_session.last_mut() {
                *first = Some(m.historical());
            }
            if m.historical() {
                assert!(
                    !live_started,
                    "a historical entry after live ones in a session"
                );
            } else {
                live_started = true;
                if let Some(l) = live_in.last_mut() {
                    *l = true;
                }
            }
        }
    }
    assert!(sessions >= 4, "{sessions} sessions for three outages");
    assert!(
        live_in.iter().all(|l| *l),
        "a session without live entries (historical set on all?): {live_in:?}"
    );
    // After each outage the session starts with the backlog.
    for (i, f) in first_of_session.iter().enumerate().skip(1) {
        assert_eq!(
            *f,
            Some(true),
            "session {i} did not start with historical entries"
        );
    }
    for w in bd_seqs.windows(2) {
        assert_ne!(w[0], w[1], "two sessions with one bdSeq");
    }
    let death = msgs.iter().rev().find(|m| m.kind() == "NDEATH").unwrap();
    assert_eq!(
        death.metric("bdSeq").and_then(|b| b.value.clone()),
        *bd_seqs.last().unwrap(),
        "the NDEATH's bdSeq is not its session's"
    );

    // The payloads: units, σ, and no configured density as a measurement.
    let dbirth = msgs
        .iter()
        .find(|m| m.topic.ends_with("/DBIRTH/rig-1/marsh-1"))
        .expect("the Marsh station's DBIRTH");
    let unit = dbirth
        .metric("Measured/viscosity_pa_s")
        .and_then(|m| m.properties.as_ref())
        .expect("Measured/viscosity_pa_s has properties");
    assert_eq!(unit.keys, ["engUnit"]);
    assert!(
        msgs.iter()
            .filter(|m| m.topic.contains("helical-1"))
            .all(|m| m.payload.metrics.iter().all(|x| !x
                .name
                .as_deref()
                .unwrap_or("")
                .contains("density"))),
        "the helical station's configured density went out"
    );
    let cycle = msgs
        .iter()
        .find(|m| {
            m.topic.ends_with("/DDATA/rig-1/marsh-1")
                && m.double("Measured/density_kg_m3").is_some()
        })
        .expect("a Marsh cycle at the host");
    let record: Value = serde_json::from_str(cycle.text("Entry/record").unwrap()).unwrap();
    assert_eq!(
        cycle.double("Measured/viscosity_pa_s"),
        record["viscosity_pa_s"].as_f64()
    );
    assert_eq!(
        cycle.double("Std/viscosity_pa_s"),
        record["viscosity_std_pa_s"].as_f64()
    );
    assert_eq!(
        cycle.double("Std/density_kg_m3"),
        record["density_std_kg_m3"].as_f64()
    );

    // The same payload decoded by protoc from the .proto alone.
    let text = protoc_decode(&cycle.bytes);
    let v: f64 = protoc_value(&text, "Measured/viscosity_pa_s")
        .expect("protoc shows Measured/viscosity_pa_s")
        .parse()
        .unwrap();
    let want = record["viscosity_pa_s"].as_f64().unwrap();
    assert!(
        (v - want).abs() <= 1e-12 * want,
        "protoc: {v}, record: {want}"
    );
    assert_eq!(
        protoc_value(&text, "Entry/id"),
        cycle.entry_id().map(|i| i.to_string())
    );
    report(&format!(
        "fleet: {} entries in {} sessions, {repeats} repeated, all in order",
        ids.len(),
        sessions
    ));
}

/// A broker that refuses the credentials: the reason on `/status` and in
/// the log, and the station measures on, every record kept for later.
#[test]
fn refused_credentials_are_said_on_status_and_in_the_log_and_measuring_goes_on() {
    if !tools("the credentials test") {
        return;
    }
    let dir = tmp("refused");
    let data = dir.join("data");
    let broker = Broker::start(&dir, Some(("rig-1", "right-password")));
    let pass = dir.join("mqtt-password");
    std::fs::write(&pass, "wrong-password\n").unwrap();
    let cfg = config(
        &dir,
        broker.port,
        &format!(
            "username = \"rig-1\"\npassword_file = \"{}\"",
            pass.display()
        ),
    );
    let (rheod, addr) = demo(&cfg, &data);
    wait("the refusal on /status", Duration::from_secs(60), || {
        mqtt_status(addr)["error"]
            .as_str()
            .is_some_and(|e| e.contains("refused"))
    });
    let s = mqtt_status(addr);
    let error = s["error"].as_str().unwrap().to_string();
    assert!(
        error.contains("mqtt.password_file"),
        "the refusal names the key to look at: {error}"
    );
    assert_eq!(s["state"], "disconnected");
    wait("the refusal in the log", Duration::from_secs(30), || {
        rheod.stderr.lock().unwrap().contains("refused")
    });
    wait(
        "measurements while refused",
        Duration::from_secs(120),
        || measurements(&rheod) >= 2,
    );
    let s = mqtt_status(addr);
    assert!(s["backlog"].as_i64().unwrap_or(0) > 0, "{s}");
    assert_eq!(s["cursor_id"], 0, "nothing was acknowledged: {s}");
    let metrics = http_get(addr, "/metrics");
    assert!(
        metrics.contains("rheod_mqtt_connected 0"),
        "/metrics: {metrics}"
    );
}

/// `check-config` names every problem of `[mqtt]` by its key.
#[test]
fn check_config_names_every_mqtt_problem() {
    let dir = tmp("check");
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/rheod-sim.toml");
    let text = std::fs::read_to_string(path).unwrap()
        + "\n[mqtt]\nurl = \"http://broker:1883\"\ngroup_id = \"a/b\"\nedge_node_id = \"rig+1\"\n\
           password_file = \"/nonexistent/pass\"\nca_file = \"ca.pem\"\nkeep_alive_s = 1\n";
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, text).unwrap();
    let out = Command::new(bin("rheod"))
        .arg("check-config")
        .arg(&cfg)
        .output()
        .unwrap();
    let err =
        String::from_utf8_lossy(&out.stderr).to_string() + &String::from_utf8_lossy(&out.stdout);
    assert!(!out.status.success(), "{err}");
    for key in [
        "mqtt.url",
        "mqtt.group_id",
        "mqtt.edge_node_id",
        "mqtt.password_file",
        "mqtt.keep_alive_s",
    ] {
        assert!(err.contains(key), "{key} not named:\n{err}");
    }
    // TLS files on a plain URL, a certificate without its key.
    let text = std::fs::read_to_string(path).unwrap()
        + "\n[mqtt]\nurl = \"mqtt://broker\"\ngroup_id = \"g\"\nedge_node_id = \"e\"\n\
           ca_file = \"ca.pem\"\nclient_cert_file = \"rig.pem\"\n";
    std::fs::write(&cfg, text).unwrap();
    let out = Command::new(bin("rheod"))
        .arg("check-config")
        .arg(&cfg)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    for key in [
        "mqtt.ca_file",
        "mqtt.client_cert_file",
        "mqtt.client_key_file",
    ] {
        assert!(err.contains(key), "{key} not named:\n{err}");
    }
    // And the missing password file is the environment's problem.
    let text = std::fs::read_to_string(path).unwrap()
        + "\n[mqtt]\nurl = \"mqtt://broker\"\ngroup_id = \"g\"\nedge_node_id = \"e\"\n\
           username = \"u\"\npassword_file = \"/nonexistent/pass\"\n";
    std::fs::write(&cfg, text).unwrap();
    let out = Command::new(bin("rheod"))
        .arg("check-config")
        .arg(&cfg)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        !out.status.success()
            && err.contains("mqtt.password_file")
            && err.contains("/nonexistent/pass"),
        "{err}"
    );
}

fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl")
        .args(args)
        .current_dir(dir)
        .output()
        .expect("openssl");
    assert!(
        out.status.success(),
        "openssl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A CA (`{name}-ca.pem`), and a certificate it signed for `cn` with the
/// subject alternative name `san` (`{name}.pem`, key `{name}.key`).
fn certificates(dir: &Path, name: &str, cn: &str, san: &str) {
    let ec = [
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:prime256v1",
        "-nodes",
    ];
    let ca_key = format!("{name}-ca.key");
    let ca = format!("{name}-ca.pem");
    let subj = format!("/CN=rheo {name} test CA");
    let mut a: Vec<&str> = vec!["req", "-x509"];
    a.extend(ec);
    a.extend([
        "-keyout", &ca_key, "-out", &ca, "-days", "2", "-subj", &subj,
    ]);
    openssl(dir, &a);
    let key = format!("{name}.key");
    let csr = format!("{name}.csr");
    let subj = format!("/CN={cn}");
    let mut a: Vec<&str> = vec!["req"];
    a.extend(ec);
    a.extend(["-keyout", &key, "-out", &csr, "-subj", &subj]);
    openssl(dir, &a);
    let ext = format!("{name}.ext");
    std::fs::write(dir.join(&ext), format!("subjectAltName={san}\n")).unwrap();
    let pem = format!("{name}.pem");
    openssl(
        dir,
        &[
            "x509",
            "-req",
            "-in",
            &csr,
            "-CA",
            &ca,
            "-CAkey",
            &ca_key,
            "-CAcreateserial",
            "-out",
            &pem,
            "-days",
            "2",
            "-extfile",
            &ext,
        ],
    );
    // Mosquitto started as root reads its files as the `mosquitto` user.
    use std::os::unix::fs::PermissionsExt as _;
    let readable = std::fs::Permissions::from_mode(0o644);
    std::fs::set_permissions(dir.join(&key), readable).unwrap();
}

/// `mqtts://` with a private CA and a client certificate (the broker
/// requires one): the records go out over TLS. A broker whose certificate
/// another CA signed is refused, and `/status` says why.
#[test]
fn tls_with_a_private_ca_and_a_client_certificate() {
    if !tools("the TLS test") {
        return;
    }
    let dir = tmp("tls");
    certificates(&dir, "server", "127.0.0.1", "IP:127.0.0.1");
    certificates(&dir, "client", "rig-1", "DNS:rig-1");
    certificates(&dir, "other", "127.0.0.1", "IP:127.0.0.1");
    // Both ports held at once, so that they differ.
    let a = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let b = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let (plain, tls) = (
        a.local_addr().unwrap().port(),
        b.local_addr().unwrap().port(),
    );
    drop((a, b));
    let d = dir.display();
    // The client certificate's CA signs nothing else here: the broker trusts
    // it for clients only.
    std::fs::write(
        dir.join("ca-both.pem"),
        std::fs::read_to_string(dir.join("server-ca.pem")).unwrap()
            + &std::fs::read_to_string(dir.join("client-ca.pem")).unwrap(),
    )
    .unwrap();
    let conf = dir.join("mosquitto.conf");
    std::fs::write(
        &conf,
        format!(
            "per_listener_settings false\nallow_anonymous true\npersistence false\n\
             listener {plain} 127.0.0.1\n\
             listener {tls} 127.0.0.1\ncafile {d}/ca-both.pem\ncertfile {d}/server.pem\n\
             keyfile {d}/server.key\nrequire_certificate true\n"
        ),
    )
    .unwrap();
    let mut broker = Broker {
        port: plain,
        conf,
        child: None,
    };
    broker.spawn();
    while std::net::TcpStream::connect(("127.0.0.1", tls)).is_err() {
        std::thread::sleep(Duration::from_millis(50));
    }
    let host = Host::start(plain);
    let with_tls = |ca: &str| {
        let cfg = config(&dir, tls, "");
        let text = std::fs::read_to_string(&cfg).unwrap().replace(
            &format!("url = \"mqtt://127.0.0.1:{tls}\""),
            &format!(
                "url = \"mqtts://127.0.0.1:{tls}\"\nca_file = \"{d}/{ca}\"\n\
                 client_cert_file = \"{d}/client.pem\"\nclient_key_file = \"{d}/client.key\""
            ),
        );
        std::fs::write(&cfg, text).unwrap();
        cfg
    };
    let cfg = with_tls("server-ca.pem");
    let check = Command::new(bin("rheod"))
        .arg("check-config")
        .arg(&cfg)
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "{}",
        String::from_utf8_lossy(&check.stderr)
    );
    let (mut rheod, addr) = demo(&cfg, &dir.join("data"));
    wait("a measurement over TLS", Duration::from_secs(120), || {
        host.messages()
            .iter()
            .any(|m| m.kind() == "DDATA" && m.metric("Measured/viscosity_pa_s").is_some())
    });
    assert_eq!(mqtt_status(addr)["state"], "connected");
    assert!(rheod.stop("-TERM").success());

    // The wrong CA: the broker's certificate is not trusted.
    let cfg = with_tls("other-ca.pem");
    let (_rheod, addr) = demo(&cfg, &dir.join("data-other"));
    wait(
        "the certificate refused on /status",
        Duration::from_secs(60),
        || {
            mqtt_status(addr)["error"]
                .as_str()
                .is_some_and(|e| e.to_lowercase().contains("certificate"))
        },
    );
    report(&format!(
        "fleet: a broker signed by another CA: {}",
        mqtt_status(addr)["error"]
    ));

    // No client certificate: the broker requires one, so the client
    // certificate above is what let rheod in.
    let cfg = with_tls("server-ca.pem");
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with("client_"))
        .collect::<Vec<_>>()
        .join("\n");
    std::fs::write(&cfg, text).unwrap();
    let (rheod, addr) = demo(&cfg, &dir.join("data-nocert"));
    wait(
        "no session without a client certificate",
        Duration::from_secs(60),
        || {
            let s = mqtt_status(addr);
            s["state"] == "disconnected" && s["error"].as_str().is_some_and(|e| !e.is_empty())
        },
    );
    std::thread::sleep(Duration::from_secs(2));
    let s = mqtt_status(addr);
    assert_eq!(
        s["connections_total"], 0,
        "a session without a client certificate: {s}"
    );
    report(&format!("fleet: no client certificate: {}", s["error"]));
    drop(rheod);
}

/// Publish one message (QoS 1) to the broker on `port` and wait for its
/// PUBACK.
fn publish_once(port: u16, topic: &str, retain: bool, payload: Vec<u8>) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let (client, mut events) =
            AsyncClient::new(MqttOptions::new("fleet-test-command", "127.0.0.1", port), 8);
        client
            .try_publish(topic, QoS::AtLeastOnce, retain, payload)
            .unwrap();
        let t0 = Instant::now();
        loop {
            match tokio::time::timeout(Duration::from_secs(10), events.poll()).await {
                Ok(Ok(Event::Incoming(Packet::PubAck(_)))) => return,
                Ok(Ok(_)) => {}
                other => panic!("publishing {topic}: {other:?}"),
            }
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "no PUBACK for {topic}"
            );
        }
    });
}

/// A host's `Node Control/Rebirth` (NCMD): the NBIRTH and every DBIRTH
/// again, under the same bdSeq, `seq` from 0, and the data goes on. An
/// NCMD that is not a Sparkplug payload changes nothing.
#[test]
fn a_rebirth_command_births_the_node_again_in_the_same_session() {
    if !tools("the rebirth test") {
        return;
    }
    let dir = tmp("rebirth");
    let broker = Broker::start(&dir, None);
    let host = Host::start(broker.port);
    let cfg = config(&dir, broker.port, "");
    let (mut rheod, _addr) = demo(&cfg, &dir.join("data"));
    let count = |kind: &str| host.messages().iter().filter(|m| m.kind() == kind).count();
    wait("the first data", Duration::from_secs(120), || {
        count("DDATA") >= 3
    });
    let ncmd = "spBv1.0/fleet-test/NCMD/rig-1";
    publish_once(broker.port, ncmd, false, b"\xff\xfe not protobuf".to_vec());
    let rebirth = Payload {
        metrics: vec![Metric {
            name: Some("Node Control/Rebirth".into()),
            datatype: Some(11),
            value: Some(metric::Value::BooleanValue(true)),
            ..Default::default()
        }],
        ..Default::default()
    };
    publish_once(broker.port, ncmd, false, rebirth.encode_to_vec());
    wait("the second NBIRTH", Duration::from_secs(30), || {
        count("NBIRTH") >= 2
    });
    let at = host.messages().len();
    wait("data after the rebirth", Duration::from_secs(60), || {
        host.messages()[at..].iter().any(|m| m.kind() == "DDATA")
    });
    let msgs = host.messages();
    let births: Vec<usize> = msgs
        .iter()
        .enumerate()
        .filter(|(_, m)| m.kind() == "NBIRTH")
        .map(|(i, _)| i)
        .collect();
    assert_eq!(births.len(), 2, "one rebirth asked for, one NBIRTH more");
    let bd = |i: usize| msgs[i].metric("bdSeq").and_then(|b| b.value.clone());
    assert_eq!(
        bd(births[0]),
        bd(births[1]),
        "a rebirth keeps the session's bdSeq"
    );
    let after: Vec<&Msg> = msgs[births[1]..].iter().collect();
    assert_eq!(after[0].payload.seq, Some(0));
    let dbirths: Vec<&str> = after
        .iter()
        .take(3)
        .filter(|m| m.kind() == "DBIRTH")
        .map(|m| m.topic.rsplit('/').next().unwrap())
        .collect();
    assert_eq!(
        dbirths,
        ["marsh-1", "helical-1"],
        "every DBIRTH right after the NBIRTH"
    );
    for w in after.windows(2) {
        assert_eq!(
            w[1].payload.seq,
            w[0].payload.seq.map(|s| (s + 1) % 256),
            "seq after the rebirth"
        );
    }

    // rheod SIGKILLed with the broker up: the broker sends its will, the
    // NDEATH with the session's bdSeq.
    rheod.signal("-KILL");
    let _ = rheod.child.wait();
    wait("the last will", Duration::from_secs(30), || {
        count("NDEATH") >= 1
    });
    let msgs = host.messages();
    let death = msgs.iter().find(|m| m.kind() == "NDEATH").unwrap();
    assert_eq!(
        death.metric("bdSeq").and_then(|b| b.value.clone()),
        bd(births[1]),
        "the will's bdSeq"
    );
}

/// With `primary_host_id`, the host's STATE rules: a stale offline (older
/// than the host's online) changes nothing; a real one has rheod say
/// NDEATH, hold the records in the store and wait; the host online again,
/// a new session births and sends what waited first, historical.
#[test]
fn the_primary_host_going_offline_holds_the_records_until_it_is_back() {
    if !tools("the host test") {
        return;
    }
    let dir = tmp("host");
    let broker = Broker::start(&dir, None);
    let host = Host::start(broker.port);
    let cfg = config(
        &dir,
        broker.port,
        &format!("primary_host_id = \"{HOST_ID}\""),
    );
    let (rheod, addr) = demo(&cfg, &dir.join("data"));
    let count = |kind: &str| host.messages().iter().filter(|m| m.kind() == kind).count();
    wait("the first data", Duration::from_secs(120), || {
        count("DDATA") >= 3
    });
    let topic = format!("spBv1.0/STATE/{HOST_ID}");
    let stamped =
        |online: bool, ms: u128| format!("{{\"online\":{online},\"timestamp\":{ms}}}").into_bytes();
    // A stale offline: an old will, older than the host's online.
    publish_once(broker.port, &topic, false, stamped(false, 1));
    let before = count("DDATA");
    wait(
        "data after the stale offline",
        Duration::from_secs(60),
        || count("DDATA") >= before + 3,
    );
    assert_eq!(count("NDEATH"), 0, "a stale offline ended the session");
    assert_eq!(count("NBIRTH"), 1);

    // The host goes offline (its retained STATE says so).
    let ms = |d: u128| {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_millis()
            + d
    };
    publish_once(broker.port, &topic, true, stamped(false, ms(1000)));
    wait("the NDEATH", Duration::from_secs(30), || {
        count("NDEATH") >= 1
    });
    wait("waiting for the host", Duration::from_secs(30), || {
        mqtt_status(addr)["state"] == "waiting_for_host"
    });
    let held = measurements(&rheod);
    wait(
        "measurements while the host is away",
        Duration::from_secs(120),
        || measurements(&rheod) >= held + 2,
    );
    let s = mqtt_status(addr);
    assert!(s["backlog"].as_i64().unwrap_or(0) > 0, "nothing held: {s}");
    let at = host.messages().len();
    assert!(
        host.messages()[at - 1].kind() == "NDEATH",
        "something went out while the host was away"
    );
    // Online again.
    publish_once(broker.port, &topic, true, stamped(true, ms(2000)));
    wait("the new session", Duration::from_secs(30), || {
        count("NBIRTH") >= 2
    });
    wait("the held records", Duration::from_secs(60), || {
        mqtt_status(addr)["backlog"] == 0
    });
    let msgs = host.messages();
    let first = msgs[at..]
        .iter()
        .find(|m| m.entry_id().is_some())
        .expect("entries after the host came back");
    assert!(first.historical(), "what waited is not marked historical");
    drop(rheod);
}
