//! The fleet publisher's throughput (issue 19), against a real Mosquitto on
//! loopback (`mosquitto` on the PATH; without it the bench says so and
//! stops):
//!
//! 1. **encode**: Sparkplug DDATA payloads per second from stored entries
//!    (a real Marsh cycle line from `rheod demo`, and a phase change), on one
//!    core, no I/O;
//! 2. **backlog drain**: a store holding `BACKLOG` entries (one cycle per
//!    ten entries, as a cycling station stores them) while the broker was
//!    away; from the publisher's start to the last entry at a subscriber;
//! 3. **live**: entries committed one per transaction (`synchronous =
//!    FULL`, as the store writer commits) as fast as the disk takes them,
//!    with the publisher connected: how many per second reach the
//!    subscriber, and how far behind the store it stays.
//!
//! `cargo bench -p rheod --bench fleet`

use prost::Message as _;
use rheo_core::config::MqttConfig;
use rheod::service::fleet::{load_credentials, Fleet};
use rheod::service::sink::{Shared, Status};
use rheod::service::sparkplug::{DeviceKind, EdgeNode};
use rheod::service::sparkplug_b::payload::metric;
use rheod::service::sparkplug_b::Payload;
use rheod::service::store::{Entry, NewEntry, Store};
use rheod::service::StoreConfig;
use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

const RHEOD: &str = env!("CARGO_BIN_EXE_rheod");

/// Entries waiting when the broker comes back.
const BACKLOG: usize = 20_000;

/// How long the live run commits for.
const LIVE: Duration = Duration::from_secs(10);

const PHASE: &str =
    r#"{"event":"phase","station":"marsh-1","cycle":12,"from":"fill","to":"weigh","at_s":1234.5}"#;

fn cycle_line() -> String {
    let out = Command::new(RHEOD)
        .args([
            "demo",
            "--scene",
            "quick-oil",
            "--seed",
            "1",
            "--cycles",
            "1",
        ])
        .output()
        .expect("rheod demo");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .next()
        .expect("a cycle line")
        .to_string()
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

fn broker(dir: &Path, port: u16) -> Option<Child> {
    let conf = dir.join("mosquitto.conf");
    std::fs::write(
        &conf,
        format!("listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\nmax_queued_messages 0\n"),
    )
    .ok()?;
    let child = Command::new("mosquitto")
        .arg("-c")
        .arg(&conf)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .ok()?;
    let t0 = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        if t0.elapsed() > Duration::from_secs(10) {
            return None;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Some(child)
}

/// A subscriber to everything under `spBv1.0/`: the largest `Entry/id`
/// seen, and the count of entries.
fn subscriber(port: u16, last: Arc<AtomicI64>, count: Arc<AtomicU64>, ready: Arc<AtomicBool>) {
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("a runtime");
        rt.block_on(async move {
            let mut o = MqttOptions::new("bench-sub", "127.0.0.1", port);
            o.set_max_packet_size(1 << 20, 1 << 20)
                .set_keep_alive(Duration::from_secs(30));
            let (client, mut events) = AsyncClient::new(o, 64);
            let _ = client.try_subscribe("spBv1.0/#", QoS::AtLeastOnce);
            loop {
                match events.poll().await {
                    Ok(Event::Incoming(Packet::SubAck(_))) => ready.store(true, Ordering::SeqCst),
                    Ok(Event::Incoming(Packet::Publish(p))) => {
                        let Ok(pl) = Payload::decode(&p.payload[..]) else {
                            continue;
                        };
                        let id = pl.metrics.iter().find_map(|m| {
                            (m.name.as_deref() == Some("Entry/id"))
                                .then_some(m.value.clone())
                                .flatten()
                        });
                        if let Some(metric::Value::LongValue(id)) = id {
                            count.fetch_add(1, Ordering::SeqCst);
                            last.fetch_max(id as i64, Ordering::SeqCst);
                        }
                    }
                    Ok(_) => {}
                    // The broker is stopped at the end.
                    Err(_) => return,
                }
            }
        });
    });
}

fn shared(dir: &Path) -> Arc<Shared> {
    Arc::new(Shared {
        status: tokio::sync::watch::channel(Status::default()).0,
        events: tokio::sync::broadcast::channel(1024).0,
        ready: AtomicBool::new(true),
        last_tick_ms: AtomicU64::new(0),
        data_dir: dir.to_path_buf(),
        corruption: std::sync::Mutex::new(None),
    })
}

fn mqtt(port: u16) -> MqttConfig {
    let text = format!(
        "url = \"mqtt://127.0.0.1:{port}\"\ngroup_id = \"bench\"\nedge_node_id = \"rig\"\nreconnect_s = 0.2\n"
    );
    toml::from_str(&text).expect("an [mqtt] table")
}

fn entries(n: usize, cycle: &str) -> Vec<(String, &'static str, String)> {
    (0..n)
        .map(|i| {
            if i % 10 == 9 {
                ("marsh-1".to_string(), "cycle", cycle.to_string())
            } else {
                ("marsh-1".to_string(), "phase", PHASE.to_string())
            }
        })
        .collect()
}

fn main() {
    let dir = std::env::temp_dir().join(format!("rheod-fleet-bench-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("a temp dir");
    let cycle = cycle_line();
    println!(
        "fleet bench: a cycle line of {} bytes, a phase line of {} bytes",
        cycle.len(),
        PHASE.len()
    );

    // 1. Encoding.
    let mut node = EdgeNode::new(
        "bench",
        "rig",
        vec![("marsh-1".into(), DeviceKind::Marsh)],
        0,
    );
    for (kind, body) in [("cycle", cycle.as_str()), ("phase", PHASE)] {
        let e = Entry {
            id: 1,
            unix_s: 1.7e9,
            station: "marsh-1".into(),
            kind: kind.into(),
            body: body.into(),
        };
        let n = if kind == "cycle" { 20_000 } else { 200_000 };
        let t0 = Instant::now();
        let mut bytes = 0;
        for _ in 0..n {
            bytes += node.entry(&e, false, 0, usize::MAX).payload.len();
        }
        let s = t0.elapsed().as_secs_f64();
        println!(
            "encode {kind}: {:.0} entries/s, {} bytes a payload",
            n as f64 / s,
            bytes / n
        );
    }

    let port = free_port();
    let Some(mut mosq) = broker(&dir, port) else {
        println!("fleet bench: mosquitto not found or not listening; stopped");
        return;
    };

    // 2. The backlog drain.
    let data = dir.join("drain");
    let mut store = Store::open(&data, &StoreConfig::default()).expect("a store");
    let rows = entries(BACKLOG, &cycle);
    for chunk in rows.chunks(500) {
        let batch: Vec<NewEntry<'_>> = chunk
            .iter()
            .map(|(station, kind, body)| NewEntry {
                unix_s: 1.7e9,
                station,
                kind,
                body,
            })
            .collect();
        store.append_batch(&batch).expect("append");
    }
    let last = Arc::new(AtomicI64::new(0));
    let count = Arc::new(AtomicU64::new(0));
    let ready = Arc::new(AtomicBool::new(false));
    subscriber(port, last.clone(), count.clone(), ready.clone());
    while !ready.load(Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("a runtime");
    let cfg = mqtt(port);
    let creds = load_credentials(&cfg).expect("credentials");
    let devices = vec![("marsh-1".to_string(), DeviceKind::Marsh)];
    let sh = shared(&data);
    let t0 = Instant::now();
    let url = cfg.url.clone().expect("a broker URL");
    let fleet = Fleet::spawn(
        cfg.clone(),
        url.clone(),
        creds.clone(),
        devices.clone(),
        data.clone(),
        sh,
    )
    .expect("the publisher");
    while last.load(Ordering::SeqCst) < BACKLOG as i64 {
        std::thread::sleep(Duration::from_millis(5));
        assert!(t0.elapsed() < Duration::from_secs(600), "the drain stalled");
    }
    let s = t0.elapsed().as_secs_f64();
    println!(
        "backlog drain: {BACKLOG} entries in {s:.2} s: {:.0} entries/s ({} received)",
        BACKLOG as f64 / s,
        count.load(Ordering::SeqCst)
    );
    rt.block_on(fleet.stop());

    // 3. Live: one commit per entry.
    let data = dir.join("live");
    let mut store = Store::open(&data, &StoreConfig::default()).expect("a store");
    let sh = shared(&data);
    let before = count.load(Ordering::SeqCst);
    last.store(0, Ordering::SeqCst);
    let fleet =
        Fleet::spawn(cfg, url, creds, devices, data.clone(), sh.clone()).expect("the publisher");
    std::thread::sleep(Duration::from_millis(500));
    let rows = entries(1_000_000, &cycle);
    let t0 = Instant::now();
    let mut committed = 0i64;
    let mut behind = Vec::new();
    for (station, kind, body) in &rows {
        let id = store
            .append_batch(&[NewEntry {
                unix_s: 1.7e9,
                station,
                kind,
                body,
            }])
            .expect("append")[0];
        committed = id;
        let _ = sh.events.send(Arc::new(Entry {
            id,
            unix_s: 1.7e9,
            station: station.clone(),
            kind: kind.to_string(),
            body: String::new(),
        }));
        if id % 100 == 0 {
            behind.push(id - last.load(Ordering::SeqCst));
        }
        if t0.elapsed() > LIVE {
            break;
        }
    }
    let commit_s = t0.elapsed().as_secs_f64();
    while last.load(Ordering::SeqCst) < committed {
        std::thread::sleep(Duration::from_millis(1));
    }
    let s = t0.elapsed().as_secs_f64();
    behind.sort_unstable();
    let q = |p: f64| {
        behind
            .get(((behind.len() as f64 - 1.0) * p) as usize)
            .copied()
            .unwrap_or(0)
    };
    println!(
        "live: {committed} entries committed one by one in {commit_s:.1} s ({:.0}/s); all at the subscriber {:.3} s after the last commit: {:.0} entries/s published; behind the store by median {} / p95 {} / max {} entries",
        committed as f64 / commit_s,
        s - commit_s,
        (count.load(Ordering::SeqCst) - before) as f64 / s,
        q(0.5),
        q(0.95),
        behind.last().copied().unwrap_or(0)
    );
    rt.block_on(fleet.stop());
    let _ = mosq.kill();
    let _ = mosq.wait();
    let _ = std::fs::remove_dir_all(&dir);
}
