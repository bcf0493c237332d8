//! Whitening: the map under which the (shrunk) Mahalanobis distance is a sum of squares.

use linfa_linalg::cholesky::CholeskyInplace;
use linfa_linalg::triangular::{SolveTriangularInplace, UPLO};
use ndarray::Array2;

/// `Σ_r f(x[r, k])` for every column k, the rows added in order (as a column's own sum adds
/// them), but reading the matrix row by row.
pub(crate) fn column_sums(x: &Array2<f64>, f: impl Fn(f64) -> f64) -> Vec<f64> {
    let mut s = vec![0.0; x.ncols()];
    for row in x.rows() {
        s.iter_mut().zip(row).for_each(|(a, &v)| *a += f(v));
    }
    s
}

/// Maps vectors so that the (shrunk) Mahalanobis distance becomes a sum of squares.
#[derive(Debug, Clone)]
pub(crate) enum Whitening {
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
    pub(crate) fn fit(m2: &[f64], u: &Array2<f64>, dof: f64, shrinkage: f64, full: bool) -> Self {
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
    pub(crate) fn diagonal(m2: &[f64], between: &[f64], dof: f64, shrinkage: f64) -> Self {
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
    pub(crate) fn apply(&self, x: &Array2<f64>) -> Array2<f64> {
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
    pub(crate) fn dist2<'a>(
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

#[cfg(test)]
mod tests {
    use crate::fixtures::*;
    use crate::*;

    use ndarray::Array2;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn full_covariance_by_woodbury_equals_the_dense_solve() {
        use linfa_linalg::cholesky::SolveCInplace;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        // 6 clusters in 8 dimensions: fewer clusters than dimensions, so the low-rank path runs.
        let mem = memory_at(
            &mut rng,
            8,
            &[
                &[(0.0, 0.0), (1.0, 0.5), (0.5, 2.0)],
                &[(4.0, 0.0), (3.0, 1.0), (5.0, 1.5)],
            ],
        );
        let p = NoveltyParams {
            covariance: Covariance::Full,
            normalize: false,
            shrinkage: 0.2,
            ..Default::default()
        };
        let m = NoveltyModel::fit(&mem, &p).unwrap();
        // The dense covariance: (1 - a) S / (N - K) + a tr(S) / ((N - K) d) I.
        let d = 8;
        let (mut s, mut means) = (Array2::<f64>::zeros((d, d)), Vec::new());
        for class in &mem.classes {
            let n: f64 = class.represented() as f64;
            let mu: Vec<f64> = (0..d)
                .map(|k| {
                    class
                        .clusters
                        .iter()
                        .map(|c| c.count as f64 * c.mean[k])
                        .sum::<f64>()
                        / n
                })
                .collect();
            for c in &class.clusters {
                for a in 0..d {
                    s[[a, a]] += c.m2[a];
                    for b in 0..d {
                        s[[a, b]] += c.count as f64 * (c.mean[a] - mu[a]) * (c.mean[b] - mu[b]);
                    }
                }
            }
            means.push(mu);
        }
        let dof = (mem.represented() - 2) as f64;
        let tr: f64 = (0..d).map(|k| s[[k, k]]).sum();
        let mut cov = s * (0.8 / dof);
        for k in 0..d {
            cov[[k, k]] += 0.2 * tr / dof / d as f64;
        }
        let x = [2.0, 3.0, -1.0, 0.5, 0.0, 1.0, 2.0, 10.5];
        let want = means
            .iter()
            .map(|mu| {
                let r: Vec<f64> = x.iter().zip(mu).map(|(a, b)| a - b).collect();
                let mut y = ndarray::Array2::from_shape_vec((d, 1), r.clone()).unwrap();
                cov.clone().solvec_inplace(&mut y).unwrap();
                r.iter().zip(y.iter()).map(|(a, b)| a * b).sum::<f64>() / d as f64
            })
            .fold(f64::INFINITY, f64::min);
        let got = m.score(&m.point(&x), Exclude::Nothing).unwrap();
        assert!((got - want).abs() < 1e-9 * want.max(1.0), "{got} vs {want}");
    }
}
