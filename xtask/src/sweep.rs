//! `cargo xtask sweep --config FILE`: an evaluation config plus a `[sweep]` table of parameter
//! values; every cell of the cross product (or of `[[sweep.cells]]`, a listed subset) is a full
//! evaluation under `OUT/cells/`, resumable run by run, and one combined table is written.
//!
//! ```toml
//! [sweep]
//! "learner.clusterer.threshold" = [12.0, 18.0, 24.0]
//! strategy = [{ kind = "curiosity" }, { kind = "softmax" }]   # sets [[strategies]]
//! "protocol.ask" = [1, 2]
//! "protocol.seeds" = [[0, 1, 2]]
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use toml::Value;

fn set_path(root: &mut Value, path: &str, v: Value) -> Result<()> {
    if path == "strategy" {
        let Value::Table(t) = root else {
            bail!("config is not a table")
        };
        t.insert("strategies".into(), Value::Array(vec![v]));
        return Ok(());
    }
    let mut cur = root;
    let parts: Vec<&str> = path.split('.').collect();
    for (i, p) in parts.iter().enumerate() {
        let Value::Table(t) = cur else {
            bail!("sweep key `{path}`: `{p}` is not inside a table")
        };
        if i + 1 == parts.len() {
            t.insert(p.to_string(), v);
            return Ok(());
        }
        cur = t
            .entry(p.to_string())
            .or_insert_with(|| Value::Table(Default::default()));
    }
    Ok(())
}

fn label(v: &Value) -> String {
    match v {
        Value::Table(t) => {
            let kind = t.get("kind").and_then(|k| k.as_str()).unwrap_or("?");
            let rest: Vec<String> = t
                .iter()
                .filter(|(k, _)| *k != "kind" && *k != "name")
                .map(|(k, v)| format!("{k}={}", label(v)))
                .collect();
            if rest.is_empty() {
                kind.to_string()
            } else {
                format!("{kind}({})", rest.join(","))
            }
        }
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// Run the sweep described in `config` into `out`.
pub fn run(
    cache: &Path,
    config: &Path,
    out: &Path,
    root: Option<std::path::PathBuf>,
    prepare: &curio_eval::PrepareOptions,
) -> Result<()> {
    let text = std::fs::read_to_string(config).with_context(|| config.display().to_string())?;
    let mut base: Value = toml::from_str(&text).with_context(|| config.display().to_string())?;
    let Value::Table(t) = &mut base else {
        bail!("{}: not a table", config.display())
    };
    let Some(Value::Table(sweep)) = t.remove("sweep") else {
        bail!("{}: no [sweep] table", config.display())
    };
    let mut axes: Vec<(String, Vec<Value>)> = Vec::new();
    let mut cells_listed: Option<Vec<BTreeMap<String, Value>>> = None;
    for (k, v) in sweep {
        match (k.as_str(), v) {
            ("cells", Value::Array(cells)) => {
                cells_listed = Some(
                    cells
                        .into_iter()
                        .map(|c| match c {
                            Value::Table(t) => Ok(t.into_iter().collect()),
                            _ => bail!("{}: sweep.cells entries must be tables", config.display()),
                        })
                        .collect::<Result<_>>()?,
                )
            }
            (_, Value::Array(vals)) if !vals.is_empty() => axes.push((k, vals)),
            (_, other) => bail!(
                "{}: sweep key `{k}` must list values, found {other}",
                config.display()
            ),
        }
    }
    let cells: Vec<BTreeMap<String, Value>> = match cells_listed {
        Some(c) => c,
        None => {
            let mut cells = vec![BTreeMap::new()];
            for (k, vals) in &axes {
                cells = cells
                    .into_iter()
                    .flat_map(|c| {
                        vals.iter().map(move |v| {
                            let mut c = c.clone();
                            c.insert(k.clone(), v.clone());
                            c
                        })
                    })
                    .collect();
            }
            cells
        }
    };
    let keys: Vec<String> = cells
        .first()
        .map(|c| c.keys().cloned().collect())
        .unwrap_or_default();
    eprintln!("sweep: {} cells over {}", cells.len(), keys.join(" x "));
    let registry = crate::registry();
    let mut prepared: BTreeMap<String, curio_eval::Prepared> = BTreeMap::new();
    let mut rows: Vec<(Vec<String>, curio_eval::StrategySummary)> = Vec::new();
    for (n, cell) in cells.iter().enumerate() {
        let mut v = base.clone();
        for (k, val) in cell {
            set_path(&mut v, k, val.clone())?;
            if k.starts_with("learner.clusterer") {
                if let Value::Table(t) = &mut v {
                    t.remove("calibrate");
                }
            }
        }
        let mut cfg = curio_eval::EvalConfig::parse(&toml::to_string(&v)?, config)?;
        if let Some(r) = &root {
            cfg.dataset.set_root(r.clone());
        }
        // Features are extracted once per data set and backbone.
        let key = serde_json::to_string(&(&cfg.dataset, &cfg.backbone))?;
        if !prepared.contains_key(&key) {
            prepared.insert(
                key.clone(),
                curio_eval::prepare_with(&cfg, cache, &registry, prepare)?,
            );
        }
        let values: Vec<String> = keys
            .iter()
            .map(|k| cell.get(k).map(label).unwrap_or_default())
            .collect();
        let slug: String = format!("cell{n:03}-{}", values.join("-"))
            .chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
                    c
                } else {
                    '_'
                }
            })
            .collect();
        eprintln!("cell {}/{}: {}", n + 1, cells.len(), values.join(", "));
        let res = curio_eval::evaluate(
            &cfg,
            &prepared[&key],
            &out.join("cells").join(slug),
            &registry,
            &curio_eval::EvalOptions {
                stop: Some(crate::stop_flag()),
                ..Default::default()
            },
        )?;
        for s in res.summaries {
            rows.push((values.clone(), s));
        }
    }
    // A `strategy` axis already names the strategy of each row.
    let (sh, sc) = if keys.iter().any(|k| k == "strategy") {
        ("", "")
    } else {
        (" strategy |", "strategy,")
    };
    let mut md = format!("| {} |{sh} runs | average incremental accuracy | all classes learned at | final accuracy |\n", keys.join(" | "));
    md.push_str(&format!(
        "|{}\n",
        "---|".repeat(keys.len() + 4 + sh.len().min(1))
    ));
    let mut csv = format!("{},{sc}runs,aia_mean,aia_std,all_classes_mean,all_classes_std,final_accuracy_mean,final_accuracy_std\n", keys.join(","));
    for (vals, s) in &rows {
        let all = s.all_classes_mean.map_or("never".into(), |m| {
            format!("{m:.1} ± {:.1}", s.all_classes_std.unwrap_or(0.0))
        });
        let (fm, fs) = (
            s.accuracy_mean.last().copied().unwrap_or(f64::NAN),
            s.accuracy_std.last().copied().unwrap_or(f64::NAN),
        );
        let name = if sh.is_empty() {
            String::new()
        } else {
            format!(" {} |", s.strategy)
        };
        md.push_str(&format!(
            "| {} |{name} {} | {:.4} ± {:.4} | {} | {:.4} ± {:.4} |\n",
            vals.join(" | "),
            s.runs,
            s.aia_mean,
            s.aia_std,
            all,
            fm,
            fs
        ));
        let quoted: Vec<String> = vals
            .iter()
            .map(|v| format!("\"{}\"", v.replace('"', "'")))
            .collect();
        csv.push_str(&format!(
            "{},{}{},{:.6},{:.6},{},{},{:.6},{:.6}\n",
            quoted.join(","),
            if sc.is_empty() {
                String::new()
            } else {
                format!("{},", s.strategy)
            },
            s.runs,
            s.aia_mean,
            s.aia_std,
            s.all_classes_mean
                .map_or(String::new(), |m| format!("{m:.3}")),
            s.all_classes_std
                .map_or(String::new(), |m| format!("{m:.3}")),
            fm,
            fs
        ));
    }
    curio_eval::write_atomic(&out.join("sweep.md"), md.as_bytes())?;
    curio_eval::write_atomic(&out.join("sweep.csv"), csv.as_bytes())?;
    println!("\n{md}");
    println!(
        "{}\n{}",
        out.join("sweep.md").display(),
        out.join("sweep.csv").display()
    );
    Ok(())
}
