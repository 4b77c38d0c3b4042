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
    fn window_forgets_oldest_samples() {
        let mut w = Window::default();
        for v in 0..(WINDOW + 10) {
            w.push(v as f64);
        }
        assert_eq!(w.summary().count, WINDOW as u64);
        assert_eq!(w.mean_min_max().1, 10.0);
    }
}
