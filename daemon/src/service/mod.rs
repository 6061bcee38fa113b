//! The station as a service (issue 5): what `rheod run` adds around the
//! station loop — the durable record store, the HTTP endpoints, the WITS0
//! feed, the fleet publisher (MQTT, Sparkplug B), systemd's notify
//! protocol — and the environment checks of the
//! config ([`check`]). The config itself is [`crate::config`]'s.
//!
//! The station cores know nothing of this; [`sink::ServiceSink`] receives
//! what the loop in [`crate::run`] produces and hands it to the store writer
//! (a thread of its own), which commits it first and only then tells
//! stdout, the HTTP state, the event stream and the WITS0 port. The fleet
//! publisher ([`fleet`]) reads the committed entries back from the store on
//! a thread of its own. Nothing here may hold station logic.

pub mod check;
pub mod fleet;
pub mod http;
pub mod metrics;
pub mod notify;
pub mod sink;
pub mod sparkplug;
#[allow(missing_docs, clippy::all)]
pub mod sparkplug_b;
pub mod store;
pub mod units;
pub mod wits;

/// The service's tables of the config, at their old paths (they are
/// [`crate::config`]'s).
pub use crate::config::{HttpConfig, StoreConfig, WitsConfig};

use crate::config::{RunConfig, RunConfigExt as _};
use crate::run::{run_stations, Buses, RunOptions, RunSummary};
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
    bus: Buses<T>,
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
    bus: Buses<T>,
    opts: RunOptions,
    shutdown: impl Future<Output = ()>,
    out: W,
    on_http: impl FnOnce(std::net::SocketAddr),
) -> Result<RunSummary, String> {
    let data_dir = cfg.data_dir();
    let token = load_token(&cfg.http)?;
    let interfaces: Vec<String> = bus
        .reports()
        .iter()
        .map(|r| r.interface.to_string())
        .collect();
    let (mut sink, shared) =
        sink::ServiceSink::new(&set, &interfaces, store, &data_dir, out, cfg.wits.clone())?;
    let fleet = match &cfg.mqtt {
        Some(m) => {
            let credentials = fleet::load_credentials(m).map_err(|problems| {
                problems
                    .iter()
                    .map(|(k, r)| format!("{k}: {r}"))
                    .collect::<Vec<_>>()
                    .join("\n")
            })?;
            let devices = cfg
                .marsh
                .iter()
                .map(|s| (s.name.clone(), sparkplug::DeviceKind::Marsh))
                .chain(
                    cfg.helical
                        .iter()
                        .map(|s| (s.name.clone(), sparkplug::DeviceKind::Helical)),
                )
                .chain(
                    cfg.concentric
                        .iter()
                        .map(|s| (s.name.clone(), sparkplug::DeviceKind::Concentric)),
                )
                .collect();
            let url = m
                .url
                .clone()
                .ok_or_else(|| "mqtt.url: missing".to_string())?;
            let f = fleet::Fleet::spawn(
                m.clone(),
                url.clone(),
                credentials,
                devices,
                data_dir.clone(),
                shared.clone(),
            )?;
            tracing::info!(broker = %url, group = %m.group_id, edge = %m.edge_node_id, "mqtt: publishing the store as Sparkplug B");
            Some(f)
        }
        None => None,
    };
    let (control_tx, control_rx) = tokio::sync::mpsc::channel(16);
    if let Some(addr) = cfg.http.bind {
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
    // Then the fleet: what was just committed may still go out.
    if let Some(f) = fleet {
        f.stop().await;
    }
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
