//! Novelty scores from cluster statistics (docs/strategies.md gives every formula).

use curio_core::{check_positive, check_range, ClusterMemory, ParamError};
use linfa_linalg::cholesky::CholeskyInplace;
use linfa_linalg::triangular::{SolveTriangularInplace, UPLO};
use ndarray::Array2;
use serde::{Deserialize, Serialize};

/// Which novelty score: higher means less like anything learned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Score {
    /// Squared Mahalanobis distance to the nearest class mean under one covariance shared by all
    /// classes (Lee et al. 2018), divided by the dimension.
    Mahalanobis,
    /// The nearest class's Mahalanobis score minus that of one background Gaussian fitted to
    /// everything learned (Ren et al. 2021).
    RelativeMahalanobis,
    /// Distance to the nearest cluster, divided by the spread (RMS radius) of that cluster's class;
    /// minimised over classes.
    NormalizedDistance,
    /// Mean Euclidean distance to the `k` nearest cluster means.
    KNearest,
}

/// Which shared covariance the Mahalanobis scores use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Covariance {
    /// Per-dimension variances only.
    Diagonal,
    /// The full matrix (within-cluster diagonal plus between-cluster scatter), shrunk towards a
    /// multiple of the identity; costs a d x d Cholesky factorisation per query.
    Full,
}

/// Parameters of a [`NoveltyModel`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoveltyParams {
    /// The score.
    pub score: Score,
    /// Covariance of the Mahalanobis scores.
    pub covariance: Covariance,
    /// Shrinkage `a` of the covariance towards `mean variance x I`: `(1 - a) S + a s I`.
    pub shrinkage: f64,
    /// Scale every vector to unit length first (Mueller and Hein 2025, "Mahalanobis++").
    pub normalize: bool,
    /// Neighbours of the `k-nearest` score.
    pub k: usize,
}

impl Default for NoveltyParams {
    fn default() -> Self {
        Self {
            score: Score::Mahalanobis,
            covariance: Covariance::Diagonal,
            shrinkage: 0.1,
            normalize: true,
            k: 3,
        }
    }
}

impl NoveltyParams {
    /// The parameters if every field is in range (errors name the field as written).
    pub fn validated(&self) -> Result<NoveltyParams, ParamError> {
        check_range("novelty", "shrinkage", self.shrinkage, 0.0, 1.0)?;
        check_positive("novelty", "k", self.k as f64)?;
        if self.covariance == Covariance::Full && self.shrinkage <= 0.0 {
            return Err(ParamError::new(
                "novelty",
                "shrinkage",
                self.shrinkage,
                "a number in (0, 1] with covariance = \"full\" (the estimate is singular otherwise)",
            ));
        }
        Ok(self.clone())
    }
}

/// What to leave out of the memory when scoring (for self-calibration).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exclude {
    /// Nothing.
    Nothing,
    /// Cluster `.1` of class `.0`: its class mean moves to the mean of its other clusters.
    Cluster(usize, usize),
    /// The whole class: scores it as if it had never been learned.
    Class(usize),
}

/// Maps a vector into the space where the Mahalanobis distance is Euclidean.
#[derive(Debug, Clone)]
enum Whitening {
    Diagonal(Vec<f64>),
    /// Lower Cholesky factor `L` of the covariance: `z = L^-1 x`.
    Full(Array2<f64>),
}

impl Whitening {
    /// From a symmetric scatter matrix given as its diagonal plus optional full part, divided by
    /// `dof`, and shrunk.
    fn fit(diag: &[f64], full: Option<Array2<f64>>, dof: f64, shrinkage: f64) -> Self {
        let d = diag.len();
        let dof = dof.max(1.0);
        let mean_var = (diag.iter().sum::<f64>() / dof / d as f64).max(1e-12);
        let target = shrinkage * mean_var;
        match full {
            None => Whitening::Diagonal(
                diag.iter()
                    .map(|s| 1.0 / ((1.0 - shrinkage) * s / dof + target).max(1e-12).sqrt())
                    .collect(),
            ),
            Some(mut m) => {
                m.mapv_inplace(|v| (1.0 - shrinkage) * v / dof);
                for i in 0..d {
                    m[[i, i]] += target;
                }
                match m.cholesky_inplace() {
                    Ok(l) => Whitening::Full(l.to_owned()),
                    // Not positive definite in floating point: fall back to the diagonal.
                    Err(_) => Whitening::fit(diag, None, dof, shrinkage),
                }
            }
        }
    }

    /// Whitened copies of the rows of `x` (n x d).
    fn apply(&self, x: &Array2<f64>) -> Array2<f64> {
        match self {
            Whitening::Diagonal(w) => {
                let mut z = x.clone();
                for mut row in z.rows_mut() {
                    row.iter_mut().zip(w).for_each(|(v, s)| *v *= s);
                }
                z
            }
            Whitening::Full(l) => {
                let mut b = x.t().to_owned();
                l.solve_triangular_inplace(&mut b, UPLO::Lower)
                    .expect("a Cholesky factor is square and non-singular");
                b.t().to_owned()
            }
        }
    }
}

/// A class's statistics in the model's space.
#[derive(Debug, Clone)]
struct ClassStat {
    /// Vectors represented.
    n: f64,
    /// Row indices of its clusters in `NoveltyModel::means`.
    clusters: std::ops::Range<usize>,
    /// RMS distance of its vectors to its mean (the median over classes for a one-vector class).
    radius: f64,
}

/// A novelty scorer fitted to one cluster memory.
#[derive(Debug, Clone)]
pub struct NoveltyModel {
    params: NoveltyParams,
    dim: usize,
    classes: Vec<ClassStat>,
    counts: Vec<f64>,
    /// Cluster means (one row per cluster, class order), in the model's space.
    means: Array2<f64>,
    /// Class means.
    class_means: Array2<f64>,
    /// Whitened cluster and class means, and the whitening (Mahalanobis scores).
    white: Option<(Whitening, Array2<f64>, Array2<f64>)>,
    /// Background Gaussian: whitening, whitened cluster means and the whitened global mean.
    background: Option<(Whitening, Array2<f64>, Vec<f64>)>,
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
        let d = memory.dim;
        let c = memory.n_clusters();
        if memory.n_classes() == 0 || c == 0 || d == 0 {
            return None;
        }
        let mut means = Array2::zeros((c, d));
        let mut m2 = Array2::zeros((c, d));
        let mut counts = Vec::with_capacity(c);
        for (row, (_, cl)) in memory.iter_clusters().enumerate() {
            let mut mu = cl.mean.clone();
            // Unit-length vectors: a cluster's mean is put on the sphere and its spread scaled
            // by the same factor (first order).
            let scale = if params.normalize { unit(&mut mu) } else { 1.0 };
            let s2 = if scale > 0.0 { scale * scale } else { 1.0 };
            for k in 0..d {
                means[[row, k]] = mu[k];
                m2[[row, k]] = cl.m2[k] / s2;
            }
            counts.push(cl.count as f64);
        }
        let mut classes = Vec::new();
        let mut class_means = Array2::zeros((memory.n_classes(), d));
        let mut start = 0;
        for (j, class) in memory.classes.iter().enumerate() {
            let end = start + class.clusters.len();
            let n: f64 = counts[start..end].iter().sum();
            for r in start..end {
                for k in 0..d {
                    class_means[[j, k]] += counts[r] * means[[r, k]] / n.max(1.0);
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
                for k in 0..d {
                    let dev = means[[r, k]] - class_means[[j, k]];
                    let v = m2[[r, k]] + counts[r] * dev * dev;
                    within[k] += v;
                    s += v;
                }
            }
            cs.radius = if cs.n > 1.0 { (s / cs.n).sqrt() } else { 0.0 };
        }
        let mut radii: Vec<f64> = classes.iter().map(|c| c.radius).filter(|&r| r > 0.0).collect();
        radii.sort_by(f64::total_cmp);
        let pooled = radii.get(radii.len() / 2).copied().unwrap_or(1.0);
        for cs in &mut classes {
            if cs.radius <= 0.0 {
                cs.radius = pooled;
            }
        }
        let n_total: f64 = counts.iter().sum();
        let k_classes = classes.len() as f64;
        let mahalanobis = matches!(params.score, Score::Mahalanobis | Score::RelativeMahalanobis);
        // Full scatter of the cluster means around `centers[at(r)]`, plus the diagonal M2.
        let full_scatter = |centers: &Array2<f64>, at: &dyn Fn(usize) -> usize| {
            let mut s = Array2::<f64>::zeros((d, d));
            for k in 0..d {
                s[[k, k]] += m2.column(k).sum();
            }
            for (r, &n) in counts.iter().enumerate() {
                let dev = &means.row(r) - &centers.row(at(r));
                let dv = dev.view().insert_axis(ndarray::Axis(1));
                s.scaled_add(n, &dv.dot(&dv.t()));
            }
            s
        };
        let owner: Vec<usize> = classes
            .iter()
            .enumerate()
            .flat_map(|(j, c)| c.clusters.clone().map(move |_| j))
            .collect();
        let white = mahalanobis.then(|| {
            let full = (params.covariance == Covariance::Full)
                .then(|| full_scatter(&class_means, &|r| owner[r]));
            let dof = n_total - k_classes;
            // No within-class spread yet (one vector per class): Euclidean distances.
            let w = if dof >= 1.0 && within.iter().any(|&v| v > 0.0) {
                Whitening::fit(&within, full, dof, params.shrinkage)
            } else {
                Whitening::Diagonal(vec![1.0; d])
            };
            let (zm, zc) = (w.apply(&means), w.apply(&class_means));
            (w, zm, zc)
        });
        let background = (params.score == Score::RelativeMahalanobis).then(|| {
            let mut g = vec![0.0; d];
            for (r, &n) in counts.iter().enumerate() {
                for k in 0..d {
                    g[k] += n * means[[r, k]] / n_total;
                }
            }
            let garr = ndarray::Array1::from(g.clone());
            let mut total = vec![0.0; d];
            for (r, &n) in counts.iter().enumerate() {
                for k in 0..d {
                    let dev = means[[r, k]] - g[k];
                    total[k] += m2[[r, k]] + n * dev * dev;
                }
            }
            let g2 = garr.clone().insert_axis(ndarray::Axis(0));
            let full = (params.covariance == Covariance::Full).then(|| full_scatter(&g2, &|_| 0));
            let w = if n_total > 1.0 && total.iter().any(|&v| v > 0.0) {
                Whitening::fit(&total, full, n_total - 1.0, params.shrinkage)
            } else {
                Whitening::Diagonal(vec![1.0; d])
            };
            let zm = w.apply(&means);
            let zg = w.apply(&garr.insert_axis(ndarray::Axis(0))).row(0).to_vec();
            (w, zm, zg)
        });
        Some(Self {
            params: params.clone(),
            dim: d,
            classes,
            counts,
            means,
            class_means,
            white,
            background,
        })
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
            white: self.white.as_ref().map(|(w, _, _)| w.apply(&row).row(0).to_vec()),
            background: self.background.as_ref().map(|(w, _, _)| w.apply(&row).row(0).to_vec()),
            raw,
        }
    }

    /// Cluster `c` of class `j`'s mean as a point.
    fn cluster_point(&self, j: usize, c: usize) -> Point {
        let r = self.classes[j].clusters.start + c;
        Point {
            raw: self.means.row(r).to_vec(),
            white: self.white.as_ref().map(|(_, zm, _)| zm.row(r).to_vec()),
            background: self.background.as_ref().map(|(_, zm, _)| zm.row(r).to_vec()),
        }
    }

    /// Mahalanobis score of `z` (whitened) to class `j` with `ex` applied; None if `j` is gone.
    fn class_md(&self, z: &[f64], j: usize, ex: Exclude) -> Option<f64> {
        let (_, zm, zc) = self.white.as_ref()?;
        let d = self.dim as f64;
        match ex {
            Exclude::Class(e) if e == j => None,
            Exclude::Cluster(e, c) if e == j => {
                let r = self.classes[j].clusters.start + c;
                let (n, nc) = (self.classes[j].n, self.counts[r]);
                if n - nc <= 0.0 {
                    return None;
                }
                let (zj, zr) = (zc.row(j), zm.row(r));
                let moved = zj.iter().zip(zr).map(|(m, x)| (n * m - nc * x) / (n - nc));
                Some(sq_dist(z.iter().copied(), moved) / d)
            }
            _ => Some(sq_dist(z.iter().copied(), zc.row(j).iter().copied()) / d),
        }
    }

    /// Is cluster row `r` (class `j`, position `c`) left out by `ex`?
    fn excluded(ex: Exclude, j: usize, c: usize) -> bool {
        match ex {
            Exclude::Nothing => false,
            Exclude::Class(e) => e == j,
            Exclude::Cluster(e, k) => e == j && k == c,
        }
    }

    /// The novelty of `p` with `ex` left out of the memory; `None` when nothing is left.
    pub fn score(&self, p: &Point, ex: Exclude) -> Option<f64> {
        let d = self.dim as f64;
        let classes = 0..self.classes.len();
        match self.params.score {
            Score::Mahalanobis => {
                let z = p.white.as_ref()?;
                classes.filter_map(|j| self.class_md(z, j, ex)).reduce(f64::min)
            }
            Score::RelativeMahalanobis => {
                let z = p.white.as_ref()?;
                let (_, _, zg) = self.background.as_ref()?;
                let b = sq_dist(p.background.as_ref()?.iter().copied(), zg.iter().copied()) / d;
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
                        .map(|(_, r)| sq_dist(p.raw.iter().copied(), self.means.row(r).iter().copied()))
                        .reduce(f64::min)
                        .map(|s| s.sqrt() / cs.radius)
                })
                .reduce(f64::min),
            Score::KNearest => {
                let mut ds: Vec<f64> = Vec::new();
                for (j, cs) in self.classes.iter().enumerate() {
                    for (c, r) in cs.clusters.clone().enumerate() {
                        if !Self::excluded(ex, j, c) {
                            ds.push(sq_dist(p.raw.iter().copied(), self.means.row(r).iter().copied()).sqrt());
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

    /// Scores of the learner's own clusters that it can judge: each cluster of a class with at
    /// least two clusters, scored with that cluster left out (`known`), and each cluster of every
    /// class scored with its whole class left out (`unseen`, needs two classes). At most
    /// `max_per_class` clusters of each class are used (evenly spaced), to bound the cost.
    pub fn references(&self, max_per_class: usize) -> References {
        let mut known = Vec::new();
        let mut unseen = Vec::new();
        for j in 0..self.classes.len() {
            let n = self.n_clusters(j);
            let step = n.div_ceil(max_per_class.max(1)).max(1);
            for c in (0..n).step_by(step) {
                let p = self.cluster_point(j, c);
                if n >= 2 {
                    known.extend(self.score(&p, Exclude::Cluster(j, c)));
                }
                if self.classes.len() >= 2 {
                    unseen.extend(self.score(&p, Exclude::Class(j)));
                }
            }
        }
        References { known, unseen }
    }

    /// The class means as rows (in the model's space), for inspection.
    pub fn class_means(&self) -> &Array2<f64> {
        &self.class_means
    }
}

/// Novelty scores of the learner's own clusters, for calibrating a gate without pool labels.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct References {
    /// Clusters scored with only themselves left out: what a new mode of a known class scores.
    pub known: Vec<f64>,
    /// Clusters scored with their whole class left out: what an unseen class scores.
    pub unseen: Vec<f64>,
}
