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

/// An empty data folder for a test's registry, and durability on with snapshots only when
/// asked.
fn durable_dir(tag: &str) -> (std::path::PathBuf, DurabilitySettings) {
    let dir = std::env::temp_dir().join(format!("dice-registry-{tag}-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let settings = DurabilitySettings {
        enabled: true,
        snapshot_every_s: 0,
        ..Default::default()
    };
    (dir, settings)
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
    let (dir, settings) = durable_dir("durable");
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

/// Random images of `rows` states, one camera of side 64.
fn images(rows: usize, rng: &mut u64) -> Vec<u8> {
    (0..rows * 64 * 64 * 3)
        .map(|_| {
            *rng ^= *rng << 13;
            *rng ^= *rng >> 7;
            *rng ^= *rng << 17;
            (*rng >> 56) as u8
        })
        .collect()
}

fn image_map(data: &[u8], rows: usize) -> dice_proto::pb::TensorMap {
    let t = dice_proto::tensor::u8_tensor(data, &[rows as i64, 64, 64, 3]);
    dice_proto::pb::TensorMap {
        tensors: [("cam".to_string(), t)].into(),
    }
}

#[test]
fn a_durable_pixel_agent_stores_the_features_of_each_image_and_replays_them() {
    let (dir, settings) = durable_dir("pixels");
    let ov: Vec<String> = [
        "prior.width=32",
        "prior.blocks=1",
        "pretrain.steps=10",
        "pretrain.batch_size=8",
        "actor.hidden=[32]",
        "critic.hidden=[32]",
        "learner.batch_size=8",
        "act.k=2",
        r#"vision.cameras=["cam"]"#,
        "vision.image_size=64",
        "vision.crop=64",
        "vision.width=8",
        "vision.keypoints=4",
    ]
    .map(String::from)
    .to_vec();
    let cfg = Config::resolve("builtin", &ov).unwrap();
    let (o, a, d) = (cfg.task.obs_dim, cfg.task.act_dim, cfg.state_dim());
    let reg = test_registry(&dir, Some(settings.clone()));
    let h = reg
        .create("p", AgentSource::Config(Box::new(cfg.clone())), false)
        .unwrap();
    let mut rng = 0x2545_F491_4F6C_DD1D_u64;
    let demos = crate::train::demos_to_episodes(
        &crate::envs::collect_demos("builtin", 2, 0.3, 0, true).unwrap(),
    );
    let msgs: Vec<_> = demos
        .iter()
        .map(|e| dice_proto::pb::Episode {
            images: Some(image_map(&images(e.len() + 1, &mut rng), e.len() + 1)),
            ..dice_proto::demos::episode(&e.obs, &e.actions, &e.rewards, e.terminated, o, a)
        })
        .collect();
    let episodes = msgs
        .iter()
        .map(|m| {
            super::convert::episode(
                "episodes[0]",
                Some(m),
                super::convert::Dims::of(&cfg),
                &cfg.vision,
            )
        })
        .collect::<Result<Vec<_>>>()
        .unwrap();
    h.add_demos(episodes, Some(&durable::demos_record(&msgs)))
        .unwrap();
    h.pretrain(10, None, &mut |_| {}).unwrap();
    // The pretrained agent in a snapshot; the push below only in the log.
    h.snapshot(false)
        .unwrap()
        .expect("a durable, ready agent snapshots");

    // Two envs in one push: env 0 ends at its 3rd step, env 1 at its 2nd, so the final
    // images come in the order env 1, env 0.
    let order = [(0i64, false), (1, false), (0, false), (1, true), (0, true)];
    let obs: Vec<Vec<f32>> = (0..5).map(|i| vec![0.1 * i as f32; o]).collect();
    let finals: Vec<Vec<f32>> = vec![vec![0.7; o], vec![0.9; o]];
    let (step_images, final_images) = (images(5, &mut rng), images(2, &mut rng));
    let mut tr = dice_client::Transitions::new(o, a);
    let mut f = 0;
    for (i, &(env, end)) in order.iter().enumerate() {
        let next = if end {
            f += 1;
            finals[f - 1].clone()
        } else {
            vec![0.0; o]
        };
        tr.push_step(
            env,
            &obs[i],
            &vec![0.0; a],
            f32::from(u8::from(end)),
            end,
            false,
            &next,
        );
    }
    let mut req = tr.to_request(&h.id, "s", 1);
    req.images = Some(image_map(&step_images, 5));
    req.final_images = Some(image_map(&final_images, 2));
    let apply = |h: &AgentHandle, req: &dice_proto::pb::PushTransitionsRequest| {
        let steps = super::convert::pushed_steps(req, super::convert::Dims::of(&cfg), &cfg.vision)?;
        h.push(
            "s",
            req.seq_no,
            &steps,
            Some(&prost::Message::encode_to_vec(req)),
        )
    };
    assert_eq!(apply(&h, &req).unwrap().committed, 5);

    // What replay holds: env 1's 2 rows, then env 0's 3, each row the features of its own
    // image and, as next_obs (h = 4 reaches past the end), those of its env's final image.
    let rows = |h: &AgentHandle| {
        h.with_agent(|agent, _| {
            let mut batch = crate::replay::Batch::default();
            agent.replay.online.gather(&[0, 1, 2, 3, 4], &mut batch)?;
            let bytes = 64 * 64 * 3;
            let feats = |img: &[u8]| -> Result<Vec<f32>> {
                Ok(agent.encode_states(&vec![0.0; o], &[img])?[o..].to_vec())
            };
            let (step_of, final_of) = ([1usize, 3, 0, 2, 4], [0usize, 0, 1, 1, 1]);
            // Within float noise: an image's features do not depend on what else was
            // encoded with it (GroupNorm), only the kernels' summation order does.
            let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
            for r in 0..5 {
                let (s, fi) = (step_of[r], final_of[r]);
                let own = feats(&step_images[s * bytes..(s + 1) * bytes])?;
                let fin = feats(&final_images[fi * bytes..(fi + 1) * bytes])?;
                assert!(close(&batch.obs[r * d + o..(r + 1) * d], &own), "row {r}");
                assert!(
                    close(&batch.next_obs[r * d + o..(r + 1) * d], &fin),
                    "row {r}"
                );
            }
            Ok((batch.obs, batch.next_obs))
        })
        .unwrap()
    };
    let before = rows(&h);
    assert!(before.0.iter().any(|v| *v != 0.0));
    // A push whose final images are missing is refused by name and stores nothing.
    let mut bad = req.clone();
    bad.seq_no = 2;
    bad.final_images = None;
    let e = apply(&h, &bad).unwrap_err().to_string();
    assert!(e.contains("final_images[cam]"), "{e}");
    assert_eq!(stored(&h)[0], 5);
    h.stop();
    drop(reg);

    // Recovery re-encodes the logged images with the snapshot's frozen encoder.
    let reg = test_registry(&dir, Some(settings));
    let rec = reg.recover(&super::convert::apply_record).unwrap();
    assert_eq!(rec[0].replayed, 1, "{}", rec[0]);
    let h = reg.get("p").unwrap();
    assert_eq!(rows(&h), before);
    h.stop();
    drop(reg);
    std::fs::remove_dir_all(&dir).ok();
}
