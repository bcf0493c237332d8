//! Resuming: every finished run is stored under `runs/` with a fingerprint of everything that
//! determines it, and reused only when the fingerprint matches.

use std::path::{Path, PathBuf};

use curio_core::QueryStrategy;
use curio_registry::Registry;
use sha2::{Digest, Sha256};

use crate::{EvalConfig, EvalError, RunRecord};

/// Bumped whenever a run record gains information or the computation changes its rounding
/// (3: the fused head step; 4: the record names its kernels; 5: the hybrid gate learns from
/// its answers by default; 6: fingerprints hash the components as built), so that older run
/// files are recomputed.
const RECORD_VERSION: u32 = 6;

/// The learner's components and every strategy, each as written in the config and as built
/// (its `Debug` form: every parameter, defaults included), which the fingerprints hash. A default
/// changed in code (Curio's or a third-party crate's) gives another run, never the old one; what
/// a component carries only in its section (a Python strategy's code digest) counts too.
pub(crate) struct Built {
    learner: String,
    strategies: Vec<String>,
}

impl Built {
    /// `cfg`'s learner components built through `registry` (errors name `[learner]`, as
    /// [`EvalConfig::check_learner`] does), and its `strategies` as
    /// [`EvalConfig::build_strategies`] built them.
    pub(crate) fn of(
        cfg: &EvalConfig,
        registry: &Registry,
        strategies: &[Box<dyn QueryStrategy>],
    ) -> Result<Self, EvalError> {
        let l = &cfg.learner;
        let built = (|| -> Result<String, curio_registry::RegistryError> {
            Ok(format!(
                "{:?} {:?} {:?}",
                registry.clusterer(&l.clusterer)?,
                registry.rehearsal(&l.rehearsal)?,
                registry.classifier(&l.classifier)?,
            ))
        })()
        .map_err(|e| cfg.origin.locate("[learner]", e))?;
        let learner = format!("{} {built}", serde_json::to_string(l).unwrap_or_default());
        let strategies = strategies
            .iter()
            .zip(&cfg.strategies)
            .map(|(q, s)| {
                let written = serde_json::to_string(&s.component).unwrap_or_default();
                format!("{written} {q:?}")
            })
            .collect();
        Ok(Self {
            learner,
            strategies,
        })
    }
}

/// A hash of everything that determines one run: Curio's version, the record format, the
/// learner, the protocol (including the reported window), the strategy (number `strategy` of
/// `built`), the seed and the features' content (`digest`, [`Prepared::digest`]).
pub(crate) fn fingerprint(
    cfg: &EvalConfig,
    built: &Built,
    digest: &str,
    strategy: usize,
    seed: u64,
) -> String {
    let mut h = Sha256::new();
    h.update(env!("CARGO_PKG_VERSION"));
    h.update(RECORD_VERSION.to_le_bytes());
    h.update(&built.learner);
    let p = &cfg.protocol;
    h.update(
        serde_json::to_string(&(p.candidates, p.ask, p.increments, p.report_first))
            .unwrap_or_default(),
    );
    h.update(&built.strategies[strategy]);
    h.update(seed.to_le_bytes());
    h.update(digest);
    h.finalize()
        .iter()
        .take(12)
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Where the run of `strategy` (display name) and `seed` is stored under `runs_dir`. Two
/// names with one [`slug`] would share files; the config refuses them.
pub(crate) fn run_path(runs_dir: &Path, strategy: &str, seed: u64) -> PathBuf {
    runs_dir.join(format!("{}-seed{seed}.json", slug(strategy)))
}

/// A strategy's display name as a file name: ASCII letters, digits and `-` kept, the rest `_`.
pub(crate) fn slug(strategy: &str) -> String {
    strategy
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The finished run stored at `path`, if there is one with fingerprint `fp`.
pub(crate) fn finished(path: &Path, fp: &str) -> Option<RunRecord> {
    let text = std::fs::read_to_string(path).ok()?;
    let r: RunRecord = serde_json::from_str(&text).ok()?;
    (r.fingerprint == fp).then_some(r)
}
