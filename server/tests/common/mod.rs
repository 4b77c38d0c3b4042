//! Shared helpers of the engine's integration tests.
#![allow(dead_code)]

use dice_server::agent::act::{ActMode, ActOutput, ActRequest};
use dice_server::envs::collect_demos;
use dice_server::replay::Episode;
use dice_server::train::demos_to_episodes;
use dice_server::{Agent, Config};

/// A tiny config of the built-in task for fast tests.
pub fn tiny_config(extra: &[&str]) -> Config {
    let mut ov: Vec<String> = [
        "prior.width=32",
        "prior.blocks=1",
        "pretrain.steps=200",
        "pretrain.checkpoint_every=100",
        "actor.hidden=[32, 32]",
        "critic.hidden=[32, 32]",
        "critic.ensemble_size=3",
        "learner.batch_size=32",
        "learner.k_actor=4",
        "learner.k_target=2",
        "act.k=8",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    ov.extend(extra.iter().map(|s| s.to_string()));
    Config::resolve("builtin", &ov).expect("tiny config resolves")
}

/// Scripted demonstrations of the built-in task.
pub fn demos(n: usize, seed: u64) -> Vec<Episode> {
    demos_to_episodes(&collect_demos("builtin", n, 0.3, seed, true).expect("demos"))
}

/// Seeded best-of-N act on a few fixed observations.
pub fn act_seeded(agent: &mut Agent, obs: &[f32], mode: ActMode, seed: u64) -> ActOutput {
    let req = ActRequest {
        obs: obs.into(),
        mode,
        k: None,
        seed: Some(seed),
        return_candidates: true,
        latents: None,
        images: vec![],
    };
    agent.act(&req).expect("act")
}

/// Observations of the built-in task at the starts of a few seeds.
pub fn start_obs(n: u64) -> Vec<f32> {
    let mut env = dice_server::envs::make_env("builtin").expect("env");
    (0..n).flat_map(|s| env.reset(100 + s)).collect()
}
