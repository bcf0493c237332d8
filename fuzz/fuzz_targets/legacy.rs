//! The legacy PyTorch reader on arbitrary bytes: an error or tensors, never a panic.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let _ = curio_weights::legacy::read_legacy(data);
});
