//! The in-process DICE-RL pipeline on a built-in task (`dice demo`): scripted demos ->
//! BC pretraining -> online finetuning with parallel envs -> evaluation of the prior and
//! the finetuned policy on the same fixed seeds. The loop lives here, outside the agent
//! (RLPD `train_finetuning.py`).

use crate::agent::act::{ActMode, ActRequest};
use crate::agent::Agent;
use crate::config::Config;
use crate::envs::{self, collect_demos, Env};
use crate::error::{DiceError, Result};
use crate::replay::Episode;
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use std::time::Instant;
use tch::Device;

// One seed scheme for the in-process loop and the remote driver, so `dice demo` and
// `dice finetune` evaluate on the same episode seeds.
pub use dice_proto::seeds::{seed_for, EVAL_SEED_BASE};

/// Outcome of an evaluation.
#[derive(Debug, Clone, Serialize)]
pub struct EvalResult {
    /// Successful episodes / episodes.
    pub success_rate: f64,
    /// Episodes run.
    pub episodes: usize,
    /// Mean episode length in env steps.
    pub mean_steps: f64,
}

/// Runs `episodes` episodes of `task` with env seeds `seed_base + i`, all at once (one
/// batched act call per chunk for every running env). Deterministic: latents come from
/// seeds derived from `seed_base` and the chunk index.
pub fn evaluate(
    agent: &mut Agent,
    task: &str,
    episodes: usize,
    seed_base: u64,
    mode: ActMode,
) -> Result<EvalResult> {
    let mut envs: Vec<Box<dyn Env + Send>> = (0..episodes)
        .map(|_| envs::make_env(task))
        .collect::<std::result::Result<_, _>>()?;
    let mut obs: Vec<Vec<f32>> = envs
        .iter_mut()
        .enumerate()
        .map(|(i, e)| e.reset(seed_base + i as u64))
        .collect();
    let mut running: Vec<bool> = vec![true; episodes];
    let mut success = vec![false; episodes];
    let mut steps = vec![0usize; episodes];
    let (h, a) = (agent.cfg.task.horizon, agent.cfg.task.act_dim);
    let mut chunk_idx = 0u64;
    while running.iter().any(|r| *r) {
        let ids: Vec<usize> = (0..episodes).filter(|&i| running[i]).collect();
        let flat: Vec<f32> = ids.iter().flat_map(|&i| obs[i].iter().copied()).collect();
        let req = ActRequest {
            obs: flat.as_slice().into(),
            mode,
            k: None,
            seed: Some(seed_for(seed_base, chunk_idx)),
            return_candidates: false,
            latents: None,
            images: vec![],
        };
        let out = agent.act(&req)?;
        chunk_idx += 1;
        for (row, &i) in ids.iter().enumerate() {
            for j in 0..h {
                let start = (row * h + j) * a;
                let r = envs[i].step(&out.chunks[start..start + a]);
                steps[i] += 1;
                success[i] |= r.success;
                obs[i] = r.obs;
                if r.terminated || r.truncated {
                    running[i] = false;
                    break;
                }
            }
        }
    }
    let n = episodes.max(1) as f64;
    Ok(EvalResult {
        success_rate: success.iter().filter(|s| **s).count() as f64 / n,
        episodes,
        mean_steps: steps.iter().sum::<usize>() as f64 / n,
    })
}

/// The last line of `dice demo --json`.
#[derive(Debug, Clone, Serialize)]
pub struct DemoReport {
    /// Task id.
    pub task: String,
    /// Master seed.
    pub seed: u64,
    /// Demonstrations used.
    pub demos: usize,
    /// Evaluation episodes per policy (same seeds for both).
    pub eval_episodes: usize,
    /// Success of the pretrained prior (one latent per chunk, no residual).
    pub prior_success: f64,
    /// Success of the finetuned policy (best-of-N with the residual).
    pub finetuned_success: f64,
    /// Online env steps used for finetuning.
    pub env_steps: u64,
    /// Gradient steps taken.
    pub grad_steps: u64,
    /// Success rate of training rollouts over the last 20% of finetuning.
    pub train_success_last: f64,
    /// BC pretraining seconds.
    pub pretrain_s: f64,
    /// Online finetuning seconds.
    pub finetune_s: f64,
    /// Total wall-clock seconds.
    pub wall_s: f64,
}

/// Options of [`run_demo`] that are not part of the agent config.
#[derive(Debug, Clone, Default)]
pub struct DemoOptions {
    /// Show progress bars.
    pub progress: bool,
    /// Save the final checkpoint here, and the periodic pretraining checkpoints under
    /// `pretrain/` inside it.
    pub checkpoint: Option<std::path::PathBuf>,
}

/// Converts scripted demonstrations into replay episodes.
pub fn demos_to_episodes(demos: &[envs::DemoEpisode]) -> Vec<Episode> {
    demos
        .iter()
        .map(|d| {
            Episode::new(
                d.obs.clone(),
                d.actions.clone(),
                d.rewards.clone(),
                d.terminated,
            )
        })
        .collect()
}

/// Builds an agent for `cfg` with its normaliser fitted on `demos`, pretrained by BC
/// (periodic prior checkpoints go to `ckpt_dir` when given).
pub fn pretrained_agent(
    cfg: &Config,
    demos: &[Episode],
    device: Device,
    progress: bool,
    ckpt_dir: Option<&std::path::Path>,
) -> Result<Agent> {
    let norm = crate::agent::demo_normalizer(cfg, demos)?;
    let mut agent = Agent::new(cfg.clone(), device, norm)?;
    if !cfg.prior.is_imported() {
        agent.pretrain(demos, ckpt_dir, progress)?;
    }
    agent.add_demos(demos)?;
    Ok(agent)
}

/// Online finetuning with `cfg.finetune.num_envs` envs stepping one chunk at a time.
/// Returns the success rate of training episodes that ended in the last 20% of steps.
pub fn finetune(agent: &mut Agent, progress: bool) -> Result<f64> {
    let ft = agent.cfg.finetune.clone();
    let task = agent.cfg.task.name.clone();
    let (h, a) = (agent.cfg.task.horizon, agent.cfg.task.act_dim);
    let mut envs: Vec<Box<dyn Env + Send>> = (0..ft.num_envs)
        .map(|_| envs::make_env(&task))
        .collect::<std::result::Result<_, _>>()?;
    // Training episodes continue the seed stream where earlier finetuning left off.
    let base = seed_for(agent.cfg.seed, 0x7EA1_5EED);
    let mut episode_seed = agent.counters.episodes + ft.num_envs as u64;
    let mut next_seed = || {
        episode_seed += 1;
        seed_for(base, episode_seed)
    };
    let mut obs: Vec<Vec<f32>> = envs.iter_mut().map(|e| e.reset(next_seed())).collect();
    let mut solved = vec![false; ft.num_envs];
    let pb = if progress {
        ProgressBar::new(ft.env_steps)
    } else {
        ProgressBar::hidden()
    };
    pb.set_style(
        ProgressStyle::with_template(
            "finetune {bar:30} {pos}/{len} env steps {msg} [{elapsed}<{eta}]",
        )
        .expect("static template. This is a bug."),
    );
    let start_steps = agent.counters.env_steps;
    let late_from = start_steps + ft.env_steps * 4 / 5;
    let (mut late_eps, mut late_succ) = (0usize, 0usize);
    let mut recent: std::collections::VecDeque<bool> = Default::default();
    while agent.counters.env_steps - start_steps < ft.env_steps {
        let flat: Vec<f32> = obs.iter().flatten().copied().collect();
        let mode = agent.rollout_mode();
        // Seeded by the env-step counter, so a resumed run never reuses a latent stream.
        let seed = seed_for(agent.cfg.seed ^ 0xAC7, agent.counters.env_steps);
        let out = agent.act(&ActRequest {
            obs: flat.as_slice().into(),
            mode,
            k: None,
            seed: Some(seed),
            return_candidates: false,
            latents: None,
            images: vec![],
        })?;
        for i in 0..ft.num_envs {
            for j in 0..h {
                let act = &out.chunks[(i * h + j) * a..(i * h + j + 1) * a];
                let r = envs[i].step(act);
                solved[i] |= r.success;
                agent.observe(
                    i as u64,
                    &obs[i],
                    act,
                    r.reward,
                    r.terminated,
                    r.truncated,
                    &r.obs,
                )?;
                obs[i] = r.obs;
                if r.terminated || r.truncated {
                    recent.push_back(solved[i]);
                    if recent.len() > 50 {
                        recent.pop_front();
                    }
                    if agent.counters.env_steps >= late_from {
                        late_eps += 1;
                        late_succ += solved[i] as usize;
                    }
                    solved[i] = false;
                    obs[i] = envs[i].reset(next_seed());
                    break;
                }
            }
        }
        if agent.counters.env_steps >= agent.cfg.learner.learning_starts {
            for _ in 0..agent.cfg.learner.utd {
                agent.train_step()?;
            }
        }
        let rate = recent.iter().filter(|s| **s).count() as f64 / recent.len().max(1) as f64;
        pb.set_position(agent.counters.env_steps - start_steps);
        pb.set_message(format!(
            "train success {:.0}% grad {}",
            rate * 100.0,
            agent.counters.grad_steps
        ));
    }
    pb.finish_and_clear();
    Ok(late_succ as f64 / late_eps.max(1) as f64)
}

/// INVALID_ARGUMENT unless `cfg.task`'s sizes are those of the env it names (a preset
/// made for another task, e.g. `can` for the builtin task, would otherwise fail later on
/// the normaliser's data).
pub fn check_task_dims(cfg: &Config) -> Result<()> {
    let env = envs::make_env(&cfg.task.name)?;
    for (field, env_value, cfg_value) in [
        ("task.obs_dim", env.obs_dim(), cfg.task.obs_dim),
        ("task.act_dim", env.act_dim(), cfg.task.act_dim),
    ] {
        if env_value != cfg_value {
            return Err(DiceError::invalid(
                field,
                format!(
                    "{env_value}, the {:?} task's (is the preset made for another task?)",
                    cfg.task.name
                ),
                cfg_value,
            ));
        }
    }
    Ok(())
}

/// The whole `dice demo` pipeline.
pub fn run_demo(cfg: &Config, device: Device, opts: &DemoOptions) -> Result<DemoReport> {
    let t0 = Instant::now();
    check_task_dims(cfg)?;
    let ft = &cfg.finetune;
    let demos = collect_demos(
        &cfg.task.name,
        ft.demos,
        ft.demo_noise as f32,
        cfg.seed,
        true,
    )?;
    let demos = demos_to_episodes(&demos);
    let pretrain_dir = opts.checkpoint.as_ref().map(|d| d.join("pretrain"));
    if let Some(d) = &pretrain_dir {
        std::fs::create_dir_all(d).map_err(|e| crate::error::DiceError::io(d, e))?;
    }
    let mut agent = pretrained_agent(cfg, &demos, device, opts.progress, pretrain_dir.as_deref())?;
    let pretrain_s = t0.elapsed().as_secs_f64();
    let prior = evaluate(
        &mut agent,
        &cfg.task.name,
        ft.eval_episodes,
        EVAL_SEED_BASE,
        ActMode::PriorOnly,
    )?;
    let t1 = Instant::now();
    let train_success_last = finetune(&mut agent, opts.progress)?;
    let finetune_s = t1.elapsed().as_secs_f64();
    let mode = if ft.eval_best_of_n {
        ActMode::BestOfN
    } else {
        ActMode::Residual
    };
    let tuned = evaluate(
        &mut agent,
        &cfg.task.name,
        ft.eval_episodes,
        EVAL_SEED_BASE,
        mode,
    )?;
    if let Some(dir) = &opts.checkpoint {
        agent.save(dir)?;
    }
    Ok(DemoReport {
        task: cfg.task.name.clone(),
        seed: cfg.seed,
        demos: demos.len(),
        eval_episodes: ft.eval_episodes,
        prior_success: prior.success_rate,
        finetuned_success: tuned.success_rate,
        env_steps: agent.counters.env_steps,
        grad_steps: agent.counters.grad_steps,
        train_success_last,
        pretrain_s,
        finetune_s,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}
