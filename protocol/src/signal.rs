//! Signal layouts: the one table that both the codec and the DBC test read.
//!
//! Every payload is little-endian (Intel, DBC `@1`) fixed point:
//! `physical = raw · factor + offset`. A decoded value outside `[min, max]` is
//! refused, and so is any bit that no signal of the layout covers (reserved bits
//! must be zero). The encoder and decoder in [`crate::Message`] go through
//! [`Layout::get`]/[`Layout::put`], so what the DBC says is what the code does.

use crate::node::{
    ComponentKind, FUNCTION_EMCY, FUNCTION_HEARTBEAT, FUNCTION_NMT, FUNCTION_RPDO1, FUNCTION_TPDO1,
};

/// One signal of a message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SignalDef {
    /// Signal name as in the DBC.
    pub name: &'static str,
    /// First bit, counted from bit 0 of byte 0 (Intel order).
    pub start_bit: u8,
    /// Length in bits (1..=40).
    pub len: u8,
    /// Two's-complement signed raw value.
    pub signed: bool,
    /// Physical value per raw count.
    pub factor: f64,
    /// Physical value at raw 0.
    pub offset: f64,
    /// Smallest valid physical value.
    pub min: f64,
    /// Largest valid physical value.
    pub max: f64,
    /// Unit of the physical value.
    pub unit: &'static str,
}

/// The payload layout of one sort of message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Layout {
    /// Message name suffix in the DBC (`PG8_Pressure`).
    pub name: &'static str,
    /// CiA 301 function code.
    pub function: u16,
    /// Data length code: frames of any other length are refused.
    pub dlc: u8,
    /// The signals, by start bit.
    pub signals: &'static [SignalDef],
}

#[allow(clippy::too_many_arguments)] // a table row: one argument per DBC column
const fn sig(
    name: &'static str,
    start_bit: u8,
    len: u8,
    signed: bool,
    factor: f64,
    min: f64,
    max: f64,
    unit: &'static str,
) -> SignalDef {
    SignalDef {
        name,
        start_bit,
        len,
        signed,
        factor,
        offset: 0.0,
        min,
        max,
        unit,
    }
}

const fn flag(name: &'static str, start_bit: u8) -> SignalDef {
    sig(name, start_bit, 1, false, 1.0, 0.0, 1.0, "")
}

const fn seq(start_bit: u8) -> SignalDef {
    sig("seq", start_bit, 8, false, 1.0, 0.0, 255.0, "")
}

/// Pressure gauges 5, 8, 11, 20: gauge pressure in 0.1 Pa, −100 kPa … 25 MPa.
pub const PRESSURE: Layout = Layout {
    name: "Pressure",
    function: FUNCTION_TPDO1,
    dlc: 6,
    signals: &[
        sig("pressure", 0, 32, true, 0.1, -100_000.0, 25_000_000.0, "Pa"),
        flag("sensor_fault", 32),
        seq(40),
    ],
};

/// Flow meters 9 and HFM3: volumetric flow in 10⁻¹⁰ m³/s (0.1 µL/s),
/// ±0.05 m³/s. The count is finer than the meters' own resolution (1 µL/s):
/// at 10⁻⁸ m³/s, as it was, the helical channel's lowest flows (0.2 mL/s)
/// were 20 counts, and their averaged readings kept a quantisation bias of
/// up to 2 % that biased the fitted yield stress (the meter's noise, one or
/// two µL/s, is too little dither for a count of 10 µL/s).
pub const FLOW: Layout = Layout {
    name: "Flow",
    function: FUNCTION_TPDO1,
    dlc: 6,
    signals: &[
        sig("flow", 0, 32, true, 1e-10, -0.05, 0.05, "m3/s"),
        flag("sensor_fault", 32),
        seq(40),
    ],
};

/// Gas meter 3: separated gas flow at standard conditions, 10⁻⁸ m³/s, 0 … 1 m³/s.
pub const GAS_FLOW: Layout = Layout {
    name: "GasFlow",
    function: FUNCTION_TPDO1,
    dlc: 6,
    signals: &[
        sig("gas_flow", 0, 32, true, 1e-8, 0.0, 1.0, "m3/s"),
        flag("sensor_fault", 32),
        seq(40),
    ],
};

/// Level transmitter 14: level above the tank floor in µm, −0.1 … 3 m.
pub const LEVEL: Layout = Layout {
    name: "Level",
    function: FUNCTION_TPDO1,
    dlc: 6,
    signals: &[
        sig("level", 0, 32, true, 1e-6, -0.1, 3.0, "m"),
        flag("sensor_fault", 32),
        seq(40),
    ],
};

/// Strain gauge 19: net mass of the tank contents in 10 mg, −100 … 1000 kg.
pub const MASS: Layout = Layout {
    name: "Mass",
    function: FUNCTION_TPDO1,
    dlc: 6,
    signals: &[
        sig("mass", 0, 32, true, 1e-5, -100.0, 1000.0, "kg"),
        flag("sensor_fault", 32),
        seq(40),
    ],
};

/// Temperature transmitters TT26, HTT10: fluid temperature in m°C (0.001 °C),
/// −200 … +850 °C (the Pt100 range of IEC 60751). The count is ten times
/// finer than the 0.01 °C a record reports, so averaging does not inherit a
/// quantisation step.
pub const TEMPERATURE: Layout = Layout {
    name: "Temperature",
    function: FUNCTION_TPDO1,
    dlc: 6,
    signals: &[
        sig("temperature", 0, 32, true, 0.001, -200.0, 850.0, "degC"),
        flag("sensor_fault", 32),
        seq(40),
    ],
};

/// Level sensors 17, 18: wet (fluid at the sensor) or dry.
pub const LEVEL_SWITCH: Layout = Layout {
    name: "LevelSwitch",
    function: FUNCTION_TPDO1,
    dlc: 2,
    signals: &[flag("wet", 0), flag("sensor_fault", 1), seq(8)],
};

/// Valves 6, 10, 13, 16, 21: position feedback, 0 closed, 1 open, 2 moving, 3 fault.
pub const VALVE_POSITION: Layout = Layout {
    name: "ValvePosition",
    function: FUNCTION_TPDO1,
    dlc: 2,
    signals: &[sig("position", 0, 2, false, 1.0, 0.0, 3.0, ""), seq(8)],
};

/// Control valves 4, 7: setpoint in force (0.1 Pa) and opening (0.01 %).
pub const CONTROL_VALVE_FEEDBACK: Layout = Layout {
    name: "ControlValveFeedback",
    function: FUNCTION_TPDO1,
    dlc: 7,
    signals: &[
        sig("setpoint", 0, 32, true, 0.1, 0.0, 25_000_000.0, "Pa"),
        sig("opening", 32, 16, false, 0.01, 0.0, 100.0, "%"),
        seq(48),
    ],
};

/// Compressor 12: running and fault bits.
pub const COMPRESSOR_STATUS: Layout = Layout {
    name: "CompressorStatus",
    function: FUNCTION_TPDO1,
    dlc: 2,
    signals: &[flag("running", 0), flag("fault", 1), seq(8)],
};

/// Helical control valve 8 and concentric CCV6: opening in 0.01 %.
pub const THROTTLE_POSITION: Layout = Layout {
    name: "ThrottlePosition",
    function: FUNCTION_TPDO1,
    dlc: 3,
    signals: &[sig("opening", 0, 16, false, 0.01, 0.0, 100.0, "%"), seq(16)],
};

/// Opening setpoint to helical control valve 8, 0.01 %.
pub const THROTTLE_SETPOINT: Layout = Layout {
    name: "ThrottleSetpoint",
    function: FUNCTION_RPDO1,
    dlc: 2,
    signals: &[sig("opening", 0, 16, false, 0.01, 0.0, 100.0, "%")],
};

/// Concentric motor drive CM1: the inner cylinder's speed in 10⁻⁵ rad/s
/// (±200 rad/s, about ±1900 rpm), and the drive's own fault bit (overload,
/// a blocked rotor).
pub const MOTOR_FEEDBACK: Layout = Layout {
    name: "MotorFeedback",
    function: FUNCTION_TPDO1,
    dlc: 6,
    signals: &[
        sig("speed", 0, 32, true, 1e-5, -200.0, 200.0, "rad/s"),
        flag("drive_fault", 32),
        seq(40),
    ],
};

/// Speed setpoint to motor drive CM1, 10⁻⁵ rad/s, 0 … 200 rad/s (0 stops
/// the motor: its safe state).
pub const MOTOR_SETPOINT: Layout = Layout {
    name: "MotorSetpoint",
    function: FUNCTION_RPDO1,
    dlc: 4,
    signals: &[sig("speed", 0, 32, true, 1e-5, 0.0, 200.0, "rad/s")],
};

/// Concentric torque transducer CT2: torque on the inner shaft in 10⁻⁸ N·m
/// (±20 N·m). The count is finer than the transducer: a thin mud's torque
/// at the lowest speed is a few 10⁻⁴ N·m.
pub const TORQUE: Layout = Layout {
    name: "Torque",
    function: FUNCTION_TPDO1,
    dlc: 6,
    signals: &[
        sig("torque", 0, 32, true, 1e-8, -20.0, 20.0, "N.m"),
        flag("sensor_fault", 32),
        seq(40),
    ],
};

/// Command to an on/off valve: 0 close, 1 open.
pub const VALVE_COMMAND: Layout = Layout {
    name: "ValveCommand",
    function: FUNCTION_RPDO1,
    dlc: 1,
    signals: &[sig("command", 0, 8, false, 1.0, 0.0, 1.0, "")],
};

/// Setpoint to a control valve: downstream gauge pressure in 0.1 Pa.
pub const CONTROL_VALVE_SETPOINT: Layout = Layout {
    name: "ControlValveSetpoint",
    function: FUNCTION_RPDO1,
    dlc: 4,
    signals: &[sig("setpoint", 0, 32, true, 0.1, 0.0, 25_000_000.0, "Pa")],
};

/// Command to compressor 12: 0 stop, 1 run.
pub const COMPRESSOR_COMMAND: Layout = Layout {
    name: "CompressorCommand",
    function: FUNCTION_RPDO1,
    dlc: 1,
    signals: &[sig("command", 0, 8, false, 1.0, 0.0, 1.0, "")],
};

/// Heartbeat: NMT state (0 boot-up, 4 stopped, 5 operational, 127 pre-operational).
pub const HEARTBEAT: Layout = Layout {
    name: "Heartbeat",
    function: FUNCTION_HEARTBEAT,
    dlc: 1,
    signals: &[sig("nmt_state", 0, 7, false, 1.0, 0.0, 127.0, "")],
};

/// Emergency: CiA 301 error code, error register, manufacturer bytes.
pub const EMERGENCY: Layout = Layout {
    name: "Emergency",
    function: FUNCTION_EMCY,
    dlc: 8,
    signals: &[
        sig("error_code", 0, 16, false, 1.0, 0.0, 65535.0, ""),
        sig("error_register", 16, 8, false, 1.0, 0.0, 255.0, ""),
        sig(
            "manufacturer",
            24,
            40,
            false,
            1.0,
            0.0,
            1_099_511_627_775.0,
            "",
        ),
    ],
};

/// NMT command: command specifier and target node (0 = all).
pub const NMT: Layout = Layout {
    name: "Nmt",
    function: FUNCTION_NMT,
    dlc: 2,
    signals: &[
        sig("command", 0, 8, false, 1.0, 1.0, 130.0, ""),
        sig("node", 8, 7, false, 1.0, 0.0, 127.0, ""),
    ],
};

/// The TPDO1 layout a component sends.
pub fn tpdo_layout(kind: ComponentKind) -> &'static Layout {
    match kind {
        ComponentKind::PressureGauge => &PRESSURE,
        ComponentKind::FlowMeter => &FLOW,
        ComponentKind::GasMeter => &GAS_FLOW,
        ComponentKind::LevelTransmitter => &LEVEL,
        ComponentKind::StrainGauge => &MASS,
        ComponentKind::LevelSwitch => &LEVEL_SWITCH,
        ComponentKind::Valve => &VALVE_POSITION,
        ComponentKind::ControlValve => &CONTROL_VALVE_FEEDBACK,
        ComponentKind::Compressor => &COMPRESSOR_STATUS,
        ComponentKind::ThrottleValve => &THROTTLE_POSITION,
        ComponentKind::TemperatureTransmitter => &TEMPERATURE,
        ComponentKind::MotorDrive => &MOTOR_FEEDBACK,
        ComponentKind::TorqueTransducer => &TORQUE,
    }
}

/// The RPDO1 layout an actuator takes; `None` for sensors.
pub fn rpdo_layout(kind: ComponentKind) -> Option<&'static Layout> {
    match kind {
        ComponentKind::Valve => Some(&VALVE_COMMAND),
        ComponentKind::ControlValve => Some(&CONTROL_VALVE_SETPOINT),
        ComponentKind::Compressor => Some(&COMPRESSOR_COMMAND),
        ComponentKind::ThrottleValve => Some(&THROTTLE_SETPOINT),
        ComponentKind::MotorDrive => Some(&MOTOR_SETPOINT),
        _ => None,
    }
}

/// A decoded value outside its signal's range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeError {
    /// Signal name.
    pub signal: &'static str,
    /// The physical value that was refused.
    pub value: f64,
}

impl SignalDef {
    fn mask(&self) -> u64 {
        if self.len >= 64 {
            u64::MAX
        } else {
            ((1u64 << self.len) - 1) << self.start_bit
        }
    }

    /// Raw integer of this signal in a little-endian 64-bit payload word.
    pub fn raw(&self, word: u64) -> i64 {
        let bits = (word & self.mask()) >> self.start_bit;
        if self.signed && self.len < 64 && bits & (1u64 << (self.len - 1)) != 0 {
            (bits | !((1u64 << self.len) - 1)) as i64
        } else {
            bits as i64
        }
    }

    /// Physical value, checked against `[min, max]`.
    pub fn physical(&self, word: u64) -> Result<f64, RangeError> {
        let value = self.raw(word) as f64 * self.factor + self.offset;
        // The tolerance admits the last raw count inside a limit that is not a
        // whole multiple of the factor.
        let slack = self.factor.abs() * 0.5;
        if value < self.min - slack || value > self.max + slack {
            return Err(RangeError {
                signal: self.name,
                value,
            });
        }
        Ok(value)
    }

    /// Raw count for a physical value; `None` when it is NaN or outside the range.
    pub fn to_raw(&self, value: f64) -> Option<i64> {
        if !value.is_finite() || value < self.min || value > self.max {
            return None;
        }
        Some(((value - self.offset) / self.factor).round() as i64)
    }

    /// Write a raw count into the payload word.
    pub fn put_raw(&self, word: &mut u64, raw: i64) {
        let mask = self.mask();
        *word = (*word & !mask) | (((raw as u64) << self.start_bit) & mask);
    }
}

impl Layout {
    /// Bits that no signal covers, within the DLC.
    pub fn reserved_mask(&self) -> u64 {
        let used = self.signals.iter().fold(0u64, |m, s| m | s.mask());
        let dlc_bits = u32::from(self.dlc) * 8;
        let in_dlc = if dlc_bits >= 64 {
            u64::MAX
        } else {
            (1u64 << dlc_bits) - 1
        };
        in_dlc & !used
    }

    /// The signal called `name`. Layout names are fixed at compile time; a
    /// missing one is a programming error caught by the unit tests.
    pub fn signal(&self, name: &str) -> &SignalDef {
        self.signals
            .iter()
            .find(|s| s.name == name)
            .unwrap_or_else(|| panic!("layout {} has no signal {name}", self.name))
    }

    /// Physical value of signal `name`.
    pub fn get(&self, word: u64, name: &str) -> Result<f64, RangeError> {
        self.signal(name).physical(word)
    }

    /// Encode `value` into signal `name`; `None` when out of range.
    pub fn put(&self, word: &mut u64, name: &str, value: f64) -> Option<()> {
        let s = self.signal(name);
        let raw = s.to_raw(value)?;
        s.put_raw(word, raw);
        Some(())
    }
}

/// Every layout, for the DBC and its test.
pub const ALL_LAYOUTS: [&Layout; 21] = [
    &MOTOR_FEEDBACK,
    &MOTOR_SETPOINT,
    &TORQUE,
    &THROTTLE_POSITION,
    &THROTTLE_SETPOINT,
    &PRESSURE,
    &FLOW,
    &GAS_FLOW,
    &LEVEL,
    &MASS,
    &TEMPERATURE,
    &LEVEL_SWITCH,
    &VALVE_POSITION,
    &CONTROL_VALVE_FEEDBACK,
    &COMPRESSOR_STATUS,
    &VALVE_COMMAND,
    &CONTROL_VALVE_SETPOINT,
    &COMPRESSOR_COMMAND,
    &HEARTBEAT,
    &EMERGENCY,
    &NMT,
];

/// Payload bytes as the little-endian word the signal accessors read.
pub fn word_of(data: &[u8]) -> u64 {
    let mut buf = [0u8; 8];
    let n = data.len().min(8);
    buf[..n].copy_from_slice(&data[..n]);
    u64::from_le_bytes(buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_named_signal_exists_and_layouts_fit_their_dlc() {
        for l in ALL_LAYOUTS {
            for s in l.signals {
                assert!(
                    u32::from(s.start_bit) + u32::from(s.len) <= u32::from(l.dlc) * 8,
                    "{}.{}",
                    l.name,
                    s.name
                );
                // The range must be representable in the raw field.
                let raw_max = if s.signed {
                    (1i64 << (s.len - 1)) - 1
                } else {
                    (1i64 << s.len) - 1
                };
                assert!(
                    s.max <= raw_max as f64 * s.factor + s.offset + 1e-9,
                    "{}.{}",
                    l.name,
                    s.name
                );
            }
        }
    }

    #[test]
    fn signed_round_trip() {
        let s = PRESSURE.signal("pressure");
        let mut w = 0;
        s.put_raw(&mut w, -12345);
        assert_eq!(s.raw(w), -12345);
        assert_eq!(w >> 32, 0, "sign bits must not spill past the signal");
    }
}
