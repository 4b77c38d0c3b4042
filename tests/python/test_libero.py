"""LIBERO served over the Env service from its own venv, driven from this one.

LIBERO (robosuite 1.4.0) lives in `.venv-libero` (`bash scripts/setup_libero.sh`); these
tests start `.venv-libero/bin/python -m dice_rl.serve_env --task libero/libero_object/0`
and connect with `dice_rl.RemoteEnv`. Without that venv they skip, except the ones that
check what this venv says and knows without LIBERO.
"""

from __future__ import annotations

import doctest
import os
import subprocess
from collections.abc import Iterator

import numpy as np
import pytest

import dice_rl
import dice_rl.envs.libero
from dice_rl import tasks
from dice_rl.envs.libero import EEF_POS, TASKS, instruction, object_slice, parse_libero_task
from dice_rl.serve_env import main as serve_env_main
from dice_rl.server import read_listening_line

from conftest import CHILD_ENV, REPO, ExpertEpisode, assert_success_timing

LIBERO_PY = REPO / ".venv-libero" / "bin" / "python"
TASK = "libero/libero_object/0"
# scripts/test.sh builds the venv and sets DICE_REQUIRE_LIBERO=1: there a missing venv is a
# failure, not a skip.
if os.environ.get("DICE_REQUIRE_LIBERO") == "1" and not LIBERO_PY.exists():
    raise RuntimeError(f"DICE_REQUIRE_LIBERO=1 but {LIBERO_PY} is missing")
needs_libero = pytest.mark.skipif(
    not LIBERO_PY.exists(),
    reason=f"no LIBERO venv at {LIBERO_PY.parent.parent} (run `bash scripts/setup_libero.sh`)",
)


# -- this venv, without LIBERO ---------------------------------------------------------


def test_main_venv_names_the_setup_command(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ModuleNotFoundError, match=r"scripts/setup_libero\.sh"):
        tasks.check_task(TASK)
    with pytest.raises(SystemExit) as exit_info:
        serve_env_main(["--task", TASK])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "libero is not installed" in err and "bash scripts/setup_libero.sh" in err


def test_task_ids_and_instructions_need_no_libero() -> None:
    assert tasks.parse_task(TASK) == ("libero", "libero_object/0")
    assert parse_libero_task("libero_10/KITCHEN_SCENE8_put_both_moka_pots_on_the_stove") == (
        "libero_10",
        8,
    )
    assert instruction(TASK) == "pick up the alphabet soup and place it in the basket"
    assert instruction("libero_10/8") == "put both moka pots on the stove"
    for bad in ("libero_90/0", "libero_object/10", "libero_object/pick_it"):
        with pytest.raises(ValueError, match="task"):
            parse_libero_task(bad)


def test_libero_module_doctests_run_without_libero() -> None:
    result = doctest.testmod(dice_rl.envs.libero, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 3 and result.failed == 0


# -- served from .venv-libero ----------------------------------------------------------


@pytest.fixture(scope="module")
def served() -> Iterator[str]:
    """`serve_env --task libero/libero_object/0` in the LIBERO venv; yields its address."""
    cmd = [str(LIBERO_PY), "-m", "dice_rl.serve_env", "--task", TASK, "--addr", "127.0.0.1:0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=CHILD_ENV, cwd=REPO)
    try:
        address, _ = read_listening_line(proc, 120, "LIBERO serve_env")
        yield address
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@needs_libero
def test_remote_libero_spaces_seeds_and_steps(served: str) -> None:
    env = dice_rl.RemoteEnv(served)
    try:
        assert env.env_spec.env_id == TASK
        assert env.observation_space.shape == (65,)  # 16 + 7 objects * 7, no joints
        assert env.observation_space.dtype == np.float32
        assert env.action_space.shape == (7,) and env.action_space.dtype == np.float32
        np.testing.assert_array_equal(env.action_space.low, -np.ones(7, np.float32))
        np.testing.assert_array_equal(env.action_space.high, np.ones(7, np.float32))

        obs0, info0 = env.reset(seed=0)
        obs1, info1 = env.reset(seed=1)
        # Numeric info travels; the instruction (a string) does not: the client reads it
        # off the task id.
        assert info0 == {"success": 0.0, "init_state": 0.0}
        assert info1["init_state"] == 1.0
        assert instruction(env.env_spec.env_id) == (
            "pick up the alphabet soup and place it in the basket"
        )
        assert obs0.dtype == np.float32 and obs0.shape == (65,)
        assert np.abs(obs0 - obs1).max() > 1e-3, "init states 0 and 1 must differ"
        # Objects start on the floor, the gripper open, the basket away from the soup.
        assert 0.0 < obs0[object_slice(0)][2] < 0.1
        assert np.linalg.norm(obs0[object_slice(0)][:2] - obs0[object_slice(1)][:2]) > 0.2

        rng = np.random.default_rng(0)
        for _ in range(20):
            action = rng.uniform(-1, 1, 7).astype(np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            assert obs.dtype == np.float32 and obs.shape == (65,)
            assert np.all(np.isfinite(obs))
            assert reward == 0.0 and not terminated and not truncated
            assert info["success"] is False
        # The same seed after another episode: the same start, to the bit; 51 is 1 (mod 50).
        np.testing.assert_array_equal(env.reset(seed=0)[0], obs0)
        np.testing.assert_array_equal(env.reset(seed=51)[0], obs1)
    finally:
        env.close()


class PickPlaceExpert:
    """Waypoints for libero_object: over the object, down, grasp, up, over the basket, drop.

    Reads the eef position and objects 0 (to pick) and 1 (the basket) at the offsets
    `dice_rl.envs.libero` documents; the orientation is held (no yaw alignment, so flat
    boxes such as the cream cheese are sometimes missed).
    """

    def __init__(self) -> None:
        self.phase, self.t = 0, 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        eef, obj, basket = obs[EEF_POS], obs[object_slice(0)][:3], obs[object_slice(1)][:3]
        self.t += 1
        grip, target = 1.0, eef.copy()
        if self.phase == 0:  # above the object, open
            grip, target = -1.0, obj + np.array([0.0, 0.0, 0.12])
            self._next(np.linalg.norm(target - eef) < 0.01)
        elif self.phase == 1:  # down to it
            grip, target = -1.0, obj.copy()
            self._next(np.linalg.norm(target - eef) < 0.008 or self.t > 40)
        elif self.phase == 2:  # close
            self._next(self.t > 12)
        elif self.phase == 3:  # lift
            target = np.array([eef[0], eef[1], 0.30])
            self._next(eef[2] > 0.28)
        elif self.phase == 4:  # over the basket
            target = np.array([basket[0], basket[1], 0.30])
            self._next(np.linalg.norm(target[:2] - eef[:2]) < 0.01)
        elif self.phase == 5:  # down to 20 cm above it
            target = np.array([basket[0], basket[1], basket[2] + 0.20])
            self._next(abs(eef[2] - target[2]) < 0.01 or self.t > 30)
        else:  # drop
            grip = -1.0
        action = np.zeros(7, np.float32)
        action[:3] = np.clip((target - eef) * 10, -1, 1)
        action[6] = grip
        return action

    def _next(self, done: bool) -> None:
        if done:
            self.phase, self.t = self.phase + 1, 0


@needs_libero
def test_scripted_pick_place_succeeds_at_the_success_step(served: str) -> None:
    env = dice_rl.RemoteEnv(served)
    try:
        # After another test's Close, this Reset builds the simulator again.
        obs, _ = env.reset(seed=3)
        expert, ep, done = PickPlaceExpert(), ExpertEpisode([], [], [], []), False
        while not done:
            obs, reward, terminated, truncated, info = env.step(expert.act(obs))
            ep.rewards.append(float(reward))
            ep.terminated.append(terminated)
            ep.truncated.append(truncated)
            ep.success.append(info["success"])
            done = terminated or truncated
        assert expert.phase == 6 and any(ep.success), f"no success in {len(ep.rewards)} steps"
        assert_success_timing(ep)
        assert len(ep.rewards) < 200  # about 155 steps (the horizon is 280)
        # The soup is in the basket.
        soup, basket = obs[object_slice(0)][:3], obs[object_slice(1)][:3]
        assert np.linalg.norm(soup[:2] - basket[:2]) < 0.06
        with pytest.raises(dice_rl.errors.FailedPreconditionError, match="Reset"):
            env.step(np.zeros(7, np.float32))
    finally:
        env.close()


TABLE_CHECK = """
from libero.libero import benchmark
from dice_rl.envs.libero import TASKS, instruction
registry = benchmark.get_benchmark_dict()
for suite, names in TASKS.items():
    b = registry[suite]()
    assert tuple(b.get_task_names()) == names, suite
    for i in range(len(names)):
        assert instruction(f"{suite}/{i}") == b.get_task(i).language, (suite, i)
        assert len(b.get_task_init_states(i)) == 50, (suite, i)
print("ok", sum(map(len, TASKS.values())))
"""


@needs_libero
def test_task_table_matches_the_installed_libero() -> None:
    proc = subprocess.run(
        [str(LIBERO_PY), "-c", TABLE_CHECK],
        capture_output=True, text=True, timeout=120, env=CHILD_ENV, cwd=REPO,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split()[-2:] == ["ok", str(sum(map(len, TASKS.values())))]
