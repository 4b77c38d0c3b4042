"""The `dice_rl/dm_control-*` Gymnasium ids and the dm_control adapter's `render_mode`.

Real dm_control 1.0.34 on MuJoCo 3.3.7, frames drawn offscreen by Mesa's EGL (llvmpipe
without a GPU), no mocks. The ids are the adapter's tasks and `gym.make` gives an env at
the adapter's horizon that passes Gymnasium's checker; frames are HxWx3 uint8, not blank,
the same for the same seed, drawn from the model composer recompiles at every reset, and
leave the episode unchanged; `RecordVideo` and `dice-rl finetune --video`'s replays write
MP4s with one frame per step plus the first.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from dice_rl import finetune as ft
from dice_rl.envs import DM_CONTROL_NAMES, GYM_IDS
from dice_rl.envs.dm_control import DEFAULT_CAMERAS, HORIZONS, TASKS
from dice_rl.experts.dm_control import make_dm_control_expert

from conftest import decode_mp4

REACHER = "dice_rl/dm_control-reacher-easy-v0"
REACH_SITE = "dice_rl/dm_control-manipulation-reach_site_features-v0"
W, H = 64, 48
"""A frame size that is not square, so that a transposed frame shows."""


def test_the_ids_are_the_adapters_tasks() -> None:
    assert tuple(TASKS) == DM_CONTROL_NAMES
    ids = {t: i for t, i in GYM_IDS.items() if t.startswith("dm_control/")}
    assert ids == {f"dm_control/{n}": f"dice_rl/dm_control-{n}-v0" for n in TASKS}
    assert REACHER in ids.values() and REACH_SITE in ids.values()
    for task, env_id in ids.items():
        spec = gym.spec(env_id)
        assert spec.kwargs == {"task": task} and spec.max_episode_steps is None


@pytest.mark.parametrize("name", list(TASKS))
def test_gym_make_has_a_spec_at_the_adapters_horizon_and_camera_0(name: str) -> None:
    env = gym.make(f"dice_rl/dm_control-{name}-v0")
    try:
        assert env.spec is not None and env.spec.max_episode_steps == HORIZONS[name]
        assert env.unwrapped.horizon == HORIZONS[name] and str(env).count("TimeLimit") == 1
        assert env.metadata["render_fps"] == (25 if name.startswith("manipulation") else 50)
        # The default camera is dm_control's camera_id=0.
        model = env.unwrapped.physics.model.ptr
        assert model.camera(0).name == DEFAULT_CAMERAS[TASKS[name].domain]
    finally:
        env.close()


def test_gym_make_passes_check_env_with_rendering() -> None:
    env = gym.make(REACHER, render_mode="rgb_array", horizon=20)
    try:
        assert env.spec is not None and env.spec.max_episode_steps == 20
        assert env.render_mode == "rgb_array"
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            # Also makes the env again from its spec, once per render mode, and closes it.
            check_env(env.unwrapped)
        assert all("infinity" in str(w.message) for w in caught), [str(w.message) for w in caught]
    finally:
        env.close()


@pytest.mark.parametrize("env_id", [REACHER, REACH_SITE])
def test_frames_are_hxwx3_uint8_not_blank_and_the_same_for_the_same_seed(env_id: str) -> None:
    env = gym.make(env_id, render_mode="rgb_array", width=W, height=H)
    again = gym.make(env_id, render_mode="rgb_array", width=W, height=H)
    try:
        env.reset(seed=3)
        first = env.render()
        assert isinstance(first, np.ndarray)
        assert first.shape == (H, W, 3) and first.dtype == np.uint8
        assert first.std() > 10, "a blank frame"
        again.reset(seed=3)
        assert np.array_equal(again.render(), first), "the same seed draws another frame"
        env.reset(seed=4)  # another target (and, for composer, another compiled model)
        other = env.render()
        assert other.shape == (H, W, 3) and not np.array_equal(other, first)
        # The renderer draws the model of this episode (composer compiles one per reset).
        assert env.unwrapped._rendered_model is env.unwrapped.physics.model.ptr
        env.reset(seed=3)
        assert np.array_equal(env.render(), first), "a reset to seed 3 draws another frame"
    finally:
        env.close()
        again.close()


def test_without_a_render_mode_nothing_is_drawn_and_cameras_are_checked() -> None:
    env = gym.make(REACHER)
    try:
        env.reset(seed=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Gymnasium's passive checker remarks on None
            assert env.render() is None
        assert env.unwrapped._renderer is None  # no GL context was made
    finally:
        env.close()
    assert DEFAULT_CAMERAS["reacher"] == "fixed"
    with pytest.raises(ValueError, match=r"camera: expected one of \['fixed', 'hand'\], got 'x'"):
        gym.make(REACHER, render_mode="rgb_array", camera="x")
    with warnings.catch_warnings(), pytest.raises(ValueError, match="render_mode: expected None"):
        warnings.simplefilter("ignore")  # Gymnasium's own remark on the unknown mode
        gym.make(REACHER, render_mode="depth_array")


@pytest.mark.parametrize("env_id", [REACHER, REACH_SITE])
def test_rendering_leaves_the_episode_unchanged(env_id: str) -> None:
    plain = gym.make(env_id, horizon=15)
    drawn = gym.make(env_id, horizon=15, render_mode="rgb_array", width=32, height=32)
    try:
        n_act = plain.action_space.shape[0]
        actions = np.random.default_rng(0).uniform(-1, 1, (30, n_act)).astype(np.float32)
        for seed in (5, 6):  # two episodes: composer recompiles the model at the reset
            a, _ = plain.reset(seed=seed)
            b, _ = drawn.reset(seed=seed)
            drawn.render()
            assert np.array_equal(a, b)
            for action in actions:
                *ra, _ = plain.step(action)
                *rb, _ = drawn.step(action)
                drawn.render()
                assert np.array_equal(ra[0], rb[0]) and ra[1:] == rb[1:]
                if ra[2] or ra[3]:
                    break
            assert ra[2] or ra[3], "the episode did not end"
    finally:
        plain.close()
        drawn.close()


def test_record_video_writes_an_mp4_with_a_frame_per_step(tmp_path: Path) -> None:
    env = gym.make(REACHER, render_mode="rgb_array", width=W, height=H, horizon=12)
    folder = tmp_path / "videos"
    env = gym.wrappers.RecordVideo(
        env, str(folder), episode_trigger=lambda _: True, disable_logger=True
    )
    env.reset(seed=0)
    steps, done = 0, False
    while not done:
        # Zero torques: the arm stays off the target (a start on it is redrawn).
        _, _, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
        steps, done = steps + 1, terminated or truncated
    env.close()
    (video,) = folder.glob("*.mp4")
    frames, fps = decode_mp4(video, W, H)
    assert fps == 50  # the suite's control rate
    assert steps == 12 and len(frames) == steps + 1  # the first observation, then each step
    assert frames[0].std() > 10, "a blank frame"


def test_finetune_videos_replay_dm_control_episodes(tmp_path: Path) -> None:
    name = "reacher-easy"
    env, expert = gym.make(f"dice_rl/dm_control-{name}-v0"), make_dm_control_expert(name, 0.3)
    actions, outcomes = [], []
    try:
        for i in range(2):
            obs, _ = env.reset(seed=ft.EVAL_SEED + i)
            expert.reset(obs, seed=i)
            done, episode, success = False, [], False
            while not done:
                episode.append(expert.act(obs))
                obs, _, terminated, truncated, info = env.step(episode[-1])
                done, success = terminated or truncated, bool(info["success"])
            actions.append(np.array(episode, np.float32))
            outcomes.append(int(success))
    finally:
        env.close()
    assert outcomes == [1, 1], "the expert should succeed on these seeds"

    log = ft._Log(tmp_path / "log.txt", quiet=True)
    videos = ft._Videos(f"dm_control/{name}", tmp_path / "videos", log, width=W, height=H)
    try:
        paths = videos.write(40, actions, np.array(outcomes))
    finally:
        videos.close()
    assert [p.name for p in paths] == [f"eval-00000040-ep{i}-success.mp4" for i in range(2)]
    assert "does not replay" not in (tmp_path / "log.txt").read_text()
    for path, a in zip(paths, actions, strict=True):
        frames, fps = decode_mp4(path, W, H)
        assert fps == 50 and len(frames) == len(a) + 1
