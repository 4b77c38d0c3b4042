//! [`RemoteEnv`]: a client of the Gymnasium-compatible `dice.v1.Env` service, with every
//! reply checked against the env's spec.

use std::collections::HashMap;

use crate::client::{AuthChannel, Bearer, ConnectOptions};
use crate::error::{connect_channel, ClientError, Result};
use crate::pb;
use crate::pb::env_client::EnvClient;
use crate::tensor::{f32_tensor, to_f32};

/// Largest reply accepted from an env service (image observations can be large).
const MAX_ENV_MESSAGE_BYTES: usize = 256 << 20;

/// An env's spaces and limits, decoded from `EnvSpec`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EnvSpecInfo {
    /// Gymnasium id or task name.
    pub env_id: String,
    /// Observation dimension.
    pub obs_dim: usize,
    /// Action dimension.
    pub act_dim: usize,
    /// Time limit in steps (0: none known).
    pub max_episode_steps: u32,
    /// Lower action bounds, `[act_dim]` (empty when unbounded).
    pub action_low: Vec<f64>,
    /// Upper action bounds, `[act_dim]` (empty when unbounded).
    pub action_high: Vec<f64>,
}

impl EnvSpecInfo {
    /// `chunk` (`[steps * act_dim]`) with every action clipped to the action bounds (an
    /// unbounded spec leaves it as it is): what is executed is also what is pushed.
    pub fn clip_actions(&self, chunk: &[f32]) -> Vec<f32> {
        let a = self.act_dim.max(1);
        chunk
            .iter()
            .enumerate()
            .map(|(i, &x)| {
                let j = i % a;
                let lo = self
                    .action_low
                    .get(j)
                    .map_or(f32::NEG_INFINITY, |&l| l as f32);
                let hi = self.action_high.get(j).map_or(f32::INFINITY, |&h| h as f32);
                x.clamp(lo, hi)
            })
            .collect()
    }
}

/// What one `Step` call returned.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// Observation after each executed step, `n_executed` rows of `obs_dim`.
    pub observations: Vec<Vec<f32>>,
    /// Reward of each executed step.
    pub rewards: Vec<f32>,
    /// The episode ended in a terminal state at the last executed step.
    pub terminated: bool,
    /// The episode was cut (time limit) at the last executed step.
    pub truncated: bool,
    /// The task was solved at some executed step.
    pub success: bool,
    /// Numeric info of the last executed step.
    pub info: HashMap<String, f64>,
}

impl StepOutcome {
    /// Steps executed (fewer than sent when the episode ended early).
    pub fn executed(&self) -> usize {
        self.rewards.len()
    }

    /// The episode ended (terminated or truncated).
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// A remote environment: one simulator behind an Env service.
///
/// Cloning shares the connection, but an env is one instance: drive it from one task.
#[derive(Debug, Clone)]
pub struct RemoteEnv {
    inner: EnvClient<AuthChannel>,
    addr: String,
    spec: EnvSpecInfo,
}

/// One-dimensional shape `[d]` with `d >= 1` of `field`, as usize.
fn vector_dim(field: &str, spec: Option<&pb::TensorSpec>) -> Result<usize> {
    let spec =
        spec.ok_or_else(|| ClientError::bad_reply("GetSpec", format!("{field} is missing")))?;
    match spec.shape.as_slice() {
        [d] if *d >= 1 => Ok(*d as usize),
        s => Err(ClientError::bad_reply(
            "GetSpec",
            format!("{field}.shape: expected [dim] with dim >= 1, got {s:?}"),
        )),
    }
}

/// Decodes and checks an `EnvSpec`.
fn parse_spec(spec: pb::EnvSpec) -> Result<EnvSpecInfo> {
    let obs_dim = vector_dim("EnvSpec.observation", spec.observation.as_ref())?;
    let act_dim = vector_dim("EnvSpec.action", spec.action.as_ref())?;
    let action = spec.action.unwrap_or_default();
    for (name, bounds) in [("low", &action.low), ("high", &action.high)] {
        if !bounds.is_empty() && bounds.len() != act_dim {
            return Err(ClientError::bad_reply(
                "GetSpec",
                format!(
                    "EnvSpec.action.{name}: expected {act_dim} bounds, got {}",
                    bounds.len()
                ),
            ));
        }
    }
    Ok(EnvSpecInfo {
        env_id: spec.env_id,
        obs_dim,
        act_dim,
        max_episode_steps: spec.max_episode_steps,
        action_low: action.low,
        action_high: action.high,
    })
}

/// Decodes a `StepResponse` to `n` sent actions and checks it against `spec`.
fn parse_step(spec: &EnvSpecInfo, reply: pb::StepResponse, n: usize) -> Result<StepOutcome> {
    let o = spec.obs_dim;
    let obs_t = reply
        .observations
        .ok_or_else(|| ClientError::bad_reply("Step", "StepResponse.observations is missing"))?;
    let rew_t = reply
        .rewards
        .ok_or_else(|| ClientError::bad_reply("Step", "StepResponse.rewards is missing"))?;
    let rewards = to_f32(&rew_t).map_err(ClientError::tensor("StepResponse.rewards"))?;
    let k = rewards.len();
    if rew_t.shape.len() != 1 || k == 0 || k > n {
        return Err(ClientError::bad_reply(
            "Step",
            format!(
                "StepResponse.rewards: expected shape [1..={n}], got {:?}",
                rew_t.shape
            ),
        ));
    }
    let flat = to_f32(&obs_t).map_err(ClientError::tensor("StepResponse.observations"))?;
    if obs_t.shape != [k as i64, o as i64] {
        return Err(ClientError::bad_reply(
            "Step",
            format!(
                "StepResponse.observations: expected shape [{k}, {o}], got {:?}",
                obs_t.shape
            ),
        ));
    }
    let done = reply.terminated || reply.truncated;
    if k < n && !done {
        return Err(ClientError::bad_reply(
            "Step",
            format!("executed {k} of {n} actions but the episode did not end"),
        ));
    }
    Ok(StepOutcome {
        observations: flat.chunks_exact(o).map(<[f32]>::to_vec).collect(),
        rewards,
        terminated: reply.terminated,
        truncated: reply.truncated,
        success: reply.success,
        info: reply.info,
    })
}

impl RemoteEnv {
    /// Connects to the Env service at `addr` (`host:port` or a URI) and reads its spec.
    pub async fn connect(addr: &str) -> Result<Self> {
        Self::connect_with(addr, &ConnectOptions::default()).await
    }

    /// [`RemoteEnv::connect`] with a bearer token and/or TLS (`dice serve-env --config`,
    /// `dice_rl.serve_env(..., tokens=..., tls=...)`).
    pub async fn connect_with(addr: &str, opts: &ConnectOptions) -> Result<Self> {
        let channel = connect_channel(addr, opts.tls.as_ref()).await?;
        let mut inner = EnvClient::with_interceptor(channel, Bearer::new(opts.token.as_deref())?)
            .max_decoding_message_size(MAX_ENV_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_ENV_MESSAGE_BYTES);
        let spec = inner
            .get_spec(pb::GetSpecRequest {})
            .await
            .map_err(ClientError::rpc("GetSpec"))?
            .into_inner();
        Ok(Self {
            inner,
            addr: addr.to_string(),
            spec: parse_spec(spec)?,
        })
    }

    /// The address this env was connected with.
    pub fn addr(&self) -> &str {
        &self.addr
    }

    /// Spaces and limits, read at connect time.
    pub fn spec(&self) -> &EnvSpecInfo {
        &self.spec
    }

    /// Starts an episode (Gymnasium `reset(seed=...)`) and returns its first observation.
    pub async fn reset(&self, seed: Option<u64>) -> Result<Vec<f32>> {
        let r = self.inner.clone().reset(pb::ResetRequest { seed }).await;
        let reply = r.map_err(ClientError::rpc("Reset"))?.into_inner();
        let t = reply
            .obs
            .ok_or_else(|| ClientError::bad_reply("Reset", "ResetResponse.obs is missing"))?;
        let obs = to_f32(&t).map_err(ClientError::tensor("ResetResponse.obs"))?;
        if obs.len() != self.spec.obs_dim || t.shape.len() != 1 {
            return Err(ClientError::bad_reply(
                "Reset",
                format!(
                    "ResetResponse.obs: expected shape [{}], got {:?}",
                    self.spec.obs_dim, t.shape
                ),
            ));
        }
        Ok(obs)
    }

    /// Executes the first `n` actions of `actions` (`[n, act_dim]`, C order) in order; the env
    /// stops early when the episode ends.
    pub async fn step(&self, actions: &[f32], n: usize) -> Result<StepOutcome> {
        let a = self.spec.act_dim;
        if n == 0 || actions.len() < n * a {
            return Err(ClientError::InvalidInput(format!(
                "step: need n >= 1 actions of {a} values, got n = {n} and {} values",
                actions.len()
            )));
        }
        let req = pb::StepRequest {
            actions: Some(f32_tensor(&actions[..n * a], &[n as i64, a as i64])),
        };
        let r = self.inner.clone().step(req).await;
        let reply = r.map_err(ClientError::rpc("Step"))?.into_inner();
        parse_step(&self.spec, reply, n)
    }

    /// Releases the simulator (idempotent on the server).
    pub async fn close(&self) -> Result<()> {
        let r = self.inner.clone().close(pb::CloseRequest {}).await;
        r.map_err(ClientError::rpc("Close"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(obs: Vec<i64>, act: Vec<i64>, low: Vec<f64>) -> pb::EnvSpec {
        pb::EnvSpec {
            env_id: "builtin".into(),
            observation: Some(pb::TensorSpec {
                shape: obs,
                ..Default::default()
            }),
            action: Some(pb::TensorSpec {
                shape: act,
                low,
                ..Default::default()
            }),
            max_episode_steps: 60,
            text: Default::default(),
        }
    }

    #[test]
    fn spec_is_decoded() {
        let s = parse_spec(spec(vec![6], vec![2], vec![-1.0, -1.0])).unwrap();
        assert_eq!((s.obs_dim, s.act_dim, s.max_episode_steps), (6, 2, 60));
        assert_eq!(s.action_low, vec![-1.0, -1.0]);
    }

    #[test]
    fn actions_are_clipped_to_the_spec_bounds() {
        let mut s = parse_spec(spec(vec![6], vec![2], vec![-1.0, -0.5])).unwrap();
        s.action_high = vec![1.0, 0.5];
        let chunk = [-3.0, 0.2, 0.7, -0.9, 2.0, 0.6];
        assert_eq!(s.clip_actions(&chunk), vec![-1.0, 0.2, 0.7, -0.5, 1.0, 0.5]);
        let unbounded = parse_spec(spec(vec![6], vec![2], vec![])).unwrap();
        assert_eq!(unbounded.clip_actions(&chunk), chunk.to_vec());
    }

    fn step_reply(k: usize, o: usize, terminated: bool) -> pb::StepResponse {
        pb::StepResponse {
            observations: Some(f32_tensor(&vec![0.5; k * o], &[k as i64, o as i64])),
            rewards: Some(f32_tensor(&vec![0.0; k], &[k as i64])),
            terminated,
            ..Default::default()
        }
    }

    #[test]
    fn step_reply_rows_are_split() {
        let s = parse_spec(spec(vec![6], vec![2], vec![])).unwrap();
        let out = parse_step(&s, step_reply(2, 6, true), 4).unwrap();
        assert_eq!(out.executed(), 2);
        assert_eq!(out.observations.len(), 2);
        assert!(out.done());
    }

    #[test]
    fn misbehaving_step_replies_are_errors() {
        let s = parse_spec(spec(vec![6], vec![2], vec![])).unwrap();
        let err = parse_step(&s, step_reply(2, 6, false), 4).unwrap_err();
        assert!(err.to_string().contains("did not end"), "{err}");
        let err = parse_step(&s, step_reply(5, 6, false), 4).unwrap_err();
        assert!(err.to_string().contains("expected shape [1..=4]"), "{err}");
        let err = parse_step(&s, step_reply(2, 5, true), 4).unwrap_err();
        assert!(err.to_string().contains("expected shape [2, 6]"), "{err}");
    }

    #[test]
    fn malformed_specs_are_bad_replies() {
        let err = parse_spec(spec(vec![-1, 6], vec![2], vec![])).unwrap_err();
        assert!(
            err.to_string().contains("EnvSpec.observation.shape"),
            "{err}"
        );
        let err = parse_spec(spec(vec![6], vec![2], vec![0.0])).unwrap_err();
        assert!(
            err.to_string().contains("expected 2 bounds, got 1"),
            "{err}"
        );
    }
}
