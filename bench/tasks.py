#!/usr/bin/env python3
"""The runs behind bench/RESULTS.md: `dice-rl finetune` on robosuite and Meta-World tasks.

Each named run is one `dice-rl finetune` invocation with fixed demos, noise, seed, env-step
budget and 100 fixed evaluation seeds (the same for the prior and every evaluation), on the
task's own config preset with the `cpu-small` size overlay (`<task preset>+cpu-small` plus
`dice_rl.finetune.CPU_OVERRIDES`). Runs go to `runs/bench/<name>` (checkpoints included,
not committed); their `metrics.jsonl` and `curve.png` are copied to
`OUT/<name>-s<seed>.jsonl` and `.png`, and a Markdown table row per run is printed. Each
record is `dice-rl finetune`'s: besides the success rates it names the `preset`, the
resolved config's `config_hash`, the evaluation's `eval_episodes`, the `demos` count and
`demo_noise`, `train_success` over `train_episodes`, and `segment_wall_s` / `segments`
(every invocation's wall seconds, so a resumed run shows each). An existing run is
resumed, a finished one only summarised (`--force` reruns from scratch).

    .venv/bin/python bench/tasks.py lift can        # run (or summarise) these
    .venv/bin/python bench/tasks.py --list          # the runs and their arguments
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

from dice_rl.finetune import plot_curve

COMMON = ["--eval-episodes", "100"]
RUNS: dict[str, list[str]] = {
    "lift": ["--task", "robosuite/lift", "--demo-episodes", "25", "--demo-noise", "0.3",
             "--env-steps", "20000", "--eval-every", "5000"],
    "can": ["--task", "robosuite/can", "--demo-episodes", "20", "--demo-noise", "0.3",
            "--env-steps", "30000", "--eval-every", "10000"],
    "square": ["--task", "robosuite/square", "--demo-episodes", "50", "--demo-noise", "0.1",
               "--env-steps", "20000", "--eval-every", "10000", "--pretrain-steps", "15000"],
    "pick-place": ["--task", "metaworld/pick-place-v3", "--demo-episodes", "10",
                   "--demo-noise", "0.3", "--env-steps", "20000", "--eval-every", "5000"],
}  # fmt: skip
"""Run name -> `dice-rl finetune` arguments (plus COMMON and `--seed`)."""


def row(name: str, args: list[str], run: Path) -> str:
    """The Markdown table row of a finished run."""
    state = json.loads((run / "state.json").read_text())
    records = [
        json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x
    ]
    opt = dict(zip(args[::2], args[1::2], strict=False))
    best = max(r["success"] for r in records)
    return (
        f"| {opt['--task']} | {opt['--demo-episodes']} | {opt['--demo-noise']} | "
        f"{state['seed']} | {state['prior_success']:.2f} | "
        f"{state['finetuned_success']:.2f} | {best:.2f} | {state['eval_episodes']} | "
        f"{state['env_steps']} | {state['grad_steps']} | {state['wall_s']:.0f} |"
    )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("names", nargs="*", help=f"runs (default all: {', '.join(RUNS)})")
    p.add_argument("--seed", type=int, default=0, help="seed of every run (default 0)")
    p.add_argument("--out", default="bench/results", help="where metrics and curves go")
    p.add_argument("--force", action="store_true", help="rerun finished runs")
    p.add_argument("--server-threads", default="2", help="the local server's --threads")
    p.add_argument("--list", action="store_true", help="print the runs and exit")
    args = p.parse_args()
    if args.list:
        for name, a in RUNS.items():
            print(name, " ".join(a + COMMON))
        return 0
    unknown = [n for n in args.names if n not in RUNS]
    if unknown:
        p.error(f"unknown runs {unknown}; expected some of {list(RUNS)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.names or list(RUNS):
        run = Path("runs/bench") / f"{name}-s{args.seed}"
        state = run / "state.json"
        if run.exists() and (args.force or not state.is_file()):
            shutil.rmtree(run)
        cmd = [sys.executable, "-m", "dice_rl.cli", "finetune", *RUNS[name], *COMMON,
               "--seed", str(args.seed), "--out", str(run),
               "--server-threads", args.server_threads, "--quiet"]  # fmt: skip
        if state.is_file():
            cmd.append("--resume")  # returns at once when the run is complete
        print(" ".join(cmd), file=sys.stderr, flush=True)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        shutil.copyfile(run / "metrics.jsonl", out / f"{name}-s{args.seed}.jsonl")
        records = [
            json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x
        ]
        prior = json.loads(state.read_text())["prior_success"]
        title = f"{RUNS[name][1]} (seed {args.seed}, {RUNS[name][3]} demos)"
        plot_curve(run, records, prior, title)  # the current plot style, then a copy
        shutil.copyfile(run / "curve.png", out / f"{name}-s{args.seed}.png")
        rows.append(row(name, RUNS[name], run))
    print(
        "| task | demos | noise | seed | prior | finetuned | best eval | eval eps "
        "| env steps | grad steps | wall s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
