//! `curio label-studio`: Curio as a Label Studio ML backend. Label Studio asks it for
//! predictions (`/predict`: the learner's guess, and a score that puts the task the strategy
//! would ask about first when the Data Manager sorts by prediction score) and delivers each
//! annotation to `/webhook`, where it is learned once and the state file written before the
//! answer. One thread owns the learner and answers requests in order ([`crate::web`]'s HTTP
//! server); HTTP basic auth (`BASIC_AUTH_USER`, `BASIC_AUTH_PASS`, as Label Studio's ML SDK
//! names them) guards every route but `/health`'s answer to a caller without it.

pub(crate) mod backend;

use std::path::{Path, PathBuf};

use anyhow::Result;
use curio_label_studio::{Event, ImageStore, Interface, ProtocolError, Task};
use serde_json::{json, Value};

use crate::web::http::{Call, Method, Server};
use backend::{Backend, Reject, Taken};

/// Largest request body read (a `/predict` of many tasks).
pub const MAX_BODY: usize = 8 * 1024 * 1024;

/// How `curio label-studio` serves.
pub struct LabelStudioOptions {
    /// Address to bind (127.0.0.1 unless told otherwise).
    pub bind: String,
    /// Port (0: any free port).
    pub port: u16,
    /// The learner state file (the same format as `curio ask`'s).
    pub state: PathBuf,
    /// Seed of a new state.
    pub seed: u64,
    /// Local image paths in tasks are read only under this folder.
    pub local_root: Option<PathBuf>,
}

/// `Basic base64(user:pass)` from `BASIC_AUTH_USER` and `BASIC_AUTH_PASS`, when both are set.
fn basic_auth() -> Result<Option<String>> {
    let get = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
    match (get("BASIC_AUTH_USER"), get("BASIC_AUTH_PASS")) {
        (Some(u), Some(p)) => {
            use base64::Engine;
            let token = base64::engine::general_purpose::STANDARD.encode(format!("{u}:{p}"));
            Ok(Some(format!("Basic {token}")))
        }
        (None, None) => Ok(None),
        _ => anyhow::bail!("set both BASIC_AUTH_USER and BASIC_AUTH_PASS, or neither"),
    }
}

/// Why the backend will not listen on `ip` as configured.
fn exposure_refusal(ip: std::net::IpAddr, auth: bool) -> Option<String> {
    (!ip.is_loopback() && !auth).then(|| {
        format!(
            "refusing to serve on {ip} without authentication: other hosts could teach the learner; set BASIC_AUTH_USER and BASIC_AUTH_PASS (and give them to Label Studio: the model's \"Basic Authentication\" and the webhook's Authorization header), or bind 127.0.0.1"
        )
    })
}

fn reply(req: Call, code: u16, v: Value) {
    req.respond(code, "application/json", v.to_string().into_bytes());
}

/// Serve until the process is stopped. Everything that can be refused is, before the
/// backbone is built or the port opened: the config, the address without authentication.
pub fn serve(
    cfg: &mut curio_eval::EvalConfig,
    cache: &Path,
    opts: &LabelStudioOptions,
    registry: &curio_registry::Registry,
) -> Result<()> {
    let auth = basic_auth()?;
    let ip: std::net::IpAddr = opts
        .bind
        .parse()
        .map_err(|_| anyhow::anyhow!("--bind {}: not an IP address", opts.bind))?;
    if let Some(m) = exposure_refusal(ip, auth.is_some()) {
        anyhow::bail!(m);
    }
    let store = ImageStore::from_env(opts.local_root.clone());
    let mut backend = Backend::open(cfg, cache, &opts.state, opts.seed, store, registry)?;
    let server = Server::bind(&opts.bind, opts.port, MAX_BODY)?;
    let addr = server.addr();
    if let Some(w) = crate::web::exposure_warning(addr.ip()) {
        eprintln!("{w}");
    }
    use std::io::Write;
    let mut out = std::io::stdout();
    writeln!(out, "curio label-studio: listening on http://{addr}")?;
    let _ = writeln!(
        out,
        "state file: {} (model version {})",
        opts.state.display(),
        backend.version()
    );
    let _ = out.flush();
    answer(&server, &mut backend, auth.as_deref());
    Ok(())
}

/// Answer `server`'s requests in order with `backend` until the server stops.
pub(crate) fn answer(server: &Server, backend: &mut Backend, auth: Option<&str>) {
    let mut ui: Option<Interface> = None;
    backend.warm();
    for req in server.calls() {
        handle(req, backend, &mut ui, auth);
        backend.warm();
    }
}

fn authorised(req: &Call, auth: Option<&str>) -> bool {
    let Some(want) = auth else { return true };
    use subtle::ConstantTimeEq;
    req.authorization
        .as_deref()
        .is_some_and(|got| bool::from(got.as_bytes().ct_eq(want.as_bytes())))
}

fn handle(mut req: Call, backend: &mut Backend, ui: &mut Option<Interface>, auth: Option<&str>) {
    let path = req.url.split('?').next().unwrap_or("").to_string();
    let method = req.method.clone();
    if method == Method::GET && (path == "/health" || path == "/") {
        return reply(
            req,
            200,
            json!({ "status": "UP", "model_class": "Curio", "model_version": backend.version() }),
        );
    }
    if !authorised(&req, auth) {
        return reply(
            req,
            401,
            json!({ "error": "wrong or missing HTTP basic auth (BASIC_AUTH_USER / BASIC_AUTH_PASS)" }),
        );
    }
    if method == Method::GET && path == "/versions" {
        return reply(req, 200, json!({ "versions": [backend.version()] }));
    }
    if method != Method::POST {
        return reply(
            req,
            404,
            json!({ "error": format!("no route {method} {path}") }),
        );
    }
    let Some(body) = req.body.take() else {
        return reply(
            req,
            413,
            json!({ "error": format!("request body over {MAX_BODY} bytes (or not read in time)") }),
        );
    };
    let body: Value = match serde_json::from_slice(&body) {
        Ok(v) => v,
        Err(e) => {
            return reply(
                req,
                400,
                json!({ "error": format!("the body is not JSON: {e}") }),
            )
        }
    };
    let answer = match path.as_str() {
        "/setup" => setup(&body, backend, ui),
        "/predict" => predict(&body, backend, ui),
        "/webhook" => webhook(&body, backend, ui),
        "/train" => Ok(json!({
            "status": "ok",
            "message": "Curio learns each annotation as it is submitted (the webhook); there is nothing to train",
        })),
        _ => {
            return reply(
                req,
                404,
                json!({ "error": format!("no route POST {path}") }),
            )
        }
    };
    match answer {
        Ok(v) => reply(req, 200, v),
        Err(e) => {
            let (code, message) = if let Some(r) = e.downcast_ref::<Reject>() {
                (r.status, r.message.clone())
            } else if let Some(p) = e.downcast_ref::<ProtocolError>() {
                let code = match p {
                    ProtocolError::Body(_) => 400,
                    _ => 422,
                };
                (code, p.to_string())
            } else {
                (500, format!("{e:#}"))
            };
            eprintln!("curio label-studio: {path}: {code}: {message}");
            reply(req, code, json!({ "error": message }))
        }
    }
}

/// The labeling config a request carries under `key`, else the last one seen.
fn interface(body: &Value, key: &str, ui: &mut Option<Interface>) -> Result<Interface> {
    let xml = body
        .get(key)
        .or_else(|| body.get("project").and_then(|p| p.get(key)))
        .and_then(Value::as_str);
    match (xml, ui.as_ref()) {
        (Some(xml), _) => {
            let parsed = Interface::parse(xml)?;
            *ui = Some(parsed.clone());
            Ok(parsed)
        }
        (None, Some(known)) => Ok(known.clone()),
        (None, None) => {
            Err(ProtocolError::Body(format!("no `{key}` (the project's labeling config)")).into())
        }
    }
}

fn setup(body: &Value, backend: &mut Backend, ui: &mut Option<Interface>) -> Result<Value> {
    interface(body, "schema", ui)?;
    let s = |k: &str| body.get(k).and_then(Value::as_str);
    backend
        .store
        .fill_from_setup(s("hostname"), s("access_token"));
    Ok(json!({ "model_version": backend.version() }))
}

fn predict(body: &Value, backend: &mut Backend, ui: &mut Option<Interface>) -> Result<Value> {
    let ui = interface(body, "label_config", ui)?;
    let tasks = body
        .get("tasks")
        .and_then(Value::as_array)
        .ok_or_else(|| ProtocolError::Body("no `tasks` list".into()))?;
    let tasks: Vec<Task> = tasks
        .iter()
        .map(|t| Task::parse(t, &ui))
        .collect::<Result<_, _>>()?;
    let ranked = backend.predict(&tasks)?;
    let version = backend.version().to_string();
    let results: Vec<Value> = ranked
        .iter()
        .map(|r| {
            let guess = r.guess.as_ref().map(|(n, p)| (n.as_str(), *p));
            curio_label_studio::prediction(&ui, guess, r.score, &version)
        })
        .collect();
    Ok(json!({ "results": results, "model_version": version }))
}

fn webhook(body: &Value, backend: &mut Backend, ui: &mut Option<Interface>) -> Result<Value> {
    // Other actions need no labeling config: they are answered before it is read.
    let (action, learns) = Event::action(body)?;
    if !learns {
        return Ok(json!({ "status": "ignored", "action": action }));
    }
    let ui = interface(body, "label_config", ui)?;
    let Event::Annotation { annotation, .. } = Event::parse(body, &ui)? else {
        unreachable!("an annotation action")
    };
    let taken = backend.annotate(&annotation)?;
    let (status, class, new) = match &taken {
        Taken::Learned { class, new } => ("learned", Some(class.clone()), *new),
        Taken::Skipped => ("skipped", None, false),
        Taken::Unchanged => ("unchanged", None, false),
    };
    eprintln!(
        "curio label-studio: annotation {} of task {}: {status}{}",
        annotation.id,
        annotation.task,
        class
            .as_deref()
            .map(|c| format!(" as `{c}`{}", if new { " (a new class)" } else { "" }))
            .unwrap_or_default()
    );
    Ok(json!({
        "status": status,
        "class": class,
        "new_class": new,
        "classes": backend.class_names(),
        "model_version": backend.version(),
    }))
}

#[cfg(test)]
mod tests {
    #[test]
    fn an_address_other_hosts_reach_needs_authentication() {
        let any = "0.0.0.0".parse().unwrap();
        assert!(super::exposure_refusal(any, false)
            .unwrap()
            .contains("BASIC_AUTH_USER"));
        assert!(super::exposure_refusal(any, true).is_none());
        assert!(super::exposure_refusal("127.0.0.1".parse().unwrap(), false).is_none());
    }
}
