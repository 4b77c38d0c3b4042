//! Diffusion prior: DDPM training (predict the noise) with the squared-cosine schedule of
//! Diffusion Policy, deterministic DDIM sampling with eta = 0.

use super::Prior;
use crate::config::PriorKind;
use crate::error::Result;
use crate::nets::ChunkNet;
use crate::noise;
use rand::rngs::StdRng;
use tch::{Kind, Tensor};

/// DDPM-trained, DDIM-sampled prior.
pub struct DiffusionPrior {
    net: Box<dyn ChunkNet>,
    /// `alpha_bar[t]` for t in 0..T.
    alpha_bar: Vec<f64>,
    sample_steps: usize,
    tile: i64,
}

/// Squared-cosine `alpha_bar` (Nichol & Dhariwal 2021), betas capped at 0.999.
pub fn cosine_alpha_bar(train_steps: usize) -> Vec<f64> {
    let f = |t: f64| {
        ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
            .cos()
            .powi(2)
    };
    let mut ab = Vec::with_capacity(train_steps);
    let mut prod = 1.0;
    for i in 0..train_steps {
        let (t0, t1) = (
            i as f64 / train_steps as f64,
            (i + 1) as f64 / train_steps as f64,
        );
        let beta = (1.0 - f(t1) / f(t0)).min(0.999);
        prod *= 1.0 - beta;
        ab.push(prod);
    }
    ab
}

impl DiffusionPrior {
    /// Wraps a noise-prediction network; `train_steps` DDPM steps, `sample_steps` DDIM steps.
    pub fn new(net: Box<dyn ChunkNet>, train_steps: usize, sample_steps: usize, tile: i64) -> Self {
        Self {
            net,
            alpha_bar: cosine_alpha_bar(train_steps),
            sample_steps: sample_steps.min(train_steps),
            tile,
        }
    }

    /// Deterministic DDIM (eta = 0) from `z` down to t = 0.
    fn denoise(&self, obs: &Tensor, z: &Tensor) -> Tensor {
        let cond = self.net.condition(obs);
        let t_max = self.train_steps();
        // Evenly spaced DDIM timesteps, descending: (S-1)*T/S, ..., 0.
        let taus: Vec<usize> = (0..self.sample_steps)
            .rev()
            .map(|i| i * t_max / self.sample_steps)
            .collect();
        let mut x = z.shallow_clone();
        for (j, &tau) in taus.iter().enumerate() {
            let ab = self.alpha_bar[tau];
            let ab_prev = taus.get(j + 1).map_or(1.0, |&p| self.alpha_bar[p]);
            let t = Tensor::full([1], tau as f64 / t_max as f64, (Kind::Float, z.device()));
            let eps = self.net.forward(&x, &cond, &t);
            // Diffusion Policy clips the predicted clean sample to the data range.
            let x0 = ((&x - &eps * (1.0 - ab).sqrt()) / ab.sqrt()).clamp(-1.0, 1.0);
            x = x0 * ab_prev.sqrt() + eps * (1.0 - ab_prev).sqrt();
        }
        x
    }

    fn train_steps(&self) -> usize {
        self.alpha_bar.len()
    }
}

impl Prior for DiffusionPrior {
    fn kind(&self) -> PriorKind {
        PriorKind::Diffusion
    }

    fn sample(&self, obs: &Tensor, z: &Tensor) -> Result<Tensor> {
        Ok(tch::no_grad(|| {
            super::in_tiles(obs, z, self.tile, |o, z| self.denoise(o, z))
        }))
    }

    fn bc_loss(&self, obs: &Tensor, chunk: &Tensor, rng: &mut StdRng) -> Result<Tensor> {
        let n = chunk.size()[0];
        let dev = chunk.device();
        let idx = noise::indices(rng, n as usize, self.train_steps() as i64).to_device(dev);
        let ab = Tensor::from_slice(&self.alpha_bar)
            .to_kind(Kind::Float)
            .to_device(dev)
            .index_select(0, &idx)
            .unsqueeze(-1);
        let eps = noise::gaussian_shaped(rng, &chunk.size(), dev);
        let x_t = ab.sqrt() * chunk + (-&ab + 1.0).sqrt() * &eps;
        let t = idx.to_kind(Kind::Float) / self.train_steps() as f64;
        let pred = self
            .net
            .forward_train(&x_t, &self.net.condition(obs), &t, rng);
        Ok((pred - eps).square().mean(Kind::Float))
    }
}
