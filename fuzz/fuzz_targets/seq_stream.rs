#![no_main]
//! cargo-fuzz target; the check itself lives in fuzz/checks.rs (shared with tests/robust_fuzz.rs).

#[path = "../checks.rs"]
mod checks;

libfuzzer_sys::fuzz_target!(|data: &[u8]| checks::seq_stream(data));
