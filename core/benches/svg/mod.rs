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

/// One panel of [`log_log_chart`]: its title and a line per series (the
/// series' index into the legend, its points), both axes logarithmic.
pub struct LogLogPanel<'a> {
    /// Above the panel.
    pub title: &'a str,
    /// `(legend index, [(x, y)])`; points that are not positive and finite
    /// are left out.
    pub lines: Vec<(usize, Vec<(f64, f64)>)>,
}

/// A row of log–log panels sharing an x axis with ticks at `x_ticks`,
/// a legend of `series` in three colours, and a grey note under it.
pub fn log_log_chart(
    title: &str,
    series: &[&str],
    note: &str,
    x_label: &str,
    x_ticks: &[f64],
    panels: &[LogLogPanel],
) -> String {
    let (pw, ph, m) = (330.0, 300.0, 58.0);
    let colours = ["#1b9e77", "#d95f02", "#7570b3", "#e7298a"];
    let (w, h) = (panels.len() as f64 * pw, ph + 80.0);
    let mut s = String::new();
    page(&mut s, w, h, 11.0, title);
    for (k, f) in series.iter().enumerate() {
        let lx = 20.0 + 300.0 * k as f64;
        let _ = writeln!(
            s,
            r#"<rect x="{lx}" y="36" width="12" height="4" fill="{}"/><text x="{}" y="42">{f}</text>"#,
            colours[k % colours.len()],
            lx + 16.0
        );
    }
    let _ = writeln!(s, r##"<text x="20" y="60" fill="#555">{note}</text>"##);
    let x0 = x_ticks.iter().copied().fold(f64::INFINITY, f64::min);
    let x1 = x_ticks.iter().copied().fold(0.0, f64::max);
    let usable = |v: &f64| v.is_finite() && *v > 0.0;
    for (pi, panel) in panels.iter().enumerate() {
        let ox = pi as f64 * pw;
        let oy = 70.0;
        let vals: Vec<f64> = panel
            .lines
            .iter()
            .flat_map(|(_, pts)| pts.iter().map(|p| p.1))
            .filter(usable)
            .collect();
        let lo = vals.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = vals.iter().copied().fold(0.0, f64::max);
        let (e0, e1) = decades(lo, hi);
        let x =
            |p: f64| ox + m + (p.log10() - x0.log10()) / (x1.log10() - x0.log10()) * (pw - 1.5 * m);
        let y = |v: f64| oy + ph - m - (v.log10().clamp(e0, e1) - e0) / (e1 - e0) * (ph - 1.6 * m);
        log_panel(&mut s, panel.title, ox, oy, pw, m, (e0, e1), y);
        for &p in x_ticks {
            let px = x(p);
            let _ = writeln!(
                s,
                r##"<line x1="{px:.1}" y1="{}" x2="{px:.1}" y2="{}" stroke="#eee"/><text x="{px:.1}" y="{}" text-anchor="middle">{p}</text>"##,
                oy + 0.6 * m,
                oy + ph - m,
                oy + ph - m + 14.0
            );
        }
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{}" text-anchor="middle">{x_label}</text>"#,
            ox + pw / 2.0,
            oy + ph - m + 30.0
        );
        for (k, pts) in &panel.lines {
            let line: Vec<String> = pts
                .iter()
                .filter(|p| usable(&p.0) && usable(&p.1))
                .map(|&(px, py)| format!("{:.1},{:.1}", x(px), y(py)))
                .collect();
            let _ = writeln!(
                s,
                r#"<polyline points="{}" fill="none" stroke="{}" stroke-width="2"/>"#,
                line.join(" "),
                colours[k % colours.len()]
            );
        }
    }
    s.push_str("</svg>\n");
    s
}
