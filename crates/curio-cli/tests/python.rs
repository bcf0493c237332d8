//! The Python package, as a Python user installs it: a virtual environment with numpy and
//! pytest from PyPI, `pip install ./crates/curio-py` (maturin builds the extension into the
//! workspace's target folder), then the pytest suite `crates/curio-py/tests` on ETH-80, with this
//! build's `curio` binary for the comparisons with the command line.

use std::process::Command;

use curio_testkit::system::shared;

mod common;
use common::{cache_with_weights, repo, run_ok as run, venv};

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn the_python_package_installs_and_passes_its_tests() {
    let Some(eth) = shared("data/eth80-128") else {
        return;
    };
    let python = venv("py", &["numpy", "pytest"]);
    run(
        Command::new(&python)
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
                "--force-reinstall",
                "--no-deps",
            ])
            .arg(repo().join("crates/curio-py"))
            .env("CARGO_TARGET_DIR", repo().join("target")),
        "pip install ./crates/curio-py",
    );
    // The weights from the tests' cache, in a cache of this test's own.
    let cache = repo().join("target/curio-py-test-cache");
    cache_with_weights(&cache, "mobilenet-v2");
    run(
        Command::new(&python)
            .args(["-m", "pytest", "-q", "-p", "no:cacheprovider"])
            .arg(repo().join("crates/curio-py/tests"))
            .env("CURIO_ETH80", &eth)
            .env("CURIO_CACHE", &cache)
            .env("CURIO_BIN", env!("CARGO_BIN_EXE_curio")),
        "pytest crates/curio-py/tests",
    );
}
