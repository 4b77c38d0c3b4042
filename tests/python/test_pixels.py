"""Pixel observations of the robosuite adapter (`obs="pixels"`) and image demos (issue #17).

Real robosuite 1.5.2 / MuJoCo, rendered offscreen by robosuite's own camera observables
(EGL; Mesa's llvmpipe without a GPU, about 7 env steps per second at 96 x 96 with two
cameras). One pixel env is built for the module and the clean Lift expert episode is run on
it once, from the state it exposes, and shared by the episode and demo-file tests.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterator
from dataclasses import dataclass

import gymnasium as gym
import h5py
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from dice_rl.cli import main
from dice_rl.demos import Episode
from dice_rl.envs.robosuite import (
    PIXEL_CAMERAS,
    PROPRIO,
    PROPRIO_KEYS,
    RobosuiteEnv,
    make_robosuite_env,
)
from dice_rl.expert_rollout import rollout_images
from dice_rl.experts.robosuite import make_robosuite_expert
from dice_rl.robomimic import read_hdf5, read_hdf5_images, read_hdf5_layout, write_hdf5

SIZE = 96
IMAGE_KEYS = tuple(f"{c}_image" for c in PIXEL_CAMERAS)
SEED = 0  # the clean Lift expert succeeds from it in 48 steps


@pytest.fixture(scope="module")
def env() -> Iterator[RobosuiteEnv]:
    # render_mode too: `render()`'s own GL context lives beside robosuite's.
    built = make_robosuite_env("lift", obs="pixels", render_mode="rgb_array", width=SIZE,
                               height=SIZE)  # fmt: skip
    yield built
    built.close()


@dataclass
class Recorded:
    episode: Episode
    success: bool
    images: dict[str, np.ndarray]


@pytest.fixture(scope="module")
def recorded(env: RobosuiteEnv) -> Recorded:
    """The clean Lift expert on the pixel env from SEED, acting on `state_obs()`."""
    episode, success, states, images = rollout_images(env, make_robosuite_expert("lift", 0.0), SEED)
    assert states is None
    return Recorded(episode, success, images)


def test_the_observation_space_is_a_dict_of_uint8_images_and_proprio(env: RobosuiteEnv) -> None:
    image = gym.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)
    assert env.observation_space == gym.spaces.Dict(
        {
            "agentview_image": image,
            "robot0_eye_in_hand_image": image,
            "proprio": gym.spaces.Box(-np.inf, np.inf, (9,), np.float32),
        }
    )
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
    obs, info = env.reset(seed=1)
    assert info == {"success": False} and env.observation_space.contains(obs)
    assert set(obs) == {*IMAGE_KEYS, "proprio"}
    for key in IMAGE_KEYS:
        assert obs[key].dtype == np.uint8 and obs[key].shape == (SIZE, SIZE, 3)
        assert obs[key].flags.c_contiguous
    np.testing.assert_array_equal(obs["proprio"], env.state_obs()[PROPRIO])
    assert env.state_obs().shape == (19,) and env.state_space.contains(env.state_obs())
    obs, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
    assert env.observation_space.contains(obs)
    assert (reward, terminated, truncated, info) == (0.0, False, False, {"success": False})


def test_passes_the_gymnasium_env_checker(env: RobosuiteEnv) -> None:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*infinity.*")  # proprio is unbounded
        check_env(env, skip_render_check=True)


def test_the_same_seed_gives_the_same_images_and_another_seed_others(env: RobosuiteEnv) -> None:
    first, _ = env.reset(seed=7)
    env.step(np.full(7, 0.5, np.float32))
    other, _ = env.reset(seed=8)
    again, _ = env.reset(seed=7)
    for key in (*IMAGE_KEYS, "proprio"):
        np.testing.assert_array_equal(first[key], again[key])
    # The cube moves between seeds: agentview sees it (the wrist camera may not).
    assert not np.array_equal(first["agentview_image"], other["agentview_image"])


def test_images_are_not_blank_and_the_right_way_up(env: RobosuiteEnv) -> None:
    obs, _ = env.reset(seed=2)
    for key in IMAGE_KEYS:
        assert obs[key].astype(float).var() > 100.0, key
    agent = obs["agentview_image"].astype(float).mean(axis=(1, 2))
    hand = obs["robot0_eye_in_hand_image"].astype(float).mean(axis=(1, 2))
    # agentview looks across the table at the robot: the robot and the floor behind it at
    # the top, the (bright) table near the camera at the bottom.
    assert agent[-20:].mean() > agent[:20].mean() + 40
    # The wrist camera looks down past the (dark) fingers at the bottom of its image.
    assert hand[:20].mean() > hand[-20:].mean() + 40
    # The adapter's own renderer (`render()`, rows already top-down) from the same camera
    # draws the same scene: the image matches it, not its flip.
    frame = env.render().astype(float).ravel()
    image = obs["agentview_image"]
    same = np.corrcoef(image.astype(float).ravel(), frame)[0, 1]
    flipped = np.corrcoef(image[::-1].astype(float).ravel(), frame)[0, 1]
    assert same > 0.7 and same > flipped + 0.4, (same, flipped)


def test_two_pixel_envs_in_one_process_draw_their_own_scenes(env: RobosuiteEnv) -> None:
    # robosuite draws into whichever GL context is current, frees its GL objects in it, and
    # its image convention is a global macro: a second env, built under the other
    # convention, interleaved with the first and then closed, leaves the first one's images
    # as they were (and gives its own the right way up).
    from robosuite import macros

    ref, _ = env.reset(seed=4)
    before = macros.IMAGE_CONVENTION
    macros.IMAGE_CONVENTION = "opencv"
    try:
        second = make_robosuite_env("lift", obs="pixels", render_mode="rgb_array", width=SIZE,
                                    height=SIZE)  # fmt: skip
    finally:
        macros.IMAGE_CONVENTION = before
    try:
        b, _ = second.reset(seed=5)
        second.render()  # a third GL context, also freed at close
        a, _ = env.reset(seed=4)
        a_again, _ = second.reset(seed=4)
        b_again, _ = env.reset(seed=5)
    finally:
        second.close()
    after, _ = env.reset(seed=4)
    for key in IMAGE_KEYS:
        for image in (a, a_again, after):
            np.testing.assert_array_equal(image[key], ref[key])
        np.testing.assert_array_equal(b[key], b_again[key])


def test_render_effects_off_drops_shadows_from_the_first_image_on(env: RobosuiteEnv) -> None:
    ref, _ = env.reset(seed=4)
    plain = make_robosuite_env("lift", obs="pixels", render_effects=False)
    try:
        first, _ = plain.reset(seed=4)
        plain.step(np.full(7, 0.5, np.float32))
        again, _ = plain.reset(seed=4)
    finally:
        plain.close()
    after, _ = env.reset(seed=4)
    np.testing.assert_array_equal(first["proprio"], ref["proprio"])  # the same simulation
    for key in IMAGE_KEYS:
        # The flags hold from the env's very first image, and only in its own context.
        np.testing.assert_array_equal(first[key], again[key])
        np.testing.assert_array_equal(after[key], ref[key])
    # Without shadows and reflections a good part of the image changes, far beyond rounding.
    off, on = first["agentview_image"].astype(int), ref["agentview_image"].astype(int)
    changed = (np.abs(off - on).max(axis=-1) > 8).mean()
    assert changed > 0.02, changed


def test_the_expert_succeeds_from_the_pixel_env_at_the_success_step(
    env: RobosuiteEnv, recorded: Recorded
) -> None:
    ep = recorded.episode
    t = len(ep)
    assert recorded.success and ep.terminated and t < 150
    assert ep.rewards.tolist() == [0.0] * (t - 1) + [1.0]  # ends at its success step
    assert ep.obs.shape == (t + 1, 19) and ep.obs.dtype == np.float32
    first, _ = env.reset(seed=SEED)
    for key in IMAGE_KEYS:
        frames = recorded.images[key]
        assert frames.shape == (t + 1, SIZE, SIZE, 3) and frames.dtype == np.uint8
        np.testing.assert_array_equal(frames[0], first[key])
        assert frames[-1].astype(float).var() > 100.0 and not np.array_equal(frames[-1], frames[0])


def test_the_pixel_env_runs_the_state_env_episode(recorded: Recorded) -> None:
    # Same seed and actions: the same states, rewards and success step as obs="state".
    state_env = make_robosuite_env("lift")
    try:
        obs, _ = state_env.reset(seed=SEED)
        rows, rewards, terminated = [obs], [], False
        for action in recorded.episode.actions:
            obs, reward, terminated, truncated, _ = state_env.step(action)
            rows.append(obs)
            rewards.append(reward)
            assert not truncated
    finally:
        state_env.close()
    np.testing.assert_array_equal(np.array(rows), recorded.episode.obs)
    assert rewards == recorded.episode.rewards.tolist() and terminated


def test_image_demos_round_trip_in_the_robomimic_layout(recorded: Recorded, tmp_path) -> None:
    path = tmp_path / "lift_pixels.hdf5"
    ep, t = recorded.episode, len(recorded.episode)
    keys = {"robot0_eef_pos": slice(0, 3), "robot0_eef_quat": slice(3, 7),
            "robot0_gripper_qpos": slice(7, 9), "object": slice(9, 19)}  # fmt: skip
    env_args = {"env_name": "Lift", "type": 1, "env_kwargs": {}}
    assert write_hdf5(path, [ep], env_args=env_args, obs_keys=keys, images=[recorded.images]) == t
    with h5py.File(path, "r") as f:
        g = f["data/demo_0"]
        assert g.attrs["num_samples"] == t and f["data"].attrs["total"] == t
        assert g["actions"].shape == (t, 7) and g["dones"][()].tolist() == [0] * (t - 1) + [1]
        for key in IMAGE_KEYS:
            for group in ("obs", "next_obs"):
                ds = g[f"{group}/{key}"]
                assert ds.dtype == np.uint8 and ds.shape == (t, SIZE, SIZE, 3)
            np.testing.assert_array_equal(g[f"obs/{key}"][()], recorded.images[key][:-1])
            np.testing.assert_array_equal(g[f"next_obs/{key}"][()], recorded.images[key][1:])
        for key in PROPRIO_KEYS:
            assert g[f"obs/{key}"].dtype == np.float64
    # The flat observation reads back as the state demos (the images left out) ...
    (back,), _ = read_hdf5(path)
    np.testing.assert_array_equal(back.obs, ep.obs)
    # ... and the images, exactly (gzip is lossless).
    (frames,) = read_hdf5_images(path)
    assert sorted(frames) == sorted(IMAGE_KEYS)
    for key in IMAGE_KEYS:
        assert frames[key].dtype == np.uint8
        np.testing.assert_array_equal(frames[key], recorded.images[key])
    with pytest.raises(ValueError, match="uint8"):
        bad = {k: v.astype(np.float32) for k, v in recorded.images.items()}
        write_hdf5(tmp_path / "bad.hdf5", [ep], env_args=env_args, images=[bad])


def test_demos_generate_with_pixel_observations(tmp_path, capsys) -> None:
    out = tmp_path / "lift.hdf5"
    argv = ["demos", "generate", "--task", "robosuite/lift", "--episodes", "1", "--noise", "0"]
    assert main([*argv, "--seed", str(SEED), "--obs", "pixels", "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 1
    (ep,), env_args, layout = read_hdf5_layout(out)
    assert list(layout) == [*PROPRIO_KEYS, "object"] and ep.obs.shape == (len(ep) + 1, 19)
    kwargs = env_args["env_kwargs"]
    assert kwargs["use_camera_obs"] and kwargs["camera_names"] == list(PIXEL_CAMERAS)
    assert kwargs["camera_heights"] == kwargs["camera_widths"] == SIZE
    (frames,) = read_hdf5_images(out)
    assert {k: (v.dtype, v.shape) for k, v in frames.items()} == {
        k: (np.uint8, (len(ep) + 1, SIZE, SIZE, 3)) for k in IMAGE_KEYS
    }
    assert main([*argv, "--obs", "pixels", "--out", str(tmp_path / "lift.pb")]) == 2
    assert "--obs pixels" in capsys.readouterr().err


def test_bad_pixel_arguments_are_refused_before_building() -> None:
    with pytest.raises(ValueError, match="obs: expected one of"):
        make_robosuite_env("lift", obs="rgb")
    with pytest.raises(ValueError, match="camera_names"):
        make_robosuite_env("lift", obs="pixels", camera_names=["frontview"])
    with pytest.raises(ValueError, match="image_size"):
        make_robosuite_env("lift", obs="pixels", image_size=0)
