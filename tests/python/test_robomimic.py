"""robomimic HDF5 demo files (`dice_rl.robomimic`) and the `dice-rl demos` command line."""

from __future__ import annotations

import json
import os

import grpc
import gymnasium as gym
import h5py
import numpy as np
import pytest

import dice_rl
from dice_rl import tasks
from dice_rl._proto.dice.v1 import agent_pb2, agent_pb2_grpc
from dice_rl.cli import main
from dice_rl.robomimic import (
    ROBOMIMIC_LOW_DIM_KEYS,
    Hdf5FormatError,
    read_hdf5,
    read_hdf5_layout,
    write_hdf5,
)

from conftest import run_dice

ENV_ARGS = {"env_name": "Lift", "type": 1, "env_kwargs": {"robots": ["Panda"], "horizon": 9}}
KEYS = {"eef": slice(0, 3), "gripper": slice(3, 5), "object": slice(5, 9)}


def synthetic(n: int, obs_dim: int = 9, act_dim: int = 3, seed: int = 0) -> list[dice_rl.Episode]:
    """Episodes of random float32 values, lengths 1..6, every third one not terminated."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        t = int(rng.integers(1, 7))
        rewards = np.zeros(t, dtype=np.float32)
        rewards[-1] = rng.random()
        out.append(
            dice_rl.Episode(
                obs=rng.normal(size=(t + 1, obs_dim)).astype(np.float32),
                actions=rng.uniform(-1, 1, size=(t, act_dim)).astype(np.float32),
                rewards=rewards,
                terminated=i % 3 != 2,
            )
        )
    return out


def assert_same(a: list[dice_rl.Episode], b: list[dice_rl.Episode]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.obs, y.obs)
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.rewards, y.rewards)
        assert x.terminated == y.terminated
        assert x.obs.dtype == y.obs.dtype == np.float32


def test_round_trip_is_exact_with_robomimic_layout(tmp_path):
    episodes = synthetic(20)
    path = tmp_path / "demos.hdf5"
    total = write_hdf5(path, episodes, env_args=ENV_ARGS, obs_keys=KEYS)
    assert total == sum(len(e) for e in episodes)
    back, env_args = read_hdf5(path)
    assert_same(episodes, back)
    assert env_args == ENV_ARGS
    with h5py.File(path, "r") as f:
        data = f["data"]
        assert data.attrs["total"] == total and json.loads(data.attrs["env_args"]) == ENV_ARGS
        assert sorted(data, key=lambda n: int(n[5:])) == [f"demo_{i}" for i in range(20)]
        for i, ep in enumerate(episodes):
            g = data[f"demo_{i}"]
            t = len(ep)
            assert g.attrs["num_samples"] == t
            assert g["actions"].dtype == np.float64 and g["actions"].shape == (t, 3)
            assert g["rewards"].shape == (t,) and g["dones"].shape == (t,)
            assert g["dones"][()].tolist() == [0] * (t - 1) + [int(ep.terminated)]
            assert sorted(g["obs"]) == sorted(g["next_obs"]) == sorted(KEYS)
            for key, sl in KEYS.items():
                np.testing.assert_array_equal(g[f"obs/{key}"][()], ep.obs[:-1, sl])
                np.testing.assert_array_equal(g[f"next_obs/{key}"][()], ep.obs[1:, sl])
        train = [n.decode() for n in f["mask/train"][()]]
        valid = [n.decode() for n in f["mask/valid"][()]]
        assert len(valid) == 2 and sorted(train + valid) == sorted(data)
    # Explicit keys pick columns in the order asked for.
    picked, _ = read_hdf5(path, obs_keys=["object", "eef"])
    np.testing.assert_array_equal(
        picked[4].obs, np.hstack([back[4].obs[:, 5:9], back[4].obs[:, :3]])
    )
    # Without obs_keys: one key, `flat`.
    flat = tmp_path / "flat.hdf5"
    write_hdf5(flat, episodes, env_args=ENV_ARGS, mask=False)
    with h5py.File(flat, "r") as f:
        assert list(f["data/demo_0/obs"]) == ["flat"] and "mask" not in f
    assert_same(episodes, read_hdf5(flat)[0])


def test_external_prior_proposals_survive_the_file(tmp_path):
    rng = np.random.default_rng(1)
    episodes = synthetic(2)
    for ep in episodes:
        ep.proposal_noise = rng.normal(size=(len(ep) + 1, 4, 2, 3)).astype(np.float32)
        ep.proposal_chunks = rng.normal(size=(len(ep) + 1, 4, 2, 3)).astype(np.float32)
    write_hdf5(tmp_path / "ext.hdf5", episodes, env_args={})
    back, _ = read_hdf5(tmp_path / "ext.hdf5")
    for x, y in zip(episodes, back, strict=True):
        np.testing.assert_array_equal(x.proposal_noise, y.proposal_noise)
        np.testing.assert_array_equal(x.proposal_chunks, y.proposal_chunks)


def build_robomimic_file(path, n_demos: int = 3) -> list[dice_rl.Episode]:
    """A file as robomimic's dataset_states_to_obs.py writes one, and the flat episodes
    that reading it with the default (sorted) keys must give."""
    rng = np.random.default_rng(7)
    expected = []
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        total = 0
        for i in range(n_demos):
            t = 4 + i
            g = data.create_group(f"demo_{i}")
            g.attrs["num_samples"] = t
            g.create_dataset("states", data=rng.normal(size=(t, 32)))
            g.create_dataset("actions", data=rng.uniform(-1, 1, size=(t, 7)))
            g.create_dataset("rewards", data=np.eye(t)[-1])
            g.create_dataset("dones", data=np.eye(t, dtype=np.int64)[-1])
            seq = {
                "robot0_eef_pos": rng.normal(size=(t + 1, 3)),
                "robot0_gripper_qpos": rng.normal(size=(t + 1, 2)),
                "object": rng.normal(size=(t + 1, 10)),
            }
            for key, value in seq.items():
                g.create_dataset(f"obs/{key}", data=value[:-1])
                g.create_dataset(f"next_obs/{key}", data=value[1:])
            image = rng.integers(0, 255, size=(t + 1, 8, 8, 3), dtype=np.uint8)
            g.create_dataset("obs/agentview_image", data=image[:-1])
            g.create_dataset("next_obs/agentview_image", data=image[1:])
            total += t
            order = ["object", "robot0_eef_pos", "robot0_gripper_qpos"]
            expected.append(
                dice_rl.Episode(
                    obs=np.hstack([seq[k] for k in order]),
                    actions=g["actions"][()],
                    rewards=g["rewards"][()],
                    terminated=True,
                )
            )
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps(ENV_ARGS, indent=4)
        f.create_dataset("mask/train", data=np.array([b"demo_0", b"demo_1"]))
        f.create_dataset("mask/valid", data=np.array([b"demo_2"]))
    return expected


def test_reads_a_file_in_robomimics_own_layout(tmp_path):
    path = tmp_path / "low_dim.hdf5"
    expected = build_robomimic_file(path)
    episodes, env_args, layout = read_hdf5_layout(path)
    assert_same(expected, episodes)  # image key left out, low-dim keys sorted
    assert env_args == ENV_ARGS
    assert layout == {
        "object": slice(0, 10),
        "robot0_eef_pos": slice(10, 13),
        "robot0_gripper_qpos": slice(13, 15),
    }
    keys = ["robot0_eef_pos", "robot0_gripper_qpos"]
    picked, _ = read_hdf5(path, obs_keys=keys)
    np.testing.assert_array_equal(picked[1].obs, expected[1].obs[:, 10:15])
    with pytest.raises(Hdf5FormatError, match=r"demo_0/obs/agentview_image: shape"):
        read_hdf5(path, obs_keys=["agentview_image"])
    with pytest.raises(Hdf5FormatError, match=r"demo_0/obs/robot0_eef_quat: missing"):
        read_hdf5(path, obs_keys=list(ROBOMIMIC_LOW_DIM_KEYS))


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda f: f.__delitem__("data/demo_1/actions"), r"data/demo_1/actions: missing dataset"),
        (lambda f: f.__delitem__("data/demo_2/next_obs/object"), r"data/demo_2/next_obs/object"),
        (lambda f: f.__delitem__("data/demo_0/dones"), r"data/demo_0/dones: missing dataset"),
        (lambda f: _resize(f, "data/demo_1/rewards", 3), r"data/demo_1/rewards: shape \(3,\)"),
        (lambda f: _resize(f, "data/demo_2/obs/object", 2), r"data/demo_2/obs/object: shape"),
        (lambda f: f["data/demo_0"].attrs.__setitem__("num_samples", 9), r"demo_0: num_samples"),
    ],
)
def test_malformed_files_name_the_dataset_and_write_nothing(tmp_path, capsys, damage, message):
    path = tmp_path / "bad.hdf5"
    build_robomimic_file(path)
    with h5py.File(path, "a") as f:
        damage(f)
    with pytest.raises(Hdf5FormatError, match=message) as exc:
        read_hdf5(path)
    assert str(path) in str(exc.value)
    out = tmp_path / "out.pb"
    assert main(["demos", "convert", str(path), str(out)]) == 2
    assert message.split(":")[0].replace("\\", "") in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.hdf5"]


def _resize(f: h5py.File, name: str, rows: int) -> None:
    value = f[name][()][:rows]
    del f[name]
    f.create_dataset(name, data=value)


def test_bad_episodes_leave_no_file(tmp_path):
    episodes = synthetic(3)
    episodes[2].obs = episodes[2].obs[:-1]  # T rows instead of T+1
    with pytest.raises(ValueError, match=r"episode 2: obs"):
        write_hdf5(tmp_path / "x.hdf5", episodes, env_args=ENV_ARGS)
    with pytest.raises(ValueError, match=r"obs_keys: the slices must cover"):
        write_hdf5(tmp_path / "x.hdf5", synthetic(2), env_args={}, obs_keys={"a": slice(1, 9)})
    assert list(tmp_path.iterdir()) == []


def test_convert_hdf5_pb_hdf5_is_exact(tmp_path, capsys):
    episodes = synthetic(7, seed=3)
    src, pb, dst = tmp_path / "a.hdf5", tmp_path / "a.pb", tmp_path / "b.hdf5"
    write_hdf5(src, episodes, env_args=ENV_ARGS, obs_keys=KEYS)
    assert main(["demos", "convert", str(src), str(pb)]) == 0
    assert_same(episodes, dice_rl.load_episodes(pb))
    env_json = json.dumps(ENV_ARGS)
    assert main(["demos", "convert", str(pb), str(dst), "--env-args", env_json]) == 0
    back, env_args = read_hdf5(dst)
    assert_same(episodes, back)
    assert env_args == ENV_ARGS
    capsys.readouterr()
    assert main(["demos", "info", str(src)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["episodes"] == 7 and info["steps"] == sum(len(e) for e in episodes)
    assert (info["obs_dim"], info["act_dim"]) == (9, 3) and info["successes"] == 5
    assert info["obs_keys"] == {"eef": 3, "gripper": 2, "object": 4}
    assert info["env_args"] == ENV_ARGS


def test_upload_to_a_real_server(server, tmp_path, capsys):
    pb, path = tmp_path / "builtin.pb", tmp_path / "builtin.hdf5"
    run_dice("demos", "--task", "builtin", "--episodes", "4", "--seed", "0", "--out", pb)
    assert main(["demos", "convert", str(pb), str(path)]) == 0
    capsys.readouterr()
    # --create: obs/act dims come from the file; -s overrides on top.
    argv = ["demos", "upload", str(path), "--server", server.address, "--create", "builtin"]
    assert main([*argv, "-s", "seed=3", "-s", "pretrain.steps=10"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 4 and summary["pending_demos"] == 4
    agent = dice_rl.Agent(server.address, summary["agent"])
    try:
        assert agent.describe().pending_demos == 4
        assert agent.obs_dim == 6 and agent.act_dim == 2
        assert "steps = 10" in agent.info.config_toml  # the -s override
        # --agent, a .pb file this time: the demos add up.
        assert main(["demos", "upload", str(pb), "--server", server.address, "--agent",
                     agent.agent_id]) == 0  # fmt: skip
        assert agent.describe().pending_demos == 8
        # A file of the wrong shape is refused before anything is sent.
        wrong = tmp_path / "wrong.hdf5"
        write_hdf5(wrong, synthetic(2), env_args={})
        assert main(["demos", "upload", str(wrong), "--server", server.address, "--agent",
                     agent.agent_id]) == 2  # fmt: skip
        assert "obs/act dims (9, 3)" in capsys.readouterr().err
        assert agent.describe().pending_demos == 8
    finally:
        agent.delete()
    # A refused upload to an agent made with --create deletes that agent again.
    before = agent_ids(server.address)
    external = ["-s", 'prior.kind="external"', "-s", "replay.proposal_cache=4"]
    assert main([*argv, *external]) == 2  # external prior: demos need proposals
    assert "proposal_noise" in capsys.readouterr().err
    assert agent_ids(server.address) == before


def agent_ids(address: str) -> list[str]:
    with grpc.insecure_channel(address) as channel:
        reply = agent_pb2_grpc.AgentStub(channel).ListAgents(agent_pb2.ListAgentsRequest())
    return sorted(a.agent_id for a in reply.agents)


class Reach(gym.Env):
    """1-D reach: obs [pos, goal]; terminated at the goal, truncated after 12 steps."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-2, 2, (2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1, 1, (1,), dtype=np.float32)
        self.seeds: list[int | None] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.seeds.append(seed)
        self.t, self.pos, self.goal = 0, 0.0, float(self.np_random.uniform(0.3, 1.0))
        return self._obs(), {}

    def _obs(self):
        return np.array([self.pos, self.goal], dtype=np.float32)

    def step(self, action):
        self.t += 1
        self.pos += 0.2 * float(np.clip(action[0], -1, 1))
        done = abs(self.pos - self.goal) < 0.1
        return self._obs(), float(done), done, self.t >= 12 and not done, {}


class ReachExpert:
    """Heads for the goal; on odd seeds it stands still (so the attempt fails)."""

    def reset(self, obs, *, seed=None):
        self.lazy = seed is not None and seed % 2 == 1

    def act(self, obs):
        return np.zeros(1) if self.lazy else np.clip([(obs[1] - obs[0]) / 0.2], -1, 1)


@pytest.fixture
def reach(monkeypatch):
    envs: list[Reach] = []

    def make_env(task, **kwargs):
        assert task == "gym/Reach-v0"
        envs.append(Reach())
        return envs[-1]

    monkeypatch.setattr(tasks, "make_env", make_env)
    monkeypatch.setattr(tasks, "make_expert", lambda task, noise: ReachExpert())
    # Registered, so the task id is known (`dice-rl` checks it before building anything).
    monkeypatch.setitem(gym.envs.registry, "Reach-v0", gym.envs.registration.EnvSpec("Reach-v0"))
    return envs


def test_generate_keeps_successes_with_derived_seeds(reach, tmp_path, capsys):
    out = tmp_path / "reach.hdf5"
    argv = ["demos", "generate", "--task", "gym/Reach-v0", "--episodes", "3", "--seed", "10"]
    assert main([*argv, "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert reach[0].seeds == [10, 11, 12, 13, 14]  # attempt i uses SEED + i
    assert summary["episodes"] == 3 and summary["attempts"] == 5
    assert summary["success_rate"] == 0.6 and summary["out"] == str(out)
    episodes, env_args = read_hdf5(out)
    assert summary["steps"] == sum(len(e) for e in episodes)
    assert all(e.terminated and e.rewards[-1] == 1.0 for e in episodes)
    assert all(e.obs.shape == (len(e) + 1, 2) for e in episodes)
    assert env_args == {
        "env_name": "Reach-v0",
        "type": 2,
        "env_kwargs": {},
        "dice_task": "gym/Reach-v0",
    }

    keep = tmp_path / "all.hdf5"
    assert main([*argv, "--out", str(keep), "--keep-failures"]) == 0
    assert json.loads(capsys.readouterr().out)["attempts"] == 3
    assert [e.terminated for e in read_hdf5(keep)[0]] == [True, False, True]

    few = tmp_path / "few.hdf5"
    assert main([*argv, "--out", str(few), "--max-attempts", "4"]) == 2
    assert "2 of 3 episodes kept after 4 attempts" in capsys.readouterr().err
    assert not few.exists()


def test_generate_robosuite_lift(tmp_path, capsys):
    out = tmp_path / "lift.hdf5"
    argv = ["demos", "generate", "--task", "robosuite/lift", "--episodes", "2", "--noise", "0.0"]
    assert main([*argv, "--seed", "0", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and summary["attempts"] >= 2
    episodes, env_args, layout = read_hdf5_layout(out)
    assert list(layout) == list(ROBOMIMIC_LOW_DIM_KEYS)
    assert layout["object"] == slice(9, 19)
    assert env_args["env_name"] == "Lift" and env_args["type"] == 1
    assert env_args["env_kwargs"]["controller_configs"]["body_parts"]["right"]["type"] == "OSC_POSE"
    for ep in episodes:
        # The episode ends at its success step: the last reward is the only one.
        assert ep.terminated and ep.rewards.sum() == 1.0 and ep.rewards[-1] == 1.0
        assert ep.obs.shape == (len(ep) + 1, 19) and ep.actions.shape == (len(ep), 7)
    # The robomimic key order reads it back the same way.
    again, _ = read_hdf5(out, obs_keys=list(ROBOMIMIC_LOW_DIM_KEYS))
    assert_same(episodes, again)


def test_demos_info_on_a_file_that_is_not_a_demo_file_is_one_line_and_exit_2(tmp_path, capsys):
    junk = tmp_path / "junk.pb"
    junk.write_bytes(bytes(range(256)) * 8)
    assert main(["demos", "info", str(junk)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("dice-rl: error: ") and str(junk) in err
    assert "is this a demo file" in err or "runs past the end" in err


def test_generate_follows_the_out_suffix_and_refuses_others(reach, tmp_path, capsys):
    argv = ["demos", "generate", "--task", "gym/Reach-v0", "--episodes", "2", "--seed", "10"]
    pb = tmp_path / "reach.pb"
    assert main([*argv, "--out", str(pb)]) == 0
    episodes = dice_rl.load_episodes(pb)  # a dice.v1.Episode file, not HDF5
    assert len(episodes) == 2 and all(e.terminated for e in episodes)
    capsys.readouterr()
    assert main([*argv, "--out", str(tmp_path / "reach.json")]) == 2
    err = capsys.readouterr().err
    assert "--out: expected a .hdf5 / .h5" in err and "reach.json" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["reach.pb"]


def test_convert_env_args_must_be_a_json_object(tmp_path, capsys):
    pb = tmp_path / "a.pb"
    dice_rl.save_episodes(pb, synthetic(2))
    for text, why in (("[1,2]", " (a JSON list)"), ("{bad", ": not JSON (Expecting")):
        with pytest.raises(SystemExit) as exit_:
            main(["demos", "convert", str(pb), str(tmp_path / "b.hdf5"), "--env-args", text])
        assert exit_.value.code == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err
        want = f"argument --env-args: expected a JSON object (robomimic's env_args), got {text!r}"
        assert want + why in err, err
    with pytest.raises(ValueError, match=r"env_args: expected a mapping .*, got \[1, 2\]"):
        write_hdf5(tmp_path / "b.hdf5", synthetic(2), env_args=[1, 2])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pb"]


def test_outputs_in_a_missing_folder_fail_before_any_work(reach, tmp_path, capsys):
    pb = tmp_path / "a.pb"
    dice_rl.save_episodes(pb, synthetic(2))
    missing = tmp_path / "nodir" / "c.hdf5"
    assert main(["demos", "convert", str(pb), str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    want = f"output: {missing}: expected an existing folder {missing.parent}, got no such folder"
    assert err == f"dice-rl: error: {want}"
    assert main(["demos", "convert", str(pb), str(tmp_path / "a.pb" / "c.pb")]) == 2
    assert "expected an existing folder" in capsys.readouterr().err
    (tmp_path / "d.hdf5").mkdir()
    assert main(["demos", "convert", str(pb), str(tmp_path / "d.hdf5")]) == 2
    assert "d.hdf5: expected a file name, got a folder" in capsys.readouterr().err
    # generate: refused before the env is made (no rollout runs).
    argv = ["demos", "generate", "--task", "gym/Reach-v0", "--episodes", "2", "--out"]
    assert main([*argv, str(missing)]) == 2
    assert f"--out: {missing}: expected an existing folder" in capsys.readouterr().err
    assert reach == []
    # The library names the caller's path too, not a temporary file's.
    with pytest.raises(FileNotFoundError, match=r"c\.hdf5: expected an existing folder"):
        write_hdf5(missing, synthetic(2), env_args={})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pb", "d.hdf5"]


def test_written_files_get_the_mode_of_a_plain_open(reach, tmp_path, capsys):
    old = os.umask(0o022)
    try:
        argv = ["demos", "generate", "--task", "gym/Reach-v0", "--episodes", "2", "--out"]
        assert main([*argv, str(tmp_path / "gen.hdf5")]) == 0
        assert main([*argv, str(tmp_path / "gen.pb")]) == 0
        assert main(["demos", "convert", str(tmp_path / "gen.pb"), str(tmp_path / "c.hdf5")]) == 0
        assert main(["demos", "convert", str(tmp_path / "c.hdf5"), str(tmp_path / "c.pb")]) == 0
        write_hdf5(tmp_path / "w.hdf5", synthetic(2), env_args={})
    finally:
        os.umask(old)
    modes = {p.name: p.stat().st_mode & 0o777 for p in tmp_path.iterdir()}
    assert modes == dict.fromkeys(["gen.hdf5", "gen.pb", "c.hdf5", "c.pb", "w.hdf5"], 0o644)
