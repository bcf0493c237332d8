//! The `novelty` and `hybrid` query strategies and the self-calibrated gate.

use curio_core::quantile;
use curio_core::{
    check_range, top_k, Candidate, Checked, LearnerView, ParamError, QueryStrategy, Result,
    Selection,
};
use curio_query::gate_then;
use ndarray::Axis;
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::{Aggregate, Answer, NoveltyModel, NoveltyParams, Reference, References};

/// How the gate's threshold is set from the learner's own clusters (never from pool labels).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GateRule {
    /// The `quantile` of the known-class references (each cluster scored with itself left out).
    KnownQuantile,
    /// Halfway between the `quantile` of the known-class references and the median of the
    /// unseen-class references (each cluster scored with its whole class left out).
    Midpoint,
    /// The equal-error point of the two reference sets: the threshold at which the share of
    /// known-class references above it equals the share of unseen-class references below it.
    /// Needs no quantile.
    EqualError,
}

/// Parameters of the gate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GateParams {
    /// How the threshold is set.
    pub rule: GateRule,
    /// The quantile of the known-class references.
    pub quantile: f64,
    /// What the references are: past instances (default) or single clusters.
    pub reference: Reference,
    /// Reference clusters used per class at most (evenly spaced), bounding the cost.
    pub max_references: usize,
    /// Scale the threshold as far as the learner's own answers demand ([`learned_threshold`]
    /// on the answers' scores over the threshold at their time): each past answer says whether
    /// the instance asked about was of a new class.
    pub learn: bool,
    /// With `learn`: what a missed new class costs against a firing on a known class.
    pub miss_cost: f64,
    /// With `learn`: how many of the latest answers are read (each costs a model fit per
    /// question).
    pub max_answers: usize,
    /// With `learn`: the clusters all those fits may hold together, per question; on a large
    /// memory fewer (the latest) answers are read.
    pub answer_budget: usize,
    /// With `learn`: weigh each past answer by how much likelier a new class was then than now
    /// ([`crate::discovery_weights`], Good–Turing on the learner's answers), so that the
    /// threshold follows the falling discovery rate. Off by default.
    pub discovery_prior: bool,
    /// A ceiling for the threshold, learned or not: at most this quantile of the unseen-class
    /// references (what a new class scores under today's memory, its class left out). The
    /// answers only tell about what was asked, so a class never asked about cannot lower the
    /// learned threshold; this keeps the gate open to candidates that score as a simulated new
    /// class does. None (the default): no ceiling.
    pub unseen_cap: Option<f64>,
}

impl Default for GateParams {
    fn default() -> Self {
        Self {
            rule: GateRule::KnownQuantile,
            quantile: 0.9,
            reference: Reference::Instances,
            max_references: 64,
            learn: true,
            miss_cost: 3.0,
            max_answers: 50,
            answer_budget: 200_000,
            discovery_prior: false,
            unseen_cap: None,
        }
    }
}

impl GateParams {
    /// Every field in range, or an error naming it (`gate.quantile`).
    pub fn check(&self) -> Result<(), ParamError> {
        check_range("hybrid", "gate.quantile", self.quantile, 0.0, 1.0)?;
        if let Some(q) = self.unseen_cap {
            check_range("hybrid", "gate.unseen_cap", q, 0.0, 1.0)?;
        }
        curio_core::check_positive("hybrid", "gate.miss_cost", self.miss_cost)?;
        if self.answer_budget == 0 {
            return Err(ParamError::new(
                "hybrid",
                "gate.answer_budget",
                0,
                "an integer >= 1",
            ));
        }
        if self.max_answers == 0 {
            return Err(ParamError::new(
                "hybrid",
                "gate.max_answers",
                0,
                "an integer >= 1",
            ));
        }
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

    /// `t` held to at most the `unseen_cap` quantile of the unseen references (`t` itself
    /// without a cap, or without unseen references).
    pub fn ceiling(&self, t: f64, r: &References) -> f64 {
        match self.unseen_cap.and_then(|q| quantile(&r.unseen, q)) {
            Some(u) => t.min(u),
            None => t,
        }
    }

    /// The threshold for these references; `None` when they cannot set one (then the gate is
    /// open: the learner knows too little to tell a new mode of a known class from a new class).
    pub fn threshold(&self, r: &References) -> Option<f64> {
        match self.rule {
            GateRule::KnownQuantile => quantile(&r.known, self.quantile),
            GateRule::Midpoint => {
                Some(0.5 * (quantile(&r.known, self.quantile)? + quantile(&r.unseen, 0.5)?))
            }
            GateRule::EqualError => equal_error(&r.known, &r.unseen),
        }
    }
}

/// The threshold nearest to `prior` among those with the least cost on the past `answers`: an
/// answer above the threshold that was a known class costs 1, one at or below it that was new
/// costs `miss_cost`.
/// With no answer against it, `prior` stands; answers above it that were all known classes
/// raise it past them, new classes below it lower it.
pub fn learned_threshold(prior: f64, answers: &[Answer], miss_cost: f64) -> f64 {
    learned_threshold_weighted(prior, answers, &vec![1.0; answers.len()], miss_cost)
}

/// [`learned_threshold`] with answer `i` counting `weights[i]` times (for example
/// [`crate::discovery_weights`]).
pub fn learned_threshold_weighted(
    prior: f64,
    answers: &[Answer],
    weights: &[f64],
    miss_cost: f64,
) -> f64 {
    assert_eq!(answers.len(), weights.len(), "one weight per answer");
    let mut a: Vec<(f64, bool, f64)> = answers
        .iter()
        .zip(weights)
        .filter(|(a, _)| a.score.is_finite())
        .map(|(a, &w)| (a.score, a.new, w))
        .collect();
    if a.is_empty() || !prior.is_finite() {
        return prior;
    }
    a.sort_by(|x, y| x.0.total_cmp(&y.0));
    // Threshold in [a[i-1], a[i]) (i = 0: below all): the first i answers do not fire.
    let known_total: f64 = a.iter().filter(|x| !x.1).map(|x| x.2).sum();
    let (mut new_below, mut known_below) = (0.0, 0.0);
    let mut best: Option<(f64, f64)> = None;
    for i in 0..=a.len() {
        if i > 0 {
            if a[i - 1].1 {
                new_below += a[i - 1].2;
            } else {
                known_below += a[i - 1].2;
            }
            // Equal scores cannot be split.
            if i < a.len() && a[i].0 == a[i - 1].0 {
                continue;
            }
        }
        let errors = miss_cost * new_below + (known_total - known_below);
        let lo = if i == 0 {
            f64::NEG_INFINITY
        } else {
            a[i - 1].0
        };
        let hi = a.get(i).map_or(f64::INFINITY, |x| x.0);
        let t = if prior < lo {
            lo
        } else if prior >= hi {
            if lo.is_finite() {
                0.5 * (lo + hi)
            } else {
                hi - 1e-9 * hi.abs().max(1e-12)
            }
        } else {
            prior
        };
        let better = match best {
            None => true,
            Some((e, bt)) => errors < e || (errors == e && (t - prior).abs() < (bt - prior).abs()),
        };
        if better {
            best = Some((errors, t));
        }
    }
    best.map_or(prior, |b| b.1)
}

/// The threshold `t` among the reference values that best balances the share of `known` above
/// `t` against the share of `unseen` at or below it; `None` unless both are non-empty.
pub fn equal_error(known: &[f64], unseen: &[f64]) -> Option<f64> {
    let finite = |v: &[f64]| -> Vec<f64> {
        let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        s.sort_by(f64::total_cmp);
        s
    };
    let (k, u) = (finite(known), finite(unseen));
    if k.is_empty() || u.is_empty() {
        return None;
    }
    let share = |s: &[f64], t: f64| s.partition_point(|&x| x <= t) as f64 / s.len() as f64;
    k.iter()
        .chain(&u)
        .map(|&t| (t, ((1.0 - share(&k, t)) - share(&u, t)).abs()))
        .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.total_cmp(&b.0)))
        .map(|(t, _)| t)
}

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
            fired_only: self.rank_fired,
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
    fired_only: bool,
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
            n if self.fired_only => {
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
