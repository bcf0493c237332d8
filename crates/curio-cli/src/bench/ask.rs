//! `bench ask`: how long a person waits after an answer, through the code `curio ask --web`
//! runs (learn the answer, save the state atomically, choose the next question), with the
//! shipped defaults (configs/default.toml's learner, calibration and first strategy) on the
//! synthetic CORe50-size data, at increments 100, 200 and 400.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use curio_registry::{LearnerState, Registry};

use crate::session::Session;

/// Answers timed per increment (their median is printed).
const ANSWERS: usize = 5;

/// The median of `v` (the upper one of an even count).
fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

/// One answer's wait, by part.
#[derive(Clone, Copy, Default)]
struct Wait {
    learn: Duration,
    save: Duration,
    choose: Duration,
}

pub fn run(registry: &Registry) -> Result<()> {
    let (prep, _) = super::core50_size()?;
    let mut cfg = curio_eval::EvalConfig::parse(
        include_str!("../../../../configs/default.toml"),
        "configs/default.toml".as_ref(),
    )?;
    // The shipped learner and strategy, calibrated on these features as a new session would.
    cfg.strategies.truncate(1);
    cfg.baseline = None;
    curio_eval::calibrate(&mut cfg, &prep)?;
    cfg.calibrate = None;
    println!(
        "cpu: {}; kernels: {}",
        super::extract::cpu_name(),
        curio_core::kernels::describe()
    );
    println!(
        "synthetic CORe50-size features, configs/default.toml's learner (D = {}) and `{}`; median of {ANSWERS} answers each",
        cfg.learner.clusterer.params["threshold"],
        cfg.strategies[0].display()
    );
    let clusterer = registry.clusterer(&cfg.learner.clusterer)?;
    let names: Vec<String> = (0..prep.n_classes).map(|c| format!("class{c}")).collect();
    let dir = std::env::temp_dir().join(format!("curio-bench-ask-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let mut memory = curio_core::ClusterMemory {
        dim: prep.instances[0].ncols(),
        classes: Vec::new(),
    };
    let mut rng = curio_core::seeded_rng(0, 2);
    let mut learned = 0;
    // The answers at 100-104, 200-204 and 395-399 (the 400th instance is the pool's last).
    for at in [100usize, 200, 395] {
        // The state t - 1 answers leave: the first t - 2 instances clustered into the memory,
        // tagged with their increments as the learner tags them, then the (t - 1)-th learned
        // (the head is rebuilt from scratch at every answer, so its past does not matter).
        while learned < at - 2 {
            let c = memory.index_or_insert(prep.labels[learned]);
            let x = prep.instances[learned].view();
            let class = &mut memory.classes[c];
            curio_learner::cluster_tagged(
                clusterer.as_ref(),
                class,
                x,
                learned as u64 + 1,
                &mut rng,
            )?;
            learned += 1;
        }
        let path = dir.join(format!("state-{at}.json"));
        let mut state = Session::open(&mut cfg.clone(), &prep, &path, 0, registry)?
            .state()
            .clone();
        // The (t - 1)-th answer learned by the learner itself, so that its head is fitted.
        let mut learner = registry.learner(&cfg.learner)?;
        learner.restore(memory.clone(), &Default::default(), at - 2)?;
        learner.learn(prep.instances[at - 2].view(), prep.labels[at - 2], &mut rng)?;
        let captured = LearnerState::capture(&learner, &state.learner, names.clone());
        state.memory = captured.memory;
        state.classifier = captured.classifier;
        state.increments = captured.increments;
        state.class_names = names.clone();
        state.extra.insert("round".into(), (at as u64 - 1).into());
        state
            .extra
            .insert("asked".into(), serde_json::to_value(&prep.names[..at - 1])?);
        state.save(&path)?;
        let mut session = Session::open(&mut cfg.clone(), &prep, &path, 0, registry)?;
        let mut waits = Vec::new();
        for _ in 0..ANSWERS {
            let q = session.question()?.context("a question")?;
            // While the person looks at the question, its answer's draws are made (not timed).
            session.draw_ahead_while(q.id, |_| ());
            let label = &names[prep.labels[q.instance]];
            let start = Instant::now();
            session.answer(q.id, Some(label))?;
            let answered = start.elapsed();
            let t = session.last_increment_times();
            let learn = t.clustering
                + t.fit
                + if t.drawn_ahead {
                    Duration::ZERO
                } else {
                    t.rehearsal
                };
            let start = Instant::now();
            session.question()?;
            waits.push(Wait {
                learn,
                save: answered.saturating_sub(learn),
                choose: start.elapsed(),
            });
        }
        let part = |f: fn(&Wait) -> Duration| median(waits.iter().map(f).collect());
        let total = median(waits.iter().map(|w| w.learn + w.save + w.choose).collect());
        println!(
            "increments {at}-{}: answer to next question {:.2} s (learn {:.2} s, save {:.2} s, choose {:.2} s){}",
            at + ANSWERS - 1,
            total.as_secs_f64(),
            part(|w| w.learn).as_secs_f64(),
            part(|w| w.save).as_secs_f64(),
            part(|w| w.choose).as_secs_f64(),
            if at == 395 { " (goal < 0.5 s)" } else { "" }
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
    println!(
        "peak memory of the process: {}",
        curio_eval::peak_memory_bytes().map_or("unknown".into(), |b| format!(
            "{:.0} MiB",
            b as f64 / 1048576.0
        ))
    );
    Ok(())
}
