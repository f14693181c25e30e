//! The npy reader (including `|O` payloads through the pickle reader) must never panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pipeline::formats::npy;

fuzz_target!(|data: &[u8]| {
    let _ = npy::read_header(data);
    let _ = npy::read(data);
});
