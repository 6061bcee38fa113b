//! Fault injection, after smoltcp's `FaultInjector`: faults are scheduled
//! windows of simulated time; the plant asks the injector at each step what is
//! broken now. Bus faults (frame loss, corruption) act on every frame the plant
//! sends or receives; plant faults act on one component of one station.

use crate::rng::Rng;
use protocol::{Component, ComponentKind, StationSlot};
use serde::Deserialize;
use std::time::Duration;

/// `[[faults]]` as written in a scene.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultSpec {
    /// What breaks: see [`FaultKind`] for the names.
    pub kind: String,
    /// Component tag (`EV21`, `FM9`, …) for component faults.
    pub component: Option<String>,
    /// Station slot (default 0).
    #[serde(default)]
    pub slot: u8,
    /// Start, seconds of simulated time.
    #[serde(default)]
    pub at_s: f64,
    /// End, seconds (default: never).
    pub until_s: Option<f64>,
    /// Numeric parameter: offset, pressure, factor.
    pub value: Option<f64>,
    /// Boolean parameter: stuck open / stuck wet.
    pub state: Option<bool>,
    /// Probability for bus faults.
    pub probability: Option<f64>,
}

/// What a fault does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultKind {
    /// `valve_stuck`: valve `component` stays where it is (`state`: open = true).
    ValveStuck {
        /// The valve.
        valve: Component,
        /// Stuck open (true) or closed.
        open: bool,
    },
    /// `node_silent`: the node sends nothing at all.
    NodeSilent(Component),
    /// `heartbeat_lost`: the node's PDOs flow but its heartbeat stops.
    HeartbeatLost(Component),
    /// `sensor_stuck`: the reading freezes at its value when the fault starts.
    SensorStuck(Component),
    /// `sensor_offset`: `value` added to the reading (SI units).
    SensorOffset(Component, f64),
    /// `sensor_drift`: the reading's zero drifts at `value` per second (SI
    /// units per second) from the fault's start.
    SensorDrift(Component, f64),
    /// `sensor_saturated`: the reading is pinned at `value` (the top of its
    /// range), with no fault bit.
    SensorSaturated(Component, f64),
    /// `sensor_flagged`: the instrument sets the sensor-fault bit of its readings.
    SensorFlagged(Component),
    /// `level_switch_stuck`: LS17/LS18 report `state` (wet = true) whatever the level.
    LevelSwitchStuck(Component, bool),
    /// `line_pressure`: the main line goes to `value` Pa (a surge).
    LinePressure(f64),
    /// `control_valve_fail_open`: CV7 passes full line pressure.
    ControlValveFailOpen,
    /// `compressor_weak`: compressor 12 delivers `value` times its rating.
    CompressorWeak(f64),
    /// `vent_blocked`: deflation valve 16 moves but passes no gas.
    VentBlocked,
    /// `frame_loss`: each frame on the bus is lost with `probability`.
    FrameLoss(f64),
    /// `frame_corruption`: one bit of each frame's data flips with `probability`.
    FrameCorruption(f64),
    /// `frame_duplicate`: each frame the plant sends goes twice with `probability`.
    FrameDuplicate(f64),
    /// `frame_reorder`: each frame the plant sends is held back with
    /// `probability` and goes out 160 ms late, behind newer ones of its
    /// own node.
    FrameReorder(f64),
    /// `gas_slug`: gas past separator 2 at void fraction `value` in the mud
    /// that fills the tank (bubbles leave it with a 15 s time constant
    /// unless the scene's `[gas]` says otherwise).
    GasSlug(f64),
    /// `tank_leak`: mud leaves the measuring tank at `value` m³/s (a
    /// weeping flange or drain valve), whatever the valves do.
    TankLeak(f64),
    /// `bus_off`: the station's CAN controller goes bus-off (too many
    /// errors): nothing crosses in either direction, and the transport
    /// reports `bus_off` to the station, as SocketCAN's error frame does.
    BusOff,
    /// `bus_chatter`: other nodes' traffic at `value` frames/s (extended ids,
    /// and standard ids of station slots nobody configured), as a shared
    /// rig bus carries it. Never decoded by a station.
    BusChatter(f64),
    /// `motor_stall`: the concentric rig's rotor is blocked: CM1 reads 0
    /// whatever its setpoint, CT2 the drive's limit torque while told to turn.
    MotorStall,
    /// `wall_slip`: the concentric rig's mud slips at both walls with the
    /// Mooney coefficient `value` m/(Pa·s).
    WallSlip(f64),
    /// `garbage_burst`: `value` frames/s that do not decode (unknown ids in
    /// the stations' range, wrong lengths, remote frames).
    GarbageBurst(f64),
}

/// A scheduled fault.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fault {
    /// What.
    pub kind: FaultKind,
    /// Which station.
    pub slot: StationSlot,
    /// From.
    pub at: Duration,
    /// Until (exclusive); `None` for ever.
    pub until: Option<Duration>,
}

impl Fault {
    /// Whether the fault is in force at `now`.
    pub fn active(&self, now: Duration) -> bool {
        now >= self.at && self.until.is_none_or(|u| now < u)
    }
}

impl FaultSpec {
    /// Check the spec and build the fault.
    pub fn validate(&self) -> Result<Fault, String> {
        let component = || -> Result<Component, String> {
            let tag = self
                .component
                .as_deref()
                .ok_or(format!("fault {} needs a component", self.kind))?;
            Component::ALL
                .iter()
                .copied()
                .find(|c| c.tag() == tag)
                .ok_or(format!("fault {}: unknown component {tag}", self.kind))
        };
        let value = || {
            self.value
                .filter(|v| v.is_finite())
                .ok_or(format!("fault {} needs a finite value", self.kind))
        };
        let rate = || {
            self.value
                .filter(|v| v.is_finite() && (0.0..=20_000.0).contains(v))
                .ok_or(format!(
                    "fault {} needs a value in 0..=20000 frames/s",
                    self.kind
                ))
        };
        let probability = || {
            self.probability
                .filter(|p| (0.0..=1.0).contains(p))
                .ok_or(format!("fault {} needs a probability in 0..=1", self.kind))
        };
        let kind = match self.kind.as_str() {
            "valve_stuck" => {
                let valve = component()?;
                if valve.kind() != ComponentKind::Valve {
                    return Err(format!("valve_stuck: {valve} is not an on/off valve"));
                }
                FaultKind::ValveStuck {
                    valve,
                    open: self.state.unwrap_or(false),
                }
            }
            "node_silent" => FaultKind::NodeSilent(component()?),
            "heartbeat_lost" => FaultKind::HeartbeatLost(component()?),
            "sensor_stuck" => FaultKind::SensorStuck(component()?),
            "sensor_offset" => FaultKind::SensorOffset(component()?, value()?),
            "sensor_flagged" => FaultKind::SensorFlagged(component()?),
            "sensor_drift" => FaultKind::SensorDrift(component()?, value()?),
            "sensor_saturated" => FaultKind::SensorSaturated(component()?, value()?),
            "level_switch_stuck" => {
                let c = component()?;
                if c.kind() != ComponentKind::LevelSwitch {
                    return Err(format!("level_switch_stuck: {c} is not LS17 or LS18"));
                }
                FaultKind::LevelSwitchStuck(c, self.state.unwrap_or(false))
            }
            "line_pressure" => FaultKind::LinePressure(value()?),
            "control_valve_fail_open" => FaultKind::ControlValveFailOpen,
            "compressor_weak" => FaultKind::CompressorWeak(value()?.max(0.0)),
            "vent_blocked" => FaultKind::VentBlocked,
            "frame_loss" => FaultKind::FrameLoss(probability()?),
            "frame_corruption" => FaultKind::FrameCorruption(probability()?),
            "frame_duplicate" => FaultKind::FrameDuplicate(probability()?),
            "frame_reorder" => FaultKind::FrameReorder(probability()?),
            "tank_leak" => FaultKind::TankLeak(value()?.max(0.0)),
            "bus_off" => FaultKind::BusOff,
            "gas_slug" => FaultKind::GasSlug(value()?.clamp(0.0, 0.5)),
            "bus_chatter" => FaultKind::BusChatter(rate()?),
            "garbage_burst" => FaultKind::GarbageBurst(rate()?),
            "motor_stall" => FaultKind::MotorStall,
            "wall_slip" => {
                let beta = value()?;
                if !(0.0..=1e-2).contains(&beta) {
                    return Err("wall_slip needs a value in 0..=0.01 m/(Pa·s)".into());
                }
                FaultKind::WallSlip(beta)
            }
            other => return Err(format!("unknown fault kind {other:?}")),
        };
        let slot =
            StationSlot::new(self.slot).ok_or(format!("fault slot {} not in 0..4", self.slot))?;
        // A year of simulated time bounds both (1e30 s would panic the
        // conversion to a Duration).
        const FAULT_TIME_MAX_S: f64 = 365.0 * 86_400.0;
        if !(self.at_s.is_finite() && (0.0..=FAULT_TIME_MAX_S).contains(&self.at_s))
            || self
                .until_s
                .is_some_and(|u| !(u.is_finite() && u > self.at_s && u <= FAULT_TIME_MAX_S))
        {
            return Err(format!(
                "fault {}: needs 0 <= at_s < until_s <= {FAULT_TIME_MAX_S} s (a year)",
                self.kind
            ));
        }
        let secs = |s: f64| {
            Duration::try_from_secs_f64(s).map_err(|e| format!("fault {}: {s} s: {e}", self.kind))
        };
        Ok(Fault {
            kind,
            slot,
            at: secs(self.at_s)?,
            until: self.until_s.map(secs).transpose()?,
        })
    }
}

/// The plant's view of the faults in force.
#[derive(Debug, Clone)]
pub struct FaultInjector {
    faults: Vec<Fault>,
    /// When each fault first made the plant differ from a sound one (its
    /// onset at the sensors), once it has.
    onsets: Vec<Option<Duration>>,
    rng: Rng,
}

impl FaultInjector {
    /// An injector for scheduled faults, with its own random stream.
    pub fn new(faults: Vec<Fault>, rng: Rng) -> Self {
        let onsets = vec![None; faults.len()];
        FaultInjector {
            faults,
            onsets,
            rng,
        }
    }

    /// Add a fault at run time (tests do this).
    pub fn inject(&mut self, fault: Fault) {
        self.faults.push(fault);
        self.onsets.push(None);
    }

    /// Note, at `now`, the onset of every fault of `slot` in force that
    /// `shows` says makes a difference now (a stuck valve only once it is
    /// told to move, a stuck switch only once the level crosses it; most
    /// faults at once). Slot-less bus faults count for every slot.
    pub fn note_onsets(
        &mut self,
        now: Duration,
        slot: StationSlot,
        shows: impl Fn(FaultKind) -> bool,
    ) {
        for (f, onset) in self.faults.iter().zip(self.onsets.iter_mut()) {
            if onset.is_none() && f.slot == slot && f.active(now) && shows(f.kind) {
                *onset = Some(now);
            }
        }
    }

    /// The faults with their onsets so far.
    pub fn onsets(&self) -> impl Iterator<Item = (&Fault, Option<Duration>)> + '_ {
        self.faults.iter().zip(self.onsets.iter().copied())
    }

    /// The drift of `c`'s reading at `now` (SI units): the sum over its
    /// `sensor_drift` faults in force of rate × time since each began.
    pub fn drift(&self, now: Duration, slot: StationSlot, c: Component) -> f64 {
        self.faults
            .iter()
            .filter(|f| f.slot == slot && f.active(now))
            .filter_map(|f| match f.kind {
                FaultKind::SensorDrift(fc, rate) if fc == c => {
                    Some(rate * (now - f.at).as_secs_f64())
                }
                _ => None,
            })
            .sum()
    }

    /// The faults in force at `now` for `slot`.
    pub fn active(&self, now: Duration, slot: StationSlot) -> impl Iterator<Item = FaultKind> + '_ {
        self.faults
            .iter()
            .filter(move |f| f.slot == slot && f.active(now))
            .map(|f| f.kind)
    }

    fn bus_probability(&self, now: Duration, pick: fn(FaultKind) -> Option<f64>) -> f64 {
        self.faults
            .iter()
            .filter(|f| f.active(now))
            .filter_map(|f| pick(f.kind))
            .fold(0.0, f64::max)
    }

    /// Whether a frame the plant sends goes twice now.
    pub fn duplicate_frame(&mut self, now: Duration) -> bool {
        let p = self.bus_probability(now, |k| match k {
            FaultKind::FrameDuplicate(p) => Some(p),
            _ => None,
        });
        p > 0.0 && self.rng.uniform() < p
    }

    /// Whether a frame the plant sends is held back now.
    pub fn hold_frame(&mut self, now: Duration) -> bool {
        let p = self.bus_probability(now, |k| match k {
            FaultKind::FrameReorder(p) => Some(p),
            _ => None,
        });
        p > 0.0 && self.rng.uniform() < p
    }

    /// Frames/s of foreign traffic (`garbage: false`) or of undecodable
    /// frames (`garbage: true`) in force now.
    pub fn chatter_rate(&self, now: Duration, garbage: bool) -> f64 {
        self.faults
            .iter()
            .filter(|f| f.active(now))
            .filter_map(|f| match f.kind {
                FaultKind::BusChatter(r) if !garbage => Some(r),
                FaultKind::GarbageBurst(r) if garbage => Some(r),
                _ => None,
            })
            .sum()
    }

    /// Whether a `bus_off` fault is in force now.
    pub fn bus_off(&self, now: Duration) -> bool {
        self.faults
            .iter()
            .any(|f| f.kind == FaultKind::BusOff && f.active(now))
    }

    /// Whether a frame on the bus is lost now.
    pub fn lose_frame(&mut self, now: Duration) -> bool {
        let p = self.bus_probability(now, |k| {
            if let FaultKind::FrameLoss(p) = k {
                Some(p)
            } else {
                None
            }
        });
        p > 0.0 && self.rng.uniform() < p
    }

    /// Which data bit to flip in a frame of `len` bytes, if one is corrupted now.
    pub fn corrupt_bit(&mut self, now: Duration, len: usize) -> Option<usize> {
        let p = self.bus_probability(now, |k| {
            if let FaultKind::FrameCorruption(p) = k {
                Some(p)
            } else {
                None
            }
        });
        if len == 0 || p <= 0.0 || self.rng.uniform() >= p {
            return None;
        }
        Some((self.rng.next_u64() % (len as u64 * 8)) as usize)
    }
}
