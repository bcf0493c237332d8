//! ResNet-18 with weights this test writes (torchvision names), checked against a naive f64
//! forward pass written here independently of the candle model.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use curio_backbone::{Backbone, BackboneKind};
use rand::{Rng, SeedableRng};

struct W {
    t: HashMap<String, (Vec<usize>, Vec<f32>)>,
    rng: rand::rngs::StdRng,
}

impl W {
    fn conv(&mut self, name: &str, cout: usize, cin: usize, k: usize) {
        let scale = (2.0 / (cin * k * k) as f32).sqrt();
        let v = (0..cout * cin * k * k)
            .map(|_| self.rng.gen_range(-1.0f32..1.0) * scale)
            .collect();
        self.t
            .insert(format!("{name}.weight"), (vec![cout, cin, k, k], v));
    }
    fn bn(&mut self, name: &str, c: usize) {
        let mut g = |lo: f32, hi: f32| {
            (0..c)
                .map(|_| self.rng.gen_range(lo..hi))
                .collect::<Vec<f32>>()
        };
        let (w, b, m, v) = (g(0.5, 1.5), g(-0.2, 0.2), g(-0.1, 0.1), g(0.5, 2.0));
        for (suffix, val) in [
            ("weight", w),
            ("bias", b),
            ("running_mean", m),
            ("running_var", v),
        ] {
            self.t.insert(format!("{name}.{suffix}"), (vec![c], val));
        }
    }
    fn get(&self, name: &str) -> &[f32] {
        &self.t[name].1
    }
}

/// Naive convolution, NCHW with N = 1, symmetric zero padding, f64.
#[allow(clippy::too_many_arguments)]
fn conv(
    x: &[f64],
    c: usize,
    h: usize,
    w: &[f32],
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
) -> (Vec<f64>, usize) {
    let oh = (h + 2 * pad - k) / stride + 1;
    let mut out = vec![0f64; cout * oh * oh];
    for o in 0..cout {
        for oy in 0..oh {
            for ox in 0..oh {
                let mut s = 0f64;
                for i in 0..c {
                    for ky in 0..k {
                        for kx in 0..k {
                            let (iy, ix) = (
                                (oy * stride + ky) as isize - pad as isize,
                                (ox * stride + kx) as isize - pad as isize,
                            );
                            if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < h {
                                s += x[(i * h + iy as usize) * h + ix as usize]
                                    * w[((o * c + i) * k + ky) * k + kx] as f64;
                            }
                        }
                    }
                }
                out[(o * oh + oy) * oh + ox] = s;
            }
        }
    }
    (out, oh)
}

fn bn(x: &mut [f64], c: usize, wt: &W, name: &str, relu: bool) {
    let n = x.len() / c;
    let (g, b, m, v) = (
        wt.get(&format!("{name}.weight")),
        wt.get(&format!("{name}.bias")),
        wt.get(&format!("{name}.running_mean")),
        wt.get(&format!("{name}.running_var")),
    );
    for ch in 0..c {
        for val in &mut x[ch * n..(ch + 1) * n] {
            *val =
                (*val - m[ch] as f64) / (v[ch] as f64 + 1e-5).sqrt() * g[ch] as f64 + b[ch] as f64;
            if relu {
                *val = val.max(0.0);
            }
        }
    }
}

fn reference(wt: &W, input: &[f64], size: usize) -> Vec<f64> {
    let (mut x, mut h) = conv(input, 3, size, wt.get("conv1.weight"), 64, 7, 2, 3);
    bn(&mut x, 64, wt, "bn1", true);
    // Max pool 3x3, stride 2, padding 1 (padding never wins: inputs are >= 0).
    let ph = (h + 2 - 3) / 2 + 1;
    let mut p = vec![0f64; 64 * ph * ph];
    for c in 0..64 {
        for oy in 0..ph {
            for ox in 0..ph {
                let mut m = f64::NEG_INFINITY;
                for ky in 0..3 {
                    for kx in 0..3 {
                        let (iy, ix) = ((oy * 2 + ky) as isize - 1, (ox * 2 + kx) as isize - 1);
                        if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < h {
                            m = m.max(x[(c * h + iy as usize) * h + ix as usize]);
                        }
                    }
                }
                p[(c * ph + oy) * ph + ox] = m;
            }
        }
    }
    let (mut x, mut cin) = (p, 64);
    h = ph;
    for (li, cout) in [64usize, 128, 256, 512].into_iter().enumerate() {
        for bi in 0..2 {
            let pre = format!("layer{}.{bi}", li + 1);
            let stride = if bi == 0 && li > 0 { 2 } else { 1 };
            let (mut y, oh) = conv(
                &x,
                cin,
                h,
                wt.get(&format!("{pre}.conv1.weight")),
                cout,
                3,
                stride,
                1,
            );
            bn(&mut y, cout, wt, &format!("{pre}.bn1"), true);
            let (mut y, _) = conv(
                &y,
                cout,
                oh,
                wt.get(&format!("{pre}.conv2.weight")),
                cout,
                3,
                1,
                1,
            );
            bn(&mut y, cout, wt, &format!("{pre}.bn2"), false);
            let skip = if stride != 1 || cin != cout {
                let (mut s, _) = conv(
                    &x,
                    cin,
                    h,
                    wt.get(&format!("{pre}.downsample.0.weight")),
                    cout,
                    1,
                    stride,
                    0,
                );
                bn(&mut s, cout, wt, &format!("{pre}.downsample.1"), false);
                s
            } else {
                x.clone()
            };
            x = y.iter().zip(&skip).map(|(a, b)| (a + b).max(0.0)).collect();
            cin = cout;
            h = oh;
        }
    }
    (0..512)
        .map(|c| x[c * h * h..(c + 1) * h * h].iter().sum::<f64>() / (h * h) as f64)
        .collect()
}

fn weights() -> W {
    let mut w = W {
        t: HashMap::new(),
        rng: rand::rngs::StdRng::seed_from_u64(18),
    };
    w.conv("conv1", 64, 3, 7);
    w.bn("bn1", 64);
    let mut cin = 64;
    for (li, cout) in [64usize, 128, 256, 512].into_iter().enumerate() {
        for bi in 0..2 {
            let pre = format!("layer{}.{bi}", li + 1);
            w.conv(
                &format!("{pre}.conv1"),
                cout,
                if bi == 0 { cin } else { cout },
                3,
            );
            w.bn(&format!("{pre}.bn1"), cout);
            w.conv(&format!("{pre}.conv2"), cout, cout, 3);
            w.bn(&format!("{pre}.bn2"), cout);
            if bi == 0 && li > 0 {
                w.conv(&format!("{pre}.downsample.0"), cout, cin, 1);
                w.bn(&format!("{pre}.downsample.1"), cout);
            }
        }
        cin = cout;
    }
    w
}

fn save(w: &W, path: &std::path::Path) {
    let map: HashMap<String, Tensor> =
        w.t.iter()
            .map(|(k, (shape, v))| {
                (
                    k.clone(),
                    Tensor::from_slice(v, shape.as_slice(), &Device::Cpu).unwrap(),
                )
            })
            .collect();
    candle_core::safetensors::save(&map, path).unwrap();
}

#[test]
fn resnet18_matches_an_independent_forward_pass() {
    let w = weights();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet18.safetensors");
    save(&w, &path);
    let kind = BackboneKind::Resnet18;
    let net = Backbone::load(kind, &path, kind.preprocessing(32, None)).unwrap();
    let size = 32;
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let input: Vec<f32> = (0..3 * size * size)
        .map(|_| rng.gen_range(-2.0f32..2.0))
        .collect();
    let x = Tensor::from_slice(&input, (1, 3, size, size), &Device::Cpu).unwrap();
    let got: Vec<f32> = net
        .features_tensor(&x)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let want = reference(
        &w,
        &input.iter().map(|&v| v as f64).collect::<Vec<_>>(),
        size,
    );
    assert_eq!(got.len(), 512);
    let scale = want.iter().map(|v| v.abs()).fold(0.0, f64::max);
    let max = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (*a as f64 - b).abs())
        .fold(0.0, f64::max);
    println!("resnet18: max abs diff {max:.2e} (feature scale {scale:.2})");
    assert!(scale > 0.1, "degenerate reference");
    assert!(max < 1e-3 * scale.max(1.0), "max abs diff {max}");
}

#[test]
fn a_wrong_shape_or_missing_tensor_is_named() {
    let mut w = weights();
    w.t.get_mut("layer2.0.conv1.weight").unwrap().0 = vec![128, 32, 3, 3];
    w.t.get_mut("layer2.0.conv1.weight")
        .unwrap()
        .1
        .truncate(128 * 32 * 9);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.safetensors");
    save(&w, &path);
    let kind = BackboneKind::Resnet18;
    let e = Backbone::load(kind, &path, kind.preprocessing(32, None))
        .unwrap_err()
        .to_string();
    assert!(e.contains("layer2.0.conv1.weight"), "{e}");
    let mut w = weights();
    w.t.remove("layer4.1.bn2.running_var");
    save(&w, &path);
    let e = Backbone::load(kind, &path, kind.preprocessing(32, None))
        .unwrap_err()
        .to_string();
    assert!(e.contains("layer4.1.bn2.running_var"), "{e}");
}

#[test]
fn the_registry_builds_the_same_backbone_from_a_config_section() {
    let w = weights();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet18.safetensors");
    save(&w, &path);
    let section: curio_registry::Component = toml::from_str(&format!(
        "kind = \"resnet18\"\ninput_size = 32\nweights = {:?}\n",
        path.display().to_string()
    ))
    .unwrap();
    let registry = curio_registry::Registry::with_builtins();
    let net = registry.backbone(&section).unwrap();
    let direct = Backbone::load(
        BackboneKind::Resnet18,
        &path,
        BackboneKind::Resnet18.preprocessing(32, None),
    )
    .unwrap();
    let img = image::RgbImage::from_fn(32, 32, |x, y| image::Rgb([x as u8 * 7, y as u8 * 5, 90]));
    use curio_core::FeatureExtractor;
    assert_eq!(
        net.extract(std::slice::from_ref(&img)).unwrap(),
        direct.extract(&[img]).unwrap()
    );
    assert_eq!(net.fingerprint().len(), 64, "sha256 of the weight file");
    let bad: curio_registry::Component =
        toml::from_str("kind = \"resnet18\"\ninput_sise = 32\n").unwrap();
    let e = registry.backbone(&bad).err().unwrap().to_string();
    assert!(e.contains("input_sise"), "{e}");
    let e = registry
        .backbone(&curio_registry::Component::kind("vgg16"))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("vgg16") && e.contains("efficientnet-lite0"),
        "{e}"
    );
}
