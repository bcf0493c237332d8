//! Extraction interrupted and resumed gives a byte-identical feature file; unreadable images
//! are named or skipped.

use curio_core::{FeatureExtractor, Preprocessing, Result};
use curio_features::{extract, ExtractOptions, FeatureError, Job};
use ndarray::Array2;

/// Per-channel means and a brightness histogram: a real (if simple) function of the pixels.
struct ColourStats(Preprocessing);

impl FeatureExtractor for ColourStats {
    fn name(&self) -> &str {
        "colour-stats"
    }
    fn dim(&self) -> usize {
        7
    }
    fn preprocessing(&self) -> &Preprocessing {
        &self.0
    }
    fn extract(&self, images: &[image::RgbImage]) -> Result<Array2<f32>> {
        let mut out = Array2::zeros((images.len(), 7));
        for (i, img) in images.iter().enumerate() {
            let n = (img.width() * img.height()) as f32;
            for p in img.pixels() {
                for c in 0..3 {
                    out[[i, c]] += p[c] as f32 / n;
                }
                let b = (p[0] as usize + p[1] as usize + p[2] as usize) / 192;
                out[[i, 3 + b.min(3)]] += 1.0 / n;
            }
        }
        Ok(out)
    }
}

fn tree(dir: &std::path::Path) {
    for c in 0..3u8 {
        for o in 0..2u8 {
            let d = dir.join(format!("c{c}")).join(format!("o{o}"));
            std::fs::create_dir_all(&d).unwrap();
            for v in 0..8u8 {
                let img = image::RgbImage::from_fn(6, 5, |x, y| {
                    image::Rgb([c * 60 + v, o * 90 + x as u8 * 9, y as u8 * 20 + v])
                });
                img.save(d.join(format!("v{v:02}.png"))).unwrap();
            }
        }
    }
}

/// The toy tree under `dir/data`, indexed.
fn toy(dir: &std::path::Path) -> curio_data::DatasetIndex {
    tree(&dir.join("data"));
    curio_data::folder::load("toy", &dir.join("data"), &Default::default()).unwrap()
}

fn pre() -> Preprocessing {
    Preprocessing {
        input_size: 6,
        resize_shorter: None,
        mean: [0.0; 3],
        std: [1.0; 3],
        scale: 1.0,
    }
}

#[test]
fn interrupted_extraction_resumes_to_identical_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let index = toy(dir.path());
    let net = ColourStats(pre());
    let job = Job::new(&index, &net, "none");
    let opts = ExtractOptions {
        chunk_size: 10,
        batch_size: 4,
        progress: false,
        ..Default::default()
    };
    let whole = dir.path().join("whole.safetensors");
    let f1 = extract(&job, &whole, &opts).unwrap();
    assert_eq!(f1.features.dim(), (48, 7));

    let part = dir.path().join("part.safetensors");
    let stop = ExtractOptions {
        stop_after_chunks: Some(2),
        ..opts.clone()
    };
    assert!(matches!(
        extract(&job, &part, &stop),
        Err(FeatureError::Stopped(2))
    ));
    assert!(!part.exists());
    let chunks = std::fs::read_dir(part.with_extension("partial"))
        .unwrap()
        .count();
    assert_eq!(chunks, 3, "job stamp + 2 finished chunks");
    let f2 = extract(&job, &part, &opts).unwrap();
    assert_eq!(
        std::fs::read(&whole).unwrap(),
        std::fs::read(&part).unwrap()
    );
    assert_eq!(f1, f2);
    let back = curio_features::load(&part).unwrap();
    assert_eq!(back, f1);
    assert_eq!(back.meta.sources.len(), 48);
    assert_eq!(back.test_rows().len(), 12);
}

#[test]
fn a_corrupt_image_is_named_or_skipped() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    tree(&data);
    let bad = data.join("c1/o0/v03.png");
    std::fs::write(&bad, b"not a png").unwrap();
    let index = curio_data::folder::load("toy", &data, &Default::default()).unwrap();
    let net = ColourStats(pre());
    let job = Job::new(&index, &net, "none");
    let opts = ExtractOptions {
        progress: false,
        ..Default::default()
    };
    let e = extract(&job, &dir.path().join("a.safetensors"), &opts)
        .unwrap_err()
        .to_string();
    assert_eq!(e.matches("v03.png").count(), 1, "the path once: {e}");
    assert!(
        e.contains("xtask eval") && e.contains("--skip-unreadable"),
        "{e}"
    );
    let skip = ExtractOptions {
        skip_unreadable: true,
        ..opts
    };
    let f = extract(&job, &dir.path().join("b.safetensors"), &skip).unwrap();
    assert_eq!(f.features.nrows(), 47);
    assert_eq!(f.meta.skipped.len(), 1);
    assert!(f.meta.skipped[0].ends_with("v03.png"));
}

#[test]
fn an_image_replaced_at_the_same_path_is_extracted_again() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    tree(&data);
    let cache = dir.path().join("cache");
    let net = ColourStats(pre());
    let opts = ExtractOptions {
        progress: false,
        ..Default::default()
    };
    let load = || curio_data::folder::load("toy", &data, &Default::default()).unwrap();
    let index = load();
    let (before, p1) =
        curio_features::cached(&Job::new(&index, &net, "none"), &cache, &opts).unwrap();
    // Same path, same size and shape, other pixels.
    let replaced = data.join("c0/o1/v02.png");
    image::RgbImage::from_pixel(6, 5, image::Rgb([250, 0, 0]))
        .save(&replaced)
        .unwrap();
    let index = load();
    let (after, p2) =
        curio_features::cached(&Job::new(&index, &net, "none"), &cache, &opts).unwrap();
    assert_ne!(p1, p2, "a new cache key");
    let row = after
        .meta
        .sources
        .iter()
        .position(|s| s.ends_with("c0/o1/v02.png"))
        .unwrap();
    assert_ne!(before.features.row(row), after.features.row(row));
    assert!((after.features[[row, 0]] - 250.0).abs() < 1e-3);
    assert_eq!(after.meta.inputs_sha256, index.content_sha256());
    assert_ne!(before.meta.inputs_sha256, after.meta.inputs_sha256);
    // Readable by all, as any output file (temporary files start 0600).
    use std::os::unix::fs::PermissionsExt;
    for f in [p2.clone(), curio_features::sidecar(&p2)] {
        let mode = std::fs::metadata(&f).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o644, "{}", f.display());
    }
}

#[test]
fn a_second_extraction_into_the_same_file_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let index = toy(dir.path());
    let net = ColourStats(pre());
    let job = Job::new(&index, &net, "none");
    let out = dir.path().join("f.safetensors");
    // Another extraction holds the lock.
    let held = std::fs::File::create(out.with_extension("lock")).unwrap();
    held.try_lock().unwrap();
    let opts = ExtractOptions {
        progress: false,
        ..Default::default()
    };
    let e = extract(&job, &out, &opts).unwrap_err();
    assert!(matches!(e, FeatureError::Busy(_)), "{e}");
    assert!(
        e.to_string().contains("f.safetensors") && e.to_string().contains("another extraction")
    );
    drop(held);
    extract(&job, &out, &opts).unwrap();
    // The finished extraction leaves no lock file behind.
    assert!(!out.with_extension("lock").exists());
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".lock"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}
