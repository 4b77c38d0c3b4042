"""Pixel agents (issue #17) from the Python client, against the real `dice` binary.

A vision agent (a small ResNet per camera) is made for robosuite Lift pixels, given two
scripted-expert pixel demos written by `dice-rl demos generate --obs pixels` and read back
from the HDF5 file with their images, and pretrained briefly. Then: its `image_specs`,
seeded acts on images, a `VectorRunner` over two pixel envs (both autoreset modes) whose
pushes are checked against a replay of the same episode, and the refusals of bad images.
Real robosuite rendering (Mesa's llvmpipe without a GPU, a few env steps per second).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, SyncVectorEnv

import dice_rl
from dice_rl.cli import main
from dice_rl.envs.robosuite import PROPRIO_KEYS, RobosuiteEnv, make_robosuite_env
from dice_rl.pb import agent_pb2, tensor_pb2
from dice_rl.robomimic import read_hdf5, read_hdf5_images, write_hdf5
from dice_rl.tensor import to_tensor

from conftest import SMALL
from recorders import Recorder

SIZE = 96
CAMERAS = ("agentview_image", "robot0_eye_in_hand_image")
EYE = CAMERAS[1]
PROPRIO_DIM = 9
RUN_HORIZON = 6  # time limit of the runner's envs: each env ends one episode in 8 steps
VISION = {
    "seed": 3,
    "task.obs_dim": PROPRIO_DIM,
    "task.act_dim": 7,
    "vision.cameras": list(CAMERAS),
    "vision.image_size": SIZE,
    "vision.width": 8,
    "vision.keypoints": 8,
    "pretrain.steps": 50,
    "pretrain.checkpoint_every": 50,
    "pretrain.batch_size": 16,
    "learner.batch_size": 16,
    "act.k": 4,
}


@pytest.fixture(scope="module")
def pixel_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two clean Lift expert episodes with both cameras' images, robomimic layout."""
    out = tmp_path_factory.mktemp("pixels") / "lift.hdf5"
    argv = ["demos", "generate", "--task", "robosuite/lift", "--episodes", "2", "--noise", "0"]
    assert main([*argv, "--seed", "0", "--obs", "pixels", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def episodes(pixel_file: Path) -> list[dice_rl.Episode]:
    """The demos as a vision agent takes them: proprio obs and the cameras' images."""
    eps, _ = read_hdf5(pixel_file, obs_keys=PROPRIO_KEYS, cameras=CAMERAS)
    return eps


@pytest.fixture(scope="module")
def vision(server: dice_rl.Server, episodes: list[dice_rl.Episode]) -> Iterator[dice_rl.Agent]:
    """A pretrained vision agent (shared by the module's tests)."""
    agent = dice_rl.Agent.create(server.address, "builtin", VISION)
    up = agent.upload_demos(episodes)
    assert (up.episodes, up.steps) == (2, sum(len(e) for e in episodes))
    assert up.pending_demos == 2
    done = agent.pretrain(progress=False)
    assert done.done and done.step == 50 and done.demo_transitions > 0
    assert agent.describe().ready
    yield agent
    agent.close()


@pytest.fixture(scope="module")
def pixel_envs() -> Iterator[list[RobosuiteEnv]]:
    """Two Lift pixel envs with a 6-step time limit (closed once, at the end)."""
    built: list[RobosuiteEnv] = []
    try:
        for _ in range(2):
            built.append(make_robosuite_env("lift", obs="pixels", horizon=RUN_HORIZON))
        yield built
    finally:
        for env in built:
            env.close()


def first_states(episodes: list[dice_rl.Episode], rows: int = 2) -> tuple[np.ndarray, dict]:
    """Proprio and images of the first `rows` states of the first demo."""
    ep = episodes[0]
    return np.array(ep.obs[:rows]), {c: np.array(ep.images[c][:rows]) for c in CAMERAS}


def act_message(agent: dice_rl.Agent, obs: np.ndarray, images: dict, **kw) -> agent_pb2.ActRequest:
    """A prebuilt ActRequest with images sent as they are (any dtype, any shape)."""
    req = agent_pb2.ActRequest(agent_id=agent.agent_id, obs=to_tensor(obs), seed=1, **kw)
    for cam, a in images.items():
        req.images.tensors[cam].CopyFrom(to_tensor(a, a.dtype))
    return req


def test_pixel_demos_load_from_the_hdf5_file_with_their_images(
    pixel_file: Path, episodes: list[dice_rl.Episode], tmp_path: Path
) -> None:
    frames = read_hdf5_images(pixel_file)
    assert len(episodes) == len(frames) == 2
    for ep, fr in zip(episodes, frames, strict=True):
        t = len(ep)
        assert ep.terminated and ep.rewards.tolist() == [0.0] * (t - 1) + [1.0]
        assert ep.obs.shape == (t + 1, PROPRIO_DIM)
        assert list(ep.images) == list(CAMERAS)
        for cam in CAMERAS:
            assert ep.images[cam].dtype == np.uint8 and ep.images[cam].shape == (
                t + 1,
                SIZE,
                SIZE,
                3,
            )
            np.testing.assert_array_equal(ep.images[cam], fr[cam])
    assert not np.array_equal(episodes[0].images[CAMERAS[0]][0], episodes[1].images[CAMERAS[0]][0])
    # Without `cameras` no images are read.
    plain, _ = read_hdf5(pixel_file, obs_keys=PROPRIO_KEYS)
    assert all(e.images == {} for e in plain)
    # The .pb demo file keeps them exactly, and write_hdf5 writes the episodes' own.
    pb = tmp_path / "lift.pb"
    assert dice_rl.save_episodes(pb, episodes) == 2
    again = tmp_path / "again.hdf5"
    env_args = {"env_name": "Lift", "type": 1, "env_kwargs": {}}
    write_hdf5(again, dice_rl.load_episodes(pb), env_args=env_args)
    for back in (dice_rl.load_episodes(pb), read_hdf5(again, cameras=CAMERAS)[0]):
        for ep, b in zip(episodes, back, strict=True):
            np.testing.assert_array_equal(b.obs, ep.obs)
            assert sorted(b.images) == sorted(CAMERAS)
            for cam in CAMERAS:
                assert b.images[cam].dtype == np.uint8
                np.testing.assert_array_equal(b.images[cam], ep.images[cam])
    # No silent cast of float images.
    ep = episodes[0]
    with pytest.raises(ValueError, match=r"images\[agentview_image\].*uint8.*float32"):
        dice_rl.Episode(
            ep.obs, ep.actions, ep.rewards, images={CAMERAS[0]: np.zeros((2, 4, 4, 3), np.float32)}
        )


def test_the_agent_describes_its_cameras(server: dice_rl.Server, vision: dice_rl.Agent) -> None:
    specs = vision.describe().image_specs
    assert [s.name for s in specs] == list(CAMERAS)
    for s in specs:
        assert s.dtype == tensor_pb2.DTYPE_UINT8 and list(s.shape) == [-1, SIZE, SIZE, 3]
    assert vision.cameras == {c: (SIZE, SIZE, 3) for c in CAMERAS}
    assert list(vision.cameras) == list(CAMERAS) and vision.obs_dim == PROPRIO_DIM
    with dice_rl.Agent.create(server.address, "builtin", SMALL) as state:
        assert len(state.info.image_specs) == 0 and state.cameras == {}
        state.delete()


def test_seeded_acts_on_images_repeat_and_follow_the_images(
    vision: dice_rl.Agent, episodes: list[dice_rl.Episode]
) -> None:
    obs, images = first_states(episodes)
    a = vision.act(obs, images=images, seed=11)
    b = vision.act(obs, images=images, seed=11)
    assert a.chunks.shape == (2, 4, 7) and np.isfinite(a.chunks).all()
    np.testing.assert_array_equal(a.chunks, b.chunks)
    # Other images of the same proprio: other chunks (per state).
    later = episodes[0].images
    moved = {c: np.array(later[c][-2:]) for c in CAMERAS}
    c = vision.act(obs, images=moved, seed=11)
    for row in range(2):
        assert np.abs(c.chunks[row] - a.chunks[row]).max() > 1e-4, row
    # One camera changed is enough.
    d = vision.act(obs, images={**images, EYE: moved[EYE]}, seed=11)
    assert np.abs(d.chunks - a.chunks).max() > 1e-4
    # One state: 1-D obs and [H, W, C] images, the client's form ...
    one = vision.act(obs[0], images={k: v[0] for k, v in images.items()}, seed=11)
    assert one.chunks.shape == (1, 4, 7)
    # ... is the server's [H, W, C] form of one state (a prebuilt message).
    raw = act_message(vision, obs[0], {k: v[0] for k, v in images.items()}, request_id="one")
    raw.seed = 11
    streamed = list(vision.act_stream([raw, {"obs": obs, "images": images, "seed": 11}]))
    assert isinstance(streamed[0], dice_rl.ActResult) and isinstance(streamed[1], dice_rl.ActResult)
    np.testing.assert_array_equal(streamed[0].chunks, one.chunks)
    np.testing.assert_array_equal(streamed[1].chunks, a.chunks)


@pytest.mark.parametrize("autoreset", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_a_vector_runner_over_pixel_envs_pushes_what_it_ran(
    vision: dice_rl.Agent, pixel_envs: list[RobosuiteEnv], autoreset: AutoresetMode
) -> None:
    envs = SyncVectorEnv([lambda e=e: e for e in pixel_envs], autoreset_mode=autoreset)
    recorder = Recorder(vision)
    runner = dice_rl.VectorRunner(envs, recorder, act_seed=0)  # type: ignore[arg-type]
    assert runner.obs_key == "proprio" and runner.cameras == CAMERAS
    before = vision.describe().counters
    obs, _ = runner.reset(seed=100)
    assert sorted(obs) == sorted([*CAMERAS, "proprio"]) and obs["proprio"].shape == (2, 9)
    assert obs[EYE].dtype == np.uint8 and obs[EYE].shape == (2, SIZE, SIZE, 3)
    first = {k: np.array(v) for k, v in obs.items()}
    stats = runner.run(2)
    after = vision.describe().counters
    assert stats["env_steps"] == runner.env_steps == 2 * 2 * 4
    assert after.env_steps - before.env_steps == runner.pushed_steps == 16
    assert stats["episodes"] == len(runner.episodes) == 2
    assert after.episodes - before.episodes == 2
    assert [e["l"] for e in runner.episodes] == [RUN_HORIZON] * 2

    # Every act carried each camera's images of exactly its states.
    assert recorder.acts and all(sorted(a["images"]) == sorted(CAMERAS) for a in recorder.acts)
    for cam in CAMERAS:
        np.testing.assert_array_equal(recorder.acts[0]["images"][cam], first[cam])
    np.testing.assert_array_equal(recorder.acts[0]["obs"], first["proprio"])
    for a in recorder.acts:
        rows = len(a["obs"])
        assert all(a["images"][c].shape == (rows, SIZE, SIZE, 3) for c in CAMERAS)

    # The pushes, env 0's rows in time order: replay them in a fresh episode of env 0.
    col = {k: np.concatenate([p[k] for p in recorder.pushes]) for k in recorder.pushes[0]
           if k not in ("images", "final_images")}  # fmt: skip
    img = {c: np.concatenate([p["images"][c] for p in recorder.pushes]) for c in CAMERAS}
    ends = col["terminated"] | col["truncated"]
    # final_images: one row per step that ends an episode, in order (none in the first push).
    assert "final_images" not in recorder.pushes[0]
    final = {
        c: np.concatenate([p["final_images"][c] for p in recorder.pushes[1:]]) for c in CAMERAS
    }
    assert all(final[c].shape == (ends.sum(), SIZE, SIZE, 3) for c in CAMERAS) and ends.sum() == 2
    mine = np.flatnonzero(col["env_ids"] == 0)
    assert col["truncated"][mine].tolist() == [False] * 5 + [True] + [False] * 2
    replay = pixel_envs[0]
    o, _ = replay.reset(seed=100)
    for step, row in enumerate(mine[:RUN_HORIZON]):
        np.testing.assert_array_equal(col["obs"][row], o["proprio"])
        for cam in CAMERAS:
            np.testing.assert_array_equal(img[cam][row], o[cam], err_msg=f"{cam} step {step}")
        o, _, _, trunc, _ = replay.step(col["actions"][row])
        np.testing.assert_array_equal(col["next_obs"][row], o["proprio"])
    assert trunc
    # The final images are the truncated step's observation, not the next episode's first.
    k = int(np.flatnonzero(np.flatnonzero(ends) == mine[RUN_HORIZON - 1])[0])
    for cam in CAMERAS:
        np.testing.assert_array_equal(final[cam][k], o[cam])
    assert not np.array_equal(final[CAMERAS[0]][k], img[CAMERAS[0]][mine[RUN_HORIZON]])


def test_bad_images_are_refused_naming_the_field_and_the_server_keeps_serving(
    vision: dice_rl.Agent, episodes: list[dice_rl.Episode]
) -> None:
    obs, images = first_states(episodes)
    good = vision.act(obs, images=images, seed=2).chunks
    bad = {
        f"images[{EYE}]": {CAMERAS[0]: images[CAMERAS[0]]},
        "images[side]": {**images, "side": images[EYE]},
        f"images[{EYE}].shape": {**images, EYE: images[EYE][:, :, :, :2].copy()},
        f"images[{EYE}].shape[0]": {**images, EYE: images[EYE][:1]},
    }
    for field, sent in bad.items():
        with pytest.raises(dice_rl.InvalidArgumentError) as err:
            vision.act(obs, images=sent, seed=2)
        assert err.value.code.name == "INVALID_ARGUMENT" and field in err.value.message, field
    with pytest.raises(dice_rl.InvalidArgumentError, match=r"images\[agentview_image\]"):
        vision.act(obs, seed=2)  # no images at all
    # A float image is refused by the client (no cast) ...
    floats = {**images, EYE: images[EYE].astype(np.float32) / 255}
    with pytest.raises(ValueError, match=rf"images\[{EYE}\].*uint8.*float32") as err:
        vision.act(obs, images=floats, seed=2)
    assert not isinstance(err.value, dice_rl.DiceError)
    # ... and by the server when sent anyway; a stream goes on past its refusals.
    replies = list(
        vision.act_stream(
            [
                act_message(vision, obs, floats, request_id="float"),
                act_message(vision, obs, {CAMERAS[0]: images[CAMERAS[0]]}, request_id="missing"),
                {"obs": obs, "images": images, "seed": 2, "request_id": "fine"},
            ]
        )
    )
    assert isinstance(replies[0], dice_rl.InvalidArgumentError)
    assert f"images[{EYE}].dtype" in replies[0].message and replies[0].request_id == "float"
    assert isinstance(replies[1], dice_rl.InvalidArgumentError)
    assert f"images[{EYE}]" in replies[1].message
    assert isinstance(replies[2], dice_rl.ActResult) and replies[2].request_id == "fine"
    np.testing.assert_array_equal(replies[2].chunks, good)

    # Pushes: nothing stored by a refused one.
    steps = vision.describe().counters.env_steps
    ep = episodes[0]
    push = {
        "env_ids": [7, 7], "obs": ep.obs[:2], "actions": ep.actions[:2], "rewards": [0.0, 0.0],
        "terminated": [False, False], "truncated": [False, True], "next_obs": ep.obs[1:3],
        "images": {c: ep.images[c][:2] for c in CAMERAS},
        "final_images": {c: ep.images[c][2:3] for c in CAMERAS},  # the truncated step's
    }  # fmt: skip
    without = {k: v for k, v in push.items() if k != "final_images"}
    with pytest.raises(dice_rl.InvalidArgumentError, match=rf"final_images\[{EYE}\]"):
        vision.push(**without, final_images={CAMERAS[0]: ep.images[CAMERAS[0]][2:3]})
    with pytest.raises(dice_rl.InvalidArgumentError, match=r"final_images\[agentview_image\]"):
        vision.push(**without)
    with pytest.raises(dice_rl.InvalidArgumentError, match=r"final_images.*shape\[0\]"):
        vision.push(**without, final_images={c: ep.images[c][1:3] for c in CAMERAS})
    with pytest.raises(dice_rl.InvalidArgumentError, match=r"images\[agentview_image\]"):
        vision.push(**{k: v for k, v in push.items() if k != "images"})
    with pytest.raises(ValueError, match=r"final_images\[agentview_image\].*uint8") as err:
        vision.push(**without, final_images={c: v / 1.0 for c, v in push["final_images"].items()})
    assert not isinstance(err.value, dice_rl.DiceError)
    # Transitions are checked step by step before anything is sent.
    t = [
        dice_rl.Transition(
            obs=ep.obs[i], action=ep.actions[i], reward=0.0, terminated=False,
            truncated=i == 1, next_obs=ep.obs[i + 1], env_id=8,
            images={c: ep.images[c][i] for c in CAMERAS},
            next_images={c: ep.images[c][i + 1] for c in CAMERAS},
        )
        for i in range(2)
    ]  # fmt: skip
    short = replace(t[1], next_images={CAMERAS[0]: ep.images[CAMERAS[0]][2]})
    with pytest.raises(ValueError, match=rf"transitions\[1\]\.next_images\[{EYE}\]: missing"):
        vision.push_transitions([t[0], short])
    small = replace(t[0], images={**t[0].images, EYE: ep.images[EYE][0][:48]})
    with pytest.raises(ValueError, match=rf"transitions\[0\]\.images\[{EYE}\]: expected uint8"):
        vision.push_transitions([small, t[1]])
    with pytest.raises(ValueError, match=r"transitions\[0\]\.images: expected images"):
        vision.push_transitions([replace(t[0], images=None), t[1]])
    assert vision.describe().counters.env_steps == steps
    # The good ones are stored, and acting still works.
    assert vision.push(**push).accepted == 2
    # A step that does not end its episode needs no next_images.
    assert vision.push_transitions([replace(t[0], next_images=None), t[1]]).accepted == 2
    assert vision.describe().counters.env_steps == steps + 4
    np.testing.assert_array_equal(vision.act(obs, images=images, seed=2).chunks, good)


def ready_state_agent(server: dice_rl.Server) -> dice_rl.Agent:
    """A builtin (state) agent, pretrained a few steps on random episodes."""
    rng = np.random.default_rng(0)
    demos = [
        dice_rl.Episode(rng.normal(size=(9, 6)), rng.uniform(-1, 1, (8, 2)), [0.0] * 7 + [1.0])
        for _ in range(4)
    ]
    small = {**SMALL, "pretrain.steps": 10, "pretrain.checkpoint_every": 10}
    agent = dice_rl.Agent.create(server.address, "builtin", small)
    agent.upload_demos(demos)
    agent.pretrain(progress=False)
    return agent


def test_a_state_agent_refuses_images(
    server: dice_rl.Server, episodes: list[dice_rl.Episode]
) -> None:
    ep = episodes[0]
    one = {CAMERAS[0]: np.array(ep.images[CAMERAS[0]][:1])}
    with ready_state_agent(server) as state:
        try:
            obs = np.zeros((1, 6), np.float32)
            assert state.act(obs, seed=0).chunks.shape == (1, 4, 2)
            with pytest.raises(dice_rl.InvalidArgumentError, match=r"no vision\.cameras") as err:
                state.act(obs, images=one, seed=0)
            assert "`images`" in err.value.message
            push = {
                "env_ids": [0], "obs": obs, "actions": np.zeros((1, 2)), "rewards": [0.0],
                "terminated": [False], "truncated": [True], "next_obs": obs,
            }  # fmt: skip
            for name in ("images", "final_images"):
                with pytest.raises(
                    dice_rl.InvalidArgumentError, match=r"no vision\.cameras"
                ) as err:
                    state.push(**push, **{name: one})
                assert f"`{name}`" in err.value.message
            demo = dice_rl.Episode(
                np.zeros((3, 6)), np.zeros((2, 2)), [0.0, 1.0], True,
                images={CAMERAS[0]: np.array(ep.images[CAMERAS[0]][:3])},
            )  # fmt: skip
            with pytest.raises(dice_rl.InvalidArgumentError, match="images") as err:
                state.upload_demos([demo])
            assert "no vision.cameras" in err.value.message
            with pytest.raises(ValueError, match=r"transitions\[0\]\.images: expected none"):
                state.push_transitions(
                    [
                        dice_rl.Transition(
                            obs=obs[0], action=[0.0, 0.0], reward=0.0, terminated=False,
                            truncated=True, next_obs=obs[0], images=one,
                        )
                    ]
                )  # fmt: skip
            assert state.describe().counters.env_steps == 0
            assert state.describe().pending_demos == 0
            # Still serving: the same push and act without images.
            assert state.push(**push).accepted == 1
            assert state.act(obs, seed=0).chunks.shape == (1, 4, 2)
        finally:
            state.delete()


def test_demos_upload_reads_the_cameras_of_the_agent_from_the_hdf5_file(
    server: dice_rl.Server, pixel_file: Path, episodes: list[dice_rl.Episode], capsys
) -> None:
    with dice_rl.Agent.create(server.address, "builtin", VISION) as agent:
        try:
            # Without images a vision agent refuses the demos, naming the camera.
            plain, _ = read_hdf5(pixel_file, obs_keys=PROPRIO_KEYS)
            with pytest.raises(dice_rl.InvalidArgumentError, match=r"images\[agentview_image\]"):
                agent.upload_demos(plain)
            argv = ["demos", "upload", str(pixel_file), "--server", server.address]
            argv += ["--agent", agent.agent_id, "--obs-keys", ",".join(PROPRIO_KEYS)]
            capsys.readouterr()
            assert main(argv) == 0
            out = json.loads(capsys.readouterr().out)
            assert (out["episodes"], out["steps"]) == (2, sum(len(e) for e in episodes))
            assert agent.describe().pending_demos == 2
        finally:
            agent.delete()


def test_a_vector_runner_refuses_envs_that_do_not_fit_the_cameras(
    vision: dice_rl.Agent, server: dice_rl.Server, pixel_envs: list[RobosuiteEnv]
) -> None:
    class Flat(gym.ObservationWrapper):
        def __init__(self, env: gym.Env) -> None:
            super().__init__(env)
            self.observation_space = env.observation_space["proprio"]

        def observation(self, observation):
            return observation["proprio"]

    flat = SyncVectorEnv([lambda: Flat(pixel_envs[0])])
    with pytest.raises(ValueError, match="the agent has cameras"):
        dice_rl.VectorRunner(flat, vision)
    pixels = SyncVectorEnv([lambda: pixel_envs[0]])
    with pytest.raises(ValueError, match="obs_key: 'object'"):
        dice_rl.VectorRunner(pixels, vision, obs_key="object")
    with dice_rl.Agent.create(server.address, "builtin", {**SMALL, "task.obs_dim": 9}) as state:
        try:
            with pytest.raises(ValueError, match=r"no vision\.cameras"):
                dice_rl.VectorRunner(pixels, state)
        finally:
            state.delete()
    other = dice_rl.Agent.create(
        server.address, "builtin", {**VISION, "vision.cameras": ["agentview_image", "side"]}
    )
    try:
        with pytest.raises(ValueError, match="no key 'side'"):
            dice_rl.VectorRunner(pixels, other)
    finally:
        other.delete()
