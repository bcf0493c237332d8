//! The rehearsal budget: a cap on the pseudo-exemplars rehearsed per increment.

use serde::{Deserialize, Serialize};

/// A cap on the pseudo-exemplars rehearsed per increment, so that an increment's cost stops
/// growing with everything learned (beyond the paper, which rehearses one per image seen).
/// In a config: `rehearsal_budget = { per_class = 500 }` or `{ total = 5000 }`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum RehearsalBudget {
    /// At most this many per old class.
    PerClass(usize),
    /// At most this many over all old classes, shared in proportion to the images each
    /// represents (at least one each while there are fewer classes than the budget).
    Total(usize),
}

impl RehearsalBudget {
    /// How many pseudo-exemplars each class gets, given how many images each represents.
    pub fn caps(&self, represented: &[usize]) -> Vec<usize> {
        match *self {
            RehearsalBudget::PerClass(b) => represented.iter().map(|&n| n.min(b)).collect(),
            RehearsalBudget::Total(t) => curio_core::apportion(represented, t),
        }
    }

    /// The budget's size (for validation: it must be at least 1).
    pub fn size(&self) -> usize {
        match *self {
            RehearsalBudget::PerClass(n) | RehearsalBudget::Total(n) => n,
        }
    }
}
