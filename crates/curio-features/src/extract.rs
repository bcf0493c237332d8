//! Extraction: a data set through a backbone in chunks, each written atomically, resumed after
//! an interruption, one extraction per output at a time.

use std::path::{Path, PathBuf};
use std::sync::mpsc::sync_channel;
use std::time::Instant;

use curio_core::FeatureExtractor;
use curio_data::{DatasetIndex, IdxCache};
use ndarray::Array2;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use sha2::{Digest, Sha256};

use crate::{
    bytes_f32, file_err, load, save, sidecar, write_atomic, FeatureError, FeatureFile, FeatureMeta,
    CACHE_REVISION, FORMAT_VERSION,
};

/// How to run an extraction.
#[derive(Debug, Clone)]
pub struct ExtractOptions {
    /// Images per forward pass.
    pub batch_size: usize,
    /// Images per checkpointed chunk.
    pub chunk_size: usize,
    /// Skip (and list) unreadable images instead of failing.
    pub skip_unreadable: bool,
    /// Show a progress bar.
    pub progress: bool,
    /// Test hook: stop with [`FeatureError::Stopped`] after this many newly computed chunks.
    pub stop_after_chunks: Option<usize>,
    /// Stop with [`FeatureError::Stopped`] after the chunk under way once this is set (Ctrl-C);
    /// the chunks written are kept and the next extraction resumes from them.
    pub stop: Option<std::sync::Arc<std::sync::atomic::AtomicBool>>,
}

impl Default for ExtractOptions {
    fn default() -> Self {
        Self {
            batch_size: 32,
            chunk_size: 256,
            skip_unreadable: false,
            progress: true,
            stop_after_chunks: None,
            stop: None,
        }
    }
}

/// What is being extracted, for the cache key and the metadata.
pub struct Job<'a> {
    /// The data set.
    pub index: &'a DatasetIndex,
    /// The backbone (or any extractor).
    pub extractor: &'a dyn FeatureExtractor,
    /// sha256 of its weights.
    pub weight_sha256: &'a str,
    /// The index's [`content_sha256`](curio_data::DatasetIndex::content_sha256): features are
    /// made again when an image is replaced at the same path.
    pub inputs_sha256: String,
}

impl<'a> Job<'a> {
    /// The job of `extractor` (weights `weight_sha256`) on `index`, whose files are read once
    /// here for their digest.
    pub fn new(
        index: &'a DatasetIndex,
        extractor: &'a dyn FeatureExtractor,
        weight_sha256: &'a str,
    ) -> Self {
        Self {
            index,
            extractor,
            weight_sha256,
            inputs_sha256: index.content_sha256(),
        }
    }

    /// A key that changes whenever the images, the backbone, its weights, its preprocessing or
    /// the way features are computed ([`CACHE_REVISION`]) change.
    pub fn key(&self) -> String {
        let mut h = Sha256::new();
        h.update(self.extractor.name());
        h.update(self.weight_sha256);
        h.update(&self.inputs_sha256);
        h.update(serde_json::to_string(self.extractor.preprocessing()).unwrap_or_default());
        h.update(serde_json::to_string(&self.index.items).unwrap_or_default());
        h.update(serde_json::to_string(&self.index.train).unwrap_or_default());
        h.update(FORMAT_VERSION.to_le_bytes());
        h.update(CACHE_REVISION.to_le_bytes());
        let d = h.finalize();
        format!(
            "{}-{}-{}",
            self.index.name,
            self.extractor.name(),
            d.iter()
                .take(8)
                .map(|b| format!("{b:02x}"))
                .collect::<String>()
        )
    }

    /// The cached feature file of this job in `cache`.
    pub fn cache_path(&self, cache: &Path) -> PathBuf {
        cache
            .join("features")
            .join(format!("{}.safetensors", self.key()))
    }
}

/// The lock of the extraction into `out`: `OUT.lock`, locked while this lives and removed
/// when it drops (while still locked, so no one else can hold it then).
struct OutLock {
    path: PathBuf,
    _file: std::fs::File,
}

impl Drop for OutLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Whether `f` is still the file at `path` (not one removed by the holder that just finished).
fn still_at(f: &std::fs::File, path: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        match (f.metadata(), std::fs::metadata(path)) {
            (Ok(a), Ok(b)) => a.ino() == b.ino() && a.dev() == b.dev(),
            _ => false,
        }
    }
    #[cfg(not(unix))]
    {
        let _ = (f, path);
        true
    }
}

/// Take the lock of the extraction into `out`; an error when another process holds it.
fn lock(out: &Path) -> Result<OutLock, FeatureError> {
    let path = out.with_extension("lock");
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| file_err(dir, e))?;
    }
    loop {
        let f = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| file_err(&path, e))?;
        match f.try_lock() {
            // Locked a file its holder removed on finishing: open the path again.
            Ok(()) if !still_at(&f, &path) => continue,
            Ok(()) => return Ok(OutLock { path, _file: f }),
            Err(std::fs::TryLockError::WouldBlock) => {
                return Err(FeatureError::Busy(out.to_path_buf()))
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(file_err(&path, e)),
        }
    }
}

/// One chunk's result: kept flags and the features of the kept images.
struct Chunk {
    kept: Vec<u8>,
    features: Vec<f32>,
}

fn write_chunk(path: &Path, c: &Chunk, dim: usize) -> Result<(), FeatureError> {
    let n = c.kept.iter().filter(|&&k| k == 1).count();
    let fb = bytes_f32(&c.features);
    let tensors = vec![
        (
            "features".to_string(),
            TensorView::new(Dtype::F32, vec![n, dim], &fb).map_err(|e| file_err(path, e))?,
        ),
        (
            "kept".to_string(),
            TensorView::new(Dtype::U8, vec![c.kept.len()], &c.kept)
                .map_err(|e| file_err(path, e))?,
        ),
    ];
    let bytes = safetensors::tensor::serialize(tensors, None).map_err(|e| file_err(path, e))?;
    write_atomic(path, &bytes)
}

fn read_chunk(path: &Path) -> Result<Chunk, FeatureError> {
    let bytes = std::fs::read(path).map_err(|e| file_err(path, e))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| file_err(path, e))?;
    let f = st.tensor("features").map_err(|e| file_err(path, e))?;
    let k = st.tensor("kept").map_err(|e| file_err(path, e))?;
    let features = f
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok(Chunk {
        kept: k.data().to_vec(),
        features,
    })
}

/// Extract (or resume extracting) `job` into `out`, returning the feature file.
pub fn extract(
    job: &Job<'_>,
    out: &Path,
    opts: &ExtractOptions,
) -> Result<FeatureFile, FeatureError> {
    let index = job.index;
    index.check_partition()?;
    // One extraction per output at a time: a second one is refused rather than mixing chunks.
    let _lock = lock(out)?;
    let dim = job.extractor.dim();
    let n = index.items.len();
    let chunk = opts.chunk_size.max(1);
    let n_chunks = n.div_ceil(chunk);
    let partial = out.with_extension("partial");
    let stamp = partial.join("job");
    let key = job.key();
    if std::fs::read_to_string(&stamp).ok().as_deref() != Some(key.as_str()) {
        let _ = std::fs::remove_dir_all(&partial);
        std::fs::create_dir_all(&partial).map_err(|e| file_err(&partial, e))?;
        write_atomic(&stamp, key.as_bytes())?;
    }
    let chunk_path = |c: usize| partial.join(format!("chunk-{c:06}.safetensors"));
    let todo: Vec<usize> = (0..n_chunks)
        .filter(|&c| !chunk_path(c).is_file())
        .collect();
    let cached = n_chunks - todo.len();
    let bar = if opts.progress {
        indicatif::ProgressBar::new(n as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg} [{bar:30}] {pos}/{len} images  {per_sec}  eta {eta}",
        )
        .expect("template")
        .progress_chars("=> "),
    );
    bar.set_message(format!("extract {}", job.extractor.name()));
    let from_cache = (cached * chunk).min(n);
    bar.inc(from_cache as u64);
    let start = Instant::now();
    let mut computed = 0usize;
    let idx_cache = IdxCache::default();
    let (tx, rx) = sync_channel::<(usize, Vec<Result<image::RgbImage, String>>)>(1);
    let result: Result<(), FeatureError> = std::thread::scope(|s| {
        // Owned here, so an early return drops it and unblocks the decoding thread.
        let rx = rx;
        let todo_ref = &todo;
        let idx_cache = &idx_cache;
        s.spawn(move || {
            for &c in todo_ref {
                let range = c * chunk..((c + 1) * chunk).min(n);
                let imgs = range
                    .map(|i| {
                        index.load_image(i, idx_cache).map_err(|e| match e {
                            // The path is named once, by the error that reports it.
                            curio_data::DataError::Malformed { message, .. } => message,
                            other => other.to_string(),
                        })
                    })
                    .collect();
                if tx.send((c, imgs)).is_err() {
                    return;
                }
            }
        });
        for (c, imgs) in rx.iter() {
            let mut kept = Vec::with_capacity(imgs.len());
            let mut good = Vec::new();
            let mut good_items = Vec::new();
            for (j, r) in imgs.into_iter().enumerate() {
                match r {
                    Ok(img) => {
                        kept.push(1u8);
                        good.push(img);
                        good_items.push(c * chunk + j);
                    }
                    Err(_) if opts.skip_unreadable => kept.push(0u8),
                    Err(msg) => {
                        let src = index.items[c * chunk + j].source.describe();
                        return Err(FeatureError::Image {
                            path: src,
                            message: msg,
                        });
                    }
                }
            }
            let mut features = Vec::with_capacity(good.len() * dim);
            let per = opts.batch_size.max(1);
            for (b, batch) in good.chunks(per).enumerate() {
                let f = job.extractor.extract(batch)?;
                if let Some(r) = f
                    .rows()
                    .into_iter()
                    .position(|r| r.iter().any(|v| !v.is_finite()))
                {
                    return Err(FeatureError::NotFinite {
                        path: index.items[good_items[b * per + r]].source.describe(),
                        extractor: job.extractor.name().to_string(),
                    });
                }
                features.extend(f.iter());
                bar.inc(batch.len() as u64);
            }
            bar.inc((kept.len() - good.len()) as u64);
            write_chunk(&chunk_path(c), &Chunk { kept, features }, dim)?;
            computed += 1;
            let stopped = opts
                .stop
                .as_ref()
                .is_some_and(|s| s.load(std::sync::atomic::Ordering::SeqCst));
            if (stopped || opts.stop_after_chunks.is_some_and(|k| computed >= k))
                && computed < todo.len()
            {
                return Err(FeatureError::Stopped(computed));
            }
        }
        Ok(())
    });
    bar.finish_and_clear();
    result?;
    let file = assemble(job, n_chunks, &chunk_path, dim)?;
    save(&file, out)?;
    let _ = std::fs::remove_dir_all(&partial);
    let secs = start.elapsed().as_secs_f64();
    let fresh = n - from_cache;
    if opts.progress {
        eprintln!(
            "extracted {} images with {} ({} from earlier chunks) in {:.1}s, {:.1} images/s -> {}",
            file.features.nrows(),
            job.extractor.name(),
            from_cache,
            secs,
            fresh as f64 / secs.max(1e-9),
            out.display()
        );
    }
    Ok(file)
}

fn assemble(
    job: &Job<'_>,
    n_chunks: usize,
    chunk_path: &dyn Fn(usize) -> PathBuf,
    dim: usize,
) -> Result<FeatureFile, FeatureError> {
    let index = job.index;
    let mut instance_of = vec![-1i64; index.items.len()];
    for (k, inst) in index.train.iter().enumerate() {
        for &i in &inst.items {
            instance_of[i] = k as i64;
        }
    }
    let mut features = Vec::new();
    let (mut labels, mut instance, mut sources, mut skipped) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut item = 0usize;
    for c in 0..n_chunks {
        let ch = read_chunk(&chunk_path(c))?;
        features.extend(ch.features);
        for k in ch.kept {
            let it = &index.items[item];
            if k == 1 {
                labels.push(it.label as u32);
                instance.push(instance_of[item]);
                sources.push(it.source.describe());
            } else {
                skipped.push(it.source.describe());
            }
            item += 1;
        }
    }
    let pre = job.extractor.preprocessing().clone();
    let meta = FeatureMeta {
        version: FORMAT_VERSION,
        curio_version: env!("CARGO_PKG_VERSION").into(),
        backbone: job.extractor.name().into(),
        weight_sha256: job.weight_sha256.into(),
        image_size: pre.input_size,
        preprocessing: pre,
        dim,
        dataset: index.name.clone(),
        split: index.split.clone(),
        classes: index.classes.clone(),
        instances: index.train.iter().map(|i| i.name.clone()).collect(),
        sources,
        skipped,
        inputs_sha256: job.inputs_sha256.clone(),
        not_images: index
            .not_images
            .iter()
            .map(|p| p.display().to_string())
            .collect(),
    };
    let rows = labels.len();
    let features =
        Array2::from_shape_vec((rows, dim), features).map_err(|e| FeatureError::File {
            path: chunk_path(0),
            message: e.to_string(),
        })?;
    Ok(FeatureFile {
        meta,
        features,
        labels,
        instance,
    })
}

/// Load the cached features of `job` from `cache`, extracting them first if absent.
pub fn cached(
    job: &Job<'_>,
    cache: &Path,
    opts: &ExtractOptions,
) -> Result<(FeatureFile, PathBuf), FeatureError> {
    let path = job.cache_path(cache);
    if path.is_file() && sidecar(&path).is_file() {
        return Ok((load(&path)?, path));
    }
    Ok((extract(job, &path, opts)?, path))
}
