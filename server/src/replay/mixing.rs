//! RLPD mixing: every batch holds `round(r(t) * B)` demo rows and the rest online rows, with
//! `r(t)` falling linearly from `r_start` to `r_end` (docs/ALGORITHM.md "Data").

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::{Batch, ReplayBuffer, ReplayError};

/// Linear demo-ratio schedule: `start` at step 0, `end` from step `steps` on.
/// The paper uses `start` 0.5-0.9 and `end` 0.1 (docs/ALGORITHM.md "Data").
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RatioSchedule {
    /// Demo fraction at step 0.
    pub start: f32,
    /// Demo fraction from `steps` on.
    pub end: f32,
    /// Length of the linear decay in steps (`T_ratio`); 0 means `end` throughout.
    pub steps: u64,
}

impl RatioSchedule {
    /// `r(step) = start + (end - start) * min(step / steps, 1)`; `end` when `steps == 0`.
    pub fn ratio(&self, step: u64) -> f32 {
        if self.steps == 0 || step >= self.steps {
            return self.end;
        }
        let frac = step as f64 / self.steps as f64;
        (f64::from(self.start) + (f64::from(self.end) - f64::from(self.start)) * frac) as f32
    }
}

/// Demo rows in a batch of `batch`: `round(ratio * batch)` (halves away from zero), with
/// `ratio` clamped to `[0, 1]` and NaN read as 0. Ignores buffer contents; see
/// [`MixedReplay::demo_rows`] for the empty-buffer rule.
pub fn demo_rows(ratio: f32, batch: usize) -> usize {
    let ratio = if ratio.is_nan() {
        0.0
    } else {
        f64::from(ratio).clamp(0.0, 1.0)
    };
    // ratio in [0, 1], so the product lies in [0, batch] and the cast is exact.
    ((ratio * batch as f64).round() as usize).min(batch)
}

/// A demo buffer and an online buffer sampled together, RLPD style.
#[derive(Debug, Clone, PartialEq)]
pub struct MixedReplay {
    /// Demonstration transitions (rows get `is_demo = 1.0`).
    pub demo: ReplayBuffer,
    /// Online transitions (rows get `is_demo = 0.0`).
    pub online: ReplayBuffer,
}

impl MixedReplay {
    /// Pairs two buffers after checking that their shapes agree.
    pub fn new(demo: ReplayBuffer, online: ReplayBuffer) -> Result<Self, ReplayError> {
        let mixed = Self { demo, online };
        mixed.check_shapes()?;
        Ok(mixed)
    }

    /// Demo and online rows must have the same widths to share one batch.
    fn check_shapes(&self) -> Result<(), ReplayError> {
        let (d, o) = (self.demo.config(), self.online.config());
        let pairs = [
            ("obs_dim", d.obs_dim, o.obs_dim),
            ("act_dim", d.act_dim, o.act_dim),
            ("horizon", d.horizon, o.horizon),
            ("proposals", d.proposals, o.proposals),
            ("proposal_dim", d.proposal_dim, o.proposal_dim),
        ];
        for (field, demo, online) in pairs {
            if demo != online {
                return Err(ReplayError::BufferMismatch {
                    field,
                    demo,
                    online,
                });
            }
        }
        Ok(())
    }

    /// Demo rows for this batch: [`demo_rows`], except all rows are demo when the online
    /// buffer is empty and none are when the demo buffer is empty.
    pub fn demo_rows(&self, ratio: f32, batch: usize) -> usize {
        match (self.demo.is_empty(), self.online.is_empty()) {
            (false, true) => batch,
            (true, _) => 0,
            (false, false) => demo_rows(ratio, batch),
        }
    }

    /// Fills `out` (resized to `batch` rows) with [`MixedReplay::demo_rows`] demo rows first,
    /// then online rows, each drawn uniformly with replacement. Errors if `ratio` is outside
    /// `[0, 1]`, the shapes differ, or both buffers are empty.
    pub fn sample(
        &self,
        rng: &mut impl Rng,
        batch: usize,
        ratio: f32,
        out: &mut Batch,
    ) -> Result<(), ReplayError> {
        if !(0.0..=1.0).contains(&ratio) {
            return Err(ReplayError::InvalidRatio(ratio));
        }
        self.check_shapes()?;
        if self.demo.is_empty() && self.online.is_empty() {
            return Err(ReplayError::BothEmpty);
        }
        let n_demo = self.demo_rows(ratio, batch);
        out.resize(self.online.config(), batch);
        for row in 0..batch {
            // Rows are marked by role, so a demo buffer built with `new` still counts as demo.
            let (buf, demo) = if row < n_demo {
                (&self.demo, true)
            } else {
                (&self.online, false)
            };
            let slot = rng.random_range(0..buf.len());
            buf.write_row(slot, out, row, demo);
        }
        Ok(())
    }
}
