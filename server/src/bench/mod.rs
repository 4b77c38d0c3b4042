//! `dice bench learner` and `dice bench env`: learner step and acting latency at the
//! paper's shapes, and env throughput. Prints one JSON object per config;
//! `bench/learner.sh` compares the numbers with PyTorch references measured in the same
//! run. The service benchmarks (`dice bench serve`, `dice bench load`) live in the CLI
//! crate, which has the client.

use crate::agent::act::{ActMode, ActRequest};
use crate::agent::normalize::Normalizer;
use crate::agent::{Agent, Nets};
use crate::config::{positive, Config, VisionConfig};
use crate::error::{DiceError, Result};
use crate::replay::ChunkTransitions;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

/// One benchmark configuration of the learner.
#[derive(Debug, Clone, Copy)]
pub struct LearnerCase {
    /// Name (`cpu-small`, `cpu-ens`, `paper`).
    pub name: &'static str,
    /// Actor and critic width (3 hidden layers).
    pub hidden: usize,
    /// Critic heads.
    pub heads: usize,
}

/// The configs of issue #2: B=256, K=16/4, the authors' Can state prior (8.6M, 10 steps).
pub const CASES: [LearnerCase; 3] = [
    LearnerCase {
        name: "cpu-small",
        hidden: 256,
        heads: 2,
    },
    LearnerCase {
        name: "cpu-ens",
        hidden: 256,
        heads: 10,
    },
    LearnerCase {
        name: "paper",
        hidden: 1024,
        heads: 10,
    },
];

/// Result of one learner case.
#[derive(Debug, Clone, Serialize)]
pub struct LearnerBench {
    /// Case name.
    pub config: String,
    /// Width.
    pub hidden: usize,
    /// Heads.
    pub ensemble: usize,
    /// Prior parameters.
    pub prior_params: i64,
    /// Median gradient-step time, fresh prior samples (ms).
    pub step_ms_median: f64,
    /// `1000 / step_ms_median`.
    pub steps_per_s: f64,
    /// Median time of the one prior call inside a fresh step (ms).
    pub prior_ms_median: f64,
    /// Share of the step spent in the prior.
    pub prior_share: f64,
    /// Median step time with the proposal cache (ms).
    pub cached_step_ms_median: f64,
    /// `1000 / cached_step_ms_median`.
    pub cached_steps_per_s: f64,
    /// Median step time with fresh samples from a bf16 prior (ms).
    pub bf16_step_ms_median: f64,
    /// `1000 / bf16_step_ms_median`.
    pub bf16_steps_per_s: f64,
    /// Best-of-16 for one state (ms, median).
    pub act_ms_1: f64,
    /// Best-of-16 for 64 states (ms, median).
    pub act_ms_64: f64,
    /// Best-of-16 for one state with the bf16 prior (ms, median).
    pub bf16_act_ms_1: f64,
    /// Best-of-16 for 64 states with the bf16 prior (ms, median).
    pub bf16_act_ms_64: f64,
    /// Median step time with the proposal cache and `learner.precision = "bf16"` (ms).
    pub cached_bf16_step_ms_median: f64,
    /// `cached_step_ms_median / cached_bf16_step_ms_median`: the same engine and inputs
    /// in f32 and in bf16 (0 when this machine has no native bf16 and both ran f32).
    pub bf16_vs_f32: f64,
    /// Best-of-16 for one state, everything in bf16 (prior, actor, critic; ms, median).
    pub best_of_16_1_ms: f64,
    /// Best-of-16 for 64 states, everything in bf16 (ms, median).
    pub best_of_16_64_ms: f64,
    /// Publishing the actor and critic to an f32 acting snapshot (copy out, copy in; ms).
    pub publish_f32_ms: f64,
    /// The same to a bf16 acting snapshot (bf16 weights both ways; ms).
    pub publish_bf16_ms: f64,
    /// Matmul GFLOP of one cached step (no prior ODE).
    pub cached_step_gflop: f64,
    /// Achieved GFLOP/s of the cached bf16 step.
    pub bf16_step_gflops: f64,
    /// This machine's bf16 GEMM GFLOP/s (1024^3 matmul, median).
    pub bf16_gemm_gflops: f64,
    /// Estimated GFLOP per fresh step (matmuls only).
    pub step_gflop: f64,
    /// Achieved GFLOP/s of the fresh step.
    pub step_gflops: f64,
    /// This machine's sgemm GFLOP/s (1024^3 matmul, median).
    pub sgemm_gflops: f64,
    /// Intra-op threads.
    pub threads: i32,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// Median milliseconds of `f` over `reps` runs after one warm-up.
fn time_ms(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut t = Vec::with_capacity(reps);
    for _ in 0..reps {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(t))
}

/// sgemm throughput of this machine in GFLOP/s.
pub fn sgemm_gflops() -> Result<f64> {
    gemm_gflops(Kind::Float)
}

/// 1024^3 matmul throughput in `kind` (GFLOP/s, median of 10).
pub fn gemm_gflops(kind: Kind) -> Result<f64> {
    let a = Tensor::randn([1024, 1024], (kind, Device::Cpu));
    let b = Tensor::randn([1024, 1024], (kind, Device::Cpu));
    let ms = time_ms(10, || {
        let _ = a.matmul(&b);
        Ok(())
    })?;
    Ok(2.0 * 1024f64.powi(3) / (ms * 1e-3) / 1e9)
}

/// The bench agent config for a case (Can shapes), optionally with the proposal cache;
/// `precision` is the prior's, `learner` the actor's and critics' (learning and acting).
pub fn case_config(
    case: LearnerCase,
    cache: usize,
    precision: &str,
    learner: &str,
) -> Result<Config> {
    let ov = vec![
        "task.obs_dim=23".to_string(),
        "task.act_dim=7".into(),
        "task.horizon=4".into(),
        format!("actor.hidden=[{0}, {0}, {0}]", case.hidden),
        format!("critic.hidden=[{0}, {0}, {0}]", case.hidden),
        format!("critic.ensemble_size={}", case.heads),
        "learner.batch_size=256".into(),
        "learner.k_actor=16".into(),
        "learner.k_target=4".into(),
        "learner.filter_warmup_env_steps=0".into(),
        "replay.capacity=20000".into(),
        format!("replay.proposal_cache={cache}"),
        format!("prior.precision=\"{precision}\""),
        format!("learner.precision=\"{learner}\""),
        format!("act.precision=\"{learner}\""),
    ];
    Config::resolve("default", &ov)
}

/// An agent with random weights and `n` random transitions in each buffer (cached
/// proposals are random too: the bench times the step, not the cache fill).
fn bench_agent(cfg: Config, n: usize) -> Result<Agent> {
    let (o, c, m) = (cfg.task.obs_dim, cfg.chunk_dim(), cfg.replay.proposal_cache);
    let mut agent = Agent::new(
        cfg.clone(),
        Device::Cpu,
        Normalizer::identity(o, cfg.task.act_dim),
    )?;
    // A zero-initialised output layer would make the prior trivially cheap to reason about
    // but not to compute; randomise it so the numbers match a trained prior.
    tch::no_grad(|| {
        for (name, mut t) in agent.nets.prior_vs.variables() {
            if name.contains("out.") {
                let _ = t.normal_(0.0, 0.02);
            }
        }
    });
    agent.finalize_prior();
    let mut rng = StdRng::seed_from_u64(0);
    let mut u = |len: usize| {
        (0..len)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect::<Vec<f32>>()
    };
    let tr = ChunkTransitions {
        len: n,
        obs: u(n * o),
        actions: u(n * c),
        chunk_reward: u(n),
        nstep_return: u(n),
        discount: vec![0.97; n],
        next_obs: u(n * o),
        mc_return: u(n),
        proposals: (m > 0).then(|| u(n * m * 2 * c)),
        next_proposals: (m > 0).then(|| u(n * m * 2 * c)),
    };
    agent.replay.demo.insert(&tr)?;
    agent.replay.online.insert(&tr)?;
    agent.counters.env_steps = 100_000;
    Ok(agent)
}

/// Median time to publish `agent`'s acting weights into an acting snapshot of its
/// `act.precision` (what the background learner does after its steps; ms).
fn publish_ms(agent: &Agent) -> Result<f64> {
    let compute = crate::device::runs_precision(agent.cfg.act.precision, agent.device);
    let mut snap = Nets::for_acting(&agent.cfg, agent.device, compute)?;
    time_ms(10, || {
        snap.load_acting_weights(&agent.acting_weights(false))
    })
}

/// Runs one learner case: `steps` timed gradient steps each way, acting latencies.
pub fn bench_learner_case(case: LearnerCase, steps: usize) -> Result<LearnerBench> {
    let cfg = case_config(case, 0, "f32", "f32")?;
    let mut agent = bench_agent(cfg.clone(), 2048)?;
    let prior_params = crate::nets::num_params(&agent.nets.prior_vs);
    let step_ms = time_ms(steps, || agent.train_step().map(|_| ()))?;
    let (b, c, o) = (256i64, cfg.chunk_dim() as i64, cfg.task.obs_dim as i64);
    let rows = b * (16 + 4);
    let states = Tensor::randn([rows, o], (Kind::Float, Device::Cpu));
    let z = Tensor::randn([rows, c], (Kind::Float, Device::Cpu));
    let prior_ms = time_ms(steps, || agent.nets.prior.sample(&states, &z).map(|_| ()))?;
    let obs1: Vec<f32> = vec![0.1; 23];
    let obs64: Vec<f32> = vec![0.1; 23 * 64];
    let act = |agent: &mut Agent, obs: &[f32]| {
        let req = ActRequest {
            obs: obs.into(),
            mode: ActMode::BestOfN,
            k: Some(16),
            seed: None,
            return_candidates: false,
            latents: None,
            images: vec![],
        };
        agent.act(&req).map(|_| ())
    };
    let act_ms_1 = time_ms(20, || act(&mut agent, &obs1))?;
    let act_ms_64 = time_ms(10, || act(&mut agent, &obs64))?;
    let mut cached = bench_agent(case_config(case, 32, "f32", "f32")?, 2048)?;
    let cached_ms = time_ms(steps, || cached.train_step().map(|_| ()))?;
    let publish_f32_ms = publish_ms(&cached)?;
    drop(cached);
    let mut cached_bf16 = bench_agent(case_config(case, 32, "f32", "bf16")?, 2048)?;
    let native = cached_bf16.nets.bf16();
    let cached_bf16_ms = time_ms(steps, || cached_bf16.train_step().map(|_| ()))?;
    drop(cached_bf16);
    let mut bf16 = bench_agent(case_config(case, 0, "bf16", "f32")?, 2048)?;
    let bf16_ms = time_ms(steps, || bf16.train_step().map(|_| ()))?;
    let bf16_act_ms_1 = time_ms(20, || act(&mut bf16, &obs1))?;
    let bf16_act_ms_64 = time_ms(10, || act(&mut bf16, &obs64))?;
    drop(bf16);
    let mut all_bf16 = bench_agent(case_config(case, 0, "bf16", "bf16")?, 256)?;
    let best_of_16_1_ms = time_ms(20, || act(&mut all_bf16, &obs1))?;
    let best_of_16_64_ms = time_ms(10, || act(&mut all_bf16, &obs64))?;
    let publish_bf16_ms = publish_ms(&all_bf16)?;
    let gflop = step_gflop(&cfg, prior_params);
    let cached_gflop = step_gflop(&cfg, 0);
    Ok(LearnerBench {
        config: case.name.into(),
        hidden: case.hidden,
        ensemble: case.heads,
        prior_params,
        step_ms_median: step_ms,
        steps_per_s: 1e3 / step_ms,
        prior_ms_median: prior_ms,
        prior_share: prior_ms / step_ms,
        cached_step_ms_median: cached_ms,
        cached_steps_per_s: 1e3 / cached_ms,
        bf16_step_ms_median: bf16_ms,
        bf16_steps_per_s: 1e3 / bf16_ms,
        act_ms_1,
        act_ms_64,
        bf16_act_ms_1,
        bf16_act_ms_64,
        cached_bf16_step_ms_median: cached_bf16_ms,
        bf16_vs_f32: if native {
            cached_ms / cached_bf16_ms
        } else {
            0.0
        },
        best_of_16_1_ms,
        best_of_16_64_ms,
        publish_f32_ms,
        publish_bf16_ms,
        cached_step_gflop: cached_gflop,
        bf16_step_gflops: cached_gflop / (cached_bf16_ms * 1e-3),
        bf16_gemm_gflops: gemm_gflops(Kind::BFloat16)?,
        step_gflop: gflop,
        step_gflops: gflop / (step_ms * 1e-3),
        sgemm_gflops: sgemm_gflops()?,
        threads: tch::get_num_threads(),
    })
}

/// Times the gradient step of any resolved config on random replay data: median step
/// and prior-call milliseconds over `steps` steps.
pub fn bench_config_step(cfg: &Config, steps: usize) -> Result<serde_json::Value> {
    let mut agent = bench_agent(cfg.clone(), 4096)?;
    let step_ms = time_ms(steps, || agent.train_step().map(|_| ()))?;
    let (b, c, o) = (
        cfg.learner.batch_size as i64,
        cfg.chunk_dim() as i64,
        cfg.task.obs_dim as i64,
    );
    let rows = b * (cfg.learner.k_actor + cfg.learner.k_target) as i64;
    let states = Tensor::randn([rows, o], (Kind::Float, Device::Cpu));
    let z = Tensor::randn([rows, c], (Kind::Float, Device::Cpu));
    let prior_ms = if cfg.replay.proposal_cache == 0 {
        time_ms(steps, || agent.nets.prior.sample(&states, &z).map(|_| ()))?
    } else {
        0.0
    };
    Ok(serde_json::json!({
        "step_ms_median": step_ms,
        "steps_per_s": 1e3 / step_ms,
        "prior_ms_median": prior_ms,
        "prior_share": prior_ms / step_ms,
        "threads": tch::get_num_threads(),
    }))
}

/// Matmul FLOPs of one fresh step: prior ODE over all candidates, actor and critic
/// forward/backward passes (2 FLOP per MAC, backward = 2x forward).
pub fn step_gflop(cfg: &Config, prior_params: i64) -> f64 {
    let (b, ka, kt) = (
        cfg.learner.batch_size as f64,
        cfg.learner.k_actor as f64,
        cfg.learner.k_target as f64,
    );
    let (o, c) = (cfg.task.obs_dim as f64, cfg.chunk_dim() as f64);
    let mlp = |input: f64, hidden: &[usize], out: f64| {
        let mut w = input;
        let mut macs = 0.0;
        for &h in hidden {
            macs += w * h as f64;
            w = h as f64;
        }
        macs + w * out
    };
    let actor = mlp(o + c, &cfg.actor.hidden, c);
    let critic = mlp(o + c, &cfg.critic.hidden, 1.0) * cfg.critic.ensemble_size as f64;
    let prior = prior_params as f64 * cfg.prior.sample_steps as f64 * b * (ka + kt);
    let target = b * kt * (actor + critic);
    let actor_pass = b * ka * (3.0 * actor + 3.0 * critic + critic);
    let critic_pass = b * 3.0 * critic;
    2.0 * (prior + target + actor_pass + critic_pass) / 1e9
}

/// Cost of a pixel prior's image encoder at one ResNet-18 width (`dice bench vision`).
#[derive(Debug, Clone, Serialize)]
pub struct VisionBench {
    /// ResNet-18 base width.
    pub width: usize,
    /// Cameras (one encoder each).
    pub cameras: usize,
    /// Image side and crop side.
    pub image_size: usize,
    /// Crop side.
    pub crop: usize,
    /// Encoder parameters, all cameras.
    pub params: i64,
    /// Median ms to encode the cameras of 1 state (what an act of one state adds).
    pub encode_1_ms: f64,
    /// Median ms to encode 64 states (an act batch of 64, or a push of 32 steps).
    pub encode_64_ms: f64,
    /// Median ms of forward + backward through the encoders for a pretraining batch
    /// (random crops, `batch` states).
    pub train_batch_ms: f64,
    /// States in that batch.
    pub batch: usize,
}

/// Times the image encoder of `cameras` views at each of `widths` on `device` (uint8
/// `image_size` images, `crop` crops, 32 keypoints), `reps` timed runs after one warm-up
/// each; a CUDA device is synchronised before each clock read.
pub fn bench_vision(
    device: Device,
    widths: &[usize],
    cameras: usize,
    image_size: usize,
    crop: usize,
    batch: usize,
    reps: usize,
) -> Result<Vec<VisionBench>> {
    use crate::nets::vision::{Crop, ImageEncoder};
    for (field, n) in [("cameras", cameras), ("batch", batch), ("reps", reps)] {
        positive(field, n)?;
    }
    if widths.is_empty() {
        return Err(DiceError::invalid("widths", "at least one width", "none"));
    }
    for &width in widths {
        VisionConfig {
            cameras: (0..cameras).map(|i| format!("camera{i}")).collect(),
            image_size,
            crop,
            width,
            ..VisionConfig::default()
        }
        .validate()?;
    }
    let mut rng = StdRng::seed_from_u64(0);
    let images = |n: i64| -> Vec<Tensor> {
        (0..cameras)
            .map(|_| {
                Tensor::randint(
                    256,
                    [n, image_size as i64, image_size as i64, 3],
                    (Kind::Uint8, device),
                )
            })
            .collect()
    };
    let (one, many, train) = (images(1), images(64), images(batch as i64));
    widths
        .iter()
        .map(|&width| {
            let vs = tch::nn::VarStore::new(device);
            let sync = || {
                if let Device::Cuda(i) = device {
                    tch::Cuda::synchronize(i as i64);
                }
            };
            let enc = ImageEncoder::new(&vs.root(), cameras, 3, width as i64, 32, crop as i64);
            let mut encode = |views: &[Tensor]| -> Result<()> {
                let _features = tch::no_grad(|| enc.encode(views, Crop::Center, &mut rng));
                sync();
                Ok(())
            };
            let encode_1_ms = time_ms(reps, || encode(&one))?;
            let encode_64_ms = time_ms(reps, || encode(&many))?;
            let train_batch_ms = time_ms(reps, || {
                let loss = enc
                    .encode(&train, Crop::Random, &mut rng)
                    .square()
                    .sum(Kind::Float);
                loss.backward();
                vs.variables().values().for_each(|t| {
                    let _ = t.grad().zero_();
                });
                sync();
                Ok(())
            })?;
            Ok(VisionBench {
                width,
                cameras,
                image_size,
                crop,
                params: crate::nets::num_params(&vs),
                encode_1_ms,
                encode_64_ms,
                train_batch_ms,
                batch,
            })
        })
        .collect()
}
