#!/usr/bin/env python3
"""robosuite Lift env steps per second: `obs="state"` vs `obs="pixels"` (issue #17).

One process, one env per mode, built before the clock starts. Each repeat r resets the env
with seed r and steps it N times with the same uniform random actions (a generator seeded
with r), resetting with the next seed when an episode ends (so resets are counted in the
time, as in a training loop). Modes alternate within each repeat; the medians over the
repeats are compared:

- `steps_per_s`: env steps per wall-clock second;
- `steps_per_cpu_s`: env steps per CPU second of this process (all its threads: Mesa's
  llvmpipe renders on its own threads), i.e. per core, and less sensitive to other load on
  the machine than the wall-clock rate.

`ratio` is state / pixels (how many times slower pixels are), for both rates. The pixel env
renders two 96 x 96 cameras (agentview, robot0_eye_in_hand) per step with robosuite's own
renderer, shadows on (as robosuite and robomimic's image datasets have them);
`pixels_no_shadows` is the same env with `render_effects=False` (no shadows, no
reflections).

`LP_NUM_THREADS` (llvmpipe's render threads) defaults to 1 here, so the pixel rate is that
of one core; set it to measure otherwise. Without a GPU, rendering is Mesa's llvmpipe
through EGL (`MUJOCO_GL=egl`, robosuite's default).

    OMP_NUM_THREADS=1 .venv/bin/python bench/pixels_env.py [--steps 100] [--repeats 3]

The last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from typing import Any

import numpy as np


def make(mode: str) -> Any:
    """The Lift env of `mode` (`state`, `pixels` or `pixels_no_shadows`), reset once."""
    from dice_rl.envs.robosuite import make_robosuite_env

    if mode == "state":
        env = make_robosuite_env("lift")
    else:
        env = make_robosuite_env("lift", obs="pixels", render_effects=mode == "pixels")
    env.reset(seed=0)
    return env


def run(env: Any, steps: int, seed: int) -> tuple[float, float]:
    """`steps` env steps from `reset(seed=seed)`: (wall seconds, CPU seconds)."""
    actions = (
        np.random.default_rng(seed).uniform(-1.0, 1.0, (steps, 7)).astype(np.float32)
    )
    wall, cpu = time.perf_counter(), time.process_time()
    env.reset(seed=seed)
    episode = 0
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            episode += 1
            env.reset(seed=seed + 1000 * episode)
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    """Measures every mode and prints the medians and ratios as JSON (last line)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100, help="env steps per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    os.environ.setdefault("LP_NUM_THREADS", "1")  # read when Mesa loads (the first env)
    modes = ("state", "pixels", "pixels_no_shadows")
    build = {}
    envs = {}
    for mode in modes:
        t = time.perf_counter()
        envs[mode] = make(mode)
        build[mode] = round(time.perf_counter() - t, 2)
    rates: dict[str, list[float]] = {m: [] for m in modes}
    cpu_rates: dict[str, list[float]] = {m: [] for m in modes}
    try:
        for r in range(args.repeats):
            for mode in modes:
                wall, cpu = run(envs[mode], args.steps, seed=r)
                rates[mode].append(args.steps / wall)
                cpu_rates[mode].append(args.steps / cpu)
                print(f"repeat {r} {mode}: {args.steps / wall:.1f} steps/s "
                      f"({args.steps / cpu:.1f} per CPU s)", flush=True)  # fmt: skip
    finally:
        for env in envs.values():
            env.close()
    med = {m: statistics.median(v) for m, v in rates.items()}
    cpu_med = {m: statistics.median(v) for m, v in cpu_rates.items()}
    out = {
        "task": "robosuite/lift",
        "steps": args.steps,
        "repeats": args.repeats,
        "image_size": 96,
        "cameras": ["agentview", "robot0_eye_in_hand"],
        "steps_per_s": {m: round(v, 2) for m, v in med.items()},
        "steps_per_cpu_s": {m: round(v, 2) for m, v in cpu_med.items()},
        "ratio": round(med["state"] / med["pixels"], 2),
        "ratio_cpu": round(cpu_med["state"] / cpu_med["pixels"], 2),
        "ratio_no_shadows": round(med["state"] / med["pixels_no_shadows"], 2),
        "build_s": build,
        "mujoco_gl": os.environ.get("MUJOCO_GL"),
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "cpus": os.cpu_count(),
        "load_avg_1m": round(os.getloadavg()[0], 2),
        "machine": platform.machine(),
    }
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
