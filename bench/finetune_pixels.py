#!/usr/bin/env python3
"""What `dice-rl finetune --obs pixels` spends per phase: a pretraining step, an online env
step, an evaluation episode (issue #17).

The pieces `dice-rl finetune` runs, with its config (`--preset lift`, `--size cpu-small`,
`CPU_OVERRIDES`, `PIXEL_OVERRIDES`, `PIXEL_CPU_OVERRIDES`, the vision overrides read from
the env), on a local `dice serve`:

1. `--demos` scripted-expert demos with images (noise `--demo-noise`), uploaded;
2. `--pretrain-steps` pretraining steps (encoder and flow network, batch 64): wall
   seconds per step, timed over the stream after its first progress message;
3. `--env-steps` online steps of `VectorRunner` on `--num-envs` subprocess pixel envs with
   background training on, as the finetuning loop runs them: wall seconds per env step
   (render, act with images, push with images; the learner shares the cores), and the
   gradient steps taken meanwhile;
4. an evaluation of `--eval-episodes` best-of-N episodes on `min(num_envs, episodes)`
   envs, training paused: wall seconds per episode, and the env steps it ran.

`--obs state` times the same for the state observations (no images, no encoder). The
numbers are wall-clock on whatever else the machine runs: say what that was. The last
line is JSON.

    OMP_NUM_THREADS=1 .venv/bin/python bench/finetune_pixels.py [--obs pixels] \\
        [--pretrain-steps 60] [--env-steps 160] [--eval-episodes 2] [-s vision.width=16]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

from dice_rl import Agent, VectorRunner, launch_server, tasks
from dice_rl import finetune as ft
from dice_rl.evaluation import evaluate_recorded


class _Counting:
    """Forwards to a vector env, counting the env steps it executes."""

    def __init__(self, envs: Any) -> None:
        self.envs, self.env_steps = envs, 0

    def step(self, actions: Any) -> Any:
        self.env_steps += self.envs.num_envs
        return self.envs.step(actions)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.envs, name)


def main() -> None:
    """Runs the four phases and prints their costs as JSON (last line)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="robosuite/lift")
    parser.add_argument("--obs", choices=ft.OBS_MODES, default="pixels")
    parser.add_argument("--demos", type=int, default=3)
    parser.add_argument("--demo-noise", type=float, default=0.0)
    parser.add_argument("--pretrain-steps", type=int, default=60)
    parser.add_argument("--num-envs", type=int, default=2)
    parser.add_argument("--env-steps", type=int, default=160)
    parser.add_argument("--eval-episodes", type=int, default=2)
    parser.add_argument("--server-threads", type=int, default=1)
    parser.add_argument("-s", "--set", action="append", default=[], metavar="KEY=VALUE")
    args = parser.parse_args()
    cli = ["--task", args.task, "--obs", args.obs, "--num-envs", str(args.num_envs)]
    cli += ["--demo-episodes", str(args.demos), "--demo-noise", str(args.demo_noise)]
    cli += ["--pretrain-steps", str(args.pretrain_steps), "--quiet"]
    for s in args.set:
        cli += ["-s", s]
    fargs = _parse(cli)
    pixels = tasks.pixel_obs(args.task) if args.obs == "pixels" else None
    env_kwargs = {} if pixels is None else dict(pixels.env_kwargs)
    obs_key = None if pixels is None else pixels.obs_key
    probe = ft._quiet_env(args.task, **env_kwargs)
    act_dim = int(probe.action_space.shape[-1])
    vision = (
        None if pixels is None else ft.vision_overrides(probe.observation_space, pixels)
    )
    obs_dim = (
        int(probe.observation_space.shape[-1])
        if vision is None
        else vision["task.obs_dim"]
    )
    probe.close()
    overrides = ft._overrides(fargs, obs_dim, act_dim, vision)
    result: dict[str, Any] = {"task": args.task, "obs": args.obs, "overrides": args.set}
    with tempfile.TemporaryDirectory() as tmp:
        log = ft._Log(Path(tmp) / "log.txt", quiet=True)
        t = time.perf_counter()
        demos = ft._load_demos(fargs, log, pixels, obs_dim, act_dim)
        result["demo_steps"] = sum(len(d) for d in demos)
        result["demo_s_per_step"] = round(
            (time.perf_counter() - t) / result["demo_steps"], 4
        )
        server = launch_server(Path(tmp) / "server", threads=args.server_threads)
        train = ft._make_envs(args.task, args.num_envs, args.num_envs > 1, **env_kwargs)
        n_eval = min(args.num_envs, args.eval_episodes)
        evals = ft._make_envs(args.task, n_eval, n_eval > 1, **env_kwargs)
        agent = Agent.create(server.address, ft.preset_of(fargs), overrides)
        try:
            agent.upload_demos(demos)
            first = last = None
            for p in agent.pretrain_iter():
                now = time.perf_counter()
                first = first or (p.step, now)
                last = (p.step, now)
            assert first is not None and last is not None and last[0] > first[0]
            result["pretrain_steps_timed"] = last[0] - first[0]
            result["pretrain_s_per_step"] = round(
                (last[1] - first[1]) / (last[0] - first[0]), 4
            )

            runner = VectorRunner(train, agent, obs_key=obs_key)
            runner.reset(seed=10_000)
            agent.set_background_training(True)
            grad0, t = agent.stats().counters.grad_steps, time.perf_counter()
            while runner.env_steps < args.env_steps:
                runner.step()
            wall = time.perf_counter() - t
            agent.set_background_training(False)
            counters = agent.stats().counters
            assert counters.env_steps == runner.env_steps, (
                counters.env_steps,
                runner.env_steps,
            )
            result["online_env_steps"] = runner.env_steps
            result["online_s_per_env_step"] = round(wall / runner.env_steps, 4)
            result["online_grad_steps"] = int(counters.grad_steps - grad0)

            counting: Any = _Counting(evals)
            t = time.perf_counter()
            outcomes, _ = evaluate_recorded(
                agent, counting, "best_of_n", args.eval_episodes, 0, obs_key=obs_key
            )
            wall = time.perf_counter() - t
            result["eval_episodes"] = args.eval_episodes
            result["eval_envs"] = n_eval
            result["eval_success"] = float(outcomes.mean())
            result["eval_env_steps"] = counting.env_steps
            result["eval_s_per_episode"] = round(wall / args.eval_episodes, 2)
            result["eval_s_per_env_step"] = round(wall / counting.env_steps, 4)
        finally:
            agent.close()
            train.close()
            evals.close()
            server.close()
    result.update(
        omp_num_threads=os.environ.get("OMP_NUM_THREADS"),
        server_threads=args.server_threads,
        cpus=os.cpu_count(),
        load_avg_1m=round(os.getloadavg()[0], 2),
        machine=platform.machine(),
    )
    print(json.dumps(result), flush=True)


def _parse(argv: list[str]) -> argparse.Namespace:
    """`dice-rl finetune`'s options for `argv` (its defaults for the rest)."""
    parser = argparse.ArgumentParser()
    ft.add_arguments(parser)
    return parser.parse_args(argv)


if __name__ == "__main__":
    main()
