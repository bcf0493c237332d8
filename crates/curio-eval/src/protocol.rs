//! The curiosity-driven protocol, one run (one strategy, one seed): draw m candidates, let the
//! strategy choose k, teach the learner their true labels, return the rest to the pool, measure.

use std::time::Instant;

use curio_core::{seeded_rng, QueryStrategy};
use curio_learner::Labeled;
use curio_registry::{LearnerConfig, Registry};
use serde::{Deserialize, Serialize};

use crate::{CandidateIds, EvalError, Prepared, ProtocolConfig};

/// One increment of one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IncrementRecord {
    /// 1-based increment number.
    pub increment: usize,
    /// Test accuracy after learning it.
    pub accuracy: f64,
    /// Distinct classes learned so far.
    pub classes_learned: usize,
    /// The strategy had no information and chose at random.
    pub fallback: bool,
    /// Names of the instances asked about.
    pub asked: Vec<String>,
    /// Some candidate shown was of a class not yet learned (read from the labels by the
    /// evaluation, never shown to a label-free strategy).
    #[serde(default)]
    pub novel_offered: bool,
    /// How many of the instances asked about were of a class not yet learned.
    #[serde(default)]
    pub novel_asked: usize,
    /// For gated strategies: whether the gate fired.
    #[serde(default)]
    pub gate: Option<bool>,
}

/// One run: one strategy, one seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    /// Strategy display name.
    pub strategy: String,
    /// The strategy read the candidates' true labels (an oracle bound, not a real strategy).
    #[serde(default)]
    pub diagnostic: bool,
    /// Seed.
    pub seed: u64,
    /// Fingerprint of everything that determines the run (for resuming).
    pub fingerprint: String,
    /// Per increment.
    pub increments: Vec<IncrementRecord>,
    /// Mean accuracy over the reported increments.
    pub average_incremental_accuracy: f64,
    /// First increment at which every class of the data set had been learned.
    pub all_classes_at: Option<usize>,
    /// Increments whose choice fell back to random.
    pub fallback_increments: usize,
    /// Wall time of the run.
    pub seconds: f64,
    /// The kernels that computed it ([`curio_core::kernels::describe`]): runs are bit-identical
    /// only between equal kernels.
    #[serde(default)]
    pub kernels: String,
}

/// Run the protocol once. Candidates carry their true labels only when the strategy
/// [reads labels](QueryStrategy::reads_labels).
#[allow(clippy::too_many_arguments)]
pub fn run_protocol(
    prep: &Prepared,
    learner_cfg: &LearnerConfig,
    strategy: &dyn QueryStrategy,
    name: &str,
    protocol: &ProtocolConfig,
    seed: u64,
    registry: &Registry,
    fingerprint: String,
) -> Result<RunRecord, EvalError> {
    let start = Instant::now();
    let run = format!("{name} seed {seed}");
    let learn_err = |source| EvalError::Learn {
        run: run.clone(),
        source,
    };
    let mut learner = registry.learner(learner_cfg)?;
    let mut pool_rng = seeded_rng(seed, 1);
    let mut learn_rng = seeded_rng(seed, 2);
    let mut ask_rng = seeded_rng(seed, 3);
    let mut pool: Vec<usize> = (0..prep.instances.len()).collect();
    let mut seen = vec![false; prep.n_classes.max(1)];
    let is_new = |seen: &[bool], i: usize| !seen.get(prep.labels[i]).copied().unwrap_or(true);
    let diagnostic = strategy.reads_labels();
    let opaque = CandidateIds::new(prep.instances.len(), seed);
    let mut records = Vec::new();
    let mut all_at = None;
    for inc in 1..=protocol.increments {
        if pool.is_empty() {
            break;
        }
        let crate::Round {
            offered: ids,
            chosen,
            selection: sel,
        } = crate::choose(
            prep,
            &pool,
            protocol.candidates,
            protocol.ask,
            &opaque,
            strategy,
            &learner,
            &mut pool_rng,
            &mut ask_rng,
        )
        .map_err(learn_err)?;
        let novel_offered = ids.iter().any(|&i| is_new(&seen, i));
        let novel_asked = chosen.iter().filter(|&&i| is_new(&seen, i)).count();
        let batch: Vec<Labeled> = chosen
            .iter()
            .map(|&i| Labeled {
                features: prep.instances[i].view(),
                label: prep.labels[i],
            })
            .collect();
        learner
            .learn_increment(&batch, &mut learn_rng)
            .map_err(learn_err)?;
        pool.retain(|p| !chosen.contains(p));
        for &i in &chosen {
            if prep.labels[i] < seen.len() {
                seen[prep.labels[i]] = true;
            }
        }
        let learned = seen.iter().filter(|&&s| s).count();
        if all_at.is_none() && learned == prep.n_classes {
            all_at = Some(inc);
        }
        let accuracy = learner
            .accuracy(prep.test_x.view(), &prep.test_y)
            .map_err(learn_err)?;
        records.push(IncrementRecord {
            increment: inc,
            accuracy,
            classes_learned: learned,
            fallback: sel.fallback,
            asked: chosen.iter().map(|&i| prep.names[i].clone()).collect(),
            novel_offered,
            novel_asked,
            gate: sel.gate,
        });
    }
    let reported = protocol
        .report_first
        .unwrap_or(records.len())
        .min(records.len())
        .max(1);
    let aia = records
        .iter()
        .take(reported)
        .map(|r| r.accuracy)
        .sum::<f64>()
        / reported as f64;
    Ok(RunRecord {
        strategy: name.to_string(),
        diagnostic,
        seed,
        fingerprint,
        fallback_increments: records.iter().filter(|r| r.fallback).count(),
        increments: records,
        average_incremental_accuracy: aia,
        all_classes_at: all_at,
        seconds: start.elapsed().as_secs_f64(),
        kernels: curio_core::kernels::describe(),
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use curio_core::{Candidate, LearnerView, Selection};
    use curio_registry::Component;
    use ndarray::Array2;

    /// A third party's strategy that picks `self.0` whatever it is offered.
    #[derive(Debug)]
    struct Picks(Vec<usize>);
    impl QueryStrategy for Picks {
        fn name(&self) -> &str {
            "picks"
        }
        fn scores(
            &self,
            _: &dyn LearnerView,
            _: &[Candidate<'_>],
        ) -> curio_core::Result<Option<Vec<f64>>> {
            Ok(None)
        }
        fn select(
            &self,
            _: &dyn LearnerView,
            _: &[Candidate<'_>],
            _: usize,
            _: &mut dyn rand::RngCore,
        ) -> curio_core::Result<Selection> {
            Ok(Selection {
                chosen: self.0.clone(),
                ..Default::default()
            })
        }
    }

    /// Six instances of two well-separated classes, 3 views x 2 dims each.
    pub(crate) fn two_blobs() -> Prepared {
        let blob = |c: usize, i: usize| {
            Array2::from_shape_fn((3, 2), |(r, d)| (c * 10 + d) as f32 + 0.01 * (i + r) as f32)
        };
        Prepared {
            names: (0..6).map(|i| format!("i{i}")).collect(),
            sources: vec![Vec::new(); 6],
            instances: (0..6).map(|i| blob(i % 2, i)).collect(),
            labels: (0..6).map(|i| i % 2).collect(),
            test_x: blob(0, 9),
            test_y: vec![0; 3],
            n_classes: 2,
            features: None,
        }
    }

    #[test]
    fn a_strategys_bad_pick_is_an_error_naming_it_not_a_panic_or_a_double_lesson() {
        let prep = two_blobs();
        let learner = LearnerConfig {
            clusterer: Component::kind("agg-var").with("threshold", 1.0),
            rehearsal: Component::kind("gaussian"),
            classifier: Component::kind("nearest-centroid"),
            max_clusters: None,
            rehearsal_budget: None,
        };
        let protocol = ProtocolConfig {
            candidates: 3,
            ask: 2,
            increments: 2,
            report_first: None,
            seeds: vec![0],
        };
        let registry = Registry::with_builtins();
        for (picks, says) in [
            (vec![], "0 positions"),
            (vec![0, 7], "position 7 of 3"),
            (vec![1, 1], "position 1 twice"),
            (vec![0, 1, 2], "3 positions"),
        ] {
            let e = run_protocol(
                &prep,
                &learner,
                &Picks(picks.clone()),
                "picks",
                &protocol,
                0,
                &registry,
                String::new(),
            )
            .unwrap_err()
            .to_string();
            assert!(e.contains("`picks`") && e.contains(says), "{picks:?}: {e}");
        }
        assert!(run_protocol(
            &prep,
            &learner,
            &Picks(vec![2, 0]),
            "picks",
            &protocol,
            0,
            &registry,
            String::new()
        )
        .is_ok());
    }
}
