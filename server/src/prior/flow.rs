//! Rectified-flow prior: `x_t = t a + (1 - t) eps`, target velocity `a - eps`,
//! `t ~ U(0, 1)`, MSE; sampling by forward Euler on a uniform grid 0 -> 1 (the same
//! integrator in training-time sampling and inference, docs/ALGORITHM.md).

use super::Prior;
use crate::config::PriorKind;
use crate::error::Result;
use crate::nets::ChunkNet;
use crate::noise;
use rand::rngs::StdRng;
use tch::{Kind, Tensor};

/// Flow-matching prior integrated with `steps` Euler steps.
pub struct FlowPrior {
    net: Box<dyn ChunkNet>,
    steps: usize,
    tile: i64,
}

impl FlowPrior {
    /// Wraps a velocity network; sampling runs `tile` rows at a time.
    pub fn new(net: Box<dyn ChunkNet>, steps: usize, tile: i64) -> Self {
        Self { net, steps, tile }
    }

    /// Forward Euler from `z` at t = 0 to t = 1.
    fn integrate(&self, obs: &Tensor, z: &Tensor) -> Tensor {
        let cond = self.net.condition(obs);
        let dt = 1.0 / self.steps as f64;
        let mut x = z.shallow_clone();
        for i in 0..self.steps {
            let t = Tensor::full([1], i as f64 * dt, (Kind::Float, z.device()));
            x = &x + self.net.forward(&x, &cond, &t) * dt;
        }
        x
    }
}

impl Prior for FlowPrior {
    fn kind(&self) -> PriorKind {
        PriorKind::Flow
    }

    fn sample(&self, obs: &Tensor, z: &Tensor) -> Result<Tensor> {
        Ok(tch::no_grad(|| {
            super::in_tiles(obs, z, self.tile, |o, z| self.integrate(o, z))
        }))
    }

    fn bc_loss(&self, obs: &Tensor, chunk: &Tensor, rng: &mut StdRng) -> Result<Tensor> {
        let n = chunk.size()[0];
        let eps = noise::gaussian_shaped(rng, &chunk.size(), chunk.device());
        let t = noise::uniform(rng, n as usize).to_device(chunk.device());
        let tc = t.unsqueeze(-1);
        let x_t = &tc * chunk + (-&tc + 1.0) * &eps;
        let v = self
            .net
            .forward_train(&x_t, &self.net.condition(obs), &t, rng);
        Ok((v - (chunk - eps)).square().mean(Kind::Float))
    }
}
