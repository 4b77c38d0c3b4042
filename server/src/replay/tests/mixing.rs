use rand::rngs::StdRng;
use rand::SeedableRng;

use super::{cfg, rows};
use crate::replay::{demo_rows, Batch, MixedReplay, RatioSchedule, ReplayBuffer, ReplayError};

/// Demo rows hold negative values, online rows positive ones.
fn mixed(n_demo: usize, n_online: usize) -> MixedReplay {
    let c = cfg(2, 3, 0.99);
    let mut demo = ReplayBuffer::new_demo(c.clone()).expect("valid config");
    let mut online = ReplayBuffer::new(c.clone()).expect("valid config");
    if n_demo > 0 {
        demo.insert(&rows(&c, n_demo, -100.0)).expect("valid rows");
    }
    if n_online > 0 {
        online
            .insert(&rows(&c, n_online, 100.0))
            .expect("valid rows");
    }
    MixedReplay::new(demo, online).expect("same shapes")
}

#[test]
fn ratio_schedule_decays_linearly_then_stays_at_end() {
    let s = RatioSchedule {
        start: 0.5,
        end: 0.1,
        steps: 100,
    };
    assert!((s.ratio(0) - 0.5).abs() < 1e-6);
    assert!((s.ratio(50) - 0.3).abs() < 1e-6);
    assert!((s.ratio(75) - 0.2).abs() < 1e-6);
    assert!((s.ratio(100) - 0.1).abs() < 1e-6);
    assert!((s.ratio(10_000) - 0.1).abs() < 1e-6);
}

#[test]
fn ratio_schedule_with_zero_steps_is_end_from_the_start() {
    let s = RatioSchedule {
        start: 0.9,
        end: 0.1,
        steps: 0,
    };
    assert_eq!(s.ratio(0), 0.1);
    assert_eq!(s.ratio(7), 0.1);
}

#[test]
fn demo_rows_rounds_ratio_times_batch_and_clamps() {
    assert_eq!(demo_rows(0.5, 256), 128);
    assert_eq!(demo_rows(0.1, 256), 26); // 25.6
    assert_eq!(demo_rows(0.3, 5), 2); // 1.5 rounds away from zero
    assert_eq!(demo_rows(0.1, 4), 0); // 0.4
    assert_eq!(demo_rows(1.5, 10), 10);
    assert_eq!(demo_rows(-0.2, 10), 0);
    assert_eq!(demo_rows(f32::NAN, 10), 0);
    assert_eq!(demo_rows(0.7, 0), 0);
}

#[test]
fn mixed_demo_rows_follow_empty_buffers() {
    assert_eq!(mixed(3, 0).demo_rows(0.1, 8), 8);
    assert_eq!(mixed(0, 3).demo_rows(0.9, 8), 0);
    assert_eq!(mixed(3, 3).demo_rows(0.25, 8), 2);
}

#[test]
fn mixed_sample_puts_demo_rows_first_then_online_rows() {
    let mut rng = StdRng::seed_from_u64(11);
    let m = mixed(4, 6);
    let mut batch = Batch::new(m.online.config(), 8);
    m.sample(&mut rng, 8, 0.25, &mut batch)
        .expect("non-empty buffers");
    assert_eq!(batch.rows, 8);
    assert_eq!(batch.is_demo, vec![1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert!(batch.obs[..2].iter().all(|&v| (-100.0..-96.0).contains(&v)));
    assert!(batch.obs[2..].iter().all(|&v| (100.0..106.0).contains(&v)));
}

#[test]
fn mixed_sample_uses_the_only_non_empty_buffer() {
    let mut rng = StdRng::seed_from_u64(5);
    let mut batch = Batch::default();
    mixed(2, 0)
        .sample(&mut rng, 4, 0.1, &mut batch)
        .expect("demo only");
    assert_eq!(batch.is_demo, vec![1.0; 4]);
    mixed(0, 2)
        .sample(&mut rng, 4, 0.9, &mut batch)
        .expect("online only");
    assert_eq!(batch.is_demo, vec![0.0; 4]);
    assert!(batch.obs.iter().all(|&v| v >= 100.0));
}

#[test]
fn mixed_sample_errors_when_both_empty_or_ratio_invalid() {
    let mut rng = StdRng::seed_from_u64(1);
    let mut batch = Batch::default();
    let err = mixed(0, 0)
        .sample(&mut rng, 4, 0.5, &mut batch)
        .expect_err("empty");
    assert!(matches!(err, ReplayError::BothEmpty));
    let err = mixed(1, 1)
        .sample(&mut rng, 4, 1.2, &mut batch)
        .expect_err("ratio");
    assert!(matches!(err, ReplayError::InvalidRatio(_)));
    let err = mixed(1, 1)
        .sample(&mut rng, 4, f32::NAN, &mut batch)
        .expect_err("nan");
    assert!(matches!(err, ReplayError::InvalidRatio(_)));
}

#[test]
fn mixed_replay_rejects_buffers_of_different_shapes() {
    let demo = ReplayBuffer::new_demo(cfg(2, 3, 0.99)).expect("valid config");
    let online = ReplayBuffer::new(cfg(3, 3, 0.99)).expect("valid config");
    let err = MixedReplay::new(demo, online).expect_err("horizon differs");
    assert!(matches!(
        err,
        ReplayError::BufferMismatch {
            field: "horizon",
            demo: 2,
            online: 3
        }
    ));
}
