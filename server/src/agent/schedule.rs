//! Schedules: learning rate (constant or cosine with warm restarts).

use crate::config::LrSchedule;

/// Learning rate at gradient step `step` (0-based) for base rate `lr`.
pub fn learning_rate(schedule: LrSchedule, lr: f64, step: u64) -> f64 {
    match schedule {
        LrSchedule::Constant => lr,
        LrSchedule::CosineRestarts { cycle, min_factor } => {
            let cycle = cycle.max(1);
            let phase = (step % cycle) as f64 / cycle as f64;
            let min = lr * min_factor;
            min + 0.5 * (lr - min) * (1.0 + (std::f64::consts::PI * phase).cos())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_restarts_decay_and_restart_each_cycle() {
        let s = LrSchedule::CosineRestarts {
            cycle: 1000,
            min_factor: 0.0,
        };
        assert!((learning_rate(s, 1e-3, 0) - 1e-3).abs() < 1e-12);
        assert!((learning_rate(s, 1e-3, 500) - 5e-4).abs() < 1e-9);
        assert!(learning_rate(s, 1e-3, 999) < 1e-7);
        assert!((learning_rate(s, 1e-3, 1000) - 1e-3).abs() < 1e-12);
        assert_eq!(learning_rate(LrSchedule::Constant, 1e-4, 12345), 1e-4);
    }
}
