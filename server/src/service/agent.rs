//! The `dice.v1.Agent` gRPC service. Each handler validates, converts, calls the engine
//! (on a blocking thread when it computes) and maps errors through `status_of`.

use super::convert::{self, f32_rows, spec, Dims};
use super::gate::{Gate, Work};
use super::{deadline_of, status_of, ServeOptions};
use crate::agent::act::{self, resolve_k, rollout_mode, ActMode, ActRequest, Latents};
use crate::agent::Counters;
use crate::config::{Config, PRESETS};
use crate::error::DiceError;
use crate::host::batcher::ActJob;
use crate::host::durable::demos_record;
use crate::host::handle::AgentHandle;
use crate::host::registry::{check_name, dir_bytes, AgentSource, Registry};
use dice_proto::pb::{self, agent_server};
use dice_proto::tensor::{f32_tensor, i64_tensor};
use futures::StreamExt;
use prost::Message;
use std::borrow::Cow;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

/// Most act messages of one `ActStream` in flight at once.
const STREAM_IN_FLIGHT: usize = 64;
/// Most gradient steps per `Train` call.
const MAX_TRAIN_STEPS: u32 = 10_000;

type Res<T> = Result<Response<T>, Status>;
type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

/// The agent service over a registry.
#[derive(Clone)]
pub struct AgentService {
    registry: Arc<Registry>,
    opts: Arc<ServeOptions>,
    gate: Arc<Gate>,
}

impl AgentService {
    /// A service over `registry`, admitting work through `gate`.
    pub fn new(registry: Arc<Registry>, opts: Arc<ServeOptions>, gate: Arc<Gate>) -> Self {
        Self {
            registry,
            opts,
            gate,
        }
    }

    /// Admits a request (UNAVAILABLE while loading or shutting down).
    fn admit(&self) -> Result<Work, Status> {
        self.gate.admit()
    }

    fn agent(&self, id: &str) -> Result<Arc<AgentHandle>, Status> {
        self.registry.get(id).map_err(status_of)
    }

    /// RESOURCE_EXHAUSTED past `limits.max_rows_per_request`.
    fn check_rows(&self, field: &str, rows: usize) -> Result<(), Status> {
        let max = self.opts.settings.limits.max_rows_per_request;
        if rows > max {
            return Err(Status::resource_exhausted(format!(
                "`{field}`: {rows} rows exceed limits.max_rows_per_request = {max}; split the request"
            )));
        }
        Ok(())
    }

    /// Validates one act message, queues it and waits for the batched reply. A stream
    /// message (`wait`) waits for room in the agent's quotas; a unary call is refused.
    async fn act_inner(
        &self,
        req: pb::ActRequest,
        deadline: Option<Instant>,
        wait: bool,
    ) -> Result<pb::ActResponse, Status> {
        let received = Instant::now();
        let handle = self.agent(&req.agent_id)?;
        handle.require_ready().map_err(status_of)?;
        let job = act_job(&handle.config(), &handle, &req, deadline).map_err(status_of)?;
        self.check_rows("obs", job.states)?;
        let _permit = if wait {
            handle.quota.acquire(job.states).await.map_err(status_of)?
        } else {
            handle.quota.try_acquire(job.states).map_err(status_of)?
        };
        let submitted = handle.batcher.submit(job);
        let reply = match deadline {
            // Answered here when the queue holds the request past its deadline; the batcher
            // then drops it unrun (its reply channel is closed).
            Some(d) => tokio::time::timeout_at(d.into(), submitted)
                .await
                .map_err(|_| Status::deadline_exceeded("act: the deadline passed in the queue"))?,
            None => submitted.await,
        }
        .map_err(|_| Status::unavailable("the act queue of this agent is gone (agent deleted)"))?;
        let (out, t) = reply.map_err(status_of)?;
        let cfg = handle.config();
        let (h, a) = (cfg.task.horizon as i64, cfg.task.act_dim as i64);
        let (s, k) = (out.states as i64, out.k as i64);
        let e = out
            .q_heads
            .as_ref()
            .map_or(0, |q| q.len() as i64 / (s * k).max(1));
        Ok(pb::ActResponse {
            request_id: req.request_id,
            chunks: Some(f32_tensor(&out.chunks, &[s, h, a])),
            q: Some(f32_tensor(&out.q, &[s])),
            chosen: Some(i64_tensor(&out.chosen, &[s])),
            candidates: out
                .candidates
                .as_ref()
                .map(|c| f32_tensor(c, &[s, k, h, a])),
            q_heads: out.q_heads.as_ref().map(|q| f32_tensor(q, &[e, s, k])),
            policy_version: out.policy_version,
            timings: Some(pb::ActTimings {
                queue_us: t.queue_us,
                compute_us: t.compute_us,
                total_us: received.elapsed().as_micros() as u64,
                batch_rows: t.batch_rows,
                batch_requests: t.batch_requests,
            }),
        })
    }
}

/// An act message checked against the agent's specs and limits, as a batcher job.
fn act_job(
    cfg: &Config,
    handle: &AgentHandle,
    req: &pb::ActRequest,
    deadline: Option<Instant>,
) -> crate::error::Result<ActJob> {
    let (o, h, a) = (cfg.task.obs_dim, cfg.task.horizon, cfg.task.act_dim);
    let (states, obs) = f32_rows("obs", req.obs.as_ref(), &[o], true)?;
    if states == 0 {
        return Err(DiceError::invalid("obs.shape[0]", "at least one state", 0));
    }
    let mode = match pb::ActMode::try_from(req.mode) {
        Ok(pb::ActMode::Unspecified) => rollout_mode(cfg, &handle.flags.counters()),
        Ok(pb::ActMode::PriorOnly) => ActMode::PriorOnly,
        Ok(pb::ActMode::Residual) => ActMode::Residual,
        Ok(pb::ActMode::BestOfN) => ActMode::BestOfN,
        Err(_) => {
            return Err(DiceError::invalid(
                "mode",
                "an ActMode value 0..=3",
                req.mode,
            ))
        }
    };
    // `k = 0` on the wire means the agent's default; the wire shapes of the latents and
    // base chunks are read with the resolved K.
    let k = resolve_k(cfg, mode, (req.k > 0).then_some(req.k as usize))?;
    let rows = |field: &str, t: &pb::Tensor| -> crate::error::Result<Cow<'static, [f32]>> {
        let (n, v) = f32_rows(field, Some(t), &[k, h, a], states == 1)?;
        convert::expect_rows(field, n, states)?;
        Ok(Cow::Owned(v))
    };
    // Base chunks without noise decode to empty latents, which `check_request` refuses by
    // name (the base chunks first, when the prior is server-side).
    let latents = match (&req.noise, &req.base_chunks) {
        (None, None) => None,
        (z, base) => {
            let base = base.as_ref().map(|b| rows("base_chunks", b)).transpose()?;
            let z = z
                .as_ref()
                .map_or(Ok(Cow::Owned(Vec::new())), |z| rows("noise", z))?;
            Some(Latents { z, base })
        }
    };
    let images = convert::images("images", req.images.as_ref(), &cfg.vision, states, true)?;
    let request = ActRequest {
        obs: Cow::Owned(obs),
        mode,
        k: Some(k),
        seed: req.seed,
        return_candidates: req.return_candidates,
        latents,
        images: images.into_iter().map(Cow::Owned).collect(),
    };
    // Every rule on the request (external prior <=> base chunks included) lives there.
    act::check_request(cfg, &request)?;
    Ok(ActJob {
        request,
        states,
        deadline,
    })
}

/// The wire form of an agent's counters.
pub(super) fn counters(c: &Counters) -> pb::Counters {
    pb::Counters {
        grad_steps: c.grad_steps,
        actor_updates: c.actor_updates,
        env_steps: c.env_steps,
        episodes: c.episodes,
        terminated_episodes: c.terminated_episodes,
        policy_version: c.policy_version,
        vector_steps: c.vector_steps,
    }
}

fn info(handle: &AgentHandle) -> pb::AgentInfo {
    let cfg = handle.config();
    let eng = handle.engine();
    let (o, h, a) = (cfg.task.obs_dim, cfg.task.horizon, cfg.task.act_dim);
    let bounds = eng
        .bounds
        .as_ref()
        .map(|(lo, hi)| (lo.repeat(h), hi.repeat(h)));
    pb::AgentInfo {
        agent_id: handle.id.clone(),
        config_toml: cfg.to_toml(),
        obs_spec: Some(spec("obs", &[o], None)),
        chunk_spec: Some(spec(
            "chunks",
            &[h, a],
            bounds.as_ref().map(|(l, u)| (l.as_slice(), u.as_slice())),
        )),
        prior_kind: format!("{:?}", cfg.prior.kind).to_lowercase(),
        counters: Some(counters(&eng.counters)),
        policy_version: eng.counters.policy_version,
        ready: handle.ready(),
        max_k: cfg.act.max_k as u32,
        default_k: cfg.act.k as u32,
        background_training: handle
            .flags
            .background
            .load(std::sync::atomic::Ordering::Acquire),
        pending_demos: eng.pending_demos.len() as u64,
        critic_heads: cfg.critic.ensemble_size as u32,
        image_specs: cfg
            .vision
            .cameras
            .iter()
            .map(|c| convert::image_spec(c, &cfg.vision))
            .collect(),
        prior_checkpoints: eng.prior_checkpoints.clone(),
    }
}

/// [`info`] off the async threads: it takes the engine lock, which a gradient step holds.
async fn info_of(handle: Arc<AgentHandle>) -> Res<pb::AgentInfo> {
    blocking(move || Ok(info(&handle))).await.map(Response::new)
}

/// Runs engine work off the async threads.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> crate::error::Result<T> + Send + 'static,
) -> Result<T, Status> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| Status::internal(format!("engine task failed: {e}")))?
        .map_err(status_of)
}

#[tonic::async_trait]
impl agent_server::Agent for AgentService {
    async fn get_server_info(&self, _: Request<pb::GetServerInfoRequest>) -> Res<pb::ServerInfo> {
        let _work = self.admit()?;
        Ok(Response::new(pb::ServerInfo {
            version: env!("CARGO_PKG_VERSION").into(),
            max_message_bytes: self.opts.settings.limits.max_message_bytes as u64,
            presets: PRESETS.iter().map(|(n, _)| n.to_string()).collect(),
            device: crate::device::name(self.registry.opts.device),
            max_batch_rows: self.opts.limits.max_rows as u32,
            max_wait_us: self.opts.limits.max_wait_us,
        }))
    }

    async fn create_agent(&self, req: Request<pb::CreateAgentRequest>) -> Res<pb::AgentInfo> {
        let _work = self.admit()?;
        let req = req.into_inner();
        let source = if req.checkpoint.is_empty() {
            let preset = if req.preset.is_empty() {
                "default"
            } else {
                &req.preset
            };
            AgentSource::Config(Box::new(
                Config::resolve(preset, &req.overrides).map_err(status_of)?,
            ))
        } else {
            AgentSource::Checkpoint(
                check_name("checkpoint", &req.checkpoint)
                    .map_err(status_of)?
                    .to_string(),
            )
        };
        let registry = self.registry.clone();
        let handle =
            blocking(move || registry.create(&req.agent_id, source, req.background_training))
                .await?;
        tracing::info!(agent = %handle.id, "created agent");
        info_of(handle).await
    }

    async fn list_agents(&self, _: Request<pb::ListAgentsRequest>) -> Res<pb::ListAgentsResponse> {
        let _work = self.admit()?;
        let handles = self.registry.list();
        let agents = blocking(move || Ok(handles.iter().map(|h| info(h)).collect())).await?;
        Ok(Response::new(pb::ListAgentsResponse { agents }))
    }

    async fn describe_agent(&self, req: Request<pb::AgentRef>) -> Res<pb::AgentInfo> {
        let _work = self.admit()?;
        info_of(self.agent(&req.get_ref().agent_id)?).await
    }

    async fn delete_agent(&self, req: Request<pb::AgentRef>) -> Res<pb::DeleteAgentResponse> {
        let _work = self.admit()?;
        let registry = self.registry.clone();
        let id = req.into_inner().agent_id;
        blocking(move || registry.delete(&id)).await?;
        Ok(Response::new(pb::DeleteAgentResponse {}))
    }

    async fn upload_demos(
        &self,
        req: Request<Streaming<pb::UploadDemosRequest>>,
    ) -> Res<pb::UploadDemosResponse> {
        let _work = self.admit()?;
        let mut stream = req.into_inner();
        let (mut handle, mut episodes): (Option<Arc<AgentHandle>>, Vec<_>) = (None, Vec::new());
        let mut raw = Vec::new();
        while let Some(msg) = stream.next().await {
            let msg = msg?;
            let field = format!("episodes[{}]", episodes.len());
            let h = match &handle {
                Some(h) if msg.agent_id.is_empty() || msg.agent_id == h.id => h.clone(),
                Some(h) => {
                    return Err(status_of(DiceError::invalid(
                        format!("{field}.agent_id"),
                        format!("{:?} or empty", h.id),
                        &msg.agent_id,
                    )))
                }
                None => self.agent(&msg.agent_id)?,
            };
            let cfg = h.config();
            episodes.push(
                convert::episode(&field, msg.episode.as_ref(), Dims::of(&cfg), &cfg.vision)
                    .map_err(status_of)?,
            );
            if h.durable() {
                raw.extend(msg.episode);
            }
            handle = Some(h);
        }
        let handle = handle
            .ok_or_else(|| status_of(DiceError::invalid("episodes", "at least one episode", 0)))?;
        let (n, steps) = (
            episodes.len() as u64,
            episodes.iter().map(|e| e.len() as u64).sum(),
        );
        let record = handle.durable().then(|| demos_record(&raw));
        let (pending, added) =
            blocking(move || handle.add_demos(episodes, record.as_deref())).await?;
        Ok(Response::new(pb::UploadDemosResponse {
            episodes: n,
            steps,
            pending_demos: pending,
            demo_transitions: added,
        }))
    }

    type PretrainStream = BoxStream<pb::PretrainProgress>;

    async fn pretrain(&self, req: Request<pb::PretrainRequest>) -> Res<Self::PretrainStream> {
        let work = self.admit()?;
        let req = req.into_inner();
        let handle = self.agent(&req.agent_id)?;
        let ckpt_dir = self.registry.pretrain_dir(&req.agent_id);
        let (tx, rx) = tokio::sync::mpsc::channel(64);
        tokio::task::spawn_blocking(move || {
            let _work = work;
            let mut last = pb::PretrainProgress::default();
            let mut on_tick = |t: &crate::prior::pretrain::PretrainTick| {
                last.step = t.step as u64;
                last.total = t.total as u64;
                last.train_loss = t.train_loss;
                last.val_loss = t.val_loss.unwrap_or(last.val_loss);
                let mut msg = last.clone();
                msg.val_loss = t.val_loss.unwrap_or(f64::NAN);
                // A full channel only delays a progress message; a closed one means the
                // client left, and pretraining still finishes.
                let _ = tx.try_send(Ok(msg));
            };
            // A trained agent is snapshotted at once: its log replays on top of it.
            let result = handle
                .pretrain(req.steps, Some(&ckpt_dir), &mut on_tick)
                .and_then(|r| handle.snapshot(false).map(|_| r));
            let done = result
                .map_err(status_of)
                .map(|(chosen, demo)| pb::PretrainProgress {
                    done: true,
                    chosen_step: chosen,
                    demo_transitions: demo,
                    checkpoint_steps: crate::agent::pretrain_checkpoint_steps(&ckpt_dir)
                        .into_iter()
                        .map(|s| s as u64)
                        .collect(),
                    ..last.clone()
                });
            let _ = tx.blocking_send(done);
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn act(&self, req: Request<pb::ActRequest>) -> Res<pb::ActResponse> {
        let _work = self.admit()?;
        let deadline = deadline_of(req.metadata());
        Ok(Response::new(
            self.act_inner(req.into_inner(), deadline, false).await?,
        ))
    }

    type ActStreamStream = BoxStream<pb::ActStreamResponse>;

    async fn act_stream(
        &self,
        req: Request<Streaming<pb::ActRequest>>,
    ) -> Res<Self::ActStreamStream> {
        let work = Arc::new(self.admit()?);
        let svc = self.clone();
        let gate = self.gate.clone();
        // On SIGTERM the stream stops reading new messages, answers those in flight, then
        // ends with UNAVAILABLE so the client reconnects elsewhere (or after the restart).
        let replies = req
            .into_inner()
            .take_until(self.gate.drain_signal())
            .map(move |msg| {
                let (svc, work) = (svc.clone(), work.clone());
                async move {
                    let _work = work;
                    let msg = msg?;
                    let request_id = msg.request_id.clone();
                    let result = Some(match svc.act_inner(msg, None, true).await {
                        Ok(r) => pb::act_stream_response::Result::Response(r),
                        Err(s) => pb::act_stream_response::Result::Error(pb::ActError {
                            code: s.code() as i32,
                            message: s.message().into(),
                        }),
                    });
                    Ok(pb::ActStreamResponse { request_id, result })
                }
            })
            .buffered(STREAM_IN_FLIGHT)
            .chain(
                futures::stream::once(async move {
                    gate.draining()
                        .then(|| Err(Status::unavailable("the server is shutting down")))
                })
                .filter_map(futures::future::ready),
            );
        Ok(Response::new(Box::pin(replies)))
    }

    async fn push_transitions(
        &self,
        req: Request<pb::PushTransitionsRequest>,
    ) -> Res<pb::PushTransitionsResponse> {
        let _work = self.admit()?;
        let req = req.into_inner();
        let handle = self.agent(&req.agent_id)?;
        let _permit = handle.quota.try_acquire(0).map_err(status_of)?;
        if req.session.is_empty() || req.session.len() > 128 {
            return Err(status_of(DiceError::invalid(
                "session",
                "1-128 characters",
                format!("{} characters", req.session.len()),
            )));
        }
        let cfg = handle.config();
        let steps = convert::pushed_steps(&req, Dims::of(&cfg), &cfg.vision).map_err(status_of)?;
        self.check_rows("obs", steps.len())?;
        let record = handle.durable().then(|| req.encode_to_vec());
        handle.wait_for_learner().await;
        let ack =
            blocking(move || handle.push(&req.session, req.seq_no, &steps, record.as_deref()))
                .await?;
        Ok(Response::new(pb::PushTransitionsResponse {
            accepted: ack.accepted,
            duplicate: ack.duplicate,
            committed: ack.committed,
            env_steps: ack.env_steps,
        }))
    }

    async fn train(&self, req: Request<pb::TrainRequest>) -> Res<pb::TrainResponse> {
        let _work = self.admit()?;
        let req = req.into_inner();
        let handle = self.agent(&req.agent_id)?;
        let _permit = handle.quota.try_acquire(0).map_err(status_of)?;
        if !(1..=MAX_TRAIN_STEPS).contains(&req.steps) {
            return Err(status_of(DiceError::invalid(
                "steps",
                format!("1..={MAX_TRAIN_STEPS}"),
                req.steps,
            )));
        }
        let out = blocking(move || handle.train(req.steps)).await?;
        Ok(Response::new(pb::TrainResponse {
            steps: req.steps,
            grad_steps: out.grad_steps,
            losses: out.losses.into_iter().collect(),
            policy_version: out.policy_version,
        }))
    }

    async fn set_background_training(
        &self,
        req: Request<pb::SetBackgroundTrainingRequest>,
    ) -> Res<pb::AgentInfo> {
        let _work = self.admit()?;
        let handle = self.agent(&req.get_ref().agent_id)?;
        let (h, enabled) = (handle.clone(), req.get_ref().enabled);
        // Turning it off waits for a gradient step in progress: a blocking thread.
        blocking(move || h.set_background(enabled)).await?;
        info_of(handle).await
    }

    async fn save_checkpoint(
        &self,
        req: Request<pb::SaveCheckpointRequest>,
    ) -> Res<pb::CheckpointInfo> {
        let _work = self.admit()?;
        let req = req.into_inner();
        let handle = self.agent(&req.agent_id)?;
        let registry = self.registry.clone();
        let name = req.name.clone();
        let dir = blocking(move || registry.save(&handle, &name)).await?;
        checkpoint_info(&dir).map(Response::new)
    }

    async fn load_checkpoint(&self, req: Request<pb::LoadCheckpointRequest>) -> Res<pb::AgentInfo> {
        let _work = self.admit()?;
        let req = req.into_inner();
        let handle = self.agent(&req.agent_id)?;
        let (registry, h) = (self.registry.clone(), handle.clone());
        blocking(move || registry.load(&h, &req.name)).await?;
        info_of(handle).await
    }

    async fn select_prior(&self, req: Request<pb::SelectPriorRequest>) -> Res<pb::AgentInfo> {
        let _work = self.admit()?;
        let req = req.into_inner();
        let handle = self.agent(&req.agent_id)?;
        let dir = self.registry.pretrain_dir(&req.agent_id);
        let h = handle.clone();
        // Snapshotted like a pretrained agent: a resumed server keeps the chosen prior.
        blocking(move || {
            h.select_prior(req.step, &dir)
                .and_then(|_| h.snapshot(false))
        })
        .await?;
        info_of(handle).await
    }

    async fn list_checkpoints(
        &self,
        _: Request<pb::ListCheckpointsRequest>,
    ) -> Res<pb::ListCheckpointsResponse> {
        let _work = self.admit()?;
        let checkpoints = self
            .registry
            .saved_checkpoints()
            .iter()
            .map(|dir| checkpoint_info(dir))
            .collect::<Result<_, _>>()?;
        Ok(Response::new(pb::ListCheckpointsResponse { checkpoints }))
    }

    async fn get_stats(&self, req: Request<pb::AgentRef>) -> Res<pb::AgentStats> {
        let _work = self.admit()?;
        let handle = self.agent(&req.get_ref().agent_id)?;
        blocking(move || Ok(super::stats_of(&handle)))
            .await
            .map(Response::new)
    }
}

fn checkpoint_info(dir: &std::path::Path) -> Result<pb::CheckpointInfo, Status> {
    let m = crate::agent::Agent::read_manifest(dir).map_err(status_of)?;
    Ok(pb::CheckpointInfo {
        name: dir
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default(),
        path: dir.display().to_string(),
        bytes: dir_bytes(dir),
        counters: Some(counters(&m.counters)),
        config_toml: m.config,
    })
}
