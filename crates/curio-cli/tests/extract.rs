//! `curio extract` on the real ETH-80: Ctrl-C keeps the finished chunks, says how to resume
//! and exits 130; the resumed file equals an uninterrupted one; a second extraction into the
//! same file while one runs is refused.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

mod common;

const CONFIG: &str = r#"
name = "extract"
[dataset]
kind = "eth80"
root = "ROOT"
[backbone]
kind = "efficientnet-lite0"
input_size = 32
batch_size = 16
[learner]
clusterer = { kind = "agg-var", threshold = 1.0 }
rehearsal = { kind = "gaussian" }
classifier = { kind = "linear" }
[protocol]
increments = 1
seeds = [0]
[[strategies]]
kind = "random"
"#;

fn extract(dir: &Path, out: &str) -> Command {
    let mut c = common::curio(dir);
    c.args(["extract", "--chunk-size", "64", "--config"])
        .arg(dir.join("c.toml"))
        .arg("--out")
        .arg(dir.join(out));
    c
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn interrupted_extraction_says_how_to_resume_and_a_second_one_is_refused() {
    let Some(eth) = curio_testkit::system::shared("data/eth80-128") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(
        d.join("c.toml"),
        CONFIG.replace("ROOT", &eth.display().to_string()),
    )
    .unwrap();
    common::cache_with_weights(&d.join("cache"), "efficientnet-lite0");

    let child = extract(d, "a.safetensors")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let partial = d.join("a.partial");
    let start = Instant::now();
    // Once a chunk is done: a second extraction into the same file is refused, then Ctrl-C.
    while std::fs::read_dir(&partial).map_or(0, |r| r.count()) < 2 {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "no chunk was written"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let second = extract(d, "a.safetensors").output().unwrap();
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(
        !second.status.success() && err.contains("another extraction"),
        "{err}"
    );
    let kill = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert!(
        err.contains("a.partial") && err.contains("run the same command again to resume"),
        "{err}"
    );
    assert!(!d.join("a.safetensors").exists());
    // Resumed, it equals an extraction that was never interrupted.
    let run = extract(d, "a.safetensors").output().unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(
        err.contains("from earlier chunks") && !err.contains("(0 from earlier"),
        "{err}"
    );
    let run = extract(d, "b.safetensors").output().unwrap();
    assert!(run.status.success());
    assert_eq!(
        std::fs::read(d.join("a.safetensors")).unwrap(),
        std::fs::read(d.join("b.safetensors")).unwrap()
    );
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn files_that_are_not_images_are_named_in_the_report() {
    let Some(eth) = curio_testkit::system::shared("data/eth80-128") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let root = d.join("eth");
    common::small_eth80(&eth, &root);
    std::fs::write(root.join("cup/cup2/notes.txt"), "not an image").unwrap();
    let cfg = CONFIG
        .replace("ROOT", &root.display().to_string())
        .replace("increments = 1", "increments = 3");
    std::fs::write(d.join("c.toml"), cfg).unwrap();
    common::cache_with_weights(&d.join("cache"), "efficientnet-lite0");
    let run = common::curio(d)
        .args(["eval", "--config"])
        .arg(d.join("c.toml"))
        .arg("--out")
        .arg(d.join("out"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{err}");
    assert!(
        err.contains("2 classes") && err.contains("1 file that is not an image was left out"),
        "{err}"
    );
    let report = std::fs::read_to_string(d.join("out/report.md")).unwrap();
    assert!(
        report.contains("1 file in an instance folder is not an image and was left out")
            && report.contains("notes.txt"),
        "{report}"
    );
}

#[test]
fn an_unknown_kernel_setting_is_refused_before_any_work() {
    let out = Command::new(env!("CARGO_BIN_EXE_curio"))
        .arg("list")
        .env("CURIO_KERNELS", "fastest")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("CURIO_KERNELS = \"fastest\""),
        "{err}"
    );
    assert!(
        err.contains("`avx2`"),
        "the accepted values are named: {err}"
    );
    for ok in ["portable", "avx2", "native"] {
        let out = Command::new(env!("CARGO_BIN_EXE_curio"))
            .arg("list")
            .env("CURIO_KERNELS", ok)
            .output()
            .unwrap();
        assert!(out.status.success(), "{ok}");
    }
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn an_interrupted_evaluation_keeps_its_runs_and_exits_130() {
    let Some(eth) = curio_testkit::system::shared("data/eth80-128") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg = CONFIG
        .replace("ROOT", &eth.display().to_string())
        .replace("increments = 1", "increments = 40")
        .replace(
            "seeds = [0]",
            "seeds = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]",
        );
    std::fs::write(d.join("c.toml"), cfg).unwrap();
    common::cache_with_weights(&d.join("cache"), "efficientnet-lite0");
    let eval = || {
        let mut c = common::curio(d);
        c.args(["eval", "--config"])
            .arg(d.join("c.toml"))
            .arg("--out")
            .arg(d.join("out"));
        c
    };
    let child = eval()
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let runs = d.join("out/runs");
    let start = Instant::now();
    while std::fs::read_dir(&runs).map_or(0, |r| r.count()) < 1 {
        assert!(
            start.elapsed() < Duration::from_secs(180),
            "no run finished"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{err}");
    let kept = std::fs::read_dir(&runs).unwrap().count();
    assert!((1..12).contains(&kept), "{kept} runs kept\n{err}");
    let again = eval().output().unwrap();
    let err = String::from_utf8_lossy(&again.stderr);
    assert!(again.status.success(), "{err}");
    assert!(
        err.contains(&format!("reusing {kept} finished runs")),
        "{err}"
    );
}
