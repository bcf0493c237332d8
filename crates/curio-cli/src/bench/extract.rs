//! `cargo xtask bench extract [--against-pytorch]`: the backbones' forward-pass rate on 320
//! ETH-80 images and the whole `curio extract` job on all of ETH-80, optionally beside PyTorch
//! on the same images, threads, batch and size (`crates/curio-cli/harness/extract_bench.py`, built into the binary).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Tensor;
use curio_backbone::{Backbone, BackboneKind};
use serde_json::Value;

const SIZE: usize = 128;
const BATCH: usize = 32;
const FORWARD_IMAGES: usize = 320;
const REPEATS: usize = 3;
/// The PyTorch harness, written next to the PyTorch install before each use.
const SCRIPT: &str = include_str!("../../harness/extract_bench.py");
/// What the harness imports; `torch` brings its CUDA wheels (the only Linux ones on PyPI).
const PACKAGES: [&str; 5] = ["torch", "torchvision", "numpy", "pillow", "safetensors"];

/// The Python interpreter (`CURIO_PYTHON`, or `python3`).
fn python() -> String {
    std::env::var("CURIO_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// The folder PyTorch is installed into with `pip --target`, installing it on first use.
fn pytorch_env(cache: &Path) -> Result<PathBuf> {
    let dir = cache.join("pytorch");
    let marker = dir.join(".curio-installed");
    if marker.is_file() {
        return Ok(dir);
    }
    let tmp = cache.join("pytorch.tmp");
    println!(
        "installing PyTorch with pip into {} (first use only; about 5 GB with its CUDA wheels)",
        dir.display()
    );
    let _ = std::fs::remove_dir_all(&tmp);
    let out = Command::new(python())
        .args([
            "-m",
            "pip",
            "install",
            "--quiet",
            "--disable-pip-version-check",
        ])
        .arg("--target")
        .arg(&tmp)
        .args(PACKAGES)
        .output()
        .with_context(|| format!("cannot run `{} -m pip` (set CURIO_PYTHON)", python()))?;
    if !out.status.success() {
        bail!(
            "pip could not install {} into {}:\n{}",
            PACKAGES.join(" "),
            tmp.display(),
            last_lines(&out.stderr, 20)
        );
    }
    std::fs::write(tmp.join(".curio-installed"), PACKAGES.join("\n"))?;
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::rename(&tmp, &dir)?;
    Ok(dir)
}

fn last_lines(bytes: &[u8], n: usize) -> String {
    let text = String::from_utf8_lossy(bytes);
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

fn write_f32(path: &Path, values: &[f32]) -> Result<()> {
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(path, bytes).with_context(|| path.display().to_string())
}

/// The harness's JSON lines, merged into one object.
fn run_harness(env: &Path, args: &[(&str, String)]) -> Result<serde_json::Map<String, Value>> {
    let script = env.with_file_name("extract_bench.py");
    std::fs::write(&script, SCRIPT).with_context(|| script.display().to_string())?;
    let mut cmd = Command::new(python());
    cmd.arg(&script).env("PYTHONPATH", env);
    for (k, v) in args {
        cmd.arg(format!("--{k}")).arg(v);
    }
    let out = cmd.output().context("cannot run the PyTorch harness")?;
    if !out.status.success() {
        bail!(
            "{} failed:\n{}",
            script.display(),
            last_lines(&out.stderr, 20)
        );
    }
    let mut merged = serde_json::Map::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        if let Ok(Value::Object(m)) = serde_json::from_str::<Value>(line) {
            merged.extend(m);
        }
    }
    Ok(merged)
}

fn num(m: &serde_json::Map<String, Value>, k: &str) -> Result<f64> {
    m.get(k)
        .and_then(Value::as_f64)
        .with_context(|| format!("the PyTorch harness did not report `{k}`"))
}

/// Run the benchmark; `against_pytorch` also runs the PyTorch harness.
pub fn run(cache: &Path, root: &Path, against_pytorch: bool) -> Result<()> {
    let index = curio_data::folder::load("eth80", root, &Default::default())?;
    let paths: Vec<String> = index
        .items
        .iter()
        .map(|it| match &it.source {
            curio_data::Source::File(p) => Ok(p.display().to_string()),
            other => bail!("{}: not an image file", other.describe()),
        })
        .collect::<Result<_>>()?;
    let env = against_pytorch.then(|| pytorch_env(cache)).transpose()?;
    let cacheidx = curio_data::IdxCache::default();
    let n = FORWARD_IMAGES.min(index.items.len());
    let imgs: Vec<_> = (0..n)
        .map(|i| index.load_image(i, &cacheidx))
        .collect::<Result<_, _>>()?;
    let threads = candle_core::utils::get_num_threads();
    println!("{threads} threads, {SIZE}x{SIZE}, batch {BATCH}");
    let tmp = std::env::temp_dir().join(format!("curio-bench-{}", std::process::id()));
    std::fs::create_dir_all(&tmp)?;
    for kind in [BackboneKind::EfficientnetLite0, BackboneKind::MobilenetV2] {
        let w = curio_weights::fetch(kind.name(), cache, &Default::default())?;
        let net = Backbone::load(kind, &w, kind.preprocessing(SIZE, None))?;
        let x = net.preprocess(&imgs)?;
        let batches: Vec<Tensor> = (0..n)
            .step_by(BATCH)
            .map(|s| x.narrow(0, s, BATCH.min(n - s)))
            .collect::<candle_core::Result<_>>()?;
        net.features_tensor(&batches[0])?;
        let t = Instant::now();
        let mut ours = Vec::new();
        for _ in 0..REPEATS {
            ours = batches
                .iter()
                .map(|b| net.features_tensor(b))
                .collect::<curio_core::Result<Vec<_>>>()?;
        }
        let forward = t.elapsed().as_secs_f64() / REPEATS as f64;
        let job = curio_features::Job::new(&index, &net, "bench");
        let t = Instant::now();
        curio_features::extract(
            &job,
            &tmp.join(format!("{}.safetensors", kind.name())),
            &curio_features::ExtractOptions {
                progress: false,
                ..Default::default()
            },
        )?;
        let job_s = t.elapsed().as_secs_f64();
        let rate = |images: usize, s: f64| images as f64 / s;
        println!("{}:", kind.name());
        println!(
            "  forward pass ({n} images): curio {:.1} images/s",
            rate(n, forward)
        );
        println!(
            "  whole `curio extract` job ({} images, decode to file): {:.1} s ({:.1} images/s)",
            paths.len(),
            job_s,
            rate(paths.len(), job_s)
        );
        let Some(env) = &env else { continue };
        let input = tmp.join("input.f32");
        write_f32(&input, &x.flatten_all()?.to_vec1::<f32>()?)?;
        let ours_file = tmp.join("ours.f32");
        write_f32(
            &ours_file,
            &Tensor::cat(&ours, 0)?.flatten_all()?.to_vec1::<f32>()?,
        )?;
        let list = tmp.join("images.txt");
        std::fs::write(&list, paths.join("\n"))?;
        let mut args = vec![
            ("kind", kind.name().to_string()),
            ("weights", w.display().to_string()),
            ("input", input.display().to_string()),
            ("ours", ours_file.display().to_string()),
            ("images", list.display().to_string()),
            ("size", SIZE.to_string()),
            ("batch", BATCH.to_string()),
            ("threads", threads.to_string()),
            ("repeats", REPEATS.to_string()),
            ("out", tmp.join("pytorch.npy").display().to_string()),
        ];
        let golden = Path::new("../shared/golden");
        if golden.is_dir() {
            args.push(("golden", golden.display().to_string()));
        }
        let py = run_harness(env, &args)?;
        let (nchw, cl) = (
            num(&py, "nchw_seconds")?,
            num(&py, "channels_last_seconds")?,
        );
        println!(
            "  forward pass, PyTorch {}: {:.1} images/s (NCHW, its default) -> curio {:.2}x; \
             {:.1} images/s channels-last -> curio {:.2}x (target >= 1.0)",
            py.get("torch").and_then(Value::as_str).unwrap_or("?"),
            rate(n, nchw),
            nchw / forward,
            rate(n, cl),
            cl / forward
        );
        let py_job = num(&py, "job_seconds")?;
        println!(
            "  whole job, PyTorch (DataLoader with 1 worker): {py_job:.1} s ({:.1} images/s) -> curio {:.2}x (target >= 1.0)",
            rate(paths.len(), py_job),
            py_job / job_s
        );
        println!(
            "  features: PyTorch vs curio max abs diff {:.1e}{}",
            num(&py, "max_abs_diff_from_ours")?,
            match py.get("golden_max_abs_diff").and_then(Value::as_f64) {
                Some(g) => format!(", PyTorch vs golden {g:.1e}"),
                None => String::new(),
            }
        );
    }
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(())
}
