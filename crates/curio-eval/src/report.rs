//! The markdown report and the CSV of per-increment results.

use curio_core::text::{fixed, signed};
use sha2::Digest;

use crate::{PairedDifference, Results, StrategySummary};

/// One row per (strategy, seed, increment).
pub fn csv(r: &Results) -> String {
    let mut s = String::from(
        "strategy,diagnostic,seed,increment,accuracy,classes_learned,fallback,novel_offered,novel_asked,gate\n",
    );
    for run in &r.runs {
        for i in &run.increments {
            s.push_str(&format!(
                "{},{},{},{},{:.6},{},{},{},{},{}\n",
                run.strategy,
                run.diagnostic,
                run.seed,
                i.increment,
                i.accuracy,
                i.classes_learned,
                i.fallback,
                i.novel_offered,
                i.novel_asked,
                i.gate.map_or(String::new(), |g| g.to_string())
            ));
        }
    }
    s
}

/// `mean [lo, hi]` with `digits` decimals (signed).
fn diff(p: &PairedDifference, digits: usize) -> String {
    match p.ci95 {
        Some([lo, hi]) => format!(
            "{} [{}, {}]",
            signed(p.mean, digits),
            signed(lo, digits),
            signed(hi, digits)
        ),
        None => format!("{} (one pair)", signed(p.mean, digits)),
    }
}

/// The paired comparisons with the baseline as markdown.
pub fn paired_table(r: &Results) -> String {
    let Some(first) = r.comparisons.first() else {
        return String::new();
    };
    let mut s = format!(
        "| strategy − {} | seeds paired | Δ average incremental accuracy [95% CI] | Δ all classes learned at [95% CI] |\n|---|---|---|---|\n",
        first.baseline
    );
    for c in &r.comparisons {
        s.push_str(&format!(
            "| {} | {} | {} | {} |\n",
            crate::strategy_label(&c.strategy, c.diagnostic),
            c.aia.pairs,
            diff(&c.aia, 4),
            diff(&c.all_classes, 1)
        ));
    }
    s
}

fn pct(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{:.0}%", 100.0 * v))
}

/// The gap closed with its 95% interval (none for the baseline and the bound, whose interval is
/// a point).
fn gap(x: &StrategySummary) -> String {
    match (x.gap_closed, x.gap_closed_ci95) {
        (Some(g), Some([lo, hi])) if hi > lo => {
            format!("{} [{}, {}]", pct(Some(g)), pct(Some(lo)), pct(Some(hi)))
        }
        (Some(g), None) if x.runs >= 2 => format!("{} [unbounded]", pct(Some(g))),
        (g, _) => pct(g),
    }
}

/// The summary table as markdown.
pub fn table(r: &Results) -> String {
    let mut s = String::from(
        "| strategy | runs | average incremental accuracy | all classes learned at (increment) | runs that learned all | final accuracy | random fallbacks | new-class picks | gate precision | gate recall | gap closed |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for x in &r.summaries {
        let all = match (x.all_classes_mean, x.all_classes_std) {
            (Some(m), Some(sd)) => format!("{} ± {}", fixed(m, 1), fixed(sd, 1)),
            _ => "never".into(),
        };
        let fin = x.accuracy_mean.last().map_or("-".into(), |m| {
            format!(
                "{} ± {}",
                fixed(*m, 4),
                fixed(*x.accuracy_std.last().unwrap(), 4)
            )
        });
        let d = &x.discovery;
        s.push_str(&format!(
            "| {} | {} | {} ± {} | {} | {}/{} | {} | {} | {}/{} | {} | {} | {} |\n",
            crate::strategy_label(&x.strategy, x.diagnostic),
            x.runs,
            fixed(x.aia_mean, 4),
            fixed(x.aia_std, 4),
            all,
            x.all_classes_reached,
            x.runs,
            fin,
            x.fallback_increments,
            d.novel_asked,
            d.novel_offered,
            pct(d.gate_precision),
            pct(d.gate_recall),
            gap(x)
        ));
    }
    s
}

/// The whole report.
pub fn markdown(r: &Results) -> String {
    let c = &r.config;
    let mut s = format!("# Curio evaluation: {}\n\n", c.name);
    let hash: String = sha2::Sha256::digest(serde_json::to_string(c).unwrap_or_default())
        .iter()
        .take(8)
        .map(|b| format!("{b:02x}"))
        .collect();
    s.push_str(&format!(
        "Curio {}, config sha256 `{hash}` (of the config as run, in results.json).\n\n",
        r.curio_version
    ));
    if let Some((path, meta)) = &r.features {
        s.push_str(&format!(
            "Data set `{}` ({}), backbone `{}` at {}x{} (weights sha256 `{}`), features `{}`.\n\n",
            meta.dataset,
            meta.split,
            meta.backbone,
            meta.image_size,
            meta.image_size,
            &meta.weight_sha256[..12.min(meta.weight_sha256.len())],
            path.display()
        ));
    }
    s.push_str(&format!(
        "Protocol: {} candidates shown, {} asked per increment, {} increments (reported: {}), seeds {:?}. Learner: {} / {} / {}.\n\n",
        c.protocol.candidates,
        c.protocol.ask,
        c.protocol.increments,
        c.protocol.report_first.map_or("all".to_string(), |n| format!("first {n}")),
        c.protocol.seeds,
        c.learner.clusterer.label(),
        c.learner.rehearsal.label(),
        c.learner.classifier.label()
    ));
    if let Some((_, meta)) = &r.features {
        // Files the features leave out: (list, one, many, what happened).
        for (files, one, many, why) in [
            (
                &meta.skipped,
                "unreadable image was",
                "unreadable images were",
                "skipped (--skip-unreadable)",
            ),
            (
                &meta.not_images,
                "file in an instance folder is not an image and was",
                "files in instance folders are not images and were",
                "left out of the data set",
            ),
        ] {
            if !files.is_empty() {
                let names: Vec<String> = files.iter().map(|p| format!("`{p}`")).collect();
                s.push_str(&format!(
                    "{} {why}: {}.\n\n",
                    curio_core::text::count(files.len(), one, many),
                    names.join(", ")
                ));
            }
        }
    }
    let ran = r.runs.iter().map(|x| x.increments.len()).min().unwrap_or(0);
    if ran < c.protocol.increments {
        s.push_str(&format!(
            "The pool of unlabeled instances ran out: runs stopped after {ran} of the {} increments asked for; every figure covers the increments actually run.\n\n",
            c.protocol.increments
        ));
    }
    match r.kernels.as_slice() {
        [] => {}
        [one] => s.push_str(&format!("Kernels: {one}.\n\n")),
        many => s.push_str(&format!(
            "Kernels: the runs come from {} kernel sets ({}): each run is exact, but the set is not bit-identical to one machine's.\n\n",
            many.len(),
            many.join("; ")
        )),
    }
    if let Some(c) = &r.calibration {
        s.push_str(&calibration_line(r, c));
    }
    s.push_str(&table(r));
    s.push_str(COLUMNS);
    if !r.comparisons.is_empty() {
        s.push_str(&format!(
            "\n## Paired differences against `{}`\n\n",
            r.comparisons[0].baseline
        ));
        s.push_str(&paired_table(r));
        s.push_str(PAIRED);
    }
    s.push_str("\n![Figure 3](fig3.png)\n");
    s
}

const COLUMNS: &str = "
Mean ± standard deviation over seeds (population). *Average incremental accuracy*: the mean test
accuracy over the reported increments of a run. *All classes learned at*: the first increment by
which every class of the data set had been asked about (mean over the runs that got there).
*Random fallbacks*: increments, over all runs, in which the strategy had no information (nothing
or, for classifier scores, one class learned) and chose at random. *New-class picks*: increments
in which a candidate of a class not yet learned was asked about, out of those in which one was
shown. *Gate precision*: of the increments in which a gated strategy's gate fired, the share whose
pick really was of a new class; *gate recall*: of the increments in which a new-class candidate
was shown, the share in which the gate fired and asked about one. *Gap closed*: how much of the
gap in *all classes learned at* between the baseline and the first diagnostic (the oracle-gated
bound) a strategy closes, `(baseline - strategy) / (baseline - bound)` of the means over all runs
(a run that never learned every class counts as `increments + 1`); 100% is the bound, 0% the
baseline. In brackets, its 95% interval over the seeds (Fieller's interval for the ratio of the
mean paired differences `baseline - strategy` and `baseline - bound`); *unbounded* where the gap
between the baseline and the bound is itself not different from 0 at that level. Strategies marked *(diagnostic)* read the candidates' true labels: they are bounds, not strategies.
";

const PAIRED: &str = "
Each seed fixes the candidate draws, so every strategy is compared with the baseline seed by
seed: the mean of the per-seed differences (strategy minus baseline) with a two-sided 95% paired-t
confidence interval, `mean ± t(0.975, n-1) · sd / sqrt(n)`. For the all-classes increment,
negative is better (sooner); a run that never learned every class counts as `increments + 1`.
An interval that excludes 0 is a difference the seeds support.
";

/// Which D calibration chose, on how many instances, and the classes they happened to be.
fn calibration_line(r: &Results, c: &crate::Calibration) -> String {
    let names = r.features.as_ref().map(|(_, m)| &m.classes);
    let classes: Vec<String> = c
        .per_class
        .iter()
        .enumerate()
        .filter(|(_, &n)| n > 0)
        .map(|(k, n)| match names.and_then(|v| v.get(k)) {
            Some(name) => format!("{name} {n}"),
            None => format!("class {k} {n}"),
        })
        .collect();
    format!(
        "Agg-Var threshold calibrated to D = {:.4} (memory ratio {:.3}) on {} drawn at random from the pool, from {}: {}.\n\n",
        c.threshold,
        c.memory_ratio,
        curio_core::text::count(c.instances.len(), "instance", "instances"),
        curio_core::text::count(classes.len(), "class", "classes"),
        classes.join(", ")
    )
}
