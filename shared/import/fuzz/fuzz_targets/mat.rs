//! The MAT v5 reader on arbitrary bytes: a value or an error, never a panic, an abort, unbounded
//! recursion or an allocation beyond the bytes present (plus the inflate budget).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // A valid header in front, so the fuzzer spends its time in the element parser.
    let mut bytes = b"MATLAB 5.0 MAT-file, fuzz".to_vec();
    bytes.resize(124, b' ');
    bytes.extend_from_slice(&0x0100u16.to_le_bytes());
    bytes.extend_from_slice(b"IM");
    bytes.extend_from_slice(data);
    let _ = quarry_import::mat::parse(&bytes);
    let _ = quarry_import::mat::parse(data);
});
