//! One DICE-RL gradient step composed from the equations in `dice.rs`
//! (docs/ALGORITHM.md, "One gradient step").

use super::dice::{self, FilterInputs, HeadReduction};
use super::{repeat_rows, to_tensor, to_tensor1, warmed_up, Agent};
use crate::config::{LearnerConfig, TargetLatents, UpdateCadence};
use crate::error::Result;
use crate::noise;
use crate::optim::clip_grad_norm;
use crate::replay::RatioSchedule;
use crate::schedule::learning_rate;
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
    /// `charts/lr`: the critic's learning rate.
    pub lr: f64,
    /// `charts/actor_lr` (0 when the actor was not updated this step).
    pub actor_lr: f64,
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
            ("charts/actor_lr", self.actor_lr),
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
        let (o, c) = (self.cfg.state_dim(), self.cfg.chunk_dim());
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

    /// `k` of the `M` cached proposals per state, drawn with replacement, from `bank`
    /// `[B, M, 2C]` (z ‖ a_pre). Returns `(z, a_pre)` as `[B*k, C]`.
    fn cached_proposals(&mut self, bank: &Tensor, k: i64) -> (Tensor, Tensor) {
        let c = self.cfg.chunk_dim() as i64;
        let (b, m) = (bank.size()[0], bank.size()[1]);
        let idx = noise::indices(&mut self.rng, (b * k) as usize, m)
            .to_device(self.device)
            .view([b, k, 1])
            .expand([b, k, 2 * c], false);
        let picked = bank.gather(1, &idx, false).reshape([b * k, 2 * c]);
        (picked.narrow(1, 0, c), picked.narrow(1, c, c))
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
        let rows = states.size()[0];
        let z = noise::gaussian_shaped(&mut self.rng, &[rows, c], self.device);
        let a_pre = self.nets.prior.sample(&states, &z)?;
        let (na, nt) = (b * k_a, b * k_t);
        Ok([
            (z.narrow(0, 0, na), a_pre.narrow(0, 0, na)),
            (z.narrow(0, na, nt), a_pre.narrow(0, na, nt)),
        ])
    }

    /// The DICE-RL step: target, actor (with the pre-update critic), critic, Polyak.
    /// Each learning-rate schedule advances with the updates of its own network.
    fn update(&mut self, batch: &DeviceBatch) -> Result<UpdateInfo> {
        let cfg = self.cfg.learner.clone();
        let red = self.draw_reduction();
        let lr = learning_rate(cfg.lr_schedule, cfg.lr, self.counters.grad_steps);
        let actor_lr = learning_rate(cfg.lr_schedule, cfg.lr, self.counters.actor_updates);
        self.actor_opt.lr = actor_lr;
        self.critic_opt.lr = lr;
        let p = self.step_proposals(batch)?;

        // 1. TD target from the target critics on residual-corrected next chunks.
        let y = tch::no_grad(|| self.target_values(batch, &p, red));

        // Critic on buffer actions, with graph: its value also feeds the filter below. The
        // actor step does not touch critic weights, so this graph stays valid for step 3.
        let (q_buffer_heads, logits) = self.nets.q_and_logits(&batch.obs, &batch.actions);
        let critic_loss = match self.nets.critic_support().zip(logits) {
            Some((support, logits)) => dice::critic_loss_hl_gauss(&logits, &y, support),
            None => dice::critic_loss(&q_buffer_heads, &y),
        };
        let q_buffer = red.reduce(&q_buffer_heads.detach());

        // 2. Actor step against the PRE-update critic: the filter and the RL term must score
        // the same critic that produced the TD error this step.
        let actor_due = actor_due(&cfg, self.counters.grad_steps, self.cfg.learner.utd);
        let actor = if actor_due {
            Some(self.actor_update(batch, &p, &q_buffer, red)?)
        } else {
            None
        };

        // 3. Critic step.
        let mut grads = self.nets.critic_grads(&self.critic_opt, &critic_loss);
        let critic_grad_norm = clip_grad_norm(&mut grads, cfg.grad_clip_norm);
        self.critic_opt.step(&grads);
        self.nets.refresh_critic();

        // 4. Polyak update of the target critics, on the actor's cadence (reference).
        if actor_due {
            dice::polyak_update(&self.nets.target_vs, &self.nets.critic_vs, cfg.tau);
            self.nets.refresh_target();
        }
        self.counters.grad_steps += 1;
        self.counters.policy_version += 1;

        // All diagnostics in one device-to-host transfer: the critic's 4, then the actor's 5.
        let (critic_loss, q_mean, target_mean) = (
            critic_loss.detach(),
            q_buffer.mean(Kind::Float),
            y.mean(Kind::Float),
        );
        let mut scalars = vec![&critic_loss, &q_mean, &target_mean, &critic_grad_norm];
        if let Some(a) = &actor {
            scalars.extend([
                &a.rl_loss,
                &a.bc_loss,
                &a.filter_rate,
                &a.residual_rms,
                &a.grad_norm,
            ]);
        }
        let v = host_scalars(&scalars)?;
        let [critic_loss, q_mean, target_mean, critic_grad_norm] =
            v[..4].try_into().expect("4 critic scalars. This is a bug.");
        let mut info = UpdateInfo {
            lr,
            critic_loss,
            q_mean,
            target_mean,
            critic_grad_norm,
            ..Default::default()
        };
        if actor.is_some() {
            [
                info.actor_rl_loss,
                info.actor_bc_loss,
                info.filter_rate,
                info.residual_rms,
                info.actor_grad_norm,
            ] = v[4..].try_into().expect("5 actor scalars. This is a bug.");
            info.actor_updated = true;
            info.actor_lr = actor_lr;
        }
        Ok(info)
    }

    /// The ensemble reduction of this step (a fresh random pair for `random_pair`).
    fn draw_reduction(&mut self) -> HeadReduction {
        let heads = self.nets.heads();
        let pair = if heads >= 2 {
            let i = self.rng.random_range(0..heads);
            (i, (i + self.rng.random_range(1..heads)) % heads)
        } else {
            (0, 0)
        };
        HeadReduction::new(self.cfg.learner.reduction, pair)
    }

    /// Actor and target proposals of this step, from the cache or one fresh prior call.
    fn step_proposals(&mut self, batch: &DeviceBatch) -> Result<StepProposals> {
        let (k_a, k_t) = (
            self.cfg.learner.k_actor as i64,
            self.cfg.learner.k_target as i64,
        );
        let [(z, a_pre), (z_next, a_pre_next)] = match &batch.proposals {
            Some((p, np)) => [
                self.cached_proposals(p, k_a),
                self.cached_proposals(np, k_t),
            ],
            None => self.fresh_proposals(&batch.obs, &batch.next_obs, k_a, k_t)?,
        };
        Ok(StepProposals {
            z,
            a_pre,
            z_next,
            a_pre_next,
        })
    }

    /// `y` `[B]` from the target critics (call under no_grad).
    fn target_values(&self, batch: &DeviceBatch, p: &StepProposals, red: HeadReduction) -> Tensor {
        let (b, k_t) = (batch.obs.size()[0], self.cfg.learner.k_target as i64);
        let s_next = repeat_rows(&batch.next_obs, k_t);
        let a_next = dice::residual_action(
            &p.a_pre_next,
            &self.nets.residual(&s_next, &p.z_next, &p.a_pre_next),
        );
        let heads = self.nets.heads();
        let q_next = self.nets.q_target(&s_next, &a_next).view([heads, b, k_t]);
        let latents = self.cfg.learner.target_latents;
        let chooser = (latents == TargetLatents::DoubleMax)
            .then(|| red.reduce(&self.nets.q(&s_next, &a_next).view([heads, b, k_t])));
        dice::td_target(
            &batch.nstep_return,
            &batch.discount,
            &q_next,
            chooser.as_ref(),
            red,
            latents,
        )
    }

    /// Actor loss `RL + beta * filtered BC` and one Adam step on the actor only (gradients
    /// are taken with respect to actor weights alone, so no critic weight gradient is ever
    /// computed). Returns its diagnostics, still on the device.
    fn actor_update(
        &mut self,
        batch: &DeviceBatch,
        p: &StepProposals,
        q_buffer: &Tensor,
        red: HeadReduction,
    ) -> Result<ActorScalars> {
        let cfg = &self.cfg.learner;
        let (b, k_a, c) = (
            batch.obs.size()[0],
            cfg.k_actor as i64,
            self.cfg.chunk_dim() as i64,
        );
        let s_rep = repeat_rows(&batch.obs, k_a);
        let residual = self.nets.residual(&s_rep, &p.z, &p.a_pre);
        let a_cur = dice::residual_action(&p.a_pre, &residual);
        let q_cur = red.reduce(&self.nets.q(&s_rep, &a_cur)).view([b, k_a]);
        let q_pre = tch::no_grad(|| red.reduce(&self.nets.q(&s_rep, &p.a_pre)).view([b, k_a]));
        let inputs = FilterInputs {
            q_cur: &q_cur.detach(),
            q_pre: &q_pre,
            q_buffer,
            mc_return: &batch.mc_return,
            is_demo: &batch.is_demo,
        };
        let active = cfg.filter
            && warmed_up(
                &self.counters,
                cfg.filter_warmup_vector_steps,
                cfg.filter_warmup_env_steps,
            );
        let filter = dice::bc_filter(
            &inputs,
            cfg.filter_eps,
            cfg.filter_variant,
            active,
            cfg.demo_rows_keep_bc,
        );
        let rl_mask = if cfg.rl_on_online_rows_only {
            -&batch.is_demo + 1.0
        } else {
            batch.is_demo.ones_like()
        };
        let rl = dice::actor_rl_loss(&q_cur, &rl_mask, cfg.q_normalize, cfg.rl_average);
        let bc = dice::bc_loss(
            &a_cur.view([b, k_a, c]),
            &p.a_pre.view([b, k_a, c]),
            &filter,
            cfg.bc_weight,
        );
        let mut grads = self.nets.actor_grads(&self.actor_opt, &(&rl + &bc));
        let gn = clip_grad_norm(&mut grads, cfg.grad_clip_norm);
        self.actor_opt.step(&grads);
        self.nets.refresh_actor();
        self.counters.actor_updates += 1;
        Ok(ActorScalars {
            rl_loss: rl.detach(),
            bc_loss: bc.detach(),
            filter_rate: filter.mean(Kind::Float),
            residual_rms: residual.detach().square().mean(Kind::Float).sqrt(),
            grad_norm: gn,
        })
    }
}

/// The actor step's diagnostics as 0-d device tensors.
struct ActorScalars {
    rl_loss: Tensor,
    bc_loss: Tensor,
    filter_rate: Tensor,
    residual_rms: Tensor,
    grad_norm: Tensor,
}

/// Reads 0-d device tensors back in order, stacked on their device first so it is one
/// host transfer (one sync on CUDA).
fn host_scalars(ts: &[&Tensor]) -> Result<Vec<f64>> {
    let on_device: Vec<Tensor> = ts.iter().map(|t| t.to_kind(Kind::Double)).collect();
    Ok(Vec::try_from(
        Tensor::stack(&on_device, 0).to_device(tch::Device::Cpu),
    )?)
}

/// Whether gradient step `grad_step` (0-based) updates the actor and the targets: every
/// step, or every step of the even rounds, a round being the `utd` steps of one vector step.
pub fn actor_due(cfg: &LearnerConfig, grad_step: u64, utd: usize) -> bool {
    match cfg.update_cadence {
        UpdateCadence::EveryStep => true,
        UpdateCadence::AlternateVectorSteps => (grad_step / utd.max(1) as u64).is_multiple_of(2),
    }
}

/// Latents and base chunks of one step: `[B*K, C]` for the actor, `[B*K_t, C]` for the target.
struct StepProposals {
    z: Tensor,
    a_pre: Tensor,
    z_next: Tensor,
    a_pre_next: Tensor,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::normalize::Normalizer;
    use crate::agent::Nets;
    use crate::config::{Config, Precision};
    use crate::replay::Episode;

    fn small_agent(extra: &[&str]) -> Agent {
        let mut ov: Vec<String> = [
            "actor.hidden=[32, 32]",
            "critic.hidden=[32, 32]",
            "prior.width=32",
            "prior.blocks=1",
            "learner.batch_size=16",
            "learner.k_actor=4",
            "learner.k_target=2",
            "critic.ensemble_size=3",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        ov.extend(extra.iter().map(|s| s.to_string()));
        let cfg = Config::resolve("builtin", &ov).unwrap();
        let mut agent = Agent::new(cfg, tch::Device::Cpu, Normalizer::identity(6, 2)).unwrap();
        let t = 9;
        let obs: Vec<f32> = (0..(t + 1) * 6)
            .map(|i| ((i * 7) % 11) as f32 / 11.0)
            .collect();
        let actions: Vec<f32> = (0..t * 2)
            .map(|i| ((i * 3) % 5) as f32 / 5.0 - 0.5)
            .collect();
        let mut rewards = vec![0.0; t];
        rewards[t - 1] = 1.0;
        let ep = Episode::new(obs, actions, rewards, true);
        agent.add_demos(&[ep.clone(), ep]).unwrap();
        agent
    }

    fn snapshot(vs: &tch::nn::VarStore) -> Vec<(String, Tensor)> {
        let mut v: Vec<_> = vs
            .variables()
            .into_iter()
            .map(|(k, t)| (k, t.copy()))
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    fn max_change(before: &[(String, Tensor)], vs: &tch::nn::VarStore) -> f64 {
        let now = vs.variables();
        before
            .iter()
            .map(|(k, t)| f64::try_from((&now[k] - t).abs().max()).unwrap())
            .fold(0.0, f64::max)
    }

    #[test]
    fn actor_step_changes_no_critic_weight() {
        let mut agent = small_agent(&[]);
        agent
            .replay
            .sample(&mut agent.rng, 16, 1.0, &mut agent.batch)
            .unwrap();
        let batch = agent.device_batch();
        let p = agent.step_proposals(&batch).unwrap();
        let red = HeadReduction::min();
        let q_buffer = tch::no_grad(|| red.reduce(&agent.nets.q(&batch.obs, &batch.actions)));
        let (critic, target, actor) = (
            snapshot(&agent.nets.critic_vs),
            snapshot(&agent.nets.target_vs),
            snapshot(&agent.nets.actor_vs),
        );
        agent.actor_update(&batch, &p, &q_buffer, red).unwrap();
        assert_eq!(max_change(&critic, &agent.nets.critic_vs), 0.0);
        assert_eq!(max_change(&target, &agent.nets.target_vs), 0.0);
        assert!(
            max_change(&actor, &agent.nets.actor_vs) > 0.0,
            "the actor did not move"
        );
    }

    #[test]
    fn every_target_latents_choice_trains() {
        for latents in ["mean", "max", "double_max"] {
            let mut agent = small_agent(&[&format!("learner.target_latents=\"{latents}\"")]);
            let info = agent.train_step().unwrap();
            assert!(
                info.critic_loss.is_finite(),
                "{latents}: {}",
                info.critic_loss
            );
            assert!(info.target_mean.is_finite(), "{latents}");
        }
    }

    #[test]
    fn train_step_moves_critic_and_target_by_polyak() {
        let mut agent = small_agent(&["learner.tau=0.5"]);
        let target = snapshot(&agent.nets.target_vs);
        let info = agent.train_step().unwrap();
        assert!(info.critic_loss.is_finite() && info.actor_updated);
        assert!(max_change(&target, &agent.nets.target_vs) > 0.0);
        assert_eq!(agent.counters.grad_steps, 1);
    }

    #[test]
    fn the_utd_clock_counts_the_envs_that_push_not_the_config() {
        let mut agent = small_agent(&[
            "finetune.num_envs=8",
            "learner.learning_starts=0",
            "learner.utd=3",
        ]);
        let (obs, act) = ([0.1f32; 6], [0.0f32; 2]);
        for i in 0..80 {
            agent
                .observe(i % 2, &obs, &act, 0.0, false, false, &obs)
                .unwrap();
        }
        assert_eq!(agent.active_envs(), 2);
        // 80 steps of 2 envs at h = 4 are 10 vector steps (the very first step, with one
        // env seen, counts 1/4 instead of 1/8): 30 gradient steps at utd 3.
        assert!((agent.counters.vector_steps - 10.125).abs() < 1e-9);
        assert_eq!(agent.grad_steps_due(), 30);
    }

    #[test]
    fn demos_are_cut_at_their_first_reward_unless_switched_off() {
        // A demo of 9 steps with rewards on steps 5 and 9: cut after step 5.
        let mut agent = small_agent(&[]);
        let before = agent.replay.demo.len();
        let t = 9;
        let obs: Vec<f32> = (0..(t + 1) * 6).map(|i| (i % 5) as f32 / 5.0).collect();
        let mut rewards = vec![0.0; t];
        (rewards[4], rewards[8]) = (1.0, 1.0);
        let ep = Episode::new(obs, vec![0.1; t * 2], rewards, false);
        assert_eq!(agent.add_demos(std::slice::from_ref(&ep)).unwrap(), 5);
        assert_eq!(agent.replay.demo.len(), before + 5);
        let mut keep = small_agent(&["replay.demos_end_at_success=false"]);
        assert_eq!(keep.add_demos(&[ep]).unwrap(), 9);
    }

    #[test]
    fn a_bad_demo_among_good_ones_stores_none_of_them() {
        let mut agent = small_agent(&[]);
        let before = agent.replay.demo.len();
        let t = 6;
        let good = Episode::new(
            vec![0.2; (t + 1) * 6],
            vec![0.1; t * 2],
            vec![0.0; t],
            false,
        );
        // One action row short: refused when its transitions are built.
        let bad = Episode::new(
            vec![0.2; (t + 1) * 6],
            vec![0.1; t * 2 - 2],
            vec![0.0; t],
            false,
        );
        assert!(agent.add_demos(&[good.clone(), bad]).is_err());
        assert_eq!(agent.replay.demo.len(), before);
        assert_eq!(agent.add_demos(&[good]).unwrap(), t);
        assert_eq!(agent.replay.demo.len(), before + t);
    }

    #[test]
    fn bf16_learner_keeps_f32_masters_and_tracks_f32_values() {
        let f32_agent = small_agent(&[]);
        let mut bf16_agent = small_agent(&["learner.precision=\"bf16\""]);
        // The masters are initialised exactly as in f32; the copies come on top.
        let masters = snapshot(&f32_agent.nets.critic_vs);
        assert_eq!(max_change(&masters, &bf16_agent.nets.critic_vs), 0.0);
        let native = crate::device::bf16_support(tch::Device::Cpu).native();
        assert_eq!(bf16_agent.nets.bf16(), native);
        let obs = Tensor::rand([64, 6], (Kind::Float, tch::Device::Cpu));
        let chunk = Tensor::rand([64, 8], (Kind::Float, tch::Device::Cpu)) * 2.0 - 1.0;
        let (q32, q16) = (
            f32_agent.nets.q(&obs, &chunk),
            bf16_agent.nets.q(&obs, &chunk),
        );
        assert_eq!(q16.kind(), Kind::Float);
        let err = f64::try_from((&q32 - &q16).abs().max()).unwrap();
        let scale = f64::try_from(q32.abs().max()).unwrap();
        assert!(
            err <= 0.02 * (1.0 + scale),
            "bf16 Q off by {err} (|Q| <= {scale})"
        );
        let actor = snapshot(&bf16_agent.nets.actor_vs);
        let info = bf16_agent.train_step().unwrap();
        assert!(
            info.critic_loss.is_finite() && info.actor_updated,
            "{info:?}"
        );
        for (_, t) in bf16_agent.nets.critic_vs.variables() {
            assert_eq!(t.kind(), Kind::Float);
        }
        assert!(max_change(&masters, &bf16_agent.nets.critic_vs) > 0.0);
        assert!(max_change(&actor, &bf16_agent.nets.actor_vs) > 0.0);
    }

    #[test]
    fn a_bf16_acting_snapshot_holds_bf16_weights_and_matches_the_learners_copies() {
        if !crate::device::bf16_support(tch::Device::Cpu).native() {
            return; // bf16 runs as f32 here: nothing bf16 to compare.
        }
        let both = ["learner.precision=\"bf16\"", "act.precision=\"bf16\""];
        let mut learner = small_agent(&both);
        learner.train_step().unwrap();
        let weights = learner.acting_weights(false);
        for (key, t) in &weights {
            assert_eq!(
                t.kind(),
                Kind::BFloat16,
                "{key} published as {:?}",
                t.kind()
            );
        }
        let mut snap = Nets::for_acting(&learner.cfg, tch::Device::Cpu, Precision::Bf16).unwrap();
        snap.load_acting_weights(&weights).unwrap();
        for (key, t) in snap.critic_vs.variables() {
            assert_eq!(
                t.kind(),
                Kind::BFloat16,
                "snapshot keeps {key} as {:?}",
                t.kind()
            );
        }
        let obs = Tensor::rand([32, 6], (Kind::Float, tch::Device::Cpu));
        let chunk = Tensor::rand([32, 8], (Kind::Float, tch::Device::Cpu)) * 2.0 - 1.0;
        // Same bf16 weights, same ops: the snapshot's Q and residual equal the learner's.
        let dq = (snap.q(&obs, &chunk) - learner.nets.q(&obs, &chunk))
            .abs()
            .max();
        assert_eq!(f64::try_from(dq).unwrap(), 0.0);
        let dr = (snap.residual(&obs, &chunk, &chunk)
            - learner.nets.residual(&obs, &chunk, &chunk))
        .abs()
        .max();
        assert_eq!(f64::try_from(dr).unwrap(), 0.0);
        // An f32 snapshot of the same learner receives f32 masters.
        let mut f32_learner = small_agent(&["learner.precision=\"bf16\""]);
        f32_learner.train_step().unwrap();
        assert!(f32_learner
            .acting_weights(false)
            .iter()
            .all(|(_, t)| t.kind() == Kind::Float));
    }

    #[test]
    fn actor_and_targets_update_on_alternate_rounds() {
        let mut agent = small_agent(&[
            "learner.update_cadence=\"alternate_vector_steps\"",
            "learner.utd=2",
        ]);
        let mut updated = vec![];
        let mut target_moved = vec![];
        for _ in 0..8 {
            let before = snapshot(&agent.nets.target_vs);
            updated.push(agent.train_step().unwrap().actor_updated);
            target_moved.push(max_change(&before, &agent.nets.target_vs) > 0.0);
        }
        let expect = [true, true, false, false, true, true, false, false];
        assert_eq!(updated, expect);
        assert_eq!(target_moved, expect);
        assert_eq!(agent.counters.actor_updates, 4);
        assert_eq!(agent.counters.grad_steps, 8);
    }

    #[test]
    fn each_lr_schedule_follows_its_own_network() {
        let mut agent = small_agent(&[
            "learner.update_cadence=\"alternate_vector_steps\"",
            "learner.lr_schedule={type=\"cosine_restarts\", cycle=4, min_lr=0.0}",
            "learner.lr=1.0",
            "learner.utd=1",
        ]);
        let infos: Vec<UpdateInfo> = (0..4).map(|_| agent.train_step().unwrap()).collect();
        // The critic's schedule steps every gradient step, the actor's every other one.
        let critic: Vec<f64> = infos.iter().map(|i| i.lr).collect();
        let actor: Vec<f64> = infos.iter().map(|i| i.actor_lr).collect();
        let cos = |s: f64| 0.5 * (1.0 + (std::f64::consts::PI * s / 4.0).cos());
        for (got, want) in critic.iter().zip([cos(0.0), cos(1.0), cos(2.0), cos(3.0)]) {
            assert!((got - want).abs() < 1e-9, "{critic:?}");
        }
        assert!((actor[0] - cos(0.0)).abs() < 1e-9 && (actor[2] - cos(1.0)).abs() < 1e-9);
        assert_eq!((actor[1], actor[3]), (0.0, 0.0));
    }

    #[test]
    fn a_histogram_critic_learns_its_targets_and_keeps_q_in_the_support() {
        let mut agent = small_agent(&[
            "critic.value=\"hl_gauss\"",
            "critic.bins=21",
            "learner.lr=0.003",
        ]);
        let (heads, b) = (agent.nets.heads(), 16);
        agent
            .replay
            .sample(&mut agent.rng, b as usize, 1.0, &mut agent.batch)
            .unwrap();
        let batch = agent.device_batch();
        let (q, logits) = agent.nets.q_and_logits(&batch.obs, &batch.actions);
        assert_eq!(
            logits.expect("a histogram critic has logits").size(),
            vec![heads, b, 21]
        );
        assert_eq!(q.size(), vec![heads, b]);
        let first = agent.train_step().unwrap().critic_loss;
        let mut last = first;
        for _ in 0..200 {
            last = agent.train_step().unwrap().critic_loss;
        }
        // A cross-entropy to a fixed-width Gaussian never reaches 0; it must fall.
        assert!(last < 0.7 * first, "critic loss {first} -> {last}");
        let q = agent.nets.q(&batch.obs, &batch.actions);
        let (lo, hi) = (
            f64::try_from(q.min()).unwrap(),
            f64::try_from(q.max()).unwrap(),
        );
        assert!(
            (0.0..=1.0).contains(&lo) && (0.0..=1.0).contains(&hi),
            "Q in [{lo}, {hi}]"
        );
        // The snapshot that acts reads the same histogram means.
        let mut snap = Nets::for_acting(&agent.cfg, tch::Device::Cpu, Precision::F32).unwrap();
        snap.load_acting_weights(&agent.acting_weights(false))
            .unwrap();
        let dq = (snap.q(&batch.obs, &batch.actions) - &q).abs().max();
        assert!(f64::try_from(dq).unwrap() < 1e-5);
    }
}
