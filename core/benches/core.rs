//! Criterion benchmarks of the station core (issue 7, docs/PERFORMANCE.md):
//!
//! - `decode`: frames of one recorded oil cycle decoded (`Message::decode`);
//! - `core/handle_cycle`: the same frames decoded and handled by a Marsh
//!   station, its deadlines fired and its outputs drained, as `rheod run`
//!   does (throughput in frames/s, against the ~8,000 frames/s a 1 Mbit/s bus
//!   carries);
//! - `latency/ls17_trip_to_ev6_close`: from the level-sensor-17 frame that
//!   ends the fill being handed to the core to the valve-6 close command
//!   leaving it;
//! - `cycle/finish_record`: the frame that finishes a cycle, i.e. the whole
//!   cycle computation (flow curve, GUM propagation, density, flags, the
//!   record);
//! - `cycle/flow_curve`: the flow curve and its GUM propagation alone, on
//!   that record's steps;
//! - `helical/interval_fit`: one helical interval's fit of n and M (16 points,
//!   duct table);
//! - `helical/interval_fit_hb`: the same with the yield-stress table: all
//!   four models fitted and chosen (16 points of a Herschel–Bulkley mud,
//!   α = 0.5; the table is built once before, ~15 s).
//!
//! `cargo bench -p rheo-core --bench core`

mod common;

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
use device_sim::Scene;
use protocol::{CanFrame, Command, Component, Message, ValveCommand};
use rheo_core::duct;
use rheo_core::harness::station_config_for;
use rheo_core::harness::LOG_EPOCH;
use rheo_core::helical_fit::{fit, fit_with_yield, FitOptions, Model};
use rheo_core::{OperatorCommand, Output, Station};
use std::hint::black_box;
use std::time::Duration;

/// The plant's frames of `tests/data/oil-cycle.log` (the station's own
/// commands left out), with station-clock times.
fn plant_frames() -> Vec<(Duration, CanFrame)> {
    let log = protocol::candump::parse_log(include_str!("../../tests/data/oil-cycle.log"))
        .expect("the checked-in log parses");
    log.into_iter()
        .filter(|r| r.frame.id().raw() >= 0x180 && (r.frame.id().raw() & 0x780) != 0x200)
        .map(|r| (r.timestamp - LOG_EPOCH, r.frame))
        .collect()
}

fn started_station() -> Station {
    let scene = Scene::load("oil").expect("built-in scene");
    let mut st = Station::new(station_config_for(&scene, 0), Duration::ZERO).expect("valid config");
    st.handle_command(Duration::ZERO, OperatorCommand::Start);
    while st.poll_output().is_some() {}
    st
}

/// Fire every deadline due by `t`, as the shell does before a frame at `t`.
fn fire_due(st: &mut Station, t: Duration) {
    while let Some(d) = st.poll_timeout() {
        if d > t {
            break;
        }
        st.handle_timeout(d);
    }
}

/// Feed one frame the way the shell does: deadlines due first, then the frame,
/// then drain. Returns the number of outputs.
fn feed(st: &mut Station, t: Duration, frame: &CanFrame, mut on: impl FnMut(&Output)) -> usize {
    fire_due(st, t);
    let _ = st.handle_frame(t, frame);
    let mut n = 0;
    while let Some(o) = st.poll_output() {
        on(&o);
        n += 1;
    }
    n
}

/// The station just before frame `i`, where `i` is the first frame after
/// which `is_it` holds for an output.
fn snapshot_before(
    frames: &[(Duration, CanFrame)],
    is_it: impl Fn(&Output) -> bool,
) -> (Station, usize) {
    let mut st = started_station();
    for (i, (t, f)) in frames.iter().enumerate() {
        let before = st.clone();
        let mut hit = false;
        feed(&mut st, *t, f, |o| hit |= is_it(o));
        if hit {
            return (before, i);
        }
    }
    panic!("the recorded cycle never gave the output looked for");
}

fn is_ev6_close(o: &Output) -> bool {
    let Output::Transmit(f) = o else { return false };
    matches!(
        Message::decode(f),
        Ok(Message::Command { node, command: Command::Valve(ValveCommand::Close) })
            if node.component == Component::ValveEv6
    )
}

fn benches(c: &mut Criterion) {
    let frames = plant_frames();

    let mut g = c.benchmark_group("decode");
    g.throughput(Throughput::Elements(frames.len() as u64));
    g.bench_function("frames", |b| {
        b.iter(|| {
            let mut ok = 0usize;
            for (_, f) in &frames {
                ok += usize::from(Message::decode(black_box(f)).is_ok());
            }
            ok
        })
    });
    g.finish();

    let mut g = c.benchmark_group("core");
    g.throughput(Throughput::Elements(frames.len() as u64));
    g.sample_size(20);
    g.bench_function("handle_cycle", |b| {
        b.iter_batched(
            started_station,
            |mut st| {
                let mut outputs = 0usize;
                for (t, f) in &frames {
                    outputs += feed(&mut st, *t, f, |_| {});
                }
                outputs
            },
            BatchSize::LargeInput,
        )
    });
    g.finish();

    // The fill ends on LS17's wet frame; the station's reaction is the close
    // command to valve 6. The timed part stops at that frame, not at the
    // commands queued after it.
    let (before_trip, i) = snapshot_before(&frames, is_ev6_close);
    let (t_trip, trip_frame) = frames[i];
    let mut g = c.benchmark_group("latency");
    g.bench_function("ls17_trip_to_ev6_close", |b| {
        b.iter_batched_ref(
            || before_trip.clone(),
            |st| {
                fire_due(st, t_trip);
                let _ = st.handle_frame(t_trip, black_box(&trip_frame));
                while let Some(o) = st.poll_output() {
                    if is_ev6_close(&o) {
                        return true;
                    }
                }
                false
            },
            BatchSize::SmallInput,
        )
    });
    g.finish();

    let (before_record, j) = snapshot_before(&frames, |o| matches!(o, Output::Record(_)));
    let (t_rec, rec_frame) = frames[j];
    let mut g = c.benchmark_group("cycle");
    g.bench_function("finish_record", |b| {
        b.iter_batched_ref(
            || before_record.clone(),
            |st| {
                feed(st, t_rec, black_box(&rec_frame), |o| {
                    assert!(!matches!(o, Output::Fault(_)));
                })
            },
            BatchSize::SmallInput,
        )
    });
    // The maths alone, on the record's own steps.
    let mut probe = before_record.clone();
    let mut record = None;
    feed(&mut probe, t_rec, &rec_frame, |o| {
        if let Output::Record(r) = o {
            record = Some(r.clone());
        }
    });
    let record = record.expect("the snapshot finishes a cycle");
    let cfg = probe.config().clone();
    let tube = rheo_core::rheology::TubeGeometry {
        diameter_m: cfg.tube_diameter_m,
        length_m: cfg.tube_length_m,
    };
    let means: Vec<rheo_core::rheology::StepMeans> = record
        .steps
        .iter()
        .map(|s| rheo_core::rheology::StepMeans {
            flow_m3_s: s.flow_m3_s,
            flow_sem_m3_s: s.flow_sem_m3_s,
            dp_pa: s.dp_pa,
            dp_sem_pa: s.dp_sem_pa,
        })
        .collect();
    let setup = rheo_core::rheology::FlowCurveSetup {
        tube,
        density_kg_m3: record.density_kg_m3.unwrap_or(870.0),
        density_std_kg_m3: record.density_std_kg_m3.unwrap_or(1.0),
        entrance_loss_k: cfg.end_loss_k_nominal(),
        entrance_loss_k_std: cfg.k_entrance_std,
        tube_constant_rel_std: cfg.tube_constant_rel_std,
        dp_gain_rel_std: cfg.pressure_gain_rel_std,
        dp_zero_std_pa: 5.0,
        flow_gain_rel_std: cfg.flow_gain_rel_std,
        flow_zero_std_m3_s: 1e-9,
        reference_shear_rate_1_s: cfg.reference_shear_rate_1_s,
        max_n_std: cfg.max_n_std,
        yield_floor_pa: 0.0,
        noise_known: true,
    };
    g.bench_function("flow_curve", |b| {
        b.iter(|| {
            rheo_core::rheology::flow_curve_with_end_loss(
                black_box(&means),
                black_box(&setup),
                cfg.end_loss(),
            )
        })
    });
    g.finish();

    // One helical interval's fit: 16 points on a 2 × 8 mm channel.
    let alpha = 0.25;
    let table = duct::table(alpha).expect("table");
    let (ch, pts) = common::sixteen_point_interval(&table);
    let opts = FitOptions::default();
    let mut g = c.benchmark_group("helical");
    g.bench_function("interval_fit", |b| {
        b.iter(|| fit(black_box(&ch), black_box(&pts), &table, &opts).expect("fit"))
    });
    let (ch, pts) = sixteen_point_hb_interval();
    let table = duct::table(ch.alpha()).expect("table");
    let hb = rheo_core::duct_hb::table(ch.alpha()).expect("yield-stress table");
    let f = fit_with_yield(&ch, &pts, &table, Some(&hb), &opts).expect("fit");
    assert_eq!(f.model, Model::HerschelBulkley, "{f:?}");
    g.bench_function("interval_fit_hb", |b| {
        b.iter(|| {
            fit_with_yield(black_box(&ch), black_box(&pts), &table, Some(&hb), &opts).expect("fit")
        })
    });
    g.finish();
}

/// One helical interval of a Herschel–Bulkley mud (τy 5 Pa, M 0.3 Pa·sⁿ,
/// n 0.6) through a 2 × 4 mm, 4-m channel (α = 0.5): 16 gradients 1.08×
/// apart from 15 kPa/m (yield numbers 0.06–0.17), the flows from the sim's
/// own solver with a fixed 0–0.3 % wobble on Δp, and standard errors as in
/// [`common::station_like_sems`].
fn sixteen_point_hb_interval() -> (
    rheo_core::helical_fit::Channel,
    Vec<rheo_core::helical_fit::Point>,
) {
    let ch = rheo_core::helical_fit::Channel {
        height_m: 0.002,
        width_m: 0.004,
        length_m: 4.0,
        second_length_m: None,
    };
    let pts = (0..16)
        .map(|i| {
            let g = 15e3 * 1.08f64.powi(i);
            let wobble = 1.0 + 0.003 * ((i * 7919) % 13) as f64 / 13.0;
            let q = device_sim::duct_hb::flow_m3_s(0.002, 0.004, g, 5.0, 0.3, 0.6);
            rheo_core::helical_fit::Point {
                flow_m3_s: q,
                dp_pa: g * 4.0 * wobble,
                dp2_pa: None,
                sems: Some(common::station_like_sems(q, g * 4.0, i)),
            }
        })
        .collect();
    (ch, pts)
}

criterion_group!(core, benches);
criterion_main!(core);
