//! `[mqtt]`: where the fleet publisher sends every stored record (MQTT with
//! the Sparkplug B payload), typed once here: the broker's URL is parsed
//! into [`BrokerUrl`] when the file is read, and [`problems`] names every
//! value that cannot work with its key path. Off unless the table is there.
//!
//! Pure, like the rest of [`super`]: whether the password, CA or certificate
//! files can be read is rheod's `service::check`'s to say.

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::path::PathBuf;

/// `[mqtt]` in the run file.
///
/// ```toml
/// [mqtt]
/// url = "mqtts://broker.example:8883"   # mqtt:// plain TCP, mqtts:// TLS
/// group_id = "north-sea"                # Sparkplug group
/// edge_node_id = "rig-17"               # this rig PC
/// primary_host_id = "scada-1"           # wait for this host's STATE (optional)
/// username = "rig-17"
/// password_file = "/etc/rheod/mqtt-password"
/// ca_file = "/etc/rheod/broker-ca.pem"
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MqttConfig {
    /// The broker: `mqtt://host[:port]` (default port 1883) or
    /// `mqtts://host[:port]` (TLS, default port 8883). Required: `None`
    /// only in a config [`problems`] refuses (so that a bad URL is named
    /// beside every other problem, not instead of them).
    #[serde(default)]
    pub url: Option<BrokerUrl>,
    /// The Sparkplug group id (the topic's second level). Required.
    #[serde(default)]
    pub group_id: String,
    /// The Sparkplug edge node id: this rig PC, unique in the group.
    /// Required.
    #[serde(default)]
    pub edge_node_id: String,
    /// A Sparkplug primary host application: when set, nothing is published
    /// until its `spBv1.0/STATE/{id}` says it is online, and the records
    /// wait in the store while it is offline.
    #[serde(default)]
    pub primary_host_id: Option<String>,
    /// The MQTT client id (default `rheod-{group_id}-{edge_node_id}`).
    #[serde(default)]
    pub client_id: Option<String>,
    /// User name for the broker.
    #[serde(default)]
    pub username: Option<String>,
    /// File whose first line is the password (e.g. a systemd credential);
    /// needs `username`.
    #[serde(default)]
    pub password_file: Option<PathBuf>,
    /// PEM file of the CA certificates the broker's certificate is checked
    /// against (`mqtts://` only; default: the system's roots).
    #[serde(default)]
    pub ca_file: Option<PathBuf>,
    /// PEM client certificate (chain) for mutual TLS; needs
    /// `client_key_file`.
    #[serde(default)]
    pub client_cert_file: Option<PathBuf>,
    /// PEM private key of `client_cert_file`.
    #[serde(default)]
    pub client_key_file: Option<PathBuf>,
    /// MQTT keep-alive, seconds (default 30).
    #[serde(default = "default_keep_alive_s")]
    pub keep_alive_s: f64,
    /// Wait between connection attempts, seconds (default 5).
    #[serde(default = "default_reconnect_s")]
    pub reconnect_s: f64,
}

fn default_keep_alive_s() -> f64 {
    30.0
}

fn default_reconnect_s() -> f64 {
    5.0
}

impl MqttConfig {
    /// The MQTT client id: the configured one or `rheod-{group}-{edge}`.
    pub fn client_id(&self) -> String {
        self.client_id
            .clone()
            .unwrap_or_else(|| format!("rheod-{}-{}", self.group_id, self.edge_node_id))
    }
}

/// A broker address from `mqtt.url`, parsed once.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BrokerUrl {
    /// `mqtts://`: TLS.
    pub tls: bool,
    /// Host name or address (an IPv6 address without its brackets).
    pub host: String,
    /// TCP port.
    pub port: u16,
}

impl std::fmt::Display for BrokerUrl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let scheme = if self.tls { "mqtts" } else { "mqtt" };
        if self.host.contains(':') {
            write!(f, "{scheme}://[{}]:{}", self.host, self.port)
        } else {
            write!(f, "{scheme}://{}:{}", self.host, self.port)
        }
    }
}

impl std::str::FromStr for BrokerUrl {
    type Err = String;

    /// `mqtt://host[:port]` or `mqtts://host[:port]`; no path, user or query.
    fn from_str(text: &str) -> Result<Self, String> {
        let (tls, rest) = if let Some(r) = text.strip_prefix("mqtts://") {
            (true, r)
        } else if let Some(r) = text.strip_prefix("mqtt://") {
            (false, r)
        } else {
            return Err(format!(
                "{text:?} is not a broker URL: it starts mqtt:// (TCP) or mqtts:// (TLS)"
            ));
        };
        let rest = rest.strip_suffix('/').unwrap_or(rest);
        if rest.contains(['/', '@', '?', '#']) || rest.chars().any(char::is_whitespace) {
            return Err(format!(
                "{text:?}: only scheme://host[:port] (the user name and password are \
                 mqtt.username and mqtt.password_file)"
            ));
        }
        let default_port = if tls { 8883 } else { 1883 };
        let (host, port) = if let Some(v6) = rest.strip_prefix('[') {
            let (h, after) = v6
                .split_once(']')
                .ok_or_else(|| format!("{text:?}: an IPv6 address needs its closing ]"))?;
            match after.strip_prefix(':') {
                Some(p) => (h, Some(p)),
                None if after.is_empty() => (h, None),
                None => return Err(format!("{text:?}: junk after the address")),
            }
        } else {
            match rest.rsplit_once(':') {
                Some((h, p)) => (h, Some(p)),
                None => (rest, None),
            }
        };
        if host.is_empty() {
            return Err(format!("{text:?} names no host"));
        }
        let port = match port {
            None => default_port,
            Some(p) => match p.parse::<u16>() {
                Ok(p) if p > 0 => p,
                _ => return Err(format!("{text:?}: {p:?} is not a TCP port (1–65535)")),
            },
        };
        Ok(BrokerUrl {
            tls,
            host: host.to_string(),
            port,
        })
    }
}

impl Serialize for BrokerUrl {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&self.to_string())
    }
}

impl<'de> Deserialize<'de> for BrokerUrl {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Why `id` cannot be a Sparkplug id (group, edge node, device, host): it
/// is a topic level, so not empty and none of `/`, `+`, `#`.
pub fn sparkplug_id_problem(id: &str) -> Option<String> {
    if id.is_empty() {
        return Some("must not be empty".into());
    }
    if id.contains(['/', '+', '#']) || id.chars().any(char::is_control) {
        return Some(format!(
            "{id:?} cannot be a Sparkplug id: it is an MQTT topic level (no /, + or #)"
        ));
    }
    None
}

/// Every problem of `[mqtt]` that the text shows, as `(key, reason)`;
/// `stations` are the configured station names, each a Sparkplug device id.
pub fn problems(m: &MqttConfig, stations: &[(&str, String)]) -> Vec<(String, String)> {
    let mut out = Vec::new();
    let mut p = |k: &str, r: String| out.push((k.to_string(), r));
    if m.url.is_none() {
        p(
            "mqtt.url",
            "missing: the broker, mqtt://host[:port] or mqtts://host[:port]".into(),
        );
    }
    for (key, id) in [
        ("mqtt.group_id", Some(&m.group_id)),
        ("mqtt.edge_node_id", Some(&m.edge_node_id)),
        ("mqtt.primary_host_id", m.primary_host_id.as_ref()),
    ] {
        if let Some(why) = id.and_then(|i| sparkplug_id_problem(i)) {
            p(key, why);
        }
    }
    if m.client_id.as_deref().is_some_and(|c| c.trim().is_empty()) {
        p(
            "mqtt.client_id",
            "must not be empty (leave it out for the default)".into(),
        );
    }
    for (name, at) in stations {
        if let Some(why) = sparkplug_id_problem(name) {
            p(
                &format!("{at}.name"),
                format!("{why} (each station is a Sparkplug device under [mqtt])"),
            );
        }
    }
    if m.password_file.is_some() && m.username.is_none() {
        p(
            "mqtt.password_file",
            "a password needs mqtt.username".into(),
        );
    }
    if let Some(url) = m.url.as_ref().filter(|u| !u.tls) {
        for (key, v) in [
            ("mqtt.ca_file", &m.ca_file),
            ("mqtt.client_cert_file", &m.client_cert_file),
            ("mqtt.client_key_file", &m.client_key_file),
        ] {
            if v.is_some() {
                p(
                    key,
                    format!("is for TLS, but mqtt.url is {url}: use mqtts://"),
                );
            }
        }
    }
    if m.client_cert_file.is_some() != m.client_key_file.is_some() {
        let key = if m.client_cert_file.is_some() {
            "mqtt.client_key_file"
        } else {
            "mqtt.client_cert_file"
        };
        p(
            key,
            "a client certificate and its key come together: give both".into(),
        );
    }
    if !(m.keep_alive_s.is_finite() && (5.0..=65_535.0).contains(&m.keep_alive_s)) {
        p(
            "mqtt.keep_alive_s",
            format!("must be 5–65535 s, got {}", m.keep_alive_s),
        );
    }
    if !(m.reconnect_s.is_finite() && (0.1..=600.0).contains(&m.reconnect_s)) {
        p(
            "mqtt.reconnect_s",
            format!("must be 0.1–600 s, got {}", m.reconnect_s),
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broker_urls_parse_with_their_default_ports_and_bad_ones_say_why() {
        let u: BrokerUrl = "mqtt://127.0.0.1:1884".parse().unwrap();
        assert_eq!((u.tls, u.host.as_str(), u.port), (false, "127.0.0.1", 1884));
        let u: BrokerUrl = "mqtts://broker.example".parse().unwrap();
        assert_eq!((u.tls, u.port), (true, 8883));
        let u: BrokerUrl = "mqtt://[::1]".parse().unwrap();
        assert_eq!((u.host.as_str(), u.port), ("::1", 1883));
        assert_eq!(u.to_string(), "mqtt://[::1]:1883");
        for bad in [
            "tcp://x:1",
            "mqtt://",
            "mqtt://x:0",
            "mqtt://x:70000",
            "mqtt://u:p@x",
            "mqtt://x/path",
            "mqtt://[::1",
        ] {
            assert!(bad.parse::<BrokerUrl>().is_err(), "{bad} parsed");
        }
    }

    #[test]
    fn ids_that_are_not_one_topic_level_are_refused() {
        assert!(sparkplug_id_problem("rig-17").is_none());
        for bad in ["", "a/b", "a+", "#"] {
            assert!(sparkplug_id_problem(bad).is_some(), "{bad:?}");
        }
    }
}
