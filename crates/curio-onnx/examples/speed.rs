use std::time::Instant;
use tract_onnx::prelude::*;
use tract_onnx::tract_hir::tract_core::plan::SimpleState;

fn main() -> TractResult<()> {
    let path = std::env::args().nth(1).unwrap();
    let s = 128;
    let mut model = tract_onnx::onnx().model_for_path(&path)?;
    model = model.with_input_fact(0, f32::fact([1, 3, s, s]).into())?;
    let plan = model.into_optimized()?.into_runnable()?;
    let v: Vec<f32> = (0..3 * s * s)
        .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
        .collect();
    let x = Tensor::from_shape(&[1, 3, s, s], &v)?;
    plan.run(tvec!(x.clone().into()))?;
    let total = 32;
    let t = Instant::now();
    std::thread::scope(|sc| {
        for _ in 0..2 {
            sc.spawn(|| {
                let mut state = SimpleState::new(&plan).unwrap();
                for _ in 0..total / 2 {
                    state.run(tvec!(x.clone().into())).unwrap();
                }
            });
        }
    });
    println!(
        "2 threads, batch 1, state reused: {:.1} images/s",
        total as f64 / t.elapsed().as_secs_f64()
    );
    let t = Instant::now();
    std::thread::scope(|sc| {
        for _ in 0..2 {
            sc.spawn(|| {
                for _ in 0..total / 2 {
                    plan.run(tvec!(x.clone().into())).unwrap();
                }
            });
        }
    });
    println!(
        "2 threads, batch 1, plan.run: {:.1} images/s",
        total as f64 / t.elapsed().as_secs_f64()
    );
    for select in [false, true] {
        let onnx = tract_onnx::onnx();
        let proto = onnx.proto_model_for_path(&path)?;
        let mut m = onnx
            .model_for_proto_model(&proto)?
            .with_input_fact(0, f32::fact([1, 3, s, s]).into())?;
        if select {
            m.select_outputs_by_name(["features"])?;
        }
        let p = m.into_optimized()?.into_runnable()?;
        p.run(tvec!(x.clone().into()))?;
        let t = Instant::now();
        for _ in 0..16 {
            p.run(tvec!(x.clone().into()))?;
        }
        println!(
            "select {select}: 1 thread {:.1} images/s",
            16.0 / t.elapsed().as_secs_f64()
        );
    }
    let b = curio_onnx::OnnxBackbone::load(&curio_onnx::OnnxParams {
        input_size: 128,
        threads: Some(2),
        ..curio_onnx::OnnxParams::new(&path)
    })
    .unwrap();
    let big: Vec<f32> = (0..32).flat_map(|_| v.iter().copied()).collect();
    b.features(&big, 32).unwrap();
    let t = Instant::now();
    b.features(&big, 32).unwrap();
    let one = curio_onnx::OnnxBackbone::load(&curio_onnx::OnnxParams {
        input_size: 128,
        threads: Some(1),
        ..curio_onnx::OnnxParams::new(&path)
    })
    .unwrap();
    let t = Instant::now();
    for _ in 0..16 {
        one.features(&v, 1).unwrap();
    }
    println!(
        "OnnxBackbone 1 thread, 1 image at a time: {:.1} images/s",
        16.0 / t.elapsed().as_secs_f64()
    );
    println!(
        "OnnxBackbone::features, 32 images: {:.1} images/s",
        32.0 / t.elapsed().as_secs_f64()
    );
    Ok(())
}

#[allow(dead_code)]
fn unused() {}
