//! The plan: every run of an evaluation or a sweep, which of them are pending, and the
//! resources each job asks for.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use curio_eval::{EvalConfig, Prepared};
use curio_registry::Registry;
use serde::{Deserialize, Serialize};

use crate::SlurmError;

/// Bumped when the plan's layout changes; an older plan is refused with a hint to plan again.
const PLAN_VERSION: u32 = 2;

/// Measured on this project's 2-core machine (docs/scale-out.md): an ETH-80 task of 4 runs x 50
/// increments takes 1.2-1.7 s and peaks at about 100 MiB. The defaults leave room for CORe50
/// (about 15 min per run, 1 GiB of features) and slower nodes.
const DEFAULT_TIME: &str = "01:00:00";
const DEFAULT_EXTRACT_TIME: &str = "02:00:00";
const DEFAULT_MEM: &str = "4G";
const DEFAULT_CPUS: usize = 2;
const DEFAULT_RUNS_PER_TASK: usize = 4;

/// What every job asks Slurm for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Resources {
    /// `--partition`; none: the cluster's default.
    pub partition: Option<String>,
    /// `--time` of an array task (`[D-]HH:MM:SS`, or minutes).
    pub time: String,
    /// `--time` of the feature job.
    pub extract_time: String,
    /// `--mem` of every job (e.g. `4G`).
    pub mem: String,
    /// `--cpus-per-task`; runs within a task use this many threads.
    pub cpus_per_task: usize,
    /// Runs computed by one array task.
    pub runs_per_task: usize,
}

impl Default for Resources {
    fn default() -> Self {
        Self {
            partition: None,
            time: DEFAULT_TIME.into(),
            extract_time: DEFAULT_EXTRACT_TIME.into(),
            mem: DEFAULT_MEM.into(),
            cpus_per_task: DEFAULT_CPUS,
            runs_per_task: DEFAULT_RUNS_PER_TASK,
        }
    }
}

fn check_time(field: &str, v: &str) -> Result<(), SlurmError> {
    // Slurm's forms: M, M:S, H:M:S, D-H, D-H:M, D-H:M:S.
    let (days, rest) = match v.split_once('-') {
        Some((d, r)) => (Some(d), r),
        None => (None, v),
    };
    let parts: Vec<&str> = rest.split(':').collect();
    let numeric = |s: &str| !s.is_empty() && s.chars().all(|c| c.is_ascii_digit());
    let ok = days.is_none_or(numeric) && parts.len() <= 3 && parts.iter().all(|p| numeric(p));
    if ok {
        Ok(())
    } else {
        Err(SlurmError::Option(format!(
            "{field} = `{v}`: expected a Slurm time such as 90, 01:30:00 or 1-00:00:00"
        )))
    }
}

impl Resources {
    /// Check every field, naming the option and the value as written.
    pub fn validate(&self) -> Result<(), SlurmError> {
        check_time("--time", &self.time)?;
        check_time("--extract-time", &self.extract_time)?;
        let m = self.mem.trim_end_matches(['K', 'M', 'G', 'T']);
        if m.is_empty() || !m.chars().all(|c| c.is_ascii_digit()) || m == "0" {
            return Err(SlurmError::Option(format!(
                "--mem = `{}`: expected a size such as 4G or 500M",
                self.mem
            )));
        }
        if self.cpus_per_task == 0 {
            return Err(SlurmError::Option(
                "--cpus-per-task = 0: expected an integer >= 1".into(),
            ));
        }
        if self.runs_per_task == 0 {
            return Err(SlurmError::Option(
                "--runs-per-task = 0: expected an integer >= 1".into(),
            ));
        }
        if let Some(p) = &self.partition {
            if p.is_empty()
                || !p
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.,".contains(c))
            {
                return Err(SlurmError::Option(format!(
                    "--partition = `{p}`: expected a partition name (letters, digits, - _ . ,)"
                )));
            }
        }
        Ok(())
    }
}

/// One evaluation of the plan: the whole evaluation, or one sweep cell.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PlanCell {
    /// The sweep values of the cell (empty for an evaluation).
    pub values: Vec<String>,
    /// Its output folder, relative to the plan's folder (empty: the plan's folder itself).
    pub out: PathBuf,
    /// The config it runs, with an absolute data set root.
    pub config: EvalConfig,
}

/// One run of the plan.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannedRun {
    /// Index into [`Plan::cells`].
    pub cell: usize,
    /// Index into the cell's strategies.
    pub strategy: usize,
    /// The strategy's display name.
    pub name: String,
    /// The seed.
    pub seed: u64,
}

/// A component kind a plan needs: its role (as in `Registry::kinds`) and kind.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct NeededKind {
    /// The role, e.g. `query strategy`.
    pub role: String,
    /// The kind, e.g. `margin`.
    pub kind: String,
}

/// Everything the jobs need, stored as `plan.json` in the plan's folder.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Plan {
    /// The plan format.
    pub version: u32,
    /// The config's name.
    pub name: String,
    /// The folder shared by every node: plan, scripts, logs, runs and results.
    pub dir: PathBuf,
    /// The binary the jobs run: the one that wrote the plan, unless told otherwise.
    pub curio: PathBuf,
    /// The component kinds the plan's configs name, which every job's binary must know.
    pub kinds: Vec<NeededKind>,
    /// The cache the features (and weights) are kept in.
    pub cache: PathBuf,
    /// The swept keys, for a sweep.
    pub sweep_keys: Option<Vec<String>>,
    /// The evaluations.
    pub cells: Vec<PlanCell>,
    /// Every run.
    pub runs: Vec<PlannedRun>,
    /// The runs (indices into `runs`) this submission computes, in array order.
    pub pending: Vec<usize>,
    /// What the jobs ask for.
    pub resources: Resources,
}

fn absolute(p: &Path) -> Result<PathBuf, SlurmError> {
    std::path::absolute(p).map_err(|e| SlurmError::Option(format!("{}: {e}", p.display())))
}

impl Plan {
    /// A plan for one evaluation, written into `dir` by [`Plan::write`].
    pub fn for_eval(
        cfg: EvalConfig,
        dir: &Path,
        curio: &Path,
        cache: &Path,
        resources: Resources,
        registry: &Registry,
    ) -> Result<Plan, SlurmError> {
        let cell = PlanCell {
            values: Vec::new(),
            out: PathBuf::new(),
            config: cfg,
        };
        Plan::new(vec![cell], None, dir, curio, cache, resources, registry)
    }

    /// A plan for every cell of `sweep`.
    pub fn for_sweep(
        sweep: &curio_eval::sweep::Sweep,
        dir: &Path,
        curio: &Path,
        cache: &Path,
        resources: Resources,
        registry: &Registry,
    ) -> Result<Plan, SlurmError> {
        let cells = sweep
            .cells
            .iter()
            .map(|c| PlanCell {
                values: c.values.clone(),
                out: Path::new("cells").join(&c.slug),
                config: c.config.clone(),
            })
            .collect();
        Plan::new(
            cells,
            Some(sweep.keys.clone()),
            dir,
            curio,
            cache,
            resources,
            registry,
        )
    }

    fn new(
        mut cells: Vec<PlanCell>,
        sweep_keys: Option<Vec<String>>,
        dir: &Path,
        curio: &Path,
        cache: &Path,
        resources: Resources,
        registry: &Registry,
    ) -> Result<Plan, SlurmError> {
        resources.validate()?;
        if !curio.is_file() {
            return Err(SlurmError::Option(format!(
                "{}: not found (the binary the jobs run, given with --curio)",
                curio.display()
            )));
        }
        let mut runs = Vec::new();
        for (i, cell) in cells.iter_mut().enumerate() {
            let cfg = &mut cell.config;
            // Every component is built here, and the data set indexed by `refresh` below
            // (once per data set and backbone), before anything is submitted.
            cfg.check_components(registry)?;
            if let Some(d) = &mut cfg.dataset {
                let root = absolute(d.root())?;
                d.set_root(root);
            }
            if let Some(f) = cfg.precomputed_file() {
                let f = absolute(&f)?;
                cfg.backbone
                    .params
                    .insert("file".into(), f.display().to_string().into());
            }
            for (s, sc) in cfg.strategies.iter().enumerate() {
                for &seed in &cfg.protocol.seeds {
                    runs.push(PlannedRun {
                        cell: i,
                        strategy: s,
                        name: sc.display(),
                        seed,
                    });
                }
            }
        }
        let mut kinds = std::collections::BTreeSet::new();
        for cell in &cells {
            for (role, kind) in cell.config.kinds_used() {
                // Only registered kinds: a config may name a backbone that is no component
                // (its features come from a file).
                if registry.has(role, &kind) {
                    kinds.insert(NeededKind {
                        role: role.into(),
                        kind,
                    });
                }
            }
        }
        let mut plan = Plan {
            version: PLAN_VERSION,
            kinds: kinds.into_iter().collect(),
            name: cells[0].config.name.clone(),
            dir: absolute(dir)?,
            curio: absolute(curio)?,
            cache: absolute(cache)?,
            sweep_keys,
            cells,
            pending: (0..runs.len()).collect(),
            runs,
            resources,
        };
        plan.refresh(registry)?;
        Ok(plan)
    }

    /// Drop the finished runs from `pending`. A cell's runs can only be checked once its
    /// features are in the cache (after a first feature job); until then all are pending.
    pub fn refresh(&mut self, registry: &Registry) -> Result<(), SlurmError> {
        let mut done = vec![false; self.runs.len()];
        // Cells sharing a data set and backbone share their cached features.
        let mut cached: BTreeMap<String, Option<Prepared>> = BTreeMap::new();
        for (c, cell) in self.cells.iter().enumerate() {
            let key = cell.config.features_key();
            if !cached.contains_key(&key) {
                let prep = curio_eval::prepare_cached(&cell.config, &self.cache, registry)?;
                cached.insert(key.clone(), prep);
            }
            let Some(prep) = &cached[&key] else {
                continue;
            };
            let status = curio_eval::run_status(&cell.config, prep, &self.cell_dir(c), registry)?;
            for (i, r) in self.runs.iter().enumerate() {
                if r.cell == c && status.contains(&((r.strategy, r.seed), true)) {
                    done[i] = true;
                }
            }
        }
        self.pending = (0..self.runs.len()).filter(|&i| !done[i]).collect();
        Ok(())
    }

    /// The output folder of cell `c`.
    pub fn cell_dir(&self, c: usize) -> PathBuf {
        self.dir.join(&self.cells[c].out)
    }

    /// Array tasks in this submission.
    pub fn tasks(&self) -> usize {
        self.pending.len().div_ceil(self.resources.runs_per_task)
    }

    /// The runs (indices into `runs`) of array task `task`.
    pub fn task_runs(&self, task: usize) -> &[usize] {
        let k = self.resources.runs_per_task;
        let start = (task * k).min(self.pending.len());
        &self.pending[start..(start + k).min(self.pending.len())]
    }

    /// The log file of array task `task`.
    pub fn task_log(&self, task: usize) -> PathBuf {
        self.dir.join("logs").join(format!("task-{task}.out"))
    }

    /// The plan file in `dir`.
    pub fn path(dir: &Path) -> PathBuf {
        dir.join("plan.json")
    }

    /// Write `plan.json` and the sbatch scripts into the plan's folder (atomically); returns the
    /// path of `submit.sh`.
    pub fn write(&self) -> Result<PathBuf, SlurmError> {
        std::fs::create_dir_all(self.dir.join("logs")).map_err(|e| SlurmError::Plan {
            path: self.dir.clone(),
            message: e.to_string(),
        })?;
        let json = serde_json::to_string_pretty(self).expect("a plan serialises");
        curio_eval::write_atomic(&Plan::path(&self.dir), json.as_bytes())?;
        crate::script::write_scripts(self)
    }

    /// Read the plan in `dir` and check that `registry` (this binary's) knows every kind the
    /// plan needs, before any work: a job run by another binary fails at once, naming the kind
    /// and the binary that wrote the plan.
    pub fn load_for(dir: &Path, registry: &Registry) -> Result<Plan, SlurmError> {
        let plan = Plan::load(dir)?;
        if let Some(k) = plan.kinds.iter().find(|k| !registry.has(&k.role, &k.kind)) {
            let known = registry.kinds_of(&k.role).join(", ");
            return Err(SlurmError::Plan {
                path: Plan::path(dir),
                message: format!(
                    "the plan needs the {} kind `{}`, which this binary ({}) does not know (it knows: {known}); run the plan's jobs with the binary that wrote it, {}",
                    k.role,
                    k.kind,
                    std::env::current_exe()
                        .map(|p| p.display().to_string())
                        .unwrap_or_else(|_| "?".into()),
                    plan.curio.display()
                ),
            });
        }
        Ok(plan)
    }

    /// Read the plan in `dir`.
    pub fn load(dir: &Path) -> Result<Plan, SlurmError> {
        let path = Plan::path(dir);
        let bad = |message: String| SlurmError::Plan {
            path: path.clone(),
            message,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| bad(e.to_string()))?;
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(e.to_string()))?;
        let version = v.get("version").and_then(|v| v.as_u64());
        if version != Some(PLAN_VERSION as u64) {
            let found = match v.get("version") {
                Some(x) => format!("version {x}"),
                None => "no version".into(),
            };
            return Err(bad(format!(
                "the plan has {found}, this curio reads version {PLAN_VERSION}; plan again with --slurm"
            )));
        }
        let plan: Plan = serde_json::from_value(v).map_err(|e| bad(e.to_string()))?;
        // A hand-edited plan is checked like the options that wrote it.
        plan.resources
            .validate()
            .map_err(|e| bad(format!("resources: {e}")))?;
        if let Some(&i) = plan.pending.iter().find(|&&i| i >= plan.runs.len()) {
            return Err(bad(format!(
                "pending run {i} is not among the {} runs",
                plan.runs.len()
            )));
        }
        if let Some(r) = plan.runs.iter().find(|r| r.cell >= plan.cells.len()) {
            return Err(bad(format!(
                "run `{} seed {}` names cell {}, of {}",
                r.name,
                r.seed,
                r.cell,
                plan.cells.len()
            )));
        }
        for (c, cell) in plan.cells.iter().enumerate() {
            cell.config
                .validate()
                .map_err(|e| bad(format!("cell {c}: {e}")))?;
        }
        // A run its cell does not have would be skipped by every task, silently.
        if let Some(r) = plan.runs.iter().find(|r| {
            let cfg = &plan.cells[r.cell].config;
            r.strategy >= cfg.strategies.len() || !cfg.protocol.seeds.contains(&r.seed)
        }) {
            return Err(bad(format!(
                "run `{} seed {}` (strategy {}) is not a run of cell {}, which has {} strategies and seeds {:?}",
                r.name,
                r.seed,
                r.strategy,
                r.cell,
                plan.cells[r.cell].config.strategies.len(),
                plan.cells[r.cell].config.protocol.seeds
            )));
        }
        Ok(plan)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hand_edited_plan_is_checked_like_the_options() {
        let dir = tempfile::tempdir().unwrap();
        let config = EvalConfig::parse(
            "name = \"p\"\n[dataset]\nkind = \"mnist\"\nroot = \"r\"\n[backbone]\nkind = \"none\"\n[learner]\nclusterer = { kind = \"agg-var\", threshold = 1.0 }\nrehearsal = { kind = \"gaussian\" }\nclassifier = { kind = \"linear\" }\n[protocol]\nincrements = 2\nseeds = [0]\n[[strategies]]\nkind = \"random\"\n",
            "p.toml".as_ref(),
        )
        .unwrap();
        let mut plan = Plan {
            version: PLAN_VERSION,
            name: "p".into(),
            dir: dir.path().to_path_buf(),
            curio: "curio".into(),
            kinds: Vec::new(),
            cache: "cache".into(),
            sweep_keys: None,
            cells: vec![PlanCell {
                values: Vec::new(),
                out: PathBuf::new(),
                config,
            }],
            runs: vec![PlannedRun {
                cell: 0,
                strategy: 0,
                name: "random".into(),
                seed: 0,
            }],
            pending: vec![0],
            resources: Resources::default(),
        };
        let save = |plan: &Plan| {
            std::fs::write(Plan::path(dir.path()), serde_json::to_string(plan).unwrap()).unwrap()
        };
        save(&plan);
        assert_eq!(Plan::load(dir.path()).unwrap().tasks(), 1);
        plan.resources.runs_per_task = 0;
        save(&plan);
        let e = Plan::load(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("plan.json") && e.contains("runs-per-task = 0"),
            "{e}"
        );
        plan.resources = Resources::default();
        // Runs that are not runs of their cell, which every task would skip, silently.
        for (strategy, seed, says) in [(1, 0, "strategy 1"), (0, 5, "seed 5")] {
            plan.runs[0].strategy = strategy;
            plan.runs[0].seed = seed;
            save(&plan);
            let e = Plan::load(dir.path()).unwrap_err().to_string();
            assert!(
                e.contains("is not a run of cell 0") && e.contains(says),
                "{e}"
            );
        }
        // The version as the file has it, not Rust's debug text.
        std::fs::write(Plan::path(dir.path()), r#"{"version": 7}"#).unwrap();
        let e = Plan::load(dir.path()).unwrap_err().to_string();
        assert!(e.contains("the plan has version 7,"), "{e}");
    }
}
