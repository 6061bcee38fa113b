//! Any text as a candump log (`rheod run --replay FILE`): reading never
//! panics, and a log that reads writes back to text that reads the same.
#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::candump;

fuzz_target!(|input: &[u8]| {
    let text = String::from_utf8_lossy(input);
    for line in text.lines() {
        let _ = candump::parse_line(line);
    }
    let Ok(records) = candump::parse_log(&text) else {
        return;
    };
    let written = candump::format_log(&records);
    let back = candump::parse_log(&written)
        .unwrap_or_else(|e| panic!("{written:?} (written from {text:?}) does not read: {e}"));
    assert_eq!(back, records, "{text:?} → {written:?}");
});
