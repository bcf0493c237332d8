//! tract's forward pass on an ONNX image model at several fixed batch sizes and with a
//! symbolic batch (why `curio-onnx` plans for one image), and which engine `kind = "onnx"`
//! picks for the file: `cargo run --release -p curio-onnx --example speed -- MODEL.onnx [SIZE]`.

use std::time::Instant;

use tract_onnx::prelude::*;

fn main() -> TractResult<()> {
    let path = std::env::args()
        .nth(1)
        .expect("usage: speed MODEL.onnx [SIZE]");
    let s: usize = std::env::args()
        .nth(2)
        .map_or(128, |v| v.parse().expect("SIZE"));
    let b = curio_onnx::OnnxBackbone::load(&curio_onnx::OnnxParams {
        input_size: s,
        ..curio_onnx::OnnxParams::new(&path)
    })
    .map_err(|e| anyhow::anyhow!("{e}"))?;
    println!("kind = \"onnx\" runs {path} on {}", b.runs_on());
    let image: Vec<f32> = (0..3 * s * s)
        .map(|i| (i * 7919 % 1000) as f32 / 500.0 - 1.0)
        .collect();
    for batch in [None, Some(16), Some(4), Some(1)] {
        let model = tract_onnx::onnx().model_for_path(&path)?;
        let fact = match batch {
            Some(n) => f32::fact([n, 3, s, s]),
            None => {
                let sym = model.sym("batch");
                f32::fact([TDim::from(sym), 3.into(), s.into(), s.into()])
            }
        };
        let plan = model
            .with_input_fact(0, fact.into())?
            .into_optimized()?
            .into_runnable()?;
        let n = batch.unwrap_or(16);
        let input: Vec<f32> = (0..n).flat_map(|_| image.iter().copied()).collect();
        let x = Tensor::from_shape(&[n, 3, s, s], &input)?;
        plan.run(tvec!(x.clone().into()))?;
        let t = Instant::now();
        for _ in 0..3 {
            plan.run(tvec!(x.clone().into()))?;
        }
        let rate = 3.0 * n as f64 / t.elapsed().as_secs_f64();
        let label = batch.map_or("symbolic batch, 16 images".to_string(), |b| {
            format!("batch {b}")
        });
        println!("tract, one thread, {label}: {rate:.1} images/s");
    }
    Ok(())
}
