//! Typed messages (the `Repr`) and their codec.

use crate::frame::{CanFrame, CanId};
use crate::node::{
    ComponentKind, Node, FUNCTION_EMCY, FUNCTION_HEARTBEAT, FUNCTION_NMT, FUNCTION_RPDO1,
    FUNCTION_TPDO1,
};
use crate::signal::{self, word_of, Layout, RangeError};

/// CANopen NMT state carried in a heartbeat.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NmtState {
    /// 0: boot-up message.
    BootUp,
    /// 4: stopped.
    Stopped,
    /// 5: operational; PDOs flow.
    Operational,
    /// 127: pre-operational.
    PreOperational,
}

impl NmtState {
    fn from_raw(raw: i64) -> Option<Self> {
        Some(match raw {
            0 => NmtState::BootUp,
            4 => NmtState::Stopped,
            5 => NmtState::Operational,
            127 => NmtState::PreOperational,
            _ => return None,
        })
    }

    fn raw(self) -> u8 {
        match self {
            NmtState::BootUp => 0,
            NmtState::Stopped => 4,
            NmtState::Operational => 5,
            NmtState::PreOperational => 127,
        }
    }
}

/// NMT command specifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NmtCommand {
    /// 1: start remote node (enter operational).
    Start,
    /// 2: stop remote node.
    Stop,
    /// 128: enter pre-operational.
    EnterPreOperational,
    /// 129: reset node.
    ResetNode,
    /// 130: reset communication.
    ResetCommunication,
}

impl NmtCommand {
    fn from_raw(raw: i64) -> Option<Self> {
        Some(match raw {
            1 => NmtCommand::Start,
            2 => NmtCommand::Stop,
            128 => NmtCommand::EnterPreOperational,
            129 => NmtCommand::ResetNode,
            130 => NmtCommand::ResetCommunication,
            _ => return None,
        })
    }

    fn raw(self) -> u8 {
        match self {
            NmtCommand::Start => 1,
            NmtCommand::Stop => 2,
            NmtCommand::EnterPreOperational => 128,
            NmtCommand::ResetNode => 129,
            NmtCommand::ResetCommunication => 130,
        }
    }
}

/// Reported position of an on/off valve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ValvePosition {
    /// Fully closed.
    Closed,
    /// Fully open.
    Open,
    /// Between the end stops.
    Moving,
    /// The valve's own diagnosis reports a fault.
    Fault,
}

/// Command to an on/off valve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ValveCommand {
    /// Drive to closed.
    Close,
    /// Drive to open.
    Open,
}

impl ValveCommand {
    /// The position the command drives to.
    pub fn target(self) -> ValvePosition {
        match self {
            ValveCommand::Close => ValvePosition::Closed,
            ValveCommand::Open => ValvePosition::Open,
        }
    }
}

/// A measurement or feedback value (TPDO1 payload), in SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reading {
    /// Gauges 5, 8, 11, 20.
    Pressure {
        /// Gauge pressure.
        pressure_pa: f64,
        /// The transmitter flags its own reading as bad.
        sensor_fault: bool,
    },
    /// Flow meter 9.
    Flow {
        /// Volumetric flow.
        flow_m3_s: f64,
        /// The transmitter flags its own reading as bad.
        sensor_fault: bool,
    },
    /// Gas meter 3.
    GasFlow {
        /// Gas flow at standard conditions.
        gas_flow_m3_s: f64,
        /// The transmitter flags its own reading as bad.
        sensor_fault: bool,
    },
    /// Level transmitter 14.
    Level {
        /// Level above the tank floor.
        level_m: f64,
        /// The transmitter flags its own reading as bad.
        sensor_fault: bool,
    },
    /// Strain gauge 19.
    Mass {
        /// Net mass of the tank contents.
        mass_kg: f64,
        /// The transmitter flags its own reading as bad.
        sensor_fault: bool,
    },
    /// Level sensors 17, 18.
    LevelSwitch {
        /// Fluid at the sensor.
        wet: bool,
        /// The sensor flags itself as bad.
        sensor_fault: bool,
    },
    /// Valves 6, 10, 13, 16, 21.
    ValvePosition(ValvePosition),
    /// Control valves 4, 7.
    ControlValve {
        /// Setpoint in force.
        setpoint_pa: f64,
        /// Valve opening, 0–100 %.
        opening_pct: f64,
    },
    /// Helical control valve 8.
    ThrottlePosition {
        /// Opening, 0–100 %.
        opening_pct: f64,
    },
    /// Compressor 12.
    Compressor {
        /// Motor running.
        running: bool,
        /// Compressor reports a fault (overtemperature, overload).
        fault: bool,
    },
    /// Temperature transmitters TT26, HTT10.
    Temperature {
        /// Fluid temperature.
        temperature_c: f64,
        /// The transmitter flags its own reading as bad (a broken or
        /// shorted element).
        sensor_fault: bool,
    },
    /// Concentric motor drive CM1.
    MotorSpeed {
        /// Measured speed of the inner cylinder.
        speed_rad_s: f64,
        /// The drive reports its own fault (overload, blocked rotor).
        drive_fault: bool,
    },
    /// Concentric torque transducer CT2.
    Torque {
        /// Torque on the inner cylinder's shaft.
        torque_n_m: f64,
        /// The transducer flags its own reading as bad.
        sensor_fault: bool,
    },
}

impl Reading {
    fn kind(&self) -> ComponentKind {
        match self {
            Reading::Pressure { .. } => ComponentKind::PressureGauge,
            Reading::Flow { .. } => ComponentKind::FlowMeter,
            Reading::GasFlow { .. } => ComponentKind::GasMeter,
            Reading::Level { .. } => ComponentKind::LevelTransmitter,
            Reading::Mass { .. } => ComponentKind::StrainGauge,
            Reading::LevelSwitch { .. } => ComponentKind::LevelSwitch,
            Reading::ValvePosition(_) => ComponentKind::Valve,
            Reading::ControlValve { .. } => ComponentKind::ControlValve,
            Reading::Compressor { .. } => ComponentKind::Compressor,
            Reading::ThrottlePosition { .. } => ComponentKind::ThrottleValve,
            Reading::Temperature { .. } => ComponentKind::TemperatureTransmitter,
            Reading::MotorSpeed { .. } => ComponentKind::MotorDrive,
            Reading::Torque { .. } => ComponentKind::TorqueTransducer,
        }
    }
}

/// A command to an actuator (RPDO1 payload).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Command {
    /// To valves 6, 10, 13, 16, 21.
    Valve(ValveCommand),
    /// To control valves 4, 7: downstream pressure setpoint.
    ControlValveSetpoint {
        /// Gauge pressure to hold downstream.
        pressure_pa: f64,
    },
    /// To compressor 12.
    Compressor {
        /// Run (true) or stop.
        run: bool,
    },
    /// To helical control valve 8 and concentric CCV6.
    ThrottleSetpoint {
        /// Opening, 0–100 %.
        opening_pct: f64,
    },
    /// To concentric motor drive CM1.
    MotorSpeed {
        /// Speed setpoint of the inner cylinder (0 stops it).
        speed_rad_s: f64,
    },
}

impl Command {
    fn kind(&self) -> ComponentKind {
        match self {
            Command::Valve(_) => ComponentKind::Valve,
            Command::ControlValveSetpoint { .. } => ComponentKind::ControlValve,
            Command::Compressor { .. } => ComponentKind::Compressor,
            Command::ThrottleSetpoint { .. } => ComponentKind::ThrottleValve,
            Command::MotorSpeed { .. } => ComponentKind::MotorDrive,
        }
    }
}

/// One message of the protocol.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Message {
    /// NMT command from the master.
    Nmt {
        /// What to do.
        command: NmtCommand,
        /// Target node id, 0 for all nodes.
        target_node: u8,
    },
    /// Heartbeat of a node.
    Heartbeat {
        /// Sender.
        node: Node,
        /// Its NMT state.
        state: NmtState,
    },
    /// Emergency message of a node.
    Emergency {
        /// Sender.
        node: Node,
        /// CiA 301 error code (0 = error reset).
        error_code: u16,
        /// CiA 301 error register.
        error_register: u8,
        /// Manufacturer-specific bytes 3–7, little-endian.
        manufacturer: u64,
    },
    /// Measurement or feedback of an instrument (TPDO1).
    Measurement {
        /// Sender.
        node: Node,
        /// Per-node wrapping counter; a gap means lost frames.
        seq: u8,
        /// The value.
        reading: Reading,
    },
    /// Command to an actuator (RPDO1).
    Command {
        /// Receiver.
        node: Node,
        /// What it is told.
        command: Command,
    },
}

/// Why a frame is not a message of this protocol. Decoding never panics.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// The identifier is not one of ours (unknown function code or node,
    /// an RPDO to a sensor, an extended id).
    #[error("unknown CAN id {0:#x}")]
    UnknownId(u32),
    /// Remote-transmission-request frames are not used by this protocol.
    #[error("remote frame for id {0:#x} not supported")]
    RemoteFrame(u32),
    /// The data length does not match the message's layout.
    #[error("{message}: {actual} data bytes, expected {expected}")]
    WrongLength {
        /// Layout name.
        message: &'static str,
        /// Expected DLC.
        expected: u8,
        /// Received DLC.
        actual: usize,
    },
    /// A bit that no signal covers is set.
    #[error("{message}: reserved bits {bits:#x} set")]
    ReservedBits {
        /// Layout name.
        message: &'static str,
        /// The offending bits in the little-endian payload word.
        bits: u64,
    },
    /// A signal's value is outside its valid range or not a defined code.
    #[error("{message}: signal {signal} value {value} out of range")]
    OutOfRange {
        /// Layout name.
        message: &'static str,
        /// Signal name.
        signal: &'static str,
        /// Decoded physical value.
        value: f64,
    },
}

/// Why a message could not be encoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EncodeError {
    /// The value is NaN or outside the signal's range.
    #[error("{message}: signal {signal} cannot carry {value}")]
    OutOfRange {
        /// Layout name.
        message: &'static str,
        /// Signal name.
        signal: &'static str,
        /// The refused value.
        value: f64,
    },
    /// The reading or command does not belong to that component.
    #[error("{node} does not send or take that message")]
    WrongComponent {
        /// The node named in the message.
        node: Node,
    },
    /// NMT target node id above 127.
    #[error("NMT target node {0} out of range")]
    BadTarget(u8),
}

struct Reader {
    layout: &'static Layout,
    word: u64,
}

impl Reader {
    fn new(layout: &'static Layout, frame: &CanFrame) -> Result<Self, DecodeError> {
        if frame.len() != usize::from(layout.dlc) {
            return Err(DecodeError::WrongLength {
                message: layout.name,
                expected: layout.dlc,
                actual: frame.len(),
            });
        }
        let word = word_of(frame.data());
        let reserved = word & layout.reserved_mask();
        if reserved != 0 {
            return Err(DecodeError::ReservedBits {
                message: layout.name,
                bits: reserved,
            });
        }
        Ok(Reader { layout, word })
    }

    fn f(&self, name: &str) -> Result<f64, DecodeError> {
        self.layout
            .get(self.word, name)
            .map_err(|RangeError { signal, value }| DecodeError::OutOfRange {
                message: self.layout.name,
                signal,
                value,
            })
    }

    fn int(&self, name: &str) -> Result<i64, DecodeError> {
        self.f(name).map(|v| v.round() as i64)
    }

    fn bit(&self, name: &str) -> Result<bool, DecodeError> {
        Ok(self.int(name)? != 0)
    }

    fn out_of_range(&self, signal: &'static str, value: i64) -> DecodeError {
        DecodeError::OutOfRange {
            message: self.layout.name,
            signal,
            value: value as f64,
        }
    }
}

struct Writer {
    layout: &'static Layout,
    word: u64,
}

impl Writer {
    fn new(layout: &'static Layout) -> Self {
        Writer { layout, word: 0 }
    }

    fn f(&mut self, name: &'static str, value: f64) -> Result<&mut Self, EncodeError> {
        self.layout
            .put(&mut self.word, name, value)
            .ok_or(EncodeError::OutOfRange {
                message: self.layout.name,
                signal: name,
                value,
            })?;
        Ok(self)
    }

    fn bit(&mut self, name: &'static str, value: bool) -> Result<&mut Self, EncodeError> {
        self.f(name, if value { 1.0 } else { 0.0 })
    }

    fn frame(&self, id: u16) -> CanFrame {
        let bytes = self.word.to_le_bytes();
        let id = CanId::Standard(id);
        // Invariant: every layout's DLC is at most 8 (checked by the signal
        // table tests), so the frame constructor cannot fail.
        CanFrame::new(id, &bytes[..usize::from(self.layout.dlc)]).expect("layout DLC <= 8")
    }
}

impl TryFrom<&CanFrame> for Message {
    type Error = DecodeError;

    fn try_from(frame: &CanFrame) -> Result<Self, DecodeError> {
        let raw_id = frame.id().raw();
        let CanId::Standard(id) = frame.id() else {
            return Err(DecodeError::UnknownId(raw_id));
        };
        if frame.is_remote() {
            return Err(DecodeError::RemoteFrame(raw_id));
        }
        if id == FUNCTION_NMT {
            let r = Reader::new(&signal::NMT, frame)?;
            let code = r.int("command")?;
            let command =
                NmtCommand::from_raw(code).ok_or_else(|| r.out_of_range("command", code))?;
            let target_node = r.int("node")? as u8;
            return Ok(Message::Nmt {
                command,
                target_node,
            });
        }
        let function = id & 0x780;
        let node_id = (id & 0x7F) as u8;
        let node = Node::from_id(node_id).ok_or(DecodeError::UnknownId(raw_id))?;
        let kind = node.component.kind();
        match function {
            FUNCTION_HEARTBEAT => {
                let r = Reader::new(&signal::HEARTBEAT, frame)?;
                let code = r.int("nmt_state")?;
                let state =
                    NmtState::from_raw(code).ok_or_else(|| r.out_of_range("nmt_state", code))?;
                Ok(Message::Heartbeat { node, state })
            }
            FUNCTION_EMCY => {
                let r = Reader::new(&signal::EMERGENCY, frame)?;
                Ok(Message::Emergency {
                    node,
                    error_code: r.int("error_code")? as u16,
                    error_register: r.int("error_register")? as u8,
                    manufacturer: r.int("manufacturer")? as u64,
                })
            }
            FUNCTION_TPDO1 => {
                let layout = signal::tpdo_layout(kind);
                let r = Reader::new(layout, frame)?;
                let seq = r.int("seq")? as u8;
                let reading = match kind {
                    ComponentKind::PressureGauge => Reading::Pressure {
                        pressure_pa: r.f("pressure")?,
                        sensor_fault: r.bit("sensor_fault")?,
                    },
                    ComponentKind::FlowMeter => Reading::Flow {
                        flow_m3_s: r.f("flow")?,
                        sensor_fault: r.bit("sensor_fault")?,
                    },
                    ComponentKind::GasMeter => Reading::GasFlow {
                        gas_flow_m3_s: r.f("gas_flow")?,
                        sensor_fault: r.bit("sensor_fault")?,
                    },
                    ComponentKind::LevelTransmitter => Reading::Level {
                        level_m: r.f("level")?,
                        sensor_fault: r.bit("sensor_fault")?,
                    },
                    ComponentKind::StrainGauge => Reading::Mass {
                        mass_kg: r.f("mass")?,
                        sensor_fault: r.bit("sensor_fault")?,
                    },
                    ComponentKind::LevelSwitch => Reading::LevelSwitch {
                        wet: r.bit("wet")?,
                        sensor_fault: r.bit("sensor_fault")?,
                    },
                    ComponentKind::Valve => Reading::ValvePosition(match r.int("position")? {
                        0 => ValvePosition::Closed,
                        1 => ValvePosition::Open,
                        2 => ValvePosition::Moving,
                        _ => ValvePosition::Fault,
                    }),
                    ComponentKind::ControlValve => Reading::ControlValve {
                        setpoint_pa: r.f("setpoint")?,
                        opening_pct: r.f("opening")?,
                    },
                    ComponentKind::Compressor => Reading::Compressor {
                        running: r.bit("running")?,
                        fault: r.bit("fault")?,
                    },
                    ComponentKind::ThrottleValve => Reading::ThrottlePosition {
                        opening_pct: r.f("opening")?,
                    },
                    ComponentKind::TemperatureTransmitter => Reading::Temperature {
                        temperature_c: r.f("temperature")?,
                        sensor_fault: r.bit("sensor_fault")?,
                    },
                    ComponentKind::MotorDrive => Reading::MotorSpeed {
                        speed_rad_s: r.f("speed")?,
                        drive_fault: r.bit("drive_fault")?,
                    },
                    ComponentKind::TorqueTransducer => Reading::Torque {
                        torque_n_m: r.f("torque")?,
                        sensor_fault: r.bit("sensor_fault")?,
                    },
                };
                Ok(Message::Measurement { node, seq, reading })
            }
            FUNCTION_RPDO1 => {
                let layout = signal::rpdo_layout(kind).ok_or(DecodeError::UnknownId(raw_id))?;
                let r = Reader::new(layout, frame)?;
                let command = match kind {
                    ComponentKind::Valve => Command::Valve(if r.bit("command")? {
                        ValveCommand::Open
                    } else {
                        ValveCommand::Close
                    }),
                    ComponentKind::ControlValve => Command::ControlValveSetpoint {
                        pressure_pa: r.f("setpoint")?,
                    },
                    ComponentKind::Compressor => Command::Compressor {
                        run: r.bit("command")?,
                    },
                    ComponentKind::ThrottleValve => Command::ThrottleSetpoint {
                        opening_pct: r.f("opening")?,
                    },
                    ComponentKind::MotorDrive => Command::MotorSpeed {
                        speed_rad_s: r.f("speed")?,
                    },
                    _ => return Err(DecodeError::UnknownId(raw_id)),
                };
                Ok(Message::Command { node, command })
            }
            _ => Err(DecodeError::UnknownId(raw_id)),
        }
    }
}

impl TryFrom<CanFrame> for Message {
    type Error = DecodeError;
    fn try_from(frame: CanFrame) -> Result<Self, DecodeError> {
        Message::try_from(&frame)
    }
}

impl Message {
    /// Decode a frame (same as `Message::try_from(frame)`).
    pub fn decode(frame: &CanFrame) -> Result<Self, DecodeError> {
        Message::try_from(frame)
    }

    /// Encode into a frame. Values are rounded to the signal's resolution.
    pub fn encode(&self) -> Result<CanFrame, EncodeError> {
        match *self {
            Message::Nmt {
                command,
                target_node,
            } => {
                if target_node > 127 {
                    return Err(EncodeError::BadTarget(target_node));
                }
                let mut w = Writer::new(&signal::NMT);
                w.f("command", f64::from(command.raw()))?
                    .f("node", f64::from(target_node))?;
                Ok(w.frame(FUNCTION_NMT))
            }
            Message::Heartbeat { node, state } => {
                let mut w = Writer::new(&signal::HEARTBEAT);
                w.f("nmt_state", f64::from(state.raw()))?;
                Ok(w.frame(FUNCTION_HEARTBEAT + u16::from(node.id())))
            }
            Message::Emergency {
                node,
                error_code,
                error_register,
                manufacturer,
            } => {
                let mut w = Writer::new(&signal::EMERGENCY);
                w.f("error_code", f64::from(error_code))?
                    .f("error_register", f64::from(error_register))?
                    .f("manufacturer", manufacturer as f64)?;
                Ok(w.frame(FUNCTION_EMCY + u16::from(node.id())))
            }
            Message::Measurement { node, seq, reading } => {
                let kind = node.component.kind();
                if reading.kind() != kind {
                    return Err(EncodeError::WrongComponent { node });
                }
                let mut w = Writer::new(signal::tpdo_layout(kind));
                w.f("seq", f64::from(seq))?;
                match reading {
                    Reading::Pressure {
                        pressure_pa,
                        sensor_fault,
                    } => {
                        w.f("pressure", pressure_pa)?
                            .bit("sensor_fault", sensor_fault)?;
                    }
                    Reading::Flow {
                        flow_m3_s,
                        sensor_fault,
                    } => {
                        w.f("flow", flow_m3_s)?.bit("sensor_fault", sensor_fault)?;
                    }
                    Reading::GasFlow {
                        gas_flow_m3_s,
                        sensor_fault,
                    } => {
                        w.f("gas_flow", gas_flow_m3_s)?
                            .bit("sensor_fault", sensor_fault)?;
                    }
                    Reading::Level {
                        level_m,
                        sensor_fault,
                    } => {
                        w.f("level", level_m)?.bit("sensor_fault", sensor_fault)?;
                    }
                    Reading::Mass {
                        mass_kg,
                        sensor_fault,
                    } => {
                        w.f("mass", mass_kg)?.bit("sensor_fault", sensor_fault)?;
                    }
                    Reading::LevelSwitch { wet, sensor_fault } => {
                        w.bit("wet", wet)?.bit("sensor_fault", sensor_fault)?;
                    }
                    Reading::ValvePosition(p) => {
                        let code = match p {
                            ValvePosition::Closed => 0.0,
                            ValvePosition::Open => 1.0,
                            ValvePosition::Moving => 2.0,
                            ValvePosition::Fault => 3.0,
                        };
                        w.f("position", code)?;
                    }
                    Reading::ControlValve {
                        setpoint_pa,
                        opening_pct,
                    } => {
                        w.f("setpoint", setpoint_pa)?.f("opening", opening_pct)?;
                    }
                    Reading::Compressor { running, fault } => {
                        w.bit("running", running)?.bit("fault", fault)?;
                    }
                    Reading::ThrottlePosition { opening_pct } => {
                        w.f("opening", opening_pct)?;
                    }
                    Reading::Temperature {
                        temperature_c,
                        sensor_fault,
                    } => {
                        w.f("temperature", temperature_c)?
                            .bit("sensor_fault", sensor_fault)?;
                    }
                    Reading::MotorSpeed {
                        speed_rad_s,
                        drive_fault,
                    } => {
                        w.f("speed", speed_rad_s)?.bit("drive_fault", drive_fault)?;
                    }
                    Reading::Torque {
                        torque_n_m,
                        sensor_fault,
                    } => {
                        w.f("torque", torque_n_m)?
                            .bit("sensor_fault", sensor_fault)?;
                    }
                }
                Ok(w.frame(FUNCTION_TPDO1 + u16::from(node.id())))
            }
            Message::Command { node, command } => {
                let kind = node.component.kind();
                let layout =
                    signal::rpdo_layout(kind).ok_or(EncodeError::WrongComponent { node })?;
                if command.kind() != kind {
                    return Err(EncodeError::WrongComponent { node });
                }
                let mut w = Writer::new(layout);
                match command {
                    Command::Valve(c) => {
                        w.bit("command", c == ValveCommand::Open)?;
                    }
                    Command::ControlValveSetpoint { pressure_pa } => {
                        w.f("setpoint", pressure_pa)?;
                    }
                    Command::Compressor { run } => {
                        w.bit("command", run)?;
                    }
                    Command::ThrottleSetpoint { opening_pct } => {
                        w.f("opening", opening_pct)?;
                    }
                    Command::MotorSpeed { speed_rad_s } => {
                        w.f("speed", speed_rad_s)?;
                    }
                }
                Ok(w.frame(FUNCTION_RPDO1 + u16::from(node.id())))
            }
        }
    }

    /// The component a message is from or to, if any.
    pub fn node(&self) -> Option<Node> {
        match *self {
            Message::Nmt { .. } => None,
            Message::Heartbeat { node, .. }
            | Message::Emergency { node, .. }
            | Message::Measurement { node, .. }
            | Message::Command { node, .. } => Some(node),
        }
    }
}
