//! Pixel priors: the ResNet-18 encoder trained with the prior by BC on images, frozen
//! afterwards, and every path that turns images into states (demo buffer, acting, pushes,
//! checkpoints).
//!
//! The task is synthetic: each demonstration's action is the position of a white square
//! in its camera image, and the proprio carries nothing, so only a prior that learned to
//! see can act well.

use dice_server::agent::act::{ActMode, ActOutput, ActRequest};
use dice_server::replay::{Episode, Step};
use dice_server::train::pretrained_agent;
use dice_server::{Agent, Config, DiceError};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use tch::Device;

const SIDE: usize = 96;
const SQUARE: usize = 12;
const STEPS: usize = 4;

fn config(extra: &[&str]) -> Config {
    let mut ov: Vec<String> = [
        "task.obs_dim=2",
        "task.act_dim=2",
        "task.horizon=2",
        r#"vision.cameras=["front"]"#,
        "vision.image_size=96",
        "vision.crop=84",
        "vision.width=8",
        "vision.keypoints=8",
        "prior.width=64",
        "prior.blocks=1",
        "pretrain.steps=1200",
        "pretrain.ema_decay=0.99",
        "pretrain.lr=1e-3",
        "pretrain.batch_size=32",
        "pretrain.checkpoint_every=600",
        "actor.hidden=[32, 32]",
        "critic.hidden=[32, 32]",
        "critic.ensemble_size=2",
        "learner.batch_size=16",
        "learner.k_actor=2",
        "learner.k_target=2",
        "act.k=4",
        "replay.proposal_cache=2",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    ov.extend(extra.iter().map(|s| s.to_string()));
    Config::resolve("builtin", &ov).expect("vision config resolves")
}

/// A black RGB image with a white square centred at `(u, v)` in `[-1, 1]^2` (column, row).
fn square_image(u: f32, v: f32) -> Vec<u8> {
    let span = (SIDE - SQUARE) as f32;
    let (left, top) = (
        ((u + 1.0) / 2.0 * span).round() as usize,
        ((v + 1.0) / 2.0 * span).round() as usize,
    );
    let mut img = vec![0u8; SIDE * SIDE * 3];
    for row in top..top + SQUARE {
        for col in left..left + SQUARE {
            img[(row * SIDE + col) * 3..(row * SIDE + col + 1) * 3].fill(255);
        }
    }
    img
}

/// A square position and uninformative proprio.
fn draw(rng: &mut StdRng) -> ((f32, f32), [f32; 2]) {
    let mut u = || rng.random_range(-0.8f32..0.8);
    ((u(), u()), [u(), u()])
}

/// `n` demos: the square stays put for the episode, every action is its position.
fn demos(n: usize, seed: u64) -> Vec<Episode> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let ((u, v), _) = draw(&mut rng);
            let obs: Vec<f32> = (0..=STEPS).flat_map(|_| draw(&mut rng).1).collect();
            let actions = [u, v].repeat(STEPS);
            let mut rewards = vec![0.0; STEPS];
            rewards[STEPS - 1] = 1.0;
            Episode {
                images: vec![square_image(u, v).repeat(STEPS + 1)],
                ..Episode::new(obs, actions, rewards, true)
            }
        })
        .collect()
}

fn act(agent: &mut Agent, obs: &[f32], images: &[u8], mode: ActMode) -> ActOutput {
    agent
        .act(&ActRequest {
            obs: obs.into(),
            mode,
            k: None,
            seed: Some(7),
            return_candidates: false,
            latents: None,
            images: vec![images.into()],
        })
        .expect("act")
}

#[test]
fn a_pixel_prior_acts_on_what_only_its_images_show() {
    tch::set_num_threads(1);
    let cfg = config(&[]);
    assert_eq!(cfg.state_dim(), 2 + 2 * 8);
    let demos = demos(150, 0);
    let mut agent = pretrained_agent(&cfg, &demos, Device::Cpu, false, None).unwrap();
    // The demo buffer holds states: proprio then features.
    assert_eq!(agent.replay.demo.len(), 150 * STEPS);

    // Held-out squares: the prior's actions follow them.
    let mut rng = StdRng::seed_from_u64(99);
    let (mut obs, mut images, mut want) = (vec![], vec![], vec![]);
    for _ in 0..40 {
        let ((u, v), p) = draw(&mut rng);
        obs.extend(p);
        images.extend(square_image(u, v));
        want.extend([u, v]);
    }
    let out = act(&mut agent, &obs, &images, ActMode::PriorOnly);
    let got: Vec<f32> = out.chunks.chunks(4).flat_map(|c| [c[0], c[1]]).collect();
    let mae = got
        .iter()
        .zip(&want)
        .map(|(g, w)| (g - w).abs())
        .sum::<f32>()
        / want.len() as f32;
    let guess_zero = want.iter().map(|w| w.abs()).sum::<f32>() / want.len() as f32;
    eprintln!("held-out error {mae:.3}, blind guess {guess_zero:.3}");
    assert!(
        mae < 0.4 * guess_zero,
        "prior error {mae:.3} against {guess_zero:.3} for a blind guess"
    );

    // Acting is a function of the images: the same request twice gives the same chunks,
    // and other images other chunks.
    let again = act(&mut agent, &obs, &images, ActMode::PriorOnly);
    assert_eq!(out.chunks, again.chunks);
    let mut moved = images.clone();
    moved.rotate_left(SIDE * SIDE * 3);
    assert_ne!(
        act(&mut agent, &obs, &moved, ActMode::PriorOnly).chunks,
        out.chunks
    );

    // States: the raw proprio, then the frozen encoder's features in [-1, 1].
    let states = agent.encode_states(&obs, &[&images]).unwrap();
    let d = cfg.state_dim();
    assert_eq!(states.len(), 40 * d);
    assert_eq!(&states[..2], &obs[..2]);
    assert!(states
        .chunks(d)
        .all(|s| s[2..].iter().all(|f| f.abs() <= 1.0)));

    // Online steps arrive as states and train like any others.
    let frames = [square_image(0.1, -0.2), square_image(0.1, -0.2)].concat();
    let proprio = [0.1, 0.2, 0.3, 0.4];
    let s = agent.encode_states(&proprio, &[&frames]).unwrap();
    for last in [false, true] {
        let step = Step {
            obs: &s[..d],
            action: &[0.1, -0.2],
            reward: f32::from(u8::from(last)),
            terminated: last,
            truncated: false,
            next_obs: &s[d..],
            proposals: None,
            next_proposals: None,
        };
        agent.observe_step(0, &step).unwrap();
    }
    assert_eq!(agent.replay.online.len(), 2);
    for _ in 0..2 {
        agent.train_step().unwrap();
    }

    // A checkpoint keeps the encoder: the loaded agent acts identically.
    let dir = std::env::temp_dir().join(format!("dice-vision-{}", std::process::id()));
    agent.save(&dir).unwrap();
    let mut loaded = Agent::load(&dir, Device::Cpu).unwrap();
    let a = act(&mut agent, &obs, &images, ActMode::BestOfN);
    let b = act(&mut loaded, &obs, &images, ActMode::BestOfN);
    assert_eq!(a.chunks, b.chunks);
    assert_eq!(a.q, b.q);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn images_that_do_not_match_the_cameras_are_refused_by_name() {
    tch::set_num_threads(1);
    let cfg = config(&[]);
    let norm = dice_server::agent::demo_normalizer(&cfg, &demos(2, 1)).unwrap();
    let mut agent = Agent::new(cfg, Device::Cpu, norm).unwrap();
    let img = square_image(0.0, 0.0);
    let field = |r: Result<ActOutput, DiceError>| match r {
        Err(DiceError::InvalidArgument { field, .. }) => field,
        other => panic!("expected an invalid argument, got {other:?}"),
    };
    fn req(images: Vec<&[u8]>) -> ActRequest<'_> {
        ActRequest {
            obs: vec![0.0, 0.0].into(),
            mode: ActMode::PriorOnly,
            k: None,
            seed: Some(1),
            return_candidates: false,
            latents: None,
            images: images.into_iter().map(Into::into).collect(),
        }
    }
    assert_eq!(field(agent.act(&req(vec![]))), "images");
    assert_eq!(field(agent.act(&req(vec![&img, &img]))), "images");
    assert_eq!(field(agent.act(&req(vec![&img[1..]]))), "images[front]");
    assert!(agent.act(&req(vec![&img])).is_ok());
    // A demo without its images is refused when the demo buffer is filled.
    let mut bare = demos(1, 2);
    bare[0].images.clear();
    match agent.add_demos(&bare) {
        Err(DiceError::InvalidArgument { field, .. }) => assert_eq!(field, "episode.images"),
        other => panic!("expected an invalid argument, got {other:?}"),
    }
    assert_eq!(agent.replay.demo.len(), 0);
    // And by pretraining.
    match agent.pretrain(&bare, None, false) {
        Err(DiceError::InvalidArgument { field, .. }) => assert_eq!(field, "episode.images"),
        other => panic!("expected an invalid argument, got {other:?}"),
    }
    // A state agent takes no images.
    let state = Config::resolve("builtin", &[]).unwrap();
    let norm = dice_server::agent::normalize::Normalizer::identity(6, 2);
    let mut plain = Agent::new(state, Device::Cpu, norm).unwrap();
    let r = plain.act(&ActRequest {
        obs: vec![0.0; 6].into(),
        images: vec![img.as_slice().into()],
        ..req(vec![])
    });
    assert_eq!(field(r), "images");
    // And the config checks its fields.
    for (ov, key) in [
        ("vision.crop=100", "vision.crop"),
        ("vision.crop=32", "vision.crop"),
        (r#"vision.cameras=["a", "a"]"#, "vision.cameras"),
        ("vision.keypoints=0", "vision.keypoints"),
    ] {
        let mut all: Vec<String> = vec![r#"vision.cameras=["front"]"#.into()];
        all.push(ov.into());
        match Config::resolve("builtin", &all) {
            Err(DiceError::InvalidArgument { field, .. }) => assert_eq!(field, key, "{ov}"),
            other => panic!("{ov}: expected an invalid argument, got {other:?}"),
        }
    }
}
