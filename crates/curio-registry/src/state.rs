//! The learner state file: everything needed to continue learning or predict later.
//!
//! Format (JSON, `format = "curio-learner"`, `version = 1`): the learner config (its three
//! component sections and budget), the class names (a label is an index here), the cluster
//! memory (per class: count, f64 mean and Welford M2 per cluster), the classifier's tensors
//! (name → shape and row-major f32 values), the number of increments, and free-form `extra`
//! fields that tools such as `curio ask` use (the instances asked, the seed). Floats are written
//! in shortest round-trip form, so a saved and loaded learner predicts bit-identically.

use std::path::Path;

use curio_core::{ClassifierState, ClusterMemory};
use curio_learner::Learner;
use serde::{Deserialize, Serialize};

use crate::{LearnerConfig, Registry, RegistryError};

/// Format name in every state file.
pub const STATE_FORMAT: &str = "curio-learner";
/// The version this build writes and reads.
pub const STATE_VERSION: u32 = 1;

/// Errors reading or writing a state file; each names the file.
#[derive(Debug, thiserror::Error)]
pub enum StateError {
    /// Unreadable, damaged or of another format.
    #[error("{path}: {message}")]
    File {
        /// The file.
        path: std::path::PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The learner could not be rebuilt from the saved config.
    #[error(transparent)]
    Registry(#[from] RegistryError),
    /// The saved parameters do not fit the rebuilt components.
    #[error("{path}: {source}")]
    Restore {
        /// The file.
        path: std::path::PathBuf,
        /// The cause.
        source: curio_core::CurioError,
    },
}

/// The contents of a state file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LearnerState {
    /// Always [`STATE_FORMAT`].
    pub format: String,
    /// [`STATE_VERSION`] when written by this build.
    pub version: u32,
    /// The components.
    pub learner: LearnerConfig,
    /// Class names; label i is `class_names[i]`.
    pub class_names: Vec<String>,
    /// Increments learned.
    pub increments: usize,
    /// Cluster statistics.
    pub memory: ClusterMemory,
    /// Classifier parameters.
    pub classifier: ClassifierState,
    /// Tool-specific fields.
    #[serde(default)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

impl LearnerState {
    /// Capture `learner`.
    pub fn capture(learner: &Learner, config: &LearnerConfig, class_names: Vec<String>) -> Self {
        Self {
            format: STATE_FORMAT.into(),
            version: STATE_VERSION,
            learner: config.clone(),
            class_names,
            increments: learner.increments(),
            memory: learner.memory().clone(),
            classifier: learner.classifier().state(),
            extra: Default::default(),
        }
    }

    /// Write atomically to `path`.
    pub fn save(&self, path: &Path) -> Result<(), StateError> {
        let err = |m: String| StateError::File {
            path: path.to_path_buf(),
            message: m,
        };
        let dir = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        std::fs::create_dir_all(dir).map_err(|e| err(e.to_string()))?;
        let tmp = tempfile::NamedTempFile::new_in(dir).map_err(|e| err(e.to_string()))?;
        serde_json::to_writer(std::io::BufWriter::new(tmp.as_file()), self)
            .map_err(|e| err(e.to_string()))?;
        tmp.persist(path).map_err(|e| err(e.error.to_string()))?;
        Ok(())
    }

    /// Read `path`, checking format and version.
    pub fn load(path: &Path) -> Result<Self, StateError> {
        let err = |m: String| StateError::File {
            path: path.to_path_buf(),
            message: m,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let head: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| err(format!("damaged state file: {e}")))?;
        if head.get("format").and_then(|f| f.as_str()) != Some(STATE_FORMAT) {
            return Err(err(format!(
                "not a Curio learner state (expected format \"{STATE_FORMAT}\")"
            )));
        }
        let version = head.get("version").and_then(|v| v.as_u64());
        if version != Some(STATE_VERSION as u64) {
            return Err(err(format!(
                "state file version {version:?}; this build reads version {STATE_VERSION}"
            )));
        }
        serde_json::from_value(head).map_err(|e| err(format!("damaged state file: {e}")))
    }

    /// Rebuild the learner through `registry`.
    pub fn restore(&self, registry: &Registry, path: &Path) -> Result<Learner, StateError> {
        let mut l = registry.learner(&self.learner)?;
        l.restore(self.memory.clone(), &self.classifier, self.increments)
            .map_err(|source| StateError::Restore {
                path: path.to_path_buf(),
                source,
            })?;
        Ok(l)
    }
}
