//! Paired statistics: the seed fixes the candidate draws, so two strategies run on the same seed
//! face the same pool order and can be compared seed by seed. Every difference here is
//! "strategy minus baseline" with a two-sided 95% paired-t confidence interval.

use serde::{Deserialize, Serialize};
use statrs::distribution::{ContinuousCDF, StudentsT};

use crate::RunRecord;

/// A mean paired difference with its 95% confidence interval.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedDifference {
    /// Number of pairs (seeds run by both).
    pub pairs: usize,
    /// Mean of the differences.
    pub mean: f64,
    /// Sample standard deviation of the differences (n - 1).
    pub sd: f64,
    /// The 95% paired-t interval `mean ± t(0.975, n-1) sd / sqrt(n)`; absent for one pair.
    pub ci95: Option<[f64; 2]>,
}

impl PairedDifference {
    /// The interval lies entirely above 0.
    pub fn above_zero(&self) -> bool {
        self.ci95.is_some_and(|[lo, _]| lo > 0.0)
    }

    /// The interval lies entirely below 0.
    pub fn below_zero(&self) -> bool {
        self.ci95.is_some_and(|[_, hi]| hi < 0.0)
    }
}

/// Paired t on the differences `a[i] - b[i]`; `None` when there are no pairs.
pub fn paired_t(a: &[f64], b: &[f64]) -> Option<PairedDifference> {
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let n = d.len();
    if n == 0 {
        return None;
    }
    let mean = d.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return Some(PairedDifference {
            pairs: 1,
            mean,
            sd: 0.0,
            ci95: None,
        });
    }
    let sd = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
    let t = StudentsT::new(0.0, 1.0, (n - 1) as f64)
        .expect("n - 1 >= 1 degrees of freedom")
        .inverse_cdf(0.975);
    let half = t * sd / (n as f64).sqrt();
    Some(PairedDifference {
        pairs: n,
        mean,
        sd,
        ci95: Some([mean - half, mean + half]),
    })
}

/// Fieller's 95% interval for the ratio `mean(num) / mean(den)` of `n` paired observations
/// (`num[i]` and `den[i]` from the same seed): the ratios `r` for which `mean(num) - r mean(den)`
/// is not different from 0 by a paired t test at that level. `None` for fewer than 2 pairs, and
/// when `mean(den)` is itself not different from 0 at that level (the set of such `r` is then
/// unbounded).
pub fn ratio_ci95(num: &[f64], den: &[f64]) -> Option<[f64; 2]> {
    let n = num.len().min(den.len());
    if n < 2 {
        return None;
    }
    let nf = n as f64;
    let (m1, m2) = (
        num[..n].iter().sum::<f64>() / nf,
        den[..n].iter().sum::<f64>() / nf,
    );
    // Variances and the covariance of the two means.
    let moment = |f: &dyn Fn(usize) -> f64| (0..n).map(f).sum::<f64>() / ((n - 1) as f64 * nf);
    let v11 = moment(&|i| (num[i] - m1).powi(2));
    let v22 = moment(&|i| (den[i] - m2).powi(2));
    let v12 = moment(&|i| (num[i] - m1) * (den[i] - m2));
    let t2 = StudentsT::new(0.0, 1.0, (n - 1) as f64)
        .expect("n - 1 >= 1 degrees of freedom")
        .inverse_cdf(0.975)
        .powi(2);
    // (m1 - r m2)^2 <= t^2 (v11 - 2 r v12 + r^2 v22), i.e. a r^2 - 2 b r + c <= 0.
    let a = m2 * m2 - t2 * v22;
    if a <= 0.0 {
        return None;
    }
    let b = m1 * m2 - t2 * v12;
    let c = m1 * m1 - t2 * v11;
    let root = (b * b - a * c).max(0.0).sqrt();
    Some([(b - root) / a, (b + root) / a])
}

/// One strategy against the baseline, seed by seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    /// The strategy.
    pub strategy: String,
    /// The baseline.
    pub baseline: String,
    /// The strategy reads labels (a diagnostic bound).
    pub diagnostic: bool,
    /// Average incremental accuracy, strategy minus baseline.
    pub aia: PairedDifference,
    /// Increment at which all classes were learned, strategy minus baseline (negative = sooner).
    /// A run that never learned every class counts as `increments + 1`.
    pub all_classes: PairedDifference,
    /// Test accuracy per reported increment, strategy minus baseline.
    pub accuracy: Vec<PairedDifference>,
}

/// The increment at which all classes were learned, `censor` when never.
pub(crate) fn all_at(r: &RunRecord, censor: usize) -> f64 {
    r.all_classes_at.unwrap_or(censor) as f64
}

/// `f` of the first and of the second run of every pair.
fn columns(
    pairs: &[(&RunRecord, &RunRecord)],
    f: impl Fn(&RunRecord) -> f64,
) -> (Vec<f64>, Vec<f64>) {
    pairs.iter().map(|(a, b)| (f(a), f(b))).unzip()
}

/// The paired differences (first minus second) of AIA and of the all-classes increment, a run
/// that never learns every class counting as `censor`.
fn aia_and_all_classes(
    pairs: &[(&RunRecord, &RunRecord)],
    censor: usize,
) -> Option<(PairedDifference, PairedDifference)> {
    let (a, b) = columns(pairs, |r| r.average_incremental_accuracy);
    let aia = paired_t(&a, &b)?;
    let (a, b) = columns(pairs, |r| all_at(r, censor));
    Some((aia, paired_t(&a, &b)?))
}

/// Compare every strategy in `order` but the baseline with `baseline`, over the first `report`
/// increments (all when `None`); `increments` is the protocol's length (for censoring).
pub fn compare(
    runs: &[RunRecord],
    order: &[String],
    baseline: &str,
    report: Option<usize>,
    increments: usize,
) -> Vec<Comparison> {
    let base: Vec<&RunRecord> = runs.iter().filter(|r| r.strategy == baseline).collect();
    let censor = increments + 1;
    order
        .iter()
        .filter(|s| s.as_str() != baseline)
        .filter_map(|name| {
            let pairs: Vec<(&RunRecord, &RunRecord)> = runs
                .iter()
                .filter(|r| &r.strategy == name)
                .filter_map(|r| base.iter().find(|b| b.seed == r.seed).map(|b| (r, *b)))
                .collect();
            let (aia, all_classes) = aia_and_all_classes(&pairs, censor)?;
            let len = pairs
                .iter()
                .map(|(a, b)| a.increments.len().min(b.increments.len()))
                .min()
                .unwrap_or(0);
            let len = report.unwrap_or(len).min(len);
            let accuracy = (0..len)
                .filter_map(|i| {
                    let (a, b) = columns(&pairs, |r| r.increments[i].accuracy);
                    paired_t(&a, &b)
                })
                .collect();
            Some(Comparison {
                strategy: name.clone(),
                baseline: baseline.to_string(),
                diagnostic: pairs[0].0.diagnostic,
                aia,
                all_classes,
                accuracy,
            })
        })
        .collect()
}

/// One strategy in two evaluations (e.g. before and after a change), seed by seed.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Between {
    /// The strategy.
    pub strategy: String,
    /// It reads the true labels (a diagnostic bound), in either file.
    pub diagnostic: bool,
    /// Average incremental accuracy, second minus first.
    pub aia: PairedDifference,
    /// The increment at which every class was learned, second minus first.
    pub all_classes: PairedDifference,
}

/// Every strategy of `order` run in both `first` and `second`, paired by seed (second minus
/// first); `increments` is the protocol's length (for censoring).
pub fn between(
    first: &[RunRecord],
    second: &[RunRecord],
    order: &[String],
    increments: usize,
) -> Vec<Between> {
    let censor = increments + 1;
    order
        .iter()
        .filter_map(|name| {
            let pairs: Vec<(&RunRecord, &RunRecord)> = second
                .iter()
                .filter(|r| &r.strategy == name)
                .filter_map(|r| {
                    first
                        .iter()
                        .find(|f| &f.strategy == name && f.seed == r.seed)
                        .map(|f| (r, f))
                })
                .collect();
            let (aia, all_classes) = aia_and_all_classes(&pairs, censor)?;
            Some(Between {
                strategy: name.clone(),
                diagnostic: pairs.iter().any(|(a, b)| a.diagnostic || b.diagnostic),
                aia,
                all_classes,
            })
        })
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    #[test]
    fn paired_t_matches_a_hand_computed_example() {
        // Differences 0.02, 0.01, 0.03, 0.00, 0.04: mean 0.02, sd sqrt(0.001 / 4) = 0.0158114,
        // t(0.975, 4) = 2.776445, half width 2.776445 * 0.0158114 / sqrt(5) = 0.0196324.
        let a = [0.82, 0.81, 0.83, 0.80, 0.84];
        let b = [0.80; 5];
        let p = paired_t(&a, &b).unwrap();
        assert_eq!(p.pairs, 5);
        assert!((p.mean - 0.02).abs() < 1e-12);
        assert!((p.sd - 0.015_811_388).abs() < 1e-8);
        let [lo, hi] = p.ci95.unwrap();
        assert!((lo - (0.02 - 0.019_632_4)).abs() < 1e-6, "{lo}");
        assert!((hi - (0.02 + 0.019_632_4)).abs() < 1e-6, "{hi}");
        assert!(p.above_zero() && !p.below_zero());
        // One pair: a mean, no interval; none: nothing.
        assert_eq!(paired_t(&[1.0], &[0.5]).unwrap().ci95, None);
        assert_eq!(paired_t(&[], &[]), None);
    }

    /// A run record with only what the statistics read.
    pub(crate) fn run(strategy: &str, seed: u64, aia: f64, all: Option<usize>) -> RunRecord {
        RunRecord {
            strategy: strategy.into(),
            diagnostic: false,
            seed,
            fingerprint: String::new(),
            increments: Vec::new(),
            average_incremental_accuracy: aia,
            all_classes_at: all,
            fallback_increments: 0,
            seconds: 0.0,
            kernels: String::new(),
        }
    }

    #[test]
    fn comparisons_pair_by_seed_and_censor_runs_that_never_finish() {
        let runs = vec![
            run("base", 1, 0.70, Some(10)),
            run("base", 2, 0.72, Some(12)),
            run("new", 2, 0.75, Some(8)),
            run("new", 1, 0.71, None),
            run("new", 3, 0.99, Some(1)), // no baseline run for seed 3: not paired
        ];
        let order = vec!["base".to_string(), "new".to_string()];
        let c = compare(&runs, &order, "base", None, 20);
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].aia.pairs, 2);
        assert!((c[0].aia.mean - 0.02).abs() < 1e-12); // (0.01 + 0.03) / 2
                                                       // Seed 1 never learned all: 21 - 10 = 11; seed 2: 8 - 12 = -4.
        assert!((c[0].all_classes.mean - 3.5).abs() < 1e-12);
    }

    #[test]
    fn the_ratio_interval_holds_the_ratios_a_paired_t_test_does_not_reject() {
        // Gaps closed per seed: baseline minus strategy, baseline minus bound.
        let num = [3.0, 5.0, 1.0, 4.0, 6.0, 2.0, 7.0, 5.0];
        let den = [6.0, 7.0, 4.0, 8.0, 9.0, 5.0, 9.0, 8.0];
        let [lo, hi] = ratio_ci95(&num, &den).unwrap();
        let point = num.iter().sum::<f64>() / den.iter().sum::<f64>();
        assert!(lo < point && point < hi, "{lo} {point} {hi}");
        // r lies inside exactly when the paired t interval of num - r den holds 0.
        let holds_zero = |r: f64| {
            let d: Vec<f64> = num.iter().zip(&den).map(|(a, b)| a - r * b).collect();
            let [a, b] = paired_t(&d, &[0.0; 8]).unwrap().ci95.unwrap();
            a <= 0.0 && 0.0 <= b
        };
        for (r, inside) in [
            (lo - 1e-6, false),
            (lo + 1e-6, true),
            (hi - 1e-6, true),
            (hi + 1e-6, false),
        ] {
            assert_eq!(holds_zero(r), inside, "r = {r} ({lo}, {hi})");
        }
        // The same differences: exactly 1; a denominator not away from 0: unbounded.
        assert_eq!(ratio_ci95(&den, &den), Some([1.0, 1.0]));
        assert_eq!(
            ratio_ci95(&num, &[1.0, -1.0, 2.0, -2.0, 1.0, -1.0, 0.5, -0.5]),
            None
        );
        assert_eq!(ratio_ci95(&[1.0], &[2.0]), None);
    }
}
