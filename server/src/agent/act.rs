//! Acting: prior only, prior + residual with one latent, best-of-N by the reduced Q, and
//! seeded deterministic evaluation (ALGORITHM.md, "Acting").

use super::dice::{self, HeadReduction};
use super::noise;
use super::{repeat_rows, to_tensor, to_vec, Agent};
use crate::error::{DiceError, Result};
use serde::{Deserialize, Serialize};
use tch::Tensor;

/// How a chunk is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActMode {
    /// `pi_pre(s, z)` with one latent: the pretrained policy alone.
    PriorOnly,
    /// `pi_pre(s, z) + r(s, z)` with one latent.
    Residual,
    /// `K` latents, execute the candidate with the highest reduced Q.
    BestOfN,
}

/// Base chunks computed by the client (external prior), with the latents that made them.
pub struct ExternalProposals<'a> {
    /// Latents `[S * K * C]`.
    pub z: &'a [f32],
    /// Raw (unnormalised) base chunks `[S * K * C]`.
    pub base: &'a [f32],
}

/// One acting call on `S` states.
pub struct ActRequest<'a> {
    /// Raw observations `[S * obs_dim]`.
    pub obs: &'a [f32],
    /// Selection mode.
    pub mode: ActMode,
    /// Candidates per state for best-of-N (`None`: the config's `act.k`).
    pub k: Option<usize>,
    /// Seed: when set the result is a pure function of (weights, obs, seed).
    pub seed: Option<u64>,
    /// Also return every candidate and per-head Q.
    pub return_candidates: bool,
    /// Client-supplied proposals (required when the prior is external).
    pub external: Option<ExternalProposals<'a>>,
}

/// The chosen chunks and their scores.
#[derive(Debug, Clone, PartialEq)]
pub struct ActOutput {
    /// States `S`.
    pub states: usize,
    /// Candidates per state `K`.
    pub k: usize,
    /// Raw chunks to execute `[S * h * A]`.
    pub chunks: Vec<f32>,
    /// Reduced Q of each chosen chunk `[S]`.
    pub q: Vec<f32>,
    /// Index of the chosen candidate per state `[S]`.
    pub chosen: Vec<i64>,
    /// Every candidate, raw `[S * K * h * A]` (when asked).
    pub candidates: Option<Vec<f32>>,
    /// Per-head Q of every candidate `[E * S * K]` (when asked).
    pub q_heads: Option<Vec<f32>>,
    /// The policy version that produced this.
    pub policy_version: u64,
}

impl Agent {
    /// Chooses one chunk per state.
    pub fn act(&mut self, req: &ActRequest<'_>) -> Result<ActOutput> {
        let (o, c) = (self.cfg.task.obs_dim, self.cfg.chunk_dim());
        if req.obs.is_empty() || !req.obs.len().is_multiple_of(o) {
            return Err(DiceError::invalid(
                "obs",
                format!("a non-empty multiple of obs_dim = {o} values"),
                req.obs.len(),
            ));
        }
        let s = req.obs.len() / o;
        let k = match req.mode {
            ActMode::PriorOnly | ActMode::Residual => 1,
            ActMode::BestOfN => req.k.unwrap_or(self.cfg.act.k),
        };
        if k == 0 || k > self.cfg.act.max_k {
            return Err(DiceError::invalid(
                "k",
                format!("1..={}", self.cfg.act.max_k),
                k,
            ));
        }
        let n = s * k * c;
        let mut obs = req.obs.to_vec();
        self.norm.obs.normalize(&mut obs);
        let obs = to_tensor(&obs, o, self.device);
        let (z, a_pre) = match &req.external {
            Some(ext) => {
                if ext.z.len() != n || ext.base.len() != n {
                    return Err(DiceError::invalid(
                        "base_chunks/noise",
                        format!("{n} values each (S={s} x K={k} x {c})"),
                        format!("{} and {}", ext.base.len(), ext.z.len()),
                    ));
                }
                let mut base = ext.base.to_vec();
                self.norm.act.normalize(&mut base);
                (
                    to_tensor(ext.z, c, self.device),
                    Some(to_tensor(&base, c, self.device)),
                )
            }
            None => {
                let z = match req.seed {
                    Some(seed) => noise::gaussian_seeded(seed, n),
                    None => noise::gaussian(&mut self.rng, n),
                };
                (
                    z.view([(s * k) as i64, c as i64]).to_device(self.device),
                    None,
                )
            }
        };
        let (chunk, q, idx, cands, q_heads) =
            tch::no_grad(|| self.select(&obs, &z, a_pre, req.mode, k as i64))?;
        let mut chunks = to_vec(&chunk)?;
        self.norm.act.denormalize(&mut chunks);
        let (candidates, q_heads) = if req.return_candidates {
            let mut cv = to_vec(&cands)?;
            self.norm.act.denormalize(&mut cv);
            (Some(cv), Some(to_vec(&q_heads)?))
        } else {
            (None, None)
        };
        Ok(ActOutput {
            states: s,
            k,
            chunks,
            q: to_vec(&q)?,
            chosen: Vec::try_from(idx.to_device(tch::Device::Cpu))?,
            candidates,
            q_heads,
            policy_version: self.counters.policy_version,
        })
    }

    /// Candidates and selection on normalised tensors: `obs` `[S, o]`, `z` `[S*K, C]`.
    /// Returns (chosen `[S, C]`, reduced Q `[S]`, index `[S]`, candidates `[S, K, C]`,
    /// per-head Q `[E, S, K]`).
    fn select(
        &self,
        obs: &Tensor,
        z: &Tensor,
        a_pre: Option<Tensor>,
        mode: ActMode,
        k: i64,
    ) -> Result<(Tensor, Tensor, Tensor, Tensor, Tensor)> {
        let s = obs.size()[0];
        let c = self.cfg.chunk_dim() as i64;
        let s_rep = repeat_rows(obs, k);
        let a_pre = match a_pre {
            Some(a) => a,
            None => self.nets.prior.sample(&s_rep, z)?,
        };
        let cand = match mode {
            ActMode::PriorOnly => a_pre,
            ActMode::Residual | ActMode::BestOfN => {
                dice::residual_action(&a_pre, &self.nets.residual(&s_rep, z, &a_pre))
            }
        };
        let q_heads = self.nets.q(&s_rep, &cand).view([-1, s, k]);
        let red = HeadReduction::new(
            self.cfg.learner.reduction,
            (0, 1.min(self.nets.heads() - 1)),
        );
        let q = red.reduce(&q_heads);
        let idx = dice::best_of_n(&q);
        let cand = cand.view([s, k, c]);
        let chosen = cand
            .gather(1, &idx.view([s, 1, 1]).expand([s, 1, c], false), false)
            .squeeze_dim(1);
        let q_chosen = q.gather(1, &idx.view([s, 1]), false).squeeze_dim(1);
        Ok((chosen, q_chosen, idx, cand, q_heads))
    }

    /// The acting mode for online rollouts: one latent during the warm-up, then best-of-N.
    pub fn rollout_mode(&self) -> ActMode {
        if self.counters.env_steps < self.cfg.act.warmup_env_steps {
            ActMode::Residual
        } else {
            ActMode::BestOfN
        }
    }
}
