//! Host setup for system tests: Debian packages installed when missing, daemons started and
//! stopped by pid, free local ports and bounded waits. Every failure panics with its reason;
//! nothing is skipped.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

// The skip rules, shared with the build scripts of curio-cli and curio-tests, which include
// the file (a build dependency would change the command line's resolved features).
include!("skip_cfg.rs");

/// `../shared` beside the repository.
pub fn shared_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared")
}

/// A path under `../shared`. When it is absent the test fails saying what is missing, unless
/// [`SKIP_VAR`] asks for skipping ([`skip_requested`]): then it says so on the terminal (past
/// the test harness's capture, so a skip never passes unseen) and returns `None`.
pub fn shared(rel: &str) -> Option<PathBuf> {
    let p = shared_dir().join(rel);
    if p.exists() {
        return Some(p);
    }
    if skip_requested(std::env::var_os(SKIP_VAR).as_deref()).unwrap_or_else(|e| panic!("{e}")) {
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED: {} is absent ({SKIP_VAR} is set): the test using it did not run",
            p.display()
        );
        return None;
    }
    panic!(
        "{} is absent: the real-data tests need ../shared beside the repository (set {SKIP_VAR}=1 to skip them instead)",
        p.display()
    );
}

/// `program` found on `PATH` or in the sbin folders.
pub fn find(program: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain(["/usr/sbin", "/sbin", "/usr/bin"].map(PathBuf::from))
        .map(|d| d.join(program))
        .find(|p| p.is_file())
}

/// Install Debian `packages` with apt-get unless every one of `programs` is there already.
/// Services are not started by the installation (a temporary policy-rc.d refuses them), so the
/// test starts exactly what it needs. Returns each program's path.
pub fn apt_install(programs: &[&str], packages: &[&str]) -> Vec<PathBuf> {
    if programs.iter().any(|p| find(p).is_none()) {
        eprintln!("installing {} with apt-get", packages.join(" "));
        let policy = Path::new("/usr/sbin/policy-rc.d");
        let ours = !policy.exists();
        if ours {
            std::fs::write(policy, "#!/bin/sh\nexit 101\n")
                .and_then(|_| {
                    use std::os::unix::fs::PermissionsExt;
                    std::fs::set_permissions(policy, std::fs::Permissions::from_mode(0o755))
                })
                .unwrap_or_else(|e| panic!("cannot write {}: {e}", policy.display()));
        }
        let mut install = vec!["install", "-y", "--no-install-recommends"];
        install.extend(packages);
        let mut ok = true;
        for args in [&["update"][..], &install[..]] {
            let status = Command::new("apt-get")
                .args(args)
                .env("DEBIAN_FRONTEND", "noninteractive")
                .status();
            if !status.map(|s| s.success()).unwrap_or(false) {
                ok = false;
                eprintln!("`apt-get {}` failed", args.join(" "));
                break;
            }
        }
        if ours {
            let _ = std::fs::remove_file(policy);
        }
        assert!(ok, "cannot install {} with apt-get", packages.join(" "));
    }
    programs
        .iter()
        .map(|p| {
            find(p)
                .unwrap_or_else(|| panic!("{p} is missing after installing {}", packages.join(" ")))
        })
        .collect()
}

/// A TCP port on 127.0.0.1 that was free a moment ago.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free local port")
}

/// Poll `ready` every 100 ms until it gives a value or `timeout` passes; then panic with
/// `what` and the text `diagnose` returns (e.g. the tails of the daemons' logs).
pub fn wait_for<T>(
    what: &str,
    timeout: Duration,
    mut ready: impl FnMut() -> Option<T>,
    diagnose: impl Fn() -> String,
) -> T {
    let start = Instant::now();
    loop {
        if let Some(v) = ready() {
            return v;
        }
        if start.elapsed() > timeout {
            panic!(
                "timed out after {:.0} s waiting for {what}\n{}",
                timeout.as_secs_f64(),
                diagnose()
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The last `lines` lines of a file, or why it cannot be read.
pub fn tail(path: &Path, lines: usize) -> String {
    match std::fs::read_to_string(path) {
        Ok(t) => {
            let all: Vec<&str> = t.lines().collect();
            let from = all.len().saturating_sub(lines);
            format!("--- {}\n{}", path.display(), all[from..].join("\n"))
        }
        Err(e) => format!("--- {}: {e}", path.display()),
    }
}

/// Daemons started in the foreground by a test; each is killed by its pid and reaped when
/// this is dropped, also when the test panics.
#[derive(Default)]
pub struct Daemons {
    children: Vec<(String, Child)>,
}

impl Daemons {
    /// Start `program` with `args`, its output into `log`.
    pub fn start(&mut self, name: &str, program: &Path, args: &[&str], log: &Path) -> u32 {
        let out = std::fs::File::create(log)
            .unwrap_or_else(|e| panic!("cannot create {}: {e}", log.display()));
        let err = out.try_clone().expect("a second handle");
        let child = Command::new(program)
            .args(args)
            .stdin(Stdio::null())
            .stdout(out)
            .stderr(err)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name} ({}): {e}", program.display()));
        let pid = child.id();
        self.children.push((name.to_string(), child));
        pid
    }

    /// `name`'s exit status, if it has exited already.
    pub fn exited(&mut self, name: &str) -> Option<std::process::ExitStatus> {
        self.children
            .iter_mut()
            .find(|(n, _)| n == name)
            .and_then(|(_, c)| c.try_wait().ok().flatten())
    }

    /// Stop the daemon `name` (killed by its pid and reaped), if it was started.
    pub fn stop_one(&mut self, name: &str) {
        if let Some(k) = self.children.iter().position(|(n, _)| n == name) {
            let (_, mut c) = self.children.remove(k);
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Stop every daemon, the last started first.
    pub fn stop(&mut self) {
        while let Some((_, mut c)) = self.children.pop() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

impl Drop for Daemons {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_an_explicit_yes_skips() {
        let v = |s: &str| skip_requested(Some(std::ffi::OsStr::new(s)));
        assert_eq!(skip_requested(None), Ok(false));
        for no in ["0", "", "false", "no", "NO"] {
            assert_eq!(v(no), Ok(false), "{no:?}");
        }
        for yes in ["1", "true", "yes", "Yes"] {
            assert_eq!(v(yes), Ok(true), "{yes:?}");
        }
        let e = v("sometimes").unwrap_err();
        assert!(
            e.contains("CURIO_SKIP_MISSING_DATA") && e.contains("sometimes"),
            "{e}"
        );
    }
}
