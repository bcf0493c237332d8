use curio_core::{Cluster, ClusterMemory, Result};
use ndarray::Array2;
use rand::RngCore;

/// How many clusters each class keeps under a cap of `max` in all: in proportion to its share
/// (largest remainders), at least one each, never more than it has, and never more than `max`
/// in all. An error when there are more classes than `max`.
pub fn allocate(sizes: &[usize], max: usize) -> Result<Vec<usize>> {
    if sizes.len() > max {
        return Err(curio_core::CurioError::Other(format!(
            "a cluster budget of {max} cannot hold {} classes (every class keeps a cluster): raise learner.max_clusters",
            sizes.len()
        )));
    }
    Ok(curio_core::apportion(sizes, max))
}

/// Enforce a cap of `max_clusters` clusters over all classes (SPEC section 3, from the authors'
/// code): when the memory holds more, every class keeps the clusters [`allocate`] gives it,
/// found by k-means over its own centroids. Merged counts add, merged means are
/// count-weighted, and merged variances are the mean of the members' variances (members with a
/// single point have none and are left out of that mean; if no member has one, the count-weighted
/// spread of the member means is used).
pub fn reduce_to_budget(
    memory: &mut ClusterMemory,
    max_clusters: usize,
    rng: &mut dyn RngCore,
) -> Result<()> {
    if memory.n_clusters() <= max_clusters {
        return Ok(());
    }
    let sizes: Vec<usize> = memory.classes.iter().map(|c| c.clusters.len()).collect();
    let keeps = allocate(&sizes, max_clusters)?;
    for (class, keep) in memory.classes.iter_mut().zip(keeps) {
        let n = class.clusters.len();
        if keep >= n {
            continue;
        }
        let dim = class.clusters[0].dim();
        let mut x = Array2::<f64>::zeros((n, dim));
        for (i, c) in class.clusters.iter().enumerate() {
            x.row_mut(i).assign(&ndarray::ArrayView1::from(&c.mean[..]));
        }
        let assignment = crate::kmeans::kmeans_assign(&x, keep, 3, 100, 1e-4, rng)?;
        let mut merged = Vec::with_capacity(keep);
        for g in 0..keep {
            let members: Vec<&Cluster> = class
                .clusters
                .iter()
                .zip(&assignment)
                .filter(|(_, &a)| a == g)
                .map(|(c, _)| c)
                .collect();
            if !members.is_empty() {
                merged.push(merge(&members));
            }
        }
        class.clusters = merged;
    }
    Ok(())
}

fn merge(members: &[&Cluster]) -> Cluster {
    if members.len() == 1 {
        return members[0].clone();
    }
    let dim = members[0].dim();
    let count: u64 = members.iter().map(|c| c.count).sum();
    let mut mean = vec![0.0; dim];
    for c in members {
        for (m, v) in mean.iter_mut().zip(&c.mean) {
            *m += v * c.count as f64 / count as f64;
        }
    }
    let vars: Vec<Vec<f64>> = members.iter().filter_map(|c| c.variance()).collect();
    let variance: Vec<f64> = if vars.is_empty() {
        (0..dim)
            .map(|k| {
                members
                    .iter()
                    .map(|c| c.count as f64 * (c.mean[k] - mean[k]).powi(2))
                    .sum::<f64>()
                    / (count - 1) as f64
            })
            .collect()
    } else {
        (0..dim)
            .map(|k| vars.iter().map(|v| v[k]).sum::<f64>() / vars.len() as f64)
            .collect()
    };
    Cluster::from_stats(count, mean, &variance)
}

#[cfg(test)]
mod tests {
    use super::*;
    use curio_core::ClassClusters;
    use rand::SeedableRng;

    #[test]
    fn budget_shrinks_in_proportion_and_keeps_counts() {
        let mut memory = ClusterMemory {
            dim: 1,
            classes: vec![],
        };
        for (label, n) in [(0usize, 30usize), (1, 10)] {
            let mut c = ClassClusters::new(label);
            for i in 0..n {
                let mut k = Cluster::from_point(&[i as f32 * 10.0]);
                k.push(&[i as f32 * 10.0 + 1.0]);
                c.clusters.push(k);
            }
            memory.classes.push(c);
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        reduce_to_budget(&mut memory, 20, &mut rng).unwrap();
        assert_eq!(memory.classes[0].clusters.len(), 15);
        assert_eq!(memory.classes[1].clusters.len(), 5);
        assert_eq!(memory.classes[0].represented(), 60);
        assert_eq!(memory.classes[1].represented(), 20);
        // Every member had variance 0.5; the merged variance is their mean.
        for k in &memory.classes[0].clusters {
            assert!((k.variance().unwrap()[0] - 0.5).abs() < 1e-12);
        }
    }

    #[test]
    fn the_cap_is_exact_or_refused() {
        // The old rule kept floor(4 * 10 / 13) = 3 for the big class and 1 for each small one: 6.
        assert_eq!(allocate(&[10, 1, 1, 1], 4).unwrap(), vec![1, 1, 1, 1]);
        assert_eq!(allocate(&[30, 10], 20).unwrap(), vec![15, 5]);
        // Largest remainders fill the cap exactly: shares 5.83, 3.33, 0.83.
        assert_eq!(allocate(&[7, 4, 1], 10).unwrap(), vec![6, 3, 1]);
        for (sizes, max) in [
            (vec![5usize, 9, 2, 40], 7usize),
            (vec![3, 3, 3], 8),
            (vec![1, 50], 2),
        ] {
            let k = allocate(&sizes, max).unwrap();
            assert_eq!(k.iter().sum::<usize>(), max, "{sizes:?} into {max}: {k:?}");
            assert!(k.iter().zip(&sizes).all(|(a, n)| *a >= 1 && a <= n));
        }
        assert_eq!(allocate(&[2, 3], 10).unwrap(), vec![2, 3]);
        let e = allocate(&[1, 1, 1], 2).unwrap_err().to_string();
        assert!(e.contains("max_clusters") && e.contains("3 classes"), "{e}");
    }
}
