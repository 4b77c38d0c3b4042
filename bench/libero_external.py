#!/usr/bin/env python3
r"""LIBERO end to end through an external prior (issue #15), in one command.

The mission's VLA path: a policy on its own machine computes the latents and the base
chunks, and `dice serve` learns only the residual actor and the critic ensemble on
them (`prior.kind = "external"`, `dice_rl.vla`). Here the "VLA" is NOT a
vision-language model: it is a small client-side flow-matching policy
(`dice_rl.vla.TorchFlowPolicy`: a 256 x 256 `FlowMLP` behind a fixed normalisation of
the observation) on LIBERO's flat state observation (65 values for libero_object/0,
`dice_rl.envs.libero`), BC-pretrained in this process on noisy scripted-expert demos.
It stands in for pi0; the wire, the server and the loop are those a real VLA client
uses.

Run it from the main venv (torch); LIBERO runs in `.venv-libero`, which
`bash scripts/setup_libero.sh` makes:

    OMP_NUM_THREADS=1 .venv/bin/python bench/libero_external.py \
        --task libero/libero_object/0 --seed 0 --demos 20 --env-steps 20000 \
        --eval-every 5000 --eval-episodes 50 --num-envs 2 --out runs/libero-ext-s0

Steps:

1. `dice-rl demos generate` in `.venv-libero` (a subprocess, its progress bar on
   stderr): `--demos` successful scripted-expert episodes at `--demo-noise`, attempt i
   seeded `1000 * seed + i` (so from init states 0, 1, ...), to `OUT/demos.pb`. The env
   servers of step 3 start first and build LIBERO meanwhile.
2. The client's flow policy is pretrained here (`dice_rl.vla.pretrain_flow`,
   `--flow-steps`, seeded) on every `(s_t, a_{t:t+h})` of the demos; its encoder is
   `ObsNormalizer` (the demos' per-dimension mean and std, fixed), so the latents the
   agent sees are the normalised observations.
3. `dice serve` (`dice_rl.launch_server`: data dir `OUT/server`, log `OUT/server.log`),
   and `--num-envs` training plus `min(--num-envs, --eval-episodes)` evaluation env
   servers (`.venv-libero/bin/python -m dice_rl.serve_env --task ...`, logs
   `OUT/env-<i>.log`), each behind a `dice_rl.RemoteEnv`; one vector env per role
   (`AsyncVectorEnv` with more than one env, so the env servers step in parallel).
4. The agent: `--preset` (default `default+cpu-small`), then `dice_rl.finetune`'s
   `CPU_OVERRIDES` less its `pretrain.*` keys (the server trains no prior here),
   `seed`, `finetune.num_envs`, the policy's dims with `prior.kind = "external"` and
   M = `--proposals` cached proposals per state (`dice_rl.vla.external_overrides`),
   then the `-s` overrides. The demos go up with M proposals per state
   (`dice_rl.vla.upload_demos`); `Pretrain` fits the server's normaliser.
5. The prior is evaluated (`prior_only`: the client's base chunk from one latent, sent
   through the agent). Then until `--env-steps`: background training on, a
   `dice_rl.vla.VlaRunner` steps the training envs and pushes every step with M
   proposals per state, up to the next multiple of `--eval-every`; training off; the
   policy is evaluated in `best_of_n` (`act.k` client proposals per state, scored and
   corrected by the server) on the prior's episodes, a record is appended to
   `OUT/metrics.jsonl` and `OUT/curve.png` is redrawn. The last stdout line is one JSON
   summary.

Evaluation (`evaluate_external`): episode i starts from `reset(seed=i)`, LIBERO's init
state i (mod 50, `dice_rl.envs.libero`), and its act call c sends the K base chunks the
policy makes from the latents `dice_rl.evaluation.episode_noise(i, c, K)`. That is
`dice_rl.evaluation`'s scheme: an episode's outcome is a function of the weights and i
alone, whatever the number of eval envs, and the prior and the finetuned policy meet
the same starts and latents. (A `VlaRunner(push=False)` draws all envs' noise from one
Generator in act-call order: its episodes would depend on each other and on the number
of envs.) A task has 50 init states, so evaluation episodes and demos share them.

Records (`OUT/metrics.jsonl`, one per evaluation): `env_steps`, `grad_steps`,
`success`, `prior_success`, `eval_episodes`, `wall_s`, `train_success` /
`train_episodes` (training episodes that started and ended in the window),
`pushed_steps` (the runner's), `server_env_steps` (the agent's counter),
`policy_version`, `window_s`, `env_steps_per_s` (of the window, background training
on), `eval_s` and `learner` (means over the learner's last 100 gradient steps:
`actor/filter_rate`, `q/mean`, ...). The summary has the totals, `prior_success`,
`finetuned_success` and `timings` in seconds (`demos`, `flow_pretrain`, `startup`,
`upload_pretrain`, `prior_eval`, `train`, `eval`, `total`).

Seeds: the demos, the flow pretraining, the proposals' and the rollout's noise, the
training envs' init states and the evaluation are seeded. The background learner runs
on its own clock, so, as with `dice-rl finetune`, the gradient steps between two env
steps, and so the finetuned numbers, vary a little between runs. Every child process
(demo generator, env servers, vector-env workers, `dice serve`) is stopped on exit, on
an error, on Ctrl-C and on SIGTERM.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch
from dice_rl import tasks, vla
from dice_rl.client import Agent, format_overrides
from dice_rl.demos import Episode, load_episodes
from dice_rl.env_server import RemoteEnv
from dice_rl.envs.libero import parse_libero_task
from dice_rl.finetune import CPU_OVERRIDES, _Log, plot_curve, train_window
from dice_rl.server import find_binary, launch_server, read_listening_line
from dice_rl.vla import (
    FlowMLP,
    TorchFlowPolicy,
    VlaRunner,
    demo_chunks,
    external_overrides,
    pretrain_flow,
    upload_demos,
)
from torch import nn
from tqdm.auto import tqdm

REPO = Path(__file__).resolve().parents[1]
LIBERO_PYTHON = REPO / ".venv-libero" / "bin" / "python"
"""The LIBERO venv's interpreter (`bash scripts/setup_libero.sh` makes it)."""
DEMO_NOISE = 0.5
"""Default expert noise (std on the arm dimensions). On libero_object/0 the expert
succeeds about half the time at 0.5, and a flow prior on 20 such demos succeeded on 7
of the first 20 init states (seed 0): a mediocre prior with room to improve."""
ENV_START_TIMEOUT = 300.0
"""Seconds an env server may take to print its `listening on` line."""


class ObsNormalizer(nn.Module):
    """A fixed affine encoder, `(obs - mean) / std`: the client policy's latents.

    Args:
        obs: Observations [N, obs_dim] the statistics come from (the demos').
        min_std: Floor of each dimension's std: a dimension that hardly moved in the
            demos (a distractor object) is not blown up.
    """

    def __init__(self, obs: npt.NDArray[np.float32], min_std: float = 0.02) -> None:
        super().__init__()
        rows = torch.from_numpy(np.asarray(obs, dtype=np.float32))
        self.register_buffer("mean", rows.mean(0))
        self.register_buffer("std", rows.std(0).clamp_min(min_std))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Normalised observations, [S, obs_dim]."""
        return (obs - self.mean) / self.std


def make_policy(
    obs: npt.NDArray[np.float32], horizon: int, act_dim: int, seed: int
) -> TorchFlowPolicy:
    """The client's policy: a seeded 256 x 256 `FlowMLP` behind `ObsNormalizer(obs)`."""
    net = FlowMLP(obs.shape[-1], horizon, act_dim, hidden=(256, 256), seed=seed)
    return TorchFlowPolicy(net, encoder=ObsNormalizer(obs))


def _child_env() -> dict[str, str]:
    """This environment, one intra-op thread per child, gRPC's core logs quiet."""
    quiet = os.environ.get("GRPC_VERBOSITY", "ERROR")
    one = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return {**os.environ, **one, "GRPC_VERBOSITY": quiet}


@contextlib.contextmanager
def _child(
    cmd: Sequence[str], log: Path, **kwargs: Any
) -> Iterator[subprocess.Popen[str]]:
    """`cmd` as a child process, terminated (then killed) when the block exits.

    It runs in a session of its own, so the terminal's Ctrl-C reaches only this
    process, which then stops it. Its stderr is appended to `log`.
    """
    with log.open("a") as err:
        proc = subprocess.Popen(
            list(cmd),
            stderr=err,
            text=True,
            env=_child_env(),
            cwd=REPO,
            start_new_session=True,
            **kwargs,
        )
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def generate_demos(
    python: Path, task: str, episodes: int, noise: float, seed: int, out: Path
) -> tuple[list[Episode], dict[str, Any]]:
    """`dice-rl demos generate` in the LIBERO venv: the episodes, its JSON summary.

    Its progress bar and errors go to this process's stderr.

    Raises:
        RuntimeError: The generator failed.
    """
    cmd = [str(python), "-m", "dice_rl.cli", "demos", "generate", "--task", task]
    cmd += ["--episodes", str(episodes), "--noise", str(noise), "--seed", str(seed)]
    cmd += ["--out", str(out)]
    proc = subprocess.run(
        cmd, stdout=subprocess.PIPE, text=True, env=_child_env(), cwd=REPO, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(
            f"{' '.join(cmd)} exited {proc.returncode} (its stderr is above; a "
            "noisier expert fails more often: lower --demo-noise)"
        )
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    return load_episodes(out), summary


def _listening(proc: subprocess.Popen[str], log: Path) -> str:
    """The address an env server prints; an error with its log's end if it fails."""
    try:
        return read_listening_line(proc, ENV_START_TIMEOUT, f"env server ({log})")[0]
    except (RuntimeError, TimeoutError) as err:
        tail = log.read_text(errors="replace")[-3000:]
        raise RuntimeError(f"{err}; {log} ends:\n{tail}") from None


def _vector_env(addresses: Sequence[str]) -> gym.vector.VectorEnv:
    """The `RemoteEnv`s of `addresses` as one vector env, autoreset in the same step."""
    fns = [functools.partial(RemoteEnv, a) for a in addresses]
    mode = gym.vector.AutoresetMode.SAME_STEP
    if len(fns) > 1:  # a worker process per env: the env servers step in parallel
        return gym.vector.AsyncVectorEnv(fns, context="spawn", autoreset_mode=mode)
    return gym.vector.SyncVectorEnv(fns, autoreset_mode=mode)


@contextlib.contextmanager
def _closing(envs: gym.vector.VectorEnv) -> Iterator[gym.vector.VectorEnv]:
    """Closes `envs` after the block.

    Unwinding (an error, Ctrl-C) terminates an `AsyncVectorEnv`'s workers instead of
    waiting for them: a step may be half-read.
    """
    try:
        yield envs
    except BaseException:
        envs.close(terminate=True)
        raise
    envs.close()


def _raise_exit(signum: int, _frame: object) -> NoReturn:
    """SIGTERM handler: unwind like Ctrl-C, so that the children are stopped."""
    raise SystemExit(128 + signum)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The command line (see the module docstring); exits 2 on a bad option."""
    p = argparse.ArgumentParser(
        description="LIBERO end to end through an external (client-side) flow prior",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add = p.add_argument
    add("--task", default="libero/libero_object/0", help="libero/<suite>/<task>")
    add("--seed", type=int, default=0, help="seed of everything")
    add("--demos", type=int, default=20, help="successful expert demos")
    add("--demo-noise", type=float, default=DEMO_NOISE, help="expert noise std")
    add("--flow-steps", type=int, default=3000, help="flow pretraining steps")
    add("--flow-lr", type=float, default=1e-3, help="flow pretraining Adam lr")
    add("--horizon", type=int, default=4, help="steps per chunk (task.horizon)")
    add("--proposals", type=int, default=16, help="M, proposals kept per state")
    add("--env-steps", type=int, default=20000, help="online env steps (0: prior)")
    add("--eval-every", type=int, default=5000, help="env steps between evaluations")
    add("--eval-episodes", type=int, default=50, help="episodes per evaluation")
    add("--num-envs", type=int, default=2, help="training envs (and eval envs)")
    add("--preset", default="default+cpu-small", help="the agent's config preset")
    add("-s", "--set", action="append", default=[], metavar="KEY=VALUE",
        help="config override (repeatable, applied last)")  # fmt: skip
    add("--out", type=Path, default=None, help="default: runs/libero-ext-s<seed>")
    add("--libero-python", type=Path, default=LIBERO_PYTHON, help="LIBERO's python")
    add("--quiet", action="store_true", help="quiet (but the demo generator's bar)")
    args = p.parse_args(argv)
    positive = ("demos", "flow_steps", "horizon", "proposals", "num_envs")
    positive += ("eval_every", "eval_episodes")
    low = [f"--{k.replace('_', '-')}" for k in positive if getattr(args, k) < 1]
    if low or args.env_steps < 0:
        p.error(f"{', '.join(low) or '--env-steps'}: expected >= 1 (--env-steps >= 0)")
    family, name = tasks.parse_task(args.task)
    if family != "libero":
        p.error(f"--task: expected libero/<suite>/<task>, got {args.task!r}")
    try:
        parse_libero_task(name)
    except ValueError as err:
        p.error(f"--task: {err}")
    if not args.libero_python.is_file():
        p.error(
            f"no LIBERO venv ({args.libero_python} is missing): make it with "
            "`bash scripts/setup_libero.sh` (about 45 s)"
        )
    try:
        find_binary()  # before minutes of demos, not after
    except FileNotFoundError as err:
        p.error(str(err))
    args.out = args.out or Path("runs") / f"libero-ext-s{args.seed}"
    if (args.out / "metrics.jsonl").exists():
        p.error(f"--out {args.out} holds a run (metrics.jsonl): pass another --out")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command (see the module docstring); returns the exit status."""
    args = parse_args(argv)
    signal.signal(signal.SIGTERM, _raise_exit)
    torch.set_num_threads(1)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    log, t0 = _Log(out / "log.txt", args.quiet), time.perf_counter()
    timings: dict[str, float] = {}

    def lap(key: str, since: float) -> float:
        """Adds the seconds since `since` to `timings[key]`; returns now."""
        now = time.perf_counter()
        timings[key] = round(timings.get(key, 0.0) + now - since, 3)
        return now

    n_train = args.num_envs if args.env_steps > 0 else 0
    n_eval = min(args.num_envs, args.eval_episodes)
    records: list[dict[str, Any]] = []
    with contextlib.ExitStack() as stack:
        # The env servers build LIBERO while the demos roll out.
        serve = [str(args.libero_python), "-m", "dice_rl.serve_env"]
        serve += ["--task", args.task, "--addr", "127.0.0.1:0"]
        env_logs = [out / f"env-{i}.log" for i in range(n_train + n_eval)]
        procs = [
            stack.enter_context(_child(serve, path, stdout=subprocess.PIPE))
            for path in env_logs
        ]
        t = time.perf_counter()
        demos, gen = generate_demos(
            args.libero_python,
            args.task,
            args.demos,
            args.demo_noise,
            1000 * args.seed,
            out / "demos.pb",
        )
        demo_steps = sum(len(e) for e in demos)
        log(
            f"demos: {len(demos)} of {gen['attempts']} expert episodes at noise "
            f"{args.demo_noise}, {demo_steps} steps"
        )
        t = lap("demos", t)

        obs, chunks = demo_chunks(demos, args.horizon)
        policy = make_policy(obs, args.horizon, int(chunks.shape[-1]), args.seed)
        bar = tqdm(
            total=args.flow_steps, desc="flow prior", unit="step", disable=args.quiet
        )
        with bar:
            losses = pretrain_flow(
                policy,
                obs,
                chunks,
                steps=args.flow_steps,
                lr=args.flow_lr,
                seed=args.seed,
                callback=lambda _step, _loss: bar.update(1),
            )
        first, last = np.mean(losses[:50]), np.mean(losses[-50:])
        log(f"flow prior: {args.flow_steps} steps, loss {first:.4f} -> {last:.4f}")
        t = lap("flow_pretrain", t)

        server_log = stack.enter_context((out / "server.log").open("a"))
        server = launch_server(out / "server", threads=1, stderr=server_log)
        stack.enter_context(server)
        addresses = [_listening(p, f) for p, f in zip(procs, env_logs, strict=True)]
        train_envs = None
        if n_train:
            train_envs = stack.enter_context(_closing(_vector_env(addresses[:n_train])))
        eval_envs = stack.enter_context(_closing(_vector_env(addresses[n_train:])))
        t = lap("startup", t)

        config = {k: v for k, v in CPU_OVERRIDES.items() if "pretrain." not in k}
        config.update({"seed": args.seed, "finetune.num_envs": args.num_envs})
        config.update(external_overrides(policy, proposals=args.proposals))
        overrides = [*format_overrides(config), *args.set]
        agent = Agent.create(server.address, args.preset, overrides)
        stack.enter_context(agent)
        (out / "config.toml").write_text(agent.info.config_toml)
        log(f"agent {agent.agent_id}: {args.preset} {' '.join(overrides)}")
        up = upload_demos(agent, policy, demos, seed=args.seed)
        agent.pretrain(progress=False)  # an external prior: fits the normaliser only
        log(f"uploaded {up.episodes} demos, {up.steps} steps, M = {args.proposals}")
        t = lap("upload_pretrain", t)

        outcomes = vla.evaluate_episodes(
            agent, policy, eval_envs, "prior_only", args.eval_episodes
        )
        prior = float(outcomes.mean())
        log(f"prior success {prior:.3f} over {args.eval_episodes} episodes")
        t = lap("prior_eval", t)

        done, success = 0, None
        if train_envs is not None:
            act_seed, reset_seed = 10_000 * args.seed, 10_000 * (args.seed + 1)
            runner = VlaRunner(
                train_envs, agent, policy, noise_seed=args.seed, act_seed=act_seed
            )
            chunk = args.num_envs * agent.horizon
            title = f"{args.task} (seed {args.seed}), external flow prior"
            bar = tqdm(
                total=args.env_steps, desc="finetune", unit="step", disable=args.quiet
            )
            stack.enter_context(bar)
            while done < args.env_steps:
                target = (done // args.eval_every + 1) * args.eval_every
                target = min(target, args.env_steps)
                agent.set_background_training(True)
                start, episodes0 = done, len(runner.episodes)
                for _ in range(math.ceil((target - done) / chunk)):
                    runner.run(1, seed=reset_seed if runner.act_calls == 0 else None)
                    bar.update(runner.env_steps - done)
                    done = runner.env_steps
                agent.set_background_training(False)
                window_s = time.perf_counter() - t
                t = lap("train", t)
                window = runner.episodes[episodes0:]
                train_success, train_episodes = train_window(window, start)
                outcomes = vla.evaluate_episodes(
                    agent, policy, eval_envs, "best_of_n", args.eval_episodes
                )
                success = float(outcomes.mean())
                eval_s = time.perf_counter() - t
                t = lap("eval", t)
                stats = agent.stats()
                learner = {k: round(v, 6) for k, v in sorted(stats.losses.items())}
                record = {
                    "env_steps": done,
                    "grad_steps": int(stats.counters.grad_steps),
                    "success": success,
                    "prior_success": prior,
                    "eval_episodes": args.eval_episodes,
                    "wall_s": round(t - t0, 3),
                    "train_success": train_success,
                    "train_episodes": train_episodes,
                    "pushed_steps": runner.pushed_steps,
                    "server_env_steps": int(stats.counters.env_steps),
                    "policy_version": int(stats.counters.policy_version),
                    "window_s": round(window_s, 3),
                    "env_steps_per_s": round((done - start) / window_s, 2),
                    "eval_s": round(eval_s, 3),
                    "learner": learner,
                }
                records.append(record)
                with (out / "metrics.jsonl").open("a") as f:
                    f.write(json.dumps(record) + "\n")
                plot_curve(out, records, prior, title)
                log(
                    f"eval @ {done} env steps: success {success:.3f} (prior "
                    f"{prior:.3f}), {record['grad_steps']} grad steps, "
                    f"{record['env_steps_per_s']} env steps/s, eval {eval_s:.0f} s"
                )
        stats = agent.stats()
    timings["total"] = round(time.perf_counter() - t0, 3)
    summary = {
        "task": args.task,
        "seed": args.seed,
        "prior_success": prior,
        "finetuned_success": success,
        "env_steps": done,
        "grad_steps": int(stats.counters.grad_steps),
        "pushed_steps": records[-1]["pushed_steps"] if records else 0,
        "server_env_steps": int(stats.counters.env_steps),
        "eval_episodes": args.eval_episodes,
        "demos": len(demos),
        "demo_attempts": int(gen["attempts"]),
        "demo_steps": demo_steps,
        "demo_noise": args.demo_noise,
        "num_envs": args.num_envs,
        "wall_s": timings["total"],
        "timings": timings,
        "out": os.fspath(out),
    }
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:  # the children are stopped by now
        print("interrupted", file=sys.stderr)
        sys.exit(130)
