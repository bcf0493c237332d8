//! A query strategy written outside Curio's own crates, as the worked example of the plug-in
//! surface (see `docs/extending.md`): **diverse curiosity** chooses k of m candidates greedily,
//! each time taking the candidate with the best curiosity score plus `weight` times its distance
//! (in mean features, relative to the largest such distance) to the candidates already chosen.
//! With k = 1 it is plain curiosity.
//!
//! [`register`] adds it to a [`Registry`] as kind `diverse-curiosity`.
#![deny(missing_docs)]

use curio_core::{Candidate, Checked, LearnerView, ParamError, QueryStrategy, Result, Selection};
use curio_query::{Curiosity, CuriosityParams, Probability};
use curio_registry::{parse_params, Component, Registry};
use ndarray::{Array1, Axis};
use rand::RngCore;
use serde::{Deserialize, Serialize};

/// Parameters of [`DiverseCuriosity`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DiverseCuriosityParams {
    /// Weight of the diversity term against the (min-max scaled) curiosity score.
    pub weight: f64,
    /// The curiosity definition of p.
    pub probability: Probability,
}

impl Default for DiverseCuriosityParams {
    fn default() -> Self {
        Self {
            weight: 0.5,
            probability: Probability::Distance,
        }
    }
}

impl Checked for DiverseCuriosityParams {
    type Output = DiverseCuriosity;
    fn check(&self) -> Result<DiverseCuriosity, ParamError> {
        if !(self.weight.is_finite() && self.weight >= 0.0) {
            return Err(ParamError::new(
                "diverse-curiosity",
                "weight",
                self.weight,
                "a finite number >= 0",
            ));
        }
        let curiosity = CuriosityParams {
            probability: self.probability,
            ..Default::default()
        }
        .check()?;
        Ok(DiverseCuriosity {
            weight: self.weight,
            curiosity,
        })
    }
}

/// Curiosity with a diversity bonus across the chosen set.
#[derive(Debug, Clone)]
pub struct DiverseCuriosity {
    weight: f64,
    curiosity: Curiosity,
}

impl QueryStrategy for DiverseCuriosity {
    fn name(&self) -> &str {
        "diverse-curiosity"
    }

    fn scores(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
    ) -> Result<Option<Vec<f64>>> {
        self.curiosity.scores(learner, candidates)
    }

    fn select(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
        k: usize,
        rng: &mut dyn RngCore,
    ) -> Result<Selection> {
        let Some(scores) = self.scores(learner, candidates)? else {
            return Ok(curio_core::random_selection(candidates.len(), k, rng));
        };
        let (lo, hi) = scores
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &s| {
                (a.min(s), b.max(s))
            });
        let scaled: Vec<f64> = scores
            .iter()
            .map(|s| if hi > lo { (s - lo) / (hi - lo) } else { 0.0 })
            .collect();
        let means: Vec<Array1<f32>> = candidates
            .iter()
            .map(|c| c.features.mean_axis(Axis(0)).expect("non-empty"))
            .collect();
        let dist = |a: usize, b: usize| {
            (&means[a] - &means[b])
                .mapv(|v| (v as f64).powi(2))
                .sum()
                .sqrt()
        };
        let max_d = (0..means.len())
            .flat_map(|a| (0..a).map(move |b| (a, b)))
            .map(|(a, b)| dist(a, b))
            .fold(0.0, f64::max)
            .max(1e-12);
        let mut chosen: Vec<usize> = Vec::new();
        while chosen.len() < k.min(candidates.len()) {
            let best = (0..candidates.len())
                .filter(|i| !chosen.contains(i))
                .map(|i| {
                    let div = chosen
                        .iter()
                        .map(|&c| dist(i, c) / max_d)
                        .fold(f64::INFINITY, f64::min);
                    let div = if chosen.is_empty() { 0.0 } else { div };
                    (i, scaled[i] + self.weight * div)
                })
                // NaN scores rank last; the earliest candidate wins ties, so one is always chosen.
                .map(|(i, v)| (i, if v.is_nan() { f64::NEG_INFINITY } else { v }))
                .fold(None, |acc: Option<(usize, f64)>, x| match acc {
                    Some(a) if a.1 >= x.1 => Some(a),
                    _ => Some(x),
                })
                .expect("a candidate is left to choose");
            chosen.push(best.0);
        }
        Ok(Selection {
            chosen,
            scores: Some(scores),
            ..Default::default()
        })
    }
}

/// Register `diverse-curiosity` in `registry`.
pub fn register(registry: &mut Registry) {
    registry.register_query(
        "diverse-curiosity",
        Box::new(|c: &Component| {
            Ok(
                Box::new(parse_params::<DiverseCuriosityParams>("query strategy", c)?)
                    as Box<dyn QueryStrategy>,
            )
        }),
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use curio_core::{ClassClusters, Cluster, ClusterMemory};

    struct View(ClusterMemory);
    impl LearnerView for View {
        fn memory(&self) -> &ClusterMemory {
            &self.0
        }
        fn predict_proba(&self, _: ndarray::ArrayView2<'_, f32>) -> Result<ndarray::Array2<f32>> {
            unreachable!()
        }
        fn threshold(&self) -> Option<f64> {
            Some(1.0)
        }
    }

    #[test]
    fn second_pick_prefers_a_different_region() {
        let mut c = ClassClusters::new(0);
        c.clusters.push(Cluster::from_point(&[0.0, 0.0]));
        let view = View(ClusterMemory {
            dim: 2,
            classes: vec![c],
        });
        // Two near-duplicate novel candidates far right, one novel candidate up.
        let a = ndarray::array![[10.0f32, 0.0]];
        let b = ndarray::array![[10.1f32, 0.0]];
        let up = ndarray::array![[0.0f32, 9.0]];
        let cands = [
            Candidate::new(0, a.view()),
            Candidate::new(1, b.view()),
            Candidate::new(2, up.view()),
        ];
        let plain = Curiosity::clone(&CuriosityParams::default().check().unwrap())
            .select(&view, &cands, 2, &mut rand::thread_rng())
            .unwrap();
        assert_eq!(plain.chosen, vec![1, 0]);
        let s = DiverseCuriosityParams {
            weight: 1.0,
            ..Default::default()
        }
        .check()
        .unwrap()
        .select(&view, &cands, 2, &mut rand::thread_rng())
        .unwrap();
        assert_eq!(s.chosen, vec![1, 2]);
    }

    #[test]
    fn nan_values_still_choose_real_candidates() {
        let mut c = ClassClusters::new(0);
        c.clusters.push(Cluster::from_point(&[0.0, 0.0]));
        let view = View(ClusterMemory {
            dim: 2,
            classes: vec![c],
        });
        let nan = ndarray::array![[f32::NAN, f32::NAN]];
        let cands = [
            Candidate::new(0, nan.view()),
            Candidate::new(1, nan.view()),
            Candidate::new(2, nan.view()),
        ];
        // NaN features make every distance to the first pick NaN, and weight 0 times the
        // resulting infinite diversity is NaN: every value of the second pick is NaN.
        let s = DiverseCuriosityParams {
            weight: 0.0,
            ..Default::default()
        }
        .check()
        .unwrap()
        .select(&view, &cands, 2, &mut rand::thread_rng())
        .unwrap();
        assert_eq!(
            s.chosen,
            vec![0, 1],
            "the earliest candidates, never usize::MAX"
        );
    }

    #[test]
    fn is_built_from_a_config_section() {
        let mut r = Registry::with_builtins();
        register(&mut r);
        let section: Component =
            toml::from_str("kind = \"diverse-curiosity\"\nweight = 0.25\n").unwrap();
        assert_eq!(r.query(&section).unwrap().name(), "diverse-curiosity");
        let bad: Component =
            toml::from_str("kind = \"diverse-curiosity\"\nwieght = 0.25\n").unwrap();
        assert!(r.query(&bad).err().unwrap().to_string().contains("wieght"));
    }
}
