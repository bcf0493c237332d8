//! The workspace's dependency arrows are the ones docs/architecture.md allows: every crate's
//! normal dependencies within the workspace, as `cargo metadata` reports them, are in its row of
//! the table "Which crate may use which", and every workspace crate has a row.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// The table: crate → the crates it may use, in table order.
fn allowed(doc: &str) -> Vec<(String, BTreeSet<String>)> {
    let section = doc
        .split("## Which crate may use which")
        .nth(1)
        .expect("docs/architecture.md has the table");
    let names = |cell: &str| -> Vec<String> {
        cell.split('`')
            .skip(1)
            .step_by(2)
            .map(String::from)
            .collect()
    };
    let mut rows: Vec<(String, BTreeSet<String>)> = Vec::new();
    for line in section.lines().skip_while(|l| !l.starts_with("| `")) {
        if !line.starts_with('|') {
            break;
        }
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        let (name, uses) = (names(cells[1]), cells[2]);
        let name = name.first().expect("a crate name").clone();
        let above: BTreeSet<String> = rows.iter().map(|(n, _)| n.clone()).collect();
        let set: BTreeSet<String> = if uses == "—" {
            BTreeSet::new()
        } else if let Some(but) = uses.strip_prefix("every crate above") {
            let except: BTreeSet<String> = names(but).into_iter().collect();
            above.difference(&except).cloned().collect()
        } else {
            names(uses).into_iter().collect()
        };
        for u in &set {
            assert!(
                above.contains(u),
                "{name} may use {u}, which is not in a row above it: the table must be layered"
            );
        }
        rows.push((name, set));
    }
    rows
}

#[test]
fn the_dependency_arrows_are_the_ones_the_architecture_doc_allows() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let doc = std::fs::read_to_string(repo.join("docs/architecture.md")).unwrap();
    let table: BTreeMap<String, BTreeSet<String>> = allowed(&doc).into_iter().collect();
    let out = std::process::Command::new(env!("CARGO"))
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(repo)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let packages = meta["packages"].as_array().unwrap();
    let ours: BTreeSet<String> = packages
        .iter()
        .map(|p| p["name"].as_str().unwrap().to_string())
        .collect();
    let mut wrong = Vec::new();
    for p in packages {
        let name = p["name"].as_str().unwrap();
        let Some(may) = table.get(name) else {
            wrong.push(format!("{name} has no row in the table"));
            continue;
        };
        for d in p["dependencies"].as_array().unwrap() {
            let dep = d["name"].as_str().unwrap();
            // Normal dependencies only: tests and build scripts may use more.
            if d["kind"].is_null() && ours.contains(dep) && !may.contains(dep) {
                wrong.push(format!("{name} uses {dep}, which the table does not allow"));
            }
        }
    }
    for name in table.keys() {
        if !ours.contains(name) {
            wrong.push(format!(
                "the table names {name}, which is not a workspace crate"
            ));
        }
    }
    assert!(wrong.is_empty(), "{}", wrong.join("\n"));
}

#[test]
fn a_table_row_that_uses_a_crate_below_it_is_refused() {
    let doc = "## Which crate may use which\n\n| crate | may use |\n|---|---|\n| `a` | `b` |\n| `b` | — |\n";
    let e = std::panic::catch_unwind(|| allowed(doc)).unwrap_err();
    assert!(e.downcast_ref::<String>().unwrap().contains("a may use b"));
    let doc = "## Which crate may use which\n\n| crate | may use |\n|---|---|\n| `b` | — |\n| `c` | — |\n| `a` | every crate above but `c` |\n";
    let rows = allowed(doc);
    assert_eq!(rows[2].1, BTreeSet::from(["b".to_string()]));
}
