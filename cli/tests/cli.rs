//! Smoke runs of the real `dice` binary on tiny budgets.

use std::process::Command;

fn dice(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_dice"))
        .args(args)
        .output()
        .expect("dice runs")
}

fn tiny_demo(seed: &str, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "--threads",
        "1",
        "demo",
        "--quiet",
        "--json",
        "--seed",
        seed,
        "-s",
        "pretrain.steps=100",
        "-s",
        "prior.width=32",
        "-s",
        "prior.blocks=1",
        "-s",
        "actor.hidden=[32, 32]",
        "-s",
        "critic.hidden=[32, 32]",
        "-s",
        "critic.ensemble_size=2",
        "-s",
        "learner.batch_size=32",
        "-s",
        "learner.k_actor=4",
        "-s",
        "learner.k_target=2",
        "-s",
        "finetune.env_steps=400",
        "-s",
        "learner.learning_starts=100",
        "-s",
        "finetune.num_envs=2",
        "-s",
        "finetune.eval_episodes=10",
        "-s",
        "finetune.demos=4",
    ];
    args.extend_from_slice(extra);
    let out = dice(&args);
    assert!(
        out.status.success(),
        "dice demo failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8(out.stdout).unwrap();
    let last = stdout.lines().last().expect("a JSON line");
    serde_json::from_str(last).expect("the last line is JSON")
}

#[test]
fn demo_prints_a_json_report_and_is_reproducible() {
    let a = tiny_demo("7", &[]);
    for key in ["prior_success", "finetuned_success"] {
        let v = a[key].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&v), "{key} = {v}");
    }
    assert!(a["env_steps"].as_u64().unwrap() >= 400);
    assert!(a["grad_steps"].as_u64().unwrap() > 0);
    assert!(a["wall_s"].as_f64().unwrap() > 0.0);
    let b = tiny_demo("7", &[]);
    for key in [
        "prior_success",
        "finetuned_success",
        "env_steps",
        "grad_steps",
    ] {
        assert_eq!(
            a[key], b[key],
            "{key} differs between two runs with one seed"
        );
    }
}

#[test]
fn config_prints_presets_with_overrides() {
    let out = dice(&[
        "config",
        "--preset",
        "tool_hang",
        "-s",
        "learner.bc_weight=70",
    ]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(text.contains("n_step = 5"), "{text}");
    assert!(text.contains("bc_weight = 70"), "{text}");
}

#[test]
fn unknown_preset_fails_naming_the_choices() {
    let out = dice(&["config", "--preset", "nope"]);
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(
        err.contains("preset") && err.contains("nope") && err.contains("square"),
        "{err}"
    );
}

#[test]
fn bad_override_type_is_rejected_with_the_key() {
    let out = dice(&["config", "-s", "learner.n_step=\"three\""]);
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("n_step"), "{err}");
}

#[test]
fn demo_checkpoint_holds_the_agent_and_the_pretraining_checkpoints() {
    let dir = std::env::temp_dir().join(format!("dice-cli-ckpt-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let path = dir.to_str().unwrap();
    tiny_demo("3", &["--checkpoint", path]);
    for f in [
        "manifest.json",
        "actor.safetensors",
        "replay_online.bin",
        "pretrain/prior_step100.safetensors",
    ] {
        assert!(dir.join(f).exists(), "missing {f}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_preset_for_another_task_fails_first_naming_the_sizes() {
    let out = dice(&["--threads", "1", "demo", "--quiet", "--preset", "can"]);
    assert!(!out.status.success());
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(
        err.contains("task.obs_dim") && err.contains("6") && err.contains("23"),
        "{err}"
    );
    // Before the resolved config is logged: the error is the whole output.
    assert!(!err.contains("[learner]"), "{err}");
    let out = dice(&["--threads", "1", "demo", "--quiet", "--task", "nosuch"]);
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(
        !out.status.success() && err.contains("unknown task"),
        "{err}"
    );
    assert!(!err.contains("[learner]"), "{err}");
}

#[test]
fn bad_bench_vision_sizes_are_errors_naming_the_field_not_panics() {
    for (args, field) in [
        (&["--crop", "20"][..], "vision.crop"),
        (&["--crop", "50", "--image-size", "40"][..], "vision.crop"),
        (&["--widths", "0"][..], "vision.width"),
        (&["--cameras", "0"][..], "cameras"),
    ] {
        let mut all = vec!["--threads", "1", "bench", "vision", "--reps", "1"];
        all.extend_from_slice(args);
        let out = dice(&all);
        let err = String::from_utf8(out.stderr).unwrap();
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(
            err.contains(field) && !err.contains("panicked"),
            "{args:?}: {err}"
        );
    }
}

#[test]
fn demos_refuses_zero_episodes() {
    let out = dice(&["demos", "--episodes", "0", "--out", "/dev/null"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8(out.stderr).unwrap();
    assert!(err.contains("--episodes"), "{err}");
}
