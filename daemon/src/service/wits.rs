//! WITS level 0 to the rig's data system (DEVICES.md §5): each measurement
//! as one block — `&&`, one `IIIIvalue` line per item (4-digit record+item
//! code), `!!` — every line ending CR LF, written to a serial port.
//!
//! Items: Record 1 `0131`/`0132` (mud density out/in: the station's density
//! goes in both; the config chooses which are sent), Record 20 (mud report)
//! `2015` density, `2016` funnel viscosity, `2018` PV, `2019` YP and
//! `2050`–`2055` the viscometer readings at 3, 6, 100, 200, 300, 600 rpm.
//! WITS has no item for τy, n or K (Record 20's others are gels, filtrate,
//! retort, chemistry and the spares 2061–2065), so none is sent; the
//! low-shear yield point follows from 2050 and 2051.
//! This module owns the block format and the port; the values come from
//! [`MudReport`].

use super::units::MudReport;
use super::WitsConfig;
use serde::{Deserialize, Serialize};
use std::time::Duration;
use tokio::io::AsyncWriteExt;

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

/// Every item this writer knows, with what it carries.
pub const ITEMS: [(&str, &str); 12] = [
    ("0131", "mud density out"),
    ("0132", "mud density in"),
    ("2015", "mud density"),
    ("2016", "funnel viscosity, s/qt"),
    ("2018", "plastic viscosity"),
    ("2019", "yield point"),
    ("2050", "viscometer 3 rpm"),
    ("2051", "viscometer 6 rpm"),
    ("2052", "viscometer 100 rpm"),
    ("2053", "viscometer 200 rpm"),
    ("2054", "viscometer 300 rpm"),
    ("2055", "viscometer 600 rpm"),
];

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
        "2016" => r.marsh_funnel_s_qt,
        "2018" => r.plastic_viscosity_cp,
        "2019" => match units {
            Units::Oilfield => r.yield_point_lbf_100ft2,
            Units::Si => r
                .yield_point_lbf_100ft2
                .map(|y| y * super::units::PA_PER_LBF_100FT2),
        },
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

/// One WITS0 block with the `items` that `r` has; `None` if it has none.
pub fn block(r: &MudReport, items: &[String], units: Units) -> Option<String> {
    let mut out = String::from("&&\r\n");
    let mut any = false;
    for code in items {
        if let Some(v) = value(r, code, units) {
            out.push_str(&format!("{code}{v:.2}\r\n"));
            any = true;
        }
    }
    out.push_str("!!\r\n");
    any.then_some(out)
}

/// How many blocks may wait for a slow or absent port; older ones are
/// dropped (and counted) beyond this — the store has every measurement.
pub const QUEUE: usize = 64;

/// Start the writer task on the current runtime: blocks sent on the returned
/// channel go out on `cfg.port` at `cfg.baud`, 8N1. A port that cannot be
/// opened or fails is logged and retried every 5 s; the station never waits
/// for it.
pub fn spawn_writer(cfg: &WitsConfig) -> tokio::sync::mpsc::Sender<String> {
    let (tx, mut rx) = tokio::sync::mpsc::channel::<String>(QUEUE);
    let (port, baud) = (cfg.port.clone(), cfg.baud);
    tokio::spawn(async move {
        let mut stream: Option<tokio_serial::SerialStream> = None;
        while let Some(block) = rx.recv().await {
            if stream.is_none() {
                match tokio_serial::SerialStream::open(&tokio_serial::new(&port, baud)) {
                    Ok(s) => {
                        tracing::info!(port = %port, baud, "WITS0 port open");
                        stream = Some(s);
                    }
                    Err(e) => {
                        tracing::error!(port = %port, error = %e, "WITS0 port; block not sent");
                        tokio::time::sleep(Duration::from_secs(5)).await;
                        continue;
                    }
                }
            }
            if let Some(s) = &mut stream {
                let r = async {
                    s.write_all(block.as_bytes()).await?;
                    s.flush().await
                };
                if let Err(e) = tokio::time::timeout(Duration::from_secs(10), r)
                    .await
                    .unwrap_or_else(|_| Err(std::io::Error::other("write timed out")))
                {
                    tracing::error!(port = %port, error = %e, "WITS0 write; port reopened on the next block");
                    stream = None;
                }
            }
        }
    });
    tx
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_block_is_framed_and_in_the_asked_units() {
        let r = MudReport {
            density_ppg: Some(10.0),
            density_kg_m3: Some(1198.26),
            plastic_viscosity_cp: Some(12.0),
            yield_point_lbf_100ft2: Some(10.0),
            ..MudReport::default()
        };
        let items = vec![
            "2015".to_string(),
            "2018".into(),
            "2019".into(),
            "2055".into(),
        ];
        let b = block(&r, &items, Units::Oilfield).unwrap();
        assert_eq!(b, "&&\r\n201510.00\r\n201812.00\r\n201910.00\r\n!!\r\n");
        let b = block(&r, &items, Units::Si).unwrap();
        assert!(
            b.contains("20151198.26\r\n") && b.contains("20194.79\r\n"),
            "{b}"
        );
        assert_eq!(block(&MudReport::default(), &items, Units::Oilfield), None);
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
        let b = block(&r, &default_items(), Units::Oilfield).unwrap();
        assert!(!b.contains("2055"), "{b}");
        for line in b.split_terminator("\r\n") {
            assert!(line.len() <= MAX_LINE, "{line}");
        }
        assert!(b.contains("2050"), "the small readings still go: {b}");
    }
}
