//! The markdown report and the CSV of per-increment results.

use crate::Results;

/// One row per (strategy, seed, increment).
pub fn csv(r: &Results) -> String {
    let mut s = String::from("strategy,seed,increment,accuracy,classes_learned,fallback\n");
    for run in &r.runs {
        for i in &run.increments {
            s.push_str(&format!(
                "{},{},{},{:.6},{},{}\n",
                run.strategy, run.seed, i.increment, i.accuracy, i.classes_learned, i.fallback
            ));
        }
    }
    s
}

/// The summary table as markdown.
pub fn table(r: &Results) -> String {
    let mut s = String::from(
        "| strategy | runs | average incremental accuracy | all classes learned at (increment) | runs that learned all | final accuracy | random fallbacks |\n|---|---|---|---|---|---|---|\n",
    );
    for x in &r.summaries {
        let all = match (x.all_classes_mean, x.all_classes_std) {
            (Some(m), Some(sd)) => format!("{m:.1} ± {sd:.1}"),
            _ => "never".into(),
        };
        let fin = x.accuracy_mean.last().map_or("-".into(), |m| {
            format!("{:.4} ± {:.4}", m, x.accuracy_std.last().unwrap())
        });
        s.push_str(&format!(
            "| {} | {} | {:.4} ± {:.4} | {} | {}/{} | {} | {} |\n",
            x.strategy,
            x.runs,
            x.aia_mean,
            x.aia_std,
            all,
            x.all_classes_reached,
            x.runs,
            fin,
            x.fallback_increments
        ));
    }
    s
}

/// The whole report.
pub fn markdown(r: &Results) -> String {
    let c = &r.config;
    let mut s = format!("# Curio evaluation: {}\n\n", c.name);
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
    if let Some((d, ratio)) = r.calibration {
        s.push_str(&format!("Agg-Var threshold calibrated to D = {d:.4} (memory ratio {ratio:.3} on the calibration instances).\n\n"));
    }
    s.push_str(&table(r));
    s.push_str("\nMean ± standard deviation over seeds. ![Figure 3](fig3.png)\n");
    s
}
