//! The concentric-cylinder station core (report Fig. 2.2/2.3), sans-I/O
//! like the other two: frames and operator commands in with their times,
//! frames, interval records, fault records and phase changes out through
//! [`ConcentricStation::poll_output`], the next deadline from
//! [`ConcentricStation::poll_timeout`]. No clock, no sockets.
//!
//! The rig: motor drive CM1 turns the inner cylinder, torque transducer
//! CT2 reads the torque on its shaft, gauges CPG3 and CPG4 sit at the gap's
//! lower and upper taps, flow meter CFM5 reads the axial flow, control
//! valve CCV6 at the outlet sets it (docs/concentric.md has the table).
//!
//! An interval is one plan of steps, each a set of actuator targets:
//!
//! 1. **zero**: CM1 stopped, CCV6 shut. CT2's mean is the torque zero and
//!    `p3 − p4` the static head between the taps; both are taken off the
//!    interval's points (so neither a transducer's slow drift nor the mud's
//!    density enters them).
//! 2. **speed sweep**: CCV6 shut, CM1 at each of `speeds_rad_s`: a torque
//!    point (mean speed, mean torque less the zero).
//! 3. **flow sweep**: CM1 stopped, CCV6 at each of `flow_openings_pct`: an
//!    axial point (mean gradient less the head, mean flow).
//!
//! At each step the station waits for the actuators to arrive (CM1 within
//! `speed_tolerance_rel` of its setpoint, CCV6 within 0.5 % of its opening)
//! and then for its two signals to be steady ([`crate::steady`]), and
//! averages one point over `point_s`; a step not steady after
//! `step_timeout_s` is skipped (flag `step_not_steady`). After the last
//! step (or at `interval_timeout_s`) the sweeps are analysed
//! ([`crate::couette_fit::analyse`]) and one [`ConcentricRecord`] goes out;
//! the next interval starts at once (the line flows on).
//!
//! Interlocks in every phase: CT2 above `torque_max_n_m`, CM1 below its
//! setpoint past `motor_ramp_allowance_s` (a stall), a gauge above
//! `pressure_max_pa`, a drive or transmitter that flags itself, CCV6 not
//! reaching its opening, a silent instrument. Each stops CM1 and opens
//! CCV6 fully (the safe state: nothing turns, no pressure builds against a
//! shut outlet) and latches the station Faulted until the operator starts
//! it again (a silent instrument re-arms as for the other stations).
//!
//! What it must not do: solve the flow itself (the fits are
//! [`crate::couette_fit`]'s) or know the simulator.

use crate::couette::Annulus;
use crate::couette_fit::{self, AxialPoint, CouetteSetup, FlowCurveFit, TorquePoint};
use crate::record::{
    ConcentricAxialPoint, ConcentricFit, ConcentricRecord, ConcentricTorquePoint, Flag, Interlock,
    PhaseName,
};
use crate::shared::{
    Latch, Link, Machine, Nodes, OperatorCommand, Output, RearmPolicy, StationCore,
};
use crate::steady::{Stats, SteadyWindow};
use protocol::{Command, Component, Message, Node, Reading, StationSlot};
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// Configuration of a concentric-cylinder station (`[[concentric]]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConcentricConfig {
    /// Station name.
    pub name: String,
    /// Bus slot (nodes 32·slot + 1, 2, 15, 24, 29, 31).
    pub slot: u8,
    /// The CAN interface this station's instruments are on; none: the
    /// file's top-level `interface`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub interface: Option<String>,
    /// Inner (rotating) cylinder's radius R1.
    pub inner_radius_m: f64,
    /// Outer (fixed) cylinder's radius R2.
    pub outer_radius_m: f64,
    /// Effective length the torque acts over (from an oil calibration: the
    /// end faces' share included).
    pub torque_length_m: f64,
    /// Distance between the taps of CPG3 and CPG4.
    pub tap_length_m: f64,
    /// CM1's speeds of the speed sweep, rad/s.
    pub speeds_rad_s: Vec<f64>,
    /// CCV6's openings of the flow sweep, %.
    pub flow_openings_pct: Vec<f64>,
    /// Length of one point's (and the zero's) averaging window.
    pub point_s: f64,
    /// Steadiness window.
    pub steady_window_s: f64,
    /// Relative drift over the window still counted as steady.
    pub steady_rel_tol: f64,
    /// A step whose signals are not steady after this long is skipped (its
    /// averaging not counted).
    pub step_timeout_s: f64,
    /// An interval is analysed after this long even if unfinished.
    pub interval_timeout_s: f64,
    /// CM1 counts as at its setpoint within this fraction of it.
    pub speed_tolerance_rel: f64,
    /// CM1 must be at its setpoint this long after a new one, or the motor
    /// has stalled.
    pub motor_ramp_allowance_s: f64,
    /// Limit on CT2.
    pub torque_max_n_m: f64,
    /// Limit on CPG3 and CPG4.
    pub pressure_max_pa: f64,
    /// CCV6 must be within 2 % of its setpoint after this long.
    pub valve_travel_allowance_s: f64,
    /// Silent-instrument timeout (data).
    pub data_timeout_s: f64,
    /// Heartbeat timeout.
    pub heartbeat_timeout_s: f64,
    /// Commands are repeated at this period.
    pub command_refresh_s: f64,
    /// Delay from the operator's start to the first interval.
    pub start_delay_s: f64,
    /// After the CAN bus returns from a loss that interrupted an interval,
    /// the next interval starts after this long.
    pub bus_resume_s: f64,
    /// After a transient fault (an instrument silent), the station re-arms
    /// itself once every instrument has been heard for this long.
    pub rearm_after_s: f64,
    /// Re-arms allowed in any hour (0: every fault latches).
    pub rearm_max_per_hour: u32,
    /// The mud's density, for the Taylor and Reynolds numbers only (the
    /// gradient takes the measured head off, not `ρ g`).
    pub density_kg_m3: f64,
    /// Reference shear rate of the record's viscosity.
    pub reference_shear_rate_1_s: f64,
    /// `n` is flagged unresolved above this standard uncertainty.
    pub max_n_std: f64,
    /// CT2's point-to-point repeatability, relative: what a point's own
    /// scatter does not show (the settling tail, hysteresis), added to each
    /// torque point's σ. The simulated rig's points scatter by about 1e-3
    /// between intervals where their σ said 3e-4.
    pub torque_repeatability_rel: f64,
    /// CFM5's point-to-point repeatability, relative, added to each axial
    /// point's flow σ in the same way.
    pub flow_repeatability_rel: f64,
    /// CT2's calibration, a relative standard uncertainty shared by every
    /// torque point (its accuracy class, with the torque length's
    /// calibration): it enters the torque side's σ at full size.
    pub torque_accuracy_rel: f64,
    /// CFM5's calibration, relative standard uncertainty, shared by every
    /// axial point.
    pub flow_accuracy_rel: f64,
    /// The gradient's calibration (the gauges' gain on the span, the taps'
    /// distance), relative standard uncertainty.
    pub gradient_accuracy_rel: f64,
    /// Resolution of CT2's transmitter, N·m (the standard error keeps the
    /// rounding the noise does not dither, as for the flow).
    pub torque_resolution_n_m: f64,
    /// Resolution of CM1's speed feedback, rad/s.
    pub speed_resolution_rad_s: f64,
    /// Resolution of CFM5, m³/s.
    pub flow_resolution_m3_s: f64,
    /// Resolution of the gauges, Pa.
    pub pressure_resolution_pa: f64,
}

impl Default for ConcentricConfig {
    fn default() -> Self {
        ConcentricConfig {
            name: "concentric-1".into(),
            slot: 0,
            interface: None,
            inner_radius_m: 0.016,
            outer_radius_m: 0.020,
            torque_length_m: 0.10,
            tap_length_m: 0.10,
            // Four points a sweep, geometric: the fits' bench's shortest
            // that measures an oil and a power-law mud (docs/concentric.md).
            speeds_rad_s: vec![3.0, 8.0, 20.0, 50.0],
            flow_openings_pct: vec![100.0, 50.0, 25.0, 12.0],
            // The station bench (docs/concentric-station.csv): with the
            // transmitters' calibration in σ, longer points or more of them
            // buy little on the sim's rig (p95 0.16–0.56 % from a 57-s to a
            // 205-s interval, every value within 2.8σ); 4-s points, a 75-s
            // interval, give p95 0.24–0.32 % on the three muds. 2-s points
            // are as honest and a quarter shorter.
            point_s: 4.0,
            steady_window_s: 1.5,
            steady_rel_tol: 3e-3,
            step_timeout_s: 20.0,
            interval_timeout_s: 300.0,
            speed_tolerance_rel: 0.05,
            motor_ramp_allowance_s: 4.0,
            torque_max_n_m: 0.03,
            pressure_max_pa: 600e3,
            valve_travel_allowance_s: 8.0,
            data_timeout_s: 1.0,
            heartbeat_timeout_s: 3.5,
            command_refresh_s: 1.0,
            start_delay_s: 0.0,
            bus_resume_s: 5.0,
            rearm_after_s: 30.0,
            rearm_max_per_hour: 3,
            density_kg_m3: 1200.0,
            reference_shear_rate_1_s: 100.0,
            max_n_std: 0.1,
            torque_repeatability_rel: 1e-3,
            flow_repeatability_rel: 1e-3,
            // A 0.1 % rotary torque transducer, a 0.2 % flow meter, 0.05 %
            // gauges (standard uncertainties).
            torque_accuracy_rel: 1e-3,
            flow_accuracy_rel: 2e-3,
            gradient_accuracy_rel: 5e-4,
            torque_resolution_n_m: 1e-7,
            speed_resolution_rad_s: 1e-4,
            flow_resolution_m3_s: 1e-9,
            pressure_resolution_pa: 1.0,
        }
    }
}

/// Why a concentric station could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConcentricError {
    /// A configuration value that cannot work.
    #[error("concentric config {field}: {reason}")]
    Config {
        /// Field.
        field: &'static str,
        /// Why.
        reason: String,
    },
}

impl ConcentricConfig {
    /// Check the config; returns its slot.
    pub fn validate(&self) -> Result<StationSlot, ConcentricError> {
        if let Some(e) = self.problems().into_iter().next() {
            return Err(e);
        }
        StationSlot::new(self.slot).ok_or_else(|| ConcentricError::Config {
            field: "slot",
            reason: "not in 0..4".into(),
        })
    }

    /// Every field that cannot work (for `rheod check-config`).
    pub fn problems(&self) -> Vec<ConcentricError> {
        let bad = |field: &'static str, reason: &str| ConcentricError::Config {
            field,
            reason: reason.into(),
        };
        let mut errs = Vec::new();
        if StationSlot::new(self.slot).is_none() {
            errs.push(bad("slot", "not in 0..4"));
        }
        for (f, v) in [
            ("inner_radius_m", self.inner_radius_m),
            ("outer_radius_m", self.outer_radius_m),
            ("torque_length_m", self.torque_length_m),
            ("tap_length_m", self.tap_length_m),
            ("steady_rel_tol", self.steady_rel_tol),
            ("speed_tolerance_rel", self.speed_tolerance_rel),
            ("torque_max_n_m", self.torque_max_n_m),
            ("pressure_max_pa", self.pressure_max_pa),
            ("density_kg_m3", self.density_kg_m3),
            ("reference_shear_rate_1_s", self.reference_shear_rate_1_s),
            ("max_n_std", self.max_n_std),
        ] {
            if !(v.is_finite() && v > 0.0) {
                errs.push(bad(f, "must be a positive number"));
            }
        }
        if self.inner_radius_m.is_finite()
            && self.outer_radius_m.is_finite()
            && self.inner_radius_m >= self.outer_radius_m
        {
            errs.push(bad("inner_radius_m", "must be below outer_radius_m"));
        }
        if self.speed_tolerance_rel >= 0.5 {
            errs.push(bad("speed_tolerance_rel", "must be below 0.5"));
        }
        // A step is steady only once its window has filled after the
        // actuators arrived: a shorter timeout skips every step.
        if self.step_timeout_s.is_finite()
            && self.steady_window_s.is_finite()
            && self.step_timeout_s <= self.steady_window_s
        {
            errs.push(bad(
                "step_timeout_s",
                "must be longer than steady_window_s (no step could settle)",
            ));
        }
        for (f, v) in [
            ("torque_repeatability_rel", self.torque_repeatability_rel),
            ("flow_repeatability_rel", self.flow_repeatability_rel),
            ("torque_accuracy_rel", self.torque_accuracy_rel),
            ("flow_accuracy_rel", self.flow_accuracy_rel),
            ("gradient_accuracy_rel", self.gradient_accuracy_rel),
            ("torque_resolution_n_m", self.torque_resolution_n_m),
            ("speed_resolution_rad_s", self.speed_resolution_rad_s),
            ("flow_resolution_m3_s", self.flow_resolution_m3_s),
            ("pressure_resolution_pa", self.pressure_resolution_pa),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                errs.push(bad(f, "must be 0 or more"));
            }
        }
        let speed_max = protocol::signal::MOTOR_SETPOINT.signals[0].max;
        if self.speeds_rad_s.len() < couette_fit::MIN_POINTS
            || self
                .speeds_rad_s
                .iter()
                .any(|w| !(*w > 0.0 && *w <= speed_max))
        {
            errs.push(bad(
                "speeds_rad_s",
                &format!(
                    "needs at least {} speeds in (0, {speed_max}] rad/s",
                    couette_fit::MIN_POINTS
                ),
            ));
        }
        if self.flow_openings_pct.len() < couette_fit::MIN_POINTS
            || self
                .flow_openings_pct
                .iter()
                .any(|o| !(*o > 0.0 && *o <= 100.0))
        {
            errs.push(bad(
                "flow_openings_pct",
                &format!(
                    "needs at least {} openings in (0, 100] %",
                    couette_fit::MIN_POINTS
                ),
            ));
        }
        let config_error = |e: crate::config::ConfigError| ConcentricError::Config {
            field: e.field,
            reason: e.reason,
        };
        errs.extend(crate::config::name_problem(&self.name).map(config_error));
        for (f, v, zero_ok) in [
            ("point_s", self.point_s, false),
            ("steady_window_s", self.steady_window_s, false),
            ("step_timeout_s", self.step_timeout_s, false),
            ("interval_timeout_s", self.interval_timeout_s, false),
            ("motor_ramp_allowance_s", self.motor_ramp_allowance_s, false),
            (
                "valve_travel_allowance_s",
                self.valve_travel_allowance_s,
                false,
            ),
            ("data_timeout_s", self.data_timeout_s, false),
            ("heartbeat_timeout_s", self.heartbeat_timeout_s, false),
            ("command_refresh_s", self.command_refresh_s, false),
            ("start_delay_s", self.start_delay_s, true),
            ("bus_resume_s", self.bus_resume_s, true),
            ("rearm_after_s", self.rearm_after_s, true),
        ] {
            errs.extend(crate::config::duration_problem(f, v, zero_ok).map(config_error));
        }
        errs
    }

    /// The gap as the fits see it.
    pub fn annulus(&self) -> Annulus {
        Annulus {
            inner_radius_m: self.inner_radius_m,
            outer_radius_m: self.outer_radius_m,
            torque_length_m: self.torque_length_m,
        }
    }

    fn setup(&self) -> CouetteSetup {
        CouetteSetup {
            annulus: self.annulus(),
            density_kg_m3: self.density_kg_m3,
            reference_shear_rate_1_s: self.reference_shear_rate_1_s,
            max_n_std: self.max_n_std,
            torque_systematic_rel: self.torque_accuracy_rel,
            flow_systematic_rel: self.flow_accuracy_rel,
            gradient_systematic_rel: self.gradient_accuracy_rel,
        }
    }
}

/// Every concentric node is required: there is no optional instrument.
const REQUIRED: [Component; 6] = Component::CONCENTRIC;

/// One step of an interval's plan: the actuators' targets and what it reads.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Step {
    /// CM1 stopped, CCV6 shut: the torque zero and the static head.
    Zero,
    /// CCV6 shut, CM1 at this speed: a torque point.
    Speed(f64),
    /// CM1 stopped, CCV6 at this opening: an axial point.
    Flow(f64),
}

impl Step {
    /// (CM1's speed, CCV6's opening) the step holds.
    fn targets(self) -> (f64, f64) {
        match self {
            Step::Zero => (0.0, 0.0),
            Step::Speed(w) => (w, 0.0),
            Step::Flow(o) => (0.0, o),
        }
    }

    fn phase(self) -> PhaseName {
        match self {
            Step::Zero => PhaseName::Zero,
            Step::Speed(_) => PhaseName::SpeedSweep,
            Step::Flow(_) => PhaseName::FlowSweep,
        }
    }
}

/// The readings averaged into one point.
#[derive(Debug, Clone, Copy, Default)]
struct PointStats {
    speed: Stats,
    torque: Stats,
    dp: Stats,
    flow: Stats,
}

/// The zero of an interval: CT2's and the taps' readings at rest.
#[derive(Debug, Clone, Copy)]
struct Zero {
    torque_n_m: f64,
    torque_sem_n_m: f64,
    head_pa: f64,
    head_sem_pa: f64,
}

/// An interval in progress: its plan, where it is, what it has.
#[derive(Debug, Clone)]
struct Interval {
    number: u64,
    started: Duration,
    plan: Vec<Step>,
    step: usize,
    step_since: Duration,
    /// The actuators reported the step's targets; the steadiness windows
    /// hold only data from then on.
    arrived: bool,
    /// The step's two steadiness windows (zero: torque and `p3 − p4`;
    /// speed: torque and speed; flow: `p3 − p4` and flow).
    windows: (SteadyWindow, SteadyWindow),
    point: Option<(Duration, PointStats)>,
    zero: Option<Zero>,
    /// When the zero's point was taken (its middle), s.
    zero_at_s: f64,
    torque_points: Vec<ConcentricTorquePoint>,
    /// When each torque point was taken (its middle), s.
    torque_points_at_s: Vec<f64>,
    /// CT2's readings during the flow sweep's points, with CM1 stopped: the
    /// zero again after the speed sweep, and their mean time.
    zero_end: Vec<(f64, f64)>,
    axial_points: Vec<ConcentricAxialPoint>,
    unsteady_steps: usize,
    lost_at_start: u64,
}

impl Interval {
    fn current(&self) -> Step {
        self.plan[self.step.min(self.plan.len() - 1)]
    }
}

#[derive(Debug, Clone)]
enum Phase {
    Idle { start_at: Option<Duration> },
    Measure(Box<Interval>),
    Faulted,
}

impl Phase {
    fn name(&self) -> PhaseName {
        match self {
            Phase::Idle { .. } => PhaseName::Idle,
            Phase::Measure(i) => i.current().phase(),
            Phase::Faulted => PhaseName::Faulted,
        }
    }
}

/// An actuator's command and what it has reported since.
#[derive(Debug, Clone, Copy)]
struct Actuator {
    commanded: f64,
    since: Duration,
    reported: Option<f64>,
    reported_at: Option<Duration>,
    /// The allowance's deadline has passed (its check ran, or waits for a
    /// report from after it); later reports are judged as they arrive.
    judged: bool,
}

impl Actuator {
    fn new(commanded: f64, now: Duration) -> Self {
        Actuator {
            commanded,
            since: now,
            reported: None,
            reported_at: None,
            judged: false,
        }
    }

    fn command(&mut self, value: f64, now: Duration) -> bool {
        if self.commanded == value {
            return false;
        }
        self.commanded = value;
        self.since = now;
        self.judged = false;
        true
    }

    fn report(&mut self, value: f64, now: Duration) {
        self.reported = Some(value);
        self.reported_at = Some(now);
    }
}

/// One concentric-cylinder station. See the module docs for the contract.
#[derive(Debug, Clone)]
pub struct ConcentricStation {
    cfg: ConcentricConfig,
    /// Slot, nodes, liveness, bus, latch and outputs ([`crate::shared`]).
    link: Link,
    phase: Phase,
    intervals: u64,
    motor: Actuator,
    valve: Actuator,
    p3: Option<f64>,
    next_refresh: Duration,
}

fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

fn dur(s: f64) -> Duration {
    crate::config::saturating_duration_s(s)
}

impl ConcentricStation {
    /// A station at `now` in its safe state (CM1 stopped, CCV6 open).
    pub fn new(cfg: ConcentricConfig, now: Duration) -> Result<Self, ConcentricError> {
        let slot = cfg.validate()?;
        let link = Link::new(
            cfg.name.clone(),
            slot,
            Nodes {
                all: &Component::CONCENTRIC,
                required: &REQUIRED,
                heard: |_| false,
            },
            |_| true,
            (cfg.data_timeout_s, cfg.heartbeat_timeout_s),
            Latch::new(RearmPolicy::from_config(
                cfg.rearm_after_s,
                cfg.rearm_max_per_hour,
            )),
            now,
        );
        let mut st = ConcentricStation {
            link,
            phase: Phase::Idle { start_at: None },
            intervals: 0,
            motor: Actuator::new(0.0, now),
            valve: Actuator::new(100.0, now),
            p3: None,
            next_refresh: now,
            cfg,
        };
        st.start_nodes(now);
        Ok(st)
    }

    /// The configuration.
    pub fn config(&self) -> &ConcentricConfig {
        &self.cfg
    }

    /// The slot.
    pub fn slot(&self) -> StationSlot {
        self.link.slot
    }

    /// The phase.
    pub fn phase(&self) -> PhaseName {
        self.phase.name()
    }

    /// Next output.
    pub fn poll_output(&mut self) -> Option<Output> {
        self.link.poll_output()
    }

    fn commands(&self) -> Vec<Message> {
        let slot = self.link.slot;
        vec![
            Message::Command {
                node: Node::new(slot, Component::ConcentricMotor1),
                command: Command::MotorSpeed {
                    speed_rad_s: self.motor.commanded,
                },
            },
            Message::Command {
                node: Node::new(slot, Component::ConcentricValve6),
                command: Command::ThrottleSetpoint {
                    opening_pct: self.valve.commanded,
                },
            },
        ]
    }

    /// Command CM1 and CCV6; only what changed goes out now (the refresh
    /// repeats both).
    fn set_targets(&mut self, now: Duration, (speed, opening): (f64, f64)) {
        let motor = self.motor.command(speed, now);
        let valve = self.valve.command(opening, now);
        let all = self.commands();
        let msgs = all
            .into_iter()
            .zip([motor, valve])
            .filter_map(|(m, changed)| changed.then_some(m))
            .collect();
        self.link.send(msgs);
    }

    fn refresh(&mut self, now: Duration) {
        if now >= self.next_refresh {
            let msgs = self.commands();
            self.link.send(msgs);
            self.next_refresh = now + dur(self.cfg.command_refresh_s);
        }
    }

    /// The bus went away (`state`: `down` or `bus_off`): trip to the safe
    /// state and judge no silence until it is back.
    pub fn handle_bus_lost(&mut self, now: Duration, state: &'static str) {
        self.bus_lost(now, state);
    }

    /// The bus is back: restart the nodes, command again, count liveness
    /// from `now`.
    pub fn handle_bus_restored(&mut self, now: Duration) {
        self.bus_restored(now);
    }

    /// The shell could not listen for `gap` up to `now`: silence and the
    /// actuators' allowances are counted on the time it listened.
    pub fn handle_stall(&mut self, now: Duration, gap: Duration) {
        self.link.excuse(gap, now);
        for a in [&mut self.motor, &mut self.valve] {
            a.since = (a.since + gap).min(now).max(a.since);
        }
        if let Phase::Measure(i) = &mut self.phase {
            i.step_since = (i.step_since + gap).min(now).max(i.step_since);
        }
    }

    fn motor_due(&self) -> Duration {
        self.motor.since + dur(self.cfg.motor_ramp_allowance_s)
    }

    fn valve_due(&self) -> Duration {
        self.valve.since + dur(self.cfg.valve_travel_allowance_s)
    }

    /// The earliest time [`ConcentricStation::handle_timeout`] has work.
    pub fn poll_timeout(&self) -> Option<Duration> {
        let mut t = self.next_refresh;
        if self.link.bus.is_lost() {
            return Some(t);
        }
        if let Some(d) = self.link.watch_deadline() {
            t = t.min(d);
        }
        if !self.motor.judged {
            t = t.min(self.motor_due());
        }
        if !self.valve.judged {
            t = t.min(self.valve_due());
        }
        match &self.phase {
            Phase::Idle { start_at: Some(s) } => t = t.min(*s),
            Phase::Faulted => {
                if let Some(d) = self.link.latch.deadline() {
                    t = t.min(d);
                }
            }
            Phase::Measure(i) => {
                t = t.min(i.started + dur(self.cfg.interval_timeout_s));
                t = t.min(self.step_deadline(i));
                if let Some((since, _)) = i.point {
                    t = t.min(since + dur(self.cfg.point_s));
                }
            }
            Phase::Idle { start_at: None } => {}
        }
        Some(t)
    }

    /// When the step of `i` is given up as not steady.
    fn step_deadline(&self, i: &Interval) -> Duration {
        let averaging = if i.point.is_some() {
            dur(self.cfg.point_s)
        } else {
            Duration::ZERO
        };
        i.step_since + dur(self.cfg.step_timeout_s) + averaging
    }

    /// Operator commands: start (also clears a latched fault), stop and
    /// abort (an interval is short: nothing to finish).
    pub fn handle_command(&mut self, now: Duration, cmd: OperatorCommand) {
        match cmd {
            OperatorCommand::Start => {
                if matches!(self.phase, Phase::Idle { .. } | Phase::Faulted) {
                    self.link.latch.clear();
                    let at = now + dur(self.cfg.start_delay_s);
                    if at <= now {
                        self.begin_interval(now);
                    } else {
                        self.transition(now, Phase::Idle { start_at: Some(at) });
                    }
                }
            }
            OperatorCommand::Stop | OperatorCommand::Abort => {
                if !matches!(self.phase, Phase::Faulted) {
                    self.transition(now, Phase::Idle { start_at: None });
                    self.set_targets(now, (0.0, 100.0));
                }
            }
        }
    }

    fn transition(&mut self, now: Duration, next: Phase) {
        let from = self.phase.name();
        self.phase = next;
        let to = self.phase.name();
        if from != to {
            self.link.phase_change(now, from, to, self.intervals);
        }
    }

    fn begin_interval(&mut self, now: Duration) {
        self.intervals += 1;
        let w = self.cfg.steady_window_s;
        let mut plan = vec![Step::Zero];
        plan.extend(self.cfg.speeds_rad_s.iter().map(|&s| Step::Speed(s)));
        plan.extend(self.cfg.flow_openings_pct.iter().map(|&o| Step::Flow(o)));
        let interval = Interval {
            number: self.intervals,
            started: now,
            plan,
            step: 0,
            step_since: now,
            arrived: false,
            windows: (SteadyWindow::new(w), SteadyWindow::new(w)),
            point: None,
            zero: None,
            zero_at_s: 0.0,
            torque_points: Vec::new(),
            torque_points_at_s: Vec::new(),
            zero_end: Vec::new(),
            axial_points: Vec::new(),
            unsteady_steps: 0,
            lost_at_start: self.link.lost_frames,
        };
        self.transition(now, Phase::Measure(Box::new(interval)));
        self.set_targets(now, Step::Zero.targets());
    }

    /// Timers: refresh, silent instruments, the actuators' allowances, the
    /// point, step and interval timeouts.
    pub fn handle_timeout(&mut self, now: Duration) {
        self.refresh(now);
        if self.link.bus.is_lost() {
            return;
        }
        self.trip_silences(now);
        self.check_motor(now);
        self.check_valve(now);
        self.poll_rearm(now);
        let (timed_out, step_out) = match &self.phase {
            Phase::Idle { start_at: Some(s) } if now >= *s => {
                self.begin_interval(now);
                (false, false)
            }
            Phase::Measure(i) => (
                now >= i.started + dur(self.cfg.interval_timeout_s),
                now >= self.step_deadline(i),
            ),
            _ => (false, false),
        };
        if timed_out {
            self.finish_interval(now);
        } else if step_out {
            if let Phase::Measure(i) = &mut self.phase {
                i.unsteady_steps += 1;
            }
            self.next_step(now);
        } else {
            self.evaluate(now);
        }
    }

    /// Trip when CM1 runs below its setpoint once the ramp allowance is
    /// over. A report from before the allowance ended is not judged.
    fn check_motor(&mut self, now: Duration) {
        let due = self.motor_due();
        if now < due {
            return;
        }
        // The deadline is spent, judged or not (a stale report is not
        // judged: the next one is, on arrival); every report after it is
        // judged as it comes, so a stall mid-step trips too.
        self.motor.judged = true;
        let cmd = self.motor.commanded;
        let tol = self.cfg.speed_tolerance_rel;
        if self.motor.reported_at.is_some_and(|t| t < due) {
            return;
        }
        let reported = self.motor.reported.unwrap_or(0.0);
        // Only a motor told to turn can stall; running on when told to stop
        // is a mismatch the valve-like check below does not cover, so it
        // trips as one too.
        if cmd > 0.0 && reported < cmd * (1.0 - tol) {
            let msg = format!("CM1 commanded {cmd:.3} rad/s but turns at {reported:.3} rad/s");
            self.trip(
                now,
                Interlock::MotorStall {
                    commanded_rad_s: cmd,
                    reported_rad_s: reported,
                },
                msg,
            );
        } else if cmd == 0.0 && reported.abs() > self.stopped_rad_s() {
            let msg = format!("CM1 commanded to stop but turns at {reported:.3} rad/s");
            self.trip(
                now,
                Interlock::ActuatorMismatch {
                    component: "CM1".into(),
                    commanded: "0 rad/s".into(),
                    reported: format!("{reported:.3} rad/s"),
                },
                msg,
            );
        }
    }

    /// Trip when CCV6 reports an opening other than its command once the
    /// travel allowance is over (a report from before it ended is not
    /// judged; a valve never heard from trips).
    fn check_valve(&mut self, now: Duration) {
        let due = self.valve_due();
        if now < due {
            return;
        }
        self.valve.judged = true;
        if self.valve.reported_at.is_some_and(|t| t < due) {
            return;
        }
        let ok = self
            .valve
            .reported
            .is_some_and(|r| (r - self.valve.commanded).abs() <= 2.0);
        if !ok {
            let reported = self
                .valve
                .reported
                .map_or("nothing".to_string(), |r| format!("{r:.1} %"));
            let commanded = format!("{:.1} %", self.valve.commanded);
            let msg = format!("CCV6 commanded {commanded} but reports {reported}");
            self.trip(
                now,
                Interlock::ActuatorMismatch {
                    component: "CCV6".into(),
                    commanded,
                    reported,
                },
                msg,
            );
        }
    }

    /// A decoded message from the bus.
    pub fn handle_message(&mut self, now: Duration, msg: &Message) {
        if let Some((c, reading, _)) = self.link.arrival(now, msg) {
            self.handle_reading(now, c, reading);
        }
    }

    fn sensor_fault(&mut self, now: Duration, c: Component) {
        self.trip(
            now,
            Interlock::SensorFault {
                component: c.tag().into(),
            },
            format!("{c} reports a fault"),
        );
    }

    fn handle_reading(&mut self, now: Duration, c: Component, reading: Reading) {
        let t = secs(now);
        match (c, reading) {
            (
                Component::ConcentricMotor1,
                Reading::MotorSpeed {
                    speed_rad_s,
                    drive_fault,
                },
            ) => {
                if drive_fault {
                    return self.sensor_fault(now, c);
                }
                self.motor.report(speed_rad_s, now);
                self.check_motor(now);
                self.push(t, |s| &mut s.speed, speed_rad_s, Some(Step::is_speed));
            }
            (
                Component::ConcentricTorque2,
                Reading::Torque {
                    torque_n_m,
                    sensor_fault,
                },
            ) => {
                if sensor_fault {
                    return self.sensor_fault(now, c);
                }
                if torque_n_m.abs() > self.cfg.torque_max_n_m {
                    let msg = format!(
                        "CT2 reads {torque_n_m:.4} N·m, limit {:.4} N·m",
                        self.cfg.torque_max_n_m
                    );
                    let limit_n_m = self.cfg.torque_max_n_m;
                    return self.trip(
                        now,
                        Interlock::OverTorque {
                            torque_n_m,
                            limit_n_m,
                        },
                        msg,
                    );
                }
                self.push(t, |s| &mut s.torque, torque_n_m, Some(Step::reads_torque));
            }
            (
                _,
                Reading::Pressure {
                    pressure_pa,
                    sensor_fault,
                },
            ) => {
                if sensor_fault {
                    return self.sensor_fault(now, c);
                }
                if pressure_pa > self.cfg.pressure_max_pa {
                    let msg = format!(
                        "{c} reads {:.0} kPa, limit {:.0} kPa",
                        pressure_pa / 1e3,
                        self.cfg.pressure_max_pa / 1e3
                    );
                    return self.trip(
                        now,
                        Interlock::ChannelOverpressure {
                            component: c.tag().into(),
                            pressure_pa,
                        },
                        msg,
                    );
                }
                match c {
                    Component::ConcentricGauge3 => self.p3 = Some(pressure_pa),
                    Component::ConcentricGauge4 => {
                        if let Some(p3) = self.p3 {
                            self.push(t, |s| &mut s.dp, p3 - pressure_pa, Some(Step::reads_head));
                        }
                    }
                    _ => {}
                }
            }
            (
                Component::ConcentricFlowMeter5,
                Reading::Flow {
                    flow_m3_s,
                    sensor_fault,
                },
            ) => {
                if sensor_fault {
                    return self.sensor_fault(now, c);
                }
                self.push(t, |s| &mut s.flow, flow_m3_s, Some(Step::is_flow));
            }
            (Component::ConcentricValve6, Reading::ThrottlePosition { opening_pct }) => {
                self.valve.report(opening_pct, now);
                self.check_valve(now);
            }
            _ => {}
        }
        self.evaluate(now);
    }

    /// A reading into the running point's statistics, and into the step's
    /// steadiness window when the step watches it (`watched`).
    fn push(
        &mut self,
        t_s: f64,
        stat: fn(&mut PointStats) -> &mut Stats,
        value: f64,
        watched: Option<fn(Step) -> Option<bool>>,
    ) {
        let Phase::Measure(i) = &mut self.phase else {
            return;
        };
        if let Some((_, st)) = &mut i.point {
            stat(st).push(value);
        }
        if !i.arrived {
            return;
        }
        match watched.and_then(|w| w(i.current())) {
            Some(true) => i.windows.0.push(t_s, value),
            Some(false) => i.windows.1.push(t_s, value),
            None => {}
        }
    }

    /// Below this CM1 counts as stopped: the speed tolerance of the
    /// slowest speed of the sweep, whatever the list's order.
    fn stopped_rad_s(&self) -> f64 {
        let slowest = self
            .cfg
            .speeds_rad_s
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min);
        self.cfg.speed_tolerance_rel * slowest
    }

    /// Whether the actuators report the step's targets.
    fn arrived(&self, step: Step) -> bool {
        let (speed, opening) = step.targets();
        let tol = self.cfg.speed_tolerance_rel;
        let speed_ok = self.motor.reported.is_some_and(|r| {
            if speed > 0.0 {
                (r - speed).abs() <= tol * speed
            } else {
                r.abs() <= self.stopped_rad_s()
            }
        });
        let valve_ok = self
            .valve
            .reported
            .is_some_and(|r| (r - opening).abs() <= 0.5);
        speed_ok && valve_ok
    }

    fn evaluate(&mut self, now: Duration) {
        let rel = self.cfg.steady_rel_tol;
        let point_len = dur(self.cfg.point_s);
        let Phase::Measure(i) = &self.phase else {
            return;
        };
        let step = i.current();
        let arrived = i.arrived || self.arrived(step);
        let Phase::Measure(i) = &mut self.phase else {
            return;
        };
        match &i.point {
            None => {
                if !i.arrived {
                    if arrived {
                        i.arrived = true;
                        i.windows.0.clear();
                        i.windows.1.clear();
                    }
                    return;
                }
                // Absolute floors: a torque near zero (the zero step, a
                // thin mud's lowest speed) and a head-only `p3 − p4`.
                let (floor0, floor1) = match step {
                    Step::Zero => (2e-6, 2.0),
                    Step::Speed(_) => (2e-6, 1e-3),
                    Step::Flow(_) => (2.0, 1e-8),
                };
                if i.windows.0.is_steady(rel, floor0) && i.windows.1.is_steady(rel, floor1) {
                    i.point = Some((now, PointStats::default()));
                }
            }
            Some((since, _)) => {
                if now < *since + point_len {
                    return;
                }
                if let Some((since, st)) = i.point.take() {
                    let mid_s = 0.5 * (secs(since) + secs(now));
                    self.take_point(step, &st, mid_s);
                }
                self.next_step(now);
            }
        }
    }

    /// A finished point into the interval.
    fn take_point(&mut self, step: Step, st: &PointStats, mid_s: f64) {
        let cfg = &self.cfg;
        let (q_step, p_step) =
            crate::shared::rounding_steps(cfg.flow_resolution_m3_s, cfg.pressure_resolution_pa);
        let t_step = cfg
            .torque_resolution_n_m
            .max(protocol::signal::TORQUE.signals[0].factor);
        let w_step = cfg
            .speed_resolution_rad_s
            .max(protocol::signal::MOTOR_FEEDBACK.signals[0].factor);
        let l = cfg.tap_length_m;
        let (t_rep, q_rep) = (cfg.torque_repeatability_rel, cfg.flow_repeatability_rel);
        let Phase::Measure(i) = &mut self.phase else {
            return;
        };
        match step {
            Step::Zero => {
                if st.torque.count() >= 3 && st.dp.count() >= 3 {
                    i.zero = Some(Zero {
                        torque_n_m: st.torque.mean(),
                        torque_sem_n_m: st.torque.std_of_mean_quantised(t_step),
                        head_pa: st.dp.mean(),
                        head_sem_pa: st.dp.std_of_mean_quantised(p_step),
                    });
                    i.zero_at_s = mid_s;
                }
            }
            Step::Speed(_) => {
                let (Some(z), true) = (i.zero, st.torque.count() >= 3 && st.speed.count() >= 3)
                else {
                    return;
                };
                let grad = if st.dp.count() > 0 {
                    ((st.dp.mean() - z.head_pa) / l).max(0.0)
                } else {
                    0.0
                };
                i.torque_points.push(ConcentricTorquePoint {
                    speed_rad_s: st.speed.mean(),
                    speed_sem_rad_s: st.speed.std_of_mean_quantised(w_step),
                    torque_n_m: st.torque.mean() - z.torque_n_m,
                    torque_sem_n_m: st
                        .torque
                        .std_of_mean_quantised(t_step)
                        .hypot(z.torque_sem_n_m)
                        .hypot(t_rep * (st.torque.mean() - z.torque_n_m)),
                    gradient_pa_m: grad,
                });
                i.torque_points_at_s.push(mid_s);
            }
            Step::Flow(opening_pct) => {
                let (Some(z), true) = (i.zero, st.dp.count() >= 3 && st.flow.count() >= 3) else {
                    return;
                };
                if st.torque.count() >= 3 {
                    // CM1 stopped: CT2 reads its zero again.
                    i.zero_end.push((mid_s, st.torque.mean()));
                }
                i.axial_points.push(ConcentricAxialPoint {
                    opening_pct,
                    gradient_pa_m: (st.dp.mean() - z.head_pa) / l,
                    gradient_sem_pa_m: st.dp.std_of_mean_quantised(p_step).hypot(z.head_sem_pa) / l,
                    flow_m3_s: st.flow.mean(),
                    flow_sem_m3_s: st
                        .flow
                        .std_of_mean_quantised(q_step)
                        .hypot(q_rep * st.flow.mean()),
                    speed_rad_s: if st.speed.count() > 0 {
                        st.speed.mean().max(0.0)
                    } else {
                        0.0
                    },
                });
            }
        }
    }

    fn next_step(&mut self, now: Duration) {
        let Phase::Measure(i) = &mut self.phase else {
            return;
        };
        let from = i.current().phase();
        // Without a zero no point can be taken: the interval ends here, in
        // the zero's phase (the next interval's change is from it).
        if i.zero.is_none() || i.step + 1 >= i.plan.len() {
            self.finish_interval(now);
            return;
        }
        i.step += 1;
        i.step_since = now;
        i.point = None;
        i.arrived = false;
        i.windows.0.clear();
        i.windows.1.clear();
        let step = i.current();
        let to = step.phase();
        if from != to {
            let n = self.intervals;
            self.link.phase_change(now, from, to, n);
        }
        self.set_targets(now, step.targets());
    }

    fn finish_interval(&mut self, now: Duration) {
        let Phase::Measure(i) = std::mem::replace(&mut self.phase, Phase::Idle { start_at: None })
        else {
            return;
        };
        // The fits take 35–290 ms: too long for the loop that drives the
        // valves. The shell runs the job off it and reports its record.
        let job = self.job(&i, now);
        self.link.push(Output::Analyse(Box::new(job)));
        // Straight on to the next interval: the line flows on. The phase
        // change goes from the last step's phase to the zero.
        self.phase = Phase::Measure(i);
        self.begin_interval(now);
    }

    /// The interval's record before its analysis: its points (their zero
    /// taken off), the flags so far; and what the analysis needs.
    fn job(&self, i: &Interval, now: Duration) -> ConcentricJob {
        let mut flags: Vec<Flag> = Vec::new();
        if i.unsteady_steps > 0 {
            flags.push(Flag::StepNotSteady);
        }
        let lost = self.link.lost_frames.saturating_sub(i.lost_at_start);
        if lost > 0 {
            flags.push(Flag::FramesLost);
        }
        let rate = self.cfg.reference_shear_rate_1_s;
        let mut rec = ConcentricRecord {
            station: self.cfg.name.clone(),
            interval: i.number,
            started_s: secs(i.started),
            finished_s: secs(now),
            torque_zero_n_m: i.zero.map(|z| z.torque_n_m),
            torque_zero_end_n_m: None,
            head_zero_pa: i.zero.map(|z| z.head_pa),
            torque_points: i.torque_points.clone(),
            axial_points: i.axial_points.clone(),
            torque_fit: None,
            axial_fit: None,
            agreement_chi2: None,
            agreement_dof: None,
            agreement_p_value: None,
            combined_fit: None,
            viscosity_pa_s: None,
            viscosity_std_pa_s: None,
            reference_shear_rate_1_s: rate,
            flags,
            error: None,
            lost_frames: lost,
        };
        // The zero again after the speed sweep (CT2 during the flow sweep,
        // CM1 stopped): each torque point's zero is the line between the
        // two in time, so a zero drifting steadily leaves no bias; one that
        // moved by more than a hundredth of the smallest torque is flagged.
        let mut torque_points = i.torque_points.clone();
        if let (Some(z), false) = (i.zero, i.zero_end.is_empty()) {
            let n = i.zero_end.len() as f64;
            let t2 = i.zero_end.iter().map(|p| p.0).sum::<f64>() / n;
            let z2 = i.zero_end.iter().map(|p| p.1).sum::<f64>() / n;
            let moved = z2 - z.torque_n_m;
            rec.torque_zero_end_n_m = Some(z2);
            if t2 > i.zero_at_s {
                for (p, &at) in torque_points.iter_mut().zip(&i.torque_points_at_s) {
                    let share = ((at - i.zero_at_s) / (t2 - i.zero_at_s)).clamp(0.0, 1.0);
                    p.torque_n_m -= share * moved;
                    // Half the move as the interpolation's own doubt.
                    p.torque_sem_n_m = p.torque_sem_n_m.hypot(0.5 * share * moved);
                }
            }
            let smallest = torque_points
                .iter()
                .map(|p| p.torque_n_m.abs())
                .fold(f64::INFINITY, f64::min);
            if moved.abs() > 0.01 * smallest {
                rec.flags.push(Flag::TorqueZeroMoved);
            }
        }
        rec.torque_points = torque_points;
        if i.zero.is_none() {
            rec.error = Some(
                "no zero: CT2 and the taps never settled with CM1 stopped and CCV6 shut".into(),
            );
        }
        ConcentricJob {
            record: rec,
            setup: self.cfg.setup(),
        }
    }
}

impl Step {
    /// For the speed reading: the speed step's second window.
    fn is_speed(self) -> Option<bool> {
        matches!(self, Step::Speed(_)).then_some(false)
    }

    /// For the torque reading: the first window of the zero and the speed
    /// steps.
    fn reads_torque(self) -> Option<bool> {
        matches!(self, Step::Zero | Step::Speed(_)).then_some(true)
    }

    /// For `p3 − p4`: the zero's second window, the flow step's first.
    fn reads_head(self) -> Option<bool> {
        match self {
            Step::Zero => Some(false),
            Step::Flow(_) => Some(true),
            Step::Speed(_) => None,
        }
    }

    /// For the flow reading: the flow step's second window.
    fn is_flow(self) -> Option<bool> {
        matches!(self, Step::Flow(_)).then_some(false)
    }
}

/// A finished interval whose fits are still to be made: the sweeps' points
/// (their zero taken off) in a record without fits, and the setup. The
/// station hands it out ([`Output::Analyse`]); the shell runs
/// [`ConcentricJob::analyse`] off the loop that drives the valves (the
/// fits take 35–290 ms) and reports the record it returns. Pure: no clock,
/// no I/O.
#[derive(Debug, Clone, PartialEq)]
pub struct ConcentricJob {
    record: ConcentricRecord,
    setup: CouetteSetup,
}

impl ConcentricJob {
    /// The station that measured it.
    pub fn station(&self) -> &str {
        &self.record.station
    }

    /// The interval's record without its fits (its points, zero and
    /// flags): what a shell reports, with an `error`, should the analysis
    /// not return.
    pub fn unanalysed(&self) -> ConcentricRecord {
        self.record.clone()
    }

    /// The interval's record with its fits, agreement, combined value and
    /// flags ([`couette_fit::analyse`]); a record that already says why
    /// there is no measurement (no zero) comes back as it was.
    pub fn analyse(self) -> ConcentricRecord {
        let mut record = self.record;
        if record.error.is_some() {
            return record;
        }
        let rate = record.reference_shear_rate_1_s;
        let tp: Vec<TorquePoint> = record
            .torque_points
            .iter()
            .map(|p| TorquePoint {
                omega_rad_s: p.speed_rad_s,
                omega_std_rad_s: p.speed_sem_rad_s,
                torque_n_m: p.torque_n_m,
                torque_std_n_m: p.torque_sem_n_m,
                gradient_pa_m: p.gradient_pa_m,
            })
            .collect();
        let ap: Vec<AxialPoint> = record
            .axial_points
            .iter()
            .map(|p| AxialPoint {
                gradient_pa_m: p.gradient_pa_m,
                gradient_std_pa_m: p.gradient_sem_pa_m,
                flow_m3_s: p.flow_m3_s,
                flow_std_m3_s: p.flow_sem_m3_s,
                omega_rad_s: p.speed_rad_s,
            })
            .collect();
        let a = couette_fit::analyse(&tp, &ap, &self.setup);
        let fit = |f: &FlowCurveFit| {
            let (eta, sd) = f.viscosity_at(rate);
            let finite = sd.is_finite();
            ConcentricFit {
                model: f.model,
                yield_stress_pa: f.law.yield_stress_pa,
                yield_stress_std_pa: f.yield_stress_std_pa,
                consistency_k_pa_sn: f.law.consistency_k_pa_sn,
                consistency_k_std_pa_sn: f.consistency_k_std_pa_sn,
                flow_behaviour_n: f.law.flow_behaviour_n,
                flow_behaviour_n_std: f.flow_behaviour_n_std,
                viscosity_pa_s: finite.then_some(eta),
                viscosity_std_pa_s: finite.then_some(sd),
                points_used: f.points_used,
                points_dropped: f.points_dropped,
                shear_rate_range_1_s: f.rate_range_1_s,
                misfit: f.misfit,
                coupling_bound: f.coupling_bound,
                systematic_rel: f.systematic_rel,
                slip_m_per_pa_s: f.slip_m_per_pa_s,
            }
        };
        record.torque_fit = a.torque.as_ref().map(fit);
        record.axial_fit = a.axial.as_ref().map(fit);
        record.combined_fit = a.combined.as_ref().map(fit);
        if let Some(ag) = &a.agreement {
            record.agreement_chi2 = Some(ag.chi2);
            record.agreement_dof = Some(ag.dof);
            record.agreement_p_value = Some(ag.p_value);
        }
        if let Some((eta, sd)) = a.viscosity_pa_s {
            record.viscosity_pa_s = Some(eta);
            record.viscosity_std_pa_s = Some(sd);
        }
        for f in &a.flags {
            if !record.flags.contains(f) {
                record.flags.push(*f);
            }
        }
        if a.torque.is_none() && a.axial.is_none() {
            record.error = Some(format!(
                "no flow curve: {} torque and {} axial points usable",
                record.torque_points.len(),
                record.axial_points.len()
            ));
        }
        record
    }
}

impl Machine for ConcentricStation {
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
    }

    /// CM1 stopped and CCV6 fully open: nothing turns, and no pressure
    /// builds against a shut outlet.
    fn to_safe(&mut self, now: Duration) {
        if !matches!(self.phase, Phase::Faulted) {
            self.transition(now, Phase::Faulted);
        }
        self.set_targets(now, (0.0, 100.0));
    }

    fn command_all(&mut self, now: Duration) {
        self.next_refresh = now;
        self.refresh(now);
    }

    fn restart_allowance(&mut self, now: Duration) {
        for a in [&mut self.motor, &mut self.valve] {
            a.since = now;
            a.judged = false;
        }
    }

    fn unlatch(&mut self, now: Duration, start_at: Option<Duration>) {
        self.transition(now, Phase::Idle { start_at });
    }

    fn bus_resume_s(&self) -> f64 {
        self.cfg.bus_resume_s
    }
}

impl StationCore for ConcentricStation {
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
        ConcentricStation::handle_message(self, now, msg);
    }
    fn handle_command(&mut self, now: Duration, cmd: OperatorCommand) {
        ConcentricStation::handle_command(self, now, cmd);
    }
    fn handle_timeout(&mut self, now: Duration) {
        ConcentricStation::handle_timeout(self, now);
    }
    fn handle_bus_lost(&mut self, now: Duration, state: &'static str) {
        self.bus_lost(now, state);
    }
    fn handle_bus_restored(&mut self, now: Duration) {
        self.bus_restored(now);
    }
    fn handle_stall(&mut self, now: Duration, gap: Duration) {
        ConcentricStation::handle_stall(self, now, gap);
    }
    fn poll_timeout(&self) -> Option<Duration> {
        ConcentricStation::poll_timeout(self)
    }
    fn poll_output(&mut self) -> Option<Output> {
        self.link.poll_output()
    }
}
