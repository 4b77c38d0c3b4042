"""`dice-rl finetune` end to end on robosuite/lift through the real server, then `--resume`.

Tiny budgets (3 clean demos, 30 pretrain steps, 2 envs, 160 + 80 env steps): this checks
the plumbing (preset, resolved config, metrics, checkpoints, curve, TensorBoard files,
`--video`, summary, resume), not learning.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dice_rl import finetune as ft
from dice_rl import tasks
from dice_rl.cli import build_parser, main
from dice_rl.client import Agent, format_overrides
from dice_rl.demos import Episode, save_episodes
from dice_rl.evaluation import paired
from dice_rl.tb import read_scalars

from conftest import RECORD_FIELDS, REPO, decode_mp4, dice_binary, start_server

SUMMARY = {"task", "prior_success", "finetuned_success", "env_steps", "grad_steps", "wall_s"}


def finetune(out: Path, env_steps: int, *extra: str) -> list[str]:
    return [
        "finetune", "--task", "robosuite/lift", "--out", str(out), "--seed", "0",
        "--demo-episodes", "3", "--demo-noise", "0", "--num-envs", "2",
        "--env-steps", str(env_steps), "--eval-every", "80", "--eval-episodes", "2",
        "--final-eval-episodes", "3",
        "-s", "pretrain.steps=30", "-s", "learner.batch_size=32",
        "-s", "learner.learning_starts=50", "--server-threads", "1", "--quiet", *extra,
    ]  # fmt: skip


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> dict:
    assert main(argv) == 0, capsys.readouterr().err[-4000:]
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1, lines  # stdout is the summary line only
    return json.loads(lines[0])


def records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_parser_defaults() -> None:
    args = build_parser().parse_args(["finetune", "--task", "robosuite/can"])
    assert (args.preset, args.size, args.num_envs, args.out, args.resume) == (
        None, "cpu-small", 4, None, False,
    )  # fmt: skip
    assert (args.eval_episodes, args.eval_every, args.env_steps) == (100, 5000, 20000)
    assert args.final_eval_episodes is None  # = --eval-episodes
    # The prior: the checkpoint of lowest validation loss (measured on Lift), no rollouts.
    assert args.select_prior_episodes == 0 and ft.CPU_OVERRIDES["pretrain.select"] == "best_val"
    assert (args.video, args.video_size, args.no_tensorboard) == (0, 256, False)


def test_default_preset_per_task() -> None:
    assert [tasks.default_preset(f"robosuite/{n}") for n in ("lift", "can", "square")] == [
        "lift", "can", "square",
    ]  # fmt: skip
    assert tasks.default_preset("metaworld/pick-place-v3") == "pick-place"
    assert tasks.default_preset("metaworld/assembly-v3") == "default"
    assert tasks.default_preset("gym/CartPole-v1") == "default"
    with pytest.raises(ValueError, match="task"):
        tasks.default_preset("lift")


def test_a_misspelt_task_fails_first_naming_the_flag_and_the_close_match(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    assert main(["finetune", "--task", "robosuite/lfit", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--task: unknown robosuite task 'lfit'" in err and "'robosuite/lift'" in err
    assert not out.exists(), "nothing is created before the task is known"


def test_bad_inputs_leave_no_output_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    task = ["finetune", "--task", "dm_control/reacher-easy", "--quiet"]
    out = tmp_path / "run"
    assert main([*task, "--out", str(out), "--resume"]) == 2
    assert "state.json not found" in capsys.readouterr().err and not out.exists()
    assert main([*task, "--out", str(out), "--demos", str(tmp_path / "none.pb")]) == 2
    assert "no such file" in capsys.readouterr().err and not out.exists()
    # Demos of the wrong sizes (reacher: 6 obs values, 2 actions) are refused before any
    # server starts, naming the file, the field and both sizes.
    rng = np.random.default_rng(0)
    wrong = tmp_path / "wrong.pb"
    save_episodes(wrong, [Episode(rng.normal(size=(9, 6)), rng.normal(size=(8, 7)), np.zeros(8))])
    assert main([*task, "--out", str(out), "--demos", str(wrong)]) == 2
    err = capsys.readouterr().err
    assert f"--demos {wrong}: episode 0 has 7-value actions, expected the 2" in err, err
    assert not out.exists()
    # An existing folder is left as it was found.
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main([*task, "--out", str(out), "--demos", str(wrong)]) == 2
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_preset_is_the_tasks_with_the_size_overlay_and_cpu_overrides_go_first() -> None:
    def parse(*argv: str):
        return build_parser().parse_args(["finetune", "--task", "robosuite/can", *argv])

    args = parse("-s", "learner.batch_size=64", "--pretrain-steps", "7")
    assert ft.preset_of(args) == "can+cpu-small"
    overrides = ft._overrides(args, 23, 7)
    cpu = format_overrides(ft.CPU_OVERRIDES)
    assert overrides[: len(cpu)] == cpu
    assert "task.obs_dim=23" in overrides and "task.act_dim=7" in overrides
    assert 'task.name="robosuite/can"' in overrides  # tasks without a preset are named too
    assert overrides[-2:] == ["learner.batch_size=64", "pretrain.steps=7"]  # -s wins
    assert "act.warmup_vector_steps=62" in overrides and "learner.ratio_steps=10000" in cpu

    paper = parse("--size", "none", "--preset", "square")
    assert ft.preset_of(paper) == "square"
    assert not set(ft.CPU_OVERRIDES) & {o.split("=")[0] for o in ft._overrides(paper, 23, 7)}
    assert ft.preset_of(parse("--size", "cpu-small", "--preset", "lift")) == "lift+cpu-small"


def test_train_success_counts_the_episodes_started_in_the_window() -> None:
    def ep(start: int, success: bool) -> dict:
        return {"start_env_steps": start, "success": success}

    # Ended in the window: one that started before it (a long failure) and two inside.
    ended = [ep(90, False), ep(100, True), ep(140, False)]
    assert ft.train_window(ended, 100) == (0.5, 2)
    assert ft.train_window(ended, 150) == (None, 0)
    assert ft.train_window(ended, 0) == (pytest.approx(1 / 3), 3)


def test_run_state_writes_the_keys_of_state_json_old_and_new() -> None:
    fresh = ft.RunState(
        task="robosuite/lift", seed=0, eval_episodes=2, final_eval_episodes=3,
        prior_success=0.5, prior_success_final=0.25, demos=3, demo_noise=None,
        segments=[{"started_env_steps": 0, "wall_s": 1.5}], prior_checkpoints=[],
        prior_step=30, checkpoint="c", checkpoint_path="/c", wall_s=1.5,
    )  # fmt: skip
    written = fresh.to_json()
    assert list(written) == list(ft._STATE_KEYS) and written["demo_noise"] is None
    again = ft.RunState.from_json(json.loads(json.dumps(written)))
    assert again == fresh and json.dumps(again.to_json()) == json.dumps(written)

    # A file from before segments, presets, final evaluations and prior selection: read
    # with defaults for what it lacks, its unknown keys kept.
    old = {
        "task": "robosuite/lift", "seed": 1, "eval_episodes": 2, "prior_success": 0.5,
        "env_steps": 80, "grad_steps": 5, "finetuned_success": 0.5, "checkpoint": "c0",
        "wall_s": 3.0, "extra_key": [1],
    }  # fmt: skip
    state = ft.RunState.from_json(old)
    assert state.segments == [{"started_env_steps": 0, "wall_s": 3.0}]
    assert (state.preset, state.final_eval_episodes, state.demos) == (None, None, None)
    state.config_hash, state.env_steps = "h", 160
    out = state.to_json()
    assert out["extra_key"] == [1] and set(out) == set(ft._STATE_KEYS) | {"extra_key"}
    assert ft.RunState.from_json(out) == state
    with pytest.raises(ValueError, match=r"state\.json: .*missing \['checkpoint'\]"):
        ft.RunState.from_json({k: v for k, v in old.items() if k != "checkpoint"})


def test_finetune_then_resume(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("DICE_BIN", str(dice_binary()))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out = tmp_path / "run"

    # With videos of each evaluation's first episode (small frames: quicker).
    summary = run_cli(finetune(out, 160, "--video", "1", "--video-size", "64"), capsys)
    assert SUMMARY | {"out", "checkpoint"} <= set(summary)
    assert summary["env_steps"] == 160 and summary["out"] == str(out)
    first = records(out)
    assert [r["env_steps"] for r in first] == [80, 160]
    assert all(set(r) >= RECORD_FIELDS for r in first)
    assert [r["eval_episodes"] for r in first] == [2, 3]  # --final-eval-episodes at the end
    config = (out / "config.toml").read_text()
    config_hash = hashlib.sha256(config.encode()).hexdigest()[:12]
    assert "[pretrain]" in config and config_hash in (out / "log.txt").read_text()
    for r in first:
        assert (r["preset"], r["config_hash"]) == ("lift+cpu-small", config_hash)
        assert (r["demos"], r["demo_noise"]) == (3, 0.0)
        assert (r["train_success"] is None) == (r["train_episodes"] == 0)
        assert len(r["segments"]) == 1 and r["segments"][0]["started_env_steps"] == 0
        assert r["segment_wall_s"] == r["segments"][-1]["wall_s"] == r["wall_s"]
        # The learner's recent means, once it has taken gradient steps.
        if r["grad_steps"] > 0:
            assert 0.0 <= r["learner"]["actor/filter_rate"] <= 1.0, r["learner"]
            assert r["learner"]["actor/residual_rms"] >= 0.0, r["learner"]
    assert any(r["grad_steps"] > 0 for r in first)
    state = json.loads((out / "state.json").read_text())
    # Every point compares with the prior on its own episodes: 2, and 3 at the last.
    assert first[0]["prior_success"] == state["prior_success"]
    assert first[-1]["prior_success"] == state["prior_success_final"] == summary["prior_success"]
    assert first[-1]["success"] == summary["finetuned_success"]
    assert first[-1]["grad_steps"] == summary["grad_steps"] > 0
    assert summary["checkpoint"] == first[-1]["checkpoint"]
    assert (out / "server" / "checkpoints" / summary["checkpoint"]).is_dir()
    png = (out / "curve.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000
    assert (state["checkpoint"], state["env_steps"]) == (summary["checkpoint"], 160)
    assert (state["preset"], state["config_hash"]) == ("lift+cpu-small", config_hash)
    assert "pretrained 30 steps" in (out / "log.txt").read_text()
    # Per-episode outcomes: every evaluation's, the prior's on the longer one's episodes,
    # and the summary's paired comparison of the last with the prior.
    for r in first:
        assert len(r["outcomes"]) == r["eval_episodes"] and set(r["outcomes"]) <= {0, 1}
        assert sum(r["outcomes"]) / r["eval_episodes"] == pytest.approx(r["success"])
    assert (
        len(state["prior_outcomes"]) == 3 and state["finetuned_outcomes"] == first[-1]["outcomes"]
    )
    assert sum(state["prior_outcomes"][:2]) / 2 == pytest.approx(state["prior_success"])
    vs = paired(state["prior_outcomes"], first[-1]["outcomes"])
    assert (summary["won_vs_prior"], summary["lost_vs_prior"]) == (vs.won, vs.lost)
    assert summary["sign_test_p"] == vs.p
    assert f"{vs.won} won, {vs.lost} lost" in (out / "log.txt").read_text()
    table = subprocess.run(
        [sys.executable, str(REPO / "bench" / "paired.py"), "--b", str(out), str(out),
         "--out", str(tmp_path / "paired.json")],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    rows = json.loads((tmp_path / "paired.json").read_text())
    assert [(r["won"], r["lost"], r["env_steps"]) for r in rows["rows"]] == [
        (vs.won, vs.lost, 160)
    ] * 2
    assert rows["pooled"]["won"] == 2 * vs.won and "| pooled |" in table

    # --video 1: the first episode of the prior's evaluation and of each later one.
    videos = sorted((out / "videos").iterdir())
    assert [v.name.rsplit("-", 1)[0] for v in videos] == [
        "eval-00000000-ep0", "eval-00000080-ep0", "eval-00000160-ep0",
    ]  # fmt: skip
    assert all(v.name.endswith(("-success.mp4", "-failure.mp4")) for v in videos)
    assert "does not replay" not in (out / "log.txt").read_text()  # each video is its episode
    frames, fps = decode_mp4(videos[-1], 64, 64)
    assert len(frames) > 0 and fps == 20
    # TensorBoard: the records (and the prior at step 0) keyed by env steps.
    tb = read_scalars(out / "tb")
    assert tb["eval/success"] == [
        (0, state["prior_success"]), (80, first[0]["success"]), (160, first[1]["success"]),
    ]  # fmt: skip
    assert tb["progress/grad_steps"] == [(r["env_steps"], r["grad_steps"]) for r in first]
    assert [s for s, _ in tb["eval/prior_success"]] == [0, 80, 160]
    learner = first[-1]["learner"]
    assert learner and {f"learner/{k}" for k in learner} <= set(tb)
    assert tb["learner/actor/filter_rate"][-1] == (160, pytest.approx(learner["actor/filter_rate"]))

    # The same policy on the same seeds without recording: the same success (the video run
    # changed no evaluated episode). The last checkpoint is the policy evaluated at 160.
    server = start_server(out / "server")
    agent = Agent.create(server.address, checkpoint=summary["checkpoint"])
    envs = ft._make_envs("robosuite/lift", 2, asynchronous=True)
    try:
        again = ft.evaluate(agent, envs, "best_of_n", first[-1]["eval_episodes"])
    finally:
        envs.close()
        agent.close()
        server.close()
    assert again == first[-1]["success"]

    # A second run into the same dir without --resume is refused.
    assert main(finetune(out, 160)) == 2
    assert "--resume" in capsys.readouterr().err

    resumed = run_cli(finetune(out, 240, "--resume"), capsys)
    assert resumed["env_steps"] == 240
    assert resumed["prior_success"] == summary["prior_success"]
    assert resumed["grad_steps"] >= summary["grad_steps"]
    assert resumed["wall_s"] > summary["wall_s"]
    later = records(out)
    assert later[:2] == first
    assert [r["env_steps"] for r in later] == [80, 160, 240]
    assert later[-1]["eval_episodes"] == 3 and later[-1]["config_hash"] == config_hash
    segments = later[-1]["segments"]
    assert [s["started_env_steps"] for s in segments] == [0, 160]
    assert segments[0] == first[-1]["segments"][0]
    assert later[-1]["segment_wall_s"] == segments[1]["wall_s"] > 0
    assert later[-1]["wall_s"] == pytest.approx(sum(s["wall_s"] for s in segments), abs=0.01)
    assert [r["prior_success"] for r in later[1:]] == [state["prior_success_final"]] * 2
    log = (out / "log.txt").read_text()
    assert log.count("pretrained") == 1 and log.count("demos:") == 1  # nothing redone
    assert f"resumed {summary['checkpoint']} at 160 env steps" in log
    assert (out / "server" / "checkpoints" / resumed["checkpoint"]).is_dir()
    # A second event file, appended to the first: the earlier points stay.
    assert len(list((out / "tb").iterdir())) == 2
    tb = read_scalars(out / "tb")
    assert [s for s, _ in tb["eval/success"]] == [0, 80, 160, 240]
    assert tb["eval/success"][-1] == (240, later[-1]["success"])
    assert len(list((out / "videos").iterdir())) == 3  # no --video this time


def processes_mentioning(text: str) -> list[int]:
    """Pids whose command line contains `text`."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and text in (proc / "cmdline").read_bytes().decode():
                pids.append(int(proc.name))
        except OSError:
            continue
    return pids


def test_sigterm_stops_the_local_server(tmp_path: Path) -> None:
    out = tmp_path / "run"
    env = {**os.environ, "DICE_BIN": str(dice_binary()), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "dice_rl.cli", *finetune(out, 100_000)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 240
        log = out / "log.txt"
        while not (log.is_file() and "prior success" in log.read_text()):
            assert proc.poll() is None, proc.communicate()[1][-4000:]
            assert time.monotonic() < deadline, "finetune never got past the prior evaluation"
            time.sleep(0.5)
        assert processes_mentioning(str(out / "server")), "no local server found"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 128 + signal.SIGTERM
    finally:
        if proc.poll() is None:
            proc.kill()
    time.sleep(1)
    assert processes_mentioning(str(out / "server")) == []


def test_a_missing_optional_package_fails_first_with_its_install_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import importlib.util

    real = importlib.util.find_spec

    def without_matplotlib(name: str, *args: object) -> object:
        return None if name == "matplotlib" else real(name, *args)

    monkeypatch.setattr(importlib.util, "find_spec", without_matplotlib)
    out = tmp_path / "run"
    assert main(["finetune", "--task", "robosuite/lift", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "dice-rl: error: matplotlib is not installed; install it with: pip install 'dice-rl[data]'"
    )
    assert not out.exists()
    with pytest.raises(ModuleNotFoundError, match=r"pip install --no-deps metaworld==3\.1\.1"):
        monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None)
        tasks.require_packages("metaworld")


def test_the_python_entry_points_name_the_install_line_of_a_missing_simulator(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # gym.make of a registered id, make_env and make_expert, as well as the CLI: metaworld
    # is no extra (it goes in with --no-deps), so its line is the one to copy.
    import gymnasium as gym

    monkeypatch.setitem(sys.modules, "metaworld", None)  # find_spec: not installed
    line = re.escape(tasks.INSTALL["metaworld"])
    assert tasks.INSTALL["metaworld"].endswith("pip install --no-deps metaworld==3.1.1")
    for make in (
        lambda: gym.make("dice_rl/metaworld-pick-place-v3"),
        lambda: tasks.make_env("metaworld/pick-place-v3"),
        lambda: tasks.make_expert("metaworld/pick-place-v3"),
    ):
        with pytest.raises(ModuleNotFoundError, match=line):
            make()
