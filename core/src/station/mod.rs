//! The Marsh-funnel station core (report Fig. 2.1), sans-I/O.
//!
//! # Contract
//!
//! A [`Station`] does no I/O and never reads a clock. The caller passes the
//! time of every event:
//!
//! - inputs: [`Station::handle_message`] (a decoded frame from this station's
//!   slot, with its receive time), [`Station::handle_command`] (operator start,
//!   stop, abort) and [`Station::handle_timeout`] (call it when the time from
//!   [`Station::poll_timeout`] has come; calling it early or twice is harmless);
//! - outputs: [`Station::poll_output`] — frames to send, cycle records, fault
//!   records and phase changes — until it returns `None`, after every input.
//!
//! Times are [`Duration`]s since any fixed epoch and must not go backwards.
//!
//! # Cycle
//!
//! Idle (safe) → Rest (baseline mass and level, zero of Δp and flow) → Fill
//! (valves 6 and 10 open, tank vented; first the gel tests that are due —
//! module `gel`: control valve 7 shears the tube's mud, goes to zero for
//! the rest, then ramps until the mud breaks through — then control valve 7
//! stepping through the configured pressures; each step ends when Δp and
//! flow have been steady long enough; the phase is `fill` throughout) →
//! Weigh (strain gauge 19 settles) → Pressurise (16 closed, 13 open, 12 on,
//! until gauge 20 exceeds gauge 5 by the margin) → Return (21 open until level
//! sensor 18 goes dry) → Vent (16 open until gauge 20 reads atmospheric) → Rest.
//! The record of a cycle is emitted at the end of Weigh. A rest that finds
//! the tank full (level sensor 17 wet, or level 14 above high-high with
//! nothing coming in: after an overfill trip or a restart mid-cycle) drains
//! it first — Drain: pressurise and return as above, nothing measured — and
//! trips if the tank still reads full after that.
//!
//! # Interlocks
//!
//! In every phase: overfill (level 14 above high-high while filling or
//! rising with the inlet closed, flow meter 9 counting more than the tank
//! holds to high-high, or the fill timing out: `fill_timeout_s` plus the
//! longest its gel tests can take), a return below level 14's
//! low-low (level sensor 18 failed to end it), tank overpressure (gauge 20),
//! line overpressure (gauge 8; the gel tests too), an actuator not
//! reporting its commanded state within its travel allowance, a required
//! instrument silent (data or heartbeat), a required instrument reporting a
//! sensor fault, and a phase exceeding its timeout. Each sends the safe state
//! (6, 10, 13, 21 closed, 12 off, 16 open) and emits a [`crate::record::FaultRecord`];
//! the station stays Faulted until the operator starts it again, except after a
//! transient fault (an instrument silent, then heard again), which re-arms on
//! its own after `rearm_after_s` of health, at most `rearm_max_per_hour`
//! times an hour (module `shared::rearm`), and the bus loss, which resumes
//! when the bus is back.
//!
//! # How a reading goes through
//!
//! What both station kinds do alike (the slot, the watches, the latch, the
//! trip, the bus's loss and return) is module [`crate::shared`]'s. A
//! reading that is news goes through three steps here, each once:
//! bookkeeping (`book`: the last values, the actuators' reports, the
//! phase's windows), the interlocks (`interlocks`), and the phase's own
//! handler (`rest`, `fill`, `weigh`, `pressurise`, `return_to_line`,
//! `vent`), which takes the phase's data and returns the next phase
//! (`Next`: stay, go on, or trip). A phase knows its valves
//! (`Phase::valves`) and its time limit (`Phase::limit_s`), so a
//! transition names only the phase it goes to.

mod actuators;
mod gel;
mod slots;

pub use crate::shared::{OperatorCommand, Output, StationCore, REARM_AFTER_MAX_S};
pub use actuators::{Pattern, Report, SWITCHED};

use crate::config::{ConfigError, StationConfig};
use crate::record::{CycleRecord, Flag, Interlock, PhaseName, StepRecord};
use crate::rheology::{self, DensityInputs, FlowCurveSetup, StepMeans, TubeGeometry};
use crate::shared::{rounding_steps, Latch, Link, Machine, Nodes, RearmPolicy};
use crate::steady::{Stats, SteadyWindow};
use crate::step_plan::{self, Learned, PlanLimits, StepPlanMode, StepSource};
use crate::temperature::{TemperatureSpan, TemperatureTrend, ThermalHistory};
use actuators::Actuators;
use protocol::{CanFrame, Component, Message, Reading, StationSlot};
use std::time::Duration;

/// Instruments the cycle cannot run without.
const REQUIRED: [Component; 16] = [
    Component::Gauge5,
    Component::ValveEv6,
    Component::ControlValve7,
    Component::Gauge8,
    Component::FlowMeter9,
    Component::ValveEv10,
    Component::Gauge11,
    Component::Compressor12,
    Component::ValveEv13,
    Component::LevelTransmitter14,
    Component::DeflationValve16,
    Component::LevelSensorHigh17,
    Component::LevelSensorLow18,
    Component::StrainGauge19,
    Component::Gauge20,
    Component::ValveEv21,
];

/// A step's mean flow at or below this (0.005 mL/s) is no flow: a mud at
/// rest reads zero within flow meter 9's noise (about 0.002 mL/s a reading,
/// less in a step's mean); one creeping at 0.01 mL/s or more is flowing, and
/// its step stays in the fit.
const NO_FLOW_M3_S: f64 = 5e-9;
/// An adapted plan's lowest step flows at least this much (1 mL/s, a
/// thousand times meter 9's resolution), so its reading is not a few counts
/// of noise.
const PLAN_FLOW_MIN_M3_S: f64 = 1e-6;
/// Share of the line limit (gauge 8) an adapted plan's top step may reach.
const PLAN_LINE_SHARE: f64 = 0.8;
/// Share of the volume between level sensor 17's trip and the high-high
/// level that the fast finish's flow may run into while the inlet valves
/// close ([`StationConfig::fill_finish_fast`]).
const FINISH_MARGIN_SHARE: f64 = 0.5;
/// The fast finish aims at this share of its flow limit, so that a flow a
/// little above the prediction (noise, a mud slightly thinner than its
/// steps said) is no reason to fall back.
const FINISH_AIM_SHARE: f64 = 0.7;
/// The fast finish's setpoint is at most this many times the top step's:
/// the flow is extrapolated from the steps no further.
const FINISH_RISE_MAX: f64 = 4.0;
/// Share of the laminar Reynolds limit an adapted plan's top step may reach.
const PLAN_REYNOLDS_SHARE: f64 = 0.75;
/// Absolute steadiness tolerances: Δp (Pa), flow (m³/s), mass (kg), level (m).
const STEADY_ABS_DP_PA: f64 = 1.0;
const STEADY_ABS_FLOW_M3_S: f64 = 2e-9;
const STEADY_ABS_MASS_KG: f64 = 2e-4;
const STEADY_ABS_LEVEL_M: f64 = 5e-5;
/// Span of the weigh's mass trend that the leak check reads, seconds.
const LEAK_WINDOW_S: f64 = 5.0;
/// A mass loss faster than this with every valve shut is a leak, kg/s
/// (1 g/s; gas leaving a sample changes the level, not the mass).
const LEAK_RATE_KG_S: f64 = 1e-3;

#[derive(Debug, Clone, Copy, Default)]
struct Latest {
    p5_pa: Option<f64>,
    p20_pa: Option<f64>,
    p11_pa: Option<f64>,
    gas_m3_s: Option<f64>,
    /// Level sensor 17's last state (wet: the tank is full to it).
    ls17_wet: Option<bool>,
    /// Level transmitter 14's last reading.
    level_m: Option<f64>,
}

#[derive(Debug, Clone, Copy)]
struct Baseline {
    mass_kg: (f64, f64),
    level_m: (f64, f64),
    dp_zero_pa: (f64, f64),
    flow_zero_m3_s: (f64, f64),
    /// Standard deviation of flow meter 9's readings at rest (its noise).
    flow_noise_m3_s: f64,
}

#[derive(Debug, Clone)]
struct Rest {
    mass: SteadyWindow,
    level: SteadyWindow,
    dp_zero: SteadyWindow,
    flow_zero: SteadyWindow,
    tank_pa: SteadyWindow,
    /// Ready and confirmed, waiting for the cycle's slot (module `slots`).
    waiting_for_slot: bool,
}

#[derive(Debug, Clone)]
struct SteadyPart {
    from_s: f64,
    dp: Stats,
    flow: Stats,
}

#[derive(Debug, Clone)]
struct MeasuredStep {
    setpoint_pa: f64,
    means: StepMeans,
    steady_s: f64,
    samples: u64,
    /// The middle of the step's steady part (station clock, s): where its
    /// temperature is read off the fill's trend.
    mid_s: f64,
}

#[derive(Debug, Clone)]
struct Fill {
    baseline: Baseline,
    started: Duration,
    step: usize,
    step_since: Duration,
    dp: SteadyWindow,
    flow: SteadyWindow,
    steady: Option<SteadyPart>,
    steps: Vec<MeasuredStep>,
    finishing: bool,
    flags: Vec<Flag>,
    volume: FlowVolume,
    gas: Stats,
    /// This cycle's control-valve-7 steps (at least one) and their origin.
    plan: Vec<f64>,
    plan_source: StepSource,
    /// Control valve 7's setpoint for the rest of the fill, once finishing.
    finish_pa: f64,
    /// A fast finish's flow limit and the setpoint it falls back to above
    /// it ([`StationConfig::fill_finish_fast`]); none otherwise.
    fast_finish: Option<FastFinish>,
    /// Flow meter 9's last zero-corrected reading.
    last_flow_m3_s: f64,
    /// Transmitter TT26's readings while the steps are measured, and
    /// their line in time.
    temperature: TemperatureSpan,
    temperature_trend: TemperatureTrend,
    /// The gel tests at the start of the fill (module `gel`); the steps
    /// wait while one runs.
    gel: gel::GelRun,
    /// The fill's timeout: `fill_timeout_s` plus the gel tests' budget.
    timeout_s: f64,
}

impl Fill {
    /// The finish can be raised: the mud hardly flows at it, and the
    /// adaptive plan may go higher (a yield-stress mud that the configured
    /// finish does not move would otherwise fill until the fill timeout).
    fn finish_stalled(&self, cfg: &StationConfig) -> bool {
        // Under 1 mL/s through flow meter 9 (0.5 L takes 8 minutes):
        // a mud that barely yields at this setpoint, not a thin one.
        self.finishing
            && cfg.step_plan == StepPlanMode::Adaptive
            && self.last_flow_m3_s < PLAN_FLOW_MIN_M3_S
            && self.finish_pa < PLAN_LINE_SHARE * cfg.line_pressure_max_pa
    }
}

/// A fast finish in force: the flow it may not exceed, and where control
/// valve 7 goes back to if it does.
#[derive(Debug, Clone, Copy)]
struct FastFinish {
    flow_max_m3_s: f64,
    fallback_pa: f64,
}

#[derive(Debug, Clone, Copy, Default)]
struct FlowVolume {
    last: Option<(f64, f64)>,
    volume_m3: f64,
}

impl FlowVolume {
    fn push(&mut self, t_s: f64, flow_m3_s: f64) {
        if let Some((t0, q0)) = self.last {
            if t_s > t0 {
                self.volume_m3 += 0.5 * (q0 + flow_m3_s) * (t_s - t0);
            }
        }
        self.last = Some((t_s, flow_m3_s));
    }
}

#[derive(Debug, Clone)]
struct Weigh {
    fill: Box<Fill>,
    mass: SteadyWindow,
    level: SteadyWindow,
    /// The level over the last `gas_check_s`: falling with the mass settled
    /// means bubbles leaving the sample.
    level_trend: SteadyWindow,
    /// The mass over the last [`LEAK_WINDOW_S`]: falling with every valve
    /// shut means a leak.
    mass_trend: SteadyWindow,
    mass_settled: bool,
}

#[derive(Debug, Clone)]
enum Phase {
    Idle {
        start_at: Option<Duration>,
    },
    Faulted,
    Rest(Box<Rest>),
    Fill(Box<Fill>),
    Weigh(Box<Weigh>),
    /// `drain`: emptying a tank found full at rest (after an overfill or a
    /// restart mid-cycle) without measuring; the cycle begins after.
    Pressurise {
        drain: bool,
    },
    Return {
        drain: bool,
    },
    Vent,
}

impl Phase {
    fn name(&self) -> PhaseName {
        match self {
            Phase::Idle { .. } => PhaseName::Idle,
            Phase::Faulted => PhaseName::Faulted,
            Phase::Rest(_) => PhaseName::Rest,
            Phase::Fill(_) => PhaseName::Fill,
            Phase::Weigh(_) => PhaseName::Weigh,
            Phase::Pressurise { drain: true } | Phase::Return { drain: true } => PhaseName::Drain,
            Phase::Pressurise { drain: false } => PhaseName::Pressurise,
            Phase::Return { drain: false } => PhaseName::Return,
            Phase::Vent => PhaseName::Vent,
        }
    }

    /// The switched actuators' pattern in this phase (Fig. 2.1): the fill
    /// opens 6 and 10, the pressurise (of a cycle or a drain) closes 16 and
    /// opens 13 with the compressor on, the return opens 21 as well; every
    /// other phase is the safe state.
    fn valves(&self) -> Pattern {
        match self {
            Phase::Fill(_) => Pattern::FILL,
            Phase::Pressurise { .. } => Pattern::PRESSURISE,
            Phase::Return { .. } => Pattern::RETURN,
            Phase::Idle { .. }
            | Phase::Faulted
            | Phase::Rest(_)
            | Phase::Weigh(_)
            | Phase::Vent => Pattern::SAFE,
        }
    }

    /// How long the phase may last (s) and the phase its timeout names (a
    /// drain's pressurise and return are timed as the cycle's); none for
    /// idle and faulted.
    fn limit_s(&self, cfg: &StationConfig) -> Option<(PhaseName, f64)> {
        match self {
            Phase::Idle { .. } | Phase::Faulted => None,
            // A rest may wait up to a period for its slot (module `slots`).
            Phase::Rest(_) => Some((PhaseName::Rest, cfg.rest_timeout_s + cfg.cycle_period_s)),
            Phase::Fill(f) => Some((PhaseName::Fill, f.timeout_s)),
            Phase::Weigh(_) => Some((PhaseName::Weigh, cfg.weigh_timeout_s)),
            Phase::Pressurise { .. } => Some((PhaseName::Pressurise, cfg.pressurise_timeout_s)),
            Phase::Return { .. } => Some((PhaseName::Return, cfg.return_timeout_s)),
            Phase::Vent => Some((PhaseName::Vent, cfg.vent_timeout_s)),
        }
    }
}

/// A reading as the phases see it, once it is booked.
#[derive(Debug, Clone, Copy)]
enum Event {
    /// A valve reported its position.
    Valve,
    /// Gauge 5, the line.
    Line,
    /// Gauge 8, and the tube's Δp (less gauge 11 if it is used; not zeroed).
    Tube { pressure_pa: f64, dp_pa: f64 },
    /// Flow meter 9 (not zeroed).
    Flow { flow_m3_s: f64 },
    /// Gauge 20, the tank.
    Tank { pressure_pa: f64 },
    /// Level transmitter 14.
    Level { level_m: f64 },
    /// Strain gauge 19.
    Mass,
    /// Level sensor 17 went or stayed wet: the tank is full.
    Full,
    /// Level sensor 18 reads dry: the tank is empty.
    Empty,
    /// Anything else the phases ignore (gas meter 3, TT26, gauge 11, ...).
    Other,
}

/// What a phase handler decided.
#[derive(Debug)]
enum Next {
    /// Stay in this phase, its data updated.
    Stay(Phase),
    /// Move on to this phase (a phase change; its valves are commanded).
    Go(Phase),
    /// Back in this phase, an interlock trips.
    Trip(Phase, Interlock, String),
}

/// How far level 14 may rise with the inlet closed before a level above
/// high-high counts as an overfill (noise and the fill's tail are mm).
const LEVEL_RISE_AT_REST_M: f64 = 0.010;

/// One Marsh-funnel station. See the module docs for the contract.
#[derive(Debug, Clone)]
pub struct Station {
    cfg: StationConfig,
    /// The tube calibration in use (cited in every record).
    calibration: crate::calibration::CalibrationCite,
    /// Cycles run on a reference fluid to calibrate: flagged in their records.
    calibrating: bool,
    /// The calibration in progress, which its cycles' records feed.
    calibration_run: Option<crate::calibration::CalibrationRun>,
    /// Slot, nodes, liveness, bus, latch and outputs (module
    /// [`crate::shared`]).
    link: Link,
    phase: Phase,
    phase_since: Duration,
    cycle: u64,
    latest: Latest,
    actuators: Actuators,
    stop_requested: bool,
    /// Mass and level at the last rest, for the tare check.
    last_rest: Option<(f64, f64)>,
    /// What level transmitter 14 read when level sensor 17 last ended a
    /// fill: the fast finish's margin to high-high counts from it.
    ls17_trip_level_m: Option<f64>,
    /// The last density measured.
    last_density_kg_m3: Option<f64>,
    /// The last cycle's record, held until strain gauge 19's zero is
    /// confirmed at the next rest (its density depends on that zero).
    unconfirmed: Option<Box<CycleRecord>>,
    lost_at_fill_start: u64,
    /// The lowest level 14 has read since the inlet last closed (`None`
    /// while filling): a level above high-high is an overfill while filling,
    /// or when it rises from here with nothing filling (EV21 or EV6 letting
    /// mud in); a tank merely found full is drained instead.
    still_level_m: Option<f64>,
    /// The last return was a drain (no fill since): a rest that finds the
    /// tank full again trips instead of draining for ever.
    drained: bool,
    /// The next cycle's control-valve-7 steps and where they came from
    /// (module [`crate::step_plan`]).
    plan: Vec<f64>,
    plan_source: StepSource,
    /// How this mud's viscosity moves with temperature, from its records.
    thermal: ThermalHistory,
    /// When the gels were last taken (module `gel`).
    gel_schedule: gel::GelSchedule,
    /// The cycle slots of `cycle_period_s` (module `slots`), from the
    /// operator's last start; none without a period.
    slots: Option<slots::Slots>,
}

fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

/// Add a sample to a step's steady part unless it jumps away from it.
///
/// A sample further from the part's mean than five of its standard deviations
/// plus the steadiness tolerance is the start of a transient (a gas bubble, a
/// valve moving, or — when a recording is replayed — the plant already
/// answering the original station's next setpoint), not a reading of the
/// step: it stays out of the mean. The sliding window still sees it and ends
/// the steady part if the transient persists. Returns whether it was admitted.
fn admit_steady(part: &mut Stats, x: f64, rel_tol: f64, abs_tol: f64) -> bool {
    if part.count() >= 5 {
        let band = 5.0 * part.std() + rel_tol * part.mean().abs() + abs_tol;
        if (x - part.mean()).abs() > band {
            return false;
        }
    }
    part.push(x);
    true
}

/// Take a record's densities back (strain gauge 19's zero moved under
/// them), saying why.
fn withdraw_density(record: &mut CycleRecord, why: Flag) {
    record.density_kg_m3 = None;
    record.density_std_kg_m3 = None;
    record.density_flow_meter_kg_m3 = None;
    if !record.flags.contains(&why) {
        record.flags.push(why);
    }
}

/// Whether a reading flags itself bad (the instruments whose sensor fault
/// trips a required one: gauges, flow meter, level, mass, level switches).
fn reports_sensor_fault(reading: &Reading) -> bool {
    matches!(
        reading,
        Reading::Pressure {
            sensor_fault: true,
            ..
        } | Reading::Flow {
            sensor_fault: true,
            ..
        } | Reading::Level {
            sensor_fault: true,
            ..
        } | Reading::Mass {
            sensor_fault: true,
            ..
        } | Reading::LevelSwitch {
            sensor_fault: true,
            ..
        }
    )
}

fn window_stats(w: &SteadyWindow, from_s: f64) -> Stats {
    let mut s = Stats::default();
    for &(t, v) in w.samples() {
        if t >= from_s {
            s.push(v);
        }
    }
    s
}

impl Station {
    /// A station in the safe state at `now`. Queues the safe commands and an
    /// NMT start for each of its nodes.
    pub fn new(cfg: StationConfig, now: Duration) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let slot = cfg.station_slot()?;
        let use_gauge11 = cfg.use_gauge11;
        let link = Link::new(
            cfg.name.clone(),
            slot,
            Nodes {
                all: &Component::MARSH,
                required: &REQUIRED,
                // Any node of the slot: a heartbeat not operational is
                // answered with a start, a reading handled.
                heard: |_| true,
            },
            |c| c != Component::Gauge11 || use_gauge11,
            (cfg.data_timeout_s, cfg.heartbeat_timeout_s),
            Latch::new(RearmPolicy::from_config(
                cfg.rearm_after_s,
                cfg.rearm_max_per_hour,
            )),
            now,
        );
        let actuators = Actuators::new(
            slot,
            now,
            crate::config::saturating_duration_s(cfg.valve_travel_allowance_s),
            crate::config::saturating_duration_s(cfg.command_refresh_s),
            cfg.gas_line_setpoint_pa,
        );
        let mut st = Station {
            link,
            phase: Phase::Idle { start_at: None },
            phase_since: now,
            cycle: 0,
            latest: Latest::default(),
            actuators,
            stop_requested: false,
            last_rest: None,
            ls17_trip_level_m: None,
            last_density_kg_m3: None,
            unconfirmed: None,
            slots: None,
            lost_at_fill_start: 0,
            plan: cfg.fill_steps_pa.clone(),
            plan_source: match cfg.step_plan {
                StepPlanMode::Fixed => StepSource::Fixed,
                StepPlanMode::Adaptive => StepSource::Survey,
            },
            still_level_m: None,
            drained: false,
            thermal: ThermalHistory::default(),
            gel_schedule: gel::GelSchedule::default(),
            calibration: crate::calibration::CalibrationCite::nominal(&cfg),
            calibrating: false,
            calibration_run: None,
            cfg,
        };
        st.start_nodes(now);
        Ok(st)
    }

    /// The bus went away (`state`: `down` or `bus_off`, from the transport):
    /// trip to the safe state, and judge no silent instrument or unconfirmed
    /// actuator until it is back. The safe commands are queued as always; the
    /// shell cannot deliver them, so the rig's nodes must fall back on their
    /// own (they do when the station's command refresh stops).
    pub fn handle_bus_lost(&mut self, now: Duration, state: &'static str) {
        self.bus_lost(now, state);
    }

    /// The bus is back: restart every node, send every command again, count
    /// liveness and travel allowances from `now`. If the station was cycling
    /// and the bus loss is its only latched fault, it starts again after
    /// `bus_resume_s` with a clean cycle; otherwise it stays as it is.
    pub fn handle_bus_restored(&mut self, now: Duration) {
        self.bus_restored(now);
    }

    /// The shell could not listen for `gap` up to `now` (its own loop
    /// stalled: the process stopped, swapped out or starved of CPU). Silence
    /// and the actuators' travel allowances are counted on the time it
    /// listened, so a stall of the daemon is not blamed on the instruments.
    /// Evidence read after the stall (level sensor 17 wet, an overpressure)
    /// still trips at once, and an instrument that stays silent trips its
    /// bound after listening resumed.
    pub fn handle_stall(&mut self, now: Duration, gap: Duration) {
        self.link.excuse(gap, now);
        self.actuators.excuse(gap, now);
    }

    /// The configuration.
    pub fn config(&self) -> &StationConfig {
        &self.cfg
    }

    /// The bus slot this station owns.
    pub fn slot(&self) -> StationSlot {
        self.link.slot
    }

    /// The current phase.
    pub fn phase(&self) -> PhaseName {
        self.phase.name()
    }

    /// Cycles started so far.
    pub fn cycle(&self) -> u64 {
        self.cycle
    }

    /// Frames detected lost from sequence gaps since start.
    /// Use `cal` from the next cycle on (the diameter, `k_entrance` and their
    /// σ), or the configured nominal values with `None`; records cite it.
    pub fn set_calibration(&mut self, cal: Option<&crate::calibration::Calibration>) {
        match cal {
            Some(c) => {
                c.apply(&mut self.cfg);
                self.calibration = c.cite();
            }
            None => self.calibration = crate::calibration::CalibrationCite::nominal(&self.cfg),
        }
    }

    /// Run on the nominal values, citing why a calibration is not in use.
    pub fn set_calibration_problem(&mut self, problem: String) {
        self.set_calibration(None);
        self.calibration.problem = Some(problem);
    }

    /// The calibration in use.
    pub fn calibration(&self) -> &crate::calibration::CalibrationCite {
        &self.calibration
    }

    /// Run the following cycles as calibration cycles (`run` says on what
    /// and how many): their records are flagged `calibration_cycle`, and the
    /// last one carries the result, which is in use from the next cycle on.
    pub fn start_calibration(&mut self, run: crate::calibration::CalibrationRun) {
        self.calibrating = true;
        self.calibration_run = Some(run);
    }

    /// The calibration in progress, if any.
    pub fn calibration_run(&self) -> Option<&crate::calibration::CalibrationRun> {
        self.calibration_run.as_ref()
    }

    /// Feed a calibration cycle's record to the run; at its end, fit, use
    /// the result and put it in the record.
    fn calibration_cycle_done(&mut self, rec: &mut CycleRecord) {
        let Some(run) = self.calibration_run.as_mut() else {
            return;
        };
        let steps: Vec<(f64, f64, f64, f64)> = rec
            .steps
            .iter()
            .map(|s| (s.flow_m3_s, s.flow_sem_m3_s, s.dp_pa, s.dp_sem_pa))
            .collect();
        let temperature = rec.temperature_c.map(|t| (t, rec.temperature_std_c));
        if !run.add(rec.density_kg_m3, temperature, &steps) {
            return;
        }
        let outcome = match run.finish() {
            Ok(cal) => {
                self.set_calibration(Some(&cal));
                crate::record::CalibrationOutcome::Calibrated(Box::new(cal))
            }
            Err(e) => crate::record::CalibrationOutcome::Failed(e.to_string()),
        };
        rec.calibration_result = Some(outcome);
        self.calibration_run = None;
        self.calibrating = false;
    }

    pub fn lost_frames(&self) -> u64 {
        self.link.lost_frames
    }

    /// Measurements dropped since start as duplicates or as older than one
    /// already used (frames out of order).
    pub fn repeated_frames(&self) -> u64 {
        self.link.repeated_frames
    }

    /// Next output, if any.
    pub fn poll_output(&mut self) -> Option<Output> {
        self.link.poll_output()
    }

    fn send(&mut self, msgs: Vec<Message>) {
        self.link.send(msgs);
    }

    /// The earliest time [`Station::handle_timeout`] has work to do.
    pub fn poll_timeout(&self) -> Option<Duration> {
        let mut t = if self.link.bus.is_lost() {
            self.actuators.next_refresh()
        } else {
            self.actuators.deadline()
        };
        if let Some((_, limit_s)) = self.phase.limit_s(&self.cfg) {
            t = t.min(self.phase_since + crate::config::saturating_duration_s(limit_s));
        }
        match &self.phase {
            Phase::Idle {
                start_at: Some(start_at),
            } => t = t.min(*start_at),
            Phase::Faulted => {
                if let Some(d) = self.link.latch.deadline() {
                    t = t.min(d);
                }
            }
            Phase::Fill(f) => {
                if let Some(d) = f.gel.deadline() {
                    t = t.min(d);
                } else if !f.finishing || f.finish_stalled(&self.cfg) {
                    t = t.min(
                        f.step_since
                            + crate::config::saturating_duration_s(self.cfg.step_timeout_s),
                    );
                }
            }
            _ => {}
        }
        if let Some(d) = self.link.watch_deadline() {
            t = t.min(d);
        }
        Some(t)
    }

    /// An operator command.
    pub fn handle_command(&mut self, now: Duration, cmd: OperatorCommand) {
        match cmd {
            OperatorCommand::Start => match self.phase {
                Phase::Idle { .. } | Phase::Faulted => {
                    self.link.latch.clear();
                    self.stop_requested = false;
                    let start_at =
                        now + crate::config::saturating_duration_s(self.cfg.start_delay_s);
                    // An operator's start sets the rhythm afresh; a re-arm
                    // or a bus resume keeps it.
                    self.slots = slots::Slots::new(start_at, self.cfg.cycle_period_s);
                    if start_at <= now {
                        self.enter_rest(now);
                    } else {
                        // A phase change like any other (from faulted the
                        // status and the store must see the latch cleared).
                        self.transition(
                            now,
                            Phase::Idle {
                                start_at: Some(start_at),
                            },
                        );
                    }
                }
                // Cycling: a stop asked for earlier is taken back, so the
                // station cycles on after this cycle.
                _ => self.stop_requested = false,
            },
            OperatorCommand::Stop => match self.phase {
                Phase::Idle { .. } | Phase::Rest(_) => {
                    self.transition(now, Phase::Idle { start_at: None })
                }
                Phase::Faulted => {}
                _ => self.stop_requested = true,
            },
            OperatorCommand::Abort => {
                if !matches!(self.phase, Phase::Faulted) {
                    self.transition(now, Phase::Idle { start_at: None });
                }
            }
        }
    }

    /// Timers: start delay, phase and step timeouts, actuator allowances,
    /// silent instruments, command refresh.
    pub fn handle_timeout(&mut self, now: Duration) {
        let mut msgs = Vec::new();
        self.actuators.refresh_due(now, &mut msgs);
        self.send(msgs);
        if !self.link.bus.is_lost() {
            self.check_actuators(now);
        }
        self.trip_silences(now);
        self.poll_rearm(now);
        let elapsed = secs(now.saturating_sub(self.phase_since));
        let from = self.phase.name();
        let next = match std::mem::replace(&mut self.phase, Phase::Faulted) {
            Phase::Idle {
                start_at: Some(start_at),
            } if now >= start_at => Next::Go(self.rest_phase()),
            Phase::Fill(f) => self.fill_timers(now, f, elapsed),
            phase => match phase.limit_s(&self.cfg) {
                Some((name, limit_s)) if elapsed >= limit_s => Next::Trip(
                    phase,
                    Interlock::PhaseTimeout {
                        phase: name,
                        after_s: elapsed,
                    },
                    format!("{name:?} exceeded its timeout after {elapsed:.0} s"),
                ),
                _ => Next::Stay(phase),
            },
        };
        self.advance(now, from, next);
    }

    /// The fill's timers: its timeout (an overfill: level sensor 17 never
    /// came), the running gel test's, and the step's.
    fn fill_timers(&mut self, now: Duration, mut f: Box<Fill>, elapsed_s: f64) -> Next {
        if elapsed_s >= f.timeout_s {
            let message = format!("fill ran {elapsed_s:.0} s without level sensor 17");
            let interlock = Interlock::OverfillTimeout { after_s: elapsed_s };
            return Next::Trip(Phase::Fill(f), interlock, message);
        }
        if let Some(d) = f.gel.deadline() {
            if now >= d {
                self.gel_input(now, &mut f, gel::GelInput::Tick);
            }
        } else {
            let step_over =
                now >= f.step_since + crate::config::saturating_duration_s(self.cfg.step_timeout_s);
            if !f.finishing && step_over {
                self.next_step(now, &mut f, false);
            } else if step_over && f.finish_stalled(&self.cfg) {
                self.raise_finish(now, &mut f);
            }
        }
        Next::Stay(Phase::Fill(f))
    }

    /// Trip on every actuator whose report has disagreed with its command for
    /// longer than the travel allowance. Whether one did.
    fn check_actuators(&mut self, now: Duration) -> bool {
        let mismatches = self.actuators.check(now);
        let tripped = !mismatches.is_empty();
        for m in mismatches {
            let msg = format!(
                "{} commanded {} but reports {}",
                m.component, m.commanded, m.reported
            );
            let interlock = Interlock::ActuatorMismatch {
                component: m.component.tag().into(),
                commanded: m.commanded,
                reported: m.reported,
            };
            self.trip(now, interlock, msg);
        }
        tripped
    }

    /// Decode and handle a raw frame; frames of other slots and foreign or
    /// malformed frames are ignored (counted by the caller if it cares).
    pub fn handle_frame(
        &mut self,
        now: Duration,
        frame: &CanFrame,
    ) -> Result<(), protocol::DecodeError> {
        let msg = Message::try_from(frame)?;
        self.handle_message(now, &msg);
        Ok(())
    }

    /// A decoded message from the bus, received at `now`.
    pub fn handle_message(&mut self, now: Duration, msg: &Message) {
        if let Some((c, reading, required)) = self.link.arrival(now, msg) {
            self.handle_reading(now, c, reading, required);
        }
    }

    /// While the return runs (valve 21 open to the line), the tank must stay
    /// above the line: a line above the tank (a surge, gauge 5 against
    /// gauge 20) trips at once, before mud flows back. Whether it tripped.
    fn check_return_against_line(&mut self, now: Duration) -> bool {
        let (Phase::Return { .. }, Some(line_pa), Some(tank_pa)) =
            (&self.phase, self.latest.p5_pa, self.latest.p20_pa)
        else {
            return false;
        };
        if line_pa < tank_pa {
            return false;
        }
        self.trip(
            now,
            Interlock::ReturnAgainstLine { tank_pa, line_pa },
            format!(
                "line {:.0} kPa (gauge 5) above the tank {:.0} kPa (gauge 20) during the return",
                line_pa / 1e3,
                tank_pa / 1e3
            ),
        );
        true
    }

    /// A reading from instrument `c` (`required`: one the cycle cannot run
    /// without). Booked first, then checked against the interlocks, then
    /// handed to the phase, whose handler takes the phase's data and
    /// returns the next phase.
    fn handle_reading(&mut self, now: Duration, c: Component, reading: Reading, required: bool) {
        if required && reports_sensor_fault(&reading) {
            self.trip(
                now,
                Interlock::SensorFault {
                    component: c.tag().into(),
                },
                format!("{c} reports a sensor fault"),
            );
            return;
        }
        let event = self.book(now, c, reading);
        if self.interlocks(now, event) {
            return;
        }
        let from = self.phase.name();
        let next = match std::mem::replace(&mut self.phase, Phase::Faulted) {
            Phase::Rest(r) => self.rest(now, r, event),
            Phase::Fill(f) => self.fill(now, f, event),
            Phase::Weigh(w) => self.weigh(now, w, event),
            Phase::Pressurise { drain } => self.pressurise(drain, event),
            Phase::Return { drain } => self.return_to_line(drain, event),
            Phase::Vent => self.vent(event),
            idle_or_faulted => Next::Stay(idle_or_faulted),
        };
        self.advance(now, from, next);
    }

    /// Bookkeeping: the reading goes where it is kept (the last values, the
    /// actuators' reports, the still level, the phase's windows), and what
    /// the phases and the interlocks read of it comes back.
    fn book(&mut self, now: Duration, c: Component, reading: Reading) -> Event {
        let t = secs(now);
        let rel = self.cfg.steady_rel_tol;
        match (c, reading) {
            (
                Component::ValveEv6
                | Component::ValveEv10
                | Component::ValveEv13
                | Component::DeflationValve16
                | Component::ValveEv21,
                Reading::ValvePosition(p),
            ) => {
                self.actuators.handle_report(now, c, Report::Valve(p));
                Event::Valve
            }
            (Component::Compressor12, Reading::Compressor { running, fault }) => {
                self.actuators
                    .handle_report(now, c, Report::Compressor { running, fault });
                Event::Other
            }
            (Component::Gauge5, Reading::Pressure { pressure_pa, .. }) => {
                self.latest.p5_pa = Some(pressure_pa);
                Event::Line
            }
            (Component::GasMeter3, Reading::GasFlow { gas_flow_m3_s, .. }) => {
                self.latest.gas_m3_s = Some(gas_flow_m3_s);
                if let Phase::Fill(f) = &mut self.phase {
                    f.gas.push(gas_flow_m3_s);
                }
                Event::Other
            }
            (
                Component::TemperatureTransmitter26,
                Reading::Temperature {
                    temperature_c,
                    sensor_fault: false,
                },
            ) => {
                if let Phase::Fill(f) = &mut self.phase {
                    // The steps' temperature: not the gel tests' before
                    // them (a 10-min rest would stand for the steps).
                    if !f.finishing && !f.gel.active() {
                        f.temperature.push(temperature_c);
                        f.temperature_trend.push(t, temperature_c);
                    }
                }
                Event::Other
            }
            (Component::Gauge11, Reading::Pressure { pressure_pa, .. }) => {
                self.latest.p11_pa = Some(pressure_pa);
                Event::Other
            }
            (Component::Gauge8, Reading::Pressure { pressure_pa, .. }) => {
                let p11 = if self.cfg.use_gauge11 {
                    self.latest.p11_pa.unwrap_or(0.0)
                } else {
                    0.0
                };
                let dp_pa = pressure_pa - p11;
                match &mut self.phase {
                    Phase::Rest(r) => r.dp_zero.push(t, dp_pa),
                    Phase::Fill(f) if !f.gel.active() && !f.finishing => {
                        let dp = dp_pa - f.baseline.dp_zero_pa.0;
                        f.dp.push(t, dp);
                        if let Some(s) = &mut f.steady {
                            admit_steady(&mut s.dp, dp, rel, STEADY_ABS_DP_PA);
                        }
                    }
                    _ => {}
                }
                Event::Tube { pressure_pa, dp_pa }
            }
            (Component::FlowMeter9, Reading::Flow { flow_m3_s, .. }) => {
                match &mut self.phase {
                    Phase::Rest(r) => r.flow_zero.push(t, flow_m3_s),
                    Phase::Fill(f) => {
                        let q = flow_m3_s - f.baseline.flow_zero_m3_s.0;
                        f.volume.push(t, q);
                        f.last_flow_m3_s = q;
                        if !f.gel.active() && !f.finishing {
                            f.flow.push(t, q);
                            if let Some(s) = &mut f.steady {
                                admit_steady(&mut s.flow, q, rel, STEADY_ABS_FLOW_M3_S);
                            }
                        }
                    }
                    Phase::Weigh(w) => {
                        let q = flow_m3_s - w.fill.baseline.flow_zero_m3_s.0;
                        w.fill.volume.push(t, q);
                    }
                    _ => {}
                }
                Event::Flow { flow_m3_s }
            }
            (Component::Gauge20, Reading::Pressure { pressure_pa, .. }) => {
                self.latest.p20_pa = Some(pressure_pa);
                if let Phase::Rest(r) = &mut self.phase {
                    r.tank_pa.push(t, pressure_pa);
                }
                Event::Tank { pressure_pa }
            }
            (Component::LevelTransmitter14, Reading::Level { level_m, .. }) => {
                self.latest.level_m = Some(level_m);
                self.still_level_m = match self.phase {
                    Phase::Fill(_) => None,
                    _ => Some(self.still_level_m.map_or(level_m, |l| l.min(level_m))),
                };
                match &mut self.phase {
                    Phase::Rest(r) => r.level.push(t, level_m),
                    Phase::Weigh(w) => {
                        w.level.push(t, level_m);
                        if w.mass_settled {
                            w.level_trend.push(t, level_m);
                        }
                    }
                    _ => {}
                }
                Event::Level { level_m }
            }
            (Component::StrainGauge19, Reading::Mass { mass_kg, .. }) => {
                match &mut self.phase {
                    Phase::Rest(r) => r.mass.push(t, mass_kg),
                    Phase::Weigh(w) => {
                        w.mass.push(t, mass_kg);
                        w.mass_trend.push(t, mass_kg);
                    }
                    _ => {}
                }
                Event::Mass
            }
            (Component::LevelSensorHigh17, Reading::LevelSwitch { wet, .. }) => {
                self.latest.ls17_wet = Some(wet);
                if wet {
                    Event::Full
                } else {
                    Event::Other
                }
            }
            (Component::LevelSensorLow18, Reading::LevelSwitch { wet: false, .. }) => Event::Empty,
            _ => Event::Other,
        }
    }

    /// The interlocks a reading can trip, whatever the phase (module docs,
    /// "Interlocks"); whether one tripped.
    fn interlocks(&mut self, now: Duration, event: Event) -> bool {
        match event {
            Event::Valve => self.check_actuators(now),
            Event::Line => self.check_return_against_line(now),
            Event::Tube { pressure_pa, .. } => {
                // While valve 6 connects the tube to the line, gauge 8 guards the
                // line pressure; once 6 is shut the tube sees the tank and the
                // tank's limit applies. Before 6 has reported at all (a start
                // after a crash mid-pressurise: the tank still holds more
                // than the line's limit, 6 shut as the last run left it) the
                // reading may be the tank's, so the tank's limit applies
                // until the report, a fraction of a second later; the safe
                // state has commanded 6 shut in any case.
                let ev6 = Component::ValveEv6;
                let limit = if self.actuators.is_closed(ev6) || !self.actuators.has_reported(ev6) {
                    self.cfg.tank_pressure_max_pa
                } else {
                    self.cfg.line_pressure_max_pa
                };
                if pressure_pa <= limit {
                    return false;
                }
                self.trip(
                    now,
                    Interlock::LineOverpressure { pressure_pa },
                    format!(
                        "gauge 8 reads {:.0} kPa, limit {:.0} kPa",
                        pressure_pa / 1e3,
                        limit / 1e3
                    ),
                );
                true
            }
            Event::Flow { .. } => {
                // The third barrier against an overfill, independent of
                // LS17 and LT14: the flow meter's volume alone may not
                // exceed the tank up to its high-high level.
                let Phase::Fill(f) = &self.phase else {
                    return false;
                };
                let limit_m3 = self.cfg.level_high_high_m * self.cfg.tank_area_m2;
                let volume_m3 = f.volume.volume_m3;
                if volume_m3 <= limit_m3 {
                    return false;
                }
                self.trip(
                    now,
                    Interlock::OverfillVolume { volume_m3 },
                    format!(
                        "flow meter 9 counted {:.3} L into the tank, more than its {:.3} L up to high-high",
                        volume_m3 * 1e3,
                        limit_m3 * 1e3
                    ),
                );
                true
            }
            Event::Tank { pressure_pa } => {
                if pressure_pa > self.cfg.tank_pressure_max_pa {
                    self.trip(
                        now,
                        Interlock::TankOverpressure { pressure_pa },
                        format!(
                            "gauge 20 reads {:.0} kPa, limit {:.0} kPa",
                            pressure_pa / 1e3,
                            self.cfg.tank_pressure_max_pa / 1e3
                        ),
                    );
                    return true;
                }
                self.check_return_against_line(now)
            }
            Event::Level { level_m } => {
                if level_m < self.cfg.level_low_low_m && matches!(self.phase, Phase::Return { .. })
                {
                    self.trip(
                        now,
                        Interlock::ReturnBelowLowLow { level_m },
                        format!(
                            "level 14 reads {:.1} mm in the return, low-low {:.1} mm: level sensor 18 did not end it",
                            level_m * 1e3,
                            self.cfg.level_low_low_m * 1e3
                        ),
                    );
                    return true;
                }
                let filling = matches!(self.phase, Phase::Fill(_));
                let rising = self
                    .still_level_m
                    .is_some_and(|l| level_m > l + LEVEL_RISE_AT_REST_M);
                if level_m <= self.cfg.level_high_high_m || !(filling || rising) {
                    return false;
                }
                self.trip(
                    now,
                    Interlock::OverfillLevel { level_m },
                    format!(
                        "level 14 reads {:.1} mm, high-high {:.1} mm",
                        level_m * 1e3,
                        self.cfg.level_high_high_m * 1e3
                    ),
                );
                true
            }
            Event::Mass => {
                let Phase::Weigh(w) = &self.phase else {
                    return false;
                };
                let Some((_, slope, se, span)) = w.mass_trend.trend() else {
                    return false;
                };
                if !(span > 0.9 * LEAK_WINDOW_S
                    && slope < -LEAK_RATE_KG_S
                    && slope < -4.0 * se
                    && self.actuators.settled())
                {
                    return false;
                }
                self.trip(
                    now,
                    Interlock::TankLeak {
                        mass_rate_kg_s: slope,
                    },
                    format!(
                        "strain gauge 19: the tank loses {:.1} g/s with every valve shut",
                        -slope * 1e3
                    ),
                );
                true
            }
            Event::Full | Event::Empty | Event::Other => false,
        }
    }

    /// Rest: the zeroes settle; when they have, a fill (or a drain).
    fn rest(&mut self, now: Duration, r: Box<Rest>, event: Event) -> Next {
        match event {
            Event::Level { .. } | Event::Mass => self.finish_rest(now, r),
            _ => Next::Stay(Phase::Rest(r)),
        }
    }

    /// Fill: the gel tests, then the steps of control valve 7, until level
    /// sensor 17 says the tank is full.
    fn fill(&mut self, now: Duration, mut f: Box<Fill>, event: Event) -> Next {
        let t = secs(now);
        match event {
            Event::Full => {
                self.ls17_trip_level_m = self.latest.level_m;
                return Next::Go(self.weigh_phase(f));
            }
            Event::Flow { .. } if f.finishing => self.watch_fast_finish(&mut f),
            Event::Tube { dp_pa, .. } if f.gel.active() => {
                let dp = dp_pa - f.baseline.dp_zero_pa.0;
                self.gel_input(now, &mut f, gel::GelInput::Dp(t, dp));
            }
            Event::Flow { flow_m3_s } if f.gel.active() => {
                let q = flow_m3_s - f.baseline.flow_zero_m3_s.0;
                self.gel_input(now, &mut f, gel::GelInput::Flow(t, q));
            }
            Event::Tube { .. } | Event::Flow { .. } if !f.finishing => {
                self.evaluate_step(now, &mut f);
            }
            _ => {}
        }
        Next::Stay(Phase::Fill(f))
    }

    /// Weigh: strain gauge 19 settles; then the record, and the pressurise.
    fn weigh(&mut self, now: Duration, w: Box<Weigh>, event: Event) -> Next {
        match event {
            Event::Mass => self.finish_weigh(now, w),
            _ => Next::Stay(Phase::Weigh(w)),
        }
    }

    /// Pressurise: until gauge 20 exceeds the line (gauge 5) by the margin.
    fn pressurise(&mut self, drain: bool, event: Event) -> Next {
        // Without a line reading the return would be a guess: wait.
        if let (Event::Tank { pressure_pa }, Some(line_pa)) = (event, self.latest.p5_pa) {
            if pressure_pa >= line_pa + self.cfg.return_margin_pa {
                return Next::Go(Phase::Return { drain });
            }
        }
        Next::Stay(Phase::Pressurise { drain })
    }

    /// Return: valve 21 open until level sensor 18 goes dry.
    fn return_to_line(&mut self, drain: bool, event: Event) -> Next {
        match event {
            Event::Empty => {
                self.drained = drain;
                Next::Go(Phase::Vent)
            }
            _ => Next::Stay(Phase::Return { drain }),
        }
    }

    /// Vent: until gauge 20 reads atmospheric; then a rest, or idle if a
    /// stop was asked for.
    fn vent(&mut self, event: Event) -> Next {
        match event {
            Event::Tank { pressure_pa } if pressure_pa < self.cfg.vent_atmospheric_pa => {
                if self.stop_requested {
                    self.stop_requested = false;
                    Next::Go(Phase::Idle { start_at: None })
                } else {
                    Next::Go(self.rest_phase())
                }
            }
            _ => Next::Stay(Phase::Vent),
        }
    }

    /// Put a handler's decision into effect; `from` is the phase it handled.
    fn advance(&mut self, now: Duration, from: PhaseName, next: Next) {
        match next {
            Next::Stay(phase) => self.phase = phase,
            Next::Go(phase) => self.set_phase(now, from, phase),
            Next::Trip(phase, interlock, message) => {
                self.phase = phase;
                self.trip(now, interlock, message);
            }
        }
    }

    fn transition(&mut self, now: Duration, next: Phase) {
        let from = self.phase.name();
        self.set_phase(now, from, next);
    }

    /// The held record goes out flagged [`Flag::DensityUnconfirmed`]: no
    /// rest will confirm its zero (the station stops, trips or shuts down).
    fn flush_unconfirmed(&mut self) {
        if let Some(mut record) = self.unconfirmed.take() {
            record.flags.push(Flag::DensityUnconfirmed);
            self.link.push(Output::Record(record));
        }
    }

    /// Enter `next` at `now` (from `from`): its valves, control valve 7
    /// closed outside the fill, the phase change; a fill then sets its
    /// first setpoint.
    fn set_phase(&mut self, now: Duration, from: PhaseName, next: Phase) {
        if matches!(next, Phase::Idle { .. } | Phase::Faulted) {
            self.flush_unconfirmed();
        }
        self.phase = next;
        self.phase_since = now;
        let mut msgs = Vec::new();
        self.actuators.apply(now, self.phase.valves(), &mut msgs);
        let first_pa = match &self.phase {
            // Invariant: a plan has at least one step (validated config,
            // and `step_plan::next_plan` never returns an empty one).
            Phase::Fill(f) => Some(f.gel.cv7_pa().unwrap_or(f.plan[0])),
            _ => {
                self.actuators.set_cv7(0.0, &mut msgs);
                None
            }
        };
        self.send(msgs);
        let to = self.phase.name();
        self.link.phase_change(now, from, to, self.cycle);
        if let Some(p) = first_pa {
            self.set_cv7(p);
        }
    }

    /// Control valve 7's setpoint (a frame if it changed).
    fn set_cv7(&mut self, pressure_pa: f64) {
        let mut msgs = Vec::new();
        self.actuators.set_cv7(pressure_pa, &mut msgs);
        self.send(msgs);
    }

    fn enter_rest(&mut self, now: Duration) {
        let rest = self.rest_phase();
        self.transition(now, rest);
    }

    /// A new rest, its windows empty.
    fn rest_phase(&mut self) -> Phase {
        // A rest starts the watch for mud coming in afresh (after an
        // operator start the level may have jumped while faulted).
        self.still_level_m = None;
        let w = self.cfg.steady_window_s;
        Phase::Rest(Box::new(Rest {
            mass: SteadyWindow::new(w),
            level: SteadyWindow::new(w),
            dp_zero: SteadyWindow::new(w),
            flow_zero: SteadyWindow::new(w),
            tank_pa: SteadyWindow::new(w),
            waiting_for_slot: false,
        }))
    }

    /// The rest is over once its zeroes are steady: the baseline, the last
    /// cycle's record confirmed, and the fill (or a drain of a full tank).
    fn finish_rest(&mut self, now: Duration, mut r: Box<Rest>) -> Next {
        if secs(now - self.phase_since) < self.cfg.rest_min_s || !self.actuators.settled() {
            return Next::Stay(Phase::Rest(r));
        }
        let rel = self.cfg.weigh_rel_tol;
        // Zeroes count only once the vent's tail has died away (gauge 20 flat).
        if !(r.mass.is_steady(rel, STEADY_ABS_MASS_KG)
            && r.level.is_steady(rel, STEADY_ABS_LEVEL_M)
            && r.tank_pa.is_steady(0.0, STEADY_ABS_DP_PA)
            && r.dp_zero.is_steady(0.0, STEADY_ABS_DP_PA)
            && r.flow_zero.is_steady(0.0, STEADY_ABS_FLOW_M3_S))
        {
            return Next::Stay(Phase::Rest(r));
        }
        let [m, l, z, q] =
            [&r.mass, &r.level, &r.dp_zero, &r.flow_zero].map(|w| window_stats(w, f64::MIN));
        // A tank found full (level sensor 17 wet, or above high-high after
        // an overfill): empty it first; a fill from there would measure
        // nothing and could overflow.
        if self.latest.ls17_wet == Some(true) || l.mean() > self.cfg.level_high_high_m {
            if self.drained {
                // Drained and still full: a level instrument is lying (LS17
                // stuck wet, LT14 stuck high). Draining again would loop.
                let level_m = l.mean();
                let ls17_wet = self.latest.ls17_wet == Some(true);
                let message = format!(
                    "tank still full after a drain: level 14 reads {:.1} mm, level sensor 17 {}",
                    level_m * 1e3,
                    if ls17_wet { "wet" } else { "dry" }
                );
                let interlock = Interlock::FullAfterDrain { level_m, ls17_wet };
                return Next::Trip(Phase::Rest(r), interlock, message);
            }
            tracing::info!(station = %self.cfg.name, level_m = l.mean(), "tank full at rest: drain first");
            return Next::Go(Phase::Pressurise { drain: true });
        }
        let baseline = Baseline {
            mass_kg: (m.mean(), m.std_of_mean()),
            level_m: (l.mean(), l.std_of_mean()),
            dp_zero_pa: (z.mean(), z.std_of_mean()),
            flow_zero_m3_s: (q.mean(), q.std_of_mean()),
            flow_noise_m3_s: q.std(),
        };
        // Strain gauge 19's zero: from the last rest to this one the mass
        // may change only by the mud the level says the tank holds.
        // That confirms (or withdraws) the last cycle's density, which was
        // held for it; the new cycle starts from this zero.
        if !r.waiting_for_slot {
            let mut moved = false;
            if let (Some((m0, l0)), Some(rho)) = (self.last_rest, self.last_density_kg_m3) {
                let unexplained_kg =
                    (m.mean() - m0) - rho * self.cfg.tank_area_m2 * (l.mean() - l0);
                if unexplained_kg.abs() > self.cfg.tare_tolerance_kg {
                    tracing::warn!(station = %self.cfg.name, unexplained_kg, "strain gauge 19's zero moved since the last rest");
                    moved = true;
                }
            }
            if let Some(mut record) = self.unconfirmed.take() {
                if moved {
                    withdraw_density(&mut record, Flag::TareMoved);
                }
                self.link.push(Output::Record(record));
            }
        }
        // Ready, the last record out: with a period the fill waits for its
        // slot, the windows (and so the zeroes) still taking samples. The
        // tare check has been made against this rest; it is not repeated.
        if let Some(slots) = self.slots.as_mut() {
            if now < slots.fill_at(now) {
                r.waiting_for_slot = true;
                return Next::Stay(Phase::Rest(r));
            }
            slots.take(now);
        }
        self.last_rest = Some((m.mean(), l.mean()));
        self.drained = false;
        self.cycle += 1;
        self.lost_at_fill_start = self.link.lost_frames;
        Next::Go(Phase::Fill(Box::new(self.fill_phase(now, baseline))))
    }

    /// A new fill from `baseline`, with the gel tests that are due.
    fn fill_phase(&mut self, now: Duration, baseline: Baseline) -> Fill {
        let w = self.cfg.steady_window_s;
        let mut fill = Fill {
            baseline,
            started: now,
            step: 0,
            step_since: now,
            dp: SteadyWindow::new(w),
            flow: SteadyWindow::new(w),
            steady: None,
            steps: Vec::new(),
            finishing: false,
            fast_finish: None,
            flags: Vec::new(),
            volume: FlowVolume::default(),
            gas: Stats::default(),
            plan: self.plan.clone(),
            plan_source: self.plan_source,
            finish_pa: 0.0,
            last_flow_m3_s: 0.0,
            temperature: TemperatureSpan::default(),
            temperature_trend: TemperatureTrend::default(),
            gel: gel::GelRun::default(),
            timeout_s: self.cfg.fill_timeout_s,
        };
        // A survey (the first cycle of an adaptive plan) learns the mud: its
        // top step may not move it (a heavy mud flows at none of the
        // configured steps), so it would not shear. The gels wait for a
        // plan known to flow.
        let tests = if fill.plan_source == StepSource::Survey {
            Vec::new()
        } else {
            self.gel_schedule.due(&self.cfg.gel, now)
        };
        if !tests.is_empty() {
            let g = &self.cfg.gel;
            fill.timeout_s += tests
                .iter()
                .map(|&(_, rest_s)| gel::GelTest::budget_s(g, rest_s))
                .sum::<f64>();
            let top_pa = fill.plan.iter().copied().fold(0.0, f64::max);
            let setup = gel::GelSetup::new(
                g,
                top_pa,
                baseline.flow_noise_m3_s,
                baseline.dp_zero_pa.1,
                self.cfg.pressure_gain_rel_std,
                self.cfg.tube_constant_rel_std,
                self.cfg.tube_diameter_m,
                self.cfg.tube_length_m,
            );
            fill.gel = gel::GelRun::new(tests, setup, now);
        }
        fill
    }

    /// The step is measured once Δp and flow have been steady for
    /// `step_steady_s`.
    fn evaluate_step(&mut self, now: Duration, f: &mut Fill) {
        let rel = self.cfg.steady_rel_tol;
        let steady =
            f.dp.is_steady(rel, STEADY_ABS_DP_PA) && f.flow.is_steady(rel, STEADY_ABS_FLOW_M3_S);
        if !steady {
            f.steady = None;
            return;
        }
        if f.steady.is_none() {
            let from_s =
                f.dp.start_s()
                    .unwrap_or(0.0)
                    .max(f.flow.start_s().unwrap_or(0.0));
            f.steady = Some(SteadyPart {
                from_s,
                dp: window_stats(&f.dp, from_s),
                flow: window_stats(&f.flow, from_s),
            });
        }
        let Some(s) = &f.steady else { return };
        if secs(now) - s.from_s >= self.cfg.step_steady_s {
            self.next_step(now, f, true);
        }
    }

    /// Close the current step (measured or timed out) and move to the next.
    fn next_step(&mut self, now: Duration, f: &mut Fill, measured: bool) {
        let (q_step, p_step) = rounding_steps(
            self.cfg.flow_resolution_m3_s,
            self.cfg.pressure_resolution_pa,
        );
        let setpoint_pa = f.plan[f.step];
        if measured {
            if let Some(s) = f.steady.take() {
                f.steps.push(MeasuredStep {
                    setpoint_pa,
                    means: StepMeans {
                        flow_m3_s: s.flow.mean(),
                        flow_sem_m3_s: s.flow.std_of_mean_quantised(q_step),
                        dp_pa: s.dp.mean(),
                        dp_sem_pa: s.dp.std_of_mean_quantised(p_step),
                    },
                    steady_s: secs(now) - s.from_s,
                    samples: s.dp.count(),
                    mid_s: 0.5 * (s.from_s + secs(now)),
                });
            }
        } else if !f.flags.contains(&Flag::StepNotSteady) {
            f.flags.push(Flag::StepNotSteady);
        }
        f.steady = None;
        f.dp.clear();
        f.flow.clear();
        f.step += 1;
        f.step_since = now;
        let next = if f.step < f.plan.len() {
            f.plan[f.step]
        } else {
            f.finishing = true;
            let finish_pa = match (self.cfg.fill_finish_pa, f.plan_source) {
                // Adapted steps may sit above the configured finish, which
                // a yield-stress mud might not flow at.
                (Some(p), StepSource::Adapted { .. } | StepSource::Raised { .. }) => {
                    p.max(setpoint_pa)
                }
                (finish, _) => finish.unwrap_or(setpoint_pa),
            };
            f.fast_finish = self.fast_finish(f, finish_pa);
            f.finish_pa = match f.fast_finish {
                Some(ff) => self.fast_finish_pa(f, ff, finish_pa),
                None => finish_pa,
            };
            f.finish_pa
        };
        self.set_cv7(next);
    }

    /// The fast finish's flow limit for `f` (module docs of
    /// [`StationConfig::fill_finish_fast`]): half the volume from LS17's
    /// last trip level to high-high, in the valves' travel allowance. None
    /// when it is off, LS17 has not tripped yet, or there is no margin.
    fn fast_finish(&self, f: &Fill, fallback_pa: f64) -> Option<FastFinish> {
        if !self.cfg.fill_finish_fast {
            return None;
        }
        let margin_m = self.cfg.level_high_high_m - self.ls17_trip_level_m?;
        let flow_max_m3_s = FINISH_MARGIN_SHARE * self.cfg.tank_area_m2 * margin_m
            / self.cfg.valve_travel_allowance_s.max(f64::MIN_POSITIVE);
        let top = f
            .steps
            .iter()
            .max_by(|a, b| a.means.flow_m3_s.total_cmp(&b.means.flow_m3_s))?;
        (margin_m > 0.0 && flow_max_m3_s > top.means.flow_m3_s).then_some(FastFinish {
            flow_max_m3_s,
            fallback_pa,
        })
    }

    /// The fast finish's setpoint: the top step's, scaled by the Δp that
    /// [`FINISH_AIM_SHARE`] of the flow limit needs on the local power law of the two highest steps
    /// (`Δp ∝ Qⁿ′`, `n′` clamped to 0.1–1, so a mud that thins further or a
    /// flow that turns turbulent gives less flow than predicted, not more),
    /// capped; never below `floor_pa` (the finish without it).
    fn fast_finish_pa(&self, f: &Fill, ff: FastFinish, floor_pa: f64) -> f64 {
        let mut steps: Vec<&MeasuredStep> = f
            .steps
            .iter()
            .filter(|s| s.means.flow_m3_s > PLAN_FLOW_MIN_M3_S && s.means.dp_pa > 0.0)
            .collect();
        steps.sort_by(|a, b| a.means.flow_m3_s.total_cmp(&b.means.flow_m3_s));
        let [.., lo, hi] = steps.as_slice() else {
            return floor_pa;
        };
        let (q1, q2) = (lo.means.flow_m3_s, hi.means.flow_m3_s);
        let (p1, p2) = (lo.means.dp_pa, hi.means.dp_pa);
        if q2 <= q1 * (1.0 + 1e-6) || p2 <= p1 {
            return floor_pa;
        }
        let n_local = ((p2 / p1).ln() / (q2 / q1).ln()).clamp(0.1, 1.0);
        let aim_m3_s = FINISH_AIM_SHARE * ff.flow_max_m3_s;
        if aim_m3_s <= q2 {
            return floor_pa;
        }
        let rise = (aim_m3_s / q2).powf(n_local).min(FINISH_RISE_MAX);
        (hi.setpoint_pa * rise)
            .min(PLAN_LINE_SHARE * self.cfg.line_pressure_max_pa)
            .max(floor_pa)
    }

    /// A fast finish that flows more than its limit (the mud thinner at
    /// the higher setpoint than its steps said): back to the finish
    /// without it.
    fn watch_fast_finish(&mut self, f: &mut Fill) {
        if let Some(ff) = f.fast_finish {
            if f.last_flow_m3_s > ff.flow_max_m3_s {
                tracing::info!(station = %self.cfg.name, flow_m3_s = f.last_flow_m3_s, "fast finish above its flow limit: back to the top step");
                f.fast_finish = None;
                f.finish_pa = ff.fallback_pa;
                self.set_cv7(ff.fallback_pa);
            }
        }
    }

    /// The mud hardly flows at the finish setpoint: double it, up to the
    /// plan's ceiling.
    fn raise_finish(&mut self, now: Duration, f: &mut Fill) {
        let ceiling = PLAN_LINE_SHARE * self.cfg.line_pressure_max_pa;
        f.finish_pa = (2.0 * f.finish_pa).min(ceiling);
        f.step_since = now;
        let next = f.finish_pa;
        tracing::info!(station = %self.cfg.name, finish_pa = next, "no flow at the finish: raised");
        self.set_cv7(next);
    }

    /// The weigh after `fill` (level sensor 17 ended it).
    fn weigh_phase(&mut self, mut fill: Box<Fill>) -> Phase {
        if !fill.finishing {
            fill.flags.push(Flag::FillEndedEarly);
        }
        let w = self.cfg.steady_window_s;
        Phase::Weigh(Box::new(Weigh {
            fill,
            mass: SteadyWindow::new(w),
            level: SteadyWindow::new(w),
            level_trend: SteadyWindow::new(self.cfg.gas_check_s),
            mass_trend: SteadyWindow::new(LEAK_WINDOW_S),
            mass_settled: false,
        }))
    }

    /// The weigh is over once the mass and the level are steady (and the
    /// level watched long enough for gas): the record, and the pressurise.
    fn finish_weigh(&mut self, now: Duration, mut w: Box<Weigh>) -> Next {
        let rel = self.cfg.weigh_rel_tol;
        if !self.actuators.settled() || !w.mass.is_steady(rel, STEADY_ABS_MASS_KG) {
            return Next::Stay(Phase::Weigh(w));
        }
        w.mass_settled = true;
        let watched_s = w.level_trend.trend().map_or(0.0, |t| t.3);
        if !w.level.is_steady(rel, STEADY_ABS_LEVEL_M) || watched_s < 0.9 * self.cfg.gas_check_s {
            return Next::Stay(Phase::Weigh(w));
        }
        let mut record = self.build_record(now, &w);
        if record.density_kg_m3.is_some() {
            self.last_density_kg_m3 = record.density_kg_m3;
        }
        // Its viscosity at its temperature teaches the coefficient, unless
        // the flow was not the laminar one the curve assumes or gas was in it.
        if let (Some(t), Some(v), Some(sd)) = (
            record.temperature_c,
            record.viscosity_pa_s,
            record.viscosity_std_pa_s,
        ) {
            if !record.flags.iter().any(|f| {
                matches!(
                    f,
                    Flag::Turbulent | Flag::GasSuspected | Flag::FramesLost | Flag::NoFlowCurve
                )
            }) {
                self.thermal.push(t, v, sd);
            }
        }
        if self.cfg.step_plan == StepPlanMode::Adaptive {
            self.adapt_plan(&record, &w.fill.plan);
        }
        if self.calibrating {
            self.calibration_cycle_done(&mut record);
        }
        // A density rests on strain gauge 19's zero, which the next rest
        // confirms: the record waits for it. Without a density there is
        // nothing to confirm, and the record goes at once.
        self.flush_unconfirmed();
        if record.density_kg_m3.is_some() || record.density_flow_meter_kg_m3.is_some() {
            self.unconfirmed = Some(Box::new(record));
        } else {
            self.link.push(Output::Record(Box::new(record)));
        }
        Next::Go(Phase::Pressurise { drain: false })
    }

    fn build_record(&self, now: Duration, w: &Weigh) -> CycleRecord {
        let cfg = &self.cfg;
        let fill = &w.fill;
        let mass = window_stats(&w.mass, f64::MIN);
        let level = window_stats(&w.level, f64::MIN);
        let mut flags = fill.flags.clone();
        let d = DensityInputs {
            mass_start_kg: fill.baseline.mass_kg,
            mass_end_kg: (mass.mean(), mass.std_of_mean()),
            level_start_m: fill.baseline.level_m,
            level_end_m: (level.mean(), level.std_of_mean()),
            tank_area_m2: cfg.tank_area_m2,
            tank_area_rel_std: cfg.tank_area_rel_std,
            mass_gain_rel_std: cfg.mass_gain_rel_std,
            level_gain_rel_std: cfg.level_gain_rel_std,
        };
        let density = rheology::density(&d);
        let dm = mass.mean() - fill.baseline.mass_kg.0;
        let fm_volume = fill.volume.volume_m3;
        if let Some((_, _, v_level)) = density {
            if (v_level - fm_volume).abs() > cfg.volume_mismatch_tolerance * v_level {
                flags.push(Flag::VolumeMismatch);
            }
        }
        // A density no drilling fluid has is an instrument's fault; a moved
        // zero, or level and flow meter disagreeing on the volume, make any
        // density wrong: give none, and say why.
        let density = match density {
            _ if flags.contains(&Flag::TareMoved) || flags.contains(&Flag::VolumeMismatch) => None,
            Some((rho, ..)) if !(cfg.density_min_kg_m3..=cfg.density_max_kg_m3).contains(&rho) => {
                flags.push(Flag::DensityImplausible);
                None
            }
            None => {
                flags.push(Flag::NoDensity);
                None
            }
            ok => ok,
        };
        // Mass settled but the level falling: bubbles leaving the sample. The
        // fall must stand 4 standard errors out of the noise and exceed 0.1 mm.
        if let Some((_, slope, se, span)) = w.level_trend.trend() {
            if slope < -4.0 * se && -slope * span > 1e-4 {
                flags.push(Flag::GasSuspected);
            }
        }
        let tube = TubeGeometry {
            diameter_m: cfg.tube_diameter_m,
            length_m: cfg.tube_length_m,
        };
        let (rho, rho_std) = density.map_or((1000.0, 1000.0), |(r, u, _)| (r, u));
        let setup = FlowCurveSetup {
            tube,
            density_kg_m3: rho,
            density_std_kg_m3: rho_std,
            // Replaced by `α(n′) + k_entrance` (or the override) below.
            entrance_loss_k: cfg.end_loss_k_nominal(),
            entrance_loss_k_std: 0.0,
            tube_constant_rel_std: cfg.tube_constant_rel_std,
            dp_gain_rel_std: cfg.pressure_gain_rel_std,
            dp_zero_std_pa: fill.baseline.dp_zero_pa.1,
            flow_gain_rel_std: cfg.flow_gain_rel_std,
            flow_zero_std_m3_s: fill.baseline.flow_zero_m3_s.1,
            reference_shear_rate_1_s: cfg.reference_shear_rate_1_s,
            max_n_std: cfg.max_n_std,
            yield_floor_pa: 0.0,
            noise_known: true,
        };
        // A step that did not flow (under 0.005 mL/s through flow meter 9) with
        // its pressure drop standing is not a point of the flow curve but a
        // bound: the yield stress is at least its wall stress. Without the
        // pressure drop (the line lost) it is a failed step, and stays in.
        let (flowing, stopped): (Vec<&MeasuredStep>, Vec<&MeasuredStep>) = fill
            .steps
            .iter()
            .partition(|s| s.means.flow_m3_s > NO_FLOW_M3_S || s.means.dp_pa < 0.5 * s.setpoint_pa);
        let no_flow_dp_pa: Vec<f64> = stopped.iter().map(|s| s.means.dp_pa).collect();
        let setup = FlowCurveSetup {
            yield_floor_pa: no_flow_dp_pa
                .iter()
                .map(|&dp| tube.wall_shear_stress_pa(dp))
                .fold(0.0, f64::max),
            ..setup
        };
        // The flowline drifted while the steps were measured: each step is
        // brought to the fill's mean temperature with the coefficient this
        // mud's records taught (module `temperature`), its uncertainty
        // added to the step's; with no coefficient yet, a drift the steps'
        // noise may not hide is flagged.
        let temperature = fill.temperature.summary(cfg.temperature_accuracy_std_c);
        let coefficient = self.thermal.coefficient();
        let step_temperature_c = |s: &MeasuredStep| fill.temperature_trend.at(s.mid_s);
        let step_range_c = {
            let ts = flowing.iter().filter_map(|s| step_temperature_c(s));
            let (lo, hi) = ts.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
                (lo.min(t), hi.max(t))
            });
            (hi - lo).max(0.0)
        };
        let mut corrected_with = None;
        let means: Vec<StepMeans> = flowing
            .iter()
            .map(
                |s| match (temperature, coefficient, step_temperature_c(s)) {
                    (Some(fill_t), Some(c), Some(step_t)) => {
                        corrected_with = Some(c);
                        let dt = step_t - fill_t.temperature_c;
                        let dp_pa = s.means.dp_pa * (-c.per_c * dt).exp();
                        StepMeans {
                            dp_pa,
                            dp_sem_pa: s.means.dp_sem_pa.hypot(dp_pa * c.std_per_c * dt),
                            ..s.means
                        }
                    }
                    _ => s.means,
                },
            )
            .collect();
        if corrected_with.is_none() && step_range_c > cfg.temperature_drift_max_c {
            flags.push(Flag::TemperatureDrift);
        }
        let curve = rheology::flow_curve_with_end_loss(&means, &setup, cfg.end_loss());
        if flowing.len() < 2 {
            flags.push(Flag::TooFewSteps);
        } else if curve.is_none() {
            // Steps were measured but gave nothing (no flow or no pressure
            // drop: the line lost its pressure mid-fill): say so.
            flags.push(Flag::NoFlowCurve);
        }
        let mut steps = Vec::new();
        let mut reynolds_max: Option<f64> = None;
        if let Some(c) = &curve {
            if c.n_unresolved && flowing.len() >= 2 {
                flags.push(Flag::NUnresolved);
            }
            for (s, dv) in flowing.iter().zip(&c.steps) {
                reynolds_max = Some(reynolds_max.map_or(dv.reynolds, |r| r.max(dv.reynolds)));
                if dv.kinetic_energy_pa > cfg.kinetic_energy_flag_fraction * s.means.dp_pa
                    && !flags.contains(&Flag::KineticEnergyLarge)
                {
                    flags.push(Flag::KineticEnergyLarge);
                }
                steps.push(StepRecord {
                    setpoint_pa: s.setpoint_pa,
                    flow_m3_s: s.means.flow_m3_s,
                    flow_sem_m3_s: s.means.flow_sem_m3_s,
                    dp_pa: s.means.dp_pa,
                    dp_sem_pa: s.means.dp_sem_pa,
                    kinetic_energy_pa: dv.kinetic_energy_pa,
                    viscosity_pa_s: dv.viscosity_pa_s,
                    viscosity_std_pa_s: dv.viscosity_std_pa_s,
                    wall_shear_stress_pa: dv.wall_shear_stress_pa,
                    apparent_shear_rate_1_s: dv.apparent_shear_rate_1_s,
                    true_shear_rate_1_s: dv.true_shear_rate_1_s,
                    reynolds: dv.reynolds,
                    steady_s: s.steady_s,
                    samples: s.samples,
                    temperature_c: step_temperature_c(s),
                });
            }
            let re = reynolds_max
                .unwrap_or(0.0)
                .max(c.reynolds_metzner_reed_max.unwrap_or(0.0));
            if rheology::turbulence_suspected(re, c.n_prime_estimate, cfg.laminar_reynolds_max) {
                flags.push(Flag::Turbulent);
            }
            if c.model_misfit {
                flags.push(Flag::ModelMisfit);
            }
        }
        let lost = self
            .link
            .lost_frames
            .saturating_sub(self.lost_at_fill_start);
        if lost > 0 {
            flags.push(Flag::FramesLost);
        }
        if temperature.is_none() {
            flags.push(Flag::NoTemperature);
        }
        flags.sort();
        flags.dedup();
        let mut record = CycleRecord {
            station: cfg.name.clone(),
            cycle: self.cycle,
            fill_started_s: secs(fill.started),
            finished_s: secs(now),
            viscosity_pa_s: curve.as_ref().map(|c| c.viscosity_pa_s),
            viscosity_std_pa_s: curve.as_ref().map(|c| c.viscosity_std_pa_s),
            reference_shear_rate_1_s: curve
                .as_ref()
                .map_or(cfg.reference_shear_rate_1_s, |c| c.viscosity_shear_rate_1_s),
            model: curve.as_ref().and_then(|c| c.model),
            yield_stress_pa: curve.as_ref().and_then(|c| c.yield_stress_pa),
            yield_stress_std_pa: curve.as_ref().and_then(|c| c.yield_stress_std_pa),
            yield_stress_ci95: curve.as_ref().and_then(|c| c.yield_stress_ci95),
            density_kg_m3: density.map(|d| d.0),
            density_std_kg_m3: density.map(|d| d.1),
            density_flow_meter_kg_m3: (fm_volume > 0.0 && density.is_some())
                .then(|| dm / fm_volume),
            fill_volume_level_m3: density.map(|d| d.2),
            fill_volume_flow_meter_m3: fm_volume,
            flow_behaviour_n: curve.as_ref().and_then(|c| c.flow_behaviour_n),
            flow_behaviour_n_std: curve.as_ref().and_then(|c| c.flow_behaviour_n_std),
            flow_behaviour_n_ci95: curve.as_ref().and_then(|c| c.flow_behaviour_n_ci95),
            consistency_k_pa_sn: curve.as_ref().and_then(|c| c.consistency_k_pa_sn),
            consistency_k_std_pa_sn: curve.as_ref().and_then(|c| c.consistency_k_std_pa_sn),
            consistency_k_ci95: curve.as_ref().and_then(|c| c.consistency_k_ci95),
            shear_rate_range_1_s: curve.as_ref().and_then(|c| c.shear_rate_range_1_s),
            consistency_k_prime_pa_sn: curve.as_ref().and_then(|c| c.consistency_k_prime_pa_sn),
            reynolds_max,
            reynolds_metzner_reed_max: curve.as_ref().and_then(|c| c.reynolds_metzner_reed_max),
            fit_chi2_per_dof: curve.as_ref().and_then(|c| c.fit_chi2_per_dof),
            separated_gas_m3_s: (fill.gas.count() > 0).then(|| fill.gas.mean()),
            temperature_c: temperature.map(|t| t.temperature_c),
            temperature_std_c: temperature.map(|t| t.temperature_std_c),
            temperature_coefficient_per_c: corrected_with.map(|c| c.per_c),
            temperature_coefficient_std_per_c: corrected_with.map(|c| c.std_per_c),
            step_plan: fill.plan_source,
            no_flow_dp_pa,
            yield_stress_floor_pa: (setup.yield_floor_pa > 0.0).then_some(setup.yield_floor_pa),
            steps,
            flags,
            lost_frames: lost,
            gel_10s_pa: None,
            gel_10s_std_pa: None,
            gel_10s_floor_pa: None,
            gel_10s_rest_s: None,
            gel_10s_ramp_pa_s: None,
            gel_10min_pa: None,
            gel_10min_std_pa: None,
            gel_10min_floor_pa: None,
            gel_10min_rest_s: None,
            gel_10min_ramp_pa_s: None,
            calibration: self.calibration.clone(),
            calibration_cycle: self.calibrating,
            calibration_result: None,
        };
        fill.gel.fill_record(&mut record);
        record.flags.sort();
        record.flags.dedup();
        record
    }

    /// Feed the fill's running gel test; when one finishes, note it in the
    /// schedule, and when the last finishes, start the fill's steps.
    fn gel_input(&mut self, now: Duration, f: &mut Fill, input: gel::GelInput) {
        if let Some((kind, result)) = f.gel.handle(now, input) {
            tracing::info!(station = %self.cfg.name, ?kind, ?result, "gel test");
            if result != gel::GelResult::NoStop {
                self.gel_schedule.taken(kind, now);
            }
        }
        let setpoint_pa = match f.gel.cv7_pa() {
            Some(p) => p,
            None => {
                // The steps begin now, from a clean window.
                f.step_since = now;
                f.steady = None;
                f.dp.clear();
                f.flow.clear();
                f.plan[0]
            }
        };
        self.set_cv7(setpoint_pa);
    }

    /// Place the next cycle's steps from what this record learned.
    fn adapt_plan(&mut self, r: &CycleRecord, ran: &[f64]) {
        let cfg = &self.cfg;
        let law = match (r.model, r.consistency_k_pa_sn, r.flow_behaviour_n) {
            (Some(_), Some(k), Some(n)) if !r.flags.contains(&Flag::Turbulent) => {
                Some((r.yield_stress_pa.unwrap_or(0.0), k, n))
            }
            _ => None,
        };
        let learned = Learned {
            law,
            no_flow_dp_pa: r.no_flow_dp_pa.iter().copied().reduce(f64::max),
            lowest_flowing_dp_pa: r.steps.iter().map(|s| s.setpoint_pa).reduce(f64::min),
            density_kg_m3: r
                .density_kg_m3
                .or(self.last_density_kg_m3)
                .unwrap_or(1000.0),
            fill_volume_m3: r.fill_volume_flow_meter_m3,
        };
        // The line's own pressure (gauge 5) caps what control valve 7 can set.
        let line_cap = self.latest.p5_pa.map_or(f64::INFINITY, |p| 0.9 * p);
        let limits = PlanLimits {
            tube: TubeGeometry {
                diameter_m: cfg.tube_diameter_m,
                length_m: cfg.tube_length_m,
            },
            // α at the learned law's n (the planner has no n′ yet).
            entrance_loss_k: cfg.entrance_loss_k.unwrap_or_else(|| {
                law.map_or(2.0, |l| rheology::kinetic_energy_alpha(l.2)) + cfg.k_entrance
            }),
            max_pa: (PLAN_LINE_SHARE * cfg.line_pressure_max_pa).min(line_cap),
            min_pa: cfg
                .fill_steps_pa
                .iter()
                .copied()
                .fold(f64::INFINITY, f64::min),
            reynolds_max: PLAN_REYNOLDS_SHARE * cfg.laminar_reynolds_max,
            step_time_s: cfg.step_steady_s + cfg.steady_window_s + 1.0,
            flow_min_m3_s: PLAN_FLOW_MIN_M3_S,
            steps: cfg.fill_steps_pa.len(),
        };
        let from_cycle = self.cycle;
        match step_plan::next_plan(ran, &learned, &limits) {
            Some(plan) => {
                tracing::info!(station = %cfg.name, steps_pa = ?plan.steps_pa, cycle = from_cycle, "steps placed from the mud");
                self.plan = plan.steps_pa;
                self.plan_source = if plan.from_model {
                    StepSource::Adapted { from_cycle }
                } else {
                    StepSource::Raised { from_cycle }
                };
            }
            // A model that finds the steps fit keeps them: placed from it too.
            None if law.is_some() => self.plan_source = StepSource::Adapted { from_cycle },
            None => {}
        }
    }
}

impl Machine for Station {
    fn link(&self) -> &Link {
        &self.link
    }

    fn link_mut(&mut self) -> &mut Link {
        &mut self.link
    }

    fn phase_name(&self) -> PhaseName {
        self.phase.name()
    }

    fn running(&self) -> bool {
        !matches!(self.phase, Phase::Idle { start_at: None } | Phase::Faulted)
            && !self.stop_requested
    }

    /// The last cycle's record, still waiting for a rest that will not come
    /// now, goes out before the fault (it is that cycle's).
    fn before_fault(&mut self) {
        self.flush_unconfirmed();
    }

    fn to_safe(&mut self, now: Duration) {
        self.stop_requested = false;
        if !matches!(self.phase, Phase::Faulted) {
            self.transition(now, Phase::Faulted);
        }
    }

    fn command_all(&mut self, now: Duration) {
        let mut msgs = Vec::new();
        self.actuators.all_commands(&mut msgs);
        self.actuators.refresh_due(now, &mut Vec::new());
        self.send(msgs);
    }

    fn restart_allowance(&mut self, now: Duration) {
        self.actuators.restart_allowance(now);
    }

    fn unlatch(&mut self, now: Duration, start_at: Option<Duration>) {
        self.stop_requested = false;
        self.transition(now, Phase::Idle { start_at });
    }

    fn bus_resume_s(&self) -> f64 {
        self.cfg.bus_resume_s
    }
}

impl StationCore for Station {
    fn name(&self) -> &str {
        &self.cfg.name
    }
    fn slot(&self) -> StationSlot {
        self.link.slot
    }
    fn phase(&self) -> PhaseName {
        self.phase.name()
    }
    fn lost_frames(&self) -> u64 {
        self.link.lost_frames
    }
    fn repeated_frames(&self) -> u64 {
        self.link.repeated_frames
    }
    fn handle_message(&mut self, now: Duration, msg: &Message) {
        Station::handle_message(self, now, msg);
    }
    fn handle_command(&mut self, now: Duration, cmd: OperatorCommand) {
        Station::handle_command(self, now, cmd);
    }
    fn handle_timeout(&mut self, now: Duration) {
        Station::handle_timeout(self, now);
    }
    fn handle_bus_lost(&mut self, now: Duration, state: &'static str) {
        self.bus_lost(now, state);
    }
    fn handle_bus_restored(&mut self, now: Duration) {
        self.bus_restored(now);
    }
    fn handle_stall(&mut self, now: Duration, gap: Duration) {
        Station::handle_stall(self, now, gap);
    }
    fn poll_timeout(&self) -> Option<Duration> {
        Station::poll_timeout(self)
    }
    fn poll_output(&mut self) -> Option<Output> {
        self.link.poll_output()
    }
}
