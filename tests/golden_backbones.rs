//! The real backbones against the independent NumPy reference in `../shared/golden/`.

use candle_core::{Device, Tensor};
use curio_backbone::{Backbone, BackboneKind};
use curio_core::FeatureExtractor;
use curio_tests::{read_f32, shared_path, test_weights};

fn backbone(kind: BackboneKind) -> Backbone {
    let w = test_weights(kind.name());
    Backbone::load(kind, &w, kind.preprocessing(128, None)).unwrap()
}

fn cosine(a: &[f32], b: &[f32]) -> f64 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum();
    let na: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    dot / (na * nb)
}

fn check(kind: BackboneKind) {
    let Some(dir) = shared_path("golden") else {
        return;
    };
    let net = backbone(kind);
    for img in ["chelsea", "coffee"] {
        let input = read_f32(&dir.join(format!("{img}-{}-input.f32", kind.name())));
        let want = read_f32(&dir.join(format!("{img}-{}-features.f32", kind.name())));
        let x = Tensor::from_vec(input, (1, 3, 128, 128), &Device::Cpu).unwrap();
        let got: Vec<f32> = net
            .features_tensor(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(got.len(), want.len());
        let max = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        println!("{} {img}: max abs diff {max:.2e}", kind.name());
        assert!(max < 1e-4, "{} {img}: max abs diff {max}", kind.name());
        // End to end from the PNG.
        let png = image::open(dir.join(format!("{img}-128.png")))
            .unwrap()
            .to_rgb8();
        let f = net.extract(&[png]).unwrap();
        let c = cosine(f.as_slice().unwrap(), &want);
        println!("{} {img}: cosine from PNG {c:.5}", kind.name());
        assert!(c >= 0.99, "{} {img}: cosine {c}", kind.name());
    }
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn efficientnet_lite0_matches_reference_features() {
    check(BackboneKind::EfficientnetLite0);
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn mobilenet_v2_matches_reference_features() {
    check(BackboneKind::MobilenetV2);
}

#[test]
#[cfg_attr(
    curio_shared_absent,
    ignore = "../shared is absent (CURIO_SKIP_MISSING_DATA)"
)]
fn efficientnet_lite0_head_recognises_the_images() {
    let Some(dir) = shared_path("golden") else {
        return;
    };
    let net = backbone(BackboneKind::EfficientnetLite0);
    let top5 = |img: &str| -> Vec<usize> {
        let input = read_f32(&dir.join(format!("{img}-efficientnet-lite0-input.f32")));
        let x = Tensor::from_vec(input, (1, 3, 128, 128), &Device::Cpu).unwrap();
        let logits: Vec<f32> = net
            .imagenet_logits(&net.features_tensor(&x).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let mut idx: Vec<usize> = (0..logits.len()).collect();
        idx.sort_by(|&a, &b| logits[b].partial_cmp(&logits[a]).unwrap());
        idx.truncate(5);
        idx
    };
    let chelsea = top5("chelsea");
    let coffee = top5("coffee");
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap();
    println!("chelsea {chelsea:?}  coffee {coffee:?}");
    assert_eq!(chelsea[0], 285);
    assert!(coffee.contains(&967));
    let want: Vec<usize> = expected["chelsea/efficientnet-lite0"]["top5"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    assert_eq!(chelsea, want);
}

/// The channels-last engine against the candle layers it replaced, on odd sizes (TF SAME padding
/// differs on every side there) and a batch of several images.
fn engine_matches_candle_layers(kind: BackboneKind) {
    let net = backbone(kind);
    for (n, h, w) in [(3, 97, 83), (1, 32, 32), (2, 128, 128)] {
        let x = Tensor::randn(0f32, 1.0, (n, 3, h, w), &Device::Cpu).unwrap();
        let fast = net.features_tensor(&x).unwrap();
        let reference = net.features_reference(&x).unwrap();
        assert_eq!(fast.dims(), reference.dims());
        let max = (fast - reference)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        println!(
            "{} {n}x{h}x{w} ({}): max abs diff {max:.2e}",
            kind.name(),
            curio_core::kernels::describe()
        );
        assert!(
            max < 1e-4,
            "{} {n}x{h}x{w}: max abs diff {max}",
            kind.name()
        );
    }
}

#[test]
fn efficientnet_lite0_engine_matches_candle_layers() {
    engine_matches_candle_layers(BackboneKind::EfficientnetLite0);
}

#[test]
fn mobilenet_v2_engine_matches_candle_layers() {
    engine_matches_candle_layers(BackboneKind::MobilenetV2);
}

/// The engine runs the late blocks of a batch's images together (one matrix product over all
/// of their pixels); each image must still get the bits it gets alone.
fn a_batch_gives_each_image_its_bits_alone(kind: BackboneKind) {
    let net = backbone(kind);
    for (n, h, w) in [(11, 128, 128), (5, 97, 83), (2, 64, 64)] {
        let x = Tensor::randn(0f32, 1.0, (n, 3, h, w), &Device::Cpu).unwrap();
        let batch: Vec<Vec<f32>> = net.features_tensor(&x).unwrap().to_vec2().unwrap();
        for (i, row) in batch.iter().enumerate() {
            let one = x.narrow(0, i, 1).unwrap();
            let alone: Vec<f32> = net
                .features_tensor(&one)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let same = row
                .iter()
                .zip(&alone)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "{} {n}x{h}x{w}: image {i} differs", kind.name());
        }
    }
}

#[test]
fn efficientnet_lite0_batch_gives_each_image_its_bits_alone() {
    a_batch_gives_each_image_its_bits_alone(BackboneKind::EfficientnetLite0);
}

#[test]
fn mobilenet_v2_batch_gives_each_image_its_bits_alone() {
    a_batch_gives_each_image_its_bits_alone(BackboneKind::MobilenetV2);
}

/// Runs test `name` of this binary again in a process of its own with `CURIO_KERNELS` set to
/// `kernels`, and returns what it printed once it has passed.
fn rerun(name: &str, kernels: &str) -> String {
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", name, "--nocapture", "--test-threads", "1"])
        .env(curio_core::kernels::VAR, kernels)
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{kernels}: {text}");
    assert!(text.contains("1 passed"), "{kernels}: {text}");
    text
}

/// The portable kernels (`CURIO_KERNELS=portable`, the scalar depthwise paths) against the
/// candle layers: this test binary run again in a process of its own with the variable set.
#[test]
fn portable_kernels_match_candle_layers() {
    for name in [
        "efficientnet_lite0_engine_matches_candle_layers",
        "mobilenet_v2_engine_matches_candle_layers",
    ] {
        let text = rerun(name, "portable");
        assert!(text.contains("curio portable): max abs diff"), "{text}");
    }
}

/// The AVX2 paths (`CURIO_KERNELS=avx2`; on a CPU without AVX-512 they are what runs anyway)
/// against the candle layers, and a batch against its images alone, bit for bit.
#[test]
fn avx2_kernels_match_candle_layers_and_keep_a_batch_s_bits() {
    for name in [
        "efficientnet_lite0_engine_matches_candle_layers",
        "mobilenet_v2_engine_matches_candle_layers",
        "efficientnet_lite0_batch_gives_each_image_its_bits_alone",
        "mobilenet_v2_batch_gives_each_image_its_bits_alone",
    ] {
        let text = rerun(name, "avx2");
        if name.contains("engine") {
            assert!(text.contains("curio avx2): max abs diff"), "{text}");
        }
    }
}
