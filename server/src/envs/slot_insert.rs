//! "Slot insertion 2D": move a point tool around a bar and drop it into a narrow slot.
//!
//! Geometry (defaults; all are [`SlotInsertConfig`] fields):
//! - the tool lives in the box `[-1, 1]^2` and moves `p += step_size * clip(a, -1, 1)`;
//! - a bar spans `x in [gx - 0.35, gx + 0.35]`, `y in [0.0, 0.2]` and blocks motion;
//! - the floor is the line `y = -0.6`, with an opening `x in [gx - 0.03, gx + 0.03]`;
//! - passing the floor inside the opening and reaching `y <= -0.7` is success;
//! - touching the floor outside the opening while moving down jams the tool for good.
//!
//! Observation: `[x, y, gx, jammed (0/1), x - gx, y - floor_y]`.

use super::rng::SplitMix64;
use super::{check, Bounds, Env, EnvError, StepInfo};
use serde::{Deserialize, Serialize};

/// Observation length of [`SlotInsert`].
const OBS_DIM: usize = 6;
/// Action length of [`SlotInsert`].
const ACT_DIM: usize = 2;
/// Stream id of the env's reset RNG (keeps it apart from the expert's stream).
const RESET_STREAM: u64 = 0x5107_1A5E;

/// Parameters of [`SlotInsert`]; every default comes from the built-in task design.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SlotInsertConfig {
    /// Displacement per step at full action, in box units. Default 0.1.
    pub step_size: f32,
    /// Half of the bar's horizontal extent around `gx`. Default 0.35.
    pub bar_half_width: f32,
    /// Bottom edge of the bar (y). Default 0.0.
    pub bar_y_lo: f32,
    /// Top edge of the bar (y). Default 0.2.
    pub bar_y_hi: f32,
    /// Height of the floor line that holds the slot (y). Default -0.6.
    pub floor_y: f32,
    /// Half width of the slot opening around `gx`. Default 0.03.
    pub slot_half_width: f32,
    /// The tool counts as inserted once `y <= success_y`. Default -0.7.
    pub success_y: f32,
    /// Range `[lo, hi)` of the start x. Default [-0.8, 0.8].
    pub start_x: [f32; 2],
    /// Range `[lo, hi)` of the start y; must lie above the bar. Default [0.6, 0.9].
    pub start_y: [f32; 2],
    /// Range `[lo, hi)` of the slot (and bar) centre `gx`. Default [-0.4, 0.4].
    pub goal_x: [f32; 2],
    /// Steps after which an episode is truncated. Default 60.
    pub max_steps: usize,
    /// Success step returns `terminated = false`; the step after returns
    /// `terminated = true` with reward 0. Default false: the success step is terminal.
    pub end_one_step_after_success: bool,
}

impl Default for SlotInsertConfig {
    fn default() -> Self {
        Self {
            step_size: 0.1,
            bar_half_width: 0.35,
            bar_y_lo: 0.0,
            bar_y_hi: 0.2,
            floor_y: -0.6,
            slot_half_width: 0.03,
            success_y: -0.7,
            start_x: [-0.8, 0.8],
            start_y: [0.6, 0.9],
            goal_x: [-0.4, 0.4],
            max_steps: 60,
            end_one_step_after_success: false,
        }
    }
}

impl SlotInsertConfig {
    /// Checks that the geometry is consistent; the error names the first bad field.
    pub fn validate(&self) -> Result<(), EnvError> {
        let in_box = |v: f32| v.is_finite() && (-1.0..=1.0).contains(&v);
        let range_ok = |r: [f32; 2]| in_box(r[0]) && in_box(r[1]) && r[0] <= r[1];
        let (bar_h, hw, g) = (
            self.bar_y_hi - self.bar_y_lo,
            self.slot_half_width,
            self.goal_x,
        );
        // Moves are resolved at the end point, so a step longer than the bar is thick
        // could tunnel through it; the floor is resolved at the crossing and cannot.
        let step_ok = self.step_size > 0.0 && self.step_size <= bar_h;
        check(
            step_ok,
            "step_size",
            format!("in (0, bar height {bar_h}]"),
            self.step_size,
        )?;
        let bar_w_ok = self.bar_half_width > 0.0 && in_box(self.bar_half_width);
        check(bar_w_ok, "bar_half_width", "in (0, 1]", self.bar_half_width)?;
        let floor_ok = in_box(self.floor_y) && self.floor_y > -1.0;
        check(floor_ok, "floor_y", "in (-1, 1]", self.floor_y)?;
        let bar_y_ok = in_box(self.bar_y_hi) && bar_h > 0.0 && self.bar_y_lo > self.floor_y;
        let bar_y = format!("{}/{}", self.bar_y_lo, self.bar_y_hi);
        check(
            bar_y_ok,
            "bar_y_lo/bar_y_hi",
            "floor_y < lo < hi <= 1",
            bar_y,
        )?;
        check(hw > 0.0 && hw < 1.0, "slot_half_width", "in (0, 1)", hw)?;
        let success_ok = in_box(self.success_y) && self.success_y < self.floor_y;
        check(success_ok, "success_y", "in [-1, floor_y)", self.success_y)?;
        let start_x = format!("{:?}", self.start_x);
        check(
            range_ok(self.start_x),
            "start_x",
            "lo <= hi in [-1, 1]",
            start_x,
        )?;
        let start_y_ok = range_ok(self.start_y) && self.start_y[0] > self.bar_y_hi;
        let start_y = format!("{:?}", self.start_y);
        check(start_y_ok, "start_y", "lo <= hi in (bar_y_hi, 1]", start_y)?;
        let goal_ok = range_ok(g) && g[0] - hw >= -1.0 && g[1] + hw <= 1.0;
        check(
            goal_ok,
            "goal_x",
            "lo <= hi, slot inside [-1, 1]",
            format!("{g:?}"),
        )?;
        check(self.max_steps >= 1, "max_steps", ">= 1", self.max_steps)
    }
}

/// The slot-insertion task (task id `"builtin"`); see the module docs for the geometry.
#[derive(Debug, Clone)]
pub struct SlotInsert {
    cfg: SlotInsertConfig,
    x: f32,
    y: f32,
    gx: f32,
    jammed: bool,
    succeeded: bool,
    t: usize,
}

impl SlotInsert {
    /// Builds the task after validating `cfg`; call [`Env::reset`] before stepping.
    pub fn new(cfg: SlotInsertConfig) -> Result<Self, EnvError> {
        cfg.validate()?;
        let gx = 0.5 * (cfg.goal_x[0] + cfg.goal_x[1]);
        let (x, y) = (0.5 * (cfg.start_x[0] + cfg.start_x[1]), cfg.start_y[1]);
        Ok(Self {
            cfg,
            x,
            y,
            gx,
            jammed: false,
            succeeded: false,
            t: 0,
        })
    }

    /// The configuration the task was built with.
    pub fn config(&self) -> &SlotInsertConfig {
        &self.cfg
    }

    /// Starts an episode from a chosen state (for scripted tests and debugging).
    ///
    /// Errors if the tool is outside the box, inside the bar, or not above the floor.
    pub fn reset_to(&mut self, x: f32, y: f32, gx: f32) -> Result<Vec<f32>, EnvError> {
        let ok = |v: f32| v.is_finite() && (-1.0..=1.0).contains(&v);
        if !(ok(x) && ok(y) && ok(gx)) {
            return Err(EnvError::InvalidState(format!(
                "({x}, {y}) with gx {gx} is outside [-1, 1]^2"
            )));
        }
        let old_gx = std::mem::replace(&mut self.gx, gx);
        if self.in_bar(x, y) || y <= self.cfg.floor_y {
            // Leave the current episode untouched on a bad request.
            self.gx = old_gx;
            return Err(EnvError::InvalidState(format!(
                "({x}, {y}) is inside the bar or not above the floor"
            )));
        }
        self.set_start(x, y);
        Ok(self.obs())
    }

    /// Current tool position `(x, y)`.
    pub fn position(&self) -> (f32, f32) {
        (self.x, self.y)
    }

    /// Whether the tool has jammed against the floor this episode.
    pub fn is_jammed(&self) -> bool {
        self.jammed
    }

    fn set_start(&mut self, x: f32, y: f32) {
        (self.x, self.y) = (x, y);
        self.jammed = false;
        self.succeeded = false;
        self.t = 0;
    }

    fn in_bar(&self, x: f32, y: f32) -> bool {
        (x - self.gx).abs() <= self.cfg.bar_half_width
            && (self.cfg.bar_y_lo..=self.cfg.bar_y_hi).contains(&y)
    }

    fn in_opening(&self, x: f32) -> bool {
        (x - self.gx).abs() <= self.cfg.slot_half_width
    }

    /// Moves the tool by one clipped action, resolving the bar, the floor and the slot.
    fn advance(&mut self, ax: f32, ay: f32) {
        let s = self.cfg.step_size;
        let nx = (self.x + s * ax).clamp(-1.0, 1.0);
        let ny = (self.y + s * ay).clamp(-1.0, 1.0);
        // Bar: resolve one axis at a time (x first), keeping the old coordinate on the
        // blocked axis, so the tool slides along the bar instead of sticking to it.
        let nx = if self.in_bar(nx, self.y) { self.x } else { nx };
        let ny = if self.in_bar(nx, ny) { self.y } else { ny };
        let floor = self.cfg.floor_y;
        if self.y > floor && ny <= floor {
            // Judge the crossing point, not the end point: a diagonal move that ends
            // over the slot can still hit the floor beside it.
            let frac = (self.y - floor) / (self.y - ny);
            let x_cross = self.x + (nx - self.x) * frac;
            if !self.in_opening(x_cross) {
                (self.x, self.y, self.jammed) = (x_cross, floor, true);
                return;
            }
        }
        // At or below the floor line the tool is inside the slot: its walls bound x.
        let hw = self.cfg.slot_half_width;
        self.x = if ny <= floor {
            nx.clamp(self.gx - hw, self.gx + hw)
        } else {
            nx
        };
        self.y = ny;
    }

    fn write_obs(&self, out: &mut [f32]) {
        out[0] = self.x;
        out[1] = self.y;
        out[2] = self.gx;
        out[3] = if self.jammed { 1.0 } else { 0.0 };
        out[4] = self.x - self.gx;
        out[5] = self.y - self.cfg.floor_y;
    }

    fn obs(&self) -> Vec<f32> {
        let mut out = vec![0.0; OBS_DIM];
        self.write_obs(&mut out);
        out
    }
}

/// Clips one action entry to `[-1, 1]`; NaN becomes 0 so a bad policy output cannot
/// poison the state.
fn clip_action(a: f32) -> f32 {
    if a.is_nan() {
        0.0
    } else {
        a.clamp(-1.0, 1.0)
    }
}

impl Env for SlotInsert {
    fn obs_dim(&self) -> usize {
        OBS_DIM
    }

    fn act_dim(&self) -> usize {
        ACT_DIM
    }

    fn max_steps(&self) -> usize {
        self.cfg.max_steps
    }

    fn obs_bounds(&self) -> Bounds {
        let [glo, ghi] = self.cfg.goal_x;
        let f = self.cfg.floor_y;
        Bounds {
            lo: vec![-1.0, -1.0, glo, 0.0, -1.0 - ghi, -1.0 - f],
            hi: vec![1.0, 1.0, ghi, 1.0, 1.0 - glo, 1.0 - f],
        }
    }

    fn action_bounds(&self) -> Bounds {
        Bounds {
            lo: vec![-1.0; ACT_DIM],
            hi: vec![1.0; ACT_DIM],
        }
    }

    fn reset(&mut self, seed: u64) -> Vec<f32> {
        let mut rng = SplitMix64::with_stream(seed, RESET_STREAM);
        let c = &self.cfg;
        self.gx = rng.uniform(c.goal_x[0], c.goal_x[1]);
        let x = rng.uniform(c.start_x[0], c.start_x[1]);
        let y = rng.uniform(c.start_y[0], c.start_y[1]);
        self.set_start(x, y);
        self.obs()
    }

    fn step_into(&mut self, action: &[f32], obs_out: &mut [f32]) -> StepInfo {
        assert_eq!(
            action.len(),
            ACT_DIM,
            "SlotInsert: action must have {ACT_DIM} entries"
        );
        assert_eq!(
            obs_out.len(),
            OBS_DIM,
            "SlotInsert: obs_out must have {OBS_DIM} entries"
        );
        self.t += 1;
        let mut reward = 0.0;
        let mut terminated = false;
        if self.succeeded {
            // The state after success is absorbing; this is the "one step after" end.
            terminated = true;
        } else if !self.jammed {
            self.advance(clip_action(action[0]), clip_action(action[1]));
            if !self.jammed && self.y <= self.cfg.success_y {
                self.succeeded = true;
                reward = 1.0;
                terminated = !self.cfg.end_one_step_after_success;
            }
        }
        let truncated = !terminated && self.t >= self.cfg.max_steps;
        self.write_obs(obs_out);
        StepInfo {
            reward,
            terminated,
            truncated,
            success: self.succeeded,
        }
    }
}

#[cfg(test)]
mod tests;
