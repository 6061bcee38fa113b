//! Deterministic harness (after quinn's test `Pair`): the stations and the
//! simulated plant on an in-process bus, with simulated time that jumps to the
//! earliest deadline of either side. An hour of rig time runs in well under a
//! second, the same every run for the same scene and seed. The bus can be
//! recorded as a candump log.

use crate::concentric::ConcentricConfig;
use crate::config::{ConfigError, StationConfig};
use crate::helical::HelicalConfig;
use crate::multi::StationSet;
use crate::record::{ConcentricRecord, CycleRecord, FaultRecord, IntervalRecord, PhaseChange};
use crate::station::{OperatorCommand, Output};
use device_sim::fluid::{Fluid, Rheology};
use device_sim::{Plant, Scene};
use protocol::candump::LogRecord;
use protocol::{CanFrame, StationSlot};
use serde::Serialize;
use std::time::Duration;

/// The epoch the harness writes into candump logs (2025-12-12T00:00:00Z), so
/// recorded logs look like real ones.
pub const LOG_EPOCH: Duration = Duration::from_secs(1_765_497_600);

/// What the stations reported.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A cycle record.
    Record(Box<CycleRecord>),
    /// A helical interval record.
    Interval(Box<IntervalRecord>),
    /// A concentric interval record.
    Concentric(Box<ConcentricRecord>),
    /// A fault record.
    Fault(FaultRecord),
    /// A phase change.
    Phase(PhaseChange),
}

/// Stations plus plant, stepped together.
pub struct Harness {
    now: Duration,
    /// The stations under test.
    pub stations: StationSet,
    /// The simulated rig.
    pub plant: Plant,
    log: Option<Vec<LogRecord>>,
    events: Vec<Event>,
    sent: Vec<(Duration, CanFrame)>,
    frames_on_bus: u64,
    bus_down: bool,
    /// The scene's `bus_off` fault is in force.
    bus_off: bool,
    frames_lost_to_outage: u64,
}

impl Harness {
    /// A harness for `scene` with one rig per station config, at time zero.
    pub fn new(scene: &Scene, configs: Vec<StationConfig>) -> Result<Self, ConfigError> {
        let stations = StationSet::new(configs, Duration::ZERO)?;
        Self::with_stations(scene, stations)
    }

    /// A harness for `scene` around stations of either kind (built at time
    /// zero), all on one bus: the harness's one plant answers on one bus.
    pub fn with_stations(scene: &Scene, stations: StationSet) -> Result<Self, ConfigError> {
        if stations.bus_count() > 1 {
            return Err(ConfigError {
                field: "interface",
                reason: format!(
                    "the harness runs one bus; these stations span {}",
                    stations.bus_count()
                ),
            });
        }
        let slots: Vec<StationSlot> = stations.stations().iter().map(|s| s.slot()).collect();
        let plant = Plant::new(scene, &slots);
        // The stations' start-up frames stay queued until the first step, so a
        // recording started right after construction has them.
        Ok(Harness {
            now: Duration::ZERO,
            stations,
            plant,
            log: None,
            events: Vec::new(),
            sent: Vec::new(),
            frames_on_bus: 0,
            bus_down: false,
            bus_off: false,
            frames_lost_to_outage: 0,
        })
    }

    /// Build the yield-stress tables the helical stations wait for, here and
    /// now (synchronously: the harness has no loop to keep free), and hand
    /// them in. The tables are the process-wide ones of
    /// [`crate::duct_hb::table`], from the shipped surface (no solve). Without this call the stations fit Newtonian and
    /// power law only and flag `yield_stress_not_tested`, as a real station
    /// does while its table is still being built.
    pub fn build_hb_tables(&mut self) -> Result<(), crate::duct_hb::DuctHbError> {
        for alpha in self.stations.hb_tables_wanted() {
            let t = crate::duct_hb::table(alpha)?;
            self.stations.handle_hb_table(&t);
        }
        Ok(())
    }

    /// Record every frame on the bus from now on.
    pub fn record_bus(&mut self) {
        self.log.get_or_insert_with(Vec::new);
    }

    /// The recorded bus traffic (timestamps from [`LOG_EPOCH`]).
    pub fn take_log(&mut self) -> Vec<LogRecord> {
        self.log.take().unwrap_or_default()
    }

    /// Frames the stations sent, with their times.
    pub fn sent_frames(&self) -> &[(Duration, CanFrame)] {
        &self.sent
    }

    /// Simulated time.
    pub fn now(&self) -> Duration {
        self.now
    }

    /// An operator command now.
    pub fn command(&mut self, cmd: OperatorCommand) {
        self.stations.handle_command(self.now, cmd);
        self.pump();
    }

    /// Frames that crossed the bus so far, both directions.
    pub fn frames_on_bus(&self) -> u64 {
        self.frames_on_bus
    }

    /// Take the bus away (`down == true`, as `ip link set vcan0 down` does) or
    /// bring it back: while it is down no frame crosses in either direction,
    /// and the stations are told, as the SocketCAN transport tells them.
    pub fn set_bus_down(&mut self, down: bool) {
        if self.bus_down == down {
            return;
        }
        self.bus_down = down;
        if down {
            self.stations.handle_bus_lost(self.now, "down");
        } else {
            self.stations.handle_bus_restored(self.now);
        }
        self.pump();
    }

    /// Frames that could not cross while the bus was down.
    pub fn frames_lost_to_outage(&self) -> u64 {
        self.frames_lost_to_outage
    }

    fn log_frame(&mut self, frame: CanFrame) {
        self.frames_on_bus += 1;
        if let Some(log) = &mut self.log {
            log.push(LogRecord {
                timestamp: LOG_EPOCH + self.now,
                interface: "vcan0".into(),
                frame,
            });
        }
    }

    fn pump(&mut self) {
        while let Some(out) = self.stations.poll_output() {
            match out {
                Output::Transmit(_) if self.bus_down || self.bus_off => {
                    self.frames_lost_to_outage += 1
                }
                Output::Transmit(f) => {
                    self.log_frame(f);
                    self.sent.push((self.now, f));
                    self.plant.handle_frame(self.now, &f);
                }
                Output::Record(r) => self.events.push(Event::Record(r)),
                Output::Interval(r) => self.events.push(Event::Interval(r)),
                // No loop to keep free here: the analysis runs at once.
                Output::Analyse(job) => {
                    self.events.push(Event::Concentric(Box::new(job.analyse())))
                }
                Output::Fault(f) => self.events.push(Event::Fault(f)),
                Output::Phase(p) => self.events.push(Event::Phase(p)),
            }
        }
    }

    /// Advance to the next event of either side and handle it.
    pub fn step(&mut self) {
        self.pump();
        let t_plant = self.plant.poll_timeout();
        let t_station = self.stations.poll_timeout().filter(|&d| d > self.now);
        let t = t_station.map_or(t_plant, |s| s.min(t_plant)).max(self.now);
        self.now = t;
        // A scene's bus-off: the controller reports it and nothing crosses.
        let off = self.plant.bus_off(t);
        if off != self.bus_off {
            self.bus_off = off;
            if off {
                self.stations.handle_bus_lost(t, "bus_off");
            } else {
                self.stations.handle_bus_restored(t);
            }
            self.pump();
        }
        self.plant.handle_timeout(t);
        while let Some(f) = self.plant.poll_transmit() {
            if self.bus_down || self.bus_off {
                self.frames_lost_to_outage += 1;
                continue;
            }
            self.log_frame(f);
            self.stations.handle_frame(t, &f);
            self.pump();
        }
        self.stations.handle_timeout(t);
        self.pump();
        // A core's contract: after handle_timeout(t) its next deadline is
        // later than t. One left behind makes a real loop spin on it.
        if let Some(d) = self.stations.poll_timeout() {
            assert!(
                d > t,
                "a station left a deadline ({d:?}) at or before the time it was handled ({t:?})"
            );
        }
    }

    /// Run until simulated time `until`.
    pub fn run_until(&mut self, until: Duration) {
        while self.now < until {
            self.step();
        }
    }

    /// Run until `pred` holds for a new event or `limit` of simulated time
    /// passes. Returns whether the predicate held.
    pub fn run_until_event(
        &mut self,
        limit: Duration,
        mut pred: impl FnMut(&Event) -> bool,
    ) -> bool {
        let end = self.now + limit;
        let mut seen = self.events.len();
        while self.now < end {
            self.step();
            while seen < self.events.len() {
                if pred(&self.events[seen]) {
                    return true;
                }
                seen += 1;
            }
        }
        false
    }

    /// Take everything reported so far, and forget the frames sent: a long
    /// run that drains its events holds no history (the load test measures
    /// the memory of the stations and the plant alone this way).
    pub fn drain_events(&mut self) -> Vec<Event> {
        self.sent = Vec::new();
        std::mem::take(&mut self.events)
    }

    /// Everything reported so far.
    pub fn events(&self) -> &[Event] {
        &self.events
    }

    /// Cycle records so far.
    pub fn records(&self) -> Vec<&CycleRecord> {
        self.events
            .iter()
            .filter_map(|e| {
                if let Event::Record(r) = e {
                    Some(&**r)
                } else {
                    None
                }
            })
            .collect()
    }

    /// Helical interval records so far.
    pub fn intervals(&self) -> Vec<&IntervalRecord> {
        self.events
            .iter()
            .filter_map(|e| {
                if let Event::Interval(r) = e {
                    Some(&**r)
                } else {
                    None
                }
            })
            .collect()
    }

    /// Concentric interval records so far.
    pub fn concentric_intervals(&self) -> Vec<&ConcentricRecord> {
        self.events
            .iter()
            .filter_map(|e| {
                if let Event::Concentric(r) = e {
                    Some(&**r)
                } else {
                    None
                }
            })
            .collect()
    }

    /// Fault records so far.
    pub fn faults(&self) -> Vec<&FaultRecord> {
        self.events
            .iter()
            .filter_map(|e| {
                if let Event::Fault(f) = e {
                    Some(f)
                } else {
                    None
                }
            })
            .collect()
    }
}

// What an operator would configure for a scene's rig, and the fluid's true
// values under the records' field names: shared by the demo, the benches
// and the tests.

/// The station configuration for the rig of `scene`, in slot `slot`.
pub fn station_config_for(scene: &Scene, slot: u8) -> StationConfig {
    let d = StationConfig::default();
    let r = &scene.rig;
    let hint = &scene.station;
    StationConfig {
        name: format!("marsh-{}", slot + 1),
        slot,
        // What the operator believes of the tube, else the rig's truth.
        tube_diameter_m: hint.tube_diameter_m.unwrap_or(r.tube_diameter_m),
        tube_length_m: hint.tube_length_m.unwrap_or(r.tube_length_m),
        k_entrance: hint.k_entrance.unwrap_or(d.k_entrance),
        k_entrance_std: hint.k_entrance_std.unwrap_or(d.k_entrance_std),
        tank_area_m2: r.tank_area_m2,
        fill_steps_pa: if scene.station.fill_steps_pa.is_empty() {
            d.fill_steps_pa.clone()
        } else {
            scene.station.fill_steps_pa.clone()
        },
        fill_finish_pa: scene.station.fill_finish_pa,
        // High-high sits between level sensor 17 and the tank top.
        level_high_high_m: r.high_level_m + 0.25 * (r.tank_height_m - r.high_level_m),
        // Low-low halfway down to the bottom from level sensor 18.
        level_low_low_m: 0.5 * r.low_level_m,
        ..d
    }
}

/// The fluid's true values, under the record's field names.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Truth {
    /// True apparent viscosity at the reference shear rate.
    pub viscosity_pa_s: f64,
    /// True density.
    pub density_kg_m3: f64,
    /// True `n` (1 for Newtonian).
    pub flow_behaviour_n: f64,
    /// True `K` (the viscosity for Newtonian).
    pub consistency_k_pa_sn: f64,
    /// True yield stress (Herschel–Bulkley), else 0.
    pub yield_stress_pa: f64,
}

/// Truth of `fluid` at `shear_rate_1_s`.
pub fn truth(fluid: &Fluid, shear_rate_1_s: f64) -> Truth {
    let (n, k, ty) = match fluid.rheology {
        Rheology::Newtonian { viscosity_pa_s } => (1.0, viscosity_pa_s, 0.0),
        Rheology::PowerLaw {
            consistency_k_pa_sn,
            flow_behaviour_n,
        } => (flow_behaviour_n, consistency_k_pa_sn, 0.0),
        Rheology::HerschelBulkley {
            yield_stress_pa,
            consistency_k_pa_sn,
            flow_behaviour_n,
        } => (flow_behaviour_n, consistency_k_pa_sn, yield_stress_pa),
    };
    Truth {
        viscosity_pa_s: fluid.apparent_viscosity_pa_s(shear_rate_1_s),
        density_kg_m3: fluid.density_kg_m3,
        flow_behaviour_n: n,
        consistency_k_pa_sn: k,
        yield_stress_pa: ty,
    }
}

/// The station configuration for the helical rig of `scene`, in slot `slot`.
pub fn helical_config_for(scene: &Scene, slot: u8) -> HelicalConfig {
    let d = HelicalConfig::default();
    let Some(hx) = &scene.helical else { return d };
    HelicalConfig {
        name: format!("helical-{}", slot + 1),
        slot,
        height_m: hx.height_m,
        width_m: hx.width_m,
        length_m: hx.length_m,
        second_length_m: hx.second_length_m,
        sweep_openings_pct: if scene.station.sweep_openings_pct.is_empty() {
            d.sweep_openings_pct.clone()
        } else {
            scene.station.sweep_openings_pct.clone()
        },
        density_kg_m3: scene.fluid.density_kg_m3,
        ..d
    }
}

/// The station configuration for the concentric rig of `scene`, in slot
/// `slot`: its geometry as built, the scene's sweeps when it names them.
pub fn concentric_config_for(scene: &Scene, slot: u8) -> ConcentricConfig {
    let d = ConcentricConfig::default();
    let Some(cx) = &scene.concentric else {
        return d;
    };
    let or = |v: &Vec<f64>, dflt: &Vec<f64>| {
        if v.is_empty() {
            dflt.clone()
        } else {
            v.clone()
        }
    };
    ConcentricConfig {
        name: format!("concentric-{}", slot + 1),
        slot,
        inner_radius_m: cx.inner_radius_m,
        outer_radius_m: cx.outer_radius_m,
        torque_length_m: cx.torque_length_m,
        tap_length_m: cx.tap_length_m,
        speeds_rad_s: or(&scene.station.speeds_rad_s, &d.speeds_rad_s),
        flow_openings_pct: or(&scene.station.flow_openings_pct, &d.flow_openings_pct),
        density_kg_m3: scene.fluid.density_kg_m3,
        ..d
    }
}

/// The helical fluid's true values, under the interval record's field names.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HelicalTruth {
    /// True `n`.
    pub flow_behaviour_n: f64,
    /// True `M`.
    pub consistency_m_pa_sn: f64,
    /// True yield stress (Bingham, Herschel–Bulkley), else 0.
    pub yield_stress_pa: f64,
    /// True apparent viscosity at the reference shear rate.
    pub apparent_viscosity_pa_s: f64,
}

/// Truth of a fluid for the helical station.
pub fn helical_truth(fluid: &Fluid, shear_rate_1_s: f64) -> HelicalTruth {
    let t = truth(fluid, shear_rate_1_s);
    HelicalTruth {
        flow_behaviour_n: t.flow_behaviour_n,
        consistency_m_pa_sn: t.consistency_k_pa_sn,
        yield_stress_pa: t.yield_stress_pa,
        apparent_viscosity_pa_s: t.viscosity_pa_s,
    }
}
