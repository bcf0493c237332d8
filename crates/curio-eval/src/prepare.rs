//! From a config to the protocol's input: the data set indexed, the backbone built, the
//! (cached) features grouped into instances and a test set, and candidates drawn from a pool.

use std::path::{Path, PathBuf};

use curio_core::Candidate;
use curio_registry::Registry;
use ndarray::Array2;
use rand::seq::index::sample;

use crate::{EvalConfig, EvalError};

/// The features of a data set in the shape the protocol needs.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// One matrix per training instance.
    pub instances: Vec<Array2<f32>>,
    /// Class of each instance.
    pub labels: Vec<usize>,
    /// Name of each instance.
    pub names: Vec<String>,
    /// Source images of each instance (paths, or `file#index`).
    pub sources: Vec<Vec<String>>,
    /// Test features.
    pub test_x: Array2<f32>,
    /// Test labels.
    pub test_y: Vec<usize>,
    /// Number of classes in the data set.
    pub n_classes: usize,
    /// Where the features came from, and their metadata.
    pub features: Option<(PathBuf, curio_features::FeatureMeta)>,
}

impl Prepared {
    /// Group a feature file's rows into instances and the test set.
    pub fn from_features(f: &curio_features::FeatureFile, path: Option<PathBuf>) -> Self {
        let n_inst = f.meta.instances.len();
        let mut rows: Vec<Vec<usize>> = vec![Vec::new(); n_inst];
        let mut labels = vec![0usize; n_inst];
        let mut test = Vec::new();
        for (r, &i) in f.instance.iter().enumerate() {
            if i < 0 {
                test.push(r);
            } else {
                rows[i as usize].push(r);
                labels[i as usize] = f.labels[r] as usize;
            }
        }
        let keep: Vec<usize> = (0..n_inst).filter(|&i| !rows[i].is_empty()).collect();
        Prepared {
            instances: keep.iter().map(|&i| f.rows(&rows[i])).collect(),
            labels: keep.iter().map(|&i| labels[i]).collect(),
            names: keep.iter().map(|&i| f.meta.instances[i].clone()).collect(),
            sources: keep
                .iter()
                .map(|&i| rows[i].iter().map(|&r| f.meta.sources[r].clone()).collect())
                .collect(),
            test_x: f.rows(&test),
            test_y: test.iter().map(|&r| f.labels[r] as usize).collect(),
            n_classes: f.meta.classes.len(),
            features: path.map(|p| (p, f.meta.clone())),
        }
    }
}

/// `m` candidates drawn uniformly without replacement from `pool`, with their features.
pub fn draw_candidates<'a>(
    prep: &'a Prepared,
    pool: &[usize],
    m: usize,
    rng: &mut dyn rand::RngCore,
) -> Vec<Candidate<'a>> {
    let picks = sample(rng, pool.len(), m.min(pool.len())).into_vec();
    picks
        .iter()
        .map(|&p| Candidate::new(pool[p], prep.instances[pool[p]].view()))
        .collect()
}

/// A data set index and the backbone that will read it, as a config describes them.
pub struct Extraction {
    /// The data set.
    pub index: curio_data::DatasetIndex,
    /// The backbone, built through the registry.
    pub net: Box<dyn curio_core::FeatureExtractor>,
    /// The backbone's weight fingerprint.
    pub fingerprint: String,
    /// Images per forward pass.
    pub batch_size: usize,
}

impl Extraction {
    /// Index the config's data set and build its backbone (fetching weights into `cache`).
    pub fn new(cfg: &EvalConfig, cache: &Path, registry: &Registry) -> Result<Self, EvalError> {
        let index = cfg.dataset.load()?;
        let (section, batch_size) = cfg.backbone_section(cache)?;
        let net = registry.backbone(&section)?;
        let fingerprint = net.fingerprint();
        Ok(Self {
            index,
            net,
            fingerprint,
            batch_size,
        })
    }

    /// The extraction job.
    pub fn job(&self) -> curio_features::Job<'_> {
        curio_features::Job {
            index: &self.index,
            extractor: self.net.as_ref(),
            weight_sha256: &self.fingerprint,
        }
    }
}

/// Load the data set, obtain the backbone's weights and the (cached) features.
pub fn prepare(
    cfg: &EvalConfig,
    cache: &Path,
    registry: &Registry,
    progress: bool,
) -> Result<Prepared, EvalError> {
    cfg.check_components(registry)?;
    let ex = Extraction::new(cfg, cache, registry)?;
    if progress {
        eprintln!("{}", ex.index.summary());
    }
    let opts = curio_features::ExtractOptions {
        batch_size: ex.batch_size,
        progress,
        ..Default::default()
    };
    let (file, path) = curio_features::cached(&ex.job(), cache, &opts)?;
    Ok(Prepared::from_features(&file, Some(path)))
}
