//! Label-free novelty detection for Curio: scores computed from the learner's cluster memory
//! alone (counts, means and variances; no stored image or feature), and the query strategies
//! built on them.
//!
//! - [`NoveltyModel`] — one of four [`Score`]s: tied-covariance Mahalanobis (diagonal or shrunk
//!   full, optionally on unit-length vectors), relative Mahalanobis, nearest-cluster distance over
//!   the class's spread, and mean distance to the k nearest centroids. It also scores the
//!   learner's own clusters with themselves or their class left out ([`References`]), which is
//!   how a gate is calibrated without pool labels.
//! - [`Novelty`] (`kind = "novelty"`) — always asks about the most novel candidate.
//! - [`Hybrid`] (`kind = "hybrid"`) — asks about the most novel candidate when a
//!   [`GateParams`] gate judges it to be of an unseen class, and otherwise defers to another
//!   strategy (margin by default).
//! - [`missing_mass`], [`discovery_weights`] — how likely a new class still is, from the
//!   learner's own answers (Good–Turing), for a gate that follows the discovery rate.
//!
//! docs/strategies.md gives the formulas.
#![deny(missing_docs)]

mod discovery;
mod model;
mod strategy;

pub use discovery::{discovery_weights, missing_mass};

pub use model::{
    answers, Aggregate, Answer, Covariance, Exclude, NoveltyModel, NoveltyParams, Point, Reference,
    References, Score,
};
pub use strategy::{
    candidate_scores, equal_error, learned_threshold, learned_threshold_weighted, GateParams,
    GateRule, Hybrid, HybridParams, Novelty,
};

#[cfg(test)]
mod tests {
    use super::*;
    use curio_core::quantile;
    use curio_core::{
        Candidate, Checked, ClassClusters, Cluster, ClusterMemory, LearnerView, QueryStrategy,
    };
    use curio_query::{Uncertainty, UncertaintyKind};
    use ndarray::{Array2, ArrayView2};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A learner view whose "classifier" is a softmax over negative squared distances to the
    /// class means (so the class boundary is where two means are equally near).
    struct View(ClusterMemory);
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
    fn memory_at(rng: &mut ChaCha8Rng, dim: usize, modes: &[&[(f32, f32)]]) -> ClusterMemory {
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
    fn memory(rng: &mut ChaCha8Rng, dim: usize) -> ClusterMemory {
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
    const BASE: f32 = 10.0;

    /// Ten images around `at` (its last coordinate shifted by `BASE`).
    fn instance(rng: &mut ChaCha8Rng, at: &[f32]) -> Array2<f32> {
        let n = at.len();
        Array2::from_shape_fn((10, n), |(_, k)| {
            at[k] + if k == n - 1 { BASE } else { 0.0 } + rng.gen_range(-0.5f32..0.5)
        })
    }

    fn all_scores() -> Vec<NoveltyParams> {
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

    #[test]
    fn a_per_class_spread_tells_a_look_alike_from_a_new_object_of_a_broad_class() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // Class 0 varies along axis 1 only, class 1 along axis 0 only: the shared variance is
        // broad on both axes.
        let mem = memory_at(
            &mut rng,
            4,
            &[
                &[(0.0, 0.0), (0.0, 2.0), (0.0, 4.0)],
                &[(6.0, 10.0), (8.0, 10.0), (10.0, 10.0)],
            ],
        );
        // A new object of class 0, further along its own axis; and something beside class 0
        // along the axis on which class 0 never varies.
        let new_object = [0.0, 7.0, 0.0, BASE as f64];
        let look_alike = [2.5, 2.0, 0.0, BASE as f64];
        let scores = |covariance| {
            let p = NoveltyParams {
                covariance,
                ..Default::default()
            };
            let m = NoveltyModel::fit(&mem, &p).unwrap();
            let s = |x: &[f64]| m.score(&m.point(x), Exclude::Nothing).unwrap();
            (s(&new_object), s(&look_alike))
        };
        let (object, alike) = scores(Covariance::Diagonal);
        assert!(object > alike, "shared: {object} vs {alike}");
        let (object, alike) = scores(Covariance::PerClass);
        assert!(alike > object, "per class: {object} vs {alike}");
        // With a prior of many vectors, the per-class score is the shared one.
        let shared = NoveltyModel::fit(&mem, &NoveltyParams::default()).unwrap();
        let p = NoveltyParams {
            covariance: Covariance::PerClass,
            class_prior: 1e12,
            ..Default::default()
        };
        let per_class = NoveltyModel::fit(&mem, &p).unwrap();
        for x in [new_object, look_alike] {
            for ex in [Exclude::Nothing, Exclude::Clusters(0, &[1])] {
                let a = shared.score(&shared.point(&x), ex).unwrap();
                let b = per_class.score(&per_class.point(&x), ex).unwrap();
                assert!((a - b).abs() < 1e-6 * a, "{ex:?}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn a_far_candidate_is_judged_novel_by_every_score() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let view = View(memory(&mut rng, 6));
        let near0 = instance(&mut rng, &[0.1, 0.8, 0.0, 0.0, 0.0, 0.0]);
        let near1 = instance(&mut rng, &[4.0, 1.6, 0.0, 0.0, 0.0, 0.0]);
        let far = instance(&mut rng, &[2.0, 0.0, 9.0, -6.0, 0.0, 0.0]);
        let cands = [
            Candidate::new(0, near0.view()),
            Candidate::new(1, far.view()),
            Candidate::new(2, near1.view()),
        ];
        for p in all_scores() {
            let model = NoveltyModel::fit(view.memory(), &p).unwrap();
            let s = candidate_scores(&model, &cands);
            assert!(s[1] > s[0] && s[1] > s[2], "{p:?}: {s:?}");
            let novelty = p.check().unwrap();
            let sel = novelty.select(&view, &cands, 1, &mut rng).unwrap();
            assert_eq!(sel.chosen, vec![1], "{p:?}");
            // The gate, calibrated on the memory alone, fires for the far candidate only.
            let refs = model.references(Reference::Clusters, 64);
            assert_eq!(refs.known.len(), 6, "{p:?}");
            assert_eq!(refs.unseen.len(), 6, "{p:?}");
            let t = GateParams {
                quantile: 1.0,
                ..Default::default()
            }
            .threshold(&refs)
            .unwrap();
            assert!(s[1] > t && s[0] <= t && s[2] <= t, "{p:?}: {s:?} vs {t}");
            // A class left out scores as more novel than a mode left out, on median.
            assert!(
                quantile(&refs.unseen, 0.5) > quantile(&refs.known, 0.5),
                "{p:?}: {refs:?}"
            );
        }
        // Instances: tag the clusters as if modes 0-1 came from one increment and mode 2 from
        // another; each class then has two reference units, scored by their weighted means.
        let mut mem = view.memory().clone();
        for class in &mut mem.classes {
            for (m, c) in class.clusters.iter_mut().enumerate() {
                c.origin = Some(if m < 2 { 1 } else { 2 });
            }
        }
        let model = NoveltyModel::fit(&mem, &NoveltyParams::default()).unwrap();
        let refs = model.references(Reference::Instances, 64);
        assert_eq!((refs.known.len(), refs.unseen.len()), (4, 4));
        assert_eq!(model.references(Reference::Clusters, 64).known.len(), 6);
        // Untagged clusters count one by one, and the cap bounds the units per class.
        let plain = NoveltyModel::fit(view.memory(), &NoveltyParams::default()).unwrap();
        assert_eq!(plain.references(Reference::Instances, 64).known.len(), 6);
        assert_eq!(plain.references(Reference::Instances, 2).known.len(), 4);
    }

    /// Two classes that meet: modes at x = 0, 1.5, 3 and x = 2, 3.5, 5 (class means 1.5 and
    /// 3.5), and four instances: inside class 0, on the boundary (x = 2.5, inside both classes'
    /// spread), inside class 1, and far from both.
    fn two_classes_and_four_instances(rng: &mut ChaCha8Rng) -> (View, [Array2<f32>; 4]) {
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

    fn margin() -> Box<dyn QueryStrategy> {
        Box::new(Uncertainty::new(UncertaintyKind::Margin))
    }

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

    /// Scores candidates by id: a ranking that disagrees with novelty.
    #[derive(Debug)]
    struct ById(Vec<(usize, f64)>);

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
    fn full_covariance_by_woodbury_equals_the_dense_solve() {
        use linfa_linalg::cholesky::SolveCInplace;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        // 6 clusters in 8 dimensions: fewer clusters than dimensions, so the low-rank path runs.
        let mem = memory_at(
            &mut rng,
            8,
            &[
                &[(0.0, 0.0), (1.0, 0.5), (0.5, 2.0)],
                &[(4.0, 0.0), (3.0, 1.0), (5.0, 1.5)],
            ],
        );
        let p = NoveltyParams {
            covariance: Covariance::Full,
            normalize: false,
            shrinkage: 0.2,
            ..Default::default()
        };
        let m = NoveltyModel::fit(&mem, &p).unwrap();
        // The dense covariance: (1 - a) S / (N - K) + a tr(S) / ((N - K) d) I.
        let d = 8;
        let (mut s, mut means) = (Array2::<f64>::zeros((d, d)), Vec::new());
        for class in &mem.classes {
            let n: f64 = class.represented() as f64;
            let mu: Vec<f64> = (0..d)
                .map(|k| {
                    class
                        .clusters
                        .iter()
                        .map(|c| c.count as f64 * c.mean[k])
                        .sum::<f64>()
                        / n
                })
                .collect();
            for c in &class.clusters {
                for a in 0..d {
                    s[[a, a]] += c.m2[a];
                    for b in 0..d {
                        s[[a, b]] += c.count as f64 * (c.mean[a] - mu[a]) * (c.mean[b] - mu[b]);
                    }
                }
            }
            means.push(mu);
        }
        let dof = (mem.represented() - 2) as f64;
        let tr: f64 = (0..d).map(|k| s[[k, k]]).sum();
        let mut cov = s * (0.8 / dof);
        for k in 0..d {
            cov[[k, k]] += 0.2 * tr / dof / d as f64;
        }
        let x = [2.0, 3.0, -1.0, 0.5, 0.0, 1.0, 2.0, 10.5];
        let want = means
            .iter()
            .map(|mu| {
                let r: Vec<f64> = x.iter().zip(mu).map(|(a, b)| a - b).collect();
                let mut y = ndarray::Array2::from_shape_vec((d, 1), r.clone()).unwrap();
                cov.clone().solvec_inplace(&mut y).unwrap();
                r.iter().zip(y.iter()).map(|(a, b)| a * b).sum::<f64>() / d as f64
            })
            .fold(f64::INFINITY, f64::min);
        let got = m.score(&m.point(&x), Exclude::Nothing).unwrap();
        assert!((got - want).abs() < 1e-9 * want.max(1.0), "{got} vs {want}");
    }

    #[test]
    fn mahalanobis_matches_a_direct_computation() {
        // One class, two clusters in 2-D: class mean, pooled variance and distance by hand.
        let a = Cluster::from_stats(4, vec![0.0, 0.0], &[1.0, 4.0]);
        let b = Cluster::from_stats(2, vec![3.0, 0.0], &[1.0, 2.0]);
        let mem = ClusterMemory {
            dim: 2,
            classes: vec![ClassClusters {
                label: 0,
                clusters: vec![a, b],
            }],
        };
        let p = NoveltyParams {
            normalize: false,
            shrinkage: 0.0,
            ..Default::default()
        };
        let m = NoveltyModel::fit(&mem, &p).unwrap();
        // mean = (4*0 + 2*3)/6 = 1; scatter x = 3*1 + 1*1 + 4*1 + 2*4 = 16, y = 3*4 + 1*2 = 14; dof 5.
        let (vx, vy) = (16.0 / 5.0, 14.0 / 5.0);
        let want = ((2.0f64 - 1.0).powi(2) / vx + 1.0 / vy) / 2.0;
        let got = m.score(&m.point(&[2.0, 1.0]), Exclude::Nothing).unwrap();
        assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        // Leaving cluster b out moves the class mean to a's: (3-0)^2/vx / 2.
        let b_out = m
            .score(&m.point(&[3.0, 0.0]), Exclude::Clusters(0, &[1]))
            .unwrap();
        assert!((b_out - 9.0 / vx / 2.0).abs() < 1e-12);
        assert_eq!(m.score(&m.point(&[0.0, 0.0]), Exclude::Class(0)), None);
        let bad = NoveltyParams {
            covariance: Covariance::Full,
            shrinkage: 0.0,
            ..Default::default()
        };
        let e = bad.check().unwrap_err().to_string();
        assert!(e.contains("shrinkage"), "{e}");
        // Equal error: known {1, 2, 3, 10}, unseen {4, 5, 6, 0.5}: at t = 3 one known of four is
        // above and one unseen of four is at or below.
        assert_eq!(
            equal_error(&[1.0, 2.0, 3.0, 10.0], &[4.0, 5.0, 6.0, 0.5]),
            Some(3.0)
        );
        assert_eq!(equal_error(&[1.0], &[]), None);
        let e = GateParams {
            quantile: 1.5,
            ..Default::default()
        }
        .check()
        .unwrap_err()
        .to_string();
        assert!(e.contains("gate.quantile") && e.contains("1.5"), "{e}");
    }

    fn answer(increment: u64, score: f64, new: bool) -> Answer {
        Answer {
            increment,
            score,
            new,
        }
    }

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

    /// A memory of one-point clusters whose classes were answered at the given increments.
    fn answered(history: &[&[u64]]) -> ClusterMemory {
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

    #[test]
    fn the_discovery_prior_follows_the_classes_answered_once() {
        // Class 0 answered at 1, 3 and 4 (twice in increment 4's clusters), class 1 at 2.
        let mem = answered(&[&[1, 3, 4, 4], &[2]]);
        assert_eq!(missing_mass(&mem, 1), 1.0, "nothing answered yet");
        assert_eq!(missing_mass(&mem, 2), (1.0 + 1.0) / (1.0 + 1.0));
        assert_eq!(missing_mass(&mem, 3), (2.0 + 1.0) / (2.0 + 1.0));
        assert_eq!(missing_mass(&mem, 4), (1.0 + 1.0) / (3.0 + 1.0));
        assert_eq!(missing_mass(&mem, u64::MAX), (1.0 + 1.0) / (4.0 + 1.0));
        // Every class answered twice: new classes have grown rare.
        let late = answered(&[&[1, 3, 5], &[2, 4, 6], &[7, 8]]);
        assert_eq!(missing_mass(&late, u64::MAX), 1.0 / 9.0);
        // A class missed early (a new one scored under the threshold at increment 2) and five
        // known-class answers over it since: unweighted, the miss holds the threshold down at
        // the prior; at today's odds it weighs 1/9 and the threshold rises past the firings.
        let mut history = vec![answer(2, 0.9, true)];
        for (t, s) in [(3, 1.1), (4, 1.2), (5, 1.3), (6, 1.4), (7, 1.5)] {
            history.push(answer(t, s, false));
        }
        let w = discovery_weights(&late, &history);
        assert_eq!(
            w[0],
            (1.0 / 9.0) / 1.0,
            "the miss came when one class was known"
        );
        assert!(w[1..].iter().all(|&w| w >= 1.0), "{w:?}");
        let plain = learned_threshold(1.0, &history, 6.0);
        let weighted = learned_threshold_weighted(1.0, &history, &w, 6.0);
        assert!(plain < 0.9 + 1e-9, "{plain}");
        assert!(weighted >= 1.5, "none of the five would fire: {weighted}");
        // With every weight 1 the weighted rule is the plain one, to the bit.
        let ones = vec![1.0; history.len()];
        assert_eq!(
            learned_threshold_weighted(1.0, &history, &ones, 6.0).to_bits(),
            plain.to_bits()
        );
    }

    /// Class 0 learned at increment 1 (mode x = 0), class 1 (one mode at `other`) new at 2,
    /// then six instances of class 0 ever farther from what it held (y = 3, 7, ..., 47): the
    /// last five fired the gate when asked about, and each was answered with a known class.
    fn five_known_firings(rng: &mut ChaCha8Rng, other: (f32, f32)) -> View {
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

    #[test]
    fn reading_the_answers_keeps_to_its_budget_newest_first() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        // Two classes of six instances each, one cluster per instance, increments 1..=12.
        let modes: Vec<(f32, f32)> = (0..6).map(|i| (0.0, 2.0 * i as f32)).collect();
        let far: Vec<(f32, f32)> = (0..6).map(|i| (30.0, 2.0 * i as f32)).collect();
        let mut mem = memory_at(&mut rng, 4, &[&modes, &far]);
        for (j, class) in mem.classes.iter_mut().enumerate() {
            for (i, c) in class.clusters.iter_mut().enumerate() {
                c.origin = Some((2 * i + j + 1) as u64);
            }
        }
        let p = NoveltyParams::default();
        let one = |_: &NoveltyModel| Some(1.0);
        let incs = |a: Vec<Answer>| a.iter().map(|a| a.increment).collect::<Vec<_>>();
        // Increment 1 has nothing before it; every later one is read.
        assert_eq!(
            incs(answers(&mem, &p, &one, 50, usize::MAX)),
            (2..=12).collect::<Vec<_>>()
        );
        assert_eq!(
            incs(answers(&mem, &p, &one, 3, usize::MAX)),
            vec![10, 11, 12]
        );
        // Increment t's model holds t - 1 clusters: 11 + 10 + 9 = 30 fit a budget of 30.
        assert_eq!(incs(answers(&mem, &p, &one, 50, 30)), vec![10, 11, 12]);
        assert_eq!(incs(answers(&mem, &p, &one, 50, 29)), vec![11, 12]);
        // The newest is read even when its model alone is over the budget.
        assert_eq!(incs(answers(&mem, &p, &one, 50, 1)), vec![12]);
        // The models are fitted in parallel: on one thread or four, the same answers, bit for
        // bit, in the same order.
        let gate = GateParams::default();
        let scale = |m: &NoveltyModel| gate.threshold(&m.references(gate.reference, 64));
        let on = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| answers(&mem, &p, &scale, 50, usize::MAX))
        };
        let (one_thread, four) = (on(1), on(4));
        // Before increments 2 and 3 no class has two instances: their models give no threshold.
        assert_eq!((one_thread.len(), four.len()), (9, 9));
        for (a, b) in one_thread.iter().zip(&four) {
            assert_eq!(
                (a.increment, a.score.to_bits(), a.new),
                (b.increment, b.score.to_bits(), b.new)
            );
        }
    }
}
