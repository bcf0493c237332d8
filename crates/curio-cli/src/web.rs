//! `curio ask --web`: the robot's question in a local web page. Connections are served
//! concurrently ([`http`]), and one thread answers every request in order: the page, the
//! question, the images of the data set and the answers; every answer is learned and the state
//! file written before the next question exists.
//!
//! Safety: only the images of the prepared data set are served, by (instance, image) index and
//! only when the file, with symlinks resolved, lies under the data set root; request bodies are
//! capped; every API call needs the random token printed in the page's URL; the page builds its
//! content with `textContent`, so class names are never parsed as HTML.

mod http;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::json;

use crate::session::{Refused, Session};
use http::{Call, Method, Server};

/// The page, with its script and style, shipped in the binary.
const PAGE: &str = include_str!("web/page.html");
/// Largest request body read.
pub const MAX_BODY: usize = 16 * 1024;

/// Where the server listens and what it serves.
pub struct WebOptions {
    /// Address to bind (127.0.0.1 unless told otherwise).
    pub bind: String,
    /// Port (0: any free port).
    pub port: u16,
    /// Data set root: only images under it are served.
    pub root: PathBuf,
}

/// A random 128-bit token, hex.
fn token() -> String {
    let bytes: [u8; 16] = rand::random();
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn json_reply(req: Call, code: u16, v: serde_json::Value) {
    req.respond(code, "application/json", v.to_string().into_bytes());
}

fn not_found(req: Call) {
    req.respond(404, "text/plain", b"not found".to_vec());
}

/// `?token=...` of a URL.
fn query_token(url: &str) -> Option<&str> {
    url.split_once('?')?
        .1
        .split('&')
        .find_map(|kv| kv.strip_prefix("token="))
}

/// The file of image `k` of instance `i`, if it is a file under `root` (symlinks resolved).
fn image_file(prep: &curio_eval::Prepared, root: &Path, i: usize, k: usize) -> Option<PathBuf> {
    let src = prep.sources.get(i)?.get(k)?;
    let real = std::fs::canonicalize(src).ok()?;
    (real.starts_with(root) && real.is_file()).then_some(real)
}

/// Serve until the process is stopped.
pub fn serve(
    session: &mut Session<'_>,
    prep: &curio_eval::Prepared,
    opts: &WebOptions,
) -> Result<()> {
    let root = std::fs::canonicalize(&opts.root)
        .with_context(|| format!("{}: the data set root", opts.root.display()))?;
    let server = Server::bind(&opts.bind, opts.port, MAX_BODY)?;
    let addr = server.addr();
    let token = token();
    use std::io::Write;
    let mut out = std::io::stdout();
    writeln!(out, "curio ask: open http://{addr}/?token={token}")?;
    // Later lines are best effort: the server keeps serving if its output goes away.
    let _ = writeln!(out, "state file: {}", session.path().display());
    let _ = out.flush();
    for req in server.calls() {
        let url = req.url.clone();
        let path = url.split('?').next().unwrap_or("").to_string();
        let authorised = query_token(&url) == Some(token.as_str());
        match (req.method.clone(), path.as_str()) {
            (Method::GET, "/") => {
                req.respond(200, "text/html; charset=utf-8", PAGE.as_bytes().to_vec())
            }
            _ if !authorised => {
                req.respond(403, "text/plain", b"a valid token is required".to_vec())
            }
            (Method::GET, "/api/question") => match state_json(session) {
                Ok(v) => json_reply(req, 200, v),
                Err(e) => json_reply(req, 500, json!({ "error": e.to_string() })),
            },
            (Method::POST, "/api/answer") => answer(session, req),
            (Method::GET, p) if p.starts_with("/image/") => {
                let parts: Vec<&str> = p["/image/".len()..].split('/').collect();
                let file = match parts.as_slice() {
                    [i, k] => match (i.parse::<usize>(), k.parse::<usize>()) {
                        (Ok(i), Ok(k)) => image_file(prep, &root, i, k),
                        _ => None,
                    },
                    _ => None,
                };
                match file.and_then(|f| std::fs::read(&f).ok().map(|b| (f, b))) {
                    Some((f, bytes)) => {
                        let kind = match f.extension().and_then(|e| e.to_str()) {
                            Some("png") | Some("PNG") => "image/png",
                            _ => "image/jpeg",
                        };
                        req.respond(200, kind, bytes)
                    }
                    None => not_found(req),
                }
            }
            _ => not_found(req),
        }
    }
    Ok(())
}

/// The open question and the learner's progress, as the page shows them.
fn state_json(session: &mut Session<'_>) -> Result<serde_json::Value> {
    let q = session.question()?;
    let p = session.progress()?;
    Ok(json!({
        "question": q.map(|q| json!({
            "id": q.id,
            "instance": q.instance,
            "images": (0..q.images.len()).map(|k| format!("/image/{}/{k}", q.instance)).collect::<Vec<_>>(),
            "guess": q.guess.as_ref().map(|(n, _)| n),
            "probability": q.guess.as_ref().map(|(_, p)| p),
            "random": q.fallback,
        })),
        "classes": session.class_names(),
        "progress": {
            "classes": p.classes,
            "clusters": p.clusters,
            "increments": p.increments,
            "accuracy": p.accuracy,
        },
    }))
}

fn answer(session: &mut Session<'_>, mut req: Call) {
    // Bodies over the cap arrive as `None`.
    let Some(body) = req.body.take() else {
        return req.respond(413, "text/plain", b"request body too large".to_vec());
    };
    let Ok(v) = serde_json::from_slice::<serde_json::Value>(&body) else {
        return json_reply(req, 400, json!({ "error": "the body is not JSON" }));
    };
    let Some(id) = v.get("question").and_then(|q| q.as_u64()) else {
        return json_reply(req, 400, json!({ "error": "no question id" }));
    };
    let class = v.get("class").and_then(|c| c.as_str()).map(str::trim);
    let class = class.filter(|c| !c.is_empty());
    if class.is_some_and(|c| c.chars().count() > 100) {
        return json_reply(
            req,
            400,
            json!({ "error": "a class name is at most 100 characters" }),
        );
    }
    match session.answer(id, class) {
        Ok(new) => match state_json(session) {
            Ok(mut s) => {
                s["learned"] = json!({ "class": class, "new": new });
                json_reply(req, 200, s)
            }
            Err(e) => json_reply(req, 500, json!({ "error": e.to_string() })),
        },
        Err(e) if e.downcast_ref::<Refused>().is_some() => {
            json_reply(req, 409, json!({ "error": e.to_string() }))
        }
        Err(e) => json_reply(req, 500, json!({ "error": e.to_string() })),
    }
}
