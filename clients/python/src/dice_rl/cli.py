"""`dice-rl`: demonstration files, imported priors, finetuning runs and analyses.

Subcommands (run `dice-rl demos SUBCOMMAND --help` for every option):

- `dice-rl demos generate --task robosuite/lift --episodes 50 --noise 0.05 --seed 0
  --out lift.hdf5`: roll out the task's scripted expert (episode attempt i is seeded
  with SEED + i), keep the successful episodes (all with `--keep-failures`), write them in
  robomimic's HDF5 layout; prints a one-line JSON summary. `--episodes` and `--noise`
  default to `dice-rl finetune`'s `--demo-episodes` and `--demo-noise` (25, 0.3).
- `dice-rl demos upload FILE --server HOST:PORT (--agent ID | --create PRESET [-s k=v])`:
  upload a `.hdf5` or `.pb` demo file to an agent (`--create` makes one whose obs/act dims
  come from the file). For an agent with cameras (`-s vision.cameras=[...]`) the images of
  an `.hdf5` file are read from the image keys of those names (e.g. `agentview_image`;
  `--obs-keys robot0_eef_pos,robot0_eef_quat,robot0_gripper_qpos` picks the proprio).
- `dice-rl demos convert IN OUT`: between `.hdf5` (robomimic) and `.pb` (`dice demos`).
- `dice-rl demos extract IN OUT --task robosuite/lift`: observations for a raw robosuite
  file (`data/demo_N/states` and `actions`, no `obs`) by replaying its states in the task's
  env, each demo cut at its success step (`dice_rl.extract`); prints a JSON summary.
- `dice-rl demos info FILE`: episodes, steps, dims, successes, env_args (JSON).
- `dice-rl finetune --task robosuite/lift [--num-envs 4 --env-steps 20000 ...]`: demos ->
  pretrain -> online finetuning with evaluations, metrics, checkpoints, a learning curve
  (`dice_rl.finetune`; `--resume` continues a run; TensorBoard files in OUT/tb unless
  `--no-tensorboard`; `--video N` keeps MP4s of N episodes per evaluation; `--obs pixels`
  a pixel agent on the task's camera images and proprio, robosuite tasks).

`dice-rl --version` prints the package version; every subcommand's `--help` shows the
defaults and the environment variables it reads.

Example:
    .. code-block:: console

        $ dice-rl demos generate --task robosuite/lift --episodes 2 --noise 0 --out lift.hdf5
        {"episodes": 2, "attempts": 2, "success_rate": 1.0, "steps": 231, ...}
        $ dice-rl demos upload lift.hdf5 --server 127.0.0.1:50051 --create cpu-small

    >>> from dice_rl.cli import build_parser
    >>> args = build_parser().parse_args(["demos", "info", "lift.hdf5"])
    >>> args.action, args.file
    ('info', 'lift.hdf5')
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from dice_rl import __version__, analyze, finetune, tasks
from dice_rl.client import format_overrides
from dice_rl.demos import Episode, _atomic_file, _check_output, load_episodes, save_episodes
from dice_rl.errors import DiceError
from dice_rl.expert_rollout import rollout, rollout_images
from dice_rl.robomimic import (
    ENV_TYPE_GYM,
    ENV_TYPE_ROBOSUITE,
    ROBOMIMIC_LOW_DIM_KEYS,
    is_hdf5,
    read_hdf5_images,
    read_hdf5_layout,
    write_hdf5,
)

__all__ = ["build_parser", "env_args_for", "main", "obs_keys_for", "rollout"]

# robosuite environment names of the task ids (robomimic's env_args["env_name"]).
ROBOSUITE_NAMES = {"lift": "Lift", "can": "PickPlaceCan", "square": "NutAssemblySquare"}


class CliError(Exception):
    """A failure reported as `dice-rl: error: MESSAGE` with exit status 2."""


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Appends `(default: X)` to each option's help; descriptions and epilogs as written.

    Options whose default is None, False or empty (flags, "not given") get no suffix:
    their help says what leaving them out means.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        default = action.default
        if default is None or default is False or default == []:
            return action.help
        return super()._get_help_string(action)


# What each subcommand reads from the environment (`os.environ` in dice_rl), for --help.
_CREDENTIAL_VARS = """\
  DICE_TOKEN        bearer token sent to the server
  DICE_TLS_CA       PEM file: the CA of the server's certificate (turns TLS on)
  DICE_TLS_CERT     PEM file: a client certificate (mutual TLS, with DICE_TLS_KEY)
  DICE_TLS_KEY      PEM file: its private key"""
_SERVER_VARS = """\
  DICE_BIN          the `dice` binary of the local server (else the platform wheel's
                    dice_rl/bin/dice, $CARGO_TARGET_DIR/release/dice, this checkout's
                    target/release/dice, `dice` on PATH)
  CARGO_TARGET_DIR  where to look for release/dice when DICE_BIN is unset
  RUST_LOG          log filter of the local server, e.g. debug (default info; the log
                    goes to OUT/server.log)"""
_NO_VARS = """\
environment variables: none (DICE_TOKEN and DICE_TLS_* are read by `demos upload` and
`finetune --server`; DICE_BIN, CARGO_TARGET_DIR and RUST_LOG by `finetune`)"""
_UPLOAD_ENV = f"environment variables (read when set):\n{_CREDENTIAL_VARS}"
_FINETUNE_ENV = (
    f"environment variables (read when set):\n{_CREDENTIAL_VARS}\n"
    "                    (the four above with --server only)\n"
    f"{_SERVER_VARS}"
)
_TOP_ENV = (
    "environment variables (read when set):\n"
    f"{_CREDENTIAL_VARS}\n"
    "                    (these four: `demos upload`, `finetune --server`)\n"
    f"{_SERVER_VARS}\n"
    "                    (these three: `finetune` without --server)"
)


def env_args_for(task: str, env: Any) -> dict[str, Any]:
    """The robomimic `env_args` of `task`, plus `dice_task` (the task id).

    robosuite tasks get type 1 with the adapter's `robosuite.make` settings (Panda,
    BASIC composite controller with the OSC_POSE arm, state observations, sparse reward);
    Meta-World and Gymnasium tasks type 2 with the env name as `env_name` (Meta-World's with
    the adapter's `horizon` in `env_kwargs`).

    Args:
        task: Task id, `family/name`.
        env: The env made by `make_env(task)`.
    """
    family, name = tasks.parse_task(task)
    if family != "robosuite":
        kwargs = {"horizon": int(env.unwrapped.horizon)} if family == "metaworld" else {}
        return {"env_name": name, "type": ENV_TYPE_GYM, "env_kwargs": kwargs, "dice_task": task}
    import robosuite

    unwrapped = env.unwrapped
    spec = getattr(unwrapped, "spec_", None)
    kwargs: dict[str, Any] = {
        "robots": ["Panda"], "has_renderer": False, "has_offscreen_renderer": False,
        "use_camera_obs": False, "use_object_obs": True, "reward_shaping": False,
        "hard_reset": False, "ignore_done": True, "control_freq": 20,
        "horizon": int(getattr(unwrapped, "horizon", 0)) or None,
        "controller_configs": robosuite.load_composite_controller_config(controller="BASIC"),
    }  # fmt: skip
    return {
        "env_name": getattr(spec, "env_name", None) or ROBOSUITE_NAMES.get(name, name),
        "type": ENV_TYPE_ROBOSUITE,
        "env_kwargs": kwargs,
        "env_version": robosuite.__version__,
        "dice_task": task,
    }


def obs_keys_for(task: str, obs_dim: int) -> dict[str, slice] | None:
    """Robomimic's low-dim keys over the flat observation of a robosuite task, else None.

    The robosuite adapter's vector is robomimic's `robot0_eef_pos, robot0_eef_quat,
    robot0_gripper_qpos, object` concatenated (`dice_rl.envs.robosuite`).

    Args:
        task: Task id.
        obs_dim: Length of its flat observation.
    """
    if tasks.parse_task(task)[0] != "robosuite":
        return None
    bounds = [0, 3, 7, 9, obs_dim]
    spans = zip(ROBOMIMIC_LOW_DIM_KEYS, bounds[:-1], bounds[1:], strict=True)
    return {key: slice(a, b) for key, a, b in spans}


def _read(path: str, obs_keys: Sequence[str] | None = None) -> tuple[list[Episode], dict]:
    """Episodes and HDF5 metadata (`env_args`, `obs_keys`) of a `.hdf5` or `.pb` file."""
    if not Path(path).is_file():
        raise CliError(f"{path}: no such file")
    if is_hdf5(path):
        episodes, env_args, layout = read_hdf5_layout(path, obs_keys=obs_keys)
        return episodes, {"env_args": env_args, "obs_keys": layout}
    if obs_keys:
        raise CliError(f"{path}: --obs-keys only applies to .hdf5 files")
    return load_episodes(path), {}


def _dims(path: str, episodes: Sequence[Episode]) -> tuple[int, int]:
    if not episodes:
        raise CliError(f"{path}: no episodes")
    return int(episodes[0].obs.shape[-1]), int(episodes[0].actions.shape[-1])


def _demo_file(path: str, flag: str) -> str:
    """`path` if its suffix names a demo format and a file can be written there.

    .hdf5 / .h5: robomimic; .pb: dice.v1.Episode. Checked before any work, so a missing
    folder fails at once (not after every rollout).
    """
    if not (is_hdf5(path) or Path(path).suffix.lower() == ".pb"):
        raise CliError(
            f"{flag}: expected a .hdf5 / .h5 (robomimic layout) or .pb (dice.v1.Episode) file "
            f"name, got {path!r}"
        )
    try:
        _check_output(path)
    except OSError as err:
        raise CliError(f"{flag}: {err}") from None
    return path


def _write(path: str, episodes: Sequence[Episode], **hdf5: Any) -> None:
    """Writes `episodes` in the format `path`'s suffix names, atomically."""
    if is_hdf5(path):
        write_hdf5(path, episodes, **hdf5)
        return
    with _atomic_file(path) as tmp:
        save_episodes(tmp, episodes)


def _generate(args: argparse.Namespace) -> int:
    if args.episodes < 1:
        raise CliError("--episodes must be at least 1")
    _demo_file(args.out, "--out")
    tasks.check_task(args.task, "--task")
    if is_hdf5(args.out):
        tasks.require_packages("h5py")
    pixels = args.obs == "pixels"
    if pixels and (tasks.parse_task(args.task)[0] != "robosuite" or not is_hdf5(args.out)):
        raise CliError("--obs pixels: robosuite tasks only, to an .hdf5 / .h5 --out")
    max_attempts = args.max_attempts or 4 * args.episodes + 10
    env = tasks.make_env(args.task, **({"obs": "pixels"} if pixels else {}))
    kept: list[Episode] = []
    states: list[np.ndarray | None] = []
    images: list[dict[str, np.ndarray]] = []
    attempts = successes = 0
    start = time.perf_counter()
    try:
        expert = tasks.make_expert(args.task, args.noise)
        with tqdm(total=args.episodes, desc=f"demos {args.task}", unit="ep") as bar:
            while len(kept) < args.episodes and attempts < max_attempts:
                episode, success, sim_states, frames = rollout_images(
                    env, expert, args.seed + attempts
                )
                attempts += 1
                successes += success
                if success or args.keep_failures:
                    kept.append(episode)
                    states.append(sim_states)
                    images.append(frames)
                    bar.update(1)
                bar.set_postfix(attempts=attempts)
        if len(kept) < args.episodes:
            raise CliError(
                f"{args.task}: {len(kept)} of {args.episodes} episodes kept after "
                f"{attempts} attempts (raise --max-attempts or lower --noise)"
            )
        env_args = env_args_for(args.task, env)
        env_args["env_kwargs"].update(getattr(env.unwrapped, "pixel_kwargs", {}))
    finally:
        env.close()
    obs_keys = obs_keys_for(args.task, int(kept[0].obs.shape[-1]))
    has_states = all(s is not None for s in states)
    _write(
        args.out, kept, env_args=env_args, obs_keys=obs_keys,
        states=states if has_states else None, **({"images": images} if pixels else {}),
    )  # fmt: skip
    summary = {
        "episodes": len(kept),
        "attempts": attempts,
        "success_rate": successes / attempts,
        "steps": sum(len(e) for e in kept),
        "wall_s": round(time.perf_counter() - start, 3),
        "out": os.fspath(args.out),
    }
    print(json.dumps(summary), flush=True)
    return 0


def _count_success(episodes: Sequence[Episode]) -> int:
    return sum(e.terminated for e in episodes)


def _upload(args: argparse.Namespace) -> int:
    from dice_rl.client import Agent
    from dice_rl.credentials import Credentials

    creds = Credentials.from_env()
    episodes, _ = _read(args.file, args.obs_keys)
    obs_dim, act_dim = _dims(args.file, episodes)
    if args.create is not None:
        overrides = [f"task.obs_dim={obs_dim}", f"task.act_dim={act_dim}", *args.set]
        agent = Agent.create(
            args.server, args.create, overrides, agent_id=args.agent, credentials=creds
        )
    else:
        if args.set:
            raise CliError("-s/--set needs --create (it configures a new agent)")
        agent = Agent(args.server, args.agent, credentials=creds)
    try:
        if (agent.obs_dim, agent.act_dim) != (obs_dim, act_dim):
            raise CliError(
                f"{args.file}: obs/act dims ({obs_dim}, {act_dim}) but agent "
                f"{agent.agent_id!r} expects ({agent.obs_dim}, {agent.act_dim})"
            )
        cameras = list(agent.cameras)
        if cameras and is_hdf5(args.file) and not any(ep.images for ep in episodes):
            # An agent with cameras: its camera names are the file's image keys.
            frames = read_hdf5_images(args.file, keys=cameras)
            for ep, images in zip(episodes, frames, strict=True):
                ep.images = images
        bar = tqdm(episodes, desc=f"upload {agent.agent_id}", unit="ep")
        try:
            result = agent.upload_demos(bar)
        finally:
            bar.close()
    except BaseException:
        if args.create is not None:  # made for this upload: do not leave it behind
            agent.delete()
        raise
    finally:
        agent.close()
    print(json.dumps({"agent": agent.agent_id, **dataclasses.asdict(result)}), flush=True)
    return 0


def _convert(args: argparse.Namespace) -> int:
    _demo_file(args.output, "output")
    episodes, meta = _read(args.input, args.obs_keys)
    env_args = args.env_args if args.env_args is not None else meta.get("env_args", {})
    _write(args.output, episodes, env_args=env_args, obs_keys=meta.get("obs_keys"))
    steps = sum(len(e) for e in episodes)
    print(json.dumps({"episodes": len(episodes), "steps": steps, "out": args.output}))
    return 0


def _extract(args: argparse.Namespace) -> int:
    from dice_rl.extract import extract_demos

    family, _ = tasks.check_task(args.task, "--task")
    if family != "robosuite":
        raise CliError(
            f"--task: extract replays robosuite states; expected robosuite/<lift|can|square>, "
            f"got {args.task!r}"
        )
    _demo_file(args.output, "output")
    tasks.require_packages("h5py")
    if not Path(args.input).is_file():
        raise CliError(f"{args.input}: no such file")
    start = time.perf_counter()
    env = tasks.make_env(args.task)
    try:
        result = extract_demos(args.input, env, keep_failures=args.keep_failures)
        env_args = env_args_for(args.task, env)
    finally:
        env.close()
    if not result.episodes:
        raise CliError(
            f"{args.input}: none of the {result.total} demos reaches success in {args.task} "
            "(--keep-failures keeps them)"
        )
    obs_keys = obs_keys_for(args.task, int(result.episodes[0].obs.shape[-1]))
    _write(args.output, result.episodes, env_args=env_args, obs_keys=obs_keys, states=result.states)
    summary = {
        **result.summary(),
        "wall_s": round(time.perf_counter() - start, 3),
        "out": os.fspath(args.output),
    }
    print(json.dumps(summary), flush=True)
    return 0


def _info(args: argparse.Namespace) -> int:
    episodes, meta = _read(args.file)
    obs_dim, act_dim = _dims(args.file, episodes)
    info: dict[str, Any] = {
        "file": args.file,
        "format": "hdf5" if is_hdf5(args.file) else "pb",
        "episodes": len(episodes),
        "steps": sum(len(e) for e in episodes),
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "successes": _count_success(episodes),
        "mean_return": float(np.mean([e.rewards.sum() for e in episodes])),
    }
    if meta:
        info["obs_keys"] = {k: s.stop - s.start for k, s in meta["obs_keys"].items()}
        info["env_args"] = meta["env_args"]
    print(json.dumps(info, indent=2))
    return 0


def _env_args(text: str) -> dict[str, Any]:
    """`--env-args`: a JSON object (robomimic's env_args)."""
    try:
        value = json.loads(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"expected a JSON object (robomimic's env_args), got {text!r}: not JSON ({err})"
        ) from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(
            f"expected a JSON object (robomimic's env_args), got {text!r} (a JSON "
            f"{type(value).__name__})"
        )
    return value


def _keys(text: str) -> list[str]:
    """`--obs-keys`: comma-separated keys, or `robomimic` for `ROBOMIMIC_LOW_DIM_KEYS`."""
    if text == "robomimic":
        return list(ROBOMIMIC_LOW_DIM_KEYS)
    return [k for k in text.split(",") if k]


def build_parser() -> argparse.ArgumentParser:
    """The `dice-rl` argument parser."""
    fmt = _HelpFormatter
    parser = argparse.ArgumentParser(
        prog="dice-rl", description=__doc__.split("\n")[0], epilog=_TOP_ENV, formatter_class=fmt
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    top = parser.add_subparsers(dest="command", required=True)
    demos = top.add_parser(
        "demos", help="demonstration files", epilog=_TOP_ENV, formatter_class=fmt
    ).add_subparsers(dest="action", required=True)
    keys_help = (
        "observation keys of an .hdf5 file, comma separated, in flat-vector order; "
        "`robomimic`: robot0_eef_pos,robot0_eef_quat,robot0_gripper_qpos,object (the "
        "robosuite adapter's vector)"
    )

    g = demos.add_parser(
        "generate", help="roll out a task's scripted expert", epilog=_NO_VARS,
        description="Roll out a task's scripted expert and write the kept episodes.\n\n"
        "--episodes and --noise default to `dice-rl finetune`'s --demo-episodes and\n"
        "--demo-noise: both make the same demos unless told otherwise.",
        formatter_class=fmt,
    )  # fmt: skip
    g.add_argument("--task", required=True, help="task id, e.g. robosuite/lift")
    g.add_argument(
        "--episodes", type=int, default=finetune.DEMO_EPISODES,
        help="episodes to keep (default: finetune's --demo-episodes, %(default)s)",
    )  # fmt: skip
    g.add_argument(
        "--noise", type=float, default=finetune.DEMO_NOISE,
        help="expert action noise, std on the arm dimensions; 0: clean demos "
        "(default: finetune's --demo-noise, %(default)s)",
    )  # fmt: skip
    g.add_argument("--seed", type=int, default=0, help="attempt i is seeded SEED + i")
    g.add_argument(
        "--out", required=True,
        help="output file: .hdf5 / .h5 (robomimic layout, sim states) or .pb (dice.v1.Episode)",
    )  # fmt: skip
    g.add_argument("--keep-failures", action="store_true", help="keep unsuccessful episodes")
    g.add_argument(
        "--obs", choices=("state", "pixels"), default="state",
        help="pixels: robosuite camera images too (agentview, eye-in-hand; .hdf5 only)",
    )  # fmt: skip
    g.add_argument("--max-attempts", type=int, default=None, help="default 4 * episodes + 10")
    g.set_defaults(run=_generate)

    u = demos.add_parser(
        "upload", help="upload a .hdf5 or .pb file to an agent", epilog=_UPLOAD_ENV,
        formatter_class=fmt,
    )  # fmt: skip
    u.add_argument("file")
    u.add_argument("--server", required=True, help="host:port of `dice serve`")
    u.add_argument("--agent", help="agent id (with --create: the id to give it)")
    u.add_argument("--create", metavar="PRESET", help="create the agent from this preset")
    u.add_argument(
        "-s", "--set", action="append", default=[], metavar="KEY=VALUE",
        help="config override of the created agent (repeatable)",
    )  # fmt: skip
    u.add_argument("--obs-keys", type=_keys, default=None, help=keys_help)
    u.set_defaults(run=_upload)

    c = demos.add_parser(
        "convert", help="convert between .hdf5 and .pb", epilog=_NO_VARS, formatter_class=fmt
    )
    c.add_argument("input")
    c.add_argument("output")
    c.add_argument("--obs-keys", type=_keys, default=None, help=keys_help)
    c.add_argument(
        "--env-args", type=_env_args, default=None,
        help="env_args of an .hdf5 output, a JSON object (default: the input's)",
    )  # fmt: skip
    c.set_defaults(run=_convert)

    x = demos.add_parser(
        "extract", help="observations for a raw robosuite file (states, no obs)",
        description="Replay the states of a raw robosuite file (data/demo_N/states, actions,\n"
        "model_file: robosuite's DataCollectionWrapper, collect_human_demonstrations.py)\n"
        "in the task's env and write the observations the env returns there, in\n"
        "robomimic's layout; every demo ends at the step the env's success check first\n"
        "holds.",
        epilog=_NO_VARS, formatter_class=fmt,
    )  # fmt: skip
    x.add_argument("input", help="raw robosuite .hdf5 file")
    x.add_argument("output", help="output file: .hdf5 / .h5 (robomimic layout, sim states) or .pb")
    x.add_argument(
        "--task", required=True, help="robosuite/lift, robosuite/can or robosuite/square"
    )
    x.add_argument(
        "--keep-failures", action="store_true",
        help="keep demos that never reach success (whole, not terminated)",
    )  # fmt: skip
    x.set_defaults(run=_extract)

    i = demos.add_parser("info", help="summarise a demo file", epilog=_NO_VARS, formatter_class=fmt)
    i.add_argument("file")
    i.set_defaults(run=_info)

    priors = top.add_parser(
        "priors", help="bring a prior trained in PyTorch", formatter_class=fmt
    ).add_subparsers(dest="action", required=True)
    im = priors.add_parser(
        "import", help="convert a PyTorch prior into a folder an agent loads",
        description=_IMPORT_DOC, epilog=_NO_VARS, formatter_class=fmt,
    )  # fmt: skip
    im.add_argument("src", help="TorchScript file, or a torch.save'd ResMlpFlow state dict")
    im.add_argument(
        "out", help="new or empty folder to write (prior weights, normalizer.json, prior.toml); "
        "an existing one with files in it is refused, never overwritten",
    )  # fmt: skip
    im.add_argument("--normalizer", default=None, help="JSON normalisation statistics")
    im.add_argument(
        "--kind", choices=("flow", "diffusion"), default="flow",
        help="the sampler the server integrates the net with",
    )  # fmt: skip
    im.add_argument(
        "--sample-steps", type=int, default=None,
        help="prior.sample_steps (default: the preset's)",
    )  # fmt: skip
    im.add_argument(
        "--trusted", action="store_true",
        help="unpickle a state dict fully (numpy arrays in it; runs code: trusted files only)",
    )  # fmt: skip
    im.set_defaults(run=_import_prior)

    f = top.add_parser(
        "finetune", help="pretrain on demos, finetune online, evaluate, plot",
        description=finetune.__doc__, epilog=_FINETUNE_ENV, formatter_class=fmt,
    )  # fmt: skip
    finetune.add_arguments(f)
    f.set_defaults(run=finetune.run)

    a = top.add_parser(
        "analyze", help="will this prior finetune? coverage, bad-sample entropy, sharpening",
        description=analyze.__doc__, epilog=_FINETUNE_ENV, formatter_class=fmt,
    )  # fmt: skip
    analyze.add_arguments(a)
    a.set_defaults(run=_analyze)
    return parser


def _analyze(args: argparse.Namespace) -> int:
    """`dice-rl analyze` (`dice_rl.analyze.run`)."""
    return analyze.run(args)


_IMPORT_DOC = """Converts a prior trained in PyTorch into a folder a dice agent loads.

SRC is a TorchScript module whose forward(t [N], obs [N, obs_dim], x [N, h*A]) returns the
velocity (flow) or noise estimate (diffusion) on normalised values, or a torch.save'd state
dict of dice_rl.priors.ResMlpFlow (bare, or under 'state_dict', 'model' or 'ema'). The
normalisation statistics come from --normalizer or the checkpoint's 'normalizer' entry:
{"obs": {"lo", "hi"}, "act": {"lo", "hi"}} or obs_min / obs_max / action_min / action_max,
checked here (with a state dict, against its sizes: obs_dim obs bounds, act_dim act
bounds, act_dim a divisor of its h*A). OUT must be new or empty: an existing folder with
files in it is refused, never overwritten; everything is written next to it first and
renamed into place, so a bad input leaves nothing behind.
Then: dice-rl finetune --prior OUT ..., or Agent.create(..., prior_overrides(OUT)).
"""


def _import_prior(args: argparse.Namespace) -> int:
    from .priors import import_prior

    overrides = import_prior(
        args.src, args.out, normalizer=args.normalizer, kind=args.kind,
        sample_steps=args.sample_steps, trusted=args.trusted,
    )  # fmt: skip
    print(f"wrote {args.out}: " + " ".join(format_overrides(overrides)))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Runs `dice-rl`; returns the exit status (errors go to stderr).

    Args:
        argv: Arguments after the program name (None: `sys.argv[1:]`).
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.run is _upload and args.agent is None and args.create is None:
        parser.error("demos upload: give --agent ID or --create PRESET")
    # SIGTERM unwinds like Ctrl-C, so `finally` blocks stop the local server and the envs.
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _raise_exit)
    try:
        return int(args.run(args))
    except (CliError, DiceError, ValueError, OSError, ImportError) as err:
        # One line and exit status 2, as argparse does for a bad command line.
        print(f"dice-rl: error: {err}", file=sys.stderr)
        return 2
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _raise_exit(signum: int, _frame: object) -> None:
    raise SystemExit(128 + signum)


if __name__ == "__main__":
    sys.exit(main())
