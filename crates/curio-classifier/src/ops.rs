//! Serial CPU kernels for the head's small training matrices, as candle custom ops. candle's
//! matmul and softmax dispatch to the thread pool even for a 64 x 10 batch, which costs more than
//! the arithmetic; these run on the calling thread (the evaluation already runs seeds in parallel).

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

fn flat<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("serial kernel needs contiguous input"),
    }
}

fn contiguous<'a>(s: &'a CpuStorage, l: &Layout) -> Result<(&'a [f32], usize, usize)> {
    let (r, c) = l.shape().dims2()?;
    Ok((flat(s, l)?, r, c))
}

/// `dst (m x n, row-major) = A · B`, with A and B given as (data, row stride, column stride):
/// the one `gemm` call of this crate.
pub(crate) fn gemm_into(
    dst: &mut [f32],
    (m, n, k): (usize, usize, usize),
    (a, a_rs, a_cs): (&[f32], usize, usize),
    (b, b_rs, b_cs): (&[f32], usize, usize),
    parallelism: gemm::Parallelism,
) {
    let last = |rows: usize, cols: usize, rs: usize, cs: usize| {
        (rows.max(1) - 1) * rs + (cols.max(1) - 1) * cs + 1
    };
    assert!(dst.len() >= m * n, "gemm destination too small");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        dst[..m * n].fill(0.0);
        return;
    }
    assert!(a.len() >= last(m, k, a_rs, a_cs) && b.len() >= last(k, n, b_rs, b_cs));
    // SAFETY: the asserts above keep every element the strides reach inside its slice, and
    // `dst` is a distinct mutable slice of at least m * n elements.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

/// `op(A) · op(B)` for contiguous 2-D f32 tensors, `op` an optional transpose.
struct SerialMatMul {
    ta: bool,
    tb: bool,
}

impl CustomOp2 for SerialMatMul {
    fn name(&self) -> &'static str {
        "curio-serial-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, ar, ac) = contiguous(s1, l1)?;
        let (b, br, bc) = contiguous(s2, l2)?;
        // Logical shapes and (row, column) strides after the optional transposes.
        let (m, k, a_rs, a_cs) = if self.ta {
            (ac, ar, 1, ac)
        } else {
            (ar, ac, ac, 1)
        };
        let (k2, n, b_rs, b_cs) = if self.tb {
            (bc, br, 1, bc)
        } else {
            (br, bc, bc, 1)
        };
        if k != k2 {
            candle_core::bail!("serial matmul: inner dimensions {k} and {k2} differ");
        }
        let mut dst = vec![0f32; m * n];
        gemm_into(
            &mut dst,
            (m, n, k),
            (a, a_rs, a_cs),
            (b, b_rs, b_cs),
            gemm::Parallelism::None,
        );
        Ok((CpuStorage::F32(dst), Shape::from((m, n))))
    }
}

/// `(softmax(logits) - targets) / rows`: the gradient of the mean cross-entropy w.r.t. logits.
struct SoftmaxGrad;

impl CustomOp2 for SoftmaxGrad {
    fn name(&self) -> &'static str {
        "curio-softmax-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (z, r, c) = contiguous(s1, l1)?;
        let (t, r2, c2) = contiguous(s2, l2)?;
        if (r, c) != (r2, c2) {
            candle_core::bail!("softmax grad: logits {r}x{c} and targets {r2}x{c2} differ");
        }
        let mut out = vec![0f32; r * c];
        for ((zr, tr), or) in z
            .chunks_exact(c)
            .zip(t.chunks_exact(c))
            .zip(out.chunks_exact_mut(c))
        {
            let m = zr.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            let mut s = 0f32;
            for (o, &v) in or.iter_mut().zip(zr) {
                *o = (v - m).exp();
                s += *o;
            }
            for (o, &y) in or.iter_mut().zip(tr) {
                *o = (*o / s - y) / r as f32;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from((r, c))))
    }
}

/// One SGD step with momentum and weight decay (PyTorch semantics, see
/// [`crate::SgdMomentum`]) fused into a single pass; the op holds the momentum buffer.
#[derive(Debug)]
pub struct SgdStep {
    cfg: crate::SgdMomentumConfig,
    buf: std::sync::Mutex<Option<Vec<f32>>>,
}

impl SgdStep {
    /// A step with an empty momentum buffer.
    pub fn new(cfg: crate::SgdMomentumConfig) -> Self {
        Self {
            cfg,
            buf: std::sync::Mutex::new(None),
        }
    }

    /// Change the step size (the buffer is kept).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// `w` after one step along `grad`.
    pub fn apply(&self, w: &Tensor, grad: &Tensor) -> Result<Tensor> {
        serial(w, grad, self)
    }
}

impl CustomOp2 for SgdStep {
    fn name(&self) -> &'static str {
        "curio-sgd-step"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            candle_core::bail!(
                "sgd step: weights {:?} and gradient {:?} differ",
                l1.shape(),
                l2.shape()
            );
        }
        let (w, g) = (flat(s1, l1)?, flat(s2, l2)?);
        let (lr, mu, wd) = (
            self.cfg.lr as f32,
            self.cfg.momentum as f32,
            self.cfg.weight_decay as f32,
        );
        let mut guard = self.buf.lock().expect("sgd buffer lock");
        let first = guard.is_none();
        let buf = guard.get_or_insert_with(|| vec![0f32; w.len()]);
        let mut out = vec![0f32; w.len()];
        for i in 0..w.len() {
            let d = g[i] + w[i] * wd;
            let dir = if mu == 0.0 {
                d
            } else {
                buf[i] = if first { d } else { buf[i] * mu + d };
                buf[i]
            };
            out[i] = w[i] - dir * lr;
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

fn serial(a: &Tensor, b: &Tensor, op: &impl CustomOp2) -> Result<Tensor> {
    a.contiguous()?.apply_op2_no_bwd(&b.contiguous()?, op)
}

/// `a · bᵀ` on the calling thread.
pub fn matmul_nt(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    serial(
        a,
        b,
        &SerialMatMul {
            ta: false,
            tb: true,
        },
    )
}

/// `aᵀ · b` on the calling thread.
pub fn matmul_tn(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    serial(
        a,
        b,
        &SerialMatMul {
            ta: true,
            tb: false,
        },
    )
}

/// `(softmax(logits) - targets) / rows`.
pub fn softmax_grad(logits: &Tensor, targets: &Tensor) -> Result<Tensor> {
    serial(logits, targets, &SoftmaxGrad)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn kernels_match_candle() {
        let dev = Device::Cpu;
        let a = Tensor::arange(0f32, 12.0, &dev)
            .unwrap()
            .reshape((3, 4))
            .unwrap()
            .sin()
            .unwrap();
        let b = Tensor::arange(0f32, 8.0, &dev)
            .unwrap()
            .reshape((2, 4))
            .unwrap()
            .cos()
            .unwrap();
        let c = Tensor::arange(0f32, 6.0, &dev)
            .unwrap()
            .reshape((3, 2))
            .unwrap();
        let close = |x: Tensor, y: Tensor| {
            let d = (x - y)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(d < 1e-5, "{d}");
        };
        close(
            matmul_nt(&a, &b).unwrap(),
            a.matmul(&b.t().unwrap()).unwrap(),
        );
        close(
            matmul_tn(&a, &c).unwrap(),
            a.t().unwrap().matmul(&c).unwrap(),
        );
        let t = Tensor::new(&[[1f32, 0.0], [0.0, 1.0], [1.0, 0.0]], &dev).unwrap();
        let want = ((candle_nn::ops::softmax_last_dim(&c).unwrap() - &t).unwrap() / 3.0).unwrap();
        close(softmax_grad(&c, &t).unwrap(), want);
    }
}
