//! Resuming: every finished run is stored under `runs/` with a fingerprint of everything that
//! determines it, and reused only when the fingerprint matches.

use std::path::{Path, PathBuf};

use curio_registry::Component;
use sha2::{Digest, Sha256};

use crate::{EvalConfig, RunRecord};

/// Bumped whenever a run record gains information, the computation changes its rounding or a
/// component's default changes (3: the fused head step; 4: the record names its kernels; 5:
/// the hybrid gate learns from its answers by default), so that older run files are recomputed:
/// the fingerprint hashes the parameters as written, not their defaults.
const RECORD_VERSION: u32 = 5;

/// A hash of everything that determines one run: Curio's version, the record format, the
/// learner, the protocol (including the reported window), the strategy, the seed and the
/// features' content (`digest`, [`Prepared::digest`]).
pub(crate) fn fingerprint(
    cfg: &EvalConfig,
    digest: &str,
    strategy: &Component,
    seed: u64,
) -> String {
    let mut h = Sha256::new();
    h.update(env!("CARGO_PKG_VERSION"));
    h.update(RECORD_VERSION.to_le_bytes());
    h.update(serde_json::to_string(&cfg.learner).unwrap_or_default());
    let p = &cfg.protocol;
    h.update(
        serde_json::to_string(&(p.candidates, p.ask, p.increments, p.report_first))
            .unwrap_or_default(),
    );
    h.update(serde_json::to_string(strategy).unwrap_or_default());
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
