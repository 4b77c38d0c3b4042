//! Evaluation on fixed seeds: episode `i` resets with seed `EVAL_SEED_BASE + i` and acts
//! with seeds derived from `(seed_i, step)`, so prior and finetuned policy face the same
//! episodes. Episodes are spread over the endpoints, which run concurrently.

use anyhow::{ensure, Context};

use super::{seed_for, Run, EVAL_SEED_BASE};
use crate::act::act_request;
use crate::pb;
use crate::RemoteEnv;

/// Result of one evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct EvalOutcome {
    /// Episodes where some step reported success.
    pub successes: usize,
    /// Episodes run.
    pub episodes: usize,
    /// Env steps executed.
    pub steps: u64,
}

impl EvalOutcome {
    /// Successes over episodes (0 for no episodes).
    pub fn success_rate(&self) -> f64 {
        if self.episodes == 0 {
            return 0.0;
        }
        self.successes as f64 / self.episodes as f64
    }
}

/// Evaluates `mode` on `episodes` episodes, or returns `None` when `episodes` is 0.
pub(crate) async fn evaluate_if(
    run: &Run,
    mode: pb::ActMode,
    episodes: usize,
) -> anyhow::Result<Option<EvalOutcome>> {
    if episodes == 0 {
        return Ok(None);
    }
    let bar = super::progress_bar(
        run.progress,
        episodes as u64,
        "eval {prefix} {bar:30} {pos}/{len} episodes {msg}",
    );
    bar.set_prefix(
        mode.as_str_name()
            .trim_start_matches("ACT_MODE_")
            .to_lowercase(),
    );
    let n_env = run.envs.len();
    let per_env = run.envs.iter().enumerate().map(|(e, env)| {
        let bar = bar.clone();
        async move {
            let mut out = EvalOutcome {
                successes: 0,
                episodes: 0,
                steps: 0,
            };
            for i in (e..episodes).step_by(n_env) {
                let (solved, steps) = episode(run, env, mode, EVAL_SEED_BASE + i as u64)
                    .await
                    .with_context(|| format!("evaluation episode {i} on {}", env.addr()))?;
                out.successes += usize::from(solved);
                out.episodes += 1;
                out.steps += steps;
                bar.inc(1);
            }
            anyhow::Ok(out)
        }
    });
    let parts = futures::future::try_join_all(per_env).await?;
    bar.finish_and_clear();
    let total = parts.iter().fold(
        EvalOutcome {
            successes: 0,
            episodes: 0,
            steps: 0,
        },
        |a, p| EvalOutcome {
            successes: a.successes + p.successes,
            episodes: a.episodes + p.episodes,
            steps: a.steps + p.steps,
        },
    );
    tracing::info!(
        mode = mode.as_str_name(),
        success = total.success_rate(),
        episodes = total.episodes,
        "evaluated"
    );
    Ok(Some(total))
}

/// Most steps of an episode before the env is declared broken: its time limit plus one
/// chunk, or a generous cap when it states none.
fn step_cap(max_episode_steps: u32, horizon: usize) -> u64 {
    match max_episode_steps {
        0 => 1_000_000,
        m => u64::from(m) + horizon as u64,
    }
}

/// One evaluation episode; returns (success, steps).
async fn episode(
    run: &Run,
    env: &RemoteEnv,
    mode: pb::ActMode,
    seed: u64,
) -> anyhow::Result<(bool, u64)> {
    let mut obs = env.reset(Some(seed)).await?;
    let cap = step_cap(env.spec().max_episode_steps, run.horizon);
    let (mut solved, mut steps) = (false, 0u64);
    loop {
        let req = act_request(
            &run.agent_id,
            &obs,
            run.obs_dim,
            mode,
            Some(seed_for(seed, steps)),
        );
        let act = run.client.act(req).await?;
        ensure!(
            act.act_dim == run.act_dim && act.horizon >= 1,
            "Act returned chunks of shape [{}, {}, {}], expected [1, horizon, {}]",
            act.states,
            act.horizon,
            act.act_dim,
            run.act_dim
        );
        let chunk = env.spec().clip_actions(act.chunk(0));
        let mut out = env.step(&chunk, act.horizon).await?;
        steps += out.executed() as u64;
        solved |= out.success;
        if out.done() {
            return Ok((solved, steps));
        }
        ensure!(
            steps < cap,
            "the episode did not end within {cap} steps (max_episode_steps {})",
            env.spec().max_episode_steps
        );
        obs = out
            .observations
            .pop()
            .context("Step returned no observation")?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn success_rate_of_no_episodes_is_zero() {
        let e = EvalOutcome {
            successes: 0,
            episodes: 0,
            steps: 0,
        };
        assert_eq!(e.success_rate(), 0.0);
        let e = EvalOutcome {
            successes: 3,
            episodes: 4,
            steps: 100,
        };
        assert_eq!(e.success_rate(), 0.75);
    }

    #[test]
    fn step_cap_allows_one_chunk_past_the_limit() {
        assert_eq!(step_cap(60, 4), 64);
        assert_eq!(step_cap(0, 4), 1_000_000);
    }
}
