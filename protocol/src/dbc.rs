//! The DBC description of the bus (`protocol/rheo.dbc`) and a small reader for it.
//!
//! [`render`] writes the DBC for the station in slot 0 from the signal table in
//! [`crate::signal`]; the checked-in file is that output, and a test reads the
//! file back with [`parse`] — a reader that knows nothing of the table — and
//! compares every message and signal. Stations in slots 1–3 use the same
//! messages at node id + 32 · slot.

use crate::node::{Component, StationSlot, FUNCTION_NMT};
use crate::signal::{self, Layout};
use std::fmt::Write as _;

/// Name of the daemon's node in the DBC.
pub const DAEMON_NODE: &str = "RHEOD";

/// One `BO_` entry with its `SG_` lines.
#[derive(Debug, Clone, PartialEq)]
pub struct DbcMessage {
    /// Frame id (standard).
    pub id: u32,
    /// Message name.
    pub name: String,
    /// Data length code.
    pub dlc: u8,
    /// Sending node.
    pub transmitter: String,
    /// Its signals.
    pub signals: Vec<DbcSignal>,
}

/// One `SG_` line.
#[derive(Debug, Clone, PartialEq)]
pub struct DbcSignal {
    /// Signal name.
    pub name: String,
    /// Start bit.
    pub start_bit: u8,
    /// Length in bits.
    pub len: u8,
    /// `@1` (Intel) when true, `@0` (Motorola) when false.
    pub little_endian: bool,
    /// `-` when true, `+` when false.
    pub signed: bool,
    /// Scale.
    pub factor: f64,
    /// Offset.
    pub offset: f64,
    /// Minimum.
    pub min: f64,
    /// Maximum.
    pub max: f64,
    /// Unit.
    pub unit: String,
}

/// Every message of slot 0: (id, name, transmitter, layout).
pub fn messages() -> Vec<(u32, String, String, &'static Layout)> {
    let slot0 = StationSlot::new(0).map(|s| s.get()).unwrap_or(0);
    let mut out = vec![(
        u32::from(FUNCTION_NMT),
        "NMT".to_string(),
        DAEMON_NODE.to_string(),
        &signal::NMT,
    )];
    for c in Component::ALL {
        let node = u32::from(slot0) * 32 + u32::from(c.number());
        let tag = c.tag();
        let tpdo = signal::tpdo_layout(c.kind());
        out.push((
            u32::from(tpdo.function) + node,
            format!("{tag}_{}", tpdo.name),
            tag.to_string(),
            tpdo,
        ));
        if let Some(rpdo) = signal::rpdo_layout(c.kind()) {
            out.push((
                u32::from(rpdo.function) + node,
                format!("{tag}_{}", rpdo.name),
                DAEMON_NODE.to_string(),
                rpdo,
            ));
        }
        let hb = &signal::HEARTBEAT;
        out.push((
            u32::from(hb.function) + node,
            format!("{tag}_{}", hb.name),
            tag.to_string(),
            hb,
        ));
        let em = &signal::EMERGENCY;
        out.push((
            u32::from(em.function) + node,
            format!("{tag}_{}", em.name),
            tag.to_string(),
            em,
        ));
    }
    out.sort_by_key(|m| m.0);
    out
}

/// The physical value of every signal of `frame`, by the DBC's message and
/// signal names, for frames of slot 0 (the DBC's scope): raw × factor +
/// offset, as a DBC tool computes it, with no range check. `None` for a frame
/// the DBC does not describe or of the wrong length. This is the table the
/// station's decoder ([`crate::Message`]) reads through; it exists so that
/// recorded traffic can be checked against other DBC tools (cantools).
pub fn decode_signals(frame: &crate::CanFrame) -> Option<(String, Vec<(&'static str, f64)>)> {
    let crate::CanId::Standard(id) = frame.id() else {
        return None;
    };
    if frame.is_remote() {
        return None;
    }
    let all = messages();
    let (_, name, _, layout) = all.iter().find(|m| m.0 == u32::from(id))?;
    if frame.len() != usize::from(layout.dlc) {
        return None;
    }
    let word = signal::word_of(frame.data());
    let values = layout
        .signals
        .iter()
        .map(|s| (s.name, s.raw(word) as f64 * s.factor + s.offset))
        .collect();
    Some((name.clone(), values))
}

/// The DBC text for slot 0.
pub fn render() -> String {
    let mut s = String::new();
    // Writing into a String cannot fail; the results are ignored below.
    let _ = writeln!(s, "VERSION \"rheo 1\"\n\nNS_ :\n\nBS_:\n");
    let mut nodes = vec![DAEMON_NODE.to_string()];
    nodes.extend(Component::ALL.iter().map(|c| c.tag().to_string()));
    let _ = writeln!(s, "BU_: {}\n", nodes.join(" "));
    let msgs = messages();
    for (id, name, tx, layout) in &msgs {
        let _ = writeln!(s, "BO_ {id} {name}: {} {tx}", layout.dlc);
        let rx = if tx == DAEMON_NODE {
            name.split('_').next().unwrap_or("Vector__XXX")
        } else {
            DAEMON_NODE
        };
        let rx = if *id == u32::from(FUNCTION_NMT) {
            "Vector__XXX"
        } else {
            rx
        };
        for sg in layout.signals {
            let _ = writeln!(
                s,
                " SG_ {} : {}|{}@1{} ({},{}) [{}|{}] \"{}\" {rx}",
                sg.name,
                sg.start_bit,
                sg.len,
                if sg.signed { '-' } else { '+' },
                sg.factor,
                sg.offset,
                sg.min,
                sg.max,
                sg.unit
            );
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(
        s,
        "CM_ \"Rheology station bus, slot 0. Node id = 32*slot + report component number (Fig. 2.1). \
TPDO1 0x180+node, RPDO1 0x200+node, EMCY 0x080+node, heartbeat 0x700+node. Reserved bits are zero.\";"
    );
    for (id, _, _, layout) in &msgs {
        if let Some(sg) = layout.signals.iter().find(|sg| sg.name == "seq") {
            let _ = writeln!(
                s,
                "CM_ SG_ {id} {} \"Per-node wrapping counter; a gap means lost frames.\";",
                sg.name
            );
        }
    }
    for (id, _, _, layout) in &msgs {
        if layout.name == signal::VALVE_POSITION.name {
            let _ = writeln!(
                s,
                "VAL_ {id} position 0 \"closed\" 1 \"open\" 2 \"moving\" 3 \"fault\" ;"
            );
        }
    }
    s
}

/// Why a DBC line could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("DBC line {line}: {what}")]
pub struct DbcError {
    /// 1-based line.
    pub line: usize,
    /// What was wrong.
    pub what: String,
}

/// Read the `BO_` and `SG_` entries of a DBC (other sections are skipped).
pub fn parse(text: &str) -> Result<Vec<DbcMessage>, DbcError> {
    let mut out: Vec<DbcMessage> = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        let err = |what: &str| DbcError {
            line: i + 1,
            what: what.to_string(),
        };
        if let Some(rest) = line.strip_prefix("BO_ ") {
            let mut f = rest.split_whitespace();
            let id = f
                .next()
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| err("bad id"))?;
            let name = f
                .next()
                .and_then(|v| v.strip_suffix(':'))
                .ok_or_else(|| err("bad name"))?;
            let dlc = f
                .next()
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| err("bad dlc"))?;
            let transmitter = f.next().ok_or_else(|| err("no transmitter"))?;
            out.push(DbcMessage {
                id,
                name: name.into(),
                dlc,
                transmitter: transmitter.into(),
                signals: vec![],
            });
        } else if let Some(rest) = line.strip_prefix("SG_ ") {
            let msg = out.last_mut().ok_or_else(|| err("SG_ before BO_"))?;
            let (name, rest) = rest.split_once(':').ok_or_else(|| err("no ':'"))?;
            let mut f = rest.split_whitespace();
            let layout = f.next().ok_or_else(|| err("no layout"))?;
            let (start, rest) = layout.split_once('|').ok_or_else(|| err("no '|'"))?;
            let (len, order) = rest.split_once('@').ok_or_else(|| err("no '@'"))?;
            let scale = f.next().ok_or_else(|| err("no scale"))?;
            let scale = scale.trim_start_matches('(').trim_end_matches(')');
            let (factor, offset) = scale.split_once(',').ok_or_else(|| err("bad scale"))?;
            let range = f.next().ok_or_else(|| err("no range"))?;
            let range = range.trim_start_matches('[').trim_end_matches(']');
            let (min, max) = range.split_once('|').ok_or_else(|| err("bad range"))?;
            let unit = f.next().ok_or_else(|| err("no unit"))?.trim_matches('"');
            let num = |v: &str| v.parse::<f64>().map_err(|_| err("bad number"));
            msg.signals.push(DbcSignal {
                name: name.trim().into(),
                start_bit: start.parse().map_err(|_| err("bad start"))?,
                len: len.parse().map_err(|_| err("bad length"))?,
                little_endian: order.starts_with('1'),
                signed: order.ends_with('-'),
                factor: num(factor)?,
                offset: num(offset)?,
                min: num(min)?,
                max: num(max)?,
                unit: unit.into(),
            });
        }
    }
    Ok(out)
}
