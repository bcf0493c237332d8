//! A task's images as bytes: from Label Studio (uploads, local-files storage, anything it
//! serves), from another HTTP server, or from a local folder the backend was given.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::ProtocolError;

/// Largest image read.
pub const MAX_IMAGE_BYTES: u64 = 64 * 1024 * 1024;
/// How long one image may take to arrive.
const TIMEOUT: Duration = Duration::from_secs(30);

/// Where images are read from.
#[derive(Debug, Clone, Default)]
pub struct ImageStore {
    /// Label Studio's address (`LABEL_STUDIO_URL`), without a trailing `/`.
    pub url: Option<String>,
    /// Its legacy API token (`LABEL_STUDIO_API_KEY`), sent only to that address.
    pub key: Option<String>,
    /// Local paths in tasks are read only under this folder.
    pub local_root: Option<PathBuf>,
    /// Label Studio's local-files document root (`LABEL_STUDIO_LOCAL_FILES_DOCUMENT_ROOT`):
    /// `/data/local-files/?d=...` is read from it directly when set.
    pub local_files_root: Option<PathBuf>,
}

fn env(name: &str) -> Option<String> {
    std::env::var(name).ok().filter(|v| !v.trim().is_empty())
}

impl ImageStore {
    /// The store Label Studio's own ML backend SDK configures: `LABEL_STUDIO_URL`,
    /// `LABEL_STUDIO_API_KEY` and `LABEL_STUDIO_LOCAL_FILES_DOCUMENT_ROOT`; local paths under
    /// `local_root`.
    pub fn from_env(local_root: Option<PathBuf>) -> Self {
        Self {
            url: env("LABEL_STUDIO_URL").map(|u| u.trim_end_matches('/').to_string()),
            key: env("LABEL_STUDIO_API_KEY"),
            local_root,
            local_files_root: env("LABEL_STUDIO_LOCAL_FILES_DOCUMENT_ROOT").map(PathBuf::from),
        }
    }

    /// Use the address and token Label Studio sends with `/setup` where the environment gave
    /// none.
    pub fn fill_from_setup(&mut self, hostname: Option<&str>, token: Option<&str>) {
        if self.url.is_none() {
            self.url = hostname
                .filter(|h| !h.is_empty())
                .map(|h| h.trim_end_matches('/').to_string());
        }
        if self.key.is_none() {
            self.key = token.filter(|t| !t.is_empty()).map(str::to_string);
        }
    }

    /// The bytes of the image a task's data names.
    pub fn fetch(&self, reference: &str) -> Result<Vec<u8>, ProtocolError> {
        let fail = |m: String| ProtocolError::Image {
            image: reference.to_string(),
            message: m,
        };
        if reference.starts_with("https://") {
            return Err(fail(
                "https is not supported (Curio reads images over plain HTTP from a Label Studio on the local network): give Label Studio's http:// address in LABEL_STUDIO_URL, or use local files".into(),
            ));
        }
        if reference.starts_with("http://") {
            let to_studio = self
                .url
                .as_deref()
                .is_some_and(|u| reference.starts_with(&format!("{u}/")));
            return self.get(reference, to_studio).map_err(fail);
        }
        if let Some(rel) = reference.strip_prefix("/data/local-files/?d=") {
            if let Some(root) = &self.local_files_root {
                return read_under(root, &percent_decode(rel)).map_err(fail);
            }
        }
        if reference.starts_with('/') && !Path::new(reference).is_file() {
            let Some(url) = &self.url else {
                return Err(fail(
                    "a path on Label Studio's server, but its address is unknown: set LABEL_STUDIO_URL (and LABEL_STUDIO_API_KEY), or connect through Label Studio so that /setup gives it".into(),
                ));
            };
            return self.get(&format!("{url}{reference}"), true).map_err(fail);
        }
        if reference.contains("://") && !reference.starts_with("file://") {
            return Err(fail(
                "not an address Curio can read (cloud storage is read by Label Studio: connect the storage in Label Studio so that tasks carry its URLs)".into(),
            ));
        }
        let path = reference.strip_prefix("file://").unwrap_or(reference);
        let Some(root) = &self.local_root else {
            return Err(fail(
                "a local path: start `curio label-studio` with --local-root DIR to read images under DIR".into(),
            ));
        };
        let rel = Path::new(path)
            .strip_prefix(root)
            .map(Path::to_path_buf)
            .unwrap_or_else(|_| PathBuf::from(path));
        read_under(root, &rel.to_string_lossy()).map_err(fail)
    }

    fn get(&self, url: &str, to_studio: bool) -> Result<Vec<u8>, String> {
        // One agent for the process: its connections are kept and reused across images.
        static AGENT: std::sync::OnceLock<ureq::Agent> = std::sync::OnceLock::new();
        let agent = AGENT.get_or_init(|| {
            ureq::Agent::config_builder()
                .timeout_global(Some(TIMEOUT))
                .http_status_as_error(false)
                .build()
                .new_agent()
        });
        let mut req = agent.get(url);
        if let (true, Some(key)) = (to_studio, &self.key) {
            req = req.header("Authorization", format!("Token {key}"));
        }
        let mut resp = req.call().map_err(|e| format!("cannot fetch {url}: {e}"))?;
        let status = resp.status();
        if !status.is_success() {
            let hint = if status.as_u16() == 401 || status.as_u16() == 403 {
                " (set LABEL_STUDIO_API_KEY to a Label Studio token with legacy tokens enabled)"
            } else {
                ""
            };
            return Err(format!("{url} answered {status}{hint}"));
        }
        let mut bytes = Vec::new();
        resp.body_mut()
            .as_reader()
            .take(MAX_IMAGE_BYTES + 1)
            .read_to_end(&mut bytes)
            .map_err(|e| format!("reading {url}: {e}"))?;
        if bytes.len() as u64 > MAX_IMAGE_BYTES {
            return Err(format!("larger than {MAX_IMAGE_BYTES} bytes"));
        }
        Ok(bytes)
    }
}

/// `rel` under `root`, symlinks resolved: nothing outside it is read.
fn read_under(root: &Path, rel: &str) -> Result<Vec<u8>, String> {
    let root = std::fs::canonicalize(root).map_err(|e| format!("{}: {e}", root.display()))?;
    let real = std::fs::canonicalize(root.join(rel.trim_start_matches('/')))
        .map_err(|e| format!("{rel} under {}: {e}", root.display()))?;
    if !real.starts_with(&root) || !real.is_file() {
        return Err(format!("not a file under {}", root.display()));
    }
    let len = real.metadata().map_err(|e| e.to_string())?.len();
    if len > MAX_IMAGE_BYTES {
        return Err(format!("larger than {MAX_IMAGE_BYTES} bytes"));
    }
    std::fs::read(&real).map_err(|e| format!("{}: {e}", real.display()))
}

/// `%XX` and `+` of a URL's query decoded.
fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = |c: u8| (c as char).to_digit(16);
        match b[i] {
            b'%' if i + 2 < b.len() => match (hex(b[i + 1]), hex(b[i + 2])) {
                (Some(h), Some(l)) => {
                    out.push((h * 16 + l) as u8);
                    i += 3;
                    continue;
                }
                _ => out.push(b'%'),
            },
            b'+' => out.push(b' '),
            c => out.push(c),
        }
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_files_are_read_only_under_their_root() {
        let dir = std::env::temp_dir().join(format!("curio-ls-images-{}", std::process::id()));
        let root = dir.join("root");
        std::fs::create_dir_all(root.join("a b")).unwrap();
        std::fs::write(root.join("a b/x.png"), b"png").unwrap();
        std::fs::write(dir.join("secret"), b"no").unwrap();
        let store = ImageStore {
            local_root: Some(root.clone()),
            local_files_root: Some(root.clone()),
            ..Default::default()
        };
        assert_eq!(
            store.fetch("/data/local-files/?d=a%20b/x.png").unwrap(),
            b"png"
        );
        assert_eq!(
            store
                .fetch(&root.join("a b/x.png").display().to_string())
                .unwrap(),
            b"png"
        );
        assert_eq!(store.fetch("a b/x.png").unwrap(), b"png");
        for bad in [
            "../secret",
            "/data/local-files/?d=../secret",
            "s3://b/k.png",
            "https://h/x.png",
        ] {
            let e = store.fetch(bad).unwrap_err().to_string();
            assert!(e.contains(bad), "{bad}: {e}");
        }
        let e = ImageStore::default()
            .fetch("/data/upload/1/x.png")
            .unwrap_err();
        assert!(e.to_string().contains("LABEL_STUDIO_URL"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn percent_escapes_are_decoded() {
        assert_eq!(percent_decode("a%20b%2Fc+d%zz%4"), "a b/c d%zz%4");
    }
}
