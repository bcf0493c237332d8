use std::collections::BTreeMap;
use std::fmt::Debug;

use ndarray::{Array2, ArrayView2};
use rand::seq::index::sample;
use rand::RngCore;
use serde::{Deserialize, Serialize};

use crate::{ClassClusters, ClusterMemory, Label, Result};

/// How images were turned into the backbone's input; recorded with every feature file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Preprocessing {
    /// Square side of the input fed to the network after resizing and cropping.
    pub input_size: usize,
    /// Resize the shorter side to this before a centre crop of `input_size` (None: resize straight
    /// to `input_size`).
    pub resize_shorter: Option<usize>,
    /// Per-channel value subtracted after scaling to the range of `scale`.
    pub mean: [f32; 3],
    /// Per-channel divisor applied after subtracting `mean`.
    pub std: [f32; 3],
    /// Pixels (0..=255) are multiplied by this first.
    pub scale: f32,
}

impl std::fmt::Display for Preprocessing {
    /// As a person reads it: `224 px after resizing the shorter side to 256, pixels x 0.0039,
    /// minus mean [0.485, 0.456, 0.406], over std [0.229, 0.224, 0.225]`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} px", self.input_size)?;
        match self.resize_shorter {
            Some(r) => write!(f, " after resizing the shorter side to {r}")?,
            None => write!(f, " (resized straight)")?,
        }
        write!(
            f,
            ", pixels x {}, minus mean {:?}, over std {:?}",
            self.scale, self.mean, self.std
        )
    }
}

/// Role 1: turns decoded RGB images into feature vectors (one row per image).
pub trait FeatureExtractor: Send + Sync {
    /// A stable name, e.g. `efficientnet-lite0`.
    fn name(&self) -> &str;
    /// Width of the vectors it returns.
    fn dim(&self) -> usize;
    /// The preprocessing it applies.
    fn preprocessing(&self) -> &Preprocessing;
    /// Features for a batch of images.
    fn extract(&self, images: &[image::RgbImage]) -> Result<Array2<f32>>;
    /// A string that changes whenever the weights change (e.g. their sha256); feature caches
    /// are keyed by it.
    fn fingerprint(&self) -> String {
        self.name().to_string()
    }
}

/// Role 2: keeps one class's clusters up to date as new vectors of that class arrive.
pub trait Clusterer: Send + Sync + Debug {
    /// A stable name, e.g. `agg-var`.
    fn name(&self) -> &str;

    /// Absorb `features` (rows, in order) into `class`, continuing from its existing clusters.
    fn update(
        &self,
        class: &mut ClassClusters,
        features: ArrayView2<'_, f32>,
        rng: &mut dyn RngCore,
    ) -> Result<()>;

    /// Shrink `memory` to at most `max_clusters` clusters in all (SPEC section 3, memory budget).
    fn reduce(
        &self,
        memory: &mut ClusterMemory,
        max_clusters: usize,
        rng: &mut dyn RngCore,
    ) -> Result<()> {
        let _ = (memory, max_clusters, rng);
        Err(crate::CurioError::Unsupported {
            component: self.name().to_string(),
            operation: "a cluster memory budget".into(),
        })
    }
}

/// Role 3: draws pseudo-exemplars of one class from its clusters.
pub trait RehearsalGenerator: Send + Sync + Debug {
    /// A stable name, e.g. `gaussian`.
    fn name(&self) -> &str;
    /// Pseudo-exemplars (rows) for `class`; `dim` columns even when empty.
    fn generate(&self, class: &ClassClusters, dim: usize, rng: &mut dyn RngCore) -> Array2<f32>;

    /// At most `n` pseudo-exemplars for `class` (a rehearsal budget). The default draws all of
    /// them with [`generate`](Self::generate) and keeps `n` rows chosen uniformly; generators
    /// that can draw fewer directly should.
    fn generate_at_most(
        &self,
        class: &ClassClusters,
        dim: usize,
        n: usize,
        rng: &mut dyn RngCore,
    ) -> Array2<f32> {
        let all = self.generate(class, dim, rng);
        if all.nrows() <= n {
            return all;
        }
        let mut rows = sample(rng, all.nrows(), n).into_vec();
        rows.sort_unstable();
        all.select(ndarray::Axis(0), &rows)
    }

    /// Append the rows of [`generate`](Self::generate) (`at_most: None`) or of
    /// [`generate_at_most`](Self::generate_at_most) to `out`, row-major, drawing the same
    /// numbers; returns how many rows. The learner builds its training set this way, in one
    /// buffer. The default copies the matrix; generators that can write in place should.
    fn generate_into(
        &self,
        class: &ClassClusters,
        dim: usize,
        at_most: Option<usize>,
        rng: &mut dyn RngCore,
        out: &mut Vec<f32>,
    ) -> usize {
        let rows = match at_most {
            Some(n) => self.generate_at_most(class, dim, n, rng),
            None => self.generate(class, dim, rng),
        };
        match rows.as_slice() {
            Some(s) => out.extend_from_slice(s),
            None => out.extend(rows.iter()),
        }
        rows.nrows()
    }
}

/// Training data for a classifier: rows of `x` with class indices `y` (indices into the
/// [`ClusterMemory`] class order).
#[derive(Debug, Clone)]
pub struct TrainingSet {
    /// Feature rows.
    pub x: Array2<f32>,
    /// Class index of each row.
    pub y: Vec<usize>,
    /// Number of classes (outputs).
    pub n_classes: usize,
}

/// Tensors of a classifier, by name, for saving a learner.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ClassifierState {
    /// Name → (shape, row-major values).
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
}

/// The column of the first largest value of each row.
pub fn argmax_rows(x: ArrayView2<'_, f32>) -> Vec<usize> {
    x.rows()
        .into_iter()
        .map(|r| {
            let mut best = 0;
            for (j, &v) in r.iter().enumerate() {
                if v > r[best] {
                    best = j;
                }
            }
            best
        })
        .collect()
}

/// Role 4: maps feature vectors to class probabilities; rebuilt every increment.
pub trait Classifier: Send + Sync + Debug {
    /// A stable name, e.g. `linear`.
    fn name(&self) -> &str;
    /// Retrain from scratch on `data`; `memory` is the clusters after this increment.
    fn fit(
        &mut self,
        data: &TrainingSet,
        memory: &ClusterMemory,
        rng: &mut dyn RngCore,
    ) -> Result<()>;
    /// The classifier's in-place training, if it has one ([`FitInPlace`]): the learner then
    /// trains it on its own row buffer instead of a copy. None by default.
    fn in_place(&mut self) -> Option<&mut dyn FitInPlace> {
        None
    }
    /// Class probabilities, one row per input row, one column per class of the last `fit`.
    fn predict_proba(&self, x: ArrayView2<'_, f32>) -> Result<Array2<f32>>;
    /// The most probable class (its column) of each row: the first of the largest
    /// probabilities. Override it where the argmax is cheaper than the probabilities.
    fn predict(&self, x: ArrayView2<'_, f32>) -> Result<Vec<usize>> {
        Ok(argmax_rows(self.predict_proba(x)?.view()))
    }
    /// The fitted parameters.
    fn state(&self) -> ClassifierState;
    /// Restore parameters saved by [`Classifier::state`].
    fn load_state(&mut self, state: &ClassifierState) -> Result<()>;
}

/// Training on rows the classifier may rearrange in their own buffer instead of copying them
/// (the linear head's fused step): a performance hook for the learner's buffer reuse, kept out
/// of [`Classifier`], which a new classifier implements without it.
pub trait FitInPlace {
    /// [`Classifier::fit`] on `data`, whose row buffer the learner hands over and takes back
    /// (whatever allocation `data.x` holds afterwards) to reuse next increment.
    fn fit_in_place(
        &mut self,
        data: &mut TrainingSet,
        memory: &ClusterMemory,
        rng: &mut dyn RngCore,
    ) -> Result<()>;
    /// The buffer length [`FitInPlace::fit_in_place`] works in for `rows` rows of `dim` values;
    /// the learner reserves it, so that the rows are never moved to grow it.
    fn rows_capacity(&self, rows: usize, dim: usize) -> usize;
}

/// What a query strategy may see of the learner.
pub trait LearnerView {
    /// The clusters of every learned class.
    fn memory(&self) -> &ClusterMemory;
    /// Current classifier probabilities (columns in memory class order).
    fn predict_proba(&self, x: ArrayView2<'_, f32>) -> Result<Array2<f32>>;
    /// The clustering threshold in force (used by distance-based curiosity), if any.
    fn threshold(&self) -> Option<f64>;
}

/// One unlabeled instance offered to a query strategy: all of its images' features.
#[derive(Debug, Clone, Copy)]
pub struct Candidate<'a> {
    /// The caller's id of the instance: the same for the whole run, and in the evaluation a
    /// seeded permutation of the data set's order, so it carries no information on the class.
    pub id: usize,
    /// One row per image.
    pub features: ArrayView2<'a, f32>,
    /// The true class. The evaluation fills it in only for strategies whose
    /// [`QueryStrategy::reads_labels`] is true (diagnostics such as `oracle-novel`); every other
    /// strategy sees `None`.
    pub label: Option<Label>,
}

impl<'a> Candidate<'a> {
    /// A candidate without its label (what every label-free strategy sees).
    pub fn new(id: usize, features: ArrayView2<'a, f32>) -> Self {
        Self {
            id,
            features,
            label: None,
        }
    }

    /// The same candidate with its label hidden.
    pub fn unlabeled(self) -> Self {
        Self {
            label: None,
            ..self
        }
    }
}

/// A strategy's choice among the candidates.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Selection {
    /// Positions (into the candidate slice) of the instances to ask about, best first.
    pub chosen: Vec<usize>,
    /// True when the scores carried no information and the choice was random (SPEC section 6).
    pub fallback: bool,
    /// The score of every candidate, when there was one.
    pub scores: Option<Vec<f64>>,
    /// For strategies with a novelty gate: whether the gate judged some candidate to be of an
    /// unseen class (and so chose it); `None` for strategies without a gate.
    #[serde(default)]
    pub gate: Option<bool>,
}

impl Selection {
    /// Check `strategy`'s choice among `n` candidates when `k` were asked for: `min(k, n)`
    /// distinct positions below `n`, and one score per candidate when it gives scores. Every
    /// caller of a strategy it did not write (the protocol, `curio ask`, `curio label-studio`)
    /// checks before using the positions.
    pub fn check(self, strategy: &str, n: usize, k: usize) -> Result<Self> {
        let bad = |message: String| {
            Err(crate::CurioError::Selection {
                strategy: strategy.to_string(),
                message,
            })
        };
        let want = k.min(n);
        if self.chosen.len() != want {
            return bad(format!(
                "{} positions {:?} for {want} asked among {n} candidates",
                self.chosen.len(),
                self.chosen
            ));
        }
        let mut seen = vec![false; n];
        for &c in &self.chosen {
            if c >= n {
                return bad(format!("position {c} of {n} candidates"));
            }
            if std::mem::replace(&mut seen[c], true) {
                return bad(format!("position {c} twice ({:?})", self.chosen));
            }
        }
        if let Some(s) = self.scores.as_ref().filter(|s| s.len() != n) {
            return bad(format!("{} scores for {n} candidates", s.len()));
        }
        Ok(self)
    }
}

/// [`QueryStrategy::select`], its choice checked ([`Selection::check`]).
pub fn select_checked(
    strategy: &dyn QueryStrategy,
    learner: &dyn LearnerView,
    candidates: &[Candidate<'_>],
    k: usize,
    rng: &mut dyn RngCore,
) -> Result<Selection> {
    strategy
        .select(learner, candidates, k, rng)?
        .check(strategy.name(), candidates.len(), k)
}

/// Role 5: decides which `k` of the candidates to ask a person about.
pub trait QueryStrategy: Send + Sync + Debug {
    /// A stable name, e.g. `curiosity`.
    fn name(&self) -> &str;

    /// True for diagnostic strategies that read the candidates' true labels (an oracle bound,
    /// never a real strategy). Only these are given [`Candidate::label`].
    fn reads_labels(&self) -> bool {
        false
    }

    /// One score per candidate, higher = ask first; `None` when the learner's state carries no
    /// information for this strategy (then [`QueryStrategy::select`] falls back to random).
    fn scores(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
    ) -> Result<Option<Vec<f64>>>;

    /// Choose `k` candidates. The default takes the `k` highest scores (ties to the earlier
    /// candidate), or `k` at random when there are no scores. Strategies that choose a set
    /// jointly override this.
    fn select(
        &self,
        learner: &dyn LearnerView,
        candidates: &[Candidate<'_>],
        k: usize,
        rng: &mut dyn RngCore,
    ) -> Result<Selection> {
        Ok(select_by_scores(
            self.scores(learner, candidates)?,
            candidates.len(),
            k,
            rng,
        ))
    }
}

/// The default choice of [`QueryStrategy::select`] from a strategy's scores of `n` candidates:
/// the `k` highest (ties to the earlier candidate), or `k` at random when there are none.
pub fn select_by_scores(
    scores: Option<Vec<f64>>,
    n: usize,
    k: usize,
    rng: &mut dyn RngCore,
) -> Selection {
    let k = k.min(n);
    match scores {
        Some(scores) => Selection {
            chosen: top_k(&scores, k),
            scores: Some(scores),
            ..Default::default()
        },
        None => random_selection(n, k, rng),
    }
}

/// Indices of the `k` largest scores, best first; NaN sorts last, ties keep the earlier index.
pub fn top_k(scores: &[f64], k: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| {
        let (x, y) = (scores[a], scores[b]);
        match (x.is_nan(), y.is_nan()) {
            (true, true) => a.cmp(&b),
            (true, false) => std::cmp::Ordering::Greater,
            (false, true) => std::cmp::Ordering::Less,
            _ => y.partial_cmp(&x).unwrap().then(a.cmp(&b)),
        }
    });
    order.truncate(k);
    order
}

/// `k` of `n` uniformly at random, flagged as a fallback.
pub fn random_selection(n: usize, k: usize, rng: &mut dyn RngCore) -> Selection {
    let chosen = sample(rng, n, k.min(n)).into_vec();
    Selection {
        chosen,
        fallback: true,
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::top_k;

    #[test]
    fn a_selection_is_checked_against_the_candidates_and_the_count_asked() {
        let sel = |chosen: Vec<usize>, scores: Option<Vec<f64>>| super::Selection {
            chosen,
            scores,
            ..Default::default()
        };
        assert!(sel(vec![2, 0], None).check("s", 3, 2).is_ok());
        assert!(
            sel(vec![0], Some(vec![1.0, 2.0])).check("s", 2, 5).is_err(),
            "k > n: min(k, n)"
        );
        assert!(sel(vec![0, 1], Some(vec![1.0, 2.0]))
            .check("s", 2, 5)
            .is_ok());
        for (bad, n, k) in [
            (sel(vec![], None), 3, 1),
            (sel(vec![3], None), 3, 1),
            (sel(vec![1, 1], None), 3, 2),
            (sel(vec![0], Some(vec![0.5])), 3, 1),
        ] {
            let e = bad.clone().check("mine", n, k).unwrap_err().to_string();
            assert!(e.contains("`mine`"), "{bad:?}: {e}");
        }
    }

    #[test]
    fn top_k_orders_and_breaks_ties() {
        assert_eq!(top_k(&[1.0, 3.0, 3.0, f64::NAN, 2.0], 3), vec![1, 2, 4]);
        assert_eq!(top_k(&[f64::NAN, 0.0], 2), vec![1, 0]);
    }
}
