//! What goes in: the configuration, as the TOML file gives it, parsed once
//! into types and checked by one pure validator.
//!
//! - [`station`] (re-exported here, its old paths): one Marsh-funnel
//!   station's config ([`StationConfig`]) and the checks every station kind
//!   shares (durations, names);
//! - [`file`]: the `rheod run` file ([`RunConfig`]) with its `[http]`
//!   ([`HttpConfig`]: `bind` an `Option<SocketAddr>`, `"off"` in the file
//!   being `None`), `[store]` ([`StoreConfig`]) and `[wits]`
//!   ([`WitsConfig`], defined beside the block format in
//!   [`crate::export::wits`]) tables;
//! - [`check`]: every problem of a file's text at once, each with its key
//!   path, found by the deserializer itself (`serde_path_to_error`);
//! - [`hosts`]: what an `http.allowed_hosts` entry may be;
//! - [`mqtt`]: the fleet publisher's `[mqtt]` ([`MqttConfig`], the broker's
//!   URL parsed once into [`mqtt::BrokerUrl`]).
//!
//! What it must not do: read the file, the environment or the clock (rheod's
//! `config` module reads the file and `$STATE_DIRECTORY`; its
//! `service::check` looks at the data directory and the token file), or
//! import the shell: the loop and the service both import this, never the
//! other way round.

pub mod check;
pub mod file;
pub mod hosts;
pub mod mqtt;
pub mod station;

pub use crate::export::wits::WitsConfig;
pub use file::{HttpConfig, RunConfig, RunConfigError, StoreConfig};
pub use mqtt::MqttConfig;
pub use station::*;
