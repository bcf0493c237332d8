//! A feature file: the first byte splits the input between the safetensors file and its sidecar.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let Some((&cut, rest)) = data.split_first() else { return };
    let cut = (cut as usize * rest.len() / 255).min(rest.len());
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("f.safetensors");
    std::fs::write(&p, &rest[..cut]).unwrap();
    std::fs::write(dir.path().join("f.json"), &rest[cut..]).unwrap();
    let _ = curio_features::load(&p);
});
