//! The gRPC transport over the hosting layer (`crate::host`): the Agent and Env services,
//! request conversion and validation, admission, auth, settings, metrics, health and
//! reflection. Neither the engine nor the hosting layer sees tonic: handlers validate and
//! convert here, call the host, and its errors become status codes in [`status_of`].

pub mod agent;
pub mod auth;
pub mod convert;
pub mod env;
pub mod gate;
pub mod metrics;
#[cfg(test)]
mod recovery_tests;
pub mod reflection;
pub mod settings;
mod size_limit;

use crate::error::DiceError;
use crate::host::batcher::BatchLimits;
use crate::host::durable::FsyncPolicy;
use crate::host::handle::AgentHandle;
use crate::host::registry::{Registry, RegistryOptions};
use anyhow::Context;
use dice_proto::pb;
use settings::ServerSettings;
use std::borrow::Borrow;
use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::net::TcpListener;
use tonic::metadata::MetadataMap;
use tonic::transport::server::TcpIncoming;
use tonic::{Code, Status};

/// Default message size limit: large enough for a best-of-N reply with every candidate at
/// the paper's shapes for a few hundred states (tonic's own default is 4 MiB).
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 64 << 20;

/// Settings of `dice serve`.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Where checkpoints (`data_dir/checkpoints`) and durable agents (`data_dir/durable`)
    /// live.
    pub data_dir: PathBuf,
    /// Batching limits per agent.
    pub limits: BatchLimits,
    /// Compute device.
    pub device: tch::Device,
    /// Auth, TLS, limits, durability, shutdown (`--config`).
    pub settings: ServerSettings,
    /// Rebuild the durable agents found in `data_dir` before serving (`--resume`).
    pub resume: bool,
}

impl ServeOptions {
    /// Plain options: no auth, no TLS, default limits, durability off.
    pub fn new(data_dir: PathBuf, limits: BatchLimits, device: tch::Device) -> Self {
        Self {
            data_dir,
            limits,
            device,
            settings: ServerSettings::default(),
            resume: false,
        }
    }
}

/// Maps an engine error onto its gRPC status; the message keeps field, expected, actual,
/// and never a server filesystem path: files are named by their last component only (an
/// INTERNAL error is logged in full server-side).
pub fn status_of(e: impl Borrow<DiceError>) -> Status {
    let e = e.borrow();
    let code = match e {
        DiceError::InvalidArgument { .. } => Code::InvalidArgument,
        DiceError::FailedPrecondition(_) => Code::FailedPrecondition,
        DiceError::NotFound(_) => Code::NotFound,
        DiceError::AlreadyExists(_) => Code::AlreadyExists,
        DiceError::ResourceExhausted(_) => Code::ResourceExhausted,
        DiceError::DeadlineExceeded(_) => Code::DeadlineExceeded,
        DiceError::Unavailable(_) => Code::Unavailable,
        DiceError::Io { .. } | DiceError::Corrupt { .. } | DiceError::Torch(_) => Code::Internal,
        DiceError::Replay(_) | DiceError::Env(_) => Code::InvalidArgument,
    };
    if code == Code::Internal {
        tracing::error!("answering INTERNAL: {e}");
    }
    Status::new(code, without_paths(&e.to_string()))
}

/// `msg` with every absolute path (a word starting with `/` that holds another `/`)
/// replaced by its last component: `io error on /srv/data/x/manifest.json: ...` becomes
/// `io error on manifest.json: ...`.
pub fn without_paths(msg: &str) -> String {
    let is_end = |c: char| c.is_whitespace() || "\"'`),;]".contains(c);
    let mut out = String::with_capacity(msg.len());
    let mut rest = msg;
    while let Some(i) = rest.find('/') {
        let starts_word = rest[..i]
            .chars()
            .next_back()
            .is_none_or(|c| c.is_whitespace() || "\"'`(=[".contains(c));
        let len = rest[i..].find(is_end).unwrap_or(rest.len() - i);
        let word = &rest[i..i + len];
        out.push_str(&rest[..i]);
        if starts_word && word[1..].contains('/') {
            let word = word.trim_end_matches(['.', ':']);
            let tail = &rest[i + word.len()..i + len];
            out.push_str(word.rsplit('/').find(|c| !c.is_empty()).unwrap_or("/"));
            out.push_str(tail);
        } else {
            out.push_str(word);
        }
        rest = &rest[i + len..];
    }
    out.push_str(rest);
    out
}

/// How long before a client's deadline the service answers DEADLINE_EXCEEDED itself: the
/// transport's own `grpc-timeout` timer, started a little earlier, would otherwise cancel
/// the call with CANCELLED ("Timeout expired").
pub const DEADLINE_MARGIN: Duration = Duration::from_millis(2);

/// The deadline a client set with the `grpc-timeout` header (e.g. `250m`), if any, less
/// [`DEADLINE_MARGIN`].
pub fn deadline_of(meta: &MetadataMap) -> Option<Instant> {
    let v = meta.get("grpc-timeout")?.to_str().ok()?;
    let (num, unit) = v.split_at(v.len().checked_sub(1)?);
    let n: u64 = num.parse().ok()?;
    let d = match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    };
    Instant::now().checked_add(d.saturating_sub(DEADLINE_MARGIN))
}

/// The Stats RPC's view of an agent, from the engine's published view and the batcher's stats:
/// it never waits for a gradient step.
pub fn stats_of(handle: &AgentHandle) -> pb::AgentStats {
    let latency = |s: crate::host::stats::Summary| {
        Some(pb::Latency {
            count: s.count,
            p50_us: s.p50,
            p99_us: s.p99,
            mean_us: s.mean,
        })
    };
    let view = handle.view();
    let (losses, train_us) = {
        let record = handle.train_record.lock();
        (record.mean_losses(), record.step_us())
    };
    let mut out = pb::AgentStats {
        counters: Some(agent::counters(&view.counters)),
        demo_transitions: view.replay_sizes.0,
        online_transitions: view.replay_sizes.1,
        staged_steps: view.replay_sizes.2,
        pushed_steps: view.pushed_steps,
        duplicate_pushes: view.duplicate_pushes,
        losses,
        train_step_latency: latency(train_us),
        ..Default::default()
    };
    let act = handle
        .batcher
        .stats
        .lock()
        .unwrap_or_else(|e| e.into_inner());
    (out.q_mean, out.q_min, out.q_max) = act.q.mean_min_max();
    out.act_requests = act.requests;
    out.act_batches = act.batches;
    out.mean_batch_rows = act.rows as f64 / act.batches.max(1) as f64;
    out.max_batch_rows = act.max_rows;
    out.act_dropped = act.dropped;
    out.act_latency = latency(act.latency_us.summary());
    out.queue_latency = latency(act.queue_us.summary());
    out
}

/// Serves the Agent service, grpc.health.v1 and reflection on `listener` until
/// `shutdown` resolves, then drains: health turns NOT_SERVING, new calls get UNAVAILABLE,
/// in-flight calls finish (up to `shutdown.drain_timeout_s`), learners stop and durable
/// agents write a final snapshot. With `resume`, health is NOT_SERVING (and calls get
/// UNAVAILABLE) until every saved agent is rebuilt.
pub async fn serve_agents(
    listener: TcpListener,
    opts: ServeOptions,
    shutdown: impl Future<Output = ()> + Send,
) -> anyhow::Result<()> {
    serve_agents_with_metrics(listener, None, opts, shutdown).await
}

/// [`serve_agents`], plus Prometheus `/metrics` and the live dashboard on `metrics` (see
/// [`metrics`]) while the gRPC server runs.
pub async fn serve_agents_with_metrics(
    listener: TcpListener,
    metrics: Option<TcpListener>,
    opts: ServeOptions,
    shutdown: impl Future<Output = ()> + Send,
) -> anyhow::Result<()> {
    use pb::agent_server::AgentServer;
    use tonic_health::ServingStatus;
    let settings = opts.settings.clone();
    let auth = Arc::new(settings.auth().context("[auth] settings")?);
    let tls = settings.tls_config().context("[tls] settings")?;
    let registry = Arc::new(registry_for(&opts)?);
    let durability = registry.opts.durability.clone();
    let limit = settings.limits.max_message_bytes;
    let resume = opts.resume;
    let gate = gate::Gate::new();
    let svc = agent::AgentService::new(registry.clone(), Arc::new(opts), gate.clone());
    let (reporter, health) = tonic_health::server::health_reporter();
    let set_health = |status: ServingStatus| {
        let reporter = reporter.clone();
        async move {
            reporter.set_service_status("", status).await;
            reporter
                .set_service_status(
                    <AgentServer<agent::AgentService> as tonic::server::NamedService>::NAME,
                    status,
                )
                .await;
        }
    };
    // Without --resume there is nothing to load: serve from the first connection.
    if resume {
        set_health(ServingStatus::NotServing).await;
    } else {
        gate.open();
        set_health(ServingStatus::Serving).await;
    }
    let reflection = reflection_for("dice.v1.Agent")?;
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = tls {
        builder = builder.tls_config(tls).context("TLS configuration")?;
    }
    let rpc_metrics = metrics.is_some().then(metrics::RpcMetrics::default);
    let (http_stop, http_stopped) = tokio::sync::oneshot::channel::<()>();
    let http = metrics.map(|l| {
        tokio::spawn(metrics::serve_http(
            l,
            rpc_metrics.clone().unwrap_or_default(),
            registry.clone(),
            async {
                let _ = http_stopped.await;
            },
        ))
    });
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = builder
        // Outermost, so it sees the code the client gets (after auth and the size limit).
        .layer(metrics::RpcMetricsLayer::new(rpc_metrics))
        .layer(tower::util::MapResponseLayer::new(
            size_limit::size_limit_code,
        ))
        .layer(auth::AuthLayer::new(auth))
        .add_service(health)
        .add_service(reflection.v1())
        .add_service(reflection.v1alpha())
        .add_service(
            AgentServer::new(svc)
                .max_decoding_message_size(limit)
                .max_encoding_message_size(limit),
        )
        .serve_with_incoming_shutdown(incoming(listener), async {
            let _ = stop_rx.await;
        });
    let mut server = tokio::spawn(server);

    if resume {
        let reg = registry.clone();
        let recovered = tokio::task::spawn_blocking(move || reg.recover(&convert::apply_record))
            .await
            .context("recovery task")?
            .context("resuming the durable agents")?;
        // Printed whatever the log level: what came back, and any damage, by file.
        for r in &recovered {
            eprintln!("resumed {r}");
        }
        gate.open();
        set_health(ServingStatus::Serving).await;
    }
    let background = durability.map(|d| tokio::spawn(durability_loop(registry.clone(), d)));

    tokio::select! {
        _ = shutdown => {}
        res = &mut server => {
            res.context("server task")??;
            anyhow::bail!("the server stopped on its own");
        }
    }
    if let Some(bg) = background {
        bg.abort();
    }
    set_health(ServingStatus::NotServing).await;
    drain(
        &gate,
        &registry,
        Duration::from_secs(settings.shutdown.drain_timeout_s),
    )
    .await;
    let _ = stop_tx.send(());
    server.await.context("server task")??;
    let _ = http_stop.send(());
    if let Some(http) = http {
        http.await
            .context("metrics task")?
            .context("serving --metrics-addr")?;
    }
    Ok(())
}

/// The registry `opts` asks for; refuses to start durability over saved agents without
/// `resume` (they would be overwritten).
fn registry_for(opts: &ServeOptions) -> anyhow::Result<Registry> {
    let s = &opts.settings;
    let durability = (s.durability.enabled || opts.resume).then(|| s.durability.clone());
    if durability.is_some() && !opts.resume {
        let existing = crate::host::durable::agent_dirs(&opts.data_dir)?;
        anyhow::ensure!(
            existing.is_empty(),
            "{} already holds {} durable agent(s); continue them with `dice serve --resume {}` \
             or pick an empty --data-dir",
            opts.data_dir.join("durable").display(),
            existing.len(),
            opts.data_dir.display()
        );
    }
    let l = &s.limits;
    Ok(Registry::new(RegistryOptions {
        data_dir: opts.data_dir.clone(),
        device: opts.device,
        limits: opts.limits,
        quota: crate::host::quota::QuotaLimits {
            max_concurrent_requests: l.max_concurrent_requests,
            max_queued_rows: l.max_queued_rows,
            max_staged_steps: l.max_staged_steps,
        },
        max_agents: l.max_agents,
        durability,
    }))
}

/// Stops admitting work, waits up to `timeout` for in-flight calls, stops the learners
/// and writes a final snapshot of every durable agent that changed.
async fn drain(gate: &gate::Gate, registry: &Arc<Registry>, timeout: Duration) {
    tracing::info!(
        "shutting down: draining {} in-flight request(s)",
        gate.in_flight()
    );
    gate.begin_drain();
    if tokio::time::timeout(timeout, gate.drained()).await.is_err() {
        tracing::warn!(
            "{} request(s) still in flight after {timeout:?} (shutdown.drain_timeout_s); \
             stopping anyway",
            gate.in_flight()
        );
    }
    let reg = registry.clone();
    let done = tokio::task::spawn_blocking(move || {
        for h in reg.list() {
            h.stop();
            if let Err(e) = h.sync_journal() {
                tracing::error!(agent = %h.id, "log fsync failed: {e}");
            }
            match h.snapshot(true) {
                Ok(Some(dir)) => tracing::info!(agent = %h.id, "final snapshot {}", dir.display()),
                Ok(None) => {}
                Err(e) => tracing::error!(agent = %h.id, "final snapshot failed: {e}"),
            }
        }
    })
    .await;
    if done.is_err() {
        tracing::error!("the final snapshot task panicked");
    }
}

/// Flushes logs on the `interval` fsync policy and writes periodic snapshots.
async fn durability_loop(registry: Arc<Registry>, s: crate::host::durable::DurabilitySettings) {
    let tick = match s.fsync {
        FsyncPolicy::Interval => Duration::from_millis(s.fsync_interval_ms.clamp(1, 1000)),
        _ => Duration::from_secs(1),
    };
    let mut last_check = Instant::now();
    loop {
        tokio::time::sleep(tick).await;
        let check = last_check.elapsed() >= Duration::from_secs(1);
        if check {
            last_check = Instant::now();
        }
        let reg = registry.clone();
        let done = tokio::task::spawn_blocking(move || {
            for h in reg.list() {
                if let Err(e) = h.sync_journal() {
                    tracing::error!(agent = %h.id, "log fsync failed: {e}");
                }
                if check {
                    match h.snapshot_if_due() {
                        Ok(Some(dir)) => {
                            tracing::info!(agent = %h.id, "snapshot {}", dir.display())
                        }
                        Ok(None) => {}
                        Err(e) => tracing::error!(agent = %h.id, "snapshot failed: {e}"),
                    }
                }
            }
        })
        .await;
        if done.is_err() {
            tracing::error!("durability task panicked");
        }
    }
}

/// Serves a built-in task as the Env service on `listener` until `shutdown` resolves,
/// with the `[auth]` tokens (any valid one may call the Env service; health stays open)
/// and `[tls]` of `settings`.
pub async fn serve_env(
    listener: TcpListener,
    env: env::EnvService,
    settings: &ServerSettings,
    shutdown: impl Future<Output = ()> + Send,
) -> anyhow::Result<()> {
    use pb::env_server::EnvServer;
    let auth = Arc::new(settings.auth().context("[auth] settings")?);
    let tls = settings.tls_config().context("[tls] settings")?;
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_serving::<EnvServer<env::EnvService>>().await;
    let reflection = reflection_for("dice.v1.Env")?;
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = tls {
        builder = builder.tls_config(tls).context("TLS configuration")?;
    }
    builder
        .layer(auth::AuthLayer::new(auth))
        .add_service(health)
        .add_service(reflection.v1())
        .add_service(reflection.v1alpha())
        .add_service(EnvServer::new(env))
        .serve_with_incoming_shutdown(incoming(listener), shutdown)
        .await?;
    Ok(())
}

/// The accepted connections of `listener`, with Nagle's algorithm off: a reply (or an
/// HTTP/2 window update) held back until the client's delayed ACK cost some act calls
/// 40 ms on loopback. tonic's own `tcp_nodelay` applies only to the listeners it binds.
fn incoming(listener: tokio::net::TcpListener) -> TcpIncoming {
    TcpIncoming::from(listener).with_nodelay(Some(true))
}

/// Reflection (v1 and v1alpha) listing `service`, health and reflection itself.
fn reflection_for(service: &str) -> anyhow::Result<reflection::Reflection> {
    reflection::Reflection::new(
        &[
            service,
            "grpc.health.v1.Health",
            "grpc.reflection.v1.ServerReflection",
            "grpc.reflection.v1alpha.ServerReflection",
        ],
        &[
            pb::FILE_DESCRIPTOR_SET,
            tonic_health::pb::FILE_DESCRIPTOR_SET,
            tonic_reflection::pb::v1::FILE_DESCRIPTOR_SET,
            tonic_reflection::pb::v1alpha::FILE_DESCRIPTOR_SET,
        ],
    )
}

/// A future that resolves on SIGINT or SIGTERM. The handlers are installed by this call
/// (inside a runtime), so a signal that arrives before the server starts serving is not
/// lost to the default action.
pub fn shutdown_signal() -> std::io::Result<impl Future<Output = ()> + Send> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = signal(SignalKind::terminate())?;
        let mut int = signal(SignalKind::interrupt())?;
        Ok(async move {
            tokio::select! { _ = term.recv() => {}, _ = int.recv() => {} }
        })
    }
    #[cfg(not(unix))]
    {
        Ok(async {
            let _ = tokio::signal::ctrl_c().await;
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_messages_name_files_without_server_paths() {
        let e = DiceError::io(
            "/srv/dice/data/checkpoints/x/manifest.json",
            std::io::Error::from(std::io::ErrorKind::NotFound),
        );
        let s = status_of(e);
        assert_eq!(s.code(), Code::Internal);
        assert!(
            s.message().starts_with("io error on manifest.json: "),
            "{}",
            s.message()
        );
        assert!(!s.message().contains("/srv"), "{}", s.message());
        assert_eq!(
            without_paths("corrupt file (/a/b/critic.safetensors), expected 1/2 at /x"),
            "corrupt file (critic.safetensors), expected 1/2 at /x"
        );
        assert_eq!(
            without_paths("bad `/tmp/d/f.bin`; see /var/log/a/"),
            "bad `f.bin`; see a"
        );
        let dup = status_of(DiceError::AlreadyExists("agent_id: \"a\"".into()));
        assert_eq!(dup.code(), Code::AlreadyExists);
    }

    #[tokio::test]
    async fn accepted_connections_have_nagle_off() {
        use tokio_stream::StreamExt;
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let client = tokio::spawn(tokio::net::TcpStream::connect(addr));
        let mut accepted = incoming(listener);
        let stream = accepted
            .next()
            .await
            .expect("a connection")
            .expect("accepted");
        assert!(
            stream.nodelay().unwrap(),
            "TCP_NODELAY on the server's side"
        );
        let own = client.await.unwrap().unwrap();
        assert!(
            !own.nodelay().unwrap(),
            "a plain tokio socket has Nagle on: the test can fail"
        );
    }
}
