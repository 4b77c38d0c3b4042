//! Learning on fixed seeds: DICE-RL lifts the built-in task's success well above the
//! pretrained prior within a few CPU minutes, with fresh prior samples and with the
//! proposal cache. Prior and finetuned policy are evaluated on the same 200 seeds.

use dice_server::train::{run_demo, DemoOptions, DemoReport};
use dice_server::Config;
use tch::Device;

/// The budget of both learning tests (the `builtin` preset, shorter).
const ENV_STEPS: &str = "finetune.env_steps=15000";

fn finetune(extra: &[&str]) -> DemoReport {
    tch::set_num_threads(1);
    let mut ov = vec![
        ENV_STEPS.to_string(),
        "finetune.eval_episodes=200".to_string(),
    ];
    ov.extend(extra.iter().map(|s| s.to_string()));
    let cfg = Config::resolve("builtin", &ov).unwrap();
    let report = run_demo(&cfg, Device::Cpu, &DemoOptions::default()).unwrap();
    eprintln!("{}", serde_json::to_string(&report).unwrap());
    report
}

#[test]
fn finetuning_lifts_builtin_success_by_25_points() {
    let r = finetune(&[]);
    assert!(
        (0.2..=0.7).contains(&r.prior_success),
        "prior should succeed sometimes, not always: {}",
        r.prior_success
    );
    assert!(
        r.finetuned_success >= r.prior_success + 0.25,
        "prior {:.3} -> finetuned {:.3}",
        r.prior_success,
        r.finetuned_success
    );
}

#[test]
fn proposal_cache_learner_reaches_the_same_success() {
    let cached = finetune(&["replay.proposal_cache=16"]);
    assert!(
        cached.finetuned_success >= cached.prior_success + 0.25,
        "cached: prior {:.3} -> finetuned {:.3}",
        cached.prior_success,
        cached.finetuned_success
    );
}
