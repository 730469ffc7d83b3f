//! Adam (PyTorch's formula, no weight decay) with its state held in named tensors so that a
//! checkpoint restores it exactly, plus global-norm gradient clipping. tch's own optimiser
//! wraps libtorch's C++ one, whose moments cannot be saved from Rust.

use std::collections::HashMap;
use std::path::Path;

use tch::nn::VarStore;
use tch::{Device, Tensor};

use crate::error::TrainError;

/// What made [`Adam::guarded_step`] refuse a step: `"loss"` or `"gradient norm"`, and its
/// value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Divergence {
    pub what: &'static str,
    pub value: f64,
}

pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Steps taken (PyTorch's `state["step"]`).
    pub step: i64,
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl Adam {
    /// Adam over the trainable variables of `vs`, in name order.
    pub fn new(vs: &VarStore, lr: f64) -> Self {
        let mut params: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            params,
            m,
            v,
        }
    }

    /// The optimised variables with their names, in name order.
    pub fn params(&self) -> &[(String, Tensor)] {
        &self.params
    }

    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
    }

    /// One guarded training step on `loss` (a scalar): refuses a non-finite loss before
    /// backpropagating and a non-finite gradient norm before stepping, so a diverged step
    /// leaves the weights and moments as they were; clips to `max_norm` when set. Returns the
    /// loss and the gradient norm (before clipping).
    pub fn guarded_step(
        &mut self,
        loss: &Tensor,
        max_norm: Option<f64>,
    ) -> Result<(f64, f64), Divergence> {
        let lv = loss.double_value(&[]);
        if !lv.is_finite() {
            return Err(Divergence {
                what: "loss",
                value: lv,
            });
        }
        self.zero_grad();
        loss.backward();
        let gn = self.clip_grad_norm(max_norm);
        if !gn.is_finite() {
            return Err(Divergence {
                what: "gradient norm",
                value: gn,
            });
        }
        self.step();
        Ok((lv, gn))
    }

    /// The global L2 norm of the gradients; when `max_norm` is set and exceeded, the
    /// gradients are scaled down to it (as `torch.nn.utils.clip_grad_norm_`).
    pub fn clip_grad_norm(&mut self, max_norm: Option<f64>) -> f64 {
        let _g = tch::no_grad_guard();
        let grads: Vec<Tensor> = self
            .params
            .iter()
            .map(|(_, p)| p.grad())
            .filter(|g| g.defined())
            .collect();
        if grads.is_empty() {
            return 0.0;
        }
        let norms: Vec<Tensor> = grads.iter().map(|g| g.norm().unsqueeze(0)).collect();
        let total = Tensor::cat(&norms, 0).norm().double_value(&[]);
        if let Some(max) = max_norm {
            let coef = max / (total + 1e-6);
            if coef < 1.0 && total.is_finite() {
                for mut g in grads {
                    let _ = g.f_mul_scalar_(coef);
                }
            }
        }
        total
    }

    /// One step of `torch.optim.Adam` (no weight decay): `m ← lerp(m, g, 1−β₁)`,
    /// `v ← lerp(v, g², 1−β₂)` (= β₂v + (1−β₂)g²), `p ← p − lr/(1−β₁ᵗ) · m / (√v/√(1−β₂ᵗ) + ε)`,
    /// written as `p − s · m / (√v + ε√(1−β₂ᵗ))` with `s = lr·√(1−β₂ᵗ)/(1−β₁ᵗ)`: seven in-place
    /// kernels and two temporaries per parameter, as many as PyTorch's single-tensor path
    /// (the parity tests hold the result within 1e-6 of it).
    pub fn step(&mut self) {
        let _g = tch::no_grad_guard();
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2_sqrt = (1.0 - self.beta2.powi(self.step as i32)).sqrt();
        let s = self.lr * bc2_sqrt / bc1;
        for (((_, p), m), v) in self.params.iter_mut().zip(&mut self.m).zip(&mut self.v) {
            let g = p.grad();
            if !g.defined() {
                continue;
            }
            let _ = m.f_lerp_(&g, 1.0 - self.beta1);
            let _ = v.f_lerp_(&g.square(), 1.0 - self.beta2);
            let mut denom = v.sqrt();
            let _ = denom.f_add_scalar_(self.eps * bc2_sqrt);
            let _ = denom.f_mul_scalar_(-1.0 / s);
            let _ = p.f_addcdiv_(m, &denom);
        }
    }

    /// Writes the moments as `m.<var>` / `v.<var>` (the step count lives in the trainer state).
    pub fn save(&self, path: &Path) -> Result<(), TrainError> {
        let mut named = Vec::with_capacity(2 * self.params.len());
        for ((name, _), (m, v)) in self.params.iter().zip(self.m.iter().zip(&self.v)) {
            named.push((format!("m.{name}"), m.to_device(Device::Cpu)));
            named.push((format!("v.{name}"), v.to_device(Device::Cpu)));
        }
        Tensor::write_safetensors(&named, path)
            .map_err(TrainError::torch("saving the optimiser state"))
    }

    pub fn load(&mut self, path: &Path, step: i64) -> Result<(), TrainError> {
        let saved: HashMap<String, Tensor> = Tensor::read_safetensors(path)
            .map_err(TrainError::torch("reading the optimiser state"))?
            .into_iter()
            .collect();
        let _g = tch::no_grad_guard();
        for ((name, _), (m, v)) in self.params.iter().zip(self.m.iter_mut().zip(&mut self.v)) {
            for (prefix, dst) in [("m", m), ("v", v)] {
                let key = format!("{prefix}.{name}");
                let src = saved.get(&key).ok_or_else(|| TrainError::BadCheckpoint {
                    model_id: String::new(),
                    reason: format!("the optimiser state has no `{key}`"),
                })?;
                dst.f_copy_(src)
                    .map_err(TrainError::torch("restoring the optimiser state"))?;
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{self, Module};
    use tch::Kind;

    #[test]
    fn adam_matches_the_pytorch_update() {
        // One parameter, grad = 2w (loss w²): after one Adam step from w=1 with lr 0.1,
        // w = 1 - 0.1 · (g/(|g| + eps)) ≈ 0.9.
        let vs = VarStore::new(Device::Cpu);
        let w = vs.root().var("w", &[1], nn::Init::Const(1.0));
        let mut opt = Adam::new(&vs, 0.1);
        let loss = (&w * &w).sum(Kind::Float);
        opt.zero_grad();
        loss.backward();
        assert!((opt.clip_grad_norm(None) - 2.0).abs() < 1e-6);
        opt.step();
        assert!((w.double_value(&[0]) - 0.9).abs() < 1e-6);
    }

    #[test]
    fn clipping_scales_to_the_max_norm() {
        let vs = VarStore::new(Device::Cpu);
        let lin = nn::linear(vs.root() / "l", 4, 4, Default::default());
        let mut opt = Adam::new(&vs, 0.1);
        let x = Tensor::ones([8, 4], (Kind::Float, Device::Cpu)) * 100.0;
        let loss = lin.forward(&x).sum(Kind::Float);
        opt.zero_grad();
        loss.backward();
        let before = opt.clip_grad_norm(Some(1.0));
        assert!(before > 1.0);
        let after = opt.clip_grad_norm(None);
        assert!((after - 1.0).abs() < 1e-4, "{after}");
    }

    #[test]
    fn a_guarded_step_refuses_what_is_not_finite_and_leaves_the_weights() {
        let vs = VarStore::new(Device::Cpu);
        let w = vs.root().var("w", &[1], nn::Init::Const(1.0));
        let mut opt = Adam::new(&vs, 0.1);
        // A NaN loss is refused before backward.
        let nan = (&w * f64::NAN).sum(Kind::Float);
        let d = opt.guarded_step(&nan, None).expect_err("NaN loss");
        assert_eq!(d.what, "loss");
        assert!(d.value.is_nan());
        // A finite loss (√0) whose gradient is infinite: refused before the step.
        let steep = (&w - 1.0).sqrt().sum(Kind::Float);
        let d = opt
            .guarded_step(&steep, None)
            .expect_err("infinite gradient");
        assert_eq!(d.what, "gradient norm");
        assert_eq!(opt.step, 0);
        assert_eq!(w.double_value(&[0]), 1.0);
        // A sound step goes through: loss w², gradient 2.
        let (loss, grad_norm) = opt
            .guarded_step(&(&w * &w).sum(Kind::Float), None)
            .expect("finite step");
        assert_eq!((loss, opt.step), (1.0, 1));
        assert!((grad_norm - 2.0).abs() < 1e-6);
        assert!((w.double_value(&[0]) - 0.9).abs() < 1e-6);
    }
}
