"""LIBERO served over the Env service from its own venv, driven from this one.

LIBERO (robosuite 1.4.0) lives in `.venv-libero` (`bash scripts/setup_libero.sh`); these
tests start `.venv-libero/bin/python -m dice_rl.serve_env --task libero/libero_object/0`
and connect with `dice_rl.RemoteEnv`, or run the scripted expert (`dice_rl.experts.libero`)
and `dice-rl demos generate` there in a subprocess. Without that venv they skip, except
the ones that check what this venv says and knows without LIBERO.
"""

from __future__ import annotations

import doctest
import json
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

import dice_rl
import dice_rl.envs.libero
import dice_rl.experts.libero
from dice_rl import tasks
from dice_rl.envs.libero import TASKS, instruction, object_slice, parse_libero_task
from dice_rl.experts.libero import SHAPES, make_libero_expert, task_objects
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
    result = doctest.testmod(dice_rl.experts.libero, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 2 and result.failed == 0


def test_expert_tables_cover_the_pick_and_place_suites() -> None:
    for i in range(10):
        pick, place = task_objects(f"libero_object/{i}")
        assert pick in SHAPES and place == "basket"
        assert task_objects(f"libero_spatial/{i}") == ("akita_black_bowl", "plate")
    for bad in ("libero_goal/0", "libero_10/3"):
        with pytest.raises(ValueError, match="no scripted expert"):
            make_libero_expert(bad)
    with pytest.raises(ModuleNotFoundError, match=r"scripts/setup_libero\.sh"):
        tasks.make_expert("libero/libero_object/1")  # the expert itself needs no LIBERO


def _scene(*neighbors: tuple[float, float, float]) -> np.ndarray:
    """A libero_object/1 observation: eef pointing down over the start, the cream cheese
    (yaw 180 degrees, as in its init states) at (0.055, -0.103), the basket at (0, 0.26),
    the other five objects at `neighbors` (padded far away)."""
    obs = np.zeros(65, np.float32)
    obs[0:7] = [-0.15, 0.0, 0.25, 1.0, 0.0, 0.0, 0.0]  # 180 degrees about x: pointing down
    obs[object_slice(0)] = [0.055, -0.103, 0.009, 0.0, 0.0, 1.0, 0.0]
    obs[object_slice(1)] = [0.0, 0.26, -0.005, 0.0, 0.0, 0.7071, 0.7071]
    far = [(-0.3, 0.3 - 0.15 * k, 0.04) for k in range(5)]
    for k, xyz in enumerate([*neighbors, *far][:5]):
        obs[object_slice(2 + k)] = [*xyz, 0.0, 0.0, 0.0, 1.0]
    return obs


def test_grasp_yaw_turns_the_hand_away_from_a_tall_neighbor() -> None:
    expert = make_libero_expert("libero_object/1")
    expert.reset(_scene(), seed=0)
    # Alone: the fingers close across the box's short side at yaw 0.
    assert expert.yaw == 0.0 and expert.phase == 0
    # A can 11 cm away, under the 20 cm hand at yaw 0: the hand turns away from it, the
    # box still fitting between the fingers.
    expert.reset(_scene((0.10, -0.204, 0.038)), seed=0)
    assert np.deg2rad(10) <= abs(expert.yaw) <= np.deg2rad(30)
    # The same can beyond the hand's reach: no turn.
    expert.reset(_scene((0.10, -0.33, 0.038)), seed=0)
    assert expert.yaw == 0.0


def test_expert_noise_is_seeded_and_on_the_arm_only() -> None:
    obs = _scene()
    noisy = make_libero_expert("libero_object/1", noise_std=0.3)
    actions = []
    for _ in range(2):
        noisy.reset(obs, seed=7)
        actions.append(noisy.act(obs))
    np.testing.assert_array_equal(actions[0], actions[1])
    clean = make_libero_expert("libero_object/1")
    clean.reset(obs, seed=7)
    ref = clean.act(obs)
    assert actions[0].dtype == np.float32 and actions[0].shape == (7,)
    assert np.all(np.abs(actions[0]) <= 1.0)
    assert np.abs(actions[0][:6] - ref[:6]).max() > 0.05 and actions[0][6] == ref[6] == -1.0
    with pytest.raises(ValueError, match="noise_std"):
        make_libero_expert("libero_object/1", noise_std=-0.1)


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
        # Numeric info travels per step; the instruction comes once, in the spec's text.
        assert info0 == {"success": False, "init_state": 0.0}
        assert info1["init_state"] == 1.0
        assert (
            env.instruction
            == instruction(env.env_spec.env_id)
            == ("pick up the alphabet soup and place it in the basket")
        )
        assert env.text == {"instruction": env.instruction}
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


@needs_libero
def test_scripted_pick_place_succeeds_at_the_success_step(served: str) -> None:
    env = dice_rl.RemoteEnv(served)
    try:
        # After another test's Close, this Reset builds the simulator again.
        obs, _ = env.reset(seed=3)
        # The expert needs no LIBERO: it drives the served env from this venv.
        expert = make_libero_expert("libero_object/0")
        expert.reset(obs, seed=3)
        ep, done = ExpertEpisode([], [], [], []), False
        while not done:
            obs, reward, terminated, truncated, info = env.step(expert.act(obs))
            ep.rewards.append(float(reward))
            ep.terminated.append(terminated)
            ep.truncated.append(truncated)
            ep.success.append(info["success"])
            done = terminated or truncated
        # LIBERO counts the soup in the basket once it is inside the rim, often before the
        # fingers open (phase 5 lowers it, 6 opens).
        assert expert.phase >= 5 and any(ep.success), f"no success in {len(ep.rewards)} steps"
        assert_success_timing(ep)
        assert len(ep.rewards) < 200  # about 120 steps (the horizon is 280)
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


EXPERT_RUN = """
import json, sys
from dice_rl.envs.libero import make_libero_env
from dice_rl.experts.libero import make_libero_expert
for task in sys.argv[1:]:
    env, expert = make_libero_env(task), make_libero_expert(task)
    obs, _ = env.reset(seed=0)
    expert.reset(obs, seed=0)
    ep = {"task": task, "rewards": [], "terminated": [], "truncated": [], "success": []}
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(expert.act(obs))
        for key, value in zip(("rewards", "terminated", "truncated", "success"),
                              (reward, terminated, truncated, info["success"])):
            ep[key].append(value)
        done = terminated or truncated
    ep.update(yaw=expert.yaw, attempts=expert.attempts, phase=expert.phase)
    env.close()
    print("EPISODE", json.dumps(ep), flush=True)
"""


@needs_libero
def test_libero_expert_succeeds_on_soup_and_cream_cheese() -> None:
    proc = subprocess.run(
        [str(LIBERO_PY), "-c", EXPERT_RUN, "libero_object/0", "libero_object/1"],
        capture_output=True, text=True, timeout=180, env=CHILD_ENV, cwd=REPO,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [ln.split(" ", 1)[1] for ln in proc.stdout.splitlines() if ln.startswith("EPISODE ")]
    episodes = {ep["task"]: ep for ep in map(json.loads, lines)}
    assert sorted(episodes) == ["libero_object/0", "libero_object/1"]
    for task, ep in episodes.items():
        steps = len(ep["rewards"])
        assert any(ep["success"]), f"{task}: no success in {steps} steps"
        assert_success_timing(ExpertEpisode(ep["rewards"], ep["terminated"], ep["truncated"],
                                            ep["success"]))  # fmt: skip
        assert ep["attempts"] == 1 and ep["phase"] >= 5 and steps < 160, (task, steps)
    # The soup is round: no turn. The flat cream cheese box lies next to a can that the
    # 20 cm hand would land on: the hand turns away before it descends.
    assert episodes["libero_object/0"]["yaw"] == 0.0
    assert abs(episodes["libero_object/1"]["yaw"]) >= np.deg2rad(10)


@needs_libero
def test_demos_generate_in_the_libero_venv(tmp_path: Path) -> None:
    def generate(out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
        cmd = [
            str(LIBERO_PY), "-m", "dice_rl.cli", "demos", "generate", "--task", TASK,
            "--out", str(out), *extra,
        ]  # fmt: skip
        return subprocess.run(
            cmd, capture_output=True, text=True, timeout=240, env=CHILD_ENV, cwd=REPO
        )

    # The LIBERO venv has no h5py (setup_libero.sh installs the base package only): an
    # .hdf5 output fails before any env is built, naming h5py; .pb files need nothing more.
    hdf5 = generate(tmp_path / "demos.hdf5", "--episodes", "1")
    if hdf5.returncode != 0:
        assert hdf5.returncode == 2 and "h5py is not installed" in hdf5.stderr, hdf5.stderr
        assert not (tmp_path / "demos.hdf5").exists()
    out = tmp_path / "demos.pb"
    # finetune's demo noise (0.3); seeds 1 and 2 succeed at it at the first grasp.
    proc = generate(out, "--episodes", "2", "--noise", "0.3", "--seed", "1", "--max-attempts", "4")
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["episodes"] == 2 and summary["out"] == str(out)
    episodes = dice_rl.load_episodes(out)  # read back in this venv
    assert len(episodes) == 2 and summary["steps"] == sum(len(e) for e in episodes)
    for ep in episodes:
        assert ep.obs.shape == (len(ep) + 1, 65) and ep.actions.shape == (len(ep), 7)
        assert ep.terminated and ep.rewards[-1] == 1.0 and sum(ep.rewards) == 1.0
        assert np.all(np.abs(ep.actions) <= 1.0)
        # Object 0 (the soup) ends in the basket (object 1).
        soup, basket = ep.obs[-1][object_slice(0)][:3], ep.obs[-1][object_slice(1)][:3]
        assert np.linalg.norm(soup[:2] - basket[:2]) < 0.08
