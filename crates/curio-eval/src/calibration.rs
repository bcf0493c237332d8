//! Choosing the Agg-Var threshold D for a target memory ratio (clusters per image).

use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::{EvalConfig, EvalError, Prepared};

/// What calibration found, and on which instances.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// The threshold D chosen.
    pub threshold: f64,
    /// The clusters per image D gives on the sample.
    pub memory_ratio: f64,
    /// Positions (in the data set's instance order) of the sampled instances, in draw order.
    pub instances: Vec<usize>,
    /// How many of them each class happened to give, in class order (reported, never used).
    pub per_class: Vec<usize>,
}

/// The seeded RNG stream of the calibration sample (other streams: curio_core::seeded_rng).
const STREAM: u64 = 5;

/// The `n` training instances calibration uses: a seeded random sample of the whole pool,
/// drawn without looking at labels (the index is ordered by class, so its first `n` instances
/// would be one or two classes only).
fn calibration_sample(pool: usize, n: usize, seed: u64) -> Vec<usize> {
    let mut all: Vec<usize> = (0..pool).collect();
    all.shuffle(&mut curio_core::seeded_rng(seed, STREAM));
    all.truncate(n.min(pool));
    all
}

/// Calibrate the Agg-Var threshold when the config asks for it.
pub fn calibrate(cfg: &mut EvalConfig, prep: &Prepared) -> Result<Option<Calibration>, EvalError> {
    let Some(cal) = &cfg.calibrate else {
        return Ok(None);
    };
    if cfg.learner.clusterer.kind != "agg-var" {
        return Err(EvalError::Other(
            "calibrate needs learner.clusterer.kind = \"agg-var\"".into(),
        ));
    }
    let instances = calibration_sample(prep.instances.len(), cal.instances, cal.seed);
    let views: Vec<_> = instances
        .iter()
        .map(|&i| prep.instances[i].view())
        .collect();
    let (threshold, memory_ratio) = curio_cluster::calibrate_threshold(&views, cal.memory_ratio)
        .map_err(|e| EvalError::Other(format!("calibrate: {e}")))?;
    cfg.learner
        .clusterer
        .params
        .insert("threshold".into(), toml::Value::Float(threshold));
    let mut per_class = vec![0; prep.n_classes];
    for &i in &instances {
        per_class[prep.labels[i]] += 1;
    }
    Ok(Some(Calibration {
        threshold,
        memory_ratio,
        instances,
        per_class,
    }))
}
