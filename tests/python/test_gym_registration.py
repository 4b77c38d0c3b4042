"""The `dice_rl/...` Gymnasium ids and the adapters' `render_mode="rgb_array"`.

Registration imports no simulator; `gym.make` gives an env with a spec at the adapter's
horizon that passes Gymnasium's checker (render modes included); frames are HxWx3 uint8,
follow the arm, cost nothing without a render mode and leave the episode unchanged;
`RecordVideo` writes an MP4.
"""

from __future__ import annotations

import doctest
import importlib
import json
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dice_rl
from dice_rl.envs import GYM_IDS, METAWORLD_V3_NAMES

from conftest import CHILD_ENV, decode_mp4

LIFT = "dice_rl/robosuite-lift-v0"
PICK_PLACE = "dice_rl/metaworld-pick-place-v3"
UP = {LIFT: [0, 0, 1, 0, 0, 0, -1], PICK_PLACE: [0, 0, 1, -1]}
"""An action that moves the arm up (gripper open)."""


def python(code: str) -> str:
    """Runs `code` in a fresh interpreter; its stdout."""
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=240, env=CHILD_ENV
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc.stdout


def test_registering_imports_no_simulator() -> None:
    out = python(
        "import json, sys, gymnasium as gym, dice_rl.envs\n"
        "ids = [i for i in gym.envs.registry if i.startswith('dice_rl/')]\n"
        "sims = ('robosuite', 'metaworld', 'dm_control', 'mujoco')\n"
        "sims = [m for m in sims if m in sys.modules]\n"
        "print(json.dumps({'ids': ids, 'sims': sims}))"
    )
    got = json.loads(out)
    assert got["sims"] == []
    assert sorted(got["ids"]) == sorted(GYM_IDS.values())
    assert {LIFT, PICK_PLACE, "dice_rl/robosuite-can-v0", "dice_rl/robosuite-square-v0"} <= set(
        got["ids"]
    )
    assert "dice_rl/dm_control-reacher-easy-v0" in got["ids"]  # more in test_dm_control_render


def test_a_module_prefixed_id_needs_no_import_of_dice_rl() -> None:
    out = python(
        "import gymnasium as gym\n"
        "env = gym.make('dice_rl.envs:dice_rl/metaworld-reach-v3', horizon=3)\n"
        "print(env.spec.id, env.spec.max_episode_steps, env.unwrapped.task)\n"
        "env.close()"
    )
    assert out.split() == ["dice_rl/metaworld-reach-v3", "3", "reach-v3"]


def test_the_listed_metaworld_names_are_metaworlds() -> None:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    assert list(METAWORLD_V3_NAMES) == sorted(ALL_V3_ENVIRONMENTS)
    assert dice_rl.GYM_IDS is GYM_IDS
    assert GYM_IDS["metaworld/pick-place-v3"] == PICK_PLACE and GYM_IDS["robosuite/lift"] == LIFT


@pytest.mark.parametrize(("env_id", "horizon"), [(LIFT, 150), (PICK_PLACE, 150)])
def test_gym_make_has_a_spec_at_the_adapters_horizon_and_passes_check_env(
    env_id: str, horizon: int
) -> None:
    env = gym.make(env_id, render_mode="rgb_array")
    try:
        assert env.spec is not None and env.spec.id == env_id
        assert env.spec.max_episode_steps == env.unwrapped.horizon == horizon
        # One TimeLimit, the entry point's: the registered spec has none for make to add.
        assert gym.spec(env_id).max_episode_steps is None
        assert str(env).count("TimeLimit") == 1
        assert env.render_mode == "rgb_array" and env.metadata["render_fps"] in (20, 80)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            # Also makes the env again from its spec, once per render mode, and closes it.
            check_env(env.unwrapped)
        # Only the unbounded observation Box is remarked on (as for the adapters alone).
        assert all("infinity" in str(w.message) for w in caught), [str(w.message) for w in caught]
    finally:
        env.close()


def test_horizon_sets_the_spec_and_the_step_that_truncates() -> None:
    env = gym.make(LIFT, horizon=4)
    try:
        assert env.spec is not None and env.spec.max_episode_steps == 4
        env.reset(seed=0)
        ends = [env.step(np.zeros(7, np.float32))[3] for _ in range(4)]
        assert ends == [False, False, False, True]
        again = gym.make(env.spec)  # the spec makes the same env
        assert again.unwrapped.horizon == 4 and again.spec.max_episode_steps == 4
        again.close()
    finally:
        env.close()


@pytest.mark.parametrize("env_id", [LIFT, PICK_PLACE])
def test_render_is_an_hxwx3_uint8_frame_that_follows_the_arm(env_id: str) -> None:
    env = gym.make(env_id, render_mode="rgb_array", width=96, height=64)
    try:
        env.reset(seed=0)
        first = env.render()
        assert isinstance(first, np.ndarray)
        assert first.shape == (64, 96, 3) and first.dtype == np.uint8
        assert first.std() > 10, "a blank frame"
        assert np.array_equal(env.render(), first), "the same state draws the same frame"
        for _ in range(10):
            env.step(np.array(UP[env_id], np.float32))
        moved = env.render()
        assert np.abs(moved.astype(int) - first).mean() > 0.5, "the frame ignores the arm"
    finally:
        env.close()


def test_without_a_render_mode_nothing_is_drawn() -> None:
    env = gym.make(LIFT)
    try:
        env.reset(seed=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Gymnasium's passive checker remarks on None
            assert env.render() is None
        assert env.unwrapped._renderer is None  # no GL context was made
    finally:
        env.close()


@pytest.mark.parametrize("env_id", [LIFT, PICK_PLACE])
def test_a_bad_camera_fails_at_construction_naming_the_cameras(env_id: str) -> None:
    default = "agentview" if env_id == LIFT else "corner4"
    with pytest.raises(ValueError, match=rf"camera: expected one of \[.*'{default}'.*got 'nope'"):
        gym.make(env_id, render_mode="rgb_array", camera="nope")


def test_rgb_array_list_collects_the_frames() -> None:
    env = gym.make(LIFT, render_mode="rgb_array_list", width=32, height=32, horizon=3)
    try:
        env.reset(seed=0)
        for _ in range(3):
            env.step(np.zeros(7, np.float32))
        frames = env.render()
        assert len(frames) == 4 and all(f.shape == (32, 32, 3) for f in frames)
    finally:
        env.close()


@pytest.mark.parametrize("env_id", [LIFT, PICK_PLACE])
def test_rendering_leaves_the_episode_unchanged(env_id: str) -> None:
    plain, drawn = gym.make(env_id), gym.make(env_id, render_mode="rgb_array", width=32, height=32)
    try:
        rng = np.random.default_rng(0)
        actions = rng.uniform(-1, 1, (12, len(UP[env_id]))).astype(np.float32)
        a, _ = plain.reset(seed=5)
        b, _ = drawn.reset(seed=5)
        drawn.render()
        for action in actions:
            a = plain.step(action)[0]
            b = drawn.step(action)[0]
            drawn.render()
            assert np.array_equal(a, b)
    finally:
        plain.close()
        drawn.close()


def test_record_video_writes_an_mp4(tmp_path: Path) -> None:
    env = gym.make(PICK_PLACE, render_mode="rgb_array", horizon=12)
    folder = tmp_path / "videos"
    env = gym.wrappers.RecordVideo(
        env, str(folder), episode_trigger=lambda _: True, disable_logger=True
    )
    env.reset(seed=0)
    done = False
    while not done:
        _, _, terminated, truncated, _ = env.step(np.array(UP[PICK_PLACE], np.float32))
        done = terminated or truncated
    env.close()
    (video,) = folder.glob("*.mp4")
    frames, fps = decode_mp4(video, 256, 256)
    assert fps == 80  # Meta-World's control rate
    assert len(frames) >= 12 and frames[0].shape == (256, 256, 3)


@pytest.mark.parametrize("module", ["dice_rl.envs", "dice_rl.tasks"])
def test_docstring_examples_run(module: str) -> None:
    result = doctest.testmod(importlib.import_module(module), optionflags=doctest.ELLIPSIS)
    assert result.failed == 0 and result.attempted > 0
