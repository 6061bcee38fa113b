//! Several stations in one process, on one bus: frames are decoded once and
//! routed by slot; outputs and deadlines are merged. Sans-I/O like [`Station`].
//! Every station is driven through [`StationCore`], whatever its kind; only
//! what one kind alone has (a calibration, a yield-stress table) looks at
//! the kind.

use crate::config::{ConfigError, StationConfig};
use crate::helical::HelicalStation;
use crate::record::PhaseName;
use crate::shared::StationCore;
use crate::station::{OperatorCommand, Output, Station};
use protocol::{CanFrame, Message, StationSlot};
use std::time::Duration;

/// A station of either kind.
#[derive(Debug, Clone)]
pub enum AnyStation {
    /// Marsh-funnel station (Fig. 2.1).
    Marsh(Box<Station>),
    /// Helical-channel station (Fig. 2.9).
    Helical(Box<HelicalStation>),
}

impl AnyStation {
    /// The station as the dispatcher drives it, whatever its kind.
    pub fn core(&self) -> &dyn StationCore {
        match self {
            AnyStation::Marsh(s) => s.as_ref(),
            AnyStation::Helical(s) => s.as_ref(),
        }
    }

    /// The station as the dispatcher drives it, whatever its kind.
    pub fn core_mut(&mut self) -> &mut dyn StationCore {
        match self {
            AnyStation::Marsh(s) => s.as_mut(),
            AnyStation::Helical(s) => s.as_mut(),
        }
    }

    /// Its slot.
    pub fn slot(&self) -> StationSlot {
        self.core().slot()
    }

    /// Its name.
    pub fn name(&self) -> &str {
        self.core().name()
    }

    /// Its phase.
    pub fn phase(&self) -> PhaseName {
        self.core().phase()
    }
}

/// The stations of one bus.
#[derive(Debug, Clone)]
pub struct StationSet {
    stations: Vec<AnyStation>,
    next_output: usize,
    decode_errors: u64,
}

impl StationSet {
    /// Stations for `configs` (each its own slot) at `now`.
    pub fn new(configs: Vec<StationConfig>, now: Duration) -> Result<Self, ConfigError> {
        let stations = configs
            .into_iter()
            .map(|cfg| Station::new(cfg, now).map(|s| AnyStation::Marsh(Box::new(s))))
            .collect::<Result<Vec<_>, _>>()?;
        Self::from_stations(stations)
    }

    /// A set of already built stations of either kind; each needs its own slot.
    pub fn from_stations(stations: Vec<AnyStation>) -> Result<Self, ConfigError> {
        let mut seen = Vec::new();
        for s in &stations {
            if seen.contains(&s.slot()) {
                return Err(ConfigError {
                    field: "slot",
                    reason: format!("slot {} used by two stations", s.slot()),
                });
            }
            seen.push(s.slot());
        }
        Ok(StationSet {
            stations,
            next_output: 0,
            decode_errors: 0,
        })
    }

    /// Give station `k` of `configs` a start delay of `k · stagger_s`, so their
    /// cycles interleave and results come `stagger_s` apart.
    pub fn stagger(configs: &mut [StationConfig], stagger_s: f64) {
        for (k, c) in configs.iter_mut().enumerate() {
            c.start_delay_s = k as f64 * stagger_s;
        }
    }

    /// Keep `configs` in one rhythm: each cycles every `period_s`
    /// (`cycle_period_s`), station `k` of `N` starting `k · period_s / N`
    /// after the operator's start, so their records come `period_s / N`
    /// apart and stay so (a station that overruns its slot takes its next
    /// one rather than drifting into another's).
    ///
    /// Their long gels are spread the same way (`gel.long_first_s`: station
    /// `k`'s first comes `long_period_s · (1 + k/N)` after its first fill),
    /// so the rig is never without records for every station's ten-minute
    /// rest at once.
    pub fn keep_rhythm(configs: &mut [StationConfig], period_s: f64) {
        let n = configs.len().max(1) as f64;
        for (k, c) in configs.iter_mut().enumerate() {
            let share = k as f64 / n;
            c.cycle_period_s = period_s;
            c.start_delay_s = share * period_s;
            c.gel.long_first_s = Some(c.gel.long_period_s * (1.0 + share));
        }
    }

    /// The stations.
    pub fn stations(&self) -> &[AnyStation] {
        &self.stations
    }

    /// The stations, to configure before the loop (calibration files).
    pub fn stations_mut(&mut self) -> &mut [AnyStation] {
        &mut self.stations
    }

    /// Start a calibration on the Marsh station `name` (its next cycles);
    /// `Err` saying why not (no such station, a helical one, bad request).
    pub fn start_calibration(
        &mut self,
        name: &str,
        req: &crate::calibration::CalibrateRequest,
    ) -> Result<(), String> {
        match self.stations.iter_mut().find(|s| s.name() == name) {
            Some(AnyStation::Marsh(s)) => {
                let (cfg, fluid, cycles) =
                    crate::calibration::configure(s.config().clone(), req.fluid, req.cycles, None)
                        .map_err(|e| e.to_string())?;
                let run =
                    crate::calibration::CalibrationRun::new(&cfg, fluid, cycles, req.at.clone());
                s.start_calibration(run);
                Ok(())
            }
            Some(AnyStation::Helical(_)) => Err(format!(
                "station {name:?} is a helical-channel station: calibration is for the Marsh tube"
            )),
            None => Err(format!("no station {name:?}")),
        }
    }

    /// Frames that did not decode (foreign traffic, corruption).
    pub fn decode_errors(&self) -> u64 {
        self.decode_errors
    }

    /// A frame from the bus. Returns the message it decoded to (the shell's
    /// live readings use it: each frame is decoded once), `None` for a frame
    /// that did not decode.
    pub fn handle_frame(&mut self, now: Duration, frame: &CanFrame) -> Option<Message> {
        match Message::try_from(frame) {
            Ok(msg) => {
                if let Some(node) = msg.node() {
                    if let Some(s) = self.stations.iter_mut().find(|s| s.slot() == node.slot) {
                        s.core_mut().handle_message(now, &msg);
                    }
                }
                Some(msg)
            }
            Err(e) => {
                self.decode_errors += 1;
                tracing::debug!(%frame, error = %e, "frame ignored");
                None
            }
        }
    }

    /// An operator command to every station.
    pub fn handle_command(&mut self, now: Duration, cmd: OperatorCommand) {
        for s in &mut self.stations {
            s.core_mut().handle_command(now, cmd);
        }
    }

    /// An operator command to the station called `name`; false if there is
    /// none.
    pub fn handle_command_for(&mut self, now: Duration, name: &str, cmd: OperatorCommand) -> bool {
        match self.stations.iter_mut().find(|s| s.name() == name) {
            Some(s) => {
                s.core_mut().handle_command(now, cmd);
                true
            }
            None => false,
        }
    }

    /// The bus went away (`down`, `bus_off`): every station to its safe state.
    pub fn handle_bus_lost(&mut self, now: Duration, state: &'static str) {
        for s in &mut self.stations {
            s.core_mut().handle_bus_lost(now, state);
        }
    }

    /// The bus is back.
    pub fn handle_bus_restored(&mut self, now: Duration) {
        for s in &mut self.stations {
            s.core_mut().handle_bus_restored(now);
        }
    }

    /// The shell could not listen for `gap` up to `now` (its loop stalled):
    /// every station counts silence on the time it listened.
    pub fn handle_stall(&mut self, now: Duration, gap: Duration) {
        for s in &mut self.stations {
            s.core_mut().handle_stall(now, gap);
        }
    }

    /// Timers of every station.
    pub fn handle_timeout(&mut self, now: Duration) {
        for s in &mut self.stations {
            s.core_mut().handle_timeout(now);
        }
    }

    /// Aspect ratios of the helical stations still without a yield-stress
    /// table, each once: what a shell builds off the loop and hands in with
    /// [`StationSet::handle_hb_table`].
    pub fn hb_tables_wanted(&self) -> Vec<f64> {
        let mut out: Vec<f64> = Vec::new();
        for s in &self.stations {
            if let AnyStation::Helical(h) = s {
                if let Some(a) = h.hb_table_wanted() {
                    if !out.contains(&a) {
                        out.push(a);
                    }
                }
            }
        }
        out
    }

    /// A yield-stress table, built off the loop, for every helical station
    /// of its aspect ratio that has none yet.
    pub fn handle_hb_table(&mut self, table: &std::sync::Arc<crate::duct_hb::HbFluxTable>) {
        for s in &mut self.stations {
            if let AnyStation::Helical(h) = s {
                if h.hb_table_wanted() == Some(table.alpha()) {
                    h.handle_hb_table(table.clone());
                }
            }
        }
    }

    /// Earliest deadline of any station.
    pub fn poll_timeout(&self) -> Option<Duration> {
        self.stations
            .iter()
            .filter_map(|s| s.core().poll_timeout())
            .min()
    }

    /// Next output of any station, taking the stations in turn.
    pub fn poll_output(&mut self) -> Option<Output> {
        let n = self.stations.len();
        for _ in 0..n {
            let i = self.next_output % n;
            self.next_output = self.next_output.wrapping_add(1);
            if let Some(o) = self.stations[i].core_mut().poll_output() {
                return Some(o);
            }
        }
        None
    }
}
