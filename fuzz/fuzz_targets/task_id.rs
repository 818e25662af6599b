//! Task ids as `g2a logs` takes them: parsing never panics, and what parses prints back.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    if let Ok(text) = std::str::from_utf8(bytes)
        && let Ok(id) = text.parse::<protocol::TaskId>()
    {
        assert_eq!(id.to_string().parse::<protocol::TaskId>(), Ok(id));
    }
});
