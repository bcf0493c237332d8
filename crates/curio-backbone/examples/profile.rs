//! Runs a backbone on random 128x128 batches of 32, for `perf record` (developer aid):
//! `cargo run --release -p curio-backbone --example profile -- WEIGHTS.safetensors [KIND]`.
use curio_backbone::{Backbone, BackboneKind};
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let path = std::env::args()
        .nth(1)
        .ok_or("usage: profile WEIGHTS [KIND]")?;
    let kind = BackboneKind::parse(
        &std::env::args()
            .nth(2)
            .unwrap_or("efficientnet-lite0".into()),
    )?;
    let net = Backbone::load(kind, path.as_ref(), kind.preprocessing(128, None))?;
    let x = candle_core::Tensor::randn(0f32, 1.0, (32, 3, 128, 128), &candle_core::Device::Cpu)?;
    net.features_tensor(&x)?;
    let t = std::time::Instant::now();
    for _ in 0..10 {
        net.features_tensor(&x)?;
    }
    println!("{:.1} images/s", 320.0 / t.elapsed().as_secs_f64());
    Ok(())
}
