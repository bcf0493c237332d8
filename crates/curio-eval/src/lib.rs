//! Curio's evaluation (SPEC sections 7-8): the curiosity-driven protocol run for every strategy
//! and seed, in parallel and resumably, with the paper's metrics, results files, figures and a
//! markdown report.
//!
//! One increment: sample m candidate instances from the unlabeled pool, let the strategy choose
//! k of them, give the learner their true labels, return the others to the pool, then measure
//! accuracy on the fixed test set and count the classes learned.
#![deny(missing_docs)]

mod calibration;
pub mod config;
pub mod figures;
mod prepare;
mod protocol;
pub mod report;
mod resume;
mod round;
pub mod stats;
mod summary;
pub mod sweep;

use std::path::{Path, PathBuf};

use curio_registry::Registry;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use calibration::{calibrate, Calibration};
pub use config::{EvalConfig, ProtocolConfig, StrategyConfig};
pub use prepare::{
    draw_candidates, features_file, image_root, prepare, prepare_cached, prepare_with,
    CandidateIds, Extraction, PrepareOptions, Prepared,
};
pub use protocol::{run_protocol, IncrementRecord, RunRecord};
pub use round::{choose, Round};
pub use stats::{between, paired_t, Between, Comparison, PairedDifference};
pub use summary::{strategy_label, summarise, Discovery, StrategySummary};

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
    /// Stopped on request (Ctrl-C, SIGTERM) before every run finished; the finished runs are
    /// on disk and the same command resumes.
    #[error("interrupted: {finished} of {total} runs finished; run the same command to resume")]
    Interrupted {
        /// Runs finished (computed or reused).
        finished: usize,
        /// Runs in the evaluation.
        total: usize,
    },
    /// A merge found runs that were never computed (e.g. a cluster task failed).
    #[error("{} of {total} runs are missing: {}", missing.len(), missing.join(", "))]
    Missing {
        /// The missing runs, as `strategy seed N`.
        missing: Vec<String>,
        /// Runs in the evaluation.
        total: usize,
    },
    /// Anything else.
    #[error("{0}")]
    Other(String),
}

/// [`curio_core::write_atomic`], its error naming `path` as an [`EvalError::Write`].
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    curio_core::write_atomic(path, bytes).map_err(|e| EvalError::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// This process's peak resident memory in bytes (Linux: `VmHWM` in /proc/self/status).
pub fn peak_memory_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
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
    /// The calibrated threshold, the memory ratio it gave and the sample it used, if
    /// calibration ran.
    pub calibration: Option<Calibration>,
    /// Every run.
    pub runs: Vec<RunRecord>,
    /// Per strategy.
    pub summaries: Vec<StrategySummary>,
    /// Every strategy against the baseline, seed by seed (paired t, 95%).
    #[serde(default)]
    pub comparisons: Vec<Comparison>,
    /// The kernels the runs were computed with, each once, in run order (more than one when
    /// runs came from other CPUs or settings: then they are not bit-identical to a local run).
    #[serde(default)]
    pub kernels: Vec<String>,
}

/// Options of [`evaluate`].
#[derive(Clone, Default)]
pub struct EvalOptions {
    /// Test hook: stop after this many newly computed runs (as if interrupted).
    pub stop_after_runs: Option<usize>,
    /// Report progress on stderr: a progress bar on a terminal, a line per finished run otherwise.
    pub verbose: bool,
    /// When this becomes true (e.g. set by a Ctrl-C handler), no new run starts; runs already
    /// started finish and are written, and the evaluation returns [`EvalError::Interrupted`].
    pub stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
    /// Where progress lines and warnings go instead of stderr (e.g. a test collecting them).
    pub log: Option<Log>,
}

/// A sink for an evaluation's progress lines and warnings.
pub type Log = std::sync::Arc<dyn Fn(&str) + Send + Sync>;

impl EvalOptions {
    /// Say `line`: to the log if there is one, else to stderr when verbose.
    fn say(&self, line: &str) {
        match &self.log {
            Some(log) => log(line),
            None if self.verbose => eprintln!("{line}"),
            None => {}
        }
    }
}

/// Which runs an evaluation computes (finished runs on disk are always reused).
#[derive(Debug, Clone, Copy, Default)]
pub enum Select<'a> {
    /// Every strategy x seed; results, report and figures are written.
    #[default]
    All,
    /// Only these (strategy index, seed) runs, e.g. one cluster task's share; only their run
    /// files are written.
    Only(&'a [(usize, u64)]),
    /// None: every run must be on disk already ([`EvalError::Missing`] lists those that are
    /// not); results, report and figures are written. A cluster's merge step.
    Nothing,
}

/// One run of an evaluation, as planned before any is computed.
struct Job {
    /// Index into the strategies.
    strategy: usize,
    seed: u64,
    fingerprint: String,
    /// Its run file.
    path: PathBuf,
    /// The finished run on disk with this fingerprint, if any.
    done: Option<RunRecord>,
}

/// Every run of `cfg` (calibrated) with its fingerprint, file and, when one is on disk, its
/// finished record.
fn plan_jobs(
    cfg: &EvalConfig,
    prep: &Prepared,
    runs_dir: &Path,
    built: &resume::Built,
) -> Vec<Job> {
    let digest = prep.digest();
    let digest = &digest;
    cfg.strategies
        .iter()
        .enumerate()
        .flat_map(|(s, sc)| {
            let name = sc.display();
            cfg.protocol.seeds.iter().map(move |&seed| {
                let fingerprint = resume::fingerprint(cfg, built, digest, s, seed);
                let path = resume::run_path(runs_dir, &name, seed);
                let done = resume::finished(&path, &fingerprint);
                Job {
                    strategy: s,
                    seed,
                    fingerprint,
                    path,
                    done,
                }
            })
        })
        .collect()
}

/// A run, as (strategy index, seed), and whether it is finished.
pub type RunStatus = ((usize, u64), bool);

/// Every (strategy index, seed) run of `cfg` with whether it is finished under `out`,
/// calibrating first exactly as [`evaluate`] does.
pub fn run_status(
    cfg: &EvalConfig,
    prep: &Prepared,
    out: &Path,
    registry: &Registry,
) -> Result<Vec<RunStatus>, EvalError> {
    let mut cfg = cfg.clone();
    calibrate(&mut cfg, prep)?;
    let built = resume::Built::of(&cfg, registry, &cfg.build_strategies(registry)?)?;
    Ok(plan_jobs(&cfg, prep, &out.join("runs"), &built)
        .into_iter()
        .map(|j| ((j.strategy, j.seed), j.done.is_some()))
        .collect())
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
    evaluate_selected(cfg, prep, out, registry, opts, Select::All)
        .map(|r| r.expect("all runs give results"))
}

/// [`evaluate`] restricted to the runs `select` names. Returns the results unless `select` is
/// [`Select::Only`], which writes run files only.
pub fn evaluate_selected(
    cfg: &EvalConfig,
    prep: &Prepared,
    out: &Path,
    registry: &Registry,
    opts: &EvalOptions,
    select: Select<'_>,
) -> Result<Option<Results>, EvalError> {
    cfg.validate()?;
    cfg.check_learner(registry)?;
    let mut cfg = cfg.clone();
    let calibration = calibrate(&mut cfg, prep)?;
    if let (Some(found), Some(cal)) = (&calibration, &cfg.calibrate) {
        if (found.memory_ratio - cal.memory_ratio).abs() > 0.05 * cal.memory_ratio {
            opts.say(&format!(
                "warning: calibration could not reach calibrate.memory_ratio = {}: D = {:.4} gives {:.3} clusters per image",
                cal.memory_ratio, found.threshold, found.memory_ratio
            ));
        }
    }
    let runs_dir = out.join("runs");
    let built = cfg.build_strategies(registry)?;
    let baseline = cfg.baseline_of(&built)?;
    let jobs = plan_jobs(
        &cfg,
        prep,
        &runs_dir,
        &resume::Built::of(&cfg, registry, &built)?,
    );
    // The display names; each run builds its own strategy.
    let names: Vec<String> = cfg.strategies.iter().map(|s| s.display()).collect();
    let jobs: Vec<Job> = match select {
        Select::All => jobs,
        Select::Only(which) => jobs
            .into_iter()
            .filter(|j| which.contains(&(j.strategy, j.seed)))
            .collect(),
        Select::Nothing => {
            let missing: Vec<String> = jobs
                .iter()
                .filter(|j| j.done.is_none())
                .map(|j| format!("{} seed {}", names[j.strategy], j.seed))
                .collect();
            if !missing.is_empty() {
                return Err(EvalError::Missing {
                    missing,
                    total: jobs.len(),
                });
            }
            jobs
        }
    };
    let reusable = jobs.iter().filter(|j| j.done.is_some()).count();
    if reusable > 0 {
        opts.say(&format!(
            "reusing {reusable} finished runs from {}",
            runs_dir.display()
        ));
    }
    let computed = std::sync::atomic::AtomicUsize::new(0);
    // Set by the first run that fails: no run starts after it (those under way finish).
    let failed = std::sync::atomic::AtomicBool::new(false);
    let stopped = || {
        opts.stop
            .as_ref()
            .is_some_and(|s| s.load(std::sync::atomic::Ordering::SeqCst))
    };
    let bar = (opts.verbose && std::io::IsTerminal::is_terminal(&std::io::stderr())).then(|| {
        let b = indicatif::ProgressBar::new(jobs.len() as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} runs, {elapsed} {msg}")
                .expect("a valid template"),
        );
        b
    });
    // `Ok(None)`: not run, because another run had failed.
    let results: Vec<Result<Option<RunRecord>, EvalError>> = jobs
        .into_par_iter()
        .map(|job| -> Result<Option<RunRecord>, EvalError> {
            let name = &names[job.strategy];
            let (seed, fp, path) = (job.seed, job.fingerprint, job.path);
            if let Some(r) = job.done {
                if let Some(b) = &bar {
                    b.inc(1);
                }
                return Ok(Some(r));
            }
            if failed.load(std::sync::atomic::Ordering::SeqCst) {
                return Ok(None);
            }
            if stopped() {
                return Err(EvalError::Interrupted {
                    finished: 0,
                    total: 0,
                });
            }
            if let Some(limit) = opts.stop_after_runs {
                if computed.fetch_add(1, std::sync::atomic::Ordering::SeqCst) >= limit {
                    return Err(EvalError::Other("stopped by the test hook".into()));
                }
            }
            // Each run its own strategy object: runs stay independent of the others and of
            // the order the pool runs them in.
            let strat = cfg
                .build_strategy(job.strategy, registry)
                .inspect_err(|_| failed.store(true, std::sync::atomic::Ordering::SeqCst))?;
            let r = run_protocol(
                prep,
                &cfg.learner,
                strat.as_ref(),
                name,
                &cfg.protocol,
                seed,
                registry,
                fp,
            )
            .inspect_err(|_| failed.store(true, std::sync::atomic::Ordering::SeqCst))?;
            write_atomic(
                &path,
                serde_json::to_string_pretty(&r).expect("json").as_bytes(),
            )?;
            let line = format!(
                "{name} seed {seed}: average incremental accuracy {:.4}, all classes at {}, {:.1}s",
                r.average_incremental_accuracy,
                r.all_classes_at.map_or("-".to_string(), |a| a.to_string()),
                r.seconds
            );
            if let Some(b) = &bar {
                b.inc(1);
                b.set_message(line);
            } else {
                opts.say(&format!("  {line}"));
            }
            Ok(Some(r))
        })
        .collect();
    let finished = results.iter().filter(|r| matches!(r, Ok(Some(_)))).count();
    if let Some(b) = &bar {
        // The bar shows what finished, not its full length, when runs are missing.
        match finished == results.len() {
            true => b.finish(),
            false => {
                b.abandon_with_message(format!("{finished} of {} runs finished", results.len()))
            }
        }
    }
    if results
        .iter()
        .any(|r| matches!(r, Err(EvalError::Interrupted { .. })))
    {
        return Err(EvalError::Interrupted {
            finished,
            total: results.len(),
        });
    }
    let runs: Vec<RunRecord> = results
        .into_iter()
        .collect::<Result<Vec<_>, _>>()?
        .into_iter()
        .collect::<Option<_>>()
        .ok_or_else(|| EvalError::Other("a run failed".into()))?;
    if matches!(select, Select::Only(_)) {
        return Ok(None);
    }
    if let Some(short) = runs.iter().map(|r| r.increments.len()).min() {
        if short < cfg.protocol.increments {
            opts.say(&format!(
                "warning: the pool ran out: some runs stopped after {short} of protocol.increments = {} increments",
                cfg.protocol.increments
            ));
        }
    }
    let order: Vec<String> = names;
    let mut summaries = summarise(&runs, &order, cfg.protocol.report_first);
    summary::close_gaps(&mut summaries, &runs, &baseline, cfg.protocol.increments);
    let comparisons = stats::compare(
        &runs,
        &order,
        &baseline,
        cfg.protocol.report_first,
        cfg.protocol.increments,
    );
    let mut kernels: Vec<String> = Vec::new();
    for r in &runs {
        if !kernels.contains(&r.kernels) {
            kernels.push(r.kernels.clone());
        }
    }
    if kernels.len() > 1 {
        opts.say(&format!(
            "warning: the runs were computed with {} kernel sets ({}); each is exact, but together they are not bit-identical to a run on one machine",
            kernels.len(),
            kernels.join("; ")
        ));
    }
    let res = Results {
        kernels,
        config: cfg,
        curio_version: env!("CARGO_PKG_VERSION").into(),
        features: prep.features.clone(),
        calibration,
        runs,
        summaries,
        comparisons,
    };
    write_atomic(
        &out.join("results.json"),
        serde_json::to_string_pretty(&res).expect("json").as_bytes(),
    )?;
    write_atomic(&out.join("results.csv"), report::csv(&res).as_bytes())?;
    figures::figure3(&res, &out.join("fig3"))?;
    write_atomic(&out.join("report.md"), report::markdown(&res).as_bytes())?;
    Ok(Some(res))
}

#[cfg(test)]
mod tests {
    use super::*;
    use curio_core::{Candidate, LearnerView, QueryStrategy};
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// A strategy that remembers what it saw: it picks by how many calls it has had.
    #[derive(Debug, Default)]
    struct Remembers(AtomicUsize);
    impl QueryStrategy for Remembers {
        fn name(&self) -> &str {
            "remembers"
        }
        fn scores(
            &self,
            _: &dyn LearnerView,
            c: &[Candidate<'_>],
        ) -> curio_core::Result<Option<Vec<f64>>> {
            let calls = self.0.fetch_add(1, Ordering::SeqCst);
            Ok(Some(
                (0..c.len())
                    .map(|i| ((i + calls) % c.len()) as f64)
                    .collect(),
            ))
        }
    }

    #[test]
    fn a_strategy_that_remembers_gives_each_run_what_it_gives_that_run_alone() {
        let mut registry = Registry::with_builtins();
        registry.register_query(
            "remembers",
            Box::new(|_| Ok(Box::new(Remembers::default()) as Box<dyn QueryStrategy>)),
        );
        let config = |seeds: &str| {
            EvalConfig::parse(
                &format!(
                    r#"name = "t"
                    [backbone]
                    kind = "precomputed"
                    file = "/nowhere.safetensors"
                    [learner]
                    clusterer = {{ kind = "agg-var", threshold = 1.0 }}
                    rehearsal = {{ kind = "gaussian" }}
                    classifier = {{ kind = "nearest-centroid" }}
                    [protocol]
                    candidates = 3
                    ask = 1
                    increments = 4
                    seeds = {seeds}
                    [[strategies]]
                    kind = "remembers"
                    "#
                ),
                "t.toml".as_ref(),
            )
            .unwrap()
        };
        let prep = protocol::tests::two_blobs();
        let dir = tempfile::tempdir().unwrap();
        let runs = |seeds: &str, out: &str| {
            evaluate(
                &config(seeds),
                &prep,
                &dir.path().join(out),
                &registry,
                &Default::default(),
            )
            .unwrap()
            .runs
            .into_iter()
            .map(|r| (r.seed, r.increments))
            .collect::<Vec<_>>()
        };
        let together = runs("[0, 1, 2]", "together");
        for seed in 0..3 {
            let alone = runs(&format!("[{seed}]"), &format!("alone{seed}"));
            assert_eq!(
                alone[..],
                together[seed as usize..=seed as usize],
                "seed {seed}"
            );
        }
    }
}
