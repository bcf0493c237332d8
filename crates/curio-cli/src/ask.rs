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
    // No root (features made elsewhere, with no image paths): no images to show.
    let root = curio_eval::image_root(cfg, prep).and_then(|r| std::fs::canonicalize(r).ok());
    let shown = images_folder(state_path);
    let mut out = std::io::stdout().lock();
    let mut done = 0usize;
    while rounds.is_none_or(|r| done < r) {
        let Some(q) = session.question()? else {
            writeln!(out, "every instance has been asked about")?;
            break;
        };
        // No instance name or image path: they may carry the class (e.g. the folder name).
        writeln!(
            out,
            "question {}: what is this instance? ({}{})",
            q.id,
            crate::session::count(prep.instances[q.instance].nrows(), "image", "images"),
            q.random_reason()
                .map_or(String::new(), |r| format!(", {r}"))
        )?;
        if let Some(root) = &root {
            for p in show(&session, q.id, q.images.len().min(3), root, &shown)? {
                writeln!(out, "  {}", p.display())?;
            }
        }
        if !session.class_names().is_empty() {
            writeln!(out, "  known classes: {}", session.class_names().join(", "))?;
        }
        if let Some(g) = q.guess_text() {
            writeln!(out, "  my guess: {g}")?;
        }
        write!(out, "> ")?;
        out.flush()?;
        // While the person reads and types, the answer's pseudo-exemplars are drawn.
        let mut line = String::new();
        let read = session.draw_ahead_while(q.id, |_| answers.read_line(&mut line));
        if read? == 0 {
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
        if answer == "undo" {
            match session.undo()? {
                true => writeln!(
                    out,
                    "  took back the last answer; state saved to {}",
                    state_path.display()
                )?,
                false => writeln!(out, "  nothing to take back in this session")?,
            }
            continue;
        }
        let skipped = answer.is_empty() || answer == "skip";
        let new = session.answer(q.id, (!skipped).then_some(answer))?;
        if new {
            writeln!(out, "  new class `{answer}`")?;
        }
        done += 1;
        let p = session.progress()?;
        writeln!(
            out,
            "  {}; {}; state saved to {} (`undo` takes it back)",
            if skipped { "skipped" } else { "learned" },
            p.summary(),
            state_path.display()
        )?;
    }
    Ok(())
}

/// Where the open question's images are put for the person to look at: beside the state file.
fn images_folder(state: &Path) -> std::path::PathBuf {
    let mut name = state.file_name().unwrap_or_default().to_os_string();
    name.push(".images");
    state.with_file_name(name)
}

/// `question-ID-K.png` or `.jpg`, as [`show`] names its copies.
fn is_question_copy(name: &str) -> bool {
    let Some(rest) = name.strip_prefix("question-") else {
        return false;
    };
    let Some((stem, ext)) = rest.rsplit_once('.') else {
        return false;
    };
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    matches!(ext, "png" | "jpg")
        && stem
            .split_once('-')
            .is_some_and(|(i, k)| digits(i) && digits(k))
}

/// Copies of the open question's first `n` images under names that say nothing
/// (`question-ID-K.png`), replacing the last question's; their paths.
fn show(
    session: &Session<'_>,
    id: u64,
    n: usize,
    root: &Path,
    folder: &Path,
) -> Result<Vec<std::path::PathBuf>> {
    std::fs::create_dir_all(folder)?;
    // Only the copies this makes (`question-ID-K.ext`) are replaced; anything else put in the
    // folder stays.
    for e in std::fs::read_dir(folder)?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if is_question_copy(&name) && e.file_type().is_ok_and(|t| t.is_file()) {
            std::fs::remove_file(e.path())?;
        }
    }
    let mut out = Vec::new();
    for k in 0..n {
        if let Some((bytes, ext)) = session.open_image(id, k, root) {
            let p = folder.join(format!("question-{id}-{}.{ext}", k + 1));
            std::fs::write(&p, bytes)?;
            out.push(p);
        }
    }
    Ok(out)
}
