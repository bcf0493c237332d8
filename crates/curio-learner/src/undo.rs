//! What an increment saves before it starts, so that a failed increment changes nothing.

use curio_core::ClusterMemory;

use crate::Labeled;

/// What an increment may change in the memory, saved before it starts: the classes it learns
/// (a new one is removed again), or the whole memory when a cluster budget may reduce any class.
pub(crate) enum Undo {
    Whole(ClusterMemory),
    Classes {
        dim: usize,
        len: usize,
        saved: Vec<(usize, curio_core::ClassClusters)>,
    },
}

impl Undo {
    pub(crate) fn take(memory: &ClusterMemory, batch: &[Labeled<'_>], whole: bool) -> Self {
        if whole {
            return Undo::Whole(memory.clone());
        }
        let mut saved: Vec<(usize, curio_core::ClassClusters)> = Vec::new();
        for b in batch {
            if let Some(i) = memory.index_of(b.label) {
                if saved.iter().all(|(j, _)| *j != i) {
                    saved.push((i, memory.classes[i].clone()));
                }
            }
        }
        Undo::Classes {
            dim: memory.dim,
            len: memory.classes.len(),
            saved,
        }
    }

    pub(crate) fn apply(self, memory: &mut ClusterMemory) {
        match self {
            Undo::Whole(m) => *memory = m,
            Undo::Classes { dim, len, saved } => {
                memory.dim = dim;
                memory.classes.truncate(len);
                for (i, c) in saved {
                    memory.classes[i] = c;
                }
            }
        }
    }
}
