//! Fixed-capacity ring of chunk transitions in flat `f32` columns, with FIFO eviction.

use rand::Rng;

use super::{ChunkTransitions, ReplayConfig, ReplayError};

/// A batch of rows in the same column layout as the buffer; preallocate once with
/// [`Batch::new`] and refill it with [`ReplayBuffer::gather`] or `MixedReplay::sample`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Batch {
    /// Number of rows `B`.
    pub rows: usize,
    /// `s_t`, `[B * obs_dim]`.
    pub obs: Vec<f32>,
    /// Buffer action chunks, `[B * h * act_dim]`.
    pub actions: Vec<f32>,
    /// Undiscounted chunk rewards `R_t`, `[B]`.
    pub chunk_reward: Vec<f32>,
    /// n-step returns, `[B]`.
    pub nstep_return: Vec<f32>,
    /// Bootstrap discounts `gamma^{n_eff} * (1 - done)`, `[B]`.
    pub discount: Vec<f32>,
    /// Bootstrap observations, `[B * obs_dim]`.
    pub next_obs: Vec<f32>,
    /// Monte-Carlo returns `G_hat(s_t)`, `[B]`.
    pub mc_return: Vec<f32>,
    /// Proposals for `s_t`, `[B * M * P]` (empty when `M = 0`).
    pub proposals: Vec<f32>,
    /// Proposals for `next_obs`, same shape.
    pub next_proposals: Vec<f32>,
    /// 1.0 for rows from demonstrations, 0.0 for online rows, `[B]`.
    pub is_demo: Vec<f32>,
}

impl Batch {
    /// Zero-filled batch of `rows` rows with the shapes of `cfg`.
    pub fn new(cfg: &ReplayConfig, rows: usize) -> Self {
        let mut batch = Self::default();
        batch.resize(cfg, rows);
        batch
    }

    /// Resizes every column for `rows` rows of `cfg`'s shapes; reuses the allocations, so a
    /// batch kept at one size never reallocates.
    pub fn resize(&mut self, cfg: &ReplayConfig, rows: usize) {
        self.rows = rows;
        for (column, width) in self.columns_mut(cfg) {
            column.resize(rows * width, 0.0);
        }
        self.is_demo.resize(rows, 0.0);
    }

    /// The stored columns (all but `is_demo`) with their widths, in storage order.
    fn columns_mut(&mut self, cfg: &ReplayConfig) -> [(&mut Vec<f32>, usize); 9] {
        let (o, c, p) = (cfg.obs_dim, cfg.chunk_width(), cfg.proposal_width());
        [
            (&mut self.obs, o),
            (&mut self.actions, c),
            (&mut self.chunk_reward, 1),
            (&mut self.nstep_return, 1),
            (&mut self.discount, 1),
            (&mut self.next_obs, o),
            (&mut self.mc_return, 1),
            (&mut self.proposals, p),
            (&mut self.next_proposals, p),
        ]
    }
}

/// Flat storage, one `Vec<f32>` per column, `slots * width` long; grows until full.
#[derive(Debug, Clone, Default, PartialEq)]
pub(super) struct Columns {
    pub(super) data: [Vec<f32>; 9],
}

/// Column widths in storage order (matches [`Batch::columns_mut`]).
pub(super) fn widths(cfg: &ReplayConfig) -> [usize; 9] {
    let (o, c, p) = (cfg.obs_dim, cfg.chunk_width(), cfg.proposal_width());
    [o, c, 1, 1, 1, o, 1, p, p]
}

/// Fixed-capacity ring buffer of chunk transitions; the oldest rows are evicted first.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayBuffer {
    pub(super) cfg: ReplayConfig,
    pub(super) demo: bool,
    pub(super) cols: Columns,
    /// Rows stored, `<= capacity`.
    pub(super) len: usize,
    /// Slot the next row goes to.
    pub(super) next: usize,
    pub(super) total_inserted: u64,
}

impl ReplayBuffer {
    /// Empty buffer for online transitions.
    pub fn new(cfg: ReplayConfig) -> Result<Self, ReplayError> {
        cfg.validate()?;
        Ok(Self {
            cfg,
            demo: false,
            cols: Columns::default(),
            len: 0,
            next: 0,
            total_inserted: 0,
        })
    }

    /// Empty buffer whose rows are marked `is_demo = 1.0` when gathered.
    pub fn new_demo(cfg: ReplayConfig) -> Result<Self, ReplayError> {
        let mut buf = Self::new(cfg)?;
        buf.demo = true;
        Ok(buf)
    }

    /// The buffer's config.
    pub fn config(&self) -> &ReplayConfig {
        &self.cfg
    }

    /// True for a demo buffer.
    pub fn is_demo(&self) -> bool {
        self.demo
    }

    /// Rows currently stored.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when no rows are stored.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Maximum rows stored.
    pub fn capacity(&self) -> usize {
        self.cfg.capacity
    }

    /// Rows ever inserted, including evicted ones.
    pub fn total_inserted(&self) -> u64 {
        self.total_inserted
    }

    /// Bytes stored per transition: `4 * (2*obs_dim + h*A + 4 + 2*M*P)`, see
    /// [`ReplayConfig::bytes_per_transition`].
    pub const fn bytes_per_transition(&self) -> usize {
        self.cfg.bytes_per_transition()
    }

    /// Slot of the `k`-th oldest stored row (`k < len`), e.g. to read rows in insertion order.
    pub fn chronological_slot(&self, k: usize) -> Option<usize> {
        if k >= self.len {
            return None;
        }
        let oldest = if self.len < self.cfg.capacity {
            0
        } else {
            self.next
        };
        Some((oldest + k) % self.cfg.capacity)
    }

    /// Inserts every row of `tr`, evicting the oldest rows once full. Validation is
    /// all-or-nothing: on error nothing is inserted. Proposals are required iff
    /// `cfg.proposals > 0`.
    pub fn insert(&mut self, tr: &ChunkTransitions) -> Result<(), ReplayError> {
        tr.validate(&self.cfg)?;
        let no_proposals: &[f32] = &[];
        let sources: [&[f32]; 9] = [
            &tr.obs,
            &tr.actions,
            &tr.chunk_reward,
            &tr.nstep_return,
            &tr.discount,
            &tr.next_obs,
            &tr.mc_return,
            tr.proposals.as_deref().unwrap_or(no_proposals),
            tr.next_proposals.as_deref().unwrap_or(no_proposals),
        ];
        let widths = widths(&self.cfg);
        // Rows that would be evicted by later rows of the same call are skipped.
        let skip = tr.len.saturating_sub(self.cfg.capacity);
        for row in skip..tr.len {
            let slot = self.next;
            for ((col, src), &w) in self.cols.data.iter_mut().zip(sources).zip(&widths) {
                let values = &src[row * w..(row + 1) * w];
                if slot * w == col.len() {
                    col.extend_from_slice(values);
                } else {
                    col[slot * w..(slot + 1) * w].copy_from_slice(values);
                }
            }
            self.next = (slot + 1) % self.cfg.capacity;
            self.len = (self.len + 1).min(self.cfg.capacity);
        }
        self.total_inserted += tr.len as u64;
        Ok(())
    }

    /// Writes the rows at slots `idx` (each `< len`) into `out`, resized to `idx.len()` rows;
    /// `is_demo` is 1.0 for a demo buffer. On a bad index `out` is left untouched.
    pub fn gather(&self, idx: &[usize], out: &mut Batch) -> Result<(), ReplayError> {
        if let Some(&index) = idx.iter().find(|&&i| i >= self.len) {
            return Err(ReplayError::IndexOutOfRange {
                index,
                len: self.len,
            });
        }
        out.resize(&self.cfg, idx.len());
        for (row, &slot) in idx.iter().enumerate() {
            self.write_row(slot, out, row, self.demo);
        }
        Ok(())
    }

    /// Copies stored slot `slot` into row `row` of `out` (already sized for this config).
    pub(super) fn write_row(&self, slot: usize, out: &mut Batch, row: usize, demo: bool) {
        for ((dst, w), src) in out.columns_mut(&self.cfg).into_iter().zip(&self.cols.data) {
            dst[row * w..(row + 1) * w].copy_from_slice(&src[slot * w..(slot + 1) * w]);
        }
        out.is_demo[row] = if demo { 1.0 } else { 0.0 };
    }

    /// `n` slots drawn uniformly with replacement from the stored rows; empty if the buffer is
    /// empty.
    pub fn sample_indices(&self, rng: &mut impl Rng, n: usize) -> Vec<usize> {
        if self.len == 0 {
            return Vec::new();
        }
        (0..n).map(|_| rng.random_range(0..self.len)).collect()
    }
}
