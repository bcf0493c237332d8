//! `curio ask --web` on the real ETH-80 images in ../shared: the HTTP surface (token, body cap,
//! only the data set's images, one answer per question, restart), and a real headless Chromium
//! answering three questions by typing and clicking.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use common::{host_of, http};
use curio_testkit::system::shared;

mod common;

/// The two tests each run a server (and one a browser): one at a time, so neither starves.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

const CONFIG: &str = r#"
name = "web-ask"
[dataset]
kind = "eth80"
root = "ROOT"
[backbone]
kind = "efficientnet-lite0"
input_size = 32
[learner]
clusterer = { kind = "agg-var", threshold = 0.3 }
rehearsal = { kind = "gaussian" }
classifier = { kind = "nearest-centroid" }
[protocol]
candidates = 5
increments = 1
seeds = [0]
[[strategies]]
kind = "hybrid"
"#;

/// A config and a feature file (EfficientNet-Lite0 at 32 px, made by `curio extract` with a
/// cache of the test's own, `dir/cache`) for the data set at `root`, written into `dir`.
fn setup(dir: &Path, root: &Path) -> (PathBuf, PathBuf) {
    let cfg = dir.join("ask.toml");
    std::fs::write(&cfg, CONFIG.replace("ROOT", &root.display().to_string())).unwrap();
    let feats = dir.join("features.safetensors");
    common::extract_features(dir, &cfg, &feats);
    (cfg, feats)
}

/// A process the test started: killed by its pid and reaped when dropped, also when the test
/// panics.
struct Running(Child);

impl Drop for Running {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `curio ask --web` on port 0; the server and the URL it prints.
fn start(cfg: &Path, feats: &Path, state: &Path) -> (Running, String) {
    let mut child = common::curio(cfg.parent().unwrap())
        .args(["ask", "--web", "--port", "0", "--config"])
        .arg(cfg)
        .arg("--features")
        .arg(feats)
        .arg("--state")
        .arg(state)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    // Keep reading what it prints, so that it never writes into a closed pipe.
    std::thread::spawn(move || std::io::copy(&mut out, &mut std::io::sink()));
    let url = line
        .trim()
        .strip_prefix("curio ask: open ")
        .unwrap_or_else(|| panic!("unexpected first line: {line:?}"))
        .to_string();
    (Running(child), url)
}

/// `host:port` of a URL.
/// The response headers of a GET, lower-cased.
fn raw_headers(url: &str, path: &str) -> String {
    let host = host_of(url);
    let mut s = TcpStream::connect(&host).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    let text = String::from_utf8_lossy(&raw).to_ascii_lowercase();
    text.split("\r\n\r\n").next().unwrap_or("").to_string()
}

fn token_of(url: &str) -> String {
    url.split_once("token=").unwrap().1.to_string()
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn web_ask_serves_only_the_data_set_and_learns_each_answer_once() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let Some(eth) = shared("data/eth80-128") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    // A small copy of ETH-80 (2 categories x 2 objects).
    let root = dir.path().join("eth");
    let outside = dir.path().join("outside.png");
    std::fs::copy(eth.join("cup/cup1/cup1-000-000.png"), &outside).unwrap();
    common::small_eth80(&eth, &root);
    let (cfg, feats) = setup(dir.path(), &root);
    let state = dir.path().join("state.json");
    let (child, url) = start(&cfg, &feats, &state);
    let t = token_of(&url);
    let api = |p: &str| format!("{p}?token={t}");

    // The page needs no token; everything else does.
    assert_eq!(http(&url, "GET", "/", b"").0, 200);
    assert_eq!(http(&url, "GET", "/api/question", b"").0, 403);
    assert_eq!(http(&url, "GET", "/api/question?token=wrong", b"").0, 403);
    let (code, q1) = http(&url, "GET", &api("/api/question"), b"");
    assert_eq!(code, 200, "{q1}");
    let q1: serde_json::Value = serde_json::from_str(&q1).unwrap();
    // Reloading shows the same question.
    let (_, again) = http(&url, "GET", &api("/api/question"), b"");
    let again: serde_json::Value = serde_json::from_str(&again).unwrap();
    assert_eq!(q1["question"], again["question"]);
    assert!(q1["question"].get("label").is_none() && q1["question"]["guess"].is_null());

    // Only the open question's images, by question id and position, with the token, never
    // cached; nothing names the instance.
    assert!(q1["question"].get("instance").is_none(), "{q1}");
    let id = q1["question"]["id"].as_u64().unwrap();
    let img = q1["question"]["images"][0].as_str().unwrap().to_string();
    assert_eq!(img, format!("/image/{id}/0"));
    let (code, body) = http(&url, "GET", &api(&img), b"");
    assert!(code == 200 && body.len() > 100, "{code}");
    assert_eq!(
        http(&url, "GET", &img, b"").0,
        403,
        "an image without the token"
    );
    let head = raw_headers(&url, &api(&img));
    assert!(head.contains("cache-control: no-store"), "{head}");
    assert!(head.contains("referrer-policy: no-referrer"), "{head}");
    for bad in [
        format!("/image/{id}/999"),
        format!("/image/{}/0", id + 1),
        "/image/0/0".into(),
        "/image/../../etc/passwd".into(),
        format!("/image/{id}/../../outside.png"),
        format!("/image/{}", outside.display()),
        "/image/-1/0".into(),
        "/etc/passwd".into(),
    ] {
        assert_eq!(http(&url, "GET", &api(&bad), b"").0, 404, "{bad}");
    }

    // Answers: capped bodies, the open question only, once.
    let big = vec![b'x'; 20_000];
    assert_eq!(http(&url, "POST", &api("/api/answer"), &big).0, 413);
    assert_eq!(
        http(
            &url,
            "POST",
            "/api/answer",
            b"{\"question\":1,\"class\":\"cup\"}"
        )
        .0,
        403
    );
    let body = format!("{{\"question\":{id},\"class\":\"apple\"}}");
    let (code, after) = http(&url, "POST", &api("/api/answer"), body.as_bytes());
    assert_eq!(code, 200, "{after}");
    let after: serde_json::Value = serde_json::from_str(&after).unwrap();
    assert_eq!(after["progress"]["increments"], 1);
    assert_eq!(after["question"]["id"], id + 1);
    // The pseudo-exemplars were drawn while the question was shown.
    assert_eq!(after["learned"]["drawn_ahead"], true, "{after}");
    assert!(after["learned"]["seconds"].as_f64().is_some(), "{after}");
    // A double click or a second tab: the same answer again is refused, not learned twice.
    let (code, _) = http(&url, "POST", &api("/api/answer"), body.as_bytes());
    assert_eq!(code, 409);
    let saved = curio_registry::LearnerState::load(&state).unwrap();
    assert_eq!(
        (saved.increments, saved.class_names.clone()),
        (1, vec!["apple".to_string()])
    );
    // Skipping advances without learning.
    let skip = format!("{{\"question\":{},\"class\":null}}", id + 1);
    assert_eq!(
        http(&url, "POST", &api("/api/answer"), skip.as_bytes()).0,
        200
    );
    assert_eq!(
        curio_registry::LearnerState::load(&state)
            .unwrap()
            .increments,
        1
    );
    // Undo takes the skip back (one step), and the question is asked again.
    let (code, back) = http(&url, "POST", &api("/api/undo"), b"");
    assert_eq!(code, 200, "{back}");
    let back: serde_json::Value = serde_json::from_str(&back).unwrap();
    assert_eq!(back["question"]["id"], id + 1);
    assert_eq!(back["can_undo"], false);
    assert_eq!(http(&url, "POST", &api("/api/undo"), b"").0, 409);
    assert_eq!(
        http(&url, "POST", &api("/api/answer"), skip.as_bytes()).0,
        200
    );
    drop(child);

    // Restarted, it continues from the state file with a new token.
    let (child, url2) = start(&cfg, &feats, &state);
    assert_ne!(token_of(&url2), t);
    let (code, q) = http(
        &url2,
        "GET",
        &format!("/api/question?token={}", token_of(&url2)),
        b"",
    );
    assert_eq!(code, 200);
    let q: serde_json::Value = serde_json::from_str(&q).unwrap();
    assert_eq!(q["question"]["id"], id + 2);
    assert_eq!(q["classes"], serde_json::json!(["apple"]));
    drop(child);
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn browser_answers_three_questions_by_typing_and_clicking() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let Some(eth) = shared("data/eth80-128") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (cfg, feats) = setup(dir.path(), &eth);
    let state = dir.path().join("state.json");
    let (server, url) = start(&cfg, &feats, &state);
    let (browser, mut dt) = common::browser::launch(&url, dir.path());

    // Question 1: a new class, typed (a name with markup in it, shown as text).
    dt.wait_for("document.getElementById('question').textContent.startsWith('Question 1')");
    dt.wait_for("document.querySelectorAll('#images img').length > 0 && [...document.querySelectorAll('#images img')].every(i => i.complete)");
    let shown = dt.eval("[...document.querySelectorAll('#images img')].map(i => i.naturalWidth)");
    assert!(
        shown
            .as_array()
            .unwrap()
            .iter()
            .all(|w| w.as_u64() == Some(128)),
        "every view is shown at 128 px: {shown}"
    );
    assert_eq!(
        dt.eval("document.getElementById('question').textContent"),
        "Question 1: what is this object? (chosen at random: nothing learned yet)"
    );
    dt.type_into("#new-class", "mug<b>");
    dt.click("#add");
    // Question 2: another new class; the page says what it learned and how long that took.
    dt.wait_for("document.getElementById('question').textContent.startsWith('Question 2')");
    let said = dt.eval("document.getElementById('learned').textContent");
    let said = said.as_str().unwrap();
    assert!(
        said.starts_with("Learned \u{201c}mug<b>\u{201d} (a new class) in ")
            && said.ends_with(" s."),
        "{said}"
    );
    // One class known: the guess does not pretend to a probability, the counts are singular.
    assert_eq!(
        dt.eval("document.getElementById('guess').textContent"),
        "My guess: `mug<b>`, the only class I know so far"
    );
    assert_eq!(
        dt.eval("document.getElementById('stats').textContent.startsWith('1 class, ')"),
        true
    );
    dt.type_into("#new-class", "horse");
    dt.click("#add");
    // Question 3: a known class, by its button; then undone and answered again.
    dt.wait_for("document.getElementById('question').textContent.startsWith('Question 3')");
    dt.click("#class-0");
    dt.wait_for("document.getElementById('stats').textContent.includes('3 increments')");
    dt.click("#undo");
    dt.wait_for("document.getElementById('stats').textContent.includes('2 increments')");
    assert_eq!(
        dt.eval("document.getElementById('learned').textContent"),
        "Took back the last answer."
    );
    dt.wait_for("document.getElementById('question').textContent.startsWith('Question 3')");
    dt.click("#class-0");
    dt.wait_for("document.getElementById('stats').textContent.includes('3 increments')");
    assert_eq!(
        dt.eval("document.getElementById('classes').textContent.includes('mug<b>')"),
        true
    );
    assert_eq!(dt.eval("document.querySelectorAll('#classes b').length"), 0);
    assert_eq!(
        dt.eval("document.getElementById('guess').textContent.startsWith('My guess: ')"),
        true
    );
    let png = dt.screenshot();
    let out = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("browser");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("ask-web.png"), &png).unwrap();
    assert!(png.starts_with(b"\x89PNG"));
    eprintln!("screenshot: {}", out.join("ask-web.png").display());

    drop(browser);
    drop(server);
    let s = curio_registry::LearnerState::load(&state).unwrap();
    assert_eq!(s.increments, 3);
    assert_eq!(
        s.class_names,
        vec!["mug<b>".to_string(), "horse".to_string()]
    );
    assert_eq!(s.memory.classes.len(), 2);
    assert_eq!(
        s.memory.classes[0].represented(),
        20,
        "two instances of 10 views as `mug<b>`"
    );
}

/// A browser opens several keep-alive connections at once and keeps them open. Every one of
/// them must be served while the others stay open: 24 connections, each sending one request
/// before any response is read, all answered within 20 s. (tiny_http's thread pool, used
/// before, could leave connections of such a burst unserved until another one closed.)
#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn a_burst_of_open_connections_is_served_at_once() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let Some(eth) = shared("data/eth80-128") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (cfg, feats) = setup(dir.path(), &eth);
    let state = dir.path().join("state.json");
    let (server, url) = start(&cfg, &feats, &state);
    let host = host_of(&url);
    let token = token_of(&url);
    let mut conns: Vec<TcpStream> = (0..24)
        .map(|_| TcpStream::connect(&host).unwrap())
        .collect();
    for s in &mut conns {
        write!(
            s,
            "GET /api/question?token={token} HTTP/1.1\r\nHost: {host}\r\n\r\n"
        )
        .unwrap();
    }
    let start = Instant::now();
    let mut served = 0;
    for s in &mut conns {
        // One 20 s deadline for all of them.
        let left = Duration::from_secs(20).saturating_sub(start.elapsed());
        s.set_read_timeout(Some(left.max(Duration::from_millis(1))))
            .unwrap();
        let mut reader = BufReader::new(&*s);
        let mut status = String::new();
        if reader.read_line(&mut status).is_err() {
            continue;
        }
        // Headers, then exactly Content-Length bytes: the connection stays open.
        let mut length = 0;
        loop {
            let mut line = String::new();
            if reader.read_line(&mut line).is_err() || line.trim().is_empty() {
                break;
            }
            if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                length = v.trim().parse().unwrap();
            }
        }
        let mut body = vec![0u8; length];
        if reader.read_exact(&mut body).is_err() {
            continue;
        }
        if status.starts_with("HTTP/1.1 200") && body.starts_with(b"{\"") {
            served += 1;
        }
    }
    let waited = start.elapsed();
    drop(server);
    assert_eq!(
        served, 24,
        "{served} of 24 open connections answered in {waited:?}"
    );
}
