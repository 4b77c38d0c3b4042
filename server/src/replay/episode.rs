//! Finished episodes and the overlapping chunk transitions built from them, one per start
//! step (docs/ALGORITHM.md "Data"). Each return quantity is one small function below.

use super::{check_finite, check_len, check_proposals, ReplayConfig, ReplayError};

/// One finished episode at step level, already normalised by the caller.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Episode {
    /// Observations `[(T+1) * obs_dim]`: `s_0 .. s_T`; the last row is the final observation.
    pub obs: Vec<f32>,
    /// Executed step actions `[T * act_dim]`.
    pub actions: Vec<f32>,
    /// Step rewards `[T]`.
    pub rewards: Vec<f32>,
    /// True if the episode ended by termination/success, false if by time-out/truncation.
    pub terminated: bool,
    /// Prior proposals `[(T+1) * M * P]`, row `t` for `s_t` (row `T` for the final
    /// observation). Optional: when `None` the transitions get no proposals and the caller
    /// attaches them before inserting; when `Some`, `ReplayConfig::proposals` must be `> 0`.
    pub proposals: Option<Vec<f32>>,
    /// Camera images of an agent with `vision.cameras`, one entry per camera: uint8
    /// `[(T+1) * image bytes]`, row `t` for `s_t`. Empty for state observations. Replay
    /// never stores them: the agent encodes them into the observation rows first.
    pub images: Vec<Vec<u8>>,
}

impl Episode {
    /// Episode without stored proposals.
    pub fn new(obs: Vec<f32>, actions: Vec<f32>, rewards: Vec<f32>, terminated: bool) -> Self {
        Self {
            obs,
            actions,
            rewards,
            terminated,
            proposals: None,
            images: vec![],
        }
    }

    /// Number of steps `T`.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// True when the episode has no steps.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// The episode cut at its first positive reward, that step made terminal (the
    /// reference's demos end at the success step); unchanged when no reward is positive.
    /// Observation, action and proposal rows keep their widths.
    pub fn ended_at_first_reward(&self) -> Episode {
        let t = self.len();
        let Some(stop) = self.rewards.iter().position(|r| *r > 0.0) else {
            return self.clone();
        };
        if stop + 1 == t {
            return Episode {
                terminated: true,
                ..self.clone()
            };
        }
        let rows = |v: &[f32], n: usize, keep: usize| v[..v.len() / n * keep].to_vec();
        Episode {
            obs: rows(&self.obs, t + 1, stop + 2),
            actions: rows(&self.actions, t, stop + 1),
            rewards: self.rewards[..=stop].to_vec(),
            terminated: true,
            proposals: self.proposals.as_ref().map(|p| rows(p, t + 1, stop + 2)),
            images: self
                .images
                .iter()
                .map(|v| v[..v.len() / (t + 1) * (stop + 2)].to_vec())
                .collect(),
        }
    }
}

/// Overlapping chunk transitions built from one episode, one for every start step t in 0..T.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ChunkTransitions {
    /// Number of transitions (rows).
    pub len: usize,
    /// `s_t`, `[len * obs_dim]`.
    pub obs: Vec<f32>,
    /// `a_{t:t+h-1}`, `[len * h * act_dim]`, padded past the end with the last action.
    pub actions: Vec<f32>,
    /// `R_t`, the undiscounted sum of the (existing) h step rewards, `[len]`.
    pub chunk_reward: Vec<f32>,
    /// `sum_{j<n_eff} gamma^j R_{t+jh}`, `[len]`.
    pub nstep_return: Vec<f32>,
    /// `gamma^{n_eff} * (1 - done)`: multiplies `Qbar(next_obs)` in the TD target, `[len]`.
    pub discount: Vec<f32>,
    /// `s_{t + n_eff*h}`, or the final observation, `[len * obs_dim]`.
    pub next_obs: Vec<f32>,
    /// `G_hat(s_t) = sum_{j>=0, t+jh<T} gamma^j R_{t+jh}`, `[len]`.
    pub mc_return: Vec<f32>,
    /// Prior proposals for `s_t`, `[len * M * P]`; insert requires `Some` iff `M > 0`.
    pub proposals: Option<Vec<f32>>,
    /// Prior proposals for `next_obs`, same shape; `Some` iff `M > 0`.
    pub next_proposals: Option<Vec<f32>>,
}

impl ChunkTransitions {
    /// Checks every column length against `cfg` (proposals required iff `cfg.proposals > 0`)
    /// and that all values are finite.
    pub fn validate(&self, cfg: &ReplayConfig) -> Result<(), ReplayError> {
        let n = self.len;
        let columns: [(&'static str, &[f32], usize); 7] = [
            ("transitions.obs", &self.obs, cfg.obs_dim),
            ("transitions.actions", &self.actions, cfg.chunk_width()),
            ("transitions.chunk_reward", &self.chunk_reward, 1),
            ("transitions.nstep_return", &self.nstep_return, 1),
            ("transitions.discount", &self.discount, 1),
            ("transitions.next_obs", &self.next_obs, cfg.obs_dim),
            ("transitions.mc_return", &self.mc_return, 1),
        ];
        for (field, values, width) in columns {
            check_len(field, n * width, values.len())?;
            check_finite(field, values)?;
        }
        let m = cfg.proposals;
        let plen = n * cfg.proposal_width();
        check_proposals("transitions.proposals", self.proposals.as_deref(), m, plen)?;
        check_proposals(
            "transitions.next_proposals",
            self.next_proposals.as_deref(),
            m,
            plen,
        )
    }
}

/// Chunk rewards `R_t = sum_{k=t}^{min(t+h, T)-1} r_k` for every t in 0..T (undiscounted; a
/// chunk running past the end sums only the existing rewards). O(T) via f64 prefix sums.
pub fn chunk_rewards(rewards: &[f32], h: usize) -> Vec<f32> {
    // Config validation rejects h = 0; the guard keeps this helper total.
    let h = h.max(1);
    let t_len = rewards.len();
    let mut prefix = Vec::with_capacity(t_len + 1);
    prefix.push(0.0f64);
    let mut acc = 0.0f64;
    for &r in rewards {
        acc += f64::from(r);
        prefix.push(acc);
    }
    (0..t_len)
        .map(|t| (prefix[(t + h).min(t_len)] - prefix[t]) as f32)
        .collect()
}

/// Effective chunk count `n_eff(t) = min(n, ceil((T - t) / h))`: the n-step horizon cut at
/// the episode's end, for every t in 0..T.
pub fn effective_nsteps(t_len: usize, h: usize, n: usize) -> Vec<usize> {
    let h = h.max(1);
    (0..t_len).map(|t| n.min((t_len - t).div_ceil(h))).collect()
}

/// n-step returns `sum_{j < n_eff(t)} gamma^j R_{t+jh}` over chunk rewards `R` (from
/// [`chunk_rewards`]), for every t. O(T * n), accumulated in f64.
pub fn nstep_returns(chunk_rewards: &[f32], h: usize, n: usize, gamma: f32) -> Vec<f32> {
    let h = h.max(1);
    let t_len = chunk_rewards.len();
    let gamma = f64::from(gamma);
    effective_nsteps(t_len, h, n)
        .into_iter()
        .enumerate()
        .map(|(t, n_eff)| {
            let mut acc = 0.0f64;
            let mut scale = 1.0f64;
            for j in 0..n_eff {
                acc += scale * f64::from(chunk_rewards[t + j * h]);
                scale *= gamma;
            }
            acc as f32
        })
        .collect()
}

/// Monte-Carlo returns over non-overlapping chunks to the episode's end,
/// `G_hat(s_t) = sum_{j>=0, t+jh<T} gamma^j R_{t+jh}`, computed backwards in O(T) as
/// `G_t = R_t + gamma * G_{t+h}` (with `G_t = R_t` when `t + h >= T`).
pub fn mc_returns(chunk_rewards: &[f32], h: usize, gamma: f32) -> Vec<f32> {
    let h = h.max(1);
    let t_len = chunk_rewards.len();
    let gamma = f64::from(gamma);
    let mut g = vec![0.0f64; t_len];
    for t in (0..t_len).rev() {
        let tail = if t + h < t_len { g[t + h] } else { 0.0 };
        g[t] = f64::from(chunk_rewards[t]) + gamma * tail;
    }
    g.into_iter().map(|v| v as f32).collect()
}

/// Row of the bootstrap observation: `t + n_eff(t)*h` if that is `< T`, else `T` (the final
/// observation), for every t in 0..T.
pub fn next_obs_indices(t_len: usize, h: usize, n: usize) -> Vec<usize> {
    let h = h.max(1);
    effective_nsteps(t_len, h, n)
        .into_iter()
        .enumerate()
        .map(|(t, n_eff)| (t + n_eff * h).min(t_len))
        .collect()
}

/// Bootstrap discounts `gamma^{n_eff(t)} * (1 - done_t)`, where `done_t = 1` iff the next
/// observation is the final one (`next index == T`) and the episode terminated or
/// `timeout_as_terminal` is set.
pub fn discounts(
    t_len: usize,
    h: usize,
    n: usize,
    gamma: f32,
    terminated: bool,
    timeout_as_terminal: bool,
) -> Vec<f32> {
    let final_is_done = terminated || timeout_as_terminal;
    let next = next_obs_indices(t_len, h, n);
    effective_nsteps(t_len, h, n)
        .into_iter()
        .zip(next)
        .map(|(n_eff, idx)| {
            if idx == t_len && final_is_done {
                0.0
            } else {
                // n_eff <= n, a small config value, so the cast cannot overflow in practice.
                f64::from(gamma).powi(i32::try_from(n_eff).unwrap_or(i32::MAX)) as f32
            }
        })
        .collect()
}

/// Validates `ep` against `cfg`: lengths, finiteness, and proposals (if any) only with
/// `cfg.proposals > 0` and of the configured length.
fn validate_episode(cfg: &ReplayConfig, ep: &Episode) -> Result<(), ReplayError> {
    cfg.validate()?;
    let t_len = ep.rewards.len();
    if t_len == 0 {
        return Err(ReplayError::EmptyEpisode);
    }
    check_len("episode.obs", (t_len + 1) * cfg.obs_dim, ep.obs.len())?;
    check_len("episode.actions", t_len * cfg.act_dim, ep.actions.len())?;
    check_finite("episode.obs", &ep.obs)?;
    check_finite("episode.actions", &ep.actions)?;
    check_finite("episode.rewards", &ep.rewards)?;
    match ep.proposals.as_deref() {
        None => Ok(()),
        Some(p) => {
            let plen = (t_len + 1) * cfg.proposal_width();
            check_proposals("episode.proposals", Some(p), cfg.proposals, plen)
        }
    }
}

/// Copies rows `rows` of width `width` out of `src`, in order.
fn pick_rows(src: &[f32], width: usize, rows: impl Iterator<Item = usize>) -> Vec<f32> {
    let mut out = Vec::new();
    for r in rows {
        out.extend_from_slice(&src[r * width..(r + 1) * width]);
    }
    out
}

/// Builds one chunk transition for every start step t in 0..T of `ep` (overlapping chunks).
///
/// The chunk at t covers steps `t..t+h-1`; past the end the actions repeat the episode's last
/// action and `R_t` sums only the existing rewards. Proposals are carried over when the
/// episode has them, otherwise left `None` for the caller to attach before inserting. See [`chunk_rewards`], [`nstep_returns`],
/// [`mc_returns`], [`next_obs_indices`] and [`discounts`] for the formulas.
pub fn build_chunk_transitions(
    cfg: &ReplayConfig,
    ep: &Episode,
) -> Result<ChunkTransitions, ReplayError> {
    validate_episode(cfg, ep)?;
    let (t_len, h, n) = (ep.rewards.len(), cfg.horizon, cfg.n_step);
    let rewards = chunk_rewards(&ep.rewards, h);
    let next_idx = next_obs_indices(t_len, h, n);
    // Padding: step index t+k clamps to T-1, i.e. repeats the last executed action.
    let action_rows = (0..t_len).flat_map(|t| (t..t + h).map(move |s| s.min(t_len - 1)));
    let proposals = |rows: &mut dyn Iterator<Item = usize>| {
        ep.proposals
            .as_deref()
            .map(|p| pick_rows(p, cfg.proposal_width(), rows))
    };
    Ok(ChunkTransitions {
        len: t_len,
        obs: ep.obs[..t_len * cfg.obs_dim].to_vec(),
        actions: pick_rows(&ep.actions, cfg.act_dim, action_rows),
        nstep_return: nstep_returns(&rewards, h, n, cfg.gamma),
        discount: discounts(
            t_len,
            h,
            n,
            cfg.gamma,
            ep.terminated,
            cfg.timeout_as_terminal,
        ),
        next_obs: pick_rows(&ep.obs, cfg.obs_dim, next_idx.iter().copied()),
        mc_return: mc_returns(&rewards, h, cfg.gamma),
        proposals: proposals(&mut (0..t_len)),
        next_proposals: proposals(&mut next_idx.iter().copied()),
        chunk_reward: rewards,
    })
}
