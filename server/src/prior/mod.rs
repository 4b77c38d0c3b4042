//! Frozen generative priors behind one trait: flow matching, diffusion (DDPM/DDIM) and
//! external (client-supplied proposals, the VLA mode).
//!
//! Every prior works in normalised action space ([-1, 1]) and is deterministic given its
//! latent `z` `[N, h*A]`.

mod diffusion;
mod external;
mod flow;
pub mod pretrain;

pub use diffusion::DiffusionPrior;
pub use external::ExternalPrior;
pub use flow::FlowPrior;

use crate::config::{Config, PriorKind, PriorNet};
use crate::error::{DiceError, Result};
use crate::nets::vision::ImageEncoder;
use crate::nets::{ChunkNet, ErrorCell, ResMlpNet, TorchScriptNet, Unet1d};
use rand::rngs::StdRng;
use std::path::Path;
use tch::{nn, Tensor};

/// A generative policy over action chunks.
pub trait Prior: Send {
    /// Which family this is.
    fn kind(&self) -> PriorKind;
    /// Deterministic chunks from latents: `obs` `[N, obs_dim]`, `z` `[N, h*A]` -> `[N, h*A]`.
    /// Runs without building a graph.
    fn sample(&self, obs: &Tensor, z: &Tensor) -> Result<Tensor>;
    /// The behaviour-cloning loss on normalised `(obs, chunk)` pairs, with fresh noise.
    /// All noise comes from `rng`, so training is reproducible whatever other threads do.
    fn bc_loss(&self, obs: &Tensor, chunk: &Tensor, rng: &mut StdRng) -> Result<Tensor>;
}

/// The image encoder of a `vision.cameras` config under `p` (None without cameras): it
/// is trained with the prior's network and frozen with it.
pub fn build_encoder(p: &nn::Path, cfg: &Config) -> Option<ImageEncoder> {
    let v = &cfg.vision;
    v.enabled().then(|| {
        ImageEncoder::new(
            p,
            v.cameras.len(),
            v.channels as i64,
            v.width as i64,
            v.keypoints as i64,
            v.crop as i64,
        )
    })
}

/// Builds the chunk network the config names under `p`, with training-time `dropout`
/// (the `res_mlp` network's feed-forward activations; the U-Net has none). A TorchScript
/// network reports failed calls into `error`.
pub fn build_net(
    p: &nn::Path,
    cfg: &Config,
    dropout: f64,
    error: &ErrorCell,
) -> Result<Box<dyn ChunkNet>> {
    let (pc, t) = (&cfg.prior, &cfg.task);
    Ok(match pc.net {
        PriorNet::ResMlp => Box::new(
            ResMlpNet::new(
                p,
                cfg.chunk_dim(),
                cfg.state_dim(),
                pc.width,
                pc.blocks,
                pc.ffn_mult,
                pc.time_embed_dim,
            )
            .with_dropout(dropout),
        ),
        PriorNet::Unet1d => Box::new(Unet1d::new(
            p,
            t.horizon,
            t.act_dim,
            cfg.state_dim(),
            pc.unet_base,
            &pc.unet_mults,
            pc.time_embed_dim,
        )),
        PriorNet::Torchscript => Box::new(TorchScriptNet::load(
            Path::new(&pc.torchscript),
            p.device(),
            cfg.chunk_dim(),
            t.obs_dim,
            error.clone(),
        )?),
    })
}

/// Rows sampled together: the whole ODE runs tile by tile so a tile's widest activation
/// (`[rows, ffn_mult * width]`) stays in cache (1.2x on the Can prior, measured).
fn sample_tile_rows(cfg: &Config) -> i64 {
    crate::nets::tile_rows(
        (cfg.prior.ffn_mult * cfg.prior.width).max(cfg.prior.unet_base * 4) as i64,
    )
}

/// Runs `f` on row tiles of `(obs, z)` of at most `tile` rows and concatenates the results.
pub fn in_tiles(
    obs: &Tensor,
    z: &Tensor,
    tile: i64,
    f: impl Fn(&Tensor, &Tensor) -> Tensor,
) -> Tensor {
    let n = z.size()[0];
    if n <= tile {
        return f(obs, z);
    }
    let parts: Vec<Tensor> = (0..n)
        .step_by(tile as usize)
        .map(|s| {
            let len = tile.min(n - s);
            f(&obs.narrow(0, s, len), &z.narrow(0, s, len))
        })
        .collect();
    Tensor::cat(&parts, 0)
}

/// Builds the prior the config names, with its variables under `p`; `dropout` applies
/// while it trains (pass 0 for the frozen sampling copy). Fails only for a TorchScript
/// network that does not load or does not have the documented signature.
pub fn build_prior(p: &nn::Path, cfg: &Config, dropout: f64) -> Result<Box<dyn Prior>> {
    let tile = sample_tile_rows(cfg);
    let error = ErrorCell::default();
    let prior: Box<dyn Prior> = match cfg.prior.kind {
        PriorKind::Flow => Box::new(FlowPrior::new(
            build_net(p, cfg, dropout, &error)?,
            cfg.prior.sample_steps,
            tile,
        )),
        PriorKind::Diffusion => Box::new(DiffusionPrior::new(
            build_net(p, cfg, dropout, &error)?,
            cfg.prior.diffusion_train_steps,
            cfg.prior.sample_steps,
            tile,
        )),
        PriorKind::External => Box::new(ExternalPrior),
    };
    Ok(if cfg.prior.net == PriorNet::Torchscript {
        Box::new(Checked {
            inner: prior,
            error,
        })
    } else {
        prior
    })
}

/// A prior over a TorchScript network: a call the module failed surfaces as an error of
/// the sampling call instead of a chunk of zeros.
struct Checked {
    inner: Box<dyn Prior>,
    error: ErrorCell,
}

impl Checked {
    fn check(&self) -> Result<()> {
        let failed = self.error.lock().unwrap_or_else(|p| p.into_inner()).take();
        match failed {
            Some(reason) => Err(DiceError::FailedPrecondition(format!(
                "the TorchScript prior failed: {reason}"
            ))),
            None => Ok(()),
        }
    }
}

impl Prior for Checked {
    fn kind(&self) -> PriorKind {
        self.inner.kind()
    }

    fn sample(&self, obs: &Tensor, z: &Tensor) -> Result<Tensor> {
        let out = self.inner.sample(obs, z);
        self.check()?;
        out
    }

    fn bc_loss(&self, _obs: &Tensor, _chunk: &Tensor, _rng: &mut StdRng) -> Result<Tensor> {
        Err(DiceError::FailedPrecondition(
            "a TorchScript prior is frozen: it was trained elsewhere and is not pretrained here"
                .into(),
        ))
    }
}
