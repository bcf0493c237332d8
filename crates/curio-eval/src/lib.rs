//! Curio's evaluation (SPEC sections 7-8): the curiosity-driven protocol run for every strategy
//! and seed, in parallel and resumably, with the paper's metrics, results files, figures and a
//! markdown report.
//!
//! One increment: sample m candidate instances from the unlabeled pool, let the strategy choose
//! k of them, give the learner their true labels, return the others to the pool, then measure
//! accuracy on the fixed test set and count the classes learned.
#![deny(missing_docs)]

pub mod config;
pub mod figures;
pub mod report;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use curio_core::{seeded_rng, Candidate, QueryStrategy};
use curio_learner::Labeled;
use curio_registry::{Component, LearnerConfig, Registry};
use ndarray::Array2;
use rand::seq::index::sample;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use thiserror::Error;

pub use config::{EvalConfig, ProtocolConfig, StrategyConfig};

/// Errors of an evaluation; each names the file, section or run involved.
#[derive(Debug, Error)]
pub enum EvalError {
    /// The config file is unreadable or invalid.
    #[error("{path}: {message}")]
    Config {
        /// The config file.
        path: PathBuf,
        /// What is wrong, naming the key.
        message: String,
    },
    /// The data set could not be indexed.
    #[error(transparent)]
    Data(#[from] curio_data::DataError),
    /// Feature extraction failed.
    #[error(transparent)]
    Features(#[from] curio_features::FeatureError),
    /// A component could not be built.
    #[error(transparent)]
    Registry(#[from] curio_registry::RegistryError),
    /// Learning failed.
    #[error("run {run}: {source}")]
    Learn {
        /// Which run.
        run: String,
        /// The cause.
        source: curio_core::CurioError,
    },
    /// Writing results failed.
    #[error("{path}: {message}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The cause.
        message: String,
    },
    /// Anything else.
    #[error("{0}")]
    Other(String),
}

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
        .map(|&p| Candidate {
            id: pool[p],
            features: prep.instances[pool[p]].view(),
        })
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
    let ex = Extraction::new(cfg, cache, registry)?;
    let opts = curio_features::ExtractOptions {
        batch_size: ex.batch_size,
        progress,
        ..Default::default()
    };
    let (file, path) = curio_features::cached(&ex.job(), cache, &opts)?;
    Ok(Prepared::from_features(&file, Some(path)))
}

/// One increment of one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IncrementRecord {
    /// 1-based increment number.
    pub increment: usize,
    /// Test accuracy after learning it.
    pub accuracy: f64,
    /// Distinct classes learned so far.
    pub classes_learned: usize,
    /// The strategy had no information and chose at random.
    pub fallback: bool,
    /// Names of the instances asked about.
    pub asked: Vec<String>,
}

/// One run: one strategy, one seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    /// Strategy display name.
    pub strategy: String,
    /// Seed.
    pub seed: u64,
    /// Fingerprint of everything that determines the run (for resuming).
    pub fingerprint: String,
    /// Per increment.
    pub increments: Vec<IncrementRecord>,
    /// Mean accuracy over the reported increments.
    pub average_incremental_accuracy: f64,
    /// First increment at which every class of the data set had been learned.
    pub all_classes_at: Option<usize>,
    /// Increments whose choice fell back to random.
    pub fallback_increments: usize,
    /// Wall time of the run.
    pub seconds: f64,
}

/// Run the protocol once.
#[allow(clippy::too_many_arguments)]
pub fn run_protocol(
    prep: &Prepared,
    learner_cfg: &LearnerConfig,
    strategy: &dyn QueryStrategy,
    name: &str,
    protocol: &ProtocolConfig,
    seed: u64,
    registry: &Registry,
    fingerprint: String,
) -> Result<RunRecord, EvalError> {
    let start = Instant::now();
    let run = format!("{name} seed {seed}");
    let learn_err = |source| EvalError::Learn {
        run: run.clone(),
        source,
    };
    let mut learner = registry.learner(learner_cfg)?;
    let mut pool_rng = seeded_rng(seed, 1);
    let mut learn_rng = seeded_rng(seed, 2);
    let mut ask_rng = seeded_rng(seed, 3);
    let mut pool: Vec<usize> = (0..prep.instances.len()).collect();
    let mut seen = vec![false; prep.n_classes.max(1)];
    let mut records = Vec::new();
    let mut all_at = None;
    for inc in 1..=protocol.increments {
        if pool.is_empty() {
            break;
        }
        let cands = draw_candidates(prep, &pool, protocol.candidates, &mut pool_rng);
        let ids: Vec<usize> = cands.iter().map(|c| c.id).collect();
        let sel = strategy
            .select(&learner, &cands, protocol.ask, &mut ask_rng)
            .map_err(learn_err)?;
        let chosen: Vec<usize> = sel.chosen.iter().map(|&c| ids[c]).collect();
        let batch: Vec<Labeled> = chosen
            .iter()
            .map(|&i| Labeled {
                features: prep.instances[i].view(),
                label: prep.labels[i],
            })
            .collect();
        learner
            .learn_increment(&batch, &mut learn_rng)
            .map_err(learn_err)?;
        pool.retain(|p| !chosen.contains(p));
        for &i in &chosen {
            if prep.labels[i] < seen.len() {
                seen[prep.labels[i]] = true;
            }
        }
        let learned = seen.iter().filter(|&&s| s).count();
        if all_at.is_none() && learned == prep.n_classes {
            all_at = Some(inc);
        }
        let accuracy = learner
            .accuracy(prep.test_x.view(), &prep.test_y)
            .map_err(learn_err)?;
        records.push(IncrementRecord {
            increment: inc,
            accuracy,
            classes_learned: learned,
            fallback: sel.fallback,
            asked: chosen.iter().map(|&i| prep.names[i].clone()).collect(),
        });
    }
    let reported = protocol
        .report_first
        .unwrap_or(records.len())
        .min(records.len())
        .max(1);
    let aia = records
        .iter()
        .take(reported)
        .map(|r| r.accuracy)
        .sum::<f64>()
        / reported as f64;
    Ok(RunRecord {
        strategy: name.to_string(),
        seed,
        fingerprint,
        fallback_increments: records.iter().filter(|r| r.fallback).count(),
        increments: records,
        average_incremental_accuracy: aia,
        all_classes_at: all_at,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Mean and standard deviation (population, over seeds) per strategy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StrategySummary {
    /// Strategy display name.
    pub strategy: String,
    /// Runs (seeds).
    pub runs: usize,
    /// Per reported increment: mean accuracy.
    pub accuracy_mean: Vec<f64>,
    /// Per reported increment: standard deviation of accuracy.
    pub accuracy_std: Vec<f64>,
    /// Per reported increment: mean classes learned.
    pub classes_mean: Vec<f64>,
    /// Per reported increment: standard deviation of classes learned.
    pub classes_std: Vec<f64>,
    /// Mean average incremental accuracy.
    pub aia_mean: f64,
    /// Its standard deviation.
    pub aia_std: f64,
    /// Mean increment at which all classes were learned (over the runs that got there).
    pub all_classes_mean: Option<f64>,
    /// Its standard deviation.
    pub all_classes_std: Option<f64>,
    /// Runs that learned every class within the increments.
    pub all_classes_reached: usize,
    /// Increments, over all runs, that fell back to random.
    pub fallback_increments: usize,
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    (
        m,
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n).sqrt(),
    )
}

/// Summarise the runs of each strategy (in the order given), over the first `report` increments.
pub fn summarise(
    runs: &[RunRecord],
    order: &[String],
    report: Option<usize>,
) -> Vec<StrategySummary> {
    order
        .iter()
        .map(|name| {
            let rs: Vec<&RunRecord> = runs.iter().filter(|r| &r.strategy == name).collect();
            let len = rs.iter().map(|r| r.increments.len()).min().unwrap_or(0);
            let len = report.unwrap_or(len).min(len);
            let col = |f: &dyn Fn(&IncrementRecord) -> f64| -> (Vec<f64>, Vec<f64>) {
                (0..len)
                    .map(|i| mean_std(&rs.iter().map(|r| f(&r.increments[i])).collect::<Vec<_>>()))
                    .unzip()
            };
            let (am, asd) = col(&|r| r.accuracy);
            let (cm, csd) = col(&|r| r.classes_learned as f64);
            let (aia_mean, aia_std) = mean_std(
                &rs.iter()
                    .map(|r| r.average_incremental_accuracy)
                    .collect::<Vec<_>>(),
            );
            let reached: Vec<f64> = rs
                .iter()
                .filter_map(|r| r.all_classes_at.map(|a| a as f64))
                .collect();
            let (acm, acs) = mean_std(&reached);
            StrategySummary {
                strategy: name.clone(),
                runs: rs.len(),
                accuracy_mean: am,
                accuracy_std: asd,
                classes_mean: cm,
                classes_std: csd,
                aia_mean,
                aia_std,
                all_classes_mean: (!reached.is_empty()).then_some(acm),
                all_classes_std: (!reached.is_empty()).then_some(acs),
                all_classes_reached: reached.len(),
                fallback_increments: rs.iter().map(|r| r.fallback_increments).sum(),
            }
        })
        .collect()
}

/// Write `bytes` to `path` atomically (temporary file in the same directory, then rename).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    let werr = |m: String| EvalError::Write {
        path: path.to_path_buf(),
        message: m,
    };
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| werr(e.to_string()))?;
    let mut tmp = tempfile::Builder::new()
        .prefix(".tmp")
        .tempfile_in(dir)
        .map_err(|e| werr(e.to_string()))?;
    tmp.write_all(bytes).map_err(|e| werr(e.to_string()))?;
    tmp.persist(path).map_err(|e| werr(e.error.to_string()))?;
    Ok(())
}

/// Everything an evaluation writes to `results.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Results {
    /// The exact config that ran (after `--root` and calibration).
    pub config: EvalConfig,
    /// Curio's version.
    pub curio_version: String,
    /// Feature file and its metadata.
    pub features: Option<(PathBuf, curio_features::FeatureMeta)>,
    /// The calibrated threshold and the memory ratio it gave, if calibration ran.
    pub calibration: Option<(f64, f64)>,
    /// Every run.
    pub runs: Vec<RunRecord>,
    /// Per strategy.
    pub summaries: Vec<StrategySummary>,
}

/// Options of [`evaluate`].
#[derive(Debug, Clone, Default)]
pub struct EvalOptions {
    /// Test hook: stop after this many newly computed runs (as if interrupted).
    pub stop_after_runs: Option<usize>,
    /// Print a line per finished run.
    pub verbose: bool,
}

fn fingerprint(cfg: &EvalConfig, prep: &Prepared, strategy: &Component, seed: u64) -> String {
    let mut h = Sha256::new();
    h.update(env!("CARGO_PKG_VERSION"));
    h.update(serde_json::to_string(&cfg.learner).unwrap_or_default());
    h.update(serde_json::to_string(&cfg.protocol.candidates).unwrap_or_default());
    h.update(
        serde_json::to_string(&(cfg.protocol.ask, cfg.protocol.increments)).unwrap_or_default(),
    );
    h.update(serde_json::to_string(strategy).unwrap_or_default());
    h.update(seed.to_le_bytes());
    if let Some((_, meta)) = &prep.features {
        h.update(&meta.weight_sha256);
        h.update(&meta.backbone);
        h.update(serde_json::to_string(&meta.sources).unwrap_or_default());
    }
    h.update((prep.instances.len() as u64).to_le_bytes());
    h.finalize()
        .iter()
        .take(12)
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn slug(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// Calibrate the Agg-Var threshold when the config asks for it; returns (D, ratio).
pub fn calibrate(cfg: &mut EvalConfig, prep: &Prepared) -> Result<Option<(f64, f64)>, EvalError> {
    let Some(cal) = &cfg.calibrate else {
        return Ok(None);
    };
    if cfg.learner.clusterer.kind != "agg-var" {
        return Err(EvalError::Other(
            "calibrate needs learner.clusterer.kind = \"agg-var\"".into(),
        ));
    }
    let n = cal.instances.min(prep.instances.len());
    let views: Vec<_> = prep.instances[..n].iter().map(|x| x.view()).collect();
    let (d, r) = curio_cluster::calibrate_threshold(&views, cal.memory_ratio)
        .map_err(|e| EvalError::Other(format!("calibrate: {e}")))?;
    cfg.learner
        .clusterer
        .params
        .insert("threshold".into(), toml::Value::Float(d));
    Ok(Some((d, r)))
}

/// Run every strategy x seed (in parallel; finished runs in `out/runs/` are reused), then write
/// `results.json`, `results.csv`, `report.md` and the figures under `out`.
pub fn evaluate(
    cfg: &EvalConfig,
    prep: &Prepared,
    out: &Path,
    registry: &Registry,
    opts: &EvalOptions,
) -> Result<Results, EvalError> {
    let mut cfg = cfg.clone();
    let calibration = calibrate(&mut cfg, prep)?;
    let runs_dir = out.join("runs");
    let strategies: Vec<(String, Box<dyn QueryStrategy>, &StrategyConfig)> = cfg
        .strategies
        .iter()
        .map(|s| Ok((s.display(), registry.query(&s.component)?, s)))
        .collect::<Result<_, EvalError>>()?;
    let jobs: Vec<(usize, u64)> = (0..strategies.len())
        .flat_map(|s| cfg.protocol.seeds.iter().map(move |&seed| (s, seed)))
        .collect();
    let computed = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<Result<RunRecord, EvalError>> = jobs
        .par_iter()
        .map(|&(s, seed)| {
            let (name, strat, sc) = &strategies[s];
            let fp = fingerprint(&cfg, prep, &sc.component, seed);
            let path = runs_dir.join(format!("{}-seed{seed}.json", slug(name)));
            if let Ok(text) = std::fs::read_to_string(&path) {
                if let Ok(r) = serde_json::from_str::<RunRecord>(&text) {
                    if r.fingerprint == fp {
                        return Ok(r);
                    }
                }
            }
            if let Some(limit) = opts.stop_after_runs {
                if computed.fetch_add(1, std::sync::atomic::Ordering::SeqCst) >= limit {
                    return Err(EvalError::Other("stopped by the test hook".into()));
                }
            }
            let r = run_protocol(prep, &cfg.learner, strat.as_ref(), name, &cfg.protocol, seed, registry, fp)?;
            write_atomic(&path, serde_json::to_string_pretty(&r).expect("json").as_bytes())?;
            if opts.verbose {
                eprintln!(
                    "  {name} seed {seed}: average incremental accuracy {:.4}, all classes at {}, {:.1}s",
                    r.average_incremental_accuracy,
                    r.all_classes_at.map_or("-".to_string(), |a| a.to_string()),
                    r.seconds
                );
            }
            Ok(r)
        })
        .collect();
    let runs: Vec<RunRecord> = results.into_iter().collect::<Result<_, _>>()?;
    let order: Vec<String> = strategies.iter().map(|s| s.0.clone()).collect();
    let summaries = summarise(&runs, &order, cfg.protocol.report_first);
    let res = Results {
        config: cfg,
        curio_version: env!("CARGO_PKG_VERSION").into(),
        features: prep.features.clone(),
        calibration,
        runs,
        summaries,
    };
    write_atomic(
        &out.join("results.json"),
        serde_json::to_string_pretty(&res).expect("json").as_bytes(),
    )?;
    write_atomic(&out.join("results.csv"), report::csv(&res).as_bytes())?;
    figures::figure3(&res, &out.join("fig3"))?;
    write_atomic(&out.join("report.md"), report::markdown(&res).as_bytes())?;
    Ok(res)
}
