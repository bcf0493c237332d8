//! ONNX backbones and fused backbones on real images: ONNX files made from the shipped
//! MobileNetV2 and EfficientNet-Lite0 weights against Curio's own engines, a small vision
//! transformer against ONNX Runtime, a concatenation against its parts, and the errors of
//! `curio extract` for a model that gives NaN. The graphs are written by
//! `harness/onnx_graphs.py` with the `onnx` package, in a virtual environment of the test's own.

use std::path::{Path, PathBuf};
use std::process::Command;

use curio_core::FeatureExtractor;
use curio_registry::{Component, Registry};
use curio_testkit::system::shared;
use ndarray::Array2;

mod common;
use common::{cache_with_weights, curio, repo, run_ok, venv};

fn python() -> PathBuf {
    venv("onnx", &["numpy", "onnx", "onnxruntime", "safetensors"])
}

/// `onnx_graphs.py` with these arguments.
fn graphs(python: &Path, args: &[&str]) {
    run_ok(
        Command::new(python)
            .arg(repo().join("crates/curio-cli/harness/onnx_graphs.py"))
            .args(args),
        &format!("onnx_graphs.py {}", args.join(" ")),
    );
}

/// Two views of every ETH-80 category.
fn eth_images(eth: &Path) -> Vec<image::RgbImage> {
    let mut out = Vec::new();
    for cat in [
        "apple", "car", "cow", "cup", "dog", "horse", "pear", "tomato",
    ] {
        let files = curio_data::image_files(&eth.join(cat).join(format!("{cat}1"))).unwrap();
        for f in files.iter().step_by(17).take(2) {
            out.push(image::open(f).unwrap().to_rgb8());
        }
    }
    out
}

fn max_diff(a: &Array2<f32>, b: &Array2<f32>) -> f32 {
    assert_eq!(a.dim(), b.dim());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn onnx_files_of_the_shipped_cnns_give_the_features_of_curios_own_engines() {
    let Some(eth) = shared("data/eth80-128") else {
        return;
    };
    let py = python();
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    let registry = Registry::with_builtins();
    let images = eth_images(&eth);
    // On 0-1 pixels: EfficientNet-Lite0's (x - 127) / 128 is mean 127/255, std 128/255.
    let lite = [127.0 / 255.0; 3];
    let lite_std = [128.0 / 255.0; 3];
    for (kind, mean, std) in [
        ("mobilenet-v2", [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]),
        ("efficientnet-lite0", lite, lite_std),
    ] {
        cache_with_weights(&cache, kind);
        let weights = curio_weights::weights_path(&cache, kind);
        let file = dir.path().join(format!("{kind}.onnx"));
        graphs(
            &py,
            &[
                "--kind",
                kind,
                "--weights",
                weights.to_str().unwrap(),
                "--out",
                file.to_str().unwrap(),
            ],
        );
        // The same model with each BatchNorm its own node, as PyTorch exports it: folded when
        // matched, so it too runs on Curio's engine.
        let unfolded = dir.path().join(format!("{kind}-bn.onnx"));
        graphs(
            &py,
            &[
                "--kind",
                kind,
                "--weights",
                weights.to_str().unwrap(),
                "--unfolded-bn",
                "--out",
                unfolded.to_str().unwrap(),
            ],
        );
        let ours = registry
            .backbone(
                &Component::kind(kind)
                    .with("input_size", 128)
                    .with("cache_dir", cache.display().to_string()),
            )
            .unwrap();
        // Both engines an ONNX file can run on: this MobileNet-shaped graph on Curio's
        // channels-last engine (matched node by node from the file's weights), and tract.
        for (runner, file) in [
            (curio_onnx::Runner::Auto, &file),
            (curio_onnx::Runner::Tract, &file),
            (curio_onnx::Runner::Auto, &unfolded),
        ] {
            let onnx = curio_onnx::OnnxBackbone::load(&curio_onnx::OnnxParams {
                input_size: 128,
                mean,
                std,
                engine: runner,
                ..curio_onnx::OnnxParams::new(file)
            })
            .unwrap();
            let expected = match runner {
                curio_onnx::Runner::Auto => "curio-engine",
                curio_onnx::Runner::Tract => "tract",
            };
            assert_eq!(onnx.runs_on(), expected);
            assert_eq!(onnx.dim(), 1280);
            let (a, b) = (
                ours.extract(&images).unwrap(),
                onnx.extract(&images).unwrap(),
            );
            let d = max_diff(&a, &b);
            println!(
                "{kind}: {} on {expected} vs Curio's built-in backbone, max |diff| {d:.2e} over {} images",
                file.file_name().unwrap().to_string_lossy(),
                images.len()
            );
            assert!(d < 1e-4, "{kind}: {d}");
        }
    }
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn a_small_vision_transformer_gives_the_features_of_onnx_runtime() {
    let Some(eth) = shared("data/eth80-128") else {
        return;
    };
    let py = python();
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("vit.onnx");
    graphs(
        &py,
        &[
            "--kind",
            "tiny-vit",
            "--seed",
            "3",
            "--out",
            file.to_str().unwrap(),
        ],
    );
    let images = eth_images(&eth);
    let build = |pool: &str| {
        Registry::with_builtins()
            .backbone(
                &Component::kind("onnx")
                    .with("file", file.display().to_string())
                    .with("input_size", 32)
                    .with("pool", pool),
            )
            .unwrap()
    };
    let (cls, mean) = (build("cls"), build("mean"));
    // The same pixels for ONNX Runtime: Curio's preprocessing, written raw.
    let pre = cls.preprocessing().clone();
    let input: Vec<u8> = images
        .iter()
        .flat_map(|i| pre.chw(i))
        .flat_map(|v| v.to_le_bytes())
        .collect();
    std::fs::write(dir.path().join("input.f32"), input).unwrap();
    let script = r#"
import sys, numpy as np, onnxruntime as ort
model, inp, out, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
o = ort.SessionOptions()
o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
s = ort.InferenceSession(model, o, providers=["CPUExecutionProvider"])
x = np.fromfile(inp, "<f4").reshape(n, 3, 32, 32)
t = s.run(None, {"input": x})[0]
np.concatenate([t[:, 0, :], t.mean(axis=1)], axis=1).astype("<f4").tofile(out)
print(t.shape)
"#;
    let shape = run_ok(
        Command::new(&py).args(["-c", script]).args([
            file.to_str().unwrap(),
            dir.path().join("input.f32").to_str().unwrap(),
            dir.path().join("ort.f32").to_str().unwrap(),
            &images.len().to_string(),
        ]),
        "ONNX Runtime on the ViT",
    );
    assert_eq!(shape.trim(), format!("({}, 17, 48)", images.len()));
    let ort: Vec<f32> = std::fs::read(dir.path().join("ort.f32"))
        .unwrap()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    let ort = Array2::from_shape_vec((images.len(), 96), ort).unwrap();
    let theirs_cls = ort.slice(ndarray::s![.., ..48]).to_owned();
    let theirs_mean = ort.slice(ndarray::s![.., 48..]).to_owned();
    let (a, b) = (
        cls.extract(&images).unwrap(),
        mean.extract(&images).unwrap(),
    );
    let (dc, dm) = (max_diff(&a, &theirs_cls), max_diff(&b, &theirs_mean));
    println!("tiny ViT: tract vs ONNX Runtime, max |diff| cls {dc:.2e}, mean {dm:.2e}");
    assert!(dc < 1e-4 && dm < 1e-4, "{dc} {dm}");
    // The class token is not the mean of the tokens: the two pools read different rows.
    assert!(max_diff(&a, &b) > 1e-2);
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn a_fused_backbone_gives_its_parts_rows_side_by_side() {
    let Some(eth) = shared("data/eth80-128") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    for kind in ["mobilenet-v2", "efficientnet-lite0"] {
        cache_with_weights(&cache, kind);
    }
    let registry = Registry::with_builtins();
    let part = |kind: &str| {
        let mut t = toml::Table::new();
        t.insert("kind".into(), kind.into());
        t.insert("input_size".into(), 128.into());
        t
    };
    let mut unit = part("efficientnet-lite0");
    unit.insert("unit".into(), true.into());
    let fused = registry
        .backbone(
            &Component::kind("concat")
                .with(
                    "parts",
                    toml::Value::Array(vec![part("mobilenet-v2").into(), unit.into()]),
                )
                .with("cache_dir", cache.display().to_string()),
        )
        .unwrap();
    assert_eq!(fused.dim(), 2560);
    assert_eq!(
        fused.name(),
        "concat(mobilenet-v2+unit(efficientnet-lite0))"
    );
    let images = eth_images(&eth);
    let rows = fused.extract(&images).unwrap();
    let alone = |kind: &str| {
        registry
            .backbone(
                &Component::kind(kind)
                    .with("input_size", 128)
                    .with("cache_dir", cache.display().to_string()),
            )
            .unwrap()
            .extract(&images)
            .unwrap()
    };
    let (m, mut e) = (alone("mobilenet-v2"), alone("efficientnet-lite0"));
    for mut r in e.rows_mut() {
        let n = r.dot(&r).sqrt();
        r.mapv_inplace(|v| v / n);
    }
    assert_eq!(rows.slice(ndarray::s![.., ..1280]), m);
    // The unit part within rounding (the test sums the squares in another order).
    assert!(max_diff(&rows.slice(ndarray::s![.., 1280..]).to_owned(), &e) < 1e-6);
    // A part that is not a backbone table is named by its place.
    let e = registry
        .backbone(&Component::kind("concat").with(
            "parts",
            toml::Value::Array(vec![part("mobilenet-v2").into(), 3.into()]),
        ))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("parts[1]"), "{e}");
}

/// An ONNX file of one node on the input, pooled to (batch, 3) by the test's graph.
fn one_op_model(py: &Path, op: &str, out: &Path) {
    let script = r#"
import sys, onnx
from onnx import TensorProto, helper
op, out = sys.argv[1], sys.argv[2]
nodes = [helper.make_node(op, ["input"], ["y"]),
         helper.make_node("GlobalAveragePool", ["y"], ["p"]),
         helper.make_node("Flatten", ["p"], ["features"], axis=1)]
g = helper.make_graph(nodes, "one-op",
    [helper.make_tensor_value_info("input", TensorProto.FLOAT, ["n", 3, "h", "w"])],
    [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["n", 3])])
onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), out)
"#;
    run_ok(
        Command::new(py).args(["-c", script, op, out.to_str().unwrap()]),
        "a one-operator ONNX model",
    );
}

#[test]
fn curio_extract_names_the_image_a_model_gives_nan_for_and_a_changed_model_is_extracted_anew() {
    let py = python();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    // Two classes of two objects; one image of `dark/d2` has a black pixel, whose log is -inf.
    for (c, o) in [
        ("light", "l1"),
        ("light", "l2"),
        ("dark", "d1"),
        ("dark", "d2"),
    ] {
        let d = data.join(c).join(o);
        std::fs::create_dir_all(&d).unwrap();
        for v in 0..4u8 {
            let mut img = image::RgbImage::from_pixel(8, 8, image::Rgb([60 + v * 20, 90, 120]));
            if o == "d2" && v == 2 {
                img.put_pixel(3, 3, image::Rgb([0, 0, 0]));
            }
            img.save(d.join(format!("{o}-{v}.png"))).unwrap();
        }
    }
    let model = dir.path().join("model.onnx");
    one_op_model(&py, "Log", &model);
    let cfg = dir.path().join("onnx.toml");
    std::fs::write(
        &cfg,
        format!(
            r#"name = "onnx-test"
[dataset]
kind = "folder"
root = "{}"
split = {{ test_every = 2, instances_per_object = 1 }}
[backbone]
kind = "onnx"
file = "{}"
input_size = 8
mean = [0.0, 0.0, 0.0]
std = [1.0, 1.0, 1.0]
[learner]
clusterer = {{ kind = "agg-var", threshold = 1.0 }}
rehearsal = {{ kind = "gaussian" }}
classifier = {{ kind = "linear" }}
[protocol]
increments = 2
seeds = [0]
[[strategies]]
kind = "margin"
"#,
            data.display(),
            model.display()
        ),
    )
    .unwrap();
    let out = curio(dir.path())
        .args(["extract", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(dir.path().join("f.safetensors"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("not finite") && err.contains("d2-2.png") && err.contains("onnx"),
        "{err}"
    );
    // The cache key follows the model file's content: another model at the same path is
    // another feature file.
    let registry = Registry::with_builtins();
    let config = curio_eval::EvalConfig::load(&cfg).unwrap();
    let cache = dir.path().join("cache");
    let key = || {
        curio_eval::Extraction::new(&config, &cache, &registry)
            .unwrap()
            .job()
            .cache_path(&cache)
    };
    let before = key();
    one_op_model(&py, "Sqrt", &model);
    let after = key();
    assert_ne!(before, after);
    // With Sqrt every value is finite: the extraction goes through.
    let ok = curio(dir.path())
        .args(["extract", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(dir.path().join("f.safetensors"))
        .output()
        .unwrap();
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let f = curio_features::load(&dir.path().join("f.safetensors")).unwrap();
    assert_eq!(f.meta.backbone, "onnx");
    assert_eq!(f.features.ncols(), 3);
    // An operator tract lacks is refused before any image is read, naming it and its node.
    one_op_model(&py, "Det", &model);
    let bad = curio(dir.path())
        .args(["extract", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(dir.path().join("g.safetensors"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(
        !bad.status.success() && err.contains("operator `Det`") && err.contains("model.onnx"),
        "{err}"
    );
}
