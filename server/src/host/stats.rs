//! Rolling latency windows and act counters for the Stats RPC.

use std::collections::VecDeque;

/// Samples kept per window: enough for stable p99s, small enough to sort on every read.
const WINDOW: usize = 4096;

/// The most recent samples of one quantity.
#[derive(Debug, Clone, Default)]
pub struct Window {
    samples: VecDeque<f64>,
}

/// Count, median, 99th percentile and mean of a window.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Summary {
    /// Samples.
    pub count: u64,
    /// Median.
    pub p50: f64,
    /// 99th percentile (nearest rank).
    pub p99: f64,
    /// Mean.
    pub mean: f64,
}

impl Window {
    /// Adds a sample, forgetting the oldest beyond the window.
    pub fn push(&mut self, v: f64) {
        if self.samples.len() == WINDOW {
            self.samples.pop_front();
        }
        self.samples.push_back(v);
    }

    /// Summary of the samples in the window.
    pub fn summary(&self) -> Summary {
        let n = self.samples.len();
        if n == 0 {
            return Summary::default();
        }
        let mut v: Vec<f64> = self.samples.iter().copied().collect();
        v.sort_by(f64::total_cmp);
        let rank = |q: f64| v[((q * n as f64).ceil() as usize).clamp(1, n) - 1];
        Summary {
            count: n as u64,
            p50: rank(0.5),
            p99: rank(0.99),
            mean: v.iter().sum::<f64>() / n as f64,
        }
    }

    /// Mean, min and max (zeros when empty).
    pub fn mean_min_max(&self) -> (f64, f64, f64) {
        if self.samples.is_empty() {
            return (0.0, 0.0, 0.0);
        }
        let (mut lo, mut hi, mut sum) = (f64::INFINITY, f64::NEG_INFINITY, 0.0);
        for &v in &self.samples {
            lo = lo.min(v);
            hi = hi.max(v);
            sum += v;
        }
        (sum / self.samples.len() as f64, lo, hi)
    }
}

/// Upper bounds of [`Histogram`]'s buckets: powers of two from 1 to 4096 (the last bucket,
/// `+Inf`, is implied).
pub const ROW_BUCKETS: [f64; 13] = [
    1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0, 2048.0, 4096.0,
];

/// Counts of a quantity per bucket of [`ROW_BUCKETS`] (the Prometheus histogram of act
/// batch sizes).
#[derive(Debug, Clone, Default)]
pub struct Histogram {
    /// Samples per bucket, not cumulative; the last entry is `+Inf`.
    pub counts: [u64; ROW_BUCKETS.len() + 1],
    /// Sum of all samples.
    pub sum: f64,
}

impl Histogram {
    /// Adds a sample to the first bucket whose upper bound holds it.
    pub fn observe(&mut self, v: f64) {
        let i = ROW_BUCKETS.partition_point(|&b| b < v);
        self.counts[i] += 1;
        self.sum += v;
    }

    /// Samples observed.
    pub fn count(&self) -> u64 {
        self.counts.iter().sum()
    }
}

/// What the batcher has done.
#[derive(Debug, Clone, Default)]
pub struct ActStats {
    /// Requests answered.
    pub requests: u64,
    /// Forward passes.
    pub batches: u64,
    /// Observation rows over all forward passes.
    pub rows: u64,
    /// Largest forward pass, rows.
    pub max_rows: u32,
    /// Rows per forward pass.
    pub rows_hist: Histogram,
    /// Requests dropped (caller gone or deadline passed).
    pub dropped: u64,
    /// Queued to replied, microseconds.
    pub latency_us: Window,
    /// Time in the queue, microseconds.
    pub queue_us: Window,
    /// Q of chosen chunks.
    pub q: Window,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_percentiles_by_nearest_rank() {
        let mut w = Window::default();
        for v in 1..=100 {
            w.push(v as f64);
        }
        let s = w.summary();
        assert_eq!((s.count, s.p50, s.p99, s.mean), (100, 50.0, 99.0, 50.5));
    }

    #[test]
    fn histogram_buckets_by_upper_bound() {
        let mut h = Histogram::default();
        for v in [1.0, 2.0, 3.0, 4096.0, 5000.0] {
            h.observe(v);
        }
        assert_eq!(h.counts[0], 1); // <= 1
        assert_eq!(h.counts[1], 1); // <= 2
        assert_eq!(h.counts[2], 1); // <= 4
        assert_eq!(h.counts[ROW_BUCKETS.len() - 1], 1); // <= 4096
        assert_eq!(h.counts[ROW_BUCKETS.len()], 1); // +Inf
        assert_eq!((h.count(), h.sum), (5, 9102.0));
    }

    #[test]
    fn window_forgets_oldest_samples() {
        let mut w = Window::default();
        for v in 0..(WINDOW + 10) {
            w.push(v as f64);
        }
        assert_eq!(w.summary().count, WINDOW as u64);
        assert_eq!(w.mean_min_max().1, 10.0);
    }
}
