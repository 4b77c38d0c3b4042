//! Unit tests for replay: hand-worked cases plus fast-versus-naive checks.

mod buffer;
mod episode;
mod mixing;
mod stager;

use super::{ChunkTransitions, ReplayConfig};

/// Config with one-wide obs and actions, the given chunk length, n and gamma.
fn cfg(h: usize, n: usize, gamma: f32) -> ReplayConfig {
    ReplayConfig {
        n_step: n,
        gamma,
        ..ReplayConfig::new(1, 1, h, 100)
    }
}

/// `len` one-wide transitions whose every column holds `base + row` (proposals if `m > 0`).
fn rows(cfg: &ReplayConfig, len: usize, base: f32) -> ChunkTransitions {
    let col = |w: usize| -> Vec<f32> {
        (0..len)
            .flat_map(|r| std::iter::repeat_n(base + r as f32, w))
            .collect()
    };
    let props = (cfg.proposals > 0).then(|| col(cfg.proposal_width()));
    ChunkTransitions {
        len,
        obs: col(cfg.obs_dim),
        actions: col(cfg.chunk_width()),
        chunk_reward: col(1),
        nstep_return: col(1),
        discount: col(1),
        next_obs: col(cfg.obs_dim),
        mc_return: col(1),
        proposals: props.clone(),
        next_proposals: props,
    }
}
