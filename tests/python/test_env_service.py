"""The Env service both ways: Gymnasium MuJoCo envs driven by `dice finetune`, and
`dice serve-env` driven from Python (RemoteEnv, the env checker, the vector runner)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from collections.abc import Iterator

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.wrappers import TimeLimit

import dice_rl

from conftest import (
    CHILD_ENV,
    RecordingAgent,
    builtin_expert,
    new_agent,
    run_dice,
    serve_builtin_env,
    start_listening,
)
from recorders import StepCounter


class EpisodeRecorder(gym.Wrapper):
    """Records every episode's observations (reset one first) and executed actions."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.episodes: list[dict[str, list[np.ndarray]]] = []

    def reset(self, **kwargs):
        obs, info = super().reset(**kwargs)
        self.episodes.append({"obs": [np.array(obs)], "actions": []})
        return obs, info

    def step(self, action):
        out = super().step(action)
        self.episodes[-1]["actions"].append(np.array(action))
        self.episodes[-1]["obs"].append(np.array(out[0]))
        return out


def assert_chunks_start_fresh(recorders: list[EpisodeRecorder], acts: list, horizon: int) -> int:
    """Every env runs whole chunks from index 0 of every episode, one act per round.

    From the recorded episodes alone: env i starts a chunk at each step t of an episode with
    t a multiple of the horizon. Act call k must then be made at the k-th round (vector
    step) at which some env starts a chunk, on exactly those envs' observations (in env
    order), and each of them must execute its row's chunk (clipped to the action space)
    from index 0. Returns the number of chunks started.
    """
    starts: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}  # round -> (obs, actions)
    for rec in recorders:
        start = 0  # the round of the episode's first step
        for ep in rec.episodes:
            actions = np.array(ep["actions"])
            for t in range(0, len(actions), horizon):
                starts.setdefault(start + t, []).append((ep["obs"][t], actions[t : t + horizon]))
            start += len(actions)
    assert len(acts) == len(starts), "one act call per round at which some chunk starts"
    space = recorders[0].action_space
    for (obs, chunks, _), r in zip(acts, sorted(starts), strict=True):
        assert len(obs) == len(starts[r]), f"round {r}: act rows are not the envs starting"
        for row, (first_obs, run) in enumerate(starts[r]):
            np.testing.assert_array_equal(obs[row], first_obs)
            chunk = np.clip(chunks[row][: len(run)], space.low, space.high)
            np.testing.assert_array_equal(run, chunk.astype(np.float32))
    return sum(len(v) for v in starts.values())


class TightBox(gym.Env):
    """6-D observations, 2-D actions bounded to [-0.01, 0.01], truncated after `limit` steps."""

    def __init__(self, limit: int = 7) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (6,), np.float32)
        self.action_space = gym.spaces.Box(-0.01, 0.01, (2,), np.float32)
        self.limit, self.t = limit, 0
        self.state = np.zeros(6, dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.state = self.np_random.uniform(-1, 1, 6).astype(np.float32)
        return self.state.copy(), {}

    def step(self, action):
        self.t += 1
        self.state[:2] += np.asarray(action, dtype=np.float32)
        self.state[2:] = self.np_random.uniform(-1, 1, 4)
        return self.state.copy(), 0.0, False, self.t >= self.limit, {}


# -- (a) Gymnasium MuJoCo envs served to the Rust training driver ----------------------


def _pendulum() -> gym.Env:
    return gym.make("InvertedPendulum-v5", max_episode_steps=100)


def _controller(obs: np.ndarray) -> np.ndarray:
    x, theta, x_dot, theta_dot = obs
    return np.clip([1.0 * x + 10.0 * theta + 0.5 * x_dot + 1.0 * theta_dot], -3.0, 3.0)


def _pendulum_demos(n: int) -> list[dice_rl.Episode]:
    env = _pendulum()
    episodes = []
    for seed in range(n):
        obs, _ = env.reset(seed=seed)
        rows, actions, rewards = [], [], []
        for _ in range(40):
            action = _controller(obs)
            rows.append(obs)
            actions.append(action)
            obs, reward, terminated, _, _ = env.step(action.astype(np.float32))
            rewards.append(reward)
            assert not terminated, "the hand-written controller must balance the pole"
        rows.append(obs)  # s_T
        episodes.append(dice_rl.Episode(np.array(rows), np.array(actions), rewards, False))
    env.close()
    return episodes


def test_finetune_driver_steps_served_mujoco_envs_exactly(tmp_path, server):
    demos = tmp_path / "pendulum.pb"
    assert dice_rl.save_episodes(demos, _pendulum_demos(8)) == 8
    envs = [StepCounter(_pendulum()) for _ in range(2)]
    servers = [dice_rl.serve_env(env) for env in envs]
    try:
        budget = [
            "pretrain.steps=100",
            "pretrain.batch_size=64",
            "learner.batch_size=64",
            "learner.learning_starts=100",
            "act.warmup_vector_steps=0",
            "act.warmup_env_steps=100",
            "learner.utd=1",
            "act.k=4",
        ]
        proc = run_dice(
            "finetune",
            *[a for s in servers for a in ("--env-endpoint", s.address)],
            "--demos", demos,
            "--preset", "cpu-small",
            *[a for kv in budget for a in ("-s", kv)],
            "--env-steps", "400",
            "--eval-episodes", "2",
            "--seed", "0",
            "--json",
            "--quiet",
            "--server", server.address,
        )  # fmt: skip
    finally:
        for s in servers:
            s.stop()
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    total = sum(env.steps for env in envs)
    assert report["endpoints"] == [s.address for s in servers], report
    assert report["env_steps"] + report["eval_env_steps"] == total, (report, total)
    assert report["env_steps"] >= 400 and report["eval_env_steps"] > 0
    assert report["episodes"] > 0 and report["grad_steps"] > 0
    assert report["online_transitions"] > 0
    for key in ("prior_success", "finetuned_success"):
        assert 0.0 <= report[key] <= 1.0, report
    assert report["wall_s"] > 0
    assert all(env.steps > 0 for env in envs)  # both endpoints were stepped


def test_finetune_driver_through_python_proxies_without_eval(tmp_path, server, demos):
    # Rust driver -> serve_env(StepCounter(RemoteEnv)) -> `dice serve-env`: both Env service
    # implementations in one chain, and the proxy counts every step.
    path = tmp_path / "builtin.pb"
    dice_rl.save_episodes(path, demos)  # a Python-written demo file read by the Rust driver
    procs = [serve_builtin_env() for _ in range(2)]
    proxies = [StepCounter(dice_rl.RemoteEnv(address)) for _, address in procs]
    servers = [dice_rl.serve_env(env, env_id="builtin") for env in proxies]
    try:
        proc = run_dice(
            "finetune",
            *[a for s in servers for a in ("--env-endpoint", s.address)],
            "--demos", path,
            "-s", "pretrain.steps=50",
            "-s", "learner.batch_size=64",
            "-s", "learner.learning_starts=40",
            "--env-steps", "120",
            "--eval-episodes", "0",
            "--json",
            "--quiet",
            "--server", server.address,
        )  # fmt: skip
    finally:
        for s in servers:
            s.stop()
        for p, _ in procs:
            p.terminate()
            p.wait(timeout=20)
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["prior_success"] is None and report["finetuned_success"] is None
    assert report["eval_env_steps"] == 0
    assert report["env_steps"] == sum(env.steps for env in proxies) >= 120
    assert report["demo_episodes"] == len(demos) and report["obs_dim"] == 6
    assert report["env_id"] == "builtin" and report["episodes"] > 0


# -- (b) `dice serve-env` driven from Python -------------------------------------------


@pytest.fixture(scope="module")
def builtin_envs() -> Iterator[list[str]]:
    procs = []
    try:
        for _ in range(3):
            procs.append(serve_builtin_env())
        yield [address for _, address in procs]
    finally:
        for proc, _ in procs:
            proc.terminate()
            assert proc.wait(timeout=20) is not None


def test_remote_builtin_env_passes_the_gymnasium_checker(builtin_envs):
    env = dice_rl.RemoteEnv(builtin_envs[0])
    assert env.env_spec.env_id == "builtin" and env.max_episode_steps == 60
    assert env.observation_space.shape == (6,) and env.action_space.shape == (2,)
    check_env(env, skip_render_check=True)
    env.close()
    env.close()


def test_remote_builtin_reset_is_reproducible(builtin_envs):
    env = dice_rl.RemoteEnv(builtin_envs[0])
    a, _ = env.reset(seed=5)
    steps_a = [env.step(np.array([0.5, -1.0]))[0] for _ in range(3)]
    b, _ = env.reset(seed=5)
    steps_b = [env.step(np.array([0.5, -1.0]))[0] for _ in range(3)]
    c, _ = env.reset(seed=6)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(np.array(steps_a), np.array(steps_b))
    assert not np.array_equal(a, c)
    env.close()


def test_remote_builtin_episode_ends_at_its_success_step(builtin_envs):
    env = dice_rl.RemoteEnv(builtin_envs[0])
    obs, _ = env.reset(seed=0)
    rewards, successes, terminated, truncated = [], [], False, False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(builtin_expert(obs))
        rewards.append(reward)
        successes.append(info["success"])
    assert terminated and not truncated and len(rewards) < 60
    # Reward 1 on the success step, which terminates the episode.
    assert successes[-1] and rewards[-1] == 1.0 and not any(successes[:-1])
    assert sum(rewards) == 1.0
    env.reset(seed=0)
    _, rewards, terminated, truncated, _ = env.step_chunk(np.zeros((100, 2)))
    assert len(rewards) == 60 and truncated and not terminated  # the time limit
    env.close()


@pytest.mark.parametrize(
    ("end_on_success", "limit"),
    [(True, None), (False, None), (True, 10)],
    ids=["end-on-success", "run-to-termination", "time-limit-10"],
)
@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_runner_pushes_exactly_the_steps_it_executed(
    builtin_envs, server, demos, mode, end_on_success, limit
):
    agent = new_agent(server, demos)
    counters = [StepCounter(dice_rl.RemoteEnv(a)) for a in builtin_envs]
    # A 10-step limit ends episodes inside a chunk (horizon 4): those envs get a fresh chunk
    # at once, so the envs' chunks drift out of phase.
    wrapped = [c if limit is None else TimeLimit(c, limit) for c in counters]
    envs = SyncVectorEnv([lambda e=e: e for e in wrapped], autoreset_mode=mode)
    assert envs.metadata["autoreset_mode"] == mode
    runner = dice_rl.VectorRunner(
        envs, agent, mode="prior_only", act_seed=0, end_on_success=end_on_success
    )
    max_len = limit or 60
    try:
        runner.reset(seed=0)
        seen = 0
        for _ in range(25):  # 100 steps per env: every env finishes an episode
            obs, rewards, terms, truncs, infos = runner.step()
            assert obs.shape == (3, 6) and rewards.shape == (3,)
            mask = infos["_episode"]
            np.testing.assert_array_equal(mask, terms | truncs)
            assert not np.any(terms & truncs)
            assert np.all(infos["episode"]["l"][mask] <= max_len)
            assert np.all(infos["episode"]["l"][mask] >= 1)
            assert np.all(infos["episode"]["r"][~mask] == 0)
            assert np.all(infos["final_obs"][~mask] == 0)
            seen += int(mask.sum())
        calls_before = runner.act_calls
        summary = runner.run(num_chunks=2)
        assert summary["act_calls"] == runner.act_calls - calls_before >= 2
        assert summary["env_steps"] == 2 * 4 * 3
        executed = sum(c.steps for c in counters)
        stats = agent.stats()
        # Every env steps `horizon` times per step() call, every step real and pushed.
        assert runner.env_steps == executed == runner.pushed_steps == 27 * 4 * 3
        assert stats.pushed_steps == executed and stats.counters.env_steps == executed
        assert runner.act_calls >= 27
        if limit is not None:  # 10-step episodes take 3 chunks: more acts than step() calls
            assert runner.act_calls > 27
        assert seen >= 3 and len(runner.episodes) >= seen
        # The server committed exactly the episodes the runner ended; the rest is staged.
        assert stats.counters.episodes == len(runner.episodes)
        assert stats.staged_steps == executed - sum(e["l"] for e in runner.episodes)
        for ep in runner.episodes:
            if ep["success"] and end_on_success:
                assert ep["r"] == 1.0
    finally:
        runner.close()
        runner.close()
        agent.delete()


@pytest.mark.parametrize(
    "mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED]
)
def test_vector_runner_starts_every_episode_with_a_fresh_chunk(builtin_envs, agent, mode):
    # Time limits that are no multiple of the horizon (4) and differ per env: episodes end
    # mid-chunk and the envs' chunks go out of phase.
    horizon, limits, runs = agent.horizon, (10, 11, 13), []
    for _ in range(2):  # the same seeds twice: the same actions
        recorders = [
            EpisodeRecorder(TimeLimit(dice_rl.RemoteEnv(a), n))
            for a, n in zip(builtin_envs, limits, strict=True)
        ]
        envs = SyncVectorEnv([lambda e=e: e for e in recorders], autoreset_mode=mode)
        recording = RecordingAgent(agent)
        runner = dice_rl.VectorRunner(envs, recording, mode="prior_only", act_seed=5, push=False)
        try:
            runner.reset(seed=[7, 8, 9])
            for _ in range(12):  # 48 steps per env: several episodes each
                _, _, _, _, infos = runner.step()
                assert infos["_q"].any()
            assert (
                runner.env_steps
                == 12 * horizon * 3
                == sum(len(ep["actions"]) for r in recorders for ep in r.episodes)
            )
        finally:
            runner.close()
        lengths = [len(ep["actions"]) for r in recorders for ep in r.episodes[:-1]]
        assert len(lengths) >= 9 and any(n % horizon for n in lengths), lengths
        assert len(runner.episodes) == len(lengths)
        # One act call per round with an empty queue, on exactly those envs' observations.
        assert [seed for _, _, seed in recording.acts] == list(range(5, 5 + runner.act_calls))
        assert assert_chunks_start_fresh(recorders, recording.acts, horizon) > 12
        assert any(len(obs) < 3 for obs, _, _ in recording.acts)
        runs.append([np.array(ep["actions"]) for r in recorders for ep in r.episodes])
    assert len(runs[0]) == len(runs[1])
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)


def test_runners_clip_and_push_the_executed_actions(server, demos):
    agent = new_agent(server, demos)  # act_dim 2, obs_dim 6, actions in about [-1, 1]
    recording = RecordingAgent(agent)
    recorders = [EpisodeRecorder(TightBox(limit)) for limit in (7, 9)]
    envs = SyncVectorEnv([lambda e=e: e for e in recorders])
    runner = dice_rl.VectorRunner(envs, recording, mode="prior_only", act_seed=0)
    single = EpisodeRecorder(TightBox(6))
    env_runner = dice_rl.EnvRunner(single, recording, mode="prior_only", act_seed=0, env_id=2)
    try:
        runner.run(num_chunks=6, seed=0)
        vector_acts = list(recording.acts)
        env_runner.run_episode(seed=1)
        env_acts = recording.acts[len(vector_acts) :]
        raw = np.concatenate([chunks for _, chunks, _ in recording.acts])
        assert np.abs(raw).max() > 0.01  # the agent's chunks leave the bounds
        executed = np.array(
            [a for r in [*recorders, single] for e in r.episodes for a in e["actions"]]
        )
        assert len(executed) == 6 * 4 * 2 + 6
        assert np.all(np.abs(executed) <= np.float32(0.01))
        assert np.abs(executed).max() == np.float32(0.01)  # clipped, not rescaled
        # What each env executed is the clipped chunk, from index 0 of every episode.
        assert_chunks_start_fresh(recorders, vector_acts, agent.horizon)
        assert_chunks_start_fresh([single], env_acts, agent.horizon)
        stats = agent.stats()
        assert runner.pushed_steps + env_runner.pushed_steps == len(executed) == stats.pushed_steps

        # clip_actions=False executes the chunks as chosen.
        raw_env = EpisodeRecorder(TightBox(6))
        unclipped = dice_rl.EnvRunner(raw_env, agent, mode="prior_only", clip_actions=False)
        unclipped.run_episode(seed=1)
        assert np.abs(np.array(raw_env.episodes[0]["actions"])).max() > 0.01
    finally:
        runner.close()
        env_runner.close()
        agent.delete()


def test_env_runner_pushes_every_step_of_an_episode(builtin_envs, server, demos):
    agent = new_agent(server, demos)
    env = StepCounter(dice_rl.RemoteEnv(builtin_envs[1]))
    runner = dice_rl.EnvRunner(env, agent, mode="prior_only", act_seed=1)
    try:
        first = runner.run_episode(seed=3)
        second = runner.run_episode(seed=4)
        assert 1 <= first["l"] <= 60 and 1 <= second["l"] <= 60
        assert env.steps == first["l"] + second["l"] == runner.env_steps
        stats = agent.stats()
        assert stats.pushed_steps == env.steps and stats.counters.episodes == 2
        assert stats.staged_steps == 0
    finally:
        runner.close()
        agent.delete()


# -- Step needs a running episode, on both Env servers ----------------------------------


def _step_needs_a_running_episode(address: str, act_dim: int, horizon: int) -> int:
    """Step before Reset, after the episode ended and after Close: FAILED_PRECONDITION
    naming Reset; a Reset afterwards starts a new episode. Returns the env steps the
    accepted Step calls executed."""
    import grpc

    from dice_rl.pb import env_pb2, env_pb2_grpc
    from dice_rl.tensor import to_tensor

    def refused(stub) -> None:
        with pytest.raises(grpc.RpcError) as exc:
            stub.Step(env_pb2.StepRequest(actions=to_tensor(np.zeros((1, act_dim)))))
        assert exc.value.code() == grpc.StatusCode.FAILED_PRECONDITION, exc.value.details()
        assert "Reset" in exc.value.details()

    with grpc.insecure_channel(address) as channel:
        stub = env_pb2_grpc.EnvStub(channel)
        refused(stub)  # before any Reset
        stub.Reset(env_pb2.ResetRequest(seed=3))
        # One Step of more actions than the horizon runs to the episode's end.
        end = stub.Step(env_pb2.StepRequest(actions=to_tensor(np.zeros((horizon + 5, act_dim)))))
        assert end.terminated or end.truncated
        executed = end.observations.shape[0]
        refused(stub)  # after the episode ended
        stub.Reset(env_pb2.ResetRequest(seed=3))
        ok = stub.Step(env_pb2.StepRequest(actions=to_tensor(np.zeros((1, act_dim)))))
        assert ok.observations.shape[0] == 1
        stub.Close(env_pb2.CloseRequest())
        refused(stub)  # after Close
        stub.Reset(env_pb2.ResetRequest(seed=3))
        again = stub.Step(env_pb2.StepRequest(actions=to_tensor(np.zeros((1, act_dim)))))
        assert again.observations.shape[0] == 1
    return executed + 2


def test_dice_serve_env_step_needs_a_running_episode():
    proc, address = serve_builtin_env()  # fresh: no episode has run on it
    try:
        _step_needs_a_running_episode(address, act_dim=2, horizon=60)
    finally:
        proc.terminate()
        assert proc.wait(timeout=20) is not None


def test_python_serve_env_step_needs_a_running_episode_and_leaves_the_env_alone():
    env = StepCounter(gym.make("InvertedPendulum-v5", max_episode_steps=100))
    with dice_rl.serve_env(env) as server:
        executed = _step_needs_a_running_episode(server.address, act_dim=1, horizon=100)
    # Refused calls never reached the simulator: it ran exactly the accepted steps.
    assert env.steps == executed


def test_an_envs_instruction_travels_in_the_spec_and_none_is_empty():
    class Instructed(gym.Wrapper):
        instruction = "put the pole upright"

    with dice_rl.serve_env(Instructed(gym.make("InvertedPendulum-v5"))) as server:
        remote = dice_rl.RemoteEnv(server.address)
        assert remote.instruction == "put the pole upright"
        assert remote.text == {"instruction": "put the pole upright"}
        remote.close()
    with dice_rl.serve_env(gym.make("InvertedPendulum-v5")) as server:
        remote = dice_rl.RemoteEnv(server.address)
        assert remote.instruction is None and remote.text == {}
        remote.close()
    proc, address = serve_builtin_env()  # the Rust Env service: no text
    try:
        remote = dice_rl.RemoteEnv(address)
        assert remote.instruction is None and remote.text == {}
        remote.close()
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_runners_refuse_envs_whose_spaces_do_not_match_the_agent(agent):
    # Pendulum: obs (3,), act (1,); the agent: obs 6, act 2. A ValueError, not an assert
    # (which `python -O` would drop), naming both shapes and a valid override.
    envs = SyncVectorEnv([lambda: gym.make("Pendulum-v1")])
    with pytest.raises(ValueError, match=r"expected \(6,\).*got \(3,\).*task\.obs_dim=3"):
        dice_rl.VectorRunner(envs, agent)
    envs.close()
    with pytest.raises(ValueError, match=r"observation space shape"):
        dice_rl.EnvRunner(gym.make("Pendulum-v1"), agent)


# -- `python -m dice_rl.serve_env`: Close then Reset, the horizon, CLI errors, infos ------


def _serve_env_cli(*args: str) -> tuple[subprocess.Popen, str]:
    """`python -m dice_rl.serve_env ARGS` on port 0; returns the process and its address."""
    cmd = [sys.executable, "-m", "dice_rl.serve_env", *args, "--addr", "127.0.0.1:0"]
    return start_listening(cmd, "dice_rl.serve_env", 120)


@pytest.mark.parametrize(
    ("args", "horizon", "reset_info"),
    [
        (("--task", "dm_control/reacher-easy"), 60, {"success": False}),
        (("--task", "metaworld/pick-place-v3"), 150, {"success": False}),
        (("--task", "robosuite/lift"), 150, {"success": False}),
        (("--env-id", "Pendulum-v1"), 200, {"success": False}),
    ],
    ids=["dm_control", "metaworld", "robosuite", "env-id"],
)
def test_serve_env_cli_resets_after_close_and_reports_the_horizon(args, horizon, reset_info):
    # env.proto: Close is idempotent and a Reset afterwards starts a new episode; GetSpec's
    # max_episode_steps is the step the served env truncates at (the adapter's horizon).
    proc, address = _serve_env_cli(*args)
    try:
        env = dice_rl.RemoteEnv(address)
        assert env.max_episode_steps == horizon
        first, info = env.reset(seed=0)
        assert info == reset_info and type(info["success"]) is bool
        env.close()  # Close, then the channel
        closer = dice_rl.RemoteEnv(address)
        closer.close()  # Close again: idempotent
        env = dice_rl.RemoteEnv(address)
        again, info = env.reset(seed=0)  # a fresh simulator behind the same service
        assert info == reset_info and type(info["success"]) is bool
        np.testing.assert_allclose(again, first)
        zeros = np.zeros((horizon + 5, *env.action_space.shape))
        _, rewards, terminated, truncated, info = env.step_chunk(zeros)
        assert len(rewards) == horizon and truncated and not terminated
        assert type(info["success"]) is bool
        env.close()
    finally:
        proc.terminate()
        assert proc.wait(timeout=30) == 0


def test_serve_env_takes_the_horizon_of_an_adapter_and_rebuilds_from_its_factory():
    from dice_rl import tasks

    def factory() -> gym.Env:
        return tasks.make_env("dm_control/reacher-easy", horizon=7)

    env = factory()
    assert env.spec is None  # no Gymnasium spec: the horizon is the adapter's own
    with dice_rl.serve_env(env, factory=factory) as server:
        remote = dice_rl.RemoteEnv(server.address)
        assert remote.max_episode_steps == 7
        remote.reset(seed=1)
        remote.close()
        assert server.env is env  # Close keeps it until a Reset needs a simulator
        remote = dice_rl.RemoteEnv(server.address)
        remote.reset(seed=1)
        assert server.env is not env  # rebuilt by the factory
        _, rewards, _, truncated, _ = remote.step_chunk(np.zeros((10, 2)))
        assert len(rewards) == 7 and truncated
        remote.close()
    server.env.close()


def test_serve_env_cli_errors_are_one_line_naming_the_flag():
    def run(*args: str) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "dice_rl.serve_env", *args]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=CHILD_ENV)

    proc = run("--env-id", "NoSuch-v0")
    assert proc.returncode == 1 and proc.stdout == "" and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == (
        "serve_env: --env-id NoSuch-v0: Environment `NoSuch` doesn't exist."
    )
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        addr = f"127.0.0.1:{busy.getsockname()[1]}"
        proc = run("--env-id", "Pendulum-v1", "--addr", addr)
    assert proc.returncode == 1 and proc.stdout == "" and "Traceback" not in proc.stderr
    assert (
        proc.stderr.strip().splitlines()[-1].startswith(f"serve_env: --addr {addr}: could not bind")
    )
    with socket.socket() as busy:  # the library raises OSError, as documented
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        with pytest.raises(OSError, match="could not bind"):
            dice_rl.serve_env(gym.make("Pendulum-v1"), f"127.0.0.1:{busy.getsockname()[1]}")


def test_remote_infos_carry_a_bool_success_on_both_servers():
    # RemoteEnv gives the local env's info keys and types, whichever server serves it:
    # `success` is a bool after reset (False) and after step.
    from dice_rl import tasks

    local = tasks.make_env("dm_control/reacher-easy")
    local_obs, local_info = local.reset(seed=3)
    with dice_rl.serve_env(tasks.make_env("dm_control/reacher-easy")) as server:
        remote = dice_rl.RemoteEnv(server.address)
        obs, info = remote.reset(seed=3)
        np.testing.assert_allclose(obs, local_obs)
        assert info == local_info == {"success": False} and type(info["success"]) is bool
        action = np.full(2, 0.3, dtype=np.float32)
        *_, info = remote.step(action)
        *_, local_step_info = local.step(action)
        assert info == local_step_info and type(info["success"]) is bool
        remote.close()
    server.env.close()
    local.close()
    proc, address = serve_builtin_env()  # the Rust Env service sends no reset info
    try:
        remote = dice_rl.RemoteEnv(address)
        _, info = remote.reset(seed=0)
        assert info == {"success": False} and type(info["success"]) is bool
        *_, info = remote.step(np.zeros(2))
        assert type(info["success"]) is bool
        remote.close()
    finally:
        proc.terminate()
        proc.wait(timeout=20)
