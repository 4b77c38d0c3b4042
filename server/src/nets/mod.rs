//! Networks: the MLP of the actor, the critic ensemble, the two prior networks and the
//! image encoder of a pixel prior.
//!
//! Layer paths (`vs / "l0"`) are checkpoint keys: renaming one breaks old checkpoints.

mod ensemble;
mod flow_net;
mod mlp;
pub mod store;
mod torchscript;
mod unet1d;
pub mod vision;

pub use ensemble::{tile_rows, EnsembleMlp};
pub use flow_net::{sinusoidal_embedding, ResMlpNet};
pub use mlp::Mlp;
pub use torchscript::{ErrorCell, TorchScriptNet};
pub use unet1d::Unet1d;

use rand::rngs::StdRng;
use tch::Tensor;

/// A network that maps a noisy chunk, its conditioning and a time in [0, 1] to a chunk-shaped
/// output (a velocity for flow matching, a noise estimate for diffusion).
pub trait ChunkNet: Send {
    /// Precomputes the time-independent part of the conditioning for `obs` `[N, obs_dim]`
    /// (reused across all integration steps of one sampling call).
    fn condition(&self, obs: &Tensor) -> Tensor;
    /// `x` `[N, h*A]`, `cond` from [`ChunkNet::condition`], `t` `[N]` or `[1]` -> `[N, h*A]`.
    fn forward(&self, x: &Tensor, cond: &Tensor, t: &Tensor) -> Tensor;
    /// [`ChunkNet::forward`] while training: the network's dropout (if any) applies, with
    /// masks drawn from `rng` so pretraining stays reproducible.
    fn forward_train(&self, x: &Tensor, cond: &Tensor, t: &Tensor, rng: &mut StdRng) -> Tensor {
        let _ = rng;
        self.forward(x, cond, t)
    }
}

/// Counts the scalar parameters of a var store.
pub fn num_params(vs: &tch::nn::VarStore) -> i64 {
    vs.variables().values().map(|t| t.numel() as i64).sum()
}
