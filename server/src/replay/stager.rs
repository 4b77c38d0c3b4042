//! Per-environment episode staging: steps are held until their episode ends, because the
//! overlapping chunk transitions and MC returns need the whole episode (docs/ALGORITHM.md "Data").

use std::collections::HashMap;

use super::{check_finite, check_len, check_proposals, Episode, ReplayConfig, ReplayError};

/// One environment step as it comes from a vector env (Gymnasium five-tuple plus `obs`).
#[derive(Debug, Clone, Copy)]
pub struct Step<'a> {
    /// Observation the action was taken in, `[obs_dim]`.
    pub obs: &'a [f32],
    /// Executed action, `[act_dim]`.
    pub action: &'a [f32],
    /// Step reward.
    pub reward: f32,
    /// The episode ended by termination/success.
    pub terminated: bool,
    /// The episode ended by time-out/truncation.
    pub truncated: bool,
    /// Observation after the step (the final observation when the episode ends), `[obs_dim]`.
    pub next_obs: &'a [f32],
    /// Prior proposals for `obs`, `[M * P]`; required iff `M > 0`.
    pub proposals: Option<&'a [f32]>,
    /// Prior proposals for `next_obs`; required iff `M > 0` and this step ends the episode,
    /// otherwise ignored (but still length-checked when given).
    pub next_proposals: Option<&'a [f32]>,
}

/// Steps of one open episode.
#[derive(Debug, Default)]
pub(super) struct Staged {
    pub(super) obs: Vec<f32>,
    pub(super) actions: Vec<f32>,
    pub(super) rewards: Vec<f32>,
    pub(super) proposals: Vec<f32>,
}

/// Appends the per-step fields of an already validated `step`.
fn append(staged: &mut Staged, step: &Step<'_>) {
    staged.obs.extend_from_slice(step.obs);
    staged.actions.extend_from_slice(step.action);
    staged.rewards.push(step.reward);
    if let Some(p) = step.proposals {
        staged.proposals.extend_from_slice(p);
    }
}

/// Stages steps per environment id and returns each episode once it ends.
#[derive(Debug)]
pub struct EpisodeStager {
    pub(super) cfg: ReplayConfig,
    pub(super) open: HashMap<u64, Staged>,
}

impl EpisodeStager {
    /// Empty stager for the shapes in `cfg`.
    pub fn new(cfg: &ReplayConfig) -> Result<Self, ReplayError> {
        cfg.validate()?;
        Ok(Self {
            cfg: cfg.clone(),
            open: HashMap::new(),
        })
    }

    /// Appends one step without proposals; see [`EpisodeStager::push`].
    // The positional form mirrors a Gymnasium `step` five-tuple plus the env id and obs.
    #[allow(clippy::too_many_arguments)]
    pub fn push_step(
        &mut self,
        env_id: u64,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        terminated: bool,
        truncated: bool,
        next_obs: &[f32],
    ) -> Result<Option<Episode>, ReplayError> {
        let step = Step {
            obs,
            action,
            reward,
            terminated,
            truncated,
            next_obs,
            proposals: None,
            next_proposals: None,
        };
        self.push(env_id, &step)
    }

    /// Validates and appends one step of environment `env_id`. When the step is terminated or
    /// truncated, the finished episode is removed from staging and returned. A malformed step
    /// returns an error and leaves the stager unchanged.
    pub fn push(&mut self, env_id: u64, step: &Step<'_>) -> Result<Option<Episode>, ReplayError> {
        let ends = step.terminated || step.truncated;
        self.validate(step, ends)?;
        if !ends {
            append(self.open.entry(env_id).or_default(), step);
            return Ok(None);
        }
        let mut staged = self.open.remove(&env_id).unwrap_or_default();
        append(&mut staged, step);
        staged.obs.extend_from_slice(step.next_obs);
        let proposals = step.next_proposals.map(|p| {
            staged.proposals.extend_from_slice(p);
            staged.proposals
        });
        Ok(Some(Episode {
            obs: staged.obs,
            actions: staged.actions,
            rewards: staged.rewards,
            terminated: step.terminated,
            proposals,
            images: vec![],
        }))
    }

    /// Checks one step without storing it; all checks happen before any mutation, so a
    /// bad step changes nothing.
    pub fn validate(&self, step: &Step<'_>, ends: bool) -> Result<(), ReplayError> {
        let cfg = &self.cfg;
        check_len("step.obs", cfg.obs_dim, step.obs.len())?;
        check_len("step.action", cfg.act_dim, step.action.len())?;
        check_len("step.next_obs", cfg.obs_dim, step.next_obs.len())?;
        check_finite("step.obs", step.obs)?;
        check_finite("step.action", step.action)?;
        check_finite("step.reward", std::slice::from_ref(&step.reward))?;
        check_finite("step.next_obs", step.next_obs)?;
        let (m, width) = (cfg.proposals, cfg.proposal_width());
        check_proposals("step.proposals", step.proposals, m, width)?;
        match step.next_proposals {
            Some(_) => check_proposals("step.next_proposals", step.next_proposals, m, width),
            None if ends => check_proposals("step.next_proposals", None, m, width),
            None => Ok(()),
        }
    }

    /// Drops the open episode of `env_id` (e.g. after an env reset or error); returns how many
    /// steps were dropped.
    pub fn discard(&mut self, env_id: u64) -> usize {
        self.open.remove(&env_id).map_or(0, |s| s.rewards.len())
    }

    /// Steps held across all open episodes.
    pub fn staged_steps(&self) -> usize {
        self.open.values().map(|s| s.rewards.len()).sum()
    }

    /// Number of environments with an open (unfinished) episode.
    pub fn open_episodes(&self) -> usize {
        self.open.len()
    }

    /// Steps staged so far for `env_id` (0 if it has no open episode).
    pub fn episode_len(&self, env_id: u64) -> usize {
        self.open.get(&env_id).map_or(0, |s| s.rewards.len())
    }
}
