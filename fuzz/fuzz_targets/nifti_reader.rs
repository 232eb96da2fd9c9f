#![no_main]
//! Fuzz target: TODO (foundation issue #2).
use libfuzzer_sys::fuzz_target;

fuzz_target!(|_data: &[u8]| {});
