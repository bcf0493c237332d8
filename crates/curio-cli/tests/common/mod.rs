//! Shared by the binary-level tests.
#![allow(dead_code)] // each test binary uses part of it

pub mod browser;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// The repository's root.
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Put `backbone`'s real weights (fetched with pip once into `target/curio-test-cache`) into
/// the cache `cache`, so that a test's features go into a cache of its own.
pub fn cache_with_weights(cache: &Path, backbone: &str) {
    let w = curio_weights::fetch(
        backbone,
        &repo().join("target/curio-test-cache"),
        &Default::default(),
    )
    .unwrap();
    let into = curio_weights::weights_path(cache, backbone);
    std::fs::create_dir_all(into.parent().unwrap()).unwrap();
    std::fs::copy(&w, &into).unwrap();
}

/// The `curio` binary with the test's own cache, `dir/cache`.
pub fn curio(dir: &Path) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_curio"));
    c.arg("--cache-dir").arg(dir.join("cache"));
    c
}

/// The features of config `cfg` made by `curio extract` into `out`, with EfficientNet-Lite0's
/// weights put into `dir/cache` first.
pub fn extract_features(dir: &Path, cfg: &Path, out: &Path) {
    cache_with_weights(&dir.join("cache"), "efficientnet-lite0");
    let run = curio(dir)
        .args(["extract", "--config"])
        .arg(cfg)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
}

/// A small copy of ETH-80 under `root`: 2 categories x 2 objects, every view.
pub fn small_eth80(eth: &Path, root: &Path) {
    for (c, o) in [
        ("apple", "apple1"),
        ("apple", "apple2"),
        ("cup", "cup1"),
        ("cup", "cup2"),
    ] {
        let to = root.join(c).join(o);
        std::fs::create_dir_all(&to).unwrap();
        for f in curio_data::image_files(&eth.join(c).join(o)).unwrap() {
            std::fs::copy(&f, to.join(f.file_name().unwrap())).unwrap();
        }
    }
}

/// The objects of ETH-80 class `class`, sorted by name.
pub fn eth80_objects(eth: &Path, class: &str) -> Vec<PathBuf> {
    let mut o: Vec<PathBuf> = std::fs::read_dir(eth.join(class))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    o.sort();
    o
}

/// A copy under `root` of the first `n` objects (by name) of each of `classes`, every view.
pub fn eth80_subset(eth: &Path, root: &Path, classes: &[&str], n: usize) {
    for c in classes {
        for o in &eth80_objects(eth, c)[..n] {
            let to = root.join(c).join(o.file_name().unwrap());
            std::fs::create_dir_all(&to).unwrap();
            for f in curio_data::image_files(o).unwrap() {
                std::fs::copy(&f, to.join(f.file_name().unwrap())).unwrap();
            }
        }
    }
}

/// Run `cmd`, failing the test with its output when it fails; its stdout.
pub fn run_ok(cmd: &mut Command, what: &str) -> String {
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("{what}: cannot start: {e}"));
    assert!(
        out.status.success(),
        "{what} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The Python of the virtual environment `target/NAME-venv`, made with `python3 -m venv` on
/// first use, with `packages` installed from PyPI.
pub fn venv(name: &str, packages: &[&str]) -> PathBuf {
    // The tests of one binary run in parallel: one makes the environment and installs into it
    // while the others wait (a half-made venv has a python but no pip yet).
    static MAKING: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one_at_a_time = MAKING.lock().unwrap_or_else(|p| p.into_inner());
    let venv = repo().join(format!("target/{name}-venv"));
    let python = venv.join("bin/python");
    if !python.is_file() {
        run_ok(
            Command::new("python3").args(["-m", "venv"]).arg(&venv),
            "python3 -m venv",
        );
    }
    run_ok(
        Command::new(&python)
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
            ])
            .args(packages),
        &format!("pip install {}", packages.join(" ")),
    );
    python
}

/// `host:port` of an `http://` URL.
pub fn host_of(url: &str) -> String {
    url.trim_start_matches("http://")
        .split('/')
        .next()
        .unwrap()
        .to_string()
}

/// One HTTP/1.1 request with `Connection: close`: (status, body).
pub fn http(url: &str, method: &str, path: &str, body: &[u8]) -> (u16, String) {
    let host = host_of(url);
    let mut s = TcpStream::connect(&host).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    )
    .unwrap();
    s.write_all(body).unwrap();
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    let text = String::from_utf8_lossy(&raw).into_owned();
    let status = text
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map_or("", |x| x.1).to_string();
    (status, body)
}
