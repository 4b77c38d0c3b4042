"""`dice-rl finetune`'s TensorBoard files and `--video` MP4s, without a server.

A scripted stand-in for the agent (a stateless Lift controller with seeded noise) drives
the real evaluation code on robosuite Lift: recording an evaluation's actions changes none
of its outcomes, and the videos replay exactly the evaluated episodes. The end-to-end run
with `--video 1` and TensorBoard is in test_finetune.py.
"""

from __future__ import annotations

import doctest
import functools
import json
import os
import subprocess
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from dice_rl import finetune as ft
from dice_rl import tasks
from dice_rl.tb import ScalarWriter, read_scalars

from conftest import LIFT_HORIZON as HORIZON
from conftest import LiftController, decode_mp4


@pytest.fixture(scope="module")
def eval_envs() -> gym.vector.VectorEnv:
    """Two Lift envs as `dice-rl finetune` evaluates with (SAME_STEP autoreset), h=60."""
    make = functools.partial(ft._quiet_env, "robosuite/lift", horizon=HORIZON)
    envs = gym.vector.SyncVectorEnv([make, make], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    yield envs
    envs.close()


def test_recording_changes_no_outcome_and_the_videos_replay_the_episodes(
    eval_envs: gym.vector.VectorEnv, tmp_path: Path
) -> None:
    agent = LiftController(noise=0.2)
    plain = ft.evaluate_episodes(agent, eval_envs, "best_of_n", 4)  # type: ignore[arg-type]
    outcomes, actions = ft.evaluate_recorded(agent, eval_envs, "best_of_n", 4, 3)  # type: ignore[arg-type]
    assert outcomes.tolist() == plain.tolist()
    assert 0 < plain.sum() < 4, f"want both outcomes on these seeds, got {plain}"
    # Episodes 0, 1 (first round) and 2 (second round, env 0): a success ends early.
    assert len(actions) == 3
    for a, o in zip(actions, outcomes, strict=False):
        assert a.dtype == np.float32 and a.shape[1] == 7
        assert (len(a) < HORIZON) if o else (len(a) == HORIZON)

    log = ft._Log(tmp_path / "log.txt", quiet=True)
    videos = ft._Videos("robosuite/lift", tmp_path / "videos", log, width=64, height=64)
    try:
        paths = videos.write(80, actions, outcomes)
    finally:
        videos.close()
    names = [f"eval-00000080-ep{i}-{'success' if o else 'failure'}.mp4" for i, o in
             enumerate(outcomes[:3])]  # fmt: skip
    assert [p.name for p in paths] == names
    assert sorted(p.name for p in (tmp_path / "videos").iterdir()) == sorted(names)
    text = (tmp_path / "log.txt").read_text()
    assert "does not replay" not in text, text  # every replay ended as evaluated
    for path, a in zip(paths, actions, strict=True):
        frames, fps = decode_mp4(path, 64, 64)
        assert fps == 20  # robosuite's control rate
        assert len(frames) == len(a) + 1  # the first observation, then one per step
        assert frames[0].shape == (64, 64, 3) and frames[0].dtype == np.uint8


def test_videos_start_ffmpeg_without_a_fork(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # imageio-ffmpeg's default `preexec_fn` makes Python fork, and a forked child runs
    # gRPC's fork handlers, which can kill it before ffmpeg starts (a broken pipe, seen in
    # CI with a server's channel open). The real ffmpeg runs; the spy only records.
    calls: list[dict] = []

    class Recording(subprocess.Popen):
        def __init__(self, *args, **kwargs) -> None:
            calls.append(kwargs)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(subprocess, "Popen", Recording)
    monkeypatch.delenv("IMAGEIO_FFMPEG_NO_PREVENT_SIGINT", raising=False)
    log = ft._Log(tmp_path / "log.txt", quiet=True)
    videos = ft._Videos("robosuite/lift", tmp_path / "videos", log, width=32, height=32)
    action = np.zeros((3, 7), np.float32)
    try:
        (path,) = videos.write(0, [action], np.array([0]))
    finally:
        videos.close()
    assert calls and all(kw.get("preexec_fn") is None for kw in calls), calls
    assert len(decode_mp4(path, 32, 32)[0]) == 4
    assert "IMAGEIO_FFMPEG_NO_PREVENT_SIGINT" not in os.environ  # restored after the write


def test_scalar_writer_round_trip_resume_and_purge(tmp_path: Path) -> None:
    tb = tmp_path / "tb"
    with ScalarWriter(tb, purge_step=0) as w:
        for step in (0, 80, 160):
            w.add_scalars(step, {"eval/success": step / 160, "train/success": None})
    # A resume from step 80: a second file; its purge drops the first file's 160.
    with ScalarWriter(tb, purge_step=81) as w:
        w.add_scalars(160, {"eval/success": 0.25, "train/success": 0.5})
    assert len(list(tb.iterdir())) == 2  # appended, not clobbered
    assert read_scalars(tb) == {
        "eval/success": [(0, 0.0), (80, 0.5), (160, 0.25)],
        "train/success": [(160, 0.5)],
    }
    # A fresh run into the folder (purge at 0) shows only its own points.
    with ScalarWriter(tb, purge_step=0) as w:
        w.add_scalars(0, {"eval/success": 1.0})
    assert read_scalars(tb) == {"eval/success": [(0, 1.0)]}


def test_the_board_logs_a_metrics_record_under_its_tags(tmp_path: Path) -> None:
    record = {
        "env_steps": 80, "grad_steps": 12, "success": 0.5, "eval_episodes": 2,
        "prior_success": 0.25, "train_success": None, "train_episodes": 0, "wall_s": 9.5,
        "policy_version": 3, "learner": {"actor/filter_rate": 0.125, "q/mean": -0.5},
    }  # fmt: skip
    board = ft._Board(tmp_path / "tb", purge_step=0)
    board.prior(0.25, 2)
    board.record(json.loads(json.dumps(record)))
    board.close()
    got = read_scalars(tmp_path / "tb")
    assert got == {
        "eval/episodes": [(0, 2.0), (80, 2.0)],
        "eval/prior_success": [(0, 0.25), (80, 0.25)],
        "eval/success": [(0, 0.25), (80, 0.5)],
        "learner/actor/filter_rate": [(80, 0.125)],
        "learner/q/mean": [(80, -0.5)],
        "progress/grad_steps": [(80, 12.0)],
        "progress/policy_version": [(80, 3.0)],
        "progress/wall_s": [(80, 9.5)],
        "train/episodes": [(80, 0.0)],  # train/success is None: left out
    }
    assert set(ft.TB_TAGS) - {"train/success"} <= set(got)


def test_a_missing_writer_fails_first_naming_the_flag(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import importlib.util

    from dice_rl.cli import main

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n == "tensorboard" else real(n, *a)
    )
    out = tmp_path / "run"
    assert main(["finetune", "--task", "robosuite/lift", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "tensorboard is not installed" in err and "--no-tensorboard" in err, err
    assert "pip install 'dice-rl[data]'" in err and not out.exists()
    assert tasks.INSTALL["imageio_ffmpeg"] == "pip install 'dice-rl[data]'"


def test_docstring_examples_run() -> None:
    import dice_rl.tb

    result = doctest.testmod(dice_rl.tb, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0 and result.attempted > 0
