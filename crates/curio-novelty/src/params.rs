//! The parameters of a novelty model: which score, which covariance, how an instance's images
//! combine, and which units of the memory calibrate a gate.

use curio_core::{check_positive, check_range, ParamError};
use serde::{Deserialize, Serialize};

/// Which novelty score: higher means less like anything learned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Score {
    /// Squared Mahalanobis distance to the nearest class mean under one covariance shared by all
    /// classes (Lee et al. 2018), divided by the dimension.
    Mahalanobis,
    /// The nearest class's Mahalanobis score minus that of one background Gaussian fitted to
    /// everything learned (Ren et al. 2021).
    RelativeMahalanobis,
    /// Distance to the nearest cluster, divided by the spread (RMS radius) of that cluster's class;
    /// minimised over classes.
    NormalizedDistance,
    /// Mean Euclidean distance to the `k` nearest cluster means.
    KNearest,
}

/// Which shared covariance the Mahalanobis scores use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Covariance {
    /// Per-dimension variances only.
    Diagonal,
    /// The full matrix (within-cluster diagonal plus between-cluster scatter), shrunk towards a
    /// multiple of the identity; costs a d x d Cholesky factorisation per query.
    Full,
    /// Per-dimension variances of each class's own spread, each pulled towards the shared
    /// diagonal by `class_prior` pseudo-vectors (a Gaussian per class, scored with its log
    /// determinant).
    PerClass,
}

/// Parameters of a [`NoveltyModel`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NoveltyParams {
    /// The score.
    pub score: Score,
    /// Covariance of the Mahalanobis scores.
    pub covariance: Covariance,
    /// Shrinkage `a` of the covariance towards `mean variance x I`: `(1 - a) S + a s I`.
    pub shrinkage: f64,
    /// Scale every vector to unit length first (Mueller and Hein 2025, "Mahalanobis++").
    pub normalize: bool,
    /// Neighbours of the `k-nearest` score.
    pub k: usize,
    /// How a candidate's images make one score.
    pub aggregate: Aggregate,
    /// With `covariance = "per-class"`: how many vectors' worth of the shared variance each
    /// class's own variance starts from.
    pub class_prior: f64,
}

/// How the images of an instance make its novelty score.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Aggregate {
    /// The score of the mean of its images' vectors.
    MeanVector,
    /// The smallest score of its images: an instance is only as novel as its most familiar view.
    /// Past instances (gate references) take the smallest score of their clusters.
    Min,
}

impl Default for NoveltyParams {
    fn default() -> Self {
        Self {
            score: Score::Mahalanobis,
            covariance: Covariance::Diagonal,
            shrinkage: 0.1,
            normalize: false,
            k: 3,
            aggregate: Aggregate::MeanVector,
            class_prior: 10.0,
        }
    }
}

impl NoveltyParams {
    /// The parameters if every field is in range (errors name the field as written).
    pub fn validated(&self) -> Result<NoveltyParams, ParamError> {
        check_range("novelty", "shrinkage", self.shrinkage, 0.0, 1.0)?;
        check_positive("novelty", "k", self.k as f64)?;
        check_positive("novelty", "class_prior", self.class_prior)?;
        if self.covariance == Covariance::Full && self.shrinkage <= 0.0 {
            return Err(ParamError::new(
                "novelty",
                "shrinkage",
                self.shrinkage,
                "a number in (0, 1] with covariance = \"full\" (the estimate is singular otherwise)",
            ));
        }
        Ok(self.clone())
    }
}

/// Which units of the memory the gate's references are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Reference {
    /// Past instances: the clusters each increment's instance created (`Cluster::origin`),
    /// scored by their count-weighted mean, like a candidate. Clusters without an origin are
    /// used one by one.
    Instances,
    /// Single clusters.
    Clusters,
}
