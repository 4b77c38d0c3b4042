//! One DICE-RL gradient step composed from the equations in `dice.rs`
//! (ALGORITHM.md, "One gradient step").

use super::dice::{self, FilterInputs, HeadReduction};
use super::schedule::learning_rate;
use super::{repeat_rows, to_tensor, to_tensor1, Agent};
use crate::error::Result;
use crate::optim::clip_grad_norm;
use crate::replay::RatioSchedule;
use rand::Rng;
use serde::Serialize;
use tch::{Kind, Tensor};

/// Diagnostics of one gradient step, under stable names (`critic/loss`, ...).
#[derive(Debug, Clone, Default, Serialize)]
pub struct UpdateInfo {
    /// `critic/loss`: summed per-head MSE.
    pub critic_loss: f64,
    /// `actor/rl_loss` (0 when the actor was not updated this step).
    pub actor_rl_loss: f64,
    /// `actor/bc_loss` (already multiplied by beta).
    pub actor_bc_loss: f64,
    /// `actor/filter_rate`: fraction of (state, latent) pairs whose BC was dropped.
    pub filter_rate: f64,
    /// `actor/residual_rms`: RMS of the residual on the actor batch.
    pub residual_rms: f64,
    /// `q/mean` of the reduced Q on buffer actions.
    pub q_mean: f64,
    /// `q/target_mean`: mean TD target.
    pub target_mean: f64,
    /// `critic/grad_norm` before clipping.
    pub critic_grad_norm: f64,
    /// `actor/grad_norm` before clipping.
    pub actor_grad_norm: f64,
    /// `charts/lr`.
    pub lr: f64,
    /// `charts/demo_ratio` used for this batch.
    pub demo_ratio: f64,
    /// Whether the actor was updated.
    pub actor_updated: bool,
}

impl UpdateInfo {
    /// `(name, value)` pairs for logs and the Stats RPC.
    pub fn named(&self) -> Vec<(&'static str, f64)> {
        vec![
            ("critic/loss", self.critic_loss),
            ("actor/rl_loss", self.actor_rl_loss),
            ("actor/bc_loss", self.actor_bc_loss),
            ("actor/filter_rate", self.filter_rate),
            ("actor/residual_rms", self.residual_rms),
            ("q/mean", self.q_mean),
            ("q/target_mean", self.target_mean),
            ("critic/grad_norm", self.critic_grad_norm),
            ("actor/grad_norm", self.actor_grad_norm),
            ("charts/lr", self.lr),
            ("charts/demo_ratio", self.demo_ratio),
        ]
    }
}

/// A batch on the device.
struct DeviceBatch {
    obs: Tensor,
    actions: Tensor,
    nstep_return: Tensor,
    discount: Tensor,
    next_obs: Tensor,
    mc_return: Tensor,
    is_demo: Tensor,
    /// `[B, M, 2C]` (z ‖ a_pre) when the proposal cache is on.
    proposals: Option<(Tensor, Tensor)>,
}

impl Agent {
    /// The RLPD demo ratio at the current env step.
    pub fn demo_ratio(&self) -> f32 {
        let l = &self.cfg.learner;
        RatioSchedule {
            start: l.ratio_start as f32,
            end: l.ratio_end as f32,
            steps: l.ratio_steps,
        }
        .ratio(self.counters.env_steps)
    }

    /// One gradient step on a fresh mixed batch.
    pub fn train_step(&mut self) -> Result<UpdateInfo> {
        let ratio = self.demo_ratio();
        let b = self.cfg.learner.batch_size;
        self.replay
            .sample(&mut self.rng, b, ratio, &mut self.batch)?;
        let batch = self.device_batch();
        let mut info = self.update(&batch)?;
        info.demo_ratio = ratio as f64;
        Ok(info)
    }

    fn device_batch(&self) -> DeviceBatch {
        let (bt, d) = (&self.batch, self.device);
        let (o, c) = (self.cfg.task.obs_dim, self.cfg.chunk_dim());
        let m = self.cfg.replay.proposal_cache as i64;
        let proposals = (m > 0).then(|| {
            let rows = bt.rows as i64;
            let p = to_tensor(&bt.proposals, 2 * c, d).view([rows, m, 2 * c as i64]);
            let np = to_tensor(&bt.next_proposals, 2 * c, d).view([rows, m, 2 * c as i64]);
            (p, np)
        });
        DeviceBatch {
            obs: to_tensor(&bt.obs, o, d),
            actions: to_tensor(&bt.actions, c, d),
            nstep_return: to_tensor1(&bt.nstep_return, d),
            discount: to_tensor1(&bt.discount, d),
            next_obs: to_tensor(&bt.next_obs, o, d),
            mc_return: to_tensor1(&bt.mc_return, d),
            is_demo: to_tensor1(&bt.is_demo, d),
            proposals,
        }
    }

    /// Latents and base chunks for `k` candidates per state: from the cache when on
    /// (`k` of the `M` stored proposals, drawn with replacement), else fresh prior samples.
    /// Returns `(z, a_pre)` as `[B*k, C]`.
    fn proposals_for(
        &mut self,
        states: &Tensor,
        k: i64,
        cached: Option<&Tensor>,
    ) -> Result<(Tensor, Tensor)> {
        let c = self.cfg.chunk_dim() as i64;
        let b = states.size()[0];
        if let Some(bank) = cached {
            let m = bank.size()[1];
            let idx = Tensor::randint(m, [b, k, 1], (Kind::Int64, self.device))
                .expand([b, k, 2 * c], false);
            let picked = bank.gather(1, &idx, false).reshape([b * k, 2 * c]);
            return Ok((picked.narrow(1, 0, c), picked.narrow(1, c, c)));
        }
        let z = Tensor::randn([b * k, c], (Kind::Float, self.device));
        let a_pre = self.nets.prior.sample(&repeat_rows(states, k), &z)?;
        Ok((z, a_pre))
    }

    /// Fresh-sample proposals for the actor (`k_a` per state) and target (`k_t` per next
    /// state) in ONE prior call, so the ODE runs once per step over all candidates.
    fn fresh_proposals(
        &mut self,
        obs: &Tensor,
        next_obs: &Tensor,
        k_a: i64,
        k_t: i64,
    ) -> Result<[(Tensor, Tensor); 2]> {
        let c = self.cfg.chunk_dim() as i64;
        let b = obs.size()[0];
        let states = Tensor::cat(&[repeat_rows(obs, k_a), repeat_rows(next_obs, k_t)], 0);
        let z = Tensor::randn([states.size()[0], c], (Kind::Float, self.device));
        let a_pre = self.nets.prior.sample(&states, &z)?;
        let (na, nt) = (b * k_a, b * k_t);
        Ok([
            (z.narrow(0, 0, na), a_pre.narrow(0, 0, na)),
            (z.narrow(0, na, nt), a_pre.narrow(0, na, nt)),
        ])
    }

    /// The DICE-RL step: target, actor (with the pre-update critic), critic, Polyak.
    fn update(&mut self, batch: &DeviceBatch) -> Result<UpdateInfo> {
        let cfg = self.cfg.learner.clone();
        let (k_a, k_t) = (cfg.k_actor as i64, cfg.k_target as i64);
        let (b, c) = (batch.obs.size()[0], self.cfg.chunk_dim() as i64);
        let heads = self.nets.heads();
        let pair = if heads >= 2 {
            let i = self.rng.random_range(0..heads);
            let j = (i + self.rng.random_range(1..heads)) % heads;
            (i, j)
        } else {
            (0, 0)
        };
        let red = HeadReduction::new(cfg.reduction, pair);
        let lr = learning_rate(cfg.lr_schedule, cfg.lr, self.counters.grad_steps);
        self.actor_opt.lr = lr;
        self.critic_opt.lr = lr;

        let [(z, a_pre), (z_next, a_pre_next)] = match &batch.proposals {
            Some((p, np)) => [
                self.proposals_for(&batch.obs, k_a, Some(p))?,
                self.proposals_for(&batch.next_obs, k_t, Some(np))?,
            ],
            None => self.fresh_proposals(&batch.obs, &batch.next_obs, k_a, k_t)?,
        };

        // 1. TD target from the target critics on residual-corrected next chunks.
        let y = tch::no_grad(|| {
            let s_next = repeat_rows(&batch.next_obs, k_t);
            let a_next = dice::residual_action(
                &a_pre_next,
                &self.nets.residual(&s_next, &z_next, &a_pre_next),
            );
            let q_next = self.nets.q_target(&s_next, &a_next).view([heads, b, k_t]);
            dice::td_target(&batch.nstep_return, &batch.discount, &q_next, red)
        });

        // Critic on buffer actions, with graph: its value also feeds the filter below. The
        // actor step does not touch critic weights, so this graph stays valid for step 3.
        let q_buffer_heads = self.nets.q(&batch.obs, &batch.actions);
        let critic_loss = dice::critic_loss(&q_buffer_heads, &y);
        let q_buffer = red.reduce(&q_buffer_heads.detach());

        // 2. Actor step against the PRE-update critic (updating the critic first would let
        // the actor chase a target it has not been evaluated on).
        let mut info = UpdateInfo {
            lr,
            ..Default::default()
        };
        let actor_due = self.counters.grad_steps % cfg.actor_update_period.max(1) == 0;
        let mut stats = vec![
            critic_loss.detach(),
            q_buffer.mean(Kind::Float),
            y.mean(Kind::Float),
        ];
        if actor_due {
            let s_rep = repeat_rows(&batch.obs, k_a);
            let residual = self.nets.residual(&s_rep, &z, &a_pre);
            let a_cur = dice::residual_action(&a_pre, &residual);
            let q_cur = red.reduce(&self.nets.q(&s_rep, &a_cur)).view([b, k_a]);
            let q_pre = tch::no_grad(|| red.reduce(&self.nets.q(&s_rep, &a_pre)).view([b, k_a]));
            let filter_active =
                cfg.filter && self.counters.env_steps >= cfg.filter_warmup_env_steps;
            let inputs = FilterInputs {
                q_cur: &q_cur.detach(),
                q_pre: &q_pre,
                q_buffer: &q_buffer,
                mc_return: &batch.mc_return,
                is_demo: &batch.is_demo,
            };
            let filter = dice::bc_filter(
                &inputs,
                cfg.filter_eps,
                cfg.filter_variant,
                filter_active,
                cfg.demo_rows_keep_bc,
            );
            let rl_mask = if cfg.rl_on_online_rows_only {
                -&batch.is_demo + 1.0
            } else {
                batch.is_demo.ones_like()
            };
            let rl = dice::actor_rl_loss(&q_cur, &rl_mask, cfg.q_normalize);
            let bc = dice::bc_loss(
                &a_cur.view([b, k_a, c]),
                &a_pre.view([b, k_a, c]),
                &filter,
                cfg.bc_weight,
            );
            let loss = &rl + &bc;
            let mut grads = self.actor_opt.grads(&loss);
            let gn = clip_grad_norm(&mut grads, cfg.grad_clip_norm);
            self.actor_opt.step(&grads);
            self.counters.actor_updates += 1;
            info.actor_updated = true;
            stats.extend([
                rl.detach(),
                bc.detach(),
                filter.mean(Kind::Float),
                residual.detach().square().mean(Kind::Float).sqrt(),
                gn,
            ]);
        }

        // 3. Critic step.
        let mut grads = self.critic_opt.grads(&critic_loss);
        let cgn = clip_grad_norm(&mut grads, cfg.grad_clip_norm);
        self.critic_opt.step(&grads);
        stats.push(cgn);

        // 4. Polyak update of the target critics.
        dice::polyak_update(&self.nets.target_vs, &self.nets.critic_vs, cfg.tau);
        self.counters.grad_steps += 1;
        self.counters.policy_version += 1;

        // One host transfer for all diagnostics.
        let s: Vec<f64> = Vec::try_from(Tensor::stack(
            &stats
                .iter()
                .map(|t| t.to_kind(Kind::Double).to_device(tch::Device::Cpu))
                .collect::<Vec<_>>(),
            0,
        ))?;
        info.critic_loss = s[0];
        info.q_mean = s[1];
        info.target_mean = s[2];
        if actor_due {
            (
                info.actor_rl_loss,
                info.actor_bc_loss,
                info.filter_rate,
                info.residual_rms,
                info.actor_grad_norm,
            ) = (s[3], s[4], s[5], s[6], s[7]);
        }
        info.critic_grad_norm = *s
            .last()
            .expect("stats always end with the critic grad norm. This is a bug.");
        Ok(info)
    }
}
