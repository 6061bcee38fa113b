//! `rheod calibrate`: run one station on a reference fluid until its
//! calibration cycles are in, store the result, say it. Against the
//! simulated rig in one process (`--scene`, the deterministic harness as in
//! `rheod demo`); on the rig, the same station mode runs inside `rheod run`
//! (`calibration.at_start`, or `POST /stations/{name}/calibrate`), whose
//! service stores the file (`service::sink`).
//!
//! The fit is `calibration`'s, the file `calibration_file`'s; this module
//! holds the run and its options.

use rheo_core::calibration::{Calibration, CalibrationRun, ReferenceFluid};
use rheo_core::harness::{Event, Harness};
use rheo_core::multi::{AnyStation, StationSet};
use rheo_core::record::CalibrationOutcome;
use rheo_core::station::{OperatorCommand, Station};
use std::path::PathBuf;
use std::time::Duration;

/// Why a calibration run gave no calibration.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    /// The scene could not be loaded or the station built.
    #[error(transparent)]
    Demo(#[from] crate::demo::DemoError),
    /// The station's configuration is not valid.
    #[error(transparent)]
    Config(#[from] rheo_core::config::ConfigError),
    /// The calibration cannot be run as asked.
    #[error(transparent)]
    Request(#[from] rheo_core::calibration::RequestError),
    /// An option is out of range or missing.
    #[error("{0}")]
    Option(String),
    /// The station faulted before its cycles were in.
    #[error("station {station} faulted during the calibration: {why}")]
    Faulted {
        /// The station.
        station: String,
        /// The fault.
        why: String,
    },
    /// Not enough cycles within the simulated time limit.
    #[error("the calibration did not finish within {sim_s:.0} s of simulated time")]
    TimedOut {
        /// Simulated time spent.
        sim_s: f64,
    },
    /// The fit failed.
    #[error("calibration failed: {0}")]
    Fit(String),
    /// The file could not be written.
    #[error(transparent)]
    File(#[from] crate::calibration_file::CalibrationFileError),
}

/// Options of `rheod calibrate --scene`.
#[derive(Debug, Clone)]
pub struct SceneCalibration {
    /// Scene name or TOML path.
    pub scene: String,
    /// Override the scene's seed.
    pub seed: Option<u64>,
    /// Reference fluid (default: the station's `calibration.fluid`).
    pub fluid: Option<ReferenceFluid>,
    /// Cycles (default: the station's `calibration.cycles`).
    pub cycles: Option<u32>,
    /// Certified oil viscosity (Pa·s) at `oil_reference_temperature_c`.
    pub oil_viscosity_pa_s: Option<f64>,
    /// Data directory the file goes to.
    pub data_dir: PathBuf,
    /// The shell's timestamp of the calibration (RFC 3339).
    pub at: String,
}

/// Run the station of `opts.scene` (slot 0, as `rheod demo` configures it)
/// in calibration mode on the simulated rig, store the result under
/// `opts.data_dir` and return it with the file's path.
pub fn calibrate_scene(opts: &SceneCalibration) -> Result<(Calibration, PathBuf), CalibrateError> {
    let mut scene = crate::demo::load_scene(&opts.scene)?;
    if let Some(seed) = opts.seed {
        scene.seed = seed;
    }
    if scene.helical.is_some() {
        return Err(CalibrateError::Option(
            "calibration is for the Marsh-funnel station's tube; this scene is a helical station"
                .into(),
        ));
    }
    let base = rheo_core::harness::station_config_for(&scene, 0);
    let (cfg, fluid, cycles) =
        rheo_core::calibration::configure(base, opts.fluid, opts.cycles, opts.oil_viscosity_pa_s)?;
    let cal = run_calibration(&scene, cfg, fluid, cycles, opts.at.clone())?;
    let path = crate::calibration_file::store(&opts.data_dir, &cal)?;
    Ok((cal, path))
}

/// Run the station configured as `cfg` in calibration mode (`cycles` on
/// `fluid`) against the simulated rig of `scene` until its calibration is
/// fitted (`at`: the shell's timestamp). Stores nothing.
pub fn run_calibration(
    scene: &device_sim::Scene,
    cfg: rheo_core::config::StationConfig,
    fluid: ReferenceFluid,
    cycles: u32,
    at: String,
) -> Result<Calibration, CalibrateError> {
    let name = cfg.name.clone();
    let run = CalibrationRun::new(&cfg, fluid, cycles, at);
    let mut station = Station::new(cfg, Duration::ZERO)?;
    station.start_calibration(run);
    let set = StationSet::from_stations(vec![AnyStation::Marsh(Box::new(station))])?;
    let mut h = Harness::with_stations(scene, set)?;
    h.command(OperatorCommand::Start);
    let limit = Duration::from_secs(900u64.saturating_mul(u64::from(cycles) + 1));
    let mut outcome = None;
    let mut fault = None;
    h.run_until_event(limit, |e| match e {
        Event::Record(r) if r.calibration_result.is_some() => {
            outcome = r.calibration_result.clone();
            true
        }
        Event::Fault(f) => {
            fault = Some(f.message.clone());
            true
        }
        _ => false,
    });
    if let Some(why) = fault {
        return Err(CalibrateError::Faulted { station: name, why });
    }
    match outcome {
        Some(CalibrationOutcome::Calibrated(cal)) => Ok(*cal),
        Some(CalibrationOutcome::Failed(why)) => Err(CalibrateError::Fit(why)),
        None => Err(CalibrateError::TimedOut {
            sim_s: h.now().as_secs_f64(),
        }),
    }
}
