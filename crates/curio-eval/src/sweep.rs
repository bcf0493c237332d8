//! Parameter sweeps: an evaluation config plus a `[sweep]` table of parameter values; every cell
//! of the cross product (or of `[[sweep.cells]]`, a listed subset) is a full evaluation, and
//! one combined table compares them.
//!
//! ```toml
//! [sweep]
//! "learner.clusterer.threshold" = [12.0, 18.0, 24.0]
//! strategy = [{ kind = "curiosity" }, { kind = "softmax" }]   # sets [[strategies]]
//! "protocol.ask" = [1, 2]
//! "protocol.seeds" = [[0, 1, 2]]
//! ```

use curio_core::text::fixed;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use toml::Value;

use crate::{EvalConfig, EvalError, StrategySummary};

/// A sweep, expanded into its cells.
#[derive(Debug, Clone)]
pub struct Sweep {
    /// The swept keys, in table order.
    pub keys: Vec<String>,
    /// Every cell, in order.
    pub cells: Vec<Cell>,
}

/// One cell of a sweep: a complete evaluation config.
#[derive(Debug, Clone)]
pub struct Cell {
    /// The value of each key, as written in the table.
    pub values: Vec<String>,
    /// The cell's folder name under `cells/`.
    pub slug: String,
    /// The config with the cell's values set.
    pub config: EvalConfig,
}

fn bad(path: &Path, message: String) -> EvalError {
    EvalError::Config {
        path: path.to_path_buf(),
        message,
    }
}

fn set_path(root: &mut Value, path: &str, v: Value) -> Result<(), String> {
    if path == "strategy" {
        let Value::Table(t) = root else {
            return Err("the config is not a table".into());
        };
        t.insert("strategies".into(), Value::Array(vec![v]));
        return Ok(());
    }
    let mut cur = root;
    let parts: Vec<&str> = path.split('.').collect();
    for (i, p) in parts.iter().enumerate() {
        let Value::Table(t) = cur else {
            return Err(format!("sweep key `{path}`: `{p}` is not inside a table"));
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

impl Sweep {
    /// Read the sweep in `config`; `root` overrides every cell's data set location.
    pub fn load(config: &Path, root: Option<PathBuf>) -> Result<Sweep, EvalError> {
        let text = std::fs::read_to_string(config).map_err(|e| bad(config, e.to_string()))?;
        let mut base: Value = toml::from_str(&text).map_err(|e| bad(config, e.to_string()))?;
        let Value::Table(t) = &mut base else {
            return Err(bad(config, "not a table".into()));
        };
        let Some(Value::Table(sweep)) = t.remove("sweep") else {
            return Err(bad(config, "no [sweep] table".into()));
        };
        let mut axes: Vec<(String, Vec<Value>)> = Vec::new();
        let mut listed: Option<Vec<BTreeMap<String, Value>>> = None;
        for (k, v) in sweep {
            match (k.as_str(), v) {
                ("cells", Value::Array(cells)) => {
                    listed = Some(
                        cells
                            .into_iter()
                            .map(|c| match c {
                                Value::Table(t) => Ok(t.into_iter().collect()),
                                _ => Err(bad(config, "sweep.cells entries must be tables".into())),
                            })
                            .collect::<Result<_, _>>()?,
                    )
                }
                (_, Value::Array(vals)) if !vals.is_empty() => axes.push((k, vals)),
                (_, other) => {
                    return Err(bad(
                        config,
                        format!("sweep key `{k}` must list values, found {other}"),
                    ))
                }
            }
        }
        let cells: Vec<BTreeMap<String, Value>> = match listed {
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
        let mut out = Vec::new();
        for (n, cell) in cells.iter().enumerate() {
            let mut v = base.clone();
            for (k, val) in cell {
                set_path(&mut v, k, val.clone()).map_err(|m| bad(config, m))?;
                // A swept threshold is meant literally: calibration would overwrite it.
                if k.starts_with("learner.clusterer") {
                    if let Value::Table(t) = &mut v {
                        t.remove("calibrate");
                    }
                }
            }
            let text = toml::to_string(&v).map_err(|e| bad(config, e.to_string()))?;
            let mut cfg = EvalConfig::parse(&text, config)?;
            if let Some(r) = &root {
                cfg.set_root(r.clone())?;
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
            out.push(Cell {
                values,
                slug,
                config: cfg,
            });
        }
        Ok(Sweep { keys, cells: out })
    }

    /// The folder of cell `cell` under the sweep's output folder `out`.
    pub fn cell_dir(&self, out: &Path, cell: usize) -> PathBuf {
        out.join("cells").join(&self.cells[cell].slug)
    }
}

/// The combined table, markdown and CSV, of every cell's strategy summaries.
pub fn table(keys: &[String], rows: &[(Vec<String>, StrategySummary)]) -> (String, String) {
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
    let mut csv = format!("{},{sc}diagnostic,runs,aia_mean,aia_std,all_classes_mean,all_classes_std,final_accuracy_mean,final_accuracy_std\n", keys.join(","));
    for (vals, s) in rows {
        let all = s.all_classes_mean.map_or("never".into(), |m| {
            format!(
                "{} ± {}",
                fixed(m, 1),
                fixed(s.all_classes_std.unwrap_or(0.0), 1)
            )
        });
        let (fm, fs) = (
            s.accuracy_mean.last().copied().unwrap_or(f64::NAN),
            s.accuracy_std.last().copied().unwrap_or(f64::NAN),
        );
        let mark = if s.diagnostic { " (diagnostic)" } else { "" };
        let (vals_md, name) = if sh.is_empty() {
            // The strategy axis names it: the mark goes on that value.
            let at = keys.iter().position(|k| k == "strategy").unwrap_or(0);
            let mut v = vals.clone();
            if let Some(x) = v.get_mut(at) {
                x.push_str(mark);
            }
            (v, String::new())
        } else {
            (
                vals.clone(),
                format!(" {} |", crate::strategy_label(&s.strategy, s.diagnostic)),
            )
        };
        md.push_str(&format!(
            "| {} |{name} {} | {} ± {} | {} | {} ± {} |\n",
            vals_md.join(" | "),
            s.runs,
            fixed(s.aia_mean, 4),
            fixed(s.aia_std, 4),
            all,
            fixed(fm, 4),
            fixed(fs, 4)
        ));
        let quoted: Vec<String> = vals
            .iter()
            .map(|v| format!("\"{}\"", v.replace('"', "'")))
            .collect();
        csv.push_str(&format!(
            "{},{}{},{},{:.6},{:.6},{},{},{:.6},{:.6}\n",
            quoted.join(","),
            if sc.is_empty() {
                String::new()
            } else {
                format!("{},", s.strategy)
            },
            s.diagnostic,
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
    (md, csv)
}

/// Write `sweep.md` and `sweep.csv` into `out`; returns the markdown.
pub fn write_table(
    out: &Path,
    keys: &[String],
    rows: &[(Vec<String>, StrategySummary)],
) -> Result<String, EvalError> {
    let (md, csv) = table(keys, rows);
    crate::write_atomic(&out.join("sweep.md"), md.as_bytes())?;
    crate::write_atomic(&out.join("sweep.csv"), csv.as_bytes())?;
    Ok(md)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(name: &str, diagnostic: bool) -> StrategySummary {
        StrategySummary {
            strategy: name.into(),
            diagnostic,
            runs: 2,
            accuracy_mean: vec![0.5],
            accuracy_std: vec![0.1],
            classes_mean: vec![2.0],
            classes_std: vec![0.0],
            aia_mean: 0.5,
            aia_std: 0.1,
            all_classes_mean: None,
            all_classes_std: None,
            all_classes_reached: 0,
            fallback_increments: 0,
            discovery: Default::default(),
            gap_closed: None,
            gap_closed_ci95: None,
        }
    }

    #[test]
    fn diagnostics_are_marked_in_both_tables() {
        let rows = vec![
            (vec!["1".to_string()], summary("margin", false)),
            (vec!["1".to_string()], summary("oracle", true)),
        ];
        let (md, csv) = table(&["seed".into()], &rows);
        assert!(
            md.contains("| oracle (diagnostic) |") && md.contains("| margin |"),
            "{md}"
        );
        let lines: Vec<&str> = csv.lines().collect();
        assert!(lines[0].starts_with("seed,strategy,diagnostic,"), "{csv}");
        assert!(lines[1].starts_with("\"1\",margin,false,"), "{csv}");
        assert!(lines[2].starts_with("\"1\",oracle,true,"), "{csv}");
        // With a strategy axis, the mark goes on the axis value.
        let (md, _) = table(
            &["strategy".into()],
            &[(vec!["oracle".into()], summary("oracle", true))],
        );
        assert!(md.contains("| oracle (diagnostic) |"), "{md}");
    }
}
