use curio_core::{Checked, ClassClusters, Cluster, ClusterMemory, Clusterer, ParamError, Result};
use ndarray::ArrayView2;
use rand::RngCore;
use serde::{Deserialize, Serialize};

/// Parameters of [`ClassMean`] (it has none; the struct keeps the config shape uniform).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClassMeanParams {}

impl Checked for ClassMeanParams {
    type Output = ClassMean;
    fn check(&self) -> Result<ClassMean, ParamError> {
        Ok(ClassMean)
    }
}

/// One cluster per class: its running mean and variance (the nearest-class-mean memory).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ClassMean;

impl Clusterer for ClassMean {
    fn name(&self) -> &str {
        "class-mean"
    }

    fn update(
        &self,
        class: &mut ClassClusters,
        features: ArrayView2<'_, f32>,
        _rng: &mut dyn RngCore,
    ) -> Result<()> {
        crate::check_dim(class, features.ncols())?;
        for row in features.rows() {
            let row = row.to_vec();
            match class.clusters.first_mut() {
                Some(c) => c.push(&row),
                None => class.clusters.push(Cluster::from_point(&row)),
            }
        }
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
