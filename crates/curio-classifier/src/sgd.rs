use candle_core::{backprop::GradStore, Result, Var};

use crate::ops::SgdStep;
use candle_nn::Optimizer;

/// Configuration of [`SgdMomentum`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SgdMomentumConfig {
    /// Step size.
    pub lr: f64,
    /// Momentum factor (0 disables the buffer).
    pub momentum: f64,
    /// L2 penalty added to the gradient.
    pub weight_decay: f64,
}

impl Default for SgdMomentumConfig {
    fn default() -> Self {
        Self {
            lr: 0.01,
            momentum: 0.9,
            weight_decay: 5e-4,
        }
    }
}

/// SGD with momentum and weight decay, PyTorch semantics:
/// `g = grad + wd * w; buf = momentum * buf + g` (`buf = g` at the first step); `w -= lr * buf`.
/// A `candle_nn::Optimizer`; each variable's update is one [`SgdStep`] (which holds its buffer).
#[derive(Debug)]
pub struct SgdMomentum {
    vars: Vec<(Var, SgdStep)>,
    config: SgdMomentumConfig,
}

impl Optimizer for SgdMomentum {
    type Config = SgdMomentumConfig;

    fn new(vars: Vec<Var>, config: SgdMomentumConfig) -> Result<Self> {
        let vars = vars
            .into_iter()
            .filter(|v| v.dtype().is_float())
            .map(|v| (v, SgdStep::new(config)))
            .collect();
        Ok(Self { vars, config })
    }

    fn step(&mut self, grads: &GradStore) -> Result<()> {
        for (var, step) in &self.vars {
            if let Some(grad) = grads.get(var) {
                var.set(&step.apply(var.as_tensor(), grad)?)?;
            }
        }
        Ok(())
    }

    fn learning_rate(&self) -> f64 {
        self.config.lr
    }

    fn set_learning_rate(&mut self, lr: f64) {
        self.config.lr = lr;
        for (_, step) in &mut self.vars {
            step.set_learning_rate(lr);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};

    #[test]
    fn matches_the_pytorch_update_by_hand() {
        // loss = sum(w * [1, 2]) so grad = [1, 2]; w0 = [1, 1].
        let w = Var::from_slice(&[1f32, 1.0], 2, &Device::Cpu).unwrap();
        let cfg = SgdMomentumConfig {
            lr: 0.1,
            momentum: 0.5,
            weight_decay: 0.1,
        };
        let mut opt = SgdMomentum::new(vec![w.clone()], cfg).unwrap();
        let k = Tensor::from_slice(&[1f32, 2.0], 2, &Device::Cpu).unwrap();
        let mut want = [1f64, 1.0];
        let mut bufs = [0f64, 0.0];
        for step in 0..3 {
            let loss = (w.as_tensor() * &k).unwrap().sum_all().unwrap();
            opt.backward_step(&loss).unwrap();
            for i in 0..2 {
                let g = [1.0, 2.0][i] + 0.1 * want[i];
                bufs[i] = if step == 0 { g } else { 0.5 * bufs[i] + g };
                want[i] -= 0.1 * bufs[i];
            }
        }
        let got = w.as_tensor().to_vec1::<f32>().unwrap();
        for i in 0..2 {
            assert!(
                (got[i] as f64 - want[i]).abs() < 1e-6,
                "{got:?} vs {want:?}"
            );
        }
    }
}
