//! Parameter sweeps: an evaluation config plus a `[sweep]` table of parameter values; every cell
//! of the cross product (or of `[[sweep.cells]]`, a listed subset) is a full evaluation, and
//! one combined table compares them.
//!
//! ```toml
//! [sweep]
//! "learner.clusterer.threshold" = [12.0, 18.0, 24.0]
//! strategy = [{ kind = "curiosity" }, { kind = "softmax" }]   # beside the baseline
//! "strategies.curiosity.probability" = ["distance", "likelihood"]   # the others kept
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

/// The name a `[[strategies]]` entry is shown by: its `name`, else its kind and parameters.
fn display_name(v: &Value) -> String {
    v.get("name")
        .and_then(|n| n.as_str())
        .map(String::from)
        .unwrap_or_else(|| label(v))
}

/// Set `path` (dotted) inside `cur` to `v`, making tables on the way.
fn set_nested(cur: &mut Value, whole: &str, parts: &[&str], v: Value) -> Result<(), String> {
    let mut cur = cur;
    for (i, p) in parts.iter().enumerate() {
        let Value::Table(t) = cur else {
            return Err(format!("sweep key `{whole}`: `{p}` is not inside a table"));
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

fn set_path(root: &mut Value, path: &str, v: Value) -> Result<(), String> {
    let Value::Table(t) = root else {
        return Err("the config is not a table".into());
    };
    let strategies = t
        .get("strategies")
        .and_then(|s| s.as_array())
        .cloned()
        .unwrap_or_default();
    if path == "strategy" {
        // The cell's one strategy, beside the baseline the config names (so each cell still
        // has its paired comparison).
        let baseline = t
            .get("baseline")
            .and_then(|b| b.as_str())
            .and_then(|b| strategies.iter().find(|s| display_name(s) == b));
        let list = match baseline {
            Some(b) if display_name(b) != display_name(&v) => vec![b.clone(), v],
            _ => vec![v],
        };
        t.insert("strategies".into(), Value::Array(list));
        return Ok(());
    }
    if let Some(rest) = path.strip_prefix("strategies.") {
        // `strategies.NAME.param`: one strategy's parameter, the others kept. NAME is a
        // strategy's `name`, or the kind of exactly one strategy.
        let parts: Vec<&str> = rest.split('.').collect();
        let (who, inner) = match parts.as_slice() {
            [who, inner @ ..] if !inner.is_empty() => (*who, inner),
            _ => {
                return Err(format!(
                    "sweep key `{path}`: expected strategies.NAME.PARAMETER, NAME a strategy's name or kind"
                ))
            }
        };
        let named: Vec<usize> = (0..strategies.len())
            .filter(|&i| strategies[i].get("name").and_then(|n| n.as_str()) == Some(who))
            .collect();
        let of_kind: Vec<usize> = (0..strategies.len())
            .filter(|&i| strategies[i].get("kind").and_then(|n| n.as_str()) == Some(who))
            .collect();
        let i = match (named.as_slice(), of_kind.as_slice()) {
            ([i], _) | ([], [i]) => *i,
            ([], []) => {
                return Err(format!(
                    "sweep key `{path}`: no strategy is named `{who}` or of kind `{who}`"
                ))
            }
            _ => {
                return Err(format!(
                    "sweep key `{path}`: several strategies are `{who}`; give the one to sweep a `name`"
                ))
            }
        };
        let Some(Value::Array(list)) = t.get_mut("strategies") else {
            unreachable!("found above");
        };
        return set_nested(&mut list[i], path, inner, v);
    }
    let parts: Vec<&str> = path.split('.').collect();
    set_nested(root, path, &parts, v)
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

/// One row of the combined table: a strategy in a cell.
#[derive(Debug, Clone)]
pub struct Row {
    /// The cell's value of each key.
    pub values: Vec<String>,
    /// The strategy's summary in that cell.
    pub summary: StrategySummary,
    /// The cell's baseline.
    pub baseline: String,
    /// Its average incremental accuracy minus the baseline's, seed by seed (`None` for the
    /// baseline itself).
    pub vs_baseline: Option<crate::PairedDifference>,
}

/// The rows of one cell's results, a row per strategy.
pub fn rows(values: &[String], res: &crate::Results) -> Vec<Row> {
    let baseline = res
        .comparisons
        .first()
        .map(|c| c.baseline.clone())
        .or_else(|| res.config.baseline.clone())
        .or_else(|| {
            res.summaries
                .iter()
                .find(|s| !s.diagnostic)
                .map(|s| s.strategy.clone())
        })
        .unwrap_or_default();
    res.summaries
        .iter()
        .map(|s| Row {
            values: values.to_vec(),
            summary: s.clone(),
            baseline: baseline.clone(),
            vs_baseline: res
                .comparisons
                .iter()
                .find(|c| c.strategy == s.strategy)
                .map(|c| c.aia.clone()),
        })
        .collect()
}

/// The combined table, markdown and CSV, of every cell's strategy summaries.
pub fn table(keys: &[String], rows: &[Row]) -> (String, String) {
    // A `strategy` axis names the swept strategy of each row, but not the baseline kept beside
    // it: the strategy column stays.
    let mut md = format!(
        "| {} | strategy | runs | average incremental accuracy | − baseline (95% CI, paired) | runs that learned all classes | all classes learned at | final accuracy |\n",
        keys.join(" | ")
    );
    md.push_str(&format!("|{}\n", "---|".repeat(keys.len() + 7)));
    let mut csv = format!("{},strategy,diagnostic,baseline,runs,aia_mean,aia_std,aia_minus_baseline,aia_minus_baseline_lo,aia_minus_baseline_hi,all_classes_reached,all_classes_mean,all_classes_std,final_accuracy_mean,final_accuracy_std\n", keys.join(","));
    for row in rows {
        let s = &row.summary;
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
        let diff = match (&row.vs_baseline, s.strategy == row.baseline) {
            (_, true) => "(baseline)".to_string(),
            (Some(d), _) => match d.ci95 {
                Some([lo, hi]) => format!(
                    "{} [{}, {}] vs {}",
                    signed(d.mean),
                    signed(lo),
                    signed(hi),
                    row.baseline
                ),
                None => format!("{} (1 seed) vs {}", signed(d.mean), row.baseline),
            },
            (None, false) => "-".to_string(),
        };
        md.push_str(&format!(
            "| {} | {} | {} | {} ± {} | {diff} | {}/{} | {} | {} ± {} |\n",
            row.values.join(" | "),
            crate::strategy_label(&s.strategy, s.diagnostic),
            s.runs,
            fixed(s.aia_mean, 4),
            fixed(s.aia_std, 4),
            s.all_classes_reached,
            s.runs,
            all,
            fixed(fm, 4),
            fixed(fs, 4)
        ));
        let quoted: Vec<String> = row
            .values
            .iter()
            .map(|v| format!("\"{}\"", v.replace('"', "'")))
            .collect();
        let opt = |v: Option<f64>| v.map_or(String::new(), |m| format!("{m:.6}"));
        let d = row.vs_baseline.as_ref();
        csv.push_str(&format!(
            "{},\"{}\",{},\"{}\",{},{:.6},{:.6},{},{},{},{},{},{},{:.6},{:.6}\n",
            quoted.join(","),
            s.strategy.replace('"', "'"),
            s.diagnostic,
            row.baseline.replace('"', "'"),
            s.runs,
            s.aia_mean,
            s.aia_std,
            opt(d.map(|d| d.mean)),
            opt(d.and_then(|d| d.ci95).map(|c| c[0])),
            opt(d.and_then(|d| d.ci95).map(|c| c[1])),
            s.all_classes_reached,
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

/// `+0.0123` / `-0.0040`: a difference with its sign, 4 decimals.
fn signed(v: f64) -> String {
    let t = fixed(v, 4);
    match t.starts_with('-') {
        true => t,
        false => format!("+{t}"),
    }
}

/// Write `sweep.md` and `sweep.csv` into `out`; returns the markdown.
pub fn write_table(out: &Path, keys: &[String], rows: &[Row]) -> Result<String, EvalError> {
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

    fn row(values: &[&str], s: StrategySummary, vs: Option<f64>) -> Row {
        Row {
            values: values.iter().map(|v| v.to_string()).collect(),
            summary: s,
            baseline: "margin".into(),
            vs_baseline: vs.map(|m| crate::PairedDifference {
                pairs: 3,
                mean: m,
                sd: 0.01,
                ci95: Some([m - 0.02, m + 0.02]),
            }),
        }
    }

    #[test]
    fn diagnostics_are_marked_in_both_tables() {
        let rows = vec![
            row(&["1"], summary("margin", false), None),
            row(&["1"], summary("oracle", true), Some(0.05)),
        ];
        let (md, csv) = table(&["seed".into()], &rows);
        assert!(
            md.contains("| oracle (diagnostic) |") && md.contains("| margin |"),
            "{md}"
        );
        let lines: Vec<&str> = csv.lines().collect();
        assert!(lines[0].starts_with("seed,strategy,diagnostic,"), "{csv}");
        assert!(lines[1].starts_with("\"1\",\"margin\",false,"), "{csv}");
        assert!(lines[2].starts_with("\"1\",\"oracle\",true,"), "{csv}");
    }

    #[test]
    fn each_row_says_its_paired_difference_and_how_many_runs_learned_all() {
        let mut reached = summary("nearest-mean(quantile=1.0)", false);
        reached.runs = 3;
        reached.all_classes_reached = 1;
        reached.all_classes_mean = Some(11.0);
        reached.all_classes_std = Some(0.0);
        let rows = vec![
            row(&["1.0"], summary("margin", false), None),
            row(&["1.0"], reached, Some(-0.0123)),
        ];
        let (md, csv) = table(&["strategies.nearest-mean.quantile".into()], &rows);
        assert!(md.contains("| 1.0 | margin | 2 |"), "{md}");
        assert!(md.contains("| (baseline) |"), "{md}");
        assert!(
            md.contains("| -0.0123 [-0.0323, +0.0077] vs margin | 1/3 | 11.0 ± 0.0 |"),
            "{md}"
        );
        assert!(
            csv.lines()
                .nth(2)
                .unwrap()
                .contains(",-0.012300,-0.032300,0.007700,1,"),
            "{csv}"
        );
    }

    #[test]
    fn a_strategys_parameter_sweeps_with_the_other_strategies_and_the_baseline_kept() {
        let dir = tempfile::tempdir().unwrap();
        let base = "baseline = \"margin\"\nname = \"s\"\n[dataset]\nkind = \"mnist\"\nroot = \"r\"\n[backbone]\nkind = \"none\"\n[learner]\nclusterer = { kind = \"agg-var\", threshold = 1.0 }\nrehearsal = { kind = \"gaussian\" }\nclassifier = { kind = \"linear\" }\n[protocol]\nincrements = 2\nseeds = [0]\n[[strategies]]\nkind = \"margin\"\n[[strategies]]\nkind = \"curiosity\"\nprobability = \"distance\"\n";
        let registry = curio_registry::Registry::with_builtins();
        let load = |sweep: &str| {
            let p = dir.path().join("s.toml");
            std::fs::write(&p, format!("{base}[sweep]\n{sweep}\n")).unwrap();
            Sweep::load(&p, None)
        };
        let s =
            load("\"strategies.curiosity.probability\" = [\"distance\", \"posterior\"]").unwrap();
        assert_eq!(s.cells.len(), 2);
        for (cell, p) in s.cells.iter().zip(["distance", "posterior"]) {
            let names: Vec<String> = cell.config.strategies.iter().map(|s| s.display()).collect();
            assert_eq!(
                names,
                ["margin".to_string(), format!("curiosity(probability={p})")]
            );
            cell.config.check_components(&registry).unwrap();
        }
        // A strategy axis keeps the baseline beside each value.
        let s = load("strategy = [{ kind = \"softmax\" }, { kind = \"margin\" }]").unwrap();
        let names: Vec<Vec<String>> = s
            .cells
            .iter()
            .map(|c| c.config.strategies.iter().map(|s| s.display()).collect())
            .collect();
        assert_eq!(names, [vec!["margin", "softmax"], vec!["margin"]]);
        for c in &s.cells {
            c.config.check_components(&registry).unwrap();
        }
        // A name that matches nothing is refused, naming the key.
        let e = load("\"strategies.entropy.x\" = [1]")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("strategies.entropy.x") && e.contains("no strategy"),
            "{e}"
        );
    }
}
