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
