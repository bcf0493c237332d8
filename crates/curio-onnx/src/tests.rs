//! Models written here as ONNX protobuf (tract's own message types), so that each check runs
//! on a real file without any other tool.

use super::*;
use prost::Message;
use tract_onnx::pb;

/// A value of float tensors with these dimensions (a number, or a symbol's name).
fn value(name: &str, dims: &[&str]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{dimension::Value, Dimension};
    let dim = dims
        .iter()
        .map(|d| Dimension {
            value: Some(match d.parse::<i64>() {
                Ok(v) => Value::DimValue(v),
                Err(_) => Value::DimParam(d.to_string()),
            }),
            ..Default::default()
        })
        .collect();
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: pb::tensor_proto::DataType::Float as i32,
                shape: Some(pb::TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn node(op: &str, name: &str, inputs: &[&str], output: &str) -> pb::NodeProto {
    pb::NodeProto {
        op_type: op.into(),
        name: name.into(),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.into()],
        ..Default::default()
    }
}

fn int_attr(name: &str, v: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

/// Write a model of `nodes` with one input and the given outputs into `dir/name`.
fn write(
    dir: &std::path::Path,
    name: &str,
    nodes: Vec<pb::NodeProto>,
    input: pb::ValueInfoProto,
    outputs: Vec<pb::ValueInfoProto>,
) -> PathBuf {
    let model = pb::ModelProto {
        ir_version: 8,
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: 17,
        }],
        graph: Some(pb::GraphProto {
            node: nodes,
            name: "test".into(),
            input: vec![input],
            output: outputs,
            ..Default::default()
        }),
        ..Default::default()
    };
    let path = dir.join(name);
    std::fs::write(&path, model.encode_to_vec()).unwrap();
    path
}

/// Images with a gradient in each channel, so that every pixel differs.
fn images(n: usize, side: u32) -> Vec<image::RgbImage> {
    (0..n)
        .map(|k| {
            image::RgbImage::from_fn(side, side, |x, y| {
                image::Rgb([
                    (x * 7 + k as u32 * 13) as u8,
                    (y * 5 + 40) as u8,
                    ((x + y) * 3 + k as u32) as u8,
                ])
            })
        })
        .collect()
}

fn params(file: &std::path::Path, size: usize, pool: Pool) -> OnnxParams {
    OnnxParams {
        input_size: size,
        pool,
        ..OnnxParams::new(file)
    }
}

#[test]
fn each_pool_reads_the_output_it_is_meant_for() {
    let dir = tempfile::tempdir().unwrap();
    let input = || value("input", &["batch", "3", "h", "w"]);
    // The input itself as a (batch, 3, H, W) map, and its global average pool as (batch, 3).
    let map = write(
        dir.path(),
        "map.onnx",
        vec![node("Identity", "id", &["input"], "map")],
        input(),
        vec![value("map", &["batch", "3", "h", "w"])],
    );
    let mut flat = node("Flatten", "flat", &["pooled"], "pooled2d");
    flat.attribute.push(int_attr("axis", 1));
    let pooled = write(
        dir.path(),
        "pooled.onnx",
        vec![node("GlobalAveragePool", "gap", &["input"], "pooled"), flat],
        input(),
        vec![value("pooled2d", &["batch", "3"])],
    );
    let imgs = images(5, 12);
    let mean = OnnxBackbone::load(&params(&map, 12, Pool::Mean)).unwrap();
    assert_eq!(mean.dim(), 3);
    let rows = mean.extract(&imgs).unwrap();
    // The channel means of the normalised pixels, computed by hand.
    let pre = mean.preprocessing().clone();
    for (i, img) in imgs.iter().enumerate() {
        let chw = pre.chw(img);
        for c in 0..3 {
            let m = chw[c * 144..(c + 1) * 144].iter().sum::<f32>() / 144.0;
            assert!((rows[[i, c]] - m).abs() < 1e-5, "{} vs {m}", rows[[i, c]]);
        }
    }
    let none = OnnxBackbone::load(&params(&pooled, 12, Pool::None)).unwrap();
    let r2 = none.extract(&imgs).unwrap();
    assert!((&r2 - &rows).iter().all(|d| d.abs() < 1e-5));
    // A (batch, 3, H, W) output is not (batch, dim): pool = "none" is refused, naming both.
    let e = OnnxBackbone::load(&params(&map, 12, Pool::None))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("map.onnx") && e.contains("output `map`") && e.contains("pool = \"none\""),
        "{e}"
    );
    let e = OnnxBackbone::load(&params(&pooled, 12, Pool::Cls))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("(batch, 3)") && e.contains("pool = \"cls\""),
        "{e}"
    );
    // Unit length when asked.
    let unit = OnnxBackbone::load(&OnnxParams {
        normalize: true,
        ..params(&pooled, 12, Pool::None)
    })
    .unwrap();
    for r in unit.extract(&imgs).unwrap().rows() {
        assert!((r.dot(&r) - 1.0).abs() < 1e-5);
    }
    assert_ne!(unit.fingerprint(), none.fingerprint());
    // A batch split over two threads gives the bits of one thread.
    let one = OnnxBackbone::load(&OnnxParams {
        threads: Some(1),
        ..params(&map, 12, Pool::Mean)
    })
    .unwrap();
    let two = OnnxBackbone::load(&OnnxParams {
        threads: Some(2),
        ..params(&map, 12, Pool::Mean)
    })
    .unwrap();
    assert_eq!(one.extract(&imgs).unwrap(), two.extract(&imgs).unwrap());
    // An output asked for by a name the model lacks is refused with the names it has.
    let e = OnnxBackbone::load(&OnnxParams {
        output: Some("logits".into()),
        ..params(&map, 12, Pool::Mean)
    })
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("\"logits\"") && e.contains("its outputs: map"),
        "{e}"
    );
}

#[test]
fn an_operator_the_engine_lacks_is_named_with_its_node() {
    let dir = tempfile::tempdir().unwrap();
    let file = write(
        dir.path(),
        "det.onnx",
        vec![
            node("Det", "the_determinant", &["input"], "d"),
            node("Flatten", "flat", &["d"], "out"),
        ],
        value("input", &["batch", "3", "h", "w"]),
        vec![value("out", &["batch", "1"])],
    );
    let e = OnnxBackbone::load(&params(&file, 16, Pool::None)).unwrap_err();
    assert!(matches!(e, OnnxError::Unsupported { .. }));
    let e = e.to_string();
    assert!(
        e.contains("det.onnx")
            && e.contains("operator `Det`")
            && e.contains("node `the_determinant`"),
        "{e}"
    );
}

#[test]
fn an_input_that_is_not_a_batch_of_rgb_images_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let grey = write(
        dir.path(),
        "grey.onnx",
        vec![node("GlobalAveragePool", "gap", &["input"], "out")],
        value("input", &["batch", "1", "28", "28"]),
        vec![value("out", &["batch", "1", "1", "1"])],
    );
    let e = OnnxBackbone::load(&params(&grey, 28, Pool::Mean))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("grey.onnx")
            && e.contains("(batch, 1, 28, 28)")
            && e.contains("(batch, 3, H, W)"),
        "{e}"
    );
    let fixed = write(
        dir.path(),
        "fixed.onnx",
        vec![node("GlobalAveragePool", "gap", &["input"], "out")],
        value("input", &["batch", "3", "64", "64"]),
        vec![value("out", &["batch", "3", "1", "1"])],
    );
    let e = OnnxBackbone::load(&params(&fixed, 32, Pool::Mean))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("H = 64") && e.contains("set input_size = 64"),
        "{e}"
    );
    assert!(OnnxBackbone::load(&params(&fixed, 64, Pool::Mean)).is_ok());
    let e = OnnxBackbone::load(&params(&dir.path().join("missing.onnx"), 32, Pool::Mean))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("missing.onnx") && e.contains("cannot read"),
        "{e}"
    );
    std::fs::write(dir.path().join("junk.onnx"), b"not a model at all").unwrap();
    let e = OnnxBackbone::load(&params(&dir.path().join("junk.onnx"), 32, Pool::Mean))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("junk.onnx") && e.contains("not a readable ONNX model"),
        "{e}"
    );
}
