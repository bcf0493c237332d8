//! The `novelty` and `hybrid` query strategies and the self-calibrated gate.

use curio_core::{
    check_range, top_k, Candidate, Checked, LearnerView, ParamError, QueryStrategy, Result,
    Selection,
};
use curio_query::gate_then;
use ndarray::Axis;
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::{NoveltyModel, NoveltyParams, References};

/// How the gate's threshold is set from the learner's own clusters (never from pool labels).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GateRule {
    /// The `quantile` of the known-class references (each cluster scored with itself left out).
    KnownQuantile,
    /// Halfway between the `quantile` of the known-class references and the median of the
    /// unseen-class references (each cluster scored with its whole class left out).
    Midpoint,
}

/// Parameters of the gate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GateParams {
    /// How the threshold is set.
    pub rule: GateRule,
    /// The quantile of the known-class references.
    pub quantile: f64,
    /// Reference clusters used per class at most (evenly spaced), bounding the cost.
    pub max_references: usize,
}

impl Default for GateParams {
    fn default() -> Self {
        Self {
            rule: GateRule::KnownQuantile,
            quantile: 0.9,
            max_references: 64,
        }
    }
}

impl GateParams {
    /// Every field in range, or an error naming it (`gate.quantile`).
    pub fn check(&self) -> Result<(), ParamError> {
        check_range("hybrid", "gate.quantile", self.quantile, 0.0, 1.0)?;
        if self.max_references == 0 {
            return Err(ParamError::new(
                "hybrid",
                "gate.max_references",
                0,
                "an integer >= 1",
            ));
        }
        Ok(())
    }

    /// The threshold for these references; `None` when they cannot set one (then the gate is
    /// open: the learner knows too little to tell a new mode of a known class from a new class).
    pub fn threshold(&self, r: &References) -> Option<f64> {
        let known = quantile(&r.known, self.quantile)?;
        match self.rule {
            GateRule::KnownQuantile => Some(known),
            GateRule::Midpoint => Some(0.5 * (known + quantile(&r.unseen, 0.5)?)),
        }
    }
}

/// The `q` quantile of `v` (linear interpolation between order statistics); `None` when empty.
pub fn quantile(v: &[f64], q: f64) -> Option<f64> {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return None;
    }
    s.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (s.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    Some(s[lo] + (s[hi] - s[lo]) * (pos - lo as f64))
}

/// Each candidate's novelty: the score of the mean of its images' features.
pub fn candidate_scores(model: &NoveltyModel, candidates: &[Candidate<'_>]) -> Vec<f64> {
    candidates
        .iter()
        .map(|c| {
            let mean: Vec<f64> = c
                .features
                .mean_axis(Axis(0))
                .map(|m| m.iter().map(|&v| v as f64).collect())
                .unwrap_or_default();
            model
                .score(&model.point(&mean), crate::Exclude::Nothing)
                .unwrap_or(f64::NAN)
        })
        .collect()
}

/// Ask about the most novel candidates (label-free; no gate).
#[derive(Debug, Clone)]
pub struct Novelty {
    params: NoveltyParams,
}

impl Checked for NoveltyParams {
    type Output = Novelty;
    fn check(&self) -> Result<Novelty, ParamError> {
        Ok(Novelty {
            params: self.validated()?,
        })
    }
}

impl QueryStrategy for Novelty {
    fn name(&self) -> &str {
        "novelty"
    }

    fn scores(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
    ) -> Result<Option<Vec<f64>>> {
        Ok(NoveltyModel::fit(learner.memory(), &self.params)
            .map(|m| candidate_scores(&m, candidates)))
    }
}

/// Parameters of [`Hybrid`] (its inner strategy is given separately, built by the registry).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HybridParams {
    /// The novelty score.
    pub novelty: NoveltyParams,
    /// The gate.
    pub gate: GateParams,
}

impl HybridParams {
    /// Check the parameters and wrap `inner`.
    pub fn build(&self, inner: Box<dyn QueryStrategy>) -> Result<Hybrid, ParamError> {
        self.gate.check()?;
        let name = format!("hybrid({})", inner.name());
        Ok(Hybrid {
            novelty: self.novelty.validated()?,
            gate: self.gate.clone(),
            inner,
            name,
        })
    }
}

/// Ask about the most novel candidate when the gate judges it to be of an unseen class (its
/// novelty above the threshold set from the learner's own clusters); otherwise defer to `inner`
/// (an uncertainty strategy such as margin). With k > 1, every candidate over the threshold is
/// taken first (most novel first) and `inner` chooses the rest.
#[derive(Debug)]
pub struct Hybrid {
    novelty: NoveltyParams,
    gate: GateParams,
    inner: Box<dyn QueryStrategy>,
    name: String,
}

impl QueryStrategy for Hybrid {
    fn name(&self) -> &str {
        &self.name
    }

    fn scores(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
    ) -> Result<Option<Vec<f64>>> {
        Ok(NoveltyModel::fit(learner.memory(), &self.novelty)
            .map(|m| candidate_scores(&m, candidates)))
    }

    fn select(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
        k: usize,
        rng: &mut dyn RngCore,
    ) -> Result<Selection> {
        let Some(model) = NoveltyModel::fit(learner.memory(), &self.novelty) else {
            return Ok(curio_core::random_selection(candidates.len(), k, rng));
        };
        let scores = candidate_scores(&model, candidates);
        let order = top_k(&scores, candidates.len());
        let first = match self.gate.threshold(&model.references(self.gate.max_references)) {
            Some(t) => order.into_iter().filter(|&i| scores[i] > t).collect(),
            None => order.into_iter().take(1).collect(),
        };
        let sel = gate_then(first, self.inner.as_ref(), learner, candidates, k, rng)?;
        Ok(Selection {
            scores: Some(scores),
            ..sel
        })
    }
}
