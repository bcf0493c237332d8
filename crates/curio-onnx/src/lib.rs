//! Any ONNX image model as a Curio feature extractor (`[backbone] kind = "onnx"`), run inside
//! Curio's process by [tract](https://github.com/sonos/tract), a pure-Rust ONNX engine, or,
//! for a graph of the MobileNet shape, by Curio's own channels-last engine (`engine.rs`).
//!
//! [`OnnxParams`] says which file, how to preprocess (input size, per-channel `mean` and `std`
//! on 0-1 pixels), which output to read and how to pool it into one row per image (`none` for a
//! (batch, dim) output, `mean` over the spatial or token axes, `cls` for the first token).
//! [`OnnxBackbone::load`] checks all of it against the file before any image is read: every
//! operator known to the engine, one (batch, 3, H, W) input, an output whose rank fits `pool`.
//! Its [`fingerprint`](curio_core::FeatureExtractor::fingerprint) is the file's sha256, so a
//! changed model is never served from a feature cache.
#![deny(missing_docs)]

mod check;
mod engine;

use std::path::PathBuf;

use curio_core::{Checked, CurioError, FeatureExtractor, ParamError, Preprocessing};
use ndarray::{Array2, ArrayViewD, Axis};
use serde::{Deserialize, Serialize};
use thiserror::Error;
use tract_onnx::prelude::*;
use tract_onnx::tract_hir::internal::DimLike;

pub use check::{unsupported_operators, Unsupported};

/// The kind name in configs.
pub const KIND: &str = "onnx";

/// How an output is turned into one row per image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Pool {
    /// The output is already (batch, dim).
    None,
    /// The mean over every axis after the first two of (batch, channels, H, W), or over the
    /// tokens of (batch, tokens, dim).
    Mean,
    /// The first token of (batch, tokens, dim): a ViT's class token.
    Cls,
}

impl Pool {
    /// The output ranks this pool reads, for messages.
    fn ranks(self) -> &'static str {
        match self {
            Pool::None => "2: (batch, dim)",
            Pool::Mean => "3 or 4: (batch, tokens, dim) or (batch, channels, H, W)",
            Pool::Cls => "3: (batch, tokens, dim)",
        }
    }
}

/// Parameters of `kind = "onnx"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OnnxParams {
    /// The `.onnx` file.
    pub file: PathBuf,
    /// Square side fed to the network (default 224).
    #[serde(default = "default_size")]
    pub input_size: usize,
    /// Resize the shorter side to this, then centre-crop `input_size`.
    #[serde(default)]
    pub resize_shorter: Option<usize>,
    /// Per-channel mean subtracted from 0-1 pixels (default ImageNet's).
    #[serde(default = "imagenet_mean")]
    pub mean: [f32; 3],
    /// Per-channel divisor after the mean (default ImageNet's).
    #[serde(default = "imagenet_std")]
    pub std: [f32; 3],
    /// The output to read, by name (default the model's first).
    #[serde(default)]
    pub output: Option<String>,
    /// How the output becomes one row per image (default `none`).
    #[serde(default = "no_pool")]
    pub pool: Pool,
    /// Scale every row to unit length (default false).
    #[serde(default)]
    pub normalize: bool,
    /// Threads a batch is split over (default: the machine's cores).
    #[serde(default)]
    pub threads: Option<usize>,
    /// `auto` (default): a MobileNet-shaped graph runs on Curio's channels-last engine, any
    /// other on tract; `tract`: always tract.
    #[serde(default)]
    pub engine: Runner,
}

/// Which engine runs an ONNX model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Runner {
    /// Curio's channels-last engine when the graph has the MobileNet shape, else tract.
    #[default]
    Auto,
    /// Always tract.
    Tract,
}

fn default_size() -> usize {
    224
}
fn imagenet_mean() -> [f32; 3] {
    [0.485, 0.456, 0.406]
}
fn imagenet_std() -> [f32; 3] {
    [0.229, 0.224, 0.225]
}
fn no_pool() -> Pool {
    Pool::None
}

impl OnnxParams {
    /// Parameters for `file` with every default.
    pub fn new(file: impl Into<PathBuf>) -> Self {
        Self {
            file: file.into(),
            input_size: default_size(),
            resize_shorter: None,
            mean: imagenet_mean(),
            std: imagenet_std(),
            output: None,
            pool: Pool::None,
            normalize: false,
            threads: None,
            engine: Runner::Auto,
        }
    }

    /// The preprocessing these parameters describe.
    pub fn preprocessing(&self) -> Preprocessing {
        Preprocessing {
            input_size: self.input_size,
            resize_shorter: self.resize_shorter,
            mean: self.mean,
            std: self.std,
            scale: 1.0 / 255.0,
        }
    }
}

impl Checked for OnnxParams {
    type Output = OnnxParams;
    /// Checks the numbers; [`OnnxBackbone::load`] checks the model against them.
    fn check(&self) -> Result<OnnxParams, ParamError> {
        if self.input_size < 8 {
            return Err(ParamError::new(
                KIND,
                "input_size",
                self.input_size,
                "an integer >= 8",
            ));
        }
        if let Some(r) = self.resize_shorter {
            if r < self.input_size {
                return Err(ParamError::new(
                    KIND,
                    "resize_shorter",
                    r,
                    format!("an integer >= input_size ({})", self.input_size),
                ));
            }
        }
        if let Some(s) = self.std.iter().find(|s| !(s.is_finite() && **s > 0.0)) {
            return Err(ParamError::new(KIND, "std", s, "three finite numbers > 0"));
        }
        if let Some(m) = self.mean.iter().find(|m| !m.is_finite()) {
            return Err(ParamError::new(KIND, "mean", m, "three finite numbers"));
        }
        if self.threads == Some(0) {
            return Err(ParamError::new(KIND, "threads", 0, "an integer >= 1"));
        }
        Ok(self.clone())
    }
}

/// Why a model cannot be used; each names the file.
#[derive(Debug, Error)]
pub enum OnnxError {
    /// The file could not be read or parsed.
    #[error("{path}: {message}")]
    File {
        /// The model file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The graph uses operators the engine does not implement.
    #[error("{path}: {0} not supported by tract, Curio's ONNX engine (export with another opset, or compute the features in your own code and bring them with `kind = \"precomputed\"`)", .list.iter().map(|u| u.to_string()).collect::<Vec<_>>().join(", "))]
    Unsupported {
        /// The model file.
        path: PathBuf,
        /// The operators and the nodes using them.
        list: Vec<Unsupported>,
    },
    /// The model's input or output does not fit an image feature extractor.
    #[error("{path}: {message}")]
    Shape {
        /// The model file.
        path: PathBuf,
        /// What does not fit.
        message: String,
    },
}

/// An ONNX model with its preprocessing and pooling: a [`FeatureExtractor`].
#[derive(Debug, Clone)]
pub struct OnnxBackbone {
    engine: Option<std::sync::Arc<curio_backbone::nhwc::Engine>>,
    plan: std::sync::Arc<TypedRunnableModel>,
    params: OnnxParams,
    pre: Preprocessing,
    dim: usize,
    sha256: String,
    threads: usize,
}

fn shape_text(dims: &[String]) -> String {
    format!("({})", dims.join(", "))
}

impl OnnxBackbone {
    /// Load `params.file` and check it: every operator implemented, one float input of shape
    /// (batch, 3, H, W) whose H and W are free or `input_size`, the output named by
    /// `params.output` (or the first) of a rank that `params.pool` reads.
    pub fn load(params: &OnnxParams) -> Result<Self, OnnxError> {
        let path = params.file.as_path();
        let file_err = |m: String| OnnxError::File {
            path: path.to_path_buf(),
            message: m,
        };
        let shape_err = |m: String| OnnxError::Shape {
            path: path.to_path_buf(),
            message: m,
        };
        let bytes =
            std::fs::read(path).map_err(|e| file_err(format!("cannot read the model: {e}")))?;
        let sha256 = curio_core::sha256_hex(&bytes);
        let onnx = tract_onnx::onnx();
        let proto = onnx
            .proto_model_for_read(&mut bytes.as_slice())
            .map_err(|e| file_err(format!("not a readable ONNX model ({e})")))?;
        let graph = proto
            .graph
            .as_ref()
            .ok_or_else(|| file_err("the model has no graph".into()))?;
        let missing = unsupported_operators(&onnx, graph);
        if !missing.is_empty() {
            return Err(OnnxError::Unsupported {
                path: path.to_path_buf(),
                list: missing,
            });
        }
        let (input, dims) = check::image_input(graph).map_err(shape_err)?;
        let s = params.input_size;
        let fixed = |d: &str| d.parse::<usize>().ok();
        if dims.len() != 4 || fixed(&dims[1]) != Some(3) || fixed(&dims[0]).is_some_and(|b| b != 1)
        {
            return Err(shape_err(format!(
                "input `{input}` has shape {}; Curio feeds images as (batch, 3, H, W), with the batch free or 1",
                shape_text(&dims)
            )));
        }
        for (axis, d) in [("H", &dims[2]), ("W", &dims[3])] {
            if fixed(d).is_some_and(|v| v != s) {
                return Err(shape_err(format!(
                    "input `{input}` has {axis} = {d} in its shape {}, but input_size = {s}; set input_size = {d}",
                    shape_text(&dims)
                )));
            }
        }
        let outputs: Vec<String> = graph.output.iter().map(|o| o.name.clone()).collect();
        let output = match &params.output {
            Some(o) if outputs.contains(o) => o.clone(),
            Some(o) => {
                return Err(shape_err(format!(
                    "output = {o:?} is not an output of the model; its outputs: {}",
                    outputs.join(", ")
                )))
            }
            None => outputs
                .first()
                .cloned()
                .ok_or_else(|| shape_err("the model has no output".into()))?,
        };
        let ctx = |what: &str, e: TractError| file_err(format!("{what}: {e:#}"));
        let mut model = onnx
            .model_for_proto_model(&proto)
            .map_err(|e| ctx("cannot build the graph", e))?;
        // One image per run: tract's plan for a fixed batch of 1 ran MobileNetV2 1.8x faster
        // than one for 16 images and 5x faster than one with a symbolic batch (examples/speed.rs
        // and bench extract --backbone onnx), and it also serves exports whose batch is fixed
        // at 1.
        model = model
            .with_input_fact(0, f32::fact([1, 3, s, s]).into())
            .map_err(|e| ctx("cannot set its input", e))?;
        model
            .select_outputs_by_name([output.as_str()])
            .map_err(|e| ctx("cannot select its output", e))?;
        let typed = model
            .into_optimized()
            .map_err(|e| ctx(&format!("cannot run it on (1, 3, {s}, {s}) input"), e))?;
        let fact = typed
            .output_fact(0)
            .map_err(|e| ctx("no output fact", e))?
            .clone();
        // Shown with its first axis as the batch the model is run on image by image.
        let out_dims: Vec<String> = fact
            .shape
            .iter()
            .enumerate()
            .map(|(i, d)| {
                if i == 0 {
                    "batch".into()
                } else {
                    d.to_string()
                }
            })
            .collect();
        let rank_ok = match params.pool {
            Pool::None => out_dims.len() == 2,
            Pool::Mean => out_dims.len() == 3 || out_dims.len() == 4,
            Pool::Cls => out_dims.len() == 3,
        };
        if !rank_ok {
            return Err(shape_err(format!(
                "output `{output}` has shape {}, but pool = \"{}\" reads rank {}",
                shape_text(&out_dims),
                serde_plain(params.pool),
                params.pool.ranks()
            )));
        }
        if fact.datum_type != f32::datum_type() {
            return Err(shape_err(format!(
                "output `{output}` is {:?}; Curio reads float32 features",
                fact.datum_type
            )));
        }
        let dim_axis = match (params.pool, out_dims.len()) {
            (Pool::Mean, 4) => 1,
            _ => out_dims.len() - 1,
        };
        let dim = fact.shape[dim_axis].to_usize().map_err(|_| {
            shape_err(format!(
                "output `{output}` has shape {}: its feature axis ({}) must have a fixed size",
                shape_text(&out_dims),
                out_dims[dim_axis]
            ))
        })?;
        let plan = typed
            .into_runnable()
            .map_err(|e| ctx("cannot plan it", e))?;
        let threads = params
            .threads
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
        let engine = match params.engine {
            Runner::Tract => None,
            Runner::Auto => {
                let pooled = params.pool == Pool::None && out_dims.len() == 2;
                let mean_of_map = params.pool == Pool::Mean && out_dims.len() == 4;
                (pooled || mean_of_map)
                    .then(|| engine::mobile_engine(graph, &input, &output, pooled))
                    .flatten()
                    .filter(|e| e.dim() == dim)
                    .map(std::sync::Arc::new)
            }
        };
        Ok(Self {
            engine,
            plan,
            pre: params.preprocessing(),
            params: params.clone(),
            dim,
            sha256,
            threads,
        })
    }

    /// The parameters it was loaded with.
    pub fn params(&self) -> &OnnxParams {
        &self.params
    }

    /// Which engine runs the model: `"curio-engine"` (a MobileNet-shaped graph on Curio's
    /// channels-last engine) or `"tract"`.
    pub fn runs_on(&self) -> &'static str {
        if self.engine.is_some() {
            "curio-engine"
        } else {
            "tract"
        }
    }

    /// The pooled rows (unit length when `normalize`) of `n` preprocessed images (`input`:
    /// (n, 3, S, S) in CHW order).
    pub fn features(&self, input: &[f32], n: usize) -> Result<Array2<f32>, CurioError> {
        let mut rows = self.raw_features(input, n)?;
        if self.params.normalize {
            curio_core::unit_rows(&mut rows);
        }
        Ok(rows)
    }

    /// The pooled rows: on Curio's engine, or with the batch split over the threads, each
    /// running tract's plan on its share.
    fn raw_features(&self, input: &[f32], n: usize) -> Result<Array2<f32>, CurioError> {
        if n == 0 {
            return Ok(Array2::zeros((0, self.dim)));
        }
        if let Some(e) = &self.engine {
            let s = self.pre.input_size;
            let tensor_err = |e: candle_core::Error| CurioError::Tensor(e.to_string());
            let x = candle_core::Tensor::from_slice(input, (n, 3, s, s), &candle_core::Device::Cpu)
                .map_err(tensor_err)?;
            let f = e.features(&x).map_err(tensor_err)?;
            let v = f
                .flatten_all()
                .and_then(|t| t.to_vec1::<f32>())
                .map_err(tensor_err)?;
            return Array2::from_shape_vec((n, self.dim), v)
                .map_err(|e| CurioError::Tensor(e.to_string()));
        }
        let per_image = input.len() / n;
        let parts = self.threads.clamp(1, n);
        let share = n.div_ceil(parts);
        if parts == 1 {
            return self.run_plan(input, n);
        }
        let results: Vec<curio_core::Result<Array2<f32>>> = std::thread::scope(|sc| {
            let handles: Vec<_> = input
                .chunks(share * per_image)
                .map(|c| sc.spawn(move || self.run_plan(c, c.len() / per_image)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("an ONNX worker panicked"))
                .collect()
        });
        let mut rows = Vec::with_capacity(n * self.dim);
        for r in results {
            rows.extend(r?.iter());
        }
        Ok(Array2::from_shape_vec((n, self.dim), rows).expect("n x dim"))
    }

    /// The plan run on each of `n` preprocessed images in turn, pooled into rows.
    fn run_plan(&self, input: &[f32], n: usize) -> Result<Array2<f32>, CurioError> {
        let per = input.len() / n.max(1);
        let mut rows = Array2::<f32>::zeros((n, self.dim));
        for (i, image) in input.chunks(per).enumerate() {
            rows.row_mut(i).assign(&self.run_one(image)?.row(0));
        }
        Ok(rows)
    }

    /// One run of the plan on one preprocessed image: its pooled row, as a 1 x dim matrix.
    fn run_one(&self, input: &[f32]) -> Result<Array2<f32>, CurioError> {
        let n = 1;
        let s = self.pre.input_size;
        let t = Tensor::from_shape(&[n, 3, s, s], input)
            .map_err(|e| CurioError::Tensor(e.to_string()))?;
        let out = self
            .plan
            .run(tvec!(t.into()))
            .map_err(|e| CurioError::Tensor(format!("{}: {e:#}", self.params.file.display())))?;
        let tract_view = out[0]
            .to_plain_array_view::<f32>()
            .map_err(|e| CurioError::Tensor(e.to_string()))?;
        let shape = tract_view.shape().to_vec();
        let data: Vec<f32> = tract_view.iter().copied().collect();
        let view =
            ArrayViewD::from_shape(shape, &data).map_err(|e| CurioError::Tensor(e.to_string()))?;
        let rows = match (self.params.pool, view.ndim()) {
            (Pool::None, 2) => view.into_dimensionality().expect("rank 2").to_owned(),
            (Pool::Cls, 3) => view
                .index_axis(Axis(1), 0)
                .into_dimensionality()
                .expect("rank 2")
                .to_owned(),
            (Pool::Mean, 3) => view
                .mean_axis(Axis(1))
                .expect("tokens")
                .into_dimensionality()
                .expect("rank 2"),
            (Pool::Mean, 4) => {
                let v = view.into_dimensionality::<ndarray::Ix4>().expect("rank 4");
                let (n, c, h, w) = v.dim();
                let mut r = Array2::<f32>::zeros((n, c));
                for ((i, j), x) in r.indexed_iter_mut() {
                    *x = v.slice(ndarray::s![i, j, .., ..]).iter().sum::<f32>() / (h * w) as f32;
                }
                r
            }
            (_, r) => {
                return Err(CurioError::Tensor(format!(
                    "{}: the output has rank {r} at run time",
                    self.params.file.display()
                )))
            }
        };
        if rows.dim() != (n, self.dim) {
            return Err(CurioError::Tensor(format!(
                "{}: {:?} features for {n} images of width {}",
                self.params.file.display(),
                rows.dim(),
                self.dim
            )));
        }
        Ok(rows)
    }
}

fn serde_plain(p: Pool) -> &'static str {
    match p {
        Pool::None => "none",
        Pool::Mean => "mean",
        Pool::Cls => "cls",
    }
}

impl FeatureExtractor for OnnxBackbone {
    fn name(&self) -> &str {
        KIND
    }
    fn dim(&self) -> usize {
        self.dim
    }
    fn preprocessing(&self) -> &Preprocessing {
        &self.pre
    }
    /// The model file's sha256, with the output, pooling and engine that read it (Curio's
    /// engine and tract round differently, within about 1e-5).
    fn fingerprint(&self) -> String {
        let p = &self.params;
        format!(
            "{}:{}:{}:{}:{}",
            self.sha256,
            p.output.as_deref().unwrap_or(""),
            serde_plain(p.pool),
            if p.normalize { "unit" } else { "raw" },
            self.runs_on()
        )
    }
    /// Preprocesses the images, then [`OnnxBackbone::features`].
    fn extract(&self, images: &[image::RgbImage]) -> curio_core::Result<Array2<f32>> {
        let mut input = Vec::with_capacity(images.len() * 3 * self.pre.input_size.pow(2));
        for img in images {
            input.extend(self.pre.chw(img));
        }
        self.features(&input, images.len())
    }
}

#[cfg(test)]
mod tests;
