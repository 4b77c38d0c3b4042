//! Online finetuning: one task per endpoint acts one chunk, steps it in one `Env.Step`,
//! pushes exactly the executed steps and resets at episode end, while the server's
//! background learner trains. The env-step budget is shared: each task claims the steps of
//! its next chunk from an atomic counter before stepping, so together they execute exactly
//! the budget.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

use anyhow::{ensure, Context};

use super::{progress_bar, seed_for, Run};
use crate::act::act_request;
use crate::env::StepOutcome;
use crate::pb;
use crate::transitions::Transitions;
use crate::{AgentClient, RemoteEnv};

/// Salt of training episode seeds (as the in-process `dice demo`).
const EPISODE_SEED_SALT: u64 = 0x7EA1_5EED;
/// Salt of training act seeds (as the in-process `dice demo`).
const ACT_SEED_SALT: u64 = 0xAC7;

/// What the training phase did.
#[derive(Debug, Default)]
pub(crate) struct TrainOutcome {
    /// Env steps executed.
    pub env_steps: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// (env steps executed by all envs when the episode ended, success) per episode.
    pub ends: Vec<(u64, bool)>,
    /// Seconds waited on each kind of call, summed over the endpoint tasks.
    pub waits: Waits,
}

/// Seconds waited on each kind of call.
#[derive(Debug, Default, Clone, Copy, serde::Serialize)]
pub struct Waits {
    /// `Act` calls.
    pub act_s: f64,
    /// `Env.Step` and `Env.Reset` calls.
    pub env_s: f64,
    /// `PushTransitions` calls.
    pub push_s: f64,
}

impl std::ops::Add for Waits {
    type Output = Waits;
    fn add(self, o: Waits) -> Waits {
        Waits {
            act_s: self.act_s + o.act_s,
            env_s: self.env_s + o.env_s,
            push_s: self.push_s + o.push_s,
        }
    }
}

/// Awaits `f`, adding its duration to `slot`.
async fn timed<T>(slot: &mut f64, f: impl std::future::Future<Output = T>) -> T {
    let t = std::time::Instant::now();
    let out = f.await;
    *slot += t.elapsed().as_secs_f64();
    out
}

impl TrainOutcome {
    /// Episodes that ended in the last 20% of the env steps.
    fn window(&self) -> impl Iterator<Item = &(u64, bool)> {
        let from = self.env_steps as f64 * 0.8;
        self.ends.iter().filter(move |(at, _)| *at as f64 > from)
    }

    /// Episodes in the window.
    pub fn window_episodes(&self) -> u64 {
        self.window().count() as u64
    }

    /// Success rate in the window (0 when it is empty).
    pub fn window_success_rate(&self) -> f64 {
        let n = self.window_episodes();
        if n == 0 {
            return 0.0;
        }
        self.window().filter(|(_, s)| *s).count() as f64 / n as f64
    }
}

/// State shared by the per-endpoint tasks.
struct Shared {
    /// Env steps not yet claimed.
    remaining: AtomicU64,
    /// Env steps executed.
    executed: AtomicU64,
    /// Episode ends, as in [`TrainOutcome::ends`].
    ends: Mutex<Vec<(u64, bool)>>,
    bar: indicatif::ProgressBar,
}

impl Shared {
    /// Claims up to `want` steps of the budget; 0 when it is spent.
    fn claim(&self, want: u64) -> u64 {
        let prev = self
            .remaining
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |r| {
                Some(r - r.min(want))
            })
            .unwrap_or_else(|r| r);
        prev.min(want)
    }

    /// Returns `n` claimed but unexecuted steps.
    fn give_back(&self, n: u64) {
        self.remaining.fetch_add(n, Ordering::AcqRel);
    }

    /// Records `n` executed steps; returns the total so far.
    fn executed(&self, n: u64) -> u64 {
        self.bar.inc(n);
        self.executed.fetch_add(n, Ordering::AcqRel) + n
    }

    /// Records an episode end at `at` steps.
    fn episode_end(&self, at: u64, success: bool) {
        let mut ends = self.ends.lock().unwrap_or_else(|p| p.into_inner());
        ends.push((at, success));
        let ok = ends.iter().filter(|(_, s)| *s).count();
        self.bar
            .set_message(format!("episodes {} success {ok}", ends.len()));
    }
}

/// The executed steps of one `Step` call as transitions of env `env_id`: `obs` chains from
/// the observation the chunk was chosen in, and the episode flags are set on the last
/// executed step only.
pub(crate) fn chunk_transitions(
    env_id: i64,
    obs: &[f32],
    actions: &[f32],
    out: &StepOutcome,
    act_dim: usize,
) -> Transitions {
    let mut tr = Transitions::new(obs.len(), act_dim);
    let k = out.executed();
    let mut before = obs;
    for i in 0..k {
        let last = i + 1 == k;
        tr.push_step(
            env_id,
            before,
            &actions[i * act_dim..(i + 1) * act_dim],
            out.rewards[i],
            last && out.terminated,
            last && out.truncated,
            &out.observations[i],
        );
        before = &out.observations[i];
    }
    tr
}

/// Turns the learner on, runs every endpoint until the budget is spent, turns it off again
/// (also after a failure, best effort).
pub(crate) async fn finetune(run: &Run, budget: u64) -> anyhow::Result<TrainOutcome> {
    run.client
        .set_background_training(&run.agent_id, true)
        .await
        .context("turning background training on")?;
    let shared = Shared {
        remaining: AtomicU64::new(budget),
        executed: AtomicU64::new(0),
        ends: Mutex::new(Vec::new()),
        bar: progress_bar(
            run.progress,
            budget,
            "finetune {bar:30} {pos}/{len} env steps {msg} [{elapsed}<{eta}]",
        ),
    };
    let tasks = run.envs.iter().enumerate().map(|(e, env)| {
        // A clone per task: its own push session, the same connection.
        let client = run.client.clone();
        let shared = &shared;
        async move {
            drive_env(run, &client, e, env, shared)
                .await
                .with_context(|| format!("training on env endpoint {} (env {e})", env.addr()))
        }
    });
    let result = futures::future::try_join_all(tasks).await;
    let off = run
        .client
        .set_background_training(&run.agent_id, false)
        .await;
    shared.bar.finish_and_clear();
    let per_env = result?;
    off.context("turning background training off")?;
    let ends = shared.ends.into_inner().unwrap_or_else(|p| p.into_inner());
    Ok(TrainOutcome {
        env_steps: shared.executed.into_inner(),
        episodes: per_env.iter().map(|(n, _)| n).sum(),
        ends,
        waits: per_env.iter().fold(Waits::default(), |a, (_, w)| a + *w),
    })
}

/// The loop of one endpoint; returns the episodes it finished and where its time went.
async fn drive_env(
    run: &Run,
    client: &AgentClient,
    e: usize,
    env: &RemoteEnv,
    shared: &Shared,
) -> anyhow::Result<(u64, Waits)> {
    let episode_base = seed_for(run.seed, EPISODE_SEED_SALT);
    let act_base = seed_for(run.seed ^ ACT_SEED_SALT, e as u64);
    let episode_seed = |ep: u64| seed_for(episode_base, ((e as u64) << 32) | ep);
    let (mut episodes, mut env_steps, mut solved) = (0u64, 0u64, false);
    let mut w = Waits::default();
    let mut obs = timed(&mut w.env_s, env.reset(Some(episode_seed(0)))).await?;
    loop {
        let claim = shared.claim(run.horizon as u64);
        if claim == 0 {
            return Ok((episodes, w));
        }
        let req = act_request(
            &run.agent_id,
            &obs,
            run.obs_dim,
            pb::ActMode::Unspecified,
            Some(seed_for(act_base, env_steps)),
        );
        let act = timed(&mut w.act_s, client.act(req)).await?;
        ensure!(
            act.act_dim == run.act_dim && act.horizon == run.horizon,
            "Act returned chunks [{}, {}, {}], expected [1, {}, {}]",
            act.states,
            act.horizon,
            act.act_dim,
            run.horizon,
            run.act_dim
        );
        let chunk = env.spec().clip_actions(act.chunk(0));
        let out = timed(&mut w.env_s, env.step(&chunk, claim as usize)).await?;
        let k = out.executed() as u64;
        shared.give_back(claim - k);
        let tr = chunk_transitions(e as i64, &obs, &chunk, &out, run.act_dim);
        let ack = timed(&mut w.push_s, client.push(&run.agent_id, &tr)).await?;
        ensure!(
            ack.accepted == k && !ack.duplicate,
            "PushTransitions stored {} of {k} steps (duplicate: {})",
            ack.accepted,
            ack.duplicate
        );
        env_steps += k;
        let at = shared.executed(k);
        solved |= out.success;
        if out.done() {
            shared.episode_end(at, solved);
            episodes += 1;
            solved = false;
            obs = timed(&mut w.env_s, env.reset(Some(episode_seed(episodes)))).await?;
        } else if let Some(last) = out.observations.last() {
            obs.clone_from(last);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunk_transitions_chain_obs_and_flag_only_the_last_step() {
        let out = StepOutcome {
            observations: vec![vec![1.0], vec![2.0]],
            rewards: vec![0.0, 1.0],
            terminated: true,
            truncated: false,
            success: true,
            info: Default::default(),
        };
        let tr = chunk_transitions(3, &[0.0], &[0.1, 0.2, 0.3, 0.4], &out, 1);
        assert_eq!(tr.obs, vec![0.0, 1.0]);
        assert_eq!(tr.next_obs, vec![1.0, 2.0]);
        assert_eq!(tr.actions, vec![0.1, 0.2]);
        assert_eq!(tr.terminated, vec![false, true]);
        assert_eq!(tr.truncated, vec![false, false]);
        assert_eq!(tr.env_ids, vec![3, 3]);
        tr.validate().unwrap();
    }

    #[test]
    fn claims_never_exceed_the_budget() {
        let shared = Shared {
            remaining: AtomicU64::new(10),
            executed: AtomicU64::new(0),
            ends: Mutex::new(Vec::new()),
            bar: indicatif::ProgressBar::hidden(),
        };
        assert_eq!(shared.claim(4), 4);
        assert_eq!(shared.claim(4), 4);
        assert_eq!(shared.claim(4), 2);
        assert_eq!(shared.claim(4), 0);
        shared.give_back(3);
        assert_eq!(shared.claim(4), 3);
    }

    #[test]
    fn train_success_counts_the_last_fifth() {
        let t = TrainOutcome {
            env_steps: 100,
            episodes: 4,
            ends: vec![(10, true), (50, true), (85, false), (100, true)],
            waits: Waits::default(),
        };
        assert_eq!(t.window_episodes(), 2);
        assert_eq!(t.window_success_rate(), 0.5);
    }
}
