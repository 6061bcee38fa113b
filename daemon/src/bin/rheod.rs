//! The `rheod` binary: parses the command line with [`rheod::cli`] (clap)
//! and runs the subcommand: `run` (the stations on their CAN interfaces),
//! `check-config`, `demo`, `decode`, `calibrate`, `analyze`, `model`,
//! `completions` and `man`.

use clap::Parser;
use rheod::analyze;
use rheod::cli::{self, Cli, Command};
use rheod::config::{RunConfig, RunConfigExt as _};
#[cfg(feature = "sim")]
use rheod::demo::{self, DemoOptions};
use rheod::run::{receive_filters, RunOptions};
use std::io::Write;
use std::path::Path;
use std::process::ExitCode;
use transport::SocketCan;

fn main() -> ExitCode {
    // RUST_LOG: a level or target=level pairs (warn,rheod=debug); default warn.
    transport::init_logging();
    // Usage errors: a message naming the option on stderr, exit 2; --help
    // and --version: stdout, exit 0.
    let result = match Cli::parse().command {
        // Its exit status has three values (see decode_main).
        Command::Decode(a) => return decode_main(&a),
        command => run(command),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("rheod: {e}");
            ExitCode::from(2)
        }
    }
}

/// The longest candump line `decode` reads whole: a frame's line is under
/// 60 bytes; a longer one is reported bad without holding it.
const DECODE_LINE_MAX: usize = 4096;

/// `rheod decode --input LOG|-`: exit 0 when every line decoded, 1 when some
/// line was bad (each reported on stderr by number, the rest decoded), 2
/// when the input could not be read or the output written.
fn decode_main(a: &cli::DecodeArgs) -> ExitCode {
    let fail = |e: String| {
        eprintln!("rheod: {e}");
        ExitCode::from(2)
    };
    let path = a.input.as_str();
    let input: Box<dyn std::io::Read> = if path == "-" {
        Box::new(std::io::stdin().lock())
    } else {
        match std::fs::File::open(path) {
            Ok(file) => Box::new(file),
            Err(e) => return fail(format!("{path}: {e}")),
        }
    };
    let stdout = std::io::stdout();
    let stderr = std::io::stderr();
    match decode_stream(
        path,
        std::io::BufReader::new(input),
        &mut std::io::BufWriter::new(stdout.lock()),
        &mut stderr.lock(),
    ) {
        Ok(0) => ExitCode::SUCCESS,
        Ok(bad) => {
            eprintln!("rheod: {path}: {bad} bad line(s); the others decoded");
            ExitCode::from(1)
        }
        Err(e) => fail(format!("{path}: {e}")),
    }
}

/// Decode a candump log line by line from `input` to `out` (one JSON line
/// per frame of slot 0), holding one line at a time; a bad line is reported
/// on `err` by its 1-based number and skipped. Returns the bad lines' count.
fn decode_stream(
    path: &str,
    mut input: impl std::io::BufRead,
    out: &mut impl Write,
    err: &mut impl Write,
) -> std::io::Result<u64> {
    use std::io::{BufRead, Read};
    let mut buf = Vec::with_capacity(128);
    let mut bad = 0u64;
    let mut line_no = 0u64;
    loop {
        buf.clear();
        let n = (&mut input)
            .take(DECODE_LINE_MAX as u64 + 1)
            .read_until(b'\n', &mut buf)?;
        if n == 0 {
            break;
        }
        line_no += 1;
        if buf.len() > DECODE_LINE_MAX && buf.last() != Some(&b'\n') {
            // Skip the rest of the over-long line without holding it.
            let mut sink = Vec::new();
            loop {
                sink.clear();
                let m = (&mut input).take(64 * 1024).read_until(b'\n', &mut sink)?;
                if m == 0 || sink.last() == Some(&b'\n') {
                    break;
                }
            }
            bad += 1;
            writeln!(
                err,
                "{path} line {line_no}: longer than {DECODE_LINE_MAX} bytes"
            )?;
            continue;
        }
        let Ok(text) = std::str::from_utf8(&buf) else {
            bad += 1;
            writeln!(err, "{path} line {line_no}: not UTF-8 text")?;
            continue;
        };
        let text = text.trim();
        if text.is_empty() {
            continue;
        }
        let r = match protocol::candump::parse_line(text) {
            Ok(r) => r,
            Err(kind) => {
                bad += 1;
                writeln!(err, "{path} line {line_no}: {kind}")?;
                continue;
            }
        };
        let Some((message, signals)) = protocol::dbc::decode_signals(&r.frame) else {
            continue;
        };
        let signals: serde_json::Map<String, serde_json::Value> = signals
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.into()))
            .collect();
        let line = serde_json::json!({
            "timestamp_s": r.timestamp.as_secs_f64(),
            "id": r.frame.id().raw(),
            "message": message,
            "signals": signals,
        });
        writeln!(out, "{line}")?;
    }
    out.flush()?;
    Ok(bad)
}

/// The wall clock as RFC 3339 UTC (the shell's timestamp of a calibration).
fn now_utc() -> String {
    rheod::service::http::utc(rheod::service::sink::unix_now_s())
}

/// What `rheod calibrate --config` watches for: the records go to stdout as
/// `rheod run`'s do; the one that ends the calibration ends the run.
struct CalibrationSink {
    lines: rheod::run::JsonLines<std::io::Stdout>,
    outcome: Option<rheo_core::record::CalibrationOutcome>,
    done: std::rc::Rc<tokio::sync::Notify>,
}

impl rheod::run::Sink for CalibrationSink {
    fn emit(&mut self, ev: rheod::run::LoopEvent<'_>) -> Result<(), rheod::run::RunError> {
        if let rheod::run::LoopEvent::Cycle(r) = ev {
            if let Some(o) = &r.calibration_result {
                self.outcome = Some(o.clone());
                self.done.notify_one();
            }
        }
        if let rheod::run::LoopEvent::Fault(_) = ev {
            self.done.notify_one();
        }
        self.lines.emit(ev)
    }
}

/// `rheod calibrate`.
fn calibrate(a: cli::CalibrateArgs) -> Result<(), String> {
    let cli::CalibrateArgs {
        fluid,
        cycles,
        oil_viscosity: oil,
        ..
    } = a;
    let cfg = match &a.config {
        Some(p) => Some(RunConfig::load(p).map_err(|e| e.to_string())?),
        None => None,
    };
    let data_dir = match (&a.data_dir, &cfg) {
        (Some(d), _) => d.clone(),
        (None, Some(c)) => c.data_dir(),
        (None, None) if a.scene.is_some() => {
            return Err("calibrate --scene needs --data-dir DIR".into())
        }
        (None, None) => return Err("calibrate needs --scene or --config".into()),
    };
    let (cal, path) = if let Some(scene) = &a.scene {
        #[cfg(not(feature = "sim"))]
        {
            let _ = scene;
            return Err(
                "calibrate --scene: this rheod was built without the simulator (feature sim); use --config"
                    .into(),
            );
        }
        #[cfg(feature = "sim")]
        let opts = rheod::calibrate::SceneCalibration {
            scene: scene.clone(),
            seed: a.seed,
            fluid,
            cycles,
            oil_viscosity_pa_s: oil,
            data_dir,
            at: now_utc(),
        };
        #[cfg(feature = "sim")]
        rheod::calibrate::calibrate_scene(&opts).map_err(|e| e.to_string())?
    } else {
        let cfg = cfg.ok_or("calibrate needs --scene or --config")?;
        let name = a
            .station
            .as_deref()
            .ok_or("calibrate --config needs --station NAME")?;
        let station_cfg = cfg
            .marsh
            .iter()
            .find(|m| m.name == name)
            .cloned()
            .ok_or(format!("no Marsh station {name:?} in the config"))?;
        let (station_cfg, fluid, cycles) =
            rheo_core::calibration::configure(station_cfg, fluid, cycles, oil)
                .map_err(|e| e.to_string())?;
        let mut station = rheo_core::Station::new(station_cfg.clone(), std::time::Duration::ZERO)
            .map_err(|e| e.to_string())?;
        rheod::calibration_file::load_into(&mut station, &data_dir);
        let run =
            rheo_core::calibration::CalibrationRun::new(&station_cfg, fluid, cycles, now_utc());
        station.start_calibration(run);
        let set = rheo_core::StationSet::from_stations(vec![rheo_core::multi::AnyStation::Marsh(
            Box::new(station),
        )])
        .map_err(|e| e.to_string())?;
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| format!("tokio runtime: {e}"))?;
        let done = std::rc::Rc::new(tokio::sync::Notify::new());
        let mut sink = CalibrationSink {
            lines: rheod::run::JsonLines::new(std::io::stdout()),
            outcome: None,
            done: done.clone(),
        };
        // The station's own interface, or the file's.
        let interface = station_cfg
            .interface
            .clone()
            .unwrap_or_else(|| cfg.interface.clone());
        rt.block_on(async {
            let bus =
                SocketCan::open(&interface, &receive_filters(&set)).map_err(|e| e.to_string())?;
            let bus = rheod::run::Buses::one(interface, bus);
            let opts = RunOptions {
                start: true,
                clock_from_first_frame: false,
                first_frame_lead: std::time::Duration::ZERO,
            };
            let stop = async {
                tokio::select! {
                    () = transport::shutdown_signal() => {}
                    () = done.notified() => {}
                }
            };
            rheod::run::run_stations(set, bus, opts, None, stop, &mut sink)
                .await
                .map_err(|e| e.to_string())
        })?;
        match sink.outcome {
            Some(rheo_core::record::CalibrationOutcome::Calibrated(cal)) => {
                let path = rheod::calibration_file::store(&data_dir, &cal).map_err(|e| e.to_string())?;
                (*cal, path)
            }
            Some(rheo_core::record::CalibrationOutcome::Failed(why)) => {
                return Err(format!("calibration failed: {why}"))
            }
            None => return Err("calibration stopped before its cycles were in (a fault or a signal); see the log above".into()),
        }
    };
    let line = serde_json::json!({"event": "calibrated", "path": path.display().to_string(), "calibration": cal});
    println!("{line}");
    Ok(())
}

/// `origin`'s problems, one per line, as `check-config` prints them.
fn problems_message(origin: &str, problems: &[rheod::service::check::Problem]) -> String {
    problems
        .iter()
        .map(|p| format!("{origin}: {p}"))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The file-system part of the validator (data directory, token file) for
/// `rheod run`, before anything opens.
fn environment_check(origin: &str, cfg: &RunConfig) -> Result<(), String> {
    let problems = rheod::service::check::environment_problems(cfg);
    if problems.is_empty() {
        Ok(())
    } else {
        Err(problems_message(origin, &problems))
    }
}

/// The config `rheod demo --http` runs when not given one.
#[cfg(feature = "sim")]
const DEMO_CONFIG: &str = include_str!("../../../deploy/rheod-sim.toml");
/// The scenes [`DEMO_CONFIG`]'s stations are tuned for: `demo --http`'s
/// defaults, and the scenes whose stations keep its tables.
#[cfg(feature = "sim")]
const DEMO_MARSH_SCENE: &str = "quick-oil";
/// See [`DEMO_MARSH_SCENE`].
#[cfg(feature = "sim")]
const DEMO_HELICAL_SCENE: &str = "quick-helical";
/// The rig a concentric station of a `--config` file runs on in the demo.
#[cfg(feature = "sim")]
const DEMO_CONCENTRIC_SCENE: &str = "concentric-oil";

/// `rheod demo --http ADDR`: the service — the same loop, store and
/// endpoints as `rheod run` — against the simulated rig on an in-process bus.
/// The config's stations (the helical ones build their duct tables here,
/// before the bus) and the one-thread runtime of the loop.
fn stations_and_runtime(
    cfg: &RunConfig,
) -> Result<(rheo_core::StationSet, tokio::runtime::Runtime), String> {
    let mut set = cfg
        .stations(std::time::Duration::ZERO)
        .map_err(|e| e.to_string())?;
    // Each Marsh station's calibration file (none or a bad one: its nominal
    // values, said in its records), and a calibration at start if configured.
    let data_dir = cfg.data_dir();
    for s in set.stations_mut() {
        if let rheo_core::multi::AnyStation::Marsh(m) = s {
            rheod::calibration_file::load_into(m, &data_dir);
            let c = m.config().calibration.clone();
            if c.at_start {
                let run = rheo_core::calibration::CalibrationRun::new(
                    m.config(),
                    c.fluid,
                    c.cycles,
                    now_utc(),
                );
                m.start_calibration(run);
            }
        }
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| format!("tokio runtime: {e}"))?;
    Ok((set, rt))
}

#[cfg(feature = "sim")]
fn service_demo(a: &cli::DemoArgs, http: &str) -> Result<(), String> {
    let speed = a.speed.unwrap_or(1.0);
    if let Some(e) = demo::http_speed_problem(speed) {
        return Err(e);
    }
    let mut cfg = match &a.config {
        Some(p) => RunConfig::load(p).map_err(|e| e.to_string())?,
        None => RunConfig::parse(DEMO_CONFIG).map_err(|e| e.to_string())?,
    };
    cfg.http.bind =
        rheo_core::config::file::bind::parse(http).map_err(|e| format!("--http: {e}"))?;
    cfg.data_dir = Some(
        a.data_dir
            .clone()
            .unwrap_or_else(|| std::env::temp_dir().join("rheod-demo")),
    );
    let marsh_scene = demo::load_scene(a.scene.as_deref().unwrap_or(DEMO_MARSH_SCENE))
        .map_err(|e| e.to_string())?;
    let helical_scene = demo::load_scene(a.helical_scene.as_deref().unwrap_or(DEMO_HELICAL_SCENE))
        .map_err(|e| e.to_string())?;
    // Each station kind needs its own rig: a helical scene under a Marsh
    // station would answer none of its commands.
    if marsh_scene.helical.is_some() {
        return Err(format!(
            "--scene {}: a helical-channel scene; the Marsh station needs a Marsh-funnel scene (give it with --helical-scene)",
            marsh_scene.name
        ));
    }
    if helical_scene.helical.is_none() {
        return Err(format!(
            "--helical-scene {}: a Marsh-funnel scene; the helical station needs a helical-channel scene (give it with --scene)",
            helical_scene.name
        ));
    }
    // The built-in config is tuned for quick-oil's and quick-helical's
    // rigs: another scene named on the command line brings its own rig
    // (another LS17 height, tube, channel), so its stations are configured
    // for it as `rheod demo --scene` does without --http. Otherwise the
    // reference rig's mud filled past quick-oil's high-high level 14.
    let own_marsh = a.config.is_none() && marsh_scene.name != DEMO_MARSH_SCENE;
    let own_helical = a.config.is_none() && helical_scene.name != DEMO_HELICAL_SCENE;
    if own_marsh {
        for m in &mut cfg.marsh {
            *m = rheo_core::StationConfig {
                name: std::mem::take(&mut m.name),
                interface: m.interface.take(),
                ..rheo_core::harness::station_config_for(&marsh_scene, m.slot)
            };
        }
    }
    if own_helical {
        for h in &mut cfg.helical {
            *h = rheo_core::helical::HelicalConfig {
                name: std::mem::take(&mut h.name),
                interface: h.interface.take(),
                ..rheo_core::harness::helical_config_for(&helical_scene, h.slot)
            };
        }
    }
    // The command line's values pass the same validator as the file's.
    let origin = match &a.config {
        Some(p) => p.display().to_string(),
        None => {
            let mut from = "the built-in demo config".to_string();
            for (own, scene) in [(own_marsh, &marsh_scene), (own_helical, &helical_scene)] {
                if own {
                    from += &format!(", a station configured for scene {}", scene.name);
                }
            }
            from
        }
    };
    let origin = origin.as_str();
    let mut problems = rheod::service::check::problems(&cfg);
    if problems.is_empty() {
        problems = rheod::service::check::environment_problems(&cfg);
    }
    if !problems.is_empty() {
        return Err(problems_message(origin, &problems));
    }
    let (set, mut rt) = stations_and_runtime(&cfg)?;
    if speed != 1.0 {
        // The loop's, the service's and the simulator's timers all run on
        // tokio's clock: paused, and moved on at `speed` times the wall
        // clock by `demo::pace_clock`.
        rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .start_paused(true)
            .build()
            .map_err(|e| format!("tokio runtime: {e}"))?;
    }
    rt.block_on(async {
        if speed != 1.0 {
            tokio::spawn(demo::pace_clock(speed));
        }
        // One in-process bus per interface of the config, as `rheod run`
        // opens one socket per interface.
        let interfaces = cfg.interfaces();
        let memory: Vec<transport::MemoryBus> =
            interfaces.iter().map(|_| transport::MemoryBus::new()).collect();
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let mut plants = Vec::new();
        // A concentric station in a --config file runs on the concentric
        // oil rig (the demo's built-in config has none).
        let concentric_scene =
            demo::load_scene(DEMO_CONCENTRIC_SCENE).map_err(|e| e.to_string())?;
        for (s, b) in set.stations().iter().zip(set.buses()) {
            let bus = &memory[b.index()];
            let scene = match s {
                rheo_core::multi::AnyStation::Marsh(_) => &marsh_scene,
                rheo_core::multi::AnyStation::Helical(_) => &helical_scene,
                rheo_core::multi::AnyStation::Concentric(_) => &concentric_scene,
            };
            // The simulated rig's own physics (its own duct solver for a
            // helical rig) is built here, before the stations start: the
            // demo's start-up includes it, `rheod run`'s does not.
            let built = std::time::Instant::now();
            let plant = device_sim::Plant::new(scene, &[s.slot()]);
            tracing::info!(station = %s.name(), scene = %scene.name, took_s = built.elapsed().as_secs_f64(), "simulated rig built");
            let ep = bus.endpoint(&[transport::Filter::slot(s.slot()), transport::Filter::NMT]);
            let mut stop = stop_rx.clone();
            plants.push(tokio::spawn(async move {
                device_sim::live::run_plant(
                    plant,
                    ep,
                    async move {
                        let _ = stop.changed().await;
                    },
                    || {},
                )
                .await
            }));
        }
        // A simulator task that ends before the demo stops it has died: the
        // demo stops (every station to its safe state) and says why, rather
        // than serve a /readyz of 200 over stations that can measure nothing.
        let mut died = None;
        let shutdown = async {
            tokio::select! {
                () = transport::shutdown_signal() => {}
                why = demo::first_plant_to_die(&mut plants) => {
                    tracing::error!(%why, "the simulated rig died");
                    died = Some(why);
                }
            }
        };
        let station_bus = rheod::run::Buses::new(
            interfaces
                .into_iter()
                .zip(&memory)
                .enumerate()
                .map(|(k, (interface, bus))| {
                    let filters =
                        rheod::run::receive_filters_on(&set, rheo_core::multi::BusId::new(k));
                    (interface, bus.endpoint(&filters))
                })
                .collect(),
        );
        let data_dir = cfg.data_dir();
        let summary = rheod::service::run_service(
            &cfg,
            set,
            station_bus,
            RunOptions {
                start: cfg.start,
                ..RunOptions::default()
            },
            shutdown,
            std::io::stdout(),
            |addr| {
                eprintln!(
                    "rheod demo: http://{addr}/ (data in {})",
                    data_dir.display()
                )
            },
        )
        .await?;
        let _ = stop_tx.send(true);
        for p in plants {
            let _ = p.await;
        }
        eprintln!(
            "rheod: stopped in the safe state; {} records, {} faults",
            summary.records, summary.faults
        );
        match died {
            Some(why) => Err(format!("{why}: the demo cannot go on")),
            None => Ok(()),
        }
    })
}

fn run(command: Command) -> Result<(), String> {
    match command {
        Command::Run(a) => {
            let replay = a.replay;
            let lead_s = a.replay_lead;
            if !(lead_s.is_finite() && (0.0..10.0).contains(&lead_s)) {
                return Err("--replay-lead must be 0 to 10 seconds".into());
            }
            let path = a.config.display().to_string();
            let path = path.as_str();
            let cfg = RunConfig::load(&a.config).map_err(|e| e.to_string())?;
            if !replay {
                // A replay writes no store and serves no HTTP.
                environment_check(path, &cfg)?;
            }
            let (set, rt) = stations_and_runtime(&cfg)?;
            rt.block_on(async {
                // One socket per interface, each filtered to its stations.
                let mut buses = Vec::new();
                for (k, interface) in cfg.interfaces().into_iter().enumerate() {
                    let filters =
                        rheod::run::receive_filters_on(&set, rheo_core::multi::BusId::new(k));
                    let bus = SocketCan::open(&interface, &filters).map_err(|e| e.to_string())?;
                    tracing::info!(%interface, stations = filters.len(), "on the bus");
                    buses.push((interface, bus));
                }
                let bus = rheod::run::Buses::new(buses);
                let opts = RunOptions {
                    start: cfg.start,
                    clock_from_first_frame: replay,
                    first_frame_lead: rheo_core::config::duration_s("--replay-lead", lead_s)
                        .map_err(|e| e.to_string())?,
                };
                let summary = if replay {
                    // A replay is an analysis of a recording, not the rig:
                    // its records go to stdout only, never into the rig's
                    // store or its HTTP and WITS0 outputs (and no commit
                    // holds up the replayed frames).
                    let stdout = std::io::stdout();
                    rheod::run::run_stations(
                        set,
                        bus,
                        opts,
                        None,
                        transport::shutdown_signal(),
                        &mut rheod::run::JsonLines::new(stdout.lock()),
                    )
                    .await
                    .map_err(|e| e.to_string())?
                } else {
                    rheod::service::run_service(
                        &cfg,
                        set,
                        bus,
                        opts,
                        transport::shutdown_signal(),
                        std::io::stdout(),
                        |_| {},
                    )
                    .await?
                };
                eprintln!(
                    "rheod: stopped in the safe state; {} records, {} faults; bus {:?}",
                    summary.records, summary.faults, summary.bus
                );
                Ok(())
            })
        }
        Command::CheckConfig(a) => {
            let path = a.file.display().to_string();
            let path = path.as_str();
            let text = std::fs::read_to_string(path).map_err(|e| format!("{path}: {e}"))?;
            // Every problem at once: the file system's too, whenever the
            // file parses.
            let checked = match rheod::service::check::check(&text) {
                Ok(cfg) => match rheod::service::check::environment_problems(&cfg) {
                    problems if problems.is_empty() => Ok(cfg),
                    problems => Err(problems),
                },
                Err(mut problems) => {
                    if let Ok(cfg) = toml::from_str::<RunConfig>(&text) {
                        for p in rheod::service::check::environment_problems(&cfg) {
                            if !problems.contains(&p) {
                                problems.push(p);
                            }
                        }
                    }
                    Err(problems)
                }
            };
            match checked {
                Ok(cfg) => {
                    println!(
                        "{path}: ok — interface {}, {} Marsh, {} helical and {} concentric station(s), HTTP {}, data in {}{}{}",
                        cfg.interfaces().join(" + "),
                        cfg.marsh.len(),
                        cfg.helical.len(),
                        cfg.concentric.len(),
                        rheo_core::config::file::bind::text(cfg.http.bind),
                        cfg.data_dir().display(),
                        cfg.wits.as_ref().map_or(String::new(), |w| format!(", WITS0 on {} at {} Bd", w.port, w.baud)),
                        cfg.mqtt.as_ref().map_or(String::new(), |m| format!(
                            ", MQTT to {} as spBv1.0/{}/…/{}",
                            m.url.as_ref().map_or_else(String::new, ToString::to_string),
                            m.group_id,
                            m.edge_node_id
                        )),
                    );
                    Ok(())
                }
                Err(problems) => {
                    for p in &problems {
                        eprintln!("{path}: {p}");
                    }
                    Err(format!("{path}: {} problem(s)", problems.len()))
                }
            }
        }
        #[cfg(feature = "sim")]
        Command::Demo(a) if a.http.is_some() => {
            let http = a.http.clone().unwrap_or_default();
            service_demo(&a, &http)
        }
        #[cfg(feature = "sim")]
        Command::Demo(a) => {
            let scene = a
                .scene
                .clone()
                .ok_or("demo needs --scene NAME|FILE (or --http ADDR)")?;
            let opts = DemoOptions {
                scene,
                cycles: a.cycles,
                speed: a.speed.unwrap_or(0.0),
                seed: a.seed,
                stations: a.stations,
                stagger_s: a.stagger,
                period_s: a.period,
            };
            if let Some(e) = demo::speed_problem(opts.speed) {
                return Err(e);
            }
            if !(1..=4).contains(&opts.stations) {
                return Err("--stations must be 1 to 4".into());
            }
            // The stations' start delays are multiples of it, each bounded
            // by the config's limit on durations.
            let stagger_max_s =
                rheo_core::config::DURATION_MAX_S / f64::from(opts.stations.max(2) - 1);
            if !(opts.stagger_s.is_finite() && (0.0..=stagger_max_s).contains(&opts.stagger_s)) {
                return Err(format!(
                    "--stagger must be 0 to {stagger_max_s} seconds with {} station(s)",
                    opts.stations
                ));
            }
            // The config's own bound on `cycle_period_s`, named as the flag.
            if let Some(e) = opts
                .period_s
                .and_then(|p| rheo_core::config::duration_problem("--period", p, false))
            {
                return Err(format!("{}: {}", e.field, e.reason));
            }
            let stdout = std::io::stdout();
            let data_dir = a.data_dir.as_deref();
            demo::run_in(&opts, data_dir, &mut stdout.lock()).map_err(|e| e.to_string())
        }
        // main runs it, for its exit status of three values; here it
        // can only say whether it failed.
        Command::Decode(a) => match decode_main(&a) {
            c if c == ExitCode::SUCCESS => Ok(()),
            _ => Err(format!("{}: not every line decoded", a.input)),
        },
        Command::Calibrate(a) => calibrate(a),
        Command::Analyze(cli::Analyze::Helical(a)) => {
            let channel = rheo_core::helical_fit::Channel {
                height_m: a.height,
                width_m: a.width,
                length_m: a.length,
                second_length_m: a.second_length,
            };
            for (name, v) in [
                ("--height", channel.height_m),
                ("--width", channel.width_m),
                ("--length", channel.length_m),
            ] {
                if !(v.is_finite() && v > 0.0) {
                    return Err(format!("{name} must be a positive number"));
                }
            }
            let density = a.density;
            let path = a.input.display().to_string();
            let path = path.as_str();
            let text = read_input(&a.input)?;
            let points = analyze::parse_helical_csv(path, &text).map_err(|e| e.to_string())?;
            let table = rheo_core::duct::table(channel.alpha()).map_err(|e| e.to_string())?;
            let opts = rheo_core::helical_fit::FitOptions {
                density_kg_m3: density,
                ..Default::default()
            };
            let fit = rheo_core::helical_fit::fit(&channel, &points, &table, &opts)
                .map_err(|e| e.to_string())?;
            let mut v = serde_json::to_value(&fit).map_err(|e| e.to_string())?;
            if let Some(o) = v.as_object_mut() {
                // The names beside the fit's own.
                o.insert("consistency_m_std".into(), fit.consistency_m_std.into());
            }
            println!("{v}");
            Ok(())
        }
        Command::Model(cli::Model::Helical(a)) => {
            let (h, w, n, m, g) = (a.height, a.width, a.n, a.consistency, a.gradient);
            for (name, v) in [
                ("--height", h),
                ("--width", w),
                ("--consistency", m),
                ("--gradient", g),
            ] {
                if !(v.is_finite() && v > 0.0) {
                    return Err(format!("{name} must be a positive number"));
                }
            }
            let (short, long) = (h.min(w), h.max(w));
            if let Some(tau) = a.yield_stress {
                if !(tau.is_finite() && tau >= 0.0) {
                    return Err("--yield-stress must be 0 or a positive number (Pa)".into());
                }
                let alpha = short / long;
                let y = tau / (g * short);
                let critical = rheo_core::duct_hb::critical_yield_number(alpha);
                let est = rheo_core::duct_hb::flux_hb(
                    n,
                    alpha,
                    y,
                    rheo_core::duct_hb::HbSolverOptions::default(),
                )
                .map_err(|e| format!("Herschel–Bulkley duct flux (yield number {y:.4}, critical {critical:.4}): {e}"))?;
                let flow = short.powi(3) * (g * short / m).powf(1.0 / n) * est.flux;
                let out = serde_json::json!({
                    "flow_m3_s": flow,
                    "flow_rel_error": est.rel_error,
                    "dimensionless_flux": est.flux,
                    "aspect_ratio": alpha,
                    "yield_number": y,
                    "critical_yield_number": critical,
                    "no_flow": est.no_flow,
                    "critical_gradient_pa_m": tau / (short * critical),
                    "mean_velocity_m_s": flow / (h * w),
                });
                println!("{out}");
                return Ok(());
            }
            let est =
                rheo_core::duct::flux(n, short / long, rheo_core::duct::SolverOptions::default())
                    .map_err(|e| e.to_string())?;
            let flow = short.powi(3) * (g * short / m).powf(1.0 / n) * est.flux;
            let out = serde_json::json!({
                "flow_m3_s": flow,
                "flow_rel_error": est.rel_error,
                "dimensionless_flux": est.flux,
                "aspect_ratio": short / long,
                "observed_order": est.observed_order,
                "mean_velocity_m_s": flow / (h * w),
            });
            println!("{out}");
            Ok(())
        }
        Command::Analyze(cli::Analyze::Profile(a)) => {
            use rheo_core::profile_fit::{Geometry, ProfileSetup};
            // clap's groups make one of each pair present.
            let geometry = match (a.geometry, a.width, a.diameter) {
                (cli::ProfileGeometry::Slot, Some(width_m), None) => Geometry::Slot { width_m },
                (cli::ProfileGeometry::Pipe, None, Some(diameter_m)) => {
                    Geometry::Pipe { diameter_m }
                }
                (cli::ProfileGeometry::Slot, _, _) => {
                    return Err(
                        "--geometry slot takes --width (wall to wall, m), not --diameter".into(),
                    )
                }
                (cli::ProfileGeometry::Pipe, _, _) => {
                    return Err("--geometry pipe takes --diameter (m), not --width".into())
                }
            };
            let gradient = a.dp_per_m.or(a.body_force).unwrap_or(f64::NAN);
            let setup = ProfileSetup {
                wall_band_fraction: a.wall_band,
                outlier_z: a.outlier_z,
                ..ProfileSetup::new(geometry, gradient)
            };
            let path = a.input.display().to_string();
            let text = read_input(&a.input)?;
            let points = analyze::parse_profile_csv(&path, &text).map_err(|e| e.to_string())?;
            let out = rheo_core::profile_fit::analyse(&points, &setup)
                .map_err(|e| format!("{path}: {e}"))?;
            println!(
                "{}",
                serde_json::to_string(&out).map_err(|e| e.to_string())?
            );
            Ok(())
        }
        Command::Analyze(cli::Analyze::Poiseuille(a)) => {
            let (d, l, rho) = (a.diameter, a.length, a.density);
            let path = a.input.display().to_string();
            let path = path.as_str();
            let text = read_input(&a.input)?;
            let steps = analyze::parse_csv(path, &text).map_err(|e| e.to_string())?;
            let a = analyze::poiseuille(&steps, d, l, rho).map_err(|e| e.to_string())?;
            println!("{}", serde_json::to_string(&a).map_err(|e| e.to_string())?);
            Ok(())
        }
        Command::Completions(a) => {
            let stdout = std::io::stdout();
            let mut out = stdout.lock();
            cli::completions(a.shell, &mut out);
            out.flush().map_err(|e| format!("writing stdout: {e}"))
        }
        Command::Man => {
            let stdout = std::io::stdout();
            let mut out = stdout.lock();
            cli::man(&mut out)
                .and_then(|()| out.flush())
                .map_err(|e| format!("writing stdout: {e}"))
        }
    }
}

/// An analysis' input file, or an error naming it.
fn read_input(path: &Path) -> Result<String, String> {
    std::fs::read_to_string(path).map_err(|source| {
        analyze::AnalyzeError::Io {
            path: path.display().to_string(),
            source,
        }
        .to_string()
    })
}
