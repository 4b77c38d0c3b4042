"""The `.venv-vla` side of tests/python/test_vla_pi0.py: run as `python vla_pi0_child.py CHECK`.

Each check measures in the VLA venv (pi-zero-pytorch, openpi-client, numpy 2) and prints
one line `RESULT <json>` that the test, in the project venv, asserts on:

- `policy`: `PiZeroPolicy` shapes, determinism in the noise, the package's own sampler;
- `runner ADDRESS`: a `VlaRunner` session through `PiZeroPolicy` on `PointReach` (below)
  against the `dice serve` at ADDRESS, what the client did;
- `openpi`: `OpenPiPolicy` against `serve_standin`, and its errors;
- `pretrain`: `pretrain_pi0` on synthetic demos (a chunk a function of the state): the
  loss, determinism, what `sample` gives after, the objective against `velocity`, errors.
"""

from __future__ import annotations

import doctest
import json
import sys
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import SyncVectorEnv
from gymnasium.wrappers import TimeLimit

import dice_rl
from dice_rl import vla, vla_openpi, vla_pi0

from recorders import Recorder, StepCounter

torch.set_num_threads(1)
H, A, STATE, IMAGE = 4, 2, 4, 16


class PointReach(gym.Env):
    """A point moves to a goal in [-1, 1]^2: state `[x, y, gx, gy]` and a 16 x 16 image.

    Actions `[dx, dy]` in [-1, 1] move it by 0.1 each; reward 1 and `terminated` once it is
    within 0.1 of the goal. The image is black with the point's pixel red and the goal's
    green.
    """

    observation_space = gym.spaces.Dict(
        {
            "state": gym.spaces.Box(-1.0, 1.0, (STATE,), np.float32),
            "image": gym.spaces.Box(0, 255, (IMAGE, IMAGE, 3), np.uint8),
        }
    )
    action_space = gym.spaces.Box(-1.0, 1.0, (A,), np.float32)

    def __init__(self) -> None:
        self.pos = np.zeros(2, np.float32)
        self.goal = np.zeros(2, np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        image = np.zeros((IMAGE, IMAGE, 3), np.uint8)
        for xy, channel in ((self.pos, 0), (self.goal, 1)):
            i, j = np.clip(((xy + 1.0) / 2.0 * (IMAGE - 1)).round().astype(int), 0, IMAGE - 1)
            image[i, j, channel] = 255
        return {"state": np.concatenate([self.pos, self.goal]), "image": image}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-0.8, 0.8, 2).astype(np.float32)
        self.goal = self.np_random.uniform(-0.8, 0.8, 2).astype(np.float32)
        return self._obs(), {"success": False}

    def step(self, action):
        move = np.clip(np.asarray(action, np.float32), -1.0, 1.0) * 0.1
        self.pos = np.clip(self.pos + move, -1.0, 1.0).astype(np.float32)
        success = bool(np.linalg.norm(self.pos - self.goal) < 0.1)
        return self._obs(), float(success), success, False, {"success": success}


def expert(row: np.ndarray) -> np.ndarray:
    """Straight to the goal, from a packed row (the state first)."""
    s = row[:STATE]
    return np.clip((s[2:] - s[:2]) / 0.1, -1.0, 1.0).astype(np.float32)


def small_policy(**kwargs: Any) -> vla_pi0.PiZeroPolicy:
    return vla_pi0.PiZeroPolicy.small(
        STATE, A, H, image_size=IMAGE, instruction="reach the green dot", obs_image=True,
        steps=5, **kwargs,
    )  # fmt: skip


def doctests(module: Any) -> list[int]:
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    return [result.attempted, result.failed]


def error(fn: Any) -> str:
    """The message of the exception `fn()` raises ("" when none)."""
    try:
        fn()
    except Exception as err:
        return f"{type(err).__name__}: {err}"
    return ""


def maxdiff(x: Any, y: Any) -> float:
    return float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))


# -- checks ------------------------------------------------------------------------------


def check_policy() -> dict[str, Any]:
    policy = small_policy()
    rng = np.random.default_rng(0)
    env = vla_pi0.PackedObservation(PointReach(), policy)
    obs = np.stack([env.reset(seed=i)[0] for i in range(3)])
    noise = rng.standard_normal((3, 5, H, A), dtype=np.float32)
    torch_rng = torch.get_rng_state()
    training = policy.model.training
    chunks = policy.sample(obs, noise)
    latents = policy.embed(obs)
    out: dict[str, Any] = {
        "doctests": doctests(vla_pi0),
        "isinstance": isinstance(policy, vla.LatentPolicy),
        "dims": [policy.latent_dim, policy.horizon, policy.act_dim, policy.obs_dim],
        "env_space": list(env.observation_space.shape),
        "chunks": [list(chunks.shape), str(chunks.dtype)],
        "latents": [list(latents.shape), str(latents.dtype)],
        "finite": bool(np.isfinite(chunks).all() and np.isfinite(latents).all()),
        "repeat": maxdiff(policy.sample(obs, noise), chunks),
        "repeat_embed": maxdiff(policy.embed(obs), latents),
        "same_seed": maxdiff(small_policy().sample(obs, noise), chunks),
        "other_seed": maxdiff(small_policy(seed=1).sample(obs, noise), chunks),
        "other_noise": float(np.abs(policy.sample(obs, noise + 0.5) - chunks).mean()),
        "across_k": float(np.abs(chunks[:, 0] - chunks[:, 1]).mean()),
        "row_alone": maxdiff(policy.sample(obs[1:2], noise[1:2]), chunks[1:2]),
        "torch_rng_untouched": bool(torch.equal(torch.get_rng_state(), torch_rng)),
        "training_restored": policy.model.training == training,
    }
    # The package's own sampler draws its noise; from that noise this sampler gives its chunks.
    images, tokens, state = policy.inputs(obs)
    theirs, their_noise = policy.model.sample_actions(
        images, tokens, state, trajectory_length=H, steps=policy.steps, show_pbar=False,
        return_original_noise=True,
    )  # fmt: skip
    mine = policy.sample(obs, their_noise.numpy()[:, None])[:, 0]
    out["package_sampler"] = maxdiff(mine, theirs.numpy())
    # One midpoint step by hand from `velocity` (a two-point time grid).
    two = vla_pi0.PiZeroPolicy(
        policy.model, horizon=H, image_shape=policy.image_shape, instruction=policy.instruction,
        obs_image=True, steps=2,
    )  # fmt: skip
    x0 = noise[:, :2]
    mid = x0 + 0.5 * two.velocity(obs, x0, 0.0)
    out["midpoint_by_hand"] = maxdiff(two.sample(obs, x0), x0 + two.velocity(obs, mid, 0.5))
    # The pooled latent is the mean of the prefix tokens of the full forward pass, then the state.
    seen: list[torch.Tensor] = []
    hook = policy.model.final_norm.register_forward_hook(lambda _m, _i, o: seen.append(o))
    with torch.no_grad():
        policy.model.eval()
        policy.model(images, tokens, state, torch.from_numpy(noise[:, 0]),
                     times=torch.zeros(3), return_actions_flow=True)  # fmt: skip
    hook.remove()
    n_prefix = (IMAGE // 8) ** 2 + len(policy.token_ids)  # image patches + instruction
    pooled = seen[0][:, :n_prefix].mean(dim=1).numpy()
    out["prefix_tokens"] = [int(seen[0].shape[1]), n_prefix]
    out["embed_is_prefix_mean"] = maxdiff(latents[:, : policy.dim], pooled)
    out["embed_state"] = maxdiff(latents[:, policy.dim :], obs[:, :STATE])
    # The image and the instruction reach the latent; the state only through its own slice.
    other_image = obs.copy()
    other_image[:, STATE:] = 255.0 - other_image[:, STATE:]
    other_state = obs.copy()
    other_state[:, :STATE] += 0.3
    out["image_moves_embed"] = maxdiff(
        policy.embed(other_image)[:, : policy.dim], latents[:, : policy.dim]
    )
    out["state_moves_pooled"] = maxdiff(
        policy.embed(other_state)[:, : policy.dim], latents[:, : policy.dim]
    )
    worded = vla_pi0.PiZeroPolicy(
        policy.model, horizon=H, image_shape=policy.image_shape, instruction="go left",
        obs_image=True,
    )  # fmt: skip
    out["instruction_moves_embed"] = maxdiff(worded.embed(obs), latents)
    out["state_moves_chunks"] = maxdiff(policy.sample(other_state, noise), chunks)
    out["errors"] = {
        "noise": error(lambda: policy.sample(obs, noise[:, :, :3])),
        "obs": error(lambda: policy.sample(obs[:, :10], noise)),
        "image": error(lambda: policy.pack_obs(obs[:, :STATE])),
    }
    return out


def demos(policy: vla_pi0.PiZeroPolicy, n: int) -> list[dice_rl.Episode]:
    """`n` expert episodes of PointReach (seeds 100...), raw observation rows."""
    env = vla_pi0.PackedObservation(TimeLimit(PointReach(), 30), policy)
    episodes = []
    for seed in range(100, 100 + n):
        obs, _ = env.reset(seed=seed)
        rows, actions, rewards, done, terminated = [obs], [], [], False, False
        while not done:
            action = expert(obs)
            obs, reward, terminated, truncated, _ = env.step(action)
            rows.append(obs)
            actions.append(action)
            rewards.append(reward)
            done = terminated or truncated
        episodes.append(dice_rl.Episode(np.array(rows), np.array(actions), rewards, terminated))
    return episodes


def check_runner(address: str) -> dict[str, Any]:
    policy = small_policy()
    m = 4
    overrides = {
        "seed": 3, "pretrain.steps": 50, "pretrain.batch_size": 32, "learner.batch_size": 32,
        "act.k": 6, "act.warmup_env_steps": 16, **vla.external_overrides(policy, proposals=m),
    }  # fmt: skip
    agent = dice_rl.Agent.create(address, "builtin", overrides)
    eps = demos(policy, 6)
    up = vla.upload_demos(agent, policy, eps, seed=1)
    agent.pretrain(progress=False)
    counters = [StepCounter(PointReach()) for _ in range(2)]
    wrapped = [
        vla_pi0.PackedObservation(TimeLimit(counters[0], 6), policy),  # cut inside a chunk
        vla_pi0.PackedObservation(counters[1], policy),
    ]
    envs = SyncVectorEnv([lambda e=e: e for e in wrapped])
    rec = Recorder(agent)
    runner = vla.VlaRunner(envs, rec, policy, noise_seed=0, act_seed=0)
    summary = runner.run(num_chunks=4, seed=0)
    trained = agent.train(3)
    first = rec.acts[0]
    obs0 = np.stack([w.reset(seed=i)[0] for i, w in enumerate(wrapped)])
    noise0 = np.random.default_rng(0).standard_normal((2, 1, H, A), dtype=np.float32)
    envs.close()
    return {
        "agent_id": agent.agent_id,
        "prior_kind": agent.info.prior_kind,
        "obs_dim": agent.obs_dim,
        "latent_dim": policy.latent_dim,
        "proposals": runner.proposals,
        "demo_episodes": up.episodes,
        "demo_steps": up.steps,
        "demo_len": sum(len(e) for e in eps),
        "executed": sum(c.steps for c in counters),
        "summary_env_steps": summary["env_steps"],
        "env_steps": runner.env_steps,
        "pushed_steps": runner.pushed_steps,
        "act_calls": runner.act_calls,
        "episodes": runner.episodes,
        "grad_steps": trained["grad_steps"],
        "acts": [
            [kw["mode"], *kw["obs"].shape, *kw["base_chunks"].shape, *kw["noise"].shape]
            for kw in rec.acts
        ],
        "pushes": [
            [
                len(kw["env_ids"]),
                *kw["obs"].shape,
                *kw["proposal_chunks"].shape,
                int(np.sum(kw["terminated"] | kw["truncated"])),
                len(kw.get("final_proposal_chunks", [])),
            ]
            for kw in rec.pushes
        ],
        "first_noise": maxdiff(first["noise"], noise0),
        "first_obs": maxdiff(first["obs"], policy.embed(obs0)),
        "first_chunks": maxdiff(first["base_chunks"], policy.sample(obs0, noise0)),
    }


class Dropped:
    """A LatentPolicy whose chunks lose their last action dimension."""

    def __init__(self, inner: vla.TorchFlowPolicy) -> None:
        self.inner = inner
        self.latent_dim, self.horizon, self.act_dim = inner.latent_dim, H, A

    def embed(self, obs):
        return self.inner.embed(obs)

    def sample(self, obs, noise):
        return self.inner.sample(obs, noise)[..., :1]


def check_openpi() -> dict[str, Any]:
    flow = vla.TorchFlowPolicy.mlp(6, H, A, hidden=(32,), seed=0)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(3, 6)).astype(np.float32)
    noise = rng.standard_normal((3, 4, H, A), dtype=np.float32)
    want = flow.sample(obs, noise)
    out: dict[str, Any] = {"doctests": doctests(vla_openpi)}
    with vla_openpi.serve_standin(flow) as server:
        with vla_openpi.OpenPiPolicy("127.0.0.1", server.port, latent_dim=6, horizon=H,
                                     act_dim=A) as policy:  # fmt: skip
            out["isinstance"] = isinstance(policy, vla.LatentPolicy)
            out["metadata"] = policy.metadata
            chunks = policy.sample(obs, noise)
            out["chunks"] = [list(chunks.shape), str(chunks.dtype)]
            out["vs_flow"] = maxdiff(chunks, want)
            out["other_noise"] = float(np.abs(policy.sample(obs, -noise) - want).mean())
            out["embed"] = maxdiff(policy.embed(obs), obs)
            out["requests"] = [policy.requests, server.requests]
        # Padded noise (a model with more steps and action dims than the agent's chunks).
        uri = f"ws://127.0.0.1:{server.port}"
        with vla_openpi.OpenPiPolicy(uri, None, latent_dim=6, horizon=H, act_dim=A,
                                     noise_shape=(H + 2, A + 3)) as padded:  # fmt: skip
            out["padded_vs_flow"] = maxdiff(padded.sample(obs, noise), want)
        # A request without the state: the server's traceback comes back as an error.
        with vla_openpi.OpenPiPolicy(
            "127.0.0.1",
            server.port,
            latent_dim=6,
            horizon=H,
            act_dim=A,
            request=lambda row: {"image": row},
        ) as bad:
            out["server_error"] = error(lambda: bad.sample(obs, noise))
        out["bad_noise_shape"] = error(lambda: vla_openpi.OpenPiPolicy(
            "127.0.0.1", server.port, latent_dim=6, horizon=H, act_dim=A,
            noise_shape=(H - 1, A)))  # fmt: skip
    with (
        vla_openpi.serve_standin(Dropped(flow)) as wrong,
        vla_openpi.OpenPiPolicy(
            "127.0.0.1", wrong.port, latent_dim=6, horizon=H, act_dim=A
        ) as policy,
    ):
        out["wrong_shape"] = error(lambda: policy.sample(obs, noise))
    return out


def demo_chunk(states: np.ndarray) -> np.ndarray:
    """Synthetic demos: chunk step j is `tanh(s[:2] + (j / 2h) s[2:])`, [S, H, A]."""
    j = np.arange(H, dtype=np.float32)[None, :, None]
    return np.tanh(states[:, None, :2] + 0.5 * j / H * states[:, None, 2:]).astype(np.float32)


def weights(policy: vla_pi0.PiZeroPolicy) -> list[torch.Tensor]:
    return [p.detach().clone() for p in policy.model.parameters()]


def weight_diff(x: list[torch.Tensor], y: list[torch.Tensor]) -> float:
    return max(float((a - b).abs().max()) for a, b in zip(x, y, strict=True) if a.numel())


def check_pretrain() -> dict[str, Any]:
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1.0, 1.0, (64, STATE)).astype(np.float32)
    held = rng.uniform(-1.0, 1.0, (32, STATE)).astype(np.float32)  # not trained on
    chunks, held_chunks = demo_chunk(obs), demo_chunk(held)
    noise = rng.standard_normal((64, 1, H, A), dtype=np.float32)
    held_noise = rng.standard_normal((32, 1, H, A), dtype=np.float32)

    def small() -> vla_pi0.PiZeroPolicy:  # state only (blank images)
        return vla_pi0.PiZeroPolicy.small(STATE, A, H)

    def mse(policy: vla_pi0.PiZeroPolicy) -> list[float]:
        return [
            float(np.mean((policy.sample(obs, noise)[:, 0] - chunks) ** 2)),
            float(np.mean((policy.sample(held, held_noise)[:, 0] - held_chunks) ** 2)),
        ]

    def train(policy: vla_pi0.PiZeroPolicy, seed: int, steps: int, **kw: Any) -> list[float]:
        return vla_pi0.pretrain_pi0(
            policy, obs, chunks, steps=steps, lr=1e-3, batch_size=32, seed=seed, **kw
        )

    policy = small()
    before = mse(policy)
    torch_rng = torch.get_rng_state()
    training = [m.training for m in policy.model.modules()]
    seen: list[tuple[int, float]] = []
    losses = train(policy, 0, 120, callback=lambda step, loss: seen.append((step, loss)))
    out: dict[str, Any] = {
        "losses": [len(losses), float(np.mean(losses[:10])), float(np.mean(losses[-10:]))],
        "callback": seen == list(enumerate(losses)),
        "torch_rng_untouched": bool(torch.equal(torch.get_rng_state(), torch_rng)),
        "training_restored": [m.training for m in policy.model.modules()] == training,
        "before": before,
        "after": mse(policy),
        # The error of the best state-blind guess (every row's mean chunk).
        "mean_guess": [float(chunks.var(axis=0).mean()), float(held_chunks.var(axis=0).mean())],
    }
    # Determinism: a fresh model, the same seed: the same weights and losses, to the bit.
    runs = {}
    for name, seed in (("a", 1), ("b", 1), ("other", 2)):
        fresh = small()
        start = weights(fresh)
        runs[name] = (train(fresh, seed, 15), weights(fresh), start)
    out["same_seed_losses"] = runs["a"][0] == runs["b"][0]
    out["same_seed_weights"] = weight_diff(runs["a"][1], runs["b"][1])
    out["other_seed_losses"] = runs["a"][0] != runs["other"][0]
    out["other_seed_weights"] = weight_diff(runs["a"][1], runs["other"][1])
    out["weights_moved"] = weight_diff(runs["a"][1], runs["a"][2])
    # The objective is the field `sample` integrates: the package's loss at given times and
    # noise is the mean squared error of `velocity` at x_t = (1 - t) eps + t a onto a - eps.
    eps = rng.standard_normal((8, H, A), dtype=np.float32)
    t = np.linspace(0.05, 0.95, 8, dtype=np.float32)
    x_t = (1.0 - t[:, None, None]) * eps + t[:, None, None] * chunks[:8]
    flow = np.stack([policy.velocity(obs[i : i + 1], x_t[i : i + 1, None], float(t[i]))[0, 0]
                     for i in range(8)])  # fmt: skip
    images, tokens, state = policy.inputs(obs[:8])
    with torch.no_grad(), policy._eval():
        theirs, _ = policy.model(
            images, tokens, state, torch.from_numpy(chunks[:8]), times=torch.from_numpy(t),
            noise=torch.from_numpy(eps), return_language_loss=False,
        )  # fmt: skip
    out["package_loss_vs_velocity"] = abs(
        float(theirs) - float(np.mean((flow - (chunks[:8] - eps)) ** 2))
    )
    bad = small()
    out["errors"] = {
        "horizon": error(lambda: vla_pi0.pretrain_pi0(bad, obs, chunks[:, :3], steps=1)),
        "rows": error(lambda: vla_pi0.pretrain_pi0(bad, obs, chunks[:10], steps=1)),
        "obs": error(lambda: vla_pi0.pretrain_pi0(bad, obs[:, :3], chunks, steps=1)),
        "empty": error(lambda: vla_pi0.pretrain_pi0(bad, obs[:0], chunks[:0], steps=1)),
        "nan": error(lambda: vla_pi0.pretrain_pi0(bad, obs, chunks * np.nan, steps=1)),
        "steps": error(lambda: vla_pi0.pretrain_pi0(bad, obs, chunks, steps=-1)),
        "batch_size": error(lambda: vla_pi0.pretrain_pi0(bad, obs, chunks, batch_size=0)),
    }
    out["bad_untouched"] = weight_diff(weights(bad), weights(small()))
    return out


def main(argv: list[str]) -> None:
    check, *args = argv
    checks = {
        "policy": check_policy,
        "runner": check_runner,
        "openpi": check_openpi,
        "pretrain": check_pretrain,
    }
    result = checks[check](*args)
    print("RESULT " + json.dumps(result), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
