//! Query strategies for Curio (SPEC section 6): which of the m unlabeled candidates to ask about.
//!
//! - [`Curiosity`] — the paper's `A_j = m_j / Σ_i p_j^i`, with p (the probability of an image
//!   belonging to its most probable cluster) chosen by [`Probability`]; computed in log space.
//! - [`Uncertainty`] — classifier-based scores: least confidence (the paper's softmax baseline,
//!   or its literal "highest average" reading), entropy, margin, and the disagreement of the
//!   candidate's images.
//! - [`RandomQuery`] — uniform.
//! - [`OracleGate`] — diagnostics that read the true labels (`oracle-novel`, `oracle-gate`): an
//!   unseen-class candidate whenever one is offered, else another strategy. They bound what
//!   perfect novelty detection would give; [`gate_then`] is the "gate, then defer" rule they
//!   share with label-free gated strategies.
//!
//! Before any class is learned (and, for the classifier scores, while fewer than two are), the
//! scores carry no information: the strategies return no scores and selection falls back to
//! random, flagged in the [`curio_core::Selection`].
#![deny(missing_docs)]

mod curiosity;
mod oracle;
mod uncertainty;

pub use curiosity::{cluster_log_probabilities, Curiosity, CuriosityParams, Probability};
pub use oracle::{gate_then, rank_order, unseen_class_candidates, OracleGate};
pub use uncertainty::{RandomParams, RandomQuery, Uncertainty, UncertaintyKind, UncertaintyParams};

/// `ln Σ exp(v)`, stable.
pub fn log_sum_exp(v: impl IntoIterator<Item = f64> + Clone) -> f64 {
    let m = v.clone().into_iter().fold(f64::NEG_INFINITY, f64::max);
    if !m.is_finite() {
        return m;
    }
    m + v.into_iter().map(|x| (x - m).exp()).sum::<f64>().ln()
}
