//! The recommended configuration the README states (from the period-accuracy
//! sweep, `cargo bench -p rheo-core --bench sweep`) is what rheod uses when a
//! config is silent: every key in the README's block must equal the default.

use rheo_core::concentric::ConcentricConfig;
use rheo_core::helical::HelicalConfig;
use rheo_core::StationConfig;

const README: &str = include_str!("../../README.md");

/// The TOML block between the `recommended-defaults` markers.
fn recommended() -> toml::Table {
    let start = README
        .find("<!-- recommended-defaults -->")
        .expect("README has the recommended-defaults marker");
    let end = README[start..]
        .find("<!-- /recommended-defaults -->")
        .expect("README closes the recommended-defaults block")
        + start;
    let block = &README[start..end];
    let toml_text = block
        .split("```toml")
        .nth(1)
        .and_then(|b| b.split("```").next())
        .expect("a ```toml block inside the markers");
    toml_text.parse().expect("the README's block is TOML")
}

fn as_json(v: &toml::Value) -> serde_json::Value {
    match v {
        toml::Value::Float(f) => serde_json::json!(f),
        toml::Value::Integer(i) => serde_json::json!(*i as f64),
        toml::Value::Boolean(b) => serde_json::json!(b),
        toml::Value::String(s) => serde_json::json!(s),
        toml::Value::Array(a) => serde_json::Value::Array(a.iter().map(as_json).collect()),
        other => panic!("unexpected value in the README block: {other:?}"),
    }
}

/// Numbers compared as f64 (TOML writes 2 for 2.0; serde writes usize as 2).
fn same(a: &serde_json::Value, b: &serde_json::Value) -> bool {
    match (a, b) {
        (serde_json::Value::Array(x), serde_json::Value::Array(y)) => {
            x.len() == y.len() && x.iter().zip(y).all(|(p, q)| same(p, q))
        }
        (serde_json::Value::Number(p), serde_json::Value::Number(q)) => p.as_f64() == q.as_f64(),
        _ => a == b,
    }
}

fn check(section: &str, table: &toml::Table, default: serde_json::Value) -> usize {
    let mut n = 0;
    for (key, value) in table {
        let got = default.get(key).unwrap_or_else(|| {
            panic!("README [{section}] names {key}, which the config does not have")
        });
        assert!(
            same(&as_json(value), got),
            "README [{section}] says {key} = {value:?}, the default is {got}"
        );
        n += 1;
    }
    n
}

#[test]
fn the_readme_recommended_configuration_is_the_default() {
    let t = recommended();
    let marsh = t
        .get("marsh")
        .and_then(|v| v.as_table())
        .expect("a [marsh] table");
    let helical = t
        .get("helical")
        .and_then(|v| v.as_table())
        .expect("a [helical] table");
    let m = check(
        "marsh",
        marsh,
        serde_json::to_value(StationConfig::default()).unwrap(),
    );
    let h = check(
        "helical",
        helical,
        serde_json::to_value(HelicalConfig::default()).unwrap(),
    );
    let concentric = t
        .get("concentric")
        .and_then(|v| v.as_table())
        .expect("a [concentric] table");
    let c = check(
        "concentric",
        concentric,
        serde_json::to_value(ConcentricConfig::default()).unwrap(),
    );
    // The sweep's keys are all there: steps, step length, settling; openings
    // and point length; speeds, openings and point length.
    assert!(
        m >= 5 && h >= 3 && c >= 3,
        "{m} marsh keys, {h} helical keys, {c} concentric keys"
    );
}
