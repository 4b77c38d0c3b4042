//! Durable agents end to end below the gRPC handlers: requests converted and logged as
//! the service does, the server "killed", the registry recovering them with the
//! conversion side's record decoder.

use crate::config::Config;
use crate::error::{DiceError, Result};
use crate::host::durable::{self, DurabilitySettings};
use crate::host::handle::AgentHandle;
use crate::host::registry::{test_registry, AgentSource};

/// Pushes `n` random steps of env 0 (an episode ends every 5th step of the session) as
/// the service does: the request is converted, logged and applied.
fn push(
    h: &AgentHandle,
    seq_no: u64,
    n: usize,
    rng: &mut u64,
) -> Result<crate::host::handle::PushAck> {
    let cfg = h.config();
    let (o, a) = (cfg.task.obs_dim, cfg.task.act_dim);
    let mut next = || {
        *rng ^= *rng << 13;
        *rng ^= *rng >> 7;
        *rng ^= *rng << 17;
        (*rng % 1000) as f32 / 1000.0 - 0.5
    };
    let mut tr = dice_client::Transitions::new(o, a);
    for i in 0..n {
        let end = (seq_no as usize * n + i) % 5 == 4;
        let (obs, act, nxt): (Vec<f32>, Vec<f32>, Vec<f32>) = (
            (0..o).map(|_| next()).collect(),
            (0..a).map(|_| next()).collect(),
            (0..o).map(|_| next()).collect(),
        );
        tr.push_step(0, &obs, &act, f32::from(u8::from(end)), end, false, &nxt);
    }
    let req = tr.to_request(&h.id, "s", seq_no);
    let steps = super::convert::pushed_steps(&req, super::convert::Dims::of(&cfg), &cfg.vision)?;
    h.push(
        "s",
        seq_no,
        &steps,
        Some(&prost::Message::encode_to_vec(&req)),
    )
}

/// What a client can see of what an agent stored.
fn stored(h: &AgentHandle) -> [u64; 5] {
    let s = super::stats_of(h);
    let c = s.counters.unwrap_or_default();
    [
        c.env_steps,
        c.episodes,
        s.pushed_steps,
        s.online_transitions,
        s.staged_steps,
    ]
}

#[test]
fn a_durable_agent_resumes_with_every_stored_push_once_and_its_window() {
    let dir = std::env::temp_dir().join(format!("dice-registry-durable-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let settings = DurabilitySettings {
        enabled: true,
        snapshot_every_s: 0,
        ..Default::default()
    };
    let ov: Vec<String> = [
        "prior.width=32",
        "prior.blocks=1",
        "pretrain.steps=20",
        "actor.hidden=[32]",
        "critic.hidden=[32]",
        "learner.batch_size=16",
        "act.k=4",
    ]
    .map(String::from)
    .to_vec();
    let cfg = Config::resolve("builtin", &ov).unwrap();
    let (o, a) = (cfg.task.obs_dim, cfg.task.act_dim);
    let reg = test_registry(&dir, Some(settings.clone()));
    let h = reg
        .create("d", AgentSource::Config(Box::new(cfg.clone())), false)
        .unwrap();
    let demos = crate::train::demos_to_episodes(
        &crate::envs::collect_demos("builtin", 3, 0.3, 0, true).unwrap(),
    );
    let msgs: Vec<_> = demos
        .iter()
        .map(|e| dice_proto::demos::episode(&e.obs, &e.actions, &e.rewards, e.terminated, o, a))
        .collect();
    h.add_demos(demos, Some(&durable::demos_record(&msgs)))
        .unwrap();
    h.pretrain(20, None, &mut |_| {}).unwrap();
    let mut rng = 0x9E37_79B9_7F4A_7C15;
    // Seq_nos 10..=12 go into a snapshot, 13 and 14 only into the log.
    for seq in 10..=12 {
        assert_eq!(push(&h, seq, 3, &mut rng).unwrap().accepted, 3);
    }
    h.snapshot(false)
        .unwrap()
        .expect("a durable, ready agent snapshots");
    for seq in 13..=14 {
        assert_eq!(push(&h, seq, 3, &mut rng).unwrap().accepted, 3);
    }
    // Refused pushes store nothing and move nothing in the log.
    let before = stored(&h);
    let e = push(&h, 9, 3, &mut rng).unwrap_err();
    assert!(matches!(e, DiceError::FailedPrecondition(_)), "{e}");
    assert!(push(&h, 14, 3, &mut rng).unwrap().duplicate);
    assert_eq!(stored(&h), before);
    assert_eq!(before[0], 15);
    h.stop();
    drop(reg);

    // "kill -9": nothing more was written; resume from the snapshot + 2 log records.
    let reg = test_registry(&dir, Some(settings.clone()));
    let rec = reg.recover(&super::convert::apply_record).unwrap();
    assert_eq!(rec.len(), 1);
    assert_eq!(rec[0].replayed, 2, "{}", rec[0]);
    assert!(
        rec[0].snapshot.is_some() && rec[0].damage.is_none(),
        "{}",
        rec[0]
    );
    let h = reg.get("d").unwrap();
    assert_eq!(stored(&h), before);
    // The window came back: seq_nos from the snapshot and from the log are duplicates,
    // one before it is refused, the next is stored.
    for seq in [10, 12, 13, 14] {
        assert!(push(&h, seq, 3, &mut rng).unwrap().duplicate, "{seq}");
    }
    assert!(matches!(
        push(&h, 9, 3, &mut rng),
        Err(DiceError::FailedPrecondition(_))
    ));
    assert_eq!(stored(&h), before);
    assert_eq!(push(&h, 15, 3, &mut rng).unwrap().accepted, 3);
    let after = stored(&h);
    let newest = h.snapshot(false).unwrap().unwrap();
    assert_eq!(push(&h, 16, 3, &mut rng).unwrap().accepted, 3);
    let last = stored(&h);
    h.stop();
    drop(reg);

    // A damaged newest snapshot: the older one plus a longer log give the same state.
    let staging = newest.join("staging.bin");
    let mut bytes = std::fs::read(&staging).unwrap();
    bytes.push(0);
    std::fs::write(&staging, bytes).unwrap();
    let reg = test_registry(&dir, Some(settings));
    let rec = reg.recover(&super::convert::apply_record).unwrap();
    assert_eq!(rec[0].skipped_snapshots.len(), 1, "{}", rec[0]);
    assert!(
        rec[0].skipped_snapshots[0].contains("staging.bin"),
        "{}",
        rec[0]
    );
    assert!(rec[0].replayed >= 2, "{}", rec[0]);
    let h = reg.get("d").unwrap();
    assert_eq!(stored(&h), last);
    assert!(last[0] > after[0]);
    assert!(push(&h, 16, 3, &mut rng).unwrap().duplicate);
    h.stop();
    std::fs::remove_dir_all(&dir).ok();
}
