//! [`AgentClient`]: a typed async client of the `dice.v1.Agent` service.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use tokio::sync::Mutex;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

use crate::act::{parse_act, request_states, ActOutcome};
use crate::error::{connect_channel, ClientError, Result};
use crate::pb;
use crate::pb::agent_client::AgentClient as RawClient;
use crate::transitions::Transitions;

/// The push session of one client: `(session, seq_no)` makes pushes idempotent.
#[derive(Debug)]
struct PushSession {
    /// Session id sent with every push.
    id: String,
    /// Sequence number of the next push.
    next_seq: u64,
}

/// A session id unique across processes and clients: pid, time, a process-wide counter and
/// the std hasher's random keys.
fn new_session_id() -> String {
    use std::hash::{BuildHasher, Hasher};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(nanos);
    h.write_u32(std::process::id());
    h.write_u64(n);
    format!("rs-{}-{n}-{:016x}", std::process::id(), h.finish())
}

/// TLS settings of a client: the CA that signed the server's certificate and, for servers
/// that require client certificates, this client's own certificate and key (all PEM).
#[derive(Clone, Default)]
pub struct TlsOptions {
    /// PEM CA certificate(s) to trust; `None` trusts nothing extra (the connection fails
    /// unless the server's chain is otherwise trusted).
    pub ca_pem: Option<Vec<u8>>,
    /// PEM client certificate chain and private key.
    pub identity_pem: Option<(Vec<u8>, Vec<u8>)>,
    /// Name to verify the server certificate against (default: the address's host).
    pub domain: Option<String>,
}

impl std::fmt::Debug for TlsOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TlsOptions")
            .field("ca_pem", &self.ca_pem.as_ref().map(|c| c.len()))
            .field(
                "identity_pem",
                &self.identity_pem.as_ref().map(|_| "<redacted>"),
            )
            .field("domain", &self.domain)
            .finish()
    }
}

impl TlsOptions {
    /// TLS trusting the CA in the PEM file `ca`.
    pub fn with_ca_file(ca: impl AsRef<std::path::Path>) -> std::io::Result<Self> {
        Ok(Self {
            ca_pem: Some(std::fs::read(ca)?),
            ..Self::default()
        })
    }

    pub(crate) fn client_config(&self, host: &str) -> tonic::transport::ClientTlsConfig {
        use tonic::transport::{Certificate, ClientTlsConfig, Identity};
        let mut cfg = ClientTlsConfig::new().domain_name(self.domain.as_deref().unwrap_or(host));
        if let Some(ca) = &self.ca_pem {
            cfg = cfg.ca_certificate(Certificate::from_pem(ca));
        }
        if let Some((cert, key)) = &self.identity_pem {
            cfg = cfg.identity(Identity::from_pem(cert, key));
        }
        cfg
    }
}

/// How to reach a server: a bearer token for servers with auth on, TLS for servers with it.
#[derive(Clone, Default)]
pub struct ConnectOptions {
    /// Sent as `authorization: Bearer <token>` on every call.
    pub token: Option<String>,
    /// TLS; `None` connects in plaintext.
    pub tls: Option<TlsOptions>,
}

impl std::fmt::Debug for ConnectOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ConnectOptions")
            .field("token", &self.token.as_ref().map(|_| "<redacted>"))
            .field("tls", &self.tls)
            .finish()
    }
}

/// Adds the bearer token to every call.
#[derive(Clone)]
pub struct Bearer(Option<MetadataValue<Ascii>>);

impl std::fmt::Debug for Bearer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() {
            "Bearer(<redacted>)"
        } else {
            "Bearer(none)"
        })
    }
}

impl Bearer {
    /// The interceptor for `token` (`None`: adds nothing).
    pub fn new(token: Option<&str>) -> Result<Self> {
        token
            .map(|t| {
                let mut v: MetadataValue<Ascii> =
                    format!("Bearer {t}")
                        .parse()
                        .map_err(|_| ClientError::InvalidAddress {
                            addr: "token".into(),
                            reason: "a bearer token must be printable ASCII".into(),
                        })?;
                v.set_sensitive(true);
                Ok(v)
            })
            .transpose()
            .map(Self)
    }
}

impl tonic::service::Interceptor for Bearer {
    fn call(
        &mut self,
        mut req: tonic::Request<()>,
    ) -> std::result::Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// The channel every call goes through: the connection plus the bearer token.
pub type AuthChannel = InterceptedService<Channel, Bearer>;

/// A typed async client of the Agent service.
///
/// Cloning is cheap and shares the connection (HTTP/2 multiplexes concurrent calls), so many
/// tasks can act through one client. Each clone has its own push session, so clones push
/// concurrently without ordering constraints between them; pushes through one clone are
/// serialised so their sequence numbers reach the server in order.
///
/// ```no_run
/// # async fn demo() -> Result<(), dice_client::ClientError> {
/// let client = dice_client::AgentClient::connect("127.0.0.1:50051").await?;
/// println!("server {} on {}", client.server_info().version, client.server_info().device);
/// # Ok(()) }
/// ```
#[derive(Debug)]
pub struct AgentClient {
    inner: RawClient<AuthChannel>,
    info: pb::ServerInfo,
    session: Arc<Mutex<PushSession>>,
}

impl Clone for AgentClient {
    fn clone(&self) -> Self {
        Self {
            inner: self.inner.clone(),
            info: self.info.clone(),
            session: Arc::new(Mutex::new(PushSession {
                id: new_session_id(),
                next_seq: 0,
            })),
        }
    }
}

/// Converts the server's advertised limit; 0 (unknown) keeps tonic's 4 MiB default.
fn message_limit(max_message_bytes: u64) -> Option<usize> {
    (max_message_bytes > 0).then(|| usize::try_from(max_message_bytes).unwrap_or(usize::MAX))
}

impl AgentClient {
    /// Connects to `addr` (`host:port` or `http://host:port`), reads `GetServerInfo` and raises
    /// the message size limits to the server's `max_message_bytes`.
    pub async fn connect(addr: &str) -> Result<Self> {
        Self::connect_with(addr, &ConnectOptions::default()).await
    }

    /// [`AgentClient::connect`] with a bearer token and/or TLS.
    pub async fn connect_with(addr: &str, opts: &ConnectOptions) -> Result<Self> {
        let channel = connect_channel(addr, opts.tls.as_ref()).await?;
        let mut inner = RawClient::with_interceptor(channel, Bearer::new(opts.token.as_deref())?);
        let info = inner
            .get_server_info(pb::GetServerInfoRequest {})
            .await
            .map_err(ClientError::rpc("GetServerInfo"))?
            .into_inner();
        if let Some(limit) = message_limit(info.max_message_bytes) {
            inner = inner
                .max_decoding_message_size(limit)
                .max_encoding_message_size(limit);
        }
        Ok(Self {
            inner,
            info,
            session: Arc::new(Mutex::new(PushSession {
                id: new_session_id(),
                next_seq: 0,
            })),
        })
    }

    /// The server's `GetServerInfo` reply, read at connect time.
    pub fn server_info(&self) -> &pb::ServerInfo {
        &self.info
    }

    /// The generated client on the same channel, for calls this wrapper does not cover
    /// (e.g. `ActStream`).
    pub fn raw(&self) -> RawClient<AuthChannel> {
        self.inner.clone()
    }

    /// Creates an agent from a preset and overrides, or from a checkpoint.
    pub async fn create_agent(&self, req: pb::CreateAgentRequest) -> Result<pb::AgentInfo> {
        let r = self.inner.clone().create_agent(req).await;
        Ok(r.map_err(ClientError::rpc("CreateAgent"))?.into_inner())
    }

    /// Specs, config, counters and policy version of one agent.
    pub async fn describe(&self, agent_id: &str) -> Result<pb::AgentInfo> {
        let r = self.inner.clone().describe_agent(agent_ref(agent_id)).await;
        Ok(r.map_err(ClientError::rpc("DescribeAgent"))?.into_inner())
    }

    /// Every agent on the server.
    pub async fn list_agents(&self) -> Result<Vec<pb::AgentInfo>> {
        let r = self
            .inner
            .clone()
            .list_agents(pb::ListAgentsRequest {})
            .await;
        Ok(r.map_err(ClientError::rpc("ListAgents"))?
            .into_inner()
            .agents)
    }

    /// Removes an agent (its checkpoints stay on disk).
    pub async fn delete(&self, agent_id: &str) -> Result<()> {
        let r = self.inner.clone().delete_agent(agent_ref(agent_id)).await;
        r.map_err(ClientError::rpc("DeleteAgent"))?;
        Ok(())
    }

    /// Uploads demonstration episodes in one client stream; the server stores all or none.
    pub async fn upload_demos(
        &self,
        agent_id: &str,
        episodes: Vec<pb::Episode>,
    ) -> Result<pb::UploadDemosResponse> {
        if episodes.is_empty() {
            return Err(ClientError::InvalidInput(
                "upload_demos: no episodes".into(),
            ));
        }
        let agent_id = agent_id.to_string();
        // The agent id goes in the first message only, as agent.proto allows.
        let stream = tokio_stream::iter(episodes.into_iter().enumerate().map(move |(i, e)| {
            pb::UploadDemosRequest {
                agent_id: if i == 0 {
                    agent_id.clone()
                } else {
                    String::new()
                },
                episode: Some(e),
            }
        }));
        let r = self.inner.clone().upload_demos(stream).await;
        Ok(r.map_err(ClientError::rpc("UploadDemos"))?.into_inner())
    }

    /// Pretrains the prior for `steps` gradient steps (0: the config's `pretrain.steps`),
    /// calling `on_progress` for every message; returns the final (`done`) message.
    pub async fn pretrain(
        &self,
        agent_id: &str,
        steps: u64,
        mut on_progress: impl FnMut(&pb::PretrainProgress),
    ) -> Result<pb::PretrainProgress> {
        let req = pb::PretrainRequest {
            agent_id: agent_id.to_string(),
            steps,
        };
        let r = self.inner.clone().pretrain(req).await;
        let mut stream = r.map_err(ClientError::rpc("Pretrain"))?.into_inner();
        let mut last: Option<pb::PretrainProgress> = None;
        while let Some(msg) = stream
            .message()
            .await
            .map_err(ClientError::rpc("Pretrain"))?
        {
            if last.as_ref().is_some_and(|m| m.done) {
                return Err(ClientError::bad_reply(
                    "Pretrain",
                    format!("progress message after the `done` one (step {})", msg.step),
                ));
            }
            on_progress(&msg);
            last = Some(msg);
        }
        match last {
            Some(m) if m.done => Ok(m),
            Some(m) => Err(ClientError::bad_reply(
                "Pretrain",
                format!("stream ended at step {}/{} without `done`", m.step, m.total),
            )),
            None => Err(ClientError::bad_reply("Pretrain", "empty progress stream")),
        }
    }

    /// Chooses one chunk per observation row and checks the reply's shapes.
    pub async fn act(&self, req: pb::ActRequest) -> Result<ActOutcome> {
        let states = request_states(&req)?;
        let r = self.inner.clone().act(req).await;
        parse_act(r.map_err(ClientError::rpc("Act"))?.into_inner(), states)
    }

    /// Pushes `steps` under this client's session and the next sequence number. A push that
    /// fails with `UNAVAILABLE` is retried once with the same sequence number (the server
    /// acknowledges a repeat as a duplicate, so nothing is stored twice). The sequence number
    /// advances only when the server acknowledges the push, so after an error retrying the
    /// same steps is safe.
    pub async fn push(
        &self,
        agent_id: &str,
        steps: &Transitions,
    ) -> Result<pb::PushTransitionsResponse> {
        steps.validate()?;
        let mut session = self.session.lock().await;
        let req = steps.to_request(agent_id, &session.id, session.next_seq);
        let reply = match self.push_request(req.clone()).await {
            Err(e) if e.code() == Some(tonic::Code::Unavailable) => {
                tracing::warn!(error = %e, seq_no = req.seq_no, "push unavailable, retrying once");
                self.push_request(req).await
            }
            other => other,
        }?;
        session.next_seq += 1;
        Ok(reply)
    }

    /// This client's push session id and the sequence number its next push will use.
    pub async fn push_session(&self) -> (String, u64) {
        let s = self.session.lock().await;
        (s.id.clone(), s.next_seq)
    }

    /// Sends a `PushTransitionsRequest` as it is (own session and sequence number).
    pub async fn push_request(
        &self,
        req: pb::PushTransitionsRequest,
    ) -> Result<pb::PushTransitionsResponse> {
        let r = self.inner.clone().push_transitions(req).await;
        Ok(r.map_err(ClientError::rpc("PushTransitions"))?.into_inner())
    }

    /// Runs `steps` gradient steps now (1 ..= 10000) and returns their mean losses.
    pub async fn train(&self, agent_id: &str, steps: u32) -> Result<pb::TrainResponse> {
        let req = pb::TrainRequest {
            agent_id: agent_id.to_string(),
            steps,
        };
        let r = self.inner.clone().train(req).await;
        Ok(r.map_err(ClientError::rpc("Train"))?.into_inner())
    }

    /// Turns the background learner on or off.
    pub async fn set_background_training(
        &self,
        agent_id: &str,
        enabled: bool,
    ) -> Result<pb::AgentInfo> {
        let req = pb::SetBackgroundTrainingRequest {
            agent_id: agent_id.to_string(),
            enabled,
        };
        let r = self.inner.clone().set_background_training(req).await;
        Ok(r.map_err(ClientError::rpc("SetBackgroundTraining"))?
            .into_inner())
    }

    /// Saves the agent under `name` (replacing a checkpoint of that name).
    pub async fn save_checkpoint(&self, agent_id: &str, name: &str) -> Result<pb::CheckpointInfo> {
        let req = pb::SaveCheckpointRequest {
            agent_id: agent_id.to_string(),
            name: name.to_string(),
        };
        let r = self.inner.clone().save_checkpoint(req).await;
        Ok(r.map_err(ClientError::rpc("SaveCheckpoint"))?.into_inner())
    }

    /// Replaces the agent's state with the checkpoint `name`; the replaced state's push
    /// sessions, prior checkpoints and pending demos go with it (`LoadCheckpoint`).
    pub async fn load_checkpoint(&self, agent_id: &str, name: &str) -> Result<pb::AgentInfo> {
        let req = pb::LoadCheckpointRequest {
            agent_id: agent_id.to_string(),
            name: name.to_string(),
        };
        let r = self.inner.clone().load_checkpoint(req).await;
        Ok(r.map_err(ClientError::rpc("LoadCheckpoint"))?.into_inner())
    }

    /// Makes the EMA weights of pretraining checkpoint `step` (one of the final
    /// [`pb::PretrainProgress::checkpoint_steps`]) the agent's frozen prior.
    pub async fn select_prior(&self, agent_id: &str, step: u64) -> Result<pb::AgentInfo> {
        let req = pb::SelectPriorRequest {
            agent_id: agent_id.to_string(),
            step,
        };
        let r = self.inner.clone().select_prior(req).await;
        Ok(r.map_err(ClientError::rpc("SelectPrior"))?.into_inner())
    }

    /// Checkpoints in the server's data directory.
    pub async fn list_checkpoints(&self) -> Result<Vec<pb::CheckpointInfo>> {
        let r = self
            .inner
            .clone()
            .list_checkpoints(pb::ListCheckpointsRequest {})
            .await;
        Ok(r.map_err(ClientError::rpc("ListCheckpoints"))?
            .into_inner()
            .checkpoints)
    }

    /// Replay sizes, counters, losses, Q statistics, batching and latencies of an agent.
    pub async fn stats(&self, agent_id: &str) -> Result<pb::AgentStats> {
        let r = self.inner.clone().get_stats(agent_ref(agent_id)).await;
        Ok(r.map_err(ClientError::rpc("GetStats"))?.into_inner())
    }
}

/// `AgentRef` for `agent_id`.
fn agent_ref(agent_id: &str) -> pb::AgentRef {
    pb::AgentRef {
        agent_id: agent_id.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn session_ids_are_unique() {
        let a = new_session_id();
        let b = new_session_id();
        assert_ne!(a, b);
        assert!(a.starts_with("rs-"));
    }

    #[test]
    fn zero_limit_keeps_default() {
        assert_eq!(message_limit(0), None);
        assert_eq!(message_limit(64 << 20), Some(64 << 20));
    }
}
