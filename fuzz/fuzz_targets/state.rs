//! A learner state file: loaded, and when it loads, restored.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.json");
    std::fs::write(&p, data).unwrap();
    if let Ok(s) = curio_registry::LearnerState::load(&p) {
        let _ = s.restore(&curio_registry::Registry::with_builtins(), &p);
    }
});
