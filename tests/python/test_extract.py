"""`dice-rl demos extract`: observations for raw robosuite files (`dice_rl.extract`).

The raw files are made here the way robosuite makes them: `DataCollectionWrapper` records
the scripted expert's episodes inside the project's adapter, and robosuite's own
`gather_demonstrations_as_hdf5` (`scripts/collect_human_demonstrations.py`) gathers them
into one HDF5 (states, actions, model XML, `env`, `env_info`; no observations).
"""

from __future__ import annotations

import doctest
import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pytest
import robosuite
from robosuite.scripts.collect_human_demonstrations import gather_demonstrations_as_hdf5
from robosuite.wrappers import DataCollectionWrapper

import dice_rl.extract
from dice_rl import tasks
from dice_rl.cli import main
from dice_rl.envs.robosuite import TASKS
from dice_rl.robomimic import ROBOMIMIC_LOW_DIM_KEYS, read_hdf5_layout

# Row 0 (the reset observation) was read by the adapter before DataCollectionWrapper
# reloaded the model from its XML, whose printed numbers are rounded: it can differ in
# the last float32 bit (about 1e-7). Every later row was read in the reloaded model and
# comes back exactly.
ATOL = 1e-6
HOLD = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # arm still, gripper closed


@dataclass
class Recorded:
    """One expert episode as the adapter saw it, then `extra` steps past its success."""

    obs: np.ndarray  # [T+1, obs_dim], the adapter's observations up to the success step
    actions: np.ndarray  # [T, 7]
    extra: int


def record_raw(task: str, folder: Path, episodes: list[tuple[int, int]]) -> tuple[Path, list]:
    """Records (seed, extra steps) episodes with DataCollectionWrapper; gathers demo.hdf5."""
    name = tasks.parse_task(task)[1]
    env = tasks.make_env(task)
    adapter = env.unwrapped
    # The wrapper records every robosuite step the adapter takes (states after each step).
    adapter._sim = DataCollectionWrapper(adapter._sim, str(folder / "raw"))
    expert = tasks.make_expert(task, 0.1)
    recorded = []
    try:
        for seed, extra in episodes:
            obs, _ = env.reset(seed=seed)
            expert.reset(obs, seed=seed)
            rows, actions = [obs], []
            terminated = truncated = False
            while not (terminated or truncated):
                action = expert.act(obs)
                obs, _, terminated, truncated, _ = env.step(action)
                rows.append(obs)
                actions.append(action)
            assert terminated, f"the {task} expert must succeed (seed {seed})"
            for _ in range(extra):  # as a teleoperator holds on after success
                adapter._sim.step(HOLD)
            recorded.append(Recorded(np.array(rows), np.array(actions), extra))
    finally:
        env.close()  # flushes the last episode
    # robosuite's collect_human_demonstrations.py makes env_info so.
    controller = robosuite.load_composite_controller_config(controller="BASIC")
    env_info = json.dumps(
        {"env_name": TASKS[name].env_name, "robots": ["Panda"], "controller_configs": controller}
    )
    gather_demonstrations_as_hdf5(str(folder / "raw"), str(folder), env_info)
    return folder / "demo.hdf5", recorded


def match(recorded: list[Recorded], actions: np.ndarray) -> Recorded:
    """The recording whose actions begin the file's (gather lists demos in any order)."""
    hits = [
        r for r in recorded
        if len(r.actions) <= len(actions) and np.array_equal(actions[: len(r.actions)], r.actions)
    ]  # fmt: skip
    assert len(hits) == 1
    return hits[0]


@pytest.fixture(scope="module")
def lift_raw(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Recorded]]:
    """Two Lift demos: one ends at its success step (the success state is not stored, the
    last action is played), one goes on for 4 steps after it (cut at a stored state)."""
    return record_raw("robosuite/lift", tmp_path_factory.mktemp("lift"), [(0, 0), (1, 4)])


def extract(raw: Path, out: Path, task: str, *flags: str) -> list[str]:
    return ["demos", "extract", str(raw), str(out), "--task", task, *flags]


def check_extracted(raw: Path, out: Path, recorded: list[Recorded], task: str) -> None:
    episodes, env_args, layout = read_hdf5_layout(out)
    obs_dim = recorded[0].obs.shape[1]
    assert list(layout) == list(ROBOMIMIC_LOW_DIM_KEYS) and layout["object"].stop == obs_dim
    assert env_args["dice_task"] == task and env_args["type"] == 1
    assert len(episodes) == len(recorded)
    with h5py.File(raw, "r") as src, h5py.File(out, "r") as dst:
        names = sorted(src["data"], key=lambda n: int(n[5:]))
        for i, (name, ep) in enumerate(zip(names, episodes, strict=True)):
            raw_actions = src[f"data/{name}/actions"][()]
            raw_states = src[f"data/{name}/states"][()]
            rec = match(recorded, raw_actions)
            t = len(rec.actions)  # the adapter's success step
            assert len(raw_actions) == t + rec.extra
            # Cut at the success step, with the success reward only there.
            assert len(ep) == t and ep.terminated
            assert ep.rewards.tolist() == [0.0] * (t - 1) + [1.0]
            np.testing.assert_array_equal(ep.actions, rec.actions)
            np.testing.assert_allclose(ep.obs, rec.obs, rtol=0, atol=ATOL)
            np.testing.assert_array_equal(dst[f"data/demo_{i}/states"][()], raw_states[:t])


def test_extract_replays_the_adapters_observations_and_ends_at_success(lift_raw, tmp_path, capsys):
    raw, recorded = lift_raw
    out = tmp_path / "lift.hdf5"
    old = os.umask(0o022)
    try:
        assert main(extract(raw, out, "robosuite/lift")) == 0
    finally:
        os.umask(old)
    assert out.stat().st_mode & 0o777 == 0o644  # as a plain open() makes it, not mkstemp's
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["demos"] == summary["episodes"] == summary["successes"] == 2
    assert summary["failures"] == [] and summary["out"] == str(out)
    assert summary["steps"] == sum(len(r.actions) for r in recorded)
    check_extracted(raw, out, recorded, "robosuite/lift")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lift.hdf5"]  # no temp file left
    # The output is an ordinary demo file.
    assert main(["demos", "info", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["obs_dim"] == 19


def test_extract_can(tmp_path, capsys):
    """The 23-wide observation (object pose in the end-effector frame), one held demo."""
    raw, recorded = record_raw("robosuite/can", tmp_path / "rec", [(0, 3)])
    out = tmp_path / "can.hdf5"
    assert main(extract(raw, out, "robosuite/can")) == 0
    check_extracted(raw, out, recorded, "robosuite/can")


def test_demos_that_never_succeed_are_left_out_or_kept_whole(lift_raw, tmp_path, capsys):
    src, recorded = lift_raw
    raw = tmp_path / "raw.hdf5"
    shutil.copy(src, raw)
    with h5py.File(raw, "a") as f:  # demo_9: demo_1 stopped 3 steps after the grip began
        rec = match(recorded, f["data/demo_1/actions"][()])
        t = int(np.argmax(rec.actions[:, -1] > 0)) + 3  # the gripper's state half-way shut
        assert 3 < t < len(rec.actions) - 1
        g = f.create_group("data/demo_9")
        g.attrs["model_file"] = f["data/demo_1"].attrs["model_file"]
        g.create_dataset("states", data=f["data/demo_1/states"][:t])
        g.create_dataset("actions", data=f["data/demo_1/actions"][:t])
    out = tmp_path / "out.hdf5"
    assert main(extract(raw, out, "robosuite/lift")) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2 and summary["failures"] == ["demo_9"]
    assert main(extract(raw, out, "robosuite/lift", "--keep-failures")) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 3
    episodes, _, _ = read_hdf5_layout(out)
    failed = episodes[-1]  # kept whole: no reward, not terminated
    assert len(failed) == t and not failed.terminated and failed.rewards.sum() == 0.0
    # The last observation comes from playing the last action, mid-grip.
    np.testing.assert_allclose(failed.obs, rec.obs[: t + 1], rtol=0, atol=ATOL)


def _set_attr(f: h5py.File, name: str, key: str, value: object) -> None:
    f[name].attrs[key] = value


def _narrow(f: h5py.File, name: str) -> None:
    value = f[name][()][:, :-1]
    del f[name]
    f.create_dataset(name, data=value)


def _env_info(f: h5py.File, change: dict) -> None:
    info = json.loads(f["data"].attrs["env_info"])
    info.update(change)
    f["data"].attrs["env_info"] = json.dumps(info)


def _arm(kind: str):
    def damage(f: h5py.File) -> None:
        info = json.loads(f["data"].attrs["env_info"])
        info["controller_configs"]["body_parts"]["right"]["type"] = kind
        f["data"].attrs["env_info"] = json.dumps(info)

    return damage


@pytest.mark.parametrize(
    ("damage", "task", "message"),
    [
        (
            lambda f: f.__delitem__("data/demo_2/states"), "robosuite/lift",
            r"data/demo_2/states: missing dataset",
        ),
        (
            lambda f: f.__delitem__("data/demo_1/actions"), "robosuite/lift",
            r"data/demo_1/actions: missing dataset",
        ),
        (
            lambda f: _narrow(f, "data/demo_2/states"), "robosuite/lift",
            r"data/demo_2/states: width (\d+), expected (\d+) \(1 \+ nq \d+ \+ nv \d+",
        ),
        (
            lambda f: _set_attr(f, "data", "env", "PickPlaceCan"), "robosuite/lift",
            r"data.attrs\['env'\]: expected 'Lift' \(robosuite/lift\), got 'PickPlaceCan'",
        ),
        (
            lambda f: None, "robosuite/can",
            r"data.attrs\['env'\]: expected 'PickPlaceCan' \(robosuite/can\), got 'Lift'",
        ),
        (
            lambda f: _env_info(f, {"env_name": "Door"}), "robosuite/lift",
            r"data.attrs\['env_info'\]\['env_name'\]: expected 'Lift' \(robosuite/lift\), "
            r"got 'Door'",
        ),
        (
            lambda f: _env_info(f, {"robots": ["Sawyer"]}), "robosuite/lift",
            r"data.attrs\['env_info'\]\['robots'\]: expected 'Panda'",
        ),
        (
            _arm("JOINT_VELOCITY"), "robosuite/lift",
            r"controller_configs'\]: arm controller 'JOINT_VELOCITY', expected 'OSC_POSE'",
        ),
    ],
)  # fmt: skip
def test_bad_input_names_the_field_and_writes_nothing(lift_raw, tmp_path, capsys, damage, task,
                                                      message):  # fmt: skip
    raw = tmp_path / "raw.hdf5"
    shutil.copy(lift_raw[0], raw)
    with h5py.File(raw, "a") as f:
        damage(f)
    assert main(extract(raw, tmp_path / "out.hdf5", task)) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"dice-rl: error: {raw}: ")
    assert re.search(message, err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raw.hdf5"]


def test_an_output_in_a_missing_folder_fails_before_the_replay(lift_raw, tmp_path, capsys):
    out = tmp_path / "nodir" / "lift.hdf5"
    assert main(extract(lift_raw[0], out, "robosuite/lift")) == 2
    err = capsys.readouterr().err.strip()
    want = f"output: {out}: expected an existing folder {out.parent}, got no such folder"
    assert err == f"dice-rl: error: {want}"
    assert list(tmp_path.iterdir()) == []


def test_upload_and_info_of_a_raw_file_point_to_extract(lift_raw, capsys):
    raw = str(lift_raw[0])
    argv = ["demos", "upload", raw, "--server", "127.0.0.1:1", "--agent", "a"]
    for args in (argv, ["demos", "info", raw]):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert "data/demo_1/obs: missing group" in err and "dice-rl demos extract" in err


def test_docstring_examples_run() -> None:
    result = doctest.testmod(dice_rl.extract, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0 and result.attempted > 0
