//! Clusterers for Curio (SPEC section 3): each keeps per-class cluster statistics (count, mean,
//! diagonal variance) so that no raw feature has to be stored.
//!
//! - [`AggVar`] — the paper's one-pass agglomerative clustering with a distance threshold.
//! - [`KMeansClusterer`] — k-means per class through `linfa-clustering`.
//! - [`ClassMean`] — one cluster per class (nearest class mean).
//!
//! Every clusterer here also implements the optional memory budget ([`reduce_to_budget`]).
//! Hyperparameters are plain serde structs whose `check()` gives the clusterer.
#![deny(missing_docs)]

mod aggvar;
mod budget;
mod class_mean;
mod kmeans;

pub use aggvar::{calibrate_threshold, AggVar, AggVarParams};
pub use budget::{allocate, reduce_to_budget};
pub use class_mean::{ClassMean, ClassMeanParams};
pub use kmeans::{KMeansClusterer, KMeansParams};

use curio_core::{CurioError, Result};

/// Statistics for the rows of `x` grouped by `assignment` (values in `0..k`); empty groups dropped.
pub(crate) fn stats_by_group(
    x: ndarray::ArrayView2<'_, f32>,
    assignment: &[usize],
    k: usize,
) -> Vec<curio_core::Cluster> {
    let mut groups: Vec<Option<curio_core::Cluster>> = vec![None; k];
    for (row, &g) in x.rows().into_iter().zip(assignment) {
        let row = row.to_vec();
        match &mut groups[g] {
            Some(c) => c.push(&row),
            slot => *slot = Some(curio_core::Cluster::from_point(&row)),
        }
    }
    groups.into_iter().flatten().collect()
}

pub(crate) fn check_dim(class: &curio_core::ClassClusters, dim: usize) -> Result<()> {
    match class.clusters.first() {
        Some(c) if c.dim() != dim => Err(CurioError::Dimension {
            expected: c.dim(),
            got: dim,
        }),
        _ => Ok(()),
    }
}
