//! MCAP episodes as workers download them.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let _ = sim_workers::Episode::from_mcap(bytes, std::path::Path::new("fuzz.mcap"));
});
