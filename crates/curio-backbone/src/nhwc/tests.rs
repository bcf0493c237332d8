//! The engine's unit tests: its fast paths against the plain ones, bit for bit.

use super::*;
use crate::layers::ConvSpec;
use candle_core::{DType, Device};
use std::collections::HashMap;

/// A ConvBn with random weights and batch-norm statistics.
fn conv(cin: usize, cout: usize, k: usize, stride: usize, dw: bool, pad: Padding) -> ConvBn {
    let dev = Device::Cpu;
    let g = if dw { 1 } else { cin };
    let pos = |n: usize| Tensor::rand(0.5f32, 1.5, n, &dev).unwrap();
    let mut t = HashMap::new();
    t.insert(
        "c.weight".to_string(),
        Tensor::randn(0f32, 0.3, (cout, g, k, k), &dev).unwrap(),
    );
    t.insert("b.weight".to_string(), pos(cout));
    t.insert(
        "b.bias".to_string(),
        Tensor::randn(0f32, 0.5, cout, &dev).unwrap(),
    );
    t.insert(
        "b.running_mean".to_string(),
        Tensor::randn(0f32, 0.5, cout, &dev).unwrap(),
    );
    t.insert("b.running_var".to_string(), pos(cout));
    let vb = candle_nn::VarBuilder::from_tensors(t, DType::F32, &dev);
    let spec = ConvSpec {
        cin,
        cout,
        k,
        stride,
        depthwise: dw,
        padding: pad,
        act: Act::Relu6,
        eps: 1e-3,
    };
    ConvBn::load(vb.pp("c"), vb.pp("b"), spec).unwrap()
}

#[test]
fn a_banded_block_gives_the_bits_of_the_whole_maps() {
    // Stride 1 and 2, both paddings, maps of several bands with a short last one.
    for (cin, exp, k, stride, pad, h, w) in [
        (16, 96, 3, 2, Padding::TfSame, 33, 29),
        (24, 144, 5, 1, Padding::Symmetric, 20, 19),
        (8, 48, 5, 2, Padding::TfSame, 18, 40),
        (24, 72, 3, 1, Padding::Symmetric, 9, 7),
    ] {
        let e = Pointwise::from_conv(&conv(cin, exp, 1, 1, false, Padding::TfSame)).unwrap();
        let block = Block {
            expand: Some(e.clone()),
            depthwise: Depthwise::from_conv(&conv(exp, exp, k, stride, true, pad)).unwrap(),
            project: Pointwise::from_conv(&conv(exp, cin, 1, 1, false, pad)).unwrap(),
            residual: stride == 1,
        };
        let x = map(h, w, cin);
        let banded = block.banded(&e, &x);
        let whole = block.depthwise.run(&e.run(&x, None));
        assert_eq!((banded.h, banded.w, banded.c), (whole.h, whole.w, whole.c));
        let same = same_bits(&banded.data, &whole.data);
        assert!(same, "k {k}, stride {stride}, {h}x{w}: the bands differ");
    }
}

/// The same values, bit for bit (NaN included), and as many.
fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

fn map(h: usize, w: usize, c: usize) -> Map {
    let values = Tensor::randn(0f32, 1.0, h * w * c, &Device::Cpu).unwrap();
    let mut data = Buf::new(h * w * c);
    data.copy_from_slice(&values.to_vec1::<f32>().unwrap());
    Map {
        n: 1,
        h,
        w,
        c,
        data,
    }
}

#[test]
fn the_vector_kernels_give_the_bits_of_the_scalar_sums() {
    // Depthwise: maps of border pixels only (4x4, 5x5 kernel) and of both kinds.
    for (c, k, stride, pad, h, w) in [
        (1152, 5, 1, Padding::TfSame, 4, 4),
        (48, 3, 2, Padding::TfSame, 7, 9),
        (80, 5, 1, Padding::Symmetric, 9, 8),
        (32, 5, 2, Padding::Symmetric, 8, 8),
    ] {
        let d = Depthwise::from_conv(&conv(c, c, k, stride, true, pad)).unwrap();
        let x = map(h, w, c);
        let fast = d.run(&x);
        let p = pad_for(pad, h, w, k, stride);
        let mut want = vec![0f32; fast.data.len()];
        for (i, out) in want.chunks_exact_mut(c).enumerate() {
            let (oy, ox) = (i / fast.w, i % fast.w);
            let y0 = oy * stride;
            let rows = p.top.saturating_sub(y0)..k.min((h + p.top).saturating_sub(y0));
            d.pixel::<true>(x.plane(0), p, oy, ox, rows, out);
        }
        let same = same_bits(&want, &fast.data);
        assert!(same, "depthwise {c} channels, k {k}, {h}x{w}");
    }
    // The bias pass: two registers and a tail per row, with a residual, on values at the
    // clamp's edges, -0.0 and NaN.
    let c = 40;
    let edge = [-0.0f32, 0.0, -1.0, 6.0, 7.5, f32::NAN, 3.25, -0.0];
    let bias: Vec<f32> = (0..c)
        .map(|j| {
            if j % 3 == 0 {
                0.0
            } else {
                j as f32 * 0.1 - 2.0
            }
        })
        .collect();
    let rows: Vec<f32> = (0..5 * c)
        .map(|i| edge[i % edge.len()] + (i % 7) as f32 * 0.5 * ((i % 2) as f32))
        .collect();
    let residual: Vec<f32> = (0..5 * c).map(|i| edge[(i + 3) % edge.len()]).collect();
    for act in [Act::Relu6, Act::None] {
        for res in [None, Some(&residual[..])] {
            let mut fast = rows.clone();
            bias_act(&mut fast, &bias, act, res);
            let want: Vec<f32> = rows
                .iter()
                .enumerate()
                .map(|(i, v)| {
                    let a = activate(v + bias[i % c], act);
                    res.map_or(a, |r| a + r[i])
                })
                .collect();
            let same = same_bits(&want, &fast);
            assert!(same, "bias pass, {act:?}, residual {}", res.is_some());
        }
    }
}

/// [`the_vector_kernels_give_the_bits_of_the_scalar_sums`] with `CURIO_KERNELS=avx2`, in a
/// process of its own: the AVX2 paths, which an AVX-512 CPU does not otherwise run.
#[test]
fn the_avx2_kernels_give_the_bits_of_the_scalar_sums() {
    let name = "nhwc::tests::the_vector_kernels_give_the_bits_of_the_scalar_sums";
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", name, "--test-threads", "1"])
        .env(curio_core::kernels::VAR, "avx2")
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && text.contains("1 passed"), "{text}");
}
