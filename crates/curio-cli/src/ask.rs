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
    let mut state = if state_path.exists() {
        LearnerState::load(state_path)?
    } else {
        curio_eval::calibrate(cfg, prep)?;
        let learner = registry.learner(&cfg.learner)?;
        let mut s = LearnerState::capture(&learner, &cfg.learner, Vec::new());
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
        writeln!(
            out,
            "question {}: what is instance `{}`? ({} images{})",
            round + 1,
            prep.names[i],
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
        write!(out, "> ")?;
        out.flush()?;
        let mut line = String::new();
        if answers.read_line(&mut line)? == 0 {
            writeln!(out)?;
            break;
        }
        let answer = line.trim();
        if !(answer.is_empty() || answer == "skip") {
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
            "  learned; {} classes, {} clusters; state saved to {}",
            learner.labels().len(),
            learner.memory().n_clusters(),
            state_path.display()
        )?;
    }
    Ok(())
}
