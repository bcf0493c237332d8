//! `curio ask --web`: the robot's question in a local web page. Connections are served
//! concurrently ([`http`]), and one thread answers every request in order: the page, the
//! question, the images of the data set and the answers; every answer is learned and the state
//! file written before the next question exists.
//!
//! Safety: only the open question's images are served, by (question id, image) position, and
//! only when the file, with symlinks resolved, lies under the data set root; request bodies are
//! capped and slow requests dropped; every API call needs the random token printed in the
//! page's URL (compared in constant time); nothing is cached; binding an address other hosts can
//! reach prints a warning (the page is plain HTTP); the page builds its content with
//! `textContent`, so class names are never parsed as HTML.

pub(crate) mod http;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::json;

use crate::session::{QuestionImages, Refused, Session};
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

/// The warning for an address other hosts can reach: the page is plain HTTP.
pub(crate) fn exposure_warning(ip: std::net::IpAddr) -> Option<String> {
    (!ip.is_loopback()).then(|| {
        format!(
            "warning: serving on {ip} over plain HTTP: other hosts can reach the page, and the token in its URL and every answer cross the network unencrypted; bind 127.0.0.1 (the default) and forward the port over SSH instead"
        )
    })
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

/// Serve until the process is stopped.
pub fn serve(session: &mut Session<'_>, opts: &WebOptions) -> Result<()> {
    let root = std::fs::canonicalize(&opts.root)
        .with_context(|| format!("{}: the data set root", opts.root.display()))?;
    let server = Server::bind(&opts.bind, opts.port, MAX_BODY)?;
    let addr = server.addr();
    if let Some(w) = exposure_warning(addr.ip()) {
        eprintln!("{w}");
    }
    let token = token();
    use std::io::Write;
    let mut out = std::io::stdout();
    writeln!(out, "curio ask: open http://{addr}/?token={token}")?;
    // Later lines are best effort: the server keeps serving if its output goes away.
    let _ = writeln!(out, "state file: {}", session.path().display());
    let _ = out.flush();
    let mut calls = server.calls();
    // An API call that came while the draws were being made.
    let mut next: Option<Api> = None;
    loop {
        let api = match next.take() {
            Some(api) => api,
            None => {
                let Some(req) = calls.next() else { break };
                let Some(api) = serve_shown(req, &session.shown(), &root, &token) else {
                    continue;
                };
                api
            }
        };
        match api {
            Api::Question(req) => match state_json(session) {
                Ok(v) => json_reply(req, 200, v),
                Err(e) => json_reply(req, 500, json!({ "error": e.to_string() })),
            },
            Api::Answer(req) => answer(session, req),
            Api::Undo(req) => match session
                .undo()
                .and_then(|done| Ok((done, state_json(session)?)))
            {
                Ok((true, s)) => json_reply(req, 200, s),
                Ok((false, _)) => json_reply(
                    req,
                    409,
                    json!({ "error": "nothing to take back in this session" }),
                ),
                Err(e) => json_reply(req, 500, json!({ "error": e.to_string() })),
            },
        }
        // While the person looks at the question, its answer's pseudo-exemplars are drawn; the
        // page and the question's images are served meanwhile, and the next call that needs the
        // learner waits for the draws.
        if let Some(id) = session.awaiting_draws() {
            next = session.draw_ahead_while(id, |shown| {
                calls
                    .by_ref()
                    .find_map(|req| serve_shown(req, shown, &root, &token))
            });
        }
    }
    Ok(())
}

/// An authorised call that needs the learner.
enum Api {
    /// `GET /api/question`.
    Question(Call),
    /// `POST /api/answer`.
    Answer(Call),
    /// `POST /api/undo`: take back the last answer.
    Undo(Call),
}

/// Answer what needs no learner: the page, a call without the token, an image of the open
/// question, an unknown path. The authorised API calls are given back.
fn serve_shown(req: Call, shown: &QuestionImages<'_>, root: &Path, token: &str) -> Option<Api> {
    let url = req.url.clone();
    let path = url.split('?').next().unwrap_or("");
    let authorised = query_token(&url).is_some_and(|t| {
        use subtle::ConstantTimeEq;
        bool::from(t.as_bytes().ct_eq(token.as_bytes()))
    });
    match (req.method.clone(), path) {
        (Method::GET, "/") => {
            req.respond(200, "text/html; charset=utf-8", PAGE.as_bytes().to_vec())
        }
        _ if !authorised => req.respond(403, "text/plain", b"a valid token is required".to_vec()),
        (Method::GET, "/api/question") => return Some(Api::Question(req)),
        (Method::POST, "/api/answer") => return Some(Api::Answer(req)),
        (Method::POST, "/api/undo") => return Some(Api::Undo(req)),
        (Method::GET, p) if p.starts_with("/image/") => {
            // Only the open question's images, by question id: nothing else is browsable.
            let parts: Vec<&str> = p["/image/".len()..].split('/').collect();
            let image = match parts.as_slice() {
                [q, k] => match (q.parse::<u64>(), k.parse::<usize>()) {
                    (Ok(q), Ok(k)) => shown.open_image(q, k, root),
                    _ => None,
                },
                _ => None,
            };
            match image {
                Some((bytes, ext)) => req.respond(
                    200,
                    if ext == "png" {
                        "image/png"
                    } else {
                        "image/jpeg"
                    },
                    bytes,
                ),
                None => not_found(req),
            }
        }
        _ => not_found(req),
    }
    None
}

/// The open question and the learner's progress, as the page shows them.
fn state_json(session: &mut Session<'_>) -> Result<serde_json::Value> {
    let q = session.question()?;
    let p = session.progress()?;
    Ok(json!({
        "question": q.map(|q| json!({
            "id": q.id,
            "images": (0..q.images.len()).map(|k| format!("/image/{}/{k}", q.id)).collect::<Vec<_>>(),
            "guess": q.guess.as_ref().map(|(n, _)| n),
            "probability": q.guess.as_ref().map(|(_, p)| p),
            "guess_text": q.guess_text(),
            "random": q.fallback,
            "random_reason": q.random_reason(),
        })),
        "classes": session.class_names(),
        "progress": {
            "classes": p.classes,
            "clusters": p.clusters,
            "increments": p.increments,
            "accuracy": p.accuracy,
            "summary": p.summary(),
        },
        "can_undo": session.can_undo(),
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
    let start = std::time::Instant::now();
    match session.answer(id, class) {
        Ok(new) => match state_json(session) {
            Ok(mut s) => {
                // How long learning and saving took, and whether the pseudo-exemplars had been
                // drawn while the person answered.
                let ahead = class.is_some() && session.last_increment_times().drawn_ahead;
                s["learned"] = json!({
                    "class": class,
                    "new": new,
                    "seconds": start.elapsed().as_secs_f64(),
                    "drawn_ahead": ahead,
                });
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

#[cfg(test)]
mod tests {
    #[test]
    fn an_address_other_hosts_reach_is_warned_of() {
        let w = super::exposure_warning("0.0.0.0".parse().unwrap()).unwrap();
        assert!(w.contains("0.0.0.0") && w.contains("plain HTTP"), "{w}");
        assert!(super::exposure_warning("127.0.0.1".parse().unwrap()).is_none());
        assert!(super::exposure_warning("::1".parse().unwrap()).is_none());
    }
}
