//! The `dice.v1.Env` service over a built-in task (`dice serve-env --task builtin`), so
//! the training driver and the Python `RemoteEnv` can be exercised without a simulator.

use super::convert::{f32_rows, spec};
use super::status_of;
use crate::envs::{make_env, Env};
use dice_proto::pb::{self, env_server};
use dice_proto::tensor::f32_tensor;
use std::sync::Mutex;
use tonic::{Request, Response, Status};

/// One built-in environment instance behind the Env service.
pub struct EnvService {
    task: String,
    env: Mutex<Served>,
    /// Seed for resets that give none: continues from the last seeded one.
    next_seed: Mutex<u64>,
}

/// The simulator and whether an episode is running (Step needs one, as a Gymnasium env
/// under the passive checker does).
struct Served {
    env: Box<dyn Env + Send>,
    in_episode: bool,
}

impl EnvService {
    /// Serves a fresh instance of `task`.
    pub fn new(task: &str) -> crate::error::Result<Self> {
        Ok(Self {
            task: task.into(),
            env: Mutex::new(Served {
                env: make_env(task)?,
                in_episode: false,
            }),
            next_seed: Mutex::new(0),
        })
    }

    fn served(&self) -> std::sync::MutexGuard<'_, Served> {
        self.env.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[tonic::async_trait]
impl env_server::Env for EnvService {
    async fn get_spec(
        &self,
        _: Request<pb::GetSpecRequest>,
    ) -> Result<Response<pb::EnvSpec>, Status> {
        let served = self.served();
        let env = &served.env;
        let b = env.action_bounds();
        let mut action = spec("action", &[env.act_dim()], Some((&b.lo, &b.hi)));
        action.shape.remove(0);
        let mut observation = spec("observation", &[env.obs_dim()], None);
        observation.shape.remove(0);
        Ok(Response::new(pb::EnvSpec {
            env_id: self.task.clone(),
            observation: Some(observation),
            action: Some(action),
            max_episode_steps: env.max_steps() as u32,
            text: Default::default(),
        }))
    }

    async fn reset(
        &self,
        req: Request<pb::ResetRequest>,
    ) -> Result<Response<pb::ResetResponse>, Status> {
        let seed = {
            let mut next = self.next_seed.lock().unwrap_or_else(|e| e.into_inner());
            let seed = req.get_ref().seed.unwrap_or(*next);
            *next = seed.wrapping_add(1);
            seed
        };
        let mut served = self.served();
        let obs = served.env.reset(seed);
        served.in_episode = true;
        Ok(Response::new(pb::ResetResponse {
            obs: Some(f32_tensor(&obs, &[obs.len() as i64])),
            info: Default::default(),
        }))
    }

    async fn step(
        &self,
        req: Request<pb::StepRequest>,
    ) -> Result<Response<pb::StepResponse>, Status> {
        let mut served = self.served();
        let (n, actions) = f32_rows(
            "actions",
            req.get_ref().actions.as_ref(),
            &[served.env.act_dim()],
            true,
        )
        .map_err(status_of)?;
        if n == 0 {
            return Err(status_of(crate::error::DiceError::invalid(
                "actions.shape[0]",
                "at least one action",
                0,
            )));
        }
        if !served.in_episode {
            return Err(Status::failed_precondition(
                "Step: no episode is running (call Reset first; the last one ended or the env \
                 was closed)",
            ));
        }
        let Served { env, in_episode } = &mut *served;
        let (mut obs, mut rewards) = (Vec::new(), Vec::new());
        let mut reply = pb::StepResponse::default();
        for a in actions.chunks_exact(env.act_dim()) {
            let r = env.step(a);
            obs.extend_from_slice(&r.obs);
            rewards.push(r.reward);
            reply.success |= r.success;
            (reply.terminated, reply.truncated) = (r.terminated, r.truncated);
            if r.terminated || r.truncated {
                *in_episode = false;
                break;
            }
        }
        reply
            .info
            .insert("success".into(), reply.success as u8 as f64);
        let n = rewards.len() as i64;
        reply.observations = Some(f32_tensor(&obs, &[n, env.obs_dim() as i64]));
        reply.rewards = Some(f32_tensor(&rewards, &[n]));
        Ok(Response::new(reply))
    }

    async fn close(
        &self,
        _: Request<pb::CloseRequest>,
    ) -> Result<Response<pb::CloseResponse>, Status> {
        self.served().in_episode = false;
        Ok(Response::new(pb::CloseResponse {}))
    }
}
