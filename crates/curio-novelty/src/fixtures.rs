//! Test fixtures shared by the modules' tests: a learner view over a memory, memories of
//! Gaussian modes, instances drawn near a point, and the answers a memory records.

use curio_core::{Candidate, ClassClusters, Cluster, ClusterMemory, LearnerView, QueryStrategy};
use curio_query::{Uncertainty, UncertaintyKind};
use ndarray::{Array2, ArrayView2};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::*;

/// A learner view whose "classifier" is a softmax over negative squared distances to the
/// class means (so the class boundary is where two means are equally near).
pub(crate) struct View(pub(crate) ClusterMemory);
impl LearnerView for View {
    fn memory(&self) -> &ClusterMemory {
        &self.0
    }
    fn predict_proba(&self, x: ArrayView2<'_, f32>) -> curio_core::Result<Array2<f32>> {
        let means: Vec<Vec<f64>> = self
            .0
            .classes
            .iter()
            .map(|c| {
                let n = c.represented() as f64;
                (0..self.0.dim)
                    .map(|k| {
                        c.clusters
                            .iter()
                            .map(|cl| cl.count as f64 * cl.mean[k])
                            .sum::<f64>()
                            / n
                    })
                    .collect()
            })
            .collect();
        let mut p = Array2::zeros((x.nrows(), means.len()));
        for (i, row) in x.rows().into_iter().enumerate() {
            let logits: Vec<f64> = means
                .iter()
                .map(|m| {
                    -row.iter()
                        .zip(m)
                        .map(|(&a, b)| (a as f64 - b).powi(2))
                        .sum::<f64>()
                })
                .collect();
            let mx = logits.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let z: f64 = logits.iter().map(|l| (l - mx).exp()).sum();
            for (j, l) in logits.iter().enumerate() {
                p[[i, j]] = ((l - mx).exp() / z) as f32;
            }
        }
        Ok(p)
    }
    fn threshold(&self) -> Option<f64> {
        None
    }
}

/// One class per entry of `modes`, each mode (its first two coordinates) a cluster of 20
/// points of spread 0.3, built by pushing real points through Welford's update.
pub(crate) fn memory_at(
    rng: &mut ChaCha8Rng,
    dim: usize,
    modes: &[&[(f32, f32)]],
) -> ClusterMemory {
    let mut classes = Vec::new();
    for (label, class_modes) in modes.iter().enumerate() {
        let mut cc = ClassClusters::new(label);
        for &(a, b) in class_modes.iter() {
            let mut mode = vec![0.0f32; dim];
            mode[dim - 1] = BASE;
            mode[0] = a;
            mode[1] = b;
            let pts: Vec<Vec<f32>> = (0..20)
                .map(|_| mode.iter().map(|&v| v + rng.gen_range(-0.5..0.5)).collect())
                .collect();
            let mut c = Cluster::from_point(&pts[0]);
            pts[1..].iter().for_each(|p| c.push(p));
            cc.clusters.push(c);
        }
        classes.push(cc);
    }
    ClusterMemory { dim, classes }
}

/// Two well separated classes (x near 0 and 4) of three modes each.
pub(crate) fn memory(rng: &mut ChaCha8Rng, dim: usize) -> ClusterMemory {
    memory_at(
        rng,
        dim,
        &[
            &[(0.0, 0.0), (0.0, 0.8), (0.0, 1.6)],
            &[(4.0, 0.0), (4.0, 0.8), (4.0, 1.6)],
        ],
    )
}

/// Every vector sits `BASE` out along the last axis, so unit-length scaling is well defined
/// (CNN features are non-negative and far from the origin too).
pub(crate) const BASE: f32 = 10.0;

/// Ten images around `at` (its last coordinate shifted by `BASE`).
pub(crate) fn instance(rng: &mut ChaCha8Rng, at: &[f32]) -> Array2<f32> {
    let n = at.len();
    Array2::from_shape_fn((10, n), |(_, k)| {
        at[k] + if k == n - 1 { BASE } else { 0.0 } + rng.gen_range(-0.5f32..0.5)
    })
}

pub(crate) fn all_scores() -> Vec<NoveltyParams> {
    let mut v = Vec::new();
    for score in [
        Score::Mahalanobis,
        Score::RelativeMahalanobis,
        Score::NormalizedDistance,
        Score::KNearest,
    ] {
        for covariance in [Covariance::Diagonal, Covariance::Full, Covariance::PerClass] {
            if covariance != Covariance::Diagonal
                && !matches!(score, Score::Mahalanobis | Score::RelativeMahalanobis)
            {
                continue;
            }
            v.push(NoveltyParams {
                score,
                covariance,
                normalize: false,
                ..Default::default()
            });
        }
    }
    v.push(NoveltyParams::default());
    v
}

/// Two classes that meet: modes at x = 0, 1.5, 3 and x = 2, 3.5, 5 (class means 1.5 and
/// 3.5), and four instances: inside class 0, on the boundary (x = 2.5, inside both classes'
/// spread), inside class 1, and far from both.
pub(crate) fn two_classes_and_four_instances(rng: &mut ChaCha8Rng) -> (View, [Array2<f32>; 4]) {
    let view = View(memory_at(
        rng,
        4,
        &[
            &[(0.0, 0.0), (1.5, 0.0), (3.0, 0.0)],
            &[(2.0, 0.0), (3.5, 0.0), (5.0, 0.0)],
        ],
    ));
    let inside0 = instance(rng, &[0.0, 0.0, 0.0, 0.0]);
    let boundary = instance(rng, &[2.5, 0.0, 0.0, 0.0]);
    let inside1 = instance(rng, &[5.0, 0.0, 0.0, 0.0]);
    let far = instance(rng, &[2.5, 0.0, 12.0, 0.0]);
    (view, [inside0, boundary, inside1, far])
}

pub(crate) fn margin() -> Box<dyn QueryStrategy> {
    Box::new(Uncertainty::new(UncertaintyKind::Margin))
}

/// Scores candidates by id: a ranking that disagrees with novelty.
#[derive(Debug)]
pub(crate) struct ById(pub(crate) Vec<(usize, f64)>);

impl QueryStrategy for ById {
    fn name(&self) -> &str {
        "by-id"
    }
    fn scores(
        &self,
        _: &dyn LearnerView,
        candidates: &[Candidate<'_>],
    ) -> curio_core::Result<Option<Vec<f64>>> {
        let of = |id| self.0.iter().find(|p| p.0 == id).map_or(0.0, |p| p.1);
        Ok(Some(candidates.iter().map(|c| of(c.id)).collect()))
    }
}

pub(crate) fn answer(increment: u64, score: f64, new: bool) -> Answer {
    Answer {
        increment,
        score,
        new,
    }
}

/// A memory of one-point clusters whose classes were answered at the given increments.
pub(crate) fn answered(history: &[&[u64]]) -> ClusterMemory {
    ClusterMemory {
        dim: 1,
        classes: history
            .iter()
            .enumerate()
            .map(|(label, times)| ClassClusters {
                label,
                clusters: times
                    .iter()
                    .map(|&t| Cluster {
                        origin: Some(t),
                        ..Cluster::from_point(&[label as f32])
                    })
                    .collect(),
            })
            .collect(),
    }
}

/// Class 0 learned at increment 1 (mode x = 0), class 1 (one mode at `other`) new at 2,
/// then six instances of class 0 ever farther from what it held (y = 3, 7, ..., 47): the
/// last five fired the gate when asked about, and each was answered with a known class.
pub(crate) fn five_known_firings(rng: &mut ChaCha8Rng, other: (f32, f32)) -> View {
    let modes: Vec<(f32, f32)> = [0.0, 3.0, 7.0, 13.0, 21.0, 32.0, 47.0]
        .iter()
        .map(|&y| (0.0, y))
        .collect();
    let mut mem = memory_at(rng, 4, &[&modes, &[other]]);
    for (c, o) in mem.classes[0]
        .clusters
        .iter_mut()
        .zip([1, 3, 4, 5, 6, 7, 8])
    {
        c.origin = Some(o);
    }
    mem.classes[1].clusters[0].origin = Some(2);
    View(mem)
}
