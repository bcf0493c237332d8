//! The evaluation end to end on small real features (MNIST pixels grouped into instances):
//! resume after interruption gives identical results, bad configs are clear errors, and a
//! third-party strategy is used from a config with no change to Curio's crates.

use curio_eval::{evaluate, EvalConfig, EvalOptions, Prepared};

const CONFIG: &str = r#"
name = "mnist-pixels"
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
candidates = 5
ask = 1
increments = 12
seeds = [0, 1]
[[strategies]]
name = "curiosity"
kind = "curiosity"
[[strategies]]
name = "softmax"
kind = "softmax"
[[strategies]]
name = "diverse"
kind = "diverse-curiosity"
weight = 0.5
"#;

fn prepared() -> Option<Prepared> {
    curio_tests::mnist_instances(10)
}

/// Options whose progress lines and warnings are collected, and the collection.
fn collecting() -> (EvalOptions, std::sync::Arc<std::sync::Mutex<Vec<String>>>) {
    let lines = std::sync::Arc::new(std::sync::Mutex::new(Vec::<String>::new()));
    let sink = lines.clone();
    let opts = EvalOptions {
        log: Some(std::sync::Arc::new(move |l: &str| {
            sink.lock().unwrap().push(l.to_string())
        })),
        ..Default::default()
    };
    (opts, lines)
}

/// `evaluate` with the registry and default options, which must succeed.
fn evaluated(cfg: &EvalConfig, prep: &Prepared, out: &std::path::Path) -> curio_eval::Results {
    evaluate(cfg, prep, out, &registry(), &EvalOptions::default()).unwrap()
}

fn registry() -> curio_registry::Registry {
    let mut r = curio_registry::Registry::with_builtins();
    curio_query_diverse::register(&mut r);
    r
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn interrupted_evaluation_resumes_to_identical_results() {
    let Some(prep) = prepared() else { return };
    let cfg = EvalConfig::parse(CONFIG, "inline.toml".as_ref()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let whole = evaluated(&cfg, &prep, &dir.path().join("a"));
    let out = dir.path().join("b");
    let stop = EvalOptions {
        stop_after_runs: Some(2),
        ..Default::default()
    };
    assert!(evaluate(&cfg, &prep, &out, &registry(), &stop).is_err());
    let done = std::fs::read_dir(out.join("runs")).unwrap().count();
    assert_eq!(done, 2, "exactly the runs before the stop are kept");
    // A stop request (what Ctrl-C sets) starts no new run and says how far it got.
    let flag = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
    let asked = EvalOptions {
        stop: Some(flag),
        ..Default::default()
    };
    let e = evaluate(&cfg, &prep, &out, &registry(), &asked).unwrap_err();
    assert_eq!(
        e.to_string(),
        "interrupted: 2 of 6 runs finished; run the same command to resume"
    );
    assert_eq!(std::fs::read_dir(out.join("runs")).unwrap().count(), 2);
    let resumed = evaluated(&cfg, &prep, &out);
    let strip = |r: &curio_eval::Results| {
        r.runs
            .iter()
            .map(|x| {
                (
                    x.strategy.clone(),
                    x.seed,
                    x.increments.clone(),
                    x.average_incremental_accuracy,
                )
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(strip(&whole), strip(&resumed));
    assert_eq!(whole.summaries, resumed.summaries);
    for f in [
        "results.json",
        "results.csv",
        "report.md",
        "fig3.png",
        "fig3.svg",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    // Results are shared like the figures: 0644, not a temporary file's 0600.
    #[cfg(unix)]
    for f in ["results.json", "report.md", "runs"] {
        use std::os::unix::fs::PermissionsExt;
        let p = if f == "runs" {
            std::fs::read_dir(out.join("runs"))
                .unwrap()
                .next()
                .unwrap()
                .unwrap()
                .path()
        } else {
            out.join(f)
        };
        let mode = std::fs::metadata(&p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o644, "{}", p.display());
    }
    // Consistency: the CSV has one row per increment per run, and the summary matches the runs.
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 3 * 2 * 12);
    let s = &resumed.summaries[0];
    let mean: f64 = resumed
        .runs
        .iter()
        .filter(|r| r.strategy == s.strategy)
        .map(|r| r.average_incremental_accuracy)
        .sum::<f64>()
        / 2.0;
    assert!((s.aia_mean - mean).abs() < 1e-12);
    assert!(resumed
        .runs
        .iter()
        .all(|r| r.increments[0].fallback || r.strategy == "random"));
    // Learning works: after 12 of 100 instances accuracy over all 10 digits is well above
    // chance (0.1) and has risen from the first increment.
    let (first, last) = (s.accuracy_mean[0], *s.accuracy_mean.last().unwrap());
    assert!(last > 0.25 && last > first + 0.1, "{:?}", s.accuracy_mean);
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn unknown_strategy_or_key_is_a_clear_error() {
    let Some(prep) = prepared() else { return };
    let bad = CONFIG.replace("kind = \"softmax\"", "kind = \"sofmax\"");
    let cfg = EvalConfig::parse(&bad, "bad.toml".as_ref()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let run_err = |cfg: &EvalConfig| {
        evaluate(cfg, &prep, dir.path(), &registry(), &EvalOptions::default())
            .err()
            .unwrap()
            .to_string()
    };
    let e = run_err(&cfg);
    assert!(e.contains("sofmax") && e.contains("softmax"), "{e}");
    // A config built in code is checked as a parsed one is, before any run.
    let mut twice = EvalConfig::parse(CONFIG, "c.toml".as_ref()).unwrap();
    twice.protocol.seeds = vec![1, 1];
    let e = run_err(&twice);
    assert!(e.contains("protocol.seeds lists seed 1 twice"), "{e}");
    assert!(!dir.path().join("runs").exists(), "no run was started");
    let bad = CONFIG.replace("increments = 12", "increments = 12\nincrement = 3");
    let e = EvalConfig::parse(&bad, "bad.toml".as_ref())
        .unwrap_err()
        .to_string();
    assert!(e.contains("bad.toml") && e.contains("increment"), "{e}");
    let bad = CONFIG.replace("weight = 0.5", "weight = -1.0");
    let cfg = EvalConfig::parse(&bad, "bad.toml".as_ref()).unwrap();
    let e = run_err(&cfg);
    assert!(e.contains("weight") && e.contains("-1"), "{e}");
    // Values are named as written, before anything runs.
    for (from, to, want) in [
        (
            "seeds = [0, 1]",
            "seeds = [0, 1]\nreport_first = 0",
            "protocol.report_first = 0",
        ),
        (
            // A seed listed twice would count its runs twice in every paired statistic.
            "seeds = [0, 1]",
            "seeds = [0, 1, 0]",
            "protocol.seeds lists seed 0 twice",
        ),
        (
            "[protocol]",
            "[calibrate]\nmemory_ratio = 1.5\n[protocol]",
            "calibrate.memory_ratio = 1.5",
        ),
        (
            "rehearsal = {",
            "max_clusters = 0\nrehearsal = {",
            "learner.max_clusters = 0",
        ),
        (
            "root = \"unused\"",
            "root = \"unused\"\nsplit = { group_size = 0 }",
            "dataset.split.group_size = 0",
        ),
        (
            "kind = \"mnist\"\nroot = \"unused\"",
            "kind = \"core50\"\nroot = \"unused\"\nsplit = { test_sessions = [3, 12] }",
            "dataset.split.test_sessions = [3, 12]: CORe50's sessions are 1..=11",
        ),
    ] {
        let e = EvalConfig::parse(&CONFIG.replace(from, to), "bad.toml".as_ref())
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad.toml") && e.contains(want), "{e}");
    }
    // A negative threshold is an error even though calibration would replace it.
    let bad = CONFIG
        .replace("threshold = 5.0", "threshold = -2.0")
        .replace("[protocol]", "[calibrate]\nmemory_ratio = 0.3\n[protocol]");
    let cfg = EvalConfig::parse(&bad, "bad.toml".as_ref()).unwrap();
    let e = run_err(&cfg);
    assert!(
        e.contains("[learner]") && e.contains("threshold") && e.contains("-2"),
        "{e}"
    );
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn another_report_window_is_not_reused() {
    let Some(prep) = prepared() else { return };
    let dir = tempfile::tempdir().unwrap();
    let run = |extra: &str| {
        let text = CONFIG.replace("seeds = [0, 1]", &format!("seeds = [0]{extra}"));
        let cfg = EvalConfig::parse(&text, "w.toml".as_ref()).unwrap();
        evaluated(&cfg, &prep, dir.path())
    };
    let all = run("");
    let first = run("\nreport_first = 4");
    for (a, b) in all.runs.iter().zip(&first.runs) {
        // Same increments, but the average covers the new window: the run was not reused.
        assert_eq!(a.increments, b.increments);
        let mean4 = a.increments[..4].iter().map(|i| i.accuracy).sum::<f64>() / 4.0;
        assert!(
            (b.average_incremental_accuracy - mean4).abs() < 1e-12,
            "{}",
            b.strategy
        );
        assert_ne!(a.fingerprint, b.fingerprint);
    }
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn progress_lines_warnings_and_resume_are_reported() {
    let Some(prep) = prepared() else { return };
    let dir = tempfile::tempdir().unwrap();
    // 100 instances in the pool and 105 increments asked for: the pool runs out.
    let text = CONFIG
        .replace("seeds = [0, 1]", "seeds = [0]")
        .replace("increments = 12", "increments = 105")
        .replace(
            "classifier = { kind = \"linear\", epochs = 5 }",
            "classifier = { kind = \"nearest-centroid\" }",
        );
    let text = format!("{}\n", &text[..text.find("[[strategies]]").unwrap()])
        + "[[strategies]]\nkind = \"random\"\n";
    let cfg = EvalConfig::parse(&text, "p.toml".as_ref()).unwrap();
    let (opts, lines) = collecting();
    let res = evaluate(&cfg, &prep, dir.path(), &registry(), &opts).unwrap();
    assert_eq!(res.runs[0].increments.len(), 100);
    let said = lines.lock().unwrap().join("\n");
    assert!(
        said.contains("  random seed 0: average incremental accuracy"),
        "{said}"
    );
    assert!(
        said.contains("warning: the pool ran out: some runs stopped after 100 of protocol.increments = 105 increments"),
        "{said}"
    );
    let report = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(
        report.contains("runs stopped after 100 of the 105 increments"),
        "{report}"
    );
    lines.lock().unwrap().clear();
    evaluate(&cfg, &prep, dir.path(), &registry(), &opts).unwrap();
    let said = lines.lock().unwrap().join("\n");
    assert!(said.contains("reusing 1 finished runs from"), "{said}");
    assert!(
        !said.contains("random seed 0:"),
        "nothing recomputed: {said}"
    );
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn runs_on_other_features_are_not_reused() {
    let Some(mut prep) = prepared() else { return };
    let dir = tempfile::tempdir().unwrap();
    let text = CONFIG.replace("seeds = [0, 1]", "seeds = [0]");
    let cfg = EvalConfig::parse(&text, "f.toml".as_ref()).unwrap();
    let run = |prep: &Prepared| evaluated(&cfg, prep, dir.path());
    let first = run(&prep);
    // The same instances, names and sources; one feature value changed (an image replaced).
    prep.instances[3][[0, 400]] += 0.5;
    let second = run(&prep);
    for (a, b) in first.runs.iter().zip(&second.runs) {
        assert_ne!(a.fingerprint, b.fingerprint, "{}", a.strategy);
    }
}

#[test]
fn run_files_that_would_collide_are_refused_by_name() {
    let text = CONFIG
        .replace("name = \"curiosity\"", "name = \"margin v2\"")
        .replace("name = \"softmax\"", "name = \"margin_v2\"");
    let e = EvalConfig::parse(&text, "names.toml".as_ref())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("names.toml") && e.contains("\"margin v2\"") && e.contains("\"margin_v2\""),
        "{e}"
    );
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn a_diagnostic_is_never_the_baseline() {
    let oracle = "[[strategies]]\nname = \"oracle\"\nkind = \"oracle-novel\"\n";
    let first = CONFIG.replacen("[[strategies]]", &format!("{oracle}[[strategies]]"), 1);
    // Named as the baseline: refused, naming it, before anything runs.
    let named = format!("baseline = \"oracle\"\n{first}");
    let cfg = EvalConfig::parse(&named, "b.toml".as_ref()).unwrap();
    let e = cfg.check_components(&registry()).unwrap_err().to_string();
    assert!(
        e.contains("b.toml") && e.contains("baseline = \"oracle\"") && e.contains("diagnostic"),
        "{e}"
    );
    // Listed first with no baseline given: the first label-free strategy is the baseline.
    let Some(prep) = prepared() else { return };
    let text = first
        .replace("seeds = [0, 1]", "seeds = [0, 1, 2]")
        .replace("increments = 12", "increments = 40");
    let cfg = EvalConfig::parse(&text, "b.toml".as_ref()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let res = evaluated(&cfg, &prep, dir.path());
    assert!(res.comparisons.iter().all(|c| c.baseline == "curiosity"));
    let oracle = res
        .comparisons
        .iter()
        .find(|c| c.strategy == "oracle")
        .unwrap();
    assert!(oracle.diagnostic);
    let report = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(report.contains("oracle (diagnostic)"), "{report}");
    // The gap closed: 0% for the baseline, 100% for the bound, the ratio of means in between.
    let at = |name: &str| {
        let s = res.summaries.iter().find(|s| s.strategy == name).unwrap();
        let v: Vec<f64> = res
            .runs
            .iter()
            .filter(|r| r.strategy == name)
            .map(|r| r.all_classes_at.unwrap_or(41) as f64)
            .collect();
        (v.iter().sum::<f64>() / v.len() as f64, s.gap_closed)
    };
    let ((b, gb), (o, go), (x, gx)) = (at("curiosity"), at("oracle"), at("softmax"));
    assert!(o < b, "the oracle finds every class sooner: {o} vs {b}");
    assert_eq!(gb, Some(0.0));
    assert_eq!(go, Some(1.0));
    assert!((gx.unwrap() - (b - x) / (b - o)).abs() < 1e-12);
    assert!(report.contains("| gap closed |"), "{report}");
    // Three seeds do not bound its interval (t(0.975, 2) = 4.3): the report says so.
    let s = res
        .summaries
        .iter()
        .find(|s| s.strategy == "softmax")
        .unwrap();
    assert_eq!(s.gap_closed_ci95, None);
    let cell = format!("{:.0}% [unbounded] |", 100.0 * gx.unwrap());
    assert!(report.contains(&cell), "{cell} in {report}");
    let json = std::fs::read_to_string(dir.path().join("results.json")).unwrap();
    assert!(json.contains("\"gap_closed\""));
}

/// Records what a label-free strategy is shown: each candidate's id, label and first feature row.
#[derive(Debug, Default)]
struct Recorder(Shown);

/// Each candidate shown: its id, its label, its first feature row.
type Shown = std::sync::Arc<std::sync::Mutex<Vec<(usize, Option<usize>, Vec<f32>)>>>;

impl curio_core::QueryStrategy for Recorder {
    fn name(&self) -> &str {
        "recorder"
    }
    fn scores(
        &self,
        _: &dyn curio_core::LearnerView,
        candidates: &[curio_core::Candidate<'_>],
    ) -> curio_core::Result<Option<Vec<f64>>> {
        let mut seen = self.0.lock().unwrap();
        for c in candidates {
            seen.push((c.id, c.label, c.features.row(0).to_vec()));
        }
        Ok(None)
    }
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn label_free_strategies_see_no_labels_and_ids_that_say_nothing_of_the_class() {
    let Some(prep) = prepared() else { return };
    let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let mut reg = registry();
    let l = log.clone();
    reg.register_query(
        "recorder",
        Box::new(move |_| Ok(Box::new(Recorder(l.clone())) as Box<dyn curio_core::QueryStrategy>)),
    );
    let text = CONFIG
        .replace("seeds = [0, 1]", "seeds = [3]")
        .replace("increments = 12", "increments = 40");
    let mut cfg = EvalConfig::parse(&text, "r.toml".as_ref()).unwrap();
    cfg.strategies.truncate(1);
    cfg.strategies[0].component = curio_registry::Component::kind("recorder");
    let dir = tempfile::tempdir().unwrap();
    evaluate(&cfg, &prep, dir.path(), &reg, &EvalOptions::default()).unwrap();
    let seen = log.lock().unwrap();
    assert_eq!(seen.len(), 200);
    // The class of each candidate, found by its features; ids are class-ordered no more than
    // chance: of the pairs with id a < id b, about half have class a <= class b... plus ties.
    let class_of = |row: &[f32]| {
        let i = prep
            .instances
            .iter()
            .position(|x| x.row(0).to_vec() == row)
            .unwrap();
        prep.labels[i]
    };
    let pts: Vec<(usize, usize)> = seen
        .iter()
        .map(|(id, label, row)| {
            assert_eq!(*label, None, "a label-free strategy was given a label");
            (*id, class_of(row))
        })
        .collect();
    let (mut concordant, mut pairs) = (0usize, 0usize);
    for a in &pts {
        for b in &pts {
            if a.0 < b.0 && a.1 != b.1 {
                pairs += 1;
                concordant += (a.1 < b.1) as usize;
            }
        }
    }
    let share = concordant as f64 / pairs as f64;
    assert!(
        (0.35..0.65).contains(&share),
        "ids predict the class order: {share:.3}"
    );
}

#[test]
fn a_bad_component_parameter_names_the_file_and_the_line() {
    let registry = registry();
    // (the key as written, a typo of it, what else the message names)
    for (key, typo, section) in [
        ("threshold = 5.0", "threshhold", "[learner]"),
        ("weight = 0.5", "wieght", "strategies[2]"),
    ] {
        let bad = CONFIG.replace(key, &key.replacen(&key[..key.find(' ').unwrap()], typo, 1));
        let cfg = EvalConfig::parse(&bad, "configs/mine.toml".as_ref()).unwrap();
        let e = cfg.check_components(&registry).unwrap_err().to_string();
        let line = bad.lines().position(|l| l.contains(typo)).unwrap() + 1;
        assert!(
            e.contains("configs/mine.toml")
                && e.contains(&format!("line {line}"))
                && e.contains(typo)
                && e.contains(section),
            "{e}"
        );
    }
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn runs_record_their_kernels_and_mixed_kernels_are_reported() {
    let Some(prep) = prepared() else { return };
    let dir = tempfile::tempdir().unwrap();
    let cfg = EvalConfig::parse(CONFIG, "k.toml".as_ref()).unwrap();
    let res = evaluated(&cfg, &prep, dir.path());
    let here = curio_core::kernels::describe();
    assert!(res.runs.iter().all(|r| r.kernels == here));
    assert_eq!(res.kernels, vec![here.clone()]);
    // One run file as if computed on another machine: reused, and the mix is said.
    let run = dir.path().join("runs/softmax-seed1.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&run).unwrap()).unwrap();
    v["kernels"] = "x86_64 avx2 fma (another CPU)".into();
    std::fs::write(&run, v.to_string()).unwrap();
    let (opts, lines) = collecting();
    let res = evaluate(&cfg, &prep, dir.path(), &registry(), &opts).unwrap();
    assert_eq!(res.kernels.len(), 2);
    let said = lines.lock().unwrap().join("\n");
    assert!(
        said.contains("2 kernel sets") && said.contains("another CPU"),
        "{said}"
    );
    let report = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(report.contains("2 kernel sets"), "{report}");
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn calibration_samples_the_pool_not_the_first_classes() {
    let Some(prep) = prepared() else { return };
    // The index is ordered by class: its first 10 instances are one class.
    assert!(prep.labels[..10].iter().all(|&l| l == prep.labels[0]));
    let text = CONFIG.replace(
        "[protocol]",
        "[calibrate]\nmemory_ratio = 0.3\ninstances = 10\n[protocol]",
    );
    let cfg = EvalConfig::parse(&text, "cal.toml".as_ref()).unwrap();
    let mut first = cfg.clone();
    let c = curio_eval::calibrate(&mut first, &prep).unwrap().unwrap();
    assert_eq!(c.instances.len(), 10);
    assert_eq!(c.per_class.iter().sum::<usize>(), 10);
    let drawn = c.per_class.iter().filter(|&&n| n > 0).count();
    assert!(drawn >= 3, "the sample came from {drawn} classes: {c:?}");
    // Seeded: the same seed gives the same sample and D, another seed another sample.
    let mut again = cfg.clone();
    assert_eq!(
        curio_eval::calibrate(&mut again, &prep).unwrap(),
        Some(c.clone())
    );
    let mut other = EvalConfig::parse(
        &text.replace("instances = 10", "instances = 10\nseed = 1"),
        "cal.toml".as_ref(),
    )
    .unwrap();
    let o = curio_eval::calibrate(&mut other, &prep).unwrap().unwrap();
    assert_ne!(o.instances, c.instances);
    // The report says which classes the sample came from and the D found.
    let dir = tempfile::tempdir().unwrap();
    let mut short = cfg.clone();
    short.strategies.truncate(1);
    short.protocol.seeds = vec![0];
    evaluated(&short, &prep, dir.path());
    let report = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    let line = report
        .lines()
        .find(|l| l.contains("calibrated to D"))
        .unwrap();
    assert!(line.contains(&format!("D = {:.4}", c.threshold)), "{line}");
    assert!(line.contains(&format!("from {drawn} classes")), "{line}");
}

/// A default that "changes in code" between two evaluations: what a `tunable` strategy is
/// built with when its section leaves `weight` out.
static TUNABLE_DEFAULT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(1);

/// Each candidate's id times `weight` (the order, and so the run, is the same for any weight).
#[derive(Debug)]
struct Tunable {
    weight: u32,
}

impl curio_core::QueryStrategy for Tunable {
    fn name(&self) -> &str {
        "tunable"
    }
    fn scores(
        &self,
        _learner: &dyn curio_core::LearnerView,
        candidates: &[curio_core::Candidate<'_>],
    ) -> curio_core::Result<Option<Vec<f64>>> {
        let w = self.weight as f64;
        Ok(Some(candidates.iter().map(|c| c.id as f64 * w).collect()))
    }
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn a_default_changed_in_code_is_a_new_run_and_a_parameter_as_written_counts_too() {
    let prep = prepared().expect("MNIST in ../shared");
    let dir = tempfile::tempdir().unwrap();
    let text = CONFIG.replace("seeds = [0, 1]", "seeds = [0]");
    let text = format!("{}\n", &text[..text.find("[[strategies]]").unwrap()]);
    let run = |strategy: &str| {
        let mut r = registry();
        r.register_query(
            "tunable",
            Box::new(|c: &curio_registry::Component| {
                let weight = match c.params.get("weight") {
                    Some(v) => v.as_integer().unwrap_or(0) as u32,
                    None => TUNABLE_DEFAULT.load(std::sync::atomic::Ordering::SeqCst),
                };
                Ok(Box::new(Tunable { weight }) as Box<dyn curio_core::QueryStrategy>)
            }),
        );
        let t = text.clone()
            + &format!("[[strategies]]\nname = \"t\"\nkind = \"tunable\"\n{strategy}\n");
        let cfg = EvalConfig::parse(&t, "d.toml".as_ref()).unwrap();
        let (opts, lines) = collecting();
        let res = evaluate(&cfg, &prep, dir.path(), &r, &opts).unwrap();
        let reused = lines
            .lock()
            .unwrap()
            .iter()
            .any(|l| l.contains("reusing 1 finished runs"));
        (res.runs[0].fingerprint.clone(), reused)
    };
    let (first, reused) = run("");
    assert!(!reused);
    assert_eq!(run(""), (first.clone(), true), "nothing changed: reused");
    // The code's default moves from 1 to 2: the stored run was made with 1, so it is not reused.
    TUNABLE_DEFAULT.store(2, std::sync::atomic::Ordering::SeqCst);
    let (changed, reused) = run("");
    assert_ne!(changed, first);
    assert!(!reused, "a run made with the old default was reused");
    // A parameter as written counts even where the built strategy does not show it.
    let (written, reused) = run("note = \"v2\"");
    assert_ne!(written, changed);
    assert!(!reused);
}

/// A strategy that fails at its first choice, counting its calls.
#[derive(Debug)]
struct Fails(std::sync::Arc<std::sync::atomic::AtomicUsize>);

impl curio_core::QueryStrategy for Fails {
    fn name(&self) -> &str {
        "fails"
    }
    fn scores(
        &self,
        _: &dyn curio_core::LearnerView,
        _: &[curio_core::Candidate<'_>],
    ) -> curio_core::Result<Option<Vec<f64>>> {
        self.0.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        // Long enough that the runs under way overlap.
        std::thread::sleep(std::time::Duration::from_millis(50));
        Err(curio_core::CurioError::Other("the strategy broke".into()))
    }
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn a_failing_run_stops_the_evaluation_instead_of_running_every_other_first() {
    let Some(prep) = prepared() else { return };
    let cfg = CONFIG
        .replace(
            "seeds = [0, 1]",
            "seeds = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]",
        )
        .replace(
            "name = \"softmax\"\nkind = \"softmax\"",
            "name = \"fails\"\nkind = \"fails\"",
        );
    let cfg = EvalConfig::parse(&cfg, "inline.toml".as_ref()).unwrap();
    let calls = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let mut r = registry();
    let c = calls.clone();
    r.register_query(
        "fails",
        Box::new(move |_| Ok(Box::new(Fails(c.clone())) as Box<dyn curio_core::QueryStrategy>)),
    );
    let dir = tempfile::tempdir().unwrap();
    let e = evaluate(&cfg, &prep, dir.path(), &r, &EvalOptions::default()).unwrap_err();
    assert!(e.to_string().contains("the strategy broke"), "{e}");
    let n = calls.load(std::sync::atomic::Ordering::SeqCst);
    // Each failing run calls it once; after the first failure only the runs under way finish.
    assert!(
        n <= rayon::current_num_threads(),
        "{n} failing runs of 12 started on {} threads",
        rayon::current_num_threads()
    );
}
