//! SocketCAN error frames (linux/can/error.h) decoded into [`BusState`]s.
//! Pure: the bit layout only, so it is tested without a kernel.

use crate::BusState;

/// `CAN_ERR_CRTL`: controller problems, details in `data[1]`.
const ERR_CRTL: u32 = 0x0000_0004;
/// `CAN_ERR_BUSOFF`.
const ERR_BUSOFF: u32 = 0x0000_0040;
/// `CAN_ERR_RESTARTED`.
const ERR_RESTARTED: u32 = 0x0000_0100;

/// `data[1]` bits under `CAN_ERR_CRTL`.
const CRTL_RX_WARNING: u8 = 0x04;
const CRTL_TX_WARNING: u8 = 0x08;
const CRTL_RX_PASSIVE: u8 = 0x10;
const CRTL_TX_PASSIVE: u8 = 0x20;
const CRTL_ACTIVE: u8 = 0x40;

/// The states an error frame reports, most severe first. `error_bits` is the
/// error class from the frame's id word (without `CAN_ERR_FLAG`), `data` its
/// payload; short payloads are read as zeros. Classes that say nothing about
/// the bus's state (lost arbitration, protocol violations, transceiver
/// details, missing ACK) give no state: the caller counts them.
pub fn decode_error_frame(error_bits: u32, data: &[u8]) -> Vec<BusState> {
    let mut states = Vec::new();
    if error_bits & ERR_BUSOFF != 0 {
        states.push(BusState::BusOff);
    }
    if error_bits & ERR_CRTL != 0 {
        let d1 = data.get(1).copied().unwrap_or(0);
        if d1 & (CRTL_RX_PASSIVE | CRTL_TX_PASSIVE) != 0 {
            states.push(BusState::ErrorPassive);
        } else if d1 & (CRTL_RX_WARNING | CRTL_TX_WARNING) != 0 {
            states.push(BusState::ErrorWarning);
        }
        if d1 & CRTL_ACTIVE != 0 {
            states.push(BusState::ErrorActive);
        }
    }
    if error_bits & ERR_RESTARTED != 0 {
        states.push(BusState::Restarted);
    }
    states
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decodes_the_states_of_linux_can_error_h() {
        assert_eq!(decode_error_frame(0x40, &[0; 8]), vec![BusState::BusOff]);
        assert_eq!(decode_error_frame(0x100, &[]), vec![BusState::Restarted]);
        assert_eq!(
            decode_error_frame(0x04, &[0, 0x20, 0, 0, 0, 0, 0, 0]),
            vec![BusState::ErrorPassive]
        );
        assert_eq!(
            decode_error_frame(0x04, &[0, 0x08]),
            vec![BusState::ErrorWarning]
        );
        assert_eq!(
            decode_error_frame(0x04, &[0, 0x40]),
            vec![BusState::ErrorActive]
        );
        // Lost arbitration (0x02) and protocol violation (0x08): no state.
        assert!(decode_error_frame(0x0A, &[0; 8]).is_empty());
        // A controller-problem frame with no payload does not panic.
        assert!(decode_error_frame(0x04, &[]).is_empty());
    }
}
