//! What more than one bench binary needs (included with `mod common;`).

use rheo_core::duct::FluxTable;
use rheo_core::helical_fit::{Channel, Point, PointSems};

/// One helical interval's input: 16 points of a power-law mud (n 0.5,
/// M 0.5 Pa·sⁿ) through a 2 × 8 mm, 4-m channel, flows 1.08× apart with a
/// fixed 0–0.3 % wobble on Δp, and standard errors as the station's points
/// carry them (so the fit weights them): 0.1 % on the flow, on Δp 0.1 % at
/// the highest flow growing to 0.4 % at the lowest. `table` is the duct
/// table of α = 0.25.
pub fn sixteen_point_interval(table: &FluxTable) -> (Channel, Vec<Point>) {
    let ch = Channel {
        height_m: 0.002,
        width_m: 0.008,
        length_m: 4.0,
        second_length_m: None,
    };
    let pts = (0..16)
        .map(|i| {
            let q = 1e-6 * 1.08f64.powi(i);
            let g = (0.5 / 0.002)
                * (q / (0.002f64.powi(3) * table.flux(0.5).expect("in range"))).powf(0.5);
            let wobble = 1.0 + 0.003 * ((i * 7919) % 13) as f64 / 13.0;
            Point {
                flow_m3_s: q,
                dp_pa: g * 4.0 * wobble,
                dp2_pa: None,
                sems: Some(station_like_sems(q, g * 4.0, i)),
            }
        })
        .collect();
    (ch, pts)
}

/// Standard errors like a station point's: 0.1 % on the flow `q`, on the
/// drop `dp` 0.4 % at point 0 falling to 0.1 % at point 15.
pub fn station_like_sems(q: f64, dp: f64, i: i32) -> PointSems {
    PointSems {
        flow_m3_s: 1e-3 * q,
        dp_pa: dp * 1e-3 * (4.0 - 0.2 * i as f64),
        dp2_pa: 0.0,
        dp_dp2_cov_pa2: 0.0,
    }
}
