//! Tests that read `../shared` are marked ignored when it is absent and skipping is asked for.
fn main() {
    curio_testkit::system::declare_skip_cfg();
}
