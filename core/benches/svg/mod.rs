//! SVG pieces the benches' charts share: the page with its title, and a
//! panel's title with its horizontal grid of decades. Owns drawing only; the
//! charts choose their data, scales and marks.

// Each bench compiles this module on its own and uses part of it.
#![allow(dead_code)]

use std::fmt::Write as _;

/// The decades `[floor(log10 lo), ceil(log10 hi)]`, at least one apart.
pub fn decades(lo: f64, hi: f64) -> (f64, f64) {
    let e0 = lo.log10().floor();
    (e0, hi.log10().ceil().max(e0 + 1.0))
}

/// The `<svg>` element opened on a white page of `w × h` in `font_px`
/// text, with a title two text heights down.
pub fn page(s: &mut String, w: f64, h: f64, font_px: f64, title: &str) {
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="{font_px}">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{}" y="{}" font-size="15" text-anchor="middle">{title}</text>"#,
        w / 2.0,
        2.0 * font_px
    );
}

/// A panel at `(ox, oy)`, `pw` wide with margin `m`: its title, and a grid
/// line labelled `1e{k}` at every decade `k` of `e0..=e1`, placed by `y`.
#[allow(clippy::too_many_arguments)]
pub fn log_panel(
    s: &mut String,
    panel: &str,
    ox: f64,
    oy: f64,
    pw: f64,
    m: f64,
    (e0, e1): (f64, f64),
    y: impl Fn(f64) -> f64,
) {
    let _ = writeln!(
        s,
        r#"<text x="{}" y="{}" font-size="12" text-anchor="middle">{panel}</text>"#,
        ox + pw / 2.0,
        oy + 16.0
    );
    for k in (e0 as i32)..=(e1 as i32) {
        let py = y(10f64.powi(k));
        let _ = writeln!(
            s,
            r##"<line x1="{}" y1="{py}" x2="{}" y2="{py}" stroke="#ddd"/><text x="{}" y="{}" text-anchor="end">1e{k}</text>"##,
            ox + m,
            ox + pw - 0.5 * m,
            ox + m - 4.0,
            py + 4.0
        );
    }
}
