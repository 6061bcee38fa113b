//! The helical-channel station core (report Fig. 2.9), sans-I/O like the
//! Marsh station: frames and operator commands in with their times, frames,
//! interval records, fault records and phase changes out through
//! [`HelicalStation::poll_output`], the next deadline from
//! [`HelicalStation::poll_timeout`]. No clock, no sockets.
//!
//! Flow is continuous. An interval sweeps control valve 8 through the
//! configured openings so the flow range identifies `n`; at each opening it
//! waits for `p2 − p5` and flow 3 to be steady (the steadiness test of
//! [`crate::steady`]), then takes `points_per_step` points, each the mean over
//! `point_s`. After the last opening (or at the interval timeout) the points
//! are fitted ([`crate::helical_fit`]) and one [`IntervalRecord`] goes out.
//!
//! The sweep adapts to the mud ([`SweepPlan`]): after an interval whose
//! chosen model has a yield stress, the next ones sweep
//! `yield_sweep_openings_pct` with `yield_point_s` points (lower openings,
//! longer points) until an interval's model has none. Each record names its
//! plan.
//!
//! Interlocks in every phase: a gauge above `pressure_max_pa`, a silent
//! instrument (data or heartbeat), valve 8 not reaching its opening. Each
//! opens valve 8 fully (no pressure builds against a closed outlet) and
//! latches the station Faulted until the operator starts it again.

use crate::duct::{self, DuctError, FluxTable};
use crate::duct_hb::HbFluxTable;
use crate::helical_fit::{self, Channel, FitOptions, Point, PointSems};
use crate::record::{Interlock, IntervalPoint, IntervalRecord, PhaseName, SweepPlan};
use crate::shared::{
    rounding_steps, Latch, Link, Machine, Nodes, OperatorCommand, Output, RearmPolicy, StationCore,
};
use crate::steady::{Stats, SteadyWindow};
use crate::temperature::TemperatureSpan;
use protocol::{Command, Component, Message, Node, Reading, StationSlot};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Duration;

/// Configuration of a helical-channel station.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HelicalConfig {
    /// Station name.
    pub name: String,
    /// Bus slot (nodes 32·slot + 22, 23, 25, 27, 28).
    pub slot: u8,
    /// The CAN interface this station's instruments are on; none: the
    /// file's top-level `interface` (as a Marsh station's
    /// [`crate::StationConfig::interface`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub interface: Option<String>,
    /// Channel height `h`.
    pub height_m: f64,
    /// Channel width `b`.
    pub width_m: f64,
    /// Effective length of channel 4 (between gauges 2 and 5).
    pub length_m: f64,
    /// Effective length of channel 6 (between gauges 5 and 7); none: one channel.
    pub second_length_m: Option<f64>,
    /// Valve 8 openings of the sweep.
    pub sweep_openings_pct: Vec<f64>,
    /// An interval is fitted after this long even if the sweep is unfinished.
    pub interval_timeout_s: f64,
    /// Steadiness window.
    pub steady_window_s: f64,
    /// Relative drift over the window still counted as steady.
    pub steady_rel_tol: f64,
    /// Length of one point's averaging window.
    pub point_s: f64,
    /// Points per opening.
    pub points_per_step: usize,
    /// Valve 8 openings of the sweep after an interval found a yield stress
    /// ([`SweepPlan::YieldStress`]); empty: the sweep never changes.
    pub yield_sweep_openings_pct: Vec<f64>,
    /// Length of one point's averaging window in that sweep.
    pub yield_point_s: f64,
    /// `interval_timeout_s` for that sweep.
    pub yield_interval_timeout_s: f64,
    /// An opening whose flow is not steady after this long is skipped (the
    /// points' own averaging time not counted).
    pub step_timeout_s: f64,
    /// Limit on gauges 2, 5, 7.
    pub pressure_max_pa: f64,
    /// Silent-instrument timeouts.
    pub data_timeout_s: f64,
    /// Heartbeat timeout.
    pub heartbeat_timeout_s: f64,
    /// Valve 8 must be within 2 % of its setpoint after this long.
    pub valve_travel_allowance_s: f64,
    /// Commands are repeated at this period.
    pub command_refresh_s: f64,
    /// Delay from the operator's start to the first interval.
    pub start_delay_s: f64,
    /// After the CAN bus returns from a loss that interrupted an interval,
    /// the next interval starts after this long.
    pub bus_resume_s: f64,
    /// After a transient fault (an instrument silent), the station re-arms
    /// itself once every required instrument has been heard for this long.
    pub rearm_after_s: f64,
    /// Re-arms allowed in any hour; past it a transient fault latches until
    /// the operator's start (0: every fault latches).
    pub rearm_max_per_hour: u32,
    /// Density for the generalised Reynolds number.
    pub density_kg_m3: f64,
    /// Reference shear rate of the apparent viscosity.
    pub reference_shear_rate_1_s: f64,
    /// Laminar limit of the generalised Reynolds number.
    pub laminar_reynolds_max: f64,
    /// Resolution of flow meter 3's transmitter: the step its readings are
    /// rounded to before they reach the bus (finer than the wire's count,
    /// 1e-10 m³/s). A point's standard error keeps the rounding that the
    /// readings' noise does not dither (Widrow), at the coarser of the two.
    pub flow_resolution_m3_s: f64,
    /// Resolution of the gauges' transmitters, as `flow_resolution_m3_s`.
    pub pressure_resolution_pa: f64,
    /// Standard uncertainty of temperature transmitter HTT10 at the
    /// channel inlet (°C); see the Marsh station's key of the same name.
    pub temperature_accuracy_std_c: f64,
}

impl Default for HelicalConfig {
    fn default() -> Self {
        HelicalConfig {
            name: "helical-1".into(),
            slot: 0,
            interface: None,
            height_m: 0.002,
            width_m: 0.008,
            length_m: 4.0,
            second_length_m: Some(2.0),
            // Four openings spaced geometrically, 2 s points: the fastest
            // setting of the sweep (docs/sweep-helical.csv) that keeps every
            // error within 80 % of its target (README).
            sweep_openings_pct: vec![100.0, 41.2, 17.0, 7.0],
            interval_timeout_s: 180.0,
            steady_window_s: 1.5,
            steady_rel_tol: 3e-3,
            point_s: 2.0,
            points_per_step: 2,
            // Eight openings spaced linearly down to 2 %, 12 s points: on the
            // yield-stress mud of the sweep the shortest of those tried that
            // meets the targets with their headroom (README, "helical
            // channel on a yield-stress mud").
            yield_sweep_openings_pct: vec![100.0, 86.0, 72.0, 58.0, 44.0, 30.0, 16.0, 2.0],
            yield_point_s: 12.0,
            yield_interval_timeout_s: 400.0,
            step_timeout_s: 20.0,
            pressure_max_pa: 500e3,
            data_timeout_s: 1.0,
            heartbeat_timeout_s: 3.5,
            valve_travel_allowance_s: 8.0,
            command_refresh_s: 1.0,
            start_delay_s: 0.0,
            bus_resume_s: 5.0,
            rearm_after_s: 30.0,
            rearm_max_per_hour: 3,
            density_kg_m3: 1200.0,
            reference_shear_rate_1_s: 511.0,
            laminar_reynolds_max: 2100.0,
            flow_resolution_m3_s: 1e-9,
            pressure_resolution_pa: 1.0,
            temperature_accuracy_std_c: 0.15,
        }
    }
}

/// Why a helical station could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HelicalError {
    /// A configuration value that cannot work.
    #[error("helical config {field}: {reason}")]
    Config {
        /// Field.
        field: &'static str,
        /// Why.
        reason: String,
    },
    /// The duct table for the channel could not be built.
    #[error(transparent)]
    Duct(#[from] DuctError),
}

impl HelicalConfig {
    /// Check the config; returns its slot.
    pub fn validate(&self) -> Result<StationSlot, HelicalError> {
        if let Some(e) = self.problems().into_iter().next() {
            return Err(e);
        }
        StationSlot::new(self.slot).ok_or_else(|| HelicalError::Config {
            field: "slot",
            reason: "not in 0..4".into(),
        })
    }

    /// Every field that cannot work (for `rheod check-config`).
    pub fn problems(&self) -> Vec<HelicalError> {
        let bad = |field: &'static str, reason: &str| HelicalError::Config {
            field,
            reason: reason.into(),
        };
        let mut errs = Vec::new();
        if StationSlot::new(self.slot).is_none() {
            errs.push(bad("slot", "not in 0..4"));
        }
        for (f, v) in [
            ("height_m", self.height_m),
            ("width_m", self.width_m),
            ("length_m", self.length_m),
            ("steady_rel_tol", self.steady_rel_tol),
            ("pressure_max_pa", self.pressure_max_pa),
            ("density_kg_m3", self.density_kg_m3),
            ("reference_shear_rate_1_s", self.reference_shear_rate_1_s),
            ("laminar_reynolds_max", self.laminar_reynolds_max),
        ] {
            if !(v.is_finite() && v > 0.0) {
                errs.push(bad(f, "must be a positive number"));
            }
        }
        for (f, v) in [
            ("flow_resolution_m3_s", self.flow_resolution_m3_s),
            ("pressure_resolution_pa", self.pressure_resolution_pa),
            (
                "temperature_accuracy_std_c",
                self.temperature_accuracy_std_c,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                errs.push(bad(f, "must be 0 or more"));
            }
        }
        if self.sweep_openings_pct.is_empty()
            || self
                .sweep_openings_pct
                .iter()
                .any(|o| !(*o > 0.0 && *o <= 100.0))
        {
            errs.push(bad("sweep_openings_pct", "needs openings in (0, 100] %"));
        }
        if self
            .yield_sweep_openings_pct
            .iter()
            .any(|o| !(*o > 0.0 && *o <= 100.0))
        {
            errs.push(bad(
                "yield_sweep_openings_pct",
                "needs openings in (0, 100] % (or none: the sweep never changes)",
            ));
        }
        if self.points_per_step == 0 {
            errs.push(bad("points_per_step", "must be at least 1"));
        }
        if self
            .second_length_m
            .is_some_and(|l| !(l > 0.0 && l < self.length_m))
        {
            errs.push(bad(
                "second_length_m",
                "must be positive and shorter than length_m",
            ));
        }
        // The bounds every station kind shares (crate::config).
        let config_error = |e: crate::config::ConfigError| HelicalError::Config {
            field: e.field,
            reason: e.reason,
        };
        errs.extend(crate::config::name_problem(&self.name).map(config_error));
        for (f, v, zero_ok) in [
            ("interval_timeout_s", self.interval_timeout_s, false),
            ("steady_window_s", self.steady_window_s, false),
            ("point_s", self.point_s, false),
            ("yield_point_s", self.yield_point_s, false),
            (
                "yield_interval_timeout_s",
                self.yield_interval_timeout_s,
                false,
            ),
            ("step_timeout_s", self.step_timeout_s, false),
            ("data_timeout_s", self.data_timeout_s, false),
            ("heartbeat_timeout_s", self.heartbeat_timeout_s, false),
            (
                "valve_travel_allowance_s",
                self.valve_travel_allowance_s,
                false,
            ),
            ("command_refresh_s", self.command_refresh_s, false),
            ("start_delay_s", self.start_delay_s, true),
            ("bus_resume_s", self.bus_resume_s, true),
            ("rearm_after_s", self.rearm_after_s, true),
        ] {
            errs.extend(crate::config::duration_problem(f, v, zero_ok).map(config_error));
        }
        errs
    }

    fn channel(&self) -> Channel {
        Channel {
            height_m: self.height_m,
            width_m: self.width_m,
            length_m: self.length_m,
            second_length_m: self.second_length_m,
        }
    }
}

/// The instruments the station cannot run without: every helical node but
/// temperature transmitter HTT10 (issue 15: a silent HTT10 trips nothing).
const REQUIRED: [Component; 5] = [
    Component::HelicalGauge2,
    Component::HelicalFlowMeter3,
    Component::HelicalGauge5,
    Component::HelicalGauge7,
    Component::HelicalValve8,
];

#[derive(Debug, Clone)]
struct Sweep {
    interval: u64,
    plan: SweepPlan,
    started: Duration,
    step: usize,
    step_since: Duration,
    dp: SteadyWindow,
    flow: SteadyWindow,
    point: Option<(Duration, PointStats)>,
    points_in_step: usize,
    /// When valve 8 reported the step's opening; the steadiness windows hold
    /// only data from then on, so the valve's travel cannot pass as steady.
    arrived: bool,
    points: Vec<IntervalPoint>,
    unsteady_steps: usize,
    lost_at_start: u64,
    /// Transmitter HTT10's readings while points are averaged.
    temperature: TemperatureSpan,
}

/// The readings averaged into one point: flow meter 3, the two drops, and
/// their sum `p2 − p7` (whose scatter gives the drops' covariance).
#[derive(Debug, Clone, Copy, Default)]
struct PointStats {
    q: Stats,
    d1: Stats,
    d2: Stats,
    total: Stats,
}

impl PointStats {
    /// The point at `opening_pct`, with the standard errors of its means
    /// (the rounding included: the coarser of the transmitters' resolution
    /// and the wire's count).
    fn point(&self, opening_pct: f64, two: bool, cfg: &HelicalConfig) -> IntervalPoint {
        let (q_step, p_step) = rounding_steps(cfg.flow_resolution_m3_s, cfg.pressure_resolution_pa);
        let sem_p = |s: &Stats| s.std_of_mean_quantised(p_step);
        let (v1, v2, vt) = (
            sem_p(&self.d1).powi(2),
            sem_p(&self.d2).powi(2),
            sem_p(&self.total).powi(2),
        );
        IntervalPoint {
            opening_pct,
            flow_m3_s: self.q.mean(),
            dp_pa: self.d1.mean(),
            dp2_pa: two.then(|| self.d2.mean()),
            flow_sem_m3_s: self.q.std_of_mean_quantised(q_step),
            dp_sem_pa: v1.sqrt(),
            dp2_sem_pa: two.then(|| v2.sqrt()),
            // var(d1 + d2) = var d1 + var d2 + 2 cov, kept inside the
            // Cauchy–Schwarz bound against the estimates' own noise.
            dp_dp2_cov_pa2: two.then(|| {
                let lim = (v1 * v2).sqrt();
                (0.5 * (vt - v1 - v2)).clamp(-lim, lim)
            }),
        }
    }
}

#[derive(Debug, Clone)]
enum Phase {
    Idle { start_at: Option<Duration> },
    Sweep(Box<Sweep>),
    Faulted,
}

impl Phase {
    fn name(&self) -> PhaseName {
        match self {
            Phase::Idle { .. } => PhaseName::Idle,
            Phase::Sweep(_) => PhaseName::Sweep,
            Phase::Faulted => PhaseName::Faulted,
        }
    }
}

/// One helical-channel station. See the module docs for the contract.
#[derive(Debug, Clone)]
pub struct HelicalStation {
    cfg: HelicalConfig,
    /// Slot, nodes, liveness, bus, latch and outputs (module
    /// [`crate::shared`]).
    link: Link,
    table: Arc<FluxTable>,
    /// The yield-stress table, once the shell has built it off the loop
    /// ([`HelicalStation::handle_hb_table`]); until then intervals fit
    /// Newtonian and power law only, flagged `yield_stress_not_tested`.
    hb_table: Option<Arc<HbFluxTable>>,
    phase: Phase,
    intervals: u64,
    /// The plan the next interval sweeps.
    next_plan: SweepPlan,
    p2: Option<f64>,
    p5: Option<f64>,
    opening_cmd_pct: f64,
    opening_cmd_since: Duration,
    opening_reported_pct: Option<f64>,
    /// When valve 8's last report arrived.
    opening_reported_at: Option<Duration>,
    valve_alarmed: bool,
    /// The check at the end of the travel allowance has run.
    valve_deadline_spent: bool,
    next_refresh: Duration,
}

fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

impl HelicalStation {
    /// A station at `now` with valve 8 fully open; builds (or reuses) the
    /// duct table for the channel's aspect ratio.
    pub fn new(cfg: HelicalConfig, now: Duration) -> Result<Self, HelicalError> {
        let slot = cfg.validate()?;
        let table = duct::table(cfg.channel().alpha())?;
        let link = Link::new(
            cfg.name.clone(),
            slot,
            Nodes {
                all: &Component::HELICAL,
                required: &REQUIRED,
                // HTT10 is watched by nothing (its silence costs the record
                // its temperature, not the station its interval), but it is
                // started and read like the others; no other node is heard.
                heard: |c| c == Component::HelicalTemperature10,
            },
            |_| true,
            (cfg.data_timeout_s, cfg.heartbeat_timeout_s),
            Latch::new(RearmPolicy::from_config(
                cfg.rearm_after_s,
                cfg.rearm_max_per_hour,
            )),
            now,
        );
        let mut st = HelicalStation {
            link,
            table,
            hb_table: None,
            phase: Phase::Idle { start_at: None },
            intervals: 0,
            next_plan: SweepPlan::Default,
            p2: None,
            p5: None,
            opening_cmd_pct: 100.0,
            opening_cmd_since: now,
            opening_reported_pct: None,
            opening_reported_at: None,
            valve_alarmed: false,
            valve_deadline_spent: false,
            next_refresh: now,
            cfg,
        };
        st.start_nodes(now);
        Ok(st)
    }

    /// The bus went away (`state`: `down` or `bus_off`): trip (valve 8 fully
    /// open, the interval abandoned) and judge no silence until it is back.
    pub fn handle_bus_lost(&mut self, now: Duration, state: &'static str) {
        self.bus_lost(now, state);
    }

    /// The bus is back: restart the nodes, command valve 8 again, count
    /// liveness from `now`; resume after `bus_resume_s` if the loss
    /// interrupted intervals and is the only latched fault.
    pub fn handle_bus_restored(&mut self, now: Duration) {
        self.bus_restored(now);
    }

    /// The shell could not listen for `gap` up to `now` (its own loop
    /// stalled): silence and valve 8's travel allowance are counted on the
    /// time it listened, as [`crate::Station::handle_stall`] does.
    pub fn handle_stall(&mut self, now: Duration, gap: Duration) {
        self.link.excuse(gap, now);
        self.opening_cmd_since = (self.opening_cmd_since + gap)
            .min(now)
            .max(self.opening_cmd_since);
    }

    /// The aspect ratio `h/b` whose yield-stress table this station still
    /// waits for (none once it has one). The core does not make it: a shell
    /// does (off the loop, from the shipped surface, [`crate::duct_hb::table`];
    /// the deterministic harness on request) and hands it in.
    pub fn hb_table_wanted(&self) -> Option<f64> {
        self.hb_table.is_none().then(|| self.cfg.channel().alpha())
    }

    /// The yield-stress table for the channel: from the next interval fit on,
    /// Bingham and Herschel–Bulkley are tested too. A table for another
    /// aspect ratio is refused (kept out, logged).
    pub fn handle_hb_table(&mut self, table: Arc<HbFluxTable>) {
        let alpha = self.cfg.channel().alpha();
        if (table.alpha() - alpha).abs() > 1e-9 {
            tracing::error!(station = %self.cfg.name, table_alpha = table.alpha(), alpha, "yield-stress table for another channel refused");
            return;
        }
        self.hb_table = Some(table);
    }

    /// The configuration.
    pub fn config(&self) -> &HelicalConfig {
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

    fn send(&mut self, msgs: Vec<Message>) {
        self.link.send(msgs);
    }

    fn valve_command(&self) -> Message {
        Message::Command {
            node: Node::new(self.link.slot, Component::HelicalValve8),
            command: Command::ThrottleSetpoint {
                opening_pct: self.opening_cmd_pct,
            },
        }
    }

    fn set_opening(&mut self, now: Duration, pct: f64) {
        if self.opening_cmd_pct != pct {
            self.opening_cmd_pct = pct;
            self.opening_cmd_since = now;
            self.valve_alarmed = false;
            self.valve_deadline_spent = false;
            let m = self.valve_command();
            self.send(vec![m]);
        }
    }

    fn refresh(&mut self, now: Duration) {
        if now >= self.next_refresh {
            let m = self.valve_command();
            self.send(vec![m]);
            self.next_refresh =
                now + crate::config::saturating_duration_s(self.cfg.command_refresh_s);
        }
    }

    /// The earliest time [`HelicalStation::handle_timeout`] has work.
    pub fn poll_timeout(&self) -> Option<Duration> {
        let mut t = self.next_refresh;
        if self.link.bus.is_lost() {
            return Some(t);
        }
        if let Some(d) = self.link.watch_deadline() {
            t = t.min(d);
        }
        if !self.valve_alarmed && !self.valve_deadline_spent {
            t = t.min(self.valve_due());
        }
        match &self.phase {
            Phase::Idle { start_at: Some(s) } => t = t.min(*s),
            Phase::Faulted => {
                if let Some(d) = self.link.latch.deadline() {
                    t = t.min(d);
                }
            }
            Phase::Sweep(s) => {
                t = t.min(s.started + self.interval_timeout(s.plan));
                t = t.min(self.step_deadline(s));
            }
            _ => {}
        }
        Some(t)
    }

    /// Operator commands (start also clears a latched fault; stop finishes
    /// nothing — an interval is short — and goes idle; abort the same).
    pub fn handle_command(&mut self, now: Duration, cmd: OperatorCommand) {
        match cmd {
            OperatorCommand::Start => {
                if matches!(self.phase, Phase::Idle { .. } | Phase::Faulted) {
                    self.link.latch.clear();
                    // Perhaps another mud: learn it again.
                    self.next_plan = SweepPlan::Default;
                    let at = now + crate::config::saturating_duration_s(self.cfg.start_delay_s);
                    if at <= now {
                        self.begin_interval(now);
                    } else {
                        // A phase change like any other: from faulted the
                        // status and the store must see the latch cleared.
                        self.transition(now, Phase::Idle { start_at: Some(at) });
                    }
                }
            }
            OperatorCommand::Stop | OperatorCommand::Abort => {
                if !matches!(self.phase, Phase::Faulted) {
                    self.transition(now, Phase::Idle { start_at: None });
                    self.set_opening(now, 100.0);
                }
            }
        }
    }

    fn transition(&mut self, now: Duration, next: Phase) {
        let from = self.phase.name();
        self.phase = next;
        let to = self.phase.name();
        self.link.phase_change(now, from, to, self.intervals);
    }

    fn begin_interval(&mut self, now: Duration) {
        self.intervals += 1;
        let w = self.cfg.steady_window_s;
        let plan = self.next_plan;
        let sweep = Sweep {
            interval: self.intervals,
            plan,
            started: now,
            step: 0,
            step_since: now,
            dp: SteadyWindow::new(w),
            flow: SteadyWindow::new(w),
            point: None,
            points_in_step: 0,
            arrived: false,
            points: Vec::new(),
            unsteady_steps: 0,
            lost_at_start: self.link.lost_frames,
            temperature: TemperatureSpan::default(),
        };
        self.transition(now, Phase::Sweep(Box::new(sweep)));
        let first = self.openings(plan)[0];
        self.set_opening(now, first);
    }

    /// The openings a plan sweeps (never empty: the default's are checked
    /// non-empty, and the yield plan is chosen only when it has openings).
    fn openings(&self, plan: SweepPlan) -> &[f64] {
        match plan {
            SweepPlan::Default => &self.cfg.sweep_openings_pct,
            SweepPlan::YieldStress => &self.cfg.yield_sweep_openings_pct,
        }
    }

    fn point_length(&self, plan: SweepPlan) -> Duration {
        crate::config::saturating_duration_s(match plan {
            SweepPlan::Default => self.cfg.point_s,
            SweepPlan::YieldStress => self.cfg.yield_point_s,
        })
    }

    /// When the opening of `s` is given up as not steady: `step_timeout_s`
    /// of waiting for steady flow, not counting the points' averaging (the
    /// yield plan's points alone outlast it).
    fn step_deadline(&self, s: &Sweep) -> Duration {
        let points = s.points_in_step as u32 + u32::from(s.point.is_some());
        s.step_since
            + crate::config::saturating_duration_s(self.cfg.step_timeout_s)
            + self.point_length(s.plan) * points
    }

    fn interval_timeout(&self, plan: SweepPlan) -> Duration {
        crate::config::saturating_duration_s(match plan {
            SweepPlan::Default => self.cfg.interval_timeout_s,
            SweepPlan::YieldStress => self.cfg.yield_interval_timeout_s,
        })
    }

    /// Timers: refresh, silent instruments, valve allowance, step and interval timeouts.
    pub fn handle_timeout(&mut self, now: Duration) {
        self.refresh(now);
        if self.link.bus.is_lost() {
            return;
        }
        self.trip_silences(now);
        self.check_valve(now);
        self.poll_rearm(now);
        let (timed_out, step_out) = match &self.phase {
            Phase::Idle { start_at: Some(s) } if now >= *s => {
                self.begin_interval(now);
                (false, false)
            }
            Phase::Sweep(s) => (
                now >= s.started + self.interval_timeout(s.plan),
                now >= self.step_deadline(s),
            ),
            _ => (false, false),
        };
        if timed_out {
            self.finish_interval(now);
        } else if step_out {
            if let Phase::Sweep(s) = &mut self.phase {
                s.unsteady_steps += 1;
            }
            self.next_step(now);
        }
    }

    /// When valve 8's travel allowance for its last command ends.
    fn valve_due(&self) -> Duration {
        self.opening_cmd_since
            + crate::config::saturating_duration_s(self.cfg.valve_travel_allowance_s)
    }

    /// Trip when valve 8 still reports an opening other than its command
    /// once the travel allowance is over. A report from before the
    /// allowance ended (the node or the bus held the next one back) is not
    /// judged: the next report is. A valve never heard from trips at the
    /// allowance's end.
    fn check_valve(&mut self, now: Duration) {
        let due = self.valve_due();
        if self.valve_alarmed || now < due {
            return;
        }
        let ok = self
            .opening_reported_pct
            .is_some_and(|r| (r - self.opening_cmd_pct).abs() <= 2.0);
        // The allowance's deadline is spent, passed or not: a passed check
        // must not leave it behind (the loop ran it 130,000 times a second
        // until the next command). Later reports are checked as they come.
        self.valve_deadline_spent = true;
        let stale = self.opening_reported_at.is_some_and(|t| t < due);
        if !ok && !stale {
            let reported = self
                .opening_reported_pct
                .map_or("nothing".to_string(), |r| format!("{r:.1} %"));
            let commanded = format!("{:.1} %", self.opening_cmd_pct);
            let msg = format!("HCV8 commanded {commanded} but reports {reported}");
            self.trip(
                now,
                Interlock::ActuatorMismatch {
                    component: "HCV8".into(),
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

    fn handle_reading(&mut self, now: Duration, c: Component, reading: Reading) {
        let t = secs(now);
        match (c, reading) {
            (Component::HelicalValve8, Reading::ThrottlePosition { opening_pct }) => {
                self.opening_reported_pct = Some(opening_pct);
                self.opening_reported_at = Some(now);
                self.check_valve(now);
            }
            (
                _,
                Reading::Pressure {
                    pressure_pa,
                    sensor_fault,
                },
            ) => {
                if sensor_fault {
                    self.trip(
                        now,
                        Interlock::SensorFault {
                            component: c.tag().into(),
                        },
                        format!("{c} reports a sensor fault"),
                    );
                    return;
                }
                if pressure_pa > self.cfg.pressure_max_pa {
                    let msg = format!(
                        "{c} reads {:.0} kPa, limit {:.0} kPa",
                        pressure_pa / 1e3,
                        self.cfg.pressure_max_pa / 1e3
                    );
                    self.trip(
                        now,
                        Interlock::ChannelOverpressure {
                            component: c.tag().into(),
                            pressure_pa,
                        },
                        msg,
                    );
                    return;
                }
                match c {
                    Component::HelicalGauge2 => self.p2 = Some(pressure_pa),
                    Component::HelicalGauge5 => self.p5 = Some(pressure_pa),
                    Component::HelicalGauge7 => {
                        if let (Some(p2), Some(p5)) = (self.p2, self.p5) {
                            let (dp, dp2) = (p2 - p5, p5 - pressure_pa);
                            if let Phase::Sweep(s) = &mut self.phase {
                                s.dp.push(t, dp);
                                if let Some((_, st)) = &mut s.point {
                                    st.d1.push(dp);
                                    st.d2.push(dp2);
                                    st.total.push(dp + dp2);
                                }
                            }
                            self.evaluate(now);
                        }
                    }
                    _ => {}
                }
            }
            (
                Component::HelicalTemperature10,
                Reading::Temperature {
                    temperature_c,
                    sensor_fault: false,
                },
            ) => {
                if let Phase::Sweep(s) = &mut self.phase {
                    if s.point.is_some() {
                        s.temperature.push(temperature_c);
                    }
                }
            }
            (
                Component::HelicalFlowMeter3,
                Reading::Flow {
                    flow_m3_s,
                    sensor_fault,
                },
            ) => {
                if sensor_fault {
                    self.trip(
                        now,
                        Interlock::SensorFault {
                            component: c.tag().into(),
                        },
                        format!("{c} reports a sensor fault"),
                    );
                    return;
                }
                if let Phase::Sweep(s) = &mut self.phase {
                    s.flow.push(t, flow_m3_s);
                    if let Some((_, st)) = &mut s.point {
                        st.q.push(flow_m3_s);
                    }
                }
                self.evaluate(now);
            }
            _ => {}
        }
    }

    fn evaluate(&mut self, now: Duration) {
        let rel = self.cfg.steady_rel_tol;
        let Phase::Sweep(s) = &self.phase else {
            return;
        };
        let point_s = self.point_length(s.plan);
        let per_step = self.cfg.points_per_step;
        let opening = self.opening_cmd_pct;
        let Phase::Sweep(s) = &mut self.phase else {
            return;
        };
        match &s.point {
            None => {
                // Start a point once the valve has arrived and the flow settled.
                if !s.arrived {
                    if self
                        .opening_reported_pct
                        .is_some_and(|r| (r - opening).abs() <= 0.5)
                    {
                        s.arrived = true;
                        s.dp.clear();
                        s.flow.clear();
                    }
                    return;
                }
                if s.dp.is_steady(rel, 1.0) && s.flow.is_steady(rel, 1e-10) {
                    s.point = Some((now, PointStats::default()));
                }
            }
            Some((since, st)) => {
                if now < *since + point_s {
                    return;
                }
                if st.q.count() >= 3 && st.d1.count() >= 3 {
                    let two = self.cfg.second_length_m.is_some();
                    s.points.push(st.point(opening, two, &self.cfg));
                    s.points_in_step += 1;
                }
                s.point = None;
                if s.points_in_step >= per_step {
                    self.next_step(now);
                }
            }
        }
    }

    fn next_step(&mut self, now: Duration) {
        let Phase::Sweep(s) = &self.phase else {
            return;
        };
        let plan = s.plan;
        let n_steps = self.openings(plan).len();
        let Phase::Sweep(s) = &mut self.phase else {
            return;
        };
        s.step += 1;
        s.step_since = now;
        s.points_in_step = 0;
        s.point = None;
        s.arrived = false;
        s.dp.clear();
        s.flow.clear();
        if s.step >= n_steps {
            self.finish_interval(now);
        } else {
            let step = s.step;
            let o = self.openings(plan)[step];
            self.set_opening(now, o);
        }
    }

    fn finish_interval(&mut self, now: Duration) {
        let Phase::Sweep(s) = std::mem::replace(&mut self.phase, Phase::Idle { start_at: None })
        else {
            return;
        };
        let pts: Vec<Point> = s
            .points
            .iter()
            .map(|p| Point {
                flow_m3_s: p.flow_m3_s,
                dp_pa: p.dp_pa,
                dp2_pa: p.dp2_pa,
                sems: Some(PointSems {
                    flow_m3_s: p.flow_sem_m3_s,
                    dp_pa: p.dp_sem_pa,
                    dp2_pa: p.dp2_sem_pa.unwrap_or(0.0),
                    dp_dp2_cov_pa2: p.dp_dp2_cov_pa2.unwrap_or(0.0),
                }),
            })
            .collect();
        let opts = FitOptions {
            density_kg_m3: Some(self.cfg.density_kg_m3),
            laminar_reynolds_max: self.cfg.laminar_reynolds_max,
            reference_shear_rate_1_s: self.cfg.reference_shear_rate_1_s,
            ..FitOptions::default()
        };
        let result = helical_fit::fit_with_yield(
            &self.cfg.channel(),
            &pts,
            &self.table,
            self.hb_table.as_deref(),
            &opts,
        );
        // The next interval's sweep: the yield plan while the chosen model
        // has a yield stress; a failed fit keeps the plan.
        if let Ok(f) = &result {
            self.next_plan = if f.model.has_yield() && !self.cfg.yield_sweep_openings_pct.is_empty()
            {
                SweepPlan::YieldStress
            } else {
                SweepPlan::Default
            };
        }
        let mut flags: Vec<String> = Vec::new();
        if s.unsteady_steps > 0 {
            flags.push("step_not_steady".into());
        }
        let lost = self.link.lost_frames.saturating_sub(s.lost_at_start);
        if lost > 0 {
            flags.push("frames_lost".into());
        }
        let temperature = s.temperature.summary(self.cfg.temperature_accuracy_std_c);
        if temperature.is_none() {
            flags.push("no_temperature".into());
        }
        let record = match result {
            Ok(f) => {
                flags.extend(f.flags.iter().map(|fl| fl.as_str().to_string()));
                IntervalRecord {
                    station: self.cfg.name.clone(),
                    interval: s.interval,
                    started_s: secs(s.started),
                    finished_s: secs(now),
                    sweep_plan: s.plan,
                    model: Some(f.model),
                    flow_behaviour_n: f.n,
                    flow_behaviour_n_std: f.n_std,
                    flow_behaviour_n_ci95: f.n_ci95,
                    yield_stress_pa: f.yield_stress_pa,
                    yield_stress_std_pa: f.yield_stress_std_pa,
                    yield_stress_ci95: f.yield_stress_ci95,
                    consistency_m_pa_sn: Some(f.consistency_m_pa_sn),
                    consistency_m_std_pa_sn: Some(f.consistency_m_std),
                    consistency_m_ci95: Some(f.m_ci95),
                    apparent_viscosity_pa_s: Some(f.apparent_viscosity_pa_s),
                    reference_shear_rate_1_s: self.cfg.reference_shear_rate_1_s,
                    end_loss_pa: f.end_loss_pa,
                    residual_std: Some(f.residual_std),
                    converged: f.converged,
                    reynolds_max: f.reynolds_max,
                    points: s.points.clone(),
                    outliers: f.outliers,
                    flags,
                    error: None,
                    lost_frames: lost,
                    temperature_c: temperature.map(|t| t.temperature_c),
                    temperature_std_c: temperature.map(|t| t.temperature_std_c),
                }
            }
            Err(e) => IntervalRecord {
                station: self.cfg.name.clone(),
                interval: s.interval,
                started_s: secs(s.started),
                finished_s: secs(now),
                sweep_plan: s.plan,
                model: None,
                flow_behaviour_n: None,
                flow_behaviour_n_std: None,
                flow_behaviour_n_ci95: None,
                yield_stress_pa: None,
                yield_stress_std_pa: None,
                yield_stress_ci95: None,
                consistency_m_pa_sn: None,
                consistency_m_std_pa_sn: None,
                consistency_m_ci95: None,
                apparent_viscosity_pa_s: None,
                reference_shear_rate_1_s: self.cfg.reference_shear_rate_1_s,
                end_loss_pa: None,
                residual_std: None,
                converged: false,
                reynolds_max: None,
                points: s.points.clone(),
                outliers: Vec::new(),
                flags,
                error: Some(e.to_string()),
                lost_frames: lost,
                temperature_c: temperature.map(|t| t.temperature_c),
                temperature_std_c: temperature.map(|t| t.temperature_std_c),
            },
        };
        self.link.push(Output::Interval(Box::new(record)));
        // Straight on to the next interval: flow is continuous.
        self.phase = Phase::Sweep(s);
        self.begin_interval(now);
    }
}

impl Machine for HelicalStation {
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

    /// Valve 8 fully open: no pressure builds against a closed outlet.
    fn to_safe(&mut self, now: Duration) {
        if !matches!(self.phase, Phase::Faulted) {
            self.transition(now, Phase::Faulted);
        }
        self.set_opening(now, 100.0);
    }

    fn command_all(&mut self, now: Duration) {
        self.next_refresh = now;
        self.refresh(now);
    }

    fn restart_allowance(&mut self, now: Duration) {
        self.opening_cmd_since = now;
        self.valve_alarmed = false;
        self.valve_deadline_spent = false;
    }

    fn unlatch(&mut self, now: Duration, start_at: Option<Duration>) {
        self.transition(now, Phase::Idle { start_at });
    }

    fn bus_resume_s(&self) -> f64 {
        self.cfg.bus_resume_s
    }
}

impl StationCore for HelicalStation {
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
        HelicalStation::handle_message(self, now, msg);
    }
    fn handle_command(&mut self, now: Duration, cmd: OperatorCommand) {
        HelicalStation::handle_command(self, now, cmd);
    }
    fn handle_timeout(&mut self, now: Duration) {
        HelicalStation::handle_timeout(self, now);
    }
    fn handle_bus_lost(&mut self, now: Duration, state: &'static str) {
        self.bus_lost(now, state);
    }
    fn handle_bus_restored(&mut self, now: Duration) {
        self.bus_restored(now);
    }
    fn handle_stall(&mut self, now: Duration, gap: Duration) {
        HelicalStation::handle_stall(self, now, gap);
    }
    fn poll_timeout(&self) -> Option<Duration> {
        HelicalStation::poll_timeout(self)
    }
    fn poll_output(&mut self) -> Option<Output> {
        self.link.poll_output()
    }
}
