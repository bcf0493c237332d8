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

impl Prepared {
    /// sha256 of what a run reads: every instance's features and class, the test features and
    /// classes, the class count. Runs are reused only while this is unchanged, whatever the
    /// feature file's name or metadata say.
    pub fn digest(&self) -> String {
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        let matrix = |h: &mut Sha256, x: &Array2<f32>| {
            h.update((x.nrows() as u64).to_le_bytes());
            h.update((x.ncols() as u64).to_le_bytes());
            for row in x.rows() {
                let bytes: Vec<u8> = row.iter().flat_map(|v| v.to_le_bytes()).collect();
                h.update(bytes);
            }
        };
        h.update((self.n_classes as u64).to_le_bytes());
        for (x, &l) in self.instances.iter().zip(&self.labels) {
            matrix(&mut h, x);
            h.update((l as u64).to_le_bytes());
        }
        matrix(&mut h, &self.test_x);
        for &l in &self.test_y {
            h.update((l as u64).to_le_bytes());
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// The folder the images of `prep` lie under, for showing them: the data set's root, or for
/// precomputed features the deepest folder that holds every image path the file names (none
/// when it names no image that exists).
pub fn image_root(cfg: &EvalConfig, prep: &Prepared) -> Option<PathBuf> {
    if let Some(d) = &cfg.dataset {
        return Some(d.root().to_path_buf());
    }
    let mut common: Option<PathBuf> = None;
    for s in prep.sources.iter().flatten() {
        let p = Path::new(s);
        if !p.is_file() {
            continue;
        }
        let dir = std::fs::canonicalize(p).ok()?.parent()?.to_path_buf();
        common = Some(match common {
            None => dir,
            Some(c) => c
                .ancestors()
                .find(|a| dir.starts_with(a))
                .unwrap_or(Path::new("/"))
                .to_path_buf(),
        });
    }
    common
}

/// The ids strategies see for one run or session: a seeded permutation of the instances, so an
/// id names an instance throughout the run but says nothing of its class or its place in the
/// data set (instances are stored class by class).
#[derive(Debug, Clone)]
pub struct CandidateIds(Vec<usize>);

impl CandidateIds {
    /// The stream of [`curio_core::seeded_rng`] the permutation is drawn from.
    pub const STREAM: u64 = 4;

    /// Ids for `n` instances, drawn from `seed`.
    pub fn new(n: usize, seed: u64) -> Self {
        use rand::seq::SliceRandom;
        let mut ids: Vec<usize> = (0..n).collect();
        ids.shuffle(&mut curio_core::seeded_rng(seed, Self::STREAM));
        Self(ids)
    }

    /// The id of instance `i`.
    pub fn of(&self, i: usize) -> usize {
        self.0[i]
    }
}

/// `m` candidates drawn uniformly without replacement from `pool` (instance indices), with
/// their features and their `ids`: the drawn instances, and the candidates in the same order.
pub fn draw_candidates<'a>(
    prep: &'a Prepared,
    pool: &[usize],
    m: usize,
    ids: &CandidateIds,
    rng: &mut dyn rand::RngCore,
) -> (Vec<usize>, Vec<Candidate<'a>>) {
    let drawn: Vec<usize> = sample(rng, pool.len(), m.min(pool.len()))
        .into_iter()
        .map(|p| pool[p])
        .collect();
    let cands = drawn
        .iter()
        .map(|&i| Candidate::new(ids.of(i), prep.instances[i].view()))
        .collect();
    (drawn, cands)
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
    /// The data set's files ([`curio_data::DatasetIndex::content_sha256`]).
    pub inputs_sha256: String,
}

impl Extraction {
    /// Index the config's data set and build its backbone (fetching weights into `cache`).
    pub fn new(cfg: &EvalConfig, cache: &Path, registry: &Registry) -> Result<Self, EvalError> {
        let index = cfg.dataset()?.load()?;
        let (section, batch_size) = cfg.backbone_section(cache)?;
        let net = registry
            .backbone(&section)
            .map_err(|e| cfg.origin.locate("[backbone]", e))?;
        let fingerprint = net.fingerprint();
        let inputs_sha256 = index.content_sha256();
        Ok(Self {
            index,
            net,
            fingerprint,
            batch_size,
            inputs_sha256,
        })
    }

    /// Check that a feature file was made by this backbone from this data set and split.
    pub fn check(&self, meta: &curio_features::FeatureMeta, path: &Path) -> Result<(), EvalError> {
        let names: Vec<String> = self.index.train.iter().map(|i| i.name.clone()).collect();
        let checks = [
            (
                "backbone",
                meta.backbone.clone(),
                self.net.name().to_string(),
            ),
            (
                "weights sha256",
                meta.weight_sha256.clone(),
                self.fingerprint.clone(),
            ),
            (
                "preprocessing",
                meta.preprocessing.to_string(),
                self.net.preprocessing().to_string(),
            ),
            ("data set", meta.dataset.clone(), self.index.name.clone()),
            ("split", meta.split.clone(), self.index.split.clone()),
            (
                "image files (sha256; an image was replaced, added or removed since)",
                meta.inputs_sha256.clone(),
                self.inputs_sha256.clone(),
            ),
        ];
        let instances = |v: &[String]| format!("{} training instances", v.len());
        let checks = checks.into_iter().chain((meta.instances != names).then(|| {
            (
                "instances",
                instances(&meta.instances),
                instances(&names) + " (or other names)",
            )
        }));
        for (what, theirs, ours) in checks {
            if theirs != ours {
                return Err(EvalError::Other(format!(
                    "{}: made with {what} `{theirs}`, but the config gives `{ours}`; re-create it with `curio extract --config ...`",
                    path.display()
                )));
            }
        }
        Ok(())
    }

    /// The extraction job.
    pub fn job(&self) -> curio_features::Job<'_> {
        curio_features::Job {
            index: &self.index,
            extractor: self.net.as_ref(),
            weight_sha256: &self.fingerprint,
            inputs_sha256: self.inputs_sha256.clone(),
        }
    }
}

/// How [`prepare_with`] obtains the features.
#[derive(Debug, Clone, Default)]
pub struct PrepareOptions {
    /// Show progress (the index summary, an extraction progress bar).
    pub progress: bool,
    /// Skip (and list) unreadable images instead of failing.
    pub skip_unreadable: bool,
    /// Use this feature file (from `curio extract`) instead of the cache, after checking that it
    /// was made for this config: backbone, weights, preprocessing, data set, split, instances.
    pub features: Option<PathBuf>,
    /// Stop the extraction between chunks once this is set (see `ExtractOptions::stop`).
    pub stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

/// Load the data set, obtain the backbone's weights and the (cached) features.
pub fn prepare(
    cfg: &EvalConfig,
    cache: &Path,
    registry: &Registry,
    progress: bool,
) -> Result<Prepared, EvalError> {
    prepare_with(
        cfg,
        cache,
        registry,
        &PrepareOptions {
            progress,
            ..Default::default()
        },
    )
}

/// [`prepare`] with every option.
pub fn prepare_with(
    cfg: &EvalConfig,
    cache: &Path,
    registry: &Registry,
    opts: &PrepareOptions,
) -> Result<Prepared, EvalError> {
    cfg.check_components(registry)?;
    let (file, path) = features_file(cfg, cache, registry, opts)?;
    Ok(Prepared::from_features(&file, Some(path)))
}

/// The config's feature file and its path: `opts.features` after checking that it was made
/// for this config, else the cache's (extracting what is missing). The learner and strategies
/// are not built here ([`prepare_with`] builds them first).
pub fn features_file(
    cfg: &EvalConfig,
    cache: &Path,
    registry: &Registry,
    opts: &PrepareOptions,
) -> Result<(curio_features::FeatureFile, PathBuf), EvalError> {
    if let Some(f) = &opts.features {
        if !f.is_file() {
            return Err(EvalError::Other(format!(
                "{}: not found (the --features file)",
                f.display()
            )));
        }
    }
    if cfg.precomputed() {
        let path = precomputed_path(cfg, opts)?;
        let file = curio_features::external::read(&path)?;
        if opts.progress {
            eprintln!(
                "{}: {} rows of {} features made elsewhere, {} classes, {} training instances",
                path.display(),
                file.features.nrows(),
                file.meta.dim,
                file.meta.classes.len(),
                file.meta.instances.len()
            );
        }
        return Ok((file, path));
    }
    let ex = Extraction::new(cfg, cache, registry)?;
    if opts.progress {
        eprintln!("{}", ex.index.summary());
    }
    if let Some(path) = &opts.features {
        let file = curio_features::load(path)?;
        ex.check(&file.meta, path)?;
        return Ok((file, path.clone()));
    }
    let xo = curio_features::ExtractOptions {
        batch_size: ex.batch_size,
        progress: opts.progress,
        skip_unreadable: opts.skip_unreadable,
        stop: opts.stop.clone(),
        ..Default::default()
    };
    Ok(curio_features::cached(&ex.job(), cache, &xo)?)
}

/// The features file of a `precomputed` config: `--features`, else `file` in [backbone].
fn precomputed_path(cfg: &EvalConfig, opts: &PrepareOptions) -> Result<PathBuf, EvalError> {
    let path = opts.features.clone().or_else(|| cfg.precomputed_file()).ok_or_else(|| {
        cfg.origin.error(
            "the backbone is `precomputed` but no features file is given: pass --features FILE (or features=... from Python), or set `file` in [backbone]".into(),
        )
    })?;
    if !path.is_file() {
        return Err(cfg.origin.error(format!(
            "{}: the precomputed features file is not there",
            path.display()
        )));
    }
    Ok(path)
}

/// The prepared features if they are in the cache already, without extracting anything
/// (the backbone's weights are fetched if missing, to know the cache key).
pub fn prepare_cached(
    cfg: &EvalConfig,
    cache: &Path,
    registry: &Registry,
) -> Result<Option<Prepared>, EvalError> {
    cfg.check_components(registry)?;
    if cfg.precomputed() {
        let path = precomputed_path(cfg, &PrepareOptions::default())?;
        let file = curio_features::external::read(&path)?;
        return Ok(Some(Prepared::from_features(&file, Some(path))));
    }
    let ex = Extraction::new(cfg, cache, registry)?;
    let path = ex.job().cache_path(cache);
    if !(path.is_file() && curio_features::sidecar(&path).is_file()) {
        return Ok(None);
    }
    let file = curio_features::load(&path)?;
    Ok(Some(Prepared::from_features(&file, Some(path))))
}

#[cfg(test)]
mod tests {
    use super::*;
    use curio_core::{FeatureExtractor, Preprocessing};

    /// Mean red, green and blue of each image.
    struct MeanColour(Preprocessing);
    impl FeatureExtractor for MeanColour {
        fn name(&self) -> &str {
            "mean-colour"
        }
        fn dim(&self) -> usize {
            3
        }
        fn preprocessing(&self) -> &Preprocessing {
            &self.0
        }
        fn extract(&self, images: &[image::RgbImage]) -> curio_core::Result<Array2<f32>> {
            Ok(Array2::from_shape_fn((images.len(), 3), |(i, c)| {
                let img = &images[i];
                img.pixels().map(|p| p[c] as f32).sum::<f32>() / img.pixels().len() as f32
            }))
        }
    }

    #[test]
    fn a_feature_file_must_match_the_config() {
        let dir = tempfile::tempdir().unwrap();
        for (c, o) in [("cup", "cup1"), ("dog", "dog1")] {
            let d = dir.path().join("data").join(c).join(o);
            std::fs::create_dir_all(&d).unwrap();
            for v in 0..8u8 {
                image::RgbImage::from_pixel(2, 2, image::Rgb([v * 20, 7, 9]))
                    .save(d.join(format!("{o}-{v}.png")))
                    .unwrap();
            }
        }
        let spec = curio_data::DatasetSpec::Eth80 {
            root: dir.path().join("data"),
            split: Default::default(),
        };
        let pre = Preprocessing {
            input_size: 2,
            resize_shorter: None,
            mean: [0.0; 3],
            std: [1.0; 3],
            scale: 1.0,
        };
        let index = spec.load().unwrap();
        let ex = Extraction {
            inputs_sha256: index.content_sha256(),
            index,
            net: Box::new(MeanColour(pre)),
            fingerprint: "abc".into(),
            batch_size: 4,
        };
        let path = dir.path().join("f.safetensors");
        let opts = curio_features::ExtractOptions {
            progress: false,
            ..Default::default()
        };
        let file = curio_features::extract(&ex.job(), &path, &opts).unwrap();
        ex.check(&file.meta, &path).unwrap();
        let mut other = file.meta.clone();
        other.weight_sha256 = "def".into();
        let e = ex.check(&other, &path).unwrap_err().to_string();
        assert!(
            e.contains("f.safetensors") && e.contains("`def`") && e.contains("`abc`"),
            "{e}"
        );
        let mut other = file.meta.clone();
        other.split = "every 3rd view".into();
        let e = ex.check(&other, &path).unwrap_err().to_string();
        assert!(e.contains("split") && e.contains("every 3rd view"), "{e}");
        let mut other = file.meta.clone();
        other.preprocessing.input_size = 3;
        let e = ex.check(&other, &path).unwrap_err().to_string();
        assert!(
            e.contains("preprocessing `3 px (resized straight), pixels x 1, minus mean [0.0, 0.0, 0.0], over std [1.0, 1.0, 1.0]`")
                && e.contains("`2 px") && !e.contains("Preprocessing {"),
            "{e}"
        );
        let mut other = file.meta.clone();
        other.instances.pop();
        let e = ex.check(&other, &path).unwrap_err().to_string();
        assert!(e.contains("instances"), "{e}");
        // The same file given after an image was replaced at its path: refused.
        let img = dir.path().join("data/cup/cup1/cup1-3.png");
        assert!(img.is_file());
        image::RgbImage::from_pixel(2, 2, image::Rgb([9, 9, 9]))
            .save(&img)
            .unwrap();
        let ex = Extraction {
            inputs_sha256: ex.index.content_sha256(),
            ..ex
        };
        let e = ex.check(&file.meta, &path).unwrap_err().to_string();
        assert!(e.contains("image files") && e.contains("replaced"), "{e}");
    }
}
