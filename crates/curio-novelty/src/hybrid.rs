//! The `hybrid` query strategy: the most novel candidate when the gate judges it of an unseen
//! class, otherwise another strategy's choice.

use curio_core::{
    top_k, Candidate, Checked, LearnerView, ParamError, QueryStrategy, Result, Selection,
};
use curio_query::gate_then;
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::{
    learned_threshold, learned_threshold_weighted, Answer, GateParams, Novelty, NoveltyParams,
};

/// Parameters of [`Hybrid`] (its inner strategy is given separately, built by the registry).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HybridParams {
    /// The novelty score.
    pub novelty: NoveltyParams,
    /// The gate.
    pub gate: GateParams,
    /// With a `rank` strategy (built by the registry): when the gate fires, order the
    /// candidates by the sum of their places in the novelty order and in `rank`'s order
    /// (ties to the more novel) instead of by `rank` alone.
    pub rank_blend: bool,
    /// With a `rank` strategy: when the gate fires, ask about the candidates it let through
    /// (novelty above the threshold) in `rank`'s order, instead of all candidates in
    /// `rank`'s order.
    pub rank_fired: bool,
}

impl HybridParams {
    /// Check the parameters and wrap `inner`. With `rank`, when the gate fires the candidates
    /// `rank` scores highest are asked about (or, with `rank_blend`, those highest in novelty
    /// and `rank` together), as many as the gate let through: the gate decides when to look for
    /// a new class, `rank` which candidate. `rank` sees the candidates without labels.
    /// `rank_blend` without a `rank` is an error (there would be nothing to blend).
    pub fn build(
        &self,
        inner: Box<dyn QueryStrategy>,
        rank: Option<Box<dyn QueryStrategy>>,
    ) -> Result<Hybrid, ParamError> {
        self.gate.check()?;
        if self.rank_blend && rank.is_none() {
            return Err(ParamError::new(
                "hybrid",
                "rank_blend",
                true,
                "false unless a `rank` strategy is given (it blends the novelty order with rank's)",
            ));
        }
        if self.rank_fired && (rank.is_none() || self.rank_blend) {
            return Err(ParamError::new(
                "hybrid",
                "rank_fired",
                true,
                "false unless a `rank` strategy is given and `rank_blend` is false (it orders the candidates the gate let through by rank's order)",
            ));
        }
        let name = match &rank {
            None => format!("hybrid({})", inner.name()),
            Some(r) if self.rank_fired => {
                format!("hybrid({}), the fired ranked by {}", inner.name(), r.name())
            }
            Some(r) if self.rank_blend => {
                format!("hybrid({}), ranked by novelty + {}", inner.name(), r.name())
            }
            Some(r) => format!("hybrid({}), ranked by {}", inner.name(), r.name()),
        };
        Ok(Hybrid {
            novelty: self.novelty.check()?,
            gate: self.gate.clone(),
            inner,
            rank,
            blend: self.rank_blend,
            rank_fired: self.rank_fired,
            name,
            scale_memo: Default::default(),
        })
    }
}

/// Ask about the most novel candidate when the gate judges it to be of an unseen class (its
/// novelty above the threshold set from the learner's own clusters); otherwise defer to `inner`
/// (an uncertainty strategy such as margin). With k > 1, every candidate over the threshold is
/// taken first (most novel first) and `inner` chooses the rest.
#[derive(Debug)]
pub struct Hybrid {
    novelty: Novelty,
    gate: GateParams,
    inner: Box<dyn QueryStrategy>,
    rank: Option<Box<dyn QueryStrategy>>,
    blend: bool,
    rank_fired: bool,
    name: String,
    /// The last [`Hybrid::learned_scale`], by the memory's [`content_hash`]: it depends on the
    /// memory alone and costs most of a choice, so questions about one learner state
    /// (a `curio label-studio` ranking after another) compute it once.
    ///
    /// [`content_hash`]: curio_core::ClusterMemory::content_hash
    scale_memo: std::sync::Mutex<Option<(u128, f64)>>,
}

impl Hybrid {
    /// The candidates in the order the gate asks about them: by novelty, or by `rank`.
    fn ranked(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
        novelty_order: Vec<usize>,
    ) -> Result<Vec<usize>> {
        let Some(rank) = &self.rank else {
            return Ok(novelty_order);
        };
        let Some(by_rank) = curio_query::rank_order(rank.as_ref(), learner, candidates)? else {
            return Ok(novelty_order);
        };
        if !self.blend {
            return Ok(by_rank);
        }
        let mut place = vec![[0usize; 2]; candidates.len()];
        for (at, &i) in novelty_order.iter().enumerate() {
            place[i][1] = at;
        }
        for (at, &i) in by_rank.iter().enumerate() {
            place[i][0] = at;
        }
        let mut order = novelty_order;
        order.sort_by_key(|&i| (place[i][0] + place[i][1], place[i][1]));
        Ok(order)
    }

    /// The learner's past answers, each scored over this gate's threshold at its time.
    pub fn answers(
        &self,
        memory: &curio_core::ClusterMemory,
        params: &NoveltyParams,
    ) -> Vec<Answer> {
        let gate = &self.gate;
        crate::answers(
            memory,
            params,
            &|m| gate.threshold(&m.references(gate.reference, gate.max_references)),
            gate.max_answers,
            gate.answer_budget,
        )
    }

    /// [`Hybrid::learned_scale`], computed once per memory content.
    fn memo_scale(&self, memory: &curio_core::ClusterMemory, params: &NoveltyParams) -> f64 {
        let key = memory.content_hash();
        let memo = |m: &mut Option<(u128, f64)>| m.filter(|(k, _)| *k == key).map(|(_, v)| v);
        if let Some(v) = memo(&mut self.scale_memo.lock().unwrap_or_else(|p| p.into_inner())) {
            return v;
        }
        let v = self.learned_scale(memory, params);
        *self.scale_memo.lock().unwrap_or_else(|p| p.into_inner()) = Some((key, v));
        v
    }

    /// How far the past answers move the threshold ([`learned_threshold`] on them, weighted
    /// with `gate.discovery_prior`): a factor on the rule's threshold.
    fn learned_scale(&self, memory: &curio_core::ClusterMemory, params: &NoveltyParams) -> f64 {
        let answers = self.answers(memory, params);
        let cost = self.gate.miss_cost;
        match self.gate.discovery_prior {
            true => {
                let w = crate::discovery_weights(memory, &answers);
                learned_threshold_weighted(1.0, &answers, &w, cost)
            }
            false => learned_threshold(1.0, &answers, cost),
        }
    }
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
        self.novelty.scores(learner, candidates)
    }

    fn select(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
        k: usize,
        rng: &mut dyn RngCore,
    ) -> Result<Selection> {
        let Some((model, scores)) = self.novelty.model_and_scores(learner, candidates) else {
            return Ok(curio_core::random_selection(candidates.len(), k, rng));
        };
        let order = top_k(&scores, candidates.len());
        let refs = model.references(self.gate.reference, self.gate.max_references);
        let threshold = self.gate.threshold(&refs).map(|t| {
            let t = match self.gate.learn {
                true => t * self.memo_scale(learner.memory(), model.params()),
                false => t,
            };
            self.gate.ceiling(t, &refs)
        });
        let fired = match threshold {
            Some(t) => scores.iter().filter(|&&v| v > t).count(),
            None => 1,
        };
        let first = match fired {
            0 => Vec::new(),
            n if self.rank_fired => {
                let through = &order[..n];
                self.ranked(learner, candidates, order.clone())?
                    .into_iter()
                    .filter(|i| through.contains(i))
                    .collect()
            }
            n => {
                let mut o = self.ranked(learner, candidates, order)?;
                o.truncate(n);
                o
            }
        };
        let sel = gate_then(first, self.inner.as_ref(), learner, candidates, k, rng)?;
        Ok(Selection {
            scores: Some(scores),
            ..sel
        })
    }
}

#[cfg(test)]
mod tests {
    use crate::fixtures::*;
    use crate::*;
    use curio_core::quantile;
    use curio_core::{Candidate, ClusterMemory, LearnerView, QueryStrategy};

    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn hybrid_takes_the_novel_candidate_else_the_boundary_one() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (view, [inside0, boundary, inside1, far]) = two_classes_and_four_instances(&mut rng);
        let hybrid = HybridParams::default().build(margin(), None).unwrap();
        assert_eq!(hybrid.name(), "hybrid(margin)");
        assert!(!hybrid.reads_labels());
        // Known classes only: the gate stays shut and margin picks the boundary candidate.
        let known = [
            Candidate::new(0, inside0.view()),
            Candidate::new(1, inside1.view()),
            Candidate::new(2, boundary.view()),
        ];
        let sel = hybrid.select(&view, &known, 1, &mut rng).unwrap();
        assert_eq!(
            (sel.chosen.clone(), sel.gate),
            (vec![2], Some(false)),
            "{sel:?}"
        );
        // A far candidate among them: the gate fires and it is asked about.
        let mixed = [known[0], known[1], Candidate::new(3, far.view()), known[2]];
        let sel = hybrid.select(&view, &mixed, 1, &mut rng).unwrap();
        assert_eq!(
            (sel.chosen.clone(), sel.gate),
            (vec![2], Some(true)),
            "{sel:?}"
        );
        // k = 2: the novel one first, then margin's boundary pick.
        let sel = hybrid.select(&view, &mixed, 2, &mut rng).unwrap();
        assert_eq!(sel.chosen, vec![2, 3]);
        // Nothing learned: random, flagged as a fallback.
        let empty = View(ClusterMemory::default());
        assert!(hybrid.select(&empty, &mixed, 1, &mut rng).unwrap().fallback);
    }

    #[test]
    fn a_ranked_hybrid_lets_its_gate_say_when_and_its_rank_which() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (view, [inside0, boundary, inside1, far]) = two_classes_and_four_instances(&mut rng);
        // The rank puts candidate id 0 first and the far one (id 3) second.
        let rank = || Box::new(ById(vec![(0, 10.0), (3, 9.0)])) as Box<dyn QueryStrategy>;
        let ranked = HybridParams::default()
            .build(margin(), Some(rank()))
            .unwrap();
        assert_eq!(ranked.name(), "hybrid(margin), ranked by by-id");
        let known = [
            Candidate::new(0, inside0.view()),
            Candidate::new(1, inside1.view()),
            Candidate::new(2, boundary.view()),
        ];
        // The gate shut: margin decides, whatever the rank says.
        let sel = ranked.select(&view, &known, 1, &mut rng).unwrap();
        assert_eq!((sel.chosen, sel.gate), (vec![2], Some(false)));
        // The gate open (the far candidate): the rank's first is asked about.
        let mixed = [known[0], known[1], Candidate::new(3, far.view()), known[2]];
        let sel = ranked.select(&view, &mixed, 1, &mut rng).unwrap();
        assert_eq!((sel.chosen, sel.gate), (vec![0], Some(true)));
        // Blended with the novelty order, the far one (first and second) beats id 0 (first in
        // the rank only).
        let blended = HybridParams {
            rank_blend: true,
            ..Default::default()
        }
        .build(margin(), Some(rank()))
        .unwrap();
        assert_eq!(blended.name(), "hybrid(margin), ranked by novelty + by-id");
        let sel = blended.select(&view, &mixed, 1, &mut rng).unwrap();
        assert_eq!((sel.chosen, sel.gate), (vec![2], Some(true)));
        // The rank among the fired only: id 0 is not over the threshold, so the far one, the
        // rank's first of those the gate let through.
        let fired = HybridParams {
            rank_fired: true,
            ..Default::default()
        }
        .build(margin(), Some(rank()))
        .unwrap();
        assert_eq!(fired.name(), "hybrid(margin), the fired ranked by by-id");
        let sel = fired.select(&view, &mixed, 1, &mut rng).unwrap();
        assert_eq!((sel.chosen, sel.gate), (vec![2], Some(true)));
        let sel = fired.select(&view, &known, 1, &mut rng).unwrap();
        assert_eq!((sel.chosen, sel.gate), (vec![2], Some(false)));
        for p in [
            HybridParams {
                rank_fired: true,
                ..Default::default()
            },
            HybridParams {
                rank_fired: true,
                rank_blend: true,
                ..Default::default()
            },
        ] {
            let with_rank = p.rank_blend.then(rank);
            let e = p.build(margin(), with_rank).unwrap_err().to_string();
            assert!(e.contains("rank_fired"), "{e}");
        }
    }

    #[test]
    fn a_gate_that_learns_from_its_answers_raises_its_threshold_but_asks_about_the_far() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        // Class 1 far from class 0 (x = 80).
        let view = five_known_firings(&mut rng, (80.0, 0.0));
        let plain = || {
            let mut p = HybridParams::default();
            p.gate.learn = false;
            p
        };
        let mut learning = plain();
        learning.gate.learn = true;
        learning.gate.miss_cost = 1.0;
        let (fixed, learned) = (
            plain().build(margin(), None).unwrap(),
            learning.build(margin(), None).unwrap(),
        );
        let model = NoveltyModel::fit(view.memory(), &NoveltyParams::default()).unwrap();
        let history = learned.answers(view.memory(), &NoveltyParams::default());
        assert_eq!(
            history
                .iter()
                .map(|a| (a.increment, a.new))
                .collect::<Vec<_>>(),
            vec![(4, false), (5, false), (6, false), (7, false), (8, false)],
            "before increment 4 no class had two instances to set a threshold from"
        );
        // Every one of those five would have fired the gate then (scores over its threshold).
        assert!(history.iter().all(|a| a.score > 1.0), "{history:?}");
        let prior = plain()
            .gate
            .threshold(&model.references(Reference::Instances, 64))
            .unwrap();
        let t = prior * learned_threshold(1.0, &history, 1.0);
        assert!(t > prior, "{t} vs {prior}");
        // A candidate whose novelty lies between the two thresholds: the fixed gate fires on
        // it, the learning gate defers to margin.
        let at = |z: f32| instance(&mut ChaCha8Rng::seed_from_u64(1), &[0.0, 20.0, z, 0.0]);
        let score =
            |x: &ndarray::Array2<f32>| candidate_scores(&model, &[Candidate::new(0, x.view())])[0];
        let between = (0..2000)
            .map(|i| at(i as f32 * 0.05))
            .find(|x| (prior..t).contains(&score(x)) && score(x) > prior * 1.01)
            .expect("a candidate between the thresholds");
        let near = instance(&mut rng, &[0.0, 0.0, 0.0, 0.0]);
        let cands = [
            Candidate::new(0, near.view()),
            Candidate::new(1, between.view()),
        ];
        let sel = fixed.select(&view, &cands, 1, &mut rng).unwrap();
        assert_eq!((sel.chosen.clone(), sel.gate), (vec![1], Some(true)));
        let sel = learned.select(&view, &cands, 1, &mut rng).unwrap();
        assert_eq!(sel.gate, Some(false), "{sel:?}");
        // A far candidate is still asked about.
        let far = instance(&mut rng, &[40.0, 0.0, 300.0, 0.0]);
        let cands = [cands[0], cands[1], Candidate::new(2, far.view())];
        let sel = learned.select(&view, &cands, 1, &mut rng).unwrap();
        assert_eq!((sel.chosen.clone(), sel.gate), (vec![2], Some(true)));
    }

    #[test]
    fn a_ceiling_at_the_unseen_references_keeps_a_raised_gate_open_to_a_look_alike() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        // Class 1 sits beside class 0 along y, the direction in which class 0 varies: a
        // look-alike.
        let view = five_known_firings(&mut rng, (0.0, LOOK_ALIKE));
        let mut p = HybridParams::default();
        p.gate.miss_cost = 1.0;
        let mut capped = p.clone();
        capped.gate.unseen_cap = Some(0.5);
        let (learned, ceiling) = (
            p.build(margin(), None).unwrap(),
            capped.build(margin(), None).unwrap(),
        );
        let model = NoveltyModel::fit(view.memory(), &NoveltyParams::default()).unwrap();
        let refs = model.references(Reference::Instances, 64);
        let history = learned.answers(view.memory(), &NoveltyParams::default());
        let t = p.gate.threshold(&refs).unwrap() * learned_threshold(1.0, &history, 1.0);
        let u = quantile(&refs.unseen, 0.5).unwrap();
        assert!(
            u < t,
            "the answers raised the gate past a simulated new class: {u} vs {t}"
        );
        // A new class scoring between the two: the learned gate defers to margin, the ceiling
        // asks about it.
        let at = |y: f32| instance(&mut ChaCha8Rng::seed_from_u64(1), &[0.0, y, 0.0, 0.0]);
        let score =
            |x: &ndarray::Array2<f32>| candidate_scores(&model, &[Candidate::new(0, x.view())])[0];
        let between = (0..4000)
            .map(|i| at(-(i as f32) * 0.05))
            .find(|x| score(x) > u * 1.01 && score(x) < t)
            .expect("a candidate between the ceiling and the learned threshold");
        let near = instance(&mut rng, &[0.0, 10.0, 0.0, 0.0]);
        let cands = [
            Candidate::new(0, near.view()),
            Candidate::new(1, between.view()),
        ];
        let sel = learned.select(&view, &cands, 1, &mut rng).unwrap();
        assert_eq!(sel.gate, Some(false), "{sel:?}");
        let sel = ceiling.select(&view, &cands, 1, &mut rng).unwrap();
        assert_eq!((sel.chosen.clone(), sel.gate), (vec![1], Some(true)));
        // A candidate of class 0 near its mean stays under the ceiling.
        let sel = ceiling.select(&view, &cands[..1], 1, &mut rng).unwrap();
        assert_eq!(sel.gate, Some(false), "{sel:?}");
        capped.gate.unseen_cap = Some(1.5);
        let e = capped.gate.check().unwrap_err().to_string();
        assert!(e.contains("gate.unseen_cap") && e.contains("1.5"), "{e}");
    }

    /// Where the look-alike class of the ceiling's test sits along y.
    const LOOK_ALIKE: f32 = 35.0;
}
