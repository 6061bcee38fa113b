//! The `rheod run` configuration file as types: the stations, the data
//! directory, `[http]`, `[store]`, `[wits]` and `[mqtt]`. Parsed once, by
//! [`RunConfig::parse`] (through [`super::check::check`], the one
//! validator); what is typed here is not parsed again downstream (the HTTP
//! bind address is a [`SocketAddr`], or `None` for `"off"`).
//!
//! Pure: the file is read, and `$STATE_DIRECTORY` consulted, by rheod's
//! `config` module.

use super::mqtt::MqttConfig;
use super::station::{ConfigError, StationConfig};
use crate::concentric::{ConcentricConfig, ConcentricError, ConcentricStation};
use crate::export::wits::WitsConfig;
use crate::helical::{HelicalConfig, HelicalError, HelicalStation};
use crate::multi::{AnyStation, BusId, StationSet};
use crate::station::Station;
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

/// The `rheod run` configuration file.
///
/// ```toml
/// interface = "vcan0"
///
/// [[marsh]]          # one table per Marsh-funnel station (StationConfig)
/// name = "marsh-1"
/// slot = 0           # node ids 32·slot + the Fig. 2.1 numbers
///
/// [[helical]]        # one table per helical-channel station (HelicalConfig)
/// name = "helical-1"
/// slot = 1
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// CAN interface (`can0`, `vcan0`).
    pub interface: String,
    /// Start cycling as soon as the daemon is up (default true).
    #[serde(default = "yes")]
    pub start: bool,
    /// Marsh-funnel stations.
    #[serde(default)]
    pub marsh: Vec<StationConfig>,
    /// Helical-channel stations.
    #[serde(default)]
    pub helical: Vec<HelicalConfig>,
    /// Concentric-cylinder stations.
    #[serde(default)]
    pub concentric: Vec<ConcentricConfig>,
    /// Where the record store lives (default `/var/lib/rheod`, or systemd's
    /// `$STATE_DIRECTORY` when set: [`RunConfig::data_dir_or`]).
    #[serde(default)]
    pub data_dir: Option<PathBuf>,
    /// The HTTP endpoints.
    #[serde(default)]
    pub http: HttpConfig,
    /// The record store.
    #[serde(default)]
    pub store: StoreConfig,
    /// The WITS0 serial feed (none without this table).
    #[serde(default)]
    pub wits: Option<WitsConfig>,
    /// The fleet publisher: every stored record to an MQTT broker as
    /// Sparkplug B (none without this table).
    #[serde(default)]
    pub mqtt: Option<MqttConfig>,
}

fn yes() -> bool {
    true
}

/// The data directory when the config gives none and systemd gives no
/// `$STATE_DIRECTORY`.
pub const DEFAULT_DATA_DIR: &str = "/var/lib/rheod";

/// Why a config could not be read, parsed or turned into stations.
#[derive(Debug, thiserror::Error)]
pub enum RunConfigError {
    /// The config file could not be read.
    #[error("reading {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The config file is not valid TOML, has unknown or mistyped keys, or
    /// values that cannot work.
    #[error("{path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// Every problem, one per line: `key.path: reason`.
        message: String,
    },
    /// The config text has problems (each on a line: `key.path: reason`).
    #[error("{0}")]
    Invalid(String),
    /// A Marsh station's config cannot work.
    #[error("marsh station {index}: {source}")]
    Marsh {
        /// Position in the file (from 0).
        index: usize,
        /// Why.
        source: ConfigError,
    },
    /// A helical station's config cannot work.
    #[error("helical station {index}: {source}")]
    Helical {
        /// Position in the file (from 0).
        index: usize,
        /// Why.
        source: HelicalError,
    },
    /// A concentric station's config cannot work.
    #[error("concentric station {index}: {source}")]
    Concentric {
        /// Position in the file (from 0).
        index: usize,
        /// Why.
        source: ConcentricError,
    },
    /// No station, or two on one slot.
    #[error("stations: {0}")]
    Stations(String),
}

impl RunConfig {
    /// Parse and check a config's text: every problem found, one per line
    /// with its key path (as `rheod check-config` prints them).
    pub fn parse(text: &str) -> Result<Self, RunConfigError> {
        super::check::check(text).map_err(|problems| {
            RunConfigError::Invalid(
                problems
                    .iter()
                    .map(ToString::to_string)
                    .collect::<Vec<_>>()
                    .join("\n"),
            )
        })
    }

    /// The data directory: the config's, else `state_directory` (systemd's
    /// `$STATE_DIRECTORY`, which the caller reads), else
    /// [`DEFAULT_DATA_DIR`].
    pub fn data_dir_or(&self, state_directory: Option<PathBuf>) -> PathBuf {
        self.data_dir
            .clone()
            .or(state_directory)
            .unwrap_or_else(|| DEFAULT_DATA_DIR.into())
    }

    /// Build the stations at `now` (the helical ones build their duct tables
    /// here, before the bus opens).
    /// Each station on the bus of [`RunConfig::interfaces`] its config
    /// names (its `interface`, else the file's).
    pub fn stations(&self, now: Duration) -> Result<StationSet, RunConfigError> {
        let interfaces = self.interfaces();
        let bus_of = |own: &Option<String>| {
            let name = own.as_deref().unwrap_or(&self.interface);
            // `interfaces` lists every station's interface: found.
            let k = interfaces.iter().position(|i| i == name).unwrap_or(0);
            BusId::new(k)
        };
        let mut all = Vec::new();
        for (index, m) in self.marsh.iter().enumerate() {
            let s = Station::new(m.clone(), now)
                .map_err(|source| RunConfigError::Marsh { index, source })?;
            all.push((bus_of(&m.interface), AnyStation::Marsh(Box::new(s))));
        }
        for (index, h) in self.helical.iter().enumerate() {
            let s = HelicalStation::new(h.clone(), now)
                .map_err(|source| RunConfigError::Helical { index, source })?;
            all.push((bus_of(&h.interface), AnyStation::Helical(Box::new(s))));
        }
        for (index, c) in self.concentric.iter().enumerate() {
            let s = ConcentricStation::new(c.clone(), now)
                .map_err(|source| RunConfigError::Concentric { index, source })?;
            all.push((bus_of(&c.interface), AnyStation::Concentric(Box::new(s))));
        }
        StationSet::on_buses(all).map_err(|e| RunConfigError::Stations(e.reason))
    }

    /// The CAN interfaces the stations are on, each once, in the order of
    /// the stations (Marsh, helical, then concentric) that first name them: a
    /// station's own `interface`, else the file's. An interface no station
    /// is on is not opened. Bus `k` of the [`StationSet`] that
    /// [`RunConfig::stations`] builds is the `k`-th.
    pub fn interfaces(&self) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        let own = self
            .marsh
            .iter()
            .map(|m| &m.interface)
            .chain(self.helical.iter().map(|h| &h.interface))
            .chain(self.concentric.iter().map(|c| &c.interface));
        for i in own {
            let name = i.as_deref().unwrap_or(&self.interface);
            if !out.iter().any(|o| o == name) {
                out.push(name.to_string());
            }
        }
        out
    }
}

/// `[http]`: the status endpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HttpConfig {
    /// Address to listen on (default `127.0.0.1:8080`; loopback unless the
    /// operator says otherwise); `None` (`"off"` in the file) disables HTTP.
    #[serde(default = "default_bind", with = "bind")]
    pub bind: Option<SocketAddr>,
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

/// The default bind address, `127.0.0.1:8080`.
pub const DEFAULT_BIND: SocketAddr = SocketAddr::V4(std::net::SocketAddrV4::new(
    std::net::Ipv4Addr::LOCALHOST,
    8080,
));

fn default_bind() -> Option<SocketAddr> {
    Some(DEFAULT_BIND)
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

/// `http.bind` in the file: `"off"` or an `address:port`, parsed here once.
pub mod bind {
    use serde::{Deserialize, Deserializer, Serializer};
    use std::net::SocketAddr;

    /// `text` as a bind setting: `None` for `"off"`; an error naming what
    /// the key takes otherwise.
    pub fn parse(text: &str) -> Result<Option<SocketAddr>, String> {
        if text == "off" {
            return Ok(None);
        }
        text.parse()
            .map(Some)
            .map_err(|_| format!("{text:?} is not an address:port (or \"off\")"))
    }

    /// The setting as the file writes it.
    pub fn text(bind: Option<SocketAddr>) -> String {
        bind.map_or_else(|| "off".into(), |a| a.to_string())
    }

    /// Serde: from the file's string.
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<SocketAddr>, D::Error> {
        let s = String::deserialize(d)?;
        parse(&s).map_err(serde::de::Error::custom)
    }

    /// Serde: to the file's string.
    pub fn serialize<S: Serializer>(bind: &Option<SocketAddr>, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&text(*bind))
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
