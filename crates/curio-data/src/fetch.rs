//! Obtaining the default data set on a fresh machine: Fashion-MNIST from Debian's
//! `dataset-fashion-mnist` package, unpacked without installing it.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::DataError;

/// Where the package puts the IDX files.
pub const FASHION_MNIST_SYSTEM_DIR: &str = "/usr/share/datasets/fashion-mnist";

/// Fashion-MNIST's class names, in label order.
pub const FASHION_MNIST_CLASSES: [&str; 10] = [
    "t-shirt/top",
    "trouser",
    "pullover",
    "dress",
    "coat",
    "sandal",
    "shirt",
    "sneaker",
    "bag",
    "ankle boot",
];

fn has_idx(dir: &Path) -> bool {
    dir.join("train-images-idx3-ubyte.gz").is_file()
        && dir.join("t10k-labels-idx1-ubyte.gz").is_file()
}

fn run(cmd: &mut Command, what: &str, at: &Path) -> Result<(), DataError> {
    let out = cmd
        .output()
        .map_err(|e| DataError::malformed(at, format!("cannot run {what}: {e}")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(DataError::malformed(
            at,
            format!(
                "{what} failed: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        ))
    }
}

/// A directory with Fashion-MNIST's IDX files: the installed package's, or one unpacked under
/// `cache/datasets/` from the `.deb` fetched with `apt-get download` (running `apt-get update`
/// first when the package lists are empty).
pub fn fashion_mnist(cache: &Path) -> Result<PathBuf, DataError> {
    let system = PathBuf::from(FASHION_MNIST_SYSTEM_DIR);
    if has_idx(&system) {
        return Ok(system);
    }
    let root = cache.join("datasets").join("fashion-mnist-deb");
    let dir = root.join("usr/share/datasets/fashion-mnist");
    if has_idx(&dir) {
        return Ok(dir);
    }
    let dl = cache.join("datasets").join(".download");
    std::fs::create_dir_all(&dl).map_err(|e| DataError::io(&dl, e))?;
    let get = || {
        run(
            Command::new("apt-get")
                .args(["download", "dataset-fashion-mnist"])
                .current_dir(&dl),
            "apt-get download dataset-fashion-mnist",
            &dl,
        )
    };
    if get().is_err() {
        // Fresh machines have empty package lists.
        run(
            Command::new("apt-get").args(["update", "-qq"]),
            "apt-get update",
            &dl,
        )?;
        get()?;
    }
    let deb = std::fs::read_dir(&dl)
        .map_err(|e| DataError::io(&dl, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|e| e == "deb"))
        .ok_or_else(|| DataError::malformed(&dl, "apt-get download left no .deb here"))?;
    let tmp = cache.join("datasets").join(".unpack");
    let _ = std::fs::remove_dir_all(&tmp);
    run(
        Command::new("dpkg-deb").arg("-x").arg(&deb).arg(&tmp),
        "dpkg-deb -x",
        &deb,
    )?;
    let _ = std::fs::remove_dir_all(&root);
    std::fs::rename(&tmp, &root).map_err(|e| DataError::io(&root, e))?;
    let _ = std::fs::remove_dir_all(&dl);
    if has_idx(&dir) {
        Ok(dir)
    } else {
        Err(DataError::malformed(
            &dir,
            "the unpacked package has no Fashion-MNIST IDX files here",
        ))
    }
}
