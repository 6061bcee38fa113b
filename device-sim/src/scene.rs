//! Scenes: a simulated situation — the fluid, the rig, the instruments' noise and
//! the faults — read from TOML. Built-in scenes live in `device-sim/scenes/`.
//!
//! Per DEVICES.md §4 a scene models only what changes what the sensors read:
//! mass balance, tube-flow laws, first-order lags, noise, quantisation and the
//! faults under test. Each extra effect (suspended solids, gas carried past the
//! separator, line-pressure pulsation) is off unless the scene switches it on.
//!
//! # Temperature (issue 15)
//!
//! `[temperature]` is the flowline temperature over sim time (keys
//! `start_c` = 25, `drift_c_per_h` = 0, `drift_duration_s` = for ever,
//! `swing_amplitude_c` = 0, `swing_period_s` = 600), read by temperature
//! transmitters TT26 and HTT10. `[fluid.temperature]` says how the fluid
//! follows it, about the values `[fluid]` states at `reference_c` (= 25):
//! `viscosity_activation_j_mol` (Arrhenius) or `viscosity_exponent_1_c` for
//! `η`/`K`, `yield_stress_activation_j_mol` or `yield_stress_exponent_1_c`
//! for `τy`, `flow_behaviour_n_per_c`, `density_expansion_1_c`; none of them,
//! no dependence. `[fluid] model = "water"` takes no viscosity or density:
//! both come from the water formulation at the flowline temperature. The
//! laws and their sources: [`crate::thermal`]. [`Scene::fluid`] is the fluid
//! at the start temperature; [`Scene::fluid_at`] the fluid at a later time.

use crate::concentric_rig::ConcentricSpec;
use crate::fault::{Fault, FaultSpec};
use crate::fluid::{Fluid, Rheology, Suspension, Thixotropy, Tube};
use crate::helical::HelicalSpec;
use crate::thermal::{self, TemperatureLaw, TemperatureLawSpec, TemperatureProgram};
use protocol::{Component, ComponentKind};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

/// The built-in scenes: (name, TOML text), one per file `scenes/NAME.toml`,
/// registered by `build.rs` (a new scene is a file) in its order: by family
/// (helical, water, oil, muds, quick, fault, load), then by name. The
/// `fault-…` scenes are the fault matrix (docs/faults.md): the `oil` scene
/// with one fault each.
pub const BUILTIN: &[(&str, &str)] = include!(concat!(env!("OUT_DIR"), "/builtin_scenes.rs"));

/// `base = "NAME"`: the scene is the built-in scene NAME with this file's
/// tables laid over it (tables merge key by key; any other value, arrays
/// included, replaces). One level: a base cannot have a base.
fn with_base(origin: &str, text: &str) -> Result<toml::Table, SceneError> {
    let parse = |name: &str, t: &str| {
        t.parse::<toml::Table>().map_err(|e| SceneError::Parse {
            name: name.to_string(),
            message: e.to_string(),
        })
    };
    let mut over = parse(origin, text)?;
    let Some(base) = over.remove("base") else {
        return Ok(over);
    };
    let invalid = |message: String| SceneError::Invalid {
        name: origin.to_string(),
        message,
    };
    let name = base
        .as_str()
        .ok_or_else(|| invalid("base must name a built-in scene".into()))?;
    let (_, base_text) = BUILTIN
        .iter()
        .find(|(n, _)| *n == name)
        .ok_or_else(|| invalid(format!("base {name:?} is not a built-in scene")))?;
    let mut merged = parse(name, base_text)?;
    if merged.contains_key("base") {
        return Err(invalid(format!("base {name:?} has a base itself")));
    }
    fn merge(into: &mut toml::Table, from: toml::Table) {
        for (k, v) in from {
            match (into.get_mut(&k), v) {
                (Some(toml::Value::Table(a)), toml::Value::Table(b)) => merge(a, b),
                (_, v) => {
                    into.insert(k, v);
                }
            }
        }
    }
    merge(&mut merged, over);
    Ok(merged)
}

/// Why a scene could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// Neither a built-in name nor a readable file.
    #[error("no built-in scene {name:?} and no such file ({source}); built-in scenes: {builtins}")]
    NotFound {
        /// What was asked for.
        name: String,
        /// The file error.
        source: std::io::Error,
        /// The names that exist.
        builtins: String,
    },
    /// Not valid TOML, or fields of the wrong type or unknown.
    #[error("scene {name}: {message}")]
    Parse {
        /// Scene name or path.
        name: String,
        /// The TOML error.
        message: String,
    },
    /// Valid TOML with values that make no physical sense.
    #[error("scene {name}: {message}")]
    Invalid {
        /// Scene name or path.
        name: String,
        /// What is wrong.
        message: String,
    },
}

/// Which rheological model a `[fluid]` table describes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FluidModel {
    /// `viscosity_pa_s`.
    Newtonian,
    /// `consistency_k_pa_sn`, `flow_behaviour_n`.
    PowerLaw,
    /// `yield_stress_pa`, `consistency_k_pa_sn`, `flow_behaviour_n`.
    HerschelBulkley,
    /// Water: no parameters; viscosity (IAPWS 2008) and density (Kell 1975)
    /// at the flowline temperature ([`crate::thermal`]).
    Water,
}

/// `[fluid]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FluidSpec {
    /// Rheological model.
    pub model: FluidModel,
    /// Density of the carrier fluid (none for water).
    #[serde(default)]
    pub density_kg_m3: Option<f64>,
    /// Newtonian viscosity.
    pub viscosity_pa_s: Option<f64>,
    /// Power-law / HB consistency.
    pub consistency_k_pa_sn: Option<f64>,
    /// Power-law / HB index.
    pub flow_behaviour_n: Option<f64>,
    /// HB yield stress (with `thixotropy`: the fully broken-down `τy0`).
    pub yield_stress_pa: Option<f64>,
    /// `[fluid.temperature]`: how the parameters follow the temperature.
    pub temperature: Option<TemperatureLawSpec>,
    /// `[fluid.thixotropy]`: structural kinetics (Herschel–Bulkley only;
    /// see [`Thixotropy`]). The Marsh tube keeps the structure; a helical
    /// rig sees the broken-down base.
    pub thixotropy: Option<Thixotropy>,
}

/// `[gas]`: gas carried past separator 2 into the sample. Bubbles add volume
/// but no mass (density reads low until they escape), raise the tube viscosity
/// by `(1 + φ)` (Taylor, small bubbles), and escape from the tank with a time
/// constant, so the level falls while the mass stays.
#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GasCarryOver {
    /// Gas volume fraction `φ` of the fill flow.
    pub void_fraction: f64,
    /// Time constant of bubbles leaving the tank.
    pub escape_time_s: f64,
}

/// `[rig]`: geometry and plant constants of Fig. 2.1.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RigSpec {
    /// Measuring tube inner diameter `d`.
    pub tube_diameter_m: f64,
    /// Measuring tube length `l` between gauges 8 and 11.
    pub tube_length_m: f64,
    /// Loss coefficient of the tube inlet's shape, `K_inlet ρ v̄²/2`, on top
    /// of the flat-inlet developing flow and the exit kinetic energy that the
    /// sim computes itself (`crate::fluid`, "End losses"): 0 for a
    /// well-rounded entry (the default), up to 0.5 for a square-edged one.
    /// The station does not know it; it has to calibrate it.
    pub inlet_loss_k: f64,
    /// Tank 15 cross-section (cylindrical tank).
    pub tank_area_m2: f64,
    /// Tank 15 height.
    pub tank_height_m: f64,
    /// Level of low-level sensor 18.
    pub low_level_m: f64,
    /// Level of high-level sensor 17.
    pub high_level_m: f64,
    /// Liquid level at the start of the simulation.
    pub initial_level_m: f64,
    /// Return line (valve 21 to outlet 24) resistance, linear.
    pub return_resistance_pa_s_m3: f64,
    /// Compressor 12 delivery at zero back-pressure, as gas amount `p·V` per s.
    pub compressor_delivery_pa_m3_s: f64,
    /// Compressor 12 delivery falls linearly to zero at this gauge pressure.
    pub compressor_max_pressure_pa: f64,
    /// Deflation valve 16 conductance: vent flow `C (p − p_atm)`.
    pub vent_conductance_m3_s: f64,
    /// Control valve 7 first-order lag.
    pub cv7_lag_s: f64,
    /// Travel time of valves 6, 10, 13, 21.
    pub valve_travel_s: f64,
    /// Travel time of deflation valve 16.
    pub deflation_valve_travel_s: f64,
    /// Atmospheric pressure (absolute).
    pub atmospheric_pa: f64,
    /// The actuator nodes' communication watchdog: with no command from the
    /// station for this long (the station refreshes every second), valves
    /// 6, 10, 13 and 21 close, 16 opens, compressor 12 stops and control valve
    /// 7 goes to zero (helical: valve 8 fully open) — the de-energised, safe
    /// state of a rig whose bus is gone. 0 turns it off.
    pub command_watchdog_s: f64,
}

impl Default for RigSpec {
    fn default() -> Self {
        RigSpec {
            tube_diameter_m: 0.004,
            tube_length_m: 2.0,
            inlet_loss_k: 0.0,
            tank_area_m2: 5.0e-3,
            tank_height_m: 0.30,
            low_level_m: 0.03,
            high_level_m: 0.12,
            initial_level_m: 0.025,
            return_resistance_pa_s_m3: 6.0e8,
            compressor_delivery_pa_m3_s: 60.0,
            compressor_max_pressure_pa: 800e3,
            vent_conductance_m3_s: 1.5e-3,
            cv7_lag_s: 0.5,
            valve_travel_s: 1.0,
            deflation_valve_travel_s: 0.5,
            atmospheric_pa: 101_325.0,
            command_watchdog_s: 3.0,
        }
    }
}

impl RigSpec {
    /// The measuring tube.
    pub fn tube(&self) -> Tube {
        Tube {
            diameter_m: self.tube_diameter_m,
            length_m: self.tube_length_m,
            inlet_loss_k: self.inlet_loss_k,
        }
    }
}

/// `[line]`: the main pipeline at the tee.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LineSpec {
    /// Mean gauge pressure of the main line.
    pub pressure_pa: f64,
    /// Amplitude of mud-pump pulsation (0: off).
    pub pulsation_pa: f64,
    /// Period of the pulsation.
    pub pulsation_period_s: f64,
    /// Gas flow that separator 2 removes, read by gas meter 3.
    pub separated_gas_m3_s: f64,
}

impl Default for LineSpec {
    fn default() -> Self {
        LineSpec {
            pressure_pa: 300e3,
            pulsation_pa: 0.0,
            pulsation_period_s: 1.0,
            separated_gas_m3_s: 2e-5,
        }
    }
}

/// `[station]`: what the operator sets on the station for this rig and fluid
/// (the sim does not read it; `rheod demo` does).
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct StationHint {
    /// Control-valve-7 pressure steps of the fill.
    pub fill_steps_pa: Vec<f64>,
    /// Setpoint for the rest of the fill once the steps are measured.
    pub fill_finish_pa: Option<f64>,
    /// Helical station: control valve 8 openings of the flow sweep.
    pub sweep_openings_pct: Vec<f64>,
    /// Concentric station: CM1's speeds of the speed sweep, rad/s.
    pub speeds_rad_s: Vec<f64>,
    /// Concentric station: CCV6's openings of the flow sweep, %.
    pub flow_openings_pct: Vec<f64>,
    /// The tube diameter the operator believes (the station's nominal
    /// value); `[rig] tube_diameter_m` (the truth) when absent.
    pub tube_diameter_m: Option<f64>,
    /// The tube length the operator measured; `[rig]`'s when absent.
    pub tube_length_m: Option<f64>,
    /// The station's entrance coefficient `k_entrance` (the station's default
    /// when absent).
    pub k_entrance: Option<f64>,
    /// Its standard uncertainty.
    pub k_entrance_std: Option<f64>,
}

/// `[instruments.TAG]`: overrides for one instrument (`PG8`, `FM9`, …).
#[derive(Debug, Clone, Copy, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct InstrumentSpec {
    /// Absolute noise standard deviation, in the reading's unit.
    pub noise_std: Option<f64>,
    /// Noise standard deviation relative to the reading.
    pub noise_rel: Option<f64>,
    /// Quantisation step of the transmitter.
    pub resolution: Option<f64>,
    /// Additive bias.
    pub offset: Option<f64>,
    /// Relative gain error (reading = (1 + gain_error) · true).
    pub gain_error: Option<f64>,
    /// Standard deviation from which `[calibration] random = true` draws the gain error.
    pub gain_error_std: Option<f64>,
    /// First-order lag of the sensing element.
    pub lag_s: Option<f64>,
    /// TPDO period.
    pub period_ms: Option<u64>,
    /// Heartbeat period.
    pub heartbeat_ms: Option<u64>,
}

/// Resolved parameters of one instrument.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InstrumentParams {
    /// Absolute noise std.
    pub noise_std: f64,
    /// Relative noise std.
    pub noise_rel: f64,
    /// Quantisation step (0: none beyond the wire's).
    pub resolution: f64,
    /// Additive bias.
    pub offset: f64,
    /// Relative gain error.
    pub gain_error: f64,
    /// Std of a randomly drawn gain error.
    pub gain_error_std: f64,
    /// First-order lag (0: none).
    pub lag_s: f64,
    /// TPDO period.
    pub period_ms: u64,
    /// Heartbeat period.
    pub heartbeat_ms: u64,
}

impl InstrumentParams {
    /// Defaults for a component: a good industrial transmitter of its kind.
    pub fn default_for(component: Component) -> Self {
        let base = InstrumentParams {
            noise_std: 0.0,
            noise_rel: 0.0,
            resolution: 0.0,
            offset: 0.0,
            gain_error: 0.0,
            gain_error_std: 0.0,
            lag_s: 0.0,
            period_ms: 200,
            heartbeat_ms: 1000,
        };
        match component.kind() {
            ComponentKind::PressureGauge => InstrumentParams {
                noise_std: 5.0,
                resolution: 1.0,
                gain_error_std: 5e-4,
                lag_s: 0.05,
                period_ms: 100,
                ..base
            },
            ComponentKind::FlowMeter => InstrumentParams {
                noise_std: 2e-9,
                noise_rel: 2e-3,
                resolution: 1e-9,
                gain_error_std: 2e-3,
                lag_s: 0.3,
                period_ms: 100,
                ..base
            },
            ComponentKind::GasMeter => InstrumentParams {
                noise_rel: 0.01,
                resolution: 1e-8,
                period_ms: 500,
                ..base
            },
            ComponentKind::LevelTransmitter => InstrumentParams {
                noise_std: 1e-4,
                resolution: 1e-5,
                gain_error_std: 1e-3,
                lag_s: 0.2,
                period_ms: 100,
                ..base
            },
            ComponentKind::StrainGauge => InstrumentParams {
                noise_std: 2e-4,
                resolution: 1e-5,
                gain_error_std: 5e-4,
                lag_s: 0.5,
                period_ms: 100,
                ..base
            },
            ComponentKind::LevelSwitch => InstrumentParams {
                period_ms: 100,
                ..base
            },
            // An encoder on the motor shaft: a few 10⁻⁴ of the speed.
            ComponentKind::MotorDrive => InstrumentParams {
                noise_rel: 2e-4,
                resolution: 1e-4,
                period_ms: 100,
                ..base
            },
            // A rotary strain-gauge transducer: 0.2 % of the reading and
            // 2 µN·m of noise, a short lag.
            ComponentKind::TorqueTransducer => InstrumentParams {
                noise_std: 2e-6,
                noise_rel: 2e-3,
                resolution: 1e-7,
                gain_error_std: 1e-3,
                lag_s: 0.05,
                period_ms: 100,
                ..base
            },
            // A Pt100 (IEC 60751 class A: ±(0.15 + 0.002 |t|) °C) in a
            // thermowell: seconds of lag, a few hundredths of noise.
            ComponentKind::TemperatureTransmitter => InstrumentParams {
                noise_std: 0.05,
                resolution: 0.01,
                gain_error_std: 1e-3,
                lag_s: 4.0,
                period_ms: 500,
                ..base
            },
            _ => base,
        }
    }

    fn with(mut self, o: &InstrumentSpec) -> Self {
        self.noise_std = o.noise_std.unwrap_or(self.noise_std);
        self.noise_rel = o.noise_rel.unwrap_or(self.noise_rel);
        self.resolution = o.resolution.unwrap_or(self.resolution);
        self.offset = o.offset.unwrap_or(self.offset);
        self.gain_error = o.gain_error.unwrap_or(self.gain_error);
        self.gain_error_std = o.gain_error_std.unwrap_or(self.gain_error_std);
        self.lag_s = o.lag_s.unwrap_or(self.lag_s);
        self.period_ms = o.period_ms.unwrap_or(self.period_ms);
        self.heartbeat_ms = o.heartbeat_ms.unwrap_or(self.heartbeat_ms);
        self
    }
}

/// `[calibration]`.
#[derive(Debug, Clone, Copy, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationSpec {
    /// Draw every instrument's gain error from `N(0, gain_error_std)` with the
    /// scene seed, instead of using the fixed `gain_error` values.
    pub random: bool,
    /// With `random`: the rig's inlet coefficient is drawn from
    /// `N([rig] inlet_loss_k, inlet_loss_k_std)` too (a real rig's entrance
    /// loss is only known to its calibration; 0: exact). The draw may go
    /// below 0, to −0.5 at most: it stands for the whole entrance total, and
    /// the published `K(∞)` itself spreads over 1.16–1.33.
    pub inlet_loss_k_std: f64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct SceneFile {
    name: String,
    #[serde(default)]
    description: String,
    #[serde(default = "default_seed")]
    seed: u64,
    fluid: FluidSpec,
    #[serde(default)]
    temperature: TemperatureProgram,
    suspension: Option<Suspension>,
    gas: Option<GasCarryOver>,
    #[serde(default)]
    rig: RigSpec,
    helical: Option<HelicalSpec>,
    concentric: Option<ConcentricSpec>,
    #[serde(default)]
    line: LineSpec,
    #[serde(default)]
    station: StationHint,
    #[serde(default)]
    instruments: BTreeMap<String, InstrumentSpec>,
    #[serde(default)]
    calibration: CalibrationSpec,
    #[serde(default)]
    faults: Vec<FaultSpec>,
}

fn default_seed() -> u64 {
    1
}

/// A validated scene.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Scene name.
    pub name: String,
    /// What it shows.
    pub description: String,
    /// Noise seed.
    pub seed: u64,
    /// The fluid as the rig sees it (suspension applied), at the flowline
    /// temperature of sim time zero; [`Scene::fluid_at`] for later times.
    pub fluid: Fluid,
    /// `[temperature]`: the flowline temperature over sim time. `fluid` is
    /// the fluid at this program's start: a test that changes the start
    /// here changes `fluid` too, or the two disagree.
    pub temperature: TemperatureProgram,
    /// How the fluid follows the temperature (none: it does not).
    pub fluid_temperature: Option<TemperatureLaw>,
    /// Gas carried past the separator, if switched on.
    pub gas: Option<GasCarryOver>,
    /// Rig constants.
    pub rig: RigSpec,
    /// A helical-channel rig instead of the Marsh rig (Fig. 2.9).
    pub helical: Option<HelicalSpec>,
    /// A concentric-cylinder rig instead of the Marsh rig (Fig. 2.2/2.3).
    pub concentric: Option<ConcentricSpec>,
    /// Main line.
    pub line: LineSpec,
    /// Operator settings for `rheod demo`.
    pub station: StationHint,
    /// Instrument parameters, per component.
    pub instruments: BTreeMap<Component, InstrumentParams>,
    /// Calibration mode.
    pub calibration: CalibrationSpec,
    /// Faults to inject.
    pub faults: Vec<Fault>,
}

impl Scene {
    /// A built-in scene by name, or else a TOML file by path.
    pub fn load(name_or_path: &str) -> Result<Scene, SceneError> {
        if let Some((_, text)) = BUILTIN.iter().find(|(n, _)| *n == name_or_path) {
            return Scene::from_toml(name_or_path, text);
        }
        match std::fs::read_to_string(Path::new(name_or_path)) {
            Ok(text) => Scene::from_toml(name_or_path, &text),
            Err(source) => Err(SceneError::NotFound {
                name: name_or_path.to_string(),
                source,
                builtins: BUILTIN
                    .iter()
                    .map(|(n, _)| *n)
                    .collect::<Vec<_>>()
                    .join(", "),
            }),
        }
    }

    /// The true flowline temperature at sim time `t_s`.
    pub fn temperature_c(&self, t_s: f64) -> f64 {
        self.temperature.temperature_c(t_s)
    }

    /// The fluid at the flowline temperature of sim time `t_s`: [`Scene::fluid`]
    /// moved from the start temperature by the fluid's law (the same fluid
    /// without one).
    pub fn fluid_at(&self, t_s: f64) -> Fluid {
        thermal::fluid_at(
            &self.fluid,
            &self.temperature,
            self.fluid_temperature.as_ref(),
            t_s,
        )
    }

    /// The fluid at flowline temperature `temperature_c` (the truth of a
    /// record that states its temperature): [`Scene::fluid`] moved from the
    /// start temperature by the fluid's law (the same fluid without one).
    pub fn fluid_at_temperature(&self, temperature_c: f64) -> Fluid {
        match self.fluid_temperature.as_ref() {
            None => self.fluid,
            Some(law) => law.scale(
                &self.fluid,
                self.temperature.temperature_c(0.0),
                temperature_c,
            ),
        }
    }

    /// Parse and validate TOML text; `origin` names it in errors.
    pub fn from_toml(origin: &str, text: &str) -> Result<Scene, SceneError> {
        let table = with_base(origin, text)?;
        let file: SceneFile =
            toml::Value::Table(table)
                .try_into()
                .map_err(|e: toml::de::Error| SceneError::Parse {
                    name: origin.to_string(),
                    message: e.to_string(),
                })?;
        let invalid = |message: String| SceneError::Invalid {
            name: origin.to_string(),
            message,
        };
        let f = &file.fluid;
        let need = |v: Option<f64>, field: &str| {
            v.filter(|x| x.is_finite() && *x >= 0.0).ok_or_else(|| {
                invalid(format!(
                    "[fluid] {:?} needs a non-negative {field}",
                    f.model
                ))
            })
        };
        let rheology = match f.model {
            FluidModel::Newtonian => Rheology::Newtonian {
                viscosity_pa_s: need(f.viscosity_pa_s, "viscosity_pa_s")?,
            },
            FluidModel::PowerLaw => Rheology::PowerLaw {
                consistency_k_pa_sn: need(f.consistency_k_pa_sn, "consistency_k_pa_sn")?,
                flow_behaviour_n: need(f.flow_behaviour_n, "flow_behaviour_n")?,
            },
            FluidModel::HerschelBulkley => Rheology::HerschelBulkley {
                yield_stress_pa: need(f.yield_stress_pa, "yield_stress_pa")?,
                consistency_k_pa_sn: need(f.consistency_k_pa_sn, "consistency_k_pa_sn")?,
                flow_behaviour_n: need(f.flow_behaviour_n, "flow_behaviour_n")?,
            },
            FluidModel::Water => {
                let given = [
                    ("viscosity_pa_s", f.viscosity_pa_s),
                    ("consistency_k_pa_sn", f.consistency_k_pa_sn),
                    ("flow_behaviour_n", f.flow_behaviour_n),
                    ("yield_stress_pa", f.yield_stress_pa),
                    ("density_kg_m3", f.density_kg_m3),
                ];
                if let Some((key, _)) = given.iter().find(|(_, v)| v.is_some()) {
                    return Err(invalid(format!(
                        "[fluid] water takes no {key}: its viscosity and density follow the temperature"
                    )));
                }
                if f.temperature.is_some() {
                    return Err(invalid(
                        "[fluid.temperature] does not apply to water: its law is the water formulation"
                            .into(),
                    ));
                }
                Rheology::Newtonian {
                    viscosity_pa_s: thermal::water_viscosity_pa_s(file.temperature.start_c),
                }
            }
        };
        file.temperature.validate().map_err(invalid)?;
        let (lo_c, hi_c) = thermal::WATER_RANGE_C;
        if f.model == FluidModel::Water && !(lo_c..=hi_c).contains(&file.temperature.start_c) {
            return Err(invalid(format!(
                "[temperature] start_c must be in {lo_c} ..= {hi_c} °C for water (liquid at 0.1 MPa)"
            )));
        }
        let density_kg_m3 = match (f.model, f.density_kg_m3) {
            (FluidModel::Water, _) => thermal::water_density_kg_m3(file.temperature.start_c),
            (_, Some(rho)) => rho,
            (_, None) => return Err(invalid("[fluid] needs density_kg_m3".into())),
        };
        // The stated values hold at the law's reference temperature; the
        // scene's fluid is the fluid at the start temperature.
        let (fluid_temperature, stated_c) = match (f.model, &f.temperature) {
            (FluidModel::Water, _) => (Some(TemperatureLaw::Water), file.temperature.start_c),
            (_, Some(spec)) => (
                Some(TemperatureLaw::from_spec(spec).map_err(invalid)?),
                spec.reference_c,
            ),
            (_, None) => (None, file.temperature.start_c),
        };
        match rheology {
            Rheology::Newtonian { viscosity_pa_s } if viscosity_pa_s <= 0.0 => {
                return Err(invalid("viscosity_pa_s must be > 0".into()))
            }
            Rheology::PowerLaw {
                consistency_k_pa_sn: k,
                flow_behaviour_n: n,
            }
            | Rheology::HerschelBulkley {
                consistency_k_pa_sn: k,
                flow_behaviour_n: n,
                ..
            } if k <= 0.0 || !(0.05..=3.0).contains(&n) => {
                return Err(invalid(
                    "consistency_k_pa_sn must be > 0 and flow_behaviour_n in 0.05..=3".into(),
                ))
            }
            _ => {}
        }
        if !(density_kg_m3.is_finite() && density_kg_m3 > 0.0) {
            return Err(invalid("density_kg_m3 must be > 0".into()));
        }
        if let Some(s) = &file.suspension {
            if !(0.0..0.7).contains(&s.solids_fraction) || s.max_packing <= s.solids_fraction {
                return Err(invalid(
                    "suspension solids_fraction must be in 0..0.7 and below max_packing".into(),
                ));
            }
        }
        if let Some(g) = &file.gas {
            if !(0.0..0.5).contains(&g.void_fraction) || g.escape_time_s <= 0.0 {
                return Err(invalid(
                    "gas void_fraction must be in 0..0.5 and escape_time_s > 0".into(),
                ));
            }
        }
        let thixotropy = match (f.thixotropy, rheology) {
            (None, _) => None,
            (Some(th), Rheology::HerschelBulkley { .. }) => {
                if !(th.buildup_time_s.is_finite() && th.buildup_time_s > 0.0) {
                    return Err(invalid(
                        "[fluid.thixotropy] buildup_time_s must be > 0".into(),
                    ));
                }
                for (name, v) in [
                    ("breakdown_coefficient", th.breakdown_coefficient),
                    ("delta_yield_stress_pa", th.delta_yield_stress_pa),
                ] {
                    if !(v.is_finite() && v >= 0.0) {
                        return Err(invalid(format!(
                            "[fluid.thixotropy] {name} must be finite and >= 0"
                        )));
                    }
                }
                Some(th)
            }
            (Some(_), _) => {
                return Err(invalid(
                    "[fluid.thixotropy] needs model = \"herschel_bulkley\" (the structure \
                     raises its yield stress)"
                        .into(),
                ))
            }
        };
        let r = &file.rig;
        if !(r.inlet_loss_k.is_finite() && r.inlet_loss_k >= 0.0) {
            return Err(invalid("[rig] inlet_loss_k must be finite and >= 0".into()));
        }
        let c = &file.calibration;
        if !(c.inlet_loss_k_std.is_finite() && c.inlet_loss_k_std >= 0.0) {
            return Err(invalid(
                "[calibration] inlet_loss_k_std must be finite and >= 0".into(),
            ));
        }
        let positive = [
            ("tube_diameter_m", r.tube_diameter_m),
            ("tube_length_m", r.tube_length_m),
            ("tank_area_m2", r.tank_area_m2),
            ("tank_height_m", r.tank_height_m),
            ("return_resistance_pa_s_m3", r.return_resistance_pa_s_m3),
            ("vent_conductance_m3_s", r.vent_conductance_m3_s),
            ("valve_travel_s", r.valve_travel_s),
            ("deflation_valve_travel_s", r.deflation_valve_travel_s),
            ("atmospheric_pa", r.atmospheric_pa),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(format!("[rig] {name} must be > 0")));
            }
        }
        if !(0.0 <= r.initial_level_m
            && r.low_level_m < r.high_level_m
            && r.high_level_m < r.tank_height_m)
        {
            return Err(invalid(
                "[rig] needs 0 <= initial_level_m, low_level_m < high_level_m < tank_height_m"
                    .into(),
            ));
        }
        if let Some(hx) = &file.helical {
            for (name, v) in [
                ("height_m", hx.height_m),
                ("width_m", hx.width_m),
                ("length_m", hx.length_m),
            ] {
                if !(v.is_finite() && v > 0.0) {
                    return Err(invalid(format!("[helical] {name} must be > 0")));
                }
            }
            let alpha = hx.height_m.min(hx.width_m) / hx.height_m.max(hx.width_m);
            if alpha < 0.05 {
                return Err(invalid("[helical] aspect ratio h/b below 0.05".into()));
            }
            if hx
                .second_length_m
                .is_some_and(|l| !(l > 0.0 && l < hx.length_m))
            {
                return Err(invalid(
                    "[helical] second_length_m must be positive and shorter than length_m".into(),
                ));
            }
            let n = match rheology {
                Rheology::Newtonian { .. } => 1.0,
                Rheology::PowerLaw {
                    flow_behaviour_n, ..
                } => flow_behaviour_n,
                // The sim's own Herschel–Bulkley duct solver (duct_hb.rs).
                Rheology::HerschelBulkley {
                    flow_behaviour_n, ..
                } => flow_behaviour_n,
            };
            if !(0.1..=2.0).contains(&n) {
                return Err(invalid(
                    "[helical] flow_behaviour_n must be in 0.1..=2".into(),
                ));
            }
        }
        if let Some(cx) = &file.concentric {
            if file.helical.is_some() {
                return Err(invalid(
                    "[helical] and [concentric]: a scene's rig is one or the other".into(),
                ));
            }
            if let Some(p) = cx.problems().into_iter().next() {
                return Err(invalid(p));
            }
        }
        let mut instruments = BTreeMap::new();
        for c in Component::ALL {
            instruments.insert(c, InstrumentParams::default_for(c));
        }
        for (tag, spec) in &file.instruments {
            let c = Component::ALL
                .iter()
                .copied()
                .find(|c| c.tag() == tag)
                .ok_or_else(|| {
                    invalid(format!(
                        "[instruments.{tag}]: no such component (use PG8, FM9, LT14, …)"
                    ))
                })?;
            let p = instruments[&c].with(spec);
            if p.period_ms == 0
                || p.period_ms % 10 != 0
                || p.heartbeat_ms == 0
                || p.heartbeat_ms % 10 != 0
            {
                return Err(invalid(format!(
                    "[instruments.{tag}] periods must be positive multiples of 10 ms"
                )));
            }
            instruments.insert(c, p);
        }
        let faults = file
            .faults
            .iter()
            .map(|f| f.validate())
            .collect::<Result<Vec<_>, String>>()
            .map_err(invalid)?;
        let mut stated = Fluid::new(rheology, density_kg_m3, file.suspension);
        if let Some(th) = thixotropy {
            // Herschel–Bulkley was checked above.
            stated = stated
                .with_thixotropy(th, file.suspension)
                .unwrap_or(stated);
        }
        let fluid = match &fluid_temperature {
            Some(law) => law.scale(&stated, stated_c, file.temperature.start_c),
            None => stated,
        };
        Ok(Scene {
            name: file.name,
            description: file.description,
            seed: file.seed,
            fluid,
            temperature: file.temperature,
            fluid_temperature,
            gas: file.gas,
            rig: file.rig,
            helical: file.helical,
            concentric: file.concentric,
            line: file.line,
            station: file.station,
            instruments,
            calibration: file.calibration,
            faults,
        })
    }
}

#[cfg(test)]
mod builtin_tests {
    use super::*;

    /// Every file in `scenes/` is a built-in scene under its name, loads,
    /// and nothing else is listed.
    #[test]
    fn every_scene_file_loads_and_is_listed() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes");
        let mut files: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .map(|p| p.file_stem().unwrap().to_str().unwrap().to_string())
            .collect();
        files.sort();
        let mut listed: Vec<String> = BUILTIN.iter().map(|(n, _)| n.to_string()).collect();
        listed.sort();
        assert_eq!(files, listed);
        for (name, text) in BUILTIN {
            let on_disk = std::fs::read_to_string(dir.join(format!("{name}.toml"))).unwrap();
            assert_eq!(*text, on_disk, "{name}");
            Scene::load(name).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
        assert!(BUILTIN.len() >= 50, "{} scenes", BUILTIN.len());
    }

    /// The order by family: helical, water, oil, muds, quick, fault, load.
    #[test]
    fn the_built_ins_are_in_family_order() {
        let names: Vec<&str> = BUILTIN.iter().map(|(n, _)| *n).collect();
        let pos = |n: &str| names.iter().position(|x| *x == n).unwrap();
        assert!(pos("helical-oil") < pos("water"));
        assert_eq!(pos("water") + 1, pos("oil"), "the error lists water, oil");
        assert!(pos("oil-warming") < pos("mud-bingham"));
        assert!(pos("mud-warming") < pos("quick-oil"));
        assert!(pos("quick-oil") < pos("fault-bus-off"));
        assert_eq!(names.last(), Some(&"load-saturated-bus"));
        let e = Scene::load("no-such-scene").unwrap_err().to_string();
        assert!(e.contains("water, oil"), "{e}");
    }
}
