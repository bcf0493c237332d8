//! A feature file: the first four bytes (little-endian) say where the safetensors file ends and
//! its sidecar begins.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let Some((cut, rest)) = data.split_first_chunk::<4>() else { return };
    let cut = (u32::from_le_bytes(*cut) as usize).min(rest.len());
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("f.safetensors");
    std::fs::write(&p, &rest[..cut]).unwrap();
    std::fs::write(dir.path().join("f.json"), &rest[cut..]).unwrap();
    let _ = curio_features::load(&p);
});
