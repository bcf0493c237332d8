//! Class discovery end to end on real data (MNIST pixels grouped into instances): the oracle
//! diagnostics find a new class whenever one is shown and are marked as diagnostics, the hybrid
//! records its gate, the discovery bookkeeping agrees with the classes learned, and the paired
//! comparisons equal a computation from the run records.

use curio_eval::{evaluate, EvalConfig, EvalOptions};

const CONFIG: &str = r#"
name = "mnist-discovery"
baseline = "margin"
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
increments = 15
seeds = [0, 1, 2]
[[strategies]]
name = "margin"
kind = "margin"
[[strategies]]
name = "oracle-gate"
kind = "oracle-gate"
[[strategies]]
name = "oracle-novel"
kind = "oracle-novel"
[[strategies]]
name = "hybrid"
kind = "hybrid"
"#;

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn oracles_hybrid_and_paired_statistics_on_real_data() {
    let Some(prep) = curio_tests::mnist_instances(8) else {
        return;
    };
    let cfg = EvalConfig::parse(CONFIG, "discovery.toml".as_ref()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let res = evaluate(
        &cfg,
        &prep,
        dir.path(),
        &curio_registry::Registry::with_builtins(),
        &EvalOptions::default(),
    )
    .unwrap();
    for run in &res.runs {
        let oracle = run.strategy.starts_with("oracle");
        assert_eq!(run.diagnostic, oracle, "{}", run.strategy);
        let mut learned = 0;
        for i in &run.increments {
            // Classes learned grow by exactly the new-class picks (one pick per increment).
            assert_eq!(
                i.classes_learned,
                learned + i.novel_asked,
                "{} {i:?}",
                run.strategy
            );
            assert!(i.novel_asked <= 1 && (i.novel_asked == 0 || i.novel_offered));
            learned = i.classes_learned;
            if oracle {
                // A perfect novelty detector: a new class whenever one is shown.
                assert_eq!(
                    i.novel_asked, i.novel_offered as usize,
                    "{} {i:?}",
                    run.strategy
                );
                assert_eq!(i.gate, Some(i.novel_offered));
            }
            match run.strategy.as_str() {
                "hybrid" if i.increment > 1 => assert!(i.gate.is_some()),
                "margin" => assert_eq!(i.gate, None),
                _ => {}
            }
        }
    }
    // The oracle discovers faster than margin (classes learned, summed over increments and seeds).
    let area = |name: &str, seed: u64| {
        res.runs
            .iter()
            .find(|r| r.strategy == name && r.seed == seed)
            .unwrap()
            .increments
            .iter()
            .map(|i| i.classes_learned)
            .sum::<usize>()
    };
    let total = |name: &str| (0..3).map(|seed| area(name, seed)).sum::<usize>();
    assert!(
        total("oracle-gate") > total("margin"),
        "{} vs {}",
        total("oracle-gate"),
        total("margin")
    );
    let s = |name: &str| res.summaries.iter().find(|s| s.strategy == name).unwrap();
    assert!(s("oracle-gate").diagnostic && !s("hybrid").diagnostic);
    assert_eq!(s("oracle-gate").discovery.gate_precision, Some(1.0));
    assert_eq!(s("oracle-gate").discovery.gate_recall, Some(1.0));
    let h = &s("hybrid").discovery;
    assert!(
        h.gate_fired > 0 && h.gate_precision.is_some() && h.gate_recall.is_some(),
        "{h:?}"
    );
    // Paired comparisons: one per strategy but the baseline, equal to the per-seed differences.
    let names: Vec<&str> = res
        .comparisons
        .iter()
        .map(|c| c.strategy.as_str())
        .collect();
    assert_eq!(names, ["oracle-gate", "oracle-novel", "hybrid"]);
    for c in &res.comparisons {
        assert_eq!((c.baseline.as_str(), c.aia.pairs), ("margin", 3));
        let aia = |name: &str, seed| {
            res.runs
                .iter()
                .find(|r| r.strategy == name && r.seed == seed)
                .unwrap()
                .average_incremental_accuracy
        };
        let d: Vec<f64> = (0..3)
            .map(|seed| aia(&c.strategy, seed) - aia("margin", seed))
            .collect();
        let mean = d.iter().sum::<f64>() / 3.0;
        let sd = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 2.0).sqrt();
        let half = 4.302_652_7 * sd / 3f64.sqrt(); // t(0.975, 2)
        let [lo, hi] = c.aia.ci95.unwrap();
        assert!((c.aia.mean - mean).abs() < 1e-12);
        assert!((lo - (mean - half)).abs() < 1e-6 && (hi - (mean + half)).abs() < 1e-6);
        assert_eq!(c.accuracy.len(), 15);
    }
    let report = std::fs::read_to_string(dir.path().join("report.md")).unwrap();
    assert!(report.contains("oracle-gate (diagnostic)"), "{report}");
    assert!(
        report.contains(&format!(
            "Curio {}, config sha256 `",
            env!("CARGO_PKG_VERSION")
        )),
        "{report}"
    );
    assert!(
        report.contains("*Random fallbacks*") && report.contains("*Gate precision*"),
        "{report}"
    );
    assert!(
        report.contains("Paired differences against `margin`"),
        "{report}"
    );
    // Figure: increments and classes are labelled with integers (decimal labels belong to the
    // accuracy axes, within [-1, 1]).
    let svg = std::fs::read_to_string(dir.path().join("fig3.svg")).unwrap();
    let labels: Vec<&str> = svg
        .split("<text")
        .skip(1)
        .filter_map(|t| {
            t.split_once('>')
                .and_then(|(_, r)| r.split_once("</text>"))
                .map(|x| x.0.trim())
        })
        .collect();
    assert!(labels.contains(&"10"), "{labels:?}");
    for l in &labels {
        if let (true, Ok(v)) = (l.contains('.'), l.trim().parse::<f64>()) {
            assert!(v.abs() <= 1.0, "a fractional increment or class tick: {l}");
        }
    }
    let csv = std::fs::read_to_string(dir.path().join("results.csv")).unwrap();
    assert!(csv.starts_with("strategy,diagnostic,seed,increment"));
    // A baseline that names no strategy is refused before anything runs (when the components
    // are checked, before any feature is prepared; `curio ask` uses no baseline).
    let e = EvalConfig::parse(
        &CONFIG.replace("baseline = \"margin\"", "baseline = \"margn\""),
        "d.toml".as_ref(),
    )
    .unwrap()
    .check_components(&curio_registry::Registry::with_builtins())
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("d.toml") && e.contains("margn") && e.contains("\"hybrid\""),
        "{e}"
    );
}
