//! Environment steps collected for `PushTransitions`.

use crate::error::{ClientError, Result};
use crate::pb;
use crate::tensor::{bool_tensor, f32_tensor, i64_tensor};

/// N environment steps, possibly from several environments, in the column layout of
/// `PushTransitionsRequest`. Steps of one environment must be in time order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Transitions {
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Environment of each step, `[N]`.
    pub env_ids: Vec<i64>,
    /// Observation before each step, `[N, obs_dim]`.
    pub obs: Vec<f32>,
    /// Executed action, `[N, act_dim]`.
    pub actions: Vec<f32>,
    /// Reward, `[N]`.
    pub rewards: Vec<f32>,
    /// Terminal state reached, `[N]`.
    pub terminated: Vec<bool>,
    /// Episode cut by a time limit, `[N]`.
    pub truncated: Vec<bool>,
    /// Observation after each step, `[N, obs_dim]`.
    pub next_obs: Vec<f32>,
}

impl Transitions {
    /// No steps yet, for the given dimensions.
    pub fn new(obs_dim: usize, act_dim: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            ..Default::default()
        }
    }

    /// Appends one step. Lengths are checked by [`Transitions::validate`] (and by `push`).
    #[allow(clippy::too_many_arguments)]
    pub fn push_step(
        &mut self,
        env_id: i64,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        terminated: bool,
        truncated: bool,
        next_obs: &[f32],
    ) {
        self.env_ids.push(env_id);
        self.obs.extend_from_slice(obs);
        self.actions.extend_from_slice(action);
        self.rewards.push(reward);
        self.terminated.push(terminated);
        self.truncated.push(truncated);
        self.next_obs.extend_from_slice(next_obs);
    }

    /// Steps held.
    pub fn len(&self) -> usize {
        self.rewards.len()
    }

    /// No steps held.
    pub fn is_empty(&self) -> bool {
        self.rewards.is_empty()
    }

    /// Checks that every column holds N rows of the right width.
    pub fn validate(&self) -> Result<()> {
        let n = self.len();
        let cols = [
            ("env_ids", self.env_ids.len(), n),
            ("obs", self.obs.len(), n * self.obs_dim),
            ("actions", self.actions.len(), n * self.act_dim),
            ("terminated", self.terminated.len(), n),
            ("truncated", self.truncated.len(), n),
            ("next_obs", self.next_obs.len(), n * self.obs_dim),
        ];
        for (name, got, want) in cols {
            if got != want {
                return Err(ClientError::InvalidInput(format!(
                    "transitions.{name}: expected {want} values for {n} steps, got {got}"
                )));
            }
        }
        Ok(())
    }

    /// The request for `(session, seq_no)`; call [`Transitions::validate`] first.
    pub fn to_request(
        &self,
        agent_id: &str,
        session: &str,
        seq_no: u64,
    ) -> pb::PushTransitionsRequest {
        let n = self.len() as i64;
        let (o, a) = (self.obs_dim as i64, self.act_dim as i64);
        pb::PushTransitionsRequest {
            agent_id: agent_id.to_string(),
            session: session.to_string(),
            seq_no,
            env_ids: Some(i64_tensor(&self.env_ids, &[n])),
            obs: Some(f32_tensor(&self.obs, &[n, o])),
            actions: Some(f32_tensor(&self.actions, &[n, a])),
            rewards: Some(f32_tensor(&self.rewards, &[n])),
            terminated: Some(bool_tensor(&self.terminated, &[n])),
            truncated: Some(bool_tensor(&self.truncated, &[n])),
            next_obs: Some(f32_tensor(&self.next_obs, &[n, o])),
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tensor::to_bool;

    #[test]
    fn steps_become_columns() {
        let mut t = Transitions::new(2, 1);
        t.push_step(0, &[1.0, 2.0], &[0.5], 0.0, false, false, &[3.0, 4.0]);
        t.push_step(0, &[3.0, 4.0], &[0.5], 1.0, true, false, &[5.0, 6.0]);
        t.validate().unwrap();
        let req = t.to_request("a", "s", 9);
        assert_eq!(req.obs.as_ref().unwrap().shape, vec![2, 2]);
        assert_eq!(req.seq_no, 9);
        assert_eq!(
            to_bool(req.terminated.as_ref().unwrap()).unwrap(),
            vec![false, true]
        );
    }

    #[test]
    fn ragged_columns_are_refused() {
        let mut t = Transitions::new(2, 1);
        t.push_step(0, &[1.0], &[0.5], 0.0, false, false, &[3.0, 4.0]);
        let err = t.validate().unwrap_err().to_string();
        assert!(err.contains("transitions.obs: expected 2 values"), "{err}");
    }
}
