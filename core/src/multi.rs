//! Several stations in one process, on one bus or several: frames are
//! decoded once and routed by (bus, slot); outputs and deadlines are merged,
//! each frame to send tagged with its bus. Sans-I/O like [`Station`]: a bus
//! is a [`BusId`], an index the shell maps to its interfaces; this module
//! opens none and knows no interface's name.
//! Every station is driven through [`StationCore`], whatever its kind; only
//! what one kind alone has (a calibration, a yield-stress table) looks at
//! the kind.

use crate::concentric::ConcentricStation;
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
    /// Concentric-cylinder station (Fig. 2.2/2.3).
    Concentric(Box<ConcentricStation>),
}

impl AnyStation {
    /// The station as the dispatcher drives it, whatever its kind.
    pub fn core(&self) -> &dyn StationCore {
        match self {
            AnyStation::Marsh(s) => s.as_ref(),
            AnyStation::Helical(s) => s.as_ref(),
            AnyStation::Concentric(s) => s.as_ref(),
        }
    }

    /// The station as the dispatcher drives it, whatever its kind.
    pub fn core_mut(&mut self) -> &mut dyn StationCore {
        match self {
            AnyStation::Marsh(s) => s.as_mut(),
            AnyStation::Helical(s) => s.as_mut(),
            AnyStation::Concentric(s) => s.as_mut(),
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

/// Which of the shell's CAN buses a station is on: an index into its list
/// of interfaces (`RunConfig::interfaces`). A node id means one instrument
/// only together with its bus: slot 0 on `can0` and slot 0 on `can1` are two
/// stations.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub struct BusId(usize);

impl BusId {
    /// The first (or only) bus.
    pub const FIRST: BusId = BusId(0);

    /// Bus `k` of the shell's list.
    pub fn new(k: usize) -> Self {
        BusId(k)
    }

    /// Its index in the shell's list.
    pub fn index(self) -> usize {
        self.0
    }
}

/// The stations of one bus or several.
///
/// Contract (sans-I/O): frames come in through [`StationSet::handle_frame_on`]
/// with the bus they were read from, and go out through
/// [`StationSet::poll_routed`] with the bus to send them on; a set built by
/// [`StationSet::from_stations`] has every station on [`BusId::FIRST`], where
/// [`StationSet::handle_frame`] and [`StationSet::poll_output`] serve it.
#[derive(Debug, Clone)]
pub struct StationSet {
    stations: Vec<AnyStation>,
    /// `buses[i]`: the bus of `stations[i]`.
    buses: Vec<BusId>,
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

    /// A set of already built stations of either kind, all on one bus
    /// ([`BusId::FIRST`]); each needs its own slot.
    pub fn from_stations(stations: Vec<AnyStation>) -> Result<Self, ConfigError> {
        Self::on_buses(stations.into_iter().map(|s| (BusId::FIRST, s)).collect())
    }

    /// Stations of either kind, each on its bus; each needs a slot of its
    /// own on its bus.
    pub fn on_buses(stations: Vec<(BusId, AnyStation)>) -> Result<Self, ConfigError> {
        let mut seen: Vec<(BusId, StationSlot)> = Vec::new();
        for (bus, s) in &stations {
            if seen.contains(&(*bus, s.slot())) {
                return Err(ConfigError {
                    field: "slot",
                    reason: format!(
                        "slot {} on bus {} used by two stations",
                        s.slot(),
                        bus.index()
                    ),
                });
            }
            seen.push((*bus, s.slot()));
        }
        let (buses, stations) = stations.into_iter().unzip();
        Ok(StationSet {
            stations,
            buses,
            next_output: 0,
            decode_errors: 0,
        })
    }

    /// The bus of each station, in the order of [`StationSet::stations`].
    pub fn buses(&self) -> &[BusId] {
        &self.buses
    }

    /// How many buses the stations span (the highest [`BusId`] + 1; 1 for
    /// an empty set).
    pub fn bus_count(&self) -> usize {
        self.buses.iter().map(|b| b.index() + 1).max().unwrap_or(1)
    }

    /// The stations on `bus`.
    pub fn stations_on(&self, bus: BusId) -> impl Iterator<Item = &AnyStation> {
        self.stations
            .iter()
            .zip(&self.buses)
            .filter(move |(_, b)| **b == bus)
            .map(|(s, _)| s)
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
            Some(AnyStation::Concentric(_)) => Err(format!(
                "station {name:?} is a concentric-cylinder station: calibration is for the Marsh tube"
            )),
            None => Err(format!("no station {name:?}")),
        }
    }

    /// Frames that did not decode (foreign traffic, corruption).
    pub fn decode_errors(&self) -> u64 {
        self.decode_errors
    }

    /// A frame from the first bus: [`StationSet::handle_frame_on`] with
    /// [`BusId::FIRST`].
    pub fn handle_frame(&mut self, now: Duration, frame: &CanFrame) -> Option<Message> {
        self.handle_frame_on(now, BusId::FIRST, frame)
            .map(|(_, msg)| msg)
    }

    /// A frame read from `bus`. Returns the message it decoded to and the
    /// index (in [`StationSet::stations`]) of the station it went to, if
    /// any (the shell's live readings use it: each frame is decoded once);
    /// `None` for a frame that did not decode.
    pub fn handle_frame_on(
        &mut self,
        now: Duration,
        bus: BusId,
        frame: &CanFrame,
    ) -> Option<(Option<usize>, Message)> {
        match Message::try_from(frame) {
            Ok(msg) => {
                let to = msg.node().and_then(|node| {
                    self.buses
                        .iter()
                        .zip(&self.stations)
                        .position(|(b, s)| *b == bus && s.slot() == node.slot)
                });
                if let Some(i) = to {
                    self.stations[i].core_mut().handle_message(now, &msg);
                }
                Some((to, msg))
            }
            Err(e) => {
                self.decode_errors += 1;
                tracing::debug!(%frame, bus = bus.index(), error = %e, "frame ignored");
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

    /// `bus` went away: its stations to their safe state; the others, on
    /// buses of their own, go on.
    pub fn handle_bus_lost_on(&mut self, now: Duration, bus: BusId, state: &'static str) {
        for (s, b) in self.stations.iter_mut().zip(&self.buses) {
            if *b == bus {
                s.core_mut().handle_bus_lost(now, state);
            }
        }
    }

    /// The bus is back.
    pub fn handle_bus_restored(&mut self, now: Duration) {
        for s in &mut self.stations {
            s.core_mut().handle_bus_restored(now);
        }
    }

    /// `bus` is back: its stations may start again.
    pub fn handle_bus_restored_on(&mut self, now: Duration, bus: BusId) {
        for (s, b) in self.stations.iter_mut().zip(&self.buses) {
            if *b == bus {
                s.core_mut().handle_bus_restored(now);
            }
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

    /// Next output of any station, taking the stations in turn, for a set
    /// on one bus (a frame's bus is dropped: [`StationSet::poll_routed`]
    /// keeps it).
    pub fn poll_output(&mut self) -> Option<Output> {
        self.poll_routed().map(|(_, o)| o)
    }

    /// Next output of any station, taking the stations in turn, with the
    /// bus of the station it came from: a [`Output::Transmit`] goes on that
    /// bus.
    pub fn poll_routed(&mut self) -> Option<(BusId, Output)> {
        let n = self.stations.len();
        for _ in 0..n {
            let i = self.next_output % n;
            self.next_output = self.next_output.wrapping_add(1);
            if let Some(o) = self.stations[i].core_mut().poll_output() {
                return Some((self.buses[i], o));
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::{Component, NmtState, Node};

    /// Two Marsh stations, both in slot 0: one on bus 0, one on bus 1.
    fn two_buses() -> StationSet {
        let on = |bus: usize, name: &str| {
            let cfg = StationConfig {
                name: name.into(),
                ..StationConfig::default()
            };
            let s = Station::new(cfg, Duration::ZERO).expect("the default config is valid");
            (BusId::new(bus), AnyStation::Marsh(Box::new(s)))
        };
        StationSet::on_buses(vec![on(0, "a"), on(1, "b")]).expect("a slot each per bus")
    }

    #[test]
    fn one_slot_twice_on_one_bus_is_refused_and_on_two_buses_is_not() {
        let s = |name: &str| {
            let cfg = StationConfig {
                name: name.into(),
                ..StationConfig::default()
            };
            AnyStation::Marsh(Box::new(Station::new(cfg, Duration::ZERO).unwrap()))
        };
        let e = StationSet::on_buses(vec![(BusId::new(1), s("a")), (BusId::new(1), s("b"))])
            .unwrap_err();
        assert!(e.reason.contains("slot 0 on bus 1"), "{e}");
        let set = two_buses();
        assert_eq!(set.bus_count(), 2);
        assert_eq!(
            set.stations_on(BusId::new(1))
                .map(|s| s.name())
                .collect::<Vec<_>>(),
            ["b"]
        );
    }

    #[test]
    fn a_frame_goes_to_the_station_of_its_bus_and_outputs_carry_theirs() {
        let mut set = two_buses();
        set.handle_command(Duration::ZERO, OperatorCommand::Start);
        let mut on = [0usize; 2];
        while let Some((bus, o)) = set.poll_routed() {
            if matches!(o, Output::Transmit(_)) {
                on[bus.index()] += 1;
            }
        }
        assert!(
            on[0] > 0 && on[0] == on[1],
            "each station commands its own bus: {on:?}"
        );
        let heartbeat = Message::Heartbeat {
            node: Node::new(StationSlot::new(0).unwrap(), Component::Gauge8),
            state: NmtState::Operational,
        }
        .encode()
        .unwrap();
        let t = Duration::from_millis(10);
        assert_eq!(
            set.handle_frame_on(t, BusId::new(1), &heartbeat)
                .map(|r| r.0),
            Some(Some(1))
        );
        assert_eq!(
            set.handle_frame_on(t, BusId::new(0), &heartbeat)
                .map(|r| r.0),
            Some(Some(0))
        );
        // A bus no station is on: decoded, for no station.
        assert_eq!(
            set.handle_frame_on(t, BusId::new(5), &heartbeat)
                .map(|r| r.0),
            Some(None)
        );
    }

    #[test]
    fn a_lost_bus_stops_its_own_stations_only() {
        let mut set = two_buses();
        set.handle_command(Duration::ZERO, OperatorCommand::Start);
        while set.poll_routed().is_some() {}
        set.handle_bus_lost_on(Duration::from_secs(1), BusId::new(1), "down");
        let mut faults = Vec::new();
        while let Some((bus, o)) = set.poll_routed() {
            if let Output::Fault(f) = o {
                faults.push((bus.index(), f.station.clone()));
            }
        }
        assert_eq!(faults, [(1, "b".to_string())]);
        assert_ne!(set.stations()[0].phase(), PhaseName::Faulted);
        assert_eq!(set.stations()[1].phase(), PhaseName::Faulted);
    }
}
