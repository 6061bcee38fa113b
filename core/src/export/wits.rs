//! WITS level 0 to the rig's data system (DEVICES.md §5): each measurement
//! as one block — `&&`, one `IIIIvalue` line per item (4-digit record+item
//! code), `!!` — every line ending CR LF, written to a serial port.
//!
//! Items: Record 1 `0131`/`0132` (mud density out/in), `0133`/`0134` (mud
//! temperature out/in: the sample's temperature at the tube inlet, TT26 or
//! HTT10, °F in oilfield units and °C in SI), Record 20 (mud
//! report) `2012` sample location, `2015` density, `2016` funnel viscosity,
//! `2018` PV, `2019` YP, `2020` and `2021` the gels at 10 s and 10 min (a
//! Marsh station's, from its tube: module `station::gel`; only in the
//! block of a cycle that measured them), and `2050`–`2055` the viscometer
//! readings at 3, 6, 100, 200, 300, 600 rpm. `2022`, the 30-min gel, is
//! never sent: no station measures it. WITS has no item for τy, n or K
//! (Record 20's others are filtrate, retort, chemistry and the spares
//! 2061–2065), so none is sent; the low-shear yield point follows from 2050
//! and 2051.
//!
//! Only measured values go out ([`MudReport`] keeps a configured density
//! apart): a helical station, which measures no density, sends no 0131,
//! 0132, 2015 or 2016. A station's density goes in one Record 1 item, the
//! one its `[wits.stations.NAME] density_item` names (0131 by default, 0132,
//! or none), never in both; its temperature likewise in the one its
//! `temperature_item` names (by default the same side as its density item:
//! 0133 with 0131, 0134 with 0132; none for a helical station unless
//! configured). Every block starts with item 2012, Record 20's
//! sample location (8 characters), naming the station it comes from, so that
//! the blocks of several stations on one port can be told apart: the
//! station's `sample_location`, by default the first 8 characters of its
//! name. (Record 1 has no such item: its density items are told apart by
//! code, each station on the port having its own; `rheod check-config`
//! refuses two stations on one item or one location.)
//!
//! This module owns the block format, the `[wits]` table and its
//! per-station choices; the values come from [`MudReport`]. It is pure: the
//! serial port (rheod's `service::wits::spawn_writer`) is not here.

use super::units::MudReport;
use serde::{Deserialize, Serialize};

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
    /// [`ITEMS`] knows: 0131, 0132, 2015, 2016, 2018, 2019, 2020, 2021,
    /// 2050–2055).
    #[serde(default = "default_items")]
    pub items: Vec<String>,
    /// `oilfield` (ppg, cP, lbf/100 ft², s/qt; default) or `si`
    /// (kg/m³, mPa·s, Pa, s/qt).
    #[serde(default)]
    pub units: Units,
    /// Per-station choices by station name (`[wits.stations.marsh-1]`):
    /// the density item and the sample location ([`StationWits`]).
    #[serde(default)]
    pub stations: std::collections::BTreeMap<String, StationWits>,
}

fn default_baud() -> u32 {
    9600
}

/// Units of the WITS values.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Units {
    /// ppg, cP, lbf/100 ft², dial degrees, s/qt.
    #[default]
    Oilfield,
    /// kg/m³, mPa·s, Pa, dial degrees, s/qt.
    Si,
}

/// Every measurement item this writer knows, with what it carries (the
/// items `[wits] items` may list; [`LOCATION_ITEM`] always goes).
pub const ITEMS: [(&str, &str); 16] = [
    ("0131", "mud density out"),
    ("0132", "mud density in"),
    ("0133", "mud temperature out"),
    ("0134", "mud temperature in"),
    ("2015", "mud density"),
    ("2016", "funnel viscosity, s/qt"),
    ("2018", "plastic viscosity"),
    ("2019", "yield point"),
    ("2020", "gel strength, 10 s"),
    ("2021", "gel strength, 10 min"),
    ("2050", "viscometer 3 rpm"),
    ("2051", "viscometer 6 rpm"),
    ("2052", "viscometer 100 rpm"),
    ("2053", "viscometer 200 rpm"),
    ("2054", "viscometer 300 rpm"),
    ("2055", "viscometer 600 rpm"),
];

/// Record 20's sample-location item: the station a block comes from. Sent
/// first in every block; not one of [`ITEMS`] (it is no measurement).
pub const LOCATION_ITEM: &str = "2012";

/// Characters of a sample location (WITS: an 8-character field).
pub const LOCATION_CHARS: usize = 8;

/// Which Record 1 item carries a station's measured density.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum DensityItem {
    /// `0131`, mud density out (the return, the flow line).
    #[default]
    #[serde(rename = "0131")]
    Out,
    /// `0132`, mud density in (the suction, the pumps).
    #[serde(rename = "0132")]
    In,
    /// No Record 1 item (Record 20's 2015 still carries it).
    #[serde(rename = "none")]
    None,
}

impl DensityItem {
    /// The item code, if any.
    pub fn code(self) -> Option<&'static str> {
        match self {
            DensityItem::Out => Some("0131"),
            DensityItem::In => Some("0132"),
            DensityItem::None => None,
        }
    }
}

/// Which Record 1 item carries a station's sample temperature.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum TemperatureItem {
    /// `0133`, mud temperature out (the flow line).
    #[serde(rename = "0133")]
    Out,
    /// `0134`, mud temperature in (the suction).
    #[serde(rename = "0134")]
    In,
    /// No temperature item.
    #[serde(rename = "none")]
    None,
}

impl TemperatureItem {
    /// The item code, if any.
    pub fn code(self) -> Option<&'static str> {
        match self {
            TemperatureItem::Out => Some("0133"),
            TemperatureItem::In => Some("0134"),
            TemperatureItem::None => None,
        }
    }

    /// The item on the same side of the rig as a density item.
    pub fn beside(density: DensityItem) -> Self {
        match density {
            DensityItem::Out => TemperatureItem::Out,
            DensityItem::In => TemperatureItem::In,
            DensityItem::None => TemperatureItem::None,
        }
    }
}

/// `[wits.stations.NAME]`: one station's part of the feed.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StationWits {
    /// The Record 1 item for the station's measured density: `"0131"`
    /// (mud density out; the default for a Marsh station), `"0132"` (in)
    /// or `"none"`. A helical station measures no density and takes none.
    #[serde(default)]
    pub density_item: Option<DensityItem>,
    /// Item 2012, the sample location its blocks carry: 1 to 8 printable
    /// ASCII characters (default: the first 8 of the station's name).
    #[serde(default)]
    pub sample_location: Option<String>,
    /// The Record 1 item for the station's sample temperature: `"0133"`
    /// (out), `"0134"` (in) or `"none"`. Default: beside its density item
    /// (0131 → 0133, 0132 → 0134); none for a helical station.
    #[serde(default)]
    pub temperature_item: Option<TemperatureItem>,
}

/// The sample location `station`'s blocks carry under `cfg`: its
/// `sample_location`, else the first [`LOCATION_CHARS`] characters of its
/// name, anything but printable ASCII as `_` (a name cannot break a block).
pub fn sample_location(station: &str, cfg: &WitsConfig) -> String {
    match cfg
        .stations
        .get(station)
        .and_then(|s| s.sample_location.as_deref())
    {
        Some(l) => l.to_string(),
        None => station
            .chars()
            .map(|c| {
                if c == ' ' || c.is_ascii_graphic() {
                    c
                } else {
                    '_'
                }
            })
            .take(LOCATION_CHARS)
            .collect(),
    }
}

/// The density item of `station` under `cfg` (default [`DensityItem::Out`]).
pub fn density_item(station: &str, cfg: &WitsConfig) -> DensityItem {
    cfg.stations
        .get(station)
        .and_then(|s| s.density_item)
        .unwrap_or_default()
}

/// The temperature item of `station` under `cfg`: its `temperature_item`,
/// else beside its density item for a Marsh station, else none.
pub fn temperature_item(station: &str, helical: bool, cfg: &WitsConfig) -> TemperatureItem {
    match cfg.stations.get(station).and_then(|s| s.temperature_item) {
        Some(t) => t,
        None if helical => TemperatureItem::None,
        None => TemperatureItem::beside(density_item(station, cfg)),
    }
}

/// What is wrong with `cfg`'s per-station choices for these stations, as
/// `(key path, reason)`: a table for no station, a sample location that is
/// not 1 to 8 printable ASCII characters, two stations with one location or
/// one density item, a density item for a station that measures none
/// (`no_density`: the helical and concentric stations).
pub fn station_problems(
    cfg: &WitsConfig,
    marsh: &[&str],
    no_density: &[&str],
) -> Vec<(String, String)> {
    let helical = no_density;
    let mut out = Vec::new();
    let at = |name: &str, key: &str| format!("wits.stations.{name}.{key}");
    for (name, s) in &cfg.stations {
        if !marsh.contains(&name.as_str()) && !helical.contains(&name.as_str()) {
            out.push((
                format!("wits.stations.{name}"),
                format!("no station is named {name:?}"),
            ));
        }
        if let Some(l) = &s.sample_location {
            let printable = l.bytes().all(|b| (0x20..0x7f).contains(&b));
            if !printable || l.trim().is_empty() || l.len() > LOCATION_CHARS {
                out.push((
                    at(name, "sample_location"),
                    format!(
                        "{l:?}: 1 to {LOCATION_CHARS} printable ASCII characters (WITS item 2012)"
                    ),
                ));
            }
        }
        if helical.contains(&name.as_str())
            && s.density_item.is_some_and(|d| d != DensityItem::None)
        {
            out.push((
                at(name, "density_item"),
                "a helical or concentric station measures no density: leave density_item out"
                    .into(),
            ));
        }
    }
    let mut locations: Vec<(String, &str)> = Vec::new();
    let mut items: Vec<(&str, &str)> = Vec::new();
    for name in marsh.iter().chain(helical) {
        let l = sample_location(name, cfg);
        match locations.iter().find(|(o, _)| *o == l) {
            Some((_, other)) => out.push((
                at(name, "sample_location"),
                format!("{l:?} is {other}'s too (the default is the name's first {LOCATION_CHARS} characters): give each station its own"),
            )),
            None => locations.push((l, name)),
        }
    }
    for name in marsh {
        let Some(code) = density_item(name, cfg).code() else {
            continue;
        };
        match items.iter().find(|(c, _)| *c == code) {
            Some((_, other)) => out.push((
                at(name, "density_item"),
                format!("{code} already carries {other}'s density (0131 is the default): choose \"0132\" or \"none\" for one of them"),
            )),
            None => items.push((code, name)),
        }
    }
    let mut temperature_items: Vec<(&str, &str)> = Vec::new();
    for (name, is_helical) in marsh
        .iter()
        .map(|n| (n, false))
        .chain(helical.iter().map(|n| (n, true)))
    {
        let Some(code) = temperature_item(name, is_helical, cfg).code() else {
            continue;
        };
        // Two defaults on one item follow two densities on one item,
        // reported above; a clash only a set key makes is reported at it.
        let set = |n: &str| {
            cfg.stations
                .get(n)
                .is_some_and(|s| s.temperature_item.is_some())
        };
        match temperature_items.iter().find(|(c, _)| *c == code) {
            Some((_, other)) if !set(name) && !set(other) => {}
            Some((_, other)) => {
                let (here, there) = if set(name) {
                    (*name, *other)
                } else {
                    (*other, *name)
                };
                out.push((
                    at(here, "temperature_item"),
                    format!("{code} carries {there}'s temperature too (by default beside its density item): choose another or \"none\" for one of them"),
                ))
            }
            None => temperature_items.push((code, name)),
        }
    }
    out
}

/// The default item list: all of [`ITEMS`].
pub fn default_items() -> Vec<String> {
    ITEMS.iter().map(|(c, _)| (*c).to_string()).collect()
}

/// Whether `code` is an item this writer can fill.
pub fn is_known(code: &str) -> bool {
    ITEMS.iter().any(|(c, _)| *c == code)
}

/// The longest item line a block holds, CR LF not counted: a 4-digit code
/// and a value of at most 7 integer digits, a sign and 2 decimals. Receivers
/// read fixed-size fields; a value that does not fit is not sent.
pub const MAX_LINE: usize = 4 + 1 + 7 + 3;

/// The value of `code` from `r` in `units`, if the record has it.
pub fn value(r: &MudReport, code: &str, units: Units) -> Option<f64> {
    let density = match units {
        Units::Oilfield => r.density_ppg,
        Units::Si => r.density_kg_m3,
    };
    let theta = |i: usize| r.fann_theta[i];
    match code {
        "0131" | "0132" | "2015" => density,
        "0133" | "0134" => match units {
            Units::Oilfield => r.temperature_c.map(|t| t * 1.8 + 32.0),
            Units::Si => r.temperature_c,
        },
        "2016" => r.marsh_funnel_s_qt,
        "2018" => r.plastic_viscosity_cp,
        "2019" => match units {
            Units::Oilfield => r.yield_point_lbf_100ft2,
            Units::Si => r
                .yield_point_lbf_100ft2
                .map(|y| y * super::units::PA_PER_LBF_100FT2),
        },
        "2020" | "2021" => {
            let gel = if code == "2020" {
                r.gel_10s_lbf_100ft2
            } else {
                r.gel_10min_lbf_100ft2
            };
            match units {
                Units::Oilfield => gel,
                Units::Si => gel.map(|g| g * super::units::PA_PER_LBF_100FT2),
            }
        }
        "2050" => theta(0),
        "2051" => theta(1),
        "2052" => theta(2),
        "2053" => theta(3),
        "2054" => theta(4),
        "2055" => theta(5),
        _ => None,
    }
    // A value the fixed fields cannot hold (found by the fuzzer: a stored
    // n of 5.7 gave a 21-digit θ600) is not sent.
    .filter(|v| v.is_finite() && v.abs() < 1e7)
}

/// One WITS0 block of `r` with the `items` it has: item 2012 `location`
/// first, then the items in their order, the Record 1 density only in the
/// item `density` names. `None` if `r` has none of the items.
pub fn block(
    r: &MudReport,
    location: &str,
    density: DensityItem,
    temperature: TemperatureItem,
    items: &[String],
    units: Units,
) -> Option<String> {
    let mut out = format!("&&\r\n{LOCATION_ITEM}{location}\r\n");
    let mut any = false;
    for (i, code) in items.iter().enumerate() {
        // An item listed twice goes once: a block names each item once.
        if items[..i].contains(code) {
            continue;
        }
        let record_1 = code == "0131" || code == "0132";
        if record_1 && density.code() != Some(code.as_str()) {
            continue;
        }
        let temperature_item = code == "0133" || code == "0134";
        if temperature_item && temperature.code() != Some(code.as_str()) {
            continue;
        }
        if let Some(v) = value(r, code, units) {
            out.push_str(&format!("{code}{v:.2}\r\n"));
            any = true;
        }
    }
    out.push_str("!!\r\n");
    any.then_some(out)
}

/// The block of `station`'s measurement `r` under `cfg` (its location,
/// density and temperature items, the feed's items and units); `helical`
/// for a helical station.
pub fn station_block(
    station: &str,
    helical: bool,
    r: &MudReport,
    cfg: &WitsConfig,
) -> Option<String> {
    block(
        r,
        &sample_location(station, cfg),
        density_item(station, cfg),
        temperature_item(station, helical, cfg),
        &cfg.items,
        cfg.units,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A block as `(code, value)` lines, read back by the format alone
    /// (`&&`, `IIIIvalue` CR LF lines, `!!`), not by this writer's code.
    fn parse(block: &str) -> Vec<(String, String)> {
        let body = block
            .strip_prefix("&&\r\n")
            .and_then(|b| b.strip_suffix("!!\r\n"))
            .unwrap_or_else(|| panic!("not framed: {block:?}"));
        body.split_terminator("\r\n")
            .map(|l| {
                assert!(
                    l.len() > 4 && l.as_bytes()[..4].iter().all(u8::is_ascii_digit),
                    "{l:?}"
                );
                (l[..4].to_string(), l[4..].to_string())
            })
            .collect()
    }

    fn cfg(toml_stations: &str) -> WitsConfig {
        toml::from_str(&format!("port = \"/dev/null\"\n{toml_stations}")).unwrap()
    }

    fn marsh_report() -> MudReport {
        MudReport {
            density_ppg: Some(10.0),
            density_kg_m3: Some(1198.26),
            plastic_viscosity_cp: Some(12.0),
            marsh_funnel_s_qt: Some(40.0),
            ..MudReport::default()
        }
    }

    /// The tube's gels go out in 2020 (10 s) and 2021 (10 min), in
    /// lbf/100 ft² or Pa, only when the measurement has them; 2022 (the
    /// 30-min gel, which no station measures) never, even when asked for.
    #[test]
    fn the_gels_go_out_when_measured_and_never_a_30_minute_one() {
        let mut items = default_items();
        items.push("2022".into());
        assert!(!is_known("2022"));
        let r = MudReport {
            gel_10s_lbf_100ft2: Some(8.0),
            ..marsh_report()
        };
        let b = block(
            &r,
            "m",
            DensityItem::Out,
            TemperatureItem::Out,
            &items,
            Units::Oilfield,
        )
        .unwrap();
        let codes: Vec<String> = parse(&b).into_iter().map(|(c, _)| c).collect();
        assert!(b.contains("\r\n20208.00\r\n"), "{b}");
        assert!(!codes.contains(&"2021".to_string()) && !codes.contains(&"2022".to_string()));
        let r = MudReport {
            gel_10min_lbf_100ft2: Some(20.0),
            ..r
        };
        let b = block(
            &r,
            "m",
            DensityItem::Out,
            TemperatureItem::Out,
            &items,
            Units::Si,
        )
        .unwrap();
        assert!(
            b.contains("\r\n20203.83\r\n") && b.contains("\r\n20219.58\r\n"),
            "{b}"
        );
        assert!(!b.contains("\r\n2022"));
        let b = block(
            &marsh_report(),
            "m",
            DensityItem::Out,
            TemperatureItem::Out,
            &items,
            Units::Oilfield,
        )
        .unwrap();
        assert!(!b.contains("\r\n2020") && !b.contains("\r\n2021"), "{b}");
    }

    #[test]
    fn a_block_is_framed_and_in_the_asked_units() {
        let r = MudReport {
            yield_point_lbf_100ft2: Some(10.0),
            ..marsh_report()
        };
        let items = vec![
            "2015".to_string(),
            "2018".into(),
            "2019".into(),
            "2055".into(),
        ];
        let b = block(
            &r,
            "marsh-1",
            DensityItem::Out,
            TemperatureItem::Out,
            &items,
            Units::Oilfield,
        )
        .unwrap();
        assert_eq!(
            b,
            "&&\r\n2012marsh-1\r\n201510.00\r\n201812.00\r\n201910.00\r\n!!\r\n"
        );
        let b = block(
            &r,
            "m",
            DensityItem::Out,
            TemperatureItem::Out,
            &items,
            Units::Si,
        )
        .unwrap();
        assert!(
            b.contains("20151198.26\r\n") && b.contains("20194.79\r\n"),
            "{b}"
        );
        // A location alone is no block.
        assert_eq!(
            block(
                &MudReport::default(),
                "m",
                DensityItem::Out,
                TemperatureItem::Out,
                &items,
                Units::Oilfield
            ),
            None
        );
    }

    #[test]
    fn a_density_goes_in_one_record_1_item_only() {
        // Issue 14: by default one density filled both 0131 and 0132.
        let r = marsh_report();
        let codes = |d: DensityItem| -> Vec<String> {
            let b = block(
                &r,
                "m",
                d,
                TemperatureItem::beside(d),
                &default_items(),
                Units::Oilfield,
            )
            .unwrap();
            parse(&b).into_iter().map(|(c, _)| c).collect()
        };
        let out = codes(DensityItem::Out);
        assert!(
            out.contains(&"0131".into()) && !out.contains(&"0132".into()),
            "{out:?}"
        );
        let inn = codes(DensityItem::In);
        assert!(
            inn.contains(&"0132".into()) && !inn.contains(&"0131".into()),
            "{inn:?}"
        );
        let none = codes(DensityItem::None);
        assert!(
            !none.contains(&"0131".into()) && !none.contains(&"0132".into()),
            "{none:?}"
        );
        assert!(
            none.contains(&"2015".into()),
            "Record 20 still has it: {none:?}"
        );
        // An item listed twice goes once (the fuzzer's find: 0131 twice).
        let twice: Vec<String> = ["0131", "2016", "0131", "2016"].map(String::from).to_vec();
        let b = block(
            &r,
            "m",
            DensityItem::Out,
            TemperatureItem::Out,
            &twice,
            Units::Oilfield,
        )
        .unwrap();
        let got: Vec<String> = parse(&b).into_iter().map(|(c, _)| c).collect();
        assert_eq!(got.iter().filter(|c| *c == "0131").count(), 1, "{b:?}");
        assert_eq!(got.iter().filter(|c| *c == "2016").count(), 1, "{b:?}");
        // The default is 0131, per station.
        let c = cfg("[stations.marsh-2]\ndensity_item = \"0132\"\n");
        assert_eq!(density_item("marsh-1", &c), DensityItem::Out);
        assert_eq!(density_item("marsh-2", &c), DensityItem::In);
        let b = station_block("marsh-2", false, &r, &c).unwrap();
        let lines = parse(&b);
        assert_eq!(lines[0], ("2012".into(), "marsh-2".into()));
        assert_eq!(
            lines
                .iter()
                .filter(|(c, _)| c == "0131" || c == "0132")
                .count(),
            1
        );
        assert!(
            lines.contains(&("0132".into(), "10.00".into())),
            "{lines:?}"
        );
    }

    #[test]
    fn a_helical_station_sends_what_it_measured_and_no_density() {
        // Issue 14: its configured 1200 kg/m³ went out as 0131, 0132, 2015
        // and, through Pitt's rule, 2016.
        let v = serde_json::json!({
            "model": "power_law", "flow_behaviour_n": 0.6, "consistency_m_pa_sn": 0.3,
            "yield_stress_pa": 0.0, "apparent_viscosity_pa_s": 0.025,
        });
        let r = MudReport::from_stored("interval", &v, Some(1200.0)).unwrap();
        let c = cfg("");
        let lines = parse(&station_block("helical-1", true, &r, &c).unwrap());
        let codes: Vec<&str> = lines.iter().map(|(c, _)| c.as_str()).collect();
        assert_eq!(
            codes,
            ["2012", "2018", "2019", "2050", "2051", "2052", "2053", "2054", "2055"],
            "{lines:?}"
        );
        assert_eq!(lines[0].1, "helical-", "the name's first 8 characters");
    }

    #[test]
    fn each_station_names_itself_and_a_name_cannot_break_a_block() {
        let c = cfg("[stations.helical-1]\nsample_location = \"SUCTION\"\n");
        assert_eq!(sample_location("helical-1", &c), "SUCTION");
        assert_eq!(sample_location("marsh-1", &c), "marsh-1");
        assert_eq!(sample_location("a\r\n!!\r\nbcdefgh", &c), "a__!!__b");
        let b = station_block("a\r\n!!", false, &marsh_report(), &c).unwrap();
        assert_eq!(parse(&b)[0], ("2012".into(), "a__!!".into()));
    }

    #[test]
    fn the_per_station_choices_are_checked() {
        let marsh = ["marsh-1", "marsh-2"];
        let helical = ["helical-1", "helical-2"];
        let keys = |c: &WitsConfig| -> Vec<String> {
            station_problems(c, &marsh, &helical)
                .into_iter()
                .map(|(k, _)| k)
                .collect()
        };
        // Defaults: two Marsh stations on 0131, two helical ones on "helical-".
        assert_eq!(
            keys(&cfg("")),
            [
                "wits.stations.helical-2.sample_location",
                "wits.stations.marsh-2.density_item"
            ]
        );
        let good = cfg("[stations.marsh-2]\ndensity_item = \"0132\"\n\
             [stations.helical-2]\nsample_location = \"PIT 2\"\n");
        assert_eq!(keys(&good), Vec::<String>::new());
        let bad = cfg("[stations.marsh-2]\ndensity_item = \"none\"\n\
             [stations.helical-2]\nsample_location = \"PIT 2\"\n\
             [stations.helical-1]\ndensity_item = \"0132\"\nsample_location = \"TOO LONG 9\"\n\
             [stations.nobody]\n");
        assert_eq!(
            keys(&bad),
            [
                "wits.stations.helical-1.sample_location",
                "wits.stations.helical-1.density_item",
                "wits.stations.nobody",
            ]
        );
        assert!(toml::from_str::<WitsConfig>(
            "port = \"p\"\n[stations.m]\ndensity_item = \"0133\"\n"
        )
        .is_err());
    }

    #[test]
    fn check_config_names_the_station_keys() {
        let base = "interface = \"vcan0\"\n\
            [[marsh]]\nname = \"marsh-1\"\nslot = 0\n\
            [[marsh]]\nname = \"marsh-2\"\nslot = 1\n\
            [wits]\nport = \"/dev/ttyS0\"\n";
        let errs = crate::config::check::check(base).unwrap_err();
        assert_eq!(errs.len(), 1, "{errs:?}");
        assert_eq!(errs[0].key, "wits.stations.marsh-2.density_item");
        assert!(
            errs[0].reason.contains("0131 already carries marsh-1"),
            "{errs:?}"
        );
        let fixed = format!("{base}[wits.stations.marsh-2]\ndensity_item = \"0132\"\n");
        let cfg = crate::config::check::check(&fixed).unwrap();
        let w = cfg.wits.unwrap();
        assert_eq!(density_item("marsh-2", &w), DensityItem::In);
        let typo = format!("{base}[wits.stations.marsh-2]\ndensity = \"0132\"\n");
        let errs = crate::config::check::check(&typo).unwrap_err();
        assert_eq!(errs[0].key, "wits.stations.marsh-2.density", "{errs:?}");
    }

    #[test]
    fn a_value_too_big_for_the_field_is_not_sent() {
        // Found by the `wits_block` fuzz target: a stored n of 5.7 gave a
        // θ600 of 2·10²⁰ and a 24-character line.
        let r = MudReport::from_stored(
            "interval",
            &serde_json::json!({"consistency_m_pa_sn": 0.3, "flow_behaviour_n": 5.7}),
            None,
        )
        .unwrap();
        let b = block(
            &r,
            "helical-",
            DensityItem::Out,
            TemperatureItem::None,
            &default_items(),
            Units::Oilfield,
        )
        .unwrap();
        assert!(!b.contains("2055"), "{b}");
        for line in b.split_terminator("\r\n") {
            assert!(line.len() <= MAX_LINE, "{line}");
        }
        assert!(b.contains("2050"), "the small readings still go: {b}");
    }

    #[test]
    fn a_temperature_goes_beside_its_density_in_the_asked_units() {
        let r = MudReport {
            temperature_c: Some(50.0),
            ..marsh_report()
        };
        let codes = |d: DensityItem, t: TemperatureItem, u: Units| -> Vec<(String, String)> {
            parse(&block(&r, "m", d, t, &default_items(), u).unwrap())
        };
        let out = codes(DensityItem::Out, TemperatureItem::Out, Units::Oilfield);
        assert!(out.contains(&("0133".into(), "122.00".into())), "{out:?}");
        assert!(!out.iter().any(|(c, _)| c == "0134"), "{out:?}");
        let si = codes(DensityItem::In, TemperatureItem::In, Units::Si);
        assert!(si.contains(&("0134".into(), "50.00".into())), "{si:?}");
        assert!(!si.iter().any(|(c, _)| c == "0133"), "{si:?}");
        let none = codes(DensityItem::Out, TemperatureItem::None, Units::Si);
        assert!(!none.iter().any(|(c, _)| c == "0133" || c == "0134"));
        // No temperature measured: no item, whatever the choice.
        let b = block(
            &marsh_report(),
            "m",
            DensityItem::Out,
            TemperatureItem::Out,
            &default_items(),
            Units::Si,
        )
        .unwrap();
        assert!(!b.contains("\r\n0133"), "{b}");
        // Defaults: beside the density item; none for a helical station;
        // two stations on one temperature item are refused.
        let c = cfg("[stations.marsh-2]\ndensity_item = \"0132\"\n");
        assert_eq!(temperature_item("marsh-1", false, &c), TemperatureItem::Out);
        assert_eq!(temperature_item("marsh-2", false, &c), TemperatureItem::In);
        assert_eq!(
            temperature_item("helical-1", true, &c),
            TemperatureItem::None
        );
        assert!(station_problems(&c, &["marsh-1", "marsh-2"], &["helical-1"]).is_empty());
        let c = cfg("[stations.helical-1]\ntemperature_item = \"0133\"\n");
        let p = station_problems(&c, &["marsh-1"], &["helical-1"]);
        assert!(
            p.iter()
                .any(|(k, why)| k == "wits.stations.helical-1.temperature_item"
                    && why.contains("marsh-1")),
            "{p:?}"
        );
    }
}
