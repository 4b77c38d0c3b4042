//! Checkpoints: round trip gives identical actions; damaged files are reported by name.

mod common;

use common::{act_seeded, demos, start_obs, tiny_config};
use dice_server::agent::act::ActMode;
use dice_server::train::pretrained_agent;
use dice_server::Agent;
use tch::Device;

#[test]
fn checkpoint_round_trip_gives_identical_actions() {
    tch::set_num_threads(1);
    let cfg = tiny_config(&[]);
    let demos = demos(6, 1);
    let mut agent = pretrained_agent(&cfg, &demos, Device::Cpu, false, None).unwrap();
    for _ in 0..3 {
        agent.train_step().unwrap();
    }
    let dir = tempdir("roundtrip");
    agent.save(&dir).unwrap();
    let mut loaded = Agent::load(&dir, Device::Cpu).unwrap();
    assert_eq!(loaded.counters.grad_steps, 3);
    assert_eq!(loaded.norm, agent.norm);
    assert_eq!(loaded.cfg, agent.cfg);
    let obs = start_obs(5);
    for mode in [ActMode::PriorOnly, ActMode::Residual, ActMode::BestOfN] {
        let a = act_seeded(&mut agent, &obs, mode, 42);
        let b = act_seeded(&mut loaded, &obs, mode, 42);
        assert_eq!(a.chunks, b.chunks, "{mode:?}");
        assert_eq!(a.q, b.q, "{mode:?}");
        assert_eq!(a.chosen, b.chosen, "{mode:?}");
    }
    // Replay came back too, so training continues from the saved counters.
    assert_eq!(loaded.replay.demo.len(), agent.replay.demo.len());
    loaded.train_step().unwrap();
    assert_eq!(loaded.counters.grad_steps, 4);
    std::fs::remove_dir_all(&dir).ok();
}

/// Pushes `episodes` as online steps of envs 0 and 1, alternating step by step.
fn push_online(agent: &mut Agent, episodes: &[dice_server::replay::Episode]) {
    let (o, a) = (agent.cfg.task.obs_dim, agent.cfg.task.act_dim);
    for (env, ep) in episodes.iter().enumerate() {
        let t = ep.rewards.len();
        for i in 0..t {
            let last = i + 1 == t;
            let step = dice_server::replay::Step {
                obs: &ep.obs[i * o..(i + 1) * o],
                action: &ep.actions[i * a..(i + 1) * a],
                reward: ep.rewards[i],
                terminated: last && ep.terminated,
                truncated: last && !ep.terminated,
                next_obs: &ep.obs[(i + 1) * o..(i + 2) * o],
                proposals: None,
                next_proposals: None,
            };
            agent.observe_step(env as u64 % 2, &step).unwrap();
        }
    }
}

fn weights(agent: &Agent) -> Vec<(String, Vec<f32>)> {
    let mut out = Vec::new();
    for (store, vs) in [
        ("actor", &agent.nets.actor_vs),
        ("critic", &agent.nets.critic_vs),
        ("target", &agent.nets.target_vs),
    ] {
        let mut vars: Vec<_> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, t) in vars {
            let v = Vec::<f32>::try_from(t.flatten(0, -1)).unwrap();
            out.push((format!("{store}:{name}"), v));
        }
    }
    out
}

#[test]
fn training_after_a_checkpoint_continues_bit_identically() {
    // The same inputs into an agent that never stopped and into one saved and loaded
    // mid-run give the same weights, bit for bit: the random stream (batch indices,
    // latents, head pairs, unseeded acts) and the vector-step clock are in the checkpoint.
    tch::set_num_threads(1);
    let cfg = tiny_config(&["learner.filter_warmup_vector_steps=0"]);
    let demos = demos(8, 3);
    let mut agent = pretrained_agent(&cfg, &demos[..4], Device::Cpu, false, None).unwrap();
    push_online(&mut agent, &demos[4..6]);
    for _ in 0..4 {
        agent.train_step().unwrap();
    }
    let dir = tempdir("bit-identical");
    agent.save(&dir).unwrap();
    let mut resumed = Agent::load(&dir, Device::Cpu).unwrap();
    for a in [&mut agent, &mut resumed] {
        push_online(a, &demos[6..8]);
        for _ in 0..5 {
            a.train_step().unwrap();
        }
    }
    assert_eq!(agent.counters.vector_steps, resumed.counters.vector_steps);
    let (w, r) = (weights(&agent), weights(&resumed));
    assert_eq!(w.len(), r.len());
    for ((name, a), (_, b)) in w.iter().zip(&r) {
        assert!(a == b, "{name} differs after the resume");
    }
    // An unseeded act draws its seed from the same stream, so it matches too.
    let obs = start_obs(3);
    let unseeded = |agent: &mut Agent| {
        let req = dice_server::agent::act::ActRequest {
            obs: obs.as_slice().into(),
            mode: ActMode::BestOfN,
            k: None,
            seed: None,
            return_candidates: false,
            latents: None,
            images: vec![],
        };
        agent.act(&req).unwrap().chunks
    };
    assert_eq!(unseeded(&mut agent), unseeded(&mut resumed));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn truncated_checkpoint_file_is_reported_by_name() {
    tch::set_num_threads(1);
    let cfg = tiny_config(&["pretrain.steps=10"]);
    let agent = pretrained_agent(&cfg, &demos(3, 2), Device::Cpu, false, None).unwrap();
    let dir = tempdir("truncated");
    agent.save(&dir).unwrap();
    let critic = dir.join("critic.safetensors");
    let bytes = std::fs::read(&critic).unwrap();
    std::fs::write(&critic, &bytes[..bytes.len() / 2]).unwrap();
    let err = Agent::load(&dir, Device::Cpu)
        .err()
        .expect("a truncated file must not load")
        .to_string();
    assert!(err.contains("critic.safetensors"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_flipped_byte_fails_its_checksum_and_a_version_1_checkpoint_still_loads() {
    tch::set_num_threads(1);
    let cfg = tiny_config(&["pretrain.steps=10"]);
    let agent = pretrained_agent(&cfg, &demos(3, 2), Device::Cpu, false, None).unwrap();
    let dir = tempdir("crc");
    agent.save(&dir).unwrap();
    let manifest = dir.join("manifest.json");
    let v2 = std::fs::read_to_string(&manifest).unwrap();
    let actor = dir.join("actor.safetensors");
    let clean = std::fs::read(&actor).unwrap();
    let mut bytes = clean.clone();
    let at = bytes.len() - 3;
    bytes[at] ^= 0x5A;
    std::fs::write(&actor, &bytes).unwrap();
    let err = Agent::load(&dir, Device::Cpu)
        .err()
        .expect("a flipped byte must not load")
        .to_string();
    assert!(
        err.contains("actor.safetensors") && err.contains("CRC-32"),
        "{err}"
    );
    std::fs::write(&actor, &clean).unwrap();
    // Version 1 had sizes of the safetensors files only, and no checksums.
    let mut m: serde_json::Value = serde_json::from_str(&v2).unwrap();
    m["format_version"] = 1.into();
    m.as_object_mut().unwrap().remove("checksums");
    let files: Vec<_> = m["files"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f[0].as_str().unwrap().ends_with(".safetensors"))
        .cloned()
        .collect();
    m["files"] = files.into();
    std::fs::write(&manifest, serde_json::to_string(&m).unwrap()).unwrap();
    let old = Agent::load(&dir, Device::Cpu).expect("a version 1 checkpoint loads");
    assert_eq!(old.counters.grad_steps, agent.counters.grad_steps);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn missing_checkpoint_is_not_found() {
    let err = Agent::load(std::path::Path::new("/nonexistent/dice-ckpt"), Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("manifest.json"), "{err}");
}

fn tempdir(tag: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("dice-test-{tag}-{}", std::process::id()));
    std::fs::remove_dir_all(&d).ok();
    d
}
