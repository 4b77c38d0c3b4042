#!/usr/bin/env python3
"""The paper's appendix ablations (no BC filter, K=1, no best-of-N) on the built-in task.

Every variant runs `dice --threads 1 demo --json` (demos -> pretrain -> finetune ->
evaluation of prior and finetuned policy on the same 200 fixed seeds) for each `--seeds`
seed, `--jobs` at a time. The prior is the same for every variant of one seed (same demos,
same pretraining), so the finetuned columns compare like with like.

    .venv/bin/python bench/ablations.py [--seeds 0,1] [--jobs 2] [--out bench/results]
        [-s KEY=VALUE ...]   # extra overrides for every variant, e.g. finetune.env_steps=10000

Writes OUT/ablations.jsonl (one report per run), OUT/ablations.png (finetuned success per
variant, one dot per seed, the prior dashed); prints a Markdown table, and as the last line
one JSON object with the mean finetuned success per variant.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from statistics import mean

VARIANTS: dict[str, list[str]] = {
    "full": [],
    "no BC filter": ["learner.filter=false"],
    "K=1 (train)": ["learner.k_actor=1", "learner.k_target=1"],
    "no best-of-N": ["act.k=1"],
}
"""Variant name -> overrides on the `builtin` preset (the paper's Fig. 10-12 switches)."""


def run_one(dice: str, variant: str, seed: int, extra: list[str]) -> dict[str, object]:
    """One `dice demo --json` run; its report plus `variant` and `overrides`."""
    overrides = [f"seed={seed}", *VARIANTS[variant], *extra]
    cmd = [dice, "--threads", "1", "demo", "--task", "builtin", "--json"]
    for o in overrides:
        cmd += ["-s", o]
    env = {**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn")}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise RuntimeError(
            f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}"
        )
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    report.update(variant=variant, overrides=overrides)
    print(
        f"{variant:>14}  seed {seed}  prior {report['prior_success']:.3f}  "
        f"finetuned {report['finetuned_success']:.3f}  {report['wall_s']:.0f} s",
        file=sys.stderr,
        flush=True,
    )
    return report


def plot(path: Path, reports: list[dict[str, object]]) -> None:
    """Finetuned success per variant, one dot per seed, the mean prior dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    for i, v in enumerate(VARIANTS):
        ys = [float(r["finetuned_success"]) for r in reports if r["variant"] == v]  # type: ignore[arg-type]
        ax.bar(i, mean(ys), color="C0", alpha=0.5)
        ax.plot([i] * len(ys), ys, "o", color="C0")
    prior = mean(float(r["prior_success"]) for r in reports)  # type: ignore[arg-type]
    ax.axhline(prior, linestyle="--", color="gray", label=f"prior ({prior:.0%})")
    ax.set_xticks(range(len(VARIANTS)), list(VARIANTS))
    ax.set(
        ylabel="success (200 fixed seeds)", ylim=(0, 1), title="built-in task ablations"
    )
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0,1", help="comma-separated seeds (default 0,1)")
    p.add_argument("--jobs", type=int, default=2, help="runs at a time (default 2)")
    p.add_argument(
        "--out", default="bench/results", help="output dir (default bench/results)"
    )
    p.add_argument("--dice", default=os.environ.get("DICE_BIN", "target/release/dice"))
    p.add_argument("-s", "--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args()
    seeds = [int(s) for s in args.seeds.split(",") if s]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(v, s) for s in seeds for v in VARIANTS]
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        reports = list(
            pool.map(lambda j: run_one(args.dice, j[0], j[1], args.set), jobs)
        )
    with (out / "ablations.jsonl").open("w") as f:
        for r in reports:
            f.write(json.dumps(r) + "\n")
    plot(out / "ablations.png", reports)
    print(
        "| variant | seeds | prior | finetuned (mean) | per seed | grad steps | wall s |"
    )
    print("|---|---|---|---|---|---|---|")
    summary = {}
    for v in VARIANTS:
        rs = [r for r in reports if r["variant"] == v]
        ft = [float(r["finetuned_success"]) for r in rs]  # type: ignore[arg-type]
        summary[v] = round(mean(ft), 4)
        print(
            f"| {v} | {len(rs)} | {mean(float(r['prior_success']) for r in rs):.3f} | "  # type: ignore[arg-type]
            f"{mean(ft):.3f} | {' / '.join(f'{x:.3f}' for x in ft)} | "
            f"{mean(int(r['grad_steps']) for r in rs):.0f} | "  # type: ignore[arg-type]
            f"{mean(float(r['wall_s']) for r in rs):.0f} |"  # type: ignore[arg-type]
        )
    print(json.dumps({"finetuned_success": summary, "seeds": seeds}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
