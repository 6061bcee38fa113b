//! The station as a service (issue 5): what `rheod run` adds around the
//! station loop — the durable record store, the HTTP endpoints, the WITS0
//! feed, systemd's notify protocol — and the service part of the config.
//!
//! The station cores know nothing of this; [`sink::ServiceSink`] receives
//! what the loop in [`crate::run`] produces and hands it to the store writer
//! (a thread of its own), which commits it first and only then tells
//! stdout, the HTTP state, the event stream and the WITS0 port. Nothing here
//! may hold station logic.

pub mod check;
pub mod http;
pub mod metrics;
pub mod notify;
pub mod sink;
pub mod store;
pub mod units;
pub mod wits;

use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// `[http]`: the status endpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HttpConfig {
    /// Address to listen on (default `127.0.0.1:8080`; loopback unless the
    /// operator says otherwise). `"off"` disables HTTP.
    #[serde(default = "default_bind")]
    pub bind: String,
    /// Bearer token for `POST /stations/{name}/start|stop|abort`. Without a
    /// token (here or in `token_file`) control over HTTP is refused.
    #[serde(default)]
    pub token: Option<String>,
    /// File holding the token (first line), e.g. a systemd credential.
    #[serde(default)]
    pub token_file: Option<PathBuf>,
    /// `Host` headers answered besides the loopback names, the bind address
    /// and the address a client connected to: `name`, `name:port`, an
    /// address, or `"*"` for any (no DNS-rebinding guard). Others get 421.
    #[serde(default)]
    pub allowed_hosts: Vec<String>,
}

fn default_bind() -> String {
    "127.0.0.1:8080".into()
}

impl Default for HttpConfig {
    fn default() -> Self {
        HttpConfig {
            bind: default_bind(),
            token: None,
            token_file: None,
            allowed_hosts: Vec::new(),
        }
    }
}

/// `[store]`: the SQLite record store in the data directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoreConfig {
    /// Records older than this are deleted (default 365 days).
    #[serde(default = "default_retention_days")]
    pub retention_days: f64,
    /// Refuse to write (a `store_full` fault) when the file system holding
    /// the data directory has less free space than this (default 50 MB).
    #[serde(default = "default_min_free_bytes")]
    pub min_free_bytes: u64,
}

fn default_retention_days() -> f64 {
    365.0
}

fn default_min_free_bytes() -> u64 {
    50_000_000
}

impl Default for StoreConfig {
    fn default() -> Self {
        StoreConfig {
            retention_days: default_retention_days(),
            min_free_bytes: default_min_free_bytes(),
        }
    }
}

/// `[wits]`: WITS level 0 blocks to the rig's data system over a serial port.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WitsConfig {
    /// Serial device (`/dev/ttyS0`, `/dev/ttyUSB0`).
    pub port: String,
    /// Baud rate (default 9600).
    #[serde(default = "default_baud")]
    pub baud: u32,
    /// Items to send, as 4-digit record+item codes (default: every item
    /// [`wits::ITEMS`] knows: 0131, 0132, 2015, 2016, 2018, 2019, 2020, 2021,
    /// 2050–2055).
    #[serde(default = "wits::default_items")]
    pub items: Vec<String>,
    /// `oilfield` (ppg, cP, lbf/100 ft², s/qt; default) or `si`
    /// (kg/m³, mPa·s, Pa, s/qt).
    #[serde(default)]
    pub units: wits::Units,
    /// Per-station choices by station name (`[wits.stations.marsh-1]`):
    /// the density item and the sample location ([`wits::StationWits`]).
    #[serde(default)]
    pub stations: std::collections::BTreeMap<String, wits::StationWits>,
}

fn default_baud() -> u32 {
    9600
}

use crate::run::{run_stations, RunConfig, RunOptions, RunSummary};
use rheo_core::multi::StationSet;
use std::future::Future;
use std::io::Write;
use std::sync::Arc;
use transport::Transport;

/// The control token of `http`: the inline one, else the first line of
/// `token_file`.
pub fn load_token(http: &HttpConfig) -> Result<Option<String>, String> {
    if let Some(t) = &http.token {
        return Ok(Some(t.trim().to_string()));
    }
    match &http.token_file {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| format!("http.token_file {}: {e}", p.display()))?;
            let t = text.lines().next().unwrap_or("").trim().to_string();
            if t.len() < 16 {
                return Err(format!(
                    "http.token_file {}: the token must be at least 16 characters",
                    p.display()
                ));
            }
            Ok(Some(t))
        }
        None => Ok(None),
    }
}

/// Run the stations of `cfg` as the service: the store in its data directory, the
/// HTTP endpoints on `cfg.http.bind` (`ready` learns the bound address), the
/// WITS0 feed, systemd notification, JSON lines on `out`. Returns when
/// `shutdown` completes, every station in its safe state and every report
/// committed (or written to `out` as an `unstored` line).
pub async fn run_service<T: Transport, W: Write + Send + 'static>(
    cfg: &RunConfig,
    set: StationSet,
    bus: T,
    opts: RunOptions,
    shutdown: impl Future<Output = ()>,
    out: W,
    on_http: impl FnOnce(std::net::SocketAddr),
) -> Result<RunSummary, String> {
    let store = store::Store::open(&cfg.data_dir(), &cfg.store).map_err(|e| e.to_string())?;
    run_service_with_store(cfg, store, set, bus, opts, shutdown, out, on_http).await
}

/// [`run_service`] on a store already open (tests open it with a hook, a
/// slow disk).
#[allow(clippy::too_many_arguments)]
pub async fn run_service_with_store<T: Transport, W: Write + Send + 'static>(
    cfg: &RunConfig,
    store: store::Store,
    set: StationSet,
    bus: T,
    opts: RunOptions,
    shutdown: impl Future<Output = ()>,
    out: W,
    on_http: impl FnOnce(std::net::SocketAddr),
) -> Result<RunSummary, String> {
    let data_dir = cfg.data_dir();
    let token = load_token(&cfg.http)?;
    let (mut sink, shared) = sink::ServiceSink::new(&set, store, &data_dir, out, cfg.wits.clone())?;
    let (control_tx, control_rx) = tokio::sync::mpsc::channel(16);
    if cfg.http.bind != "off" {
        let addr: std::net::SocketAddr = cfg
            .http
            .bind
            .parse()
            .map_err(|_| format!("http.bind: {:?} is not an address:port", cfg.http.bind))?;
        let state = http::AppState {
            shared: shared.clone(),
            token: token.map(Into::into),
            control: control_tx,
            limits: Default::default(),
            hosts: Arc::new(http::AllowedHosts::new(&cfg.http.allowed_hosts, addr)),
        };
        let bound = http::spawn(addr, state).map_err(|e| format!("http.bind {addr}: {e}"))?;
        tracing::info!(%bound, "HTTP listening");
        on_http(bound);
    } else {
        drop(control_tx);
    }
    let result = run_stations(set, bus, opts, Some(control_rx), shutdown, &mut sink).await;
    // Every report the loop made is committed, or written out as unstored.
    let end = sink.finish();
    if end.unstored > 0 {
        eprintln!(
            "rheod: {} report(s) could not be stored; each is on stdout as an \"unstored\" line",
            end.unstored
        );
    }
    tracing::info!(
        committed = end.committed,
        unstored = end.unstored,
        "store writer done"
    );
    result.map_err(|e| e.to_string())
}
