//! `curio ask` driven non-interactively: several rounds over two invocations (continuing from the
//! saved state) equal the same learning done in one program, and a saved state predicts the same.

use std::path::{Path, PathBuf};

use curio_core::seeded_rng;
use curio_registry::{LearnerState, Registry};

mod common;

const CONFIG: &str = r#"
name = "ask-test"
[dataset]
kind = "mnist"
root = "ROOT"
split = { group_size = 8, instances_per_class = 5, test_per_class = 10 }
[backbone]
kind = "efficientnet-lite0"
input_size = 32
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

/// The config for the shared MNIST, written into `dir`; `None` when the data is absent and
/// skipping was asked for.
fn config(dir: &Path, text: &str) -> Option<PathBuf> {
    let mnist = curio_testkit::system::shared("data/mnist")?;
    let cfg = dir.join("ask.toml");
    std::fs::write(&cfg, text.replace("ROOT", &mnist.display().to_string())).unwrap();
    Some(cfg)
}

/// Real features of the config's MNIST instances (EfficientNet-Lite0 at 32 px) made by
/// `curio extract` with a cache of the test's own in `dir/cache`.
fn features(dir: &Path) -> Option<PathBuf> {
    let cfg = config(dir, CONFIG)?;
    let out = dir.join("mnist.safetensors");
    common::extract_features(dir, &cfg, &out);
    Some(out)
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
    config_text: &str,
    answers: &str,
    rounds: usize,
) -> (bool, String, String) {
    let cfg = config(dir, config_text).unwrap();
    let ans = dir.join("answers.txt");
    std::fs::write(&ans, answers).unwrap();
    let out = common::curio(dir)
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
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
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
    // The question shows the learner's guess and copies of the images under names that say
    // nothing, never the instance's name or the image's source (which carry the digit).
    let file = curio_features::load(&feats).unwrap();
    assert!(
        second.contains("what is this instance?") && second.contains("my guess: `"),
        "{second}"
    );
    let shown: Vec<&str> = second
        .lines()
        .filter(|l| l.contains("state.json.images/question-"))
        .collect();
    assert!(!shown.is_empty(), "{second}");
    assert!(!second.contains("idx3-ubyte"), "{second}");
    // Each question replaces the last one's copies: those of question 5 are there to look at.
    let last: Vec<&&str> = shown.iter().filter(|l| l.contains("question-5-")).collect();
    assert!(!last.is_empty(), "{second}");
    for l in last {
        let img = image::open(Path::new(l.trim())).unwrap();
        assert_eq!((img.width(), img.height()), (28, 28), "{l}");
    }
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
        for d in [0, 200, 400, 1279] {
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
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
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

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn ask_refuses_foreign_features_and_refuses_early() {
    let dir = tempfile::tempdir().unwrap();
    let Some(feats) = features(dir.path()) else {
        return;
    };
    // A feature file of other instances (4 per class, not 5) is refused, naming the file.
    let other = CONFIG.replace("instances_per_class = 5", "instances_per_class = 4");
    let (ok, _, err) = ask_with(dir.path(), &feats, &other, "zero\n", 1);
    assert!(
        !ok && err.contains("mnist.safetensors") && err.contains("split"),
        "{err}"
    );
    assert!(!dir.path().join("state.json").exists());
    // Refusals that need no features come first: with the data set missing, the error is the
    // diagnostic strategy, or the state's other learner config, not the missing data.
    let gone = CONFIG.replace("ROOT", "/nonexistent/mnist");
    let oracle = gone.replace("kind = \"curiosity\"", "kind = \"oracle-novel\"");
    let (ok, _, err) = ask_with(dir.path(), &feats, &oracle, "zero\n", 1);
    assert!(
        !ok && err.contains("oracle-novel") && err.contains("diagnostic"),
        "{err}"
    );
    ask(dir.path(), &feats, "zero\n", 1);
    let learner = gone.replace("threshold = 5.0", "threshold = 6.0");
    let (ok, _, err) = ask_with(dir.path(), &feats, &learner, "zero\n", 1);
    assert!(
        !ok && err.contains("state.json") && err.contains("6.0"),
        "{err}"
    );
    // Asking compares nothing: an evaluation's baseline that is not among the strategies is
    // no reason to refuse.
    let baseline = format!("baseline = \"margin\"\n{CONFIG}");
    let (ok, out, err) = ask_with(dir.path(), &feats, &baseline, "zero\nundo\nzero\n", 2);
    assert!(ok, "{out}\n{err}");
    // `undo` takes the answer back and the same question comes again.
    assert!(out.contains("took back the last answer"), "{out}");
    assert_eq!(out.matches("question 2:").count(), 2, "{out}");
}

/// Features made elsewhere, with the image paths: `curio ask` asks about them and shows the
/// images, with no `[dataset]` in its config; without paths it asks all the same.
#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn ask_on_precomputed_features_shows_the_images_the_file_names() {
    let Some(eth) = curio_testkit::system::shared("data/eth80-128") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("images");
    common::small_eth80(&eth, &data);
    // "Your own features": each image's mean colour and its spread, computed here.
    let (mut rows, mut labels, mut instance, mut paths) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (k, (c, o)) in [
        ("apple", "apple1"),
        ("apple", "apple2"),
        ("cup", "cup1"),
        ("cup", "cup2"),
    ]
    .into_iter()
    .enumerate()
    {
        for (v, f) in curio_data::image_files(&data.join(c).join(o))
            .unwrap()
            .iter()
            .enumerate()
        {
            let img = image::open(f).unwrap().to_rgb8();
            let n = img.pixels().len() as f32;
            for ch in 0..3 {
                let mean = img.pixels().map(|p| p[ch] as f32).sum::<f32>() / n;
                let var = img
                    .pixels()
                    .map(|p| (p[ch] as f32 - mean).powi(2))
                    .sum::<f32>()
                    / n;
                rows.extend([mean / 255.0, var.sqrt() / 255.0]);
            }
            labels.push(i64::from(c == "cup"));
            instance.push(if v % 4 == 0 { -1 } else { k as i64 });
            // Relative to the features file's folder.
            paths.push(format!(
                "images/{c}/{o}/{}",
                f.file_name().unwrap().to_string_lossy()
            ));
        }
    }
    let n = labels.len();
    let arrays = curio_features::external::Arrays {
        features: ndarray::Array2::from_shape_vec((n, 6), rows).unwrap(),
        labels,
        instance,
        classes: vec!["apple".into(), "cup".into()],
        paths: Some(paths),
    };
    let feats = dir.path().join("mine.safetensors");
    curio_features::external::write(&arrays, &feats).unwrap();
    let cfg = dir.path().join("pre.toml");
    std::fs::write(
        &cfg,
        r#"name = "pre"
[backbone]
kind = "precomputed"
[learner]
clusterer = { kind = "agg-var", threshold = 0.05 }
rehearsal = { kind = "gaussian" }
classifier = { kind = "linear", epochs = 5 }
[protocol]
candidates = 2
increments = 1
seeds = [0]
[[strategies]]
kind = "margin"
"#,
    )
    .unwrap();
    let run = |feats: &Path, state: &str| {
        std::fs::write(dir.path().join("answers.txt"), "apple\ncup\n").unwrap();
        let out = common::curio(dir.path())
            .args(["ask", "--rounds", "2", "--config"])
            .arg(&cfg)
            .arg("--features")
            .arg(feats)
            .arg("--state")
            .arg(dir.path().join(state))
            .arg("--answers")
            .arg(dir.path().join("answers.txt"))
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(
            out.status.success(),
            "{text}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        text
    };
    // A file of the user's beside the question's copies stays; an old copy is replaced.
    let folder = dir.path().join("state.json.images");
    std::fs::create_dir_all(&folder).unwrap();
    std::fs::write(folder.join("my-notes.txt"), b"keep").unwrap();
    std::fs::write(folder.join("question-9-1.png"), b"old").unwrap();
    let text = run(&feats, "state.json");
    assert!(
        text.contains("question 2:") && text.contains("new class `cup`"),
        "{text}"
    );
    assert_eq!(std::fs::read(folder.join("my-notes.txt")).unwrap(), b"keep");
    assert!(!folder.join("question-9-1.png").exists());
    let shown: Vec<&str> = text
        .lines()
        .filter(|l| l.contains("state.json.images/question-2-"))
        .collect();
    assert!(!shown.is_empty(), "{text}");
    for l in shown {
        let img = image::open(Path::new(l.trim())).unwrap();
        assert_eq!((img.width(), img.height()), (128, 128), "{l}");
    }
    // The same features without paths: the questions come, with no image to show.
    let bare = curio_features::external::Arrays {
        paths: None,
        ..arrays
    };
    let feats2 = dir.path().join("bare.safetensors");
    curio_features::external::write(&bare, &feats2).unwrap();
    let text = run(&feats2, "bare.json");
    assert!(
        text.contains("question 2:") && !text.contains(".images/question-"),
        "{text}"
    );
}
