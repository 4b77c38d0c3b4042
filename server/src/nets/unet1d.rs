//! A 1D U-Net over the chunk axis with FiLM conditioning `h * (1 + scale) + shift` from
//! `[time embedding, condition]` (docs/ALGORITHM.md, "Objects"; Diffusion Policy's
//! ConditionalUnet1D, one residual block per level).

use super::{sinusoidal_embedding, ChunkNet};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

const GROUPS: i64 = 8;

/// Conv -> GroupNorm -> GELU -> FiLM -> Conv -> GroupNorm -> GELU, plus a 1x1 skip.
#[derive(Debug)]
struct ResBlock {
    conv1: nn::Conv1D,
    gn1: nn::GroupNorm,
    film: nn::Linear,
    conv2: nn::Conv1D,
    gn2: nn::GroupNorm,
    skip: Option<nn::Conv1D>,
    channels: i64,
}

impl ResBlock {
    fn new(p: &nn::Path, cin: i64, cout: i64, film_dim: i64) -> Self {
        let k3 = nn::ConvConfig {
            padding: 1,
            ..Default::default()
        };
        Self {
            conv1: nn::conv1d(p / "conv1", cin, cout, 3, k3),
            gn1: nn::group_norm(p / "gn1", GROUPS, cout, Default::default()),
            film: nn::linear(p / "film", film_dim, 2 * cout, Default::default()),
            conv2: nn::conv1d(p / "conv2", cout, cout, 3, k3),
            gn2: nn::group_norm(p / "gn2", GROUPS, cout, Default::default()),
            skip: (cin != cout).then(|| nn::conv1d(p / "skip", cin, cout, 1, Default::default())),
            channels: cout,
        }
    }

    /// `x` `[N, C_in, L]`, `film` `[N, F]` -> `[N, C_out, L]`.
    fn forward(&self, x: &Tensor, film: &Tensor) -> Tensor {
        let h = x.apply(&self.conv1).apply(&self.gn1).gelu("none");
        let ss = film.apply(&self.film).unsqueeze(-1);
        let (scale, shift) = (
            ss.narrow(1, 0, self.channels),
            ss.narrow(1, self.channels, self.channels),
        );
        let h = &h * (scale + 1.0) + shift;
        let h = h.apply(&self.conv2).apply(&self.gn2).gelu("none");
        let res = match &self.skip {
            Some(s) => x.apply(s),
            None => x.shallow_clone(),
        };
        h + res
    }
}

/// U-Net over the `h` axis of a chunk, channels = action dimensions.
#[derive(Debug)]
pub struct Unet1d {
    horizon: i64,
    act_dim: i64,
    time_dim: usize,
    time_mlp: nn::Linear,
    down: Vec<(ResBlock, Option<nn::Conv1D>)>,
    mid: ResBlock,
    up: Vec<(ResBlock, Option<nn::ConvTranspose1D>)>,
    out: nn::Conv1D,
}

impl Unet1d {
    /// Builds the U-Net for chunks of `horizon x act_dim` conditioned on `obs_dim` features.
    /// `horizon` must be divisible by `2^(mults.len() - 1)` (checked by `Config::validate`).
    pub fn new(
        p: &nn::Path,
        horizon: usize,
        act_dim: usize,
        obs_dim: usize,
        base: usize,
        mults: &[usize],
        time_dim: usize,
    ) -> Self {
        let film = (time_dim + obs_dim) as i64;
        let chans: Vec<i64> = mults.iter().map(|m| (m * base) as i64).collect();
        let last = chans.len() - 1;
        let down_cfg = nn::ConvConfig {
            stride: 2,
            padding: 1,
            ..Default::default()
        };
        let up_cfg = nn::ConvTransposeConfig {
            stride: 2,
            padding: 1,
            ..Default::default()
        };
        let mut cin = act_dim as i64;
        let mut down = Vec::new();
        for (i, &c) in chans.iter().enumerate() {
            let block = ResBlock::new(&(p / format!("down{i}")), cin, c, film);
            let ds =
                (i < last).then(|| nn::conv1d(p / format!("downsample{i}"), c, c, 3, down_cfg));
            down.push((block, ds));
            cin = c;
        }
        let mid = ResBlock::new(&(p / "mid"), cin, cin, film);
        let mut up = Vec::new();
        for i in (0..chans.len()).rev() {
            let block = ResBlock::new(&(p / format!("up{i}")), cin + chans[i], chans[i], film);
            let us = (i > 0).then(|| {
                nn::conv_transpose1d(p / format!("upsample{i}"), chans[i], chans[i], 4, up_cfg)
            });
            up.push((block, us));
            cin = chans[i];
        }
        let zero = nn::ConvConfig {
            ws_init: nn::Init::Const(0.0),
            bs_init: nn::Init::Const(0.0),
            ..Default::default()
        };
        Self {
            horizon: horizon as i64,
            act_dim: act_dim as i64,
            time_dim,
            time_mlp: nn::linear(
                p / "time_mlp",
                time_dim as i64,
                time_dim as i64,
                Default::default(),
            ),
            down,
            mid,
            up,
            out: nn::conv1d(p / "out", cin, act_dim as i64, 1, zero),
        }
    }
}

impl ChunkNet for Unet1d {
    fn condition(&self, obs: &Tensor) -> Tensor {
        obs.to_kind(self.time_mlp.ws.kind())
    }

    fn forward(&self, x: &Tensor, cond: &Tensor, t: &Tensor) -> Tensor {
        let n = x.size()[0];
        let kind = self.time_mlp.ws.kind();
        let temb = sinusoidal_embedding(t, self.time_dim)
            .to_kind(kind)
            .apply(&self.time_mlp)
            .gelu("none");
        let temb = temb.expand([n, self.time_dim as i64], false);
        let film = Tensor::cat(&[temb, cond.shallow_clone()], -1);
        let mut h = x
            .to_kind(kind)
            .view([n, self.horizon, self.act_dim])
            .permute([0, 2, 1]);
        let mut skips = Vec::with_capacity(self.down.len());
        for (block, ds) in &self.down {
            h = block.forward(&h, &film);
            skips.push(h.shallow_clone());
            if let Some(ds) = ds {
                h = h.apply(ds);
            }
        }
        h = self.mid.forward(&h, &film);
        for ((block, us), skip) in self.up.iter().zip(skips.iter().rev()) {
            h = block.forward(&Tensor::cat(&[&h, skip], 1), &film);
            if let Some(us) = us {
                h = h.apply(us);
            }
        }
        self.out
            .forward(&h)
            .permute([0, 2, 1])
            .reshape([n, self.horizon * self.act_dim])
            .to_kind(Kind::Float)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn unet_maps_chunks_to_chunks_and_sees_the_condition() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = Unet1d::new(&vs.root(), 8, 3, 5, 16, &[1, 2, 2], 32);
        // Make the zero-initialised output layer non-zero so the output depends on inputs.
        tch::no_grad(|| {
            for (name, mut t) in vs.variables() {
                if name.starts_with("out") {
                    let _ = t.normal_(0.0, 0.1);
                }
            }
        });
        let x = Tensor::randn([4, 24], (Kind::Float, Device::Cpu));
        let t = Tensor::full([4], 0.3, (Kind::Float, Device::Cpu));
        let c1 = Tensor::randn([4, 5], (Kind::Float, Device::Cpu));
        let c2 = Tensor::randn([4, 5], (Kind::Float, Device::Cpu));
        let y1 = net.forward(&x, &net.condition(&c1), &t);
        assert_eq!(y1.size(), vec![4, 24]);
        let y2 = net.forward(&x, &net.condition(&c2), &t);
        assert!(f64::try_from((y1 - y2).abs().max()).unwrap() > 1e-6);
    }
}
