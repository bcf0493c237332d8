//! The continual learner of CBCL-PR (SPEC sections 1, 3-5), built from trait objects only: one
//! [`Clusterer`], one [`RehearsalGenerator`] and one [`Classifier`].
//!
//! Learning an increment (one or more labeled instances):
//! 1. every learned class draws pseudo-exemplars from its clusters *as they were before* the increment;
//! 2. each new instance's features update its class's clusters (a new label becomes a new class);
//! 3. an optional cluster budget is enforced;
//! 4. the classifier is rebuilt on the pseudo-exemplars plus the new real features.
//!
//! No image or raw feature of an old increment is kept: only cluster statistics.
#![deny(missing_docs)]

mod budget;
mod undo;

pub use budget::RehearsalBudget;
use undo::Undo;

use curio_core::{
    ClassClusters, Classifier, ClusterMemory, Clusterer, CurioError, Label, LearnerView,
    RehearsalGenerator, Result, TrainingSet,
};
use ndarray::{Array2, ArrayView2};
use rand::RngCore;

/// A labeled instance: all of its images' features and its class.
#[derive(Debug, Clone, Copy)]
pub struct Labeled<'a> {
    /// One row per image.
    pub features: ArrayView2<'a, f32>,
    /// The class the oracle gave.
    pub label: Label,
}

/// The composed learner.
#[derive(Debug)]
pub struct Learner {
    clusterer: Box<dyn Clusterer>,
    rehearsal: Box<dyn RehearsalGenerator>,
    classifier: Box<dyn Classifier>,
    memory: ClusterMemory,
    max_clusters: Option<usize>,
    rehearsal_budget: Option<RehearsalBudget>,
    threshold: Option<f64>,
    increments: usize,
    /// The training set's rows, kept between increments: the set grows with every increment,
    /// and a fresh allocation of it each time costs page faults as large as the copy.
    rows: Vec<f32>,
    /// Pseudo-exemplars drawn ahead into `rows` ([`Learner::draw_ahead`]).
    ahead: Option<Ahead>,
    times: IncrementTimes,
}

/// What [`Learner::draw_ahead`] left in the row buffer. Only an increment (which takes it) and
/// [`Learner::restore`] (which drops it) change what it was drawn from.
#[derive(Debug)]
struct Ahead {
    /// The class position of each row.
    y: Vec<usize>,
    /// How long drawing them took.
    took: std::time::Duration,
}

/// How long the parts of the last successful increment took (wall time), for benchmarks and
/// profiles.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct IncrementTimes {
    /// Drawing the pseudo-exemplars of the classes learned before.
    pub rehearsal: std::time::Duration,
    /// Clustering the new features and enforcing a cluster budget.
    pub clustering: std::time::Duration,
    /// Fitting the classifier.
    pub fit: std::time::Duration,
    /// The pseudo-exemplars had been drawn ahead ([`Learner::draw_ahead`]); `rehearsal` is then
    /// what drawing them took then.
    pub drawn_ahead: bool,
}

/// Cluster one instance's `features` into `class` and tag the clusters it created with
/// `increment` ([`curio_core::Cluster::origin`]), as every increment of a [`Learner`] does;
/// when the clusterer rebuilt the class (the old tags are gone), none is tagged.
pub fn cluster_tagged(
    clusterer: &dyn Clusterer,
    class: &mut ClassClusters,
    features: ArrayView2<'_, f32>,
    increment: u64,
    rng: &mut dyn RngCore,
) -> Result<()> {
    let had: Vec<Option<u64>> = class.clusters.iter().map(|c| c.origin).collect();
    clusterer.update(class, features, rng)?;
    // Clusters appended by this update were created by this instance.
    let kept = class.clusters.len() >= had.len()
        && class.clusters.iter().zip(&had).all(|(c, o)| c.origin == *o);
    if kept {
        for c in class.clusters.iter_mut().skip(had.len()) {
            c.origin.get_or_insert(increment);
        }
    }
    Ok(())
}

impl Learner {
    /// A learner with nothing learned yet.
    pub fn new(
        clusterer: Box<dyn Clusterer>,
        rehearsal: Box<dyn RehearsalGenerator>,
        classifier: Box<dyn Classifier>,
    ) -> Self {
        Self {
            clusterer,
            rehearsal,
            classifier,
            memory: ClusterMemory::default(),
            max_clusters: None,
            rehearsal_budget: None,
            threshold: None,
            increments: 0,
            rows: Vec::new(),
            ahead: None,
            times: IncrementTimes::default(),
        }
    }

    /// How long the parts of the last successful increment took.
    pub fn last_increment_times(&self) -> IncrementTimes {
        self.times
    }

    /// Cap the total number of clusters (SPEC section 3's memory budget).
    pub fn with_max_clusters(mut self, max: Option<usize>) -> Self {
        self.max_clusters = max;
        self
    }

    /// Cap the pseudo-exemplars rehearsed per increment.
    pub fn with_rehearsal_budget(mut self, budget: Option<RehearsalBudget>) -> Self {
        self.rehearsal_budget = budget;
        self
    }

    /// Record the clustering threshold D, for strategies that scale distances by it.
    pub fn with_threshold(mut self, d: Option<f64>) -> Self {
        self.threshold = d;
        self
    }

    /// Learn one labeled instance (one increment).
    pub fn learn(
        &mut self,
        features: ArrayView2<'_, f32>,
        label: Label,
        rng: &mut dyn RngCore,
    ) -> Result<()> {
        self.learn_increment(&[Labeled { features, label }], rng)
    }

    /// Draw the next increment's pseudo-exemplars now, e.g. while a person considers the
    /// question, so that the increment that follows only clusters and trains. They depend only
    /// on what is learned already and on `rng`, so with the same generator passed on to the
    /// next [`Learner::learn_increment`] the result is the same, bit for bit, as drawing them
    /// there. `rows_to_come` is the number of feature rows the increment is expected to bring
    /// (room is kept for them). Anything that changes the learner first (an increment,
    /// [`Learner::restore`]) discards the draws, and the increment draws afresh.
    pub fn draw_ahead(&mut self, rows_to_come: usize, rng: &mut dyn RngCore) {
        let start = std::time::Instant::now();
        let y = self.draw_rows(rows_to_come, rng);
        self.ahead = Some(Ahead {
            y,
            took: start.elapsed(),
        });
    }

    /// Forget the draws of [`Learner::draw_ahead`], e.g. when the increment they were for will
    /// not be learned with the generator that drew them.
    pub fn discard_ahead(&mut self) {
        self.ahead = None;
    }

    /// Learn several labeled instances as one increment.
    pub fn learn_increment(&mut self, batch: &[Labeled<'_>], rng: &mut dyn RngCore) -> Result<()> {
        let Some(first) = batch.first() else {
            return Err(CurioError::Empty(
                "an increment needs at least one labeled instance".into(),
            ));
        };
        let dim = first.features.ncols();
        let expected = if self.memory.dim == 0 {
            dim
        } else {
            self.memory.dim
        };
        for b in batch {
            if b.features.ncols() != expected {
                return Err(CurioError::Dimension {
                    expected,
                    got: b.features.ncols(),
                });
            }
            if b.features.nrows() == 0 {
                return Err(CurioError::Empty(format!(
                    "an instance of class {} has no feature rows",
                    b.label
                )));
            }
        }
        // Staged: on any error below, the memory and the head are put back as they were, so a
        // failed increment changes nothing and can be retried.
        let undo = Undo::take(&self.memory, batch, self.max_clusters.is_some());
        let head = (self.increments > 0).then(|| self.classifier.state());
        let result = self.stage(batch, dim, rng);
        if result.is_err() {
            undo.apply(&mut self.memory);
            if let Some(h) = &head {
                self.classifier.load_state(h)?;
            }
        }
        result
    }

    /// [`Learner::learn_increment`] on checked input, changing the learner as it goes.
    fn stage(&mut self, batch: &[Labeled<'_>], dim: usize, rng: &mut dyn RngCore) -> Result<()> {
        if self.memory.dim == 0 {
            self.memory.dim = dim;
        }
        // 1. Pseudo-exemplars of what every class held before this increment, drawn straight
        // into the training-row buffer kept from the last increment (or drawn there ahead).
        let start = std::time::Instant::now();
        let new_rows: usize = batch.iter().map(|b| b.features.nrows()).sum();
        let (mut y, ahead) = match self.ahead.take() {
            Some(a) => (a.y, Some(a.took)),
            None => (self.draw_rows(new_rows, rng), None),
        };
        let mut rows = std::mem::take(&mut self.rows);
        let drawn = std::time::Instant::now();
        // 2. Cluster the new features; 4. they are trained on as they are.
        let increment = self.increments as u64 + 1;
        for b in batch {
            let i = self.memory.index_or_insert(b.label);
            let class = &mut self.memory.classes[i];
            cluster_tagged(self.clusterer.as_ref(), class, b.features, increment, rng)?;
            y.extend(std::iter::repeat_n(i, b.features.nrows()));
            match b.features.as_slice() {
                Some(s) => rows.extend_from_slice(s),
                None => rows.extend(b.features.iter()),
            }
        }
        // 3. Budget.
        if let Some(max) = self.max_clusters {
            self.clusterer.reduce(&mut self.memory, max, rng)?;
        }
        let x = Array2::from_shape_vec((y.len(), dim), rows)
            .map_err(|e| CurioError::Other(e.to_string()))?;
        let mut data = TrainingSet {
            x,
            y,
            n_classes: self.memory.n_classes(),
        };
        let clustered = std::time::Instant::now();
        let fitted = match self.classifier.in_place() {
            Some(c) => c.fit_in_place(&mut data, &self.memory, rng),
            None => self.classifier.fit(&data, &self.memory, rng),
        };
        self.rows = data.x.into_raw_vec_and_offset().0;
        fitted?;
        self.times = IncrementTimes {
            rehearsal: ahead.unwrap_or(drawn - start),
            clustering: clustered - drawn,
            fit: clustered.elapsed(),
            drawn_ahead: ahead.is_some(),
        };
        self.increments += 1;
        Ok(())
    }

    /// Clear the kept row buffer and draw every learned class's pseudo-exemplars into it, with
    /// room for `new_rows` more rows; their class positions.
    fn draw_rows(&mut self, new_rows: usize, rng: &mut dyn RngCore) -> Vec<usize> {
        let dim = self.memory.dim;
        let mut rows = std::mem::take(&mut self.rows);
        rows.clear();
        let mut y: Vec<usize> = Vec::new();
        let represented: Vec<usize> = self
            .memory
            .classes
            .iter()
            .map(|c| c.represented() as usize)
            .collect();
        let caps = match &self.rehearsal_budget {
            Some(b) => b.caps(&represented),
            None => represented.clone(),
        };
        let rows_needed = caps.iter().sum::<usize>() + new_rows;
        let capacity = match self.classifier.in_place() {
            Some(c) => c.rows_capacity(rows_needed, dim),
            None => rows_needed * dim,
        };
        let had = rows.capacity();
        rows.reserve(capacity);
        // A buffer just allocated has its pages mapped on a second thread while the draws fill
        // it; one kept from the last increment was mapped then.
        let pseudo: usize = caps.iter().sum();
        let fresh = if rows.capacity() != had {
            pseudo * dim
        } else {
            0
        };
        curio_core::prefault::filling(&mut rows, fresh, |rows| {
            for (i, class) in self.memory.classes.iter().enumerate() {
                let at_most = (caps[i] < represented[i]).then_some(caps[i]);
                let n = self.rehearsal.generate_into(class, dim, at_most, rng, rows);
                y.extend(std::iter::repeat_n(i, n));
            }
        });
        self.rows = rows;
        y
    }

    /// Class probabilities; columns follow [`Learner::labels`].
    pub fn predict_proba(&self, x: ArrayView2<'_, f32>) -> Result<Array2<f32>> {
        self.learned_something()?;
        self.classifier.predict_proba(x)
    }

    fn learned_something(&self) -> Result<()> {
        if self.memory.classes.is_empty() {
            return Err(CurioError::Empty(
                "the learner holds no class yet: learn one before predicting".into(),
            ));
        }
        Ok(())
    }

    /// The most probable class of each row.
    pub fn predict(&self, x: ArrayView2<'_, f32>) -> Result<Vec<Label>> {
        self.learned_something()?;
        let labels = self.memory.labels();
        Ok(self
            .classifier
            .predict(x)?
            .into_iter()
            .map(|j| labels[j])
            .collect())
    }

    /// Fraction of rows whose prediction equals `labels`.
    pub fn accuracy(&self, x: ArrayView2<'_, f32>, labels: &[Label]) -> Result<f64> {
        if x.nrows() == 0 {
            return Err(CurioError::Empty("no test vectors".into()));
        }
        let pred = self.predict(x)?;
        Ok(pred.iter().zip(labels).filter(|(a, b)| a == b).count() as f64 / labels.len() as f64)
    }

    /// The learned classes, in output order.
    pub fn labels(&self) -> Vec<Label> {
        self.memory.labels()
    }

    /// Cluster statistics of every learned class.
    pub fn memory(&self) -> &ClusterMemory {
        &self.memory
    }

    /// Increments learned so far.
    pub fn increments(&self) -> usize {
        self.increments
    }

    /// The classifier (for saving its state).
    pub fn classifier(&self) -> &dyn Classifier {
        self.classifier.as_ref()
    }

    /// Replace the memory and classifier parameters with saved ones (see `curio-registry`'s state file).
    pub fn restore(
        &mut self,
        memory: ClusterMemory,
        classifier: &curio_core::ClassifierState,
        increments: usize,
    ) -> Result<()> {
        self.classifier.load_state(classifier)?;
        self.memory = memory;
        self.increments = increments;
        self.ahead = None;
        Ok(())
    }

    /// The component names, `clusterer/rehearsal/classifier`.
    pub fn describe(&self) -> String {
        format!(
            "{}/{}/{}",
            self.clusterer.name(),
            self.rehearsal.name(),
            self.classifier.name()
        )
    }
}

impl LearnerView for Learner {
    fn memory(&self) -> &ClusterMemory {
        &self.memory
    }

    fn predict_proba(&self, x: ArrayView2<'_, f32>) -> Result<Array2<f32>> {
        self.classifier.predict_proba(x)
    }

    fn threshold(&self) -> Option<f64> {
        self.threshold
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use curio_classifier::NearestCentroidParams;
    use curio_cluster::AggVarParams;
    use curio_core::Checked;
    use curio_rehearsal::GaussianParams;
    use rand::SeedableRng;

    #[test]
    fn learns_new_classes_and_continues_known_ones() {
        let mut l = Learner::new(
            Box::new(AggVarParams { threshold: 1.0 }.check().unwrap()),
            Box::new(GaussianParams::default().check().unwrap()),
            Box::new(NearestCentroidParams::default().check().unwrap()),
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let a = ndarray::array![[0.0f32, 0.0], [0.1, 0.0]];
        let b = ndarray::array![[5.0f32, 5.0]];
        l.learn(a.view(), 7, &mut rng).unwrap();
        l.learn(b.view(), 3, &mut rng).unwrap();
        l.learn(ndarray::array![[0.0f32, 0.1]].view(), 7, &mut rng)
            .unwrap();
        assert_eq!(l.labels(), vec![7, 3]);
        assert_eq!(l.memory().classes[0].clusters.len(), 1);
        assert_eq!(l.memory().classes[0].represented(), 3);
        assert_eq!(
            l.predict(ndarray::array![[4.0f32, 4.0], [0.2, 0.2]].view())
                .unwrap(),
            vec![3, 7]
        );
        assert!(l
            .learn(ndarray::array![[1.0f32]].view(), 3, &mut rng)
            .is_err());
        // Each cluster is tagged with the increment whose instance created it; the third
        // increment merged into increment 1's cluster and created none.
        let origin = |l: &Learner, c: usize| -> Vec<Option<u64>> {
            l.memory().classes[c]
                .clusters
                .iter()
                .map(|k| k.origin)
                .collect()
        };
        assert_eq!(
            (origin(&l, 0), origin(&l, 1)),
            (vec![Some(1)], vec![Some(2)])
        );
        l.learn(ndarray::array![[9.0f32, 0.0]].view(), 7, &mut rng)
            .unwrap();
        assert_eq!(origin(&l, 0), vec![Some(1), Some(4)]);
    }

    /// A real head that, once told to, fits and then reports an error (a fit that fails late).
    #[derive(Debug)]
    struct FailsLate(
        Box<dyn Classifier>,
        std::sync::Arc<std::sync::atomic::AtomicBool>,
    );

    impl Classifier for FailsLate {
        fn name(&self) -> &str {
            "fails-late"
        }
        fn fit(&mut self, d: &TrainingSet, m: &ClusterMemory, r: &mut dyn RngCore) -> Result<()> {
            self.0.fit(d, m, r)?;
            if self.1.load(std::sync::atomic::Ordering::SeqCst) {
                return Err(CurioError::Other("the fit failed".into()));
            }
            Ok(())
        }
        fn predict_proba(&self, x: ArrayView2<'_, f32>) -> Result<Array2<f32>> {
            self.0.predict_proba(x)
        }
        fn state(&self) -> curio_core::ClassifierState {
            self.0.state()
        }
        fn load_state(&mut self, s: &curio_core::ClassifierState) -> Result<()> {
            self.0.load_state(s)
        }
    }

    #[test]
    fn the_increment_times_cover_its_parts_and_no_more() {
        let mut l = Learner::new(
            Box::new(AggVarParams { threshold: 1.0 }.check().unwrap()),
            Box::new(GaussianParams::default().check().unwrap()),
            Box::new(NearestCentroidParams::default().check().unwrap()),
        );
        assert_eq!(l.last_increment_times(), IncrementTimes::default());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let x = Array2::from_shape_fn((200, 16), |(i, j)| ((i * 7 + j * 3) % 11) as f32);
        l.learn(x.view(), 1, &mut rng).unwrap();
        let t = std::time::Instant::now();
        l.learn((&x + 30.0).view(), 2, &mut rng).unwrap();
        let wall = t.elapsed();
        let times = l.last_increment_times();
        // Class 1's clusters were drawn from, class 2's features clustered, the head fitted.
        assert!(times.rehearsal > std::time::Duration::ZERO, "{times:?}");
        assert!(times.clustering > std::time::Duration::ZERO, "{times:?}");
        assert!(times.fit > std::time::Duration::ZERO, "{times:?}");
        assert!(
            times.rehearsal + times.clustering + times.fit <= wall,
            "{times:?} > {wall:?}"
        );
    }

    #[test]
    fn a_failed_increment_changes_nothing() {
        let fail = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let head = NearestCentroidParams::default().check().unwrap();
        let mut l = Learner::new(
            Box::new(AggVarParams { threshold: 1.0 }.check().unwrap()),
            Box::new(GaussianParams::default().check().unwrap()),
            Box::new(FailsLate(Box::new(head), fail.clone())),
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        l.learn(ndarray::array![[0.0f32, 0.0]].view(), 1, &mut rng)
            .unwrap();
        l.learn(ndarray::array![[5.0f32, 5.0]].view(), 2, &mut rng)
            .unwrap();
        let probe = ndarray::array![[9.0f32, 0.0], [4.0, 4.0], [0.1, 0.0]];
        let (memory, head, p) = (
            l.memory().clone(),
            l.classifier.state(),
            l.predict_proba(probe.view()).unwrap(),
        );
        let times = l.last_increment_times();
        fail.store(true, std::sync::atomic::Ordering::SeqCst);
        // A new class and a known one in one increment; the head fits, then fails.
        let (x3, x1) = (
            ndarray::array![[9.0f32, 0.0]],
            ndarray::array![[0.0f32, 3.0]],
        );
        let batch = [
            Labeled {
                features: x3.view(),
                label: 3,
            },
            Labeled {
                features: x1.view(),
                label: 1,
            },
        ];
        let e = l.learn_increment(&batch, &mut rng).unwrap_err().to_string();
        assert!(e.contains("the fit failed"), "{e}");
        assert_eq!(l.memory(), &memory);
        assert_eq!(l.classifier.state(), head);
        assert_eq!(l.predict_proba(probe.view()).unwrap(), p);
        assert_eq!(l.increments(), 2);
        assert_eq!(
            l.last_increment_times(),
            times,
            "the last successful increment's"
        );
        // Retried, it learns the increment once.
        fail.store(false, std::sync::atomic::Ordering::SeqCst);
        l.learn_increment(&batch, &mut rng).unwrap();
        assert_eq!(l.labels(), vec![1, 2, 3]);
        assert_eq!(l.memory().classes[0].represented(), 2);
    }

    /// Records how many rows each fit trains on.
    type Fits = std::sync::Arc<std::sync::Mutex<Vec<(usize, Vec<usize>)>>>;
    #[derive(Debug, Default)]
    struct Counting(Fits);

    impl Classifier for Counting {
        fn name(&self) -> &str {
            "counting"
        }
        fn fit(
            &mut self,
            data: &TrainingSet,
            _memory: &ClusterMemory,
            _rng: &mut dyn RngCore,
        ) -> Result<()> {
            let mut per = vec![0; data.n_classes];
            for &y in &data.y {
                per[y] += 1;
            }
            self.0.lock().unwrap().push((data.x.nrows(), per));
            Ok(())
        }
        fn predict_proba(&self, x: ArrayView2<'_, f32>) -> Result<Array2<f32>> {
            Ok(Array2::zeros((x.nrows(), 1)))
        }
        fn state(&self) -> curio_core::ClassifierState {
            Default::default()
        }
        fn load_state(&mut self, _state: &curio_core::ClassifierState) -> Result<()> {
            Ok(())
        }
    }

    fn linear_learner() -> Learner {
        Learner::new(
            Box::new(AggVarParams { threshold: 0.5 }.check().unwrap()),
            Box::new(GaussianParams::default().check().unwrap()),
            Box::new(
                curio_classifier::LinearHeadParams::default()
                    .check()
                    .unwrap(),
            ),
        )
    }

    fn four_d_blob(c: f32, n: usize) -> Array2<f32> {
        Array2::from_shape_fn((n, 4), |(i, j)| {
            c * 3.0 + ((i * 7 + j * 3) % 5) as f32 * 0.1
        })
    }

    /// Bits of the learner's memory, head and probabilities on a few points.
    fn fingerprint(l: &Learner) -> (ClusterMemory, curio_core::ClassifierState, Vec<u32>) {
        let p = l.predict_proba(four_d_blob(1.0, 3).view()).unwrap();
        (
            l.memory().clone(),
            l.classifier().state(),
            p.iter().map(|v| v.to_bits()).collect(),
        )
    }

    #[test]
    fn drawing_ahead_gives_the_bits_of_drawing_in_the_increment() {
        let teach = |ahead: bool| {
            let mut l = linear_learner();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
            let mut used = Vec::new();
            for (label, n) in [(0, 6), (1, 5), (0, 4), (2, 6), (1, 3)] {
                let x = four_d_blob(label as f32, n);
                if ahead {
                    l.draw_ahead(x.nrows(), &mut rng);
                }
                l.learn(x.view(), label, &mut rng).unwrap();
                used.push(l.last_increment_times().drawn_ahead);
            }
            (fingerprint(&l), used)
        };
        let (inline, not_used) = teach(false);
        let (ahead, used) = teach(true);
        assert_eq!(not_used, vec![false; 5]);
        assert_eq!(used, vec![true; 5]);
        assert!(inline == ahead, "drawing ahead changed the learner");
    }

    #[test]
    fn draws_made_before_a_restore_are_not_used() {
        // Two learners with as many increments but different memories.
        let (mut a, mut b) = (linear_learner(), linear_learner());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for label in [0, 1] {
            a.learn(four_d_blob(label as f32, 4).view(), label, &mut rng)
                .unwrap();
            b.learn(four_d_blob(label as f32 + 0.5, 6).view(), label, &mut rng)
                .unwrap();
        }
        let x = four_d_blob(2.0, 3);
        let mut want = linear_learner();
        want.restore(b.memory().clone(), &b.classifier().state(), 2)
            .unwrap();
        want.learn(x.view(), 2, &mut rand_chacha::ChaCha8Rng::seed_from_u64(5))
            .unwrap();
        // `a` draws ahead from its own memory, then is restored to `b`'s.
        a.draw_ahead(3, &mut rand_chacha::ChaCha8Rng::seed_from_u64(7));
        a.restore(b.memory().clone(), &b.classifier().state(), 2)
            .unwrap();
        a.learn(x.view(), 2, &mut rand_chacha::ChaCha8Rng::seed_from_u64(5))
            .unwrap();
        assert!(!a.last_increment_times().drawn_ahead);
        assert!(
            fingerprint(&a) == fingerprint(&want),
            "stale draws were used"
        );
    }

    #[test]
    fn a_rehearsal_budget_caps_the_pseudo_exemplars_per_increment() {
        // Three classes of 40, 20 and 10 points in tight blobs, then a fourth of 5.
        let blob = |c: f32, n: usize| {
            Array2::from_shape_fn((n, 2), |(i, j)| c * 10.0 + (i * 2 + j) as f32 * 0.01)
        };
        let run = |budget: Option<RehearsalBudget>| {
            let seen = Counting::default();
            let log = seen.0.clone();
            let mut l = Learner::new(
                Box::new(AggVarParams { threshold: 0.05 }.check().unwrap()),
                Box::new(GaussianParams::default().check().unwrap()),
                Box::new(seen),
            )
            .with_rehearsal_budget(budget);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
            for (label, n) in [(0, 40), (1, 20), (2, 10), (3, 5)] {
                l.learn(blob(label as f32, n).view(), label, &mut rng)
                    .unwrap();
            }
            let last = log.lock().unwrap().last().cloned().unwrap();
            last
        };
        // Without a budget: one pseudo-exemplar per point seen, plus the 5 new rows.
        assert_eq!(run(None), (75, vec![40, 20, 10, 5]));
        assert_eq!(
            run(Some(RehearsalBudget::PerClass(15))),
            (15 + 15 + 10 + 5, vec![15, 15, 10, 5])
        );
        // 21 in all, shared 40 : 20 : 10.
        assert_eq!(
            run(Some(RehearsalBudget::Total(21))),
            (21 + 5, vec![12, 6, 3, 5])
        );
    }
}
