//! Any text as `/etc/rheod/rheod.toml` (`rheod check-config`, and start-up):
//! checking never panics; every problem names a key path and a reason; a
//! config that checks clean builds its stations.
#![no_main]

use libfuzzer_sys::fuzz_target;
use rheo_core::config::check;

fuzz_target!(|input: &[u8]| {
    let Ok(text) = std::str::from_utf8(input) else {
        return;
    };
    match check::check(text) {
        Ok(cfg) => {
            for m in &cfg.marsh {
                m.validate()
                    .unwrap_or_else(|e| panic!("checked clean, invalid: {e}"));
            }
            for h in &cfg.helical {
                h.validate()
                    .unwrap_or_else(|e| panic!("checked clean, invalid: {e}"));
            }
        }
        Err(problems) => {
            assert!(!problems.is_empty());
            for p in &problems {
                assert!(!p.key.is_empty() && !p.reason.is_empty(), "{p:?}");
            }
        }
    }
});
