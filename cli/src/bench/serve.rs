//! `dice bench serve`: act throughput and latency over loopback gRPC for 1, 8 and 64
//! concurrent simulated clients, with dynamic batching on and off, against one agent;
//! plus the in-process act time of the same agent for the 1-client comparison.

use anyhow::{Context, Result};
use dice_client::{act_request, pb, AgentClient};
use dice_server::agent::act::{ActMode, ActRequest};
use dice_server::agent::Agent;
use dice_server::error::DiceError;
use dice_server::host::batcher::BatchLimits;
use dice_server::host::stats::Window;
use dice_server::service::{serve_agents, ServeOptions};
use serde::Serialize;
use std::path::Path;
use std::time::{Duration, Instant};

/// Settings of one benchmark run.
#[derive(Debug, Clone)]
pub struct ServeBenchOptions {
    /// Config preset of the agent.
    pub preset: String,
    /// Concurrent clients per case.
    pub clients: Vec<usize>,
    /// Candidates per state (best-of-N).
    pub k: u32,
    /// Timed seconds per case (after a short warm-up).
    pub seconds: f64,
    /// Batching limits of the "on" cases.
    pub limits: BatchLimits,
}

/// One (clients, batching) case.
#[derive(Debug, Clone, Serialize)]
pub struct ServeCase {
    /// Concurrent clients.
    pub clients: usize,
    /// Dynamic batching on.
    pub batching: bool,
    /// Act replies (one state each) per second.
    pub actions_per_s: f64,
    /// Median round trip, ms.
    pub p50_ms: f64,
    /// 99th-percentile round trip, ms.
    pub p99_ms: f64,
    /// Mean requests per forward pass.
    pub mean_batch_requests: f64,
}

/// The whole benchmark.
#[derive(Debug, Clone, Serialize)]
pub struct ServeBenchReport {
    /// Preset.
    pub preset: String,
    /// Candidates per state.
    pub k: u32,
    /// Every case.
    pub cases: Vec<ServeCase>,
    /// Median in-process `Agent::act` time for one state, ms.
    pub inprocess_act_ms: f64,
    /// 1-client round trip (batching on) over the in-process time.
    pub roundtrip_over_inprocess_1: f64,
    /// Throughput at the largest client count, batching on over off.
    pub batching_speedup: f64,
    /// Largest client count.
    pub max_clients: usize,
}

/// Runs every case; `data_dir` holds the shared checkpoint.
pub async fn bench_serve(
    opts: &ServeBenchOptions,
    data_dir: &Path,
    device: tch::Device,
) -> Result<ServeBenchReport> {
    let on = start(data_dir, opts.limits, device).await?;
    let off = start(
        data_dir,
        BatchLimits {
            max_rows: 1,
            max_wait_us: 0,
        },
        device,
    )
    .await?;
    let client = AgentClient::connect(&on).await?;
    let (id, obs_dim, _) = builtin_agent(&client, &opts.preset, &[], false, 0).await?;
    client.save_checkpoint(&id, "bench-serve").await?;
    let off_client = AgentClient::connect(&off).await?;
    let off_id = off_client
        .create_agent(pb::CreateAgentRequest {
            checkpoint: "bench-serve".into(),
            ..Default::default()
        })
        .await?
        .agent_id;
    let inprocess_act_ms = inprocess_ms(&data_dir.join("checkpoints/bench-serve"), device, opts.k)?;
    let mut cases = Vec::new();
    for &n in &opts.clients {
        for (batching, addr, agent) in [(true, &on, &id), (false, &off, &off_id)] {
            let case = run_case(addr, agent, obs_dim, n, opts, batching).await?;
            tracing::info!(?case, "case done");
            cases.push(case);
        }
    }
    let max_clients = opts.clients.iter().copied().max().unwrap_or(1);
    let rate = |b: bool| {
        cases
            .iter()
            .find(|c| c.clients == max_clients && c.batching == b)
            .map_or(0.0, |c| c.actions_per_s)
    };
    let one = cases
        .iter()
        .find(|c| c.clients == 1 && c.batching)
        .map_or(f64::NAN, |c| c.p50_ms);
    Ok(ServeBenchReport {
        preset: opts.preset.clone(),
        k: opts.k,
        batching_speedup: rate(true) / rate(false).max(1e-9),
        roundtrip_over_inprocess_1: one / inprocess_act_ms,
        inprocess_act_ms,
        max_clients,
        cases,
    })
}

async fn start(data_dir: &Path, limits: BatchLimits, device: tch::Device) -> Result<String> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?.to_string();
    let opts = ServeOptions::new(data_dir.to_path_buf(), limits, device);
    tokio::spawn(serve_agents(listener, opts, std::future::pending()));
    Ok(addr)
}

/// A `preset` agent on the built-in task, pretrained on 10 expert demos (briefly: the
/// timings of the serving and load benchmarks do not depend on the weights' quality).
/// Returns its id, observation size and action size.
pub(crate) async fn builtin_agent(
    client: &AgentClient,
    preset: &str,
    extra: &[String],
    background_training: bool,
    seed: u64,
) -> Result<(String, usize, usize)> {
    let demos = dice_server::envs::collect_demos("builtin", 10, 0.5, seed, true)?;
    let (o, a) = (demos[0].obs_dim, demos[0].act_dim);
    let mut overrides = vec![
        format!("task.obs_dim={o}"),
        format!("task.act_dim={a}"),
        "pretrain.steps=50".into(),
    ];
    overrides.extend_from_slice(extra);
    let info = client
        .create_agent(pb::CreateAgentRequest {
            preset: preset.into(),
            overrides,
            background_training,
            ..Default::default()
        })
        .await?;
    let eps = demos
        .iter()
        .map(|d| dice_client::demos::episode(&d.obs, &d.actions, &d.rewards, d.terminated, o, a))
        .collect();
    client.upload_demos(&info.agent_id, eps).await?;
    client.pretrain(&info.agent_id, 0, |_| {}).await?;
    Ok((info.agent_id, o, a))
}

fn inprocess_ms(dir: &Path, device: tch::Device, k: u32) -> Result<f64> {
    let mut agent = Agent::load(dir, device).context("loading the bench checkpoint")?;
    let obs = vec![0.1f32; agent.cfg.task.obs_dim];
    let mut w = Window::default();
    for i in 0..60 {
        let t0 = Instant::now();
        agent.act(&ActRequest {
            obs: obs.as_slice().into(),
            mode: ActMode::BestOfN,
            k: Some(k as usize),
            seed: Some(i),
            return_candidates: false,
            latents: None,
            images: vec![],
        })?;
        if i >= 10 {
            w.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(w.summary().p50)
}

async fn run_case(
    addr: &str,
    agent: &str,
    obs_dim: usize,
    clients: usize,
    opts: &ServeBenchOptions,
    batching: bool,
) -> Result<ServeCase> {
    let warm = Duration::from_millis(500);
    let timed = Duration::from_secs_f64(opts.seconds);
    let start = Instant::now();
    let mut tasks = Vec::new();
    for c in 0..clients {
        let client = AgentClient::connect(addr).await?;
        let (agent, k) = (agent.to_string(), opts.k);
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let obs: Vec<f32> = (0..obs_dim)
                .map(|j| ((c * 7 + j) as f32).sin() * 0.5)
                .collect();
            let mut i = 0u64;
            while start.elapsed() < warm + timed {
                let mut req = act_request(&agent, &obs, obs_dim, pb::ActMode::BestOfN, Some(i));
                req.k = k;
                let t0 = Instant::now();
                client.act(req).await?;
                if t0 > start + warm {
                    lat.push(t0.elapsed().as_secs_f64() * 1e3);
                }
                i += 1;
            }
            Ok::<_, dice_client::ClientError>(lat)
        }));
    }
    let before = AgentClient::connect(addr).await?.stats(agent).await?;
    let mut w = Window::default();
    let mut n = 0usize;
    for t in tasks {
        for l in t
            .await
            .map_err(|e| DiceError::FailedPrecondition(e.to_string()))??
        {
            w.push(l);
            n += 1;
        }
    }
    let after = AgentClient::connect(addr).await?.stats(agent).await?;
    let s = w.summary();
    let batches = after.act_batches.saturating_sub(before.act_batches).max(1);
    Ok(ServeCase {
        clients,
        batching,
        actions_per_s: n as f64 / opts.seconds,
        p50_ms: s.p50,
        p99_ms: s.p99,
        mean_batch_requests: after.act_requests.saturating_sub(before.act_requests) as f64
            / batches as f64,
    })
}
