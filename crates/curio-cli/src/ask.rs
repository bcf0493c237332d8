//! `curio ask`: the interactive robot scenario of the paper.

use std::io::{BufRead, Write};
use std::path::Path;

use anyhow::{bail, Context, Result};
use curio_core::seeded_rng;
use curio_registry::{LearnerState, Registry};

/// Streams of the state's seed: one per round and purpose, so a continued session draws exactly
/// what an uninterrupted one would.
pub const POOL_STREAM: u64 = 100_000;
/// See [`POOL_STREAM`].
pub const ASK_STREAM: u64 = 200_000;
/// See [`POOL_STREAM`].
pub const LEARN_STREAM: u64 = 300_000;

fn extra_u64(s: &LearnerState, key: &str) -> Option<u64> {
    s.extra.get(key).and_then(|v| v.as_u64())
}

/// What the features are: backbone, weights, data set and split, and the instances.
fn features_id(prep: &curio_eval::Prepared) -> String {
    let what = match &prep.features {
        Some((_, m)) => format!(
            "{} features (weights {}) of {} ({})",
            m.backbone,
            &m.weight_sha256[..12.min(m.weight_sha256.len())],
            m.dataset,
            m.split
        ),
        None => "features".to_string(),
    };
    format!("{what}, {} instances", prep.instances.len())
}

/// Ask up to `rounds` questions, learning every answer and saving `state_path` after each.
pub fn run(
    cfg: &mut curio_eval::EvalConfig,
    prep: &curio_eval::Prepared,
    state_path: &Path,
    mut answers: Box<dyn BufRead>,
    rounds: Option<usize>,
    seed: u64,
) -> Result<()> {
    let registry = Registry::with_builtins();
    let config_learner = serde_json::to_value(&cfg.learner)?;
    let features = features_id(prep);
    let mut state = if state_path.exists() {
        let s = LearnerState::load(state_path)?;
        // Never mix: the state must come from this learner config and these features.
        if let Some(theirs) = s.extra.get("config_learner") {
            if theirs != &config_learner {
                bail!(
                    "{}: this state was made with the learner config {theirs}, but the config gives {config_learner}; use another --state or the config it was made with",
                    state_path.display()
                );
            }
        }
        if let Some(theirs) = s.extra.get("features").and_then(|v| v.as_str()) {
            if theirs != features {
                bail!(
                    "{}: this state was made from {theirs}, but these are {features}; use another --state or the features it was made from",
                    state_path.display()
                );
            }
        }
        s
    } else {
        curio_eval::calibrate(cfg, prep)?;
        let learner = registry.learner(&cfg.learner)?;
        let mut s = LearnerState::capture(&learner, &cfg.learner, Vec::new());
        s.extra
            .insert("config_learner".into(), config_learner.clone());
        s.extra.insert("features".into(), features.clone().into());
        s.extra.insert("seed".into(), seed.into());
        s.extra.insert("round".into(), 0u64.into());
        s.extra
            .insert("asked".into(), serde_json::Value::Array(Vec::new()));
        s
    };
    let mut learner = state.restore(&registry, state_path)?;
    let seed = extra_u64(&state, "seed").context("state file lacks extra.seed")?;
    let mut round = extra_u64(&state, "round").unwrap_or(0);
    let mut asked: Vec<String> = state
        .extra
        .get("asked")
        .and_then(|a| serde_json::from_value(a.clone()).ok())
        .unwrap_or_default();
    let Some(strategy_cfg) = cfg.strategies.first() else {
        bail!("the config has no [[strategies]]")
    };
    let strategy = registry.query(&strategy_cfg.component)?;
    let mut out = std::io::stdout().lock();
    let mut done = 0usize;
    while rounds.is_none_or(|r| done < r) {
        let pool: Vec<usize> = (0..prep.instances.len())
            .filter(|&i| !asked.contains(&prep.names[i]))
            .collect();
        if pool.is_empty() {
            writeln!(out, "every instance has been asked about")?;
            break;
        }
        let cands = curio_eval::draw_candidates(
            prep,
            &pool,
            cfg.protocol.candidates,
            &mut seeded_rng(seed, POOL_STREAM + round),
        );
        let ids: Vec<usize> = cands.iter().map(|c| c.id).collect();
        let sel = strategy.select(
            &learner,
            &cands,
            1,
            &mut seeded_rng(seed, ASK_STREAM + round),
        )?;
        let i = ids[sel.chosen[0]];
        // An opaque id: instance names may carry the class (e.g. the folder name).
        writeln!(
            out,
            "question {}: what is instance #{i}? ({} images{})",
            round + 1,
            prep.instances[i].nrows(),
            if sel.fallback {
                ", chosen at random: nothing learned yet"
            } else {
                ""
            }
        )?;
        for src in prep
            .sources
            .get(i)
            .map(|s| &s[..s.len().min(3)])
            .unwrap_or(&[])
        {
            writeln!(out, "  {src}")?;
        }
        if !state.class_names.is_empty() {
            writeln!(out, "  known classes: {}", state.class_names.join(", "))?;
        }
        let labels = learner.labels();
        if !labels.is_empty() {
            let p = learner.predict_proba(prep.instances[i].view())?;
            let mean = p
                .mean_axis(ndarray::Axis(0))
                .expect("an instance has images");
            let best = (0..mean.len()).fold(0, |b, j| if mean[j] > mean[b] { j } else { b });
            let name = state
                .class_names
                .get(labels[best])
                .map_or("?", |n| n.as_str());
            writeln!(out, "  my guess: `{name}` ({:.0}%)", 100.0 * mean[best])?;
        }
        write!(out, "> ")?;
        out.flush()?;
        let mut line = String::new();
        if answers.read_line(&mut line)? == 0 {
            writeln!(out)?;
            writeln!(
                out,
                "no more answers; {} rounds so far, state in {}",
                round,
                state_path.display()
            )?;
            break;
        }
        let answer = line.trim();
        let skipped = answer.is_empty() || answer == "skip";
        if !skipped {
            let label = match state.class_names.iter().position(|c| c == answer) {
                Some(l) => l,
                None => {
                    state.class_names.push(answer.to_string());
                    writeln!(out, "  new class `{answer}`")?;
                    state.class_names.len() - 1
                }
            };
            learner.learn(
                prep.instances[i].view(),
                label,
                &mut seeded_rng(seed, LEARN_STREAM + round),
            )?;
            asked.push(prep.names[i].clone());
        }
        round += 1;
        done += 1;
        let names = std::mem::take(&mut state.class_names);
        let extra = std::mem::take(&mut state.extra);
        state = LearnerState::capture(&learner, &state.learner, names);
        state.extra = extra;
        state.extra.insert("round".into(), round.into());
        state
            .extra
            .insert("asked".into(), serde_json::to_value(&asked)?);
        state.save(state_path)?;
        writeln!(
            out,
            "  {}; {} classes, {} clusters; state saved to {}",
            if skipped { "skipped" } else { "learned" },
            learner.labels().len(),
            learner.memory().n_clusters(),
            state_path.display()
        )?;
    }
    Ok(())
}
