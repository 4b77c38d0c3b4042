//! Learning on fixed seeds: DICE-RL lifts the built-in task's success at least 25 points
//! above the pretrained prior within a few CPU minutes, in f32 with fresh prior samples and
//! with the proposal cache in bf16 (where the CPU has native bf16; f32 elsewhere), and both
//! reach the same success (within 15 points, 3 sigma). Prior and finetuned policy are
//! evaluated on the same 200 fixed seeds.

use dice_server::train::{run_demo, DemoOptions, DemoReport};
use dice_server::Config;
use tch::Device;

fn finetune(extra: &[&str]) -> DemoReport {
    let ov: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
    let cfg = Config::resolve("builtin", &ov).unwrap();
    let report = run_demo(&cfg, Device::Cpu, &DemoOptions::default()).unwrap();
    eprintln!("{extra:?}: {}", serde_json::to_string(&report).unwrap());
    report
}

#[test]
fn finetuning_lifts_success_by_25_points_in_f32_and_in_bf16_with_the_cache() {
    // One libtorch thread per learner, the two learners side by side on two cores. All
    // their randomness comes from per-agent seeded streams, so threads do not interfere.
    tch::set_num_threads(1);
    let (fresh, cached) = std::thread::scope(|s| {
        let fresh = s.spawn(|| finetune(&[]));
        let cached =
            s.spawn(|| finetune(&["replay.proposal_cache=32", "learner.precision=\"bf16\""]));
        (fresh.join().unwrap(), cached.join().unwrap())
    });
    assert_eq!(
        fresh.prior_success, cached.prior_success,
        "both start from the same prior"
    );
    assert!(
        (0.2..=0.7).contains(&fresh.prior_success),
        "the prior should succeed sometimes, not always: {}",
        fresh.prior_success
    );
    for (name, r) in [
        ("f32, fresh samples", &fresh),
        ("bf16, proposal cache", &cached),
    ] {
        assert!(
            r.finetuned_success >= r.prior_success + 0.25,
            "{name}: prior {:.3} -> finetuned {:.3}",
            r.prior_success,
            r.finetuned_success
        );
    }
    // 200 episodes give each rate a standard error of about 3.5 points, so two learners that
    // reach the same success differ by less than 15 points (3 sigma of the difference).
    let gap = (fresh.finetuned_success - cached.finetuned_success).abs();
    assert!(
        gap <= 0.15,
        "cached {:.3} vs fresh {:.3}",
        cached.finetuned_success,
        fresh.finetuned_success
    );
}
