//! Speed figures of the core and the deterministic harness (a bench binary,
//! no criterion: the numbers are wall-clock means over a few repetitions).
//!
//! `cargo bench -p rheo-core --bench harness`

use device_sim::Scene;
use rheo_core::harness::station_config_for;
use rheo_core::harness::Harness;
use rheo_core::{OperatorCommand, Station, StationSet};
use std::time::{Duration, Instant};

fn hour(scene: &str, stations: u8) -> (Duration, usize, u64) {
    let scene = Scene::load(scene).unwrap();
    let mut configs: Vec<_> = (0..stations)
        .map(|s| station_config_for(&scene, s))
        .collect();
    StationSet::stagger(&mut configs, 20.0);
    let mut h = Harness::new(&scene, configs).unwrap();
    h.command(OperatorCommand::Start);
    let t0 = Instant::now();
    h.run_until(Duration::from_secs(3600));
    let wall = t0.elapsed();
    (wall, h.records().len(), h.frames_on_bus())
}

fn main() {
    println!("simulated hour of rig time (harness: core + plant + in-process bus)");
    for (scene, n) in [
        ("oil", 1u8),
        ("load-saturated-bus", 1),
        ("mud-power-law", 1),
        ("mud-power-law", 2),
        ("mud-power-law", 4),
    ] {
        let reps = 3;
        let mut best = Duration::MAX;
        let mut cycles = 0;
        let mut frames = 0;
        for _ in 0..reps {
            let (w, c, f) = hour(scene, n);
            best = best.min(w);
            cycles = c;
            frames = f;
        }
        println!(
            "  {scene:>18} x{n}: {:>7.1} ms per hour ({:>6.0}x real time), {cycles} cycles, {frames} frames ({:.2} µs per frame)",
            best.as_secs_f64() * 1e3,
            3600.0 / best.as_secs_f64(),
            best.as_secs_f64() * 1e6 / frames as f64
        );
    }
    // The core alone: one recorded cycle's plant frames through Station::handle_frame.
    let log = protocol::candump::parse_log(include_str!("../../tests/data/oil-cycle.log")).unwrap();
    let scene = Scene::load("oil").unwrap();
    let inputs: Vec<_> = log
        .iter()
        .filter(|r| r.frame.id().raw() >= 0x180 && (r.frame.id().raw() & 0x780) != 0x200)
        .collect();
    let reps = 20;
    let t0 = Instant::now();
    let mut outputs = 0usize;
    for _ in 0..reps {
        let mut st = Station::new(station_config_for(&scene, 0), Duration::ZERO).unwrap();
        st.handle_command(Duration::ZERO, OperatorCommand::Start);
        for r in &inputs {
            let t = r.timestamp - rheo_core::harness::LOG_EPOCH;
            let _ = st.handle_frame(t, &r.frame);
            st.handle_timeout(t);
            while st.poll_output().is_some() {
                outputs += 1;
            }
        }
    }
    let per = t0.elapsed().as_secs_f64() / (reps * inputs.len()) as f64;
    println!(
        "station core: {:.2} µs per received frame ({:.1} M frames/s), {} outputs",
        per * 1e6,
        1e-6 / per,
        outputs / reps
    );
}
