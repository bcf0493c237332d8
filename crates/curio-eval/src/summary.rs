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
    let b = at(baseline);
    let o = summaries
        .iter()
        .find(|s| s.diagnostic)
        .and_then(|s| at(&s.strategy));
    for s in summaries.iter_mut() {
        s.gap_closed = match (b, o, at(&s.strategy)) {
            (Some(b), Some(o), Some(x)) if b > o => Some((b - x) / (b - o)),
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
            }
        })
        .collect()
}
