use curio_core::{
    check_positive, Candidate, Checked, ClusterMemory, LearnerView, ParamError, QueryStrategy,
    Result,
};
use ndarray::{Array1, Array2, ArrayView2, Axis};
use serde::{Deserialize, Serialize};

use crate::log_sum_exp;

/// How p, "the probability of an image belonging to its most probable cluster", is defined.
/// No public code defines it (SPEC section 6); each is a documented choice.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Probability {
    /// Gaussian membership p-value: `P(χ²_dim ≥ d²)` with d² the diagonal Mahalanobis distance,
    /// maximised over clusters (Wilson–Hilferty approximation, in log space).
    ChiSquare,
    /// `exp(-d_min / τ)` with the Euclidean distance to the nearest centroid and `τ = tau * D`.
    Distance,
    /// `exp(-d_min² / (2 τ²))`, the Gaussian kernel on the same distance.
    DistanceSquared,
    /// Max over clusters of the softmax of log-likelihoods divided by `temperature`.
    Posterior,
    /// The largest diagonal-Gaussian log-likelihood itself.
    Likelihood,
}

/// Parameters of [`Curiosity`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CuriosityParams {
    /// The definition of p.
    pub probability: Probability,
    /// Distance scale as a multiple of the clustering threshold D (D = 1 when unknown).
    pub tau: f64,
    /// Smallest variance used in a cluster's Gaussian (per dimension).
    pub variance_floor: f64,
    /// Variance given to one-point clusters (the authors use 1.0).
    pub single_point_variance: f64,
    /// Temperature of the posterior definition.
    pub temperature: f64,
}

impl Default for CuriosityParams {
    fn default() -> Self {
        Self {
            probability: Probability::Distance,
            tau: 1.0,
            variance_floor: 1e-2,
            single_point_variance: 1.0,
            temperature: 1.0,
        }
    }
}

impl Checked for CuriosityParams {
    type Output = Curiosity;
    fn check(&self) -> Result<Curiosity, ParamError> {
        let c = "curiosity";
        check_positive(c, "tau", self.tau)?;
        check_positive(c, "variance_floor", self.variance_floor)?;
        check_positive(c, "single_point_variance", self.single_point_variance)?;
        check_positive(c, "temperature", self.temperature)?;
        Ok(Curiosity {
            params: self.clone(),
            name: format!("curiosity-{}", probability_name(self.probability)),
        })
    }
}

fn probability_name(p: Probability) -> &'static str {
    match p {
        Probability::ChiSquare => "chi-square",
        Probability::Distance => "distance",
        Probability::DistanceSquared => "distance-squared",
        Probability::Posterior => "posterior",
        Probability::Likelihood => "likelihood",
    }
}

/// The paper's curiosity score: ask about the candidate whose images are least explained by
/// the clusters learned so far, `A_j = m_j / Σ_i p_j^i` (ranked as `ln m_j - logsumexp_i ln p_j^i`).
///
/// ```
/// use curio_core::{Checked, ClassClusters, Cluster, ClusterMemory, LearnerView, QueryStrategy, Candidate};
/// struct View(ClusterMemory);
/// impl LearnerView for View {
///     fn memory(&self) -> &ClusterMemory { &self.0 }
///     fn predict_proba(&self, _: ndarray::ArrayView2<f32>) -> curio_core::Result<ndarray::Array2<f32>> { unimplemented!() }
///     fn threshold(&self) -> Option<f64> { Some(1.0) }
/// }
/// let mut known = ClassClusters::new(0);
/// known.clusters.push(Cluster::from_point(&[0.0, 0.0]));
/// let view = View(ClusterMemory { dim: 2, classes: vec![known] });
/// let seen = ndarray::array![[0.1f32, 0.0], [0.0, 0.1]];
/// let novel = ndarray::array![[9.0f32, 9.0], [9.1, 9.0]];
/// let c = curio_query::CuriosityParams::default().check().unwrap();
/// let cands = [Candidate::new(0, seen.view()), Candidate::new(1, novel.view())];
/// let s = c.select(&view, &cands, 1, &mut rand::thread_rng()).unwrap();
/// assert_eq!(s.chosen, vec![1]);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Curiosity {
    params: CuriosityParams,
    name: String,
}

/// Cluster table: means, inverse variances and per-cluster log normaliser.
struct Table {
    means: Array2<f32>,
    inv_var: Array2<f32>,
    log_norm: Array1<f64>,
}

fn table(memory: &ClusterMemory, p: &CuriosityParams) -> Table {
    let m = memory.n_clusters();
    let d = memory.dim;
    let mut means = Array2::zeros((m, d));
    let mut inv_var = Array2::zeros((m, d));
    let mut log_norm = Array1::zeros(m);
    for (row, (_, c)) in memory.iter_clusters().enumerate() {
        let var: Vec<f64> = match c.variance() {
            Some(v) => v.into_iter().map(|x| x.max(p.variance_floor)).collect(),
            None => vec![p.single_point_variance; d],
        };
        let mut ln = 0.0;
        for k in 0..d {
            means[[row, k]] = c.mean[k] as f32;
            inv_var[[row, k]] = (1.0 / var[k]) as f32;
            ln += var[k].ln();
        }
        log_norm[row] = -0.5 * (ln + d as f64 * (2.0 * std::f64::consts::PI).ln());
    }
    Table {
        means,
        inv_var,
        log_norm,
    }
}

/// Squared Euclidean distances (n x m) through one product.
fn sq_distances(x: ArrayView2<'_, f32>, means: &Array2<f32>) -> Array2<f32> {
    let xx = x.map_axis(Axis(1), |r| r.dot(&r));
    let mm = means.map_axis(Axis(1), |r| r.dot(&r));
    let mut d = x.dot(&means.t());
    for ((i, j), v) in d.indexed_iter_mut() {
        *v = (xx[i] - 2.0 * *v + mm[j]).max(0.0);
    }
    d
}

/// Diagonal Mahalanobis distances (n x m): `Σ w x² - 2 Σ w μ x + Σ w μ²`, two products.
fn mahalanobis(x: ArrayView2<'_, f32>, t: &Table) -> Array2<f32> {
    let x2 = x.mapv(|v| v * v);
    let wm = &t.inv_var * &t.means;
    let c = (&wm * &t.means).sum_axis(Axis(1));
    let mut d = x2.dot(&t.inv_var.t()) - 2.0 * x.dot(&wm.t());
    for ((_, j), v) in d.indexed_iter_mut() {
        *v = (*v + c[j]).max(0.0);
    }
    d
}

/// `ln P(χ²_k ≥ q)` by the Wilson–Hilferty normal approximation, stable far into the tail.
fn log_chi2_sf(q: f64, k: f64) -> f64 {
    let s = 2.0 / (9.0 * k);
    let z = ((q / k).cbrt() - (1.0 - s)) / s.sqrt();
    if z < 20.0 {
        (0.5 * libm::erfc(z / std::f64::consts::SQRT_2)).ln()
    } else {
        // Mills ratio: Q(z) ≈ φ(z)/z (1 - 1/z² + 3/z⁴).
        -0.5 * z * z - z.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln()
            + (1.0 - 1.0 / (z * z) + 3.0 / z.powi(4)).ln()
    }
}

/// `ln p` of every image (row of `x`) under `def`, maximised over the clusters of `memory`.
pub fn cluster_log_probabilities(
    x: ArrayView2<'_, f32>,
    memory: &ClusterMemory,
    params: &CuriosityParams,
    threshold: Option<f64>,
) -> Vec<f64> {
    let tau = params.tau * threshold.unwrap_or(1.0);
    let dim = memory.dim as f64;
    let row_max = |m: &Array2<f32>, f: &dyn Fn(usize, f64) -> f64| -> Vec<f64> {
        m.rows()
            .into_iter()
            .map(|r| {
                r.iter()
                    .enumerate()
                    .map(|(j, &v)| f(j, v as f64))
                    .fold(f64::NEG_INFINITY, f64::max)
            })
            .collect()
    };
    match params.probability {
        Probability::Distance | Probability::DistanceSquared => {
            let d2 = sq_distances(x, &table_means(memory));
            let sq = params.probability == Probability::DistanceSquared;
            row_max(&d2, &|_, v| {
                if sq {
                    -v / (2.0 * tau * tau)
                } else {
                    -v.sqrt() / tau
                }
            })
        }
        Probability::ChiSquare => {
            let t = table(memory, params);
            let d2 = mahalanobis(x, &t);
            // The sf is decreasing in d², so the max over clusters is at the smallest d².
            d2.rows()
                .into_iter()
                .map(|r| log_chi2_sf(r.iter().cloned().fold(f32::INFINITY, f32::min) as f64, dim))
                .collect()
        }
        Probability::Likelihood | Probability::Posterior => {
            let t = table(memory, params);
            let d2 = mahalanobis(x, &t);
            let ll = |j: usize, v: f64| t.log_norm[j] - 0.5 * v;
            if params.probability == Probability::Likelihood {
                row_max(&d2, &ll)
            } else {
                let temp = params.temperature;
                d2.rows()
                    .into_iter()
                    .map(|r| {
                        let s: Vec<f64> = r
                            .iter()
                            .enumerate()
                            .map(|(j, &v)| ll(j, v as f64) / temp)
                            .collect();
                        let best = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                        best - log_sum_exp(s.iter().cloned())
                    })
                    .collect()
            }
        }
    }
}

fn table_means(memory: &ClusterMemory) -> Array2<f32> {
    let mut means = Array2::zeros((memory.n_clusters(), memory.dim));
    for (row, (_, c)) in memory.iter_clusters().enumerate() {
        for (dst, v) in means.row_mut(row).iter_mut().zip(&c.mean) {
            *dst = *v as f32;
        }
    }
    means
}

impl Curiosity {
    /// The parameters.
    pub fn params(&self) -> &CuriosityParams {
        &self.params
    }
}

impl QueryStrategy for Curiosity {
    fn name(&self) -> &str {
        &self.name
    }

    fn scores(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
    ) -> Result<Option<Vec<f64>>> {
        let memory = learner.memory();
        if memory.n_clusters() == 0 {
            return Ok(None);
        }
        let scores = candidates
            .iter()
            .map(|c| {
                let lp = cluster_log_probabilities(
                    c.features,
                    memory,
                    &self.params,
                    learner.threshold(),
                );
                (c.features.nrows() as f64).ln() - log_sum_exp(lp.iter().cloned())
            })
            .collect();
        Ok(Some(scores))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use curio_core::{ClassClusters, Cluster};

    struct View(ClusterMemory);
    impl LearnerView for View {
        fn memory(&self) -> &ClusterMemory {
            &self.0
        }
        fn predict_proba(&self, _: ArrayView2<'_, f32>) -> Result<Array2<f32>> {
            unreachable!()
        }
        fn threshold(&self) -> Option<f64> {
            Some(2.0)
        }
    }

    fn memory() -> ClusterMemory {
        let mut classes = Vec::new();
        for (l, centre) in [(0usize, 0.0f32), (1, 10.0)] {
            let mut c = ClassClusters::new(l);
            let mut k = Cluster::from_point(&[centre, 0.0, 0.0]);
            for p in [
                [centre + 0.5, 0.5, 0.0],
                [centre - 0.5, -0.5, 0.5],
                [centre, 0.0, -0.5],
            ] {
                k.push(&p);
            }
            c.clusters.push(k);
            classes.push(c);
        }
        ClusterMemory { dim: 3, classes }
    }

    #[test]
    fn an_instance_of_an_unseen_class_wins_under_every_definition() {
        let view = View(memory());
        let near0 = ndarray::array![[0.1f32, 0.0, 0.1], [0.2, 0.1, 0.0]];
        let near1 = ndarray::array![[9.8f32, 0.1, 0.0], [10.1, 0.0, 0.2], [10.0, 0.2, 0.1]];
        let unseen = ndarray::array![[5.0f32, 6.0, -4.0], [5.5, 6.0, -4.0]];
        let cands = [
            Candidate::new(0, near0.view()),
            Candidate::new(1, unseen.view()),
            Candidate::new(2, near1.view()),
        ];
        for p in [
            Probability::ChiSquare,
            Probability::Distance,
            Probability::DistanceSquared,
            Probability::Posterior,
            Probability::Likelihood,
        ] {
            let c = CuriosityParams {
                probability: p,
                ..Default::default()
            }
            .check()
            .unwrap();
            let s = c.scores(&view, &cands).unwrap().unwrap();
            let best = (0..3)
                .max_by(|&a, &b| s[a].partial_cmp(&s[b]).unwrap())
                .unwrap();
            // Strictly: the unseen instance beats both known ones under every definition (its
            // first image is equally far from both clusters, so even the posterior, which
            // saturates far from everything, is at most 1/2 there).
            assert_eq!(best, 1, "{p:?}: {s:?}");
            assert!(s[1] > s[0].max(s[2]), "{p:?}: {s:?}");
        }
    }

    #[test]
    fn no_clusters_means_no_information() {
        let view = View(ClusterMemory::default());
        let x = ndarray::array![[1.0f32]];
        let c = CuriosityParams::default().check().unwrap();
        assert_eq!(
            c.scores(&view, &[Candidate::new(0, x.view())]).unwrap(),
            None
        );
        let mut rng = rand::thread_rng();
        let s = c
            .select(
                &view,
                &[Candidate::new(0, x.view()), Candidate::new(1, x.view())],
                1,
                &mut rng,
            )
            .unwrap();
        assert!(s.fallback);
    }

    #[test]
    fn chi_square_tail_is_monotone_and_finite() {
        let a = log_chi2_sf(10.0, 10.0);
        let b = log_chi2_sf(1e4, 10.0);
        let c = log_chi2_sf(1e7, 512.0);
        assert!(
            a > b && b.is_finite() && c.is_finite() && c < -1000.0,
            "{a} {b} {c}"
        );
        assert!((a - 0.4405f64.ln()).abs() < 0.05, "{a}");
    }

    #[test]
    fn bad_tau_is_rejected() {
        assert_eq!(
            CuriosityParams {
                tau: 0.0,
                ..Default::default()
            }
            .check()
            .unwrap_err()
            .field,
            "tau"
        );
    }
}
