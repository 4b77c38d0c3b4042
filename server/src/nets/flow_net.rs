//! The state prior's network: a residual MLP with time-modulated blocks
//! (docs/ALGORITHM.md, "Objects"; the authors' Can config is about 8.6M parameters).

use super::ChunkNet;
use crate::noise;
use rand::rngs::StdRng;
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// Sinusoidal embedding of `t` in [0, 1]: `[sin(1000 t f_i), cos(1000 t f_i)]`,
/// `f_i = 10000^(-i / (dim/2))`. `t` `[N]` -> `[N, dim]`.
pub fn sinusoidal_embedding(t: &Tensor, dim: usize) -> Tensor {
    let half = (dim / 2) as i64;
    let i = Tensor::arange(half, (Kind::Float, t.device()));
    let freqs = (i * (-(10000f64.ln()) / half as f64)).exp() * 1000.0;
    let args = t.to_kind(Kind::Float).unsqueeze(-1) * freqs.unsqueeze(0);
    Tensor::cat(&[args.sin(), args.cos()], -1)
}

/// One block: `h + W_down GELU(W_up LN(h + W_t temb))`.
#[derive(Debug)]
struct Block {
    time: nn::Linear,
    ln: nn::LayerNorm,
    up: nn::Linear,
    down: nn::Linear,
}

/// Residual MLP over `[x_t, obs]` with a time bias in every block and a zero-initialised
/// output layer (so an untrained prior predicts zero velocity / noise).
#[derive(Debug)]
pub struct ResMlpNet {
    time_dim: usize,
    time_mlp: nn::Linear,
    in_x: nn::Linear,
    in_obs: nn::Linear,
    blocks: Vec<Block>,
    out_ln: nn::LayerNorm,
    out: nn::Linear,
    /// Dropout rate on each block's feed-forward activation while training.
    dropout: f64,
}

impl ResMlpNet {
    /// Builds the network: chunk width `chunk`, observation width `obs`, `blocks` blocks of
    /// `width -> ffn_mult*width -> width`, time embedding `time_dim`, no dropout.
    pub fn new(
        p: &nn::Path,
        chunk: usize,
        obs: usize,
        width: usize,
        blocks: usize,
        ffn_mult: usize,
        time_dim: usize,
    ) -> Self {
        let (c, o, w, t, f) = (
            chunk as i64,
            obs as i64,
            width as i64,
            time_dim as i64,
            (ffn_mult * width) as i64,
        );
        let no_bias = nn::LinearConfig {
            bias: false,
            ..Default::default()
        };
        let zero = nn::LinearConfig {
            ws_init: nn::Init::Const(0.0),
            bs_init: Some(nn::Init::Const(0.0)),
            bias: true,
        };
        let blocks = (0..blocks)
            .map(|i| {
                let b = p / format!("block{i}");
                Block {
                    time: nn::linear(&b / "time", t, w, Default::default()),
                    ln: nn::layer_norm(&b / "ln", vec![w], Default::default()),
                    up: nn::linear(&b / "up", w, f, Default::default()),
                    down: nn::linear(&b / "down", f, w, Default::default()),
                }
            })
            .collect();
        Self {
            time_dim,
            time_mlp: nn::linear(p / "time_mlp", t, t, Default::default()),
            in_x: nn::linear(p / "in_x", c, w, Default::default()),
            in_obs: nn::linear(p / "in_obs", o, w, no_bias),
            blocks,
            out_ln: nn::layer_norm(p / "out_ln", vec![w], Default::default()),
            out: nn::linear(p / "out", w, c, zero),
            dropout: 0.0,
        }
    }

    /// The same network with dropout `p` on each block's feed-forward activation in
    /// [`ChunkNet::forward_train`].
    pub fn with_dropout(mut self, p: f64) -> Self {
        self.dropout = p;
        self
    }

    /// The blocks and output head; `mask(u)` is applied to each feed-forward activation.
    fn run(
        &self,
        x: &Tensor,
        cond: &Tensor,
        t: &Tensor,
        mut mask: impl FnMut(Tensor) -> Tensor,
    ) -> Tensor {
        // Inputs are cast to the weights' dtype (a no-op in f32; bf16 for a bf16 prior) and
        // the output comes back in f32, so integrators always accumulate in f32.
        let kind = self.in_x.ws.kind();
        let temb = sinusoidal_embedding(t, self.time_dim)
            .to_kind(kind)
            .apply(&self.time_mlp)
            .gelu("none");
        let mut h = x.to_kind(kind).apply(&self.in_x) + cond;
        for b in &self.blocks {
            let u = (&h + temb.apply(&b.time)).apply(&b.ln);
            // Not `+=`: `h` is saved by autograd, an in-place add would corrupt the graph.
            h = &h + mask(u.apply(&b.up).gelu("none")).apply(&b.down);
        }
        self.out
            .forward(&h.apply(&self.out_ln))
            .to_kind(Kind::Float)
    }
}

impl ChunkNet for ResMlpNet {
    fn condition(&self, obs: &Tensor) -> Tensor {
        obs.to_kind(self.in_obs.ws.kind()).apply(&self.in_obs)
    }

    fn forward(&self, x: &Tensor, cond: &Tensor, t: &Tensor) -> Tensor {
        self.run(x, cond, t, |u| u)
    }

    fn forward_train(&self, x: &Tensor, cond: &Tensor, t: &Tensor, rng: &mut StdRng) -> Tensor {
        if self.dropout <= 0.0 {
            return self.forward(x, cond, t);
        }
        let keep = 1.0 - self.dropout;
        self.run(x, cond, t, |u| {
            let size = u.size();
            let n = size.iter().product::<i64>() as usize;
            // Inverted dropout: kept units scaled by 1 / keep, so sampling needs no rescale.
            let m = noise::uniform(rng, n)
                .to_device(u.device())
                .view(size.as_slice())
                .lt(keep)
                .to_kind(u.kind())
                / keep;
            u * m
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn can_sized_prior_has_about_8_6m_parameters() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let _net = ResMlpNet::new(&vs.root(), 28, 23, 512, 4, 4, 64);
        let n = crate::nets::num_params(&vs);
        assert!((8_400_000..8_800_000).contains(&n), "{n} parameters");
    }
}
