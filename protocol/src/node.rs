//! Node addressing: which instrument of Fig. 2.1 a node id stands for.

use std::fmt;

/// NMT function code (`0x000`).
pub const FUNCTION_NMT: u16 = 0x000;
/// Emergency function code (`0x080 + node`).
pub const FUNCTION_EMCY: u16 = 0x080;
/// Transmit PDO 1 function code (`0x180 + node`): measurements and feedback.
pub const FUNCTION_TPDO1: u16 = 0x180;
/// Receive PDO 1 function code (`0x200 + node`): commands to actuators.
pub const FUNCTION_RPDO1: u16 = 0x200;
/// Heartbeat function code (`0x700 + node`).
pub const FUNCTION_HEARTBEAT: u16 = 0x700;

/// The instruments and actuators of report Fig. 2.1, by the report's numbers.
///
/// The discriminant is the report's component number and the node id within a
/// station slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Component {
    /// 3: gas meter, gas separated by separator 2 (reported only).
    GasMeter3 = 3,
    /// 4: control valve, gas-line pressure.
    ControlValve4 = 4,
    /// 5: pressure gauge on the separator's gas outlet, upstream of control
    /// valve 4: it reads the line pressure at the tee.
    Gauge5 = 5,
    /// 6: electric valve, branch inlet (fill).
    ValveEv6 = 6,
    /// 7: control valve setting the driving pressure of the fill.
    ControlValve7 = 7,
    /// 8: pressure gauge at the upstream end of the measuring tube.
    Gauge8 = 8,
    /// 9: flow meter, volumetric flow of the fill.
    FlowMeter9 = 9,
    /// 10: electric valve, second fill valve after flow meter 9.
    ValveEv10 = 10,
    /// 11: pressure gauge at the downstream end of the tube (tank inlet).
    Gauge11 = 11,
    /// 12: compressor pressurising the tank for the return.
    Compressor12 = 12,
    /// 13: electric valve on the compressor line.
    ValveEv13 = 13,
    /// 14: level transmitter, continuous tank level.
    LevelTransmitter14 = 14,
    /// 16: deflation valve venting the tank to atmosphere.
    DeflationValve16 = 16,
    /// 17: high level sensor, ends the fill.
    LevelSensorHigh17 = 17,
    /// 18: low level sensor, ends the return.
    LevelSensorLow18 = 18,
    /// 19: strain gauge weighing the tank contents.
    StrainGauge19 = 19,
    /// 20: pressure gauge, tank headspace.
    Gauge20 = 20,
    /// 21: electric valve, return line to the main pipeline.
    ValveEv21 = 21,
    /// Helical station (Fig. 2.9) gauge 2, inlet of channel 4 (node 20 + 2).
    HelicalGauge2 = 22,
    /// Helical station flow meter 3 (node 20 + 3).
    HelicalFlowMeter3 = 23,
    /// Helical station gauge 5, between channels 4 and 6 (node 20 + 5).
    HelicalGauge5 = 25,
    /// Helical station gauge 7, outlet of channel 6 (node 20 + 7).
    HelicalGauge7 = 27,
    /// Helical station control valve 8 at the outlet, sets the flow (node 20 + 8).
    HelicalValve8 = 28,
    /// Temperature transmitter 26 of the Marsh station: a Pt100 in a
    /// thermowell at the tube inlet, beside gauge 8 (issue 15). Not one of
    /// the station's required instruments.
    TemperatureTransmitter26 = 26,
    /// Helical station temperature transmitter 10 at the inlet of channel 4,
    /// beside gauge 2 (node 20 + 10). Not a required instrument.
    HelicalTemperature10 = 30,
    /// Concentric station (report Fig. 2.2/2.3) motor drive CM1: speed
    /// setpoint in, speed feedback out (node 1 of the slot).
    ConcentricMotor1 = 1,
    /// Concentric station torque transducer CT2 on the inner cylinder's
    /// shaft (node 2).
    ConcentricTorque2 = 2,
    /// Concentric station gauge CPG3 at the lower (inlet) tap of the gap
    /// (node 15).
    ConcentricGauge3 = 15,
    /// Concentric station gauge CPG4 at the upper (outlet) tap (node 24).
    ConcentricGauge4 = 24,
    /// Concentric station flow meter CFM5, the axial flow (node 29).
    ConcentricFlowMeter5 = 29,
    /// Concentric station control valve CCV6 at the outlet: sets the axial
    /// flow, shut for the speed sweep (node 31).
    ConcentricValve6 = 31,
}

/// What sort of device a component is; decides its PDO layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ComponentKind {
    /// Pressure gauges 5, 8, 11, 20.
    PressureGauge,
    /// Flow meter 9.
    FlowMeter,
    /// Gas meter 3.
    GasMeter,
    /// Level transmitter 14.
    LevelTransmitter,
    /// Level sensors (switches) 17, 18.
    LevelSwitch,
    /// Strain gauge 19.
    StrainGauge,
    /// On/off electric valves 6, 10, 13, 16, 21.
    Valve,
    /// Control valves 4, 7 (pressure setpoint).
    ControlValve,
    /// Compressor 12.
    Compressor,
    /// Helical control valve 8 and concentric CCV6: opening setpoint.
    ThrottleValve,
    /// Temperature transmitters TT26 and HTT10.
    TemperatureTransmitter,
    /// Concentric motor drive CM1: speed setpoint and feedback.
    MotorDrive,
    /// Concentric torque transducer CT2.
    TorqueTransducer,
}

impl Component {
    /// Every component on the bus: the Marsh station's, the helical one's,
    /// then the concentric one's.
    pub const ALL: [Component; 31] = [
        Component::GasMeter3,
        Component::ControlValve4,
        Component::Gauge5,
        Component::ValveEv6,
        Component::ControlValve7,
        Component::Gauge8,
        Component::FlowMeter9,
        Component::ValveEv10,
        Component::Gauge11,
        Component::Compressor12,
        Component::ValveEv13,
        Component::LevelTransmitter14,
        Component::DeflationValve16,
        Component::LevelSensorHigh17,
        Component::LevelSensorLow18,
        Component::StrainGauge19,
        Component::Gauge20,
        Component::ValveEv21,
        Component::TemperatureTransmitter26,
        Component::HelicalGauge2,
        Component::HelicalFlowMeter3,
        Component::HelicalGauge5,
        Component::HelicalGauge7,
        Component::HelicalValve8,
        Component::HelicalTemperature10,
        Component::ConcentricMotor1,
        Component::ConcentricTorque2,
        Component::ConcentricGauge3,
        Component::ConcentricGauge4,
        Component::ConcentricFlowMeter5,
        Component::ConcentricValve6,
    ];

    /// The concentric-cylinder station's components (report Fig. 2.2/2.3),
    /// on the six node ids the other two stations leave free in a slot (1,
    /// 2, 15, 24, 29, 31). Every one is required; there is no id left for a
    /// temperature transmitter.
    pub const CONCENTRIC: [Component; 6] = [
        Component::ConcentricMotor1,
        Component::ConcentricTorque2,
        Component::ConcentricGauge3,
        Component::ConcentricGauge4,
        Component::ConcentricFlowMeter5,
        Component::ConcentricValve6,
    ];

    /// The helical-channel station's components (Fig. 2.9), node `20 + number`,
    /// with its temperature transmitter last (an optional instrument: a
    /// station must not require every node of this list).
    pub const HELICAL: [Component; 6] = [
        Component::HelicalGauge2,
        Component::HelicalFlowMeter3,
        Component::HelicalGauge5,
        Component::HelicalGauge7,
        Component::HelicalValve8,
        Component::HelicalTemperature10,
    ];

    /// The Marsh-funnel station's components (Fig. 2.1), in report order,
    /// with temperature transmitter 26 last (an optional instrument: a
    /// station must not require every node of this list).
    pub const MARSH: [Component; 19] = [
        Component::GasMeter3,
        Component::ControlValve4,
        Component::Gauge5,
        Component::ValveEv6,
        Component::ControlValve7,
        Component::Gauge8,
        Component::FlowMeter9,
        Component::ValveEv10,
        Component::Gauge11,
        Component::Compressor12,
        Component::ValveEv13,
        Component::LevelTransmitter14,
        Component::DeflationValve16,
        Component::LevelSensorHigh17,
        Component::LevelSensorLow18,
        Component::StrainGauge19,
        Component::Gauge20,
        Component::ValveEv21,
        Component::TemperatureTransmitter26,
    ];

    /// The on/off valves of the cycle.
    pub const VALVES: [Component; 5] = [
        Component::ValveEv6,
        Component::ValveEv10,
        Component::ValveEv13,
        Component::DeflationValve16,
        Component::ValveEv21,
    ];

    /// The node number within a slot: the Fig. 2.1 number for the Marsh
    /// station, 20 + the Fig. 2.9 number for the helical station (26 and
    /// 30 for the temperature transmitters, which the report lacks), and
    /// the free ids 1, 2, 15, 24, 29, 31 for the concentric station (its
    /// tags CM1 … CCV6 number its own table, docs/concentric.md).
    pub fn number(self) -> u8 {
        self as u8
    }

    /// The component with that report number, if it is on the bus.
    pub fn from_number(n: u8) -> Option<Self> {
        Component::ALL.iter().copied().find(|c| c.number() == n)
    }

    /// The device sort.
    pub fn kind(self) -> ComponentKind {
        use Component::*;
        match self {
            GasMeter3 => ComponentKind::GasMeter,
            ControlValve4 | ControlValve7 => ComponentKind::ControlValve,
            Gauge5 | Gauge8 | Gauge11 | Gauge20 => ComponentKind::PressureGauge,
            ValveEv6 | ValveEv10 | ValveEv13 | DeflationValve16 | ValveEv21 => ComponentKind::Valve,
            FlowMeter9 => ComponentKind::FlowMeter,
            Compressor12 => ComponentKind::Compressor,
            LevelTransmitter14 => ComponentKind::LevelTransmitter,
            LevelSensorHigh17 | LevelSensorLow18 => ComponentKind::LevelSwitch,
            StrainGauge19 => ComponentKind::StrainGauge,
            HelicalGauge2 | HelicalGauge5 | HelicalGauge7 => ComponentKind::PressureGauge,
            HelicalFlowMeter3 => ComponentKind::FlowMeter,
            HelicalValve8 => ComponentKind::ThrottleValve,
            TemperatureTransmitter26 | HelicalTemperature10 => {
                ComponentKind::TemperatureTransmitter
            }
            ConcentricMotor1 => ComponentKind::MotorDrive,
            ConcentricTorque2 => ComponentKind::TorqueTransducer,
            ConcentricGauge3 | ConcentricGauge4 => ComponentKind::PressureGauge,
            ConcentricFlowMeter5 => ComponentKind::FlowMeter,
            ConcentricValve6 => ComponentKind::ThrottleValve,
        }
    }

    /// A short name with the report number, as in the DBC: `PG8`, `EV21`, `LS17`.
    pub fn tag(self) -> &'static str {
        use Component::*;
        match self {
            GasMeter3 => "GM3",
            ControlValve4 => "CV4",
            Gauge5 => "PG5",
            ValveEv6 => "EV6",
            ControlValve7 => "CV7",
            Gauge8 => "PG8",
            FlowMeter9 => "FM9",
            ValveEv10 => "EV10",
            Gauge11 => "PG11",
            Compressor12 => "CP12",
            ValveEv13 => "EV13",
            LevelTransmitter14 => "LT14",
            DeflationValve16 => "DV16",
            LevelSensorHigh17 => "LS17",
            LevelSensorLow18 => "LS18",
            StrainGauge19 => "SG19",
            Gauge20 => "PG20",
            ValveEv21 => "EV21",
            HelicalGauge2 => "HPG2",
            HelicalFlowMeter3 => "HFM3",
            HelicalGauge5 => "HPG5",
            HelicalGauge7 => "HPG7",
            HelicalValve8 => "HCV8",
            TemperatureTransmitter26 => "TT26",
            HelicalTemperature10 => "HTT10",
            ConcentricMotor1 => "CM1",
            ConcentricTorque2 => "CT2",
            ConcentricGauge3 => "CPG3",
            ConcentricGauge4 => "CPG4",
            ConcentricFlowMeter5 => "CFM5",
            ConcentricValve6 => "CCV6",
        }
    }

    /// True for devices that take commands (valves, control valves, compressor).
    pub fn is_actuator(self) -> bool {
        matches!(
            self.kind(),
            ComponentKind::Valve
                | ComponentKind::ControlValve
                | ComponentKind::Compressor
                | ComponentKind::ThrottleValve
                | ComponentKind::MotorDrive
        )
    }
}

impl fmt::Display for Component {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.tag())
    }
}

/// One of the four station slots on a bus: node id = `32 · slot + component`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct StationSlot(u8);

impl StationSlot {
    /// Number of slots one bus carries.
    pub const COUNT: u8 = 4;

    /// A checked slot (`0..4`).
    pub fn new(slot: u8) -> Option<Self> {
        (slot < Self::COUNT).then_some(StationSlot(slot))
    }

    /// The slot number.
    pub fn get(self) -> u8 {
        self.0
    }
}

impl fmt::Display for StationSlot {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// A node on the bus: a component of the station in a slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Node {
    /// The station the node belongs to.
    pub slot: StationSlot,
    /// Which instrument of Fig. 2.1 it is.
    pub component: Component,
}

impl Node {
    /// The node of `component` in `slot`.
    pub fn new(slot: StationSlot, component: Component) -> Self {
        Node { slot, component }
    }

    /// The CANopen node id, `1..=127`.
    pub fn id(self) -> u8 {
        self.slot.0 * 32 + self.component.number()
    }

    /// The node for a CANopen node id, if one of ours.
    pub fn from_id(id: u8) -> Option<Self> {
        if id > 127 {
            return None;
        }
        let slot = StationSlot::new(id / 32)?;
        let component = Component::from_number(id % 32)?;
        Some(Node { slot, component })
    }
}

impl fmt::Display for Node {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}@slot{}", self.component, self.slot)
    }
}
