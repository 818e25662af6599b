//! Pair files (generated video and tracks) as the dataset and training kinds read them.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    let _ = sim_workers::pair::Pair::from_mcap(bytes, std::path::Path::new("fuzz.pair.mcap"));
});
