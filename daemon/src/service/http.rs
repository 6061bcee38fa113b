//! The HTTP endpoints (axum), on their own thread and runtime so that no
//! request can delay the station loop:
//!
//! - `GET /` — the status page for the mud engineer (`page.html`).
//! - `GET /status` — each station's phase, time in phase, readings with
//!   their age, active fault and last measurement (SI and oilfield units).
//! - `GET /measurements?station=&since=&after_id=&before_id=&limit=` — from
//!   the store, JSON (each item the stored line, byte for byte, with its
//!   `id` and `unix_s`), or CSV with `Accept: text/csv` or at
//!   `/measurements.csv`; paged by id (see [`page_of`]).
//! - `GET /events` — server-sent events: every stored report as it happens.
//! - `GET /metrics` — Prometheus text format.
//! - `GET /healthz` (the loop ticks) and `GET /readyz` (bus and store open,
//!   the store writing).
//! - `POST /stations/{name}/start|stop|abort` — with `Authorization: Bearer
//!   TOKEN` from the config only; 401 otherwise. Applied actions are stored.
//!
//! Readers only: the loop owns the store's writer and the status; this module
//! reads [`Shared`] and opens its own read-only SQLite connection.
//!
//! Bounds ([`Limits`], issues 6 and 14): at most [`MAX_CONNECTIONS`]
//! connections open (one more is answered 503 and closed at once, never
//! queued); a request's headers within [`HEADER_READ_TIMEOUT_S`] (also the
//! longest a kept-alive connection may sit idle) and [`MAX_HEADER_BYTES`]
//! (hyper answers 431 beyond); a request line of at most [`MAX_URI_BYTES`],
//! a body of at most [`MAX_BODY_BYTES`] (no endpoint reads one), at most
//! [`MAX_IN_FLIGHT`] requests being answered and [`MAX_EVENT_STREAMS`]
//! `/events` streams open at once (503 beyond). A `Host` outside
//! [`AllowedHosts`] is refused (421: DNS rebinding). Authenticated control
//! requests draw from a bucket of [`CONTROL_BURST`] refilled at
//! [`CONTROL_PER_S`] per second (429 beyond; `abort` is never refused);
//! failed authentications draw from a bucket of each client's own
//! ([`FAIL_BURST`], [`FAIL_PER_S`]), so they never cost the operator. The
//! token is compared on every request (a right one is never refused, even
//! from a client that failed before), so that bucket marks a guesser
//! rather than hiding a right guess: what bounds guessing is the token's
//! length (at least 16 characters, checked) and the bounds above.
//!
//! Every error this module answers is JSON, `{"error": "..."}`, also the
//! router's own (unknown path, method, query); only hyper's answers to an
//! unparsable request (400, 431) have no body.

use super::sink::{unix_now_s, CalibrationProgress, Shared, Status};
use super::store::{self, Entry};
use super::units::MudReport;
use crate::run::Control;
use crate::run::EventLine;
use axum::extract::{Path, Query as UrlQuery, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use rheo_core::record::{FaultRecord, InterlockKind, PhaseName};
use rheo_core::station::OperatorCommand;
use serde::Serialize;
use serde_json::value::RawValue;
use std::collections::BTreeMap;
use std::collections::HashMap;
use std::convert::Infallible;
use std::fmt::Write as _;
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The page at `/`.
pub const PAGE: &str = include_str!("page.html");

/// The loop is alive when it ticked within this (it ticks every second).
pub const LIVENESS_S: f64 = 10.0;

/// Most measurements one request returns.
pub const MAX_LIMIT: usize = 10_000;

/// Longest request target (path and query) answered; 414 beyond.
pub const MAX_URI_BYTES: usize = 2048;
/// Largest request body accepted; 413 beyond. No endpoint reads a body.
pub const MAX_BODY_BYTES: u64 = 1024;
/// Requests answered at once; 503 beyond (the HTTP thread never queues
/// without bound).
pub const MAX_IN_FLIGHT: usize = 64;
/// `/events` streams open at once; 503 beyond.
pub const MAX_EVENT_STREAMS: usize = 16;
/// Authenticated control requests allowed in a burst (`abort` is never
/// refused).
pub const CONTROL_BURST: f64 = 10.0;
/// Authenticated control requests allowed per second, sustained.
pub const CONTROL_PER_S: f64 = 2.0;
/// Failed authentications one client (peer IP) may make in a burst before
/// its wrong tokens are answered 429.
pub const FAIL_BURST: f64 = 10.0;
/// Failed authentications per second one client regains.
pub const FAIL_PER_S: f64 = 0.5;
/// Clients whose failures are remembered; beyond, the newcomers share one
/// bucket (the table cannot grow without bound).
pub const MAX_FAIL_CLIENTS: usize = 1024;
/// Connections open at once; one more is answered 503 and closed at once.
pub const MAX_CONNECTIONS: usize = 256;
/// A request's headers must arrive within this after the connection is
/// ready for them (a new connection, or a kept-alive one after its last
/// answer); the connection is closed otherwise.
pub const HEADER_READ_TIMEOUT_S: u64 = 10;
/// Most bytes of a request's line and headers (hyper's read buffer, also
/// the most a connection holds for its request); 431 beyond.
pub const MAX_HEADER_BYTES: usize = 16 * 1024;
/// Most header fields in a request; 431 beyond.
pub const MAX_HEADERS: usize = 64;

/// A token bucket: `burst` at most, refilled at `per_s`.
#[derive(Debug, Clone, Copy)]
struct Bucket {
    left: f64,
    at: Instant,
}

impl Bucket {
    fn full(burst: f64, now: Instant) -> Bucket {
        Bucket {
            left: burst,
            at: now,
        }
    }

    /// Take one token; `false` when none is left.
    fn take(&mut self, burst: f64, per_s: f64, now: Instant) -> bool {
        self.refill(burst, per_s, now);
        if self.left >= 1.0 {
            self.left -= 1.0;
            true
        } else {
            false
        }
    }

    fn refill(&mut self, burst: f64, per_s: f64, now: Instant) {
        let dt_s = now.saturating_duration_since(self.at).as_secs_f64();
        self.left = (self.left + dt_s * per_s).min(burst);
        self.at = now;
    }
}

/// The counters behind the bounds above; one per server.
#[derive(Debug)]
pub struct Limits {
    connections: Arc<std::sync::atomic::AtomicUsize>,
    refusing: Arc<std::sync::atomic::AtomicUsize>,
    in_flight: Arc<std::sync::atomic::AtomicUsize>,
    event_streams: Arc<std::sync::atomic::AtomicUsize>,
    /// The operator's bucket: authenticated control requests.
    control: std::sync::Mutex<Bucket>,
    /// Each client's bucket of failed authentications; `None` is the
    /// shared one of clients beyond [`MAX_FAIL_CLIENTS`].
    /// Each bucket says whether it ran dry (to log that once).
    failures: std::sync::Mutex<HashMap<Option<IpAddr>, (Bucket, bool)>>,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            connections: Default::default(),
            refusing: Default::default(),
            in_flight: Default::default(),
            event_streams: Default::default(),
            control: std::sync::Mutex::new(Bucket::full(CONTROL_BURST, Instant::now())),
            failures: Default::default(),
        }
    }
}

impl Limits {
    /// Take one token of the operator's bucket; `false` when it is empty.
    fn take_control(&self) -> bool {
        // A poisoned lock only means another request panicked mid-update of
        // two numbers; the numbers are still usable.
        let mut g = self
            .control
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        g.take(CONTROL_BURST, CONTROL_PER_S, Instant::now())
    }

    /// Count a failed authentication of `client`; `false` when its bucket
    /// is empty (the failure is then answered 429; said in the log once
    /// each time the bucket runs dry).
    fn take_failure(&self, client: Option<IpAddr>) -> bool {
        let now = Instant::now();
        let mut g = self
            .failures
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let mut key = client;
        if !g.contains_key(&key) && g.len() >= MAX_FAIL_CLIENTS {
            // Forget the clients whose buckets are full again; if none is,
            // the newcomer shares the overflow bucket.
            g.retain(|_, (b, _)| {
                b.refill(FAIL_BURST, FAIL_PER_S, now);
                b.left < FAIL_BURST
            });
            if g.len() >= MAX_FAIL_CLIENTS {
                key = None;
            }
        }
        let (b, dry) = g
            .entry(key)
            .or_insert((Bucket::full(FAIL_BURST, now), false));
        let ok = b.take(FAIL_BURST, FAIL_PER_S, now);
        if !ok && !*dry {
            tracing::warn!(client = ?client, "failed authentications beyond the client's bucket: answered 429");
        }
        *dry = !ok;
        ok
    }
}

/// Where a request came from and to which of our addresses (set for each
/// connection by [`serve`]).
#[derive(Debug, Clone, Copy)]
pub struct Peer {
    /// The client's address.
    pub remote: SocketAddr,
    /// Our address it connected to.
    pub local: Option<SocketAddr>,
}

pub use rheo_core::config::hosts::host_entry_problem;
use rheo_core::config::hosts::{parse_host, HostName};

/// The `Host` headers answered: the loopback names (`localhost`,
/// `127.0.0.1`, `[::1]`), the bind address and the address a client
/// connected to, on any port, and `http.allowed_hosts` (a port there must
/// match; `"*"` allows any host). Anything else is a name someone else's
/// DNS points at us (DNS rebinding): refused with 421.
#[derive(Debug, Clone)]
pub struct AllowedHosts {
    any: bool,
    hosts: Vec<(HostName, Option<u16>)>,
}

impl AllowedHosts {
    /// The defaults, the address `bind` and the `configured` entries (those
    /// [`host_entry_problem`] refuses are left out, logged).
    pub fn new(configured: &[String], bind: SocketAddr) -> AllowedHosts {
        let mut hosts = vec![
            (HostName::Name("localhost".into()), None),
            (
                HostName::Ip(IpAddr::V4(std::net::Ipv4Addr::LOCALHOST)),
                None,
            ),
            (
                HostName::Ip(IpAddr::V6(std::net::Ipv6Addr::LOCALHOST)),
                None,
            ),
        ];
        if !bind.ip().is_unspecified() {
            hosts.push((HostName::Ip(bind.ip()), None));
        }
        let mut any = false;
        for c in configured {
            if c == "*" {
                any = true;
            } else if let Some(h) = parse_host(c) {
                hosts.push(h);
            } else {
                tracing::warn!(entry = %c, "http.allowed_hosts: not a host; left out");
            }
        }
        AllowedHosts { any, hosts }
    }

    /// Whether a request with `host` (the `Host` header or the request
    /// target's authority) that came in on `local` is answered. No host at
    /// all is allowed: no browser sends such a request.
    pub fn allows(&self, host: Option<&str>, local: Option<SocketAddr>) -> bool {
        let Some(host) = host else {
            return true;
        };
        if self.any {
            return true;
        }
        let Some((name, port)) = parse_host(host) else {
            return false;
        };
        // An IPv4 client of a dual-stack socket is at an IPv4-mapped address.
        let local = local.map(|l| l.ip().to_canonical());
        if local.is_some_and(|ip| !ip.is_unspecified() && name == HostName::Ip(ip)) {
            return true;
        }
        self.hosts
            .iter()
            .any(|(h, p)| *h == name && (p.is_none() || *p == port))
    }
}

/// One of at most `max` places, counted in a shared counter and given back
/// when dropped (also when a handler panics).
struct Held(Arc<std::sync::atomic::AtomicUsize>);

impl Held {
    /// A place, or `None` when all `max` are taken.
    fn take(counter: &Arc<std::sync::atomic::AtomicUsize>, max: usize) -> Option<Held> {
        if counter.fetch_add(1, Ordering::SeqCst) >= max {
            counter.fetch_sub(1, Ordering::SeqCst);
            return None;
        }
        Some(Held(counter.clone()))
    }
}

impl Drop for Held {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// What the handlers share.
#[derive(Debug, Clone)]
pub struct AppState {
    /// The loop's shared state.
    pub shared: Arc<Shared>,
    /// The control token (none: control refused).
    pub token: Option<Arc<str>>,
    /// Commands to the loop.
    pub control: tokio::sync::mpsc::Sender<Control>,
    /// The request bounds' counters.
    pub limits: Arc<Limits>,
    /// The `Host` headers answered.
    pub hosts: Arc<AllowedHosts>,
}

fn busy(code: StatusCode, msg: &str) -> Response {
    let mut r = error(code, msg);
    r.headers_mut()
        .insert(header::RETRY_AFTER, header::HeaderValue::from_static("1"));
    r
}

/// The bounds every request passes before its handler, and every error
/// answered as JSON.
async fn guard(
    State(s): State<AppState>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    json_errors(bounded(&s, req, next).await).await
}

/// An error response that is not JSON (axum's rejections, an unknown path
/// or method) as `{"error": its text}`, its status and headers kept.
async fn json_errors(r: Response) -> Response {
    let code = r.status();
    let is_json = r
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|c| c.to_str().ok())
        .is_some_and(|c| c.starts_with("application/json"));
    if !(code.is_client_error() || code.is_server_error()) || is_json {
        return r;
    }
    let (mut parts, body) = r.into_parts();
    let text = axum::body::to_bytes(body, 64 * 1024)
        .await
        .map(|b| String::from_utf8_lossy(&b).trim().to_string())
        .unwrap_or_default();
    let msg = if text.is_empty() {
        code.canonical_reason().unwrap_or("error").to_lowercase()
    } else {
        text
    };
    parts.headers.remove(header::CONTENT_LENGTH);
    parts.headers.insert(
        header::CONTENT_TYPE,
        header::HeaderValue::from_static("application/json"),
    );
    Response::from_parts(
        parts,
        axum::body::Body::from(serde_json::json!({ "error": msg }).to_string()),
    )
}

async fn bounded(
    s: &AppState,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let local = req.extensions().get::<Peer>().and_then(|p| p.local);
    let host = req
        .headers()
        .get(header::HOST)
        .map(|h| h.to_str().unwrap_or("\u{fffd}"));
    let authority = req.uri().authority().map(|a| a.as_str());
    for h in [host, authority].into_iter().flatten() {
        if !s.hosts.allows(Some(h), local) {
            let shown: String = h.chars().take(80).collect();
            return error(
                StatusCode::MISDIRECTED_REQUEST,
                format!("host {shown:?} is not served here: add it to http.allowed_hosts"),
            );
        }
    }
    let uri_len = req.uri().path_and_query().map_or(0, |p| p.as_str().len());
    if uri_len > MAX_URI_BYTES {
        return error(
            StatusCode::URI_TOO_LONG,
            format!("request target of {uri_len} bytes; at most {MAX_URI_BYTES}"),
        );
    }
    let length = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let chunked = req.headers().contains_key(header::TRANSFER_ENCODING);
    if chunked || length.is_some_and(|n| n > MAX_BODY_BYTES) {
        return error(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!("request bodies are at most {MAX_BODY_BYTES} bytes, with a Content-Length"),
        );
    }
    if let Some(_held) = Held::take(&s.limits.in_flight, MAX_IN_FLIGHT) {
        next.run(req).await
    } else {
        busy(StatusCode::SERVICE_UNAVAILABLE, "too many requests at once")
    }
}

async fn not_found() -> Response {
    error(StatusCode::NOT_FOUND, "no such endpoint")
}

/// The router.
pub fn router(state: AppState) -> Router {
    Router::new()
        .route("/", get(page))
        .route("/status", get(status))
        .route("/measurements", get(measurements))
        .route("/measurements.csv", get(measurements_csv))
        .route("/events", get(events))
        .route(
            "/metrics",
            get(|State(s): State<AppState>| async move { super::metrics::response(&s.shared) }),
        )
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/stations/{name}/{action}", post(control))
        .fallback(not_found)
        .layer(axum::middleware::from_fn_with_state(state.clone(), guard))
        .with_state(state)
}

/// Accept connections on `listener` until the process ends: each served by
/// hyper's HTTP/1 with the header bounds, at most [`MAX_CONNECTIONS`] at
/// once.
async fn serve(listener: tokio::net::TcpListener, state: AppState) {
    let router = router(state.clone());
    let mut h1 = hyper::server::conn::http1::Builder::new();
    h1.timer(hyper_util::rt::TokioTimer::new())
        .header_read_timeout(Duration::from_secs(HEADER_READ_TIMEOUT_S))
        .max_buf_size(MAX_HEADER_BYTES)
        .max_header_size(MAX_HEADER_BYTES)
        .max_headers(MAX_HEADERS);
    let mut refused: u64 = 0;
    let mut said = Instant::now();
    loop {
        let (stream, remote) = match listener.accept().await {
            Ok(c) => c,
            Err(e) => {
                // Out of descriptors, most likely: let some close.
                tracing::warn!(error = %e, "HTTP accept");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let Some(held) = Held::take(&state.limits.connections, MAX_CONNECTIONS) else {
            // Answered 503 and closed: an excess connection never waits in a
            // queue. Up to MAX_REFUSING at once linger (at most
            // REFUSE_LINGER) reading what their clients sent, so the answer
            // is not lost to a reset; beyond, they are closed at once.
            if let Some(refusing) = Held::take(&state.limits.refusing, MAX_REFUSING) {
                tokio::spawn(refuse(stream, refusing));
            } else {
                drop(stream);
            }
            refused += 1;
            if said.elapsed() > Duration::from_secs(60) {
                tracing::warn!(
                    refused,
                    max = MAX_CONNECTIONS,
                    "HTTP connections refused: too many open"
                );
                said = Instant::now();
            }
            continue;
        };
        let peer = Peer {
            remote,
            local: stream.local_addr().ok(),
        };
        let router = router.clone();
        let service =
            hyper::service::service_fn(move |mut req: hyper::Request<hyper::body::Incoming>| {
                req.extensions_mut().insert(peer);
                let mut router = router.clone();
                // A Router is always ready (axum's docs), so no poll_ready.
                tower_service::Service::call(&mut router, req)
            });
        let conn = h1.serve_connection(hyper_util::rt::TokioIo::new(stream), service);
        tokio::spawn(async move {
            if let Err(e) = conn.await {
                tracing::debug!(error = %e, client = %remote, "HTTP connection");
            }
            drop(held);
        });
    }
}

/// Excess connections being answered 503 at once.
const MAX_REFUSING: usize = 64;
/// Longest an excess connection is kept to deliver its 503.
const REFUSE_LINGER: Duration = Duration::from_secs(1);

/// Answer an excess connection 503, read what its client sent (for at most
/// [`REFUSE_LINGER`]) and close it.
async fn refuse(mut stream: tokio::net::TcpStream, held: Held) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let _ = tokio::time::timeout(REFUSE_LINGER, async {
        stream.write_all(OVER_CAP).await?;
        stream.shutdown().await?;
        let mut sink = [0u8; 1024];
        while stream.read(&mut sink).await? > 0 {}
        Ok::<_, std::io::Error>(())
    })
    .await;
    drop(held);
}

/// The answer to a connection beyond [`MAX_CONNECTIONS`].
const OVER_CAP: &[u8] = b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\n\
Content-Length: 38\r\nRetry-After: 1\r\nConnection: close\r\n\r\n{\"error\":\"too many connections open\"}\n";

/// Bind `addr` now (a bad address or a port in use is an error at start),
/// then serve on a thread of its own until the process ends. Returns the
/// bound address (port 0 picks one).
pub fn spawn(addr: SocketAddr, state: AppState) -> std::io::Result<SocketAddr> {
    let listener = std::net::TcpListener::bind(addr)?;
    listener.set_nonblocking(true)?;
    let local = listener.local_addr()?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    std::thread::Builder::new()
        .name("rheod-http".into())
        .spawn(move || {
            rt.block_on(async move {
                match tokio::net::TcpListener::from_std(listener) {
                    Ok(l) => serve(l, state).await,
                    Err(e) => tracing::error!(error = %e, "HTTP listener"),
                }
            });
        })?;
    Ok(local)
}

fn json_response(code: StatusCode, v: serde_json::Value) -> Response {
    (
        code,
        [(header::CONTENT_TYPE, "application/json")],
        v.to_string(),
    )
        .into_response()
}

fn error(code: StatusCode, msg: impl Into<String>) -> Response {
    json_response(code, serde_json::json!({"error": msg.into()}))
}

/// `/status`, with ages at `now`: a view of the [`Status`] that serde
/// prints as it is (the fields in the order of their names, as `/status`
/// always had them). Borrowed: serialise it while the snapshot is held.
pub fn status_json(st: &Status, ready: bool, now: f64) -> StatusView<'_> {
    let stations = st
        .stations
        .iter()
        .map(|s| StationView {
            active_faults: s
                .active_fault
                .iter()
                .map(|f| EventLine {
                    event: "fault",
                    t_s: f.at_s,
                    id: None,
                    body: f,
                })
                .collect(),
            calibrating: s.calibrating.as_ref(),
            calibration: s.calibration.as_ref(),
            cycle: s.cycle,
            faults: &s.faults,
            interface: &s.interface,
            kind: s.kind,
            last_measurement: s.last_measurement.as_deref(),
            last_measurement_age_s: s.last_measurement_unix_s.map(|t| (now - t).max(0.0)),
            last_mud_report: s.last_mud_report.as_ref(),
            measurements: s.measurements,
            name: &s.name,
            phase: s.phase,
            readings: s
                .readings
                .iter()
                .map(|(tag, r)| {
                    (
                        *tag,
                        ReadingView {
                            age_s: (now - r.unix_s).max(0.0),
                            sensor_fault: r.sensor_fault,
                            unit: r.unit,
                            value: r.value,
                        },
                    )
                })
                .collect(),
            slot: s.slot,
            time_in_phase_s: (now - s.phase_since_unix_s).max(0.0),
        })
        .collect();
    StatusView {
        bus_state: st.bus_state.tag(),
        buses: st
            .buses
            .iter()
            .map(|b| BusView {
                interface: &b.interface,
                losses: b.stats.losses,
                rx_frames: b.stats.rx_frames,
                state: b.state.tag(),
                tx_failed: b.stats.tx_failed,
                tx_frames: b.stats.tx_frames,
            })
            .collect(),
        now_unix_s: now,
        ready,
        started_unix_s: st.started_unix_s,
        stations,
        store: StoreView {
            dropped: st.store_dropped,
            entries_written: st.store_entries,
            fault: st.store_fault.as_deref(),
            pending: st.store_pending,
        },
        mqtt: st.fleet.as_ref(),
    }
}

/// `/status` (see [`status_json`]).
#[derive(Debug, Serialize)]
pub struct StatusView<'a> {
    /// Every bus's: a lost one's when any is lost.
    bus_state: &'static str,
    /// Each CAN interface, in the stations' bus order.
    buses: Vec<BusView<'a>>,
    now_unix_s: f64,
    ready: bool,
    started_unix_s: f64,
    stations: Vec<StationView<'a>>,
    store: StoreView<'a>,
    /// The fleet publisher, with `[mqtt]`.
    #[serde(skip_serializing_if = "Option::is_none")]
    mqtt: Option<&'a super::sink::FleetStatus>,
}

#[derive(Debug, Serialize)]
struct StoreView<'a> {
    dropped: u64,
    entries_written: u64,
    fault: Option<&'a str>,
    pending: usize,
}

/// One CAN interface on `/status`: its state and its counters as of the
/// last tick.
#[derive(Debug, Serialize)]
struct BusView<'a> {
    interface: &'a str,
    losses: u64,
    rx_frames: u64,
    state: &'static str,
    tx_failed: u64,
    tx_frames: u64,
}

/// One station on `/status`.
#[derive(Debug, Serialize)]
struct StationView<'a> {
    /// The latched fault as its event line (none or one).
    active_faults: Vec<EventLine<'a, FaultRecord>>,
    calibrating: Option<&'a CalibrationProgress>,
    calibration: Option<&'a rheo_core::calibration::CalibrationCite>,
    cycle: u64,
    faults: &'a BTreeMap<InterlockKind, u64>,
    /// The CAN interface it is on.
    interface: &'a str,
    kind: &'static str,
    /// The stored line, as it is.
    last_measurement: Option<&'a RawValue>,
    last_measurement_age_s: Option<f64>,
    last_mud_report: Option<&'a MudReport>,
    measurements: u64,
    name: &'a str,
    phase: PhaseName,
    readings: BTreeMap<&'static str, ReadingView>,
    slot: u8,
    time_in_phase_s: f64,
}

#[derive(Debug, Serialize)]
struct ReadingView {
    age_s: f64,
    sensor_fault: bool,
    unit: &'static str,
    value: f64,
}

/// The `/status` text: serialised while the snapshot is held (briefly; the
/// loop and the writer publish past readers, never waiting on them long).
fn status_text(s: &AppState, now: f64) -> String {
    let ready = s.shared.ready.load(Ordering::SeqCst);
    let st = s.shared.status();
    serde_json::to_string(&status_json(&st, ready, now)).unwrap_or_else(|e| {
        tracing::error!(error = %e, "/status not serialised");
        "{}".into()
    })
}

async fn status(State(s): State<AppState>) -> Response {
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, "application/json")],
        status_text(&s, unix_now_s()),
    )
        .into_response()
}

/// Hours of measurements the page's plot shows (its `HOURS`).
pub const PAGE_HOURS: f64 = 6.0;

/// What the page plots of a stored measurement.
#[derive(Debug, Default, serde::Deserialize)]
struct PlotFields {
    apparent_viscosity_pa_s: Option<f64>,
    density_kg_m3: Option<f64>,
    viscosity_pa_s: Option<f64>,
}

/// One point of the page's plot (fields in the order of their names).
#[derive(Debug, Serialize)]
struct PlotPoint<'a> {
    apparent_viscosity_pa_s: Option<f64>,
    density_kg_m3: Option<f64>,
    station: &'a str,
    unix_s: f64,
    viscosity_pa_s: Option<f64>,
}

/// The page with its first state in it (`INITIAL`): the status and the
/// plot's points, so that it shows at once, without waiting for its own
/// requests. A store that cannot be read gives an empty plot, not an error.
async fn page(State(s): State<AppState>) -> Response {
    let now = unix_now_s();
    let status = status_text(&s, now);
    let since = now - PAGE_HOURS * 3600.0;
    let q = MeasurementsQuery {
        since: Some(since),
        limit: Some(5000),
        ..MeasurementsQuery::default()
    };
    let entries = match load(&s, &q).await {
        Ok((entries, _)) => entries,
        Err(_) => Vec::new(),
    };
    let points: Vec<PlotPoint<'_>> = entries
        .iter()
        .map(|e| {
            // The three plotted fields, read from the stored line (a line
            // without them plots nothing).
            let f: PlotFields = serde_json::from_str(&e.body).unwrap_or_default();
            PlotPoint {
                apparent_viscosity_pa_s: f.apparent_viscosity_pa_s,
                density_kg_m3: f.density_kg_m3,
                station: &e.station,
                unix_s: e.unix_s,
                viscosity_pa_s: f.viscosity_pa_s,
            }
        })
        .collect();
    // `</` would end the script element early.
    #[derive(Serialize)]
    struct Initial<'a> {
        status: &'a RawValue,
        points: Vec<PlotPoint<'a>>,
        since: f64,
    }
    // `status_text` makes JSON (or `{}`); `null` would be a blank page.
    let status = RawValue::from_string(status).unwrap_or_default();
    let initial = serde_json::to_string(&Initial {
        status: &status,
        points,
        since,
    })
    .unwrap_or_else(|_| "null".into())
    .replace("</", "<\\/");
    Html(PAGE.replacen("/*INITIAL*/null", &initial, 1)).into_response()
}

#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct MeasurementsQuery {
    station: Option<String>,
    /// Unix seconds.
    since: Option<f64>,
    /// Walk forward: the oldest `limit` with a larger id.
    after_id: Option<i64>,
    /// Walk back: the newest `limit` with a smaller id.
    before_id: Option<i64>,
    limit: Option<usize>,
    /// `json` or `csv` (overrides Accept).
    format: Option<String>,
}

/// The paging contract of `/measurements`: items are always in increasing
/// `id` order. With `after_id` a page is the oldest `limit` entries above
/// it (forward); otherwise the newest `limit` below `before_id`, or the
/// newest of all (back). `since` and `station` filter either way. A full
/// page has a next one: `Link: <...>; rel="next"`, whose cursor is the
/// page's last id (forward) or first id (back); a shorter page is the last
/// (forward: for now, ask again with its last id). Ids never repeat, so a
/// walk sees each stored measurement once.
fn page_of(q: &MeasurementsQuery, limit: usize) -> store::Page<'_> {
    store::Page {
        kinds: store::MEASUREMENT_KINDS,
        station: q.station.as_deref(),
        since_unix_s: q.since,
        after_id: q.after_id,
        before_id: q.before_id,
        limit,
    }
}

/// `text` percent-encoded for a query value.
fn query_value(text: &str) -> String {
    let mut out = String::new();
    for b in text.bytes() {
        if b.is_ascii_alphanumeric() || b"-._~".contains(&b) {
            out.push(char::from(b));
        } else {
            let _ = write!(out, "%{b:02X}");
        }
    }
    out
}

/// The `Link` of the page after `entries` (see [`page_of`]), on `path`.
fn next_link(path: &str, q: &MeasurementsQuery, limit: usize, entries: &[Entry]) -> Option<String> {
    if entries.len() < limit {
        return None;
    }
    let mut url = format!("{path}?limit={limit}");
    if let Some(st) = &q.station {
        let _ = write!(url, "&station={}", query_value(st));
    }
    if let Some(t) = q.since {
        let _ = write!(url, "&since={t}");
    }
    if q.after_id.is_some() {
        let _ = write!(url, "&after_id={}", entries.last()?.id);
        if let Some(b) = q.before_id {
            let _ = write!(url, "&before_id={b}");
        }
    } else {
        let _ = write!(url, "&before_id={}", entries.first()?.id);
    }
    if let Some(f) = &q.format {
        let _ = write!(url, "&format={}", query_value(f));
    }
    Some(format!("<{url}>; rel=\"next\""))
}

/// The page `q` asks for and its limit, or the error to answer.
async fn load(s: &AppState, q: &MeasurementsQuery) -> Result<(Vec<Entry>, usize), Response> {
    if q.since.is_some_and(|t| !t.is_finite()) {
        return Err(error(StatusCode::BAD_REQUEST, "since must be Unix seconds"));
    }
    let limit = q.limit.unwrap_or(100);
    if limit == 0 || limit > MAX_LIMIT {
        return Err(error(
            StatusCode::BAD_REQUEST,
            format!("limit must be 1 to {MAX_LIMIT}"),
        ));
    }
    if let (Some(a), Some(b)) = (q.after_id, q.before_id) {
        if a >= b {
            return Err(error(
                StatusCode::BAD_REQUEST,
                format!("after_id ({a}) must be below before_id ({b})"),
            ));
        }
    }
    let dir = s.shared.data_dir.clone();
    let owned = MeasurementsQuery {
        station: q.station.clone(),
        format: None,
        ..*q
    };
    let r = tokio::task::spawn_blocking(move || {
        let conn = store::open_reader(&dir)?;
        store::page(&conn, &page_of(&owned, limit))
    })
    .await;
    match r {
        Ok(Ok(v)) => Ok((v, limit)),
        Ok(Err(e)) => {
            // A damaged file: the store writer checks it and moves it aside.
            s.shared.corruption_seen(&e);
            Err(error(StatusCode::SERVICE_UNAVAILABLE, e.to_string()))
        }
        Err(e) => Err(error(StatusCode::INTERNAL_SERVER_ERROR, e.to_string())),
    }
}

fn wants_csv(headers: &HeaderMap, q: &MeasurementsQuery) -> bool {
    match q.format.as_deref() {
        Some(f) => f == "csv",
        None => headers
            .get(header::ACCEPT)
            .and_then(|a| a.to_str().ok())
            .is_some_and(|a| a.contains("text/csv")),
    }
}

/// The query, or a JSON 400 saying what is wrong with it.
fn measurements_query(
    q: Result<UrlQuery<MeasurementsQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<MeasurementsQuery, Response> {
    match q {
        Ok(UrlQuery(q)) => Ok(q),
        Err(e) => Err(error(StatusCode::BAD_REQUEST, e.body_text())),
    }
}

/// One stored measurement as a `/measurements` item, appended to `out`:
/// `{"id":N,"unix_s":T,` and then the stored line's own fields, byte for
/// byte (never parsed and printed again, so every number is the stored
/// one). A stored line that is not a JSON object gives an item with an
/// `error` instead.
pub fn push_item(out: &mut String, e: &Entry) {
    let unix_s = serde_json::Value::from(e.unix_s);
    let _ = write!(out, "{{\"id\":{},\"unix_s\":{unix_s}", e.id);
    let body = e.body.trim();
    let valid = serde_json::from_str::<serde::de::IgnoredAny>(body).is_ok();
    match body.strip_prefix('{').and_then(|b| b.strip_suffix('}')) {
        Some(fields) if valid => {
            let fields = fields.trim();
            if !fields.is_empty() {
                out.push(',');
                out.push_str(fields);
            }
            out.push('}');
        }
        _ => {
            let _ = write!(
                out,
                ",\"station\":{},\"error\":\"the stored line is not a JSON object\"}}",
                serde_json::Value::from(e.station.as_str())
            );
        }
    }
}

/// The JSON array of `entries` as `/measurements` items.
pub fn items_json(entries: &[Entry]) -> String {
    let mut out = String::from("[");
    for (i, e) in entries.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        push_item(&mut out, e);
    }
    out.push(']');
    out
}

fn with_link(mut r: Response, link: Option<String>) -> Response {
    if let Some(v) = link.and_then(|l| header::HeaderValue::from_str(&l).ok()) {
        r.headers_mut().insert(header::LINK, v);
    }
    r
}

async fn measurements(
    State(s): State<AppState>,
    headers: HeaderMap,
    q: Result<UrlQuery<MeasurementsQuery>, axum::extract::rejection::QueryRejection>,
) -> Response {
    let q = match measurements_query(q) {
        Ok(q) => q,
        Err(r) => return r,
    };
    if q.format
        .as_deref()
        .is_some_and(|f| f != "csv" && f != "json")
    {
        return error(StatusCode::BAD_REQUEST, "format must be json or csv");
    }
    let (entries, limit) = match load(&s, &q).await {
        Ok(e) => e,
        Err(r) => return r,
    };
    let link = next_link("/measurements", &q, limit, &entries);
    if wants_csv(&headers, &q) {
        return with_link(csv_response(&entries), link);
    }
    let r = (
        StatusCode::OK,
        [(header::CONTENT_TYPE, "application/json")],
        items_json(&entries),
    )
        .into_response();
    with_link(r, link)
}

async fn measurements_csv(
    State(s): State<AppState>,
    q: Result<UrlQuery<MeasurementsQuery>, axum::extract::rejection::QueryRejection>,
) -> Response {
    let q = match measurements_query(q) {
        Ok(q) => q,
        Err(r) => return r,
    };
    match load(&s, &q).await {
        Ok((e, limit)) => with_link(
            csv_response(&e),
            next_link("/measurements.csv", &q, limit, &e),
        ),
        Err(r) => r,
    }
}

/// `YYYY-MM-DDThh:mm:ss.sssZ` of Unix seconds (civil from days, H. Hinnant).
pub fn utc(unix_s: f64) -> String {
    let ms = (unix_s * 1e3).round() as i64;
    let (days, ms_of_day) = (ms.div_euclid(86_400_000), ms.rem_euclid(86_400_000));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    let s = ms_of_day / 1000;
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{:03}Z",
        s / 3600,
        s / 60 % 60,
        s % 60,
        ms_of_day % 1000
    )
}

/// The columns of the measurement CSV.
const CSV_COLUMNS: [&str; 21] = [
    "id",
    "time_utc",
    "unix_s",
    "station",
    "kind",
    "viscosity_pa_s",
    "viscosity_std_pa_s",
    "reference_shear_rate_1_s",
    "density_kg_m3",
    "density_std_kg_m3",
    "model",
    "yield_stress_pa",
    "yield_stress_std_pa",
    "flow_behaviour_n",
    "flow_behaviour_n_std",
    "consistency_pa_sn",
    "flags",
    "gel_10s_pa",
    "gel_10s_std_pa",
    "gel_10min_pa",
    "gel_10min_std_pa",
];

/// A stored field as CSV text: empty for none, a number as the store has
/// it (every digit of the double), anything else as its text.
fn csv_text(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::Null => String::new(),
        serde_json::Value::Number(n) => n.to_string(),
        serde_json::Value::String(s) => s.clone(),
        o => o.to_string(),
    }
}

/// The CSV of measurement entries (RFC 4180, CRLF; the `csv` crate quotes
/// a field only when it must).
pub fn csv(entries: &[Entry]) -> String {
    let mut w = ::csv::WriterBuilder::new()
        .terminator(::csv::Terminator::CRLF)
        .from_writer(Vec::new());
    let mut rows = || -> ::csv::Result<()> {
        w.write_record(CSV_COLUMNS)?;
        for e in entries {
            let v: serde_json::Value = serde_json::from_str(&e.body).unwrap_or_default();
            let pick = |a: &str, b: &str| {
                if v[a].is_null() {
                    csv_text(&v[b])
                } else {
                    csv_text(&v[a])
                }
            };
            let flags = v["flags"]
                .as_array()
                .map(|f| {
                    f.iter()
                        .filter_map(|x| x.as_str())
                        .collect::<Vec<_>>()
                        .join(" ")
                })
                .unwrap_or_default();
            let mut row = vec![
                e.id.to_string(),
                utc(e.unix_s),
                e.unix_s.to_string(),
                e.station.clone(),
                e.kind.clone(),
                pick("viscosity_pa_s", "apparent_viscosity_pa_s"),
            ];
            row.extend(
                [
                    "viscosity_std_pa_s",
                    "reference_shear_rate_1_s",
                    "density_kg_m3",
                    "density_std_kg_m3",
                    "model",
                    "yield_stress_pa",
                    "yield_stress_std_pa",
                    "flow_behaviour_n",
                    "flow_behaviour_n_std",
                ]
                .iter()
                .map(|k| csv_text(&v[*k])),
            );
            row.push(pick("consistency_k_pa_sn", "consistency_m_pa_sn"));
            row.push(flags);
            row.extend(
                [
                    "gel_10s_pa",
                    "gel_10s_std_pa",
                    "gel_10min_pa",
                    "gel_10min_std_pa",
                ]
                .iter()
                .map(|k| csv_text(&v[*k])),
            );
            w.write_record(&row)?;
        }
        Ok(())
    };
    let written = rows();
    // Into a Vec: neither can fail but for memory; the text so far stands.
    if let Err(e) = written {
        tracing::error!(error = %e, "CSV not written whole");
    }
    let bytes = w
        .into_inner()
        .unwrap_or_else(|e| e.into_inner().get_ref().clone());
    String::from_utf8_lossy(&bytes).into_owned()
}

fn csv_response(entries: &[Entry]) -> Response {
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, "text/csv; charset=utf-8")],
        csv(entries),
    )
        .into_response()
}

async fn events(State(s): State<AppState>) -> Response {
    // Held by the stream: the count drops when the client goes.
    let Some(held) = Held::take(&s.limits.event_streams, MAX_EVENT_STREAMS) else {
        return busy(
            StatusCode::SERVICE_UNAVAILABLE,
            "too many /events streams open",
        );
    };
    let rx = s.shared.events.subscribe();
    let stream = futures_util::stream::unfold((rx, held), |(mut rx, held)| async move {
        loop {
            match rx.recv().await {
                Ok(e) => {
                    let ev = Event::default()
                        .id(e.id.to_string())
                        .event(e.kind.clone())
                        .data(e.body.clone());
                    return Some((Ok::<_, Infallible>(ev), (rx, held)));
                }
                // A slow reader misses some; the store has them all.
                Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                Err(tokio::sync::broadcast::error::RecvError::Closed) => return None,
            }
        }
    });
    Sse::new(stream)
        .keep_alive(KeepAlive::default())
        .into_response()
}

async fn healthz(State(s): State<AppState>) -> Response {
    let last = s.shared.last_tick_ms.load(Ordering::Relaxed) as f64 / 1e3;
    let age = unix_now_s() - last;
    if age < LIVENESS_S {
        (StatusCode::OK, "ok\n").into_response()
    } else {
        error(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("station loop silent for {age:.0} s"),
        )
    }
}

async fn readyz(State(s): State<AppState>) -> Response {
    if !s.shared.ready.load(Ordering::SeqCst) {
        return error(
            StatusCode::SERVICE_UNAVAILABLE,
            "starting: bus or store not open yet",
        );
    }
    if let Some(f) = s.shared.status().store_fault.clone() {
        return error(StatusCode::SERVICE_UNAVAILABLE, format!("store fault: {f}"));
    }
    (StatusCode::OK, "ready\n").into_response()
}

/// Equal in constant time for equal lengths (the token's length is not a
/// secret worth hiding).
pub fn token_matches(given: &[u8], expected: &[u8]) -> bool {
    if given.len() != expected.len() {
        return false;
    }
    given
        .iter()
        .zip(expected)
        .fold(0u8, |acc, (a, b)| acc | (a ^ b))
        == 0
}

/// The calibration a `POST /stations/{name}/calibrate?fluid=water&cycles=5`
/// asks for (both optional: the station's `calibration` settings), stamped
/// with the service's clock.
fn calibrate_request(
    query: &HashMap<String, String>,
) -> Result<rheo_core::calibration::CalibrateRequest, String> {
    if let Some(k) = query
        .keys()
        .find(|k| !matches!(k.as_str(), "fluid" | "cycles"))
    {
        return Err(format!("unknown parameter {k:?}: fluid and cycles"));
    }
    let fluid = match query.get("fluid") {
        None => None,
        Some(f) => Some(
            rheo_core::calibration::ReferenceFluid::parse(f)
                .ok_or(format!("fluid must be water or oil, got {f:?}"))?,
        ),
    };
    let cycles = match query.get("cycles") {
        None => None,
        Some(c) => Some(
            c.parse::<u32>()
                .ok()
                .filter(|c| (1..=1000).contains(c))
                .ok_or(format!("cycles must be 1 to 1000, got {c:?}"))?,
        ),
    };
    Ok(rheo_core::calibration::CalibrateRequest {
        fluid,
        cycles,
        at: utc(unix_now_s()),
    })
}

/// A control request. The token is always compared (in constant time), so
/// the right one is never refused for anyone's failures: a wrong one counts
/// against its client's own bucket (401, then 429 while it is empty), a
/// right one against the operator's (429 while empty; never for `abort`).
async fn control(
    State(s): State<AppState>,
    headers: HeaderMap,
    peer: Option<axum::Extension<Peer>>,
    Path((name, action)): Path<(String, String)>,
    query: Result<UrlQuery<HashMap<String, String>>, axum::extract::rejection::QueryRejection>,
) -> Response {
    let Some(token) = &s.token else {
        return error(
            StatusCode::UNAUTHORIZED,
            "control over HTTP is off: no http.token in the config",
        );
    };
    let given = headers
        .get(header::AUTHORIZATION)
        .and_then(|h| h.to_str().ok())
        .and_then(|h| h.strip_prefix("Bearer "))
        .unwrap_or("");
    if !token_matches(given.as_bytes(), token.as_bytes()) {
        let client = peer.map(|p| p.remote.ip());
        if !s.limits.take_failure(client) {
            return busy(
                StatusCode::TOO_MANY_REQUESTS,
                "too many failed authentications from this client; wait",
            );
        }
        let mut r = error(StatusCode::UNAUTHORIZED, "a valid bearer token is required");
        r.headers_mut().insert(
            header::WWW_AUTHENTICATE,
            header::HeaderValue::from_static("Bearer"),
        );
        return r;
    }
    let mut calibrate = None;
    let command = match action.as_str() {
        "start" => OperatorCommand::Start,
        "stop" => OperatorCommand::Stop,
        "abort" => OperatorCommand::Abort,
        // The next cycles as a calibration (the station starts cycling).
        "calibrate" => match query
            .map_err(|e| e.body_text())
            .and_then(|UrlQuery(q)| calibrate_request(&q))
        {
            Ok(req) => {
                calibrate = Some(req);
                OperatorCommand::Start
            }
            Err(e) => return error(StatusCode::BAD_REQUEST, e),
        },
        other => {
            return error(
                StatusCode::NOT_FOUND,
                format!("no action {other:?}: start, stop, abort or calibrate"),
            )
        }
    };
    let action = if calibrate.is_some() {
        "calibrate"
    } else {
        action.as_str()
    };
    if command != OperatorCommand::Abort && !s.limits.take_control() {
        return busy(
            StatusCode::TOO_MANY_REQUESTS,
            "too many control requests; wait a second",
        );
    }
    let (reply, answer) = tokio::sync::oneshot::channel();
    if s.control
        .send(Control {
            station: name.clone(),
            command,
            calibrate,
            reply,
        })
        .await
        .is_err()
    {
        return error(
            StatusCode::SERVICE_UNAVAILABLE,
            "the station loop is not running",
        );
    }
    match answer.await {
        Ok(Ok(())) => json_response(
            StatusCode::OK,
            serde_json::json!({"station": name, "action": action, "applied": true}),
        ),
        // No such station; else a station that cannot do it (a helical
        // one asked to calibrate, a calibration its configuration lacks).
        Ok(Err(e)) if e.starts_with("no station") => error(StatusCode::NOT_FOUND, e),
        Ok(Err(e)) => error(StatusCode::CONFLICT, e),
        Err(_) => error(StatusCode::SERVICE_UNAVAILABLE, "the station loop stopped"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_of_known_instants() {
        assert_eq!(utc(0.0), "1970-01-01T00:00:00.000Z");
        assert_eq!(utc(1_765_497_600.25), "2025-12-12T00:00:00.250Z");
        assert_eq!(utc(951_782_400.0), "2000-02-29T00:00:00.000Z");
    }

    #[test]
    fn tokens_compare_whole() {
        assert!(token_matches(b"0123456789abcdef", b"0123456789abcdef"));
        assert!(!token_matches(b"0123456789abcdeX", b"0123456789abcdef"));
        assert!(!token_matches(b"0123456789abcde", b"0123456789abcdef"));
        assert!(!token_matches(b"", b"0123456789abcdef"));
    }

    #[test]
    fn hosts_are_the_loopback_names_the_bind_address_and_the_configured() {
        let bind: SocketAddr = "10.1.2.3:8080".parse().unwrap();
        let h = AllowedHosts::new(&["Rig-PC.local".into(), "proxy:9000".into()], bind);
        for ok in [
            "localhost",
            "LOCALHOST:8080",
            "localhost.:1",
            "127.0.0.1",
            "127.0.0.1:8080",
            "[::1]",
            "[::1]:8080",
            "10.1.2.3:8080",
            "rig-pc.local:8080",
            "proxy:9000",
        ] {
            assert!(h.allows(Some(ok), None), "{ok}");
        }
        for bad in [
            "evil.example",
            "evil.example:8080",
            "localhost.evil.example",
            "127.0.0.2",
            "proxy:9001",
            "proxy",
            "[::1",
            "",
            "a b",
        ] {
            assert!(!h.allows(Some(bad), None), "{bad}");
        }
        // The address the client connected to (a 0.0.0.0 bind), and no Host.
        let any: SocketAddr = "0.0.0.0:8080".parse().unwrap();
        let h = AllowedHosts::new(&[], any);
        assert!(!h.allows(Some("192.168.1.9:8080"), None));
        assert!(h.allows(Some("192.168.1.9:8080"), "192.168.1.9:8080".parse().ok()));
        assert!(h.allows(
            Some("192.168.1.9"),
            "[::ffff:192.168.1.9]:8080".parse().ok()
        ));
        assert!(h.allows(None, None));
        assert!(AllowedHosts::new(&["*".into()], any).allows(Some("evil.example"), None));
        assert!(host_entry_problem("rig-pc:80").is_none());
        assert!(host_entry_problem("http://rig-pc/").is_some());
    }

    #[test]
    fn a_clients_failures_never_empty_another_bucket() {
        let l = Limits::default();
        let (a, b) = (
            Some("10.0.0.1".parse().unwrap()),
            Some("10.0.0.2".parse().unwrap()),
        );
        let burst = FAIL_BURST as usize;
        assert!((0..burst).all(|_| l.take_failure(a)));
        assert!(!l.take_failure(a), "a's bucket is empty");
        assert!(l.take_failure(b), "b's is not");
        assert!(
            (0..CONTROL_BURST as usize).all(|_| l.take_control()),
            "nor the operator's"
        );
    }

    #[test]
    fn items_carry_the_stored_line_byte_for_byte_with_the_id() {
        // The issue's number: parsed by serde_json's default parser and
        // printed again it came back as 3.058e-6, another double.
        let body = r#"{"record":"cycle","station":"m","viscosity_pa_s":3.0579999999999998e-6,"n":[0.1,1e300]}"#;
        let e = Entry {
            id: 42,
            unix_s: 1_765_497_600.125,
            station: "m".into(),
            kind: "cycle".into(),
            body: body.into(),
        };
        let empty = Entry {
            id: 43,
            body: "{}".into(),
            ..e.clone()
        };
        let broken = Entry {
            id: 44,
            body: "{\"cut".into(),
            ..e.clone()
        };
        let out = items_json(&[e, empty, broken]);
        assert_eq!(
            out,
            format!(
                "[{{\"id\":42,\"unix_s\":1765497600.125,{}}},{{\"id\":43,\"unix_s\":1765497600.125}},\
                 {{\"id\":44,\"unix_s\":1765497600.125,\"station\":\"m\",\"error\":\"the stored line is not a JSON object\"}}]",
                &body[1..body.len() - 1]
            )
        );
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!(v[0]["viscosity_pa_s"].as_f64(), Some(3.0579999999999998e-6));
    }

    #[test]
    fn the_csv_keeps_every_stored_double() {
        // float_roundtrip: the CSV parses the line to the very double stored.
        let x = 3.0579999999999998e-6_f64;
        let e = Entry {
            id: 1,
            unix_s: 0.0,
            station: "m".into(),
            kind: "cycle".into(),
            body: format!("{{\"viscosity_pa_s\":{}}}", serde_json::Value::from(x)),
        };
        let c = csv(&[e]);
        let field = c.lines().nth(1).unwrap().split(',').nth(5).unwrap();
        assert_eq!(
            field.parse::<f64>().unwrap().to_bits(),
            x.to_bits(),
            "{field}"
        );
    }

    #[test]
    fn a_csv_reader_reads_the_export_back_field_for_field() {
        let e = Entry {
            id: 3,
            unix_s: 1.25,
            station: "rig \"A\",\r\nmarsh".into(),
            kind: "interval".into(),
            body: r#"{"apparent_viscosity_pa_s":0.031,"model":"power_law","flags":["turbulent"]}"#
                .into(),
        };
        let c = csv(&[e]);
        let mut r = ::csv::Reader::from_reader(c.as_bytes());
        let header: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
        assert_eq!(header, CSV_COLUMNS);
        let rows: Vec<::csv::StringRecord> = r.records().map(Result::unwrap).collect();
        assert_eq!(rows.len(), 1, "{c}");
        let row = &rows[0];
        assert_eq!(row.len(), CSV_COLUMNS.len());
        assert_eq!(&row[3], "rig \"A\",\r\nmarsh", "{c}");
        assert_eq!(&row[5], "0.031", "the apparent viscosity of an interval");
        assert_eq!(&row[10], "power_law");
        assert_eq!(&row[16], "turbulent");
        assert_eq!(&row[17], "", "no gel");
    }

    #[test]
    fn csv_quotes_what_needs_quoting() {
        let e = Entry {
            id: 7,
            unix_s: 0.5,
            station: "marsh,1".into(),
            kind: "cycle".into(),
            body: r#"{"viscosity_pa_s":0.02,"reference_shear_rate_1_s":511.0,"density_kg_m3":870.0,"model":"herschel_bulkley","yield_stress_pa":5.1,"flags":["gas_separated","step_not_steady"],"gel_10s_pa":2.5,"gel_10s_std_pa":0.1}"#.into(),
        };
        let c = csv(&[e]);
        let line = c.lines().nth(1).unwrap();
        // The gels last (a cycle without a 10-min one leaves it empty).
        assert_eq!(line, "7,1970-01-01T00:00:00.500Z,0.5,\"marsh,1\",cycle,0.02,,511.0,870.0,,herschel_bulkley,5.1,,,,,gas_separated step_not_steady,2.5,0.1,,");
    }
}
