//! The novelty model: a cluster memory's statistics in a (whitened) space, and the novelty of
//! a vector against it under one of four scores.

use curio_core::{Cluster, ClusterMemory};
use ndarray::Array2;

use crate::moments::moments_without;
use crate::whiten::Whitening;
use crate::{Covariance, NoveltyParams, Score};

/// What to leave out of the memory when scoring (for self-calibration).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exclude<'a> {
    /// Nothing.
    Nothing,
    /// These clusters (positions) of class `.0`: its class mean moves to the mean of the rest.
    Clusters(usize, &'a [usize]),
    /// The whole class: scores it as if it had never been learned.
    Class(usize),
}

/// A class's statistics in the model's space.
#[derive(Debug, Clone)]
pub(crate) struct ClassStat {
    /// Vectors represented.
    pub(crate) n: f64,
    /// Row indices of its clusters in `NoveltyModel::means`.
    pub(crate) clusters: std::ops::Range<usize>,
    /// RMS distance of its vectors to its mean (the median over classes for a one-vector class).
    pub(crate) radius: f64,
}

/// A novelty scorer fitted to one cluster memory.
#[derive(Debug, Clone)]
pub struct NoveltyModel {
    pub(crate) params: NoveltyParams,
    pub(crate) dim: usize,
    pub(crate) classes: Vec<ClassStat>,
    pub(crate) counts: Vec<f64>,
    /// Each cluster's `origin` (the increment that created it).
    pub(crate) origins: Vec<Option<u64>>,
    /// Cluster means (one row per cluster, class order), in the model's space; no rows when no
    /// score reads them after the fit (the diagonal Mahalanobis scores).
    pub(crate) means: Array2<f64>,
    /// Whitened cluster and class means, and the whitening (Mahalanobis scores).
    pub(crate) white: Option<(Whitening, Array2<f64>, Array2<f64>)>,
    /// Background Gaussian: whitening, whitened cluster means and the whitened global mean.
    pub(crate) background: Option<(Whitening, Array2<f64>, Vec<f64>)>,
    /// `covariance = "per-class"`: in whitened space, each cluster's `M2`, and each class's
    /// scatter about its mean (clusters' `M2` plus their counts' deviations).
    pub(crate) per_class: Option<(Array2<f64>, Array2<f64>)>,
}

/// A vector prepared for scoring.
#[derive(Debug, Clone)]
pub struct Point {
    raw: Vec<f64>,
    white: Option<Vec<f64>>,
    background: Option<Vec<f64>>,
}

fn sq_dist(a: impl IntoIterator<Item = f64>, b: impl IntoIterator<Item = f64>) -> f64 {
    a.into_iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

fn unit(v: &mut [f64]) -> f64 {
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x /= n);
    }
    n
}

impl NoveltyModel {
    /// Fit to `memory`; `None` when nothing has been learned.
    pub fn fit(memory: &ClusterMemory, params: &NoveltyParams) -> Option<Self> {
        Self::fit_where(memory, params, &|_| true)
    }

    /// Fit to the clusters of `memory` that `keep` accepts, without copying them; a class
    /// whose clusters are all refused is left out. `None` when nothing is left.
    pub fn fit_where(
        memory: &ClusterMemory,
        params: &NoveltyParams,
        keep: &dyn Fn(&Cluster) -> bool,
    ) -> Option<Self> {
        let kept: Vec<Vec<&Cluster>> = memory
            .classes
            .iter()
            .map(|class| {
                class
                    .clusters
                    .iter()
                    .filter(|c| keep(c))
                    .collect::<Vec<_>>()
            })
            .zip(&memory.classes)
            .filter(|(k, class)| !k.is_empty() || class.clusters.is_empty())
            .map(|(k, _)| k)
            .collect();
        let d = memory.dim;
        let c: usize = kept.iter().map(Vec::len).sum();
        if kept.is_empty() || c == 0 || d == 0 {
            return None;
        }
        let flat: Vec<&Cluster> = kept.iter().flatten().copied().collect();
        // A copy of the cluster means only where they change (unit length) or where a score
        // reads them after the fit: the diagonal Mahalanobis scores read the clusters.
        let copy = params.normalize
            || params.score != Score::Mahalanobis
            || params.covariance == Covariance::Full;
        let mut means = Array2::zeros((if copy { c } else { 0 }, d));
        // Each cluster's M2 is read where it is needed, divided by `s2` of its row.
        let mut s2s = Vec::with_capacity(c);
        let mut counts = Vec::with_capacity(c);
        for (row, cl) in flat.iter().enumerate() {
            counts.push(cl.count as f64);
            if !copy {
                s2s.push(1.0);
                continue;
            }
            let mut mu = cl.mean.clone();
            // Unit-length vectors: a cluster's mean is put on the sphere and its spread scaled
            // by the same factor (first order).
            let scale = if params.normalize { unit(&mut mu) } else { 1.0 };
            s2s.push(if scale > 0.0 { scale * scale } else { 1.0 });
            means
                .row_mut(row)
                .iter_mut()
                .zip(&mu)
                .for_each(|(a, &m)| *a = m);
        }
        let rows: Vec<&[f64]> = (0..c)
            .map(|r| match copy {
                true => means.row(r).to_slice().expect("a standard-layout row"),
                false => flat[r].mean.as_slice(),
            })
            .collect();
        let m2_of = {
            let (flat, s2s) = (&flat, &s2s);
            move |r: usize| {
                let s2 = s2s[r];
                flat[r].m2.iter().map(move |&v| v / s2)
            }
        };
        let origins: Vec<Option<u64>> = flat.iter().map(|c| c.origin).collect();
        let mut classes = Vec::new();
        let mut class_means = Array2::zeros((kept.len(), d));
        let mut start = 0;
        for (j, class) in kept.iter().enumerate() {
            let end = start + class.len();
            let n: f64 = counts[start..end].iter().sum();
            let mut cm = class_means.row_mut(j);
            for (r, &nr) in counts.iter().enumerate().take(end).skip(start) {
                for (a, &m) in cm.iter_mut().zip(rows[r]) {
                    *a += nr * m / n.max(1.0);
                }
            }
            classes.push(ClassStat {
                n,
                clusters: start..end,
                radius: 0.0,
            });
            start = end;
        }
        // Within-class scatter: within-cluster (diagonal) plus between-cluster.
        let mut within = vec![0.0; d];
        for (j, cs) in classes.iter_mut().enumerate() {
            let mut s = 0.0;
            for r in cs.clusters.clone() {
                let terms = rows[r].iter().zip(m2_of(r)).zip(class_means.row(j));
                for (wk, ((&m, v2), &c)) in within.iter_mut().zip(terms) {
                    let dev = m - c;
                    let v = v2 + counts[r] * dev * dev;
                    *wk += v;
                    s += v;
                }
            }
            cs.radius = if cs.n > 1.0 { (s / cs.n).sqrt() } else { 0.0 };
        }
        let mut radii: Vec<f64> = classes
            .iter()
            .map(|c| c.radius)
            .filter(|&r| r > 0.0)
            .collect();
        radii.sort_by(f64::total_cmp);
        let pooled = radii.get(radii.len() / 2).copied().unwrap_or(1.0);
        for cs in &mut classes {
            if cs.radius <= 0.0 {
                cs.radius = pooled;
            }
        }
        let n_total: f64 = counts.iter().sum();
        let k_classes = classes.len() as f64;
        let mahalanobis = matches!(
            params.score,
            Score::Mahalanobis | Score::RelativeMahalanobis
        );
        let mut m2sum = vec![0.0; d];
        for r in 0..c {
            m2sum.iter_mut().zip(m2_of(r)).for_each(|(a, v)| *a += v);
        }
        // Rows sqrt(n_c) (μ_c − centre of c): the between-cluster part of a scatter.
        let deviations = |centres: &Array2<f64>, at: &dyn Fn(usize) -> usize| {
            let mut u = means.clone();
            for (r, mut row) in u.rows_mut().into_iter().enumerate() {
                let w = counts[r].sqrt();
                row.iter_mut()
                    .zip(centres.row(at(r)))
                    .for_each(|(v, m)| *v = w * (*v - m));
            }
            u
        };
        let owner: Vec<usize> = classes
            .iter()
            .enumerate()
            .flat_map(|(j, c)| c.clusters.clone().map(move |_| j))
            .collect();
        let full = params.covariance == Covariance::Full;
        let white = mahalanobis.then(|| {
            let dof = n_total - k_classes;
            // No within-class spread yet (one vector per class): Euclidean distances.
            let w = if !(dof >= 1.0 && within.iter().any(|&v| v > 0.0)) {
                Whitening::Diagonal(vec![1.0; d])
            } else if full {
                let u = deviations(&class_means, &|r| owner[r]);
                Whitening::fit(&m2sum, &u, dof, params.shrinkage, true)
            } else {
                // The rows of `deviations` squared and summed as they are made, not stored.
                let mut between = vec![0.0; d];
                for (r, &row) in rows.iter().enumerate() {
                    let w = counts[r].sqrt();
                    for ((b, &m), &c) in between.iter_mut().zip(row).zip(class_means.row(owner[r]))
                    {
                        let v = w * (m - c);
                        *b += v * v;
                    }
                }
                Whitening::diagonal(&m2sum, &between, dof, params.shrinkage)
            };
            let zm = match (&w, copy) {
                (_, true) => w.apply(&means),
                // As `apply` scales a copy, from the clusters themselves.
                (Whitening::Diagonal(s), false) => {
                    Array2::from_shape_fn((c, d), |(r, k)| rows[r][k] * s[k])
                }
                _ => unreachable!("only a full covariance whitens beyond the diagonal"),
            };
            let zc = w.apply(&class_means);
            (w, zm, zc)
        });
        let per_class = match (&white, params.covariance) {
            (Some((Whitening::Diagonal(w), zm, zc)), Covariance::PerClass) => {
                let mut m2z = Array2::zeros((c, d));
                for (r, mut row) in m2z.rows_mut().into_iter().enumerate() {
                    for ((z, v), s) in row.iter_mut().zip(m2_of(r)).zip(w) {
                        *z = v * (s * s);
                    }
                }
                let mut scatter = Array2::zeros((classes.len(), d));
                for (r, &j) in owner.iter().enumerate() {
                    let mut row = scatter.row_mut(j);
                    for k in 0..d {
                        let dev = zm[[r, k]] - zc[[j, k]];
                        row[k] += m2z[[r, k]] + counts[r] * dev * dev;
                    }
                }
                Some((m2z, scatter))
            }
            _ => None,
        };
        let background = (params.score == Score::RelativeMahalanobis).then(|| {
            let mut g = ndarray::Array1::<f64>::zeros(d);
            for (r, &n) in counts.iter().enumerate() {
                g.scaled_add(n / n_total, &means.row(r));
            }
            let g = g.insert_axis(ndarray::Axis(0));
            let u = deviations(&g, &|_| 0);
            let w = if n_total > 1.0
                && (m2sum.iter().any(|&v| v > 0.0) || u.iter().any(|&v| v != 0.0))
            {
                Whitening::fit(&m2sum, &u, n_total - 1.0, params.shrinkage, full)
            } else {
                Whitening::Diagonal(vec![1.0; d])
            };
            let zm = w.apply(&means);
            let zg = w.apply(&g).row(0).to_vec();
            (w, zm, zg)
        });
        Some(Self {
            params: params.clone(),
            dim: d,
            classes,
            counts,
            origins,
            means,
            white,
            background,
            per_class,
        })
    }

    /// The parameters it was fitted with.
    pub fn params(&self) -> &NoveltyParams {
        &self.params
    }

    /// Number of classes in the model.
    pub fn n_classes(&self) -> usize {
        self.classes.len()
    }

    /// Number of clusters of class `j`.
    pub fn n_clusters(&self, j: usize) -> usize {
        self.classes[j].clusters.len()
    }

    /// Prepare a vector (in the memory's feature space) for scoring.
    pub fn point(&self, x: &[f64]) -> Point {
        let mut raw = x.to_vec();
        if self.params.normalize {
            unit(&mut raw);
        }
        let row = ndarray::Array2::from_shape_vec((1, self.dim), raw.clone()).expect("dim");
        Point {
            white: self
                .white
                .as_ref()
                .map(|(w, _, _)| w.apply(&row).row(0).to_vec()),
            background: self
                .background
                .as_ref()
                .map(|(w, _, _)| w.apply(&row).row(0).to_vec()),
            raw,
        }
    }

    /// The count-weighted mean of clusters `cs` (positions) of class `j`, as a point.
    pub(crate) fn group_point(&self, j: usize, cs: &[usize]) -> Point {
        let start = self.classes[j].clusters.start;
        let total: f64 = cs.iter().map(|&c| self.counts[start + c]).sum();
        let mix = |m: &Array2<f64>| -> Vec<f64> {
            let mut v = vec![0.0; m.ncols()];
            for &c in cs {
                let w = self.counts[start + c] / total;
                v.iter_mut()
                    .zip(m.row(start + c))
                    .for_each(|(a, b)| *a += w * b);
            }
            v
        };
        Point {
            // No copy of the raw means: no score reads a raw point then.
            raw: match self.means.nrows() {
                0 => Vec::new(),
                _ => mix(&self.means),
            },
            white: self.white.as_ref().map(|(_, zm, _)| mix(zm)),
            background: self.background.as_ref().map(|(_, zm, _)| mix(zm)),
        }
    }

    /// Mahalanobis score of `z` (whitened) to class `j` with `ex` applied; None if `j` is gone.
    fn class_md(&self, z: &[f64], j: usize, ex: Exclude) -> Option<f64> {
        if self.per_class.is_some() {
            return self.class_gaussian(z, j, ex);
        }
        let (w, zm, zc) = self.white.as_ref()?;
        let d = self.dim as f64;
        match ex {
            Exclude::Class(e) if e == j => None,
            Exclude::Clusters(e, cs) if e == j => {
                let start = self.classes[j].clusters.start;
                let n = self.classes[j].n;
                let out: f64 = cs.iter().map(|&c| self.counts[start + c]).sum();
                if n - out <= 0.0 {
                    return None;
                }
                let mut moved: Vec<f64> = zc.row(j).iter().map(|m| n * m).collect();
                for &c in cs {
                    let nc = self.counts[start + c];
                    moved
                        .iter_mut()
                        .zip(zm.row(start + c))
                        .for_each(|(a, x)| *a -= nc * x);
                }
                Some(w.dist2(z, moved.into_iter().map(|a| a / (n - out))) / d)
            }
            _ => Some(w.dist2(z, zc.row(j).iter().copied()) / d),
        }
    }

    /// `covariance = "per-class"`: `(1/d) Σ_k [(z_k − m_k)² / u_k + ln u_k]` for class `j`'s
    /// mean `m` and variances `u_k = (S_k + λ) / (N − 1 + λ)` (whitened space, where the shared
    /// variance is 1; `λ = class_prior`), with `ex`'s clusters taken out of `m`, `S` and `N`.
    fn class_gaussian(&self, z: &[f64], j: usize, ex: Exclude) -> Option<f64> {
        let (_, zm, zc) = self.white.as_ref()?;
        let (m2z, scatter) = self.per_class.as_ref()?;
        let (d, lambda) = (self.dim, self.params.class_prior);
        let n = self.classes[j].n;
        let mut mean: Vec<f64> = zc.row(j).to_vec();
        let mut s: Vec<f64> = scatter.row(j).to_vec();
        let mut left = n;
        match ex {
            Exclude::Class(e) if e == j => return None,
            Exclude::Clusters(e, cs) if e == j => {
                let start = self.classes[j].clusters.start;
                let out: f64 = cs.iter().map(|&c| self.counts[start + c]).sum();
                left = n - out;
                if left <= 0.0 {
                    return None;
                }
                for k in 0..d {
                    let out = cs.iter().map(|&c| {
                        (
                            self.counts[start + c],
                            zm[[start + c, k]],
                            m2z[[start + c, k]],
                        )
                    });
                    (mean[k], s[k]) = moments_without(n, mean[k], s[k], out);
                }
            }
            _ => {}
        }
        let dof = left - 1.0 + lambda;
        let mut total = 0.0;
        for k in 0..d {
            let u = (s[k] + lambda) / dof;
            let dev = z[k] - mean[k];
            total += dev * dev / u + u.ln();
        }
        Some(total / d as f64)
    }

    /// Is cluster row `r` (class `j`, position `c`) left out by `ex`?
    fn excluded(ex: Exclude, j: usize, c: usize) -> bool {
        match ex {
            Exclude::Nothing => false,
            Exclude::Class(e) => e == j,
            Exclude::Clusters(e, cs) => e == j && cs.contains(&c),
        }
    }

    /// The novelty of `p` with `ex` left out of the memory; `None` when nothing is left.
    pub fn score(&self, p: &Point, ex: Exclude) -> Option<f64> {
        let d = self.dim as f64;
        let classes = 0..self.classes.len();
        match self.params.score {
            Score::Mahalanobis => {
                let z = p.white.as_ref()?;
                classes
                    .filter_map(|j| self.class_md(z, j, ex))
                    .reduce(f64::min)
            }
            Score::RelativeMahalanobis => {
                let z = p.white.as_ref()?;
                let (w, _, zg) = self.background.as_ref()?;
                let b = w.dist2(p.background.as_ref()?, zg.iter().copied()) / d;
                classes
                    .filter_map(|j| self.class_md(z, j, ex))
                    .reduce(f64::min)
                    .map(|m| m - b)
            }
            Score::NormalizedDistance => classes
                .filter_map(|j| {
                    let cs = &self.classes[j];
                    cs.clusters
                        .clone()
                        .enumerate()
                        .filter(|&(c, _)| !Self::excluded(ex, j, c))
                        .map(|(_, r)| {
                            sq_dist(p.raw.iter().copied(), self.means.row(r).iter().copied())
                        })
                        .reduce(f64::min)
                        .map(|s| s.sqrt() / cs.radius)
                })
                .reduce(f64::min),
            Score::KNearest => {
                let mut ds: Vec<f64> = Vec::new();
                for (j, cs) in self.classes.iter().enumerate() {
                    for (c, r) in cs.clusters.clone().enumerate() {
                        if !Self::excluded(ex, j, c) {
                            ds.push(
                                sq_dist(p.raw.iter().copied(), self.means.row(r).iter().copied())
                                    .sqrt(),
                            );
                        }
                    }
                }
                if ds.is_empty() {
                    return None;
                }
                ds.sort_by(f64::total_cmp);
                let k = self.params.k.min(ds.len());
                Some(ds[..k].iter().sum::<f64>() / k as f64)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::fixtures::*;
    use crate::*;
    use curio_core::quantile;
    use curio_core::{
        Candidate, Checked, ClassClusters, Cluster, ClusterMemory, LearnerView, QueryStrategy,
    };

    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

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
}
