"""Shared fixtures: the real `dice` binary, servers on port 0, demos, a pretrained agent.

The integration tests talk to the real binary over loopback (no mocks). When the binary
is missing they fail with a message saying how to build it; nothing is skipped.
"""

from __future__ import annotations

import os

# Quiet gRPC core logs (GOAWAY notices when a test server stops); set before grpc loads.
os.environ.setdefault("GRPC_VERBOSITY", "ERROR")

import re
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import dice_rl
from dice_rl.envs._render import load_triton_before_gl
from dice_rl.server import read_listening_line

# Before any test loads a simulator or GL library: Triton (the torch wheel's) loaded after
# another LLVM (Mesa's llvmpipe) crashes the process at the first torch optimizer.
load_triton_before_gl()

REPO = Path(__file__).resolve().parents[2]
# One intra-op thread per process: the reference machine has two cores, and the server,
# the driver and the tests share them.
CHILD_ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
GLOBAL_ARGS = ("--threads", "1")
# Small budgets for the builtin task (obs_dim 6, act_dim 2, horizon 4).
SMALL = {
    "seed": 3,
    "pretrain.steps": 200,
    "pretrain.batch_size": 64,
    "learner.batch_size": 64,
    "act.k": 8,
}


def dice_binary() -> Path:
    """The `dice` binary, or a test failure that says how to get one."""
    try:
        return dice_rl.find_binary()
    except FileNotFoundError as err:
        pytest.fail(
            f"{err}. The Python integration tests drive the real server: build it first "
            "(`cargo build --release -p dice-server`) or point DICE_BIN at it.",
            pytrace=False,
        )


def run_dice(*args: str | os.PathLike[str], timeout: float = 300) -> subprocess.CompletedProcess:
    """Runs `dice ARGS` to completion; fails the test with its stderr when it fails."""
    cmd = [str(dice_binary()), *GLOBAL_ARGS, *map(str, args)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=CHILD_ENV)
    if proc.returncode != 0:
        pytest.fail(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-4000:]}")
    return proc


def start_server(
    data_dir: Path, *extra_args: str, resume: bool = False, log: Path | None = None
) -> dice_rl.Server:
    """`dice serve` on 127.0.0.1:0 with one intra-op thread (`--resume` with `resume`;
    stderr appended to `log` when given)."""
    stderr = open(log, "a") if log is not None else None  # noqa: SIM115 - the process owns it
    return dice_rl.launch_server(
        data_dir,
        binary=dice_binary(),
        extra_args=extra_args,
        global_args=GLOBAL_ARGS,
        env=CHILD_ENV,
        resume=resume,
        stderr=stderr,
    )


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dice_rl.Server]:
    """One `dice serve` shared by the session."""
    with start_server(tmp_path_factory.mktemp("data")) as s:
        yield s
    assert s.proc.returncode is not None


def builtin_expert(obs: np.ndarray) -> np.ndarray:
    """Builtin slot insertion by hand: around the bar, under it, then down the slot.

    obs = [x, y, gx, jammed, x - gx, y - floor_y]; moves are clip(a, -1, 1) * 0.1.
    """
    x, y, gx = (float(v) for v in obs[:3])
    side = gx - 0.45 if x < gx else gx + 0.45
    if y > -0.45 and abs(x - gx) < 0.42:
        target = (side, y)
    elif y > -0.45:
        target = (x, -0.5)
    elif abs(x - gx) > 0.005:
        target = (gx, y)
    else:
        target = (x, -1.0)
    return np.clip((np.array(target) - [x, y]) / 0.1, -1.0, 1.0).astype(np.float32)


def start_listening(cmd: list[str], what: str, timeout: float) -> tuple[subprocess.Popen, str]:
    """Starts `cmd` (a server on port 0) and reads the address of its `listening on` line;
    the process is killed if none comes within `timeout` seconds."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=CHILD_ENV)
    try:
        address, _ = read_listening_line(proc, timeout, what)
    except BaseException:
        proc.kill()
        raise
    return proc, address


def serve_builtin_env() -> tuple[subprocess.Popen, str]:
    """`dice serve-env --task builtin` on port 0; returns the process and its address."""
    cmd = [str(dice_binary()), *GLOBAL_ARGS, "serve-env", "--task", "builtin"]
    return start_listening([*cmd, "--addr", "127.0.0.1:0"], "dice serve-env", 60)


@pytest.fixture(scope="session")
def demos() -> Iterator[list[dice_rl.Episode]]:
    """20 successful episodes of the builtin task: a noisy `builtin_expert` through
    RemoteEnv against `dice serve-env` (`dice demos` output is tested on its own)."""
    proc, address = serve_builtin_env()
    env = dice_rl.RemoteEnv(address)
    rng = np.random.default_rng(0)
    episodes = []
    try:
        for seed in range(20):
            obs, _ = env.reset(seed=seed)
            rows, actions, rewards = [], [], []
            terminated = truncated = False
            while not (terminated or truncated):
                action = np.clip(builtin_expert(obs) + rng.normal(0, 0.05, 2), -1, 1)
                rows.append(obs)
                actions.append(action)
                obs, reward, terminated, truncated, _ = env.step(action)
                rewards.append(reward)
            assert terminated and sum(rewards) == 1.0, "the builtin expert must succeed"
            rows.append(obs)  # s_T: obs has T+1 rows
            episodes.append(dice_rl.Episode(np.array(rows), np.array(actions), rewards, True))
        yield episodes
    finally:
        env.close()
        proc.terminate()
        proc.wait(timeout=20)


@pytest.fixture(scope="session")
def agent(server: dice_rl.Server, demos: list[dice_rl.Episode]) -> Iterator[dice_rl.Agent]:
    """A pretrained builtin agent shared by the session (tests must not retrain it)."""
    a = dice_rl.Agent.create(server.address, "builtin", SMALL, agent_id="shared")
    a.upload_demos(demos)
    a.pretrain(progress=False)
    yield a
    a.close()


def new_agent(server: dice_rl.Server, demos: list[dice_rl.Episode], **overrides: object):
    """A fresh pretrained builtin agent with SMALL plus `overrides`."""
    a = dice_rl.Agent.create(server.address, "builtin", {**SMALL, **overrides})
    a.upload_demos(demos)
    a.pretrain(progress=False)
    return a


def proposals(rng: np.random.Generator, rows: int, m: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Client-side proposals, as a VLA prior would send them: latents and base chunks."""
    return rng.normal(size=(rows, m, 4, 2)), rng.uniform(-0.5, 0.5, size=(rows, m, 4, 2))


def with_proposals(demos: list[dice_rl.Episode], m: int = 4, seed: int = 0) -> list:
    """The demos with M client proposals for every observation (external prior)."""
    rng = np.random.default_rng(seed)
    out = []
    for ep in demos:
        noise, chunks = proposals(rng, len(ep) + 1, m)
        out.append(
            dice_rl.Episode(
                ep.obs,
                ep.actions,
                ep.rewards,
                ep.terminated,
                proposal_noise=noise,
                proposal_chunks=chunks,
            )
        )
    return out


def external_agent(server: dice_rl.Server, demos: list[dice_rl.Episode]) -> dice_rl.Agent:
    """A ready builtin agent whose prior is external (the client sends proposals)."""
    ext = {**SMALL, "prior.kind": "external", "replay.proposal_cache": 4}
    a = dice_rl.Agent.create(server.address, "builtin", ext)
    a.upload_demos(with_proposals(demos))
    a.pretrain(progress=False)
    return a


@dataclass
class ExpertEpisode:
    """Per-step rewards, terminated, truncated and `info["success"]` of one episode."""

    rewards: list[float]
    terminated: list[bool]
    truncated: list[bool]
    success: list[bool]


def run_expert(env: Any, expert: Any, seed: int) -> ExpertEpisode:
    """One episode of `expert` on `env` from `reset(seed=seed)` (the noise seeded too)."""
    obs, info = env.reset(seed=seed)
    assert info == {"success": False}
    expert.reset(obs, seed=seed)
    ep = ExpertEpisode([], [], [], [])
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        ep.rewards.append(reward)
        ep.terminated.append(terminated)
        ep.truncated.append(truncated)
        ep.success.append(info["success"])
        done = terminated or truncated
    return ep


def assert_success_timing(ep: ExpertEpisode) -> None:
    """The episode ends at its first success step: reward 1, `terminated`, `info["success"]`."""
    k = ep.success.index(True)  # the success step
    assert len(ep.rewards) == k + 1  # the last step
    assert ep.rewards[k] == 1.0 and sum(ep.rewards) == 1.0
    assert ep.terminated[k] and not ep.truncated[k]
    assert not any(ep.terminated[:k]) and not any(ep.success[:k]) and not any(ep.truncated)


def assert_truncates_at_the_horizon(env: Any, act_dim: int) -> None:
    """A zero policy on `env` (horizon 5) is truncated on step 5, then refuses to step."""
    try:
        env.reset(seed=0)
        steps = [env.step(np.zeros(act_dim)) for _ in range(5)]
        assert [s[3] for s in steps] == [False] * 4 + [True]
        assert not any(s[2] for s in steps) and all(s[1] == 0.0 for s in steps)
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(act_dim))
    finally:
        env.close()
    env.close()  # idempotent


class RecordingAgent:
    """Forwards everything to a real `Agent` and records each act call's obs and chunks."""

    def __init__(self, agent: dice_rl.Agent) -> None:
        self.agent = agent
        self.acts: list[tuple[np.ndarray, np.ndarray, int | None]] = []

    def act(self, obs, **kwargs):
        result = self.agent.act(obs, **kwargs)
        chunks = np.array(result.chunks)
        self.acts.append((np.array(obs).reshape(len(chunks), -1), chunks, kwargs.get("seed")))
        return result

    def __getattr__(self, name: str):
        return getattr(self.agent, name)


def decode_mp4(path: Path, width: int, height: int) -> tuple[np.ndarray, float]:
    """Every frame of an MP4 as RGB uint8, and its frame rate, from ffmpeg itself.

    Not `imageio.get_reader`: its ffmpeg child is started with a `preexec_fn`, so Python
    forks instead of spawning, and in a session whose gRPC threads are running the forked
    child can stall in gRPC's fork handlers before it execs (seen once in a full run).
    """
    import imageio_ffmpeg

    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-nostdin", "-i", str(path)]
    cmd += ["-f", "rawvideo", "-pix_fmt", "rgb24", "-"]
    p = subprocess.run(cmd, capture_output=True, timeout=60, check=True)
    fps = re.search(rb"(\d+(?:\.\d+)?) fps", p.stderr)
    assert fps, p.stderr[-2000:]
    frames = np.frombuffer(p.stdout, np.uint8).reshape(-1, height, width, 3)
    return frames, float(fps[1])


LIFT_HORIZON = 60
"""Time limit of the Lift envs `LiftController` is tested with."""


class LiftController:
    """Stands in for an `Agent` in `evaluate_episodes`: chunks of a stateless Lift policy
    (above the cube, down, close, up) plus `noise` times the request's first latent on the
    arm (the latents `evaluate_episodes` draws per episode and act call)."""

    obs_dim, act_dim, horizon = 19, 7, 4
    info = SimpleNamespace(default_k=1)

    def __init__(self, noise: float) -> None:
        self.noise = noise

    def act(self, obs: np.ndarray, **kwargs: Any) -> SimpleNamespace:
        latents = np.asarray(kwargs["noise"])
        assert latents.shape == (len(obs), 1, self.horizon, self.act_dim)
        chunks = np.zeros((len(obs), self.horizon, self.act_dim), np.float32)
        for row, o in enumerate(obs):
            eef, width, cube = o[0:3], o[7] - o[8], o[9:12]
            d, a = cube - eef, np.zeros(7)
            if np.linalg.norm(d[:2]) > 0.01:
                a[:2], a[2], a[6] = 10 * d[:2], 10 * (d[2] + 0.03), -1
            elif d[2] < -0.01 and width > 0.06:
                a[2], a[6] = 10 * d[2], -1
            else:
                a[2], a[6] = (1.0 if width < 0.05 else 0.0), 1
            a[:3] += self.noise * latents[row, 0, 0, :3]
            chunks[row] = np.clip(a, -1, 1)
        return SimpleNamespace(chunks=chunks, q=np.zeros(len(obs)))


RECORD_FIELDS = {
    "env_steps", "grad_steps", "success", "eval_episodes", "prior_success", "train_success",
    "train_episodes", "wall_s", "segment_wall_s", "segments", "policy_version", "checkpoint",
    "demos", "demo_noise", "preset", "config_hash", "learner",
}  # fmt: skip
"""The keys of every `metrics.jsonl` record of `dice-rl finetune`."""
