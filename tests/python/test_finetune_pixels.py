"""`dice-rl finetune --obs pixels` on robosuite Lift end to end, then `--resume` (issue #17).

The real CLI (`python -m dice_rl.cli finetune`) against the real server, with tiny budgets:
2 clean scripted-expert demos with their images, 30 pretraining steps of a ResNet of base
width 8, 2 pixel envs rendered without shadows and reflections (`--no-render-effects`), 80
+ 80 env steps, evaluations of 2 episodes. Every Lift episode of the untrained prior runs
to the 150-step time limit, so each evaluation is 300 rendered env steps: the run takes
about 2.4 min on one busy core and the resume about 1.3 min. The plumbing is checked
(cameras in the config, demos with images that are the env's observations, exact env-step
accounting against the server's counters, videos, resume), not learning. Evaluation and
prior selection on pixel envs are checked on their own with a 6-step time limit: each act
carries the images of exactly the state it acts on.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomllib

import dice_rl
from dice_rl import finetune as ft
from dice_rl import tasks
from dice_rl.cli import build_parser, main
from dice_rl.client import format_overrides
from dice_rl.envs.robosuite import PIXEL_CAMERAS, PROPRIO_KEYS

from conftest import CHILD_ENV, RECORD_FIELDS, decode_mp4, dice_binary, start_server

CAMERAS = ["agentview_image", "robot0_eye_in_hand_image"]
SIZE, PROPRIO_DIM = 96, 9
SHORT = 6  # time limit of the envs of the evaluation tests: 2 act calls an episode (h = 4)


def finetune(out: Path, env_steps: int, *extra: str) -> list[str]:
    return [
        "finetune", "--task", "robosuite/lift", "--out", str(out), "--seed", "0",
        "--demo-episodes", "2", "--demo-noise", "0", "--num-envs", "2",
        "--env-steps", str(env_steps), "--eval-every", "80", "--eval-episodes", "2",
        "--select-prior-episodes", "0",
        "-s", "pretrain.steps=30", "-s", "vision.width=8", "-s", "learner.batch_size=32",
        "-s", "learner.learning_starts=50", "--server-threads", "1", "--quiet", *extra,
    ]  # fmt: skip


def cli(argv: list[str]) -> dict[str, Any]:
    """`python -m dice_rl.cli ARGV` to completion; its one stdout line, the summary."""
    env = {**CHILD_ENV, "DICE_BIN": str(dice_binary())}
    cmd = [sys.executable, "-m", "dice_rl.cli", *argv]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, f"exit status {proc.returncode}:\n{proc.stderr[-4000:]}"
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1, lines  # stdout is the summary line only
    return json.loads(lines[0])


def records(out: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def counters_of(out: Path, checkpoint: str) -> tuple[Any, dict[str, tuple[int, ...]]]:
    """The server's counters and the cameras of a run's checkpoint, loaded anew."""
    with start_server(out / "server") as server:
        agent = dice_rl.Agent.create(server.address, checkpoint=checkpoint)
        try:
            return agent.describe().counters, agent.cameras
        finally:
            agent.close()


@dataclass
class Run:
    out: Path
    summary: dict[str, Any]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """A fresh pixel run to 80 env steps (one evaluation after the prior's), with videos."""
    out = tmp_path_factory.mktemp("pixels") / "run"
    argv = finetune(out, 80, "--obs", "pixels", "--no-render-effects", "--video", "1",
                    "--video-size", "64")  # fmt: skip
    return Run(out, cli(argv))


@dataclass
class Envs:
    """Lift pixel envs with a 6-step time limit: a 1-env vector env and a replay env, both
    rendered like the run (`render_effects=False`)."""

    vector: Any
    replay: Any


@pytest.fixture(scope="module")
def short_envs() -> Iterator[Envs]:
    kwargs = {"obs": "pixels", "horizon": SHORT, "render_effects": False}
    vector = ft._make_envs("robosuite/lift", 1, False, **kwargs)
    replay = None
    try:
        replay = ft._quiet_env("robosuite/lift", **kwargs)
        yield Envs(vector, replay)
    finally:
        vector.close()
        if replay is not None:
            replay.close()


class ActLog:
    """Forwards to a real agent, keeping the obs and images of every act call (copies)."""

    def __init__(self, agent: dice_rl.Agent) -> None:
        self.agent = agent
        self.calls: list[tuple[np.ndarray, dict[str, np.ndarray]]] = []

    def act(self, obs: Any, **kwargs: Any) -> Any:
        images = {c: np.array(a) for c, a in (kwargs.get("images") or {}).items()}
        self.calls.append((np.array(obs), images))
        return self.agent.act(obs, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.agent, name)


def test_the_pixel_task_defaults_are_the_adapters() -> None:
    spec = tasks.pixel_obs("robosuite/square")
    assert list(spec.cameras) == [f"{c}_image" for c in PIXEL_CAMERAS] == CAMERAS
    assert spec.hdf5_obs_keys == PROPRIO_KEYS and spec.obs_key == "proprio"
    assert spec.env_kwargs == {"obs": "pixels"}
    with pytest.raises(ValueError, match=r"--obs pixels: no camera observations for gym/Cart"):
        tasks.pixel_obs("gym/CartPole-v1")
    assert build_parser().parse_args(["finetune", "--task", "robosuite/can"]).obs is None


def test_pixel_overrides_go_after_the_cpu_ones_and_before_set() -> None:
    args = build_parser().parse_args(
        ["finetune", "--task", "robosuite/can", "--obs", "pixels", "-s", "vision.width=8"]
    )
    vision = {"task.obs_dim": 9, "vision.cameras": CAMERAS, "vision.image_size": 96,
              "vision.channels": 3}  # fmt: skip
    got = ft._overrides(args, 23, 7, vision)
    cpu, pixel = format_overrides(ft.CPU_OVERRIDES), format_overrides(ft.PIXEL_OVERRIDES)
    small = format_overrides(ft.PIXEL_CPU_OVERRIDES)
    assert got[: len(cpu) + len(pixel) + len(small)] == cpu + pixel + small
    assert "pretrain.batch_size=64" in pixel and small == ["vision.width=16"]
    assert 'vision.cameras=["agentview_image", "robot0_eye_in_hand_image"]' in got
    assert "task.obs_dim=9" in got and "task.obs_dim=23" not in got
    assert got[-1] == "vision.width=8"  # -s wins
    # The paper's networks: the pixel batch, not the CPU encoder; state runs get neither.
    paper = ft._overrides(build_parser().parse_args(
        ["finetune", "--task", "robosuite/can", "--size", "none"]), 23, 7, vision)  # fmt: skip
    assert "pretrain.batch_size=64" in paper and not any("vision.width" in o for o in paper)
    state = ft._overrides(build_parser().parse_args(["finetune", "--task", "robosuite/can"]), 23, 7)
    assert not any(o.startswith(("vision.", "pretrain.batch_size")) for o in state)
    assert "task.obs_dim=23" in state


def test_pixels_are_refused_where_they_cannot_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    base = ["finetune", "--out", str(out), "--obs", "pixels"]
    assert main([*base, "--task", "gym/CartPole-v1"]) == 2
    err = capsys.readouterr().err
    assert "--obs pixels: no camera observations for gym/CartPole-v1" in err, err
    assert "robosuite/*" in err
    assert main([*base, "--task", "robosuite/lift", "--prior", str(tmp_path)]) == 2
    assert "--prior: not with --obs pixels" in capsys.readouterr().err
    assert main([*base[:-2], "--task", "robosuite/lift", "--no-render-effects"]) == 2
    assert "--no-render-effects: only with --obs pixels" in capsys.readouterr().err
    assert not out.exists(), "nothing is created before the options are known"
    # A demo file without images: refused before any server or training env.
    rng = np.random.default_rng(0)
    plain = tmp_path / "plain.pb"
    dice_rl.save_episodes(plain, [dice_rl.Episode(rng.normal(size=(4, 9)), np.zeros((3, 7)),
                                                  [0.0, 0.0, 1.0])])  # fmt: skip
    argv = [*base, "--task", "robosuite/lift", "--demos", str(plain), "--no-tensorboard"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"--demos {plain}: episode 0 has no images of {CAMERAS}" in err, err
    assert not (out / "server").exists() and not (out / "state.json").exists()


def test_a_pixel_run_records_its_cameras_and_every_env_step(run: Run) -> None:
    out, summary = run.out, run.summary
    assert summary["env_steps"] == 80 and summary["out"] == str(out)
    first = records(out)
    assert [r["env_steps"] for r in first] == [80]
    assert set(first[0]) >= RECORD_FIELDS and first[0]["eval_episodes"] == 2
    assert (first[0]["preset"], first[0]["demos"], first[0]["demo_noise"]) == (
        "lift+cpu-small", 2, 0.0,
    )  # fmt: skip
    # The agent's config: the task's cameras and their image shape, the proprio as obs,
    # the pixel batch, the -s encoder width over the CPU one.
    text = (out / "config.toml").read_text()
    config = tomllib.loads(text)
    assert config["vision"]["cameras"] == CAMERAS
    assert (config["vision"]["image_size"], config["vision"]["channels"]) == (SIZE, 3)
    assert config["vision"]["width"] == 8 and config["task"]["obs_dim"] == PROPRIO_DIM
    assert config["pretrain"]["batch_size"] == 64 and config["finetune"]["num_envs"] == 2
    assert first[0]["config_hash"] == ft.config_hash(text)
    log = (out / "log.txt").read_text()
    assert "vision.width=16" in log and log.index("vision.width=16") < log.index("vision.width=8")
    state = json.loads((out / "state.json").read_text())
    assert (state["obs"], state["env_steps"], state["checkpoint"]) == (
        "pixels", 80, summary["checkpoint"],
    )  # fmt: skip
    assert state["render_effects"] is False
    assert first[0]["prior_success"] == state["prior_success"]
    # The demos: the proprio and both cameras' images of each step.
    demos = dice_rl.load_episodes(out / "demos.pb")
    assert len(demos) == 2 and all(d.terminated for d in demos)
    for d in demos:
        assert d.obs.shape == (len(d) + 1, PROPRIO_DIM) and sorted(d.images) == CAMERAS
        for cam in CAMERAS:
            assert d.images[cam].dtype == np.uint8
            assert d.images[cam].shape == (len(d) + 1, SIZE, SIZE, 3)
    # The server counted exactly the run's env steps, and the checkpoint has the cameras.
    counters, cameras = counters_of(out, summary["checkpoint"])
    assert counters.env_steps == first[0]["env_steps"] == 80
    assert counters.grad_steps == first[0]["grad_steps"] == summary["grad_steps"]
    assert cameras == {c: (SIZE, SIZE, 3) for c in CAMERAS}
    # --video 1: the evaluated episodes replayed in the state env are the same episodes.
    videos = sorted((out / "videos").iterdir())
    assert [v.name.rsplit("-", 1)[0] for v in videos] == ["eval-00000000-ep0", "eval-00000080-ep0"]
    assert "does not replay" not in log
    frames, fps = decode_mp4(videos[-1], 64, 64)
    assert fps == 20 and 1 < len(frames) <= 151  # the reset's frame and one per step
    if videos[-1].name.endswith("-failure.mp4"):
        assert len(frames) == 151  # to the 150-step time limit


def test_evaluation_and_prior_selection_send_the_images_of_each_state(
    run: Run, server: dice_rl.Server, short_envs: Envs, tmp_path: Path
) -> None:
    demos = dice_rl.load_episodes(run.out / "demos.pb")
    # The demos are the pixel env's observations, without render effects (an env with
    # them draws other agentview images, tests/python/test_pixels.py): demo 0 was seeded 0.
    first, _ = short_envs.replay.reset(seed=0)
    np.testing.assert_array_equal(demos[0].obs[0], first["proprio"])
    for cam in CAMERAS:
        np.testing.assert_array_equal(demos[0].images[cam][0], first[cam])
    overrides = {
        "seed": 3, "task.obs_dim": PROPRIO_DIM, "task.act_dim": 7, "vision.cameras": CAMERAS,
        "vision.width": 8, "vision.keypoints": 8, "pretrain.steps": 20,
        "pretrain.checkpoint_every": 10, "pretrain.batch_size": 16, "act.k": 4,
    }  # fmt: skip
    agent = dice_rl.Agent.create(server.address, "builtin", overrides)
    try:
        agent.upload_demos(demos)
        assert agent.pretrain(progress=False).checkpoint_steps == (10, 20)
        logged = ActLog(agent)
        log = ft._Log(tmp_path / "log.txt", quiet=True)
        as_agent: Any = logged
        picked = ft.select_prior(as_agent, short_envs.vector, (10, 20), 1, log)
        assert [p["step"] for p in picked] == [10, 20]
        assert sum(p["chosen"] for p in picked) == 1
        assert len(logged.calls) == 4  # 2 checkpoints x 1 episode x 2 chunks
        assert all(sorted(images) == CAMERAS for _, images in logged.calls)

        # Two episodes on one env: act calls 0-1 are episode 0's, 2-3 episode 1's (reset
        # by the evaluation's seeded reset_mask). Each carries its state's images.
        logged.calls.clear()
        outcomes, actions = ft.evaluate_recorded(as_agent, short_envs.vector, "best_of_n", 2, 2)
        assert outcomes.tolist() == [0, 0] and [len(a) for a in actions] == [SHORT, SHORT]
        assert len(logged.calls) == 4
        for i, episode in enumerate(actions):
            obs, _ = short_envs.replay.reset(seed=ft.EVAL_SEED + i)
            for t, action in enumerate(episode):
                if t % 4 == 0:
                    sent, images = logged.calls[2 * i + t // 4]
                    np.testing.assert_array_equal(sent, obs["proprio"][None])
                    for cam in CAMERAS:
                        assert images[cam].shape == (1, SIZE, SIZE, 3)
                        np.testing.assert_array_equal(images[cam][0], obs[cam], f"{i} {t} {cam}")
                obs, *_ = short_envs.replay.step(action)
        # Episode 1 starts elsewhere than episode 0: the images followed the reset.
        assert not np.array_equal(logged.calls[0][1][CAMERAS[0]], logged.calls[2][1][CAMERAS[0]])
        # A flat env for an agent with cameras is refused, naming them.
        flat = ft._make_envs("robosuite/lift", 1, False, horizon=SHORT)
        try:
            with pytest.raises(ValueError, match=r"the agent has cameras \['agentview_image'"):
                ft.evaluate_episodes(agent, flat, "prior_only", 1)
        finally:
            flat.close()
    finally:
        agent.delete()
        agent.close()


def test_resume_continues_a_pixel_run(run: Run, capsys: pytest.CaptureFixture[str]) -> None:
    out, summary = run.out, run.summary
    before = records(out)
    # The observations are the run's: another --obs is refused before anything starts.
    assert main(finetune(out, 160, "--resume", "--obs", "state")) == 2
    assert f"--resume: {out} holds a run with --obs pixels, not state" in capsys.readouterr().err
    resumed = cli(finetune(out, 160, "--resume"))  # --obs from state.json
    assert resumed["env_steps"] == 160 and resumed["prior_success"] == summary["prior_success"]
    assert resumed["wall_s"] > summary["wall_s"]
    later = records(out)
    assert later[:1] == before and [r["env_steps"] for r in later] == [80, 160]
    assert [s["started_env_steps"] for s in later[-1]["segments"]] == [0, 80]
    assert later[-1]["config_hash"] == before[0]["config_hash"]
    log = (out / "log.txt").read_text()
    assert f"resumed {summary['checkpoint']} at 80 env steps" in log
    assert log.count("pretrained") == 1 and log.count("demos:") == 1  # nothing redone
    state = json.loads((out / "state.json").read_text())
    assert (state["obs"], state["render_effects"]) == ("pixels", False)  # kept by --resume
    counters, cameras = counters_of(out, resumed["checkpoint"])
    assert counters.env_steps == 160 and counters.grad_steps == resumed["grad_steps"]
    assert counters.grad_steps > later[0]["grad_steps"]
    assert list(cameras) == CAMERAS
    assert os.path.isdir(out / "server" / "checkpoints" / resumed["checkpoint"])
