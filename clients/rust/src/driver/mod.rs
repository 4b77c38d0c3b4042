//! The training driver behind `dice finetune --env-endpoint ADDR ...`: pretrains an agent on
//! demos, evaluates the prior, finetunes against many remote Env services at once (one task
//! per endpoint, their Act calls coalesced by the server's batcher), evaluates the finetuned
//! policy on the same seeds and reports.

mod eval;
mod rollout;

pub use rollout::Waits;
mod setup;

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use serde::Serialize;

use crate::pb;
use crate::{AgentClient, RemoteEnv};

pub use dice_proto::seeds::{seed_for, EVAL_SEED_BASE};

/// What `dice finetune` runs.
#[derive(Debug, Clone)]
pub struct FinetuneOptions {
    /// Agent service address (`host:port` or `http://host:port`).
    pub server: String,
    /// Env service addresses, one simulator each; the environment id of each in
    /// `PushTransitions` is its index here.
    pub env_endpoints: Vec<String>,
    /// Config preset of the agent.
    pub preset: String,
    /// Config overrides `section.key=value`, applied after the driver's own
    /// (`seed`, `task.name`, `task.obs_dim`, `task.act_dim`, `finetune.num_envs`).
    pub overrides: Vec<String>,
    /// Demo file (length-delimited `Episode`s, see [`crate::demos`]).
    pub demos: PathBuf,
    /// Environment steps of online finetuning, over all endpoints together.
    pub env_steps: u64,
    /// Evaluation episodes per policy (prior and finetuned, same seeds); 0 skips evaluation.
    pub eval_episodes: usize,
    /// Master seed: agent config, training episode seeds and act seeds derive from it.
    pub seed: u64,
    /// Save the finetuned agent under this checkpoint name at the end.
    pub checkpoint: Option<String>,
    /// Show progress bars on stderr.
    pub progress: bool,
    /// Token and TLS for the agent service.
    pub connect: crate::ConnectOptions,
    /// Token and TLS for every env endpoint (`dice serve-env --config`).
    pub env_connect: crate::ConnectOptions,
}

/// What a finetuning run did, as printed by `dice finetune --json`.
#[derive(Debug, Clone, Serialize)]
pub struct FinetuneReport {
    /// Agent id on the server.
    pub agent_id: String,
    /// Env service addresses used.
    pub endpoints: Vec<String>,
    /// Task name from the env spec.
    pub env_id: String,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Steps per action chunk.
    pub horizon: usize,
    /// Demonstration episodes uploaded.
    pub demo_episodes: usize,
    /// Pretraining gradient steps run.
    pub pretrain_steps: u64,
    /// Online training env steps executed (exactly the budget unless the run failed).
    pub env_steps: u64,
    /// Env steps spent on evaluation (prior and finetuned).
    pub eval_env_steps: u64,
    /// Training episodes finished.
    pub episodes: u64,
    /// Success rate of training episodes that ended in the last 20% of env steps (0 when
    /// none ended there; see `train_window_episodes`).
    pub train_success: f64,
    /// Training episodes that ended in the last 20% of env steps.
    pub train_window_episodes: u64,
    /// Gradient steps of the agent at the end.
    pub grad_steps: u64,
    /// Chunk transitions in the agent's online buffer at the end.
    pub online_transitions: u64,
    /// Success rate of the prior alone (`ACT_MODE_PRIOR_ONLY`) on the evaluation seeds.
    pub prior_success: Option<f64>,
    /// Success rate of the finetuned policy (`ACT_MODE_BEST_OF_N`) on the same seeds.
    pub finetuned_success: Option<f64>,
    /// Evaluation episodes per policy.
    pub eval_episodes: usize,
    /// Act requests the agent answered.
    pub act_requests: u64,
    /// Mean observation rows per forward pass (the batcher's coalescing).
    pub mean_batch_rows: f64,
    /// Policy version at the end.
    pub policy_version: u64,
    /// Checkpoint saved at the end.
    pub checkpoint: Option<String>,
    /// Seconds pretraining.
    pub pretrain_s: f64,
    /// Seconds of online finetuning.
    pub finetune_s: f64,
    /// Seconds the finetuning tasks waited on Act, Env and PushTransitions calls, summed
    /// over endpoints (where the finetuning time went).
    pub finetune_waits: Waits,
    /// Seconds in all.
    pub wall_s: f64,
}

/// Everything the phases share: the agent connection, the envs and the task's shape.
pub(crate) struct Run {
    pub client: AgentClient,
    pub envs: Vec<RemoteEnv>,
    pub agent_id: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub horizon: usize,
    pub seed: u64,
    pub progress: bool,
}

/// Runs the whole pipeline; see the module docs.
pub async fn run_finetune(opts: &FinetuneOptions) -> anyhow::Result<FinetuneReport> {
    let start = Instant::now();
    let (run, setup) = setup::setup(opts).await?;
    let prior = eval::evaluate_if(&run, pb::ActMode::PriorOnly, opts.eval_episodes)
        .await
        .context("evaluating the prior")?;
    let t_ft = Instant::now();
    let train = rollout::finetune(&run, opts.env_steps).await?;
    let finetune_s = t_ft.elapsed().as_secs_f64();
    let tuned = eval::evaluate_if(&run, pb::ActMode::BestOfN, opts.eval_episodes)
        .await
        .context("evaluating the finetuned policy")?;
    if let Some(name) = &opts.checkpoint {
        run.client
            .save_checkpoint(&run.agent_id, name)
            .await
            .with_context(|| format!("saving checkpoint {name:?}"))?;
    }
    let stats = run
        .client
        .stats(&run.agent_id)
        .await
        .context("reading the agent's stats")?;
    let counters = stats.counters.unwrap_or_default();
    let eval_steps = |e: &Option<eval::EvalOutcome>| e.as_ref().map_or(0, |e| e.steps);
    Ok(FinetuneReport {
        agent_id: run.agent_id.clone(),
        endpoints: opts.env_endpoints.clone(),
        env_id: setup.env_id,
        obs_dim: run.obs_dim,
        act_dim: run.act_dim,
        horizon: run.horizon,
        demo_episodes: setup.demo_episodes,
        pretrain_steps: setup.pretrain_steps,
        env_steps: train.env_steps,
        eval_env_steps: eval_steps(&prior) + eval_steps(&tuned),
        episodes: train.episodes,
        train_success: train.window_success_rate(),
        train_window_episodes: train.window_episodes(),
        grad_steps: counters.grad_steps,
        online_transitions: stats.online_transitions,
        prior_success: prior.as_ref().map(eval::EvalOutcome::success_rate),
        finetuned_success: tuned.as_ref().map(eval::EvalOutcome::success_rate),
        eval_episodes: opts.eval_episodes,
        act_requests: stats.act_requests,
        mean_batch_rows: stats.mean_batch_rows,
        policy_version: counters.policy_version,
        checkpoint: opts.checkpoint.clone(),
        pretrain_s: setup.pretrain_s,
        finetune_s,
        finetune_waits: train.waits,
        wall_s: start.elapsed().as_secs_f64(),
    })
}

/// A progress bar with `template`, hidden unless `show`.
pub(crate) fn progress_bar(show: bool, len: u64, template: &str) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(len);
    if let Ok(style) = indicatif::ProgressStyle::with_template(template) {
        bar.set_style(style);
    }
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_for_matches_splitmix_reference() {
        // SplitMix64 of state 0x9E3779B97F4A7C15 (one increment from 0) is this constant.
        assert_eq!(seed_for(0, 1), 0xE220_A839_7B1D_CDAF);
        assert_ne!(seed_for(1, 2), seed_for(2, 1));
    }
}
