//! The pickle reader must return Ok or Err on any input: never panic, never blow up.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pipeline::formats::{PickleOptions, pickle};

fuzz_target!(|data: &[u8]| {
    let _ = pickle::parse(data);
    let permissive = PickleOptions { permissive: true, ..PickleOptions::default() };
    if let Ok(value) = pickle::parse_with(data, &permissive, None) {
        // Accessors and the inspector must cope with whatever came out.
        let at = value.at();
        let _ = at.as_array_f64();
        let _ = at.keys();
    }
});
