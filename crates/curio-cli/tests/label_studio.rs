//! `curio label-studio` behind a real Label Studio (installed with pip, started on 127.0.0.1):
//! Label Studio asks it for predictions and delivers every annotation to its webhook.

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use curio_testkit::system::{free_port, tail, wait_for, Daemons};
use serde_json::{json, Value};

const LS_VERSION: &str = "label-studio==1.23.2";
const TOKEN: &str = "0123456789abcdef0123456789abcdef01234567";
const USER: &str = "curio";
const PASS: &str = "s3cret-pass";

const LABELING: &str = r#"<View>
  <Image name="views" valueList="$images"/>
  <Choices name="object" toName="views" choice="single">
    <Choice value="apple"/><Choice value="cup"/><Choice value="pear"/><Choice value="car"/>
  </Choices>
</View>"#;

/// (category, object): the objects shown to Label Studio; their folders carry the class, the
/// uploaded copies do not.
const OBJECTS: [(&str, &str); 8] = [
    ("apple", "apple1"),
    ("cup", "cup1"),
    ("pear", "pear1"),
    ("car", "car1"),
    ("apple", "apple2"),
    ("cup", "cup2"),
    ("pear", "pear2"),
    ("car", "car2"),
];

fn basic() -> String {
    use base64::Engine;
    format!(
        "Basic {}",
        base64::engine::general_purpose::STANDARD.encode(format!("{USER}:{PASS}"))
    )
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .new_agent()
}

/// A JSON call; the status and the JSON answer (`null` when not JSON).
fn call(method: &str, url: &str, auth: Option<&str>, body: Option<&Value>) -> (u16, Value) {
    let a = agent();
    let resp = match (method, body) {
        ("GET", _) | ("DELETE", _) => {
            let mut r = if method == "GET" {
                a.get(url)
            } else {
                a.delete(url)
            };
            if let Some(h) = auth {
                r = r.header("Authorization", h);
            }
            r.call()
        }
        (m, b) => {
            let mut r = match m {
                "POST" => a.post(url),
                "PATCH" => a.patch(url),
                _ => a.put(url),
            };
            if let Some(h) = auth {
                r = r.header("Authorization", h);
            }
            r.header("Content-Type", "application/json")
                .send(b.map(|b| b.to_string()).unwrap_or_default())
        }
    };
    let mut resp = resp.unwrap_or_else(|e| panic!("{method} {url}: {e}"));
    let status = resp.status().as_u16();
    let text = resp.body_mut().read_to_string().unwrap_or_default();
    (status, serde_json::from_str(&text).unwrap_or(Value::Null))
}

struct Studio {
    url: String,
}

impl Studio {
    fn api(&self, method: &str, path: &str, body: Option<&Value>) -> Value {
        let token = format!("Token {TOKEN}");
        let (s, v) = call(method, &format!("{}{path}", self.url), Some(&token), body);
        assert!((200..300).contains(&s), "{method} {path}: {s} {v}");
        v
    }

    /// Upload `file` to project `p` as a one-image task; the URL Label Studio serves it at.
    fn upload(&self, p: u64, file: &Path, name: &str) -> String {
        let bytes = std::fs::read(file).unwrap();
        let boundary = "curio-boundary-7f3a";
        let mut body = format!(
            "--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"{name}\"\r\nContent-Type: image/png\r\n\r\n"
        )
        .into_bytes();
        body.extend(bytes);
        body.extend(format!("\r\n--{boundary}--\r\n").into_bytes());
        let mut r = agent()
            .post(&format!("{}/api/projects/{p}/import", self.url))
            .header("Authorization", &format!("Token {TOKEN}"))
            .header(
                "Content-Type",
                &format!("multipart/form-data; boundary={boundary}"),
            )
            .send(&body[..])
            .unwrap();
        let text = r.body_mut().read_to_string().unwrap();
        assert!(r.status().is_success(), "upload {name}: {text}");
        let tasks = self.api(
            "GET",
            &format!("/api/tasks?project={p}&page_size=1000"),
            None,
        );
        let tasks = tasks["tasks"].as_array().cloned().unwrap_or_default();
        let t = tasks
            .iter()
            .find(|t| {
                t["data"]
                    .as_object()
                    .into_iter()
                    .flat_map(|d| d.values())
                    .any(|v| v.as_str().is_some_and(|s| s.ends_with(name)))
            })
            .unwrap_or_else(|| panic!("no task for {name}: {tasks:?}"));
        let url = t["data"]
            .as_object()
            .unwrap()
            .values()
            .find_map(|v| v.as_str().filter(|s| s.ends_with(name)))
            .unwrap()
            .to_string();
        self.api("DELETE", &format!("/api/tasks/{}", t["id"]), None);
        url
    }
}

/// The views of `object` that the ETH-80 loader makes its training instance from, with
/// `test_every = 4` over its first 8 views: views 1, 2, 3, 5, 6, 7.
fn train_views(eth: &Path, cat: &str, object: &str) -> Vec<PathBuf> {
    let all = curio_data::image_files(&eth.join(cat).join(object)).unwrap();
    all.into_iter()
        .take(8)
        .enumerate()
        .filter(|(i, _)| i % 4 != 0)
        .map(|(_, f)| f)
        .collect()
}

fn config(root: &Path, candidates: usize) -> String {
    format!(
        r#"
name = "ls"
[dataset]
kind = "eth80"
root = "{}"
split = {{ test_every = 4, instances_per_object = 1 }}
[backbone]
kind = "efficientnet-lite0"
input_size = 128
[learner]
clusterer = {{ kind = "agg-var", threshold = 17.5 }}
rehearsal = {{ kind = "gaussian" }}
classifier = {{ kind = "linear", epochs = 20 }}
[protocol]
candidates = {candidates}
increments = 4
seeds = [0]
[[strategies]]
kind = "curiosity"
"#,
        root.display()
    )
}

fn state_classes(state: &Path) -> (Vec<String>, usize) {
    let s: Value = serde_json::from_slice(&std::fs::read(state).unwrap()).unwrap();
    let names = serde_json::from_value(s["class_names"].clone()).unwrap();
    let n = s["extra"]["label_studio"]["annotations"]
        .as_object()
        .map_or(0, |m| m.len());
    (names, n)
}

/// Start `curio label-studio` as daemon `curio-K`; its URL once it answers.
fn start_backend(
    daemons: &mut Daemons,
    dir: &Path,
    cfg: &Path,
    state: &Path,
    port: u16,
    studio: &str,
    k: usize,
) -> String {
    let log = dir.join(format!("backend-{k}.log"));
    // Daemons starts programs without a way to set the environment: a small shell does.
    let script = format!(
        "BASIC_AUTH_USER={USER} BASIC_AUTH_PASS={PASS} LABEL_STUDIO_URL={studio} LABEL_STUDIO_API_KEY={TOKEN} exec {} --cache-dir {} label-studio --config {} --state {} --port {port}",
        env!("CARGO_BIN_EXE_curio"),
        dir.join("cache").display(),
        cfg.display(),
        state.display()
    );
    daemons.start(
        &format!("curio-{k}"),
        Path::new("/bin/sh"),
        &["-c", &script],
        &log,
    );
    let url = format!("http://127.0.0.1:{port}");
    wait_for(
        "curio label-studio to answer /health",
        Duration::from_secs(120),
        || {
            agent()
                .get(&format!("{url}/health"))
                .call()
                .ok()
                .filter(|r| r.status().is_success())
        },
        || tail(&log, 30),
    );
    url
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn label_studio_asks_curio_and_curio_learns_each_annotation_once() {
    let eth = curio_testkit::system::shared("data/eth80-128")
        .expect("../shared/data/eth80-128 (the ETH-80 images) is needed");
    let python = common::venv("label-studio", &[LS_VERSION, "sentry-sdk<3"]);
    let studio_bin = python.with_file_name("label-studio");
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    common::cache_with_weights(&dir.join("cache"), "efficientnet-lite0");

    // Label Studio, on 127.0.0.1 with a throwaway data folder and user; nothing sent out.
    let ls_port = free_port();
    let studio = Studio {
        url: format!("http://127.0.0.1:{ls_port}"),
    };
    let mut daemons = Daemons::default();
    let ls_log = dir.join("label-studio.log");
    let env = format!(
        "LABEL_STUDIO_BASE_DATA_DIR={} LABEL_STUDIO_ENABLE_LEGACY_API_TOKEN=true ML_BLOCK_LOCAL_IP=false SSRF_PROTECTION_ENABLED=false SENTRY_DSN= FRONTEND_SENTRY_DSN= COLLECT_ANALYTICS=false WEBHOOK_TIMEOUT=120 ML_TIMEOUT_PREDICT=120 ff_front_dev_1682_model_version_dropdown_070622_short=true",
        dir.join("ls-data").display()
    );
    let script = format!(
        "{env} exec {} start --no-browser --host 127.0.0.1 --port {ls_port} --username {USER}@example.org --password {PASS} --user-token {TOKEN}",
        studio_bin.display()
    );
    daemons.start(
        "label-studio",
        Path::new("/bin/sh"),
        &["-c", &script],
        &ls_log,
    );
    wait_for(
        "Label Studio to answer /health",
        Duration::from_secs(300),
        || {
            agent()
                .get(&format!("{}/health", studio.url))
                .call()
                .ok()
                .filter(|r| r.status().is_success())
        },
        || tail(&ls_log, 40),
    );

    // A project; each object's training views uploaded under names that say nothing.
    let project = studio.api(
        "POST",
        "/api/projects",
        Some(&json!({ "title": "curio", "label_config": LABELING })),
    );
    let p = project["id"].as_u64().unwrap();
    let mut tasks_data = Vec::new();
    for (k, (cat, obj)) in OBJECTS.iter().enumerate() {
        let urls: Vec<String> = train_views(&eth, cat, obj)
            .iter()
            .enumerate()
            .map(|(v, f)| studio.upload(p, f, &format!("object{k}-view{v}.png")))
            .collect();
        tasks_data.push(json!({ "images": urls }));
    }
    studio.api(
        "POST",
        &format!("/api/projects/{p}/import"),
        Some(&Value::Array(tasks_data)),
    );
    let listed = studio.api(
        "GET",
        &format!("/api/tasks?project={p}&page_size=1000"),
        None,
    );
    let mut task_of = vec![0u64; OBJECTS.len()];
    for t in listed["tasks"].as_array().unwrap() {
        let first = t["data"]["images"][0].as_str().unwrap();
        let k: usize = first
            .split("object")
            .nth(1)
            .unwrap()
            .split('-')
            .next()
            .unwrap()
            .parse()
            .unwrap();
        task_of[k] = t["id"].as_u64().unwrap();
    }
    assert!(task_of.iter().all(|&t| t > 0), "{listed}");

    // Curio, with basic auth; its config's data set is the objects not yet annotated below
    // (apple1 and cup1), for `curio ask` to ask about.
    let rest = dir.join("rest");
    for (cat, obj) in &OBJECTS[2..] {
        let to = rest.join(cat).join(obj);
        std::fs::create_dir_all(&to).unwrap();
        for f in curio_data::image_files(&eth.join(cat).join(obj))
            .unwrap()
            .iter()
            .take(8)
        {
            std::fs::copy(f, to.join(f.file_name().unwrap())).unwrap();
        }
    }
    let cfg = dir.join("ls.toml");
    std::fs::write(&cfg, config(&rest, 6)).unwrap();
    let state = dir.join("state.json");
    let port = free_port();
    let url = start_backend(&mut daemons, dir, &cfg, &state, port, &studio.url, 0);

    // Connected through Label Studio's own /api/ml (which calls /health and /setup); the
    // webhook it makes is given the basic auth header.
    let ml = studio.api(
        "POST",
        "/api/ml",
        Some(&json!({
            "project": p, "url": url, "title": "Curio", "is_interactive": false,
            "auth_method": "BASIC_AUTH", "basic_auth_user": USER, "basic_auth_pass": PASS,
        })),
    );
    assert_eq!(ml["state"], json!("CO"), "connected: {ml}");
    let hooks = studio.api("GET", &format!("/api/webhooks?project={p}"), None);
    let hook = hooks
        .as_array()
        .unwrap()
        .iter()
        .find(|h| h["url"].as_str() == Some(&format!("{url}/webhook")))
        .unwrap_or_else(|| panic!("Label Studio made no webhook for the backend: {hooks}"))
        .clone();
    studio.api(
        "PATCH",
        &format!("/api/webhooks/{}", hook["id"]),
        Some(&json!({ "headers": { "Authorization": basic() } })),
    );

    // Label Studio asks for predictions of every task; the latest model version's are read.
    let predictions = |studio: &Studio| -> Vec<(u64, f64, Option<String>)> {
        studio.api(
            "POST",
            &format!("/api/dm/actions?id=retrieve_tasks_predictions&project={p}"),
            Some(&json!({ "selectedItems": { "all": true, "excluded": [] } })),
        );
        let version = call("GET", &format!("{url}/health"), None, None).1["model_version"]
            .as_str()
            .unwrap()
            .to_string();
        let all = studio.api("GET", &format!("/api/predictions?project={p}"), None);
        let mut out: Vec<(u64, f64, Option<String>)> = all
            .as_array()
            .unwrap()
            .iter()
            .filter(|x| x["model_version"].as_str() == Some(&version))
            .map(|x| {
                (
                    x["task"].as_u64().unwrap(),
                    x["score"].as_f64().unwrap(),
                    x["result"][0]["value"]["choices"][0]
                        .as_str()
                        .map(str::to_string),
                )
            })
            .collect();
        out.sort_by(|a, b| a.1.total_cmp(&b.1));
        assert_eq!(out.len(), OBJECTS.len(), "a prediction per task: {all}");
        out
    };
    let first = predictions(&studio);
    assert!(
        first.iter().all(|x| x.2.is_none()),
        "no guess before anything is learned: {first:?}"
    );

    let annotate = |studio: &Studio, task: u64, class: &str| -> u64 {
        let a = studio.api(
            "POST",
            &format!("/api/tasks/{task}/annotations"),
            Some(&json!({ "result": [{
                "from_name": "object", "to_name": "views", "type": "choices",
                "value": { "choices": [class] } }] })),
        );
        a["id"].as_u64().unwrap()
    };
    // Label Studio delivers the webhook before its API answers (no job queue here): learned.
    let a1 = annotate(&studio, task_of[0], "apple");
    assert_eq!(state_classes(&state), (vec!["apple".to_string()], 1));
    // The same delivery again, and an update that keeps the label: nothing changes.
    let before = std::fs::read(&state).unwrap();
    let again = json!({
        "action": "ANNOTATION_CREATED",
        "annotation": { "id": a1, "task": task_of[0], "result": [{
            "from_name": "object", "to_name": "views", "type": "choices",
            "value": { "choices": ["apple"] } }] },
        "project": { "id": p, "label_config": LABELING },
    });
    let (s, v) = call(
        "POST",
        &format!("{url}/webhook"),
        Some(&basic()),
        Some(&again),
    );
    assert_eq!((s, v["status"].as_str()), (200, Some("unchanged")), "{v}");
    studio.api(
        "PATCH",
        &format!("/api/annotations/{a1}"),
        Some(&json!({ "result": again["annotation"]["result"] })),
    );
    assert_eq!(
        std::fs::read(&state).unwrap(),
        before,
        "an unchanged update learns nothing"
    );
    // An update that changes the label is refused (CBCL-PR cannot unlearn).
    let mut changed = again.clone();
    changed["action"] = json!("ANNOTATION_UPDATED");
    changed["annotation"]["result"][0]["value"]["choices"] = json!(["pear"]);
    let (s, v) = call(
        "POST",
        &format!("{url}/webhook"),
        Some(&basic()),
        Some(&changed),
    );
    assert_eq!(s, 409, "{v}");
    assert!(
        v["error"].as_str().unwrap().contains("cannot unlearn"),
        "{v}"
    );
    assert_eq!(std::fs::read(&state).unwrap(), before);

    // The backend is restarted between two annotations: the second is learned once.
    daemons.stop_one("curio-0");
    start_backend(&mut daemons, dir, &cfg, &state, port, &studio.url, 1);
    annotate(&studio, task_of[1], "cup");
    assert_eq!(
        state_classes(&state),
        (vec!["apple".to_string(), "cup".to_string()], 2)
    );

    // Predictions now: guesses only of classes annotated so far; the lowest score is the
    // object `curio ask` asks about for the same state among the six not annotated.
    let now = predictions(&studio);
    for (t, _, g) in &now {
        assert!(
            g.as_deref().is_some_and(|g| g == "apple" || g == "cup"),
            "task {t}: guess {g:?} before any annotation of it"
        );
    }
    let annotated = [task_of[0], task_of[1]];
    let top = now.iter().find(|x| !annotated.contains(&x.0)).unwrap().0;
    let k = task_of.iter().position(|&t| t == top).unwrap();
    let asked_state = dir.join("asked.json");
    std::fs::copy(&state, &asked_state).unwrap();
    let out = common::run_ok(
        common::curio(dir)
            .args(["ask", "--config"])
            .arg(&cfg)
            .arg("--state")
            .arg(&asked_state)
            .args(["--answers", "/dev/null", "--rounds", "1"]),
        "curio ask",
    );
    assert!(out.contains("question 3"), "{out}");
    let shown = std::fs::read(dir.join("asked.json.images/question-3-1.png")).unwrap();
    let (cat, obj) = OBJECTS[k];
    assert_eq!(
        shown,
        std::fs::read(&train_views(&eth, cat, obj)[0]).unwrap(),
        "Label Studio's first task is {obj}; `curio ask` asked about another object\n{out}"
    );

    // And back: a state `curio ask` taught further (the answer `car`) is one the backend opens.
    let answers = dir.join("answers.txt");
    std::fs::write(&answers, "car\n").unwrap();
    common::run_ok(
        common::curio(dir)
            .args(["ask", "--config"])
            .arg(&cfg)
            .arg("--state")
            .arg(&asked_state)
            .arg("--answers")
            .arg(&answers)
            .args(["--rounds", "1"]),
        "curio ask, answering",
    );
    let ask_port = free_port();
    let ask_url = start_backend(
        &mut daemons,
        dir,
        &cfg,
        &asked_state,
        ask_port,
        &studio.url,
        9,
    );
    let asked_task = listed["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["id"] == top)
        .cloned();
    let one = json!({ "tasks": [asked_task.unwrap()], "label_config": LABELING });
    let (s, v) = call(
        "POST",
        &format!("{ask_url}/predict"),
        Some(&basic()),
        Some(&one),
    );
    assert_eq!(s, 200, "{v}");
    assert_eq!(
        v["results"][0]["result"][0]["value"]["choices"],
        json!(["car"]),
        "{v}"
    );
    daemons.stop_one("curio-9");

    // Label Studio's own sort by prediction score (a Data Manager tab ordered by it) puts that
    // object first among those not annotated.
    let view = studio.api(
        "POST",
        "/api/dm/views",
        Some(&json!({ "project": p, "data": { "title": "By Curio's score", "ordering": ["tasks:predictions_score"] } })),
    );
    let v = view["id"].as_u64().unwrap();
    let sorted = studio.api(
        "GET",
        &format!("/api/tasks?project={p}&view={v}&page_size=1000"),
        None,
    );
    let order: Vec<u64> = sorted["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["id"].as_u64().unwrap())
        .collect();
    let first_open = order.iter().find(|t| !annotated.contains(t)).copied();
    let scores: Vec<Value> = sorted["tasks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| json!([t["id"], t["predictions_score"]]))
        .collect();
    assert_eq!(
        first_open,
        Some(top),
        "the Data Manager sorted by score: {scores:?}; Curio's: {now:?}"
    );
    // What a person sees: the sorted Data Manager and the labeling page with Curio's guess.
    let shots = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("label-studio");
    std::fs::create_dir_all(&shots).unwrap();
    let (browser, mut dt) = common::browser::launch(&format!("{}/user/login/", studio.url), dir);
    dt.wait_for("!!document.querySelector('input[name=email]')");
    dt.eval(&format!(
        "document.querySelector('input[name=email]').value = '{USER}@example.org'; document.querySelector('input[name=password]').value = '{PASS}'; document.querySelector('input[name=email]').form.submit(); true"
    ));
    dt.wait_for(
        "!location.pathname.startsWith('/user/login') && document.readyState === 'complete'",
    );
    dt.goto(&format!("{}/projects/{p}/data?tab={v}", studio.url));
    dt.wait_for(&format!(
        "document.body.innerText.includes('By Curio') && document.body.innerText.includes('{top}')"
    ));
    std::thread::sleep(Duration::from_secs(3));
    std::fs::write(shots.join("data-manager.png"), dt.screenshot()).unwrap();
    dt.call(
        "Emulation.setDeviceMetricsOverride",
        json!({ "width": 1280, "height": 1250, "deviceScaleFactor": 1, "mobile": false }),
    );
    dt.goto(&format!(
        "{}/projects/{p}/data?tab={v}&task={top}",
        studio.url
    ));
    dt.wait_for(
        "document.body.innerText.includes('apple') && document.querySelectorAll('img').length > 2",
    );
    std::thread::sleep(Duration::from_secs(3));
    std::fs::write(shots.join("labeling.png"), dt.screenshot()).unwrap();
    eprintln!("screenshots: {}", shots.display());
    drop(browser);

    // The state reloads and predicts identically: the same request before and after a restart.
    let tasks = studio.api(
        "GET",
        &format!("/api/tasks?project={p}&page_size=1000"),
        None,
    );
    let request =
        json!({ "tasks": tasks["tasks"], "label_config": LABELING, "project": format!("{p}.0") });
    let (s, before) = call(
        "POST",
        &format!("{url}/predict"),
        Some(&basic()),
        Some(&request),
    );
    assert_eq!(s, 200, "{before}");
    daemons.stop_one("curio-1");
    start_backend(&mut daemons, dir, &cfg, &state, port, &studio.url, 2);
    let (s, after) = call(
        "POST",
        &format!("{url}/predict"),
        Some(&basic()),
        Some(&request),
    );
    assert_eq!((s, &after), (200, &before));

    // The tasks Curio keeps carry no class: the uploads' names say nothing of it.
    let kept = std::fs::read_to_string(dir.join("state.json.tasks.json")).unwrap();
    for (cat, _) in OBJECTS {
        assert!(
            !kept.contains(cat),
            "`{cat}` in what the backend kept of the tasks: {kept}"
        );
    }

    // A skipped task is recorded and not learned.
    let before = std::fs::read(&state).unwrap();
    let s0: Value = serde_json::from_slice(&before).unwrap();
    let skip = studio.api(
        "POST",
        &format!("/api/tasks/{}/annotations", task_of[7]),
        Some(&json!({ "result": [], "was_cancelled": true })),
    );
    let s1: Value = serde_json::from_slice(&std::fs::read(&state).unwrap()).unwrap();
    assert_eq!(
        s1["increments"], s0["increments"],
        "a skip learned something"
    );
    assert_eq!(
        s1["extra"]["label_studio"]["annotations"][skip["id"].to_string()]["label"],
        Value::Null
    );
    // A Choice added to the labeling config later is picked up: a new class.
    let more = LABELING.replace(
        "<Choice value=\"car\"/>",
        "<Choice value=\"car\"/><Choice value=\"toy\"/>",
    );
    studio.api(
        "PATCH",
        &format!("/api/projects/{p}"),
        Some(&json!({ "label_config": more })),
    );
    let toy = studio.api(
        "POST",
        &format!("/api/tasks/{}/annotations", task_of[6]),
        Some(
            &json!({ "result": [{ "from_name": "object", "to_name": "views", "type": "choices",
            "value": { "choices": ["toy"] } }] }),
        ),
    );
    assert!(toy["id"].is_u64());
    assert_eq!(
        state_classes(&state),
        (
            vec!["apple".to_string(), "cup".to_string(), "toy".to_string()],
            4
        )
    );

    // Bad input: each a 4xx with a JSON message, nothing learned.
    let learned = std::fs::read(&state).unwrap();
    let post = |path: &str, auth: Option<&str>, body: &Value| {
        call("POST", &format!("{url}{path}"), auth, Some(body))
    };
    let b = basic();
    let no_choices = json!({ "tasks": tasks["tasks"], "label_config": "<View><Image name=\"i\" value=\"$image\"/></View>" });
    let unknown = json!({ "action": "ANNOTATION_CREATED", "annotation": { "id": 999, "task": 424242,
        "result": [{ "from_name": "object", "value": { "choices": ["cup"] } }] } });
    let gone = json!({ "tasks": [{ "id": 5000, "data": { "images": ["/data/upload/1/missing.png"] } }], "label_config": LABELING });
    let undecodable = json!({ "tasks": [{ "id": 5001, "data": { "images": [format!("{}/health", studio.url)] } }], "label_config": LABELING });
    for (what, path, auth, body, code) in [
        (
            "wrong password",
            "/predict",
            Some("Basic d3Jvbmc6cGFzcw=="),
            &request,
            401,
        ),
        (
            "no Choices over an Image",
            "/predict",
            Some(b.as_str()),
            &no_choices,
            422,
        ),
        (
            "an annotation of a task never scored",
            "/webhook",
            Some(b.as_str()),
            &unknown,
            404,
        ),
        (
            "an image that cannot be fetched",
            "/predict",
            Some(b.as_str()),
            &gone,
            422,
        ),
        (
            "an image that cannot be decoded",
            "/predict",
            Some(b.as_str()),
            &undecodable,
            422,
        ),
    ] {
        let (s, v) = post(path, auth, body);
        assert_eq!(s, code, "{what}: {v}");
        assert!(
            v["error"].as_str().is_some_and(|m| !m.is_empty()),
            "{what}: {v}"
        );
    }
    let raw = |body: Vec<u8>| {
        let mut r = agent()
            .post(&format!("{url}/webhook"))
            .header("Authorization", &b)
            .send(&body[..])
            .unwrap();
        (
            r.status().as_u16(),
            r.body_mut().read_to_string().unwrap_or_default(),
        )
    };
    let (s, m) = raw(b"{not json".to_vec());
    assert!(s == 400 && m.contains("not JSON"), "{s} {m}");
    let (s, m) = raw(vec![b' '; 9 * 1024 * 1024]);
    assert!(s == 413 && m.contains("bytes"), "{s} {m}");
    assert_eq!(
        std::fs::read(&state).unwrap(),
        learned,
        "bad input learned something"
    );
    daemons.stop();
}
