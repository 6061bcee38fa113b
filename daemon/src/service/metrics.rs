//! `GET /metrics`: the Prometheus text exposition (format 0.0.4) of the
//! service's [`Status`].
//!
//! The format wants each metric family as one group — `# HELP`, `# TYPE`,
//! then every sample of the family — and the samples here are gathered
//! station by station, so [`Exposition`] collects them per family first and
//! writes each family once, in the order the families were declared.
//!
//! Only measured values are exported as measurements:
//! `rheod_density_kg_per_m3` is a density a station measured (a Marsh
//! cycle's mass and level); a density set in a station's config (the
//! helical station's, for its Reynolds check) goes in
//! `rheod_configured_density_kg_per_m3`, a family of its own.
//!
//! This module owns the writer and the families; it reads [`Shared`].

use super::sink::{unix_now_s, Shared, Status, LATENESS_BUCKETS_S};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use std::fmt::Write as _;
use std::sync::atomic::Ordering;
use transport::TransportStats;

/// The content type of the exposition.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// A metric family's type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Only goes up (samples named `…_total`).
    Counter,
    /// Any value.
    Gauge,
    /// `_bucket{le=…}`, `_sum` and `_count` samples.
    Histogram,
    /// `_sum` and `_count` samples (no quantiles here).
    Summary,
}

impl Kind {
    fn as_str(self) -> &'static str {
        match self {
            Kind::Counter => "counter",
            Kind::Gauge => "gauge",
            Kind::Histogram => "histogram",
            Kind::Summary => "summary",
        }
    }

    /// The sample-name suffixes the format allows for this type.
    fn suffixes(self) -> &'static [&'static str] {
        match self {
            Kind::Counter | Kind::Gauge => &[""],
            Kind::Histogram => &["_bucket", "_sum", "_count"],
            Kind::Summary => &["", "_sum", "_count"],
        }
    }
}

/// A sample's value: counts exactly, measurements as floats (`NaN`,
/// `+Inf`, `-Inf` as the format spells them).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Number {
    /// A count.
    Int(u64),
    /// Anything else.
    Float(f64),
}

impl From<u64> for Number {
    fn from(v: u64) -> Self {
        Number::Int(v)
    }
}

impl From<usize> for Number {
    fn from(v: usize) -> Self {
        Number::Int(v as u64)
    }
}

impl From<bool> for Number {
    fn from(v: bool) -> Self {
        Number::Int(u64::from(v))
    }
}

impl From<f64> for Number {
    fn from(v: f64) -> Self {
        Number::Float(v)
    }
}

impl std::fmt::Display for Number {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Number::Int(v) => write!(f, "{v}"),
            Number::Float(v) if v.is_nan() => f.write_str("NaN"),
            Number::Float(v) if v.is_infinite() => {
                f.write_str(if v > 0.0 { "+Inf" } else { "-Inf" })
            }
            Number::Float(v) => write!(f, "{v}"),
        }
    }
}

/// A family declared in an [`Exposition`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FamilyId(usize);

#[derive(Debug)]
struct Family {
    name: &'static str,
    kind: Kind,
    help: &'static str,
    samples: String,
}

/// Families and their samples, written each as one group.
#[derive(Debug, Default)]
pub struct Exposition {
    families: Vec<Family>,
}

/// `v` as a label value: backslash, double quote and line feed escaped.
fn escape_label(v: &str) -> String {
    v.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

impl Exposition {
    /// An empty exposition.
    pub fn new() -> Self {
        Exposition::default()
    }

    /// Declare the family `name` (written in declaration order, with its
    /// HELP and TYPE even when it has no sample). A name declared again is
    /// the same family.
    pub fn family(&mut self, name: &'static str, kind: Kind, help: &'static str) -> FamilyId {
        if let Some(i) = self.families.iter().position(|f| f.name == name) {
            debug_assert_eq!(self.families[i].kind, kind, "{name} declared twice");
            return FamilyId(i);
        }
        self.families.push(Family {
            name,
            kind,
            help,
            samples: String::new(),
        });
        FamilyId(self.families.len() - 1)
    }

    /// A sample of `family`: its name plus `suffix` (`""`, or `_bucket`,
    /// `_sum`, `_count` as its type allows), its labels and value.
    pub fn sample(
        &mut self,
        family: FamilyId,
        suffix: &str,
        labels: &[(&str, &str)],
        value: impl Into<Number>,
    ) {
        let Some(f) = self.families.get_mut(family.0) else {
            return; // an id of another exposition: nothing to add it to
        };
        debug_assert!(f.kind.suffixes().contains(&suffix), "{}{suffix}", f.name);
        let o = &mut f.samples;
        o.push_str(f.name);
        o.push_str(suffix);
        if !labels.is_empty() {
            o.push('{');
            for (i, (k, v)) in labels.iter().enumerate() {
                if i > 0 {
                    o.push(',');
                }
                let _ = write!(o, "{k}=\"{}\"", escape_label(v));
            }
            o.push('}');
        }
        let _ = writeln!(o, " {}", value.into());
    }

    /// The text: each family's HELP, TYPE and samples together.
    pub fn render(&self) -> String {
        let mut o = String::new();
        for f in &self.families {
            let help = f.help.replace('\\', "\\\\").replace('\n', "\\n");
            let _ = writeln!(o, "# HELP {} {help}", f.name);
            let _ = writeln!(o, "# TYPE {} {}", f.name, f.kind.as_str());
            o.push_str(&f.samples);
        }
        o
    }
}

/// The exposition of `st` at `now` (`ready`: the bus and the store open).
pub fn metrics_text(st: &Status, ready: bool, now: f64) -> String {
    use Kind::{Counter, Gauge, Histogram, Summary};
    let mut e = Exposition::new();
    let f = e.family(
        "rheod_ready",
        Gauge,
        "1 when the bus and the store are open and the store writes.",
    );
    e.sample(f, "", &[], ready && st.store_fault.is_none());
    let f = e.family(
        "rheod_uptime_seconds",
        Gauge,
        "Seconds since the service started.",
    );
    e.sample(f, "", &[], (now - st.started_unix_s).max(0.0));

    let phase = e.family(
        "rheod_station_phase",
        Gauge,
        "1 for the phase each station is in.",
    );
    let phase_s = e.family(
        "rheod_station_phase_seconds",
        Gauge,
        "Seconds each station has been in its phase.",
    );
    let measurements = e.family(
        "rheod_measurements_total",
        Counter,
        "Cycles (Marsh) and intervals (helical) measured since start.",
    );
    let faults = e.family(
        "rheod_faults_total",
        Counter,
        "Faults (safe-state trips) since start, by cause.",
    );
    let faulted = e.family(
        "rheod_station_faulted",
        Gauge,
        "1 while a station holds a latched fault.",
    );
    let lateness = e.family(
        "rheod_timer_lateness_seconds",
        Histogram,
        "How late the loop ran the stations' timers after their deadlines.",
    );
    let lateness_max = e.family(
        "rheod_timer_lateness_max_seconds",
        Gauge,
        "The latest any station timer ran since start.",
    );
    let compute = e.family(
        "rheod_compute_seconds",
        Summary,
        "Time of the station-core call that produced each measurement (fit included).",
    );
    let reading = e.family(
        "rheod_reading",
        Gauge,
        "Last reading of each instrument, in the unit of its unit label.",
    );
    let reading_age = e.family(
        "rheod_reading_age_seconds",
        Gauge,
        "Age of each instrument's last reading.",
    );
    let density = e.family(
        "rheod_density_kg_per_m3",
        Gauge,
        "Measured density of each station's last measurement (Marsh: mass and level); none from a station that measures none.",
    );
    let configured_density = e.family(
        "rheod_configured_density_kg_per_m3",
        Gauge,
        "Density set in a station's config, not measured (helical: for its Reynolds check).",
    );
    let viscosity = e.family(
        "rheod_apparent_viscosity_pascal_seconds",
        Gauge,
        "Apparent viscosity of each station's last measurement.",
    );
    let gel = e.family(
        "rheod_gel_strength_pascals",
        Gauge,
        "Gel strength from the tube in each Marsh station's last measurement, by rest (10s, 10min); none when that measurement took none.",
    );
    for s in &st.stations {
        let name = s.name.as_str();
        let station = [("station", name)];
        e.sample(
            phase,
            "",
            &[("station", name), ("phase", s.phase.as_str())],
            1u64,
        );
        e.sample(phase_s, "", &station, (now - s.phase_since_unix_s).max(0.0));
        e.sample(
            measurements,
            "",
            &[("station", name), ("kind", s.kind)],
            s.measurements,
        );
        for (cause, n) in &s.faults {
            e.sample(
                faults,
                "",
                &[("station", name), ("cause", cause.as_str())],
                *n,
            );
        }
        e.sample(faulted, "", &station, s.active_fault.is_some());
        e.sample(compute, "_sum", &station, s.compute_s.0);
        e.sample(compute, "_count", &station, s.compute_s.1);
        for (tag, r) in &s.readings {
            let component = [("station", name), ("component", *tag)];
            e.sample(
                reading,
                "",
                &[("station", name), ("component", tag), ("unit", r.unit)],
                r.value,
            );
            e.sample(reading_age, "", &component, (now - r.unix_s).max(0.0));
        }
        if let Some(r) = &s.last_mud_report {
            if let Some(d) = r.density_kg_m3 {
                e.sample(density, "", &station, d);
            }
            if let Some(d) = r.configured_density_kg_m3 {
                e.sample(configured_density, "", &station, d);
            }
            if let Some(mu) = r.apparent_viscosity_cp {
                e.sample(viscosity, "", &station, mu / 1e3);
            }
            for (rest, g) in [
                ("10s", r.gel_10s_lbf_100ft2),
                ("10min", r.gel_10min_lbf_100ft2),
            ] {
                if let Some(g) = g {
                    let pa = g * super::units::PA_PER_LBF_100FT2;
                    e.sample(gel, "", &[("station", name), ("rest", rest)], pa);
                }
            }
        }
    }
    let l = &st.timer_lateness;
    let mut cumulative = 0;
    for (b, n) in LATENESS_BUCKETS_S.iter().zip(l.buckets) {
        cumulative += n;
        e.sample(lateness, "_bucket", &[("le", &b.to_string())], cumulative);
    }
    e.sample(lateness, "_bucket", &[("le", "+Inf")], l.count);
    e.sample(lateness, "_sum", &[], l.sum_s);
    e.sample(lateness, "_count", &[], l.count);
    e.sample(lateness_max, "", &[], l.max_s);

    let f = e.family(
        "rheod_bus_state_changes_total",
        Counter,
        "CAN bus state changes seen, by new state.",
    );
    for (state, n) in &st.bus_events {
        e.sample(f, "", &[("state", state)], *n);
    }
    // The CAN counters per interface (label `interface`); a status that
    // lists no bus (none opened yet) gives the totals unlabelled.
    type CanCounter = (&'static str, &'static str, fn(&TransportStats) -> u64);
    let can: [CanCounter; 6] = [
        ("rheod_can_rx_frames_total", "CAN frames received.", |b| {
            b.rx_frames
        }),
        ("rheod_can_tx_frames_total", "CAN frames sent.", |b| {
            b.tx_frames
        }),
        (
            "rheod_can_tx_retried_total",
            "Sends retried on a full transmit queue.",
            |b| b.tx_retried,
        ),
        (
            "rheod_can_tx_failed_total",
            "Frames not sent after the retries.",
            |b| b.tx_failed,
        ),
        (
            "rheod_can_error_frames_total",
            "CAN error frames received.",
            |b| b.error_frames,
        ),
        (
            "rheod_can_bus_losses_total",
            "Times the bus went away (down, bus-off).",
            |b| b.losses,
        ),
    ];
    for (name, help, value) in can {
        let f = e.family(name, Counter, help);
        if st.buses.is_empty() {
            e.sample(f, "", &[], value(&st.bus));
        }
        for bus in &st.buses {
            e.sample(f, "", &[("interface", &bus.interface)], value(&bus.stats));
        }
    }
    for (name, help, v) in [
        (
            "rheod_store_entries_total",
            "Reports committed to the store since start.",
            st.store_entries,
        ),
        (
            "rheod_store_dropped_total",
            "Reports dropped from a full wait queue.",
            st.store_dropped,
        ),
        (
            "rheod_wits_blocks_total",
            "WITS0 blocks queued for the port.",
            st.wits_blocks.0,
        ),
        (
            "rheod_wits_dropped_total",
            "WITS0 blocks dropped for a full queue.",
            st.wits_blocks.1,
        ),
    ] {
        let f = e.family(name, Counter, help);
        e.sample(f, "", &[], v);
    }
    let f = e.family(
        "rheod_store_pending",
        Gauge,
        "Reports waiting for the store to write.",
    );
    e.sample(f, "", &[], st.store_pending);
    let f = e.family(
        "rheod_store_fault",
        Gauge,
        "1 while the store cannot write (disk full, I/O error).",
    );
    e.sample(f, "", &[], st.store_fault.is_some());
    if let Some(fl) = &st.fleet {
        let f = e.family(
            "rheod_mqtt_connected",
            Gauge,
            "1 while the fleet publisher has a Sparkplug session with the broker.",
        );
        e.sample(f, "", &[], fl.state == "connected");
        let f = e.family(
            "rheod_mqtt_backlog",
            Gauge,
            "Stored entries the broker has not acknowledged yet.",
        );
        e.sample(f, "", &[], u64::try_from(fl.backlog).unwrap_or(0));
        for (name, help, v) in [
            (
                "rheod_mqtt_published_total",
                "MQTT messages handed to the broker since start (births included).",
                fl.published_total,
            ),
            (
                "rheod_mqtt_acknowledged_total",
                "Entries the broker acknowledged since start (QoS 1).",
                fl.acknowledged_total,
            ),
            (
                "rheod_mqtt_connections_total",
                "Sparkplug sessions the broker accepted since start.",
                fl.connections_total,
            ),
        ] {
            let f = e.family(name, Counter, help);
            e.sample(f, "", &[], v);
        }
    }
    e.render()
}

/// The `/metrics` response for the service's state now.
pub fn response(shared: &Shared) -> Response {
    let ready = shared.ready.load(Ordering::SeqCst);
    let text = metrics_text(&shared.status(), ready, unix_now_s());
    (StatusCode::OK, [(header::CONTENT_TYPE, CONTENT_TYPE)], text).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::sink::{ReadingStatus, StationStatus};
    use crate::service::units::MudReport;

    /// Each family as one group: `# HELP`, `# TYPE`, then its samples, no
    /// family twice, every sample named by its family. The family names in
    /// order, or what is wrong.
    fn groups(text: &str) -> Result<Vec<String>, String> {
        let mut done: Vec<String> = Vec::new();
        let mut current: Option<(String, bool)> = None; // name, TYPE seen
        for line in text.lines() {
            if let Some(rest) = line.strip_prefix("# HELP ") {
                let name = rest.split(' ').next().unwrap_or("").to_string();
                if done.contains(&name) {
                    return Err(format!("{name}: a second group"));
                }
                done.push(name.clone());
                current = Some((name, false));
            } else if let Some(rest) = line.strip_prefix("# TYPE ") {
                let name = rest.split(' ').next().unwrap_or("");
                match &mut current {
                    Some((n, seen)) if n == name && !*seen => *seen = true,
                    _ => return Err(format!("TYPE of {name} not right after its HELP")),
                }
            } else {
                let name: String = line
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                    .collect();
                let Some((family, true)) = &current else {
                    return Err(format!("{line}: a sample before any HELP and TYPE"));
                };
                let ok = ["", "_bucket", "_sum", "_count"]
                    .iter()
                    .any(|s| name == format!("{family}{s}"));
                if !ok {
                    return Err(format!("{line}: not in the group of {family}"));
                }
            }
        }
        Ok(done)
    }

    fn station(name: &str, kind: &'static str, report: MudReport) -> StationStatus {
        let mut s = StationStatus::default();
        s.name = name.into();
        s.kind = kind;
        s.phase = rheo_core::record::PhaseName::Fill;
        s.measurements = 3;
        s.last_mud_report = Some(report);
        s.readings.insert(
            "PT8",
            ReadingStatus {
                value: 1e5,
                unit: "Pa",
                sensor_fault: false,
                unix_s: 10.0,
            },
        );
        s
    }

    fn status() -> Status {
        let marsh = |rho| MudReport {
            density_kg_m3: Some(rho),
            apparent_viscosity_cp: Some(20.0),
            ..MudReport::default()
        };
        let mut st = Status {
            stations: vec![
                station("marsh-1", "marsh", marsh(870.0)),
                station(
                    "helical-1",
                    "helical",
                    MudReport {
                        configured_density_kg_m3: Some(1200.0),
                        apparent_viscosity_cp: Some(30.0),
                        ..MudReport::default()
                    },
                ),
                station("marsh-2", "marsh", marsh(1010.0)),
            ],
            ..Status::default()
        };
        use rheo_core::record::InterlockKind;
        st.stations[0]
            .faults
            .insert(InterlockKind::TankOverpressure, 1);
        st.stations[2]
            .faults
            .insert(InterlockKind::OverfillLevel, 2);
        st.timer_lateness.add(std::time::Duration::from_millis(3));
        st
    }

    #[test]
    fn each_family_is_one_group_with_several_stations() {
        // Issue 14: the HELP/TYPE lines of the density and viscosity
        // families came back to back and their samples interleaved.
        let text = metrics_text(&status(), true, 20.0);
        let names = groups(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
        for f in [
            "rheod_density_kg_per_m3",
            "rheod_apparent_viscosity_pascal_seconds",
            "rheod_faults_total",
            "rheod_timer_lateness_seconds",
            "rheod_compute_seconds",
        ] {
            assert_eq!(names.iter().filter(|n| *n == f).count(), 1, "{f}\n{text}");
        }
        let visc: Vec<&str> = text
            .lines()
            .filter(|l| l.starts_with("rheod_apparent_viscosity_pascal_seconds{"))
            .collect();
        assert_eq!(visc.len(), 3, "{text}");
        assert!(text.contains("rheod_timer_lateness_seconds_bucket{le=\"+Inf\"} 1\n"));
    }

    /// Two buses: each CAN counter is one family with a sample per
    /// interface, so an alert can say which bus failed.
    #[test]
    fn the_can_counters_are_per_interface() {
        let mut st = status();
        for (interface, rx) in [("can0", 10), ("can1", 7)] {
            st.buses.push(super::super::sink::BusStatus {
                interface: interface.into(),
                state: transport::BusState::Up,
                stats: TransportStats {
                    rx_frames: rx,
                    ..TransportStats::default()
                },
            });
        }
        let text = metrics_text(&st, true, 20.0);
        let names = groups(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
        assert_eq!(
            names
                .iter()
                .filter(|n| *n == "rheod_can_rx_frames_total")
                .count(),
            1,
            "{text}"
        );
        assert!(
            text.contains("rheod_can_rx_frames_total{interface=\"can0\"} 10\n"),
            "{text}"
        );
        assert!(
            text.contains("rheod_can_rx_frames_total{interface=\"can1\"} 7\n"),
            "{text}"
        );
    }

    #[test]
    fn a_configured_density_is_not_a_measured_one() {
        // Issue 14: the helical station's configured 1200 kg/m³ went out as
        // rheod_density_kg_per_m3.
        let text = metrics_text(&status(), true, 20.0);
        let density: Vec<&str> = text
            .lines()
            .filter(|l| l.starts_with("rheod_density_kg_per_m3{"))
            .collect();
        assert_eq!(
            density,
            [
                "rheod_density_kg_per_m3{station=\"marsh-1\"} 870",
                "rheod_density_kg_per_m3{station=\"marsh-2\"} 1010"
            ]
        );
        assert!(text.contains("rheod_configured_density_kg_per_m3{station=\"helical-1\"} 1200\n"));
        assert!(!text.contains("rheod_configured_density_kg_per_m3{station=\"marsh"));
    }

    #[test]
    fn the_writer_groups_escapes_and_spells_special_values() {
        let mut e = Exposition::new();
        let a = e.family("a", Kind::Gauge, "A \\ help\nline.");
        let b = e.family("b_total", Kind::Counter, "B.");
        e.sample(a, "", &[("x", "1")], 1.5);
        e.sample(b, "", &[("x", "q\"\\\n")], 2u64);
        e.sample(a, "", &[("x", "2")], f64::NAN);
        e.sample(a, "", &[("x", "3")], f64::NEG_INFINITY);
        assert_eq!(e.family("a", Kind::Gauge, "again"), a);
        let _empty = e.family("c", Kind::Gauge, "C.");
        assert_eq!(
            e.render(),
            "# HELP a A \\\\ help\\nline.\n# TYPE a gauge\na{x=\"1\"} 1.5\na{x=\"2\"} NaN\na{x=\"3\"} -Inf\n\
             # HELP b_total B.\n# TYPE b_total counter\nb_total{x=\"q\\\"\\\\\\n\"} 2\n\
             # HELP c C.\n# TYPE c gauge\n"
        );
        // The checker itself refuses interleaving.
        assert!(
            groups("# HELP a x\n# TYPE a gauge\n# HELP b x\n# TYPE b gauge\na 1\nb 1\n").is_err()
        );
        assert!(
            groups("# HELP a x\n# TYPE a gauge\na 1\n# HELP b x\n# TYPE b gauge\nb 1\na 2\n")
                .is_err()
        );
    }
}
