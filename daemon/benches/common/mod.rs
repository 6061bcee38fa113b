//! What more than one bench binary needs (included with `mod common;`).

use rheod::duct::FluxTable;
use rheod::helical_fit::{Channel, Point};

/// One helical interval's input: 16 points of a power-law mud (n 0.5,
/// M 0.5 Pa·sⁿ) through a 2 × 8 mm, 4-m channel, flows 1.08× apart with a
/// fixed 0–0.3 % wobble on Δp. `table` is the duct table of α = 0.25.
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
            }
        })
        .collect();
    (ch, pts)
}
