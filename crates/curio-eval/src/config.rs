//! The evaluation config (TOML): data set, backbone, learner, protocol and strategies.

use std::path::Path;

use curio_data::DatasetSpec;
use curio_registry::{Component, LearnerConfig, Registry};
use serde::{Deserialize, Serialize};

use crate::EvalError;

/// The curiosity-driven protocol (SPEC section 7).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProtocolConfig {
    /// Candidates shown per increment (m).
    #[serde(default = "default_candidates")]
    pub candidates: usize,
    /// Candidates asked about per increment (k of m); the rest return to the pool.
    #[serde(default = "one")]
    pub ask: usize,
    /// Increments per run.
    pub increments: usize,
    /// Report (and average) the first N increments; all when absent.
    #[serde(default)]
    pub report_first: Option<usize>,
    /// One run per seed and strategy.
    pub seeds: Vec<u64>,
}

fn default_candidates() -> usize {
    5
}
fn one() -> usize {
    1
}

/// A strategy to compare, with an optional display name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StrategyConfig {
    /// Display name (default: the section's label).
    #[serde(default)]
    pub name: Option<String>,
    /// The component.
    #[serde(flatten)]
    pub component: Component,
}

impl StrategyConfig {
    /// The display name.
    pub fn display(&self) -> String {
        self.name.clone().unwrap_or_else(|| self.component.label())
    }
}

/// Clustering threshold calibration: choose D so that Agg-Var keeps this many clusters per vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationConfig {
    /// Target clusters / vectors.
    pub memory_ratio: f64,
    /// Training instances used to calibrate: a seeded random sample of the pool, drawn without
    /// labels (default 40).
    #[serde(default = "default_cal")]
    pub instances: usize,
    /// Seed of that sample (default 0); one D serves every run of the evaluation.
    #[serde(default)]
    pub seed: u64,
}

fn default_cal() -> usize {
    40
}

/// A whole evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    /// A name for the report.
    pub name: String,
    /// The data set; absent when the backbone is `precomputed` (the features file carries the
    /// labels, instances and split).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dataset: Option<DatasetSpec>,
    /// The backbone: a registry section (`kind = "efficientnet-lite0"`, `input_size`, …), plus
    /// `batch_size`, the images per forward pass of the feature pipeline (default 32).
    pub backbone: Component,
    /// The learner.
    pub learner: LearnerConfig,
    /// Optional threshold calibration (overrides `learner.clusterer.threshold`).
    #[serde(default)]
    pub calibrate: Option<CalibrationConfig>,
    /// The protocol.
    pub protocol: ProtocolConfig,
    /// Strategies to compare.
    pub strategies: Vec<StrategyConfig>,
    /// The strategy (display name) every other is compared with, seed by seed; the first
    /// strategy that reads no labels when absent. Never a diagnostic.
    #[serde(default)]
    pub baseline: Option<String>,
    /// The file and text it was parsed from, to name them in errors found later.
    #[serde(skip)]
    pub origin: Origin,
}

/// Where a config came from ([`EvalConfig::parse`]); equal for any two, so that configs
/// compare by content.
#[derive(Debug, Clone, Default)]
pub struct Origin {
    /// The file.
    pub path: Option<std::path::PathBuf>,
    /// Its text.
    pub text: String,
}

impl PartialEq for Origin {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl Origin {
    /// An error in the component at `section`, naming the file and, when the message names a
    /// key (`unknown field `threshhold``), the line that sets it.
    pub fn locate(&self, section: &str, e: impl std::fmt::Display) -> EvalError {
        let message = e.to_string();
        let line = message
            .split('`')
            .skip(1)
            .step_by(2)
            .find_map(|key| self.line_of(key));
        self.error(match line {
            Some(n) => format!("line {n}, {section}: {message}"),
            None => format!("{section}: {message}"),
        })
    }

    /// An error about the config, naming its file when it came from one.
    pub fn error(&self, message: String) -> EvalError {
        match &self.path {
            Some(path) => EvalError::Config {
                path: path.clone(),
                message,
            },
            None => EvalError::Other(message),
        }
    }

    /// The first line (1-based) that sets `key` (`key = ...`, also inside an inline table).
    fn line_of(&self, key: &str) -> Option<usize> {
        if key.is_empty()
            || !key
                .chars()
                .all(|c| c.is_alphanumeric() || c == '_' || c == '-')
        {
            return None;
        }
        self.text
            .lines()
            .position(|l| {
                l.match_indices(key).any(|(at, _)| {
                    let before = l[..at].chars().next_back();
                    let after = l[at + key.len()..].trim_start();
                    before.is_none_or(|c| !(c.is_alphanumeric() || c == '_' || c == '-'))
                        && after.starts_with('=')
                })
            })
            .map(|i| i + 1)
    }
}

impl EvalConfig {
    /// Whether the features are made elsewhere (`[backbone] kind = "precomputed"`).
    pub fn precomputed(&self) -> bool {
        self.backbone.kind == curio_registry::PRECOMPUTED
    }

    /// The features file a `precomputed` backbone names with `file`, if any.
    pub fn precomputed_file(&self) -> Option<std::path::PathBuf> {
        match self.backbone.params.get("file") {
            Some(toml::Value::String(f)) if self.precomputed() => Some(f.into()),
            _ => None,
        }
    }

    /// The data set; an error for precomputed features, which have none.
    pub fn dataset(&self) -> Result<&DatasetSpec, EvalError> {
        self.dataset.as_ref().ok_or_else(|| {
            self.origin.error(
                "the backbone is `precomputed`: there is no data set to read images from (the features file carries labels, instances and split)".into(),
            )
        })
    }

    /// Put the data set under `root` (the command line's `--root`); an error for precomputed
    /// features, which name no data set.
    pub fn set_root(&mut self, root: std::path::PathBuf) -> Result<(), EvalError> {
        match &mut self.dataset {
            Some(d) => {
                d.set_root(root);
                Ok(())
            }
            None => Err(self.origin.error(format!(
                "--root {}: the backbone is `precomputed`, so there is no data set to put there (give the features file with --features, or `file` in [backbone])",
                root.display()
            ))),
        }
    }

    /// What determines the features (data set and backbone): configs with equal keys share one
    /// feature file, so it is prepared once.
    pub fn features_key(&self) -> String {
        serde_json::to_string(&(&self.dataset, &self.backbone)).expect("a config serialises")
    }

    /// The baseline's display name, given the strategies as built (in config order):
    /// `baseline` as written, else the first strategy that reads no labels. A diagnostic (one
    /// that reads the true labels) is refused as the baseline, naming it.
    pub fn baseline_of(
        &self,
        built: &[Box<dyn curio_core::QueryStrategy>],
    ) -> Result<String, EvalError> {
        let named = |i: usize| self.strategies[i].display();
        match &self.baseline {
            Some(b) => {
                let i = (0..self.strategies.len())
                    .find(|&i| &named(i) == b)
                    .ok_or_else(|| {
                        self.origin.error(format!(
                            "baseline = {b:?} names no strategy; the strategies are {}",
                            (0..self.strategies.len())
                                .map(|i| format!("{:?}", named(i)))
                                .collect::<Vec<_>>()
                                .join(", ")
                        ))
                    })?;
                if built[i].reads_labels() {
                    return Err(self.origin.error(format!(
                        "baseline = {b:?} is a diagnostic (`{}` reads the candidates' true labels): compare with a strategy that does not",
                        self.strategies[i].component.kind
                    )));
                }
                Ok(b.clone())
            }
            None => (0..built.len())
                .find(|&i| !built[i].reads_labels())
                .map(named)
                .ok_or_else(|| {
                    self.origin.error(
                        "every strategy is a diagnostic that reads the true labels; add one that does not, to be the baseline".into(),
                    )
                }),
        }
    }

    /// The backbone section for the registry (with `cache_dir` filled in) and the batch size.
    pub fn backbone_section(&self, cache: &Path) -> Result<(Component, usize), EvalError> {
        backbone_section(&self.backbone, cache)
    }

    /// Build the learner and every strategy through `registry`, so that an unknown kind or a
    /// bad parameter (a built-in backbone's too) is reported before any data is loaded or feature
    /// extracted. The learner is built with the thresholds as written, even where `[calibrate]`
    /// will replace them.
    pub fn check_components(&self, registry: &Registry) -> Result<(), EvalError> {
        self.check_learner(registry)?;
        // The section as the registry is given it (`batch_size` taken out, checked).
        let (backbone, _) = self
            .backbone_section(Path::new("."))
            .map_err(|e| self.origin.locate("[backbone]", e))?;
        registry
            .check_backbone(&backbone)
            .map_err(|e| self.origin.locate("[backbone]", e))?;
        let built = self.build_strategies(registry)?;
        self.baseline_of(&built).map(drop)
    }

    /// Build the learner as written (an error is prefixed `[learner]`).
    pub fn check_learner(&self, registry: &Registry) -> Result<(), EvalError> {
        registry
            .learner(&self.learner)
            .map(drop)
            .map_err(|e| self.origin.locate("[learner]", e))
    }

    /// Every strategy, built through `registry`; an error names the strategy as written.
    pub fn build_strategies(
        &self,
        registry: &Registry,
    ) -> Result<Vec<Box<dyn curio_core::QueryStrategy>>, EvalError> {
        (0..self.strategies.len())
            .map(|i| self.build_strategy(i, registry))
            .collect()
    }

    /// Strategy number `i`, built afresh through `registry` (each run gets its own, so a
    /// strategy that remembers what it saw cannot carry it from one run into another).
    pub fn build_strategy(
        &self,
        i: usize,
        registry: &Registry,
    ) -> Result<Box<dyn curio_core::QueryStrategy>, EvalError> {
        let s = &self.strategies[i];
        registry.query(&s.component).map_err(|e| {
            self.origin
                .locate(&format!("strategies[{i}] (`{}`)", s.display()), e)
        })
    }

    /// The `(role, kind)` pairs the config names, each once: the learner's three components,
    /// the backbone, and every strategy with the strategies nested in it. Roles are the
    /// [`curio_registry::role`] constants.
    pub fn kinds_used(&self) -> Vec<(&'static str, String)> {
        use curio_registry::role;
        let mut out: Vec<(&'static str, String)> = vec![
            (role::CLUSTERER, self.learner.clusterer.kind.clone()),
            (role::REHEARSAL, self.learner.rehearsal.kind.clone()),
            (role::CLASSIFIER, self.learner.classifier.kind.clone()),
            (role::BACKBONE, self.backbone.kind.clone()),
        ];
        for s in &self.strategies {
            for k in s.component.kinds_within() {
                out.push((role::QUERY, k));
            }
        }
        let mut seen = std::collections::BTreeSet::new();
        out.retain(|p| seen.insert(p.clone()));
        out
    }

    /// Refuse two strategies whose run files would be one: the same display name, or names
    /// that differ only where a file name cannot (`margin v2`, `margin_v2`).
    pub fn check_names(&self) -> Result<(), String> {
        let mut seen: std::collections::HashMap<String, String> = Default::default();
        for s in &self.strategies {
            let name = s.display();
            if let Some(first) = seen.insert(crate::resume::slug(&name), name.clone()) {
                return Err(if first == name {
                    format!("two strategies are named {name:?}; give them distinct `name`s")
                } else {
                    format!(
                        "strategies {first:?} and {name:?} would share run files (runs/{}-seed*.json); give them names that differ in letters, digits or `-`",
                        crate::resume::slug(&name)
                    )
                });
            }
        }
        Ok(())
    }

    /// Parse TOML text; `origin` names the file in errors.
    pub fn parse(text: &str, origin: &Path) -> Result<Self, EvalError> {
        let mut cfg: EvalConfig = toml::from_str(text).map_err(|e| EvalError::Config {
            path: origin.to_path_buf(),
            message: e.to_string(),
        })?;
        cfg.origin = Origin {
            path: Some(origin.to_path_buf()),
            text: text.to_string(),
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Read and parse a config file.
    pub fn load(path: &Path) -> Result<Self, EvalError> {
        let text = std::fs::read_to_string(path).map_err(|e| EvalError::Config {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Self::parse(&text, path)
    }

    /// Check the values that need no registry and no data (what [`EvalConfig::parse`] checks,
    /// and [`crate::evaluate`] again for a config built in code); errors name the config's file
    /// where it came from one.
    pub fn validate(&self) -> Result<(), EvalError> {
        let origin = self
            .origin
            .path
            .as_deref()
            .unwrap_or(Path::new("the config"));
        let bad = |m: String| {
            Err(EvalError::Config {
                path: origin.to_path_buf(),
                message: m,
            })
        };
        match (&self.dataset, self.precomputed()) {
            (Some(d), false) => {
                if let Err(m) = d.validate() {
                    return bad(m);
                }
            }
            (None, false) => {
                return bad(format!(
                    "missing [dataset] (the images `{}` reads); only `kind = \"precomputed\"` features need none",
                    self.backbone.kind
                ))
            }
            (Some(_), true) => {
                return bad("[dataset] with a `precomputed` backbone: the features file carries the labels, instances and split, so remove [dataset]".into())
            }
            (None, true) => {
                if let Some(k) = self.backbone.params.keys().find(|k| k.as_str() != "file") {
                    return bad(format!(
                        "backbone.{k}: `precomputed` takes only `file` (the features file)"
                    ));
                }
                if let Some(v) = self.backbone.params.get("file").filter(|v| !v.is_str()) {
                    return bad(format!("backbone.file = {v}: expected the features file's path"));
                }
            }
        }
        let p = &self.protocol;
        if p.candidates == 0 {
            return bad("protocol.candidates must be >= 1".into());
        }
        if p.ask == 0 || p.ask > p.candidates {
            return bad(format!(
                "protocol.ask = {} must be in 1..=candidates ({})",
                p.ask, p.candidates
            ));
        }
        if p.increments == 0 {
            return bad("protocol.increments must be >= 1".into());
        }
        if p.seeds.is_empty() {
            return bad("protocol.seeds is empty".into());
        }
        // A seed listed twice would count one run twice in every statistic over the seeds.
        let mut seen = std::collections::HashSet::new();
        if let Some(s) = p.seeds.iter().find(|&&s| !seen.insert(s)) {
            return bad(format!(
                "protocol.seeds lists seed {s} twice: each seed is one independent run"
            ));
        }
        if let Some(r) = p.report_first {
            if r == 0 || r > p.increments {
                return bad(format!(
                    "protocol.report_first = {r}: expected an integer in 1..=increments ({}), or leave it out to report all",
                    p.increments
                ));
            }
        }
        if let Some(c) = &self.calibrate {
            if !(c.memory_ratio.is_finite() && c.memory_ratio > 0.0 && c.memory_ratio <= 1.0) {
                return bad(format!(
                    "calibrate.memory_ratio = {}: expected a number in (0, 1] (clusters per image)",
                    c.memory_ratio
                ));
            }
            if c.instances == 0 {
                return bad("calibrate.instances = 0: expected an integer >= 1".into());
            }
        }
        if self.learner.max_clusters == Some(0) {
            return bad(
                "learner.max_clusters = 0: expected an integer >= 1 (leave it out for no budget)"
                    .into(),
            );
        }
        if self.strategies.is_empty() {
            return bad("no [[strategies]] given".into());
        }
        if let Err(m) = self.check_names() {
            return bad(m);
        }
        Ok(())
    }
}

/// A `[backbone]` section as the registry builds it: `batch_size` taken out (default 32) and
/// `cache_dir` set to `cache` unless given.
pub fn backbone_section(
    backbone: &Component,
    cache: &Path,
) -> Result<(Component, usize), EvalError> {
    let mut c = backbone.clone();
    let batch = match c.params.remove("batch_size") {
        None => 32,
        Some(toml::Value::Integer(b)) if b > 0 => b as usize,
        Some(other) => {
            return Err(EvalError::Other(format!(
                "backbone.batch_size: expected an integer >= 1, found {other}"
            )))
        }
    };
    c.params
        .entry("cache_dir")
        .or_insert_with(|| toml::Value::String(cache.display().to_string()));
    Ok((c, batch))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bad_backbone_parameter_is_refused_with_the_components_before_any_weight_is_read() {
        let text = include_str!("../../../configs/eth80.toml")
            .replace("input_size = 128", "input_size = 8");
        assert!(text.contains("input_size = 8"));
        let cfg = EvalConfig::parse(&text, "e.toml".as_ref()).unwrap();
        let e = cfg
            .check_components(&Registry::with_builtins())
            .unwrap_err()
            .to_string();
        assert!(e.contains("e.toml") && e.contains("input_size"), "{e}");
        // `batch_size` is the evaluation's, not the network's: accepted.
        let text = include_str!("../../../configs/eth80.toml")
            .replace("input_size = 128", "input_size = 128\nbatch_size = 16");
        let cfg = EvalConfig::parse(&text, "e.toml".as_ref()).unwrap();
        cfg.check_components(&Registry::with_builtins()).unwrap();
    }

    #[test]
    fn mutated_configs_are_errors_never_panics() {
        let registry = Registry::with_builtins();
        for (seed, shipped) in [
            (41, include_str!("../../../configs/eth80.toml")),
            (42, include_str!("../../../configs/default.toml")),
        ] {
            // Parsing, then building every component as a run would: nothing may panic.
            let parse = |b: &[u8]| {
                let cfg = EvalConfig::parse(&String::from_utf8_lossy(b), "c.toml".as_ref())?;
                cfg.check_components(&registry)
            };
            let ran = curio_testkit::never_panics(seed, shipped.as_bytes(), 1500, parse).unwrap();
            assert_eq!(ran, 1500 + 1500 / 8);
            assert!(parse(shipped.as_bytes()).is_ok());
        }
    }
}
