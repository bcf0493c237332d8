// Skipping the tests that read `../shared`: the rules, in one file that `system.rs` and the
// build scripts of curio-cli and curio-tests include (no inner doc comments: it is included).

/// Set to skip (not fail) the real-data tests when `../shared` or a file in it is absent.
pub const SKIP_VAR: &str = "CURIO_SKIP_MISSING_DATA";

/// The cfg a build script sets ([`declare_skip_cfg`]) when `../shared` is absent and
/// [`SKIP_VAR`] asks for skipping.
pub const SHARED_ABSENT_CFG: &str = "curio_shared_absent";

/// Whether [`SKIP_VAR`]'s value asks for skipping: `1`, `true` or `yes` do; unset, empty, `0`,
/// `false` or `no` do not; anything else is an error naming the value.
pub fn skip_requested(value: Option<&std::ffi::OsStr>) -> Result<bool, String> {
    let Some(v) = value else { return Ok(false) };
    match v.to_string_lossy().trim().to_ascii_lowercase().as_str() {
        "1" | "true" | "yes" => Ok(true),
        "" | "0" | "false" | "no" => Ok(false),
        _ => Err(format!(
            "{SKIP_VAR} = {v:?}: expected 1 (skip tests whose ../shared data is absent) or 0"
        )),
    }
}

/// For the build script of a crate whose tests read `shared` (`../shared`): declare the cfg
/// [`SHARED_ABSENT_CFG`] and set it when `shared` is absent and [`SKIP_VAR`] asks for skipping.
/// Tests marked `#[cfg_attr(curio_shared_absent, ignore = "…")]` are then reported by the test
/// harness as ignored: a skip shows as a skip, not as "ok". (Data missing only in part is still
/// found at run time by `system::shared`.)
pub fn declare_skip_cfg(shared: &std::path::Path) {
    println!("cargo::rustc-check-cfg=cfg({SHARED_ABSENT_CFG})");
    println!("cargo::rerun-if-env-changed={SKIP_VAR}");
    let skip = skip_requested(std::env::var_os(SKIP_VAR).as_deref()).unwrap_or(false);
    if skip && !shared.exists() {
        println!("cargo::rustc-cfg={SHARED_ABSENT_CFG}");
        println!(
            "cargo::warning=../shared is absent and {SKIP_VAR} is set: the tests that read it are ignored"
        );
    }
}
