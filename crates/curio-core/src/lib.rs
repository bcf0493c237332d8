//! The core of Curio: the five role traits of curiosity-driven continual learning, the types they
//! exchange, and the typed errors they return.
//!
//! The roles follow the pipeline of SPEC section 1: a [`FeatureExtractor`] turns images into
//! vectors, a [`QueryStrategy`] picks which unlabeled instances to ask about, a [`Clusterer`] keeps
//! per-class cluster statistics ([`ClusterMemory`]) instead of raw features, a
//! [`RehearsalGenerator`] draws pseudo-exemplars from those statistics, and a [`Classifier`] is
//! retrained on them. Implementations live in their own crates and depend only on this one.
#![deny(missing_docs)]

mod apportion;
mod error;
pub mod extract;
pub mod fsio;
pub mod kernels;
mod memory;
mod params;
pub mod prefault;
mod rng;
mod roles;
mod stats;
pub mod text;

pub use apportion::apportion;
pub use error::{CurioError, ParamError, Result};
pub use extract::{sha256_hex, unit_rows, Concat, Part, Sha256Writer};
pub use fsio::{write_atomic, write_atomic_with};
pub use memory::{ClassClusters, Cluster, ClusterMemory};
pub use params::{check_finite, check_positive, check_range, Checked};
pub use rng::{seeded_rng, CurioRng};
pub use roles::{
    argmax_rows, random_selection, select_by_scores, select_checked, top_k, Candidate, Classifier,
    ClassifierState, Clusterer, FeatureExtractor, FitInPlace, LearnerView, Preprocessing,
    QueryStrategy, RehearsalGenerator, Selection, TrainingSet,
};
pub use stats::quantile;

/// A class as the data set names it (a category index). The learner maps these to its own
/// dense indices in the order classes were first learned.
pub type Label = usize;

pub use ndarray;
pub use rand;
