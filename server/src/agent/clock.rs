//! The vector-step clock. The reference code counts its warm-ups and its update-to-data
//! ratio in vector steps (one act call for all parallel envs, `num_envs * h` env steps).
//! A server does not see act calls per vector env, only pushed steps from env ids, so it
//! derives the same clock from them: each pushed step advances it by `1 / (n * h)`, where
//! `n` is the number of envs actually pushing (not a configured count).

use std::collections::HashMap;

/// An env id that has not pushed for this many env steps (of all envs together) no longer
/// counts as pushing. Long enough for clients that push whole episodes at once.
pub const ENV_IDLE_AFTER_STEPS: u64 = 50_000;

/// Env ids seen pushing, with the env-step counter at their last push.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvClock {
    last_push: HashMap<u64, u64>,
    /// Smallest last-push value present, so idle ids are swept only when one may be idle.
    oldest: u64,
}

impl EnvClock {
    /// Records a step pushed by `env_id` when the agent has seen `env_steps` steps in all;
    /// returns the number of envs pushing (at least 1).
    pub fn tick(&mut self, env_id: u64, env_steps: u64) -> usize {
        self.last_push.insert(env_id, env_steps);
        if env_steps.saturating_sub(self.oldest) > ENV_IDLE_AFTER_STEPS {
            let from = env_steps - ENV_IDLE_AFTER_STEPS;
            self.last_push.retain(|_, last| *last >= from);
            self.oldest = self.last_push.values().copied().min().unwrap_or(env_steps);
        }
        self.last_push.len().max(1)
    }

    /// Envs pushing now (0 before the first push).
    pub fn active(&self) -> usize {
        self.last_push.len()
    }
}

/// The vector-step increment of one pushed env step with `active` envs and chunk length `h`.
pub fn vector_step_increment(active: usize, horizon: usize) -> f64 {
    1.0 / (active.max(1) * horizon.max(1)) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_distinct_envs_and_forgets_idle_ones() {
        let mut c = EnvClock::default();
        let mut steps = 0;
        for _ in 0..10 {
            for env in 0..4 {
                steps += 1;
                assert!(c.tick(env, steps) <= 4);
            }
        }
        assert_eq!(c.active(), 4);
        // Env 3 stops; after the idle window only 0..3 count.
        for _ in 0..(ENV_IDLE_AFTER_STEPS / 3 + 10) {
            for env in 0..3 {
                steps += 1;
                c.tick(env, steps);
            }
        }
        assert_eq!(c.active(), 3);
    }

    #[test]
    fn a_vector_step_is_num_envs_times_h_env_steps() {
        let mut c = EnvClock::default();
        let mut vector = 0.0;
        for step in 0..(4 * 4 * 100) {
            let n = c.tick(step % 4, step + 1);
            vector += vector_step_increment(n, 4);
        }
        // The first three steps see fewer envs (1/4 + 1/8 + 1/12 instead of 3/16), so the
        // clock runs 0.27 ahead.
        assert!((vector - (100.0 + 0.25 + 0.125 + 1.0 / 12.0 - 3.0 / 16.0)).abs() < 1e-9);
    }
}
