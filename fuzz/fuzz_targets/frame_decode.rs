//! Any classic CAN frame off the bus: decoding never panics, and a frame
//! that decodes re-encodes to a frame that decodes to the same message.
//!
//! Input: byte 0 bit 0 = extended id, bit 1 = remote; bytes 1..5 the id
//! (masked to 11 or 29 bits); byte 5 the length code; the rest the data.
#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::{CanFrame, CanId, Message};

fuzz_target!(|input: &[u8]| {
    if input.len() < 6 {
        return;
    }
    let raw = u32::from_le_bytes([input[1], input[2], input[3], input[4]]);
    let id = if input[0] & 1 == 1 {
        CanId::extended(raw & 0x1FFF_FFFF)
    } else {
        CanId::standard((raw & 0x7FF) as u16)
    };
    let Ok(id) = id else {
        unreachable!("a masked id is in range")
    };
    let len = usize::from(input[5] % 9);
    let data = &input[6..];
    let frame = if input[0] & 2 == 2 {
        CanFrame::remote(id, len as u8)
    } else {
        CanFrame::new(id, &data[..len.min(data.len())])
    };
    let Ok(frame) = frame else {
        unreachable!("length is at most 8")
    };
    let Ok(message) = Message::decode(&frame) else {
        return;
    };
    let again = message
        .encode()
        .unwrap_or_else(|e| panic!("{frame} decoded to {message:?}, which does not encode: {e}"));
    let back = Message::decode(&again)
        .unwrap_or_else(|e| panic!("{frame} → {message:?} → {again}, which does not decode: {e}"));
    assert_eq!(back, message, "{frame} → {again}");
});
