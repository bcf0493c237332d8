use curio_core::{
    random_selection, Candidate, Checked, LearnerView, ParamError, QueryStrategy, Result, Selection,
};
use rand::RngCore;
use serde::{Deserialize, Serialize};

/// Which classifier-based score.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum UncertaintyKind {
    /// Ask about the lowest mean max-softmax probability (uncertainty sampling; the baseline).
    LeastConfident,
    /// Ask about the highest mean max-softmax probability (the paper's literal wording).
    MostConfident,
    /// Ask about the highest mean entropy of the softmax.
    Entropy,
    /// Ask about the smallest mean top-1 minus top-2 margin.
    Margin,
    /// Ask about the candidate whose images the head disagrees on most: the entropy of their
    /// mean softmax minus their mean entropy (the images as a committee; 0 when they agree).
    Disagreement,
}

/// Parameters of [`Uncertainty`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UncertaintyParams {
    /// The score.
    pub score: UncertaintyKind,
}

impl Checked for UncertaintyParams {
    type Output = Uncertainty;
    fn check(&self) -> Result<Uncertainty, ParamError> {
        Ok(Uncertainty { kind: self.score })
    }
}

/// Classifier-based uncertainty: per image a score from the current softmax, averaged over the
/// candidate's images. Needs at least two learned classes; before that, no information.
#[derive(Debug, Clone, PartialEq)]
pub struct Uncertainty {
    kind: UncertaintyKind,
}

impl Uncertainty {
    /// A strategy of `kind`.
    pub fn new(kind: UncertaintyKind) -> Self {
        Self { kind }
    }
}

fn per_image(kind: UncertaintyKind, p: ndarray::ArrayView1<'_, f32>) -> f64 {
    let mut sorted: Vec<f64> = p.iter().map(|&v| v as f64).collect();
    sorted.sort_by(|a, b| b.partial_cmp(a).unwrap_or(std::cmp::Ordering::Equal));
    match kind {
        UncertaintyKind::LeastConfident => -sorted[0],
        UncertaintyKind::MostConfident => sorted[0],
        UncertaintyKind::Entropy => entropy(sorted.iter().copied()),
        UncertaintyKind::Margin => -(sorted[0] - sorted.get(1).copied().unwrap_or(0.0)),
        UncertaintyKind::Disagreement => unreachable!("a candidate-level score"),
    }
}

fn entropy(p: impl Iterator<Item = f64>) -> f64 {
    -p.filter(|&v| v > 0.0).map(|v| v * v.ln()).sum::<f64>()
}

/// `H(mean_i p_i) − mean_i H(p_i)` over the rows of `p` (the Jensen–Shannon divergence of the
/// images' predictions; never below 0 up to rounding).
fn disagreement(p: ndarray::ArrayView2<'_, f32>) -> f64 {
    let n = p.nrows().max(1) as f64;
    let mean = p.mapv(|v| v as f64).sum_axis(ndarray::Axis(0)) / n;
    let mean_h = p
        .rows()
        .into_iter()
        .map(|r| entropy(r.iter().map(|&v| v as f64)))
        .sum::<f64>()
        / n;
    (entropy(mean.iter().copied()) - mean_h).max(0.0)
}

impl QueryStrategy for Uncertainty {
    fn name(&self) -> &str {
        match self.kind {
            UncertaintyKind::LeastConfident => "softmax",
            UncertaintyKind::MostConfident => "softmax-highest",
            UncertaintyKind::Entropy => "entropy",
            UncertaintyKind::Margin => "margin",
            UncertaintyKind::Disagreement => "disagreement",
        }
    }

    fn scores(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
    ) -> Result<Option<Vec<f64>>> {
        if learner.memory().n_classes() < 2 {
            return Ok(None);
        }
        let mut out = Vec::with_capacity(candidates.len());
        for c in candidates {
            let p = learner.predict_proba(c.features)?;
            out.push(match self.kind {
                UncertaintyKind::Disagreement => disagreement(p.view()),
                kind => {
                    p.rows()
                        .into_iter()
                        .map(|r| per_image(kind, r))
                        .sum::<f64>()
                        / p.nrows().max(1) as f64
                }
            });
        }
        Ok(Some(out))
    }
}

/// Parameters of [`RandomQuery`] (none).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomParams {}

impl Checked for RandomParams {
    type Output = RandomQuery;
    fn check(&self) -> Result<RandomQuery, ParamError> {
        Ok(RandomQuery)
    }
}

/// Uniform choice among the candidates.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RandomQuery;

impl QueryStrategy for RandomQuery {
    fn name(&self) -> &str {
        "random"
    }

    fn scores(
        &self,
        _learner: &dyn LearnerView,
        _candidates: &[Candidate<'_>],
    ) -> Result<Option<Vec<f64>>> {
        Ok(None)
    }

    fn select(
        &self,
        _l: &dyn LearnerView,
        candidates: &[Candidate<'_>],
        k: usize,
        rng: &mut dyn RngCore,
    ) -> Result<Selection> {
        // Random is its own rule here, not a fallback.
        Ok(Selection {
            fallback: false,
            ..random_selection(candidates.len(), k, rng)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use curio_core::{ClassClusters, ClusterMemory};
    use ndarray::{Array2, ArrayView2};

    /// The "classifier" returns the candidate's features as probabilities.
    struct View(ClusterMemory);
    impl LearnerView for View {
        fn memory(&self) -> &ClusterMemory {
            &self.0
        }
        fn predict_proba(&self, x: ArrayView2<'_, f32>) -> curio_core::Result<Array2<f32>> {
            Ok(x.to_owned())
        }
        fn threshold(&self) -> Option<f64> {
            None
        }
    }

    fn two_classes() -> View {
        View(ClusterMemory {
            dim: 3,
            classes: vec![ClassClusters::new(0), ClassClusters::new(1)],
        })
    }

    #[test]
    fn each_score_picks_the_right_candidate() {
        let sure = ndarray::array![[0.98f32, 0.01, 0.01], [0.9, 0.05, 0.05]];
        let unsure = ndarray::array![[0.34f32, 0.33, 0.33], [0.4, 0.3, 0.3]];
        let torn = ndarray::array![[0.5f32, 0.5, 0.0], [0.49, 0.49, 0.02]];
        let c = [
            Candidate::new(0, sure.view()),
            Candidate::new(1, unsure.view()),
            Candidate::new(2, torn.view()),
        ];
        let v = two_classes();
        let mut rng = rand::thread_rng();
        let pick = |k: UncertaintyKind, rng: &mut dyn RngCore| {
            Uncertainty::new(k).select(&v, &c, 1, rng).unwrap().chosen[0]
        };
        assert_eq!(pick(UncertaintyKind::LeastConfident, &mut rng), 1);
        assert_eq!(pick(UncertaintyKind::MostConfident, &mut rng), 0);
        assert_eq!(pick(UncertaintyKind::Entropy, &mut rng), 1);
        assert_eq!(pick(UncertaintyKind::Margin, &mut rng), 2);
        let two = Uncertainty::new(UncertaintyKind::LeastConfident)
            .select(&v, &c, 2, &mut rng)
            .unwrap();
        assert_eq!(two.chosen, vec![1, 2]);
    }

    #[test]
    fn disagreement_asks_about_the_images_the_head_splits_on() {
        // Unsure but of one mind, against images that are each sure of a different class.
        let unsure = ndarray::array![[0.4f32, 0.3, 0.3], [0.4, 0.3, 0.3]];
        let split = ndarray::array![[0.9f32, 0.05, 0.05], [0.05, 0.9, 0.05]];
        let sure = ndarray::array![[0.9f32, 0.05, 0.05], [0.9, 0.05, 0.05]];
        let c = [
            Candidate::new(0, unsure.view()),
            Candidate::new(1, split.view()),
            Candidate::new(2, sure.view()),
        ];
        let s = Uncertainty::new(UncertaintyKind::Disagreement)
            .select(&two_classes(), &c, 3, &mut rand::thread_rng())
            .unwrap();
        assert_eq!(s.chosen[0], 1);
        let scores = s.scores.unwrap();
        assert!(
            scores[0].abs() < 1e-6 && scores[2].abs() < 1e-6,
            "{scores:?}"
        );
        // Entropy ranks the unsure candidate first instead.
        let e = Uncertainty::new(UncertaintyKind::Entropy)
            .select(&two_classes(), &c, 1, &mut rand::thread_rng())
            .unwrap();
        assert_eq!(e.chosen[0], 0);
    }

    #[test]
    fn one_class_carries_no_information() {
        let v = View(ClusterMemory {
            dim: 1,
            classes: vec![ClassClusters::new(0)],
        });
        let x = ndarray::array![[1.0f32]];
        let c = [Candidate::new(0, x.view()), Candidate::new(1, x.view())];
        let s = Uncertainty::new(UncertaintyKind::Entropy)
            .select(&v, &c, 1, &mut rand::thread_rng())
            .unwrap();
        assert!(s.fallback);
        let r = RandomQuery
            .select(&v, &c, 2, &mut rand::thread_rng())
            .unwrap();
        assert!(!r.fallback);
        let mut chosen = r.chosen.clone();
        chosen.sort();
        assert_eq!(chosen, vec![0, 1]);
    }
}
