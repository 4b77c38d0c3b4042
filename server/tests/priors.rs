//! Priors: deterministic sampling given z, and BC pretraining that fits the demos.

mod common;

use common::{demos, tiny_config};
use dice_server::prior::build_prior;
use dice_server::train::pretrained_agent;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

fn sample_twice(kind: &str) -> (Tensor, Tensor, Tensor) {
    // Every test of this binary runs on one intra-op thread: the thread count is process
    // wide, and a GEMM split over a different count rounds differently, so a parallel
    // test switching it between the two samples would break bit-equality.
    tch::set_num_threads(1);
    tch::manual_seed(3);
    let cfg = tiny_config(&[&format!("prior.kind=\"{kind}\"")]);
    let vs = VarStore::new(Device::Cpu);
    let prior = build_prior(&(vs.root() / "prior"), &cfg, 0.0).unwrap();
    // Non-zero output weights so samples depend on the network.
    tch::no_grad(|| {
        for (_, mut t) in vs.variables() {
            let _ = t.normal_(0.0, 0.2);
        }
    });
    let obs = Tensor::randn([5, 6], (Kind::Float, Device::Cpu));
    let z = Tensor::randn([5, 8], (Kind::Float, Device::Cpu));
    let z2 = Tensor::randn([5, 8], (Kind::Float, Device::Cpu));
    let a = prior.sample(&obs, &z).unwrap();
    tch::manual_seed(99); // the global generator must not matter
    let b = prior.sample(&obs, &z).unwrap();
    let c = prior.sample(&obs, &z2).unwrap();
    (a, b, c)
}

#[test]
fn flow_sampling_is_deterministic_given_z() {
    let (a, b, c) = sample_twice("flow");
    assert!(a.equal(&b));
    assert!(
        f64::try_from((a - c).abs().max()).unwrap() > 1e-4,
        "different z must give different chunks"
    );
}

#[test]
fn ddim_sampling_is_deterministic_given_z() {
    let (a, b, c) = sample_twice("diffusion");
    assert!(a.equal(&b));
    assert!(f64::try_from((a - c).abs().max()).unwrap() > 1e-4);
}

fn pretrained_bc_loss_drops(kind: &str, net: &str) {
    tch::set_num_threads(1);
    let cfg = tiny_config(&[
        &format!("prior.kind=\"{kind}\""),
        &format!("prior.net=\"{net}\""),
        "pretrain.steps=300",
        "pretrain.lr=1e-3",
        "prior.unet_base=16",
    ]);
    let demos = demos(8, 5);
    let mut agent = pretrained_agent(&cfg, &demos, Device::Cpu, false, None).unwrap();
    let report = agent.pretrain(&demos, None, false).unwrap();
    let first = report.train_loss.first().unwrap().1;
    let last = report.train_loss.last().unwrap().1;
    assert!(last < first, "{kind}/{net}: loss {first} -> {last}");
    assert_eq!(report.val_loss.len(), 3);
}

#[test]
fn flow_pretraining_reduces_the_bc_loss() {
    pretrained_bc_loss_drops("flow", "res_mlp");
}

#[test]
fn diffusion_pretraining_reduces_the_bc_loss() {
    pretrained_bc_loss_drops("diffusion", "res_mlp");
}

#[test]
fn unet_flow_prior_pretrains() {
    pretrained_bc_loss_drops("flow", "unet1d");
}

/// A fresh agent with its normaliser fitted on `demos`, not pretrained yet.
fn unpretrained_agent(
    cfg: dice_server::Config,
    demos: &[dice_server::replay::Episode],
) -> dice_server::Agent {
    let obs: Vec<f32> = demos.iter().flat_map(|d| d.obs.iter().copied()).collect();
    let act: Vec<f32> = demos
        .iter()
        .flat_map(|d| d.actions.iter().copied())
        .collect();
    let norm = dice_server::agent::normalize::Normalizer::fit(&obs, 6, &act, 2).unwrap();
    dice_server::Agent::new(cfg, Device::Cpu, norm).unwrap()
}

#[test]
fn pretraining_writes_periodic_checkpoints() {
    tch::set_num_threads(1);
    let cfg = tiny_config(&[
        "pretrain.steps=200",
        "pretrain.checkpoint_every=100",
        "pretrain.select=\"best_val\"",
    ]);
    let demos = demos(6, 6);
    let mut agent = unpretrained_agent(cfg, &demos);
    let dir = std::env::temp_dir().join(format!("dice-pretrain-ckpt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let report = agent.pretrain(&demos, Some(&dir), false).unwrap();
    assert!(dir.join("prior_step100.safetensors").exists());
    assert!(dir.join("prior_step200.safetensors").exists());
    let steps = dice_server::agent::pretrain_checkpoint_steps(&dir);
    assert_eq!(steps, vec![100, 200]);
    assert!([100, 200].contains(&report.chosen_step));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn select_step_keeps_that_intermediate_checkpoint() {
    tch::set_num_threads(1);
    let demos = demos(6, 7);
    let early = tiny_config(&[
        "pretrain.steps=300",
        "pretrain.checkpoint_every=100",
        "pretrain.select_step=100",
    ]);
    let short = tiny_config(&["pretrain.steps=100", "pretrain.checkpoint_every=100"]);
    let mut a = pretrained_agent(&early, &demos, Device::Cpu, false, None).unwrap();
    let mut b = pretrained_agent(&short, &demos, Device::Cpu, false, None).unwrap();
    // Stopping at step 100 of a 300-step run keeps exactly the weights of a 100-step run.
    let obs = common::start_obs(3);
    let pa = common::act_seeded(&mut a, &obs, dice_server::agent::act::ActMode::PriorOnly, 1);
    let pb = common::act_seeded(&mut b, &obs, dice_server::agent::act::ActMode::PriorOnly, 1);
    assert_eq!(pa.chunks, pb.chunks);
    let bad = dice_server::Config::resolve("builtin", &["pretrain.select_step=123".into()]);
    assert!(bad
        .unwrap_err()
        .to_string()
        .contains("pretrain.select_step"));
}

#[test]
fn early_stopping_reports_the_checkpoint_it_kept() {
    // A zero learning rate leaves the validation loss flat, so patience 1 stops at the
    // second checkpoint; the kept one (step 100) must stay the reported choice.
    tch::set_num_threads(1);
    let cfg = tiny_config(&[
        "pretrain.steps=500",
        "pretrain.checkpoint_every=100",
        "pretrain.lr=0.0",
        "pretrain.patience=1",
        "pretrain.select_step=100",
    ]);
    let demos = demos(6, 8);
    let mut agent = unpretrained_agent(cfg, &demos);
    let report = agent.pretrain(&demos, None, false).unwrap();
    assert_eq!(report.steps_run, 200, "{report:?}");
    assert_eq!(report.chosen_step, 100, "{report:?}");
}
