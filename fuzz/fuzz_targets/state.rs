//! A learner state file: loaded, and when it loads, restored, asked to predict one row and
//! taught one more instance (of a known class and of a new one).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.json");
    std::fs::write(&p, data).unwrap();
    if let Ok(s) = curio_registry::LearnerState::load(&p) {
        if let Ok(mut l) = s.restore(&curio_registry::Registry::with_builtins(), &p) {
            let dim = s.memory.dim.clamp(1, 4096);
            let x = ndarray::Array2::<f32>::from_shape_fn((2, dim), |(r, c)| (r + c) as f32);
            let _ = l.predict(x.view());
            let mut rng = curio_core::seeded_rng(0, 0);
            let _ = l.learn(x.view(), 0, &mut rng);
            let _ = l.learn(x.view(), s.class_names.len(), &mut rng);
            let _ = l.predict(x.view());
        }
    }
});
