//! Configuration: one serde struct per concern, TOML presets as small diffs over the
//! defaults, and `section.key=value` overrides from the command line.
//!
//! Defaults follow the authors' reference code where it and the paper disagree
//! (docs/ALGORITHM.md); every such choice is a named enum switch.

use crate::error::{DiceError, Result};
use serde::{Deserialize, Serialize};

/// The full, resolved configuration of one agent (stored in every checkpoint manifest).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Master seed: networks, latents, replay sampling and evaluation seeds derive from it.
    pub seed: u64,
    /// Observation/action shapes and the chunk length.
    pub task: TaskConfig,
    /// The frozen generative prior.
    pub prior: PriorConfig,
    /// Behaviour-cloning pretraining of the prior.
    pub pretrain: PretrainConfig,
    /// The residual actor.
    pub actor: ActorConfig,
    /// The critic ensemble.
    pub critic: CriticConfig,
    /// The DICE-RL gradient step.
    pub learner: LearnerConfig,
    /// Replay buffers.
    pub replay: ReplayConfig,
    /// Acting (best-of-N).
    pub act: ActConfig,
    /// The online finetuning loop of `dice demo` / `dice finetune`.
    pub finetune: FinetuneConfig,
    /// Camera observations and the prior's image encoder (none by default).
    pub vision: VisionConfig,
}

/// Shapes of the task.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TaskConfig {
    /// Task id: `builtin` (the pure-Rust slot insertion) or an external name.
    pub name: String,
    /// Observation dimension (flat state or encoder latent). Default 6 (builtin).
    pub obs_dim: usize,
    /// Action dimension per step. Default 2 (builtin).
    pub act_dim: usize,
    /// Chunk length h (steps per chunk). Paper: 4 (Can, Square), 8 (Transport, Tool Hang).
    pub horizon: usize,
}

impl Default for TaskConfig {
    fn default() -> Self {
        Self {
            name: "builtin".into(),
            obs_dim: 6,
            act_dim: 2,
            horizon: 4,
        }
    }
}

/// Which generative family the prior belongs to.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PriorKind {
    /// Rectified flow, forward Euler (default; the paper's main prior).
    Flow,
    /// DDPM training, deterministic DDIM (eta = 0) sampling.
    Diffusion,
    /// Proposals computed by the client (VLA mode); nothing sampled server-side.
    External,
}

/// Floating-point format of a frozen network.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    /// 32-bit floats.
    F32,
    /// bfloat16 weights and activations.
    Bf16,
}

/// The velocity / noise-prediction network of the prior.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PriorNet {
    /// Residual MLP with time-modulated blocks (state tasks).
    ResMlp,
    /// 1D U-Net over the chunk axis with FiLM (pixel tasks in the paper).
    Unet1d,
    /// A TorchScript module trained elsewhere (`prior.torchscript`), frozen: its `forward(t,
    /// obs, x)` is the velocity (flow) or noise estimate (diffusion) on normalised values.
    Torchscript,
}

/// The frozen prior.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PriorConfig {
    /// Generative family. Default flow.
    pub kind: PriorKind,
    /// Compute dtype of the frozen prior at sampling time: `f32` (default) or `bf16`
    /// (matmuls on AMX/tensor cores; the integrator still accumulates in f32).
    pub precision: Precision,
    /// Network. Default res_mlp.
    pub net: PriorNet,
    /// Residual-MLP width. Paper (Can): 512.
    pub width: usize,
    /// Number of time-modulated blocks. Paper (Can): 4 (about 8.6M parameters).
    pub blocks: usize,
    /// Feed-forward expansion inside a block (512 -> 2048 -> 512 is 4).
    pub ffn_mult: usize,
    /// Sinusoidal time-embedding width. Paper: 64.
    pub time_embed_dim: usize,
    /// Euler steps (flow) or DDIM steps (diffusion) at sampling. Paper: 10 state, 20 pixels.
    pub sample_steps: usize,
    /// DDPM training timesteps (diffusion only). Default 100.
    pub diffusion_train_steps: usize,
    /// U-Net base channels. Paper: 128.
    pub unet_base: usize,
    /// U-Net channel multipliers per level. Paper: [1, 2, 2].
    pub unet_mults: Vec<usize>,
    /// With `net = "torchscript"`: the TorchScript file of the network (its `forward(t [N],
    /// obs [N, obs_dim], x [N, h*A]) -> [N, h*A]`, normalised values, t in [0, 1]).
    pub torchscript: String,
    /// A safetensors file with this network's weights trained elsewhere (written by
    /// `dice-rl priors import`): the prior is loaded from it, not pretrained. Empty: none.
    pub weights: String,
    /// A JSON file with the normalisation the imported prior was trained with
    /// (`{"obs": {"lo": [..], "hi": [..]}, "act": {"lo": [..], "hi": [..]}}`), used instead
    /// of bounds fitted on the uploaded demos. Empty: fit on the demos.
    pub normalizer: String,
}

impl PriorConfig {
    /// Whether the prior's weights come from outside (`torchscript` or `weights`): it is
    /// frozen from the start and `Pretrain` only fits the normaliser and fills replay.
    pub fn is_imported(&self) -> bool {
        self.net == PriorNet::Torchscript || !self.weights.is_empty()
    }
}

impl Default for PriorConfig {
    fn default() -> Self {
        Self {
            kind: PriorKind::Flow,
            net: PriorNet::ResMlp,
            width: 512,
            blocks: 4,
            ffn_mult: 4,
            time_embed_dim: 64,
            sample_steps: 10,
            diffusion_train_steps: 100,
            unet_base: 128,
            unet_mults: vec![1, 2, 2],
            precision: Precision::F32,
            torchscript: String::new(),
            weights: String::new(),
            normalizer: String::new(),
        }
    }
}

/// Behaviour-cloning pretraining.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainConfig {
    /// Gradient steps. Default 20000.
    pub steps: usize,
    /// Batch size. Paper: 256 (64 for pixels).
    pub batch_size: usize,
    /// Adam learning rate. Paper: 1e-4.
    pub lr: f64,
    /// Largest EMA decay of the weights used for sampling. Default 0.999.
    pub ema_decay: f64,
    /// EMA warm-up power: the decay at step `t` is `min(ema_decay, 1 - (1 + t)^-power)`,
    /// so it grows from 0 toward `ema_decay` and the random init leaves the average early.
    /// Reference: 0.75. 0 = the constant `ema_decay` from step 1.
    pub ema_warmup_power: f64,
    /// Dropout on the prior network's feed-forward activations while pretraining (the
    /// sampling copy has none). Reference: 0.1. Applies to the `res_mlp` network.
    pub dropout: f64,
    /// Stop once the validation loss has not improved for this many checkpoints
    /// (0 = always run `steps`). Default 0.
    pub patience: usize,
    /// Fraction of demo episodes held out for the validation loss. Default 0.1.
    pub val_fraction: f64,
    /// Steps between validation-loss evaluations and periodic checkpoints. Default 1000.
    pub checkpoint_every: usize,
    /// Which periodic checkpoint to keep as the prior: `last` or `best_val`. Default last.
    pub select: PretrainSelect,
    /// Keep the EMA weights of this checkpoint step instead (early stopping chosen by hand;
    /// a multiple of `checkpoint_every`, at most `steps`). 0 = use `select`.
    pub select_step: usize,
}

/// Which pretraining checkpoint becomes the prior.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum PretrainSelect {
    /// The final EMA weights.
    Last,
    /// The periodic checkpoint with the lowest validation loss.
    BestVal,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        Self {
            steps: 20_000,
            batch_size: 256,
            lr: 1e-4,
            ema_decay: 0.999,
            ema_warmup_power: 0.75,
            dropout: 0.1,
            patience: 0,
            val_fraction: 0.1,
            checkpoint_every: 1000,
            select: PretrainSelect::Last,
            select_step: 0,
        }
    }
}

/// How the residual output is bounded.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(rename_all = "snake_case", tag = "type")]
pub enum ResidualBound {
    /// Linear output (reference code).
    None,
    /// `scale * tanh(x)`.
    Tanh {
        /// Maximum magnitude per coordinate, in normalised action units.
        scale: f64,
    },
}

/// The residual actor `r_theta(s, z)`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    /// Hidden widths. Paper: [1024, 1024, 1024].
    pub hidden: Vec<usize>,
    /// Output bounding. Reference: none.
    pub bound: ResidualBound,
    /// Zero-initialise the output layer so the residual starts at 0. Reference: false.
    pub zero_init: bool,
    /// Also feed the base chunk `pi_pre(s, z)` to the actor. Reference: false.
    pub sees_base_chunk: bool,
}

impl Default for ActorConfig {
    fn default() -> Self {
        Self {
            hidden: vec![1024; 3],
            bound: ResidualBound::None,
            zero_init: false,
            sees_base_chunk: false,
        }
    }
}

/// The critic ensemble.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct CriticConfig {
    /// Hidden widths. Paper: [1024, 1024, 1024].
    pub hidden: Vec<usize>,
    /// Number of heads N_Q. Paper: 10.
    pub ensemble_size: usize,
    /// What a head outputs and how it is trained: one value regressed on the TD target
    /// (reference) or a histogram over `bins` values trained by cross-entropy.
    pub value: CriticValue,
    /// Histogram bins (`value = "hl_gauss"`).
    pub bins: usize,
    /// Lowest value of the histogram's support; TD targets below it are clipped to it.
    pub v_min: f64,
    /// Highest value of the support; TD targets above it are clipped to it.
    pub v_max: f64,
    /// Standard deviation of the Gaussian a target is smeared with, in bin widths.
    pub sigma: f64,
}

impl Default for CriticConfig {
    fn default() -> Self {
        Self {
            hidden: vec![1024; 3],
            ensemble_size: 10,
            value: CriticValue::Scalar,
            bins: 51,
            v_min: 0.0,
            v_max: 1.0,
            sigma: 0.75,
        }
    }
}

/// The critic heads' output.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum CriticValue {
    /// One value per head, MSE to the TD target (reference code).
    Scalar,
    /// Logits over `bins` evenly spaced values in `[v_min, v_max]`; Q is the histogram's
    /// mean, and the loss is the cross-entropy to the TD target smeared by a Gaussian of
    /// width `sigma` bins ("HL-Gauss", Farebrother et al. 2024). Not the reference.
    HlGauss,
}

/// How the ensemble is reduced to one value.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum HeadReductionKind {
    /// Minimum over all heads (reference, everywhere).
    #[default]
    Min,
    /// Mean over heads.
    Mean,
    /// Minimum over a random pair of heads (REDQ / RLPD).
    RandomPair,
}

/// Which action the filter's Monte-Carlo consistency check scores.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum FilterVariant {
    /// `min Q(s, a_buffer) - G_hat(s) < eps` (reference code).
    BufferAction,
    /// `min Q(s, a_cur) - G_hat(s) <= eps` (paper, Eq. 5).
    CurrentAction,
}

/// Learning-rate schedule.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(rename_all = "snake_case", tag = "type")]
pub enum LrSchedule {
    /// Constant learning rate (`learner.lr`).
    Constant,
    /// Cosine annealing with warm restarts (reference code: cycle 1000, floor 1e-6),
    /// stepped once per update of the network it drives.
    CosineRestarts {
        /// Updates per cycle.
        cycle: u64,
        /// Learning rate at the end of a cycle.
        min_lr: f64,
    },
}

/// How the TD target combines its `k_target` next-state latents (after the head reduction).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum TargetLatents {
    /// The mean: the value of the one-latent policy `pi_pre + r` (reference code).
    Mean,
    /// The max: the value of best-of-`k_target`, the kind of policy best-of-N acting
    /// executes (an expected-max-Q target, as in EMaQ). Not the reference.
    Max,
    /// Best-of-`k_target` chosen by the online critic and valued by the target critic
    /// (double Q-learning's answer to the max's overestimation). Not the reference.
    DoubleMax,
}

/// What the RL term of the actor loss is averaged over.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum RlAverage {
    /// The masked per-row term averaged over all B rows, so it weighs `1 - r` of a batch
    /// (reference code).
    Batch,
    /// Averaged over the rows the mask selects (`1 / (1 - r)` times stronger).
    OnlineRows,
}

/// When the actor and the Polyak targets update. A round is the `finetune.utd` gradient
/// steps taken for one vector step (gradient step `g` belongs to round `g / utd`).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum UpdateCadence {
    /// Every gradient step of every other round (rounds 0, 2, 4, ...): reference code.
    AlternateVectorSteps,
    /// Every gradient step.
    EveryStep,
}

/// The DICE-RL gradient step (docs/ALGORITHM.md, "One gradient step").
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LearnerConfig {
    /// Batch size B. Paper: 256.
    pub batch_size: usize,
    /// Discount per chunk. Paper: 0.99.
    pub gamma: f64,
    /// n of the n-step return, in chunks. Paper: 3 (Can/Square/Transport), 5 (Tool Hang).
    pub n_step: usize,
    /// Latents per state in the actor loss. Paper: 16.
    pub k_actor: usize,
    /// Latents per next state in the TD target. Reference: 4.
    pub k_target: usize,
    /// How the TD target combines them: mean or max over the latents. Reference: mean.
    pub target_latents: TargetLatents,
    /// Ensemble reduction for every use. Reference: min.
    pub reduction: HeadReductionKind,
    /// Scale the RL term by `1 / mean|Q|` (detached). Reference: true.
    pub q_normalize: bool,
    /// BC weight beta. Paper: 50-100.
    pub bc_weight: f64,
    /// Use the BC filter at all.
    pub filter: bool,
    /// Filter margin eps (negative). Paper: -0.25 to -0.75.
    pub filter_eps: f64,
    /// Which action the MC check scores. Reference: buffer_action.
    pub filter_variant: FilterVariant,
    /// Vector steps (one act call for all envs: `num_envs * h` env steps) before the
    /// filter may drop BC. Reference: 2000-5000.
    pub filter_warmup_vector_steps: u64,
    /// Env steps before the filter may drop BC (both warm-ups must be over). Default 0.
    pub filter_warmup_env_steps: u64,
    /// Demo rows always keep BC. Reference: true.
    pub demo_rows_keep_bc: bool,
    /// RL term only on online rows (demo rows contribute BC only). Reference: true.
    pub rl_on_online_rows_only: bool,
    /// What the masked RL term is averaged over. Reference: batch.
    pub rl_average: RlAverage,
    /// Adam learning rate (actor and critic). Paper: 1e-4.
    pub lr: f64,
    /// Adam L2 weight decay. Reference: 1e-5.
    pub weight_decay: f64,
    /// Gradient-norm clip. Reference: 1.0.
    pub grad_clip_norm: f64,
    /// Learning-rate schedule of the actor and of the critic, each stepped when its
    /// network updates. Reference: cosine restarts, cycle 1000, floor 1e-6.
    pub lr_schedule: LrSchedule,
    /// When the actor and the target critics update. Reference: alternate vector steps.
    pub update_cadence: UpdateCadence,
    /// Polyak rate of the target critics. Paper: 0.01.
    pub tau: f64,
    /// Compute dtype of the actor, critic and target passes: `f32` (default) or `bf16`
    /// (bf16 copies of the weights for forward and backward; f32 master weights, Adam,
    /// losses and reductions). Runs f32, with a warning, where bf16 would be emulated.
    pub precision: Precision,
    /// RLPD demo ratio at the start. Paper: 0.5-0.9.
    pub ratio_start: f64,
    /// RLPD demo ratio at the end. Paper: 0.1.
    pub ratio_end: f64,
    /// Env steps over which the ratio decays linearly. Paper: 160k-640k.
    pub ratio_steps: u64,
    /// Gradient steps per vector step (update-to-data ratio): what the server's rate
    /// limiter keeps and the actor's cadence counts rounds of. Paper: 10-20.
    pub utd: usize,
    /// Env steps pushed before the first gradient step.
    pub learning_starts: u64,
}

impl Default for LearnerConfig {
    fn default() -> Self {
        Self {
            batch_size: 256,
            gamma: 0.99,
            n_step: 3,
            k_actor: 16,
            k_target: 4,
            target_latents: TargetLatents::Mean,
            reduction: HeadReductionKind::Min,
            q_normalize: true,
            bc_weight: 50.0,
            filter: true,
            filter_eps: -0.5,
            filter_variant: FilterVariant::BufferAction,
            filter_warmup_vector_steps: 2000,
            filter_warmup_env_steps: 0,
            demo_rows_keep_bc: true,
            rl_on_online_rows_only: true,
            rl_average: RlAverage::Batch,
            lr: 1e-4,
            weight_decay: 1e-5,
            grad_clip_norm: 1.0,
            lr_schedule: LrSchedule::CosineRestarts {
                cycle: 1000,
                min_lr: 1e-6,
            },
            update_cadence: UpdateCadence::AlternateVectorSteps,
            tau: 0.01,
            precision: Precision::F32,
            ratio_start: 0.7,
            ratio_end: 0.1,
            ratio_steps: 160_000,
            utd: 10,
            learning_starts: 1000,
        }
    }
}

/// Replay buffers.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ReplayConfig {
    /// Capacity of the online buffer in chunk transitions (FIFO eviction).
    pub capacity: usize,
    /// Treat time-outs as terminal (reference) instead of bootstrapping through them.
    pub timeout_as_terminal: bool,
    /// Prior proposals cached per stored state (0 = fresh samples every step, the default).
    pub proposal_cache: usize,
    /// Cut every demonstration at its first positive reward (that step becomes terminal),
    /// so no row starts from an already-successful state. Reference: true (sparse tasks).
    pub demos_end_at_success: bool,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            capacity: 1_000_000,
            timeout_as_terminal: true,
            proposal_cache: 0,
            demos_end_at_success: true,
        }
    }
}

/// Acting.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ActConfig {
    /// Candidates in best-of-N. Paper: 16.
    pub k: usize,
    /// Vector steps (one act call for all envs) acting with a single latent before
    /// best-of-N. Reference: 1000.
    pub warmup_vector_steps: u64,
    /// Env steps acting with a single latent before best-of-N (both warm-ups must be
    /// over). Default 0.
    pub warmup_env_steps: u64,
    /// Largest K a request may ask for.
    pub max_k: usize,
    /// Compute dtype of the served actor and critic (`Act`): `f32` (default) or `bf16`.
    /// Scores are compared in f32. Runs f32, with a warning, where bf16 would be emulated.
    pub precision: Precision,
}

impl Default for ActConfig {
    fn default() -> Self {
        Self {
            k: 16,
            warmup_vector_steps: 1000,
            warmup_env_steps: 0,
            max_k: 256,
            precision: Precision::F32,
        }
    }
}

/// The online loop run by `dice demo`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct FinetuneConfig {
    /// Parallel environments. Paper: 4-8.
    pub num_envs: usize,
    /// Total env steps of online interaction.
    pub env_steps: u64,
    /// Demonstrations collected from the scripted expert.
    pub demos: usize,
    /// Gaussian noise std of the scripted expert.
    pub demo_noise: f64,
    /// Evaluation episodes (fixed seeds, same for prior and finetuned).
    pub eval_episodes: usize,
    /// Best-of-N acting during evaluation of the finetuned policy.
    pub eval_best_of_n: bool,
}

impl Default for FinetuneConfig {
    fn default() -> Self {
        Self {
            num_envs: 4,
            env_steps: 200_000,
            demos: 20,
            demo_noise: 0.3,
            eval_episodes: 100,
            eval_best_of_n: true,
        }
    }
}

/// Camera observations (the paper's pixel agents). With `cameras` set, every observation is
/// `task.obs_dim` proprio values plus one uint8 `[image_size, image_size, channels]` image
/// per camera; the prior's [`crate::nets::vision::ImageEncoder`] (a ResNet-18 per camera,
/// trained with the prior by BC, frozen afterwards) turns the images into keypoint
/// features, and the actor, critics, prior network and replay see the state `[normalised
/// proprio, features]` ([`Config::state_dim`]).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct VisionConfig {
    /// Camera names, in the order their features are concatenated. Empty (the default):
    /// state observations only.
    pub cameras: Vec<String>,
    /// Height and width of every camera's images. Paper: 96 (Can, Square, Transport).
    pub image_size: usize,
    /// Channels per image (3 for RGB).
    pub channels: usize,
    /// Side of the square crop the encoder sees: random while pretraining, the centre
    /// otherwise; `image_size` for none; at least [`MIN_CROP`]. Paper: 84 from 96 (Can, Square).
    pub crop: usize,
    /// ResNet-18 base width (channels of its first stage; torchvision's is 64).
    pub width: usize,
    /// Spatial-softmax keypoints per camera (two features each). robomimic: 32.
    pub keypoints: usize,
}

impl Default for VisionConfig {
    fn default() -> Self {
        Self {
            cameras: vec![],
            image_size: 96,
            channels: 3,
            crop: 84,
            width: 64,
            keypoints: 32,
        }
    }
}

/// INVALID_ARGUMENT naming `field` unless `n` is positive.
pub fn positive(field: &str, n: usize) -> Result<()> {
    if n == 0 {
        Err(DiceError::invalid(field, "a positive integer", n))
    } else {
        Ok(())
    }
}

/// The smallest `vision.crop`: the image encoder's input is halved five times, and its
/// spatial-softmax head needs a last feature map of at least 2 x 2.
pub const MIN_CROP: usize = 33;

impl VisionConfig {
    /// True when observations carry images.
    pub fn enabled(&self) -> bool {
        !self.cameras.is_empty()
    }

    /// Checks the sizes (positive, a crop the encoder can use) and the camera names
    /// (distinct, non-empty), naming the field.
    pub fn validate(&self) -> Result<()> {
        positive("vision.image_size", self.image_size)?;
        positive("vision.channels", self.channels)?;
        positive("vision.width", self.width)?;
        positive("vision.keypoints", self.keypoints)?;
        // The encoder halves its input five times (stem, max pool, three strided
        // stages): from a crop of 32 or less its last map is 1 x 1, where the spatial
        // softmax's keypoints cannot move, so every image gives the same features.
        if self.crop < MIN_CROP || self.crop > self.image_size {
            return Err(DiceError::invalid(
                "vision.crop",
                format!(
                    "{MIN_CROP} ..= image_size = {} (the encoder's last feature map must \
                     be at least 2 x 2)",
                    self.image_size
                ),
                self.crop,
            ));
        }
        if let Some(dup) = self
            .cameras
            .iter()
            .enumerate()
            .find(|(i, c)| c.is_empty() || self.cameras[..*i].contains(c))
        {
            return Err(DiceError::invalid(
                "vision.cameras",
                "distinct, non-empty camera names",
                format!("{:?} (at {})", dup.1, dup.0),
            ));
        }
        Ok(())
    }

    /// Encoder features per state: `cameras * 2 * keypoints` (0 without cameras).
    pub fn feature_dim(&self) -> usize {
        self.cameras.len() * 2 * self.keypoints
    }

    /// Bytes of one camera's image.
    pub fn image_bytes(&self) -> usize {
        self.image_size * self.image_size * self.channels
    }
}

/// Preset names and their TOML diffs over the defaults.
pub const PRESETS: &[(&str, &str)] = &[
    ("default", ""),
    ("lift", include_str!("../presets/lift.toml")),
    ("can", include_str!("../presets/can.toml")),
    ("square", include_str!("../presets/square.toml")),
    ("transport", include_str!("../presets/transport.toml")),
    ("tool_hang", include_str!("../presets/tool_hang.toml")),
    ("pick-place", include_str!("../presets/pick-place.toml")),
    ("builtin", include_str!("../presets/builtin.toml")),
    ("cpu-small", include_str!("../presets/cpu-small.toml")),
];

impl Config {
    /// Resolves a preset and `section.key=value` overrides into a validated config.
    ///
    /// `preset` may compose presets with `+`, applied left to right over the defaults:
    /// `can+cpu-small` is the Can task preset with the small-network overlay on top.
    pub fn resolve(preset: &str, overrides: &[String]) -> Result<Self> {
        let mut value = toml::Value::try_from(Config::default())
            .map_err(|e| DiceError::FailedPrecondition(format!("default config: {e}")))?;
        for name in preset.split('+').map(str::trim) {
            let diff = PRESETS
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, d)| *d)
                .ok_or_else(|| {
                    let names: Vec<_> = PRESETS.iter().map(|(n, _)| *n).collect();
                    DiceError::invalid(
                        "preset",
                        format!("one of {}, or several joined by '+'", names.join(", ")),
                        preset,
                    )
                })?;
            let diff: toml::Table = toml::from_str(diff)
                .map_err(|e| DiceError::invalid(format!("preset {name}"), "valid TOML", e))?;
            let mut diff = toml::Value::Table(diff);
            rename_keys(&mut diff);
            merge(&mut value, diff);
        }
        for ov in overrides {
            apply_override(&mut value, ov)?;
        }
        // Deserialise with the path of the offending key in the error (`learner.n_step`).
        let cfg: Config = serde_path_to_error::deserialize(value).map_err(|e| {
            DiceError::invalid(
                e.path().to_string(),
                "a known key with a valid value",
                e.inner().message(),
            )
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses a full TOML config (e.g. from a manifest) and validates it.
    pub fn from_toml(text: &str) -> Result<Self> {
        let mut value: toml::Value = toml::from_str(text)
            .map_err(|e| DiceError::invalid("config", "valid TOML config", e))?;
        rename_keys(&mut value);
        let cfg: Config = value
            .try_into()
            .map_err(|e| DiceError::invalid("config", "valid TOML config", e))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The config as TOML text.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("Config serialises to TOML. This is a bug.")
    }

    /// Checks cross-field constraints, naming the field that breaks one.
    pub fn validate(&self) -> Result<()> {
        positive("task.obs_dim", self.task.obs_dim)?;
        positive("task.act_dim", self.task.act_dim)?;
        positive("task.horizon", self.task.horizon)?;
        positive("learner.batch_size", self.learner.batch_size)?;
        positive("learner.n_step", self.learner.n_step)?;
        positive("learner.k_actor", self.learner.k_actor)?;
        positive("learner.k_target", self.learner.k_target)?;
        positive("critic.ensemble_size", self.critic.ensemble_size)?;
        positive("act.k", self.act.k)?;
        positive("prior.sample_steps", self.prior.sample_steps)?;
        if self.prior.kind == PriorKind::External && self.replay.proposal_cache == 0 {
            // The server cannot sample an external prior: TD targets and actor losses read
            // the client's proposals stored with each transition.
            return Err(DiceError::invalid(
                "replay.proposal_cache",
                ">= 1 proposals per state when prior.kind = \"external\"",
                0,
            ));
        }
        let pc = &self.prior;
        if (pc.net == PriorNet::Torchscript) == pc.torchscript.is_empty() {
            return Err(DiceError::invalid(
                "prior.torchscript",
                "a TorchScript file exactly when prior.net = \"torchscript\"",
                format!("{:?} with prior.net = {:?}", pc.torchscript, pc.net),
            ));
        }
        if pc.kind == PriorKind::External && (pc.is_imported() || !pc.normalizer.is_empty()) {
            return Err(DiceError::invalid(
                "prior.kind",
                "flow or diffusion for an imported prior (an external one lives in the client)",
                "external",
            ));
        }
        if pc.net == PriorNet::Torchscript && !pc.weights.is_empty() {
            return Err(DiceError::invalid(
                "prior.weights",
                "empty with prior.net = \"torchscript\" (the module holds its weights)",
                &pc.weights,
            ));
        }
        let c = &self.critic;
        if c.value == CriticValue::HlGauss {
            if c.bins < 2 {
                return Err(DiceError::invalid(
                    "critic.bins",
                    ">= 2 with critic.value = \"hl_gauss\"",
                    c.bins,
                ));
            }
            if !(c.v_min.is_finite() && c.v_max.is_finite() && c.v_min < c.v_max) {
                return Err(DiceError::invalid(
                    "critic.v_min/v_max",
                    "finite values with v_min < v_max",
                    format!("{} / {}", c.v_min, c.v_max),
                ));
            }
            if !(c.sigma.is_finite() && c.sigma > 0.0) {
                return Err(DiceError::invalid(
                    "critic.sigma",
                    "> 0 (bin widths)",
                    c.sigma,
                ));
            }
        }
        if self.learner.reduction == HeadReductionKind::RandomPair && self.critic.ensemble_size < 2
        {
            return Err(DiceError::invalid(
                "critic.ensemble_size",
                ">= 2 for random_pair",
                self.critic.ensemble_size,
            ));
        }
        if !(0.0..=1.0).contains(&self.learner.ratio_start)
            || !(0.0..=1.0).contains(&self.learner.ratio_end)
        {
            return Err(DiceError::invalid(
                "learner.ratio_start/ratio_end",
                "values in [0, 1]",
                format!("{} / {}", self.learner.ratio_start, self.learner.ratio_end),
            ));
        }
        if self.prior.net == PriorNet::Unet1d {
            let down = 1usize << self.prior.unet_mults.len().saturating_sub(1);
            if !self.task.horizon.is_multiple_of(down) {
                return Err(DiceError::invalid(
                    "task.horizon",
                    format!(
                        "a multiple of {down} for a {}-level U-Net",
                        self.prior.unet_mults.len()
                    ),
                    self.task.horizon,
                ));
            }
        }
        let p = &self.pretrain;
        if p.select_step > 0
            && (p.select_step > p.steps || !p.select_step.is_multiple_of(p.checkpoint_every.max(1)))
        {
            return Err(DiceError::invalid(
                "pretrain.select_step",
                format!(
                    "a multiple of checkpoint_every = {} up to steps = {}",
                    p.checkpoint_every, p.steps
                ),
                p.select_step,
            ));
        }
        let v = &self.vision;
        if v.enabled() {
            v.validate()?;
            if self.prior.kind == PriorKind::External || self.prior.is_imported() {
                return Err(DiceError::invalid(
                    "vision.cameras",
                    "empty with an external or imported prior (its client or file encodes \
                     images; send the latent as obs)",
                    format!("{:?}", v.cameras),
                ));
            }
        }
        if self.act.k > self.act.max_k {
            return Err(DiceError::invalid(
                "act.k",
                format!("<= act.max_k = {}", self.act.max_k),
                self.act.k,
            ));
        }
        Ok(())
    }

    /// Width of the state the actor, critics, prior network and replay see: `task.obs_dim`
    /// plus the image encoder's features ([`VisionConfig::feature_dim`]).
    pub fn state_dim(&self) -> usize {
        self.task.obs_dim + self.vision.feature_dim()
    }

    /// Flat chunk width `h * A`.
    pub fn chunk_dim(&self) -> usize {
        self.task.horizon * self.task.act_dim
    }

    /// Proposals per state a client sends with every demo and pushed step: the replay's
    /// `proposal_cache` (M) when the prior is external, else 0 (a server-side prior makes
    /// its own when an episode is committed). The one home of that rule.
    pub fn client_proposals(&self) -> usize {
        if self.prior.kind == PriorKind::External {
            self.replay.proposal_cache
        } else {
            0
        }
    }
}

/// Recursively merges `over` into `base` (tables merge, everything else replaces).
fn merge(base: &mut toml::Value, over: toml::Value) {
    match (base, over) {
        (toml::Value::Table(b), toml::Value::Table(o)) => {
            for (k, v) in o {
                match b.get_mut(&k) {
                    Some(slot) => merge(slot, v),
                    None => {
                        b.insert(k, v);
                    }
                }
            }
        }
        (slot, v) => *slot = v,
    }
}

/// Keys that moved, `(old, new)`: presets, overrides and saved configs that still use the
/// old name are read as the new one, with a warning.
pub const RENAMED_KEYS: [(&str, &str); 2] = [
    ("finetune.utd", "learner.utd"),
    ("finetune.learning_starts", "learner.learning_starts"),
];

/// The current name of a (possibly renamed) dotted key.
fn current_key(path: &str) -> &str {
    match RENAMED_KEYS.iter().find(|(old, _)| *old == path) {
        Some((old, new)) => {
            tracing::warn!("config key {old} is now {new}; please use the new name");
            new
        }
        None => path,
    }
}

/// Moves renamed keys of a config tree to their new place (a value set under both names
/// keeps the old name's, which is the one its author wrote last).
fn rename_keys(value: &mut toml::Value) {
    for (old, _) in RENAMED_KEYS {
        let (section, key) = old.split_once('.').expect("dotted key. This is a bug.");
        let moved = value
            .get_mut(section)
            .and_then(toml::Value::as_table_mut)
            .and_then(|t| t.remove(key));
        if let Some(v) = moved {
            merge(value, nested(current_key(old), v));
        }
    }
}

/// `v` under the dotted `path`: `a.b` -> `{ a = { b = v } }`.
fn nested(path: &str, v: toml::Value) -> toml::Value {
    path.rsplit('.').fold(v, |inner, key| {
        let mut t = toml::Table::new();
        t.insert(key.to_string(), inner);
        toml::Value::Table(t)
    })
}

/// Applies one `section.key=value` override; the value is TOML (`50`, `true`, `"min"`,
/// `[256, 256]`), and a bare word is taken as a string.
fn apply_override(value: &mut toml::Value, ov: &str) -> Result<()> {
    let (path, raw) = ov
        .split_once('=')
        .ok_or_else(|| DiceError::invalid("override", "section.key=value", ov))?;
    let path = current_key(path.trim());
    let parsed = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()));
    merge(value, nested(path, parsed));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_imported_prior_is_checked_for_its_keys() {
        let err = |o: &[&str]| {
            let o: Vec<String> = o.iter().map(|s| s.to_string()).collect();
            Config::resolve("builtin", &o).unwrap_err().to_string()
        };
        let e = err(&[r#"prior.net="torchscript""#]);
        assert!(e.contains("prior.torchscript"), "{e}");
        let e = err(&[r#"prior.torchscript="p.pt""#]);
        assert!(
            e.contains("prior.torchscript") && e.contains("ResMlp"),
            "{e}"
        );
        let e = err(&[
            r#"prior.net="torchscript""#,
            r#"prior.torchscript="p.pt""#,
            r#"prior.weights="w.safetensors""#,
        ]);
        assert!(e.contains("prior.weights"), "{e}");
        let e = err(&[
            r#"prior.kind="external""#,
            "replay.proposal_cache=4",
            r#"prior.weights="w.safetensors""#,
        ]);
        assert!(e.contains("prior.kind"), "{e}");
        let ok = Config::resolve("builtin", &[r#"prior.weights="w.safetensors""#.into()]).unwrap();
        assert!(ok.prior.is_imported());
        assert!(!Config::default().prior.is_imported());
    }

    #[test]
    fn renamed_keys_still_read_as_the_new_ones() {
        let cfg = Config::resolve("builtin", &["finetune.utd=3".into()]).unwrap();
        assert_eq!(cfg.learner.utd, 3);
        let cfg = Config::resolve("builtin", &["learner.learning_starts=7".into()]).unwrap();
        assert_eq!(cfg.learner.learning_starts, 7);
        // A saved config from before the move loads with its values.
        let mut old: toml::Value = toml::from_str(&Config::default().to_toml()).unwrap();
        let learner = old["learner"].as_table_mut().unwrap();
        learner.remove("utd");
        learner.remove("learning_starts");
        let ft = old["finetune"].as_table_mut().unwrap();
        ft.insert("utd".into(), toml::Value::Integer(5));
        ft.insert("learning_starts".into(), toml::Value::Integer(9));
        let cfg = Config::from_toml(&toml::to_string(&old).unwrap()).unwrap();
        assert_eq!((cfg.learner.utd, cfg.learner.learning_starts), (5, 9));
        // Neither name is unknown; a misspelling still is.
        assert!(Config::resolve("builtin", &["finetune.utdd=3".into()]).is_err());
    }

    #[test]
    fn every_preset_resolves() {
        for (name, _) in PRESETS {
            Config::resolve(name, &[]).unwrap_or_else(|e| panic!("preset {name}: {e}"));
        }
    }

    #[test]
    fn overrides_set_nested_keys_and_enums() {
        let cfg = Config::resolve(
            "can",
            &[
                "learner.bc_weight=75".into(),
                "learner.reduction=mean".into(),
                "actor.hidden=[64, 64]".into(),
            ],
        )
        .unwrap();
        assert_eq!(cfg.learner.bc_weight, 75.0);
        assert_eq!(cfg.learner.reduction, HeadReductionKind::Mean);
        assert_eq!(cfg.actor.hidden, vec![64, 64]);
    }

    #[test]
    fn unknown_override_key_is_rejected_with_its_name() {
        let err = Config::resolve("default", &["learner.bc_wieght=1".into()]).unwrap_err();
        assert!(err.to_string().contains("bc_wieght"), "{err}");
    }

    #[test]
    fn paper_presets_match_the_appendix_table() {
        let sq = Config::resolve("square", &[]).unwrap();
        assert_eq!(
            (
                sq.learner.ratio_start,
                sq.learner.ratio_steps,
                sq.learner.filter_eps
            ),
            (0.5, 320_000, -0.25)
        );
        let th = Config::resolve("tool_hang", &[]).unwrap();
        assert_eq!(
            (th.learner.n_step, th.prior.sample_steps, th.task.horizon),
            (5, 20, 8)
        );
    }

    #[test]
    fn presets_compose_left_to_right() {
        let cfg = Config::resolve("can+cpu-small", &[]).unwrap();
        let (can, small) = (
            Config::resolve("can", &[]).unwrap(),
            Config::resolve("cpu-small", &[]).unwrap(),
        );
        assert_eq!(cfg.task, can.task);
        assert_eq!(cfg.learner, can.learner);
        assert_eq!(cfg.critic, small.critic);
        assert_eq!(cfg.prior.width, small.prior.width);
        let err = Config::resolve("can+nope", &[]).unwrap_err().to_string();
        assert!(
            err.contains("can+nope") && err.contains("cpu-small"),
            "{err}"
        );
    }

    #[test]
    fn defaults_follow_the_reference_code() {
        let cfg = Config::default();
        let l = &cfg.learner;
        assert_eq!(
            (l.filter_warmup_vector_steps, l.filter_warmup_env_steps),
            (2000, 0)
        );
        assert_eq!(
            (cfg.act.warmup_vector_steps, cfg.act.warmup_env_steps),
            (1000, 0)
        );
        assert_eq!(l.rl_average, RlAverage::Batch);
        assert_eq!(l.update_cadence, UpdateCadence::AlternateVectorSteps);
        assert_eq!(
            l.lr_schedule,
            LrSchedule::CosineRestarts {
                cycle: 1000,
                min_lr: 1e-6
            }
        );
        assert!(cfg.replay.demos_end_at_success);
        assert_eq!(
            (cfg.pretrain.dropout, cfg.pretrain.ema_warmup_power),
            (0.1, 0.75)
        );
    }

    #[test]
    fn config_round_trips_through_toml() {
        let cfg = Config::resolve("builtin", &[]).unwrap();
        assert_eq!(Config::from_toml(&cfg.to_toml()).unwrap(), cfg);
    }
}
