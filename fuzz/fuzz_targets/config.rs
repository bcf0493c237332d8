//! An evaluation config: parsed, and when it parses, every component built.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    if let Ok(cfg) = curio_eval::EvalConfig::parse(&text, "fuzz.toml".as_ref()) {
        let _ = cfg.check_components(&curio_registry::Registry::with_builtins());
    }
});
