//! Curio on Slurm: an evaluation or a sweep handed to the cluster as job arrays, without a
//! scheduler of our own.
//!
//! [`Plan::for_eval`] or [`Plan::for_sweep`] lists every run (cell, strategy, seed) with the
//! config it needs; [`Plan::write`] stores it as `plan.json` beside an sbatch script,
//! `submit.sh`, that submits three jobs: one that extracts (or checks) the features once
//! ([`extract`]), a job array over the pending runs, chunked by [`Resources::runs_per_task`]
//! ([`run_task`]), and a merge job ([`merge`]) that writes what a local run writes. Run files are
//! written atomically into the shared output folder, so a killed task leaves no partial file;
//! planning again skips every finished run.
#![deny(missing_docs)]

mod plan;
mod script;
mod task;

pub use plan::{NeededKind, Plan, PlanCell, PlannedRun, Resources};
pub use task::{extract, merge, run_task, MergeReport, MissingRun, TaskReport};

use std::path::PathBuf;

/// Errors of planning, running and merging, each naming its file or run.
#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    /// The evaluation itself failed.
    #[error(transparent)]
    Eval(#[from] curio_eval::EvalError),
    /// A plan file is unreadable or does not fit.
    #[error("{path}: {message}")]
    Plan {
        /// The plan file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A bad option, named as the user wrote it.
    #[error("{0}")]
    Option(String),
    /// Runs are missing at the merge: their tasks failed or never ran.
    #[error("{}", .0.describe())]
    Missing(MergeReport),
}
