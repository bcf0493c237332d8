//! Per-strategy summaries over seeds: accuracy and classes per increment, average incremental
//! accuracy, when all classes were learned, how often the strategy asked about a new class, and
//! for gated strategies the gate's precision and recall against the labels.

use serde::{Deserialize, Serialize};

use crate::{IncrementRecord, RunRecord};

/// How often a new class was asked about, and how good a gate was, over all runs of a strategy.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Discovery {
    /// Increments (all runs) in which some candidate shown was of an unseen class.
    pub novel_offered: usize,
    /// Of those, increments in which an unseen-class candidate was asked about.
    pub novel_asked: usize,
    /// Increments in which the gate fired (gated strategies only).
    pub gate_fired: usize,
    /// Of those, increments in which the pick was really of an unseen class.
    pub gate_fired_novel: usize,
    /// `gate_fired_novel / gate_fired`: when the gate fires, how often it is right.
    pub gate_precision: Option<f64>,
    /// `gate_fired_novel / novel_offered`: of the chances to ask about a new class, the share the
    /// gate took.
    pub gate_recall: Option<f64>,
}

impl Discovery {
    fn of(runs: &[&RunRecord]) -> Self {
        let mut d = Discovery::default();
        let mut gated = false;
        for i in runs.iter().flat_map(|r| &r.increments) {
            d.novel_offered += i.novel_offered as usize;
            d.novel_asked += (i.novel_asked > 0) as usize;
            if let Some(fired) = i.gate {
                gated = true;
                d.gate_fired += fired as usize;
                d.gate_fired_novel += (fired && i.novel_asked > 0) as usize;
            }
        }
        if gated {
            let ratio = |a: usize, b: usize| (b > 0).then(|| a as f64 / b as f64);
            d.gate_precision = ratio(d.gate_fired_novel, d.gate_fired);
            d.gate_recall = ratio(d.gate_fired_novel, d.novel_offered);
        }
        d
    }
}

/// A strategy's name as every table, figure and comparison shows it: a diagnostic (one that
/// reads the true labels) is marked `(diagnostic)`.
pub fn strategy_label(name: &str, diagnostic: bool) -> String {
    if diagnostic {
        format!("{name} (diagnostic)")
    } else {
        name.to_string()
    }
}

/// Mean and standard deviation (population, over seeds) per strategy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StrategySummary {
    /// Strategy display name.
    pub strategy: String,
    /// The strategy reads labels (a diagnostic bound, not a real strategy).
    #[serde(default)]
    pub diagnostic: bool,
    /// Runs (seeds).
    pub runs: usize,
    /// Per reported increment: mean accuracy.
    pub accuracy_mean: Vec<f64>,
    /// Per reported increment: standard deviation of accuracy.
    pub accuracy_std: Vec<f64>,
    /// Per reported increment: mean classes learned.
    pub classes_mean: Vec<f64>,
    /// Per reported increment: standard deviation of classes learned.
    pub classes_std: Vec<f64>,
    /// Mean average incremental accuracy.
    pub aia_mean: f64,
    /// Its standard deviation.
    pub aia_std: f64,
    /// Mean increment at which all classes were learned (over the runs that got there).
    pub all_classes_mean: Option<f64>,
    /// Its standard deviation.
    pub all_classes_std: Option<f64>,
    /// Runs that learned every class within the increments.
    pub all_classes_reached: usize,
    /// Increments, over all runs, that fell back to random.
    pub fallback_increments: usize,
    /// New-class picks and the gate's record.
    #[serde(default)]
    pub discovery: Discovery,
    /// The share of the class-discovery gap between the baseline and the first diagnostic (the
    /// oracle-gated bound) that this strategy closes: `(b - s) / (b - o)` of the mean "all
    /// classes learned at" increments, a run that never learned every class counting as
    /// `increments + 1` (as in the paired comparison); `None` without both, or when the bound
    /// is not sooner.
    #[serde(default)]
    pub gap_closed: Option<f64>,
    /// Its 95% interval over the seeds that the strategy, the baseline and the bound all ran
    /// (Fieller's, [`crate::stats::ratio_ci95`]; the baseline's is 0% and the bound's 100%);
    /// `None` where the gap itself is not different from 0 at that level (the interval is
    /// unbounded) or fewer than 2 seeds pair.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gap_closed_ci95: Option<[f64; 2]>,
}

/// Fill in every summary's [`StrategySummary::gap_closed`] against `baseline` and the first
/// diagnostic strategy, from `runs` of `increments` increments.
pub fn close_gaps(
    summaries: &mut [StrategySummary],
    runs: &[RunRecord],
    baseline: &str,
    increments: usize,
) {
    let at = |name: &str| {
        let v: Vec<f64> = runs
            .iter()
            .filter(|r| r.strategy == name)
            .map(|r| crate::stats::all_at(r, increments + 1))
            .collect();
        (!v.is_empty()).then(|| mean_std(&v).0)
    };
    // Seed -> "all classes learned at" of one strategy's runs.
    let by_seed = |name: &str| -> std::collections::BTreeMap<u64, f64> {
        runs.iter()
            .filter(|r| r.strategy == name)
            .map(|r| (r.seed, crate::stats::all_at(r, increments + 1)))
            .collect()
    };
    let bound = summaries
        .iter()
        .find(|s| s.diagnostic)
        .map(|s| s.strategy.clone());
    let b = at(baseline);
    let o = bound.as_deref().and_then(at);
    let (b_seeds, o_seeds) = (by_seed(baseline), bound.as_deref().map(by_seed));
    for s in summaries.iter_mut() {
        s.gap_closed = match (b, o, at(&s.strategy)) {
            (Some(b), Some(o), Some(x)) if b > o => Some((b - x) / (b - o)),
            _ => None,
        };
        // Per seed: baseline minus strategy over baseline minus bound.
        let is_bound = bound.as_deref() == Some(s.strategy.as_str());
        s.gap_closed_ci95 = match (&o_seeds, s.gap_closed) {
            // 0% and 100% by definition.
            (Some(_), Some(_)) if s.strategy == baseline => Some([0.0, 0.0]),
            (Some(_), Some(_)) if is_bound => Some([1.0, 1.0]),
            (Some(o_seeds), Some(_)) => {
                let (num, den): (Vec<f64>, Vec<f64>) = by_seed(&s.strategy)
                    .iter()
                    .filter_map(|(seed, x)| {
                        let (b, o) = (b_seeds.get(seed)?, o_seeds.get(seed)?);
                        Some((b - x, b - o))
                    })
                    .unzip();
                crate::stats::ratio_ci95(&num, &den)
            }
            _ => None,
        };
    }
}

pub(crate) fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    (
        m,
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt(),
    )
}

/// Summarise the runs of each strategy (in the order given), over the first `report` increments.
pub fn summarise(
    runs: &[RunRecord],
    order: &[String],
    report: Option<usize>,
) -> Vec<StrategySummary> {
    order
        .iter()
        .map(|name| {
            let rs: Vec<&RunRecord> = runs.iter().filter(|r| &r.strategy == name).collect();
            let len = rs.iter().map(|r| r.increments.len()).min().unwrap_or(0);
            let len = report.unwrap_or(len).min(len);
            let col = |f: &dyn Fn(&IncrementRecord) -> f64| -> (Vec<f64>, Vec<f64>) {
                (0..len)
                    .map(|i| mean_std(&rs.iter().map(|r| f(&r.increments[i])).collect::<Vec<_>>()))
                    .unzip()
            };
            let (am, asd) = col(&|r| r.accuracy);
            let (cm, csd) = col(&|r| r.classes_learned as f64);
            let (aia_mean, aia_std) = mean_std(
                &rs.iter()
                    .map(|r| r.average_incremental_accuracy)
                    .collect::<Vec<_>>(),
            );
            let reached: Vec<f64> = rs
                .iter()
                .filter_map(|r| r.all_classes_at.map(|a| a as f64))
                .collect();
            let (acm, acs) = mean_std(&reached);
            StrategySummary {
                strategy: name.clone(),
                diagnostic: rs.iter().any(|r| r.diagnostic),
                runs: rs.len(),
                accuracy_mean: am,
                accuracy_std: asd,
                classes_mean: cm,
                classes_std: csd,
                aia_mean,
                aia_std,
                all_classes_mean: (!reached.is_empty()).then_some(acm),
                all_classes_std: (!reached.is_empty()).then_some(acs),
                all_classes_reached: reached.len(),
                fallback_increments: rs.iter().map(|r| r.fallback_increments).sum(),
                discovery: Discovery::of(&rs),
                gap_closed: None,
                gap_closed_ci95: None,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats::tests::run;

    #[test]
    fn the_gap_closed_comes_with_its_interval_over_the_paired_seeds() {
        // All classes learned at, per seed: baseline, bound and a strategy (seed 3's strategy
        // run never learned them all: it counts as 21).
        let (base, bound, mid) = (
            [18, 20, 15, 19, 17, 21],
            [9, 10, 8, 11, 9, 10],
            [12, 16, 11, 20, 12, 15],
        );
        let mut runs = Vec::new();
        for seed in 0..6 {
            let i = seed as usize;
            runs.push(run("margin", seed, 0.7, Some(base[i])));
            let mut o = run("oracle", seed, 0.8, Some(bound[i]));
            o.diagnostic = true;
            runs.push(o);
            runs.push(run("hybrid", seed, 0.75, (seed != 3).then_some(mid[i])));
        }
        let order = ["margin", "oracle", "hybrid"].map(String::from);
        let mut s = summarise(&runs, &order, None);
        close_gaps(&mut s, &runs, "margin", 20);
        let hybrid = &s[2];
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let at = |v: [usize; 6]| v.map(|x| x as f64);
        let mut m = at(mid);
        m[3] = 21.0;
        let (b, o) = (at(base), at(bound));
        let want = (mean(&b) - mean(&m)) / (mean(&b) - mean(&o));
        assert!((hybrid.gap_closed.unwrap() - want).abs() < 1e-12);
        let num: Vec<f64> = (0..6).map(|i| b[i] - m[i]).collect();
        let den: Vec<f64> = (0..6).map(|i| b[i] - o[i]).collect();
        let ci = hybrid.gap_closed_ci95.unwrap();
        assert_eq!(Some(ci), crate::stats::ratio_ci95(&num, &den));
        assert!(ci[0] < want && want < ci[1], "{ci:?} around {want}");
        // The baseline and the bound: points.
        assert_eq!(s[0].gap_closed_ci95, Some([0.0, 0.0]));
        assert_eq!(s[1].gap_closed_ci95, Some([1.0, 1.0]));
    }
}
