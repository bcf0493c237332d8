//! Times the fused head step against the number of rows it samples from, on one thread and on
//! two (developer aid): `cargo run --release -p curio-classifier --example step_bench [rows]`.
//! Both runs see the same batches, so their weights' bits must agree.
use curio_classifier::fused::{stride, Aligned, SoftmaxSgd};
use curio_classifier::SgdMomentumConfig;
use rand::{seq::SliceRandom, Rng, SeedableRng};

fn main() {
    let (d, c, b) = (512, 10, 64);
    let s = stride(d);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let sizes: Vec<usize> = match std::env::args().nth(1) {
        Some(a) => vec![a.parse().unwrap()],
        None => vec![1_000, 4_000, 20_000, 120_000],
    };
    for n in sizes {
        let mut x = Aligned::zeros(n * s);
        for (i, v) in x.iter_mut().enumerate() {
            *v = if i % s < d {
                rng.gen_range(-1.0..1.0)
            } else if i % s == d {
                1.0
            } else {
                0.0
            };
        }
        let labels: Vec<u32> = (0..n).map(|_| rng.gen_range(0..c as u32)).collect();
        let cfg = SgdMomentumConfig {
            lr: 0.01,
            momentum: 0.9,
            weight_decay: 5e-4,
        };
        // Five passes' orders, the same for both thread counts.
        let orders: Vec<Vec<u32>> = (0..5)
            .map(|_| {
                let mut o: Vec<u32> = (0..n as u32).collect();
                o.shuffle(&mut rng);
                o
            })
            .collect();
        let steps = orders.len() * n.div_ceil(b);
        for threads in [1, 2] {
            let mut m = SoftmaxSgd::new(vec![0.0; c * s], c, s, b, cfg).with_threads(threads);
            let mut best = f64::MAX;
            for _ in 0..3 {
                let t = std::time::Instant::now();
                for order in &orders {
                    m.pass(&x, order, b, &labels);
                }
                best = best.min(t.elapsed().as_secs_f64() * 1e6 / steps as f64);
            }
            let bits = m
                .weights()
                .iter()
                .fold(0u64, |h, v| h.rotate_left(5) ^ v.to_bits() as u64);
            println!(
                "{n} rows, {threads} thread(s): {best:.1} us/step (best of 3), weights' bits {bits:016x}"
            );
        }
    }
}
