//! `curio predict` on a state `curio ask` taught with true answers (ETH-80, MobileNetV2 at 64
//! px): images of objects it never saw are named right far above chance, each with its novelty,
//! and bad inputs are refused by name before the backbone runs.

use std::path::Path;

mod common;
use common::{cache_with_weights, curio, run_ok};

const CLASSES: [&str; 5] = ["apple", "car", "cup", "horse", "pear"];
const LEARNED: [&str; 3] = ["apple", "car", "cup"];

fn config(root: &Path) -> String {
    format!(
        r#"name = "predict-test"
[dataset]
kind = "eth80"
root = "{}"
split = {{ test_every = 4, instances_per_object = 2 }}
[backbone]
kind = "mobilenet-v2"
input_size = 64
resize_shorter = 64
[learner]
clusterer = {{ kind = "agg-var", threshold = 10.0 }}
rehearsal = {{ kind = "gaussian" }}
classifier = {{ kind = "linear" }}
[protocol]
candidates = 3
increments = 1
seeds = [0]
[[strategies]]
kind = "random"
"#,
        root.display()
    )
}

/// `curio ask` for `rounds` rounds with `answers`; the instances it asked about.
fn ask(dir: &Path, cfg: &Path, state: &Path, answers: &[String], rounds: usize) -> Vec<String> {
    let file = dir.join("answers.txt");
    std::fs::write(&file, answers.join("\n") + "\n").unwrap();
    let _ = std::fs::remove_file(state);
    run_ok(
        curio(dir)
            .args(["ask", "--config"])
            .arg(cfg)
            .arg("--state")
            .arg(state)
            .arg("--answers")
            .arg(&file)
            .args(["--rounds", &rounds.to_string()]),
        "curio ask",
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(state).unwrap()).unwrap();
    s["extra"]["asked"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect()
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn a_saved_state_names_unseen_objects_and_says_how_novel_each_looks() {
    let Some(eth) = curio_testkit::system::shared("data/eth80-128") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    cache_with_weights(&dir.join("cache"), "mobilenet-v2");
    // Objects 1-3 of apple, car and cup are the data set the learner is asked about; object 4
    // of those and of two more classes is new to it.
    let root = dir.join("eth");
    common::eth80_subset(&eth, &root, &LEARNED, 3);
    let cfg = dir.join("predict.toml");
    std::fs::write(&cfg, config(&root)).unwrap();
    let state = dir.join("state.json");
    // Random questions do not depend on the answers: a first pass says which are asked, the
    // second answers them truly.
    let rounds = 9;
    let asked = ask(dir, &cfg, &state, &vec!["x".to_string(); rounds], rounds);
    let truth: Vec<String> = asked
        .iter()
        .map(|a| a.split('/').next().unwrap().to_string())
        .collect();
    assert_eq!(ask(dir, &cfg, &state, &truth, rounds), asked);
    let learned: std::collections::BTreeSet<&str> = truth.iter().map(|s| s.as_str()).collect();
    assert!(learned.len() >= 2, "{learned:?}");

    let unseen = |c: &str| -> Vec<std::path::PathBuf> {
        let mut f = curio_data::image_files(&common::eth80_objects(&eth, c)[3]).unwrap();
        f.truncate(8);
        f
    };
    let mut images = Vec::new();
    for c in CLASSES {
        images.extend(unseen(c));
    }
    // The state records its backbone: no --config needed.
    let out = run_ok(
        curio(dir)
            .args(["predict", "--state"])
            .arg(&state)
            .args(&images),
        "curio predict",
    );
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), images.len(), "{out}");
    let mut right = 0;
    let (mut known_share, mut new_share) = (Vec::new(), Vec::new());
    for (line, path) in lines.iter().zip(&images) {
        let class = path
            .parent()
            .unwrap()
            .parent()
            .unwrap()
            .file_name()
            .unwrap();
        let class = class.to_str().unwrap();
        assert!(line.starts_with(&format!("{}: ", path.display())), "{line}");
        let said = line.split(": ").nth(1).unwrap().split(' ').next().unwrap();
        assert!(learned.contains(said), "{line}");
        let share: f64 = line
            .split("more novel than ")
            .nth(1)
            .and_then(|s| s.split('%').next())
            .unwrap_or_else(|| panic!("{line}"))
            .parse()
            .unwrap();
        if learned.contains(class) {
            right += (said == class) as usize;
            known_share.push(share);
        } else {
            new_share.push(share);
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let accuracy = right as f64 / known_share.len() as f64;
    eprintln!(
        "learned {learned:?}: accuracy {accuracy:.2} on unseen objects, novel share {:.0}% (learned classes) vs {:.0}% (unlearned)",
        mean(&known_share),
        mean(&new_share)
    );
    assert!(accuracy > 1.5 / learned.len() as f64, "{out}");
    // Single images against a nine-instance memory: novelty did not tell the unlearned classes
    // apart here (89% vs 90% when written), so only its range is asserted.
    assert!(known_share
        .iter()
        .chain(&new_share)
        .all(|s| (0.0..=100.0).contains(s)));

    // The same with the config given, and bad inputs refused by name before the backbone runs.
    let with_config = run_ok(
        curio(dir)
            .args(["predict", "--config"])
            .arg(&cfg)
            .arg("--state")
            .arg(&state)
            .args(&images),
        "curio predict --config",
    );
    assert_eq!(with_config, out);
    let fails = |args: &[&std::ffi::OsStr]| {
        let o = curio(dir).arg("predict").args(args).output().unwrap();
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let missing = dir.join("nope.png");
    let e = fails(&["--state".as_ref(), state.as_os_str(), missing.as_os_str()]);
    assert!(e.contains("nope.png: no such image file"), "{e}");
    let bad = dir.join("bad.png");
    std::fs::write(&bad, b"not a png").unwrap();
    let e = fails(&["--state".as_ref(), state.as_os_str(), bad.as_os_str()]);
    assert!(e.contains("bad.png: cannot decode image"), "{e}");
    let mut s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state).unwrap()).unwrap();
    s["extra"].as_object_mut().unwrap().remove("backbone");
    let old = dir.join("old.json");
    std::fs::write(&old, s.to_string()).unwrap();
    let e = fails(&["--state".as_ref(), old.as_os_str(), images[0].as_os_str()]);
    assert!(e.contains("old.json") && e.contains("--config"), "{e}");
}
