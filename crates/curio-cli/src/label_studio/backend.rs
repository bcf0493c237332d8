//! The learner behind `curio label-studio`: features of each task's images (cached by content),
//! the strategy's ranking of the tasks, the learner's guesses, and learning each annotation
//! once, the state file written before the webhook is answered.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use curio_core::{seeded_rng, Candidate, FeatureExtractor, QueryStrategy};
use curio_features::ContentCache;
use curio_label_studio::{Annotation, Decision, ImageStore, Ledger, Task};
use curio_learner::Learner;
use curio_registry::{LearnerState, Registry, RoundDraws};
use ndarray::Array2;
use serde::{Deserialize, Serialize};

use crate::session::{Session, ASK_STREAM};

/// A refusal to tell the caller, with its HTTP status.
#[derive(Debug, thiserror::Error)]
#[error("{message}")]
pub struct Reject {
    /// 4xx.
    pub status: u16,
    /// What is wrong, as the caller wrote it.
    pub message: String,
}

fn reject(status: u16, message: impl Into<String>) -> anyhow::Error {
    Reject {
        status,
        message: message.into(),
    }
    .into()
}

/// A task Curio scored: its images as the task names them, and their content's sha256.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Scored {
    images: Vec<String>,
    sha256: Vec<String>,
}

/// The tasks scored so far (`STATE.tasks.json`): an annotation is learned only for a task Curio
/// scored, from the features it scored.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
struct TaskFile {
    extractor: String,
    tasks: BTreeMap<u64, Scored>,
}

/// One task's prediction, before it is written as Label Studio's JSON.
#[derive(Debug, Clone, PartialEq)]
pub struct Ranked {
    /// The task.
    pub task: u64,
    /// The learner's guess and its probability.
    pub guess: Option<(String, f64)>,
    /// Lower = asked about first.
    pub score: f64,
}

/// What a webhook changed.
#[derive(Debug, Clone, PartialEq)]
pub enum Taken {
    /// The annotation taught this class (`new`: a class Curio had not seen).
    Learned { class: String, new: bool },
    /// A skip, recorded.
    Skipped,
    /// A repeated delivery or an update that keeps the label.
    Unchanged,
}

/// The backend's learner and what it knows of the project's tasks.
pub struct Backend {
    path: PathBuf,
    tasks_path: PathBuf,
    state: LearnerState,
    learner: Learner,
    strategy: Box<dyn QueryStrategy>,
    net: Box<dyn FeatureExtractor>,
    seed: u64,
    round: u64,
    ledger: Ledger,
    tasks: TaskFile,
    features: HashMap<String, Vec<f32>>,
    cache: ContentCache,
    /// Where images are read from.
    pub store: ImageStore,
    version: String,
    /// The learner changed since [`Backend::warm`] last ran.
    cold: bool,
}

/// A strategy's score (higher = ask first) as a Label Studio score in (0, 1), lower = ask
/// first: `1/2 - atan(s)/pi`, strictly decreasing, written so that large scores keep their
/// order (no cancellation).
pub fn ask_order(s: f64) -> f64 {
    if s > 1.0 {
        (1.0 / s).atan() / std::f64::consts::PI
    } else {
        0.5 - s.atan() / std::f64::consts::PI
    }
}

/// Label Studio's model version: the first 16 hex digits of the state file's sha256.
fn version_of(digest: &str) -> String {
    digest[..16.min(digest.len())].to_string()
}

fn sidecar(state: &Path) -> PathBuf {
    let mut name = state.file_name().unwrap_or_default().to_os_string();
    name.push(".tasks.json");
    state.with_file_name(name)
}

impl Backend {
    /// Open (or start, calibrating on the config's data set when it asks to) the state at
    /// `state_path`, with the config's learner, backbone and first strategy. A state made with
    /// another learner config or another backbone is refused, naming both.
    pub fn open(
        cfg: &mut curio_eval::EvalConfig,
        cache: &Path,
        state_path: &Path,
        seed: u64,
        store: ImageStore,
        registry: &Registry,
    ) -> Result<Self> {
        let strategy = Session::strategy(cfg, registry)?;
        let (section, _) = cfg.backbone_section(cache)?;
        let net = registry
            .backbone(&section)
            .map_err(|e| cfg.origin.locate("[backbone]", e))?;
        let extractor = format!("{} {}", net.name(), net.fingerprint());
        let (state, digest) = if state_path.exists() {
            let (s, digest) = LearnerState::load_with_digest(state_path)?;
            Session::check_learner(&s, cfg, state_path)?;
            Session::check_extractor(&s, &extractor, state_path)?;
            (s, digest)
        } else {
            let written = serde_json::to_value(&cfg.learner)?;
            if cfg.calibrate.is_some() {
                let prep = curio_eval::prepare(cfg, cache, registry, true)?;
                curio_eval::calibrate(cfg, &prep)?;
            }
            let s = Session::new_state(cfg, written, registry, &extractor, seed)?;
            let digest = s.save(state_path)?;
            (s, digest)
        };
        Self::start(
            state_path, state, &digest, strategy, net, cache, store, registry,
        )
    }

    /// The backend of `state` (already on disk at `state_path`, whose bytes have the sha256
    /// `digest`), scoring with `strategy` and extracting with `net` (features cached under
    /// `cache`).
    #[allow(clippy::too_many_arguments)]
    pub fn start(
        state_path: &Path,
        state: LearnerState,
        digest: &str,
        strategy: Box<dyn QueryStrategy>,
        net: Box<dyn FeatureExtractor>,
        cache: &Path,
        store: ImageStore,
        registry: &Registry,
    ) -> Result<Self> {
        let extractor = format!("{} {}", net.name(), net.fingerprint());
        let learner = state.restore(registry, state_path)?;
        let seed = state
            .extra
            .get("seed")
            .and_then(|v| v.as_u64())
            .context("state file lacks extra.seed")?;
        let round = state
            .extra
            .get("round")
            .and_then(|v| v.as_u64())
            .unwrap_or(0);
        let ledger: Ledger = match state.extra.get("label_studio") {
            Some(v) => serde_json::from_value(v.clone())
                .with_context(|| format!("{}: extra.label_studio", state_path.display()))?,
            None => Ledger::default(),
        };
        let tasks_path = sidecar(state_path);
        let tasks = if tasks_path.exists() {
            let t: TaskFile = serde_json::from_slice(&std::fs::read(&tasks_path)?)
                .with_context(|| tasks_path.display().to_string())?;
            if t.extractor == extractor {
                t
            } else {
                TaskFile::default()
            }
        } else {
            TaskFile::default()
        };
        let cache = ContentCache::new(cache, net.as_ref(), &net.fingerprint());
        let version = version_of(digest);
        Ok(Self {
            path: state_path.to_path_buf(),
            tasks_path,
            state,
            learner,
            strategy,
            net,
            seed,
            round,
            ledger,
            tasks: TaskFile { extractor, ..tasks },
            features: HashMap::new(),
            cache,
            store,
            version,
            cold: true,
        })
    }

    /// Once the learner has changed (and the request that changed it is answered): let the
    /// strategy choose once, among a cluster mean of the memory, so that what it computes
    /// from the memory alone (the hybrid's learned threshold) is ready for the next
    /// `/predict`.
    pub fn warm(&mut self) {
        if !std::mem::take(&mut self.cold) {
            return;
        }
        let memory = self.learner.memory();
        let Some(mean) = memory.classes.iter().flat_map(|c| &c.clusters).next() else {
            return;
        };
        let x = Array2::from_shape_fn((1, mean.mean.len()), |(_, d)| mean.mean[d] as f32);
        let c = [Candidate::new(0, x.view())];
        let mut rng = seeded_rng(self.seed, ASK_STREAM + self.round);
        let _ = self.strategy.select(&self.learner, &c, 1, &mut rng);
    }

    /// Take `task` as scored, its images (as tasks name them) with these sha256 digests, whose
    /// features are in the cache (the benchmark's tasks, made without images).
    pub fn scored(&mut self, task: u64, images: Vec<String>, sha256: Vec<String>) {
        self.tasks.tasks.insert(task, Scored { images, sha256 });
    }

    /// Label Studio's model version: the first 16 hex digits of the state file's sha256.
    pub fn version(&self) -> &str {
        &self.version
    }

    /// The class names learned, in label order.
    pub fn class_names(&self) -> &[String] {
        &self.state.class_names
    }

    /// Whether the features of the image with sha256 `digest` are in memory, reading them
    /// from the cache into memory when they are there.
    fn held(&mut self, digest: &str) -> bool {
        if self.features.contains_key(digest) {
            return true;
        }
        match self.cache.get(digest) {
            Some(f) => {
                self.features.insert(digest.to_string(), f);
                true
            }
            None => false,
        }
    }

    /// The features of images given as (task, reference, sha256, bytes): from memory, the
    /// cache, or the backbone (undecodable bytes are refused naming the task and the image).
    fn features_of(&mut self, images: &[(u64, String, String, Option<Vec<u8>>)]) -> Result<()> {
        let (mut digests, mut decoded): (Vec<String>, Vec<image::RgbImage>) = Default::default();
        for (task, reference, digest, bytes) in images {
            if digests.contains(digest) || self.held(digest) {
                continue;
            }
            let bytes = match bytes {
                Some(b) => b.clone(),
                None => self
                    .store
                    .fetch(reference)
                    .map_err(|e| reject(422, format!("task {task}: {e}")))?,
            };
            let img = image::load_from_memory(&bytes).map_err(|e| {
                reject(
                    422,
                    format!("task {task}: image `{reference}` cannot be decoded: {e}"),
                )
            })?;
            digests.push(digest.clone());
            decoded.push(img.to_rgb8());
        }
        for (ds, imgs) in digests.chunks(32).zip(decoded.chunks(32)) {
            let x = self.net.extract(imgs)?;
            for (digest, row) in ds.iter().zip(x.rows()) {
                let row = row.to_vec();
                if row.iter().any(|v| !v.is_finite()) {
                    bail!(
                        "{} gave features that are not finite for an image of digest {digest}",
                        self.net.name()
                    );
                }
                self.cache.put(digest, &row)?;
                self.features.insert(digest.clone(), row);
            }
        }
        Ok(())
    }

    fn matrix(&self, digests: &[String]) -> Array2<f32> {
        let dim = self.net.dim();
        let mut x = Array2::zeros((digests.len(), dim));
        for (mut row, d) in x.rows_mut().into_iter().zip(digests) {
            row.assign(&ndarray::ArrayView1::from(&self.features[d][..]));
        }
        x
    }

    /// Score `tasks`: every image is read and its features found before anything is ranked (a
    /// task whose image cannot be fetched or decoded is refused, naming both). A task scored
    /// before with the same image references is not fetched again.
    pub fn predict(&mut self, tasks: &[Task]) -> Result<Vec<Ranked>> {
        let mut images = Vec::new();
        let mut scored = Vec::new();
        for t in tasks {
            let known = self
                .tasks
                .tasks
                .get(&t.id)
                .filter(|s| s.images == t.images)
                .cloned();
            let sha256: Vec<String> = match known {
                Some(s) if s.sha256.iter().all(|d| self.held(d)) => {
                    for (r, d) in s.images.iter().zip(&s.sha256) {
                        images.push((t.id, r.clone(), d.clone(), None));
                    }
                    s.sha256.clone()
                }
                _ => {
                    let mut ds = Vec::new();
                    for r in &t.images {
                        let bytes = self
                            .store
                            .fetch(r)
                            .map_err(|e| reject(422, format!("task {}: {e}", t.id)))?;
                        let d = curio_core::sha256_hex(&bytes);
                        images.push((t.id, r.clone(), d.clone(), Some(bytes)));
                        ds.push(d);
                    }
                    ds
                }
            };
            scored.push(Scored {
                images: t.images.clone(),
                sha256,
            });
        }
        self.features_of(&images)?;
        let xs: Vec<Array2<f32>> = scored.iter().map(|s| self.matrix(&s.sha256)).collect();
        let cands: Vec<Candidate<'_>> = tasks
            .iter()
            .zip(&xs)
            .map(|(t, x)| Candidate::new(t.id as usize, x.view()))
            .collect();
        let n = cands.len();
        let sel = curio_core::select_checked(
            self.strategy.as_ref(),
            &self.learner,
            &cands,
            n,
            &mut seeded_rng(self.seed, ASK_STREAM + self.round),
        )?;
        // A strategy that scores each task on its own: its score mapped into (0, 1), higher
        // lower, comparable across requests; one that chooses jointly (or at random): the rank
        // within this request over the count, in [0, 1).
        let mut score = vec![1.0; n];
        match &sel.scores {
            Some(s) if sel.chosen == curio_core::top_k(s, n) && s.iter().all(|v| v.is_finite()) => {
                for (k, &v) in s.iter().enumerate() {
                    score[k] = ask_order(v);
                }
            }
            _ => {
                for (rank, &k) in sel.chosen.iter().enumerate() {
                    score[k] = rank as f64 / n.max(1) as f64;
                }
            }
        }
        let mut out = Vec::with_capacity(n);
        for (k, t) in tasks.iter().enumerate() {
            let guess =
                crate::session::guess(&self.learner, &self.state.class_names, xs[k].view())?;
            out.push(Ranked {
                task: t.id,
                guess,
                score: score[k],
            });
        }
        let mut changed = false;
        for (t, s) in tasks.iter().zip(scored) {
            if self.tasks.tasks.get(&t.id) != Some(&s) {
                self.tasks.tasks.insert(t.id, s);
                changed = true;
            }
        }
        if changed {
            curio_core::write_atomic(&self.tasks_path, &serde_json::to_vec(&self.tasks)?)
                .with_context(|| self.tasks_path.display().to_string())?;
        }
        Ok(out)
    }

    /// Take an annotation: learn it (a new class name makes a new class), record a skip, or
    /// refuse it, by the [`Ledger`]. What it taught is on disk before this returns.
    pub fn annotate(&mut self, a: &Annotation) -> Result<Taken> {
        let decision = self.ledger.decide(a);
        let label = match decision {
            Decision::Unchanged => return Ok(Taken::Unchanged),
            Decision::Refuse(m) => return Err(reject(409, m)),
            Decision::Skip => None,
            Decision::Learn(l) => Some(l),
        };
        let Some(scored) = self.tasks.tasks.get(&a.task).cloned() else {
            return Err(reject(
                404,
                format!(
                    "annotation {} is of task {}, which Curio never scored: ask for its prediction first (nothing learned)",
                    a.id, a.task
                ),
            ));
        };
        let mut names = self.state.class_names.clone();
        let mut new = false;
        let mut ledger = self.ledger.clone();
        ledger.record(a, label.as_deref());
        if let Some(l) = &label {
            let images: Vec<_> = scored
                .images
                .iter()
                .zip(&scored.sha256)
                .map(|(r, d)| (a.task, r.clone(), d.clone(), None))
                .collect();
            self.features_of(&images)?;
            let x = self.matrix(&scored.sha256);
            let (label_id, added) = crate::session::label_for(&mut names, l);
            new = added;
            RoundDraws::default().learn(
                &mut self.learner,
                self.seed,
                self.round,
                x.view(),
                label_id,
            )?;
        }
        let round = self.round + 1;
        let ledger_json = serde_json::to_value(&ledger)?;
        let (next, digest) = crate::session::save_round(
            &mut self.learner,
            &self.state,
            names,
            &self.path,
            label.is_some(),
            |extra| {
                extra.insert("round".into(), round.into());
                extra.insert("label_studio".into(), ledger_json);
            },
        )?;
        self.version = version_of(&digest);
        self.state = next;
        self.round = round;
        self.ledger = ledger;
        Ok(match label {
            Some(class) => Taken::Learned { class, new },
            None => Taken::Skipped,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::ask_order;

    #[test]
    fn ask_order_keeps_the_strategys_order_inverted_in_the_unit_interval() {
        let s = [
            -1e9,
            -300.0,
            -2.5,
            -1.0,
            0.0,
            0.3,
            1.0,
            1.0 + 1e-9,
            7.0,
            1e6,
            1e6 + 1.0,
            1e12,
        ];
        let o: Vec<f64> = s.iter().map(|&v| ask_order(v)).collect();
        for w in o.windows(2) {
            assert!(w[0] > w[1], "{o:?}");
        }
        assert!(o.iter().all(|&v| v > 0.0 && v < 1.0), "{o:?}");
        assert_eq!(ask_order(0.0), 0.5);
        assert!((ask_order(1.0) - 0.25).abs() < 1e-15);
    }
}
