//! Curio's component registry: the one place that knows every implementation (clusterers,
//! rehearsal generators, classifiers, query strategies and backbones).
//!
//! A component is configured as a TOML table `{ kind = "...", <its parameters> }`. The
//! [`Registry`] maps each kind to a constructor that deserialises the parameters (unknown fields
//! rejected), checks them and returns the trait object. Third-party crates add their own kinds
//! with [`Registry::register_query`] (and its siblings) and are then usable from config files with
//! no change to Curio's crates.
#![deny(missing_docs)]

mod state;

pub use state::{LearnerState, RoundDraws, StateError, LEARN_STREAM, STATE_FORMAT, STATE_VERSION};

use std::collections::BTreeMap;

use curio_core::{
    Checked, Classifier, Clusterer, FeatureExtractor, QueryStrategy, RehearsalGenerator,
};
use curio_learner::Learner;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The roles' names, as errors, [`Registry::kinds`] and Slurm plans spell them.
pub mod role {
    /// Clusterers.
    pub const CLUSTERER: &str = "clusterer";
    /// Rehearsal generators.
    pub const REHEARSAL: &str = "rehearsal generator";
    /// Classifiers.
    pub const CLASSIFIER: &str = "classifier";
    /// Query strategies (composite ones included).
    pub const QUERY: &str = "query strategy";
    /// Backbones (feature extractors).
    pub const BACKBONE: &str = "backbone";
}

/// A component section: its kind and its parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Component {
    /// The registered kind, e.g. `agg-var`.
    pub kind: String,
    /// Everything else in the table.
    #[serde(flatten)]
    pub params: toml::Table,
}

impl Component {
    /// A section of `kind` with no parameters.
    pub fn kind(kind: &str) -> Self {
        Self {
            kind: kind.into(),
            params: toml::Table::new(),
        }
    }

    /// The same section with `key = value` set.
    pub fn with(mut self, key: &str, value: impl Into<toml::Value>) -> Self {
        self.params.insert(key.into(), value.into());
        self
    }

    /// This section's kind followed by the kinds of the sections nested in its parameters
    /// (tables with a string `kind`, such as a composite strategy's `inner`), depth first.
    pub fn kinds_within(&self) -> Vec<String> {
        fn walk(v: &toml::Value, out: &mut Vec<String>) {
            match v {
                toml::Value::Table(t) => {
                    if let Some(toml::Value::String(k)) = t.get("kind") {
                        out.push(k.clone());
                    }
                    t.iter()
                        .filter(|(key, _)| key.as_str() != "kind")
                        .for_each(|(_, v)| walk(v, out));
                }
                toml::Value::Array(a) => a.iter().for_each(|v| walk(v, out)),
                _ => {}
            }
        }
        let mut out = vec![self.kind.clone()];
        self.params.values().for_each(|v| walk(v, &mut out));
        out
    }

    /// A short label: the kind plus its parameters, e.g. `curiosity(probability=distance)`.
    pub fn label(&self) -> String {
        if self.params.is_empty() {
            return self.kind.clone();
        }
        let p: Vec<String> = self
            .params
            .iter()
            .map(|(k, v)| format!("{k}={}", v.to_string().trim_matches('"')))
            .collect();
        format!("{}({})", self.kind, p.join(","))
    }
}

/// Errors building a component.
#[derive(Debug, Error)]
pub enum RegistryError {
    /// No such kind for this role.
    #[error("unknown {role} kind `{kind}`; known: {known}")]
    UnknownKind {
        /// The role, e.g. `query strategy`.
        role: &'static str,
        /// The kind asked for.
        kind: String,
        /// The registered kinds.
        known: String,
    },
    /// The parameters did not deserialise (unknown field, wrong type).
    #[error("{role} `{kind}`: {message}")]
    Params {
        /// The role.
        role: &'static str,
        /// The kind.
        kind: String,
        /// The deserialiser's message, naming the field.
        message: String,
    },
    /// A parameter was out of range.
    #[error(transparent)]
    Invalid(#[from] curio_core::ParamError),
    /// The component could not be built (e.g. its weights could not be loaded).
    #[error("{role} `{kind}`: {message}")]
    Build {
        /// The role.
        role: &'static str,
        /// The kind.
        kind: String,
        /// What failed.
        message: String,
    },
}

/// Deserialise `section.params` into `P` (unknown fields rejected by `P`).
fn deserialize_params<P: DeserializeOwned>(
    role: &'static str,
    section: &Component,
) -> Result<P, RegistryError> {
    serde_path_to_error::deserialize(toml::Value::Table(section.params.clone())).map_err(
        |e: serde_path_to_error::Error<toml::de::Error>| {
            // The field as the user wrote it (`novelty.score`), where the error is inside one.
            let message = match e.path().iter().len() {
                0 => e.inner().message().to_string(),
                _ => format!("{}: {}", e.path(), e.inner().message()),
            };
            RegistryError::Params {
                role,
                kind: section.kind.clone(),
                message,
            }
        },
    )
}

/// Deserialise `section.params` into `P` (unknown fields rejected by `P`) and check it.
pub fn parse_params<P: DeserializeOwned + Checked>(
    role: &'static str,
    section: &Component,
) -> Result<P::Output, RegistryError> {
    Ok(deserialize_params::<P>(role, section)?.check()?)
}

/// A constructor of one role.
pub type Ctor<T> = Box<dyn Fn(&Component) -> Result<Box<T>, RegistryError> + Send + Sync>;

/// A constructor of a query strategy that wraps others: it is given the registry to build the
/// strategies named in its section (e.g. `inner = { kind = "margin" }`).
pub type CompositeCtor = Box<
    dyn Fn(&Component, &Registry) -> Result<Box<dyn QueryStrategy>, RegistryError> + Send + Sync,
>;

struct Table<T: ?Sized> {
    role: &'static str,
    ctors: BTreeMap<String, Ctor<T>>,
}

impl<T: ?Sized> Table<T> {
    fn new(role: &'static str) -> Self {
        Self {
            role,
            ctors: BTreeMap::new(),
        }
    }
    fn build(&self, c: &Component) -> Result<Box<T>, RegistryError> {
        let f = self
            .ctors
            .get(&c.kind)
            .ok_or_else(|| RegistryError::UnknownKind {
                role: self.role,
                kind: c.kind.clone(),
                known: self.ctors.keys().cloned().collect::<Vec<_>>().join(", "),
            })?;
        f(c)
    }
}

/// Constructors by kind for every role.
pub struct Registry {
    clusterers: Table<dyn Clusterer>,
    rehearsal: Table<dyn RehearsalGenerator>,
    classifiers: Table<dyn Classifier>,
    queries: Table<dyn QueryStrategy>,
    composites: BTreeMap<String, CompositeCtor>,
    backbones: Table<dyn FeatureExtractor>,
}

/// Parameters of the built-in backbones (`kind` = `efficientnet-lite0`, `mobilenet-v2`, `resnet18`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BackboneParams {
    /// Square input side fed to the network.
    pub input_size: usize,
    /// Resize the shorter side to this, then centre-crop `input_size` (the authors' 256/224).
    pub resize_shorter: Option<usize>,
    /// A weight file (safetensors or zip `.pth`); required for resnet18, fetched otherwise.
    pub weights: Option<std::path::PathBuf>,
    /// Where fetched weights are cached (default: `curio_weights::cache_dir`).
    pub cache_dir: Option<std::path::PathBuf>,
}

impl Default for BackboneParams {
    fn default() -> Self {
        Self {
            input_size: 128,
            resize_shorter: None,
            weights: None,
            cache_dir: None,
        }
    }
}

fn build_backbone(c: &Component) -> Result<Box<dyn FeatureExtractor>, RegistryError> {
    let role = role::BACKBONE;
    let fail = |m: String| RegistryError::Build {
        role,
        kind: c.kind.clone(),
        message: m,
    };
    let p: BackboneParams = deserialize_params(role, c)?;
    if p.input_size < 32 {
        return Err(curio_core::ParamError::new(
            &c.kind,
            "input_size",
            p.input_size,
            "an integer >= 32",
        )
        .into());
    }
    if let Some(r) = p.resize_shorter {
        if r < p.input_size {
            return Err(curio_core::ParamError::new(
                &c.kind,
                "resize_shorter",
                r,
                format!(
                    "an integer >= input_size ({}): the centre crop must fit inside the resized image",
                    p.input_size
                ),
            )
            .into());
        }
    }
    let kind = curio_backbone::BackboneKind::parse(&c.kind).map_err(|e| fail(e.to_string()))?;
    let weights = match p.weights {
        Some(w) => w,
        None => {
            let cache = curio_weights::cache_dir(p.cache_dir.as_deref());
            curio_weights::fetch(kind.name(), &cache, &Default::default())
                .map_err(|e| fail(e.to_string()))?
        }
    };
    let net = curio_backbone::Backbone::load(
        kind,
        &weights,
        kind.preprocessing(p.input_size, p.resize_shorter),
    )
    .map_err(|e| fail(e.to_string()))?;
    Ok(Box::new(net))
}

/// `kind = "onnx"`: any ONNX image model, checked against its parameters when built.
fn build_onnx(c: &Component) -> Result<Box<dyn FeatureExtractor>, RegistryError> {
    let mut c = c.clone();
    // Every backbone section is given the weight cache; a local model file needs none.
    c.params.remove("cache_dir");
    let p = parse_params::<curio_onnx::OnnxParams>(role::BACKBONE, &c)?;
    let net = curio_onnx::OnnxBackbone::load(&p).map_err(|e| RegistryError::Build {
        role: role::BACKBONE,
        kind: c.kind.clone(),
        message: e.to_string(),
    })?;
    Ok(Box::new(net))
}

/// The backbone kind whose rows are other backbones' rows side by side.
pub const CONCAT: &str = "concat";
/// The backbone kind of features made elsewhere, read from a file rather than extracted.
pub const PRECOMPUTED: &str = "precomputed";

/// `kind = "concat", parts = [{ kind = ..., unit = true, ... }, ...]`: every part built through
/// the registry (with the section's `cache_dir`), `unit` taken out of each.
fn build_concat(c: &Component, reg: &Registry) -> Result<Box<dyn FeatureExtractor>, RegistryError> {
    let fail = |m: String| RegistryError::Params {
        role: role::BACKBONE,
        kind: CONCAT.into(),
        message: m,
    };
    let mut rest = c.params.clone();
    let cache = rest.remove("cache_dir");
    let parts = match rest.remove("parts") {
        Some(toml::Value::Array(a)) if !a.is_empty() => a,
        Some(toml::Value::Array(_)) => {
            return Err(fail(
                "parts: the list is empty; give at least one backbone".into(),
            ))
        }
        Some(other) => {
            return Err(fail(format!(
                "parts: expected a list of backbone tables, found {other}"
            )))
        }
        None => {
            return Err(fail(
                "missing field `parts` (a list of backbone tables)".into(),
            ))
        }
    };
    if let Some(k) = rest.keys().next() {
        return Err(fail(format!("unknown field `{k}`, expected `parts`")));
    }
    let mut built = Vec::with_capacity(parts.len());
    for (i, part) in parts.into_iter().enumerate() {
        let at = |m: String| fail(format!("parts[{i}]: {m}"));
        let toml::Value::Table(mut t) = part else {
            return Err(at(
                "expected a table such as { kind = \"mobilenet-v2\" }".into()
            ));
        };
        let unit = match t.remove("unit") {
            None => false,
            Some(toml::Value::Boolean(b)) => b,
            Some(other) => return Err(at(format!("unit: expected true or false, found {other}"))),
        };
        let kind = match t.remove("kind") {
            Some(toml::Value::String(k)) => k,
            _ => return Err(at("missing `kind` (a backbone kind)".into())),
        };
        if kind == PRECOMPUTED {
            return Err(at(
                "precomputed features cannot be a part: they are not extracted from images".into(),
            ));
        }
        if let Some(cache) = &cache {
            t.entry("cache_dir").or_insert_with(|| cache.clone());
        }
        let section = Component { kind, params: t };
        let extractor = reg.backbone(&section).map_err(|e| at(e.to_string()))?;
        built.push(curio_core::Part { extractor, unit });
    }
    Ok(Box::new(
        curio_core::Concat::new(built).map_err(|e| fail(e.to_string()))?,
    ))
}

/// Register `kind => Params` pairs in a table: each kind deserialises and checks its params.
macro_rules! register {
    ($table:expr, $($kind:literal => $p:ty),+ $(,)?) => {{
        let role = $table.role;
        $( $table.ctors.insert($kind.into(), Box::new(move |c: &Component| Ok(Box::new(parse_params::<$p>(role, c)?) as Box<_>))); )+
    }};
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SoftmaxParams {
    #[serde(default = "lowest")]
    pick: String,
}

fn lowest() -> String {
    "lowest".into()
}

impl Checked for SoftmaxParams {
    type Output = curio_query::Uncertainty;
    fn check(&self) -> Result<Self::Output, curio_core::ParamError> {
        use curio_query::UncertaintyKind::*;
        match self.pick.as_str() {
            "lowest" => Ok(curio_query::Uncertainty::new(LeastConfident)),
            "highest" => Ok(curio_query::Uncertainty::new(MostConfident)),
            other => Err(curio_core::ParamError::new(
                "softmax",
                "pick",
                other,
                "\"lowest\" (least confident) or \"highest\"",
            )),
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NoParams {}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct OracleNovelParams {}

/// `oracle-gate`'s own field, beside `inner` and `rank`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct OracleGateParams {
    /// With `rank`: take whichever of `rank`'s and `inner`'s picks is new.
    #[serde(default)]
    switch: bool,
}

impl Checked for OracleNovelParams {
    type Output = curio_query::OracleGate;
    fn check(&self) -> Result<Self::Output, curio_core::ParamError> {
        Ok(curio_query::OracleGate::novel())
    }
}

/// `inner`, `rank` and the rest of a gated composite's section.
type GatedParts = (
    Box<dyn QueryStrategy>,
    Option<Box<dyn QueryStrategy>>,
    Component,
);

/// The label-free strategies a gated composite (`hybrid`, `oracle-gate`) shows the candidates
/// to without their labels: `inner` (margin when absent) and the optional `rank`, and the
/// section less both. A strategy that reads labels (a diagnostic) is refused there, since it
/// would fail at its first question.
fn gated_parts(section: &Component, reg: &Registry) -> Result<GatedParts, RegistryError> {
    let (inner, rest) = reg.inner_query(section, "inner", "margin")?;
    let (rank, rest) = reg.optional_inner_query(&rest, "rank")?;
    for (key, q) in std::iter::once(("inner", &inner)).chain(rank.iter().map(|r| ("rank", r))) {
        if q.reads_labels() {
            return Err(RegistryError::Params {
                role: role::QUERY,
                kind: section.kind.clone(),
                message: format!(
                    "{key}: `{}` reads the candidates' true labels, and `{}` shows its {key} none; use a label-free strategy",
                    q.name(),
                    section.kind
                ),
            });
        }
    }
    Ok((inner, rank, rest))
}

impl Registry {
    /// A registry with every component of Curio's own crates.
    pub fn with_builtins() -> Self {
        let mut r = Self::empty();
        register!(r.clusterers,
            "agg-var" => curio_cluster::AggVarParams,
            "k-means" => curio_cluster::KMeansParams,
            "class-mean" => curio_cluster::ClassMeanParams,
        );
        register!(r.rehearsal,
            "gaussian" => curio_rehearsal::GaussianParams,
            "centroid" => curio_rehearsal::CentroidParams,
            "none" => curio_rehearsal::NoRehearsalParams,
        );
        register!(r.classifiers,
            "linear" => curio_classifier::LinearHeadParams,
            "nearest-centroid" => curio_classifier::NearestCentroidParams,
        );
        register!(r.queries,
            "curiosity" => curio_query::CuriosityParams,
            "softmax" => SoftmaxParams,
            "random" => curio_query::RandomParams,
            "novelty" => curio_novelty::NoveltyParams,
            "oracle-novel" => OracleNovelParams,
        );
        r.register_composite_query(
            "oracle-gate",
            Box::new(|c, reg| {
                let (inner, rank, rest) = gated_parts(c, reg)?;
                let p: OracleGateParams = deserialize_params("query strategy", &rest)?;
                let gate = curio_query::OracleGate::new(inner);
                Ok(Box::new(match (rank, p.switch) {
                    (Some(r), false) => gate.with_rank(r),
                    (Some(r), true) => gate.with_rank(r).with_switch(),
                    (None, false) => gate,
                    (None, true) => {
                        return Err(RegistryError::Params {
                            role: role::QUERY,
                            kind: c.kind.clone(),
                            message: "switch = true chooses between `rank`'s and `inner`'s picks, and there is no `rank`".into(),
                        })
                    }
                }) as Box<dyn QueryStrategy>)
            }),
        );
        r.register_composite_query(
            "hybrid",
            Box::new(|c, reg| {
                let (inner, rank, rest) = gated_parts(c, reg)?;
                let p: curio_novelty::HybridParams = deserialize_params("query strategy", &rest)?;
                Ok(Box::new(p.build(inner, rank)?) as Box<dyn QueryStrategy>)
            }),
        );
        for kind in ["efficientnet-lite0", "mobilenet-v2", "resnet18"] {
            r.backbones
                .ctors
                .insert(kind.into(), Box::new(build_backbone));
        }
        r.backbones
            .ctors
            .insert(curio_onnx::KIND.into(), Box::new(build_onnx));
        for (kind, k) in [
            ("entropy", curio_query::UncertaintyKind::Entropy),
            ("margin", curio_query::UncertaintyKind::Margin),
            ("disagreement", curio_query::UncertaintyKind::Disagreement),
        ] {
            r.queries.ctors.insert(
                kind.into(),
                Box::new(move |c: &Component| {
                    deserialize_params::<NoParams>("query strategy", c)?;
                    Ok(Box::new(curio_query::Uncertainty::new(k)) as Box<dyn QueryStrategy>)
                }),
            );
        }
        r
    }

    /// A registry with nothing registered.
    pub fn empty() -> Self {
        Self {
            clusterers: Table::new(role::CLUSTERER),
            rehearsal: Table::new(role::REHEARSAL),
            classifiers: Table::new(role::CLASSIFIER),
            queries: Table::new(role::QUERY),
            composites: BTreeMap::new(),
            backbones: Table::new(role::BACKBONE),
        }
    }

    /// Register a query strategy kind.
    pub fn register_query(&mut self, kind: &str, ctor: Ctor<dyn QueryStrategy>) {
        self.queries.ctors.insert(kind.into(), ctor);
    }
    /// Register a query strategy kind that wraps other strategies (see [`CompositeCtor`]).
    pub fn register_composite_query(&mut self, kind: &str, ctor: CompositeCtor) {
        self.composites.insert(kind.into(), ctor);
    }
    /// Register a clusterer kind.
    pub fn register_clusterer(&mut self, kind: &str, ctor: Ctor<dyn Clusterer>) {
        self.clusterers.ctors.insert(kind.into(), ctor);
    }
    /// Register a rehearsal generator kind.
    pub fn register_rehearsal(&mut self, kind: &str, ctor: Ctor<dyn RehearsalGenerator>) {
        self.rehearsal.ctors.insert(kind.into(), ctor);
    }
    /// Register a backbone (feature extractor) kind.
    pub fn register_backbone(&mut self, kind: &str, ctor: Ctor<dyn FeatureExtractor>) {
        self.backbones.ctors.insert(kind.into(), ctor);
    }
    /// Register a classifier kind.
    pub fn register_classifier(&mut self, kind: &str, ctor: Ctor<dyn Classifier>) {
        self.classifiers.ctors.insert(kind.into(), ctor);
    }

    /// Every registered kind, by role, in the order of the [`role`] constants; kinds sorted.
    pub fn kinds(&self) -> Vec<(&'static str, Vec<String>)> {
        [
            role::CLUSTERER,
            role::REHEARSAL,
            role::CLASSIFIER,
            role::QUERY,
            role::BACKBONE,
        ]
        .into_iter()
        .map(|r| (r, self.kinds_of(r)))
        .collect()
    }

    /// The query kinds that are diagnostics (built with their defaults, they
    /// [read the true labels](QueryStrategy::reads_labels)), sorted.
    pub fn diagnostics(&self) -> Vec<String> {
        self.kinds_of(role::QUERY)
            .into_iter()
            .filter(|k| {
                self.query(&Component::kind(k))
                    .is_ok_and(|q| q.reads_labels())
            })
            .collect()
    }

    /// The registered kinds of `role` (a [`role`] constant), sorted; none for another name.
    pub fn kinds_of(&self, role: &str) -> Vec<String> {
        fn keys<T: ?Sized>(t: &Table<T>) -> Vec<String> {
            t.ctors.keys().cloned().collect()
        }
        match role {
            role::CLUSTERER => keys(&self.clusterers),
            role::REHEARSAL => keys(&self.rehearsal),
            role::CLASSIFIER => keys(&self.classifiers),
            role::BACKBONE => {
                let mut b = keys(&self.backbones);
                b.extend([CONCAT.to_string(), PRECOMPUTED.to_string()]);
                b.sort();
                b
            }
            role::QUERY => {
                let mut q = keys(&self.queries);
                q.extend(self.composites.keys().cloned());
                q.sort();
                q
            }
            _ => Vec::new(),
        }
    }

    /// Whether `kind` is registered for `role` (a [`role`] constant).
    pub fn has(&self, role: &str, kind: &str) -> bool {
        match role {
            role::CLUSTERER => self.clusterers.ctors.contains_key(kind),
            role::REHEARSAL => self.rehearsal.ctors.contains_key(kind),
            role::CLASSIFIER => self.classifiers.ctors.contains_key(kind),
            role::BACKBONE => {
                [CONCAT, PRECOMPUTED].contains(&kind) || self.backbones.ctors.contains_key(kind)
            }
            role::QUERY => {
                self.queries.ctors.contains_key(kind) || self.composites.contains_key(kind)
            }
            _ => false,
        }
    }

    /// Build a clusterer.
    pub fn clusterer(&self, c: &Component) -> Result<Box<dyn Clusterer>, RegistryError> {
        self.clusterers.build(c)
    }
    /// Build a rehearsal generator.
    pub fn rehearsal(&self, c: &Component) -> Result<Box<dyn RehearsalGenerator>, RegistryError> {
        self.rehearsal.build(c)
    }
    /// Build a classifier.
    pub fn classifier(&self, c: &Component) -> Result<Box<dyn Classifier>, RegistryError> {
        self.classifiers.build(c)
    }
    /// Build a backbone (fetching its weights if needed); `concat` builds each of its parts.
    /// `precomputed` is refused: such features are read from their file, not extracted.
    pub fn backbone(&self, c: &Component) -> Result<Box<dyn FeatureExtractor>, RegistryError> {
        match c.kind.as_str() {
            CONCAT => build_concat(c, self),
            PRECOMPUTED => Err(RegistryError::Build {
                role: role::BACKBONE,
                kind: c.kind.clone(),
                message: "precomputed features are read from a features file (`curio eval --features FILE`, or `file = ...` in [backbone]), not extracted from images".into(),
            }),
            _ => self.backbones.build(c),
        }
    }
    /// Build a query strategy.
    pub fn query(&self, c: &Component) -> Result<Box<dyn QueryStrategy>, RegistryError> {
        if let Some(f) = self.composites.get(&c.kind) {
            return f(c, self);
        }
        self.queries.build(c).map_err(|e| match e {
            RegistryError::UnknownKind { role, kind, .. } => RegistryError::UnknownKind {
                role,
                kind,
                known: self.kinds_of(role::QUERY).join(", "),
            },
            other => other,
        })
    }

    /// The strategy named by `section.params[key]` (a table with a `kind`), or `default` when
    /// the key is absent; returns it with the section less that key. Errors name the key.
    pub fn inner_query(
        &self,
        section: &Component,
        key: &str,
        default: &str,
    ) -> Result<(Box<dyn QueryStrategy>, Component), RegistryError> {
        let mut rest = section.clone();
        let inner = match rest.params.remove(key) {
            None => Component::kind(default),
            Some(v) => v
                .try_into()
                .map_err(|e: toml::de::Error| RegistryError::Params {
                    role: "query strategy",
                    kind: section.kind.clone(),
                    message: format!("{key}: {}", e.message()),
                })?,
        };
        let built = self.query(&inner).map_err(|e| RegistryError::Params {
            role: "query strategy",
            kind: section.kind.clone(),
            message: format!("{key}: {e}"),
        })?;
        Ok((built, rest))
    }

    /// The strategy named by `section.params[key]` if the key is there (as [`Self::inner_query`]),
    /// and the section less that key.
    pub fn optional_inner_query(
        &self,
        section: &Component,
        key: &str,
    ) -> Result<(Option<Box<dyn QueryStrategy>>, Component), RegistryError> {
        if !section.params.contains_key(key) {
            return Ok((None, section.clone()));
        }
        let (q, rest) = self.inner_query(section, key, "")?;
        Ok((Some(q), rest))
    }

    /// Build a learner from its config.
    pub fn learner(&self, cfg: &LearnerConfig) -> Result<Learner, RegistryError> {
        if cfg.max_clusters == Some(0) {
            return Err(curio_core::ParamError::new(
                "learner",
                "max_clusters",
                0,
                "an integer >= 1 (leave it out for no budget)",
            )
            .into());
        }
        if let Some(b) = cfg.rehearsal_budget.filter(|b| b.size() == 0) {
            return Err(curio_core::ParamError::new(
                "learner",
                "rehearsal_budget",
                format!("{b:?}"),
                "a budget >= 1 (leave it out to rehearse everything)",
            )
            .into());
        }
        let threshold = cfg
            .clusterer
            .params
            .get("threshold")
            .and_then(|v| v.as_float().or(v.as_integer().map(|i| i as f64)));
        Ok(Learner::new(
            self.clusterer(&cfg.clusterer)?,
            self.rehearsal(&cfg.rehearsal)?,
            self.classifier(&cfg.classifier)?,
        )
        .with_max_clusters(cfg.max_clusters)
        .with_rehearsal_budget(cfg.rehearsal_budget)
        .with_threshold(threshold))
    }
}

/// The learner's three components and its memory budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearnerConfig {
    /// The clusterer section.
    pub clusterer: Component,
    /// The rehearsal section.
    pub rehearsal: Component,
    /// The classifier section.
    pub classifier: Component,
    /// Cap on the total number of clusters.
    #[serde(default)]
    pub max_clusters: Option<usize>,
    /// Cap on the pseudo-exemplars rehearsed per increment (none: one per image represented).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rehearsal_budget: Option<curio_learner::RehearsalBudget>,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            clusterer: Component::kind("agg-var").with("threshold", 17.5),
            rehearsal: Component::kind("gaussian"),
            classifier: Component::kind("linear"),
            max_clusters: None,
            rehearsal_budget: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builds_every_builtin_and_names_bad_input() {
        let r = Registry::with_builtins();
        for (k, name) in [
            ("curiosity", "curiosity-distance"),
            ("softmax", "softmax"),
            ("random", "random"),
            ("entropy", "entropy"),
            ("margin", "margin"),
            ("disagreement", "disagreement"),
        ] {
            assert_eq!(r.query(&Component::kind(k)).unwrap().name(), name);
        }
        let highest = r.query(&Component::kind("softmax").with("pick", "highest"));
        assert_eq!(highest.unwrap().name(), "softmax-highest");
        let e = r
            .query(&Component::kind("oracle"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("oracle") && e.contains("curiosity"), "{e}");
        let e = r
            .query(&Component::kind("curiosity").with("tua", 1.0))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("tua"), "{e}");
        let e = r
            .clusterer(&Component::kind("agg-var").with("threshold", -2.0))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("threshold") && e.contains("-2"), "{e}");
        let e = r
            .query(&Component::kind("softmax").with("pick", "middle"))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("pick") && e.contains("middle"), "{e}");
        let l = r.learner(&LearnerConfig::default()).unwrap();
        assert_eq!(l.describe(), "agg-var/gaussian/linear");
        let zero = LearnerConfig {
            max_clusters: Some(0),
            ..Default::default()
        };
        let e = r.learner(&zero).err().unwrap().to_string();
        assert!(e.contains("max_clusters") && e.contains('0'), "{e}");
        // A crop larger than the resized image is refused before any weights are fetched.
        let e = r
            .backbone(
                &Component::kind("mobilenet-v2")
                    .with("input_size", 224)
                    .with("resize_shorter", 200),
            )
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("resize_shorter") && e.contains("200") && e.contains("224"),
            "{e}"
        );
    }

    #[test]
    fn composite_strategies_build_their_inner_strategy() {
        let r = Registry::with_builtins();
        let name = |c: Component| {
            r.query(&c)
                .map(|q| (q.name().to_string(), q.reads_labels()))
        };
        assert_eq!(
            name(Component::kind("hybrid")).unwrap(),
            ("hybrid(margin)".into(), false)
        );
        let soft = toml::Table::from_iter([("kind".to_string(), toml::Value::from("softmax"))]);
        assert_eq!(
            name(Component::kind("hybrid").with("inner", soft.clone())).unwrap(),
            ("hybrid(softmax)".into(), false)
        );
        assert_eq!(
            name(Component::kind("oracle-gate").with("inner", soft)).unwrap(),
            ("oracle-gate(softmax)".into(), true)
        );
        assert_eq!(
            name(Component::kind("oracle-novel")).unwrap(),
            ("oracle-novel".into(), true)
        );
        assert_eq!(
            name(Component::kind("novelty")).unwrap(),
            ("novelty".into(), false)
        );
        let curious =
            toml::Table::from_iter([("kind".to_string(), toml::Value::from("curiosity"))]);
        assert_eq!(
            name(
                Component::kind("hybrid")
                    .with("rank", curious)
                    .with("rank_blend", true)
            )
            .unwrap(),
            (
                "hybrid(margin), ranked by novelty + curiosity-distance".into(),
                false
            )
        );
        let e = name(Component::kind("hybrid").with("rank_blend", true))
            .unwrap_err()
            .to_string();
        assert!(e.contains("rank_blend") && e.contains("rank"), "{e}");
        let novel = toml::Table::from_iter([("kind".to_string(), toml::Value::from("novelty"))]);
        assert_eq!(
            name(Component::kind("oracle-gate").with("rank", novel.clone())).unwrap(),
            ("oracle-gate(margin), ranked by novelty".into(), true)
        );
        assert_eq!(
            name(
                Component::kind("oracle-gate")
                    .with("rank", novel.clone())
                    .with("switch", true)
            )
            .unwrap(),
            (
                "oracle-gate(margin), ranked by novelty, or margin where that one is new".into(),
                true
            )
        );
        let e = name(Component::kind("oracle-gate").with("switch", true))
            .unwrap_err()
            .to_string();
        assert!(e.contains("switch") && e.contains("rank"), "{e}");
        for (outer, key) in [
            ("hybrid", "inner"),
            ("hybrid", "rank"),
            ("oracle-gate", "inner"),
            ("oracle-gate", "rank"),
        ] {
            let oracle =
                toml::Table::from_iter([("kind".to_string(), toml::Value::from("oracle-novel"))]);
            let e = name(Component::kind(outer).with(key, oracle))
                .unwrap_err()
                .to_string();
            assert!(
                e.contains(outer)
                    && e.contains(&format!("{key}:"))
                    && e.contains("oracle-novel")
                    && e.contains("labels"),
                "{e}"
            );
        }
        let bad = toml::Table::from_iter([("kind".to_string(), toml::Value::from("curiosty"))]);
        let e = name(Component::kind("hybrid").with("rank", bad))
            .unwrap_err()
            .to_string();
        assert!(e.contains("rank") && e.contains("curiosty"), "{e}");
        let bad = toml::Table::from_iter([("kind".to_string(), toml::Value::from("margn"))]);
        let e = name(Component::kind("hybrid").with("inner", bad))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("inner") && e.contains("margn") && e.contains("margin"),
            "{e}"
        );
        // A wrong value inside a nested table names its field as written.
        let score =
            toml::Table::from_iter([("score".to_string(), toml::Value::from("mahalanobs"))]);
        let e = name(Component::kind("hybrid").with("novelty", score))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("novelty.score") && e.contains("mahalanobs"),
            "{e}"
        );
        let gate = toml::Table::from_iter([("quantile".to_string(), toml::Value::from(2.0))]);
        let e = name(Component::kind("hybrid").with("gate", gate))
            .unwrap_err()
            .to_string();
        assert!(e.contains("gate.quantile") && e.contains('2'), "{e}");
        let e = name(Component::kind("hybrid").with("gat", 1))
            .unwrap_err()
            .to_string();
        assert!(e.contains("gat"), "{e}");
        let e = r
            .query(&Component::kind("orakel"))
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("hybrid") && e.contains("oracle-gate") && e.contains("margin"),
            "{e}"
        );
    }
}
