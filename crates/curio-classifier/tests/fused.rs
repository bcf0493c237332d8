//! The fused training step against the step as first written (candle ops), on random problems.

use candle_core::{Device, Tensor};
use curio_classifier::fused::{stride, Batch, Simd, SoftmaxSgd};
use curio_classifier::ops::{matmul_nt, matmul_tn, softmax_grad, SgdStep};
use curio_classifier::{LinearHead, LinearHeadParams, SgdMomentumConfig};
use curio_core::{Checked, Classifier, ClusterMemory, FitInPlace, TrainingSet};
use ndarray::Array2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

struct Problem {
    n: usize,
    d: usize,
    c: usize,
    x: Vec<f32>,      // n x (d + 1), bias column last
    padded: Vec<f32>, // n x stride(d)
    labels: Vec<u32>,
    w: Vec<f32>, // c x (d + 1)
}

fn problem(n: usize, d: usize, c: usize, seed: u64) -> Problem {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s = stride(d);
    let mut x = Vec::new();
    let mut padded = vec![0f32; n * s];
    for i in 0..n {
        for j in 0..d {
            let v: f32 = rng.gen_range(-2.0..2.0);
            x.push(v);
            padded[i * s + j] = v;
        }
        x.push(1.0);
        padded[i * s + d] = 1.0;
    }
    let labels = (0..n).map(|_| rng.gen_range(0..c as u32)).collect();
    let w = (0..c * (d + 1)).map(|_| rng.gen_range(-0.5..0.5)).collect();
    Problem {
        n,
        d,
        c,
        x,
        padded,
        labels,
        w,
    }
}

fn pad(w: &[f32], c: usize, d: usize) -> Vec<f32> {
    let s = stride(d);
    let mut out = vec![0f32; c * s];
    for k in 0..c {
        out[k * s..k * s + d + 1].copy_from_slice(&w[k * (d + 1)..(k + 1) * (d + 1)]);
    }
    out
}

fn unpad(w: &[f32], c: usize, d: usize) -> Vec<f32> {
    let s = stride(d);
    (0..c)
        .flat_map(|k| w[k * s..k * s + d + 1].iter().copied())
        .collect()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// The reference gradient `(softmax(x Wᵀ) - onehot)ᵀ x / b` for `rows`, with candle ops.
fn reference_gradient(p: &Problem, w: &Tensor, rows: &[u32]) -> (Tensor, Tensor) {
    let dev = Device::Cpu;
    let x = Tensor::from_slice(&p.x, (p.n, p.d + 1), &dev).unwrap();
    let idx = Tensor::from_slice(rows, rows.len(), &dev).unwrap();
    let xb = x.index_select(&idx, 0).unwrap();
    let mut onehot = vec![0f32; rows.len() * p.c];
    for (i, &r) in rows.iter().enumerate() {
        onehot[i * p.c + p.labels[r as usize] as usize] = 1.0;
    }
    let t = Tensor::from_vec(onehot, (rows.len(), p.c), &dev).unwrap();
    let g = softmax_grad(&matmul_nt(&xb, w).unwrap(), &t).unwrap();
    (matmul_tn(&g, &xb).unwrap(), xb)
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

// Shapes that hit every remainder: rows not a multiple of the row tile, classes not a multiple
// of the class tile, d + 1 not a multiple of the lane width, a last partial batch.
const SHAPES: [(usize, usize, usize, usize); 5] = [
    (64, 512, 10, 64),
    (37, 13, 3, 7),
    (10, 7, 1, 10),
    (100, 31, 9, 33),
    (5, 64, 50, 5),
];

/// Every kernel this CPU runs, the portable one included.
fn kernels() -> Vec<Simd> {
    [Simd::Portable, Simd::Avx2, Simd::Avx512]
        .into_iter()
        .filter(|&k| k <= Simd::best())
        .collect()
}

#[test]
fn gradients_match_the_reference_within_1e5() {
    let dev = Device::Cpu;
    for (seed, &(n, d, c, batch)) in SHAPES.iter().enumerate() {
        let p = problem(n, d, c, seed as u64);
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        let mut rows: Vec<u32> = (0..n as u32).collect();
        rand::seq::SliceRandom::shuffle(rows.as_mut_slice(), &mut rng);
        let rows = &rows[..batch.min(n)];
        let w = Tensor::from_slice(&p.w, (c, d + 1), &dev).unwrap();
        let (want, _) = reference_gradient(&p, &w, rows);
        for simd in kernels() {
            let mut m = SoftmaxSgd::new(
                pad(&p.w, c, d),
                c,
                stride(d),
                batch,
                SgdMomentumConfig::default(),
            )
            .with_simd(simd);
            let got = m.gradient(Batch {
                x: &p.padded,
                rows,
                labels: &p.labels,
            });
            let s = stride(d);
            for k in 0..c {
                assert!(got[k * s + d + 1..(k + 1) * s].iter().all(|&v| v == 0.0));
            }
            let diff = max_diff(&unpad(got, c, d), &flat(&want));
            assert!(
                diff < 1e-5,
                "{simd:?}, shape {n}x{d}x{c}: gradient differs by {diff}"
            );
        }
        // One class: softmax is 1 everywhere and the gradient 0, as it should be.
        let nontrivial = flat(&want).iter().any(|v| v.abs() > 1e-3);
        assert_eq!(nontrivial, c > 1, "shape {n}x{d}x{c}");
    }
}

/// The default (momentum 0.9), and plain SGD with a larger weight decay.
fn configs() -> [SgdMomentumConfig; 2] {
    [
        SgdMomentumConfig::default(),
        SgdMomentumConfig {
            lr: 0.05,
            momentum: 0.0,
            weight_decay: 0.01,
        },
    ]
}

#[test]
fn updates_with_momentum_and_decay_match_the_reference_within_1e5() {
    let dev = Device::Cpu;
    for (seed, &(n, d, c, batch)) in SHAPES.iter().enumerate() {
        for cfg in configs() {
            for simd in kernels() {
                let p = problem(n, d, c, 10 + seed as u64);
                let mut w = Tensor::from_slice(&p.w, (c, d + 1), &dev).unwrap();
                let reference = SgdStep::new(cfg);
                let mut m =
                    SoftmaxSgd::new(pad(&p.w, c, d), c, stride(d), batch, cfg).with_simd(simd);
                let order: Vec<u32> = (0..n as u32).rev().collect();
                // Three passes, so the momentum buffer is used after its first step.
                for _ in 0..3 {
                    for rows in order.chunks(batch) {
                        let (g, _) = reference_gradient(&p, &w, rows);
                        w = reference.apply(&w, &g).unwrap();
                        m.step(Batch {
                            x: &p.padded,
                            rows,
                            labels: &p.labels,
                        });
                        let diff = max_diff(&unpad(m.weights(), c, d), &flat(&w));
                        assert!(
                            diff < 1e-5,
                            "{simd:?}, shape {n}x{d}x{c}, {cfg:?}: weights differ by {diff}"
                        );
                    }
                }
                assert!(
                    c == 1 || max_diff(&flat(&w), &p.w) > 1e-3,
                    "the weights moved"
                );
            }
        }
    }
}

#[test]
fn a_pass_on_two_threads_gives_the_bits_of_one() {
    // The shapes above, plus odd class counts on either side of the split and a batch of 2.
    let shapes =
        SHAPES
            .iter()
            .copied()
            .chain([(300, 40, 2, 2), (257, 100, 5, 16), (129, 17, 7, 64)]);
    for (seed, (n, d, c, batch)) in shapes.enumerate() {
        let p = problem(n, d, c, 30 + seed as u64);
        for cfg in configs() {
            for simd in kernels() {
                let model = |threads| {
                    SoftmaxSgd::new(pad(&p.w, c, d), c, stride(d), batch, cfg)
                        .with_simd(simd)
                        .with_threads(threads)
                };
                let (mut one, mut two) = (model(1), model(2));
                let mut rng = ChaCha8Rng::seed_from_u64(seed as u64);
                let mut order: Vec<u32> = (0..n as u32).collect();
                // Three passes: the first step starts the momentum buffer, the rest use it.
                for _ in 0..3 {
                    rand::seq::SliceRandom::shuffle(order.as_mut_slice(), &mut rng);
                    one.pass(&p.padded, &order, batch, &p.labels);
                    two.pass(&p.padded, &order, batch, &p.labels);
                    let differ = one
                        .weights()
                        .iter()
                        .zip(two.weights())
                        .position(|(a, b)| a.to_bits() != b.to_bits());
                    assert_eq!(
                        differ, None,
                        "{simd:?}, shape {n}x{d}x{c}, batch {batch}, {cfg:?}: the first weight that differs"
                    );
                }
                assert!(
                    c == 1 || max_diff(&unpad(two.weights(), c, d), &p.w) > 1e-3,
                    "the weights moved"
                );
            }
        }
    }
}

fn training_set(seed: u64) -> TrainingSet {
    let p = problem(300, 20, 4, seed);
    let x = Array2::from_shape_fn((p.n, p.d), |(i, j)| {
        p.x[i * (p.d + 1) + j] + p.labels[i] as f32
    });
    TrainingSet {
        x,
        y: p.labels.iter().map(|&y| y as usize).collect(),
        n_classes: p.c,
    }
}

#[test]
fn a_fitted_head_matches_the_reference_training_and_reruns_bit_for_bit() {
    let data = training_set(3);
    let params = LinearHeadParams {
        epochs: 5,
        batch_size: 16,
        ..Default::default()
    };
    let memory = ClusterMemory {
        dim: 20,
        classes: Vec::new(),
    };
    let fit = |seed| {
        let mut head = params.check().unwrap();
        head.fit(&data, &memory, &mut ChaCha8Rng::seed_from_u64(seed))
            .unwrap();
        let l = head.layer().unwrap();
        (flat(l.weight()), flat(l.bias().unwrap()))
    };
    let (w, b) = fit(1);
    let reference = params
        .check()
        .unwrap()
        .train_reference(&data, &mut ChaCha8Rng::seed_from_u64(1))
        .unwrap();
    let (rw, rb) = (flat(reference.weight()), flat(reference.bias().unwrap()));
    // 95 steps; rounding differences may grow a little along the way.
    assert!(max_diff(&w, &rw) < 1e-4, "{}", max_diff(&w, &rw));
    assert!(max_diff(&b, &rb) < 1e-4, "{}", max_diff(&b, &rb));
    assert_eq!(
        (w.clone(), b.clone()),
        fit(1),
        "a rerun gives the same bits"
    );
    assert_ne!(w, fit(2).0, "another seed, other weights");
}

#[test]
fn a_large_head_fitted_on_two_threads_has_the_bits_of_one_fitted_inside_rayon() {
    // Enough rows for two threads outside rayon's workers; inside them, one.
    let n = curio_classifier::fused::TWO_THREADS_FROM + 1000;
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let data = TrainingSet {
        x: Array2::from_shape_fn((n, 24), |_| rng.gen_range(-2.0f32..2.0)),
        y: (0..n).map(|i| i % 5).collect(),
        n_classes: 5,
    };
    let memory = ClusterMemory {
        dim: 24,
        classes: Vec::new(),
    };
    let params = LinearHeadParams {
        epochs: 2,
        ..Default::default()
    };
    let fit = || {
        let mut head = params.check().unwrap();
        head.fit(&data, &memory, &mut ChaCha8Rng::seed_from_u64(1))
            .unwrap();
        let l = head.layer().unwrap();
        (flat(l.weight()), flat(l.bias().unwrap()))
    };
    assert_eq!(curio_classifier::fused::threads_for(n), 2.min(cores()));
    let here = fit();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let (threads, inside) = pool.install(|| (curio_classifier::fused::threads_for(n), fit()));
    assert_eq!(threads, 1);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&here.0), bits(&inside.0), "weights");
    assert_eq!(bits(&here.1), bits(&inside.1), "biases");
}

fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// A head fitted for one epoch on the first rows of `n` random `d`-d rows of `c` classes,
/// and all the rows.
fn head_on_random_rows(n: usize, d: usize, c: usize, seed: u64) -> (LinearHead, Array2<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x = Array2::from_shape_fn((n, d), |_| rng.gen_range(-2.0f32..2.0));
    let m = n.min(500);
    let data = TrainingSet {
        x: x.slice(ndarray::s![..m, ..]).to_owned(),
        y: (0..m).map(|_| rng.gen_range(0..c)).collect(),
        n_classes: c,
    };
    let memory = ClusterMemory {
        dim: d,
        classes: Vec::new(),
    };
    let mut head = LinearHeadParams {
        epochs: 1,
        ..Default::default()
    }
    .check()
    .unwrap();
    head.fit(&data, &memory, &mut rng).unwrap();
    (head, x)
}

/// The positions at which two runs of floats differ in their bits.
fn bits_differ(a: &[f32], b: &[f32]) -> usize {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .filter(|(x, y)| x.to_bits() != y.to_bits())
        .count()
}

/// Predictions go through candle in chunks of rows (no copy of the whole test set); they must
/// equal, bit for bit, one forward pass over all rows, including a last chunk that takes the
/// remainder.
#[test]
fn chunked_predictions_equal_one_pass_over_all_rows() {
    let (n, d, c) = (9_000, 40, 6);
    let (head, x) = head_on_random_rows(n, d, c, 11);
    let got = head.predict_proba(x.view()).unwrap();
    assert_eq!(got.dim(), (n, c));
    let t = Tensor::from_slice(x.as_slice().unwrap(), (n, d), &Device::Cpu).unwrap();
    let logits = candle_nn::Module::forward(head.layer().unwrap(), &t).unwrap();
    let want: Vec<f32> = candle_nn::ops::softmax_last_dim(&logits)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let differ = bits_differ(got.as_slice().unwrap(), &want);
    assert_eq!(differ, 0, "{differ} of {} probabilities differ", n * c);
}

/// The head's logits come straight from the caller's memory (no tensor copy): the same bits as
/// candle's `Linear::forward`, and `predict` ranks as the probabilities do.
#[test]
fn logits_equal_candle_and_predictions_follow_the_probabilities() {
    for (n, d, c, seed) in [
        (9_000, 40, 6, 12),
        (3, 512, 10, 13),
        (1, 7, 2, 14),
        (5_000, 513, 3, 15),
    ] {
        let (head, x) = head_on_random_rows(n, d, c, seed);
        let got = head.logits(x.view()).unwrap();
        let t = Tensor::from_slice(x.as_slice().unwrap(), (n, d), &Device::Cpu).unwrap();
        let want: Vec<f32> = candle_nn::Module::forward(head.layer().unwrap(), &t)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let differ = bits_differ(&got, &want);
        assert_eq!(
            differ, 0,
            "{n}x{d}x{c}: {differ} logits differ from candle's"
        );
        let p = head.predict_proba(x.view()).unwrap();
        assert_eq!(
            head.predict(x.view()).unwrap(),
            curio_core::argmax_rows(p.view()),
            "{n}x{d}x{c}"
        );
    }
}

/// Increment 1's training set (classes 0-2) and increment 2's (all four classes).
fn two_increments() -> (TrainingSet, TrainingSet) {
    let all = training_set(5);
    let first: Vec<usize> = (0..all.y.len()).filter(|&i| all.y[i] < 3).collect();
    let three = TrainingSet {
        x: all.x.select(ndarray::Axis(0), &first),
        y: first.iter().map(|&i| all.y[i]).collect(),
        n_classes: 3,
    };
    (three, all)
}

#[test]
fn a_warm_start_continues_from_the_last_weights_and_a_rebuild_does_not() {
    let (three, all) = two_increments();
    let memory = ClusterMemory::default();
    // A learning rate so small that training barely moves the weights it starts from.
    let params = |warm_start| LinearHeadParams {
        lr: 1e-9,
        epochs: 3,
        warm_start,
        warm_epochs: 1,
        warm_keep: 1.0,
        ..Default::default()
    };
    let weights = |h: &LinearHead| flat(h.layer().unwrap().weight());
    for warm in [false, true] {
        let mut head = params(warm).check().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        head.fit(&three, &memory, &mut rng).unwrap();
        let before = weights(&head);
        head.fit(&all, &memory, &mut rng).unwrap();
        let after = weights(&head);
        assert_eq!(after.len(), 4 * 20);
        let moved = max_diff(&before, &after[..3 * 20]);
        if warm {
            assert!(moved < 1e-6, "the known classes' rows continue: {moved}");
        } else {
            assert!(moved > 1e-2, "a rebuild starts afresh: {moved}");
        }
    }
    // A warm start makes warm_epochs passes: one pass draws one shuffle, so a head continued
    // for one pass leaves the generator where a one-pass fit would.
    let mut warm = params(true).check().unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    warm.fit(&three, &memory, &mut rng).unwrap();
    let mut one = LinearHeadParams {
        epochs: 1,
        ..params(false)
    }
    .check()
    .unwrap();
    let mut other = ChaCha8Rng::seed_from_u64(2);
    LinearHeadParams {
        epochs: 3,
        ..params(false)
    }
    .check()
    .unwrap()
    .fit(&three, &memory, &mut other)
    .unwrap();
    warm.fit(&all, &memory, &mut rng).unwrap();
    one.fit(&all, &memory, &mut other).unwrap();
    assert_eq!(rng.gen::<u64>(), other.gen::<u64>());
    let e = LinearHeadParams {
        warm_epochs: 0,
        ..Default::default()
    }
    .check()
    .unwrap_err()
    .to_string();
    assert!(e.contains("warm_epochs"), "{e}");
}

#[test]
fn a_warm_start_keeps_the_share_of_the_last_weights_that_warm_keep_says() {
    let (three, all) = two_increments();
    let memory = ClusterMemory::default();
    // Training barely moves the weights, so each head ends where it started.
    let fitted = |warm_start, warm_keep| {
        let mut head = LinearHeadParams {
            lr: 1e-9,
            epochs: 3,
            warm_start,
            warm_epochs: 1,
            warm_keep,
            ..Default::default()
        }
        .check()
        .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        head.fit(&three, &memory, &mut rng).unwrap();
        let before = flat(head.layer().unwrap().weight());
        head.fit(&all, &memory, &mut rng).unwrap();
        (before, flat(head.layer().unwrap().weight()))
    };
    // The rebuild's second start is the fresh initialisation the warm start mixes in.
    let (last, fresh) = fitted(false, 1.0);
    let (before, mixed) = fitted(true, 0.25);
    assert_eq!(before, last);
    let expected: Vec<f32> = (0..4 * 20)
        .map(|i| match i < 3 * 20 {
            true => 0.25 * last[i] + 0.75 * fresh[i],
            false => fresh[i],
        })
        .collect();
    let off = max_diff(&expected, &mixed);
    assert!(off < 1e-6, "0.25 x last + 0.75 x fresh: {off}");
    assert!(
        max_diff(&last, &mixed[..3 * 20]) > 1e-2,
        "the last weights were shrunk"
    );
    // warm_keep = 0 starts the known classes as the rebuild does.
    let (_, zero) = fitted(true, 0.0);
    assert!(max_diff(&fresh, &zero) < 1e-6);
    for bad in [-0.1, 1.5, f64::NAN] {
        let e = LinearHeadParams {
            warm_keep: bad,
            ..Default::default()
        }
        .check()
        .unwrap_err()
        .to_string();
        assert!(e.contains("warm_keep"), "{e}");
    }
}

#[test]
fn fitting_in_place_gives_the_bits_of_a_fit_on_a_copy_and_keeps_the_buffer() {
    let memory = ClusterMemory::default();
    let params = LinearHeadParams {
        epochs: 3,
        batch_size: 16,
        ..Default::default()
    };
    let weights = |head: &LinearHead| {
        let l = head.layer().unwrap();
        (flat(l.weight()), flat(l.bias().unwrap()))
    };
    let data = training_set(5);
    let (n, d) = data.x.dim();
    let mut copy = params.check().unwrap();
    copy.fit(&data, &memory, &mut ChaCha8Rng::seed_from_u64(1))
        .unwrap();
    let want = weights(&copy);

    // The learner's way: rows in a buffer with the room the head asks for.
    let mut head = params.check().unwrap();
    let mut buffer = Vec::with_capacity(head.rows_capacity(n, d));
    buffer.extend(data.x.iter());
    let (at, room) = (buffer.as_ptr(), buffer.capacity());
    let mut owned = TrainingSet {
        x: Array2::from_shape_vec((n, d), buffer).unwrap(),
        ..data.clone()
    };
    head.fit_in_place(&mut owned, &memory, &mut ChaCha8Rng::seed_from_u64(1))
        .unwrap();
    assert_eq!(weights(&head), want, "the same bits as a fit on a copy");
    let (back, _) = owned.x.into_raw_vec_and_offset();
    assert_eq!(
        (back.as_ptr(), back.capacity()),
        (at, room),
        "the rows stayed in their buffer, which comes back"
    );

    // Arrays that do not start their buffer, or are not row-major, give the same bits too.
    let mut wider = Array2::zeros((n + 3, d));
    wider.slice_mut(ndarray::s![3.., ..]).assign(&data.x);
    let shifted = wider.slice_move(ndarray::s![3.., ..]);
    let mut columns = Array2::zeros(ndarray::ShapeBuilder::f((n, d)));
    columns.assign(&data.x);
    assert!(!columns.is_standard_layout());
    for x in [shifted, columns] {
        let mut set = TrainingSet { x, ..data.clone() };
        let mut head = params.check().unwrap();
        head.fit_in_place(&mut set, &memory, &mut ChaCha8Rng::seed_from_u64(1))
            .unwrap();
        assert_eq!(weights(&head), want);
    }
}
