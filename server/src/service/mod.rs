//! The gRPC transport: the Agent and Env services, request validation, the dynamic
//! batcher, health and reflection. The engine never sees proto types: handlers convert
//! and validate here, and engine errors become status codes in [`status_of`].

pub mod agent;
pub mod batcher;
pub mod convert;
pub mod env;
pub mod handle;
mod learner;
pub mod registry;
pub mod stats;

use crate::error::DiceError;
use batcher::BatchLimits;
use dice_client::pb;
use handle::AgentHandle;
use registry::{Registry, RegistryOptions};
use std::borrow::Borrow;
use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::net::TcpListener;
use tokio_stream::wrappers::TcpListenerStream;
use tonic::metadata::MetadataMap;
use tonic::{Code, Status};

/// Default message size limit: large enough for a best-of-N reply with every candidate at
/// the paper's shapes for a few hundred states (tonic's own default is 4 MiB).
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 64 << 20;

/// Settings of `dice serve`.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Where checkpoints live (`data_dir/checkpoints`).
    pub data_dir: PathBuf,
    /// Largest message accepted and sent, bytes (advertised in `GetServerInfo`).
    pub max_message_bytes: usize,
    /// Batching limits per agent.
    pub limits: BatchLimits,
    /// Compute device.
    pub device: tch::Device,
}

/// Maps an engine error onto its gRPC status; the message keeps field, expected, actual.
pub fn status_of(e: impl Borrow<DiceError>) -> Status {
    let e = e.borrow();
    let code = match e {
        DiceError::InvalidArgument { .. } => Code::InvalidArgument,
        DiceError::FailedPrecondition(_) => Code::FailedPrecondition,
        DiceError::NotFound(_) => Code::NotFound,
        DiceError::ResourceExhausted(_) => Code::ResourceExhausted,
        DiceError::DeadlineExceeded(_) => Code::DeadlineExceeded,
        DiceError::Io { .. } | DiceError::Corrupt { .. } | DiceError::Torch(_) => Code::Internal,
        DiceError::Replay(_) | DiceError::Env(_) => Code::InvalidArgument,
    };
    Status::new(code, e.to_string())
}

/// The deadline a client set with the `grpc-timeout` header (e.g. `250m`), if any.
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
    Instant::now().checked_add(d)
}

/// The Stats RPC's view of an agent.
pub fn stats_of(handle: &AgentHandle) -> pb::AgentStats {
    let latency = |w: &stats::Window| {
        let s = w.summary();
        Some(pb::Latency {
            count: s.count,
            p50_us: s.p50,
            p99_us: s.p99,
            mean_us: s.mean,
        })
    };
    let mut out = {
        let eng = handle.engine();
        let mut losses = std::collections::HashMap::<String, f64>::new();
        for step in &eng.losses {
            for (k, v) in step {
                *losses.entry(k.to_string()).or_default() += v / eng.losses.len() as f64;
            }
        }
        let c = &eng.counters;
        pb::AgentStats {
            counters: Some(pb::Counters {
                grad_steps: c.grad_steps,
                actor_updates: c.actor_updates,
                env_steps: c.env_steps,
                episodes: c.episodes,
                policy_version: c.policy_version,
            }),
            demo_transitions: eng.replay_sizes.0,
            online_transitions: eng.replay_sizes.1,
            staged_steps: eng.replay_sizes.2,
            pushed_steps: eng.pushed_steps,
            duplicate_pushes: eng.duplicate_pushes,
            losses,
            train_step_latency: latency(&eng.train_us),
            ..Default::default()
        }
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
    out.act_latency = latency(&act.latency_us);
    out.queue_latency = latency(&act.queue_us);
    out
}

/// Serves the Agent service, grpc.health.v1 and reflection on `listener` until
/// `shutdown` resolves.
pub async fn serve_agents(
    listener: TcpListener,
    opts: ServeOptions,
    shutdown: impl Future<Output = ()> + Send,
) -> anyhow::Result<()> {
    use pb::agent_server::AgentServer;
    let registry = Arc::new(Registry::new(RegistryOptions {
        data_dir: opts.data_dir.clone(),
        device: opts.device,
        limits: opts.limits,
    }));
    let limit = opts.max_message_bytes;
    let svc = agent::AgentService::new(registry, Arc::new(opts));
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter
        .set_serving::<AgentServer<agent::AgentService>>()
        .await;
    tonic::transport::Server::builder()
        .layer(tower::util::MapResponseLayer::new(size_limit_code))
        .add_service(health)
        .add_service(reflection()?)
        .add_service(
            AgentServer::new(svc)
                .max_decoding_message_size(limit)
                .max_encoding_message_size(limit),
        )
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), shutdown)
        .await?;
    Ok(())
}

/// Serves a built-in task as the Env service on `listener` until `shutdown` resolves.
pub async fn serve_env(
    listener: TcpListener,
    task: &str,
    shutdown: impl Future<Output = ()> + Send,
) -> anyhow::Result<()> {
    use pb::env_server::EnvServer;
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_serving::<EnvServer<env::EnvService>>().await;
    tonic::transport::Server::builder()
        .add_service(health)
        .add_service(reflection()?)
        .add_service(EnvServer::new(env::EnvService::new(task)?))
        .serve_with_incoming_shutdown(TcpListenerStream::new(listener), shutdown)
        .await?;
    Ok(())
}

fn reflection() -> anyhow::Result<
    tonic_reflection::server::v1::ServerReflectionServer<
        impl tonic_reflection::server::v1::ServerReflection,
    >,
> {
    Ok(tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?)
}

/// tonic refuses an oversize message with OUT_OF_RANGE; gRPC's convention (and every
/// other gRPC implementation) is RESOURCE_EXHAUSTED, which is what clients check for.
fn size_limit_code<B>(mut resp: http::Response<B>) -> http::Response<B> {
    let h = resp.headers();
    let oversize = h.get("grpc-status").is_some_and(|v| v == "11")
        && h.get("grpc-message")
            .and_then(|m| m.to_str().ok())
            .is_some_and(|m| m.contains("length%20too%20large") || m.contains("length too large"));
    if oversize {
        resp.headers_mut()
            .insert("grpc-status", http::HeaderValue::from_static("8"));
    }
    resp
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
