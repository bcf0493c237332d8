//! The moment algebra of clusters: a group's mean and scatter with some clusters taken out.

/// The mean and scatter of a group of `n` values (mean `mean`, sum of squared deviations
/// `scatter`) once the clusters `out` (count, mean, sum of squared deviations) are taken out.
pub(crate) fn moments_without(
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
