//! The self-calibrated gate: its threshold from the learner's own clusters, and learned from
//! the answers the learner received.

use curio_core::{check_range, quantile, ParamError};
use serde::{Deserialize, Serialize};

use crate::{Answer, Reference, References};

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

#[cfg(test)]
mod tests {
    use crate::fixtures::*;
    use crate::*;

    #[test]
    fn the_threshold_moves_only_as_far_as_the_answers_demand() {
        // Nothing against the prior: it stands.
        let agree = [answer(2, 3.0, true), answer(3, 0.5, false)];
        assert_eq!(learned_threshold(1.0, &agree, 1.0), 1.0);
        assert_eq!(learned_threshold(1.0, &[], 1.0), 1.0);
        // Its last five firings were all answered with known classes: raised past them, still
        // below the new classes.
        let mut h = agree.to_vec();
        for (t, s) in [(4, 1.2), (5, 1.3), (6, 1.5), (7, 1.4), (8, 1.6)] {
            h.push(answer(t, s, false));
        }
        let t = learned_threshold(1.0, &h, 1.0);
        assert!((1.6..3.0).contains(&t), "{t}");
        // A new class below the prior lowers it, to between the known and the new answer.
        let low = [answer(2, 0.8, true), answer(3, 0.5, false)];
        let t = learned_threshold(1.0, &low, 1.0);
        assert!((0.5..0.8).contains(&t), "{t}");
    }
}
