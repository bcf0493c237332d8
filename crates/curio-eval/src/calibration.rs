//! Choosing the Agg-Var threshold D for a target memory ratio (clusters per image).

use crate::{EvalConfig, EvalError, Prepared};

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
