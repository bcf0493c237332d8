//! Damaged and mismatched feature files are refused with a message that says what is wrong and
//! how to re-create the file, never a panic.

use curio_features::{load, save, FeatureFile, FeatureMeta, FORMAT_VERSION};
use std::path::Path;

fn small() -> FeatureFile {
    FeatureFile {
        meta: FeatureMeta {
            version: FORMAT_VERSION,
            curio_version: "test".into(),
            backbone: "pixels".into(),
            weight_sha256: "none".into(),
            preprocessing: curio_core::Preprocessing {
                input_size: 2,
                resize_shorter: None,
                mean: [0.0; 3],
                std: [1.0; 3],
                scale: 1.0,
            },
            image_size: 2,
            dim: 3,
            dataset: "t".into(),
            split: "s".into(),
            classes: vec!["a".into(), "b".into()],
            instances: vec!["i0".into()],
            sources: vec!["x0".into(), "x1".into()],
            skipped: vec![],
            inputs_sha256: "none".into(),
            not_images: Vec::new(),
        },
        features: ndarray::array![[1.0f32, 2.0, 3.0], [4.0, 5.0, 6.0]],
        labels: vec![0, 1],
        instance: vec![0, -1],
    }
}

fn err(path: &Path) -> String {
    load(path).unwrap_err().to_string()
}

#[test]
fn damaged_files_say_what_is_wrong_and_how_to_recreate_them() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("f.safetensors");
    save(&small(), &p).unwrap();
    assert_eq!(load(&p).unwrap().features, small().features);
    let side = dir.path().join("f.json");
    let sidecar = std::fs::read_to_string(&side).unwrap();

    // A damaged header.
    let good = std::fs::read(&p).unwrap();
    let mut bytes = good.clone();
    bytes[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    std::fs::write(&p, &bytes).unwrap();
    let e = err(&p);
    assert!(
        e.contains("f.safetensors")
            && e.contains("not a readable safetensors")
            && e.contains("curio extract"),
        "{e}"
    );
    // Truncated anywhere: an error, never a panic.
    for cut in [0, 7, 9, good.len() / 2, good.len() - 1] {
        std::fs::write(&p, &good[..cut]).unwrap();
        assert!(load(&p).is_err(), "cut at {cut}");
    }
    std::fs::write(&p, &good).unwrap();

    // The sidecar missing, or disagreeing with the tensors.
    std::fs::remove_file(&side).unwrap();
    let e = err(&p);
    assert!(
        e.contains("f.json") && e.contains("missing") && e.contains("curio extract"),
        "{e}"
    );
    let with = |key: &str, value: serde_json::Value| {
        let mut v: serde_json::Value = serde_json::from_str(&sidecar).unwrap();
        v[key] = value;
        std::fs::write(&side, v.to_string()).unwrap();
        err(&p)
    };
    let e = with("sources", serde_json::json!(["x0", "x1", "x2"]));
    assert!(e.contains("2 feature rows but 3 sidecar sources"), "{e}");
    let e = with("dim", serde_json::json!(4));
    assert!(e.contains("3 features per row, the sidecar says 4"), "{e}");
    let e = with("classes", serde_json::json!(["a"]));
    assert!(e.contains("label 1 but the sidecar names 1 classes"), "{e}");
    let e = with("instances", serde_json::json!([]));
    assert!(
        e.contains("instance 0 but the sidecar names 0 instances"),
        "{e}"
    );
    std::fs::write(&side, "{ not json").unwrap();
    let e = err(&p);
    assert!(e.contains("not a readable sidecar"), "{e}");

    // A 1-D features tensor is refused by rank, not indexed.
    std::fs::write(&side, &sidecar).unwrap();
    let fb: Vec<u8> = [1.0f32, 2.0].iter().flat_map(|x| x.to_le_bytes()).collect();
    let lb: Vec<u8> = [0u32, 1].iter().flat_map(|x| x.to_le_bytes()).collect();
    let ib: Vec<u8> = [0i64, -1].iter().flat_map(|x| x.to_le_bytes()).collect();
    use safetensors::{tensor::TensorView, Dtype};
    let tensors = vec![
        (
            "features".to_string(),
            TensorView::new(Dtype::F32, vec![2], &fb).unwrap(),
        ),
        (
            "labels".to_string(),
            TensorView::new(Dtype::U32, vec![2], &lb).unwrap(),
        ),
        (
            "instance".to_string(),
            TensorView::new(Dtype::I64, vec![2], &ib).unwrap(),
        ),
    ];
    std::fs::write(&p, safetensors::tensor::serialize(tensors, None).unwrap()).unwrap();
    let e = err(&p);
    assert!(
        e.contains("tensor `features`") && e.contains("rank 2"),
        "{e}"
    );
}

#[test]
fn mutated_feature_files_and_sidecars_are_errors_never_panics() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("f.safetensors");
    save(&small(), &p).unwrap();
    let (tensors, sidecar) = (
        std::fs::read(&p).unwrap(),
        std::fs::read(dir.path().join("f.json")).unwrap(),
    );
    let cases = 2000;
    let parse = |b: &[u8]| {
        std::fs::write(&p, b).unwrap();
        load(&p)
    };
    curio_testkit::never_panics(21, &tensors, cases, parse).unwrap();
    std::fs::write(&p, &tensors).unwrap();
    let side = dir.path().join("f.json");
    let parse = |b: &[u8]| {
        std::fs::write(&side, b).unwrap();
        load(&p)
    };
    curio_testkit::never_panics(22, &sidecar, cases, parse).unwrap();
}
