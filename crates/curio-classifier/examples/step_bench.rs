//! Times one fused head step against the number of rows it samples from (developer aid):
//! `cargo run --release -p curio-classifier --example step_bench`.
use curio_classifier::fused::{stride, Aligned, Batch, SoftmaxSgd};
use curio_classifier::SgdMomentumConfig;
use rand::{seq::SliceRandom, Rng, SeedableRng};

fn main() {
    let (d, c, b) = (512, 10, 64);
    let s = stride(d);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let sizes: Vec<usize> = match std::env::args().nth(1) {
        Some(a) => vec![a.parse().unwrap()],
        None => vec![128, 1_000, 4_000, 20_000, 120_000],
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
        let mut m = SoftmaxSgd::new(vec![0.0; c * s], c, s, b, cfg);
        let mut order: Vec<u32> = (0..n as u32).collect();
        let steps = 10_000;
        let mut best = f64::MAX;
        for _ in 0..5 {
            let mut done = 0;
            let t = std::time::Instant::now();
            while done < steps {
                order.shuffle(&mut rng);
                for rows in order.chunks_exact(b) {
                    m.step(Batch {
                        x: &x,
                        rows,
                        labels: &labels,
                    });
                    done += 1;
                    if done == steps {
                        break;
                    }
                }
            }
            best = best.min(t.elapsed().as_secs_f64() * 1e6 / steps as f64);
        }
        println!("{n} rows: {best:.1} us/step (best of 5)");
    }
}
