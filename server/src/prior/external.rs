//! External prior (VLA mode): the client computes base chunks itself (e.g. pi0 on LIBERO)
//! and sends them with the latent `z` that made them; the server never samples.

use super::Prior;
use crate::config::PriorKind;
use crate::error::{DiceError, Result};
use rand::rngs::StdRng;
use tch::Tensor;

/// A prior whose proposals always come from the caller.
pub struct ExternalPrior;

impl Prior for ExternalPrior {
    fn kind(&self) -> PriorKind {
        PriorKind::External
    }

    fn sample(&self, _obs: &Tensor, _z: &Tensor) -> Result<Tensor> {
        Err(DiceError::FailedPrecondition(
            "the prior is external: requests must carry base chunks and their latents".into(),
        ))
    }

    fn bc_loss(&self, _obs: &Tensor, _chunk: &Tensor, _rng: &mut StdRng) -> Result<Tensor> {
        Err(DiceError::FailedPrecondition(
            "an external prior is pretrained by its owner, not here".into(),
        ))
    }
}
