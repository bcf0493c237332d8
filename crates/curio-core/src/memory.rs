use serde::{Deserialize, Serialize};

use crate::Label;

/// One cluster's sufficient statistics: count, mean and the Welford sum of squared deviations,
/// all in f64, so that no raw feature has to be kept (SPEC section 3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cluster {
    /// How many vectors the cluster absorbed.
    pub count: u64,
    /// The count-weighted mean of those vectors.
    pub mean: Vec<f64>,
    /// Per dimension, the sum of squared deviations from the mean (Welford's `M2`).
    pub m2: Vec<f64>,
    /// The increment (1-based) whose instance created this cluster, as the learner tags it;
    /// `None` when unknown (e.g. a cluster merged by a memory budget). Novelty gates use it to
    /// score a past instance against the rest of the memory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin: Option<u64>,
}

impl Cluster {
    /// A one-point cluster at `x`.
    pub fn from_point(x: &[f32]) -> Self {
        Self {
            count: 1,
            mean: x.iter().map(|&v| v as f64).collect(),
            m2: vec![0.0; x.len()],
            origin: None,
        }
    }

    /// A cluster with the given statistics and per-dimension unbiased `variance`.
    pub fn from_stats(count: u64, mean: Vec<f64>, variance: &[f64]) -> Self {
        let scale = count.saturating_sub(1) as f64;
        let m2 = variance.iter().map(|v| v * scale).collect();
        Self {
            count,
            mean,
            m2,
            origin: None,
        }
    }

    /// The dimension of the cluster.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// Absorb `x`: `mean = (n * mean + x) / (n + 1)`, with Welford's update of `M2`.
    pub fn push(&mut self, x: &[f32]) {
        self.count += 1;
        let n = self.count as f64;
        for ((m, s), &v) in self.mean.iter_mut().zip(self.m2.iter_mut()).zip(x) {
            let v = v as f64;
            let delta = v - *m;
            *m += delta / n;
            *s += delta * (v - *m);
        }
    }

    /// The unbiased (ddof = 1) per-dimension variance, or `None` for a one-point cluster.
    pub fn variance(&self) -> Option<Vec<f64>> {
        (self.count > 1).then(|| {
            let d = (self.count - 1) as f64;
            self.m2.iter().map(|s| s / d).collect()
        })
    }

    /// Euclidean distance (not squared) from the mean to `x`, in f64.
    pub fn distance(&self, x: &[f32]) -> f64 {
        self.mean
            .iter()
            .zip(x)
            .map(|(m, &v)| {
                let d = m - v as f64;
                d * d
            })
            .sum::<f64>()
            .sqrt()
    }
}

/// All clusters of one class.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassClusters {
    /// The class, as the data set names it.
    pub label: Label,
    /// Its clusters, in creation order.
    pub clusters: Vec<Cluster>,
}

impl ClassClusters {
    /// An empty class.
    pub fn new(label: Label) -> Self {
        Self {
            label,
            clusters: Vec::new(),
        }
    }

    /// Vectors represented by this class (the sum of its cluster counts).
    pub fn represented(&self) -> u64 {
        self.clusters.iter().map(|c| c.count).sum()
    }
}

/// The learner's memory: the clusters of every class learned so far, in the order classes were
/// first learned. The position of a class here is its index in the classifier's outputs.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ClusterMemory {
    /// Feature dimension, fixed by the first vector learned (0 while empty).
    pub dim: usize,
    /// One entry per learned class.
    pub classes: Vec<ClassClusters>,
}

impl ClusterMemory {
    /// A 128-bit hash of everything in the memory, bit for bit (two independent 64-bit
    /// multiply-mix streams over the dimension, the labels, every cluster's count, origin,
    /// mean and `m2`): equal memories hash alike, and any change gives another hash but with
    /// negligible chance. For caching what depends on the memory alone; about 10 ms per
    /// million stored values.
    pub fn content_hash(&self) -> u128 {
        let mut h = [0x243f_6a88_85a3_08d3u64, 0x1319_8a2e_0370_7344u64];
        let mut eat = |v: u64| {
            h[0] = (h[0] ^ v)
                .wrapping_mul(0x0000_0100_0000_01b3)
                .rotate_left(29);
            h[1] = (h[1].rotate_left(17) ^ v).wrapping_mul(0x9e37_79b9_7f4a_7c15);
        };
        eat(self.dim as u64);
        eat(self.classes.len() as u64);
        for c in &self.classes {
            eat(c.label as u64);
            eat(c.clusters.len() as u64);
            for k in &c.clusters {
                eat(k.count);
                eat(k.origin.map_or(u64::MAX, |o| o ^ (1 << 63)));
                for v in k.mean.iter().chain(&k.m2) {
                    eat(v.to_bits());
                }
            }
        }
        ((h[0] as u128) << 64) | h[1] as u128
    }

    /// The index of `label`, if learned.
    pub fn index_of(&self, label: Label) -> Option<usize> {
        self.classes.iter().position(|c| c.label == label)
    }

    /// The index of `label`, adding an empty class if it is new.
    pub fn index_or_insert(&mut self, label: Label) -> usize {
        match self.index_of(label) {
            Some(i) => i,
            None => {
                self.classes.push(ClassClusters::new(label));
                self.classes.len() - 1
            }
        }
    }

    /// Number of learned classes.
    pub fn n_classes(&self) -> usize {
        self.classes.len()
    }

    /// Total number of clusters over all classes.
    pub fn n_clusters(&self) -> usize {
        self.classes.iter().map(|c| c.clusters.len()).sum()
    }

    /// Total number of vectors represented.
    pub fn represented(&self) -> u64 {
        self.classes.iter().map(|c| c.represented()).sum()
    }

    /// The labels in index order.
    pub fn labels(&self) -> Vec<Label> {
        self.classes.iter().map(|c| c.label).collect()
    }

    /// Every cluster with its class index, flattened in class order.
    pub fn iter_clusters(&self) -> impl Iterator<Item = (usize, &Cluster)> {
        self.classes
            .iter()
            .enumerate()
            .flat_map(|(i, c)| c.clusters.iter().map(move |k| (i, k)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn welford_matches_two_pass_variance() {
        let pts: [[f32; 2]; 4] = [[1.0, 2.0], [3.0, 2.5], [-1.0, 0.0], [2.0, 7.0]];
        let mut c = Cluster::from_point(&pts[0]);
        for p in &pts[1..] {
            c.push(p);
        }
        for k in 0..2 {
            let xs: Vec<f64> = pts.iter().map(|p| p[k] as f64).collect();
            let m = xs.iter().sum::<f64>() / 4.0;
            let v = xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / 3.0;
            assert!((c.mean[k] - m).abs() < 1e-12);
            assert!((c.variance().unwrap()[k] - v).abs() < 1e-12);
        }
        assert_eq!(Cluster::from_point(&[1.0]).variance(), None);
    }

    #[test]
    fn the_content_hash_changes_with_any_field_and_only_then() {
        let mut m = ClusterMemory {
            dim: 2,
            classes: vec![ClassClusters::new(3)],
        };
        m.classes[0].clusters.push(Cluster::from_point(&[1.0, 2.0]));
        let h = m.content_hash();
        assert_eq!(m.clone().content_hash(), h);
        let changes: [fn(&mut ClusterMemory); 6] = [
            |m| m.classes[0].label = 4,
            |m| m.classes[0].clusters[0].count = 2,
            |m| m.classes[0].clusters[0].origin = Some(1),
            |m| m.classes[0].clusters[0].mean[1] = 2.0000001,
            |m| m.classes[0].clusters[0].m2[0] = 1e-300,
            |m| m.classes.push(ClassClusters::new(5)),
        ];
        for (k, change) in changes.iter().enumerate() {
            let mut other = m.clone();
            change(&mut other);
            assert_ne!(other.content_hash(), h, "change {k}");
        }
    }
}
