//! The one way Curio writes a file it must not lose or leave half-written: a temporary file
//! beside the target, flushed to disk, made world-readable (0644, as a plain output file),
//! renamed over the target, and the folder flushed so that the rename survives a crash.

use std::io::Write;
use std::path::Path;

/// Write `bytes` to `path` atomically and durably (see the module docs); creates the folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomic_with(path, |tmp| {
        let mut f = std::fs::OpenOptions::new().write(true).open(tmp)?;
        f.write_all(bytes)
    })
}

/// [`write_atomic`] for writers that want a path: `write` fills the temporary file at the path
/// it is given (any API that writes a path; it ends in `path`'s extension, for writers that
/// choose the format by it), then it is made durable and renamed to `path`.
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&Path) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let suffix = path
        .extension()
        .map(|e| format!(".{}", e.to_string_lossy()))
        .unwrap_or_default();
    let tmp = tempfile::Builder::new()
        .prefix(".tmp")
        .suffix(&suffix)
        .tempfile_in(dir)?;
    write(tmp.path())?;
    tmp.as_file().sync_all()?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))?;
    }
    tmp.persist(path).map_err(|e| e.error)?;
    // The rename is durable once the folder is.
    #[cfg(unix)]
    std::fs::File::open(dir)?.sync_all()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_whole_files_readable_by_all_and_leaves_nothing_on_failure() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sub/out.json");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&p).unwrap().permissions().mode();
            assert_eq!(mode & 0o777, 0o644);
        }
        // The temporary file keeps the extension, for writers that choose a format by it.
        write_atomic_with(&p, |tmp| {
            assert_eq!(tmp.extension().unwrap(), "json");
            std::fs::write(tmp, b"third")
        })
        .unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"third");
        let failed = write_atomic_with(&p, |_| Err(std::io::Error::other("writer failed")));
        assert!(failed.is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"third");
        let left: Vec<_> = std::fs::read_dir(p.parent().unwrap()).unwrap().collect();
        assert_eq!(left.len(), 1, "no temporary file left behind");
    }
}
