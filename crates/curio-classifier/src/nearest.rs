use curio_core::{
    check_positive, Checked, Classifier, ClassifierState, ClusterMemory, CurioError, ParamError,
    Result, TrainingSet,
};
use ndarray::{Array1, Array2, ArrayView2, Axis};
use rand::RngCore;
use serde::{Deserialize, Serialize};

/// Parameters of [`NearestCentroid`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NearestCentroidParams {
    /// Probabilities are `softmax(-d / temperature)` over each class's nearest-cluster distance d.
    pub temperature: f64,
}

impl Default for NearestCentroidParams {
    fn default() -> Self {
        Self { temperature: 1.0 }
    }
}

impl Checked for NearestCentroidParams {
    type Output = NearestCentroid;
    fn check(&self) -> Result<NearestCentroid, ParamError> {
        let t = check_positive("nearest-centroid", "temperature", self.temperature)?;
        Ok(NearestCentroid {
            temperature: t as f32,
            centroids: Array2::zeros((0, 0)),
            owner: vec![],
            n_classes: 0,
        })
    }
}

/// The class of the nearest cluster mean over all clusters of all classes (CBCL's classifier).
#[derive(Debug, Clone)]
pub struct NearestCentroid {
    temperature: f32,
    centroids: Array2<f32>,
    owner: Vec<usize>,
    n_classes: usize,
}

impl Classifier for NearestCentroid {
    fn name(&self) -> &str {
        "nearest-centroid"
    }

    fn fit(
        &mut self,
        _data: &TrainingSet,
        memory: &ClusterMemory,
        _rng: &mut dyn RngCore,
    ) -> Result<()> {
        let m = memory.n_clusters();
        if m == 0 {
            return Err(CurioError::Empty(
                "nearest centroid needs at least one cluster".into(),
            ));
        }
        let mut c = Array2::zeros((m, memory.dim));
        self.owner.clear();
        for (row, (class, k)) in memory.iter_clusters().enumerate() {
            for (dst, v) in c.row_mut(row).iter_mut().zip(&k.mean) {
                *dst = *v as f32;
            }
            self.owner.push(class);
        }
        self.centroids = c;
        self.n_classes = memory.n_classes();
        Ok(())
    }

    fn predict_proba(&self, x: ArrayView2<'_, f32>) -> Result<Array2<f32>> {
        if self.n_classes == 0 {
            return Err(CurioError::Empty("nearest centroid not fitted".into()));
        }
        if x.ncols() != self.centroids.ncols() {
            return Err(CurioError::Dimension {
                expected: self.centroids.ncols(),
                got: x.ncols(),
            });
        }
        // Squared distances through one matrix product: |x|^2 - 2 x.c + |c|^2.
        let xx: Array1<f32> = x.map_axis(Axis(1), |r| r.dot(&r));
        let cc: Array1<f32> = self.centroids.map_axis(Axis(1), |r| r.dot(&r));
        let cross = x.dot(&self.centroids.t());
        let mut out = Array2::from_elem((x.nrows(), self.n_classes), f32::INFINITY);
        for (i, row) in cross.rows().into_iter().enumerate() {
            for (j, &xc) in row.iter().enumerate() {
                let d = (xx[i] - 2.0 * xc + cc[j]).max(0.0).sqrt();
                let o = &mut out[[i, self.owner[j]]];
                if d < *o {
                    *o = d;
                }
            }
        }
        for mut row in out.rows_mut() {
            let min = row.iter().cloned().fold(f32::INFINITY, f32::min);
            row.mapv_inplace(|d| (-(d - min) / self.temperature).exp());
            let s = row.sum();
            row.mapv_inplace(|v| v / s);
        }
        Ok(out)
    }

    fn state(&self) -> ClassifierState {
        let mut s = ClassifierState::default();
        if self.n_classes > 0 {
            s.tensors.insert(
                "centroids".into(),
                (
                    self.centroids.shape().to_vec(),
                    self.centroids.iter().cloned().collect(),
                ),
            );
            s.tensors.insert(
                "owner".into(),
                (
                    vec![self.owner.len()],
                    self.owner.iter().map(|&o| o as f32).collect(),
                ),
            );
        }
        s
    }

    fn load_state(&mut self, state: &ClassifierState) -> Result<()> {
        let (Some((shape, c)), Some((_, owner))) =
            (state.tensors.get("centroids"), state.tensors.get("owner"))
        else {
            self.n_classes = 0;
            return Ok(());
        };
        if shape.len() != 2 || owner.len() != shape[0] || c.len() != shape[0] * shape[1] {
            return Err(CurioError::State(
                "nearest centroid: centroids and owners do not fit together".into(),
            ));
        }
        self.centroids =
            Array2::from_shape_vec((shape[0], shape[1]), c.clone()).expect("checked shape");
        self.owner = owner.iter().map(|&o| o as usize).collect();
        self.n_classes = self.owner.iter().max().map_or(0, |m| m + 1);
        Ok(())
    }
}
