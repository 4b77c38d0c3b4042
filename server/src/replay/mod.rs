//! Replay: episode staging, overlapping chunk transitions, n-step and Monte-Carlo returns,
//! a flat ring buffer and RLPD demo/online mixing (docs/ALGORITHM.md, section "Data").
//!
//! Everything here is plain Rust over compact `f32` columns; no tensors. Data entering this
//! module is already normalised by the caller.
//!
//! Flow: [`EpisodeStager`] collects steps per environment and hands back a finished
//! [`Episode`]; [`build_chunk_transitions`] turns it into one [`ChunkTransitions`] row per
//! start step; [`ReplayBuffer::insert`] stores them; [`MixedReplay::sample`] fills a
//! preallocated [`Batch`] with demo rows first, then online rows.
//!
//! ```
//! use dice_server::replay::{build_chunk_transitions, Batch, Episode, ReplayBuffer, ReplayConfig};
//!
//! let cfg = ReplayConfig::new(1, 1, 2, 100);
//! let ep = Episode::new(vec![0.0, 1.0, 2.0, 3.0], vec![0.1, 0.2, 0.3], vec![0.0, 0.0, 1.0], true);
//! let tr = build_chunk_transitions(&cfg, &ep)?;
//! assert_eq!(tr.chunk_reward, vec![0.0, 1.0, 1.0]);
//! let mut buf = ReplayBuffer::new(cfg.clone())?;
//! buf.insert(&tr)?;
//! let mut batch = Batch::new(&cfg, 0);
//! buf.gather(&[0, 2], &mut batch)?;
//! assert_eq!(batch.rows, 2);
//! # Ok::<(), dice_server::replay::ReplayError>(())
//! ```

mod buffer;
mod episode;
mod mixing;
mod serial;
mod stager;

#[cfg(test)]
mod tests;

pub use buffer::{Batch, ReplayBuffer};
pub use episode::{
    build_chunk_transitions, chunk_rewards, discounts, effective_nsteps, mc_returns,
    next_obs_indices, nstep_returns, ChunkTransitions, Episode,
};
pub use mixing::{demo_rows, MixedReplay, RatioSchedule};
pub use stager::{EpisodeStager, Step};

use serde::{Deserialize, Serialize};

/// Shapes and return settings shared by staging, transition building and the buffers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayConfig {
    /// Observation width (normalised features). No default.
    pub obs_dim: usize,
    /// Per-step action width `A`. No default.
    pub act_dim: usize,
    /// Chunk length `h` in env steps. No default.
    pub horizon: usize,
    /// Discount per chunk, not per step; 0.99 (docs/ALGORITHM.md "Data").
    pub gamma: f32,
    /// n-step return length in chunks; 3 for Can/Square/Transport, 5 for Tool Hang
    /// (docs/ALGORITHM.md "Data").
    pub n_step: usize,
    /// Ring capacity in transitions; the oldest are evicted first.
    pub capacity: usize,
    /// Treat a time-out like a termination (no bootstrap). The reference code does (true);
    /// false bootstraps on truncation, correct for non-sparse rewards.
    pub timeout_as_terminal: bool,
    /// Prior proposals `M` stored per state (VLA mode / proposal cache); 0 = none.
    pub proposals: usize,
    /// Floats per stored proposal `P`: `h * act_dim` for a bare base chunk (the default of
    /// [`ReplayConfig::new`]), `2 * h * act_dim` for a latent with its chunk `(z, a_pre)`.
    /// Only read when `proposals > 0`.
    pub proposal_dim: usize,
}

impl ReplayConfig {
    /// Config with the given shapes and the reference defaults: gamma 0.99, n = 3,
    /// time-outs as terminal, no stored proposals (each would be one `h * A` chunk)
    /// (docs/ALGORITHM.md "Data").
    pub fn new(obs_dim: usize, act_dim: usize, horizon: usize, capacity: usize) -> Self {
        Self {
            obs_dim,
            act_dim,
            horizon,
            gamma: 0.99,
            n_step: 3,
            capacity,
            timeout_as_terminal: true,
            proposals: 0,
            proposal_dim: horizon * act_dim,
        }
    }

    /// Width of one flattened action chunk: `h * A`.
    pub const fn chunk_width(&self) -> usize {
        self.horizon * self.act_dim
    }

    /// Width of the proposals stored for one state: `M * P` (`M * h * A` for bare chunks).
    pub const fn proposal_width(&self) -> usize {
        self.proposals * self.proposal_dim
    }

    /// Storage per transition in bytes:
    /// `4 * (2*obs_dim + h*A + 4 scalars + 2*M*P)`, i.e. `4 * (2*obs_dim + h*A + 4 + 2*M*h*A)`
    /// for bare-chunk proposals; the scalars are chunk reward, n-step return, discount and MC
    /// return.
    pub const fn bytes_per_transition(&self) -> usize {
        4 * (2 * self.obs_dim + self.chunk_width() + 4 + 2 * self.proposal_width())
    }

    /// Checks that every shape is at least 1 (`proposal_dim` only when `proposals > 0`) and
    /// gamma is a finite number in `[0, 1]`.
    pub fn validate(&self) -> Result<(), ReplayError> {
        let positive = [
            ("obs_dim", self.obs_dim),
            ("act_dim", self.act_dim),
            ("horizon", self.horizon),
            ("n_step", self.n_step),
            ("capacity", self.capacity),
        ];
        for (field, value) in positive {
            if value == 0 {
                return Err(ReplayError::InvalidConfig {
                    field,
                    expected: "at least 1",
                    actual: value.to_string(),
                });
            }
        }
        if self.proposals > 0 && self.proposal_dim == 0 {
            return Err(ReplayError::InvalidConfig {
                field: "proposal_dim",
                expected: "at least 1 when proposals > 0",
                actual: "0".to_string(),
            });
        }
        if !(self.gamma.is_finite() && (0.0..=1.0).contains(&self.gamma)) {
            return Err(ReplayError::InvalidConfig {
                field: "gamma",
                expected: "a finite number in [0, 1]",
                actual: self.gamma.to_string(),
            });
        }
        Ok(())
    }
}

/// Everything that can go wrong in replay; each variant names the offending field.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// A config value is out of range.
    #[error("replay config {field}: expected {expected}, got {actual}")]
    InvalidConfig {
        /// Config field name.
        field: &'static str,
        /// What would have been accepted.
        expected: &'static str,
        /// The value that came in.
        actual: String,
    },
    /// A flat array has the wrong number of elements.
    #[error("{field}: expected length {expected}, got {actual}")]
    Length {
        /// Field name, e.g. `step.obs` or `transitions.discount`.
        field: &'static str,
        /// Expected element count.
        expected: usize,
        /// Element count that came in.
        actual: usize,
    },
    /// A value is NaN or infinite.
    #[error("{field}: expected finite values, got {value} at index {index}")]
    NonFinite {
        /// Field name.
        field: &'static str,
        /// Position of the first bad element.
        index: usize,
        /// The bad value.
        value: f32,
    },
    /// An episode with zero steps was given.
    #[error("episode.rewards: expected at least 1 step, got 0")]
    EmptyEpisode,
    /// Proposals are configured (`proposals > 0`) but none came in.
    #[error(
        "{field}: expected {per_state} prior proposals per state (config proposals > 0), got none"
    )]
    MissingProposals {
        /// Field name.
        field: &'static str,
        /// Configured proposals per state `M`.
        per_state: usize,
    },
    /// Proposals came in but the config stores none (`proposals = 0`).
    #[error("{field}: expected none (config proposals = 0), got some")]
    UnexpectedProposals {
        /// Field name.
        field: &'static str,
    },
    /// A gather index is past the stored rows.
    #[error("replay index: expected < {len}, got {index}")]
    IndexOutOfRange {
        /// The bad index.
        index: usize,
        /// Number of stored rows.
        len: usize,
    },
    /// Sampling asked for rows while both demo and online buffers are empty.
    #[error("replay sample: expected a non-empty demo or online buffer, both are empty")]
    BothEmpty,
    /// A demo mixing ratio outside `[0, 1]` (or NaN).
    #[error("demo ratio: expected a number in [0, 1], got {0}")]
    InvalidRatio(f32),
    /// Demo and online buffers disagree on a shape.
    #[error("mixed replay {field}: demo buffer has {demo}, online buffer has {online}")]
    BufferMismatch {
        /// Config field name.
        field: &'static str,
        /// Value in the demo buffer.
        demo: usize,
        /// Value in the online buffer.
        online: usize,
    },
    /// A replay checkpoint is malformed.
    #[error("replay checkpoint: {0}")]
    Format(String),
    /// Reading or writing a replay checkpoint failed.
    #[error("replay checkpoint I/O: {0}")]
    Io(#[from] std::io::Error),
}

/// Length check shared by every validator: `Err(Length)` naming `field` on mismatch.
fn check_len(field: &'static str, expected: usize, actual: usize) -> Result<(), ReplayError> {
    if expected == actual {
        Ok(())
    } else {
        Err(ReplayError::Length {
            field,
            expected,
            actual,
        })
    }
}

/// Finiteness check: NaN or infinity would silently poison every TD target it touches.
fn check_finite(field: &'static str, values: &[f32]) -> Result<(), ReplayError> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(index) => Err(ReplayError::NonFinite {
            field,
            index,
            value: values[index],
        }),
    }
}

/// Proposal presence and length check: required with `width` elements iff `width > 0`.
fn check_proposals(
    field: &'static str,
    values: Option<&[f32]>,
    per_state: usize,
    expected_len: usize,
) -> Result<(), ReplayError> {
    match (per_state > 0, values) {
        (true, None) => Err(ReplayError::MissingProposals { field, per_state }),
        (false, Some(_)) => Err(ReplayError::UnexpectedProposals { field }),
        (true, Some(v)) => {
            check_len(field, expected_len, v.len())?;
            check_finite(field, v)
        }
        (false, None) => Ok(()),
    }
}
