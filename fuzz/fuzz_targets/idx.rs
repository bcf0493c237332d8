//! An IDX images file (plain or gzipped) beside a valid labels file.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().unwrap();
    let mut labels = vec![0, 0, 8, 1];
    labels.extend(2u32.to_be_bytes());
    labels.extend([3, 4]);
    std::fs::write(dir.path().join("t10k-labels-idx1-ubyte"), labels).unwrap();
    std::fs::write(dir.path().join("t10k-images-idx3-ubyte"), data).unwrap();
    let _ = curio_data::mnist::load(dir.path(), curio_data::mnist::Split::Test);
});
