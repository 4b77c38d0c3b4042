"""`StepPolicy` (one action per call for a loop of your own) and `Transition` pushes, against
the real server and `dice serve-env`'s builtin task (obs 6, act 2, horizon 4)."""

from __future__ import annotations

import math
from collections.abc import Iterator

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import TimeLimit

import dice_rl

from conftest import RecordingAgent, new_agent, serve_builtin_env

PUSH_EVERY = 3


@pytest.fixture(scope="module")
def builtin_env() -> Iterator[str]:
    """The address of one `dice serve-env --task builtin`."""
    proc, address = serve_builtin_env()
    try:
        yield address
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def run_episode(
    env: gym.Env,
    policy: dice_rl.StepPolicy,
    seed: int,
    steps: int | None = None,
    reset: bool = True,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """`(obs, action)` of each step of one episode (the first `steps` with `steps`), in a
    loop of our own (`policy.reset()` first with `reset`); checks the push cadence of an
    episode in progress on the way."""
    obs, _ = env.reset(seed=seed)
    if reset:
        policy.reset()
    pushed0, out, done = policy.pushed_steps, [], False
    while not done and (steps is None or len(out) < steps):
        action = policy.act(obs)
        assert action.shape == (2,) and action.dtype == np.float32
        assert policy.chunk_index == len(out) % policy.horizon
        next_obs, reward, terminated, truncated, _ = env.step(action)
        policy.observe(obs, action, reward, terminated, truncated, next_obs)
        out.append((np.array(obs, dtype=np.float32), action))
        obs, done = next_obs, terminated or truncated
        if not done and policy.push_transitions:  # PUSH_EVERY at a time, the newest held
            n = len(out)
            assert policy.pushed_steps - pushed0 == PUSH_EVERY * ((n - 1) // PUSH_EVERY)
            assert policy.pending_steps == n - (policy.pushed_steps - pushed0)
    return out


def assert_chunks_in_order(episodes: list[list], calls: list, horizon: int, space=None) -> None:
    """Act call j is made at step j * horizon of an episode, on that step's obs, and the
    steps up to the next call execute its chunk (clipped to `space` when given) in order
    from index 0."""
    assert len(calls) == sum(math.ceil(len(ep) / horizon) for ep in episodes)
    it = iter(calls)
    for ep in episodes:
        for t0 in range(0, len(ep), horizon):
            obs, chunks, _ = next(it)  # one state per call: rows 0
            obs, chunk = obs[0], chunks[0]
            np.testing.assert_array_equal(obs, ep[t0][0])
            run = np.array([a for _, a in ep[t0 : t0 + horizon]])
            chunk = chunk[: len(run)]
            if space is not None:
                chunk = np.clip(chunk, space.low, space.high).astype(np.float32)
            np.testing.assert_array_equal(run, chunk)


def test_step_policy_runs_each_chunk_in_order_and_every_episode_from_a_fresh_one(
    builtin_env, server, demos
):
    agent = new_agent(server, demos)
    log = RecordingAgent(agent)
    # 10 steps: no multiple of the horizon, so an episode ends in the middle of a chunk.
    env = TimeLimit(dice_rl.RemoteEnv(builtin_env), 10)
    policy = dice_rl.StepPolicy(
        log, mode="prior_only", act_seed=7, action_space=env.action_space, push_every=PUSH_EVERY
    )
    try:
        episodes = []
        for seed in range(3):
            episodes.append(run_episode(env, policy, seed))
            # An episode end pushes every observed step; the server ended the episode too.
            stats = agent.stats()
            observed = sum(len(ep) for ep in episodes)
            assert policy.env_steps == policy.pushed_steps == observed == stats.pushed_steps
            assert stats.staged_steps == 0 and stats.counters.episodes == len(episodes)
            assert policy.pending_steps == 0
        lengths = [len(ep) for ep in episodes]
        assert any(n % agent.horizon for n in lengths) and max(lengths) > agent.horizon, lengths
        assert policy.act_calls == len(log.acts)
        assert [seed for _, _, seed in log.acts] == list(range(7, 7 + policy.act_calls))
        assert_chunks_in_order(episodes, log.acts, agent.horizon, env.action_space)
        assert policy.episodes == 3
    finally:
        policy.close()
        env.close()
        agent.delete()


def test_reset_and_close_mid_episode_end_it_on_the_server(builtin_env, server, demos):
    agent = new_agent(server, demos)
    log = RecordingAgent(agent)
    env = dice_rl.RemoteEnv(builtin_env)
    policy = dice_rl.StepPolicy(log, mode="prior_only", act_seed=0, push_every=PUSH_EVERY)
    try:
        # 6 steps: the second chunk is half used and the episode is still running.
        cut = run_episode(env, policy, seed=1, steps=6)
        assert len(cut) == 6 and policy.pushed_steps == 3 and policy.pending_steps == 3
        assert agent.stats().staged_steps == 3
        policy.reset()  # the last step is pushed as truncated: the server ends the episode
        stats = agent.stats()
        assert policy.pushed_steps == stats.pushed_steps == 6 and stats.staged_steps == 0
        assert stats.counters.episodes == 1 == policy.episodes
        # The next episode starts on a fresh act call, not the 2 actions left of chunk 2.
        again = run_episode(env, policy, seed=2, steps=5)
        assert policy.act_calls == 2 + 2
        assert_chunks_in_order([cut, again], log.acts, agent.horizon)  # not clipped
        policy.close()
        policy.close()  # idempotent
        stats = agent.stats()
        assert stats.pushed_steps == 11 == policy.env_steps and stats.staged_steps == 0
        assert stats.counters.episodes == 2
        with pytest.raises(RuntimeError, match="closed"):
            policy.act(cut[0][0])
    finally:
        env.close()
        agent.delete()


def test_step_policy_without_push_pushes_nothing_and_still_starts_episodes_fresh(
    builtin_env, agent
):
    log = RecordingAgent(agent)
    env = TimeLimit(dice_rl.RemoteEnv(builtin_env), 6)
    policy = dice_rl.StepPolicy(log, mode="prior_only", push=False)
    before = agent.stats().pushed_steps
    try:
        # No reset() between episodes: the episode end `observe` saw drops the chunk.
        episodes = [run_episode(env, policy, seed, reset=False) for seed in (3, 4)]
        assert [len(ep) for ep in episodes] == [6, 6]  # 2 chunks each, the second cut
        assert policy.act_calls == 4 and policy.pushed_steps == 0
        assert policy.env_steps == 12 and policy.pending_steps == 0
        assert_chunks_in_order(episodes, log.acts, agent.horizon)
        assert agent.stats().pushed_steps == before
    finally:
        policy.close()
        env.close()


def test_step_policy_refuses_bad_arguments_naming_them(agent):
    with pytest.raises(ValueError, match=r"^push_every: expected an integer >= 1 .*got 0$"):
        dice_rl.StepPolicy(agent, push_every=0)
    box3 = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    with pytest.raises(ValueError, match=r"action space shape: expected \(2,\).*got \(3,\)"):
        dice_rl.StepPolicy(agent, action_space=box3)
    with pytest.raises(ValueError, match=r"^action_space: expected a gymnasium.spaces.Box"):
        dice_rl.StepPolicy(agent, action_space=gym.spaces.MultiBinary(2))
    policy = dice_rl.StepPolicy(agent)
    with pytest.raises(ValueError, match=r"^obs: expected shape \(6,\) .*got \(3,\)$"):
        policy.act(np.zeros(3))
    assert policy.act_calls == 0  # refused before any call
    obs, action = np.zeros(6), np.zeros(2)
    with pytest.raises(ValueError, match=r"^next_obs: expected finite values"):
        policy.observe(obs, action, 0.0, False, False, np.full(6, np.nan))
    with pytest.raises(ValueError, match=r"^action: expected shape \(2,\) .*got \(1, 2\)$"):
        policy.observe(obs, np.zeros((1, 2)), 0.0, False, False, obs)
    with pytest.raises(ValueError, match=r"^reward: expected a finite number, got inf$"):
        policy.observe(obs, action, float("inf"), False, False, obs)
    assert policy.env_steps == 0 and policy.pending_steps == 0  # nothing recorded


def test_push_transitions_names_every_field(server, demos):
    agent = new_agent(server, demos)
    try:
        ep = demos[0]
        t = len(ep)
        steps = [
            dice_rl.Transition(
                obs=ep.obs[i], action=ep.actions[i], reward=float(ep.rewards[i]),
                terminated=i == t - 1, truncated=False, next_obs=ep.obs[i + 1], env_id=4,
            )
            for i in range(t)
        ]  # fmt: skip
        with pytest.raises(TypeError, match="positional"):
            dice_rl.Transition(ep.obs[0], ep.actions[0], 0.0, False, False, ep.obs[1])  # type: ignore[misc]
        with pytest.raises(ValueError, match=r"^transitions: expected at least one"):
            agent.push_transitions([])
        bad = [steps[0], dice_rl.Transition(**{**vars(steps[1]), "next_obs": np.zeros(5)})]
        with pytest.raises(
            ValueError, match=r"^transitions\[1\]\.next_obs: expected shape \(6,\) .*got \(5,\)$"
        ):
            agent.push_transitions(bad)
        with pytest.raises(TypeError, match=r"^transitions\[0\]: expected a Transition, got dict"):
            agent.push_transitions([vars(steps[0])])  # type: ignore[list-item]
        assert agent.stats().pushed_steps == 0  # refused before anything was sent
        ack = agent.push_transitions(steps)
        assert ack.accepted == t and ack.committed == t and not ack.duplicate
        stats = agent.stats()
        assert stats.pushed_steps == t and stats.counters.episodes == 1
        assert stats.staged_steps == 0
    finally:
        agent.delete()
