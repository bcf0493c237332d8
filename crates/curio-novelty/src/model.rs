//! Novelty scores from cluster statistics (docs/strategies.md gives every formula).

use curio_core::{check_positive, check_range, Cluster, ClusterMemory, ParamError};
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
    /// Per-dimension variances of each class's own spread, each pulled towards the shared
    /// diagonal by `class_prior` pseudo-vectors (a Gaussian per class, scored with its log
    /// determinant).
    PerClass,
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
    /// How a candidate's images make one score.
    pub aggregate: Aggregate,
    /// With `covariance = "per-class"`: how many vectors' worth of the shared variance each
    /// class's own variance starts from.
    pub class_prior: f64,
}

/// How the images of an instance make its novelty score.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Aggregate {
    /// The score of the mean of its images' vectors.
    MeanVector,
    /// The smallest score of its images: an instance is only as novel as its most familiar view.
    /// Past instances (gate references) take the smallest score of their clusters.
    Min,
}

impl Default for NoveltyParams {
    fn default() -> Self {
        Self {
            score: Score::Mahalanobis,
            covariance: Covariance::Diagonal,
            shrinkage: 0.1,
            normalize: false,
            k: 3,
            aggregate: Aggregate::MeanVector,
            class_prior: 10.0,
        }
    }
}

impl NoveltyParams {
    /// The parameters if every field is in range (errors name the field as written).
    pub fn validated(&self) -> Result<NoveltyParams, ParamError> {
        check_range("novelty", "shrinkage", self.shrinkage, 0.0, 1.0)?;
        check_positive("novelty", "k", self.k as f64)?;
        check_positive("novelty", "class_prior", self.class_prior)?;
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
pub enum Exclude<'a> {
    /// Nothing.
    Nothing,
    /// These clusters (positions) of class `.0`: its class mean moves to the mean of the rest.
    Clusters(usize, &'a [usize]),
    /// The whole class: scores it as if it had never been learned.
    Class(usize),
}

/// Which units of the memory the gate's references are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Reference {
    /// Past instances: the clusters each increment's instance created (`Cluster::origin`),
    /// scored by their count-weighted mean, like a candidate. Clusters without an origin are
    /// used one by one.
    Instances,
    /// Single clusters.
    Clusters,
}

/// `Σ_r f(x[r, k])` for every column k, the rows added in order (as a column's own sum adds
/// them), but reading the matrix row by row.
fn column_sums(x: &Array2<f64>, f: impl Fn(f64) -> f64) -> Vec<f64> {
    let mut s = vec![0.0; x.ncols()];
    for row in x.rows() {
        s.iter_mut().zip(row).for_each(|(a, &v)| *a += f(v));
    }
    s
}

/// Maps vectors so that the (shrunk) Mahalanobis distance becomes a sum of squares.
#[derive(Debug, Clone)]
enum Whitening {
    /// `z = x / σ` per dimension.
    Diagonal(Vec<f64>),
    /// Lower Cholesky factor `L` of the covariance: `z = L^-1 x`.
    Full(Array2<f64>),
    /// Diagonal plus low rank `Σ = D + c U Uᵀ` (fewer clusters than dimensions), by Woodbury:
    /// `xᵀ Σ⁻¹ y = a(x)·a(y) − w(x)·w(y)` with `a = D^-1/2 x` and `w = G x`,
    /// `G = L⁻¹ √c U D⁻¹`, `L Lᵀ = I + c Uᵀ D⁻¹ U`. `z = [a, w]`; the `w` part counts negatively.
    LowRank { inv_sd: Vec<f64>, g: Array2<f64> },
}

impl Whitening {
    /// The shrunk covariance `(1 - a) S / dof + a (tr S / (dof d)) I` of the scatter
    /// `S = diag(m2) + Uᵀ U`, where the rows of `u` are `sqrt(n_c) (μ_c − centre)`: diagonal
    /// only, or in full when `full`.
    fn fit(m2: &[f64], u: &Array2<f64>, dof: f64, shrinkage: f64, full: bool) -> Self {
        let d = m2.len();
        let between = column_sums(u, |v| v * v);
        if !full {
            return Self::diagonal(m2, &between, dof, shrinkage);
        }
        let dof = dof.max(1.0);
        let trace: f64 = m2.iter().zip(&between).map(|(a, b)| a + b).sum();
        let target = shrinkage * (trace / dof / d as f64).max(1e-12);
        let c = (1.0 - shrinkage) / dof;
        let dvec: Vec<f64> = m2.iter().map(|m| (c * m + target).max(1e-12)).collect();
        let diagonal = || Whitening::fit(m2, u, dof, shrinkage, false);
        if u.nrows() < d {
            let mut ud = u.clone();
            for mut row in ud.rows_mut() {
                row.iter_mut().zip(&dvec).for_each(|(v, s)| *v /= s);
            }
            let mut m = ud.dot(&u.t()) * c;
            for i in 0..m.nrows() {
                m[[i, i]] += 1.0;
            }
            let Ok(l) = m.cholesky_inplace().map(|l| l.to_owned()) else {
                return diagonal();
            };
            let mut g = ud * c.sqrt();
            if l.solve_triangular_inplace(&mut g, UPLO::Lower).is_err() {
                return diagonal();
            }
            Whitening::LowRank {
                inv_sd: dvec.iter().map(|v| 1.0 / v.sqrt()).collect(),
                g,
            }
        } else {
            let mut s = u.t().dot(u) * c;
            for k in 0..d {
                s[[k, k]] += dvec[k];
            }
            match s.cholesky_inplace() {
                Ok(l) => Whitening::Full(l.to_owned()),
                // Not positive definite in floating point: fall back to the diagonal.
                Err(_) => diagonal(),
            }
        }
    }

    /// The diagonal whitening of the scatter `diag(m2) + diag(between)` (`between`: the column
    /// sums of squares of the between-cluster rows `u` of [`Whitening::fit`]).
    fn diagonal(m2: &[f64], between: &[f64], dof: f64, shrinkage: f64) -> Self {
        let d = m2.len();
        let dof = dof.max(1.0);
        let trace: f64 = m2.iter().zip(between).map(|(a, b)| a + b).sum();
        let target = shrinkage * (trace / dof / d as f64).max(1e-12);
        let c = (1.0 - shrinkage) / dof;
        Whitening::Diagonal(
            (0..d)
                .map(|k| 1.0 / (c * (m2[k] + between[k]) + target).max(1e-12).sqrt())
                .collect(),
        )
    }

    /// Whitened copies of the rows of `x` (n x d).
    fn apply(&self, x: &Array2<f64>) -> Array2<f64> {
        let scale = |w: &[f64]| {
            let mut z = x.clone();
            for mut row in z.rows_mut() {
                row.iter_mut().zip(w).for_each(|(v, s)| *v *= s);
            }
            z
        };
        match self {
            Whitening::Diagonal(w) => scale(w),
            Whitening::Full(l) => {
                let mut b = x.t().to_owned();
                l.solve_triangular_inplace(&mut b, UPLO::Lower)
                    .expect("a Cholesky factor is square and non-singular");
                b.t().to_owned()
            }
            Whitening::LowRank { inv_sd, g } => {
                let a = scale(inv_sd);
                let w = x.dot(&g.t());
                ndarray::concatenate(ndarray::Axis(1), &[a.view(), w.view()]).expect("same rows")
            }
        }
    }

    /// The squared Mahalanobis distance between two whitened vectors.
    fn dist2<'a>(
        &self,
        a: impl IntoIterator<Item = &'a f64>,
        b: impl IntoIterator<Item = f64>,
    ) -> f64 {
        let split = match self {
            Whitening::LowRank { inv_sd, .. } => inv_sd.len(),
            _ => usize::MAX,
        };
        let mut s = 0.0;
        for (i, (x, y)) in a.into_iter().zip(b).enumerate() {
            let d2 = (x - y) * (x - y);
            s += if i < split { d2 } else { -d2 };
        }
        s.max(0.0)
    }
}

/// The mean and scatter of a group of `n` values (mean `mean`, sum of squared deviations
/// `scatter`) once the clusters `out` (count, mean, sum of squared deviations) are taken out.
fn moments_without(
    n: f64,
    mean: f64,
    scatter: f64,
    out: impl Iterator<Item = (f64, f64, f64)>,
) -> (f64, f64) {
    // Sums of the values and of their squares, less the clusters', about the new mean.
    let (mut left, mut sum, mut sq) = (n, n * mean, scatter + n * mean * mean);
    for (nc, m, m2) in out {
        left -= nc;
        sum -= nc * m;
        sq -= m2 + nc * m * m;
    }
    let m = sum / left;
    (m, (sq - left * m * m).max(0.0))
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
    /// Each cluster's `origin` (the increment that created it).
    origins: Vec<Option<u64>>,
    /// Cluster means (one row per cluster, class order), in the model's space; no rows when no
    /// score reads them after the fit (the diagonal Mahalanobis scores).
    means: Array2<f64>,
    /// Whitened cluster and class means, and the whitening (Mahalanobis scores).
    white: Option<(Whitening, Array2<f64>, Array2<f64>)>,
    /// Background Gaussian: whitening, whitened cluster means and the whitened global mean.
    background: Option<(Whitening, Array2<f64>, Vec<f64>)>,
    /// `covariance = "per-class"`: in whitened space, each cluster's `M2`, and each class's
    /// scatter about its mean (clusters' `M2` plus their counts' deviations).
    per_class: Option<(Array2<f64>, Array2<f64>)>,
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
    fn group_point(&self, j: usize, cs: &[usize]) -> Point {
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

    /// The reference units of class `j`: groups of cluster positions. With
    /// [`Reference::Instances`], the clusters sharing an origin form one group (in order of
    /// origin) and untagged clusters are groups of one; with [`Reference::Clusters`], every
    /// cluster is a group.
    fn units(&self, j: usize, by: Reference) -> Vec<Vec<usize>> {
        let n = self.n_clusters(j);
        let start = self.classes[j].clusters.start;
        let mut groups: Vec<(Option<u64>, Vec<usize>)> = Vec::new();
        for c in 0..n {
            match (by, self.origins[start + c]) {
                (Reference::Instances, Some(o)) => match groups.iter_mut().find(|g| g.0 == Some(o))
                {
                    Some(g) => g.1.push(c),
                    None => groups.push((Some(o), vec![c])),
                },
                _ => groups.push((None, vec![c])),
            }
        }
        groups.into_iter().map(|g| g.1).collect()
    }

    /// Scores of the learner's own memory that calibrate a gate without pool labels. `known`:
    /// each unit (see [`Reference`]) of a class with at least two units, scored with that unit
    /// left out. `unseen`: each unit scored with its whole class left out (needs two classes).
    /// At most `max_per_class` units of each class are used (evenly spaced), to bound the cost.
    pub fn references(&self, by: Reference, max_per_class: usize) -> References {
        let mut known = Vec::new();
        let mut unseen = Vec::new();
        for j in 0..self.classes.len() {
            let units = self.units(j, by);
            let step = units.len().div_ceil(max_per_class.max(1)).max(1);
            for g in units.iter().step_by(step) {
                let unit = |ex: Exclude<'_>| match self.params.aggregate {
                    Aggregate::MeanVector => self.score(&self.group_point(j, g), ex),
                    Aggregate::Min => g
                        .iter()
                        .filter_map(|&c| self.score(&self.group_point(j, &[c]), ex))
                        .reduce(f64::min),
                };
                if units.len() >= 2 {
                    known.extend(unit(Exclude::Clusters(j, g)));
                }
                if self.classes.len() >= 2 {
                    unseen.extend(unit(Exclude::Class(j)));
                }
            }
        }
        References { known, unseen }
    }
}

/// One answer the learner received, as its memory records it: the instance learned at
/// `increment`, its novelty then, and whether the person named a class not yet known.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Answer {
    /// The increment (1-based) that learned the instance.
    pub increment: u64,
    /// Its novelty against the memory as it was before that increment, over the gate's
    /// threshold then (the `scale` of [`answers`]): above 1 means that gate would have fired.
    pub score: f64,
    /// Its class had no cluster from an earlier increment: the answer was a new class.
    pub new: bool,
}

/// The answers read back from `memory`, oldest first. An increment's instance is the clusters
/// it created (`Cluster::origin`; one whose every view joined older clusters leaves no trace);
/// it is scored, as a candidate would have been, by a model fitted to the clusters created
/// before it (untagged clusters count as older), and divided by `scale` of that model (a gate's
/// threshold then), so that answers from a small early memory and a large later one compare.
/// Those clusters hold the points later instances added to them too, so the memory "before"
/// is approximate. Increments whose model gives no scale are left out.
///
/// The cost is bounded two ways: only the latest `last` increments are read, and only as many
/// of those, newest first, as fit `budget` clusters over all their models (at least one). The
/// increments' models are fitted in parallel (rayon) and their answers kept in order, so the
/// result does not depend on the threads.
pub fn answers(
    memory: &ClusterMemory,
    params: &NoveltyParams,
    scale: &(dyn Fn(&NoveltyModel) -> Option<f64> + Sync),
    last: usize,
    budget: usize,
) -> Vec<Answer> {
    let mut origins: Vec<u64> = memory
        .iter_clusters()
        .filter_map(|(_, c)| c.origin)
        .collect();
    origins.sort_unstable();
    let untagged = memory.n_clusters() - origins.len();
    let mut times = origins.clone();
    times.dedup();
    let mut times = times.split_off(times.len().saturating_sub(last));
    // Newest first, while the models' clusters fit the budget.
    let mut spent = 0;
    let mut keep = 0;
    for &t in times.iter().rev() {
        spent += untagged + origins.partition_point(|&o| o < t);
        if keep > 0 && spent > budget {
            break;
        }
        keep += 1;
    }
    let times = times.split_off(times.len() - keep);
    use rayon::prelude::*;
    times
        .par_iter()
        .map(|&t| answers_of(memory, params, scale, t))
        .collect::<Vec<_>>()
        .concat()
}

/// The answers of increment `t` (see [`answers`]).
fn answers_of(
    memory: &ClusterMemory,
    params: &NoveltyParams,
    scale: &(dyn Fn(&NoveltyModel) -> Option<f64> + Sync),
    t: u64,
) -> Vec<Answer> {
    let mut out = Vec::new();
    // The clusters made before t (untagged ones count as older).
    let before = |c: &Cluster| c.origin.is_none_or(|o| o < t);
    let Some(model) = NoveltyModel::fit_where(memory, params, &before) else {
        return out;
    };
    let Some(unit_scale) = scale(&model).filter(|s| *s > 0.0 && s.is_finite()) else {
        return out;
    };
    for class in &memory.classes {
        let unit: Vec<&Cluster> = class
            .clusters
            .iter()
            .filter(|c| c.origin == Some(t))
            .collect();
        if unit.is_empty() {
            continue;
        }
        let new = class
            .clusters
            .iter()
            .all(|c| c.origin.is_some_and(|o| o >= t));
        let score_of = |cs: &[&Cluster]| {
            let n: f64 = cs.iter().map(|c| c.count as f64).sum();
            let mean: Vec<f64> = (0..memory.dim)
                .map(|k| cs.iter().map(|c| c.count as f64 * c.mean[k]).sum::<f64>() / n)
                .collect();
            model.score(&model.point(&mean), Exclude::Nothing)
        };
        let score = match params.aggregate {
            Aggregate::MeanVector => score_of(&unit),
            Aggregate::Min => unit.iter().filter_map(|c| score_of(&[c])).reduce(f64::min),
        };
        if let Some(score) = score {
            out.push(Answer {
                increment: t,
                score: score / unit_scale,
                new,
            });
        }
    }
    out
}

/// Novelty scores of the learner's own clusters, for calibrating a gate without pool labels.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct References {
    /// Clusters scored with only themselves left out: what a new mode of a known class scores.
    pub known: Vec<f64>,
    /// Clusters scored with their whole class left out: what an unseen class scores.
    pub unseen: Vec<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Count, mean and sum of squared deviations of `v`.
    fn moments(v: &[f64]) -> (f64, f64, f64) {
        let n = v.len() as f64;
        let m = v.iter().sum::<f64>() / n;
        (n, m, v.iter().map(|x| (x - m) * (x - m)).sum())
    }

    #[test]
    fn taking_clusters_out_leaves_the_moments_of_the_rest() {
        let groups: [&[f64]; 4] = [
            &[1.0, 2.5, 3.0],
            &[7.0, 8.0],
            &[-2.0, 0.5, 1.0, 4.0],
            &[5.5],
        ];
        let all: Vec<f64> = groups.iter().flat_map(|g| g.iter().copied()).collect();
        let (n, mean, scatter) = moments(&all);
        for out in [vec![1], vec![0, 3], vec![2]] {
            let rest: Vec<f64> = (0..4)
                .filter(|g| !out.contains(g))
                .flat_map(|g| groups[g].iter().copied())
                .collect();
            let (_, want_mean, want_scatter) = moments(&rest);
            let (m, s) = moments_without(n, mean, scatter, out.iter().map(|&g| moments(groups[g])));
            assert!((m - want_mean).abs() < 1e-12, "{out:?}: {m} vs {want_mean}");
            assert!(
                (s - want_scatter).abs() < 1e-9,
                "{out:?}: {s} vs {want_scatter}"
            );
        }
    }
}
