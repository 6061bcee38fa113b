//! What the WITS0 writer is given: a stored measurement (any JSON, as the
//! store holds it after a restart), a list of item codes, the units and the
//! station's density item. Building the block never panics, and a block is
//! always well formed: `&&`, the station's 2012 sample location, lines of a
//! 4-digit code and a number (at most one Record 1 density), `!!`, each
//! ending CR LF, no line longer than a WITS0 receiver takes.
#![no_main]

use libfuzzer_sys::fuzz_target;
use rheo_core::export::units::MudReport;
use rheo_core::export::wits::{self, Units};

fuzz_target!(|input: &[u8]| {
    if input.len() < 3 {
        return;
    }
    let units = if input[0] & 1 == 0 {
        Units::Oilfield
    } else {
        Units::Si
    };
    let kind = if input[0] & 2 == 0 {
        "cycle"
    } else {
        "interval"
    };
    let density = (input[0] & 4 == 4).then(|| f64::from(input[1]) * 10.0);
    // Items: each of the next bytes picks one, known or not.
    let n_items = usize::from(input[2] % 16);
    let items: Vec<String> = input[3..]
        .iter()
        .take(n_items)
        .map(|b| match wits::ITEMS.get(usize::from(*b) % (wits::ITEMS.len() + 2)) {
            Some((code, _)) => (*code).to_string(),
            None => format!("{:04}", b),
        })
        .collect();
    let rest = &input[(3 + n_items).min(input.len())..];
    let Ok(value) = serde_json::from_slice::<serde_json::Value>(rest) else {
        return;
    };
    let Some(report) = MudReport::from_stored(kind, &value, density) else {
        return;
    };
    let density_item = match (input[0] >> 3) & 3 {
        0 => wits::DensityItem::Out,
        1 => wits::DensityItem::In,
        _ => wits::DensityItem::None,
    };
    let temperature_item = wits::TemperatureItem::beside(density_item);
    let Some(block) = wits::block(
        &report,
        "marsh-1",
        density_item,
        temperature_item,
        &items,
        units,
    ) else {
        return;
    };
    assert!(
        block.starts_with("&&\r\n2012marsh-1\r\n") && block.ends_with("!!\r\n"),
        "{block:?}"
    );
    let body = &block["&&\r\n2012marsh-1\r\n".len()..block.len() - 4];
    let record_1 = body
        .split_terminator("\r\n")
        .filter(|l| l.starts_with("0131") || l.starts_with("0132"))
        .count();
    assert!(record_1 <= 1, "{block:?}");
    for line in body.split_terminator("\r\n") {
        assert!(line.len() <= wits::MAX_LINE, "{line:?} too long");
        let (code, number) = line.split_at(4);
        assert!(wits::is_known(code), "{line:?}");
        assert!(number.parse::<f64>().is_ok_and(f64::is_finite), "{line:?}");
        assert!(!number.contains(['\r', '\n']), "{line:?}");
    }
});
