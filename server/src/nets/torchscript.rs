//! A prior network trained elsewhere and loaded from TorchScript (`prior.net =
//! "torchscript"`): the same integrators (Euler for flow, DDIM for diffusion) drive it.
//!
//! The module's `forward(t, obs, x)` takes `t` `[N]` in [0, 1] (flow time; for diffusion the
//! DDPM timestep divided by `prior.diffusion_train_steps`), the normalised observations
//! `obs` `[N, obs_dim]` and the normalised noisy chunk `x` `[N, h*A]` (steps major, action
//! coordinates minor), all float32, and returns the velocity (flow) or the noise estimate
//! (diffusion), `[N, h*A]` float32.

use super::ChunkNet;
use crate::error::{DiceError, Result};
use std::path::Path;
use std::sync::{Arc, Mutex};
use tch::{CModule, Device, Kind, Tensor};

/// Where a failed call leaves its message for the prior to return as an error
/// ([`ChunkNet::forward`] itself cannot fail).
pub type ErrorCell = Arc<Mutex<Option<String>>>;

/// A frozen TorchScript network.
pub struct TorchScriptNet {
    module: CModule,
    chunk: i64,
    error: ErrorCell,
}

impl std::fmt::Debug for TorchScriptNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TorchScriptNet")
            .field("chunk", &self.chunk)
            .finish()
    }
}

impl TorchScriptNet {
    /// Loads `path` on `device` in eval mode and checks its signature on a probe batch of
    /// 3 rows: `chunk` (h*A) and `obs` widths, an output of shape `[3, chunk]`.
    pub fn load(
        path: &Path,
        device: Device,
        chunk: usize,
        obs: usize,
        error: ErrorCell,
    ) -> Result<Self> {
        let bad = |reason: String| DiceError::invalid("prior.torchscript", reason, path.display());
        if !path.is_file() {
            return Err(bad("an existing TorchScript file".into()));
        }
        let mut module = CModule::load_on_device(path, device).map_err(|e| {
            bad(format!(
                "a TorchScript module torch.jit.load can read ({e})"
            ))
        })?;
        module
            .f_set_eval()
            .map_err(|e| bad(format!("a module that can switch to eval mode ({e})")))?;
        let net = Self {
            module,
            chunk: chunk as i64,
            error,
        };
        let opts = (Kind::Float, device);
        let probe = tch::no_grad(|| {
            net.call(
                &Tensor::full([3], 0.5, opts),
                &Tensor::zeros([3, obs as i64], opts),
                &Tensor::zeros([3, chunk as i64], opts),
            )
        })
        .map_err(|e| {
            bad(format!(
                "forward(t [N], obs [N, {obs}], x [N, {chunk}]) -> [N, {chunk}] ({e})"
            ))
        })?;
        if probe.size() != [3, chunk as i64] {
            return Err(bad(format!(
                "forward(t [N], obs [N, {obs}], x [N, {chunk}]) -> [N, {chunk}] (the probe \
                 with N = 3 returned {:?})",
                probe.size()
            )));
        }
        Ok(net)
    }

    fn call(&self, t: &Tensor, obs: &Tensor, x: &Tensor) -> std::result::Result<Tensor, String> {
        let out = self
            .module
            .forward_ts(&[t, obs, x])
            .map_err(|e| e.to_string())?;
        if out.size() != x.size() {
            return Err(format!(
                "returned shape {:?} for a chunk of shape {:?}",
                out.size(),
                x.size()
            ));
        }
        Ok(out.to_kind(Kind::Float))
    }
}

impl ChunkNet for TorchScriptNet {
    fn condition(&self, obs: &Tensor) -> Tensor {
        obs.to_kind(Kind::Float)
    }

    fn forward(&self, x: &Tensor, cond: &Tensor, t: &Tensor) -> Tensor {
        let n = x.size()[0];
        let t = t.to_kind(Kind::Float).expand([n], false).contiguous();
        let x = x.to_kind(Kind::Float);
        self.call(&t, cond, &x).unwrap_or_else(|e| {
            let mut cell = self.error.lock().unwrap_or_else(|p| p.into_inner());
            cell.get_or_insert(e);
            x.zeros_like()
        })
    }
}
