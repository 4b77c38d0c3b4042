"""Wall time of an evaluation: episodes handed to envs as they free up (`dice_rl.evaluation`)
against rounds of `num_envs` episodes, each round as long as its longest episode (the
scheme before it).

Loads a run's checkpoint into a local `dice serve`, then alternates the two schemes
`--repeats` times on the same envs, each evaluating `--episodes` episodes from the same
fixed seeds in `--mode`. Reported per scheme: the env steps the vector env executed (all
envs step together, so an env whose episode is over steps too: the work, which on a
CPU-bound machine is the time) and the act calls, both exact and the same in every
repeat, and the median wall time (noisy on a shared machine); their ratios; the success
rates (the schemes draw their latents differently, so the rates agree only within
noise). The last line is JSON.

    OMP_NUM_THREADS=1 .venv/bin/python bench/eval_speed.py runs/lift-base-s0 --episodes 40
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from dice_rl import Agent, VectorRunner, launch_server
from dice_rl.client import ActMode
from dice_rl.evaluation import EVAL_SEED, evaluate_episodes
from dice_rl.finetune import _make_envs


class Counting(gym.vector.VectorWrapper):
    """Counts the env steps a vector env executes (`num_envs` per vector step)."""

    def __init__(self, env: gym.vector.VectorEnv) -> None:
        super().__init__(env)
        self.env_steps = 0

    def step(self, actions: Any) -> Any:
        self.env_steps += self.num_envs
        return self.env.step(actions)


class CountingAgent:
    """An agent proxy counting its act calls."""

    def __init__(self, agent: Agent) -> None:
        self.agent, self.acts = agent, 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.agent, name)

    def act(self, *args: Any, **kwargs: Any) -> Any:
        self.acts += 1
        return self.agent.act(*args, **kwargs)


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process `pid` so far (Linux `/proc`)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rounds(agent: Agent, envs, mode: ActMode, episodes: int) -> npt.NDArray[np.int64]:  # type: ignore[no-untyped-def]
    """The earlier scheme: rounds of `num_envs` episodes from a seeded reset, act call j
    seeded `j`, each round until every env has finished its first episode."""
    runner = VectorRunner(envs, agent, mode=mode, push=False, act_seed=0)
    n, out = envs.num_envs, []
    for start in range(0, episodes, n):
        want = min(n, episodes - start)
        runner.reset(seed=[EVAL_SEED + start + j for j in range(n)])
        result = np.full(want, -1)
        while (result < 0).any():
            infos = runner.step()[4]
            for i in np.flatnonzero(infos["_episode"][:want] & (result < 0)):
                result[i] = int(infos["episode"]["success"][i])
        out.append(result)
    return np.concatenate(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("run", type=Path, help="a `dice-rl finetune` output folder")
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--mode", default="prior_only", choices=("prior_only", "best_of_n"))
    args = p.parse_args(argv)
    state = json.loads((args.run / "state.json").read_text())
    server = launch_server(args.run / "server", threads=2)
    envs = Counting(_make_envs(state["task"], args.num_envs, True))
    times: dict[str, list[float]] = {"free_envs": [], "rounds": []}
    success: dict[str, list[float]] = {"free_envs": [], "rounds": []}
    work: dict[str, dict[str, int]] = {}
    cpu: dict[str, list[float]] = {"free_envs": [], "rounds": []}
    try:
        with Agent.create(server.address, checkpoint=state["checkpoint"]) as real:
            for _ in range(args.repeats):
                for name, spent in times.items():
                    agent, envs.env_steps = CountingAgent(real), 0
                    t0, c0 = time.perf_counter(), cpu_seconds(server.proc.pid)
                    if name == "free_envs":
                        out = evaluate_episodes(agent, envs, args.mode, args.episodes)  # type: ignore[arg-type]
                    else:
                        out = rounds(agent, envs, args.mode, args.episodes)  # type: ignore[arg-type]
                    spent.append(time.perf_counter() - t0)
                    success[name].append(float(out.mean()))
                    server_cpu = cpu_seconds(server.proc.pid) - c0
                    work[name] = {"env_steps": envs.env_steps, "act_calls": agent.acts}
                    cpu[name].append(server_cpu)
                    print(
                        f"{name:<10} {spent[-1]:6.1f} s  success {out.mean():.3f}  "
                        f"env steps {envs.env_steps}  act calls {agent.acts}  server CPU {server_cpu:.1f} s",
                        flush=True,
                    )
    finally:
        envs.close()
        server.close()
    med = {k: statistics.median(v) for k, v in times.items()}
    report = {
        "run": str(args.run), "mode": args.mode, "episodes": args.episodes,
        "num_envs": args.num_envs, "median_s": med, "times_s": times, "success": success,
        "work": work, "server_cpu_s": cpu, "rounds_over_free_envs": med["rounds"] / med["free_envs"],
        "env_steps_ratio": work["rounds"]["env_steps"] / work["free_envs"]["env_steps"],
        "act_calls_ratio": work["rounds"]["act_calls"] / work["free_envs"]["act_calls"],
    }  # fmt: skip
    print(f"median: free envs {med['free_envs']:.1f} s, rounds {med['rounds']:.1f} s, "
          f"ratio {report['rounds_over_free_envs']:.2f}; env steps ratio "
          f"{report['env_steps_ratio']:.2f}, act calls ratio {report['act_calls_ratio']:.2f}")  # fmt: skip
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
