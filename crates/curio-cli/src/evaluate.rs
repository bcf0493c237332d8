//! The evaluation commands: `eval`, `sweep` (locally or as a Slurm plan), `merge` and
//! `compare`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use curio_eval::sweep::Sweep;
use curio_registry::Registry;

use crate::cli::{EvalInputs, FeatureArgs, SlurmArgs};

/// A flag set by Ctrl-C or SIGTERM (the handler is installed once): evaluations stop starting
/// runs, finish the ones under way and report how many are done.
pub fn stop_flag() -> std::sync::Arc<std::sync::atomic::AtomicBool> {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, OnceLock};
    static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    FLAG.get_or_init(|| {
        let flag = Arc::new(AtomicBool::new(false));
        let f = flag.clone();
        // Without a handler (e.g. one is already installed) Ctrl-C simply ends the process.
        let _ = ctrlc::set_handler(move || {
            if !f.swap(true, Ordering::SeqCst) {
                eprintln!(
                    "\nstopping: finishing the runs under way (Ctrl-C again to leave at once)"
                );
            } else {
                std::process::exit(130);
            }
        });
        flag
    })
    .clone()
}

impl FeatureArgs {
    fn options(&self) -> curio_eval::PrepareOptions {
        curio_eval::PrepareOptions {
            progress: true,
            skip_unreadable: self.skip_unreadable,
            features: self.features.clone(),
            stop: Some(stop_flag()),
        }
    }
}

impl SlurmArgs {
    fn resources(&self) -> curio_slurm::Resources {
        let d = curio_slurm::Resources::default();
        curio_slurm::Resources {
            partition: self.partition.clone().or(d.partition),
            time: self.time.clone().unwrap_or(d.time),
            extract_time: self.extract_time.clone().unwrap_or(d.extract_time),
            mem: self.mem.clone().unwrap_or(d.mem),
            cpus_per_task: self.cpus_per_task.unwrap_or(d.cpus_per_task),
            runs_per_task: self.runs_per_task.unwrap_or(d.runs_per_task),
        }
    }

    /// The binary the jobs run: `--curio`, else this very binary (it has every kind of this
    /// registry, a third party's included).
    fn binary(&self) -> Result<PathBuf> {
        match &self.curio {
            Some(c) => Ok(c.clone()),
            None => std::env::current_exe().context("cannot find this binary's path for --slurm"),
        }
    }

    /// Build the plan with `build` (given the binary and the resources), write it and print
    /// how to submit it. Feature files are refused: the feature job fills the cache.
    fn plan(
        &self,
        features: &FeatureArgs,
        build: impl FnOnce(
            &Path,
            curio_slurm::Resources,
        ) -> Result<curio_slurm::Plan, curio_slurm::SlurmError>,
    ) -> Result<()> {
        anyhow::ensure!(
            features.features.is_none(),
            "--features cannot be used with --slurm: the feature job extracts into the cache"
        );
        let plan = build(&self.binary()?, self.resources())?;
        let submit = plan.write()?;
        println!(
            "plan: {} runs, {} pending, {} array tasks of up to {} runs, run by {}\nsubmit with: bash {}",
            plan.runs.len(),
            plan.pending.len(),
            plan.tasks(),
            plan.resources.runs_per_task,
            plan.curio.display(),
            submit.display()
        );
        Ok(())
    }
}

/// `eval`: run the evaluation of the config into `out`, or plan it for Slurm.
pub fn eval(cache: &Path, inputs: &EvalInputs, out: &Path, registry: &Registry) -> Result<()> {
    let EvalInputs {
        features, slurm, ..
    } = inputs;
    let mut cfg = curio_eval::EvalConfig::load(&inputs.config)?;
    if let Some(r) = &inputs.root {
        cfg.set_root(r.clone())?;
    }
    if let Some(dir) = &slurm.slurm {
        return slurm.plan(features, |bin, resources| {
            curio_slurm::Plan::for_eval(cfg, dir, bin, cache, resources, registry)
        });
    }
    eprintln!(
        "evaluation `{}`: {} strategies x {} seeds, {} increments",
        cfg.name,
        cfg.strategies.len(),
        cfg.protocol.seeds.len(),
        cfg.protocol.increments
    );
    let prep = curio_eval::prepare_with(&cfg, cache, registry, &features.options())?;
    eprintln!(
        "{} training instances, {} test images, {} classes",
        prep.instances.len(),
        prep.test_y.len(),
        prep.n_classes
    );
    let opts = curio_eval::EvalOptions {
        verbose: true,
        stop: Some(stop_flag()),
        ..Default::default()
    };
    let res = curio_eval::evaluate(&cfg, &prep, out, registry, &opts)?;
    println!("\n{}", curio_eval::report::table(&res));
    let paired = curio_eval::report::paired_table(&res);
    if !paired.is_empty() {
        println!("Paired differences (seed by seed, 95% paired-t CI):\n\n{paired}");
    }
    for f in [
        "report.md",
        "results.json",
        "results.csv",
        "fig3.png",
        "fig3.svg",
    ] {
        println!("{}", out.join(f).display());
    }
    Ok(())
}

/// `sweep`: every cell of the config's `[sweep]` (see [`curio_eval::sweep`]) is a full
/// evaluation under `OUT/cells/`, resumable run by run, and one combined table is written; or
/// the whole sweep is planned for Slurm.
pub fn sweep(cache: &Path, inputs: &EvalInputs, out: &Path, registry: &Registry) -> Result<()> {
    let EvalInputs {
        features, slurm, ..
    } = inputs;
    let sweep = Sweep::load(&inputs.config, inputs.root.clone())?;
    if let Some(dir) = &slurm.slurm {
        return slurm.plan(features, |bin, resources| {
            curio_slurm::Plan::for_sweep(&sweep, dir, bin, cache, resources, registry)
        });
    }
    eprintln!(
        "sweep: {} cells over {}",
        sweep.cells.len(),
        sweep.keys.join(" x ")
    );
    // Every cell's components are built before any feature is prepared.
    for cell in &sweep.cells {
        cell.config
            .check_components(registry)
            .with_context(|| format!("sweep cell {}", cell.values.join(", ")))?;
    }
    let prepare = features.options();
    let mut prepared: BTreeMap<String, curio_eval::Prepared> = BTreeMap::new();
    let mut rows = Vec::new();
    for (n, cell) in sweep.cells.iter().enumerate() {
        let cfg = &cell.config;
        // Features are extracted once per data set and backbone.
        let key = cfg.features_key();
        if !prepared.contains_key(&key) {
            prepared.insert(
                key.clone(),
                curio_eval::prepare_with(cfg, cache, registry, &prepare)?,
            );
        }
        eprintln!(
            "cell {}/{}: {}",
            n + 1,
            sweep.cells.len(),
            cell.values.join(", ")
        );
        let res = curio_eval::evaluate(
            cfg,
            &prepared[&key],
            &sweep.cell_dir(out, n),
            registry,
            &curio_eval::EvalOptions {
                stop: Some(stop_flag()),
                ..Default::default()
            },
        )?;
        rows.extend(curio_eval::sweep::rows(&cell.values, &res));
    }
    let md = curio_eval::sweep::write_table(out, &sweep.keys, &rows)?;
    println!("\n{md}");
    println!(
        "{}\n{}",
        out.join("sweep.md").display(),
        out.join("sweep.csv").display()
    );
    Ok(())
}

/// `merge`: a Slurm plan's results, as its merge job writes them.
pub fn merge(dir: &Path, registry: &Registry) -> Result<()> {
    let res = curio_slurm::merge(dir, registry)?;
    for r in &res {
        println!("{}", curio_eval::report::table(r));
    }
    println!("merged {} evaluations in {}", res.len(), dir.display());
    Ok(())
}

fn load_results(dir: &Path) -> Result<curio_eval::Results> {
    let path = dir.join("results.json");
    let text = std::fs::read_to_string(&path).with_context(|| path.display().to_string())?;
    serde_json::from_str(&text).with_context(|| path.display().to_string())
}

/// `compare`: the paired differences of two evaluations, second minus first.
pub fn compare(first: &Path, second: &Path) -> Result<()> {
    let (a, b) = (load_results(first)?, load_results(second)?);
    let order: Vec<String> = a.summaries.iter().map(|s| s.strategy.clone()).collect();
    let rows = curio_eval::between(&a.runs, &b.runs, &order, a.config.protocol.increments);
    anyhow::ensure!(
        !rows.is_empty(),
        "no strategy with the same seeds in {} and {}",
        first.display(),
        second.display()
    );
    use curio_core::text::signed;
    let ci = |d: &curio_eval::PairedDifference, p: usize| match d.ci95 {
        Some([lo, hi]) => format!(
            "{} [{}, {}]",
            signed(d.mean, p),
            signed(lo, p),
            signed(hi, p)
        ),
        None => signed(d.mean, p),
    };
    println!(
        "second ({}) minus first ({}), seed by seed, 95% paired-t CI\n",
        second.display(),
        first.display()
    );
    println!(
        "| strategy | pairs | AIA difference | all classes at, difference |\n|---|---|---|---|"
    );
    for r in rows {
        println!(
            "| {} | {} | {} | {} |",
            curio_eval::strategy_label(&r.strategy, r.diagnostic),
            r.aia.pairs,
            ci(&r.aia, 4),
            ci(&r.all_classes, 2)
        );
    }
    Ok(())
}
