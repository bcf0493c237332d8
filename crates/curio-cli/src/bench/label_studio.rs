//! `curio label-studio` at increment 400 of the CORe50-size protocol, through its HTTP server:
//! `/predict` of 100 tasks whose features are cached, and one annotation's webhook beside what
//! `curio ask` takes to learn the same answer.

use std::time::Instant;

use anyhow::{Context, Result};
use curio_core::{FeatureExtractor, Preprocessing};
use curio_registry::{LearnerConfig, LearnerState, Registry, RoundDraws};
use ndarray::Array2;
use serde_json::{json, Value};

use crate::label_studio::backend::Backend;
use crate::web::http::Server;

/// The bench's features are all cached: nothing is extracted.
struct Cached(Preprocessing, usize);

impl FeatureExtractor for Cached {
    fn name(&self) -> &str {
        "bench-cached"
    }
    fn dim(&self) -> usize {
        self.1
    }
    fn preprocessing(&self) -> &Preprocessing {
        &self.0
    }
    fn extract(&self, _: &[image::RgbImage]) -> curio_core::Result<Array2<f32>> {
        Err(curio_core::CurioError::Other(
            "the benchmark's features are cached".into(),
        ))
    }
    fn fingerprint(&self) -> String {
        "bench".into()
    }
}

const LABELING: &str = r#"<View><Image name="views" valueList="$images"/><Choices name="object" toName="views"><Choice value="class0"/></Choices></View>"#;

fn post(agent: &ureq::Agent, url: &str, body: &Value) -> Result<(f64, Value)> {
    let start = Instant::now();
    let mut r = agent
        .post(url)
        .header("Content-Type", "application/json")
        .send(body.to_string())
        .with_context(|| url.to_string())?;
    let v: Value = serde_json::from_str(&r.body_mut().read_to_string()?)?;
    let s = start.elapsed().as_secs_f64();
    anyhow::ensure!(r.status().is_success(), "{url}: {v}");
    Ok((s, v))
}

/// The figures, printed. `memory` holds the first 399 instances; `tests` are unseen instances
/// (their frames become the tasks' images).
pub fn run(
    learner: &LearnerConfig,
    memory: &curio_core::ClusterMemory,
    tests: &[Array2<f32>],
    registry: &Registry,
) -> Result<()> {
    let dir = tempfile_dir()?;
    let state_path = dir.join("state.json");
    let mut l = registry.learner(learner)?;
    l.restore(memory.clone(), &Default::default(), 399)?;
    // The head as it stands after increment 399: learn the 400th from the memory.
    let mut rng = curio_core::seeded_rng(0, 3);
    l.learn(tests[0].view(), 0, &mut rng)?;
    let names: Vec<String> = (0..10).map(|c| format!("class{c}")).collect();
    let dim = memory.dim;
    let net = Cached(
        Preprocessing {
            input_size: 1,
            resize_shorter: None,
            mean: [0.0; 3],
            std: [1.0; 3],
            scale: 1.0,
        },
        dim,
    );
    let mut state = LearnerState::capture(&l, learner, names);
    state
        .extra
        .insert("config_learner".into(), serde_json::to_value(learner)?);
    state
        .extra
        .insert("extractor".into(), "bench-cached bench".into());
    state.extra.insert("seed".into(), 0u64.into());
    state.extra.insert("round".into(), 400u64.into());
    let digest = state.save(&state_path)?;
    let cache_dir = dir.join("cache");
    let cache = curio_features::ContentCache::new(&cache_dir, &net, "bench");
    let strategy = registry.query(&super::shipped_hybrid()?)?;
    let mut backend = Backend::start(
        &state_path,
        state.clone(),
        &digest,
        strategy,
        Box::new(Cached(net.0.clone(), dim)),
        &cache_dir,
        Default::default(),
        registry,
    )?;
    // 100 tasks of 6 views (frames 0, 50, ... of unseen instances), and one task of an unseen
    // instance's 300 frames for the webhook.
    let mut tasks = Vec::new();
    let task = |id: u64, x: ndarray::ArrayView2<'_, f32>, backend: &mut Backend| -> Result<Value> {
        let refs: Vec<String> = (0..x.nrows())
            .map(|v| format!("/data/upload/1/task{id}-view{v}.png"))
            .collect();
        let digests: Vec<String> = refs
            .iter()
            .map(|r| curio_core::sha256_hex(r.as_bytes()))
            .collect();
        for (d, row) in digests.iter().zip(x.rows()) {
            cache.put(d, &row.to_vec())?;
        }
        backend.scored(id, refs.clone(), digests);
        Ok(json!({ "id": id, "data": { "images": refs } }))
    };
    for k in 0..100u64 {
        let x = &tests[1 + k as usize % (tests.len() - 1)];
        let rows: Vec<usize> = (0..6).map(|v| (v * 50 + k as usize) % x.nrows()).collect();
        tasks.push(task(
            k + 1,
            x.select(ndarray::Axis(0), &rows).view(),
            &mut backend,
        )?);
    }
    let big = task(1000, tests[tests.len() - 1].view(), &mut backend)?;
    let server = Server::bind("127.0.0.1", 0, crate::label_studio::MAX_BODY)?;
    let url = format!("http://{}", server.addr());
    let serving = std::thread::spawn(move || {
        crate::label_studio::answer(&server, &mut backend, None);
    });
    let agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .new_agent();
    let predict = json!({ "tasks": tasks, "label_config": LABELING });
    let (first, _) = post(&agent, &format!("{url}/predict"), &predict)?;
    let mut again: Vec<f64> = (0..5)
        .map(|_| post(&agent, &format!("{url}/predict"), &predict).map(|r| r.0))
        .collect::<Result<_>>()?;
    again.sort_by(f64::total_cmp);
    println!(
        "label-studio /predict, 100 tasks of 6 cached views, the shipped hybrid, increment 400: first {first:.2} s (sent as the server starts: it waits while the strategy's memory-only part is computed for this state, and reads the features from the cache), then median {:.2} s of 5 (target < 1 s)",
        again[2]
    );
    post(
        &agent,
        &format!("{url}/predict"),
        &json!({ "tasks": [big], "label_config": LABELING }),
    )?;
    let hook = json!({
        "action": "ANNOTATION_CREATED",
        "annotation": { "id": 1, "task": 1000, "result": [{ "from_name": "object", "to_name": "views",
            "type": "choices", "value": { "choices": ["class3"] } }] },
        "project": { "id": 1, "label_config": LABELING },
    });
    let (webhook, v) = post(&agent, &format!("{url}/webhook"), &hook)?;
    anyhow::ensure!(v["status"] == json!("learned"), "webhook: {v}");
    // The next ranking: right away it waits for what the backend computes after answering.
    let (next, _) = post(&agent, &format!("{url}/predict"), &predict)?;
    let (then, _) = post(&agent, &format!("{url}/predict"), &predict)?;
    println!(
        "label-studio /predict after that annotation: {next:.2} s at once (it waits while the strategy's memory-only part is computed for the new state), {then:.2} s once that is done"
    );
    // What `curio ask` does with the same answer: learn it and write the state.
    let mut l = state.restore(registry, &state_path)?;
    let start = Instant::now();
    RoundDraws::default().learn(&mut l, 0, 400, tests[tests.len() - 1].view(), 3)?;
    let mut next = LearnerState::capture(&l, learner, state.class_names.clone());
    next.extra = state.extra.clone();
    next.save(&dir.join("ask.json"))?;
    let ask = start.elapsed().as_secs_f64();
    println!(
        "label-studio webhook, one annotation of a 300-frame task learned and the state written: {webhook:.2} s; `curio ask` learning the same answer and writing its state: {ask:.2} s (target: the webhook within ask's time)"
    );
    drop(agent);
    // The server's thread ends with the process.
    drop(serving);
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

fn tempfile_dir() -> Result<std::path::PathBuf> {
    let d = std::env::temp_dir().join(format!("curio-bench-label-studio-{}", std::process::id()));
    std::fs::create_dir_all(&d)?;
    Ok(d)
}
