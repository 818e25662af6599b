//! PNG frames (first frames from video generators, previews).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let _ = sim_workers::preview::decode_png(bytes);
});
