//! Built-in pure-Rust control tasks and their scripted experts.
//!
//! The one task today is [`SlotInsert`] (task id `"builtin"`): a 2-D point tool must go
//! around a bar and drop into a narrow slot. The reward is sparse (1 on success), and
//! the last phase needs precision, which is what residual RL finetuning of a
//! behaviour-cloning prior is meant to fix. [`SlotInsertExpert`] is a noisy, bimodal
//! (left/right of the bar) scripted demonstrator for the prior's training data.
//!
//! Episode protocol (Gymnasium-style five-tuple, see [`StepResult`]):
//! - `reset(seed)` makes the episode a pure function of `seed`;
//! - `reward` is 1 on the step where success happens, else 0;
//! - the success step returns `terminated = true` (the reference's episodes end at the
//!   success step); with `end_one_step_after_success` it returns `terminated = false` and
//!   the *next* step returns `terminated = true`, reward 0;
//! - `truncated` is set at `max_steps` when the episode did not terminate;
//! - stepping a finished episode keeps returning the last state; call `reset`.
//!
//! ```
//! use dice_server::envs::{make_env, make_expert};
//! let mut env = make_env("builtin")?;
//! let mut expert = make_expert("builtin", 0.0)?;
//! let mut obs = env.reset(42);
//! expert.reset(42);
//! let mut solved = false;
//! for _ in 0..env.max_steps() {
//!     let out = env.step(&expert.act(&obs));
//!     obs = out.obs;
//!     solved |= out.success;
//!     if out.terminated || out.truncated {
//!         break;
//!     }
//! }
//! assert!(solved);
//! # Ok::<(), dice_server::envs::EnvError>(())
//! ```

mod demos;
mod expert;
mod rng;
mod slot_insert;

pub use demos::{bench_steps_per_s, collect_demos, DemoEpisode};
pub use expert::{Side, SlotInsertExpert, SlotInsertExpertConfig};
pub use rng::SplitMix64;
pub use slot_insert::{SlotInsert, SlotInsertConfig};

use thiserror::Error;

/// Task id of the built-in [`SlotInsert`] task.
pub const BUILTIN_TASK: &str = "builtin";

/// Errors from building tasks, experts and demonstration sets.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum EnvError {
    /// The task id is not one of the built-in tasks.
    #[error("unknown task {task:?}: expected one of [{BUILTIN_TASK:?}]")]
    UnknownTask {
        /// The task id that was asked for.
        task: String,
    },
    /// A configuration field or argument is out of its valid range.
    #[error("invalid {field}: expected {expected}, got {got}")]
    InvalidConfig {
        /// Name of the offending field or argument.
        field: &'static str,
        /// What a valid value looks like.
        expected: String,
        /// The value that came in.
        got: String,
    },
    /// A state given to a scripted reset is not reachable.
    #[error("invalid state: {0}")]
    InvalidState(String),
    /// Demonstration collection ran out of attempts before enough episodes succeeded.
    #[error("only {got} of {wanted} demonstrations succeeded after {attempts} attempts")]
    TooFewSuccesses {
        /// Successful episodes asked for.
        wanted: usize,
        /// Successful episodes found.
        got: usize,
        /// Episodes tried.
        attempts: usize,
    },
}

/// Returns an [`EnvError::InvalidConfig`] naming `field` unless `ok` holds.
pub(crate) fn check(
    ok: bool,
    field: &'static str,
    expected: impl Into<String>,
    got: impl std::fmt::Display,
) -> Result<(), EnvError> {
    if ok {
        Ok(())
    } else {
        Err(EnvError::InvalidConfig {
            field,
            expected: expected.into(),
            got: got.to_string(),
        })
    }
}

/// Per-dimension box bounds of an observation or action space.
#[derive(Debug, Clone, PartialEq)]
pub struct Bounds {
    /// Lower bound of each dimension.
    pub lo: Vec<f32>,
    /// Upper bound of each dimension.
    pub hi: Vec<f32>,
}

/// Outcome of one step, without the observation (see [`Env::step_into`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// Reward of this transition: 1 on the step where success happens, else 0.
    pub reward: f32,
    /// The episode ended in an absorbing state: do not bootstrap past this step.
    pub terminated: bool,
    /// The episode hit `max_steps` without terminating: bootstrap, then reset.
    pub truncated: bool,
    /// The task has been solved in this episode (at or before this step).
    pub success: bool,
}

/// Outcome of one step: the Gymnasium five-tuple, with `success` as the info.
#[derive(Debug, Clone, PartialEq)]
pub struct StepResult {
    /// Observation after the step, `obs_dim` values.
    pub obs: Vec<f32>,
    /// Reward of this transition: 1 on the step where success happens, else 0.
    pub reward: f32,
    /// The episode ended in an absorbing state: do not bootstrap past this step.
    pub terminated: bool,
    /// The episode hit `max_steps` without terminating: bootstrap, then reset.
    pub truncated: bool,
    /// The task has been solved in this episode (at or before this step).
    pub success: bool,
}

/// A seeded, single-instance continuous-control task.
pub trait Env {
    /// Length of an observation vector.
    fn obs_dim(&self) -> usize;
    /// Length of an action vector.
    fn act_dim(&self) -> usize;
    /// Steps after which an episode is truncated.
    fn max_steps(&self) -> usize;
    /// Box bounds of every observation dimension.
    fn obs_bounds(&self) -> Bounds;
    /// Box bounds of every action dimension (actions outside are clipped).
    fn action_bounds(&self) -> Bounds;
    /// Starts a new episode that is a pure function of `seed`; returns the first observation.
    fn reset(&mut self, seed: u64) -> Vec<f32>;
    /// Advances one step, writing the next observation into `obs_out`; allocation-free.
    ///
    /// # Panics
    /// If `action.len() != act_dim()` or `obs_out.len() != obs_dim()`: callers
    /// validate shapes against the task's spec before stepping.
    fn step_into(&mut self, action: &[f32], obs_out: &mut [f32]) -> StepInfo;

    /// Advances one step and returns the five-tuple (allocates the observation).
    ///
    /// # Panics
    /// If `action.len() != act_dim()`.
    fn step(&mut self, action: &[f32]) -> StepResult {
        let mut obs = vec![0.0; self.obs_dim()];
        let info = self.step_into(action, &mut obs);
        StepResult {
            obs,
            reward: info.reward,
            terminated: info.terminated,
            truncated: info.truncated,
            success: info.success,
        }
    }
}

/// A scripted demonstrator that maps observations to actions.
pub trait Expert {
    /// Starts a new episode; the expert's choices and noise are a pure function of `seed`.
    fn reset(&mut self, seed: u64);
    /// Action for `obs` (already clipped to the task's action bounds).
    fn act(&mut self, obs: &[f32]) -> Vec<f32>;
}

/// Builds the task named `task` with its default configuration.
pub fn make_env(task: &str) -> Result<Box<dyn Env + Send>, EnvError> {
    match task {
        BUILTIN_TASK => Ok(Box::new(SlotInsert::new(SlotInsertConfig::default())?)),
        _ => Err(EnvError::UnknownTask {
            task: task.to_string(),
        }),
    }
}

/// Builds the scripted expert of `task` with Gaussian action noise of std `noise_std`.
pub fn make_expert(task: &str, noise_std: f32) -> Result<Box<dyn Expert + Send>, EnvError> {
    match task {
        BUILTIN_TASK => {
            let cfg = SlotInsertExpertConfig {
                noise_std,
                ..SlotInsertExpertConfig::default()
            };
            Ok(Box::new(SlotInsertExpert::new(
                &SlotInsertConfig::default(),
                cfg,
            )?))
        }
        _ => Err(EnvError::UnknownTask {
            task: task.to_string(),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn make_env_rejects_unknown_task_by_name() {
        let err = make_env("pusht").err().expect("unknown task must fail");
        assert!(err.to_string().contains("pusht"), "{err}");
        assert!(make_expert("pusht", 0.1).is_err());
    }

    #[test]
    fn make_expert_rejects_negative_noise() {
        let err = make_expert(BUILTIN_TASK, -0.1)
            .err()
            .expect("negative noise must fail");
        assert!(err.to_string().contains("noise_std"), "{err}");
    }

    #[test]
    fn builtin_bounds_match_dims() {
        let env = make_env(BUILTIN_TASK).expect("builtin exists");
        let (ob, ab) = (env.obs_bounds(), env.action_bounds());
        assert_eq!((ob.lo.len(), ob.hi.len()), (env.obs_dim(), env.obs_dim()));
        assert_eq!((ab.lo, ab.hi), (vec![-1.0; 2], vec![1.0; 2]));
        assert!(ob.lo.iter().zip(&ob.hi).all(|(l, h)| l < h));
    }
}
