"""`dice_rl.vla`: a client-side flow prior driving an external-prior agent on the real server.

The policy (`TorchFlowPolicy`, a small `FlowMLP` behind a learned encoder, so the agent's
observations are latents of another size than the env's) is pretrained here on the demos;
the server trains nothing of it. The built-in task runs as `dice serve-env` behind
`RemoteEnv`.
"""

from __future__ import annotations

import doctest
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import SyncVectorEnv
from gymnasium.wrappers import TimeLimit
from torch import nn

import dice_rl
from dice_rl import vla

from conftest import CHILD_ENV, SMALL, new_agent, serve_builtin_env
from recorders import Recorder, StepCounter

H, A, OBS, LATENT, M = 4, 2, 6, 8, 4


def small_policy(seed: int = 0, steps: int = 4) -> vla.TorchFlowPolicy:
    """A FlowMLP behind a Linear + tanh encoder of the 6 raw values into 8 latents."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        encoder = nn.Sequential(nn.Linear(OBS, LATENT), nn.Tanh())
    net = vla.FlowMLP(LATENT, H, A, hidden=(64, 64), seed=seed)
    return vla.TorchFlowPolicy(net, encoder=encoder, steps=steps)


class Minus(nn.Module):
    """dx/dt = -x: Euler with n steps from x_0 gives x_0 (1 - 1/n)^n exactly."""

    def forward(self, t, cond, x):
        return -x


def external(server, policy, **overrides) -> dice_rl.Agent:
    ext = {**SMALL, **vla.external_overrides(policy, proposals=M), **overrides}
    return dice_rl.Agent.create(server.address, "builtin", ext)


@pytest.fixture
def builtin_envs():
    procs = [serve_builtin_env() for _ in range(2)]
    try:
        yield [address for _, address in procs]
    finally:
        for proc, _ in procs:
            proc.terminate()
            proc.wait(timeout=20)


def test_the_module_doctests_pass():
    result = doctest.testmod(vla, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def test_sample_is_a_function_of_the_noise_and_matches_a_hand_written_euler_loop():
    policy = small_policy(steps=5)
    assert isinstance(policy, vla.LatentPolicy)
    assert (policy.latent_dim, policy.horizon, policy.act_dim) == (LATENT, H, A)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(3, OBS)).astype(np.float32)
    noise = rng.standard_normal((3, 5, H, A), dtype=np.float32)
    chunks = policy.sample(obs, noise)
    assert chunks.shape == (3, 5, H, A) and chunks.dtype == np.float32
    np.testing.assert_array_equal(policy.sample(obs, noise), chunks)
    assert not np.allclose(policy.sample(obs, noise + 0.5), chunks)
    # Each state's candidates depend on its own row and noise only.
    np.testing.assert_allclose(policy.sample(obs[1:2], noise[1:2]), chunks[1:2], atol=1e-5)

    # Forward Euler by hand, t_i = i / steps, from x_0 = noise.
    with torch.no_grad():
        cond = policy.encoder(torch.from_numpy(obs))
        np.testing.assert_allclose(policy.embed(obs), cond.numpy(), atol=1e-6)
        cond = cond.repeat_interleave(5, dim=0)
        x = torch.from_numpy(noise).reshape(15, H, A)
        for i in range(5):
            x = x + 0.2 * policy.velocity(torch.full((15,), i / 5), cond, x)
    np.testing.assert_allclose(chunks, x.reshape(3, 5, H, A).numpy(), atol=1e-6)

    # Any velocity module, identity encoder: dx/dt = -x in closed form.
    minus = vla.TorchFlowPolicy(Minus(), latent_dim=OBS, horizon=H, act_dim=A, steps=4)
    np.testing.assert_array_equal(minus.embed(obs), obs)
    np.testing.assert_allclose(minus.sample(obs, noise), noise * 0.75**4, rtol=1e-6)

    with pytest.raises(ValueError, match=r"noise: expected shape \(3, K, 4, 2\)"):
        policy.sample(obs, noise[:, :, :3])
    with pytest.raises(ValueError, match="latent_dim: not given"):
        vla.TorchFlowPolicy(Minus(), horizon=H, act_dim=A)


def test_pretrain_flow_is_seeded_and_fits_the_demo_chunks(demos):
    obs, chunks = vla.demo_chunks(demos, H)
    assert obs.shape == (sum(len(e) for e in demos), OBS) and chunks.shape == (len(obs), H, A)
    ep = demos[0]
    np.testing.assert_array_equal(chunks[0], ep.actions[:H])
    # Past the episode's end a chunk repeats its last action, as the server's replay does.
    t = len(ep)
    np.testing.assert_array_equal(chunks[t - 1], np.repeat(ep.actions[-1:], H, axis=0))

    rng_state = torch.get_rng_state()
    runs = []
    for seed in (0, 0, 1):
        policy = small_policy()
        losses = vla.pretrain_flow(
            policy, obs, chunks, steps=80, lr=3e-3, batch_size=128, seed=seed
        )
        runs.append((policy, losses))
    assert torch.equal(torch.get_rng_state(), rng_state), "the caller's torch RNG is restored"
    (a, la), (b, lb), (c, lc) = runs
    assert la == lb and la != lc
    weights_b = {**b.velocity.state_dict(), **b.encoder.state_dict()}
    for name, w in {**a.velocity.state_dict(), **a.encoder.state_dict()}.items():
        assert torch.equal(w, weights_b[name]), name
    assert any(not torch.equal(x, y) for x, y in zip(a.parameters(), c.parameters(), strict=True))
    assert np.mean(la[-10:]) < 0.7 * np.mean(la[:10]), (la[:10], la[-10:])
    assert a.velocity.training and a.encoder.training  # modules' flags restored
    # ... each submodule's own: one set apart in eval mode stays there.
    apart = next(m for m in a.encoder.modules() if m is not a.encoder)
    apart.eval()
    vla.pretrain_flow(a, obs, chunks, steps=1, seed=0)
    a.embed(obs[:2])
    assert a.encoder.training and not apart.training
    for kwargs, field in (({"batch_size": 0}, "batch_size"), ({"steps": -1}, "steps")):
        with pytest.raises(ValueError, match=rf"^{field}: expected an integer"):
            vla.pretrain_flow(small_policy(), obs, chunks, **kwargs)
    with pytest.raises(ValueError, match=r"^obs: expected at least one row"):
        vla.pretrain_flow(small_policy(), obs[:0], chunks[:0])


def test_vla_runner_end_to_end_counts_match_the_server(server, demos, builtin_envs):
    policy = small_policy()
    vla.pretrain_flow(policy, *vla.demo_chunks(demos, H), steps=200, lr=3e-3, seed=0)
    # Best-of-N once 16 env steps are in (two step() calls of 2 envs x h = 4).
    agent = external(server, policy, **{"act.warmup_env_steps": 16})
    rec = Recorder(agent)
    envs = None
    try:
        assert agent.info.prior_kind == "external" and agent.obs_dim == LATENT
        up = vla.upload_demos(agent, policy, demos, seed=1)
        assert up.episodes == len(demos) and up.steps == sum(len(e) for e in demos)
        done = agent.pretrain(progress=False)
        assert done.done and agent.describe().ready
        s0 = agent.stats()
        assert s0.counters.grad_steps == 0  # nothing pretrained server-side
        assert s0.demo_transitions == sum(len(e) for e in demos)

        # env 0 is cut at 10 steps (inside a chunk: the envs' chunks drift out of phase).
        counters = [StepCounter(dice_rl.RemoteEnv(a)) for a in builtin_envs]
        wrapped = [TimeLimit(counters[0], 10), counters[1]]
        envs = SyncVectorEnv([lambda e=e: e for e in wrapped])
        runner = vla.VlaRunner(envs, rec, policy, noise_seed=0, act_seed=0)
        assert runner.proposals == M
        summary = runner.run(num_chunks=6, seed=0)
        executed = sum(c.steps for c in counters)
        assert executed == summary["env_steps"] == runner.env_steps == 6 * H * 2
        trained = agent.train(5)
        stats = agent.stats()

        # The server's counters are exactly what the client did.
        assert stats.counters.env_steps == stats.pushed_steps == runner.pushed_steps == executed
        assert stats.counters.grad_steps == trained["grad_steps"] == 5
        assert stats.act_requests == runner.act_calls == len(rec.acts) >= 6
        assert stats.counters.episodes == len(runner.episodes) >= 2
        assert stats.staged_steps == executed - sum(e["l"] for e in runner.episodes)
        for e in runner.episodes:
            assert e["l"] == 10 or e["success"], e  # a time limit or the success step
            if e["success"]:
                assert e["r"] == 1.0
        assert stats.counters.terminated_episodes == sum(e["success"] for e in runner.episodes)

        # Acts: latents, and K proposals with their noise from default_rng(noise_seed).
        modes = [kw["mode"] for kw in rec.acts]
        assert modes[0] == "residual" and modes[-1] == "best_of_n", modes
        assert modes == sorted(modes, key=lambda m: m == "best_of_n"), modes
        for kw in rec.acts:
            s = len(kw["obs"])
            k = 1 if kw["mode"] == "residual" else SMALL["act.k"]
            assert kw["obs"].shape == (s, LATENT)
            assert kw["base_chunks"].shape == kw["noise"].shape == (s, k, H, A)
        first = rec.acts[0]
        want = np.random.default_rng(0).standard_normal((2, 1, H, A), dtype=np.float32)
        np.testing.assert_array_equal(first["noise"], want)
        obs0 = np.array([c.reset(seed=i)[0] for i, c in enumerate(counters)], np.float32)
        np.testing.assert_allclose(first["obs"], policy.embed(obs0), atol=1e-6)
        np.testing.assert_allclose(first["base_chunks"], policy.sample(obs0, want), atol=1e-6)

        # Pushes: one per step() call, latents and M proposals per state, finals per end.
        assert len(rec.pushes) == 6
        ends = 0
        for kw in rec.pushes:
            n = len(kw["env_ids"])
            assert kw["obs"].shape == kw["next_obs"].shape == (n, LATENT)
            assert kw["proposal_noise"].shape == kw["proposal_chunks"].shape == (n, M, H, A)
            e = int(np.sum(kw["terminated"] | kw["truncated"]))
            ends += e
            if e:
                assert kw["final_proposal_chunks"].shape == (e, M, H, A)
            else:
                assert "final_proposal_noise" not in kw
            low, high = envs.single_action_space.low, envs.single_action_space.high
            assert np.all((kw["actions"] >= low) & (kw["actions"] <= high))
        assert ends == len(runner.episodes)

        # Evaluation pushes nothing.
        ev = vla.VlaRunner(envs, agent, policy, mode="best_of_n", push=False)
        assert ev.run(num_chunks=1, seed=7)["pushed_steps"] == 0
        after = agent.stats()
        assert after.pushed_steps == stats.pushed_steps
        assert after.counters.env_steps == stats.counters.env_steps

        # Fixed-seed evaluation: episode i's outcome is the same with one env or two.
        one = SyncVectorEnv([lambda: TimeLimit(dice_rl.RemoteEnv(builtin_envs[0]), 24)])
        two = SyncVectorEnv([lambda a=a: TimeLimit(dice_rl.RemoteEnv(a), 24) for a in builtin_envs])
        try:
            alone = vla.evaluate_episodes(agent, policy, one, "best_of_n", 3)
            shared = vla.evaluate_episodes(agent, policy, two, "best_of_n", 3)
        finally:
            one.close()
            two.close()
        assert alone.shape == (3,) and set(alone.tolist()) <= {0, 1}
        assert shared.tolist() == alone.tolist()
        assert agent.stats().pushed_steps == stats.pushed_steps
    finally:
        if envs is not None:
            envs.close()
        agent.delete()


class Flat(gym.Env):
    """A do-nothing env with the built-in task's spaces (obs [6], actions [2] in [-1, 1])."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (OBS,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (A,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(OBS, np.float32), {}

    def step(self, action):
        return np.zeros(OBS, np.float32), 0.0, False, False, {}


class WrongChunks:
    """A LatentPolicy whose `sample` drops the last action dimension."""

    def __init__(self, policy: vla.TorchFlowPolicy) -> None:
        self.inner = policy
        self.latent_dim, self.horizon, self.act_dim = LATENT, H, A

    def embed(self, obs):
        return self.inner.embed(obs)

    def sample(self, obs, noise):
        return self.inner.sample(obs, noise)[..., :1]


def test_bad_proposals_are_refused_naming_the_field_and_store_nothing(server, demos):
    policy = small_policy()
    agent = external(server, policy)
    try:
        vla.upload_demos(agent, policy, demos[:4], seed=0)
        agent.pretrain(progress=False)
        rng = np.random.default_rng(0)
        ep = demos[0]
        t = len(ep)
        done = np.eye(t, dtype=bool)[-1]
        raw = dict(
            env_ids=np.zeros(t, np.int64), obs=ep.obs[:-1], actions=ep.actions,
            rewards=ep.rewards, terminated=done, truncated=np.zeros(t, bool),
            next_obs=ep.obs[1:],
        )  # fmt: skip
        before, seq = agent.stats(), agent.next_seq

        # Client side: a policy that makes wrong chunks is caught before anything is sent.
        bad = WrongChunks(policy)
        assert isinstance(bad, vla.LatentPolicy)
        with pytest.raises(ValueError, match=r"proposal_chunks: policy.sample returned shape"):
            vla.push(agent, bad, rng, **raw)
        with pytest.raises(ValueError, match=r"base_chunks: policy.sample returned shape"):
            vla.VlaRunner(Flat(), agent, bad).run(1, seed=0)
        with pytest.raises(ValueError, match=r"episodes\[0\]\.proposal_chunks"):
            vla.upload_demos(agent, bad, demos[:1])

        # Server side: wrong proposal shapes are INVALID_ARGUMENT naming the field.
        latents = dict(raw, obs=policy.embed(raw["obs"]), next_obs=policy.embed(raw["next_obs"]))
        noise, chunks = vla.propose(policy, raw["obs"], M, rng)
        fnoise, fchunks = vla.propose(policy, raw["next_obs"][-1:], M, rng)
        finals = dict(final_proposal_noise=fnoise, final_proposal_chunks=fchunks)
        with pytest.raises(dice_rl.InvalidArgumentError, match="proposal_noise"):
            agent.push(**latents, proposal_noise=noise[:, :3], proposal_chunks=chunks, **finals)
        with pytest.raises(dice_rl.InvalidArgumentError, match="proposal_chunks"):
            agent.push(**latents, proposal_noise=noise, proposal_chunks=chunks[:-1], **finals)
        with pytest.raises(dice_rl.InvalidArgumentError, match="final_proposal_noise"):
            agent.push(**latents, proposal_noise=noise, proposal_chunks=chunks)
        wrong = vla.demo_episodes(policy, demos[:1], M - 1, rng)
        with pytest.raises(dice_rl.InvalidArgumentError, match="proposal_noise"):
            agent.upload_demos(wrong)

        after = agent.stats()
        for field in ("env_steps", "episodes", "grad_steps"):
            assert getattr(after.counters, field) == getattr(before.counters, field), field
        assert after.pushed_steps == before.pushed_steps
        assert after.staged_steps == before.staged_steps == 0
        assert after.online_transitions == before.online_transitions == 0
        assert after.demo_transitions == before.demo_transitions
        assert after.act_requests == before.act_requests
        assert agent.next_seq == seq  # a refused push consumes no number

        # The same steps with well-formed proposals are stored.
        ack = agent.push(**latents, proposal_noise=noise, proposal_chunks=chunks, **finals)
        assert ack.accepted == t and agent.stats().pushed_steps == before.pushed_steps + t
    finally:
        agent.delete()


def test_dims_and_prior_kind_are_checked_before_anything_is_sent(server, demos):
    policy = small_policy()
    other = vla.TorchFlowPolicy.mlp(LATENT + 1, H, A, hidden=(8,), seed=0)
    agent = external(server, policy)
    plain = new_agent(server, demos[:2])
    try:
        with pytest.raises(ValueError, match=r"latent_dim = 9 .* task.obs_dim = 8"):
            vla.upload_demos(agent, other, demos[:1])
        with pytest.raises(ValueError, match=r'prior\.kind = "external"'):
            vla.VlaRunner(Flat(), plain, policy)
        with pytest.raises(TypeError, match="LatentPolicy"):
            vla.check_policy(object())  # type: ignore[arg-type]
        assert agent.describe().pending_demos == 0
    finally:
        agent.delete()
        plain.delete()


def test_a_torch_optimizer_after_software_rendering_does_not_crash() -> None:
    # Triton (in the torch wheel) loaded after Mesa's llvmpipe segfaulted at the first
    # optimizer; the adapters now load it before their GL context (envs/_render.py).
    code = (
        "from dice_rl.envs.dm_control import make_dm_control_env\n"
        "e = make_dm_control_env('reacher-easy', render_mode='rgb_array', width=16, height=16)\n"
        "e.reset(seed=0); assert e.render().shape == (16, 16, 3)\n"
        "import torch\n"
        "torch.optim.Adam([torch.nn.Parameter(torch.zeros(2))])\n"
        "print('ok')\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=CHILD_ENV
    )
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]
