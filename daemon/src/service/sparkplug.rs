//! The Sparkplug B edge node, sans-I/O: which message goes on which topic
//! with which payload. [`EdgeNode`] owns the session's `bdSeq` and `seq`
//! and turns stored entries into DDATA/NDATA; it does no I/O, reads no
//! clock (every call takes `now_ms`) and knows nothing of MQTT's
//! connection. The shell ([`super::fleet`]) decides when to call it.
//!
//! The mapping, for a host application (see `docs/fleet.md`):
//!
//! - the edge node (`spBv1.0/{group}/NBIRTH|NDEATH|NDATA/{edge}`) carries
//!   `bdSeq`, `Node Control/Rebirth`, the software version, and the
//!   service's own entries (station `""`: start, store, bus) as NDATA;
//! - each configured station is a device (`…/DBIRTH|DDATA/{edge}/{station}`)
//!   whose every stored entry (measurement, fault, phase, control) is one
//!   DDATA with `Entry/id` (the store's id: increasing, never reused),
//!   `Entry/kind` and `Entry/record` (the stored JSON line as it is);
//! - a measurement adds `Measured/{quantity}` and `Std/{quantity}` (the
//!   standard uncertainty, null where the record states none), each with
//!   its unit as the `engUnit` property, and `Flags` and `Model`. What the
//!   station was configured with is under `Config/` (the reference shear
//!   rate); a configured value is never a `Measured/` one (the helical
//!   station's configured density is not published at all).
//!
//! Every metric of a message published from the backlog (stored before this
//! connection's NBIRTH) has `is_historical` set.

use super::sparkplug_b::payload::{metric, property_value, Metric, PropertySet, PropertyValue};
use super::sparkplug_b::{DataType, Payload};
use super::store::Entry;
use prost::Message as _;

/// The Sparkplug B topic namespace.
pub const NAMESPACE: &str = "spBv1.0";

/// What kind of station a device is: it decides the measured metrics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceKind {
    /// A Marsh-funnel station (`cycle` records).
    Marsh,
    /// A helical-channel station (`interval` records).
    Helical,
    /// A concentric-cylinder station (`concentric` records).
    Concentric,
}

impl DeviceKind {
    /// The store kind of this station's measurements.
    pub fn record_kind(self) -> &'static str {
        match self {
            DeviceKind::Marsh => "cycle",
            DeviceKind::Helical => "interval",
            DeviceKind::Concentric => "concentric",
        }
    }

    /// The name a host sees in the device's `Properties/kind`.
    fn name(self) -> &'static str {
        match self {
            DeviceKind::Marsh => "marsh",
            DeviceKind::Helical => "helical",
            DeviceKind::Concentric => "concentric",
        }
    }

    fn quantities(self) -> &'static [Quantity] {
        match self {
            DeviceKind::Marsh => MARSH,
            DeviceKind::Helical => HELICAL,
            DeviceKind::Concentric => CONCENTRIC,
        }
    }
}

/// One measured quantity of a record: the metric's name, where its value
/// and standard uncertainty are in the stored line, and its unit.
struct Quantity {
    name: &'static str,
    value: &'static [&'static str],
    std: Option<&'static [&'static str]>,
    unit: &'static str,
}

const fn q(
    name: &'static str,
    value: &'static [&'static str],
    std: Option<&'static [&'static str]>,
    unit: &'static str,
) -> Quantity {
    Quantity {
        name,
        value,
        std,
        unit,
    }
}

const MARSH: &[Quantity] = &[
    q(
        "viscosity_pa_s",
        &["viscosity_pa_s"],
        Some(&["viscosity_std_pa_s"]),
        "Pa·s",
    ),
    q(
        "density_kg_m3",
        &["density_kg_m3"],
        Some(&["density_std_kg_m3"]),
        "kg/m³",
    ),
    q(
        "yield_stress_pa",
        &["yield_stress_pa"],
        Some(&["yield_stress_std_pa"]),
        "Pa",
    ),
    q(
        "flow_behaviour_n",
        &["flow_behaviour_n"],
        Some(&["flow_behaviour_n_std"]),
        "",
    ),
    q(
        "consistency_k_pa_sn",
        &["consistency_k_pa_sn"],
        Some(&["consistency_k_std_pa_sn"]),
        "Pa·sⁿ",
    ),
    q(
        "temperature_c",
        &["temperature_c"],
        Some(&["temperature_std_c"]),
        "°C",
    ),
    q(
        "gel_10s_pa",
        &["gel_10s_pa"],
        Some(&["gel_10s_std_pa"]),
        "Pa",
    ),
    q(
        "gel_10min_pa",
        &["gel_10min_pa"],
        Some(&["gel_10min_std_pa"]),
        "Pa",
    ),
];

const HELICAL: &[Quantity] = &[
    // The interval's fit states σ for m and n, not for the apparent
    // viscosity (no covariance in the record): its Std is null.
    q(
        "apparent_viscosity_pa_s",
        &["apparent_viscosity_pa_s"],
        None,
        "Pa·s",
    ),
    q(
        "yield_stress_pa",
        &["yield_stress_pa"],
        Some(&["yield_stress_std_pa"]),
        "Pa",
    ),
    q(
        "flow_behaviour_n",
        &["flow_behaviour_n"],
        Some(&["flow_behaviour_n_std"]),
        "",
    ),
    q(
        "consistency_m_pa_sn",
        &["consistency_m_pa_sn"],
        Some(&["consistency_m_std_pa_sn"]),
        "Pa·sⁿ",
    ),
    q(
        "temperature_c",
        &["temperature_c"],
        Some(&["temperature_std_c"]),
        "°C",
    ),
];

const CONCENTRIC: &[Quantity] = &[
    q(
        "viscosity_pa_s",
        &["viscosity_pa_s"],
        Some(&["viscosity_std_pa_s"]),
        "Pa·s",
    ),
    q(
        "yield_stress_pa",
        &["combined_fit", "yield_stress_pa"],
        Some(&["combined_fit", "yield_stress_std_pa"]),
        "Pa",
    ),
    q(
        "flow_behaviour_n",
        &["combined_fit", "flow_behaviour_n"],
        Some(&["combined_fit", "flow_behaviour_n_std"]),
        "",
    ),
    q(
        "consistency_k_pa_sn",
        &["combined_fit", "consistency_k_pa_sn"],
        Some(&["combined_fit", "consistency_k_std_pa_sn"]),
        "Pa·sⁿ",
    ),
];

/// The model's name: top level for Marsh and helical, the combined fit's
/// for a concentric station.
fn model_path(kind: DeviceKind) -> &'static [&'static str] {
    match kind {
        DeviceKind::Concentric => &["combined_fit", "model"],
        _ => &["model"],
    }
}

/// A configured value every measurement carries: the rate its viscosity is
/// given at.
const REFERENCE_RATE: &str = "Config/reference_shear_rate_1_s";

/// One message to publish (QoS 1, not retained).
#[derive(Debug, Clone, PartialEq)]
pub struct Outgoing {
    /// The Sparkplug topic.
    pub topic: String,
    /// The encoded payload.
    pub payload: Vec<u8>,
    /// The store entry it carries, if any (births carry none).
    pub entry_id: Option<i64>,
    /// The entry's stored line was left out, the payload being too large.
    pub record_omitted: bool,
}

/// A command a host sent the node (NCMD).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeCommand {
    /// `Node Control/Rebirth` = true: publish NBIRTH and every DBIRTH again.
    Rebirth,
}

/// The Sparkplug session of this rig PC: one per MQTT connection (its
/// `bdSeq`), with the message sequence number.
///
/// Contract: [`EdgeNode::death`] is the connection's last will, set before
/// connecting; after the broker accepts the connection the first messages
/// are [`EdgeNode::birth`]'s; then [`EdgeNode::entry`] for each stored
/// entry in id order. Each call that returns a message takes the next
/// `seq` (0 after a birth, wrapping at 256).
#[derive(Debug, Clone)]
pub struct EdgeNode {
    group_id: String,
    edge_node_id: String,
    devices: Vec<(String, DeviceKind)>,
    bd_seq: u64,
    seq: u8,
}

impl EdgeNode {
    /// A session for `edge_node_id` in `group_id`, with a device per
    /// station, under `bd_seq` (0–255; taken modulo 256).
    pub fn new(
        group_id: &str,
        edge_node_id: &str,
        devices: Vec<(String, DeviceKind)>,
        bd_seq: u64,
    ) -> EdgeNode {
        EdgeNode {
            group_id: group_id.to_string(),
            edge_node_id: edge_node_id.to_string(),
            devices,
            bd_seq: bd_seq % 256,
            seq: 0,
        }
    }

    /// The session's `bdSeq`.
    pub fn bd_seq(&self) -> u64 {
        self.bd_seq
    }

    /// `spBv1.0/{group}/{ty}/{edge}`.
    pub fn node_topic(&self, ty: &str) -> String {
        format!("{NAMESPACE}/{}/{ty}/{}", self.group_id, self.edge_node_id)
    }

    /// `spBv1.0/{group}/{ty}/{edge}/{device}`.
    pub fn device_topic(&self, ty: &str, device: &str) -> String {
        format!(
            "{NAMESPACE}/{}/{ty}/{}/{device}",
            self.group_id, self.edge_node_id
        )
    }

    /// The topic hosts send this node's commands on (NCMD).
    pub fn command_topic(&self) -> String {
        self.node_topic("NCMD")
    }

    /// The NDEATH (the connection's last will, and what a clean stop
    /// publishes): the session's `bdSeq`, no `seq`.
    pub fn death(&self, now_ms: u64) -> Outgoing {
        let payload = Payload {
            timestamp: Some(now_ms),
            metrics: vec![value_metric("bdSeq", now_ms, Val::Int64(self.bd_seq))],
            ..Default::default()
        };
        Outgoing {
            topic: self.node_topic("NDEATH"),
            payload: payload.encode_to_vec(),
            entry_id: None,
            record_omitted: false,
        }
    }

    /// The NBIRTH (`seq` 0) and a DBIRTH per station, each with every
    /// metric it will report, its type and unit.
    pub fn birth(&mut self, now_ms: u64) -> Vec<Outgoing> {
        self.seq = 0;
        let node = Payload {
            timestamp: Some(now_ms),
            seq: Some(0),
            metrics: vec![
                value_metric("bdSeq", now_ms, Val::Int64(self.bd_seq)),
                value_metric("Node Control/Rebirth", now_ms, Val::Bool(false)),
                value_metric(
                    "Properties/software",
                    now_ms,
                    Val::Str(concat!("rheod ", env!("CARGO_PKG_VERSION")).into()),
                ),
                null_metric("Entry/id", now_ms, DataType::UInt64),
                null_metric("Entry/kind", now_ms, DataType::String),
                null_metric("Entry/station", now_ms, DataType::String),
                null_metric("Entry/record", now_ms, DataType::String),
            ],
            ..Default::default()
        };
        let mut out = vec![Outgoing {
            topic: self.node_topic("NBIRTH"),
            payload: node.encode_to_vec(),
            entry_id: None,
            record_omitted: false,
        }];
        for (name, kind) in self.devices.clone() {
            let mut metrics = vec![
                value_metric("Properties/kind", now_ms, Val::Str(kind.name().into())),
                null_metric("Entry/id", now_ms, DataType::UInt64),
                null_metric("Entry/kind", now_ms, DataType::String),
                null_metric("Entry/record", now_ms, DataType::String),
                null_metric("Flags", now_ms, DataType::String),
                null_metric("Model", now_ms, DataType::String),
                with_unit(null_metric(REFERENCE_RATE, now_ms, DataType::Double), "1/s"),
            ];
            for qty in kind.quantities() {
                metrics.push(with_unit(
                    null_metric(&format!("Measured/{}", qty.name), now_ms, DataType::Double),
                    qty.unit,
                ));
                metrics.push(with_unit(
                    null_metric(&format!("Std/{}", qty.name), now_ms, DataType::Double),
                    qty.unit,
                ));
            }
            let seq = self.next_seq();
            let p = Payload {
                timestamp: Some(now_ms),
                seq: Some(seq),
                metrics,
                ..Default::default()
            };
            out.push(Outgoing {
                topic: self.device_topic("DBIRTH", &name),
                payload: p.encode_to_vec(),
                entry_id: None,
                record_omitted: false,
            });
        }
        out
    }

    /// The DDATA (a configured station's entry) or NDATA (the service's own,
    /// or a station no longer configured) carrying `entry`; `historical`
    /// when it was stored before this session's birth. A payload beyond
    /// `max_bytes` goes without the stored line (`Entry/record` null, and
    /// [`Outgoing::record_omitted`]): the measured metrics still go.
    pub fn entry(
        &mut self,
        entry: &Entry,
        historical: bool,
        now_ms: u64,
        max_bytes: usize,
    ) -> Outgoing {
        let at_ms = unix_ms(entry.unix_s);
        let device = self
            .devices
            .iter()
            .find(|(n, _)| *n == entry.station)
            .map(|(n, k)| (n.clone(), *k));
        let id = u64::try_from(entry.id).unwrap_or(0);
        let mut metrics = vec![
            value_metric("Entry/id", at_ms, Val::UInt64(id)),
            value_metric("Entry/kind", at_ms, Val::Str(entry.kind.clone())),
            value_metric("Entry/record", at_ms, Val::Str(entry.body.clone())),
        ];
        let topic = match &device {
            Some((name, kind)) => {
                if entry.kind == kind.record_kind() {
                    measurement_metrics(*kind, &entry.body, at_ms, &mut metrics);
                }
                self.device_topic("DDATA", name)
            }
            None => {
                metrics.push(value_metric(
                    "Entry/station",
                    at_ms,
                    Val::Str(entry.station.clone()),
                ));
                self.node_topic("NDATA")
            }
        };
        if historical {
            for m in &mut metrics {
                m.is_historical = Some(true);
            }
        }
        let seq = self.next_seq();
        let mut p = Payload {
            timestamp: Some(now_ms),
            seq: Some(seq),
            metrics,
            ..Default::default()
        };
        let mut payload = p.encode_to_vec();
        let record_omitted = payload.len() > max_bytes;
        if record_omitted {
            if let Some(m) = p
                .metrics
                .iter_mut()
                .find(|m| m.name.as_deref() == Some("Entry/record"))
            {
                m.value = None;
                m.is_null = Some(true);
            }
            payload = p.encode_to_vec();
        }
        Outgoing {
            topic,
            payload,
            entry_id: Some(entry.id),
            record_omitted,
        }
    }

    /// A command in an NCMD payload, if it holds one this node obeys;
    /// `None` for anything else (undecodable bytes included).
    pub fn command(payload: &[u8]) -> Option<NodeCommand> {
        let p = Payload::decode(payload).ok()?;
        p.metrics
            .iter()
            .any(|m| {
                m.name.as_deref() == Some("Node Control/Rebirth")
                    && m.value == Some(metric::Value::BooleanValue(true))
            })
            .then_some(NodeCommand::Rebirth)
    }

    fn next_seq(&mut self) -> u64 {
        self.seq = self.seq.wrapping_add(1);
        u64::from(self.seq)
    }
}

/// The topic of primary host `host_id`'s STATE.
pub fn state_topic(host_id: &str) -> String {
    format!("{NAMESPACE}/STATE/{host_id}")
}

/// What a Sparkplug 3.0 STATE payload (`{"online": true, "timestamp":
/// …}`) says: online or not, and its timestamp (ms) if it has one; `None`
/// for anything else (2.x's `ONLINE`/`OFFLINE` on `STATE/{id}` is not
/// read).
pub fn state_online(payload: &[u8]) -> Option<(bool, Option<u64>)> {
    let v: serde_json::Value = serde_json::from_slice(payload).ok()?;
    Some((
        v.get("online")?.as_bool()?,
        v.get("timestamp").and_then(serde_json::Value::as_u64),
    ))
}

/// Unix seconds as Sparkplug's milliseconds (0 for a time before 1970).
pub fn unix_ms(unix_s: f64) -> u64 {
    if unix_s.is_finite() && unix_s > 0.0 {
        (unix_s * 1000.0).round() as u64
    } else {
        0
    }
}

/// The measured metrics of a stored measurement line. A line that is not
/// JSON (it cannot be: the store holds what the sink serialised) gives them
/// all null; `Entry/record` still carries it.
fn measurement_metrics(kind: DeviceKind, body: &str, at_ms: u64, out: &mut Vec<Metric>) {
    let v: serde_json::Value = serde_json::from_str(body).unwrap_or_default();
    let at = |path: &[&str]| path.iter().fold(&v, |v, k| &v[*k]);
    let num = |path: &[&str]| at(path).as_f64();
    for qty in kind.quantities() {
        out.push(with_unit(
            opt_double(&format!("Measured/{}", qty.name), at_ms, num(qty.value)),
            qty.unit,
        ));
        out.push(with_unit(
            opt_double(&format!("Std/{}", qty.name), at_ms, qty.std.and_then(num)),
            qty.unit,
        ));
    }
    let flags: Vec<&str> = v["flags"]
        .as_array()
        .map(|a| a.iter().filter_map(|f| f.as_str()).collect())
        .unwrap_or_default();
    out.push(value_metric("Flags", at_ms, Val::Str(flags.join(","))));
    out.push(match at(model_path(kind)).as_str() {
        Some(m) => value_metric("Model", at_ms, Val::Str(m.to_string())),
        None => null_metric("Model", at_ms, DataType::String),
    });
    out.push(with_unit(
        opt_double(REFERENCE_RATE, at_ms, num(&["reference_shear_rate_1_s"])),
        "1/s",
    ));
}

/// A metric's value.
enum Val {
    Int64(u64),
    UInt64(u64),
    Double(f64),
    Bool(bool),
    Str(String),
}

fn value_metric(name: &str, at_ms: u64, v: Val) -> Metric {
    let (datatype, value) = match v {
        // Sparkplug carries every integer in `long_value`; Int64's type says
        // how to read it.
        Val::Int64(x) => (DataType::Int64, metric::Value::LongValue(x)),
        Val::UInt64(x) => (DataType::UInt64, metric::Value::LongValue(x)),
        Val::Double(x) => (DataType::Double, metric::Value::DoubleValue(x)),
        Val::Bool(x) => (DataType::Boolean, metric::Value::BooleanValue(x)),
        Val::Str(x) => (DataType::String, metric::Value::StringValue(x)),
    };
    Metric {
        name: Some(name.to_string()),
        timestamp: Some(at_ms),
        datatype: Some(datatype as u32),
        value: Some(value),
        ..Default::default()
    }
}

fn null_metric(name: &str, at_ms: u64, datatype: DataType) -> Metric {
    Metric {
        name: Some(name.to_string()),
        timestamp: Some(at_ms),
        datatype: Some(datatype as u32),
        is_null: Some(true),
        ..Default::default()
    }
}

/// A Double metric, null when `v` is `None` or not finite.
fn opt_double(name: &str, at_ms: u64, v: Option<f64>) -> Metric {
    match v.filter(|x| x.is_finite()) {
        Some(x) => value_metric(name, at_ms, Val::Double(x)),
        None => null_metric(name, at_ms, DataType::Double),
    }
}

/// `m` with its unit as the `engUnit` property (none for a pure number).
fn with_unit(mut m: Metric, unit: &str) -> Metric {
    if !unit.is_empty() {
        m.properties = Some(PropertySet {
            keys: vec!["engUnit".into()],
            values: vec![PropertyValue {
                r#type: Some(DataType::String as u32),
                is_null: None,
                value: Some(property_value::Value::StringValue(unit.into())),
            }],
        });
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node() -> EdgeNode {
        EdgeNode::new(
            "g",
            "rig",
            vec![
                ("marsh-1".into(), DeviceKind::Marsh),
                ("helical-1".into(), DeviceKind::Helical),
            ],
            300,
        )
    }

    fn metric<'a>(p: &'a Payload, name: &str) -> &'a Metric {
        p.metrics
            .iter()
            .find(|m| m.name.as_deref() == Some(name))
            .unwrap_or_else(|| panic!("no metric {name}"))
    }

    #[test]
    fn birth_then_data_count_seq_from_zero_and_death_carries_the_same_bd_seq() {
        let mut n = node();
        assert_eq!(n.bd_seq(), 300 % 256);
        let birth = n.birth(1000);
        let topics: Vec<&str> = birth.iter().map(|o| o.topic.as_str()).collect();
        assert_eq!(
            topics,
            [
                "spBv1.0/g/NBIRTH/rig",
                "spBv1.0/g/DBIRTH/rig/marsh-1",
                "spBv1.0/g/DBIRTH/rig/helical-1"
            ]
        );
        let seqs: Vec<u64> = birth
            .iter()
            .map(|o| Payload::decode(&o.payload[..]).unwrap().seq.unwrap())
            .collect();
        assert_eq!(seqs, [0, 1, 2]);
        let nb = Payload::decode(&birth[0].payload[..]).unwrap();
        let death = Payload::decode(&n.death(1000).payload[..]).unwrap();
        assert_eq!(metric(&nb, "bdSeq").value, metric(&death, "bdSeq").value);
        assert_eq!(death.seq, None);
        // seq wraps at 256.
        let e = Entry {
            id: 1,
            unix_s: 1.0,
            station: "".into(),
            kind: "ready".into(),
            body: "{}".into(),
        };
        let mut last = 2;
        for _ in 0..300 {
            let s = Payload::decode(&n.entry(&e, false, 0, usize::MAX).payload[..])
                .unwrap()
                .seq
                .unwrap();
            assert_eq!(s, (last + 1) % 256);
            last = s;
        }
    }

    #[test]
    fn a_measurement_carries_values_their_sigma_units_flags_and_no_configured_density() {
        let mut n = node();
        let body = r#"{"record":"interval","station":"helical-1","model":"power_law",
            "flow_behaviour_n":0.5,"flow_behaviour_n_std":0.001,"apparent_viscosity_pa_s":0.02,
            "yield_stress_pa":0.0,"yield_stress_std_pa":null,"reference_shear_rate_1_s":511.0,
            "flags":["outliers_rejected","turbulent_step"]}"#;
        let e = Entry {
            id: 42,
            unix_s: 1_700_000_000.25,
            station: "helical-1".into(),
            kind: "interval".into(),
            body: body.into(),
        };
        let o = n.entry(&e, true, 5, usize::MAX);
        assert_eq!(o.topic, "spBv1.0/g/DDATA/rig/helical-1");
        assert_eq!(o.entry_id, Some(42));
        let p = Payload::decode(&o.payload[..]).unwrap();
        assert_eq!(
            metric(&p, "Entry/id").value,
            Some(metric::Value::LongValue(42))
        );
        assert_eq!(
            metric(&p, "Measured/flow_behaviour_n").value,
            Some(metric::Value::DoubleValue(0.5))
        );
        assert_eq!(
            metric(&p, "Std/flow_behaviour_n").value,
            Some(metric::Value::DoubleValue(0.001))
        );
        assert_eq!(metric(&p, "Std/yield_stress_pa").is_null, Some(true));
        assert_eq!(
            metric(&p, "Std/apparent_viscosity_pa_s").is_null,
            Some(true)
        );
        assert_eq!(
            metric(&p, "Flags").value,
            Some(metric::Value::StringValue(
                "outliers_rejected,turbulent_step".into()
            ))
        );
        let unit = metric(&p, "Measured/apparent_viscosity_pa_s")
            .properties
            .as_ref()
            .unwrap();
        assert_eq!(unit.keys, ["engUnit"]);
        assert_eq!(metric(&p, "Entry/id").timestamp, Some(1_700_000_000_250));
        assert!(p.metrics.iter().all(|m| m.is_historical == Some(true)));
        assert!(
            !p.metrics
                .iter()
                .any(|m| m.name.as_deref().is_some_and(|n| n.contains("density"))),
            "a helical interval publishes no density"
        );
    }

    #[test]
    fn service_entries_and_unknown_stations_go_to_the_node_and_commands_parse() {
        let mut n = node();
        let e = Entry {
            id: 7,
            unix_s: 1.0,
            station: "gone-1".into(),
            kind: "fault".into(),
            body: "{}".into(),
        };
        let o = n.entry(&e, false, 0, usize::MAX);
        assert_eq!(o.topic, "spBv1.0/g/NDATA/rig");
        let p = Payload::decode(&o.payload[..]).unwrap();
        assert_eq!(
            metric(&p, "Entry/station").value,
            Some(metric::Value::StringValue("gone-1".into()))
        );
        assert!(p.metrics.iter().all(|m| m.is_historical.is_none()));
        let rebirth = Payload {
            metrics: vec![value_metric("Node Control/Rebirth", 0, Val::Bool(true))],
            ..Default::default()
        };
        assert_eq!(
            EdgeNode::command(&rebirth.encode_to_vec()),
            Some(NodeCommand::Rebirth)
        );
        assert_eq!(EdgeNode::command(b"\xff\xff garbage"), None);
        assert_eq!(
            state_online(br#"{"online":true,"timestamp":1}"#),
            Some((true, Some(1)))
        );
        assert_eq!(state_online(br#"{"online":false}"#), Some((false, None)));
        assert_eq!(state_online(b"OFFLINE"), None);
        assert_eq!(state_online(b"{"), None);
        // Too large with its line: the line is left out, the values stay.
        let big = Entry {
            id: 8,
            unix_s: 1.0,
            station: "marsh-1".into(),
            kind: "cycle".into(),
            body: format!(r#"{{"viscosity_pa_s":0.02,"pad":"{}"}}"#, "x".repeat(5000)),
        };
        let o = n.entry(&big, false, 0, 2000);
        assert!(
            o.record_omitted && o.payload.len() <= 2000,
            "{}",
            o.payload.len()
        );
        let p = Payload::decode(&o.payload[..]).unwrap();
        assert_eq!(metric(&p, "Entry/record").is_null, Some(true));
        assert_eq!(
            metric(&p, "Measured/viscosity_pa_s").value,
            Some(metric::Value::DoubleValue(0.02))
        );
    }
}
