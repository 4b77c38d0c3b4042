//! End-to-end tests of the client against the real `dice` binary (`DICE_BIN`, else
//! `$CARGO_TARGET_DIR/release/dice`, else `<workspace>/target/release/dice`): an Agent
//! service, Env services over the built-in task and demos written by `dice demos`.

mod common;

use common::{dice_bin, spawn_service, Scratch, Service};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use dice_client::demos::read_episodes;
use dice_client::pb::{self, ActMode};
use dice_client::{
    act_request, image_map, run_finetune, AgentClient, Camera, FinetuneOptions, RemoteEnv,
    Transitions,
};

/// `dice serve` with its data under `dir`.
fn serve(dir: &Path) -> Service {
    let data = dir.join("data");
    let data = data.to_str().expect("utf-8 temp path");
    let args = ["serve", "--addr", "127.0.0.1:0", "--data-dir", data];
    spawn_service(&args, &dir.join("serve.log"))
}

/// `dice serve-env --task builtin`, logging to `dir/<name>.log`.
fn serve_env(dir: &Path, name: &str) -> Service {
    let args = ["serve-env", "--task", "builtin", "--addr", "127.0.0.1:0"];
    spawn_service(&args, &dir.join(format!("{name}.log")))
}

/// Writes `episodes` expert demos with `dice demos` and returns the file.
fn write_demos(dir: &Path, episodes: usize) -> PathBuf {
    let out = dir.join("demos.pb");
    let status = Command::new(dice_bin())
        .args([
            "demos",
            "--task",
            "builtin",
            "--episodes",
            &episodes.to_string(),
        ])
        .args(["--seed", "1", "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .status()
        .expect("running dice demos");
    assert!(status.success(), "dice demos failed: {status}");
    out
}

/// The full client surface against one server and one env.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_round_trip_against_the_binary() {
    let dir = Scratch::new("round-trip");
    let (server, env_svc) = (serve(&dir.0), serve_env(&dir.0, "env"));
    let demos = read_episodes(write_demos(&dir.0, 12)).expect("read demos");
    let client = AgentClient::connect(server.addr()).await.expect("connect");
    let si = client.server_info();
    assert!(
        si.max_message_bytes > 0 && si.presets.iter().any(|p| p == "builtin"),
        "{si:?}"
    );

    let overrides = ["pretrain.steps=200", "learner.batch_size=64"];
    let req = pb::CreateAgentRequest {
        preset: "builtin".into(),
        overrides: overrides.iter().map(|s| s.to_string()).collect(),
        ..Default::default()
    };
    let info = client.create_agent(req).await.expect("create agent");
    let id = info.agent_id.clone();
    assert!(!info.ready);
    assert_eq!(
        info.obs_spec.as_ref().map(|s| s.shape.clone()),
        Some(vec![-1, 6])
    );
    let chunk_shape = info
        .chunk_spec
        .as_ref()
        .map(|s| s.shape.clone())
        .unwrap_or_default();
    assert!(
        matches!(chunk_shape.as_slice(), [-1, h, 2] if *h >= 1),
        "{chunk_shape:?}"
    );
    let h = chunk_shape[1] as usize;

    let steps: i64 = demos
        .iter()
        .map(|e| e.rewards.as_ref().unwrap().shape[0])
        .sum();
    let up = client
        .upload_demos(&id, demos.clone())
        .await
        .expect("upload");
    assert_eq!(
        (up.episodes, up.steps, up.pending_demos),
        (12, steps as u64, 12)
    );

    let mut progress = Vec::new();
    let done = client
        .pretrain(&id, 0, |p| progress.push(p.clone()))
        .await
        .expect("pretrain");
    assert!(
        progress.len() >= 2,
        "one progress message at least before done"
    );
    assert!(progress[..progress.len() - 1].iter().all(|p| !p.done));
    assert_eq!((done.step, done.total), (200, 200));
    assert!(done.demo_transitions > 0);
    let info = client.describe(&id).await.expect("describe");
    assert!(info.ready && info.pending_demos == 0, "{info:?}");

    let env = RemoteEnv::connect(env_svc.addr())
        .await
        .expect("connect env");
    assert_eq!((env.spec().obs_dim, env.spec().act_dim), (6, 2));
    assert_eq!(env.spec().max_episode_steps, 60);
    let obs = env.reset(Some(3)).await.expect("reset");
    let two: Vec<f32> = obs.iter().chain(obs.iter()).copied().collect();
    let k = info.default_k.max(1) as i64;
    let mut acts = 0u64;
    for mode in [
        ActMode::Unspecified,
        ActMode::PriorOnly,
        ActMode::Residual,
        ActMode::BestOfN,
    ] {
        let out = client
            .act(act_request(&id, &two, 6, mode, Some(5)))
            .await
            .expect("act");
        acts += 1;
        assert_eq!(
            (out.states, out.horizon, out.act_dim),
            (2, h, 2),
            "{mode:?}"
        );
        assert!(
            out.chosen.iter().all(|&c| c < k),
            "{mode:?}: {:?} >= {k}",
            out.chosen
        );
        assert_eq!(out.q.len(), 2);
    }
    let mut req = act_request(&id, &two, 6, ActMode::BestOfN, Some(5));
    req.return_candidates = true;
    let a = client.act(req.clone()).await.expect("act with candidates");
    let b = client.act(req).await.expect("act again");
    acts += 2;
    assert_eq!(a.num_candidates as i64, k);
    assert_eq!(
        a.chunks, b.chunks,
        "same seed and weights give the same chunks"
    );
    let heads = info.critic_heads as usize;
    assert_eq!(
        a.q_heads.as_ref().map(Vec::len),
        Some(heads * 2 * k as usize)
    );

    // Step one chunk and push exactly the executed steps.
    let out = env.step(a.chunk(0), h).await.expect("step");
    let mut tr = Transitions::new(6, 2);
    let mut before = obs.clone();
    for (i, next) in out.observations.iter().enumerate() {
        let last = i + 1 == out.executed();
        let action = &a.chunk(0)[i * 2..i * 2 + 2];
        let (term, trunc) = (last && out.terminated, last && out.truncated);
        tr.push_step(0, &before, action, out.rewards[i], term, trunc, next);
        before.clone_from(next);
    }
    let (session, seq) = client.push_session().await;
    let ack = client.push(&id, &tr).await.expect("push");
    assert_eq!((ack.accepted, ack.duplicate), (tr.len() as u64, false));
    let again = client
        .push_request(tr.to_request(&id, &session, seq))
        .await
        .expect("repeat push");
    assert_eq!((again.accepted, again.duplicate), (0, true));
    assert_eq!(client.push_session().await, (session, seq + 1));

    let trained = client.train(&id, 3).await.expect("train");
    assert_eq!(trained.steps, 3);
    assert!(
        trained.losses.keys().any(|k| k.starts_with("critic/")),
        "{:?}",
        trained.losses
    );

    let stats = client.stats(&id).await.expect("stats");
    let c = stats.counters.unwrap_or_default();
    assert_eq!(c.grad_steps, 3);
    assert_eq!(c.env_steps, tr.len() as u64);
    assert_eq!(stats.pushed_steps, tr.len() as u64);
    assert_eq!(stats.duplicate_pushes, 1);
    assert_eq!(stats.act_requests, acts);
    assert_eq!(stats.demo_transitions, done.demo_transitions);
    if !out.done() {
        assert_eq!(stats.staged_steps, tr.len() as u64);
    }

    let ck = client.save_checkpoint(&id, "it-ckpt").await.expect("save");
    assert_eq!(ck.name, "it-ckpt");
    assert!(
        ck.bytes > 0 && ck.counters.map(|c| c.grad_steps) == Some(3),
        "{ck:?}"
    );
    let list = client.list_checkpoints().await.expect("list checkpoints");
    assert!(list.iter().any(|c| c.name == "it-ckpt"));
    client.load_checkpoint(&id, "it-ckpt").await.expect("load");

    let bad = client
        .act(act_request(&id, &[0.0; 5], 5, ActMode::BestOfN, None))
        .await;
    let err = bad.expect_err("obs of width 5 must be refused");
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument), "{err}");
    assert!(
        err.status().is_some_and(|s| s.message().contains("obs")),
        "{err}"
    );
    let missing = client
        .describe("no-such-agent")
        .await
        .expect_err("unknown agent");
    assert_eq!(missing.code(), Some(tonic::Code::NotFound), "{missing}");

    assert!(client
        .list_agents()
        .await
        .expect("list")
        .iter()
        .any(|a| a.agent_id == id));
    client.delete(&id).await.expect("delete");
    assert!(!client
        .list_agents()
        .await
        .expect("list")
        .iter()
        .any(|a| a.agent_id == id));
    env.close().await.expect("close env");
}

/// Side of the test's square images.
const SIDE: usize = 40;

/// Images of the built-in task's observations for a one-camera pixel agent: `[rows, SIDE,
/// SIDE, 3]`, a bright square on black whose place follows the observation's first two
/// values (the encoder's spatial softmax sees where things are), so acting depends on it.
fn pictures(obs: &[f32], obs_dim: usize) -> Vec<u8> {
    let cell = |v: f32| ((v.clamp(-1.0, 1.0) + 1.0) * 14.0) as usize; // 0 ..= 28
    obs.chunks(obs_dim)
        .flat_map(|row| {
            let (r0, c0) = (cell(row[1]), cell(row[0]));
            (0..SIDE * SIDE * 3).map(move |i| {
                let (r, c) = (i / (3 * SIDE), (i / 3) % SIDE);
                let inside = (r0..r0 + 12).contains(&r) && (c0..c0 + 12).contains(&c);
                if inside {
                    250
                } else {
                    10
                }
            })
        })
        .collect()
}

/// A pixel agent through the typed client: demos with images, acting from images,
/// pushes with their images and the final images of an ending step, and refusals.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_pixel_agent_takes_images_with_every_observation() {
    let dir = Scratch::new("pixels");
    let server = serve(&dir.0);
    let mut demos = read_episodes(write_demos(&dir.0, 6)).expect("read demos");
    for ep in &mut demos {
        let obs = ep.obs.as_ref().expect("obs");
        let rows = obs.shape[0] as usize;
        let values = dice_client::tensor::to_f32(obs).expect("f32 obs");
        let cam = Camera {
            name: "cam".into(),
            shape: [SIDE, SIDE, 3],
        };
        let pics = pictures(&values, 6);
        ep.images = Some(image_map(&[cam], &[&pics], rows).expect("episode images"));
    }
    let client = AgentClient::connect(server.addr()).await.expect("connect");
    let overrides = [
        r#"vision.cameras=["cam"]"#,
        "vision.image_size=40",
        "vision.crop=36",
        "vision.width=8",
        "vision.keypoints=4",
        "pretrain.steps=30",
        "pretrain.checkpoint_every=30",
        "pretrain.batch_size=16",
    ];
    let req = pb::CreateAgentRequest {
        preset: "builtin".into(),
        overrides: overrides.iter().map(|s| s.to_string()).collect(),
        ..Default::default()
    };
    let info = client.create_agent(req).await.expect("create pixel agent");
    let id = info.agent_id.clone();
    let cameras = Camera::of(&info).expect("cameras");
    assert_eq!(
        cameras,
        vec![Camera {
            name: "cam".into(),
            shape: [SIDE, SIDE, 3]
        }]
    );
    client.upload_demos(&id, demos).await.expect("upload");
    client.pretrain(&id, 0, |_| {}).await.expect("pretrain");

    // Acting: the same obs with other images gives other chunks (same seed and weights).
    let obs = [
        0.3f32, -0.2, 0.1, 0.0, 0.5, -0.5, -1.5, 0.2, 0.1, 0.0, 0.5, -0.5,
    ];
    let act = |pics: Vec<u8>| {
        let mut req = act_request(&id, &obs, 6, ActMode::BestOfN, Some(4));
        req.images = Some(image_map(&cameras, &[&pics], 2).expect("act images"));
        client.act(req)
    };
    let a = act(pictures(&obs, 6)).await.expect("act with images");
    let b = act(pictures(&obs, 6)).await.expect("act again");
    let moved: Vec<f32> = obs.iter().map(|v| -v).collect();
    let other = act(pictures(&moved, 6))
        .await
        .expect("act with other images");
    assert_eq!(a.states, 2);
    assert_eq!(a.chunks, b.chunks);
    assert_ne!(a.chunks, other.chunks, "acting reads the images");
    let blind = client
        .act(act_request(&id, &obs, 6, ActMode::BestOfN, Some(4)))
        .await
        .expect_err("a pixel agent needs images");
    assert_eq!(blind.code(), Some(tonic::Code::InvalidArgument), "{blind}");
    assert!(blind.to_string().contains("images[cam]"), "{blind}");

    // Pushing: two steps of one env, the second ends its episode.
    let mut tr = Transitions::with_cameras(6, 2, cameras.clone());
    let (s0, s1, s2) = (&obs[..6], &obs[6..], [0.9f32; 6]);
    tr.push_step(0, s0, &[0.1, 0.2], 0.0, false, false, s1);
    tr.push_images(&[&pictures(s0, 6)], None)
        .expect("images of step 0");
    tr.push_step(0, s1, &[0.1, 0.2], 1.0, true, false, &s2);
    let final_pics = pictures(&s2, 6);
    tr.push_images(&[&pictures(s1, 6)], Some(&[&final_pics]))
        .expect("images of step 1");
    let ack = client.push(&id, &tr).await.expect("push with images");
    assert_eq!(ack.accepted, 2);
    let stats = client.stats(&id).await.expect("stats");
    assert_eq!(stats.counters.unwrap_or_default().env_steps, 2);
    assert_eq!(stats.pushed_steps, 2);

    // A push without its images is refused by the client before anything is sent.
    let mut bare = Transitions::with_cameras(6, 2, cameras);
    bare.push_step(1, s0, &[0.1, 0.2], 0.0, false, false, s1);
    let err = client.push(&id, &bare).await.expect_err("no images");
    assert!(err.to_string().contains("transitions.images[cam]"), "{err}");
    let stats = client.stats(&id).await.expect("stats");
    assert_eq!(stats.pushed_steps, 2, "nothing stored");
}

/// The driver against two Env services and one Agent service, on a small budget.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn run_finetune_against_two_env_services() {
    let dir = Scratch::new("finetune");
    let server = serve(&dir.0);
    let envs = [serve_env(&dir.0, "env0"), serve_env(&dir.0, "env1")];
    let demos = write_demos(&dir.0, 20);
    let opts = FinetuneOptions {
        server: server.addr().to_string(),
        env_endpoints: envs.iter().map(|e| e.addr().to_string()).collect(),
        preset: "builtin".into(),
        // The preset starts learning at 1000 env steps; this budget is smaller.
        overrides: vec![
            "pretrain.steps=300".into(),
            "learner.learning_starts=100".into(),
            "learner.batch_size=64".into(),
        ],
        demos,
        env_steps: 800,
        eval_episodes: 4,
        seed: 7,
        checkpoint: Some("ft-ckpt".into()),
        progress: false,
        connect: Default::default(),
        env_connect: Default::default(),
    };
    let report = run_finetune(&opts).await.expect("run_finetune");
    println!("{}", serde_json::to_string(&report).unwrap_or_default());
    assert_eq!(report.endpoints.len(), 2);
    assert_eq!(report.env_id, "builtin");
    assert_eq!(report.env_steps, 800, "the budget is executed exactly");
    assert!(report.grad_steps > 0, "{report:?}");
    assert!(
        report.episodes > 0 && report.online_transitions > 0,
        "{report:?}"
    );
    assert!(report.eval_env_steps > 0 && report.eval_episodes == 4);
    for s in [report.prior_success, report.finetuned_success] {
        assert!(s.is_some_and(|s| (0.0..=1.0).contains(&s)), "{report:?}");
    }
    assert!((0.0..=1.0).contains(&report.train_success));
    let client = AgentClient::connect(server.addr()).await.expect("connect");
    let stats = client.stats(&report.agent_id).await.expect("stats");
    println!("{stats:?}");
    let c = stats.counters.unwrap_or_default();
    assert_eq!(c.env_steps, 800);
    assert_eq!(stats.pushed_steps, 800);
    assert!(
        !client
            .describe(&report.agent_id)
            .await
            .expect("describe")
            .background_training
    );
    let list = client.list_checkpoints().await.expect("list checkpoints");
    assert!(list.iter().any(|c| c.name == "ft-ckpt"));
}
