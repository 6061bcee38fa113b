//! What every station core shares, whatever its rig: the outputs and the
//! operator's commands, the [`StationCore`] trait the bus's dispatcher
//! drives, and the machinery under both cores — the bus link, node
//! start-up, liveness watches, the latch keyed by a typed interlock, and
//! trip handling ([`Machine`]).
//!
//! What it owns: how a frame from a station's slot becomes a reading (or a
//! watch's news, or a restarted node), when a silence trips, which causes
//! are latched and when a transient one re-arms, what a trip sends, how the
//! bus's loss and return are handled. What it must not do: know a phase, an
//! instrument's meaning or a record's fields (those are the Marsh core's,
//! [`crate::station`], and the helical core's, [`crate::helical`]); read a
//! clock or do I/O.

mod bus;
mod latch;
mod link;
mod rearm;
mod watch;

pub(crate) use latch::Latch;
pub(crate) use link::{Link, Nodes};
pub(crate) use rearm::RearmPolicy;
pub use rearm::REARM_AFTER_MAX_S;

use crate::record::{CycleRecord, FaultRecord, Interlock, IntervalRecord, PhaseChange, PhaseName};
use protocol::{CanFrame, Message, StationSlot};
use std::time::Duration;

/// Operator commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OperatorCommand {
    /// Start cycling (after the configured start delay); also clears a latched fault.
    Start,
    /// Finish the cycle in progress (return and vent), then go idle.
    Stop,
    /// Go to the safe state now.
    Abort,
}

/// What the station wants done.
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    /// Put this frame on the bus.
    Transmit(CanFrame),
    /// A finished cycle's measurement.
    Record(Box<CycleRecord>),
    /// A finished helical-station interval.
    Interval(Box<IntervalRecord>),
    /// A finished concentric-station interval whose fits are still to be
    /// made: the shell runs [`crate::concentric::ConcentricJob::analyse`]
    /// off its loop and reports the record (the fits take 35–290 ms, too
    /// long to hold the valves' loop).
    Analyse(Box<crate::concentric::ConcentricJob>),
    /// An interlock tripped.
    Fault(FaultRecord),
    /// The phase changed.
    Phase(PhaseChange),
}

/// One station core, of any kind, as the bus's dispatcher drives it
/// ([`crate::multi::StationSet`]): sans-I/O, every input with its time,
/// outputs drained with [`StationCore::poll_output`] after each.
pub trait StationCore {
    /// Its name (records, faults and phase changes carry it).
    fn name(&self) -> &str;
    /// The bus slot it owns.
    fn slot(&self) -> StationSlot;
    /// The current phase.
    fn phase(&self) -> PhaseName;
    /// Frames detected lost from sequence gaps since start.
    fn lost_frames(&self) -> u64;
    /// Measurements dropped as duplicates or overtaken since start.
    fn repeated_frames(&self) -> u64;
    /// A decoded message from the bus, received at `now` (other slots' are
    /// ignored).
    fn handle_message(&mut self, now: Duration, msg: &Message);
    /// An operator command.
    fn handle_command(&mut self, now: Duration, cmd: OperatorCommand);
    /// Its timers, when the time from [`StationCore::poll_timeout`] has come
    /// (early or twice is harmless).
    fn handle_timeout(&mut self, now: Duration);
    /// The bus went away (`down`, `bus_off`).
    fn handle_bus_lost(&mut self, now: Duration, state: &'static str);
    /// The bus is back.
    fn handle_bus_restored(&mut self, now: Duration);
    /// The shell could not listen for `gap` up to `now`.
    fn handle_stall(&mut self, now: Duration, gap: Duration);
    /// The earliest time [`StationCore::handle_timeout`] has work.
    fn poll_timeout(&self) -> Option<Duration>;
    /// The next output, if any.
    fn poll_output(&mut self) -> Option<Output>;
}

/// The steps both cores take the same way, written once over the few
/// things in which they differ (which phase is running, what the safe state
/// commands, which actuators there are).
pub(crate) trait Machine {
    /// The shared part of the station.
    fn link(&self) -> &Link;
    /// The shared part of the station.
    fn link_mut(&mut self) -> &mut Link;
    /// The current phase.
    fn phase_name(&self) -> PhaseName;
    /// Cycling or about to: a trip now interrupts work that a re-arm or the
    /// bus's return resumes.
    fn running(&self) -> bool;
    /// Before a new fault record goes out (the Marsh core's held record
    /// goes first: it is the last cycle's).
    fn before_fault(&mut self) {}
    /// After a new fault record: to faulted, in the safe state.
    fn to_safe(&mut self, now: Duration);
    /// Every actuator's command again, after the nodes' start.
    fn command_all(&mut self, now: Duration);
    /// Count the actuators' travel allowances afresh from `now` (the bus is
    /// back: no report could arrive while it was gone).
    fn restart_allowance(&mut self, now: Duration);
    /// Leave faulted for idle, starting at `start_at` (a re-arm, the bus's
    /// return).
    fn unlatch(&mut self, now: Duration, start_at: Option<Duration>);
    /// The configured `bus_resume_s`.
    fn bus_resume_s(&self) -> f64;

    /// Trip an interlock: a fault record and the safe state, once per
    /// cause until the operator starts the station again.
    fn trip(&mut self, now: Duration, interlock: Interlock, message: String) {
        let running = self.running();
        if !self.link_mut().latch.admit(&interlock, running) {
            return;
        }
        self.before_fault();
        let phase = self.phase_name();
        self.link_mut().fault(now, phase, interlock, message);
        self.to_safe(now);
    }

    /// NMT start to every node, then every command.
    fn start_nodes(&mut self, now: Duration) {
        self.link_mut().start_nodes();
        self.command_all(now);
    }

    /// The bus went away: trip to the safe state, and judge no silence or
    /// actuator until it is back. The safe commands are queued as always;
    /// the shell cannot deliver them, so the rig's nodes fall back on their
    /// own (they do when the station's command refresh stops).
    fn bus_lost(&mut self, now: Duration, state: &'static str) {
        let running = self.running();
        if let Some((interlock, message)) = self.link_mut().bus.lose(state, running) {
            self.trip(now, interlock, message);
        }
    }

    /// The bus is back: restart every node, send every command again, count
    /// liveness and travel allowances from `now`. If the station was cycling
    /// and the bus loss is its only latched cause, it starts again after
    /// `bus_resume_s`; otherwise it stays as it is.
    fn bus_restored(&mut self, now: Duration) {
        let Some(resume) = self.link_mut().bus.restore() else {
            return;
        };
        self.link_mut().restart_watches(now);
        self.restart_allowance(now);
        self.start_nodes(now);
        if resume && self.phase_name() == PhaseName::Faulted && self.link().latch.bus_loss_only() {
            self.link_mut().latch.release();
            let at = now + crate::config::saturating_duration_s(self.bus_resume_s());
            self.unlatch(now, Some(at));
        }
    }

    /// Trip on every required instrument silent past its bound (none while
    /// the bus is lost: the cause is known).
    fn trip_silences(&mut self, now: Duration) {
        for (interlock, message) in self.link_mut().silences(now) {
            self.trip(now, interlock, message);
        }
    }

    /// Latched on transient faults only: re-arm once every required
    /// instrument has been heard for `rearm_after_s` (module `rearm`).
    fn poll_rearm(&mut self, now: Duration) {
        if self.phase_name() != PhaseName::Faulted || !self.link().latch.pending() {
            return;
        }
        let link = self.link_mut();
        let healthy = link.healthy();
        if let Some(resume) = link.latch.poll_rearm(now, healthy, &link.name) {
            self.unlatch(now, resume.then_some(now));
        }
    }
}

/// One count of a flow meter's reading on the wire (the `Flow` layout).
const FLOW_RESOLUTION_M3_S: f64 = protocol::signal::FLOW.signals[0].factor;
/// One count of a gauge's reading on the wire (the `Pressure` layout).
const PRESSURE_RESOLUTION_PA: f64 = protocol::signal::PRESSURE.signals[0].factor;

/// The rounding a mean's standard error keeps, flow (m³/s) and pressure
/// (Pa): the coarser of the transmitters' configured resolution and the
/// wire's count. Both station kinds use it.
pub(crate) fn rounding_steps(flow_resolution_m3_s: f64, pressure_resolution_pa: f64) -> (f64, f64) {
    (
        flow_resolution_m3_s.max(FLOW_RESOLUTION_M3_S),
        pressure_resolution_pa.max(PRESSURE_RESOLUTION_PA),
    )
}
