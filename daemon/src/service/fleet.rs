//! The fleet publisher: every stored entry to an MQTT broker as Sparkplug B,
//! store-and-forward. The shell around [`super::sparkplug::EdgeNode`].
//!
//! **The store is the outbox.** The publisher reads entries from the SQLite
//! store in id order and keeps, in the store's `fleet` table, the cursor:
//! the last id up to which the broker acknowledged every entry (QoS 1). After
//! a broker outage, a restart, or a SIGKILL of rheod, it starts again after
//! the cursor, so every entry goes out, in id order; those stored before the
//! connection's NBIRTH are marked historical. At-least-once: an entry the
//! broker had but whose PUBACK was lost with the connection goes out again
//! (historical, the same `Entry/id`); a host drops an id it has seen.
//!
//! **Off the loop.** The publisher runs on a thread of its own with its own
//! single-threaded runtime and its own store connection: a slow broker, a
//! TLS handshake or a backlog of a day delays the fleet, never a frame, a
//! valve command or a commit. It learns of new entries from the writer's
//! `/events` broadcast (a wake-up only; it reads what to send from the
//! store) and, as a fallback, once a second. rumqttc's event loop runs on
//! a task of its own (its `poll` is not cancel-safe, so it is never raced in
//! a `select!`) and hands its events over a channel.
//!
//! **Sessions.** Each connection is one Sparkplug session: a new `bdSeq`
//! (kept in the store), NDEATH as the last will, NBIRTH and a DBIRTH per
//! station once the broker accepts the connection, and, with
//! `primary_host_id`, only once that host's STATE says online. A lost
//! connection, a refused one (its reason on `/status` and in the log), a
//! host going offline (a STATE older than its last online is stale and
//! ignored) or the store's database replaced ends the session; the next
//! starts after `reconnect_s`. A host's `Node Control/Rebirth` births again.
//! Everything goes at QoS 1, where Sparkplug 3.0 has births and data at 0:
//! without acknowledgements there is no store-and-forward.
//!
//! What it must not do: write entries, or hold up the store writer (its
//! writes are its own `fleet` rows, one per acknowledged batch).

use super::sink::{FleetStatus, Shared};
use super::sparkplug::{self, DeviceKind, EdgeNode, NodeCommand, Outgoing};
use super::store::{self, fleet_key, Entry};
use rheo_core::config::mqtt::BrokerUrl;
use rheo_core::config::MqttConfig;
use rumqttc::{
    AsyncClient, ConnectReturnCode, ConnectionError, Event, LastWill, MqttOptions, Packet, QoS,
    TlsConfiguration, Transport,
};
use std::collections::{BTreeSet, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

/// Entries in flight (published, not yet acknowledged), at most.
pub const WINDOW: usize = 64;

/// The request channel to the MQTT event loop: the window, the births and
/// the subscriptions fit.
const CHANNEL: usize = 4 * WINDOW;

/// The largest packet either way (a record's line with its steps is a few
/// kB; rumqttc's default of 10 kB is too tight).
const MAX_PACKET_BYTES: usize = 1 << 20;

/// The largest payload of an entry's message: beyond it the stored line is
/// left out (`Entry/record` null), so that one huge entry cannot fail every
/// session on it. Room is left for the topic and the packet's header.
const PAYLOAD_BYTES: usize = MAX_PACKET_BYTES - 4096;

/// How often the cursor is written while acknowledgements stream in.
const CURSOR_EVERY: Duration = Duration::from_millis(250);

/// How long a stopping service waits for the backlog to drain.
pub const STOP_DRAIN: Duration = Duration::from_secs(3);

/// What the connection needs from files: the password and the TLS material,
/// read and checked once (at start, and by `check-config`).
#[derive(Clone)]
pub struct Credentials {
    password: Option<String>,
    tls: Option<Arc<rustls::ClientConfig>>,
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Credentials")
            .field("password", &self.password.as_ref().map(|_| "…"))
            .field("tls", &self.tls.is_some())
            .finish()
    }
}

/// Read the password file and the TLS files of `cfg`: every problem as
/// `(key, reason)`, each file's on its own.
pub fn load_credentials(cfg: &MqttConfig) -> Result<Credentials, Vec<(String, String)>> {
    let mut problems = Vec::new();
    let password = cfg.password_file.as_ref().and_then(|p| {
        let bytes = read_file("mqtt.password_file", p, &mut problems)?;
        let text = String::from_utf8_lossy(&bytes);
        let line = text.lines().next().unwrap_or("").trim_end_matches('\r');
        if line.is_empty() {
            problems.push((
                "mqtt.password_file".into(),
                format!("{}: the first line (the password) is empty", p.display()),
            ));
            return None;
        }
        Some(line.to_string())
    });
    let tls = if cfg.url.as_ref().is_some_and(|u| u.tls) {
        tls_config(cfg, &mut problems)
    } else {
        None
    };
    if problems.is_empty() {
        Ok(Credentials { password, tls })
    } else {
        Err(problems)
    }
}

/// The bytes of `path`, or a problem at `key`.
fn read_file(key: &str, path: &Path, problems: &mut Vec<(String, String)>) -> Option<Vec<u8>> {
    match std::fs::read(path) {
        Ok(b) => Some(b),
        Err(e) => {
            problems.push((key.to_string(), format!("{}: {e}", path.display())));
            None
        }
    }
}

/// The PEM certificates in `path` (at least one), or a problem at `key`.
fn certificates(
    key: &str,
    path: &Path,
    problems: &mut Vec<(String, String)>,
) -> Option<Vec<rustls::pki_types::CertificateDer<'static>>> {
    use rustls::pki_types::pem::PemObject as _;
    use rustls::pki_types::CertificateDer;
    let bytes = read_file(key, path, problems)?;
    let certs: Vec<CertificateDer<'static>> = CertificateDer::pem_slice_iter(&bytes)
        .filter_map(Result::ok)
        .collect();
    if certs.is_empty() {
        problems.push((
            key.to_string(),
            format!("{}: no PEM certificate in it", path.display()),
        ));
        return None;
    }
    Some(certs)
}

/// The rustls client config of `cfg` (ring's provider): its CA file's
/// roots or the system's, and the client certificate if given. Every file
/// is read and its problem said, whatever the others'.
fn tls_config(
    cfg: &MqttConfig,
    problems: &mut Vec<(String, String)>,
) -> Option<Arc<rustls::ClientConfig>> {
    use rustls::pki_types::pem::PemObject as _;
    use rustls::pki_types::PrivateKeyDer;
    let mut roots = rustls::RootCertStore::empty();
    let roots_ok = match &cfg.ca_file {
        Some(path) => certificates("mqtt.ca_file", path, problems).is_some_and(|certs| {
            let mut ok = true;
            for c in certs {
                if let Err(e) = roots.add(c) {
                    problems.push((
                        "mqtt.ca_file".into(),
                        format!("{}: a certificate rustls refuses: {e}", path.display()),
                    ));
                    ok = false;
                }
            }
            ok
        }),
        None => {
            for c in rustls_native_certs::load_native_certs().certs {
                let _ = roots.add(c);
            }
            if roots.is_empty() {
                problems.push((
                    "mqtt.ca_file".into(),
                    "the system has no CA certificates: give the broker's CA".into(),
                ));
            }
            !roots.is_empty()
        }
    };
    let client = match (&cfg.client_cert_file, &cfg.client_key_file) {
        (Some(cert), Some(key)) => {
            let chain = certificates("mqtt.client_cert_file", cert, problems);
            let key_der = read_file("mqtt.client_key_file", key, problems).and_then(|b| {
                let k = PrivateKeyDer::from_pem_slice(&b).ok();
                if k.is_none() {
                    problems.push((
                        "mqtt.client_key_file".into(),
                        format!("{}: no PEM private key in it", key.display()),
                    ));
                }
                k
            });
            match (chain, key_der) {
                (Some(c), Some(k)) => Some(Some((c, k))),
                _ => None,
            }
        }
        _ => Some(None),
    };
    let (true, Some(client)) = (roots_ok, client) else {
        return None;
    };
    // ring, not aws-lc-rs: no cmake and C build on the rig PC's toolchain.
    // rustls marks ring's provider deprecated for its lack of post-quantum
    // key exchange; a broker link inside an operator's network takes that.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let builder = match rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
    {
        Ok(b) => b.with_root_certificates(roots),
        Err(e) => {
            problems.push(("mqtt.url".into(), format!("TLS: {e}")));
            return None;
        }
    };
    match client {
        Some((chain, key_der)) => match builder.with_client_auth_cert(chain, key_der) {
            Ok(c) => Some(Arc::new(c)),
            Err(e) => {
                problems.push((
                    "mqtt.client_key_file".into(),
                    format!("not the key of mqtt.client_cert_file: {e}"),
                ));
                None
            }
        },
        None => Some(Arc::new(builder.with_no_client_auth())),
    }
}

/// The running publisher (see the module docs).
#[derive(Debug)]
pub struct Fleet {
    stop: tokio::sync::watch::Sender<bool>,
    done: tokio::sync::oneshot::Receiver<()>,
}

impl Fleet {
    /// Start publishing the store in `data_dir` to the broker at `url`
    /// with `cfg`'s ids, a device per station in `devices`.
    pub fn spawn(
        cfg: MqttConfig,
        url: BrokerUrl,
        credentials: Credentials,
        devices: Vec<(String, DeviceKind)>,
        data_dir: PathBuf,
        shared: Arc<Shared>,
    ) -> Result<Fleet, String> {
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let (done_tx, done_rx) = tokio::sync::oneshot::channel();
        let wake = shared.events.subscribe();
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| format!("mqtt: a runtime for the publisher: {e}"))?;
        shared.update(|st| {
            st.fleet = Some(FleetStatus {
                broker: url.to_string(),
                state: "connecting",
                ..FleetStatus::default()
            })
        });
        let publisher = Publisher {
            cfg,
            url,
            credentials,
            devices,
            data_dir,
            shared,
            stop: stop_rx,
            wake,
            logged: None,
            conn: None,
        };
        std::thread::Builder::new()
            .name("rheod-fleet".into())
            .spawn(move || {
                rt.block_on(publisher.run());
                let _ = done_tx.send(());
            })
            .map_err(|e| format!("mqtt: starting the publisher thread: {e}"))?;
        Ok(Fleet {
            stop: stop_tx,
            done: done_rx,
        })
    }

    /// Stop: publish what is waiting for up to [`STOP_DRAIN`], then NDEATH
    /// and disconnect; what is left goes out at the next start.
    pub async fn stop(self) {
        let _ = self.stop.send(true);
        // The drain, the cursor's last write (up to 2 s), the NDEATH and the
        // DISCONNECT (up to 2 s), with a margin.
        let _ = tokio::time::timeout(STOP_DRAIN + Duration::from_secs(5), self.done).await;
    }
}

/// Why a session ended.
enum Ended {
    /// The service is stopping.
    Stopped,
    /// The connection failed, was refused or lost, or the host went away:
    /// the reason, for `/status` and the log.
    Lost(String),
    /// The store: its connection is opened again for the next session.
    Store(String),
}

struct Publisher {
    cfg: MqttConfig,
    url: BrokerUrl,
    credentials: Credentials,
    devices: Vec<(String, DeviceKind)>,
    data_dir: PathBuf,
    shared: Arc<Shared>,
    stop: tokio::sync::watch::Receiver<bool>,
    wake: tokio::sync::broadcast::Receiver<Arc<Entry>>,
    /// The last error logged, and when: a broker down for an hour is one
    /// line a minute, not one per attempt.
    logged: Option<(String, Instant)>,
    /// The publisher's own store connection (see [`store::open_fleet`]) and
    /// the database file's inode when it was opened.
    conn: Option<(rusqlite::Connection, Option<u64>)>,
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}

/// The inode of the store's database file (`None` if it cannot be read).
fn inode(data_dir: &Path) -> Option<u64> {
    use std::os::unix::fs::MetadataExt as _;
    std::fs::metadata(store::path_in(data_dir))
        .ok()
        .map(|m| m.ino())
}

/// The MQTT event loop on a task of its own: `EventLoop::poll` is not
/// cancel-safe (a packet half written when a `select!` arm wins is lost
/// while rumqttc counts it in flight), so it is never raced; its events
/// come over a channel, whose `recv` is. The task ends with the first
/// error, after sending it, or when the receiver is gone.
struct Events {
    rx: tokio::sync::mpsc::UnboundedReceiver<Result<Event, ConnectionError>>,
    task: tokio::task::JoinHandle<()>,
}

impl Events {
    fn spawn(mut events: rumqttc::EventLoop) -> Events {
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
        let task = tokio::spawn(async move {
            loop {
                let ev = events.poll().await;
                let failed = ev.is_err();
                if tx.send(ev).is_err() || failed {
                    return;
                }
            }
        });
        Events { rx, task }
    }

    /// The next event; a loop that ended without saying why is "closed".
    async fn next(&mut self) -> Result<Event, String> {
        match self.rx.recv().await {
            Some(Ok(ev)) => Ok(ev),
            Some(Err(e)) => Err(describe(&e)),
            None => Err("the connection closed".into()),
        }
    }

    /// Until the DISCONNECT is written (or the link fails), 2 s at most.
    async fn until_disconnected(&mut self) {
        let _ = tokio::time::timeout(Duration::from_secs(2), async {
            while let Ok(ev) = self.next().await {
                if matches!(ev, Event::Outgoing(rumqttc::Outgoing::Disconnect)) {
                    break;
                }
            }
        })
        .await;
    }
}

impl Drop for Events {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl Publisher {
    async fn run(mut self) {
        loop {
            if *self.stop.borrow() {
                return;
            }
            let why = match self.session().await {
                Ended::Stopped => return,
                Ended::Lost(why) => why,
                Ended::Store(why) => {
                    self.conn = None;
                    why
                }
            };
            self.status(|f| {
                f.state = "disconnected";
                f.error = Some(why.clone());
            });
            let repeat = self
                .logged
                .as_ref()
                .is_some_and(|(w, t)| *w == why && t.elapsed() < Duration::from_secs(60));
            if !repeat {
                tracing::warn!(broker = %self.url, error = %why, "mqtt: not connected; records wait in the store");
                self.logged = Some((why, Instant::now()));
            }
            // A stop seen during the session is not a change any more.
            if *self.stop.borrow() {
                return;
            }
            // The backlog grows while the broker is away: show it.
            let until = tokio::time::Instant::now() + Duration::from_secs_f64(self.cfg.reconnect_s);
            loop {
                self.show_backlog();
                let next = until.min(tokio::time::Instant::now() + Duration::from_secs(1));
                tokio::select! {
                    _ = self.stop.changed() => return,
                    _ = tokio::time::sleep_until(next) => {}
                }
                if tokio::time::Instant::now() >= until {
                    break;
                }
            }
        }
    }

    /// The store connection, opened (again) when there is none, or when
    /// the database file is another than the one opened (moved aside as
    /// damaged and started afresh).
    fn conn(&mut self) -> Result<&rusqlite::Connection, String> {
        let now = inode(&self.data_dir);
        if self.conn.as_ref().is_some_and(|(_, at)| *at != now) {
            tracing::warn!("mqtt: the store's database was replaced; publishing the new one");
            self.conn = None;
        }
        if self.conn.is_none() {
            let c = store::open_fleet(&self.data_dir).map_err(|e| format!("the store: {e}"))?;
            self.conn = Some((c, now));
        }
        self.conn
            .as_ref()
            .map(|(c, _)| c)
            .ok_or_else(|| "the store: not open".to_string())
    }

    /// Between sessions: the entries stored and not acknowledged.
    fn show_backlog(&mut self) {
        let counts = self
            .conn()
            .and_then(|c| backlog(c).map_err(|e| e.to_string()));
        match counts {
            Ok((backlog, cursor)) => self.status(|f| {
                f.backlog = backlog;
                f.cursor_id = cursor;
            }),
            Err(_) => self.conn = None,
        }
    }

    fn status(&self, f: impl FnOnce(&mut FleetStatus)) {
        self.shared.update(|st| {
            if let Some(fl) = st.fleet.as_mut() {
                f(fl);
            }
        });
    }

    fn options(&self, node: &EdgeNode) -> MqttOptions {
        let mut o = MqttOptions::new(self.cfg.client_id(), &self.url.host, self.url.port);
        o.set_keep_alive(Duration::from_secs_f64(self.cfg.keep_alive_s))
            .set_clean_session(true)
            .set_max_packet_size(MAX_PACKET_BYTES, MAX_PACKET_BYTES)
            .set_inflight(u16::try_from(WINDOW).unwrap_or(u16::MAX))
            .set_request_channel_capacity(CHANNEL);
        let death = node.death(now_ms());
        o.set_last_will(LastWill::new(
            death.topic,
            death.payload,
            QoS::AtLeastOnce,
            false,
        ));
        if let Some(user) = &self.cfg.username {
            o.set_credentials(user, self.credentials.password.clone().unwrap_or_default());
        }
        if let Some(tls) = &self.credentials.tls {
            o.set_transport(Transport::tls_with_config(TlsConfiguration::Rustls(
                tls.clone(),
            )));
        }
        o
    }

    /// One connection: connect, wait for the host, birth, then publish the
    /// store after the cursor until the connection ends or the service
    /// stops.
    async fn session(&mut self) -> Ended {
        let store_file = inode(&self.data_dir);
        let conn = match self.conn() {
            Ok(_) => match self.conn.take() {
                Some((c, _)) => c,
                None => return Ended::Store("the store: not open".into()),
            },
            Err(why) => return Ended::Store(why),
        };
        let ended = self.session_on(&conn, store_file).await;
        if !matches!(ended, Ended::Store(_)) {
            self.conn = Some((conn, store_file));
        }
        ended
    }

    async fn session_on(&mut self, conn: &rusqlite::Connection, store_file: Option<u64>) -> Ended {
        let bd_seq = match store::fleet_value(conn, fleet_key::BD_SEQ) {
            Ok(v) => v.map_or(0, |b| (b + 1).rem_euclid(256)),
            Err(e) => return Ended::Store(format!("the store: {e}")),
        };
        if let Err(e) = set_waiting(conn, fleet_key::BD_SEQ, bd_seq) {
            return Ended::Store(format!("the store: {e}"));
        }
        let mut node = EdgeNode::new(
            &self.cfg.group_id,
            &self.cfg.edge_node_id,
            self.devices.clone(),
            u64::try_from(bd_seq).unwrap_or(0),
        );
        self.status(|f| {
            f.state = "connecting";
            f.bd_seq = node.bd_seq();
        });
        let (client, events) = AsyncClient::new(self.options(&node), CHANNEL);
        let mut events = Events::spawn(events);
        // The CONNACK.
        loop {
            tokio::select! {
                _ = self.stop.changed() => return Ended::Stopped,
                ev = events.next() => match ev {
                    Ok(Event::Incoming(Packet::ConnAck(_))) => break,
                    Ok(_) => {}
                    Err(why) => return Ended::Lost(why),
                },
            }
        }
        self.logged = None;
        let subscribe = client
            .try_subscribe(node.command_topic(), QoS::AtLeastOnce)
            .and_then(|()| match &self.cfg.primary_host_id {
                Some(h) => client.try_subscribe(sparkplug::state_topic(h), QoS::AtLeastOnce),
                None => Ok(()),
            });
        if let Err(e) = subscribe {
            return Ended::Lost(format!("subscribing: {e}"));
        }
        // The host's last online STATE's timestamp: an offline one older
        // than it is stale (an old will) and ignored.
        let mut host_online_ms: Option<u64> = None;
        if self.cfg.primary_host_id.is_some() {
            self.status(|f| {
                f.state = "waiting_for_host";
                f.error = None;
            });
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            loop {
                tokio::select! {
                    _ = self.stop.changed() => {
                        let _ = client.try_disconnect();
                        events.until_disconnected().await;
                        return Ended::Stopped;
                    }
                    _ = tick.tick() => {
                        if inode(&self.data_dir) != store_file {
                            let _ = client.try_disconnect();
                            events.until_disconnected().await;
                            return Ended::Store("the store's database was replaced".into());
                        }
                        // The records wait in the store meanwhile: show them.
                        if let Ok((backlog, _)) = backlog(conn) {
                            self.status(|f| f.backlog = backlog);
                        }
                    }
                    ev = events.next() => match ev {
                        Ok(Event::Incoming(Packet::Publish(p))) => {
                            if let Some((true, at)) = self.host_state(&p) {
                                host_online_ms = at;
                                break;
                            }
                        }
                        Ok(_) => {}
                        Err(why) => return Ended::Lost(why),
                    },
                }
            }
        }
        let live_from = match store::last_id(conn) {
            Ok(id) => id + 1,
            Err(e) => return Ended::Store(format!("the store: {e}")),
        };
        let mut s = SessionState {
            store_file,
            ..SessionState::default()
        };
        s.cursor = match store::fleet_value(conn, fleet_key::CURSOR) {
            Ok(c) => c.unwrap_or(0),
            Err(e) => return Ended::Store(format!("the store: {e}")),
        };
        s.sent = s.cursor;
        s.store_last = live_from - 1;
        if let Err(why) = s.send_all(&client, node.birth(now_ms())) {
            return Ended::Lost(why);
        }
        self.status(|f| {
            f.state = "connected";
            f.error = None;
            f.connections_total += 1;
            f.cursor_id = s.cursor;
            f.backlog = (s.store_last - s.cursor).max(0);
        });
        tracing::info!(broker = %self.url, bd_seq = node.bd_seq(), cursor = s.cursor, backlog = s.store_last - s.cursor, "mqtt: connected; Sparkplug NBIRTH sent");
        let mut stopping: Option<Instant> = None;
        let mut tick = tokio::time::interval(Duration::from_secs(1));
        loop {
            if let Err(ended) = self.fill(conn, &client, &mut node, &mut s, live_from) {
                if matches!(ended, Ended::Lost(_)) {
                    self.save_cursor(conn, &mut s, true);
                }
                return ended;
            }
            self.save_cursor(conn, &mut s, false);
            if let Some(t) = stopping {
                let drained = s.unacked.is_empty() && s.sent >= s.store_last;
                if drained || t.elapsed() > STOP_DRAIN {
                    self.save_cursor(conn, &mut s, true);
                    farewell(&client, &mut events, &node).await;
                    self.status(|f| f.state = "stopped");
                    return Ended::Stopped;
                }
            }
            tokio::select! {
                _ = self.stop.changed(), if stopping.is_none() => {
                    stopping = Some(Instant::now());
                    if let Ok(id) = store::last_id(conn) {
                        s.store_last = s.store_last.max(id);
                    }
                }
                ev = events.next() => match ev {
                    Ok(Event::Outgoing(rumqttc::Outgoing::Publish(pkid))) => {
                        if let Some(carried) = s.unassigned.pop_front() {
                            s.by_pkid.insert(pkid, carried);
                        }
                    }
                    Ok(Event::Incoming(Packet::PubAck(ack))) => {
                        if let Some(Some(id)) = s.by_pkid.remove(&ack.pkid) {
                            s.unacked.remove(&id);
                            s.acked += 1;
                        }
                    }
                    Ok(Event::Incoming(Packet::Publish(p))) => {
                        match self.host_state(&p) {
                            Some((false, at)) if !stale(at, host_online_ms) => {
                                self.save_cursor(conn, &mut s, true);
                                farewell(&client, &mut events, &node).await;
                                return Ended::Lost("the primary host went offline".into());
                            }
                            Some((true, at)) => host_online_ms = at.max(host_online_ms),
                            _ => {}
                        }
                        if p.topic == node.command_topic()
                            && EdgeNode::command(&p.payload) == Some(NodeCommand::Rebirth)
                        {
                            tracing::info!("mqtt: rebirth asked for");
                            if let Err(why) = s.send_all(&client, node.birth(now_ms())) {
                                return Ended::Lost(why);
                            }
                        }
                    }
                    Ok(_) => {}
                    Err(why) => {
                        self.save_cursor(conn, &mut s, true);
                        return Ended::Lost(why);
                    }
                },
                got = self.wake.recv() => match got {
                    Ok(e) => {
                        // Every wake-up queued meanwhile, for one read of
                        // the store: a burst of commits is one page.
                        s.store_last = s.store_last.max(e.id);
                        while let Ok(e) = self.wake.try_recv() {
                            s.store_last = s.store_last.max(e.id);
                        }
                    }
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {
                        if let Ok(id) = store::last_id(conn) {
                            s.store_last = s.store_last.max(id);
                        }
                    }
                    // The writer is gone: the service is stopping.
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => {
                        tokio::time::sleep(Duration::from_millis(100)).await;
                    }
                },
                _ = tick.tick() => {
                    if inode(&self.data_dir) != store_file {
                        // No cursor into the old file: it is kept aside,
                        // never written again.
                        farewell(&client, &mut events, &node).await;
                        return Ended::Store("the store's database was replaced".into());
                    }
                    if let Ok(id) = store::last_id(conn) {
                        s.store_last = s.store_last.max(id);
                    }
                }
            }
        }
    }

    /// What a STATE message of the primary host says: online or not, and
    /// its timestamp (`None`: not one).
    fn host_state(&self, p: &rumqttc::Publish) -> Option<(bool, Option<u64>)> {
        let host = self.cfg.primary_host_id.as_ref()?;
        (p.topic == sparkplug::state_topic(host))
            .then(|| sparkplug::state_online(&p.payload))
            .flatten()
    }

    /// Publish entries after the last one sent while the window has room.
    fn fill(
        &self,
        conn: &rusqlite::Connection,
        client: &AsyncClient,
        node: &mut EdgeNode,
        s: &mut SessionState,
        live_from: i64,
    ) -> Result<(), Ended> {
        while s.unacked.len() < WINDOW && s.sent < s.store_last {
            let page = store::page(
                conn,
                &store::Page {
                    after_id: Some(s.sent),
                    limit: WINDOW - s.unacked.len(),
                    ..Default::default()
                },
            )
            .map_err(|e| Ended::Store(format!("the store: {e}")))?;
            if page.is_empty() {
                // Pruned: nothing more below store_last.
                s.store_last = s.sent;
                break;
            }
            let now = now_ms();
            for e in &page {
                let out = node.entry(e, e.id < live_from, now, PAYLOAD_BYTES);
                if out.record_omitted {
                    tracing::warn!(id = e.id, bytes = e.body.len(), "mqtt: an entry too large to publish whole; its values go without its line (Entry/record null)");
                }
                s.send(client, out).map_err(Ended::Lost)?;
                s.sent = e.id;
            }
        }
        Ok(())
    }

    /// Write the cursor (every [`CURSOR_EVERY`], or now when `force`) and
    /// show it.
    fn save_cursor(&self, conn: &rusqlite::Connection, s: &mut SessionState, force: bool) {
        let cursor = s.unacked.first().map_or(s.sent, |first| first - 1);
        // A database moved aside (damaged) is never written again.
        let moved = || inode(&self.data_dir) != s.store_file;
        if cursor > s.cursor && (force || s.saved_at.elapsed() >= CURSOR_EVERY) && !moved() {
            let written = if force {
                set_waiting(conn, fleet_key::CURSOR, cursor)
            } else {
                store::set_fleet_value(conn, fleet_key::CURSOR, cursor)
            };
            match written {
                Ok(()) => {
                    s.cursor = cursor;
                    s.saved_at = Instant::now();
                }
                // The writer is committing: next time.
                Err(e) if store::is_busy(&e) => {}
                Err(e) => tracing::warn!(error = %e, "mqtt: the cursor could not be written"),
            }
        }
        let (published, acked) = (s.published, s.acked);
        s.published = 0;
        s.acked = 0;
        let backlog = (s.store_last - cursor).max(0);
        let cursor_id = s.cursor;
        self.status(|f| {
            f.published_total += published;
            f.acknowledged_total += acked;
            f.cursor_id = cursor_id;
            f.backlog = backlog;
        });
    }
}

/// Whether a STATE stamped `at` is older than the last online one.
fn stale(at: Option<u64>, online_ms: Option<u64>) -> bool {
    matches!((at, online_ms), (Some(a), Some(o)) if a < o)
}

/// The entries not acknowledged and the cursor.
fn backlog(conn: &rusqlite::Connection) -> Result<(i64, i64), store::StoreError> {
    let last = store::last_id(conn)?;
    let cursor = store::fleet_value(conn, fleet_key::CURSOR)?.unwrap_or(0);
    Ok(((last - cursor).max(0), cursor))
}

/// A clean end of a session: NDEATH (a clean DISCONNECT sends no will),
/// then DISCONNECT, and wait for it to be written.
async fn farewell(client: &AsyncClient, events: &mut Events, node: &EdgeNode) {
    let d = node.death(now_ms());
    let _ = client.try_publish(d.topic, QoS::AtLeastOnce, false, d.payload);
    let _ = client.try_disconnect();
    events.until_disconnected().await;
}

/// Set a fleet `key`, trying again for up to 2 s while the store writer
/// holds the write lock (this blocks the publisher's thread only).
fn set_waiting(
    conn: &rusqlite::Connection,
    key: &str,
    value: i64,
) -> Result<(), store::StoreError> {
    let t0 = Instant::now();
    loop {
        match store::set_fleet_value(conn, key, value) {
            Err(e) if store::is_busy(&e) && t0.elapsed() < Duration::from_secs(2) => {
                std::thread::sleep(Duration::from_millis(5));
            }
            other => return other,
        }
    }
}

/// A session's bookkeeping of what was sent and acknowledged.
struct SessionState {
    /// The inode of the database file this session reads.
    store_file: Option<u64>,
    /// Every entry up to this id is acknowledged (and written).
    cursor: i64,
    /// The last entry id handed to the client.
    sent: i64,
    /// The largest id known to be in the store.
    store_last: i64,
    /// Entries sent and not yet acknowledged.
    unacked: BTreeSet<i64>,
    /// What each publish handed to the client carries, until the event loop
    /// gives it a packet id (in the order they were handed over).
    unassigned: VecDeque<Option<i64>>,
    /// Packet id → the entry it carries.
    by_pkid: HashMap<u16, Option<i64>>,
    /// When the cursor was last written.
    saved_at: Instant,
    /// Counts since the status was last updated.
    published: u64,
    acked: u64,
}

impl Default for SessionState {
    fn default() -> Self {
        SessionState {
            store_file: None,
            cursor: 0,
            sent: 0,
            store_last: 0,
            unacked: BTreeSet::new(),
            unassigned: VecDeque::new(),
            by_pkid: HashMap::new(),
            saved_at: Instant::now(),
            published: 0,
            acked: 0,
        }
    }
}

impl SessionState {
    fn send(&mut self, client: &AsyncClient, out: Outgoing) -> Result<(), String> {
        client
            .try_publish(out.topic, QoS::AtLeastOnce, false, out.payload)
            .map_err(|e| format!("publishing: {e}"))?;
        self.unassigned.push_back(out.entry_id);
        if let Some(id) = out.entry_id {
            self.unacked.insert(id);
        }
        self.published += 1;
        Ok(())
    }

    fn send_all(&mut self, client: &AsyncClient, outs: Vec<Outgoing>) -> Result<(), String> {
        outs.into_iter().try_for_each(|o| self.send(client, o))
    }
}

/// A connection error in words an operator acts on.
fn describe(e: &ConnectionError) -> String {
    match e {
        ConnectionError::ConnectionRefused(code) => {
            let why = match code {
                ConnectReturnCode::BadUserNamePassword => {
                    "bad user name or password (mqtt.username, mqtt.password_file)"
                }
                ConnectReturnCode::NotAuthorized => {
                    "not authorised (mqtt.username, mqtt.password_file, the broker's ACL)"
                }
                ConnectReturnCode::BadClientId => "the client id is refused (mqtt.client_id)",
                ConnectReturnCode::ServiceUnavailable => "the broker is unavailable",
                ConnectReturnCode::RefusedProtocolVersion => "MQTT 3.1.1 is not accepted",
                ConnectReturnCode::Success => "no reason given",
            };
            format!("the broker refused the connection: {why}")
        }
        other => other.to_string(),
    }
}
