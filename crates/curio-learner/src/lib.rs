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

use curio_core::{
    Classifier, ClusterMemory, Clusterer, CurioError, Label, LearnerView, RehearsalGenerator,
    Result, TrainingSet,
};
use ndarray::{concatenate, Array2, ArrayView2, Axis};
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
    threshold: Option<f64>,
    increments: usize,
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
            threshold: None,
            increments: 0,
        }
    }

    /// Cap the total number of clusters (SPEC section 3's memory budget).
    pub fn with_max_clusters(mut self, max: Option<usize>) -> Self {
        self.max_clusters = max;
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

    /// Learn several labeled instances as one increment.
    pub fn learn_increment(&mut self, batch: &[Labeled<'_>], rng: &mut dyn RngCore) -> Result<()> {
        let Some(first) = batch.first() else {
            return Err(CurioError::Empty(
                "an increment needs at least one labeled instance".into(),
            ));
        };
        let dim = first.features.ncols();
        if self.memory.dim == 0 {
            self.memory.dim = dim;
        }
        for b in batch {
            if b.features.ncols() != self.memory.dim {
                return Err(CurioError::Dimension {
                    expected: self.memory.dim,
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
        // 1. Pseudo-exemplars of what every class held before this increment.
        let mut parts: Vec<Array2<f32>> = Vec::new();
        let mut y: Vec<usize> = Vec::new();
        for (i, class) in self.memory.classes.iter().enumerate() {
            let p = self.rehearsal.generate(class, dim, rng);
            y.extend(std::iter::repeat_n(i, p.nrows()));
            parts.push(p);
        }
        // 2. Cluster the new features; 4. they are trained on as they are.
        let increment = self.increments as u64 + 1;
        for b in batch {
            let i = self.memory.index_or_insert(b.label);
            let class = &mut self.memory.classes[i];
            let had: Vec<Option<u64>> = class.clusters.iter().map(|c| c.origin).collect();
            self.clusterer.update(class, b.features, rng)?;
            // Clusters appended by this update were created by this increment's instance,
            // unless the clusterer rebuilt the class (then the old tags are gone: leave none).
            let kept = class.clusters.len() >= had.len()
                && class.clusters.iter().zip(&had).all(|(c, o)| c.origin == *o);
            if kept {
                for c in class.clusters.iter_mut().skip(had.len()) {
                    c.origin.get_or_insert(increment);
                }
            }
            y.extend(std::iter::repeat_n(i, b.features.nrows()));
            parts.push(b.features.to_owned());
        }
        // 3. Budget.
        if let Some(max) = self.max_clusters {
            self.clusterer.reduce(&mut self.memory, max, rng)?;
        }
        let views: Vec<ArrayView2<'_, f32>> = parts.iter().map(|p| p.view()).collect();
        let x = concatenate(Axis(0), &views).map_err(|e| CurioError::Other(e.to_string()))?;
        let data = TrainingSet {
            x,
            y,
            n_classes: self.memory.n_classes(),
        };
        self.classifier.fit(&data, &self.memory, rng)?;
        self.increments += 1;
        Ok(())
    }

    /// Class probabilities; columns follow [`Learner::labels`].
    pub fn predict_proba(&self, x: ArrayView2<'_, f32>) -> Result<Array2<f32>> {
        self.classifier.predict_proba(x)
    }

    /// The most probable class of each row.
    pub fn predict(&self, x: ArrayView2<'_, f32>) -> Result<Vec<Label>> {
        let p = self.predict_proba(x)?;
        let labels = self.memory.labels();
        Ok(p.rows()
            .into_iter()
            .map(|r| {
                let mut best = 0;
                for (j, &v) in r.iter().enumerate() {
                    if v > r[best] {
                        best = j;
                    }
                }
                labels[best]
            })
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
}
