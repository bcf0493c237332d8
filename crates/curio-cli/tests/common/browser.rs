//! A real headless Chromium (Debian's, installed with apt-get when missing), driven over its
//! DevTools protocol.

use std::io::{BufRead, BufReader};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A browser the test started: killed by its pid and reaped when dropped, also on panic.
pub struct Browser(Child);

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Debian's chromium, installed with apt-get when missing.
pub fn chromium() -> PathBuf {
    curio_testkit::system::apt_install(&["chromium"], &["chromium"]).remove(0)
}

/// Chromium opening `url` headless (its profile under `dir`), and its page's DevTools.
pub fn launch(url: &str, dir: &Path) -> (Browser, DevTools) {
    let profile = dir.join("chromium-profile");
    let mut browser = Browser(
        Command::new(chromium())
            .args([
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu",
                "--no-first-run",
                "--remote-debugging-address=127.0.0.1",
                "--remote-debugging-port=0",
                "--window-size=1100,900",
            ])
            .arg(format!("--user-data-dir={}", profile.display()))
            .arg(url)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("chromium starts"),
    );
    // It says where DevTools listen; wait for that line at most 30 s.
    let (tx, rx) = std::sync::mpsc::channel();
    let stderr = browser.0.stderr.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if let Some(ws) = line.split("DevTools listening on ").nth(1) {
                let _ = tx.send(ws.trim().to_string());
            }
        }
    });
    let Ok(browser_ws) = rx.recv_timeout(Duration::from_secs(30)) else {
        panic!("chromium did not start its DevTools server within 30 s");
    };
    let port = browser_ws
        .split(':')
        .nth(2)
        .unwrap()
        .split('/')
        .next()
        .unwrap()
        .to_string();
    let (_, list) = super::http(
        &format!("http://127.0.0.1:{port}"),
        "GET",
        "/json/list",
        b"",
    );
    let targets: serde_json::Value = serde_json::from_str(&list).unwrap();
    let page_ws = targets
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["type"] == "page")
        .and_then(|t| t["webSocketDebuggerUrl"].as_str())
        .unwrap()
        .to_string();
    let (ws, _) = tungstenite::connect(page_ws.as_str()).unwrap();
    (browser, DevTools { ws, next: 0 })
}

/// Chromium's DevTools over a WebSocket.
pub struct DevTools {
    ws: tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>,
    next: u64,
}

impl DevTools {
    pub fn call(&mut self, method: &str, params: serde_json::Value) -> serde_json::Value {
        self.next += 1;
        let id = self.next;
        let msg = serde_json::json!({ "id": id, "method": method, "params": params });
        self.ws
            .send(tungstenite::Message::text(msg.to_string()))
            .unwrap();
        loop {
            let m = self.ws.read().unwrap();
            if let Ok(text) = m.to_text() {
                let v: serde_json::Value = serde_json::from_str(text).unwrap_or_default();
                if v["id"] == id {
                    assert!(v.get("error").is_none(), "{method}: {v}");
                    return v["result"].clone();
                }
            }
        }
    }

    pub fn eval(&mut self, js: &str) -> serde_json::Value {
        let r = self.call(
            "Runtime.evaluate",
            serde_json::json!({ "expression": js, "returnByValue": true }),
        );
        r["result"]["value"].clone()
    }

    /// Wait (at most 30 s) until `js` is true; on timeout, say what the page shows.
    pub fn wait_for(&mut self, js: &str) {
        let start = Instant::now();
        while self.eval(js) != serde_json::Value::Bool(true) {
            if start.elapsed() >= Duration::from_secs(30) {
                let page = self
                    .eval("document.body ? document.body.innerText.slice(0, 600) : document.title");
                panic!("timed out after 30 s waiting for {js}; the page shows {page}");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// A real mouse click at the centre of the element `selector`.
    pub fn click(&mut self, selector: &str) {
        let r = self.eval(&format!(
            "(() => {{ const b = document.querySelector({selector:?}).getBoundingClientRect(); return [b.x + b.width / 2, b.y + b.height / 2]; }})()"
        ));
        let (x, y) = (r[0].as_f64().unwrap(), r[1].as_f64().unwrap());
        for kind in ["mousePressed", "mouseReleased"] {
            self.call(
                "Input.dispatchMouseEvent",
                serde_json::json!({ "type": kind, "x": x, "y": y, "button": "left", "clickCount": 1 }),
            );
        }
    }

    /// The page as a PNG.
    pub fn screenshot(&mut self) -> Vec<u8> {
        let shot = self.call(
            "Page.captureScreenshot",
            serde_json::json!({ "format": "png" }),
        );
        let png = base64::Engine::decode(
            &base64::engine::general_purpose::STANDARD,
            shot["data"].as_str().unwrap(),
        )
        .unwrap();
        assert!(png.starts_with(b"\x89PNG"));
        png
    }

    /// Load `url` in the page.
    pub fn goto(&mut self, url: &str) {
        self.call("Page.navigate", serde_json::json!({ "url": url }));
    }

    /// Type `text` into the element `selector`.
    pub fn type_into(&mut self, selector: &str, text: &str) {
        self.click(selector);
        self.call("Input.insertText", serde_json::json!({ "text": text }));
    }
}
