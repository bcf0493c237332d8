//! What the jobs run: the feature job, one array task, and the merge.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use curio_eval::{EvalOptions, PrepareOptions, Prepared, Select};
use curio_registry::Registry;

use crate::{Plan, SlurmError};

/// Each cell's prepared features, prepared once per data set and backbone (sweep cells
/// usually share them).
#[derive(Default)]
struct Preparer {
    by_key: BTreeMap<String, Prepared>,
}

impl Preparer {
    fn get(
        &mut self,
        plan: &Plan,
        cell: usize,
        registry: &Registry,
    ) -> Result<&Prepared, SlurmError> {
        let cfg = &plan.cells[cell].config;
        let key = cfg.features_key();
        if !self.by_key.contains_key(&key) {
            let prep =
                curio_eval::prepare_with(cfg, &plan.cache, registry, &PrepareOptions::default())?;
            self.by_key.insert(key.clone(), prep);
        }
        Ok(&self.by_key[&key])
    }
}

/// The feature job: extract every cell's features into the cache, once per data set and
/// backbone (cells sharing them reuse the file). Returns the feature files.
pub fn extract(dir: &Path, registry: &Registry) -> Result<Vec<PathBuf>, SlurmError> {
    let plan = Plan::load_for(dir, registry)?;
    let mut preparer = Preparer::default();
    let mut files = Vec::new();
    for c in 0..plan.cells.len() {
        if preparer
            .by_key
            .contains_key(&plan.cells[c].config.features_key())
        {
            continue;
        }
        let t = Instant::now();
        let prep = preparer.get(&plan, c, registry)?;
        let path = prep
            .features
            .as_ref()
            .map(|(p, _)| p.clone())
            .unwrap_or_default();
        eprintln!(
            "features of cell {c}: {} ({} instances, {:.1} s)",
            path.display(),
            prep.instances.len(),
            t.elapsed().as_secs_f64()
        );
        files.push(path);
    }
    Ok(files)
}

/// What one array task did.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskReport {
    /// Runs this task was given.
    pub runs: usize,
    /// Wall-clock seconds.
    pub seconds: f64,
    /// The process's peak resident memory, in bytes (where the OS reports it).
    pub peak_memory: Option<u64>,
}

/// Array task `task`: compute its runs (finished ones are reused), each written atomically into
/// its cell's `runs/` folder.
pub fn run_task(dir: &Path, task: usize, registry: &Registry) -> Result<TaskReport, SlurmError> {
    let t = Instant::now();
    let plan = Plan::load_for(dir, registry)?;
    if task >= plan.tasks() {
        return Err(SlurmError::Option(format!(
            "task {task}: the plan in {} has {} array tasks (0 to {})",
            dir.display(),
            plan.tasks(),
            plan.tasks().saturating_sub(1)
        )));
    }
    let mine = plan.task_runs(task);
    let mut by_cell: BTreeMap<usize, Vec<(usize, u64)>> = BTreeMap::new();
    for &i in mine {
        let r = &plan.runs[i];
        by_cell
            .entry(r.cell)
            .or_default()
            .push((r.strategy, r.seed));
    }
    let opts = EvalOptions {
        verbose: true,
        ..Default::default()
    };
    let mut preparer = Preparer::default();
    for (cell, which) in &by_cell {
        let prep = preparer.get(&plan, *cell, registry)?;
        curio_eval::evaluate_selected(
            &plan.cells[*cell].config,
            prep,
            &plan.cell_dir(*cell),
            registry,
            &opts,
            Select::Only(which),
        )?;
    }
    let report = TaskReport {
        runs: mine.len(),
        seconds: t.elapsed().as_secs_f64(),
        peak_memory: curio_eval::peak_memory_bytes(),
    };
    eprintln!(
        "task {task}: {} runs in {:.1} s, peak memory {}",
        report.runs,
        report.seconds,
        report.peak_memory.map_or("unknown".into(), |b| format!(
            "{:.0} MiB",
            b as f64 / 1048576.0
        ))
    );
    Ok(report)
}

/// A run the merge did not find.
#[derive(Debug, Clone, PartialEq)]
pub struct MissingRun {
    /// The sweep cell's values (empty for an evaluation).
    pub cell: Vec<String>,
    /// Strategy display name.
    pub strategy: String,
    /// Seed.
    pub seed: u64,
    /// The array task it was given to in this submission, with that task's log.
    pub task: Option<(usize, PathBuf)>,
}

/// The runs a merge found missing.
#[derive(Debug, Clone, PartialEq)]
pub struct MergeReport {
    /// The plan's folder.
    pub dir: PathBuf,
    /// Every missing run.
    pub missing: Vec<MissingRun>,
    /// Runs in the plan.
    pub total: usize,
}

impl MergeReport {
    /// The failed tasks with their logs, then how to resubmit.
    pub fn describe(&self) -> String {
        let mut s = format!(
            "{} of {} runs are missing in {}:\n",
            self.missing.len(),
            self.total,
            self.dir.display()
        );
        for m in &self.missing {
            let cell = if m.cell.is_empty() {
                String::new()
            } else {
                format!("[{}] ", m.cell.join(", "))
            };
            let task = match &m.task {
                Some((t, log)) => {
                    format!("task {t} failed or was cancelled, log {}", log.display())
                }
                None => "not in this submission".into(),
            };
            s.push_str(&format!("  {cell}{} seed {}: {task}\n", m.strategy, m.seed));
        }
        s.push_str("plan again with the same --slurm folder and submit: only the missing runs are computed");
        s
    }
}

/// Remove temporary files that killed tasks left in `runs` (none is running during a merge).
fn sweep_temporaries(runs: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(runs) else {
        return 0;
    };
    entries
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(".tmp"))
        .filter(|e| std::fs::remove_file(e.path()).is_ok())
        .count()
}

/// The merge: with every run on disk, write each cell's results.json, results.csv, report.md
/// and figures (and for a sweep sweep.md and sweep.csv) as a local run would. Otherwise
/// [`SlurmError::Missing`] lists the missing runs with their tasks' logs.
pub fn merge(dir: &Path, registry: &Registry) -> Result<Vec<curio_eval::Results>, SlurmError> {
    let plan = Plan::load_for(dir, registry)?;
    let mut preparer = Preparer::default();
    let mut missing = Vec::new();
    for c in 0..plan.cells.len() {
        let removed = sweep_temporaries(&plan.cell_dir(c).join("runs"));
        if removed > 0 {
            eprintln!("removed {removed} temporary files left by killed tasks");
        }
        let prep = preparer.get(&plan, c, registry)?;
        let status =
            curio_eval::run_status(&plan.cells[c].config, prep, &plan.cell_dir(c), registry)?;
        for ((strategy, seed), done) in status {
            if done {
                continue;
            }
            let i = plan
                .runs
                .iter()
                .position(|r| r.cell == c && r.strategy == strategy && r.seed == seed);
            let task = i
                .and_then(|i| plan.pending.iter().position(|&p| p == i))
                .map(|pos| pos / plan.resources.runs_per_task)
                .map(|t| (t, plan.task_log(t)));
            missing.push(MissingRun {
                cell: plan.cells[c].values.clone(),
                strategy: plan.cells[c].config.strategies[strategy].display(),
                seed,
                task,
            });
        }
    }
    if !missing.is_empty() {
        return Err(SlurmError::Missing(MergeReport {
            dir: plan.dir.clone(),
            missing,
            total: plan.runs.len(),
        }));
    }
    let mut results = Vec::new();
    let mut rows = Vec::new();
    for c in 0..plan.cells.len() {
        let res = curio_eval::evaluate_selected(
            &plan.cells[c].config,
            preparer.get(&plan, c, registry)?,
            &plan.cell_dir(c),
            registry,
            &EvalOptions::default(),
            Select::Nothing,
        )?
        .expect("a merge gives results");
        rows.extend(curio_eval::sweep::rows(&plan.cells[c].values, &res));
        results.push(res);
    }
    if let Some(keys) = &plan.sweep_keys {
        curio_eval::sweep::write_table(&plan.dir, keys, &rows)?;
    }
    Ok(results)
}
