//! `cargo xtask sweep --config FILE`: every cell of the config's `[sweep]` (see
//! [`curio_eval::sweep`]) is a full evaluation under `OUT/cells/`, resumable run by run, and one
//! combined table is written.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Result;
use curio_eval::sweep::Sweep;

/// Run the sweep described in `config` into `out`.
pub fn run(
    cache: &Path,
    config: &Path,
    out: &Path,
    root: Option<std::path::PathBuf>,
    prepare: &curio_eval::PrepareOptions,
) -> Result<()> {
    let sweep = Sweep::load(config, root)?;
    eprintln!(
        "sweep: {} cells over {}",
        sweep.cells.len(),
        sweep.keys.join(" x ")
    );
    let registry = crate::registry();
    let mut prepared: BTreeMap<String, curio_eval::Prepared> = BTreeMap::new();
    let mut rows = Vec::new();
    for (n, cell) in sweep.cells.iter().enumerate() {
        let cfg = &cell.config;
        // Features are extracted once per data set and backbone.
        let key = cfg.features_key();
        if !prepared.contains_key(&key) {
            prepared.insert(
                key.clone(),
                curio_eval::prepare_with(cfg, cache, &registry, prepare)?,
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
            &registry,
            &curio_eval::EvalOptions {
                stop: Some(crate::stop_flag()),
                ..Default::default()
            },
        )?;
        for s in res.summaries {
            rows.push((cell.values.clone(), s));
        }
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
