//! The `novelty` query strategy: ask about the most novel candidates, with no gate.

use curio_core::{Candidate, Checked, LearnerView, ParamError, QueryStrategy, Result};
use ndarray::Axis;

use crate::{Aggregate, NoveltyModel, NoveltyParams};

/// Each candidate's novelty, its images combined as `aggregate` says.
pub fn candidate_scores(model: &NoveltyModel, candidates: &[Candidate<'_>]) -> Vec<f64> {
    let score = |x: Vec<f64>| {
        model
            .score(&model.point(&x), crate::Exclude::Nothing)
            .unwrap_or(f64::NAN)
    };
    candidates
        .iter()
        .map(|c| match model.params().aggregate {
            Aggregate::MeanVector => c
                .features
                .mean_axis(Axis(0))
                .map(|m| score(m.iter().map(|&v| v as f64).collect()))
                .unwrap_or(f64::NAN),
            Aggregate::Min => c
                .features
                .rows()
                .into_iter()
                .map(|r| score(r.iter().map(|&v| v as f64).collect()))
                .reduce(f64::min)
                .unwrap_or(f64::NAN),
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

impl Novelty {
    /// The model of `learner`'s memory and the candidates' scores; `None` before anything is
    /// learned.
    pub fn model_and_scores(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
    ) -> Option<(NoveltyModel, Vec<f64>)> {
        let m = NoveltyModel::fit(learner.memory(), &self.params)?;
        let s = candidate_scores(&m, candidates);
        Some((m, s))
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
        Ok(self.model_and_scores(learner, candidates).map(|(_, s)| s))
    }
}
