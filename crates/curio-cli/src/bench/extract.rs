//! `cargo xtask bench extract [--against-pytorch | --against-onnxruntime]`: the backbones'
//! forward-pass rate on 320 ETH-80 images and the whole `curio extract` job on all of ETH-80,
//! optionally beside PyTorch (eager NCHW, channels-last, frozen or compiled for inference;
//! `harness/extract_bench.py`) and ONNX Runtime (graphs built from our weights, every graph
//! optimisation on; `harness/onnx_bench.py`) on the same images, threads, batch and size. Both
//! harnesses are built into the binary; their packages are installed with pip into the cache.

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
/// What both harnesses import: their common arguments and the image preprocessing.
const COMMON: &str = include_str!("../../harness/common.py");
/// The ONNX graphs of our backbones (and a small ViT), which the ONNX harness imports.
const GRAPHS: &str = include_str!("../../harness/onnx_graphs.py");
/// The ONNX Runtime harness, and what it imports.
const ORT_SCRIPT: &str = include_str!("../../harness/onnx_bench.py");
const ORT_PACKAGES: [&str; 5] = ["onnxruntime", "onnx", "numpy", "pillow", "safetensors"];

/// The Python interpreter (`CURIO_PYTHON`, or `python3`).
fn python() -> String {
    std::env::var("CURIO_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// The folder `cache/name` that `packages` are installed into with `pip --target`, installing
/// them on first use (`size` says how big, for the message).
fn python_env(cache: &Path, name: &str, packages: &[&str], size: &str) -> Result<PathBuf> {
    let dir = cache.join(name);
    let marker = dir.join(".curio-installed");
    if marker.is_file() {
        return Ok(dir);
    }
    let tmp = cache.join(format!("{name}.tmp"));
    println!(
        "installing {} with pip into {} (first use only; {size})",
        packages.join(" "),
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
        .args(packages)
        .output()
        .with_context(|| format!("cannot run `{} -m pip` (set CURIO_PYTHON)", python()))?;
    if !out.status.success() {
        bail!(
            "pip could not install {} into {}:\n{}",
            packages.join(" "),
            tmp.display(),
            last_lines(&out.stderr, 20)
        );
    }
    std::fs::write(tmp.join(".curio-installed"), packages.join("\n"))?;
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

/// A harness's JSON lines, merged into one object: `script` (saved as `file` beside `env`)
/// run with `env` on its path.
fn run_harness(
    env: &Path,
    file: &str,
    script: &str,
    args: &[(&str, String)],
) -> Result<serde_json::Map<String, Value>> {
    let path = env.with_file_name(file);
    for (p, text) in [
        (path.clone(), script),
        (env.with_file_name("common.py"), COMMON),
        (env.with_file_name("onnx_graphs.py"), GRAPHS),
    ] {
        std::fs::write(&p, text).with_context(|| p.display().to_string())?;
    }
    let mut cmd = Command::new(python());
    cmd.arg(&path).env("PYTHONPATH", env);
    for (k, v) in args {
        // An empty value is a flag.
        cmd.arg(format!("--{k}"));
        if !v.is_empty() {
            cmd.arg(v);
        }
    }
    let out = cmd
        .output()
        .with_context(|| format!("cannot run {}", path.display()))?;
    if !out.status.success() {
        bail!(
            "{} failed:\n{}",
            path.display(),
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

/// The arguments every harness takes (`common.py`'s `arguments`): the backbone, its weights,
/// the preprocessed input, our features, the image list, and the sizes.
fn harness_args(
    kind: BackboneKind,
    weights: &Path,
    input: &Path,
    ours: &Path,
    images: &Path,
    threads: usize,
) -> Vec<(&'static str, String)> {
    vec![
        ("kind", kind.name().to_string()),
        ("weights", weights.display().to_string()),
        ("input", input.display().to_string()),
        ("ours", ours.display().to_string()),
        ("images", images.display().to_string()),
        ("size", SIZE.to_string()),
        ("batch", BATCH.to_string()),
        ("threads", threads.to_string()),
        ("repeats", REPEATS.to_string()),
    ]
}

/// Rounds of [`paired_rounds`].
const ROUNDS: usize = 5;

/// `ROUNDS` ratios `theirs / ours` of forward-pass seconds, the two timed back to back in each
/// round and in turn first, so that a machine whose speed drifts over seconds or minutes (a
/// shared VM) slows both sides of a ratio alike.
fn paired_rounds(
    mut ours: impl FnMut() -> Result<f64>,
    mut theirs: impl FnMut() -> Result<f64>,
) -> Result<Vec<f64>> {
    (0..ROUNDS)
        .map(|round| {
            let (o, t) = if round % 2 == 0 {
                let o = ours()?;
                (o, theirs()?)
            } else {
                let t = theirs()?;
                (ours()?, t)
            };
            Ok(t / o)
        })
        .collect()
}

fn num(m: &serde_json::Map<String, Value>, k: &str) -> Result<f64> {
    m.get(k)
        .and_then(Value::as_f64)
        .with_context(|| format!("the harness did not report `{k}`"))
}

/// Run the benchmark; `against_pytorch` also runs the PyTorch harness, `against_ort` the ONNX
/// Runtime one.
pub fn run(cache: &Path, root: &Path, against_pytorch: bool, against_ort: bool) -> Result<()> {
    let index = curio_data::folder::load("eth80", root, &Default::default())?;
    let paths: Vec<String> = index
        .items
        .iter()
        .map(|it| match &it.source {
            curio_data::Source::File(p) => Ok(p.display().to_string()),
            other => bail!("{}: not an image file", other.describe()),
        })
        .collect::<Result<_>>()?;
    let env = against_pytorch
        .then(|| {
            python_env(
                cache,
                "pytorch",
                &PACKAGES,
                "about 5 GB with its CUDA wheels",
            )
        })
        .transpose()?;
    let ort_env = against_ort
        .then(|| python_env(cache, "onnxruntime", &ORT_PACKAGES, "about 200 MB"))
        .transpose()?;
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
        let time_ours = || -> Result<(f64, Vec<Tensor>)> {
            let t = Instant::now();
            let mut ours = Vec::new();
            for _ in 0..REPEATS {
                ours = batches
                    .iter()
                    .map(|b| net.features_tensor(b))
                    .collect::<curio_core::Result<Vec<_>>>()?;
            }
            Ok((t.elapsed().as_secs_f64() / REPEATS as f64, ours))
        };
        let (forward, ours) = time_ours()?;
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
        if env.is_none() && ort_env.is_none() {
            continue;
        }
        let input = tmp.join("input.f32");
        write_f32(&input, &x.flatten_all()?.to_vec1::<f32>()?)?;
        let ours_file = tmp.join("ours.f32");
        write_f32(
            &ours_file,
            &Tensor::cat(&ours, 0)?.flatten_all()?.to_vec1::<f32>()?,
        )?;
        let list = tmp.join("images.txt");
        std::fs::write(&list, paths.join("\n"))?;
        let mut args = harness_args(kind, &w, &input, &ours_file, &list, threads);
        if let Some(ort_env) = &ort_env {
            let mut a = args.clone();
            a.push(("out", tmp.join("onnxruntime.npy").display().to_string()));
            a.push((
                "model-out",
                tmp.join(format!("{}.onnx", kind.name()))
                    .display()
                    .to_string(),
            ));
            let o = run_harness(ort_env, "onnx_bench.py", ORT_SCRIPT, &a)?;
            let (fwd, diff, job) = (
                num(&o, "seconds")?,
                num(&o, "max_abs_diff_from_ours")?,
                num(&o, "job_seconds")?,
            );
            println!(
                "  forward pass, ONNX Runtime {} (all graph optimisations): {:.1} images/s -> curio {:.2}x (target >= 1.0)",
                o.get("onnxruntime").and_then(Value::as_str).unwrap_or("?"),
                rate(n, fwd),
                fwd / forward
            );
            println!(
                "  whole job, ONNX Runtime (one decoding thread): {job:.1} s ({:.1} images/s) -> curio {:.2}x (target >= 1.0)",
                rate(paths.len(), job),
                job / job_s
            );
            println!(
                "  features: ONNX Runtime vs curio max abs diff {diff:.1e} ({})",
                if diff <= 1e-4 {
                    "within 1e-4"
                } else {
                    "OVER 1e-4"
                }
            );
            if diff > 1e-4 {
                bail!("{}: ONNX Runtime's features differ from ours by {diff:.1e} (> 1e-4): the graph is not our model", kind.name());
            }
            a.push(("forward-only", String::new()));
            let ratios = paired_rounds(
                || Ok(time_ours()?.0),
                || {
                    num(
                        &run_harness(ort_env, "onnx_bench.py", ORT_SCRIPT, &a)?,
                        "seconds",
                    )
                },
            )?;
            println!(
                "  forward pass, {ROUNDS} paired rounds (the two sides timed in alternation): curio {} x ONNX Runtime, median {:.2}x (target >= 1.0)",
                ratios.iter().map(|r| format!("{r:.2}")).collect::<Vec<_>>().join(" / "),
                curio_core::quantile(&ratios, 0.5).unwrap_or(f64::NAN)
            );
        }
        let Some(env) = &env else { continue };
        args.push(("out", tmp.join("pytorch.npy").display().to_string()));
        let golden = Path::new("../shared/golden");
        if golden.is_dir() {
            args.push(("golden", golden.display().to_string()));
        }
        let py = run_harness(env, "extract_bench.py", SCRIPT, &args)?;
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
        let frozen = num(&py, "frozen_seconds")?;
        println!(
            "  forward pass, PyTorch frozen ({}): {:.1} images/s -> curio {:.2}x",
            py.get("frozen_mode").and_then(Value::as_str).unwrap_or("?"),
            rate(n, frozen),
            frozen / forward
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

/// The CPU's model name, as /proc/cpuinfo gives it.
pub(super) fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// `bench extract --backbone onnx`: the MobileNetV2 graph of `harness/onnx_graphs.py` run as
/// `kind = "onnx"` (matched onto Curio's channels-last engine, and on tract) beside ONNX
/// Runtime on the same file and beside Curio's built-in MobileNetV2: the same preprocessed
/// images, batch, size and threads, the forward passes timed in alternating paired rounds.
pub fn run_onnx(cache: &Path, root: &Path) -> Result<()> {
    let index = curio_data::folder::load("eth80", root, &Default::default())?;
    let ort_env = python_env(cache, "onnxruntime", &ORT_PACKAGES, "about 200 MB")?;
    let cacheidx = curio_data::IdxCache::default();
    let n = FORWARD_IMAGES.min(index.items.len());
    let imgs: Vec<_> = (0..n)
        .map(|i| index.load_image(i, &cacheidx))
        .collect::<Result<_, _>>()?;
    let threads = candle_core::utils::get_num_threads();
    println!(
        "{}; curio kernels: {}; {threads} threads, {SIZE}x{SIZE}, batch {BATCH}, {n} ETH-80 images",
        cpu_name(),
        curio_core::kernels::describe()
    );
    let tmp = std::env::temp_dir().join(format!("curio-bench-onnx-{}", std::process::id()));
    std::fs::create_dir_all(&tmp)?;
    let kind = BackboneKind::MobilenetV2;
    let w = curio_weights::fetch(kind.name(), cache, &Default::default())?;
    let pre = kind.preprocessing(SIZE, None);
    let net = Backbone::load(kind, &w, pre.clone())?;
    let x = net.preprocess(&imgs)?;
    let flat = x.flatten_all()?.to_vec1::<f32>()?;
    let per = 3 * SIZE * SIZE;
    let ours: Vec<Tensor> = (0..n)
        .step_by(BATCH)
        .map(|s| -> Result<Tensor> { Ok(net.features_tensor(&x.narrow(0, s, BATCH.min(n - s))?)?) })
        .collect::<Result<_>>()?;
    let (input, ours_file) = (tmp.join("input.f32"), tmp.join("ours.f32"));
    write_f32(&input, &flat)?;
    write_f32(
        &ours_file,
        &Tensor::cat(&ours, 0)?.flatten_all()?.to_vec1::<f32>()?,
    )?;
    // The harness's first call also times its whole job, here on the same images.
    let list = tmp.join("images.txt");
    let paths: Vec<String> = index.items[..n]
        .iter()
        .map(|it| it.source.describe())
        .collect();
    std::fs::write(&list, paths.join("\n"))?;
    let model = tmp.join("mobilenet-v2.onnx");
    let mut args = harness_args(kind, &w, &input, &ours_file, &list, threads);
    args.push(("out", tmp.join("onnxruntime.npy").display().to_string()));
    args.push(("model-out", model.display().to_string()));
    // The first call writes the graph (and times ONNX Runtime once); the rounds reuse it.
    let first = run_harness(&ort_env, "onnx_bench.py", ORT_SCRIPT, &args)?;
    args.push(("forward-only", String::new()));
    let rate = |s: f64| n as f64 / s;
    let show = |r: &[f64]| {
        r.iter()
            .map(|v| format!("{v:.2}"))
            .collect::<Vec<_>>()
            .join(" / ")
    };
    let ours_rows = Tensor::cat(&ours, 0)?.flatten_all()?.to_vec1::<f32>()?;
    println!("mobilenet-v2 as an ONNX file:");
    println!(
        "  forward pass, ONNX Runtime {} (all graph optimisations), one run: {:.1} images/s; its features vs curio's built-in engine max abs diff {:.1e}",
        first.get("onnxruntime").and_then(Value::as_str).unwrap_or("?"),
        rate(num(&first, "seconds")?),
        num(&first, "max_abs_diff_from_ours")?
    );
    // `kind = "onnx"` as configs get it (the graph matched onto Curio's engine), and on tract.
    for runner in [curio_onnx::Runner::Auto, curio_onnx::Runner::Tract] {
        let onnx = curio_onnx::OnnxBackbone::load(&curio_onnx::OnnxParams {
            input_size: SIZE,
            mean: pre.mean,
            std: pre.std,
            threads: Some(threads),
            engine: runner,
            ..curio_onnx::OnnxParams::new(&model)
        })?;
        let time_onnx = || -> Result<(f64, Vec<f32>)> {
            let t = Instant::now();
            let mut rows = Vec::new();
            for _ in 0..REPEATS {
                rows.clear();
                for chunk in flat.chunks(BATCH * per) {
                    rows.extend(onnx.features(chunk, chunk.len() / per)?.iter());
                }
            }
            Ok((t.elapsed().as_secs_f64() / REPEATS as f64, rows))
        };
        time_onnx()?;
        let (secs, rows) = time_onnx()?;
        let diff = rows
            .iter()
            .zip(&ours_rows)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        let on = onnx.runs_on();
        println!(
            "  kind = \"onnx\" on {on}: {:.1} images/s; features vs curio's built-in engine max abs diff {diff:.1e}",
            rate(secs)
        );
        let vs_ort = paired_rounds(
            || Ok(time_onnx()?.0),
            || {
                num(
                    &run_harness(&ort_env, "onnx_bench.py", ORT_SCRIPT, &args)?,
                    "seconds",
                )
            },
        )?;
        let time_curio = || -> Result<f64> {
            let t = Instant::now();
            for _ in 0..REPEATS {
                for s in (0..n).step_by(BATCH) {
                    net.features_tensor(&x.narrow(0, s, BATCH.min(n - s))?)?;
                }
            }
            Ok(t.elapsed().as_secs_f64() / REPEATS as f64)
        };
        let vs_curio = paired_rounds(|| Ok(time_onnx()?.0), time_curio)?;
        println!(
            "    {ROUNDS} paired rounds: {} x ONNX Runtime, median {:.2}x (goal >= 0.8)",
            show(&vs_ort),
            curio_core::quantile(&vs_ort, 0.5).unwrap_or(f64::NAN)
        );
        println!(
            "    {ROUNDS} paired rounds: {} x curio's built-in MobileNetV2, median {:.2}x",
            show(&vs_curio),
            curio_core::quantile(&vs_curio, 0.5).unwrap_or(f64::NAN)
        );
    }
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::RefCell;

    #[test]
    fn paired_rounds_take_turns_going_first_and_divide_theirs_by_ours() {
        let log = RefCell::new(String::new());
        let ours = || {
            log.borrow_mut().push('o');
            Ok(2.0)
        };
        let mut t = 0.0;
        let theirs = || {
            log.borrow_mut().push('t');
            t += 1.0;
            Ok(t)
        };
        let r = paired_rounds(ours, theirs).unwrap();
        assert_eq!(*log.borrow(), "ottoottoot");
        assert_eq!(r, vec![0.5, 1.0, 1.5, 2.0, 2.5]);
        assert_eq!(curio_core::quantile(&r, 0.5), Some(1.5));
        assert_eq!(curio_core::quantile(&[3.0, 1.0, 2.0, 10.0], 0.5), Some(2.5));
    }
}
