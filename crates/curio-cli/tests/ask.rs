//! `curio ask` driven non-interactively: several rounds over two invocations (continuing from the
//! saved state) equal the same learning done in one program, and a saved state predicts the same.

use std::path::{Path, PathBuf};
use std::process::Command;

use curio_core::seeded_rng;
use curio_features::{FeatureFile, FeatureMeta};
use curio_registry::{LearnerState, Registry};

const CONFIG: &str = r#"
name = "ask-test"
[dataset]
kind = "mnist"
root = "unused"
[backbone]
kind = "none"
[learner]
clusterer = { kind = "agg-var", threshold = 5.0 }
rehearsal = { kind = "gaussian" }
classifier = { kind = "linear", epochs = 5 }
[protocol]
candidates = 4
increments = 1
seeds = [0]
[[strategies]]
kind = "curiosity"
"#;

/// MNIST pixels of digits 0-3, 5 instances of 8 images each per digit, as a feature file.
fn features(dir: &Path) -> Option<PathBuf> {
    let mnist = curio_testkit::system::shared("data/mnist")?;
    let d = curio_data::mnist::load(&mnist, curio_data::mnist::Split::Train).unwrap();
    let (mut rows, mut labels, mut instance, mut sources, mut names) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for digit in 0..4u8 {
        let idx: Vec<usize> = (0..d.len())
            .filter(|&i| d.labels[i] == digit)
            .take(40)
            .collect();
        for (g, chunk) in idx.chunks(8).enumerate() {
            names.push(format!("digit{digit}#{g}"));
            for &i in chunk {
                rows.extend(d.image(i).iter().map(|&p| p as f32 / 255.0));
                labels.push(digit as u32);
                instance.push(names.len() as i64 - 1);
                sources.push(format!("train-images-idx3-ubyte#{i}"));
            }
        }
    }
    let n = labels.len();
    let meta = FeatureMeta {
        version: curio_features::FORMAT_VERSION,
        curio_version: "test".into(),
        backbone: "pixels".into(),
        weight_sha256: "none".into(),
        preprocessing: curio_core::Preprocessing {
            input_size: 28,
            resize_shorter: None,
            mean: [0.0; 3],
            std: [255.0; 3],
            scale: 1.0,
        },
        image_size: 28,
        dim: 784,
        dataset: "mnist".into(),
        split: "test".into(),
        classes: (0..4).map(|c| c.to_string()).collect(),
        instances: names,
        sources,
        skipped: vec![],
        inputs_sha256: "none".into(),
    };
    let file = FeatureFile {
        meta,
        features: ndarray::Array2::from_shape_vec((n, 784), rows).unwrap(),
        labels,
        instance,
    };
    let path = dir.join("pixels.safetensors");
    curio_features::save(&file, &path).unwrap();
    Some(path)
}

fn ask(dir: &Path, feats: &Path, answers: &str, rounds: usize) -> String {
    let (ok, out, err) = ask_with(dir, feats, CONFIG, answers, rounds);
    assert!(ok, "{out}\n{err}");
    out
}

/// Run `curio ask` with `config`; (success, stdout, stderr).
fn ask_with(
    dir: &Path,
    feats: &Path,
    config: &str,
    answers: &str,
    rounds: usize,
) -> (bool, String, String) {
    let cfg = dir.join("ask.toml");
    std::fs::write(&cfg, config).unwrap();
    let ans = dir.join("answers.txt");
    std::fs::write(&ans, answers).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_curio"))
        .args(["ask", "--seed", "7", "--rounds", &rounds.to_string()])
        .arg("--config")
        .arg(&cfg)
        .arg("--features")
        .arg(feats)
        .arg("--state")
        .arg(dir.join("state.json"))
        .arg("--answers")
        .arg(&ans)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn ask_rounds_equal_learning_in_one_program() {
    let dir = tempfile::tempdir().unwrap();
    let Some(feats) = features(dir.path()) else {
        return;
    };
    let first = ask(dir.path(), &feats, "zero\nseven\nskip\n", 3);
    assert!(
        first.contains("question 1:") && first.contains("new class `zero`"),
        "{first}"
    );
    // Round 3 was skipped: said so, not "learned".
    assert_eq!(first.matches("  learned;").count(), 2, "{first}");
    assert_eq!(first.matches("  skipped;").count(), 1, "{first}");
    let second = ask(dir.path(), &feats, "zero\neight\n", 2);
    assert!(
        second.contains("question 4:") && second.contains("known classes: zero, seven"),
        "{second}"
    );
    // The question names an opaque id and the learner's guess, never the instance's name (which
    // here carries the digit).
    let file = curio_features::load(&feats).unwrap();
    assert!(
        second.contains("what is instance #") && second.contains("my guess: `"),
        "{second}"
    );
    assert!(
        file.meta
            .instances
            .iter()
            .all(|n| !second.contains(n.as_str())),
        "{second}"
    );
    // The end of the answers file closes with the state's path.
    let third = ask(dir.path(), &feats, "", 1);
    assert!(
        third.contains("no more answers") && third.contains("state.json"),
        "{third}"
    );
    // Another learner config is refused, naming both, and the state is left as it was.
    let before = std::fs::read(dir.path().join("state.json")).unwrap();
    let other = CONFIG.replace("threshold = 5.0", "threshold = 6.0");
    let (ok, _, err) = ask_with(dir.path(), &feats, &other, "one\n", 1);
    assert!(
        !ok && err.contains("state.json") && err.contains("5.0") && err.contains("6.0"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(dir.path().join("state.json")).unwrap(),
        before
    );
    let state = LearnerState::load(&dir.path().join("state.json")).unwrap();
    assert_eq!(state.class_names, vec!["zero", "seven", "eight"]);
    let asked: Vec<String> = serde_json::from_value(state.extra["asked"].clone()).unwrap();
    assert_eq!(asked.len(), 4);
    assert_eq!(state.increments, 4);

    // Independently of the learner: each class represents exactly the images of the instances
    // answered with it, and its clusters' count-weighted mean is their plain mean.
    let answered = [(0usize, 0usize), (1, 1), (2, 0), (3, 2)]; // (asked position, class)
    let row_instance = &file.instance;
    for (class, cc) in state.memory.classes.iter().enumerate() {
        assert_eq!(cc.label, class);
        let rows: Vec<usize> = answered
            .iter()
            .filter(|(_, c)| *c == class)
            .flat_map(|(k, _)| {
                let inst = file
                    .meta
                    .instances
                    .iter()
                    .position(|n| n == &asked[*k])
                    .unwrap();
                (0..row_instance.len()).filter(move |&r| row_instance[r] == inst as i64)
            })
            .collect();
        assert_eq!(cc.represented(), rows.len() as u64, "class {class}");
        for d in [0, 200, 400, 783] {
            let direct = rows
                .iter()
                .map(|&r| file.features[[r, d]] as f64)
                .sum::<f64>()
                / rows.len() as f64;
            let from_clusters = cc
                .clusters
                .iter()
                .map(|c| c.count as f64 * c.mean[d])
                .sum::<f64>()
                / cc.represented() as f64;
            assert!(
                (direct - from_clusters).abs() < 1e-9,
                "class {class} dim {d}: {direct} vs {from_clusters}"
            );
        }
    }

    // The same learning in one program: the asked instances, in order, with the same answers and
    // the same per-round generators (round 3 was skipped).
    let prep = curio_eval::Prepared::from_features(&file, None);
    let registry = Registry::with_builtins();
    let mut learner = registry.learner(&state.learner).unwrap();
    let answers = [(0u64, 0usize), (1, 1), (3, 0), (4, 2)];
    for (name, (round, label)) in asked.iter().zip(answers) {
        let i = prep.names.iter().position(|n| n == name).unwrap();
        learner
            .learn(
                prep.instances[i].view(),
                label,
                &mut seeded_rng(7, 300_000 + round),
            )
            .unwrap();
    }
    assert!(learner.memory() == &state.memory, "cluster memory differs");
    assert!(
        learner.classifier().state() == state.classifier,
        "classifier state differs"
    );

    // Saved and loaded: identical predictions.
    let restored = state.restore(&registry, Path::new("state.json")).unwrap();
    let a = learner.predict_proba(file.features.view()).unwrap();
    let b = restored.predict_proba(file.features.view()).unwrap();
    assert!(a
        .iter()
        .zip(b.iter())
        .all(|(x, y)| x.to_bits() == y.to_bits()));
}

#[test]
fn damaged_or_foreign_state_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.json");
    std::fs::write(&p, "{\"format\": \"curio-learner\", \"version\": 99}").unwrap();
    let e = LearnerState::load(&p).unwrap_err().to_string();
    assert!(e.contains("s.json") && e.contains("version"), "{e}");
    std::fs::write(&p, "{\"format\": \"curio-learner\", \"vers").unwrap();
    let e = LearnerState::load(&p).unwrap_err().to_string();
    assert!(e.contains("damaged"), "{e}");
    std::fs::write(&p, "{\"format\": \"other\"}").unwrap();
    assert!(LearnerState::load(&p)
        .unwrap_err()
        .to_string()
        .contains("not a Curio learner state"));
}
