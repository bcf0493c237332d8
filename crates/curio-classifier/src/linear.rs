use candle_core::{Device, Tensor};
use candle_nn::{Linear, Module};
use curio_core::{
    argmax_rows, check_positive, check_range, Checked, Classifier, ClassifierState, ClusterMemory,
    CurioError, FitInPlace, ParamError, Result, TrainingSet,
};
use ndarray::{Array2, ArrayView2};
use rand::seq::SliceRandom;
use rand::{Rng, RngCore};
use serde::{Deserialize, Serialize};

use crate::fused::{self, Aligned, SoftmaxSgd};
use crate::ops::{gemm_into, matmul_nt, matmul_tn, softmax_grad, SgdStep};
use crate::{tensor_err, SgdMomentumConfig};

/// Parameters of [`LinearHead`] (defaults: the authors' values, SPEC section 5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinearHeadParams {
    /// SGD learning rate.
    pub lr: f64,
    /// SGD momentum.
    pub momentum: f64,
    /// L2 weight decay.
    pub weight_decay: f64,
    /// Passes over the training set per increment.
    pub epochs: usize,
    /// Mini-batch size.
    pub batch_size: usize,
    /// How a training step is computed: `fused` (one SIMD pass, the default) or `reference`
    /// (ten candle ops per step, as first written; slower, for checking and before/after runs).
    pub step: HeadStep,
    /// Continue from the previous increment's weights (new classes start from the usual
    /// initialisation) for `warm_epochs` passes, instead of rebuilding the head from scratch
    /// for `epochs` passes as the paper does (the default, false).
    pub warm_start: bool,
    /// Passes over the training set per increment when `warm_start` continues a fitted head.
    pub warm_epochs: usize,
    /// With `warm_start`, the share of the previous weights a continued head starts from:
    /// `keep` x previous + (1 - `keep`) x a fresh initialisation ("shrink and perturb"). 1
    /// continues the previous weights as they are; 0 starts as the rebuild does.
    pub warm_keep: f64,
}

/// The implementation of the head's training step; both compute the same SGD update and differ
/// only in summation order (rounding).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HeadStep {
    /// [`crate::fused::SoftmaxSgd`]: logits, softmax, gradient and update in one pass.
    #[default]
    Fused,
    /// Candle ops with serial kernels ([`crate::ops`]).
    Reference,
}

impl Default for LinearHeadParams {
    fn default() -> Self {
        Self {
            lr: 0.01,
            momentum: 0.9,
            weight_decay: 5e-4,
            epochs: 25,
            batch_size: 64,
            step: HeadStep::Fused,
            warm_start: false,
            warm_epochs: 5,
            warm_keep: 0.25,
        }
    }
}

impl Checked for LinearHeadParams {
    type Output = LinearHead;
    fn check(&self) -> Result<LinearHead, ParamError> {
        let c = "linear";
        check_positive(c, "lr", self.lr)?;
        check_range(c, "momentum", self.momentum, 0.0, 0.999_999)?;
        check_range(c, "weight_decay", self.weight_decay, 0.0, f64::MAX)?;
        if self.epochs == 0 {
            return Err(ParamError::new(c, "epochs", 0, "an integer >= 1"));
        }
        if self.batch_size == 0 {
            return Err(ParamError::new(c, "batch_size", 0, "an integer >= 1"));
        }
        if self.warm_epochs == 0 {
            return Err(ParamError::new(c, "warm_epochs", 0, "an integer >= 1"));
        }
        check_range(c, "warm_keep", self.warm_keep, 0.0, 1.0)?;
        Ok(LinearHead {
            params: self.clone(),
            layer: None,
            rows: Scratch::default(),
        })
    }
}

/// Floats in a cache line: [`LinearHead::fit_in_place`] starts its rows on one.
const ROW_ALIGN: usize = 16;

/// Rows per forward pass when predicting.
const PREDICT_CHUNK: usize = 4096;

/// A linear softmax head over the classes seen so far, in candle.
#[derive(Debug, Clone)]
pub struct LinearHead {
    params: LinearHeadParams,
    layer: Option<Linear>,
    /// The padded training rows, kept between fits (see [`Scratch`]).
    rows: Scratch,
}

/// A buffer reused from one fit to the next, so that the growing training set is not
/// allocated (and page-faulted) afresh every increment. A clone starts empty.
#[derive(Default)]
struct Scratch(Aligned);

impl Clone for Scratch {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl std::fmt::Debug for Scratch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Scratch({} floats)", self.0.len())
    }
}

impl LinearHead {
    /// The fitted layer, if any.
    pub fn layer(&self) -> Option<&Linear> {
        self.layer.as_ref()
    }

    /// `x W^T + b` (rows x classes) straight from `x`'s memory: the single matrix product that
    /// candle's `Linear::forward` runs (the same `gemm` call, strides and threads), then its bias
    /// addition, so the bits are the same without copying `x` into a tensor.
    pub fn logits(&self, x: ArrayView2<'_, f32>) -> Result<Vec<f32>> {
        let layer = self.fitted()?;
        let x = x.as_standard_layout();
        let (n, d) = x.dim();
        let w: Vec<f32> = layer
            .weight()
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .map_err(tensor_err)?;
        let b: Vec<f32> = layer
            .bias()
            .expect("a bias")
            .to_vec1()
            .map_err(tensor_err)?;
        let c = b.len();
        if w.len() != c * d {
            return Err(CurioError::Dimension {
                expected: w.len() / c.max(1),
                got: d,
            });
        }
        let mut z = vec![0f32; n * c];
        let threads = candle_core::utils::get_num_threads();
        let parallelism = if threads > 1 {
            gemm::Parallelism::Rayon(threads)
        } else {
            gemm::Parallelism::None
        };
        // x is n x d row-major; w (c x d, row-major) is read as its d x c transpose.
        let xs = x.as_slice().expect("standard layout");
        gemm_into(&mut z, (n, c, d), (xs, d, 1), (&w, 1, d), parallelism);
        for row in z.chunks_exact_mut(c.max(1)) {
            for (v, bias) in row.iter_mut().zip(&b) {
                *v += bias;
            }
        }
        Ok(z)
    }

    fn fitted(&self) -> Result<&Linear> {
        self.layer
            .as_ref()
            .ok_or_else(|| CurioError::Empty("linear head not fitted".into()))
    }

    fn layer_classes(&self) -> usize {
        self.layer
            .as_ref()
            .and_then(|l| l.weight().dim(0).ok())
            .unwrap_or(0)
    }

    fn init(&self, c: usize, d: usize, rng: &mut dyn RngCore) -> (Vec<f32>, Vec<f32>) {
        // PyTorch's default init for nn.Linear: U(-1/sqrt(d), 1/sqrt(d)) for weight and bias.
        let bound = 1.0 / (d as f32).sqrt();
        let w: Vec<f32> = (0..c * d).map(|_| rng.gen_range(-bound..bound)).collect();
        let b: Vec<f32> = (0..c).map(|_| rng.gen_range(-bound..bound)).collect();
        (w, b)
    }

    /// The weights training starts from and the passes it makes: a fresh initialisation for
    /// `epochs`, or with `warm_start` and a fitted head of `d` inputs, its rows for the classes
    /// it knows (the first ones: classes are appended), mixed with the fresh ones as
    /// `warm_keep` says, and fresh rows for the rest, for `warm_epochs`.
    fn start(&self, c: usize, d: usize, rng: &mut dyn RngCore) -> (Vec<f32>, Vec<f32>, usize) {
        let (mut w, mut b) = self.init(c, d, rng);
        let prev = self.layer.as_ref().filter(|_| self.params.warm_start);
        let Some(l) = prev else {
            return (w, b, self.params.epochs);
        };
        let (Ok(pw), Ok(pb)) = (
            l.weight().flatten_all().and_then(|t| t.to_vec1::<f32>()),
            l.bias().expect("a bias").to_vec1::<f32>(),
        ) else {
            return (w, b, self.params.epochs);
        };
        let known = pb.len();
        if known > c || pw.len() != known * d {
            return (w, b, self.params.epochs);
        }
        let keep = self.params.warm_keep as f32;
        let mix = |to: &mut [f32], from: &[f32]| {
            if keep == 1.0 {
                to.copy_from_slice(from);
            } else {
                for (t, f) in to.iter_mut().zip(from) {
                    *t = keep * f + (1.0 - keep) * *t;
                }
            }
        };
        mix(&mut w[..known * d], &pw);
        mix(&mut b[..known], &pb);
        (w, b, self.params.warm_epochs)
    }

    fn sgd_config(&self) -> SgdMomentumConfig {
        SgdMomentumConfig {
            lr: self.params.lr,
            momentum: self.params.momentum,
            weight_decay: self.params.weight_decay,
        }
    }

    /// Mini-batch SGD on softmax cross-entropy, one [`SoftmaxSgd`] step per batch, on rows
    /// copied into `x` with their bias column and padding (see [`LinearHead::train_rows`]).
    fn train(
        &self,
        data: &TrainingSet,
        rng: &mut dyn RngCore,
        x: &mut Aligned,
    ) -> candle_core::Result<Linear> {
        let (n, d) = data.x.dim();
        let s = fused::stride(d);
        x.reset(n * s);
        for (dst, src) in x.chunks_exact_mut(s).zip(data.x.rows()) {
            for (o, v) in dst.iter_mut().zip(src) {
                *o = *v;
            }
            dst[d] = 1.0;
        }
        self.train_rows(x, d, data, rng)
    }

    /// [`LinearHead::train`] with the rows laid out in their own buffer: each row moves, last
    /// first, to a stride of [`fused::stride`] from a cache-line boundary, and gains its bias
    /// column and zero padding. The same values as the copy, so the same bits. `data.x` is left
    /// empty, holding the buffer.
    fn train_in_place(
        &self,
        data: &mut TrainingSet,
        rng: &mut dyn RngCore,
    ) -> candle_core::Result<Linear> {
        let (n, d) = data.x.dim();
        let s = fused::stride(d);
        let (mut v, offset) = std::mem::take(&mut data.x).into_raw_vec_and_offset();
        // A standard-layout array: its n x d values are contiguous from `offset`.
        v.drain(..offset.unwrap_or(0));
        v.truncate(n * d);
        v.reserve((ROW_ALIGN + n * s).saturating_sub(v.len()));
        // Floats from the buffer's start to the first cache-line boundary.
        let a = v.as_ptr().align_offset(4 * ROW_ALIGN).min(ROW_ALIGN - 1);
        v.resize(a + n * s, 0.0);
        // Row i goes from i d to a + i s >= i d, so no row is overwritten before it moves.
        for i in (0..n).rev() {
            let to = a + i * s;
            v.copy_within(i * d..(i + 1) * d, to);
            v[to + d] = 1.0;
            v[to + d + 1..to + s].fill(0.0);
        }
        let layer = self.train_rows(&v[a..], d, data, rng);
        v.clear();
        data.x = Array2::from_shape_vec((0, d), v).expect("an empty array");
        layer
    }

    /// Mini-batch SGD on `x`: rows of [`fused::stride`] values, `d` features, then 1 (the
    /// bias rides along as a last weight column; weight decay applies to it as in PyTorch's
    /// SGD), then zeros. Each epoch shuffles the row order with `rng`.
    fn train_rows(
        &self,
        x: &[f32],
        d: usize,
        data: &TrainingSet,
        rng: &mut dyn RngCore,
    ) -> candle_core::Result<Linear> {
        let n = data.y.len();
        let c = data.n_classes;
        let (w, b, epochs) = self.start(c, d, rng);
        let s = fused::stride(d);
        let mut wb = vec![0f32; c * s];
        for k in 0..c {
            wb[k * s..k * s + d].copy_from_slice(&w[k * d..(k + 1) * d]);
            wb[k * s + d] = b[k];
        }
        let labels: Vec<u32> = data.y.iter().map(|&y| y as u32).collect();
        let p = &self.params;
        let mut model = SoftmaxSgd::new(wb, c, s, p.batch_size.min(n), self.sgd_config())
            .with_threads(fused::threads_for(n));
        let mut order: Vec<u32> = (0..n as u32).collect();
        for _ in 0..epochs {
            order.shuffle(rng);
            model.pass(x, &order, p.batch_size, &labels);
        }
        let wb = model.weights();
        let w: Vec<f32> = wb
            .chunks_exact(s)
            .flat_map(|r| r[..d].iter().copied())
            .collect();
        let b: Vec<f32> = wb.chunks_exact(s).map(|r| r[d]).collect();
        let dev = Device::Cpu;
        Ok(Linear::new(
            Tensor::from_vec(w, (c, d), &dev)?,
            Some(Tensor::from_vec(b, c, &dev)?),
        ))
    }

    /// The head's training as first written, ten candle ops per step ([`crate::ops`]): the
    /// oracle the fused step is tested against (`step = "reference"`). Same initialisation and
    /// batch order as the fused training for the same generator.
    pub fn train_reference(
        &self,
        data: &TrainingSet,
        rng: &mut dyn RngCore,
    ) -> candle_core::Result<Linear> {
        let dev = Device::Cpu;
        let (n, d) = data.x.dim();
        let c = data.n_classes;
        let (w, b, epochs) = self.start(c, d, rng);
        let mut wb = Tensor::cat(
            &[
                Tensor::from_vec(w, (c, d), &dev)?,
                Tensor::from_vec(b, (c, 1), &dev)?,
            ],
            1,
        )?;
        let p = &self.params;
        let step = SgdStep::new(self.sgd_config());
        let mut xa = Vec::with_capacity(n * (d + 1));
        for row in data.x.rows() {
            xa.extend(row.iter());
            xa.push(1.0);
        }
        let x = Tensor::from_vec(xa, (n, d + 1), &dev)?;
        let mut onehot = vec![0f32; n * c];
        for (i, &y) in data.y.iter().enumerate() {
            onehot[i * c + y] = 1.0;
        }
        let onehot = Tensor::from_vec(onehot, (n, c), &dev)?;
        let mut order: Vec<u32> = (0..n as u32).collect();
        for _ in 0..epochs {
            order.shuffle(rng);
            let idx = Tensor::from_slice(&order, n, &dev)?;
            let (xe, ye) = (x.index_select(&idx, 0)?, onehot.index_select(&idx, 0)?);
            let mut start = 0;
            while start < n {
                let len = p.batch_size.min(n - start);
                let xb = xe.narrow(0, start, len)?;
                let g = softmax_grad(&matmul_nt(&xb, &wb)?, &ye.narrow(0, start, len)?)?;
                wb = step.apply(&wb, &matmul_tn(&g, &xb)?)?;
                start += len;
            }
        }
        let w = wb.narrow(1, 0, d)?.contiguous()?;
        let b = wb.narrow(1, d, 1)?.flatten_all()?;
        Ok(Linear::new(w, Some(b)))
    }
}

impl Classifier for LinearHead {
    fn name(&self) -> &str {
        "linear"
    }

    fn fit(
        &mut self,
        data: &TrainingSet,
        _memory: &ClusterMemory,
        rng: &mut dyn RngCore,
    ) -> Result<()> {
        if data.x.nrows() == 0 {
            return Err(CurioError::Empty(
                "no training vectors for the linear head".into(),
            ));
        }
        let layer = match self.params.step {
            HeadStep::Fused => {
                let mut rows = std::mem::take(&mut self.rows.0);
                let layer = self.train(data, rng, &mut rows);
                self.rows.0 = rows;
                layer
            }
            HeadStep::Reference => self.train_reference(data, rng),
        };
        self.layer = Some(layer.map_err(tensor_err)?);
        Ok(())
    }

    fn in_place(&mut self) -> Option<&mut dyn FitInPlace> {
        Some(self)
    }

    fn predict_proba(&self, x: ArrayView2<'_, f32>) -> Result<Array2<f32>> {
        let layer = self.fitted()?;
        let x = x.as_standard_layout();
        let (n, d) = x.dim();
        let xs = x.as_slice().expect("standard layout");
        // Rows go through candle in chunks of PREDICT_CHUNK (the last one takes the remainder,
        // so none is smaller): a copy of the whole test set would be allocated afresh every
        // increment. Chunks this large take the same kernels as the whole, so the bits match.
        let mut out = Vec::with_capacity(n * self.layer_classes());
        let mut start = 0;
        while start < n {
            let rows = if n - start < 2 * PREDICT_CHUNK {
                n - start
            } else {
                PREDICT_CHUNK
            };
            let t = Tensor::from_slice(&xs[start * d..(start + rows) * d], (rows, d), &Device::Cpu)
                .map_err(tensor_err)?;
            let p = layer
                .forward(&t)
                .and_then(|z| candle_nn::ops::softmax_last_dim(&z))
                .and_then(|p| p.flatten_all()?.to_vec1::<f32>())
                .map_err(tensor_err)?;
            out.extend(p);
            start += rows;
        }
        let c = self.layer_classes();
        Ok(Array2::from_shape_vec((n, c), out).expect("n x c"))
    }

    /// The argmax of the logits: the same ranking as the probabilities without computing them.
    /// The logits are candle's, bit for bit ([`LinearHead::logits`]).
    fn predict(&self, x: ArrayView2<'_, f32>) -> Result<Vec<usize>> {
        let c = self.layer_classes();
        let z = self.logits(x)?;
        Ok(argmax_rows(
            ArrayView2::from_shape((x.nrows(), c), &z).expect("n x c"),
        ))
    }

    fn state(&self) -> ClassifierState {
        let mut s = ClassifierState::default();
        if let Some(l) = &self.layer {
            for (name, t) in [("weight", l.weight()), ("bias", l.bias().expect("bias"))] {
                let v = t
                    .flatten_all()
                    .and_then(|f| f.to_vec1::<f32>())
                    .expect("f32 tensor");
                s.tensors.insert(name.into(), (t.dims().to_vec(), v));
            }
        }
        s
    }

    fn load_state(&mut self, state: &ClassifierState) -> Result<()> {
        let get = |name: &str| -> Result<Tensor> {
            let (shape, v) = state
                .tensors
                .get(name)
                .ok_or_else(|| CurioError::State(format!("linear head state lacks `{name}`")))?;
            Tensor::from_slice(v, shape.as_slice(), &Device::Cpu).map_err(tensor_err)
        };
        if state.tensors.is_empty() {
            self.layer = None;
            return Ok(());
        }
        let (w, b) = (get("weight")?, get("bias")?);
        if w.rank() != 2 || b.dims() != [w.dims()[0]] {
            return Err(CurioError::State(format!(
                "linear head: weight {:?} and bias {:?} do not fit together",
                w.dims(),
                b.dims()
            )));
        }
        self.layer = Some(Linear::new(w, Some(b)));
        Ok(())
    }
}

impl FitInPlace for LinearHead {
    /// The fused step on the learner's own buffer, grown to [`FitInPlace::rows_capacity`]
    /// ([`LinearHead::train_in_place`]): no copy of the rows, the same bits as `fit`.
    fn fit_in_place(
        &mut self,
        data: &mut TrainingSet,
        memory: &ClusterMemory,
        rng: &mut dyn RngCore,
    ) -> Result<()> {
        let plain = data.x.is_standard_layout();
        if self.params.step != HeadStep::Fused || data.x.nrows() == 0 || !plain {
            return self.fit(data, memory, rng);
        }
        let layer = self.train_in_place(data, rng);
        self.layer = Some(layer.map_err(tensor_err)?);
        Ok(())
    }

    fn rows_capacity(&self, rows: usize, dim: usize) -> usize {
        ROW_ALIGN + rows * fused::stride(dim)
    }
}
