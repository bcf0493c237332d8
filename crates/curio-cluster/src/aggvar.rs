use curio_core::{
    check_positive, Checked, ClassClusters, Cluster, ClusterMemory, Clusterer, ParamError, Result,
};
use ndarray::ArrayView2;
use rand::RngCore;
use serde::{Deserialize, Serialize};

/// Parameters of [`AggVar`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AggVarParams {
    /// The distance threshold D: a vector joins its nearest centroid only when the Euclidean
    /// distance is strictly below D.
    pub threshold: f64,
}

impl Default for AggVarParams {
    fn default() -> Self {
        // The paper's value for ResNet-18 features; other backbones need their own D.
        Self { threshold: 17.5 }
    }
}

impl Checked for AggVarParams {
    type Output = AggVar;
    fn check(&self) -> Result<AggVar, ParamError> {
        Ok(AggVar {
            threshold: check_positive("agg-var", "threshold", self.threshold)?,
        })
    }
}

/// Agg-Var, the clustering of CBCL (SPEC section 3).
///
/// One pass over a class's vectors in the given order. Each vector is compared with every
/// centroid of its own class by Euclidean distance; if the nearest is strictly closer than the
/// threshold D, the vector is merged into it by count-weighted mean, otherwise it starts a new
/// centroid. Assignments are never revisited. Each cluster keeps its count, mean and unbiased
/// diagonal variance in f64 (Welford), so no raw feature is kept. Labelling a known class again
/// continues from its existing clusters.
///
/// ```
/// use curio_cluster::AggVarParams;
/// use curio_core::{Checked, ClassClusters, Clusterer};
/// let agg = AggVarParams { threshold: 5.0 }.check().unwrap();
/// let x = ndarray::array![[0.0f32, 0.0], [3.0, 4.0], [0.0, 1.0]];
/// let mut class = ClassClusters::new(0);
/// agg.update(&mut class, x.view(), &mut rand::thread_rng()).unwrap();
/// // (3, 4) is exactly D = 5 from the origin: a new centroid; (0, 1) joins the origin's.
/// assert_eq!(class.clusters.len(), 2);
/// assert_eq!(class.clusters[0].mean, vec![0.0, 0.5]);
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct AggVar {
    threshold: f64,
}

impl AggVar {
    /// The threshold D.
    pub fn threshold(&self) -> f64 {
        self.threshold
    }
}

impl Clusterer for AggVar {
    fn name(&self) -> &str {
        "agg-var"
    }

    fn update(
        &self,
        class: &mut ClassClusters,
        features: ArrayView2<'_, f32>,
        _rng: &mut dyn RngCore,
    ) -> Result<()> {
        let dim = features.ncols();
        crate::check_dim(class, dim)?;
        // An f32 copy of the centroids, row-major, for the nearest-centroid search; the f64
        // statistics decide the threshold test exactly.
        let mut cents: Vec<f32> = Vec::with_capacity((class.clusters.len() + 64) * dim);
        for c in &class.clusters {
            cents.extend(c.mean.iter().map(|&m| m as f32));
        }
        let mut row = vec![0f32; dim];
        for x in features.rows() {
            for (r, v) in row.iter_mut().zip(x.iter()) {
                *r = *v;
            }
            let nearest = nearest_row(&cents, dim, &row);
            let merged = match nearest {
                Some(j) if class.clusters[j].distance(&row) < self.threshold => {
                    let c = &mut class.clusters[j];
                    c.push(&row);
                    for (dst, &m) in cents[j * dim..(j + 1) * dim].iter_mut().zip(&c.mean) {
                        *dst = m as f32;
                    }
                    true
                }
                _ => false,
            };
            if !merged {
                class.clusters.push(Cluster::from_point(&row));
                cents.extend_from_slice(&row);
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

/// Index of the row of `cents` (row-major, `dim` wide) nearest to `x`; ties to the first.
pub(crate) fn nearest_row(cents: &[f32], dim: usize, x: &[f32]) -> Option<usize> {
    let mut best = None;
    let mut best_d = f32::INFINITY;
    for (j, c) in cents.chunks_exact(dim).enumerate() {
        let d = squared_distance(c, x);
        if d < best_d {
            best_d = d;
            best = Some(j);
        }
    }
    best
}

/// Squared Euclidean distance with eight independent accumulators (so the compiler vectorises).
pub(crate) fn squared_distance(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, ra) = a.split_at(a.len() / 8 * 8);
    let (cb, rb) = b.split_at(ca.len());
    for (x, y) in ca.chunks_exact(8).zip(cb.chunks_exact(8)) {
        for i in 0..8 {
            let d = x[i] - y[i];
            acc[i] += d * d;
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += (x - y) * (x - y);
    }
    s
}

/// A threshold D for which Agg-Var keeps about `target_ratio` clusters per vector on `samples`
/// (one matrix per class, clustered independently), found by bisection on D.
///
/// This is the calibrated choice SPEC section 3 asks for: D depends on the feature scale, so a
/// memory ratio is a portable way to state it. Returns D and the ratio it reached.
pub fn calibrate_threshold(
    samples: &[ArrayView2<'_, f32>],
    target_ratio: f64,
) -> Result<(f64, f64)> {
    let target_ratio = curio_core::check_range("agg-var", "target_ratio", target_ratio, 1e-6, 1.0)?;
    let n: usize = samples.iter().map(|s| s.nrows()).sum();
    if n == 0 {
        return Err(curio_core::CurioError::Empty(
            "no vectors to calibrate Agg-Var on".into(),
        ));
    }
    let ratio_at = |d: f64| -> Result<f64> {
        let agg = AggVar { threshold: d };
        let mut clusters = 0;
        for s in samples {
            let mut c = ClassClusters::new(0);
            agg.update(&mut c, *s, &mut rand::rngs::mock::StepRng::new(0, 0))?;
            clusters += c.clusters.len();
        }
        Ok(clusters as f64 / n as f64)
    };
    // Upper bound: the largest distance from a class's first vector bounds the useful range.
    let mut hi = 1e-3f64;
    for s in samples {
        if s.nrows() > 0 {
            let first: Vec<f32> = s.row(0).to_vec();
            for r in s.rows() {
                let d = Cluster::from_point(&first).distance(r.as_slice().unwrap_or(&r.to_vec()));
                hi = hi.max(2.0 * d + 1e-3);
            }
        }
    }
    let mut lo = 0.0f64;
    let (mut best_d, mut best_r) = (hi, ratio_at(hi)?);
    for _ in 0..40 {
        let mid = 0.5 * (lo + hi);
        let r = ratio_at(mid)?;
        if (r - target_ratio).abs() < (best_r - target_ratio).abs() {
            best_d = mid;
            best_r = r;
        }
        if r > target_ratio {
            lo = mid;
        } else {
            hi = mid;
        }
        if (hi - lo) < 1e-6 * hi {
            break;
        }
    }
    Ok((best_d, best_r))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{array, Array2};

    fn agg(d: f64) -> AggVar {
        AggVarParams { threshold: d }.check().unwrap()
    }

    fn run(a: &AggVar, class: &mut ClassClusters, x: &Array2<f32>) {
        a.update(class, x.view(), &mut rand::rngs::mock::StepRng::new(0, 0))
            .unwrap();
    }

    #[test]
    fn exactly_d_starts_a_new_centroid_and_below_merges() {
        let x = array![[0.0f32, 0.0], [3.0, 4.0]];
        let mut c = ClassClusters::new(0);
        run(&agg(5.0), &mut c, &x);
        assert_eq!(c.clusters.len(), 2, "distance exactly D must not merge");
        let mut c = ClassClusters::new(0);
        run(&agg(5.0 + 1e-9), &mut c, &x);
        assert_eq!(c.clusters.len(), 1);
        assert_eq!(c.clusters[0].count, 2);
        assert_eq!(c.clusters[0].mean, vec![1.5, 2.0]);
    }

    #[test]
    fn merges_into_the_nearest_with_count_weighted_mean() {
        // Two seeds 10 apart; (6,0) is nearer the second one.
        let x = array![[0.0f32, 0.0], [10.0, 0.0], [6.0, 0.0], [2.0, 0.0]];
        let mut c = ClassClusters::new(0);
        run(&agg(5.0), &mut c, &x);
        assert_eq!(c.clusters.len(), 2);
        assert_eq!(c.clusters[0].count, 2);
        assert_eq!(c.clusters[0].mean, vec![1.0, 0.0]);
        assert_eq!(c.clusters[1].count, 2);
        assert_eq!(c.clusters[1].mean, vec![8.0, 0.0]);
    }

    #[test]
    fn order_matters() {
        // 0, 3, 5 on a line with D = 3.5.
        let a = agg(3.5);
        let summary = |c: &ClassClusters| {
            c.clusters
                .iter()
                .map(|k| (k.mean[0], k.count))
                .collect::<Vec<_>>()
        };
        // 3 joins 0 (mean 1.5); 5 is exactly 3.5 away: new.
        let mut c1 = ClassClusters::new(0);
        run(&a, &mut c1, &array![[0.0f32], [3.0], [5.0]]);
        assert_eq!(summary(&c1), vec![(1.5, 2), (5.0, 1)]);
        // 3 joins 5 (mean 4); 0 is 4 away: new.
        let mut c2 = ClassClusters::new(0);
        run(&a, &mut c2, &array![[5.0f32], [3.0], [0.0]]);
        assert_eq!(summary(&c2), vec![(4.0, 2), (0.0, 1)]);
        // 5 starts its own centroid; 3 is nearer 5 (2) than 0 (3): joins 5.
        let mut c3 = ClassClusters::new(0);
        run(&a, &mut c3, &array![[0.0f32], [5.0], [3.0]]);
        assert_eq!(summary(&c3), vec![(0.0, 1), (4.0, 2)]);
    }

    #[test]
    fn continuing_a_class_equals_one_pass() {
        let a = agg(1.5);
        let x = array![
            [0.0f32, 0.0],
            [1.0, 0.0],
            [5.0, 5.0],
            [0.5, 0.5],
            [5.0, 6.0],
            [9.0, 9.0]
        ];
        let mut whole = ClassClusters::new(3);
        run(&a, &mut whole, &x);
        let mut parts = ClassClusters::new(3);
        run(&a, &mut parts, &x.slice(ndarray::s![..3, ..]).to_owned());
        run(&a, &mut parts, &x.slice(ndarray::s![3.., ..]).to_owned());
        assert_eq!(whole, parts);
        assert_eq!(parts.clusters.len(), 3);
    }

    #[test]
    fn variances_equal_the_direct_unbiased_variance_of_absorbed_points() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let x = Array2::from_shape_fn((400, 6), |_| rng.gen_range(-3.0f32..3.0));
        let a = agg(4.0);
        let mut c = ClassClusters::new(0);
        run(&a, &mut c, &x);
        // Replay the pass to know which points each cluster absorbed.
        let mut members: Vec<Vec<usize>> = Vec::new();
        let mut means: Vec<Vec<f64>> = Vec::new();
        for (i, r) in x.rows().into_iter().enumerate() {
            let r: Vec<f64> = r.iter().map(|&v| v as f64).collect();
            let best = means
                .iter()
                .enumerate()
                .map(|(j, m)| {
                    (
                        j,
                        m.iter()
                            .zip(&r)
                            .map(|(a, b)| (a - b).powi(2))
                            .sum::<f64>()
                            .sqrt(),
                    )
                })
                .min_by(|a, b| a.1.partial_cmp(&b.1).unwrap());
            match best {
                Some((j, d)) if d < 4.0 => {
                    members[j].push(i);
                    let n = members[j].len() as f64;
                    for (m, v) in means[j].iter_mut().zip(&r) {
                        *m += (v - *m) / n;
                    }
                }
                _ => {
                    members.push(vec![i]);
                    means.push(r);
                }
            }
        }
        assert_eq!(members.len(), c.clusters.len());
        assert!(c.clusters.iter().any(|k| k.count > 5));
        for (cl, m) in c.clusters.iter().zip(&members) {
            assert_eq!(cl.count as usize, m.len());
            match cl.variance() {
                None => assert_eq!(m.len(), 1),
                Some(v) => {
                    for k in 0..6 {
                        let xs: Vec<f64> = m.iter().map(|&i| x[[i, k]] as f64).collect();
                        let mu = xs.iter().sum::<f64>() / xs.len() as f64;
                        let var = xs.iter().map(|x| (x - mu).powi(2)).sum::<f64>()
                            / (xs.len() - 1) as f64;
                        assert!((v[k] - var).abs() < 1e-9, "{} vs {}", v[k], var);
                        assert!((cl.mean[k] - mu).abs() < 1e-9);
                    }
                }
            }
        }
    }

    #[test]
    fn invalid_threshold_names_the_field() {
        let e = AggVarParams { threshold: -1.0 }.check().unwrap_err();
        assert_eq!(e.field, "threshold");
        assert_eq!(e.value, "-1");
        assert!(AggVarParams {
            threshold: f64::NAN
        }
        .check()
        .is_err());
    }

    #[test]
    fn calibration_hits_the_target_ratio() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let x = Array2::from_shape_fn((500, 4), |_| rng.gen_range(0.0f32..10.0));
        let (d, r) = calibrate_threshold(&[x.view()], 0.2).unwrap();
        assert!(d > 0.0);
        assert!((r - 0.2).abs() < 0.02, "ratio {r}");
    }
}
