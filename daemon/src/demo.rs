//! `rheod demo`: a station against the simulated rig in one process.
//!
//! The station is configured as an operator would set it up for the scene's
//! rig: geometry from `[rig]`, pressure steps from `[station]`, everything
//! else default. Each finished cycle is one JSON line on stdout, with the
//! fluid's true values beside the measured ones under `truth`.

use crate::run::RecordLine;
use device_sim::Scene;
use rheo_core::concentric::ConcentricStation;
use rheo_core::config::StationConfig;
use rheo_core::harness::{
    concentric_config_for, helical_config_for, helical_truth, station_config_for, truth,
};
use rheo_core::harness::{Event, Harness};
use rheo_core::helical::HelicalStation;
use rheo_core::multi::AnyStation;
use rheo_core::multi::StationSet;
use rheo_core::record::PhaseName;
use rheo_core::station::OperatorCommand;
use rheo_core::station::Station;
use serde::Serialize;
use std::io::Write;
use std::time::{Duration, Instant};

/// Write one JSON line and flush it, so a reader sees each record at once.
fn write_line(out: &mut impl Write, value: &impl Serialize) -> Result<(), DemoError> {
    serde_json::to_writer(&mut *out, value).map_err(std::io::Error::from)?;
    writeln!(out)?;
    out.flush()?;
    Ok(())
}

/// Options of `rheod demo`.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Scene name or TOML path.
    pub scene: String,
    /// Cycles to report (per station).
    pub cycles: u64,
    /// Real-time factor; 0 runs as fast as possible.
    pub speed: f64,
    /// Override the scene's seed.
    pub seed: Option<u64>,
    /// Stations on the bus (1–4).
    pub stations: u8,
    /// Start-delay between stations.
    pub stagger_s: f64,
    /// The Marsh stations' cycle period (`cycle_period_s`, starts spread
    /// over it, [`StationSet::keep_rhythm`]) instead of the stagger.
    pub period_s: Option<f64>,
}

/// The fastest `--speed` other than 0 (as fast as possible): a million
/// times real time.
pub const SPEED_MAX: f64 = 1e6;

/// The slowest `--speed`: a thousandth of real time (a cycle of a few
/// minutes then takes days).
pub const SPEED_MIN: f64 = 1e-3;

/// Why `speed` cannot be `rheod demo --speed`, if it cannot: it must be 0
/// (as fast as possible) or from [`SPEED_MIN`] to [`SPEED_MAX`] (the wall
/// time of a simulated instant, `t / speed`, then always fits a
/// [`Duration`]).
pub fn speed_problem(speed: f64) -> Option<String> {
    (!(speed == 0.0 || (SPEED_MIN..=SPEED_MAX).contains(&speed))).then(|| {
        format!(
            "--speed must be 0 (as fast as possible) or from {SPEED_MIN} to {SPEED_MAX} (1: real time), got {speed:?}"
        )
    })
}

/// The fastest `rheod demo --http --speed`: the service's own timeouts run
/// on the same clock (a request's headers within 10 s), so at 100 times
/// real time a client still has 0.1 s of wall time to send them.
pub const HTTP_SPEED_MAX: f64 = 100.0;

/// Why `speed` cannot be `rheod demo --http --speed`, if it cannot: from
/// [`SPEED_MIN`] to [`HTTP_SPEED_MAX`] (no "as fast as possible": a
/// browser has to keep up with the page).
pub fn http_speed_problem(speed: f64) -> Option<String> {
    (!(SPEED_MIN..=HTTP_SPEED_MAX).contains(&speed)).then(|| {
        format!(
            "--speed with --http must be from {SPEED_MIN} to {HTTP_SPEED_MAX} (1: real time), got {speed:?}"
        )
    })
}

/// `rheod demo --http --speed X`: move tokio's paused clock (the runtime is
/// built with `start_paused`) on at `speed` times the wall clock, forever,
/// so that the station loop, the simulated rigs and the service, which all
/// sleep on that clock, run `speed` times real time. The wall time passes in
/// a blocking task, which keeps the paused clock from auto-advancing (tokio
/// does not jump to the next timer while one runs). The clock is then
/// brought up to the wall clock's simulated time by sleeping until it:
/// tokio auto-advances from timer to timer, and at each one every task it
/// woke runs until the runtime is idle before the next, as in the harness.
///
/// So a chain of reactions (level sensor 17's frame, the station's command
/// to close the inlet valves, the plant's valves) completes at the
/// simulated instant it started, at any speed. Moving the clock by
/// `tokio::time::advance` in 50-ms steps instead let a task run only once
/// per step: the chain lagged by steps, and the instants were off the
/// harness's (the first fill began at 2.2088707 s, not 2.18 s).
/// `speed` is in [`SPEED_MIN`]..=[`HTTP_SPEED_MAX`] (see
/// [`http_speed_problem`]).
pub async fn pace_clock(speed: f64) {
    let wall_nap = Duration::from_millis(50)
        .div_f64(speed.max(SPEED_MIN))
        .clamp(Duration::from_millis(1), Duration::from_millis(10));
    let wall0 = Instant::now();
    let sim0 = tokio::time::Instant::now();
    loop {
        if tokio::task::spawn_blocking(move || std::thread::sleep(wall_nap))
            .await
            .is_err()
        {
            // The runtime is shutting down.
            return;
        }
        // Bounded speed: the simulated time of any wall time a demo runs
        // fits a Duration (100 × 2^64 s would not, centuries from now).
        // Absolute, so the timer wheel's rounding to the millisecond never
        // accumulates.
        tokio::time::sleep_until(sim0 + wall0.elapsed().mul_f64(speed)).await;
    }
}

/// A built-in scene by name, else a scene file by path. Unlike
/// [`Scene::load`] alone, a file that exists but cannot be read is reported
/// with its path and the real reason (permission denied, a directory), not
/// as "no such file".
pub fn load_scene(name_or_path: &str) -> Result<Scene, DemoError> {
    let builtin = device_sim::scene::BUILTIN
        .iter()
        .any(|(n, _)| *n == name_or_path);
    let path = std::path::Path::new(name_or_path);
    if builtin || std::fs::symlink_metadata(path).is_err() {
        // A built-in, or no file at all: the scene's own message lists the
        // built-in names.
        return Ok(Scene::load(name_or_path)?);
    }
    let text = std::fs::read_to_string(path).map_err(|source| DemoError::SceneFile {
        path: name_or_path.to_string(),
        source,
    })?;
    Ok(Scene::from_toml(name_or_path, &text)?)
}

/// Why the demo stopped without its cycles.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    /// The scene could not be loaded.
    #[error(transparent)]
    Scene(#[from] device_sim::SceneError),
    /// A scene file exists but could not be read.
    #[error("scene file {path}: {source}")]
    SceneFile {
        /// The path given.
        path: String,
        /// Why it could not be read.
        source: std::io::Error,
    },
    /// An option is out of its range.
    #[error("{0}")]
    Option(String),
    /// The station configuration derived from the scene is not valid.
    #[error(transparent)]
    Config(#[from] rheo_core::config::ConfigError),
    /// Writing stdout failed.
    #[error("writing output: {0}")]
    Io(#[from] std::io::Error),
    /// The helical station could not be built.
    #[error(transparent)]
    Helical(#[from] rheo_core::helical::HelicalError),
    /// The concentric station could not be built.
    #[error(transparent)]
    Concentric(#[from] rheo_core::concentric::ConcentricError),
    /// A station faulted and could not finish its cycles.
    #[error("station faulted: {0}")]
    Faulted(String),
    /// No result within the time limit.
    #[error("no {wanted} cycles after {sim_s:.0} s of simulated time")]
    TimedOut {
        /// Cycles wanted.
        wanted: u64,
        /// Simulated time spent.
        sim_s: f64,
    },
}

/// Simulated milliseconds from the onset at the sensors of the latest of
/// `slot`'s scheduled faults that had shown by `trip_s` to the trip at
/// `trip_s` (when the station sends its safe commands); `None` when no
/// scheduled fault had shown (the station tripped on something else).
pub fn safe_state_after_ms(
    plant: &device_sim::Plant,
    slot: protocol::StationSlot,
    trip_s: f64,
) -> Option<f64> {
    plant
        .fault_onsets()
        .iter()
        .filter(|(f, _)| f.slot == slot)
        .filter_map(|(_, onset)| *onset)
        .map(|o| o.as_secs_f64())
        .filter(|&o| o <= trip_s + 1e-9)
        .fold(None, |best: Option<f64>, o| {
            Some(best.map_or(o, |b| b.max(o)))
        })
        .map(|o| ((trip_s - o) * 1e3).max(0.0))
}

/// The fluid the rig of station `name` holds now.
fn slot_fluid(h: &Harness, name: &str) -> Option<device_sim::fluid::Fluid> {
    let slot = h
        .stations
        .stations()
        .iter()
        .find(|s| s.name() == name)
        .map(|s| s.slot())?;
    h.plant.fluid(slot).copied()
}

/// When every scheduled fault of the scene has ended; `None` if one never
/// does (or there are none).
pub fn faults_clear_at(plant: &device_sim::Plant) -> Option<Duration> {
    let onsets = plant.fault_onsets();
    if onsets.is_empty() {
        return None;
    }
    onsets
        .iter()
        .map(|(f, _)| f.until)
        .try_fold(Duration::ZERO, |acc, u| u.map(|u| acc.max(u)))
}

/// Run the demo, writing JSON lines to `out`.
pub fn run(opts: &DemoOptions, out: &mut impl Write) -> Result<(), DemoError> {
    run_in(opts, None, out)
}

/// [`run`], the Marsh stations using their calibration files under
/// `data_dir` when given (`rheod demo --data-dir`; none: nominal values).
pub fn run_in(
    opts: &DemoOptions,
    data_dir: Option<&std::path::Path>,
    out: &mut impl Write,
) -> Result<(), DemoError> {
    if let Some(e) = speed_problem(opts.speed) {
        return Err(DemoError::Option(e));
    }
    let mut scene = load_scene(&opts.scene)?;
    if let Some(seed) = opts.seed {
        scene.seed = seed;
    }
    let reference = StationConfig::default().reference_shear_rate_1_s;
    let stations = if scene.concentric.is_some() {
        (0..opts.stations)
            .map(|s| {
                let mut cfg = concentric_config_for(&scene, s);
                cfg.start_delay_s = f64::from(s) * opts.stagger_s;
                ConcentricStation::new(cfg, Duration::ZERO)
                    .map(|st| AnyStation::Concentric(Box::new(st)))
            })
            .collect::<Result<Vec<_>, _>>()?
    } else if scene.helical.is_some() {
        (0..opts.stations)
            .map(|s| {
                let mut cfg = helical_config_for(&scene, s);
                cfg.start_delay_s = f64::from(s) * opts.stagger_s;
                HelicalStation::new(cfg, Duration::ZERO).map(|st| AnyStation::Helical(Box::new(st)))
            })
            .collect::<Result<Vec<_>, _>>()?
    } else {
        let mut configs: Vec<StationConfig> = (0..opts.stations)
            .map(|s| station_config_for(&scene, s))
            .collect();
        match opts.period_s {
            Some(period_s) => StationSet::keep_rhythm(&mut configs, period_s),
            None => StationSet::stagger(&mut configs, opts.stagger_s),
        }
        configs
            .into_iter()
            .map(|c| {
                Station::new(c, Duration::ZERO).map(|mut st| {
                    if let Some(dir) = data_dir {
                        crate::calibration_file::load_into(&mut st, dir);
                    }
                    AnyStation::Marsh(Box::new(st))
                })
            })
            .collect::<Result<Vec<_>, _>>()?
    };
    let mut h = Harness::with_stations(&scene, StationSet::from_stations(stations)?)?;
    // Paced, as `rheod run` does: the yield-stress tables on a background
    // thread, handed in when ready. Unpaced (`--speed 0`) the rig would run
    // intervals faster than a thread is scheduled, the first of them
    // `yield_stress_not_tested`; nothing there is real-time, so the tables
    // are made first.
    let mut hb_tables = if opts.speed > 0.0 {
        crate::run::spawn_hb_tables(h.stations.hb_tables_wanted())
    } else {
        if let Err(e) = h.build_hb_tables() {
            tracing::error!(error = %e, "yield-stress table not built; no yield stress will be tested");
        }
        None
    };
    h.command(OperatorCommand::Start);
    let wanted = opts.cycles * u64::from(opts.stations);
    let limit = Duration::from_secs(
        900u64
            .saturating_mul(opts.cycles.saturating_add(1))
            .saturating_add((opts.stagger_s * f64::from(opts.stations)) as u64)
            .saturating_add((opts.period_s.unwrap_or(0.0) * (opts.cycles as f64 + 1.0)) as u64),
    );
    let wall0 = Instant::now();
    let mut printed = 0usize;
    let mut done = 0u64;
    let mut faults = 0usize;
    let mut restarted = false;
    while done < wanted {
        if h.now() > limit {
            return Err(DemoError::TimedOut {
                wanted,
                sim_s: h.now().as_secs_f64(),
            });
        }
        if let Some(rx) = &mut hb_tables {
            match rx.try_recv() {
                Ok(Ok(table)) => h.stations.handle_hb_table(&table),
                Ok(Err(e)) => {
                    tracing::error!(error = %e, "yield-stress table not built; no yield stress will be tested");
                }
                Err(tokio::sync::mpsc::error::TryRecvError::Empty) => {}
                Err(tokio::sync::mpsc::error::TryRecvError::Disconnected) => hb_tables = None,
            }
        }
        h.step();
        if opts.speed > 0.0 {
            // Bounded speed, bounded simulated time (`limit`): this fits a
            // Duration; should it not, run unpaced rather than panic.
            let target = Duration::try_from_secs_f64(h.now().as_secs_f64() / opts.speed)
                .unwrap_or(Duration::ZERO);
            let elapsed = wall0.elapsed();
            if target > elapsed {
                std::thread::sleep(target - elapsed);
            }
        }
        for e in &h.events()[printed..] {
            match e {
                Event::Record(r) => {
                    let slot = h
                        .stations
                        .stations()
                        .iter()
                        .find(|s| s.name() == r.station)
                        .map(|s| s.slot());
                    // The truth at the temperature the record states (the
                    // fluid's law moves it with the flowline's), else now.
                    let fluid = match r.temperature_c {
                        Some(t_c) => h.plant.fluid_at_temperature(t_c),
                        None => slot
                            .and_then(|s| h.plant.fluid(s))
                            .copied()
                            .unwrap_or(scene.fluid),
                    };
                    let line = RecordLine {
                        record: "cycle",
                        body: &**r,
                        truth: Some(truth(&fluid, reference)),
                    };
                    write_line(out, &line)?;
                    done += 1;
                }
                Event::Fault(f) => {
                    let mut v = serde_json::to_value(f).map_err(std::io::Error::from)?;
                    let slot = h
                        .stations
                        .stations()
                        .iter()
                        .find(|s| s.name() == f.station)
                        .map(|s| s.slot());
                    let after_ms = slot.and_then(|s| safe_state_after_ms(&h.plant, s, f.at_s));
                    if let Some(o) = v.as_object_mut() {
                        o.insert("record".into(), "fault".into());
                        o.insert("event".into(), "fault".into());
                        let cause = o.get("interlock").cloned().unwrap_or_default();
                        o.insert("cause".into(), cause);
                        o.insert("safe_state_after_ms".into(), after_ms.into());
                    }
                    write_line(out, &v)?;
                    faults += 1;
                }
                Event::Interval(r) => {
                    let line = RecordLine {
                        record: "interval",
                        body: &**r,
                        truth: Some(helical_truth(
                            &r.temperature_c
                                .map_or(scene.fluid, |t_c| h.plant.fluid_at_temperature(t_c)),
                            reference,
                        )),
                    };
                    write_line(out, &line)?;
                    done += 1;
                }
                Event::Concentric(r) => {
                    // The mud the gap held: the scene's at the flowline
                    // temperature of the interval's end.
                    let fluid = slot_fluid(&h, &r.station).unwrap_or(scene.fluid);
                    let line = RecordLine {
                        record: "concentric",
                        body: &**r,
                        truth: Some(truth(&fluid, r.reference_shear_rate_1_s)),
                    };
                    write_line(out, &line)?;
                    done += 1;
                }
                Event::Phase(p) => {
                    tracing::info!(station = %p.station, from = ?p.from, to = ?p.to, cycle = p.cycle, t_s = p.at_s, "phase")
                }
            }
        }
        printed = h.events().len();
        if faults > 0
            && h.stations
                .stations()
                .iter()
                .all(|s| s.phase() == PhaseName::Faulted)
        {
            // A scene's faults that all end: once they have, start again as
            // the operator would (the fault is latched until then).
            // Once only: a station that faults again after that has a
            // fault the scene did not schedule.
            match faults_clear_at(&h.plant) {
                Some(clear) if h.now() >= clear + Duration::from_secs(1) && !restarted => {
                    tracing::info!(
                        t_s = h.now().as_secs_f64(),
                        "the scene's faults have cleared: operator start"
                    );
                    h.command(OperatorCommand::Start);
                    restarted = true;
                }
                Some(_) if !restarted => {}
                _ => {
                    let msg = h
                        .faults()
                        .last()
                        .map(|f| f.message.clone())
                        .unwrap_or_default();
                    return Err(DemoError::Faulted(msg));
                }
            }
        }
    }
    Ok(())
}

/// The first of the in-process simulator's tasks to end (`rheod demo
/// --http`): they run until the demo stops them, so one that ends first has
/// died — its error, or its panic — and the demo cannot measure any more.
/// Pending while all run.
pub async fn first_plant_to_die<T, E: std::fmt::Display>(
    plants: &mut [tokio::task::JoinHandle<Result<T, E>>],
) -> String {
    if plants.is_empty() {
        return std::future::pending().await;
    }
    let (ended, index, _) = futures_util::future::select_all(plants.iter_mut()).await;
    match ended {
        Ok(Ok(_)) => format!("simulated rig {index} stopped"),
        Ok(Err(e)) => format!("simulated rig {index} failed: {e}"),
        Err(e) if e.is_panic() => format!("simulated rig {index} panicked"),
        Err(e) => format!("simulated rig {index}: {e}"),
    }
}

#[cfg(test)]
mod plant_watch_tests {
    use super::*;

    #[test]
    fn a_dead_plant_task_is_named_and_a_running_one_is_not() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let mut plants: Vec<tokio::task::JoinHandle<Result<(), String>>> = vec![
                tokio::spawn(std::future::pending()),
                tokio::spawn(async { panic!("one instrument per component") }),
            ];
            let msg = first_plant_to_die(&mut plants).await;
            assert_eq!(msg, "simulated rig 1 panicked");
            let mut running: Vec<tokio::task::JoinHandle<Result<(), String>>> =
                vec![tokio::spawn(std::future::pending())];
            let waited =
                tokio::time::timeout(Duration::from_millis(50), first_plant_to_die(&mut running))
                    .await;
            assert!(waited.is_err(), "a running plant is not dead");
        });
    }
}
