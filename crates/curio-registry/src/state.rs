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
/// The RNG stream of the learning draws of a learner kept in a state file: its `N`th answer
/// (round `N`, from 0) is learned with `seeded_rng(extra.seed, LEARN_STREAM + N)`, by `curio
/// ask` and by the Python `Learner` alike.
pub const LEARN_STREAM: u64 = 300_000;

/// The learning generator of the round being answered, and the pseudo-exemplars drawn ahead
/// with it: round `round`'s answer is learned with `seeded_rng(seed, LEARN_STREAM + round)`, or
/// with the generator that drew its pseudo-exemplars ahead ([`Learner::draw_ahead`]), which
/// gives the same bits. Shared by `curio ask` and the Python `Learner`.
#[derive(Debug, Default)]
pub struct RoundDraws(Option<curio_core::CurioRng>);

impl RoundDraws {
    /// Draw round `round`'s pseudo-exemplars into `learner` now, with room for `rows` more
    /// rows (those the answer will bring).
    pub fn draw(&mut self, learner: &mut Learner, seed: u64, round: u64, rows: usize) {
        let mut rng = curio_core::seeded_rng(seed, LEARN_STREAM + round);
        learner.draw_ahead(rows, &mut rng);
        self.0 = Some(rng);
    }

    /// Whether the pseudo-exemplars are drawn.
    pub fn is_drawn(&self) -> bool {
        self.0.is_some()
    }

    /// Learn round `round`'s answer with the generator of its draws, or with a fresh one. A
    /// failure drops the draws: a retry starts the round's generator afresh, so it draws afresh.
    pub fn learn(
        &mut self,
        learner: &mut Learner,
        seed: u64,
        round: u64,
        features: curio_core::ndarray::ArrayView2<'_, f32>,
        label: curio_core::Label,
    ) -> curio_core::Result<()> {
        let mut rng = self
            .0
            .take()
            .unwrap_or_else(|| curio_core::seeded_rng(seed, LEARN_STREAM + round));
        learner
            .learn(features, label, &mut rng)
            .inspect_err(|_| learner.discard_ahead())
    }

    /// Drop the draws, e.g. when the round is skipped: no later answer is learned from them.
    pub fn discard(&mut self, learner: &mut Learner) {
        self.0 = None;
        learner.discard_ahead();
    }
}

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
    /// A field holds a value the learner cannot use (wrong length, non-finite, out of range).
    #[error("{path}: invalid state file: `{field}`: {message}")]
    Invalid {
        /// The file.
        path: std::path::PathBuf,
        /// The field, as a path into the JSON (e.g. `memory.classes[1].clusters[0].mean`).
        field: String,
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

    /// Write atomically to `path`; the sha256 (hex) of the bytes written.
    pub fn save(&self, path: &Path) -> Result<String, StateError> {
        let err = |m: String| StateError::File {
            path: path.to_path_buf(),
            message: m,
        };
        let mut digest = String::new();
        curio_core::write_atomic_with(path, |tmp| {
            let f = std::fs::OpenOptions::new().write(true).open(tmp)?;
            let mut w = curio_core::Sha256Writer::new(std::io::BufWriter::new(f));
            serde_json::to_writer(&mut w, self)?;
            digest = w.finish()?;
            Ok(())
        })
        .map_err(|e| err(e.to_string()))?;
        Ok(digest)
    }

    /// Read `path`, checking format and version.
    pub fn load(path: &Path) -> Result<Self, StateError> {
        Self::load_with_digest(path).map(|(s, _)| s)
    }

    /// [`LearnerState::load`], with the sha256 (hex) of the bytes read: the digest
    /// [`LearnerState::save`] returns for the same file.
    pub fn load_with_digest(path: &Path) -> Result<(Self, String), StateError> {
        let err = |m: String| StateError::File {
            path: path.to_path_buf(),
            message: m,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let digest = curio_core::sha256_hex(text.as_bytes());
        let head: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| err(format!("damaged state file: {e}")))?;
        if head.get("format").and_then(|f| f.as_str()) != Some(STATE_FORMAT) {
            return Err(err(format!(
                "not a Curio learner state (expected format \"{STATE_FORMAT}\")"
            )));
        }
        let version = head.get("version").and_then(|v| v.as_u64());
        if version != Some(STATE_VERSION as u64) {
            let theirs = match head.get("version") {
                Some(v) => format!("version {v}"),
                None => "no version".into(),
            };
            return Err(err(format!(
                "state file of {theirs}; this build reads version {STATE_VERSION}"
            )));
        }
        let state: Self =
            serde_json::from_value(head).map_err(|e| err(format!("damaged state file: {e}")))?;
        state
            .validate()
            .map_err(|(field, message)| StateError::Invalid {
                path: path.to_path_buf(),
                field,
                message,
            })?;
        Ok((state, digest))
    }

    /// Every field the learner will index or allocate from, checked: `(field, what is wrong)`.
    pub fn validate(&self) -> Result<(), (String, String)> {
        /// Pseudo-rehearsal draws `count` vectors per cluster: bound what a file can make it allocate.
        const MAX_VALUES: u128 = 1 << 32;
        /// Counters a file gives: far above any real run, far below an overflow.
        const MAX_COUNT: u64 = 1 << 40;
        let m = &self.memory;
        let n_classes = m.classes.len();
        let bad = |f: String, msg: String| Err((f, msg));
        for (i, name) in self.class_names.iter().enumerate() {
            if self.class_names[..i].contains(name) {
                return bad(
                    format!("class_names[{i}]"),
                    format!("`{name}` appears twice"),
                );
            }
        }
        if self.increments as u64 > MAX_COUNT {
            return bad(
                "increments".into(),
                format!("{}: at most {MAX_COUNT}", self.increments),
            );
        }
        // What `curio ask`, `curio label-studio` and the Python `Learner` read from `extra`.
        for key in ["round", "seed"] {
            match self.extra.get(key) {
                None => {}
                Some(v) if key == "seed" && v.is_u64() => {}
                Some(v) if v.as_u64().is_some_and(|r| r <= MAX_COUNT) => {}
                Some(v) => {
                    let want = if key == "seed" {
                        "a non-negative integer".to_string()
                    } else {
                        format!("an integer from 0 to {MAX_COUNT}")
                    };
                    return bad(format!("extra.{key}"), format!("{v}: expected {want}"));
                }
            }
        }
        if let Some(v) = self.extra.get("asked") {
            let ok = v
                .as_array()
                .is_some_and(|a| a.iter().all(|x| x.is_string()));
            if !ok {
                return bad(
                    "extra.asked".into(),
                    format!("{v}: expected a list of instance names"),
                );
            }
        }
        if n_classes > 0 && m.dim == 0 {
            return bad("memory.dim".into(), "0 with classes learned".into());
        }
        let mut represented: u128 = 0;
        for (i, class) in m.classes.iter().enumerate() {
            let at = format!("memory.classes[{i}]");
            if !self.class_names.is_empty() && class.label >= self.class_names.len() {
                return bad(
                    format!("{at}.label"),
                    format!(
                        "{} but there are {} class_names",
                        class.label,
                        self.class_names.len()
                    ),
                );
            }
            if m.classes[..i].iter().any(|c| c.label == class.label) {
                return bad(
                    format!("{at}.label"),
                    format!("{} appears twice", class.label),
                );
            }
            for (k, c) in class.clusters.iter().enumerate() {
                let at = format!("{at}.clusters[{k}]");
                if c.count == 0 {
                    return bad(format!("{at}.count"), "0".into());
                }
                represented += c.count as u128;
                for (name, v) in [("mean", &c.mean), ("m2", &c.m2)] {
                    if v.len() != m.dim {
                        return bad(
                            format!("{at}.{name}"),
                            format!("{} values, memory.dim is {}", v.len(), m.dim),
                        );
                    }
                    if let Some(x) = v
                        .iter()
                        .find(|x| !x.is_finite() || (name == "m2" && **x < 0.0))
                    {
                        return bad(format!("{at}.{name}"), format!("holds {x}"));
                    }
                }
            }
        }
        if represented * m.dim as u128 > MAX_VALUES {
            return bad(
                "memory.classes[*].clusters[*].count".into(),
                format!("{represented} vectors of {} values would be replayed; at most {MAX_VALUES} values", m.dim),
            );
        }
        if n_classes == 0 {
            if let Some(name) = self.classifier.tensors.keys().next() {
                return bad(
                    format!("classifier.tensors.{name}"),
                    "a fitted head, but the memory holds no class".into(),
                );
            }
        }
        for (name, (shape, v)) in &self.classifier.tensors {
            let at = format!("classifier.tensors.{name}");
            let size = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
            if size != Some(v.len()) {
                return bad(at, format!("shape {shape:?} but {} values", v.len()));
            }
            if let Some(x) = v.iter().find(|x| !x.is_finite()) {
                return bad(at, format!("holds {x}"));
            }
            let want: Option<Vec<usize>> = match name.as_str() {
                "weight" => Some(vec![n_classes, m.dim]),
                "bias" => Some(vec![n_classes]),
                _ => None,
            };
            if let Some(w) = want {
                if shape != &w {
                    return bad(at, format!("shape {shape:?}, the memory needs {w:?}"));
                }
            }
            if name == "centroids" && (shape.len() != 2 || shape[1] != m.dim) {
                return bad(
                    at,
                    format!(
                        "shape {shape:?}, the memory's vectors have {} values",
                        m.dim
                    ),
                );
            }
            if name == "owner" {
                if let Some(o) = v
                    .iter()
                    .find(|&&o| o < 0.0 || o.fract() != 0.0 || o as usize >= n_classes)
                {
                    return bad(at, format!("owner {o}, but there are {n_classes} classes"));
                }
            }
        }
        Ok(())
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// A learner that learned two tiny classes, saved; and its JSON.
    fn saved(dir: &Path) -> (std::path::PathBuf, serde_json::Value) {
        let registry = Registry::with_builtins();
        let cfg = LearnerConfig::default();
        let mut l = registry.learner(&cfg).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        l.learn(
            ndarray::array![[0.0f32, 1.0, 2.0], [0.5, 1.0, 2.0]].view(),
            0,
            &mut rng,
        )
        .unwrap();
        l.learn(ndarray::array![[9.0f32, 8.0, 7.0]].view(), 1, &mut rng)
            .unwrap();
        let s = LearnerState::capture(&l, &cfg, vec!["a".into(), "b".into()]);
        let p = dir.join("s.json");
        s.save(&p).unwrap();
        let v = serde_json::to_value(&s).unwrap();
        (p, v)
    }

    #[test]
    fn loading_gives_the_digest_saving_gave() {
        let dir = tempfile::tempdir().unwrap();
        let (p, _) = saved(dir.path());
        let (s, digest) = LearnerState::load_with_digest(&p).unwrap();
        assert_eq!(digest, curio_core::sha256_hex(&std::fs::read(&p).unwrap()));
        assert_eq!(s.save(&dir.path().join("again.json")).unwrap(), digest);
    }

    #[test]
    fn a_loaded_state_is_validated_field_by_field() {
        let dir = tempfile::tempdir().unwrap();
        let (p, good) = saved(dir.path());
        let loaded = LearnerState::load(&p).unwrap();
        assert_eq!(serde_json::to_value(&loaded).unwrap(), good);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&p).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o644);
        }
        let broken = |edit: &dyn Fn(&mut serde_json::Value)| {
            let mut v = good.clone();
            edit(&mut v);
            std::fs::write(&p, v.to_string()).unwrap();
            LearnerState::load(&p).unwrap_err().to_string()
        };
        let c0 = "/memory/classes/0/clusters/0";
        type Edit<'a> = Box<dyn Fn(&mut serde_json::Value) + 'a>;
        let cases: Vec<(Edit<'_>, &str)> = vec![
            (
                Box::new(|v| {
                    v.pointer_mut(&format!("{c0}/mean"))
                        .unwrap()
                        .as_array_mut()
                        .unwrap()
                        .pop()
                        .map(|_| ())
                        .unwrap()
                }),
                "memory.classes[0].clusters[0].mean`: 2 values, memory.dim is 3",
            ),
            (
                Box::new(|v| {
                    *v.pointer_mut(&format!("{c0}/count")).unwrap() = 4_000_000_000u64.into()
                }),
                "count`",
            ),
            (
                Box::new(|v| *v.pointer_mut(&format!("{c0}/count")).unwrap() = 0.into()),
                "count`: 0",
            ),
            (
                Box::new(|v| *v.pointer_mut(&format!("{c0}/m2/1")).unwrap() = (-1.0).into()),
                "m2`: holds -1",
            ),
            (
                Box::new(|v| *v.pointer_mut("/memory/classes/1/label").unwrap() = 5.into()),
                "label`: 5 but there are 2 class_names",
            ),
            (
                Box::new(|v| *v.pointer_mut("/memory/classes/1/label").unwrap() = 0.into()),
                "appears twice",
            ),
            (
                Box::new(|v| {
                    *v.pointer_mut("/classifier/tensors/weight/0").unwrap() =
                        serde_json::json!([3, 3])
                }),
                "classifier.tensors.weight`: shape [3, 3] but 6 values",
            ),
            (
                Box::new(|v| {
                    *v.pointer_mut("/classifier/tensors/weight/0").unwrap() =
                        serde_json::json!([3, 2]);
                }),
                "classifier.tensors.weight`: shape [3, 2], the memory needs [2, 3]",
            ),
            (
                Box::new(|v| v["class_names"] = serde_json::json!(["a", "a"])),
                "class_names[1]`: `a` appears twice",
            ),
            (
                Box::new(|v| v["increments"] = u64::MAX.into()),
                "increments`: 18446744073709551615: at most",
            ),
            (
                Box::new(|v| v["extra"] = serde_json::json!({ "round": -1 })),
                "extra.round`: -1: expected an integer from 0",
            ),
            (
                Box::new(|v| v["extra"] = serde_json::json!({ "round": u64::MAX })),
                "extra.round`: 18446744073709551615",
            ),
            (
                Box::new(|v| v["extra"] = serde_json::json!({ "seed": "x" })),
                "extra.seed`",
            ),
            (
                Box::new(|v| v["extra"] = serde_json::json!({ "asked": [1, 2] })),
                "extra.asked`: [1,2]: expected a list of instance names",
            ),
            (
                Box::new(|v| v["version"] = 7.into()),
                "state file of version 7; this build reads version",
            ),
        ];
        for (edit, want) in cases {
            let e = broken(edit.as_ref());
            assert!(
                e.contains("s.json") && e.contains(want),
                "{e}\nwanted: {want}"
            );
        }
    }

    #[test]
    fn mutated_state_files_are_errors_never_panics() {
        let dir = tempfile::tempdir().unwrap();
        let (p, _) = saved(dir.path());
        let base = std::fs::read(&p).unwrap();
        let registry = Registry::with_builtins();
        let x = ndarray::array![[0.0f32, 1.0, 2.0]];
        // Loading, and for what loads, restoring and predicting: nothing may panic.
        let parse = |b: &[u8]| {
            std::fs::write(&p, b).unwrap();
            let s = LearnerState::load(&p)?;
            let l = s.restore(&registry, &p)?;
            let _ = l.predict(x.view());
            Ok::<_, StateError>(())
        };
        curio_testkit::never_panics(31, &base, 1500, parse).unwrap();
    }

    #[test]
    fn a_head_without_classes_is_refused_and_an_empty_learner_does_not_predict() {
        let dir = tempfile::tempdir().unwrap();
        let (p, good) = saved(dir.path());
        // No classes, but a [0, 3] weight and a [0] bias: a head for nothing.
        let mut v = good.clone();
        *v.pointer_mut("/memory/classes").unwrap() = serde_json::json!([]);
        *v.pointer_mut("/class_names").unwrap() = serde_json::json!([]);
        let t = v.pointer_mut("/classifier/tensors").unwrap();
        t["weight"] = serde_json::json!([[0, 3], []]);
        t["bias"] = serde_json::json!([[0], []]);
        std::fs::write(&p, v.to_string()).unwrap();
        let e = LearnerState::load(&p).unwrap_err().to_string();
        assert!(
            e.contains("s.json") && e.contains("classifier.tensors") && e.contains("no class"),
            "{e}"
        );
        // A learner that has learned nothing refuses to predict, naming why.
        let l = Registry::with_builtins()
            .learner(&LearnerConfig::default())
            .unwrap();
        let e = l
            .predict(ndarray::array![[0.0f32, 1.0, 2.0]].view())
            .unwrap_err()
            .to_string();
        assert!(e.contains("no class"), "{e}");
    }
}
