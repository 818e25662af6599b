//! Pipeline files: parsing never panics, and what parses passes the checks a submission
//! over the wire meets.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|bytes: &[u8]| {
    if let Ok(text) = std::str::from_utf8(bytes)
        && let Ok(spec) = protocol::PipelineSpec::parse(text, "fuzz.toml")
    {
        assert_eq!(spec.validate(), Ok(()));
        let _ = protocol::PipelineSpec::parse(&toml::to_string(&spec).unwrap_or_default(), "again.toml");
    }
});
