//! Curio's component registry: the one place that knows every implementation (clusterers,
//! rehearsal generators, classifiers, query strategies and backbones).
//!
//! A component is configured as a TOML table `{ kind = "...", <its parameters> }`. The
//! [`Registry`] maps each kind to a constructor that deserialises the parameters (unknown fields
//! rejected), checks them and returns the trait object. Third-party crates add their own kinds
//! with [`Registry::register_query`] (and its siblings) and are then usable from config files with
//! no change to Curio's crates.
#![deny(missing_docs)]

mod backbones;
mod component;
mod queries;
mod state;

pub use backbones::{BackboneParams, CONCAT, PRECOMPUTED};
pub use component::{parse_params, role, Component, RegistryError};

use backbones::{build_backbone, build_concat, build_onnx, network_params};
use component::deserialize_params;
use queries::{gated_parts, NoParams, OracleGateParams, OracleNovelParams, SoftmaxParams};

pub use state::{LearnerState, RoundDraws, StateError, LEARN_STREAM, STATE_FORMAT, STATE_VERSION};

use std::collections::BTreeMap;

use curio_core::{Classifier, Clusterer, FeatureExtractor, QueryStrategy, RehearsalGenerator};
use curio_learner::Learner;
use serde::{Deserialize, Serialize};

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

/// Register `kind => Params` pairs in a table: each kind deserialises and checks its params.
macro_rules! register {
    ($table:expr, $($kind:literal => $p:ty),+ $(,)?) => {{
        let role = $table.role;
        $( $table.ctors.insert($kind.into(), Box::new(move |c: &Component| Ok(Box::new(parse_params::<$p>(role, c)?) as Box<_>))); )+
    }};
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
    /// Check a backbone section's parameters without building it (no weights read): those of
    /// the built-in networks; other kinds are checked when built.
    pub fn check_backbone(&self, c: &Component) -> Result<(), RegistryError> {
        match c.kind.as_str() {
            "efficientnet-lite0" | "mobilenet-v2" | "resnet18" => network_params(c).map(drop),
            _ => Ok(()),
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
