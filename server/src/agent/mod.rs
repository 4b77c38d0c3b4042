//! The DICE-RL agent: frozen prior, residual actor, critic ensemble with targets, their
//! optimisers, the normaliser and the replay buffers.
//!
//! `dice.rs` holds the equations, `learner.rs` composes them into one gradient step,
//! `act.rs` turns observations into chunks, `checkpoint.rs` saves and loads all of it.

pub mod act;
pub mod checkpoint;
pub mod clock;
pub mod dice;
pub mod learner;
pub mod normalize;

use crate::config::{Config, CriticValue, Precision, PriorKind, ResidualBound, VisionConfig};
use crate::error::{DiceError, Result};
use crate::nets::vision::{Crop, ImageEncoder};
use crate::nets::{EnsembleMlp, Mlp};
use crate::noise;
use crate::optim::{trainable_by_name, Adam};
use crate::prior::pretrain::{pretrain, BcData, PretrainModels, PretrainReport, PretrainTick};
pub use crate::prior::pretrain::{pretrain_checkpoint_steps, prior_checkpoint_file};
use crate::prior::{build_encoder, build_prior, Prior};
use crate::replay::{
    self, build_chunk_transitions, Batch, ChunkTransitions, Episode, EpisodeStager, MixedReplay,
    ReplayBuffer, Step,
};
use clock::EnvClock;
use dice::HlGauss;
use normalize::Normalizer;
use rand::SeedableRng;
use rand_chacha::ChaCha12Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;
use tch::nn::{Module, VarStore};
use tch::{Device, Kind, Tensor};

/// Monotonic counters of one agent (stored in checkpoints).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Counters {
    /// Gradient steps taken.
    pub grad_steps: u64,
    /// Actor updates taken.
    pub actor_updates: u64,
    /// Online env steps observed.
    pub env_steps: u64,
    /// Vector steps observed (see [`clock`]): each pushed step adds `1 / (n * h)` with `n`
    /// the envs pushing, so `n` envs stepping one chunk each add one.
    pub vector_steps: f64,
    /// Online episodes committed.
    pub episodes: u64,
    /// Of those, episodes that ended by termination (success, in the sparse tasks) rather
    /// than a time-out.
    pub terminated_episodes: u64,
    /// Bumped whenever acting weights change (every gradient step, every load).
    pub policy_version: u64,
}

/// The networks of an agent. The prior lives in its own frozen store, never shared with a
/// trainable one.
pub struct Nets {
    /// Frozen prior weights (the EMA weights of pretraining).
    pub prior_vs: VarStore,
    /// The prior over `prior_vs`.
    pub prior: Box<dyn Prior>,
    /// The image encoder of a `vision.cameras` agent, under `prior_vs` (`encoder.*`):
    /// trained with the prior, frozen with it.
    pub encoder: Option<ImageEncoder>,
    /// Residual actor weights.
    pub actor_vs: VarStore,
    actor: Mlp,
    /// Critic weights.
    pub critic_vs: VarStore,
    critic: EnsembleMlp,
    /// Target critic weights (Polyak averages of `critic_vs`).
    pub target_vs: VarStore,
    target: EnsembleMlp,
    bound: ResidualBound,
    sees_base_chunk: bool,
    /// The histogram support of a `critic.value = "hl_gauss"` critic (None: scalar heads).
    support: Option<HlGauss>,
    /// bf16 compute copies of the actor, critic and target (a bf16 learner).
    bf16: Option<Bf16Copies>,
    /// dtype of the actor, critic and target stores: f32, or bf16 in an acting snapshot
    /// (which keeps no f32 masters, only what it computes with).
    kind: Kind,
}

/// bf16 compute copies of the trainable networks. Forward and backward run on them (bf16
/// matmuls, AMX / tensor cores); the f32 stores of [`Nets`] keep the master weights, Adam's
/// state and the Polyak averages, and each copy is refreshed after its master changes, so
/// no step casts weights. Gradients come back to f32 before clipping and Adam; losses, TD
/// targets and every reduction that decides something (min over heads, best-of-N argmax,
/// the filter) run on f32 values. bf16 keeps f32's exponent range, so no loss scaling.
struct Bf16Copies {
    actor_vs: VarStore,
    actor: Mlp,
    critic_vs: VarStore,
    critic: EnsembleMlp,
    target_vs: VarStore,
    target: EnsembleMlp,
}

impl Bf16Copies {
    /// The three networks of `cfg` in bf16 stores (values come from the masters).
    fn new(cfg: &Config, device: Device) -> Self {
        let (actor_vs, critic_vs, target_vs) = (
            VarStore::new(device),
            VarStore::new(device),
            VarStore::new(device),
        );
        let mut b = Self {
            actor: build_actor(&actor_vs, cfg),
            critic: build_critic(&critic_vs, cfg),
            target: build_critic(&target_vs, cfg),
            actor_vs,
            critic_vs,
            target_vs,
        };
        for vs in [&mut b.actor_vs, &mut b.critic_vs, &mut b.target_vs] {
            vs.set_kind(Kind::BFloat16);
        }
        b.target_vs.freeze();
        b
    }
}

/// The actor network of `cfg` under `vs`.
fn build_actor(vs: &VarStore, cfg: &Config) -> Mlp {
    let c = cfg.chunk_dim();
    let input = cfg.state_dim() + c + if cfg.actor.sees_base_chunk { c } else { 0 };
    Mlp::new(
        &(vs.root() / "actor"),
        input,
        &cfg.actor.hidden,
        c,
        cfg.actor.zero_init,
    )
}

/// The critic ensemble of `cfg` under `vs` (the target critic has the same paths): one
/// output per head, or `critic.bins` logits for a histogram critic.
fn build_critic(vs: &VarStore, cfg: &Config) -> EnsembleMlp {
    let outputs = match cfg.critic.value {
        CriticValue::Scalar => 1,
        CriticValue::HlGauss => cfg.critic.bins,
    };
    EnsembleMlp::new(
        &(vs.root() / "critic"),
        cfg.critic.ensemble_size,
        cfg.state_dim() + cfg.chunk_dim(),
        &cfg.critic.hidden,
        outputs,
    )
}

/// The histogram support of `cfg`'s critic, when it has one.
fn critic_support(cfg: &Config, device: Device) -> Option<HlGauss> {
    let c = &cfg.critic;
    (c.value == CriticValue::HlGauss)
        .then(|| HlGauss::new(c.bins, c.v_min, c.v_max, c.sigma, device))
}

/// Gradients of `loss` with respect to the trainable variables of `vs`, in name order (the
/// order of [`Adam::params`]), as f32.
fn grads_in_f32(loss: &Tensor, vs: &VarStore) -> Vec<Tensor> {
    let params: Vec<Tensor> = trainable_by_name(vs).into_iter().map(|(_, t)| t).collect();
    Tensor::run_backward(&[loss], &params, false, false)
        .into_iter()
        .map(|g| g.to_kind(Kind::Float))
        .collect()
}

/// Q of every head of `net` (computing in `kind`): `obs` `[N, obs_dim]`, `chunk` `[N, C]`
/// -> `[E, N]` in f32, and a histogram critic's logits `[E, N, bins]` (f32) with it.
fn ensemble_q(
    net: &EnsembleMlp,
    support: Option<&HlGauss>,
    kind: Kind,
    obs: &Tensor,
    chunk: &Tensor,
) -> (Tensor, Option<Tensor>) {
    let out = net
        .forward(&Tensor::cat(&[obs, chunk], -1).to_kind(kind))
        .to_kind(Kind::Float);
    match support {
        Some(s) => (s.value(&out), Some(out)),
        None => (out.squeeze_dim(-1), None),
    }
}

/// Copies `src`'s values into `dst` (same variable names; the dtype converts).
fn refresh_copy(dst: &mut VarStore, src: &VarStore) {
    dst.copy(src)
        .expect("a compute copy shares its master's architecture. This is a bug.");
}

impl Nets {
    /// Builds fresh networks for `cfg` on `device` (seeded by `cfg.seed`); with `compute`
    /// bf16, also their bf16 compute copies.
    pub fn new(cfg: &Config, device: Device, compute: Precision) -> Result<Self> {
        Self::build(cfg, device, compute == Precision::Bf16)
    }

    /// Networks for an acting snapshot: with `compute` bf16 the actor, critic and target
    /// stores themselves are bf16 (half the memory, and published weights land without a
    /// second copy); weights come from [`Nets::load_acting_weights`].
    pub fn for_acting(cfg: &Config, device: Device, compute: Precision) -> Result<Self> {
        let mut nets = Self::build(cfg, device, false)?;
        if compute == Precision::Bf16 {
            for vs in [&mut nets.actor_vs, &mut nets.critic_vs, &mut nets.target_vs] {
                vs.set_kind(Kind::BFloat16);
            }
            nets.kind = Kind::BFloat16;
        }
        Ok(nets)
    }

    fn build(cfg: &Config, device: Device, bf16_copies: bool) -> Result<Self> {
        // A poisoned lock only means another thread panicked while initialising.
        let _guard = noise::INIT_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        tch::manual_seed(cfg.seed as i64);
        let prior_vs = VarStore::new(device);
        let prior = build_prior(&(prior_vs.root() / "prior"), cfg, 0.0)?;
        let encoder = build_encoder(&(prior_vs.root() / "encoder"), cfg);
        let actor_vs = VarStore::new(device);
        let actor = build_actor(&actor_vs, cfg);
        let critic_vs = VarStore::new(device);
        let critic = build_critic(&critic_vs, cfg);
        let mut target_vs = VarStore::new(device);
        let target = build_critic(&target_vs, cfg);
        refresh_copy(&mut target_vs, &critic_vs);
        target_vs.freeze();
        // Built last, so the f32 networks' initialisation does not depend on the precision.
        let bf16 = bf16_copies.then(|| Bf16Copies::new(cfg, device));
        let mut nets = Self {
            prior_vs,
            prior,
            encoder,
            actor_vs,
            actor,
            critic_vs,
            critic,
            target_vs,
            target,
            bound: cfg.actor.bound,
            sees_base_chunk: cfg.actor.sees_base_chunk,
            support: critic_support(cfg, device),
            bf16,
            kind: Kind::Float,
        };
        nets.prior_vs.freeze();
        nets.refresh_copies();
        Ok(nets)
    }

    /// Whether forward and backward run on bf16 compute copies.
    pub fn bf16(&self) -> bool {
        self.bf16.is_some()
    }

    /// Refreshes every bf16 compute copy from its master (after loading weights).
    pub fn refresh_copies(&mut self) {
        self.refresh_actor();
        self.refresh_critic();
        self.refresh_target();
    }

    /// Refreshes the actor's compute copy (after an actor step).
    pub fn refresh_actor(&mut self) {
        if let Some(b) = self.bf16.as_mut() {
            refresh_copy(&mut b.actor_vs, &self.actor_vs);
        }
    }

    /// Refreshes the critic's compute copy (after a critic step).
    pub fn refresh_critic(&mut self) {
        if let Some(b) = self.bf16.as_mut() {
            refresh_copy(&mut b.critic_vs, &self.critic_vs);
        }
    }

    /// Refreshes the target critic's compute copy (after a Polyak update).
    pub fn refresh_target(&mut self) {
        if let Some(b) = self.bf16.as_mut() {
            refresh_copy(&mut b.target_vs, &self.target_vs);
        }
    }

    /// Gradients of `loss` for the actor's master weights, in `opt`'s parameter order.
    pub fn actor_grads(&self, opt: &Adam, loss: &Tensor) -> Vec<Tensor> {
        match &self.bf16 {
            Some(b) => grads_in_f32(loss, &b.actor_vs),
            None => opt.grads(loss),
        }
    }

    /// Gradients of `loss` for the critic's master weights, in `opt`'s parameter order.
    pub fn critic_grads(&self, opt: &Adam, loss: &Tensor) -> Vec<Tensor> {
        match &self.bf16 {
            Some(b) => grads_in_f32(loss, &b.critic_vs),
            None => opt.grads(loss),
        }
    }

    /// Residual `r_theta(s, z)` (optionally also seeing the base chunk), bounded as
    /// configured. `obs` `[N, obs_dim]`, `z` and `a_pre` `[N, C]` -> `[N, C]`.
    pub fn residual(&self, obs: &Tensor, z: &Tensor, a_pre: &Tensor) -> Tensor {
        let input = if self.sees_base_chunk {
            Tensor::cat(&[obs, z, a_pre], -1)
        } else {
            Tensor::cat(&[obs, z], -1)
        };
        let (actor, kind) = match &self.bf16 {
            Some(b) => (&b.actor, Kind::BFloat16),
            None => (&self.actor, self.kind),
        };
        let r = actor.forward(&input.to_kind(kind)).to_kind(Kind::Float);
        match self.bound {
            ResidualBound::None => r,
            ResidualBound::Tanh { scale } => r.tanh() * scale,
        }
    }

    /// Q of every head: `obs` `[N, obs_dim]`, `chunk` `[N, C]` -> `[E, N]` (f32).
    pub fn q(&self, obs: &Tensor, chunk: &Tensor) -> Tensor {
        self.q_and_logits(obs, chunk).0
    }

    /// [`Nets::q`], and a histogram critic's logits `[E, N, bins]` (f32), which its loss
    /// reads (None for scalar heads).
    pub fn q_and_logits(&self, obs: &Tensor, chunk: &Tensor) -> (Tensor, Option<Tensor>) {
        let (critic, kind) = match &self.bf16 {
            Some(b) => (&b.critic, Kind::BFloat16),
            None => (&self.critic, self.kind),
        };
        ensemble_q(critic, self.support.as_ref(), kind, obs, chunk)
    }

    /// Target-critic Q of every head, `[E, N]` (f32).
    pub fn q_target(&self, obs: &Tensor, chunk: &Tensor) -> Tensor {
        let (target, kind) = match &self.bf16 {
            Some(b) => (&b.target, Kind::BFloat16),
            None => (&self.target, self.kind),
        };
        ensemble_q(target, self.support.as_ref(), kind, obs, chunk).0
    }

    /// The histogram support of a `critic.value = "hl_gauss"` critic.
    pub fn critic_support(&self) -> Option<&HlGauss> {
        self.support.as_ref()
    }

    /// The encoder's features of `views` (one uint8 `[rows * image bytes]` per camera,
    /// checked by [`check_views`]), centre-cropped, in tiles of 256 rows: `[rows, F]` f32.
    /// Without an encoder `[rows, 0]`.
    pub fn encode_views(&self, vision: &VisionConfig, views: &[&[u8]], rows: usize) -> Tensor {
        let device = self.prior_vs.device();
        let Some(enc) = &self.encoder else {
            return Tensor::zeros([rows as i64, 0], (Kind::Float, device));
        };
        let bytes = vision.image_bytes();
        let mut unused = rand::rngs::StdRng::seed_from_u64(0);
        let tiles: Vec<Tensor> = (0..rows)
            .step_by(ENCODE_TILE)
            .map(|start| {
                let n = ENCODE_TILE.min(rows - start);
                let tile: Vec<Tensor> = views
                    .iter()
                    .map(|v| view_tensor(vision, &v[start * bytes..(start + n) * bytes], device))
                    .collect();
                tch::no_grad(|| enc.encode(&tile, Crop::Center, &mut unused))
            })
            .collect();
        if tiles.is_empty() {
            return Tensor::zeros([0, enc.feature_dim() as i64], (Kind::Float, device));
        }
        Tensor::cat(&tiles, 0)
    }

    /// Number of critic heads.
    pub fn heads(&self) -> i64 {
        self.critic.heads()
    }

    /// Copies of the weights acting reads, keyed by store and variable name, for publishing
    /// to an acting snapshot: the actor and critic in `kind` (the snapshot's dtype, so a
    /// bf16 snapshot receives half the bytes and stores them as they come) and, with
    /// `with_prior`, the prior as it is.
    pub fn acting_weights(&self, with_prior: bool, kind: Kind) -> Vec<(String, Tensor)> {
        let mut stores = vec![
            ("actor", &self.actor_vs, kind),
            ("critic", &self.critic_vs, kind),
        ];
        if with_prior {
            stores.push(("prior", &self.prior_vs, self.prior_vs.kind()));
        }
        tch::no_grad(|| {
            stores
                .into_iter()
                .flat_map(|(store, vs, kind)| {
                    vs.variables()
                        .into_iter()
                        .map(move |(k, t)| (format!("{store}:{k}"), t.to_dtype(kind, false, true)))
                })
                .collect()
        })
    }

    /// Copies weights from [`Nets::acting_weights`] into these networks in place.
    pub fn load_acting_weights(&mut self, weights: &[(String, Tensor)]) -> Result<()> {
        let stores = [
            ("actor", self.actor_vs.variables()),
            ("critic", self.critic_vs.variables()),
            ("prior", self.prior_vs.variables()),
        ];
        tch::no_grad(|| {
            for (key, src) in weights {
                let dst = key.split_once(':').and_then(|(store, name)| {
                    stores
                        .iter()
                        .find(|(s, _)| *s == store)
                        .and_then(|(_, vars)| vars.get(name))
                });
                let Some(dst) = dst else {
                    return Err(DiceError::invalid(
                        "weights",
                        "a variable of these networks",
                        key,
                    ));
                };
                if dst.size() != src.size() {
                    return Err(DiceError::invalid(
                        key.as_str(),
                        format!("shape {:?}", dst.size()),
                        format!("{:?}", src.size()),
                    ));
                }
                dst.shallow_clone().copy_(src);
            }
            Ok(())
        })?;
        self.refresh_copies();
        Ok(())
    }
}

/// The agent: networks, optimisers, normaliser, replay and counters.
pub struct Agent {
    /// Resolved configuration.
    pub cfg: Config,
    /// Compute device.
    pub device: Device,
    /// Observation/action normaliser.
    pub norm: Normalizer,
    /// Networks.
    pub nets: Nets,
    actor_opt: Adam,
    critic_opt: Adam,
    /// Counters.
    pub counters: Counters,
    /// Demo and online buffers.
    pub replay: MixedReplay,
    stager: EpisodeStager,
    clock: EnvClock,
    /// Every draw of the learner and of unseeded acts (the same stream as `StdRng`; its
    /// position is saved in checkpoints, so training resumes bit-identically).
    rng: ChaCha12Rng,
    batch: Batch,
}

impl Agent {
    /// A fresh agent for `cfg` with normaliser `norm`: an untrained prior, or the one
    /// `prior.weights` names.
    pub fn new(cfg: Config, device: Device, norm: Normalizer) -> Result<Self> {
        Self::build(cfg, device, norm, true)
    }

    /// [`Agent::new`]; `import` loads `prior.weights` (a checkpoint brings its own).
    fn build(cfg: Config, device: Device, norm: Normalizer, import: bool) -> Result<Self> {
        cfg.validate()?;
        if norm.obs.dim() != cfg.task.obs_dim || norm.act.dim() != cfg.task.act_dim {
            return Err(DiceError::invalid(
                "normalizer",
                format!(
                    "obs dim {} and act dim {}",
                    cfg.task.obs_dim, cfg.task.act_dim
                ),
                format!("{} and {}", norm.obs.dim(), norm.act.dim()),
            ));
        }
        let compute =
            crate::device::effective_precision(cfg.learner.precision, device, "learner.precision");
        let mut nets = Nets::new(&cfg, device, compute)?;
        if import && !cfg.prior.weights.is_empty() {
            load_imported_prior(&mut nets, &cfg)?;
        }
        let (l, r) = (&cfg.learner, &cfg.replay);
        let actor_opt = Adam::new(&nets.actor_vs, l.lr, l.weight_decay);
        let critic_opt = Adam::new(&nets.critic_vs, l.lr, l.weight_decay);
        let rcfg = replay_config(&cfg);
        let online = ReplayBuffer::new(rcfg.clone())?;
        let demo = ReplayBuffer::new_demo(replay::ReplayConfig {
            capacity: r.capacity.max(1),
            ..rcfg.clone()
        })?;
        // Server-side priors get their proposals at commit (one prior call per episode);
        // an external prior's come with every pushed step.
        let stager = EpisodeStager::new(&replay::ReplayConfig {
            proposals: cfg.client_proposals(),
            ..rcfg.clone()
        })?;
        let batch = Batch::new(&rcfg, l.batch_size);
        Ok(Self {
            rng: ChaCha12Rng::seed_from_u64(cfg.seed ^ 0x5eed),
            cfg,
            device,
            norm,
            nets,
            actor_opt,
            critic_opt,
            counters: Counters::default(),
            replay: MixedReplay::new(demo, online)?,
            stager,
            clock: EnvClock::default(),
            batch,
        })
    }

    /// The weights an acting snapshot of this agent reads ([`Nets::acting_weights`]), in
    /// the dtype the snapshot computes in (`act.precision` where the device runs it).
    pub fn acting_weights(&self, with_prior: bool) -> Vec<(String, Tensor)> {
        let kind = match crate::device::runs_precision(self.cfg.act.precision, self.device) {
            Precision::Bf16 => Kind::BFloat16,
            Precision::F32 => Kind::Float,
        };
        self.nets.acting_weights(with_prior, kind)
    }

    /// Pretrains the prior by BC on raw (unnormalised) demonstration episodes, keeps the
    /// selected EMA weights as the frozen prior, and returns the report.
    pub fn pretrain(
        &mut self,
        demos: &[Episode],
        ckpt_dir: Option<&Path>,
        progress: bool,
    ) -> Result<PretrainReport> {
        self.pretrain_with(demos, ckpt_dir, progress, &mut |_| {})
    }

    /// [`Agent::pretrain`] that also reports progress to `on_tick` (the service streams it).
    pub fn pretrain_with(
        &mut self,
        demos: &[Episode],
        ckpt_dir: Option<&Path>,
        progress: bool,
        on_tick: &mut dyn FnMut(&PretrainTick),
    ) -> Result<PretrainReport> {
        if self.cfg.prior.kind == PriorKind::External {
            return Err(DiceError::FailedPrecondition(
                "an external prior is not pretrained here".into(),
            ));
        }
        if self.cfg.prior.is_imported() {
            return Err(DiceError::FailedPrecondition(
                "an imported prior (prior.torchscript / prior.weights) is frozen: it is not \
                 pretrained here"
                    .into(),
            ));
        }
        let n_val = ((demos.len() as f64) * self.cfg.pretrain.val_fraction).round() as usize;
        let n_val = n_val.min(demos.len().saturating_sub(1));
        let (val, train) = demos.split_at(n_val);
        let train = self.bc_data(train)?;
        let val = self.bc_data(val)?;
        let train_vs = VarStore::new(self.device);
        let (train_prior, train_encoder) = {
            let _guard = noise::INIT_LOCK.lock().unwrap_or_else(|e| e.into_inner());
            tch::manual_seed(self.cfg.seed as i64 + 1);
            let prior = build_prior(
                &(train_vs.root() / "prior"),
                &self.cfg,
                self.cfg.pretrain.dropout,
            )?;
            (
                prior,
                build_encoder(&(train_vs.root() / "encoder"), &self.cfg),
            )
        };
        self.nets.prior_vs.unfreeze();
        let models = PretrainModels {
            train_vs: &train_vs,
            train: train_prior.as_ref(),
            train_encoder: train_encoder.as_ref(),
            ema_vs: &mut self.nets.prior_vs,
            ema: self.nets.prior.as_ref(),
            ema_encoder: self.nets.encoder.as_ref(),
        };
        let report = pretrain(
            &self.cfg.pretrain,
            models,
            &train,
            &val,
            ckpt_dir,
            self.cfg.seed,
            progress,
            on_tick,
        );
        self.nets.prior_vs.freeze();
        self.finalize_prior();
        self.counters.policy_version += 1;
        report
    }

    /// Replaces the frozen prior with the EMA weights pretraining saved at `step` in `dir`
    /// (see [`pretrain_checkpoint_steps`]) and rebuilds the demo buffer from `demos`, so
    /// its cached proposals come from the new prior. Only before any online step or
    /// gradient step: the actor and critics must not have learned against another prior.
    pub fn select_prior(&mut self, dir: &Path, step: usize, demos: &[Episode]) -> Result<()> {
        let c = &self.counters;
        if c.env_steps > 0 || c.grad_steps > 0 {
            return Err(DiceError::FailedPrecondition(format!(
                "a prior checkpoint can be selected only before online data and training \
                 (this agent has {} env steps and {} gradient steps)",
                c.env_steps, c.grad_steps
            )));
        }
        let steps = pretrain_checkpoint_steps(dir);
        if !steps.contains(&step) {
            return Err(DiceError::NotFound(format!(
                "pretraining checkpoint at step {step} (kept: {steps:?})"
            )));
        }
        let path = dir.join(prior_checkpoint_file(step));
        crate::nets::store::load_var_store(&mut self.nets.prior_vs, &path)?;
        self.finalize_prior();
        let demo = ReplayBuffer::new_demo(replay::ReplayConfig {
            capacity: self.cfg.replay.capacity.max(1),
            ..replay_config(&self.cfg)
        })?;
        self.replay = MixedReplay::new(demo, ReplayBuffer::new(replay_config(&self.cfg))?)?;
        self.add_demos(demos)?;
        self.counters.policy_version += 1;
        Ok(())
    }

    /// Switches the frozen prior to its configured sampling precision. Call once its
    /// weights are final (after pretraining or loading).
    pub fn finalize_prior(&mut self) {
        finalize_prior(&mut self.nets, &self.cfg);
    }

    /// Normalised BC pairs (every start step, padded chunks) from raw episodes, with the
    /// images of every start state when the agent has cameras (the pretraining encoder
    /// sees them, cropped at random).
    fn bc_data(&self, episodes: &[Episode]) -> Result<BcData> {
        // The proprio alone: the encoder that makes the features is the one in training.
        let cfg = replay::ReplayConfig {
            obs_dim: self.cfg.task.obs_dim,
            ..replay_config(&self.cfg)
        };
        let bytes = self.cfg.vision.image_bytes();
        let mut views = vec![Vec::new(); self.cfg.vision.cameras.len()];
        let (mut obs, mut chunks) = (Vec::new(), Vec::new());
        for ep in episodes {
            let ep = self.cut_demo(ep);
            if self.cfg.vision.enabled() {
                check_views(&self.cfg.vision, "episode.images", &ep.images, ep.len() + 1)?;
            }
            let tr = build_chunk_transitions(&cfg, &ep)?;
            obs.extend_from_slice(&tr.obs);
            chunks.extend_from_slice(&tr.actions);
            for (dst, src) in views.iter_mut().zip(&ep.images) {
                dst.extend_from_slice(&src[..tr.len * bytes]);
            }
        }
        let (o, c) = (self.cfg.task.obs_dim as i64, self.cfg.chunk_dim() as i64);
        let n = obs.len() as i64 / o;
        Ok(BcData {
            obs: Tensor::from_slice(&obs).view([n, o]).to_device(self.device),
            chunks: Tensor::from_slice(&chunks)
                .view([n, c])
                .to_device(self.device),
            images: views
                .iter()
                .map(|v| view_tensor(&self.cfg.vision, v, self.device))
                .collect(),
        })
    }

    /// A demonstration cut at its first reward when `replay.demos_end_at_success`, with
    /// normalised observations (the proprio of an agent with cameras), actions and
    /// proposal base chunks; images as they came.
    fn cut_demo(&self, ep: &Episode) -> Episode {
        let mut ep = if self.cfg.replay.demos_end_at_success {
            ep.ended_at_first_reward()
        } else {
            ep.clone()
        };
        self.norm.obs.normalize(&mut ep.obs);
        self.norm.act.normalize(&mut ep.actions);
        if let Some(p) = ep.proposals.as_mut() {
            self.normalize_proposals(p);
        }
        ep
    }

    /// A demonstration as the demo buffer sees it: [`Agent::cut_demo`], its images (if any)
    /// encoded into the state rows by the current encoder.
    fn demo_episode(&self, ep: &Episode) -> Result<Episode> {
        let mut ep = self.cut_demo(ep);
        if self.cfg.vision.enabled() {
            let rows = ep.len() + 1;
            let views: Vec<&[u8]> = ep.images.iter().map(Vec::as_slice).collect();
            check_views(&self.cfg.vision, "episode.images", &views, rows)?;
            ep.obs = self.states_of(&ep.obs, &views, rows)?;
            ep.images.clear();
        }
        Ok(ep)
    }

    /// State rows `[rows * state_dim]`: each row's `obs_dim` values of `obs` (left as they
    /// are) followed by the encoder's features of the row's images; `obs` itself without
    /// cameras. `views` must have passed [`check_views`].
    fn states_of(&self, obs: &[f32], views: &[&[u8]], rows: usize) -> Result<Vec<f32>> {
        if !self.cfg.vision.enabled() {
            return Ok(obs.to_vec());
        }
        let o = self.cfg.task.obs_dim;
        let feats = self.nets.encode_views(&self.cfg.vision, views, rows);
        let f = feats.size()[1] as usize;
        let feats = to_vec(&feats)?;
        let mut out = Vec::with_capacity(rows * (o + f));
        for (row, feat) in obs.chunks_exact(o).zip(feats.chunks_exact(f)) {
            out.extend_from_slice(row);
            out.extend_from_slice(feat);
        }
        Ok(out)
    }

    /// The states an agent with cameras stores and acts on, for raw observations: `obs`
    /// `[rows * obs_dim]` raw proprio and `views`, one uint8 `[rows * image bytes]` per
    /// camera of `vision.cameras`. Each row is the raw proprio followed by the frozen
    /// encoder's features (centre crop); [`Agent::observe_step`] takes such rows. Without
    /// cameras (and no views) the observations themselves.
    pub fn encode_states(&self, obs: &[f32], views: &[&[u8]]) -> Result<Vec<f32>> {
        let o = self.cfg.task.obs_dim;
        if !obs.len().is_multiple_of(o) {
            return Err(DiceError::invalid(
                "obs",
                format!("a multiple of obs_dim = {o} values"),
                obs.len(),
            ));
        }
        let rows = obs.len() / o;
        check_views(&self.cfg.vision, "images", views, rows)?;
        self.states_of(obs, views, rows)
    }

    /// Normalises the observation part (the first `obs_dim` values) of state rows.
    fn normalize_states(&self, rows: &mut [f32]) {
        let (o, d) = (self.cfg.task.obs_dim, self.cfg.state_dim());
        for row in rows.chunks_exact_mut(d) {
            self.norm.obs.normalize(&mut row[..o]);
        }
    }

    /// Normalises the base-chunk half of proposals stored as rows of `z ‖ a_pre` (`2C`).
    fn normalize_proposals(&self, p: &mut [f32]) {
        let c = self.cfg.chunk_dim();
        for row in p.chunks_exact_mut(2 * c) {
            self.norm.act.normalize(&mut row[c..]);
        }
    }

    /// Adds raw demonstration episodes to the demo buffer; returns transitions added.
    pub fn add_demos(&mut self, demos: &[Episode]) -> Result<usize> {
        let prepared = self.prepare_demos(demos)?;
        self.insert_demos(prepared)
    }

    /// Builds (and checks) the demo buffer's chunk transitions of `demos`, with the
    /// prior's proposals when the buffer caches them, storing nothing: the first half of
    /// [`Agent::add_demos`], so a caller can log the demos only once they are known good.
    pub fn prepare_demos(&mut self, demos: &[Episode]) -> Result<Vec<ChunkTransitions>> {
        let cfg = replay_config(&self.cfg);
        let mut prepared = Vec::with_capacity(demos.len());
        for ep in demos {
            let mut tr = build_chunk_transitions(&cfg, &self.demo_episode(ep)?)?;
            if tr.proposals.is_none() {
                self.attach_proposals(&mut tr)?;
            }
            tr.validate(&cfg)?;
            prepared.push(tr);
        }
        Ok(prepared)
    }

    /// Stores transitions from [`Agent::prepare_demos`] in the demo buffer; returns how many.
    pub fn insert_demos(&mut self, prepared: Vec<ChunkTransitions>) -> Result<usize> {
        let mut added = 0;
        for tr in &prepared {
            self.replay.demo.insert(tr)?;
            added += tr.len;
        }
        Ok(added)
    }

    /// Stages one raw online step of environment `env_id`; when it ends the episode, the
    /// episode is committed as overlapping chunk transitions. Returns the transitions added.
    #[allow(clippy::too_many_arguments)]
    pub fn observe(
        &mut self,
        env_id: u64,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        terminated: bool,
        truncated: bool,
        next_obs: &[f32],
    ) -> Result<usize> {
        self.observe_step(
            env_id,
            &Step {
                obs,
                action,
                reward,
                terminated,
                truncated,
                next_obs,
                proposals: None,
                next_proposals: None,
            },
        )
    }

    /// [`Agent::observe`] for a raw step that may carry the client's proposals (external
    /// prior): rows of `z ‖ a_pre` with raw base chunks, `[M * 2C]` for `obs` and, on the
    /// step that ends the episode, for `next_obs`. With cameras, `obs` and `next_obs` are
    /// states from [`Agent::encode_states`].
    pub fn observe_step(&mut self, env_id: u64, step: &Step<'_>) -> Result<usize> {
        let (mut o, mut a, mut no) = (
            step.obs.to_vec(),
            step.action.to_vec(),
            step.next_obs.to_vec(),
        );
        self.normalize_states(&mut o);
        self.norm.act.normalize(&mut a);
        self.normalize_states(&mut no);
        let norm_props = |p: Option<&[f32]>| {
            p.map(|p| {
                let mut p = p.to_vec();
                self.normalize_proposals(&mut p);
                p
            })
        };
        let (p, np) = (norm_props(step.proposals), norm_props(step.next_proposals));
        let finished = self.stager.push(
            env_id,
            &Step {
                obs: &o,
                action: &a,
                next_obs: &no,
                proposals: p.as_deref(),
                next_proposals: np.as_deref(),
                ..*step
            },
        )?;
        self.counters.env_steps += 1;
        let envs = self.clock.tick(env_id, self.counters.env_steps);
        self.counters.vector_steps += clock::vector_step_increment(envs, self.cfg.task.horizon);
        let Some(ep) = finished else { return Ok(0) };
        let mut tr = build_chunk_transitions(&replay_config(&self.cfg), &ep)?;
        if tr.proposals.is_none() {
            self.attach_proposals(&mut tr)?;
        }
        self.replay.online.insert(&tr)?;
        self.counters.episodes += 1;
        self.counters.terminated_episodes += u64::from(ep.terminated);
        Ok(tr.len)
    }

    /// With the proposal cache on, stores `M` prior proposals `(z, a_pre)` for every state
    /// and next state of `tr`, computed in one prior call.
    fn attach_proposals(&mut self, tr: &mut ChunkTransitions) -> Result<()> {
        let m = self.cfg.replay.proposal_cache;
        if m == 0 {
            return Ok(());
        }
        let (o, c) = (self.cfg.state_dim() as i64, self.cfg.chunk_dim() as i64);
        let n = tr.len as i64;
        let states = Tensor::cat(
            &[
                Tensor::from_slice(&tr.obs).view([n, o]),
                Tensor::from_slice(&tr.next_obs).view([n, o]),
            ],
            0,
        )
        .to_device(self.device);
        let z = noise::gaussian_shaped(&mut self.rng, &[2 * n, m as i64, c], self.device);
        let obs_rep = repeat_rows(&states, m as i64);
        let a_pre = self
            .nets
            .prior
            .sample(&obs_rep, &z.reshape([-1, c]))?
            .view([2 * n, m as i64, c]);
        let both = Tensor::cat(&[z, a_pre], -1)
            .to_device(Device::Cpu)
            .contiguous();
        let flat: Vec<f32> = Vec::try_from(both.flatten(0, -1))?;
        let half = flat.len() / 2;
        tr.next_proposals = Some(flat[half..].to_vec());
        tr.proposals = Some(flat[..half].to_vec());
        Ok(())
    }

    /// Envs pushing now (see [`clock::EnvClock`]).
    pub fn active_envs(&self) -> usize {
        self.clock.active()
    }

    /// Gradient steps owed at the update-to-data ratio: `utd` per vector step once
    /// `learner.learning_starts` env steps are in.
    pub fn grad_steps_due(&self) -> u64 {
        grad_steps_due(&self.cfg, &self.counters, self.clock.active())
    }

    /// Env steps staged but not yet committed (open episodes).
    pub fn staged_steps(&self) -> usize {
        self.stager.staged_steps()
    }

    /// Steps staged in the open episode of `env_id`.
    pub fn staged_for(&self, env_id: u64) -> usize {
        self.stager.episode_len(env_id)
    }

    /// Checks a raw step the way [`Agent::observe_step`] will, without storing anything.
    pub fn check_step(&self, step: &Step<'_>) -> Result<()> {
        Ok(self
            .stager
            .validate(step, step.terminated || step.truncated)?)
    }

    /// Writes the open (unfinished) episodes, so a snapshot can restore them.
    pub fn write_staging(&self, w: &mut impl std::io::Write) -> Result<()> {
        Ok(self.stager.write_to(w)?)
    }

    /// Restores open episodes written by [`Agent::write_staging`].
    pub fn read_staging(&mut self, r: &mut impl std::io::Read) -> Result<()> {
        Ok(self.stager.read_from(r)?)
    }
}

/// Gradient steps owed after `c`'s pushed steps with `envs` envs pushing: `utd` per vector
/// step past the vector step at which `learning_starts` env steps were in (taken at the
/// current env count, so a steady set of envs gives exactly `utd` per `envs * h` steps).
pub fn grad_steps_due(cfg: &Config, c: &Counters, envs: usize) -> u64 {
    let l = &cfg.learner;
    if c.env_steps < l.learning_starts {
        return 0;
    }
    let start = l.learning_starts as f64 * clock::vector_step_increment(envs, cfg.task.horizon);
    let due = (c.vector_steps - start).max(0.0) * l.utd as f64;
    // The tiny slack keeps a float sum like 0.9999999 from owing one step less.
    (due + 1e-6).floor() as u64
}

/// Whether a warm-up of `vector` vector steps and `env` env steps is over after `c`.
pub fn warmed_up(c: &Counters, vector: u64, env: u64) -> bool {
    c.vector_steps + 1e-6 >= vector as f64 && c.env_steps >= env
}

/// The normaliser of an agent with `cfg` trained on `demos`: the file `prior.normalizer`
/// names (the statistics an imported prior was trained with), else bounds fitted on the
/// demos' observations and actions.
pub fn demo_normalizer(cfg: &Config, demos: &[Episode]) -> Result<Normalizer> {
    let (o, a) = (cfg.task.obs_dim, cfg.task.act_dim);
    if !cfg.prior.normalizer.is_empty() {
        return Normalizer::read(Path::new(&cfg.prior.normalizer), o, a, "prior.normalizer");
    }
    let obs: Vec<f32> = demos.iter().flat_map(|d| d.obs.iter().copied()).collect();
    let act: Vec<f32> = demos
        .iter()
        .flat_map(|d| d.actions.iter().copied())
        .collect();
    Normalizer::fit(&obs, o, &act, a)
}

/// Loads `prior.weights` (a prior trained elsewhere, `dice-rl priors import`) into `nets`.
fn load_imported_prior(nets: &mut Nets, cfg: &Config) -> Result<()> {
    let path = Path::new(&cfg.prior.weights);
    if !path.is_file() {
        return Err(DiceError::invalid(
            "prior.weights",
            "an existing safetensors file",
            path.display(),
        ));
    }
    crate::nets::store::load_var_store(&mut nets.prior_vs, path).map_err(|e| match e {
        // Not damage: a file made for another network (names or sizes of prior.*).
        DiceError::Corrupt { reason, .. } => DiceError::invalid(
            "prior.weights",
            format!(
                "the tensors of this config's prior network (prior.width = {}, blocks = {}, \
                 ffn_mult = {}, time_embed_dim = {}, task dims {} / {} x {})",
                cfg.prior.width,
                cfg.prior.blocks,
                cfg.prior.ffn_mult,
                cfg.prior.time_embed_dim,
                cfg.task.obs_dim,
                cfg.task.horizon,
                cfg.task.act_dim
            ),
            format!("{}: {reason}", path.display()),
        ),
        e => e,
    })?;
    finalize_prior(nets, cfg);
    Ok(())
}

/// Switches a frozen prior to its configured sampling precision once its weights are final.
pub fn finalize_prior(nets: &mut Nets, cfg: &Config) {
    if cfg.prior.precision == Precision::Bf16 {
        nets.prior_vs.set_kind(Kind::BFloat16);
    }
}

/// Rows encoded in one pass of the image encoder (bounds its activations' memory).
const ENCODE_TILE: usize = 256;

/// One camera's `[N * image bytes]` images as a uint8 `[N, H, W, C]` tensor on `device`.
pub fn view_tensor(vision: &VisionConfig, view: &[u8], device: Device) -> Tensor {
    let (side, ch) = (vision.image_size as i64, vision.channels as i64);
    Tensor::from_slice(view)
        .view([-1, side, side, ch])
        .to_device(device)
}

/// Checks that `views` holds, for `rows` states, one uint8 `[rows * image bytes]` entry
/// per camera of `vision.cameras`, in that order (none without cameras); errors name
/// `field` and the camera.
pub fn check_views<V: AsRef<[u8]>>(
    vision: &VisionConfig,
    field: &str,
    views: &[V],
    rows: usize,
) -> Result<()> {
    if views.len() != vision.cameras.len() {
        return Err(DiceError::invalid(
            field,
            if vision.enabled() {
                format!(
                    "one image tensor per camera of vision.cameras = {:?}",
                    vision.cameras
                )
            } else {
                "none (this agent has no vision.cameras)".into()
            },
            format!("{} tensors", views.len()),
        ));
    }
    let (side, ch) = (vision.image_size, vision.channels);
    for (cam, v) in vision.cameras.iter().zip(views) {
        let len = v.as_ref().len();
        if len != rows * vision.image_bytes() {
            return Err(DiceError::invalid(
                format!("{field}[{cam}]"),
                format!("{rows} x {side} x {side} x {ch} bytes"),
                format!("{len} bytes"),
            ));
        }
    }
    Ok(())
}

/// The replay shapes implied by an agent config. Each stored proposal is `z` and the base
/// chunk it made, `2 * h * A` floats.
pub fn replay_config(cfg: &Config) -> replay::ReplayConfig {
    replay::ReplayConfig {
        obs_dim: cfg.state_dim(),
        act_dim: cfg.task.act_dim,
        horizon: cfg.task.horizon,
        gamma: cfg.learner.gamma as f32,
        n_step: cfg.learner.n_step,
        capacity: cfg.replay.capacity,
        timeout_as_terminal: cfg.replay.timeout_as_terminal,
        proposals: cfg.replay.proposal_cache,
        proposal_dim: 2 * cfg.chunk_dim(),
    }
}

/// Converts a flat `f32` slice to a `[rows, cols]` tensor on `device`.
pub fn to_tensor(data: &[f32], cols: usize, device: Device) -> Tensor {
    let rows = (data.len() / cols.max(1)) as i64;
    Tensor::from_slice(data)
        .view([rows, cols as i64])
        .to_device(device)
}

/// A `[rows]` tensor on `device`.
pub fn to_tensor1(data: &[f32], device: Device) -> Tensor {
    Tensor::from_slice(data).to_device(device)
}

/// Repeats each row `k` times: `[N, D]` -> `[N*k, D]` (row-major, latents vary fastest).
pub fn repeat_rows(x: &Tensor, k: i64) -> Tensor {
    let s = x.size();
    x.unsqueeze(1)
        .expand([s[0], k, s[1]], false)
        .reshape([s[0] * k, s[1]])
}

/// Reads a float tensor back to the host.
pub fn to_vec(x: &Tensor) -> Result<Vec<f32>> {
    Ok(Vec::try_from(
        x.to_device(Device::Cpu)
            .to_kind(Kind::Float)
            .contiguous()
            .flatten(0, -1),
    )?)
}
