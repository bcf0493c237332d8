//! `curio figure-mnist` (and `cargo xtask figure-mnist`): the paper's MNIST illustration of pseudo-rehearsal.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use curio_core::{seeded_rng, Checked, ClassClusters, Clusterer, RehearsalGenerator};
use ndarray::{Array1, Array2, Axis};
use serde::Deserialize;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FigureConfig {
    root: PathBuf,
    digits: Vec<u8>,
    target_clusters: usize,
    seed: u64,
}

/// The top two principal axes of `x` (rows centred), by power iteration with deflation.
fn pca2(x: &Array2<f64>) -> Array2<f64> {
    let cov = x.t().dot(x) / (x.nrows() as f64 - 1.0);
    let d = cov.nrows();
    let mut axes = Array2::zeros((d, 2));
    let mut c = cov.clone();
    for a in 0..2 {
        let mut v = Array1::from_iter((0..d).map(|i| 1.0 + (i % 7) as f64 * 0.1));
        for _ in 0..500 {
            let w = c.dot(&v);
            let n = w.dot(&w).sqrt();
            v = w / n;
        }
        let lambda = v.dot(&c.dot(&v));
        let outer = v
            .view()
            .insert_axis(Axis(1))
            .dot(&v.view().insert_axis(Axis(0)));
        c = c - outer * lambda;
        axes.column_mut(a).assign(&v);
    }
    axes
}

/// Run it; writes `OUT/mnist-2d.png` and `.svg`.
pub fn run(config: &Path, root: Option<PathBuf>, out: &Path) -> Result<()> {
    let text = std::fs::read_to_string(config).with_context(|| config.display().to_string())?;
    let mut cfg: FigureConfig =
        toml::from_str(&text).with_context(|| config.display().to_string())?;
    if let Some(r) = root {
        cfg.root = r;
    }
    // Before MNIST is read: digits that name no MNIST class.
    if cfg.digits.is_empty() || cfg.digits.iter().any(|&d| d > 9) {
        anyhow::bail!(
            "{}: digits = {:?}: expected one or more MNIST digits, 0 to 9",
            config.display(),
            cfg.digits
        );
    }
    let d = curio_data::mnist::load(&cfg.root, curio_data::mnist::Split::Train)?;
    let idx: Vec<usize> = (0..d.len())
        .filter(|&i| cfg.digits.contains(&d.labels[i]))
        .collect();
    let mut x = Array2::<f64>::zeros((idx.len(), d.rows * d.cols));
    for (r, &i) in idx.iter().enumerate() {
        for (c, &p) in d.image(i).iter().enumerate() {
            x[[r, c]] = p as f64 / 255.0;
        }
    }
    let mean = x.mean_axis(Axis(0)).expect("rows");
    let xc = &x - &mean;
    let z = xc.dot(&pca2(&xc)).mapv(|v| v as f32);
    let labels: Vec<usize> = idx
        .iter()
        .map(|&i| cfg.digits.iter().position(|&g| g == d.labels[i]).unwrap())
        .collect();
    let per_class: Vec<Array2<f32>> = (0..cfg.digits.len())
        .map(|c| {
            z.select(
                Axis(0),
                &(0..labels.len())
                    .filter(|&r| labels[r] == c)
                    .collect::<Vec<_>>(),
            )
        })
        .collect();
    let views: Vec<_> = per_class.iter().map(|m| m.view()).collect();
    let ratio = cfg.target_clusters as f64 / z.nrows() as f64;
    let (threshold, got) = curio_cluster::calibrate_threshold(&views, ratio)?;
    let agg = curio_cluster::AggVarParams { threshold }.check()?;
    let gauss = curio_rehearsal::GaussianParams::default().check()?;
    let mut rng = seeded_rng(cfg.seed, 0);
    let (mut orig, mut pseudo) = (Vec::new(), Vec::new());
    let mut clusters = 0;
    for (c, m) in per_class.iter().enumerate() {
        let mut cc = ClassClusters::new(c);
        agg.update(&mut cc, m.view(), &mut rng)?;
        clusters += cc.clusters.len();
        orig.extend(m.rows().into_iter().map(|r| (r[0] as f64, r[1] as f64, c)));
        let p = gauss.generate(&cc, 2, &mut rng);
        pseudo.extend(p.rows().into_iter().map(|r| (r[0] as f64, r[1] as f64, c)));
    }
    let n = z.nrows();
    println!(
        "digits {:?}: {} training images, reduced to 2-D by PCA",
        cfg.digits, n
    );
    println!(
        "Agg-Var threshold D = {threshold:.4}: {clusters} clusters ({:.3} clusters per image)",
        got
    );
    println!(
        "memory: {} floats (mean + variance per cluster) vs {} raw floats = {:.1}% ({:.1}% counting the cluster sizes)",
        clusters * 4,
        n * 2,
        100.0 * (clusters * 4) as f64 / (n * 2) as f64,
        100.0 * (clusters * 5) as f64 / (n * 2) as f64
    );
    std::fs::create_dir_all(out)?;
    let stem = out.join("mnist-2d");
    curio_eval::figures::scatter_pair(
        &stem,
        (&format!("original 2-D points ({n})"), &orig),
        (
            &format!("pseudo-exemplars from {clusters} clusters"),
            &pseudo,
        ),
        ("principal component 1", "principal component 2"),
        &cfg.digits
            .iter()
            .map(|d| format!("digit {d}"))
            .collect::<Vec<_>>(),
    )?;
    println!(
        "{}\n{}",
        stem.with_extension("png").display(),
        stem.with_extension("svg").display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn digits_that_name_no_mnist_class_are_refused_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        // Real MNIST when it is here, so that without the check the figure would be drawn
        // from no image at all.
        let root = curio_testkit::system::shared("data/mnist").unwrap_or_else(|| dir.path().into());
        for digits in ["[12]", "[]", "[3, 10]"] {
            let cfg = dir.path().join("figure.toml");
            std::fs::write(
                &cfg,
                format!(
                    "root = {:?}\ndigits = {digits}\ntarget_clusters = 5\nseed = 0\n",
                    root.display().to_string()
                ),
            )
            .unwrap();
            let e = super::run(&cfg, None, dir.path()).unwrap_err().to_string();
            assert!(
                e.contains("digits") && e.contains("0 to 9"),
                "{digits}: {e}"
            );
        }
    }
}
