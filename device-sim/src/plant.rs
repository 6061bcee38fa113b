//! The simulated rig of Fig. 2.1, sans-I/O: frames in through
//! [`Plant::handle_frame`], time in through [`Plant::handle_timeout`], frames
//! out through [`Plant::poll_transmit`], next event from [`Plant::poll_timeout`].
//! It never reads a clock; the same scene, seed and inputs give the same frames.
//!
//! Physics steps at a fixed 20 ms; every instrument publishes on a multiple of
//! that grid, so an event never falls between steps. Per station (slot):
//!
//! - line pressure at the tee (gauge 5), with optional pump pulsation;
//! - control valve 7 as a pressure regulator with a first-order lag, feeding
//!   gauge 8 while valve 6 is open (otherwise gauge 8 relaxes to the tank);
//! - tube flow from `p8 − p11` by the fluid's law (see [`crate::fluid`]),
//!   through valves 6 and 10, read by flow meter 9;
//! - a thixotropic mud's structure `λ` in the tube: it builds while the tube
//!   is at rest and breaks down with the wall shear rate while it flows, and
//!   sets the yield stress the tube flow sees ([`crate::fluid::Thixotropy`]);
//! - the tank: liquid volume, optional bubbles, level (14, 17, 18) and mass (19);
//! - headspace gas as an isothermal amount `p·V`: compressor 12 through valve 13
//!   adds, deflation valve 16 vents, the return through valve 21 flows by
//!   `(p20 + ρ g h − p_line)/R` — backwards when the tank is below the line;
//! - the flowline temperature of the scene's `[temperature]` program, read by
//!   temperature transmitter 26 (helical: HTT10), and the fluid at that
//!   temperature ([`crate::thermal`]) in the tube, the helical channels and
//!   what enters the tank (the tank keeps the density of what it took in).

use crate::concentric_rig::ConcentricRig;
use crate::fault::{Fault, FaultInjector, FaultKind};
use crate::fluid::{Fluid, G_M_S2};
use crate::helical::HelicalRig;
use crate::rng::Rng;
use crate::scene::{GasCarryOver, InstrumentParams, LineSpec, RigSpec, Scene};
use crate::thermal::{self, TemperatureLaw, TemperatureProgram};
use protocol::signal::{self, Layout};
use protocol::{
    CanFrame, CanId, Command, Component, ComponentKind, Message, NmtCommand, NmtState, Node,
    Reading, StationSlot, ValveCommand, ValvePosition,
};
use std::collections::VecDeque;
use std::time::Duration;

/// Physics step.
pub const STEP: Duration = Duration::from_millis(20);
/// How long `frame_reorder` holds a frame back: longer than the 100 ms
/// publish period, so the node's next frame overtakes it.
const REORDER_HOLD: Duration = Duration::from_millis(160);
/// How fast a gas slug's bubbles leave the tank in a scene without `[gas]`.
const GAS_SLUG_ESCAPE_S: f64 = 15.0;
const STEP_S: f64 = 0.02;

/// What a test or the demo may look at: the rig's true state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigSnapshot {
    /// True positions of valves 6, 10, 13, 16, 21 (0 closed … 1 open).
    pub valve_opening: [(Component, f64); 5],
    /// Compressor 12 running.
    pub compressor_running: bool,
    /// Tank gauge pressure.
    pub tank_pressure_pa: f64,
    /// Liquid level (with bubbles).
    pub level_m: f64,
    /// Liquid volume (without bubbles).
    pub liquid_m3: f64,
    /// Fill flow through the tube.
    pub fill_flow_m3_s: f64,
    /// Return flow out of the tank (negative: into the tank).
    pub return_flow_m3_s: f64,
    /// Main-line gauge pressure.
    pub line_pressure_pa: f64,
    /// Gauge 8 true pressure.
    pub p8_pa: f64,
    /// The actuator nodes' command watchdog has tripped (no command for
    /// `command_watchdog_s`): the rig sits in its de-energised safe state.
    pub fail_safe: bool,
    /// True flowline temperature.
    pub temperature_c: f64,
    /// Density of the tank's contents (what came in, at its temperature).
    pub tank_density_kg_m3: f64,
}

#[derive(Debug, Clone)]
struct Valve {
    component: Component,
    open_target: bool,
    opening: f64,
    travel_s: f64,
}

#[derive(Debug, Clone)]
struct Instrument {
    node: Node,
    params: InstrumentParams,
    gain: f64,
    alpha: f64,
    lagged: Option<f64>,
    stuck: Option<f64>,
    next_publish: Duration,
    next_heartbeat: Duration,
    seq: u8,
    state: NmtState,
    rng: Rng,
}

#[derive(Debug, Clone)]
struct Rig {
    slot: StationSlot,
    spec: RigSpec,
    fluid: Fluid,
    gas: Option<GasCarryOver>,
    valves: [Valve; 5],
    cv7_setpoint_pa: f64,
    cv4_setpoint_pa: f64,
    compressor_on: bool,
    p8_pa: f64,
    liquid_m3: f64,
    bubbles_m3: f64,
    gas_pa_m3: f64,
    fill_flow_m3_s: f64,
    return_flow_m3_s: f64,
    instruments: Vec<Instrument>,
    /// A helical-channel rig in this slot instead of the Marsh physics.
    helical: Option<Box<HelicalRig>>,
    /// A concentric-cylinder rig in this slot instead of the Marsh physics.
    concentric: Option<Box<ConcentricRig>>,
    /// Structure `λ` of the mud in the measuring tube (thixotropic fluids):
    /// builds while the tube is at rest, breaks down with the wall shear rate
    /// while it flows.
    tube_structure: f64,
    /// When the station last commanded this rig.
    last_command: Duration,
    /// The command watchdog has put the actuators in their safe state.
    fail_safe: bool,
    /// True flowline temperature now.
    temperature_c: f64,
    /// Density of the liquid in the tank: the mix of what came in.
    tank_density_kg_m3: f64,
}

/// The simulated plant: one rig per station slot on one main line and bus.
#[derive(Debug, Clone)]
pub struct Plant {
    now: Duration,
    next_step: Duration,
    line: LineSpec,
    line_pressure_pa: f64,
    separated_gas_m3_s: f64,
    rigs: Vec<Rig>,
    faults: FaultInjector,
    outbox: VecDeque<CanFrame>,
    /// Frames held back by `frame_reorder`, with when they go out.
    held: Vec<(Duration, CanFrame)>,
    /// Foreign and garbage traffic: its own random stream, so a scene's
    /// noise is the same with or without it; and the fractional frame owed.
    chatter_rng: Rng,
    chatter_owed: [f64; 2],
    /// Slots no station uses (their ids are foreign traffic).
    foreign_slots: Vec<StationSlot>,
    /// The flowline temperature program, the fluid's law and the fluid at
    /// the program's start (issue 15).
    temperature: TemperatureProgram,
    fluid_law: Option<TemperatureLaw>,
    start_fluid: Fluid,
}

const VALVE_ORDER: [Component; 5] = Component::VALVES;

impl Plant {
    /// A plant running `scene` for the stations in `slots`, at simulated time zero.
    pub fn new(scene: &Scene, slots: &[StationSlot]) -> Plant {
        let mut master = Rng::new(scene.seed);
        let faults = FaultInjector::new(scene.faults.clone(), master.fork(0xFA));
        let rigs = slots
            .iter()
            .map(|&slot| {
                let mut spec = scene.rig.clone();
                if scene.calibration.random && scene.calibration.inlet_loss_k_std > 0.0 {
                    let mut rng = master.fork(u64::from(slot.get()) << 8 | 0xE7);
                    // Either way: the literature's K(∞) itself spreads over
                    // 1.16–1.33, so the entrance total may sit below Chen's.
                    spec.inlet_loss_k = (spec.inlet_loss_k
                        + scene.calibration.inlet_loss_k_std * rng.normal())
                    .max(-0.5);
                }
                let components: &[Component] = if scene.helical.is_some() {
                    &Component::HELICAL
                } else if scene.concentric.is_some() {
                    &Component::CONCENTRIC
                } else {
                    &Component::MARSH
                };
                let instruments = components
                    .iter()
                    .map(|&c| {
                        let params = scene.instruments[&c];
                        let stream = u64::from(slot.get()) << 8 | u64::from(c.number());
                        let mut rng = if c.kind() == ComponentKind::TemperatureTransmitter {
                            // Its own stream, not drawn from the master:
                            // the transmitter (issue 15) leaves every other
                            // instrument's noise as it was.
                            Rng::new(scene.seed ^ 0x7E3A_26C0_0000_0000 ^ stream)
                        } else {
                            master.fork(stream)
                        };
                        let gain = 1.0
                            + if scene.calibration.random {
                                params.gain_error_std * rng.normal()
                            } else {
                                params.gain_error
                            };
                        let node = Node::new(slot, c);
                        // Spread the nodes over the period so they do not all talk at once.
                        let phase_ms = (u64::from(node.id()) * 20) % params.period_ms;
                        Instrument {
                            node,
                            params,
                            gain,
                            alpha: if params.lag_s > 0.0 {
                                1.0 - (-STEP_S / params.lag_s).exp()
                            } else {
                                1.0
                            },
                            lagged: None,
                            stuck: None,
                            next_publish: Duration::from_millis(phase_ms),
                            next_heartbeat: Duration::from_millis(phase_ms),
                            seq: 0,
                            state: NmtState::Operational,
                            rng,
                        }
                    })
                    .collect();
                let valves = VALVE_ORDER.map(|c| Valve {
                    component: c,
                    open_target: c == Component::DeflationValve16,
                    opening: if c == Component::DeflationValve16 {
                        1.0
                    } else {
                        0.0
                    },
                    travel_s: if c == Component::DeflationValve16 {
                        spec.deflation_valve_travel_s
                    } else {
                        spec.valve_travel_s
                    },
                });
                let liquid_m3 = spec.initial_level_m * spec.tank_area_m2;
                let gas_pa_m3 =
                    spec.atmospheric_pa * (spec.tank_area_m2 * spec.tank_height_m - liquid_m3);
                Rig {
                    slot,
                    fluid: scene.fluid,
                    gas: scene.gas,
                    valves,
                    cv7_setpoint_pa: 0.0,
                    cv4_setpoint_pa: 0.0,
                    compressor_on: false,
                    p8_pa: 0.0,
                    liquid_m3,
                    bubbles_m3: 0.0,
                    gas_pa_m3,
                    fill_flow_m3_s: 0.0,
                    return_flow_m3_s: 0.0,
                    instruments,
                    helical: scene
                        .helical
                        .clone()
                        .map(|hx| Box::new(HelicalRig::new(hx, &scene.fluid))),
                    concentric: scene
                        .concentric
                        .map(|cx| Box::new(ConcentricRig::new(cx, &scene.fluid))),
                    // The tube starts full of line mud, broken down by circulation.
                    tube_structure: scene
                        .fluid
                        .thixotropy
                        .map_or(0.0, |th| th.broken_down_structure()),
                    last_command: Duration::ZERO,
                    fail_safe: false,
                    temperature_c: scene.temperature_c(0.0),
                    tank_density_kg_m3: scene.fluid.density_kg_m3,
                    spec,
                }
            })
            .collect();
        Plant {
            now: Duration::ZERO,
            next_step: Duration::ZERO,
            line_pressure_pa: scene.line.pressure_pa,
            separated_gas_m3_s: scene.line.separated_gas_m3_s,
            line: scene.line.clone(),
            rigs,
            faults,
            outbox: VecDeque::new(),
            held: Vec::new(),
            // Not forked from the master stream: the scene's noise must not
            // depend on whether chatter is scheduled.
            chatter_rng: Rng::new(scene.seed ^ 0xC4A7_7E12_0000_0001),
            chatter_owed: [0.0; 2],
            foreign_slots: (0..4)
                .filter_map(StationSlot::new)
                .filter(|s| !slots.contains(s))
                .collect(),
            temperature: scene.temperature,
            fluid_law: scene.fluid_temperature,
            start_fluid: scene.fluid,
        }
    }

    /// Schedule a fault at run time.
    pub fn inject(&mut self, fault: Fault) {
        self.faults.inject(fault);
    }

    /// The fluid the rig of `slot` holds now, at the flowline temperature.
    pub fn fluid(&self, slot: StationSlot) -> Option<&Fluid> {
        self.rigs.iter().find(|r| r.slot == slot).map(|r| &r.fluid)
    }

    /// The fluid at flowline temperature `temperature_c`: the truth of a
    /// measurement that states its temperature (the scene's fluid moved by
    /// its law from the program's start; the same fluid without one).
    pub fn fluid_at_temperature(&self, temperature_c: f64) -> Fluid {
        match &self.fluid_law {
            None => self.start_fluid,
            Some(law) => law.scale(
                &self.start_fluid,
                self.temperature.temperature_c(0.0),
                temperature_c,
            ),
        }
    }

    /// Structure `λ` of the mud in the measuring tube of `slot` (0 broken
    /// down … 1 fully built); `None` unless the fluid is thixotropic.
    pub fn tube_structure(&self, slot: StationSlot) -> Option<f64> {
        let r = self.rigs.iter().find(|r| r.slot == slot)?;
        r.fluid.thixotropy.map(|_| r.tube_structure)
    }

    /// True state of the helical rig of `slot`, if it is one.
    pub fn helical(&self, slot: StationSlot) -> Option<&HelicalRig> {
        self.rigs
            .iter()
            .find(|r| r.slot == slot)
            .and_then(|r| r.helical.as_deref())
    }

    /// True state of the concentric rig of `slot`, if it is one.
    pub fn concentric(&self, slot: StationSlot) -> Option<&ConcentricRig> {
        self.rigs
            .iter()
            .find(|r| r.slot == slot)
            .and_then(|r| r.concentric.as_deref())
    }

    /// True state of the rig of `slot`.
    pub fn snapshot(&self, slot: StationSlot) -> Option<RigSnapshot> {
        let r = self.rigs.iter().find(|r| r.slot == slot)?;
        Some(RigSnapshot {
            valve_opening: r.valves.clone().map(|v| (v.component, v.opening)),
            compressor_running: r.compressor_on,
            tank_pressure_pa: r.tank_pressure_pa(),
            level_m: r.level_m(),
            liquid_m3: r.liquid_m3,
            fill_flow_m3_s: r.fill_flow_m3_s,
            return_flow_m3_s: r.return_flow_m3_s,
            line_pressure_pa: self.line_pressure_pa,
            p8_pa: r.p8_pa,
            fail_safe: r.in_fail_safe(),
            temperature_c: r.temperature_c,
            tank_density_kg_m3: r.tank_density_kg_m3,
        })
    }

    /// Simulated time reached.
    pub fn now(&self) -> Duration {
        self.now
    }

    /// When the plant next has something to do.
    pub fn poll_timeout(&self) -> Duration {
        self.next_step
    }

    /// A frame from the bus (commands from the station, NMT). Frames that are
    /// not commands to our nodes are ignored, as a real node ignores them.
    pub fn handle_frame(&mut self, now: Duration, frame: &CanFrame) {
        if self.faults.lose_frame(now) {
            return;
        }
        let Ok(msg) = Message::try_from(frame) else {
            return;
        };
        match msg {
            Message::Command { node, command } => {
                let Some(rig) = self.rigs.iter_mut().find(|r| r.slot == node.slot) else {
                    return;
                };
                // A command to a node this rig lacks (a Marsh station's
                // frame on a helical rig: the wrong scene for the station)
                // reaches no one, as on a real bus.
                if rig
                    .instrument(node.component)
                    .is_none_or(|i| i.state != NmtState::Operational)
                {
                    return;
                }
                rig.last_command = now;
                rig.fail_safe = false;
                match command {
                    Command::Valve(c) => {
                        if let Some(v) = rig
                            .valves
                            .iter_mut()
                            .find(|v| v.component == node.component)
                        {
                            v.open_target = c == ValveCommand::Open;
                        }
                    }
                    Command::ControlValveSetpoint { pressure_pa } => match node.component {
                        Component::ControlValve7 => rig.cv7_setpoint_pa = pressure_pa,
                        Component::ControlValve4 => rig.cv4_setpoint_pa = pressure_pa,
                        _ => {}
                    },
                    Command::Compressor { run } => rig.compressor_on = run,
                    Command::ThrottleSetpoint { opening_pct } => {
                        if let Some(hx) = &mut rig.helical {
                            hx.set_opening(opening_pct);
                        }
                        if let Some(cx) = &mut rig.concentric {
                            cx.set_opening(opening_pct);
                        }
                    }
                    Command::MotorSpeed { speed_rad_s } => {
                        if let Some(cx) = &mut rig.concentric {
                            cx.set_speed(speed_rad_s);
                        }
                    }
                }
            }
            Message::Nmt {
                command,
                target_node,
            } => {
                for rig in &mut self.rigs {
                    for inst in &mut rig.instruments {
                        if target_node != 0 && target_node != inst.node.id() {
                            continue;
                        }
                        match command {
                            NmtCommand::Start => inst.state = NmtState::Operational,
                            NmtCommand::Stop => inst.state = NmtState::Stopped,
                            NmtCommand::EnterPreOperational => {
                                inst.state = NmtState::PreOperational
                            }
                            NmtCommand::ResetNode | NmtCommand::ResetCommunication => {
                                // Boot-up message now, then straight to operational (auto-start).
                                inst.state = NmtState::Operational;
                                inst.next_heartbeat = now;
                                inst.seq = 0;
                            }
                        }
                    }
                }
            }
            _ => {}
        }
    }

    /// Advance the physics to `now` and queue the frames due by then.
    ///
    /// Called late (the sim's process was not scheduled for several steps),
    /// the plant steps through the missed time (the physics and the
    /// sensors' lags at every step) but sends only at the last step: each
    /// node that was due sends its present reading once, as a stalled node
    /// does when it runs again, with its sequence number one on. A burst of
    /// its past, stamped on arrival, would tell a station a valve is still
    /// moving after it has arrived.
    pub fn handle_timeout(&mut self, now: Duration) {
        while self.next_step <= now {
            let t = self.next_step;
            self.now = t;
            self.step(t);
            self.publish(t, t + STEP > now);
            self.next_step += STEP;
        }
    }

    /// Next frame the plant puts on the bus.
    pub fn poll_transmit(&mut self) -> Option<CanFrame> {
        self.outbox.pop_front()
    }

    fn step(&mut self, t: Duration) {
        let ts = t.as_secs_f64();
        let mut line = self.line.pressure_pa;
        for rig in &self.rigs {
            for f in self.faults.active(t, rig.slot) {
                if let FaultKind::LinePressure(p) = f {
                    line = p;
                }
            }
        }
        if self.line.pulsation_pa != 0.0 {
            line += self.line.pulsation_pa
                * (2.0 * std::f64::consts::PI * ts / self.line.pulsation_period_s).sin();
        }
        self.line_pressure_pa = line;
        let temperature_c = self.temperature.temperature_c(ts);
        let fluid = self
            .fluid_law
            .as_ref()
            .map(|law| thermal::fluid_at(&self.start_fluid, &self.temperature, Some(law), ts));
        for rig in &mut self.rigs {
            rig.temperature_c = temperature_c;
            if let Some(fluid) = fluid {
                rig.set_fluid(fluid);
            }
            rig.watchdog(t);
            let faults: Vec<FaultKind> = self.faults.active(t, rig.slot).collect();
            rig.step(line, &faults);
            let gas = self.separated_gas_m3_s;
            let r: &Rig = rig;
            self.faults
                .note_onsets(t, rig.slot, |k| r.fault_shows(k, line, gas));
        }
    }

    /// Whether the station's controller is bus-off now (a `bus_off` fault):
    /// the harness takes the bus away while it is.
    pub fn bus_off(&self, now: Duration) -> bool {
        self.faults.bus_off(now)
    }

    /// Every scheduled fault with the simulated time it first made the
    /// plant differ from a sound one (`None`: not yet). A station's reaction
    /// time to a fault is measured from here.
    pub fn fault_onsets(&self) -> Vec<(Fault, Option<Duration>)> {
        self.faults.onsets().map(|(f, o)| (*f, o)).collect()
    }

    /// The sensors' lags at step `t`, and with `emit` the frames due by
    /// then (a node due more than once since it last sent sends once).
    fn publish(&mut self, t: Duration, emit: bool) {
        let line = self.line_pressure_pa;
        let gas = self.separated_gas_m3_s;
        for ri in 0..self.rigs.len() {
            let faults: Vec<FaultKind> = self.faults.active(t, self.rigs[ri].slot).collect();
            for ii in 0..self.rigs[ri].instruments.len() {
                let rig = &mut self.rigs[ri];
                let c = rig.instruments[ii].node.component;
                let truth = rig.true_value(c, line, gas);
                let inst = &mut rig.instruments[ii];
                // The sensing element's lag runs every step, published or not; the
                // publish grid is the step grid, so doing it here is exact.
                let lagged = match inst.lagged {
                    Some(y) => y + inst.alpha * (truth - y),
                    None => truth,
                };
                inst.lagged = Some(lagged);
                if !emit {
                    continue;
                }
                let silent = faults.contains(&FaultKind::NodeSilent(c));
                if inst.next_heartbeat <= t {
                    while inst.next_heartbeat <= t {
                        inst.next_heartbeat += Duration::from_millis(inst.params.heartbeat_ms);
                    }
                    if !silent && !faults.contains(&FaultKind::HeartbeatLost(c)) {
                        let hb = Message::Heartbeat {
                            node: inst.node,
                            state: inst.state,
                        };
                        if let Ok(f) = hb.encode() {
                            self.outbox.push_back(f);
                        }
                    }
                }
                if inst.next_publish > t {
                    continue;
                }
                while inst.next_publish <= t {
                    inst.next_publish += Duration::from_millis(inst.params.period_ms);
                }
                if silent || inst.state != NmtState::Operational {
                    continue;
                }
                if faults.contains(&FaultKind::SensorStuck(c)) {
                    inst.stuck.get_or_insert(lagged);
                } else {
                    inst.stuck = None;
                }
                let offset: f64 = faults
                    .iter()
                    .filter_map(|f| {
                        if let FaultKind::SensorOffset(fc, v) = *f {
                            (fc == c).then_some(v)
                        } else {
                            None
                        }
                    })
                    .sum();
                let offset = offset + self.faults.drift(t, self.rigs[ri].slot, c);
                let inst = &mut self.rigs[ri].instruments[ii];
                let saturated = faults.iter().find_map(|f| match *f {
                    FaultKind::SensorSaturated(fc, v) if fc == c => Some(v),
                    _ => None,
                });
                let reading = match saturated {
                    Some(v) => v,
                    None => inst.measure(inst.stuck.unwrap_or(lagged) + offset),
                };
                let seq = inst.seq;
                inst.seq = inst.seq.wrapping_add(1);
                let rig = &self.rigs[ri];
                let reading = rig.reading(c, reading, &faults);
                let msg = Message::Measurement {
                    node: rig.instruments[ii].node,
                    seq,
                    reading,
                };
                if let Ok(frame) = msg.encode() {
                    self.outbox.push_back(frame);
                }
            }
        }
        if !emit {
            return;
        }
        self.chatter(t);
        // Bus faults act on what the plant sends. Frames held back whose
        // time has come go out after this step's own.
        let (late, still): (Vec<_>, Vec<_>) = std::mem::take(&mut self.held)
            .into_iter()
            .partition(|(at, _)| *at <= t);
        self.held = still;
        let late: Vec<CanFrame> = late.into_iter().map(|(_, f)| f).collect();
        let mut kept = VecDeque::with_capacity(self.outbox.len() + late.len());
        while let Some(mut frame) = self.outbox.pop_front() {
            if self.faults.lose_frame(t) {
                continue;
            }
            if self.faults.hold_frame(t) {
                self.held.push((t + REORDER_HOLD, frame));
                continue;
            }
            if self.faults.duplicate_frame(t) {
                kept.push_back(frame);
            }
            if let Some(bit) = self.faults.corrupt_bit(t, frame.len()) {
                let mut data = frame.data().to_vec();
                data[bit / 8] ^= 1 << (bit % 8);
                if let Ok(f) = CanFrame::new(frame.id(), &data) {
                    frame = f;
                }
            }
            kept.push_back(frame);
        }
        kept.extend(late);
        self.outbox = kept;
    }

    /// The step's share of `bus_chatter` and `garbage_burst` traffic, mixed
    /// in among the plant's own frames at random places.
    fn chatter(&mut self, t: Duration) {
        for (i, garbage) in [false, true].into_iter().enumerate() {
            let owed = self.chatter_owed[i] + self.faults.chatter_rate(t, garbage) * STEP_S;
            let n = owed.floor();
            self.chatter_owed[i] = owed - n;
            for _ in 0..n as usize {
                let frame = if garbage {
                    self.garbage_frame()
                } else {
                    self.foreign_frame()
                };
                let at = (self.chatter_rng.next_u64() % (self.outbox.len() as u64 + 1)) as usize;
                self.outbox.insert(at, frame);
            }
        }
    }

    fn random_data(&mut self, len: usize) -> [u8; 8] {
        let mut data = self.chatter_rng.next_u64().to_le_bytes();
        data[len.min(8)..].fill(0);
        data
    }

    /// Another node's frame: an extended id (half of them, or all when every
    /// slot has a station), else a PDO of a node in an unused slot.
    fn foreign_frame(&mut self) -> CanFrame {
        let r = self.chatter_rng.next_u64();
        let data = self.random_data(8);
        let id = match self.foreign_slots.len() {
            n if n > 0 && r & 1 == 0 => {
                let slot = self.foreign_slots[(r >> 1) as usize % n];
                let node = u16::from(slot.get()) * 32 + ((r >> 8) % 32) as u16;
                CanId::Standard(0x180 + node)
            }
            _ => CanId::Extended(((r >> 1) & 0x1FFF_FFFF) as u32),
        };
        // Eight bytes and an id in range: `new` cannot fail here.
        CanFrame::new(id, &data).unwrap_or_else(|_| unreachable!("8 bytes, valid id"))
    }

    /// A frame no station can decode: an unknown id in the stations' range,
    /// a known id with the wrong length, or a remote frame.
    fn garbage_frame(&mut self) -> CanFrame {
        for _ in 0..16 {
            let r = self.chatter_rng.next_u64();
            let id = CanId::Standard((r & 0x7FF) as u16);
            let len = ((r >> 11) % 9) as usize;
            let frame = if (r >> 15).is_multiple_of(8) {
                CanFrame::remote(id, len as u8)
            } else {
                let data = self.random_data(len);
                CanFrame::new(id, &data[..len])
            };
            if let Ok(f) = frame {
                if Message::try_from(&f).is_err() {
                    return f;
                }
            }
        }
        // Sixteen decodable draws in a row: send a remote frame of the NMT
        // id, which no station takes.
        CanFrame::remote(CanId::Standard(0), 0).unwrap_or_else(|_| unreachable!("valid id"))
    }
}

impl Instrument {
    /// Gain, noise, quantisation of an analog reading.
    fn measure(&mut self, value: f64) -> f64 {
        let p = &self.params;
        let noise = p.noise_std * self.rng.normal() + p.noise_rel * value.abs() * self.rng.normal();
        let v = self.gain * value + p.offset + noise;
        if p.resolution > 0.0 {
            (v / p.resolution).round() * p.resolution
        } else {
            v
        }
    }
}

fn clamp_to(layout: &Layout, name: &str, v: f64) -> f64 {
    let s = layout.signal(name);
    v.clamp(s.min, s.max)
}

impl Rig {
    /// The instrument of `c`, if this rig has one (a helical rig has no
    /// Marsh components, and the other way round).
    fn instrument(&self, c: Component) -> Option<&Instrument> {
        self.instruments.iter().find(|i| i.node.component == c)
    }

    /// The fluid in the lines now (the flowline temperature moved it).
    fn set_fluid(&mut self, fluid: Fluid) {
        self.fluid = fluid;
        if let Some(hx) = &mut self.helical {
            hx.set_fluid(&fluid);
        }
        if let Some(cx) = &mut self.concentric {
            cx.set_fluid(&fluid);
        }
    }

    fn valve(&self, c: Component) -> f64 {
        self.valves
            .iter()
            .find(|v| v.component == c)
            .map_or(0.0, |v| v.opening)
    }

    fn tank_volume_m3(&self) -> f64 {
        self.spec.tank_area_m2 * self.spec.tank_height_m
    }

    fn gas_volume_m3(&self) -> f64 {
        (self.tank_volume_m3() - self.liquid_m3 - self.bubbles_m3).max(1e-6)
    }

    fn tank_pressure_pa(&self) -> f64 {
        self.gas_pa_m3 / self.gas_volume_m3() - self.spec.atmospheric_pa
    }

    fn level_m(&self) -> f64 {
        (self.liquid_m3 + self.bubbles_m3) / self.spec.tank_area_m2
    }

    /// The actuator nodes' communication watchdog (see
    /// [`RigSpec::command_watchdog_s`]).
    fn watchdog(&mut self, t: Duration) {
        let limit = self.spec.command_watchdog_s;
        if self.fail_safe
            || limit <= 0.0
            || t.saturating_sub(self.last_command).as_secs_f64() < limit
        {
            return;
        }
        self.fail_safe = true;
        tracing::warn!(
            slot = self.slot.get(),
            silent_s = limit,
            "command watchdog: no command from the station, actuators to their safe state"
        );
        for v in &mut self.valves {
            v.open_target = v.component == Component::DeflationValve16;
        }
        self.compressor_on = false;
        self.cv7_setpoint_pa = 0.0;
        if let Some(hx) = &mut self.helical {
            hx.set_opening(100.0);
        }
        // The concentric rig's drive stops and its valve opens.
        if let Some(cx) = &mut self.concentric {
            cx.set_speed(0.0);
            cx.set_opening(100.0);
        }
    }

    /// Whether the command watchdog holds the actuators in their safe state.
    fn in_fail_safe(&self) -> bool {
        self.fail_safe
    }

    /// Whether fault `k` (in force) makes this rig differ from a sound one
    /// now: a stuck valve once it is commanded the other way, a stuck level
    /// switch once the level is on its other side, a weak compressor once it
    /// is told to run; anything else at once.
    fn fault_shows(&self, k: FaultKind, line_pa: f64, gas_m3_s: f64) -> bool {
        match k {
            FaultKind::ValveStuck { valve, open } => self
                .valves
                .iter()
                .find(|v| v.component == valve)
                .is_some_and(|v| v.open_target != open),
            FaultKind::LevelSwitchStuck(c, wet) => {
                (self.true_value(c, line_pa, gas_m3_s) > 0.5) != wet
            }
            // A weak compressor once it is told to run.
            FaultKind::CompressorWeak(_) => self.compressor_on,
            // A blocked rotor once it is told to turn.
            FaultKind::MotorStall => self
                .concentric
                .as_ref()
                .is_some_and(|c| c.speed_cmd_rad_s > 0.0),
            _ => true,
        }
    }

    fn step(&mut self, line_pa: f64, faults: &[FaultKind]) {
        let dt = STEP_S;
        if let Some(hx) = &mut self.helical {
            hx.step(dt, line_pa);
            return;
        }
        if let Some(cx) = &mut self.concentric {
            let slip = faults
                .iter()
                .find_map(|f| match *f {
                    FaultKind::WallSlip(beta) => Some(beta),
                    _ => None,
                })
                .unwrap_or(0.0);
            cx.step(dt, line_pa, slip, faults.contains(&FaultKind::MotorStall));
            return;
        }
        for v in &mut self.valves {
            let stuck = faults.iter().find_map(|f| match *f {
                FaultKind::ValveStuck { valve, open } if valve == v.component => Some(open),
                _ => None,
            });
            if let Some(open) = stuck {
                v.opening = if open { 1.0 } else { 0.0 };
                continue;
            }
            let target = if v.open_target { 1.0 } else { 0.0 };
            let stepped = dt / v.travel_s;
            v.opening = if v.opening < target {
                (v.opening + stepped).min(target)
            } else {
                (v.opening - stepped).max(target)
            };
        }
        let p_tank = self.tank_pressure_pa();
        // Control valve 7: regulates gauge 8 to its setpoint while valve 6 supplies it.
        let ev6 = self.valve(Component::ValveEv6);
        let target = if ev6 > 0.0 {
            let sp = if faults.contains(&FaultKind::ControlValveFailOpen) {
                line_pa
            } else {
                self.cv7_setpoint_pa.min(line_pa)
            };
            p_tank + ev6 * (sp - p_tank)
        } else {
            p_tank
        };
        // With valve 6 shut, gauge 8 sees the tank through the open tube almost
        // at once; with 6 open it follows control valve 7's lag.
        let lag_s = if ev6 > 0.0 { self.spec.cv7_lag_s } else { 0.05 };
        let a = 1.0 - (-dt / lag_s.max(1e-3)).exp();
        self.p8_pa += a * (target - self.p8_pa);
        // Tube flow through valves 6 and 10.
        let open = ev6.min(self.valve(Component::ValveEv10));
        let slug = faults.iter().find_map(|f| match *f {
            FaultKind::GasSlug(v) => Some(v),
            _ => None,
        });
        let phi = slug.unwrap_or_else(|| self.gas.map_or(0.0, |g| g.void_fraction));
        let mut wall_rate_1_s = 0.0;
        self.fill_flow_m3_s = if open > 0.0 {
            let tube = self.spec.tube();
            let fluid = if phi > 0.0 {
                self.fluid_with_bubbles(phi)
            } else {
                self.fluid
            }
            .at_structure(self.tube_structure);
            let flow = tube.flow(
                &fluid,
                self.p8_pa - p_tank,
                self.fill_flow_m3_s / open.max(1e-9),
            );
            // A part-open valve throttles the flow and the shear alike.
            wall_rate_1_s = open * flow.wall_shear_rate_1_s;
            open * flow.flow_m3_s
        } else {
            0.0
        };
        if let Some(th) = self.fluid.thixotropy {
            self.tube_structure = th.evolve(self.tube_structure, wall_rate_1_s, dt);
        }
        // Return through valve 21, driven by the tank over the line.
        let rho = self.tank_density_kg_m3;
        let ev21 = self.valve(Component::ValveEv21);
        let drive = p_tank + rho * G_M_S2 * self.level_m() - line_pa;
        let mut ret = ev21 * drive / self.spec.return_resistance_pa_s_m3;
        let in_tank = self.liquid_m3 + self.bubbles_m3;
        if ret > 0.0 && ret * dt > in_tank {
            ret = in_tank / dt;
        }
        self.return_flow_m3_s = ret;
        // Tank mass balance. The return takes liquid and bubbles in proportion.
        let bubble_share = if in_tank > 0.0 {
            self.bubbles_m3 / in_tank
        } else {
            0.0
        };
        let (ret_liq, ret_bub) = if ret >= 0.0 {
            (ret * (1.0 - bubble_share), ret * bubble_share)
        } else {
            (ret, 0.0)
        };
        let q_in = self.fill_flow_m3_s.max(0.0);
        // What comes in (the fill, or the line backwards through valve 21)
        // has the flowline's density now; what leaves, the tank's.
        let in_m3 = dt * (q_in * (1.0 - phi) + (-ret_liq).max(0.0));
        let kept_m3 = self.liquid_m3 - dt * ret_liq.max(0.0);
        if in_m3 > 0.0 {
            let total_m3 = kept_m3.max(0.0) + in_m3;
            self.tank_density_kg_m3 +=
                in_m3 * (self.fluid.density_kg_m3 - self.tank_density_kg_m3) / total_m3;
        }
        let escape_time_s = self.gas.map_or(GAS_SLUG_ESCAPE_S, |g| g.escape_time_s);
        let escape = self.bubbles_m3 / escape_time_s;
        let v_gas_before = self.gas_volume_m3();
        let leak_m3_s: f64 = faults
            .iter()
            .map(|f| match *f {
                FaultKind::TankLeak(q) => q,
                _ => 0.0,
            })
            .sum();
        self.liquid_m3 =
            (self.liquid_m3 + dt * (q_in * (1.0 - phi) - ret_liq - leak_m3_s)).max(0.0);
        self.bubbles_m3 = (self.bubbles_m3 + dt * (q_in * phi - ret_bub - escape)).max(0.0);
        // An overfilled tank spills through the vent line; it never holds more
        // than it can.
        let max_liquid = 0.995 * self.tank_volume_m3() - self.bubbles_m3;
        self.liquid_m3 = self.liquid_m3.min(max_liquid.max(0.0));
        // Headspace gas: compressor in, vent out; liquid movement only changes the
        // volume the amount occupies (isothermal).
        let p_abs = self.gas_pa_m3 / v_gas_before;
        let p_gauge = p_abs - self.spec.atmospheric_pa;
        let weak = faults.iter().find_map(|f| {
            if let FaultKind::CompressorWeak(x) = *f {
                Some(x)
            } else {
                None
            }
        });
        let delivery = if self.compressor_on {
            self.valve(Component::ValveEv13)
                * weak.unwrap_or(1.0)
                * self.spec.compressor_delivery_pa_m3_s
                * (1.0 - p_gauge / self.spec.compressor_max_pressure_pa).max(0.0)
        } else {
            0.0
        };
        // Escaping bubbles join the headspace at tank pressure.
        let from_bubbles = escape * p_abs;
        self.gas_pa_m3 = (self.gas_pa_m3 + dt * (delivery + from_bubbles)).max(1.0);
        // Deflation valve 16: flow C·(p − p_atm) out, integrated exactly so that a
        // large conductance relaxes to atmospheric without overshoot.
        if !faults.contains(&FaultKind::VentBlocked) {
            let c = self.valve(Component::DeflationValve16) * self.spec.vent_conductance_m3_s;
            let v = self.gas_volume_m3();
            let atm_amount = self.spec.atmospheric_pa * v;
            self.gas_pa_m3 = atm_amount + (self.gas_pa_m3 - atm_amount) * (-c * dt / v).exp();
        }
    }

    fn fluid_with_bubbles(&self, phi: f64) -> Fluid {
        use crate::fluid::Rheology::*;
        let f = 1.0 + phi;
        let rheology = match self.fluid.rheology {
            Newtonian { viscosity_pa_s } => Newtonian {
                viscosity_pa_s: viscosity_pa_s * f,
            },
            PowerLaw {
                consistency_k_pa_sn,
                flow_behaviour_n,
            } => PowerLaw {
                consistency_k_pa_sn: consistency_k_pa_sn * f,
                flow_behaviour_n,
            },
            HerschelBulkley {
                yield_stress_pa,
                consistency_k_pa_sn,
                flow_behaviour_n,
            } => HerschelBulkley {
                yield_stress_pa,
                consistency_k_pa_sn: consistency_k_pa_sn * f,
                flow_behaviour_n,
            },
        };
        Fluid {
            rheology,
            density_kg_m3: self.fluid.density_kg_m3 * (1.0 - phi),
            ..self.fluid
        }
    }

    /// What the sensing element of `c` sees (before lag, gain, noise).
    fn true_value(&self, c: Component, line_pa: f64, gas_m3_s: f64) -> f64 {
        use Component::*;
        let bool_value = |b: bool| if b { 1.0 } else { 0.0 };
        match c {
            GasMeter3 => gas_m3_s,
            Gauge5 => line_pa,
            Gauge8 => self.p8_pa,
            Gauge11 | Gauge20 => self.tank_pressure_pa(),
            FlowMeter9 => self.fill_flow_m3_s,
            LevelTransmitter14 => self.level_m(),
            StrainGauge19 => self.liquid_m3 * self.tank_density_kg_m3,
            LevelSensorHigh17 => bool_value(self.level_m() >= self.spec.high_level_m),
            LevelSensorLow18 => bool_value(self.level_m() >= self.spec.low_level_m),
            ValveEv6 | ValveEv10 | ValveEv13 | DeflationValve16 | ValveEv21 => self.valve(c),
            ControlValve7 => self.cv7_setpoint_pa,
            ControlValve4 => self.cv4_setpoint_pa,
            Compressor12 => bool_value(self.compressor_on),
            HelicalGauge2 => self.helical.as_ref().map_or(0.0, |h| h.p2_pa),
            HelicalFlowMeter3 => self.helical.as_ref().map_or(0.0, |h| h.flow_m3_s),
            HelicalGauge5 => self.helical.as_ref().map_or(0.0, |h| h.p5_pa),
            HelicalGauge7 => self.helical.as_ref().map_or(0.0, |h| h.p7_pa),
            HelicalValve8 => self.helical.as_ref().map_or(0.0, |h| h.opening_pct),
            TemperatureTransmitter26 | HelicalTemperature10 => self.temperature_c,
            ConcentricMotor1 => self.concentric.as_ref().map_or(0.0, |c| c.speed_rad_s),
            ConcentricTorque2 => self.concentric.as_ref().map_or(0.0, |c| c.torque_n_m),
            ConcentricGauge3 => self.concentric.as_ref().map_or(0.0, |c| c.p3_pa),
            ConcentricGauge4 => self.concentric.as_ref().map_or(0.0, |c| c.p4_pa),
            ConcentricFlowMeter5 => self.concentric.as_ref().map_or(0.0, |c| c.flow_m3_s),
            ConcentricValve6 => self.concentric.as_ref().map_or(0.0, |c| c.opening_pct),
        }
    }

    /// Build the reading of `c`; `measured` is the analog value after the transmitter.
    fn reading(&self, c: Component, measured: f64, faults: &[FaultKind]) -> Reading {
        let sensor_fault = faults.contains(&FaultKind::SensorFlagged(c));
        match c.kind() {
            ComponentKind::PressureGauge => Reading::Pressure {
                pressure_pa: clamp_to(&signal::PRESSURE, "pressure", measured),
                sensor_fault,
            },
            ComponentKind::FlowMeter => Reading::Flow {
                flow_m3_s: clamp_to(&signal::FLOW, "flow", measured),
                sensor_fault,
            },
            ComponentKind::GasMeter => Reading::GasFlow {
                gas_flow_m3_s: clamp_to(&signal::GAS_FLOW, "gas_flow", measured),
                sensor_fault,
            },
            ComponentKind::LevelTransmitter => Reading::Level {
                level_m: clamp_to(&signal::LEVEL, "level", measured),
                sensor_fault,
            },
            ComponentKind::StrainGauge => Reading::Mass {
                mass_kg: clamp_to(&signal::MASS, "mass", measured),
                sensor_fault,
            },
            ComponentKind::LevelSwitch => {
                let stuck = faults.iter().find_map(|f| match *f {
                    FaultKind::LevelSwitchStuck(sc, wet) if sc == c => Some(wet),
                    _ => None,
                });
                Reading::LevelSwitch {
                    wet: stuck.unwrap_or(measured > 0.5),
                    sensor_fault,
                }
            }
            ComponentKind::Valve => {
                let opening = self.valve(c);
                Reading::ValvePosition(if opening <= 0.0 {
                    ValvePosition::Closed
                } else if opening >= 1.0 {
                    ValvePosition::Open
                } else {
                    ValvePosition::Moving
                })
            }
            ComponentKind::ControlValve => {
                let opening =
                    if c == Component::ControlValve7 && self.valve(Component::ValveEv6) > 0.0 {
                        (100.0 * self.fill_flow_m3_s / 1e-4).clamp(0.0, 100.0)
                    } else {
                        0.0
                    };
                Reading::ControlValve {
                    setpoint_pa: clamp_to(&signal::CONTROL_VALVE_FEEDBACK, "setpoint", measured),
                    opening_pct: opening,
                }
            }
            ComponentKind::Compressor => Reading::Compressor {
                running: self.compressor_on,
                fault: false,
            },
            ComponentKind::ThrottleValve => Reading::ThrottlePosition {
                opening_pct: measured.clamp(0.0, 100.0),
            },
            ComponentKind::TemperatureTransmitter => Reading::Temperature {
                temperature_c: clamp_to(&signal::TEMPERATURE, "temperature", measured),
                sensor_fault,
            },
            // A drive that flags itself (`sensor_flagged` on CM1); a blocked
            // rotor alone does not: the drive holds its current limit.
            ComponentKind::MotorDrive => Reading::MotorSpeed {
                speed_rad_s: clamp_to(&signal::MOTOR_FEEDBACK, "speed", measured),
                drive_fault: sensor_fault,
            },
            ComponentKind::TorqueTransducer => Reading::Torque {
                torque_n_m: clamp_to(&signal::TORQUE, "torque", measured),
                sensor_fault,
            },
        }
    }
}
