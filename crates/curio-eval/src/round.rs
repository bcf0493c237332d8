//! One question's round, as the protocol, `curio ask` and the benchmarks all run it: draw the
//! candidates, let the strategy select, check its pick, map it back to instances.

use curio_core::{LearnerView, QueryStrategy, Selection};

use crate::{draw_candidates, CandidateIds, Prepared};

/// What a round chose.
#[derive(Debug, Clone)]
pub struct Round {
    /// The instances offered (indices into the prepared data), in candidate order.
    pub offered: Vec<usize>,
    /// The instances chosen, best first.
    pub chosen: Vec<usize>,
    /// The strategy's selection (positions among the offered).
    pub selection: Selection,
}

/// Draw `m` candidates from `pool` with `pool_rng` (ids from `ids`; the true labels only for a
/// strategy that [reads them](QueryStrategy::reads_labels)), let `strategy` choose `k` of them
/// with `ask_rng`, and check the pick ([`curio_core::select_checked`]).
#[allow(clippy::too_many_arguments)]
pub fn choose(
    prep: &Prepared,
    pool: &[usize],
    m: usize,
    k: usize,
    ids: &CandidateIds,
    strategy: &dyn QueryStrategy,
    learner: &dyn LearnerView,
    pool_rng: &mut dyn rand::RngCore,
    ask_rng: &mut dyn rand::RngCore,
) -> curio_core::Result<Round> {
    let (offered, mut cands) = draw_candidates(prep, pool, m, ids, pool_rng);
    if strategy.reads_labels() {
        for (c, &i) in cands.iter_mut().zip(&offered) {
            c.label = Some(prep.labels[i]);
        }
    }
    let selection = curio_core::select_checked(strategy, learner, &cands, k, ask_rng)?;
    let chosen = selection.chosen.iter().map(|&c| offered[c]).collect();
    Ok(Round {
        offered,
        chosen,
        selection,
    })
}
