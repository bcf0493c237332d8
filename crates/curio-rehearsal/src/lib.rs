//! Pseudo-rehearsal generators for Curio (SPEC section 4): they turn a class's cluster statistics
//! back into training vectors, so old classes can be rehearsed without keeping their images.
//!
//! - [`Gaussian`] — per cluster of n > 1 points, n draws from N(mean, diag(variance)); a one-point
//!   cluster replays its point (the paper's generator).
//! - [`CentroidReplay`] — every cluster's mean, repeated once per absorbed point (or once).
//! - [`NoRehearsal`] — nothing (the lower bound: only the newest data is trained on).
//!
//! All randomness comes from the generator the caller passes in.
#![deny(missing_docs)]

use curio_core::{Checked, ClassClusters, ParamError, RehearsalGenerator};
use ndarray::Array2;
use rand::RngCore;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Parameters of [`Gaussian`].
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaussianParams {
    /// Added to every variance before sampling (0 reproduces the paper).
    pub variance_floor: f64,
}

impl Checked for GaussianParams {
    type Output = Gaussian;
    fn check(&self) -> Result<Gaussian, ParamError> {
        if !(self.variance_floor.is_finite() && self.variance_floor >= 0.0) {
            return Err(ParamError::new(
                "gaussian",
                "variance_floor",
                self.variance_floor,
                "a finite number >= 0",
            ));
        }
        Ok(Gaussian {
            variance_floor: self.variance_floor,
        })
    }
}

/// Diagonal-Gaussian pseudo-exemplars, drawn afresh at every call.
#[derive(Debug, Clone, PartialEq)]
pub struct Gaussian {
    variance_floor: f64,
}

impl RehearsalGenerator for Gaussian {
    fn name(&self) -> &str {
        "gaussian"
    }

    fn generate(&self, class: &ClassClusters, dim: usize, rng: &mut dyn RngCore) -> Array2<f32> {
        let mut out = Vec::new();
        let rows = self.generate_into(class, dim, None, rng, &mut out);
        Array2::from_shape_vec((rows, dim), out).expect("rows of dim values")
    }

    fn generate_into(
        &self,
        class: &ClassClusters,
        dim: usize,
        at_most: Option<usize>,
        rng: &mut dyn RngCore,
        out: &mut Vec<f32>,
    ) -> usize {
        let counts: Vec<usize> = class.clusters.iter().map(|c| c.count as usize).collect();
        let draws = match at_most {
            Some(n) => curio_core::apportion(&counts, n),
            None => counts,
        };
        self.draw(class, dim, &draws, rng, out)
    }

    /// `n` draws shared among the clusters in proportion to their counts.
    fn generate_at_most(
        &self,
        class: &ClassClusters,
        dim: usize,
        n: usize,
        rng: &mut dyn RngCore,
    ) -> Array2<f32> {
        let mut out = Vec::new();
        let rows = self.generate_into(class, dim, Some(n), rng, &mut out);
        Array2::from_shape_vec((rows, dim), out).expect("rows of dim values")
    }
}

impl Gaussian {
    /// `draws[k]` pseudo-exemplars of cluster k (a one-point cluster replays its point),
    /// appended to `out`; returns how many.
    fn draw(
        &self,
        class: &ClassClusters,
        dim: usize,
        draws: &[usize],
        rng: &mut dyn RngCore,
        out: &mut Vec<f32>,
    ) -> usize {
        let rows: usize = draws.iter().sum();
        out.reserve(rows * dim);
        for (c, &times) in class.clusters.iter().zip(draws) {
            match c.variance() {
                None => {
                    for _ in 0..times {
                        out.extend(c.mean.iter().map(|&m| m as f32));
                    }
                }
                Some(var) => {
                    let std: Vec<f64> = var
                        .iter()
                        .map(|v| (v + self.variance_floor).max(0.0).sqrt())
                        .collect();
                    for _ in 0..times {
                        for (m, s) in c.mean.iter().zip(&std) {
                            let z: f64 = StandardNormal.sample(rng);
                            out.push((m + s * z) as f32);
                        }
                    }
                }
            }
        }
        rows
    }
}

/// Parameters of [`CentroidReplay`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CentroidParams {
    /// Repeat each mean once per point it absorbed (keeps class balance); false: once per cluster.
    pub weighted: bool,
}

impl Default for CentroidParams {
    fn default() -> Self {
        Self { weighted: true }
    }
}

impl Checked for CentroidParams {
    type Output = CentroidReplay;
    fn check(&self) -> Result<CentroidReplay, ParamError> {
        Ok(CentroidReplay {
            weighted: self.weighted,
        })
    }
}

/// Replays cluster means.
#[derive(Debug, Clone, PartialEq)]
pub struct CentroidReplay {
    weighted: bool,
}

impl RehearsalGenerator for CentroidReplay {
    fn name(&self) -> &str {
        "centroid"
    }

    fn generate(&self, class: &ClassClusters, dim: usize, _rng: &mut dyn RngCore) -> Array2<f32> {
        self.replay(class, dim, &self.times(class))
    }

    /// `n` means shared among the clusters in proportion to their repeat counts.
    fn generate_at_most(
        &self,
        class: &ClassClusters,
        dim: usize,
        n: usize,
        _rng: &mut dyn RngCore,
    ) -> Array2<f32> {
        self.replay(class, dim, &curio_core::apportion(&self.times(class), n))
    }
}

impl CentroidReplay {
    fn times(&self, class: &ClassClusters) -> Vec<usize> {
        class
            .clusters
            .iter()
            .map(|c| if self.weighted { c.count as usize } else { 1 })
            .collect()
    }

    fn replay(&self, class: &ClassClusters, dim: usize, times: &[usize]) -> Array2<f32> {
        let mut out = Vec::new();
        for (c, &t) in class.clusters.iter().zip(times) {
            for _ in 0..t {
                out.extend(c.mean.iter().map(|&m| m as f32));
            }
        }
        Array2::from_shape_vec((out.len() / dim.max(1), dim), out).expect("rows of dim values")
    }
}

/// Parameters of [`NoRehearsal`] (none).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoRehearsalParams {}

impl Checked for NoRehearsalParams {
    type Output = NoRehearsal;
    fn check(&self) -> Result<NoRehearsal, ParamError> {
        Ok(NoRehearsal)
    }
}

/// Generates nothing: old classes are not rehearsed.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct NoRehearsal;

impl RehearsalGenerator for NoRehearsal {
    fn name(&self) -> &str {
        "none"
    }

    fn generate(&self, _class: &ClassClusters, dim: usize, _rng: &mut dyn RngCore) -> Array2<f32> {
        Array2::zeros((0, dim))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use curio_core::Cluster;
    use rand::SeedableRng;

    fn class() -> ClassClusters {
        let mut c = ClassClusters::new(0);
        let mut k = Cluster::from_point(&[0.0, 10.0]);
        for p in [[2.0, 10.0], [0.0, 14.0], [2.0, 14.0]] {
            k.push(&p);
        }
        c.clusters.push(k);
        c.clusters.push(Cluster::from_point(&[-5.0, 3.0]));
        c
    }

    #[test]
    fn gaussian_draws_count_samples_with_the_cluster_moments() {
        let mut big = ClassClusters::new(0);
        let mut k = Cluster::from_point(&[0.0, 10.0]);
        for p in [[2.0, 10.0], [0.0, 14.0], [2.0, 14.0]] {
            k.push(&p);
        }
        k.count = 20_000; // same moments, many draws
        big.clusters.push(k.clone());
        let g = GaussianParams::default().check().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let x = g.generate(&big, 2, &mut rng);
        assert_eq!(x.nrows(), 20_000);
        let m = x.mean_axis(ndarray::Axis(0)).unwrap();
        let v = x.var_axis(ndarray::Axis(0), 1.0);
        let want = k.variance().unwrap();
        assert!(
            (m[0] - 1.0).abs() < 0.05 && (m[1] - 12.0).abs() < 0.1,
            "{m}"
        );
        assert!(
            (v[0] as f64 - want[0]).abs() < 0.05 * want[0],
            "{v} vs {want:?}"
        );
        assert!((v[1] as f64 - want[1]).abs() < 0.05 * want[1]);
    }

    #[test]
    fn one_point_clusters_are_replayed_and_rows_match_counts() {
        let g = GaussianParams::default().check().unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let x = g.generate(&class(), 2, &mut rng);
        assert_eq!(x.nrows(), 5);
        assert_eq!(x.row(4).to_vec(), vec![-5.0, 3.0]);
        let c = CentroidParams::default()
            .check()
            .unwrap()
            .generate(&class(), 2, &mut rng);
        assert_eq!(c.nrows(), 5);
        assert_eq!(c.row(0).to_vec(), vec![1.0, 12.0]);
        let once = CentroidParams { weighted: false }
            .check()
            .unwrap()
            .generate(&class(), 2, &mut rng);
        assert_eq!(once.nrows(), 2);
        assert_eq!(NoRehearsal.generate(&class(), 2, &mut rng).dim(), (0, 2));
    }

    #[test]
    fn at_most_n_draws_are_shared_among_clusters_by_count() {
        let mut c = class(); // clusters of 4 points (mean 1, 12) and 1 point (-5, 3)
        c.clusters[0].count = 40;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let g = GaussianParams::default().check().unwrap();
        let x = g.generate_at_most(&c, 2, 10, &mut rng);
        // 41 points shared over 10 rows: 9 from the big cluster, and the point (every cluster
        // keeps one while there are fewer clusters than rows).
        assert_eq!(x.nrows(), 10);
        assert_eq!(
            x.rows().into_iter().filter(|r| r[1] > 5.0).count(),
            9,
            "{x}"
        );
        assert_eq!(x.row(9).to_vec(), vec![-5.0, 3.0]);
        let x = g.generate_at_most(&c, 2, 100, &mut rng);
        assert_eq!(x.nrows(), 41, "a budget above the count draws everything");
        let once = CentroidParams::default().check().unwrap();
        let x = once.generate_at_most(&c, 2, 3, &mut rng);
        assert_eq!(x.nrows(), 3);
        assert_eq!(x.row(0).to_vec(), vec![1.0, 12.0]);
        // The trait's default keeps a uniform subset of a full draw.
        let x = NoRehearsal.generate_at_most(&c, 2, 3, &mut rng);
        assert_eq!(x.dim(), (0, 2));
    }

    #[test]
    fn negative_floor_is_rejected() {
        assert_eq!(
            GaussianParams {
                variance_floor: -1.0
            }
            .check()
            .unwrap_err()
            .field,
            "variance_floor"
        );
    }
}
