//! Schedules: learning rate (constant or cosine with warm restarts) and the EMA decay of
//! pretraining (with a warm-up).

use crate::config::LrSchedule;

/// Learning rate after `updates` updates (0-based) of the network it drives, for base
/// rate `lr`.
pub fn learning_rate(schedule: LrSchedule, lr: f64, updates: u64) -> f64 {
    match schedule {
        LrSchedule::Constant => lr,
        LrSchedule::CosineRestarts { cycle, min_lr } => {
            let cycle = cycle.max(1);
            let phase = (updates % cycle) as f64 / cycle as f64;
            min_lr + 0.5 * (lr - min_lr) * (1.0 + (std::f64::consts::PI * phase).cos())
        }
    }
}

/// EMA decay at pretraining step `step` (1-based): `min(max_decay, 1 - (1 + step)^-power)`,
/// which grows from about 0.4 toward `max_decay` (power 0.75: 0.97 at step 100, 0.994 at
/// 1,000), so the random initialisation leaves the average within the first steps.
/// `power = 0` turns the warm-up off (`max_decay` from the first step).
pub fn ema_decay(step: usize, max_decay: f64, power: f64) -> f64 {
    if power <= 0.0 {
        return max_decay;
    }
    (1.0 - (1.0 + step as f64).powf(-power)).clamp(0.0, max_decay)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_restarts_decay_and_restart_each_cycle() {
        let s = LrSchedule::CosineRestarts {
            cycle: 1000,
            min_lr: 1e-6,
        };
        assert!((learning_rate(s, 1e-3, 0) - 1e-3).abs() < 1e-12);
        assert!((learning_rate(s, 1e-3, 500) - (1e-6 + 0.5 * (1e-3 - 1e-6))).abs() < 1e-12);
        assert!(learning_rate(s, 1e-3, 999) < 2e-6);
        assert!(learning_rate(s, 1e-3, 999) >= 1e-6);
        assert!((learning_rate(s, 1e-3, 1000) - 1e-3).abs() < 1e-12);
        assert_eq!(learning_rate(LrSchedule::Constant, 1e-4, 12345), 1e-4);
    }

    #[test]
    fn ema_decay_warms_up_toward_its_maximum() {
        let d: Vec<f64> = [1, 10, 100, 1000, 100_000]
            .iter()
            .map(|&s| ema_decay(s, 0.999, 0.75))
            .collect();
        assert!(d.windows(2).all(|w| w[0] < w[1] || w[1] == 0.999), "{d:?}");
        assert!((d[0] - (1.0 - 2f64.powf(-0.75))).abs() < 1e-12);
        assert!(d[2] > 0.96 && d[2] < 0.975);
        assert_eq!(d[4], 0.999);
        assert_eq!(ema_decay(1, 0.999, 0.0), 0.999);
    }
}
