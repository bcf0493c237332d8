//! `curio ask` in a terminal: the interactive robot scenario of the paper.

use std::io::{BufRead, Write};
use std::path::Path;

use anyhow::Result;

use crate::session::Session;

/// Ask up to `rounds` questions, learning every answer and saving `state_path` after each.
pub fn run(
    cfg: &mut curio_eval::EvalConfig,
    prep: &curio_eval::Prepared,
    state_path: &Path,
    mut answers: Box<dyn BufRead>,
    rounds: Option<usize>,
    seed: u64,
    registry: &curio_registry::Registry,
) -> Result<()> {
    let mut session = Session::open(cfg, prep, state_path, seed, registry)?;
    let mut out = std::io::stdout().lock();
    let mut done = 0usize;
    while rounds.is_none_or(|r| done < r) {
        let Some(q) = session.question()? else {
            writeln!(out, "every instance has been asked about")?;
            break;
        };
        // An opaque id: instance names may carry the class (e.g. the folder name).
        writeln!(
            out,
            "question {}: what is instance #{}? ({} images{})",
            q.id,
            q.instance,
            prep.instances[q.instance].nrows(),
            if q.fallback {
                ", chosen at random: nothing learned yet"
            } else {
                ""
            }
        )?;
        for src in &q.images[..q.images.len().min(3)] {
            writeln!(out, "  {src}")?;
        }
        if !session.class_names().is_empty() {
            writeln!(out, "  known classes: {}", session.class_names().join(", "))?;
        }
        if let Some((name, p)) = &q.guess {
            writeln!(out, "  my guess: `{name}` ({:.0}%)", 100.0 * p)?;
        }
        write!(out, "> ")?;
        out.flush()?;
        let mut line = String::new();
        if answers.read_line(&mut line)? == 0 {
            writeln!(out)?;
            writeln!(
                out,
                "no more answers; {} rounds so far, state in {}",
                session.round(),
                state_path.display()
            )?;
            break;
        }
        let answer = line.trim();
        let skipped = answer.is_empty() || answer == "skip";
        let new = session.answer(q.id, (!skipped).then_some(answer))?;
        if new {
            writeln!(out, "  new class `{answer}`")?;
        }
        done += 1;
        let p = session.progress()?;
        writeln!(
            out,
            "  {}; {} classes, {} clusters; state saved to {}",
            if skipped { "skipped" } else { "learned" },
            p.classes,
            p.clusters,
            state_path.display()
        )?;
    }
    Ok(())
}
