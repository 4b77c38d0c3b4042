//! Acting: prior only, prior + residual with one latent, best-of-N by the reduced Q, and
//! seeded deterministic evaluation (docs/ALGORITHM.md, "Acting").

use super::dice::{self, HeadReduction};
use super::normalize::Normalizer;
use super::{repeat_rows, to_tensor, to_vec, warmed_up, Agent, Counters, Nets};
use crate::config::{Config, PriorKind};
use crate::error::{DiceError, Result};
use crate::noise;
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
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

/// Latents chosen by the caller instead of drawn from the seed, and, for an external
/// prior, the base chunks the client's prior made from them. Borrowed by in-process
/// callers, owned when the request waits in a batcher's queue.
#[derive(Debug, Clone)]
pub struct Latents<'a> {
    /// Latents `[S * K * C]`.
    pub z: Cow<'a, [f32]>,
    /// Raw (unnormalised) base chunks `[S * K * C]`: required exactly when the prior is
    /// external.
    pub base: Option<Cow<'a, [f32]>>,
}

/// One acting call on `S` states.
#[derive(Debug, Clone)]
pub struct ActRequest<'a> {
    /// Raw observations `[S * obs_dim]` (borrowed in process, owned in a batcher's queue).
    pub obs: Cow<'a, [f32]>,
    /// Selection mode.
    pub mode: ActMode,
    /// Candidates per state for best-of-N (`None`: the config's `act.k`).
    pub k: Option<usize>,
    /// Seed: when set the result is a pure function of (weights, obs, seed).
    pub seed: Option<u64>,
    /// Also return every candidate and per-head Q.
    pub return_candidates: bool,
    /// Caller-chosen latents (with base chunks: required when the prior is external).
    pub latents: Option<Latents<'a>>,
    /// With `vision.cameras`, one uint8 `[S * image bytes]` per camera, in that order;
    /// empty otherwise.
    pub images: Vec<Cow<'a, [u8]>>,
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

/// What acting needs, borrowed: an [`Agent`]'s own networks, or the service's snapshot of
/// published weights.
pub struct Policy<'a> {
    /// Resolved configuration.
    pub cfg: &'a Config,
    /// Observation/action normaliser.
    pub norm: &'a Normalizer,
    /// Networks.
    pub nets: &'a Nets,
    /// Version of these weights, echoed in every output.
    pub version: u64,
}

impl Agent {
    /// The acting view of this agent's current weights.
    pub fn policy(&self) -> Policy<'_> {
        Policy {
            cfg: &self.cfg,
            norm: &self.norm,
            nets: &self.nets,
            version: self.counters.policy_version,
        }
    }

    /// Chooses one chunk per state; unseeded requests draw their seed from the agent's
    /// stream.
    pub fn act(&mut self, req: &ActRequest<'_>) -> Result<ActOutput> {
        let seed = req.seed.unwrap_or_else(|| self.rng.random());
        let mut out = self.policy().act_batch(&[req], &[seed])?;
        Ok(out.pop().expect("one output per request. This is a bug."))
    }

    /// The acting mode for online rollouts: one latent during the warm-up, then best-of-N.
    pub fn rollout_mode(&self) -> ActMode {
        rollout_mode(&self.cfg, &self.counters)
    }
}

/// The acting mode for online rollouts after the steps counted in `c`: one latent during
/// the warm-up (`act.warmup_vector_steps` and `act.warmup_env_steps`), then best-of-N.
pub fn rollout_mode(cfg: &Config, c: &Counters) -> ActMode {
    if warmed_up(c, cfg.act.warmup_vector_steps, cfg.act.warmup_env_steps) {
        ActMode::BestOfN
    } else {
        ActMode::Residual
    }
}

/// Candidates per state for `mode`: `requested` (default `act.k`) for best-of-N, else 1;
/// checked against `act.max_k`. The one place K is resolved (the service uses it to read
/// the wire shapes, the engine to check in-process requests).
pub fn resolve_k(cfg: &Config, mode: ActMode, requested: Option<usize>) -> Result<usize> {
    let k = match mode {
        ActMode::PriorOnly | ActMode::Residual => 1,
        ActMode::BestOfN => requested.unwrap_or(cfg.act.k),
    };
    if k == 0 || k > cfg.act.max_k {
        return Err(DiceError::invalid(
            "k",
            format!("1..={} (act.max_k)", cfg.act.max_k),
            k,
        ));
    }
    Ok(k)
}

impl ActRequest<'_> {
    /// Whether the request carries an external prior's base chunks (requests batch only
    /// with requests alike in this).
    pub fn has_base_chunks(&self) -> bool {
        self.latents.as_ref().is_some_and(|l| l.base.is_some())
    }
}

/// Checks one request against the agent's config: returns `(states S, candidates K)`.
/// The one home of the request rules (obs rows, K, base chunks exactly with an external
/// prior, latent sizes): the service checks a request with it before queueing it, the
/// engine again for in-process callers.
pub fn check_request(cfg: &Config, req: &ActRequest<'_>) -> Result<(usize, usize)> {
    let (o, c) = (cfg.task.obs_dim, cfg.chunk_dim());
    if req.obs.is_empty() || !req.obs.len().is_multiple_of(o) {
        return Err(DiceError::invalid(
            "obs",
            format!("a non-empty multiple of obs_dim = {o} values"),
            req.obs.len(),
        ));
    }
    let s = req.obs.len() / o;
    super::check_views(&cfg.vision, "images", &req.images, s)?;
    let k = resolve_k(cfg, req.mode, req.k)?;
    let external = cfg.prior.kind == PriorKind::External;
    let base = req.latents.as_ref().and_then(|l| l.base.as_deref());
    if base.is_some() != external {
        return Err(DiceError::invalid(
            "base_chunks",
            if external {
                format!("S={s} x K={k} base chunks from the client (the prior is external)")
            } else {
                "none (this agent's prior is server-side: it makes the base chunks; `noise` \
                 alone chooses the latents)"
                    .into()
            },
            if base.is_some() { "a tensor" } else { "none" },
        ));
    }
    let want = s * k * c;
    if let Some(l) = &req.latents {
        for (field, len) in [
            ("noise", l.z.len()),
            ("base_chunks", base.map_or(want, <[f32]>::len)),
        ] {
            if len != want {
                return Err(DiceError::invalid(
                    field,
                    format!("{want} values (S={s} x K={k} x {c})"),
                    len,
                ));
            }
        }
    }
    Ok((s, k))
}

impl Policy<'_> {
    /// Acts on several requests in one forward pass. They must share the mode, `K` and
    /// whether proposals are external; request `i` draws its latents from `seeds[i]`, so
    /// its output does not depend on what it was batched with.
    pub fn act_batch(&self, reqs: &[&ActRequest<'_>], seeds: &[u64]) -> Result<Vec<ActOutput>> {
        let (o, c) = (self.cfg.task.obs_dim, self.cfg.chunk_dim());
        let first = reqs
            .first()
            .ok_or_else(|| DiceError::invalid("requests", "at least one act request", 0))?;
        let mut k = 0;
        let mut sizes = Vec::with_capacity(reqs.len());
        let (mut obs, mut z, mut base) = (Vec::new(), Vec::new(), Vec::new());
        let mut views = vec![Vec::new(); self.cfg.vision.cameras.len()];
        for (req, seed) in reqs.iter().zip(seeds) {
            let (s, k_req) = check_request(self.cfg, req)?;
            if sizes.is_empty() {
                k = k_req;
            }
            if k_req != k
                || req.mode != first.mode
                || req.has_base_chunks() != first.has_base_chunks()
            {
                return Err(DiceError::invalid(
                    "requests",
                    format!("one mode, K = {k} and one proposal source per batch"),
                    format!("K = {k_req}"),
                ));
            }
            sizes.push(s);
            obs.extend_from_slice(&req.obs);
            for (dst, src) in views.iter_mut().zip(&req.images) {
                dst.extend_from_slice(src);
            }
            match &req.latents {
                Some(l) => {
                    z.extend_from_slice(&l.z);
                    base.extend_from_slice(l.base.as_deref().unwrap_or_default());
                }
                None => z.extend(noise::gaussian_values(*seed, s * k * c)),
            }
        }
        let s_total: usize = sizes.iter().sum();
        self.norm.obs.normalize(&mut obs);
        let obs = to_tensor(&obs, o, self.cfg_device());
        let obs = if self.cfg.vision.enabled() {
            let views: Vec<&[u8]> = views.iter().map(Vec::as_slice).collect();
            let feats = self.nets.encode_views(&self.cfg.vision, &views, s_total);
            Tensor::cat(&[obs, feats], 1)
        } else {
            obs
        };
        let z = to_tensor(&z, c, self.cfg_device());
        let a_pre = first.has_base_chunks().then(|| {
            self.norm.act.normalize(&mut base);
            to_tensor(&base, c, self.cfg_device())
        });
        let (chunk, q, idx, cands, q_heads) =
            tch::no_grad(|| self.select(&obs, &z, a_pre, first.mode, k as i64))?;
        let mut chunks = to_vec(&chunk)?;
        self.norm.act.denormalize(&mut chunks);
        let q = to_vec(&q)?;
        let chosen: Vec<i64> = Vec::try_from(idx.to_device(tch::Device::Cpu))?;
        let want = reqs.iter().any(|r| r.return_candidates);
        let (cands, q_heads) = if want {
            let mut cv = to_vec(&cands)?;
            self.norm.act.denormalize(&mut cv);
            (cv, to_vec(&q_heads)?)
        } else {
            (Vec::new(), Vec::new())
        };
        let e = self.nets.heads() as usize;
        let mut outs = Vec::with_capacity(reqs.len());
        let mut off = 0;
        for (req, &s) in reqs.iter().zip(&sizes) {
            let rows = off..off + s;
            let (candidates, heads) = if req.return_candidates {
                let heads = (0..e)
                    .flat_map(|h| &q_heads[(h * s_total + off) * k..(h * s_total + off + s) * k])
                    .copied()
                    .collect();
                (
                    Some(cands[off * k * c..(off + s) * k * c].to_vec()),
                    Some(heads),
                )
            } else {
                (None, None)
            };
            outs.push(ActOutput {
                states: s,
                k,
                chunks: chunks[rows.start * c..rows.end * c].to_vec(),
                q: q[rows.clone()].to_vec(),
                chosen: chosen[rows].to_vec(),
                candidates,
                q_heads: heads,
                policy_version: self.version,
            });
            off += s;
        }
        Ok(outs)
    }

    fn cfg_device(&self) -> tch::Device {
        self.nets.prior_vs.device()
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
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn best_of_n_starts_once_both_warm_ups_are_over() {
        let cfg = Config::resolve(
            "default",
            &[
                "act.warmup_vector_steps=10".into(),
                "act.warmup_env_steps=100".into(),
            ],
        )
        .unwrap();
        let at = |vector_steps: f64, env_steps: u64| {
            let c = Counters {
                vector_steps,
                env_steps,
                ..Default::default()
            };
            rollout_mode(&cfg, &c)
        };
        assert_eq!(at(9.5, 1000), ActMode::Residual);
        assert_eq!(at(10.0, 99), ActMode::Residual);
        assert_eq!(at(10.0, 100), ActMode::BestOfN);
    }

    #[test]
    fn check_request_names_the_field_that_breaks_a_rule() {
        let server_side = Config::resolve("builtin", &[]).unwrap();
        let external = Config::resolve(
            "builtin",
            &[
                r#"prior.kind="external""#.into(),
                "replay.proposal_cache=2".into(),
            ],
        )
        .unwrap();
        let (o, c) = (server_side.task.obs_dim, server_side.chunk_dim());
        let obs = vec![0.0; 2 * o];
        let z = vec![0.0; 2 * 3 * c];
        let req = |obs: &[f32], k, latents: Option<Latents<'static>>| ActRequest {
            obs: obs.to_vec().into(),
            mode: ActMode::BestOfN,
            k: Some(k),
            seed: None,
            return_candidates: false,
            latents,
            images: vec![],
        };
        let with = |z: &[f32], base: Option<&[f32]>| {
            Some(Latents {
                z: z.to_vec().into(),
                base: base.map(|b| b.to_vec().into()),
            })
        };
        let field = |cfg: &Config, r: &ActRequest<'_>| match check_request(cfg, r) {
            Err(DiceError::InvalidArgument { field, .. }) => field,
            other => panic!("expected an invalid argument, got {other:?}"),
        };
        assert_eq!(
            check_request(&server_side, &req(&obs, 3, None)).unwrap(),
            (2, 3)
        );
        assert_eq!(
            check_request(&server_side, &req(&obs, 3, with(&z, None))).unwrap(),
            (2, 3)
        );
        assert_eq!(field(&server_side, &req(&obs[1..], 3, None)), "obs");
        assert_eq!(field(&server_side, &req(&obs, 0, None)), "k");
        assert_eq!(
            field(&server_side, &req(&obs, 3, with(&z[1..], None))),
            "noise"
        );
        // Base chunks exactly with an external prior.
        assert_eq!(
            field(&server_side, &req(&obs, 3, with(&z, Some(&z)))),
            "base_chunks"
        );
        assert_eq!(field(&external, &req(&obs, 3, None)), "base_chunks");
        assert_eq!(
            field(&external, &req(&obs, 3, with(&z, None))),
            "base_chunks"
        );
        assert_eq!(
            field(&external, &req(&obs, 3, with(&z, Some(&z[c..])))),
            "base_chunks"
        );
        assert_eq!(
            check_request(&external, &req(&obs, 3, with(&z, Some(&z)))).unwrap(),
            (2, 3)
        );
    }
}
