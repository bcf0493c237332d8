//! Diagnostic strategies that read the candidates' true labels: upper bounds on what perfect
//! novelty detection would give, never a real strategy.

use curio_core::{top_k, Candidate, CurioError, LearnerView, QueryStrategy, Result, Selection};
use rand::RngCore;

use crate::RandomQuery;

/// Choose `first` (positions, in order, at most `k`), then let `inner` choose the rest of the `k`
/// among the other candidates, with their labels hidden. `gate` records whether `first` was
/// non-empty; the selection is a fallback only when `inner` fell back for every pick.
pub fn gate_then(
    first: Vec<usize>,
    inner: &dyn QueryStrategy,
    learner: &dyn LearnerView,
    candidates: &[Candidate<'_>],
    k: usize,
    rng: &mut dyn RngCore,
) -> Result<Selection> {
    let k = k.min(candidates.len());
    let mut chosen: Vec<usize> = first.into_iter().take(k).collect();
    let gate = !chosen.is_empty();
    let mut fallback = false;
    if chosen.len() < k {
        let rest: Vec<usize> = (0..candidates.len())
            .filter(|i| !chosen.contains(i))
            .collect();
        let shown: Vec<Candidate<'_>> = rest.iter().map(|&i| candidates[i].unlabeled()).collect();
        let sel = inner.select(learner, &shown, k - chosen.len(), rng)?;
        fallback = sel.fallback && !gate;
        chosen.extend(sel.chosen.iter().map(|&j| rest[j]));
    }
    Ok(Selection {
        chosen,
        fallback,
        scores: None,
        gate: Some(gate),
    })
}

/// All candidate positions, highest `rank` score first, the candidates shown to `rank` without
/// their labels; `None` when `rank` has no scores (it would fall back).
pub fn rank_order(
    rank: &dyn QueryStrategy,
    learner: &dyn LearnerView,
    candidates: &[Candidate<'_>],
) -> Result<Option<Vec<usize>>> {
    let shown: Vec<Candidate<'_>> = candidates.iter().map(|c| c.unlabeled()).collect();
    Ok(rank
        .scores(learner, &shown)?
        .map(|s| top_k(&s, candidates.len())))
}

/// Positions of the candidates whose class the learner has not learned, one per unseen class, in
/// candidate order. Errors when a label is missing (the caller did not give them).
pub fn unseen_class_candidates(
    who: &str,
    learner: &dyn LearnerView,
    candidates: &[Candidate<'_>],
) -> Result<Vec<usize>> {
    Ok(first_of_each_class(
        &of_unseen_class(who, learner, candidates)?,
        candidates,
    ))
}

/// Per candidate: whether its class is one the learner has not learned. Errors when a label
/// is missing.
fn of_unseen_class(
    who: &str,
    learner: &dyn LearnerView,
    candidates: &[Candidate<'_>],
) -> Result<Vec<bool>> {
    let memory = learner.memory();
    candidates
        .iter()
        .map(|c| {
            let label = c.label.ok_or_else(|| {
                CurioError::Other(format!(
                    "{who} is a diagnostic that reads the candidates' true labels, and candidate {} has none",
                    c.id
                ))
            })?;
            Ok(memory.index_of(label).is_none())
        })
        .collect()
}

/// The positions flagged in `unseen`, the first candidate of each class only.
fn first_of_each_class(unseen: &[bool], candidates: &[Candidate<'_>]) -> Vec<usize> {
    let mut classes = Vec::new();
    let mut out = Vec::new();
    for (i, c) in candidates.iter().enumerate() {
        if unseen[i] && !classes.contains(&c.label) {
            classes.push(c.label);
            out.push(i);
        }
    }
    out
}

/// Diagnostic: ask about a candidate of an unseen class whenever one is offered, otherwise let
/// `inner` choose (random for `oracle-novel`). Reads the true labels. With a `rank`
/// ([`OracleGate::with_rank`]) only the *when* is perfect: as many candidates as unseen classes
/// were offered are asked about, the ones `rank` scores highest. With a switch as well
/// ([`OracleGate::with_switch`]) it takes whichever of `rank`'s and `inner`'s picks is new.
#[derive(Debug)]
pub struct OracleGate {
    inner: Box<dyn QueryStrategy>,
    rank: Option<Box<dyn QueryStrategy>>,
    switch: bool,
    name: String,
}

impl OracleGate {
    /// `oracle-novel`: an unseen-class candidate if offered, else random.
    pub fn novel() -> Self {
        Self {
            inner: Box::new(RandomQuery),
            rank: None,
            switch: false,
            name: "oracle-novel".into(),
        }
    }

    /// `oracle-gate`: an unseen-class candidate if offered, else `inner`'s choice.
    pub fn new(inner: Box<dyn QueryStrategy>) -> Self {
        let name = format!("oracle-gate({})", inner.name());
        Self {
            inner,
            rank: None,
            switch: false,
            name,
        }
    }

    /// When an unseen class is offered, ask about the candidates `rank` scores highest (shown
    /// without labels) instead of the unseen-class ones: the bound of a perfect gate in front of
    /// `rank`, such as a gated strategy's novelty order.
    pub fn with_rank(mut self, rank: Box<dyn QueryStrategy>) -> Self {
        self.name = format!("{}, ranked by {}", self.name, rank.name());
        self.rank = Some(rank);
        self
    }

    /// With a `rank`: when an unseen class is offered, a perfect switch between the two orders
    /// that a gated strategy chooses from. Of the `n` picks (one per unseen class offered), it
    /// takes the unseen-class candidates among `rank`'s top `n` first, then those among
    /// `inner`'s top `n`, and fills up with `rank`'s order. It bounds what any gate choosing
    /// between the most novel candidates and `inner`'s picks finds, one increment at a time.
    pub fn with_switch(mut self) -> Self {
        self.name = format!(
            "{}, or {} where that one is new",
            self.name,
            self.inner.name()
        );
        self.switch = true;
        self
    }
}

impl QueryStrategy for OracleGate {
    fn name(&self) -> &str {
        &self.name
    }

    fn reads_labels(&self) -> bool {
        true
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
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
        k: usize,
        rng: &mut dyn RngCore,
    ) -> Result<Selection> {
        let unseen = of_unseen_class(&self.name, learner, candidates)?;
        let mut first = first_of_each_class(&unseen, candidates);
        if let (Some(rank), false) = (&self.rank, first.is_empty()) {
            if let Some(order) = rank_order(rank.as_ref(), learner, candidates)? {
                let n = first.len();
                first = if self.switch {
                    let alt = rank_order(self.inner.as_ref(), learner, candidates)?;
                    let tops = order[..n].iter().chain(alt.iter().flat_map(|a| &a[..n]));
                    let mut picks: Vec<usize> = Vec::with_capacity(n);
                    for &i in tops.filter(|&&i| unseen[i]).chain(&order) {
                        if picks.len() == n {
                            break;
                        }
                        if !picks.contains(&i) {
                            picks.push(i);
                        }
                    }
                    picks
                } else {
                    order[..n].to_vec()
                };
            }
        }
        gate_then(first, self.inner.as_ref(), learner, candidates, k, rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Uncertainty, UncertaintyKind};
    use curio_core::{ClassClusters, Cluster, ClusterMemory};
    use ndarray::{Array2, ArrayView2};
    use rand::SeedableRng;

    struct View(ClusterMemory);
    impl LearnerView for View {
        fn memory(&self) -> &ClusterMemory {
            &self.0
        }
        fn predict_proba(&self, x: ArrayView2<'_, f32>) -> Result<Array2<f32>> {
            Ok(x.to_owned())
        }
        fn threshold(&self) -> Option<f64> {
            None
        }
    }

    fn learned(labels: &[usize]) -> View {
        View(ClusterMemory {
            dim: 3,
            classes: labels
                .iter()
                .map(|&l| ClassClusters {
                    label: l,
                    clusters: vec![Cluster::from_point(&[0.0, 0.0, 0.0])],
                })
                .collect(),
        })
    }

    /// Scores candidate position `0` highest, then by position, and never reads labels.
    #[derive(Debug)]
    struct Prefer(usize);
    impl QueryStrategy for Prefer {
        fn name(&self) -> &str {
            "prefer"
        }
        fn scores(&self, _: &dyn LearnerView, c: &[Candidate<'_>]) -> Result<Option<Vec<f64>>> {
            assert!(c.iter().all(|c| c.label.is_none()), "the rank saw labels");
            Ok(Some(
                (0..c.len())
                    .map(|i| if i == self.0 { 10.0 } else { -(i as f64) })
                    .collect(),
            ))
        }
    }

    #[test]
    fn oracles_pick_the_unseen_class_and_defer_otherwise() {
        // Features double as probabilities: candidate 1 is the margin pick (0.5 vs 0.5).
        let sure = ndarray::array![[0.9f32, 0.05, 0.05]];
        let torn = ndarray::array![[0.5f32, 0.5, 0.0]];
        let mid = ndarray::array![[0.7f32, 0.2, 0.1]];
        let cands = |labels: [usize; 3]| {
            vec![
                Candidate {
                    label: Some(labels[0]),
                    ..Candidate::new(10, sure.view())
                },
                Candidate {
                    label: Some(labels[1]),
                    ..Candidate::new(11, torn.view())
                },
                Candidate {
                    label: Some(labels[2]),
                    ..Candidate::new(12, mid.view())
                },
            ]
        };
        let view = learned(&[0, 1]);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let margin =
            || Box::new(Uncertainty::new(UncertaintyKind::Margin)) as Box<dyn QueryStrategy>;
        let gated = OracleGate::new(margin());
        assert!(gated.reads_labels());
        // Class 7 is unseen: both oracles take candidate 2, whatever margin prefers.
        for s in [&gated as &dyn QueryStrategy, &OracleGate::novel()] {
            let sel = s.select(&view, &cands([0, 1, 7]), 1, &mut rng).unwrap();
            assert_eq!(sel.chosen, vec![2], "{}", s.name());
            assert_eq!(sel.gate, Some(true));
            assert!(!sel.fallback);
        }
        // Nothing unseen: the gate stays shut and margin picks the torn candidate.
        let sel = gated.select(&view, &cands([0, 1, 1]), 1, &mut rng).unwrap();
        assert_eq!((sel.chosen, sel.gate), (vec![1], Some(false)));
        // Two candidates of one unseen class and k = 2: one of them, then margin's pick.
        let sel = gated.select(&view, &cands([5, 1, 5]), 2, &mut rng).unwrap();
        assert_eq!(sel.chosen, vec![0, 1]);
        // Ranked by curiosity-like scores that prefer candidate 0: the gate opens only when an
        // unseen class is offered, and then the rank, not the label, says which.
        let ranked = OracleGate::new(margin()).with_rank(Box::new(Prefer(0)));
        assert_eq!(ranked.name(), "oracle-gate(margin), ranked by prefer");
        let sel = ranked
            .select(&view, &cands([0, 1, 7]), 1, &mut rng)
            .unwrap();
        assert_eq!((sel.chosen, sel.gate), (vec![0], Some(true)));
        let sel = ranked
            .select(&view, &cands([0, 1, 1]), 1, &mut rng)
            .unwrap();
        assert_eq!((sel.chosen, sel.gate), (vec![1], Some(false)));
        // Two unseen classes offered (0 and 2), k = 2: the rank's two highest, 0 and 1.
        let sel = ranked
            .select(&view, &cands([6, 1, 7]), 2, &mut rng)
            .unwrap();
        assert_eq!((sel.chosen, sel.gate), (vec![0, 1], Some(true)));
        // A perfect switch between the rank (prefers 0) and margin (prefers the torn 1): the
        // rank's pick where it is new, else margin's where that one is, else the rank's.
        let switch = OracleGate::new(margin())
            .with_rank(Box::new(Prefer(0)))
            .with_switch();
        assert_eq!(
            switch.name(),
            "oracle-gate(margin), ranked by prefer, or margin where that one is new"
        );
        for (labels, k, want) in [
            ([7, 1, 0], 1, vec![0]),
            ([0, 7, 1], 1, vec![1]),
            ([0, 1, 7], 1, vec![0]),
            ([0, 1, 1], 1, vec![1]),
            ([6, 7, 1], 2, vec![0, 1]),
            ([0, 6, 7], 2, vec![1, 2]),
        ] {
            let sel = switch.select(&view, &cands(labels), k, &mut rng).unwrap();
            assert_eq!(sel.chosen, want, "labels {labels:?}, k {k}");
        }
        // Without labels the oracle refuses, naming itself.
        let plain = [Candidate::new(3, sure.view())];
        let e = gated
            .select(&view, &plain, 1, &mut rng)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("oracle-gate(margin)") && e.contains("labels"),
            "{e}"
        );
    }
}
