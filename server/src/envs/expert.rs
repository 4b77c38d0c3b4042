//! Noisy, bimodal scripted expert for [`SlotInsert`](super::SlotInsert).
//!
//! At reset it picks a side of the bar (50/50) and then tracks four waypoints with a
//! saturated proportional controller plus Gaussian action noise:
//! 0. `(gx ± side_offset, approach_y)`: reach the chosen side while staying above the
//!    bar. Not in the original three-waypoint design: without it a start on the far
//!    side cuts across the bar's top and the clean expert gets stuck against it;
//! 1. `(gx ± side_offset, bar centre y)`: drop beside the bar;
//! 2. `(gx, above_slot_y)`: come in above the slot;
//! 3. `(gx, insert_y)`: descend through the slot.
//!
//! The waypoint switches once the tool is within `switch_radius` of it. The two sides
//! make the demonstration data multi-modal; the noise makes the final insertion miss
//! the narrow slot a fair share of the time, which leaves RL something to fix.

use super::rng::SplitMix64;
use super::{check, EnvError, Expert, SlotInsertConfig};
use serde::{Deserialize, Serialize};

/// Stream id of the expert's RNG (keeps it apart from the env's reset stream).
const EXPERT_STREAM: u64 = 0xE8_9E27;

/// Parameters of [`SlotInsertExpert`]; defaults come from the built-in task design.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlotInsertExpertConfig {
    /// Std of the Gaussian noise added to each action entry before clipping. Default 0.3.
    pub noise_std: f32,
    /// Fraction of the remaining distance to cover per step before saturation. Default 0.5.
    pub gain: f32,
    /// Distance to a waypoint at which the next one becomes active. Default 0.03.
    pub switch_radius: f32,
    /// Horizontal offset of the side waypoints from `gx`. Default 0.5.
    pub side_offset: f32,
    /// Height of the approach waypoint, above the bar's top edge. Default 0.35.
    pub approach_y: f32,
    /// Height of the waypoint above the slot. Default -0.45.
    pub above_slot_y: f32,
    /// Height of the final waypoint, below the success depth. Default -0.8.
    pub insert_y: f32,
}

impl Default for SlotInsertExpertConfig {
    fn default() -> Self {
        Self {
            noise_std: 0.3,
            gain: 0.5,
            switch_radius: 0.03,
            side_offset: 0.5,
            approach_y: 0.35,
            above_slot_y: -0.45,
            insert_y: -0.8,
        }
    }
}

/// Which side of the bar the expert goes around in an episode (the demo's mode).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Side {
    /// Around the bar's left end (`gx - side_offset`).
    Left,
    /// Around the bar's right end (`gx + side_offset`).
    Right,
}

/// Number of waypoints the expert tracks.
const N_WAYPOINTS: usize = 4;

/// Scripted expert for [`SlotInsert`](super::SlotInsert); see the module docs.
#[derive(Debug, Clone)]
pub struct SlotInsertExpert {
    cfg: SlotInsertExpertConfig,
    step_size: f32,
    bar_mid_y: f32,
    rng: SplitMix64,
    side: Side,
    waypoint: usize,
}

impl SlotInsertExpert {
    /// Builds the expert for the task `env_cfg`; errors name the bad field.
    pub fn new(env_cfg: &SlotInsertConfig, cfg: SlotInsertExpertConfig) -> Result<Self, EnvError> {
        env_cfg.validate()?;
        let c = &cfg;
        let noise_ok = c.noise_std.is_finite() && c.noise_std >= 0.0;
        check(noise_ok, "noise_std", "finite and >= 0", c.noise_std)?;
        check(
            c.gain.is_finite() && c.gain > 0.0,
            "gain",
            "finite and > 0",
            c.gain,
        )?;
        let radius_ok = c.switch_radius.is_finite() && c.switch_radius > 0.0;
        check(
            radius_ok,
            "switch_radius",
            "finite and > 0",
            c.switch_radius,
        )?;
        let side_ok = c.side_offset > env_cfg.bar_half_width && c.side_offset <= 1.0;
        check(
            side_ok,
            "side_offset",
            "in (bar_half_width, 1]",
            c.side_offset,
        )?;
        let approach_ok = c.approach_y > env_cfg.bar_y_hi && c.approach_y <= 1.0;
        check(approach_ok, "approach_y", "in (bar_y_hi, 1]", c.approach_y)?;
        let above_ok = c.above_slot_y > env_cfg.floor_y && c.above_slot_y < env_cfg.bar_y_lo;
        check(
            above_ok,
            "above_slot_y",
            "in (floor_y, bar_y_lo)",
            c.above_slot_y,
        )?;
        let insert_ok = c.insert_y >= -1.0 && c.insert_y <= env_cfg.success_y;
        check(insert_ok, "insert_y", "in [-1, success_y]", c.insert_y)?;
        Ok(Self {
            cfg,
            step_size: env_cfg.step_size,
            bar_mid_y: 0.5 * (env_cfg.bar_y_lo + env_cfg.bar_y_hi),
            rng: SplitMix64::with_stream(0, EXPERT_STREAM),
            side: Side::Left,
            waypoint: 0,
        })
    }

    /// The side chosen at the last reset.
    pub fn side(&self) -> Side {
        self.side
    }

    /// Index (0..4) of the waypoint currently tracked.
    pub fn waypoint_index(&self) -> usize {
        self.waypoint
    }

    fn waypoint_pos(&self, i: usize, gx: f32) -> (f32, f32) {
        let sx = match self.side {
            Side::Left => gx - self.cfg.side_offset,
            Side::Right => gx + self.cfg.side_offset,
        };
        match i {
            0 => (sx, self.cfg.approach_y),
            1 => (sx, self.bar_mid_y),
            2 => (gx, self.cfg.above_slot_y),
            _ => (gx, self.cfg.insert_y),
        }
    }

    /// Writes the action for `obs` into `out` (two entries, clipped to [-1, 1]).
    ///
    /// # Panics
    /// If `obs` has fewer than 3 entries or `out` does not have 2 (a broken caller).
    pub fn act_into(&mut self, obs: &[f32], out: &mut [f32]) {
        assert_eq!(out.len(), 2, "SlotInsertExpert: out must have 2 entries");
        let (x, y, gx) = (obs[0], obs[1], obs[2]);
        let r2 = self.cfg.switch_radius * self.cfg.switch_radius;
        while self.waypoint + 1 < N_WAYPOINTS {
            let (wx, wy) = self.waypoint_pos(self.waypoint, gx);
            if (wx - x).powi(2) + (wy - y).powi(2) > r2 {
                break;
            }
            self.waypoint += 1;
        }
        let (wx, wy) = self.waypoint_pos(self.waypoint, gx);
        let k = self.cfg.gain / self.step_size;
        for (o, d) in out.iter_mut().zip([wx - x, wy - y]) {
            let clean = (k * d).clamp(-1.0, 1.0);
            let noise = if self.cfg.noise_std > 0.0 {
                self.cfg.noise_std * self.rng.normal() as f32
            } else {
                0.0
            };
            *o = (clean + noise).clamp(-1.0, 1.0);
        }
    }
}

impl Expert for SlotInsertExpert {
    fn reset(&mut self, seed: u64) {
        self.rng = SplitMix64::with_stream(seed, EXPERT_STREAM);
        self.side = if self.rng.coin() {
            Side::Right
        } else {
            Side::Left
        };
        self.waypoint = 0;
    }

    fn act(&mut self, obs: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0; 2];
        self.act_into(obs, &mut out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::super::{Env, SlotInsert};
    use super::*;

    /// Runs one expert episode; returns (success, side, steps).
    fn rollout(noise_std: f32, seed: u64) -> (bool, Side, usize) {
        let env_cfg = SlotInsertConfig::default();
        let mut env = SlotInsert::new(env_cfg.clone()).expect("valid");
        let cfg = SlotInsertExpertConfig {
            noise_std,
            ..Default::default()
        };
        let mut expert = SlotInsertExpert::new(&env_cfg, cfg).expect("valid");
        let mut obs = env.reset(seed);
        expert.reset(seed);
        let mut success = false;
        for t in 1..=env.max_steps() {
            let out = env.step(&expert.act(&obs));
            success |= out.success;
            obs = out.obs;
            if out.terminated || out.truncated {
                return (success, expert.side(), t);
            }
        }
        unreachable!("episodes truncate at max_steps");
    }

    fn success_rate(noise_std: f32, seeds: std::ops::Range<u64>) -> f64 {
        let n = seeds.end - seeds.start;
        seeds.filter(|&s| rollout(noise_std, s).0).count() as f64 / n as f64
    }

    #[test]
    fn clean_expert_succeeds_on_every_seed() {
        // Measured: 10_000 of seeds 0..10_000 succeed (24.1 steps on average, 34 at most).
        for seed in 0..500 {
            let (ok, side, steps) = rollout(0.0, seed);
            assert!(ok, "seed {seed} ({side:?}) failed after {steps} steps");
        }
    }

    #[test]
    fn noisy_expert_picks_both_sides_and_often_succeeds() {
        // Measured over seeds 0..10_000 (noise 0.3): 69.5% success, 30.4% jammed,
        // 0.05% timed out, 49.8% right side, both sides succeed equally often.
        // Seeds 0..500 give 70.2%. Noise 0.1: 99.4%, 0.2: 86.8%, 0.5: 40.8%.
        let runs: Vec<_> = (0..500).map(|s| rollout(0.3, s)).collect();
        let rights = runs.iter().filter(|r| r.1 == Side::Right).count();
        assert!(
            (200..=300).contains(&rights),
            "right side on {rights}/500 seeds"
        );
        for side in [Side::Left, Side::Right] {
            assert!(
                runs.iter().any(|r| r.0 && r.1 == side),
                "no success going {side:?}"
            );
        }
        let rate = runs.iter().filter(|r| r.0).count() as f64 / runs.len() as f64;
        assert!((0.6..0.9).contains(&rate), "noisy success rate {rate}");
    }

    #[test]
    fn noise_lowers_success_rate() {
        assert!(success_rate(0.3, 0..300) < success_rate(0.1, 0..300));
    }

    #[test]
    fn expert_actions_are_clipped_and_reproducible() {
        let env_cfg = SlotInsertConfig::default();
        let mut a =
            SlotInsertExpert::new(&env_cfg, SlotInsertExpertConfig::default()).expect("valid");
        let mut b = a.clone();
        a.reset(11);
        b.reset(11);
        let obs = [0.9, 0.9, -0.4, 0.0, 1.3, 1.5];
        for _ in 0..20 {
            let (u, v) = (a.act(&obs), b.act(&obs));
            assert_eq!(u, v);
            assert!(u.iter().all(|x| (-1.0..=1.0).contains(x)));
        }
    }
}
