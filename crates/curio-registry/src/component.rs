//! A component as a config section names it, the errors of building one, and reading its
//! parameters.

use curio_core::Checked;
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
pub(crate) fn deserialize_params<P: DeserializeOwned>(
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
