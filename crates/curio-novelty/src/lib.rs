//! Label-free novelty detection for Curio: scores computed from the learner's cluster memory
//! alone (counts, means and variances; no stored image or feature), and the query strategies
//! built on them.
//!
//! - [`NoveltyModel`] — one of four [`Score`]s: tied-covariance Mahalanobis (diagonal or shrunk
//!   full, optionally on unit-length vectors), relative Mahalanobis, nearest-cluster distance over
//!   the class's spread, and mean distance to the k nearest centroids. It also scores the
//!   learner's own clusters with themselves or their class left out ([`References`]), which is
//!   how a gate is calibrated without pool labels.
//! - [`Novelty`] (`kind = "novelty"`) — always asks about the most novel candidate.
//! - [`Hybrid`] (`kind = "hybrid"`) — asks about the most novel candidate when a
//!   [`GateParams`] gate judges it to be of an unseen class, and otherwise defers to another
//!   strategy (margin by default).
//! - [`missing_mass`], [`discovery_weights`] — how likely a new class still is, from the
//!   learner's own answers (Good–Turing), for a gate that follows the discovery rate.
//!
//! docs/strategies.md gives the formulas.
#![deny(missing_docs)]

mod answers;
mod discovery;
mod gate;
mod hybrid;
mod model;
mod moments;
mod novelty;
mod params;
mod reference;
mod whiten;

pub use answers::{answers, Answer};
pub use discovery::{discovery_weights, missing_mass};
pub use gate::{equal_error, learned_threshold, learned_threshold_weighted, GateParams, GateRule};
pub use hybrid::{Hybrid, HybridParams};
pub use model::{Exclude, NoveltyModel, Point};
pub use novelty::{candidate_scores, Novelty};
pub use params::{Aggregate, Covariance, NoveltyParams, Reference, Score};
pub use reference::References;

#[cfg(test)]
mod fixtures;
