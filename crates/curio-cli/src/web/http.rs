//! The HTTP side of `curio ask --web` and `curio label-studio`: hyper serves every connection concurrently on a
//! background thread and hands each request, body read and capped, to the one thread that owns
//! the session, which answers them in order. (tiny_http, used before, could leave a burst of
//! browser connections waiting on its thread pool until another connection closed: one image of
//! a question then never loaded.)

use std::convert::Infallible;
use std::net::SocketAddr;
use std::sync::mpsc;

use anyhow::{Context, Result};
use http_body_util::{BodyExt, Full};
use hyper::body::{Bytes, Incoming};
use hyper::server::conn::http1;
use hyper::service::service_fn;
pub use hyper::Method;
use hyper::{Request, Response};
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::sync::oneshot;

/// How long a client may take to send a request's headers.
const HEADER_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(10);
/// How long a request's body may take to arrive.
const BODY_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(30);
/// How long one connection is served at most (a browser opens another).
const CONNECTION_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(300);

/// One request for the session thread, with the way back to its connection.
pub struct Call {
    /// The request method.
    pub method: Method,
    /// Path and query, as sent.
    pub url: String,
    /// The `Authorization` header, when sent.
    pub authorization: Option<String>,
    /// The body, or `None` when it was larger than the cap or could not be read.
    pub body: Option<Vec<u8>>,
    reply: oneshot::Sender<Reply>,
}

struct Reply {
    code: u16,
    content_type: String,
    body: Vec<u8>,
}

impl Call {
    /// Answer the request (a connection that went away is not an error).
    pub fn respond(self, code: u16, content_type: &str, body: Vec<u8>) {
        let _ = self.reply.send(Reply {
            code,
            content_type: content_type.to_string(),
            body,
        });
    }
}

/// A listening server: requests arrive through [`Server::calls`].
pub struct Server {
    addr: SocketAddr,
    calls: mpsc::Receiver<Call>,
}

impl Server {
    /// Listen on `host:port` (port 0: any free port), bodies capped at `max_body` bytes.
    pub fn bind(host: &str, port: u16, max_body: usize) -> Result<Self> {
        let listener = std::net::TcpListener::bind((host, port))
            .with_context(|| format!("cannot listen on {host}:{port}"))?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_io()
            .enable_time()
            .build()
            .context("cannot start the HTTP runtime")?;
        let (tx, calls) = mpsc::channel();
        std::thread::spawn(move || runtime.block_on(accept(listener, tx, max_body)));
        Ok(Self { addr, calls })
    }

    /// Where it listens.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// The requests, in the order they were read.
    pub fn calls(&self) -> mpsc::Iter<'_, Call> {
        self.calls.iter()
    }
}

async fn accept(listener: std::net::TcpListener, tx: mpsc::Sender<Call>, max_body: usize) {
    let Ok(listener) = tokio::net::TcpListener::from_std(listener) else {
        return;
    };
    loop {
        let Ok((stream, _)) = listener.accept().await else {
            continue;
        };
        let tx = tx.clone();
        tokio::task::spawn(async move {
            let service = service_fn(move |req| handle(req, tx.clone(), max_body));
            // A client that sends its headers too slowly is dropped; so is an idle connection.
            let conn = http1::Builder::new()
                .timer(TokioTimer::new())
                .header_read_timeout(HEADER_TIMEOUT)
                .serve_connection(TokioIo::new(stream), service);
            let _ = tokio::time::timeout(CONNECTION_TIMEOUT, conn).await;
        });
    }
}

/// How much of a body over the cap is read (and dropped) so that the client, still sending,
/// gets the answer rather than a reset connection.
const DRAIN: usize = 64 * 1024 * 1024;

/// The body, or `None` when it is over `max` bytes (then up to [`DRAIN`] more are read and
/// dropped) or cannot be read.
async fn read_capped(mut body: Incoming, max: usize) -> Option<Vec<u8>> {
    let mut out = Vec::new();
    let mut seen = 0usize;
    while let Some(frame) = body.frame().await {
        let frame = frame.ok()?;
        if let Some(data) = frame.data_ref() {
            seen += data.len();
            if seen <= max {
                out.extend_from_slice(data);
            } else if seen > max + DRAIN {
                return None;
            }
        }
    }
    (seen <= max).then_some(out)
}

async fn handle(
    req: Request<Incoming>,
    tx: mpsc::Sender<Call>,
    max_body: usize,
) -> Result<Response<Full<Bytes>>, Infallible> {
    let (parts, body) = req.into_parts();
    let body = tokio::time::timeout(BODY_TIMEOUT, read_capped(body, max_body))
        .await
        .ok()
        .flatten();
    let url = parts
        .uri
        .path_and_query()
        .map_or_else(|| parts.uri.path().to_string(), |p| p.as_str().to_string());
    let authorization = parts
        .headers
        .get(hyper::header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    let (reply, answer) = oneshot::channel();
    let call = Call {
        method: parts.method,
        url,
        authorization,
        body,
        reply,
    };
    let reply = match tx.send(call) {
        Ok(()) => answer.await.ok(),
        Err(_) => None,
    }
    .unwrap_or_else(|| Reply {
        code: 503,
        content_type: "text/plain".into(),
        body: b"the server is stopping".to_vec(),
    });
    let response = Response::builder()
        .status(reply.code)
        .header("Content-Type", reply.content_type)
        .header("X-Content-Type-Options", "nosniff")
        // URLs carry the token: nothing is cached or sent on as a referrer.
        .header("Cache-Control", "no-store")
        .header("Referrer-Policy", "no-referrer")
        .body(Full::new(Bytes::from(reply.body)))
        .unwrap_or_else(|_| Response::new(Full::new(Bytes::from_static(b"bad response"))));
    Ok(response)
}
