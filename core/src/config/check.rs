//! Every problem of a config's text at once, each with its key path
//! (`marsh[0].tube_diameter_m`, `http.bind`) and the reason: the one
//! validator of a run config. `rheod check-config`, `rheod run` (through
//! [`RunConfig::parse`]) and `rheod demo --http` (after its command-line
//! overrides) all call [`problems`], then rheod's environment checks (the
//! data directory and the token file, which look at the file system). A
//! config that passes both builds its stations and starts without a panic
//! (every duration is bounded: [`super::duration_problem`]).
//!
//! Pure: the caller reads the file. The key path of a type error, an
//! unknown key or a missing one comes from the deserializer itself
//! (`serde_path_to_error` records the path as serde walks the document), so
//! it is right for inline tables, dotted keys and multi-line arrays alike;
//! a syntax error, which has no key, is named by its line.

use super::file::RunConfig;
use serde_path_to_error::Segment;
use std::fmt;
use std::path::Path;

/// One problem of a config.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// Where: `marsh[1].slot`, `wits.items[2]`, or `line 12` for syntax.
    pub key: String,
    /// Why.
    pub reason: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.key, self.reason)
    }
}

/// How many keys with a type error are set aside (to find the others) before
/// the rest of the file is given up on.
const MAX_TYPE_ERRORS: usize = 64;

/// Check a config's text: the parsed config, or every problem found.
///
/// A key whose value has the wrong type (or is unknown) is reported and set
/// aside, and the rest of the file parsed again, so that every such key is
/// named at once; the range checks ([`problems`]) then run on what parsed,
/// except on the stations that had a key set aside (their defaults would
/// stand in for what the file says) and on the keys set aside.
pub fn check(text: &str) -> Result<RunConfig, Vec<Problem>> {
    if text.trim().is_empty() {
        return Err(vec![Problem {
            key: "interface".into(),
            reason: "the file is empty: it needs at least `interface = \"can0\"` and a [[marsh]], [[helical]] or [[concentric]] table".into(),
        }]);
    }
    let mut doc: toml::Table = match toml::from_str(text) {
        Ok(d) => d,
        Err(e) => {
            let key = e.span().map_or_else(
                || "file".to_string(),
                |s| format!("line {}", line_of(text, s.start)),
            );
            return Err(vec![Problem {
                key,
                reason: reason_of(&e),
            }]);
        }
    };
    let mut out = Vec::new();
    let mut set_aside: Vec<String> = Vec::new();
    let cfg = loop {
        let de = toml::Value::Table(doc.clone());
        let e = match serde_path_to_error::deserialize::<_, RunConfig>(de) {
            Ok(cfg) => break Some(cfg),
            Err(e) => e,
        };
        let segments: Vec<Segment> = e.path().iter().cloned().collect();
        let at = key_path(&segments);
        let reason = reason_of(e.inner());
        // A missing key: the path is the table that lacks it; name the key
        // itself (unless it is missing because it was set aside).
        let missing = reason
            .strip_prefix("missing field `")
            .and_then(|m| m.split('`').next())
            .map(str::to_string);
        if let Some(field) = missing {
            let key = join(&at, &field);
            if !set_aside.contains(&key) {
                out.push(Problem { key, reason });
            }
            break None;
        }
        out.push(Problem {
            key: if at.is_empty() { "file".into() } else { at },
            reason,
        });
        if set_aside.len() >= MAX_TYPE_ERRORS {
            break None;
        }
        match remove(&mut doc, &segments) {
            Some(removed) => set_aside.push(key_path(&segments[..removed])),
            None => break None,
        }
    };
    if let Some(cfg) = &cfg {
        let aside = |key: &str| {
            set_aside.iter().any(|a| {
                key == a
                    || key
                        .strip_prefix(a.as_str())
                        .is_some_and(|rest| rest.starts_with('.') || rest.starts_with('['))
            })
        };
        let tainted: Vec<String> = set_aside.iter().filter_map(|k| station_of(k)).collect();
        out.extend(
            problems_except(cfg, &tainted)
                .into_iter()
                .filter(|p| !aside(&p.key)),
        );
    }
    match cfg {
        Some(cfg) if out.is_empty() => Ok(cfg),
        _ => Err(out),
    }
}

/// The parser's account of an error; some (a control character in a
/// comment, found by the fuzzer) come without one: say what it is.
fn reason_of(e: &toml::de::Error) -> String {
    match e.message().trim() {
        "" => "not valid TOML here (a control character or a stray byte?)".to_string(),
        m => m.to_string(),
    }
}

/// The line (from 1) of byte `at` of `text`.
fn line_of(text: &str, at: usize) -> usize {
    let at = at.min(text.len());
    text.as_bytes()[..at]
        .iter()
        .filter(|b| **b == b'\n')
        .count()
        + 1
}

/// `table.key`, or `key` at the top.
fn join(table: &str, key: &str) -> String {
    if table.is_empty() {
        key.to_string()
    } else {
        format!("{table}.{key}")
    }
}

/// The key path of deserializer path segments: `marsh[1].tube_diameter_m`,
/// `wits.items[2]`, `wits.stations.marsh-1.density_item`.
fn key_path(segments: &[Segment]) -> String {
    let mut out = String::new();
    for s in segments {
        match s {
            Segment::Seq { index } => out += &format!("[{index}]"),
            Segment::Map { key } => out = join(&out, key),
            Segment::Enum { variant } => out = join(&out, variant),
            Segment::Unknown => out = join(&out, "?"),
        }
    }
    out
}

/// The station (`marsh[1]`, `helical[0]`) a key path is in, if any.
fn station_of(key: &str) -> Option<String> {
    let end = key.find(']')?;
    let station = &key[..=end];
    (station.starts_with("marsh[")
        || station.starts_with("helical[")
        || station.starts_with("concentric["))
    .then(|| station.to_string())
}

/// Take out of `doc` the value at `path` (a whole array for one of its
/// elements: the indices after it would shift): how many segments of the
/// path the taken value is at, or `None` when the path leads nowhere.
fn remove(doc: &mut toml::Table, path: &[Segment]) -> Option<usize> {
    // The last map key of the path: what is removed.
    let last_key = path
        .iter()
        .rposition(|s| matches!(s, Segment::Map { .. }))?;
    let mut table = doc;
    let mut i = 0;
    while i < last_key {
        let Segment::Map { key } = &path[i] else {
            return None;
        };
        let mut v = table.get_mut(key.as_str())?;
        i += 1;
        if let (Some(Segment::Seq { index }), true) = (path.get(i), i < last_key) {
            v = v.as_array_mut()?.get_mut(*index)?;
            i += 1;
        }
        table = v.as_table_mut()?;
    }
    let Segment::Map { key } = &path[last_key] else {
        return None;
    };
    table.remove(key.as_str())?;
    Some(last_key + 1)
}

/// Why `name` cannot be a network interface's name (Linux's
/// `dev_valid_name`: 1–15 bytes, no `/`, `:`, NUL or white space, not `.`
/// or `..`); `None` if it can.
pub fn interface_problem(name: &str) -> Option<String> {
    if name.trim().is_empty() {
        return Some("must name a CAN interface (can0, vcan0)".into());
    }
    if name.len() > 15 {
        return Some(format!(
            "{name:?} is {} bytes: an interface name has at most 15",
            name.len()
        ));
    }
    if name == "."
        || name == ".."
        || name.contains(|c: char| matches!(c, '/' | ':' | '\0') || c.is_whitespace())
    {
        return Some(format!(
            "{name:?} cannot be an interface name (no `/`, `:`, NUL or white space)"
        ));
    }
    None
}

/// Every problem of a parsed config that can be seen without the file
/// system, each with its key path.
pub fn problems(cfg: &RunConfig) -> Vec<Problem> {
    problems_except(cfg, &[])
}

/// [`problems`], without those of the `skipped` stations (`marsh[1]`),
/// which also take no part in the checks across stations.
fn problems_except(cfg: &RunConfig, skipped: &[String]) -> Vec<Problem> {
    let mut out = Vec::new();
    let mut p = |key: String, reason: String| out.push(Problem { key, reason });
    if let Some(why) = interface_problem(&cfg.interface) {
        p("interface".into(), why);
    }
    if cfg.marsh.is_empty() && cfg.helical.is_empty() && cfg.concentric.is_empty() {
        p(
            "marsh".into(),
            "no station: add a [[marsh]], [[helical]] or [[concentric]] table".into(),
        );
    }
    // A slot is a range of node ids on one bus: unique per interface.
    let mut slots: Vec<(String, u8, String)> = Vec::new();
    let mut names: Vec<(String, String)> = Vec::new();
    let mut seen = |interface: Option<&str>,
                    slot: u8,
                    name: &str,
                    at: String,
                    p: &mut dyn FnMut(String, String)| {
        if let Some(why) = interface.and_then(interface_problem) {
            p(format!("{at}.interface"), why);
        }
        let on = interface.unwrap_or(&cfg.interface);
        if let Some((_, _, other)) = slots.iter().find(|(i, s, _)| *i == on && *s == slot) {
            p(
                format!("{at}.slot"),
                format!(
                    "slot {slot} (node ids {}–{}) on {on} is already used by {other}",
                    32 * u32::from(slot),
                    32 * u32::from(slot) + 31
                ),
            );
        } else {
            slots.push((on.to_string(), slot, at.clone()));
        }
        if let Some((_, other)) = names.iter().find(|(n, _)| n == name) {
            p(
                format!("{at}.name"),
                format!("name {name:?} is already used by {other}"),
            );
        } else {
            names.push((name.to_string(), at));
        }
    };
    for (i, m) in cfg.marsh.iter().enumerate() {
        let at = format!("marsh[{i}]");
        if skipped.contains(&at) {
            continue;
        }
        for e in m.problems() {
            p(format!("{at}.{}", e.field), e.reason);
        }
        seen(m.interface.as_deref(), m.slot, &m.name, at, &mut p);
    }
    for (i, h) in cfg.helical.iter().enumerate() {
        let at = format!("helical[{i}]");
        if skipped.contains(&at) {
            continue;
        }
        for e in h.problems() {
            match e {
                crate::helical::HelicalError::Config { field, reason } => {
                    p(format!("{at}.{field}"), reason)
                }
                other => p(at.clone(), other.to_string()),
            }
        }
        seen(h.interface.as_deref(), h.slot, &h.name, at, &mut p);
    }
    for (i, c) in cfg.concentric.iter().enumerate() {
        let at = format!("concentric[{i}]");
        if skipped.contains(&at) {
            continue;
        }
        for e in c.problems() {
            let crate::concentric::ConcentricError::Config { field, reason } = e;
            p(format!("{at}.{field}"), reason);
        }
        seen(c.interface.as_deref(), c.slot, &c.name, at, &mut p);
    }
    if let Some(a) = cfg.http.bind.filter(|a| !a.ip().is_loopback()) {
        tracing::warn!(bind = %a, "HTTP is not on loopback");
    }
    if cfg
        .http
        .token
        .as_deref()
        .is_some_and(|t| t.trim().len() < 16)
    {
        p("http.token".into(), "must be at least 16 characters".into());
    }
    for (i, h) in cfg.http.allowed_hosts.iter().enumerate() {
        if let Some(why) = super::hosts::host_entry_problem(h) {
            p(format!("http.allowed_hosts[{i}]"), why);
        }
    }
    if cfg.http.token.is_some() && cfg.http.token_file.is_some() {
        p(
            "http.token_file".into(),
            "give token or token_file, not both".into(),
        );
    }
    if !(cfg.store.retention_days.is_finite() && cfg.store.retention_days > 0.0) {
        p(
            "store.retention_days".into(),
            format!(
                "must be a positive number of days, got {}",
                cfg.store.retention_days
            ),
        );
    }
    if let Some(w) = &cfg.wits {
        if w.port.trim().is_empty() {
            p("wits.port".into(), "must name a serial device".into());
        }
        if !(300..=4_000_000).contains(&w.baud) {
            p(
                "wits.baud".into(),
                format!("{} is not a serial baud rate", w.baud),
            );
        }
        if w.items.is_empty() {
            p("wits.items".into(), "needs at least one item".into());
        }
        for (i, item) in w.items.iter().enumerate() {
            if !crate::export::wits::is_known(item) {
                p(
                    format!("wits.items[{i}]"),
                    format!("{item:?} is not one of 0131, 0132, 2015, 2016, 2018, 2019, 2020, 2021, 2050–2055"),
                );
            }
        }
    }
    if let Some(w) = &cfg.wits {
        // WITS0's per-station choices: one density item and one sample
        // location per station on the port.
        let marsh: Vec<&str> = cfg.marsh.iter().map(|m| m.name.as_str()).collect();
        // The stations that measure no density: helical and concentric.
        let helical: Vec<&str> = cfg
            .helical
            .iter()
            .map(|h| h.name.as_str())
            .chain(cfg.concentric.iter().map(|c| c.name.as_str()))
            .collect();
        for (key, reason) in crate::export::wits::station_problems(w, &marsh, &helical) {
            p(key, reason);
        }
    }
    if let Some(m) = &cfg.mqtt {
        let stations: Vec<(&str, String)> = cfg
            .marsh
            .iter()
            .enumerate()
            .map(|(i, s)| (s.name.as_str(), format!("marsh[{i}]")))
            .chain(
                cfg.helical
                    .iter()
                    .enumerate()
                    .map(|(i, s)| (s.name.as_str(), format!("helical[{i}]"))),
            )
            .chain(
                cfg.concentric
                    .iter()
                    .enumerate()
                    .map(|(i, s)| (s.name.as_str(), format!("concentric[{i}]"))),
            )
            .filter(|(_, at)| !skipped.contains(at))
            .collect();
        for (key, reason) in super::mqtt::problems(m, &stations) {
            p(key, reason);
        }
    }
    if let Some(d) = &cfg.data_dir {
        if let Some(reason) = data_dir_path_problem(d) {
            p("data_dir".into(), reason);
        }
    }
    out
}

/// Why `dir` cannot be a data directory, from its path alone: empty, or in
/// a kernel pseudo-file system.
pub fn data_dir_path_problem(dir: &Path) -> Option<String> {
    if dir.as_os_str().is_empty() {
        return Some("must not be empty: give the directory for the record store".into());
    }
    ["/proc", "/sys", "/dev"]
        .iter()
        .find(|k| dir.starts_with(k))
        .map(|k| {
            format!(
                "{} is not a writable directory ({k} is a kernel file system)",
                dir.display()
            )
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_problem_is_reported_with_its_key_path() {
        let text = "interface = \"vcan0\"\n\
            [http]\nbind = \"localhost\"\nallowed_hosts = [\"rig-pc.local:8080\", \"evil/path\"]\n\
            [[marsh]]\nname = \"a\"\nslot = 0\ntube_diameter_m = 0.0\nfill_steps_pa = []\n\
            [[marsh]]\nname = \"a\"\nslot = 0\n\
            [wits]\nport = \"/dev/ttyS0\"\nbaud = 7\nitems = [\"2015\", \"9999\"]\n";
        let errs = check(text).unwrap_err();
        let keys: Vec<&str> = errs.iter().map(|e| e.key.as_str()).collect();
        for k in [
            "http.bind",
            "marsh[0].tube_diameter_m",
            "marsh[0].fill_steps_pa",
            "marsh[1].slot",
            "marsh[1].name",
            "wits.baud",
            "wits.items[1]",
            "http.allowed_hosts[1]",
        ] {
            assert!(keys.contains(&k), "{k} missing from {errs:?}");
        }
        assert!(
            errs.iter()
                .any(|e| e.reason.contains("already used by marsh[0]")),
            "{errs:?}"
        );
    }

    #[test]
    fn the_density_range_must_be_a_range() {
        let errs = check(
            "interface = \"vcan0\"\n[[marsh]]\nname = \"m\"\nslot = 0\n\
             density_min_kg_m3 = 2000.0\ndensity_max_kg_m3 = 900.0\ntare_tolerance_kg = -1.0\n",
        )
        .unwrap_err();
        let keys: Vec<&str> = errs.iter().map(|e| e.key.as_str()).collect();
        assert!(keys.contains(&"marsh[0].density_max_kg_m3"), "{errs:?}");
        assert!(keys.contains(&"marsh[0].tare_tolerance_kg"), "{errs:?}");
    }

    #[test]
    fn the_yield_plan_is_checked_with_its_keys() {
        let errs = check(
            "interface = \"vcan0\"\n[[helical]]\nname = \"h\"\nslot = 0\n\
             yield_sweep_openings_pct = [100.0, 0.0]\nyield_point_s = -1.0\n\
             yield_interval_timeout_s = 0.0\n",
        )
        .unwrap_err();
        let keys: Vec<&str> = errs.iter().map(|e| e.key.as_str()).collect();
        for k in [
            "helical[0].yield_sweep_openings_pct",
            "helical[0].yield_point_s",
            "helical[0].yield_interval_timeout_s",
        ] {
            assert!(keys.contains(&k), "{k} missing from {errs:?}");
        }
        // No yield plan at all is allowed: the sweep never changes.
        check("interface = \"vcan0\"\n[[helical]]\nname = \"h\"\nslot = 0\nyield_sweep_openings_pct = []\n")
            .expect("an empty yield plan is valid");
    }

    #[test]
    fn a_nul_in_a_comment_is_a_problem_with_a_reason() {
        // Found by the `config` fuzz target: the parser's message was empty.
        let errs = check("interface = \"vcan0\"\n# a\0comment\n").unwrap_err();
        assert_eq!(errs.len(), 1, "{errs:?}");
        assert_eq!(errs[0].key, "line 2", "{errs:?}");
        assert!(!errs[0].reason.is_empty(), "{errs:?}");
    }

    #[test]
    fn a_syntax_or_unknown_key_error_names_its_table() {
        let errs =
            check("interface = \"vcan0\"\n[[marsh]]\nslot = 0\n[[marsh]]\ntube_diameter = 1\n")
                .unwrap_err();
        assert_eq!(errs[0].key, "marsh[1].tube_diameter", "{errs:?}");
        assert!(errs[0].reason.contains("unknown field"), "{errs:?}");
    }

    /// The key path of a problem is the deserializer's, not a guess from
    /// the line the error is on: right for an inline table, a dotted key
    /// and an element on its own line of a multi-line array (where the old
    /// guess named `line N`, the table, or the key on an earlier line).
    #[test]
    fn a_problem_in_an_inline_table_a_dotted_key_or_a_multi_line_array_names_its_key() {
        let station = "[[marsh]]\nname = \"m\"\nslot = 0\n";
        let want = "\"nope\" is not an address:port (or \"off\")";
        for http in ["http = { bind = \"nope\" }\n", "http.bind = \"nope\"\n"] {
            let errs = check(&format!("interface = \"vcan0\"\n{http}{station}")).unwrap_err();
            assert_eq!(errs.len(), 1, "{http}: {errs:?}");
            assert_eq!(errs[0].key, "http.bind", "{http}: {errs:?}");
            assert_eq!(errs[0].reason, want, "{http}: {errs:?}");
        }
        // An inline table under an array of tables, several keys on a line.
        let errs = check(
            "interface = \"vcan0\"\n[[marsh]]\nname = \"m\"\ncalibration = { fluid = \"oil\", cycles = \"3\" }\n",
        )
        .unwrap_err();
        assert_eq!(errs.len(), 1, "{errs:?}");
        assert_eq!(errs[0].key, "marsh[0].calibration.cycles", "{errs:?}");
        // A bad element on its own line of a multi-line array.
        let errs = check(
            "interface = \"vcan0\"\n[[marsh]]\nname = \"m\"\n\
             [wits]\nport = \"/dev/ttyS0\"\nitems = [\n  \"2015\",\n  2016,\n]\n",
        )
        .unwrap_err();
        assert_eq!(errs.len(), 1, "{errs:?}");
        assert_eq!(errs[0].key, "wits.items[1]", "{errs:?}");
        assert!(errs[0].reason.contains("expected a string"), "{errs:?}");
        let errs = check(
            "interface = \"vcan0\"\n[[marsh]]\nname = \"m\"\nfill_steps_pa = [\n  200.0,\n  \"400\",\n]\n",
        )
        .unwrap_err();
        assert_eq!(errs[0].key, "marsh[0].fill_steps_pa[1]", "{errs:?}");
    }

    #[test]
    fn the_bind_address_is_parsed_once_into_its_type() {
        let station = "[[marsh]]\nname = \"m\"\nslot = 0\n";
        let off = check(&format!(
            "interface = \"vcan0\"\n[http]\nbind = \"off\"\n{station}"
        ))
        .unwrap();
        assert_eq!(off.http.bind, None);
        let on = check(&format!(
            "interface = \"vcan0\"\n[http]\nbind = \"[::1]:9000\"\n{station}"
        ))
        .unwrap();
        assert_eq!(on.http.bind, Some("[::1]:9000".parse().unwrap()));
        let default = check(&format!("interface = \"vcan0\"\n{station}")).unwrap();
        assert_eq!(default.http.bind, Some(super::super::file::DEFAULT_BIND));
        let errs = check(&format!(
            "interface = \"vcan0\"\n[http]\nbind = 8080\n{station}"
        ))
        .unwrap_err();
        assert_eq!(errs[0].key, "http.bind", "{errs:?}");
    }

    /// Every mistyped or unknown key at once, and no range problem made up
    /// from the defaults that stand in for a key set aside.
    #[test]
    fn every_type_error_is_reported_and_none_invented() {
        let errs = check(
            "interface = \"vcan0\"\n\
             [[marsh]]\nname = \"a\"\nslot = \"zero\"\n\
             [[marsh]]\nname = \"b\"\nslot = 0\ntube_diameter = 1\n\
             [store]\nretention_days = \"long\"\n",
        )
        .unwrap_err();
        let keys: Vec<&str> = errs.iter().map(|e| e.key.as_str()).collect();
        assert_eq!(
            keys,
            [
                "marsh[0].slot",
                "marsh[1].tube_diameter",
                "store.retention_days"
            ],
            "{errs:?}"
        );
        // marsh[0]'s slot, set aside, is not the default 0 that marsh[1]
        // really uses: no slot clash is reported.
        assert!(
            !errs.iter().any(|e| e.reason.contains("already used")),
            "{errs:?}"
        );
        // A required key of the wrong type is named once, not again as
        // missing.
        let errs = check("interface = 5\n[[marsh]]\nname = \"m\"\n").unwrap_err();
        assert_eq!(errs.len(), 1, "{errs:?}");
        assert_eq!(errs[0].key, "interface", "{errs:?}");
        assert!(errs[0].reason.contains("expected a string"), "{errs:?}");
    }

    #[test]
    fn the_shipped_configs_check_clean() {
        for f in ["rheod-sim.toml", "rheod.toml"] {
            let p = format!("{}/../deploy/{f}", env!("CARGO_MANIFEST_DIR"));
            let text = std::fs::read_to_string(&p).unwrap();
            if let Err(e) = check(&text) {
                panic!("{f}: {e:?}");
            }
        }
    }

    #[test]
    fn a_slot_is_unique_per_interface_and_interface_names_are_checked() {
        // Slot 0 on the file's vcan0 and slot 0 on vcan1: two stations.
        let cfg = check(
            "interface = \"vcan0\"\n\
             [[marsh]]\nname = \"a\"\nslot = 0\n\
             [[marsh]]\nname = \"b\"\nslot = 0\ninterface = \"vcan1\"\n\
             [[helical]]\nname = \"c\"\nslot = 1\ninterface = \"vcan1\"\n",
        )
        .expect("a slot each per interface");
        assert_eq!(cfg.interfaces(), ["vcan0", "vcan1"]);
        let set = cfg.stations(std::time::Duration::ZERO).unwrap();
        let buses: Vec<usize> = set.buses().iter().map(|b| b.index()).collect();
        assert_eq!(buses, [0, 1, 1]);
        // Every station on its own interface: the file's is not opened.
        let cfg = check("interface = \"vcan0\"\n[[marsh]]\nname = \"a\"\ninterface = \"can3\"\n")
            .unwrap();
        assert_eq!(cfg.interfaces(), ["can3"]);
        // The same slot twice on one interface, named or by default.
        let errs = check(
            "interface = \"vcan0\"\n\
             [[marsh]]\nname = \"a\"\nslot = 2\ninterface = \"vcan0\"\n\
             [[helical]]\nname = \"c\"\nslot = 2\n\
             [[marsh]]\nname = \"d\"\nslot = 1\ninterface = \"this-is-far-too-long\"\n\
             [[marsh]]\nname = \"e\"\nslot = 3\ninterface = \"can:1\"\n",
        )
        .unwrap_err();
        let keys: Vec<&str> = errs.iter().map(|e| e.key.as_str()).collect();
        assert_eq!(
            keys,
            [
                "marsh[1].interface",
                "marsh[2].interface",
                "helical[0].slot"
            ],
            "{errs:?}"
        );
        assert!(errs[2].reason.contains("on vcan0"), "{errs:?}");
    }
}

/// The property of the one validator: a random config either fails with
/// every problem naming a key, or builds its stations and runs their timers
/// (the code path of `rheod run` and `rheod demo` up to the bus) without a
/// panic.
#[cfg(test)]
mod property {
    use super::*;
    use device_sim::rng::Rng;
    use std::time::Duration;

    /// A random value for a numeric key whose default is `d`: mostly sane,
    /// often at or past a bound, sometimes absurd.
    fn number(rng: &mut Rng, d: f64) -> f64 {
        let pool = [
            d,
            0.5 * d,
            2.0 * d,
            0.0,
            -1.0,
            1e-300,
            1e-4,
            1e-3,
            86_400.0,
            86_401.0,
            1e30,
            f64::MAX,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            10f64.powf(18.0 * rng.uniform() - 6.0),
        ];
        pool[(rng.next_u64() % pool.len() as u64) as usize]
    }

    fn mutate(rng: &mut Rng, table: &mut toml::Table, p: f64) {
        let names = ["ok-1", "", "a/b", "x\ny", "tab\there", "ünï", ".", "n.2_x"];
        for (key, v) in table.iter_mut() {
            if rng.uniform() >= p {
                continue;
            }
            let new = match &*v {
                toml::Value::Float(d) => toml::Value::Float(number(rng, *d)),
                toml::Value::Integer(i) => {
                    toml::Value::Integer((*i + (rng.next_u64() % 7) as i64 - 3).max(0))
                }
                toml::Value::String(_) if key == "name" => {
                    toml::Value::String(names[(rng.next_u64() % 8) as usize].into())
                }
                toml::Value::Array(a) => toml::Value::Array(match rng.next_u64() % 3 {
                    0 => Vec::new(),
                    1 => a
                        .iter()
                        .map(|x| toml::Value::Float(number(rng, x.as_float().unwrap_or(1.0))))
                        .collect(),
                    _ => a.clone(),
                }),
                other => other.clone(),
            };
            *v = new;
        }
    }

    /// TOML text of a value (the crate is built without its writer).
    fn value(v: &toml::Value) -> String {
        match v {
            toml::Value::Float(f) if f.is_nan() => "nan".into(),
            toml::Value::Float(f) if f.is_infinite() => {
                if *f > 0.0 { "inf" } else { "-inf" }.into()
            }
            toml::Value::Float(f) => format!("{f:?}"),
            toml::Value::Integer(i) => i.to_string(),
            toml::Value::Boolean(b) => b.to_string(),
            toml::Value::String(s) => format!("{s:?}"),
            toml::Value::Array(a) => {
                format!("[{}]", a.iter().map(value).collect::<Vec<_>>().join(", "))
            }
            // An inline table (a sub-table such as `[marsh.gel]`, or a
            // station's `calibration`).
            toml::Value::Table(t) => format!(
                "{{ {} }}",
                t.iter()
                    .map(|(k, v)| format!("{k} = {}", value(v)))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            other => panic!("no TOML writer for {other:?}"),
        }
    }

    /// TOML text of a config: top-level keys, then arrays of tables.
    fn emit(doc: &toml::Table) -> String {
        let mut out = String::new();
        let mut tables = String::new();
        for (k, v) in doc {
            match v {
                toml::Value::Array(a) if a.iter().all(|t| t.is_table()) && !a.is_empty() => {
                    for t in a.iter().filter_map(|t| t.as_table()) {
                        tables += &format!("[[{k}]]\n");
                        for (k, v) in t {
                            tables += &format!("{k} = {}\n", value(v));
                        }
                    }
                }
                v => out += &format!("{k} = {}\n", value(v)),
            }
        }
        out + &tables
    }

    #[test]
    fn a_config_that_passes_the_check_starts_without_a_panic() {
        let marsh = toml::Table::try_from(crate::config::StationConfig::default()).unwrap();
        let helical = toml::Table::try_from(crate::helical::HelicalConfig::default()).unwrap();
        let dir = std::env::temp_dir();
        let mut rng = Rng::new(14);
        let (mut passed, mut failed) = (0, 0);
        for case in 0..600 {
            let mut doc = toml::Table::new();
            doc.insert("interface".into(), "vcan0".into());
            doc.insert("data_dir".into(), dir.display().to_string().into());
            let mut m = marsh.clone();
            mutate(&mut rng, &mut m, 0.08);
            let mut stations = vec![("marsh", m)];
            if case % 4 == 0 {
                let mut h = helical.clone();
                h.insert("slot".into(), 1.into());
                // The geometry stays (each new aspect ratio builds a duct
                // table); every other key is drawn.
                let geometry = ["height_m", "width_m", "length_m", "second_length_m"];
                let kept: Vec<_> = geometry.iter().map(|k| (k, h.get(*k).cloned())).collect();
                mutate(&mut rng, &mut h, 0.08);
                for (k, v) in kept {
                    if let Some(v) = v {
                        h.insert((*k).to_string(), v);
                    }
                }
                stations.push(("helical", h));
            }
            for (kind, t) in stations {
                doc.insert(kind.into(), toml::Value::Array(vec![toml::Value::Table(t)]));
            }
            let text = emit(&doc);
            match check(&text) {
                Err(problems) => {
                    failed += 1;
                    for p in &problems {
                        let named = p.key.starts_with("marsh[0].")
                            || p.key.starts_with("helical[0].")
                            || p.key == "data_dir";
                        assert!(named, "case {case}: {p} does not name a key\n{text}");
                        let field = p.key.rsplit('.').next().unwrap_or("");
                        assert!(
                            text.contains(&format!("{field} =")),
                            "case {case}: {p} names no key of the file\n{text}"
                        );
                    }
                }
                Ok(cfg) => {
                    passed += 1;
                    drive(&cfg, &text);
                }
            }
        }
        // Both sides of the property were exercised.
        assert!(
            passed > 50 && failed > 50,
            "{passed} passed, {failed} failed"
        );
    }

    /// Build the stations as `rheod run` does and run their timers, a bus
    /// loss and its return, for a simulated hour.
    fn drive(cfg: &RunConfig, text: &str) {
        let mut set = cfg
            .stations(Duration::ZERO)
            .unwrap_or_else(|e| panic!("a checked config does not build: {e}\n{text}"));
        let mut now = Duration::ZERO;
        set.handle_command(now, crate::station::OperatorCommand::Start);
        for i in 0..200 {
            while set.poll_output().is_some() {}
            let next = set
                .poll_timeout()
                .unwrap_or(now + Duration::from_secs(1))
                .max(now + Duration::from_millis(1));
            now = next.min(now + Duration::from_secs(60));
            match i {
                50 => set.handle_bus_lost(now, "down"),
                60 => set.handle_bus_restored(now),
                _ => set.handle_timeout(now),
            }
            if now > Duration::from_secs(3600) {
                break;
            }
        }
    }
}
