use rand::rngs::StdRng;
use rand::SeedableRng;

use super::{cfg, rows};
use crate::replay::{Batch, ReplayBuffer, ReplayConfig, ReplayError};

fn small(capacity: usize) -> ReplayConfig {
    ReplayConfig {
        capacity,
        ..cfg(2, 3, 0.99)
    }
}

/// Chunk rewards of the stored rows, oldest first.
fn rewards_oldest_first(buf: &ReplayBuffer) -> Vec<f32> {
    let slots: Vec<usize> = (0..buf.len())
        .map(|k| buf.chronological_slot(k).expect("k < len"))
        .collect();
    let mut batch = Batch::new(buf.config(), 0);
    buf.gather(&slots, &mut batch).expect("valid slots");
    batch.chunk_reward
}

#[test]
fn insert_evicts_oldest_rows_first_when_full() {
    let mut buf = ReplayBuffer::new(small(3)).expect("valid config");
    buf.insert(&rows(buf.config(), 2, 0.0)).expect("valid rows");
    assert_eq!(rewards_oldest_first(&buf), vec![0.0, 1.0]);
    buf.insert(&rows(buf.config(), 2, 10.0))
        .expect("valid rows");
    assert_eq!(rewards_oldest_first(&buf), vec![1.0, 10.0, 11.0]);
    // A call larger than capacity keeps only its newest rows.
    buf.insert(&rows(buf.config(), 5, 20.0))
        .expect("valid rows");
    assert_eq!(rewards_oldest_first(&buf), vec![22.0, 23.0, 24.0]);
    assert_eq!(buf.len(), 3);
    assert_eq!(buf.capacity(), 3);
    assert_eq!(buf.total_inserted(), 9);
}

#[test]
fn insert_is_all_or_nothing_on_a_bad_column_length() {
    let mut buf = ReplayBuffer::new(small(10)).expect("valid config");
    buf.insert(&rows(buf.config(), 2, 0.0)).expect("valid rows");
    let before = buf.clone();
    let mut bad = rows(buf.config(), 3, 5.0);
    bad.discount.pop();
    let err = buf.insert(&bad).expect_err("short discount");
    assert!(matches!(
        err,
        ReplayError::Length {
            field: "transitions.discount",
            expected: 3,
            actual: 2
        }
    ));
    assert_eq!(buf, before);
    let mut bad = rows(buf.config(), 3, 5.0);
    bad.mc_return[2] = f32::INFINITY;
    assert!(buf.insert(&bad).is_err());
    assert_eq!(buf, before);
    assert_eq!(buf.total_inserted(), 2);
}

#[test]
fn insert_requires_proposals_iff_configured() {
    let with = ReplayConfig {
        proposals: 2,
        ..small(10)
    };
    let mut buf = ReplayBuffer::new(with.clone()).expect("valid config");
    let mut tr = rows(&with, 2, 0.0);
    tr.next_proposals = None;
    let err = buf.insert(&tr).expect_err("missing next_proposals");
    assert!(matches!(
        err,
        ReplayError::MissingProposals {
            field: "transitions.next_proposals",
            ..
        }
    ));
    assert!(buf.is_empty());
    buf.insert(&rows(&with, 2, 0.0)).expect("valid rows");
    assert_eq!(buf.len(), 2);

    let mut plain = ReplayBuffer::new(small(10)).expect("valid config");
    let err = plain
        .insert(&rows(&with, 2, 0.0))
        .expect_err("unexpected proposals");
    assert!(matches!(err, ReplayError::UnexpectedProposals { .. }));
}

#[test]
fn bytes_per_transition_follows_the_column_formula() {
    let c = ReplayConfig {
        proposals: 5,
        ..ReplayConfig::new(3, 2, 4, 10)
    };
    // 4 * (2*3 + 4*2 + 4 + 2*5*4*2) = 4 * 98
    assert_eq!(c.bytes_per_transition(), 392);
    let buf = ReplayBuffer::new(c).expect("valid config");
    assert_eq!(buf.bytes_per_transition(), 392);
    assert_eq!(
        ReplayConfig::new(3, 2, 4, 10).bytes_per_transition(),
        4 * 18
    );
    // (z, a_pre) proposals: P = 2*h*A = 16, so 4 * (6 + 8 + 4 + 2*5*16).
    let zc = ReplayConfig {
        proposals: 5,
        proposal_dim: 16,
        ..ReplayConfig::new(3, 2, 4, 10)
    };
    assert_eq!(zc.bytes_per_transition(), 4 * 178);
}

#[test]
fn gather_writes_rows_and_marks_demo_buffers() {
    let c = ReplayConfig {
        proposals: 1,
        ..small(10)
    };
    let mut demo = ReplayBuffer::new_demo(c.clone()).expect("valid config");
    demo.insert(&rows(&c, 4, 0.0)).expect("valid rows");
    let mut batch = Batch::new(&c, 7);
    demo.gather(&[3, 1], &mut batch).expect("valid slots");
    assert_eq!(batch.rows, 2);
    assert_eq!(batch.obs, vec![3.0, 1.0]);
    assert_eq!(batch.actions, vec![3.0, 3.0, 1.0, 1.0]);
    assert_eq!(batch.proposals, vec![3.0, 3.0, 1.0, 1.0]);
    assert_eq!(batch.next_obs, vec![3.0, 1.0]);
    assert_eq!(batch.is_demo, vec![1.0, 1.0]);

    let mut online = ReplayBuffer::new(c.clone()).expect("valid config");
    online.insert(&rows(&c, 1, 9.0)).expect("valid rows");
    online.gather(&[0], &mut batch).expect("valid slot");
    assert_eq!(batch.is_demo, vec![0.0]);
    assert_eq!(batch.mc_return, vec![9.0]);
}

#[test]
fn gather_rejects_out_of_range_index_and_leaves_batch_untouched() {
    let mut buf = ReplayBuffer::new(small(10)).expect("valid config");
    buf.insert(&rows(buf.config(), 2, 0.0)).expect("valid rows");
    let mut batch = Batch::new(buf.config(), 3);
    let before = batch.clone();
    let err = buf.gather(&[0, 2], &mut batch).expect_err("index 2 of 2");
    assert!(matches!(
        err,
        ReplayError::IndexOutOfRange { index: 2, len: 2 }
    ));
    assert_eq!(batch, before);
}

#[test]
fn sample_indices_are_uniform_over_stored_rows() {
    let mut rng = StdRng::seed_from_u64(3);
    let mut buf = ReplayBuffer::new(small(10)).expect("valid config");
    assert!(buf.sample_indices(&mut rng, 5).is_empty());
    buf.insert(&rows(buf.config(), 4, 0.0)).expect("valid rows");
    let idx = buf.sample_indices(&mut rng, 40_000);
    assert_eq!(idx.len(), 40_000);
    let mut counts = [0usize; 4];
    for i in idx {
        counts[i] += 1; // panics (fails) if an index is >= len
    }
    for c in counts {
        assert!((9_000..11_000).contains(&c), "{counts:?}");
    }
}

#[test]
fn serialisation_round_trip_preserves_rows_ring_position_and_counters() {
    let c = ReplayConfig {
        proposals: 1,
        proposal_dim: 3,
        timeout_as_terminal: false,
        gamma: 0.97,
        ..small(3)
    };
    let mut buf = ReplayBuffer::new_demo(c.clone()).expect("valid config");
    buf.insert(&rows(&c, 5, 0.5)).expect("valid rows");
    let bytes = buf.to_bytes();
    let mut back = ReplayBuffer::from_bytes(&bytes).expect("round trip");
    assert_eq!(back, buf);
    assert_eq!(back.config(), &c);
    assert!(back.is_demo());
    assert_eq!(back.total_inserted(), 5);
    // The ring position survived: the next insert evicts the same row in both.
    buf.insert(&rows(&c, 1, 40.0)).expect("valid rows");
    back.insert(&rows(&c, 1, 40.0)).expect("valid rows");
    assert_eq!(rewards_oldest_first(&back), vec![3.5, 4.5, 40.0]);
    assert_eq!(back, buf);

    let mut via_io = Vec::new();
    back.write_to(&mut via_io).expect("write to Vec");
    let again = ReplayBuffer::read_from(&mut via_io.as_slice()).expect("read back");
    assert_eq!(again, back);
}

#[test]
fn from_bytes_rejects_bad_magic_truncation_and_trailing_bytes() {
    let mut buf = ReplayBuffer::new(small(4)).expect("valid config");
    buf.insert(&rows(buf.config(), 2, 0.0)).expect("valid rows");
    let bytes = buf.to_bytes();
    let mut bad = bytes.clone();
    bad[0] = b'X';
    assert!(matches!(
        ReplayBuffer::from_bytes(&bad),
        Err(ReplayError::Format(_))
    ));
    let cut = &bytes[..bytes.len() - 1];
    assert!(matches!(
        ReplayBuffer::from_bytes(cut),
        Err(ReplayError::Io(_))
    ));
    let mut long = bytes.clone();
    long.push(0);
    assert!(matches!(
        ReplayBuffer::from_bytes(&long),
        Err(ReplayError::Format(_))
    ));
    let empty = ReplayBuffer::new(small(4)).expect("valid config");
    let back = ReplayBuffer::from_bytes(&empty.to_bytes()).expect("empty round trip");
    assert!(back.is_empty());
}
