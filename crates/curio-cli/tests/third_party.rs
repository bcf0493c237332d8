//! A third party's strategy through every command: `examples/third-party` (its own Cargo
//! project, a strategy in one file and the five-line `main_with` binary) is built with cargo and
//! its binary runs an ETH-80 evaluation of `nearest-mean` against margin, a sweep over its
//! `quantile`, `ask`, a Slurm plan whose jobs are its binary (run here by hand, and refused by
//! the stock `curio`), `merge` and `compare`. Also: the example resolves Curio's dependency
//! versions, and `curio-cli` alone resolves the same features as the workspace's test build.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use curio_testkit::system::shared;

mod common;
use common::{cache_with_weights, repo};

fn cargo() -> Command {
    Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
}

/// `name -> versions` of a Cargo.lock's registry packages.
fn locked(path: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let lock: toml::Table = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let mut out: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for p in lock["package"].as_array().unwrap() {
        if p.get("source").is_some() {
            out.entry(p["name"].as_str().unwrap().into())
                .or_default()
                .insert(p["version"].as_str().unwrap().into());
        }
    }
    out
}

#[test]
fn the_example_resolves_curios_dependency_versions() {
    let ours = locked(&repo().join("Cargo.lock"));
    let theirs = locked(&repo().join("examples/third-party/Cargo.lock"));
    assert!(theirs.contains_key("candle-core"), "{theirs:?}");
    for (name, versions) in &theirs {
        let mine = ours.get(name).cloned().unwrap_or_default();
        assert!(
            versions.is_subset(&mine),
            "examples/third-party/Cargo.lock has {name} {versions:?}, Curio's Cargo.lock {mine:?}"
        );
    }
}

/// `package -> features` as `cargo tree` resolves them.
fn features(args: &[&str]) -> BTreeMap<String, String> {
    let out = cargo()
        .current_dir(repo())
        .args(["tree", "--offline", "--prefix", "none", "-f", "{p}|{f}"])
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| {
            l.replace(" (*)", "")
                .split_once('|')
                .map(|(p, f)| (p.to_string(), f.to_string()))
        })
        .collect()
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn curio_cli_alone_resolves_the_features_of_the_test_build() {
    let alone = features(&["-p", "curio-cli", "-e", "normal,build"]);
    let workspace = features(&["--workspace", "-e", "normal,build,dev"]);
    assert!(alone.len() > 100, "{alone:?}");
    for (package, f) in &alone {
        assert_eq!(
            Some(f),
            workspace.get(package),
            "{package}: `cargo run -p curio-cli` enables [{f}], `cargo test --workspace` [{}]; pin the features in crates/curio-cli/Cargo.toml",
            workspace.get(package).map_or("", |s| s.as_str())
        );
    }
}

/// Build the example into the workspace's target folder (sharing its dependencies' builds).
fn build_example() -> PathBuf {
    let target = repo().join("target");
    let out = cargo()
        .current_dir(repo().join("examples/third-party"))
        .args(["build", "--release", "--locked", "--target-dir"])
        .arg(&target)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "building examples/third-party failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    target.join("release/nearest-mean")
}

fn run(bin: &Path, cache: &Path, args: &[&str]) -> Output {
    Command::new(bin)
        .arg("--cache-dir")
        .arg(cache)
        .args(args)
        .output()
        .unwrap()
}

fn ok(bin: &Path, cache: &Path, args: &[&str]) -> String {
    let out = run(bin, cache, args);
    assert!(
        out.status.success(),
        "{} {args:?} failed:\n{}\n{}",
        bin.display(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

const CONFIG: &str = r#"
baseline = "margin"
name = "third-party"
[dataset]
kind = "eth80"
root = "ROOT"
split = { test_every = 4, instances_per_object = 3 }
[backbone]
kind = "mobilenet-v2"
input_size = 64
resize_shorter = 64
[learner]
clusterer = { kind = "agg-var", threshold = 10.0 }
rehearsal = { kind = "gaussian" }
classifier = { kind = "linear" }
[protocol]
candidates = 5
ask = 1
increments = 8
seeds = [0, 1]
[[strategies]]
kind = "margin"
[[strategies]]
kind = "nearest-mean"
quantile = 0.5
"#;

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn a_third_party_strategy_runs_through_every_command() {
    let Some(eth) = shared("data/eth80-128") else {
        return;
    };
    let bin = build_example();
    let work = tempfile::Builder::new()
        .prefix("curio-third-party")
        .tempdir()
        .unwrap();
    let work = work.path();
    let s = |p: &Path| p.display().to_string();
    // Weights from the tests' cache (fetched with pip once); features into a fresh cache.
    let cache = work.join("cache");
    cache_with_weights(&cache, "mobilenet-v2");

    // The new kind is listed, by `list` and by `--help`.
    let list = ok(&bin, &cache, &["list"]);
    let strategies = list
        .lines()
        .find(|l| l.starts_with("query strategy:"))
        .unwrap();
    assert!(
        strategies.contains("nearest-mean") && strategies.contains("margin"),
        "{list}"
    );
    assert!(ok(&bin, &cache, &["--help"]).contains("nearest-mean"));

    let text = CONFIG.replace("ROOT", &s(&eth));
    let config = work.join("eval.toml");
    std::fs::write(&config, &text).unwrap();

    // An unknown kind is refused before any work, with the registered kinds.
    let typo = work.join("typo.toml");
    std::fs::write(&typo, text.replace("\"nearest-mean\"", "\"nearest-maen\"")).unwrap();
    let out = run(
        &bin,
        &cache,
        &[
            "eval",
            "--config",
            &s(&typo),
            "--out",
            &s(&work.join("typo")),
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("nearest-maen") && err.contains("nearest-mean") && err.contains("margin"),
        "{err}"
    );
    assert!(
        !work.join("typo").exists() && !cache.join("features").exists(),
        "work was done: {err}"
    );
    // The stock binary does not know the kind.
    let out = run(
        Path::new(env!("CARGO_BIN_EXE_curio")),
        &cache,
        &[
            "eval",
            "--config",
            &s(&config),
            "--out",
            &s(&work.join("stock")),
        ],
    );
    assert_eq!(out.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("unknown query strategy kind `nearest-mean`")
    );

    // The evaluation: nearest-mean against margin, in the report and the paired statistics.
    let eval_dir = work.join("eval");
    ok(
        &bin,
        &cache,
        &["eval", "--config", &s(&config), "--out", &s(&eval_dir)],
    );
    let report = std::fs::read_to_string(eval_dir.join("report.md")).unwrap();
    assert!(
        report.contains("| nearest-mean(quantile=0.5) |"),
        "{report}"
    );
    let results: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(eval_dir.join("results.json")).unwrap())
            .unwrap();
    let runs = results["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 4);
    assert_eq!(
        runs.iter()
            .filter(|r| r["strategy"] == "nearest-mean(quantile=0.5)")
            .count(),
        2
    );
    assert!(
        report.contains("nearest-mean(quantile=0.5) − margin")
            || report.contains("nearest-mean(quantile=0.5) |")
    );

    // A sweep over the strategy's own parameter, as docs/extending.md writes it: margin stays
    // in every cell as the baseline, and each row gives its paired difference from it.
    let sweep_cfg = work.join("sweep.toml");
    std::fs::write(
        &sweep_cfg,
        format!("{text}\n[sweep]\n\"strategies.nearest-mean.quantile\" = [0.0, 1.0]\n"),
    )
    .unwrap();
    let sweep_dir = work.join("sweep");
    ok(
        &bin,
        &cache,
        &["sweep", "--config", &s(&sweep_cfg), "--out", &s(&sweep_dir)],
    );
    let table = std::fs::read_to_string(sweep_dir.join("sweep.md")).unwrap();
    for q in [
        "0.0 | nearest-mean(quantile=0.0) | 2 |",
        "1.0 | nearest-mean(quantile=1.0) | 2 |",
    ] {
        assert!(table.contains(q), "{q} not in\n{table}");
    }
    assert_eq!(table.matches("| margin | 2 |").count(), 2, "{table}");
    assert_eq!(table.matches("| (baseline) |").count(), 2, "{table}");
    assert_eq!(table.matches("] vs margin |").count(), 2, "{table}");
    // The strategy axis keeps the baseline too.
    std::fs::write(
        &sweep_cfg,
        format!("{text}\n[sweep]\nstrategy = [{{ kind = \"nearest-mean\", quantile = 0.0 }}, {{ kind = \"nearest-mean\", quantile = 1.0 }}]\n"),
    )
    .unwrap();
    let axis_dir = work.join("sweep-axis");
    ok(
        &bin,
        &cache,
        &["sweep", "--config", &s(&sweep_cfg), "--out", &s(&axis_dir)],
    );
    let axis = std::fs::read_to_string(axis_dir.join("sweep.md")).unwrap();
    assert_eq!(axis.matches("] vs margin |").count(), 2, "{axis}");

    // `ask` with the new strategy first.
    let ask_cfg = work.join("ask.toml");
    std::fs::write(
        &ask_cfg,
        text.replace("[[strategies]]\nkind = \"margin\"\n", ""),
    )
    .unwrap();
    let answers = work.join("answers.txt");
    std::fs::write(&answers, "cup\nhorse\ncup\n").unwrap();
    let state = work.join("state.json");
    let asked = ok(
        &bin,
        &cache,
        &[
            "ask",
            "--config",
            &s(&ask_cfg),
            "--state",
            &s(&state),
            "--answers",
            &s(&answers),
            "--rounds",
            "3",
        ],
    );
    assert_eq!(asked.matches("question ").count(), 3, "{asked}");
    assert!(state.is_file());
    // … and `ask --web`, the learned state continued: the page's question comes from it.
    let mut child = Command::new(&bin)
        .arg("--cache-dir")
        .arg(&cache)
        .args([
            "ask",
            "--web",
            "--port",
            "0",
            "--config",
            &s(&ask_cfg),
            "--state",
            &s(&state),
        ])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(child.stdout.take().unwrap()),
        &mut line,
    )
    .unwrap();
    let url = line
        .trim()
        .strip_prefix("curio ask: open ")
        .map(str::to_string);
    let reply = url.as_ref().map(|url| {
        let (host, token) = (
            url.trim_start_matches("http://").split('/').next().unwrap(),
            url.split_once("token=").unwrap().1,
        );
        let mut c = std::net::TcpStream::connect(host).unwrap();
        c.set_read_timeout(Some(std::time::Duration::from_secs(20)))
            .unwrap();
        use std::io::{Read, Write};
        write!(
            c,
            "GET /api/question?token={token} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n"
        )
        .unwrap();
        let mut raw = String::new();
        let _ = c.read_to_string(&mut raw);
        raw
    });
    child.kill().unwrap();
    child.wait().unwrap();
    let reply = reply.unwrap_or_else(|| panic!("unexpected first line: {line:?}"));
    assert!(reply.starts_with("HTTP/1.1 200"), "{reply}");
    assert!(
        reply.contains("\"increments\":3") && reply.contains("\"question\":{"),
        "{reply}"
    );

    // A Slurm plan: its scripts run this binary, plan.json names the kinds it needs, the stock
    // binary refuses its jobs at once, and this binary's jobs (run by hand) complete it.
    let plan_dir = work.join("plan");
    let planned = ok(
        &bin,
        &cache,
        &[
            "eval",
            "--config",
            &s(&config),
            "--slurm",
            &s(&plan_dir),
            "--runs-per-task",
            "2",
        ],
    );
    assert!(planned.contains("4 runs"), "{planned}");
    let bin_abs = std::fs::canonicalize(&bin).unwrap();
    for script in ["extract.sbatch", "task.sbatch", "merge.sbatch"] {
        let body = std::fs::read_to_string(plan_dir.join(script)).unwrap();
        assert!(
            body.contains(&s(&bin_abs)),
            "{script} does not run {}:\n{body}",
            bin_abs.display()
        );
    }
    let plan: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(plan_dir.join("plan.json")).unwrap())
            .unwrap();
    assert!(plan["kinds"]
        .as_array()
        .unwrap()
        .iter()
        .any(|k| k["role"] == "query strategy" && k["kind"] == "nearest-mean"));
    let out = run(
        Path::new(env!("CARGO_BIN_EXE_curio")),
        &cache,
        &["slurm", "task", &s(&plan_dir), "0"],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("`nearest-mean`") && err.contains(&s(&bin_abs)),
        "{err}"
    );
    assert!(
        !plan_dir.join("runs").exists(),
        "the stock binary computed runs: {err}"
    );
    ok(&bin, &cache, &["slurm", "extract", &s(&plan_dir)]);
    for task in ["0", "1"] {
        ok(&bin, &cache, &["slurm", "task", &s(&plan_dir), task]);
    }
    ok(&bin, &cache, &["merge", &s(&plan_dir)]);
    let merged = std::fs::read_to_string(plan_dir.join("report.md")).unwrap();
    assert!(
        merged.contains("| nearest-mean(quantile=0.5) |"),
        "{merged}"
    );

    // `compare`: the same config and seeds, planned or local, give the same numbers.
    let cmp = ok(&bin, &cache, &["compare", &s(&eval_dir), &s(&plan_dir)]);
    let row = cmp
        .lines()
        .find(|l| l.starts_with("| nearest-mean(quantile=0.5) |"))
        .unwrap_or_else(|| panic!("{cmp}"));
    assert!(row.contains("| 2 | 0.0000 [0.0000, 0.0000] |"), "{cmp}");
}
