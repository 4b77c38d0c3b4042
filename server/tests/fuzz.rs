//! Bounded fuzzing (proptest, a few seconds): decoding tensors and requests, validating
//! them, ingesting pushed steps into a live agent and recovering a log from arbitrary
//! bytes must return errors, never panic, and a refused input must change nothing.

mod common;

use dice_proto::pb;
use dice_server::agent::normalize::Normalizer;
use dice_server::host::wal::{Wal, WalOptions};
use dice_server::replay::Step;
use dice_server::service::convert::{self, Dims};
use dice_server::service::settings::FsyncPolicy;
use dice_server::Agent;
use proptest::prelude::*;
use prost::Message;

const DIMS: Dims = Dims {
    obs: 6,
    act: 2,
    horizon: 4,
    proposals: 0,
};

/// A tensor with any dtype code, a small shape (with negative and huge entries) and bytes
/// whose length may or may not match.
fn tensor() -> impl Strategy<Value = pb::Tensor> {
    (
        -2i32..12,
        prop::collection::vec(prop_oneof![-3i64..9, Just(i64::MAX), Just(1 << 40)], 0..4),
        prop::collection::vec(any::<u8>(), 0..256),
    )
        .prop_map(|(dtype, shape, data)| pb::Tensor { dtype, shape, data })
}

/// A well-formed f32 tensor of `rows` x `width` with arbitrary (possibly non-finite) values.
fn f32_rows(rows: usize, width: usize) -> impl Strategy<Value = pb::Tensor> {
    prop::collection::vec(any::<f32>(), rows * width)
        .prop_map(move |v| dice_proto::tensor::f32_tensor(&v, &[rows as i64, width as i64]))
}

fn push_request() -> impl Strategy<Value = pb::PushTransitionsRequest> {
    (1usize..5).prop_flat_map(|n| {
        (
            prop_oneof![
                f32_rows(n, 6).prop_map(Some),
                tensor().prop_map(Some),
                Just(None)
            ],
            prop_oneof![f32_rows(n, 2).prop_map(Some), tensor().prop_map(Some)],
            f32_rows(n, 6),
            prop::collection::vec(any::<bool>(), n),
            prop_oneof![Just(None), tensor().prop_map(Some)],
        )
            .prop_map(move |(obs, actions, next_obs, ends, junk)| {
                let zeros = vec![0f32; n];
                pb::PushTransitionsRequest {
                    agent_id: "a".into(),
                    session: "s".into(),
                    seq_no: 0,
                    env_ids: Some(dice_proto::tensor::i64_tensor(&vec![0; n], &[n as i64])),
                    obs,
                    actions,
                    rewards: Some(dice_proto::tensor::f32_tensor(&zeros, &[n as i64])),
                    terminated: Some(dice_proto::tensor::bool_tensor(&ends, &[n as i64])),
                    truncated: Some(dice_proto::tensor::bool_tensor(
                        &vec![false; n],
                        &[n as i64],
                    )),
                    next_obs: Some(next_obs),
                    proposal_noise: junk,
                    ..Default::default()
                }
            })
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn tensor_decoding_never_panics(t in tensor(), inner in prop::collection::vec(0usize..8, 0..3)) {
        let _ = dice_proto::tensor::to_f32(&t);
        let _ = dice_proto::tensor::to_i64(&t);
        let _ = dice_proto::tensor::to_bool(&t);
        let _ = convert::f32_rows("obs", Some(&t), &inner, true);
        let _ = convert::bools("terminated", Some(&t), 3);
        let _ = convert::ids("env_ids", Some(&t), 3);
    }

    #[test]
    fn request_bytes_decode_and_validate_without_panics(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        if let Ok(req) = pb::PushTransitionsRequest::decode(bytes.as_slice()) {
            let _ = convert::pushed_steps(&req, DIMS, &Default::default());
        }
        if let Ok(ep) = pb::Episode::decode(bytes.as_slice()) {
            let _ = convert::episode("episodes[0]", Some(&ep), DIMS, &Default::default());
        }
    }

    #[test]
    fn validated_pushes_are_well_formed(req in push_request()) {
        if let Ok(steps) = convert::pushed_steps(&req, DIMS, &Default::default()) {
            for s in &steps {
                prop_assert_eq!(s.obs.len(), 6);
                prop_assert_eq!(s.action.len(), 2);
                prop_assert!(s.obs.iter().chain(&s.action).chain(&s.next_obs).all(|v| v.is_finite()));
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn log_recovery_of_arbitrary_bytes_never_panics(
        tail in prop::collection::vec(any::<u8>(), 0..400),
        keep_magic in any::<bool>(),
    ) {
        let dir = tempfile::tempdir().unwrap();
        let mut bytes = if keep_magic { b"DICEWAL1".to_vec() } else { Vec::new() };
        bytes.extend(tail);
        std::fs::write(dir.path().join(format!("{:020}.wal", 0)), &bytes).unwrap();
        let opts = WalOptions { fsync: FsyncPolicy::Never, segment_bytes: 1 << 20 };
        let mut n = 0;
        let (mut wal, rec) = Wal::recover(dir.path(), 0, opts, &mut |_, _, _| { n += 1; Ok(()) }).unwrap();
        prop_assert_eq!(rec.applied, n);
        // Whatever was there, the repaired log takes the next record and reads back.
        let lsn = wal.append(2, b"after").unwrap();
        drop(wal);
        let mut last = None;
        let (_, again) = Wal::recover(dir.path(), 0, opts, &mut |l, _, p| { last = Some((l, p.to_vec())); Ok(()) }).unwrap();
        prop_assert!(again.damage.is_none());
        prop_assert_eq!(last, Some((lsn, b"after".to_vec())));
    }
}

/// Arbitrary steps into a live agent: a refused step leaves the stager untouched.
#[test]
fn ingestion_of_arbitrary_steps_never_panics_and_refusals_store_nothing() {
    let cfg = common::tiny_config(&[]);
    let norm = Normalizer::identity(6, 2);
    let agent = std::cell::RefCell::new(Agent::new(cfg, tch::Device::Cpu, norm).expect("agent"));
    let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig {
        cases: 256,
        ..ProptestConfig::default()
    });
    let step = (
        prop::collection::vec(prop_oneof![any::<f32>(), -1f32..1.0], 0..9),
        prop::collection::vec(prop_oneof![any::<f32>(), -1f32..1.0], 0..4),
        any::<f32>(),
        any::<bool>(),
        any::<bool>(),
        prop::collection::vec(-1f32..1.0, 0..9),
        0u64..4,
    );
    runner
        .run(
            &step,
            |(obs, action, reward, term, trunc, next_obs, env)| {
                let s = Step {
                    obs: &obs,
                    action: &action,
                    reward,
                    terminated: term,
                    truncated: trunc,
                    next_obs: &next_obs,
                    proposals: None,
                    next_proposals: None,
                };
                let mut agent = agent.borrow_mut();
                let before = (agent.staged_steps(), agent.counters.env_steps);
                match agent.check_step(&s) {
                    Ok(()) => {
                        agent
                            .observe_step(env, &s)
                            .expect("a checked step is stored");
                    }
                    Err(_) => {
                        prop_assert!(agent.observe_step(env, &s).is_err());
                        prop_assert_eq!((agent.staged_steps(), agent.counters.env_steps), before);
                    }
                }
                Ok(())
            },
        )
        .expect("no input panics or slips through");
}
