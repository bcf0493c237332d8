//! One teaching session of `curio ask`, shared by the terminal and the web page: the learner
//! state file, the question in force, and learning each answer (the state written atomically
//! before the next question exists).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use curio_core::{seeded_rng, QueryStrategy};
use curio_learner::Learner;
use curio_registry::{LearnerState, Registry, RoundDraws};

/// Streams of the state's seed: one per round and purpose, so a continued session draws exactly
/// what an uninterrupted one would.
pub const POOL_STREAM: u64 = 100_000;
/// See [`POOL_STREAM`]. The answers are learned with `curio_registry::LEARN_STREAM`
/// ([`RoundDraws`]), as by the Python `Learner`.
pub const ASK_STREAM: u64 = 200_000;

mod images;
mod question;

pub use images::QuestionImages;
pub use question::{count, Progress, Question};

/// Why an answer was not learned.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refused {
    /// It answers a question that is no longer open (answered already, or never asked).
    #[error("question {0} is not the open question (answered already?)")]
    NotOpen(u64),
}

/// The session.
pub struct Session<'a> {
    prep: &'a curio_eval::Prepared,
    path: PathBuf,
    state: LearnerState,
    learner: Learner,
    strategy: Box<dyn QueryStrategy>,
    seed: u64,
    round: u64,
    asked: Vec<String>,
    open: Option<Question>,
    /// Candidates drawn per question (`protocol.candidates`).
    candidates: usize,
    /// The ids the strategy sees (fixed by the seed for the whole session).
    ids: curio_eval::CandidateIds,
    /// IDX files read for [`QuestionImages::open_image`].
    idx: curio_data::IdxCache,
    /// The open question's pseudo-exemplars drawn ahead ([`Session::draw_ahead_while`]; only
    /// the open question is drawn for, and answering it takes them).
    ahead: RoundDraws,
    /// The state before the last answer or skip of this session, for [`Session::undo`].
    previous: Option<LearnerState>,
}

fn extra_u64(s: &LearnerState, key: &str) -> Option<u64> {
    s.extra.get(key).and_then(|v| v.as_u64())
}

/// The instances a state was told about, in order.
fn asked_of(s: &LearnerState) -> Vec<String> {
    s.extra
        .get("asked")
        .and_then(|a| serde_json::from_value(a.clone()).ok())
        .unwrap_or_default()
}

/// The learner's guess for an instance (one row per image): the class of the highest mean
/// probability over its images, by name, and that probability; `None` before anything is
/// learned.
pub fn guess(
    learner: &Learner,
    class_names: &[String],
    features: ndarray::ArrayView2<'_, f32>,
) -> Result<Option<(String, f64)>> {
    let labels = learner.labels();
    if labels.is_empty() {
        return Ok(None);
    }
    let p = learner.predict_proba(features)?;
    let mean = p
        .mean_axis(ndarray::Axis(0))
        .context("an instance without images")?;
    let best = (0..mean.len()).fold(0, |b, j| if mean[j] > mean[b] { j } else { b });
    let name = class_names
        .get(labels[best])
        .cloned()
        .unwrap_or_else(|| "?".into());
    Ok(Some((name, mean[best] as f64)))
}

/// The label of the class `name` in `names`, added at the end when new; and whether it was.
pub(crate) fn label_for(names: &mut Vec<String>, name: &str) -> (usize, bool) {
    match names.iter().position(|c| c == name) {
        Some(l) => (l, false),
        None => {
            names.push(name.to_string());
            (names.len() - 1, true)
        }
    }
}

/// The state after a round: `learner` (which learned the round's answer when `learned`) with
/// `names` and `before`'s extra changed by `edit`, written atomically to `path`; it and the
/// sha256 of what was written. When writing fails the learner is put back as `before` holds it,
/// so nothing is learned that is not on disk. Shared by `curio ask` and `curio label-studio`.
pub(crate) fn save_round(
    learner: &mut Learner,
    before: &LearnerState,
    names: Vec<String>,
    path: &Path,
    learned: bool,
    edit: impl FnOnce(&mut serde_json::Map<String, serde_json::Value>),
) -> Result<(LearnerState, String)> {
    let mut next = LearnerState::capture(learner, &before.learner, names);
    next.extra = before.extra.clone();
    edit(&mut next.extra);
    match next.save(path) {
        Ok(digest) => Ok((next, digest)),
        Err(e) => {
            if learned {
                learner.restore(before.memory.clone(), &before.classifier, before.increments)?;
            }
            Err(e.into())
        }
    }
}

/// The extractor that made the features (its name and weights fingerprint), when known.
fn extractor_id(prep: &curio_eval::Prepared) -> Option<String> {
    prep.features
        .as_ref()
        .map(|(_, m)| format!("{} {}", m.backbone, m.weight_sha256))
}

/// What the features are: backbone, weights, data set and split, and the instances.
fn features_id(prep: &curio_eval::Prepared) -> String {
    let what = match &prep.features {
        Some((_, m)) => format!(
            "{} features (weights {}) of {} ({})",
            m.backbone,
            &m.weight_sha256[..12.min(m.weight_sha256.len())],
            m.dataset,
            m.split
        ),
        None => "features".to_string(),
    };
    format!("{what}, {} instances", prep.instances.len())
}

impl<'a> Session<'a> {
    /// What [`Session::open`] would refuse that needs no features, checked before they are
    /// prepared: the config's first strategy reading the true labels (a person gives them), and
    /// a state file at `state_path` made with another learner config.
    pub fn check_before_features(
        cfg: &curio_eval::EvalConfig,
        state_path: &Path,
        registry: &Registry,
    ) -> Result<()> {
        Self::strategy(cfg, registry)?;
        if state_path.exists() {
            Self::check_learner(&LearnerState::load(state_path)?, cfg, state_path)?;
        }
        Ok(())
    }

    /// The config's first strategy, built; a diagnostic (it reads the true labels, which
    /// `curio ask` asks a person for) is refused.
    pub(crate) fn strategy(
        cfg: &curio_eval::EvalConfig,
        registry: &Registry,
    ) -> Result<Box<dyn QueryStrategy>> {
        let Some(first) = cfg.strategies.first() else {
            bail!("the config has no [[strategies]]")
        };
        let strategy = registry.query(&first.component)?;
        if strategy.reads_labels() {
            bail!(
                "strategies[0] (`{}`) is a diagnostic that reads the candidates' true labels; `curio ask` asks a person for them: put a label-free strategy first",
                first.display()
            );
        }
        Ok(strategy)
    }

    /// Refuse a state made with a learner config other than `cfg`'s, naming both.
    pub(crate) fn check_learner(
        s: &LearnerState,
        cfg: &curio_eval::EvalConfig,
        state_path: &Path,
    ) -> Result<()> {
        let config_learner = serde_json::to_value(&cfg.learner)?;
        if let Some(theirs) = s.extra.get("config_learner") {
            if theirs != &config_learner {
                bail!(
                    "{}: this state was made with the learner config {theirs}, but the config gives {config_learner}; use another --state or the config it was made with",
                    state_path.display()
                );
            }
        }
        Ok(())
    }

    /// Refuse a state whose features came from another extractor than `extractor` (its name
    /// and weights fingerprint), naming both. States from before this was recorded say nothing.
    pub(crate) fn check_extractor(
        s: &LearnerState,
        extractor: &str,
        state_path: &Path,
    ) -> Result<()> {
        if let Some(theirs) = s.extra.get("extractor").and_then(|v| v.as_str()) {
            if theirs != extractor {
                bail!(
                    "{}: this state learned features of {theirs}, but the config's backbone is {extractor}; use another --state or the backbone it was made with",
                    state_path.display()
                );
            }
        }
        Ok(())
    }

    /// A state with nothing learned, for the config's learner (calibrated already; `written`
    /// is the learner config as the file gives it, before calibration), recording the
    /// extractor and the seed; `curio ask` and `curio label-studio` both start from it.
    pub(crate) fn new_state(
        cfg: &curio_eval::EvalConfig,
        written: serde_json::Value,
        registry: &Registry,
        extractor: &str,
        seed: u64,
    ) -> Result<LearnerState> {
        let learner = registry.learner(&cfg.learner)?;
        let mut s = LearnerState::capture(&learner, &cfg.learner, Vec::new());
        s.extra.insert("config_learner".into(), written);
        s.extra.insert("extractor".into(), extractor.into());
        // The backbone as the config writes it, so `curio predict` can run it from the state.
        s.extra
            .insert("backbone".into(), serde_json::to_value(&cfg.backbone)?);
        s.extra.insert("seed".into(), seed.into());
        s.extra.insert("round".into(), 0u64.into());
        s.extra
            .insert("asked".into(), serde_json::Value::Array(Vec::new()));
        Ok(s)
    }

    /// Continue from `state_path`, or start a new state there (calibrating the config first).
    /// A state made with another learner config or other features is refused, naming both.
    pub fn open(
        cfg: &mut curio_eval::EvalConfig,
        prep: &'a curio_eval::Prepared,
        state_path: &Path,
        seed: u64,
        registry: &Registry,
    ) -> Result<Self> {
        let written = serde_json::to_value(&cfg.learner)?;
        let features = features_id(prep);
        let extractor = extractor_id(prep);
        let state = if state_path.exists() {
            let s = LearnerState::load(state_path)?;
            Self::check_learner(&s, cfg, state_path)?;
            match (&extractor, s.extra.get("extractor")) {
                // The same backbone's features of any images (a data set, Label Studio's tasks).
                (Some(ours), Some(_)) => Self::check_extractor(&s, ours, state_path)?,
                _ => {
                    if let Some(theirs) = s.extra.get("features").and_then(|v| v.as_str()) {
                        if theirs != features {
                            bail!(
                                "{}: this state was made from {theirs}, but these are {features}; use another --state or the features it was made from",
                                state_path.display()
                            );
                        }
                    }
                }
            }
            s
        } else {
            curio_eval::calibrate(cfg, prep)?;
            let mut s = Self::new_state(
                cfg,
                written,
                registry,
                extractor.as_deref().unwrap_or(""),
                seed,
            )?;
            if extractor.is_none() {
                s.extra.remove("extractor");
            }
            s.extra.insert("features".into(), features.into());
            s
        };
        let learner = state.restore(registry, state_path)?;
        let seed = extra_u64(&state, "seed").context("state file lacks extra.seed")?;
        let round = extra_u64(&state, "round").unwrap_or(0);
        let asked = asked_of(&state);
        let strategy = Self::strategy(cfg, registry)?;
        Ok(Self {
            prep,
            path: state_path.to_path_buf(),
            state,
            learner,
            strategy,
            seed,
            round,
            asked,
            open: None,
            candidates: cfg.protocol.candidates,
            ids: curio_eval::CandidateIds::new(prep.instances.len(), seed),
            idx: Default::default(),
            ahead: RoundDraws::default(),
            previous: None,
        })
    }

    /// The open question, drawn when there is none; `None` when every instance was asked about.
    /// Asking again returns the same question until it is answered.
    pub fn question(&mut self) -> Result<Option<Question>> {
        if let Some(q) = &self.open {
            return Ok(Some(q.clone()));
        }
        let prep = self.prep;
        let pool: Vec<usize> = (0..prep.instances.len())
            .filter(|&i| !self.asked.contains(&prep.names[i]))
            .collect();
        if pool.is_empty() {
            return Ok(None);
        }
        let round = curio_eval::choose(
            prep,
            &pool,
            self.candidates,
            1,
            &self.ids,
            self.strategy.as_ref(),
            &self.learner,
            &mut seeded_rng(self.seed, POOL_STREAM + self.round),
            &mut seeded_rng(self.seed, ASK_STREAM + self.round),
        )?;
        let (i, sel) = (round.chosen[0], round.selection);
        let guess = guess(
            &self.learner,
            &self.state.class_names,
            prep.instances[i].view(),
        )?;
        let q = Question {
            id: self.round + 1,
            instance: i,
            images: prep.sources.get(i).cloned().unwrap_or_default(),
            guess,
            fallback: sel.fallback,
            known: self.learner.labels().len(),
        };
        self.open = Some(q.clone());
        Ok(Some(q))
    }

    /// Draw the pseudo-exemplars that learning an answer to the open question `id` needs, on a
    /// second thread while `meanwhile` runs on this one (the person reads the question and
    /// answers, with its images at hand); what `meanwhile` returns, once both are done. Then
    /// [`Session::answer`] only clusters and trains, and the learned state is the same, bit for
    /// bit, as without the draws; a skip leaves them unused. When `id` is not the open
    /// question, only `meanwhile` runs.
    pub fn draw_ahead_while<R>(
        &mut self,
        id: u64,
        meanwhile: impl FnOnce(&QuestionImages<'_>) -> R,
    ) -> R {
        let Some(q) = self.open.as_ref().filter(|q| q.id == id) else {
            return meanwhile(&self.shown());
        };
        let rows = self.prep.instances[q.instance].nrows();
        let (seed, round) = (self.seed, self.round);
        let (learner, ahead) = (&mut self.learner, &mut self.ahead);
        // `self.shown()`, with the learner lent to the drawing thread.
        let shown = QuestionImages {
            open: self.open.as_ref(),
            idx: &self.idx,
        };
        std::thread::scope(|s| {
            s.spawn(|| ahead.draw(learner, seed, round, rows));
            meanwhile(&shown)
        })
    }

    /// The open question, while its answer's pseudo-exemplars are not drawn yet.
    pub fn awaiting_draws(&self) -> Option<u64> {
        self.open
            .as_ref()
            .filter(|_| !self.ahead.is_drawn())
            .map(|q| q.id)
    }

    /// What learning the last answer took ([`curio_learner::IncrementTimes`]).
    pub fn last_increment_times(&self) -> curio_learner::IncrementTimes {
        self.learner.last_increment_times()
    }

    /// Answer question `id` with a class name (a new name makes a new class), or skip it
    /// (`None`). The answer is learned and the state file written before this returns; it
    /// returns whether the name was a new class.
    pub fn answer(&mut self, id: u64, answer: Option<&str>) -> Result<bool> {
        let q = match &self.open {
            Some(q) if q.id == id => q.clone(),
            _ => return Err(Refused::NotOpen(id).into()),
        };
        // Staged: the learner, the names and the question change only once the new state is on
        // disk; when saving fails the learner is put back, and the question stays open.
        let mut names = self.state.class_names.clone();
        let mut asked = self.asked.clone();
        let mut new = false;
        // A skip drops the draws made ahead for this question.
        if answer.is_none() {
            self.ahead.discard(&mut self.learner);
        }
        if let Some(name) = answer {
            let (label, added) = label_for(&mut names, name);
            new = added;
            let features = self.prep.instances[q.instance].view();
            self.ahead
                .learn(&mut self.learner, self.seed, self.round, features, label)?;
            asked.push(self.prep.names[q.instance].clone());
        }
        let round = self.round + 1;
        let asked_json = serde_json::to_value(&asked)?;
        let (next, _) = save_round(
            &mut self.learner,
            &self.state,
            names,
            &self.path,
            answer.is_some(),
            |extra| {
                extra.insert("round".into(), round.into());
                extra.insert("asked".into(), asked_json);
            },
        )?;
        self.previous = Some(std::mem::replace(&mut self.state, next));
        self.round = round;
        self.asked = asked;
        self.open = None;
        Ok(new)
    }

    /// Whether [`Session::undo`] has an answer to take back.
    pub fn can_undo(&self) -> bool {
        self.previous.is_some()
    }

    /// Take back the last answer (or skip) of this session: the state from before it is written
    /// back and its question is asked again (the same question: the questions follow from the
    /// seed and what was asked). One step only; `false` when there is nothing to take back.
    /// When the write fails nothing changes.
    pub fn undo(&mut self) -> Result<bool> {
        let Some(prev) = self.previous.take() else {
            return Ok(false);
        };
        if let Err(e) = prev.save(&self.path) {
            self.previous = Some(prev);
            return Err(e.into());
        }
        self.ahead.discard(&mut self.learner);
        self.learner
            .restore(prev.memory.clone(), &prev.classifier, prev.increments)?;
        self.round = extra_u64(&prev, "round").unwrap_or(0);
        self.asked = asked_of(&prev);
        self.state = prev;
        self.open = None;
        Ok(true)
    }

    /// What the person is shown of the open question ([`QuestionImages::open_image`]).
    pub fn shown(&self) -> QuestionImages<'_> {
        QuestionImages {
            open: self.open.as_ref(),
            idx: &self.idx,
        }
    }

    /// [`QuestionImages::open_image`] of [`Session::shown`].
    pub fn open_image(&self, id: u64, k: usize, root: &Path) -> Option<(Vec<u8>, &'static str)> {
        self.shown().open_image(id, k, root)
    }

    /// Rounds so far (answered or skipped).
    pub fn round(&self) -> u64 {
        self.round
    }

    /// The class names, in label order.
    pub fn class_names(&self) -> &[String] {
        &self.state.class_names
    }

    /// What the learner holds now. Accuracy compares the names the person gave with the data
    /// set's class names on its test split.
    pub fn progress(&self) -> Result<Progress> {
        let truth = self.prep.features.as_ref().map(|(_, m)| &m.classes);
        let accuracy = match truth {
            Some(names) if !self.learner.labels().is_empty() && !self.prep.test_y.is_empty() => {
                let pred = self.learner.predict(self.prep.test_x.view())?;
                let right = pred
                    .iter()
                    .zip(&self.prep.test_y)
                    .filter(|(p, y)| self.state.class_names.get(**p) == names.get(**y))
                    .count();
                Some(right as f64 / self.prep.test_y.len() as f64)
            }
            _ => None,
        };
        Ok(Progress {
            classes: self.learner.labels().len(),
            clusters: self.learner.memory().n_clusters(),
            increments: self.learner.increments(),
            accuracy,
        })
    }

    /// The learner state as last saved (or, before the first answer, as it will start).
    pub(crate) fn state(&self) -> &LearnerState {
        &self.state
    }

    /// The state file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array2;

    pub(super) const CONFIG: &str = r#"
name = "t"
[dataset]
kind = "mnist"
root = "unused"
[backbone]
kind = "none"
[learner]
clusterer = { kind = "agg-var", threshold = 1.0 }
rehearsal = { kind = "gaussian" }
classifier = { kind = "linear", epochs = 5 }
[protocol]
increments = 3
seeds = [0]
[[strategies]]
kind = "random"
"#;

    /// Two classes of four-image instances in separate blobs.
    pub(super) fn prepared() -> curio_eval::Prepared {
        let blob = |c: usize, i: usize| {
            Array2::from_shape_fn((4, 3), |(r, d)| (c * 10 + d) as f32 + 0.01 * (i + r) as f32)
        };
        let (labels, instances): (Vec<usize>, Vec<Array2<f32>>) =
            (0..6).map(|i| (i % 2, blob(i % 2, i))).unzip();
        curio_eval::Prepared {
            names: (0..6).map(|i| format!("i{i}")).collect(),
            sources: (0..6).map(|i| vec![format!("img{i}.png")]).collect(),
            test_x: blob(0, 9),
            test_y: vec![0; 4],
            instances,
            labels,
            n_classes: 2,
            features: None,
        }
    }

    #[test]
    fn drawing_ahead_learns_the_same_bits_through_answers_and_skips() {
        let dir = tempfile::tempdir().unwrap();
        let prep = prepared();
        let registry = Registry::with_builtins();
        // Answer, skip, answer, answer, drawing ahead before the questions that `ahead` says:
        // the skipped question's draws must not serve the next answer.
        let teach = |ahead: [bool; 4], file: &str| {
            let mut cfg = curio_eval::EvalConfig::parse(CONFIG, "t.toml".as_ref()).unwrap();
            let path = dir.path().join(file);
            let mut s = Session::open(&mut cfg, &prep, &path, 3, &registry).unwrap();
            let answers = [Some("cup"), None, Some("pen"), Some("cup")];
            let mut after = Vec::new();
            for (answer, ahead) in answers.into_iter().zip(ahead) {
                let q = s.question().unwrap().unwrap();
                if ahead {
                    s.draw_ahead_while(q.id, |_| ());
                }
                s.answer(q.id, answer).unwrap();
                // The head is rebuilt each time: compare it after every answer.
                after.push((s.learner.memory().clone(), s.learner.classifier().state()));
            }
            after
        };
        let plain = teach([false; 4], "plain.json");
        for (k, ahead) in [[true; 4], [true, true, false, false]]
            .into_iter()
            .enumerate()
        {
            let got = teach(ahead, &format!("ahead{k}.json"));
            for (round, (p, g)) in plain.iter().zip(&got).enumerate() {
                assert!(p.0 == g.0, "{ahead:?}: the memories differ after {round}");
                assert!(p.1 == g.1, "{ahead:?}: the heads differ after {round}");
            }
        }
    }

    #[test]
    fn undo_takes_back_the_last_answer_and_asks_its_question_again() {
        let dir = tempfile::tempdir().unwrap();
        // Margin has nothing to go on before two classes are known.
        let text = CONFIG.replace("kind = \"random\"", "kind = \"margin\"");
        let mut cfg = curio_eval::EvalConfig::parse(&text, "t.toml".as_ref()).unwrap();
        let prep = prepared();
        let path = dir.path().join("s.json");
        let registry = Registry::with_builtins();
        let mut s = Session::open(&mut cfg, &prep, &path, 2, &registry).unwrap();
        assert!(!s.can_undo() && !s.undo().unwrap());
        let q1 = s.question().unwrap().unwrap();
        assert_eq!(
            q1.random_reason().as_deref(),
            Some("chosen at random: nothing learned yet")
        );
        assert_eq!(q1.guess_text(), None);
        s.answer(q1.id, Some("cup")).unwrap();
        let after_first = std::fs::read(&path).unwrap();
        let q2 = s.question().unwrap().unwrap();
        // One class known: the random pick and the guess say so, not "nothing learned".
        assert_eq!(
            q2.random_reason().as_deref(),
            Some("chosen at random: with 1 class known, the strategy has nothing to go on yet")
        );
        assert_eq!(
            q2.guess_text().as_deref(),
            Some("`cup`, the only class I know so far")
        );
        assert!(s.progress().unwrap().summary().starts_with("1 class, "));
        s.draw_ahead_while(q2.id, |_| ());
        s.answer(q2.id, Some("pen")).unwrap();
        let memory = s.learner.memory().clone();
        assert!(s.undo().unwrap());
        // The state on disk and the learner are as after the first answer; the second question
        // is asked again.
        assert_eq!(std::fs::read(&path).unwrap(), after_first);
        assert_eq!(s.class_names(), ["cup"]);
        assert_eq!(s.round(), 1);
        assert_ne!(s.learner.memory(), &memory);
        let again = s.question().unwrap().unwrap();
        assert_eq!((again.id, again.instance), (q2.id, q2.instance));
        assert!(!s.undo().unwrap(), "one step only");
        // Answering again learns as if the taken-back answer had never been given.
        s.answer(again.id, Some("pen")).unwrap();
        assert_eq!(s.learner.memory(), &memory);
        let reopened = Session::open(&mut cfg, &prep, &path, 2, &registry).unwrap();
        assert_eq!(reopened.class_names(), ["cup", "pen"]);
    }

    #[test]
    fn an_answer_whose_state_cannot_be_saved_is_not_learned() {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = curio_eval::EvalConfig::parse(CONFIG, "t.toml".as_ref()).unwrap();
        let prep = prepared();
        let folder = dir.path().join("state");
        let path = folder.join("s.json");
        let registry = Registry::with_builtins();
        let mut s = Session::open(&mut cfg, &prep, &path, 1, &registry).unwrap();
        let q = s.question().unwrap().unwrap();
        // The state's folder is a file now: saving fails (as root, permissions would not).
        std::fs::write(&folder, b"in the way").unwrap();
        assert!(s.answer(q.id, Some("cup")).is_err());
        assert_eq!(s.round(), 0);
        assert!(s.class_names().is_empty());
        assert_eq!(s.learner.increments(), 0);
        assert_eq!(s.learner.memory().n_classes(), 0);
        assert_eq!(s.question().unwrap().unwrap().id, q.id, "still open");
        // Retried once the folder can be written: learned once.
        std::fs::remove_file(&folder).unwrap();
        assert!(s.answer(q.id, Some("cup")).unwrap());
        assert_eq!(s.learner.increments(), 1);
        assert_eq!(s.learner.memory().classes[0].represented(), 4);
        let saved = LearnerState::load(&path).unwrap();
        assert_eq!(saved.class_names, vec!["cup".to_string()]);
        assert_eq!(saved.increments, 1);
    }
}
