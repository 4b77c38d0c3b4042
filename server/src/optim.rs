//! Adam with L2 weight decay (PyTorch `torch.optim.Adam(weight_decay=...)` semantics) and
//! gradient-norm clipping, written over tensors so its state can be checkpointed with
//! safetensors (tch's C++ optimisers do not expose their moments).

use tch::nn::VarStore;
use tch::{Kind, Tensor};

/// The trainable variables of `vs` sorted by name: the parameter order of [`Adam`].
pub fn trainable_by_name(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut named: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .filter(|(_, t)| t.requires_grad())
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named
}

/// Adam over the trainable variables of one var store, keyed by their paths.
#[derive(Debug)]
pub struct Adam {
    names: Vec<String>,
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: i64,
    /// Learning rate (may be changed every step by a schedule).
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    weight_decay: f64,
}

impl Adam {
    /// An optimiser over every trainable variable of `vs` (betas 0.9/0.999, eps 1e-8).
    pub fn new(vs: &VarStore, lr: f64, weight_decay: f64) -> Self {
        let (names, params): (Vec<_>, Vec<_>) = trainable_by_name(vs).into_iter().unzip();
        let m = params.iter().map(|p| p.zeros_like()).collect();
        let v = params.iter().map(|p| p.zeros_like()).collect();
        Self {
            names,
            params,
            m,
            v,
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
        }
    }

    /// The optimised parameters, in a fixed (name-sorted) order.
    pub fn params(&self) -> &[Tensor] {
        &self.params
    }

    /// Gradients of `loss` with respect to exactly these parameters (nothing accumulates in
    /// `.grad`, so a loss that flows through another network computes none of its weight
    /// gradients).
    pub fn grads(&self, loss: &Tensor) -> Vec<Tensor> {
        Tensor::run_backward(&[loss], &self.params, false, false)
    }

    /// One Adam update with `grads` (one per parameter, in [`Adam::params`] order).
    pub fn step(&mut self, grads: &[Tensor]) {
        self.step += 1;
        let bc1 = 1.0 - self.beta1.powi(self.step as i32);
        let bc2 = 1.0 - self.beta2.powi(self.step as i32);
        tch::no_grad(|| {
            for (((p, m), v), g) in self
                .params
                .iter_mut()
                .zip(self.m.iter_mut())
                .zip(self.v.iter_mut())
                .zip(grads)
            {
                if !g.defined() {
                    continue;
                }
                let g = if self.weight_decay != 0.0 {
                    g + &*p * self.weight_decay
                } else {
                    g.shallow_clone()
                };
                let _ = m
                    .g_mul_scalar_(self.beta1)
                    .g_add_(&(&g * (1.0 - self.beta1)));
                let _ = v
                    .g_mul_scalar_(self.beta2)
                    .g_add_(&(&g * &g * (1.0 - self.beta2)));
                let denom = v.sqrt() / bc2.sqrt() + self.eps;
                let _ = p.g_sub_(&(&*m / denom * (self.lr / bc1)));
            }
        });
    }

    /// Updates taken so far.
    pub fn steps(&self) -> i64 {
        self.step
    }

    /// Moments and step count as named tensors for a checkpoint.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![("step".to_string(), Tensor::from_slice(&[self.step]))];
        for (i, n) in self.names.iter().enumerate() {
            out.push((format!("{n}.m"), self.m[i].shallow_clone()));
            out.push((format!("{n}.v"), self.v[i].shallow_clone()));
        }
        out
    }

    /// Restores the state written by [`Adam::state`]; names must match exactly.
    pub fn load_state(&mut self, tensors: &[(String, Tensor)]) -> Result<(), String> {
        let find = |k: &str| tensors.iter().find(|(n, _)| n == k).map(|(_, t)| t);
        let step = find("step").ok_or("missing `step`")?;
        self.step = step.int64_value(&[0]);
        tch::no_grad(|| {
            for (i, n) in self.names.iter().enumerate() {
                for (suffix, dst) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
                    let key = format!("{n}.{suffix}");
                    let src = find(&key).ok_or_else(|| format!("missing `{key}`"))?;
                    if src.size() != dst.size() {
                        return Err(format!(
                            "`{key}`: expected shape {:?}, got {:?}",
                            dst.size(),
                            src.size()
                        ));
                    }
                    dst.copy_(src);
                }
            }
            Ok(())
        })
    }
}

/// Rescales `grads` in place so their global L2 norm is at most `max_norm`; returns the norm
/// before clipping as a 0-d tensor (no host sync, so it is cheap on a GPU).
pub fn clip_grad_norm(grads: &mut [Tensor], max_norm: f64) -> Tensor {
    tch::no_grad(|| {
        let norms: Vec<Tensor> = grads
            .iter()
            .filter(|g| g.defined())
            .map(|g| g.norm())
            .collect();
        if norms.is_empty() {
            return Tensor::zeros([], (Kind::Float, tch::Device::Cpu));
        }
        let total = Tensor::stack(&norms, 0).norm();
        let coef = (max_norm / (&total + 1e-6)).clamp_max(1.0);
        for g in grads.iter_mut().filter(|g| g.defined()) {
            let _ = g.g_mul_(&coef);
        }
        total
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{nn, Device};

    #[test]
    fn adam_matches_the_closed_form_first_step() {
        // First Adam step moves every coordinate by lr * sign(g) (bias-corrected m/sqrt(v) = g/|g|).
        let vs = VarStore::new(Device::Cpu);
        let w = vs.root().var("w", &[3], nn::Init::Const(1.0));
        let mut opt = Adam::new(&vs, 0.1, 0.0);
        let loss = (&w * Tensor::from_slice(&[1.0f32, -2.0, 3.0])).sum(Kind::Float);
        let grads = opt.grads(&loss);
        opt.step(&grads);
        let got: Vec<f32> = Vec::try_from(w.detach()).unwrap();
        for (g, want) in got.iter().zip([0.9f32, 1.1, 0.9]) {
            assert!((g - want).abs() < 1e-5, "{got:?}");
        }
    }

    #[test]
    fn clip_grad_norm_caps_the_global_norm() {
        let vs = VarStore::new(Device::Cpu);
        let w = vs.root().var("w", &[2], nn::Init::Const(0.0));
        let opt = Adam::new(&vs, 0.1, 0.0);
        let mut grads = opt.grads(&(&w * Tensor::from_slice(&[3.0f32, 4.0])).sum(Kind::Float));
        let before = f64::try_from(clip_grad_norm(&mut grads, 1.0)).unwrap();
        assert!((before - 5.0).abs() < 1e-5);
        let after = f64::try_from(grads[0].norm()).unwrap();
        assert!((after - 1.0).abs() < 1e-4, "{after}");
    }
}
