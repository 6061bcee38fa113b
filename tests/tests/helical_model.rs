//! The daemon's flux table against the sim's independent duct solver.

use rheo_core::duct::FluxTable;

#[test]
fn table_and_independent_solver_agree() {
    let alpha = 0.25;
    let table = FluxTable::build(alpha).unwrap();
    for n in [0.3, 0.5, 0.8, 1.0, 1.5] {
        let ours = table.flux(n).unwrap();
        let sims = device_sim::duct::flux(n, alpha);
        let rel = (ours / sims - 1.0).abs();
        eprintln!("n {n}: table {ours:.8e} sim {sims:.8e} rel {rel:.1e}");
        assert!(rel < 5e-5, "n = {n}: {rel:.1e}");
    }
}
