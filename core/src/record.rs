//! What a station reports: cycle records, fault records, phase changes.
//! Plain data with serde, so every shell (stdout JSON lines, HTTP, a store)
//! prints the same fields.

use serde::Serialize;

/// The phases of the Marsh-funnel cycle (DEVICES.md §1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PhaseName {
    /// Safe state, not cycling.
    Idle,
    /// Safe state after an interlock; latched until the operator starts again.
    Faulted,
    /// Safe state between cycles; baseline mass, level and zeroes.
    Rest,
    /// Valves 6 and 10 open, control valve 7 stepping.
    Fill,
    /// All closed but 16; strain gauge 19 settling.
    Weigh,
    /// 16 closed, 13 open, compressor 12 on.
    Pressurise,
    /// 21 open: the tank pushes its contents back to the line.
    Return,
    /// 16 open until gauge 20 reads atmospheric.
    Vent,
    /// Helical station: sweeping control valve 8 and collecting points.
    Sweep,
    /// Emptying a tank found full at rest (pressurise and return, nothing
    /// measured); the cycle follows.
    Drain,
    /// Concentric station: motor CM1 stopped and valve CCV6 shut, the
    /// torque's zero and the static head between the taps read.
    Zero,
    /// Concentric station: CCV6 shut, CM1 stepping through its speeds.
    SpeedSweep,
    /// Concentric station: CM1 stopped, CCV6 stepping through its openings.
    FlowSweep,
}

impl PhaseName {
    /// The phase's name as records print it (`rest`, `fill`, …): a label
    /// for metrics and the systemd status line.
    pub fn as_str(self) -> &'static str {
        match self {
            PhaseName::Idle => "idle",
            PhaseName::Faulted => "faulted",
            PhaseName::Rest => "rest",
            PhaseName::Fill => "fill",
            PhaseName::Weigh => "weigh",
            PhaseName::Pressurise => "pressurise",
            PhaseName::Return => "return",
            PhaseName::Vent => "vent",
            PhaseName::Sweep => "sweep",
            PhaseName::Drain => "drain",
            PhaseName::Zero => "zero",
            PhaseName::SpeedSweep => "speed_sweep",
            PhaseName::FlowSweep => "flow_sweep",
        }
    }
}

impl std::fmt::Display for PhaseName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Quality flags on a cycle record.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, PartialOrd, Ord)]
#[serde(rename_all = "snake_case")]
pub enum Flag {
    /// Fewer than two steps measured: no flow curve.
    TooFewSteps,
    /// The steps gave no flow curve (no flow or no pressure drop through the
    /// tube, e.g. the line lost its pressure mid-fill): no viscosity.
    NoFlowCurve,
    /// Steps too close together to tell `n` apart; `n` and `K` are withheld.
    NUnresolved,
    /// A step never became steady and was skipped.
    StepNotSteady,
    /// The fill ended (level sensor 17) before every step was measured.
    FillEndedEarly,
    /// Reynolds number above the laminar limit in some step.
    Turbulent,
    /// The kinetic-energy correction exceeds the configured fraction of Δp.
    KineticEnergyLarge,
    /// The flow-curve points do not lie on the chosen model (the best of
    /// Newtonian, power law, Bingham, Herschel–Bulkley) within their noise;
    /// the stated uncertainties include the misfit.
    ModelMisfit,
    /// Level and flow-meter volumes of the fill disagree beyond tolerance.
    VolumeMismatch,
    /// The level kept moving after the mass settled: gas leaving the sample.
    GasSuspected,
    /// Frames from the station's instruments were lost during the cycle.
    FramesLost,
    /// The density came out outside the configured range (a level
    /// transmitter or strain gauge is wrong): none is given.
    DensityImplausible,
    /// Strain gauge 19's zero moved since the last rest (its mass changed
    /// by more than the mud its level says): no density is given.
    TareMoved,
    /// Concentric station: CT2's zero moved between the start of the
    /// speed sweep and the flow sweep by more than a hundredth of the
    /// smallest torque; the points are corrected along the line between
    /// the two zeros and carry half the move in their σ.
    TorqueZeroMoved,
    /// Concentric station: the combined fit's wall-slip coefficient is
    /// beyond 3σ of none (the two flows feel slip by different amounts).
    /// With the methods agreeing, the value is the slip-corrected one;
    /// with them disagreeing, the flag says slip would explain why.
    WallSlip,
    /// No density could be computed (no level or mass change): none given.
    NoDensity,
    /// Strain gauge 19's zero could not be confirmed after the return (the
    /// station stopped, tripped or shut down before its next rest): the
    /// density is given but not vouched for.
    DensityUnconfirmed,
    /// Temperature transmitter TT26 gave no reading while the steps were
    /// measured: the record carries no temperature.
    NoTemperature,
    /// The flowline's temperature moved by more than
    /// `temperature_drift_max_c` across the steps and the station has not
    /// yet learned how this mud's viscosity follows it: the steps were
    /// measured on a changing fluid, which can read as shear thinning or a
    /// yield stress.
    TemperatureDrift,
    /// The 10-s gel's ramp reached `gel.ramp_max_pa` without breakthrough:
    /// `gel_10s_floor_pa` is a lower bound, `gel_10s_pa` none.
    #[serde(rename = "gel_10s_above_range")]
    Gel10sAboveRange,
    /// As `gel_10s_above_range`, for the 10-min gel.
    #[serde(rename = "gel_10min_above_range")]
    Gel10minAboveRange,
    /// Flow meter 9 still read a flow after control valve 7 went to zero
    /// for a gel's rest (the valve does not shut the line off): no gel.
    GelFlowDidNotStop,
    /// A velocity profile's two halves differ in scale beyond their noise
    /// (`rheod analyze profile`): an off-axis beam, a bend upstream or a
    /// settling mud.
    ProfileAsymmetric,
    /// A velocity profile has its maximum off the centre (an entrance
    /// flow's profile, not a developed one): the fit's values describe no
    /// developed flow.
    ProfileNotDeveloped,
    /// A concentric-cylinder torque point's Taylor number was above 80 %
    /// of the critical one: vortices add torque no laminar law has, so the
    /// point was not fitted.
    TaylorVortices,
    /// The concentric station's two flow curves (from the torque, eq 2.9,
    /// and from the axial flux, eq 2.10) disagree beyond their
    /// uncertainties: wall slip, a mud settling between the sweeps, or gas
    /// in the flow meter. No combined value and no viscosity are given.
    MethodsDisagree,
    /// Only one of the concentric station's two methods gave a flow curve:
    /// its value is given, unchecked by the other.
    MethodsUnchecked,
}

/// One pressure step of the fill.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StepRecord {
    /// Control valve 7 setpoint.
    pub setpoint_pa: f64,
    /// Mean flow, meter 9.
    pub flow_m3_s: f64,
    /// Its standard error.
    pub flow_sem_m3_s: f64,
    /// Mean `p8 − p11`, zero-corrected.
    pub dp_pa: f64,
    /// Its standard error.
    pub dp_sem_pa: f64,
    /// Kinetic-energy correction.
    pub kinetic_energy_pa: f64,
    /// Poiseuille viscosity.
    pub viscosity_pa_s: f64,
    /// Its standard uncertainty.
    pub viscosity_std_pa_s: f64,
    /// Wall shear stress.
    pub wall_shear_stress_pa: f64,
    /// Apparent wall shear rate.
    pub apparent_shear_rate_1_s: f64,
    /// Rabinowitsch–Mooney wall shear rate.
    pub true_shear_rate_1_s: Option<f64>,
    /// Newtonian Reynolds number.
    pub reynolds: f64,
    /// Seconds of steady data.
    pub steady_s: f64,
    /// Samples of gauge 8 in the steady part.
    pub samples: u64,
    /// The step's temperature, °C: the fill's TT26 readings as a line in
    /// time, read at the middle of the step's steady part (none without
    /// readings).
    pub temperature_c: Option<f64>,
}

/// The measurement of one cycle.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CycleRecord {
    /// Station name.
    pub station: String,
    /// Cycle number, from 1.
    pub cycle: u64,
    /// Time the fill started (station clock, s).
    pub fill_started_s: f64,
    /// Time the measurement was complete (s).
    pub finished_s: f64,
    /// Apparent viscosity of the chosen model at `reference_shear_rate_1_s`
    /// (or, with no model, the steps' mean Poiseuille viscosity).
    pub viscosity_pa_s: Option<f64>,
    /// Its standard uncertainty.
    pub viscosity_std_pa_s: Option<f64>,
    /// The shear rate of `viscosity_pa_s`: the configured reference rate
    /// when the steps spanned it, else where they were measured (never a
    /// rate the cycle did not see).
    pub reference_shear_rate_1_s: f64,
    /// The model the steps support: `newtonian`, `power_law`, `bingham` or
    /// `herschel_bulkley`; none when they cannot tell `n`.
    pub model: Option<crate::tube_fit::Model>,
    /// Yield stress `τy` of the model (0 for models without one).
    pub yield_stress_pa: Option<f64>,
    /// Its standard uncertainty (models with a yield stress).
    pub yield_stress_std_pa: Option<f64>,
    /// Its 95 % interval.
    pub yield_stress_ci95: Option<(f64, f64)>,
    /// Density from mass and level differences.
    pub density_kg_m3: Option<f64>,
    /// Its standard uncertainty.
    pub density_std_kg_m3: Option<f64>,
    /// Density with the flow-meter volume (independent check).
    pub density_flow_meter_kg_m3: Option<f64>,
    /// Fill volume from level transmitter 14.
    pub fill_volume_level_m3: Option<f64>,
    /// Fill volume from flow meter 9.
    pub fill_volume_flow_meter_m3: f64,
    /// Flow behaviour index `n` of the model (1 for Newtonian and Bingham).
    pub flow_behaviour_n: Option<f64>,
    /// Its standard uncertainty (models with a free `n`).
    pub flow_behaviour_n_std: Option<f64>,
    /// Its 95 % interval.
    pub flow_behaviour_n_ci95: Option<(f64, f64)>,
    /// Consistency `K` of the model (the viscosity for Newtonian, the
    /// plastic viscosity for Bingham).
    pub consistency_k_pa_sn: Option<f64>,
    /// Its standard uncertainty.
    pub consistency_k_std_pa_sn: Option<f64>,
    /// Its 95 % interval.
    pub consistency_k_ci95: Option<(f64, f64)>,
    /// True wall shear rates the steps spanned under the model (smallest,
    /// largest): the range the model's values hold in.
    pub shear_rate_range_1_s: Option<(f64, f64)>,
    /// `K'` of the flow curve.
    pub consistency_k_prime_pa_sn: Option<f64>,
    /// Largest Newtonian Reynolds number of the steps.
    pub reynolds_max: Option<f64>,
    /// Metzner–Reed Reynolds number of the fastest step.
    pub reynolds_metzner_reed_max: Option<f64>,
    /// χ²/dof of the chosen model's fit.
    pub fit_chi2_per_dof: Option<f64>,
    /// Mean gas flow separated (gas meter 3) during the fill.
    pub separated_gas_m3_s: Option<f64>,
    /// The sample's temperature at the tube inlet (transmitter TT26), the
    /// mean over the fill's steps; none when TT26 gave no reading (flag
    /// `no_temperature`).
    pub temperature_c: Option<f64>,
    /// Its standard uncertainty: TT26's accuracy, the mean's standard error
    /// and the drift across the steps (module `temperature`).
    pub temperature_std_c: Option<f64>,
    /// The coefficient `d ln η/dT` (1/°C) that brought each step's Δp to
    /// `temperature_c` before the fit, learned from this station's recent
    /// records; none when no step needed it or none was learned yet (a
    /// drift then is flagged `temperature_drift`). Its uncertainty is in
    /// the steps' and so in every value's.
    pub temperature_coefficient_per_c: Option<f64>,
    /// Its standard error.
    pub temperature_coefficient_std_per_c: Option<f64>,
    /// Where the steps came from: `fixed` (config), `survey` (the
    /// configured steps, run to learn the mud), `raised` (moved up past
    /// cycle `from_cycle`'s steps that did not flow) or `adapted` (placed
    /// from cycle `from_cycle`'s model).
    pub step_plan: crate::step_plan::StepSource,
    /// Δp of the steps at which the mud did not flow (not in `steps`).
    pub no_flow_dp_pa: Vec<f64>,
    /// The yield stress is at least this: the largest wall stress of a step
    /// that did not flow.
    pub yield_stress_floor_pa: Option<f64>,
    /// The steps.
    pub steps: Vec<StepRecord>,
    /// Quality flags.
    pub flags: Vec<Flag>,
    /// Frames detected lost (sequence gaps) during the cycle.
    pub lost_frames: u64,
    /// Gel strength after the short rest (API's 10-s gel): the wall stress
    /// `Δp d/(4 l)` at which the mud, sheared and then at rest in the tube,
    /// broke through under control valve 7's ramp (module
    /// `station::gel`). None when not measured this cycle.
    pub gel_10s_pa: Option<f64>,
    /// Its standard uncertainty.
    pub gel_10s_std_pa: Option<f64>,
    /// No breakthrough up to the ramp's maximum: the gel is at least this
    /// (flagged `gel_10s_above_range`; `gel_10s_pa` none).
    pub gel_10s_floor_pa: Option<f64>,
    /// The rest actually used: from flow meter 9 reading the flow stopped to
    /// the start of the ramp, s.
    pub gel_10s_rest_s: Option<f64>,
    /// The ramp of Δp (gauge 8 − gauge 11) as measured before breakthrough, Pa/s.
    pub gel_10s_ramp_pa_s: Option<f64>,
    /// Gel strength after the long rest (API's 10-min gel), as `gel_10s_pa`.
    pub gel_10min_pa: Option<f64>,
    /// Its standard uncertainty.
    pub gel_10min_std_pa: Option<f64>,
    /// As `gel_10s_floor_pa` (flagged `gel_10min_above_range`).
    pub gel_10min_floor_pa: Option<f64>,
    /// As `gel_10s_rest_s`.
    pub gel_10min_rest_s: Option<f64>,
    /// As `gel_10s_ramp_pa_s`.
    pub gel_10min_ramp_pa_s: Option<f64>,
    /// The tube calibration the values were computed with (`nominal` when
    /// the station has none).
    pub calibration: crate::calibration::CalibrationCite,
    /// The cycle ran on a reference fluid to calibrate the tube: not a
    /// measurement of the mud.
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub calibration_cycle: bool,
    /// On the last cycle of a calibration: its result (in use from the next
    /// cycle; the shell stores it), or why there is none.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calibration_result: Option<CalibrationOutcome>,
}

/// How a calibration ended.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CalibrationOutcome {
    /// Fitted and in use.
    Calibrated(Box<crate::calibration::Calibration>),
    /// Not fitted: the station keeps the calibration it had.
    Failed(String),
}

/// Why a station went to its safe state.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "interlock", rename_all = "snake_case")]
pub enum Interlock {
    /// Level transmitter 14 above the high-high limit.
    OverfillLevel {
        /// Level read.
        level_m: f64,
    },
    /// Flow meter 9 counted more into the tank during the fill than the tank
    /// holds up to its high-high level (level sensor 17 and level
    /// transmitter 14 both missed it).
    OverfillVolume {
        /// Volume counted, m³.
        volume_m3: f64,
    },
    /// Strain gauge 19 saw the tank lose mass with every valve shut (a
    /// leak: mud leaving the tank other than through valve 21).
    TankLeak {
        /// Mass change, kg/s (negative).
        mass_rate_kg_s: f64,
    },
    /// The main line (gauge 5) rose above the tank (gauge 20) while valve
    /// 21 was open for the return: the line would push mud back into the
    /// tank.
    ReturnAgainstLine {
        /// Tank pressure, gauge 20.
        tank_pa: f64,
        /// Line pressure, gauge 5.
        line_pa: f64,
    },
    /// Level transmitter 14 below its low-low limit while the return still
    /// ran: level sensor 18 did not end it.
    ReturnBelowLowLow {
        /// Level read.
        level_m: f64,
    },
    /// The tank still read full at rest after a drain: level sensor 17 or
    /// level transmitter 14 is wrong (another drain would loop).
    FullAfterDrain {
        /// Level read.
        level_m: f64,
        /// Level sensor 17 read wet.
        ls17_wet: bool,
    },
    /// The fill ran longer than its timeout (level sensor 17 never tripped).
    OverfillTimeout {
        /// Fill duration.
        after_s: f64,
    },
    /// Gauge 20 above the tank limit.
    TankOverpressure {
        /// Pressure read.
        pressure_pa: f64,
    },
    /// Gauge 8 above the line limit.
    LineOverpressure {
        /// Pressure read.
        pressure_pa: f64,
    },
    /// A valve or the compressor does not report what it was told.
    ActuatorMismatch {
        /// Component.
        component: String,
        /// Commanded state.
        commanded: String,
        /// Reported state.
        reported: String,
    },
    /// No data from a required instrument.
    InstrumentSilent {
        /// Component.
        component: String,
        /// `data` or `heartbeat`.
        channel: &'static str,
        /// Seconds since it was last heard.
        silent_s: f64,
    },
    /// A required instrument flags its own reading as bad.
    SensorFault {
        /// Component.
        component: String,
    },
    /// A helical-station gauge above its limit.
    ChannelOverpressure {
        /// Component.
        component: String,
        /// Pressure read.
        pressure_pa: f64,
    },
    /// The CAN bus went away (interface down, controller bus-off): the station
    /// cannot reach its instruments. The rig's actuator nodes fall back to
    /// their de-energised, safe state when the station's commands stop.
    BusLost {
        /// `down` or `bus_off`.
        state: &'static str,
    },
    /// Concentric torque transducer CT2 above its limit (the mud set, a
    /// foreign body in the gap, a transducer gone wrong).
    OverTorque {
        /// Torque read, N·m.
        torque_n_m: f64,
        /// The limit, N·m.
        limit_n_m: f64,
    },
    /// Concentric motor CM1 runs below its setpoint past the ramp
    /// allowance (a blocked rotor, a drive at its current limit).
    MotorStall {
        /// Speed commanded, rad/s.
        commanded_rad_s: f64,
        /// Speed reported, rad/s.
        reported_rad_s: f64,
    },
    /// A phase took longer than its timeout.
    PhaseTimeout {
        /// The phase.
        phase: PhaseName,
        /// Its duration.
        after_s: f64,
    },
}

/// Which interlock tripped, without its reading: the `interlock` tag of a
/// fault record, typed (a count by cause on `/status`, the latch's key).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InterlockKind {
    /// [`Interlock::OverfillLevel`].
    OverfillLevel,
    /// [`Interlock::OverfillVolume`].
    OverfillVolume,
    /// [`Interlock::TankLeak`].
    TankLeak,
    /// [`Interlock::ReturnAgainstLine`].
    ReturnAgainstLine,
    /// [`Interlock::ReturnBelowLowLow`].
    ReturnBelowLowLow,
    /// [`Interlock::FullAfterDrain`].
    FullAfterDrain,
    /// [`Interlock::OverfillTimeout`].
    OverfillTimeout,
    /// [`Interlock::TankOverpressure`].
    TankOverpressure,
    /// [`Interlock::LineOverpressure`].
    LineOverpressure,
    /// [`Interlock::ActuatorMismatch`].
    ActuatorMismatch,
    /// [`Interlock::InstrumentSilent`].
    InstrumentSilent,
    /// [`Interlock::SensorFault`].
    SensorFault,
    /// [`Interlock::ChannelOverpressure`].
    ChannelOverpressure,
    /// [`Interlock::BusLost`].
    BusLost,
    /// [`Interlock::PhaseTimeout`].
    PhaseTimeout,
    /// [`Interlock::OverTorque`].
    OverTorque,
    /// [`Interlock::MotorStall`].
    MotorStall,
}

impl InterlockKind {
    /// The `interlock` tag of the fault record (`overfill_level`, …).
    pub fn as_str(self) -> &'static str {
        match self {
            InterlockKind::OverfillLevel => "overfill_level",
            InterlockKind::OverfillVolume => "overfill_volume",
            InterlockKind::TankLeak => "tank_leak",
            InterlockKind::ReturnAgainstLine => "return_against_line",
            InterlockKind::ReturnBelowLowLow => "return_below_low_low",
            InterlockKind::FullAfterDrain => "full_after_drain",
            InterlockKind::OverfillTimeout => "overfill_timeout",
            InterlockKind::TankOverpressure => "tank_overpressure",
            InterlockKind::LineOverpressure => "line_overpressure",
            InterlockKind::ActuatorMismatch => "actuator_mismatch",
            InterlockKind::InstrumentSilent => "instrument_silent",
            InterlockKind::SensorFault => "sensor_fault",
            InterlockKind::ChannelOverpressure => "channel_overpressure",
            InterlockKind::BusLost => "bus_lost",
            InterlockKind::PhaseTimeout => "phase_timeout",
            InterlockKind::OverTorque => "over_torque",
            InterlockKind::MotorStall => "motor_stall",
        }
    }
}

impl std::fmt::Display for InterlockKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl Interlock {
    /// Which interlock this is, without its reading.
    pub fn kind(&self) -> InterlockKind {
        match self {
            Interlock::OverfillLevel { .. } => InterlockKind::OverfillLevel,
            Interlock::OverfillVolume { .. } => InterlockKind::OverfillVolume,
            Interlock::TankLeak { .. } => InterlockKind::TankLeak,
            Interlock::ReturnAgainstLine { .. } => InterlockKind::ReturnAgainstLine,
            Interlock::ReturnBelowLowLow { .. } => InterlockKind::ReturnBelowLowLow,
            Interlock::FullAfterDrain { .. } => InterlockKind::FullAfterDrain,
            Interlock::OverfillTimeout { .. } => InterlockKind::OverfillTimeout,
            Interlock::TankOverpressure { .. } => InterlockKind::TankOverpressure,
            Interlock::LineOverpressure { .. } => InterlockKind::LineOverpressure,
            Interlock::ActuatorMismatch { .. } => InterlockKind::ActuatorMismatch,
            Interlock::InstrumentSilent { .. } => InterlockKind::InstrumentSilent,
            Interlock::SensorFault { .. } => InterlockKind::SensorFault,
            Interlock::ChannelOverpressure { .. } => InterlockKind::ChannelOverpressure,
            Interlock::BusLost { .. } => InterlockKind::BusLost,
            Interlock::PhaseTimeout { .. } => InterlockKind::PhaseTimeout,
            Interlock::OverTorque { .. } => InterlockKind::OverTorque,
            Interlock::MotorStall { .. } => InterlockKind::MotorStall,
        }
    }

    /// The component and channel of a transient fault (`PG8 data`): an
    /// instrument silent, which re-arms once it is heard again. `None` for a
    /// hazard, which latches until the operator's start.
    pub fn transient_cause(&self) -> Option<String> {
        match self {
            Interlock::InstrumentSilent {
                component, channel, ..
            } => Some(format!("{component} {channel}")),
            _ => None,
        }
    }

    /// What makes two trips the same cause (kind, component and channel,
    /// not the reading): a station reports each cause once until it is
    /// restarted.
    pub fn key(&self) -> InterlockKey {
        let component = match self {
            Interlock::ActuatorMismatch { component, .. }
            | Interlock::InstrumentSilent { component, .. }
            | Interlock::SensorFault { component }
            | Interlock::ChannelOverpressure { component, .. } => Some(component.clone()),
            _ => None,
        };
        let channel = match self {
            Interlock::InstrumentSilent { channel, .. } => Some(*channel),
            _ => None,
        };
        InterlockKey {
            kind: self.kind(),
            component,
            channel,
        }
    }
}

/// One cause of a trip, as the latch keeps it ([`Interlock::key`]): which
/// interlock, and the component and channel where the interlock has one
/// (`PG8`, `data`); two trips of one key are one cause.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct InterlockKey {
    /// Which interlock.
    pub kind: InterlockKind,
    /// The component's tag (`PG8`, `HCV8`), for the interlocks of one
    /// component.
    pub component: Option<String>,
    /// `data` or `heartbeat`, for a silent instrument.
    pub channel: Option<&'static str>,
}

/// A fault record: which interlock, when, in which phase.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FaultRecord {
    /// Station name.
    pub station: String,
    /// Time (s).
    pub at_s: f64,
    /// Phase the station was in.
    pub phase: PhaseName,
    /// Which interlock and its reading.
    #[serde(flatten)]
    pub interlock: Interlock,
    /// Human-readable account.
    pub message: String,
}

/// A phase change.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PhaseChange {
    /// Station name.
    pub station: String,
    /// Time (s).
    pub at_s: f64,
    /// From.
    pub from: PhaseName,
    /// To.
    pub to: PhaseName,
    /// Cycle number the new phase belongs to.
    pub cycle: u64,
    /// The station re-armed itself after transient faults (this change
    /// leaves `faulted` without an operator's start).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rearmed: Option<Rearmed>,
}

/// A station's own re-arm after transient faults (module
/// `shared::rearm`): what had latched and why it is trusted again.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Rearmed {
    /// The transient causes it had latched (`PG8 data`, `HPG2 heartbeat`).
    pub causes: Vec<String>,
    /// How long every required instrument had been heard before it, s.
    pub healthy_s: f64,
    /// Re-arms in the hour up to and with this one.
    pub in_last_hour: u32,
}

/// One point of a helical interval: means over a steady window.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IntervalPoint {
    /// Control valve 8 opening.
    pub opening_pct: f64,
    /// Flow, meter 3.
    pub flow_m3_s: f64,
    /// `p2 − p5`, channel 4.
    pub dp_pa: f64,
    /// `p5 − p7`, channel 6.
    pub dp2_pa: Option<f64>,
    /// Standard error of the mean flow (the readings' scatter, with the
    /// transmitter's rounding where the scatter does not dither it).
    pub flow_sem_m3_s: f64,
    /// Standard error of the mean `p2 − p5`.
    pub dp_sem_pa: f64,
    /// Standard error of the mean `p5 − p7`, channel 6.
    pub dp2_sem_pa: Option<f64>,
    /// Covariance of the two mean drops (they share gauge 5, so it is
    /// negative), channel 6.
    pub dp_dp2_cov_pa2: Option<f64>,
}

/// Which sweep a helical interval ran.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SweepPlan {
    /// `sweep_openings_pct` with `point_s` points: every mud, until an
    /// interval finds a yield stress.
    Default,
    /// `yield_sweep_openings_pct` with `yield_point_s` points: after an
    /// interval whose chosen model has a yield stress, until one whose model
    /// has none. Down to lower openings, where the yield number is largest,
    /// and longer, since τy, n and M trade against each other there.
    YieldStress,
}

/// The measurement of one helical-station interval.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IntervalRecord {
    /// Station name.
    pub station: String,
    /// Interval number, from 1.
    pub interval: u64,
    /// Start (station clock, s).
    pub started_s: f64,
    /// End (s).
    pub finished_s: f64,
    /// The sweep this interval ran.
    pub sweep_plan: SweepPlan,
    /// `newtonian`, `power_law`, `bingham` or `herschel_bulkley`; none when
    /// no fit could be made.
    pub model: Option<crate::tube_fit::Model>,
    /// `n` of the model (1 for Newtonian and Bingham).
    pub flow_behaviour_n: Option<f64>,
    /// Its standard error.
    pub flow_behaviour_n_std: Option<f64>,
    /// 95 % interval of `n` (models with a free `n`).
    pub flow_behaviour_n_ci95: Option<(f64, f64)>,
    /// Yield stress `τy` of the model (0 for models without one; none when
    /// no yield stress was tested, see the flag `yield_stress_not_tested`).
    pub yield_stress_pa: Option<f64>,
    /// Its standard error (models with a yield stress).
    pub yield_stress_std_pa: Option<f64>,
    /// 95 % interval of `τy` (models with a yield stress).
    pub yield_stress_ci95: Option<(f64, f64)>,
    /// Consistency `M`.
    pub consistency_m_pa_sn: Option<f64>,
    /// Its standard error.
    pub consistency_m_std_pa_sn: Option<f64>,
    /// 95 % interval of `M`.
    pub consistency_m_ci95: Option<(f64, f64)>,
    /// Apparent viscosity at the reference shear rate.
    pub apparent_viscosity_pa_s: Option<f64>,
    /// The reference shear rate.
    pub reference_shear_rate_1_s: f64,
    /// End loss per channel, and its standard error.
    pub end_loss_pa: Option<(f64, f64)>,
    /// Residual standard deviation of the fit (ln G).
    pub residual_std: Option<f64>,
    /// Whether the fit converged.
    pub converged: bool,
    /// Largest generalised Reynolds number.
    pub reynolds_max: Option<f64>,
    /// The points.
    pub points: Vec<IntervalPoint>,
    /// Indices of points rejected as outliers.
    pub outliers: Vec<usize>,
    /// Fit flags, and `step_not_steady` when a sweep step never settled.
    pub flags: Vec<String>,
    /// Why there is no fit, if there is none.
    pub error: Option<String>,
    /// Frames detected lost during the interval.
    pub lost_frames: u64,
    /// The sample's temperature at the channel inlet (transmitter HTT10),
    /// the mean over the interval's points; none when HTT10 gave no reading
    /// (flag `no_temperature`).
    pub temperature_c: Option<f64>,
    /// Its standard uncertainty (module `temperature`).
    pub temperature_std_c: Option<f64>,
}

/// One point of a concentric station's speed sweep (CCV6 shut): means over
/// a steady window.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ConcentricTorquePoint {
    /// CM1's mean speed, rad/s.
    pub speed_rad_s: f64,
    /// Its standard error, rad/s.
    pub speed_sem_rad_s: f64,
    /// CT2's mean torque less the interval's zero, N·m.
    pub torque_n_m: f64,
    /// Its standard uncertainty: the mean's standard error, the zero's,
    /// and the configured repeatability, N·m.
    pub torque_sem_n_m: f64,
    /// The axial gradient while it was taken (0 with CCV6 shut, within
    /// the gauges' noise), Pa/m.
    pub gradient_pa_m: f64,
}

/// One point of a concentric station's flow sweep (CM1 stopped).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ConcentricAxialPoint {
    /// CCV6's opening.
    pub opening_pct: f64,
    /// `G = ((p3 − p4) − head)/L_taps`: the frictional gradient, the static
    /// head read at the interval's zero taken off, Pa/m.
    pub gradient_pa_m: f64,
    /// Its standard error, Pa/m.
    pub gradient_sem_pa_m: f64,
    /// CFM5's mean flow, m³/s.
    pub flow_m3_s: f64,
    /// Its standard uncertainty (the mean's standard error and the
    /// configured repeatability), m³/s.
    pub flow_sem_m3_s: f64,
    /// CM1's mean speed while it was taken, rad/s.
    pub speed_rad_s: f64,
}

/// One flow curve of a concentric interval: from the torques, from the
/// axial points, or from both at once.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ConcentricFit {
    /// The law chosen.
    pub model: crate::tube_fit::Model,
    /// `τy` (0 for laws without one), Pa.
    pub yield_stress_pa: f64,
    /// Its standard uncertainty (laws with a yield stress), Pa.
    pub yield_stress_std_pa: Option<f64>,
    /// `K`, Pa·sⁿ.
    pub consistency_k_pa_sn: f64,
    /// Its standard uncertainty, Pa·sⁿ.
    pub consistency_k_std_pa_sn: Option<f64>,
    /// `n` (1 for Newtonian and Bingham).
    pub flow_behaviour_n: f64,
    /// Its standard uncertainty (laws with a free `n`).
    pub flow_behaviour_n_std: Option<f64>,
    /// The law's viscosity at the reference shear rate, Pa·s; none when
    /// its σ is not finite.
    pub viscosity_pa_s: Option<f64>,
    /// Its standard uncertainty, Pa·s.
    pub viscosity_std_pa_s: Option<f64>,
    /// Points fitted.
    pub points_used: usize,
    /// Points left out (vortices, turbulence, coupling, bad values).
    pub points_dropped: usize,
    /// Shear rates the points covered, 1/s.
    pub shear_rate_range_1_s: (f64, f64),
    /// The χ² test says the law misfits (its σ include the misfit).
    pub misfit: bool,
    /// The decoupled relations' error bound, relative (0 with one flow at
    /// a time).
    pub coupling_bound: f64,
    /// The instruments' calibration as a relative error of the stress
    /// (`torque_accuracy_rel`, `flow_accuracy_rel`, `gradient_accuracy_rel`;
    /// the combined fit's weighs the two sides'), in the σ at full size.
    pub systematic_rel: f64,
    /// The combined fit's wall-slip coefficient and its standard
    /// uncertainty, m/(Pa·s) (a side alone cannot tell slip).
    pub slip_m_per_pa_s: Option<(f64, f64)>,
}

/// The measurement of one concentric-station interval (report eqs
/// 2.9/2.10): a flow curve from the torques, one from the axial points,
/// their agreement and, when they agree, the combined value.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ConcentricRecord {
    /// Station name.
    pub station: String,
    /// Interval number, from 1.
    pub interval: u64,
    /// Start (station clock, s).
    pub started_s: f64,
    /// End (s).
    pub finished_s: f64,
    /// CT2's zero with CM1 stopped before the speed sweep, N·m.
    pub torque_zero_n_m: Option<f64>,
    /// CT2's zero again during the flow sweep (CM1 stopped), N·m: each
    /// torque point's zero is the line between the two in time.
    pub torque_zero_end_n_m: Option<f64>,
    /// `p3 − p4` at rest with CCV6 shut: the static head between the taps
    /// (taken off every axial point), Pa.
    pub head_zero_pa: Option<f64>,
    /// The speed sweep's points, their zero taken off.
    pub torque_points: Vec<ConcentricTorquePoint>,
    /// The flow sweep's points.
    pub axial_points: Vec<ConcentricAxialPoint>,
    /// The flow curve from the torques.
    pub torque_fit: Option<ConcentricFit>,
    /// The flow curve from the axial points.
    pub axial_fit: Option<ConcentricFit>,
    /// `χ²` of the two flow curves' difference at the rates both measured.
    pub agreement_chi2: Option<f64>,
    /// Its degrees of freedom (the rates compared).
    pub agreement_dof: Option<usize>,
    /// Its p-value: the two agree at 1 % or more.
    pub agreement_p_value: Option<f64>,
    /// The combined flow curve (both sweeps' points under one law), only
    /// when the two agree.
    pub combined_fit: Option<ConcentricFit>,
    /// The combined law's viscosity at the reference shear rate, Pa·s; none
    /// when the two disagree (`methods_disagree`) or one is missing
    /// (`methods_unchecked`: then the one side's value is in its fit, not
    /// here).
    pub viscosity_pa_s: Option<f64>,
    /// Its standard uncertainty, Pa·s.
    pub viscosity_std_pa_s: Option<f64>,
    /// The reference shear rate, 1/s.
    pub reference_shear_rate_1_s: f64,
    /// Fit flags (`methods_disagree`, `methods_unchecked`,
    /// `taylor_vortices`, `turbulent`, …), `step_not_steady` when a step
    /// never settled, `frames_lost`.
    pub flags: Vec<Flag>,
    /// Why there is no measurement, if there is none.
    pub error: Option<String>,
    /// Frames detected lost during the interval.
    pub lost_frames: u64,
}

#[cfg(test)]
mod interlock_kind_tests {
    use super::*;

    /// The typed kind names what the record's `interlock` tag says, for
    /// every interlock (a new variant with a wrong name fails here).
    #[test]
    fn the_kind_is_the_records_tag() {
        let all = [
            Interlock::OverfillLevel { level_m: 1.0 },
            Interlock::BusLost { state: "down" },
            Interlock::SensorFault {
                component: "PG8".into(),
            },
        ];
        for i in all {
            let v = serde_json::to_value(&i).unwrap();
            assert_eq!(v["interlock"], i.kind().as_str(), "{i:?}");
            assert_eq!(serde_json::to_value(i.kind()).unwrap(), v["interlock"]);
        }
    }
}

#[cfg(test)]
mod phase_name_tests {
    use super::*;

    /// `as_str` is the name serde prints, for every phase.
    #[test]
    fn the_label_is_the_records_name() {
        use PhaseName::*;
        for p in [
            Idle, Faulted, Rest, Fill, Weigh, Pressurise, Return, Vent, Sweep, Drain, Zero,
            SpeedSweep, FlowSweep,
        ] {
            assert_eq!(serde_json::to_value(p).unwrap(), p.as_str(), "{p:?}");
        }
    }
}
