//! Tests that read `../shared` are marked ignored when it is absent and skipping is asked for.
include!("../curio-testkit/src/skip_cfg.rs");

fn main() {
    let manifest = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    declare_skip_cfg(&manifest.join("../../../shared"));
}
