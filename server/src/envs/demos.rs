//! Expert demonstration collection and the env throughput benchmark.

use super::rng::{mix64, SplitMix64};
use super::{make_env, make_expert, EnvError, BUILTIN_TASK};
use std::time::Instant;

/// One expert episode, stored row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoEpisode {
    /// Observations, `T + 1` rows of `obs_dim` (the last row is the final observation).
    pub obs: Vec<f32>,
    /// Actions, `T` rows of `act_dim`.
    pub actions: Vec<f32>,
    /// Rewards, `T` entries.
    pub rewards: Vec<f32>,
    /// The episode ended by termination (true) rather than time-out (false).
    pub terminated: bool,
    /// The task was solved in this episode.
    pub success: bool,
    /// Seed passed to both the env's and the expert's `reset`.
    pub seed: u64,
    /// Observation row length.
    pub obs_dim: usize,
    /// Action row length.
    pub act_dim: usize,
}

impl DemoEpisode {
    /// Number of transitions `T`.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// Whether the episode has no transitions.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }
}

/// Attempts allowed per requested successful episode before giving up.
const ATTEMPTS_PER_SUCCESS: usize = 50;

/// Seed of the `attempt`-th episode of a collection seeded with `seed`.
fn episode_seed(seed: u64, attempt: usize) -> u64 {
    mix64(seed ^ mix64(attempt as u64))
}

/// Rolls out the `task` expert with action noise `noise_std` for `n_episodes` episodes.
///
/// Episode `i` of the attempts uses a seed derived from `(seed, i)`, so the set is a
/// pure function of the arguments. With `keep_only_success`, failed attempts are
/// skipped until `n_episodes` successful ones are found; after
/// `50 * n_episodes` attempts it gives up with [`EnvError::TooFewSuccesses`].
///
/// ```
/// use dice_server::envs::collect_demos;
/// let demos = collect_demos("builtin", 3, 0.3, 0, true)?;
/// assert_eq!(demos.len(), 3);
/// assert!(demos.iter().all(|d| d.success && d.obs.len() == (d.len() + 1) * d.obs_dim));
/// # Ok::<(), dice_server::envs::EnvError>(())
/// ```
pub fn collect_demos(
    task: &str,
    n_episodes: usize,
    noise_std: f32,
    seed: u64,
    keep_only_success: bool,
) -> Result<Vec<DemoEpisode>, EnvError> {
    let mut env = make_env(task)?;
    let mut expert = make_expert(task, noise_std)?;
    let max_attempts = if keep_only_success {
        ATTEMPTS_PER_SUCCESS * n_episodes
    } else {
        n_episodes
    };
    let mut demos = Vec::with_capacity(n_episodes);
    let mut attempt = 0;
    while demos.len() < n_episodes && attempt < max_attempts {
        let ep_seed = episode_seed(seed, attempt);
        attempt += 1;
        let mut obs = env.reset(ep_seed);
        expert.reset(ep_seed);
        let (obs_dim, act_dim) = (env.obs_dim(), env.act_dim());
        let mut ep = DemoEpisode {
            obs: obs.clone(),
            actions: Vec::new(),
            rewards: Vec::new(),
            terminated: false,
            success: false,
            seed: ep_seed,
            obs_dim,
            act_dim,
        };
        loop {
            let action = expert.act(&obs);
            let info = env.step_into(&action, &mut obs);
            ep.actions.extend_from_slice(&action);
            ep.obs.extend_from_slice(&obs);
            ep.rewards.push(info.reward);
            ep.success |= info.success;
            if info.terminated || info.truncated {
                ep.terminated = info.terminated;
                break;
            }
        }
        if ep.success || !keep_only_success {
            demos.push(ep);
        }
    }
    if demos.len() < n_episodes {
        return Err(EnvError::TooFewSuccesses {
            wanted: n_episodes,
            got: demos.len(),
            attempts: attempt,
        });
    }
    Ok(demos)
}

/// Measures single-threaded env steps per second of the built-in task under uniform
/// random actions, resetting whenever an episode ends (for `dice bench`).
pub fn bench_steps_per_s(n_steps: usize) -> f64 {
    let Ok(mut env) = make_env(BUILTIN_TASK) else {
        return 0.0;
    };
    let mut rng = SplitMix64::new(0);
    // Pre-draw actions so the timing covers the env, not the RNG.
    let actions: Vec<f32> = (0..2 * 4096).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let mut obs = env.reset(0);
    let mut episodes = 0u64;
    let start = Instant::now();
    for i in 0..n_steps {
        let j = 2 * (i % 4096);
        let info = env.step_into(&actions[j..j + 2], &mut obs);
        if info.terminated || info.truncated {
            episodes += 1;
            obs = env.reset(episodes);
        }
    }
    std::hint::black_box((&obs, episodes));
    let secs = start.elapsed().as_secs_f64();
    if secs > 0.0 {
        n_steps as f64 / secs
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn demos_return_exactly_n_successful_episodes_with_consistent_lengths() {
        let demos = collect_demos(BUILTIN_TASK, 20, 0.3, 7, true).expect("enough successes");
        assert_eq!(demos.len(), 20);
        for d in &demos {
            let t = d.len();
            assert!(d.success && d.terminated && t > 0, "seed {}", d.seed);
            assert_eq!(d.obs.len(), (t + 1) * d.obs_dim);
            assert_eq!(d.actions.len(), t * d.act_dim);
            // One reward of 1, on the success step, which ends the episode.
            assert_eq!(d.rewards.iter().sum::<f32>(), 1.0);
            assert_eq!(d.rewards[t - 1], 1.0);
        }
        let seeds: std::collections::HashSet<_> = demos.iter().map(|d| d.seed).collect();
        assert_eq!(seeds.len(), 20, "every episode has its own seed");
    }

    #[test]
    fn demos_are_a_pure_function_of_the_seed() {
        let a = collect_demos(BUILTIN_TASK, 5, 0.3, 1, false).expect("ok");
        let b = collect_demos(BUILTIN_TASK, 5, 0.3, 1, false).expect("ok");
        let c = collect_demos(BUILTIN_TASK, 5, 0.3, 2, false).expect("ok");
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn demos_without_filter_keep_failures() {
        // High noise fails often; unfiltered collection must still return n episodes.
        let demos = collect_demos(BUILTIN_TASK, 30, 1.0, 0, false).expect("ok");
        assert_eq!(demos.len(), 30);
        assert!(demos.iter().any(|d| !d.success && !d.terminated));
    }

    #[test]
    fn demos_give_up_when_successes_are_impossible() {
        let err = collect_demos(BUILTIN_TASK, 2, 50.0, 0, true);
        assert!(
            matches!(err, Err(EnvError::TooFewSuccesses { wanted: 2, .. })),
            "{err:?}"
        );
    }

    #[test]
    fn bench_reports_positive_throughput() {
        let sps = bench_steps_per_s(20_000);
        assert!(sps.is_finite() && sps > 1e4, "{sps} steps/s");
    }
}
