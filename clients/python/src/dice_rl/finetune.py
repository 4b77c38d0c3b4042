"""`dice-rl finetune`: pretrain a prior on demos, finetune it online, evaluate, plot.

Flow: demos (a file, or generated with the task's scripted expert, successes only) ->
a local `dice serve` (or `--server`) -> an agent with the env's dims -> upload ->
pretrain -> the prior's success on fixed seeds -> background training on, then until
`--env-steps`: `VectorRunner` steps on a subprocess vector env up to the next evaluation
point; training paused, the policy (best-of-N) evaluated on the same seeds as the prior
(`--final-eval-episodes` at the last point, `--eval-episodes` elsewhere), a record appended
to `OUT/metrics.jsonl`, a checkpoint saved, `OUT/state.json` and `OUT/curve.png`
rewritten. The last line on stdout is one JSON summary; every evaluation's per-episode
outcomes are kept (`outcomes` in each record, `prior_outcomes` in `state.json`), so the
summary gives the last evaluation's episodes won and lost against the prior on the same
episodes with an exact sign test, and two runs compare episode by episode
(`bench/paired.py`).

With `--ray auto|local|ADDRESS`, the training envs are `--workers` Ray actors of one env
each (`dice_rl.ray.WorkerPool`, pushing to the same server) instead of the subprocess vector
env: up to each evaluation point they step and push in parallel, and a failed worker is
replaced without losing or double-counting a step; the driver evaluates as above, with the
workers idle. The server's address must be reachable from every Ray node (`--server`).

Config: the agent is created with preset `PRESET+SIZE`, applied left to right by the
server: `--preset` defaults to the task's (`tasks.default_preset`: `lift`, `can`,
`square`, `pick-place`, else `default`), `--size` to the `cpu-small` overlay (small
networks; `--size none` keeps the preset's paper-size networks). With `--size cpu-small`,
`CPU_OVERRIDES` (what 2 CPU cores force for a 20k-env-step run) go before the `-s`
overrides, which win. The resolved config is written to `OUT/config.toml` and logged; its
`config_hash` (sha256, 12 hex digits) goes into `state.json` and every record.

Files under OUT: `metrics.jsonl` (one record per evaluation: env_steps, grad_steps,
success, eval_episodes, prior_success (on the same episodes), train_success,
train_episodes, wall_s, segment_wall_s, segments, policy_version, checkpoint, demos,
demo_noise, preset, config_hash, and learner: the means over the last 100 gradient steps
of the learner's losses and diagnostics, e.g. `actor/filter_rate`, `actor/residual_rms`,
`q/mean`), `state.json` (what `--resume` needs, and `segments`: the env steps each
invocation started at and its wall seconds), `config.toml`, `curve.png`, `demos.pb`,
`log.txt`, `server/` (the local server's data dir; checkpoints under
`server/checkpoints/`), `server.log`, `tb/` (TensorBoard event files, one per invocation,
unless `--no-tensorboard`: `tensorboard --logdir OUT/tb`) and, with `--video N`, `videos/`.

TensorBoard scalars, keyed by env steps (`TB_TAGS`): `eval/success` (from the prior at
step 0), `eval/prior_success`, `eval/episodes`, `train/success`, `train/episodes`,
`progress/grad_steps`, `progress/policy_version`, `progress/wall_s`, and `learner/<key>`
for every learner diagnostic of the record (`learner/actor/filter_rate`, ...). Each
invocation's file starts with a purge at its first step (0 for a fresh run, the next one
on resume), so what a crashed or earlier run left there is not shown twice.

Videos (`--video N`): at every evaluation, the prior's included (env steps 0), the first N
evaluated episodes as `videos/eval-<env_steps, 8 digits>-ep<i>-<success|failure>.mp4` at
the env's control rate. The evaluation itself is untouched: its envs never render. The
actions each recorded episode executed are kept and replayed afterwards in one rendering
env (same seed, same actions: the same episode, checked against the evaluated outcome), in
the driver process with training paused.

Pixels (`--obs pixels`; robosuite/lift, can, square: `tasks.pixel_obs`): every env of the
run (the demos', the training and the evaluation envs) is the task's pixel env, with the
same settings, so they all see the same images: a `Dict` of uint8 `agentview_image` and
`robot0_eye_in_hand_image` (96 x 96 x 3, robosuite's renderer with its shadows and
reflections, or without both under `--no-render-effects`) and the 9-value `proprio`. The
agent is created with `task.obs_dim` = the proprio size and `vision.cameras`,
`vision.image_size` and `vision.channels` read from that space, then `PIXEL_OVERRIDES`
(with `--size cpu-small` also `PIXEL_CPU_OVERRIDES`: a ResNet-18 of base width 16), before
the `-s` overrides. Generated demos keep the scripted expert's images (the expert acts on
the state; the demo `obs` is the proprio); a `--demos` file must have them: a `.pb` with
every camera's images, or a robomimic `.hdf5` with the image keys (`dice-rl demos generate
--obs pixels`), read with the proprio keys. Training (`VectorRunner`), evaluation, prior
selection and `--ray` send every observation's images; the server encodes them with its
frozen encoder. `--video` replays the recorded actions in the task's state env with a
renderer: the same simulation, so the same episodes. `obs` and `render_effects` are kept in
`state.json` and `--resume` takes them from there. Not with `--prior` (an imported prior
takes flat observations). Rendering makes a simulator step about 20x dearer than with state
observations (Mesa's llvmpipe without a GPU: `bench/pixels_env.py`); on 2 busy cores an
online env step of the loop costs about 6x a state run's, an evaluation episode 12x and a
pretraining step 11x (`bench/finetune_pixels.py`).

Evaluation episode i starts from `reset(seed=1_000_000 + i)` and act call c of it
integrates the latents `dice_rl.evaluation.episode_noise(1_000_000 + i, c, K)`, so each
episode is a function of the weights alone, whatever the number of eval envs; envs take
the next episode as soon as theirs ends (`dice_rl.evaluation`).

`train_success` is the success rate of the training episodes that started in the window
since the previous evaluation and ended before this one (`train_episodes` of them); the
episodes still running at the evaluation are left out, a remaining bias toward short
episodes among the last ones each env started.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import json
import logging
import math
import os
import shutil
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from tqdm.auto import tqdm

from dice_rl import tasks
from dice_rl._proto.dice.v1 import agent_pb2
from dice_rl.client import ActMode, Agent, format_overrides
from dice_rl.credentials import Credentials
from dice_rl.demos import Episode, load_episodes, save_episodes
from dice_rl.evaluation import EVAL_SEED, evaluate_episodes, evaluate_recorded, paired
from dice_rl.expert_rollout import rollout, rollout_images
from dice_rl.gym import VectorRunner
from dice_rl.server import Server, launch_server
from dice_rl.success import is_success

__all__ = [
    "CPU_OVERRIDES",
    "DEMO_EPISODES",
    "DEMO_NOISE",
    "EVAL_SEED",
    "OBS_MODES",
    "PIXEL_CPU_OVERRIDES",
    "PIXEL_OVERRIDES",
    "SELECT_SEED",
    "TB_TAGS",
    "RunState",
    "add_arguments",
    "config_hash",
    "evaluate",
    "evaluate_episodes",
    "evaluate_recorded",
    "plot_curve",
    "preset_of",
    "run",
    "select_prior",
    "train_window",
    "vision_overrides",
]

DEMO_EPISODES = 25
"""Scripted-expert demos generated by default (`--demo-episodes`, `dice-rl demos generate`)."""
DEMO_NOISE = 0.3
"""Their default expert noise std (`--demo-noise`, `dice-rl demos generate --noise`): the
measured results of `dice-rl finetune` used it."""
SELECT_SEED = 2_000_000
"""Prior-selection episode i starts from seed SELECT_SEED + i (apart from the evaluation
seeds, so the reported prior success is not the maximum of the selection's estimates)."""
CPU_OVERRIDES: dict[str, Any] = {
    # A 3k-step prior at lr 1e-3 finetunes better than 15k steps at the default lr, and
    # of its checkpoints (every 1k steps) the one of lowest validation loss finetunes best:
    # on Lift at 3 seeds the 1k one (the lowest at all three) reached 0.880 at 20k env
    # steps against 0.830 from 3k, on the same demos and 300 episodes: 133 episodes won,
    # 88 lost, sign test p = 0.003 (bench/RESULTS.md).
    "pretrain.steps": 3000,
    "pretrain.select": "best_val",
    "pretrain.lr": 1e-3,
    "learner.batch_size": 128,
    "learner.k_actor": 8,
    "learner.k_target": 2,
    "learner.utd": 4,
    # The schedules scaled to a 20k-env-step budget (the presets' are sized for 160k+):
    # warm-ups of 2k and 1k env steps at 4 envs x h=4, the demo ratio's decay over half
    # the budget (Lift, 3 seeds on 300 episodes: 0.840 against 0.787 when it decays over
    # all 20k; 155 episodes won, 107 lost, bench/RESULTS.md).
    "learner.filter_warmup_vector_steps": 125,
    "act.warmup_vector_steps": 62,
    "learner.ratio_steps": 10000,
    # The residual starts at exactly the prior (measured on Lift seed 0 with the ratio
    # above: 0.57 -> 0.85 at 15k env steps, against 0.60 -> 0.78 without both).
    "actor.zero_init": True,
}
"""Applied before the `-s` overrides with `--size cpu-small` (what 2 CPU cores force)."""
OBS_MODES = ("state", "pixels")
"""`--obs`: the task's state vector, or its camera images and proprio (`tasks.pixel_obs`)."""
PIXEL_OVERRIDES: dict[str, Any] = {
    # The paper's pretraining batch of its pixel agents.
    "pretrain.batch_size": 64,
}
"""Applied with `--obs pixels` after `CPU_OVERRIDES`, before the `-s` overrides."""
PIXEL_CPU_OVERRIDES: dict[str, Any] = {
    # A ResNet-18 of base width 16 (1.4M parameters for two cameras): encoding a state
    # costs about 3.4 ms and a pretraining batch of 64 about 0.47 s on one busy core,
    # against 36 ms and 4.9 s at torchvision's width 64 (`dice bench vision`).
    "vision.width": 16,
}
"""Applied with `--obs pixels` and `--size cpu-small`, after `PIXEL_OVERRIDES`."""
TB_TAGS: dict[str, str] = {
    "eval/success": "success",
    "eval/prior_success": "prior_success",
    "eval/episodes": "eval_episodes",
    "train/success": "train_success",
    "train/episodes": "train_episodes",
    "progress/grad_steps": "grad_steps",
    "progress/policy_version": "policy_version",
    "progress/wall_s": "wall_s",
}
"""TensorBoard tag -> the `metrics.jsonl` field it plots (plus `learner/<key>` per learner
diagnostic), at step `env_steps`."""

# `state.json`'s keys in the order a fresh run writes them.
_STATE_KEYS = (
    "task", "obs", "seed", "eval_episodes", "final_eval_episodes", "prior_success",
    "prior_success_final", "env_steps", "grad_steps", "finetuned_success", "preset",
    "config_hash", "demos", "demo_noise", "segments", "prior_checkpoints", "prior_step",
    "checkpoint", "checkpoint_path", "wall_s", "render_effects", "prior_outcomes",
    "finetuned_outcomes",
)  # fmt: skip
_STATE_KEYS_REQUIRED = ("task", "seed", "eval_episodes", "prior_success", "env_steps", "checkpoint")


@dataclass
class RunState:
    """The content of `OUT/state.json`: what `--resume` needs to continue a run.

    `from_json` reads the file of any earlier version (a key it lacks reads as None, or
    the default); `to_json` writes every key of `_STATE_KEYS`, then the unknown ones kept
    as read.

    Attributes:
        task: Task id.
        seed: Agent, demo and train-env seed.
        obs: `--obs`, `state` or `pixels` (None: a file from before it was kept, state).
        render_effects: With `--obs pixels`, False under `--no-render-effects` (None: a
            file from before it was kept, or a state run: robosuite's default, True).
        eval_episodes: Episodes of an evaluation.
        prior_success: The prior's success over `eval_episodes` episodes.
        final_eval_episodes: Episodes of the last evaluation (None: from an older file).
        prior_success_final: The prior's success over `final_eval_episodes` episodes.
        env_steps: Online env steps done.
        grad_steps: Gradient steps at the last checkpoint.
        finetuned_success: The policy's success at the last evaluation (None before one).
        preset: The preset the agent was created with (None: unknown, an older file).
        config_hash: `config_hash` of the resolved config.
        demos: Demo episodes uploaded.
        demo_noise: Expert noise of generated demos (None: demos from a file).
        segments: Per invocation, `started_env_steps` and its `wall_s`.
        prior_checkpoints: `select_prior`'s records.
        prior_step: The pretraining step of the chosen prior.
        checkpoint: Name of the last checkpoint.
        checkpoint_path: Its path on the server.
        wall_s: Wall seconds over all invocations, at the last checkpoint.
        prior_outcomes: The prior's per-episode outcomes (1 success, 0 failure) on the
            evaluation episodes 0, 1, ... (as many as the larger of the two evaluations).
        finetuned_outcomes: The policy's per-episode outcomes at the last evaluation, on
            the same episodes.
        extra: Keys of the file this version does not know, kept as read.
    """

    task: str
    seed: int
    eval_episodes: int
    prior_success: float
    final_eval_episodes: int | None = None
    prior_success_final: float | None = None
    env_steps: int = 0
    grad_steps: int = 0
    finetuned_success: float | None = None
    preset: str | None = None
    config_hash: str | None = None
    demos: int | None = None
    demo_noise: float | None = None
    segments: list[dict[str, Any]] = field(default_factory=list)
    prior_checkpoints: list[dict[str, Any]] | None = None
    prior_step: int | None = None
    checkpoint: str | None = None
    checkpoint_path: str | None = None
    wall_s: float = 0.0
    obs: str | None = None
    render_effects: bool | None = None
    prior_outcomes: list[int] | None = None
    finetuned_outcomes: list[int] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_json(cls, value: Mapping[str, Any]) -> RunState:
        """The state of a `state.json`'s content (from any earlier version).

        Raises:
            ValueError: A key every version wrote is missing; the message names it.
        """
        missing = [k for k in _STATE_KEYS_REQUIRED if k not in value]
        if missing:
            raise ValueError(
                f"state.json: expected the keys {list(_STATE_KEYS_REQUIRED)}, "
                f"got {sorted(value)} (missing {missing})"
            )
        known = {k: value[k] for k in _STATE_KEYS if k in value}
        if "segments" not in known:
            # state.json from before segments were kept: the earlier invocations as one.
            known["segments"] = [
                {"started_env_steps": 0, "wall_s": float(value.get("wall_s", 0.0))}
            ]
        extra = {k: v for k, v in value.items() if k not in known}
        return cls(**known, extra=extra)

    def to_json(self) -> dict[str, Any]:
        """`state.json`'s content (see the class docstring for which keys)."""
        return {**{k: getattr(self, k) for k in _STATE_KEYS}, **self.extra}

    def save(self, path: Path) -> None:
        """Writes `to_json()` to `path` atomically (indented JSON)."""
        _write_json(path, self.to_json())


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Adds the `finetune` options to `p`.

    Args:
        p: The subcommand's parser.
    """
    cpu = ", ".join(f"{k}={v}" for k, v in CPU_OVERRIDES.items())
    p.add_argument("--task", required=True, help="task id, e.g. robosuite/lift")
    p.add_argument(
        "--preset", default=None,
        help="config preset (default: the task's, e.g. lift for robosuite/lift, else default)",
    )  # fmt: skip
    p.add_argument(
        "--size", default="cpu-small",
        help=f"size overlay sent as PRESET+SIZE (none: the preset's own networks); with "
        f"cpu-small, before -s: {cpu}",
    )  # fmt: skip
    p.add_argument(
        "-s", "--set", action="append", default=[], metavar="KEY=VALUE",
        help="config override (repeatable; wins over the preset's defaults)",
    )  # fmt: skip
    p.add_argument("--pretrain-steps", type=int, default=None, help="= -s pretrain.steps=N")
    pixel = ", ".join(f"{k}={v}" for k, v in {**PIXEL_OVERRIDES, **PIXEL_CPU_OVERRIDES}.items())
    p.add_argument(
        "--obs", choices=OBS_MODES, default=None,
        help="observations of every env of the run (default state; --resume: the run's): "
        "pixels (robosuite tasks) gives the agent the task's camera images (agentview, "
        "robot0_eye_in_hand, 96x96 RGB) and its proprio: -s vision.cameras, "
        f"vision.image_size, vision.channels and task.obs_dim from the env, then {pixel} "
        "(vision.width with cpu-small), before -s; demos keep the expert's images (a "
        "--demos file needs them); rendering: about 20x the cost of a state env step",
    )  # fmt: skip
    p.add_argument(
        "--no-render-effects", action="store_true",
        help="with --obs pixels: camera images without robosuite's shadows and reflections "
        "(about 2x the render rate without a GPU), in every env of the run and its generated "
        "demos (a --demos file must be rendered the same way); --resume keeps it",
    )  # fmt: skip
    p.add_argument(
        "--prior", default=None, metavar="FOLDER",
        help="a prior trained elsewhere (`dice-rl priors import`): no BC pretraining here",
    )  # fmt: skip
    p.add_argument("--demos", default=None, help="demo file (.hdf5 or .pb) instead of --demo-*")
    p.add_argument(
        "--demo-episodes", type=int, default=DEMO_EPISODES, help="successful expert demos"
    )
    p.add_argument("--demo-noise", type=float, default=DEMO_NOISE, help="expert action noise (std)")
    p.add_argument("--num-envs", type=int, default=4, help="parallel train envs")
    p.add_argument(
        "--ray", default=None, metavar="auto|local|ADDRESS",
        help="step the train envs in Ray workers (pip install 'dice-rl[ray]'): auto joins "
        "this machine's cluster, local starts Ray here, else a cluster address; the server "
        "must be reachable from the workers (--server HOST:PORT off this machine)",
    )  # fmt: skip
    p.add_argument(
        "--workers", type=int, default=None,
        help="with --ray: Ray workers, one train env each (default --num-envs)",
    )  # fmt: skip
    p.add_argument("--env-steps", type=int, default=20000, help="online env steps")
    p.add_argument("--eval-every", type=int, default=5000, help="env steps between evals")
    p.add_argument("--eval-episodes", type=int, default=100, help="episodes per eval")
    p.add_argument(
        "--final-eval-episodes", type=int, default=None,
        help="episodes of the last evaluation (default --eval-episodes; the paper: 300)",
    )  # fmt: skip
    p.add_argument(
        "--select-prior-episodes", type=int, default=0,
        help="evaluate every pretraining checkpoint on this many episodes (seeds 2_000_000 + i) "
        "and keep the most successful as the prior (0: the config's choice, "
        "pretrain.select: with --size cpu-small the lowest validation loss)",
    )  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="agent, demo and train-env seed")
    p.add_argument("--out", default=None, help="output dir (default runs/<task-name>-<seed>)")
    p.add_argument("--server", default=None, help="host:port of a running `dice serve`")
    p.add_argument("--server-threads", type=int, default=2, help="local server's --threads")
    p.add_argument(
        "--resume", action="store_true",
        help="continue OUT from its state.json (same --task; seed, eval episodes, preset "
        "and config from it)",
    )  # fmt: skip
    p.add_argument(
        "--video", type=int, default=0, metavar="N",
        help="keep an MP4 of the first N episodes of every evaluation (the prior's too) in "
        "OUT/videos/ (rendered offscreen, MUJOCO_GL=egl by default on Linux)",
    )  # fmt: skip
    p.add_argument(
        "--video-size", type=int, default=256, metavar="PX",
        help="width and height of the --video frames of robosuite, Meta-World and "
        "dm_control tasks (a multiple of 16, or the encoder pads it)",
    )  # fmt: skip
    p.add_argument(
        "--no-tensorboard", action="store_true",
        help="no TensorBoard event files in OUT/tb/ (written by default)",
    )  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bars or eval lines")


class _Log:
    """Lines to OUT/log.txt and (unless quiet) to stderr, clear of tqdm bars."""

    def __init__(self, path: Path, quiet: bool) -> None:
        self.path, self.quiet = path, quiet

    def __call__(self, msg: str, *, file_only: bool = False) -> None:
        with self.path.open("a") as f:
            f.write(f"{time.strftime('%H:%M:%S')} {msg}\n")
        if not (self.quiet or file_only):
            tqdm.write(msg, file=sys.stderr)


@dataclass
class _Invocation:
    """One `dice-rl finetune` invocation: its options, output folder, log and clocks.

    Attributes:
        args: Parsed options (`--seed`, `--eval-episodes` and `--final-eval-episodes`
            resolved, from `state.json` on `--resume`).
        out: Output directory.
        log: Where log lines go.
        t0: `perf_counter()` at the start of this invocation.
        wall0: Wall seconds of the earlier invocations (resume).
    """

    args: argparse.Namespace
    out: Path
    log: _Log
    t0: float
    wall0: float


def _quiet_env(task: str, **kwargs: Any) -> gym.Env[Any, Any]:
    """`make_env(task, **kwargs)`, robosuite's console log at ERROR (not repeated per process)."""
    if tasks.parse_task(task)[0] == "robosuite":
        from robosuite.utils.log_utils import ROBOSUITE_DEFAULT_LOGGER

        ROBOSUITE_DEFAULT_LOGGER.setLevel(logging.ERROR)
        for handler in ROBOSUITE_DEFAULT_LOGGER.handlers:
            handler.setLevel(logging.ERROR)
    return tasks.make_env(task, **kwargs)


def _make_envs(task: str, n: int, asynchronous: bool, **env_kwargs: Any) -> gym.vector.VectorEnv:
    """`n` copies of the task's env (`make_env(task, **env_kwargs)`), autoreset in the same step."""
    fns = [functools.partial(_quiet_env, task, **env_kwargs) for _ in range(n)]
    mode = gym.vector.AutoresetMode.SAME_STEP
    if asynchronous:
        return gym.vector.AsyncVectorEnv(fns, context="spawn", autoreset_mode=mode)
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)


def _load_demos(
    args: argparse.Namespace,
    log: _Log,
    pixels: tasks.PixelObs | None,
    obs_dim: int,
    act_dim: int,
) -> list[Episode]:
    """The demos of `--demos`, or `--demo-episodes` successful scripted-expert episodes.

    A file's episodes must have the env's `obs_dim` and `act_dim` (checked here, before a
    server starts). With `pixels` (`--obs pixels`): their `obs` are the proprio (`obs_dim`
    values) and they carry the images of `pixels.cameras`; a file without them is refused.
    """
    if args.demos:
        if not Path(args.demos).is_file():
            raise ValueError(f"--demos {args.demos}: no such file")
        from dice_rl.robomimic import is_hdf5, read_hdf5

        if is_hdf5(args.demos):
            keys = {} if pixels is None else {
                "obs_keys": pixels.hdf5_obs_keys, "cameras": pixels.cameras,
            }  # fmt: skip
            episodes = read_hdf5(args.demos, **keys)[0]
        else:
            episodes = load_episodes(args.demos)
        if pixels is not None:
            _check_pixel_demos(args.demos, episodes, pixels, obs_dim)
        for i, ep in enumerate(episodes):
            for key, got, want in (
                ("obs", ep.obs.shape[-1], obs_dim),
                ("actions", ep.actions.shape[-1], act_dim),
            ):
                if got != want:
                    raise ValueError(
                        f"--demos {args.demos}: episode {i} has {got}-value {key}, expected "
                        f"the {want} of {args.task}"
                    )
        log(f"demos: {len(episodes)} episodes from {args.demos}")
        return list(episodes)
    env = _quiet_env(args.task, **({} if pixels is None else pixels.env_kwargs))
    expert = tasks.make_expert(args.task, args.demo_noise)
    kept: list[Episode] = []
    attempts, max_attempts = 0, 4 * args.demo_episodes + 10
    try:
        bar = tqdm(total=args.demo_episodes, desc="demos", unit="ep", disable=args.quiet)
        with bar:
            while len(kept) < args.demo_episodes and attempts < max_attempts:
                if pixels is None:
                    episode, success, _ = rollout(env, expert, args.seed + attempts)
                else:
                    # The expert reads the state; the demo is what the agent sees.
                    episode, success, _, images = rollout_images(
                        env, expert, args.seed + attempts, obs_key=pixels.obs_key
                    )
                    episode.images = {cam: images[cam] for cam in pixels.cameras}
                attempts += 1
                if success:
                    kept.append(episode)
                    bar.update(1)
    finally:
        env.close()
    if len(kept) < args.demo_episodes:
        raise ValueError(f"{args.task}: {len(kept)} demos after {attempts} attempts")
    log(f"demos: {len(kept)} of {attempts} expert episodes at noise {args.demo_noise}")
    return kept


def _check_pixel_demos(
    path: str, episodes: Sequence[Episode], pixels: tasks.PixelObs, obs_dim: int
) -> None:
    """Raises ValueError unless every episode has `obs_dim` obs and each camera's images."""
    for i, ep in enumerate(episodes):
        missing = [cam for cam in pixels.cameras if cam not in ep.images]
        if missing:
            raise ValueError(
                f"--demos {path}: episode {i} has no images of {missing} (--obs pixels needs "
                "demos with the cameras' images: dice-rl demos generate --obs pixels, or "
                "--demos left out)"
            )
        if ep.obs.shape[-1] != obs_dim:
            raise ValueError(
                f"--demos {path}: episode {i} has {ep.obs.shape[-1]}-value obs, expected the "
                f"{obs_dim} {pixels.obs_key} values of --obs pixels"
            )


def evaluate(
    agent: Agent,
    envs: gym.vector.VectorEnv,
    mode: ActMode,
    episodes: int,
    seed: int = EVAL_SEED,
    k: int | None = None,
    *,
    obs_key: str | None = None,
) -> float:
    """The success rate of `evaluate_episodes` (same arguments)."""
    return float(evaluate_episodes(agent, envs, mode, episodes, seed, k, obs_key=obs_key).mean())


def vision_overrides(space: gym.Space[Any], pixels: tasks.PixelObs) -> dict[str, Any]:
    """`task.obs_dim` and the `vision.*` config of a pixel env's observation space.

    Args:
        space: The `Dict` observation space of the task's pixel env.
        pixels: The task's `tasks.pixel_obs`.

    Returns:
        `task.obs_dim` (the size of `pixels.obs_key`), `vision.cameras` (`pixels.cameras`),
        `vision.image_size` and `vision.channels` (of their images).

    Raises:
        ValueError: The space is not a `Dict` of those uint8 images (square, all of one
            shape) and a flat obs key.
    """
    if not isinstance(space, gym.spaces.Dict):
        raise ValueError(f"--obs pixels: the env's observation space is {space}, not a Dict")
    shapes = set()
    for cam in pixels.cameras:
        sub = space.spaces.get(cam)
        if not (isinstance(sub, gym.spaces.Box) and sub.dtype == np.uint8 and len(sub.shape) == 3):
            raise ValueError(f"--obs pixels: observation[{cam!r}] is {sub}, not uint8 [H, W, C]")
        shapes.add(sub.shape)
    (height, width, channels), *rest = sorted(shapes)
    if rest or height != width:
        raise ValueError(f"--obs pixels: expected square images of one shape, got {shapes}")
    flat = space.spaces.get(pixels.obs_key)
    if not (isinstance(flat, gym.spaces.Box) and flat.shape is not None and len(flat.shape) == 1):
        raise ValueError(f"--obs pixels: observation[{pixels.obs_key!r}] is {flat}, not flat")
    return {
        "task.obs_dim": int(flat.shape[0]),
        "vision.cameras": list(pixels.cameras),
        "vision.image_size": int(height),
        "vision.channels": int(channels),
    }


@contextlib.contextmanager
def _ffmpeg_without_fork() -> Iterator[None]:
    """imageio-ffmpeg's ffmpeg children started without a `preexec_fn`, inside the block.

    It starts ffmpeg with `preexec_fn=os.setpgrp` (to keep Ctrl-C from it), which makes
    Python fork instead of vfork. With a gRPC channel open, gRPC's fork handlers then run
    in the child, and grpcio 1.80 and later can crash it there (epoll `EBADF`, grpc/grpc
    issue 43055) before ffmpeg starts: the write fails with a broken pipe. Its own switch,
    `IMAGEIO_FFMPEG_NO_PREVENT_SIGINT`, drops the `preexec_fn`.
    """
    name = "IMAGEIO_FFMPEG_NO_PREVENT_SIGINT"
    before = os.environ.get(name)
    os.environ[name] = "1"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = before


class _Videos:
    """`--video`: replays recorded evaluation episodes in one rendering env, as MP4s.

    Args:
        task: The task id (its env is made with `render_mode="rgb_array"`).
        folder: Where the MP4s go (made on the first one).
        log: Where the notes go.
        **env_kwargs: More `make_env` arguments (e.g. `width`, `height`, `camera`); its
            horizon must not be shorter than the evaluation envs'.
    """

    def __init__(self, task: str, folder: Path, log: _Log, **env_kwargs: Any) -> None:
        self.task, self.folder, self.log = task, folder, log
        self.env_kwargs = {"render_mode": "rgb_array", **env_kwargs}
        self._env: gym.Env[Any, Any] | None = None

    def write(
        self,
        env_steps: int,
        actions: Sequence[npt.NDArray[np.float32]],
        outcomes: npt.NDArray[np.int64],
        seed: int = EVAL_SEED,
    ) -> list[Path]:
        """Episode i (`reset(seed=seed + i)`, then `actions[i]`) as one MP4 each.

        Returns:
            The paths written, `eval-<env_steps>-ep<i>-<success|failure>.mp4`.
        """
        import imageio.v2 as imageio

        env, paths = self.open(), []
        fps = float(env.metadata.get("render_fps") or 20)
        self.folder.mkdir(parents=True, exist_ok=True)
        for i, episode in enumerate(actions):
            env.reset(seed=seed + i)
            frames, success = [env.render()], False
            for action in episode:
                _, _, terminated, truncated, info = env.step(action)
                frames.append(env.render())
                success = success or is_success(info)
                if terminated or truncated:
                    break
            outcome = "success" if outcomes[i] else "failure"
            path = self.folder / f"eval-{int(env_steps):08d}-ep{i}-{outcome}.mp4"
            tmp = path.with_name(f".{path.stem}.tmp.mp4")
            # 16-pixel blocks (the encoder's): 256 x 256 frames are not resized.
            with _ffmpeg_without_fork():
                imageio.mimwrite(tmp, frames, fps=fps, codec="libx264", macro_block_size=16)
            os.replace(tmp, path)
            paths.append(path)
            if success != bool(outcomes[i]):
                self.log(
                    f"video {path.name}: the replay ended in "
                    f"{'success' if success else 'failure'}, the evaluated episode in "
                    f"{outcome} (the env does not replay deterministically)"
                )
        self.log(f"videos: {', '.join(p.name for p in paths)}", file_only=True)
        return paths

    def open(self) -> gym.Env[Any, Any]:
        """The rendering env, made (and checked to draw a frame) on the first call.

        Raises:
            ValueError: The task's env cannot render `rgb_array` frames here (its adapter
                has no render mode, or no OpenGL context could be made); the message says
                which.
        """
        if self._env is None:
            env = None
            try:
                env = _quiet_env(self.task, **self.env_kwargs)
                env.reset(seed=EVAL_SEED)
                frame = env.render()
                if not (isinstance(frame, np.ndarray) and frame.ndim == 3):
                    raise ValueError(f"render() gave {type(frame).__name__}, not an RGB frame")
            except (RuntimeError, TypeError, ValueError) as err:
                if env is not None:
                    env.close()
                raise ValueError(f"--video: {self.task} does not render here: {err}") from err
            self._env = env
        return self._env

    def close(self) -> None:
        """Closes the rendering env; calling it again does nothing."""
        if self._env is not None:
            self._env.close()
            self._env = None


class _Board:
    """The run's TensorBoard scalars (`TB_TAGS`), in a new event file under `OUT/tb/`.

    Args:
        folder: `OUT/tb`.
        purge_step: The first step this invocation can log (0, or env steps done + 1 on
            resume): anything an earlier file logged from there on is dropped.
    """

    def __init__(self, folder: Path, purge_step: int | None) -> None:
        from dice_rl.tb import ScalarWriter

        self.writer = ScalarWriter(folder, purge_step=purge_step)

    def prior(self, prior_success: float, eval_episodes: int) -> None:
        """Step 0: the prior's success, where `curve.png` starts too."""
        values = {"eval/success": prior_success, "eval/prior_success": prior_success}
        self.writer.add_scalars(0, {**values, "eval/episodes": eval_episodes})
        self.writer.flush()

    def record(self, record: Mapping[str, Any]) -> None:
        """One `metrics.jsonl` record at its `env_steps`, flushed."""
        values = {tag: record.get(key) for tag, key in TB_TAGS.items()}
        values.update({f"learner/{k}": v for k, v in (record.get("learner") or {}).items()})
        self.writer.add_scalars(int(record["env_steps"]), values)
        self.writer.flush()

    def close(self) -> None:
        """Flushes and closes the event file."""
        self.writer.close()


def train_window(episodes: Sequence[dict[str, Any]], started: int) -> tuple[float | None, int]:
    """Training success over the episodes that started at `started` env steps or later.

    Args:
        episodes: `VectorRunner.episodes` records (`success`, `start_env_steps`), the
            episodes that ended so far.
        started: The runner's `env_steps` at the start of the window.

    Returns:
        `(success rate or None when there is none, number of episodes)`.
    """
    window = [e for e in episodes if e["start_env_steps"] >= started]
    if not window:
        return None, 0
    return float(np.mean([e["success"] for e in window])), len(window)


def preset_of(args: argparse.Namespace) -> str:
    """The preset string sent to the server: `PRESET+SIZE`, or `PRESET` with `--size none`.

    Args:
        args: Parsed options (`--preset` None: the task's `tasks.default_preset`).
    """
    preset = args.preset or tasks.default_preset(args.task)
    return preset if args.size.lower() in ("", "none") else f"{preset}+{args.size}"


def config_hash(config_toml: str) -> str:
    """The first 12 hex digits of the sha256 of a resolved config's TOML."""
    return hashlib.sha256(config_toml.encode()).hexdigest()[:12]


def select_prior(
    agent: Agent,
    envs: gym.vector.VectorEnv,
    steps: Sequence[int],
    episodes: int,
    log: _Log,
    *,
    obs_key: str | None = None,
) -> list[dict[str, Any]]:
    """Makes the most successful pretraining checkpoint the prior, measured, not guessed.

    Each checkpoint in `steps` becomes the prior in turn and is evaluated on `episodes`
    episodes from seeds `SELECT_SEED + i`; the best one (the earliest of equals) is kept.
    Nothing happens with `episodes` 0 or fewer than two checkpoints. `obs_key`: pixel
    envs' flat key (`evaluate_episodes`).

    Returns:
        One record per checkpoint: `step`, `success`, `chosen`.
    """
    if episodes <= 0 or len(steps) < 2:
        return []
    results = []
    for step in tqdm(steps, desc="prior checkpoints", unit="ckpt", disable=log.quiet):
        agent.select_prior(step)
        success = evaluate(agent, envs, "prior_only", episodes, seed=SELECT_SEED, obs_key=obs_key)
        results.append((step, success))
    best = max(results, key=lambda r: (r[1], -r[0]))[0]
    agent.select_prior(best)
    log(
        "prior checkpoints (success over "
        f"{episodes} selection episodes): "
        + ", ".join(f"{s}: {x:.2f}" for s, x in results)
        + f"; chosen: step {best}"
    )
    return [{"step": s, "success": x, "chosen": s == best} for s, x in results]


def plot_curve(out: Path, records: Sequence[dict[str, Any]], prior: float, title: str) -> None:
    """Writes `out/curve.png`: success vs env steps from (0, prior), the prior dashed.

    Args:
        out: Directory of the PNG.
        records: `metrics.jsonl` records (`env_steps`, `success`, `train_success`).
        prior: The prior's success on the same evaluation seeds.
        title: Plot title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    steps = [0] + [r["env_steps"] for r in records]
    success = [prior] + [r["success"] for r in records]
    ax.plot(steps, success, "o-", label="policy (best-of-N; 0 steps: the prior)")
    train = [(r["env_steps"], r["train_success"]) for r in records]
    train = [t for t in train if t[1] is not None]
    if train:
        ax.plot(*zip(*train, strict=True), ".:", alpha=0.6, label="training episodes")
    ax.axhline(prior, linestyle="--", color="gray", label=f"prior ({prior:.0%})")
    ax.set(xlabel="env steps", ylabel="success rate", title=title, ylim=(-0.02, 1.02))
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    tmp = out / ".curve.png.tmp"
    fig.savefig(tmp, format="png")
    plt.close(fig)
    os.replace(tmp, out / "curve.png")


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _write_json(path: Path, value: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(value, indent=2) + "\n")
    os.replace(tmp, path)


def _overrides(
    args: argparse.Namespace, obs_dim: int, act_dim: int, vision: Mapping[str, Any] | None = None
) -> list[str]:
    """The overrides of a new agent, in the order the server applies them.

    `CPU_OVERRIDES` (`--size cpu-small`); with `vision` (`--obs pixels`: `vision_overrides`)
    `PIXEL_OVERRIDES`, `PIXEL_CPU_OVERRIDES` (cpu-small) and `vision`; then the task's name
    (a task without a preset of its own would otherwise be named after the base preset's),
    dims, num_envs, seed, `-s`, `--pretrain-steps`.
    """
    small = args.size == "cpu-small"
    base = dict(CPU_OVERRIDES) if small else {}
    if vision is not None:
        base.update({**PIXEL_OVERRIDES, **(PIXEL_CPU_OVERRIDES if small else {}), **vision})
        obs_dim = int(vision["task.obs_dim"])
    base.update({
        "task.name": args.task, "task.obs_dim": obs_dim, "task.act_dim": act_dim,
        "finetune.num_envs": args.num_envs, "seed": args.seed,
    })  # fmt: skip
    if args.prior is not None:
        from .priors import prior_overrides  # needs torch: only for an imported prior

        base.update(prior_overrides(args.prior))
    out = [*format_overrides(base), *args.set]
    if args.pretrain_steps is not None:
        out.append(f"pretrain.steps={args.pretrain_steps}")
    return out


def _checkpoint(agent: Agent, state: RunState, inv: _Invocation) -> agent_pb2.Counters:
    """Saves checkpoint `<task>-s<seed>-<env_steps>`, rewrites `state.json`; the counters.

    The wall time of this invocation goes to the last of `state.segments`.
    """
    counters = agent.stats().counters
    name = f"{inv.args.task.replace('/', '-')}-s{inv.args.seed}-{int(state.env_steps):08d}"
    info = agent.save(name)
    now = time.perf_counter() - inv.t0
    state.segments[-1]["wall_s"] = round(now, 3)
    state.checkpoint, state.checkpoint_path = name, info.path
    state.grad_steps, state.wall_s = int(counters.grad_steps), round(inv.wall0 + now, 3)
    state.save(inv.out / "state.json")
    return counters


def run(args: argparse.Namespace) -> int:
    """Runs `dice-rl finetune` (see the module docstring); returns the exit status.

    Args:
        args: Parsed options of `add_arguments`.
    """
    tasks.check_task(args.task, "--task")  # before any folder, server or env
    # The curve is drawn at the first evaluation, robomimic files are read with h5py.
    from dice_rl.robomimic import is_hdf5

    tasks.require_packages("matplotlib", *(["h5py"] if args.demos and is_hdf5(args.demos) else []))
    if args.video:
        tasks.require_packages("imageio", "imageio_ffmpeg")
    if args.ray:
        tasks.require_packages("ray")
    if args.workers is not None and (args.ray is None or args.workers < 1):
        raise ValueError(f"--workers: expected an integer >= 1 with --ray, got {args.workers}")
    if args.no_render_effects and args.obs != "pixels" and not args.resume:
        raise ValueError("--no-render-effects: only with --obs pixels")
    if args.obs == "pixels":
        tasks.pixel_obs(args.task)  # a task without camera observations fails here
        if args.prior is not None:
            raise ValueError(
                "--prior: not with --obs pixels (an imported prior takes flat observations; "
                "the server's image encoder is trained with its own prior)"
            )
    if not args.no_tensorboard:
        try:
            tasks.require_packages("tensorboard")
        except ModuleNotFoundError as err:
            raise ModuleNotFoundError(f"{err} (or pass --no-tensorboard)", name=err.name) from None
    final_eval = args.final_eval_episodes
    if min(args.num_envs, args.eval_every, args.eval_episodes, final_eval or 1) < 1 or (
        args.env_steps < 0 or args.video < 0 or args.video_size < 16
    ):
        raise ValueError(
            "--num-envs, --eval-every, --eval-episodes, --final-eval-episodes >= 1; "
            "--env-steps, --video >= 0; --video-size >= 16"
        )
    out = Path(args.out or Path("runs") / f"{tasks.parse_task(args.task)[1]}-{args.seed}")
    # Before OUT is made: a bad argument leaves no folder behind.
    if args.resume and not (out / "state.json").is_file():
        raise ValueError(f"--resume: {out / 'state.json'} not found")
    if args.demos and not args.resume and not Path(args.demos).is_file():
        raise ValueError(f"--demos {args.demos}: no such file")
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    log, t0 = _Log(out / "log.txt", args.quiet), time.perf_counter()
    state: RunState | None = None  # None until the prior is evaluated (a fresh run)
    if args.resume:
        state = RunState.from_json(json.loads((out / "state.json").read_text()))
        if state.task != args.task:
            raise ValueError(f"--resume: {out} holds task {state.task!r}, not {args.task!r}")
        if args.obs is not None and args.obs != (state.obs or "state"):
            raise ValueError(
                f"--resume: {out} holds a run with --obs {state.obs or 'state'}, not {args.obs}"
            )
        args.obs = state.obs or "state"
        if args.no_render_effects and state.render_effects is not False:
            what = "with render effects" if args.obs == "pixels" else "with --obs state"
            raise ValueError(f"--no-render-effects: {out} holds a run {what}")
        args.no_render_effects = state.render_effects is False
        args.eval_episodes, args.seed = int(state.eval_episodes), int(state.seed)
        if final_eval is None:  # state.json from before it was kept: None
            final_eval = state.final_eval_episodes
    elif (out / "state.json").exists():
        raise ValueError(f"{out} holds a run: pass --resume, or another --out")
    else:
        (out / "metrics.jsonl").unlink(missing_ok=True)
    args.final_eval_episodes = final_eval = args.eval_episodes if final_eval is None else final_eval
    args.obs = args.obs or "state"
    pixels = tasks.pixel_obs(args.task) if args.obs == "pixels" else None
    if pixels is not None and args.no_render_effects:
        # Every env of the run (demos, training, evaluation, Ray workers) takes these.
        pixels = replace(pixels, env_kwargs={**pixels.env_kwargs, "render_effects": False})
    env_kwargs = {} if pixels is None else dict(pixels.env_kwargs)
    obs_key = None if pixels is None else pixels.obs_key
    wall0 = 0.0 if state is None else float(state.wall_s)
    inv = _Invocation(args, out, log, t0, wall0)
    earlier = [] if state is None else state.segments
    started = 0 if state is None else int(state.env_steps)
    segments = [*earlier, {"started_env_steps": started, "wall_s": 0.0}]
    server: Server | None = None
    agent: Agent | None = None
    train_envs = eval_envs = None
    videos = None
    if args.video:
        family = tasks.parse_task(args.task)[0]
        size = {"width": args.video_size, "height": args.video_size}
        sized = family in ("robosuite", "metaworld", "dm_control")  # gym/ envs: their own
        videos = _Videos(args.task, out / "videos", log, **(size if sized else {}))
    board = None
    inputs_checked = False  # until the demos are in OUT, a failure removes a new OUT
    try:
        if args.ray:
            # Ray first, before this process holds simulators, GL contexts, subprocess envs
            # or gRPC channels: from a pixel run's driver, a Ray started later timed out
            # while its GCS or raylet started (twice on 2 busy cores; a state run's did not).
            from dice_rl.ray import init_ray

            init_ray(args.ray, log_to_driver=False)  # stdout stays the summary line alone
        probe = _quiet_env(args.task, **env_kwargs)
        try:
            act_dim = int(probe.action_space.shape[-1])  # type: ignore[index]
            if pixels is None:
                vision = None
                obs_dim = int(probe.observation_space.shape[-1])  # type: ignore[index]
            else:
                vision = vision_overrides(probe.observation_space, pixels)
                obs_dim = int(vision["task.obs_dim"])
        finally:
            probe.close()
        if videos is not None:
            videos.open()  # before any work: the env renders (and a GL context exists)
        preset, overrides = preset_of(args), _overrides(args, obs_dim, act_dim, vision)
        demos = [] if state is not None else _load_demos(args, log, pixels, obs_dim, act_dim)
        if demos:
            save_episodes(out / "demos.pb", demos)
        inputs_checked = True
        # A new event file per invocation that drops what earlier files logged from its
        # first step on: everything for a fresh run, what came after the checkpoint on
        # resume.
        if not args.no_tensorboard:
            board = _Board(out / "tb", 0 if state is None else int(state.env_steps) + 1)
        address = args.server
        # A remote server may want a token or TLS (DICE_TOKEN, DICE_TLS_CA, ...).
        creds = Credentials.from_env() if address is not None else None
        if address is None:
            log_file = (out / "server.log").open("a")
            server = launch_server(out / "server", threads=args.server_threads, stderr=log_file)
            log_file.close()
            address = server.address
        n_eval = min(args.num_envs, args.eval_episodes)
        train_envs = None
        if not args.ray:
            train_envs = _make_envs(args.task, args.num_envs, args.num_envs > 1, **env_kwargs)
        eval_envs = _make_envs(args.task, n_eval, asynchronous=n_eval > 1, **env_kwargs)
        if state is not None:
            agent = Agent.create(address, checkpoint=state.checkpoint, credentials=creds)
            _check_cameras(agent, pixels, f"--resume: checkpoint {state.checkpoint}")
            log(f"resumed {state.checkpoint} at {state.env_steps} env steps")
            resumed_hash = _write_config(agent, out, log)
            if state.config_hash is not None and state.config_hash != resumed_hash:
                log(f"config hash {resumed_hash} differs from state.json's {state.config_hash}")
            state.config_hash, state.segments = resumed_hash, segments
            state.final_eval_episodes = final_eval
            # `preset` stays None for a run from before it was kept (unknown).
        else:
            agent = Agent.create(address, preset, overrides, credentials=creds)
            log(f"agent {agent.agent_id}: preset {preset}, overrides {' '.join(overrides)}")
            _check_cameras(agent, pixels, "the agent")
            hash_ = _write_config(agent, out, log)
            up = agent.upload_demos(demos)
            log(f"uploaded {up.episodes} episodes, {up.steps} steps")
            p = agent.pretrain(progress=not args.quiet)
            log(f"pretrained {p.total} steps: train loss {p.train_loss:.4f}, val {p.val_loss:.4f}")
            checkpoints = select_prior(
                agent, eval_envs, p.checkpoint_steps, args.select_prior_episodes, log,
                obs_key=obs_key,
            )  # fmt: skip
            # The prior on the final evaluation's seeds too, so the last point compares both
            # on the same episodes.
            n_prior = max(args.eval_episodes, final_eval)
            outcomes, actions = evaluate_recorded(
                agent, eval_envs, "prior_only", n_prior, args.video, obs_key=obs_key
            )
            prior = float(outcomes[: args.eval_episodes].mean())
            prior_final = float(outcomes[:final_eval].mean())
            log(f"prior success {prior:.3f} over {args.eval_episodes} episodes")
            if final_eval != args.eval_episodes:
                log(f"prior success {prior_final:.3f} over {final_eval} episodes (final)")
            if board is not None:
                board.prior(prior, args.eval_episodes)
            if videos is not None:
                videos.write(0, actions, outcomes)
            state = RunState(
                task=args.task, obs=args.obs, seed=args.seed, eval_episodes=args.eval_episodes,
                render_effects=None if pixels is None else not args.no_render_effects,
                final_eval_episodes=final_eval, prior_success=prior,
                prior_success_final=prior_final, env_steps=0, grad_steps=0,
                finetuned_success=None, preset=preset, config_hash=hash_, demos=len(demos),
                demo_noise=None if args.demos else args.demo_noise, segments=segments,
                prior_checkpoints=checkpoints,
                prior_step=next((c["step"] for c in checkpoints if c["chosen"]), p.chosen_step),
                prior_outcomes=outcomes.astype(int).tolist(),
            )  # fmt: skip
            _checkpoint(agent, state, inv)
        _finetune(inv, state, agent, train_envs, eval_envs, videos, board, pixels)
    finally:
        # Unwinding (Ctrl-C, SIGTERM, an error) can leave a vector env's step half-read:
        # waiting for it would hang, so its workers are terminated instead.
        unwinding = sys.exc_info()[0] is not None
        for envs in (train_envs, eval_envs):
            if envs is not None and unwinding:
                envs.close(terminate=True)
            elif envs is not None:
                envs.close()
        if agent is not None:
            agent.close()
        if server is not None:
            server.close()
        if videos is not None:
            videos.close()
        if board is not None:
            board.close()
        if unwinding and created and not inputs_checked:
            shutil.rmtree(out, ignore_errors=True)  # bad demos: nothing of this run is left
    summary = {
        "task": args.task,
        # The prior on the final evaluation's episodes, as `finetuned_success`.
        "prior_success": (
            state.prior_success if state.prior_success_final is None else state.prior_success_final
        ),
        "finetuned_success": state.finetuned_success,
        "env_steps": state.env_steps,
        "grad_steps": state.grad_steps,
        "wall_s": state.wall_s,
        "out": os.fspath(out),
        "checkpoint": state.checkpoint,
    }
    if state.prior_outcomes and state.finetuned_outcomes:
        vs = paired(state.prior_outcomes, state.finetuned_outcomes)
        summary.update(won_vs_prior=vs.won, lost_vs_prior=vs.lost, sign_test_p=vs.p)
    print(json.dumps(summary), flush=True)
    return 0


def _check_cameras(agent: Agent, pixels: tasks.PixelObs | None, what: str) -> None:
    """Raises ValueError unless the agent's cameras are those of `pixels` (none for state)."""
    want = [] if pixels is None else list(pixels.cameras)
    if list(agent.cameras) != want:
        obs = "state" if pixels is None else "pixels"
        raise ValueError(
            f"{what} has cameras {list(agent.cameras)}, but --obs {obs} envs give {want}"
            + (" (pass --obs pixels)" if pixels is None else "")
        )


def _write_config(agent: Agent, out: Path, log: _Log) -> str:
    """Writes the agent's resolved config to `out/config.toml` and log.txt; its hash."""
    toml = agent.info.config_toml
    (out / "config.toml").write_text(toml)
    hash_ = config_hash(toml)
    log(f"resolved config {hash_} in {out / 'config.toml'}")
    log(f"resolved config:\n{toml}", file_only=True)
    return hash_


def _finetune(
    inv: _Invocation,
    state: RunState,
    agent: Agent,
    train_envs: gym.vector.VectorEnv | None,
    eval_envs: gym.vector.VectorEnv,
    videos: _Videos | None = None,
    board: _Board | None = None,
    pixels: tasks.PixelObs | None = None,
) -> None:
    """The online loop: train chunks up to each eval point, then evaluate and checkpoint.

    Args:
        inv: This invocation (options, output directory, log, clocks).
        state: `state.json`'s content; updated in place (and saved) at every evaluation.
        agent: A pretrained (or resumed) agent.
        train_envs: Training envs (pushed); None with `--ray` (Ray workers step them).
        eval_envs: Evaluation envs (never pushed).
        videos: `--video`'s recorder (None: no videos).
        board: The TensorBoard writer (None: `--no-tensorboard`).
        pixels: `--obs pixels`: the task's camera observations (the envs' `Dict` keys).
    """
    args, out, log = inv.args, inv.out, inv.log
    obs_key = None if pixels is None else pixels.obs_key
    records = []
    if (out / "metrics.jsonl").is_file():
        records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines() if x]
    runner = None if train_envs is None else VectorRunner(train_envs, agent, obs_key=obs_key)
    done = int(state.env_steps)
    chunk = args.num_envs * agent.horizon
    train_seed = 10_000 * (args.seed + 1) + done
    title = f"{args.task} (seed {args.seed})"
    if done >= args.env_steps:
        log(f"{done} env steps already done (--env-steps {args.env_steps})")
        return
    pool = _ray_pool(args, agent, train_seed, log, pixels) if runner is None else None
    agent.set_background_training(True)
    bar = tqdm(total=args.env_steps, initial=done, desc="finetune", unit="step", disable=args.quiet)
    with bar, pool or contextlib.nullcontext():
        while done < args.env_steps:
            target = min((done // args.eval_every + 1) * args.eval_every, args.env_steps)
            if pool is not None:
                done, (train_success, train_episodes) = _ray_segment(pool, done, target, bar)
            else:
                assert runner is not None
                first, before = len(runner.episodes), runner.env_steps
                for _ in range(math.ceil((target - done) / chunk)):
                    steps = runner.env_steps
                    runner.run(1, seed=train_seed if runner.act_calls == 0 else None)
                    bar.update(runner.env_steps - steps)
                done += runner.env_steps - before
                train_success, train_episodes = train_window(runner.episodes[first:], before)
            agent.set_background_training(False)
            last = done >= args.env_steps
            episodes = args.final_eval_episodes if last else args.eval_episodes
            outcomes, actions = evaluate_recorded(
                agent, eval_envs, "best_of_n", episodes, args.video, obs_key=obs_key
            )
            success = float(outcomes.mean())
            # The last point compares with the prior on the final evaluation's episodes.
            prior_here = state.prior_success_final if last else None
            prior_here = state.prior_success if prior_here is None else prior_here
            state.env_steps, state.finetuned_success = done, success
            state.finetuned_outcomes = outcomes.astype(int).tolist()
            counters = _checkpoint(agent, state, inv)
            # Means over the learner's last 100 gradient steps (filter rate, residual RMS, Q).
            learner = {k: round(v, 6) for k, v in sorted(agent.stats().losses.items())}
            record = {
                "env_steps": done, "grad_steps": int(counters.grad_steps), "success": success,
                "eval_episodes": episodes, "prior_success": prior_here,
                "train_success": train_success, "train_episodes": train_episodes,
                "wall_s": state.wall_s, "segment_wall_s": state.segments[-1]["wall_s"],
                "segments": [dict(seg) for seg in state.segments],
                "policy_version": int(counters.policy_version),
                "checkpoint": state.checkpoint, "demos": state.demos,
                "demo_noise": state.demo_noise, "preset": state.preset,
                "config_hash": state.config_hash, "learner": learner,
                "outcomes": state.finetuned_outcomes,
            }  # fmt: skip
            records.append(record)
            with (out / "metrics.jsonl").open("a") as f:
                f.write(json.dumps(record) + "\n")
            if board is not None:
                board.record(record)
            plot_curve(out, records, state.prior_success, title)
            log(
                f"eval @ {done} env steps: success {success:.3f} over {episodes} episodes "
                f"(prior {prior_here:.3f}, train {_fmt(train_success)} over "
                f"{train_episodes}), "
                f"{record['grad_steps']} grad steps, {state.wall_s:.0f} s, "
                f"checkpoint {state.checkpoint}; learner: filter rate "
                f"{_fmt(learner.get('actor/filter_rate'))}, residual RMS "
                f"{_fmt(learner.get('actor/residual_rms'))}, Q {_fmt(learner.get('q/mean'))}"
            )
            if last and state.prior_outcomes:
                vs = paired(state.prior_outcomes, outcomes)
                log(
                    f"against the prior on the same {vs.episodes} episodes: {vs.won} won, "
                    f"{vs.lost} lost (exact sign test p = {vs.p:.2g})"
                )
            if videos is not None:  # training is still paused
                videos.write(done, actions, outcomes)
            if done < args.env_steps:
                agent.set_background_training(True)


def _ray_pool(
    args: argparse.Namespace,
    agent: Agent,
    seed: int,
    log: _Log,
    pixels: tasks.PixelObs | None = None,
) -> Any:
    """`--ray`'s `dice_rl.ray.WorkerPool`: `--workers` workers of one env, seeded from `seed`.

    Each worker reserves one CPU when the Ray cluster has one per worker, else an equal share.
    With `pixels` the workers' envs are the task's pixel envs (an `EnvFactory`).
    """
    import ray

    from dice_rl.ray import WorkerPool, init_ray

    init_ray(args.ray, log_to_driver=False)  # stdout stays the summary line alone
    workers = args.workers or args.num_envs
    cpus = float(ray.cluster_resources().get("CPU", 1.0))
    if agent.address.startswith("127.") and args.ray != "local":
        log(f"the server listens on {agent.address}: Ray workers on other nodes cannot reach it")
    task: Any = args.task
    if pixels is not None:
        task = functools.partial(_numbered_env, args.task, dict(pixels.env_kwargs))
    pool = WorkerPool(
        agent.address, agent.agent_id, task, workers, seed=seed,
        credentials=agent.credentials, num_cpus=min(1.0, cpus / workers),
    )  # fmt: skip
    log(f"{workers} Ray workers ({args.ray}, {cpus:g} CPUs), {pool.push_steps} env steps per push")
    return pool


def _numbered_env(task: str, env_kwargs: Mapping[str, Any], number: int) -> gym.Env[Any, Any]:
    """`dice_rl.ray`'s `EnvFactory` of `make_env(task, **env_kwargs)`, whatever the number.

    A module-level function, so that Ray pickles it by reference.
    """
    del number
    return _quiet_env(task, **env_kwargs)


def _ray_segment(
    pool: Any, done: int, target: int, bar: tqdm
) -> tuple[int, tuple[float | None, int]]:
    """Steps `pool`'s workers from `done` up to `target` env steps (whole pushes).

    Returns:
        The env steps done after, and `train_window` of the episodes that started and ended
        in this segment.
    """
    start = pool.env_steps
    episodes = pool.advance(target - done, progress=lambda n: bar.update(done + n - start - bar.n))
    window = [e for e in episodes if e["in_window"]]
    return done + pool.env_steps - start, train_window(window, 0)
