//! A learner state file: loaded, and when it loads, restored and asked to predict one row.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.json");
    std::fs::write(&p, data).unwrap();
    if let Ok(s) = curio_registry::LearnerState::load(&p) {
        if let Ok(l) = s.restore(&curio_registry::Registry::with_builtins(), &p) {
            let dim = s.memory.dim.clamp(1, 4096);
            let _ = l.predict(ndarray::Array2::<f32>::zeros((1, dim)).view());
        }
    }
});
