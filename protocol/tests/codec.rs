//! Codec properties: every message round-trips; arbitrary frames never panic.

use rheo_protocol::candump::{format_log, parse_log, LogRecord};
use rheo_protocol::dbc;
use rheo_protocol::signal::{self, ALL_LAYOUTS};
use rheo_protocol::*;
use std::time::Duration;

/// SplitMix64: a tiny seeded generator, so the property test is reproducible.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
}

fn sample_messages() -> Vec<Message> {
    let mut v = vec![Message::Nmt {
        command: NmtCommand::Start,
        target_node: 0,
    }];
    for slot in 0..StationSlot::COUNT {
        let slot = StationSlot::new(slot).unwrap();
        for c in Component::ALL {
            let node = Node::new(slot, c);
            v.push(Message::Heartbeat {
                node,
                state: NmtState::Operational,
            });
            v.push(Message::Emergency {
                node,
                error_code: 0x8130,
                error_register: 0x11,
                manufacturer: 0xAB_CDEF_0123,
            });
            let reading = match c.kind() {
                ComponentKind::PressureGauge => Reading::Pressure {
                    pressure_pa: -1234.5,
                    sensor_fault: true,
                },
                ComponentKind::FlowMeter => Reading::Flow {
                    flow_m3_s: 1.23456e-5,
                    sensor_fault: false,
                },
                ComponentKind::GasMeter => Reading::GasFlow {
                    gas_flow_m3_s: 3.5e-4,
                    sensor_fault: false,
                },
                ComponentKind::LevelTransmitter => Reading::Level {
                    level_m: 0.123456,
                    sensor_fault: false,
                },
                ComponentKind::StrainGauge => Reading::Mass {
                    mass_kg: 0.45678,
                    sensor_fault: false,
                },
                ComponentKind::LevelSwitch => Reading::LevelSwitch {
                    wet: true,
                    sensor_fault: false,
                },
                ComponentKind::Valve => Reading::ValvePosition(ValvePosition::Moving),
                ComponentKind::ControlValve => Reading::ControlValve {
                    setpoint_pa: 40_000.0,
                    opening_pct: 37.25,
                },
                ComponentKind::ThrottleValve => Reading::ThrottlePosition { opening_pct: 42.5 },
                ComponentKind::Compressor => Reading::Compressor {
                    running: true,
                    fault: false,
                },
                ComponentKind::TemperatureTransmitter => Reading::Temperature {
                    temperature_c: -12.345,
                    sensor_fault: true,
                },
                ComponentKind::MotorDrive => Reading::MotorSpeed {
                    speed_rad_s: -12.345_67,
                    drive_fault: true,
                },
                ComponentKind::TorqueTransducer => Reading::Torque {
                    torque_n_m: 1.234_567e-3,
                    sensor_fault: false,
                },
            };
            v.push(Message::Measurement {
                node,
                seq: 201,
                reading,
            });
            let command = match c.kind() {
                ComponentKind::Valve => Some(Command::Valve(ValveCommand::Open)),
                ComponentKind::ControlValve => Some(Command::ControlValveSetpoint {
                    pressure_pa: 12_345.6,
                }),
                ComponentKind::Compressor => Some(Command::Compressor { run: true }),
                ComponentKind::ThrottleValve => {
                    Some(Command::ThrottleSetpoint { opening_pct: 61.0 })
                }
                ComponentKind::MotorDrive => Some(Command::MotorSpeed { speed_rad_s: 62.83 }),
                _ => None,
            };
            if let Some(command) = command {
                v.push(Message::Command { node, command });
            }
        }
    }
    v
}

fn close(a: &Message, b: &Message) -> bool {
    // Values are rounded to the signal resolution; compare the re-encoded bytes.
    a.encode().unwrap() == b.encode().unwrap()
}

#[test]
fn every_message_round_trips() {
    for m in sample_messages() {
        let frame = m.encode().unwrap();
        let back = Message::try_from(&frame).unwrap_or_else(|e| panic!("{m:?}: {e}"));
        assert!(close(&m, &back), "{m:?} -> {back:?}");
        if let Message::Measurement {
            reading: Reading::Level { level_m, .. },
            ..
        } = back
        {
            assert!((level_m - 0.123456).abs() < 1e-9);
        }
    }
}

#[test]
fn arbitrary_frames_decode_or_error_and_never_panic() {
    let mut rng = Rng(7);
    let mut decoded = 0;
    for i in 0..400_000u32 {
        let r = rng.next();
        // Half the frames on our ids, so decoding gets past the id check.
        let id = if i % 2 == 0 {
            (r & 0x7FF) as u16
        } else {
            [0x180u16, 0x200, 0x700, 0x080][(r & 3) as usize] + ((r >> 2) & 0x7F) as u16
        };
        let len = ((r >> 16) % 9) as usize;
        let data = rng.next().to_le_bytes();
        let frame = if (r >> 20) & 63 == 0 {
            CanFrame::remote(CanId::Standard(id), len as u8).unwrap()
        } else {
            CanFrame::new(CanId::Standard(id), &data[..len]).unwrap()
        };
        if let Ok(m) = Message::try_from(&frame) {
            decoded += 1;
            // Whatever decodes re-encodes to the same bytes.
            assert_eq!(m.encode().unwrap(), frame, "{m:?}");
        }
    }
    assert!(
        decoded > 1000,
        "the property test must reach the signal decoders, got {decoded}"
    );
}

#[test]
fn typed_errors_for_bad_frames() {
    let gauge8 = Node::new(StationSlot::new(0).unwrap(), Component::Gauge8);
    let good = Message::Measurement {
        node: gauge8,
        seq: 1,
        reading: Reading::Pressure {
            pressure_pa: 1000.0,
            sensor_fault: false,
        },
    }
    .encode()
    .unwrap();
    // Wrong length.
    let short = CanFrame::new(good.id(), &good.data()[..5]).unwrap();
    assert!(matches!(
        Message::try_from(&short),
        Err(DecodeError::WrongLength {
            expected: 6,
            actual: 5,
            ..
        })
    ));
    // Reserved bits.
    let mut d = good.data().to_vec();
    d[4] |= 0x80;
    let f = CanFrame::new(good.id(), &d).unwrap();
    assert!(matches!(
        Message::try_from(&f),
        Err(DecodeError::ReservedBits { .. })
    ));
    // Out of range: 30 MPa.
    let mut d = good.data().to_vec();
    d[..4].copy_from_slice(&300_000_000i32.to_le_bytes());
    let f = CanFrame::new(good.id(), &d).unwrap();
    assert!(matches!(
        Message::try_from(&f),
        Err(DecodeError::OutOfRange {
            signal: "pressure",
            ..
        })
    ));
    // Unknown id: node 32 (number 0 of slot 1 is no component), and an RPDO
    // to a sensor.
    for id in [0x1A0, 0x208, 0x300] {
        let f = CanFrame::new(CanId::Standard(id), &[0; 6]).unwrap();
        assert!(
            matches!(Message::try_from(&f), Err(DecodeError::UnknownId(_))),
            "{id:#x}"
        );
    }
    // Bad valve command code and bad NMT state.
    let f = CanFrame::new(CanId::Standard(0x206), &[2]).unwrap();
    assert!(matches!(
        Message::try_from(&f),
        Err(DecodeError::OutOfRange { .. })
    ));
    let f = CanFrame::new(CanId::Standard(0x708), &[3]).unwrap();
    assert!(matches!(
        Message::try_from(&f),
        Err(DecodeError::OutOfRange {
            signal: "nmt_state",
            ..
        })
    ));
    // Encoding refuses NaN and readings on the wrong component.
    let m = Message::Measurement {
        node: gauge8,
        seq: 0,
        reading: Reading::Pressure {
            pressure_pa: f64::NAN,
            sensor_fault: false,
        },
    };
    assert!(matches!(m.encode(), Err(EncodeError::OutOfRange { .. })));
    let m = Message::Measurement {
        node: gauge8,
        seq: 0,
        reading: Reading::Mass {
            mass_kg: 1.0,
            sensor_fault: false,
        },
    };
    assert!(matches!(
        m.encode(),
        Err(EncodeError::WrongComponent { .. })
    ));
}

#[test]
fn ranges_cover_a_rig_with_fine_resolution() {
    let p = signal::PRESSURE.signal("pressure");
    assert!(p.max >= 10e6 && p.factor <= 1.0);
    let q = signal::FLOW.signal("flow");
    assert!(q.max >= 0.01 && q.factor <= 1e-7);
    let l = signal::LEVEL.signal("level");
    assert!(l.max >= 2.0 && l.factor <= 1e-5);
    let m = signal::MASS.signal("mass");
    assert!(m.max >= 500.0 && m.factor <= 1e-4);
    // Issue 15: a record's 0.01 °C, over −40 … +200 °C at least.
    let t = signal::TEMPERATURE.signal("temperature");
    assert!(
        t.min <= -40.0 && t.max >= 200.0 && t.factor <= 1e-3,
        "{t:?}"
    );
    assert_eq!(t.unit, "degC");
}

/// Issue 15: TT26 (node 26) and HTT10 (node 30) of every slot carry a
/// temperature to 0.001 °C over −40 … +200 °C, their sensor-fault bit, and
/// refuse what a Pt100 cannot read.
#[test]
fn temperature_transmitters_encode_to_a_thousandth_of_a_degree() {
    assert_eq!(Component::TemperatureTransmitter26.number(), 26);
    assert_eq!(Component::HelicalTemperature10.number(), 30);
    assert_eq!(Component::TemperatureTransmitter26.tag(), "TT26");
    assert_eq!(Component::HelicalTemperature10.tag(), "HTT10");
    assert!(Component::MARSH.contains(&Component::TemperatureTransmitter26));
    assert!(Component::HELICAL.contains(&Component::HelicalTemperature10));
    assert!(!Component::TemperatureTransmitter26.is_actuator());
    let slot1 = StationSlot::new(1).unwrap();
    assert_eq!(
        Node::from_id(62),
        Some(Node::new(slot1, Component::HelicalTemperature10))
    );
    for (component, slot) in [
        (Component::TemperatureTransmitter26, 0u8),
        (Component::HelicalTemperature10, 1),
        (Component::TemperatureTransmitter26, 3),
    ] {
        let node = Node::new(StationSlot::new(slot).unwrap(), component);
        for (temperature_c, sensor_fault) in [
            (-40.0, false),
            (0.0, false),
            (24.987, true),
            (49.999, false),
            (200.0, false),
        ] {
            let frame = Message::Measurement {
                node,
                seq: 9,
                reading: Reading::Temperature {
                    temperature_c,
                    sensor_fault,
                },
            }
            .encode()
            .unwrap();
            assert_eq!(frame.id(), CanId::Standard(0x180 + u16::from(node.id())));
            assert_eq!(frame.len(), 6);
            let Ok(Message::Measurement {
                node: n,
                seq: 9,
                reading:
                    Reading::Temperature {
                        temperature_c: t,
                        sensor_fault: f,
                    },
            }) = Message::try_from(&frame)
            else {
                panic!("{frame:?} does not decode to a temperature");
            };
            assert_eq!((n, f), (node, sensor_fault));
            assert!(
                (t - temperature_c).abs() < 5e-4 + 1e-12,
                "{t} vs {temperature_c}"
            );
        }
        // Neither transmitter takes a command.
        let rpdo = CanFrame::new(CanId::Standard(0x200 + u16::from(node.id())), &[0; 6]).unwrap();
        assert!(matches!(
            Message::try_from(&rpdo),
            Err(DecodeError::UnknownId(_))
        ));
        // 900 °C is past the element's range; NaN never goes out.
        let mut d = Message::Measurement {
            node,
            seq: 0,
            reading: Reading::Temperature {
                temperature_c: 20.0,
                sensor_fault: false,
            },
        }
        .encode()
        .unwrap()
        .data()
        .to_vec();
        d[..4].copy_from_slice(&900_000i32.to_le_bytes());
        let f = CanFrame::new(CanId::Standard(0x180 + u16::from(node.id())), &d).unwrap();
        assert!(matches!(
            Message::try_from(&f),
            Err(DecodeError::OutOfRange {
                signal: "temperature",
                ..
            })
        ));
        let nan = Message::Measurement {
            node,
            seq: 0,
            reading: Reading::Temperature {
                temperature_c: f64::NAN,
                sensor_fault: false,
            },
        };
        assert!(matches!(nan.encode(), Err(EncodeError::OutOfRange { .. })));
        // A temperature is not a pressure gauge's reading, nor the other way.
        let wrong = Message::Measurement {
            node,
            seq: 0,
            reading: Reading::Pressure {
                pressure_pa: 1.0,
                sensor_fault: false,
            },
        };
        assert!(matches!(
            wrong.encode(),
            Err(EncodeError::WrongComponent { .. })
        ));
    }
}

#[test]
fn checked_in_dbc_agrees_with_the_rust_definitions() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/rheo.dbc");
    if std::env::var_os("BLESS").is_some() {
        std::fs::write(path, dbc::render()).unwrap();
    }
    let text = std::fs::read_to_string(path).expect("protocol/rheo.dbc (regenerate with BLESS=1)");
    let parsed = dbc::parse(&text).unwrap();
    let expected = dbc::messages();
    assert_eq!(parsed.len(), expected.len(), "message count");
    for ((id, name, tx, layout), got) in expected.iter().zip(&parsed) {
        assert_eq!(
            (got.id, &got.name, &got.transmitter, got.dlc),
            (*id, name, tx, layout.dlc)
        );
        assert_eq!(got.signals.len(), layout.signals.len(), "{name}");
        for (s, g) in layout.signals.iter().zip(&got.signals) {
            assert_eq!(g.name, s.name, "{name}");
            assert_eq!(
                (g.start_bit, g.len, g.little_endian, g.signed),
                (s.start_bit, s.len, true, s.signed),
                "{name}.{}",
                s.name
            );
            for (a, b) in [
                (g.factor, s.factor),
                (g.offset, s.offset),
                (g.min, s.min),
                (g.max, s.max),
            ] {
                assert!(
                    (a - b).abs() <= 1e-12 * b.abs().max(1.0),
                    "{name}.{}: {a} vs {b}",
                    s.name
                );
            }
            assert_eq!(g.unit, s.unit, "{name}.{}", s.name);
        }
    }
    // Each layout is used by some DBC message, and each DBC message decodes.
    for l in ALL_LAYOUTS {
        assert!(
            expected.iter().any(|m| m.3.name == l.name),
            "{} not in DBC",
            l.name
        );
    }
}

#[test]
fn candump_log_round_trips() {
    let records: Vec<LogRecord> = sample_messages()
        .iter()
        .enumerate()
        .map(|(i, m)| LogRecord {
            timestamp: Duration::new(
                1_765_497_600 + i as u64,
                (i as u32 * 7919) % 1_000_000 * 1000,
            ),
            interface: if i % 2 == 0 {
                "can0".into()
            } else {
                "vcan1".into()
            },
            frame: m.encode().unwrap(),
        })
        .collect();
    let text = format_log(&records);
    assert_eq!(parse_log(&text).unwrap(), records);
    assert_eq!(format_log(&parse_log(&text).unwrap()), text);
}

#[test]
fn dbc_signal_decoding_agrees_with_the_message_decoder() {
    use rheo_protocol::{Component, Message, Node, Reading, StationSlot};
    let node = Node::new(StationSlot::new(0).unwrap(), Component::Gauge8);
    let msg = Message::Measurement {
        node,
        seq: 17,
        reading: Reading::Pressure {
            pressure_pa: 12_345.6,
            sensor_fault: false,
        },
    };
    let frame = msg.encode().unwrap();
    let Ok(Message::Measurement {
        reading: Reading::Pressure { pressure_pa, .. },
        ..
    }) = Message::try_from(&frame)
    else {
        panic!("decodes")
    };
    let (name, signals) = rheo_protocol::dbc::decode_signals(&frame).unwrap();
    assert_eq!(name, "PG8_Pressure");
    let get = |n: &str| signals.iter().find(|s| s.0 == n).unwrap().1;
    assert_eq!(get("pressure"), pressure_pa);
    assert_eq!(get("seq"), 17.0);
    // Slot 1 is outside the DBC.
    let other = Message::Measurement {
        node: Node::new(StationSlot::new(1).unwrap(), Component::Gauge8),
        seq: 0,
        reading: Reading::Pressure {
            pressure_pa: 1.0,
            sensor_fault: false,
        },
    };
    assert!(rheo_protocol::dbc::decode_signals(&other.encode().unwrap()).is_none());
    // Issue 15: the temperature transmitters by their DBC names, in °C.
    for (component, name) in [
        (Component::TemperatureTransmitter26, "TT26_Temperature"),
        (Component::HelicalTemperature10, "HTT10_Temperature"),
    ] {
        let frame = Message::Measurement {
            node: Node::new(StationSlot::new(0).unwrap(), component),
            seq: 3,
            reading: Reading::Temperature {
                temperature_c: 48.125,
                sensor_fault: true,
            },
        }
        .encode()
        .unwrap();
        let (got, signals) = rheo_protocol::dbc::decode_signals(&frame).unwrap();
        assert_eq!(got, name);
        let get = |n: &str| signals.iter().find(|s| s.0 == n).unwrap().1;
        assert!((get("temperature") - 48.125).abs() < 1e-9);
        assert_eq!(get("sensor_fault"), 1.0);
        assert_eq!(get("seq"), 3.0);
    }
}

/// Issue 18: the concentric station's six nodes sit on the ids the other
/// two stations leave free, no two components share an id, and CM1 takes
/// a speed setpoint to 10⁻⁵ rad/s while CT2 reads torque to 10⁻⁸ N·m.
#[test]
fn concentric_nodes_take_the_free_ids_and_carry_speed_and_torque() {
    let ids: Vec<u8> = Component::CONCENTRIC.iter().map(|c| c.number()).collect();
    assert_eq!(ids, [1, 2, 15, 24, 29, 31]);
    let mut all: Vec<u8> = Component::ALL.iter().map(|c| c.number()).collect();
    all.sort_unstable();
    all.dedup();
    assert_eq!(
        all.len(),
        Component::ALL.len(),
        "two components share an id"
    );
    let tags: Vec<&str> = Component::CONCENTRIC.iter().map(|c| c.tag()).collect();
    assert_eq!(tags, ["CM1", "CT2", "CPG3", "CPG4", "CFM5", "CCV6"]);
    assert!(Component::ConcentricMotor1.is_actuator());
    assert!(Component::ConcentricValve6.is_actuator());
    assert!(!Component::ConcentricTorque2.is_actuator());
    let slot2 = StationSlot::new(2).unwrap();
    let node = Node::new(slot2, Component::ConcentricMotor1);
    let cmd = Message::Command {
        node,
        command: Command::MotorSpeed {
            speed_rad_s: 12.345_67,
        },
    };
    let f = cmd.encode().unwrap();
    assert_eq!(f.id(), CanId::Standard(0x200 + 65));
    let Message::Command {
        command: Command::MotorSpeed { speed_rad_s },
        ..
    } = Message::try_from(&f).unwrap()
    else {
        panic!("not a motor command");
    };
    assert!((speed_rad_s - 12.345_67).abs() < 6e-6);
    // A negative speed setpoint is refused at the encoder: the station
    // never turns the cylinder backwards.
    let back = Message::Command {
        node,
        command: Command::MotorSpeed { speed_rad_s: -1.0 },
    };
    assert!(back.encode().is_err());
    let t = Message::Measurement {
        node: Node::new(slot2, Component::ConcentricTorque2),
        seq: 7,
        reading: Reading::Torque {
            torque_n_m: 3.2e-4,
            sensor_fault: false,
        },
    };
    let Message::Measurement {
        reading: Reading::Torque { torque_n_m, .. },
        ..
    } = Message::try_from(&t.encode().unwrap()).unwrap()
    else {
        panic!("not a torque reading");
    };
    assert!((torque_n_m - 3.2e-4).abs() < 1e-8);
}
