use curio_core::{
    Checked, ClassClusters, ClusterMemory, Clusterer, CurioError, ParamError, Result,
};
use linfa::prelude::*;
use linfa_clustering::KMeans;
use ndarray::{Array2, ArrayView2};
use rand::{RngCore, SeedableRng};
use serde::{Deserialize, Serialize};

/// Parameters of [`KMeansClusterer`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KMeansParams {
    /// Vectors per cluster: each update of a class with n vectors makes `ceil(n / points_per_cluster)`
    /// clusters.
    pub points_per_cluster: usize,
    /// Independent k-means restarts (the best inertia wins).
    pub n_runs: usize,
    /// Iteration cap of one run.
    pub max_iterations: u64,
    /// Convergence tolerance on centroid movement.
    pub tolerance: f64,
}

impl Default for KMeansParams {
    fn default() -> Self {
        Self {
            points_per_cluster: 10,
            n_runs: 3,
            max_iterations: 100,
            tolerance: 1e-4,
        }
    }
}

impl Checked for KMeansParams {
    type Output = KMeansClusterer;
    fn check(&self) -> Result<KMeansClusterer, ParamError> {
        let c = "k-means";
        if self.points_per_cluster == 0 {
            return Err(ParamError::new(
                c,
                "points_per_cluster",
                0,
                "an integer >= 1",
            ));
        }
        if self.n_runs == 0 {
            return Err(ParamError::new(c, "n_runs", 0, "an integer >= 1"));
        }
        if self.max_iterations == 0 {
            return Err(ParamError::new(c, "max_iterations", 0, "an integer >= 1"));
        }
        curio_core::check_positive(c, "tolerance", self.tolerance)?;
        Ok(KMeansClusterer {
            params: self.clone(),
        })
    }
}

/// k-means per class through `linfa-clustering`, seeded from the caller's generator.
///
/// k-means needs all points at once, so each update clusters only the new vectors and appends
/// the resulting clusters to the class (old clusters are kept as they are).
#[derive(Debug, Clone, PartialEq)]
pub struct KMeansClusterer {
    params: KMeansParams,
}

/// Run linfa's k-means on `x` with `k` clusters; returns each row's cluster index.
pub(crate) fn kmeans_assign(
    x: &Array2<f64>,
    k: usize,
    n_runs: usize,
    max_iterations: u64,
    tolerance: f64,
    rng: &mut dyn RngCore,
) -> Result<Vec<usize>> {
    let k = k.clamp(1, x.nrows());
    if k == x.nrows() {
        return Ok((0..k).collect());
    }
    let seeded = rand_xoshiro::Xoshiro256Plus::seed_from_u64(rng.next_u64());
    let data = DatasetBase::from(x.clone());
    let model = KMeans::params_with_rng(k, seeded)
        .n_runs(n_runs)
        .max_n_iterations(max_iterations)
        .tolerance(tolerance)
        .fit(&data)
        .map_err(|e| CurioError::Clustering(e.to_string()))?;
    Ok(model.predict(x).to_vec())
}

impl Clusterer for KMeansClusterer {
    fn name(&self) -> &str {
        "k-means"
    }

    fn update(
        &self,
        class: &mut ClassClusters,
        features: ArrayView2<'_, f32>,
        rng: &mut dyn RngCore,
    ) -> Result<()> {
        crate::check_dim(class, features.ncols())?;
        if features.nrows() == 0 {
            return Ok(());
        }
        let k = features.nrows().div_ceil(self.params.points_per_cluster);
        let x = features.mapv(|v| v as f64);
        let p = &self.params;
        let assignment = kmeans_assign(&x, k, p.n_runs, p.max_iterations, p.tolerance, rng)?;
        class
            .clusters
            .extend(crate::stats_by_group(features, &assignment, k));
        Ok(())
    }

    fn reduce(
        &self,
        memory: &mut ClusterMemory,
        max_clusters: usize,
        rng: &mut dyn RngCore,
    ) -> Result<()> {
        crate::reduce_to_budget(memory, max_clusters, rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn separates_two_blobs_and_keeps_every_point() {
        let mut x = Array2::<f32>::zeros((40, 2));
        for i in 0..40 {
            let base = if i < 20 { 0.0 } else { 100.0 };
            x[[i, 0]] = base + (i % 5) as f32 * 0.1;
            x[[i, 1]] = base - (i % 3) as f32 * 0.1;
        }
        let km = KMeansParams {
            points_per_cluster: 20,
            ..Default::default()
        }
        .check()
        .unwrap();
        let mut c = ClassClusters::new(1);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        km.update(&mut c, x.view(), &mut rng).unwrap();
        assert_eq!(c.clusters.len(), 2);
        assert_eq!(c.represented(), 40);
        let mut counts: Vec<u64> = c.clusters.iter().map(|c| c.count).collect();
        counts.sort();
        assert_eq!(counts, vec![20, 20]);
    }

    #[test]
    fn zero_points_per_cluster_is_rejected() {
        let e = KMeansParams {
            points_per_cluster: 0,
            ..Default::default()
        }
        .check()
        .unwrap_err();
        assert_eq!(e.field, "points_per_cluster");
    }
}
