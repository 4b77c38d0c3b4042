//! Behaviour-cloning pretraining of a prior on demonstrations: Adam, EMA weights, a held-out
//! validation loss, and periodic checkpoints so an intermediate one can be chosen (the
//! paper finds early-stopped priors finetune best).

use super::Prior;
use crate::config::{PretrainConfig, PretrainSelect};
use crate::error::{DiceError, Result};
use crate::nets::store::{polyak_update, save_var_store};
use crate::nets::vision::{Crop, ImageEncoder};
use crate::noise;
use crate::optim::Adam;
use crate::schedule::ema_decay;
use indicatif::{ProgressBar, ProgressStyle};
use rand::rngs::StdRng;
use rand::SeedableRng;
use std::path::Path;
use tch::nn::VarStore;
use tch::{Kind, Tensor};

/// Normalised `(obs, chunk)` pairs for BC.
pub struct BcData {
    /// `[N, obs_dim]`.
    pub obs: Tensor,
    /// `[N, h*A]`.
    pub chunks: Tensor,
    /// Per camera of a pixel prior, the images of each pair's state: uint8 `[N, H, W, C]`
    /// (none for a state prior).
    pub images: Vec<Tensor>,
}

impl BcData {
    /// The prior's conditioning for rows `idx`: their observations and, with `encoder`,
    /// its features of their images (cropped as `crop` says) after them.
    pub fn condition(
        &self,
        encoder: Option<&ImageEncoder>,
        idx: &Tensor,
        crop: Crop,
        rng: &mut StdRng,
    ) -> Tensor {
        let obs = self.obs.index_select(0, idx);
        match encoder {
            None => obs,
            Some(enc) => {
                let views: Vec<Tensor> =
                    self.images.iter().map(|v| v.index_select(0, idx)).collect();
                Tensor::cat(&[obs, enc.encode(&views, crop, rng)], 1)
            }
        }
    }

    /// Number of pairs.
    pub fn len(&self) -> i64 {
        self.obs.size()[0]
    }

    /// True when there are no pairs.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// What pretraining did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PretrainReport {
    /// `(step, training loss)` at every checkpoint.
    pub train_loss: Vec<(usize, f64)>,
    /// `(step, validation loss of the EMA weights)` at every checkpoint.
    pub val_loss: Vec<(usize, f64)>,
    /// The step whose EMA weights became the prior.
    pub chosen_step: usize,
    /// Steps run: `steps`, or fewer when `patience` stopped pretraining early.
    pub steps_run: usize,
}

/// Progress of pretraining, reported every 1% of the steps and at every checkpoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PretrainTick {
    /// Steps done.
    pub step: usize,
    /// Steps in total.
    pub total: usize,
    /// Mean training loss since the previous tick.
    pub train_loss: f64,
    /// Validation loss of the EMA weights at this step (at checkpoints only).
    pub val_loss: Option<f64>,
}

/// A model under training and its EMA copy (same architecture, separate stores).
pub struct PretrainModels<'a> {
    /// Trained weights.
    pub train_vs: &'a VarStore,
    /// The prior over `train_vs`.
    pub train: &'a dyn Prior,
    /// A pixel prior's image encoder over `train_vs`, trained with it.
    pub train_encoder: Option<&'a ImageEncoder>,
    /// EMA weights: these become the frozen prior.
    pub ema_vs: &'a mut VarStore,
    /// The prior over `ema_vs`.
    pub ema: &'a dyn Prior,
    /// Its image encoder over `ema_vs`.
    pub ema_encoder: Option<&'a ImageEncoder>,
}

/// Mean BC loss of `prior` (with its image `encoder`, centre crops) on `data` with fixed
/// noise (seeded), in batches.
pub fn validation_loss(
    prior: &dyn Prior,
    encoder: Option<&ImageEncoder>,
    data: &BcData,
    seed: u64,
) -> Result<f64> {
    if data.is_empty() {
        return Ok(f64::NAN);
    }
    let mut rng = StdRng::seed_from_u64(seed);
    let batch = if encoder.is_some() { 256 } else { 4096 };
    tch::no_grad(|| {
        let mut total = 0.0;
        let mut start = 0;
        while start < data.len() {
            let n = (data.len() - start).min(batch);
            let idx = Tensor::arange_start(start, start + n, (Kind::Int64, data.obs.device()));
            let cond = data.condition(encoder, &idx, Crop::Center, &mut rng);
            let loss = prior.bc_loss(&cond, &data.chunks.narrow(0, start, n), &mut rng)?;
            total += f64::try_from(loss)? * n as f64;
            start += n;
        }
        Ok(total / data.len() as f64)
    })
}

/// Trains `models.train` on `train`, tracks EMA weights in `models.ema_vs`, evaluates on
/// `val` every `cfg.checkpoint_every` steps, writes the EMA weights of each checkpoint to
/// `prior_step{N}.safetensors` in `ckpt_dir` when given (what `SelectPrior` loads), and
/// leaves the selected EMA weights in `models.ema_vs`.
#[allow(clippy::too_many_arguments)]
pub fn pretrain(
    cfg: &PretrainConfig,
    models: PretrainModels<'_>,
    train: &BcData,
    val: &BcData,
    ckpt_dir: Option<&Path>,
    seed: u64,
    show_progress: bool,
    on_tick: &mut dyn FnMut(&PretrainTick),
) -> Result<PretrainReport> {
    if train.is_empty() {
        return Err(DiceError::FailedPrecondition(
            "pretraining needs at least one demonstration chunk".into(),
        ));
    }
    let mut rng = StdRng::seed_from_u64(seed);
    tch::no_grad(|| models.ema_vs.copy(models.train_vs))?;
    let mut opt = Adam::new(models.train_vs, cfg.lr, 0.0);
    let pb = if show_progress {
        ProgressBar::new(cfg.steps as u64)
    } else {
        ProgressBar::hidden()
    };
    pb.set_style(
        ProgressStyle::with_template("pretrain {bar:30} {pos}/{len} {msg} [{elapsed}<{eta}]")
            .expect("static template. This is a bug."),
    );
    let mut report = PretrainReport {
        train_loss: vec![],
        val_loss: vec![],
        chosen_step: cfg.steps,
        steps_run: cfg.steps,
    };
    let mut best_val = f64::INFINITY;
    let mut stale_checkpoints = 0usize;
    let mut best: Option<(f64, Vec<(String, Tensor)>)> = None;
    let mut running = 0.0;
    let (mut tick_loss, mut tick_n) = (0.0, 0usize);
    let tick_every = (cfg.steps / 100).max(1);
    let n = train.len();
    let device = train.obs.device();
    for step in 1..=cfg.steps {
        let idx = noise::indices(&mut rng, cfg.batch_size, n).to_device(device);
        let cond = train.condition(models.train_encoder, &idx, Crop::Random, &mut rng);
        let loss = models
            .train
            .bc_loss(&cond, &train.chunks.index_select(0, &idx), &mut rng)?;
        let grads = opt.grads(&loss);
        opt.step(&grads);
        let decay = ema_decay(step, cfg.ema_decay, cfg.ema_warmup_power);
        polyak_update(models.ema_vs, models.train_vs, 1.0 - decay);
        let loss = f64::try_from(&loss)?;
        running += loss;
        tick_loss += loss;
        tick_n += 1;
        let mut val_loss = None;
        let mut stop = false;
        if step % cfg.checkpoint_every.max(1) == 0 || step == cfg.steps {
            let every = (step - 1) % cfg.checkpoint_every.max(1) + 1;
            let train_loss = running / every as f64;
            running = 0.0;
            let v = validation_loss(models.ema, models.ema_encoder, val, seed + 1)?;
            report.train_loss.push((step, train_loss));
            report.val_loss.push((step, v));
            val_loss = Some(v);
            pb.set_message(format!("loss {train_loss:.4} val {v:.4}"));
            if let Some(dir) = ckpt_dir {
                save_var_store(models.ema_vs, &dir.join(prior_checkpoint_file(step)))?;
            }
            let keep = if cfg.select_step > 0 {
                step == cfg.select_step
            } else {
                cfg.select == PretrainSelect::BestVal && best.as_ref().is_none_or(|(b, _)| v < *b)
            };
            if v < best_val {
                (best_val, stale_checkpoints) = (v, 0);
            } else {
                stale_checkpoints += 1;
            }
            stop = cfg.patience > 0 && stale_checkpoints >= cfg.patience;
            if keep {
                let snapshot = models
                    .ema_vs
                    .variables()
                    .into_iter()
                    .map(|(k, t)| (k, t.copy()))
                    .collect();
                best = Some((v, snapshot));
                report.chosen_step = step;
            }
        }
        pb.inc(1);
        if step % tick_every == 0 || val_loss.is_some() {
            on_tick(&PretrainTick {
                step,
                total: cfg.steps,
                train_loss: tick_loss / tick_n.max(1) as f64,
                val_loss,
            });
            (tick_loss, tick_n) = (0.0, 0);
        }
        if stop {
            report.steps_run = step;
            if best.is_none() {
                // `select = last`: the weights at the stop are the chosen ones; a kept
                // snapshot (best_val, select_step) stays chosen.
                report.chosen_step = step;
            }
            break;
        }
    }
    pb.finish_and_clear();
    if let Some((_, snapshot)) = best {
        let vars = models.ema_vs.variables();
        tch::no_grad(|| {
            for (k, t) in snapshot {
                if let Some(dst) = vars.get(&k) {
                    dst.shallow_clone().copy_(&t);
                }
            }
        });
    }
    Ok(report)
}

/// The file pretraining writes the EMA weights of step `step` to.
pub fn prior_checkpoint_file(step: usize) -> String {
    format!("prior_step{step}.safetensors")
}

/// The steps of the EMA checkpoints pretraining kept in `dir`, ascending (none when `dir`
/// does not exist).
pub fn pretrain_checkpoint_steps(dir: &Path) -> Vec<usize> {
    let mut steps: Vec<usize> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| {
            let name = e.ok()?.file_name().into_string().ok()?;
            name.strip_prefix("prior_step")?
                .strip_suffix(".safetensors")?
                .parse()
                .ok()
        })
        .collect();
    steps.sort_unstable();
    steps
}
