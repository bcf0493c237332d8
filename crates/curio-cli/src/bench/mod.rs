//! `curio bench` (and `cargo xtask bench`) learner|extract|protocol`: figures printed, targets stated beside them.
//! `protocol` ends with `curio label-studio`'s figures at increment 400 ([`label_studio`]).

mod ask;
mod extract;
mod label_studio;

use std::path::Path;
use std::time::Instant;

use anyhow::{bail, Result};
use curio_core::{seeded_rng, Checked, ClassClusters, Cluster, Clusterer};
use curio_registry::{Component, LearnerConfig};
use ndarray::Array2;
use rand::Rng;

fn normal(rng: &mut impl Rng) -> f32 {
    // Box-Muller, enough for synthetic benchmark data.
    let (u, v): (f32, f32) = (rng.gen_range(1e-7..1.0), rng.gen());
    (-2.0 * u.ln()).sqrt() * (std::f32::consts::TAU * v).cos()
}

/// `n` points around `centres` random centres in `dim`-d, shuffled.
fn blobs(n: usize, centres: usize, dim: usize, spread: f32, noise: f32, seed: u64) -> Array2<f32> {
    let mut rng = seeded_rng(seed, 9);
    let c = Array2::from_shape_fn((centres, dim), |_| spread * normal(&mut rng));
    let mut x = Array2::zeros((n, dim));
    for i in 0..n {
        let k = rng.gen_range(0..centres);
        for d in 0..dim {
            x[[i, d]] = c[[k, d]] + noise * normal(&mut rng);
        }
    }
    x
}

fn learner_bench() -> Result<()> {
    let x = blobs(10_000, 1_000, 512, 1.0, 0.05, 1);
    // Within-blob distances are about 0.05 * sqrt(2 * 512) = 1.6; between-blob about 32.
    let agg = curio_cluster::AggVarParams { threshold: 4.0 }.check()?;
    let mut class = ClassClusters::new(0);
    let t = Instant::now();
    agg.update(&mut class, x.view(), &mut seeded_rng(0, 0))?;
    let s = t.elapsed().as_secs_f64();
    println!(
        "agg-var: 10,000 x 512 vectors of one class -> {} clusters in {:.3} s (target < 1 s)",
        class.clusters.len(),
        s
    );

    let registry = curio_registry::Registry::with_builtins();
    let mut learner = registry.learner(&LearnerConfig {
        clusterer: Component::kind("agg-var").with("threshold", 4.0),
        rehearsal: Component::kind("gaussian"),
        classifier: Component::kind("linear"),
        max_clusters: None,
        rehearsal_budget: None,
    })?;
    // Memory of 10 classes x 2,000 represented vectors, then one increment with a small new instance.
    let mut rng = seeded_rng(0, 1);
    let mut memory = curio_core::ClusterMemory {
        dim: 512,
        classes: Vec::new(),
    };
    for c in 0..10 {
        let mut cc = ClassClusters::new(c);
        for _ in 0..200 {
            let mean: Vec<f64> = (0..512)
                .map(|_| normal(&mut rng) as f64 + c as f64)
                .collect();
            cc.clusters
                .push(Cluster::from_stats(10, mean, &vec![0.01; 512]));
        }
        memory.classes.push(cc);
    }
    learner.restore(memory, &Default::default(), 0)?;
    let new = blobs(1, 1, 512, 1.0, 0.05, 3);
    let t = Instant::now();
    learner.learn(new.view(), 3, &mut rng)?;
    let s = t.elapsed().as_secs_f64();
    println!("learner increment: 20,000 x 512 pseudo-exemplars of 10 classes, linear head 25 epochs, batch 64: {s:.3} s (target < 2 s)");
    head_bench()
}

/// The head alone: the fused step against the step as first written (candle ops), same data.
fn head_bench() -> Result<()> {
    let (n, dim, classes) = (20_000, 512, 10);
    let x = blobs(n, classes, dim, 1.0, 0.5, 4);
    let mut rng = seeded_rng(0, 5);
    let y: Vec<usize> = (0..n).map(|_| rng.gen_range(0..classes)).collect();
    let data = curio_core::TrainingSet {
        x,
        y,
        n_classes: classes,
    };
    let params = curio_classifier::LinearHeadParams::default();
    let steps = params.epochs * n.div_ceil(params.batch_size);
    let memory = curio_core::ClusterMemory {
        dim,
        classes: Vec::new(),
    };
    let mut head = params.check()?;
    let t = Instant::now();
    curio_core::Classifier::fit(&mut head, &data, &memory, &mut seeded_rng(0, 6))?;
    let fused = t.elapsed().as_secs_f64();
    let t = Instant::now();
    params
        .check()?
        .train_reference(&data, &mut seeded_rng(0, 6))?;
    let reference = t.elapsed().as_secs_f64();
    println!(
        "linear head, {n} x {dim}, {classes} classes, {steps} steps: fused {:.3} s ({:.1} us/step), \
         candle ops {:.3} s ({:.1} us/step), {:.1}x",
        fused,
        fused * 1e6 / steps as f64,
        reference,
        reference * 1e6 / steps as f64,
        reference / fused
    );
    Ok(())
}

/// The first strategy of configs/default.toml: the `hybrid` section of every shipped config.
fn shipped_hybrid() -> Result<Component> {
    let cfg: toml::Table = toml::from_str(include_str!("../../../../configs/default.toml"))?;
    let mut first = cfg["strategies"][0].clone();
    first.as_table_mut().and_then(|t| t.remove("name"));
    Ok(first.try_into()?)
}

/// One timed increment: its seconds in all, and where they went.
struct Timed {
    seconds: f64,
    parts: String,
}

/// One increment as a person's answer costs it, timed: 5 candidates drawn from `pool` and
/// scored, the chosen one learned, the test set predicted. With `ahead`, the pseudo-exemplars
/// are drawn once the question is chosen ([`curio_learner::Learner::draw_ahead`], as `curio
/// ask` does while the person answers), and that time is left out.
fn timed_increment(
    l: &mut curio_learner::Learner,
    prep: &curio_eval::Prepared,
    strat: &dyn curio_core::QueryStrategy,
    pool: &[usize],
    rng: &mut curio_core::CurioRng,
    ahead: bool,
) -> Result<Timed> {
    let mut start = Instant::now();
    let ids = curio_eval::CandidateIds::new(prep.instances.len(), 0);
    // The choice's generator split from the benchmark's, as the protocol keeps its own.
    let mut ask_rng = curio_core::seeded_rng(rand::RngCore::next_u64(rng), 3);
    let round = curio_eval::choose(prep, pool, 5, 1, &ids, strat, l, rng, &mut ask_rng)?;
    let chosen = start.elapsed();
    let i = round.chosen[0];
    if ahead {
        let answered = Instant::now();
        l.draw_ahead(prep.instances[i].nrows(), rng);
        start += answered.elapsed();
    }
    l.learn(prep.instances[i].view(), prep.labels[i], rng)?;
    let learned = start.elapsed();
    let _acc = l.accuracy(prep.test_x.view(), &prep.test_y)?;
    let seconds = start.elapsed().as_secs_f64();
    let t = l.last_increment_times();
    let parts = format!(
        "choosing {:.2} s, rehearsal draws {:.2} s{}, clustering {:.2} s, head {:.2} s, test accuracy {:.2} s",
        chosen.as_secs_f64(),
        t.rehearsal.as_secs_f64(),
        if t.drawn_ahead { " (ahead)" } else { "" },
        t.clustering.as_secs_f64(),
        t.fit.as_secs_f64(),
        seconds - learned.as_secs_f64(),
    );
    Ok(Timed { seconds, parts })
}

/// The synthetic CORe50-size data of `bench protocol` and `bench ask`: 400 training instances
/// of 300 frames, 45,000 test vectors, 512-d, 10 classes; and the test instances.
fn core50_size() -> Result<(curio_eval::Prepared, Vec<Array2<f32>>)> {
    // CORe50's size: 400 training instances of 300 frames, 45,000 test vectors, 512-d, 10 classes.
    let (dim, per, classes) = (512usize, 300usize, 10usize);
    let mut rng = seeded_rng(7, 0);
    let centres = Array2::from_shape_fn((classes, dim), |_| 2.0 * normal(&mut rng));
    let make = |label: usize, n: usize, rng: &mut curio_core::CurioRng| -> Array2<f32> {
        let offset: Vec<f32> = (0..dim).map(|_| normal(rng)).collect();
        Array2::from_shape_fn((n, dim), |(_, d)| {
            centres[[label, d]] + offset[d] + 0.5 * normal(rng)
        })
    };
    let instances: Vec<Array2<f32>> = (0..400).map(|i| make(i % classes, per, &mut rng)).collect();
    let labels: Vec<usize> = (0..400).map(|i| i % classes).collect();
    let tests: Vec<Array2<f32>> = (0..150).map(|i| make(i % classes, per, &mut rng)).collect();
    let views: Vec<_> = tests.iter().map(|t| t.view()).collect();
    let test_x = ndarray::concatenate(ndarray::Axis(0), &views)?;
    let test_y: Vec<usize> = (0..150)
        .flat_map(|i| std::iter::repeat_n(i % classes, per))
        .collect();
    let prep = curio_eval::Prepared {
        names: (0..400).map(|i| format!("i{i}")).collect(),
        sources: vec![Vec::new(); 400],
        instances,
        labels,
        test_x,
        test_y,
        n_classes: classes,
        features: None,
    };
    Ok((prep, tests))
}

fn protocol_bench(step: &str, registry: &curio_registry::Registry) -> Result<()> {
    let (prep, tests) = core50_size()?;
    let dim = prep.instances[0].ncols();
    let (d, ratio) = curio_cluster::calibrate_threshold(
        &prep.instances[..10]
            .iter()
            .map(|x| x.view())
            .collect::<Vec<_>>(),
        0.1,
    )?;
    println!("synthetic CORe50-size features; Agg-Var D = {d:.3} (memory ratio {ratio:.3}); head step {step}");
    let learner = LearnerConfig {
        clusterer: Component::kind("agg-var").with("threshold", d),
        rehearsal: Component::kind("gaussian"),
        classifier: Component::kind("linear").with("step", step),
        max_clusters: None,
        rehearsal_budget: None,
    };
    let strategies = [
        Component::kind("curiosity"),
        Component::kind("softmax"),
        Component::kind("random"),
    ];
    let protocol = curio_eval::ProtocolConfig {
        candidates: 5,
        ask: 1,
        increments: 50,
        report_first: None,
        seeds: vec![0, 1, 2, 3, 4],
    };
    let cfg = curio_eval::EvalConfig {
        name: "bench".into(),
        dataset: Some(curio_data::DatasetSpec::Folder {
            root: "synthetic".into(),
            split: Default::default(),
        }),
        backbone: Component::kind("none"),
        learner: learner.clone(),
        calibrate: None,
        protocol: protocol.clone(),
        strategies: strategies
            .iter()
            .map(|c| curio_eval::StrategyConfig {
                name: None,
                component: c.clone(),
            })
            .collect(),
        baseline: None,
        origin: Default::default(),
    };
    let out = std::env::temp_dir().join(format!("curio-bench-protocol-{}", std::process::id()));
    let t = Instant::now();
    curio_eval::evaluate(&cfg, &prep, &out, registry, &Default::default())?;
    println!(
        "full protocol, 3 strategies x 5 seeds x 50 increments: {:.1} s (target < 60 s)",
        t.elapsed().as_secs_f64()
    );
    let _ = std::fs::remove_dir_all(&out);
    // Cost growth: the memory after t-1 increments is built by clustering t-1 instances
    // directly (the head is rebuilt from scratch every increment, so its past is irrelevant);
    // then increment t is timed in full: scoring 5 candidates, learning one, test accuracy.
    let strat = registry.query(&Component::kind("curiosity"))?;
    let clusterer = registry.clusterer(&learner.clusterer)?;
    let mut memory = curio_core::ClusterMemory {
        dim,
        classes: Vec::new(),
    };
    let mut done = 0;
    let mut rng = seeded_rng(0, 2);
    let budgets = [
        None,
        Some(curio_learner::RehearsalBudget::PerClass(2000)),
        Some(curio_learner::RehearsalBudget::PerClass(500)),
        Some(curio_learner::RehearsalBudget::Total(2000)),
    ];
    // A learner of `cfg` holding the memory of the first `increments` instances.
    let restored = |cfg: &LearnerConfig, memory: &curio_core::ClusterMemory, increments: usize| {
        let mut l = registry.learner(cfg)?;
        l.restore(memory.clone(), &Default::default(), increments)?;
        anyhow::Ok(l)
    };
    for t in [10usize, 50, 200, 400] {
        while done < t - 1 {
            let i = done;
            let c = memory.index_or_insert(prep.labels[i]);
            // Tagged as the learner tags them: the hybrid's gate reads its past answers there.
            let class = &mut memory.classes[c];
            let x = prep.instances[i].view();
            curio_learner::cluster_tagged(clusterer.as_ref(), class, x, i as u64 + 1, &mut rng)?;
            done += 1;
        }
        for budget in budgets
            .iter()
            .take(if t == 400 { budgets.len() } else { 1 })
        {
            let cfg = LearnerConfig {
                rehearsal_budget: *budget,
                ..learner.clone()
            };
            let mut l = restored(&cfg, &memory, t - 1)?;
            let pool: Vec<usize> = (t - 1..400).collect();
            let timed = timed_increment(&mut l, &prep, strat.as_ref(), &pool, &mut rng, false)?;
            let rehearsed = match budget {
                None => memory.represented(),
                Some(b) => {
                    let sizes: Vec<usize> = memory
                        .classes
                        .iter()
                        .map(|c| c.represented() as usize)
                        .collect();
                    b.caps(&sizes).iter().sum::<usize>() as u64
                }
            };
            println!(
                "increment {t}{}: {:.2} s ({} clusters, {rehearsed} pseudo-exemplars + 300 new vectors trained on){}",
                budget.map_or(String::new(), |b| format!(", rehearsal_budget {b:?}")),
                timed.seconds,
                l.memory().n_clusters(),
                if t == 400 && budget.is_none() { " (target < 2.0 s)" } else { "" }
            );
            if t == 400 && budget.is_none() {
                println!("  {}", timed.parts);
                // What `curio ask` with the shipped configs chooses with: the hybrid.
                let hybrid = registry.query(&shipped_hybrid()?)?;
                let ids = curio_eval::CandidateIds::new(prep.instances.len(), 0);
                let (_, cands) = curio_eval::draw_candidates(&prep, &pool, 5, &ids, &mut rng);
                let start = Instant::now();
                hybrid.select(&l, &cands, 1, &mut rng)?;
                println!(
                    "increment {t}, choosing with the shipped configs' hybrid instead (its gate reads the last answers): {:.2} s",
                    start.elapsed().as_secs_f64()
                );
                // One training-row buffer at a time, as in a session.
                drop(l);
                let mut l = restored(&cfg, &memory, t - 1)?;
                let timed = timed_increment(&mut l, &prep, strat.as_ref(), &pool, &mut rng, true)?;
                println!(
                    "increment {t}, the draws made while the person answers (not counted): {:.2} s\n  {}",
                    timed.seconds, timed.parts
                );
            }
        }
    }
    label_studio::run(&learner, &memory, &tests, registry)?;
    // The head continued from the last increment's weights (`warm_start`): the memory of 399
    // instances learns the 400th untimed (a fresh head, 25 passes); then one more increment of
    // that size is timed as above.
    let warm = LearnerConfig {
        classifier: learner.classifier.clone().with("warm_start", true),
        ..learner.clone()
    };
    let head = curio_classifier::LinearHeadParams::default();
    for ahead in [false, true] {
        let mut l = restored(&warm, &memory, 399)?;
        l.learn(prep.instances[399].view(), prep.labels[399], &mut rng)?;
        let timed = timed_increment(&mut l, &prep, strat.as_ref(), &[399], &mut rng, ahead)?;
        println!(
            "increment 401, head warm start ({} passes instead of 25, from {} x the last weights){}: {:.2} s (target <= 0.5 s)\n  {}",
            head.warm_epochs,
            head.warm_keep,
            if ahead {
                ", the draws made while the person answers (not counted)"
            } else {
                ""
            },
            timed.seconds,
            timed.parts,
        );
    }
    println!(
        "peak memory of the process (protocol and increments): {}",
        curio_eval::peak_memory_bytes().map_or("unknown".into(), |b| format!(
            "{:.0} MiB",
            b as f64 / 1048576.0
        ))
    );
    Ok(())
}

/// Run one benchmark.
pub fn run(
    args: &crate::cli::BenchArgs,
    cache: &Path,
    registry: &curio_registry::Registry,
) -> Result<()> {
    match args.what.as_str() {
        "learner" => learner_bench(),
        "extract" if args.backbone.as_deref() == Some("onnx") => extract::run_onnx(cache, &args.root),
        "extract" if args.backbone.is_some() => bail!(
            "bench extract --backbone {}: expected `onnx` (the built-in backbones are timed without --backbone)",
            args.backbone.as_deref().unwrap_or_default()
        ),
        "extract" => extract::run(
            cache,
            &args.root,
            args.against_pytorch || args.against_onnxruntime,
            args.against_onnxruntime,
        ),
        "protocol" => protocol_bench(&args.head_step, registry),
        "ask" => ask::run(registry),
        other => bail!("unknown benchmark `{other}`; expected learner, extract, protocol or ask"),
    }
}
