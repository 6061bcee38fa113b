//! `rheod check-config FILE`: every problem of a config file at once, each
//! with its key path (`marsh[0].tube_diameter_m`, `http.bind`) and the reason.
//!
//! The one validator of a run config: `check-config`, `rheod run` (through
//! [`RunConfig::parse`]) and `rheod demo --http` (after its command-line
//! overrides) all call [`problems`] and then [`environment_problems`]. A
//! config that passes both builds its stations and starts without a panic
//! (every duration is bounded: [`rheo_core::config::duration_problem`]).
//! [`check`] and [`problems`] are pure (the caller reads the file);
//! [`environment_problems`] looks at the file system: the data directory and
//! the token file.

use crate::run::RunConfig;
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

/// The key path of the table and key at byte `at` of `text` (for the TOML
/// parser's errors, which carry a span but no path).
fn key_path_at(text: &str, at: usize) -> String {
    let mut table = String::new();
    let mut counts: std::collections::HashMap<String, usize> = Default::default();
    let mut key = String::new();
    let mut line_no = 0;
    let mut offset = 0;
    for (i, line) in text.split_inclusive('\n').enumerate() {
        let t = line.trim();
        if offset > at {
            break;
        }
        line_no = i + 1;
        key.clear();
        if let Some(name) = t.strip_prefix("[[").and_then(|r| r.split("]]").next()) {
            let name = name.trim().to_string();
            let n = counts.entry(name.clone()).or_insert(0);
            table = format!("{name}[{n}]");
            *n += 1;
        } else if let Some(name) = t.strip_prefix('[').and_then(|r| r.split(']').next()) {
            table = name.trim().to_string();
        } else if let Some((k, _)) = t.split_once('=') {
            if !t.starts_with('#') {
                key = k.trim().to_string();
            }
        }
        offset += line.len();
    }
    match (table.is_empty(), key.is_empty()) {
        (true, true) => format!("line {line_no}"),
        (true, false) => key,
        (false, true) => table,
        (false, false) => format!("{table}.{key}"),
    }
}

/// Check a config's text: the parsed config, or every problem found.
pub fn check(text: &str) -> Result<RunConfig, Vec<Problem>> {
    if text.trim().is_empty() {
        return Err(vec![Problem {
            key: "interface".into(),
            reason: "the file is empty: it needs at least `interface = \"can0\"` and a [[marsh]] or [[helical]] table".into(),
        }]);
    }
    let cfg: RunConfig = match toml::from_str(text) {
        Ok(c) => c,
        Err(e) => {
            let mut key = e
                .span()
                .map_or_else(|| "file".to_string(), |s| key_path_at(text, s.start));
            // A missing key: the parser's span is the table that lacks it
            // (empty for a top-level key); name the key itself.
            let missing = e
                .message()
                .strip_prefix("missing field `")
                .and_then(|m| m.split('`').next());
            if let (Some(field), Some(span)) = (missing, e.span()) {
                key = if span.is_empty() || key.starts_with("line ") {
                    field.to_string()
                } else {
                    format!("{key}.{field}")
                };
            }
            // The parser gives some errors (a control character in a
            // comment, found by the fuzzer) no message: say what it is.
            let reason = match e.message().trim() {
                "" => "not valid TOML here (a control character or a stray byte?)".to_string(),
                m => m.to_string(),
            };
            return Err(vec![Problem { key, reason }]);
        }
    };
    let out = problems(&cfg);
    if out.is_empty() {
        Ok(cfg)
    } else {
        Err(out)
    }
}

/// Every problem of a parsed config that can be seen without the file
/// system, each with its key path.
pub fn problems(cfg: &RunConfig) -> Vec<Problem> {
    let mut out = Vec::new();
    let mut p = |key: String, reason: String| out.push(Problem { key, reason });
    if cfg.interface.trim().is_empty() {
        p(
            "interface".into(),
            "must name a CAN interface (can0, vcan0)".into(),
        );
    }
    if cfg.marsh.is_empty() && cfg.helical.is_empty() {
        p(
            "marsh".into(),
            "no station: add a [[marsh]] or [[helical]] table".into(),
        );
    }
    let mut slots: Vec<(u8, String)> = Vec::new();
    let mut names: Vec<(String, String)> = Vec::new();
    let mut seen = |slot: u8, name: &str, at: String, p: &mut dyn FnMut(String, String)| {
        if let Some((_, other)) = slots.iter().find(|(s, _)| *s == slot) {
            p(
                format!("{at}.slot"),
                format!(
                    "slot {slot} (node ids {}–{}) is already used by {other}",
                    32 * u32::from(slot),
                    32 * u32::from(slot) + 31
                ),
            );
        } else {
            slots.push((slot, at.clone()));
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
        for e in m.problems() {
            p(format!("{at}.{}", e.field), e.reason);
        }
        seen(m.slot, &m.name, at, &mut p);
    }
    for (i, h) in cfg.helical.iter().enumerate() {
        let at = format!("helical[{i}]");
        for e in h.problems() {
            match e {
                rheo_core::helical::HelicalError::Config { field, reason } => {
                    p(format!("{at}.{field}"), reason)
                }
                other => p(at.clone(), other.to_string()),
            }
        }
        seen(h.slot, &h.name, at, &mut p);
    }
    if cfg.http.bind != "off" {
        match cfg.http.bind.parse::<std::net::SocketAddr>() {
            Err(_) => p(
                "http.bind".into(),
                format!("{:?} is not an address:port (or \"off\")", cfg.http.bind),
            ),
            Ok(a) if !a.ip().is_loopback() => tracing::warn!(bind = %a, "HTTP is not on loopback"),
            Ok(_) => {}
        }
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
        if let Some(why) = super::http::host_entry_problem(h) {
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
            if !super::wits::is_known(item) {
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
        let helical: Vec<&str> = cfg.helical.iter().map(|h| h.name.as_str()).collect();
        for (key, reason) in super::wits::station_problems(w, &marsh, &helical) {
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
fn data_dir_path_problem(dir: &Path) -> Option<String> {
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

/// Why the data directory `dir` cannot hold the store, looking at the file
/// system: it exists and is not a directory, or a file cannot be created in
/// it (a probe file, removed at once); or it does not exist and its nearest
/// existing ancestor is not a directory (the store creates the rest).
pub fn data_dir_problem(dir: &Path) -> Option<String> {
    if let Some(reason) = data_dir_path_problem(dir) {
        return Some(reason);
    }
    match std::fs::metadata(dir) {
        Ok(m) if !m.is_dir() => Some(format!("{} is not a directory", dir.display())),
        Ok(_) => {
            let probe = dir.join(format!(".rheod-check-{}", std::process::id()));
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&probe)
            {
                Ok(_) => {
                    let _ = std::fs::remove_file(&probe);
                    None
                }
                Err(e) => Some(format!(
                    "{} is not a writable directory: {e}",
                    dir.display()
                )),
            }
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let ancestor = dir.ancestors().skip(1).find(|a| a.exists())?;
            (!ancestor.is_dir()).then(|| {
                format!(
                    "{} cannot be created: {} is not a directory",
                    dir.display(),
                    ancestor.display()
                )
            })
        }
        Err(e) => Some(format!("{}: {e}", dir.display())),
    }
}

/// The problems of a config that only the file system shows: the data
/// directory ([`data_dir_problem`]) and the token file (it must be readable
/// and its first line a token of at least 16 characters, as the service
/// reads it: [`super::load_token`]).
pub fn environment_problems(cfg: &RunConfig) -> Vec<Problem> {
    let mut out = Vec::new();
    if let Some(reason) = data_dir_problem(&cfg.data_dir()) {
        out.push(Problem {
            key: "data_dir".into(),
            reason,
        });
    }
    if cfg.http.token_file.is_some() {
        if let Err(e) = super::load_token(&cfg.http) {
            out.push(Problem {
                key: "http.token_file".into(),
                reason: e.strip_prefix("http.token_file ").unwrap_or(&e).to_string(),
            });
        }
    }
    out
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
        let marsh = toml::Table::try_from(rheo_core::config::StationConfig::default()).unwrap();
        let helical = toml::Table::try_from(rheo_core::helical::HelicalConfig::default()).unwrap();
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
        set.handle_command(now, rheo_core::station::OperatorCommand::Start);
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
