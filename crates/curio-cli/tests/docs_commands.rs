//! Every shell command that README.md and docs/*.md show, taken from their ```sh / ```bash
//! blocks. Each `curio` (or `cargo run -p curio-cli --`, or `cargo xtask`) command is parsed by
//! the command line as written; those that can run here are run with this build's `curio`, in a
//! folder of their own that holds shrunk copies of the shipped configs (one seed, three
//! increments) and where the documented paths (`/path/to/eth80-128`, `/shared/curio/…`,
//! `cat.png`, …) are put in by the test. A server is started, answers one request and is
//! stopped. A command that can run nowhere here is named below with the test that runs it in
//! its place; a documented command that fits none of these fails the test, so the docs cannot
//! drift from the command line again.

use std::io::BufRead;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use clap::Parser;

mod common;
use common::{cache_with_weights, repo};

/// One command as a document shows it.
#[derive(Debug, Clone)]
struct Shown {
    file: String,
    line: usize,
    text: String,
}

/// The shell commands of the fenced sh/bash blocks of README.md and docs/*.md, continuation
/// lines joined, comments and output lines (`# …`) left out.
fn shown() -> Vec<Shown> {
    let mut files = vec![repo().join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(repo().join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    files.extend(docs);
    let mut out = Vec::new();
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        let name = f.strip_prefix(repo()).unwrap().display().to_string();
        let mut in_shell = false;
        let mut pending: Option<(usize, String)> = None;
        for (i, line) in text.lines().enumerate() {
            let t = line.trim();
            if let Some(lang) = t.strip_prefix("```") {
                in_shell = !in_shell && matches!(lang, "sh" | "bash" | "shell" | "console");
                continue;
            }
            if !in_shell {
                continue;
            }
            let (start, mut cmd) = match pending.take() {
                Some((s, c)) => (s, format!("{c} {t}")),
                None => (i + 1, t.to_string()),
            };
            if let Some(c) = cmd.strip_suffix('\\') {
                pending = Some((start, c.trim_end().to_string()));
                continue;
            }
            if let Some(at) = comment_at(&cmd) {
                cmd.truncate(at);
            }
            let cmd = cmd.trim().to_string();
            if !cmd.is_empty() {
                out.push(Shown {
                    file: name.clone(),
                    line: start,
                    text: cmd,
                });
            }
        }
    }
    out
}

/// Where a `#` comment starts (outside quotes, at a word's start).
fn comment_at(s: &str) -> Option<usize> {
    let mut quote = None;
    let mut prev = ' ';
    for (i, c) in s.char_indices() {
        match (quote, c) {
            (None, '"' | '\'') => quote = Some(c),
            (Some(q), c) if c == q => quote = None,
            (None, '#') if prev.is_whitespace() => return Some(i),
            _ => {}
        }
        prev = c;
    }
    None
}

/// Words, as the shell splits them (quotes kept together, then removed).
fn words(s: &str) -> Vec<String> {
    let (mut out, mut cur, mut quote, mut any) = (Vec::new(), String::new(), None, false);
    for c in s.chars() {
        match (quote, c) {
            (None, '"' | '\'') => {
                quote = Some(c);
                any = true;
            }
            (Some(q), c) if c == q => quote = None,
            (None, c) if c.is_whitespace() => {
                if any {
                    out.push(std::mem::take(&mut cur));
                    any = false;
                }
            }
            (_, c) => {
                cur.push(c);
                any = true;
            }
        }
    }
    if any {
        out.push(cur);
    }
    out
}

/// What the test does with a command.
#[derive(Debug)]
enum Plan {
    /// The `curio` arguments: parsed, then run.
    Run(Vec<String>),
    /// Parsed, then started as a server, asked one thing and stopped.
    Serve(Vec<String>),
    /// Parsed only, for this reason.
    Parse(Vec<String>, &'static str),
    /// Not a `curio` command; run in its place by the test named.
    Elsewhere(&'static str),
}

/// The `curio` arguments of a command, if it is one: `cargo run --release -p curio-cli --
/// ARGS`, `cargo xtask ARGS` (the same commands but `main`) or `curio ARGS`; environment
/// assignments before it are dropped.
fn curio_args(text: &str) -> Option<Vec<String>> {
    let w: Vec<String> = words(text)
        .into_iter()
        .skip_while(|w| w.contains('=') && !w.starts_with('-'))
        .collect();
    let w: Vec<&str> = w.iter().map(String::as_str).collect();
    let rest: &[&str] = match w.as_slice() {
        ["cargo", "run", "--release", "-p", "curio-cli", "--", rest @ ..] => rest,
        ["cargo", "xtask", rest @ ..] if rest.first() != Some(&"main") => rest,
        ["curio", rest @ ..] => rest,
        _ => return None,
    };
    Some(rest.iter().map(|s| s.to_string()).collect())
}

fn plan(text: &str) -> Plan {
    if text.starts_with("cargo xtask main") {
        return Plan::Elsewhere("the main job itself (20 seeds on Fashion-MNIST, hours on 2 cores): its config is built by curio-eval's config tests and its steps are the eval runs here");
    }
    if text == "cargo test --release --workspace" {
        return Plan::Elsewhere("the test command itself (.ci/run runs it)");
    }
    if text.starts_with("pip install ./crates/curio-py") {
        return Plan::Elsewhere("tests/python.rs installs the package exactly so");
    }
    if text.starts_with("cargo new") || text.starts_with("cp /path/to/curio/Cargo.lock") {
        return Plan::Elsewhere(
            "tests/third_party.rs builds examples/third-party, made this way, with Curio's Cargo.lock",
        );
    }
    if text.starts_with("target/release/nearest-mean") {
        return Plan::Elsewhere(
            "tests/third_party.rs runs the third party's binary with these commands",
        );
    }
    if text.starts_with("bash /shared/curio/") {
        return Plan::Elsewhere(
            "needs a Slurm cluster: tests/slurm.rs submits a plan to a real Slurm",
        );
    }
    if text.starts_with("python3 -m venv ls-venv") || text.contains("label-studio start") {
        return Plan::Elsewhere("tests/label_studio.rs installs and starts Label Studio 1.23.2 so");
    }
    let Some(args) = curio_args(text) else {
        panic!("a documented command the test does not know: `{text}`");
    };
    match args.first().map(String::as_str) {
        Some("bench") => Plan::Parse(args, "a benchmark (minutes; its figures are in docs/performance.md)"),
        Some("merge") => Plan::Parse(args, "needs the runs the cluster's tasks write (tests/slurm.rs)"),
        Some("weights") => Plan::Parse(args, "fetches from PyPI with pip; curio-weights' tests fetch from an index on 127.0.0.1"),
        Some("eval") if args.iter().any(|a| a.contains("core50")) => Plan::Parse(args, "the full CORe50 is not here: tests/core50_protocol.rs runs the loader on a tree built from the real inventory"),
        Some("label-studio") => Plan::Serve(args),
        Some("ask") if args.iter().any(|a| a == "--web") => Plan::Serve(args),
        _ => Plan::Run(args),
    }
}

/// `cmd` with `a|b|c` alternatives expanded into one command each.
fn expand(args: &[String]) -> Vec<Vec<String>> {
    match args.iter().position(|a| a.contains('|')) {
        None => vec![args.to_vec()],
        Some(i) => args[i]
            .split('|')
            .flat_map(|alt| {
                let mut a = args.to_vec();
                a[i] = alt.to_string();
                expand(&a)
            })
            .collect(),
    }
}

/// The documented paths, as the test provides them.
struct Place {
    work: PathBuf,
    eth: PathBuf,
    mnist: PathBuf,
}

impl Place {
    fn arg(&self, a: &str) -> String {
        let eth = self.eth.display().to_string();
        let mnist = self.mnist.display().to_string();
        let slurm = self.work.join("slurm").display().to_string();
        for (from, to) in [
            ("/path/to/eth80-128", eth.as_str()),
            ("/data/eth80-128", eth.as_str()),
            ("../shared/data/eth80-128", eth.as_str()),
            ("/path/to/mnist", mnist.as_str()),
            ("../shared/data/mnist", mnist.as_str()),
            ("/shared/curio", slurm.as_str()),
        ] {
            if let Some(rest) = a.strip_prefix(from) {
                return format!("{to}{rest}");
            }
        }
        a.to_string()
    }
}

/// A shipped config made small: one seed, three increments (a sweep's own seed lists too).
fn shrink(text: &str) -> String {
    text.lines()
        .map(|l| {
            let t = l.trim_start();
            if t.starts_with("seeds =") {
                "seeds = [0]".to_string()
            } else if t.starts_with("\"protocol.seeds\"") {
                "\"protocol.seeds\" = [[0]]".to_string()
            } else if t.starts_with("increments =") {
                "increments = 3".to_string()
            } else if t.starts_with("report_first =") {
                "report_first = 3".to_string()
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn curio(place: &Place) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_curio"));
    c.current_dir(&place.work)
        .arg("--cache-dir")
        .arg(place.work.join("cache"))
        // `classify` asks pip for ImageNet's names: refused at once here, so it says so and
        // classifies with indices.
        .env("PIP_INDEX_URL", "http://127.0.0.1:9/simple")
        .env("PIP_RETRIES", "0");
    c
}

/// Run `args`; stdin gets `answers`.
fn run(place: &Place, args: &[String], what: &str) {
    let mut child = curio(place)
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    {
        use std::io::Write;
        let mut stdin = child.stdin.take().unwrap();
        // `ask` in the terminal: two answers, then the end of input.
        let _ = stdin.write_all(b"apple\ncup\n");
    }
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{what}\n`curio {}` failed:\n{}\n{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Start the server `args`, wait (bounded) for the line with its address, ask it for `/` or
/// `/health`, stop it by its pid.
fn serve(place: &Place, args: &[String], what: &str) {
    let mut cmd = curio(place);
    cmd.args(args).stdout(Stdio::piped()).stderr(Stdio::piped());
    if args[0] == "label-studio" {
        for (k, v) in [
            ("BASIC_AUTH_USER", "curio"),
            ("BASIC_AUTH_PASS", "PASS2"),
            ("LABEL_STUDIO_URL", "http://127.0.0.1:8080"),
            ("LABEL_STUDIO_API_KEY", "TOKEN"),
        ] {
            cmd.env(k, v);
        }
    }
    let mut child = cmd.spawn().unwrap();
    let stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in stdout.lines().map_while(Result::ok) {
            if let Some(at) = line.find("http://") {
                let _ = tx.send(line[at..].to_string());
                return;
            }
        }
    });
    let url = rx.recv_timeout(Duration::from_secs(300));
    let url = match url {
        Ok(u) => u,
        Err(_) => {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!(
                "{what}\n`curio {}` printed no address within 300 s:\n{}",
                args.join(" "),
                String::from_utf8_lossy(&out.stderr)
            );
        }
    };
    let (path, want) = match args[0].as_str() {
        "label-studio" => ("/health".to_string(), 200),
        _ => ("/".to_string(), 200),
    };
    let (code, _) = common::http(&url, "GET", &path, b"");
    let _ = child.kill();
    let _ = child.wait();
    assert_eq!(
        code,
        want,
        "{what}: GET {path} of `curio {}`",
        args.join(" ")
    );
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn every_documented_command_parses_and_those_that_can_run_here_run() {
    let Some(eth_all) = curio_testkit::system::shared("data/eth80-128") else {
        return;
    };
    let Some(mnist) = curio_testkit::system::shared("data/mnist") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let work = dir.path().to_path_buf();
    // ETH-80, small: 3 classes x 2 objects, every view.
    let eth = work.join("eth80-128");
    common::eth80_subset(&eth_all, &eth, &["apple", "cup", "horse"], 2);
    let place = Place { work, eth, mnist };
    let work = &place.work;
    for b in ["efficientnet-lite0", "mobilenet-v2"] {
        cache_with_weights(&work.join("cache"), b);
    }
    std::fs::create_dir_all(work.join("configs")).unwrap();
    for e in std::fs::read_dir(repo().join("configs")).unwrap() {
        let p = e.unwrap().path();
        let text = std::fs::read_to_string(&p).unwrap();
        std::fs::write(
            work.join("configs").join(p.file_name().unwrap()),
            shrink(&text),
        )
        .unwrap();
    }
    // The images and files the documents name.
    let view = curio_data::image_files(
        &std::fs::read_dir(place.eth.join("cup"))
            .unwrap()
            .next()
            .unwrap()
            .unwrap()
            .path(),
    )
    .unwrap();
    for (name, k) in [("cat.png", 0), ("photo1.png", 1), ("photo2.png", 2)] {
        std::fs::copy(&view[k], work.join(name)).unwrap();
    }
    let eth = place.eth.display().to_string();
    let s = |v: &str| v.to_string();
    for out in ["runs/before", "runs/after"] {
        run(
            &place,
            &[
                s("eval"),
                s("--config"),
                s("configs/eth80.toml"),
                s("--root"),
                eth.clone(),
                s("--out"),
                s(out),
            ],
            "setup: the evaluations `compare` compares",
        );
    }
    std::fs::write(
        work.join("mine.toml"),
        std::fs::read_to_string(work.join("configs/eth80.toml"))
            .unwrap()
            .replace("root = \"data/eth80-128\"", &format!("root = \"{eth}\"")),
    )
    .unwrap();
    run(
        &place,
        &[
            s("extract"),
            s("--config"),
            s("mine.toml"),
            s("--out"),
            s("mine.safetensors"),
        ],
        "setup: the feature file of docs/backbones.md",
    );

    let commands = shown();
    assert!(commands.len() > 30, "{commands:?}");
    let (mut ran, mut served, mut parsed, mut elsewhere) = (0, 0, 0, 0);
    let started = Instant::now();
    for c in &commands {
        let what = format!("{}:{}: `{}`", c.file, c.line, c.text);
        let p = plan(&c.text);
        let args = match &p {
            Plan::Run(a) | Plan::Serve(a) | Plan::Parse(a, _) => a.clone(),
            Plan::Elsewhere(why) => {
                eprintln!("{what}: not run here: {why}");
                elsewhere += 1;
                continue;
            }
        };
        for args in expand(&args) {
            let args: Vec<String> = args.iter().map(|a| place.arg(a)).collect();
            let argv = std::iter::once("curio".to_string()).chain(args.iter().cloned());
            if let Err(e) = curio_cli::cli::Cli::try_parse_from(argv) {
                panic!("{what}: the command line refuses it as written:\n{e}");
            }
            match &p {
                Plan::Run(_) => {
                    run(&place, &args, &what);
                    ran += 1;
                }
                Plan::Serve(_) => {
                    serve(&place, &args, &what);
                    served += 1;
                }
                Plan::Parse(_, why) => {
                    eprintln!("{what}: parsed, not run: {why}");
                    parsed += 1;
                }
                Plan::Elsewhere(_) => unreachable!(),
            }
        }
    }
    eprintln!(
        "{} documented commands: {ran} run, {served} servers started, {parsed} parsed only, {elsewhere} run by other tests ({:.0} s)",
        commands.len(),
        started.elapsed().as_secs_f64()
    );
    assert!(ran >= 15 && served >= 3, "{ran} run, {served} served");
}

#[test]
fn commands_are_read_as_the_shell_reads_them() {
    assert_eq!(
        words(r#"FOO=1 cargo xtask eval --config "a b.toml" 'x'"#),
        ["FOO=1", "cargo", "xtask", "eval", "--config", "a b.toml", "x"]
    );
    assert_eq!(comment_at("curio list   # every kind"), Some(13));
    assert_eq!(comment_at("echo 'a # b'"), None);
    assert_eq!(
        curio_args(
            "BASIC_AUTH_USER=curio cargo run --release -p curio-cli -- label-studio --port 9090"
        ),
        Some(vec![
            "label-studio".to_string(),
            "--port".into(),
            "9090".into()
        ])
    );
    assert_eq!(curio_args("cargo xtask main"), None);
    assert_eq!(
        expand(&["bench".into(), "learner|extract".into()]),
        [
            vec!["bench".to_string(), "learner".into()],
            vec!["bench".into(), "extract".into()]
        ]
    );
    // An unknown command is refused, naming it.
    let e = std::panic::catch_unwind(|| plan("make install")).unwrap_err();
    assert!(e.downcast_ref::<String>().unwrap().contains("make install"));
}
