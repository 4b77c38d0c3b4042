//! Driver set-up: connect the envs and the agent service, check that everything agrees on
//! the task's shape, create the agent, upload the demos and pretrain.

use std::path::Path;
use std::time::Instant;

use anyhow::{bail, ensure, Context};

use super::{progress_bar, FinetuneOptions, Run};
use crate::demos::{episode_dims, read_episodes};
use crate::env::EnvSpecInfo;
use crate::pb;
use crate::{AgentClient, RemoteEnv};

/// What set-up learned that only the report needs.
pub(crate) struct SetupInfo {
    pub env_id: String,
    pub demo_episodes: usize,
    pub pretrain_steps: u64,
    pub pretrain_s: f64,
}

/// Connects every endpoint concurrently; the error names the endpoint that failed.
async fn connect_envs(
    endpoints: &[String],
    opts: &crate::ConnectOptions,
) -> anyhow::Result<Vec<RemoteEnv>> {
    ensure!(
        !endpoints.is_empty(),
        "no env endpoint given (--env-endpoint ADDR)"
    );
    futures::future::try_join_all(endpoints.iter().map(|addr| async move {
        RemoteEnv::connect_with(addr, opts)
            .await
            .with_context(|| format!("env endpoint {addr}"))
    }))
    .await
}

/// The common spec of all envs: obs_dim and act_dim must agree.
fn agree_specs(envs: &[RemoteEnv]) -> anyhow::Result<EnvSpecInfo> {
    let first = envs[0].spec().clone();
    for env in &envs[1..] {
        let s = env.spec();
        if (s.obs_dim, s.act_dim) != (first.obs_dim, first.act_dim) {
            bail!(
                "env endpoint {} has obs_dim {} and act_dim {}, but {} has obs_dim {} and \
                 act_dim {}: all endpoints must serve the same task",
                env.addr(),
                s.obs_dim,
                s.act_dim,
                envs[0].addr(),
                first.obs_dim,
                first.act_dim
            );
        }
        if s.env_id != first.env_id {
            tracing::warn!(
                "env endpoint {} serves {:?}, {} serves {:?}",
                env.addr(),
                s.env_id,
                envs[0].addr(),
                first.env_id
            );
        }
    }
    Ok(first)
}

/// Reads the demo file and checks every episode against the env spec.
fn read_demos(path: &Path, spec: &EnvSpecInfo, env_addr: &str) -> anyhow::Result<Vec<pb::Episode>> {
    let episodes =
        read_episodes(path).with_context(|| format!("reading demos from {}", path.display()))?;
    ensure!(
        !episodes.is_empty(),
        "demo file {} holds no episodes",
        path.display()
    );
    for (i, ep) in episodes.iter().enumerate() {
        let d = episode_dims(ep)
            .map_err(|e| anyhow::anyhow!("{}: episode {i}: {e}", path.display()))?;
        ensure!(
            (d.obs_dim, d.act_dim) == (spec.obs_dim, spec.act_dim),
            "{}: episode {i} has obs_dim {} and act_dim {}, but the env at {env_addr} has \
             obs_dim {} and act_dim {}",
            path.display(),
            d.obs_dim,
            d.act_dim,
            spec.obs_dim,
            spec.act_dim
        );
    }
    Ok(episodes)
}

/// The driver's overrides, then the user's (later ones win).
fn overrides(opts: &FinetuneOptions, spec: &EnvSpecInfo) -> Vec<String> {
    // A JSON string literal is a valid TOML basic string.
    let name = serde_json::Value::String(spec.env_id.clone()).to_string();
    let mut all = vec![
        format!("seed={}", opts.seed),
        format!("task.name={name}"),
        format!("task.obs_dim={}", spec.obs_dim),
        format!("task.act_dim={}", spec.act_dim),
        format!("finetune.num_envs={}", opts.env_endpoints.len()),
    ];
    all.extend(opts.overrides.iter().cloned());
    all
}

/// Horizon of the agent's chunks, after checking its specs against the env's.
fn agent_horizon(info: &pb::AgentInfo, spec: &EnvSpecInfo) -> anyhow::Result<usize> {
    let obs = info.obs_spec.as_ref().map(|s| s.shape.as_slice());
    let chunk = info.chunk_spec.as_ref().map(|s| s.shape.as_slice());
    match (obs, chunk) {
        (Some([_, o]), Some([_, h, a]))
            if *o == spec.obs_dim as i64 && *a == spec.act_dim as i64 && *h >= 1 =>
        {
            Ok(*h as usize)
        }
        _ => bail!(
            "agent {} has obs_spec {:?} and chunk_spec {:?}, but the env has obs_dim {} and \
             act_dim {} (expected [-1, {}] and [-1, horizon, {}])",
            info.agent_id,
            obs,
            chunk,
            spec.obs_dim,
            spec.act_dim,
            spec.obs_dim,
            spec.act_dim
        ),
    }
}

/// Pretrains with a progress bar; returns the steps run.
async fn pretrain(client: &AgentClient, agent_id: &str, show: bool) -> anyhow::Result<u64> {
    let bar = progress_bar(
        show,
        0,
        "pretrain {bar:30} {pos}/{len} {msg} [{elapsed}<{eta}]",
    );
    let done = client
        .pretrain(agent_id, 0, |p| {
            bar.set_length(p.total);
            bar.set_position(p.step);
            bar.set_message(format!("bc {:.4} val {:.4}", p.train_loss, p.val_loss));
        })
        .await
        .context("pretraining the prior")?;
    bar.finish_and_clear();
    tracing::info!(
        steps = done.step,
        chosen_step = done.chosen_step,
        demo_transitions = done.demo_transitions,
        "pretrained"
    );
    Ok(done.step)
}

/// Everything before the first evaluation.
pub(crate) async fn setup(opts: &FinetuneOptions) -> anyhow::Result<(Run, SetupInfo)> {
    let (envs, client) = tokio::join!(
        connect_envs(&opts.env_endpoints, &opts.env_connect),
        async {
            AgentClient::connect_with(&opts.server, &opts.connect)
                .await
                .with_context(|| format!("agent service at {}", opts.server))
        }
    );
    let (envs, client) = (envs?, client?);
    let spec = agree_specs(&envs)?;
    let demos = read_demos(&opts.demos, &spec, envs[0].addr())?;
    let demo_episodes = demos.len();
    let req = pb::CreateAgentRequest {
        preset: opts.preset.clone(),
        overrides: overrides(opts, &spec),
        ..Default::default()
    };
    let info = client
        .create_agent(req)
        .await
        .with_context(|| format!("creating an agent from preset {:?}", opts.preset))?;
    let agent_id = info.agent_id.clone();
    let horizon = agent_horizon(&info, &spec)?;
    client
        .upload_demos(&agent_id, demos)
        .await
        .with_context(|| format!("uploading {demo_episodes} demo episodes"))?;
    let t = Instant::now();
    let pretrain_steps = pretrain(&client, &agent_id, opts.progress).await?;
    let run = Run {
        client,
        envs,
        agent_id,
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        horizon,
        seed: opts.seed,
        progress: opts.progress,
    };
    let info = SetupInfo {
        env_id: spec.env_id,
        demo_episodes,
        pretrain_steps,
        pretrain_s: t.elapsed().as_secs_f64(),
    };
    Ok((run, info))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> EnvSpecInfo {
        EnvSpecInfo {
            env_id: "builtin".into(),
            obs_dim: 6,
            act_dim: 2,
            max_episode_steps: 60,
            action_low: vec![],
            action_high: vec![],
        }
    }

    #[test]
    fn driver_overrides_come_first_and_quote_the_task_name() {
        let opts = FinetuneOptions {
            server: String::new(),
            env_endpoints: vec!["a:1".into(), "b:2".into()],
            preset: "builtin".into(),
            overrides: vec!["pretrain.steps=300".into()],
            demos: "d.pb".into(),
            env_steps: 10,
            eval_episodes: 0,
            seed: 7,
            checkpoint: None,
            progress: false,
            connect: Default::default(),
            env_connect: Default::default(),
        };
        assert_eq!(
            overrides(&opts, &spec()),
            vec![
                "seed=7",
                "task.name=\"builtin\"",
                "task.obs_dim=6",
                "task.act_dim=2",
                "finetune.num_envs=2",
                "pretrain.steps=300"
            ]
        );
    }

    #[test]
    fn agent_spec_must_match_env() {
        let ts = |shape: Vec<i64>| {
            Some(pb::TensorSpec {
                shape,
                ..Default::default()
            })
        };
        let mut info = pb::AgentInfo {
            obs_spec: ts(vec![-1, 6]),
            chunk_spec: ts(vec![-1, 4, 2]),
            ..Default::default()
        };
        assert_eq!(agent_horizon(&info, &spec()).unwrap(), 4);
        info.chunk_spec = ts(vec![-1, 4, 3]);
        let err = agent_horizon(&info, &spec()).unwrap_err().to_string();
        assert!(err.contains("act_dim 2"), "{err}");
    }
}
